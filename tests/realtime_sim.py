"""A realtime team on a simulated clock, for tests: the real nodes, an event queue instead of Zenoh.

Every node (the realtime target, the robots, the base station, the recorder) gets its messages at
the simulated time they arrive and a tick every ``tick`` seconds, as a node shell polls. A
consensus message arrives ``delay + U(-jitter, +jitter)`` after it was sent (seeded) or is lost
with probability ``loss``; every other message after ``hop`` seconds. Nothing here takes wall time,
so what the tests assert does not depend on the machine's load.

The log: every consensus message sent (time, message) and delivered (time, message), and per robot
the time at which each round of each epoch was combined (``closed[(k, robot)][l]``).
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np

from base_station.node import BaseStationNode
from common.scenario.config import Scenario
from common.wire.keys import Keys, key_matches
from common.wire.messages import Consensus, Control, Heartbeat
from orchestration.recorder import RecorderNode
from orchestration.rundb import RunDatabase
from robot_agent.node import RobotNode
from target_sim.node import TargetNode


class Sim:
    def __init__(self, scenario: Scenario, db_path=":memory:", delay=0.0, jitter=0.0, loss=0.0, seed=0,
                 tick=0.0005, hop=0.0002, base_station=True):
        assert scenario.run.mode == "realtime"
        self.scenario = scenario
        self.keys = keys = Keys()
        self.delay, self.jitter, self.loss, self.tick, self.hop = delay, jitter, loss, tick, hop
        self.rng = np.random.default_rng(seed)
        self.db = RunDatabase(db_path)
        self.robots = [RobotNode(i, scenario, keys) for i in range(scenario.team.n)]
        self.target = TargetNode(scenario, keys)
        self.recorder = RecorderNode(scenario, self.db, keys)
        self.nodes = [self.target, *self.robots, self.recorder]
        if base_station:
            self.base = BaseStationNode(scenario, keys)
            self.recorder.write_initial_plan(self.base.plan)
            self.nodes.append(self.base)
        for robot in self.robots:
            self._watch(robot)
        self.subs = [(node, expr) for node in self.nodes for expr in node.subscriptions()]
        self.queue: list = []
        self.seq = itertools.count()
        self.sent: list[tuple[float, Consensus]] = []
        self.delivered: list[tuple[float, Consensus]] = []
        self.closed: dict[tuple[int, int], dict[int, float]] = {}
        self.heartbeats: list[tuple[float, Heartbeat]] = []
        self.now = 0.0

    def publish(self, out, t: float) -> None:
        for key, msg in out:
            if isinstance(msg, Consensus):
                self.sent.append((t, msg))
            if isinstance(msg, Heartbeat):
                self.heartbeats.append((t, msg))
            for node, expr in self.subs:
                if not key_matches(expr, key):
                    continue
                if isinstance(msg, Consensus):
                    if self.loss and self.rng.random() < self.loss:
                        continue
                    wobble = self.rng.uniform(-self.jitter, self.jitter) if self.jitter else 0.0
                    at = t + max(0.0, self.delay + wobble)
                else:
                    at = t + self.hop
                heapq.heappush(self.queue, (at, next(self.seq), node, key, msg))


    def _watch(self, robot: RobotNode) -> None:
        """Log the time at which each round is combined (the node's own step, wrapped)."""
        combine = robot.rounds._combine

        def logged(got, robot=robot, combine=combine):
            self.closed.setdefault((robot.rounds.k, robot.id), {})[robot.rounds.l] = self.now
            return combine(got)

        robot.rounds._combine = logged

    def run(self, until: float | None = None) -> None:
        T, period = self.scenario.time.T, self.scenario.run.period
        until = until if until is not None else (T + 2) * period
        heapq.heappush(self.queue, (0.0, next(self.seq), self.target, self.keys.control, Control("go")))
        next_tick = 0.0
        while self.queue or next_tick <= until:
            if self.queue and self.queue[0][0] <= next_tick:
                t, _, node, key, msg = heapq.heappop(self.queue)
                self.now = t
                if isinstance(msg, Consensus):
                    self.delivered.append((t, msg))
                self.publish(node.on_message(key, msg, t), t)
            else:
                if next_tick > until:
                    break
                t = self.now = next_tick
                for node in self.nodes:
                    self.publish(node.on_tick(t), t)
                next_tick += self.tick
        self.recorder.close()
