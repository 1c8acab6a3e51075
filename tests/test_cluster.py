"""The whole team over Zenoh, one OS process per node: equivalence with the in-memory run, real
processes, delay and loss, malformed messages, clean exit, and network namespaces."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")

from common.scenario import config  # noqa: E402
from common.transport import placement  # noqa: E402
from common.transport.cli import ZenohOptions  # noqa: E402
from common.wire.keys import Keys, key_matches  # noqa: E402
from orchestration.cluster import node_argv, node_names  # noqa: E402
from orchestration.engine import run_in_memory  # noqa: E402
from orchestration.preflight import free_port  # noqa: E402
from orchestration.rundb import loads, open_existing  # noqa: E402
from tests.cluster_runs import last_epoch, leftover_nodes, run_or_fail  # noqa: E402

pytestmark = [pytest.mark.zenoh, pytest.mark.slow, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[1]


def scenario_n5(**over) -> config.Scenario:
    base = {"time": {"T": 60}, "deterioration": {"every": 20}, "reconfig": {"strategy": "greedy"}}
    for k, v in over.items():
        base.setdefault(k, {}).update(v)
    return config.load("paper-n5", base)


def _run(tmp_path_factory, name: str, scenario: config.Scenario, **opts):
    return run_or_fail(scenario, tmp_path_factory.mktemp(name), **opts)


@pytest.fixture(scope="module")
def memory_run():
    return run_in_memory(scenario_n5())


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    # pinned whatever the machine (on a big one "auto" would not pin): the equivalence holds pinned
    from common.transport import wakeup

    bounds: list[int | None] = []  # the kernel's CPU wake-up latency bound, read as epochs come in
    result = _run(tmp_path_factory, "lockstep", scenario_n5(), pin_cpus="on",
                  on_epoch=lambda k: bounds.append(wakeup.current_bound()) if k % 20 == 0 else None)
    result.bounds_during_run = bounds
    return result


def assert_same_run(zenoh_db_path: Path, memory_db, tol: float = 1e-9) -> None:
    z = open_existing(zenoh_db_path)
    try:
        ez, em = z.estimates(), memory_db.estimates()
        assert ez.shape == em.shape
        assert np.max(np.abs(ez - em)) <= tol
        pz, pm = z.per_epoch("trace_P"), memory_db.per_epoch("trace_P")
        assert np.max(np.abs(pz - pm)) <= tol
        key = ("ver", "activate_at", "epoch", "robot", "strategy", "adjacency", "positions")
        plans_z = [tuple(p[k] for k in key) for p in z.plans()]
        plans_m = [tuple(p[k] for k in key) for p in memory_db.plans()]
        assert plans_z == plans_m
        for pa, pb in zip(z.plans(), memory_db.plans()):
            assert np.max(np.abs(loads(pa["weights"]) - loads(pb["weights"]))) <= tol
        ev = ("k", "robot", "status", "plan_ver")
        assert [tuple(e[k] for k in ev) for e in z.events()] == [tuple(e[k] for k in ev) for e in memory_db.events()]
        assert z.table("truth", "k") == memory_db.table("truth", "k")
        assert z.table("measurements", "k, robot") == memory_db.table("measurements", "k, robot")
    finally:
        z.conn.close()


# --- acceptance: equivalence -------------------------------------------------------------------
def test_zenoh_run_equals_in_memory_run(lockstep_run, memory_run):
    assert lockstep_run.epochs == 60
    assert len(memory_run.db.plans()) >= 3  # the initial plan and one per event: plans did change
    assert_same_run(lockstep_run.db_path, memory_run.db)


def test_lockstep_with_loss_over_zenoh_equals_in_memory_and_never_waits_out_a_lost_value(tmp_path_factory):
    """10 % Bernoulli loss on every link, lockstep: each robot's link emulator tells its rounds of
    every value it loses, so they go on at once (a lost value used to be waited out for
    lockstep_timeout, 5 s: 0.3 epochs/s). Each directed link has its own generator, so the same
    values are lost as in the in-memory engine, whose robots emulate the same links: the runs
    are equal."""
    s = scenario_n5(link={"loss": 0.1})
    result = _run(tmp_path_factory, "lossy", s)
    memory = run_in_memory(s)
    assert result.epochs == 60 and result.run_time < 60
    lost = result.counters["link_lost"]
    assert lost == result.counters["robot_missing"] == dict(memory.db.conn.execute(
        "SELECT name, value FROM counters"))["link_lost"] > 0  # each lost value replaced once, none waited out
    assert_same_run(result.db_path, memory.db)


@pytest.mark.slow
def test_default_scenario_over_zenoh_equals_in_memory(tmp_path_factory):
    """The README's main job (paper-n6, T = 300, formations synthesized) equals its in-memory run.

    Long enough to catch ordering races: the target once started an epoch on the base station's
    ack before a robot's heartbeat (and pose) had reached it, and diverged at one epoch in 300."""
    s = config.load()
    result = _run(tmp_path_factory, "default", s)
    assert result.epochs == 300
    assert_same_run(result.db_path, run_in_memory(s).db)


