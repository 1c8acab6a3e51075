"""Real crashes (issue 14): a node process killed from outside, by pid, as a user's own script, the
OOM killer or a segfault would do it, is a fault the run survives (or, with --on-death abort,
ends cleanly). Each test launches `python run_cluster.py` as a user would and sends SIGKILL to
pids read from <out>/cluster.json, at epochs read from the run database as it grows."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import Control, Heartbeat, Truth
from orchestration.engine import run_in_memory
from orchestration.processes import process_state
from target_sim.node import TargetNode
from tests.cluster_runs import last_epoch

ROOT = Path(__file__).resolve().parents[1]


# --- the target's resume, in memory --------------------------------------------------------------
def _truths(node: TargetNode, until: int, now: float = 0.0) -> dict[int, np.ndarray]:
    got = {}
    while node.k < until and not node.finished:
        for _, m in node._advance(now):
            if isinstance(m, Truth):
                got[m.k] = m.x
    return got


def test_a_resumed_target_emits_the_truth_and_noise_of_the_first_life():
    sc = config.load("paper", {"time": {"T": 120}})
    first = TargetNode(sc)
    first.on_message("ctl", Control("go"), 0.0)
    whole = _truths(first, 100)
    again = TargetNode(sc, resume_after=40)
    assert again.k == 40 and again.resuming
    out = again.on_tick(0.0)
    assert [m.command for _, m in out] == ["resume"]  # asks for the robots' latest heartbeats first
    # a robot answers with its heartbeat of epoch 40: the target goes on with 41 at once
    again.on_liveliness("rt/alive/robot/0", True, 0.0)
    s = len(sc.prior.x0)
    hb = Heartbeat(40, 0, 1.0, np.eye(s), np.zeros(s), np.eye(s), np.zeros(3), 3, True)
    out = again.on_message("rt/robot/0/heartbeat", hb, 0.1)
    emitted = [m for _, m in out if isinstance(m, Truth)]
    assert [m.k for m in emitted] == [41] and np.array_equal(emitted[0].x, whole[41])
    assert again.plan_ver == 3  # the plan version the team holds, learnt from the heartbeat
    later = _truths(again, 100, now=0.2)
    assert all(np.array_equal(later[k], whole[k]) for k in range(42, 101))


def test_a_resumed_target_does_not_wait_forever_for_robots_that_do_not_answer():
    sc = config.load("paper", {"time": {"T": 60}})
    t = TargetNode(sc, resume_after=10)
    assert not [m for _, m in t.on_tick(0.0) if isinstance(m, Truth)]
    out = t.on_tick(t.pose_grace + 0.01)
    assert [m.k for _, m in out if isinstance(m, Truth)] == [11]


# --- real processes, real SIGKILLs ---------------------------------------------------------------
def _leftovers(tag: str) -> list[str]:
    out = subprocess.run(["pgrep", "-af", tag], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "pgrep" not in line and any(
        p in line for p in ("robot_agent", "base_station", "target_sim", "orchestration.router"))]


class Launch:
    """``python run_cluster.py`` in the background, killed from here by pid."""

    def __init__(self, out: Path, args: list[str]):
        self.out = out
        self.proc = subprocess.Popen([sys.executable, "run_cluster.py", "--out", str(out), "--quiet", *args],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        self.killed: dict[str, int] = {}
        self.last_kill_epoch = -10

    def pid(self, node: str) -> int:
        return json.loads((self.out / "cluster.json").read_text())["processes"][node]["pid"]

    def kill_at(self, node: str, epoch: int, timeout: float = 90.0) -> None:
        """SIGKILL ``node`` once the database holds ``epoch``, and at least 10 epochs after the
        previous kill (the database is committed every second: two kills must not coincide)."""
        end = time.monotonic() + timeout
        epoch = max(epoch, self.last_kill_epoch + 10)
        while last_epoch(self.out / "run.sqlite") < epoch:
            assert self.proc.poll() is None, self.finish()
            assert time.monotonic() < end, f"epoch {epoch} not reached"
            time.sleep(0.05)
        pid = self.pid(node)
        os.kill(pid, signal.SIGKILL)  # from outside, by pid: not through the fault path
        self.killed[node] = pid
        self.last_kill_epoch = last_epoch(self.out / "run.sqlite")

    def freeze(self, node: str, seconds: float, after_epoch: int = 20, timeout: float = 120.0) -> tuple[int, str, str]:
        """SIGSTOP ``node``'s pid from outside once the database holds ``after_epoch``, SIGCONT
        ``seconds`` later; then the run's end (:meth:`finish`), the launcher killed if it fails."""
        try:
            end = time.monotonic() + 60
            while last_epoch(self.out / "run.sqlite") < after_epoch:
                assert self.proc.poll() is None and time.monotonic() < end, self.finish()
                time.sleep(0.05)
            pid = self.pid(node)
            os.kill(pid, signal.SIGSTOP)
            time.sleep(seconds)
            os.kill(pid, signal.SIGCONT)
            return self.finish(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()

    def finish(self, timeout: float = 120.0) -> tuple[int, str, str]:
        try:
            stdout, stderr = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            stdout, stderr = self.proc.communicate()
            end = time.monotonic() + 5.0  # its nodes exit on their own once it is gone (--parent-pid)
            while _leftovers(str(self.out)) and time.monotonic() < end:
                time.sleep(0.1)
            raise AssertionError(f"the launcher did not end within {timeout:.0f} s (killed):\n{stdout[-3000:]}"
                                 f"\n{stderr[-3000:]}") from None
        assert "Traceback" not in stderr, stderr
        assert _leftovers(str(self.out)) == []
        return self.proc.returncode, stdout, stderr

    def db(self) -> sqlite3.Connection:
        return sqlite3.connect(self.out / "run.sqlite")


def _deaths(c: sqlite3.Connection) -> dict[str, dict]:
    cols = [r[1] for r in c.execute("PRAGMA table_info(deaths)")]
    return {r[0]: dict(zip(cols, r)) for r in c.execute("SELECT * FROM deaths")}


def _epochs_of(c: sqlite3.Connection, robot: int) -> list[int]:
    return [k for (k,) in c.execute("SELECT k FROM estimates WHERE robot = ? ORDER BY k", (robot,))]


LOCKSTEP = ["--n", "5", "--T", "300", "--strategy", "greedy", "--seed", "4"]
REALTIME = ["--n", "5", "--T", "120", "--L", "4", "--strategy", "greedy", "--seed", "4", "--mode", "realtime",
            "--rate-hz", "10", "--round-timeout", "0.02"]


def _short_lease(tmp_path: Path) -> list[str]:
    """Launcher flags that give every session a 3 s lease instead of zenoh's 10 s, so that a test
    of a node (or launcher) frozen past its lease waits 7 s less; the behaviour is the lease's, not
    its length's."""
    conf = tmp_path / "lease.json5"
    conf.write_text("{ transport: { link: { tx: { lease: 3000 } } } }\n")
    return ["--zenoh-config", str(conf), "--no-auth"]


def _memory_truth(out: Path) -> dict[int, str]:
    sc = config.Scenario.from_dict(json.loads((out / "scenario.json").read_text()))
    if sc.run.mode != "lockstep":
        sc = config.Scenario.from_dict({**sc.to_dict(), "run": {**sc.to_dict()["run"], "mode": "lockstep"}})
    return dict(run_in_memory(sc).db.conn.execute("SELECT k, state FROM truth").fetchall())


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_continue_a_robot_and_the_base_station_die_the_run_goes_on_then_the_target_ends_it(tmp_path, mode):
    run = Launch(tmp_path / "run", LOCKSTEP if mode == "lockstep" else REALTIME)
    run.kill_at("robot/3", 20)
    run.kill_at("base/0", 50)
    run.kill_at("target/0", 80)
    rc, stdout, stderr = run.finish()
    assert rc == 3, stdout + stderr  # a run that cannot go on: ended early, cleanly
    assert "run ended early: the target was lost after epoch" in stderr
    assert "and not restarted (it died: ended)" in stderr  # its own death, under --on-death continue
    shown = subprocess.run([sys.executable, "-m", "orchestration.summary", str(tmp_path / "run")], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)  # the past run tells the same end
    assert shown.returncode == 0 and "run ended early: the target was lost after epoch" in shown.stdout, shown
    assert shown.stdout.count("death: ") == 3
    assert "epochs:" in stdout and "nan epochs/s" not in stdout  # a complete summary of what was recorded
    with run.db() as c:
        deaths = _deaths(c)
        assert set(deaths) == {"robot/3", "base/0", "target/0"}
        for node, d in deaths.items():
            assert (d["pid"], d["signal"], d["exit_code"]) == (run.killed[node], "SIGKILL", -9)
            assert d["noticed_by"] in ("liveliness", "waitpid") and d["wall_time"] > 0
        assert [deaths[x]["action"] for x in ("robot/3", "base/0", "target/0")] == ["continue", "continue", "ended"]
        assert deaths["robot/3"]["detected_time"] is not None and deaths["robot/3"]["plan_ver"] >= 1
        last = c.execute("SELECT max(k) FROM truth").fetchone()[0]
        assert 80 <= last < (300 if mode == "lockstep" else 120)  # ended by the kill
        # every epoch of every live robot is in the database
        for i in (0, 1, 2, 4):
            got = _epochs_of(c, i)
            assert got[:last] == list(range(last)), (i, got[-5:])
        assert deaths["robot/3"]["epoch"] - 2 <= max(_epochs_of(c, 3)) <= deaths["robot/3"]["epoch"] + 2
    assert "death: robot/3" in stdout and "death: target/0" in stdout
    with run.db() as c:  # their ends are deaths, not notes of a kill from outside at the stop
        notes = json.loads(dict(c.execute("SELECT key, value FROM meta").fetchall()).get("fault_notes", "[]"))
    assert not any("not by this launcher" in note for note in notes), notes
    if mode == "realtime":  # a replay cannot reproduce a run that lost a robot, and says so (exit code 1)
        res = subprocess.run([sys.executable, "-m", "orchestration.fates", str(run.out)], capture_output=True,
                             text=True, timeout=60, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert res.returncode == 1, res.stderr
        assert "cannot be replayed: the run lost or restarted a node (robot 3 died at epoch" in res.stderr, res.stderr


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_restart_every_kind_of_node_comes_back_and_the_run_completes(tmp_path, mode):
    run = Launch(tmp_path / "run", (LOCKSTEP if mode == "lockstep" else REALTIME) + ["--on-death", "restart"])
    run.kill_at("robot/2", 20)
    run.kill_at("base/0", 45)
    run.kill_at("target/0", 70)
    rc, stdout, stderr = run.finish()
    assert rc == 0, stdout + stderr
    T = 300 if mode == "lockstep" else 120
    with run.db() as c:
        deaths = _deaths(c)
        assert set(deaths) == {"robot/2", "base/0", "target/0"}
        for node, d in deaths.items():
            assert d["action"] == "restart" and d["restarted_pid"] not in (None, run.killed[node])
        assert deaths["robot/2"]["rejoin_plan_time"] is not None  # the base station took it back in
        truth = dict(c.execute("SELECT k, state FROM truth").fetchall())
        assert sorted(truth) == list(range(T))
        # the restarted target resumed the same truth: as in memory, without any fault
        ref = _memory_truth(run.out)
        assert all(truth[k] == ref[k] for k in range(T))
        for i in (0, 1, 3, 4):
            assert _epochs_of(c, i) == list(range(T)) if mode == "lockstep" else len(_epochs_of(c, i)) >= T - 3
        back = [k for k in _epochs_of(c, 2) if k > deaths["robot/2"]["epoch"] + 5]
        assert back and back[-1] >= T - 3  # the restarted robot tracked again to the end
        meta = dict(c.execute("SELECT key, value FROM meta").fetchall())
        counters = dict(c.execute("SELECT name, value FROM counters").fetchall())
    # what the killed processes counted is kept (their last report), beside their successors', and
    # the run's counters are the sum over both processes of every node
    earlier = json.loads(meta["wall_node_earlier_stats"])
    assert {node: [a["pid"] for a in reports] for node, reports in earlier.items()} == \
        {node: [pid] for node, pid in run.killed.items()}
    final = json.loads(meta["wall_node_stats"])
    assert all(final[node]["pid"] == deaths[node]["restarted_pid"] for node in run.killed)
    published = sum(a["transport"]["published"] for a in final.values()) + \
        sum(a["transport"]["published"] for reports in earlier.values() for a in reports)
    assert counters["messages_published"] == published
    assert counters["robot_missing"] == sum(a["node"]["missing"] for a in [*final.values(), *earlier["robot/2"]]
                                            if a["role"] == "robot")
    assert stdout.count("restarted after") == 3


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_a_restart_after_the_logs_folder_was_removed_starts_the_node(tmp_path):
    """The run's logs folder removed from outside mid-run (rm -rf RUN/logs), then a robot killed
    with --on-death restart: the restart makes the folder again and the run completes. It used
    to fail the run at the restart ('run failed: [Errno 2] No such file or directory: ...
    robot_1.restart1.log', exit 1), with no deaths and no record of how it ended in the database."""
    import shutil

    run = Launch(tmp_path / "run", ["--n", "3", "--T", "200", "--on-death", "restart"])
    while last_epoch(run.out / "run.sqlite") < 20:
        assert run.proc.poll() is None, run.finish()
        time.sleep(0.05)
    shutil.rmtree(run.out / "logs")
    run.kill_at("robot/1", 20)
    rc, stdout, stderr = run.finish()
    assert rc == 0, stdout + stderr
    assert (run.out / "logs" / "robot_1.restart1.log").exists()
    with run.db() as c:
        d = _deaths(c)["robot/1"]
        assert d["action"] == "restart" and d["restarted_pid"] not in (None, run.killed["robot/1"])
        assert json.loads(dict(c.execute("SELECT key, value FROM meta").fetchall())["failures"]) == []


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("node", ["robot/1", "base/0", "target/0"])
def test_abort_fails_the_run_cleanly_with_its_counters(tmp_path, mode, node):
    run = Launch(tmp_path / "run", (LOCKSTEP if mode == "lockstep" else REALTIME) + ["--on-death", "abort"])
    run.kill_at(node, 20)
    rc, stdout, stderr = run.finish()
    assert rc == 1
    assert "run FAILED" in stderr and f"{node} (pid {run.killed[node]}) died of SIGKILL" in stderr
    assert "0.00 s" not in stdout and "nan epochs/s" not in stdout and "messages: 0 published" not in stdout
    with run.db() as c:
        assert _deaths(c)[node]["action"] == "abort"
        assert c.execute("SELECT max(k) FROM truth").fetchone()[0] >= 20


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_router_dies_the_run_cannot_go_on_exit_3(tmp_path):
    run = Launch(tmp_path / "run", LOCKSTEP)
    run.kill_at("router", 20)
    rc, stdout, stderr = run.finish()
    assert rc == 3, stdout + stderr
    # worded as the other deaths are (it used to say "exited with code -9")
    assert f"run ended early: the Zenoh router (pid {run.killed['router']}) died of SIGKILL after epoch" in stderr
    assert "run FAILED" not in stderr
    # the nodes then exited because their router was gone (code 3): one line, not 7 deaths (which
    # used to say "repair plan None after -, held by all after -")
    assert "death:" not in stdout and "None after" not in stdout, stdout
    assert "after the router died, 7 node processes exited because it was gone (exit code 3" in stdout, stdout
    with run.db() as c:
        assert c.execute("SELECT max(k) FROM truth").fetchone()[0] >= 20
        assert _deaths(c) == {}


@pytest.mark.zenoh
@pytest.mark.timeout(180)
def test_a_robot_stopped_and_never_continued_is_gone_not_a_failure(tmp_path):
    """SIGSTOP (the stop fault) with no cont: the base station takes the robot out once its lease
    ends, every epoch runs, and the frozen robot's missing end-of-run report is no failure (it
    used to end the run with "run FAILED: no counters from ['robot/1']", exit code 1)."""
    run = Launch(tmp_path / "run", ["--n", "5", "--T", "60", "--strategy", "greedy", "--seed", "4",
                                    "--fault", "at=30 stop robot 1", *_short_lease(tmp_path)])
    rc, stdout, stderr = run.finish(timeout=150)
    assert rc == 0, stdout + stderr
    assert "no counters" not in stderr and "run FAILED" not in stderr
    assert "no final counters from robot/1 (gone: frozen by a stop fault): its last periodic report" in stdout
    with run.db() as c:
        assert sorted(k for (k,) in c.execute("SELECT k FROM truth")) == list(range(60))
        assert _deaths(c) == {}  # frozen, not dead
        final = json.loads(c.execute("SELECT value FROM meta WHERE key = 'wall_node_stats'").fetchone()[0])
    assert final["robot/1"]["reply_to"] is None  # what it reported on its own before the stop counts



@pytest.mark.zenoh
@pytest.mark.timeout(150)
def test_a_robot_stopped_past_its_lease_then_continued_rejoins_without_dragging_the_team_off(tmp_path):
    """SIGSTOP of a robot past its 3 s lease, then SIGCONT: its session comes back and
    the base station links it in again (robot_rejoined), but the robot predicted one step from
    its posterior of about a hundred epochs before, with that posterior's small covariance, and
    pulled every teammate metres off (a user's run: 18.8 m of error against 0.4 m). It now
    predicts through the epochs it missed: the team's error after the rejoin stays that of a run
    without the fault (the in-memory run of the same scenario), within a margin."""
    # by epoch: the team waits for the frozen robot until its lease ends, so the freeze always
    # outlasts the lease, whatever the machine's pace (3 s, then 80 epochs without it)
    run = Launch(tmp_path / "run", ["--n", "5", "--T", "180", "--strategy", "greedy", "--seed", "4",
                                    "--fault", "at=40 stop robot 1", "--fault", "at=120 cont robot 1",
                                    *_short_lease(tmp_path)])
    rc, stdout, stderr = run.finish(timeout=120)
    assert rc == 0, stdout + stderr
    with run.db() as c:
        ks = _epochs_of(c, 1)
        gaps = [(a, b) for a, b in zip(ks, ks[1:]) if b > a + 1]
        gone, back = max(gaps, key=lambda g: g[1] - g[0], default=(0, 0))
        assert back - gone > 30, gaps  # frozen, then back
        # the teammates from its return on, and itself once it had 20 epochs to converge
        team = max(e for (e,) in c.execute("SELECT err FROM estimates WHERE k >= ? AND robot != 1", (back,)))
        itself = max(e for (e,) in c.execute("SELECT err FROM estimates WHERE k >= ? AND robot = 1", (back + 20,)))
        missed = dict(c.execute("SELECT name, value FROM counters")).get("robot_missed_epochs", 0)
        statuses = [s for (s,) in c.execute("SELECT status FROM events ORDER BY k")]
    assert "robot_lost" in statuses and "robot_rejoined" in statuses, statuses
    sc = config.Scenario.from_dict(json.loads((tmp_path / "run" / "scenario.json").read_text()))
    calm = max(e for (e,) in run_in_memory(sc).db.conn.execute("SELECT err FROM estimates"))
    assert team < 2 * calm + 0.2 and itself < 2 * calm + 0.2, (team, itself, calm)
    assert missed >= (back - gone) // 2  # predicted through (some of its epochs may go unrecorded)


@pytest.mark.zenoh
@pytest.mark.timeout(150)
def test_a_realtime_robot_stopped_past_its_lease_does_not_stop_the_team(tmp_path):
    """Realtime, SIGSTOP of a robot past its 3 s lease, then SIGCONT 6 s after the stop: its
    neighbours' values filled the router's queue to it, and when the router closed its session at
    the lease every put of the team waited for the thaw (the target's too: no epoch for 3 s here,
    10 s in a user's run; plans 70 epochs late). The base station now cuts it out of the plan after
    SILENT_AFTER (1 s) of silence: the team keeps its pace through the freeze."""
    run = Launch(tmp_path / "run", ["--n", "5", "--T", "150", "--mode", "realtime", "--strategy", "none",
                                    "--fault", "at=3s stop robot 2", "--fault", "at=9s cont robot 2",
                                    *_short_lease(tmp_path)])
    rc, stdout, stderr = run.finish(timeout=120)
    assert rc == 0, stdout + stderr
    with run.db() as c:
        statuses = [s for (s,) in c.execute("SELECT status FROM events WHERE strategy = 'repair' ORDER BY k")]
        stalls = c.execute("SELECT k, robot, epoch_time FROM rounds WHERE robot != 2 AND epoch_time > 0.5").fetchall()
        faults = json.loads(dict(c.execute("SELECT key, value FROM meta"))["faults"])
    assert statuses[:2] == ["robot_silent", "robot_lost"] and statuses[-1] == "robot_rejoined", statuses
    assert stalls == []  # no epoch of the others held past half a second (it was 3 s, for every robot)
    stop, cont = (f for f in faults if f["action"] in ("stop", "cont"))
    assert stop["detected_s"] < 3.0  # cut for its silence before its lease ran out
    assert cont["epoch"] - stop["epoch"] >= 50  # the epochs went on at 10 Hz through the freeze (6 s)


@pytest.mark.zenoh
@pytest.mark.timeout(150)
def test_a_target_stopped_past_its_lease_then_continued_leaves_the_plans_on_time(tmp_path):
    """SIGSTOP of the target from another shell for 5 s, past its 3 s lease, then SIGCONT: the
    measurements of the epoch it emitted as its session came back reached nobody, so no robot sent
    a heartbeat of that epoch. The base station waited for it until its deadline, and stayed
    lockstep_timeout (5 s) behind the team for the rest of the run: every later plan came about 5 s
    after its event, 50-145 epochs late at the robots (a user's run: 3 of 6 plans on time). Now
    the epoch closes once every robot's heartbeat of a later one is in."""
    run = Launch(tmp_path / "run", ["--n", "4", "--T", "160", *_short_lease(tmp_path)])
    rc, stdout, stderr = run.freeze("target/0", 5.0)
    assert rc == 0, stdout + stderr
    with run.db() as c:
        assert sorted(k for (k,) in c.execute("SELECT k FROM truth")) == list(range(160))
        plans = c.execute("SELECT COUNT(*) FROM plans WHERE ver > 0").fetchone()[0]
    assert plans >= 2 and f"plans on time on every robot: {plans} of {plans};" in stdout, stdout


def _plan_degrees(c: sqlite3.Connection) -> list[tuple[int, str, int, int]]:
    """(ver, strategy, edges, fewest neighbours of a robot) of every plan, by version."""
    out = []
    for ver, strategy, adj in c.execute("SELECT ver, strategy, adjacency FROM plans ORDER BY ver"):
        a = np.array(json.loads(adj))
        out.append((ver, strategy, int(a.sum()) // 2, int(a.sum(axis=1).min())))
    return out


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_a_base_station_stopped_past_its_lease_then_continued_cuts_no_robot_out_of_the_plan(tmp_path):
    """SIGSTOP of the base station for 5 s, past its 3 s lease, then SIGCONT: the router closed its
    session, so as it thaws its liveliness subscriber reports every robot's token gone (and, once
    the session reconnects, back). It used to repair around all of them within 10 ms (one signed
    plan per robot, the last with no edge at all) and then exit (its launcher's token gone too):
    the robots ran the rest of the run alone. Now its host holds the changes that follow a
    stand-still, checks the launcher first and tells the node only the net changes: no repair."""
    run = Launch(tmp_path / "run", [*REALTIME, "--fault", "at=3s stop base", "--fault", "at=8s cont base",
                                    *_short_lease(tmp_path)])
    rc, stdout, stderr = run.finish(timeout=100)
    with run.db() as c:
        plans = _plan_degrees(c)
        assert sorted(k for (k,) in c.execute("SELECT k FROM truth")) == list(range(120))
        assert _deaths(c) == {} or set(_deaths(c)) == {"base/0"}  # it exits (code 3) if its session stays cut
    assert [p for p in plans if p[1] == "repair"] == [], plans
    assert all(fewest >= 1 for *_, fewest in plans), plans  # every robot keeps a neighbour
    assert all(b[2] >= a[2] for a, b in zip(plans, plans[1:])), plans  # greedy only adds edges
    worst = float(re.search(r"max position error: worst ([\d.]+) m", stdout).group(1))
    assert worst < 0.8, stdout  # 0.43 m, as without the stop; robots left out of the plan: 1.1 to 1.5 m
    log = (run.out / "logs" / "base_0.log").read_text()
    assert "robot_lost" not in log and "robot_rejoined" not in log, log
    assert re.search(r"this process did not run for \d+\.\d s \(frozen\?\): liveliness changes are held", log), log
    assert rc == 0, stdout + stderr


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class _Watched:
    """A transport stand-in that only keeps the liveliness handler, and a node that records changes."""

    def __init__(self) -> None:
        self.handler = None
        self.published: list = []

    def subscribe(self, keyexpr, handler, hot=False) -> None:
        pass

    def watch_liveliness(self, keyexpr, handler) -> None:
        self.handler = handler

    def declare_liveliness(self, key) -> None:
        pass

    def publish(self, key, msg) -> None:
        self.published.append((key, msg))

    def now(self) -> float:
        return 0.0


class _Told:
    def __init__(self) -> None:
        self.told: list[tuple[str, bool]] = []

    def subscriptions(self) -> list[str]:
        return []

    def liveliness_watch(self) -> str:
        return "rt/alive/robot/*"

    def on_liveliness(self, key, alive, now):
        self.told.append((key, alive))
        return [("rt/plan", key)]

    def on_tick(self, now):
        return []


def _host(monkeypatch, frozen_gap, cut_after=None):
    from common.transport import base

    clock = _Clock()
    monkeypatch.setattr(base.time, "monotonic", clock)
    node, transport = _Told(), _Watched()
    host = base.NodeHost(node, transport, frozen_gap=frozen_gap, settle=1.0, cut_after=cut_after)
    return clock, node, transport, host


def test_liveliness_changes_after_a_stand_still_are_held_and_only_net_changes_reach_the_node(monkeypatch):
    clock, node, transport, host = _host(monkeypatch, frozen_gap=2.0)
    keys = [f"rt/alive/robot/{i}" for i in range(3)]
    for k in keys:
        transport.handler(k, True)
    host.tick()
    clock.t += 0.05
    transport.handler(keys[0], False)  # a death in a normal turn: told at once
    assert node.told[-1] == (keys[0], False) and not host.holding
    transport.handler(keys[0], True)
    host.tick()
    clock.t += 12.0  # frozen inside poll: the first change after it is already held
    for k in keys:
        transport.handler(k, False)
    assert host.holding and host.held == 3 and len(node.told) == 5
    host.tick()  # the first turn after the thaw: still holding
    clock.t += 0.3
    transport.handler(keys[0], True)  # the session reconnected: two tokens come back
    transport.handler(keys[1], True)
    host.settle()
    assert host.holding and len(node.told) == 5 and len(transport.published) == 5
    clock.t += 0.8
    assert not host.holding
    host.settle()  # the shell checked its launcher: the net change only (robot 2 died meanwhile)
    assert node.told[5:] == [(keys[2], False)] and host.held == 0
    assert transport.published[-1] == ("rt/plan", keys[2])
    host.tick()
    clock.t += 0.02
    transport.handler(keys[2], True)  # after the hold: told at once again
    assert node.told[-1] == (keys[2], True) and not host.holding


def test_a_loop_that_was_busy_then_turns_again_holds_only_for_the_settle_time(monkeypatch):
    clock, node, transport, host = _host(monkeypatch, frozen_gap=2.0)
    host.tick()
    clock.t += 2.5  # a turn that took 2.5 s (frozen or a long solve: the same to the host)
    host.tick()
    assert host.holding
    transport.handler("rt/alive/robot/1", True)
    assert node.told == []
    clock.t += 1.0
    host.settle()
    assert node.told == [("rt/alive/robot/1", True)] and not host.holding


def test_what_a_node_puts_during_the_hold_after_a_stand_still_is_put_when_the_hold_is_over(monkeypatch):
    """A target frozen past its lease emitted its next epoch on the first turn after the thaw,
    while its session was still reconnecting: the epoch's measurements reached no robot (and its
    truth no recorder). After a stand-still that may have cut the session (half its lease), what
    the node puts while its host holds is held too, and put in order once the hold is over, before
    the net liveliness changes are told. After a shorter one nothing is held back (its session is
    whole; a lockstep robot's values held a second would miss their neighbours' timeout)."""
    clock, node, transport, host = _host(monkeypatch, frozen_gap=2.0, cut_after=5.0)
    node.on_tick = lambda now: [("rt/measurement/0", clock.t)]
    host.tick()
    clock.t += 0.05
    host.tick()
    assert [m for _, m in transport.published] == [100.0, 100.05]
    clock.t += 12.0  # frozen
    host.tick()  # the first turn after the thaw: holding, its output held
    clock.t += 0.5
    transport.handler("rt/alive/robot/1", True)  # a token back, held; told after the held puts
    host.tick()
    assert host.holding and len(transport.published) == 2
    clock.t += 0.6
    host.settle()  # the shell checked its launcher
    assert [m for _, m in transport.published[:4]] == pytest.approx([100.0, 100.05, 112.05, 112.55])
    assert transport.published[4:] == [("rt/plan", "rt/alive/robot/1")]  # the node told of the token after
    host.tick()
    assert transport.published[-1][1] == pytest.approx(113.15)  # at once again
    clock.t += 4.5  # stopped 4.5 s: within the lease, the session whole
    host.tick()
    assert host.holding and transport.published[-1][1] == pytest.approx(117.65) and host.unsent == 0


def test_a_host_without_frozen_gap_hands_every_change_over_at_once(monkeypatch):
    """In-memory runs (virtual time) and the launcher's hosts: no holding, whatever the clock does."""
    clock, node, transport, host = _host(monkeypatch, frozen_gap=None)
    host.tick()
    clock.t += 60.0
    transport.handler("rt/alive/robot/1", False)
    assert node.told == [("rt/alive/robot/1", False)] and not host.holding


def test_a_long_handling_of_a_message_is_no_stand_still(monkeypatch):
    """A base station's solve takes seconds inside the handling of a heartbeat: the loop did
    turn, so a death right after it is told at once (and no 'frozen?' warning is logged); a
    freeze before a message is still found by that message."""
    clock, node, transport, host = _host(monkeypatch, frozen_gap=2.0)

    def solve(key, msg, now):
        clock.t += 3.0
        return []

    node.on_message = solve
    host.tick()
    clock.t += 0.01
    host.deliver("rt/robot/0/heartbeat", object())
    transport.handler("rt/alive/robot/1", False)
    assert node.told == [("rt/alive/robot/1", False)] and not host.holding
    clock.t += 12.0  # frozen, then a message first
    host.deliver("rt/robot/0/heartbeat", object())
    transport.handler("rt/alive/robot/2", False)
    assert host.holding and host.held == 1


def _kill_all(procs, logs) -> None:
    """A test's own processes (started in sessions of their own), SIGKILLed if still running, and their logs closed."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    for fh in logs:
        fh.close()


def _watcher(endpoint: str):
    """A session on the router at ``endpoint``, opened once the router listens (up to 30 s)."""
    from common.transport.cli import ZenohOptions
    from common.transport.zenoh_transport import ZenohTransport

    return ZenohTransport(ZenohOptions(connect=(endpoint,), open_timeout=30), name="watcher")


def _wait_for_tokens(watcher, names: list[str], procs: dict[str, subprocess.Popen], timeout: float = 30.0) -> None:
    """Wait until every node in ``names`` (started by hand) has its liveliness token up: the
    launcher started after that sees them all at once, not as they come on a busy host."""
    keys = Keys()
    want = {keys.alive(*name.split("/")): name for name in names}
    alive: set[str] = set()
    watcher.watch_liveliness(keys.all_alive, lambda k, up: (alive.add if up else alive.discard)(k))
    end = time.monotonic() + timeout
    while not set(want) <= alive and time.monotonic() < end:
        watcher.poll(0.05)
    missing = sorted(name for key, name in want.items() if key not in alive)
    assert not missing, ("tokens missing", missing, {n: procs[n].poll() for n in missing})


@pytest.mark.zenoh
@pytest.mark.timeout(180)
def test_no_spawn_a_robot_killed_by_pid_from_outside_is_a_death_and_the_run_completes(tmp_path):
    """Nodes started by hand (``--no-spawn``), one of them SIGKILLed from here: the launcher, which
    has no process of it, knows the death by its liveliness token alone and records it so; the
    team repairs itself and the run completes with exit code 0 (it used to fail with "no counters
    from ['robot/3']", an empty deaths table and no "death:" line)."""
    from common.transport.cli import ZenohOptions
    from orchestration.preflight import free_port
    from orchestration.processes import node_argv

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run"
    out.mkdir()
    sj = tmp_path / "scenario.json"
    sj.write_text(subprocess.run([sys.executable, "-m", "orchestration.resolve", "--n", "5", "--T", "60",
                                  "--strategy", "greedy", "--seed", "4"], cwd=ROOT, capture_output=True,
                                 text=True, check=True).stdout)
    procs: dict[str, subprocess.Popen] = {}
    logs = []

    def start(name: str, argv: list[str]) -> None:
        fh = open(tmp_path / f"{name.replace('/', '_')}.log", "wb")
        logs.append(fh)
        procs[name] = subprocess.Popen(argv, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)

    try:
        start("router", [sys.executable, "-m", "orchestration.router", "--listen", endpoint])
        opts = ZenohOptions(connect=(endpoint,), open_timeout=30)
        names = ["target/0", "base/0", *(f"robot/{i}" for i in range(5))]
        with _watcher(endpoint) as watcher:  # the router listens
            for name in names:
                start(name, node_argv(name, sj, opts, sys.executable, "WARNING"))
            _wait_for_tokens(watcher, names, procs)
        launcher = subprocess.Popen([sys.executable, "run_cluster.py", "--scenario-json", str(sj), "--connect",
                                     endpoint, "--no-spawn", "--out", str(out), "--quiet"], cwd=ROOT,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        end = time.monotonic() + 90
        while last_epoch(out / "run.sqlite") < 20:
            assert launcher.poll() is None and time.monotonic() < end, launcher.communicate()
            time.sleep(0.05)
        victim = procs["robot/3"].pid
        os.kill(victim, signal.SIGKILL)  # from outside, by pid: the launcher has no process of it
        stdout, stderr = launcher.communicate(timeout=120)
        assert launcher.returncode == 0, stdout + stderr
        assert "Traceback" not in stderr and "no counters" not in stderr, stderr
        assert f"death: robot/3 (pid {victim}, not started by this launcher: exit not known) after epoch" in stdout
        with sqlite3.connect(out / "run.sqlite") as c:
            deaths = _deaths(c)
            assert set(deaths) == {"robot/3"}
            d = deaths["robot/3"]
            assert (d["pid"], d["exit_code"], d["signal"], d["noticed_by"]) == (victim, None, None, "liveliness")
            assert d["action"] == "continue (not started by this launcher)" and d["plan_ver"] >= 1
            # the database is committed every second: the kill comes some epochs after epoch 20
            assert d["epoch"] >= 20 and d["epoch"] - 2 <= max(_epochs_of(c, 3)) <= d["epoch"] + 2
            assert sorted(k for (k,) in c.execute("SELECT k FROM truth")) == list(range(60))
            for i in (0, 1, 2, 4):
                assert _epochs_of(c, i) == list(range(60))
        for name, p in procs.items():  # the launcher told the others to exit
            if name not in ("router", "robot/3"):
                p.wait(10)
    finally:
        _kill_all(procs.values(), logs)


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_launcher_suspended_past_the_session_lease_ends_the_run_without_deaths(tmp_path):
    """Ctrl-Z (SIGSTOP) of the launcher for 8 s, past its 3 s lease, then SIGCONT: its token
    vanished from the router, so every node exits (EXIT_ORPHANED). That is the launcher's doing:
    one line says the nodes lost it and ended the run (exit 3), with no "death:" line; it used to
    list 8 deaths and blame the target."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "run_cluster.py", "--T", "100000", "--quiet", "--out", str(out),
                             *_short_lease(tmp_path)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        end = time.monotonic() + 60
        while last_epoch(out / "run.sqlite") < 20:
            assert proc.poll() is None and time.monotonic() < end, proc.communicate()
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(8.0)
        os.kill(proc.pid, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 3, stdout + stderr
    assert "death:" not in stdout and "Traceback" not in stderr, stdout + stderr
    assert re.search(r"run ended early: the nodes lost this launcher \((base|robot|target)/\d first\): it did not "
                     r"run for (8|9|1[0-5]) s after epoch \d+ \(suspended\?\)", stderr), stderr
    assert re.search(r"after they lost this launcher, 8 node processes exited because it was gone \(exit code 3, "
                     r"not deaths of their own\)", stdout), stdout
    with sqlite3.connect(out / "run.sqlite") as c:
        assert _deaths(c) == {}


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_router_frozen_past_the_session_lease_ends_the_run_without_deaths(tmp_path):
    """SIGSTOP of the router from outside for 5 s, past the 3 s lease, then SIGCONT: as it thaws it
    drops every session, so every node finds the launcher's token gone and exits (EXIT_ORPHANED).
    That is not six deaths of their own: the launcher saw its own token vanish too, and one line
    says the nodes lost it (exit 3). It used to record every node as dead of exit code 3 and end
    the run with "the target was lost ... (it died: ended)"."""
    out = tmp_path / "run"
    run = Launch(out, ["--n", "3", "--T", "100000", *_short_lease(tmp_path)])
    code, stdout, stderr = run.freeze("router", 5.0, timeout=60)
    assert code == 3, stdout + stderr
    assert "death:" not in stdout, stdout
    assert re.search(r"run ended early: the nodes lost this launcher \(((base|robot|target)/\d first|none had "
                     r"exited within 2 s)\): its liveliness token vanished at the router after epoch \d+",
                     stderr), stderr
    # most or all of the 5 nodes, or none (one whose session came back before it looked stays, and is
    # stopped: Deaths.token_verdict); each one that exited is named on one line, not as a death
    if "none had exited" not in stderr:
        assert re.search(r"after they lost this launcher, [1-5] node processes exited because it was gone",
                         stdout), stdout
    with sqlite3.connect(out / "run.sqlite") as c:
        assert _deaths(c) == {}


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_no_spawn_nodes_started_with_another_scenario_fail_the_run_at_start_up(tmp_path):
    """Nodes started by hand from a realtime scenario of 60 epochs, the launcher from a lockstep
    one of 80: it used to record the realtime run as lockstep (no rounds, no fates) and end with
    "only 60 of 80 epochs recorded"; each node reports the scenario it runs (its digest), and the
    launcher refuses to start the run, naming them."""
    from common.transport.cli import ZenohOptions
    from orchestration.preflight import free_port
    from orchestration.processes import node_argv

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "run"

    def resolved(*flags: str) -> Path:
        path = tmp_path / f"scenario{len(flags)}.json"
        path.write_text(subprocess.run([sys.executable, "-m", "orchestration.resolve", "--n", "5", *flags], cwd=ROOT,
                                       capture_output=True, text=True, check=True).stdout)
        return path

    nodes_sj, launcher_sj = resolved("--mode", "realtime", "--T", "60"), resolved("--T", "80")
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    names = ["target/0", "base/0", *(f"robot/{i}" for i in range(5))]

    def start(name: str, argv: list[str]) -> None:
        logs.append(open(tmp_path / f"{name.replace('/', '_')}.log", "wb"))
        procs[name] = subprocess.Popen(argv, cwd=ROOT, stdout=logs[-1], stderr=subprocess.STDOUT,
                                       start_new_session=True)

    try:
        start("router", [sys.executable, "-m", "orchestration.router", "--listen", endpoint])
        # the router listens and every node is up before the launcher starts: it names the nodes
        # that report another scenario within 2 s of the first such report, so they must all be
        # there to see its token at once (on a busy host, nodes started with it could come later)
        with _watcher(endpoint) as watcher:
            for name in names:
                start(name, node_argv(name, nodes_sj, ZenohOptions(connect=(endpoint,), open_timeout=30),
                                      sys.executable, "WARNING"))
            _wait_for_tokens(watcher, names, procs)
        res = subprocess.run([sys.executable, "run_cluster.py", "--scenario-json", str(launcher_sj), "--connect",
                              endpoint, "--no-spawn", "--out", str(out), "--quiet"], cwd=ROOT, capture_output=True,
                             text=True, timeout=100)
        assert res.returncode == 1, res.stdout + res.stderr
        assert "Traceback" not in res.stderr
        # every one named: the launcher waits for all their reports (2 s at most after the first)
        assert ("base/0, robot/0, robot/1, robot/2, robot/3, robot/4, target/0 run another scenario than this "
                "launcher's: start every node with the launcher's --scenario-json") in res.stderr, res.stderr
        with sqlite3.connect(out / "run.sqlite") as c:
            assert c.execute("SELECT COUNT(*) FROM truth").fetchone()[0] == 0  # no epoch ran
    finally:
        _kill_all(procs.values(), logs)


@pytest.mark.zenoh
@pytest.mark.timeout(120)
@pytest.mark.parametrize("router_up", [True, False], ids=["router-up", "no-router-yet"])
def test_a_node_whose_starter_died_before_it_saw_a_launcher_exits(tmp_path, router_up):
    """A launcher SIGKILLed during start-up leaves nodes that never saw its token: with
    --parent-pid (which the launcher passes) they exit instead of waiting for ever, whether they
    had reached their router (the shell's loop notices) or were still waiting for it (the
    session's retries notice), with one wording."""
    from orchestration.preflight import free_port

    port = free_port()
    sc = tmp_path / "scenario.json"
    sc.write_text(json.dumps(config.load("paper").to_dict()))
    router = subprocess.Popen([sys.executable, "-m", "orchestration.router", "--listen", f"tcp/127.0.0.1:{port}"],
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True) if router_up else None
    try:
        starter = subprocess.run(
            [sys.executable, "-c",
             "import os, subprocess, sys; p = subprocess.Popen(sys.argv[1:] + [str(os.getpid())]); "
             "print(p.pid, os.getpid())",
             sys.executable, "-m", "robot_agent", "--id", "0", "--scenario-json", str(sc),
             "--connect", f"tcp/127.0.0.1:{port}", "--parent-pid"],
            cwd=ROOT, capture_output=True, text=True, timeout=30)
        pid, starter_pid = map(int, starter.stdout.split())  # the starter has exited: the robot is an orphan
        end = time.monotonic() + 30
        while time.monotonic() < end:
            if process_state(pid) == "not running":  # gone, or a zombie nobody reaps (its new parent may not)
                break
            time.sleep(0.1)
        else:
            os.kill(pid, signal.SIGKILL)
            pytest.fail("the orphaned robot did not exit")
        # (run() returned once the robot closed the pipes it inherited, i.e. when it exited); one
        # wording whether the robot noticed before or after it reached the router
        assert f"the process that started it (pid {starter_pid}) is gone" in starter.stderr, starter.stderr
        if not router_up:  # (with a router up, either path may notice first: a slow router start)
            assert "stopped waiting for the router" in starter.stderr, starter.stderr
    finally:
        if router is not None:
            router.terminate()
            router.wait(10)


def _fault_cli(out: Path, *fault: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orchestration.faults", "--run", str(out), "--timeout", "20", *fault],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_fault_commands_from_another_shell_in_quick_succession_are_each_applied_once(tmp_path):
    """``python -m orchestration.faults`` as an operator uses it, against a running lockstep
    cluster: a partition, then at once a heal, a link fault and a deterioration, each its own process
    started as the previous one returned. Each is answered and applied exactly once. (A request
    used to be put once, 0.3 s after the session opened: a heal right after a partition was lost,
    never applied, and the command line said "no answer" after 10 s. Now it is repeated under its
    id until answered.)"""
    out = tmp_path / "run"
    run = Launch(out, ["--n", "5", "--T", "100000", "--strategy", "none", "--seed", "2"])
    try:
        end = time.monotonic() + 60
        while last_epoch(out / "run.sqlite") < 30:
            assert run.proc.poll() is None and time.monotonic() < end, run.finish()
            time.sleep(0.05)
        # the operator's session learns of the launcher's subscriber on the requests' key (the ACL
        # lets its declaration through): without that, zenoh's write-side filtering dropped every
        # put of a request made once the session's interest had been answered
        from common.transport.cli import ZenohOptions
        from common.transport.zenoh_transport import ZenohTransport

        state = json.loads((out / "cluster.json").read_text())
        opts = ZenohOptions(connect=tuple(state["endpoints"]), config_file=state["operator_config"],
                            prefix=state["prefix"], open_timeout=5.0)
        with ZenohTransport(opts, name="probe") as probe:
            pub = probe.session.declare_publisher(Keys(state["prefix"]).fault_request)
            seen = time.monotonic() + 5.0
            while not pub.matching_status.matching and time.monotonic() < seen:
                time.sleep(0.01)
            assert pub.matching_status.matching
            pub.undeclare()
        faults = ["partition 0,1/2,3,4", "heal", "delay 0-1 2", "restore 0-1", "deteriorate 2 3.0"]
        for f in faults:
            res = _fault_cli(out, *f.split())
            assert res.returncode == 0, (f, res.stdout, res.stderr)
            answer = json.loads(res.stdout)
            assert answer["ok"] and answer["spec"] == f
        # answered and not applied: its own exit code (it was 1, as for no answer, after which a
        # script would ask again)
        res = _fault_cli(out, "cont", "robot", "1")
        assert res.returncode == 3 and not json.loads(res.stdout)["ok"], (res.stdout, res.stderr)
        os.killpg(run.proc.pid, signal.SIGINT)  # the operator ends the run
        run.finish()
        with run.db() as c:
            records = json.loads(c.execute("SELECT value FROM meta WHERE key = 'faults'").fetchone()[0])
        applied = [r["fault"] for r in records]
        assert applied == faults  # each once, in order
    finally:
        if run.proc.poll() is None:
            os.killpg(run.proc.pid, signal.SIGKILL)
            run.proc.wait()


def test_the_launcher_applies_a_repeated_request_once_and_answers_every_repeat():
    """The command line repeats a request under one id until it hears the answer: the launcher
    applies it the first time and sends the same answer for every repeat."""
    from orchestration.injector import Injector

    published, applied = [], []

    class Transport:
        def publish(self, key, msg):
            published.append((key, msg))

    class Rec:
        epoch, result = 7, {}

    keys = Keys()
    inj = Injector(config.load(), None, keys, Transport(), {}, [], set(), None, None, (), None, [])
    inj.apply = lambda fault: applied.append(fault.text) or Rec()
    for _ in range(3):
        inj.request(Control("fault", args={"spec": "heal", "id": "42-1"}))
    inj.request(Control("fault", args={"spec": "heal", "id": "42-2"}))  # another request: applied again
    inj.request(Control("fault", args={"spec": "explode", "id": "42-3"}))  # refused, and said why
    assert applied == ["heal", "heal"]
    answers = [m.args for k, m in published if k == keys.fault_log]
    assert answers[:3] == [{"spec": "heal", "ok": True, "epoch": 7, "result": {}, "id": "42-1"}] * 3
    assert answers[3]["id"] == "42-2" and answers[4]["id"] == "42-3" and not answers[4]["ok"]


def _new_deaths(connect: tuple = ()):
    """A launcher's Deaths (a real FaultMonitor of 5 robots, 100 epochs), with no process of its own."""
    from types import SimpleNamespace

    from orchestration.deaths import Deaths
    from orchestration.faults import FaultMonitor

    return Deaths(SimpleNamespace(on_death="continue", max_restarts=5, connect=connect), FaultMonitor(Keys(), 5, 100),
                  None, set(), {})


def _orphaned(name: str = "robot/1"):
    """A node process that exited with code 3 (EXIT_ORPHANED)."""
    from types import SimpleNamespace

    from orchestration.deaths import EXIT_ORPHANED

    return SimpleNamespace(name=name, proc=SimpleNamespace(returncode=EXIT_ORPHANED, pid=4242),
                           with_tail=lambda line: line)


@pytest.fixture
def deaths_clock(monkeypatch) -> list[float]:
    """orchestration.deaths' monotonic clock, at 100.0 until the test moves it (``clock[0] = t``)."""
    from orchestration import deaths as deathslib

    clock = [100.0]
    monkeypatch.setattr(deathslib.time, "monotonic", lambda: clock[0])
    return clock


def _sweep_one_exit_3(paused: bool, token_lost: bool = False) -> tuple:
    """A Deaths of a launcher (a real FaultMonitor), one robot process that exited with code 3."""
    deaths = _new_deaths()
    if paused:
        deaths.paused(14.0, 30)
    if token_lost:
        deaths.token_lost(31)
    return deaths, deaths.sweep([_orphaned()], time.monotonic(), None)


def test_a_code_3_exit_without_a_pause_of_the_launcher_is_a_death_not_the_launchers_doing():
    """A robot frozen past its lease (a stop fault, SIGSTOP from outside) exits with code 3 as it
    thaws, finding the launcher's token gone: a death like any other, and the run goes on. Only
    after the launcher's own loop stood still (suspended) are such exits its doing."""
    deaths, reason = _sweep_one_exit_3(paused=False)
    assert reason is None and [d.node for d in deaths.records] == ["robot/1"] and deaths.orphans == []
    deaths, reason = _sweep_one_exit_3(paused=True)
    assert deaths.records == [] and deaths.orphans == ["robot/1"]
    assert reason.startswith("the nodes lost this launcher (robot/1 first): it did not run for 14 s after epoch 30")


def test_code_3_exits_after_the_launchers_own_token_vanished_are_not_deaths():
    """The router frozen past the lease (SIGSTOP from outside) drops every session as it thaws,
    the launcher's too, though the launcher itself ran: its own token vanishing is the evidence
    that the nodes' code-3 exits are its loss, not deaths (Deaths.token_lost)."""
    deaths, reason = _sweep_one_exit_3(paused=False, token_lost=True)
    assert deaths.records == [] and deaths.orphans == ["robot/1"]
    assert reason.startswith("the nodes lost this launcher (robot/1 first): its liveliness token vanished at the "
                             "router after epoch 31")
    deaths, reason = _sweep_one_exit_3(paused=True, token_lost=True)  # suspended: the pause is the reason
    assert reason.startswith("the nodes lost this launcher (robot/1 first): it did not run for 14 s")


def test_the_launcher_ends_the_run_itself_when_its_token_vanished_and_no_node_exited(deaths_clock):
    """Whether a node exits once the router dropped every session is a race: one whose session
    came back, the launcher's token with it, before its loop looked stays. On CI every node once
    stayed and the run went on (T = 100000) until the test gave up, where the README says the
    launcher ends it: it does so itself TOKEN_GRACE after its token vanished, exits or not."""
    from orchestration import deaths as deathslib

    calm = _new_deaths()
    assert calm.token_verdict(1e9) is None  # no token lost: the run goes on, however long
    d = _new_deaths()
    d.token_lost(31)
    assert d.token_verdict(100.0 + deathslib.TOKEN_GRACE - 0.01) is None  # the nodes' exits come first
    reason = d.token_verdict(100.0 + deathslib.TOKEN_GRACE)
    assert reason == ("the nodes lost this launcher (none had exited within 2 s): its liveliness token vanished at "
                      "the router after epoch 31, though this launcher ran (its router frozen longer than the "
                      "session lease?)")
    assert d.launcher_lost and d.records == [] and d.token_verdict(1e9) is None  # given once
    # a code-3 exit within the grace ends the run by the sweep, naming the node; no second reason
    d = _new_deaths()
    d.token_lost(31)
    reason = d.sweep([_orphaned()], 100.5, None)
    assert reason.startswith("the nodes lost this launcher (robot/1 first): its liveliness")
    assert d.token_verdict(1e9) is None and d.orphans == ["robot/1"]
    gone_router = _new_deaths()  # the router's death is the reason: the token's loss is its doing
    gone_router.token_lost(31)
    gone_router.router_died = True
    assert gone_router.token_verdict(1e9) is None


def test_a_token_lost_long_after_a_pause_of_the_launcher_is_not_blamed_on_the_pause(deaths_clock):
    """A pause of 6 s (past SUSPENDED_GAP, within zenoh's 10 s lease: the session survives it) at
    epoch 10, then a router frozen past the lease at epoch 400: the reason used to say the
    launcher "did not run for 6 s after epoch 10". The pause counts only if it ended near the
    token's loss, as when the launcher itself was suspended past the lease."""
    clock = deaths_clock
    early = _new_deaths()
    early.paused(6.0, 10)
    clock[0] = 160.0
    early.token_lost(400)
    assert early.token_verdict(165.0).startswith("the nodes lost this launcher (none had exited within 2 s): its "
                                                 "liveliness token vanished at the router after epoch 400")
    suspended = _new_deaths()
    suspended.paused(2.5 + 5.0, 10)  # a shorter pause long before, then the one that lost the session
    clock[0] = 300.0
    suspended.paused(14.0, 250)
    clock[0] = 300.1
    suspended.token_lost(250)
    assert suspended.token_verdict(303.0).startswith("the nodes lost this launcher (none had exited within 2 s): it "
                                                     "did not run for 14 s after epoch 250")
    no_token = _new_deaths()  # code-3 exits after a pause, the token's loss not seen: the longest pause
    no_token.paused(9.0, 10)
    no_token.paused(6.0, 50)
    assert no_token.sweep([_orphaned()], 400.0, None).startswith("the nodes lost this launcher (robot/1 first): it did "
                                                          "not run for 9 s after epoch 10")


def test_the_nodes_own_exits_are_awaited_from_the_loss_not_from_the_verdict(deaths_clock):
    """After the team lost the router or this launcher the launcher waits ORPHAN_GRACE for the
    nodes to exit on their own. It used to count it from the end of the report phase, so a run
    whose nodes stayed (the token verdict: their sessions came back) waited 5 s more for exits
    that never come. Deaths.lost_at is the loss: the token's, the pause's end, the router's death."""
    from types import SimpleNamespace

    clock = deaths_clock
    by_token = _new_deaths()
    by_token.token_lost(31)
    clock[0] = 102.5
    assert by_token.token_verdict(102.5) and by_token.lost_at == 100.0
    by_pause = _new_deaths()
    clock[0] = 200.0
    by_pause.paused(14.0, 30)  # the launcher thawed at 200.0; the nodes' exits come to light at 203.0
    assert by_pause.sweep([_orphaned()], 203.0, None) and by_pause.lost_at == 200.0
    router = SimpleNamespace(name="router", proc=SimpleNamespace(returncode=-9, pid=77))
    by_router = _new_deaths()
    assert by_router.sweep([router], 250.0, router).startswith("the Zenoh router (pid 77) died of SIGKILL")
    assert by_router.lost_at == 250.0
    assert _new_deaths().lost_at is None


def test_nodes_started_elsewhere_that_vanish_after_a_pause_of_the_launcher_are_not_deaths():
    """--no-spawn: the launcher knows its nodes by their tokens only. Tokens that vanish after its
    own loop stood still (suspended past the lease) went with it: no deaths, one reason the run
    ends; without such a pause they are deaths (Deaths.vanished), as before."""
    calm = _new_deaths()
    assert calm.vanished(["robot/0", "base/0"], 5.0, {"robot/0": 4321}) is None and calm.orphans == []
    assert [(d.node, d.pid) for d in calm.records] == [("robot/0", 4321), ("base/0", None)]
    assert [d.describe().split(" is gone")[0] for d in calm.records] == ["robot/0 (pid 4321)",
                                                                         "base/0 (its pid never reported)"]
    paused = _new_deaths()
    paused.paused(14.0, 30)
    reason = paused.vanished(["robot/0", "base/0"], 5.0, {})
    assert reason.startswith("the nodes lost this launcher (robot/0 first): it did not run for 14 s after epoch 30")
    assert paused.records == [] and paused.orphans == ["robot/0", "base/0"] and paused.faulted == {"robot/0", "base/0"}
    assert paused.vanished(["robot/1"], 6.0, {}) is None and paused.records == []  # the run's end is given once
    gone_router = _new_deaths()
    gone_router.router_died = True
    assert gone_router.vanished(["robot/0"], 5.0, {}) is None and gone_router.records == []
    assert paused.final_notes()[-1].startswith("after they lost this launcher, 3 node processes exited")


def test_a_node_started_elsewhere_is_judged_only_a_moment_after_its_token_vanished():
    """A router SIGKILLed under a --no-spawn run: a robot's token loss came a moment before the
    launcher's own, and the robot was recorded as a death (2 runs of 3). It is judged once it has
    been gone VANISH_GRACE, by which time the launcher's own loss is known; a real death still is one,
    dated when its token went."""
    from orchestration.deaths import VANISH_GRACE

    router_gone = _new_deaths(("tcp/10.0.0.1:7447",))
    router_gone.token_gone["robot/4"] = (100.0, 150)
    assert router_gone.vanished(["robot/4"], 100.0 + 0.1 * VANISH_GRACE, {}) is None and router_gone.records == []
    router_gone.token_lost(150)
    reason = router_gone.vanished(["robot/4"], 100.0 + 1.5 * VANISH_GRACE, {})
    assert reason.startswith("the nodes lost this launcher (robot/4 first)") and router_gone.records == []
    dead = _new_deaths()
    dead.token_gone["robot/4"] = (100.0, 150)
    assert dead.vanished(["robot/4"], 100.0 + 0.1 * VANISH_GRACE, {}) is None and dead.records == []
    assert dead.vanished(["robot/4"], 100.0 + 1.5 * VANISH_GRACE, {"robot/4": 99}) is None
    assert [(d.node, d.pid, d.epoch) for d in dead.records] == [("robot/4", 99, 150)]
    at_the_end = _new_deaths()
    at_the_end.token_gone["robot/2"] = (100.0, 90)
    at_the_end.vanished(["robot/2"], 100.01, {}, final=True)  # the run's end: no later call to wait for
    assert [d.node for d in at_the_end.records] == ["robot/2"]


def test_a_lost_token_names_a_freeze_of_the_launchers_own_router_and_more_for_one_of_yours():
    """The launcher's token vanished though it ran: with its own router (whose death is found
    first) only a freeze is left to suspect; with --connect, the user's router may also have died."""
    def reason(connect: tuple) -> str:
        d = _new_deaths(connect)
        d.token_lost(40)
        return d.vanished(["robot/0"], 5.0, {})

    own, theirs = reason(()), reason(("tcp/10.0.0.1:7447",))
    assert own.endswith("after epoch 40, though this launcher ran (its router frozen longer than the session lease?)")
    assert "a router of yours that died" in theirs and "a router of yours" not in own


def test_a_second_interrupt_is_not_a_second_failure_and_the_first_is_never_swallowed():
    """The launcher's first SIGINT/SIGTERM aborts the run through its normal path; one that comes
    while it stops (a second Ctrl-C, a `timeout` forwarding its signal) used to raise again, so
    'interrupted by signal SIGINT' stood twice in the run's failures. Since the second is ignored,
    the first must never be caught by an `except Exception` on its way (a junk burst's, a
    transport handler's): it would have left the run going with Ctrl-C ignored to its end."""
    from orchestration.processes import Interrupted, on_signals, restore_signals

    previous = on_signals()
    try:
        with pytest.raises(Interrupted) as first:
            try:  # as in a junk burst or a transport's handler: the interrupt is not swallowed
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1)  # the handler runs at once; never reached
            except Exception:
                pytest.fail("the interrupt was taken for an ordinary error")
        assert first.value.reasons == ["interrupted by signal SIGINT"]
        os.kill(os.getpid(), signal.SIGTERM)  # ignored now: nothing raised
        os.kill(os.getpid(), signal.SIGINT)
    finally:
        restore_signals(previous)
    assert signal.getsignal(signal.SIGINT) is previous[signal.SIGINT]
