"""Checks a launcher makes before it starts anything: each bad option is one :class:`UsageError`
naming the flag and the reason (``run_cluster.py`` prints it on one line and exits with code 2).

Besides the options' own ranges and formats it checks what the world has to offer:

* ``--out``: a directory this process can create and write a file in (not an existing file, a
  read-only or a full file system), that holds no earlier run (:func:`check_earlier_run`: unless
  ``--overwrite``, which removes that run's files); ``--rrd``: a file path (not a directory) in such a directory,
  not an earlier recording unless ``--overwrite`` (:func:`check_earlier_rrd`);
* ``--port``: in range and free on 127.0.0.1; ``--connect``: well-formed endpoints, and a router
  that accepts a TCP connection within ``connect_timeout`` (2 s) instead of a session that
  retries for the 90 s of the startup barrier;
* ``--n``: the processes of the team fit in this machine's available memory
  (:func:`memory_estimate` against ``MemAvailable`` of ``/proc/meminfo``), unless forced, and
  this process may open the files the router (which inherits its limit) holds for such a team
  (:func:`check_open_files`: ``ulimit -n``).

No zenoh import at module level (only :func:`check_zenoh_config` builds a Zenoh config).
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import shutil
import socket
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from common.errors import UsageError
from common.scenario.config import Scenario
from common.transport import wakeup
from common.transport.cli import IP_PROTOCOLS, check_endpoint, check_log_level, zenoh_words
from common.transport.placement import mem_available_mb
from common.wire.keys import check_prefix

# --- resident memory of each process (MB), measured ------------------------------------------------
#: a robot shell: 48 MB at n = 7, 67-68 MB at n >= 20 (BENCHMARKS.md, "robot RSS MB (median / max)"
#: of bench/bench_cluster.py, 2026-12-12); the larger figure, since big teams are what this guards
ROBOT_RSS_MB = 68
#: the target shell: 54 MB (``rss_kb`` in ``wall_node_stats`` of a paper-n5 run, 2026-12-16)
TARGET_RSS_MB = 56
#: the base station shell without cvxpy (greedy, metropolis weights): 56 MB (same run)
BASE_RSS_MB = 60
#: importing cvxpy and the MISDP solvers (accg, tccg, fastest-mixing weights): 34 -> 124 MB in one
#: process (2026-12-16)
CVXPY_RSS_MB = 90
#: the router shell: 46 MB at n = 5 (/proc/<pid>/status VmRSS, 2026-12-16)
ROUTER_RSS_MB = 48
#: run_cluster.py itself (recorder, its session, the base station's imports): 59 MB at n = 5
LAUNCHER_RSS_MB = 64
#: the in-memory engine: every robot holds the team's n x n weights, about 9 n^3 bytes in all beside
#: the launcher's own (one process; n = 200: 131 MB, n = 400: 638 MB, --strategy none --T 2, 2026-12-17)
IN_MEMORY_BYTES_PER_N3 = 9
#: start only when the estimate is below this share of MemAvailable (the rest: page cache, peaks)
MEMORY_SHARE = 0.9

#: open files (RLIMIT_NOFILE) a process of a run may need: the router holds 30 at n = 2 and 38 at n = 6
#: (zenoh's runtimes, then one socket per session), a node 18, the launcher 23 (/proc/<pid>/fd,
#: 2026-12-17); the fault injector opens a session per member beside. Below this zenoh panicked
#: opening the launcher's session (ulimit -n 20), or the router refused sessions (32)
OPEN_FILES_BASE = 64
OPEN_FILES_PER_ROBOT = 2

#: realtime: --stall-timeout must be longer than this many epoch periods (1 / run.rate_hz), the
#: time between two recorded epochs of a run that goes well
STALL_PERIODS = 2

#: s an external router has to accept a TCP connection (the report comes about 2.5 s after start, start-up included)
CONNECT_TIMEOUT = 2.0


def memory_estimate(scenario: Scenario, own_router: bool = True, in_memory: bool = False) -> tuple[int, float]:
    """(processes, MB) a local cluster of ``scenario`` needs: n robots, the target, the base
    station (with cvxpy when its strategy or weights need it), the router and this launcher;
    ``in_memory``: the in-memory engine, every node in this one process."""
    n = scenario.team.n
    cvxpy = scenario.reconfig.strategy in ("accg", "tccg") or scenario.team.weights == "fastest"
    if in_memory:
        return 1, LAUNCHER_RSS_MB + (CVXPY_RSS_MB if cvxpy else 0) + IN_MEMORY_BYTES_PER_N3 * float(n) ** 3 / 2 ** 20
    mb = n * ROBOT_RSS_MB + TARGET_RSS_MB + BASE_RSS_MB + (CVXPY_RSS_MB if cvxpy else 0) + LAUNCHER_RSS_MB
    processes = n + 3  # the nodes and this launcher
    if own_router:
        mb += ROUTER_RSS_MB
        processes += 1
    return processes, float(mb)


def check_memory(scenario: Scenario, own_router: bool = True, available_mb: float | None = None,
                 in_memory: bool = False) -> None:
    """UsageError when the estimate (of the cluster, or of the ``in_memory`` engine) exceeds
    MEMORY_SHARE of the available memory."""
    available = mem_available_mb() if available_mb is None else available_mb
    if available is None:
        return  # nothing to compare with (not Linux): start
    processes, need = memory_estimate(scenario, own_router, in_memory)
    n = scenario.team.n
    if need > MEMORY_SHARE * available:
        what = (f"about {need / 1024:.1f} GB in this process (each robot holds the team's {n} x {n} weights)"
                if in_memory else f"about {processes} processes, {need / 1024:.1f} GB ({ROBOT_RSS_MB} MB per robot)")
        raise UsageError("team.n", f"{n} robots need {what}, more than {MEMORY_SHARE:.0%} of the "
                                   f"{available / 1024:.1f} GB available (MemAvailable); use --force to start "
                                   f"them anyway")


def check_open_files(n: int, own_router: bool = True) -> None:
    """UsageError when the open-file limit (``ulimit -n``) is below what a team of ``n`` needs
    (OPEN_FILES_BASE + OPEN_FILES_PER_ROBOT n for this launcher's own router, which inherits the
    limit; OPEN_FILES_BASE with ``--connect``, where no process of this launcher holds a socket
    per robot); a soft limit below it that the hard limit allows is raised to it instead."""
    import resource

    need = OPEN_FILES_BASE + (OPEN_FILES_PER_ROBOT * n if own_router else 0)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= need:
        return
    if hard == resource.RLIM_INFINITY or hard >= need:
        resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))
        return
    raise UsageError("ulimit -n", f"{hard} open files per process are too few for a team of {n} (the router "
                                  f"needs about {need}: zenoh's runtimes and a socket per session); raise the "
                                  f"limit (ulimit -n {need} or more)")


# --- files ----------------------------------------------------------------------------------------
#: what a run writes in its folder, and what each is (a directory by a file's name, or a file by
#: a folder's, is refused before anything starts: the run used to fail at its end, or at its start
#: with a bare errno, and a directory named scenario.json made it fail after its database was written)
OUT_FILES = {"run.sqlite": "the run database", "summary.json": "the run's summary",
             "scenario.json": "the scenario run", "cluster.json": "the process table"}
OUT_FOLDERS = {"logs": "the node logs", "zenoh": "the run's credentials"}


def check_out(out: str | Path, flag: str = "--out") -> Path:
    """The output folder, created; UsageError unless a file can be written in it, and unless one
    of the names a run writes there (OUT_FILES, OUT_FOLDERS) is taken by something else."""
    out = writable_folder(out, flag)
    for name, what in OUT_FILES.items():
        if (out / name).is_dir():
            raise UsageError(flag, f"{out / name} is a directory; {what} cannot be written there "
                                   "(--overwrite removes no directory of yours)")
    for name, what in OUT_FOLDERS.items():
        if ((out / name).exists() or (out / name).is_symlink()) and not (out / name).is_dir():  # a dangling link too
            raise UsageError(flag, f"{out / name} is not a directory; {what} cannot be written in it")
    return out


#: the files a run leaves in its folder (run_cluster.py, the launcher, the viewer beside it) ...
RUN_FILES = ("run.sqlite", "run.sqlite-journal", "summary.json", "cluster.json", "cluster.json.tmp",
             "viewer.json", "scenario.json", "run.rrd")
#: ... its folder of credentials (left with --keep-credentials) ...
RUN_FOLDERS = ("zenoh",)
#: ... and its node logs, in logs/ (a restarted process writes <node>.restart<k>.log)
NODE_LOG = re.compile(r"(router|viewer|rerun-viewer|(robot|base|target)_\d+)(\.restart\d+)?\.log")


def earlier_run(out: str | Path) -> list[Path]:
    """The files of an earlier run in ``out``: those the launcher writes, nothing else."""
    out = Path(out)
    found = [out / name for name in RUN_FILES + RUN_FOLDERS if (out / name).exists()]
    logs = out / "logs"
    if logs.is_dir():
        found += sorted(p for p in logs.iterdir() if NODE_LOG.fullmatch(p.name) and p.is_file())
    return found


def check_earlier_run(out: str | Path, overwrite: bool, keep: Sequence[str | Path] = (), flag: str = "--out") -> None:
    """A run never writes into a folder that holds another run (the database would be replaced,
    the node logs appended to, a restart's log left): UsageError, unless ``overwrite``, which
    removes that run's files (:func:`earlier_run`) and nothing else. ``keep``: this run's inputs
    (``--scenario-json`` may be an earlier run's ``scenario.json``), left in place; a
    ``scenario.json`` alone is no run (it may be such an input)."""
    out = Path(out)
    kept = {Path(k).resolve() for k in keep if k}
    files = [p for p in earlier_run(out) if p.resolve() not in kept]
    live = _live_launcher(out)
    if live is not None:
        raise UsageError(flag, f"{out} holds a run that is still going (its cluster.json names launcher pid {live}, "
                               "which is running); give another folder")
    if not overwrite:
        marks = [p for p in files if p.name != "scenario.json"]
        if marks:
            names = ", ".join(str(p.relative_to(out)) for p in marks[:3]) + (", ..." if len(marks) > 3 else "")
            raise UsageError(flag, f"{out} already holds a run ({names}); give another folder, or add "
                                   "--overwrite to replace that run")
        return
    for p in files:
        if p.is_dir() and not p.is_symlink() and (p.name not in RUN_FOLDERS or any(k.is_relative_to(p.resolve())
                                                                                   for k in kept)):
            continue  # a folder by a run file's name is not one; a folder that holds an input of this run stays
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        except OSError as exc:
            raise UsageError("--overwrite", f"cannot remove {p} of the earlier run: {exc.strerror or exc}") from None
    try:
        (out / "logs").rmdir()  # when nothing else is in it
    except OSError:
        pass


def _live_launcher(out: Path) -> int | None:
    """The pid of the launcher of the run in ``out`` (its ``cluster.json``) if that process is
    running (:func:`orchestration.processes.launcher_alive`: a reused pid is not it)."""
    from orchestration.processes import launcher_alive

    try:
        state = json.loads((out / "cluster.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(state, dict) or state.get("launcher_pid") == os.getpid() or not launcher_alive(state):
        return None
    return state["launcher_pid"]


def check_rrd(path: str | Path | None, flag: str = "--rrd") -> None:
    """UsageError unless ``path`` is a file the viewer can write: not a directory, nothing but a
    recording (not a SQLite database, a run's, nor any other file, which a recording would
    replace), in a folder that can be created and written in (as ``--out``); the folder is created."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise UsageError(flag, f"{path} is a directory; give the path of the .rrd file to write")
    writable_folder(path.parent, flag)
    if path.exists() and not os.access(path, os.W_OK):
        raise UsageError(flag, f"{path} exists and cannot be written")
    _not_a_recording(path, flag)


#: how every Rerun recording begins (RRF0, RRF1, RRF2, ...: the format's version)
RRD_MAGIC = b"RRF"


def _not_a_recording(path: Path, flag: str) -> None:
    """UsageError when the file at ``path`` has something in it that is not a Rerun recording (a
    run database, a run's summary.json, a note): a recording written there would replace it, and
    ``--overwrite`` (run_cluster.py's; the viewer's ``view --out`` and ``live --rrd`` without
    asking) replaces recordings, never these."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError:  # not there, or not a file: nothing to replace
        return
    if head == b"SQLite format 3\0":
        raise UsageError(flag, f"{path} is a SQLite database (a run database?), not a recording; give the path "
                               "of the .rrd file to write")
    if head and not head.startswith(RRD_MAGIC):
        raise UsageError(flag, f"{path} exists and is not a Rerun recording (a recording written there would "
                               "replace it); give the path of the .rrd file to write")


def check_earlier_rrd(path: str | Path | None, overwrite: bool, flag: str = "--rrd") -> None:
    """A recording is never replaced silently (as a run's folder is not, ``--out``): UsageError
    when ``path`` is a file with something in it, unless ``overwrite``."""
    if path is None:
        return
    path = Path(path)
    _not_a_recording(path, flag)
    if overwrite:
        return
    if path.is_file() and path.stat().st_size > 0:
        raise UsageError(flag, f"{path} exists (an earlier recording); give another path, or add --overwrite "
                               "to replace it")


def writable_folder(out: str | Path, flag: str) -> Path:
    """``out``, created; UsageError unless a file can be written in it."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(flag, f"{out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(flag, f"cannot create {out}: {exc.strerror or exc}") from None
    probe = out / f".write-test-{os.getpid()}"
    try:
        with open(probe, "wb") as fh:  # a few pages: a file system that is full refuses them
            fh.write(b"\0" * 16384)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise UsageError(flag, f"cannot write in {out}: {exc.strerror or exc}") from None
    finally:
        try:
            probe.unlink()
        except OSError:
            pass
    return out


def check_file(path: str | Path, flag: str) -> Path:
    path = Path(path)
    if path.is_dir():
        raise UsageError(flag, f"{path} is a directory, not a file")
    if not path.exists():
        raise UsageError(flag, f"{path}: no such file")
    if not os.access(path, os.R_OK):
        raise UsageError(flag, f"{path}: not readable")
    return path


def read_lines(path: str | Path, flag: str) -> list[str]:
    """The non-empty lines of a text file, ``#`` comments removed."""
    return [line for _, line in read_numbered_lines(path, flag)]


def read_numbered_lines(path: str | Path, flag: str) -> list[tuple[int, str]]:
    """(line number from 1, line) of the non-empty lines of a text file, ``#`` comments removed."""
    path = check_file(path, flag)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise UsageError(flag, f"{path}: not a text file (not UTF-8)") from None
    except OSError as exc:
        raise UsageError(flag, f"{path}: cannot be read: {exc.strerror or exc}") from None
    lines = [(no, line.split("#", 1)[0].strip()) for no, line in enumerate(text.splitlines(), 1)]
    return [(no, line) for no, line in lines if line]


def check_zenoh_config(path: str | Path) -> None:
    """UsageError unless ``path`` is a Zenoh JSON5 configuration that Zenoh accepts."""
    path = check_file(path, "--zenoh-config")
    import zenoh

    try:
        zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh.ZError, or a panic surfaced as another exception
        raise UsageError("--zenoh-config", f"{path}: not a valid Zenoh configuration: {zenoh_words(exc)}") from None


# --- the network ----------------------------------------------------------------------------------
def check_port(port: int | None) -> None:
    """UsageError unless ``port`` (the launcher's own router on 127.0.0.1) is in range and free."""
    if port is None:
        return
    if not isinstance(port, int) or not 1 <= port <= 65535:
        raise UsageError("--port", f"{port!r} is not a TCP port (1-65535)")
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise UsageError("--port", f"{port} on 127.0.0.1 is not free: {exc.strerror or exc}") from None


def _tcp_address(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of an endpoint a TCP connection can probe (tcp, tls, ws), else None."""
    proto, _, rest = endpoint.partition("/")
    if proto not in IP_PROTOCOLS or proto in ("udp", "quic"):
        return None
    host, _, port = rest.split("?", 1)[0].split("#", 1)[0].rpartition(":")
    return host.strip("[]"), int(port)


def reach(endpoints: Sequence[str], timeout: float, proc: subprocess.Popen | None = None) -> str | None:
    """Retry a TCP connection to any of ``endpoints`` for up to ``timeout`` s: None once one
    accepts (or none can be probed: udp, quic, unix sockets), else why not. With ``proc`` (a router
    this launcher started), stop as soon as it has exited."""
    addresses = [a for a in (_tcp_address(e) for e in endpoints) if a is not None]
    if not addresses:
        return None
    deadline = time.monotonic() + timeout
    why = "no answer"
    while True:
        for host, port in addresses:
            try:
                with socket.create_connection((host, port), timeout=max(0.05, min(1.0, deadline - time.monotonic()))):
                    return None
            except OSError as exc:
                why = exc.strerror or str(exc) or type(exc).__name__
        if proc is not None and proc.poll() is not None:
            return f"the router exited with code {proc.returncode}"
        if time.monotonic() >= deadline:
            return f"{why} for {timeout:g} s"
        time.sleep(0.05)


def check_connect(endpoints: Sequence[str], timeout: float = CONNECT_TIMEOUT) -> None:
    """UsageError unless every endpoint is well formed and one accepts a connection in time."""
    for e in endpoints:
        try:
            check_endpoint(e, connect=True)
        except ValueError as exc:
            raise UsageError("--connect", str(exc)) from None
    why = reach(endpoints, timeout)
    if why is not None:
        raise UsageError("--connect", f"no router answers at {', '.join(endpoints)} ({why})")


#: seconds the probe of a ``--connect`` router has to open its session there (a router answers in
#: about 50 ms; a service that is no Zenoh router never does)
PROBE_TIMEOUT = 10.0


def check_router(endpoints: Sequence[str], prefix: str, zenoh_config: str | None, spawn: bool, python: str,
                 timeout: float = PROBE_TIMEOUT) -> None:
    """UsageError unless a Zenoh session opens at ``endpoints`` and the run's prefix is free
    there: with the launcher's nodes (``spawn``), no node of any run may be alive under it (two
    runs on one prefix record each other's messages); with nodes started elsewhere, those are
    expected, and only another launcher may not be. The look is ``python -m orchestration.probe``,
    a process of its own: the launcher opens no session before its nodes are started."""
    from common.wire.keys import Keys
    from orchestration.processes import ROOT  # where the nodes run, too

    argv = [python, "-m", "orchestration.probe", "--prefix", prefix, "--open-timeout", f"{timeout:g}"]
    for e in endpoints:
        argv += ["--connect", e]
    if zenoh_config:  # the probe runs in the repository: the path as the user gave it, from where they are
        argv += ["--zenoh-config", os.path.abspath(zenoh_config)]
    where = ", ".join(endpoints)
    try:
        res = subprocess.run(argv, capture_output=True, text=True, timeout=timeout + 30, cwd=ROOT)
    except subprocess.TimeoutExpired:
        raise UsageError("--connect", f"no Zenoh session opened at {where} within {timeout:g} s") from None
    last = (res.stderr.strip().splitlines() or [""])[-1]
    if res.returncode == 2:
        raise UsageError("--zenoh-config", last.removeprefix("probe: bad configuration: "))
    if res.returncode != 0:
        raise UsageError("--connect", f"{where} accepts connections, but no Zenoh session opened there within "
                                      f"{timeout:g} s (is it a Zenoh router? does it need credentials: "
                                      f"--zenoh-config?): {last}")
    try:
        found = json.loads((res.stdout.strip().splitlines() or [""])[-1])["tokens"]
    except (ValueError, KeyError, TypeError):
        raise UsageError("--connect", f"the look at {where} gave no answer to read: "
                                      f"{res.stdout.strip()[-200:]!r}") from None
    keys = Keys(prefix)
    names = [keys.node_of_token(t) for t in found]
    busy = names if spawn else [n for n in names if n.startswith("launcher/")]
    if busy:
        shown = ", ".join(busy[:4]) + (f" and {len(busy) - 4} more" if len(busy) > 4 else "")
        raise UsageError("--prefix", f"{prefix!r} is in use at {where}: {shown} "
                                     f"{'is' if len(busy) == 1 else 'are'} alive there (another run?); two runs on "
                                     "one prefix would record each other's messages: give this one its own --prefix")


# --- everything the launcher is given ---------------------------------------------------------
def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_links(specs, n: int) -> dict:
    """``--link`` specs (``I-J=DELAY_MS[,JITTER_MS[,LOSS]]``) of a team of n, by link; UsageError
    naming the flag."""
    from common.transport.linkemu import parse_link_specs

    try:
        return parse_link_specs(specs, n)
    except ValueError as exc:
        raise UsageError("--link", str(exc)) from None


def check_lockstep_delays(scenario: Scenario, links: dict) -> None:
    """Lockstep over Zenoh: UsageError when a link (the scenario's, or one of ``links``: the
    ``--link`` specs by link, :func:`check_links`) holds its values (delay + jitter) for
    ``run.lockstep_timeout`` or longer. Every such value would come after its round's deadline,
    the round would go on without it, and its sender would not be waited for again (a neighbour
    that missed a deadline is taken for frozen): a run with almost no consensus and no warning."""
    if scenario.run.mode != "lockstep":
        return
    from orchestration.faults import held_past_lockstep

    held = [("link.delay_ms + link.jitter_ms (--delay-ms, --jitter-ms)",
             scenario.link.delay_ms + scenario.link.jitter_ms)]
    held += [(f"--link {i}-{j}", spec.delay_ms + spec.jitter_ms) for (i, j), spec in links.items()]
    for what, ms in held:
        why = held_past_lockstep(ms, scenario.run.lockstep_timeout)
        if why:
            raise UsageError(what, why)


def check_cluster_options(scenario: Scenario, opts) -> None:
    """Every :class:`orchestration.cluster.ClusterOptions` value that needs nothing started (the router's
    reachability is :func:`check_connect`, run by the launcher), the fault lines included."""
    n = scenario.team.n
    on_death = getattr(opts, "on_death", "continue")
    if on_death not in ("continue", "restart", "abort"):
        raise UsageError("--on-death", f"must be continue, restart or abort; got {on_death!r}")
    max_restarts = getattr(opts, "max_restarts", 0)
    if isinstance(max_restarts, bool) or not isinstance(max_restarts, int) or max_restarts < 0:
        raise UsageError("--max-restarts", f"must be an integer >= 0; got {max_restarts!r}")
    if opts.connect and opts.port is not None:
        raise UsageError("--port", "is the port of the launcher's own router; with --connect there is none")
    check_port(opts.port)
    for e in opts.connect:
        try:
            check_endpoint(e, connect=True)
        except ValueError as exc:
            raise UsageError("--connect", str(exc)) from None
    links = check_links(opts.link_specs, n)
    check_lockstep_delays(scenario, links)
    if not opts.spawn:  # what only acts on the processes the launcher starts
        for flag, given, why in (
                ("--on-death", on_death == "restart", "restarts the nodes it started: with --no-spawn it starts "
                                                      "none (continue and abort still apply)"),
                ("--pin-cpus", getattr(opts, "pin_cpus", "auto") == "on", "pins the processes it starts: with "
                                                                         "--no-spawn it starts none"),
                ("--link", bool(opts.link_specs), "is handed to the robots the launcher starts: with --no-spawn "
                                                  "give it to each robot (python -m robot_agent --link ...)")):
            if given:
                raise UsageError(flag, why)
    from orchestration import faults as faultlib  # the fault lines: checked here, before any folder is touched

    origins = getattr(opts, "fault_origins", ())

    def refused(index: int, message: str) -> UsageError:  # named by the flag (and file line) it came from
        origin = origins[index] if index < len(origins) else ""
        return UsageError("--faults-file", f"{origin}: {message}") if origin else UsageError("--fault", message)

    schedule = []
    for index, line in enumerate(getattr(opts, "faults", ())):
        try:  # each line on its own first (the first bad line is the one named), then the schedule
            schedule.append(faultlib.parse(line, n))
            faultlib.check_schedule(schedule[-1:], scenario.time.T)
        except ValueError as exc:
            raise refused(index, str(exc)) from None
        if not opts.spawn and schedule[-1].node is not None:
            raise refused(index, f"{line.strip()!r}: with --no-spawn the launcher starts no node, so it "
                                 f"cannot {schedule[-1].action} one")
    try:  # what can never fire is refused here, not left to be found missing at the run's end
        faultlib.check_schedule(schedule, scenario.time.T)
        for fault in schedule:  # a 'delay' fault adds to its link's own delay, as --link's would be
            faultlib.check_lockstep_delay(fault, scenario, links)
    except faultlib.FaultError as exc:
        index = next((i for i, f in enumerate(schedule) if f is exc.fault), len(schedule))
        raise refused(index, str(exc)) from None
    try:
        check_log_level(opts.log_level)
    except ValueError as exc:
        raise UsageError("--node-log-level", str(exc)) from None
    cpu_latency = getattr(opts, "cpu_latency", "off")
    if cpu_latency not in wakeup.MODES:
        raise UsageError("--cpu-latency", f"must be one of {', '.join(wakeup.MODES)}; got {cpu_latency!r}")
    if cpu_latency == "on" and not os.access(wakeup.DEVICE, os.W_OK):
        raise UsageError("--cpu-latency", f"'on' needs {wakeup.DEVICE} writable (Linux, as root); "
                                          "use auto to run without it")
    if not (_finite(opts.settle) and opts.settle >= 0):
        raise UsageError("--settle", f"must be a number of seconds >= 0, got {opts.settle!r}")
    if not (_finite(opts.stall_timeout) and opts.stall_timeout > 0):
        raise UsageError("--stall-timeout", f"must be a number of seconds > 0, got {opts.stall_timeout!r}")
    if scenario.run.mode == "realtime" and opts.stall_timeout <= STALL_PERIODS * scenario.run.period:
        # a realtime epoch comes once a period: a stall timeout within it fails every run at its second epoch
        raise UsageError("--stall-timeout", f"{opts.stall_timeout:g} s would stop every realtime run at "
                                            f"run.rate_hz = {scenario.run.rate_hz:g} (an epoch every "
                                            f"{scenario.run.period:g} s): give more than {STALL_PERIODS} epoch "
                                            f"periods ({STALL_PERIODS * scenario.run.period:g} s), or a higher rate")
    if not (_finite(opts.startup_timeout) and opts.startup_timeout > 0):
        raise UsageError("startup_timeout", f"must be a number of seconds > 0, got {opts.startup_timeout!r}")
    if not (isinstance(opts.garbage_rounds, int) and opts.garbage_rounds >= 0):
        raise UsageError("--garbage", f"must be an integer >= 0, got {opts.garbage_rounds!r}")
    if opts.garbage_rounds > scenario.time.T:  # more would fall on epochs that have one already
        raise UsageError("--garbage", f"{opts.garbage_rounds} rounds in a run of {scenario.time.T} epochs: at most "
                                      "one round an epoch (time.T)")
    try:
        check_prefix(opts.prefix)
    except ValueError as exc:
        raise UsageError("--prefix", str(exc)) from None
    if opts.zenoh_config:
        if not opts.connect and (opts.auth or opts.tls):
            # the launcher's router with per-run credentials: every node is given a generated
            # config (its user, the ACL), which a user's file would have to be merged into
            raise UsageError("--zenoh-config", "is not used with the launcher's own router and its per-run "
                                               "credentials (each node gets a generated config); add --no-auth "
                                               "(without --tls) to give every node this file, or --connect to "
                                               "use your own router")
        check_zenoh_config(opts.zenoh_config)
    if not opts.spawn and not opts.connect and opts.tls and opts.port is not None and not opts.auth:
        raise UsageError("--tls", "with --no-spawn the launcher's own router would use certificates of its own "
                                  "making, which nodes started elsewhere could not know: leave --tls out, or give "
                                  "--connect ENDPOINT to a router of yours")
    if not opts.spawn and not opts.connect and (opts.port is None or opts.auth or opts.tls):
        # the launcher's own router would listen on a port of its choosing, or with credentials of
        # its making: nodes started elsewhere could not find it, or not join it
        raise UsageError("--no-spawn", "the nodes started elsewhere need a router they can reach: give it with "
                                       "--connect ENDPOINT, or (nodes on this host only: it listens on 127.0.0.1) "
                                       "let the launcher's own one listen on --port P with --no-auth (README, "
                                       "'Running across machines')")
    if opts.spawn and not getattr(opts, "force", False):
        check_memory(scenario, own_router=not opts.connect)
    if not getattr(opts, "force", False):
        check_open_files(n, own_router=not opts.connect)
    check_rrd(getattr(opts, "rrd", None))  # last: it creates the file's folder


def free_port(low: int = 20000, high: int = 32000) -> int:
    """A loopback TCP port below the ephemeral range (32768) that nobody is listening on."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(500):
        port = rng.randrange(low, high)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError("no free port below 32768")
