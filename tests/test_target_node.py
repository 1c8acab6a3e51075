"""Target node logic on its own: lockstep pacing and sensing from the poses of the epoch before."""

import numpy as np

from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import Control, EpochAck, Heartbeat, Measurement
from target_sim.node import TargetNode

KEYS = Keys()


def hb(k, i, pose):
    return Heartbeat(k, i, 1.0, np.eye(4), np.zeros(4), np.eye(4), np.asarray(pose, float), 0, True)


def epochs(out):
    return sorted({m.k for _, m in out if isinstance(m, Measurement)})


def test_lockstep_waits_for_the_ack_and_every_heartbeat_in_either_order():
    s = config.load(overrides={"team": {"n": 3}})
    node = TargetNode(s)
    assert epochs(node.on_message(KEYS.control, Control("go"), 0.0)) == [0]
    far = [500.0, 0.0, 0.0]  # out of every sensing disc
    # the ack overtakes robot 2's heartbeat: epoch 1 must wait for it (its pose decides sensing)
    node.on_message(KEYS.heartbeat(0), hb(0, 0, [0, 0, 5]), 0.01)
    node.on_message(KEYS.heartbeat(1), hb(0, 1, [0, 0, 5]), 0.01)
    assert node.on_message(KEYS.ack, EpochAck(0, 0), 0.02) == []
    out = node.on_message(KEYS.heartbeat(2), hb(0, 2, far), 0.03)
    meas = {m.robot: m for _, m in out if isinstance(m, Measurement)}
    assert epochs(out) == [1] and meas[2].z is None and meas[0].z is not None


def test_a_heartbeat_that_never_comes_costs_one_grace_then_is_not_waited_for():
    s = config.load(overrides={"team": {"n": 3}, "run": {"lockstep_timeout": 0.5}})
    node = TargetNode(s)
    node.on_message(KEYS.control, Control("go"), 0.0)
    for i in (0, 1):
        node.on_message(KEYS.heartbeat(i), hb(0, i, [0, 0, 5]), 0.01)
    node.on_message(KEYS.ack, EpochAck(0, 0), 0.02)
    assert node.on_tick(0.3) == []
    assert epochs(node.on_tick(0.6)) == [1]  # grace = min(1 s, lockstep_timeout) after the ack
    node.on_message(KEYS.heartbeat(0), hb(1, 0, [0, 0, 5]), 0.7)
    # robot 2 is no longer awaited, and no plan can follow epoch 1 (no deterioration, nobody came
    # or went): epoch 2 starts at the last awaited heartbeat, without the ack
    assert epochs(node.on_message(KEYS.heartbeat(1), hb(1, 1, [0, 0, 5]), 0.71)) == [2]


def _run_epoch(node, k, n, t, ack_ver=None):
    """Every robot's heartbeat of k, then (optionally) the ack; returns what the target emitted."""
    out = []
    for i in range(n):
        out += node.on_message(KEYS.heartbeat(i), hb(k, i, [0, 0, 5]), t)
    if ack_ver is not None:
        out += node.on_message(KEYS.ack, EpochAck(k, ack_ver), t + 0.001)
    return out


def test_the_ack_is_awaited_only_after_an_epoch_that_a_plan_may_follow():
    """A plan follows only a deterioration or a node that came or went: then the next epoch waits
    for the ack and its measurements name the ack's plan version; otherwise the heartbeats suffice."""
    s = config.load(overrides={"team": {"n": 3}, "deterioration": {"mode": "none"}})
    node = TargetNode(s)
    node.on_message(KEYS.control, Control("go"), 0.0)
    assert epochs(_run_epoch(node, 0, 3, 0.1)) == [1]  # nothing happened at 0: no ack needed
    node.on_message(KEYS.control, Control("deteriorate", robot=1, value=1.0), 0.15)
    assert epochs(_run_epoch(node, 1, 3, 0.2)) == [2]  # applied at 2
    out = _run_epoch(node, 2, 3, 0.3)
    assert epochs(out) == []  # robot 1's sensor deteriorated at 2: a plan may follow
    out = node.on_message(KEYS.ack, EpochAck(2, 1), 0.31)
    assert epochs(out) == [3] and {m.plan_ver for _, m in out if isinstance(m, Measurement)} == {1}
    assert epochs(_run_epoch(node, 3, 3, 0.4)) == [4]  # and then the heartbeats suffice again
    # a robot's token comes and goes: the next epochs wait for the ack (a repair plan may come)
    node.on_liveliness(KEYS.alive("robot", 2), True, 0.45)
    for k in range(4, 4 + 4):
        assert epochs(_run_epoch(node, k, 3, 0.5 + k)) == []
        assert epochs(node.on_message(KEYS.ack, EpochAck(k, 1), 0.6 + k)) == [k + 1]
    assert epochs(_run_epoch(node, 8, 3, 9.0)) == [9]
    assert node.stats["acks_awaited"] == 5


