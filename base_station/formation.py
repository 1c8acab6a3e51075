"""Formation synthesis (Problem 2 of the paper, Section IV.B): the problem, its objective,
its constraints and the annealing energy.

Given the communication graph chosen by configuration generation, place every tracker in 3D so
that the team's sensing discs cover as much as possible, subject to

* eq. (con-collision): linked pairs satisfy d_s <= ||X_i - X_j|| <= d_mc,
* eq. (con-nonneighbor): every pair satisfies d_s <= ||X_i - X_j||,
* eq. (con-box): B_min <= X_i <= B_max elementwise,
* eq. (dist2target): every tracker that saw the target at f_p keeps it within its d_sen.

The objective is eq. (obj-coverage) with the overlap term counted only where two discs overlap:

    C(X) = pi * sum_i ( d_sen_i^2 - sum_{j != i} max(0, 2 d_sen_i - ||X_i - X_j||)^2 / 2 ).

Beyond the paper (as in the authors' journal version) two optional terms, both off by default:

* ``w_centroid``: keep the formation's centroid near the target estimate. It is *horizontal*
  (x, y only): the trackers fly above or around the target, and the height of the formation is
  left to the box and to eq. (dist2target); pulling the centroid onto the target's height would
  fight the box in the usual "robots above the target" setting.
* ``w_motion``: keep the movement from the current positions small (sum of squared displacements).

:func:`energy` writes the annealing energy out in full, O(n^2): it is the reference the O(n)
move kernel of the solver (:mod:`base_station.annealing`) is tested against. Pure: no transport,
no clock, no random draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

FEASIBLE = "feasible"
INFEASIBLE = "infeasible"

#: Above this exponent the penalty continues linearly (value and slope of exp at the joint), so a
#: large violation at hardness 1e3 neither overflows nor loses its pull back to feasibility.
Z_CAP = 30.0


# --------------------------------------------------------------------------------------------
# Problem and result types
# --------------------------------------------------------------------------------------------


def _vec3(name: str, v) -> np.ndarray:
    a = np.array(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a}")
    return a


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class FormationProblem:
    """One instance of Problem 2 (formation synthesis), eqs. (obj-coverage)-(dist2target).

    Attributes
    ----------
    adjacency : (n, n) bool array
        Graph E of the new configuration C[f_p]: symmetric, False diagonal.
    d_s : float
        Safety distance: every pair at least d_s apart (eqs. con-collision, con-nonneighbor).
    d_mc : float
        Maximum communication distance: linked pairs at most d_mc apart (eq. con-collision).
    d_sen : (n,) float array
        Sensing radius of every tracker (a scalar is broadcast).
    box_min, box_max : (3,) float arrays
        The bounding box of eq. (con-box), box_min <= box_max elementwise (a flat box, with
        box_min == box_max in some axis, is allowed).
    target : (3,) float array
        The target's position (the base station's estimate at f_p).
    must_see : (n,) bool array
        V_{f_p}: trackers that saw the target at f_p, which must keep it within d_sen
        (eq. dist2target). A scalar is broadcast.
    current : (n, 3) float array or None
        Current positions: the first annealing attempt starts there, and ``w_motion`` measures
        displacement from them. None (e.g. before the first formation) disables both.
    w_centroid : float
        Weight of ||centroid_xy(X) - target_xy||^2 / L^2 (beyond the paper), >= 0.
    w_motion : float
        Weight of sum_i ||X_i - current_i||^2 / L^2 (beyond the paper), >= 0; needs ``current``.

    Both weights are in units of one mean sensing disc of coverage (see :func:`energy`).
    Arrays are copied and made read-only.
    """

    adjacency: np.ndarray
    d_s: float
    d_mc: float
    d_sen: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    target: np.ndarray
    must_see: np.ndarray
    current: np.ndarray | None = None
    w_centroid: float = 0.0
    w_motion: float = 0.0

    def __post_init__(self):
        adj = np.array(self.adjacency)
        if adj.ndim != 2 or adj.shape[0] != adj.shape[1] or adj.shape[0] < 1:
            raise ValueError(f"adjacency must be a square (n, n) matrix with n >= 1, got shape {adj.shape}")
        if adj.dtype != bool:
            if not np.all((adj == 0) | (adj == 1)):
                raise ValueError("adjacency must be boolean (or 0/1)")
            adj = adj.astype(bool)
        if not np.array_equal(adj, adj.T):
            raise ValueError("adjacency must be symmetric")
        if np.any(np.diag(adj)):
            raise ValueError("adjacency must have a False diagonal (no self loops)")
        n = adj.shape[0]
        for name in ("d_s", "d_mc", "w_centroid", "w_motion"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} must be a real number, got {v!r}")
            if not math.isfinite(float(v)):
                raise ValueError(f"{name} must be finite, got {v}")
            object.__setattr__(self, name, float(v))
        if self.d_s <= 0 or self.d_mc <= 0:
            raise ValueError(f"d_s and d_mc must be positive, got d_s={self.d_s}, d_mc={self.d_mc}")
        if self.w_centroid < 0 or self.w_motion < 0:
            raise ValueError(f"w_centroid and w_motion must be >= 0, got {self.w_centroid}, {self.w_motion}")
        d_sen = np.array(self.d_sen, dtype=float)
        if d_sen.ndim == 0:
            d_sen = np.full(n, float(d_sen))
        if d_sen.shape != (n,):
            raise ValueError(f"d_sen must be a scalar or have shape ({n},), got {d_sen.shape}")
        if not np.all(np.isfinite(d_sen)) or np.any(d_sen <= 0):
            raise ValueError(f"d_sen must be finite and positive, got {d_sen}")
        box_min, box_max = _vec3("box_min", self.box_min), _vec3("box_max", self.box_max)
        if np.any(box_min > box_max):
            raise ValueError(f"box_min must be <= box_max elementwise, got {box_min} and {box_max}")
        target = _vec3("target", self.target)
        must = np.array(self.must_see)
        if must.ndim == 0:
            must = np.full(n, bool(must))
        if must.shape != (n,) or must.dtype != bool:
            raise ValueError(f"must_see must be a bool array of shape ({n},), got {must.dtype} {must.shape}")
        cur = self.current
        if cur is not None:
            cur = np.array(cur, dtype=float)
            if cur.shape != (n, 3):
                raise ValueError(f"current must have shape ({n}, 3), got {cur.shape}")
            if not np.all(np.isfinite(cur)):
                raise ValueError("current positions must be finite")
            cur = _frozen(cur)
        elif self.w_motion > 0:
            raise ValueError("w_motion > 0 needs current positions")
        object.__setattr__(self, "adjacency", _frozen(adj))
        object.__setattr__(self, "d_sen", _frozen(d_sen))
        object.__setattr__(self, "box_min", _frozen(box_min))
        object.__setattr__(self, "box_max", _frozen(box_max))
        object.__setattr__(self, "target", _frozen(target))
        object.__setattr__(self, "must_see", _frozen(must.copy()))
        object.__setattr__(self, "current", cur)

    @property
    def n(self) -> int:
        """Number of trackers."""
        return self.adjacency.shape[0]

    @property
    def length_scale(self) -> float:
        """L = d_mc: every length is divided by L before annealing (:mod:`base_station.annealing`)."""
        return self.d_mc


@dataclass(frozen=True)
class FormationResult:
    """What :func:`base_station.annealing.synthesize` found.

    Attributes
    ----------
    status : str
        ``"feasible"`` when ``positions`` satisfy every hard constraint (checked exactly at the
        end), ``"infeasible"`` otherwise. Never "feasible" for positions that violate anything.
    positions : (n, 3) float array
        The formation. When infeasible: the attempt with the smallest total violation, for
        diagnosis only; it must not be sent to the robots.
    objective : float
        Coverage C(X) of eq. (obj-coverage) at ``positions`` (in squared length units).
    feasible : bool
        ``status == "feasible"``.
    restarts : int
        Attempts after the first one.
    steps : int
        Annealing steps run in total (all attempts).
    solve_time : float
        Wall time in seconds (perf_counter).
    violations : list of str
        Violated hard constraints at ``positions`` (empty when feasible).
    message : str
        One line for a log: what was found, or why there is no feasible formation.
    proven_infeasible : bool
        True when a necessary condition fails (no formation can exist), so no annealing ran.
    """

    status: str
    positions: np.ndarray
    objective: float
    feasible: bool
    restarts: int
    steps: int
    solve_time: float
    violations: list[str] = field(default_factory=list)
    message: str = ""
    proven_infeasible: bool = False


# --------------------------------------------------------------------------------------------
# Objective, constraints and the energy
# --------------------------------------------------------------------------------------------


def pairwise_distances(X: np.ndarray) -> np.ndarray:
    diff = X[:, None, :] - X[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def coverage(problem: FormationProblem, X: np.ndarray) -> float:
    """Coverage of eq. (obj-coverage), overlap counted only where discs overlap.

    C(X) = pi * sum_i ( d_sen_i^2 - sum_{j != i} max(0, 2 d_sen_i - ||X_i - X_j||)^2 / 2 )

    at positions X (n, 3), in squared length units; at most pi * sum_i d_sen_i^2 (no overlap at
    all). This is the paper's score, not an exact area: a pair's overlap term (2 d_sen - d)^2 / 2 can
    exceed d_sen^2, so C is negative for dense teams. In the paper's setting (d_sen = 20 >
    d_mc = 10) every linked pair overlaps, and maximizing C stretches links toward d_mc and
    pushes unlinked robots toward 2 d_sen apart.
    """
    X = np.asarray(X, dtype=float)
    r = problem.d_sen
    D = pairwise_distances(X)
    over = np.maximum(0.0, 2.0 * r[:, None] - D)
    np.fill_diagonal(over, 0.0)
    return float(np.pi * (np.sum(r**2) - 0.5 * np.sum(over**2)))


def violations(problem: FormationProblem, X: np.ndarray, tol: float = 1e-9) -> list[str]:
    """Hard constraints of eqs. (con-collision)-(dist2target) that ``X`` (n, 3) violates by more
    than ``tol`` (length units): one human-readable line each, empty when ``X`` is feasible."""
    X = np.asarray(X, dtype=float)
    n = problem.n
    if X.shape != (n, 3):
        return [f"positions have shape {X.shape}, expected ({n}, 3)"]
    if not np.all(np.isfinite(X)):
        return ["positions are not finite"]
    out = []
    D = pairwise_distances(X)
    adj = problem.adjacency
    for i in range(n):
        for j in range(i + 1, n):
            d = D[i, j]
            if d < problem.d_s - tol:
                kind = "linked" if adj[i, j] else "unlinked"
                out.append(f"{kind} pair ({i}, {j}) is {d:.6g} apart, "
                           f"closer than d_s = {problem.d_s:g} (eq. con-collision)")
            if adj[i, j] and d > problem.d_mc + tol:
                out.append(f"linked pair ({i}, {j}) is {d:.6g} apart, "
                           f"farther than d_mc = {problem.d_mc:g} (eq. con-collision)")
    axes = "xyz"
    for i in range(n):
        for c in range(3):
            if X[i, c] < problem.box_min[c] - tol:
                out.append(f"robot {i} has {axes[c]} = {X[i, c]:.6g} "
                           f"below the box minimum {problem.box_min[c]:g} (eq. con-box)")
            if X[i, c] > problem.box_max[c] + tol:
                out.append(f"robot {i} has {axes[c]} = {X[i, c]:.6g} "
                           f"above the box maximum {problem.box_max[c]:g} (eq. con-box)")
    dt = np.linalg.norm(X - problem.target, axis=1)
    for i in np.flatnonzero(problem.must_see):
        if dt[i] > problem.d_sen[i] + tol:
            out.append(f"robot {i} saw the target but is {dt[i]:.6g} from it, "
                       f"beyond d_sen = {problem.d_sen[i]:g} (eq. dist2target)")
    return out


def is_feasible(problem: FormationProblem, X: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether ``X`` satisfies every hard constraint (see :func:`violations`)."""
    return not violations(problem, X, tol)


