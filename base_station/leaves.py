"""Leaf solvers of the branch-and-bound (:mod:`base_station.bnb`): what is solved at a search node
and how that bounds the node's subtree.

A search node F is a set of added candidate edges (indices into the tree's candidates); its
subtree adds up to r more candidates after its last one. A leaf keeps, per instance, whatever
history its bounds need and answers the search through one interface, :class:`Leaf`. The search
itself (best-first order, limits, incumbent, the final bound) is the same for both leaves.

* :class:`BarrierLeaf` (``leaf="barrier"``, default): the fixed-support SDP over the m edge
  weights (A = I - L(a)) by the numpy log-barrier Newton method of
  :mod:`base_station.laplacian`, warm-started from the parent. Its Lagrangian certificates hold
  for ANY support S, not only supersets:

      v(S) >= const_H + (1/2) sum_{e in S} min(0, rho^H_e)                 (every evaluated H)
      S infeasible if cert0_H + (1/2) sum_{e in S} max(0, cert^H_e) < 0     (every infeasible H)

  For the subtree of F the worst case over its completions is the sum of the r largest terms,
  so one vector per evaluated support bounds every subtree; nodes without a certificate inherit
  their parent's bound. A solve stops as soon as its certified lower bound reaches the
  incumbent. A solve that fails (status "error", an exception, anything but a LeafSolution;
  also a support on the connectivity margin, which has no interior point) is re-solved by
  cvxpy + Clarabel (counted in ``extra["fallbacks"]``) and the search goes on.
* :class:`CvxpyLeaf` (``leaf="cvxpy"``; the only one for tccg_form="big"): both SDPs compiled
  once per (n, s, kind, form) with cvxpy parameters and re-solved by Clarabel. A connected node's
  support SDP gives an incumbent and, through its multipliers, a bound for every child (fact 2
  of :mod:`base_station.bnb`); a node without multipliers is bounded by the continuous
  relaxation (fact 3).

The two keep the details of the searches they come from (which children exist, the order of
the child tests, how much a new incumbent must improve): their node counts and answers are
those of the two searches this interface replaced.
"""

from __future__ import annotations

import contextlib
import heapq
from typing import Protocol

import numpy as np

from base_station.laplacian import LaplacianLeaf, LeafSolution, single_thread_blas
from base_station.misdp import ACCG, connectivity_margin, objective, solve_fixed_fresh
from common.maths import graphs

A_EDGE_MAX = 0.5  # every feasible A has A_ij <= 1/2 off the diagonal (fact 2 of base_station.bnb)


class LeafError(Exception):
    """A leaf that cannot answer (its solver failed, with no fallback left): the search ends ERROR."""


class Leaf(Protocol):
    """What the search asks a leaf. ``best`` is the search's incumbent: ``best.val`` (minimized
    sign), ``best.cut(b)``, ``best.prune(b)`` (a pruned bound, for the final bound),
    ``best.tol(v)`` and ``best.offer(val, A, Pi, improve)``."""

    complete_only: bool  # children only where the k additions can still be completed
    prune_dead: bool  # a pruned child that can never become connected still counts as pruned
    solves: int  # SDPs solved so far
    low: float  # a lower bound on every evaluated support (inf: none)

    def session(self) -> contextlib.AbstractContextManager: ...

    def begin(self, inst, tree) -> None: ...

    def bound(self, F: tuple, start: int, r: int) -> float: ...

    def excluded(self, F: tuple, start: int, r: int) -> bool: ...

    def visit(self, F: tuple, start: int, Pi: np.ndarray, connected: bool, bound: float, best): ...

    def child_bounds(self, node, F: tuple, start: int, r: int, js: np.ndarray, bound: float): ...

    def exclude(self) -> None: ...

    def key(self, G: tuple, b: float) -> float: ...

    def open_floor(self) -> float | None: ...

    def infeasible_message(self) -> str: ...

    def extra(self, nodes: int) -> dict: ...


