"""Formation synthesis (Problem 2 of the paper, Section IV.B) by simulated annealing.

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
and its own box, target and motion terms, plus an O(1) centroid update: O(n) per step instead of
the O(n^2) of recomputing the energy (:func:`energy` is that full recomputation, the oracle of
the tests). Small teams use a plain-Python loop over cached pair distances (numpy call overhead
dominates below a few dozen robots); large teams use a vectorized numpy delta.

The module is pure: no transport, no clock except ``time.perf_counter`` for the reported solve
time, and every random draw comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

FEASIBLE = "feasible"
INFEASIBLE = "infeasible"

#: Above this exponent the penalty continues linearly (value and slope of exp at the joint), so a
#: large violation at hardness 1e3 neither overflows nor loses its pull back to feasibility.
_Z_CAP = 30.0
_E_CAP = math.exp(_Z_CAP)
#: Below this exponent a penalty is < 1e-17 of a disc and is skipped in the scalar loop.
_Z_SKIP = -40.0
#: Team size from which the vectorized numpy delta beats the plain-Python loop (measured, see
#: bench/bench_formation.py).
NUMPY_FROM_N = 90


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
        """L = d_mc: every length is divided by L before annealing (see the module docstring)."""
        return self.d_mc


@dataclass(frozen=True)
class FormationResult:
    """What :func:`synthesize` found.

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


