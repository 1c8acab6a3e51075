"""Formation synthesis (Problem 2, Section IV.B): objective, constraints, annealing, results.

Every random draw is seeded. Instances are "planted": a feasible formation is built first and the
problem (graph, box, target, who must see it) is read off it, so a solution is known to exist.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from base_station import annealing
from base_station import formation as fm
from base_station.annealing import synthesize
from base_station.formation import FormationProblem, coverage, energy, is_feasible, violations
from common.maths.graphs import line_graph, star_graph


def planted(rng: np.random.Generator, n: int, scale: float = 1.0, flat: bool = False,
            extras: bool = True) -> tuple[FormationProblem, np.ndarray]:
    """A random instance with a known feasible formation X (returned too)."""
    d_s, d_mc = 0.5 * scale, 1.0 * scale
    d_sen = rng.uniform(1.0, 2.0, n) * scale
    X = np.zeros((n, 3))
    adj = np.zeros((n, n), dtype=bool)
    for k in range(1, n):
        for _ in range(200):
            p = int(rng.integers(0, k))
            u = rng.normal(size=3)
            if flat:
                u[2] = 0.0
            u /= np.linalg.norm(u)
            c = X[p] + rng.uniform(1.1 * d_s, 0.9 * d_mc) * u
            if np.min(np.linalg.norm(X[:k] - c, axis=1)) > 1.05 * d_s:
                break
        X[k] = c
        adj[p, k] = adj[k, p] = True
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    for i in range(n):
        for j in range(i + 1, n):
            if D[i, j] <= 0.95 * d_mc and rng.random() < 0.5:
                adj[i, j] = adj[j, i] = True
    margin = rng.uniform(0.05, 1.0) * scale
    lo, hi = X.min(0) - margin, X.max(0) + margin
    if flat:
        lo[2] = hi[2] = 0.0
    target = X.mean(0) + rng.normal(size=3) * 0.3 * scale
    if flat:
        target[2] = -0.3 * scale
    must = (np.linalg.norm(X - target, axis=1) < 0.95 * d_sen) & (rng.random(n) < 0.7)
    cur, wc, wm = None, 0.0, 0.0
    if extras:
        if rng.random() < 0.5:
            cur = X + rng.normal(size=(n, 3)) * 0.5 * scale
            wm = float(rng.choice([0.0, 0.2]))
        wc = float(rng.choice([0.0, 0.5]))
    return FormationProblem(adj, d_s, d_mc, d_sen, lo, hi, target, must, cur, wc, wm), X


def independent_check(p: FormationProblem, X: np.ndarray, tol: float = 1e-9) -> bool:
    """Eqs. (con-collision)-(dist2target) written out again, not through the module."""
    n = p.n
    for i in range(n):
        if np.any(X[i] < p.box_min - tol) or np.any(X[i] > p.box_max + tol):
            return False
        if p.must_see[i] and math.dist(X[i], p.target) > p.d_sen[i] + tol:
            return False
        for j in range(i + 1, n):
            d = math.dist(X[i], X[j])
            if d < p.d_s - tol or (p.adjacency[i, j] and d > p.d_mc + tol):
                return False
    return True


# ---------------------------------------------------------------- objective: closed forms


def two_robot_problem(r1: float, r2: float) -> FormationProblem:
    return FormationProblem(line_graph(2), 0.1, 100.0, [r1, r2], [-1e3] * 3, [1e3] * 3, [0, 0, 0], False)


@pytest.mark.parametrize("d", [0.5, 1.0, 1.9, 2.0, 3.5])
def test_coverage_two_equal_discs_closed_form(d):
    r = 1.0
    p = two_robot_problem(r, r)
    X = np.array([[0, 0, 0], [d, 0, 0]], float)
    # eq. (obj-coverage) with two equal discs: pi (2 r^2 - max(0, 2r - d)^2)
    assert coverage(p, X) == pytest.approx(math.pi * (2 * r * r - max(0.0, 2 * r - d) ** 2))


def test_coverage_two_unequal_discs_and_no_overlap():
    p = two_robot_problem(1.0, 3.0)
    X = np.array([[0, 0, 0], [0, 2.5, 0]], float)
    expected = math.pi * (1 + 9 - (0.0 ** 2 + (6 - 2.5) ** 2) / 2)  # 2*1 - 2.5 < 0: no term for robot 0
    assert coverage(p, X) == pytest.approx(expected)
    far = np.array([[0, 0, 0], [0, 0, 6.0]], float)
    assert coverage(p, far) == pytest.approx(math.pi * 10)  # the upper bound: no overlap at all


# ---------------------------------------------------------------- the O(n) move kernel vs the reference


def kernel_move(p: FormationProblem, X: np.ndarray, i: int, c: int, dv: float, H: float,
                accept: bool = True) -> tuple[np.ndarray, float]:
    """One move of robot i along axis c by dv through the annealer's kernel: (positions, dE)."""
    L = p.length_scale
    Xs, de = annealing._anneal_moves(annealing._scaled(p), X / L, np.array([i]), np.array([c]),
                                     np.array([dv / L]), np.array([np.inf if accept else -np.inf]),
                                     np.array([H]))
    return Xs * L, de


