"""Realtime scale (issue 18, item 5): how many robot-epochs complete every round at 10 Hz, L = 15.

For each team size, a realtime Zenoh run of the default scenario with n robots (one process each),
no emulated impairment and no deterioration (the line graph throughout), and from its run
database: the share of robot-epochs whose L rounds all combined every neighbour's value of that
very round (L_eff = L; the goal at n = 20 is >= 99.9 %), the L_eff distribution, the shares of
consensus values used late and replaced, the robot-epochs that ran into the next epoch, and the
median and 99th percentile of an epoch's duration from its stamp. The machine's load average
(1 min) is printed before and after each run: measure on a quiet machine.

    python bench/bench_realtime_scale.py --n 20 30 50 --T 100
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common.errors import ConfigError  # noqa: E402
from common.scenario import config  # noqa: E402
from common.transport import wakeup  # noqa: E402
from common.transport.cli import OneLineParser  # noqa: E402
from orchestration.cluster import ClusterOptions, run_cluster  # noqa: E402
from orchestration.preflight import STALL_PERIODS, free_port  # noqa: E402
from orchestration.rundb import open_existing  # noqa: E402
from orchestration.summary import summarize  # noqa: E402


def scenario_for(n: int, T: int, L: int = 15, rate_hz: float = 10.0, budget: float = 0.8,
                 first_slot: float = 0.0) -> config.Scenario:
    """The measured scenario: the default one, realtime, n robots, no deterioration (ConfigError on a bad value)."""
    return config.load(overrides={"team": {"n": n, "L": L}, "time": {"T": T}, "deterioration": {"mode": "none"},
                                  "run": {"mode": "realtime", "rate_hz": rate_hz, "consensus_budget": budget,
                                          "first_slot": first_slot}})


def measure(n: int, T: int, L: int = 15, rate_hz: float = 10.0, pin_cpus: str = "auto", budget: float = 0.8,
            cpu_latency: str = "auto", first_slot: float = 0.0) -> dict:
    scenario = scenario_for(n, T, L, rate_hz, budget, first_slot)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        # a stall is no new epoch for the default 60 s, or for STALL_PERIODS + 1 periods at a rate that slow
        stall = max(ClusterOptions.stall_timeout, (STALL_PERIODS + 1) * scenario.run.period)
        res = run_cluster(scenario, ClusterOptions(out=Path(tmp), port=free_port(), pin_cpus=pin_cpus,
                                                         cpu_latency=cpu_latency, stall_timeout=stall))
        if not res.ok:
            raise RuntimeError(f"n = {n}: the run failed: " + "; ".join(res.failures))
        db = open_existing(res.db_path)
        try:
            s = summarize(db)
            times = sorted(r["epoch_time"] for r in db.rounds())
        finally:
            db.conn.close()
    if not times:
        raise RuntimeError(f"n = {n}: the run recorded no rounds (no robot's heartbeat reached the recorder)")
    return {"n": n, "T": T, "complete": s.complete_share, "l_eff": s.l_eff, "late": s.late_share,
            "replaced": s.replaced_share, "overran": s.overran, "robot_epochs": s.robot_epochs,
            "median_ms": 1e3 * times[len(times) // 2],
            "p99_ms": 1e3 * times[min(len(times) - 1, int(0.99 * len(times)))],
            "aborted": int(res.counters.get("robot_aborted_epochs", 0)), "load_before": load_before,
            "load_after": os.getloadavg()[0], "ratio": s.ratio_to_centralized}


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(prog="python bench/bench_realtime_scale.py", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[20, 30, 50])
    ap.add_argument("--T", type=int, default=100)
    ap.add_argument("--L", type=int, default=15)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--pin-cpus", choices=["auto", "on", "off"], default="auto")
    ap.add_argument("--budget", type=float, default=0.8, help="run.consensus_budget")
    ap.add_argument("--first-slot", type=float, default=0.0,
                    help="run.first_slot: the measurements' share of the budget (0: a slot like the rounds')")
    ap.add_argument("--cpu-latency", choices=wakeup.MODES, default="auto",
                    help="the launcher's CPU wake-up latency request (common.transport.wakeup)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs of each n, one row each, then the range of the complete share (runs of one "
                         "setting minutes apart differ a lot on a shared 2-core host)")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {args.repeat}")
    try:  # every team's scenario before the first run: a bad value is one line, not a traceback later
        run = [scenario_for(n, args.T, args.L, args.rate_hz, args.budget, args.first_slot) for n in args.n][0].run
    except ConfigError as exc:
        ap.error(str(exc))
    print(f"L = {args.L}, {args.rate_hz:g} Hz, consensus_budget {args.budget:g} (first slot "
          f"{1e3 * run.first_slot_length(args.L):.1f} ms, round slots {1e3 * run.slot(args.L):.1f} ms)")
    print(f"| n | robot-epochs with every round complete (L_eff = {args.L}) | L_eff distribution | values used late "
          "| values replaced | epochs into the next or cut short / cut short | epoch duration median / p99 (ms) "
          "| team / centralized | load (1 min) before / after |")
    print("|---|---|---|---|---|---|---|---|---|")
    shares: dict[int, list[float]] = {}
    for _ in range(args.repeat):  # round-robin over n, so a drift of the host falls on every n alike
        for n in args.n:
            try:
                r = measure(n, args.T, args.L, args.rate_hz, args.pin_cpus, args.budget, args.cpu_latency,
                            args.first_slot)
            except RuntimeError as exc:  # a run that failed (Ctrl-C, a stall) or recorded nothing: one line
                print(f"{ap.prog}: {exc}", file=sys.stderr)
                return 1
            shares.setdefault(n, []).append(r["complete"])
            dist = ", ".join(f"{k}: {v}" for k, v in sorted(r["l_eff"].items(), reverse=True))
            print(f"| {n} | {100 * r['complete']:.2f} % of {r['robot_epochs']} | {dist} | {100 * r['late']:.2f} % | "
                  f"{100 * r['replaced']:.2f} % | {r['overran']} / {r['aborted']} | {r['median_ms']:.1f} / "
                  f"{r['p99_ms']:.1f} | {r['ratio']:.3g}x | {r['load_before']:.2f} / {r['load_after']:.2f} |",
                  flush=True)
    if args.repeat > 1:
        for n, got in shares.items():
            print(f"n = {n}: every round complete in {100 * min(got):.2f} .. {100 * max(got):.2f} % of robot-epochs "
                  f"over {len(got)} runs (median {100 * sorted(got)[len(got) // 2]:.2f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
