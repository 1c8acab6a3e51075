"""The Zenoh cluster launcher behind ``run_cluster.py``: one OS process per node, a recorder here.

1. Write the exact scenario to ``<out>/scenario.json`` (every process reads the same one).
2. Start a router (``python -m orchestration.router``) unless an external one is given, then the target,
   the base station and n robots, each ``python -m <pkg>`` in its own session and process group,
   output to ``<out>/logs/<node>.log`` (read by humans only, never parsed).
3. Open this process's transport and host the recorder on it (it writes the run database).
4. Startup barrier: every node's liveliness token, then a settle, then ``Control('go')`` (sent
   again if the first epoch does not appear).
5. Run until the recorder has every epoch (lockstep) or the target has ended and the stragglers
   are in (realtime). Fail on a stall, the time limit, or (``on_death="abort"``) a node's death;
   by default a death is recorded and the team goes on (``on_death``, below).
6. Ask every node for its counters (``report`` on ``{p}/shell``; the answers name the request,
   and the nodes' own reports, every 2 s, keep what a killed process counted), SIGTERM every process group,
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
fault killed is not a failure of the run; one that dies on its own is recorded as a death
(``orchestration.deaths``), and one the team lost otherwise (frozen, or its liveliness gone) owes
no final counters; one alive by every sign that does not answer the report request fails the run.

Why one long function: :func:`run_cluster` is the run's phases in order (start, barrier, run,
counters, stop), and they share the run's state (processes, session, recorder, deaths) and its
one ``try/finally`` that stops every process whatever happens; the parts that stand alone live
in :mod:`orchestration.processes`, :mod:`orchestration.deaths` and :mod:`orchestration.injector`.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from common.scenario.config import Scenario
from common.transport import placement as placement_lib
from common.transport import wakeup
from common.transport.base import NodeHost
from common.transport.cli import ZenohOptions
from common.wire.keys import Keys
from common.wire.messages import Control
from orchestration import garbage, preflight
from orchestration.deaths import Deaths
from orchestration.injector import Injector
from orchestration.injector import reason as injector_reason
from orchestration.preflight import free_port
from orchestration.processes import (
    Abort,
    Interrupted,
    NodeProcess,
    node_argv,
    node_names,
    on_signals,
    restore_signals,
    signal_group,
    spawn,
    stop_all,
    write_state,
)
from orchestration.recorder import RecorderNode
from orchestration.resolve import resolve
from orchestration.rundb import RunDatabase

log = logging.getLogger(__name__)

DEAD_CHECK_EVERY = 0.2  # seconds between looks at whether a node process has exited, during a run
COMMIT_EVERY = 1.0  # s between commits of the run database during a run (what a crash would keep)
ROUTER_LISTEN_TIMEOUT = 15.0  # s for the launcher's own router to listen (it does in ~0.3 s when idle)
LAUNCHER_OPEN_TIMEOUT = 10.0  # s for this process's session, opened once the router listens
STARTUP_WAITING = 10.0  # s after which a launcher waiting for nodes started elsewhere says whom it waits for
#: s of a pause of the launcher's loop (it takes ~20 ms a turn) that counts as having been suspended: half
#: zenoh's 10 s session lease, past which the nodes find its liveliness token gone and exit (EXIT_ORPHANED)
SUSPENDED_GAP = 5.0
#: malformed messages the launcher's recorder logs to the terminal before only counting them (the
#: summary gives the count; each node's log holds its own first lines, common.transport.zenoh_transport)
LAUNCHER_MALFORMED_LINES = 5
#: s the nodes have to exit on their own once the router died or they lost this launcher, counted from
#: that loss (Deaths.lost_at): a node thawed with the launcher (a paused VM) holds for
#: common.transport.shell.FROZEN_SETTLE s first, then its close may take CLOSE_WATCHDOG s and 1 s more
ORPHAN_GRACE = 7.0
#: Control('report').value of the end-of-run request: the answers echo it (``reply_to``), a
#: node's periodic reports (common.transport.shell.STATS_EVERY) carry none
REPORT_REQUEST = 1.0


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
    #: where each of ``faults`` came from, for the errors that name it: "" for a --fault line,
    #: "PATH, line N" for a --faults-file line (missing ones count as --fault)
    fault_origins: tuple[str, ...] = ()
    pin_cpus: str = "auto"  # one CPU per process (common.transport.placement): auto (when oversubscribed), on, off
    #: CPU wake-up latency request for this host while the run lasts (common.transport.wakeup):
    #: auto (where the device may be written), on (required), off
    cpu_latency: str = "auto"
    on_death: str = "continue"  # a node process that exits on its own: continue | restart | abort
    max_restarts: int = 5  # restart: at most this many restarts of one node within RESTART_WINDOW s
    keep_credentials: bool = False  # keep <out>/zenoh (passwords, configs, plan-signing key) after the run
    force: bool = False  # start even when the team looks too big for this machine's memory (orchestration.preflight)
    connect_timeout: float = preflight.CONNECT_TIMEOUT  # s for an external router (connect) to answer
    #: the connect router was already looked at (preflight.check_connect and check_router, by the
    #: command line before --overwrite): not again
    router_checked: bool = False
    view: str | None = None  # a viewer process (issue 17): native | web | none (records only, with rrd)
    rrd: str | None = None  # the viewer records the run to this .rrd
    viewer_wait: float = 15.0  # s the launcher waits for the viewer before 'go' (then it joins late)


@dataclass
class ClusterResult:
    db_path: Path
    epochs: int
    run_time: float  # seconds from 'go' to the last epoch recorded
    wall_time: float  # everything, start-up and shutdown included
    failures: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)  # node name -> its counters (its latest report)
    processes: dict = field(default_factory=dict)  # node name -> {pid, exit_code, stop_time}
    counters: dict = field(default_factory=dict)
    faults: list = field(default_factory=list)  # FaultRecord.as_dict() of every fault applied (deaths too)
    notes: list = field(default_factory=list)  # what happened on purpose or was survived
    ended_early: str | None = None  # why the run could not go on (target lost for good, router died): exit 3
    storage_error: str | None = None  # the run database could not be written: the run stopped there
    viewer: dict = field(default_factory=dict)  # the viewer process, when there was one (never a failure)
    cpu_latency: dict = field(default_factory=dict)  # the wake-up latency request (common.transport.wakeup)
    #: node name -> zenoh session id -> the last report of that process: a node restarted, or
    #: killed, keeps what its earlier processes reported (every STATS_EVERY s, common.transport.shell)
    lives: dict = field(default_factory=dict)
    #: scheduled faults that were not applied, {fault: its line, why}: refused when due, or never due
    faults_not_applied: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def epoch_rate(self) -> float:
        return self.epochs / self.run_time if self.run_time > 0 else float("nan")


def run_cluster(scenario: Scenario, opts: ClusterOptions,
                on_epoch: Callable[[int], None] | None = None) -> ClusterResult:
    from common.transport.zenoh_transport import ZenohTransport  # zenoh only when a cluster runs
    from orchestration import faults as faultlib
    from orchestration import security

    # every option before anything starts (UsageError: one line, exit code 2)
    preflight.check_cluster_options(scenario, opts)
    if opts.connect and not opts.router_checked:
        preflight.check_connect(opts.connect, opts.connect_timeout)
        preflight.check_router(opts.connect, opts.prefix, opts.zenoh_config, opts.spawn, opts.python)
    preflight.check_out(opts.out)
    opts = absolute_paths(opts)
    schedule = [faultlib.parse(f, scenario.team.n) for f in opts.faults]  # checked by check_cluster_options
    not_applied: list[dict] = []  # scheduled faults refused when due ({fault, why}); those never due join at the end

    t_wall = time.perf_counter()
    out = Path(opts.out)
    # an input of this run in <out>/zenoh (a --zenoh-config copied there): kept when the run's own
    # credentials are removed at its end (those of an earlier run there, overwritten, are not)
    inputs = {Path(opts.zenoh_config).resolve()} if opts.zenoh_config else set()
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
                       "--parent-pid", str(os.getpid())]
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
                                         opts.link_specs, plan_key, plan_pubkey),
                         logs / f"{name.replace('/', '_')}.log", cpu=placement.get(name))
             for name in names] if opts.spawn else []
    by_name = {p.name: p for p in nodes}
    replaced: list[NodeProcess] = []  # processes a restart took the place of
    faulted: set[str] = set()  # nodes a fault killed and nobody restarted yet
    everything = ([router] if router else []) + nodes
    viewer = None  # not in `everything`: no barrier, no death watch, no counters (orchestration.viewer.launch)
    transport = None
    db = RunDatabase(out / "run.sqlite")
    recorder = RecorderNode(scenario, db, keys, verifier=plan_verifier)
    lives: dict[str, dict] = {}  # node -> zenoh session id (one per process) -> that process's last report
    fresh: set[str] = set()  # the nodes that answered the end-of-run report request
    lost: set[str] = set()  # nodes the team lost without a death (frozen, liveliness gone): excused at the end
    notes: list[str] = []
    monitor = None
    epochs_seen = 0
    run_time = 0.0
    ended_early: str | None = None
    deaths = None
    previous_handlers = on_signals()
    launcher_cpus = placement_lib.available_cpus()
    launcher_pinned = False
    injector = None
    latency = wakeup.LatencyRequest(None, "not asked")
    try:
        # before any process starts, so that start-up (the barrier) runs with the CPUs awake too
        try:
            latency = wakeup.request(opts.cpu_latency)
        except OSError as exc:  # "on" where it cannot be held (preflight checked the device already)
            raise Abort([f"--cpu-latency on: {exc}"]) from None
        # every process is started before this process opens a session (never fork after open)
        for p in everything:
            spawn(p)
        if opts.view or opts.rrd:
            from orchestration.viewer import launch as viewer_launch

            viewer = viewer_launch.start(out, opts.python, scenario_json, opts_for("viewer"), opts.view, opts.rrd,
                                         opts.log_level)
        write_state(out, scenario, opts, connect, everything, creds)
        from base_station.node import BaseStationNode

        recorder.write_initial_plan(BaseStationNode(scenario, keys).plan)
        # this process's threads (zenoh's included, those of its session to come) on the launcher's
        # CPU; undone at the end, for every thread
        if placement.get("launcher") is not None:
            launcher_pinned = placement_lib.pin_threads([placement["launcher"]])
        if router is not None:  # a router that cannot listen is reported now, not after the barrier
            why = preflight.reach(connect, ROUTER_LISTEN_TIMEOUT, router.proc)
            if why is not None:
                raise Abort([router.with_tail(f"the router did not listen on {connect[0]}: {why}")])
        transport = ZenohTransport(node_opts, name="launcher", log_malformed=LAUNCHER_MALFORMED_LINES)
        alive: set[str] = set()

        token_gone: dict[str, tuple[float, int]] = {}  # node -> when its token vanished, and the epoch then
        checked = {"at": 0.0}

        def on_alive(key: str, up: bool) -> None:
            name = keys.node_of_token(key)
            (alive.add if up else alive.discard)(name)
            if up:
                token_gone.pop(name, None)
                if name in names and name not in by_name:  # a node started elsewhere is back (by hand)
                    faulted.discard(name)
            else:
                token_gone.setdefault(name, (time.monotonic(), monitor.epoch if monitor is not None else -1))
                checked["at"] = 0.0  # look at the processes at once
                if key == keys.launcher_alive and deaths is not None:  # the router lost this session: so did every node
                    deaths.token_lost(monitor.epoch)

        unspawned = [name for name in names if name not in by_name]  # --no-spawn: known by liveliness only
        digest = scenario.digest()
        other_scenario: dict[str, float] = {}  # node started elsewhere with another scenario -> when first told

        def on_stats(key: str, msg) -> None:
            if isinstance(msg, Control) and msg.command == "stats":
                a = msg.args
                name = f"{a.get('role')}/{a.get('id')}"
                lives.setdefault(name, {})[str(a.get("zid"))] = a  # a process keeps its place: the newest is last
                if a.get("reply_to") == REPORT_REQUEST:
                    fresh.add(name)
                if name in unspawned and a.get("scenario") not in (None, digest):
                    other_scenario.setdefault(name, time.monotonic())  # started elsewhere with another scenario

        transport.watch_liveliness(keys.all_alive, on_alive)
        transport.subscribe(keys.all_stats, on_stats)
        requests: list[Control] = []
        transport.subscribe(keys.fault_request, lambda k, m: requests.append(m))
        host = NodeHost(recorder, transport, liveliness_key=keys.launcher_alive)
        monitor = faultlib.FaultMonitor(keys, n, scenario.time.T, verifier=plan_verifier)
        monitor_host = NodeHost(monitor, transport)
        injector = Injector(scenario, opts, keys, transport, by_name, replaced, faulted, monitor, creds, connect,
                             out, everything)
        deaths = injector.deaths = Deaths(opts, monitor, injector, faulted, token_gone)

        def vanished(now: float, final: bool = False) -> str | None:
            """Record the nodes started elsewhere whose liveliness token vanished (Deaths.vanished),
            unless they lost this launcher (a pause of its own, or its own token gone at the router:
            the reason the run ends, returned)."""
            gone = [name for name in unspawned if name in token_gone and name not in faulted]
            if not gone:
                return None
            pids = {name: list(per.values())[-1].get("pid") for name, per in lives.items()}
            return deaths.vanished(gone, now, pids, final)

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
        # every node's token; a node started elsewhere also reports (it does once it sees this
        # launcher's token) the scenario it runs, which must be this run's
        def check_scenarios(waited: float = 0.0) -> None:
            """Abort when nodes run another scenario: once every node has reported, or ``waited``
            seconds after the first such report (so that the others' reports name them too)."""
            if other_scenario and time.monotonic() - min(other_scenario.values()) >= waited:
                raise Abort([f"{', '.join(sorted(other_scenario))} {'runs' if len(other_scenario) == 1 else 'run'} "
                             f"another scenario than this launcher's: start every node with the launcher's "
                             f"--scenario-json {scenario_json} (python -m orchestration.resolve writes one)"])

        def missing() -> list[str]:
            silent = sorted(set(unspawned) - set(lives))  # alive, but never reported (the scenario it runs unknown)
            return sorted(set(names) - alive) or [f"{name} (alive, but no report)" for name in silent]

        say_waiting = time.monotonic() + STARTUP_WAITING  # nodes started elsewhere may be slow to come: say so
        while not set(names) <= alive or not all(name in lives for name in unspawned):
            check_scenarios(waited=2.0)
            transport.poll(0.05)
            gone = exited()
            if gone:
                raise Abort([p.with_tail(f"{p.name} exited during start-up with code {p.proc.returncode}")
                              for p in gone])
            now = time.monotonic()
            if now > deadline:
                raise Abort([f"startup barrier: missing {', '.join(missing())} after {opts.startup_timeout} s"])
            if unspawned and now > say_waiting:
                say_waiting = float("inf")
                log.warning("start-up: still waiting for %s at %s (started elsewhere: with this run's scenario.json, "
                            "--connect and --prefix %s?); giving up %.0f s from now", ", ".join(missing()),
                            ", ".join(connect), opts.prefix, deadline - now)
        check_scenarios()
        if viewer is not None:
            viewer_launch.wait_up(viewer, transport, opts.prefix, opts.viewer_wait)
        if opts.garbage_rounds or any(f.action in ("garbage", "fuzz") for f in schedule):
            injector.prepare_junk()
        rogues = sorted({f.robot for f in schedule if f.action == "rogue"})
        if rogues:
            injector.prepare_rogue(rogues)
        settle_end = time.monotonic() + opts.settle
        while time.monotonic() < settle_end:
            transport.poll(0.02)
        transport.publish(keys.control, Control("go"))
        last_go = run_start = time.monotonic()
        injector.t_go = run_start

        # --- the run -----------------------------------------------------------------------
        garbage_epochs = garbage.round_epochs(scenario.time.T, opts.garbage_rounds)
        garbage_due = next(garbage_epochs, None)  # the epoch of the next --garbage round (None: no more)
        junk = garbage.payloads(keys, n, s=len(scenario.prior.x0), seed=scenario.run.seed) \
            if garbage_due is not None else []
        garbage_rounds: list[dict] = []  # each --garbage round's counts (publish_junk: "sent")
        realtime = scenario.run.mode == "realtime"
        time_limit = (scenario.time.T / scenario.run.rate_hz + 60.0) if realtime else float("inf")
        last_progress = last_commit = time.monotonic()
        ended_at = None
        target_gone_at = None
        loop_at = time.monotonic()
        try:
            while True:
                transport.poll(0.02)
                injector.pump_junk()  # a garbage or fuzz burst, a slice a turn
                host.tick()
                monitor_host.tick()
                now = time.monotonic()
                if now - loop_at > SUSPENDED_GAP:  # this process did not run (Ctrl-Z): the nodes may lose it
                    deaths.paused(now - loop_at, monitor.epoch)
                loop_at = now
                for f in [f for f in schedule if (f.at_s is not None and now - run_start >= f.at_s)
                          or (f.at_epoch is not None and monitor.epoch >= f.at_epoch)
                          or (f.at_s is None and f.at_epoch is None)]:
                    schedule.remove(f)
                    try:
                        injector.apply(f)
                    except Abort:
                        raise
                    except Exception as exc:  # refused (the injector logged it): reported as not applied
                        not_applied.append({"fault": f.text, "why": f"refused: {injector_reason(exc)}"})
                while requests:
                    injector.request(requests.pop(0))
                ended_early = deaths.sweep(exited(every=DEAD_CHECK_EVERY), now, router)
                if ended_early:
                    break
                ended_early = vanished(now) or deaths.token_verdict(now)
                if ended_early:
                    break
                deaths.restart_due(now)
                if "target/0" in faulted and not deaths.pending("target/0"):
                    target_gone_at = target_gone_at or now
                    if now - target_gone_at > 2.0:
                        own = [d for d in deaths.records if d.node == "target/0"]  # none: a fault killed it
                        why = (f"it died: {own[-1].action}" if own else
                               "killed by a fault; --on-death acts on deaths of a node's own, a 'restart target' "
                               "fault brings it back")
                        ended_early = (f"the target was lost after epoch {monitor.epoch} and not restarted ({why}); "
                                       "run ended there")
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
                while garbage_due is not None and epochs_seen >= garbage_due:
                    garbage_due = next(garbage_epochs, None)
                    garbage_rounds.append({})
                    injector.publish_junk(junk, garbage_rounds[-1])  # counted as it goes out
                if db.failure is not None:  # disk full, read-only: nothing more can be recorded
                    raise Abort([f"the run database could not be written: {db.failure}"])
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
                    raise Abort([f"stalled at epoch {epochs_seen} of {scenario.time.T} for {opts.stall_timeout} s"])
                if now - run_start > time_limit + deaths.target_down:
                    raise Abort([f"realtime run exceeded its time limit of {time_limit:.0f} s"])
        except (Abort, Interrupted) as exc:  # the run is over; the nodes' counters are still asked for below
            failures.extend(exc.reasons)
        run_time = (last_progress if failures or ended_early else time.monotonic()) - run_start
        # a node that died as the run ended is a death like any other, not a failure to stop
        ended_early = deaths.sweep(exited(), time.monotonic(), router, final=True) or ended_early
        ended_early = vanished(time.monotonic(), final=True) or ended_early
        # let the stragglers in (heartbeats of the last epoch in realtime, acks)
        tail_end = time.monotonic() + (0.5 if realtime and not failures else 0.0)
        while time.monotonic() < tail_end:
            transport.poll(0.02)
        # --- counters from every node ---------------------------------------------------------
        def gone_why(name: str) -> str | None:
            """Why the team has lost ``name`` though no death of it was recorded, or None: it is
            alive as far as anybody can tell, and owes the launcher its final counters."""
            p = by_name.get(name)
            how = injector.frozen(p) if p is not None and p.proc is not None else None
            if how is not None:
                return "frozen by a stop fault" if how == "fault" else "frozen (stopped by a signal from outside)"
            if name not in alive:
                return "its liveliness token is gone"
            return None  # a hung process whose session keeps its token alive still fails the run

        expected = {name for name in names if name not in faulted and gone_why(name) is None}
        transport.publish(keys.shell, Control("report", value=REPORT_REQUEST))
        report_end = time.monotonic() + (2.0 if failures or ended_early else 5.0)
        asked = time.monotonic()
        while not expected <= fresh and time.monotonic() < report_end:
            transport.poll(0.05)
            if time.monotonic() - asked > 1.0:  # a node restarted late may not have been listening
                transport.publish(keys.shell, Control("report", value=REPORT_REQUEST))
                asked = time.monotonic()
        ended_early = deaths.sweep(exited(), time.monotonic(), router, final=True) or ended_early
        if deaths.router_died or deaths.launcher_lost:  # every node exits (EXIT_ORPHANED) once it notices: let them
            # counted from the loss: a node that stayed (its session came back before it looked) never
            # exits, and the ones that noticed did so at once
            orphan_end = (deaths.lost_at if deaths.lost_at is not None else time.monotonic()) + ORPHAN_GRACE
            while time.monotonic() < orphan_end and any(
                    p.proc is not None and p.proc.poll() is None and injector.frozen(p) is None  # frozen: never exits
                    for p in nodes if p.name not in faulted):
                time.sleep(0.05)
            ended_early = deaths.sweep(exited(), time.monotonic(), router, final=True) or ended_early
        ended_early = vanished(time.monotonic(), final=True) or ended_early
        # a node the team has lost (and no death of it recorded) owes no final report: its last
        # periodic one counts (every STATS_EVERY s); one alive by every sign that does not answer does
        end_time = time.time()
        for name in sorted(set(names) - fresh - faulted):
            why = gone_why(name)
            if why is None:
                continue
            expected.discard(name)
            lost.add(name)
            last = list(lives.get(name, {}).values())[-1:]
            notes.append(f"no final counters from {name} (gone: {why}): " + (
                f"its last periodic report, {end_time - float(last[0].get('time', end_time)):.1f} s before the end, "
                "counts" if last else "it never reported"))
        missing = expected - fresh - faulted
        if missing and not failures and not ended_early:
            failures.append(f"no counters from {sorted(missing)} (alive: liveliness token present, not frozen, "
                            "yet no answer to the report request)")
        if not opts.spawn:
            transport.publish(keys.shell, Control("exit"))
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                transport.poll(0.05)
        counters = _counters(lives, transport, sum(r.get("sent", 0) for r in garbage_rounds))
    except (Abort, Interrupted) as exc:
        failures.extend(exc.reasons)
        counters = _counters(lives, transport, 0) if transport is not None else {}
    except (RuntimeError, MemoryError, OSError) as exc:
        why = out_of_resources(exc)
        if why is None:
            raise
        failures.append(why)  # the run's record is still written below, as for any failure
        counters = _counters(lives, transport, 0) if transport is not None else {}
    finally:
        for sig in previous_handlers:  # cleanup is bounded (STOP_GRACE): let nothing interrupt it
            signal.signal(sig, signal.SIG_IGN)
        latency.release()  # first: nothing below may keep the host's CPUs polling
        try:
            # nodes first (so they never see the launcher vanish), then this session, then the router
            for p in replaced:  # what a restart replaced is dead already; reap it quietly
                if p.proc is not None and p.proc.poll() is None:
                    signal_group(p, signal.SIGKILL)
                if p.proc is not None:
                    p.proc.wait()
            for p in nodes:  # a frozen process cannot act on SIGTERM
                if p.proc is not None and p.proc.poll() is None:
                    signal_group(p, signal.SIGCONT)
            # a node the team lost may exit as it thaws (code 3: it finds its launcher gone): no failure
            stop_all([p for p in nodes if p.name not in faulted and p.name not in lost], failures, notes)
            # those already dead or lost: their ends are recorded (deaths, faults), no notes of their own
            stop_all([p for p in nodes if p.name in faulted or p.name in lost], [], None)
            if viewer is not None:
                viewer_launch.stop(viewer)
            if injector is not None:
                injector.close()
            if transport is not None:
                transport.close()
            if router is not None:
                stop_all([router], *(([], None) if router.name in faulted else (failures, notes)))
        finally:
            if not opts.keep_credentials:
                _remove_credentials(out / "zenoh", failures, keep=inputs)
            if launcher_pinned:
                placement_lib.pin_threads(launcher_cpus)
            restore_signals(previous_handlers)
    recorder.close(counters)
    processes = {p.name: {"pid": p.proc.pid if p.proc else None, "exit_code": p.exit_code,
                          "stop_time": p.stop_time, "cpu": p.cpu} for p in everything}
    db.set_meta("engine", "zenoh")
    db.set_meta("wall_time", time.perf_counter() - t_wall)
    db.set_meta("wall_run_time", run_time)
    db.set_meta("wall_processes", processes)
    stats = {name: list(per.values())[-1] for name, per in lives.items()}  # each node's newest process
    db.set_meta("wall_node_stats", stats)
    earlier = {name: list(per.values())[:-1] for name, per in lives.items() if len(per) > 1}
    if earlier:  # only when a node had more than one process: other runs record what they did before
        db.set_meta("wall_node_earlier_stats", earlier)
    db.set_meta("launcher_pid", os.getpid())
    latency_record = latency.record()
    db.set_meta("cpu_latency", latency_record)
    db.set_meta("endpoints", list(connect))
    if not failures and not ended_early and recorder.epochs_written < scenario.time.T:
        failures.append(f"only {recorder.epochs_written} of {scenario.time.T} epochs recorded")
    db.set_meta("failures", failures)  # the record says what the launcher says
    fault_records = [r.as_dict() for r in monitor.records] if monitor is not None else []
    db.set_meta("faults", fault_records)
    not_applied += [{"fault": f.text, "why": "the run ended before it was due"} for f in schedule]
    db.set_meta("faults_not_applied", not_applied)
    if deaths is not None:
        notes[:0] = deaths.final_notes()  # the deaths first, as they happened
    db.set_meta("fault_notes", notes)
    db.set_meta("recorder_stats", recorder.stats)
    if viewer is not None:
        db.set_meta("wall_viewer", viewer.summary())  # wall_: not part of the run's deterministic record
    if ended_early:
        db.set_meta("ended_early", ended_early)
    if deaths is not None:
        db.write_deaths([d.row() for d in deaths.records])
    db.commit()
    result = ClusterResult(out / "run.sqlite", recorder.epochs_written, run_time, time.perf_counter() - t_wall,
                           failures, stats, processes, counters, fault_records, notes, ended_early,
                           lives=lives, faults_not_applied=not_applied,
                           storage_error=db.failure, viewer=viewer.summary() if viewer is not None else {},
                           cpu_latency=latency_record)
    db.close()
    return result


def out_of_resources(exc: BaseException) -> str | None:
    """The failure line for an error that says this process ran out of what the system gives it
    (a thread, memory, a process, a file), naming the limits to look at; None for any other error."""
    import errno

    limits = "a virtual memory (ulimit -v), process (ulimit -u) or open-file (ulimit -n) limit?"
    if isinstance(exc, RuntimeError) and "can't start new thread" in str(exc):
        return f"this launcher could not start a thread ({exc}): {limits}"
    if isinstance(exc, MemoryError):
        return f"this launcher ran out of memory: {limits}"
    if isinstance(exc, OSError) and exc.errno in (errno.EAGAIN, errno.ENOMEM, errno.EMFILE, errno.ENFILE):
        return f"this launcher could not get a system resource ({os.strerror(exc.errno)}): {limits}"
    return None


def absolute_paths(opts: ClusterOptions) -> ClusterOptions:
    """``opts`` with every path a child process is handed made absolute, against this process's
    working directory (the one the paths were given in): the children run in the repository
    (:func:`orchestration.processes.spawn`), and the process table (``cluster.json``) is read from
    anywhere. Everything the run derives from them (``<out>/scenario.json``, the logs, the
    credentials, the plan-signing key) is then absolute too."""
    def absolute(path: str | None) -> str | None:
        return None if path is None else os.path.abspath(path)

    return replace(opts, out=Path(os.path.abspath(opts.out)), zenoh_config=absolute(opts.zenoh_config),
                   rrd=absolute(opts.rrd))


def _counters(lives: dict, transport, garbage_sent: int) -> dict:
    """The run record's counters: robot node counters summed (as in memory), link emulation,
    malformed messages per node and the messages published; over every process of a node (a
    killed or restarted one's last report counts too: ``lives``, node -> session id -> report)."""
    c: dict[str, int] = {}
    reports = [(name, a) for name, per in sorted(lives.items()) for a in per.values()]
    robots = [a for name, a in reports if name.startswith("robot/")]
    names = sorted({k for a in robots for k in a.get("node", {})})
    for k in names:
        c[f"robot_{k}"] = sum(int(a["node"].get(k, 0)) for a in robots)
    c["link_lost"] = sum(int(a.get("link_lost", 0)) for a in robots)
    c["link_delayed"] = sum(int(a.get("link_delayed", 0)) for a in robots)
    by_distance = sum(int(a.get("link_lost_distance", 0)) for a in robots)
    if by_distance:  # only with link.distance_model on: other runs record what they did before it existed
        c["link_lost_distance"] = by_distance
    c["messages_published"] = sum(int(a["transport"]["published"]) for _, a in reports)
    for name, a in reports:
        key = f"malformed_{name.replace('/', '_')}"
        c[key] = c.get(key, 0) + int(a["transport"]["malformed"])
    if transport is not None:
        c["malformed_launcher"] = int(transport.stats.malformed)
    c["garbage_sent"] = garbage_sent
    return c


def _remove_credentials(folder: Path, failures: list[str], keep: set[Path] = frozenset()) -> None:
    """The run's passwords, client configs, TLS files and plan-signing key, gone with the run;
    ``keep``: this run's inputs in it, left with the folders holding them."""
    import shutil

    if not folder.exists():
        return
    keep = {k for k in keep if k.is_relative_to(folder.resolve())}
    try:
        if not keep:
            shutil.rmtree(folder)
            return
        for p in sorted(folder.rglob("*"), key=lambda p: len(p.parts), reverse=True):  # deepest first
            if p.resolve() in keep:
                continue
            if p.is_dir() and not p.is_symlink():
                if not any(p.iterdir()):
                    p.rmdir()
            else:
                p.unlink()
    except OSError as exc:
        failures.append(f"could not remove the run's credentials in {folder}: {exc}")


