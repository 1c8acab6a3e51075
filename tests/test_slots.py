"""Issue 18: time-budgeted, slotted consensus rounds in realtime mode, and the replay of a realtime
run from its record. Sans I/O (tests/realtime_sim.py: the real nodes on a simulated clock), so
what is asserted holds on a loaded machine; the Zenoh runs are in tests/test_slots_cluster.py."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from common.errors import ConfigError, TrackingError
from common.scenario import config
from common.wire import codec
from common.wire.keys import Keys
from common.wire.messages import Control, Heartbeat, Measurement
from orchestration import fates
from orchestration.engine import run_in_memory
from orchestration.fates import largest_difference, replay
from orchestration.rundb import RunDatabase, open_existing
from orchestration.summary import summarize
from robot_agent.node import UNSYNCED_STREAK, RobotNode
from robot_agent.rounds import NOT_RUN, REPLACED, effective_rounds, format_fates, parse_fates, value_fates
from tests.realtime_sim import Sim

KEYS = Keys()
L = 15


def realtime(n=5, T=20, **over) -> config.Scenario:
    base = {"time": {"T": T}, "team": {"L": L}, "run": {"mode": "realtime"}}
    for k, v in over.items():
        base.setdefault(k, {}).update(v)
    return config.load(f"paper-n{n}", base)


# --- the scenario field -----------------------------------------------------------------------------
def test_consensus_budget_is_validated_and_left_out_of_the_stored_scenario_at_its_default():
    s = config.load()
    assert s.run.consensus_budget == 0.8 and "consensus_budget" not in s.to_dict()["run"]
    t = s.replace(run={"consensus_budget": 0.5})
    assert t.to_dict()["run"]["consensus_budget"] == 0.5
    assert t.run.slot(10) == pytest.approx(0.5 * 0.1 / 11)  # L + 1 slots: the first for the measurements
    for bad in (0.0, 1.0, 1.5, -0.1, "half", float("nan")):
        with pytest.raises(ConfigError, match="run.consensus_budget"):
            s.replace(run={"consensus_budget": bad})


# --- the slots -----------------------------------------------------------------------------------------
def test_every_robot_slots_the_rounds_from_the_epochs_stamp_not_from_when_its_measurement_came():
    s = realtime(n=5, T=5)
    slot = 0.8 * 0.1 / (L + 1)  # the budget in L + 1 slots; round l ends with slot l + 1
    ends = []
    for arrival in (1.0004, 1.0031):  # the same epoch (stamped 1.0), measurements delayed differently
        node = RobotNode(1, s)
        node.on_message(KEYS.measurement(1), Measurement(3, 1, None, np.eye(4), -1, 1.0), arrival)
        ends.append([node.rounds.round_end(l) for l in range(L)])  # noqa: E741
        assert node.rounds.deadline == pytest.approx(1.0 + 2 * slot)
    assert ends[0] == ends[1]
    assert ends[0][-1] == pytest.approx(1.0 + 0.08) and ends[0][-1] < 1.0 + 0.1  # before the next epoch


def test_a_stamp_from_another_clock_is_counted_and_the_rounds_slot_from_the_arrival():
    """On one host a stamp (when the epoch was due) is never later than its arrival, nor far
    behind it: a stamp a slot or more ahead, or 10 s behind, is another host's clock."""
    s = realtime(n=5, T=5)
    slot = 0.8 * 0.1 / (L + 1)
    for stamp, arrival, unsynced in ((5.0, 5.0 + 0.5 * slot, 0), (5.0, 5.0 - 0.5 * slot, 0),
                                     (5.0, 5.0 - 1.5 * slot, 1), (5.0, 5.0 + 11.0, 1), (5.0, 5.0 + 3.0, 0)):
        node = RobotNode(1, s)
        node.on_message(KEYS.measurement(1), Measurement(0, 1, None, np.eye(4), -1, stamp), arrival)
        assert node.stats["unsynced_clock"] == unsynced, (stamp, arrival)
        assert node.rounds.round_end(0) == pytest.approx((arrival if unsynced else stamp) + 2 * slot)


