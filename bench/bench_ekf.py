"""Issue 19: the paper's linearization against the extended Kalman filter on the ``unsensed`` preset.

    python bench/bench_ekf.py                 # 20 seeds (0..19), T = 300: the acceptance numbers
    python bench/bench_ekf.py --seeds 8 --T 150

Every number comes from the real engine (:func:`orchestration.engine.run_in_memory`). Scenario: the
``unsensed`` preset (paper-n6, d_sen = 8, the team held on its line; nobody senses the target for
two stretches of about 95 epochs per lap), seeds 0..S-1, each seed run under both prediction
models (``target.model``) and both fusion rules (``team.fusion``).

Consistency, as elsewhere in the repository (:func:`common.maths.metrics.anees`): the NEES averaged
over the S runs at each epoch (Bar-Shalom's ANEES), then over the epochs, against the chi-square
95 % band of an S-run average of 4-dof NEES (:func:`common.maths.metrics.nees_band`). Two sets of
epochs: the whole run, and the unsensed stretches (the epochs at which no robot sensed the
target in any of the S runs). "Worst tracker": the tracker with the largest ANEES.

The centralized filter depends only on the measurements, which do not depend on the fusion rule
here (fixed positions, seeded deterioration schedule): the script checks that both rules'
runs record the same centralized NEES, then reports it once per model.
"""

from __future__ import annotations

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

MODELS = ("paper", "ekf")
RULES = ("paper", "hybrid")


def scenario(seed: int, model: str, rule: str, T: int) -> config.Scenario:
    return config.load("unsensed", {"target": {"model": model}, "team": {"fusion": rule},
                                    "time": {"T": T}, "run": {"seed": seed}})


def one_run(args: tuple) -> dict:
    """One run in memory: its NEES and sensed series (T x n floats)."""
    from orchestration.engine import run_in_memory

    seed, model, rule, T = args
    t0 = time.perf_counter()
    db = run_in_memory(scenario(seed, model, rule, T)).db
    out = {"nees": db.per_epoch("nees").tolist(), "sensed": db.per_epoch("sensed").tolist(),
           "central_nees": db.centralized_column("nees").tolist(), "wall": time.perf_counter() - t0}
    db.close()
    return out


