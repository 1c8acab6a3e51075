"""Fastest-mixing symmetric consensus weights for a given graph (Xiao and Boyd 2004).

    minimize    s
    subject to  -s I <= A - (1/n) 1 1^T <= s I          (||A - 11^T/n||_2 <= s)
                A = A^T,  A 1 = 1,  A_ij >= 0,  A_ij = 0 for (i, j) not an edge (i != j),
                A_ii >= eps

(S. Boyd, P. Diaconis, L. Xiao, "Fastest mixing Markov chain on a graph", SIAM Review 46(4),
2004, eq. (4); L. Xiao, S. Boyd, "Fast linear iterations for distributed averaging", Systems &
Control Letters 53, 2004.) The optimum s* is the second-largest eigenvalue magnitude lambda of
A: the per-round contraction factor of consensus.

Why nonnegative weights and a positive diagonal: both fusion rules need every round to be a
convex combination (covariance intersection stays consistent, Omega stays positive definite),
and the rest of the code requires diag(A) > 0 (:func:`common.maths.graphs.check_weights`). Xiao and
Boyd's FDLA variant with negative weights can mix faster but is not a valid consensus matrix here.

The answer is projected onto the graph's support with :func:`common.maths.graphs.clean_weights`
(exact zeros off the support, unit row sums). Metropolis weights are feasible, so the optimum is
never worse than them; if round-off makes the cleaned answer worse, the Metropolis weights are
returned instead (and the result says so).

cvxpy is imported here only (base station side): robots never compute these weights; they get
them in the scenario (``team.initial_weights``, filled by :func:`resolve_initial_weights` in the
launcher) or in a plan.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from common.maths import graphs

#: default lower bound on diag(A); small, so it only excludes a zero diagonal
DIAG_EPS = 1e-3


@dataclass(frozen=True)
class MixingResult:
    """Answer of :func:`fastest_mixing_weights`.

    Attributes
    ----------
    status : {"optimal", "metropolis", "trivial"}
        "metropolis" when the solver failed or its cleaned answer was not better than
        Metropolis (the weights are then Metropolis'); "trivial" for a single node. Every
        status carries valid weights.
    weights : (n, n) float array
        Symmetric, doubly stochastic, diag >= eps, supported on the graph.
    lam : float
        Second-largest eigenvalue magnitude of ``weights``.
    metropolis_lam : float
        The same for the Metropolis weights of the graph (for comparison).
    bound : float
        The SDP's optimal value s* (nan if the solver failed).
    solve_time : float
        Seconds.
    message : str
    """

    status: str
    weights: np.ndarray
    lam: float
    metropolis_lam: float
    bound: float = float("nan")
    solve_time: float = 0.0
    message: str = ""


def fastest_mixing_weights(adj: np.ndarray, eps: float = DIAG_EPS) -> MixingResult:
    """Fastest-mixing symmetric weights supported on ``adj`` (see the module docstring).

    Parameters
    ----------
    adj : (n, n) bool array
        Connected adjacency, symmetric, False diagonal.
    eps : float
        Lower bound on every diagonal weight.

    Returns
    -------
    MixingResult
    """
    t0 = time.perf_counter()
    adj = np.asarray(adj, dtype=bool)
    n = adj.shape[0]
    if not graphs.is_valid_adjacency(adj):
        raise ValueError("adjacency must be a symmetric boolean matrix with an empty diagonal")
    if not graphs.is_connected(adj):
        raise ValueError("the graph is not connected: no weights can mix")
    metro = graphs.metropolis_weights(adj)
    metro_lam = graphs.second_largest_eigenvalue(metro)
    if n <= 1:
        return MixingResult("trivial", metro, metro_lam, metro_lam, metro_lam, time.perf_counter() - t0)
    A = cp.Variable((n, n), symmetric=True)
    s = cp.Variable()
    J = np.ones((n, n)) / n
    off_edge = np.triu(~adj & ~np.eye(n, dtype=bool), 1)
    on_edge = np.triu(adj, 1)
    cons = [cp.sum(A, axis=1) == 1, cp.diag(A) >= eps,
            A - J << s * np.eye(n), A - J >> -s * np.eye(n)]  # ||A - J||_2 <= s (A - J symmetric)
    if on_edge.any():
        cons.append(A[np.nonzero(on_edge)] >= 0)
    if off_edge.any():
        cons.append(A[np.nonzero(off_edge)] == 0)
    prob = cp.Problem(cp.Minimize(s), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        return MixingResult("metropolis", metro, metro_lam, metro_lam, solve_time=time.perf_counter() - t0,
                            message=f"Clarabel failed ({exc}); Metropolis weights")
    if prob.status not in ("optimal", "optimal_inaccurate") or A.value is None:
        return MixingResult("metropolis", metro, metro_lam, metro_lam, solve_time=time.perf_counter() - t0,
                            message=f"solver status {prob.status}; Metropolis weights")
    W = graphs.clean_weights(np.array(A.value), adj)
    # clean_weights puts the row-sum defect on the diagonal; keep diag >= eps exactly
    lam = graphs.second_largest_eigenvalue(W)
    ok = not graphs.check_weights(W, adj) and np.min(np.diag(W)) >= eps - 1e-9
    if not ok or lam > metro_lam:
        return MixingResult("metropolis", metro, metro_lam, metro_lam, float(prob.value), time.perf_counter() - t0,
                            message=f"solver answer not better than Metropolis (lambda {lam:.6g} vs {metro_lam:.6g})")
    return MixingResult("optimal", W, lam, metro_lam, float(prob.value), time.perf_counter() - t0)


def weights_for(adj: np.ndarray, kind: str, eps: float = DIAG_EPS) -> np.ndarray:
    """Consensus weights of ``kind`` ("metropolis" or "fastest") for ``adj``, shape (n, n)."""
    if kind == "metropolis":
        return graphs.metropolis_weights(adj)
    if kind == "fastest":
        return fastest_mixing_weights(adj, eps).weights
    raise ValueError(f"unknown weights {kind!r}; use 'metropolis' or 'fastest'")


def resolve_initial_weights(scenario):
    """The scenario with ``team.initial_weights`` filled when ``team.weights = "fastest"``.

    Called by the launchers (in-memory runner, cluster) before any node starts, so every node,
    robots included, reads the same matrix from the scenario and no robot ever imports cvxpy.
    A scenario that needs nothing is returned unchanged.
    """
    from common.scenario.layout import initial_adjacency, needs_weights

    if not needs_weights(scenario):
        return scenario
    res = fastest_mixing_weights(initial_adjacency(scenario))
    return scenario.replace(team={"initial_weights": res.weights.tolist()})
