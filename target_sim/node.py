"""Target node logic: the ground truth, every robot's measurement, and the epoch clock.

Sans I/O: handlers return the messages to publish. In **lockstep** the target starts epoch 0
on the launcher's ``go`` and epoch k+1 once every live robot's heartbeat of k is in (the poses
that k+1 is sensed from) and, when a new plan may follow epoch k, the base station's
acknowledgement of k: its ``EpochAck`` carries the newest plan version, which the measurements
of k+1 then require. A plan can only follow an epoch in which a sensor deteriorated (the target
applies the deteriorations itself, so it knows those epochs) or a node came or went (repairs, a
restarted base station): only then does the target wait for the ack, and every other epoch
starts one message hop sooner (heartbeats -> target, instead of heartbeats -> base station ->
ack -> target). The measurements name the same plan version either way: between two plans every
ack names the same one. In **realtime** it starts an epoch every 1 / rate_hz seconds, whatever
the team is doing.

Faults (issue 7), lockstep only: when the base station's token has vanished (or it missed a
deadline and has not acknowledged since), the target paces the epochs itself: epoch k+1 starts
once every live robot's heartbeat of k is in. Whatever happens, it never waits more than
``run.lockstep_timeout`` (plus the solver's time limit for the MISDP strategies) after emitting
an epoch. Neither path is ever taken in a run without faults.
"""

from __future__ import annotations

import logging

import numpy as np

from common.maths import dynamics, randomness, sensing
from common.scenario.config import Scenario
from common.scenario.layout import initial_positions
from common.transport.base import Outgoing, Presence
from common.wire.keys import Keys
from common.wire.messages import Control, EpochAck, Heartbeat, Measurement, Truth
from target_sim.schedule import deterioration_events

log = logging.getLogger(__name__)

#: after a node comes or goes, this many epochs wait for the base station's ack as well
_CAUTIOUS_EPOCHS = 3
#: realtime: s the epoch clock may fall behind before it resumes from now instead of catching up
#: (this process frozen, or not scheduled): the world the target simulates paused with it
CATCH_UP_LIMIT = 1.0


