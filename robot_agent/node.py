"""Robot (tracker) node logic: local Kalman update, then L consensus rounds with its neighbours.

Sans I/O: handlers return the messages to publish, so the same code runs in memory and in its
own process over Zenoh. The node composes four parts and runs the epoch with them:

* :class:`robot_agent.filter.TrackerFilter`: the estimate, the prediction, and the fusion rule
  (:mod:`common.maths.rules`: paper, hybrid, or authors to reproduce the authors' code) that
  makes round 0, gives the round's coefficients and reads the posterior out;
* :class:`robot_agent.rounds.Rounds`: the consensus rounds (buffering, checks, deadlines);
* :class:`robot_agent.plans.PlanBook`: the plans (checked, pending, adopted at their epoch);
* :class:`robot_agent.motion.TeamMotion`: where every teammate is, dead-reckoned.

Epoch k on tracker i
--------------------
1. Wait for its measurement of epoch k (``z`` may be None: the target is out of range). In
   lockstep the measurement names a plan version; the epoch waits until that plan is known
   (never beyond the round timeout).
2. Adopt the newest plan whose ``activate_at`` <= k; move the team one step toward its positions.
   The pose in the heartbeat of k is where the robot is after this move; the target senses
   k + 1 from it. Links out of radio range (``formation.refuse_long_links``) carry nothing.
3. Predict and make the rule's round-0 value: under the paper's rule the local posterior's
   information pair (eqs. 4-6), under the hybrid rule the prior pair, the measurement pair and
   the sensed indicator. The heartbeat's omega0 is the rule's Omega(0) (under the hybrid rule
   Omega^p + n dOmega, its contribution to the one-step information ACCG/TCCG optimize).
4. L rounds of eqs. (7)-(8) with the neighbours (the authors' rule: its in-place sum, with the
   self-loop once the active plan is a reconfiguration). In realtime the rounds are slotted on the
   measurement's stamp, within ``run.consensus_budget`` of the period (:mod:`robot_agent.rounds`);
   a robot that is still in epoch k when k + 1's measurement comes first closes k's overdue rounds.
5. The rule's posterior x, P from the last value; publish the heartbeat (in realtime with the
   rounds run, the fate of every neighbour value and the time since the stamp).

A robot started with ``rejoin=True`` (restarted mid-run) starts its filter from the first
teammate heartbeat it hears (a neighbour's estimate) instead of the prior.
"""

from __future__ import annotations

import logging

import numpy as np

from common.errors import TrackingError
from common.maths import rules
from common.scenario.config import Scenario
from common.scenario.layout import initial_adjacency, initial_positions, initial_weights
from common.transport.base import Outgoing, Presence
from common.wire.keys import Keys
from common.wire.messages import Consensus, Control, Heartbeat, Measurement, Plan
from robot_agent.filter import TrackerFilter
from robot_agent.motion import TeamMotion
from robot_agent.plans import ActivePlan, PlanBook
from robot_agent.rounds import Rounds, format_fates

log = logging.getLogger(__name__)

#: a rejoining robot that has heard no teammate by this many measurements starts from the prior
_REJOIN_PATIENCE = 5
#: the plan query (RobotNode.queries): seconds it waits for the answer as it starts, seconds
#: between the questions of a rejoining robot without a plan, and seconds each of those waits
PLAN_QUERY_TIMEOUT, PLAN_REASK_EVERY, PLAN_REASK_TIMEOUT = 0.5, 1.0, 0.2
#: realtime: an epoch stamp this many seconds before the robot's clock (or any later than its
#: clock by more than the first slot) is another host's clock ...
UNSYNCED_CLOCK = 10.0
#: ... and so are the stamps of this many epochs in a row that each came more than a period after
#: it, each about as late as the one before (within half a period): a clock offset is constant.
#: On one host a measurement comes within milliseconds of its stamp, and a backlog (a robot that
#: stood still, a stalled host) is late by a period less at each epoch it catches up on. A clock a
#: few seconds ahead put every slot in the past: L_eff 0 on every epoch of that robot and its
#: neighbours, with nothing counted
UNSYNCED_STREAK = 3


def robot_counters(robots) -> dict[str, int]:
    """A run's ``robot_*`` counters: every counter any of these robots keeps (some exist only once
    what they count happened), summed over them, in the order first seen."""
    names = dict.fromkeys(name for r in robots for name in r.stats)
    return {f"robot_{name}": sum(r.stats.get(name, 0) for r in robots) for name in names}


