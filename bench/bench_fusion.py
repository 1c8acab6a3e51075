"""B3: estimation ratio to the centralized filter and NEES, for both fusion rules (issue 8).

    python bench/bench_fusion.py                     # B3 (n = 5, 7, 20) and the n = 7 acceptance
    python bench/bench_fusion.py --quick             # fewer seeds, T = 150

Every number comes from the real engine (:func:`orchestration.engine.run_in_memory`): the same node
code that runs over Zenoh. Scenario: the paper preset for the team size, line graph, L = 15,
reconfiguration ``none`` (the graph stays a line), random deterioration every 50 epochs.

Metrics, per run: ratio = mean over epochs of max_i Tr(P_i) / Tr(P_centralized). Consistency:
per tracker, the Monte-Carlo ANEES (NEES averaged over the seeds at each epoch, Bar-Shalom's
ANEES), then averaged over the run, against the chi-square 95 % band of an S-seed average
(:func:`common.maths.metrics.nees_band` with S samples of dimension 4). Averaging over seeds first keeps
the samples independent; epochs of one run are correlated, so a band that counted them as
independent samples would be far too narrow. The run average of the ANEES is itself less spread
than one epoch's, so the band is lenient on a small bias: the report gives the pooled mean NEES
with a 95 % CI over seeds as well, and the centralized filter's, which is the reference (the
heading enters G nonlinearly, so even the centralized filter is not exactly at 4).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.maths import metrics
from common.scenario import config  # noqa: E402

RULES = (("paper", "metropolis"), ("hybrid", "metropolis"), ("hybrid", "fastest"))


def scenario(n: int, seed: int, rule: str, weights: str, T: int, L: int = 15, scale: str = "n",
             strategy: str = "none") -> config.Scenario:
    team = {"n": n, "L": L, "initial_graph": "line", "fusion": rule, "weights": weights}
    if rule == "hybrid":
        team["measurement_scale"] = scale
    return config.load(f"paper-n{min(max(n, 5), 7)}", {
        "team": team, "time": {"T": T}, "run": {"seed": seed},
        "reconfig": {"strategy": strategy}, "deterioration": {"mode": "random", "every": 50}})


def one_run(args: tuple) -> dict:
    """Run one scenario in memory; return its per-epoch series (small: T x n floats)."""
    from orchestration.engine import run_in_memory

    n, seed, rule, weights, T, L, scale, strategy = args
    t0 = time.perf_counter()
    db = run_in_memory(scenario(n, seed, rule, weights, T, L, scale, strategy)).db
    tr = db.per_epoch("trace_P")
    out = {"ratio": float(np.mean(np.nanmax(tr, axis=1) / db.centralized_column("trace_P"))),
           "nees": db.per_epoch("nees").tolist(), "central_nees": db.centralized_column("nees").tolist(),
           "wall": time.perf_counter() - t0}
    db.close()
    return out


def measure(n: int, seeds: int, rule: str, weights: str, T: int, L: int = 15, scale: str = "n",
            strategy: str = "none", pool=None, base_seed: int = 500) -> dict:
    jobs = [(n, base_seed + s, rule, weights, T, L, scale, strategy) for s in range(seeds)]
    runs = list(pool.map(one_run, jobs)) if pool is not None else [one_run(j) for j in jobs]
    ratios = np.array([r["ratio"] for r in runs])
    nees = np.array([r["nees"] for r in runs])  # (seeds, T, n)
    cnees = np.array([r["central_nees"] for r in runs])  # (seeds, T)
    lo, hi = metrics.nees_band(4, seeds)
    anees = nees.mean(axis=0)  # Monte-Carlo average over seeds, (T, n)
    per_tracker = anees.mean(axis=0)
    inside = ((anees >= lo) & (anees <= hi)).mean(axis=0)
    pooled = nees.mean(axis=(1, 2))  # per-seed mean NEES
    half = 1.96 * pooled.std(ddof=1) / np.sqrt(seeds) if seeds > 1 else float("nan")
    return {"n": n, "rule": rule, "weights": weights, "scale": scale if rule == "hybrid" else "-",
            "seeds": seeds, "T": T, "L": L, "strategy": strategy,
            "ratio": float(ratios.mean()),
            "ratio_ci": float(1.96 * ratios.std(ddof=1) / np.sqrt(seeds)) if seeds > 1 else float("nan"),
            "ratio_max": float(ratios.max()),
            "band": (float(lo), float(hi)), "anees_per_tracker": per_tracker.round(3).tolist(),
            "anees_min": float(per_tracker.min()), "anees_max": float(per_tracker.max()),
            "all_in_band": bool(np.all((per_tracker >= lo) & (per_tracker <= hi))),
            "epochs_in_band_min": float(inside.min()),
            "pooled_nees": float(pooled.mean()), "pooled_nees_ci": float(half),
            "central_anees": float(cnees.mean()),
            "wall_per_run": float(np.mean([r["wall"] for r in runs]))}


def row(r: dict) -> str:
    return (f"| {r['n']} | {r['rule']} | {r['weights']} | {r['scale']} | {r['seeds']} | "
            f"{r['ratio']:.3f} ± {r['ratio_ci']:.3f} | {r['anees_min']:.2f} – {r['anees_max']:.2f} | "
            f"[{r['band'][0]:.2f}, {r['band'][1]:.2f}] | {'yes' if r['all_in_band'] else 'NO'} | "
            f"{r['pooled_nees']:.2f} ± {r['pooled_nees_ci']:.2f} | {r['central_anees']:.2f} | "
            f"{r['wall_per_run']:.1f} |")


HEADER = ("| n | rule | weights | w | seeds | ratio max Tr(P) / central | ANEES per tracker (min – max) | "
          "95 % band | all in band | pooled NEES | central ANEES | s/run |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|")


def machine() -> str:
    try:
        model = next(line.split(":", 1)[1].strip() for line in subprocess.run(
            ["lscpu"], capture_output=True, text=True).stdout.splitlines() if line.startswith("Model name"))
    except StopIteration:
        model = platform.processor()
    return f"{model}, {os.cpu_count()} cores"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    T = 150 if args.quick else 300
    b3_seeds = {5: 3, 7: 3, 20: 2} if args.quick else {5: 10, 7: 20, 20: 6}
    acc_seeds = 5 if args.quick else 20
    results = {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "b3": [], "acceptance": [], "extra": []}
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=args.workers, mp_context=ctx) as pool:
        for n in (5, 7, 20):
            for rule, weights in RULES:
                if n == 7 and not args.quick and rule in ("paper", "hybrid") and weights == "metropolis":
                    continue  # measured below with 20 seeds
                r = measure(n, b3_seeds[n], rule, weights, T, pool=pool)
                results["b3"].append(r)
                print(row(r), flush=True)
        for rule, weights in RULES[:2]:
            r = measure(7, acc_seeds, rule, weights, T, pool=pool, base_seed=1000)
            results["acceptance"].append(r)
            print(row(r), flush=True)
        for n in (7, 20):  # the capped scale: provably consistent, less information
            r = measure(n, b3_seeds[n] if n == 20 else acc_seeds, "hybrid", "metropolis", T, scale="capped",
                        pool=pool, base_seed=1000 if n == 7 else 500)
            results["extra"].append(r)
            print(row(r), flush=True)
    results["wall"] = time.perf_counter() - t0
    print(f"\n{results['machine']}, {results['date']}, {results['wall']:.0f} s")
    print(HEADER)
    for key in ("acceptance", "b3", "extra"):
        for r in results[key]:
            print(row(r))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
