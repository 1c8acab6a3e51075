"""The paper's simulation study (Section VI), reproduced: runs, table, claims, plots, report.

    python -m orchestration.study --out runs/study            # the whole study (in memory)
    python -m orchestration.study --smoke --out /tmp/s         # a few sequences, short T
    python -m orchestration.study --scheduler tcp://host:8786 --out /shared/s   # on a Dask cluster

Design
------
* Team sizes n in {5, 6, 7}; for each, ``sequences`` deterioration sequences of two kinds:
  ``random`` (a random robot every f epochs) and ``same`` (one robot, drawn per sequence, at
  every event: the paper's worst case). Every strategy (none, greedy, accg, tccg) runs on the
  *same* sequence: the scenario seed is the sequence's, so schedule, deterioration matrices and
  noise are identical and the comparison is paired.
* One run database per (n, kind, sequence, strategy), in ``<out>/runs/``. A run whose database
  is marked complete is not run again: a rerun resumes.
* Runs go to a process pool on the available cores, or (``--scheduler ADDRESS``) to an existing
  Dask cluster (``dask.distributed``, the optional ``dask`` extra) for a study that outgrows one
  machine: the same jobs, cache and resume; ``--out`` must then be a directory shared by every
  worker at the same path, and the workers need this package installed.
* Fusion rule (issue 8): ``fusion`` is the rule of the tables, claims and figures (the paper's by
  default, ``hybrid``, or ``authors``: the authors' implementation, which ``--ablations`` uses);
  ``compare_fusion`` runs every job again under a second rule on the same sequences, and the
  report gets a section comparing the two (max Tr(P), ratio to the centralized filter, NEES).
  Jobs of the paper's rule keep their file names, so a cache of a paper-only study is reused.
* Prediction model (issue 19): ``model`` (``--model paper|ekf``) is the filters' prediction for
  every job (``target.model``: the paper's F, or the extended Kalman filter's Jacobian of the
  Dubins step). Jobs of the paper's model keep their file names; ``ekf`` jobs get an ``-ekf``
  suffix, so both can share one ``--out``.
* Protocol (issue 16): ``preset`` ``paper`` (the paper's Section VI with this emulator's values)
  or ``journal`` (``--journal``: the ``journal-n{5,6,7}`` presets, the authors' journal protocol:
  T = 50, dt = 1, L = 10, their event schedule and deterioration draw, 10 sequences). Journal
  jobs' names start with ``journal-``.
* Two units of improvement (issue 16): the ratio of run means (``improvement_table``'s
  ``trace_P``, ``error``, ``coverage``) and the journal's Table II unit, the mean log ratio over
  event windows (:func:`log_improvement`; ``log_trace_P``, ``log_error``, ``log_coverage``).
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.scenario import config
from common.transport.cli import OneLineParser
from orchestration.study_runs import (
    LABEL,
    STRATEGIES,
    Job,
    StudyConfig,
    check_study,
    event_epochs,
    jobs,
    run_from_cli,
    runs_line,
)
from orchestration.study_tables import (
    TABLE_II,
    check_claims,
    claims_in_both_units,
    fusion_table,
    improvement_table,
    mean_ci_text,
    series,
)

#: one sentence per fusion rule, for the report's comparison of two (common/maths/fusion.py says more)
RULE_TEXT = {
    "paper": "`paper`: the paper's consensus on information (Section III.A), after which every tracker holds a "
             "convex combination of the team's local posteriors, roughly the information of one sensor.",
    "hybrid": "`hybrid`: consensus on the prior and, separately, on the measurement information, the latter "
              "scaled back up (Battistelli et al. 2015).",
    "authors": "`authors`: the authors' implementation (their code, not the paper's method), with noise-free "
               "measurements, kept to reproduce their published numbers.",
}


def write_report(results: dict, cfg: StudyConfig, out: Path, wall_time: float, ablations: bool = False,
                 from_cache: int = 0) -> Path:
    from orchestration import plots, study_ablation
    from orchestration.files import write_text

    n = cfg.sizes[len(cfg.sizes) // 2]
    strat = "tccg" if "tccg" in cfg.strategies else cfg.strategies[-1]
    drawn = out / "runs" / f"{Job(n, cfg.kinds[0], 0, strat, cfg.fusion, cfg.model, cfg.preset).name}.sqlite"
    tables = {kind: improvement_table(results, cfg, kind) for kind in cfg.kinds if "none" in cfg.strategies}
    figures = plots.study_figures(cfg, out, lambda n, kind, s, m: series(results, cfg, n, kind, s, m), drawn,
                                  lambda n, kind: event_epochs(cfg, n, kind), tables, TABLE_II)
    if cfg.preset == "journal":
        schedule = ("the authors' journal protocol (`journal-n{n}` presets: dt = 1 s, Q = I, R0 = I, one target, "
                    "±30 field of view, R += M Mᵀ with M's entries U[0, 3)), the first event at epoch 1 and then "
                    "every " + ", ".join(f"{config.journal_every(n)} (n = {n})" for n in cfg.sizes)
                    + " epochs")
    else:
        schedule = f"an event every f = {cfg.every} epochs"
    lines = ["# Simulation study (Section VI of the paper)", "",
             f"Team sizes {list(cfg.sizes)}, {cfg.sequences} deterioration sequences each, T = {cfg.T} epochs, "
             f"{schedule}, L = {cfg.L}, n_e = {cfg.n_e}, line graph at the start, "
             f"fusion rule `{cfg.fusion}`, prediction model `{cfg.model}`. "
             "Every strategy sees the same sequences (paired). "
             f"{runs_line(len(results), from_cache, wall_time)}.", "",
             "## Mean improvement over no reconfiguration", "",
             "Two units, each mean ± 95 % CI over sequences; above 0 (log) or 1 (ratio) is better.", "",
             "- **ratio**: per sequence, none / strategy of the run-averaged max Tr(P) and max error; for "
             "coverage C (eq. obj-coverage, negative here: overlap outweighs area when d_sen > d_mc, and more "
             "overlap is a more negative C), |C_none| / |C_strategy| of the run averages.",
             "- **log** (the unit of Table II of the authors' journal version, as their `make_plots_dkf.py` "
             "computes it): per event window (from an event epoch to the next, the last to T), epoch and "
             "sequence, ln max Tr(P) of none minus that of the strategy, and likewise the per-robot mean of "
             "ln(error); for coverage, ln|C| of none minus that of the strategy at each window's last "
             "epoch (an improvement while C < 0); pooled over the window's epochs and the sequences, "
             "averaged over events (their windows stop at the last event; ours add the last one). A log "
             "improvement of x is a factor e^x (Table II's 2.369 is ×10.7, not ×2.4).", "",
             "Table II (n = 7, four targets, 10 trials, the authors' DKF), log units: "
             + "; ".join(f"{m} " + ", ".join(f"{LABEL[s]} {v}" for s, v in TABLE_II[m].items())
                         for m in ("trace_P", "error", "coverage")) + ".", ""]
    for kind, table in tables.items():
        f = mean_ci_text
        lines += [f"### {kind} sequences", "",
                  "| n | strategy | max Tr(P) ratio | max Tr(P) log | Table II | error ratio | error log | Table II "
                  "| coverage ratio | coverage log | Table II | mean max Tr(P) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in table:
            t2 = {m: TABLE_II[m].get(r["strategy"], float("nan")) for m in TABLE_II}
            lines.append(f"| {r['n']} | {r['strategy']} | {f(r['trace_P'])} | {f(r['log_trace_P'])} | "
                         f"{t2['trace_P']:.3f} | {f(r['error'])} | {f(r['log_error'])} | {t2['error']:.3f} | "
                         f"{f(r['coverage'])} | {f(r['log_coverage'])} | {t2['coverage']:.3f} | "
                         f"{r['mean_max_trace_P']:.4g} |")
        if any(r["coverage_positive"] for r in table):
            lines += ["", "Coverage is positive in some of these runs: there the log unit's sign is reversed "
                      "(ln|C| none minus strategy is below 0 when the strategy covers more)."]
        lines.append("")
    lines += ["## The paper's claims, checked", ""]
    claims = check_claims(results, cfg)
    if not claims:  # the heading stood alone, with nothing under it
        lines.append("Not checked: each claim compares TCCG with greedy or ACCG, and this study's strategies "
                     f"are {', '.join(LABEL[s] for s in cfg.strategies)}.")
    for c in claims:
        lines.append(f"- **{c['claim']}**: {'holds' if c['holds'] else 'does not hold'} here.")
        lines += [f"  - {d}" for d in c["details"]]
    lines += study_ablation.claims_lines(results, cfg)
    solve = [t for r in results.values() for t in r["solve_times"] if t]
    if solve:
        lines += ["", f"Strategy solve time per event: median {np.median(solve) * 1e3:.1f} ms, "
                      f"max {np.max(solve) * 1e3:.1f} ms over {len(solve)} events."]
    if len(cfg.fusions) > 1:
        a, b = cfg.fusions
        lines += ["", "## Fusion rules compared", "",
                  f"The same sequences under the `{a}` and the `{b}` fusion rule. "
                  + " ".join(RULE_TEXT[rule] for rule in (a, b)) + " (See common/maths/fusion.py.) "
                  "Ratio: max Tr(P) / Tr(P) of the centralized filter, averaged over the run, mean ± 95 % CI over "
                  "sequences. NEES: mean over trackers, epochs and sequences (4 for a consistent filter; the "
                  "centralized filter's, shown last, is the reference).", "",
                  f"| n | kind | strategy | mean max Tr(P) {a} | mean max Tr(P) {b} | ratio {a} | ratio {b} | "
                  f"NEES {a} | NEES {b} | NEES central |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in fusion_table(results, cfg):
            ra, rb = r[a], r[b]
            lines.append(f"| {r['n']} | {r['kind']} | {r['strategy']} | {ra['mean_max_trace_P']:.4g} | "
                         f"{rb['mean_max_trace_P']:.4g} | {mean_ci_text(ra['ratio'])} | "
                         f"{mean_ci_text(rb['ratio'])} | {ra['nees']:.2f} | {rb['nees']:.2f} | "
                         f"{ra['central_nees']:.2f} |")
    if ablations:
        ablation = study_ablation.ablation_table(results, cfg)
        lines += [""] + study_ablation.ablation_lines(ablation)
        write_text(out / "ablations.json", json.dumps(ablation, indent=1))
    lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures]
    path = out / "report.md"
    write_text(path, "\n".join(lines) + "\n")
    if len(cfg.fusions) > 1:
        write_text(out / "fusion.json", json.dumps(fusion_table(results, cfg), indent=1))
    write_text(out / "table.json", json.dumps(tables, indent=1))
    claims = {f: claims_in_both_units(results, cfg, f) for f in cfg.fusions}
    write_text(out / "claims.json", json.dumps(claims, indent=1))
    return path


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="python -m orchestration.study", description="Reproduce the paper's simulation study.")
    p.add_argument("--out", default="runs/study")
    p.add_argument("--smoke", action="store_true", help="2 sequences, n = 5 only, T = 60, an event every 20 "
                                                            "(with --journal: T = 50 and its own schedule)")
    p.add_argument("--journal", action="store_true",
                   help="the authors' journal protocol: journal-n{5,6,7} presets, 10 sequences, T = 50, L = 10")
    p.add_argument("--ablations", action="store_true",
                   help="with --journal: also the ablations of the authors' effect (orchestration.study_ablation); "
                        "the tables' rule is then authors, compared with paper, unless --fusion is given")
    p.add_argument("--sequences", type=int)
    p.add_argument("--sizes", type=int, nargs="+")
    p.add_argument("--T", type=int)
    p.add_argument("--every", type=int)
    p.add_argument("--strategies", nargs="+", choices=STRATEGIES)
    p.add_argument("--fusion", choices=("paper", "hybrid", "authors"),
                   help="fusion rule of the tables and claims (authors: their implementation, noise-free sensing)")
    p.add_argument("--compare-fusion", choices=("paper", "hybrid", "authors"),
                   help="also run every job under this rule and compare the two in the report")
    p.add_argument("--model", choices=("paper", "ekf"),
                   help="the filters' prediction model (target.model): the paper's F or the extended KF's Jacobian")
    p.add_argument("--workers", type=int)
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the jobs on an existing Dask cluster (e.g. tcp://host:8786); --out must be shared")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.journal:
        cfg = StudyConfig(preset="journal", sequences=2 if args.smoke else 10, T=config.JOURNAL_T, L=10,
                          sizes=(5,) if args.smoke else (5, 6, 7))
    else:
        cfg = StudyConfig(sizes=(5,), sequences=2, T=60, every=20) if args.smoke else StudyConfig()
    # an explicit value is the user's, even 0 (refused below), never the default
    changes = {k: v for k, v in {"sequences": args.sequences, "T": args.T, "every": args.every}.items()
               if v is not None}
    if args.journal and args.every is not None:
        p.error("--every: the journal protocol (--journal) has its own event schedule; it cannot be combined")
    if args.sizes:
        changes["sizes"] = tuple(args.sizes)
    if args.strategies:
        changes["strategies"] = tuple(args.strategies)
    if args.ablations and not args.journal:
        p.error("--ablations needs --journal (the ablations are of the authors' protocol)")
    if args.ablations and not args.fusion:
        changes.update(fusion="authors", compare_fusion=args.compare_fusion or "paper")
    if args.fusion:
        changes["fusion"] = args.fusion
    if args.compare_fusion:
        changes["compare_fusion"] = args.compare_fusion
    if args.model:
        changes["model"] = args.model
    cfg = StudyConfig(**{**asdict(cfg), **changes})
    if args.compare_fusion and cfg.compare_fusion == cfg.fusion:
        how = "--fusion" if args.fusion else "the default of --ablations" if args.ablations else "the default --fusion"
        p.error(f"--compare-fusion: {cfg.fusion} is already the rule of the tables ({how}): nothing to compare it "
                f"with; give another rule than {cfg.fusion}")
    try:
        check_study(cfg, args.workers)
    except ConfigError as exc:
        p.error(str(exc))
    out = Path(args.out)
    todo = None
    if args.ablations:
        from orchestration.study_ablation import ablation_jobs

        todo = list({j.name: j for j in jobs(cfg) + ablation_jobs(cfg)}.values())
    return run_from_cli(cfg, out, args.workers, args.quiet, args.scheduler, todo,
                        lambda results, wall_time, from_cache: write_report(results, cfg, out, wall_time,
                                                                            args.ablations, from_cache),
                        identity={"study": "orchestration.study", "config": asdict(cfg), "ablations": args.ablations})


if __name__ == "__main__":
    sys.exit(main())
