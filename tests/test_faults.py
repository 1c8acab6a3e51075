"""Faults, bad input and access control (issue 7): pure node logic first, then fuzzing, then a few
short cluster runs with faults injected on schedule (the same code as ``python -m orchestration.faults``)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from base_station import repair
from base_station.node import BaseStationNode
from common.maths import graphs
from common.scenario import config
from common.wire import codec
from common.wire.keys import Keys, key_matches
from common.wire.messages import Consensus, EpochAck, Heartbeat, Measurement, Plan
from orchestration import faults, fuzz
from robot_agent.node import RobotNode
from target_sim.node import TargetNode

ROOT = Path(__file__).resolve().parents[1]


def scen(**over) -> config.Scenario:
    base = {"time": {"T": 60}, "deterioration": {"mode": "none"}, "reconfig": {"strategy": "greedy"},
            "formation": {"synthesize": False, "initial": "line"} if "initial" in
            {f for f in config.Formation.__dataclass_fields__} else {"synthesize": False}}
    for k, v in over.items():
        base.setdefault(k, {}).update(v)
    return config.load("paper-n5", base)


# --- pure: graph repair ---------------------------------------------------------------------------
def test_repair_isolates_the_dead_robot_and_reconnects_the_line():
    r = repair.repair(graphs.line_graph(5), {2}, budget=2)
    assert r.connected and r.added == ((1, 3),)
    assert not r.adjacency[2].any() and r.weights[2, 2] == 1.0
    assert graphs.check_weights(r.weights, r.adjacency) == []
    members = [0, 1, 3, 4]
    assert graphs.is_connected(r.adjacency[np.ix_(members, members)])


def test_repair_within_budget_reports_disconnected_when_it_cannot():
    star = graphs.star_graph(6, center=0)
    r = repair.repair(star, {0}, budget=2)
    assert len(r.added) == 2 and not r.connected  # 5 leaves need 4 edges
    r = repair.repair(star, {0}, budget=4)
    assert r.connected and len(r.added) == 4


def test_rejoin_links_the_robot_to_its_nearest_teammate():
    r = repair.repair(graphs.line_graph(4), {3})
    pos = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [21, 0, 0]], float)
    j = repair.rejoin(r.adjacency, 3, set(), pos)
    assert j.added == ((2, 3),) and j.connected


# --- pure: node logic under faults -----------------------------------------------------------------
def _meas(k, i, s, plan_ver=0):
    return Measurement(k, i, None, np.eye(4) * 0.5, plan_ver)


def test_robot_does_not_wait_for_a_neighbour_whose_token_vanished():
    s = scen()
    keys = Keys()
    r = RobotNode(1, s, keys)  # line graph: neighbours 0 and 2
    r.on_liveliness(keys.alive("robot", 2), True, 0.0)
    out = r.on_message(keys.measurement(1), _meas(0, 1, s), 0.0)
    assert {k for k, _ in out} == {keys.link(1, 0), keys.link(1, 2)}
    c = Consensus.of_arrays(0, 0, 0, 0, 1, np.eye(4), np.zeros(4))
    assert r.on_message(keys.link(0, 1), c, 0.0) == []  # still waiting for robot 2
    out = r.on_liveliness(keys.alive("robot", 2), False, 0.0)
    assert r.l == 1 and out  # the round went ahead without it
    assert r.missing == 1


def test_robot_round_deadline_in_lockstep_and_a_silent_neighbour_is_not_waited_for_again():
    s = scen(run={"lockstep_timeout": 0.5})
    keys = Keys()
    r = RobotNode(0, s, keys)  # neighbour 1 only
    r.on_message(keys.measurement(0), _meas(0, 0, s), 0.0)
    assert r.on_tick(0.4) == [] and r.l == 0
    out = r.on_tick(0.6)
    assert r.l >= 1 and 1 in r.silent
    assert any(k == keys.heartbeat(0) for k, _ in out)  # the rest of the epoch ran at once


def test_lockstep_robot_goes_on_without_a_value_link_emulation_lost_and_realtime_waits_for_the_deadline():
    """A neighbour's value lost on its way (``RobotNode.on_lost``, told by link emulation) is
    replaced at once in lockstep, as at a deadline but without waiting lockstep_timeout, and the
    neighbour is not taken for frozen; a loss for a round to come is kept until that round. A
    realtime robot is told nothing: it learns of a loss at the slot's end, as over a network."""
    s = scen(run={"lockstep_timeout": 5.0})
    keys = Keys()
    r = RobotNode(1, s, keys)  # line graph: neighbours 0 and 2
    r.on_message(keys.measurement(1), _meas(0, 1, s), 0.0)
    v = (np.eye(4), np.zeros(4))

    def value(j, l, k=0):  # noqa: E741
        return Consensus.of_arrays(0, k, l, j, 1, *v)

    assert r.on_message(keys.link(0, 1), value(0, 0), 0.01) == [] and r.l == 0  # waits for robot 2
    out = r.on_lost(keys.link(2, 1), value(2, 0), 0.02)
    assert r.l == 1 and r.missing == 1 and 2 not in r.silent  # replaced at once, not silent
    assert {k for k, _ in out} == {keys.link(1, 0), keys.link(1, 2)}  # round 1's value goes out
    assert r.on_lost(keys.link(0, 1), value(0, 3), 0.03) == [] and r.l == 1  # round 3: kept for later
    r.on_message(keys.link(0, 1), value(0, 1), 0.04)
    r.on_message(keys.link(2, 1), value(2, 1), 0.04)
    r.on_message(keys.link(0, 1), value(0, 2), 0.05)
    r.on_message(keys.link(2, 1), value(2, 2), 0.05)
    assert r.l == 3
    r.on_message(keys.link(2, 1), value(2, 3), 0.06)  # robot 0's round-3 value was lost: not waited for
    assert r.l == 4 and r.missing == 2
    assert r.on_lost(keys.link(2, 1), value(2, 0), 0.07) == [] and r.missing == 2  # a stale round: ignored
    assert r.stats["missing"] == 2
    rt = scen(run={"mode": "realtime", "rate_hz": 10.0})
    q = RobotNode(1, rt, keys)
    q.on_message(keys.measurement(1), Measurement(0, 1, None, np.eye(4) * 0.5, 0, stamp=0.0), 0.0)
    assert q.on_lost(keys.link(2, 1), value(2, 0), 0.001) == [] and q.l == 0 and q.missing == 0