def test_only_acks_in_epoch_order_name_a_plan_version():
    """The base station acks every epoch it closes, in order. A corrupted ack (a fuzz burst's:
    a stale epoch, plan version 2**31) used to set the version every later measurement named,
    so every robot waited the full timeout for a plan that never came, every epoch. Now an ack
    names a version only if it is newer than the last one taken and not ahead of the target's
    epoch; a late ack of the epoch before still does (the target had moved on without it)."""
    s = config.load(overrides={"team": {"n": 3}, "deterioration": {"mode": "none"}})
    node = TargetNode(s)
    node.on_message(KEYS.control, Control("go"), 0.0)
    assert epochs(_run_epoch(node, 0, 3, 0.1)) == [1]
    node.on_message(KEYS.ack, EpochAck(0, 1), 0.15)  # epoch 0's ack, once the target is at 1: taken
    node.on_message(KEYS.ack, EpochAck(0, 2 ** 31), 0.16)  # the same epoch again: a stale one
    node.on_message(KEYS.ack, EpochAck(10 ** 6, 2 ** 31), 0.17)  # ahead of the target
    node.on_message(KEYS.ack, EpochAck(-7, 2 ** 31), 0.18)
    out = _run_epoch(node, 1, 3, 0.2)
    assert {m.plan_ver for _, m in out if isinstance(m, Measurement)} == {1}
    node.on_message(KEYS.ack, EpochAck(2, 2), 0.25)  # the ack of the epoch in progress
    node.on_message(KEYS.ack, EpochAck(1, 2 ** 31), 0.26)  # older than the last taken
    out = _run_epoch(node, 2, 3, 0.3)
    assert {m.plan_ver for _, m in out if isinstance(m, Measurement)} == {2}


def test_gaussian_draws_equal_numpys_multivariate_normal_bit_for_bit():
    """The target's fast noise (one cached SVD factor per covariance) is numpy's draw exactly,
    and it uses the stream exactly as much: runs recorded before it are reproduced."""
    from common.maths.randomness import gaussian

    rs = np.random.default_rng(3)
    for t in range(200):
        d = int(rs.integers(1, 7))
        a = rs.standard_normal((d, d))
        cov = a @ a.T + 0.1 * np.eye(d) if t % 5 else np.diag(np.r_[0.0, np.ones(d - 1)])  # PD, or singular PSD
        r1, r2 = np.random.default_rng(t), np.random.default_rng(t)
        for _ in range(5):
            assert np.array_equal(r1.multivariate_normal(np.zeros(d), cov), gaussian(r2, cov))
        assert r1.random() == r2.random()


def test_presence_says_what_a_liveliness_change_means():
    from common.transport.base import Presence

    p = Presence()
    assert p.update("3", False) is None  # gone before ever seen: not a departure
    assert p.update("3", True) == "joined"
    assert p.update("3", False) == "left" and p.gone == {"3"}
    assert p.update("3", False) is None  # already gone
    assert p.update("3", True) == "returned" and not p.gone


