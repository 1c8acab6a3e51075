"""bench/bench_realtime_scale.py's command line, as a user runs it: a bad value of the measured
scenario (--budget 1.0, --first-slot 1.0, --rate-hz 0, --n 1, --L -1) is one line naming the
scenario field, before any run (it was a ConfigError traceback, and --L -1 a ZeroDivisionError)."""

from __future__ import annotations

import pytest

from tests.conftest import bench_script


def _bench():
    return bench_script("bench_realtime_scale")


@pytest.mark.parametrize("args, said", [
    (["--budget", "1.0"], "run.consensus_budget"), (["--budget", "0"], "run.consensus_budget"),
    (["--first-slot", "1.0"], "run.first_slot"), (["--rate-hz", "0"], "run.rate_hz"),
    (["--n", "4", "1"], "team.n"), (["--L", "-1"], "team.L"), (["--T", "0"], "time.T"),
    (["--repeat", "0"], "--repeat")])
def test_a_bad_value_is_one_line_before_anything_runs(capsys, monkeypatch, args, said):
    bench = _bench()
    monkeypatch.setattr(bench, "measure", lambda *a, **k: pytest.fail("ran with a bad value"))
    with pytest.raises(SystemExit) as exc:
        bench.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and said in err, err


def test_a_run_that_fails_is_one_line_and_exit_code_1(capsys, monkeypatch):
    """A run that fails (Ctrl-C, a stall) was a RuntimeError traceback ending in 'interrupted by signal SIGINT'."""
    bench = _bench()

    class Failed:
        ok, failures = False, ["interrupted by signal SIGINT"]
    monkeypatch.setattr(bench, "run_cluster", lambda *a, **k: Failed())
    assert bench.main(["--n", "3", "--T", "5"]) == 1
    err = capsys.readouterr().err
    assert err == "python bench/bench_realtime_scale.py: n = 3: the run failed: interrupted by signal SIGINT\n", err


def test_a_slow_rate_gets_a_stall_timeout_the_launcher_accepts(capsys, monkeypatch):
    """At --rate-hz 0.02 (an epoch every 50 s) the launcher's default 60 s stall timeout was refused,
    a UsageError traceback naming --stall-timeout, a flag the bench does not have."""
    from orchestration import preflight
    bench = _bench()
    seen = []

    def run_cluster(scenario, opts):
        preflight.check_cluster_options(scenario, opts)
        seen.append(opts.stall_timeout)

        class Failed:
            ok, failures = False, ["stopped by the test"]
        return Failed()
    monkeypatch.setattr(bench, "run_cluster", run_cluster)
    assert bench.main(["--n", "3", "--T", "2", "--rate-hz", "0.02"]) == 1
    assert seen == [150.0] and "stopped by the test" in capsys.readouterr().err