def test_robot_ignores_a_plan_that_is_not_a_valid_configuration():
    s = scen()
    r = RobotNode(0, s, Keys())
    n = s.team.n
    bad = Plan(5, 0, graphs.line_graph(n), np.full((n, n), 0.5))  # rows do not sum to one
    assert r.on_message("rt/plan", bad, 0.0) == [] and r.known_ver == 0 and r.stats["bad_plan"] == 1


def test_rejoining_robot_starts_from_a_teammates_estimate():
    s = scen()
    keys = Keys()
    r = RobotNode(2, s, keys, rejoin=True)
    assert keys.all_heartbeats in r.subscriptions()
    assert r.on_message(keys.measurement(2), _meas(7, 2, s), 0.0) == []  # waits for an estimate
    x = np.array([1.0, 2.0, 0.3, 2.0])
    hb = Heartbeat(7, 1, 1.0, np.eye(4), x, np.eye(4) * 0.1, np.zeros(3), 0, True)
    r.on_message(keys.heartbeat(1), hb, 0.0)
    assert r.seeded and r.k == 7 and np.array_equal(r.x, x)
    r.on_message(keys.measurement(2), _meas(8, 2, s), 0.0)
    assert r.k == 8


def _hb(k, i, plan_ver=0):
    return Heartbeat(k, i, 1.0, np.eye(4), np.zeros(4), np.eye(4), np.array([i * 7.5, 0.0, 5.0]), plan_ver, True)


def test_base_station_repairs_on_a_lost_token_and_closes_epochs_without_the_robot():
    s = scen()
    keys = Keys()
    bs = BaseStationNode(s, keys)
    for i in range(5):
        bs.on_liveliness(keys.alive("robot", i), True, 0.0)
    for i in range(5):
        bs.on_message(keys.heartbeat(i), _hb(0, i), 0.0)
    assert bs.closed_k == 0
    for i in (0, 1, 3, 4):
        assert bs.on_message(keys.heartbeat(i), _hb(1, i), 0.0) == []
    out = bs.on_liveliness(keys.alive("robot", 2), False, 0.0)
    plans = [m for k, m in out if k == keys.plan]
    assert len(plans) == 1 and plans[0].ver == 1 and plans[0].activate_at == 2
    assert plans[0].weights[2, 2] == 1.0 and not plans[0].adjacency[2].any()
    acks = [m for k, m in out if k == keys.ack]
    assert acks == [EpochAck(1, 1)]  # epoch 1 closed without robot 2, naming the repair plan
    out = bs.on_liveliness(keys.alive("robot", 2), True, 0.0)
    plans = [m for k, m in out if k == keys.plan]
    assert plans[0].ver == 2 and plans[0].adjacency[2].any()


def test_restarted_base_station_never_issues_an_older_plan_version():
    s = scen()
    keys = Keys()
    bs = BaseStationNode(s, keys, recover=True)
    n = s.team.n
    adj = graphs.line_graph(n)
    adj[0, 2] = adj[2, 0] = True
    held = Plan(4, 30, adj, graphs.metropolis_weights(adj), None, "greedy", 1, 29)
    bs.on_message(f"{keys.prefix}/robot/3/plan", held, 0.0)
    assert bs.plan.ver == 4 and np.array_equal(bs.plan.adjacency, adj)
    for i in range(n):
        bs.on_liveliness(keys.alive("robot", i), True, 0.0)
        bs.on_message(keys.heartbeat(i), _hb(40, i, plan_ver=5 if i == 0 else 4), 0.0)
    assert bs.closed_k == 40
    out = bs.on_liveliness(keys.alive("robot", 4), False, 0.0)
    assert [m.ver for k, m in out if k == keys.plan] == [6]  # above every version any robot holds


def test_target_paces_lockstep_itself_when_the_base_station_is_gone():
    s = scen()
    keys = Keys()
    t = TargetNode(s, keys)
    t.on_liveliness(keys.alive("base", 0), True, 0.0)
    t.on_message(keys.control, __import__("common.wire.messages", fromlist=["Control"]).Control("go"), 0.0)
    assert t.k == 0
    t.on_liveliness(keys.alive("base", 0), False, 0.0)
    for i in range(4):
        assert t.on_message(keys.heartbeat(i), _hb(0, i), 0.0) == []
    out = t.on_message(keys.heartbeat(4), _hb(0, 4), 0.0)
    assert t.k == 1 and any(k == keys.truth for k, _ in out)
    assert t.on_tick(1.0) == []
    out = t.on_tick(100.0)  # no heartbeats at all: the deadline
    assert t.k == 2 and t.stats["ack_timeouts"] == 1


def test_fault_lines_parse_and_bad_ones_say_why():
    f = faults.parse("at=5s kill robot 3", 5)
    assert (f.action, f.node, f.at_s) == ("kill", "robot/3", 5.0)
    assert faults.parse("at=40 restart base").at_epoch == 40
    for bad in ("explode robot 1", "kill robot 9", "stop target", "drop 1-1", "partition 0,1", "at=x kill base",
                "drop 0-9", "delay 7-1 5", "partition 0,1/2,9", "partition 0,1/1,2"):  # labels of a team of 5
        with pytest.raises(faults.FaultError):
            faults.parse(bad, 5)
    with pytest.raises(faults.FaultError, match=r"robot '9' is not a label in \[0, 4\]"):
        faults.parse("kill robot 9", 5)  # the range worked out, not [0, 5-1]
    c = faults.link_control(faults.parse("partition 0,1/2"), 3)
    assert c.args["pairs"] == [[0, 2], [1, 2]] and c.args["mode"] == "drop"


def test_fault_numbers_are_finite_and_written_in_ascii_digits():
    """NaN and infinity passed ``float(x) < 0``, '²' passed ``isdigit()`` (then ``int`` raised, or
    the fault was refused only when due), ``int`` took '1_0' as 10 and '٣' as 3: each refused now,
    on a line naming the fault line and the field."""
    for line, field in (("delay 0-1 nan", "delay"), ("delay 0-1 inf", "delay"), ("delay 0-1 -inf", "delay"),
                        ("delay 0-1 1e999", "delay"), ("delay 0-1 1_0", "delay"),
                        ("deteriorate 2 nan", "scale"), ("deteriorate 2 inf", "scale"),
                        ("deteriorate 2 1_0", "scale"),
                        ("fuzz ²", "COUNT"), ("fuzz 1_0", "COUNT"), ("fuzz ٣", "COUNT"),
                        ("kill robot ²", "robot"), ("stop robot ٣", "robot"), ("rogue ²", "robot"),
                        ("deteriorate ² 2", "robot"), ("drop ٣-1", "link"), ("delay 0-² 5", "link"),
                        ("partition 0,٣/1", "partition"),
                        ("at=1_0 kill base", "at="), ("at=٣ kill base", "at="), ("at=1_0s kill base", "at="),
                        ("at=²s kill base", "at=")):
        with pytest.raises(faults.FaultError) as exc:
            faults.parse(line, 5)
        assert str(exc.value).startswith(repr(line)) and field in str(exc.value), (line, str(exc.value))
    assert faults.parse("delay 0-1 2.5", 5).args == ("0-1", "2.5")
    assert faults.parse("deteriorate 2 3e0", 5).args == ("2", "3e0")
    assert faults.parse("at=2.5s fuzz 10", 5).at_s == 2.5


