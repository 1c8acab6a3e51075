"""Benchmark of the exact ACCG/TCCG solvers (issue 4). Run by hand:

    python bench/bench_misdp.py [--sizes 5 7 10 20 50] [--budgets 1 2 3] [--cap 60]

For each kind, n_e and n (from a line graph, one deteriorated robot) it times the
branch-and-bound (formulations compiled once per shape, compile time reported apart) and the
naive enumeration (one fresh cvxpy problem per candidate Pi) on the same instances, and prints a
markdown table. Enumeration that would exceed ``--enum-cap`` seconds is stopped and extrapolated
from its mean time per candidate ("est."). A row stops growing n once the branch-and-bound no
longer proves optimality within ``--cap`` seconds.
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
from common import graphs  # noqa: E402


def random_omegas(rng: np.random.Generator, n: int, s: int = 4, bad: int = 0) -> np.ndarray:
    out = []
    for j in range(n):
        M = rng.standard_normal((s, s))
        P = M @ M.T / s + rng.uniform(0.2, 2.0) * np.eye(s)
        P *= 10.0 ** rng.uniform(-0.5, 0.5)
        if j == bad:
            P *= rng.uniform(20.0, 100.0)
        out.append(np.linalg.inv((P + P.T) / 2))
    return np.array(out)


def instance(kind: str, n: int, n_e: int, seed: int) -> misdp.Instance:
    rng = np.random.default_rng([seed, n, n_e])
    bad = int(rng.integers(n))
    return misdp.Instance(kind, graphs.line_graph(n), random_omegas(rng, n, bad=bad), robot=bad,
                          n_e=n_e)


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
    """(seconds, finished, objective) of fresh-problem enumeration, extrapolated past ``cap``."""
    res = misdp.enumerate_solve(inst, fresh=True, time_limit=cap)
    if res.message.startswith("time limit"):
        per = res.solve_time / max(res.solves, 1)
        return per * n_candidates(inst.n, inst.n_e), False, float("nan")
    return res.solve_time, True, res.objective


def main(sizes, budgets, kinds, cap, enum_cap, reps) -> str:
    rows = []
    for kind in kinds:
        for n_e in budgets:
            for n in sizes:
                solver = BranchAndBound("small")
                t = time.perf_counter()
                solver.solve(instance(kind, n, n_e, seed=999), time_limit=cap)  # compiles
                first = time.perf_counter() - t
                times, nodes, statuses, ratios, enum_t, agree = [], [], [], [], [], True
                r = reps if n <= 10 else 1
                for seed in range(r):
                    inst = instance(kind, n, n_e, seed)
                    res = solver.solve(inst, time_limit=cap)
                    times.append(res.solve_time)
                    nodes.append(res.nodes)
                    statuses.append(res.status)
                    te, done, obj = naive(inst, enum_cap)
                    enum_t.append((te, done))
                    ratios.append(te / res.solve_time)
                    if done and res.status == misdp.OPTIMAL:
                        agree &= abs(obj - res.objective) <= 1e-5 * max(1.0, abs(obj))
                med = float(np.median(times))
                et = float(np.median([e for e, _ in enum_t]))
                est = "" if all(d for _, d in enum_t) else " est."
                row = (f"| {kind.upper()} | {n_e} | {n} | {r} | {med * 1e3:.0f} | {max(times) * 1e3:.0f} | "
                       f"{int(np.median(nodes))} | {n_candidates(n, n_e)} | {first:.1f} | "
                       f"{et:.2f}{est} | {np.median(ratios):.1f}x | "
                       f"{'/'.join(sorted(set(statuses)))} | {'yes' if agree else 'NO'} |")
                print(row, flush=True)
                rows.append(row)
                if any(s != misdp.OPTIMAL for s in statuses) or first > cap:
                    break
    head = ("| kind | n_e | n | instances | B&B median ms | B&B max ms | nodes (median) | "
            "candidate Pi | first call incl. compile s | naive enumeration s | speed-up | "
            "status | same optimum |\n|" + " --- |" * 13)
    return head + "\n" + "\n".join(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[5, 7, 10, 20, 50])
    ap.add_argument("--budgets", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--kinds", nargs="+", default=["tccg", "accg"])
    ap.add_argument("--cap", type=float, default=60.0)
    ap.add_argument("--enum-cap", type=float, default=10.0)
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args()
    print(main(a.sizes, a.budgets, a.kinds, a.cap, a.enum_cap, a.reps))
