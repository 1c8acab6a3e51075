"""What ``run_cluster.py`` leaves and prints, as a user runs it: a reader of its output that goes
early (``| head -1``) loses none of the run's files; a reused ``--out`` never mixes two runs; the
summary's ratios are printed with their digits."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestration.processes import NodeProcess, spawn, stop_all
from orchestration.rundb import open_existing
from orchestration.summary import summarize
from tests.cluster_runs import leftover_nodes

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")  # every print a write, as in a shell that sets it
ZENOH = pytest.param("zenoh", marks=[pytest.mark.zenoh, pytest.mark.slow])


def _argv(mode: str, out: Path, *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "run_cluster.py"), "--quiet", "--T", "30", "--out", str(out),
            *(["--in-memory"] if mode == "memory" else []), *extra]


def _run(argv: list[str], timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(argv, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)


def _assert_summary_complete(out: Path, mode: str) -> None:
    """summary.json is there, whole, and says what the run database says."""
    record = json.loads((out / "summary.json").read_text())
    db = open_existing(out / "run.sqlite")
    try:
        expected = summarize(db).as_dict()
    finally:
        db.close()
    if mode == "zenoh":
        assert record.pop("deaths") == [] and record.pop("ended_early") is None
        assert record.pop("faults_not_applied") == [] and record.pop("failures") == []
    assert record["epochs"] == 30
    assert json.dumps(record, sort_keys=True) == json.dumps(expected, sort_keys=True)


# --- 1. a reader that goes early ------------------------------------------------------------------
@pytest.mark.timeout(180)
@pytest.mark.parametrize("mode", ["memory", ZENOH])
@pytest.mark.parametrize("reader", ["after one line", "before anything"])
def test_a_reader_that_goes_early_loses_nothing(tmp_path, mode, reader):
    """``run_cluster.py | head -1``: the run's files are all written, the exit code is the run's
    own (0), and nothing complains about the closed pipe."""
    out = tmp_path / "run"
    if reader == "after one line":  # head -1: reads a line, closes
        proc = subprocess.Popen(_argv(mode, out), cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        first = proc.stdout.readline()
        proc.stdout.close()
        assert first.startswith(b"engine: "), first
    else:  # a reader gone before the run prints anything: every write to stdout fails (EPIPE)
        r, w = os.pipe()
        os.close(r)
        proc = subprocess.Popen(_argv(mode, out), cwd=ROOT, env=ENV, stdout=w, stderr=subprocess.PIPE)
        os.close(w)
    try:
        stderr = proc.stderr.read().decode()
        rc = proc.wait(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0, stderr
    assert "Traceback" not in stderr and "Broken pipe" not in stderr and "BrokenPipeError" not in stderr, stderr
    assert stderr.strip() == "", stderr
    _assert_summary_complete(out, mode)
    assert leftover_nodes(str(tmp_path)) == []


# --- 3. a reused --out ----------------------------------------------------------------------------
def test_a_folder_that_holds_a_run_is_refused_and_left_as_it_was(tmp_path):
    out = tmp_path / "run"
    first = _run(_argv("memory", out))
    assert first.returncode == 0, first.stderr
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    for mode in ("memory", "zenoh"):
        again = _run(_argv(mode, out))
        assert again.returncode == 2, again.stderr
        lines = again.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in again.stderr, again.stderr
        assert lines[0].startswith("bad option: --out: ") and "already holds a run" in lines[0], lines[0]
        assert "--overwrite" in lines[0]
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert not (out / "logs").exists()  # the Zenoh attempt started nothing


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_overwrite_replaces_the_earlier_run_and_keeps_other_files(tmp_path):
    """--overwrite: the earlier run's files are gone (no log appended to, no restart log left),
    a file the launcher never writes stays."""
    out = tmp_path / "run"
    first = _run(_argv("zenoh", out, "--fault", "at=10 restart robot 3"))
    assert first.returncode == 0, first.stdout + first.stderr
    first_base = (out / "logs" / "base_0.log").read_text()
    assert "robot 3" in first_base  # the base station logged the restart (WARNING)
    assert (out / "logs" / "robot_3.restart1.log").exists()
    (out / "notes.txt").write_text("mine")
    (out / "logs" / "notes.txt").write_text("mine too")
    second = _run(_argv("zenoh", out, "--overwrite", "--seed", "1"))
    assert second.returncode == 0, second.stdout + second.stderr
    assert "Traceback" not in second.stderr
    assert not (out / "logs" / "robot_3.restart1.log").exists()
    assert first_base not in (out / "logs" / "base_0.log").read_text()
    assert (out / "notes.txt").read_text() == "mine" and (out / "logs" / "notes.txt").read_text() == "mine too"
    assert json.loads((out / "scenario.json").read_text())["run"]["seed"] == 1
    _assert_summary_complete(out, "zenoh")
    db = open_existing(out / "run.sqlite")
    try:
        assert db.deaths() == [] and json.loads(db.meta()["scenario"])["run"]["seed"] == 1
    finally:
        db.close()


def test_overwrite_in_memory_removes_what_the_zenoh_run_left(tmp_path):
    """A Zenoh run's files that an in-memory run does not write (logs, cluster.json) go too: the
    folder then holds one run only; an input inside it (--scenario-json) is kept."""
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    for name in ("run.sqlite", "summary.json", "cluster.json", "viewer.json", "logs/base_0.log",
                 "logs/robot_3.restart1.log", "logs/router.log", "zenoh/passwords.txt"):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text("from an earlier run")
    from common.scenario import config

    (out / "scenario.json").write_text(json.dumps(config.load("paper-n5", {"time": {"T": 30}}).to_dict()))
    res = _run([sys.executable, str(ROOT / "run_cluster.py"), "--quiet", "--in-memory", "--overwrite",
                "--scenario-json", str(out / "scenario.json"), "--out", str(out)])
    assert res.returncode == 0, res.stderr
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    assert left == ["run.sqlite", "scenario.json", "summary.json"], left
    _assert_summary_complete(out, "memory")


def test_runs_started_in_the_same_second_get_their_own_folders(tmp_path, monkeypatch, capsys):
    """The default runs/<time>: a second run in the same second gets runs/<time>-2, not the first's."""
    import run_cluster

    monkeypatch.chdir(tmp_path)
    real = time.strftime
    stamp = "%Y%m%d-%H%M%S"
    monkeypatch.setattr(time, "strftime", lambda fmt, *a: "20270101-120000" if fmt == stamp else real(fmt, *a))
    for _ in range(3):
        assert run_cluster.main(["--in-memory", "--T", "10", "--quiet"]) == 0
    capsys.readouterr()
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert folders == ["20270101-120000", "20270101-120000-2", "20270101-120000-3"]
    for f in folders:
        assert json.loads((tmp_path / "runs" / f / "summary.json").read_text())["epochs"] == 10


