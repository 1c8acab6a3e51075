"""The Zenoh cluster launcher behind ``run_cluster.py``: one OS process per node, a recorder here.

1. Write the exact scenario to ``<out>/scenario.json`` (every process reads the same one).
2. Start a router (``python -m orchestration.router``) unless an external one is given, then the target,
   the base station and n robots, each ``python -m <pkg>`` in its own session and process group,
   output to ``<out>/logs/<node>.log`` (read by humans only, never parsed).
3. Open this process's transport and host the recorder on it (it writes the run database).
4. Startup barrier: every node's liveliness token, then a settle, then ``Control('go')`` (sent
   again if the first epoch does not appear).
5. Run until the recorder has every epoch (lockstep) or the target has ended and the stragglers
   are in (realtime). Fail on a dead node, a stall, or the time limit.
6. Ask every node for its counters (``report`` on ``{p}/shell``), SIGTERM every process group,
   wait at most 5 s each (then SIGKILL, a failure), stop the router last.

Security (issue 7): when the launcher starts the router it generates fresh credentials and an
ACL for the run (``orchestration.security``): the router refuses sessions without a valid user, and
each node may publish only its own keys. ``auth=False`` turns that off; ``tls=True`` adds TLS.

Signed plans (issue 14): when the launcher starts the nodes it makes a fresh Ed25519 key pair
(``common.wire.signing``) in ``<out>/zenoh/``: the base station gets the private key's path
(``--plan-key``), every robot the public key (``--plan-pubkey``), and the recorder here checks
plans with it too. ``<out>/zenoh/`` (credentials, TLS files, the key) is removed when the run
ends unless ``keep_credentials``.

Faults (issue 7): ``<out>/cluster.json`` holds the process table (pids, argv, endpoints, prefix,
the operator's credentials) for ``python -m orchestration.faults``; the launcher applies the faults of
``ClusterOptions.faults`` on schedule and the ones the command line requests, and times what
follows (``orchestration.faults.FaultMonitor``, in the run database's ``faults`` meta entry). A node a
fault killed is not a failure of the run; one that dies on its own still is.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from orchestration import garbage, preflight
from orchestration.preflight import free_port
from common.transport import placement as placement_lib
from common.transport.cli import ZenohOptions
from common.scenario.config import Scenario
from common.errors import UsageError
from common.wire.keys import Keys
from orchestration.resolve import resolve
from common.wire.messages import Control
from orchestration.recorder import RecorderNode
from orchestration.rundb import RunDatabase
from common.transport.base import NodeHost

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
STOP_GRACE = 5.0  # seconds a process gets after SIGTERM
DEAD_CHECK_EVERY = 0.2  # seconds between looks at whether a node process has exited, during a run
RESTART_WINDOW = 60.0  # s: restarts of one node counted against max_restarts (older ones forgotten)
RESTART_BACKOFF = (0.25, 4.0)  # s: the first restart's delay, doubled per recent restart, capped
COMMIT_EVERY = 1.0  # s between commits of the run database during a run (what a crash would keep)
ROUTER_LISTEN_TIMEOUT = 15.0  # s for the launcher's own router to listen (it does in ~0.3 s when idle)
LAUNCHER_OPEN_TIMEOUT = 10.0  # s for this process's session, opened once the router listens


@dataclass
class ClusterOptions:
    out: Path
    port: int | None = None  # router port on 127.0.0.1 (None: a free one)
    connect: tuple[str, ...] = ()  # an external router: start none
    zenoh_config: str | None = None
    spawn: bool = True  # start the nodes (False: they are started elsewhere, e.g. other hosts)
    prefix: str = "rt"
    link_specs: tuple[str, ...] = ()  # I-J=DELAY_MS[,JITTER_MS[,LOSS]]
    settle: float = 0.5
    startup_timeout: float = 90.0
    stall_timeout: float = 60.0
    garbage_rounds: int = 0  # inject the garbage set this many times during the run
    log_level: str = "WARNING"
    python: str = sys.executable
    auth: bool = True  # per-run usrpwd credentials and a default-deny router ACL (own router only)
    tls: bool = False  # TLS on the router's endpoint (own router only; needs cryptography or openssl)
    faults: tuple[str, ...] = ()  # fault lines (orchestration.faults), e.g. "at=5s kill robot 3"
    pin_cpus: str = "auto"  # one CPU per process (common.transport.placement): auto (when oversubscribed), on, off
    on_death: str = "continue"  # a node process that exits on its own: continue | restart | abort
    max_restarts: int = 5  # restart: at most this many restarts of one node within RESTART_WINDOW s
    keep_credentials: bool = False  # keep <out>/zenoh (passwords, configs, plan-signing key) after the run
    force: bool = False  # start even when the team looks too big for this machine's memory (orchestration.preflight)
    connect_timeout: float = preflight.CONNECT_TIMEOUT  # s for an external router (connect) to answer
    view: str | None = None  # a viewer process (issue 17): native | web | none (records only, with rrd)
    rrd: str | None = None  # the viewer records the run to this .rrd
    viewer_wait: float = 15.0  # s the launcher waits for the viewer before 'go' (then it joins late)


@dataclass
class NodeProcess:
    name: str  # e.g. robot/3
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    cpu: int | None = None  # the CPU it is pinned to (common.transport.placement), None: any
    exit_code: int | None = None
    stop_time: float | None = None  # seconds from SIGTERM to exit

    def tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


@dataclass
class ClusterResult:
    db_path: Path
    epochs: int
    run_time: float  # seconds from 'go' to the last epoch recorded
    wall_time: float  # everything, start-up and shutdown included
    failures: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)  # node name -> its counters (from 'report')
    processes: dict = field(default_factory=dict)  # node name -> {pid, exit_code, stop_time}
    counters: dict = field(default_factory=dict)
    faults: list = field(default_factory=list)  # FaultRecord.as_dict() of every fault applied (deaths too)
    notes: list = field(default_factory=list)  # what happened on purpose or was survived
    ended_early: str | None = None  # why the run could not go on (target lost for good, router died): exit 3
    storage_error: str | None = None  # the run database could not be written: the run stopped there
    viewer: dict = field(default_factory=dict)  # the viewer process, when there was one (never a failure)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def epoch_rate(self) -> float:
        return self.epochs / self.run_time if self.run_time > 0 else float("nan")


def node_names(n: int) -> list[str]:
    return ["target/0", "base/0"] + [f"robot/{i}" for i in range(n)]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def node_argv(name: str, scenario_json: Path, endpoint_opts: ZenohOptions, python: str, log_level: str,
              link_specs: tuple[str, ...] = (), plan_key: Path | None = None,
              plan_pubkey: str | None = None) -> list[str]:
    role, node_id = name.split("/")
    pkg = {"target": "target_sim", "base": "base_station", "robot": "robot_agent"}[role]
    argv = [python, "-m", pkg, "--scenario-json", str(scenario_json), *endpoint_opts.to_argv(),
            "--log-level", log_level, "--parent-pid", str(os.getpid())]
    if role == "base" and plan_key is not None:
        argv += ["--plan-key", str(plan_key)]
    if role == "robot":
        argv += ["--id", node_id]
        for spec in link_specs:
            argv += ["--link", spec]
        if plan_pubkey:
            argv += ["--plan-pubkey", plan_pubkey]
    return argv


def run_cluster(scenario: Scenario, opts: ClusterOptions,
                on_epoch: Callable[[int], None] | None = None) -> ClusterResult:
    from orchestration import faults as faultlib
    from orchestration import security
    from common.transport.zenoh_transport import ZenohTransport  # zenoh only when a cluster runs

    # every option before anything starts (UsageError: one line, exit code 2)
    preflight.check_cluster_options(scenario, opts)
    if opts.connect:
        preflight.check_connect(opts.connect, opts.connect_timeout)
    preflight.check_out(opts.out)
    try:
        schedule = [faultlib.parse(f, scenario.team.n) for f in opts.faults]
    except ValueError as exc:
        raise UsageError("--fault", str(exc)) from None

    t_wall = time.perf_counter()
    out = Path(opts.out)
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    scenario_json = out / "scenario.json"
    scenario = resolve(scenario)  # fastest-mixing weights, synthesized start positions: once, for every node
    scenario_json.write_text(json.dumps(scenario.to_dict(), indent=1))
    keys = Keys(opts.prefix)
    n = scenario.team.n
    names = node_names(n)
    failures: list[str] = []

    creds = None
    if opts.connect:
        connect = tuple(opts.connect)
        router: NodeProcess | None = None
    else:
        port = opts.port or free_port()
        tls = security.make_tls(out / "zenoh" / "tls") if opts.tls else None
        endpoint = f"{'tls' if tls else 'tcp'}/{'localhost' if tls else '127.0.0.1'}:{port}"
        connect = (endpoint,)
        router_argv = [opts.python, "-m", "orchestration.router", "--listen", endpoint, "--log-level", opts.log_level,
                       "--exit-with-parent"]
        if opts.auth or tls:
            creds = security.make_credentials(out, opts.prefix, n, tls)
            router_argv += ["--zenoh-config", str(creds.router_config)]
        router = NodeProcess("router", router_argv, logs / "router.log")
    placement = placement_lib.cpu_plan(n, placement_lib.available_cpus(), opts.pin_cpus) if opts.spawn else {}
    if router is not None:
        router.cpu = placement.get("router")

    def opts_for(name: str) -> ZenohOptions:
        config_file = str(creds.node_configs[name]) if creds else opts.zenoh_config
        return ZenohOptions(connect=connect, config_file=config_file, prefix=opts.prefix,
                            open_timeout=opts.startup_timeout)

    node_opts = replace(opts_for("launcher"), open_timeout=min(opts.startup_timeout, LAUNCHER_OPEN_TIMEOUT))
    plan_key = plan_pubkey = plan_verifier = None
    if opts.spawn:  # plans signed with a key of this run (nodes started elsewhere bring their own flags)
        from common.wire import signing

        plan_key, plan_pubkey = signing.make_keypair(out / "zenoh")
        plan_verifier = signing.verifier_from_hex(plan_pubkey)
    nodes = [NodeProcess(name, node_argv(name, scenario_json, opts_for(name), opts.python, opts.log_level,
                                         opts.link_specs, plan_key, plan_pubkey), logs / f"{name.replace('/', '_')}.log",
                         cpu=placement.get(name))
             for name in names] if opts.spawn else []
    by_name = {p.name: p for p in nodes}
    replaced: list[NodeProcess] = []  # processes a restart took the place of
    faulted: set[str] = set()  # nodes a fault killed and nobody restarted yet
    everything = ([router] if router else []) + nodes
    viewer = None  # not in `everything`: no barrier, no death watch, no counters (orchestration.viewer.launch)
    transport = None
    db = RunDatabase(out / "run.sqlite")
    recorder = RecorderNode(scenario, db, keys, verifier=plan_verifier)
    stats: dict[str, dict] = {}
    notes: list[str] = []
    monitor = None
    epochs_seen = 0
    run_time = 0.0
    ended_early: str | None = None
    deaths = None
    previous_handlers = _abort_on_signals()
    launcher_cpus = placement_lib.available_cpus()
    launcher_pinned = False
    injector = None
    try:
        # every process is started before this process opens a session (never fork after open)
        for p in everything:
            _spawn(p)
        if opts.view or opts.rrd:
            from orchestration.viewer import launch as viewer_launch

            viewer = viewer_launch.start(out, opts.python, scenario_json, opts_for("viewer"), opts.view, opts.rrd,
                                         opts.log_level)
        _write_state(out, scenario, opts, connect, everything, creds)
        from base_station.node import BaseStationNode

        recorder.write_initial_plan(BaseStationNode(scenario, keys).plan)
        # this process's threads (zenoh's included, those of its session to come) on the launcher's
        # CPU; undone at the end, for every thread
        if placement.get("launcher") is not None:
            launcher_pinned = placement_lib.pin_threads([placement["launcher"]])
        if router is not None:  # a router that cannot listen is reported now, not after the barrier
            why = preflight.reach(connect, ROUTER_LISTEN_TIMEOUT, router.proc)
            if why is not None:
                raise _Abort([f"the router did not listen on {connect[0]}: {why}:\n{router.tail()}"])
        transport = ZenohTransport(node_opts, name="launcher")
        alive: set[str] = set()

        token_gone: dict[str, tuple[float, int]] = {}  # node -> when its token vanished, and the epoch then
        checked = {"at": 0.0}

        def on_alive(key: str, up: bool) -> None:
            name = keys.node_of_token(key)
            (alive.add if up else alive.discard)(name)
            if up:
                token_gone.pop(name, None)
            else:
                token_gone.setdefault(name, (time.monotonic(), monitor.epoch if monitor is not None else -1))
                checked["at"] = 0.0  # look at the processes at once

        def on_stats(key: str, msg) -> None:
            if isinstance(msg, Control) and msg.command == "stats":
                a = msg.args
                stats[f"{a.get('role')}/{a.get('id')}"] = a

        transport.watch_liveliness(keys.all_alive, on_alive)
        transport.subscribe(keys.all_stats, on_stats)
        requests: list[Control] = []
        transport.subscribe(keys.fault_request, lambda k, m: requests.append(m))
        host = NodeHost(recorder, transport, liveliness_key=keys.launcher_alive)
        monitor = faultlib.FaultMonitor(keys, n, scenario.time.T, verifier=plan_verifier)
        monitor_host = NodeHost(monitor, transport)
        injector = _Injector(scenario, opts, keys, transport, by_name, replaced, faulted, monitor, creds, connect,
                             out, everything)
        deaths = injector.deaths = _Deaths(opts, monitor, injector, faulted, token_gone)

        def exited(every: float = 0.0) -> list[NodeProcess]:
            """The processes that exited on their own (not by a fault of ours) and were not handled;
            with ``every``, looked at no more often than that unless a token just vanished (each
            look is a wait system call per process)."""
            now = time.monotonic()
            if now - checked["at"] < every:
                return []
            checked["at"] = now
            return [p for p in everything if p.proc is not None and p.proc.poll() is not None
                    and p.name not in faulted]

        # --- startup barrier -------------------------------------------------------------
        deadline = time.monotonic() + opts.startup_timeout
        while not set(names) <= alive:
            transport.poll(0.05)
            gone = exited()
            if gone:
                raise _Abort([f"{p.name} exited during start-up with code {p.proc.returncode}:\n{p.tail()}"
                              for p in gone])
            if time.monotonic() > deadline:
                raise _Abort([f"startup barrier: missing {sorted(set(names) - alive)} after {opts.startup_timeout} s"])
        if viewer is not None:
            viewer_launch.wait_up(viewer, transport, opts.prefix, opts.viewer_wait)
        settle_end = time.monotonic() + opts.settle
        while time.monotonic() < settle_end:
            transport.poll(0.02)
        t_go = time.perf_counter()
        transport.publish(keys.control, Control("go"))
        last_go = run_start = time.monotonic()
        injector.t_go = run_start

        # --- the run -----------------------------------------------------------------------
        garbage_at = sorted({int(scenario.time.T * (g + 1) / (opts.garbage_rounds + 1))
                             for g in range(opts.garbage_rounds)})
        junk = garbage.payloads(keys, n, s=len(scenario.prior.x0), seed=scenario.run.seed) if garbage_at else []
        garbage_sent: dict[str, int] = {}
        realtime = scenario.run.mode == "realtime"
        time_limit = (scenario.time.T / scenario.run.rate_hz + 60.0) if realtime else float("inf")
        last_progress = last_commit = time.monotonic()
        ended_at = None
        target_gone_at = None
        try:
            while True:
                transport.poll(0.02)
                host.tick()
                monitor_host.tick()
                now = time.monotonic()
                for f in [f for f in schedule if (f.at_s is not None and now - run_start >= f.at_s)
                          or (f.at_epoch is not None and monitor.epoch >= f.at_epoch)
                          or (f.at_s is None and f.at_epoch is None)]:
                    schedule.remove(f)
                    injector.apply(f)
                while requests:
                    injector.request(requests.pop(0))
                ended_early = deaths.sweep(exited(every=DEAD_CHECK_EVERY), now, router)
                if ended_early:
                    break
                deaths.restart_due(now)
                if "target/0" in faulted and not deaths.pending("target/0"):
                    target_gone_at = target_gone_at or now
                    if now - target_gone_at > 2.0:
                        ended_early = f"the target was lost after epoch {monitor.epoch} and not restarted; run ended there"
                        break
                else:
                    target_gone_at = None
                if deaths.outage("target/0", now):
                    last_progress = now  # a target on its way back is not a stall
                if recorder.epochs_written > epochs_seen:
                    for k in range(epochs_seen, recorder.epochs_written):
                        if on_epoch is not None:
                            on_epoch(k)
                    epochs_seen = recorder.epochs_written
                    last_progress = now
                if now - last_commit >= COMMIT_EVERY:
                    db.commit()  # a crash of this process keeps what was recorded up to here
                    last_commit = now
                while garbage_at and epochs_seen >= garbage_at[0]:
                    garbage_at.pop(0)
                    injector.publish_junk(junk)
                    for key, _ in junk:
                        garbage_sent[key] = garbage_sent.get(key, 0) + 1
                if db.failure is not None:  # disk full, read-only: nothing more can be recorded
                    raise _Abort([f"the run database could not be written: {db.failure}"])
                if recorder.done():
                    break
                if recorder.ended and ended_at is None:
                    ended_at = now
                if ended_at is not None and now - ended_at > 2.0:
                    # the target has ended; whatever is missing by now stays missing (realtime, or a
                    # robot that died in lockstep)
                    break
                if epochs_seen == 0 and now - last_go > 3.0 and "target/0" not in faulted:
                    transport.publish(keys.control, Control("go"))  # the target ignores a second go
                    last_go = now
                if now - last_progress > opts.stall_timeout:
                    raise _Abort([f"stalled at epoch {epochs_seen} of {scenario.time.T} for {opts.stall_timeout} s"])
                if now - run_start > time_limit + deaths.target_down:
                    raise _Abort([f"realtime run exceeded its time limit of {time_limit:.0f} s"])
        except _Abort as exc:  # the run is over; the nodes' counters are still asked for below
            failures.extend(exc.reasons)
        run_time = (last_progress if failures or ended_early else time.monotonic()) - run_start
        # a node that died as the run ended is a death like any other, not a failure to stop
        ended_early = deaths.sweep(exited(), time.monotonic(), router, final=True) or ended_early
        # let the stragglers in (heartbeats of the last epoch in realtime, acks)
        tail_end = time.monotonic() + (0.5 if realtime and not failures else 0.0)
        while time.monotonic() < tail_end:
            transport.poll(0.02)
        # --- counters from every node ---------------------------------------------------------
        expected = {name for name in names if name not in faulted}
        transport.publish(keys.shell, Control("report"))
        report_end = time.monotonic() + (2.0 if failures or ended_early else 5.0)
        asked = time.monotonic()
        while not expected <= set(stats) and time.monotonic() < report_end:
            transport.poll(0.05)
            if time.monotonic() - asked > 1.0:  # a node restarted late may not have been listening
                transport.publish(keys.shell, Control("report"))
                asked = time.monotonic()
        deaths.sweep(exited(), time.monotonic(), router, final=True)
        missing = expected - set(stats) - faulted
        if missing and not failures and not ended_early:
            failures.append(f"no counters from {sorted(missing)}")
        if not opts.spawn:
            transport.publish(keys.shell, Control("exit"))
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                transport.poll(0.05)
        counters = _counters(stats, transport, garbage_sent)
    except _Abort as exc:
        failures.extend(exc.reasons)
        counters = _counters(stats, transport, {}) if transport is not None else {}
    finally:
        for sig in previous_handlers:  # cleanup is bounded (STOP_GRACE): let nothing interrupt it
            signal.signal(sig, signal.SIG_IGN)
        try:
            # nodes first (so they never see the launcher vanish), then this session, then the router
            for p in replaced:  # what a restart replaced is dead already; reap it quietly
                if p.proc is not None and p.proc.poll() is None:
                    _signal(p, signal.SIGKILL)
                if p.proc is not None:
                    p.proc.wait()
            for p in nodes:  # a frozen process cannot act on SIGTERM
                if p.proc is not None and p.proc.poll() is None:
                    _signal(p, signal.SIGCONT)
            _stop_all([p for p in nodes if p.name not in faulted], failures)
            _stop_all([p for p in nodes if p.name in faulted], [])
            if viewer is not None:
                viewer_launch.stop(viewer)
            if injector is not None:
                injector.close()
            if transport is not None:
                transport.close()
            if router is not None:
                _stop_all([router], [] if router.name in faulted else failures)
        finally:
            if not opts.keep_credentials:
                _remove_credentials(out / "zenoh", failures)
            if launcher_pinned:
                placement_lib.pin_threads(launcher_cpus)
            _restore_signals(previous_handlers)
    recorder.close(counters)
    processes = {p.name: {"pid": p.proc.pid if p.proc else None, "exit_code": p.exit_code,
                          "stop_time": p.stop_time, "cpu": p.cpu} for p in everything}
    db.set_meta("engine", "zenoh")
    db.set_meta("wall_time", time.perf_counter() - t_wall)
    db.set_meta("wall_run_time", run_time)
    db.set_meta("wall_processes", processes)
    db.set_meta("wall_node_stats", stats)
    db.set_meta("launcher_pid", os.getpid())
    db.set_meta("endpoints", list(connect))
    db.set_meta("failures", failures)
    fault_records = [r.as_dict() for r in monitor.records] if monitor is not None else []
    db.set_meta("faults", fault_records)
    if deaths is not None:
        notes.extend(deaths.notes)
    db.set_meta("fault_notes", notes)
    db.set_meta("recorder_stats", recorder.stats)
    if viewer is not None:
        db.set_meta("wall_viewer", viewer.summary())  # wall_: not part of the run's deterministic record
    if ended_early:
        db.set_meta("ended_early", ended_early)
    if deaths is not None:
        db.write_deaths([d.row() for d in deaths.records])
    db.commit()
    if not failures and not ended_early and recorder.epochs_written < scenario.time.T:
        failures.append(f"only {recorder.epochs_written} of {scenario.time.T} epochs recorded")
    result = ClusterResult(out / "run.sqlite", recorder.epochs_written, run_time, time.perf_counter() - t_wall,
                           failures, stats, processes, counters, fault_records, notes, ended_early,
                           storage_error=db.failure, viewer=viewer.summary() if viewer is not None else {})
    db.close()
    return result


class _Abort(Exception):
    def __init__(self, reasons: list[str]):
        super().__init__("; ".join(reasons))
        self.reasons = reasons


def _abort_on_signals() -> dict:
    """SIGINT/SIGTERM abort the run through the normal path, so every child is still stopped."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum, frame):
        raise _Abort([f"interrupted by signal {signal.Signals(signum).name}"])

    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}


