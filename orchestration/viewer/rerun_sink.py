"""Drawing with the Rerun SDK: the sink, the blueprint, viewers, reading an ``.rrd`` back.

Rerun's usage analytics are off in every process this starts: :func:`analytics_off` points
``XDG_CONFIG_HOME`` of this process (and so of the viewers it starts) at a folder of ours whose
``rerun/analytics.json`` says ``analytics_enabled: false`` (what ``rerun analytics disable``
writes; Rerun reads no environment variable that turns analytics off). ``RT_RERUN_ANALYTICS=on``
leaves the user's own Rerun configuration alone.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from orchestration.viewer import node as vn

log = logging.getLogger(__name__)

APP_ID = "resilient-tracking"


# --- analytics -----------------------------------------------------------------------------------
def config_home() -> Path:
    return Path(tempfile.gettempdir()) / f"resilient-tracking-rerun-{os.getuid()}"


def analytics_off(env: dict | None = None) -> dict:
    """Turn Rerun's analytics off in ``env`` (default: this process's ``os.environ``); returns it."""
    env = os.environ if env is None else env
    if env.get("RT_RERUN_ANALYTICS") == "on":
        return env
    home = config_home()
    cfg = home / "rerun" / "analytics.json"
    if not cfg.exists():
        cfg.parent.mkdir(parents=True, exist_ok=True)
        # every field: Rerun replaces a config it cannot parse by its defaults (analytics on)
        text = json.dumps({"analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {},
                           "config_file_path": str(cfg), "data_dir_path": str(home / "data")})
        tmp = cfg.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(cfg)
    env["XDG_CONFIG_HOME"] = str(home)
    env.pop("FORCE_RERUN_ANALYTICS", None)
    return env


def no_display(view: str | None, flag: str = "--view native",
               instead: str = "use --view web or --rrd PATH") -> str | None:
    """Why ``view`` cannot open here (the native viewer without a display), else None."""
    if view == "native" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return f"{flag}: no display here (neither DISPLAY nor WAYLAND_DISPLAY is set); {instead}"
    return None


def rerun_executable() -> str:
    """The ``rerun`` command line that comes with the SDK."""
    here = Path(sys.executable).parent / "rerun"
    found = shutil.which("rerun") or (str(here) if here.exists() else None)
    if found is None:
        raise RuntimeError("the rerun command line is not installed: pip install -e '.[view]'")
    return found


# --- the blueprint -------------------------------------------------------------------------------
def blueprint(n: int):
    """The team in 3D (left, top), the estimates close up around the target and the event log
    (left, bottom); Tr(P), Tr(R) and the errors (right)."""
    import rerun.blueprint as rrb

    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="team: poses, links (weights), sensing discs"),
                rrb.Horizontal(
                    rrb.Spatial3DView(origin="relative",
                                      name=f"estimates minus the truth ({vn.SIGMAS:g} sigma; target at 0)"),
                    rrb.TextLogView(origin="events", name="events"),
                    column_shares=[2, 3],
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/trace_P", name="Tr(P): team max, each robot, centralized",
                                   plot_legend=legend),
                rrb.TimeSeriesView(origin="plots/trace_R", name="Tr(R) of each robot", plot_legend=legend),
                rrb.TimeSeriesView(origin="plots/error", name="position error: team max, centralized",
                                   plot_legend=legend),
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="epoch"),
    )


# --- the sink ------------------------------------------------------------------------------------
class RecordingError(RuntimeError):
    """The recording (or the stream to a viewer) could not be written: ``reason`` says why, in a
    few words (the file system's own, e.g. "No space left on device", when a probe finds it)."""

    def __init__(self, what: str, reason: str, rrd: str | Path | None = None):
        self.what, self.reason, self.rrd = what, reason, None if rrd is None else str(rrd)
        super().__init__(f"{what} is incomplete ({reason})")


def write_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be written now (the OS's reason: a full disk, a read-only or a removed
    folder), probed by appending 64 KiB to it, which are then cut off again; None if it can.
    Rerun's file writer says only that it shut down; what it met, it logs but does not raise."""
    try:
        with open(path, "ab") as fh:
            size = fh.tell()
            try:
                fh.write(b"\0" * 65536)
                fh.flush()
                os.fsync(fh.fileno())
            finally:
                try:
                    fh.truncate(size)
                except OSError:
                    pass
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


class RerunSink:
    """Draws a :class:`~orchestration.viewer.node.ViewerNode`'s calls into one Rerun recording.

    ``rrd``: write an ``.rrd`` file; ``connect``: stream to a viewer's gRPC URL
    (``rerun+http://host:port/proxy``); both at once is fine. ``wall_clock``: also set a
    ``wall`` timeline (the live view; a replay has no wall time to give).

    Rows are sent in columns (``send_columns``), per entity, every ``BATCH`` epochs, and to a
    live viewer also every ``LATENCY`` seconds: a ``log`` call per entity and epoch costs far
    more Python than one ``send_columns`` of many rows (measured in BENCHMARKS.md, issue 17).
    Text entries and clears go out at once (after what is buffered for their entity).
    """

    BATCH = 64  # epochs
    CLOSE_TIMEOUT = 30.0  # s: Rerun's flush may wait for ever on a writer that failed in it
    LATENCY = 1.0  # s: a live view lags at most this much behind what the viewer node has drawn

    def __init__(self, n: int, *, rrd: str | Path | None = None, connect: str | None = None,
                 wall_clock: bool = False, recording_id: str | None = None, name: str | None = None):
        analytics_off()
        import rerun as rr

        self.rr = rr
        self.wall_clock = wall_clock
        self.latency = self.LATENCY if connect is not None else float("inf")  # a file alone: no hurry
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self.rrd, self.connect = rrd, connect
        sinks = []
        if rrd is not None:
            Path(rrd).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(rrd)))
        if connect is not None:
            sinks.append(rr.GrpcSink(connect))
        if not sinks:
            raise ValueError("RerunSink needs an rrd path, a viewer to connect to, or both")
        try:  # the recording's start is written here: a file that cannot take it fails at once
            self.rec.set_sinks(*sinks, default_blueprint=blueprint(n))
        except RuntimeError as exc:
            raise self._failure(exc) from None
        if name:
            self.rec.send_recording_name(name)
        self.epoch = 0
        self.wall = 0.0
        self._rows: dict[str, tuple[str, list]] = {}  # path -> (kind, [(epoch, wall, fields)])
        self._epochs_buffered: set[int] = set()
        self._since: float | None = None
        self._static(n)

    def _static(self, n: int) -> None:
        rr, rec = self.rr, self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("relative", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(vn.REL_TARGET, rr.Points3D([[0.0, 0.0, 0.0]], colors=[vn.TARGET_COLOUR], radii=[0.01],
                                           labels=["target"]), static=True)
        for path in (vn.TEAM_EST, vn.REL_TEAM):
            rec.log(path, rr.Ellipsoids3D.from_fields(fill_mode="majorwireframe"), static=True)
        for path in (vn.CENTRAL_EST, vn.REL_CENTRAL):
            rec.log(path, rr.Ellipsoids3D.from_fields(fill_mode="solid"), static=True)
        team, central = vn.TEAM_MAX_COLOUR, vn.CENTRAL_COLOUR  # both readable on a dark and a light theme
        rec.log(vn.MAX_P, rr.SeriesLines(names="team max Tr(P)", colors=[team], widths=3), static=True)
        rec.log(vn.CENTRAL_P, rr.SeriesLines(names="centralized Tr(P)", colors=[central], widths=2), static=True)
        rec.log(vn.MAX_ERR, rr.SeriesLines(names="team max error", colors=[team], widths=2), static=True)
        rec.log(vn.CENTRAL_ERR, rr.SeriesLines(names="centralized error", colors=[central], widths=2), static=True)
        for i in range(n):
            c = vn.robot_colour(i)
            rec.log(vn.robot_p(i), rr.SeriesLines(names=f"r{i}", colors=[c], widths=1), static=True)
            rec.log(vn.robot_r(i), rr.SeriesLines(names=f"r{i}", colors=[c], widths=1), static=True)

    def set_epoch(self, k: int) -> None:
        self.epoch = int(k)
        if self.wall_clock:
            self.wall = time.time()
        if self._since is not None and (len(self._epochs_buffered) >= self.BATCH
                                        or time.monotonic() - self._since > self.latency):
            self.flush()

    def log(self, path: str, kind: str, **f: Any) -> None:
        if kind in ("text", "clear"):
            self._flush_path(path)
            self._set_time(self.epoch, self.wall)
            rr = self.rr
            self.rec.log(path, rr.TextLog(f["text"], level=f.get("level", "INFO")) if kind == "text"
                         else rr.Clear(recursive=False))
            return
        if kind not in ("points", "lines", "ellipsoids", "scalar"):
            raise ValueError(f"unknown drawing kind {kind!r}")
        held = self._rows.setdefault(path, (kind, []))
        held[1].append((self.epoch, self.wall, f))
        self._epochs_buffered.add(self.epoch)
        if self._since is None:
            self._since = time.monotonic()

    def flush(self) -> None:
        for path in list(self._rows):
            self._flush_path(path)
        self._epochs_buffered.clear()
        self._since = None

    def close(self) -> None:
        """Send what is buffered and wait until it is written; :class:`RecordingError` when it
        could not be (the recording is cut where its writer stopped)."""
        try:
            self.flush()
            self.rec.flush(timeout_sec=self.CLOSE_TIMEOUT)
        except RuntimeError as exc:  # Rerun's writer died on the way (a full disk): it raises only here
            failure = self._failure(exc)
            # its disconnect may wait for ever on that writer too: bounded, in a thread of its own
            import threading

            t = threading.Thread(target=self.rec.disconnect, name="rerun-disconnect", daemon=True)
            t.start()
            t.join(self.CLOSE_TIMEOUT)
            raise failure from None
        self.rec.disconnect()

    def _failure(self, exc: Exception) -> RecordingError:
        said = " ".join(str(exc).split()) or "its writer stopped"
        if self.rrd is not None:
            return RecordingError(f"the recording {self.rrd}", write_problem(self.rrd) or said, self.rrd)
        return RecordingError(f"the stream to the viewer at {self.connect}", said)

    # --- columns ---------------------------------------------------------------------------------
    def _set_time(self, k: int, wall: float) -> None:
        self.rec.set_time("epoch", sequence=int(k))
        if self.wall_clock:
            self.rec.set_time("wall", timestamp=wall)

    def _flush_path(self, path: str) -> None:
        held = self._rows.pop(path, None)
        if not held or not held[1]:
            return
        kind, rows = held
        rr = self.rr
        indexes = [rr.TimeColumn("epoch", sequence=[k for k, _, _ in rows])]
        if self.wall_clock:
            indexes.append(rr.TimeColumn("wall", timestamp=[w for _, w, _ in rows]))
        fs = [f for _, _, f in rows]

        def flat(name: str) -> list:
            return [v for f in fs for v in f[name]]

        if kind == "scalar":
            columns = rr.Scalars.columns(scalars=np.array([f["value"] for f in fs], float))
        elif kind == "points":
            lengths = [len(f["positions"]) for f in fs]
            columns = rr.Points3D.columns(positions=np.asarray(flat("positions"), float).reshape(-1, 3),
                                          colors=flat("colors"), radii=flat("radii"),
                                          labels=flat("labels")).partition(lengths)
        elif kind == "lines":
            lengths = [len(f["strips"]) for f in fs]
            columns = rr.LineStrips3D.columns(strips=[np.asarray(s, float) for s in flat("strips")],
                                              colors=flat("colors"), radii=flat("radii"),
                                              **({"labels": flat("labels")} if all("labels" in f for f in fs)
                                                 else {})).partition(lengths)
        else:  # ellipsoids
            lengths = [len(f["centers"]) for f in fs]
            columns = rr.Ellipsoids3D.columns(
                centers=np.asarray(flat("centers"), float).reshape(-1, 3),
                half_sizes=np.asarray(flat("half_sizes"), float).reshape(-1, 3),
                quaternions=z_rotations(flat("angles")),
                colors=flat("colors"), labels=flat("labels")).partition(lengths)
        self.rec.send_columns(path, indexes=indexes, columns=columns)


def z_rotations(angles) -> np.ndarray:
    """(m, 4) quaternions (x, y, z, w) of rotations by ``angles`` about z."""
    half = 0.5 * np.asarray(angles, float)
    return np.column_stack([np.zeros_like(half), np.zeros_like(half), np.sin(half), np.cos(half)])


# --- viewers -------------------------------------------------------------------------------------
def grpc_url(port: int, host: str = "127.0.0.1") -> str:
    return f"rerun+http://{host}:{port}/proxy"


def web_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    from urllib.parse import quote

    return f"http://{host}:{web_port}/?url={quote(grpc_url(grpc_port, host), safe='')}"


def start_viewer(kind: str, grpc_port: int, web_port: int | None = None,
                 log_path: Path | None = None) -> subprocess.Popen:
    """Start a Rerun viewer process of its own (``native``, or ``web``: a web viewer served on
    ``web_port``), detached from this one so that it outlives the run; analytics off."""
    argv = [rerun_executable(), "--port", str(grpc_port), "--bind", "127.0.0.1", "--memory-limit", "50%"]
    if kind == "web":
        argv += ["--serve-web", "--web-viewer-port", str(web_port)]
    elif kind != "native":
        raise ValueError(f"viewer {kind!r}: expected native or web")
    out = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL
    try:
        proc = subprocess.Popen(argv, env=analytics_off(dict(os.environ)), stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        if log_path is not None:
            out.close()
    return proc


def stop_command(pid: int) -> str:
    """The command that stops a viewer :func:`start_viewer` started as ``pid``: a kill of its
    process group (its own session), since ``rerun`` may be a wrapper (the SDK's Python entry point)
    whose child serves, and a kill of the wrapper's pid alone leaves that child serving."""
    return f"kill -- -{pid}"


# --- reading an .rrd back ------------------------------------------------------------------------
def read_rrd(path: str | Path) -> dict[str, dict]:
    """Entity path -> {epoch: [its rows' values]} of the temporal data of a recording (static
    data and Rerun's own ``__properties`` left out). Values: scalars as floats, text as strings,
    points/ellipsoid centers as lists of rows; enough to compare a recording with its run."""
    analytics_off()
    import rerun.chunk as rc

    out: dict[str, dict] = {}
    for chunk in rc.RrdReader(str(path)).stream():
        if chunk.is_static or chunk.entity_path.startswith("/__"):
            continue
        rb = chunk.to_record_batch()
        if "epoch" not in rb.schema.names:
            continue
        epochs = rb.column("epoch").to_pylist()
        data_cols = [c for c in rb.schema.names if ":" in c]
        per = out.setdefault(chunk.entity_path.lstrip("/"), {})
        for row, k in enumerate(epochs):
            values = {c: rb.column(c)[row].as_py() for c in data_cols}
            per.setdefault(k, []).append(values)
    return out


def verify(path: str | Path) -> subprocess.CompletedProcess:
    """``rerun rrd verify PATH``."""
    return subprocess.run([rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True,
                          env=analytics_off(dict(os.environ)), timeout=120)
