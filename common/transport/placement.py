"""Which CPU each process of a local cluster runs on (and the host's available memory).

A local cluster is n + 3 processes (n robots, the router, the target, the base station) plus
the launcher, each with a few threads, and in lockstep they all wake up many times per
consensus round. When there are more processes than CPUs the kernel moves them from CPU to
CPU, and a process that lands on another CPU starts with a cold cache, where a round's few
dozen microseconds of Python cost several times as much. Pinning each process to one CPU keeps
its cache warm between wake-ups (the gain, measured paired, is in BENCHMARKS.md, issue 3).

The plan keeps neighbours together: robots in contiguous label blocks, one block per CPU
(on the line graph a robot's neighbours are its label neighbours, so most consensus messages
stay on one CPU), the target and the base station on the first CPU, the router and the
launcher on the last one (the first block gets the extra robot, the last CPU the router).

:func:`cpu_plan` only computes the plan; :mod:`orchestration.cluster` and ``bench/bench_zenoh_raw.py``
apply it with :func:`pin` (a child process) and :func:`pin_threads` (their own process), which
wrap ``os.sched_setaffinity``. :func:`threads` lists a process's own threads (also for
:func:`common.transport.zenoh_transport.batch_sender_threads`).
"""

from __future__ import annotations

import os
from pathlib import Path

MODES = ("auto", "on", "off")


def available_cpus() -> list[int]:
    """The CPUs this process may run on, in increasing order."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return list(range(os.cpu_count() or 1))


def cpu_plan(n: int, cpus: list[int], mode: str = "auto") -> dict[str, int]:
    """The CPU of each process name (``robot/i``, ``router``, ``target/0``, ``base/0``,
    ``launcher``), or {} to leave placement to the kernel.

    ``mode``: ``on`` pins whenever there are at least two CPUs; ``auto`` only when the cluster
    has more processes than CPUs (where it pays); ``off`` never.
    """
    if mode not in MODES:
        raise ValueError(f"cpu pinning mode {mode!r}: expected one of {', '.join(MODES)}")
    if n < 1:
        raise ValueError(f"n = {n}: a cluster has at least one robot")
    cpus = sorted(set(cpus))
    if mode == "off" or len(cpus) < 2 or (mode == "auto" and len(cpus) >= n + 4):
        return {}
    blocks = min(len(cpus), n)
    size, extra = divmod(n, blocks)
    plan = {}
    i = 0
    for b in range(blocks):  # contiguous label blocks, the first ``extra`` one robot larger
        for _ in range(size + (b < extra)):
            plan[f"robot/{i}"] = cpus[b]
            i += 1
    plan["target/0"] = plan["base/0"] = cpus[0]
    plan["router"] = plan["launcher"] = cpus[-1]
    return plan


def threads() -> list[tuple[int, str]]:
    """(thread id, name) of every thread of this process (Linux ``/proc``; [] elsewhere). A
    thread that ends while it is listed is left out."""
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return []
    out = []
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as fh:
                out.append((int(tid), fh.read().strip()))
        except (OSError, ValueError):
            continue
    return out


def pin_threads(cpus: list[int]) -> bool:
    """Let every thread of this process run on ``cpus`` only (threads started later inherit it
    from their creator). Zenoh's runtime threads outlive a session, so a launcher that pins
    itself for a run and restores itself afterwards must do it for all of its threads."""
    done = False
    for tid, _ in threads() or [(0, "")]:
        done = pin_to(tid, cpus) or done  # a thread may be gone already
    return done


def pin(pid: int, cpu: int | None) -> bool:
    """Pin process ``pid`` (0: the calling thread) to ``cpu``; False if None or the system refused.
    Threads started afterwards inherit it; threads already running keep theirs."""
    return cpu is not None and pin_to(pid, [cpu])


def pin_to(pid: int, cpus: list[int]) -> bool:
    """Let ``pid`` (0: the calling thread) run on ``cpus`` only; False if the system refused."""
    try:
        os.sched_setaffinity(pid, set(cpus))
        return True
    except (AttributeError, OSError):
        return False


def mem_available_mb(meminfo: str | Path = "/proc/meminfo") -> float | None:
    """``MemAvailable`` in MB (None where /proc/meminfo does not say)."""
    try:
        for line in Path(meminfo).read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None
