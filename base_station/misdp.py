"""ACCG and TCCG configuration generation as mixed-integer SDPs (Section IV-A of the paper).

Both problems choose a binary adjacency Pi (unit diagonal) and a consensus matrix A:

    A = A^T, A 1 = 1                                   (eqn:cons:unity sum), (eqn:cons:adj sym)
    A >= 0 (PSD), (1/n) 1 1^T + (1 - mu) I - A >= 0     (eqn:cons:connectivity), Theorem 1
    diag(Pi) = 1, Pi = Pi^T                            (eqn:cons:diag binary), (eqn:cons:binary sym)
    A_ii >= eps                                        (eqn:cons:adj diag), "> 0" made closed
    0 <= A_ij <= Pi_ij, i != j                         (eqn:cons:adj off diag min/max)
    ||Pi - Abar[f_p - 1]||_F^2 <= 2 n_e                (eqn:cons:topology near)

ACCG maximizes e_i^T A [Tr Omega_1(0), ..., Tr Omega_n(0)]^T = Tr(Omega_i(1))  (eqn: agent MISDP obj).
TCCG minimizes (1/n) Tr(Pbar) subject to [[Pbar, I], [I, Deltabar]] >= 0 with
Delta_j = sum_k A_jk Omega_k(0)   (eqn: team MISDP obj), (eqn:cons:compact version of consensus),
either as one big LMI (form "big") or as n small LMIs [[P_j, I], [I, Delta_j]] >= 0 (form "small");
by Lemma 1 and the Schur complement both equal (1/n) sum_j Tr(inv(Delta_j)) at the optimum.

This module holds the problem (:class:`Instance`, a view of the request), the objectives and the
constraint check, the cvxpy formulations (compiled once per problem shape with parameters), the
result type and the reference enumeration; it is over 400 lines because these are the one
statement of the MISDP that both leaves, the search and the tests' oracle share. The strategy is
:class:`base_station.strategies.MISDPStrategy`, the branch-and-bound :mod:`base_station.bnb`, its
leaf solvers :mod:`base_station.leaves` (by default the numpy barrier of
:mod:`base_station.laplacian`, with the cvxpy formulations here as its oracle in the tests).
cvxpy is imported here: the base station may import this module, robot processes must not.

The margin is a closed constraint. When mu sits exactly on a graph's best lambda_2 (e.g. a path
on n robots with mu = tan^2(pi / 2n)), that graph's one extremal weighting meets the LMI with
equality and the graph is FEASIBLE, for every solver alike: the cvxpy formulations and the
enumeration enforce the LMI as written (Clarabel needs no interior point), and the barrier leaf,
which does, proves infeasibility only for the margin mu - 1e-8 (``laplacian.MU_TOL``) and hands a
support whose best lambda_2 lies in [mu - 1e-8, mu + 1e-9) to the cvxpy fallback. The answer
meets the LMI within Clarabel's accuracy (~1e-9), far inside the checks' 1e-7 (:func:`violations`).
Graphs just below the margin are INFEASIBLE for all of them.

Inputs are checked before any solve (:func:`base_station.reconfig.validate_request`): Omega_j
finite, symmetric and positive definite for TCCG (so Delta_j >= eps Omega_j > 0 for every feasible
A), positive semidefinite for ACCG; a bad request is an ERROR naming the field.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from base_station.reconfig import ACCG, ERROR, FEASIBLE, INFEASIBLE, OPTIMAL, ReconfigRequest, ReconfigResult
from common.maths import graphs

_SOLVED = ("optimal", "optimal_inaccurate")
_INFEASIBLE = ("infeasible", "infeasible_inaccurate")


# ----------------------------------------------------------------------------------------------
# Problem data, objectives recomputed from A, feasibility check
# ----------------------------------------------------------------------------------------------


class Instance:
    """One configuration-generation problem: the MISDP ``kind`` posed by a request.

    A view of the :class:`ReconfigRequest` (kept as ``request``) with what the solvers read,
    derived here once: ``adjacency`` (bool copy, Abar[f_p - 1] without its unit diagonal),
    ``omega0`` (n, s, s) symmetrized (it is symmetric up to round-off), ``robot`` (the
    deteriorated robot i, used by ACCG only), ``n_e``, ``mu`` and ``eps`` as int and floats.
    """

    __slots__ = ("kind", "request", "adjacency", "omega0", "robot", "n_e", "mu", "eps")

    def __init__(self, kind: str, request: ReconfigRequest):
        om = np.asarray(request.omega0, float)
        self.kind, self.request = kind, request
        self.adjacency = np.array(request.adjacency, bool)
        self.omega0 = (om + om.transpose(0, 2, 1)) / 2
        self.robot, self.n_e = int(request.robot), int(request.n_e)
        self.mu, self.eps = float(request.mu), float(request.eps)

    @property
    def n(self) -> int:
        return self.adjacency.shape[0]

    @property
    def s(self) -> int:
        return self.omega0.shape[1]

    def minimize_sign(self) -> float:
        """+1 for TCCG (minimized), -1 for ACCG (maximized, searched as the minimum of -obj)."""
        return -1.0 if self.kind == ACCG else 1.0


def accg_objective(A: np.ndarray, omega0: np.ndarray, robot: int) -> float:
    """Tr(Omega_i(1)) = sum_j A_ij Tr(Omega_j(0))   (eqn: agent MISDP obj).

    A : (n, n), omega0 : (n, s, s).
    """
    return float(A[robot] @ np.trace(omega0, axis1=1, axis2=2))


def tccg_objective(A: np.ndarray, omega0: np.ndarray) -> float:
    """(1/n) sum_j Tr(P_j(1)), P_j(1) = inv(sum_k A_jk Omega_k(0))   (eqn: consnss omega updte), L = 1.

    A : (n, n), omega0 : (n, s, s). Returns inf when some Omega_j(1) is not positive definite.
    """
    delta = np.einsum("jk,kab->jab", A, omega0)
    try:
        return float(np.mean([np.trace(np.linalg.inv(d)) for d in delta]))
    except np.linalg.LinAlgError:
        return float("inf")


def objective(inst: Instance, A: np.ndarray) -> float:
    """The paper's objective of ``inst`` evaluated directly at A."""
    if inst.kind == ACCG:
        return accg_objective(A, inst.omega0, inst.robot)
    return tccg_objective(A, inst.omega0)