def test_a_fuzz_burst_too_large_to_make_is_refused():
    """'fuzz 1000000' was accepted: the launcher would have made 53 million payloads at n = 6 at
    once, in its loop (some 16 GB, minutes)."""
    for n in (2, 6):
        keys = len(fuzz.templates(Keys(), n))
        most = faults.FUZZ_MAX_PAYLOADS // keys
        assert faults.parse(f"fuzz {most}", n).args == (str(most),)
        with pytest.raises(faults.FaultError, match=rf"'fuzz {most + 1}': COUNT {most + 1} on each of the {keys} keys "
                                                    rf"is more than 1,000,000 payloads; give at most {most}"):
            faults.parse(f"fuzz {most + 1}", n)
    why = _schedule_refusal(["at=5 fuzz 1000000"])
    assert why is not None and "give at most" in why, why
    with pytest.raises(faults.FaultError, match="give at most"):  # beyond int()'s 4300 digits: no ValueError of its own
        faults.parse("fuzz " + "9" * 5000, 6)
    assert faults.parse("fuzz 000000000007", 6).args == ("000000000007",)  # leading zeros are no size


def test_an_upper_case_at_is_hinted_at():
    with pytest.raises(faults.FaultError, match=r"expected one of kill.*lower case: 'at=5'"):
        faults.parse("AT=5 kill robot 1", 5)
    with pytest.raises(faults.FaultError, match=r"expected one of kill.*'at=5s' or 'at=40'"):
        faults.parse("at 5 kill robot 1", 5)


def _schedule_refusal(lines: list[str], T: int = 150, **opts) -> str | None:
    """check_cluster_options on a schedule: the UsageError's one line, or None when accepted."""
    from common.errors import UsageError
    from orchestration import preflight
    from orchestration.cluster import ClusterOptions

    try:
        preflight.check_cluster_options(scen(time={"T": T}), ClusterOptions(out=Path("unused"), faults=tuple(lines),
                                                                            force=True, **opts))
    except UsageError as exc:
        assert exc.field == "--fault" and "\n" not in str(exc)
        return str(exc)
    return None


def test_a_fault_at_a_negative_time_is_refused():
    for line in ("at=-5 kill robot 1", "at=-1s kill base", "at=nans kill base", "at=infs kill base"):
        why = _schedule_refusal([line])
        assert why is not None and ">= 0" in why and line in why, why
    assert _schedule_refusal(["at=0 kill robot 1", "at=0s kill base"]) is None


def test_a_fault_at_an_epoch_at_or_beyond_T_is_refused():
    why = _schedule_refusal(["at=500 kill robot 1"], T=5)
    assert why is not None and "epoch 500 is never reached" in why and "time.T = 5" in why, why
    assert _schedule_refusal(["at=5 kill robot 1"], T=5) is not None  # epochs are 0 to T-1
    assert _schedule_refusal(["at=4 kill robot 1"], T=5) is None
    assert _schedule_refusal(["at=500s kill robot 1"], T=5) is None  # seconds: not judged against T


def test_an_epoch_timed_fault_after_an_epoch_timed_kill_of_the_target_is_refused():
    why = _schedule_refusal(["at=110 kill target", "at=111 restart target"])
    assert why is not None and "'at=111 restart target'" in why and "'at=110 kill target'" in why, why
    assert "at=<N>s restart target" in why  # seconds are suggested: they fire while the target is dead
    assert _schedule_refusal(["at=120 kill robot 1", "at=110 kill target"]) is not None  # listing order aside
    assert _schedule_refusal(["at=110 kill target", "at=115 restart target", "at=120 kill robot 1"]) is not None
    # what does fire: the same epoch (applied in listing order), a restart before, seconds
    assert _schedule_refusal(["at=110 kill target", "at=110 restart target", "at=120 kill robot 1"]) is None
    assert _schedule_refusal(["at=90 kill target", "at=90 restart target", "at=100 kill target",
                              "at=100 kill robot 1"]) is None
    assert _schedule_refusal(["at=110 kill target", "at=30s restart target", "at=120 kill robot 1"]) is None
    assert _schedule_refusal(["at=110 kill target", "at=20s kill robot 1"]) is None
    assert _schedule_refusal(["at=110 kill target", "at=100 kill robot 1"]) is None


def test_a_node_fault_without_the_launchers_nodes_is_refused():
    elsewhere = {"spawn": False, "connect": ("tcp/127.0.0.1:7447",)}  # --no-spawn goes with --connect
    why = _schedule_refusal(["at=5s kill robot 1"], **elsewhere)
    assert why is not None and "--no-spawn" in why, why
    assert _schedule_refusal(["at=5s drop 0-1"], **elsewhere) is None  # a link fault needs no process


def test_a_delay_fault_as_long_as_the_lockstep_timeout_is_refused_as_the_delay_options_are():
    """A lockstep 'delay' fault of 5 s or more (with its link's own delay) missed every round, as a
    --delay-ms or --link of that length would, which are refused: it was accepted and applied."""
    why = _schedule_refusal(["at=5 delay 0-1 6000"])
    assert why is not None and "6000 ms" in why and "run.lockstep_timeout (5 s)" in why, why
    assert _schedule_refusal(["at=5 delay 0-1 3000"], link_specs=("1-0=2000",)) is not None  # 3 s on top of 2 s
    assert _schedule_refusal(["at=5 delay 0-1 3000"], link_specs=("2-3=2000",)) is None  # another link's
    assert _schedule_refusal(["at=5 delay 0-1 4999"]) is None


