"""Tests of the ACCG/TCCG MISDPs and their branch-and-bound (issue 4).

Oracles: brute-force enumeration over every Pi within the edge budget (removals included),
eigenvalue checks of every matrix inequality, and the objectives recomputed from A.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from base_station import misdp, reconfig, strategies
from base_station.bnb import BranchAndBound
from common.maths import graphs

TOL = 1e-7


def random_omegas(rng: np.random.Generator, n: int, s: int = 4, bad: int = 0) -> np.ndarray:
    """Omega_j(0) = inv(P_j): SPD covariances of varied scale; robot ``bad`` much worse."""
    out = []
    for j in range(n):
        M = rng.standard_normal((s, s))
        P = M @ M.T / s + rng.uniform(0.2, 2.0) * np.eye(s)
        P *= 10.0 ** rng.uniform(-0.5, 0.5)
        if j == bad:
            P *= rng.uniform(20.0, 100.0)  # deteriorated: far less information
        out.append(np.linalg.inv((P + P.T) / 2))
    return np.array(out)


def random_connected(rng: np.random.Generator, n: int) -> np.ndarray:
    """A random spanning tree, sometimes with one extra edge (so removals are possible)."""
    order = rng.permutation(n)
    adj = np.zeros((n, n), dtype=bool)
    for a in range(1, n):
        b = order[rng.integers(a)]
        adj[order[a], b] = adj[b, order[a]] = True
    if rng.random() < 0.5:
        i, j = np.nonzero(np.triu(~adj, 1))
        p = rng.integers(len(i))
        adj[i[p], j[p]] = adj[j[p], i[p]] = True
    return adj


def instance(kind: str, adjacency: np.ndarray, omega0: np.ndarray, robot: int = 0, n_e: int = 1,
             mu: float = 1e-3, eps: float = 1e-3) -> misdp.Instance:
    """The MISDP of a request with these fields (epoch 0, Metropolis weights, Tr(P) unused)."""
    req = reconfig.ReconfigRequest(robot, 0, adjacency, graphs.metropolis_weights(adjacency), omega0,
                                   np.zeros(adjacency.shape[0]), n_e, mu, eps)
    return misdp.Instance(kind, req)


def check_feasible(inst: misdp.Instance, A: np.ndarray, Pi: np.ndarray) -> None:
    """Every constraint of Section IV, PSD ones by eigenvalues."""
    n = inst.n
    assert Pi.dtype == bool and Pi.shape == (n, n)
    assert np.array_equal(Pi, Pi.T) and not Pi.diagonal().any()
    assert np.max(np.abs(A - A.T)) <= TOL
    assert np.allclose(A.sum(axis=1), 1.0, atol=TOL) and np.allclose(A.sum(axis=0), 1.0, atol=TOL)
    assert A.diagonal().min() >= inst.eps - TOL
    off = ~np.eye(n, dtype=bool)
    assert A[off].min() >= -TOL
    assert np.all(np.abs(A[off & ~Pi]) <= TOL), "weight outside the support of Pi"
    assert np.linalg.eigvalsh(A).min() >= -TOL, "A not PSD"
    conn = np.ones((n, n)) / n + (1 - inst.mu) * np.eye(n) - A
    assert np.linalg.eigvalsh(conn).min() >= -TOL, "connectivity LMI violated"
    changes = np.count_nonzero(np.triu(Pi != inst.adjacency, 1))
    assert changes <= inst.n_e
    # ||Pi - Abar||_F^2 <= 2 n_e with unit diagonals on both
    assert np.sum((Pi.astype(float) - inst.adjacency.astype(float)) ** 2) <= 2 * inst.n_e
    assert graphs.is_connected(Pi)


def recomputed(inst: misdp.Instance, A: np.ndarray) -> float:
    if inst.kind == "accg":
        return float(sum(A[inst.robot, j] * np.trace(inst.omega0[j]) for j in range(inst.n)))
    vals = []
    for j in range(inst.n):
        omega1 = sum(A[j, k] * inst.omega0[k] for k in range(inst.n))
        vals.append(np.trace(np.linalg.inv(omega1)))
    return float(np.mean(vals))


CASES = [(4, 1), (4, 2), (4, 3), (5, 1), (5, 2), (5, 3), (6, 1), (6, 2), (7, 1), (7, 2)]


@pytest.fixture(scope="module")
def solver():
    return BranchAndBound("small")


@pytest.mark.parametrize("kind", ["accg", "tccg"])
@pytest.mark.parametrize("n,n_e", CASES)
def test_bnb_equals_enumeration(solver, kind, n, n_e):
    rng = np.random.default_rng([n, n_e, kind == "tccg"])
    bad = int(rng.integers(n))
    adj = graphs.line_graph(n) if rng.random() < 0.4 else random_connected(rng, n)
    inst = instance(kind, adj, random_omegas(rng, n, bad=bad), robot=bad, n_e=n_e)
    ref = misdp.enumerate_solve(inst, fresh=False)
    res = solver.solve(inst, time_limit=60.0)
    assert ref.status == misdp.OPTIMAL and res.status == misdp.OPTIMAL, res.message
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    assert res.gap <= 1e-5
    for r in (ref, res):
        check_feasible(inst, r.A, r.Pi)
        assert r.objective == pytest.approx(recomputed(inst, r.A), rel=1e-10)


@pytest.mark.parametrize("leaf", ["barrier", "cvxpy"])
@pytest.mark.parametrize("kind", ["accg", "tccg"])
@pytest.mark.parametrize("n,n_e", [(4, 2), (5, 1), (5, 2), (6, 1)])
def test_each_leaf_equals_enumeration(kind, leaf, n, n_e):
    """The one search with either leaf solver finds the brute-force optimum."""
    rng = np.random.default_rng([41, n, n_e, kind == "tccg"])
    bad = int(rng.integers(n))
    inst = instance(kind, random_connected(rng, n), random_omegas(rng, n, bad=bad), robot=bad, n_e=n_e)
    ref = misdp.enumerate_solve(inst, fresh=False)
    res = BranchAndBound(leaf=leaf).solve(inst)
    assert ref.status == res.status == misdp.OPTIMAL, res.message
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    assert inst.minimize_sign() * (res.objective - res.bound) >= -1e-9 * abs(res.objective)
    assert res.extra["candidates"] == n * (n - 1) // 2 - int(inst.adjacency.sum()) // 2
    check_feasible(inst, res.A, res.Pi)


def test_fresh_and_compiled_support_sdp_agree():
    rng = np.random.default_rng(7)
    n = 5
    for kind in ("accg", "tccg"):
        inst = instance(kind, graphs.line_graph(n), random_omegas(rng, n, bad=1), robot=1)
        form = misdp.Formulation(n, 4, kind)
        form.set_instance(inst)
        iu, ju = np.triu_indices(n, 1)
        for Pi in list(misdp.candidate_adjacencies(inst.adjacency, 1))[:4]:
            if not graphs.is_connected(Pi):
                continue
            a = misdp.solve_fixed_fresh(inst, Pi)
            b = form.solve_support(Pi[iu, ju])
            assert a.value == pytest.approx(b.value, rel=1e-6)


@pytest.mark.parametrize("n,n_e", [(4, 1), (5, 1), (5, 2)])
def test_tccg_big_lmi_equals_small_lmis(n, n_e):
    rng = np.random.default_rng([11, n, n_e])
    inst = instance("tccg", graphs.line_graph(n), random_omegas(rng, n, bad=0), n_e=n_e)
    small = BranchAndBound("small").solve(inst)
    big = BranchAndBound("big").solve(inst)
    assert small.status == big.status == misdp.OPTIMAL
    assert big.objective == pytest.approx(small.objective, rel=1e-5)
    check_feasible(inst, big.A, big.Pi)
    # and the two forms agree on a fixed Pi too
    Pi = graphs.ring_graph(n)
    a = misdp.solve_fixed_fresh(inst, Pi, form="small")
    b = misdp.solve_fixed_fresh(inst, Pi, form="big")
    assert a.value == pytest.approx(b.value, rel=1e-6)


def test_connectivity_is_a_matrix_inequality():
    """A disconnected support admits doubly stochastic PSD weights, but never the LMI."""
    rng = np.random.default_rng(3)
    n = 5
    Pi = graphs.from_edges(n, [(0, 1), (1, 2), (3, 4)])
    inst = instance("tccg", Pi, random_omegas(rng, n))
    assert misdp.solve_fixed_fresh(inst, Pi).status == "infeasible"
    # Metropolis weights on it satisfy every elementwise constraint but not the LMI
    W = graphs.metropolis_weights(Pi)
    assert "connectivity LMI violated" in misdp.violations(inst, W, Pi)


def test_infeasible_when_budget_cannot_reconnect(solver):
    rng = np.random.default_rng(5)
    n = 6
    adj = graphs.from_edges(n, [(0, 1), (2, 3), (4, 5)])  # three components, needs two edges
    for kind in ("accg", "tccg"):
        inst = instance(kind, adj, random_omegas(rng, n), n_e=1)
        assert solver.solve(inst).status == misdp.INFEASIBLE
        assert misdp.enumerate_solve(inst, fresh=False).status == misdp.INFEASIBLE
    # with two edges it can, and must add exactly the bridging ones
    inst = instance("tccg", adj, random_omegas(rng, n), n_e=2)
    res = solver.solve(inst)
    ref = misdp.enumerate_solve(inst, fresh=False)
    assert res.status == ref.status == misdp.OPTIMAL
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    check_feasible(inst, res.A, res.Pi)


def test_limits_give_honest_status(solver):
    rng = np.random.default_rng(9)
    n = 7
    inst = instance("tccg", graphs.line_graph(n), random_omegas(rng, n, bad=3), n_e=2)
    res = solver.solve(inst, node_limit=3)
    assert res.status == misdp.FEASIBLE
    assert res.nodes == 3
    assert res.bound <= res.objective + 1e-9 and res.gap >= 0
    check_feasible(inst, res.A, res.Pi)
    full = solver.solve(inst)
    assert full.status == misdp.OPTIMAL
    assert res.bound <= full.objective * (1 + 1e-6) and full.objective <= res.objective * (1 + 1e-6)


def _line_request(seed: int, robot: int, epoch: int, n_e: int, n: int = 6) -> reconfig.ReconfigRequest:
    """A reconfiguration request on a line of n robots with Metropolis weights, robot ``robot`` bad."""
    rng = np.random.default_rng(seed)
    adj = graphs.line_graph(n)
    return reconfig.ReconfigRequest(robot=robot, epoch=epoch, adjacency=adj, weights=graphs.metropolis_weights(adj),
                                      omega0=random_omegas(rng, n, bad=robot),
                                      trace_P_prev=rng.uniform(1, 2, n), n_e=n_e)


@pytest.mark.parametrize("name", ["accg", "tccg"])
def test_strategy_interface(name):
    req = _line_request(seed=13, robot=4, epoch=10, n_e=1)
    strat = strategies.make_strategy(name, time_limit=10.0, tccg_form="small")
    out = strat.reconfigure(req)
    assert out.status == reconfig.OPTIMAL and out.usable
    assert out.adjacency.dtype == bool and not out.adjacency.diagonal().any()
    assert graphs.check_weights(out.weights, out.adjacency) == []
    assert graphs.edge_changes(req.adjacency, out.adjacency) == 1
    enum = strategies.make_strategy(name, method="enumerate").reconfigure(req)
    assert out.objective == pytest.approx(enum.objective, rel=1e-5)
    # infeasible request: the result carries no plan
    bad = graphs.from_edges(req.n, [(0, 1), (2, 3), (4, 5)])
    out = strat.reconfigure(reconfig.ReconfigRequest(4, 10, bad, graphs.metropolis_weights(bad),
                                                       req.omega0, req.trace_P_prev, n_e=1))
    assert out.status == reconfig.INFEASIBLE and out.adjacency is None and not out.usable


def test_common_does_not_import_cvxpy():
    code = ("import sys, common.maths.graphs, base_station.reconfig, base_station.strategies; "
            "assert 'cvxpy' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------------------------
# Laplacian barrier leaf (base_station.laplacian) against the cvxpy + Clarabel formulation
# ----------------------------------------------------------------------------------------------

LEAF_TOL = 1e-6  # relative agreement of the barrier leaf with cvxpy + Clarabel


def random_support(rng: np.random.Generator, n: int, extra: int) -> np.ndarray:
    adj = random_connected(rng, n)
    i, j = np.nonzero(np.triu(~adj & ~np.eye(n, dtype=bool), 1))
    for p in rng.choice(len(i), size=min(extra, len(i)), replace=False):
        adj[i[p], j[p]] = adj[j[p], i[p]] = True
    return adj


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_barrier_leaf_matches_cvxpy(kind):
    """Fixed-support optimum, feasibility and certified lower bound on random supports."""
    from base_station.laplacian import LaplacianLeaf
    rng = np.random.default_rng([21, kind == "tccg"])
    for trial in range(8):
        n = int(rng.integers(4, 9))
        bad = int(rng.integers(n))
        Pi = random_support(rng, n, int(rng.integers(0, 4)))
        inst = instance(kind, Pi, random_omegas(rng, n, bad=bad), robot=bad)
        ref = misdp.solve_fixed_fresh(inst, Pi)
        sol = LaplacianLeaf(kind, inst.omega0, bad, inst.mu, inst.eps).solve(Pi)
        assert ref.status == sol.status == "optimal", (trial, sol.message)
        assert sol.value == pytest.approx(ref.value, rel=LEAF_TOL, abs=1e-9)
        assert sol.lower <= sol.value
        assert sol.lower <= ref.value + LEAF_TOL * abs(ref.value)
        # the certificate is limited by round-off of inv(M) near the boundary (about 1e-7 to
        # 1e-6 relative on degenerate ACCG optima); the primal value is far more accurate
        assert (sol.value - sol.lower) <= 1e-5 * abs(sol.value)
        assert misdp.violations(inst, sol.A, Pi, tol=1e-9) == []
        check_feasible(inst, sol.A, Pi)
        assert inst.minimize_sign() * misdp.objective(inst, sol.A) == pytest.approx(sol.value, rel=1e-12)


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_barrier_certificate_bounds_other_supports(kind):
    """const + 0.5 sum_{e in S} min(0, rho_e) from one support H bounds v(S) for any S."""
    from base_station.laplacian import LaplacianLeaf
    rng = np.random.default_rng([22, kind == "tccg"])
    n = 6
    iu, ju = np.triu_indices(n, 1)
    for _ in range(3):
        bad = int(rng.integers(n))
        H = random_support(rng, n, 1)
        inst = instance(kind, H, random_omegas(rng, n, bad=bad), robot=bad)
        leaf = LaplacianLeaf(kind, inst.omega0, bad, inst.mu, inst.eps)
        sol = leaf.solve(H)
        assert sol.status == "optimal"
        for _ in range(4):
            S = random_support(rng, n, int(rng.integers(0, 5)))
            ref = misdp.solve_fixed_fresh(inst, S)
            bound = sol.const + 0.5 * np.minimum(0.0, sol.rho[S[iu, ju]]).sum()
            assert bound <= ref.value + 1e-7 * max(1.0, abs(ref.value))
        # on H itself the bound is the leaf's lower bound
        assert sol.const + 0.5 * np.minimum(0.0, sol.rho[H[iu, ju]]).sum() == pytest.approx(sol.lower)


def test_barrier_infeasibility_certificate():
    """A support whose best lambda_2 is below mu: phase 1 proves it, cvxpy agrees, and the
    certificate also rules out the subgraphs (and says nothing wrong about a feasible one)."""
    from base_station.laplacian import LaplacianLeaf
    rng = np.random.default_rng(23)
    n = 8
    om = random_omegas(rng, n, bad=2)
    path = graphs.line_graph(n)
    lam2_max = np.tan(np.pi / (2 * n)) ** 2  # best lambda_2 of a path with lambda_max <= 1
    iu, ju = np.triu_indices(n, 1)
    for kind in ("accg", "tccg"):
        inst = instance(kind, path, om, robot=2, mu=1.2 * lam2_max)
        leaf = LaplacianLeaf(kind, om, 2, inst.mu, inst.eps)
        sol = leaf.solve(path)
        assert sol.status == "infeasible"
        assert misdp.solve_fixed_fresh(inst, path).status == "infeasible"
        assert sol.cert0 + 0.5 * np.maximum(0.0, sol.cert[path[iu, ju]]).sum() < 0
        # just below the path's limit it is feasible, and agrees with cvxpy
        ok = instance(kind, path, om, robot=2, mu=0.9 * lam2_max)
        sol = LaplacianLeaf(kind, om, 2, ok.mu, ok.eps).solve(path)
        ref = misdp.solve_fixed_fresh(ok, path)
        assert sol.status == ref.status == "optimal"
        assert sol.value == pytest.approx(ref.value, rel=LEAF_TOL, abs=1e-9)
        check_feasible(ok, sol.A, path)


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_bnb_root_infeasible_by_margin(kind):
    """The previous line graph violates the connectivity margin (mu above its best lambda_2),
    some one-edge additions meet it: B&B == enumeration (cvxpy), and a margin no graph within
    the budget meets gives INFEASIBLE from both."""
    rng = np.random.default_rng([24, kind == "tccg"])
    n = 8
    mu = 1.3 * np.tan(np.pi / (2 * n)) ** 2
    om = random_omegas(rng, n, bad=5)
    inst = instance(kind, graphs.line_graph(n), om, robot=5, n_e=1, mu=mu)
    ref = misdp.enumerate_solve(inst, fresh=False)
    res = BranchAndBound().solve(inst)
    assert ref.status == res.status == misdp.OPTIMAL, res.message
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    check_feasible(inst, res.A, res.Pi)
    hard = instance(kind, graphs.line_graph(n), om, robot=5, n_e=1, mu=0.3)
    assert BranchAndBound().solve(hard).status == misdp.INFEASIBLE
    assert misdp.enumerate_solve(hard, fresh=False).status == misdp.INFEASIBLE


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_barrier_bnb_equals_cvxpy_bnb(kind):
    """The two leaf solvers inside the same search give the same optimum (n = 8, n_e = 1, 2)."""
    rng = np.random.default_rng([25, kind == "tccg"])
    for n_e in (1, 2):
        n = 8
        bad = int(rng.integers(n))
        inst = instance(kind, random_connected(rng, n), random_omegas(rng, n, bad=bad),
                              robot=bad, n_e=n_e)
        a = BranchAndBound(leaf="barrier").solve(inst)
        b = BranchAndBound(leaf="cvxpy").solve(inst)
        assert a.status == b.status == misdp.OPTIMAL
        assert a.objective == pytest.approx(b.objective, rel=1e-5)
        # bound: lower for TCCG (minimized), upper for ACCG (maximized)
        assert inst.minimize_sign() * (a.objective - a.bound) >= -1e-9 * abs(a.objective)
        assert a.gap <= 1e-5
        check_feasible(inst, a.A, a.Pi)


def test_bnb_n_e_1_equals_leaf_enumeration_larger_n():
    """n = 12 and 16, n_e = 1: B&B == the best of every one-edge addition solved by the
    barrier leaf (the optimum itself is cross-checked against cvxpy)."""
    from base_station.laplacian import LaplacianLeaf
    rng = np.random.default_rng(26)
    for n in (12, 16):
        bad = int(rng.integers(n))
        om = random_omegas(rng, n, bad=bad)
        inst = instance("tccg", graphs.line_graph(n), om, robot=bad, n_e=1)
        leaf = LaplacianLeaf("tccg", om, bad, inst.mu, inst.eps)
        best = min(leaf.solve(Pi).value for Pi in misdp.candidate_adjacencies(inst.adjacency, 1)
                   if graphs.edge_changes(inst.adjacency, Pi) == 1 and graphs.is_connected(Pi))
        res = BranchAndBound().solve(inst)
        assert res.status == misdp.OPTIMAL
        assert res.objective == pytest.approx(best, rel=1e-6)
        assert misdp.solve_fixed_fresh(inst, res.Pi).value == pytest.approx(res.objective, rel=1e-5)
        check_feasible(inst, res.A, res.Pi)
        assert res.nodes < len(list(misdp.candidate_adjacencies(inst.adjacency, 1)))


def test_barrier_leaf_rejects_big_form():
    with pytest.raises(ValueError):
        BranchAndBound("big", leaf="barrier")
    assert BranchAndBound("big").leaf == "cvxpy"


def test_strategy_leaf_option():
    req = _line_request(seed=27, robot=2, epoch=3, n_e=2)
    a = strategies.make_strategy("tccg", leaf="barrier").reconfigure(req)
    b = strategies.make_strategy("tccg", leaf="cvxpy").reconfigure(req)
    assert a.status == b.status == reconfig.OPTIMAL
    assert a.objective == pytest.approx(b.objective, rel=1e-5)
    assert a.extra["method"] == "bnb" and a.gap <= 1e-5
    with pytest.raises(ValueError):
        strategies.make_strategy("tccg", leaf="mosek")