class CvxpyLeaf:
    """Support SDP per connected node (cvxpy + Clarabel), continuous relaxation where no
    multipliers exist. ``formulation(inst, relaxed, connectivity)`` gives the compiled problems
    (cached by :class:`base_station.bnb.BranchAndBound`)."""

    complete_only = True
    prune_dead = True
    low = float("inf")

    def __init__(self, formulation):
        self._formulation = formulation

    def session(self):
        return contextlib.nullcontext()

    def begin(self, inst, tree) -> None:
        self.inst, self.tree = inst, tree
        self.u_prev = tree.in_prev.astype(float)
        # TCCG: the connectivity LMI is a lazy constraint (solve without it, check, re-solve if
        # violated); its objective spreads weight, so it is rarely active. ACCG only cares about
        # row i and leaves the rest degenerate, so it keeps the LMI in every solve.
        self.lazy = self._formulation(inst, relaxed=False, connectivity=inst.kind == ACCG)
        self.lazy.set_instance(inst)
        self.relaxed = None
        self.solves = self.lazy_resolves = 0
        # Evaluated supports H (connected, with multipliers): v(H) and lambda^H on the
        # candidates (0 where the candidate is in H). Any of them bounds any subtree:
        # v(G + F + D) >= v(H + F + D) >= v(H) - (1/2) sum_{e in (F + D) - H} lambda^H_e.
        self.v_hist: list[float] = []
        self.lam_hist: list[np.ndarray] = []
        self.lam_mat = np.zeros((0, tree.nc))

    def bound(self, F, start, r) -> float:
        if not self.v_hist:
            return -float("inf")
        return float(np.max(np.asarray(self.v_hist) - A_EDGE_MAX * _subtree_sums(self.lam_mat, F, start, r)))

    def excluded(self, F, start, r) -> bool:
        return False

    def _support_sdp(self, F):
        inst = self.inst
        U = self.u_prev.copy()
        U[self.tree.cand[list(F)]] = 1.0
        sol = self.lazy.solve_support(U)
        self.solves += 1
        if sol.status == "optimal" and connectivity_margin(sol.A, inst.mu) < -1e-9:
            full = self._formulation(inst, relaxed=False, connectivity=True)
            full.set_instance(inst)
            sol = full.solve_support(U)
            self.solves += 1
            self.lazy_resolves += 1
        if sol.status == "error":
            raise LeafError(sol.message)
        return sol

    def visit(self, F, start, Pi, connected, bound, best):
        """(value, lambda on the candidates) of the node's support SDP; lambda None without one."""
        if not connected:
            return float("inf"), None
        sol = self._support_sdp(F)
        if sol.status != "optimal":
            return float("inf"), None
        best.offer(self.inst.minimize_sign() * objective(self.inst, graphs.clean_weights(sol.A, Pi)),
                   sol.A, Pi, 1.0)
        if sol.duals is None:
            return sol.value, None
        lc = sol.duals[self.tree.cand].copy()
        lc[list(F)] = 0.0
        self.v_hist.append(sol.value)
        self.lam_hist.append(lc)
        self.lam_mat = np.vstack([self.lam_mat, lc])
        return sol.value, lc

    def child_bounds(self, node, F, start, r, js, bound):
        value, lc = node
        if lc is not None:
            child = value - A_EDGE_MAX * (lc[js] + _suffix_top_sums(lc, r - 1)[js])
            return np.maximum(child, bound), np.zeros(len(js), dtype=bool)
        # No multipliers: bound the whole subtree by the continuous relaxation.
        if self.relaxed is None:
            self.relaxed = self._formulation(self.inst, relaxed=True)
            self.relaxed.set_instance(self.inst)
        cand = self.tree.cand
        lo = self.u_prev.copy()
        lo[cand[list(F)]] = 1.0
        hi = lo.copy()
        hi[cand[start:]] = 1.0
        rel = self.relaxed.solve_relaxed(lo, hi)
        self.solves += 1
        if rel.status == "error":
            raise LeafError(rel.message)
        if rel.status == "infeasible":
            return None
        return np.full(len(js), max(rel.value, bound)), np.zeros(len(js), dtype=bool)

    def exclude(self) -> None:
        pass

    def key(self, G, b) -> float:
        return 0.0

    def open_floor(self):
        return None

    def infeasible_message(self) -> str:
        return "every connected candidate SDP was infeasible"

    def extra(self, nodes: int) -> dict:
        return {"candidates": int(self.tree.nc), "k": int(self.tree.k), "lazy_resolves": self.lazy_resolves}