def test_a_refused_line_of_a_faults_file_is_named_by_its_file_and_line_whatever_the_check():
    """Errors that need the other lines (after an epoch-timed kill of the target), the scenario (a
    lockstep delay) or the options (--no-spawn) were named --fault, with neither file nor line."""
    from common.errors import UsageError
    from orchestration import preflight
    from orchestration.cluster import ClusterOptions

    def refusal(lines, origins, **opts):
        with pytest.raises(UsageError) as got:
            preflight.check_cluster_options(scen(time={"T": 150}), ClusterOptions(
                out=Path("unused"), faults=tuple(lines), fault_origins=tuple(origins), force=True, **opts))
        return got.value

    cli, f = ["at=110 kill target"], ["at=3s stop base", "at=120 kill robot 1"]
    origins = ["", "f.txt, line 2", "f.txt, line 7"]
    exc = refusal(cli + f, origins)
    assert exc.field == "--faults-file" and str(exc).startswith("--faults-file: f.txt, line 7: 'at=120 kill robot 1'")
    exc = refusal(["at=5 delay 0-1 6000"], ["f.txt, line 3"])
    assert str(exc).startswith("--faults-file: f.txt, line 3: 'at=5 delay 0-1 6000'"), exc
    exc = refusal(["at=5s drop 0-1", "at=5s kill robot 1"], ["f.txt, line 1", "f.txt, line 2"],
                  spawn=False, connect=("tcp/127.0.0.1:7447",))
    assert str(exc).startswith("--faults-file: f.txt, line 2: ") and "--no-spawn" in str(exc), exc
    # the file's line before the --fault line that is wrong with it: the --fault line is named
    exc = refusal(["at=120 kill robot 1", "at=110 kill target"], ["", "f.txt, line 1"])
    assert exc.field == "--fault" and "'at=120 kill robot 1'" in str(exc), exc


class _Sink:
    """A transport stand-in that keeps what the injector publishes."""

    def __init__(self):
        self.sent = []

    def publish(self, key, msg):
        self.sent.append((key, msg))


def test_a_delay_request_as_long_as_the_lockstep_timeout_is_answered_refused():
    from common.wire.messages import Control
    from orchestration.cluster import ClusterOptions
    from orchestration.injector import Injector

    sink, keys = _Sink(), Keys()
    injector = Injector(scen(), ClusterOptions(out=Path("unused")), keys, sink, {}, [], set(),
                        faults.FaultMonitor(keys, 5), None, (), None, [])
    injector.request(Control("fault", args={"spec": "delay 0-1 6000", "id": "a"}))
    injector.request(Control("fault", args={"spec": "delay 0-1 20", "id": "b"}))
    answers = [m.args for k, m in sink.sent if k == keys.fault_log]
    assert answers[0]["ok"] is False and "run.lockstep_timeout" in answers[0]["error"], answers
    assert answers[1]["ok"] is True, answers
    assert [m.args["delay_ms"] for k, m in sink.sent if k == keys.fault_link] == [20.0]


def test_garbage_rounds_are_made_as_they_come_and_no_more_than_one_an_epoch():
    """--garbage 100000000 held the launcher 44 s before its first epoch, making every round's
    epoch at once (and rounds beyond T fell on epochs that had one, silently)."""
    import itertools

    from common.errors import UsageError
    from orchestration import preflight
    from orchestration.cluster import ClusterOptions
    from orchestration.garbage import round_epochs

    for T, R in ((5, 0), (5, 3), (5, 5), (300, 7), (301, 300)):
        assert list(round_epochs(T, R)) == sorted({int(T * (g + 1) / (R + 1)) for g in range(R)}), (T, R)
    t0 = time.monotonic()
    assert list(itertools.islice(round_epochs(2 ** 62, 10 ** 12), 2)) == [int(2 ** 62 * g / (10 ** 12 + 1))
                                                                             for g in (1, 2)]
    assert time.monotonic() - t0 < 0.5
    with pytest.raises(UsageError, match=r"--garbage: 151 rounds in a run of 150 epochs: at most one round an epoch"):
        preflight.check_cluster_options(scen(time={"T": 150}), ClusterOptions(out=Path("unused"), garbage_rounds=151,
                                                                              force=True))
    preflight.check_cluster_options(scen(time={"T": 150}), ClusterOptions(out=Path("unused"), garbage_rounds=150,
                                                                          force=True))


def test_a_refused_fault_is_logged_as_refused_and_answered_without_an_exception_class(caplog):
    from common.wire.messages import Control
    from orchestration.injector import Injector

    sink, keys = _Sink(), Keys()
    injector = Injector(scen(), None, keys, sink, {}, [], set(), faults.FaultMonitor(keys, 5), None, (), None, [])
    with caplog.at_level("WARNING", logger="orchestration.injector"):
        injector.request(Control("fault", args={"spec": "kill robot 1", "id": "a"}))
    (key, answer), = sink.sent
    assert key == keys.fault_log and answer.args["ok"] is False
    assert answer.args["error"] == "robot/1: not started by this launcher"
    assert "fault refused: kill robot 1 (robot/1: not started by this launcher)" in caplog.text
    assert "fault: kill robot 1" not in caplog.text


# --- fuzzing ---------------------------------------------------------------------------------------
def test_fuzz_10000_messages_on_every_key_no_node_crashes():
    """10 000 random or mutated payloads on every key, through the codec, the key check and every
    node subscribed to the key: only DecodeError may come out of decoding, nothing out of a node."""
    from common.transport.zenoh_transport import check_key

    s = scen()
    keys = Keys()
    n = 3
    s = s.replace(team={"n": n})
    from orchestration.recorder import RecorderNode
    from orchestration.rundb import RunDatabase

    nodes = [TargetNode(s, keys), BaseStationNode(s, keys), *[RobotNode(i, s, keys) for i in range(n)],
             RobotNode(0, s, keys, rejoin=True), RecorderNode(s, RunDatabase(":memory:"), keys)]
    subs = [(node, node.subscriptions()) for node in nodes]
    rng_keys = fuzz.templates(keys, n)
    decoded = delivered = 0
    per_key = {}
    for key, data in fuzz.payloads(keys, n, 10_000, seed=7):
        per_key[key] = per_key.get(key, 0) + 1
        try:
            msg = codec.decode(data)
            check_key(key, msg, keys.prefix)
        except codec.DecodeError:
            continue
        decoded += 1
        for node, exprs in subs:
            if any(key_matches(e, key) for e in exprs):
                node.on_message(key, msg, 0.0)
                node.on_tick(1.0)
                delivered += 1
    assert len(per_key) == len(rng_keys) and set(per_key.values()) == {10_000}
    assert decoded > 1000 and delivered > 1000  # the mutations do reach the nodes


