"""Exact branch-and-bound for the ACCG and TCCG MISDPs of :mod:`base_station.misdp`.

Three facts make the search small.

1. Only additions matter. For a fixed Pi the SDP over A only gets more room when an edge is
   added (A_ij <= Pi_ij loosens), so the optimum over supports is monotone in Pi: Pi = G - R + D
   is never better than G + D, which is within the budget too and connected whenever
   G - R + D is. Hence an optimum is attained at G + D with D a set of k = min(n_e, #non-edges)
   added edges (ties are resolved towards fewer changes). The tests check this against
   enumeration over every Pi within the budget, removals included.
2. Every search node F (a set of added edges) is itself a feasible configuration G + F when it
   is connected: its fixed-support SDP gives an incumbent and, through the multipliers
   lambda_e >= 0 of A_e <= U_e = 0, a bound for every child. The optimal value v(U) of the
   support SDP is convex in U (perturbation function of a convex program) with subgradient
   -lambda, and A_e <= 1/2 holds for every feasible A (2x2 minors of A >= 0 with unit row
   sums: A_e <= (A_aa + A_bb)/2 <= 1 - A_e), so for any completion D of F
       v(G + F + D) >= v(G + F) - (1/2) sum_{e in D} lambda_e.
   One SDP therefore bounds all children at once; with n_e = 1 the children are the leaves.
3. Where no multipliers exist (G + F disconnected) the node is bounded by the continuous
   relaxation of the MISDP (Pi relaxed to [0, 1], the budget kept), and subtrees that cannot
   become connected are cut combinatorially (Theorem 1 makes their SDPs infeasible).

Search: best-first on the bound, children in lexicographic order of the candidate edges so
every k-subset appears once.

Two leaf solvers (``BranchAndBound(leaf=...)``):

* ``"barrier"`` (default; small TCCG form and ACCG): :class:`base_station.laplacian.LaplacianLeaf`,
  the fixed-support SDP over the m edge weights (A = I - L(a)) by a numpy log-barrier Newton
  method, warm-started from the parent. Its Lagrangian certificates bound every support, not
  only supersets: v(S) >= const_H + (1/2) sum_{e in S} min(0, rho^H_e) for every evaluated H,
  and phase-1 certificates prove whole families of supports infeasible (lambda_2 >= mu cannot
  be met). Point 3 above is replaced by these certificates: nodes without one inherit their
  parent's bound. A leaf stops as soon as its certified lower bound reaches the incumbent.
  A leaf that fails (status "error", an exception, anything but a LeafSolution; also a support
  on the connectivity margin, which has no interior point) is re-solved by cvxpy + Clarabel
  (``_fallback``, counted in ``extra["fallbacks"]``) and the search goes on.
* ``"cvxpy"`` (tccg_form="big", or on request): both SDPs compiled once per
  (n, s, kind, form) with cvxpy parameters and re-solved by Clarabel (no warm start through
  cvxpy), with the continuous relaxation for nodes without multipliers.
"""

from __future__ import annotations

import heapq
import itertools
import time

import numpy as np

from base_station.misdp import (ACCG, ERROR, FEASIBLE, INFEASIBLE, OPTIMAL, Formulation, Instance,
                                MISDPResult, clean_weights, connectivity_margin, finish,
                                objective, solve_fixed_fresh)
from base_station.laplacian import LaplacianLeaf, LeafSolution, single_thread_blas
from common.maths import graphs

A_EDGE_MAX = 0.5  # every feasible A has A_ij <= 1/2 off the diagonal (see the module docstring)


def _components(adj: np.ndarray) -> int:
    n = adj.shape[0]
    label = -np.ones(n, dtype=int)
    c = 0
    for start in range(n):
        if label[start] >= 0:
            continue
        label[start] = c
        frontier = [start]
        while frontier:
            nxt = np.flatnonzero(np.any(adj[frontier], axis=0) & (label < 0))
            label[nxt] = c
            frontier = nxt.tolist()
        c += 1
    return c


