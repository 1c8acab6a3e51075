"""Benchmark of the exact ACCG/TCCG solvers (issue 4). Run by hand:

    python bench/bench_misdp.py [--sizes 5 7 10 20 50] [--budgets 1 2 3] [--cap 60] [--mu 1e-3]

For each kind, n_e and n (from a line graph, one deteriorated robot) it times the
branch-and-bound (default leaf: the numpy barrier of base_station.laplacian; "first call" is the
first solve in the process) and the naive enumeration (one fresh cvxpy problem per candidate Pi)
on the same instances, and prints a markdown table. Enumeration that would exceed
``--enum-cap`` seconds is stopped and extrapolated from its mean time per candidate ("est.");
it runs on at most ``--enum-reps`` instances per row. A row stops growing n once the
branch-and-bound no longer proves optimality within ``--cap`` seconds. ``--extra-mu`` adds rows
at n = 50 with mu = tan^2(pi / 2n) / 2, a margin the line graph itself meets.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from base_station import misdp  # noqa: E402
from base_station.bnb import BranchAndBound  # noqa: E402
from common.maths import graphs  # noqa: E402
from tests.test_misdp import instance as make_instance  # noqa: E402  (the tests' generators)
from tests.test_misdp import random_omegas


def instance(kind: str, n: int, n_e: int, seed: int, mu: float = 1e-3) -> misdp.Instance:
    rng = np.random.default_rng([seed, n, n_e])
    bad = int(rng.integers(n))
    return make_instance(kind, graphs.line_graph(n), random_omegas(rng, n, bad=bad), robot=bad,
                         n_e=n_e, mu=mu)


def path_lambda2_max(n: int) -> float:
    """Best lambda_2(L) of a path on n nodes with lambda_max(L) <= 1: tan^2(pi / 2n)
    (uniform weights 1 / (2 (1 + cos(pi / n))))."""
    return math.tan(math.pi / (2 * n)) ** 2


def n_candidates(n: int, n_e: int) -> int:
    """Connected Pi within n_e toggles of a line graph: removals of tree edges must be paired with
    reconnecting additions, so count by enumeration when cheap, else count additions only."""
    m = n * (n - 1) // 2
    if sum(math.comb(m, r) for r in range(n_e + 1)) <= 20000:
        adj = graphs.line_graph(n)
        return sum(graphs.is_connected(Pi) for Pi in misdp.candidate_adjacencies(adj, n_e))
    adds = m - (n - 1)
    return sum(math.comb(adds, r) for r in range(n_e + 1))


def naive(inst: misdp.Instance, cap: float) -> tuple[float, bool, float]:
    """(seconds, finished, objective) of fresh-problem enumeration, extrapolated past ``cap``.
    A solver failure gives (nan, False, nan) and is printed to stderr."""
    res = misdp.enumerate_solve(inst, fresh=True, time_limit=cap)
    if res.status == misdp.ERROR and not res.message.startswith("time limit"):
        print(f"naive enumeration failed after {res.solves} solves, {res.solve_time:.1f} s: "
              f"{res.message}", file=sys.stderr, flush=True)
        return float("nan"), False, float("nan")
    if res.message.startswith("time limit"):
        per = res.solve_time / max(res.solves, 1)
        return per * n_candidates(inst.n, inst.n_e), False, float("nan")
    return res.solve_time, True, res.objective


def row(kind, n, n_e, mu, cap, enum_cap, reps, enum_reps):
    solver = BranchAndBound("small")
    t = time.perf_counter()
    solver.solve(instance(kind, n, n_e, seed=999, mu=mu), time_limit=cap)  # first call
    first = time.perf_counter() - t
    times, nodes, newton, statuses, ratios, enum_t, agree = [], [], [], [], [], [], True
    r = reps if n <= 10 else 1
    for seed in range(r):
        inst = instance(kind, n, n_e, seed, mu)
        res = solver.solve(inst, time_limit=cap)
        times.append(res.solve_time)
        nodes.append(res.nodes)
        newton.append(res.extra.get("newton", 0))
        statuses.append(res.status)
        if seed < enum_reps:
            te, done, obj = naive(inst, enum_cap)
            enum_t.append((te, done))
            ratios.append(te / res.solve_time)
            if done and res.status == misdp.OPTIMAL:
                agree &= abs(obj - res.objective) <= 1e-5 * max(1.0, abs(obj))
    med = float(np.median(times))
    if enum_t and all(np.isfinite(e) for e, _ in enum_t):
        et = float(np.median([e for e, _ in enum_t]))
        est = "" if all(d for _, d in enum_t) else " est."
        enum_s, ratio_s = f"{et:.2f}{est}", f"{np.median(ratios):.0f}x"
    else:
        enum_s, ratio_s = "failed (Clarabel)", "–"
    same = "yes" if agree and any(d for _, d in enum_t) else ("NO" if not agree else "–")
    line = (f"| {kind.upper()} | {n_e} | {n} | {mu:.3g} | {r} | {med * 1e3:.0f} | "
            f"{max(times) * 1e3:.0f} | {int(np.median(nodes))} | {int(np.median(newton))} | "
            f"{n_candidates(n, n_e)} | {first:.2f} | {enum_s} | {ratio_s} | "
            f"{'/'.join(sorted(set(statuses)))} | {same} |")
    print(line, flush=True)
    ok = all(s == misdp.OPTIMAL for s in statuses) and first <= cap
    return line, ok


def main(sizes, budgets, kinds, cap, enum_cap, reps, enum_reps, mu, extra_mu) -> str:
    rows = []
    for kind in kinds:
        for n_e in budgets:
            for n in sizes:
                line, ok = row(kind, n, n_e, mu, cap, enum_cap, reps, enum_reps)
                rows.append(line)
                if not ok:
                    break
    if extra_mu:
        for kind in kinds:
            n = 50
            rows.append(row(kind, n, 1, 0.5 * path_lambda2_max(n), cap, enum_cap, reps,
                            enum_reps)[0])
    head = ("| kind | n_e | n | mu | instances | B&B median ms | B&B max ms | nodes (median) | "
            "Newton steps (median) | candidate Pi | first call s | naive enumeration s | "
            "speed-up | status | same optimum |\n|" + " --- |" * 15)
    return head + "\n" + "\n".join(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[5, 7, 10, 20, 50])
    ap.add_argument("--budgets", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--kinds", nargs="+", default=["tccg", "accg"])
    ap.add_argument("--cap", type=float, default=60.0)
    ap.add_argument("--enum-cap", type=float, default=10.0)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--enum-reps", type=int, default=3)
    ap.add_argument("--mu", type=float, default=1e-3)
    ap.add_argument("--extra-mu", action="store_true")
    a = ap.parse_args()
    print(main(a.sizes, a.budgets, a.kinds, a.cap, a.enum_cap, a.reps, a.enum_reps, a.mu,
               a.extra_mu))