# --- security files ----------------------------------------------------------------------------------
def test_credentials_are_fresh_private_and_the_acl_denies_by_default(tmp_path):
    from orchestration import security

    c1 = security.make_credentials(tmp_path / "a", "rt", 3)
    c2 = security.make_credentials(tmp_path / "b", "rt", 3)
    assert (c1.folder / "passwords.txt").read_text() != (c2.folder / "passwords.txt").read_text()
    assert (c1.folder / "passwords.txt").stat().st_mode & 0o077 == 0
    router = json.loads(c1.router_config.read_text())
    acl = router["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r.get("messages") == ["put"]}
    assert puts["own-robot-1-put"] == ["rt/link/1/*", "rt/robot/1/heartbeat", "rt/shell/stats/robot/1"]
    assert "rt/plan" in puts["own-base-0-put"]
    assert not any("rt/plan" in v for k, v in puts.items() if k.startswith("own-robot"))


# --- over Zenoh: short cluster runs with faults on schedule ------------------------------------------
def _cluster_scenario(**over) -> config.Scenario:
    return scen(time={"T": 300}, run={"lockstep_timeout": 1.0}, **over)


def _fault_run(tmp_path_factory, name: str, scenario: config.Scenario, fault_lines: list[str], **opts):
    from tests.cluster_runs import run_or_fail

    result = run_or_fail(scenario, tmp_path_factory.mktemp(name), faults=tuple(fault_lines), **opts)
    assert len(result.faults) == len(fault_lines)
    return result


def _max_err(db_path, k0: int = 0, k1: int | None = None) -> float:
    from orchestration.rundb import open_existing

    db = open_existing(db_path)
    try:
        rows = db.conn.execute("SELECT MAX(err) FROM estimates WHERE k >= ? AND k < ?",
                               (k0, k1 if k1 is not None else 10 ** 9)).fetchone()
        return float(rows[0])
    finally:
        db.conn.close()


@pytest.fixture(scope="module")
def baseline():
    from orchestration.engine import run_in_memory

    return run_in_memory(_cluster_scenario())


zenoh_cluster = [pytest.mark.zenoh, pytest.mark.slow, pytest.mark.timeout(240)]


@pytest.fixture(scope="module")
def robot_faults_run(tmp_path_factory):
    pytest.importorskip("zenoh")
    return _fault_run(tmp_path_factory, "robotfaults", _cluster_scenario(),
                      ["at=20 kill robot 2", "at=60 restart robot 2", "at=150 rogue 1", "at=160 fuzz 100"])


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_killed_robot_is_repaired_around_and_rejoins(robot_faults_run, baseline):
    from orchestration.rundb import open_existing

    kill, restart = robot_faults_run.faults[:2]
    assert kill["detected_s"] is not None and kill["detected_s"] < 1.0
    assert kill["active_s"] is not None and kill["active_s"] < 2.0
    assert restart["detected_s"] is not None and restart["active_s"] is not None
    db = open_existing(robot_faults_run.db_path)
    try:
        # (the plans table is checked by the other tests; the fuzz burst below cannot overwrite
        # its rows: its plans are not signed, and the recorder checks signatures)
        ev = [e for e in db.events() if e["plan_ver"] == kill["plan_ver"] and e["strategy"] == "repair"]
        assert ev and ev[0]["status"] == "robot_lost" and ev[0]["robot"] == 2
        rows = db.conn.execute("SELECT k, robot FROM estimates").fetchall()
        by_robot = {i: sorted(k for k, r in rows if r == i) for i in range(5)}
        assert len(by_robot[0]) == 300 and len(by_robot[4]) == 300  # the survivors never stopped
        back = [k for k in by_robot[2] if k > kill["epoch"] + 5]
        assert back and back[-1] == 299  # robot 2 came back and tracked to the end
    finally:
        db.conn.close()
    err_fault = _max_err(robot_faults_run.db_path, kill["epoch"])
    err_base = float(np.nanmax(baseline.db.per_epoch("err")[kill["epoch"]:]))
    print(f"kill robot: detected {kill['detected_s'] * 1e3:.0f} ms, repaired plan active "
          f"{kill['active_s'] * 1e3:.0f} ms; max error {err_fault:.3f} m vs {err_base:.3f} m without the fault")
    assert err_fault < max(1.0, 3 * err_base)


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_intruders_a_stranger_is_refused_and_a_members_forged_plan_never_arrives(robot_faults_run):
    from orchestration.injector import ROGUE_PLAN_VER
    from orchestration.rundb import open_existing

    rogue = robot_faults_run.faults[2]["result"]
    assert rogue["anonymous_refused"] is True
    assert "rt/plan" in rogue["forged"]
    # its sessions were opened before the run: it no longer holds the launcher's loop about 1 s
    # (the fuzz due 10 epochs later came some 40 epochs late)
    # (it held the loop about 1 s: opening two sessions, 0.4 s of sleeps, a stranger's 0.3 s
    # refusal; the fuzz due 10 epochs after it came at 201 instead of 160)
    assert rogue["held_s"] < 0.25, rogue
    db = open_existing(robot_faults_run.db_path)
    try:
        assert max(p["ver"] for p in db.plans()) < ROGUE_PLAN_VER  # the recorder never saw it
        assert db.conn.execute("SELECT MAX(plan_ver) FROM estimates").fetchone()[0] < ROGUE_PLAN_VER
        assert db.conn.execute("SELECT COUNT(*) FROM measurements WHERE k >= 1000000").fetchone()[0] == 0
    finally:
        db.conn.close()
    assert robot_faults_run.epochs == 300  # nor did the forged 'stop' stop the target


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_fuzz_burst_over_zenoh_is_counted_and_crashes_nothing(robot_faults_run):
    fuzzed = robot_faults_run.faults[3]["result"]["sent"]
    assert fuzzed == 100 * len(fuzz.templates(Keys(), 5))
    malformed = sum(v for k, v in robot_faults_run.counters.items() if k.startswith("malformed_"))
    assert malformed > 500
    for name, p in robot_faults_run.processes.items():
        if name != "robot/2":  # the killed one
            assert p["exit_code"] == 0, (name, p)


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_base_station_dies_team_keeps_tracking_restart_recovers_plan_version(tmp_path_factory, baseline):
    from orchestration.rundb import open_existing

    scenario = _cluster_scenario(deterioration={"mode": "list", "events": [[10, 1], [200, 3]]})
    res = _fault_run(tmp_path_factory, "basefaults", scenario,
                     ["at=20 kill base", "at=60 restart base", "at=240 stop robot 1", "at=250 cont robot 1"])
    db = open_existing(res.db_path)
    try:
        assert res.epochs == 300
        plans = sorted(db.plans(), key=lambda p: p["ver"])
        assert [p["ver"] for p in plans] == list(range(len(plans)))  # no version issued twice
        after = [p for p in plans if p["epoch"] >= 200]
        assert after and after[0]["ver"] == 2  # the event at 200 built on the recovered plan 1
        ks = [k for (k,) in db.conn.execute("SELECT DISTINCT k FROM estimates WHERE robot = 0 ORDER BY k")]
        assert ks == list(range(300))  # tracking went on while the base station was dead
    finally:
        db.conn.close()
    err = _max_err(res.db_path, 20)
    print(f"base station killed and restarted, robot 1 frozen: max error {err:.3f} m")
    assert err < 2.0


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_realtime_link_faults_partition_and_a_killed_target(tmp_path_factory):
    # (20 Hz: the kill at epoch 60 ends the run; T leaves the launcher 3 s of lag behind the clock)
    scenario = scen(time={"T": 120}, team={"L": 4}, run={"mode": "realtime", "rate_hz": 20.0, "round_timeout": 0.03})
    res = _fault_run(tmp_path_factory, "linkfaults", scenario,
                     ["at=10 drop 0-1", "at=20 restore 0-1", "at=25 partition 0,1/2,3,4", "at=35 heal",
                      "at=40 delay 1-2 50", "at=50 deteriorate 2 3.0", "at=60 kill target"])
    assert res.counters["link_lost"] > 0 and res.counters["link_delayed"] > 0
    assert res.ended_early and "target was lost" in res.ended_early
    # killed by a fault, not dead of its own: the reason says what brings it back
    assert "not restarted (killed by a fault; --on-death acts on deaths of a node's own" in res.ended_early
    assert 55 <= res.epochs <= 90
    err = _max_err(res.db_path)
    print(f"realtime link faults: max error {err:.3f} m")
    assert err < 3.0


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_a_fault_due_after_the_run_has_ended_is_reported_as_not_applied(tmp_path):
    """A time in seconds cannot be checked against T up front: the run's output and summary.json say so."""
    pytest.importorskip("zenoh")
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "run_cluster.py", "--quiet", "--T", "5", "--out", str(out),
                          "--fault", "at=500s kill robot 1", "--fault", "at=0 deteriorate 2"],
                         cwd=ROOT, capture_output=True, text=True, timeout=110)
    assert res.returncode == 0, res.stderr
    assert "fault at epoch 0: at=0 deteriorate 2" in res.stdout
    assert "fault not applied: at=500s kill robot 1 (the run ended before it was due)" in res.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["faults_not_applied"] == [{"fault": "at=500s kill robot 1",
                                              "why": "the run ended before it was due"}]
    # the past run's summary tells the same faults (it used to leave out the ones applied)
    shown = subprocess.run([sys.executable, "-m", "orchestration.summary", str(out)], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert "fault at epoch 0: at=0 deteriorate 2" in shown.stdout
    assert "fault not applied: at=500s kill robot 1 (the run ended before it was due)" in shown.stdout
    from tests.cluster_runs import leftover_nodes

    assert leftover_nodes(str(out)) == []


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_tls_cluster_run(tmp_path_factory):
    from orchestration import security

    if security.tls_available() is None:
        pytest.skip("TLS needs the 'cryptography' package or the openssl command line; neither is here")
    res = _fault_run(tmp_path_factory, "tls", scen(time={"T": 20}), [], tls=True)
    assert res.epochs == 20


def test_fault_command_line_status_reads_the_state_file(tmp_path):
    (tmp_path / "cluster.json").write_text(json.dumps({
        "launcher_pid": 1, "n": 2, "prefix": "rt", "endpoints": ["tcp/127.0.0.1:1"],
        "processes": {"robot/0": {"pid": None}}}))
    out = subprocess.run([sys.executable, "-m", "orchestration.faults", "--run", str(tmp_path), "status"], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 0 and "robot/0" in out.stdout
    out = subprocess.run([sys.executable, "-m", "orchestration.faults", "--run", str(tmp_path), "explode"], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 2 and "expected one of" in out.stderr


def test_a_restart_clears_an_earlier_stop_and_a_failed_one_is_not_a_death_of_its_own(tmp_path, monkeypatch):
    """The injector on a real process: ``stop`` then ``restart`` leaves a new process that nobody
    froze (the end of the run must not excuse its missing report as "frozen by a stop fault");
    a restart whose start fails leaves the node killed by us (``faulted``), so the launcher does
    not take our SIGKILL for a death of its own."""
    import sys

    from common.wire.messages import Control
    from orchestration import injector as injector_mod
    from orchestration.cluster import ClusterOptions
    from orchestration.injector import Injector
    from orchestration.processes import NodeProcess, spawn

    keys = Keys()
    p = NodeProcess("robot/1", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "r1.log")
    spawn(p)
    by_name, faulted = {"robot/1": p}, set()
    injector = Injector(scen(), ClusterOptions(out=tmp_path), keys, _Sink(), by_name, [], faulted,
                        faults.FaultMonitor(keys, 5), None, ("tcp/127.0.0.1:1",), tmp_path, [p])
    try:
        for spec in ("stop robot 1", "restart robot 1"):
            injector.request(Control("fault", args={"spec": spec, "id": spec}))
        assert p.proc.poll() is None and "robot/1" not in injector.stopped and "robot/1" not in faulted
        first = p.proc.pid

        def no_start(_p):
            raise OSError("no such file")

        monkeypatch.setattr(injector_mod, "spawn", no_start)
        injector.request(Control("fault", args={"spec": "restart robot 1", "id": "again"}))
        assert p.proc.pid == first and p.proc.poll() is not None  # killed, and not started again
        assert "robot/1" in faulted
    finally:
        if p.proc.poll() is None:
            p.proc.kill()
            p.proc.wait()


def test_a_request_that_finds_its_node_dead_under_on_death_abort_ends_the_run_and_is_answered(tmp_path):
    """``faults kill robot 1`` on a robot that had died on its own, with ``--on-death abort``: the
    death aborts the run (the request does not swallow it), and the command line hears why."""
    import sys

    from common.wire.messages import Control
    from orchestration.cluster import ClusterOptions
    from orchestration.injector import Injector
    from orchestration.processes import Abort, NodeProcess, spawn

    class AbortingDeaths:  # Deaths under --on-death abort, reduced to what the injector calls
        def died(self, p, now):
            raise Abort([f"{p.name} died; --on-death abort"])

        def cancel(self, name):
            pass

    keys, sink = Keys(), _Sink()
    p = NodeProcess("robot/1", [sys.executable, "-c", "pass"], tmp_path / "r1.log")
    spawn(p)
    p.proc.wait()  # it died on its own
    injector = Injector(scen(), ClusterOptions(out=tmp_path, on_death="abort"), keys, sink, {"robot/1": p}, [], set(),
                        faults.FaultMonitor(keys, 5), None, (), tmp_path, [p])
    injector.deaths = AbortingDeaths()
    with pytest.raises(Abort, match="robot/1 died"):
        injector.request(Control("fault", args={"spec": "kill robot 1", "id": "k"}))
    (key, answer), = sink.sent
    assert key == keys.fault_log and answer.args["ok"] is False and answer.args["id"] == "k"
    assert answer.args["error"].startswith("the run is ending: robot/1 died")


def test_fault_command_line_status_tells_a_stopped_node(tmp_path, capsys):
    """Not "running" for a SIGSTOPped node: the pid exists, but its state in /proc is T."""
    import signal

    from orchestration.processes import process_state

    frozen = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        frozen.send_signal(signal.SIGSTOP)
        for _ in range(100):  # the stop is delivered asynchronously
            if process_state(frozen.pid) == "stopped":
                break
            time.sleep(0.01)
        (tmp_path / "cluster.json").write_text(json.dumps({
            "launcher_pid": os.getpid(), "n": 2, "prefix": "rt", "endpoints": ["tcp/127.0.0.1:1"],
            "processes": {"robot/0": {"pid": frozen.pid}, "robot/1": {"pid": os.getpid()}, "base/0": {"pid": None}}}))
        assert faults.main(["--run", str(tmp_path), "status"]) == 0
        table = dict(line.split(maxsplit=1) for line in capsys.readouterr().out.splitlines()[:-1])
        assert table == {"base/0": "pid None  not running", "robot/0": f"pid {frozen.pid}  stopped",
                         "robot/1": f"pid {os.getpid()}  running"}
    finally:
        frozen.kill()
        frozen.wait()


def test_the_fault_command_whose_reader_went_early_keeps_its_exit_code(tmp_path):
    """`python -m orchestration.faults --run R status | head -1`: a BrokenPipeError traceback and
    exit code 1, which also means "the launcher did not answer" (a script would send a fault it
    applied again). Its report ends where the reader went; the exit code is its own."""
    (tmp_path / "cluster.json").write_text(json.dumps({
        "launcher_pid": os.getpid(), "n": 2, "prefix": "rt", "endpoints": ["tcp/127.0.0.1:1"],
        "processes": {f"robot/{i}": {"pid": os.getpid()} for i in range(40)}}))
    r, w = os.pipe()
    os.close(r)  # the reader has gone before the first line
    try:
        res = subprocess.run([sys.executable, "-m", "orchestration.faults", "--run", str(tmp_path), "status"],
                             cwd=ROOT, stdout=w, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(w)
    assert res.returncode == 0 and res.stderr == "", res.stderr


def test_the_fault_command_on_a_folder_without_a_cluster_says_so_in_words(tmp_path):
    """Not "[Errno 2] No such file or directory: '.../cluster.json'"."""
    res = subprocess.run([sys.executable, "-m", "orchestration.faults", "--run", str(tmp_path / "nowhere"), "status"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip() == (f"no running cluster in {tmp_path / 'nowhere'}: no cluster.json there "
                                  "(is it the run folder of a cluster?)")


# --- the injector on its own (no cluster) -----------------------------------------------------------
class _CountingTransport:
    """The launcher's transport as the injector uses it: puts counted; each poll lets the team
    (the monitor's clock) move on one epoch, as the recorder sees epochs during a burst."""

    def __init__(self, monitor):
        self.monitor, self.raw = monitor, []

    def publish_raw(self, key, data):
        self.raw.append(key)

    def publish(self, key, msg):
        self.raw.append(key)

    def poll(self, timeout):
        self.monitor.epoch += 1


def _injector(tmp_path, by_name=None):
    from orchestration.cluster import ClusterOptions
    from orchestration.injector import Injector

    sc = scen()
    monitor = faults.FaultMonitor(Keys(), sc.team.n, sc.time.T)
    transport = _CountingTransport(monitor)
    inj = Injector(sc, ClusterOptions(out=tmp_path), Keys(), transport, by_name or {}, [], set(), monitor, None,
                   ("tcp/127.0.0.1:1",), tmp_path, [])
    return inj, monitor, transport


def test_a_junk_burst_is_put_a_slice_per_turn_and_recorded_at_the_epoch_it_was_applied(tmp_path):
    """A fuzz burst put in one go held the launcher's loop 5-6 s (fuzz 2000), which took itself
    for suspended, held back the faults due after it, and its record named the epoch after the
    burst; now it goes out JUNK_PER_TURN payloads a turn, and is recorded where it was applied."""
    from orchestration.injector import JUNK_PER_TURN

    inj, monitor, transport = _injector(tmp_path)
    monitor.epoch = 60
    rec = inj.apply(faults.parse("at=60 fuzz 100", 5))
    total = 100 * len(fuzz.templates(Keys(), 5))
    assert rec.epoch == 60 and rec.result == {"queued": total, "sent": JUNK_PER_TURN} == {"queued": total,
                                                                                           "sent": len(transport.raw)}
    turns = 1
    while inj.pump_junk():
        turns += 1
    assert rec.result["sent"] == len(transport.raw) == total and turns == -(-total // JUNK_PER_TURN)
    inj.close()


def test_kill_stop_or_cont_of_a_node_that_is_not_running_is_refused_not_recorded(tmp_path):
    """A second 'kill robot 4' was answered ok and recorded, with timings of the first kill's
    repair; stop and cont of a dead node were 'ok' too."""
    import subprocess
    import sys

    from orchestration.processes import NodeProcess

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    node = NodeProcess("robot/4", [], tmp_path / "robot_4.log", dead)
    inj, monitor, _ = _injector(tmp_path, {"robot/4": node})
    inj.faulted.add("robot/4")  # killed by an earlier fault
    for action in ("kill", "stop", "cont"):
        with pytest.raises(ValueError, match=rf"robot/4 is not running \(killed by an earlier fault\): nothing to "
                                             rf"{action}"):
            inj.apply(faults.parse(f"{action} robot 4", 5))
    assert monitor.records == []


def test_a_stop_of_a_stopped_node_and_a_cont_of_a_running_one_are_refused_not_recorded(tmp_path):
    """'at=20 stop robot 2' twice was applied and recorded twice, the repair's timings on the
    second, no-op one; a cont of a running node was recorded too (and could take a later
    rejoin's timings)."""
    import sys

    from orchestration.processes import NodeProcess, process_state, signal_group, spawn

    p = NodeProcess("robot/2", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "r2.log")
    spawn(p)
    inj, monitor, _ = _injector(tmp_path, {"robot/2": p})
    try:
        with pytest.raises(ValueError, match=r"robot/2 is not stopped: nothing to cont"):
            inj.apply(faults.parse("cont robot 2", 5))
        inj.apply(faults.parse("stop robot 2", 5))
        with pytest.raises(ValueError, match=r"robot/2 is stopped already \(by an earlier fault\): nothing to stop"):
            inj.apply(faults.parse("stop robot 2", 5))
        inj.apply(faults.parse("cont robot 2", 5))

        def reach(state: str) -> None:  # signals are delivered asynchronously: a loaded machine takes its time
            deadline = time.monotonic() + 10
            while process_state(p.proc.pid) != state and time.monotonic() < deadline:
                time.sleep(0.01)
            assert process_state(p.proc.pid) == state

        reach("running")
        signal_group(p, signal.SIGSTOP)  # from another shell
        reach("stopped")
        with pytest.raises(ValueError, match=r"stopped already \(by a signal from outside\)"):
            inj.apply(faults.parse("stop robot 2", 5))
        inj.apply(faults.parse("cont robot 2", 5))  # one stopped from outside is thawed
        assert [r.fault for r in monitor.records] == ["stop robot 2", "cont robot 2", "cont robot 2"]
    finally:
        signal_group(p, signal.SIGKILL)
        p.proc.wait()


def test_a_node_a_stop_fault_froze_and_someone_continued_from_another_shell_runs_again(tmp_path):
    """'stop robot 2', then `kill -CONT <pid>` from another shell: the injector trusted its own
    record over /proc, so a later 'stop robot 2' was refused ("stopped already by an earlier
    fault"), a 'cont' was applied to a running node and recorded, and at the run's end the node
    was taken for frozen (no final counters expected of it)."""
    import sys

    from orchestration.processes import NodeProcess, process_state, spawn

    p = NodeProcess("robot/2", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "r2.log")
    spawn(p)
    inj, monitor, _ = _injector(tmp_path, {"robot/2": p})

    def reach(state: str) -> None:  # signals are delivered asynchronously
        deadline = time.monotonic() + 10
        while process_state(p.proc.pid) != state and time.monotonic() < deadline:
            time.sleep(0.01)
        assert process_state(p.proc.pid) == state

    try:
        inj.apply(faults.parse("stop robot 2", 5))
        reach("stopped")
        assert inj.frozen(p) == "fault"
        os.kill(p.proc.pid, signal.SIGCONT)  # from another shell, by pid
        reach("running")
        assert inj.frozen(p) is None and "robot/2" not in inj.stopped
        with pytest.raises(ValueError, match=r"robot/2 is not stopped: nothing to cont"):
            inj.apply(faults.parse("cont robot 2", 5))
        inj.apply(faults.parse("stop robot 2", 5))  # applied: it was running
        reach("stopped")
        assert [r.fault for r in monitor.records] == ["stop robot 2", "stop robot 2"]
    finally:
        _kill_group(p)


def test_a_stop_faults_record_counts_until_proc_can_show_it(tmp_path):
    """Right after the SIGSTOP /proc may still show the node running (it has to be scheduled
    to take the signal, on a loaded host): until /proc has shown it stopped, within STOP_SETTLE,
    the stop's record alone says frozen, so two stop faults in one turn of the launcher are not
    both applied."""
    from types import SimpleNamespace

    from orchestration import injector as injectorlib

    inj, _, _ = _injector(tmp_path, {})
    me = SimpleNamespace(name="robot/2", proc=SimpleNamespace(pid=os.getpid()))  # running, by /proc
    inj.stopped["robot/2"] = time.monotonic() - injectorlib.STOP_SETTLE / 2
    assert inj.frozen(me) == "fault"
    inj.stopped["robot/2"] = time.monotonic() - injectorlib.STOP_SETTLE - 1.0  # never seen stopped, long since
    assert inj.frozen(me) is None and inj.stopped == {}
    # a stop, seen stopped, then a cont fault: a new stop not yet delivered is still its record's
    inj.stopped["robot/2"], inj._seen_stopped = time.monotonic(), {"robot/2"}
    inj._unstop("robot/2")
    inj.stopped["robot/2"] = time.monotonic()
    assert inj.frozen(me) == "fault"


def _kill_group(p) -> None:
    from orchestration.processes import signal_group

    signal_group(p, signal.SIGKILL)
    p.proc.wait()


def test_a_refused_kill_of_a_node_that_died_on_its_own_keeps_its_restart(tmp_path):
    """Under --on-death restart, 'kill robot 4' of a robot that had died on its own (not swept
    yet) is refused, says so, and records that death with its restart still due: the refusal
    used to come after the restart was cancelled (a target so treated ended the run, 'killed
    by a fault; not restarted')."""
    import subprocess
    import sys
    from types import SimpleNamespace

    from orchestration.deaths import Deaths
    from orchestration.processes import NodeProcess

    dead = subprocess.Popen([sys.executable, "-c", "raise SystemExit(7)"])
    dead.wait()
    node = NodeProcess("robot/4", [], tmp_path / "robot_4.log", dead)
    inj, monitor, _ = _injector(tmp_path, {"robot/4": node})
    inj.deaths = Deaths(SimpleNamespace(on_death="restart", max_restarts=5, connect=()), monitor, inj, inj.faulted, {})
    with pytest.raises(ValueError, match=r"robot/4 is not running \(it died on its own, exit code 7\): nothing "
                                         r"to kill"):
        inj.apply(faults.parse("kill robot 4", 5))
    assert [d.node for d in inj.deaths.records] == ["robot/4"] and inj.deaths.pending("robot/4")
    with pytest.raises(ValueError, match=r"it died on its own, exit code 7"):  # swept now: the same answer
        inj.apply(faults.parse("stop robot 4", 5))
    assert inj.deaths.pending("robot/4")
