"""Plan serve and query, in memory (common.transport.base): a late or rejoining robot asks for the
plan in force; a restarted base station asks every robot which plan it holds. The nodes say what
they serve and ask (``served``, ``queries``); their hosts put it to the transport, as the node
shells do over Zenoh."""

from __future__ import annotations

import numpy as np
import pytest

from base_station.node import BaseStationNode
from common.maths.graphs import line_graph, metropolis_weights
from common.scenario import config
from common.transport.base import InMemoryBus, InMemoryTransport, NodeHost
from common.transport.linkemu import LinkEmulator
from common.transport.shell import LinkFaults
from common.wire import codec
from common.wire.keys import Keys
from common.wire.messages import Consensus, Control, Plan
from orchestration.engine import run_in_memory
from orchestration.rundb import loads
from robot_agent import node as robot_node
from robot_agent.node import RobotNode

VICTIM = 2
K = Keys()


def _plan(ver: int, n: int = 4) -> Plan:
    adj = line_graph(n)
    return Plan(ver, ver + 1, adj, metropolis_weights(adj))


class _Asking(InMemoryTransport):
    """An endpoint that remembers the questions put to it (and when, on the bus's clock)."""

    def __init__(self, bus):
        super().__init__(bus)
        self.asked: list[tuple[float, str, float]] = []
        self.served: list[str] = []

    def query(self, selector, timeout=1.0):
        self.asked.append((self.bus.clock, selector, timeout))
        return super().query(selector, timeout)

    def serve(self, key, msg):
        self.served.append(key)
        super().serve(key, msg)


@pytest.fixture(scope="module")
def run():
    """A run in which robot VICTIM dies at epoch 10: the base station repairs the graph (a new plan
    version), which the survivors hold and serve."""
    sc = config.load("paper", {"time": {"T": 40}})
    return run_in_memory(sc, deaths={10: [VICTIM]})


def _newest(run) -> dict:
    plans = {p["ver"]: p for p in run.db.plans()}  # the run database: what the recorder saw published
    return plans[max(plans)]


@pytest.mark.parametrize("roundtrip", [False, True])
def test_a_query_nobody_serves_is_answered_with_nothing(roundtrip):
    bus = InMemoryBus(roundtrip=roundtrip)
    server, asker = bus.endpoint(), bus.endpoint()
    assert asker.query(K.plan) == [] and asker.query(K.all_robot_plans) == []
    server.serve(K.robot_plan(1), _plan(1))
    assert asker.query(K.plan) == []  # another key
    server.serve(K.robot_plan(1), _plan(3))  # the latest served is the answer
    [(key, got)] = asker.query(K.all_robot_plans)
    assert key == K.robot_plan(1) and codec.messages_equal(got, _plan(3))
    assert (got is not _plan(3)) and bus.idle  # answered at once, nothing queued
    server.close()
    assert asker.query(K.all_robot_plans) == []  # gone with its server, as a dead process's queryable


def test_a_rejoining_robot_gets_the_plan_in_force_by_query(run):
    newest = _newest(run)
    assert newest["ver"] >= 1 and newest["robot"] == VICTIM  # the repair after the death
    robot = RobotNode(VICTIM, run.scenario, K, rejoin=True, verifier=run.base.verifier)
    endpoint = _Asking(run.bus)
    NodeHost(robot, endpoint).start()
    try:
        assert [(s, t) for _, s, t in endpoint.asked] == [(K.plan, robot_node.PLAN_QUERY_TIMEOUT)]
        assert robot.latest_plan.ver == newest["ver"] and robot.known_ver == newest["ver"]
        assert np.array_equal(robot.pending_plans[newest["ver"]].adjacency, loads(newest["adjacency"]))
        assert endpoint.served == [K.robot_plan(VICTIM)]  # and it serves what it now holds
    finally:
        endpoint.close()