def violations(inst: Instance, A: np.ndarray, Pi: np.ndarray, tol: float = 1e-7) -> list[str]:
    """Constraints of Section IV violated by (A, Pi) beyond ``tol`` (empty when feasible).

    A : (n, n) float, Pi : (n, n) bool adjacency (False diagonal; the unit diagonal is implied).
    PSD conditions are checked by eigenvalues.
    """
    n = inst.n
    out = []
    if A.shape != (n, n) or Pi.shape != (n, n):
        return ["wrong shape"]
    if not graphs.is_valid_adjacency(Pi):
        out.append("Pi not a symmetric boolean adjacency with empty diagonal")
    if np.max(np.abs(A - A.T)) > tol:
        out.append("A not symmetric")
    if np.max(np.abs(A.sum(axis=1) - 1.0)) > tol:
        out.append("A 1 != 1")
    if np.min(np.diag(A)) < inst.eps - tol:
        out.append("diag(A) < eps")
    off = ~np.eye(n, dtype=bool)
    if np.any(A[off] < -tol):
        out.append("negative off-diagonal weight")
    if np.any(A[off & ~Pi] > tol):
        out.append("weight outside Pi")
    sym = (A + A.T) / 2
    if np.min(np.linalg.eigvalsh(sym)) < -tol:
        out.append("A not PSD")
    conn = np.ones((n, n)) / n + (1.0 - inst.mu) * np.eye(n) - sym
    if np.min(np.linalg.eigvalsh(conn)) < -tol:
        out.append("connectivity LMI violated")
    if graphs.edge_changes(inst.adjacency, Pi) > inst.n_e:
        out.append("edge budget exceeded")
    return out


# ----------------------------------------------------------------------------------------------
# Formulations
# ----------------------------------------------------------------------------------------------