class BranchAndBound:
    """Exact solver; keeps compiled formulations per problem shape.

    Parameters
    ----------
    tccg_form : {"small", "big"}
        TCCG LMI form used by every SDP.
    """

    def __init__(self, tccg_form: str = "small", leaf: str | None = None):
        self.tccg_form = tccg_form
        if leaf is None:
            leaf = "barrier" if tccg_form == "small" else "cvxpy"
        if leaf not in ("barrier", "cvxpy"):
            raise ValueError(f"unknown leaf solver {leaf!r}; use 'barrier' or 'cvxpy'")
        if leaf == "barrier" and tccg_form != "small":
            raise ValueError("the barrier leaf solves the small (Schur complement) TCCG form; "
                             "use leaf='cvxpy' for tccg_form='big'")
        self.leaf = leaf
        self._forms: dict[tuple, Formulation] = {}

    def formulation(self, inst: Instance, relaxed: bool, connectivity: bool = True) -> Formulation:
        key = (inst.n, inst.s, inst.kind, self.tccg_form, relaxed, connectivity)
        if key not in self._forms:
            self._forms[key] = Formulation(inst.n, inst.s, inst.kind, self.tccg_form, relaxed,
                                           connectivity)
        return self._forms[key]

    def solve(self, inst: Instance, time_limit: float = 30.0, node_limit: int = 100_000,
              rel_tol: float = 1e-6) -> MISDPResult:
        """Solve ``inst`` to proven optimality (within ``rel_tol``) or until a limit.

        Returns
        -------
        MISDPResult
            A (n, n) and Pi (n, n) bool of the best configuration found; ``nodes`` counts the
            evaluated search nodes, ``solves`` the SDPs.
        """
        try:
            if self.leaf == "barrier":
                with single_thread_blas():
                    return self._solve_barrier(inst, time_limit, node_limit, rel_tol)
            return self._solve(inst, time_limit, node_limit, rel_tol)
        except _Abort as exc:
            return finish(inst, ERROR, None, None, float("nan"), exc.nodes, exc.solves,
                          exc.t0, "bnb", message=exc.message)

    def _solve(self, inst, time_limit, node_limit, rel_tol) -> MISDPResult:
        t0 = time.perf_counter()
        n = inst.n
        sign = inst.minimize_sign()
        prev = np.asarray(inst.adjacency, bool)
        iu, ju = np.triu_indices(n, 1)
        u_prev = prev[iu, ju].astype(float)
        cand = np.flatnonzero(u_prev == 0)  # candidate additions, as pair indices
        k = min(inst.n_e, len(cand))
        # TCCG: the connectivity LMI is a lazy constraint (solve without it, check, re-solve if
        # violated); its objective spreads weight, so it is rarely active. ACCG only cares about
        # row i and leaves the rest degenerate, so it keeps the LMI in every solve.
        lazy = self.formulation(inst, relaxed=False, connectivity=inst.kind == ACCG)
        lazy.set_instance(inst)
        stats = {"solves": 0, "nodes": 0, "lazy_resolves": 0}

        def pi_of(F) -> np.ndarray:
            return pi_of_pairs(prev, iu, ju, cand[list(F)])

        def support_sdp(F):
            U = u_prev.copy()
            U[cand[list(F)]] = 1.0
            sol = lazy.solve_support(U)
            stats["solves"] += 1
            if sol.status == "optimal" and connectivity_margin(sol.A, inst.mu) < -1e-9:
                full = self.formulation(inst, relaxed=False, connectivity=True)
                full.set_instance(inst)
                sol = full.solve_support(U)
                stats["solves"] += 1
                stats["lazy_resolves"] += 1
            if sol.status == "error":
                raise _Abort(sol.message, stats["nodes"], stats["solves"], t0)
            return sol

        unreachable = _unreachable(inst, prev, pi_of(range(len(cand))), k, t0)
        if unreachable is not None:
            return unreachable

        best_val, best_A, best_Pi = float("inf"), None, None
        # Evaluated supports H (connected, with multipliers): v(H) and lambda^H on the
        # candidates (0 where the candidate is in H). Any of them bounds any subtree:
        # v(G + F + D) >= v(H + F + D) >= v(H) - (1/2) sum_{e in (F + D) - H} lambda^H_e.
        v_hist: list[float] = []
        lam_hist: list[np.ndarray] = []
        lam_mat = np.zeros((0, len(cand)))

        def history_bound(F, start, r) -> float:
            if not v_hist:
                return -float("inf")
            return float(np.max(np.asarray(v_hist) - A_EDGE_MAX * _subtree_sums(lam_mat, F, start, r)))

        def cut(b: float) -> bool:
            return np.isfinite(best_val) and b >= best_val - rel_tol * max(1.0, abs(best_val))

        relaxed = None
        pruned_min = float("inf")
        tie = itertools.count()
        heap = [(-float("inf"), 0, next(tie), (), 0)]  # (bound, -depth, tie, F, start)
        status, message = OPTIMAL, ""
        while heap:
            if cut(heap[0][0]):  # best-first: everything left is pruned
                pruned_min = min(pruned_min, heap[0][0])
                heap = []
                break
            bound, negdepth, _, F, start = heapq.heappop(heap)
            r = k - len(F)
            bound = max(bound, history_bound(F, start, r))
            if cut(bound):
                pruned_min = min(pruned_min, bound)
                continue
            if stats["nodes"] >= node_limit or time.perf_counter() - t0 > time_limit:
                heapq.heappush(heap, (bound, negdepth, next(tie), F, start))
                status = FEASIBLE
                message = "node limit reached" if stats["nodes"] >= node_limit else "time limit reached"
                break
            stats["nodes"] += 1
            Pi = pi_of(F)
            connected = graphs.is_connected(Pi)
            lam = None
            value = float("inf")
            if connected:
                sol = support_sdp(F)
                if sol.status == "optimal":
                    value, lam = sol.value, sol.duals
                    val = sign * objective(inst, clean_weights(sol.A, Pi))
                    if val < best_val - rel_tol * max(1.0, abs(val)):
                        best_val, best_A, best_Pi = val, sol.A, Pi
                    if lam is not None:
                        lc = lam[cand].copy()
                        lc[list(F)] = 0.0
                        v_hist.append(value)
                        lam_hist.append(lc)
                        lam_mat = np.vstack([lam_mat, lc])
            if r == 0:
                continue
            first, last = start, len(cand) - r  # child j must leave r - 1 candidates after it
            if first > last:
                continue
            js = np.arange(first, last + 1)
            if lam is not None:
                lc = lam_hist[-1]
                child = value - A_EDGE_MAX * (lc[js] + _suffix_top_sums(lc, r - 1)[js])
                child = np.maximum(child, bound)
            else:
                # No multipliers: bound the whole subtree by the continuous relaxation.
                if relaxed is None:
                    relaxed = self.formulation(inst, relaxed=True)
                    relaxed.set_instance(inst)
                lo = u_prev.copy()
                lo[cand[list(F)]] = 1.0
                hi = lo.copy()
                hi[cand[start:]] = 1.0
                rel = relaxed.solve_relaxed(lo, hi)
                stats["solves"] += 1
                if rel.status == "error":
                    raise _Abort(rel.message, stats["nodes"], stats["solves"], t0)
                if rel.status == "infeasible":
                    continue
                child = np.full(len(js), max(rel.value, bound))
            for j, b in zip(js.tolist(), child.tolist()):
                if cut(b):
                    pruned_min = min(pruned_min, b)
                    continue
                G = F + (j,)
                if not connected and not _can_connect(pi_of, G, r - 1, len(cand)):
                    continue
                heapq.heappush(heap, (b, negdepth - 1, next(tie), G, j + 1))

        nodes, solves = stats["nodes"], stats["solves"]
        extra = {"candidates": int(len(cand)), "k": int(k), "lazy_resolves": stats["lazy_resolves"]}
        if best_A is None:
            if status == FEASIBLE:
                return finish(inst, ERROR, None, None, float("nan"), nodes, solves, t0, "bnb",
                              message=f"{message} before any configuration was found")
            return finish(inst, INFEASIBLE, None, None, float("nan"), nodes, solves, t0, "bnb",
                          message="every connected candidate SDP was infeasible")
        open_min = min((h[0] for h in heap), default=float("inf"))
        bound_min = min(best_val, pruned_min, open_min)
        return finish(inst, status, best_A, best_Pi, sign * bound_min, nodes, solves, t0, "bnb",
                      message=message, extra=extra)


    def _solve_barrier(self, inst, time_limit, node_limit, rel_tol) -> MISDPResult:
        """Best-first search with the numpy barrier leaf (:mod:`base_station.laplacian`).

        Same tree as the Clarabel search (node F = set of added candidate edges, children add
        candidates after the last one), but every bound and every pruning decision comes from
        Lagrangian certificates that hold for ANY support S (see base_station.laplacian):

            v(S) >= const_H + (1/2) sum_{e in S} min(0, rho^H_e)      (every evaluated H)
            S infeasible if cert0_H + (1/2) sum_{e in S} max(0, cert^H_e) < 0   (every
                                                                     infeasible H)

        For the subtree of F (supports G + F + D, D within the remaining candidates, |D| <= r)
        the worst case over D is the sum of the r largest terms, so one vector per evaluated
        support bounds every subtree, and the leaves stop early once their certified lower
        bound reaches the incumbent.
        """
        t0 = time.perf_counter()
        n = inst.n
        sign = inst.minimize_sign()
        prev = np.asarray(inst.adjacency, bool)
        iu, ju = np.triu_indices(n, 1)
        u_prev = prev[iu, ju]
        g_pairs = np.flatnonzero(u_prev)
        cand = np.flatnonzero(~u_prev)  # candidate additions, as pair indices
        nc = len(cand)
        k = min(inst.n_e, nc)
        stats = {"solves": 0, "nodes": 0, "newton": 0, "pruned_leaves": 0, "infeasible": 0,
                 "certified_infeasible": 0, "fallbacks": 0}
        unreachable = _unreachable(inst, prev, pi_of_pairs(prev, iu, ju, cand), k, t0)
        if unreachable is not None:
            return unreachable
        leaf = LaplacianLeaf(inst.kind, inst.omega0, inst.robot, inst.mu, inst.eps)

        def pi_of(F) -> np.ndarray:
            return pi_of_pairs(prev, iu, ju, cand[list(F)])

        # certificate history: bounds v >= V - sum(LAM over the support's candidates)
        V = np.zeros(0)
        LAM = np.zeros((0, nc))
        # infeasibility: S infeasible if C0 + sum(CM over the support's candidates) < 0
        C0 = np.zeros(0)
        CM = np.zeros((0, nc))

        def bound_of(F, start, r) -> float:
            if not len(V):
                return -float("inf")
            return float(np.max(V - _subtree_sums(LAM, F, start, r)))

        def certified_infeasible(F, start, r) -> bool:
            return bool(len(C0)) and bool(np.any(C0 + _subtree_sums(CM, F, start, r) < 0))

        def feas_slack(F) -> float:
            """Heuristic order when no bound exists yet: most 'feasible-looking' first."""
            if not len(C0):
                return 0.0
            return float(np.min(C0 + _subtree_sums(CM, F, len(cand), 0)))

        best_val, best_A, best_Pi = float("inf"), None, None
        starts: dict[tuple, tuple] = {}  # F -> (pairs, warm start) of evaluated feasible nodes
        low_eval = float("inf")  # min certified lower bound over evaluated (not pruned) leaves

        def tol_of(v):
            return rel_tol * max(1.0, abs(v))

        def cut(b: float) -> bool:
            return np.isfinite(best_val) and b >= best_val - tol_of(best_val)

        pruned_min = float("inf")
        tie = itertools.count()
        heap = [(-float("inf"), 0, 0.0, next(tie), (), 0)]  # (bound, -depth, key, tie, F, start)
        status, message = OPTIMAL, ""
        while heap:
            if cut(heap[0][0]):  # best-first: everything left is pruned
                pruned_min = min(pruned_min, heap[0][0])
                heap = []
                break
            bound, negdepth, key, _, F, start = heapq.heappop(heap)
            r = k - len(F)
            bound = max(bound, bound_of(F, start, r))
            if cut(bound):
                pruned_min = min(pruned_min, bound)
                continue
            if certified_infeasible(F, start, r):
                stats["certified_infeasible"] += 1
                continue
            if stats["nodes"] >= node_limit or time.perf_counter() - t0 > time_limit:
                heapq.heappush(heap, (bound, negdepth, key, next(tie), F, start))
                status = FEASIBLE
                message = "node limit reached" if stats["nodes"] >= node_limit else "time limit reached"
                break
            stats["nodes"] += 1
            Pi = pi_of(F)
            connected = graphs.is_connected(Pi)
            own = max(bound_of(F, start, 0), bound)
            own_cert = own_infeas = None
            if connected and not cut(own) and not certified_infeasible(F, len(cand), 0):
                pairs = np.sort(np.concatenate([g_pairs, cand[list(F)]]))
                warm = None
                parent = starts.get(F[:-1]) if F else None
                if parent is not None and parent[1] is not None:
                    warm = np.zeros(len(pairs))
                    warm[np.isin(pairs, parent[0])] = parent[1]
                cutoff = best_val - tol_of(best_val) if np.isfinite(best_val) else float("inf")
                try:
                    sol = leaf.solve_support(leaf._setup(pairs), warm, cutoff)
                except Exception as exc:  # a leaf bug: the fallback below still answers
                    sol = LeafSolution("error", message=f"barrier leaf raised {type(exc).__name__}: {exc}")
                if not isinstance(sol, LeafSolution):
                    sol = LeafSolution("error", message=f"barrier leaf returned {sol!r}")
                stats["solves"] += 1
                stats["newton"] += sol.newton
                if sol.status not in ("optimal", "pruned", "infeasible"):
                    stats["fallbacks"] += 1
                    sol = self._fallback(inst, Pi, sol)
                if sol.status in ("optimal", "pruned") and sol.rho is not None:
                    rho = sol.rho
                    v = sol.const + A_EDGE_MAX * float(np.sum(np.minimum(0.0, rho[g_pairs])))
                    V = np.append(V, v)
                    LAM = np.vstack([LAM, A_EDGE_MAX * np.maximum(0.0, -rho[cand])])
                    own_cert = (v, LAM[-1])
                if sol.status == "optimal":
                    low_eval = min(low_eval, sol.lower)
                    starts[F] = (pairs, sol.start)
                    val = sign * objective(inst, clean_weights(sol.A, Pi))
                    if val < best_val - tol_of(val) * 1e-3:
                        best_val, best_A, best_Pi = val, sol.A, Pi
                elif sol.status == "pruned":
                    stats["pruned_leaves"] += 1
                    pruned_min = min(pruned_min, sol.lower)
                    starts[F] = (pairs, sol.start)
                elif sol.status == "infeasible":
                    stats["infeasible"] += 1
                    if sol.cert is not None:
                        c = sol.cert0 + A_EDGE_MAX * float(np.sum(np.maximum(0.0, sol.cert[g_pairs])))
                        C0 = np.append(C0, c)
                        CM = np.vstack([CM, A_EDGE_MAX * np.maximum(0.0, sol.cert[cand])])
                        own_infeas = (c, CM[-1])
                elif sol.status == "error":
                    raise _Abort(sol.message, stats["nodes"], stats["solves"], t0)
            elif connected and cut(own):
                pruned_min = min(pruned_min, own)
            if r == 0:
                continue
            # children bounds at push time from this node's own certificates only (one
            # O(candidates) pass); the whole history is applied when a child is popped
            js = np.arange(start, nc)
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
            for j, b, bad in zip(js.tolist(), child_b.tolist(), child_bad.tolist()):
                G = F + (j,)
                if not connected and not _can_connect(pi_of, G, r - 1, nc):
                    continue
                if cut(b):
                    pruned_min = min(pruned_min, b)
                    continue
                if bad:
                    stats["certified_infeasible"] += 1
                    continue
                key2 = -feas_slack(G) if not np.isfinite(b) else 0.0
                heapq.heappush(heap, (b, negdepth - 1, key2, next(tie), G, j + 1))

        nodes, solves = stats["nodes"], stats["solves"]
        extra = {"candidates": int(nc), "k": int(k), **stats}
        if best_A is None:
            if status == FEASIBLE:
                return finish(inst, ERROR, None, None, float("nan"), nodes, solves, t0, "bnb",
                              message=f"{message} before any configuration was found")
            return finish(inst, INFEASIBLE, None, None, float("nan"), nodes, solves, t0, "bnb",
                          message="every connected candidate within the budget is infeasible "
                                  f"(lambda_2 >= mu = {inst.mu:g} cannot be met)")
        # open subtrees: every support left has at most k additions, so each certificate gives
        # one bound for all of them, V_H - (sum of the k largest LAM_H); open nodes pushed
        # before the first certificate carry -inf otherwise (O(history x candidates), not
        # O(open nodes x history x candidates), which is too slow at n = 50, n_e = 3)
        open_min = min((h[0] for h in heap), default=float("inf"))
        if heap and len(V):
            glob = float(np.max(V - _subtree_sums(LAM, (), 0, k)))
            open_min = min(max(h[0], glob) for h in heap)
        bound_min = min(best_val, low_eval, pruned_min, open_min)
        return finish(inst, status, best_A, best_Pi, sign * bound_min, nodes, solves, t0, "bnb",
                      message=message, extra=extra)

    def _fallback(self, inst, Pi, sol):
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