# --- acceptance: real processes ----------------------------------------------------------------
def test_every_tracker_is_its_own_process_with_its_own_session(lockstep_run):
    stats, procs = lockstep_run.stats, lockstep_run.processes
    names = node_names(5)
    assert set(stats) == set(names)
    pids = [stats[name]["pid"] for name in names]
    assert len(set(pids)) == len(names)  # one OS process each
    assert os.getpid() not in pids  # none of them is this (the launcher's) process
    for name in names:
        assert stats[name]["pid"] == procs[name]["pid"]  # and each is the process the launcher started
    zids = [stats[name]["zid"] for name in names]
    assert len(set(zids)) == len(names)  # one Zenoh session each


def test_processes_run_on_the_cpus_of_the_placement(lockstep_run):
    cpus = placement.available_cpus()
    if len(cpus) < 2:
        pytest.skip("one CPU: nothing to place")
    plan = placement.cpu_plan(5, cpus, "on")
    for name in node_names(5):  # what each process itself reports from sched_getaffinity
        assert lockstep_run.stats[name]["cpus"] == [plan[name]], name
        assert lockstep_run.processes[name]["cpu"] == plan[name]
    for tid in os.listdir("/proc/self/task"):  # the launcher (this process) got its CPUs back,
        try:  # zenoh's runtime threads (which outlive a session) included
            assert os.sched_getaffinity(int(tid)) == set(cpus), tid
        except ProcessLookupError:
            pass  # a thread that ended meanwhile


def test_the_run_held_the_cpu_wakeup_request_and_let_it_go(lockstep_run):
    """common.transport.wakeup: held for the run where this machine allows it, recorded, released."""
    from common.transport import wakeup

    allowed = os.access(wakeup.DEVICE, os.W_OK) and wakeup.current_bound() is not None
    rec = lockstep_run.cpu_latency
    assert rec["granted"] is allowed, rec
    z = open_existing(lockstep_run.db_path)
    try:
        assert json.loads(z.meta()["cpu_latency"]) == rec
    finally:
        z.conn.close()
    if allowed:
        assert rec["bound_us"] == 0
        assert len(lockstep_run.bounds_during_run) == 3 and set(lockstep_run.bounds_during_run) == {0}  # in force
    held_here = []  # the launcher ran in this process: none of its files may still be the device
    for fd in os.listdir("/proc/self/fd"):
        try:
            held_here += [fd] if os.readlink(f"/proc/self/fd/{fd}") == wakeup.DEVICE else []
        except OSError:
            pass  # closed meanwhile
    assert held_here == []


def test_robot_processes_never_import_cvxpy_and_report_their_memory(lockstep_run):
    for i in range(5):
        s = lockstep_run.stats[f"robot/{i}"]
        assert s["cvxpy"] is False
        assert 10_000 < s["rss_kb"] < 400_000


# --- acceptance: clean exit ----------------------------------------------------------------------
def test_every_process_exited_cleanly_within_5s_of_sigterm(lockstep_run):
    for name, p in lockstep_run.processes.items():
        assert p["exit_code"] == 0, (name, p)
        assert p["stop_time"] < 5.0, (name, p)


