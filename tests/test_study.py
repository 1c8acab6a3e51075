"""The study's smoke version: every artefact is produced and the table agrees with the runs."""

import dataclasses
import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.errors import UsageError
from orchestration import study, study_runs
from orchestration.rundb import open_existing
from tests.conftest import small_tmpfs

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """The study's command line as a user runs it (short runs, two workers)."""
    return subprocess.run([sys.executable, "-m", "orchestration.study", *args], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    cfg = study.StudyConfig(sizes=(5,), sequences=2, T=40, every=15)
    assert study.main(["--out", str(out), "--sizes", "5", "--sequences", "2", "--T", "40", "--every", "15",
                       "--workers", "2", "--quiet"]) == 0
    return cfg, out


def test_every_artefact_is_produced(smoke):
    cfg, out = smoke
    assert len(list((out / "runs").glob("*.sqlite"))) == len(study_runs.jobs(cfg)) == 16
    report = (out / "report.md").read_text()
    for name in ("performance_random.png", "performance_same.png", "improvement_random.png", "improvement_same.png",
                 "trajectories.png", "formations.png"):
        assert (out / name).stat().st_size > 10_000
        assert f"({name})" in report
    assert "The paper's claims, checked" in report
    assert "max Tr(P) log" in report and "TCCG 2.369" in report  # both units, beside Table II
    assert report.count("holds here") + report.count("does not hold here") == 3


def test_table_agrees_with_the_run_databases(smoke):
    cfg, out = smoke
    table = json.loads((out / "table.json").read_text())
    for row in table["random"]:
        ratios = []
        for seq in range(cfg.sequences):
            vals = {}
            for strat in ("none", row["strategy"]):
                db = open_existing(out / "runs" / f"{study.Job(5, 'random', seq, strat).name}.sqlite")
                vals[strat] = np.nanmax(db.per_epoch("trace_P"), axis=1).mean()
                db.conn.close()
            ratios.append(vals["none"] / vals[row["strategy"]])
        assert row["trace_P"][0] == pytest.approx(np.mean(ratios), rel=1e-12)


def test_rerun_resumes_from_the_cache(smoke):
    cfg, out = smoke
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.sqlite")}
    results = study_runs.run_all(cfg, out, workers=1, progress=False)
    assert len(results) == 16
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.sqlite")} == before


def test_paired_sequences_share_schedule_and_noise(smoke):
    cfg, out = smoke
    rows = {}
    for strat in cfg.strategies:
        db = open_existing(out / "runs" / f"{study.Job(5, 'random', 0, strat).name}.sqlite")
        rows[strat] = (db.table("truth"), [(e["k"], e["robot"]) for e in db.events()])
        db.conn.close()
    assert all(v == rows["none"] for v in rows.values())


def test_a_cache_of_another_study_is_refused_not_reused(tmp_path, capsys):
    """Rerunning into the same --out with another T must not report the old runs as the new
    study's: it stops before running anything, names the field, and overwrites nothing."""
    out = tmp_path / "s"
    args = ["--out", str(out), "--sizes", "5", "--sequences", "1", "--strategies", "none", "greedy", "--every", "10",
            "--workers", "1", "--quiet"]
    assert study.main(args + ["--T", "20"]) == 0
    report = (out / "report.md").read_text()  # one sequence: means without an interval, never "± nan"
    assert "| greedy |" in report and "nan" not in report, report
    # no TCCG, no claim to check: the section says so (its heading stood alone)
    claims = report.split("## The paper's claims, checked\n\n", 1)[1].split("\n", 1)[0]
    assert claims == "Not checked: each claim compares TCCG with greedy or ACCG, and this study's strategies are " \
                     "none, greedy.", claims
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.sqlite")}
    assert len(before) == 4
    assert study.main(args + ["--T", "20"]) == 0  # the same study: resumed from the cache
    assert study.main(args + ["--T", "25"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "time.T = 20 there, 25 here" in err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.sqlite")} == before


def test_a_second_study_on_the_same_out_while_one_runs_is_refused(tmp_path, capsys):
    """Two studies on one --out at once: the second used to replace the run database the first
    was writing (a run database is recreated when opened) and rewrite its report. Now it is
    refused on one line naming --out and the holder's pid, before writing anything; the lock
    goes with the first study's process however it ends (flock), so a later study runs."""
    import fcntl

    out = tmp_path / "s"
    out.mkdir()
    args = ["--out", str(out), "--sizes", "5", "--sequences", "1", "--strategies", "none", "--T", "10",
            "--every", "5", "--workers", "1", "--quiet"]
    with open(out / study_runs.LOCK_FILE, "a+") as held:  # a study running: it holds the lock
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write(f"{os.getpid()}\n")
        held.flush()
        assert study.main(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "--out" in err and f"in use by another study (pid {os.getpid()})" in err
        assert not (out / "runs").exists() and not (out / "report.md").exists()
    assert study.main(args) == 0  # released: the study runs
    assert (out / "report.md").exists()
    # the report is written while the study still holds out (run_all's then), and only then released
    held_while_reporting = []

    def report(results):
        with pytest.raises(UsageError, match="in use by another study"):
            study_runs._lock_out(out)
        held_while_reporting.append(len(results))

    cfg = study.StudyConfig(sizes=(5,), sequences=1, strategies=("none",), T=10, every=5)
    study_runs.run_all(cfg, out, workers=1, progress=False, then=report)
    assert held_while_reporting == [2]
    study_runs._lock_out(out).close()  # free again


@pytest.mark.parametrize("content", [b"", b"SQLite format 3\0" + b"\x01" * 4000, b"not a database " * 100])
def test_a_cached_run_that_is_not_a_run_database_is_refused_on_one_line_and_kept(tmp_path, capsys, content):
    """A file in runs/ under a job's name that SQLite cannot read (truncated, empty, another file):
    one line naming it, exit code 2, before anything runs, the file left as it was. It was a
    traceback (sqlite3.DatabaseError from the cache check)."""
    out = tmp_path / "s"
    (out / "runs").mkdir(parents=True)
    bad = out / "runs" / f"{study.Job(5, 'random', 0, 'greedy').name}.sqlite"
    bad.write_bytes(content)
    code = study.main(["--out", str(out), "--sizes", "5", "--sequences", "1", "--strategies", "none", "greedy",
                       "--T", "20", "--every", "10", "--workers", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"error: --out: {bad} ") and "not a run database" in err, err
    assert bad.read_bytes() == content
    assert sorted(p.name for p in (out / "runs").iterdir()) == [bad.name]  # nothing ran


@pytest.mark.parametrize("where, said", [("runs", "is not a directory: the study keeps its runs there"),
                                         ("runs/n5-random-s00-greedy.sqlite", "is a directory, not a run database")])
def test_a_path_of_the_wrong_kind_in_out_is_refused_on_one_line_before_anything_runs(tmp_path, capsys, where, said):
    """--out holding a file named runs (where the cache goes), or a directory under a job's
    database name: one line naming it, exit code 2, nothing run, the path left as it was. They
    were tracebacks (mkdir's FileExistsError; sqlite3's "unable to open database file")."""
    out = tmp_path / "s"
    bad = out / where
    if where == "runs":
        out.mkdir()
        bad.write_text("mine")
    else:
        bad.mkdir(parents=True)
    code = study.main(["--out", str(out), "--sizes", "5", "--sequences", "1", "--strategies", "none", "greedy",
                       "--T", "20", "--every", "10", "--workers", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"error: --out: {bad} {said}"), err
    assert (bad.read_text() == "mine") if where == "runs" else (list(bad.iterdir()) == [])
    assert [p.name for p in out.rglob("*") if p.is_file() and p != bad] in ([], [study_runs.LOCK_FILE])  # nothing ran


def test_a_directory_where_the_report_writes_a_file_stops_the_study_on_one_line(tmp_path, capsys):
    """A directory in --out under the name of a file of the report: "study stopped: ...", exit 3,
    the runs cached, the directory kept. It was an IsADirectoryError traceback, exit 1, after
    every run. (The report here writes report.md only: the figures take seconds.)"""
    out = tmp_path / "s"
    (out / "report.md").mkdir(parents=True)
    cfg = study.StudyConfig(sizes=(5,), sequences=1, strategies=("none",), T=10, every=5)

    def report(results, wall_time, from_cache):
        (out / "report.md").write_text(f"{len(results)} runs\n")
        return out / "report.md"

    code = study_runs.run_from_cli(cfg, out, 1, True, None, None, report)
    err = capsys.readouterr().err
    assert code == 3, err
    assert err == f"study stopped: Is a directory ({out / 'report.md'}); 2 of 2 runs cached in {out}\n", err
    assert (out / "report.md").is_dir()
    (out / "report.md").rmdir()
    assert study_runs.run_from_cli(cfg, out, 1, True, None, None, report) == 0
    assert (out / "report.md").read_text() == "2 runs\n"


def test_a_study_into_a_folder_with_another_studys_report_is_refused_and_the_same_one_resumes(tmp_path, capsys):
    """A second study into the same --out replaced report.md with no word, and left the first's
    tables and figures beside it (a grid's report beside a study's claims.json): refused on one
    line naming what differs. The same study again resumes, and its report says that the wall
    time covers only the runs it ran."""
    out = tmp_path / "s"
    cfg = study.StudyConfig(sizes=(5,), sequences=1, strategies=("none",), T=10, every=5)

    def report(results, wall_time, from_cache):
        (out / "report.md").write_text(study_runs.runs_line(len(results), from_cache, wall_time) + "\n")
        return out / "report.md"

    mine = {"study": "orchestration.study", "config": dataclasses.asdict(cfg)}
    assert study_runs.run_from_cli(cfg, out, 1, True, None, None, report, mine) == 0
    assert re.fullmatch(r"2 runs, wall time \d+ s\n", (out / "report.md").read_text())
    assert json.loads((out / study_runs.REPORT_OF).read_text())["study"] == "orchestration.study"
    capsys.readouterr()
    for other, said in (({**mine, "study": "orchestration.study_grid"}, "'orchestration.study', not "
                                                                         "'orchestration.study_grid'"),
                        ({**mine, "config": {**mine["config"], "model": "ekf"}}, "model = 'paper' there, 'ekf' here"),
                        ({**mine, "ablations": True}, "ablations = None there, True here")):
        before = (out / "report.md").read_text()
        assert study_runs.run_from_cli(cfg, out, 1, True, None, None, report, other) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: --out: {out} holds the report ") and said in err and err.count("\n") == 1, err
        assert (out / "report.md").read_text() == before
    assert study_runs.run_from_cli(cfg, out, 1, True, None, None, report, mine) == 0  # a resume
    assert re.fullmatch(r"2 runs: 0 run by this command in a wall time of \d+ s, 2 from the cache of an earlier "
                        r"one\n", (out / "report.md").read_text())


def test_the_study_command_lines_record_what_made_the_report(smoke):
    cfg, out = smoke
    record = json.loads((out / study_runs.REPORT_OF).read_text())
    assert record == json.loads(json.dumps({"study": "orchestration.study", "config": dataclasses.asdict(cfg),
                                            "ablations": False}))
    from orchestration import study_grid

    assert study_grid.main(["--smoke", "--quiet", "--out", str(out)]) == 2  # refused before any run
    assert not list((out / "runs").glob("*-L1*"))


def test_a_report_file_is_written_whole_or_not_at_all_on_a_full_disk(tmp_path):
    """A disk that filled while a figure was written left a truncated PNG, and the error named no
    file. A real full file system (a small tmpfs: root only)."""
    from orchestration.files import write_text

    with small_tmpfs(tmp_path / "disk", "64k") as disk:
        write_text(disk / "report.md", "the earlier report\n")
        with pytest.raises(OSError) as got:
            write_text(disk / "report.md", "x" * 200_000)
        assert got.value.errno == errno.ENOSPC and got.value.filename == str(disk / "report.md")
        assert (disk / "report.md").read_text() == "the earlier report\n"
        assert sorted(p.name for p in disk.iterdir()) == ["report.md"]  # no partial file left


@pytest.mark.parametrize("args, said", [
    (["--sizes", "5", "5"], "--sizes: 5 given twice"),
    (["--strategies", "none", "greedy", "greedy"], "--strategies: greedy given twice")])
def test_a_value_given_twice_is_refused_before_anything_runs(tmp_path, args, said):
    """Two jobs of one name would write the same cache file at once (it ended in "attempt to write
    a readonly database" tracebacks and no report): refused on one line naming the flag."""
    out = tmp_path / "s"
    proc = _cli("--smoke", "--T", "24", "--every", "8", "--sequences", "1", "--workers", "2", "--quiet",
                "--out", str(out), *args)
    assert proc.returncode == 2, proc.stderr
    assert said in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()  # nothing ran


def _complete_runs(out: Path) -> list[Path]:
    """The cached runs in ``out``, each checked complete (a complete database is all a rerun reuses)."""
    paths = sorted((out / "runs").glob("*.sqlite"))
    for path in paths:
        db = open_existing(path)
        try:
            assert db.meta().get("complete") == "1", path
        finally:
            db.conn.close()
    return paths


def _running_in_group(pgid: int) -> list[str]:
    """Processes of the process group still running (zombies left to an init that does not reap are not)."""
    ps = subprocess.run(["ps", "-g", str(pgid), "-o", "stat=,pid=,args="], capture_output=True, text=True).stdout
    return [line for line in ps.splitlines() if line.strip() and not line.strip().startswith("Z")]


@pytest.mark.timeout(300)
@pytest.mark.parametrize("sig, command", [
    ("SIGINT", ["orchestration.study", "--smoke", "--sequences", "6", "--sizes", "5", "6"]),  # 96 runs
    ("SIGTERM", ["orchestration.study", "--smoke", "--sequences", "6", "--sizes", "5", "6"]),
    ("SIGINT", ["orchestration.study_grid", "--smoke", "--sequences", "4"])])  # 96 runs as well
def test_an_interrupted_study_says_what_it_kept_on_one_line_and_stops_its_workers(tmp_path, sig, command):
    """Ctrl-C (SIGINT to the terminal's whole process group: the study and its pool's workers) or a
    SIGTERM to the study: one line saying how many runs are cached and how to resume, exit 1, no
    worker left running, the cached runs complete. It was a KeyboardInterrupt traceback, exit 130;
    the same for the grid, which runs its jobs the same way."""
    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-m", *command, "--workers", "2", "--quiet", "--out", str(out)],
                            cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            # as in a terminal, whatever the test runner's own SIGINT disposition
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not list((out / "runs").glob("*.sqlite")) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        if sig == "SIGINT":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    time.sleep(0.5)
    left = _running_in_group(proc.pid)
    if left:
        os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1, (proc.returncode, stderr)
    assert "Traceback" not in stdout + stderr, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    got = re.fullmatch(rf"study interrupted: (\d+) of 96 runs cached in {re.escape(str(out))}; "
                       "run the same command again to resume", lines[0])
    assert got, lines[0]
    assert 0 < int(got.group(1)) == len(_complete_runs(out)) < 96
    assert left == []  # the workers are stopped, not orphans
    assert not list((out / "runs").glob("*.partial*"))  # nor their half-written runs (a full disk needs the space)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead and not yet reaped, does not)."""
    from orchestration.processes import process_state

    return process_state(pid) != "not running"


def test_the_pools_workers_end_when_the_study_is_killed_outright():
    """A study killed with SIGKILL (from another shell, or the OOM killer) cannot stop its
    workers: they waited for a next job for ever, orphans (each holds both ends of the pool's
    queue). Now each ends within about a second of its parent (the pool's initializer)."""
    parent = subprocess.Popen(
        [sys.executable, "-c", "import os, time\n"
         "from orchestration import study_runs\n"
         "pool = study_runs._pool(1)\n"
         "print(pool.submit(os.getpid).result(), flush=True)\n"
         "pool.submit(time.sleep, 60)\n"
         "time.sleep(60)\n"], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True)
    worker = None
    try:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 5
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(worker), "the worker outlived the study"
    finally:
        parent.kill()
        parent.wait(10)
        if worker is not None and _alive(worker):
            os.kill(worker, signal.SIGKILL)


@pytest.mark.timeout(300)
def test_a_full_disk_stops_the_study_on_one_line_keeping_what_was_cached(tmp_path):
    """A real full file system (a 1 MB tmpfs: root only, skipped where mount is refused): one line
    "study stopped: ...", exit 3, the runs cached before it complete. It was two chained tracebacks
    (the worker's StorageError and the pool's), exit 1."""
    with small_tmpfs(tmp_path / "disk", "1m") as disk:
        proc = _cli("--smoke", "--workers", "2", "--quiet", "--out", str(disk))
        assert proc.returncode == 3, proc.stderr
        assert "Traceback" not in proc.stdout + proc.stderr, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("study stopped: "), proc.stderr
        assert "disk is full" in lines[0] or "No space left" in lines[0], lines[0]
        kept = _complete_runs(disk)
        assert lines[0].endswith(f"; {len(kept)} of 16 runs cached in {disk}"), lines[0]
        assert not (disk / "report.md").exists()
        assert not list((disk / "runs").glob("*.partial*"))  # the space the stopped runs held is given back


def test_the_fusion_comparison_describes_the_rules_compared(tmp_path):
    """--fusion authors --compare-fusion paper (what --journal --ablations compares): the report's
    comparison says what each of the two rules is, one sentence each, and nothing of a rule not
    compared (it explained hybrid, Battistelli's, whatever the two rules were)."""
    out = tmp_path / "s"
    proc = _cli("--journal", "--smoke", "--sequences", "1", "--T", "20", "--strategies", "none", "greedy",
                "--fusion", "authors", "--compare-fusion", "paper", "--workers", "2", "--quiet", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    report = (out / "report.md").read_text()
    section = report.split("## Fusion rules compared", 1)[1].split("\n|", 1)[0]
    assert "under the `authors` and the `paper` fusion rule" in section
    assert "hybrid" not in section and "Battistelli" not in section, section
    assert section.count("`authors`: the authors' implementation") == 1, section
    assert section.count("`paper`: the paper's consensus on information") == 1, section


def test_every_team_size_and_sequence_gets_its_own_seed():
    # 100 n + seq alone gave (n, 100) the seed of (n + 1, 0): two sizes on one deterioration
    # sequence. The recorded studies (fewer than 100 sequences) keep the seeds they had.
    cfg = study_runs.StudyConfig(sizes=(5, 6, 7), sequences=250)
    seeds = [study_runs.job_scenario(cfg, study_runs.Job(n, "random", seq, "none")).run.seed
             for n in (5, 6) for seq in (0, 1, 99, 100, 101, 249)]
    assert len(set(seeds)) == len(seeds)
    assert seeds[:3] == [cfg.base_seed + 500, cfg.base_seed + 501, cfg.base_seed + 599]
    everyone = {study_runs.job_seed(cfg.base_seed, n, seq) for n in range(1, 60) for seq in range(1500)}
    assert len(everyone) == 59 * 1500
