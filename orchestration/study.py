"""The paper's simulation study (Section VI), reproduced: runs, table, claims, plots, report.

    python -m orchestration.study --out runs/study            # the whole study (in memory)
    python -m orchestration.study --smoke --out /tmp/s         # a few sequences, short T

Design
------
* Team sizes n in {5, 6, 7}; for each, ``sequences`` deterioration sequences of two kinds:
  ``random`` (a random robot every f epochs) and ``same`` (one robot, drawn per sequence, at
  every event: the paper's worst case). Every strategy (none, greedy, accg, tccg) runs on the
  *same* sequence: the scenario seed is the sequence's, so schedule, deterioration matrices and
  noise are identical and the comparison is paired.
* One run database per (n, kind, sequence, strategy), in ``<out>/runs/``. A run whose database
  is marked complete is not run again: a rerun resumes.
* Runs go to a process pool on the available cores.
* Fusion rule (issue 8): ``fusion`` is the rule of the tables, claims and figures (the paper's by
  default, or ``hybrid``); ``compare_fusion`` runs every job again under a second rule on the same
  sequences, and the report gets a section comparing the two (max Tr(P), ratio to the
  centralized filter, NEES). Jobs of the paper's rule keep their file names, so a cache of a
  paper-only study is reused.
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

import argparse
import json
import math
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.scenario import config

STRATEGIES = ("none", "greedy", "accg", "tccg")
LABEL = {"none": "none", "greedy": "greedy", "accg": "ACCG", "tccg": "TCCG"}
KINDS = ("random", "same")
#: Table II of the authors' journal version: mean improvement over no reconfiguration in mean log
#: ratio units (n = 7, four targets, 10 trials), per metric and strategy
TABLE_II = {"trace_P": {"accg": 2.012, "tccg": 2.369, "greedy": 1.884},
            "error": {"accg": 0.686, "tccg": 0.855, "greedy": 0.621},
            "coverage": {"accg": 0.012, "tccg": 0.103, "greedy": -0.112}}


@dataclass(frozen=True)
class StudyConfig:
    sizes: tuple = (5, 6, 7)
    sequences: int = 20
    strategies: tuple = STRATEGIES
    kinds: tuple = KINDS
    T: int = 300
    every: int = 50
    L: int = 15
    n_e: int = 1
    base_seed: int = 1000
    fusion: str = "paper"  # the rule of the tables and claims: paper | hybrid
    compare_fusion: str = ""  # a second rule run on the same sequences and compared in the report
    model: str = "paper"  # the filters' prediction model (target.model): paper | ekf
    preset: str = "paper"  # paper (paper-n{n}, every / T / L as above) | journal (journal-n{n}'s schedule)

    @property
    def fusions(self) -> tuple:
        return (self.fusion,) + ((self.compare_fusion,) if self.compare_fusion and self.compare_fusion != self.fusion
                                 else ())


@dataclass(frozen=True)
class Job:
    n: int
    kind: str
    seq: int
    strategy: str
    fusion: str = "paper"
    model: str = "paper"
    preset: str = "paper"

    @property
    def name(self) -> str:
        suffix = (("" if self.fusion == "paper" else f"-{self.fusion}")
                  + ("" if self.model == "paper" else f"-{self.model}"))
        prefix = "" if self.preset == "paper" else f"{self.preset}-"
        return f"{prefix}n{self.n}-{self.kind}-s{self.seq:02d}-{self.strategy}{suffix}"

    def meta(self) -> str:
        """The job as recorded in its run database (``preset`` only when not the paper's, so a
        paper job records what it recorded before presets existed)."""
        d = asdict(self)
        if self.preset == "paper":
            del d["preset"]
        return json.dumps(d)


def jobs(cfg: StudyConfig) -> list[Job]:
    return [Job(n, kind, seq, strat, fusion, cfg.model, cfg.preset)
            for fusion in cfg.fusions for n in cfg.sizes for kind in cfg.kinds
            for seq in range(cfg.sequences) for strat in cfg.strategies]


def job_scenario(cfg: StudyConfig, job: Job) -> config.Scenario:
    seed = cfg.base_seed + 100 * job.n + job.seq
    # the journal presets carry their own event schedule (first event at 1, every journal_every(n))
    det: dict = {"mode": job.kind} if job.preset == "journal" else {"mode": job.kind, "every": cfg.every}
    if job.kind == "same":
        det["robot"] = int(np.random.default_rng(seed).integers(job.n))
    overrides = {"team": {"n": job.n, "L": cfg.L}, "time": {"T": cfg.T}, "deterioration": det,
                 "reconfig": {"strategy": job.strategy, "n_e": cfg.n_e}, "run": {"seed": seed}}
    if job.fusion != "paper":
        overrides["team"]["fusion"] = job.fusion
    if job.model != "paper":
        overrides["target"] = {"model": job.model}
    return config.load(f"{job.preset}-n{job.n}", overrides)


def event_epochs(cfg: StudyConfig, n: int, kind: str) -> list[int]:
    """The epochs of the deterioration events of (n, kind): the same for every sequence and
    strategy (only the robots differ), read from the jobs' own schedule."""
    from target_sim.schedule import deterioration_schedule

    scenario = job_scenario(cfg, Job(n, kind, 0, "none", cfg.fusion, cfg.model, cfg.preset))
    return sorted({k for k, _ in deterioration_schedule(scenario, np.random.default_rng(0))})


