"""The topology grid (orchestration.study_grid): its jobs are the product asked for, paired on the
same sequences; its heat-map numbers are the study's two metrics; a tiny grid runs end to end."""

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orchestration import study_grid, study_runs, study_tables
from orchestration.study_grid import GridConfig, GridJob


def _flat(d: dict) -> dict:
    return {f"{section}.{k}": v for section, fields in d.items() if isinstance(fields, dict)
            for k, v in fields.items()} | {k: v for k, v in d.items() if not isinstance(v, dict)}


def test_the_job_list_is_exactly_the_product_asked_for():
    cfg = GridConfig()
    assert cfg.sizes == (5, 7, 10, 20) and cfg.Ls == (1, 3, 15) and cfg.fusions == ("paper", "hybrid")
    todo = study_grid.grid_jobs(cfg)
    got = [(j.fusion, j.n, j.L, j.seq, j.strategy, j.synthesize, j.graph) for j in todo]
    # per cell and sequence: the baseline, the complete-graph bound, greedy and TCCG with synthesis off and on
    runs = [("none", False, "line"), ("none", False, "complete"), ("greedy", False, "line"),
            ("greedy", True, "line"), ("tccg", False, "line"), ("tccg", True, "line")]
    want = [(f, n, L, s, *r) for f, n, L, s, r in itertools.product(("paper", "hybrid"), (5, 7, 10, 20), (1, 3, 15),
                                                                  range(cfg.sequences), runs)]
    assert len(got) == len(set(got)) == len(want) == 2 * 4 * 3 * cfg.sequences * 6
    assert set(got) == set(want)
    assert len({j.name for j in todo}) == len(todo)  # one database each
    assert all(j.kind == "random" and j.model == "paper" and j.preset == "paper" for j in todo)


@pytest.mark.parametrize("n", [5, 20])
def test_every_run_of_a_cell_is_paired_with_the_baseline(n):
    """Each job's scenario is the baseline's (same seed: schedule, deterioration, noise) with only
    the factors of its panel changed; the complete-graph bound only in team.initial_graph."""
    cfg = GridConfig()
    for fusion, L, seq in itertools.product(cfg.fusions, cfg.Ls, (0, 3)):
        base = study_grid.grid_job(cfg, fusion, n, L, seq, None)
        sb = study_runs.job_scenario(cfg, base)
        assert (sb.team.n, sb.team.L, sb.team.fusion, sb.team.initial_graph) == (n, L, fusion, "line")
        assert sb.name == f"paper-n{n}" and sb.reconfig.strategy == "none" and not sb.formation.synthesize
        assert sb.run.seed == cfg.base_seed + 100 * n + seq
        b = _flat(sb.to_dict())
        for panel in study_grid.PANELS:
            s = _flat(study_runs.job_scenario(cfg, study_grid.grid_job(cfg, fusion, n, L, seq, panel)).to_dict())
            changed = {k for k in b.keys() | s.keys() if b.get(k) != s.get(k)}
            if panel[0] == "complete":
                assert changed == {"team.initial_graph"} and s["team.initial_graph"] == "complete"
            else:
                assert changed == {"reconfig.strategy"} | ({"formation.synthesize"} if panel[1] else set())
                assert s["reconfig.strategy"] == panel[0]


def _synthetic(cfg: GridConfig, rng) -> dict:
    """Random positive per-epoch series for every job of the grid."""
    results = {}
    for job in study_grid.grid_jobs(cfg):
        results[job.name] = {m: rng.uniform(0.5, 2.0, cfg.T).tolist()
                             for m in ("max_trace_P", "max_error", "gmean_error", "mean_nees")}
        results[job.name]["solve_times"], results[job.name]["events"] = [], []
    return results


