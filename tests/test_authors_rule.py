"""team.fusion = "authors" (common.maths.rules.AuthorsRule): the authors' consensus step against a
written-out loop, their read-out against its closed form, the self-loop after a reconfiguration
through a robot node, a whole run in memory, sensing.noise_free, and the config checks."""

import json

import numpy as np
import pytest

from common.errors import ConfigError
from common.maths import dynamics, graphs, rules
from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import Consensus, Heartbeat, Measurement, Plan
from orchestration.engine import run_in_memory
from robot_agent.node import RobotNode
from tests.conftest import random_connected_graph, random_spd

S, N = 4, 6
H = np.eye(S)
KEYS = Keys()


def authors_step_reference(W, omegas, qs, self_loop):
    """The authors' round written out: Omega_i + sum_{j != i, A_ij > 0} A_ij Omega_j, plus
    A_ii Omega_i once more with the self-loop; q likewise. Plain loops over the team."""
    n = W.shape[0]
    new_om, new_q = [], []
    for i in range(n):
        om, q = omegas[i].copy(), qs[i].copy()
        for j in range(n):
            if j != i and W[i, j] != 0:
                om = om + W[i, j] * omegas[j]
                q = q + W[i, j] * qs[j]
        if self_loop:
            om = om + W[i, i] * omegas[i]
            q = q + W[i, i] * qs[i]
        new_om.append(om)
        new_q.append(q)
    return new_om, new_q


@pytest.mark.parametrize("self_loop", [False, True])
def test_consensus_step_equals_the_written_out_rule(self_loop):
    rng = np.random.default_rng(1616 + self_loop)
    rule = rules.for_team("authors", S, N, H)
    for _ in range(5):
        _check_step_on_random_team(rng, rule, reconfigured=self_loop, self_loop=self_loop)


