"""A whole team in memory: accuracy, consistency, reconfiguration, reproducibility."""

import numpy as np

from common.maths import consensus, dynamics, graphs, kalman, metrics
from common.scenario import config
from orchestration.engine import run_in_memory
from orchestration.rundb import deterministic_contents, loads


def scenario(**overrides):
    return config.load(overrides=overrides)


def test_no_deterioration_tracks_within_bound_and_centralized_is_consistent():
    """T = 200 with no deterioration.

    Error bound: 1.5 m. A single measurement has sigma 0.71 m per axis (R0 = 0.5), the filter
    fuses many of them, so its error should stay under about two single-measurement sigmas.

    Consistency: the centralized filter's NEES averaged over the run over 20 independent runs
    (Monte Carlo, as Bar-Shalom's ANEES) lies within the chi-square 95 % band of a 20-run average
    (20 x 4 degrees of freedom). Averaging within one run alone would be compared with a band
    that assumes independent epochs, which filter errors are not.
    """
    runs = 20
    T = 200
    nees = np.zeros((runs, T))
    for seed in range(runs):
        s = scenario(deterioration={"mode": "none"}, time={"T": T}, run={"seed": seed},
                     team={"L": 15 if seed == 0 else 2})
        run = run_in_memory(s)
        nees[seed] = run.db.centralized_column("nees")
        if seed == 0:
            err = run.db.per_epoch("err")
            assert np.nanmax(err) < 1.5
            assert err.shape == (T, 6)
    lo, hi = metrics.nees_band(4, runs)
    anees = nees.mean(axis=0)  # Monte Carlo average at each epoch
    assert lo <= anees.mean() <= hi, (lo, anees.mean(), hi)
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert inside >= 0.9, inside  # 95 % expected


def test_greedy_events_give_one_plan_each_connected_within_budget_and_switch_on_time():
    s = scenario(time={"T": 160}, deterioration={"every": 30}, reconfig={"strategy": "greedy"})
    run = run_in_memory(s)
    db = run.db
    events = db.events()
    plans = db.plans()
    assert len(events) == len(range(30, 160, 30)) == 5
    assert len(plans) == 1 + len(events)  # the initial plan, then exactly one per event
    prev = graphs.line_graph(s.n)
    plan_ver = db.per_epoch("plan_ver")
    for e, p in zip(events, plans[1:]):
        assert e["plan_ver"] == p["ver"] and e["status"] == "optimal" and p["robot"] == e["robot"]
        assert p["epoch"] == e["k"] and p["activate_at"] == e["k"] + s.reconfig.plan_lead
        adj = loads(p["adjacency"]).astype(bool)
        assert graphs.is_connected(adj)
        assert graphs.edge_changes(prev, adj) == s.reconfig.n_e
        assert adj[e["robot"]].sum() == prev[e["robot"]].sum() + 1  # the edge touches the robot
        assert graphs.check_weights(loads(p["weights"]), adj) == []
        prev = adj
        # every tracker runs the new plan from its activation epoch on, none before
        k = p["activate_at"]
        assert np.all(plan_ver[k] == p["ver"])
        assert np.all(plan_ver[k - 1] < p["ver"])


def test_greedy_picks_the_lowest_trace_of_P_at_the_epoch_before():
    s = scenario(time={"T": 80}, deterioration={"mode": "list", "events": [[40, 0]]})
    run = run_in_memory(s)
    tr = run.db.per_epoch("trace_P")
    p = run.db.plans()[1]
    adj = loads(p["adjacency"]).astype(bool)
    added = [j for j in range(s.n) if adj[0, j] and not graphs.line_graph(s.n)[0, j]]
    candidates = [j for j in range(2, s.n)]
    assert added == [min(candidates, key=lambda j: tr[39, j])]


def test_same_seed_gives_identical_run_database(tmp_path):
    s = scenario(time={"T": 60}, deterioration={"every": 20}, run={"seed": 7})
    a, b = tmp_path / "a.sqlite", tmp_path / "b.sqlite"
    run_in_memory(s, a).db.close()
    run_in_memory(s, b).db.close()
    ca, cb = deterministic_contents(a), deterministic_contents(b)
    assert ca == cb
    assert len(ca["estimates"]) == 60 * 6 and len(ca["plans"]) == 3
    c = tmp_path / "c.sqlite"
    run_in_memory(s.replace(run={"seed": 8}), c).db.close()
    assert deterministic_contents(c)["estimates"] != ca["estimates"]