def _pairwise_distances(X: np.ndarray) -> np.ndarray:
    diff = X[:, None, :] - X[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def coverage(problem: FormationProblem, X: np.ndarray) -> float:
    """Coverage of eq. (obj-coverage), overlap counted only where discs overlap.

    C(X) = pi * sum_i ( d_sen_i^2 - sum_{j != i} max(0, 2 d_sen_i - ||X_i - X_j||)^2 / 2 )

    Parameters
    ----------
    problem : FormationProblem
    X : (n, 3) float array
        Positions.

    Returns
    -------
    float
        C(X), in squared length units; at most pi * sum_i d_sen_i^2 (no overlap at all).

    Notes
    -----
    This is the paper's score, not an exact area: a pair's overlap term (2 d_sen - d)^2 / 2 can
    exceed d_sen^2, so C is negative for dense teams. In the paper's setting (d_sen = 20 >
    d_mc = 10) every linked pair overlaps, and maximizing C stretches links toward d_mc and
    pushes unlinked robots toward 2 d_sen apart.
    """
    X = np.asarray(X, dtype=float)
    r = problem.d_sen
    D = _pairwise_distances(X)
    over = np.maximum(0.0, 2.0 * r[:, None] - D)
    np.fill_diagonal(over, 0.0)
    return float(np.pi * (np.sum(r**2) - 0.5 * np.sum(over**2)))


def violations(problem: FormationProblem, X: np.ndarray, tol: float = 1e-9) -> list[str]:
    """Hard constraints of eqs. (con-collision)-(dist2target) that ``X`` violates by more than ``tol``.

    Parameters
    ----------
    problem : FormationProblem
    X : (n, 3) float array
    tol : float
        Absolute slack in length units.

    Returns
    -------
    list of str
        One human-readable line per violated constraint; empty when ``X`` is feasible.
    """
    X = np.asarray(X, dtype=float)
    n = problem.n
    if X.shape != (n, 3):
        return [f"positions have shape {X.shape}, expected ({n}, 3)"]
    if not np.all(np.isfinite(X)):
        return ["positions are not finite"]
    out = []
    D = _pairwise_distances(X)
    adj = problem.adjacency
    for i in range(n):
        for j in range(i + 1, n):
            d = D[i, j]
            if d < problem.d_s - tol:
                kind = "linked" if adj[i, j] else "unlinked"
                out.append(f"{kind} pair ({i}, {j}) is {d:.6g} apart, closer than d_s = {problem.d_s:g} (eq. con-collision)")
            if adj[i, j] and d > problem.d_mc + tol:
                out.append(f"linked pair ({i}, {j}) is {d:.6g} apart, farther than d_mc = {problem.d_mc:g} (eq. con-collision)")
    axes = "xyz"
    for i in range(n):
        for c in range(3):
            if X[i, c] < problem.box_min[c] - tol:
                out.append(f"robot {i} has {axes[c]} = {X[i, c]:.6g} below the box minimum {problem.box_min[c]:g} (eq. con-box)")
            if X[i, c] > problem.box_max[c] + tol:
                out.append(f"robot {i} has {axes[c]} = {X[i, c]:.6g} above the box maximum {problem.box_max[c]:g} (eq. con-box)")
    dt = np.linalg.norm(X - problem.target, axis=1)
    for i in np.flatnonzero(problem.must_see):
        if dt[i] > problem.d_sen[i] + tol:
            out.append(f"robot {i} saw the target but is {dt[i]:.6g} from it, beyond d_sen = {problem.d_sen[i]:g} (eq. dist2target)")
    return out


def is_feasible(problem: FormationProblem, X: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether ``X`` satisfies every hard constraint (see :func:`violations`)."""
    return not violations(problem, X, tol)


def _total_violation(problem: FormationProblem, X: np.ndarray) -> float:
    """Sum of constraint violations in length units (0 when feasible); ranks failed attempts."""
    D = _pairwise_distances(X)
    iu = np.triu_indices(problem.n, 1)
    d = D[iu]
    v = np.sum(np.maximum(0.0, problem.d_s - d))
    v += np.sum(np.maximum(0.0, d - problem.d_mc)[problem.adjacency[iu]])
    v += np.sum(np.maximum(0.0, problem.box_min - X)) + np.sum(np.maximum(0.0, X - problem.box_max))
    dt = np.linalg.norm(X - problem.target, axis=1)
    v += np.sum(np.maximum(0.0, dt - problem.d_sen)[problem.must_see])
    return float(v)


def _pen(z):
    """p(z) = exp(z), continued linearly above _Z_CAP: p_H(y) = p(H y). Works on arrays."""
    z = np.asarray(z, dtype=float)
    return np.exp(np.minimum(z, _Z_CAP)) * (1.0 + np.maximum(z - _Z_CAP, 0.0))


def energy(problem: FormationProblem, X: np.ndarray, hardness: float) -> float:
    """Annealing energy at hardness H: the full O(n^2) recomputation (the oracle of the tests).

    In scaled units (lengths divided by L = d_mc, coverage divided by pi * mean(d_sen^2)):

        E(X) = -C(X) / (pi mean(d_sen^2))                                   eq. (obj-coverage)
               + sum_{i<j} p_H((d_s - d_ij) / L)                           eqs. (con-collision, con-nonneighbor)
               + sum_{(i,j) in E} p_H((d_ij - d_mc) / L)                   eq. (con-collision)
               + sum_{i,c} p_H((Bmin_c - X_ic) / L) + p_H((X_ic - Bmax_c) / L)   eq. (con-box)
               + sum_{i in V_fp} p_H((||X_i - t|| - d_sen_i) / L)          eq. (dist2target)
               + w_centroid ||mean_i X_i,xy - t_xy||^2 / L^2 + w_motion sum_i ||X_i - cur_i||^2 / L^2

    with p_H(y) = exp(H y) (continued linearly for H y > 30, see ``_Z_CAP``).

    Parameters
    ----------
    problem : FormationProblem
    X : (n, 3) float array
    hardness : float
        H of the penalties.

    Returns
    -------
    float
    """
    L = problem.length_scale
    Xs = np.asarray(X, dtype=float) / L
    n = problem.n
    r = problem.d_sen / L
    rbar2 = float(np.mean(r**2))
    D = _pairwise_distances(Xs)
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


def move_delta(problem: FormationProblem, X: np.ndarray, i: int, new_position: np.ndarray,
               hardness: float) -> float:
    """Energy change when robot ``i`` alone moves to ``new_position``: O(n).

    Equals ``energy(X') - energy(X)`` with X' = X except row i (tested against that oracle).
    Only robot i's n - 1 pair terms, its box, target and motion terms and the centroid change.

    Parameters
    ----------
    problem : FormationProblem
    X : (n, 3) float array
    i : int
    new_position : (3,) float array
    hardness : float

    Returns
    -------
    float
    """
    L = problem.length_scale
    Xs = np.asarray(X, dtype=float) / L
    p_new = np.asarray(new_position, dtype=float) / L
    p_old = Xs[i]
    r = problem.d_sen / L
    rbar2 = float(np.mean(r**2))
    H = float(hardness)
    ds, dmc = problem.d_s / L, problem.d_mc / L
    mask = np.ones(problem.n, dtype=bool)
    mask[i] = False
    others = Xs[mask]
    link = problem.adjacency[i][mask]
    ro = r[mask]

    def local(p):
        d = np.linalg.norm(others - p, axis=1)
        cov = (np.sum(np.maximum(0.0, 2 * r[i] - d) ** 2) + np.sum(np.maximum(0.0, 2 * ro - d) ** 2)) / (2 * rbar2)
        e = cov + np.sum(_pen(H * (ds - d))) + np.sum(_pen(H * (d[link] - dmc)))
        e += np.sum(_pen(H * (problem.box_min / L - p))) + np.sum(_pen(H * (p - problem.box_max / L)))
        if problem.must_see[i]:
            e += float(_pen(H * (np.linalg.norm(p - problem.target / L) - r[i])))
        if problem.w_motion:
            e += problem.w_motion * float(np.sum((p - problem.current[i] / L) ** 2))
        if problem.w_centroid:
            c = (np.sum(others[:, :2], axis=0) + p[:2]) / problem.n
            e += problem.w_centroid * float(np.sum((c - problem.target[:2] / L) ** 2))
        return e

    return float(local(p_new) - local(p_old))


# --------------------------------------------------------------------------------------------
# Necessary conditions (proofs of infeasibility) and initial placements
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
    point of the box, or of its sensing ball around the target.

    Parameters
    ----------
    problem : FormationProblem
    rng : numpy.random.Generator
    tries : int

    Returns
    -------
    (n, 3) float array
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


def _anneal_python(sp: _Scaled, X0: np.ndarray, idx, axis, move, thr, H) -> tuple[np.ndarray, float]:
    """Scalar annealing loop with the O(n) delta over cached pair distances (scaled units).

    Returns the final positions (scaled) and the sum of accepted energy changes (each at its
    step's hardness; with a constant H it equals E(final) - E(start), which the tests check).
    """
    n = sp.n
    sqrt, exp = math.sqrt, math.exp
    X = X0.tolist()
    D = _pairwise_distances(X0).tolist()
    r2, kcov, ds, dmc, link = sp.r2, sp.kcov, sp.ds, sp.dmc, sp.link
    bmin, bmax, tgt, must, rsen = sp.bmin, sp.bmax, sp.target, sp.must, sp.rsen
    cur, wc, wm = sp.cur, sp.wc, sp.wm
    S = np.sum(X0, axis=0).tolist()  # coordinate sums, for the centroid term
    DT = [sqrt(sum((X[i][c] - tgt[c]) ** 2 for c in range(3))) for i in range(n)]
    ZC, EC, ZS = _Z_CAP, _E_CAP, _Z_SKIP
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


def _anneal_numpy(sp: _Scaled, X0: np.ndarray, idx, axis, move, thr, H) -> tuple[np.ndarray, float]:
    """Vectorized O(n) delta (numpy over the n - 1 partners); same contract as the scalar loop."""
    n = sp.n
    X = X0.copy()
    D = _pairwise_distances(X0)
    r2 = np.array(sp.r2)
    link = np.array(sp.link, dtype=float)
    ds, dmc, kcov = sp.ds, sp.dmc, sp.kcov
    bmin, bmax, tgt = sp.bmin, sp.bmax, np.array(sp.target)
    must, rsen = sp.must, sp.rsen
    cur = None if sp.cur is None else np.array(sp.cur)
    wc, wm = sp.wc, sp.wm
    S = X.sum(axis=0)
    DT = np.linalg.norm(X - tgt, axis=1)
    ZC, EC = _Z_CAP, _E_CAP
    exp = math.exp

    def pen(z):
        return exp(z) if z <= ZC else EC * (1.0 + z - ZC)

    total = 0.0
    two = np.empty((2, n))
    for i, c, dv, th, h in zip(idx.tolist(), axis.tolist(), move.tolist(), thr.tolist(), H.tolist()):
        old = X[i, c]
        new = old + dv
        p = X[i].copy()
        p[c] = new
        diff = X - p
        two[0] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        two[1] = D[i]
        two[:, i] = 0.0  # robot i is not its own partner: its column is zeroed below
        a = np.maximum(r2[i] - two, 0.0)
        b = np.maximum(r2 - two, 0.0)
        # eq. (obj-coverage), eqs. (con-collision, con-nonneighbor)
        f = kcov * (a * a + b * b) + np.exp(np.minimum(h * (ds - two), ZC)) * (1.0 + np.maximum(h * (ds - two) - ZC, 0.0))
        zl = h * (two - dmc)
        f += link[i] * (np.exp(np.minimum(zl, ZC)) * (1.0 + np.maximum(zl - ZC, 0.0)))
        f[:, i] = 0.0
        de = float(f[0].sum() - f[1].sum())
        lo, hi = bmin[c], bmax[c]
        de += pen(h * (lo - new)) + pen(h * (new - hi)) - pen(h * (lo - old)) - pen(h * (old - hi))
        if must[i]:
            dtn = float(np.linalg.norm(p - tgt))
            de += pen(h * (dtn - rsen[i])) - pen(h * (DT[i] - rsen[i]))
        if wm:
            cc = cur[i, c]
            de += wm * ((new - cc) ** 2 - (old - cc) ** 2)
        if wc and c < 2:
            so = S[c] / n - tgt[c]
            sn = (S[c] + dv) / n - tgt[c]
            de += wc * (sn * sn - so * so)
        if de < th:
            X[i, c] = new
            S[c] += dv
            dn = two[0]
            dn[i] = 0.0
            D[i, :] = dn
            D[:, i] = dn
            if must[i]:
                DT[i] = dtn
            total += de
    return X, total


def _anneal_full(problem: FormationProblem, X0: np.ndarray, idx, axis, move, thr, H) -> tuple[np.ndarray, float]:
    """Baseline for the benchmark: the same annealing with the full O(n^2) energy per move."""
    L = problem.length_scale
    X = X0 * L
    total = 0.0
    for i, c, dv, th, h in zip(idx.tolist(), axis.tolist(), move.tolist(), thr.tolist(), H.tolist()):
        Y = X.copy()
        Y[i, c] += dv * L
        de = energy(problem, Y, h) - energy(problem, X, h)
        if de < th:
            X = Y
            total += de
    return X / L, total


def anneal(problem: FormationProblem, X0: np.ndarray, rng: np.random.Generator, steps: int = 20000,
           step_scale: float = 0.1, method: str = "auto", schedule: tuple[np.ndarray, np.ndarray] | None = None
           ) -> tuple[np.ndarray, float]:
    """One simulated-annealing attempt from ``X0`` (no feasibility check).

    Parameters
    ----------
    problem : FormationProblem
    X0 : (n, 3) float array
        Start positions (problem units).
    rng : numpy.random.Generator
    steps : int
        Number of single-coordinate moves proposed.
    step_scale : float
        Moves are uniform in [-step_scale * L, step_scale * L] on one axis (DESIGN.md: <= 1/10).
    method : {"auto", "python", "numpy", "full"}
        O(n) scalar loop, O(n) vectorized loop, or the O(n^2) baseline; "auto" picks by n.
    schedule : (T, H) pair of (steps,) arrays, optional
        Defaults to :func:`schedules` (T 1 -> 1e-8, H 1 -> 1e3).

    Returns
    -------
    X : (n, 3) float array
        Final positions (problem units).
    accepted_delta : float
        Sum of the accepted energy changes (equals E(X) - E(X0) when H is constant).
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
    Xs = X0 / L
    if method == "auto":
        method = "numpy" if problem.n >= NUMPY_FROM_N else "python"
    if method == "python":
        Xf, tot = _anneal_python(_scaled(problem), Xs, *draws, H)
    elif method == "numpy":
        Xf, tot = _anneal_numpy(_scaled(problem), Xs, *draws, H)
    elif method == "full":
        Xf, tot = _anneal_full(problem, Xs, *draws, H)
    else:
        raise ValueError(f"unknown method {method!r}")
    return Xf * L, tot


def synthesize(problem: FormationProblem, rng: np.random.Generator, steps: int = 20000,
               max_restarts: int = 4, step_scale: float = 0.1, method: str = "auto",
               tol: float = 1e-9) -> FormationResult:
    """Solve Problem 2: anneal, check every hard constraint exactly, restart when infeasible.

    The first attempt starts from the current positions (clipped into the box) when the problem
    has them, otherwise from :func:`constructive_placement`; every restart starts from a fresh
    constructive placement. When a quick necessary condition fails (:func:`necessary_conditions`)
    no annealing runs and the result is infeasible with the reason.

    Parameters
    ----------
    problem : FormationProblem
    rng : numpy.random.Generator
        Every random draw comes from it.
    steps : int
        Annealing steps per attempt (the authors used 20 000).
    max_restarts : int
        Attempts after the first one when the result is infeasible.
    step_scale, method
        See :func:`anneal`.
    tol : float
        Slack of the final feasibility check (length units).

    Returns
    -------
    FormationResult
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
        X, _ = anneal(problem, X0, rng, steps=steps, step_scale=step_scale, method=method)
        total_steps += steps
        viol = violations(problem, X, tol)
        if not viol:
            obj = coverage(problem, X)
            return FormationResult(
                status=FEASIBLE, positions=X, objective=obj, feasible=True, restarts=attempt,
                steps=total_steps, solve_time=time.perf_counter() - t0, violations=[],
                message=f"feasible formation, coverage {obj:.6g}, after {attempt} restart(s)")
        v = _total_violation(problem, X)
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
    """Formation for the initial configuration at the start of a run (line graph by default).

    Every tracker must see the target by default (``must_see=True``), so the run starts with the
    whole team sensing. There are no current positions yet, so there is no motion term.

    Parameters
    ----------
    n : int
    d_s, d_mc : float
    d_sen : float or (n,) float array
    box_min, box_max, target : (3,) float arrays
    rng : numpy.random.Generator
    must_see : bool or (n,) bool array
    w_centroid : float
    steps, max_restarts : int
    adjacency : (n, n) bool array, optional
        Defaults to the line graph 0 - 1 - ... - (n-1).

    Returns
    -------
    FormationResult
    """
    if adjacency is None:
        from common.maths.graphs import line_graph

        adjacency = line_graph(n)
    problem = FormationProblem(adjacency=adjacency, d_s=d_s, d_mc=d_mc, d_sen=d_sen, box_min=box_min,
                               box_max=box_max, target=target, must_see=np.broadcast_to(must_see, (n,)).copy(),
                               w_centroid=w_centroid)
    return synthesize(problem, rng, steps=steps, max_restarts=max_restarts)
