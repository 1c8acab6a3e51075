"""The study's smoke version: every artefact is produced and the table agrees with the runs."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orchestration import study, study_runs
from orchestration.rundb import open_existing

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
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.sqlite")}
    assert len(before) == 4
    assert study.main(args + ["--T", "20"]) == 0  # the same study: resumed from the cache
    assert study.main(args + ["--T", "25"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "time.T = 20 there, 25 here" in err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.sqlite")} == before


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
