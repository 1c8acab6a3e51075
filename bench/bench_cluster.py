"""The emulation's epoch rate over Zenoh (lockstep, L = 15) against Zenoh's raw round rate.

For each team size: Zenoh's raw consensus round rate on the same line graph (bench_zenoh_raw:
publish/subscribe only, no codec, no filter), the same rounds through the project's transport
layer (ZenohTransport + codec, still no filter), the raw loop plus a round's codec and combine
work written out in one function (``--layer lean``: a ceiling for Python on this path), then a
full lockstep run of the default scenario with n robots (one process each) and no deterioration,
so that the graph stays the line graph, and the ratio (epochs/s x L) / raw rounds/s. Also the
resident memory of the robot processes and whether any imported cvxpy.

    python bench/bench_cluster.py --n 7 20 50
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_zenoh_raw import run_bench  # noqa: E402

from common.scenario import config  # noqa: E402
from orchestration.cluster import ClusterOptions, run_cluster  # noqa: E402
from orchestration.preflight import free_port  # noqa: E402


def measure(n: int, T: int, L: int = 15, raw_rounds: int = 2000, pin_cpus: str = "auto") -> dict:
    # every rate with the same placement of processes on CPUs (common.transport.placement)
    raw = run_bench(n=n, degree=2, rounds=raw_rounds, warmup=100, port=free_port(), pin_cpus=pin_cpus)
    layer = run_bench(n=n, degree=2, rounds=raw_rounds, warmup=100, port=free_port(), layer="transport",
                      pin_cpus=pin_cpus)
    lean = run_bench(n=n, degree=2, rounds=raw_rounds, warmup=100, port=free_port(), layer="lean",
                     pin_cpus=pin_cpus)
    # no deterioration: the graph stays the line graph the raw rate is measured on
    scenario = config.load(overrides={"team": {"n": n, "L": L}, "time": {"T": T}, "deterioration": {"mode": "none"}})
    with tempfile.TemporaryDirectory() as tmp:
        res = run_cluster(scenario, ClusterOptions(out=Path(tmp), pin_cpus=pin_cpus))
    if not res.ok:
        raise RuntimeError("; ".join(res.failures))
    rss = [res.stats[f"robot/{i}"]["rss_kb"] / 1024 for i in range(n)]
    return {"n": n, "T": T, "L": L, "epochs_per_s": res.epoch_rate, "raw_rounds_per_s": raw["rounds_per_s"],
            "transport_rounds_per_s": layer["rounds_per_s"], "lean_rounds_per_s": lean["rounds_per_s"],
            "ratio": res.epoch_rate * L / raw["rounds_per_s"], "rss_mb_median": statistics.median(rss),
            "rss_mb_max": max(rss), "cvxpy_in_robots": any(res.stats[f"robot/{i}"]["cvxpy"] for i in range(n))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[7, 20, 50])
    ap.add_argument("--T", type=int, default=None, help="epochs (default: 200 for n <= 10, 80 up to 30, else 40)")
    ap.add_argument("--L", type=int, default=15)
    ap.add_argument("--pin-cpus", choices=["auto", "on", "off"], default="auto",
                    help="placement of every process on CPUs, for all three rates (common.transport.placement)")
    args = ap.parse_args(argv)
    print(f"| n | epochs/s (lockstep, L = {args.L}) | raw rounds/s (line graph) | ratio (epochs/s x L / raw) "
          "| lean rounds/s (codec + combine, one function) | transport-layer rounds/s (codec, no maths) "
          "| robot RSS MB (median / max) | cvxpy in robots |")
    print("|---|---|---|---|---|---|---|---|")
    for n in args.n:
        T = args.T or (200 if n <= 10 else 80 if n <= 30 else 40)
        r = measure(n, T, args.L, pin_cpus=args.pin_cpus)
        print(f"| {n} | {r['epochs_per_s']:.1f} | {r['raw_rounds_per_s']:.0f} | {r['ratio']:.2f} | "
              f"{r['lean_rounds_per_s']:.0f} | {r['transport_rounds_per_s']:.0f} | "
              f"{r['rss_mb_median']:.0f} / {r['rss_mb_max']:.0f} | {'yes' if r['cvxpy_in_robots'] else 'no'} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
