"""When a plan takes effect (issue 14): the late-arrival rule on a robot, and the activation epoch
the base station picks in realtime (from the time the plan is ready) and in lockstep."""

from __future__ import annotations

import types

import numpy as np

import base_station.node as base_node
from base_station.node import BaseStationNode
from common.maths import graphs
from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import Heartbeat, Measurement, Plan
from robot_agent.node import RobotNode

KEYS = Keys()
N = 4


def _scenario(mode: str, **over) -> config.Scenario:
    base = {"team": {"n": N, "L": 1}, "formation": {"synthesize": False},
            "run": {"mode": mode, "round_timeout": 0.05, "rate_hz": 10.0}}
    for k, v in over.items():
        base.setdefault(k, {}).update(v)
    return config.load(overrides=base)


def _plan(ver: int, activate_at: int) -> Plan:
    adj = graphs.ring_graph(N).astype(bool)
    return Plan(ver, activate_at, adj, graphs.metropolis_weights(adj), None, "greedy", 0, activate_at - 1)


def _epoch(node: RobotNode, k: int, t: float) -> Heartbeat:
    """Epoch k on its own: the measurement at t, no neighbour answers, the round's deadline."""
    out = node.on_message(KEYS.measurement(node.id), Measurement(k, node.id, None, np.eye(4), -1, t), t)
    out += node.on_tick(t + 1.0)
    hbs = [m for _, m in out if isinstance(m, Heartbeat)]
    assert len(hbs) == 1 and hbs[0].k == k
    return hbs[0]


# --- the robot ---------------------------------------------------------------------------------------
def test_a_plan_in_time_waits_for_its_epoch_and_is_not_late():
    node = RobotNode(1, _scenario("realtime"), KEYS)
    assert _epoch(node, 0, 0.0).plan_ver == 0
    node.on_message(KEYS.plan, _plan(1, 3), 0.15)  # between epochs 0 and 1: three epochs ahead
    assert [_epoch(node, k, 0.1 * k).plan_ver for k in (1, 2, 3, 4)] == [0, 0, 1, 1]
    assert node.stats["late_plans"] == 0


def test_a_plan_that_arrives_after_its_epoch_began_is_late_and_takes_effect_at_the_next_epoch():
    node = RobotNode(1, _scenario("realtime"), KEYS)
    _epoch(node, 0, 0.0)
    # epoch 1 in progress (its measurement in, the round not finished) when plan 1 for epoch 1 comes
    node.on_message(KEYS.measurement(1), Measurement(1, 1, None, np.eye(4), -1, 0.1), 0.1)  # stamped 0.1
    assert node.in_epoch and node.k == 1
    node.on_message(KEYS.plan, _plan(1, 1), 0.12)
    assert node.stats["late_plans"] == 1
    assert node.plan.ver == 0  # never in the middle of an epoch's rounds
    hb1 = [m for _, m in node.on_tick(1.0) if isinstance(m, Heartbeat)][0]
    assert hb1.plan_ver == 0
    assert _epoch(node, 2, 0.2).plan_ver == 1  # on arrival: the first epoch started after it
    # a plan that comes after the epoch it names is over (the robot between epochs 2 and 3)
    node.on_message(KEYS.plan, _plan(2, 2), 0.25)
    assert node.stats["late_plans"] == 2
    assert _epoch(node, 3, 0.3).plan_ver == 2
    # and one for the next epoch, received between epochs, is on time
    node.on_message(KEYS.plan, _plan(3, 4), 0.35)
    assert node.stats["late_plans"] == 2 and _epoch(node, 4, 0.4).plan_ver == 3


# --- the base station ----------------------------------------------------------------------------------
class _Clock:
    def __init__(self):
        self.t = 0.0

    def perf_counter(self) -> float:
        return self.t


class _SlowStrategy:
    """The real strategy, taking ``seconds`` of the fake clock to answer."""

    def __init__(self, inner, clock: _Clock, seconds: float):
        self.inner, self.clock, self.seconds = inner, clock, seconds

    def reconfigure(self, req):
        self.clock.t += self.seconds
        return self.inner.reconfigure(req)


def _event_plan(mode: str, solve_s: float, monkeypatch, **over) -> Plan:
    """Heartbeats of epoch e arrive at 0.1 e + 0.03 (every epoch starts at 0.1 e); robot 1's
    sensor deteriorates at epoch 1; the strategy takes ``solve_s``."""
    clock = _Clock()
    monkeypatch.setattr(base_node, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    scen = _scenario(mode, **over)
    node = BaseStationNode(scen, KEYS)
    node.strategy = _SlowStrategy(node.strategy, clock, solve_s)
    out = []
    for k, traces in enumerate([[1, 1, 1, 1], [1, 5, 1, 1]]):
        now = 0.1 * k + 0.03
        for i in range(N):
            hb = Heartbeat(k, i, float(traces[i]), np.eye(4), np.zeros(4), np.eye(4),
                           np.array([7.5 * i, 0.0, 5.0]), 0, True)
            out += node.on_message(KEYS.heartbeat(i), hb, now)
    plans = [m for _, m in out if isinstance(m, Plan)]
    assert len(plans) == 1 and plans[0].epoch == 1
    return plans[0]


def test_realtime_activation_is_after_every_epoch_started_by_the_time_the_plan_is_out(monkeypatch):
    for solve_s in (0.0, 0.05, 0.25, 0.69, 2.0):
        plan = _event_plan("realtime", solve_s, monkeypatch)
        published = 0.13 + solve_s
        last_started = int(published * 10.0 + 1e-9)  # epoch e starts at 0.1 e
        # never late (the margin covers the trip), and never more than two epochs beyond need
        assert last_started < plan.activate_at <= last_started + 2, (solve_s, plan.activate_at)


def test_lockstep_activation_stays_k_plus_plan_lead_whatever_the_solve_takes(monkeypatch):
    for solve_s in (0.0, 3.0):
        assert _event_plan("lockstep", solve_s, monkeypatch).activate_at == 1 + 1


def test_the_longest_plan_lead_gives_an_activation_epoch_a_message_can_carry(monkeypatch):
    """reconfig.plan_lead may be as long as 2**63 - T (config): a realtime plan ready 2 s after
    its event (20 epochs on) activated past 2**63 - 1, and could not be encoded."""
    from common.scenario.sections import MAX_EPOCHS
    from common.wire import codec

    lead = MAX_EPOCHS - (10 - 1)
    for mode in ("realtime", "lockstep"):
        plan = _event_plan(mode, 2.0, monkeypatch, time={"T": 10}, reconfig={"plan_lead": lead})
        assert plan.activate_at == (MAX_EPOCHS if mode == "realtime" else 1 + lead)
        assert codec.decode(codec.encode(plan)).activate_at == plan.activate_at
