"""The team after a loss (issue 14): deterioration events after a robot's death reconfigure the
survivors, and the repair plan and the event plan compose."""

from __future__ import annotations

import numpy as np
import pytest

from base_station import live_team
from base_station.misdp import connectivity_margin
from base_station.reconfig import ReconfigRequest
from base_station.strategies import GreedyStrategy, MISDPStrategy
from common.maths import graphs
from common.scenario import config
from orchestration.engine import run_in_memory
from orchestration.rundb import loads

VICTIM = 2
EVENTS = [[100, 4], [150, 1]]


def _scenario(strategy: str):
    return config.load("paper", {"time": {"T": 200}, "reconfig": {"strategy": strategy},
                                 "deterioration": {"mode": "list", "events": EVENTS}})


@pytest.fixture(scope="module")
def runs():
    return {s: run_in_memory(_scenario(s), deaths={60: [VICTIM]}) for s in ("none", "greedy", "tccg")}


@pytest.mark.parametrize("strategy", ["greedy", "tccg"])
def test_events_after_a_death_reconfigure_the_survivors(runs, strategy):
    db = runs[strategy].db
    n = 6
    live = [i for i in range(n) if i != VICTIM]
    plans = {p["ver"]: p for p in db.plans()}
    events = {(e["k"], e["robot"]): e for e in db.events()}
    repair = events[(60, VICTIM)]
    assert (repair["strategy"], repair["status"]) == ("repair", "robot_lost")
    previous = loads(plans[repair["plan_ver"]]["adjacency"]).astype(bool)
    for k, robot in EVENTS:
        e = events[(k, robot)]
        assert e["status"] == "optimal", e["message"]
        assert e["plan_ver"] > 0
        p = plans[e["plan_ver"]]
        adj = loads(p["adjacency"]).astype(bool)
        W = loads(p["weights"])
        assert not adj[VICTIM].any() and W[VICTIM, VICTIM] == 1.0  # the dead robot stays isolated
        assert graphs.is_connected(adj[np.ix_(live, live)])
        assert graphs.edge_changes(previous[np.ix_(live, live)], adj[np.ix_(live, live)]) <= 1  # n_e = 1
        assert not graphs.check_weights(W, adj, tol=1e-6)
        assert p["activate_at"] == k + 1
        previous = adj
    # the dead robot has no estimates after its death; every survivor has every epoch
    est = db.per_epoch("trace_P")
    assert np.isnan(est[61:, VICTIM]).all()
    assert not np.isnan(est[:, live]).any()


@pytest.mark.parametrize("strategy", ["greedy", "tccg"])
def test_survivors_after_each_event_no_worse_than_no_reconfiguration(runs, strategy):
    live = [i for i in range(6) if i != VICTIM]
    worst = {}
    for s in ("none", strategy):
        tr = runs[s].db.per_epoch("trace_P")[:, live]
        m = np.max(tr, axis=1)
        worst[s] = [float(m[a + 1:b].max()) for a, b in ((100, 150), (150, 200))]
    for got, none in zip(worst[strategy], worst["none"]):
        assert got <= none * (1 + 1e-9), (worst, strategy)


def _request(rng, n: int, robot: int, adj: np.ndarray) -> ReconfigRequest:
    s = 4
    M = rng.normal(size=(n, s, s))
    omega0 = np.einsum("nij,nkj->nik", M, M) + 0.5 * np.eye(s)
    return ReconfigRequest(robot=robot, epoch=10, adjacency=adj, weights=graphs.metropolis_weights(adj),
                           omega0=omega0, trace_P_prev=rng.uniform(0.1, 1.0, n), n_e=1)


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_live_team_solve_equals_enumeration_over_the_survivors(kind):
    rng = np.random.default_rng(14)
    n, dead = 6, 3
    adj = graphs.line_graph(n)
    adj[dead, :] = adj[:, dead] = False
    adj[2, 4] = adj[4, 2] = True  # the repair around robot 3
    live = [i for i in range(n) if i != dead]
    req = _request(rng, n, robot=1, adj=adj)
    got = live_team.reconfigure_live(MISDPStrategy(kind), req, live)
    # the oracle: enumeration over every sub-team graph within the budget, built by hand
    idx = np.ix_(live, live)
    sub = ReconfigRequest(robot=live.index(1), epoch=10, adjacency=adj[idx],
                          weights=graphs.metropolis_weights(adj[idx]), omega0=req.omega0[live],
                          trace_P_prev=req.trace_P_prev[live], n_e=1)
    ref = MISDPStrategy(kind, method="enumerate").reconfigure(sub)
    assert got.status == ref.status == "optimal"
    assert got.objective == pytest.approx(ref.objective, rel=1e-5)
    assert not got.adjacency[dead].any() and got.weights[dead, dead] == 1.0
    # the optimum's weights need not be unique (ACCG weighs one row): the answer is feasible
    W = got.weights[idx]
    assert not graphs.check_weights(W, got.adjacency[idx], tol=1e-6)
    assert graphs.edge_changes(adj[idx], got.adjacency[idx]) <= 1
    assert connectivity_margin(W, 1e-3) >= -1e-6


def test_greedy_over_the_survivors_never_links_a_dead_robot():
    rng = np.random.default_rng(3)
    n = 5
    adj = graphs.line_graph(n)
    adj[0, :] = adj[:, 0] = False
    req = _request(rng, n, robot=4, adj=adj)
    req = ReconfigRequest(**{**req.__dict__, "trace_P_prev": np.array([0.0, 0.5, 0.4, 0.3, 0.9])})
    got = live_team.reconfigure_live(GreedyStrategy(), req, [1, 2, 3, 4])
    # robot 0 has the lowest Tr(P) but is dead; the lowest live non-neighbour of 4 is robot 2
    assert got.extra["added"] == [(4, 2)]
    assert not got.adjacency[0].any() and got.weights[0, 0] == 1.0
    assert got.adjacency[2, 4] and got.adjacency[4, 2]
