"""The launcher's node processes: their command lines, starting, signalling and stopping them, and
the process table the fault command line reads (``<out>/cluster.json``)."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.transport import placement as placement_lib
from common.transport.cli import CLOSE_HUNG_SIGNAL, CLOSE_WATCHDOG, ZenohOptions
from common.transport.shell import PACKAGE_OF

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
STOP_GRACE = 5.0  # seconds a process gets after SIGTERM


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
        """The last ``lines`` lines of its log that are not blank ("" when it wrote none)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join([line for line in text.splitlines() if line.strip()][-lines:])

    def with_tail(self, line: str, lines: int = 20) -> str:
        """``line``, then the end of this process's log on the lines below it, when it wrote any."""
        tail = self.tail(lines)
        return f"{line}:\n{tail}" if tail else line


class Abort(Exception):
    def __init__(self, reasons: list[str]):
        super().__init__("; ".join(reasons))
        self.reasons = reasons


class Interrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM to the launcher (:func:`interrupt`): a cluster run ends as by an
    :class:`Abort`, an in-memory one keeps what its engine committed. A KeyboardInterrupt, so it
    passes every ``except Exception`` on its way (a signal lands anywhere: in a junk burst, in a
    transport's handler) and is never swallowed."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reasons = [reason]


def interrupt(signum, frame) -> None:
    """The launcher's SIGINT/SIGTERM handler: raises :class:`Interrupted` once, and ignores both
    signals from then on (a second Ctrl-C neither cuts short the stopping the first began nor is
    a second failure)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    raise Interrupted(f"interrupted by signal {signal.Signals(signum).name}")


def on_signals() -> dict:
    """SIGINT/SIGTERM to :func:`interrupt` (so a run ends through its normal path, every child still
    stopped); the handlers they had, for :func:`restore_signals`. Off the main thread, where no
    handler can be set, nothing is changed."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    return {s: signal.signal(s, interrupt) for s in (signal.SIGINT, signal.SIGTERM)}


def restore_signals(previous: dict) -> None:
    """The handlers :func:`on_signals` replaced, back."""
    for s, h in previous.items():
        signal.signal(s, h)


def node_names(n: int) -> list[str]:
    return ["target/0", "base/0"] + [f"robot/{i}" for i in range(n)]


def env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def node_argv(name: str, scenario_json: Path, endpoint_opts: ZenohOptions, python: str, log_level: str,
              link_specs: tuple[str, ...] = (), plan_key: Path | None = None,
              plan_pubkey: str | None = None) -> list[str]:
    role, node_id = name.split("/")
    argv = [python, "-m", PACKAGE_OF[role], "--scenario-json", str(scenario_json), *endpoint_opts.to_argv(),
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


def spawn(p: NodeProcess) -> None:
    # subprocess execs at once in the child (no Python runs there), so starting a node after this
    # process opened its session (a restart) does not fork a live session
    p.log_path.parent.mkdir(parents=True, exist_ok=True)  # the logs folder may have been removed mid-run
    with open(p.log_path, "ab") as fh:
        p.proc = subprocess.Popen(p.argv, cwd=ROOT, env=env(), stdout=fh, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, start_new_session=True)
    # set before the child has started any thread (it is still importing), so all of them inherit it
    if p.cpu is not None and not placement_lib.pin(p.proc.pid, p.cpu):
        log.warning("could not pin %s to CPU %d; the kernel places it", p.name, p.cpu)
        p.cpu = None


def signal_group(p: NodeProcess, sig: int) -> None:
    try:
        os.killpg(p.proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop_all(procs: list[NodeProcess], failures: list[str], notes: list[str] | None = None) -> None:
    """SIGTERM every running process group, wait up to STOP_GRACE s, SIGKILL what is left.

    What is a failure, appended to ``failures``: a process that had to be killed, one that exited
    with a code other than 0 (unless a failure names it already), one that SIGTERM killed instead
    of ending it cleanly. A SIGKILL this function did not send (kill -9 from outside, the OOM
    killer, once the run's last epoch is recorded) is a note, as a hung zenoh close is. When the
    run is failing already (``failures`` holds its cause) the launcher stops the processes
    because of that, some still starting (their SIGTERM handler not yet installed): the ones
    SIGTERM killed then are named on one line after the cause, not reported as failures of their own."""
    failing = bool(failures)
    cut_short: list[str] = []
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
            failures.append(p.with_tail(f"{p.name} did not exit within {STOP_GRACE} s of SIGTERM; killed"))
            try:
                os.killpg(p.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.proc.wait()
        p.stop_time = time.monotonic() - t0
        p.exit_code = p.proc.returncode
        named = any(_names(f, p.name) for f in failures)  # a SIGKILL of this launcher's (above) is named
        if p.exit_code == -CLOSE_HUNG_SIGNAL and notes is not None:  # its work done, zenoh's close hung
            notes.append(f"the zenoh session of {p.name} did not close within {CLOSE_WATCHDOG:g} s of the end: its "
                         f"watchdog ended it ({signal.Signals(CLOSE_HUNG_SIGNAL).name}; every thread's stack is in "
                         f"{p.log_path}); what the run recorded is complete")
        elif p.exit_code == -signal.SIGKILL and not named and notes is not None:
            # killed from outside (kill -9, the OOM killer) after the run's last look at its processes:
            # what it did for the run is recorded (the launcher stops the router once every node is stopped)
            notes.append(f"{p.name} (pid {p.proc.pid}) was killed by SIGKILL, not by this launcher, as the run was "
                         "being stopped; what the run recorded is complete")
        elif p.exit_code not in (0, -signal.SIGTERM) and not named:
            failures.append(p.with_tail(f"{p.name} exited with code {p.exit_code}"))
        elif p.exit_code == -signal.SIGTERM:
            if failing:
                cut_short.append(p.name)
            else:
                failures.append(p.with_tail(f"{p.name} was killed by SIGTERM instead of exiting cleanly"))
    if cut_short:
        failures.append(f"stopped because of the above before {'it' if len(cut_short) == 1 else 'they'} "
                        f"could exit cleanly (SIGTERM): {', '.join(cut_short)}")


def _names(text: str, name: str) -> bool:
    """Whether ``text`` names node ``name`` (robot/1 is not named by "robot/10 exited ...")."""
    return re.search(rf"(?<![\w/]){re.escape(name)}(?![\w/])", text) is not None


def _stat(pid: int) -> list[str]:
    """The fields of ``/proc/<pid>/stat`` after the process's name (so index 0 is field 3, the
    state); [] where that cannot be read (another OS, the process gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return []
    return stat[stat.rfind(")") + 2:].split()


def start_time(pid: int) -> int | None:
    """When process ``pid`` started (clock ticks since boot, ``/proc/<pid>/stat`` field 22), None
    where that cannot be read (another OS, the process gone)."""
    try:
        return int(_stat(pid)[19])
    except (ValueError, IndexError):
        return None


def _exists(pid: Any) -> bool | None:
    """Whether ``pid`` (a value read from a process table) names a process: True (another user's
    too), False (gone, or not a pid), None where the probe itself fails."""
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    except OSError:
        return None
    return True


def process_state(pid: Any) -> str:
    """``running``, ``stopped`` (SIGSTOP, SIGTSTP: state T in /proc), ``not running`` (gone, a
    zombie, not a pid) or ``unknown`` (it exists, and /proc cannot tell: another OS), for a pid of
    a process table."""
    if not _exists(pid):
        return "not running"
    state = (_stat(pid) or ["?"])[0]
    return ("stopped" if state in ("T", "t") else "not running" if state in ("Z", "X")
            else "unknown" if state == "?" else "running")


def launcher_alive(state: dict) -> bool | None:
    """Whether the launcher a ``cluster.json`` names (``state``) is running: False once its pid has
    exited or belongs to a process started at another time than the launcher (the file stays after
    the run, and pids are reused); None when this cannot be told (no pid recorded)."""
    pid = state.get("launcher_pid")
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return None
    exists = _exists(pid)
    if not exists:
        return exists  # False: exited; None: cannot tell
    started, now = state.get("launcher_start"), start_time(pid)  # another user's too: its start time tells
    return not (isinstance(started, int) and now is not None and now != started)


def write_state(out: Path, scenario, opts, connect, procs, creds) -> None:
    """``<out>/cluster.json``: the process table the fault command line works from."""
    state = {
        "launcher_pid": os.getpid(), "launcher_start": start_time(os.getpid()),  # a reused pid is not it
        "n": scenario.team.n, "prefix": opts.prefix, "endpoints": list(connect),
        "mode": scenario.run.mode,
        "processes": {p.name: {"pid": p.proc.pid if p.proc else None, "argv": p.argv, "log": str(p.log_path),
                               "cpu": p.cpu} for p in procs},
        "credentials": creds.to_dict() if creds else None,
        "operator_config": str(creds.node_configs["operator"]) if creds else opts.zenoh_config,
    }
    tmp = out / "cluster.json.tmp"
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(out / "cluster.json")
