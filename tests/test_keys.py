"""The key layout (common.wire.keys): the strings are an interface (tests, the router's ACL and
multi-host users depend on them), so they are spelled out here literally."""

import pytest

from common.wire.keys import Keys, key_matches, message_rule, wake_key
from common.wire.messages import Consensus, Control, Heartbeat, Measurement, Plan, Truth


def test_every_key_is_spelled_as_it_always_was():
    k = Keys("run/a")
    assert [k.truth, k.measurement(2), k.link(1, 3), k.heartbeat(4), k.plan, k.ack, k.event, k.control,
            k.alive("robot", 5), k.robot_plan(6), k.shell, k.stats("base", 0), k.fault_link, k.fault_request,
            k.fault_log, k.launcher_alive, k.viewer_up] == [
        "run/a/target/truth", "run/a/target/meas/2", "run/a/link/1/3", "run/a/robot/4/heartbeat", "run/a/plan",
        "run/a/bs/ack", "run/a/bs/event", "run/a/ctl", "run/a/alive/robot/5", "run/a/robot/6/plan", "run/a/shell",
        "run/a/shell/stats/base/0", "run/a/fault/link", "run/a/faultreq", "run/a/faultlog",
        "run/a/alive/launcher/0", "run/a/viewer/up"]
    assert [k.links_to(3), k.links_from(2), k.all_measurements, k.all_heartbeats, k.all_alive, k.all_robot_plans,
            k.all_stats, k.all_target, k.all_base_station, k.all_launchers, k.everything] == [
        "run/a/link/*/3", "run/a/link/2/*", "run/a/target/meas/*", "run/a/robot/*/heartbeat", "run/a/alive/**",
        "run/a/robot/*/plan", "run/a/shell/stats/**", "run/a/target/**", "run/a/bs/**", "run/a/alive/launcher/*",
        "run/a/**"]


def test_wildcards_match_the_concrete_keys_they_stand_for():
    k = Keys()
    assert key_matches(k.all_robot_plans, k.robot_plan(3)) and not key_matches(k.all_robot_plans, k.heartbeat(3))
    assert key_matches(k.links_from(2), k.link(2, 0)) and not key_matches(k.links_from(2), k.link(0, 2))
    assert key_matches(k.all_stats, k.stats("robot", 1)) and key_matches(k.all_launchers, k.launcher_alive)
    assert key_matches(k.everything, k.viewer_up) and not key_matches(k.all_alive, k.viewer_up)


def test_tokens_and_owners_parse_back():
    k = Keys()
    assert k.node_of_token(k.alive("robot", 3)) == "robot/3" and k.node_of_token(k.launcher_alive) == "launcher/0"
    assert k.robot_of_token(k.alive("robot", 3), 4) == 3 and k.robot_of_token(k.alive("robot", 4), 4) is None
    assert k.robot_of_token(k.alive("base", 0), 4) is None
    assert [k.owner_of(x) for x in (k.link(3, 1), k.heartbeat(2), k.robot_plan(12), k.plan, k.ack, k.measurement(0),
                                     k.control, k.shell, "other/plan")] == [
        "robot/3", "robot/2", "robot/12", "base/0", "base/0", "target/0", "launcher", "launcher", "launcher"]


@pytest.mark.parametrize("key, expected", [
    ("rt/target/truth", (Truth, ())),
    ("rt/target/meas/4", (Measurement, (("robot", 4),))),
    ("rt/target/meas/04", (Measurement, (("robot", None),))),
    ("rt/link/2/3", (Consensus, (("sender", 2), ("receiver", 3)))),
    ("rt/robot/1/heartbeat", (Heartbeat, (("robot", 1),))),
    ("rt/robot/1/plan", (Plan, ())),
    ("rt/plan", (Plan, ())),
    ("rt/ctl", (Control, ())),
    ("rt/shell", (None, ())),
    ("other/plan", (None, ())),
])
def test_message_rule_names_the_type_and_ids_of_each_key(key, expected):
    assert message_rule(key, "rt") == expected


def test_wake_key_replaces_the_first_wildcard():
    assert wake_key("rt/link/*/3") == "rt/link/_wake/3"
    assert wake_key("rt/**") == "rt/_wake"
    assert wake_key("rt/plan") is None


@pytest.mark.parametrize("prefix", ["a?b", "a#b", "a$b", "a//b", "a/*", "", "/a", "a/"])
def test_a_prefix_zenoh_would_refuse_is_refused_by_keys(prefix):
    # '?', '#', a lone '$' and an empty chunk passed, and a node shell then died with zenoh's
    # traceback on its first subscription, after it had reached the router
    with pytest.raises(ValueError, match="key chunks separated by '/'"):
        Keys(prefix)


def test_a_prefix_that_is_not_utf8_is_refused_by_keys():
    # argv bytes that are not UTF-8 (a Latin-1 terminal) arrive as surrogates: a node shell died
    # with a UnicodeEncodeError traceback once it had reached the router, and the launcher started
    # its processes and then failed the run (its router could not read its JSON config)
    with pytest.raises(ValueError, match="must be valid UTF-8"):
        Keys(b"r\xc3".decode("utf-8", "surrogateescape"))


@pytest.mark.parametrize("package", ["robot_agent", "base_station", "target_sim"])
def test_a_node_shell_refuses_such_a_prefix_on_one_line_before_any_session(package, capfd):
    import importlib

    main = importlib.import_module(f"{package}.__main__").main
    extra = ["--id", "0"] if package == "robot_agent" else []
    assert main([*extra, "--prefix", "a?b", "--connect", "tcp/127.0.0.1:1", "--open-timeout", "0"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad configuration: --prefix: 'a?b'" in err[0], err