def test_a_clock_seconds_ahead_is_taken_for_another_hosts_after_a_few_epochs_and_a_late_burst_is_not():
    """A robot whose clock ran 3 s ahead of the target's (another host) had every slot in the past:
    L_eff 0 on all its epochs and its neighbours', and nothing counted (only 10 s was caught). A
    few epochs in a row each a period late are another clock; one or two late ones a loaded host."""
    s = realtime(n=5, T=10)
    slot = 0.8 * 0.1 / (L + 1)
    node = RobotNode(1, s)
    for k in range(4):
        stamp = 1.0 + 0.1 * k
        node.on_message(KEYS.measurement(1), Measurement(k, 1, None, np.eye(4), -1, stamp), stamp + 3.0)
        if k < UNSYNCED_STREAK - 1:
            assert node.stats["unsynced_clock"] == 0 and node.k == k  # slotted from the stamp: over at once
        else:
            assert node.stats["unsynced_clock"] == k - UNSYNCED_STREAK + 2
            assert node.rounds.round_end(0) == pytest.approx(stamp + 3.0 + 2 * slot)
            node.on_tick(stamp + 3.0 + 0.09)  # its rounds end (no neighbour heard): the next epoch can begin
    burst = RobotNode(1, s)
    for k, late in enumerate([0.3] * (UNSYNCED_STREAK - 1) + [0.001, 0.3]):
        stamp = 1.0 + 0.1 * k
        burst.on_message(KEYS.measurement(1), Measurement(k, 1, None, np.eye(4), -1, stamp), stamp + late)
        burst.on_tick(stamp + late + 0.09)
    assert burst.stats["unsynced_clock"] == 0 and burst.k == UNSYNCED_STREAK  # every epoch begun, none unsynced
    # a backlog on one host (the robot stood still 1.4 s, its measurements queued): each a period
    # less late than the one before, caught up on in order from the stamps, none taken for another clock
    backlog = RobotNode(1, s)
    backlog.on_message(KEYS.measurement(1), Measurement(0, 1, None, np.eye(4), -1, 0.0), 0.0)
    for k in range(1, 15):
        backlog.on_message(KEYS.measurement(1), Measurement(k, 1, None, np.eye(4), -1, 0.1 * k), 1.5)
    assert backlog.stats["unsynced_clock"] == 0 and backlog.stats["aborted_epochs"] == 0


def test_a_robot_that_wakes_up_after_its_slots_closes_the_rounds_in_order_instead_of_cutting_the_epoch():
    s = realtime(n=5, T=5)
    node = RobotNode(1, s)
    node.on_message(KEYS.measurement(1), Measurement(0, 1, None, np.eye(4), -1, 0.0), 0.0)
    # no tick for 0.152 s (a loaded machine); then epoch 1's measurement comes
    out = node.on_message(KEYS.measurement(1), Measurement(1, 1, None, np.eye(4), -1, 0.1), 0.152)
    hbs = [m for _, m in out if isinstance(m, Heartbeat)]
    assert [hb.k for hb in hbs] == [0] and hbs[0].rounds == L and node.k == 1
    assert node.stats["aborted_epochs"] == 0 and hbs[0].missing == 2 * L  # both neighbours replaced, every round
    # epoch 1 (stamped 0.1) starts at 0.152, when its rounds 0-8 are over (round 8 ends at 0.1 + 10 * 0.08 / 16
    # = 0.15): they are closed at once, and round 9 (until 0.155) goes out
    assert node.in_epoch and node.l == 9
    # rounds whose slot was over, to each of the two neighbours: epoch 0's rounds 1-14, epoch 1's rounds 0-8
    assert node.stats["unsent"] == 2 * (L - 1) + 2 * 9
    assert sorted(m.l for _, m in out if not isinstance(m, Heartbeat)) == [9, 9]


def test_fates_format_round_trips_and_rejects_what_is_not_one():
    fates = {0: [0, REPLACED, 1, 3, NOT_RUN], 2: [0, 1, 2, REPLACED, NOT_RUN]}
    text = format_fates(fates)
    assert text == "0:0,R,1,3,-;2:0,1,2,R,-"
    assert parse_fates(text) == fates and effective_rounds(fates, 4) == 1
    # a round before its value was sent, a value used twice or after a newer one, junk, a neighbour twice
    for bad in ("0:1", "0:0,2,1,3", "0:0,0", "0:0,1,1", "x:0", "0:0;", "0:0,Q", "0:0;0:0"):
        with pytest.raises(ValueError):
            parse_fates(bad)
    hb = Heartbeat(0, 1, 1.0, np.eye(4), np.zeros(4), np.eye(4), np.zeros(3), 0, True, 0, 4, text, 0.08)
    assert codec.decode(codec.encode(hb)).fates == text
    wire = codec.to_wire(hb)
    wire["fates"] = "0:0,1;DROP TABLE"
    with pytest.raises(codec.DecodeError, match="fates"):
        codec.from_wire(wire)


