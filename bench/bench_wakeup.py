"""The CPU wake-up latency request (common.transport.wakeup), paired: the same runs with it held and not.

1. A pipe ping-pong between two processes on two CPUs, with a 2 ms pause between exchanges (so
   the CPUs go idle in between, as between consensus rounds): the round trip's median, p90, p99.
2. ``--pairs`` ABBA pairs of the README's main job (lockstep, epochs/s) and of a realtime run at
   10 Hz, L = 15 (``bench_realtime_scale.measure``: the share of robot-epochs with every round
   complete, and of values replaced), with ``cpu_latency`` "auto" (held) and "off".

    python bench/bench_wakeup.py --pairs 4 --n 7 20

The request needs /dev/cpu_dma_latency writable (Linux, root); elsewhere both arms are the same.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_realtime_scale import measure  # noqa: E402

from common.scenario import config  # noqa: E402
from common.transport import wakeup  # noqa: E402
from orchestration.cluster import ClusterOptions, run_cluster  # noqa: E402


def pingpong(exchanges: int = 2000, pause: float = 0.002) -> dict:
    """Round trips (us) of one byte between this process on one CPU and a child on another."""
    mine = sorted(os.sched_getaffinity(0))
    if len(mine) < 2:
        raise SystemExit("the ping-pong needs two CPUs")
    r1, w1 = os.pipe()
    r2, w2 = os.pipe()
    pid = os.fork()  # no zenoh session in this process yet (run_cluster opens them later)
    if pid == 0:
        try:
            os.close(w1)
            os.close(r2)
            os.sched_setaffinity(0, {mine[1]})
            while os.read(r1, 1) == b"x":
                os.write(w2, b"x")
        finally:
            os._exit(0)
    os.close(r1)
    os.close(w2)  # a child that dies ends the parent's read (EOF) instead of blocking it
    lat = []
    try:
        os.sched_setaffinity(0, {mine[0]})
        for _ in range(exchanges):
            t = time.perf_counter()
            os.write(w1, b"x")
            if os.read(r2, 1) != b"x":
                raise RuntimeError("the ping-pong child ended")
            lat.append(1e6 * (time.perf_counter() - t))
            time.sleep(pause)
    finally:
        os.close(w1)  # the child reads EOF and exits
        os.waitpid(pid, 0)
        os.close(r2)
        os.sched_setaffinity(0, set(mine))
    lat.sort()
    return {q: lat[int(p * len(lat))] for q, p in (("median", 0.5), ("p90", 0.9), ("p99", 0.99))}


def lockstep_rate(cpu_latency: str, T: int) -> float:
    scenario = config.load(overrides={"time": {"T": T}})
    with tempfile.TemporaryDirectory() as tmp:
        res = run_cluster(scenario, ClusterOptions(out=Path(tmp), cpu_latency=cpu_latency))
    if not res.ok:
        raise RuntimeError("; ".join(res.failures))
    return res.epoch_rate


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--n", type=int, nargs="*", default=[7, 20], help="realtime team sizes (none: skip)")
    ap.add_argument("--T", type=int, default=300, help="epochs of the lockstep main job")
    ap.add_argument("--T-realtime", type=int, default=60)
    args = ap.parse_args(argv)
    if not os.access(wakeup.DEVICE, os.W_OK):
        print(f"note: {wakeup.DEVICE} is not writable here: both arms run without the request")
    print(f"load (1 min) {os.getloadavg()[0]:.2f}")
    for arm in ("off", "auto", "auto", "off"):
        with wakeup.request(arm):
            p = pingpong()
        print(f"pipe round trip, request {arm:4s}: median {p['median']:.0f} us, p90 {p['p90']:.0f}, "
              f"p99 {p['p99']:.0f}", flush=True)
    ratios: dict[str, list[float]] = {}
    for pair in range(args.pairs):
        order = ("auto", "off") if pair % 2 == 0 else ("off", "auto")
        got: dict[str, dict] = {}
        for arm in order:
            row = {"lockstep": lockstep_rate(arm, args.T)}
            for n in args.n:
                r = measure(n, args.T_realtime, cpu_latency=arm)
                row[f"complete n={n}"] = r["complete"]
                row[f"replaced n={n}"] = r["replaced"]
            got[arm] = row
        cells = "; ".join(f"{k} {got['auto'][k]:.3g} / {got['off'][k]:.3g}" for k in got["auto"])
        print(f"pair {pair + 1} (held / off): {cells} (load {os.getloadavg()[0]:.2f})", flush=True)
        ratios.setdefault("lockstep", []).append(got["auto"]["lockstep"] / got["off"]["lockstep"])
    if ratios:
        r = ratios["lockstep"]
        print(f"lockstep epochs/s held / off: median {statistics.median(r):.2f} over {len(r)} pairs "
              f"({min(r):.2f} .. {max(r):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