def run_job(cfg: StudyConfig, job: Job, out: Path) -> dict:
    """Run one job unless its database is complete; return its per-epoch metrics."""
    from orchestration.engine import run_in_memory
    from orchestration.rundb import open_existing

    path = out / "runs" / f"{job.name}.sqlite"
    if path.exists():
        db = open_existing(path)
        if db.meta().get("complete") == "1":
            metrics = job_metrics(db)
            db.conn.close()
            return metrics
        db.conn.close()
    tmp = path.with_suffix(".partial")
    run = run_in_memory(job_scenario(cfg, job), tmp)
    run.db.set_meta("complete", "1")
    run.db.set_meta("job", job.meta())
    metrics = job_metrics(run.db)
    run.db.close()
    os.replace(tmp, path)
    return metrics


def coverage_series(db) -> np.ndarray:
    """Coverage of eq. (obj-coverage) of the robots' poses at every epoch."""
    from base_station.formation import FormationProblem, coverage

    px, py, pz = db.per_epoch("px"), db.per_epoch("py"), db.per_epoch("pz")
    scenario = json.loads(db.meta()["scenario"])
    n = px.shape[1]
    d_sen = scenario["sensing"]["d_sen"]
    prob = FormationProblem(adjacency=np.zeros((n, n), bool), d_s=scenario["formation"]["d_s"],
                            d_mc=scenario["formation"]["d_mc"], d_sen=np.broadcast_to(np.asarray(d_sen, float), (n,)),
                            box_min=np.asarray(scenario["formation"]["box_min"], float),
                            box_max=np.asarray(scenario["formation"]["box_max"], float),
                            target=np.zeros(3), must_see=np.zeros(n, bool))
    return np.array([coverage(prob, np.column_stack([px[k], py[k], pz[k]])) for k in range(px.shape[0])])


def job_metrics(db) -> dict:
    tr = db.per_epoch("trace_P")
    err = db.per_epoch("err")
    with np.errstate(divide="ignore"):
        log_err = np.log(err)
    return {
        "max_trace_P": np.nanmax(tr, axis=1).tolist(),
        "max_error": np.nanmax(err, axis=1).tolist(),
        # exp of the per-robot mean of ln(error): ln of it is the authors' per-epoch error value
        "gmean_error": np.exp(np.nanmean(log_err, axis=1)).tolist(),
        "central_trace_P": db.centralized_column("trace_P").tolist(),
        "mean_nees": np.nanmean(db.per_epoch("nees"), axis=1).tolist(),
        "central_nees": db.centralized_column("nees").tolist(),
        "coverage": coverage_series(db).tolist(),
        "events": [(e["k"], e["robot"], e["status"]) for e in db.events()],
        "solve_times": [e["solve_time"] for e in db.events()],
    }