def test_distributed_team_equals_matrix_form_filter_on_the_same_measurements():
    """Oracle: the whole team's DKF written as matrix operations (eqs. 2-8), fed the recorded
    measurements and plans; the message-passing nodes must agree to round-off."""
    s = scenario(time={"T": 90}, deterioration={"every": 25})
    run = run_in_memory(s)
    db = run.db
    n, L = s.n, s.team.L
    meas = {(k, i): (sensed, z, R) for k, i, sensed, z, R, _ in db.table("measurements")}
    plans = db.plans()
    x = np.tile(np.array(s.prior.x0, float), (n, 1))
    P = np.tile(s.prior.P0_matrix, (n, 1, 1))
    H, Q, u = s.sensing.H_matrix, s.target.Q_matrix, s.target.u
    est = db.estimates()
    A = graphs.metropolis_weights(graphs.line_graph(n))
    for k in range(s.time.T):
        for p in plans:
            if p["ver"] > 0 and p["activate_at"] == k:
                A = loads(p["weights"])
        oms, qs = [], []
        for i in range(n):
            Bu = dynamics.input_matrix(x[i, 2], s.time.dt) @ u
            xp, Pp = kalman.predict(x[i], P[i], dynamics.F_DUBINS, Q, Bu)
            sensed, z, R = meas[(k, i)]
            if sensed:
                xp, Pp = kalman.update(xp, Pp, loads(z), H, loads(R))
            om, q = kalman.to_information(xp, Pp)
            oms.append(om)
            qs.append(q)
        oms, qs = consensus.consensus_rounds(A, np.stack(oms), np.stack(qs), L)
        for i in range(n):
            x[i], P[i] = kalman.from_information(oms[i], qs[i])
        np.testing.assert_allclose(est[k], x, rtol=1e-9, atol=1e-9)


def test_codec_roundtrip_bus_gives_the_same_run(monkeypatch):
    """Through the codec the robots get their neighbours' rounds decoded from bytes, as over
    Zenoh; in memory as the very objects sent: the same run."""
    from common.transport.base import InMemoryBus
    from common.wire.messages import Consensus
    from robot_agent.node import RobotNode

    s = scenario(time={"T": 40}, deterioration={"every": 15})
    a = run_in_memory(s)
    sent, got = [], []
    publish, on_message = InMemoryBus._publish, RobotNode.on_message
    monkeypatch.setattr(InMemoryBus, "_publish", lambda bus, key, msg: (
        sent.append(msg) if type(msg) is Consensus else None, publish(bus, key, msg))[1])
    monkeypatch.setattr(RobotNode, "on_message", lambda node, key, msg, now: (
        got.append(msg) if type(msg) is Consensus else None, on_message(node, key, msg, now))[1])
    b = run_in_memory(s, roundtrip=True)
    assert np.array_equal(a.db.estimates(), b.db.estimates())
    assert [p["ver"] for p in a.db.plans()] == [p["ver"] for p in b.db.plans()] and len(b.db.plans()) > 1
    # every consensus message reached its robot decoded from bytes, never as the object sent
    assert len(sent) > 1000 and sorted(m.sender for m in got) == sorted(m.sender for m in sent)
    assert not {id(m) for m in got} & {id(m) for m in sent}  # both lists hold theirs: no id reused
    for r in b.robots:
        assert r.stats["wrong_rule"] == r.stats["wrong_receiver"] == r.stats["non_neighbour"] == 0


def test_strategy_none_records_events_but_keeps_the_line():
    s = scenario(time={"T": 70}, deterioration={"every": 30}, reconfig={"strategy": "none"})
    db = run_in_memory(s).db
    assert [e["status"] for e in db.events()] == ["none", "none"]
    assert [p["ver"] for p in db.plans()] == [0]


def test_in_memory_cli_prints_the_summary(tmp_path, capsys):
    import run_cluster

    assert run_cluster.main(["--in-memory", "--T", "40", "--quiet", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for words in ("max Tr(P)", "max position error", "events handled", "plan versions"):
        assert words in out
    assert (tmp_path / "run.sqlite").exists() and (tmp_path / "summary.json").exists()