class BarrierLeaf:
    """Fixed-support SDP by the numpy barrier (:class:`base_station.laplacian.LaplacianLeaf`),
    with certificates that bound and exclude any support, and the cvxpy fallback."""

    complete_only = False
    prune_dead = False

    def session(self):
        return single_thread_blas()

    def begin(self, inst, tree) -> None:
        self.inst, self.tree = inst, tree
        nc = tree.nc
        self.g_pairs = np.flatnonzero(tree.in_prev)
        self.solver = LaplacianLeaf(inst.kind, inst.omega0, inst.robot, inst.mu, inst.eps)
        self.stats = {"newton": 0, "pruned_leaves": 0, "infeasible": 0, "certified_infeasible": 0,
                      "fallbacks": 0}
        self.solves = 0
        self.low = float("inf")  # min certified lower bound over evaluated (not pruned) leaves
        self.starts: dict[tuple, tuple] = {}  # F -> (pairs, warm start) of evaluated feasible nodes
        # certificate history: bounds v >= V - sum(LAM over the support's candidates)
        self.V = np.zeros(0)
        self.LAM = np.zeros((0, nc))
        # infeasibility: S infeasible if C0 + sum(CM over the support's candidates) < 0
        self.C0 = np.zeros(0)
        self.CM = np.zeros((0, nc))

    def bound(self, F, start, r) -> float:
        if not len(self.V):
            return -float("inf")
        return float(np.max(self.V - _subtree_sums(self.LAM, F, start, r)))

    def _infeasible(self, F, start, r) -> bool:
        return bool(len(self.C0)) and bool(np.any(self.C0 + _subtree_sums(self.CM, F, start, r) < 0))

    def excluded(self, F, start, r) -> bool:
        if self._infeasible(F, start, r):
            self.exclude()
            return True
        return False

    def visit(self, F, start, Pi, connected, bound, best):
        """Solve the node's support unless its own bound is cut or a certificate excludes it;
        returns the node's (bound, infeasibility) certificates, each None when absent."""
        inst, tree, stats = self.inst, self.tree, self.stats
        cand, g_pairs = tree.cand, self.g_pairs
        own = max(self.bound(F, start, 0), bound)
        own_cert = own_infeas = None
        if connected and not best.cut(own) and not self._infeasible(F, tree.nc, 0):
            pairs = np.sort(np.concatenate([g_pairs, cand[list(F)]]))
            warm = None
            parent = self.starts.get(F[:-1]) if F else None
            if parent is not None and parent[1] is not None:
                warm = np.zeros(len(pairs))
                warm[np.isin(pairs, parent[0])] = parent[1]
            cutoff = best.val - best.tol(best.val) if np.isfinite(best.val) else float("inf")
            try:
                sol = self.solver.solve_support(self.solver._setup(pairs), warm, cutoff)
            except Exception as exc:  # a leaf bug: the fallback below still answers
                sol = LeafSolution("error", message=f"barrier leaf raised {type(exc).__name__}: {exc}")
            if not isinstance(sol, LeafSolution):
                sol = LeafSolution("error", message=f"barrier leaf returned {sol!r}")
            self.solves += 1
            stats["newton"] += sol.newton
            if sol.status not in ("optimal", "pruned", "infeasible"):
                stats["fallbacks"] += 1
                sol = _fallback(inst, Pi, sol)
            if sol.status in ("optimal", "pruned") and sol.rho is not None:
                rho = sol.rho
                v = sol.const + A_EDGE_MAX * float(np.sum(np.minimum(0.0, rho[g_pairs])))
                self.V = np.append(self.V, v)
                self.LAM = np.vstack([self.LAM, A_EDGE_MAX * np.maximum(0.0, -rho[cand])])
                own_cert = (v, self.LAM[-1])
            if sol.status == "optimal":
                self.low = min(self.low, sol.lower)
                self.starts[F] = (pairs, sol.start)
                best.offer(inst.minimize_sign() * objective(inst, graphs.clean_weights(sol.A, Pi)),
                           sol.A, Pi, 1e-3)
            elif sol.status == "pruned":
                stats["pruned_leaves"] += 1
                best.prune(sol.lower)
                self.starts[F] = (pairs, sol.start)
            elif sol.status == "infeasible":
                stats["infeasible"] += 1
                if sol.cert is not None:
                    c = sol.cert0 + A_EDGE_MAX * float(np.sum(np.maximum(0.0, sol.cert[g_pairs])))
                    self.C0 = np.append(self.C0, c)
                    self.CM = np.vstack([self.CM, A_EDGE_MAX * np.maximum(0.0, sol.cert[cand])])
                    own_infeas = (c, self.CM[-1])
            elif sol.status == "error":
                raise LeafError(sol.message)
        elif connected and best.cut(own):
            best.prune(own)
        return own_cert, own_infeas

    def child_bounds(self, node, F, start, r, js, bound):
        """Children bounds at push time from this node's own certificates (one O(candidates)
        pass), and from the whole history when at most one more addition follows; the whole
        history is applied when a child is popped."""
        own_cert, own_infeas = node
        V, LAM = self.V, self.LAM
        child_b = np.full(len(js), bound)
        child_bad = np.zeros(len(js), dtype=bool)
        if len(V) and r - 1 <= 1:
            # whole history, vectorized: q = r - 1 <= 1 more additions after child j
            fsum = LAM[:, list(F)].sum(axis=1) if F else np.zeros(len(V))
            tail = LAM[:, js]
            if r - 1 == 1:
                # max over e after j: reversed running maximum, shifted by one
                suf = np.maximum.accumulate(LAM[:, ::-1], axis=1)[:, ::-1]
                nxt = np.zeros_like(LAM)
                nxt[:, :-1] = suf[:, 1:]
                tail = tail + nxt[:, js]
            hb = np.max(V[:, None] - fsum[:, None] - tail, axis=0)
            child_b = np.maximum(child_b, hb)
        if own_cert is not None:
            v, lam = own_cert
            fsum = float(lam[list(F)].sum()) if F else 0.0
            child_b = np.maximum(child_b, v - (fsum + lam[js] + _suffix_top_sums(lam, r - 1)[js]))
        if own_infeas is not None:
            c, mu_c = own_infeas
            fsum = float(mu_c[list(F)].sum()) if F else 0.0
            child_bad = c + fsum + mu_c[js] + _suffix_top_sums(mu_c, r - 1)[js] < 0
        return child_b, child_bad

    def exclude(self) -> None:
        self.stats["certified_infeasible"] += 1

    def key(self, G, b) -> float:
        """Order among children without a finite bound: most 'feasible-looking' first."""
        if np.isfinite(b):
            return 0.0
        if not len(self.C0):
            return -0.0
        return -float(np.min(self.C0 + _subtree_sums(self.CM, G, self.tree.nc, 0)))

    def open_floor(self):
        """One bound for every open subtree (each adds at most k candidates): V_H minus the sum of
        the k largest LAM_H, O(history x candidates) instead of per open node (too slow at
        n = 50, n_e = 3); None before the first certificate."""
        if not len(self.V):
            return None
        return float(np.max(self.V - _subtree_sums(self.LAM, (), 0, self.tree.k)))

    def infeasible_message(self) -> str:
        return ("every connected candidate within the budget is infeasible "
                f"(lambda_2 >= mu = {self.inst.mu:g} cannot be met)")

    def extra(self, nodes: int) -> dict:
        s = self.stats
        return {"candidates": int(self.tree.nc), "k": int(self.tree.k), "solves": self.solves, "nodes": nodes,
                "newton": s["newton"], "pruned_leaves": s["pruned_leaves"], "infeasible": s["infeasible"],
                "certified_infeasible": s["certified_infeasible"], "fallbacks": s["fallbacks"]}


