"""The launcher's CPU wake-up latency request (common.transport.wakeup): what it writes, when it
lets go, what it does where it may not, and, where this machine allows it, what the kernel says."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.errors import UsageError
from common.scenario import config
from common.transport import wakeup
from orchestration import preflight
from orchestration.cluster import ClusterOptions

ROOT = Path(__file__).resolve().parents[1]
REAL = os.access(wakeup.DEVICE, os.W_OK) and wakeup.current_bound() is not None
needs_device = pytest.mark.skipif(not REAL, reason=f"{wakeup.DEVICE} is not writable here (not Linux, or not root)")


def _open_fds() -> set[str]:
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("no /proc/self/fd (not Linux)")
    return set(os.listdir("/proc/self/fd"))


def test_a_request_writes_the_bound_as_a_native_int32_and_holds_the_file_open(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    before = _open_fds()
    req = wakeup.request("auto", 25, device=str(dev))
    assert req.held and req.bound_us == 25
    assert dev.read_bytes() == struct.pack("=i", 25)
    assert len(_open_fds() - before) == 1  # held while the request lives
    assert req.record() == {"granted": True, "bound_us": 25, "why": f"held: {dev} <= 25 us"}
    req.release()
    req.release()  # idempotent
    assert not req.held and _open_fds() - before == set()
    assert req.record()["granted"] is True  # the record says what the run had
    with wakeup.request("on", 0, device=str(dev)) as req2:
        assert req2.held and dev.read_bytes() == struct.pack("=i", 0)
    assert not req2.held


def test_auto_goes_on_without_where_it_may_not_and_on_refuses(tmp_path):
    missing = tmp_path / "no-such-device"
    req = wakeup.request("auto", device=str(missing))
    assert not req.held and not req.granted and str(missing) in req.why and req.record()["bound_us"] is None
    with pytest.raises(OSError, match="cannot request CPU wake-up latency"):
        wakeup.request("on", device=str(missing))
    assert wakeup.request("off", device=str(missing)).record() == {"granted": False, "bound_us": None, "why": "off"}


def test_bad_modes_and_bounds_are_refused_by_name():
    with pytest.raises(ValueError, match="expected one of auto, on, off"):
        wakeup.request("always")
    with pytest.raises(ValueError, match="bound -1 us"):
        wakeup.request("auto", -1)
    scen = config.load("paper-n5")
    with pytest.raises(UsageError, match="--cpu-latency") as exc:
        preflight.check_cluster_options(scen, ClusterOptions(out=Path("unused"), cpu_latency="sometimes"))
    assert exc.value.field == "--cpu-latency"


def test_on_where_the_device_cannot_be_written_is_refused_before_anything_starts(monkeypatch, tmp_path):
    monkeypatch.setattr(wakeup, "DEVICE", str(tmp_path / "absent"))
    scen = config.load("paper-n5")
    with pytest.raises(UsageError, match="use auto"):
        preflight.check_cluster_options(scen, ClusterOptions(out=tmp_path / "out", cpu_latency="on"))
    preflight.check_cluster_options(scen, ClusterOptions(out=tmp_path / "out", cpu_latency="auto"))  # fine
    assert not wakeup.request("auto").granted  # the module's device, read when asked
    with pytest.raises(OSError):
        wakeup.request("on")
    proc = subprocess.run([sys.executable, "run_cluster.py", "--cpu-latency", "never", "--out", str(tmp_path / "x")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--cpu-latency" in proc.stderr


@needs_device
def test_the_kernel_holds_the_bound_while_the_request_lives():
    """The kernel's own answer: reading the device gives the bound in force."""
    before = wakeup.current_bound()
    if before == 0:
        pytest.skip("another process holds a 0 us request: this one cannot be seen")
    with wakeup.request("on", 0) as req:
        assert req.held
        assert wakeup.current_bound() == 0
    assert wakeup.current_bound() == before


@needs_device
def test_a_holder_killed_with_sigkill_leaves_no_request_behind():
    """However the launcher dies, the kernel drops its request with its file."""
    before = wakeup.current_bound()
    if before == 0:
        pytest.skip("another process holds a 0 us request: this one cannot be seen")
    code = ("import sys, time; from common.transport import wakeup; r = wakeup.request('on', 0); "
            "print('held', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        assert wakeup.current_bound() == 0
        os.kill(proc.pid, signal.SIGKILL)  # from outside, as another shell would
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5
        while wakeup.current_bound() != before and time.monotonic() < deadline:
            time.sleep(0.05)
        assert wakeup.current_bound() == before
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@needs_device
def test_a_node_shell_on_a_host_without_launcher_holds_it_while_it_runs():
    """``python -m robot_agent --cpu-latency on``: held while the node runs (here: while it waits
    for a router that is not there), gone when it exits; a bad mode is a usage error."""
    from orchestration.preflight import free_port

    base = [sys.executable, "-m", "robot_agent", "--scenario", "paper-n5", "--id", "0",
            "--connect", f"tcp/127.0.0.1:{free_port()}"]
    bad = subprocess.run(base + ["--cpu-latency", "sometimes"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--cpu-latency" in bad.stderr
    proc = subprocess.Popen(base + ["--cpu-latency", "on", "--open-timeout", "4"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def holds() -> bool:  # the node's own open file, whoever else holds a request
        try:
            return any(os.readlink(f"/proc/{proc.pid}/fd/{fd}") == wakeup.DEVICE
                       for fd in os.listdir(f"/proc/{proc.pid}/fd"))
        except OSError:  # gone meanwhile
            return False

    try:
        deadline = time.monotonic() + 15
        while not holds() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert holds() and wakeup.current_bound() == 0  # held by the waiting node
        assert proc.wait(timeout=30) == 1  # no router within --open-timeout
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
