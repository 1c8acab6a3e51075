"""A reconfiguration request, a strategy's answer, and the checks every strategy runs first.

The one description of Problem 1's input (configuration generation at a deterioration event):
the greedy rule reads it directly, the MISDPs through :class:`base_station.misdp.Instance`, a view
of it. :func:`validate_request` answers ERROR with a message naming each bad field instead of
solving: a solver fed an indefinite Omega or an asymmetric graph would otherwise return a
confident wrong answer. Pure: no transport, no clock, no cvxpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ACCG = "accg"  # agent-centric MISDP (Section IV-A)
TCCG = "tccg"  # team-centric MISDP

# Result statuses. Every strategy returns one of these, never a raw solver status.
OPTIMAL = "optimal"  # proven optimal (exact solvers) or the rule's unique answer (greedy)
FEASIBLE = "feasible"  # a valid configuration, optimality not proven (limits hit); see gap
UNCHANGED = "unchanged"  # nothing to change (e.g. greedy with the robot already linked to all)
INFEASIBLE = "infeasible"  # no connected configuration within the edge budget
ERROR = "error"  # the solver failed; the message says why
USABLE = (OPTIMAL, FEASIBLE)
STATUSES = (OPTIMAL, FEASIBLE, UNCHANGED, INFEASIBLE, ERROR)

# Tolerances of validate_request, relative to the largest |entry| or eigenvalue of each Omega_j.
_SYM_RTOL = 1e-8  # |Omega - Omega^T| (round-off of an information update is ~1e-16)
_PSD_RTOL = 1e-10  # smallest eigenvalue >= -_PSD_RTOL * largest
_PD_RTOL = 1e-12  # TCCG: smallest eigenvalue > _PD_RTOL * largest (inv(Delta_i) must exist)


@dataclass(frozen=True)
class ReconfigRequest:
    """Everything a strategy may use, taken at the deterioration event f_p.

    Attributes
    ----------
    robot : int
        Label of the robot whose Tr(R) increased at f_p.
    epoch : int
        f_p.
    adjacency : (n, n) bool array
        Unweighted adjacency of C[f_p - 1], symmetric, False on the diagonal.
    weights : (n, n) float array
        Consensus weights of C[f_p - 1].
    omega0 : (n, s, s) float array
        Omega_j(0) of every robot at f_p (after its local update, before consensus).
    trace_P_prev : (n,) float array
        Tr(P_j) of every robot at f_p - 1 (after consensus).
    n_e : int
        Edge budget: at most n_e edges added or removed.
    mu, eps : float
        Connectivity margin of (1/n)11^T + (1 - mu) I >= A, and lower bound on diag(A).

    Choosing mu: the connectivity LMI is lambda_2(L) >= mu with lambda_max(L) <= 1 (A = I - L
    PSD), and a path on n nodes reaches at most lambda_2 = tan^2(pi / 2n) ~ (pi / 2n)^2 under
    that cap (9.9e-4 at n = 50). The default mu = 1e-3 (the paper only says mu << 1) is kept:
    up to n = 49 every supergraph of the initial line graph is feasible; from n = 50 on the line
    graph itself violates the margin and only additions that shorten the graph enough are
    feasible (for larger n and small n_e the instance may be INFEASIBLE, which the solvers
    report). A caller that wants every connected supergraph of the line graph to stay feasible
    can pass mu <= tan^2(pi / 2n).
    """

    robot: int
    epoch: int
    adjacency: np.ndarray
    weights: np.ndarray
    omega0: np.ndarray
    trace_P_prev: np.ndarray
    n_e: int = 1
    mu: float = 1e-3
    eps: float = 1e-3

    @property
    def n(self) -> int:
        return self.adjacency.shape[0]


@dataclass
class ReconfigResult:
    """A strategy's answer. ``adjacency`` ((n, n) bool) and ``weights`` ((n, n) float) are set when
    ``status`` is usable; the base station checks them before it sends a plan (shape, a symmetric
    graph without self-loops, weights doubly stochastic on it, connected, at most n_e edges
    changed) and makes a configuration that fails an ``error`` event naming why; likewise an
    answer whose status is not one of :data:`STATUSES`, whose ``objective`` or ``solve_time`` is
    not a number or whose ``message`` is not a str."""

    status: str
    strategy: str
    adjacency: np.ndarray | None = None
    weights: np.ndarray | None = None
    objective: float = float("nan")
    bound: float = float("nan")
    gap: float = float("nan")
    nodes: int = 0
    solve_time: float = 0.0
    message: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        return self.status in USABLE


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _numeric_array(x, name: str, problems: list[str]) -> np.ndarray | None:
    """``x`` as a float array, or None with a problem when it is ragged or not numeric."""
    try:
        arr = np.asarray(x)
    except (ValueError, TypeError):
        problems.append(f"{name}: not a rectangular array")
        return None
    if arr.dtype == bool:
        return arr.astype(float)
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        problems.append(f"{name}: not numeric (dtype {arr.dtype})")
        return None
    return arr.astype(float)


def validate_request(req: ReconfigRequest, positive_definite: bool = False) -> list[str]:
    """Problems of ``req`` as "field: reason" lines (empty when it is valid).

    Checked: adjacency (n, n) with n >= 2, entries 0/1 (bool), symmetric, no self-loops; weights
    (n, n) finite; omega0 (n, s, s) finite, each Omega_j symmetric and positive semidefinite, and
    positive definite when ``positive_definite`` (TCCG, see below); trace_P_prev (n,) finite;
    robot an integer in [0, n); n_e an integer >= 0; 0 <= mu < 1; 0 < eps <= 1.

    TCCG needs every Omega_j positive definite: then for every feasible A (A_jj >= eps > 0,
    A_jk >= 0) Delta_j = sum_k A_jk Omega_k(0) >= eps Omega_j(0) > 0, so every P_j(1) =
    inv(Delta_j) exists and the objective is finite and smooth on the whole feasible set. A
    singular Omega_j leaves Delta_j singular wherever robot j's neighbours do not cover its null
    space, and the objective +inf there. ACCG only uses the traces and needs PSD only; greedy
    does not use Omega but is held to the same request (PSD).

    Cost: one batched eigvalsh of n small matrices, negligible next to a solve.
    """
    problems: list[str] = []
    n = None
    adj = _numeric_array(req.adjacency, "adjacency", problems)
    if adj is not None:
        if adj.ndim != 2 or adj.shape[0] != adj.shape[1]:
            problems.append(f"adjacency: shape {adj.shape} is not square (n, n)")
        elif adj.shape[0] < 2:
            problems.append(f"adjacency: a team of {adj.shape[0]} robots; need at least 2")
        else:
            n = adj.shape[0]
            if not np.all((adj == 0) | (adj == 1)):
                problems.append("adjacency: entries other than 0/1 (not boolean)")
            elif not np.array_equal(adj, adj.T):
                bad = [(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(adj != adj.T, 1)))]
                problems.append(f"adjacency: not symmetric at {bad[:5]}")
            if np.any(np.diag(adj) != 0):
                problems.append(f"adjacency: self-loops at robots {np.flatnonzero(np.diag(adj)).tolist()}")

    if n is not None:
        w = _numeric_array(req.weights, "weights", problems)
        if w is not None and w.shape != (n, n):
            problems.append(f"weights: shape {w.shape}, expected ({n}, {n})")
        elif w is not None and not np.all(np.isfinite(w)):
            problems.append("weights: not finite")

        om = _numeric_array(req.omega0, "omega0", problems)
        if om is not None:
            if om.ndim != 3 or om.shape[0] != n or om.shape[1] != om.shape[2] or om.shape[1] < 1:
                problems.append(f"omega0: shape {om.shape}, expected one (s, s) Omega per robot: ({n}, s, s)")
            elif not np.all(np.isfinite(om)):
                bad = np.flatnonzero(~np.isfinite(om).all(axis=(1, 2))).tolist()
                problems.append(f"omega0: not finite for robots {bad}")
            else:
                scale = np.max(np.abs(om), axis=(1, 2))
                asym = np.max(np.abs(om - om.transpose(0, 2, 1)), axis=(1, 2))
                bad = np.flatnonzero(asym > _SYM_RTOL * np.maximum(scale, 1e-300)).tolist()
                if bad:
                    problems.append(f"omega0: not symmetric for robots {bad}")
                else:
                    lam = np.linalg.eigvalsh((om + om.transpose(0, 2, 1)) / 2)
                    top = np.max(np.abs(lam), axis=1)
                    if positive_definite:
                        bad = np.flatnonzero(~(lam[:, 0] > _PD_RTOL * top)).tolist()
                        what = "positive definite"
                    else:
                        bad = np.flatnonzero(lam[:, 0] < -_PSD_RTOL * top).tolist()
                        what = "positive semidefinite"
                    if bad:
                        problems.append(f"omega0: not {what} for robots {bad} (smallest eigenvalues "
                                        f"{', '.join(f'{lam[j, 0]:.3g}' for j in bad[:5])})")

        tr = _numeric_array(req.trace_P_prev, "trace_P_prev", problems)
        if tr is not None and tr.shape != (n,):
            problems.append(f"trace_P_prev: shape {tr.shape}, expected ({n},)")
        elif tr is not None and not np.all(np.isfinite(tr)):
            problems.append("trace_P_prev: not finite")

        if not _is_int(req.robot):
            problems.append(f"robot: {req.robot!r} is not an integer")
        elif not 0 <= req.robot < n:
            problems.append(f"robot: {req.robot} is out of range [0, {n})")

    if not _is_int(req.n_e):
        problems.append(f"n_e: {req.n_e!r} is not an integer")
    elif req.n_e < 0:
        problems.append(f"n_e: {req.n_e} is negative")
    if not _is_real(req.mu) or not np.isfinite(req.mu) or not 0.0 <= req.mu < 1.0:
        problems.append(f"mu: {req.mu!r} is not in [0, 1)")
    if not _is_real(req.eps) or not np.isfinite(req.eps) or not 0.0 < req.eps <= 1.0:
        problems.append(f"eps: {req.eps!r} is not in (0, 1]")
    return problems


def invalid_result(strategy: str, problems: list[str]) -> ReconfigResult:
    """The ERROR answer to a request with ``problems`` (from :func:`validate_request`)."""
    return ReconfigResult(ERROR, strategy, message="invalid request: " + "; ".join(problems))