@pytest.mark.parametrize("seed", range(6))
def test_kernel_move_equals_full_recomputation(seed):
    """Every move's energy change, from the kernel's cached distances, equals energy(X') - energy(X)."""
    rng = np.random.default_rng(seed)
    p, X = planted(rng, int(rng.integers(2, 12)), scale=float(rng.choice([1.0, 10.0])))
    X = X + rng.normal(size=X.shape) * p.d_mc  # include violated constraints
    for H in (1.0, 37.0, 1e3):
        for _ in range(20):
            i, c = int(rng.integers(p.n)), int(rng.integers(3))
            dv = rng.uniform(-0.1, 0.1) * p.d_mc
            Y = X.copy()
            Y[i, c] += dv
            full = energy(p, Y, H) - energy(p, X, H)
            scale = 1.0 + abs(energy(p, X, H))
            Xk, de = kernel_move(p, X, i, c, dv, H)
            assert de == pytest.approx(full, abs=1e-9 * scale)
            np.testing.assert_allclose(Xk, Y, rtol=1e-15, atol=1e-12 * p.d_mc)
            same, zero = kernel_move(p, X, i, c, dv, H, accept=False)
            np.testing.assert_allclose(same, X, rtol=1e-15, atol=1e-12 * p.d_mc)
            assert zero == 0.0  # a rejected move changes nothing
            X = Y


def test_annealing_loop_energy_bookkeeping():
    """With a constant hardness the accepted O(n) deltas sum to E(final) - E(start)."""
    rng = np.random.default_rng(11)
    p, X = planted(rng, 9)
    X0 = X + rng.normal(size=X.shape) * 0.3
    steps = 1500
    for H in (3.0, 1e3):
        sched = (np.geomspace(1.0, 1e-4, steps), np.full(steps, H))
        Xf, total = annealing.anneal(p, X0, np.random.default_rng(3), steps=steps, schedule=sched)
        full = energy(p, Xf, H) - energy(p, X0, H)
        assert total == pytest.approx(full, rel=1e-8, abs=1e-8 * (1 + abs(energy(p, X0, H))))


# ---------------------------------------------------------------- feasibility on many instances


def test_feasible_on_many_random_instances():
    rng = np.random.default_rng(2020)
    restarts = 0
    for k in range(40):
        n = int(rng.integers(2, 9))
        p, X = planted(rng, n, scale=float(rng.choice([1.0, 10.0])), flat=bool(rng.random() < 0.2))
        assert independent_check(p, X)
        res = synthesize(p, rng, steps=4000, max_restarts=4)
        assert res.status == fm.FEASIBLE and res.feasible, (k, res.message)
        assert res.violations == [] and is_feasible(p, res.positions)
        assert independent_check(p, res.positions), k
        assert res.objective == pytest.approx(coverage(p, res.positions))
        assert res.positions.shape == (n, 3) and res.steps >= 4000 and res.solve_time > 0
        restarts += res.restarts
    assert restarts <= 10  # restarts are the exception, not the rule


