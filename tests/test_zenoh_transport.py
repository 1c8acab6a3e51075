"""The Zenoh transport over a real router on loopback (multicast scouting off, one port per test)."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from common.transport import zenoh_transport  # noqa: E402
from common.transport.cli import ZenohOptions  # noqa: E402
from common.transport.zenoh_transport import ZenohTransport, check_key, open_session  # noqa: E402
from common.wire import codec  # noqa: E402
from common.wire.keys import Keys  # noqa: E402
from common.wire.messages import Consensus, EpochAck, Measurement, Plan  # noqa: E402
from tests.test_codec import MALFORMED, sample_messages  # noqa: E402

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(60)]

ROOT = Path(__file__).resolve().parents[1]
_used_ports: set[int] = set()


def free_port() -> int:
    """A loopback TCP port below the ephemeral range (32768) that nobody is listening on."""
    rng = random.Random(os.getpid() * 7919 + time.monotonic_ns())
    for _ in range(200):
        port = rng.randrange(20000, 32000)
        if port in _used_ports:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _used_ports.add(port)
        return port
    raise RuntimeError("no free port")


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router(endpoint):
    """An in-process router session (the same thing orchestration.router runs)."""
    session = open_session(ZenohOptions(mode="router", listen=(endpoint,)))
    yield endpoint
    session.close()


@pytest.fixture
def pair(router):
    opts = ZenohOptions(connect=(router,))
    a = ZenohTransport(opts, name="a")
    b = ZenohTransport(opts, name="b")
    yield a, b
    a.close()
    b.close()


def drain_quiet(t, quiet: float = 0.3, limit: float = 5.0) -> None:
    """Dispatch until nothing has arrived for ``quiet`` seconds (late copies of a settling loop)."""
    deadline = time.monotonic() + limit
    last = time.monotonic()
    while time.monotonic() - last < quiet and time.monotonic() < deadline:
        if t.poll(0.05):
            last = time.monotonic()


def poll_until(transports, cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for t in transports:
            t.poll(0.02)
        if cond():
            return True
    return False


def settle_subscription(a: ZenohTransport, b: ZenohTransport, key_b: str, got: list) -> None:
    """Joining is racy (DESIGN.md): ping until b's subscription demonstrably receives a's puts."""
    probe = EpochAck(k=0, plan_ver=-1)
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        a.publish(key_b, probe)
        poll_until([b], lambda: bool(got), 0.1)
    assert got, "subscription never became live"
    time.sleep(0.05)
    b.poll(0.0)
    got.clear()


# --- pure checks --------------------------------------------------------------------------------
def test_check_key_matches_layout():
    k = Keys("rt")
    cons = Consensus.of_arrays(plan_ver=0, k=1, l=0, sender=2, receiver=3, omega=np.eye(2), q=np.zeros(2))
    check_key(k.link(2, 3), cons)
    with pytest.raises(codec.DecodeError, match="sender"):
        check_key(k.link(1, 3), cons)
    with pytest.raises(codec.DecodeError, match="expected Plan"):
        check_key(k.plan, cons)
    meas = Measurement(k=0, robot=4, z=None, R=np.eye(2))
    check_key(k.measurement(4), meas)
    with pytest.raises(codec.DecodeError):
        check_key(k.measurement(5), meas)
    with pytest.raises(codec.DecodeError):
        check_key("rt/target/meas/04", meas)
    check_key("other/anything", meas)  # outside the prefix: not checked
    check_key("rt/unknown/key", meas)  # not in the layout: not checked


def test_options_defaults_and_argv_round_trip():
    import argparse

    from common.transport.cli import DEFAULT_ENDPOINT, add_zenoh_args, zenoh_options

    assert ZenohOptions().effective_connect() == (DEFAULT_ENDPOINT,)
    assert ZenohOptions(mode="router").effective_listen() == (DEFAULT_ENDPOINT,)
    opts = ZenohOptions(connect=("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"), prefix="run7",
                        open_timeout=3.0)
    parser = add_zenoh_args(argparse.ArgumentParser())
    assert zenoh_options(parser.parse_args(opts.to_argv())) == opts
    with pytest.raises(ValueError):
        ZenohOptions(mode="bogus")


# --- over a router ------------------------------------------------------------------------------
def test_open_fails_clearly_without_router(endpoint):
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match="could not open") as err:
        ZenohTransport(ZenohOptions(connect=(endpoint,), open_timeout=0.3))
    assert time.monotonic() - t0 < 5
    assert ".rs:" not in str(err.value) and "Unable to connect" in str(err.value)  # zenoh's words, not its source


def test_client_waits_for_a_late_router(endpoint):
    """Nodes may start before the router: opening retries until it is up."""
    proc = subprocess.Popen([sys.executable, "-c", (
        "import time, sys; time.sleep(0.8); "
        "from orchestration.router import main; from common.transport.cli import ZenohOptions, StopFlag; "
        f"sys.exit(main(ZenohOptions(mode='router', listen=('{endpoint}',))))")],
        cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        t = ZenohTransport(ZenohOptions(connect=(endpoint,), open_timeout=15))
        t.close()
    finally:
        _stop(proc)


def test_every_message_type_round_trips(pair):
    a, b = pair
    keys = Keys("rt")
    got: list = []
    b.subscribe("raw/**", lambda k, m: got.append((k, m)))
    settle_subscription(a, b, "raw/probe", got)
    sent = [(f"raw/{i}", m) for i, m in enumerate(sample_messages())]
    for key, msg in sent:
        a.publish(key, msg)
    assert poll_until([b], lambda: len(got) >= len(sent))
    assert [k for k, _ in got] == [k for k, _ in sent]  # one publisher session: in order
    for (_, m), (_, back) in zip(sent, got):
        assert codec.messages_equal(m, back)
    assert b.stats.malformed == 0
    # the same through the real key layout (type and id checks on)
    got.clear()
    b.subscribe(keys.links_to(1), lambda k, m: got.append((k, m)))
    settle_subscription(a, b, "raw/probe", got)
    cons = Consensus.of_arrays(plan_ver=0, k=3, l=1, sender=0, receiver=1, omega=np.eye(4), q=np.ones(4))
    a.publish(keys.link(0, 1), cons)
    assert poll_until([b], lambda: any(k == keys.link(0, 1) for k, _ in got))
    assert codec.messages_equal([m for k, m in got if k == keys.link(0, 1)][0], cons)


def test_malformed_bytes_are_counted_not_fatal(pair):
    a, b = pair
    keys = Keys("rt")
    got: list = []
    b.subscribe("rt/**", lambda k, m: got.append((k, m)))
    settle_subscription(a, b, keys.ack, got)
    for _name, data in sorted(MALFORMED.items()):
        a.publish_raw(keys.link(0, 1), data)
    a.publish(keys.plan, EpochAck(k=1, plan_ver=0))  # valid message, wrong key
    a.publish(keys.link(0, 1), Consensus.of_arrays(plan_ver=0, k=1, l=0, sender=2, receiver=1,
                                         omega=np.eye(2), q=np.zeros(2)))  # spoofed sender
    a.publish(keys.ack, EpochAck(k=9, plan_ver=1))  # and a good one afterwards
    expected = len(MALFORMED) + 2
    assert poll_until([b], lambda: b.stats.malformed >= expected and got)
    assert b.stats.malformed == expected
    assert b.malformed_by_key() == {keys.link(0, 1): len(MALFORMED) + 1, keys.plan: 1}
    assert [m for _, m in got] == [EpochAck(k=9, plan_ver=1)]


def test_liveliness_appears_and_disappears(router):
    opts = ZenohOptions(connect=(router,))
    watcher = ZenohTransport(opts, name="watcher")
    events: list = []
    try:
        early = ZenohTransport(opts, name="early")
        early.declare_liveliness("rt/alive/robot/0")
        time.sleep(0.2)
        watcher.watch_liveliness("rt/alive/**", lambda k, alive: events.append((k, alive)))
        assert poll_until([watcher], lambda: ("rt/alive/robot/0", True) in events)  # history
        late = ZenohTransport(opts, name="late")
        late.declare_liveliness("rt/alive/robot/1")
        assert poll_until([watcher], lambda: ("rt/alive/robot/1", True) in events)
        late.close()
        assert poll_until([watcher], lambda: ("rt/alive/robot/1", False) in events)
        early.close()
        assert poll_until([watcher], lambda: ("rt/alive/robot/0", False) in events)
    finally:
        watcher.close()


def test_poll_waits_and_dispatches_in_the_callers_thread(pair):
    import threading

    a, b = pair
    threads: list = []
    b.subscribe("t/x", lambda k, m: threads.append(threading.current_thread()))
    settle_subscription(a, b, "t/x", threads)
    t0 = time.monotonic()
    assert b.poll(0.2) == 0
    assert 0.15 < time.monotonic() - t0 < 1.0
    a.publish("t/x", EpochAck(k=1, plan_ver=0))
    assert b.poll(2.0) == 1
    assert threads == [threading.main_thread()]


def test_link_emulation_delays_and_drops(pair):
    a, b = pair

    class Link:
        def decide(self, key, msg):
            return None if msg.k % 2 else 0.15

    got: list = []
    b.subscribe("t/link", lambda k, m: got.append((m.k, time.monotonic())))
    settle_subscription(a, b, "t/link", got)
    b.link = Link()
    t0 = time.monotonic()
    for k in range(6):
        a.publish("t/link", EpochAck(k=k, plan_ver=0))
    assert poll_until([b], lambda: len(got) == 3)
    assert [k for k, _ in got] == [0, 2, 4]
    assert all(t - t0 >= 0.149 for _, t in got)
    assert b.stats.dropped == 3 and b.stats.delayed == 3


def test_plan_query_for_a_late_joiner(pair):
    a, b = pair
    keys = Keys("rt")
    from common.maths.graphs import line_graph

    plan = Plan(ver=2, activate_at=5, adjacency=line_graph(3), weights=np.full((3, 3), 1 / 3))
    a.serve(keys.plan, plan)
    end = time.monotonic() + 5.0
    replies = b.query(keys.plan, timeout=2.0)
    while not replies and time.monotonic() < end:  # until the router knows of a's queryable
        time.sleep(0.05)
        replies = b.query(keys.plan, timeout=2.0)
    assert len(replies) == 1 and codec.messages_equal(replies[0][1], plan)
    plan3 = Plan(ver=3, activate_at=9, adjacency=line_graph(3), weights=np.eye(3))
    a.serve(keys.plan, plan3)
    assert codec.messages_equal(b.query(keys.plan, timeout=2.0)[0][1], plan3)


def test_close_is_idempotent_and_rejects_publish(router):
    t = ZenohTransport(ZenohOptions(connect=(router,)))
    t.subscribe("x/**", lambda k, m: None)
    t.watch_liveliness("x/alive/**", lambda k, a: None)
    t.declare_liveliness("x/alive/me")
    t.publish("x/y", EpochAck(k=0, plan_ver=0))
    t.close()
    t.close()
    assert t.closed
    with pytest.raises(RuntimeError):
        t.publish("x/y", EpochAck(k=0, plan_ver=0))
    assert t.poll(0.0) == 0


# --- processes -----------------------------------------------------------------------------------
def _stop(proc: subprocess.Popen, sig=signal.SIGTERM, timeout=5.0) -> float:
    """Signal the process group, wait; SIGKILL and fail if it does not exit in time."""
    t0 = time.monotonic()
    if proc.poll() is None:
        os.killpg(proc.pid, sig)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out = proc.communicate()[0]
        pytest.fail(f"pid {proc.pid} ignored signal {sig} for {timeout} s; output:\n{out!r}")
    return time.monotonic() - t0


_CLIENT = """
import sys, time
from common.transport.cli import StopFlag, ZenohOptions
from common.transport.zenoh_transport import ZenohTransport
stop = StopFlag()
t = ZenohTransport(ZenohOptions(connect=(sys.argv[1],)), name="child")
t.subscribe("x/**", lambda k, m: None)
t.declare_liveliness("x/alive/child")
try:
    while not stop.is_set():
        t.poll(0.1)