def test_the_measurement_streams_are_the_seed_children_of_each_robot_and_made_in_linear_time():
    """Robot i's measurement noise comes from child 6 + i of SeedSequence(seed), whatever n; the
    target used to spawn those children once per robot (i + 7 spawns for robot i: quadratic in n),
    so a target node of n = 100 000 hung in its constructor for minutes."""
    import time

    from common.maths import randomness

    def reference(seed, i):  # the per-robot spawn the streams were made with
        idx = len(randomness._STREAMS) + i
        return np.random.default_rng(np.random.SeedSequence(seed).spawn(idx + 1)[idx])

    for seed in (0, 7):
        streams = randomness.robot_streams(seed, 9)
        assert [g.standard_normal(3).tolist() for g in streams] == \
            [reference(seed, i).standard_normal(3).tolist() for i in range(9)]
    assert randomness.robot_streams(3, 40)[5].random() == randomness.robot_streams(3, 6)[5].random()
    t0 = time.perf_counter()
    assert len(randomness.robot_streams(0, 20_000)) == 20_000
    assert time.perf_counter() - t0 < 5.0  # the per-robot spawn: 60 s for the first 5 400 robots here


def test_a_stop_stops_the_lockstep_epochs_at_once_and_is_logged(caplog):
    """A 'stop' (a rogue's, without an ACL) stopped only the epochs that waited for an ack: the
    heartbeat-paced ones went on, and a --no-auth run with 'rogue 2' at epoch 5 ran to epoch 51
    and stalled there with nothing logged."""
    s = config.load(overrides={"team": {"n": 3}, "deterioration": {"mode": "none"}})
    node = TargetNode(s)
    node.on_message(KEYS.control, Control("go"), 0.0)
    assert epochs(_run_epoch(node, 0, 3, 0.1)) == [1]
    with caplog.at_level("WARNING", logger="target_sim.node"):
        assert node.on_message(KEYS.control, Control("stop"), 0.15) == []
    assert "target: told to stop after epoch 1" in caplog.text
    assert epochs(_run_epoch(node, 1, 3, 0.2)) == []  # the heartbeats of 1 are in: still no epoch 2
    assert epochs(node.on_tick(60.0)) == []


def test_a_stop_while_the_target_resumes_starts_no_epoch():
    """A restarted target resuming after epoch K advanced to K + 1 once its grace was over, though
    a 'stop' had come meanwhile and the log said no epoch follows."""
    s = config.load(overrides={"team": {"n": 3}, "deterioration": {"mode": "none"}})
    node = TargetNode(s, resume_after=2)
    node.on_message(KEYS.control, Control("stop"), 0.0)
    assert epochs(node.on_tick(0.0) + node.on_tick(60.0)) == [] and node.k == 2


def test_a_realtime_target_frozen_for_seconds_resumes_its_clock_instead_of_a_burst():
    """A realtime target frozen for 5 s (SIGSTOP, then SIGCONT) emitted the 50 epochs due
    meanwhile one a turn of its loop, within milliseconds: no consensus round could run in any,
    and the recorder wrote them before their measurements came. Its clock resumes from now (the
    world it simulates paused with it); a lag within CATCH_UP_LIMIT is still caught up."""
    from target_sim import node as targetlib

    s = config.load(overrides={"team": {"n": 3}, "run": {"mode": "realtime", "rate_hz": 10.0}})
    node = TargetNode(s)
    node.on_message(KEYS.control, Control("go"), 0.0)
    for k in range(1, 5):
        assert epochs(node.on_tick(0.1 * k)) == [k]
    late = node.on_tick(0.4 + 0.3)  # 0.3 s late: caught up, one epoch a turn
    assert epochs(late) == [5] and epochs(node.on_tick(0.701)) == [6] and "clock_resumed" not in node.stats
    thawed = 5.7 + targetlib.CATCH_UP_LIMIT  # frozen for seconds
    out = node.on_tick(thawed)
    assert epochs(out) == [7] and [m.stamp for _, m in out if isinstance(m, Measurement)][0] == thawed
    assert node.on_tick(thawed + 0.01) == [] and node.stats["clock_resumed"] == 1  # no burst
    assert epochs(node.on_tick(thawed + 0.1)) == [8]
