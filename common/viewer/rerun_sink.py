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

from common.viewer import node as vn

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
        rrb.TimePanel(state="collapsed"),
    )


# --- the sink ------------------------------------------------------------------------------------
class RerunSink:
    """Draws a :class:`~common.viewer.node.ViewerNode`'s calls into one Rerun recording.

    ``rrd``: write an ``.rrd`` file; ``connect``: stream to a viewer's gRPC URL
    (``rerun+http://host:port/proxy``); both at once is fine. ``wall_clock``: also set a
    ``wall`` timeline (the live view; a replay has no wall time to give).
    """

    def __init__(self, n: int, *, rrd: str | Path | None = None, connect: str | None = None,
                 wall_clock: bool = False, recording_id: str | None = None, name: str | None = None):
        analytics_off()
        import rerun as rr

        self.rr = rr
        self.wall_clock = wall_clock
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        sinks = []
        if rrd is not None:
            Path(rrd).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(rrd)))
        if connect is not None:
            sinks.append(rr.GrpcSink(connect))
        if not sinks:
            raise ValueError("RerunSink needs an rrd path, a viewer to connect to, or both")
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(n))
        if name:
            self.rec.send_recording_name(name)
        self._static(n)

    def _static(self, n: int) -> None:
        rr, rec = self.rr, self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("relative", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(vn.REL_TARGET, rr.Points3D([[0.0, 0.0, 0.0]], colors=[vn.TARGET_COLOUR], radii=[0.01],
                                           labels=["target"]), static=True)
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
        self.rec.set_time("epoch", sequence=int(k))
        if self.wall_clock:
            self.rec.set_time("wall", timestamp=time.time())

    def log(self, path: str, kind: str, **f: Any) -> None:
        rr = self.rr
        if kind == "points":
            a = rr.Points3D(np.asarray(f["positions"], float), colors=f.get("colors"), radii=f.get("radii"),
                            labels=f.get("labels"))
        elif kind == "lines":
            a = rr.LineStrips3D([np.asarray(s, float) for s in f["strips"]], colors=f.get("colors"),
                                radii=f.get("radii"), labels=f.get("labels"))
        elif kind == "ellipsoids":
            a = rr.Ellipsoids3D(centers=f["centers"], half_sizes=f["half_sizes"],
                                rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=t)
                                                      for t in f["angles"]],
                                colors=f.get("colors"), labels=f.get("labels"),
                                fill_mode="solid" if f.get("solid") else "majorwireframe")
        elif kind == "scalar":
            a = rr.Scalars(float(f["value"]))
        elif kind == "text":
            a = rr.TextLog(f["text"], level=f.get("level", "INFO"))
        elif kind == "clear":
            a = rr.Clear(recursive=False)
        else:
            raise ValueError(f"unknown drawing kind {kind!r}")
        self.rec.log(path, a)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


# --- viewers -------------------------------------------------------------------------------------
def grpc_url(port: int, host: str = "127.0.0.1") -> str:
    return f"rerun+http://{host}:{port}/proxy"


def web_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    from urllib.parse import quote

    return f"http://{host}:{web_port}/?url={quote(grpc_url(grpc_port, host), safe='')}"


def start_viewer(kind: str, grpc_port: int, web_port: int | None = None, log_path: Path | None = None) -> subprocess.Popen:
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
