"""Issue 18 over Zenoh: a realtime run with 20 ms links and 5 % loss replayed in memory from its
record, and a run with 50 ms links in which no epoch runs into the next. Both short (30 epochs at
10 Hz); what they assert holds on a loaded machine (no count that depends on the scheduler)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("zenoh")

from common.scenario import config  # noqa: E402
from orchestration.fates import largest_difference, replay  # noqa: E402
from orchestration.preflight import free_port  # noqa: E402
from orchestration.rundb import open_existing  # noqa: E402
from orchestration.summary import summarize  # noqa: E402
from tests.cluster_runs import run_or_fail  # noqa: E402

pytestmark = [pytest.mark.zenoh, pytest.mark.slow, pytest.mark.timeout(120)]

L = 15


def _scenario(**link) -> config.Scenario:
    return config.load("paper-n5", {
        "time": {"T": 30}, "team": {"L": L}, "run": {"mode": "realtime", "rate_hz": 10.0},
        "deterioration": {"first": 5, "every": 10}, "reconfig": {"strategy": "greedy"}, "link": link})


def _run(tmp_path, name: str, scenario: config.Scenario):
    return run_or_fail(scenario, tmp_path / name, port=free_port())


def test_replay_of_a_realtime_run_with_20_ms_delay_and_5_percent_loss_equals_its_estimates(tmp_path):
    res = _run(tmp_path, "rt20", _scenario(delay_ms=20.0, jitter_ms=5.0, loss=0.05))
    assert res.counters["link_lost"] > 0
    recorded = open_existing(res.db_path)
    try:
        s = summarize(recorded)
        # the network shaped the run: 20 ms is four 5 ms slots, so values come late or not at all
        assert s.robot_epochs == 5 * 30 and s.late_share > 0.2 and s.replaced_share > 0.05
        rep = replay(res.db_path)
        assert largest_difference(recorded, rep.db) <= 1e-9
        assert np.array_equal(rep.db.per_epoch("missing"), recorded.per_epoch("missing"))
    finally:
        recorded.conn.close()


def test_no_epoch_runs_into_the_next_with_50_ms_delay(tmp_path):
    """Before slotted rounds each round waited up to its own deadline, so a 50 ms link made an
    epoch of 15 rounds last far beyond the next measurement and cut it short every time. Now the
    rounds end with their slots: no epoch is cut short, every one runs all L rounds, and the
    typical one ends at its budget (80 ms), before the next epoch is due (100 ms); a robot that the
    machine holds up may end one later, so that is asserted for the median."""
    res = _run(tmp_path, "rt50", _scenario(delay_ms=50.0, jitter_ms=5.0))
    assert res.counters.get("robot_aborted_epochs", 0) == 0
    db = open_existing(res.db_path)
    try:
        rows = db.rounds()
        assert len(rows) == 5 * 30 and all(r["rounds"] == L for r in rows)
        assert all(r["l_eff"] == 0 for r in rows)  # no value comes within its 5 ms round
        assert sum(r["late"] for r in rows) > 0  # but late ones do, and they are used
        times = sorted(r["epoch_time"] for r in rows)
        assert 0.08 <= times[len(times) // 2] < 0.1
        assert summarize(db).overran < len(rows) / 2
    finally:
        db.conn.close()
