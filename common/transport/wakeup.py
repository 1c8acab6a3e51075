"""How fast an idle CPU answers: the launcher's CPU wake-up latency request (Linux PM QoS).

Every consensus round is a chain of wake-ups: a robot's put wakes its zenoh sender thread, the
router's threads, the receiver's zenoh thread, then the receiving robot. A CPU with nothing to
run goes idle, and how long it takes to answer the next wake-up depends on how deeply it went
idle. On the virtual machines these emulations run on (KVM, the ``haltpoll`` idle driver with
guest polling off), an idle vCPU halts and the hypervisor must schedule it again: a pipe round
trip between two processes on two CPUs took a median 207 us, p90 349 us, against 24 us and
50 us with the CPUs kept out of their idle states (BENCHMARKS.md, issue 18). In lockstep that
latency is most of an epoch's time; in realtime it decides whether a value makes its 5 ms slot.

Linux has an interface for exactly this: a process that writes a latency bound in microseconds
(a native int32) to ``/dev/cpu_dma_latency`` and keeps the file open asks the kernel to use no
idle state whose exit latency exceeds it; 0 allows only the polling idle loop. The request ends
when the file is closed (by :meth:`LatencyRequest.release`, or by the kernel when the process
exits, however it exits: a SIGKILL leaves nothing behind). Reading the file gives the bound in
force, the smallest of all requests held.

The cost is power: the CPUs poll instead of sleeping while the run lasts. The device is root's
only (mode 0600), so for other users ``auto`` goes on without it and says so. It affects the
whole host, so it is the launcher's to hold, for a local cluster (``--cpu-latency``); a node on
another host holds it there with the same flag of its shell (default off), or with any PM QoS
tool (e.g. ``tuned``'s latency-performance profile).
"""

from __future__ import annotations

import os
import struct

DEVICE = "/dev/cpu_dma_latency"
MODES = ("auto", "on", "off")


class LatencyRequest:
    """A request: ``granted`` (the kernel took it), ``held`` (still held), ``why`` (what
    happened, for the run's record)."""

    def __init__(self, fd: int | None, why: str, bound_us: int = 0):
        self.fd = fd
        self.granted = fd is not None
        self.why = why
        self.bound_us = bound_us

    @property
    def held(self) -> bool:
        return self.fd is not None

    def release(self) -> None:
        """End the request (the kernel drops it when the file closes); idempotent."""
        fd, self.fd = self.fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def record(self) -> dict:
        """What was asked and granted (the same before and after :meth:`release`)."""
        return {"granted": self.granted, "bound_us": self.bound_us if self.granted else None, "why": self.why}

    def __enter__(self) -> LatencyRequest:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def request(mode: str = "auto", bound_us: int = 0, device: str | None = None) -> LatencyRequest:
    """Ask for CPU wake-ups within ``bound_us`` microseconds while the returned request is held
    (``device``: :data:`DEVICE` unless given).

    ``mode``: ``off`` asks nothing; ``auto`` asks where the device may be written and otherwise
    returns a request that is not granted (``why`` says why); ``on`` raises OSError when it
    cannot be granted."""
    if mode not in MODES:
        raise ValueError(f"CPU wake-up latency mode {mode!r}: expected one of {', '.join(MODES)}")
    if not 0 <= bound_us <= 2**31 - 1:
        raise ValueError(f"CPU wake-up latency bound {bound_us} us: expected 0 .. 2^31 - 1")
    if mode == "off":
        return LatencyRequest(None, "off")
    device = device or DEVICE
    fd = None
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)  # not inherited: the nodes hold nothing
        os.write(fd, struct.pack("=i", bound_us))
    except OSError as exc:
        if fd is not None:
            os.close(fd)
        if mode == "on":
            raise OSError(exc.errno, f"cannot request CPU wake-up latency on {device}: {exc.strerror}") from None
        return LatencyRequest(None, f"not held: {device}: {exc.strerror}")
    return LatencyRequest(fd, f"held: {device} <= {bound_us} us", bound_us)


def current_bound(device: str | None = None) -> int | None:
    """The bound in force (us; the kernel's default, 2e9, when nobody asks), or None if unreadable."""
    try:
        with open(device or DEVICE, "rb") as fh:
            data = fh.read(4)
    except OSError:
        return None
    return struct.unpack("=i", data)[0] if len(data) == 4 else None