def test_paper_setting_initial_formation():
    """Section VI: d_s = 5, d_mc = 10, d_sen = 20, box +-100; initial line graph, all see the target."""
    res = annealing.initial_formation(7, 5.0, 10.0, 20.0, [-100] * 3, [100] * 3, [3.0, -2.0, 0.0],
                               np.random.default_rng(0))
    assert res.feasible, res.message
    X = res.positions
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    assert np.all(np.diag(D, 1) <= 10 + 1e-9) and np.all(D[np.triu_indices(7, 1)] >= 5 - 1e-9)
    assert np.all(np.linalg.norm(X - [3.0, -2.0, 0.0], axis=1) <= 20 + 1e-9)


# ---------------------------------------------------------------- better than chance

#: The stated margin: the annealed coverage beats the best of ``K_RANDOM`` random feasible
#: placements (spanning-tree placements kept only when feasible) and closes at least
#: ``GAP_CLOSED`` of the gap between their mean coverage and the no-overlap upper bound
#: pi * sum_i d_sen_i^2.
K_RANDOM = 200
GAP_CLOSED = 0.2


@pytest.mark.parametrize("seed", range(5))
def test_coverage_beats_random_feasible_placements(seed):
    rng = np.random.default_rng(100 + seed)
    p, _ = planted(rng, int(rng.integers(3, 9)), extras=False)
    res = synthesize(p, rng, steps=20000)
    assert res.feasible, res.message
    samples = [annealing.constructive_placement(p, rng) for _ in range(K_RANDOM)]
    rand = np.array([coverage(p, Y) for Y in samples if is_feasible(p, Y)])
    assert rand.size >= 5
    upper = math.pi * float(np.sum(p.d_sen**2))
    assert res.objective > rand.max()
    assert res.objective - rand.mean() >= GAP_CLOSED * (upper - rand.mean())


# ---------------------------------------------------------------- the two terms beyond the paper


def test_motion_term_keeps_robots_near_current_positions():
    rng = np.random.default_rng(7)
    p, X = planted(rng, 6, extras=False)
    kw = dict(adjacency=p.adjacency, d_s=p.d_s, d_mc=p.d_mc, d_sen=p.d_sen, box_min=p.box_min,
              box_max=p.box_max, target=p.target, must_see=p.must_see, current=X)
    free = synthesize(FormationProblem(**kw), np.random.default_rng(1))
    held = synthesize(FormationProblem(**kw, w_motion=20.0), np.random.default_rng(1))
    assert free.feasible and held.feasible
    move = lambda r: float(np.sum((r.positions - X) ** 2))  # noqa: E731
    assert move(held) < 0.25 * move(free)


def test_centroid_term_pulls_the_formation_over_the_target():
    n = 6
    kw = dict(adjacency=line_graph(n), d_s=0.5, d_mc=1.0, d_sen=1.0, box_min=[-10, -10, 1],
              box_max=[10, 10, 2], target=[4.0, -3.0, 0.0], must_see=np.zeros(n, bool))
    free = synthesize(FormationProblem(**kw), np.random.default_rng(2))
    pulled = synthesize(FormationProblem(**kw, w_centroid=50.0), np.random.default_rng(2))
    off = lambda r: float(np.linalg.norm(r.positions[:, :2].mean(0) - [4.0, -3.0]))  # noqa: E731
    assert pulled.feasible and off(pulled) < 0.1 and off(pulled) < off(free)


# ---------------------------------------------------------------- infeasible instances


def base_kw(n, **over):
    kw = dict(adjacency=line_graph(n), d_s=1.0, d_mc=2.0, d_sen=3.0, box_min=[-10] * 3,
              box_max=[10] * 3, target=[0, 0, 0], must_see=np.zeros(n, bool))
    kw.update(over)
    return kw