@dataclass
class Solve:
    """Outcome of one SDP solve: status in {"optimal", "infeasible", "error"}, value (minimized
    sign convention), A, and the net multipliers of A_ij <= U_ij (upper triangle order)."""

    status: str
    value: float = float("inf")
    A: np.ndarray | None = None
    duals: np.ndarray | None = None
    message: str = ""


def _consensus_constraints(A, n, mu, eps, connectivity=True):
    """Constraints on A shared by every formulation (see the module docstring)."""
    cons = [
        cp.sum(A, axis=1) == 1,  # (eqn:cons:unity sum); A symmetric by declaration (eqn:cons:adj sym)
        A >> 0,  # A in S^n_+
        cp.diag(A) >= eps,  # (eqn:cons:adj diag)
    ]
    if connectivity:
        # (eqn:cons:connectivity), as a matrix inequality
        cons.append(np.ones((n, n)) / n + np.eye(n) - mu * np.eye(n) - A >> 0)
    return cons


def connectivity_margin(A: np.ndarray, mu: float) -> float:
    """Smallest eigenvalue of (1/n) 1 1^T + (1 - mu) I - A   (eqn:cons:connectivity); >= 0 when met."""
    n = A.shape[0]
    return float(np.linalg.eigvalsh(np.ones((n, n)) / n + (1.0 - mu) * np.eye(n) - (A + A.T) / 2)[0])


def _objective(kind, form, A, n, s, data):
    """cvxpy objective (always minimized) and its extra constraints.

    ``data`` is a parameter (or constant): for ACCG the (n, n) matrix e_i t^T with
    t_j = Tr(Omega_j(0)); for TCCG the (n, s*s) matrix whose row k is vec(Omega_k(0)).
    """
    if kind == ACCG:
        # -(e_i^T A t)   (eqn: agent MISDP obj), maximized
        return cp.Minimize(-cp.sum(cp.multiply(data, A))), []
    # Delta_j = sum_k A_jk Omega_k(0): row j of A @ data is vec(Delta_j)
    # (eqn:cons:compact version of consensus). Omega_k symmetric, so the reshape order is moot.
    D = A @ data
    deltas = [cp.reshape(D[j, :], (s, s), order="C") for j in range(n)]
    I = np.eye(s)
    if form == "small":
        # n LMIs [[P_j, I], [I, Delta_j]] >= 0, objective (1/n) sum Tr(P_j)   (eqn: team MISDP obj)
        Ps = [cp.Variable((s, s), symmetric=True) for _ in range(n)]
        cons = [cp.bmat([[Ps[j], I], [I, deltas[j]]]) >> 0 for j in range(n)]
        return cp.Minimize(cp.sum(cp.hstack([cp.trace(P) for P in Ps])) / n), cons
    if form == "big":
        # one LMI [[Pbar, I], [I, Deltabar]] >= 0, Deltabar = blkdiag(Delta_j)   (eqn: team MISDP obj)
        Pbar = cp.Variable((n * s, n * s), symmetric=True)
        Z = np.zeros((s, s))
        dbar = cp.bmat([[deltas[j] if j == k else Z for k in range(n)] for j in range(n)])
        Ibig = np.eye(n * s)
        return cp.Minimize(cp.trace(Pbar) / n), [cp.bmat([[Pbar, Ibig], [Ibig, dbar]]) >> 0]
    raise ValueError(f"unknown TCCG form {form!r}; use 'small' or 'big'")


def objective_data(inst: Instance) -> np.ndarray:
    """The objective data of :func:`_objective` for ``inst``."""
    n, s = inst.n, inst.s
    if inst.kind == ACCG:
        data = np.zeros((n, n))
        data[inst.robot] = np.trace(inst.omega0, axis1=1, axis2=2)
        return data
    return inst.omega0.reshape(n, s * s)