def total_violation(problem: FormationProblem, X: np.ndarray) -> float:
    """Sum of constraint violations in length units (0 when feasible); ranks failed attempts."""
    D = pairwise_distances(X)
    iu = np.triu_indices(problem.n, 1)
    d = D[iu]
    v = np.sum(np.maximum(0.0, problem.d_s - d))
    v += np.sum(np.maximum(0.0, d - problem.d_mc)[problem.adjacency[iu]])
    v += np.sum(np.maximum(0.0, problem.box_min - X)) + np.sum(np.maximum(0.0, X - problem.box_max))
    dt = np.linalg.norm(X - problem.target, axis=1)
    v += np.sum(np.maximum(0.0, dt - problem.d_sen)[problem.must_see])
    return float(v)


def _pen(z):
    """p(z) = exp(z), continued linearly above Z_CAP: p_H(y) = p(H y). Works on arrays."""
    z = np.asarray(z, dtype=float)
    return np.exp(np.minimum(z, Z_CAP)) * (1.0 + np.maximum(z - Z_CAP, 0.0))


def energy(problem: FormationProblem, X: np.ndarray, hardness: float) -> float:
    """Annealing energy of positions X (n, 3) at hardness H, written out in full: O(n^2), the
    reference of the annealer's O(n) move kernel in the tests.

    In scaled units (lengths divided by L = d_mc, coverage divided by pi * mean(d_sen^2)):

        E(X) = -C(X) / (pi mean(d_sen^2))                                   eq. (obj-coverage)
               + sum_{i<j} p_H((d_s - d_ij) / L)                           eqs. (con-collision, con-nonneighbor)
               + sum_{(i,j) in E} p_H((d_ij - d_mc) / L)                   eq. (con-collision)
               + sum_{i,c} p_H((Bmin_c - X_ic) / L) + p_H((X_ic - Bmax_c) / L)   eq. (con-box)
               + sum_{i in V_fp} p_H((||X_i - t|| - d_sen_i) / L)          eq. (dist2target)
               + w_centroid ||mean_i X_i,xy - t_xy||^2 / L^2 + w_motion sum_i ||X_i - cur_i||^2 / L^2

    with p_H(y) = exp(H y) (continued linearly for H y > 30, see ``Z_CAP``).
    """
    L = problem.length_scale
    Xs = np.asarray(X, dtype=float) / L
    n = problem.n
    r = problem.d_sen / L
    rbar2 = float(np.mean(r**2))
    D = pairwise_distances(Xs)
    off = ~np.eye(n, dtype=bool)
    over = np.where(off, np.maximum(0.0, 2.0 * r[:, None] - D), 0.0)
    e = -(np.sum(r**2) - 0.5 * np.sum(over**2)) / rbar2
    iu = np.triu_indices(n, 1)
    d = D[iu]
    H = float(hardness)
    ds, dmc = problem.d_s / L, problem.d_mc / L
    e += np.sum(_pen(H * (ds - d)))
    e += np.sum(_pen(H * (d[problem.adjacency[iu]] - dmc)))
    e += np.sum(_pen(H * (problem.box_min / L - Xs))) + np.sum(_pen(H * (Xs - problem.box_max / L)))
    t = problem.target / L
    dt = np.linalg.norm(Xs - t, axis=1)
    e += np.sum(_pen(H * (dt - r))[problem.must_see])
    if problem.w_centroid:
        e += problem.w_centroid * float(np.sum((Xs[:, :2].mean(axis=0) - t[:2]) ** 2))
    if problem.w_motion:
        e += problem.w_motion * float(np.sum((Xs - problem.current / L) ** 2))
    return float(e)



