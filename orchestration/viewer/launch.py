"""What the cluster launcher needs to run a viewer next to a local cluster.

The viewer is a Zenoh client process like the nodes (``python -m orchestration.viewer live``), with
the read-only user ``viewer`` when the launcher makes credentials. It is *not* a team member:
not in the startup barrier, not watched for deaths, not asked for counters, and whatever
happens to it (slow, killed, never up, exiting with an error such as a full disk under its
recording) is noted, with its exit code and reason, and never fails the run or changes its
database. The launcher waits for its token at most ``wait`` seconds before 'go', so that a
viewer started with the run sees it from epoch 0; one that is not up by then joins late.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.transport.cli import ZenohOptions

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
STOP_GRACE = 5.0
WAIT_FOR_VIEWER = 15.0  # s after the team's barrier: the viewer imports Rerun and opens its sinks


@dataclass
class ViewerProcess:
    argv: list[str]
    log_path: Path
    info_path: Path
    proc: subprocess.Popen | None = None
    up: bool = False
    lost: bool = False  # its token vanished during the run (killed, or its session dropped by the router)
    exit_code: int | None = None
    notes: list[str] = field(default_factory=list)
    rrd: str | None = None  # the recording it writes, when there is one

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def info(self) -> dict:
        try:
            return json.loads(self.info_path.read_text())
        except (OSError, ValueError):
            return {}

    def note(self, text: str) -> None:
        """A note for the run's end (the launcher prints the notes), logged as it is made."""
        self.notes.append(text)
        log.info("%s", text)

    def summary(self) -> dict:
        return {"pid": self.pid, "up": self.up, "lost": self.lost, "exit_code": self.exit_code, "notes": self.notes,
                **self.info()}


def viewer_argv(python: str, scenario_json: Path, zopts: ZenohOptions, view: str | None, rrd: str | None,
                info: Path, log_level: str) -> list[str]:
    argv = [python, "-m", "orchestration.viewer", "live", "--scenario-json", str(scenario_json), *zopts.to_argv(),
            "--view", view or "none", "--info", str(info), "--exit-with-launcher", "--log-level", log_level]
    if rrd:
        argv += ["--rrd", str(Path(rrd).resolve())]
    return argv


def start(out: Path, python: str, scenario_json: Path, zopts: ZenohOptions, view: str | None, rrd: str | None,
          log_level: str) -> ViewerProcess:
    """Start the viewer process (its own session and process group, output to ``logs/viewer.log``)."""
    from orchestration.viewer.rerun_sink import analytics_off

    logs = Path(out) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    info = Path(out) / "viewer.json"
    info.unlink(missing_ok=True)
    vp = ViewerProcess(viewer_argv(python, scenario_json, zopts, view, rrd, info, log_level), logs / "viewer.log", info,
                       rrd=str(Path(rrd).resolve()) if rrd else None)
    env = analytics_off(dict(os.environ))
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    with open(vp.log_path, "ab") as fh:
        vp.proc = subprocess.Popen(vp.argv, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, start_new_session=True)
    return vp


def wait_up(vp: ViewerProcess, transport, prefix: str, wait: float = WAIT_FOR_VIEWER) -> None:
    """Poll ``transport`` until the viewer's token is there, it exited, or ``wait`` s passed."""
    from common.wire.keys import Keys

    def on_token(key: str, alive: bool) -> None:
        if alive:
            vp.up = True  # it came up (a later loss of its session is seen at stop)
        elif vp.up:
            vp.lost = True

    transport.watch_liveliness(Keys(prefix).viewer_up, on_token)
    end = time.monotonic() + wait
    while not vp.up and time.monotonic() < end and vp.proc.poll() is None:
        transport.poll(0.05)
    if not vp.up:
        code = vp.proc.poll()
        why = f"exited with code {code} ({reason(vp, code)})" if code is not None else f"not up after {wait:.0f} s"
        vp.note(f"viewer: {why}; the run goes on without it (see {vp.log_path})")
    url = vp.info().get("url")
    if url:
        print(f"web viewer: {url}", file=sys.stderr, flush=True)


def stop(vp: ViewerProcess) -> None:
    """SIGTERM the viewer (it draws what is left and closes its recording), SIGKILL after
    ``STOP_GRACE`` s; a viewer that died during the run is noted, never a failure."""
    p = vp.proc
    if p is None:
        return
    if p.poll() is not None:
        vp.exit_code = p.returncode
        if vp.up:  # one that never came up is noted already (wait_up)
            vp.note(f"viewer (pid {p.pid}) exited during the run with code {p.returncode} "
                    f"({reason(vp, p.returncode)}){_incomplete(vp)}; the run was not affected")
        return
    try:
        os.killpg(p.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    try:
        p.wait(STOP_GRACE)
    except subprocess.TimeoutExpired:
        vp.note(f"viewer (pid {p.pid}) did not exit within {STOP_GRACE} s of SIGTERM; killed")
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()
    vp.exit_code = p.returncode
    if p.returncode not in (0, -signal.SIGKILL) and (vp.up or not vp.notes):  # killed after the grace: noted
        vp.note(f"viewer: exited with code {p.returncode} ({reason(vp, p.returncode)}){_incomplete(vp)}")


def _incomplete(vp: ViewerProcess) -> str:
    return f"; the recording {vp.rrd} is incomplete" if vp.rrd else ""


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_RUST_LOG = re.compile(r"^\S+Z\s+(?:ERROR|WARN|INFO|DEBUG|TRACE)\s+\S+?:\s+")


def reason(vp: ViewerProcess, code: int | None) -> str:
    """Why the viewer exited with ``code``: the signal that killed it, what it wrote in its info
    file (the recording's problem, e.g. a full disk), else its log's last line."""
    from orchestration.deaths import signal_name

    if code is not None and code < 0:
        return f"killed by {signal_name(code)}"
    info = vp.info()
    why = info.get("recording_error") or info.get("error")
    if not why:
        try:
            with open(vp.log_path, "rb") as fh:
                fh.seek(max(0, fh.seek(0, os.SEEK_END) - 4096))
                lines = [_ANSI.sub("", ln).strip() for ln in fh.read().decode(errors="replace").splitlines()]
        except OSError:
            lines = []
        last = next((ln for ln in reversed(lines) if ln), "")
        why = _RUST_LOG.sub("", last).removeprefix("viewer: ")
    why = " ".join(str(why).split())
    return (why[:157] + "...") if len(why) > 160 else (why or f"nothing in {vp.log_path}")