def _check_step_on_random_team(rng, rule, reconfigured: bool, self_loop: bool) -> None:
    """Every robot's step of ``rule`` (its terms for a ``reconfigured`` plan) on a random team and
    random data equals :func:`authors_step_reference` with or without the ``self_loop``."""
    W = graphs.metropolis_weights(random_connected_graph(rng, N))
    omegas = [random_spd(rng, S) for _ in range(N)]
    qs = [rng.standard_normal(S) for _ in range(N)]
    flat = [rule.layout.flat(omegas[j], qs[j]) for j in range(N)]
    want_om, want_q = authors_step_reference(W, omegas, qs, self_loop)
    for i in range(N):
        received = {j: flat[j] for j in range(N) if j != i and W[i, j] > 0}
        om, q = rule.layout.arrays(rule.combine(i, rule.terms(i, W[i], reconfigured), flat[i], received))
        np.testing.assert_allclose(om, want_om[i], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(q, want_q[i], rtol=1e-13, atol=1e-13)


def test_the_step_is_not_an_average_and_a_missing_neighbour_adds_nothing():
    rule = rules.for_team("authors", S, N, H)
    W = graphs.metropolis_weights(graphs.line_graph(N))  # robot 2: neighbours 1 and 3, weights 1/3
    ones = rule.layout.flat(np.eye(S), np.ones(S))
    out = rule.layout.arrays(rule.combine(2, rule.terms(2, W[2], False), ones, {1: ones, 3: ones}))
    np.testing.assert_allclose(out[0], (1 + 2 / 3) * np.eye(S))  # own weight 1, not A_ii = 1/3
    out = rule.layout.arrays(rule.combine(2, rule.terms(2, W[2], True), ones, {1: ones, 3: ones}))
    np.testing.assert_allclose(out[0], 2 * np.eye(S))  # 1 + 1/3 (self-loop) + 2/3
    out = rule.layout.arrays(rule.combine(2, rule.terms(2, W[2], False), ones, {1: ones}))  # 3 lost
    np.testing.assert_allclose(out[0], (1 + 1 / 3) * np.eye(S))


def test_round_zero_ignores_the_sensors_R_and_the_read_out_matches_its_closed_form():
    rng = np.random.default_rng(7)
    H2 = rng.standard_normal((2, S))
    rule = rules.for_team("authors", S, N, H2)
    x, P = rng.standard_normal(S), random_spd(rng, S) + np.eye(S)
    z, R = rng.standard_normal(2), random_spd(rng, 2) + 5 * np.eye(2)  # a deteriorated R: not used
    start = rule.start(0, x, P, z, R)
    om0, q0 = rule.layout.arrays(start.value)
    np.testing.assert_allclose(om0, H2.T @ H2, atol=1e-12)
    np.testing.assert_allclose(q0, H2.T @ z, atol=1e-12)
    np.testing.assert_allclose(start.omega0, np.linalg.inv(P) + N * H2.T @ H2, rtol=1e-10)
    assert np.all(start.x == x) and np.all(start.P == P)  # the prediction, held through the rounds
    blank = rule.layout.arrays(rule.start(0, x, P, None, R).value)
    assert not np.any(blank[0]) and not np.any(blank[1])
    # after some rounds: Omega, q anything; P = ((N P)^-1 + Omega)^-1 / N, x = (...)^-1 ((N P)^-1 x + q)
    omega, q = random_spd(rng, S), rng.standard_normal(S)
    x_post, P_post = rule.posterior(rule.layout.flat(omega, q), (x, P))
    info = np.linalg.inv(N * P) + omega
    np.testing.assert_allclose(P_post, np.linalg.inv(info) / N, rtol=1e-9)
    np.testing.assert_allclose(x_post, np.linalg.solve(info, np.linalg.solve(N * P, x) + q), rtol=1e-9)
    with pytest.raises(ValueError, match="prediction"):
        rule.posterior(rule.layout.flat(omega, q))


def test_a_robot_counts_itself_once_more_after_a_reconfiguration():
    """Robot 0 of a line of 4, L = 1: epoch 0 on the initial plan, epoch 1 on plan 1 (edges 0-1,
    0-2); the heartbeat's P against the read-out with the authors' sum computed by hand."""
    s = config.load(overrides={"team": {"n": 4, "L": 1, "fusion": "authors"}})
    node = RobotNode(0, s)
    z = np.array([10.0, 0.0, 1.57, 2.0])
    R = np.diag([3.0, 3.0, 0.3, 1.0])  # not the filter's R (= I)
    om1, q1 = 2.0 * np.eye(4), np.arange(4.0)
    W0 = node.plan.weights
    adj = np.array([[0, 1, 1, 0], [1, 0, 1, 0], [1, 1, 0, 1], [0, 0, 1, 0]], bool)
    W1 = graphs.metropolis_weights(adj)

    def expected(x, P, own, others):
        """others: (A_0j, Omega_j, q_j); round 0 of robot 0 is (I, z) (H = I, R = I)."""
        xp, Pp = dynamics.predict(x, P, s.target.u, s.time.dt, s.target.Q_matrix, s.target.model)
        omega = own * np.eye(4) + sum(a * om for a, om, _ in others)
        q = own * z + sum(a * qq for a, _, qq in others)
        info = np.linalg.inv(4 * Pp) + omega
        return np.linalg.inv(info) / 4, np.linalg.solve(info, np.linalg.solve(4 * Pp, xp) + q)

    hb = None
    node.on_message(KEYS.measurement(0), Measurement(0, 0, z, R, 0), 0.0)
    for _, m in node.on_message(KEYS.link(1, 0), Consensus.of_arrays(0, 0, 0, 1, 0, om1, q1), 0.0):
        hb = m if isinstance(m, Heartbeat) else hb
    P_want, x_want = expected(np.array(s.prior.x0), s.prior.P0_matrix, 1.0, [(W0[0, 1], om1, q1)])
    np.testing.assert_allclose(hb.P, P_want, rtol=1e-9)
    np.testing.assert_allclose(hb.x, x_want, rtol=1e-9)
    assert hb.trace_R == pytest.approx(np.trace(R))  # the real R is still reported
    x_prev, P_prev = hb.x.copy(), hb.P.copy()

    node.on_message(KEYS.plan, Plan(1, 1, adj, W1, None, "greedy", 0, 0), 0.0)
    node.on_message(KEYS.measurement(0), Measurement(1, 0, z, R, 1), 0.0)
    node.on_message(KEYS.link(1, 0), Consensus.of_arrays(1, 1, 0, 1, 0, om1, q1), 0.0)
    for _, m in node.on_message(KEYS.link(2, 0), Consensus.of_arrays(1, 1, 0, 2, 0, 0.5 * om1, 0.5 * q1), 0.0):
        hb = m if isinstance(m, Heartbeat) else hb
    assert hb.k == 1
    P_want, x_want = expected(x_prev, P_prev, 1.0 + W1[0, 0], [(W1[0, 1], om1, q1), (W1[0, 2], 0.5 * om1, 0.5 * q1)])
    np.testing.assert_allclose(hb.P, P_want, rtol=1e-9)
    np.testing.assert_allclose(hb.x, x_want, rtol=1e-9)


def _authors(**extra):
    o = {"team": {"n": 5, "L": 10, "fusion": "authors"}, "time": {"T": 30}, "deterioration": {"every": 8},
         "reconfig": {"strategy": "greedy"}, "run": {"seed": 4}}
    o.update(extra)
    return config.load(overrides=o)


def test_an_authors_run_in_memory_completes_with_finite_positive_traces():
    """Our synchronous form with the plain information read-out does not diverge (their traces
    go negative through the read-out left out here): every recorded Tr P and error is finite,
    Tr P positive, and the authors' over-counting makes it far smaller than the paper rule's."""
    s = _authors(sensing={"noise_free": True})
    db = run_in_memory(s).db
    tr, err = db.per_epoch("trace_P"), db.per_epoch("err")
    assert tr.shape == err.shape == (30, 5)
    assert np.all(np.isfinite(tr)) and np.all(tr > 0) and np.all(np.isfinite(err))
    assert len(db.plans()) > 1  # reconfigurations happened: the self-loop was in use
    paper = run_in_memory(s.replace(team={"fusion": "paper"})).db.per_epoch("trace_P")
    assert np.max(tr) < 0.1 * np.max(paper)


def test_noise_free_measurements_are_the_truth_and_leave_every_other_stream_alone():
    noisy, clean = run_in_memory(_authors()).db, run_in_memory(_authors(sensing={"noise_free": True})).db
    cols = noisy.columns("measurements")
    zc = cols.index("z")
    truth = clean.truth_states()
    sensed = [row for row in clean.table("measurements") if row[zc] is not None]
    assert len(sensed) > 50
    for row in sensed:
        np.testing.assert_allclose(np.array(json.loads(row[zc])), truth[row[cols.index("k")]], atol=1e-12)
    assert [(e["k"], e["robot"], e["trace_R_after"]) for e in noisy.events()] == \
        [(e["k"], e["robot"], e["trace_R_after"]) for e in clean.events()]


def test_config_accepts_authors_and_noise_free_and_names_the_field_otherwise():
    s = config.load(overrides={"team": {"fusion": "authors"}, "sensing": {"noise_free": True}})
    assert s.team.fusion == "authors" and s.sensing.noise_free
    assert "noise_free" not in config.load().to_dict()["sensing"]  # omitted at its default: old records unchanged
    assert config.Scenario.from_dict(s.to_dict()) == s
    with pytest.raises(ConfigError, match="team.fusion"):
        config.load(overrides={"team": {"fusion": "garbage"}})
    with pytest.raises(ConfigError, match="sensing.noise_free"):
        config.load(overrides={"sensing": {"noise_free": "yes"}})
    with pytest.raises(ValueError, match="unknown fusion rule"):
        rules.for_team("garbage", S, N, H)


def test_only_a_strategy_plan_starts_the_self_loop_and_a_repair_keeps_it():
    """A repair plan (around a dead robot) is not a reconfiguration: the authors' self-loop starts
    with the first strategy plan adopted and stays through later repairs."""
    s = config.load(overrides={"team": {"n": 4, "L": 1, "fusion": "authors"}})
    node = RobotNode(0, s)
    R = np.eye(4)
    line = graphs.line_graph(4)
    W = graphs.metropolis_weights(line)

    def epoch(k: int, plan: Plan | None) -> dict:
        if plan is not None:
            node.on_message(KEYS.plan, plan, 0.0)
        node.on_message(KEYS.measurement(0), Measurement(k, 0, None, R, node.plans.known_ver), 0.0)
        own = dict(node.rounds._terms)[0]
        node.on_message(KEYS.link(1, 0), Consensus.of_arrays(node.plan.ver, k, 0, 1, 0, np.eye(4), np.zeros(4)), 0.0)
        return {"reconfigured": node.plans.reconfigured, "own": own}

    assert epoch(0, None) == {"reconfigured": False, "own": 1.0}
    assert epoch(1, Plan(1, 1, line, W, None, "repair", 3, 0)) == {"reconfigured": False, "own": 1.0}
    assert epoch(2, Plan(2, 2, line, W, None, "greedy", 2, 1)) == {"reconfigured": True, "own": 1.0 + W[0, 0]}
    assert epoch(3, Plan(3, 3, line, W, None, "repair", 3, 2)) == {"reconfigured": True, "own": 1.0 + W[0, 0]}


@pytest.mark.parametrize("switch", ["after_reconfiguration", "never", "always"])
def test_the_self_loop_switch_gives_the_written_out_step(switch):
    """team.authors_self_loop (issue 16's ablations): the step against the written-out rule with
    the self-loop on exactly when the switch says (after a reconfiguration: when the plan is one)."""
    rng = np.random.default_rng(1617)
    rule = rules.for_team("authors", S, N, H, self_loop=switch)
    for reconfigured in (False, True):
        loop = {"never": False, "always": True}.get(switch, reconfigured)
        _check_step_on_random_team(rng, rule, reconfigured=reconfigured, self_loop=loop)
    with pytest.raises(ValueError, match="self_loop"):
        rules.for_team("authors", S, N, H, self_loop="sometimes")


def test_the_self_loop_switch_is_omitted_at_its_default_and_checked():
    s = config.load(overrides={"team": {"fusion": "authors", "authors_self_loop": "never"}})
    assert s.to_dict()["team"]["authors_self_loop"] == "never"
    assert config.Scenario.from_dict(s.to_dict()) == s
    assert "authors_self_loop" not in config.load(overrides={"team": {"fusion": "authors"}}).to_dict()["team"]
    assert RobotNode(0, s).rule.self_loop == "never"
    with pytest.raises(ConfigError, match="team.authors_self_loop"):
        config.load(overrides={"team": {"fusion": "authors", "authors_self_loop": "sometimes"}})
    with pytest.raises(ConfigError, match="team.authors_self_loop.*only the authors"):
        config.load(overrides={"team": {"authors_self_loop": "always"}})


def test_the_keep_strategy_resends_the_plan_and_only_turns_the_self_loop_on():
    """Ablation b: strategy keep sends, at every event, a plan of the initial graph and weights
    without positions; the robots adopt it as a reconfiguration, so the authors' own term gains
    A_ii and nothing else changes (formation synthesis on, yet no positions)."""
    s = _authors(reconfig={"strategy": "keep"}, formation={"synthesize": True})
    run = run_in_memory(s)
    plans = run.db.plans()
    events = run.db.events()
    assert len(events) >= 3 and len(plans) == len(events) + 1  # the initial plan, then one per event
    first, sent = plans[0], plans[1:]
    for p in sent:
        assert p["strategy"] == "keep" and p["positions"] in (None, "null")
        assert json.loads(p["adjacency"]) == json.loads(first["adjacency"])
        np.testing.assert_allclose(json.loads(p["weights"]), json.loads(first["weights"]), atol=1e-12)
    W = np.array(json.loads(first["weights"]))
    for robot in run.robots:
        assert robot.plans.reconfigured and robot.plan.ver == len(sent)
        terms = dict(robot.rule.terms(robot.id, robot.plan.weights[robot.id], robot.plans.reconfigured))
        assert terms == pytest.approx({j: (1 + W[robot.id, j] if j == robot.id else W[robot.id, j])
                                       for j in np.flatnonzero(W[robot.id])})
    # the same sequence under none: no plan, and the robots never count themselves twice
    none = run_in_memory(s.replace(reconfig={"strategy": "none"}))
    assert len(none.db.plans()) == 1 and not any(r.plans.reconfigured for r in none.robots)
    k = events[0]["k"] + 1  # the first plan's epoch: the same runs before it, more information after
    keep_tr, none_tr = run.db.per_epoch("trace_P"), none.db.per_epoch("trace_P")
    assert np.all(keep_tr[:k] == none_tr[:k]) and np.all(keep_tr[k:] < none_tr[k:])