def _expected_tokens(arrivals: dict[int, float], closed: dict[int, float]) -> list:
    """The rule written out for one link and epoch, from the arrival time of the sender's value of
    each round and the time the receiver combined each round: round r takes the round-r value if it
    arrived by then; else the newest value that missed its own round, arrived by then and is newer
    than the last one used; else the own value (R)."""
    tokens, last = [], -1
    for r in range(L):
        if r in arrivals and arrivals[r] <= closed[r]:
            tokens.append(r)
            last = r
            continue
        # (a value that came after a newer one was used is never used: the rounds used only increase)
        late = [m for m, a in arrivals.items() if last < m < r and closed[m] < a <= closed[r]]
        if late:
            tokens.append(max(late))
            last = max(late)
        else:
            tokens.append(REPLACED)
    return tokens


def test_under_jitter_slots_agree_and_a_message_is_counted_in_at_most_one_round():
    """Delay 6 ms +- 5 ms with 5 % loss against slots of 5 ms: values come in their round, in the
    next one or two, or never. Every robot combines round l by the end of its slot (the same instant
    for all), and what it combined is exactly what the written-out rule says from the arrival times."""
    s = realtime(n=6, T=12)
    sim = Sim(s, delay=0.006, jitter=0.005, loss=0.05, seed=4)
    sim.run()
    slot = 0.8 * 0.1 / (L + 1)
    stamps = {k: k * s.run.period for k in range(s.time.T)}
    arrivals: dict = {}
    for t, m in sim.delivered:
        arrivals.setdefault((m.k, m.receiver, m.sender), {})[m.l] = t
    for t, m in sim.sent:  # a value goes out in its own slot, never after it
        assert stamps[m.k] <= t < stamps[m.k] + (m.l + 2) * slot
    fates = sim.db.fates()
    assert len(fates) == s.team.n * s.time.T
    seen = {"in_round": 0, "late": 0, "replaced": 0}
    for (k, i), per_link in fates.items():
        closed = sim.closed[(k, i)]
        for l in range(L):  # noqa: E741  every robot combines round l within its slot on the target's clock
            assert stamps[k] <= closed[l] <= stamps[k] + (l + 2) * slot + sim.tick
        for j, tokens in per_link.items():
            used = [t for t in tokens if t >= 0]
            assert used == sorted(set(used))  # strictly increasing: no value counted twice
            assert tokens == _expected_tokens(arrivals.get((k, i, j), {}), closed)
            by_value = value_fates(tokens)  # the same fates told by value: as many replaced as R tokens
            assert by_value.count("replaced") == tokens.count(REPLACED)
            assert by_value.count("late") == sum(0 <= t < r for r, t in enumerate(tokens))
            seen["in_round"] += sum(t == r for r, t in enumerate(tokens))
            seen["late"] += sum(0 <= t < r for r, t in enumerate(tokens))
            seen["replaced"] += tokens.count(REPLACED)
    assert min(seen.values()) > 50  # the three fates all occur: the test exercises each rule
    rows = sim.db.rounds()
    assert sum(r["replaced"] for r in rows) == seen["replaced"] and sum(r["late"] for r in rows) == seen["late"]
    assert all(r["rounds"] == L and r["overran"] == 0 for r in rows)
    summary = summarize(sim.db)  # the summary's shares and L_eff distribution, from the same fates
    total = sum(seen.values())
    assert summary.replaced_share == pytest.approx(seen["replaced"] / total)
    assert summary.late_share == pytest.approx(seen["late"] / total)
    assert sum(summary.l_eff.values()) == summary.robot_epochs == len(rows)
    assert summary.l_eff == {v: sum(r["l_eff"] == v for r in rows) for v in {r["l_eff"] for r in rows}}
    assert "L_eff" in summary.format() and "used late" in summary.format()


