"""Robot node logic on its own: message filtering, buffering and round deadlines."""

import numpy as np

from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import Consensus, Heartbeat, Measurement, Plan
from robot_agent.node import RobotNode

KEYS = Keys()


def realtime(n=4, L=2):
    return config.load(overrides={"team": {"n": n, "L": L}, "run": {"mode": "realtime", "round_timeout": 0.05}})


def measurement(k, robot, plan_ver=-1, s=None):
    return Measurement(k, robot, np.array([10.0, 0.0, 1.57, 2.0]), np.diag([0.5, 0.5, 0.05, 0.2]), plan_ver)


def cons(node, sender, l, k=0, ver=0, receiver=None):
    return Consensus.of_arrays(ver, k, l, sender, node.id if receiver is None else receiver, np.eye(4), np.zeros(4))


def test_robot_sends_only_to_neighbours_and_drops_non_neighbours():
    node = RobotNode(1, realtime())  # line 0-1-2-3: neighbours 0 and 2
    out = node.on_message(KEYS.measurement(1), measurement(0, 1), 0.0)
    assert sorted(k for k, _ in out) == [KEYS.link(1, 0), KEYS.link(1, 2)]
    assert node.on_message(KEYS.link(3, 1), cons(node, 3, 0), 0.0) == []
    assert node.stats["non_neighbour"] == 1
    assert node.on_message(KEYS.link(0, 2), cons(node, 0, 0, receiver=2), 0.0) == []
    assert node.stats["wrong_receiver"] == 1


def test_round_waits_for_every_neighbour_then_advances():
    node = RobotNode(1, realtime())
    node.on_message(KEYS.measurement(1), measurement(0, 1), 0.0)
    assert node.on_message(KEYS.link(0, 1), cons(node, 0, 0), 0.001) == []
    out = node.on_message(KEYS.link(2, 1), cons(node, 2, 0), 0.002)
    assert node.l == 1 and {m.l for _, m in out} == {1}


def test_early_messages_are_buffered_and_stale_ones_dropped():
    node = RobotNode(1, realtime())
    node.on_message(KEYS.measurement(1), measurement(0, 1), 0.0)
    node.on_message(KEYS.link(0, 1), cons(node, 0, 1), 0.0)  # round 1 before round 0 is done
    assert node.l == 0
    node.on_message(KEYS.link(0, 1), cons(node, 0, 0), 0.0)
    out = node.on_message(KEYS.link(2, 1), cons(node, 2, 0), 0.0)
    assert node.l == 1  # round 1 from 0 was buffered; still waiting for 2
    out = node.on_message(KEYS.link(2, 1), cons(node, 2, 1), 0.0)
    assert any(isinstance(m, Heartbeat) for _, m in out) and not node.in_epoch
    node.on_message(KEYS.link(2, 1), cons(node, 2, 0), 0.0)
    assert node.stats["stale"] == 1


def test_deadline_uses_own_value_for_a_missing_neighbour():
    node = RobotNode(1, realtime(L=1))
    node.on_message(KEYS.measurement(1), measurement(0, 1), 0.0)
    om0 = node.information()[0].copy()
    node.on_message(KEYS.link(0, 1), Consensus.of_arrays(0, 0, 0, 0, 1, 2 * np.eye(4), np.ones(4)), 0.01)
    # the deadline is the end of round 0's slot: stamp 0 + (0 + 2) slots of consensus_budget (0.8) / rate_hz (10)
    # / (L + 1) = 0.04 s each, with L = 1
    assert node.on_tick(0.0799) == []  # before the deadline nothing happens
    out = node.on_tick(0.0801)
    hb = [m for _, m in out if isinstance(m, Heartbeat)][0]
    assert hb.missing == 1 and node.stats["missing"] == 1
    assert (hb.rounds, hb.fates) == (1, "0:0;2:R") and abs(hb.epoch_time - 0.0801) < 1e-12
    w = node.plan.weights[1]
    om_expected = (w[1] + w[2]) * om0 + w[0] * 2 * np.eye(4)
    np.testing.assert_allclose(np.linalg.inv(hb.P), om_expected, rtol=1e-10)