@pytest.mark.parametrize("over, words", [
    (dict(must_see=np.ones(40, bool), d_sen=1.0), "must-see robots cannot"),
    (dict(box_min=[0, 0, 0], box_max=[1, 1, 1]), "cannot hold"),
    (dict(d_s=3.0, d_mc=2.0), "d_s = 3 > d_mc = 2"),
    (dict(target=[30, 0, 0], must_see=np.eye(40, dtype=bool)[5]), "robot 5 must see the target"),
    (dict(d_sen=0.4, must_see=np.eye(40, dtype=bool)[0] | np.eye(40, dtype=bool)[1]), "cannot be d_s"),
])
def test_provably_infeasible_instances_are_reported(over, words):
    p = FormationProblem(**base_kw(40, **over))
    res = synthesize(p, np.random.default_rng(0))
    assert res.status == fm.INFEASIBLE and not res.feasible and res.proven_infeasible
    assert words in res.message and res.steps == 0


def test_infeasible_instance_not_caught_by_quick_checks():
    """A star with 20 leaves in the shell [0.95, 1] around its centre, pairwise >= 0.95: more than
    the kissing number (12) allows, yet no volume bound sees it. The annealer must say so."""
    n = 21
    p = FormationProblem(star_graph(n), 0.95, 1.0, 1.0, [-50] * 3, [50] * 3, [0, 0, 0], np.zeros(n, bool))
    assert fm.necessary_conditions(p) == []
    res = synthesize(p, np.random.default_rng(0), steps=3000, max_restarts=1)
    assert res.status == fm.INFEASIBLE and not res.feasible and not res.proven_infeasible
    assert res.violations and res.violations == violations(p, res.positions)
    assert "no feasible formation found in 2 attempt(s)" in res.message
    assert res.restarts == 1 and res.steps == 6000


def test_feasible_status_iff_no_violation():
    rng = np.random.default_rng(31)
    for _ in range(6):
        p, _ = planted(rng, int(rng.integers(2, 7)))
        res = synthesize(p, rng, steps=300, max_restarts=0)  # too short: may fail, must not lie
        assert res.feasible == (res.status == fm.FEASIBLE) == is_feasible(p, res.positions)


# ---------------------------------------------------------------- validation and purity


@pytest.mark.parametrize("over, words", [
    (dict(adjacency=np.triu(line_graph(4))), "symmetric"),
    (dict(adjacency=np.eye(4, dtype=bool)), "diagonal"),
    (dict(adjacency=np.zeros((4, 3), bool)), "square"),
    (dict(d_s=-1.0), "positive"),
    (dict(d_mc=float("nan")), "finite"),
    (dict(d_sen=[1.0, 2.0]), "d_sen"),
    (dict(d_sen=[1.0, 2.0, 0.0, 1.0]), "positive"),
    (dict(box_min=[0, 0, 11]), "box_min must be <= box_max"),
    (dict(box_max=[1, 2]), "box_max must have shape"),
    (dict(target=[0, float("inf"), 0]), "finite"),
    (dict(must_see=np.ones(3, bool)), "must_see"),
    (dict(current=np.zeros((4, 2))), "current"),
    (dict(w_motion=1.0), "needs current"),
    (dict(w_centroid=-1.0), ">= 0"),
])
def test_invalid_problems_are_rejected_with_a_clear_error(over, words):
    with pytest.raises(ValueError, match=words):
        FormationProblem(**base_kw(4, **over))


def test_reproducible_and_pure():
    rng = np.random.default_rng(5)
    p, X = planted(rng, 6)
    a = synthesize(p, np.random.default_rng(9), steps=2000)
    b = synthesize(p, np.random.default_rng(9), steps=2000)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not p.adjacency.flags.writeable and not p.d_sen.flags.writeable
    X0 = X.copy()
    annealing.anneal(p, X, np.random.default_rng(0), steps=100)
    np.testing.assert_array_equal(X, X0)