class Formulation:
    """The SDP over A for one problem shape, compiled once and re-solved with parameters.

    ``relaxed=False``: the fixed-support problem, A_ij <= U_ij off the diagonal, where U is a
    parameter (U = Pi gives the SDP for a fixed Pi; its multipliers bound what adding an edge can
    gain, see :mod:`base_station.bnb`).
    ``relaxed=True``: the continuous relaxation of the MISDP, Pi_ij in [lo_ij, hi_ij] with
    parameter bounds (0 <= lo <= hi <= 1), 0 <= A_ij <= Pi_ij, and the edge budget.

    Parameters
    ----------
    n, s : int
        Team size and state dimension.
    kind : {"accg", "tccg"}
    form : {"small", "big"}
        TCCG LMI form (ignored for ACCG).
    relaxed : bool
    connectivity : bool
        Include the connectivity LMI. Without it the SDP is a relaxation (a valid bound); a
        caller that drops it must check :func:`connectivity_margin` of the answer and re-solve
        with it when violated (lazy constraint: one dense n x n cone fewer on most solves).
    """

    def __init__(self, n: int, s: int, kind: str, form: str = "small", relaxed: bool = False,
                 connectivity: bool = True):
        self.n, self.s, self.kind, self.form, self.relaxed = n, s, kind, form, relaxed
        self.connectivity = connectivity
        self.iu, self.ju = np.triu_indices(n, 1)
        m = len(self.iu)
        A = cp.Variable((n, n), symmetric=True)
        self.A = A
        self.mu = cp.Parameter(nonneg=True, value=1e-3)
        self.eps = cp.Parameter(nonneg=True, value=1e-3)
        self.data = cp.Parameter((n, n) if kind == ACCG else (n, s * s))
        a = A[self.iu, self.ju]
        cons = _consensus_constraints(A, n, self.mu, self.eps, connectivity)
        self.lower = a >= 0  # (eqn:cons:adj off diag min)
        cons.append(self.lower)
        if relaxed:
            self.Pi = cp.Variable(m)
            self.lo = cp.Parameter(m, nonneg=True)
            self.hi = cp.Parameter(m, nonneg=True)
            # |Pi_p - Abar_p| = sgn_p Pi_p + Abar_p on binaries with sgn_p = 1 - 2 Abar_p, so
            # ||Pi - Abar||_F^2 <= 2 n_e  <=>  sgn . Pi <= n_e - sum(Abar_p)   (eqn:cons:topology near).
            # On [0, 1] this linear form is tighter than the squared one and still exact on binaries.
            self.sgn = cp.Parameter(m)
            self.rhs = cp.Parameter()
            cons += [a <= self.Pi,  # (eqn:cons:adj off diag max)
                     self.Pi >= self.lo, self.Pi <= self.hi, self.sgn @ self.Pi <= self.rhs]
            self.upper = None
        else:
            self.U = cp.Parameter(m, nonneg=True)
            self.upper = a <= self.U  # (eqn:cons:adj off diag max) with Pi fixed to U
            cons.append(self.upper)
        obj, extra = _objective(kind, form, A, n, s, self.data)
        self.problem = cp.Problem(obj, cons + extra)

    def set_instance(self, inst: Instance) -> None:
        self.mu.value = inst.mu
        self.eps.value = inst.eps
        self.data.value = objective_data(inst)
        if self.relaxed:
            prev = inst.adjacency[self.iu, self.ju].astype(float)
            self.sgn.value = 1.0 - 2.0 * prev
            self.rhs.value = float(inst.n_e - prev.sum())

    def solve_support(self, U: np.ndarray) -> Solve:
        """Solve with A_ij <= U_ij (upper-triangle vector of length n(n-1)/2)."""
        self.U.value = np.asarray(U, float)
        return self._solve(duals=True)

    def solve_relaxed(self, lo: np.ndarray, hi: np.ndarray) -> Solve:
        """Solve the relaxation with lo <= Pi <= hi (upper-triangle vectors)."""
        self.lo.value = np.asarray(lo, float)
        self.hi.value = np.asarray(hi, float)
        return self._solve(duals=False)

    def _solve(self, duals: bool) -> Solve:
        try:
            self.problem.solve(solver=cp.CLARABEL)
        except cp.error.SolverError as exc:
            return Solve("error", message=f"Clarabel failed: {exc}")
        status = self.problem.status
        if status in _INFEASIBLE:
            return Solve("infeasible", message=status)
        if status not in _SOLVED or self.A.value is None:
            return Solve("error", message=f"solver status {status}")
        lam = None
        if duals and self.upper is not None and self.upper.dual_value is not None:
            # With A_e = 0 both 0 <= A_e and A_e <= U_e are active and an interior-point method
            # splits the multiplier between them; (lam_up - lam_low, 0) is dual feasible too and
            # gives the tightest bound on raising U_e.
            up = np.asarray(self.upper.dual_value, float).reshape(-1)
            low = np.asarray(self.lower.dual_value, float).reshape(-1)
            lam = np.maximum(up - low, 0.0)
        return Solve("optimal", float(self.problem.value), np.array(self.A.value), lam)