class TargetNode:
    """``resume_after=K``: a target restarted after it died mid-run. It replays epochs 0..K from
    the scenario's seeded streams (the truth, the deteriorations and the measurement noise are
    drawn whether or not a robot senses, so they do not depend on what the team did), asks the
    robots to repeat their latest heartbeat (``Control('resume')``: the poses the next epoch is
    sensed from, and the plan version they hold), and goes on with epoch K+1 without a 'go'. The
    truth it records is then the truth of a run without the restart. Deteriorations an operator
    injected (``Control('deteriorate')``) before the restart are not replayed."""

    def __init__(self, scenario: Scenario, keys: Keys | None = None, resume_after: int | None = None):
        self.scenario = scenario
        self.keys = keys or Keys()
        n = scenario.team.n
        seed = scenario.run.seed
        self.H = scenario.sensing.H_matrix
        self.noise_free = scenario.sensing.noise_free
        self.R = [scenario.sensing.R0_matrix.copy() for _ in range(n)]
        self.d_sen = scenario.sensing.d_sen_vector(n)
        self.Q = scenario.target.Q_matrix
        self.u = scenario.target.u
        self.x = np.array(scenario.target.x0, dtype=float)  # truth at epoch -1
        self.poses = initial_positions(scenario)
        self._process_rng = randomness.stream(seed, "process")
        self._det_rng = randomness.stream(seed, "deterioration")
        self._meas_rng = randomness.robot_streams(seed, n)
        # drawn as the epochs come (memory does not grow with T); the next event is held here
        self._events = deterioration_events(scenario, randomness.stream(seed, "schedule"))
        self._next_event: tuple[int, int] | None = next(self._events, None)
        self._injected: list[tuple[int, float]] = []  # operator-requested deteriorations
        self.k = -1  # last epoch emitted
        self.plan_ver = 0
        self._version_k = -1  # the epoch of the last ack whose plan version was taken
        self.running = False
        self.finished = False
        self.lockstep = scenario.run.mode == "lockstep"
        self.period = 1.0 / scenario.run.rate_hz
        self._next_epoch_at = 0.0
        rc = scenario.reconfig
        # twice the base station's own epoch deadline, so that it closes an epoch without a frozen robot first
        self.ack_timeout = (2 * scenario.run.lockstep_timeout
                            + (rc.time_limit if rc.strategy in ("accg", "tccg") else 0.0))
        self._emitted_at = float("inf")
        self._hb_of_k: set[int] = set()  # robots whose heartbeat of epoch self.k is in
        self._acked_k, self._acked_at = -1, 0.0  # the base station's last ack of the current epoch
        self._unposed: set[int] = set()  # robots whose heartbeat missed the grace: not waited for
        self.pose_grace = min(1.0, scenario.run.lockstep_timeout)  # s after the ack
        self.presence = Presence()  # "base" and robot labels; .gone: their tokens vanished
        self.base_silent = False  # missed the ack deadline, no ack since
        self._deteriorated_k = -1  # the last epoch at which a sensor deteriorated
        self._liveliness_k: int | None = None  # the epoch at the last node that came or went
        self.stats = {"ignored": 0, "ack_timeouts": 0, "self_paced": 0, "acks_awaited": 0, "resumed_after": -1}
        self._resume_started: float | None = None  # resuming: when the first tick came
        self._resume_asked = -float("inf")
        self.resuming = resume_after is not None and resume_after >= 0
        if self.resuming:
            for k in range(min(resume_after, scenario.time.T - 1) + 1):
                self.emit_epoch(k)  # the same draws as the first life made; nothing is published
            self.k = min(resume_after, scenario.time.T - 1)
            self.running = True
            self.stats["resumed_after"] = self.k

    def subscriptions(self) -> list[str]:
        return [self.keys.control, self.keys.ack, self.keys.all_heartbeats]

    def hot_subscription(self) -> str:
        """The busiest key: every robot's heartbeat, every epoch."""
        return self.keys.all_heartbeats

    def liveliness_watch(self) -> str:
        return self.keys.alive("*", "*")

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outgoing:
        parts = key.rsplit("/", 2)
        name = "base" if parts[-2] == "base" else (parts[-1] if parts[-2] == "robot" else None)
        if name is None:
            return []
        self._liveliness_k = self.k  # a repair or a restarted base station may publish a plan
        change = self.presence.update(name, alive)
        if alive:
            if name == "base":
                self.base_silent = False
            return []
        return self._maybe_self_pace(now) if change == "left" else []

    def _live_robots(self) -> set[int]:
        """Robots whose liveliness token has not vanished."""
        return {i for i in range(len(self.R)) if str(i) not in self.presence.gone}

    def _base_unavailable(self) -> bool:
        return "base" in self.presence.gone or self.base_silent

    def _maybe_self_pace(self, now: float) -> Outgoing:
        """Without a base station, epoch k+1 starts when every live robot's heartbeat of k is in."""
        if not (self.lockstep and self.running and self._base_unavailable()):
            return []
        if self._live_robots() <= self._hb_of_k:
            self.stats["self_paced"] += 1
            return self._advance(now)
        return []

    # --- handlers ----------------------------------------------------------------------
    def on_message(self, key: str, msg, now: float) -> Outgoing:
        if isinstance(msg, Control):
            return self._on_control(msg, now)
        if isinstance(msg, EpochAck):
            if self._version_k < msg.k <= self.k:  # acks come in epoch order: a stale or corrupted one names none
                self._version_k = msg.k
                self.plan_ver = max(self.plan_ver, msg.plan_ver)
            self.base_silent = False
            if self.lockstep and self.running and msg.k == self.k:
                self._acked_k, self._acked_at = msg.k, now
                return self._advance_when_posed(now)
            return []
        if isinstance(msg, Heartbeat):
            if 0 <= msg.robot < len(self.poses) and msg.pose.shape == (3,):
                self.poses[msg.robot] = msg.pose
                self._unposed.discard(msg.robot)
                if self.resuming:
                    if msg.k == self.k:  # the answers to its question (not a stale or corrupted heartbeat)
                        self.plan_ver = max(self.plan_ver, msg.plan_ver)
                        self._hb_of_k.add(msg.robot)
                    return self._resume(now)
                if msg.k == self.k:
                    self._hb_of_k.add(msg.robot)
                    if self.lockstep and (self._acked_k == self.k or not self._ack_required()):
                        return self._advance_when_posed(now)
                    return self._maybe_self_pace(now)
            else:
                self.stats["ignored"] += 1
            return []
        self.stats["ignored"] += 1
        return []

    def _ack_required(self) -> bool:
        """Lockstep: whether epoch k+1 waits for the base station's ack of k, because a plan may
        follow k: a sensor deteriorated at k, or a node came or went in the last
        ``_CAUTIOUS_EPOCHS`` epochs (a repair plan, a restarted base station learning versions)."""
        return (self.k == self._deteriorated_k
                or (self._liveliness_k is not None and self.k <= self._liveliness_k + _CAUTIOUS_EPOCHS))

    def _advance_when_posed(self, now: float, force: bool = False) -> Outgoing:
        """Lockstep: start k+1 once this node holds every live robot's heartbeat of k (called on
        the last one, or on the ack when :meth:`_ack_required`), so sensing at k+1 uses the poses
        of k whatever the order in which the ack and the heartbeats arrive (they travel different
        paths). A robot whose heartbeat misses the grace after the ack is not waited for again
        until heard from."""
        if not self.running:  # a 'stop' came (or the run is over): no epoch follows, whatever comes
            return []
        waiting = self._live_robots() - self._unposed - self._hb_of_k
        if waiting and not force:
            return []
        self._unposed |= waiting
        return self._advance(now)

    def _resume(self, now: float) -> Outgoing:
        """Resuming: ask for the robots' latest heartbeats (again every 0.5 s, a restarted
        session's first puts may be lost), and start epoch K+1 once every robot whose token is
        present has answered with its heartbeat of K, or after ``pose_grace``."""
        out: Outgoing = []
        if self._resume_started is None:
            self._resume_started = now
        if now - self._resume_asked >= 0.5:
            self._resume_asked = now
            out.append((self.keys.control, Control("resume", value=float(self.k))))
        present = {int(r) for r in self.presence.seen if r != "base" and r not in self.presence.gone}
        answered = bool(present) and present <= self._hb_of_k
        # realtime: the clock waits one period at most (lockstep: the pose grace)
        grace = self.pose_grace if self.lockstep else self.period
        if answered or now - self._resume_started >= grace:
            self.resuming = False
            # robots that are not there now (dead before the restart) are not waited for
            self._unposed |= set(range(len(self.R))) - present
            self._next_epoch_at = now
            log.warning("target: resumed after epoch %d (%d robots answered)", self.k, len(self._hb_of_k))
            if self.running:  # a 'stop' while it resumed: no epoch follows
                out += self._advance(now)
        return out

    def wake_at(self) -> float | None:
        """The time of :meth:`on_tick`'s next timed action: realtime, the next epoch; else None
        (lockstep, and a resume waiting for answers: the shell's own pace serves its timeouts)."""
        if self.running and not self.lockstep and not self.resuming:
            return self._next_epoch_at
        return None

    def on_tick(self, now: float) -> Outgoing:
        if self.resuming:
            return self._resume(now)
        if self.running and not self.lockstep and now >= self._next_epoch_at:
            behind = now - self._next_epoch_at
            if behind > CATCH_UP_LIMIT:
                # the epochs due meanwhile would go out in a burst, one a turn (at 10 Hz a 5 s freeze
                # was 50 epochs within milliseconds: no consensus round in any, the recorder writing
                # them before their measurements came)
                log.warning("target: its epoch clock was %.1f s behind after epoch %d (frozen, or not scheduled): "
                            "the epochs resume from now", behind, self.k)
                self.stats["clock_resumed"] = self.stats.get("clock_resumed", 0) + 1
                self._next_epoch_at = now
            return self._advance(now)
        if self.running and self.lockstep and self._acked_k == self.k and now >= self._acked_at + self.pose_grace:
            return self._advance_when_posed(now, force=True)
        if self.running and self.lockstep and now >= self._emitted_at + self.ack_timeout:
            # no ack, or not every live robot's heartbeat, in time: a frozen base station or robot
            self.stats["ack_timeouts"] += 1
            self.base_silent = True
            return self._advance(now)
        return []

    def _on_control(self, msg: Control, now: float) -> Outgoing:
        if msg.command == "go" and not self.running and not self.finished:
            self.running = True
            self._next_epoch_at = now
            return self._advance(now)
        if msg.command == "deteriorate" and 0 <= msg.robot < len(self.R):
            self._injected.append((msg.robot, msg.value if msg.value > 0 else self.scenario.deterioration.scale))
            return []
        if msg.command == "stop":
            if self.running:  # no part of the run sends one: a rogue's, put without an ACL (--no-auth)
                log.warning("target: told to stop after epoch %d (a 'stop' on %s): no epoch follows", self.k,
                            self.keys.control)
            self.running = False
            return []
        self.stats["ignored"] += 1
        return []

    # --- the epoch ---------------------------------------------------------------------
    def _advance(self, now: float) -> Outgoing:
        if self.k + 1 >= self.scenario.time.T:
            self.running = False
            self.finished = True
            return [(self.keys.control, Control("end", value=float(self.k)))]
        if self.lockstep and self.k >= 0 and self._ack_required():
            self.stats["acks_awaited"] += 1
        self.k += 1
        # realtime: the epoch's stamp is when it was due on this clock (t_0 + k / rate_hz, not when
        # this tick came): the robots slot their rounds from it (robot_agent.rounds)
        stamp = 0.0 if self.lockstep else self._next_epoch_at
        self._next_epoch_at += self.period
        self._emitted_at = now
        self._hb_of_k = set()
        return self.emit_epoch(self.k, stamp)

    def _scheduled_at(self, k: int) -> list[int]:
        """The robots whose sensor the schedule deteriorates at epoch k (in schedule order);
        events of epochs before k that were never emitted are passed over."""
        robots = []
        while self._next_event is not None and self._next_event[0] <= k:
            if self._next_event[0] == k:
                robots.append(self._next_event[1])
            self._next_event = next(self._events, None)
        return robots

    def emit_epoch(self, k: int, stamp: float = 0.0) -> Outgoing:
        """Step the truth to epoch k, apply k's deterioration events, emit truth and measurements
        (stamped ``stamp``: realtime, the time epoch k was due)."""
        dt = self.scenario.time.dt
        # eq. (1) with the true heading
        self.x = dynamics.step(self.x, self.u, dt, self.Q, self._process_rng)
        scale, draw = self.scenario.deterioration.scale, self.scenario.deterioration.draw
        for r in self._scheduled_at(k):
            self.R[r] = sensing.deteriorate(self.R[r], self._det_rng, scale, draw)
            self._deteriorated_k = k
        for r, s in self._injected:
            self.R[r] = sensing.deteriorate(self.R[r], self._det_rng, s, draw)
            self._deteriorated_k = k
        self._injected.clear()
        position = dynamics.position3d(self.x, self.scenario.target.altitude)
        out: Outgoing = [(self.keys.truth, Truth(k, self.x.copy(), position))]
        plan_ver = self.plan_ver if self.lockstep else -1
        for i in range(len(self.R)):
            # the noise is drawn whether or not the robot senses, so every robot's stream stays
            # aligned across runs whose formations differ
            z = sensing.measure(self.x, self.H, self.R[i], self._meas_rng[i])
            if self.noise_free:
                z = self.H @ self.x  # sensing.noise_free: the draw above is made all the same
            seen = sensing.in_range(self.poses[i], position, self.d_sen[i])
            out.append((self.keys.measurement(i), Measurement(k, i, z if seen else None, self.R[i].copy(), plan_ver,
                                                                   stamp)))
        return out
