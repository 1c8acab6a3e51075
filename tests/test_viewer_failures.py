"""A viewer that fails is noted, never the run's failure (issue 17's promise): a recording whose
writer dies (a full disk), an observer that raises during an in-memory run, a viewer process that
exits with an error next to a cluster; and ``view --open`` refused where there is no display."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.scenario import config
from orchestration.engine import run_in_memory
from orchestration.viewer.node import ListSink, ViewerNode

needs_rerun = pytest.mark.skipif(importlib.util.find_spec("rerun") is None,
                                 reason="the view extra is not installed: pip install -e '.[view]'")
needs_proc = pytest.mark.skipif(not Path("/proc/self/fd").is_dir() or not Path("/dev/full").exists(),
                                reason="needs Linux's /proc/self/fd and /dev/full")

T = 20


def scenario() -> config.Scenario:
    return config.load("paper-n5", {"time": {"T": T}, "deterioration": {"every": 10},
                                    "reconfig": {"strategy": "greedy"}})


def fill_up(path: Path) -> None:
    """From now on, every write of this process to ``path`` (Rerun's file writer has it open)
    fails as on a full disk: its descriptor is pointed at /dev/full (ENOSPC). (Callers then send
    a row and give the writer time to meet the full disk, as it does mid-run: one that meets it in
    the final flush itself makes Rerun's flush time out and its shutdown hang.)"""
    target = str(path.resolve())
    fds = [int(fd) for fd in os.listdir("/proc/self/fd")
           if os.path.realpath(f"/proc/self/fd/{fd}") == target]
    assert fds, f"nobody has {path} open"
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(full, fd)
    finally:
        os.close(full)


@needs_rerun
@needs_proc
def test_an_in_memory_run_whose_recording_fills_the_disk_is_summarized_with_one_note(tmp_path, capsys,
                                                                                     monkeypatch):
    """It died of Rerun's ``RuntimeError: File-writer thread shut down prematurely`` at the end,
    exit 1, with neither summary nor summary.json, though its database was complete."""
    import time

    import run_cluster
    from orchestration.viewer.rerun_sink import RerunSink

    rrd = tmp_path / "x.rrd"
    set_epoch = RerunSink.set_epoch
    at = RerunSink.BATCH + 6  # after its first columns were sent

    def filling(self, k):
        set_epoch(self, k)
        if k == at:
            fill_up(rrd)
            self.log("events", "text", text="into a full disk")
            time.sleep(0.5)

    monkeypatch.setattr(RerunSink, "set_epoch", filling)
    monkeypatch.setattr(RerunSink, "CLOSE_TIMEOUT", 5.0, raising=False)
    out = tmp_path / "run"
    long = 2 * at
    code = run_cluster.main(["--in-memory", "--T", str(long), "--rrd", str(rrd), "--out", str(out), "--quiet"])
    o = capsys.readouterr()
    assert code == 0, o.err  # the viewer is optional: the run is not failed for it (README)
    assert f"epochs: {long}" in o.out and "run database:" in o.out
    assert json.loads((out / "summary.json").read_text())["epochs"] == long
    notes = [line for line in o.err.splitlines() if line.startswith("viewer")]
    assert len(notes) == 1 and f"the recording {rrd} is incomplete" in notes[0], o.err
    assert "Traceback" not in o.err and "RuntimeError" not in o.err
    db = run_cluster_meta(out / "run.sqlite")
    assert db["engine"] == "in-memory" and json.loads(db["wall_observers"]) == [notes[0]]


def run_cluster_meta(path: Path) -> dict:
    import sqlite3

    with sqlite3.connect(path) as c:
        return dict(c.execute("SELECT key, value FROM meta"))


@needs_rerun
@needs_proc
def test_the_sink_says_why_its_recording_is_incomplete(tmp_path):
    """Rerun's writer raises only "shut down prematurely"; the sink probes the file for the OS's reason."""
    import time

    from orchestration.viewer.rerun_sink import RecordingError, RerunSink

    rrd = tmp_path / "x.rrd"
    sink = RerunSink(2, rrd=rrd)
    sink.CLOSE_TIMEOUT = 5.0
    sink.set_epoch(0)
    sink.log("events", "text", text="hello")
    fill_up(rrd)
    os.symlink("/dev/full", tmp_path / "full.rrd")
    sink.rrd = tmp_path / "full.rrd"  # where the probe meets the full disk too
    sink.log("events", "text", text="lost")
    time.sleep(0.5)
    with pytest.raises(RecordingError) as err:
        sink.close()
    assert err.value.reason == "No space left on device"
    assert str(err.value) == f"the recording {tmp_path / 'full.rrd'} is incomplete (No space left on device)"


class Breaks(ListSink):
    """A sink that fails from epoch 3 on (what a full disk or a bug would do)."""

    def set_epoch(self, k: int) -> None:
        if k >= 3:
            raise OSError(28, "No space left on device")
        super().set_epoch(k)


def test_an_observer_that_raises_during_the_run_is_noted_and_the_run_goes_on(tmp_path):
    sc = scenario()
    sink = Breaks()
    run = run_in_memory(sc, tmp_path / "run.sqlite", observers=(ViewerNode(sc, sink),))
    try:
        assert run.recorder.epochs_written == T and run.summary().epochs == T
        assert len(run.notes) == 1, run.notes
        assert run.notes[0].startswith("viewer failed during the run: ") and "No space left" in run.notes[0]
        assert sink.epochs("plots/trace_P/max") == [0, 1, 2]  # it drew until it failed, then was left alone
    finally:
        run.db.close()


# --- a viewer process next to a cluster (orchestration.viewer.launch) -----------------------------
def stand_in(tmp_path: Path, script: str, info: dict):
    """A viewer process stand-in that runs ``script``, with its info file and log as the launcher's."""
    from orchestration.viewer.launch import ViewerProcess

    (tmp_path / "logs").mkdir(exist_ok=True)
    vp = ViewerProcess([], tmp_path / "logs" / "viewer.log", tmp_path / "viewer.json")
    vp.rrd = str(tmp_path / "x.rrd")
    vp.info_path.write_text(json.dumps(info))
    with open(vp.log_path, "wb") as fh:
        vp.proc = subprocess.Popen([sys.executable, "-c", script], stdout=fh, stderr=subprocess.STDOUT,
                                   start_new_session=True)
    vp.up = True
    return vp


STOPS_WITH_1 = ("import signal, sys, time\n"
                "signal.signal(signal.SIGTERM, lambda *a: (print('viewer: the recording is incomplete (disk)', "
                "flush=True), sys.exit(1)))\nprint('up', flush=True)\ntime.sleep(30)\n")


@pytest.mark.timeout(30)
def test_a_viewer_that_exits_with_an_error_when_stopped_is_noted_with_its_reason(tmp_path):
    """It was noted nowhere: exit code 1 in the meta, "notes": [] (a full disk under its --rrd)."""
    import time

    from orchestration.viewer import launch

    vp = stand_in(tmp_path, STOPS_WITH_1, {"pid": 1, "recording_error": "No space left on device"})
    end = time.monotonic() + 10.0
    while "up" not in vp.log_path.read_text().splitlines():  # it prints it once its handler is in place
        assert vp.proc.poll() is None and time.monotonic() < end, vp.log_path.read_text()
        time.sleep(0.02)
    launch.stop(vp)
    assert vp.exit_code == 1
    assert vp.notes == [f"viewer: exited with code 1 (No space left on device); the recording {vp.rrd} is "
                        "incomplete"]
    vp.info_path.write_text("{}")  # no info file: the reason is its log's last line
    assert launch.reason(vp, 1) == "the recording is incomplete (disk)"


@pytest.mark.timeout(30)
def test_a_viewer_that_dies_during_the_run_is_noted_with_the_signal(tmp_path):
    from orchestration.viewer import launch

    vp = stand_in(tmp_path, "import os, signal; os.kill(os.getpid(), signal.SIGKILL)", {})
    vp.proc.wait(10)
    launch.stop(vp)
    assert len(vp.notes) == 1 and "exited during the run with code -9 (killed by SIGKILL)" in vp.notes[0]
    assert f"the recording {vp.rrd} is incomplete" in vp.notes[0]


@needs_rerun
@needs_proc
@pytest.mark.timeout(60)
def test_the_live_viewer_ends_with_the_reason_its_recording_failed(tmp_path, capfd, monkeypatch):
    """The viewer process: its last line and its info file say why, its exit code is 1 (no traceback).
    Rerun's flush waited for ever here (a writer that fails in the flush itself): it is bounded."""
    import argparse
    import time

    from common.transport.base import InMemoryBus, InMemoryTransport
    from common.wire.keys import Keys
    from orchestration.viewer.__main__ import _draw
    from orchestration.viewer.rerun_sink import RerunSink

    class Stopped:
        def wait(self, timeout):
            return True

    monkeypatch.setattr(RerunSink, "CLOSE_TIMEOUT", 3.0, raising=False)
    rrd = tmp_path / "x.rrd"
    sc = scenario()
    node = ViewerNode(sc, RerunSink(sc.team.n, rrd=rrd))
    node.note("something to write")
    fill_up(rrd)
    node.note("into a full disk")
    time.sleep(0.5)
    info = tmp_path / "viewer.json"
    args = argparse.Namespace(exit_with_launcher=False, info=str(info))
    code = _draw(args, node, InMemoryTransport(InMemoryBus()), Keys(), {"pid": os.getpid()}, Stopped())
    out = capfd.readouterr().out.splitlines()
    assert code == 1
    assert out[-1].startswith(f"viewer: the recording {rrd} is incomplete ("), out
    written = json.loads(info.read_text())
    assert written["recording_error"] and written["error"] == out[-1].removeprefix("viewer: ")


# --- view --open ---------------------------------------------------------------------------------
@needs_rerun
def test_view_open_without_a_display_is_refused_before_anything_is_written(tmp_path, capsys, monkeypatch):
    """It wrote the .rrd, then let Rerun print its own logs ("neither WAYLAND_DISPLAY nor DISPLAY is
    set") and exited 0."""
    from orchestration.viewer.__main__ import main

    run_in_memory(scenario(), tmp_path / "run.sqlite").db.close()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(tmp_path), "--out", str(tmp_path / "vo.rrd"), "--open"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--open" in err and "no display" in err, err
    assert not (tmp_path / "vo.rrd").exists()


# --- --rrd never replaces a recording silently ---------------------------------------------------
@pytest.mark.parametrize("engine", [["--in-memory"], []], ids=["in memory", "cluster"])
def test_an_earlier_recording_is_refused_unless_overwrite(tmp_path, capsys, engine):
    """It was overwritten without a word (given as a path outside a run folder)."""
    import run_cluster

    rrd = tmp_path / "earlier.rrd"
    rrd.write_bytes(b"RRF2 an earlier run's recording")
    out = tmp_path / "run"
    assert run_cluster.main([*engine, "--T", "5", "--rrd", str(rrd), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--rrd" in err and "--overwrite" in err, err
    assert rrd.read_bytes() == b"RRF2 an earlier run's recording" and not (out / "run.sqlite").exists()


@needs_rerun
def test_overwrite_lets_rrd_replace_a_recording(tmp_path, capsys):
    import run_cluster

    rrd = tmp_path / "earlier.rrd"
    rrd.write_bytes(b"RRF2 an earlier run's recording")
    argv = ["--in-memory", "--T", "5", "--rrd", str(rrd), "--out", str(tmp_path / "run"), "--quiet", "--overwrite"]
    assert run_cluster.main(argv) == 0, capsys.readouterr().err
    assert b"an earlier" not in rrd.read_bytes() and rrd.stat().st_size > 1000