def solve_fixed_fresh(inst: Instance, Pi: np.ndarray, form: str = "small") -> Solve:
    """The SDP over A for a fixed Pi, built from scratch with A supported on Pi (naive method).

    Pi : (n, n) bool adjacency. One new cvxpy problem per call: this is the reference leaf and
    the baseline of the benchmark, independent of :class:`Formulation`.
    """
    n, s = inst.n, inst.s
    A = cp.Variable((n, n), symmetric=True)
    off = ~np.eye(n, dtype=bool)
    cons = _consensus_constraints(A, n, inst.mu, inst.eps)
    i, j = np.nonzero(np.triu(off & Pi, 1))
    zi, zj = np.nonzero(np.triu(off & ~Pi, 1))
    if len(i):
        cons.append(A[i, j] >= 0)
    if len(zi):
        cons.append(A[zi, zj] == 0)
    obj, extra = _objective(inst.kind, form, A, n, s, objective_data(inst))
    prob = cp.Problem(obj, cons + extra)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        return Solve("error", message=f"Clarabel failed: {exc}")
    if prob.status in _INFEASIBLE:
        return Solve("infeasible", message=prob.status)
    if prob.status not in _SOLVED or A.value is None:
        return Solve("error", message=f"solver status {prob.status}")
    return Solve("optimal", float(prob.value), np.array(A.value))


# ----------------------------------------------------------------------------------------------
# Result
# ----------------------------------------------------------------------------------------------


@dataclass
class MISDPResult:
    """Answer of an exact solver.

    Attributes
    ----------
    status : str
        OPTIMAL (proven), FEASIBLE (limit hit; see gap), INFEASIBLE (no connected Pi within the
        budget) or ERROR (solver failure or no configuration found before a limit; see message).
    objective : float
        The paper's objective (Tr(Omega_i(1)) for ACCG, mean Tr(P_j(1)) for TCCG) recomputed
        from the returned A.
    bound : float
        Best proven bound on the optimum (upper for ACCG, lower for TCCG).
    gap : float
        |objective - bound| / max(|objective|, 1e-12).
    nodes, solves : int
        Search nodes evaluated and SDPs solved.
    solve_time : float
        Seconds (perf_counter).
    A : (n, n) float array or None
    Pi : (n, n) bool array or None
        Adjacency with False diagonal.
    """

    status: str
    objective: float = float("nan")
    bound: float = float("nan")
    gap: float = float("nan")
    nodes: int = 0
    solves: int = 0
    solve_time: float = 0.0
    A: np.ndarray | None = None
    Pi: np.ndarray | None = None
    message: str = ""
    method: str = ""
    extra: dict = field(default_factory=dict)

    def to_reconfig(self, strategy: str, previous: np.ndarray) -> ReconfigResult:
        """The :class:`ReconfigResult` of the base station (Pi in adjacency, A in weights)."""
        usable = self.status in (OPTIMAL, FEASIBLE)
        added = removed = []
        if usable:
            added = graphs.edges(self.Pi & ~previous)
            removed = graphs.edges(previous & ~self.Pi)
        msg = self.message or f"added {added}, removed {removed}"
        return ReconfigResult(self.status, strategy,
                              adjacency=self.Pi.copy() if usable else None,
                              weights=self.A.copy() if usable else None,
                              objective=self.objective, bound=self.bound, gap=self.gap,
                              nodes=self.nodes, solve_time=self.solve_time, message=msg,
                              extra={"added": added, "removed": removed, "solves": self.solves,
                                     "method": self.method, **self.extra})