def _fallback(inst, Pi, sol):
    """A barrier failure on one support (an "error", an exception, a support on the margin with
    no interior): solve that support with cvxpy + Clarabel instead. The answer carries no
    certificate, so the node's children keep their parent's bound; only when Clarabel fails
    too does the search end (ERROR)."""
    ref = solve_fixed_fresh(inst, Pi)
    if ref.status == "optimal":
        return LeafSolution("optimal", ref.value, ref.value, ref.A, message="cvxpy fallback")
    if ref.status == "infeasible":
        return LeafSolution("infeasible", message="cvxpy fallback: infeasible")
    return LeafSolution("error", message=f"{sol.message}; cvxpy fallback: {ref.message}")


def _subtree_sums(M: np.ndarray, F, start: int, r: int) -> np.ndarray:
    """Row-wise: the sum of M over the chosen candidates F plus the r largest entries of
    M[:, start:] (the worst case over the candidates a subtree may still add)."""
    fsum = M[:, list(F)].sum(axis=1) if F else np.zeros(M.shape[0])
    suffix = M[:, start:]
    if r == 0 or suffix.shape[1] == 0:
        return fsum
    if suffix.shape[1] <= r:
        return fsum + suffix.sum(axis=1)
    return fsum + np.partition(suffix, suffix.shape[1] - r, axis=1)[:, -r:].sum(axis=1)


def _suffix_top_sums(x: np.ndarray, q: int) -> np.ndarray:
    """out[j] = sum of the q largest entries of x[j+1:] (0 when q == 0 or too few)."""
    m = len(x)
    out = np.zeros(m)
    if q <= 0:
        return out
    top: list[float] = []  # min-heap of the q largest seen so far, scanning from the end
    total = 0.0
    for j in range(m - 1, -1, -1):
        out[j] = total
        if len(top) < q:
            heapq.heappush(top, x[j])
            total += x[j]
        elif x[j] > top[0]:
            total += x[j] - heapq.heapreplace(top, x[j])
    return out
