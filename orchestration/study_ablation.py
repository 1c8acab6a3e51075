"""The study's explanations (issue 16): the ablations of the authors' effect on the journal
protocol, and the paper's three claims checked in both units of improvement.

    python -m orchestration.study --journal --ablations --out runs/journal

Ablations (:data:`ABLATIONS`), one column each, on the same paired sequences (the journal
protocol's seeds, ``random`` sequences) and each against its own no-reconfiguration baseline:

* ``a`` the authors' mode as is (``team.fusion = "authors"``; the self-loop from the first
  strategy's plan on);
* ``b`` self-loops but no edge: strategy ``keep`` (:class:`base_station.strategies.KeepStrategy`),
  at each event the current graph and weights sent again as a reconfiguration, no positions;
  one value, the same for every strategy's row;
* ``c`` the authors' mode without self-loops (``team.authors_self_loop = "never"``);
* ``d`` the paper's averaging consensus (``team.fusion = "paper"``, noisy sensing as in the
  paper: Tr(P) does not depend on the noise, the error does);
* ``e`` no formation synthesis (``formation.synthesize = false``, the authors' mode);
* ``f`` a complete graph from the start and no reconfiguration (``team.initial_graph =
  "complete"``), under the authors' rule (``f_authors``) and the paper's (``f_paper``): what the
  best topology gives, one value each.

The baseline of a, b, c, e and f_authors is the authors' ``none`` run, that of d and f_paper
the paper rule's ``none`` run: ``none`` never adopts a strategy's plan, so neither the
self-loop switch nor formation synthesis changes it (its runs are not repeated per variant).
Every cell is :func:`orchestration.study_tables.log_improvement` (Table II's unit, the same
pooling and sign) and the ratio of run means as in
:func:`orchestration.study_tables.improvement_table`, with 95 % CIs over sequences, for max
Tr(P), the error and coverage; ``share`` is the cell's log improvement over Table II's value of
that strategy (Table II is n = 7: at other team sizes the share is against the n = 7 value).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchestration.study_runs import LABEL, Job, StudyConfig, event_epochs
from orchestration.study_tables import (
    TABLE_II,
    _coverage_ratio,
    _mean_ci,
    claims_in_both_units,
    log_improvement,
    mean_ci_text,
)


@dataclass(frozen=True)
class Ablation:
    key: str
    title: str
    fusion: str  # the rule of its runs and of its baseline's
    variant: str = ""  # Job.variant of its runs (the baseline's is always "")
    strategy: str = ""  # a single strategy for every row ("keep", "none"), or "": each row's own


ABLATIONS = (
    Ablation("a", "authors' mode", "authors"),
    Ablation("b", "self-loop, no edge", "authors", strategy="keep"),
    Ablation("c", "authors', no self-loop", "authors", "noloop"),
    Ablation("d", "paper's consensus", "paper"),
    Ablation("e", "authors', no formation", "authors", "nosynth"),
    Ablation("f_authors", "complete graph, authors'", "authors", "complete", "none"),
    Ablation("f_paper", "complete graph, paper's", "paper", "complete", "none"),
)
KIND = "random"  # Table II's sequences
METRICS = (("trace_P", "max_trace_P", "max_trace_P"), ("error", "max_error", "gmean_error"),
           ("coverage", "coverage", "coverage"))  # (name, the ratio's series, the log's series)


def _strategies(cfg: StudyConfig) -> list[str]:
    return [s for s in cfg.strategies if s != "none"]


def _job(cfg: StudyConfig, n: int, seq: int, strategy: str, fusion: str, variant: str = "") -> Job:
    return Job(n, KIND, seq, strategy, fusion, cfg.model, cfg.preset, variant)


def _run(cfg: StudyConfig, ab: Ablation, n: int, seq: int, strategy: str) -> Job:
    """The job of an ablation's run in a strategy's row."""
    return _job(cfg, n, seq, ab.strategy or strategy, ab.fusion, ab.variant)


def ablation_jobs(cfg: StudyConfig) -> list[Job]:
    """Every job the ablation table reads (baselines included), each once, in a stable order."""
    todo: dict[str, Job] = {}
    for n in cfg.sizes:
        for seq in range(cfg.sequences):
            for ab in ABLATIONS:
                todo.setdefault(_job(cfg, n, seq, "none", ab.fusion).name, _job(cfg, n, seq, "none", ab.fusion))
                for strat in _strategies(cfg):
                    job = _run(cfg, ab, n, seq, strat)
                    todo.setdefault(job.name, job)
    return list(todo.values())


def improvement(none: list[dict], strategy: list[dict], events: list[int]) -> dict:
    """The improvement of paired runs (``none[s]`` and ``strategy[s]``: the metrics of
    :func:`orchestration.study_runs.job_metrics` of sequence s) in both units, each (mean, 95 %
    CI half width) over sequences: ``log_<metric>`` as :func:`log_improvement` (coverage at
    each window's end), ``<metric>`` the ratio of run means as ``improvement_table``'s."""
    def ser(runs, key):
        return np.array([r[key] for r in runs], float)

    cell = {}
    for name, ratio_key, log_key in METRICS:
        li = log_improvement(ser(none, log_key), ser(strategy, log_key), events, at_window_end=name == "coverage")
        cell[f"log_{name}"] = (li["mean"], li["ci"])
        base, mine = ser(none, ratio_key).mean(axis=1), ser(strategy, ratio_key).mean(axis=1)
        cell[name] = _mean_ci(_coverage_ratio(mine, base) if name == "coverage" else base / mine)
    return cell


def ablation_table(results: dict, cfg: StudyConfig) -> dict:
    """{"ablations": [{key, title}], "rows": [{n, strategy, cells: {key: cell}}]}: one row per
    (team size, strategy), one cell per ablation (:func:`improvement`, plus ``share_trace_P``
    and ``share_error``, its log improvement over Table II's value for the strategy)."""
    rows = []
    for n in cfg.sizes:
        events = event_epochs(cfg, n, KIND)
        for strat in _strategies(cfg):
            cells = {}
            for ab in ABLATIONS:
                none = [results[_job(cfg, n, s, "none", ab.fusion).name] for s in range(cfg.sequences)]
                mine = [results[_run(cfg, ab, n, s, strat).name] for s in range(cfg.sequences)]
                cell = improvement(none, mine, events)
                for m in ("trace_P", "error"):
                    cell[f"share_{m}"] = cell[f"log_{m}"][0] / TABLE_II[m].get(strat, float("nan"))
                cells[ab.key] = cell
            rows.append({"n": n, "strategy": strat, "cells": cells})
    return {"kind": KIND, "ablations": [{"key": ab.key, "title": ab.title, "fusion": ab.fusion,
                                         "variant": ab.variant, "strategy": ab.strategy} for ab in ABLATIONS],
            "rows": rows}


def ablation_lines(table: dict) -> list[str]:
    """The report's section of the ablation table (markdown lines)."""
    abl = table["ablations"]
    head = "| n | strategy | " + " | ".join(f"{a['key']}: {a['title']}" for a in abl) + " |"
    rule = "|---|---|" + "---|" * len(abl)
    lines = ["## Ablations: where the authors' effect comes from", "",
             "On the journal protocol's `random` sequences, the same paired sequences in every column; each "
             "column against its own no-reconfiguration run (the authors' `none` for a, b, c, e, f-authors; "
             "the paper rule's `none` for d and f-paper). Cells: log improvement (Table II's unit, pooled as "
             "in the tables above) / ratio of run means, each mean ± 95 % CI over sequences. "
             "a: `team.fusion = \"authors\"`; b: strategy `keep` (at each event the current graph and "
             "weights sent again as a reconfiguration: only the self-loop changes; one value, repeated in "
             "every row); c: `team.authors_self_loop = \"never\"`; d: the paper's averaging consensus "
             "(noisy sensing: the error column is not noise-free there); e: `formation.synthesize = false`; "
             "f: `team.initial_graph = \"complete\"` and no reconfiguration (the best any topology can do; "
             "one value, repeated).", ""]
    for title, m in (("max Tr(P)", "trace_P"), ("error", "error"), ("coverage", "coverage")):
        lines += [f"### {title}", "", head, rule]
        for r in table["rows"]:
            lines.append(f"| {r['n']} | {LABEL[r['strategy']]} | "
                         + " | ".join(f"{mean_ci_text(cell[f'log_{m}'])} / {mean_ci_text(cell[m])}"
                                      for cell in (r["cells"][a["key"]] for a in abl)) + " |")
        lines.append("")
    lines += ["### Share of the published effect that survives", "",
              "Each column's log improvement divided by Table II's value for the strategy (n = 7: "
              + ", ".join(f"{LABEL[s]} {v}" for s, v in TABLE_II["trace_P"].items()) + " for max Tr(P); "
              + ", ".join(f"{LABEL[s]} {v}" for s, v in TABLE_II["error"].items()) + " for the error), "
              "max Tr(P) / error.", "", head, rule]
    for r in table["rows"]:
        lines.append(f"| {r['n']} | {LABEL[r['strategy']]} | "
                     + " | ".join(f"{100 * r['cells'][a['key']]['share_trace_P']:.0f} % / "
                                  f"{100 * r['cells'][a['key']]['share_error']:.0f} %" for a in abl) + " |")
    return lines + [""]


def claims_lines(results: dict, cfg: StudyConfig) -> list[str]:
    """The paper's three claims in both units of improvement over none, per fusion rule of the
    study (markdown lines; :func:`orchestration.study_tables.claims_in_both_units`)."""
    lines = []
    for fusion in cfg.fusions:
        claims = claims_in_both_units(results, cfg, fusion)
        if not claims:
            continue
        lines += ["", f"### In both units of improvement over none, fusion rule `{fusion}`", "",
                  "A claim holds in a unit when its strategy has the largest mean improvement at every team "
                  "size, by more than a relative 1e-9 (a tie fails: the claim is that the strategy is better).", ""]
        for c in claims:
            verdict = "; ".join(f"{u} **{'holds' if c[u]['holds'] else 'fails'}**" for u in ("ratio", "log"))
            lines.append(f"- {c['claim']}: {verdict}.")
            for u in ("ratio", "log"):
                lines += [f"  - {u}: {d}" for d in c[u]["details"]]
    return lines
