"""bench/bench_ekf.py's command line at small settings, as a user runs it: a bad option is one line
before anything runs (a count of 0 was a numpy traceback; a --json that cannot be written was a
traceback after every run), and a T too short to hold an epoch unsensed in every run prints n/a
for those columns, without warnings (it printed "nan (below)")."""

from __future__ import annotations

import pytest

from tests.conftest import bench_script


def _bench():
    return bench_script("bench_ekf")


@pytest.mark.parametrize("args, said", [
    (["--seeds", "0"], "--seeds"), (["--seeds", "-2"], "--seeds"), (["--T", "0"], "--T"),
    (["--workers", "0"], "--workers"), (["--json", "{dir}"], "--json"), (["--json", "{file}/x.json"], "--json")])
def test_a_bad_option_is_one_line_before_anything_runs(tmp_path, capsys, monkeypatch, args, said):
    bench = _bench()
    monkeypatch.setattr(bench, "measure", lambda *a, **k: pytest.fail("ran with a bad option"))
    (tmp_path / "f").write_text("")
    argv = [a.format(dir=tmp_path, file=tmp_path / "f") for a in args] + ["--workers", "1"] * (said != "--workers")
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and said in err, err


def test_a_run_too_short_for_an_unsensed_epoch_prints_n_a_without_warnings(tmp_path, capsys, recwarn):
    bench = _bench()
    out = tmp_path / "r" / "ekf.json"  # its folder is created
    assert bench.main(["--seeds", "1", "--T", "4", "--workers", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "0 unsensed epochs" in text and "nan" not in text and "n/a" in text, text
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in recwarn]
    assert out.is_file()
