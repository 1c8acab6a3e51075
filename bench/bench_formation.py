"""Benchmark of formation synthesis (issue 5): time per synthesis at 20 000 annealing steps.

Run by hand:  python bench/bench_formation.py [--steps 20000] [--repeats 3]

Setting: the paper's Section VI (d_s = 5, d_mc = 10, d_sen = 20, box +-100). The graph is the
initial line graph plus one edge (a reconfiguration with n_e = 1); the first min(n, 7) trackers
must see the target; the robots start from a feasible formation of the line graph. For every n it
times, in the same run and on the same random draws:

* ``synthesize`` (what the base station calls, incl. the final check),
* one annealing attempt (``annealing.anneal``: the O(n) move kernel),
* the baseline, here: the same annealing on the same draws with the reference
  ``formation.energy`` (O(n^2)) recomputed for every move (two energy evaluations per step,
  since the hardness changes every step).
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from base_station import annealing  # noqa: E402
from base_station import formation as fm  # noqa: E402
from common.maths.graphs import line_graph  # noqa: E402


def problem_for(n: int, rng: np.random.Generator) -> fm.FormationProblem:
    start = annealing.initial_formation(n, 5.0, 10.0, 20.0, [-100] * 3, [100] * 3, [0.0, 0.0, 0.0], rng,
                                 must_see=np.arange(n) < 7, steps=20000)
    assert start.feasible, start.message
    adj = line_graph(n)
    adj[0, n // 2] = adj[n // 2, 0] = True
    return fm.FormationProblem(adj, 5.0, 10.0, 20.0, [-100] * 3, [100] * 3, [2.0, 1.0, 0.0],
                               np.arange(n) < 7, current=start.positions)


def anneal_full(p: fm.FormationProblem, X0: np.ndarray, rng: np.random.Generator, steps: int) -> np.ndarray:
    """Baseline: ``annealing.anneal`` with the full O(n^2) ``formation.energy`` per move (same
    schedule, same draws; the box of this setting has no flat axis)."""
    T, H = annealing.schedules(steps)
    idx, axis, move, thr = annealing._draws(rng, p.n, steps, 0.1, T, np.arange(3))
    X = np.array(X0, dtype=float)
    L = p.length_scale
    for i, c, dv, th, h in zip(idx.tolist(), axis.tolist(), move.tolist(), thr.tolist(), H.tolist()):
        Y = X.copy()
        Y[i, c] += dv * L
        if fm.energy(p, Y, h) - fm.energy(p, X, h) < th:
            X = Y
    return X


def timed(f, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def main(sizes=(7, 20, 50), steps: int = 20000, repeats: int = 3, full_steps: int | None = None) -> list[dict]:
    rows = []
    for n in sizes:
        p = problem_for(n, np.random.default_rng(n))
        res = annealing.synthesize(p, np.random.default_rng(1), steps=steps)
        t_syn = timed(lambda p=p: annealing.synthesize(p, np.random.default_rng(1), steps=steps), repeats)
        X0 = np.clip(p.current, p.box_min, p.box_max)
        t_k = timed(lambda p=p, X0=X0: annealing.anneal(p, X0, np.random.default_rng(2), steps=steps), repeats)
        fs = full_steps or steps
        t_full = timed(lambda p=p, X0=X0, fs=fs: anneal_full(p, X0, np.random.default_rng(2), fs), 1) * steps / fs
        rows.append(dict(n=n, synth=t_syn, status=res.status, restarts=res.restarts, kernel=t_k,
                         full=t_full, ratio=t_full / t_k, extrapolated=fs != steps))
        print(f"n={n:3d}  synthesize {t_syn:7.3f} s ({res.status}, {res.restarts} restarts)  "
              f"anneal (O(n) kernel) {t_k:7.3f} s  O(n^2) reference energy {t_full:7.3f} s"
              f"{' (extrapolated)' if fs != steps else ''}  ratio {t_full / t_k:5.1f}x", flush=True)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--full-steps", type=int, default=None,
                    help="run the O(n^2) baseline for fewer steps and scale its time (default: all)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[7, 20, 50])
    a = ap.parse_args()
    model = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next((ln.split(":", 1)[1].strip() for ln in model.splitlines() if ln.startswith("Model name")), "?")
    print(f"# {model}, {platform.python_implementation()} {platform.python_version()}, numpy {np.__version__}, "
          f"{time.strftime('%Y-%m-%d')}, steps {a.steps}, best of {a.repeats}")
    main(a.sizes, a.steps, a.repeats, a.full_steps)
