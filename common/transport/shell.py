"""The loop every node process runs: open a Zenoh transport, host the node, poll and tick, close.

Used by ``python -m robot_agent``, ``python -m base_station`` and ``python -m target_sim``.
Besides the node's own keys, a shell listens on ``{p}/shell`` for the launcher's commands
(``report``: publish this process's counters on ``{p}/shell/stats/{role}/{id}``, the answer
naming the request, ``reply_to``; the shell also reports by itself when the launcher's token
appears and every ``STATS_EVERY`` s, so what a killed process counted is not lost; ``exit``:
stop), and watches the launcher's liveliness: a node whose launcher has vanished exits instead
of lingering. SIGINT and SIGTERM end the loop; the session is always closed.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from common.scenario import config
from common.transport import placement, wakeup
from common.transport.base import NodeHost, Presence
from common.transport.cli import (
    OneLineParser,
    StopFlag,
    ZenohOptions,
    add_zenoh_args,
    close_watchdog,
    profiled,
    setup_logging,
    zenoh_options,
)
from common.wire.keys import Keys
from common.wire.messages import Control

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_ORPHANED = 3
#: seconds the loop may stand still before the process counts as having been frozen (normal turns
#: take at most 50 ms, a node's question 1 s; a session's lease is 10 s): the liveliness changes
#: that follow are held for FROZEN_SETTLE s, the launcher's token checked before the node is told
#: (common.transport.base.NodeHost)
FROZEN_GAP = 2.0
FROZEN_SETTLE = 1.0
#: seconds between a node's own reports of its counters (besides the launcher's ``report``), so
#: that what a process counted survives its SIGKILL but for the last few seconds
STATS_EVERY = 2.0


class LinkFaults:
    """The launcher's link faults (``Control('link')`` on ``Keys.fault_link``, from
    ``orchestration.faults``) for one robot, applied to its transport's link emulator: a transport
    without one gets a perfect one (the scenario's defaults) the first time. Messages are queued
    as they arrive and applied by :meth:`apply`, in the shell's loop."""

    def __init__(self, transport: Any, keys: Keys, robot: int):
        self.transport = transport
        self.robot = robot
        self._pending: list = []
        transport.subscribe(keys.fault_link, lambda k, m: self._pending.append(m))

    def apply(self) -> None:
        while self._pending:
            msg = self._pending.pop(0)
            if getattr(msg, "command", None) != "link":
                continue
            if self.transport.link is None:
                from common.transport.linkemu import LinkEmulator

                self.transport.link = LinkEmulator(self.robot, config.Link())
            try:
                self.transport.link.apply_fault(str(msg.args.get("mode")), msg.args.get("pairs", []),
                                                float(msg.args.get("delay_ms", 0.0)))
            except (TypeError, ValueError) as exc:
                log.warning("robot %d: bad link fault %s: %s", self.robot, msg.args, exc)


def rss_kb() -> int:
    """Resident set size of this process, from /proc (0 where unavailable)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _cpu_seconds() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def add_scenario_source_args(p: argparse.ArgumentParser) -> None:
    """Scenario flags of a node shell: the launcher's JSON file, or the same flags as run_cluster."""
    from common.scenario.flags import add_scenario_args

    add_scenario_args(p)
    p.add_argument("--scenario-json", default=None, metavar="FILE",
                   help="the exact scenario (as written by run_cluster); not with --scenario or a scenario "
                        "flag above (put the values in the file)")


def scenario_from_shell_args(args: argparse.Namespace) -> config.Scenario:
    """The scenario of ``--scenario-json``, or of the scenario flags: a flag beside the file is
    refused (:func:`common.scenario.flags.check_exact`), as the launcher refuses it."""
    from common.scenario.flags import check_exact, scenario_from_args

    check_exact(args)
    if args.scenario_json is not None:  # given empty: refused by load_json, not ignored
        return config.load_json(args.scenario_json, "--scenario-json")
    return scenario_from_args(args)


def _pid(text: str) -> int:
    """argparse ``type`` of ``--parent-pid``: a process id (an integer >= 1)."""
    try:
        pid = int(text)
    except ValueError:
        pid = 0
    if pid < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a process id (an integer >= 1)")
    return pid


def node_parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_source_args(p)
    add_zenoh_args(p)
    p.add_argument("--parent-pid", type=_pid, default=None, metavar="PID",
                   help="exit (code 3) once this process's parent is no longer PID, even if this node never "
                        "saw the launcher's liveliness token (a launcher killed during start-up)")
    p.add_argument("--cpu-latency", choices=wakeup.MODES, default="off",
                   help="hold this host's CPUs out of deep idle states while the node runs (Linux PM QoS, root; "
                        "common/transport/wakeup.py): for a node on a host without a launcher of run_cluster.py, "
                        "which holds it for its own host (default off)")
    return p


def run_node(role: str, node_id: int, node: Any, scenario: config.Scenario, opts: ZenohOptions, *,
             link: Any = None, stop: StopFlag | None = None, link_faults: bool = False,
             parent_pid: int | None = None) -> int:
    """Run ``node`` until a signal, an ``exit`` command or the launcher's disappearance (its token
    vanishing; with ``parent_pid``, also this process's parent no longer being that process).
    The host serves and asks what the node serves and asks (``common.transport.base``);
    ``link_faults`` (a robot): the launcher's link faults are applied to its link emulator.
    Without ``parent_pid`` (a node started by hand), a node whose liveliness token another
    process holds already is refused (EXIT_USAGE, one line on stderr) before it declares its own
    (a look, not a lock: two processes of one id started at the same instant can both pass)."""
    from common.transport.zenoh_transport import Abandoned, ZenohTransport, session_lease  # zenoh only here

    stop = stop or StopFlag()
    keys = Keys(opts.prefix)
    name = f"{role}/{node_id}"
    commands: list[Control] = []
    parent_check = 0.0
    launcher = Presence()  # the launcher's token: .gone once it was seen and has vanished

    report_at = [time.monotonic() + STATS_EVERY]  # this process's next report of its counters

    def on_launcher(key: str, alive: bool) -> None:
        launcher.update("launcher", alive)
        if alive:  # a launcher that just came listens already (it subscribes before its token): report now
            report_at[0] = 0.0

    # lockstep: the hot subscription through a FIFO channel (polls may return up to 50 ms late,
    # which realtime deadlines cannot afford; see common.transport.zenoh_transport)
    def orphaned() -> str | None:  # a launcher gone before this node reached its router: no 90 s wait
        gone = parent_pid is not None and os.getppid() != parent_pid
        return f"the process that started it (pid {parent_pid}) is gone" if gone else None

    def given_up() -> str | None:  # asked before each retry of reaching the router
        return "stopped by a signal" if stop.is_set() else orphaned()

    try:
        transport = ZenohTransport(opts, name=name, link=link, channel=scenario.run.mode == "lockstep",
                                   give_up=given_up)
    except Abandoned as exc:
        log.warning("%s: %s; exiting", name, exc)
        return EXIT_OK if stop.is_set() else EXIT_ORPHANED
    host = None
    try:
        if parent_pid is None:  # started by hand: a second process of one node would corrupt the run
            if _taken(transport, keys.alive(role, node_id)):
                print(f"{role}: bad configuration: {'--id: ' if role == 'robot' else ''}{name} is alive already at "
                      f"{', '.join(opts.connect) or 'the router'} under --prefix {opts.prefix} (another process "
                      f"runs it: start each node once; one lost with its host keeps its token up to the 10 s "
                      f"session lease)", file=sys.stderr)
                return EXIT_USAGE
        transport.subscribe(keys.shell, lambda k, m: commands.append(m))
        transport.watch_liveliness(keys.all_launchers, on_launcher)
        host = NodeHost(node, transport, liveliness_key=keys.alive(role, node_id), frozen_gap=FROZEN_GAP,
                        settle=FROZEN_SETTLE, cut_after=session_lease(opts) / 2)
        faults = LinkFaults(transport, keys, node_id) if link_faults else None
        host.start()
        zid = str(transport.session.info.zid())
        reports = [0]  # the reports this process sent: not among the messages it counts as published
        digest = scenario.digest()

        def report(reply_to: float | None = None) -> None:
            """Publish this process's counters (a failure is logged: a node never dies of its report)."""
            report_at[0] = time.monotonic() + STATS_EVERY
            try:
                transport.publish(keys.stats(role, node_id),
                                  _stats(role, node_id, node, transport, zid, reply_to, reports[0], digest))
                reports[0] += 1
            except Exception as exc:
                log.warning("%s: could not report its counters: %s", name, exc)

        realtime = scenario.run.mode == "realtime"
        code = EXIT_OK
        while not stop.is_set():
            # realtime: wake for the node's next deadline (a slot end, the next epoch), or within
            # 20 ms for the shell's own checks; a node that does not say is polled every 2 ms
            wake = host.wake_in(0.02) if realtime else None
            timeout = 0.05 if not realtime else 0.002 if wake is None else wake
            transport.poll(timeout, stay=True)  # hot messages do not return here one by one
            host.tick()
            if faults is not None:
                faults.apply()
            while commands:
                cmd = commands.pop(0)
                if isinstance(cmd, Control) and cmd.command == "report":  # the answer names the request
                    report(cmd.value)
                elif isinstance(cmd, Control) and cmd.command == "exit":
                    stop.set()
            if time.monotonic() >= report_at[0]:
                report()
            # after a stand-still (this process frozen), the launcher's token is judged once the hold
            # is over: a session cut and reconnected takes it away and back (common.transport.base)
            if launcher.gone and not host.holding:
                log.warning("%s: the launcher's liveliness token is gone (the launcher ended, or this process was "
                            "frozen past its session lease); exiting%s", name,
                            f" (after a stand-still of {host.frozen_for:.1f} s; the node was not told the "
                            f"{host.held} liveliness changes that followed it)" if host.held else "")
                code = EXIT_ORPHANED
                break
            host.settle()  # the launcher is there: the node is told the net changes it held
            if parent_pid is not None and time.monotonic() >= parent_check:
                parent_check = time.monotonic() + 0.5
                why = orphaned()
                if why:
                    log.warning("%s: %s; exiting", name, why)
                    code = EXIT_ORPHANED
                    break
        return code
    except Exception:
        log.exception("%s failed", name)
        return EXIT_FAILED
    finally:
        if host is not None and host.unsent:  # exiting during a hold (the launcher gone, a stop)
            log.warning("%s: %d messages it put during the hold after a stand-still were not sent", name, host.unsent)
        with close_watchdog():  # a zenoh close that never returns must not keep the process
            transport.close()


def _taken(transport: Any, key: str, timeout: float = 1.0) -> bool:
    """Whether another session holds the liveliness token ``key`` on the router (asked before this
    node declares its own)."""
    return any(reply.ok is not None for reply in transport.session.liveliness().get(key, timeout=timeout))


def _stats(role: str, node_id: int, node: Any, transport: Any, zid: str, reply_to: float | None = None,
           own_reports: int = 0, digest: str | None = None) -> Control:
    """This process's counters; ``reply_to``: the launcher's request it answers (None: periodic);
    ``own_reports``: the reports it published before, left out of its published messages."""
    t = transport.stats
    node_stats = {k: int(v) for k, v in getattr(node, "stats", {}).items()}
    link = transport.link
    args = {
        "role": role, "id": node_id, "pid": os.getpid(), "zid": zid,
        "rss_kb": rss_kb(), "cpu_s": _cpu_seconds(),
        "cpus": placement.available_cpus(),  # the launcher may have pinned it (common.transport.placement)
        "cvxpy": "cvxpy" in sys.modules,  # a submodule imports its package first
        "node": node_stats,
        "transport": {"published": t.published - own_reports, "delivered": t.delivered, "malformed": t.malformed,
                      "dropped": t.dropped, "delayed": t.delayed},
        "malformed_by_key": transport.malformed_by_key(),
        "link_lost": getattr(link, "lost", 0), "link_delayed": getattr(link, "delayed", 0),
        "link_lost_distance": getattr(link, "lost_to_distance", 0),
        "time": time.time(),
        "reply_to": reply_to,
        "scenario": digest,  # the scenario it runs (Scenario.digest): the launcher checks nodes started elsewhere
    }
    return Control("stats", robot=node_id if role == "robot" else -1, args=args)


#: the package a node role is started from (``python -m robot_agent``)
PACKAGE_OF = {"robot": "robot_agent", "base": "base_station", "target": "target_sim"}


#: the least a node of a team of n holds, by role, and what (the launcher estimates its whole
#: cluster first; a node started by hand has only this): a robot and the base station hold the
#: team's n x n weights; the target a random stream per robot (about 1.4 kB each, measured at n = 10^5)
_HOLDS = {"robot": (lambda n: 8.0 * n * n, "the team's n x n weights"),
          "base": (lambda n: 8.0 * n * n, "the team's n x n weights"),
          "target": (lambda n: 1500.0 * n, "a random stream per robot")}


def _too_many(role: str, n) -> str:
    return f"a team of {n} robots does not fit in this machine's memory (a {role} node holds {_HOLDS[role][1]})"


def _fits(role: str, n: int) -> None:
    """ConfigError when what a node of ``role`` holds at least for a team of n exceeds the host's
    available memory: refused at once, before the node allocates (a base station of n = 100 000
    reached 19.5 GB and 52 s before its MemoryError)."""
    available = placement.mem_available_mb()
    if available is not None and _HOLDS[role][0](n) / 2 ** 20 > available:
        raise ConfigError("team.n", _too_many(role, n))


def main_for(role: str, make_node: Callable[[argparse.Namespace, config.Scenario], tuple[int, Any]],
             doc: str | None, extra_args: Callable[[argparse.ArgumentParser], None] | None = None,
             link_for: Callable[[argparse.Namespace, config.Scenario, int, Any], Any] | None = None,
             link_faults: bool = False, argv: list[str] | None = None) -> int:
    """The ``__main__`` of a node package; ``link_for(args, scenario, node_id, node)`` builds the
    transport's link emulator (a robot's: it reads the node's dead-reckoned distances)."""
    stop = StopFlag()  # first, so a signal during start-up is a clean exit too
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 <pid>: stacks to the log
    p = node_parser(f"python -m {PACKAGE_OF[role]}", doc)
    if extra_args is not None:
        extra_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, role)
    scenario = None
    try:  # every bad input: one line naming it, exit code 2 (ConfigError is a ValueError)
        scenario = scenario_from_shell_args(args)
        opts = zenoh_options(args)  # before the node: its keys are made of --prefix
        _fits(role, scenario.team.n)
        node_id, node = make_node(args, scenario)
        link = link_for(args, scenario, node_id, node) if link_for is not None else None
    except (ConfigError, ValueError) as exc:
        print(f"{role}: bad configuration: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:  # past _fits' lower bound: the allocation itself failed
        if scenario is None:  # a MemoryError while the scenario was read
            print(f"{role}: bad configuration: the scenario does not fit in this machine's memory", file=sys.stderr)
        else:
            print(f"{role}: bad configuration: team.n: {_too_many(role, scenario.team.n)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        latency = wakeup.request(args.cpu_latency)
    except OSError as exc:  # "on" where it cannot be held
        print(f"{role}: bad configuration: --cpu-latency: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.cpu_latency == "auto" and not latency.granted:
        log.warning("%s/%s: CPU wake-up latency request %s", role, node_id, latency.why)
    try:
        with latency, profiled(f"{role}_{node_id}"):  # RT_PROFILE_DIR: a developer aid
            return run_node(role, node_id, node, scenario, opts, link=link, stop=stop, link_faults=link_faults,
                            parent_pid=args.parent_pid)
    except ConnectionError as exc:  # no router within --open-timeout
        print(f"{role}: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_FAILED
    except ValueError as exc:  # a Zenoh config that Zenoh refuses (common.transport.zenoh_transport.open_session)
        print(f"{role}: bad configuration: {exc}", file=sys.stderr)
        return EXIT_USAGE