def run_all(cfg: StudyConfig, out: Path, workers: int | None = None, progress: bool = True) -> dict:
    """Run (or load) every job; returns {job name: metrics}."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    todo = jobs(cfg)
    results: dict = {}
    workers = workers or os.cpu_count() or 1
    with tqdm(total=len(todo), unit="run", desc="study", disable=not progress) as bar:
        if workers == 1:
            for job in todo:
                results[job.name] = run_job(cfg, job, out)
                bar.update(1)
        else:
            # spawn, not fork: a parent that has a Zenoh session open must never fork
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
            try:
                futures = {pool.submit(run_job, cfg, job, out): job for job in todo}
                for fut in as_completed(futures):
                    results[futures[fut].name] = fut.result()
                    bar.update(1)
            except BaseException:
                # interrupted or a run failed: stop the workers now, keep what is cached
                pool.shutdown(wait=False, cancel_futures=True)
                for child in multiprocessing.active_children():
                    child.terminate()
                raise
            pool.shutdown()
    return results


# --- analysis --------------------------------------------------------------------------
def _mean_ci(values: np.ndarray) -> tuple[float, float]:
    """Mean and the half width of its 95 % t confidence interval."""
    from scipy import stats

    values = np.asarray(values, float)
    if len(values) < 2:
        return float(values.mean()), float("nan")
    half = stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
    return float(values.mean()), float(half)


def series(results: dict, cfg: StudyConfig, n: int, kind: str, strategy: str, metric: str,
           fusion: str | None = None) -> np.ndarray:
    """(sequences, T) array of one metric (of the study's fusion rule unless ``fusion`` is given)."""
    fusion = cfg.fusion if fusion is None else fusion
    return np.array([results[Job(n, kind, s, strategy, fusion, cfg.model, cfg.preset).name][metric]
                     for s in range(cfg.sequences)])


def event_windows(events, T: int) -> list[tuple[int, int]]:
    """The event windows [start, stop) of a run of T epochs: from each event epoch to the next
    one, and from the last to T. Epochs before the first event belong to no window."""
    e = sorted({int(k) for k in events if 0 <= int(k) < T})
    return list(zip(e, e[1:] + [T]))


def log_improvement(none, strategy, events, higher_is_better: bool = False, at_window_end: bool = False) -> dict:
    """The improvement of Table II of the authors' journal version: the mean log ratio.

    ``none`` and ``strategy`` are paired (trials, T) series of one metric (trial s of both ran
    on the same sequence), ``events`` the event epochs. Per trial, epoch and event window
    (:func:`event_windows`), d = ln|none| - ln|strategy| (strategy minus none when
    ``higher_is_better``: above 0 is better either way); d is pooled over the window's epochs
    and the trials (every trial has the same windows), giving one mean per event, and the
    improvement is the mean over events. ``at_window_end``: one value per window, at its last
    epoch, instead of every epoch of it (coverage: the formation the event's plan led to).
    As the authors' ``make_plots_dkf.py`` computes it, except that their windows stop at the
    last event and this one also has the window from the last event to T.

    Returns mean, ci (the half width of the 95 % t interval over the per-trial means over
    events, whose mean is ``mean``), per_event (mean per window) and per_trial.
    """
    none, strategy = np.asarray(none, float), np.asarray(strategy, float)
    d = np.log(np.abs(none)) - np.log(np.abs(strategy))
    if higher_is_better:
        d = -d
    windows = event_windows(events, d.shape[1])
    if not windows:
        nan = float("nan")
        return {"mean": nan, "ci": nan, "per_event": [], "per_trial": [nan] * d.shape[0]}
    per = np.column_stack([d[:, b - 1] if at_window_end else d[:, a:b].mean(axis=1) for a, b in windows])
    per_trial = per.mean(axis=1)
    _, ci = _mean_ci(per_trial)
    return {"mean": float(per.mean(axis=0).mean()), "ci": ci, "per_event": per.mean(axis=0).tolist(),
            "per_trial": per_trial.tolist()}


def fusion_table(results: dict, cfg: StudyConfig) -> list[dict]:
    """Both fusion rules on the same sequences: per (n, kind, strategy) and rule, the mean over
    sequences of the run-averaged max Tr(P), of its ratio to the centralized filter, and of the
    team's NEES (mean over trackers and epochs); the centralized NEES for reference."""
    rows = []
    for n in cfg.sizes:
        for kind in cfg.kinds:
            for strat in cfg.strategies:
                row = {"n": n, "kind": kind, "strategy": strat}
                for fusion in cfg.fusions:
                    tr = series(results, cfg, n, kind, strat, "max_trace_P", fusion)
                    central = series(results, cfg, n, kind, strat, "central_trace_P", fusion)
                    nees = series(results, cfg, n, kind, strat, "mean_nees", fusion)
                    row[fusion] = {"mean_max_trace_P": float(tr.mean()),
                                   "ratio": _mean_ci((tr / central).mean(axis=1)),
                                   "nees": float(np.nanmean(nees)),
                                   "central_nees": float(np.nanmean(series(results, cfg, n, kind, strat,
                                                                           "central_nees", fusion)))}
                rows.append(row)
    return rows


def improvement_table(results: dict, cfg: StudyConfig, kind: str = "random") -> list[dict]:
    """Mean improvement over no reconfiguration, per strategy and team size, with 95 % CIs.

    Per sequence: improvement = (mean over epochs of max Tr P without reconfiguration) / (the
    same with the strategy); likewise max error. Coverage C (eq. obj-coverage) is negative for
    dense teams (every run of the paper's and the journal presets: d_sen > d_mc), where more
    overlap is a more negative C: its ratio is |C_none| / |C_strategy| when both run means are
    negative, C_strategy / C_none when both are positive (nan otherwise), above 1 better.
    In Table II's units (:func:`log_improvement`, ``log_*``): max Tr P; the error as the
    per-robot mean of ln(error); ln|C| at the end of each event window, none minus strategy as
    the authors take it (above 0 better while C < 0, reversed where C > 0: ``coverage_positive``).
    """
    rows = []
    for n in cfg.sizes:
        events = event_epochs(cfg, n, kind)
        ser = {m: series(results, cfg, n, kind, "none", m) for m in ("max_trace_P", "gmean_error", "coverage")}
        base_tr = series(results, cfg, n, kind, "none", "max_trace_P").mean(axis=1)
        base_err = series(results, cfg, n, kind, "none", "max_error").mean(axis=1)
        base_cov = series(results, cfg, n, kind, "none", "coverage").mean(axis=1)
        for strat in cfg.strategies:
            if strat == "none":
                continue
            tr = series(results, cfg, n, kind, strat, "max_trace_P").mean(axis=1)
            err = series(results, cfg, n, kind, strat, "max_error").mean(axis=1)
            cov = series(results, cfg, n, kind, strat, "coverage").mean(axis=1)
            logs = {}
            for key, metric in (("log_trace_P", "max_trace_P"), ("log_error", "gmean_error"),
                                ("log_coverage", "coverage")):
                li = log_improvement(ser[metric], series(results, cfg, n, kind, strat, metric), events,
                                     at_window_end=metric == "coverage")
                logs[key] = (li["mean"], li["ci"])
                logs[f"{key}_per_event"] = li["per_event"]
            # ln|C| none minus strategy is an improvement while C < 0 only
            logs["coverage_positive"] = bool((ser["coverage"] > 0).any()
                                             or (series(results, cfg, n, kind, strat, "coverage") > 0).any())
            rows.append({"n": n, "kind": kind, "strategy": strat,
                         "trace_P": _mean_ci(base_tr / tr), "error": _mean_ci(base_err / err),
                         "coverage": _mean_ci(_coverage_ratio(cov, base_cov)),
                         "mean_max_trace_P": float(tr.mean()), **logs})
    return rows


def _coverage_ratio(cov: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Per sequence, how many times better the strategy's run-mean coverage is than none's:
    |base| / |cov| where both are negative (less overlap), cov / base where both are positive."""
    cov, base = np.asarray(cov, float), np.asarray(base, float)
    out = np.full(cov.shape, np.nan)
    neg, pos = (cov < 0) & (base < 0), (cov > 0) & (base > 0)
    out[neg] = base[neg] / cov[neg]
    out[pos] = cov[pos] / base[pos]
    return out


def check_claims(results: dict, cfg: StudyConfig) -> list[dict]:
    """The paper's three claims, measured."""
    claims = []
    present = [s for s in ("greedy", "accg", "tccg") if s in cfg.strategies]
    if "tccg" not in present or len(present) < 2:
        return claims

    def mean_tr(n, kind, strat, window=None):
        a = series(results, cfg, n, kind, strat, "max_trace_P")
        if window is not None:
            a = a[:, window[0]:window[1]]
        return float(a.mean())

    def first_window(n: int, kind: str):
        """Between the first and the second event (the first event window)."""
        windows = event_windows(event_epochs(cfg, n, kind), cfg.T)
        return windows[0] if windows else (0, cfg.T)

    def lowest(claim: str, winner: str, kind: str, early: bool = False) -> dict:
        """Whether ``winner`` has the lowest mean max Tr(P) at every team size, and by how much not."""
        details, holds = [], True
        for n in cfg.sizes:
            window = first_window(n, kind) if early else None
            vals = {s: mean_tr(n, kind, s, window) for s in present}
            best = min(vals, key=lambda s: (vals[s], s != winner))  # a tie goes to the winner
            holds &= best == winner
            span = "" if window is None else f", epochs {window[0]}-{window[1] - 1}"
            details.append(f"n={n}{span}: " + ", ".join(f"{s} {v:.4g}" for s, v in vals.items())
                           + ("" if best == winner else
                              f" ({LABEL[winner]} {100 * (vals[winner] / vals[best] - 1):.1f} % above {LABEL[best]})"))
        return {"claim": claim, "holds": holds, "details": details}

    if "random" in cfg.kinds:
        # 1. TCCG has the lowest max Tr(P) for every team size (random sequences, whole run)
        claims.append(lowest("TCCG has the lowest max Tr(P) for every team size", "tccg", "random"))
        # 2. greedy is best early (between the first and the second event)
        if "greedy" in present:
            claims.append(lowest("greedy is best early in a run", "greedy", "random", early=True))
    # 3. TCCG is best in the single-robot worst case
    if "same" in cfg.kinds:
        claims.append(lowest("TCCG is best in the single-robot worst case", "tccg", "same"))
    return claims


def write_report(results: dict, cfg: StudyConfig, out: Path, wall_time: float) -> Path:
    from orchestration import plots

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
             f"{len(results)} runs, wall time {wall_time:.0f} s.", "",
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
        f = lambda mc: f"{mc[0]:.3f} ± {mc[1]:.3f}"  # noqa: E731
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
    for c in check_claims(results, cfg):
        lines.append(f"- **{c['claim']}**: {'holds' if c['holds'] else 'does not hold'} here.")
        lines += [f"  - {d}" for d in c["details"]]
    solve = [t for r in results.values() for t in r["solve_times"] if t]
    if solve:
        lines += ["", f"Strategy solve time per event: median {np.median(solve) * 1e3:.1f} ms, "
                      f"max {np.max(solve) * 1e3:.1f} ms over {len(solve)} events."]
    if len(cfg.fusions) > 1:
        a, b = cfg.fusions
        lines += ["", "## Fusion rules compared", "",
                  f"The same sequences under the `{a}` and the `{b}` fusion rule (`hybrid`: consensus on the prior "
                  "and, separately, on the measurement information, Battistelli et al. 2015; "
                  "see common/maths/fusion.py). "
                  "Ratio: max Tr(P) / Tr(P) of the centralized filter, averaged over the run, mean ± 95 % CI over "
                  "sequences. NEES: mean over trackers, epochs and sequences (4 for a consistent filter; the "
                  "centralized filter's, shown last, is the reference).", "",
                  f"| n | kind | strategy | mean max Tr(P) {a} | mean max Tr(P) {b} | ratio {a} | ratio {b} | "
                  f"NEES {a} | NEES {b} | NEES central |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in fusion_table(results, cfg):
            ra, rb = r[a], r[b]
            lines.append(f"| {r['n']} | {r['kind']} | {r['strategy']} | {ra['mean_max_trace_P']:.4g} | "
                         f"{rb['mean_max_trace_P']:.4g} | {ra['ratio'][0]:.3f} ± {ra['ratio'][1]:.3f} | "
                         f"{rb['ratio'][0]:.3f} ± {rb['ratio'][1]:.3f} | {ra['nees']:.2f} | {rb['nees']:.2f} | "
                         f"{ra['central_nees']:.2f} |")
    lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    if len(cfg.fusions) > 1:
        (out / "fusion.json").write_text(json.dumps(fusion_table(results, cfg), indent=1))
    (out / "table.json").write_text(json.dumps(tables, indent=1))
    return path


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Reproduce the paper's simulation study.")
    p.add_argument("--out", default="runs/study")
    p.add_argument("--smoke", action="store_true", help="2 sequences, n = 5 only, T = 60")
    p.add_argument("--journal", action="store_true",
                   help="the authors' journal protocol: journal-n{5,6,7} presets, 10 sequences, T = 50, L = 10")
    p.add_argument("--sequences", type=int)
    p.add_argument("--sizes", type=int, nargs="+")
    p.add_argument("--T", type=int)
    p.add_argument("--every", type=int)
    p.add_argument("--strategies", nargs="+", choices=STRATEGIES)
    p.add_argument("--fusion", choices=("paper", "hybrid"), help="fusion rule of the tables and claims")
    p.add_argument("--compare-fusion", choices=("paper", "hybrid"),
                   help="also run every job under this rule and compare the two in the report")
    p.add_argument("--model", choices=("paper", "ekf"),
                   help="the filters' prediction model (target.model): the paper's F or the extended KF's Jacobian")
    p.add_argument("--workers", type=int)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.journal:
        cfg = StudyConfig(preset="journal", sequences=2 if args.smoke else 10, T=config.JOURNAL_T, L=10,
                          sizes=(5,) if args.smoke else (5, 6, 7))
    else:
        cfg = StudyConfig(sizes=(5,), sequences=2, T=60, every=20) if args.smoke else StudyConfig()
    changes = {k: v for k, v in {"sequences": args.sequences, "T": args.T, "every": args.every}.items() if v}
    if args.sizes:
        changes["sizes"] = tuple(args.sizes)
    if args.strategies:
        changes["strategies"] = tuple(args.strategies)
    if args.fusion:
        changes["fusion"] = args.fusion
    if args.compare_fusion:
        changes["compare_fusion"] = args.compare_fusion
    if args.model:
        changes["model"] = args.model
    cfg = StudyConfig(**{**asdict(cfg), **changes})
    if cfg.preset == "journal" and not set(cfg.sizes) <= {5, 6, 7}:
        p.error(f"--journal: the journal presets are n = 5, 6, 7; got --sizes {' '.join(map(str, cfg.sizes))}")
    out = Path(args.out)
    signal.signal(signal.SIGTERM, _interrupt)
    t0 = time.perf_counter()
    results = run_all(cfg, out, args.workers, progress=not args.quiet)
    report = write_report(results, cfg, out, time.perf_counter() - t0)
    print(f"report: {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