def _restore_signals(previous: dict) -> None:
    for s, h in previous.items():
        signal.signal(s, h)


def _counters(stats: dict, transport, garbage_sent: dict) -> dict:
    """The run record's counters: robot node counters summed (as in memory), link emulation,
    malformed messages per node and the messages published."""
    c: dict[str, int] = {}
    robots = [a for name, a in stats.items() if name.startswith("robot/")]
    names = sorted({k for a in robots for k in a.get("node", {})})
    for k in names:
        c[f"robot_{k}"] = sum(int(a["node"].get(k, 0)) for a in robots)
    c["link_lost"] = sum(int(a.get("link_lost", 0)) for a in robots)
    c["link_delayed"] = sum(int(a.get("link_delayed", 0)) for a in robots)
    c["messages_published"] = sum(int(a["transport"]["published"]) for a in stats.values())
    for name, a in sorted(stats.items()):
        c[f"malformed_{name.replace('/', '_')}"] = int(a["transport"]["malformed"])
    if transport is not None:
        c["malformed_launcher"] = int(transport.stats.malformed)
    c["garbage_sent"] = sum(garbage_sent.values())
    return c


def _stop_all(procs: list[NodeProcess], failures: list[str]) -> None:
    """SIGTERM every running process group, wait up to STOP_GRACE s, SIGKILL what is left."""
    t0 = time.monotonic()
    for p in procs:
        if p.proc is not None and p.proc.poll() is None:
            try:
                os.killpg(p.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    for p in procs:
        if p.proc is None:
            continue
        try:
            p.proc.wait(max(0.05, t0 + STOP_GRACE - time.monotonic()))
        except subprocess.TimeoutExpired:
            failures.append(f"{p.name} did not exit within {STOP_GRACE} s of SIGTERM; killed:\n{p.tail()}")
            try:
                os.killpg(p.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.proc.wait()
        p.stop_time = time.monotonic() - t0
        p.exit_code = p.proc.returncode
        if p.exit_code not in (0, -signal.SIGTERM) and not any(p.name in f for f in failures):
            failures.append(f"{p.name} exited with code {p.exit_code}:\n{p.tail()}")
        elif p.exit_code == -signal.SIGTERM:
            failures.append(f"{p.name} was killed by SIGTERM instead of exiting cleanly:\n{p.tail()}")


# --- processes and faults ------------------------------------------------------------------------
def _spawn(p: NodeProcess) -> None:
    # subprocess execs at once in the child (no Python runs there), so starting a node after this
    # process opened its session (a restart) does not fork a live session
    with open(p.log_path, "ab") as fh:
        p.proc = subprocess.Popen(p.argv, cwd=ROOT, env=_env(), stdout=fh, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, start_new_session=True)
    # set before the child has started any thread (it is still importing), so all of them inherit it
    if p.cpu is not None and not placement_lib.pin(p.proc.pid, p.cpu):
        log.warning("could not pin %s to CPU %d; the kernel places it", p.name, p.cpu)
        p.cpu = None


def _signal(p: NodeProcess, sig: int) -> None:
    try:
        os.killpg(p.proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _remove_credentials(folder: Path, failures: list[str]) -> None:
    """The run's passwords, client configs, TLS files and plan-signing key, gone with the run."""
    import shutil

    if folder.exists():
        try:
            shutil.rmtree(folder)
        except OSError as exc:
            failures.append(f"could not remove the run's credentials in {folder}: {exc}")


def _write_state(out: Path, scenario: Scenario, opts: ClusterOptions, connect, procs, creds) -> None:
    """``<out>/cluster.json``: the process table the fault command line works from."""
    state = {
        "launcher_pid": os.getpid(), "n": scenario.team.n, "prefix": opts.prefix, "endpoints": list(connect),
        "mode": scenario.run.mode,
        "processes": {p.name: {"pid": p.proc.pid if p.proc else None, "argv": p.argv, "log": str(p.log_path),
                               "cpu": p.cpu} for p in procs},
        "credentials": creds.to_dict() if creds else None,
        "operator_config": str(creds.node_configs["operator"]) if creds else opts.zenoh_config,
    }
    tmp = out / "cluster.json.tmp"
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(out / "cluster.json")


@dataclass
class Death:
    """A node process that exited on its own during a run: what the launcher knows of it."""

    node: str
    pid: int
    exit_code: int  # the process's exit code; negative: the signal that ended it (Popen's convention)
    wall_time: float  # time.time() when it was first noticed
    epoch: int  # the last epoch whose truth the launcher had seen
    noticed_by: str  # "liveliness" (its token vanished first) or "waitpid" (the launcher saw the exit first)
    record: object  # its FaultRecord (the monitor times the repair plan on it)
    action: str = ""  # continue | restart | abort | ended (the target lost for good)
    restart_after_s: float | None = None  # the backoff before the restart
    restarted_pid: int | None = None
    restart: object = None  # the restart's FaultRecord (the monitor times the rejoin on it)

    @property
    def signal(self) -> str | None:
        if self.exit_code >= 0:
            return None
        try:
            return signal.Signals(-self.exit_code).name
        except ValueError:
            return f"signal {-self.exit_code}"

    def describe(self) -> str:
        how = self.signal or f"exit code {self.exit_code}"
        return f"{self.node} (pid {self.pid}) died of {how} after epoch {self.epoch}"

    def row(self) -> dict:
        rec, rst = self.record, self.restart
        return {"node": self.node, "pid": self.pid, "exit_code": self.exit_code, "signal": self.signal,
                "wall_time": self.wall_time, "epoch": self.epoch, "noticed_by": self.noticed_by,
                "action": self.action, "detected_time": rec.detected_s, "plan_ver": rec.plan_ver,
                "repair_active_time": rec.active_s, "restart_after_time": self.restart_after_s,
                "restarted_pid": self.restarted_pid,
                "rejoin_plan_time": None if rst is None else rst.plan_s,
                "rejoin_active_time": None if rst is None else rst.active_s}


class _Deaths:
    """What the launcher does when a node process exits on its own (``ClusterOptions.on_death``).

    A death is recorded as a fault (a :class:`Death` and a ``FaultRecord`` with action ``died``,
    so the monitor times the base station's repair as for an injected kill). ``continue``: the
    node stays dead. ``restart``: it is started again (:meth:`_Injector.respawn`) after a backoff
    that doubles with each restart in the last ``RESTART_WINDOW`` s, at most
    ``opts.max_restarts`` of them; past that it stays dead. ``abort``: the run fails, as before
    issue 14."""

    def __init__(self, opts: ClusterOptions, monitor, injector: "_Injector", faulted: set[str],
                 token_gone: dict[str, tuple[float, int]]):
        self.opts, self.monitor, self.injector = opts, monitor, injector
        self.faulted, self.token_gone = faulted, token_gone
        self.records: list[Death] = []
        self.notes: list[str] = []
        self._due: dict[str, tuple[float, Death]] = {}  # node -> (when to restart, its death)
        self._restarted_at: dict[str, list[float]] = {}
        self._down_since: float | None = None
        self._down = 0.0

    def sweep(self, gone: list[NodeProcess], now: float, router: NodeProcess | None,
              final: bool = False) -> str | None:
        """Record every process in ``gone`` (all of them, before an abort is raised); returns why
        the run cannot go on when the router is among them. ``final``: the run is over, so nothing
        is restarted and nothing aborts."""
        reason, abort = None, []
        for p in gone:
            if p is router:
                self.faulted.add(p.name)
                reason = f"the Zenoh router exited with code {p.proc.returncode} after epoch {self.monitor.epoch}"
                continue
            try:
                self.died(p, now, final)
            except _Abort as exc:
                abort += exc.reasons
        if abort:
            raise _Abort(abort)
        return reason

    def cancel(self, name: str) -> None:
        """A fault took over the node (killed or restarted it): no restart of ours is due."""
        self._due.pop(name, None)

    def died(self, p: NodeProcess, now: float, final: bool = False) -> None:
        from orchestration.faults import Fault

        gone_at, epoch = self.token_gone.pop(p.name, (None, self.monitor.epoch))
        first = min(gone_at, now) if gone_at is not None else now
        role, node_id = p.name.split("/")
        robot = int(node_id) if role == "robot" else -1
        rec = self.monitor.applied(Fault("died", (role, node_id), text=f"died: {p.name}"), first,
                                   {"node": p.name, "pid": p.proc.pid, "exit_code": p.proc.returncode}, robot=robot)
        rec.epoch = epoch
        d = Death(p.name, p.proc.pid, p.proc.returncode, time.time() - (now - first), epoch,
                  "liveliness" if gone_at is not None and gone_at < now else "waitpid", rec)
        self.records.append(d)
        self.faulted.add(p.name)
        log.warning("%s", d.describe())
        if p.name == "target/0":
            self._down_since = first
        if final:
            d.action = "none (the run was ending)"
            self.notes.append(f"{d.describe()}: {d.action}")
            return
        if self.opts.on_death == "abort":
            d.action = "abort"
            raise _Abort([f"{d.describe()}; --on-death abort:\n{p.tail()}"])
        recent = [t for t in self._restarted_at.get(p.name, []) if now - t < RESTART_WINDOW]
        if self.opts.on_death == "restart" and len(recent) < self.opts.max_restarts:
            lo, hi = RESTART_BACKOFF
            d.action = "restart"
            d.restart_after_s = min(hi, lo * 2 ** len(recent))
            self._due[p.name] = (now + d.restart_after_s, d)
        else:
            d.action = "continue" if self.opts.on_death == "continue" else "continue (restart cap reached)"
            if p.name == "target/0":
                d.action = "ended"
        self.notes.append(f"{d.describe()}: {d.action}")

    def restart_due(self, now: float) -> None:
        from orchestration.faults import Fault

        for name, (when, d) in list(self._due.items()):
            if now < when:
                continue
            del self._due[name]
            p = self.injector.by_name[name]
            if p.proc is not None and p.proc.poll() is None:
                continue  # running again already (a fault restarted it)
            role, node_id = name.split("/")
            d.restart = self.monitor.applied(Fault("restart", (role, node_id), text=f"restart after death: {name}"),
                                             now, {"node": name}, robot=int(node_id) if role == "robot" else -1)
            d.restarted_pid = self.injector.respawn(p)
            self._restarted_at.setdefault(name, []).append(now)
            log.warning("%s restarted (pid %d)", name, d.restarted_pid)
            if name == "target/0" and self._down_since is not None:
                self._down += now - self._down_since
                self._down_since = None

    def pending(self, name: str) -> bool:
        return name in self._due

    def outage(self, name: str, now: float) -> bool:
        """Whether ``name`` is dead with a restart to come, or was restarted in the last 10 s."""
        return name in self._due or any(now - t < 10.0 for t in self._restarted_at.get(name, []))

    @property
    def target_down(self) -> float:
        """Seconds the target spent dead so far (a realtime run's time limit grows by as much)."""
        return self._down + (0.0 if self._down_since is None else time.monotonic() - self._down_since) + \
            5.0 * len(self._restarted_at.get("target/0", []))  # a restarted target's start-up


class _Injector:
    """Applies faults for the launcher (which owns the processes and a session)."""

    def __init__(self, scenario, opts, keys, transport, by_name, replaced, faulted, monitor, creds, connect, out,
                 everything):
        self.scenario, self.opts, self.keys, self.transport = scenario, opts, keys, transport
        self.by_name, self.replaced, self.faulted, self.monitor = by_name, replaced, faulted, monitor
        self.creds, self.connect, self.out, self.everything = creds, connect, out, everything
        self.restarts: dict[str, int] = {}
        self.deaths: _Deaths | None = None  # set by the launcher once it follows deaths
        self.t_go = time.monotonic()
        self._members: dict[str, object] = {}  # node name -> a session with its credentials (publish_junk)

    def publish_junk(self, pairs: list[tuple[str, bytes]]) -> None:
        """Malformed or fuzzed payloads (``garbage``, ``fuzz``), each put with the credentials of
        the node whose key it is, as a member with a bug would (the launcher's own may not put on
        the team's keys; ``orchestration.security``). Without credentials, from this session."""
        from orchestration import security
        from common.transport.zenoh_transport import ZenohTransport

        owner = {}
        if self.creds is not None:
            for key, _ in pairs:
                if key not in owner:
                    name = security.owner_of(self.keys.prefix, key)
                    owner[key] = name if name in self.creds.node_configs else "launcher"
            fresh = False
            for name in sorted(set(owner.values()) - {"launcher"} - set(self._members)):
                member = ZenohOptions(connect=self.connect, config_file=str(self.creds.node_configs[name]),
                                      prefix=self.opts.prefix, open_timeout=5.0)
                self._members[name] = ZenohTransport(member, name=f"junk-{name.replace('/', '-')}")
                fresh = True
            if fresh:  # let the new sessions learn the subscribers from the router (and keep recording)
                end = time.monotonic() + 0.3
                while time.monotonic() < end:
                    self.transport.poll(0.02)
        for idx, (key, data) in enumerate(pairs):
            name = owner.get(key, "launcher")
            (self.transport if name == "launcher" else self._members[name]).publish_raw(key, data)
            if idx % 200 == 199:
                self.transport.poll(0.005)  # let the burst drain (and keep recording)

    def close(self) -> None:
        for t in self._members.values():
            t.close()
        self._members.clear()

    def request(self, msg) -> None:
        from orchestration import faults as faultlib

        spec = str(msg.args.get("spec", "")) if isinstance(msg, Control) and msg.command == "fault" else ""
        try:
            fault = faultlib.parse(spec, self.scenario.team.n)
            rec = self.apply(fault)
            answer = {"spec": spec, "ok": True, "epoch": rec.epoch, "result": rec.result}
        except Exception as exc:  # a bad request must not end the run
            answer = {"spec": spec, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        self.transport.publish(self.keys.fault_log, Control("fault_done", args=answer))

    def apply(self, fault):
        from orchestration import faults as faultlib

        log.warning("fault: %s", fault.text)
        n = self.scenario.team.n
        result: dict = {}
        now = time.monotonic()
        if fault.node is not None:
            p = self.by_name.get(fault.node)
            if p is None or p.proc is None:
                raise ValueError(f"{fault.node}: not started by this launcher")
            if fault.action in ("kill", "restart") and self.deaths is not None:
                if p.proc.poll() is not None and p.name not in self.faulted:
                    self.deaths.died(p, now)  # it had died on its own already: that is a death too
                self.deaths.cancel(p.name)
            if fault.action == "kill":
                _signal(p, signal.SIGKILL)
                p.proc.wait()
                self.faulted.add(p.name)
            elif fault.action == "stop":
                _signal(p, signal.SIGSTOP)
            elif fault.action == "cont":
                _signal(p, signal.SIGCONT)
            elif fault.action == "restart":
                if p.proc.poll() is None:
                    _signal(p, signal.SIGKILL)
                    p.proc.wait()
                now = time.monotonic()
                result["pid"] = self.respawn(p)
        elif fault.action in ("drop", "restore", "delay", "partition", "heal"):
            self.transport.publish(self.keys.fault_link, faultlib.link_control(fault, n))
        elif fault.action == "deteriorate":
            scale = float(fault.args[1]) if len(fault.args) > 1 else 0.0
            self.transport.publish(self.keys.control, Control("deteriorate", robot=fault.robot, value=scale))
        elif fault.action == "garbage":
            junk = garbage.payloads(self.keys, n, s=len(self.scenario.prior.x0), seed=self.scenario.run.seed)
            self.publish_junk(junk)
            result["sent"] = len(junk)
        elif fault.action == "fuzz":
            from orchestration import fuzz

            junk = fuzz.payloads(self.keys, n, int(fault.args[0]), s=len(self.scenario.prior.x0),
                                 seed=self.scenario.run.seed + len(self.monitor.records))
            self.publish_junk(junk)
            result["sent"] = len(junk)
        elif fault.action == "rogue":
            result = self._rogue(fault.robot)
        return self.monitor.applied(fault, now, result)

    def respawn(self, p: NodeProcess) -> int:
        """Start a dead node again: a robot with ``--rejoin``, the base station with ``--recover``,
        the target with ``--resume-after`` the last epoch whose truth was seen. Returns the pid."""
        self.replaced.append(NodeProcess(p.name, p.argv, p.log_path, p.proc, cpu=p.cpu))
        count = self.restarts[p.name] = self.restarts.get(p.name, 0) + 1
        role = p.name.split("/")[0]
        argv = list(p.argv)
        if "--resume-after" in argv:  # a target restarted before: the new epoch replaces the old
            at = argv.index("--resume-after")
            del argv[at:at + 2]
        flag = {"robot": ["--rejoin"], "base": ["--recover"],
                "target": ["--resume-after", str(self.monitor.epoch)]}.get(role, [])
        p.argv = [a for a in argv if a not in ("--rejoin", "--recover")] + flag
        p.log_path = p.log_path.with_name(f"{p.name.replace('/', '_')}.restart{count}.log")
        if self.deaths is not None:
            self.deaths.token_gone.pop(p.name, None)  # the old process's token, not the new one's
        _spawn(p)
        self.faulted.discard(p.name)
        _write_state(self.out, self.scenario, self.opts, self.connect, self.everything, self.creds)
        return p.proc.pid

    def _rogue(self, robot: int) -> dict:
        """A team member's forgeries, then a stranger without credentials (ACL and auth at work)."""
        import numpy as np

        from common.maths.graphs import complete_graph
        from common.wire.messages import Heartbeat, Measurement, Plan
        from common.transport.zenoh_transport import ZenohTransport

        n = self.scenario.team.n
        s = len(self.scenario.prior.x0)
        result: dict = {"robot": robot}
        config_file = str(self.creds.node_configs[f"robot/{robot}"]) if self.creds else self.opts.zenoh_config
        member = ZenohOptions(connect=self.connect, config_file=config_file, prefix=self.opts.prefix, open_timeout=5.0)
        other = (robot + 1) % n
        forged = [
            (self.keys.plan, Plan(ROGUE_PLAN_VER, 0, complete_graph(n).astype(bool), np.full((n, n), 1.0 / n),
                                  None, "rogue", robot, 0)),
            (self.keys.heartbeat(other), Heartbeat(0, other, 1.0, np.eye(s), np.zeros(s), np.eye(s), np.zeros(3),
                                                   ROGUE_PLAN_VER, True)),
            (self.keys.measurement(other), Measurement(10 ** 6, other, np.zeros(s), np.eye(s))),
            (self.keys.control, Control("stop")),
        ]
        with ZenohTransport(member, name=f"rogue-{robot}") as t:
            time.sleep(0.2)
            for key, msg in forged:
                t.publish(key, msg)
            time.sleep(0.2)
        result["forged"] = [k for k, _ in forged]
        stranger = ZenohOptions(connect=self.connect, prefix=self.opts.prefix, open_timeout=0.3)
        try:
            with ZenohTransport(stranger, name="stranger") as t:
                t.publish(self.keys.plan, forged[0][1])
            result["anonymous_refused"] = False
        except ConnectionError:
            result["anonymous_refused"] = True
        return result


ROGUE_PLAN_VER = 10 ** 6  # the version of a forged plan: no base station ever reaches it