class RobotNode:
    """One tracker. ``rejoin=True`` for a robot restarted mid-run: it starts its filter from the
    first teammate heartbeat it hears (a neighbour's estimate) instead of the prior.
    ``verifier``: Plan -> whether the base station signed it (common.wire.signing).
    ``replay`` (:mod:`orchestration.fates`): ``{k: (plan_ver, rounds, fates)}`` recorded for this
    robot in a realtime run; a lockstep robot then adopts plan ``plan_ver`` at k and combines, in
    its first ``rounds`` rounds, exactly the neighbour values the recorded run combined, each in
    the round it was used in (its own, or a later one for a value used late)."""

    def __init__(self, robot_id: int, scenario: Scenario, keys: Keys | None = None, rejoin: bool = False,
                 verifier=None, replay: dict | None = None):
        n = scenario.team.n
        if not 0 <= robot_id < n:
            raise ValueError(f"robot id {robot_id} outside the team [0, {n - 1}]")
        self.id = robot_id
        self.n = n
        self.scenario = scenario
        self.keys = keys or Keys()
        self.L = scenario.team.L
        self.lockstep = scenario.run.mode == "lockstep"
        # lockstep rounds wait for every neighbour, but never beyond lockstep_timeout (a frozen one)
        self.round_timeout = scenario.run.lockstep_timeout if self.lockstep else scenario.run.round_timeout
        self.rejoin = rejoin
        self.seeded = not rejoin
        self.stats = {"stale": 0, "non_neighbour": 0, "wrong_plan": 0, "wrong_receiver": 0,
                      "missing": 0, "ignored": 0, "aborted_epochs": 0, "refused": 0, "bad_plan": 0,
                      "wrong_rule": 0, "heartbeats_repeated": 0, "forged_plan": 0, "late_plans": 0}
        self.replay = replay
        if not self.lockstep or replay is not None:
            # realtime only (a lockstep run's counters stay as they were): values that came after
            # their round was combined, and rounds whose slot had ended before their value could go out
            self.stats.update(late=0, unsent=0, unsynced_clock=0)
        self._late_stamps = 0  # realtime: epochs in a row whose stamp came more than a period before it
        self._lateness = 0.0  # ... and how long before it the last one's came
        s = len(scenario.prior.x0)
        self.rule = rules.for_team(scenario.team.fusion, s, n, scenario.sensing.H_matrix,
                                   scenario.team.measurement_scale, scenario.team.authors_self_loop)
        self.filter = TrackerFilter(scenario, self.rule)
        self.motion = TeamMotion(robot_id, initial_positions(scenario), scenario.formation.max_speed * scenario.time.dt,
                                 scenario.formation.d_mc, scenario.formation.refuse_long_links)
        initial = ActivePlan(0, 0, initial_adjacency(scenario), initial_weights(scenario), None)
        self.plans = PlanBook(robot_id, n, initial, self.stats, verifier, rejoin)
        # fault tolerance: teammates whose liveliness token vanished are not waited for
        self.presence = Presence()
        self.rounds = Rounds(robot_id, self.L, self.rule, self.round_timeout, self.lockstep, self.stats,
                             self.presence, self._end_epoch, slot=scenario.run.slot(self.L),
                             first=scenario.run.first_slot_length(self.L))
        # the epoch in progress, for its heartbeat
        self.omega0 = None
        self.trace_R = float("nan")
        self.sensed = False
        self.last_heartbeat: Heartbeat | None = None
        self._queued_measurements: dict[int, Measurement] = {}
        self._plan_wait_until: dict[int, float] = {}  # epoch -> when to stop waiting for its plan
        #: plan versions a measurement named that did not come within the wait: not waited for
        #: again (a base station's ack corrupted on its way, a plan lost to this robot)
        self._plans_given_up: set[int] = set()

    # --- the parts' state, as the node's -----------------------------------------------
    x = property(lambda self: self.filter.x, doc="the estimate (posterior after the last epoch)")
    P = property(lambda self: self.filter.P)
    k = property(lambda self: self.rounds.k, doc="the last epoch started")
    l = property(lambda self: self.rounds.l, doc="the round in progress")  # noqa: E741
    in_epoch = property(lambda self: self.rounds.in_epoch)
    neigh = property(lambda self: self.rounds.neigh, doc="this epoch's neighbours")
    silent = property(lambda self: self.rounds.silent)
    plan = property(lambda self: self.plans.plan, doc="the active plan")
    pending_plans = property(lambda self: self.plans.pending)
    known_ver = property(lambda self: self.plans.known_ver)
    latest_plan = property(lambda self: self.plans.latest,
                           doc="the newest plan message received (served to a new base station)")
    pose = property(lambda self: self.motion.pose)

    def information(self) -> tuple[np.ndarray, np.ndarray]:
        """The information pair (Omega, q) of the round in progress (prior pair under the hybrid rule)."""
        return self.rule.information(self.rounds.value)

    # --- subscriptions -------------------------------------------------------------------
    def subscriptions(self) -> list[str]:
        subs = [self.keys.measurement(self.id), self.keys.links_to(self.id), self.keys.plan, self.keys.control]
        if self.rejoin:
            subs.append(self.keys.all_heartbeats)  # a neighbour's estimate to start from
        return subs

    def hot_subscription(self) -> str:
        """The busiest key: L messages per neighbour and epoch."""
        return self.keys.links_to(self.id)

    def liveliness_watch(self) -> str:
        return self.keys.alive("robot", "*")

    # --- handlers ----------------------------------------------------------------------
    def on_liveliness(self, key: str, alive: bool, now: float) -> Outgoing:
        """A teammate's token came or went: a dead neighbour is not waited for (its weight moves
        onto the diagonal, as for a lost message) from the round in progress on."""
        j = self.keys.robot_of_token(key, self.n)
        if j is None or j == self.id:
            return []
        if self.presence.update(j, alive) == "left":
            return self.rounds.lost(j, now)
        return []

    def on_message(self, key: str, msg, now: float) -> Outgoing:
        if isinstance(msg, Consensus):
            return self.rounds.receive(msg, now)
        if isinstance(msg, Measurement):
            if msg.robot != self.id or msg.k <= self.k or msg.k >= self.scenario.time.T:
                self.stats["ignored"] += 1
                return []
            self._queued_measurements[msg.k] = msg
            return self._try_start(now)
        if isinstance(msg, Plan):
            return self._try_start(now) if self.plans.receive(msg, self.k) else []
        if isinstance(msg, Heartbeat):
            return self._on_teammate_heartbeat(msg, now)
        if isinstance(msg, Control):
            if msg.command == "resume" and self.last_heartbeat is not None:
                # a restarted target asks where the team is: the latest heartbeat, once more
                self.stats["heartbeats_repeated"] += 1
                return [(self.keys.heartbeat(self.id), self.last_heartbeat)]
            return []
        self.stats["ignored"] += 1
        return []

    @property
    def hears_losses(self) -> bool:
        """Whether its host hands it link emulation's losses (:meth:`on_lost`): lockstep only."""
        return self.lockstep

    def on_lost(self, key: str, msg, now: float) -> Outgoing:
        """Link emulation lost ``msg`` on its way here (``common.transport.base``). In lockstep a
        neighbour's value that was lost is not waited for: its round goes on without it (its
        weight moves onto the diagonal, as at a deadline), at once instead of after
        ``lockstep_timeout``, so a lossy lockstep run is as fast as its network allows and the
        same every time. A lockstep round waits for every value anyway, so knowing of a loss is
        that mode's idealization; a realtime robot learns of it only when the round's slot ends,
        as over a real network."""
        return self.rounds.lost_value(msg, now) if isinstance(msg, Consensus) else []  # realtime: Rounds ignores it

    def wake_at(self) -> float | None:
        """The time of the next timed action of :meth:`on_tick` (a round's deadline, a plan's wait), or None."""
        if self.rounds.in_epoch:
            return self.rounds.deadline if self.rounds.deadline != float("inf") else None
        return min(self._plan_wait_until.values()) if self._plan_wait_until else None

    def on_tick(self, now: float) -> Outgoing:
        if self.rounds.in_epoch:
            return self.rounds.tick(now)
        if self._plan_wait_until and now >= min(self._plan_wait_until.values()):
            return self._try_start(now)  # a plan named by a measurement never came
        return []

    def _on_teammate_heartbeat(self, hb: Heartbeat, now: float) -> Outgoing:
        """Rejoining: start the filter from the first teammate's posterior, at its epoch (one whose
        estimate is no usable posterior of this model, a corrupted heartbeat's, is not taken)."""
        if self.seeded or hb.robot == self.id or not 0 <= hb.robot < self.n or hb.x.shape != self.x.shape:
            return []
        if (hb.P.shape != self.P.shape or not (np.isfinite(hb.x).all() and np.isfinite(hb.P).all())
                or hb.k < 0 or hb.k >= self.scenario.time.T):
            self.stats["ignored"] += 1
            return []
        self.filter.x, self.filter.P = hb.x.copy(), hb.P.copy()
        self.rounds.k = max(self.rounds.k, hb.k)
        self.seeded = True
        for k in [k for k in self._queued_measurements if k <= self.k]:
            del self._queued_measurements[k]
        log.info("robot %d: rejoined from robot %d's estimate of epoch %d", self.id, hb.robot, hb.k)
        return self._try_start(now)

    # --- the epoch ---------------------------------------------------------------------
    def _try_start(self, now: float) -> Outgoing:
        out: Outgoing = []
        if not self.seeded:
            if len(self._queued_measurements) < _REJOIN_PATIENCE:
                return out  # wait for a teammate's estimate
            self.seeded = True  # nobody to start from: the prior it is
            log.warning("robot %d: rejoined without a teammate's estimate", self.id)
        while self._queued_measurements:
            k = min(self._queued_measurements)
            meas = self._queued_measurements[k]
            if (self.lockstep and meas.plan_ver > self.plans.known_ver
                    and meas.plan_ver not in self._plans_given_up):
                if now < self._plan_wait_until.setdefault(k, now + self.round_timeout):
                    break  # the plan this epoch needs is still on its way (but never wait beyond a deadline)
                self._give_up_plan(k, meas.plan_ver)
            self._plan_wait_until.pop(k, None)
            if self.rounds.in_epoch and not self.lockstep:
                # realtime: first the rounds whose slot has ended (this robot woke up late), in order;
                # the last one closes the epoch, and its _end_epoch starts the next one
                running = self.rounds.k
                out += self.rounds.tick(now)
                if not self.rounds.in_epoch or self.rounds.k != running:
                    continue
            if self.rounds.in_epoch:
                # the next epoch is here (realtime; in lockstep only when this robot was frozen or
                # a teammate died and the epoch was closed without it): close this one with what we have
                self.stats["aborted_epochs"] += 1
                out += self._finish(now)
            del self._queued_measurements[k]
            out += self._start_epoch(meas, now)
        return out

    def _give_up_plan(self, k: int, ver: int) -> None:
        """The plan version epoch k's measurement named never came in time: epoch k goes on with
        the plan this robot has, and no later epoch waits for that version again (one named by an
        ack the target got corrupted, say, would otherwise cost every epoch a full wait). The
        counter ``plan_waits_expired`` exists once it happened (runs without it record what they did)."""
        self._plans_given_up.add(ver)
        self.stats["plan_waits_expired"] = self.stats.get("plan_waits_expired", 0) + 1
        log.warning("robot %d: plan version %d, named by the measurement of epoch %d, did not come within %.3g s "
                    "(this robot has %d); not waited for again", self.id, ver, k, self.round_timeout,
                    self.plans.known_ver)

    def _start_epoch(self, meas: Measurement, now: float) -> Outgoing:
        k = meas.k
        script = None
        if self.replay is not None:
            if k not in self.replay:
                raise TrackingError(f"replay: robot {self.id} has no record of epoch {k}")
            ver, rounds, fates = self.replay[k]
            script = (rounds, fates)
            adopted = self.plans.adopt(k, ver)
        else:
            adopted = self.plans.adopt(k)
        if adopted is not None and adopted.positions is not None:
            self.motion.set_goal(adopted.positions)
        self.motion.move(k)
        self.sensed = meas.z is not None
        # the epochs it missed (frozen past its lease, measurements lost, rejoined from a teammate's
        # older estimate): predicted through, so its covariance says how stale it is. Predicting
        # one step from a posterior of 120 epochs before, with that posterior's covariance, took a
        # thawed robot into the team at 2 m of error claiming Tr(P) = 0.06
        steps = k - self.rounds.k  # the epochs since its last posterior
        if steps > 1:
            self.stats["missed_epochs"] = self.stats.get("missed_epochs", 0) + steps - 1
        start = self.filter.start(self.id, meas.z, meas.R, steps=max(1, steps))
        self.omega0 = start.omega0
        self.trace_R = float(np.trace(meas.R))
        plan = self.plans.plan
        neigh = np.flatnonzero(plan.adjacency[self.id]).tolist()
        near = self.motion.in_range(neigh)
        self.stats["refused"] += len(neigh) - len(near)
        links = [(j, self.keys.link(self.id, j)) for j in near]  # this epoch's (neighbour, key)
        terms = self.rule.terms(self.id, plan.weights[self.id], self.plans.reconfigured)
        if script is not None and (set(script[1]) != set(near) or plan.ver != ver):
            raise TrackingError(f"replay: robot {self.id} at epoch {k} holds plan {plan.ver} with neighbours {near}; "
                                f"the record has plan {ver} and neighbours {sorted(script[1])}")
        stamp = meas.stamp
        if not self.lockstep:
            period, lateness = self.scenario.run.period, now - stamp
            if lateness <= period:
                self._late_stamps = 0
            elif self._late_stamps and abs(lateness - self._lateness) < 0.5 * period:
                self._late_stamps += 1  # as late as the last: another clock
            else:
                self._late_stamps = 1  # late, but not as the last was (a backlog's lateness falls)
            self._lateness = lateness
            if (now - stamp > UNSYNCED_CLOCK or stamp > now + self.rounds.first
                    or self._late_stamps >= UNSYNCED_STREAK):
                # the target's clock is not this robot's (another host: on one host a stamp, the time
                # the epoch was due, is never later than its arrival, nor long before): slot from the
                # arrival instead
                self.stats["unsynced_clock"] += 1
                stamp = now
        self.rounds.begin(k, plan.ver, near, terms, links, start.value, stamp, script)
        if self.L == 0:
            return self._finish(now)  # the caller (_try_start) goes on with the next epoch
        out = self.rounds.send(now)
        return out + self.rounds.advance(now)

    def _end_epoch(self, now: float) -> Outgoing:
        """The last round is combined: the heartbeat, then the next epoch if its measurement is in
        (realtime, or buffered)."""
        out = self._finish(now)
        return out + self._try_start(now)

    def _finish(self, now: float) -> Outgoing:
        self.rounds.end()
        self.filter.finish(self.rounds.value)
        extra = {}
        if not self.lockstep:  # the epoch's rounds, for the run database (lockstep: the defaults)
            extra = {"rounds": self.rounds.l, "fates": format_fates(self.rounds.fates),
                     "epoch_time": now - self.rounds.t0}
        hb = Heartbeat(self.k, self.id, self.trace_R, self.omega0, self.x.copy(), self.P.copy(),
                       self.pose.copy(), self.plan.ver, self.sensed, self.missing, **extra)
        self.last_heartbeat = hb
        return [(self.keys.heartbeat(self.id), hb)]

    @property
    def missing(self) -> int:
        """Neighbour values replaced by the robot's own at a deadline in the epoch in progress."""
        return self.rounds.missing

    # --- serving and asking (common.transport.base: the host puts them to the transport) -------
    _plan_asked_at: float | None = None  # when it last asked for the plan (None: not yet)

    def served(self, now: float) -> Outgoing:
        """The plan it holds, for a restarted base station's question (``Keys.all_robot_plans``)."""
        return [] if self.latest_plan is None else [(self.keys.robot_plan(self.id), self.latest_plan)]

    def queries(self, now: float) -> list[tuple[str, float]]:
        """A late joiner asks for the current plan as it starts instead of waiting for a push; a
        rejoining robot that holds no plan yet asks again every ``PLAN_REASK_EVERY`` s (the plan
        it started with may no longer be the team's; the base station may be restarting)."""
        if self._plan_asked_at is None:
            self._plan_asked_at = -float("inf")
            return [(self.keys.plan, PLAN_QUERY_TIMEOUT)]
        if self.rejoin and self.latest_plan is None and now - self._plan_asked_at >= PLAN_REASK_EVERY:
            self._plan_asked_at = now
            return [(self.keys.plan, PLAN_REASK_TIMEOUT)]
        return []