# --------------------------------------------------------------------------------------------
# Necessary conditions (proofs of infeasibility)
# --------------------------------------------------------------------------------------------


def _ball_volume(radius: float) -> float:
    return 4.0 / 3.0 * math.pi * radius**3


def necessary_conditions(problem: FormationProblem) -> list[str]:
    """Reasons why no formation can exist (empty when none of these quick checks fails).

    Checks: d_s <= d_mc when there is a link; the box can hold n points pairwise >= d_s apart
    (disjoint balls of radius d_s/2 inside the box grown by d_s/2: a volume bound); every must-see
    tracker's sensing ball reaches the box; two must-see trackers can be d_s apart
    (d_sen_i + d_sen_j >= d_s); the must-see trackers fit, pairwise >= d_s apart, inside the box
    and the largest sensing ball (the same volume bound). Passing them does not prove feasibility.
    """
    out = []
    n = problem.n
    ds = problem.d_s
    if np.any(problem.adjacency) and ds > problem.d_mc:
        out.append(f"d_s = {ds:g} > d_mc = {problem.d_mc:g}: no linked pair can satisfy eq. (con-collision)")
    ext = problem.box_max - problem.box_min
    if n * _ball_volume(ds / 2) > float(np.prod(ext + ds)) * (1 + 1e-12):
        out.append(f"the box {problem.box_min.tolist()}..{problem.box_max.tolist()} cannot hold {n} robots "
                   f"pairwise >= d_s = {ds:g} apart (volume bound)")
    must = np.flatnonzero(problem.must_see)
    if must.size:
        t = problem.target
        gap = float(np.linalg.norm(np.maximum(0.0, np.maximum(problem.box_min - t, t - problem.box_max))))
        for i in must:
            if gap > problem.d_sen[i]:
                out.append(f"robot {i} must see the target, but the box is {gap:.6g} from it, beyond d_sen = "
                           f"{problem.d_sen[i]:g} (eqs. con-box, dist2target)")
        r = problem.d_sen[must]
        if must.size >= 2:
            two = np.sort(r)[:2]
            if two.sum() < ds:
                out.append(f"two must-see robots with d_sen {two[0]:g} and {two[1]:g} cannot be d_s = {ds:g} apart "
                           f"while both see the target")
        R = float(r.max())
        lo = np.maximum(problem.box_min, t - R)
        hi = np.minimum(problem.box_max, t + R)
        if np.all(lo <= hi):
            room = float(np.prod(hi - lo + ds))
            if must.size * _ball_volume(ds / 2) > min(room, _ball_volume(R + ds / 2)) * (1 + 1e-12):
                out.append(f"{must.size} must-see robots cannot be pairwise >= d_s = {ds:g} apart within "
                           f"d_sen = {R:g} of the target inside the box (volume bound)")
    return out