def pi_of_pairs(prev, iu, ju, pairs):
    Pi = prev.copy()
    Pi[iu[pairs], ju[pairs]] = Pi[ju[pairs], iu[pairs]] = True
    return Pi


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


def _can_connect(pi_of, G: tuple, r: int, nc: int) -> bool:
    """Whether the subtree of G (which may still add r candidates after its last, G[-1]) can
    reach a connected graph (Theorem 1): its components must be joinable with r additions, and
    adding every later candidate must connect it."""
    return (_components(pi_of(G)) - 1 <= r
            and _components(pi_of(G + tuple(range(G[-1] + 1, nc)))) <= 1)


def _unreachable(inst: Instance, prev: np.ndarray, Pi_all: np.ndarray, k: int, t0: float) -> MISDPResult | None:
    """The INFEASIBLE result when no connected graph is within the budget (Theorem 1), else None:
    even with every candidate added the graph is disconnected, or joining its components needs
    more than k additions."""
    if _components(Pi_all) > 1 or _components(prev) - 1 > k:
        return finish(inst, INFEASIBLE, None, None, float("nan"), 0, 0, t0, "bnb",
                      message=f"no connected graph within {inst.n_e} edge changes of the "
                              f"previous one ({_components(prev)} components)")
    return None


class _Abort(Exception):
    def __init__(self, message, nodes, solves, t0):
        super().__init__(message)
        self.message, self.nodes, self.solves, self.t0 = message, nodes, solves, t0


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