def test_plan_activates_at_its_epoch_and_lockstep_waits_for_it():
    s = config.load(overrides={"team": {"n": 4, "L": 1}})
    node = RobotNode(0, s)
    adj = np.array([[0, 1, 1, 0], [1, 0, 1, 0], [1, 1, 0, 1], [0, 0, 1, 0]], bool)
    from common.maths import graphs

    plan = Plan(1, 1, adj, graphs.metropolis_weights(adj), None, "greedy", 0, 0)
    # epoch 0 needs plan 0 only
    out = node.on_message(KEYS.measurement(0), measurement(0, 0, plan_ver=0), 0.0)
    assert [k for k, _ in out] == [KEYS.link(0, 1)]
    node.on_message(KEYS.link(1, 0), Consensus.of_arrays(0, 0, 0, 1, 0, np.eye(4), np.zeros(4)), 0.0)
    # epoch 1 requires plan 1: the robot waits until it has it
    assert node.on_message(KEYS.measurement(0), measurement(1, 0, plan_ver=1), 0.0) == []
    out = node.on_message(KEYS.plan, plan, 0.0)
    assert node.plan.ver == 1 and sorted(k for k, _ in out) == [KEYS.link(0, 1), KEYS.link(0, 2)]


def test_rounds_through_the_codec_are_handled_as_the_messages_sent():
    """A neighbour's round decoded from bytes (the Zenoh path) and the message itself (in
    memory) lead to the same steps, on good, early, stale, misaddressed and odd-sized values alike."""
    from common.wire import codec

    a, b = RobotNode(1, realtime(L=2)), RobotNode(1, realtime(L=2))
    rng = np.random.default_rng(3)
    steps = [("meas", measurement(0, 1))]
    for k in range(3):
        for l in range(2):
            for sender in (3, 0, 2):  # 3 is no neighbour of 1 on the line
                om = np.eye(4) * (1 + rng.random())
                steps.append(("cons", Consensus.of_arrays(0, k, l, sender, 1, om, rng.standard_normal(4), 0.5)))
        steps.append(("cons", Consensus.of_arrays(0, k, 0, 0, 2, np.eye(4), np.zeros(4))))  # not for robot 1
        steps.append(("cons", Consensus.of_arrays(0, k, 1, 2, 1, np.eye(3), np.zeros(3))))  # another state size
        steps.append(("cons", Consensus.of_arrays(1, k, 1, 0, 1, np.eye(4), np.zeros(4))))  # another plan version
        steps.append(("meas", measurement(k + 1, 1)))
    for kind, m in steps:
        key = KEYS.measurement(1) if kind == "meas" else KEYS.link(m.sender, 1)
        out_a, out_b = a.on_message(key, m, 0.0), b.on_message(key, codec.decode(codec.encode(m)), 0.0)
        assert [(key, codec.encode(x)) for key, x in out_a] == [(key, codec.encode(x)) for key, x in out_b]
    assert a.stats == b.stats
    assert a.stats["wrong_receiver"] == 3 and a.stats["wrong_rule"] == 3 and a.stats["non_neighbour"] > 0
    assert a.x.tobytes() == b.x.tobytes() and a.P.tobytes() == b.P.tobytes()
    hybrid = RobotNode(1, config.load(overrides={"team": {"n": 4, "L": 2, "fusion": "hybrid"}}))
    assert hybrid.on_message(KEYS.link(0, 1), codec.decode(codec.encode(cons(hybrid, 0, 0))), 0.0) == []
    assert hybrid.stats["wrong_rule"] == 1


def test_a_plan_version_that_never_comes_is_waited_for_once_not_every_epoch():
    """A measurement naming a plan this robot never gets (the target took the version from an ack
    corrupted on its way: seen after a fuzz burst, when every later epoch of the team then waited
    the full lockstep timeout, 1 epoch/s): epoch k waits the timeout, later epochs naming that
    version start at once; a newer version is waited for again, and a plan that does come is
    adopted as ever."""
    s = config.load(overrides={"team": {"n": 4, "L": 1}, "run": {"lockstep_timeout": 1.0}})
    node = RobotNode(0, s)
    link = KEYS.link(0, 1)

    def finish_round(k, ver=0):
        return node.on_message(KEYS.link(1, 0), Consensus.of_arrays(ver, k, 0, 1, 0, np.eye(4), np.zeros(4)), 0.0)

    assert [k for k, _ in node.on_message(KEYS.measurement(0), measurement(0, 0, plan_ver=0), 0.0)] == [link]
    finish_round(0)
    assert node.on_message(KEYS.measurement(0), measurement(1, 0, plan_ver=2 ** 31), 10.0) == []  # waits
    assert node.on_tick(10.99) == []
    out = node.on_tick(11.0)  # the wait ran out: epoch 1 goes on with plan 0
    assert [k for k, _ in out] == [link] and node.stats["plan_waits_expired"] == 1 and node.plan.ver == 0
    finish_round(1)
    for k in (2, 3):  # the same version named again: no wait
        assert [key for key, _ in node.on_message(KEYS.measurement(0), measurement(k, 0, plan_ver=2 ** 31),
                                                  20.0 + k)] == [link]
        finish_round(k)
    assert node.stats["plan_waits_expired"] == 1
    # a version newer than the one given up is waited for, and adopted when it comes
    assert node.on_message(KEYS.measurement(0), measurement(4, 0, plan_ver=2 ** 31 + 1), 30.0) == []
    adj = np.array([[0, 1, 1, 0], [1, 0, 1, 0], [1, 1, 0, 1], [0, 0, 1, 0]], bool)
    from common.maths import graphs

    out = node.on_message(KEYS.plan, Plan(2 ** 31 + 1, 4, adj, graphs.metropolis_weights(adj), None, "greedy", 0, 0),
                          30.1)
    assert node.plan.ver == 2 ** 31 + 1 and sorted(k for k, _ in out) == [KEYS.link(0, 1), KEYS.link(0, 2)]
    assert node.stats["plan_waits_expired"] == 1


