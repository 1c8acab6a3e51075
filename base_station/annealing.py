"""Formation synthesis (Problem 2, :mod:`base_station.formation`) by simulated annealing.

Solver: simulated annealing as in the authors' journal version (DESIGN.md). Random
single-coordinate moves of size at most ``step_scale * L`` (L is the length scale below),
exponential cooling of the temperature T from 1 to 1e-8, exponential penalties
p_H(y) = exp(H y) on every constraint written as y <= 0, with the hardness H growing
exponentially from 1 to 1e3, a fixed number of steps, a hard feasibility check at the end and a
restart when the result is infeasible.

Scaling. The authors' tunings assume distances of about one metre (their quadrotor setting is
d_s = 0.5, d_mc = 1, d_sen = 1). Every length is therefore divided by L = d_mc before annealing,
so the paper's simulation setting (d_s = 5, d_mc = 10, d_sen = 20, box +-100) anneals exactly like
the 1 m one: y is measured in units of L, moves are at most L / 10, and the coverage energy is
counted in units of one mean sensing disc (pi * mean(d_sen^2)), so that every term is O(1) per
robot whatever the units.

Because p_H is a smooth barrier rather than a wall, the annealed formation ends slightly inside
every active constraint (about ln(H) / H * L = 0.007 L at H = 1e3), which is why the final exact
check almost never fails on feasible instances.

Cost. A move changes one robot, so the energy change involves only that robot's n - 1 pair terms
and its own box, target and motion terms, plus an O(1) centroid update: :func:`_anneal_moves`
computes it in O(n) with a plain-Python loop over cached pair distances, instead of the O(n^2)
of :func:`base_station.formation.energy`, its reference in the tests (BENCHMARKS.md).

Pure: no transport, no clock except ``time.perf_counter`` for the reported solve time, and every
random draw comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from base_station.formation import (
    FEASIBLE,
    INFEASIBLE,
    Z_CAP,
    FormationProblem,
    FormationResult,
    coverage,
    necessary_conditions,
    pairwise_distances,
    total_violation,
    violations,
)

_E_CAP = math.exp(Z_CAP)  # the penalty's value at the joint Z_CAP, where it continues linearly
#: Below this exponent a penalty is < 1e-17 of a disc and is skipped in the move kernel.
_Z_SKIP = -40.0


# --------------------------------------------------------------------------------------------
# Initial placements
# --------------------------------------------------------------------------------------------


def _bfs_order(adj: np.ndarray, roots: list[int]) -> list[tuple[int, int]]:
    """(node, parent) in breadth-first order over all components; parent -1 for a component root."""
    n = adj.shape[0]
    seen = np.zeros(n, dtype=bool)
    order = []
    for root in list(roots) + list(range(n)):
        if seen[root]:
            continue
        seen[root] = True
        order.append((root, -1))
        k = len(order) - 1
        while k < len(order):
            u = order[k][0]
            for v in np.flatnonzero(adj[u] & ~seen):
                seen[v] = True
                order.append((int(v), u))
            k += 1
    return order


def constructive_placement(problem: FormationProblem, rng: np.random.Generator, tries: int = 30) -> np.ndarray:
    """A random placement along a breadth-first spanning tree: a good start, often feasible.

    The root (a must-see tracker when there is one) goes near the target (clipped into the box);
    each further tracker goes at a random direction and a distance in [d_s, d_mc] from its tree
    parent, trying ``tries`` candidates for one that is inside the box, >= d_s from every placed
    tracker and (when it must see the target) within d_sen of it; otherwise the candidate with the
    smallest violation is kept. A tracker without a parent (another component) goes at a random
    point of the box, or of its sensing ball around the target. Returns (n, 3) positions.
    """
    n = problem.n
    lo, hi = problem.box_min, problem.box_max
    t = problem.target
    must = problem.must_see
    ds, dmc = problem.d_s, problem.d_mc
    roots = [int(i) for i in np.flatnonzero(must)[:1]]
    X = np.zeros((n, 3))
    placed: list[int] = []
    for node, parent in _bfs_order(problem.adjacency, roots):
        best, best_v = None, math.inf
        for _ in range(tries):
            if parent >= 0:
                u = rng.normal(size=3)
                u /= np.linalg.norm(u) + 1e-300
                rho = rng.uniform(ds, max(ds, dmc)) if dmc >= ds else dmc
                cand = X[parent] + rho * u
            elif must[node] or not placed:
                u = rng.normal(size=3)
                u /= np.linalg.norm(u) + 1e-300
                cand = t + rng.uniform(0.0, 0.7) * problem.d_sen[node] * u
            else:
                cand = rng.uniform(lo, hi)
            cand = np.clip(cand, lo, hi)
            v = 0.0
            if placed:
                d = np.linalg.norm(X[placed] - cand, axis=1)
                v += float(np.sum(np.maximum(0.0, ds - d)))
            if must[node]:
                v += max(0.0, float(np.linalg.norm(cand - t)) - problem.d_sen[node])
            if parent >= 0:
                v += max(0.0, float(np.linalg.norm(cand - X[parent])) - dmc)
            if v < best_v:
                best, best_v = cand, v
                if v == 0.0:
                    break
        X[node] = best
        placed.append(node)
    return X


# --------------------------------------------------------------------------------------------
# Simulated annealing
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Scaled:
    """The problem in scaled units (lengths / L), as plain Python values for the scalar loop."""

    n: int
    r2: list  # 2 d_sen_i / L
    kcov: float  # 1 / (2 mean((d_sen / L)^2))
    rsen: list  # d_sen_i / L
    ds: float
    dmc: float
    link: list  # n lists of bool
    bmin: list
    bmax: list
    target: list
    must: list
    cur: list | None
    wc: float
    wm: float


def _scaled(problem: FormationProblem) -> _Scaled:
    L = problem.length_scale
    r = problem.d_sen / L
    return _Scaled(
        n=problem.n, r2=(2 * r).tolist(), kcov=float(1.0 / (2.0 * np.mean(r**2))), rsen=r.tolist(),
        ds=problem.d_s / L, dmc=problem.d_mc / L, link=problem.adjacency.tolist(),
        bmin=(problem.box_min / L).tolist(), bmax=(problem.box_max / L).tolist(),
        target=(problem.target / L).tolist(), must=problem.must_see.tolist(),
        cur=None if problem.current is None else (problem.current / L).tolist(),
        wc=problem.w_centroid, wm=problem.w_motion)


def schedules(steps: int, t_start: float = 1.0, t_end: float = 1e-8, h_start: float = 1.0,
              h_end: float = 1e3) -> tuple[np.ndarray, np.ndarray]:
    """Exponential cooling T_k and hardening H_k, k = 0 .. steps-1 (geometric from start to end).

    Returns
    -------
    T, H : (steps,) float arrays
    """
    s = np.linspace(0.0, 1.0, steps) if steps > 1 else np.zeros(max(steps, 0))
    T = t_start * (t_end / t_start) ** s
    H = h_start * (h_end / h_start) ** s
    return T, H


def _draws(rng: np.random.Generator, n: int, steps: int, step: float, T: np.ndarray, free: np.ndarray):
    """All random numbers of one attempt, drawn in bulk: robot, axis, move, acceptance threshold.

    Moves are only along the ``free`` axes (those where the box has a positive width; a flat
    axis is an equality constraint, held exactly by never moving along it).
    Metropolis acceptance u < exp(-dE / T) is dE < -T log(u); with u in (0, 1] the threshold is
    finite and >= 0, so a downhill move is always taken.
    """
    idx = rng.integers(0, n, size=steps)
    axis = free[rng.integers(0, free.size, size=steps)]
    move = rng.uniform(-step, step, size=steps)
    u = 1.0 - rng.random(steps)
    thr = -T * np.log(u)
    return idx, axis, move, thr


def _anneal_moves(sp: _Scaled, X0: np.ndarray, idx, axis, move, thr, H) -> tuple[np.ndarray, float]:
    """Scalar annealing loop with the O(n) delta over cached pair distances (scaled units).

    Returns the final positions (scaled) and the sum of accepted energy changes (each at its
    step's hardness; with a constant H it equals E(final) - E(start), which the tests check).
    """
    n = sp.n
    sqrt, exp = math.sqrt, math.exp
    X = X0.tolist()
    D = pairwise_distances(X0).tolist()
    r2, kcov, ds, dmc, link = sp.r2, sp.kcov, sp.ds, sp.dmc, sp.link
    bmin, bmax, tgt, must, rsen = sp.bmin, sp.bmax, sp.target, sp.must, sp.rsen
    cur, wc, wm = sp.cur, sp.wc, sp.wm
    S = np.sum(X0, axis=0).tolist()  # coordinate sums, for the centroid term
    DT = [sqrt(sum((X[i][c] - tgt[c]) ** 2 for c in range(3))) for i in range(n)]
    ZC, EC, ZS = Z_CAP, _E_CAP, _Z_SKIP
    nd = [0.0] * n
    others = [[j for j in range(n) if j != i] for i in range(n)]
    total = 0.0
    for i, c, dv, th, h in zip(idx.tolist(), axis.tolist(), move.tolist(), thr.tolist(), H.tolist()):
        Xi = X[i]
        old = Xi[c]
        new = old + dv
        x0, x1, x2 = Xi
        if c == 0:
            x0 = new
        elif c == 1:
            x1 = new
        else:
            x2 = new
        Di = D[i]
        li = link[i]
        ri = r2[i]
        cov = 0.0
        de = 0.0
        for j in others[i]:
            Xj = X[j]
            dx = x0 - Xj[0]
            dy = x1 - Xj[1]
            dz = x2 - Xj[2]
            d = sqrt(dx * dx + dy * dy + dz * dz)
            nd[j] = d
            do = Di[j]
            # eq. (obj-coverage): both directed overlap terms of the pair (i, j)
            a = ri - d
            if a > 0.0:
                cov += a * a
            a = ri - do
            if a > 0.0:
                cov -= a * a
            rj = r2[j]
            a = rj - d
            if a > 0.0:
                cov += a * a
            a = rj - do
            if a > 0.0:
                cov -= a * a
            # eqs. (con-collision, con-nonneighbor): p_H((d_s - d) / L)
            z = h * (ds - d)
            if z > ZS:
                de += exp(z) if z <= ZC else EC * (1.0 + z - ZC)
            z = h * (ds - do)
            if z > ZS:
                de -= exp(z) if z <= ZC else EC * (1.0 + z - ZC)
            if li[j]:
                # eq. (con-collision): p_H((d - d_mc) / L)
                z = h * (d - dmc)
                if z > ZS:
                    de += exp(z) if z <= ZC else EC * (1.0 + z - ZC)
                z = h * (do - dmc)
                if z > ZS:
                    de -= exp(z) if z <= ZC else EC * (1.0 + z - ZC)
        de += kcov * cov
        # eq. (con-box), only axis c changed
        lo = bmin[c]
        hi = bmax[c]
        for z, s in ((h * (lo - new), 1.0), (h * (new - hi), 1.0), (h * (lo - old), -1.0), (h * (old - hi), -1.0)):
            if z > ZS:
                de += s * (exp(z) if z <= ZC else EC * (1.0 + z - ZC))
        if must[i]:
            # eq. (dist2target)
            ex = x0 - tgt[0]
            ey = x1 - tgt[1]
            ez = x2 - tgt[2]
            dtn = sqrt(ex * ex + ey * ey + ez * ez)
            z = h * (dtn - rsen[i])
            if z > ZS:
                de += exp(z) if z <= ZC else EC * (1.0 + z - ZC)
            z = h * (DT[i] - rsen[i])
            if z > ZS:
                de -= exp(z) if z <= ZC else EC * (1.0 + z - ZC)
        if wm:
            cc = cur[i][c]
            de += wm * ((new - cc) ** 2 - (old - cc) ** 2)
        if wc and c < 2:
            so = S[c] / n - tgt[c]
            sn = (S[c] + dv) / n - tgt[c]
            de += wc * (sn * sn - so * so)
        if de < th:
            Xi[c] = new
            S[c] += dv
            for j in others[i]:
                d = nd[j]
                Di[j] = d
                D[j][i] = d
            if must[i]:
                DT[i] = dtn
            total += de
    return np.array(X), total


def anneal(problem: FormationProblem, X0: np.ndarray, rng: np.random.Generator, steps: int = 20000,
           step_scale: float = 0.1, schedule: tuple[np.ndarray, np.ndarray] | None = None
           ) -> tuple[np.ndarray, float]:
    """One simulated-annealing attempt of ``steps`` moves from ``X0`` (no feasibility check).

    Moves are uniform in [-step_scale * L, step_scale * L] on one axis (DESIGN.md: <= 1/10);
    ``schedule`` = (T, H), (steps,) arrays, defaults to :func:`schedules`. Returns the final
    positions (problem units) and the sum of the accepted energy changes (E(X) - E(X0) when H
    is constant).
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if not step_scale > 0:
        raise ValueError(f"step_scale must be positive, got {step_scale}")
    L = problem.length_scale
    T, H = schedules(steps) if schedule is None else (np.asarray(schedule[0], float), np.asarray(schedule[1], float))
    if T.shape != (steps,) or H.shape != (steps,):
        raise ValueError(f"schedule arrays must have shape ({steps},)")
    free = np.flatnonzero(problem.box_max > problem.box_min)
    X0 = np.array(X0, dtype=float)
    if free.size < 3:
        # a flat axis is an equality constraint: put every robot on it and never move along it
        fixed = np.setdiff1d(np.arange(3), free)
        X0[:, fixed] = problem.box_min[fixed]
    if free.size == 0:
        return X0, 0.0
    draws = _draws(rng, problem.n, steps, step_scale, T, free)
    Xf, tot = _anneal_moves(_scaled(problem), X0 / L, *draws, H)
    return Xf * L, tot


def synthesize(problem: FormationProblem, rng: np.random.Generator, steps: int = 20000,
               max_restarts: int = 4, step_scale: float = 0.1, tol: float = 1e-9) -> FormationResult:
    """Solve Problem 2: anneal, check every hard constraint exactly (slack ``tol``, length
    units), restart when infeasible.

    The first attempt starts from the current positions (clipped into the box) when the problem
    has them, otherwise from :func:`constructive_placement`; every restart starts from a fresh
    constructive placement. ``steps`` per attempt (the authors used 20 000), at most
    ``max_restarts`` restarts. When a quick necessary condition fails
    (:func:`base_station.formation.necessary_conditions`) no annealing runs and the result is
    infeasible with the reason. Every random draw comes from ``rng``.
    """
    if max_restarts < 0:
        raise ValueError(f"max_restarts must be >= 0, got {max_restarts}")
    t0 = time.perf_counter()
    reasons = necessary_conditions(problem)
    if reasons:
        X = problem.current if problem.current is not None else constructive_placement(problem, rng)
        X = np.array(X, dtype=float)
        return FormationResult(
            status=INFEASIBLE, positions=X, objective=coverage(problem, X), feasible=False, restarts=0,
            steps=0, solve_time=time.perf_counter() - t0, violations=violations(problem, X, tol),
            message="no formation exists: " + "; ".join(reasons), proven_infeasible=True)
    best = None
    total_steps = 0
    for attempt in range(max_restarts + 1):
        if attempt == 0 and problem.current is not None:
            X0 = np.clip(problem.current, problem.box_min, problem.box_max)
        else:
            X0 = constructive_placement(problem, rng)
        X, _ = anneal(problem, X0, rng, steps=steps, step_scale=step_scale)
        total_steps += steps
        viol = violations(problem, X, tol)
        if not viol:
            obj = coverage(problem, X)
            return FormationResult(
                status=FEASIBLE, positions=X, objective=obj, feasible=True, restarts=attempt,
                steps=total_steps, solve_time=time.perf_counter() - t0, violations=[],
                message=f"feasible formation, coverage {obj:.6g}, after {attempt} restart(s)")
        v = total_violation(problem, X)
        if best is None or v < best[0]:
            best = (v, X, viol)
    v, X, viol = best
    return FormationResult(
        status=INFEASIBLE, positions=X, objective=coverage(problem, X), feasible=False,
        restarts=max_restarts, steps=total_steps, solve_time=time.perf_counter() - t0, violations=viol,
        message=(f"no feasible formation found in {max_restarts + 1} attempt(s) of {steps} steps; "
                 f"best attempt violates {len(viol)} constraint(s) (total {v:.3g}): {viol[0]}"))


def initial_formation(n: int, d_s: float, d_mc: float, d_sen, box_min, box_max, target,
                      rng: np.random.Generator, must_see=True, w_centroid: float = 0.0,
                      steps: int = 20000, max_restarts: int = 4, adjacency: np.ndarray | None = None,
                      ) -> FormationResult:
    """Formation for the initial configuration at the start of a run (``adjacency``: the line
    graph 0 - 1 - ... - (n-1) by default).

    Every tracker must see the target by default (``must_see=True``), so the run starts with the
    whole team sensing. There are no current positions yet, so there is no motion term.
    """
    if adjacency is None:
        from common.maths.graphs import line_graph

        adjacency = line_graph(n)
    problem = FormationProblem(adjacency=adjacency, d_s=d_s, d_mc=d_mc, d_sen=d_sen, box_min=box_min,
                               box_max=box_max, target=target, must_see=np.broadcast_to(must_see, (n,)).copy(),
                               w_centroid=w_centroid)
    return synthesize(problem, rng, steps=steps, max_restarts=max_restarts)
