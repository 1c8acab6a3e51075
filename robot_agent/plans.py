"""A tracker's plans: the active one, those waiting for their epoch, and the checks a new one passes.

A plan is dropped before it is looked at any further when a ``verifier`` (the base station's
public key, :mod:`common.wire.signing`) says it is not signed (counted as ``forged_plan``,
logged once: it never becomes pending, known or served), when it is for another team size
(``ignored``) or when it is no valid configuration (``bad_plan``). A plan that arrives after
the robot has started its ``activate_at`` epoch is *late* (``late_plans``): it takes effect at
the next epoch the robot starts, never in the middle of an epoch's consensus rounds (every robot
starts its epochs on the target's measurements, so the team switches at the same epoch unless a
plan lands within the few milliseconds between their measurements).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from common.maths import graphs
from common.wire.messages import Plan

log = logging.getLogger("robot_agent.node")  # the robot's log, as before the node was split


#: plan origins that are not a reconfiguration of the team (``Plan.strategy``)
NOT_RECONFIGURATIONS = frozenset({"initial", "repair", "none", ""})


@dataclass(frozen=True)
class ActivePlan:
    ver: int
    activate_at: int
    adjacency: np.ndarray
    weights: np.ndarray
    positions: np.ndarray | None
    strategy: str = ""  # who made it: "initial", "repair" (around dead or rejoining robots), a strategy


class PlanBook:
    """The plans one tracker holds. ``stats`` is the robot's counters (shared)."""

    def __init__(self, robot_id: int, n: int, initial: ActivePlan, stats: dict, verifier=None,
                 rejoin: bool = False):
        self.id = robot_id
        self.n = n
        self.plan = initial  # the active plan
        self.pending: dict[int, ActivePlan] = {}  # received, waiting for their activate_at
        self.known_ver = 0  # the newest version received
        self.latest: Plan | None = None  # the newest plan message received (served to a new base station)
        #: Plan -> whether the base station signed it (common.wire.signing); None: plans are not signed
        self.verifier = verifier
        self.rejoin = rejoin
        self.stats = stats
        self._received = 0
        self._forgery_logged = False
        #: whether a strategy's plan (not the initial one, not a repair) has been adopted: the authors'
        #: fusion rule counts a robot's own term once more from then on. A robot restarted mid-run
        #: learns it only from the plans it sees after its return (a repair plan does not say).
        self.reconfigured = False

    def receive(self, msg: Plan, k: int) -> bool:
        """A plan message, while epoch ``k`` is the last one started. True if it is new and
        valid (then pending: the caller may now start an epoch that waited for it)."""
        if msg.ver <= self.plan.ver or msg.ver in self.pending:
            return False
        if self.verifier is not None and not self.verifier(msg):
            self.stats["forged_plan"] += 1
            if not self._forgery_logged:  # once: a flood of forgeries must not flood the log
                self._forgery_logged = True
                log.warning("robot %d: plan %d is not signed by the base station, dropped (counted as "
                            "forged_plan; further ones are not logged)", self.id, msg.ver)
            return False
        if msg.adjacency.shape != (self.n, self.n) or msg.weights.shape != (self.n, self.n):
            self.stats["ignored"] += 1
            log.warning("robot %d: plan %d has the wrong team size, dropped", self.id, msg.ver)
            return False
        if not graphs.is_valid_adjacency(msg.adjacency) or graphs.check_weights(msg.weights, msg.adjacency, tol=1e-6):
            self.stats["bad_plan"] += 1
            log.warning("robot %d: plan %d is not a valid configuration, dropped", self.id, msg.ver)
            return False
        if self.latest is None or msg.ver > self.latest.ver:
            self.latest = msg
        first = self._received == 0
        self._received += 1
        if msg.activate_at <= k and not (self.rejoin and first):
            # epoch activate_at has started without it: it takes effect at the next epoch started
            # (a rejoining robot's first plan is the team's current one, asked for: not late)
            self.stats["late_plans"] += 1
            log.info("robot %d: plan %d for epoch %d arrived during epoch %d (late)", self.id, msg.ver,
                     msg.activate_at, k)
        self.pending[msg.ver] = ActivePlan(msg.ver, msg.activate_at, msg.adjacency, msg.weights, msg.positions,
                                           msg.strategy)
        self.known_ver = max(self.known_ver, msg.ver)
        return True

    def adopt(self, k: int, ver: int | None = None) -> ActivePlan | None:
        """At the start of epoch k: the newest pending plan whose ``activate_at`` <= k becomes the
        active one (returned; None if none is due), older pending ones are dropped. ``ver`` (a
        replay, :mod:`orchestration.fates`): the version the recorded run had at k instead; the
        plans up to it, whatever their ``activate_at``."""
        if ver is not None:
            ready = [p for p in self.pending.values() if p.ver <= ver]
        else:
            ready = [p for p in self.pending.values() if p.activate_at <= k]
        if not ready:
            return None
        newest = max(ready, key=lambda p: p.ver)
        self.plan = newest
        # a strategy's plan among them (a skipped one too): the team has been reconfigured for good
        self.reconfigured |= any(p.strategy not in NOT_RECONFIGURATIONS for p in ready)
        for ver in [v for v in self.pending if v <= newest.ver]:
            del self.pending[ver]
        return newest