def stretch_halves(unsensed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unsensed epochs in the first and in the second half of their stretch (a run of
    consecutive unsensed epochs; an odd stretch's middle epoch goes to the second half)."""
    first = np.zeros_like(unsensed)
    k = 0
    while k < len(unsensed):
        if not unsensed[k]:
            k += 1
            continue
        end = k
        while end < len(unsensed) and unsensed[end]:
            end += 1
        first[k:k + (end - k) // 2] = True
        k = end
    return first, unsensed & ~first


def measure(seeds: int, T: int, pool=None) -> dict:
    """Every (model, rule) over seeds 0..seeds-1; returns the ANEES table and the raw series."""
    keys = [(m, r) for m in MODELS for r in RULES]
    jobs = [(s, m, r, T) for m, r in keys for s in range(seeds)]
    runs = list(pool.map(one_run, jobs)) if pool is not None else [one_run(j) for j in jobs]
    by = {k: runs[i * seeds:(i + 1) * seeds] for i, k in enumerate(keys)}
    lo, hi = metrics.nees_band(4, seeds)
    sensed = np.array([r["sensed"] for r in by[keys[0]]], bool)  # (seeds, T, n): the same for every job
    unsensed = ~sensed.any(axis=(0, 2))
    early, late = stretch_halves(unsensed)
    rows = []
    for model in MODELS:
        central = [np.array([r["central_nees"] for r in by[(model, rule)]]) for rule in RULES]
        assert np.array_equal(central[0], central[1]), "the centralized filter should not depend on the rule"
        for rule in RULES:
            nees = np.array([r["nees"] for r in by[(model, rule)]])  # (seeds, T, n)
            assert np.array_equal(np.array([r["sensed"] for r in by[(model, rule)]], bool), sensed)
            whole, stretch = metrics.anees(nees), metrics.anees(nees, unsensed)
            rows.append({"model": model, "rule": rule, "seeds": seeds, "T": T, "band": (float(lo), float(hi)),
                         "unsensed_epochs": int(unsensed.sum()),
                         "central": metrics.anees(central[0]), "central_unsensed": metrics.anees(central[0], unsensed),
                         "worst": float(whole.max()), "best": float(whole.min()),
                         "worst_unsensed": float(stretch.max()), "best_unsensed": float(stretch.min()),
                         # how the worst tracker's consistency moves along a stretch: a conservative rule's
                         # surplus covariance from the sensed epochs wears off as the prediction goes on
                         "worst_unsensed_first_half": float(metrics.anees(nees, early).max()),
                         "worst_unsensed_second_half": float(metrics.anees(nees, late).max()),
                         "wall_per_run": float(np.mean([r["wall"] for r in by[(model, rule)]]))})
    return {"rows": rows}


def _in(v: float, band) -> str:
    if np.isnan(v):  # no epoch to average over (a T too short for an unsensed stretch)
        return "n/a"
    return f"{v:.2f}" + ("" if band[0] <= v <= band[1] else (" (above)" if v > band[1] else " (below)"))


HEADER = ("| model | fusion rule | centralized, whole run | centralized, unsensed | worst tracker, whole run | "
          "worst tracker, unsensed | best tracker, unsensed | worst tracker, first / second half of the "
          "stretches | s/run |\n|---|---|---|---|---|---|---|---|---|")


def row(r: dict) -> str:
    b = r["band"]
    return (f"| {r['model']} | {r['rule']} | {_in(r['central'], b)} | {_in(r['central_unsensed'], b)} | "
            f"{_in(r['worst'], b)} | {_in(r['worst_unsensed'], b)} | {_in(r['best_unsensed'], b)} | "
            f"{_in(r['worst_unsensed_first_half'], b)} / {_in(r['worst_unsensed_second_half'], b)} | "
            f"{r['wall_per_run']:.1f} |")


def machine() -> str:
    try:
        model = next(line.split(":", 1)[1].strip() for line in subprocess.run(
            ["lscpu"], capture_output=True, text=True).stdout.splitlines() if line.startswith("Model name"))
    except StopIteration:
        model = platform.processor()
    return f"{model}, {os.cpu_count()} cores"


def main(argv: list[str] | None = None) -> int:
    from common.errors import UsageError
    from common.transport.cli import OneLineParser
    from orchestration.preflight import writable_folder

    p = OneLineParser(prog="python bench/bench_ekf.py", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--T", type=int, default=300)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--json", default=None, help="write the results here (its folder is created)")
    args = p.parse_args(argv)
    for flag, v in (("--seeds", args.seeds), ("--T", args.T), ("--workers", args.workers)):
        if v < 1:
            p.error(f"{flag}: must be an integer >= 1, got {v}")
    if args.json:  # before the runs, not after them
        if Path(args.json).is_dir():
            p.error(f"--json: {args.json} is a directory; give the path of the file to write")
        try:
            writable_folder(Path(args.json).parent, "--json")
        except UsageError as exc:
            p.error(str(exc))
    t0 = time.perf_counter()
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            res = measure(args.seeds, args.T, pool)
    else:
        res = measure(args.seeds, args.T)
    res.update(machine=machine(), date=time.strftime("%Y-%m-%d"), wall=time.perf_counter() - t0)
    r0 = res["rows"][0]
    print(f"{res['machine']}, {res['date']}, {res['wall']:.0f} s; unsensed preset, seeds 0..{args.seeds - 1}, "
          f"T = {args.T}, {r0['unsensed_epochs']} unsensed epochs; 95 % band of a {args.seeds}-run average "
          f"[{r0['band'][0]:.2f}, {r0['band'][1]:.2f}]")
    print(HEADER)
    for r in res["rows"]:
        print(row(r))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
