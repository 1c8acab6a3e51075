"""Base-station node logic: watch the heartbeats, detect deterioration, publish plans.

Sans I/O. An epoch is *closed* when every robot's heartbeat of it is in (lockstep) or its
deadline has passed (realtime). Closing epoch k:

1. For every robot i (in label order) with Tr(R_i[k]) > Tr(R_i[k-1]) — a deterioration event
   at f_p = k — ask the strategy for a new configuration from the current one, Omega_j(0) at k
   and Tr(P_j) at k-1. A usable answer becomes plan ``ver + 1`` with ``activate_at = k +
   plan_lead``; an unusable one (infeasible, error) keeps the current plan and says why.
2. Publish an :class:`EventReport` per event and an :class:`EpochAck` for k.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from base_station.strategies import ReconfigRequest, ReconfigResult, make_strategy
from common import graphs
from common.config import Scenario
from common.keys import Keys
from common.layout import initial_adjacency, initial_weights
from common.messages import Control, EpochAck, EventReport, Heartbeat, Plan
from common.transport import Outgoing

log = logging.getLogger(__name__)

#: Tr(R) must grow by more than this (relative) to count as a deterioration
_TRACE_TOL = 1e-12


class BaseStationNode:
    def __init__(self, scenario: Scenario, keys: Keys | None = None, strategy=None, formation=None):
        self.scenario = scenario
        self.keys = keys or Keys()
        self.n = scenario.team.n
        rc = scenario.reconfig
        self.strategy_name = rc.strategy
        self.strategy = strategy if strategy is not None else make_strategy(rc.strategy, **_strategy_options(rc, scenario.team))
        #: optional formation synthesizer: callable(plan_adjacency, heartbeats, k) -> positions or None
        if formation is None and scenario.formation.synthesize:
            from base_station.formation_planner import FormationPlanner

            formation = FormationPlanner(scenario)
        self.formation = formation
        self.plan = Plan(0, 0, initial_adjacency(scenario), initial_weights(scenario), None, "initial")
        self.plans: list[Plan] = [self.plan]
        self.heartbeats: dict[int, dict[int, Heartbeat]] = {}
        self.last_trace_R: dict[int, float] = {}
        self.last_trace_P = np.full(self.n, float(np.trace(scenario.prior.P0_matrix)))
        self.closed_k = -1
        self.lockstep = scenario.run.mode == "lockstep"
        self.epoch_deadline = 1.0 / scenario.run.rate_hz
        self._first_seen: dict[int, float] = {}
        self.events: list[EventReport] = []
        self.latencies: list[float] = []  # seconds from the heartbeat that closed an epoch to its plan
        self.stats = {"ignored": 0, "late": 0}

    def subscriptions(self) -> list[str]:
        return [self.keys.all_heartbeats, self.keys.control]

    def on_message(self, key: str, msg, now: float) -> Outgoing:
        if isinstance(msg, Heartbeat):
            return self._on_heartbeat(msg, now)
        if isinstance(msg, Control):
            return []
        self.stats["ignored"] += 1
        return []

    def on_tick(self, now: float) -> Outgoing:
        out: Outgoing = []
        if not self.lockstep:
            for k in sorted(self.heartbeats):
                if k > self.closed_k and now - self._first_seen[k] >= self.epoch_deadline:
                    out += self._close_epoch(k, now)
        return out

    def _on_heartbeat(self, hb: Heartbeat, now: float) -> Outgoing:
        if not 0 <= hb.robot < self.n or hb.omega0.shape[0] != hb.P.shape[0]:
            self.stats["ignored"] += 1
            return []
        if hb.k <= self.closed_k:
            self.stats["late"] += 1
            return []
        self.heartbeats.setdefault(hb.k, {})[hb.robot] = hb
        self._first_seen.setdefault(hb.k, now)
        if len(self.heartbeats[hb.k]) == self.n and hb.k == self.closed_k + 1:
            out: Outgoing = []
            k = hb.k
            # close this epoch and any later complete ones, in order
            while k in self.heartbeats and len(self.heartbeats[k]) == self.n:
                out += self._close_epoch(k, now)
                k += 1
            return out
        return []

    # --- closing an epoch --------------------------------------------------------------
    def _close_epoch(self, k: int, now: float) -> Outgoing:
        hbs = self.heartbeats.pop(k, {})
        self._first_seen.pop(k, None)
        self.closed_k = k
        out: Outgoing = []
        for i in sorted(hbs):
            before = self.last_trace_R.get(i)
            after = hbs[i].trace_R
            if before is not None and after > before * (1 + _TRACE_TOL):
                out += self._handle_event(k, i, before, after, hbs)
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
        if len(hbs) < self.n:
            report = EventReport(k, robot, before, after, self.strategy_name, "error", -1, float("nan"), 0.0,
                                 f"only {len(hbs)} of {self.n} heartbeats: configuration kept")
            self.events.append(report)
            log.warning("event at %d for robot %d: %s", k, robot, report.message)
            return [(self.keys.event, report)]
        omega0 = np.stack([hbs[j].omega0 for j in range(self.n)])
        rc = self.scenario.reconfig
        req = ReconfigRequest(robot=robot, epoch=k, adjacency=self.plan.adjacency, weights=self.plan.weights,
                              omega0=omega0, trace_P_prev=self.last_trace_P.copy(), n_e=rc.n_e, mu=rc.mu, eps=rc.eps)
        try:
            result = self.strategy.reconfigure(req)
        except Exception as exc:  # a solver bug must not take the base station down
            log.exception("strategy %s failed", self.strategy_name)
            result = ReconfigResult("error", self.strategy_name, message=f"{type(exc).__name__}: {exc}")
        out: Outgoing = []
        plan_ver = -1
        if result.usable and not _same_configuration(result, self.plan):
            problems = _plan_problems(result, self.plan.adjacency, rc.n_e)
            if problems:
                result = ReconfigResult("error", self.strategy_name, message="rejected plan: " + "; ".join(problems))
            else:
                positions = self.formation(result.adjacency, hbs, k) if self.formation else None
                note = getattr(self.formation, "last_message", "")
                if note:
                    result = dataclasses.replace(result, message=f"{result.message}; {note}" if result.message else note)
                weights = graphs.clean_weights(result.weights, result.adjacency)
                self.plan = Plan(self.plan.ver + 1, k + rc.plan_lead, result.adjacency, weights,
                                 positions, self.strategy_name, robot, k)
                self.plans.append(self.plan)
                plan_ver = self.plan.ver
                out.append((self.keys.plan, self.plan))
                self.latencies.append(time.perf_counter() - t0)
        if plan_ver < 0:
            log.info("event at %d for robot %d: %s (%s); configuration kept", k, robot, result.status, result.message)
        report = EventReport(k, robot, before, after, self.strategy_name, result.status, plan_ver,
                             float(result.objective), float(result.solve_time), result.message)
        self.events.append(report)
        out.append((self.keys.event, report))
        return out


def _strategy_options(rc, team) -> dict:
    if rc.strategy in ("accg", "tccg"):
        return {"time_limit": rc.time_limit, "node_limit": rc.node_limit}
    if rc.strategy == "greedy":
        return {"weights": team.weights}
    return {}


def _same_configuration(result: ReconfigResult, plan: Plan) -> bool:
    return bool(np.array_equal(result.adjacency, plan.adjacency) and np.allclose(result.weights, plan.weights))


def _plan_problems(result: ReconfigResult, previous: np.ndarray, n_e: int) -> list[str]:
    """Why a strategy's configuration must not be sent (empty when it is fine)."""
    adj = np.asarray(result.adjacency)
    if not graphs.is_valid_adjacency(adj):
        return ["adjacency is not a symmetric boolean matrix without self loops"]
    problems = graphs.check_weights(result.weights, adj, tol=1e-6)
    if not graphs.is_connected(adj):
        problems.append("graph is not connected")
    if graphs.edge_changes(previous, adj) > n_e:
        problems.append(f"{graphs.edge_changes(previous, adj)} edges changed, budget {n_e}")
    return problems
