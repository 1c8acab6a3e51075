"""Robot (tracker) node logic: local Kalman update, then L consensus rounds with its neighbours.

Sans I/O: handlers return the messages to publish, so the same code runs in memory and in its
own process over Zenoh.

Epoch k on tracker i
--------------------
1. Wait for its measurement of epoch k (``z`` may be None: the target is out of range). In
   lockstep the measurement names a plan version; the epoch waits until that plan is known.
2. Adopt the newest plan whose ``activate_at`` <= k; move one step toward its positions: at
   most ``formation.max_speed * dt`` per epoch, straight toward the goal. A plan without
   positions keeps the current goal (robots at rest stay where they are; robots still on their
   way to a feasible formation finish the trip instead of stopping half-way). The pose in the
   heartbeat of k is where the robot is after this move; the target senses k + 1 from it.
   Every robot applies the same motion law to the whole team (same plans, same epochs, same
   speed), so it knows where every teammate is without a message. With
   ``formation.refuse_long_links`` a link longer than d_mc at this epoch carries nothing (a model
   of the radio range): both ends see the same distance, so neither sends nor waits, and the
   link's weight moves onto the diagonal as for a lost message (``consensus.combine``).
3. Predict (eqs. 2-3, G at its own heading estimate; with ``target.model = "ekf"`` the covariance
   with the Jacobian of the Dubins step at its estimate); update with z if there is one (eqs. 4-6).
4. Omega_i(0) = P^-1, q_i(0) = P^-1 x. For l = 0 .. L-1: send (Omega_i(l), q_i(l)) on the link
   to every neighbour, wait for every neighbour's round-l values (or the round's deadline, when
   the robot's own value stands in), combine (eqs. 7-8).
5. x = Omega(L)^-1 q(L), P = Omega(L)^-1; publish the heartbeat.

With ``team.fusion = "hybrid"`` (HCMCI, :mod:`common.maths.fusion`) steps 3-5 change: round 0 holds
the *prior* information P_pred^-1, P_pred^-1 x_pred, the measurement information H^T R^-1 H,
H^T R^-1 z (zero when not sensed) and the sensed indicator; the rounds combine all of them with
the same weights; the posterior is Omega = Omega^p(L) + w dOmega(L), q likewise. The heartbeat's
omega0 is then Omega^p + n dOmega, the hybrid rule's contribution to the one-step information
that ACCG/TCCG optimize.

Messages are tagged (plan version, epoch, round, sender). Ones that arrive early are buffered;
stale ones, ones from a non-neighbour, and ones for another plan version are dropped and
counted.

Plans (issue 14). A robot given a ``verifier`` (the base station's public key, built by the
shell from ``--plan-pubkey``; :mod:`common.wire.signing`) drops a plan whose signature is missing or
wrong before it is looked at any further (counted as ``forged_plan``, logged once): it never
becomes pending, known or served. A plan that arrives after the robot has started its
``activate_at`` epoch is *late* (counted as ``late_plans``): it takes effect at the next epoch
the robot starts, never in the middle of an epoch's consensus rounds (every robot starts its
epochs on the target's measurements, so the team switches at the same epoch unless a plan lands
within the few milliseconds between their measurements).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from common.maths import consensus, dynamics, graphs, rules
from common.scenario.config import Scenario
from common.wire.keys import Keys
from common.scenario.layout import initial_adjacency, initial_positions, initial_weights
from common.wire.messages import Consensus, Control, Heartbeat, Measurement, Plan
from common.transport.base import Outgoing, Presence

log = logging.getLogger(__name__)

#: a rejoining robot that has heard no teammate by this many measurements starts from the prior
_REJOIN_PATIENCE = 5


@dataclass(frozen=True)
class ActivePlan:
    ver: int
    activate_at: int
    adjacency: np.ndarray
    weights: np.ndarray
    positions: np.ndarray | None


class RobotNode:
    """One tracker. ``rejoin=True`` for a robot restarted mid-run: it starts its filter from the
    first teammate heartbeat it hears (a neighbour's estimate) instead of the prior."""

    def __init__(self, robot_id: int, scenario: Scenario, keys: Keys | None = None, rejoin: bool = False,
                 verifier=None):
        n = scenario.team.n
        if not 0 <= robot_id < n:
            raise ValueError(f"robot id {robot_id} outside the team [0, {n - 1}]")
        self.id = robot_id
        self.n = n
        self.scenario = scenario
        self.keys = keys or Keys()
        self.L = scenario.team.L
        self.Q = scenario.target.Q_matrix
        self.u = scenario.target.u
        self.model = scenario.target.model  # the prediction's covariance model: paper | ekf
        self.dt = scenario.time.dt
        self.x = np.array(scenario.prior.x0, dtype=float)
        self.s = len(self.x)  # state size: Omega is s x s
        self.rule = rules.for_team(scenario.team.fusion, self.s, n, scenario.sensing.H_matrix,
                                   scenario.team.measurement_scale)
        self.P = scenario.prior.P0_matrix.copy()
        self.team_pose = initial_positions(scenario).copy()  # (n, 3): every teammate, dead-reckoned
        self.pose = self.team_pose[robot_id].copy()
        self.team_goal: np.ndarray | None = None  # (n, 3) the planned positions being approached
        self.max_step = scenario.formation.max_speed * scenario.time.dt  # metres per epoch
        self.refuse_long_links = scenario.formation.refuse_long_links
        self.d_mc = scenario.formation.d_mc
        self.plan = ActivePlan(0, 0, initial_adjacency(scenario), initial_weights(scenario), None)
        self.pending_plans: dict[int, ActivePlan] = {}
        self.known_ver = 0
        self.lockstep = scenario.run.mode == "lockstep"
        # lockstep rounds wait for every neighbour, but never beyond lockstep_timeout (a frozen one)
        self.round_timeout = scenario.run.lockstep_timeout if self.lockstep else scenario.run.round_timeout
        self.latest_plan: Plan | None = None  # the newest plan message received (served to a new base station)
        #: Plan -> whether the base station signed it (common.wire.signing); None: plans are not signed
        self.verifier = verifier
        self._forgery_logged = False
        # fault tolerance: teammates whose liveliness token vanished, and neighbours that missed a
        # deadline (not waited for again until they are heard from); both empty in a run without faults
        self.presence = Presence()  # teammates' liveliness tokens: .gone is not waited for
        self.silent: set[int] = set()
        self.rejoin = rejoin
        self.seeded = not rejoin
        self._plan_wait_until: dict[int, float] = {}  # epoch -> when to stop waiting for its plan
        # the epoch in progress
        self.k = -1  # last epoch started
        self.in_epoch = False
        self.l = 0
        self.value: tuple | None = None  # the consensus value of the round in progress (the rule's, flat)
        self.omega0 = None
        self.trace_R = float("nan")
        self.sensed = False
        self.deadline = float("inf")
        self.missing = 0
        self.neigh: list[int] = []
        self._terms: list[tuple[int, float]] = []  # this epoch's nonzero (j, A_ij), for the rounds
        self._queued_measurements: dict[int, Measurement] = {}
        self._links: list[tuple[int, str]] = []
        self._buffer: dict[tuple[int, int], dict[int, Consensus]] = {}  # (epoch, round) -> sender -> message
        self._early: set[tuple[int, int]] = set()  # buffer slots filled before their epoch started
        self.stats = {"stale": 0, "non_neighbour": 0, "wrong_plan": 0, "wrong_receiver": 0,
                      "missing": 0, "ignored": 0, "aborted_epochs": 0, "refused": 0, "bad_plan": 0,
                      "wrong_rule": 0, "heartbeats_repeated": 0, "forged_plan": 0, "late_plans": 0}
        self.last_heartbeat: Heartbeat | None = None
        self._plans_received = 0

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

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outgoing:
        """A teammate's token came or went: a dead neighbour is not waited for (its weight moves
        onto the diagonal, as for a lost message) from the round in progress on."""
        j = self.keys.robot_of_token(key, self.n)
        if j is None or j == self.id:
            return []
        if self.presence.update(j, alive) == "left" and self.in_epoch and j in self.neigh:
            return self._advance(now)
        return []

    # --- handlers ----------------------------------------------------------------------
    def on_message(self, key: str, msg, now: float) -> Outgoing:
        if isinstance(msg, Consensus):
            return self._on_consensus(msg, now)
        if isinstance(msg, Measurement):
            if msg.robot != self.id or msg.k <= self.k or msg.k >= self.scenario.time.T:
                self.stats["ignored"] += 1
                return []
            self._queued_measurements[msg.k] = msg
            return self._try_start(now)
        if isinstance(msg, Plan):
            return self._on_plan(msg, now)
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

    def on_tick(self, now: float) -> Outgoing:
        if self.in_epoch and now >= self.deadline:
            return self._advance(now, force=True)
        if self._plan_wait_until and not self.in_epoch and now >= min(self._plan_wait_until.values()):
            return self._try_start(now)  # a plan named by a measurement never came
        return []

    def _on_teammate_heartbeat(self, hb: Heartbeat, now: float) -> Outgoing:
        """Rejoining: start the filter from the first teammate's posterior, at its epoch."""
        if self.seeded or hb.robot == self.id or not 0 <= hb.robot < self.n or hb.x.shape != self.x.shape:
            return []
        self.x, self.P = hb.x.copy(), hb.P.copy()
        self.k = max(self.k, hb.k)
        self.seeded = True
        for k in [k for k in self._queued_measurements if k <= self.k]:
            del self._queued_measurements[k]
        log.info("robot %d: rejoined from robot %d's estimate of epoch %d", self.id, hb.robot, hb.k)
        return self._try_start(now)

    def _on_plan(self, msg: Plan, now: float) -> Outgoing:
        if msg.ver <= self.plan.ver or msg.ver in self.pending_plans:
            return []
        if self.verifier is not None and not self.verifier(msg):
            self.stats["forged_plan"] += 1
            if not self._forgery_logged:  # once: a flood of forgeries must not flood the log
                self._forgery_logged = True
                log.warning("robot %d: plan %d is not signed by the base station, dropped (counted as "
                            "forged_plan; further ones are not logged)", self.id, msg.ver)
            return []
        if msg.adjacency.shape != (self.n, self.n) or msg.weights.shape != (self.n, self.n):
            self.stats["ignored"] += 1
            log.warning("robot %d: plan %d has the wrong team size, dropped", self.id, msg.ver)
            return []
        if not graphs.is_valid_adjacency(msg.adjacency) or graphs.check_weights(msg.weights, msg.adjacency, tol=1e-6):
            self.stats["bad_plan"] += 1
            log.warning("robot %d: plan %d is not a valid configuration, dropped", self.id, msg.ver)
            return []
        if self.latest_plan is None or msg.ver > self.latest_plan.ver:
            self.latest_plan = msg
        first = self._plans_received == 0
        self._plans_received += 1
        if msg.activate_at <= self.k and not (self.rejoin and first):
            # epoch activate_at has started without it: it takes effect at the next epoch started
            # (a rejoining robot's first plan is the team's current one, asked for: not late)
            self.stats["late_plans"] += 1
            log.info("robot %d: plan %d for epoch %d arrived during epoch %d (late)", self.id, msg.ver,
                     msg.activate_at, self.k)
        self.pending_plans[msg.ver] = ActivePlan(msg.ver, msg.activate_at, msg.adjacency, msg.weights, msg.positions)
        self.known_ver = max(self.known_ver, msg.ver)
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
            if self.lockstep and meas.plan_ver > self.known_ver and now < self._plan_wait_until.setdefault(
                    k, now + self.round_timeout):
                break  # the plan this epoch needs is still on its way (but never wait beyond a deadline)
            self._plan_wait_until.pop(k, None)
            if self.in_epoch:
                # the next epoch is here (realtime; in lockstep only when this robot was frozen or
                # a teammate died and the epoch was closed without it): close this one with what we have
                self.stats["aborted_epochs"] += 1
                out += self._finish(now)
            del self._queued_measurements[k]
            out += self._start_epoch(meas, now)
        return out

    def _adopt_plan(self, k: int) -> None:
        ready = [p for p in self.pending_plans.values() if p.activate_at <= k]
        if not ready:
            return
        newest = max(ready, key=lambda p: p.ver)
        self.plan = newest
        if newest.positions is not None:
            self.team_goal = np.array(newest.positions, dtype=float)
        for ver in [v for v in self.pending_plans if v <= newest.ver]:
            del self.pending_plans[ver]

    def _move(self) -> None:
        """One epoch's motion of every teammate: straight toward its goal, at most ``max_step``."""
        if self.team_goal is None:
            return
        gap = self.team_goal - self.team_pose
        dist = np.linalg.norm(gap, axis=1)
        arrived = dist <= self.max_step
        frac = np.where(arrived, 1.0, self.max_step / np.where(arrived, 1.0, dist))
        self.team_pose = np.where(arrived[:, None], self.team_goal, self.team_pose + gap * frac[:, None])
        self.pose = self.team_pose[self.id].copy()

    def _start_epoch(self, meas: Measurement, now: float) -> Outgoing:
        k = meas.k
        self.k = k
        self._adopt_plan(k)
        self._move()
        # eqs. (2)-(3): prediction with G at this tracker's own heading estimate; the covariance
        # with F or, under target.model = "ekf", the Jacobian of the step there (common.maths.dynamics)
        x, P = dynamics.predict(self.x, self.P, self.u, self.dt, self.Q, self.model)
        self.sensed = meas.z is not None
        self.value, self.omega0, self.x, self.P = self.rule.start(self.id, x, P, meas.z, meas.R)
        self.trace_R = float(np.trace(meas.R))
        self.neigh = np.flatnonzero(self.plan.adjacency[self.id]).tolist()
        if self.refuse_long_links:
            here = self.team_pose[self.id]
            near = [j for j in self.neigh if float(np.linalg.norm(self.team_pose[j] - here)) <= self.d_mc]
            self.stats["refused"] += len(self.neigh) - len(near)
            self.neigh = near
        self._terms = consensus.weight_terms(self.plan.weights[self.id])
        self._links = [(j, self.keys.link(self.id, j)) for j in self.neigh]  # this epoch's (neighbour, key)
        self.l = 0
        self.missing = 0
        self.in_epoch = True
        # drop buffered messages of epochs that are over
        for key in [key for key in self._buffer if key[0] < k]:
            self.stats["stale"] += len(self._buffer.pop(key))
            self._early.discard(key)
        if self.L == 0:
            return self._finish(now)  # the caller (_try_start) goes on with the next epoch
        out = self._send_round(now)
        return out + self._advance(now)

    def _send_round(self, now: float) -> Outgoing:
        self.deadline = now + self.round_timeout
        pv, k, l, i, s, value = self.plan.ver, self.k, self.l, self.id, self.s, self.value  # noqa: E741
        return [(key, Consensus(pv, k, l, i, j, s, value, now)) for j, key in self._links]

    def _on_consensus(self, msg: Consensus, now: float) -> Outgoing:
        """A neighbour's round-l value of epoch k."""
        if msg.receiver != self.id:
            self.stats["wrong_receiver"] += 1
            return []
        if not self.rule.fits(msg.s, msg.value):
            self.stats["wrong_rule"] += 1
            return []
        k, l, sender = msg.k, msg.l, msg.sender  # noqa: E741
        if k < self.k or (k == self.k and (l < self.l or not self.in_epoch)):
            self.stats["stale"] += 1
            return []
        self.silent.discard(sender)
        if k == self.k:
            if sender not in self.neigh:
                self.stats["non_neighbour"] += 1
                return []
            if msg.plan_ver != self.plan.ver:
                self.stats["wrong_plan"] += 1
                return []
        slot = (k, l)
        self._buffer.setdefault(slot, {})[sender] = msg
        if k == self.k:
            if l == self.l:
                return self._advance(now)
        else:
            self._early.add(slot)  # an epoch not started yet: checked against its plan when it starts
        return []

    def information(self) -> tuple[np.ndarray, np.ndarray]:
        """The information pair (Omega, q) of the round in progress (prior pair under the hybrid rule)."""
        return self.rule.information(self.value)

    def _advance(self, now: float, force: bool = False) -> Outgoing:
        """Run every round whose neighbour values are all in (or whose deadline has passed)."""
        out: Outgoing = []
        while self.in_epoch:
            slot = (self.k, self.l)
            got = self._buffer.get(slot, {})
            if slot in self._early:
                # validate what was buffered before this epoch's plan was known
                self._early.discard(slot)
                for j in [j for j, m in got.items() if j not in self.neigh or m.plan_ver != self.plan.ver]:
                    self.stats["non_neighbour" if j not in self.neigh else "wrong_plan"] += 1
                    del got[j]
            # every message in got is from a neighbour of this epoch's plan: all in when as many
            waiting = [] if len(got) == len(self.neigh) else [
                j for j in self.neigh if j not in got and j not in self.presence.gone and j not in self.silent]
            if waiting and not force:
                break
            if force and self.lockstep:
                self.silent.update(waiting)  # a frozen neighbour: not waited for again until heard from
            lost = len(self.neigh) - len(got)
            if lost:
                self.missing += lost
                self.stats["missing"] += lost
            force = False
            # eqs. (7)-(8) on the rule's value
            self.value = self.rule.combine(self.id, self._terms, self.value, {j: m.value for j, m in got.items()})
            self._buffer.pop(slot, None)
            self.l += 1
            if self.l < self.L:
                out += self._send_round(now)
            else:
                out += self._finish(now)
                # a measurement may already be waiting (realtime, or buffered): go on with it
                out += self._try_start(now)
                break
        return out

    def _finish(self, now: float) -> Outgoing:
        self.in_epoch = False
        self.deadline = float("inf")
        self.x, self.P = self.rule.posterior(self.value)
        hb = Heartbeat(self.k, self.id, self.trace_R, self.omega0, self.x.copy(), self.P.copy(),
                       self.pose.copy(), self.plan.ver, self.sensed, self.missing)
        self.last_heartbeat = hb
        return [(self.keys.heartbeat(self.id), hb)]
