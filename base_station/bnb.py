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
every k-subset appears once. What is solved at a node, and how it bounds the node's subtree, is
the leaf's (:mod:`base_station.leaves`): the numpy barrier of :mod:`base_station.laplacian`
(``leaf="barrier"``, default for the small TCCG form and ACCG), whose certificates replace
point 3, or cvxpy + Clarabel (``leaf="cvxpy"``, default for tccg_form="big").
"""

from __future__ import annotations

import heapq
import itertools
import time

import numpy as np

from base_station.leaves import BarrierLeaf, CvxpyLeaf, LeafError
from base_station.misdp import ERROR, FEASIBLE, INFEASIBLE, OPTIMAL, Formulation, Instance, MISDPResult, finish
from common.maths import graphs


class BranchAndBound:
    """Exact solver; keeps compiled formulations per problem shape.

    Parameters
    ----------
    tccg_form : {"small", "big"}
        TCCG LMI form used by every SDP.
    leaf : {None, "barrier", "cvxpy"}
        Leaf solver (:mod:`base_station.leaves`); None: barrier for the small form, else cvxpy.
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
        leaf = BarrierLeaf() if self.leaf == "barrier" else CvxpyLeaf(self.formulation)
        with leaf.session():
            return _Search(inst, leaf, rel_tol).run(time_limit, node_limit)


class _Tree:
    """The candidate additions of an instance: pair indices (upper-triangle order) not in the
    previous graph, and k = min(n_e, #candidates) of them per complete node."""

    def __init__(self, inst: Instance):
        self.prev = np.asarray(inst.adjacency, bool)
        self.iu, self.ju = np.triu_indices(inst.n, 1)
        self.in_prev = self.prev[self.iu, self.ju]
        self.cand = np.flatnonzero(~self.in_prev)
        self.nc = len(self.cand)
        self.k = min(inst.n_e, self.nc)

    def pi_of(self, F) -> np.ndarray:
        """The adjacency of node F: the previous graph plus candidates F."""
        pairs = self.cand[list(F)]
        Pi = self.prev.copy()
        Pi[self.iu[pairs], self.ju[pairs]] = Pi[self.ju[pairs], self.iu[pairs]] = True
        return Pi

    def can_connect(self, G: tuple, r: int) -> bool:
        """Whether the subtree of G (which may still add r candidates after its last, G[-1]) can
        reach a connected graph (Theorem 1): its components must be joinable with r additions,
        and adding every later candidate must connect it."""
        return (len(graphs.components(self.pi_of(G))) - 1 <= r
                and len(graphs.components(self.pi_of(G + tuple(range(G[-1] + 1, self.nc))))) <= 1)