def test_a_lockstep_robot_keeps_the_counters_it_always_kept():
    """Counters that exist only once what they count happened are not in a normal run's record
    (a lockstep run database records what it recorded before)."""
    from orchestration.engine import run_in_memory

    res = run_in_memory(config.load("paper-n5", {"time": {"T": 20}}))
    names = {k for (k,) in res.db.conn.execute("SELECT name FROM counters") if k.startswith("robot_")}
    assert "robot_plan_waits_expired" not in names and "robot_late_plans" in names


def test_a_rejoining_robot_does_not_seed_from_a_corrupted_heartbeat():
    """A restarted robot starts its filter from the first teammate heartbeat it hears; one whose
    covariance is of another size, or not finite (a fuzz burst's), or whose epoch is past the run,
    is ignored and counted, not taken (a 3x3 P would break every later update)."""
    s = config.load(overrides={"team": {"n": 4, "L": 1}})
    node = RobotNode(2, s, rejoin=True)
    pose = np.array([0.0, 0.0, 5.0])
    bad = [Heartbeat(5, 1, 1.0, np.eye(4), np.zeros(4), np.eye(3), pose, 0, True),
           Heartbeat(5, 1, 1.0, np.eye(4), np.zeros(4), np.full((4, 4), np.nan), pose, 0, True),
           Heartbeat(5, 1, 1.0, np.eye(4), np.full(4, np.inf), np.eye(4), pose, 0, True),
           Heartbeat(10 ** 6, 1, 1.0, np.eye(4), np.zeros(4), np.eye(4), pose, 0, True)]
    for hb in bad:
        node.on_message(KEYS.heartbeat(1), hb, 0.0)
    assert not node.seeded and node.stats["ignored"] == len(bad)
    good = Heartbeat(5, 1, 1.0, np.eye(4), np.arange(4.0), 2 * np.eye(4), pose, 0, True)
    node.on_message(KEYS.heartbeat(1), good, 0.0)
    assert node.seeded and np.array_equal(node.x, np.arange(4.0)) and np.array_equal(node.P, 2 * np.eye(4))


def test_a_robot_that_missed_epochs_predicts_through_them():
    """A robot frozen past its lease and continued (SIGSTOP, a paused VM) takes the next
    measurement 120 epochs on. It predicted one step from its old posterior, with that
    posterior's covariance, and joined the team's consensus at 2 m of error claiming Tr(P) = 0.06
    (every teammate dragged off with it). Each missed epoch is a prediction without a measurement:
    with F = diag(1, 1, 1, 0) the covariance after m steps is F P F + (m - 1) F Q F + Q (closed
    form), whatever the mean did."""
    s = config.load(overrides={"team": {"n": 4, "L": 0}, "run": {"mode": "lockstep"}})
    node = RobotNode(1, s)
    for k in range(3):
        node.on_message(KEYS.measurement(1), Measurement(k, 1, None, np.eye(4), -1), 0.0)
    assert node.k == 2 and "missed_epochs" not in node.stats
    P2 = node.P.copy()
    F, Q = np.diag([1.0, 1.0, 1.0, 0.0]), s.target.Q_matrix
    m = 120
    node.on_message(KEYS.measurement(1), Measurement(2 + m, 1, None, np.eye(4), -1), 0.0)
    assert node.k == 2 + m and node.stats["missed_epochs"] == m - 1
    np.testing.assert_allclose(node.P, F @ P2 @ F + (m - 1) * F @ Q @ F + Q, rtol=1e-12, atol=1e-12)
    assert np.trace(node.P) > np.trace(P2) + (m - 1) * np.trace(F @ Q @ F) * 0.99