def test_sigterm_mid_run_every_node_exits_within_5s(tmp_path):
    """Nodes in the middle of a long lockstep run, each sent SIGTERM on its own."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    scen = scenario_n5(time={"T": 100000})
    sj = tmp_path / "scenario.json"
    sj.write_text(json.dumps(scen.to_dict()))
    opts = ZenohOptions(connect=(endpoint,), open_timeout=30)
    procs = {}
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    logs = {}
    try:
        logs["router"] = open(tmp_path / "router.log", "wb")
        procs["router"] = subprocess.Popen([sys.executable, "-m", "orchestration.router", "--listen", endpoint],
                                           cwd=ROOT, env=env, stdout=logs["router"], stderr=subprocess.STDOUT,
                                           start_new_session=True)
        for name in node_names(5):
            logs[name] = open(tmp_path / f"{name.replace('/', '_')}.log", "wb")
            procs[name] = subprocess.Popen(node_argv(name, sj, opts, sys.executable, "INFO"), cwd=ROOT, env=env,
                                           stdout=logs[name], stderr=subprocess.STDOUT, start_new_session=True)
        from common.transport.zenoh_transport import ZenohTransport
        from common.wire.messages import Control

        keys = Keys()
        t = ZenohTransport(opts, name="test")
        alive, truths = set(), []
        try:
            t.watch_liveliness(keys.all_alive, lambda k, up: (alive.add if up else alive.discard)(k))
            t.subscribe(keys.truth, lambda k, m: truths.append(m.k))
            deadline = time.monotonic() + 60
            while len(alive) < 7 and time.monotonic() < deadline:
                t.poll(0.05)
            assert len(alive) == 7, alive
            time.sleep(0.5)
            t.publish(keys.control, Control("go"))
            while len(truths) < 20 and time.monotonic() < deadline:
                t.poll(0.05)
            assert len(truths) >= 20, "the run did not get going"
        finally:
            t.close()
        for name in node_names(5) + ["router"]:
            p = procs[name]
            assert p.poll() is None, f"{name} died early: {(tmp_path / (name.replace('/', '_') + '.log')).read_text()}"
            t0 = time.monotonic()
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGUSR1)  # the shells dump every thread's stack to their log
                time.sleep(1.0)
                log = (tmp_path / (name.replace('/', '_') + '.log')).read_text(errors="replace")
                pytest.fail(f"{name} still running 5 s after SIGTERM; its stacks:\n{log[-6000:]}")
            assert time.monotonic() - t0 < 5.0
            assert p.returncode == 0, (name, p.returncode)
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for fh in logs.values():
            fh.close()


def test_run_cluster_sigterm_stops_every_child(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "run_cluster.py", "--scenario", "paper-n5", "--T", "100000",
                             "--out", str(out), "--quiet"], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        # well into the run: epochs recorded (every node then has its signal handlers)
        while time.monotonic() < deadline and last_epoch(out / "run.sqlite") < 10:
            assert proc.poll() is None, proc.communicate()[0]
            time.sleep(0.1)
        assert last_epoch(out / "run.sqlite") >= 10, "the run did not reach epoch 10 in 60 s"
        assert proc.poll() is None, proc.communicate()[0]
        assert len(leftover_nodes(str(out))) >= 7
        os.kill(proc.pid, signal.SIGTERM)
        outs = proc.communicate(timeout=15)[0]
        assert proc.returncode == 1, outs  # interrupted: a failed run, but a clean stop
        assert b"interrupted by signal SIGTERM" in outs
        assert leftover_nodes(str(out)) == []
        # the record says how it ended: summary.json, and the summary command of the past run
        assert json.loads((out / "summary.json").read_text())["failures"] == ["interrupted by signal SIGTERM"]
        shown = subprocess.run([sys.executable, "-m", "orchestration.summary", str(out)], cwd=ROOT,
                               capture_output=True, text=True, timeout=60)
        assert shown.returncode == 0, shown.stderr
        assert shown.stdout.rstrip().endswith("run FAILED:\n  interrupted by signal SIGTERM"), shown.stdout
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.parametrize("when", ["mid-run", "while its router starts"])
def test_launcher_killed_with_sigkill_leaves_no_process_behind(tmp_path, when):
    """Nodes watch the launcher's liveliness token and the router its parent: both go away. Also
    when the SIGKILL comes as soon as the router process exists, while it is still importing: the
    router used to take its parent after its imports (init by then) and stay up for ever, and the
    nodes waited out their 90 s --open-timeout; the router is given the launcher's pid, and the
    nodes stop retrying once their starter is gone."""
    out = tmp_path / "run"
    port = free_port()
    router = f"orchestration.router --listen tcp/127.0.0.1:{port} "
    proc = subprocess.Popen([sys.executable, "run_cluster.py", "--scenario", "paper-n5", "--T", "100000",
                             "--out", str(out), "--quiet", "--port", str(port)], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def routers() -> list[str]:
        return subprocess.run(["pgrep", "-f", router], capture_output=True, text=True).stdout.split()

    try:
        deadline = time.monotonic() + 60
        if when == "mid-run":
            while time.monotonic() < deadline and len(leftover_nodes(str(out))) < 7:
                time.sleep(0.2)
            time.sleep(2.0)
            assert proc.poll() is None and len(routers()) == 1
        else:
            while time.monotonic() < deadline and not routers():
                time.sleep(0.01)
            assert routers(), "the launcher started no router"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (leftover_nodes(str(out)) or routers()):
            time.sleep(0.2)
        assert leftover_nodes(str(out)) == []
        assert routers() == []
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in routers():  # a router left by a failure: not left running
            os.kill(int(pid), signal.SIGKILL)


# --- acceptance: delay and loss -------------------------------------------------------------------
def test_realtime_with_delay_and_loss_completes_and_records_losses(tmp_path_factory):
    """Realtime, 20 ms +- 5 ms on every link, 5 % loss.

    Rounds have a 40 ms deadline (longer than the worst delay, so most messages make it), L = 4
    rounds fit an epoch of 250 ms. Error bound: 2 m. Without delay or loss this scenario's worst
    position error is about 0.3 m; a lost message only replaces a neighbour's value by the
    robot's own in one round (a convex step, still consistent), so the estimate degrades a little,
    far from 2 m (the sensing radius is 20 m and one measurement's sigma is 0.7 m).
    """
    scen = scenario_n5(time={"T": 20}, team={"L": 4},
                       run={"mode": "realtime", "rate_hz": 4.0, "round_timeout": 0.04},
                       link={"delay_ms": 20.0, "jitter_ms": 5.0, "loss": 0.05})
    res = _run(tmp_path_factory, "realtime", scen)
    c = res.counters
    assert c["link_lost"] > 0 and c["link_delayed"] > 0
    db = open_existing(res.db_path)
    try:
        assert db.counters()["link_lost"] == c["link_lost"]  # the record shows the losses
        est = db.estimates()
        assert est.shape[0] == 20 and not np.isnan(est).any()
        assert np.isfinite(db.per_epoch("trace_P")).all()
        err = db.per_epoch("err")
        assert np.nanmax(err) < 2.0
    finally:
        db.conn.close()
    # every consensus message lost is one replaced at a deadline, or one that arrived too late
    assert c["robot_missing"] >= c["link_lost"] * 0.5


# --- acceptance: malformed messages ---------------------------------------------------------------
def test_malformed_messages_on_every_key_are_counted_and_change_nothing(tmp_path_factory, memory_run):
    from base_station.node import BaseStationNode
    from orchestration import garbage
    from robot_agent.node import RobotNode
    from target_sim.node import TargetNode

    rounds = 3
    scen = scenario_n5()
    res = _run(tmp_path_factory, "garbage", scen, garbage_rounds=rounds)
    assert_same_run(res.db_path, memory_run.db)  # the run's result does not change
    keys = Keys()
    junk = garbage.payloads(keys, 5)
    subs = {"target/0": TargetNode(scen, keys).subscriptions(), "base/0": BaseStationNode(scen, keys).subscriptions()}
    subs.update({f"robot/{i}": RobotNode(i, scen, keys).subscriptions() for i in range(5)})
    covered = set()
    for name, exprs in subs.items():
        expected = rounds * sum(1 for key, _ in junk if any(key_matches(e, key) for e in exprs))
        assert expected > 0
        assert res.counters[f"malformed_{name.replace('/', '_')}"] == expected, name
        covered |= {key for key, _ in junk if any(key_matches(e, key) for e in exprs)}
        log = (res.db_path.parent / "logs" / f"{name.replace('/', '_')}.log").read_text()
        assert "malformed" in log  # and logged
    node_keys = {k for exprs in subs.values() for e in exprs
                 for k in [key for key, _ in junk] if key_matches(e, k)}
    assert covered == node_keys and len(covered) >= 5 + 5 * 4 + 3  # meas, links, plan, ack, ctl, heartbeats


# --- separate hosts: network namespaces -------------------------------------------------------------
def _sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True)


@pytest.mark.netns
def test_cluster_across_network_namespaces_matches_in_memory(tmp_path, memory_run):
    """Router in one namespace, robots split over two others, target + base station + launcher in
    a fourth, joined by veth pairs (10.231.x.0/24 exists only inside these namespaces)."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces (ip netns add)")
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) is not installed")
    tag = f"rt{os.getpid() % 100000}"
    hub = f"{tag}-r"
    hosts = [f"{tag}-a", f"{tag}-b", f"{tag}-c"]
    port = free_port()
    procs: list[subprocess.Popen] = []
    logs = []
    made: list[str] = []
    try:
        try:
            _sh("ip", "netns", "add", hub)
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"cannot create network namespaces here: {exc.stderr.decode().strip()}")
        made.append(hub)
        _sh("ip", "-n", hub, "link", "set", "lo", "up")
        for idx, ns in enumerate(hosts, start=1):
            _sh("ip", "netns", "add", ns)
            made.append(ns)
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
            a, b = f"{tag}h{idx}", f"{tag}n{idx}"
            _sh("ip", "link", "add", a, "netns", hub, "type", "veth", "peer", "name", b, "netns", ns)
            _sh("ip", "-n", hub, "addr", "add", f"10.231.{idx}.1/24", "dev", a)
            _sh("ip", "-n", ns, "addr", "add", f"10.231.{idx}.2/24", "dev", b)
            _sh("ip", "-n", hub, "link", "set", a, "up")
            _sh("ip", "-n", ns, "link", "set", b, "up")
        scen = scenario_n5()
        out = tmp_path / "run"
        out.mkdir()
        sj = out / "scenario.json"
        sj.write_text(json.dumps(scen.to_dict()))
        env = dict(os.environ, PYTHONPATH=str(ROOT))

        def start(ns: str, argv: list[str], name: str) -> None:
            fh = open(tmp_path / f"{name.replace('/', '_')}.log", "wb")
            logs.append(fh)
            procs.append(subprocess.Popen(["ip", "netns", "exec", ns, *argv], cwd=ROOT, env=env, stdout=fh,
                                          stderr=subprocess.STDOUT, start_new_session=True))

        start(hub, [sys.executable, "-m", "orchestration.router", "--listen", f"tcp/0.0.0.0:{port}"], "router")
        placement = {"robot/0": 1, "robot/1": 1, "robot/2": 2, "robot/3": 2, "robot/4": 2, "target/0": 3, "base/0": 3}
        for name, idx in placement.items():
            opts = ZenohOptions(connect=(f"tcp/10.231.{idx}.1:{port}",), open_timeout=30)
            start(hosts[idx - 1], node_argv(name, sj, opts, sys.executable, "WARNING"), name)
        res = subprocess.run(["ip", "netns", "exec", hosts[2], sys.executable, "run_cluster.py", "--scenario-json",
                              str(sj), "--connect", f"tcp/10.231.3.1:{port}", "--no-spawn", "--out", str(out),
                              "--quiet"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
        assert res.returncode == 0, res.stdout + res.stderr
        assert_same_run(out / "run.sqlite", memory_run.db)
        for p in procs[1:]:  # the launcher told the nodes to exit
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                pytest.fail("a node in a namespace did not exit after the run")
            assert p.returncode == 0
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        for fh in logs:
            fh.close()
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_no_node_process_left_behind(tmp_path_factory):
    """Runs last in this module: nothing started by these tests (their run folders are all under
    this session's base temp) is still running."""
    assert leftover_nodes(str(tmp_path_factory.getbasetemp())) == []


def test_robot_shell_imports_neither_cvxpy_nor_the_solvers():
    code = ("import sys, robot_agent.__main__, common.transport.zenoh_transport\n"
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in ('cvxpy', 'clarabel'))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == []
