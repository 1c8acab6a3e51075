"""Base-station node logic: watch the heartbeats, detect deterioration, publish plans.

Sans I/O. An epoch is *closed* when every robot's heartbeat of it is in (lockstep) or its
deadline has passed (realtime). Closing epoch k:

1. For every robot i (in label order) with Tr(R_i[k]) > Tr(R_i[k-1]) — a deterioration event
   at f_p = k — ask the strategy for a new configuration from the current one, Omega_j(0) at k
   and Tr(P_j) at k-1. Where a live robot's heartbeat of k is missing (one restarted after a
   death, not heard from yet; in realtime, one late past the deadline) the event waits for
   the first epoch k' that has every live robot's, and is solved and reported at k' (its
   message says from which epoch it waited); it is an error event once an epoch closes
   ``DEFER_LIMIT`` s later still without one, or its robot is lost, or the run ends. A usable
   answer becomes plan ``ver + 1`` with ``activate_at = k + plan_lead``; an unusable one
   (infeasible, error), or a usable one that fails the plan's checks (:func:`_plan_problems`:
   shape, graph, weights, connectivity, edge budget), keeps the current plan and says why; so
   does the answer of the current configuration (none is sent, except by ``keep``).
2. Publish an :class:`EventReport` per event and an :class:`EpochAck` for k.

Faults (issue 7). The base station follows the robots' liveliness tokens. A robot whose token
vanishes is taken out of the graph at once (``base_station.repair``: isolated row with weight 1
on its diagonal, the survivors reconnected with at most ``reconfig.repair_budget`` new edges,
Metropolis weights), and epochs close without it; one that comes back is linked to its nearest
teammate by a new plan. In lockstep an epoch also closes ``run.lockstep_timeout`` after its
first heartbeat (a frozen robot), and the robots missing then are not waited for again until
they are heard from. A base station started with ``recover=True`` (a restart mid-run) takes the
newest plan the robots report (their plan queryables, delivered as :class:`Plan` messages), never
issues a version at or below any version seen in a heartbeat, and closes epochs from the first
heartbeat it hears.

Plans (issue 14). With a ``signer`` (built by the shell from ``--plan-key``; :mod:`common.wire.signing`)
every plan this station issues is signed as it is made, and a plan recovered from the robots is
adopted only if its signature verifies (``verifier``; counted as ``forged_plan`` otherwise).
The activation epoch: in lockstep ``k + plan_lead`` (the next measurements wait for the plan).
In realtime the robots do not wait, so the epoch is chosen when the plan is ready, from the
epoch clock the heartbeats show: the first heartbeat of epoch k0 arrived at t0, after k0 began,
so by time t the robots have started at most epoch ``k0 + 1 + floor((t - t0) * rate_hz)``; the
plan activates ``plan_lead`` epochs after the latest epoch they may have started by the time it
is ready, counted with a fifth of an epoch more for the message's trip
(:data:`REALTIME_MARGIN`). A solve that takes longer than an epoch (the formation synthesis, the
MISDP strategies) thus pushes the activation back instead of making the plan late.
"""

from __future__ import annotations

import dataclasses
import logging
import numbers
import time

import numpy as np

from base_station import live_team
from base_station import repair as graph_repair
from base_station.reconfig import STATUSES, ReconfigRequest, ReconfigResult
from base_station.strategies import make_strategy
from common.maths import graphs
from common.scenario.config import Scenario
from common.scenario.layout import initial_adjacency, initial_weights
from common.scenario.sections import MAX_EPOCHS
from common.transport.base import Outgoing, Presence
from common.wire.keys import Keys
from common.wire.messages import PLAN_VER_LIMIT, Control, EpochAck, EventReport, Heartbeat, Plan

log = logging.getLogger(__name__)

#: Tr(R) must grow by more than this (relative) to count as a deterioration
_TRACE_TOL = 1e-12
#: realtime: the part of an epoch a plan is given for its trip to the robots (see the module doc)
REALTIME_MARGIN = 0.2
#: s a deterioration waits for the heartbeat of every live robot (a restarted robot is live from
#: its token on, and its first heartbeat comes about 1.5 s after its death) before it is given up
DEFER_LIMIT = 10.0
#: seconds a restarted base station waits for the robots' answers to its plan question
RECOVERY_QUERY_TIMEOUT = 1.0
#: realtime: a robot whose latest heartbeat is this many seconds of epochs behind the team's is
#: taken out of the plan (``robot_silent``) until it is heard again, well before its session lease
#: runs out. Its neighbours kept sending it 15 values an epoch: the router's queue to the frozen
#: process filled, and when the router closed its session at the lease, every put of the team
#: waited until the process thawed (the whole team stood still from the lease to the thaw)
SILENT_AFTER = 1.0
#: realtime: seconds more a robot present but not heard yet is given before its silence counts (it
#: just joined or came back: its first heartbeat comes about 1.5 s after its session does); with
#: SILENT_AFTER alone a thawed robot was cut again 1 s after its rejoin, and linked in again 0.2 s later
JOIN_GRACE = 2.0


class BaseStationNode:
    def __init__(self, scenario: Scenario, keys: Keys | None = None, strategy=None, formation=None,
                 recover: bool = False, signer=None, verifier=None):
        self.scenario = scenario
        self.keys = keys or Keys()
        self.n = scenario.team.n
        rc = scenario.reconfig
        # a strategy given for an experiment is recorded as itself. Its name travels in the plans:
        # "initial", "repair" and "none" mean no reconfiguration to the robots (robot_agent.plans,
        # the authors' self-loop) and "repair" a repair to the fault monitor, so a strategy of
        # one's own takes a name of its own
        given = getattr(strategy, "name", None)
        self.strategy_name = given if strategy is not None and isinstance(given, str) and given else rc.strategy
        self.strategy = (strategy if strategy is not None
                         else make_strategy(rc.strategy, **_strategy_options(rc, scenario.team)))
        #: optional formation synthesizer: callable(plan_adjacency, heartbeats, k) -> positions or None
        if formation is None and scenario.formation.synthesize:
            from base_station.formation_planner import FormationPlanner

            formation = FormationPlanner(scenario)
        self.formation = formation
        #: Plan -> signed Plan, and Plan -> bool (common.wire.signing); None: plans are not signed
        self.signer, self.verifier = signer, verifier
        self.plan = self._signed(Plan(0, 0, initial_adjacency(scenario), initial_weights(scenario), None, "initial"))
        self.plans: list[Plan] = [self.plan]
        self.heartbeats: dict[int, dict[int, Heartbeat]] = {}
        self.last_trace_R: dict[int, float] = {}
        self.last_trace_P = np.full(self.n, float(np.trace(scenario.prior.P0_matrix)))
        self.closed_k = -1
        self.lockstep = scenario.run.mode == "lockstep"
        self.epoch_deadline = 1.0 / scenario.run.rate_hz if not self.lockstep else scenario.run.lockstep_timeout
        # faults: robots whose token vanished (out of the graph), robots that missed an epoch
        # deadline (not waited for until their next heartbeat); empty in a run without faults
        self.presence = Presence()  # robots' liveliness tokens; .gone: the robots lost
        self.silent: set[int] = set()
        self.cut: set[int] = set()  # realtime: robots out of the plan for their silence (SILENT_AFTER)
        #: realtime: the epoch each robot's silence is counted from: its latest heartbeat's, or the
        #: team's latest when it rejoined (its first heartbeat is still to come)
        self._heard_k: dict[int, int] = {}
        self._grace: dict[int, int] = {}  # realtime: robot -> the epoch before which it is not cut (JOIN_GRACE)
        self.recovering = recover
        self.restarted = recover  # for good: robots it never saw (dead before it started) are not live
        self._heard: set[int] = set()  # robots whose heartbeat a restarted station has had
        self.ended = False
        self.ver_floor = 0  # the highest plan version the team runs, learnt after a restart
        # only a restarted station (recover=True) learns versions from heartbeats, and only until
        # it has closed its first epoch; later, a version it did not issue is counted, not believed
        self._learning_versions = recover
        self.max_k_seen = -1
        self._latest_k: dict[int, int] = {}  # robot -> the latest epoch of its heartbeats
        self._max_k_seen_at = 0.0  # when the first heartbeat of epoch max_k_seen arrived
        self._clock = (0.0, 0.0)  # (now, perf_counter()) at the start of the handler at work
        self.poses = np.zeros((self.n, 3))
        self._first_seen: dict[int, float] = {}
        self.events: list[EventReport] = []
        #: robot -> (its trace of R before, the epoch, when): deteriorations that wait for every live
        #: robot's heartbeat (a robot restarted after a death), solved at the first epoch that has them
        self._deferred: dict[int, tuple[float, int, float]] = {}
        self.latencies: list[float] = []  # seconds from the heartbeat that closed an epoch to its plan
        self.stats = {"ignored": 0, "late": 0, "closed_at_deadline": 0, "repairs": 0, "recovered_ver": 0,
                      "unknown_plan_ver": 0, "forged_plan": 0}

    def subscriptions(self) -> list[str]:
        return [self.keys.all_heartbeats, self.keys.control]

    def hot_subscription(self) -> str:
        """The busiest key: every robot's heartbeat, every epoch."""
        return self.keys.all_heartbeats

    def liveliness_watch(self) -> str:
        return self.keys.alive("robot", "*")

    def on_message(self, key: str, msg, now: float) -> Outgoing:
        self._clock = (now, time.perf_counter())
        if isinstance(msg, Heartbeat):
            return self._on_heartbeat(msg, now)
        if isinstance(msg, Plan):
            return self._on_recovered_plan(msg)
        if isinstance(msg, Control):
            if msg.command == "end":
                self.ended = True  # the team is going home: no more repairs
                return [self._given_up(i, "the run ended before it had every live robot's heartbeat")
                        for i in sorted(self._deferred)]
            return []
        self.stats["ignored"] += 1
        return []

    def on_tick(self, now: float) -> Outgoing:
        self._clock = (now, time.perf_counter())
        out: Outgoing = []
        for k in sorted(self.heartbeats):
            if k > self.closed_k and now - self._first_seen[k] >= self.epoch_deadline:
                if self.lockstep:
                    # a frozen robot: close without it, and do not wait for it again until heard from
                    self.silent.update(i for i in range(self.n) if i not in self.heartbeats[k])
                    self.stats["closed_at_deadline"] += 1
                out += self._close_epoch(k, now)
        out += self._close_ready(now)  # the complete ones behind it, at once
        return out + self._cut_the_silent(now)

    def _cut_the_silent(self, now: float) -> Outgoing:
        """Realtime: take out of the plan each robot whose heartbeats stopped ``SILENT_AFTER`` of
        epochs before the team's latest (a frozen or starved process whose token is still there)."""
        if self.lockstep or self.ended or self.max_k_seen < 0:
            return []
        behind = self._epochs_in(SILENT_AFTER)
        out: Outgoing = []
        for i, k in sorted(self._heard_k.items()):
            since = max(k, self._grace.get(i, -1))  # not heard since it joined: from the end of its grace
            if (self.max_k_seen - since >= behind and i not in self.cut and i not in self.presence.gone
                    and not self._isolated(i)):
                self.cut.add(i)
                log.warning("robot %d silent since epoch %d (the team is at %d)", i, since, self.max_k_seen)
                out += self._publish_repair(i, "robot_silent", now)
        return out

    # --- faults -----------------------------------------------------------------------------
    def on_liveliness(self, key: str, alive: bool, now: float) -> Outgoing:
        i = self.keys.robot_of_token(key, self.n)
        if i is None or self.ended:
            return []
        self._clock = (now, time.perf_counter())
        change = self.presence.update(i, alive)
        if self._before_the_run():
            # a robot restarted (or a router) before the first epoch: the run starts from plan 0 as
            # in memory. A plan put now reached robots before the recorder listened, so the team ran
            # on a graph the run database never had; who is still gone is repaired at the first heartbeat
            return []
        if alive:
            self._silence_counts_from_now(i)  # present: silent from here on if no heartbeat comes
        if change == "returned" or (change == "joined" and self._isolated(i)):
            # back after a death; or, to a restarted base station, present but out of the plan it holds
            self.silent.add(i)  # expected again from its first heartbeat on
            return self._publish_repair(i, "robot_rejoined", now)
        if change == "left":
            self.cut.discard(i)  # out of the plan already; lost now (the repair below records it)
            out = [self._given_up(i, f"robot {i} is not alive")] if i in self._deferred else []
            out += self._publish_repair(i, "robot_lost", now)
            return out + self._close_ready(now)
        return []

    def _silence_counts_from_now(self, i: int) -> None:
        """Realtime: robot i's silence is counted from the team's latest epoch (it joined or was
        linked in again; its first heartbeat is still to come). Before any heartbeat the first one
        sets it for every robot present (:meth:`_on_heartbeat`)."""
        if self.max_k_seen >= 0:
            self._heard_k[i] = max(self._heard_k.get(i, -1), self.max_k_seen)
            self._grace[i] = self.max_k_seen + self._epochs_in(JOIN_GRACE)

    def _epochs_in(self, seconds: float) -> int:
        """Realtime: how many epochs ``seconds`` hold (SILENT_AFTER, JOIN_GRACE), at least one."""
        return max(1, round(seconds * self.scenario.run.rate_hz))

    def _before_the_run(self) -> bool:
        """No heartbeat yet, and not restarted mid-run: the team has not begun its first epoch."""
        return self.max_k_seen < 0 and not self.restarted

    def _given_up(self, robot: int, why: str) -> tuple[str, EventReport]:
        """The error event of a deferred deterioration that will not be solved (its robot lost,
        the run's end), at the epoch it came at: every deterioration has its event."""
        before, k, _ = self._deferred.pop(robot)
        return self._error_event(k, robot, before, self.last_trace_R.get(robot, before),
                                 f"deferred (waiting for every live robot's heartbeat): {why}: configuration kept")

    def _error_event(self, k: int, robot: int, before: float, after: float, message: str) -> tuple[str, EventReport]:
        """An event that keeps the configuration without asking the strategy, recorded and logged."""
        report = EventReport(k, robot, before, after, self.strategy_name, "error", -1, float("nan"), 0.0, message)
        self.events.append(report)
        log.warning("event at %d for robot %d: %s", k, robot, message)
        return (self.keys.event, report)

    def _isolated(self, i: int) -> bool:
        """Robot i has no link in the current plan (a repair took it out)."""
        return self.n > 1 and not bool(np.asarray(self.plan.adjacency)[i].any())

    def _activation_epoch(self, k: int | None = None) -> int:
        """The epoch a plan published now activates at. Lockstep: ``k + plan_lead`` for a plan
        made when closing epoch ``k`` (an event), ``closed_k + 1 + plan_lead`` otherwise (a
        repair): the next epoch's measurements wait for it. Realtime: ``plan_lead`` epochs after
        the latest one the robots may have started by the time it reaches them (module doc)."""
        lead = self.scenario.reconfig.plan_lead
        if self.lockstep:
            started = k if k is not None else self.closed_k + 1
        else:
            now, perf = self._clock
            elapsed = 0.0 if self.max_k_seen < 0 else max(0.0, now + (time.perf_counter() - perf) - self._max_k_seen_at)
            started = (max(self.closed_k, self.max_k_seen) + 1
                       + int(elapsed * self.scenario.run.rate_hz + REALTIME_MARGIN))
        # reconfig.plan_lead is bounded so that k + plan_lead fits for k < T; a repair after the last
        # epoch, or a realtime clock past T, could still go a few epochs beyond: such a plan never
        # takes effect in this run, and is sent all the same
        return min(started + lead, MAX_EPOCHS)

    def _signed(self, plan: Plan) -> Plan:
        return self.signer(plan) if self.signer is not None else plan

    def _publish_repair(self, robot: int, status: str, now: float) -> Outgoing:
        t0 = time.perf_counter()
        if status in ("robot_lost", "robot_silent"):
            r = graph_repair.repair(self.plan.adjacency, self._out(), self.poses,
                                    self.scenario.reconfig.repair_budget)
        else:
            r = graph_repair.rejoin(self.plan.adjacency, robot, self._out(), self.poses)
        k = self.closed_k + 1
        ver = max(self.plan.ver, self.ver_floor) + 1
        self.plan = self._signed(Plan(ver, self._activation_epoch(), r.adjacency, r.weights, None, "repair", robot, k))
        self.plans.append(self.plan)
        self.stats["repairs"] += 1
        note = (f"added {list(r.added)}, removed {list(r.removed)}" + ("" if r.connected else
                f"; still disconnected after {self.scenario.reconfig.repair_budget} added edges"))
        log.warning("%s: robot %d; plan %d activates at %d (%s)", status, robot, ver, self.plan.activate_at, note)
        report = EventReport(k, robot, 0.0, 0.0, "repair", status if r.connected else status + "_disconnected",
                             ver, float(len(r.added)), time.perf_counter() - t0, note)
        self.events.append(report)
        return [(self.keys.plan, self.plan), (self.keys.event, report)]

    def _on_recovered_plan(self, msg: Plan) -> Outgoing:
        """A plan a robot holds (answer to a restarted base station's query): adopt the newest."""
        if msg.adjacency.shape != (self.n, self.n) or msg.weights.shape != (self.n, self.n) \
                or graphs.check_weights(msg.weights, msg.adjacency, tol=1e-6):
            self.stats["ignored"] += 1
            return []
        if self.verifier is not None and not self.verifier(msg):
            self.stats["forged_plan"] += 1
            log.warning("a robot answered with plan %d, which is not signed by this station's key: ignored", msg.ver)
            return []
        if msg.ver > self.plan.ver:
            self.plan = msg
            self.plans.append(msg)
            self.stats["recovered_ver"] = msg.ver
            log.warning("recovered plan %d from the team", msg.ver)
            # robots that are here but out of that plan (they came back while no base station ran)
            out: Outgoing = []
            for i in sorted(self.presence.seen - self.presence.gone):
                if self._isolated(i):
                    self.silent.add(i)
                    self._silence_counts_from_now(i)
                    out += self._publish_repair(i, "robot_rejoined", 0.0)
            return out
        return []

    # --- serving and asking (common.transport.base: the host puts them to the transport) -------
    _recovery_asked = False

    def served(self, now: float) -> Outgoing:
        """The current plan, for a late joiner's question (``Keys.plan``)."""
        return [(self.keys.plan, self.plan)]

    def queries(self, now: float) -> list[tuple[str, float]]:
        """Restarted (``recover=True``), it asks once, as it starts, which plan every robot holds;
        the answers come to :meth:`on_message` and the newest is adopted."""
        if self.recovering and not self._recovery_asked:
            self._recovery_asked = True
            return [(self.keys.all_robot_plans, RECOVERY_QUERY_TIMEOUT)]
        return []

    def _live(self) -> list[int]:
        """Robots whose token has not vanished; to a restarted station, only those whose token or
        heartbeat it has seen (a robot that died before it started never has a token to vanish)."""
        return [i for i in range(self.n) if i not in self.presence.gone and i not in self.cut
                and (not self.restarted or i in self.presence.seen or i in self._heard)]

    def _out(self) -> set[int]:
        return set(range(self.n)) - set(self._live())

    def _expected(self) -> set[int]:
        """The heartbeats an epoch waits for (a robot a restarted station never heard of is waited
        for once, until the epoch deadline makes it silent)."""
        return {i for i in range(self.n) if i not in self.presence.gone and i not in self.silent
                and i not in self.cut}

    def _close_ready(self, now: float) -> Outgoing:
        """Close the next epochs whose expected heartbeats are all in (:meth:`_closable`)."""
        out: Outgoing = []
        while self._closable(self.closed_k + 1):
            out += self._close_epoch(self.closed_k + 1, now)
        return out

    def _closable(self, k: int) -> bool:
        """Whether epoch k can close: every expected heartbeat of it is in, or each expected robot
        whose heartbeat of k is missing has sent one of a later epoch. A robot's heartbeats come
        in epoch order, so that one will never come: the robot skipped k (its measurement never
        reached it, the target's session cut as it thawed from a freeze). Such an epoch used to
        wait for its deadline (``run.lockstep_timeout``), and every later one with it: the base
        station stayed 5 s behind the team for the rest of the run, its plans 50 epochs late."""
        if k > self.max_k_seen:
            return False  # nothing of k or later yet
        got = self.heartbeats.get(k, {})
        return all(i in got or self._latest_k.get(i, -1) > k for i in self._expected())

    def _on_heartbeat(self, hb: Heartbeat, now: float) -> Outgoing:
        if not 0 <= hb.robot < self.n or hb.omega0.shape[0] != hb.P.shape[0] or hb.k >= self.scenario.time.T:
            self.stats["ignored"] += 1
            return []
        self.silent.discard(hb.robot)
        self._heard.add(hb.robot)
        self.poses[hb.robot] = hb.pose  # before a repair below picks the nearest teammates
        back: Outgoing = []
        # a heartbeat of now, not one queued while it stood still
        if hb.k > self.max_k_seen - self._epochs_in(SILENT_AFTER):
            self._heard_k[hb.robot] = max(self._heard_k.get(hb.robot, -1), hb.k)
            self._grace.pop(hb.robot, None)  # heard: its silence counts from its heartbeats alone
            if hb.robot in self.cut:
                self.cut.discard(hb.robot)  # heard again: back in the plan (one whose token went rejoins by it)
                if hb.robot not in self.presence.gone and not self.ended:
                    back = self._publish_repair(hb.robot, "robot_rejoined", now)
        if hb.plan_ver > max(self.plan.ver, self.ver_floor):
            if self._learning_versions and hb.plan_ver < PLAN_VER_LIMIT:
                self.ver_floor = hb.plan_ver  # a restarted station learns what the team runs
            else:
                # this station authored every version since it started (or no plan has such a
                # version): a higher one is forged or corrupt
                self.stats["unknown_plan_ver"] += 1
        first = self._before_the_run()
        if self.max_k_seen < 0:  # the first heartbeat (restarted or not): every robot present is expected from now
            for i in self.presence.seen - self.presence.gone:
                if i not in self._heard_k:
                    self._heard_k[i], self._grace[i] = hb.k, hb.k + self._epochs_in(JOIN_GRACE)
        if hb.k > self.max_k_seen:
            self.max_k_seen, self._max_k_seen_at = hb.k, now
        out: Outgoing = back
        if first:  # the first heartbeat: a robot lost before the run is repaired now
            for i in sorted(self.presence.gone):
                out += self._publish_repair(i, "robot_lost", now)
        self._latest_k[hb.robot] = max(self._latest_k.get(hb.robot, -1), hb.k)
        if self.recovering:
            # a restarted base station: the team is at epoch hb.k; take up from there
            self.recovering = False
            self.closed_k = max(self.closed_k, hb.k - 1)
        if hb.k <= self.closed_k:
            self.stats["late"] += 1
            return out
        self.heartbeats.setdefault(hb.k, {})[hb.robot] = hb
        self._first_seen.setdefault(hb.k, now)
        # close the next epoch and any later closable ones, in order (a heartbeat of a later
        # epoch can be what lets the next one close: :meth:`_closable`)
        return out + self._close_ready(now)

    # --- closing an epoch --------------------------------------------------------------
    def _close_epoch(self, k: int, now: float) -> Outgoing:
        self._learning_versions = False
        hbs = self.heartbeats.pop(k, {})
        self._first_seen.pop(k, None)
        self.closed_k = k
        out: Outgoing = []
        for i in sorted(hbs):
            before = self._deferred[i][0] if i in self._deferred else self.last_trace_R.get(i)
            after = hbs[i].trace_R
            if before is not None and after > before * (1 + _TRACE_TOL):
                out += self._handle_event(k, i, before, after, hbs)
            else:
                self._deferred.pop(i, None)  # back to where it was: nothing left to solve
        for i, hb in hbs.items():
            self.last_trace_R[i] = hb.trace_R
            self.last_trace_P[i] = float(np.trace(hb.P))
        out.append((self.keys.ack, EpochAck(k, self.plan.ver)))
        return out

    def _handle_event(self, k: int, robot: int, before: float, after: float,
                      hbs: dict[int, Heartbeat]) -> Outgoing:
        t0 = time.perf_counter()
        if self.strategy is None:
            report = EventReport(k, robot, before, after, "none", "none", -1, float("nan"), 0.0,
                                 "strategy none: configuration kept")
            self.events.append(report)
            return [(self.keys.event, report)]
        # the live team: robots whose token has not vanished (a dead robot is isolated in the plan)
        live = self._live()
        problem = None
        now = self._clock[0]
        if robot not in live:
            problem = f"robot {robot} is not alive: configuration kept"
        elif len(live) < 2:
            problem = "fewer than two live robots: configuration kept"
        elif not set(live) <= set(hbs):
            waiting = self._deferred.get(robot)
            missing = sorted(set(live) - set(hbs))
            if waiting is None:
                self._deferred[robot] = (before, k, now)
                log.warning("event at %d for robot %d deferred: no heartbeat of epoch %d from live robot(s) %s "
                            "(restarted, or late); solved at the first epoch with every live robot's", k, robot, k,
                            missing)
                return []
            if now - waiting[2] < DEFER_LIMIT:
                return []
            problem = (f"only {len(live) - len(missing)} of the {len(live)} live robots' heartbeats "
                       f"{DEFER_LIMIT:g} s after the event: configuration kept")
        deferred = self._deferred.pop(robot, None)
        since = f"deferred from epoch {deferred[1]} (waiting for every live robot's heartbeat): " if deferred else ""
        if problem is not None:
            return [self._error_event(k, robot, before, after, since + problem)]
        s = hbs[robot].omega0.shape[0]
        omega0 = np.stack([hbs[j].omega0 if j in hbs else np.zeros((s, s)) for j in range(self.n)])
        rc = self.scenario.reconfig
        req = ReconfigRequest(robot=robot, epoch=k, adjacency=self.plan.adjacency, weights=self.plan.weights,
                              omega0=omega0, trace_P_prev=self.last_trace_P.copy(), n_e=rc.n_e, mu=rc.mu, eps=rc.eps)
        try:
            result = live_team.reconfigure_live(self.strategy, req, live)
        except Exception as exc:  # a solver bug must not take the base station down
            log.exception("strategy %s failed", self.strategy_name)
            result = ReconfigResult("error", self.strategy_name, message=f"{type(exc).__name__}: {exc}")
        unreadable = _answer_problem(result)
        if unreadable:
            result = ReconfigResult("error", self.strategy_name, message=unreadable)
        out: Outgoing = []
        plan_ver = -1
        # ``keep`` (an ablation) sends the current configuration again, without positions
        resend = getattr(self.strategy, "sends_unchanged", False)
        if result.usable and (resend or not _same_configuration(result, self.plan)):
            problems = _plan_problems(result, self.plan.adjacency, rc.n_e, live)
            if problems:
                result = ReconfigResult("error", self.strategy_name, message="rejected plan: " + "; ".join(problems))
            else:
                result = dataclasses.replace(result, adjacency=np.array(result.adjacency, dtype=bool))
                positions = None
                if self.formation is not None and not resend:
                    positions = (self.formation(result.adjacency, hbs, k) if len(live) == self.n else
                                 self.formation(result.adjacency, hbs, k, members=live, others=self.poses))
                note = getattr(self.formation, "last_message", "")
                if note:
                    result = dataclasses.replace(result,
                                                 message=f"{result.message}; {note}" if result.message else note)
                weights = graphs.clean_weights(result.weights, result.adjacency)
                self.plan = self._signed(Plan(max(self.plan.ver, self.ver_floor) + 1, self._activation_epoch(k),
                                              result.adjacency, weights, positions, self.strategy_name, robot, k))
                self.plans.append(self.plan)
                plan_ver = self.plan.ver
                out.append((self.keys.plan, self.plan))
                self.latencies.append(time.perf_counter() - t0)
        if plan_ver < 0:
            log.info("event at %d for robot %d: %s (%s); configuration kept", k, robot, result.status, result.message)
        report = EventReport(k, robot, before, after, self.strategy_name, result.status, plan_ver,
                             float(result.objective), float(result.solve_time), since + result.message)
        self.events.append(report)
        out.append((self.keys.event, report))
        return out


def _strategy_options(rc, team) -> dict:
    if rc.strategy in ("accg", "tccg"):
        return {"time_limit": rc.time_limit, "node_limit": rc.node_limit}
    if rc.strategy == "greedy":
        return {"weights": team.weights}
    return {}


def _answer_problem(result) -> str:
    """Why a strategy's answer cannot even be reported ('' when it can): not a ReconfigResult, a
    status not in ``reconfig.STATUSES``, an objective or solve time that is not a number, a message
    that is not a str (the event report carries them; a base station must not die of them)."""
    if not isinstance(result, ReconfigResult):
        return f"the strategy returned a {type(result).__name__}, not a ReconfigResult"
    if not isinstance(result.status, str) or result.status not in STATUSES:
        return f"the strategy's status {result.status!r} is not one of {', '.join(STATUSES)}"
    for name in ("objective", "solve_time"):
        value = getattr(result, name)
        if not isinstance(value, numbers.Real) or isinstance(value, bool):
            return f"the strategy's {name} {value!r} is not a number"
    if not isinstance(result.message, str):
        return f"the strategy's message {result.message!r} is not a str"
    if result.usable:  # its matrices are compared and checked next: they must at least be arrays
        for name, dtype in (("adjacency", None), ("weights", float)):
            try:
                np.asarray(getattr(result, name), dtype)
            except (ValueError, TypeError) as exc:  # ragged rows, text, a mapping
                return f"the strategy's {name}: not a matrix of numbers ({exc})"
    return ""


def _same_configuration(result: ReconfigResult, plan: Plan) -> bool:
    """The plan's graph and weights; False for matrices of another shape (a strategy's bug,
    which :func:`_plan_problems` names)."""
    return bool(np.shape(result.adjacency) == np.shape(plan.adjacency)
                and np.shape(result.weights) == np.shape(plan.weights)
                and np.array_equal(result.adjacency, plan.adjacency) and np.allclose(result.weights, plan.weights))


def _plan_problems(result: ReconfigResult, previous: np.ndarray, n_e: int, live: list[int]) -> list[str]:
    """Why a strategy's configuration must not be sent (empty when it is fine): over the ``live``
    robots it must be connected and change at most ``n_e`` edges; every other robot isolated."""
    adj = np.asarray(result.adjacency)
    n = np.shape(previous)[0]
    if adj.shape != (n, n):
        return [f"adjacency: shape {adj.shape}, expected ({n}, {n})"]
    if not graphs.is_valid_adjacency(adj):
        return ["adjacency: not a symmetric boolean matrix without self loops"]
    problems = [f"weights: {p}" for p in graphs.check_weights(result.weights, adj, tol=1e-6)]
    idx = np.ix_(live, live)
    dead = [j for j in range(adj.shape[0]) if j not in live]
    if dead and adj[dead].any():
        problems.append(f"a robot that is not alive ({dead}) keeps a link")
    if not graphs.is_connected(adj[idx]):
        problems.append("graph is not connected" + (" over the live robots" if dead else ""))
    changed = graphs.edge_changes(np.asarray(previous)[idx], adj[idx])
    if changed > n_e:
        problems.append(f"{changed} edges changed, budget {n_e}")
    return problems
