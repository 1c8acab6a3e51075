"""Realtime and link-emulation inputs a user gets wrong (the README's "Bad input" rule: one line
naming the field and the reason, before anything starts). No cluster is run: each case is
refused by the launcher's checks or the scenario's."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import UsageError
from common.scenario import config
from orchestration import preflight
from orchestration.cluster import ClusterOptions

ROOT = Path(__file__).resolve().parents[1]


def _realtime(rate_hz: float) -> config.Scenario:
    return config.load("paper-n5", {"run": {"mode": "realtime", "rate_hz": rate_hz}, "time": {"T": 4}})


def test_a_stall_timeout_within_the_realtime_period_is_refused(tmp_path):
    """--mode realtime --rate-hz 0.2 --stall-timeout 3: an epoch comes every 5 s, so the run
    started, ran epoch 0 and failed ('run FAILED: stalled at epoch 1 of 4 for 3.0 s', exit 1).
    Now refused up front naming --stall-timeout; a timeout beyond two periods, and lockstep
    (no period), still pass."""
    opts = ClusterOptions(out=tmp_path, stall_timeout=3.0, force=True)
    with pytest.raises(UsageError) as exc:
        preflight.check_cluster_options(_realtime(0.2), opts)
    assert str(exc.value).startswith("--stall-timeout: 3 s would stop every realtime run at run.rate_hz = 0.2")
    with pytest.raises(UsageError, match="--stall-timeout"):  # the default 60 s at one epoch a minute
        preflight.check_cluster_options(_realtime(1 / 60), ClusterOptions(out=tmp_path, force=True))
    preflight.check_cluster_options(_realtime(0.2), ClusterOptions(out=tmp_path, stall_timeout=10.5, force=True))
    preflight.check_cluster_options(config.load("paper-n5", {"run": {"rate_hz": 0.2}}), opts)  # lockstep


def test_in_memory_refuses_a_realtime_scenario_naming_where_realtime_came_from(tmp_path, capsys):
    """--in-memory with a realtime scenario file (--scenario-json, --scenario) was refused naming
    '--mode', a flag the user never gave; now the field and its file, or --mode when given."""
    import json

    import run_cluster

    scen = _realtime(10.0)
    sj = tmp_path / "rt.json"
    sj.write_text(json.dumps(scen.to_dict()))
    toml = tmp_path / "rt.toml"
    toml.write_text('[run]\nmode = "realtime"\n')
    for argv, named in ((["--scenario-json", str(sj)], f"run.mode (of {sj})"),
                        (["--scenario", str(toml)], f"run.mode (of {toml})"),
                        (["--mode", "realtime"], "--mode")):
        code = run_cluster.main(["--in-memory", "--quiet", "--out", str(tmp_path / "x"), *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, (code, err)
        assert err[0].startswith(f"bad option: {named}: is 'realtime': the in-memory engine runs lockstep only"), err
    assert not (tmp_path / "x").exists()


def test_a_lockstep_delay_as_long_as_the_lockstep_timeout_is_refused(tmp_path):
    """Lockstep over Zenoh with --delay-ms 6000 (or a --link of 4000 ms ± 1500) ran: every value
    came after its round's 5 s deadline, the round went on without it, and its sender was taken
    for frozen and not waited for again, so the run had almost no consensus and said nothing. Now
    refused up front naming where the delay came from; shorter delays, a longer
    run.lockstep_timeout and realtime (slots, not this timeout) pass."""
    lockstep = config.load("paper-n5", {"link": {"delay_ms": 4000.0, "jitter_ms": 1000.0}, "time": {"T": 4}})
    with pytest.raises(UsageError) as exc:
        preflight.check_cluster_options(lockstep, ClusterOptions(out=tmp_path, force=True))
    assert str(exc.value).startswith("link.delay_ms + link.jitter_ms (--delay-ms, --jitter-ms): holds values up "
                                     "to 5000 ms, as long as run.lockstep_timeout (5 s)")
    plain = config.load("paper-n5", {"time": {"T": 4}})
    with pytest.raises(UsageError, match=r"^--link 0-1: holds values up to 5500 ms"):
        preflight.check_cluster_options(plain, ClusterOptions(out=tmp_path, force=True,
                                                              link_specs=("1-0=4000,1500",)))
    preflight.check_cluster_options(plain, ClusterOptions(out=tmp_path, force=True, link_specs=("1-0=400,150",)))
    longer = config.load("paper-n5", {"link": {"delay_ms": 6000.0}, "run": {"lockstep_timeout": 8.0}})
    preflight.check_cluster_options(longer, ClusterOptions(out=tmp_path, force=True))
    realtime = config.load("paper-n5", {"link": {"delay_ms": 6000.0}, "run": {"mode": "realtime"}})
    preflight.check_cluster_options(realtime, ClusterOptions(out=tmp_path, force=True))