def test_no_epoch_overruns_into_the_next_with_50_ms_delay():
    """50 ms +- 5 ms links, ten times a slot (5 ms): every robot ends every epoch by t_k + budget (80 ms)
    without cutting one short, and the late values still carry the neighbours' information."""
    s = realtime(n=5, T=20)
    sim = Sim(s, delay=0.05, jitter=0.005, seed=2)
    sim.run()
    budget = s.run.consensus_budget * s.run.period
    assert len(sim.heartbeats) == s.team.n * s.time.T
    for t, hb in sim.heartbeats:
        assert t <= hb.k * s.run.period + budget + sim.tick < (hb.k + 1) * s.run.period
        assert hb.rounds == L
    assert sum(r.stats["aborted_epochs"] for r in sim.robots) == 0
    rows = sim.db.rounds()
    assert len(rows) == s.team.n * s.time.T and all(r["overran"] == 0 for r in rows)
    assert sum(r["late"] for r in rows) > 0 and all(r["l_eff"] == 0 for r in rows)
    # a round-l value goes out as round l-1 ends (t_k + (l + 1) slots) and takes 45 to 55 ms, 9 to 11
    # slots of 5 ms: it comes before round l + 7 .. l + 9 ends and is used then, 8 to 10 rounds late
    lags = {r - t for per_link in sim.db.fates().values() for f in per_link.values()
            for r, t in enumerate(f) if t >= 0}
    assert lags == {8, 9, 10}


def test_replay_of_a_simulated_realtime_run_gives_its_estimates(tmp_path, capsys):
    """20 ms +- 5 ms, 5 % loss, a greedy base station and deteriorations (plans at their epochs):
    the replay from the record equals the run to 1e-9, and a replay that ignores one fate does not."""
    s = realtime(n=5, T=40, deterioration={"first": 5, "every": 10}, reconfig={"strategy": "greedy"})
    path = tmp_path / "rt.sqlite"
    sim = Sim(s, db_path=path, delay=0.02, jitter=0.005, loss=0.05, seed=7)
    sim.run()
    sim.db.close()
    recorded = open_existing(path)
    try:
        assert len(recorded.plans()) > 1  # the base station reconfigured the team
        rep = replay(path)
        assert largest_difference(recorded, rep.db) <= 1e-9
        assert rep.db.per_epoch("missing").tolist() == recorded.per_epoch("missing").tolist()
        # the fates matter: every value delivered (a lockstep run of the scenario) is far from the run
        lockstep = run_in_memory(s.replace(run={"mode": "lockstep"}), sign=False)
        assert largest_difference(recorded, lockstep.db) > 1e-3
    finally:
        recorded.conn.close()
    assert fates.main([str(path)]) == 0  # the command line says the same
    assert "40 epochs of 5 robots" in capsys.readouterr().out
    # one changed fate (a value used in its round instead of replaced) changes the replay
    conn = open_existing(path).conn
    # (round 0 replaced, and round 0's value not used later: the fates stay a valid list)
    k, i, j, f = next(row for row in conn.execute("SELECT k, receiver, sender, fates FROM fates WHERE fates LIKE 'R,%' "
                                                  "ORDER BY k") if "0" not in row[3].split(","))
    conn.execute("UPDATE fates SET fates = ? WHERE k = ? AND receiver = ? AND sender = ?", ("0" + f[1:], k, i, j))
    conn.commit()
    conn.close()
    changed = replay(path)
    recorded = open_existing(path)
    try:
        assert largest_difference(recorded, changed.db) > 1e-12
    finally:
        recorded.conn.close()


def test_a_lockstep_run_has_no_realtime_tables_and_cannot_be_replayed(tmp_path):
    run = run_in_memory(config.load("paper-n5", {"time": {"T": 5}}), db_path=tmp_path / "ls.sqlite")
    assert not run.db.has_table("rounds") and not run.db.has_table("fates")
    assert run.db.rounds() == [] and run.db.fates() == {}
    assert "l_eff" not in run.summary().as_dict()
    run.db.close()
    with pytest.raises(TrackingError, match="not a realtime run"):
        replay(tmp_path / "ls.sqlite")


def test_the_realtime_target_stamps_each_epoch_with_when_it_was_due_not_when_its_tick_came():
    from common.wire.messages import Control
    from target_sim.node import TargetNode

    target = TargetNode(realtime(n=5, T=5), KEYS)
    stamps = {}
    for t, out in [(1.0, target.on_message(KEYS.control, Control("go"), 1.0))] + [
            (t, target.on_tick(t)) for t in (1.05, 1.1003, 1.1501, 1.2051, 1.3102)]:
        stamps.update({m.k: (m.stamp, t) for _, m in out if isinstance(m, Measurement)})
    assert {k: v[0] for k, v in stamps.items()} == pytest.approx({0: 1.0, 1: 1.1, 2: 1.2, 3: 1.3})
    assert [v[1] for v in stamps.values()] == [1.0, 1.1003, 1.2051, 1.3102]  # emitted late, stamped on time