class _Search:
    """One best-first search; also the incumbent the leaves see (``val``, ``cut``, ``prune``,
    ``tol``, ``offer``)."""

    def __init__(self, inst: Instance, leaf, rel_tol: float):
        self.inst, self.leaf, self.rel_tol = inst, leaf, rel_tol
        self.val, self.A, self.Pi = float("inf"), None, None
        self.pruned_min = float("inf")
        self.nodes = 0

    def tol(self, v: float) -> float:
        return self.rel_tol * max(1.0, abs(v))

    def cut(self, b: float) -> bool:
        return np.isfinite(self.val) and b >= self.val - self.tol(self.val)

    def prune(self, b: float) -> None:
        self.pruned_min = min(self.pruned_min, b)

    def offer(self, val: float, A: np.ndarray, Pi: np.ndarray, improve: float) -> None:
        """A configuration of value ``val`` becomes the incumbent when it improves by more than
        ``improve`` times the tolerance."""
        if val < self.val - self.tol(val) * improve:
            self.val, self.A, self.Pi = val, A, Pi

    def run(self, time_limit: float, node_limit: int) -> MISDPResult:
        inst, leaf = self.inst, self.leaf
        t0 = time.perf_counter()
        tree = _Tree(inst)
        unreachable = _unreachable(inst, tree, t0)
        if unreachable is not None:
            return unreachable
        leaf.begin(inst, tree)
        try:
            status, message, heap = self._loop(tree, t0, time_limit, node_limit)
        except LeafError as exc:
            return finish(inst, ERROR, None, None, float("nan"), self.nodes, leaf.solves, t0, "bnb",
                          message=str(exc))
        extra = leaf.extra(self.nodes)
        if self.A is None:
            if status == FEASIBLE:
                return finish(inst, ERROR, None, None, float("nan"), self.nodes, leaf.solves, t0, "bnb",
                              message=f"{message} before any configuration was found")
            return finish(inst, INFEASIBLE, None, None, float("nan"), self.nodes, leaf.solves, t0, "bnb",
                          message=leaf.infeasible_message())
        open_min = min((h[0] for h in heap), default=float("inf"))
        floor = leaf.open_floor() if heap else None
        if floor is not None:
            open_min = min(max(h[0], floor) for h in heap)
        bound_min = min(self.val, leaf.low, self.pruned_min, open_min)
        return finish(inst, status, self.A, self.Pi, inst.minimize_sign() * bound_min, self.nodes,
                      leaf.solves, t0, "bnb", message=message, extra=extra)

    def _loop(self, tree: _Tree, t0: float, time_limit: float, node_limit: int):
        """Best-first over the nodes; returns (status, message, open heap)."""
        leaf, k, nc = self.leaf, tree.k, tree.nc
        tie = itertools.count()
        heap = [(-float("inf"), 0, 0.0, next(tie), (), 0)]  # (bound, -depth, key, tie, F, start)
        while heap:
            if self.cut(heap[0][0]):  # best-first: everything left is pruned
                self.prune(heap[0][0])
                return OPTIMAL, "", []
            bound, negdepth, key, _, F, start = heapq.heappop(heap)
            r = k - len(F)
            bound = max(bound, leaf.bound(F, start, r))
            if self.cut(bound):
                self.prune(bound)
                continue
            if leaf.excluded(F, start, r):
                continue
            if self.nodes >= node_limit or time.perf_counter() - t0 > time_limit:
                heapq.heappush(heap, (bound, negdepth, key, next(tie), F, start))
                return FEASIBLE, "node limit reached" if self.nodes >= node_limit else "time limit reached", heap
            self.nodes += 1
            Pi = tree.pi_of(F)
            connected = graphs.is_connected(Pi)
            node = leaf.visit(F, start, Pi, connected, bound, self)
            last = nc - r if leaf.complete_only else nc - 1  # cvxpy: child j leaves r - 1 after it
            if r == 0 or start > last:
                continue
            js = np.arange(start, last + 1)
            children = leaf.child_bounds(node, F, start, r, js, bound)
            if children is None:
                continue
            for j, b, bad in zip(js.tolist(), children[0].tolist(), children[1].tolist()):
                G = F + (j,)
                dead = not connected and not tree.can_connect(G, r - 1)
                if self.cut(b):
                    if leaf.prune_dead or not dead:
                        self.prune(b)
                    continue
                if dead:
                    continue
                if bad:
                    leaf.exclude()
                    continue
                heapq.heappush(heap, (b, negdepth - 1, leaf.key(G, b), next(tie), G, j + 1))
        return OPTIMAL, "", heap


def _unreachable(inst: Instance, tree: _Tree, t0: float) -> MISDPResult | None:
    """The INFEASIBLE result when no connected graph is within the budget (Theorem 1), else None:
    even with every candidate added the graph is disconnected, or joining its components needs
    more than k additions."""
    parts = len(graphs.components(tree.prev))
    if len(graphs.components(tree.pi_of(range(tree.nc)))) > 1 or parts - 1 > tree.k:
        return finish(inst, INFEASIBLE, None, None, float("nan"), 0, 0, t0, "bnb",
                      message=f"no connected graph within {inst.n_e} edge changes of the "
                              f"previous one ({parts} components)")
    return None