def test_a_restarted_base_station_recovers_the_newest_plan_from_the_robots(run):
    newest = _newest(run)
    answers = run.bus.endpoint().query(K.all_robot_plans)
    survivors = [i for i in range(run.scenario.team.n) if i != VICTIM]
    assert sorted(key for key, _ in answers) == sorted(K.robot_plan(i) for i in survivors)  # the dead one's is gone
    endpoint = _Asking(run.bus)
    base = BaseStationNode(run.scenario, K, recover=True, verifier=run.base.verifier)
    NodeHost(base, endpoint).start()
    try:
        assert [s for _, s, _ in endpoint.asked] == [K.all_robot_plans]
        assert base.plan.ver == newest["ver"] and base.stats["recovered_ver"] == newest["ver"]
        assert np.array_equal(base.plan.adjacency, loads(newest["adjacency"]))
        NodeHost(base, endpoint).tick()  # asked once: not again
        assert len(endpoint.asked) == 1
    finally:
        endpoint.close()


def test_a_base_station_not_recovering_asks_nothing_and_serves_its_plan_once_per_version():
    sc = config.load("paper", {"time": {"T": 20}})
    bus = InMemoryBus()
    endpoint = _Asking(bus)
    base = BaseStationNode(sc, K)
    host = NodeHost(base, endpoint)
    host.start()
    host.tick()
    assert endpoint.asked == [] and endpoint.served == [K.plan]
    base.plan = _plan(5, sc.team.n)
    host.tick()
    host.tick()
    assert endpoint.served == [K.plan, K.plan]
    [(_, got)] = bus.endpoint().query(K.plan)
    assert got.ver == 5


def test_a_rejoining_robot_without_a_plan_asks_again_every_second_of_its_clock():
    sc = config.load("paper", {"time": {"T": 20}})
    bus = InMemoryBus()
    endpoint = _Asking(bus)
    robot = RobotNode(1, sc, K, rejoin=True)
    host = NodeHost(robot, endpoint)
    host.start()  # nobody serves yet
    for t in (0.0, 0.5, 0.99, 1.0, 1.5, 2.0):
        bus.clock = t
        host.tick()
    every, timeout = robot_node.PLAN_REASK_EVERY, robot_node.PLAN_REASK_TIMEOUT
    assert every == 1.0
    assert [(at, t) for at, _, t in endpoint.asked] == [
        (0.0, robot_node.PLAN_QUERY_TIMEOUT), (0.0, timeout), (1.0, timeout), (2.0, timeout)]
    bus.endpoint().serve(K.plan, _plan(2, sc.team.n))  # a base station is back
    bus.clock = 3.0
    host.tick()
    assert robot.latest_plan.ver == 2
    bus.clock = 10.0
    host.tick()
    assert len(endpoint.asked) == 5  # it holds a plan: no more questions


def test_a_robot_that_is_not_rejoining_asks_once_as_it_starts():
    sc = config.load("paper", {"time": {"T": 20}})
    bus = InMemoryBus()
    endpoint = _Asking(bus)
    host = NodeHost(RobotNode(0, sc, K), endpoint)
    host.start()
    for t in (0.0, 1.0, 5.0):
        bus.clock = t
        host.tick()
    assert [s for _, s, _ in endpoint.asked] == [K.plan]


def test_link_faults_reach_the_robots_link_emulator():
    bus = InMemoryBus()
    launcher, robot = bus.endpoint(), bus.endpoint()
    robot.link = None  # a robot without link emulation: the first fault gives it one
    faults = LinkFaults(robot, K, 1)
    launcher.publish(K.fault_link, Control("link", args={"mode": "drop", "pairs": [[0, 1], [2, 3]],
                                                         "delay_ms": 0.0}))
    launcher.publish(K.fault_link, Control("go"))  # not a link fault: ignored
    bus.run_until_idle()
    faults.apply()
    assert isinstance(robot.link, LinkEmulator) and robot.link.blocked == {0}
    eye = np.eye(4)
    assert robot.link.decide(K.link(0, 1), Consensus(0, 0, 0, 0, 1, eye, np.zeros(4))) is None
    assert robot.link.decide(K.link(2, 1), Consensus(0, 0, 0, 2, 1, eye, np.zeros(4))) == 0.0
    launcher.publish(K.fault_link, Control("link", args={"mode": "restore", "pairs": [[0, 1]], "delay_ms": 0.0}))
    bus.run_until_idle()
    faults.apply()
    assert robot.link.blocked == set()
