"""The solvers validate their input and answer honestly (issue 14, item 6).

Oracles: brute-force enumeration over every graph within the edge budget (cvxpy + Clarabel, one
SDP per graph, removals included), eigenvalue checks of every constraint, and closed forms (the
best lambda_2 of a path under lambda_max(L) <= 1 is tan^2(pi / 2n)).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from base_station import misdp, reconfig, strategies
from base_station.bnb import BranchAndBound
from base_station.laplacian import LaplacianLeaf, LeafSolution
from common.maths import graphs
from tests.test_misdp import check_feasible, instance, random_connected, random_omegas

NAMES = ["greedy", "accg", "tccg"]
N = 5


def good_request(seed: int = 1, n: int = N, **fields) -> reconfig.ReconfigRequest:
    rng = np.random.default_rng(seed)
    adj = graphs.line_graph(n)
    base = dict(robot=2, epoch=7, adjacency=adj, weights=graphs.metropolis_weights(adj),
                omega0=random_omegas(rng, n, bad=2), trace_P_prev=rng.uniform(1.0, 2.0, n), n_e=1)
    base.update(fields)
    return reconfig.ReconfigRequest(**base)


def strategy(name):
    return strategies.make_strategy(name) if name == "greedy" else strategies.make_strategy(name, time_limit=20.0)


def _omega(change):
    om = good_request().omega0.copy()
    change(om)
    return om


def _adj(change):
    adj = graphs.line_graph(N)
    change(adj)
    return adj


def _set(a, idx, v):
    a[idx] = v


INDEFINITE = np.diag([1.0, 1.0, 1.0, -1.0])
# (case id, request fields, text the message must contain)
BAD = [
    ("omega indefinite", dict(omega0=_omega(lambda om: _set(om, 2, 5.0 * INDEFINITE))), "omega0: not positive"),
    ("omega negative definite", dict(omega0=_omega(lambda om: _set(om, 2, -om[2]))), "omega0: not positive"),
    ("omega all negative definite", dict(omega0=-good_request().omega0), "omega0: not positive"),
    ("omega not symmetric", dict(omega0=_omega(lambda om: _set(om, (1, 0, 1), om[1, 0, 1] + 0.5))),
     "omega0: not symmetric for robots [1]"),
    ("omega nan", dict(omega0=_omega(lambda om: _set(om, (3, 0, 0), np.nan))), "omega0: not finite for robots [3]"),
    ("omega inf", dict(omega0=_omega(lambda om: _set(om, (0, 1, 1), np.inf))), "omega0: not finite for robots [0]"),
    ("omega one missing", dict(omega0=good_request().omega0[:N - 1]), "omega0: shape"),
    ("omega not square", dict(omega0=good_request().omega0[:, :, :3]), "omega0: shape"),
    ("omega ragged", dict(omega0=[np.eye(4)] * (N - 1) + [np.eye(3)]), "omega0: not a rectangular array"),
    ("adjacency asymmetric", dict(adjacency=_adj(lambda a: _set(a, (0, 2), True))),
     "adjacency: not symmetric at [(0, 2)]"),
    ("adjacency self-loop", dict(adjacency=_adj(lambda a: _set(a, (1, 1), True))),
     "adjacency: self-loops at robots [1]"),
    ("adjacency not boolean", dict(adjacency=graphs.line_graph(N) * 0.5), "adjacency: entries other than 0/1"),
    ("adjacency not square", dict(adjacency=np.zeros((N, N - 1), bool)), "adjacency: shape (5, 4) is not square"),
    ("adjacency of another team size", dict(adjacency=graphs.line_graph(N + 1)), "omega0: shape"),
    ("adjacency of strings", dict(adjacency=np.array([["a"] * N] * N)), "adjacency: not numeric"),
    ("n_e negative", dict(n_e=-1), "n_e: -1 is negative"),
    ("n_e fractional", dict(n_e=1.5), "n_e: 1.5 is not an integer"),
    ("mu negative", dict(mu=-0.1), "mu: -0.1 is not in [0, 1)"),
    ("mu one", dict(mu=1.0), "mu: 1.0 is not in [0, 1)"),
    ("mu nan", dict(mu=float("nan")), "mu: nan is not in [0, 1)"),
    ("eps zero", dict(eps=0.0), "eps: 0.0 is not in (0, 1]"),
    ("eps above one", dict(eps=1.5), "eps: 1.5 is not in (0, 1]"),
    ("robot out of range", dict(robot=N), "robot: 5 is out of range [0, 5)"),
    ("robot negative", dict(robot=-1), "robot: -1 is out of range [0, 5)"),
    ("robot not an integer", dict(robot=1.0), "robot: 1.0 is not an integer"),
    ("trace_P_prev short", dict(trace_P_prev=np.ones(N - 1)), "trace_P_prev: shape (4,), expected (5,)"),
    ("trace_P_prev nan", dict(trace_P_prev=np.array([1.0, np.nan, 1.0, 1.0, 1.0])), "trace_P_prev: not finite"),
    ("weights wrong shape", dict(weights=np.eye(N - 1)), "weights: shape (4, 4), expected (5, 5)"),
]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("case,fields,text", BAD, ids=[b[0] for b in BAD])
def test_bad_request_is_an_error_naming_the_field(name, case, fields, text):
    req = good_request(**fields)
    out = strategy(name).reconfigure(req)  # never raises
    assert out.status == reconfig.ERROR and not out.usable, (case, out.status, out.message)
    assert out.adjacency is None and out.weights is None
    assert out.message.startswith("invalid request: ")
    assert text in out.message, out.message


def test_the_reported_indefinite_omega_no_longer_gives_a_negative_optimum():
    """On main the exact solvers answered OPTIMAL with a negative objective here."""
    req = good_request(omega0=_omega(lambda om: _set(om, 2, 5.0 * INDEFINITE)))
    for name in ("accg", "tccg"):
        for method in ("bnb", "enumerate"):
            out = strategies.make_strategy(name, method=method).reconfigure(req)
            assert out.status == reconfig.ERROR and "robots [2]" in out.message


def test_tccg_needs_positive_definite_omegas_accg_and_greedy_semidefinite():
    """A singular (PSD) Omega: TCCG cannot invert Delta_j for every feasible A, so it refuses;
    ACCG only uses traces and solves, in agreement with enumeration."""
    om = good_request().omega0.copy()
    om[3] = np.diag([1.0, 1.0, 1.0, 0.0])
    req = good_request(omega0=om)
    out = strategy("tccg").reconfigure(req)
    assert out.status == reconfig.ERROR
    assert "omega0: not positive definite for robots [3]" in out.message
    accg = strategy("accg").reconfigure(req)
    ref = strategies.make_strategy("accg", method="enumerate").reconfigure(req)
    assert accg.status == ref.status == reconfig.OPTIMAL
    assert accg.objective == pytest.approx(ref.objective, rel=1e-5)
    assert strategy("greedy").reconfigure(req).status == reconfig.OPTIMAL


def test_greedy_keeps_the_edge_budget():
    out = strategy("greedy").reconfigure(good_request(n_e=0))
    assert out.status == reconfig.UNCHANGED and not out.usable and "n_e = 0" in out.message
    out = strategy("greedy").reconfigure(good_request(n_e=1))
    assert out.status == reconfig.OPTIMAL and graphs.edge_changes(graphs.line_graph(N), out.adjacency) == 1


def test_several_problems_are_all_named_and_a_valid_request_has_none():
    assert reconfig.validate_request(good_request()) == []
    assert reconfig.validate_request(good_request(), positive_definite=True) == []
    problems = reconfig.validate_request(good_request(n_e=-2, mu=2.0, eps=0.0, robot=9))
    assert [p.split(":")[0] for p in problems] == ["robot", "n_e", "mu", "eps"]


def test_garbage_never_escapes_reconfigure():
    for fields in (dict(adjacency="not a matrix"), dict(adjacency=[[0, 1], [1]]), dict(omega0=None),
                   dict(trace_P_prev="x"), dict(n_e=None), dict(mu="0.1"), dict(eps=None),
                   dict(robot=None), dict(adjacency=np.zeros((1, 1), bool))):
        for name in NAMES:
            out = strategy(name).reconfigure(good_request(**fields))
            assert out.status == reconfig.ERROR and out.message.startswith("invalid request: "), (fields, out)


def test_near_symmetric_omega_is_accepted_and_symmetrized():
    """Round-off asymmetry (as left by an information update) is not an error."""
    om = good_request().omega0.copy()
    om[1, 0, 1] *= 1.0 + 1e-13
    out = strategy("tccg").reconfigure(good_request(omega0=om))
    ref = strategy("tccg").reconfigure(good_request())
    assert out.status == ref.status == reconfig.OPTIMAL
    assert out.objective == pytest.approx(ref.objective, rel=1e-9)


def test_validation_is_cheap():
    req = good_request(n=50)
    reconfig.validate_request(req, positive_definite=True)
    t0 = time.perf_counter()
    for _ in range(20):
        assert reconfig.validate_request(req, positive_definite=True) == []
    assert (time.perf_counter() - t0) / 20 < 0.01  # measured ~0.2 ms; a solve at n = 50 takes seconds


# ----------------------------------------------------------------------------------------------
# eps close to 1 (the crash of the barrier leaf's starting point), against brute force
# ----------------------------------------------------------------------------------------------

EPS_CASES = [(eps, n, n_e, seed) for eps in (0.75, 0.8, 0.9) for (n, n_e, seed) in ((4, 2, 0), (5, 1, 1), (5, 2, 2))]


@pytest.mark.parametrize("kind", ["accg", "tccg"])
@pytest.mark.parametrize("eps,n,n_e,seed", EPS_CASES)
def test_large_eps_agrees_with_brute_force(kind, eps, n, n_e, seed):
    rng = np.random.default_rng([31, seed, int(100 * eps), kind == "tccg"])
    bad = int(rng.integers(n))
    adj = graphs.line_graph(n) if seed == 1 else random_connected(rng, n)
    inst = instance(kind, adj, random_omegas(rng, n, bad=bad), robot=bad, n_e=n_e, eps=eps)
    ref = misdp.enumerate_solve(inst, fresh=False)
    res = BranchAndBound().solve(inst, time_limit=30.0)
    assert ref.status == res.status == misdp.OPTIMAL, res.message
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    assert res.extra["fallbacks"] == 0  # the barrier itself solved every support
    for r in (ref, res):
        check_feasible(inst, r.A, r.Pi)
        assert r.A.diagonal().min() >= eps - 1e-7


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_eps_near_one_where_only_dense_graphs_meet_the_margin(kind):
    """diag(A) >= eps leaves off-diagonal row sums <= 1 - eps, so lambda_2 <= n (1 - eps) / (n - 1):
    with eps = 0.99 and mu = 4e-3 the line (best lambda_2 (1 - eps)/2 * 2(1 - cos(pi/4)) ~ 3e-3)
    fails the margin and only additions that shorten it enough pass. B&B == brute force.

    The TCCG reference uses the big LMI: Clarabel fails (SolverError) on some of these infeasible
    supports in the small form, and the enumeration then answers ERROR (honest, but no oracle)."""
    rng = np.random.default_rng([32, kind == "tccg"])
    n = 4
    inst = instance(kind, graphs.line_graph(n), random_omegas(rng, n, bad=1), robot=1, n_e=2,
                          eps=0.99, mu=4e-3)
    ref = misdp.enumerate_solve(inst, form="big", fresh=False)
    res = BranchAndBound().solve(inst)
    assert ref.status == res.status == misdp.OPTIMAL, res.message
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    check_feasible(inst, res.A, res.Pi)
    assert misdp.solve_fixed_fresh(inst, inst.adjacency).status == "infeasible"  # the line itself fails


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_eps_one_is_infeasible_everywhere(kind):
    """eps = 1 forces A = I, whose lambda_2 = 0 < mu: INFEASIBLE from every solver and strategy."""
    rng = np.random.default_rng(33)
    inst = instance(kind, graphs.line_graph(N), random_omegas(rng, N), robot=0, n_e=1, eps=1.0)
    assert misdp.enumerate_solve(inst, fresh=False).status == misdp.INFEASIBLE
    assert BranchAndBound().solve(inst).status == misdp.INFEASIBLE
    assert BranchAndBound(leaf="cvxpy").solve(inst).status == misdp.INFEASIBLE
    out = strategies.make_strategy(kind).reconfigure(good_request(eps=1.0))
    assert out.status == reconfig.INFEASIBLE and not out.usable


# ----------------------------------------------------------------------------------------------
# A failing leaf falls back to cvxpy and the search still proves the optimum
# ----------------------------------------------------------------------------------------------


def _raise(*args, **kwargs):
    raise RuntimeError("leaf exploded")


@pytest.mark.parametrize("failure", [
    _raise,
    lambda *a, **k: None,
    lambda *a, **k: LeafSolution("error", message="barrier did not converge"),
], ids=["raises", "returns None", "returns error"])
@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_failing_leaf_falls_back_to_cvxpy(monkeypatch, kind, failure):
    rng = np.random.default_rng([34, kind == "tccg"])
    n = 5
    inst = instance(kind, random_connected(rng, n), random_omegas(rng, n, bad=3), robot=3, n_e=2)
    ref = misdp.enumerate_solve(inst, fresh=False)
    calls = []
    real = LaplacianLeaf.solve_support

    def flaky(self, sup, start=None, cutoff=float("inf")):
        calls.append(1)
        if len(calls) % 2 == 1:  # every other support fails, the root included
            return failure()
        return real(self, sup, start, cutoff)

    monkeypatch.setattr(LaplacianLeaf, "solve_support", flaky)
    res = BranchAndBound().solve(inst)
    assert ref.status == res.status == misdp.OPTIMAL, res.message
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    assert res.extra["fallbacks"] == (len(calls) + 1) // 2 >= 1
    check_feasible(inst, res.A, res.Pi)


def test_every_leaf_failing_still_gives_the_brute_force_optimum(monkeypatch):
    rng = np.random.default_rng(35)
    inst = instance("tccg", graphs.line_graph(N), random_omegas(rng, N, bad=0), n_e=1)
    monkeypatch.setattr(LaplacianLeaf, "solve_support", lambda *a, **k: _raise())
    res = BranchAndBound().solve(inst)
    ref = misdp.enumerate_solve(inst, fresh=False)
    assert res.status == misdp.OPTIMAL and res.objective == pytest.approx(ref.objective, rel=1e-5)
    assert res.extra["fallbacks"] == res.solves


# ----------------------------------------------------------------------------------------------
# mu exactly on a graph's lambda_2 bound: the boundary point is feasible, for every solver
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["accg", "tccg"])
@pytest.mark.parametrize("n,n_e", [(5, 0), (5, 1), (6, 1)])
def test_margin_on_the_bound_is_feasible_for_every_solver(kind, n, n_e):
    """mu = tan^2(pi / 2n), the best lambda_2 of a path: its one weighting meets the LMI (with
    equality), so the path is feasible. Barrier B&B (through its fallback), cvxpy B&B and
    brute force agree, and the answer passes the eigenvalue checks."""
    rng = np.random.default_rng([36, n, n_e, kind == "tccg"])
    mu = float(np.tan(np.pi / (2 * n)) ** 2)
    inst = instance(kind, graphs.line_graph(n), random_omegas(rng, n, bad=1), robot=1, n_e=n_e, mu=mu)
    ref = misdp.enumerate_solve(inst, fresh=False)
    barrier = BranchAndBound().solve(inst)
    cvx = BranchAndBound(leaf="cvxpy").solve(inst)
    assert ref.status == barrier.status == cvx.status == misdp.OPTIMAL, barrier.message
    assert barrier.objective == pytest.approx(ref.objective, rel=1e-5)
    assert cvx.objective == pytest.approx(ref.objective, rel=1e-5)
    for r in (ref, barrier, cvx):
        check_feasible(inst, r.A, r.Pi)
    assert barrier.extra["fallbacks"] >= 1  # the path itself, which has no interior point
    if n_e == 0:  # the path alone: its lambda_2 sits on the margin
        assert misdp.connectivity_margin(barrier.A, mu) == pytest.approx(0.0, abs=1e-7)


def test_leaf_on_the_bound_asks_for_the_fallback_and_just_above_it_is_infeasible():
    n = 5
    rng = np.random.default_rng(37)
    om = random_omegas(rng, n)
    path = graphs.line_graph(n)
    mu = float(np.tan(np.pi / (2 * n)) ** 2)
    on = LaplacianLeaf("tccg", om, 0, mu, 1e-3).solve(path)
    assert on.status == "error" and "margin" in on.message  # not "infeasible": the point is feasible
    above = instance("tccg", path, om, n_e=0, mu=mu * (1 + 1e-4))
    assert LaplacianLeaf("tccg", om, 0, above.mu, 1e-3).solve(path).status == "infeasible"
    assert misdp.enumerate_solve(above, fresh=False).status == misdp.INFEASIBLE
    assert BranchAndBound().solve(above).status == misdp.INFEASIBLE
