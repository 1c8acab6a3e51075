"""The impairment study's command line (bench/impairment.py) as a user runs it from anywhere: a
relative --out is the user's (the cells' runs execute in the repository), and --report on a folder
without finished runs says so instead of writing empty figures. Without its 61-minute runs: the
run of a cell is replaced by a stand-in that reads its paths as run_cluster.py does."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import bench_script

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _impairment():
    return bench_script("impairment")


def test_a_relative_out_is_the_users_though_the_cell_runs_in_the_repository(tmp_path, monkeypatch):
    """From a folder outside the repository, --out imp: run_cluster.py (started with cwd = the
    repository) must find the cell's in.json and write its run where the user asked. It was given
    the relative paths and failed: "in.json: no such file", a RuntimeError traceback."""
    imp = _impairment()
    seen = []

    def run_cluster(argv, cwd, **kwargs):  # reads its paths against its own working directory
        seen.append((argv, cwd))
        scenario = Path(cwd, argv[argv.index("--scenario-json") + 1])
        if not scenario.is_file():
            return subprocess.CompletedProcess(argv, 2, "", f"bad configuration: --scenario-json: {scenario}: "
                                                            "no such file")
        Path(cwd, argv[argv.index("--out") + 1], "summary.json").write_text("{}")
        return subprocess.CompletedProcess(argv, 0, "", "")

    monkeypatch.setattr(imp.subprocess, "run", run_cluster)
    monkeypatch.chdir(tmp_path)
    cell = imp.cells(argparse.Namespace(seeds=[0], rules=["paper"], strategies=["none"], delays=[0.0],
                                        losses=[0.0]))[0]
    imp.run_cell(cell, Path("imp"), imp.scenario(cell, 4.0))
    (argv, cwd), = seen
    assert Path(cwd) == imp.ROOT
    d = tmp_path / "imp" / "runs" / imp.name(cell)
    assert (d / "in.json").is_file() and (d / "summary.json").is_file()  # where the user asked
    assert not (imp.ROOT / "imp").exists()


def _report(cwd: Path, out: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "bench" / "impairment.py"), "--report", "--out", out],
                          cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120)


def test_report_where_nothing_ran_says_so_and_creates_nothing(tmp_path):
    """--report --out a folder that does not exist: it created it, wrote empty figures, printed
    {'rows': 0} and exited 0. Now one line naming --out, exit 2, nothing created; the same for a
    folder that exists but holds no finished run (nothing written into it)."""
    proc = _report(tmp_path, "not-there")
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--out: nothing to report in not-there" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "empty").mkdir()
    proc = _report(tmp_path, "empty")
    assert proc.returncode == 2 and "--out: nothing to report in empty" in proc.stderr, proc.stderr
    assert list((tmp_path / "empty").iterdir()) == []


def test_report_draws_any_number_of_loss_levels_each_in_a_style_of_its_own(tmp_path):
    """--losses with five levels: the figures had four line styles, so --report (and the end of a
    run of the grid) died with a KeyError traceback after every cell had run. Each level now has
    a style of its own, the figure is written."""
    imp = _impairment()
    losses = [0.0, 0.05, 0.1, 0.15, 0.2, 0.3]
    args = argparse.Namespace(seeds=[0], rules=["paper"], strategies=["none"], delays=[0.0, 5.0],
                              losses=losses, burst=4.0)
    rows = [{**c, "ratio": 2.0, "max_error": 0.5, "L_eff": 14.0} for c in imp.cells(args)]
    imp.figures(rows, args, tmp_path)
    assert (tmp_path / "impairment_paper.png").stat().st_size > 0
    styles = [imp.line_style(i) for i in range(len(losses))]
    assert len({str(s) for s in styles}) == len(losses)


def _impairment_cli(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "bench" / "impairment.py"), *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args, says", [
    (["--seeds", "-1"], "--seeds: each must be an integer >= 0"),
    (["--delays", "0", "nan"], "--delays: each must be a finite number of ms >= 0"),
    (["--delays", "inf"], "--delays: each must be a finite number of ms >= 0"),
    (["--burst", "nan", "--losses", "0.1"], "--burst: must be a number of messages >= 1"),
    (["--burst", "inf", "--losses", "0.1"], "--burst: must be a number of messages >= 1"),
    (["--seeds", "0", "0"], "--seeds: 0 given twice: give each value once"),
    (["--losses", "0.05", "0.05"], "--losses: 0.05 given twice: give each value once"),
    (["--out", "afile"], "--out: afile is a file, not a folder"),
])
def test_bad_options_are_one_line_before_any_cell_runs(tmp_path, args, says):
    """--seeds -1 ran nothing but died with a ConfigError traceback (run.seed) after making the
    cell's folder; --delays 0 nan and --burst nan/inf passed the checks (NaN compares false) and
    died the same way at the first realtime cell, after the lockstep cells had run (a real cluster
    each); a seed given twice ran and counted it twice; --out a file was a FileExistsError."""
    (tmp_path / "afile").write_text("x")
    base = ["--strategies", "none", "--rules", "paper", "--delays", "0", "--losses", "0"]
    proc = _impairment_cli(tmp_path, *base, *(["--out", "imp"] if "--out" not in args else []), *args)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], proc.stderr
    assert proc.stdout == "" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_finished_bursty_cell_of_another_burst_is_refused_not_reused(tmp_path, monkeypatch, capsys):
    """The burst is not in a cell's name: --burst 8 over a folder whose bursty cells were run with
    the default 4 skipped them as finished and reported them as bursts of 8 (the figure's title
    says so). Now refused on one line naming --out, before any cell runs."""
    imp = _impairment()
    opts = ["--out", str(tmp_path), "--delays", "0", "--losses", "0.1", "--seeds", "0", "--strategies", "none",
            "--rules", "paper"]
    args = argparse.Namespace(seeds=[0], rules=["paper"], strategies=["none"], delays=[0.0], losses=[0.1])
    bursty = [c for c in imp.cells(args) if c["model"] == "bursty"][0]
    d = tmp_path / "runs" / imp.name(bursty)
    d.mkdir(parents=True)
    (d / "in.json").write_text(imp.scenario(bursty, 4.0).to_json())
    (d / "summary.json").write_text("{}")
    ran = []
    monkeypatch.setattr(imp.subprocess, "run", lambda argv, **kw: ran.append(argv))
    with pytest.raises(SystemExit) as exc:
        imp.main([*opts, "--burst", "8"])
    assert exc.value.code == 2 and ran == []
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--out: {d} holds a finished run of another scenario" in err[0], err
    assert imp.other_run(bursty, tmp_path, imp.scenario(bursty, 4.0)) is None  # the burst it was run with: resumed
