"""Recorder node: listens to everything and writes the run database; runs the centralized filter.

Sans I/O like the other nodes. An epoch is written once its truth, every measurement and
every heartbeat are in (or at :meth:`close`, with whatever arrived), in epoch order, so the
centralized filter fuses each epoch's measurements exactly once and in order.

Faults: a dead robot sends no heartbeat, so an epoch is also written once the truth of an epoch
``FLUSH_WINDOW`` later is in; a heartbeat that comes after its epoch was written without it (a
robot that was frozen) is still recorded, and so is a measurement (``late_measurements``: a
realtime target far ahead of this recorder), so no record is lost. In a run without faults that
keeps up with its rate none of this happens. A robot's heartbeat for an epoch is recorded once,
the first to arrive: another one for the same robot and epoch, whether its epoch is written or
still pending, never replaces it; it is counted as ``duplicate_heartbeats`` and dropped. Those
are the robots' repeats for a restarted target (``Control('resume')``: the same heartbeat once
more) or a fuzzed or forged message.
"""

from __future__ import annotations

import json
import logging

import numpy as np

from common.maths import kalman
from common.maths.centralized import CentralizedFilter
from common.scenario.config import Scenario
from common.transport.base import Outgoing
from common.wire.keys import Keys
from common.wire.messages import Control, EpochAck, EventReport, Heartbeat, Measurement, Plan, Truth
from orchestration.rundb import RunDatabase, dumps
from robot_agent.rounds import effective_rounds, fate_counts, format_tokens, parse_fates

log = logging.getLogger(__name__)

FLUSH_WINDOW = 10  # epochs