def test_the_recorder_drops_fates_that_do_not_fit_and_counts_them():
    from orchestration.recorder import RecorderNode
    from orchestration.rundb import RunDatabase

    s = realtime(n=5, T=3)
    rec = RecorderNode(s, RunDatabase())
    good = ",".join(str(l) for l in range(L))  # noqa: E741
    same = ",".join("0" for _ in range(L))  # round 0's value used in every round: counted L times
    bad = (("0:0,1", L), (f"0:{good}", -1), ("7:0;", L), (f"0:{good}", L + 1), ("", 2 ** 60), (f"1:{good}", L),
           (f"9:{good}", L), (f"0:{same}", L), (f"0:{good};0:{good}", L))
    for text, rounds in ((f"0:{good}", L), *bad):
        rec._write_rounds(Heartbeat(0, 1, 1.0, np.eye(4), np.zeros(4), np.eye(4), np.zeros(3), 0, True, 0,
                                    rounds, text, 0.05))
    assert rec.stats["bad_fates"] == len(bad)
    assert rec.db.fates() == {(0, 1): {0: list(range(L))}}
    assert rec.db.rounds()[0]["l_eff"] == L and rec.db.rounds()[0]["overran"] == 0


def test_the_replay_command_line_refuses_what_is_not_a_realtime_run_in_one_line(tmp_path, capsys):
    from orchestration import fates

    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database, " * 100)
    empty = tmp_path / "empty.sqlite"
    sqlite3.connect(empty).execute("CREATE TABLE x (a)").connection.commit()
    nothing = tmp_path / "nothing.sqlite"
    nothing.write_bytes(b"")
    unscened = tmp_path / "unscened.sqlite"  # a run database without its scenario
    RunDatabase(unscened).close()
    why = {junk: "file is not a database", empty: "no such table: meta", nothing: "an empty file",
           unscened: "no 'scenario' recorded"}
    for path in (junk, empty, tmp_path / "missing.sqlite", tmp_path, nothing, unscened):
        assert fates.main([str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("replay: ") and err.count("\n") == 1 and "Traceback" not in err
        assert "Error" not in err, err  # the reason, not Python's exception class
        if path in why:  # the words of summary and viewer view; it was SQLite's alone, or 'scenario'
            assert f"not a run database this version can read ({why[path]})" in err, err
    assert fates.main([str(junk), "--out", str(empty)]) == 2  # a replay never overwrites a file
    assert "--out" in capsys.readouterr().err


@pytest.fixture(scope="module")
def recorded_realtime_run(tmp_path_factory):
    """A realtime run's database (simulated clock, 20 epochs of 5 robots) that replays exactly."""
    path = tmp_path_factory.mktemp("rt") / "run.sqlite"
    sim = Sim(realtime(n=5, T=20), db_path=path, delay=0.02, jitter=0.005, seed=3)
    sim.run()
    sim.db.close()
    return path


def _as_a_cluster_records_it(src, dst, robot=2, first=10, last=None, action=None):
    """A copy of ``src`` (``src`` itself when ``dst`` is it) whose robot has no record from epoch
    ``first`` to ``last`` (None: the end),
    as a cluster records a robot it lost (a kill, a death) or restarted, and with ``action`` the
    launcher's record of that fault in ``meta`` (``orchestration.faults.FaultRecord``)."""
    import json
    import os
    import shutil

    if os.path.abspath(src) != os.path.abspath(dst):  # dst itself: one more robot's record taken out of it
        shutil.copy(src, dst)
    conn = sqlite3.connect(dst)
    last = 10 ** 9 if last is None else last
    for table in ("estimates", "rounds", "fates"):
        who = "receiver" if table == "fates" else "robot"
        conn.execute(f"DELETE FROM {table} WHERE {who} = ? AND k BETWEEN ? AND ?", (robot, first, last))
    if action:
        record = {"fault": f"at={first} {action} robot {robot}", "action": action, "robot": robot, "t": 1.0,
                  "epoch": first, "detected_s": 0.02, "plan_ver": 1, "plan_s": 0.02, "active_s": 0.2,
                  "activate_at": first + 2, "result": {}}
        conn.execute("INSERT OR REPLACE INTO meta VALUES ('faults', ?)", (json.dumps([record]),))
    conn.commit()
    conn.close()
    return dst


@pytest.mark.parametrize("action, last, words", [
    ("kill", None, "the run lost or restarted a node (robot 2 killed at epoch 10)"),
    ("died", None, "the run lost or restarted a node (robot 2 died at epoch 10)"),
    ("restart", 14, "the run lost or restarted a node (robot 2 restarted at epoch 10)"),
    (None, None, "robot 2 has no estimate from epoch 10 on: the run lost, froze or restarted it"),
    (None, 14, "robot 2 has no estimate at epochs 10-14: the run lost, froze or restarted it"),
])
def test_a_run_that_lost_or_restarted_a_robot_cannot_be_replayed_and_says_why_once(
        recorded_realtime_run, tmp_path, capsys, action, last, words):
    """The replay runs every robot through every epoch: a run that lost or restarted one is a run
    database it cannot reproduce, not bad input: exit code 1, one line naming the path once and
    the robot, the epoch and what happened (it said "epoch 10 is incomplete", the path twice, code 2)."""
    assert fates.main([str(recorded_realtime_run)]) == 0  # the record itself replays
    capsys.readouterr()
    path = _as_a_cluster_records_it(recorded_realtime_run, tmp_path / "lost.sqlite", last=last, action=action)
    assert fates.main([str(path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"replay: {path}: cannot be replayed: ") and err.count(str(path)) == 1, err
    assert words in err and "which a replay cannot reproduce" in err, err
    with pytest.raises(fates.NotReplayable, match="robot 2"):
        replay(path)


def test_a_replay_whose_out_fills_up_is_one_line_and_leaves_no_partial_file(recorded_realtime_run, tmp_path,
                                                                           capsys, monkeypatch):
    """An --out on a disk that fills up mid-replay (SQLite's max_page_count stands in for a full
    disk): one line naming --out and the reason, exit code 3, and the incomplete replay removed so
    that the same command runs again once there is room. It was a traceback (the replay's rows
    rolled back, then "the runs have different (epoch, robot) rows")."""
    from orchestration.rundb import RunDatabase

    class Small(RunDatabase):
        def __init__(self, path):
            super().__init__(path)
            self.conn.execute("PRAGMA max_page_count = 14")

    monkeypatch.setattr(fates, "RunDatabase", Small)
    out = tmp_path / "replay.sqlite"
    assert fates.main([str(recorded_realtime_run), "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("replay: --out: ") and str(out) in err and "disk is full" in err, err
    assert not out.exists() and not out.with_name(out.name + "-journal").exists()


def test_a_replay_out_through_a_file_is_bad_input(recorded_realtime_run, tmp_path, capsys):
    """--out runs/x/scenario.json/replay.sqlite: bad input, one line naming the file, exit code 2.
    It was exit code 3, as for a full disk, with 'cannot be created: File exists'."""
    note = tmp_path / "notes.txt"
    note.write_text("a file")
    assert fates.main([str(recorded_realtime_run), "--out", str(note / "sub" / "replay.sqlite")]) == 2
    err = capsys.readouterr().err
    assert err == f"replay: bad option: --out: {note} is not a directory; give the path of a new file\n", err


def test_a_replay_interrupted_by_ctrl_c_is_one_line_and_leaves_no_partial_file(recorded_realtime_run, tmp_path,
                                                                             capsys, monkeypatch):
    """Ctrl-C during a replay with --out: one line, exit code 1, the incomplete replay removed so
    that the same command runs again. It was a KeyboardInterrupt traceback and a partial --out,
    which the next run of the command refused ('exists; give the path of a new file')."""
    next_epoch = fates.RecordedTarget._next

    def interrupted(self):
        if self.k == 5:
            raise KeyboardInterrupt
        return next_epoch(self)

    monkeypatch.setattr(fates.RecordedTarget, "_next", interrupted)
    out = tmp_path / "replay.sqlite"
    try:
        assert fates.main([str(recorded_realtime_run), "--out", str(out)]) == 1
    except KeyboardInterrupt:  # not out of the test session
        pytest.fail("the interrupt escaped the command line (a traceback)")
    err = capsys.readouterr().err
    assert err == f"replay: interrupted; the incomplete {out} removed\n", err
    assert not out.exists() and not out.with_name(out.name + "-journal").exists()


def test_a_replay_bug_is_its_traceback_not_a_bad_database_and_leaves_no_out(recorded_realtime_run, tmp_path,
                                                                            monkeypatch, capsys):
    """An error in the replay itself (a bug of ours, once the record was read): its own exception
    and no --out left to refuse the next run; it was 'not a run database this version can read
    (...)', exit code 2, and the partial --out stayed. Ctrl-C while the record is read says that
    nothing was written."""
    next_epoch = fates.RecordedTarget._next

    def broken(self):
        if self.k == 5:
            raise ValueError("a bug in the replay")
        return next_epoch(self)

    monkeypatch.setattr(fates.RecordedTarget, "_next", broken)
    out = tmp_path / "replay.sqlite"
    with pytest.raises(ValueError, match="a bug in the replay"):
        fates.main([str(recorded_realtime_run), "--out", str(out)])
    assert not out.exists()

    def interrupted(path):
        raise KeyboardInterrupt

    monkeypatch.setattr(fates, "load_record", interrupted)
    assert fates.main([str(recorded_realtime_run), "--out", str(out)]) == 1
    assert capsys.readouterr().err == f"replay: interrupted while reading {recorded_realtime_run}; nothing written\n"


def test_a_run_cut_short_by_an_interrupt_replays_up_to_its_last_estimates(recorded_realtime_run, tmp_path, capsys):
    """Ctrl-C in a realtime cluster run (or a run still going) leaves the truth and measurements
    of the epoch in progress without any robot's estimate: the replay goes up to the last epoch
    with estimates and says what it left out. It refused, saying of every robot "has no estimate
    at epoch 19: the run lost, froze or restarted it", which it had not."""
    cut = _as_a_cluster_records_it(recorded_realtime_run, tmp_path / "cut.sqlite", first=19)
    conn = sqlite3.connect(cut)
    for table in ("estimates", "rounds", "fates"):
        conn.execute(f"DELETE FROM {table} WHERE k = 19")
    conn.commit()
    conn.close()
    assert fates.main([str(cut)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("replayed 19 epochs of 5 robots ") and "largest difference from the recorded " \
        "estimates: 0" in out, out
    assert "epoch 19 has the truth but not every robot's estimate" in out, out
    from orchestration import summary  # the replay's database is said to be one, not a run whose launcher died

    assert fates.main([str(cut), "--out", str(tmp_path / "replay.sqlite")]) == 0
    capsys.readouterr()
    assert summary.main([str(tmp_path / "replay.sqlite")]) == 0
    out = capsys.readouterr().out
    assert out.endswith(f"replay of {cut}: 19 of 20 epochs, as far as that run recorded every robot's estimate\n"), out
    assert "run incomplete" not in out, out  # '... its launcher was killed or interrupted, or the run is still going'
    # the epoch in progress with some robots' heartbeats in (the recorder writes what it has at
    # its close): cut too; it was refused as 'robot 2 ... the run lost, froze or restarted it'
    some = _as_a_cluster_records_it(recorded_realtime_run, tmp_path / "some.sqlite", first=19)  # robot 2 ...
    _as_a_cluster_records_it(some, some, robot=3, first=19)  # ... and robot 3 have no record of epoch 19
    conn = sqlite3.connect(some)
    conn.execute("INSERT OR REPLACE INTO meta VALUES ('failures', ?)", ('["interrupted by signal SIGINT"]',))
    conn.commit()
    conn.close()
    assert fates.main([str(some)]) == 0
    assert "replayed 19 epochs" in capsys.readouterr().out
    # the same record of a run that ended cleanly (no failure): robots 2 and 3 missing from its last
    # epoch is a gap, not a cut (it was replayed, said to be 'cut short there')
    conn = sqlite3.connect(some)
    conn.execute("DELETE FROM meta WHERE key = 'failures'")
    conn.commit()
    conn.close()
    assert fates.main([str(some)]) == 1
    assert "robot 2" in capsys.readouterr().err
    # a robot missing from more than the epochs in progress is a gap, as before: not replayable
    frozen = _as_a_cluster_records_it(recorded_realtime_run, tmp_path / "frozen.sqlite", first=15)
    assert fates.main([str(frozen)]) == 1
    assert "robot 2" in capsys.readouterr().err
    none = _as_a_cluster_records_it(recorded_realtime_run, tmp_path / "none.sqlite", first=0)
    conn = sqlite3.connect(none)
    conn.execute("DELETE FROM estimates")
    conn.commit()
    conn.close()
    assert fates.main([str(none)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no tracker estimate recorded" in err, err


def test_a_lockstep_run_database_is_not_bad_input_to_the_replay_command_line(tmp_path, capsys):
    """A run database, of a run without fates: the replay cannot do it (exit code 1), as the module says."""
    run_in_memory(config.load("paper-n5", {"time": {"T": 5}}), db_path=tmp_path / "run.sqlite").db.close()
    assert fates.main([str(tmp_path)]) == 1  # the run folder, or its run.sqlite
    err = capsys.readouterr().err
    assert err == f"replay: {tmp_path / 'run.sqlite'}: cannot be replayed: not a realtime run's database " \
                  "(no consensus fates to replay)\n"


def test_the_replay_command_line_names_itself_as_it_is_run(capsys):
    with pytest.raises(SystemExit) as exc:
        fates.main(["--help"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith("usage: python -m orchestration.fates ")
    with pytest.raises(SystemExit) as exc:
        fates.main([])  # no database: one line naming the command, exit code 2
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("python -m orchestration.fates: error: ") and err.count("\n") == 1, err


def test_the_nodes_say_when_they_must_be_woken_so_a_realtime_shell_need_not_poll_every_2_ms():
    """NodeHost.wake_in: a robot in its rounds wakes for the round's deadline (the slot end), one
    between epochs only on a message (at most the cap); the realtime target for its next epoch."""
    from common.transport.base import InMemoryBus, NodeHost
    from target_sim.node import TargetNode

    s = realtime(n=5, T=5)
    bus = InMemoryBus()
    node = RobotNode(1, s)
    host = NodeHost(node, bus.endpoint())
    assert host.wake_in(0.02) == 0.02  # nothing timed yet
    bus.clock = 1.0
    node.on_message(KEYS.measurement(1), Measurement(0, 1, None, np.eye(4), -1, 1.0), 1.0)
    assert node.rounds.in_epoch
    assert host.wake_in(0.02) == pytest.approx(node.rounds.deadline - 1.0) and host.wake_in(0.001) == 0.001
    bus.clock = node.rounds.deadline + 1.0
    assert host.wake_in(0.02) == 0.0  # overdue: at once
    target = TargetNode(s)
    assert target.wake_at() is None  # not running
    target.on_message(target.keys.control, Control("go"), 2.0)
    assert target.wake_at() == pytest.approx(2.0 + s.run.period)


def test_a_first_slot_of_its_own_moves_round_0s_end_and_keeps_the_last_at_the_budget():
    """run.first_slot: the measurements' share of the budget; the L rounds share the rest equally."""
    s = realtime(n=5, T=5)
    budget = 0.8 * 0.1
    assert s.run.first_slot == 0.0 and "first_slot" not in s.to_dict()["run"]
    assert s.run.first_slot_length(L) == pytest.approx(s.run.slot(L)) == pytest.approx(budget / (L + 1))
    t = s.replace(run={"first_slot": 0.25})
    assert t.to_dict()["run"]["first_slot"] == 0.25
    assert t.run.first_slot_length(L) == pytest.approx(0.25 * budget)
    assert t.run.slot(L) == pytest.approx(0.75 * budget / L)
    node = RobotNode(2, t)
    node.on_message(KEYS.measurement(2), Measurement(3, 2, None, np.eye(4), -1, 1.0), 1.0007)
    ends = [node.rounds.round_end(l) for l in range(L)]  # noqa: E741
    assert ends[0] == pytest.approx(1.0 + 0.25 * budget + 0.75 * budget / L)
    assert node.rounds.deadline == pytest.approx(ends[0])
    assert all(b - a == pytest.approx(0.75 * budget / L) for a, b in zip(ends, ends[1:]))
    assert ends[-1] == pytest.approx(1.0 + budget)  # the last round still ends with the budget
    assert t.replace(team={"L": 0}).run.slot(0) == pytest.approx(budget)  # no rounds: no division by zero
    for bad in (1.0, -0.1, "a quarter", float("nan")):
        with pytest.raises(ConfigError, match="run.first_slot"):
            s.replace(run={"first_slot": bad})
