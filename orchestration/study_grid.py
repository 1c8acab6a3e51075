"""Where topology matters under a correct filter (issue 16, item 5): a grid of the study.

    python -m orchestration.study_grid --out runs/grid             # the whole grid and its report
    python -m orchestration.study_grid --smoke --out /tmp/grid      # n = 5, L in {1, 3}, 1 sequence, T = 60

Design
------
* Factors: team size n in {5, 7, 10, 20} (presets ``paper-n{n}``), consensus rounds L in
  {1, 3, 15}, both correct fusion rules (``team.fusion`` paper and hybrid), and formation
  synthesis off and on (``formation.synthesize``). Random-robot deterioration sequences only,
  the study's schedule (an event every ``every`` epochs), n_e = 1, a line graph at the start.
* Per (fusion, n, L, sequence) six runs on the same sequence (the study's seed of (n, sequence):
  same schedule, deterioration matrices and noise): ``none`` on the line graph (the baseline),
  ``none`` on the complete graph (``team.initial_graph = "complete"``: the best any topology can
  do, whatever the radio range), and greedy and TCCG each with synthesis off and on. Strategy
  ``none`` never reconfigures, hence never synthesizes a formation: its run does not depend on
  ``formation.synthesize`` (tested), so one baseline serves both.
* Jobs are :class:`GridJob` (the study's :class:`~orchestration.study_runs.Job` plus L, the
  synthesis flag and the initial graph), run by the study's
  :func:`~orchestration.study_runs.run_all`: the same cache, resume, process pool and Dask path.
* The improvement over ``none`` on the line graph, per cell, in the study's two units
  (:mod:`orchestration.study_tables`): the ratio of run means (:func:`ratio_improvement`) and
  Table II's mean log ratio over event windows (:func:`log_improvement`), for max Tr(P) and the
  max error (the log unit: the per-robot mean of ln error), each with its 95 % CI over sequences.
* Output: ``report.md`` (one table per fusion rule), ``grid.json`` (every cell) and one heat-map
  figure per fusion rule, ``grid_<fusion>.png`` (:func:`orchestration.plots.grid_figure`).
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.transport.cli import OneLineParser
from orchestration.study_runs import (
    Job,
    StudyConfig,
    check_distinct,
    check_study,
    event_epochs,
    run_from_cli,
    runs_line,
)
from orchestration.study_tables import log_improvement, mean_ci_text, ratio_improvement

#: the heat maps' panels: (strategy, formation synthesis); "complete" is strategy none on the
#: complete graph (synthesis does not apply: none never reconfigures)
PANELS = (("greedy", False), ("greedy", True), ("tccg", False), ("tccg", True), ("complete", False))
PANEL_TITLE = {("greedy", False): "greedy, no synthesis", ("greedy", True): "greedy + synthesis",
               ("tccg", False): "TCCG, no synthesis", ("tccg", True): "TCCG + synthesis",
               ("complete", False): "complete graph, none (bound)"}
#: per metric: (key of the ratio, key of the log unit, the job metric of each)
METRICS = {"trace_P": ("max_trace_P", "max_trace_P"), "error": ("max_error", "gmean_error")}


@dataclass(frozen=True)
class GridConfig(StudyConfig):
    sizes: tuple = (5, 7, 10, 20)
    sequences: int = 6
    strategies: tuple = ("none", "greedy", "tccg")
    kinds: tuple = ("random",)
    fusion: str = "paper"
    compare_fusion: str = "hybrid"  # the grid's second rule: cfg.fusions is (paper, hybrid)
    Ls: tuple = (1, 3, 15)  # consensus rounds of the grid (StudyConfig.L is not used)


@dataclass(frozen=True)
class GridJob(Job):
    L: int = 15
    synthesize: bool = False
    graph: str = "line"  # team.initial_graph: line | complete

    @property
    def name(self) -> str:
        return (f"{super().name}-L{self.L}" + ("-synth" if self.synthesize else "")
                + ("" if self.graph == "line" else f"-{self.graph}"))

    def scenario_overrides(self) -> dict:
        return {"team": {"L": self.L, "initial_graph": self.graph}, "formation": {"synthesize": self.synthesize}}

    @property
    def panel(self) -> tuple:
        return ("complete", False) if self.graph == "complete" else (self.strategy, self.synthesize)


def grid_job(cfg: GridConfig, fusion: str, n: int, L: int, seq: int, panel: tuple | None) -> GridJob:
    """The job of one panel of cell (fusion, n, L) on sequence ``seq``; ``panel`` None: the baseline
    (none on the line graph)."""
    if panel is None:
        return GridJob(n, "random", seq, "none", fusion, cfg.model, cfg.preset, L=L)
    strategy, synth = panel
    if strategy == "complete":
        return GridJob(n, "random", seq, "none", fusion, cfg.model, cfg.preset, L=L, graph="complete")
    return GridJob(n, "random", seq, strategy, fusion, cfg.model, cfg.preset, L=L, synthesize=synth)


def grid_jobs(cfg: GridConfig) -> list[GridJob]:
    """Every job of the grid, the largest teams first (the longest runs start first in a pool)."""
    return [grid_job(cfg, fusion, n, L, seq, panel)
            for n in sorted(cfg.sizes, reverse=True) for fusion in cfg.fusions for L in cfg.Ls
            for seq in range(cfg.sequences) for panel in (None,) + PANELS]


def _series(results: dict, cfg: GridConfig, fusion: str, n: int, L: int, panel, metric: str) -> np.ndarray:
    return np.array([results[grid_job(cfg, fusion, n, L, s, panel).name][metric] for s in range(cfg.sequences)])


def grid_cells(results: dict, cfg: GridConfig) -> list[dict]:
    """One row per (fusion, panel, n, L): the improvement over none on the line graph in both
    units, for max Tr(P) (``trace_P``, ``log_trace_P``) and the max error (``error``,
    ``log_error``), each (mean, 95 % CI half width) over the paired sequences; the baseline's mean
    max Tr(P) and mean NEES (mean over trackers, epochs, sequences) for context."""
    rows = []
    for fusion in cfg.fusions:
        for n in cfg.sizes:
            events = event_epochs(cfg, n, "random")
            for L in cfg.Ls:
                base = {m: _series(results, cfg, fusion, n, L, None, m)
                        for m in ("max_trace_P", "max_error", "gmean_error", "mean_nees")}
                for panel in PANELS:
                    row = {"fusion": fusion, "strategy": panel[0], "synthesize": panel[1], "n": n, "L": L,
                           "none_mean_max_trace_P": float(base["max_trace_P"].mean()),
                           "none_nees": float(np.nanmean(base["mean_nees"]))}
                    for key, (ratio_metric, log_metric) in METRICS.items():
                        row[key] = ratio_improvement(base[ratio_metric],
                                                     _series(results, cfg, fusion, n, L, panel, ratio_metric))
                        li = log_improvement(base[log_metric], _series(results, cfg, fusion, n, L, panel, log_metric),
                                             events)
                        row[f"log_{key}"] = (li["mean"], li["ci"])
                    row["nees"] = float(np.nanmean(_series(results, cfg, fusion, n, L, panel, "mean_nees")))
                    rows.append(row)
    return rows


def heatmap(cells: list[dict], cfg: GridConfig, fusion: str, panel: tuple, key: str) -> np.ndarray:
    """(len(Ls), len(sizes)) array of ``cells``' value ``key`` (its mean) for one fusion rule and
    panel: row i is L = Ls[i], column j is n = sizes[j]; nan where a cell is missing."""
    out = np.full((len(cfg.Ls), len(cfg.sizes)), np.nan)
    for c in cells:
        if c["fusion"] == fusion and (c["strategy"], c["synthesize"]) == panel:
            out[cfg.Ls.index(c["L"]), cfg.sizes.index(c["n"])] = c[key][0]
    return out


def write_report(results: dict, cfg: GridConfig, out: Path, wall_time: float, from_cache: int = 0) -> Path:
    from orchestration import plots
    from orchestration.files import write_text

    cells = grid_cells(results, cfg)
    caption = (f"{cfg.sequences} paired random-robot sequences per cell, T = {cfg.T} epochs (dt = 0.1 s), "
               f"an event every {cfg.every} epochs, n_e = {cfg.n_e}, line graph at the start")
    figures = []
    for fusion in cfg.fusions:
        panels = [{"title": PANEL_TITLE[p],
                   **{k: heatmap(cells, cfg, fusion, p, k) for k in ("trace_P", "log_trace_P", "error", "log_error")}}
                  for p in PANELS]
        rule = "`hybrid` (measurement_scale n)" if fusion == "hybrid" else f"`{fusion}`"
        figures.append(plots.grid_figure(out / f"grid_{fusion}.png", panels, cfg.sizes, cfg.Ls,
                                         f"Improvement over no reconfiguration on the line graph, fusion rule "
                                         f"{rule}\n{caption}"))
    f = mean_ci_text
    lines = ["# Where topology matters: the grid (issue 16, item 5)", "",
             f"Team sizes {list(cfg.sizes)}, L in {list(cfg.Ls)}, fusion rules {list(cfg.fusions)}, formation "
             f"synthesis off and on; {caption}; presets `paper-n{{n}}`, prediction model `{cfg.model}`. "
             "Baseline: strategy none on the line graph (it never reconfigures, so synthesis does not apply); "
             "`complete`: none on the complete graph from the start, on the same sequences. "
             f"{runs_line(len(results), from_cache, wall_time)}.", "",
             "Improvement over the baseline, mean ± 95 % CI over sequences: **ratio** (per sequence, the "
             "baseline's run mean over the strategy's; above 1 is better) and **log** (Table II's unit: ln of "
             "the baseline minus ln of the strategy per event window, epoch and sequence, averaged over events; "
             "the error's is the per-robot mean of ln error; above 0 is better).", ""]
    for fusion in cfg.fusions:
        lines += [f"## Fusion rule `{fusion}`", "",
                  "| n | L | panel | max Tr(P) ratio | max Tr(P) log | max error ratio | max error log | "
                  "baseline mean max Tr(P) | NEES baseline | NEES panel |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for c in (c for c in cells if c["fusion"] == fusion):
            lines.append(f"| {c['n']} | {c['L']} | {PANEL_TITLE[(c['strategy'], c['synthesize'])]} | "
                         f"{f(c['trace_P'])} | {f(c['log_trace_P'])} | {f(c['error'])} | {f(c['log_error'])} | "
                         f"{c['none_mean_max_trace_P']:.4g} | {c['none_nees']:.2f} | {c['nees']:.2f} |")
        lines.append("")
    solve = [t for name, r in results.items() if "-tccg" in name for t in r["solve_times"] if t]
    if solve:
        lines += [f"TCCG solve time per event: median {np.median(solve) * 1e3:.0f} ms, "
                  f"max {np.max(solve) * 1e3:.0f} ms over {len(solve)} events.", ""]
    statuses = sorted({e[2] for name, r in results.items() if "-none" not in name for e in r["events"]})
    lines += [f"Strategy statuses at events: {', '.join(statuses)}.", ""]
    lines += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures]
    path = out / "report.md"
    write_text(path, "\n".join(lines) + "\n")
    write_text(out / "grid.json", json.dumps({"config": asdict(cfg), "wall_time": wall_time, "cells": cells}, indent=1))
    return path


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="python -m orchestration.study_grid",
                      description="Where topology matters: the study over n, L, fusion rule and synthesis.")
    p.add_argument("--out", default="runs/grid")
    p.add_argument("--smoke", action="store_true", help="n = 5, L in {1, 3}, 1 sequence, T = 60, an event every 20")
    p.add_argument("--sequences", type=int)
    p.add_argument("--sizes", type=int, nargs="+")
    p.add_argument("--L", type=int, nargs="+", dest="Ls")
    p.add_argument("--T", type=int)
    p.add_argument("--every", type=int)
    p.add_argument("--workers", type=int)
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the jobs on an existing Dask cluster (e.g. tcp://host:8786); --out must be shared")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    cfg = GridConfig(sizes=(5,), Ls=(1, 3), sequences=1, T=60, every=20) if args.smoke else GridConfig()
    changes = {k: v for k, v in {"sequences": args.sequences, "T": args.T, "every": args.every}.items()
               if v is not None}  # an explicit 0 is refused below, never the default
    if args.sizes:
        changes["sizes"] = tuple(args.sizes)
    if args.Ls:
        changes["Ls"] = tuple(args.Ls)
    cfg = GridConfig(**{**asdict(cfg), **changes})
    try:
        check_study(cfg, args.workers)
        check_distinct("--L", cfg.Ls)
    except ConfigError as exc:
        p.error(str(exc))
    if any(L < 1 for L in cfg.Ls):
        p.error("--L: the grid's consensus rounds must be >= 1 (the hybrid rule needs a round)")
    out = Path(args.out)
    return run_from_cli(cfg, out, args.workers, args.quiet, args.scheduler, grid_jobs(cfg),
                        lambda results, wall_time, from_cache: write_report(results, cfg, out, wall_time, from_cache),
                        identity={"study": "orchestration.study_grid", "config": asdict(cfg)})


if __name__ == "__main__":
    sys.exit(main())