class RecorderNode:
    def __init__(self, scenario: Scenario, db: RunDatabase, keys: Keys | None = None, verifier=None):
        self.scenario = scenario
        self.verifier = verifier  # Plan -> bool (common.wire.signing): only the base station's plans are recorded
        self.db = db
        self.keys = keys or Keys()
        self.n = scenario.team.n
        self.H = scenario.sensing.H_matrix
        self.central = CentralizedFilter(scenario.prior.x0, scenario.prior.P0_matrix, scenario.target.Q_matrix,
                                         scenario.target.u, scenario.time.dt, scenario.target.model)
        self.truth: dict[int, Truth] = {}
        self.meas: dict[int, dict[int, Measurement]] = {}
        self.hbs: dict[int, dict[int, Heartbeat]] = {}
        self.next_k = 0
        self.last_ack = -1
        self.ended = False
        self.plan_count = 0
        self.event_count = 0
        self.stats = {"ignored": 0, "late_heartbeats": 0, "late_measurements": 0, "duplicate_heartbeats": 0,
                      "flushed_incomplete": 0, "forged_plans": 0, "duplicate_plans": 0}
        self._plan_vers: set[int] = set()  # the versions recorded: the first plan of a version stays
        self._last_hb_at: dict[int, float] = {}  # epoch -> arrival time of its latest heartbeat
        self.realtime = scenario.run.mode == "realtime"
        if self.realtime:
            db.add_realtime_tables()
        db.set_meta("scenario", scenario.to_json())
        db.set_meta("n", self.n)
        db.set_meta("T", scenario.time.T)

    def subscriptions(self) -> list[str]:
        k = self.keys
        return [k.truth, k.all_measurements, k.all_heartbeats, k.plan, k.event, k.ack, k.control]

    def on_message(self, key: str, msg, now: float) -> Outgoing:
        try:
            return self._on_message(msg, now)
        except OverflowError as exc:  # a well-formed message whose numbers SQLite cannot hold (fuzzing)
            self.stats["unrecordable"] = self.stats.get("unrecordable", 0) + 1
            log.warning("recorder: dropped an unrecordable %s: %s", type(msg).__name__, exc)
            return []

    def _on_message(self, msg, now: float) -> Outgoing:
        if getattr(msg, "k", 0) >= self.scenario.time.T and not isinstance(msg, (EventReport, Plan)):
            self.stats["ignored"] += 1  # an epoch the scenario does not have (fuzzing, a forgery)
            return []
        if isinstance(msg, Heartbeat):
            if 0 <= msg.robot < self.n:
                pending = self.hbs.setdefault(msg.k, {}) if msg.k >= self.next_k else None
                if pending is None:
                    self._write_late_heartbeat(msg)
                elif msg.robot in pending:
                    self.stats["duplicate_heartbeats"] += 1  # the first one stays
                else:
                    pending[msg.robot] = msg
                    self._last_hb_at[msg.k] = now
        elif isinstance(msg, Measurement):
            if 0 <= msg.robot < self.n:
                if msg.k < self.next_k:
                    self._write_late_measurement(msg)
                else:
                    self.meas.setdefault(msg.k, {})[msg.robot] = msg
        elif isinstance(msg, Truth):
            self.truth[msg.k] = msg
        elif isinstance(msg, Plan) and self.verifier is not None and not self.verifier(msg):
            self.stats["forged_plans"] += 1  # not the base station's: it must not overwrite a plan's row
        elif isinstance(msg, Plan):
            # reconfiguration latency as this node sees it: from the last heartbeat of the event's
            # epoch (the one that let the base station close it) to the plan's arrival
            seen = self._last_hb_at.get(msg.epoch)
            self._write_plan(msg, None if seen is None else now - seen)
        elif isinstance(msg, EventReport):
            self._write_event(msg)
        elif isinstance(msg, EpochAck):
            self.last_ack = max(self.last_ack, msg.k)
        elif isinstance(msg, Control):
            if msg.command == "end":
                self.ended = True
        else:
            self.stats["ignored"] += 1
        self._flush_complete()
        return []

    def on_tick(self, now: float) -> Outgoing:
        return []

    @property
    def epochs_written(self) -> int:
        return self.next_k

    def done(self) -> bool:
        """Every epoch of the scenario is written and acknowledged by the base station."""
        T = self.scenario.time.T
        return self.next_k >= T and (self.last_ack >= T - 1 or self.ended)

    # --- writing -----------------------------------------------------------------------
    def _complete(self, k: int) -> bool:
        return (k in self.truth and len(self.meas.get(k, {})) == self.n and len(self.hbs.get(k, {})) == self.n)

    def _flush_complete(self) -> None:
        while self._complete(self.next_k) or (self.next_k + FLUSH_WINDOW) in self.truth:
            if not self._complete(self.next_k):
                self.stats["flushed_incomplete"] += 1
            self._write_epoch(self.next_k)

    def close(self, counters: dict | None = None) -> None:
        """Write what is left (incomplete epochs included, in order) and commit."""
        last = max([self.next_k - 1, *self.truth, *self.meas, *self.hbs], default=-1)
        while self.next_k <= last:
            self._write_epoch(self.next_k)
        if counters:
            self.db.add_counters(counters)
        self.db.commit()

    def _write_epoch(self, k: int) -> None:
        truth = self.truth.pop(k, None)
        for done in [e for e in self._last_hb_at if e < k - 100]:  # plans come within an epoch or two
            del self._last_hb_at[done]
        meas = self.meas.pop(k, {})
        hbs = self.hbs.pop(k, {})
        db = self.db
        x_true = None if truth is None else truth.x
        if truth is not None:
            db.write("INSERT INTO truth VALUES (?, ?, ?, ?, ?)", (k, dumps(truth.x), *map(float, truth.position)))
        db.write_many("INSERT INTO measurements VALUES (?, ?, ?, ?, ?, ?)",
                      [self._measurement_row(m) for _, m in sorted(meas.items())])
        rows = [self._estimate_row(hb, x_true) for _, hb in sorted(hbs.items())]
        db.write_many("INSERT INTO estimates VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
        if self.realtime:
            for _, hb in sorted(hbs.items()):
                self._write_rounds(hb)
        fused = [(m.z, self.H, m.R) for _, m in sorted(meas.items()) if m.z is not None]
        if len(meas) < self.n:
            # no centralized row for an epoch without every measurement, but the filter steps through
            # it with those that came: it used to predict the next epoch one step from a posterior of
            # two epochs before
            self.central.step(fused)
        else:
            x, P = self.central.step(fused)
            err = nees = None
            if x_true is not None:
                err = float(np.linalg.norm(x[:2] - x_true[:2]))
                nees = kalman.nees(x, P, x_true)
            db.write("INSERT INTO centralized VALUES (?, ?, ?, ?, ?, ?)",
                     (k, dumps(x), dumps(P), float(np.trace(P)), err, nees))
        self.next_k = k + 1
        if k % 50 == 0:
            self.db.commit()

    @staticmethod
    def _estimate_row(hb: Heartbeat, x_true) -> tuple:
        err = nees = None
        if x_true is not None:
            err = float(np.linalg.norm(hb.x[:2] - x_true[:2]))
            nees = kalman.nees(hb.x, hb.P, x_true)
        return (hb.k, hb.robot, dumps(hb.x), dumps(hb.P), float(np.trace(hb.P)), err, nees, hb.trace_R,
                int(hb.sensed), hb.plan_ver, *map(float, hb.pose), hb.missing)

    def _write_late_measurement(self, m: Measurement) -> None:
        """A measurement for an epoch already written (the recorder fell ``FLUSH_WINDOW`` epochs
        behind the truth): recorded if its row is not there, as a late heartbeat is; the centralized
        filter, past that epoch, does not fuse it. It was kept in memory, never written, uncounted."""
        if self.db.conn.execute("SELECT 1 FROM measurements WHERE k = ? AND robot = ?", (m.k, m.robot)).fetchone():
            return  # the first one stays (a repeat, a fuzzed or forged message)
        self.db.write("INSERT INTO measurements VALUES (?, ?, ?, ?, ?, ?)", self._measurement_row(m))
        self.stats["late_measurements"] += 1

    @staticmethod
    def _measurement_row(m: Measurement) -> tuple:
        return (m.k, m.robot, int(m.z is not None), dumps(m.z), dumps(m.R), float(np.trace(m.R)))

    def _write_late_heartbeat(self, hb: Heartbeat) -> None:
        """A heartbeat for an epoch already written: recorded if its epoch was written without this
        robot (it was frozen or slow), dropped as a duplicate if the robot's row is there."""
        if self.db.has_estimate(hb.k, hb.robot):
            self.stats["duplicate_heartbeats"] += 1
            return
        self.db.write("INSERT INTO estimates VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                      self._estimate_row(hb, self._recorded_truth(hb.k)))
        self.stats["late_heartbeats"] += 1
        if self.realtime:
            self._write_rounds(hb)

    def _recorded_truth(self, k: int) -> np.ndarray | None:
        """The truth of epoch k from the run database, for a heartbeat of an epoch written already
        (the truths were also kept in memory for 40 epochs: one 55 epochs late, its robot frozen
        and then continued, was recorded without its error and NEES)."""
        row = self.db.conn.execute("SELECT state FROM truth WHERE k = ?", (k,)).fetchone()
        return None if row is None else np.array(json.loads(row[0]), dtype=float)

    def _write_rounds(self, hb: Heartbeat) -> None:
        """Realtime: the epoch's rounds and the fate of every neighbour value (``rounds``, ``fates``)."""
        try:
            fates = parse_fates(hb.fates)
            L, n = self.scenario.team.L, self.scenario.team.n
            if not 0 <= hb.rounds <= L or any(len(f) != L for f in fates.values()):
                raise ValueError(f"{hb.rounds} rounds, fates of lengths {sorted({len(f) for f in fates.values()})}")
            if any(j == hb.robot or j >= n for j in fates):
                raise ValueError(f"fates of senders {sorted(fates)} for robot {hb.robot} of {n}")
        except ValueError as exc:  # a heartbeat from a lockstep robot, or garbage: no rows
            self.stats["bad_fates"] = self.stats.get("bad_fates", 0) + 1
            if self.stats["bad_fates"] == 1:  # once: a flood of them must not flood the log
                log.warning("recorder: robot %d's fates of epoch %d dropped (counted as bad_fates; further ones "
                            "are not logged): %s", hb.robot, hb.k, exc)
            return
        counts = fate_counts(fates)
        # ended after the next epoch was due, or cut short by its measurement (aborted_epochs)
        overran = int(hb.epoch_time > self.scenario.run.period or hb.rounds < self.scenario.team.L)
        self.db.write("INSERT OR REPLACE INTO rounds VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                      (hb.k, hb.robot, hb.rounds, effective_rounds(fates, hb.rounds), counts["replaced"],
                       counts["late"], overran, hb.epoch_time))
        self.db.write_many("INSERT OR REPLACE INTO fates VALUES (?, ?, ?, ?)",
                           [(hb.k, hb.robot, j, format_tokens(f)) for j, f in sorted(fates.items())])

    def _write_plan(self, p: Plan, latency: float | None = None) -> None:
        """A plan's row, once per version, the first to arrive, as the robots adopt it: a later plan of
        that version (a base station restarted by hand without ``--recover`` numbers its plans from
        1 again, and the robots drop them) is counted as ``duplicate_plans`` and not recorded."""
        if p.ver in self._plan_vers:
            if not self.stats["duplicate_plans"]:
                log.warning("plan %d came again (made at epoch %d): the first plan %d stays recorded; a base station "
                            "restarted without --recover?", p.ver, p.epoch, p.ver)
            self.stats["duplicate_plans"] += 1
            return
        self._plan_vers.add(p.ver)
        self.db.write("INSERT OR REPLACE INTO plans VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                             (p.ver, p.activate_at, p.epoch, p.robot, p.strategy, dumps(p.adjacency.astype(int)),
                              dumps(p.weights), dumps(p.positions), latency))
        self.plan_count += 1

    def _write_event(self, e: EventReport) -> None:
        self.db.write("INSERT OR REPLACE INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                             (e.k, e.robot, e.trace_R_before, e.trace_R_after, e.strategy, e.status, e.plan_ver,
                              None if np.isnan(e.objective) else e.objective, e.solve_time, e.message))
        self.event_count += 1

    def write_initial_plan(self, p: Plan) -> None:
        self._write_plan(p)
