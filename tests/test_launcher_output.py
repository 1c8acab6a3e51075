"""What ``run_cluster.py`` leaves and prints, as a user runs it: the summary's ratios are printed
with their digits."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from orchestration.rundb import open_existing
from orchestration.summary import summarize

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
    assert record["epochs"] == 30
    assert json.dumps(record, sort_keys=True) == json.dumps(expected, sort_keys=True)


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
