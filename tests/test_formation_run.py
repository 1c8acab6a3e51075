"""Robots that move: formation synthesis in a run (issue 5, phase 2).

The base station synthesizes positions after each reconfiguration and puts them into the plan
(never an infeasible formation); robots move toward them at most max_speed * dt per epoch and
report their poses; the target senses from the reported poses; the run record holds the
trajectories.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from base_station import formation as fm
from base_station.formation_planner import FormationPlanner, initial_formation_positions
from common.errors import ConfigError
from common.maths import graphs
from common.scenario import config
from common.scenario.layout import initial_positions, line_positions
from common.wire.keys import Keys
from common.wire.messages import Heartbeat, Measurement, Plan
from orchestration.engine import run_in_memory
from orchestration.resolve import resolve
from orchestration.rundb import deterministic_contents, loads
from robot_agent.node import RobotNode

KEYS = Keys()


def moving(T=150, every=40, speed=20.0, **formation):
    f = {"synthesize": True, "initial": "synthesized", "max_speed": speed, "steps": 8000}
    f.update(formation)
    return config.load(overrides={"time": {"T": T}, "deterioration": {"every": every}, "formation": f})


def poses(db) -> np.ndarray:
    """(T, n, 3) trajectories from the run record."""
    return np.stack([db.per_epoch(c) for c in ("px", "py", "pz")], axis=-1)


@pytest.fixture(scope="module")
def greedy_run():
    s = moving()
    return s, run_in_memory(s)


# ---------------------------------------------------------------- configuration


def test_formation_config_defaults_and_errors():
    f = config.load().formation  # the paper presets synthesize formations
    assert ((f.synthesize, f.initial, f.max_speed, f.steps, f.w_centroid, f.w_motion)
            == (True, "line", 5.0, 20000, 0.0, 0.0))
    f = config.Scenario().formation  # the bare defaults do not
    assert (f.synthesize, f.initial) == (False, "line")
    for over, field in [({"initial": "circle"}, "formation.initial"), ({"max_speed": 0.0}, "formation.max_speed"),
                        ({"steps": 0}, "formation.steps"), ({"max_restarts": -1}, "formation.max_restarts"),
                        ({"w_motion": -1.0}, "formation.w_motion"), ({"synthesize": 1}, "formation.synthesize"),
                        ({"refuse_long_links": "yes"}, "formation.refuse_long_links")]:
        with pytest.raises(ConfigError) as err:
            config.load(overrides={"formation": over})
        assert err.value.field == field


# ---------------------------------------------------------------- one robot's motion


def test_robot_moves_at_most_max_step_per_epoch_and_stops_at_its_goal():
    s = config.load(overrides={"team": {"n": 3, "L": 0}, "formation": {"max_speed": 10.0}})  # 1 m per epoch
    node = RobotNode(1, s)
    start = node.pose.copy()
    goal = start + np.array([3.0, 4.0, 0.0])  # 5 m away
    positions = line_positions(s)
    positions[1] = goal
    adj = graphs.line_graph(3)
    node.on_message(KEYS.plan, Plan(1, 1, adj, graphs.metropolis_weights(adj), positions), 0.0)
    R = np.eye(4)
    track = []
    for k in range(8):
        out = node.on_message(KEYS.measurement(1), Measurement(k, 1, None, R, 1), 0.0)
        hb = [m for _, m in out if isinstance(m, Heartbeat)][0]
        track.append(hb.pose)
    track = np.array(track)
    steps = np.linalg.norm(np.diff(track, axis=0), axis=1)
    np.testing.assert_allclose(track[0], start)  # plan activates at epoch 1
    assert np.all(steps <= 1.0 + 1e-12)
    np.testing.assert_allclose(track[6], goal)  # 5 epochs of 1 m after activation
    np.testing.assert_allclose(track[7], goal)
    # a later plan without positions keeps the goal: the robot stays
    node.on_message(KEYS.plan, Plan(2, 9, adj, graphs.metropolis_weights(adj), None), 0.0)
    out = node.on_message(KEYS.measurement(1), Measurement(9, 1, None, R, 2), 0.0)
    np.testing.assert_allclose([m for _, m in out if isinstance(m, Heartbeat)][0].pose, goal)


# ---------------------------------------------------------------- whole team in memory


def test_initial_formation_is_synthesized_for_the_line_graph(greedy_run):
    s, run = greedy_run
    with pytest.raises(ConfigError, match="formation.start_positions"):
        initial_positions(s)  # a node given an unresolved scenario says so instead of annealing
    X = initial_positions(resolve(s))
    assert not np.allclose(X, line_positions(s))
    f = s.formation
    target = np.array([s.prior.x0[0], s.prior.x0[1], s.target.altitude])
    p = fm.FormationProblem(graphs.line_graph(s.n), f.d_s, f.d_mc, s.sensing.d_sen_vector(s.n), f.box_min,
                            f.box_max, target, np.ones(s.n, bool))
    assert fm.violations(p, X) == []
    np.testing.assert_allclose(poses(run.db)[0], X)  # the robots start there
    again, _ = initial_formation_positions(s)
    np.testing.assert_array_equal(again, X)  # the launcher's resolution is the synthesis itself


def test_robots_reach_planned_positions_and_the_record_holds_trajectories(greedy_run):
    s, run = greedy_run
    db = run.db
    traj = poses(db)
    T, n = s.time.T, s.n
    assert traj.shape == (T, n, 3) and np.all(np.isfinite(traj))
    step = s.formation.max_speed * s.time.dt
    moves = np.linalg.norm(np.diff(traj, axis=0), axis=2)
    assert np.all(moves <= step + 1e-9)
    assert moves.max() > 0.5 * step  # they do move
    plans = db.plans()
    moved = [p for p in plans[1:] if p["positions"] is not None]
    assert len(moved) == len(plans) - 1 == 3  # every event got a feasible formation
    for p, nxt in zip(plans[1:], plans[2:] + [None]):
        goal = loads(p["positions"])
        adj = loads(p["adjacency"]).astype(bool)
        f = s.formation
        D = np.linalg.norm(goal[:, None] - goal[None], axis=2)
        iu = np.triu_indices(n, 1)
        assert np.all(D[iu] >= f.d_s - 1e-9) and np.all(D[adj] <= f.d_mc + 1e-9)
        assert np.all(goal >= np.array(f.box_min) - 1e-9) and np.all(goal <= np.array(f.box_max) + 1e-9)
        k0 = p["activate_at"]
        start = traj[k0 - 1]
        arrive = k0 + math.ceil(float(np.max(np.linalg.norm(goal - start, axis=1))) / step)
        end = T if nxt is None else nxt["activate_at"]
        assert arrive < end
        np.testing.assert_allclose(traj[arrive:end], np.broadcast_to(goal, (end - arrive, n, 3)), atol=1e-9)
    # the planner's own record: feasible, and must-see trackers kept the target estimate in range
    results = run.base.formation.results
    assert [k for k, _ in results] == [e["k"] for e in db.events()]
    assert all(r.feasible and r.violations == [] for _, r in results)


def test_sensing_follows_the_reported_poses(greedy_run):
    s, run = greedy_run
    db = run.db
    traj = poses(db)
    truth = np.array([r[2:5] for r in db.table("truth", "k")])
    sensed = np.zeros((s.time.T, s.n), dtype=bool)
    for k, i, flag, *_ in db.table("measurements"):
        sensed[k, i] = bool(flag)
    # epoch k is sensed from the pose reported at k - 1 (the start formation for k = 0)
    before = np.concatenate([initial_positions(resolve(s))[None], traj[:-1]])
    expected = np.linalg.norm(before - truth[:, None, :], axis=2) <= s.sensing.d_sen_vector(s.n)
    np.testing.assert_array_equal(sensed, expected)
    assert 0 < sensed.sum() < sensed.size or sensed.all()
    np.testing.assert_array_equal(db.per_epoch("sensed").astype(bool), sensed)


def test_moving_run_is_reproducible_and_survives_the_wire_codec(tmp_path):
    s = moving(T=90, every=30)
    a = run_in_memory(s, tmp_path / "a.db")
    b = run_in_memory(s, tmp_path / "b.db", roundtrip=True)
    np.testing.assert_array_equal(poses(a.db), poses(b.db))
    a.db.commit(), b.db.commit()
    assert deterministic_contents(tmp_path / "a.db") == deterministic_contents(tmp_path / "b.db")


def test_infeasible_formation_is_never_sent():
    """Six robots pairwise >= 5 m apart do not fit a 6 m x 6 m x 0.2 m box (at most four do)."""
    s = moving(T=45, every=30, box_min=[-3.0, -3.0, 4.9], box_max=[3.0, 3.0, 5.1], initial="line",
               steps=500, max_restarts=1)
    run = run_in_memory(s)
    (event,) = run.db.events()
    assert event["plan_ver"] == 1 and "formation infeasible" in event["message"]
    assert run.db.plans()[1]["positions"] is None
    traj = poses(run.db)
    np.testing.assert_array_equal(traj, np.broadcast_to(line_positions(s), traj.shape))  # nobody moved
    (k, res), = run.base.formation.results
    assert k == 30 and res.status == fm.INFEASIBLE and res.violations


def test_static_team_without_synthesis():
    s = config.load(overrides={"time": {"T": 40}, "deterioration": {"every": 20},
                               "formation": {"synthesize": False, "initial": "line"}})
    run = run_in_memory(s)
    assert run.base.formation is None
    assert all(p["positions"] is None for p in run.db.plans())
    traj = poses(run.db)
    np.testing.assert_array_equal(traj, np.broadcast_to(line_positions(s), traj.shape))


# ---------------------------------------------------------------- the planner on its own


def heartbeat(i, pose, sensed, trace=1.0, x=(10.0, 0.0, 0.0, 2.0)):
    return Heartbeat(0, i, 1.0, np.eye(4), np.array(x, float), trace * np.eye(4), np.array(pose, float), 0, sensed)


def test_planner_uses_poses_sensing_and_the_best_estimate():
    s = config.load(overrides={"team": {"n": 4}, "formation": {"steps": 4000, "w_motion": 0.1}})
    planner = FormationPlanner(s)
    start = line_positions(s)
    hbs = {i: heartbeat(i, start[i], sensed=i < 2, trace=1.0 + i, x=(5.0 + i, 0, 0, 2)) for i in range(4)}
    adj = graphs.line_graph(4)
    adj[0, 3] = adj[3, 0] = True
    X = planner(adj, hbs, 7)
    assert X is not None and "feasible" in planner.last_message
    (k, res), = planner.results
    assert k == 7 and res.feasible
    target = np.array([5.0, 0.0, s.target.altitude])  # robot 0 has the smallest Tr(P)
    assert np.all(np.linalg.norm(X[:2] - target, axis=1) <= s.sensing.d_sen_vector(4)[:2] + 1e-9)
    np.testing.assert_allclose(planner.results[0][1].positions, X)


def test_planner_returns_none_and_says_why():
    s = config.load(overrides={"team": {"n": 4}, "sensing": {"d_sen": 2.0}})
    planner = FormationPlanner(s)
    start = line_positions(s)
    # three must-see trackers pairwise >= d_s = 5 apart within 2 m of the target: impossible
    hbs = {i: heartbeat(i, start[i], sensed=True) for i in range(4)}
    assert planner(graphs.line_graph(4), hbs, 3) is None
    assert "formation infeasible" in planner.last_message and "no formation exists" in planner.last_message
    assert planner(graphs.line_graph(4), {0: hbs[0]}, 4) is None  # missing heartbeats
    assert "unusable" in planner.last_message


# ---------------------------------------------------------------- links longer than d_mc


def test_links_longer_than_d_mc_are_refused():
    """Greedy adds an edge between two robots of the initial line, >= 15 m > d_mc = 10 m apart."""
    static = {"synthesize": False, "initial": "line"}
    base = {"time": {"T": 60}, "deterioration": {"every": 30}, "reconfig": {"strategy": "greedy"}, "formation": static}
    free = run_in_memory(config.load(overrides=base))
    cut = run_in_memory(config.load(overrides={**base, "formation": {**static, "refuse_long_links": True}}))
    (plan,) = [p for p in cut.db.plans() if p["ver"] == 1]
    added = np.argwhere(np.triu(loads(plan["adjacency"]).astype(bool) & ~graphs.line_graph(6)))
    (i, j), = added.tolist()
    k0 = plan["activate_at"]
    assert cut.db.counters()["robot_refused"] == 2 * (60 - k0)  # both ends, every epoch from k0
    assert free.db.counters()["robot_refused"] == 0
    assert j not in cut.robots[i].neigh and i not in cut.robots[j].neigh
    a, b = free.db.per_epoch("trace_P"), cut.db.per_epoch("trace_P")
    np.testing.assert_array_equal(a[:k0], b[:k0])
    assert not np.allclose(a[k0:], b[k0:])
    assert cut.db.counters()["robot_missing"] == 0  # nobody waited for a refused link


def test_synthesized_formations_keep_every_link_in_range():
    s = moving(T=100, every=30, speed=1000.0, refuse_long_links=True)  # robots jump in one epoch
    run = run_in_memory(s)
    assert len(run.db.plans()) == 4 and all(p["positions"] is not None for p in run.db.plans()[1:])
    assert run.db.counters()["robot_refused"] == 0


def test_resolve_falls_back_to_the_line_when_no_start_formation_is_found(monkeypatch, caplog):
    import base_station.formation_planner as planner

    s = config.load(overrides={"formation": {"initial": "synthesized"}, "team": {"n": 5}})
    monkeypatch.setattr(planner, "initial_formation_positions", lambda scenario: (None, "no feasible formation"))
    with caplog.at_level("WARNING"):
        r = resolve(s)
    assert r.formation.initial == "line" and not len(r.formation.start_positions)
    np.testing.assert_array_equal(initial_positions(r), line_positions(s))  # every node starts on the line
    assert "starting from the line" in caplog.text


def test_resolve_prints_the_resolved_scenario_for_nodes_started_by_hand(capsys):
    import json

    from orchestration import resolve as resolve_mod

    assert resolve_mod.main(["--scenario", "paper-n5", "--T", "30"]) == 0
    s = config.Scenario.from_dict(json.loads(capsys.readouterr().out))
    assert s.time.T == 30 and s.team.n == 5 and s == resolve(s)  # resolving again changes nothing