finally:
    t.close()
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_router_shell_and_client_exit_cleanly_on_signal(endpoint, sig):
    procs = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "orchestration.router", "--listen", endpoint],
                                      cwd=ROOT, start_new_session=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
        procs.append(subprocess.Popen([sys.executable, "-c", _CLIENT, endpoint], cwd=ROOT,
                                      start_new_session=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
        watcher = ZenohTransport(ZenohOptions(connect=(endpoint,), open_timeout=15))
        events: list = []
        try:
            watcher.watch_liveliness("x/alive/**", lambda k, a: events.append((k, a)))
            ok = poll_until([watcher], lambda: ("x/alive/child", True) in events, 15)
            if not ok:
                for p in procs:
                    _stop(p, signal.SIGKILL)
                pytest.fail("child never came alive:\n" + "\n".join(
                    repr(p.communicate()[0]) for p in procs))
            # (10 s: a zenoh close on a loaded machine once took longer than 5 s, in a full CI run)
            assert _stop(procs[1], sig, timeout=10) < 10
            assert procs[1].returncode == 0, procs[1].communicate()[0]
            assert poll_until([watcher], lambda: ("x/alive/child", False) in events)
        finally:
            watcher.close()
        assert _stop(procs[0], sig) < 5
        assert procs[0].returncode == 0, procs[0].communicate()[0]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.mark.parametrize("layer", ["raw", "lean", "transport"])
def test_raw_bench_runs_and_leaves_nothing_behind(layer):
    sys.path.insert(0, str(ROOT / "bench"))
    from bench_zenoh_raw import run_bench

    port = free_port()
    res = run_bench(n=3, degree=2, rounds=200, warmup=20, port=port, settle=0.2, timeout=30, layer=layer)
    assert res["rounds_per_s"] > 50 and res["layer"] == layer
    out = subprocess.run(["pgrep", "-f", f"bench_zenoh_raw.py --worker .* --port {port} "], capture_output=True,
                         text=True)
    assert out.stdout.strip() == ""


# --- the hot channel (channel=True) -------------------------------------------------------------
def test_wake_key_is_matched_by_its_key_expression():
    from common.transport.zenoh_transport import wake_key
    from common.wire.keys import key_matches

    for keyexpr in ("rt/link/*/3", "rt/robot/*/heartbeat", "rt/**"):
        key = wake_key(keyexpr)
        assert key is not None and "_wake" in key and key_matches(keyexpr, key)
    assert wake_key("rt/link/2/3") is None


def test_channel_delivers_hot_and_cold_messages_and_counts_malformed(router):
    """The hot subscription goes through zenoh's FIFO channel, the others through callbacks
    that wake a poll blocked on it; wake-ups are neither messages nor malformed."""
    opts = ZenohOptions(connect=(router,))
    with ZenohTransport(opts, name="sender") as a, ZenohTransport(opts, name="hot", channel=True) as b:
        hot, cold = [], []
        b.subscribe("rt/link/*/3", lambda k, m: hot.append(m), hot=True)
        b.subscribe("rt/plan", lambda k, m: cold.append(m))
        assert b._channel is not None
        probe = Consensus.of_arrays(plan_ver=0, k=0, l=0, sender=2, receiver=3, omega=np.eye(2), q=np.zeros(2))
        deadline = time.monotonic() + 5
        while not hot and time.monotonic() < deadline:  # joining is racy (DESIGN.md)
            a.publish("rt/link/2/3", probe)
            b.poll(0.05)
        assert hot, "hot subscription never became live"
        time.sleep(0.1)
        b.poll(0.0)
        hot.clear()
        msgs = [Consensus.of_arrays(plan_ver=0, k=1, l=l, sender=2, receiver=3, omega=np.eye(2) * l,
                                    q=np.full(2, float(l)))
                for l in range(50)]
        for m in msgs:
            a.publish("rt/link/2/3", m)
        a.publish_raw("rt/link/2/3", MALFORMED["omega-nan"])  # wrong type for the key, and NaN
        a.publish_raw("rt/link/2/3", codec.encode(msgs[0]).replace(b"\x02", b"\x05", 1))  # sender 5 on link 2->3
        a.publish_raw("rt/link/_wake/3", b"")  # a stranger's empty put on the wake key: skipped
        assert poll_until([b], lambda: len(hot) == 50 and b.stats.malformed >= 2)
        assert [m.l for m in hot] == list(range(50))  # in order, arrays bit for bit
        assert all(codec.messages_equal(x, y) for x, y in zip(hot, msgs))
        assert b.stats.malformed == 2
        # a cold message wakes a poll that is blocked on the channel, well before the tick
        plan = Plan(ver=1, activate_at=0, adjacency=np.zeros((2, 2), dtype=bool), weights=np.eye(2))
        deadline = time.monotonic() + 5
        while not cold and time.monotonic() < deadline:
            a.publish("rt/plan", plan)
            b.poll(1.0)
        assert cold and cold[0].ver == 1
        # nothing arrives: poll(timeout) returns within the ticker's period of its timeout
        t0 = time.monotonic()
        assert b.poll(0.2) == 0
        assert 0.19 <= time.monotonic() - t0 < 0.2 + 1.0
        assert b.stats.malformed == 2 and len(hot) == 50


def test_channel_hands_both_rules_rounds_to_the_handler_as_messages(router):
    """On the hot key a Consensus of either rule arrives as the message sent, bit for bit, with
    or without link emulation; one that does not fit its key, or is malformed, is counted and
    dropped as on the callback path."""
    opts = ZenohOptions(connect=(router,))
    with ZenohTransport(opts, name="sender") as a, ZenohTransport(opts, name="hot", channel=True) as b:
        msgs = []
        b.subscribe("rt/link/*/3", lambda k, m: msgs.append((k, m)), hot=True)
        probe = Consensus.of_arrays(0, 0, 0, 2, 3, np.eye(2), np.zeros(2))
        deadline = time.monotonic() + 5
        while not msgs and time.monotonic() < deadline:  # joining is racy (DESIGN.md)
            a.publish("rt/link/2/3", probe)
            b.poll(0.05)
        assert msgs, "hot subscription never became live"
        drain_quiet(b)
        msgs.clear()
        rounds = [Consensus.of_arrays(4, 7, l, 2, 3, np.eye(2) * (l + 1), np.full(2, float(l)), 0.25) for l in range(5)]
        hybrid = Consensus.of_arrays(4, 7, 0, 2, 3, np.eye(2), np.zeros(2), 0.0, np.eye(2), np.ones(2), np.ones(4))
        for m in [*rounds, hybrid]:
            a.publish("rt/link/2/3", m)
        # 5 on 2->3
        a.publish_raw("rt/link/2/3", codec.encode(Consensus.of_arrays(4, 7, 0, 5, 3, np.eye(2), np.zeros(2))))
        a.publish_raw("rt/link/2/3", b"\xc1 not msgpack")
        assert poll_until([b], lambda: len(msgs) == 6 and b.stats.malformed == 2)
        assert [k for k, _ in msgs] == ["rt/link/2/3"] * 6
        assert all(type(m) is Consensus and codec.messages_equal(m, sent)
                   for (_, m), sent in zip(msgs, [*rounds, hybrid]))
        reasons = [r for _, r in b.malformed_log]
        assert any("sender=5 does not match key" in r for r in reasons) and any("not msgpack" in r for r in reasons)
        # link emulation decides on the same messages
        b.link = type("Perfect", (), {"decide": staticmethod(lambda key, msg: 0.0)})()
        a.publish("rt/link/2/3", rounds[0])
        assert poll_until([b], lambda: len(msgs) == 7)
        assert codec.messages_equal(msgs[6][1], rounds[0])


def test_channel_poll_stay_dispatches_rounds_until_a_cold_message_or_a_tick(router):
    """poll(stay=True) goes on with hot messages; it returns for a cold one at once, and within
    the ticker's period once the hot ones stop."""
    import threading

    opts = ZenohOptions(connect=(router,))
    with ZenohTransport(opts, name="sender") as a, ZenohTransport(opts, name="hot", channel=True) as b:
        hot, cold = [], []
        b.subscribe("rt/link/*/3", lambda k, m: hot.append(m.l), hot=True)
        b.subscribe("rt/plan", lambda k, m: cold.append(m))
        probe = Consensus.of_arrays(0, 0, 0, 2, 3, np.eye(2), np.zeros(2))
        deadline = time.monotonic() + 5
        while not hot and time.monotonic() < deadline:  # joining is racy (DESIGN.md)
            a.publish("rt/link/2/3", probe)
            b.poll(0.05)
        plan = Plan(ver=1, activate_at=0, adjacency=np.zeros((2, 2), dtype=bool), weights=np.eye(2))
        while not cold and time.monotonic() < deadline:
            a.publish("rt/plan", plan)
            b.poll(0.05)
        assert hot and cold
        drain_quiet(b)
        hot.clear()
        cold.clear()
        for l in range(40):
            a.publish("rt/link/2/3", Consensus.of_arrays(0, 1, l, 2, 3, np.eye(2), np.zeros(2)))
        time.sleep(0.2)  # all forty are in the channel
        t0 = time.monotonic()
        calls = []
        while len(hot) < 40 and len(calls) < 10:
            calls.append(b.poll(5.0, stay=True))
        # one call, then the tick (more only if the ticker ticked while they were being dispatched)
        assert hot == list(range(40)) and sum(calls) == 40 and len(calls) <= 3
        assert time.monotonic() - t0 < 1.0  # about _TICK; far below the timeout on a loaded box
        for l in range(40, 45):
            a.publish("rt/link/2/3", Consensus.of_arrays(0, 1, l, 2, 3, np.eye(2), np.zeros(2)))
        a.publish("rt/plan", Plan(ver=2, activate_at=0, adjacency=np.zeros((2, 2), dtype=bool), weights=np.eye(2)))
        assert poll_until([b], lambda: len(cold) == 1 and len(hot) == 45)
        assert hot == list(range(45))
        # messages that keep coming: the stay still ends about a tick after the call began
        stop = threading.Event()

        def stream() -> None:
            l = 100
            while not stop.is_set():
                a.publish("rt/link/2/3", Consensus.of_arrays(0, 1, l, 2, 3, np.eye(2), np.zeros(2)))
                l += 1
                time.sleep(0.003)  # _STAY_MAX of them take about a second

        sender = threading.Thread(target=stream)
        sender.start()
        try:
            assert poll_until([b], lambda: len(hot) > 50)
            t0 = time.monotonic()
            n = b.poll(5.0, stay=True)
            # it ended at the tick (50 ms: a dozen messages or so), not at _STAY_MAX (about a second
            # of them) nor at the timeout
            assert 0 < n < zenoh_transport._STAY_MAX, n
            assert time.monotonic() - t0 < 1.0
        finally:
            stop.set()
            sender.join()
        drain_quiet(b)
        t0 = time.monotonic()
        assert b.poll(0.2, stay=True) == 0  # nothing comes: the timeout holds
        assert 0.19 <= time.monotonic() - t0 < 0.2 + 1.0


def test_channel_poll_releases_a_held_message_when_it_is_due_not_at_the_next_tick(router, monkeypatch):
    """Link emulation holds a hot message back by 2 ms: a poll blocked on the channel is woken
    when it is due (the ticker sets out for that time), not at the ticker's next tick; and a poll
    that gets nothing returns at its timeout's end, not at the tick after it. With a 120 ms tick
    (the ticker reads it as it runs), so that a loaded machine has 48 ms of room, not 20, below
    the threshold that tells the right time from the wrong one."""
    monkeypatch.setattr(zenoh_transport, "_TICK", 0.12)
    tick = zenoh_transport._TICK
    opts = ZenohOptions(connect=(router,))
    with ZenohTransport(opts, name="sender") as a, ZenohTransport(opts, name="hot", channel=True) as b:
        hot: list = []
        b.subscribe("rt/link/*/3", lambda k, m: hot.append(time.monotonic()), hot=True)
        probe = Consensus.of_arrays(0, 0, 0, 2, 3, np.eye(2), np.zeros(2))
        deadline = time.monotonic() + 5
        while not hot and time.monotonic() < deadline:  # joining is racy (DESIGN.md)
            a.publish("rt/link/2/3", probe)
            b.poll(0.05)
        assert hot
        drain_quiet(b)

        class Delay:
            def decide(self, key, msg):
                return 0.002

        b.link = Delay()
        waits = []
        for l in range(20):
            hot.clear()
            time.sleep(tick * (0.26 * l % 1.0))  # published at different phases of the ticker's period
            t0 = time.monotonic()
            a.publish("rt/link/2/3", Consensus.of_arrays(0, 1, l, 2, 3, np.eye(2), np.zeros(2)))
            while not hot and time.monotonic() < t0 + 1.0:
                b.poll(1.0)
            assert hot, f"message {l} never came"
            waits.append(hot[0] - t0)
        assert b.stats.delayed == 20
        assert min(waits) >= 0.002  # held for its delay
        # due at 2 ms plus the trip; released at the next tick instead, the median would be about
        # tick / 2 + 2 ms (62 ms): 0.4 tick (48 ms) leaves a loaded machine room on both sides
        assert sorted(waits)[len(waits) // 2] < 0.4 * tick, waits
        late = []
        timeout = 2.4 * tick  # a few ticks come and go while it waits
        for i in range(9):
            time.sleep(tick * (0.22 * i % 1.0))
            t0 = time.monotonic()
            assert b.poll(timeout) == 0
            late.append(time.monotonic() - t0 - timeout)
        # returned at its timeout's end, not at the tick after it (then about tick / 2 late)
        assert min(late) >= -1e-3 and sorted(late)[len(late) // 2] < 0.4 * tick, late


class _FakeSample:
    def __init__(self, key: str, data: bytes):
        self.key_expr, self.payload = key, self

    def to_bytes(self) -> bytes:
        return b""


class _RacingQueue:
    """The callbacks' queue, with a callback's item landing right after poll's drain found it
    empty (before poll marks itself asleep, so that callback sends no wake-up)."""

    def __init__(self, item):
        self.item, self.items, self.calls = item, [], 0

    def empty(self) -> bool:
        self.calls += 1
        if self.calls == 1:
            self.items.append(self.item)  # the race: in right after the drain looked
            return True
        return not self.items

    def get_nowait(self):
        return self.items.pop(0)

    def put(self, item) -> None:
        self.items.append(item)


class _Channel:
    def __init__(self, queue, on_recv=None):
        self.queue, self.on_recv, self.recv_calls, self.blocked_with_pending = queue, on_recv, 0, False

    def try_recv(self):
        return None

    def recv(self):
        self.recv_calls += 1
        self.blocked_with_pending |= bool(self.queue.items) if hasattr(self.queue, "items") else not self.queue.empty()
        if self.on_recv is not None:
            self.on_recv()
        return _FakeSample("rt/link/_wake/3", b"")


class _Session:
    def __init__(self):
        self.puts = []

    def put(self, key, data, **kw):
        self.puts.append(key)


def test_channel_poll_never_blocks_with_a_queued_message():
    """An item a callback queues between poll's drain and its going to sleep is dispatched at
    once: poll looks at the queue again after marking itself asleep, before it blocks."""
    session = _Session()
    t = ZenohTransport(session=session, own_session=False, channel=True, name="fake")
    got = []
    t._wake_key = "rt/link/_wake/3"
    t._queue = _RacingQueue((0, lambda k, m: got.append(m), "rt/plan", "plan", 0.0))
    t._channel = _Channel(t._queue)
    try:
        assert t.poll(1.0) == 1 and got == ["plan"]
        assert not t._channel.blocked_with_pending and t._channel.recv_calls == 0
        assert session.puts == []  # no wake-up was needed
    finally:
        t.close()


def test_channel_poll_is_woken_by_a_message_queued_while_it_blocks():
    """A callback's message while poll is blocked wakes it (one wake-up) and is dispatched at
    once; wake-ups are sent only while poll is blocked."""
    session = _Session()
    t = ZenohTransport(session=session, own_session=False, channel=True, name="fake")
    got = []
    t._wake_key = "rt/link/_wake/3"
    item = (0, lambda k, m: got.append(m), "rt/plan", "plan", 0.0)
    t._channel = _Channel(t._queue, on_recv=lambda: t._enqueue(item))  # a callback while poll blocks
    try:
        assert t.poll(1.0) == 1 and got == ["plan"]
        assert t._channel.recv_calls == 1 and not t._channel.blocked_with_pending
        assert session.puts == [t._wake_key]  # the callback woke the blocked poll
        t._enqueue((0, lambda k, m: got.append(m), "rt/plan", "again", 0.0))  # poll not blocked: no wake-up
        assert session.puts == [t._wake_key]
        assert t.poll(1.0) == 1 and got == ["plan", "again"]
        assert t._channel.recv_calls == 1  # dispatched from the queue, without blocking
    finally:
        t.close()


def test_channel_poll_zero_drains_what_the_channel_holds():
    """poll(0) dispatches every sample already in the channel, past wake-ups and malformed ones."""
    t = ZenohTransport(session=_Session(), own_session=False, channel=True, name="fake")
    got = []
    t._wake_key = "rt/link/_wake/3"
    t._channel_handler = lambda k, m: got.append(m.l)

    class _Held:
        def __init__(self, samples):
            self.samples = samples

        def try_recv(self):
            return self.samples.pop(0) if self.samples else None

        def recv(self):  # pragma: no cover - poll(0) must not block
            raise AssertionError("poll(0) blocked")

    class _Sample:
        def __init__(self, key, data):
            self.key_expr, self.payload, self.data = key, self, data

        def to_bytes(self):
            return self.data

    good = [codec.encode(Consensus.of_arrays(0, 1, l, 2, 3, np.eye(2), np.zeros(2))) for l in range(3)]
    t._channel = _Held([_Sample(t._wake_key, b""), _Sample("rt/link/2/3", good[0]),
                        _Sample("rt/link/2/3", b"\xc1"), _Sample("rt/link/2/3", good[1]),
                        _Sample("rt/link/2/3", good[2])])
    try:
        assert t.poll(0.0) == 3 and got == [0, 1, 2] and t.stats.malformed == 1
        assert t.poll(0.0) == 0
    finally:
        t.close()


_POLICIES = """
import json, os, sys, time
from common.transport.cli import ZenohOptions
from common.transport.zenoh_transport import ZenohTransport
t = ZenohTransport(ZenohOptions(connect=(sys.argv[1],), open_timeout=15))
def names():
    return {open(f"/proc/self/task/{tid}/comm").read().strip(): int(tid) for tid in os.listdir("/proc/self/task")}
deadline = time.monotonic() + 5
key = 0
while "tx-0" not in names() and time.monotonic() < deadline:  # zenoh may start it after open
    time.sleep(0.05)
t.publish_raw(f"x/{key}", b"1")  # declaring a publisher looks at the threads again
out = {}
for tid in os.listdir("/proc/self/task"):
    name = open(f"/proc/self/task/{tid}/comm").read().strip()
    out.setdefault(name, set()).add(os.sched_getscheduler(int(tid)))
t.close()
print(json.dumps({k: sorted(v) for k, v in out.items()}))
"""


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="SCHED_BATCH is Linux only")
@pytest.mark.parametrize("setting", ["default", "off"])
def test_sender_threads_run_as_batch_threads_unless_turned_off(router, setting):
    import json

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("RT_SCHED_BATCH", None)
    if setting == "off":
        env["RT_SCHED_BATCH"] = "0"
    out = subprocess.run([sys.executable, "-c", _POLICIES, router], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    policies = json.loads(out.stdout.strip().splitlines()[-1])
    senders = {name: p for name, p in policies.items() if name.startswith(("tx-", "app-"))}
    assert "tx-0" in senders and "app-0" in senders  # zenoh names its runtime threads so (ZENOH_RUNTIME)
    expected = os.SCHED_BATCH if setting == "default" else os.SCHED_OTHER
    assert all(p == [expected] for p in senders.values()), policies
    others = [p for name, ps in policies.items() if not name.startswith(("tx-", "app-")) for p in ps]
    assert set(others) == {os.SCHED_OTHER}  # the rest (the Python threads, net, rx when up): normal


def test_two_subscriptions_on_one_key_expression_share_one_decode(pair, monkeypatch):
    """Two nodes on one transport (the launcher's recorder and fault monitor) subscribed to the
    same key expression: both get every message, decoded once."""
    a, b = pair
    first, second, probes = [], [], []
    b.subscribe("rt/plan", lambda k, m: first.append(m.ver))
    b.subscribe("rt/plan", lambda k, m: second.append(m.ver))
    assert len(b._subscribers) == 1
    plan = Plan(ver=1, activate_at=0, adjacency=np.zeros((2, 2), dtype=bool), weights=np.eye(2))
    deadline = time.monotonic() + 5
    while not first and time.monotonic() < deadline:  # joining is racy (DESIGN.md)
        a.publish("rt/plan", plan)
        b.poll(0.05)
    assert first and second
    drain_quiet(b)  # the settling loop's extra copies
    decode = codec.decode
    monkeypatch.setattr(codec, "decode", lambda data: probes.append(1) or decode(data))
    first.clear()
    second.clear()
    for ver in range(2, 7):
        a.publish("rt/plan", Plan(ver=ver, activate_at=0, adjacency=np.zeros((2, 2), dtype=bool), weights=np.eye(2)))
    assert poll_until([b], lambda: len(first) == 5 and len(second) == 5)
    assert first == second == [2, 3, 4, 5, 6] and len(probes) == 5


def test_a_burst_of_malformed_messages_on_many_keys_is_counted_in_full_and_logged_in_a_few_lines(caplog):
    """A fuzz burst puts bad payloads on every key: each one is counted (per key and in all), but
    the log gets at most _LOG_TOTAL lines of them and one saying so, not twenty per key."""
    zt = zenoh_transport
    t = ZenohTransport(session=_Session(), own_session=False, name="burst")
    try:
        with caplog.at_level("WARNING", logger=zt.__name__):
            for i in range(2000):
                assert t._message_of(f"rt/robot/{i % 50}/heartbeat", b"\xc1") is None
        assert t.stats.malformed == 2000 and sum(t.malformed_by_key().values()) == 2000
        lines = [r.getMessage() for r in caplog.records if r.name == zt.__name__]
        assert zt._LOG_TOTAL <= len(lines) <= zt._LOG_TOTAL + 1
        assert sum("more are counted" in line for line in lines) == 1
    finally:
        t.close()


def test_the_launchers_transport_logs_five_malformed_messages_then_only_counts(caplog):
    """The launcher's log is the user's terminal: its recorder logs LAUNCHER_MALFORMED_LINES of a
    burst and one line saying so, and still counts every message."""
    from orchestration.cluster import LAUNCHER_MALFORMED_LINES

    zt = zenoh_transport
    t = ZenohTransport(session=_Session(), own_session=False, name="launcher", log_malformed=LAUNCHER_MALFORMED_LINES)
    try:
        with caplog.at_level("WARNING", logger=zt.__name__):
            for i in range(300):
                assert t._message_of(f"rt/robot/{i % 6}/heartbeat", b"\xc1") is None
        assert t.stats.malformed == 300
        lines = [r.getMessage() for r in caplog.records if r.name == zt.__name__]
        assert len(lines) == LAUNCHER_MALFORMED_LINES + 1 == 6
        assert lines[-1].startswith("launcher: 5 malformed messages logged; more are counted")
    finally:
        t.close()


# --- a close that hangs ---------------------------------------------------------------------------
_HANGING_CLOSE = """
import sys, time
from common.transport.cli import close_watchdog
print("closing", flush=True)
with close_watchdog(0.3):
    time.sleep(30)  # a zenoh close that never returns
print("never", flush=True)
"""


def test_a_close_that_hangs_dumps_the_stacks_then_ends_with_its_own_signal():
    """faulthandler alone exited with code 1 (a failure of the run, to the launcher); now the
    stacks at the watchdog's time, then SIGALRM 1 s later, from the kernel, whatever Python does."""
    from common.transport.cli import CLOSE_HUNG_SIGNAL

    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-c", _HANGING_CLOSE], cwd=ROOT, capture_output=True, text=True, timeout=20)
    took = time.monotonic() - t0
    assert res.returncode == -CLOSE_HUNG_SIGNAL, (res.returncode, res.stderr)
    assert "Timeout (0:00:00.300000)!" in res.stderr and "time.sleep(30)" not in res.stdout
    assert "never" not in res.stdout and took < 10


def test_a_close_in_time_leaves_no_timer_behind():
    from common.transport.cli import close_watchdog

    before = signal.getsignal(signal.SIGALRM)
    with close_watchdog(0.2):
        pass
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0) and signal.getsignal(signal.SIGALRM) == before
    time.sleep(1.5)  # no alarm comes 1.2 s on (it would end this test run)


def test_a_close_watchdog_without_its_dump_thread_still_guards_the_close(monkeypatch, caplog):
    """Under a memory limit (ulimit -v) faulthandler cannot start its thread: close_watchdog raised
    'RuntimeError: unable to start watchdog thread' before the session's close, so the node left
    its session open, hung at exit and was SIGKILLed after the launcher's grace, its traceback in
    the run's failure lines. Now the timer alone guards the close, and it says so in the log."""
    import faulthandler

    from common.transport import cli

    def no_thread(*args, **kwargs):
        raise RuntimeError("unable to start watchdog thread")

    monkeypatch.setattr(faulthandler, "dump_traceback_later", no_thread)
    with caplog.at_level("WARNING"):
        with cli.close_watchdog(5.0):
            assert 5.0 < signal.getitimer(signal.ITIMER_REAL)[0] <= 6.0  # the kernel's timer is set
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert "no stack dump if the close hangs: unable to start watchdog thread" in caplog.text


def test_the_launcher_notes_a_node_whose_close_hung_and_fails_nothing(tmp_path):
    """A node ended by its close watchdog after the run's work was done is a note, not a failure."""
    from common.transport.cli import CLOSE_HUNG_SIGNAL
    from orchestration.processes import NodeProcess, stop_all

    script = ("import signal, time\n"
              f"signal.signal(signal.SIGTERM, lambda *a: signal.raise_signal({int(CLOSE_HUNG_SIGNAL)}))\n"
              "print('up', flush=True)\n"
              "time.sleep(30)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, start_new_session=True)
    assert proc.stdout.readline().strip() == "up"
    node = NodeProcess("robot/1", [], tmp_path / "robot_1.log", proc)
    failures, notes = [], []
    stop_all([node], failures, notes)
    proc.stdout.close()
    assert failures == [] and node.exit_code == -CLOSE_HUNG_SIGNAL
    assert notes == [f"the zenoh session of robot/1 did not close within 3 s of the end: its watchdog ended it "
                     f"(SIGALRM; every thread's stack is in {tmp_path / 'robot_1.log'}); what the run recorded is "
                     "complete"]


@pytest.mark.parametrize("value", [float("nan"), -1.0])
def test_an_open_timeout_that_is_not_a_number_of_seconds_is_refused(value):
    # NaN passed the '< 0' check and made the retry deadline one that never comes: a node given
    # --open-timeout nan waited for its router forever
    with pytest.raises(ValueError, match="--open-timeout"):
        ZenohOptions(open_timeout=value)


def test_a_node_stopped_while_it_waits_for_its_router_stops_at_once(endpoint):
    """SIGINT or SIGTERM (the StopFlag) during the retries ends them: it was seen only once the
    session was open, so Ctrl-C on a node started before its router waited out --open-timeout."""
    from common.scenario import config
    from common.transport.cli import StopFlag
    from common.transport.shell import EXIT_OK, run_node

    stop = StopFlag(signals=())
    stop.set()  # as the handler does; the flag is asked before each retry
    t0 = time.monotonic()
    code = run_node("robot", 0, None, config.load(), ZenohOptions(connect=(endpoint,), open_timeout=20), stop=stop)
    assert code == EXIT_OK and time.monotonic() - t0 < 5


def test_a_router_stopped_while_its_port_is_taken_stops_at_once():
    """As a node: a signal during the router's retries to listen ends them (it waited out
    --open-timeout, then said it could not open a session, exit 1)."""
    from common.transport.cli import StopFlag
    from orchestration.router import main

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        stop = StopFlag(signals=())
        stop.set()
        t0 = time.monotonic()
        code = main(ZenohOptions(mode="router", listen=(f"tcp/127.0.0.1:{busy.getsockname()[1]}",), open_timeout=20),
                    stop=stop)
    assert code == 0 and time.monotonic() - t0 < 5


def test_a_node_started_by_hand_whose_id_is_alive_already_is_refused(router, capfd):
    """A second ``python -m robot_agent --id 0`` on one router and prefix (robots started by hand,
    one id typed twice) ran beside the first: both published robot 0's heartbeats and consensus
    values, the launcher counted one node and the run's figures changed with nothing said. It is
    refused on one line (exit code 2) before it declares a token; a node the launcher started
    (``parent_pid``) is not asked."""
    from common.scenario import config
    from common.transport.cli import StopFlag
    from common.transport.shell import EXIT_USAGE, run_node

    first = ZenohTransport(ZenohOptions(connect=(router,)), name="first")
    stop = StopFlag(signals=())
    timer = threading.Timer(5.0, stop.set)  # a node that runs (as it did) is stopped, not waited on forever
    try:
        first.declare_liveliness(Keys("rt").alive("robot", 0))
        timer.start()
        code = run_node("robot", 0, None, config.load(), ZenohOptions(connect=(router,), open_timeout=5), stop=stop)
        assert code == EXIT_USAGE  # a node that ran until the timer stopped it exits otherwise (no timing: load)
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert err[0].startswith(f"robot: bad configuration: --id: robot/0 is alive already at {router}"), err
    finally:
        timer.cancel()
        first.close()


def test_the_open_timeout_bounds_a_port_that_accepts_and_never_answers():
    """A port that accepts TCP and stays silent (another program's) held --open-timeout 1 for
    10.7 s, zenoh's own handshake timeout, and then said "within 1.0 s"."""
    from tests.conftest import silent_listener

    with silent_listener() as (port, accepted):
        t0 = time.monotonic()
        with pytest.raises(ConnectionError, match=r"within 1\.0 s"):
            open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), open_timeout=1.0))
        took = time.monotonic() - t0
        assert accepted and took < 3.0, took  # it did connect, and gave up about when it said