# --- 4. the summary's ratios ----------------------------------------------------------------------
def test_the_ratio_to_centralized_is_printed_with_its_digits(tmp_path):
    res = _run(_argv("memory", tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    ratio = json.loads((tmp_path / "run" / "summary.json").read_text())["ratio_to_centralized"]
    printed = re.search(r"team / centralized: ([0-9.]+)x", res.stdout).group(1)
    assert printed == f"{ratio:.3f}"
    db = open_existing(tmp_path / "run" / "run.sqlite")
    try:
        summary = summarize(db)
    finally:
        db.close()
    near = dataclasses.replace(summary, ratio_to_centralized=1.004)
    assert "team / centralized: 1.004x" in near.format()
    assert near.as_dict()["ratio_to_centralized"] == 1.004  # the record's number is untouched


def test_the_summary_command_prints_a_past_runs_summary_as_the_run_did(tmp_path, capsys):
    """``python -m orchestration.summary RUN``: a run folder or its run.sqlite; the lines the
    launcher printed at the end of the run; a missing file or not a run database: one line, 2."""
    import sqlite3

    from orchestration import summary

    res = _run(_argv("memory", tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    for given in (tmp_path / "run", tmp_path / "run" / "run.sqlite"):
        shown = _run([sys.executable, "-m", "orchestration.summary", str(given)], timeout=60)
        assert shown.returncode == 0 and shown.stderr == "", shown.stderr
        assert shown.stdout.startswith("epochs: 30") and shown.stdout in res.stdout, (shown.stdout, res.stdout)
    # a reader that has gone before a line came (| head): no traceback, exit code 0
    gone = subprocess.Popen([sys.executable, "-m", "orchestration.summary", str(tmp_path / "run")], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    gone.stdout.close()
    assert gone.wait(timeout=60) == 0
    err = gone.stderr.read().decode()
    gone.stderr.close()
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database, " * 100)
    (tmp_path / "empty.sqlite").write_bytes(b"")
    sqlite3.connect(tmp_path / "other.sqlite").execute("CREATE TABLE x (a)").connection.commit()
    (tmp_path / "nothing").mkdir()
    for bad in ("missing.sqlite", "nothing", "junk.sqlite", "empty.sqlite", "other.sqlite"):
        assert summary.main([str(tmp_path / bad)]) == 2, bad
        out, err = capsys.readouterr()
        assert out == "" and err.startswith("summary: ") and err.count("\n") == 1 and "Traceback" not in err, err


def test_a_run_cut_short_as_it_wrote_on_a_read_only_file_system_is_named_so(tmp_path, capsys, monkeypatch):
    """A run database with a hot journal (its writer killed in a transaction, as a SIGKILL of the
    launcher between the recorder's commits) where SQLite cannot roll it back (a read-only file
    system, emulated by opening it read-only): summary, fates and viewer view say so and what to
    do, on one line, exit code 2. They said 'not a run database this version can read (attempt
    to write a readonly database)'."""
    import sqlite3

    from common.scenario import config
    from orchestration import fates, rundb, summary
    from orchestration.engine import run_in_memory

    db = tmp_path / "run.sqlite"
    run_in_memory(config.load("paper-n5", {"time": {"T": 20}}), db_path=db, sign=False).db.close()
    killed = subprocess.run([sys.executable, "-c", (
        "import os, signal, sqlite3\n"
        f"c = sqlite3.connect({str(db)!r})\n"
        "c.execute('PRAGMA cache_size = 1')\n"  # the changed pages go to the file before the commit
        "c.execute('BEGIN')\n"
        "c.execute('DELETE FROM estimates WHERE k > 2')\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n")], timeout=60)
    assert killed.returncode == -signal.SIGKILL and (tmp_path / "run.sqlite-journal").is_file()
    connect = sqlite3.connect
    monkeypatch.setattr(rundb.sqlite3, "connect", lambda path, *a, **kw: connect(
        f"file:{path}?mode=ro", uri=True) if str(path) != ":memory:" else connect(path, *a, **kw))
    mains = [summary.main, fates.main]
    if importlib.util.find_spec("rerun") is not None:
        from orchestration.viewer.__main__ import main as viewer

        mains.append(lambda argv: viewer(["view", *argv]))
    for main in mains:
        assert main([str(tmp_path)]) == 2
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert "run.sqlite-journal must be rolled back" in err and "copy the run folder" in err, err
    monkeypatch.undo()  # where it can be written, the journal is rolled back: the run as it was committed
    assert summary.main([str(tmp_path)]) == 0 and capsys.readouterr().out.startswith("epochs: 20 ")


def test_a_run_database_another_process_holds_locked_is_named_so(tmp_path, capsys, monkeypatch):
    """A run database locked by another process past SQLite's wait (a sqlite3 shell with a
    transaction open): summary, fates and viewer view say it is locked, one line, exit code 2.
    They said 'not a run database this version can read (database is locked)'."""
    import sqlite3

    from common.scenario import config
    from orchestration import fates, rundb, summary
    from orchestration.engine import run_in_memory

    db = tmp_path / "run.sqlite"
    run_in_memory(config.load("paper-n5", {"time": {"T": 3}}), db_path=db, sign=False).db.close()
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    connect = sqlite3.connect
    monkeypatch.setattr(rundb.sqlite3, "connect", lambda path, *a, **kw: connect(path, timeout=0.05))  # not 5 s
    mains = [summary.main, fates.main]
    if importlib.util.find_spec("rerun") is not None:
        from orchestration.viewer.__main__ import main as viewer

        mains.append(lambda argv: viewer(["view", *argv]))
    try:
        for main in mains:
            assert main([str(db)]) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "a run database that another process holds locked" in err, err
    finally:
        holder.close()
    monkeypatch.undo()
    assert summary.main([str(db)]) == 0 and capsys.readouterr().out.startswith("epochs: 3 ")


def test_a_recorded_scenario_that_is_not_a_table_is_no_traceback(tmp_path, capsys):
    """A meta table whose scenario is JSON but not a table (another program's database): summary
    prints what it can (it needs no scenario; exit 0), viewer view refuses it on one line (exit 2),
    as it does a NULL where a number is. Each ended in a traceback (AttributeError: 'list' object
    has no attribute 'get'; TypeError: float() argument must be ... not 'NoneType')."""
    import sqlite3

    from common.scenario import config
    from orchestration import summary
    from orchestration.engine import run_in_memory

    db = tmp_path / "run.sqlite"
    run_in_memory(config.load("paper-n5", {"time": {"T": 3}}), db_path=db, sign=False).db.close()
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE meta SET value = '[1, 2]' WHERE key = 'scenario'")
    conn.close()
    assert summary.main([str(db)]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("epochs: 3 ") and err == "", err
    if importlib.util.find_spec("rerun") is not None:
        from orchestration.viewer.__main__ import main as viewer

        assert viewer(["view", str(db)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "scenario: must be a table" in err, err
        assert not (tmp_path / "run.rrd").exists()
        with sqlite3.connect(db) as conn:  # a good scenario, a NULL where a number is (TypeError: a traceback)
            conn.execute("UPDATE meta SET value = ? WHERE key = 'scenario'",
                         (json.dumps(config.load("paper-n5", {"time": {"T": 3}}).to_dict()),))
            conn.execute("UPDATE estimates SET trace_R = NULL WHERE k = 1")
        conn.close()
        assert viewer(["view", str(db)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "not a run database this version can read" in err, err


def _earlier_run(out: Path) -> dict[str, bytes]:
    out.mkdir()
    (out / "run.sqlite").write_bytes(b"an earlier run's database")
    (out / "summary.json").write_text("{}")
    return {p.name: p.read_bytes() for p in out.iterdir()}


def test_overwrite_with_a_bad_option_removes_nothing(tmp_path):
    """--overwrite removes the earlier run only once every other option is good: a typo in a
    fault line or a link spec (checked for the in-memory engine too) leaves the folder as it was
    and makes no database."""
    out = tmp_path / "run"
    before = _earlier_run(out)
    for mode, extra in (("zenoh", ["--fault", "explode everything"]), ("zenoh", ["--link", "0-9=5"]),
                        ("memory", ["--link", "0-9=5"]), ("memory", ["--link", "0-1=x"])):
        res = _run(_argv(mode, out, "--overwrite", *extra))
        flag = extra[0]
        assert res.returncode == 2 and f"bad option: {flag}:" in res.stderr and "Traceback" not in res.stderr, res
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_folder_whose_run_is_still_going_is_refused_even_with_overwrite(tmp_path):
    """The run in --out is still going (its cluster.json names a launcher that runs): refused,
    --overwrite or not, and nothing of it is touched (its database is being written)."""
    out = tmp_path / "run"
    _earlier_run(out)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / "cluster.json").write_text(json.dumps({"launcher_pid": live.pid}))
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        for extra in ([], ["--overwrite"]):
            res = _run(_argv("memory", out, *extra))
            assert res.returncode == 2 and f"pid {live.pid}" in res.stderr and "still going" in res.stderr, res
            assert {p.name: p.read_bytes() for p in out.iterdir()} == before
        # the same pid, but a process started at another time than the launcher: a pid reused after
        # the run, whose folder --overwrite replaces
        from orchestration.processes import start_time

        reused = out.parent / "reused"
        _earlier_run(reused)
        (reused / "cluster.json").write_text(json.dumps({"launcher_pid": live.pid,
                                                         "launcher_start": start_time(live.pid) - 1}))
        res = _run(_argv("memory", reused, "--overwrite"))
        assert res.returncode == 0 and not (reused / "cluster.json").exists(), res.stderr
    finally:
        live.kill()
        live.wait()
    res = _run(_argv("memory", out, "--overwrite"))  # its launcher has gone: the run is over, replaced
    assert res.returncode == 0 and not (out / "cluster.json").exists(), res.stderr


def test_overwrite_leaves_a_folder_named_like_a_run_file_and_one_that_holds_an_input(tmp_path):
    """--overwrite removes files of a run, not folders that happen to bear such a name, nor the
    credentials folder when this run's --scenario file lives in it."""
    out = tmp_path / "run"
    _earlier_run(out)
    (out / "viewer.json").mkdir()
    (out / "viewer.json" / "mine.txt").write_text("not a run's")
    (out / "zenoh").mkdir()
    (out / "zenoh" / "old.json5").write_text("{}")
    scenario = out / "zenoh" / "mine.toml"
    scenario.write_text('preset = "paper-n5"\n')
    res = _run(_argv("memory", out, "--overwrite", "--scenario", str(scenario)))
    assert res.returncode == 0, res.stderr
    assert (out / "viewer.json" / "mine.txt").read_text() == "not a run's"
    assert scenario.exists() and (out / "zenoh" / "old.json5").exists()
    assert json.loads((out / "summary.json").read_text())["epochs"] == 30


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_zenoh_run_keeps_an_input_it_was_given_in_the_credentials_folder(tmp_path):
    """A node config copied into <out>/zenoh (the README's way across machines) and given with
    --zenoh-config is this run's input: --overwrite leaves it, and so does the end of the run,
    which removes the credentials and signing key the run made there and nothing else."""
    out = tmp_path / "run"
    (out / "zenoh").mkdir(parents=True)
    mine = out / "zenoh" / "mine.json5"
    mine.write_text("{}\n")
    res = _run(_argv("zenoh", out, "--overwrite", "--no-auth", "--zenoh-config", str(mine)))
    assert res.returncode == 0, res.stderr
    assert mine.read_text() == "{}\n"
    assert sorted(p.name for p in (out / "zenoh").iterdir()) == ["mine.json5"]  # the run's own files are gone
    (out / "zenoh" / "plan-signing.key").write_text("an earlier run's key")  # overwritten by the next run
    res = _run(_argv("zenoh", out, "--overwrite", "--no-auth", "--zenoh-config", str(mine)))
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (out / "zenoh").iterdir()) == ["mine.json5"]  # an old key, rewritten, goes too
    assert leftover_nodes(str(out)) == []


# --- 5. started from another folder -------------------------------------------------------------
@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_zenoh_run_started_outside_the_repository_takes_its_paths_from_there(tmp_path):
    """The node processes run in the repository; the paths a user gives are relative to the folder
    they run run_cluster.py in: the default runs/<time>, a relative --out, --scenario FILE,
    --scenario-json and --zenoh-config (with --no-auth) all work from there."""
    here = tmp_path / "elsewhere"
    here.mkdir()
    (here / "mine.toml").write_text('preset = "paper"\n[time]\nT = 20\n')
    (here / "mine.json5").write_text("{}\n")
    script = [sys.executable, str(ROOT / "run_cluster.py"), "--quiet"]

    def run(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run([*script, *argv], cwd=here, env=ENV, capture_output=True, text=True, timeout=120)

    res = run("--scenario", "mine.toml")  # the default folder: runs/<time> under the working directory
    assert res.returncode == 0, res.stdout + res.stderr
    (first,) = (here / "runs").iterdir()
    assert {"run.sqlite", "summary.json", "scenario.json"} <= {p.name for p in first.iterdir()}
    assert json.loads((first / "summary.json").read_text())["epochs"] == 20
    assert "epochs/s" in res.stdout and "nan" not in res.stdout

    scenario_json = str((first / "scenario.json").relative_to(here))
    res = run("--scenario-json", scenario_json, "--out", "again", "--no-auth", "--zenoh-config", "mine.json5")
    assert res.returncode == 0, res.stdout + res.stderr
    out = here / "again"
    assert json.loads((out / "summary.json").read_text())["epochs"] == 20
    assert (out / "logs" / "robot_0.log").exists() and (out / "logs" / "router.log").exists()
    state = json.loads((out / "cluster.json").read_text())  # read by the fault command line, from anywhere
    assert state["operator_config"] == str(here / "mine.json5")
    assert all(Path(a).is_absolute() for p in state["processes"].values() for a in p["argv"]
               if a.endswith((".json", ".json5")))
    assert not (ROOT / "again").exists() and leftover_nodes(str(here)) == []


# --- 6. the failure report ------------------------------------------------------------------------
def _started(tmp_path: Path, name: str, code: str) -> NodeProcess:
    p = NodeProcess(name, [sys.executable, "-c", code], tmp_path / f"{name.replace('/', '_')}.log")
    spawn(p)
    return p


def test_a_failing_run_reports_its_cause_not_the_nodes_it_stopped_because_of_it(tmp_path):
    """Nodes still starting when the run fails die of the launcher's SIGTERM: one line after the
    cause names them, with no empty line; a node that failed on its own is still reported."""
    sleeper = "import time; time.sleep(60)"  # no SIGTERM handler: a node still importing
    procs = [_started(tmp_path, f"robot/{i}", sleeper) for i in range(3)]
    procs.append(_started(tmp_path, "base/0", "print('base: bad configuration: x', flush=True); print(); "
                                              "raise SystemExit(2)"))
    procs[-1].proc.wait()
    failures = ["the router did not listen on tcp/127.0.0.1:1: it exited"]
    stop_all(procs, failures)
    assert failures == ["the router did not listen on tcp/127.0.0.1:1: it exited",
                        "base/0 exited with code 2:\nbase: bad configuration: x",
                        "stopped because of the above before they could exit cleanly (SIGTERM): "
                        "robot/0, robot/1, robot/2"]


def test_a_node_sigterm_kills_in_a_run_that_went_well_is_a_failure_without_an_empty_line(tmp_path):
    failures: list[str] = []
    stop_all([_started(tmp_path, "robot/0", "import time; time.sleep(60)")], failures)
    assert failures == ["robot/0 was killed by SIGTERM instead of exiting cleanly"]


def test_a_process_sigkilled_from_outside_as_the_run_is_stopped_is_a_note_not_a_failure(tmp_path):
    """The router SIGKILLed by pid from another shell after the run's last epoch, the nodes being
    stopped: the run had recorded every epoch, yet it failed ('run FAILED: router exited with code
    -9', exit 1). What a SIGKILL the launcher did not send cuts short as the run ends is a note;
    another exit code (a crash at close) is still a failure."""
    router = _started(tmp_path, "router", "import time; time.sleep(60)")
    os.kill(router.proc.pid, signal.SIGKILL)
    router.proc.wait()
    failures: list[str] = []
    notes: list[str] = []
    stop_all([router], failures, notes)
    assert failures == [] and router.exit_code == -signal.SIGKILL
    assert notes == [f"router (pid {router.proc.pid}) was killed by SIGKILL, not by this launcher, as the run "
                     "was being stopped; what the run recorded is complete"]
    crashed = _started(tmp_path, "robot/0", "raise SystemExit(1)")
    crashed.proc.wait()
    stop_all([crashed], failures, notes)
    assert failures == ["robot/0 exited with code 1"]


def test_a_run_that_failed_before_its_first_epoch_prints_no_rate(tmp_path, monkeypatch, capsys):
    """Its one line says no epoch ran (not "0.00 s (nan epochs/s)"); the cause comes first."""
    import run_cluster
    from orchestration import cluster

    def failed(scenario, opts, on_epoch=None):
        return cluster.ClusterResult(opts.out / "run.sqlite", 0, 0.0, 1.5,
                                     failures=["the router did not listen on tcp/127.0.0.1:1: it exited"])

    monkeypatch.setattr(cluster, "run_cluster", failed)
    assert run_cluster.main(["--T", "10", "--quiet", "--no-auth", "--out", str(tmp_path / "run")]) == 1
    printed = capsys.readouterr()
    assert "no epoch ran, wall 1.5 s" in printed.out and "nan" not in printed.out and "0.00 s" not in printed.out
    assert printed.err == "run FAILED:\n  the router did not listen on tcp/127.0.0.1:1: it exited\n"


def test_a_node_that_failed_is_reported_though_a_failure_names_a_node_whose_name_starts_like_its(tmp_path):
    failures = ["robot/10 (pid 1) died of SIGKILL after epoch 3; --on-death abort"]
    p = _started(tmp_path, "robot/1", "raise SystemExit(2)")
    p.proc.wait()
    stop_all([p], failures)
    assert failures[1:] == ["robot/1 exited with code 2"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig, twice", [("SIGINT", False), ("SIGTERM", False), ("SIGTERM", True)])
def test_an_in_memory_run_interrupted_keeps_what_it_recorded_and_says_so_on_one_line(tmp_path, sig, twice):
    """Ctrl-C (or a SIGTERM from another shell) during an in-memory run: the epochs committed so
    far are kept (no journal left, the database opens), summarized, and the reason is one line
    on stderr with exit code 1, as for a cluster; it used to die of the signal with a traceback.
    Its folder says so as an interrupted cluster run's does (summary.json with the failure,
    scenario.json, the summary command). A second signal on the heels of the first is ignored
    (it killed the process as the handlers were put back, exit 143)."""
    import signal

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(ROOT / "run_cluster.py"), "--in-memory", "--quiet", "--T", "100000",
                             "--out", str(out)], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "run.sqlite").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(2.0)  # some epochs in
        proc.send_signal(getattr(signal, sig))
        if twice:
            time.sleep(0.07)
            proc.send_signal(getattr(signal, sig))
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, (proc.returncode, stderr)
    assert "Traceback" not in stdout + stderr, stderr
    assert stderr.strip().splitlines() == [f"run failed: interrupted by signal {sig}"]
    assert not (out / "run.sqlite-journal").exists()
    db = open_existing(out / "run.sqlite")
    try:
        epochs = db.conn.execute("SELECT COUNT(*) FROM truth").fetchone()[0]
        assert epochs > 0
        assert db.meta().get("complete") != "1"
    finally:
        db.conn.close()
    assert f"recorded before the stop: {epochs} epochs, " in stdout and str((out / "run.sqlite").resolve()) in stdout
    assert json.loads((out / "summary.json").read_text())["failures"] == [f"interrupted by signal {sig}"]
    assert json.loads((out / "scenario.json").read_text())["time"]["T"] == 100000
    # the summary command of that run says how it ended, not a clean 'epochs: N'
    shown = _run([sys.executable, "-m", "orchestration.summary", str(out)], timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.rstrip().endswith(f"run FAILED:\n  interrupted by signal {sig}"), shown.stdout


def test_an_in_memory_run_leaves_its_exact_scenario_and_an_absolute_database_path(tmp_path):
    """As a cluster run does: <out>/scenario.json is the scenario run, so a rerun from it gives
    the same numbers; the database path printed is absolute (it was relative to the cwd)."""
    first = _run(_argv("memory", tmp_path / "a", "--seed", "3"))
    assert first.returncode == 0, first.stderr
    again = _run([sys.executable, str(ROOT / "run_cluster.py"), "--quiet", "--in-memory", "--out", str(tmp_path / "b"),
                  "--scenario-json", str(tmp_path / "a" / "scenario.json")])
    assert again.returncode == 0, again.stderr
    a, b = (json.loads((tmp_path / x / "summary.json").read_text()) for x in "ab")
    assert a == b and a["epochs"] == 30
    assert f"run database: {(tmp_path / 'a' / 'run.sqlite').resolve()}" in first.stdout


@pytest.mark.parametrize("replaced, noted", [(0.9, True), (0.5, False), (0.02, False)])
def test_a_realtime_summary_that_replaced_most_values_says_the_team_hardly_ran_consensus(tmp_path, replaced, noted):
    """--rate-hz 1000 replaced every value and exited 0 with nothing but the numbers to tell."""
    from common.scenario import config
    from orchestration.engine import run_in_memory

    run = run_in_memory(config.load("paper-n5", {"time": {"T": 5}}))
    base = run.summary()
    run.db.close()
    realtime = dataclasses.replace(base, l_eff={0: 25}, replaced_share=replaced, overran=0, robot_epochs=25,
                                   complete_share=0.0, late_share=0.0)
    text = realtime.format()
    assert ("note: 90 % of the consensus values were replaced by the robot's own" in text) is noted
    assert "note:" not in base.format()


def test_the_summary_of_a_run_with_no_end_record_says_it_is_incomplete(tmp_path):
    """A launcher SIGKILLed mid-run leaves epochs but no end record (no engine, no failures in the
    meta): the summary command says so instead of a clean 'epochs: N'."""
    from common.scenario import config
    from orchestration.engine import run_in_memory
    from orchestration.summary import end_lines

    run = run_in_memory(config.load("paper-n5", {"time": {"T": 5}}), tmp_path / "run.sqlite")
    run.db.close()
    db = open_existing(tmp_path / "run.sqlite")
    try:
        assert end_lines(db, 5) == []  # a run that ended well
        db.conn.execute("DELETE FROM meta WHERE key = 'engine'")
        db.conn.execute("DELETE FROM estimates WHERE k >= 3")  # what a killed launcher had not written yet
        db.commit()
        epochs = summarize(db).epochs
        assert epochs == 3
        assert end_lines(db, epochs) == ["run incomplete: 3 of 5 epochs recorded, and no record of how it ended "
                                         "(its launcher was killed or interrupted, its disk filled up, or the run "
                                         "is still going)"]
    finally:
        db.conn.close()