def gap_of(objective_value: float, bound: float) -> float:
    if not np.isfinite(objective_value) or not np.isfinite(bound):
        return float("inf")
    return abs(objective_value - bound) / max(abs(objective_value), 1e-12)


def finish(inst: Instance, status: str, A, Pi, bound: float, nodes: int, solves: int, t0: float,
           method: str, message: str = "", extra: dict | None = None) -> MISDPResult:
    """Build a result from a solver's A and Pi, recomputing the objective from the cleaned A."""
    if A is None:
        return MISDPResult(status, bound=bound, nodes=nodes, solves=solves,
                           solve_time=time.perf_counter() - t0, message=message, method=method,
                           extra=extra or {})
    W = graphs.clean_weights(A, Pi)
    val = objective(inst, W)
    if status == OPTIMAL:
        bound = val if not np.isfinite(bound) else bound
    return MISDPResult(status, val, bound, gap_of(val, bound), nodes, solves,
                       time.perf_counter() - t0, W, Pi.copy(), message, method, extra or {})


# ----------------------------------------------------------------------------------------------
# Reference: enumeration over every Pi within the budget
# ----------------------------------------------------------------------------------------------


def candidate_adjacencies(adjacency: np.ndarray, n_e: int):
    """Every adjacency within ``n_e`` edge toggles of ``adjacency`` (including no change)."""
    n = adjacency.shape[0]
    pairs = list(zip(*np.triu_indices(n, 1)))
    for r in range(0, min(n_e, len(pairs)) + 1):
        for toggles in itertools.combinations(pairs, r):
            Pi = adjacency.copy()
            for i, j in toggles:
                Pi[i, j] = Pi[j, i] = not Pi[i, j]
            yield Pi


def enumerate_solve(inst: Instance, form: str = "small", fresh: bool = True,
                    formulation: Formulation | None = None, time_limit: float = float("inf"),
                    tol: float = 1e-7) -> MISDPResult:
    """Brute force: one SDP per Pi within the budget (additions and removals), keep the best.

    Disconnected Pi are skipped without a solve: by Theorem 1 the connectivity LMI has no
    solution for them. ``fresh=True`` builds a new cvxpy problem per Pi (the naive method);
    otherwise the compiled :class:`Formulation` is re-solved with U = Pi.
    Ties are kept on the earliest candidate (fewest changes first).
    """
    t0 = time.perf_counter()
    sign = inst.minimize_sign()
    if not fresh and formulation is None:
        formulation = Formulation(inst.n, inst.s, inst.kind, form)
    if formulation is not None:
        formulation.set_instance(inst)
    iu, ju = np.triu_indices(inst.n, 1)
    best = (float("inf"), None, None)
    solves = 0
    for Pi in candidate_adjacencies(np.asarray(inst.adjacency, bool), inst.n_e):
        if time.perf_counter() - t0 > time_limit:
            return finish(inst, ERROR if best[1] is None else FEASIBLE, best[1], best[2],
                          float("nan"), solves, solves, t0, "enumerate",
                          message="time limit hit during enumeration")
        if not graphs.is_connected(Pi):
            continue
        sol = solve_fixed_fresh(inst, Pi, form) if fresh else formulation.solve_support(Pi[iu, ju])
        solves += 1
        if sol.status == "error":
            return finish(inst, ERROR, None, None, float("nan"), solves, solves, t0, "enumerate",
                          message=sol.message)
        if sol.status == "optimal":
            val = sign * objective(inst, graphs.clean_weights(sol.A, Pi))
            if val < best[0] - tol * max(1.0, abs(best[0]) if np.isfinite(best[0]) else 1.0):
                best = (val, sol.A, Pi)
    if best[1] is None:
        return finish(inst, INFEASIBLE, None, None, float("nan"), solves, solves, t0, "enumerate",
                      message=f"no connected graph within {inst.n_e} edge changes")
    return finish(inst, OPTIMAL, best[1], best[2], float("nan"), solves, solves, t0, "enumerate")
