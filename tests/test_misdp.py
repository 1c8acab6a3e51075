"""Tests of the ACCG/TCCG MISDPs and their branch-and-bound (issue 4).

Oracles: brute-force enumeration over every Pi within the edge budget (removals included),
eigenvalue checks of every matrix inequality, and the objectives recomputed from A.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from base_station import misdp, strategies
from base_station.bnb import BranchAndBound
from common import graphs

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
    inst = misdp.Instance(kind, adj, random_omegas(rng, n, bad=bad), robot=bad, n_e=n_e)
    ref = misdp.enumerate_solve(inst, fresh=False)
    res = solver.solve(inst, time_limit=60.0)
    assert ref.status == misdp.OPTIMAL and res.status == misdp.OPTIMAL, res.message
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    assert res.gap <= 1e-5
    for r in (ref, res):
        check_feasible(inst, r.A, r.Pi)
        assert r.objective == pytest.approx(recomputed(inst, r.A), rel=1e-10)


def test_fresh_and_compiled_support_sdp_agree():
    rng = np.random.default_rng(7)
    n = 5
    for kind in ("accg", "tccg"):
        inst = misdp.Instance(kind, graphs.line_graph(n), random_omegas(rng, n, bad=1), robot=1)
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
    inst = misdp.Instance("tccg", graphs.line_graph(n), random_omegas(rng, n, bad=0), n_e=n_e)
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
    inst = misdp.Instance("tccg", Pi, random_omegas(rng, n))
    assert misdp.solve_fixed_fresh(inst, Pi).status == "infeasible"
    # Metropolis weights on it satisfy every elementwise constraint but not the LMI
    W = graphs.metropolis_weights(Pi)
    assert "connectivity LMI violated" in misdp.violations(inst, W, Pi)


def test_infeasible_when_budget_cannot_reconnect(solver):
    rng = np.random.default_rng(5)
    n = 6
    adj = graphs.from_edges(n, [(0, 1), (2, 3), (4, 5)])  # three components, needs two edges
    for kind in ("accg", "tccg"):
        inst = misdp.Instance(kind, adj, random_omegas(rng, n), n_e=1)
        assert solver.solve(inst).status == misdp.INFEASIBLE
        assert misdp.enumerate_solve(inst, fresh=False).status == misdp.INFEASIBLE
    # with two edges it can, and must add exactly the bridging ones
    inst = misdp.Instance("tccg", adj, random_omegas(rng, n), n_e=2)
    res = solver.solve(inst)
    ref = misdp.enumerate_solve(inst, fresh=False)
    assert res.status == ref.status == misdp.OPTIMAL
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    check_feasible(inst, res.A, res.Pi)


def test_limits_give_honest_status(solver):
    rng = np.random.default_rng(9)
    n = 7
    inst = misdp.Instance("tccg", graphs.line_graph(n), random_omegas(rng, n, bad=3), n_e=2)
    res = solver.solve(inst, node_limit=3)
    assert res.status == misdp.FEASIBLE
    assert res.nodes == 3
    assert res.bound <= res.objective + 1e-9 and res.gap >= 0
    check_feasible(inst, res.A, res.Pi)
    full = solver.solve(inst)
    assert full.status == misdp.OPTIMAL
    assert res.bound <= full.objective * (1 + 1e-6) and full.objective <= res.objective * (1 + 1e-6)


@pytest.mark.parametrize("name", ["accg", "tccg"])
def test_strategy_interface(name):
    rng = np.random.default_rng(13)
    n = 6
    adj = graphs.line_graph(n)
    req = strategies.ReconfigRequest(robot=4, epoch=10, adjacency=adj,
                                     weights=graphs.metropolis_weights(adj),
                                     omega0=random_omegas(rng, n, bad=4),
                                     trace_P_prev=rng.uniform(1, 2, n), n_e=1)
    strat = strategies.make_strategy(name, time_limit=10.0, tccg_form="small")
    out = strat.reconfigure(req)
    assert out.status == strategies.OPTIMAL and out.usable
    assert out.adjacency.dtype == bool and not out.adjacency.diagonal().any()
    assert graphs.check_weights(out.weights, out.adjacency) == []
    assert graphs.edge_changes(adj, out.adjacency) == 1
    enum = strategies.make_strategy(name, method="enumerate").reconfigure(req)
    assert out.objective == pytest.approx(enum.objective, rel=1e-5)
    # infeasible request: the result carries no plan
    bad = graphs.from_edges(n, [(0, 1), (2, 3), (4, 5)])
    out = strat.reconfigure(strategies.ReconfigRequest(4, 10, bad, graphs.metropolis_weights(bad),
                                                       req.omega0, req.trace_P_prev, n_e=1))
    assert out.status == strategies.INFEASIBLE and out.adjacency is None and not out.usable


def test_common_does_not_import_cvxpy():
    code = "import sys, common.graphs, base_station.strategies; assert 'cvxpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