def test_the_heat_map_numbers_are_the_study_metrics():
    cfg = GridConfig(sizes=(5, 7), Ls=(1, 3), sequences=3, T=40, every=10)
    results = _synthetic(cfg, np.random.default_rng(16))
    cells = study_grid.grid_cells(results, cfg)
    assert len(cells) == 2 * 2 * 2 * len(study_grid.PANELS)
    windows = [(10, 20), (20, 30), (30, 40)]  # an event every 10 epochs from epoch 10, the last window to T
    for fusion, panel in itertools.product(cfg.fusions, study_grid.PANELS):
        maps = {k: study_grid.heatmap(cells, cfg, fusion, panel, k) for k in ("trace_P", "log_trace_P", "log_error")}
        for (i, L), (j, n) in itertools.product(enumerate(cfg.Ls), enumerate(cfg.sizes)):
            def get(p, m, fusion=fusion, n=n, L=L):
                return np.array([results[study_grid.grid_job(cfg, fusion, n, L, s, p).name][m]
                                 for s in range(cfg.sequences)])

            none, strat = get(None, "max_trace_P"), get(panel, "max_trace_P")
            # written out: the mean over sequences of none's run mean over the strategy's ...
            ratio = np.mean([none[s].mean() / strat[s].mean() for s in range(cfg.sequences)])
            # ... and the mean over windows of ln none - ln strategy pooled over the window's epochs and sequences
            log = np.mean([np.mean(np.log(none[:, a:b]) - np.log(strat[:, a:b])) for a, b in windows])
            assert maps["trace_P"][i, j] == pytest.approx(ratio, rel=1e-12)
            assert maps["log_trace_P"][i, j] == pytest.approx(log, rel=1e-12)
            # and the same as study_tables' functions on the same arrays
            assert maps["trace_P"][i, j] == study_tables.ratio_improvement(none, strat)[0]
            li = study_tables.log_improvement(get(None, "gmean_error"), get(panel, "gmean_error"), [10, 20, 30])
            assert maps["log_error"][i, j] == li["mean"]


def test_a_tiny_grid_runs_end_to_end(tmp_path):
    out = tmp_path / "grid"
    assert study_grid.main(["--smoke", "--T", "24", "--every", "8", "--out", str(out), "--workers", "1",
                            "--quiet"]) == 0
    cfg = GridConfig(sizes=(5,), Ls=(1, 3), sequences=1, T=24, every=8)
    assert len(list((out / "runs").glob("*.sqlite"))) == len(study_grid.grid_jobs(cfg)) == 2 * 2 * 6
    report = (out / "report.md").read_text()
    for fusion in ("paper", "hybrid"):
        assert (out / f"grid_{fusion}.png").stat().st_size > 10_000
        assert f"(grid_{fusion}.png)" in report
    cells = json.loads((out / "grid.json").read_text())["cells"]
    assert len(cells) == 2 * 2 * len(study_grid.PANELS)
    results = study_runs.run_all(cfg, out, workers=1, progress=False, todo=study_grid.grid_jobs(cfg))  # cached
    # the hybrid rule on the complete graph (Metropolis weights 1/n: exact averaging in one round,
    # measurement part scaled by n) is the centralized filter: every tracker's Tr(P) is its Tr(P)
    for L in cfg.Ls:
        r = results[study_grid.grid_job(cfg, "hybrid", 5, L, 0, ("complete", False)).name]
        np.testing.assert_allclose(r["max_trace_P"], r["central_trace_P"], rtol=1e-6)
    # strategy none never reconfigures, so never synthesizes: one baseline serves synthesis off and on
    base = study_grid.grid_job(cfg, "paper", 5, 1, 0, None)
    on = GridJob(5, "random", 0, "none", "paper", L=1, synthesize=True)
    assert on.name != base.name
    got = study_runs.run_job(cfg, on, out)
    assert got["max_trace_P"] == results[base.name]["max_trace_P"] and got["coverage"] == results[base.name]["coverage"]


@pytest.mark.parametrize("args, field", [(["--sizes", "5", "8"], "--sizes"), (["--L", "0"], "--L"),
                                         (["--sequences", "0"], "--sequences"), (["--workers", "0"], "--workers"),
                                         (["--smoke", "--T", "20"], "--T")])
def test_a_bad_grid_option_is_refused_naming_it(tmp_path, capsys, args, field):
    with pytest.raises(SystemExit) as exc:
        study_grid.main(["--out", str(tmp_path / "g"), "--quiet"] + args)
    assert exc.value.code == 2 and field in capsys.readouterr().err
    assert not (tmp_path / "g").exists()  # nothing ran


@pytest.mark.parametrize("args, said", [(["--L", "1", "1"], "--L: 1 given twice"),
                                        (["--sizes", "5", "5"], "--sizes: 5 given twice")])
def test_a_grid_value_given_twice_is_refused_before_anything_runs(tmp_path, args, said):
    """The grid's list options: a value twice made two workers write one cache file at once."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "g"
    proc = subprocess.run([sys.executable, "-m", "orchestration.study_grid", "--smoke", "--T", "24", "--every", "8",
                           "--workers", "2", "--quiet", "--out", str(out), *args], cwd=root,
                          env=dict(os.environ, PYTHONPATH=str(root)), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert said in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not out.exists()  # nothing ran
