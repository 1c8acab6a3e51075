"""The recorder node and the run summary: a heartbeat is recorded once per robot and epoch (a
fuzzed, replayed or forged one for the same robot and epoch never replaces it), a late one for an
epoch written without its robot is still recorded, and the summary copes with epochs that have no
value."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import Heartbeat, Measurement, Truth
from orchestration.recorder import FLUSH_WINDOW, RecorderNode
from orchestration.rundb import RunDatabase

N = 3
KEYS = Keys()


def _scenario(T: int = 30) -> config.Scenario:
    return config.load("paper-n5", {"time": {"T": T}, "team": {"n": N}, "deterioration": {"mode": "none"}})


def _truth(k: int) -> Truth:
    return Truth(k, np.array([1.0, 2.0, 0.0, 0.5]), np.array([1.0, 2.0, 0.0]))


def _hb(k: int, robot: int, x: float = 1.0, trace: float = 0.1) -> Heartbeat:
    return Heartbeat(k, robot, 1.0, np.eye(4), np.array([x, 2.0, 0.0, 0.5]), np.eye(4) * trace / 4,
                     np.zeros(3), 0, True)


def _feed(rec: RecorderNode, msgs, now: float = 0.0) -> None:
    for m in msgs:
        key = {Truth: KEYS.truth, Measurement: KEYS.measurement(getattr(m, "robot", 0)),
               Heartbeat: KEYS.heartbeat(getattr(m, "robot", 0))}[type(m)]
        rec.on_message(key, m, now)


def _epoch(k: int, robots=range(N), truth: bool = True) -> list:
    out = [_truth(k)] if truth else []
    out += [Measurement(k, i, None, np.eye(4)) for i in range(N)]
    return out + [_hb(k, i) for i in robots]


def _row(db: RunDatabase, k: int, robot: int):
    return db.conn.execute("SELECT * FROM estimates WHERE k = ? AND robot = ?", (k, robot)).fetchone()


# the fuzzer's template heartbeat (orchestration.fuzz.templates): epoch 3, state 0, P = I
FUZZ = Heartbeat(3, 1, 1.0, np.eye(4), np.zeros(4), np.eye(4), np.zeros(3), 0, True)


def test_a_second_heartbeat_for_a_written_epoch_does_not_change_its_row():
    rec = RecorderNode(_scenario(), RunDatabase())
    for k in range(5):
        _feed(rec, _epoch(k))
    assert rec.epochs_written == 5
    before = _row(rec.db, 3, 1)
    assert before[4] == pytest.approx(0.1) and before[5] == pytest.approx(0.0)  # Tr P, error
    _feed(rec, [FUZZ, _hb(3, 1, x=11.0)])
    assert _row(rec.db, 3, 1) == before  # the first one stays
    assert rec.stats["duplicate_heartbeats"] == 2 and rec.stats["late_heartbeats"] == 0
    assert rec.db.conn.execute("SELECT COUNT(*) FROM estimates").fetchone()[0] == 5 * N


def test_a_second_heartbeat_for_a_pending_epoch_does_not_replace_the_first():
    rec = RecorderNode(_scenario(), RunDatabase())
    _feed(rec, _epoch(0))
    _feed(rec, [_truth(1), _hb(1, 1), Heartbeat(1, 1, 1.0, np.eye(4), np.zeros(4), np.eye(4), np.zeros(3), 0, True)])
    _feed(rec, [Measurement(1, i, None, np.eye(4)) for i in range(N)] + [_hb(1, 0), _hb(1, 2)])
    assert rec.epochs_written == 2
    assert _row(rec.db, 1, 1)[4] == pytest.approx(0.1) and _row(rec.db, 1, 1)[5] == pytest.approx(0.0)
    assert rec.stats["duplicate_heartbeats"] == 1


def test_a_second_plan_of_a_recorded_version_does_not_replace_the_first():
    """A base station restarted by hand without --recover numbers its plans from 1 again; the
    robots, which hold a newer version, drop them, but the recorder replaced its rows of plans 1
    and 2 with them (the database showed plan 1 activating at epoch 201, a plan no robot ran)."""
    from common.maths.graphs import line_graph, metropolis_weights, ring_graph
    from common.wire.messages import Plan

    rec = RecorderNode(_scenario(), RunDatabase())
    line, ring = line_graph(N), ring_graph(N)
    first = Plan(1, 11, line, metropolis_weights(line), None, "greedy", epoch=10)
    rec.on_message(KEYS.plan, first, 0.0)
    rec.on_message(KEYS.plan, Plan(1, 201, ring, metropolis_weights(ring), None, "greedy", epoch=200), 1.0)
    rows = rec.db.plans()
    assert [(r["ver"], r["activate_at"], r["epoch"]) for r in rows] == [(1, 11, 10)]
    assert rec.stats["duplicate_plans"] == 1


def test_a_late_heartbeat_for_an_epoch_written_without_its_robot_is_recorded_once():
    """A frozen robot (SIGSTOP, then SIGCONT): its epochs are written without it once the truth of
    FLUSH_WINDOW epochs later is in; its heartbeats, when they come, are recorded with their error."""
    rec = RecorderNode(_scenario(), RunDatabase())
    for k in range(FLUSH_WINDOW + 1):
        _feed(rec, _epoch(k, robots=(0, 1) if k == 0 else range(N)))
    assert rec.epochs_written == FLUSH_WINDOW + 1 and rec.stats["flushed_incomplete"] == 1
    assert _row(rec.db, 0, 2) is None
    _feed(rec, [_hb(0, 2, x=1.5)])  # robot 2 thaws
    assert rec.stats["late_heartbeats"] == 1
    row = _row(rec.db, 0, 2)
    assert row is not None and row[5] == pytest.approx(0.5)  # its error against epoch 0's truth
    _feed(rec, [_hb(0, 2, x=9.0)])  # and once only
    assert _row(rec.db, 0, 2) == row and rec.stats["duplicate_heartbeats"] == 1 and rec.stats["late_heartbeats"] == 1


def test_a_late_measurement_for_a_written_epoch_is_recorded_once_and_not_kept():
    """A realtime target far ahead of the recorder (--rate-hz 2000 on 2 cores): epoch 0 is written
    without robot 2's measurement once the truth of FLUSH_WINDOW epochs later is in. When the
    measurement comes it is recorded, once, and not held in memory (it was kept for the rest of the
    run and never written: 49 of 60 epochs lacked measurements in such a run, uncounted)."""
    rec = RecorderNode(_scenario(), RunDatabase())
    for k in range(FLUSH_WINDOW + 1):
        _feed(rec, [m for m in _epoch(k) if not (k == 0 and isinstance(m, Measurement) and m.robot == 2)])
    assert rec.epochs_written == FLUSH_WINDOW + 1 and rec.stats["flushed_incomplete"] == 1

    def rows():
        return rec.db.conn.execute("SELECT trace_R FROM measurements WHERE k = 0 AND robot = 2").fetchall()
    assert rows() == []
    _feed(rec, [Measurement(0, 2, None, 2 * np.eye(4))])
    assert rows() == [(8.0,)] and rec.stats["late_measurements"] == 1 and 0 not in rec.meas
    _feed(rec, [Measurement(0, 2, None, 5 * np.eye(4)), Measurement(1, 0, None, 5 * np.eye(4))])  # the first stays
    assert rows() == [(8.0,)] and rec.stats["late_measurements"] == 1 and not rec.meas
    assert rec.db.conn.execute("SELECT trace_R FROM measurements WHERE k = 1 AND robot = 0").fetchall() == [(4.0,)]


def test_the_summary_divides_each_epoch_by_its_own_centralized_trace():
    """An epoch written without every measurement has no centralized row; the team / centralized
    ratio divided the i-th epoch by the i-th centralized row, so every epoch after the gap by the
    next epoch's (a --rate-hz 2000 run printed 240.4x; by epoch it was 23.1x). The oracle: SQL's
    join of the two tables on k."""
    from orchestration.summary import summarize

    rec = RecorderNode(_scenario(), RunDatabase())
    for k in range(FLUSH_WINDOW + 6):
        meas = [Measurement(k, i, None, np.eye(4)) for i in range(N) if (k, i) != (2, 1)]
        _feed(rec, [_truth(k), *meas] + [_hb(k, i, trace=0.1 * (k + 1)) for i in range(N)])  # Tr P grows with k
    rec.close()
    db = rec.db
    assert db.conn.execute("SELECT COUNT(*) FROM centralized").fetchone()[0] == FLUSH_WINDOW + 5  # epoch 2 lacks it
    joined = db.conn.execute("SELECT AVG(m / c.trace_P) FROM (SELECT k, MAX(trace_P) AS m FROM estimates GROUP BY k) "
                             "JOIN centralized AS c USING (k)").fetchone()[0]
    assert summarize(db).ratio_to_centralized == pytest.approx(joined, rel=1e-12)


def test_fuzzed_heartbeats_to_the_recorder_leave_the_estimates_as_in_a_run_without_them(monkeypatch):
    """An in-memory run whose recorder alone also gets every fuzzed heartbeat that decodes (the
    fuzzer's payloads on the heartbeat keys, its template unmutated too), each robot's just after
    the robot's own heartbeat of epochs 3 (pending or written) and 20 (epoch 3 long written): the
    robots never see them, so they could change the record only through the database."""
    from common.transport.zenoh_transport import check_key
    from common.wire import codec
    from orchestration import engine, fuzz

    scen = config.load("paper-n5", {"time": {"T": 40}, "deterioration": {"mode": "none"}})
    n = scen.team.n
    forged: list[Heartbeat] = []
    for key, data in fuzz.payloads(KEYS, n, 40, seed=3):
        if "/heartbeat" in key:
            try:
                msg = codec.decode(data)
                check_key(key, msg, KEYS.prefix)
            except codec.DecodeError:
                continue
            if isinstance(msg, Heartbeat):
                forged.append(msg)
    forged += [m for _, m in fuzz.templates(KEYS, n) if isinstance(m, Heartbeat)]
    assert len({m.robot for m in forged}) == n and sum(m.k == 3 for m in forged) > n

    class FuzzedRecorder(RecorderNode):
        def on_message(self, key, msg, now):
            out = super().on_message(key, msg, now)
            if isinstance(msg, Heartbeat) and msg.k in (3, 20):
                for m in forged:
                    if m.robot == msg.robot:
                        super().on_message(KEYS.heartbeat(m.robot), m, now)
            return out

    plain = engine.run_in_memory(scen)
    monkeypatch.setattr(engine, "RecorderNode", FuzzedRecorder)
    fuzzed = engine.run_in_memory(scen)
    assert isinstance(fuzzed.recorder, FuzzedRecorder)
    a, b = (r.db.conn.execute("SELECT * FROM estimates ORDER BY k, robot").fetchall() for r in (plain, fuzzed))
    assert len(a) == 40 * n and a == b
    assert fuzzed.recorder.stats["duplicate_heartbeats"] > 2 * n


# --- the summary of epochs without a value ------------------------------------------------------------
def _recorded(truth_from: int, T: int = 6) -> RunDatabase:
    """A run database of T epochs whose truth is missing before epoch ``truth_from`` and at the last
    epoch (written at close, without it): those epochs have no error."""
    rec = RecorderNode(_scenario(T), RunDatabase())
    for k in range(T):
        _feed(rec, _epoch(k, truth=truth_from <= k < T - 1))
    rec.close()
    return rec.db


def test_the_summary_of_epochs_without_errors_warns_of_nothing_and_prints_no_nan():
    import warnings

    from orchestration.summary import summarize

    for truth_from, worst in ((0, "0 m"), (99, "n/a m")):  # the last epoch's truth missing; every epoch's
        db = _recorded(truth_from)
        assert db.conn.execute("SELECT COUNT(*) FROM estimates WHERE err IS NULL").fetchone()[0] > 0
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # numpy's "All-NaN slice encountered" among them
            summary = summarize(db)
        text = summary.format()
        assert "nan" not in text.lower(), text
        assert f"max position error: worst {worst}, final n/a m" in text, text
        assert "max Tr(P) over trackers: final 0.1, worst 0.1, mean 0.1" in text, text
        assert np.isnan(summary.final_max_error) and summary.max_max_trace_P == pytest.approx(0.1)


def test_the_centralized_filter_steps_through_an_epoch_without_every_measurement():
    """An epoch written without one robot's measurement (a realtime recorder behind its target)
    has no centralized row, and the filter skipped it: the next epoch was predicted one step from
    the posterior of two epochs before. It now steps through it with the measurements that came.
    The oracle: the centralized filter stepped by hand, epoch by epoch."""
    from common.maths.centralized import CentralizedFilter

    sc = _scenario()
    rec = RecorderNode(sc, RunDatabase())
    rng = np.random.default_rng(3)
    ref = CentralizedFilter(sc.prior.x0, sc.prior.P0_matrix, sc.target.Q_matrix, sc.target.u, sc.time.dt)
    H = sc.sensing.H_matrix
    expected = {}
    for k in range(FLUSH_WINDOW + 6):
        meas = [Measurement(k, i, rng.normal(size=4), np.eye(4) * (1 + i)) for i in range(N) if (k, i) != (2, 1)]
        _feed(rec, [_truth(k), *meas] + [_hb(k, i) for i in range(N)])
        expected[k] = ref.step([(m.z, H, m.R) for m in meas])
    rec.close()
    rows = dict(rec.db.conn.execute("SELECT k, state FROM centralized").fetchall())
    assert 2 not in rows and len(rows) == FLUSH_WINDOW + 5
    for k, state in rows.items():
        np.testing.assert_allclose(np.array(json.loads(state)), expected[k][0], rtol=1e-12, atol=1e-12)


def test_a_heartbeat_later_than_the_truths_kept_in_memory_still_gets_its_error():
    """A robot frozen past its lease and continued sends its heartbeats 55 epochs late, past the
    4 FLUSH_WINDOW epochs of truth the recorder keeps in memory: they were recorded with a NULL
    error and NEES, which the summary's max error then silently left out. The truth is in the
    run database."""
    rec = RecorderNode(_scenario(T=200), RunDatabase())
    late = 4 * FLUSH_WINDOW + 15
    for k in range(late + 1):
        _feed(rec, _epoch(k, robots=(0, 1) if k == 0 else range(N)))
    assert _row(rec.db, 0, 2) is None
    _feed(rec, [_hb(0, 2, x=1.5)])
    row = _row(rec.db, 0, 2)
    assert row is not None and row[5] == pytest.approx(0.5) and row[6] is not None  # error and NEES
