"""The study's numbers (orchestration.study): per-epoch series across jobs, the improvement over
no reconfiguration as a ratio and in Table II's unit (the mean log ratio over event windows),
the two fusion rules side by side, and the paper's claims checked."""

from __future__ import annotations

import math

import numpy as np

from orchestration.study_runs import LABEL, Job, StudyConfig, event_epochs

#: Table II of the authors' journal version: mean improvement over no reconfiguration in mean log
#: ratio units (n = 7, four targets, 10 trials), per metric and strategy
TABLE_II = {"trace_P": {"accg": 2.012, "tccg": 2.369, "greedy": 1.884},
            "error": {"accg": 0.686, "tccg": 0.855, "greedy": 0.621},
            "coverage": {"accg": 0.012, "tccg": 0.103, "greedy": -0.112}}


def _mean_ci(values: np.ndarray) -> tuple[float, float]:
    """Mean and the half width of its 95 % t confidence interval."""
    from scipy import stats

    values = np.asarray(values, float)
    if len(values) < 2:
        return float(values.mean()), float("nan")
    half = stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
    return float(values.mean()), float(half)


def mean_ci_text(mc: tuple[float, float], fmt: str = ".3f", ci_fmt: str | None = None) -> str:
    """``mean ± half width`` of :func:`_mean_ci`; the mean alone when there is no interval (one sequence)."""
    m, c = mc
    return f"{m:{fmt}}" if math.isnan(c) else f"{m:{fmt}} ± {c:{ci_fmt or fmt}}"


def series(results: dict, cfg: StudyConfig, n: int, kind: str, strategy: str, metric: str,
           fusion: str | None = None) -> np.ndarray:
    """(sequences, T) array of one metric (of the study's fusion rule unless ``fusion`` is given)."""
    fusion = cfg.fusion if fusion is None else fusion
    return np.array([results[Job(n, kind, s, strategy, fusion, cfg.model, cfg.preset).name][metric]
                     for s in range(cfg.sequences)])


def ratio_improvement(none, strategy) -> tuple[float, float]:
    """The improvement as a ratio of run means: per trial (row of the paired (trials, T) series),
    none's mean over epochs divided by the strategy's; mean over trials and the half width of its
    95 % t interval. Above 1 is better for a metric where lower is better (max Tr P, max error)."""
    none, strategy = np.asarray(none, float), np.asarray(strategy, float)
    return _mean_ci(none.mean(axis=1) / strategy.mean(axis=1))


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
        base_tr = series(results, cfg, n, kind, "none", "max_trace_P")
        base_err = series(results, cfg, n, kind, "none", "max_error")
        base_cov = series(results, cfg, n, kind, "none", "coverage").mean(axis=1)
        for strat in cfg.strategies:
            if strat == "none":
                continue
            tr = series(results, cfg, n, kind, strat, "max_trace_P")
            err = series(results, cfg, n, kind, strat, "max_error")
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
                         "trace_P": ratio_improvement(base_tr, tr), "error": ratio_improvement(base_err, err),
                         "coverage": _mean_ci(_coverage_ratio(cov, base_cov)),
                         "mean_max_trace_P": float(tr.mean(axis=1).mean()), **logs})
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


#: the paper's three claims: (text, the strategy that should win, sequence kind, first window only)
PAPER_CLAIMS = (("TCCG has the lowest max Tr(P) for every team size", "tccg", "random", False),
                ("greedy is best early in a run", "greedy", "random", True),  # between the first and second event
                ("TCCG is best in the single-robot worst case", "tccg", "same", False))


def paper_claims(cfg: StudyConfig, present: list[str]) -> list[tuple]:
    """The claims the study can check: those whose sequence kind it ran and whose winner it has."""
    return [c for c in PAPER_CLAIMS if c[2] in cfg.kinds and c[1] in present]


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
            rival = min((s for s in vals if s != winner), key=lambda s: vals[s])
            # a tie (within a relative 1e-9) fails: the claim is that the winner is better
            ok = vals[winner] < vals[rival] * (1 - 1e-9)
            holds &= ok
            span = "" if window is None else f", epochs {window[0]}-{window[1] - 1}"
            tie = abs(vals[winner] - vals[rival]) <= 1e-9 * vals[rival]
            above = f" ({LABEL[winner]} {100 * (vals[winner] / vals[rival] - 1):.1f} % above {LABEL[rival]})"
            details.append(f"n={n}{span}: " + ", ".join(f"{s} {v:.4g}" for s, v in vals.items())
                           + ("" if ok else f" (a tie with {LABEL[rival]})" if tie else above))
        return {"claim": claim, "holds": holds, "details": details}

    return [lowest(*c) for c in paper_claims(cfg, present)]


def claims_in_both_units(results: dict, cfg: StudyConfig, fusion: str | None = None) -> list[dict]:
    """The paper's three claims as improvements over no reconfiguration (max Tr(P)), in both units.

    Claims 1 and 3 (TCCG best on ``random`` / ``same`` sequences) take the whole run, claim 2
    (greedy best early) the first event window. ``ratio``: the mean over sequences of none's run
    (or window) mean of max Tr(P) over the strategy's, as :func:`improvement_table`; ``log``:
    :func:`log_improvement`'s mean (or its first window's mean). A claim holds in a unit when its
    strategy's improvement is above every other's by more than a relative 1e-9 at every team
    size: a tie fails. Each unit gets ``holds``, ``details`` (one line per n), ``values`` and
    ``margin``: per n, the winner's improvement minus its best rival's, paired by sequence
    (mean, 95 % CI half width), which says whether a holds or fails is more than noise.
    Needs ``none`` and TCCG and another strategy; [] otherwise.
    """
    fusion = cfg.fusion if fusion is None else fusion
    present = [s for s in ("greedy", "accg", "tccg") if s in cfg.strategies]
    if "none" not in cfg.strategies or "tccg" not in present or len(present) < 2:
        return []

    def improvements(n: int, kind: str, early: bool) -> tuple[dict, tuple]:
        events = event_epochs(cfg, n, kind)
        windows = event_windows(events, cfg.T)
        a, b = windows[0] if early and windows else (0, cfg.T)
        base = series(results, cfg, n, kind, "none", "max_trace_P", fusion)
        out: dict = {"ratio": {}, "log": {}}
        per_seq: dict = {"ratio": {}, "log": {}}  # per sequence, for the paired margin
        for s in present:
            tr = series(results, cfg, n, kind, s, "max_trace_P", fusion)
            li = log_improvement(base, tr, events)
            per_seq["ratio"][s] = base[:, a:b].mean(axis=1) / tr[:, a:b].mean(axis=1)
            per_seq["log"][s] = ((np.log(base[:, a:b]) - np.log(tr[:, a:b])).mean(axis=1) if early
                                 else np.asarray(li["per_trial"]))
            out["ratio"][s] = float(np.mean(per_seq["ratio"][s]))
            out["log"][s] = li["per_event"][0] if early and li["per_event"] else li["mean"]
        return out, (a, b), per_seq

    def claim(text: str, winner: str, kind: str, early: bool = False) -> dict:
        per_n = {n: improvements(n, kind, early) for n in cfg.sizes}
        res: dict = {"claim": text, "kind": kind, "fusion": fusion}
        for unit in ("ratio", "log"):
            holds, details = True, []
            margins = {}
            for n, (vals, (a, b), per_seq) in per_n.items():
                v = vals[unit]
                rival = max((s for s in v if s != winner), key=lambda s: v[s])
                ok = v[winner] > v[rival] + 1e-9 * max(abs(v[winner]), abs(v[rival]))
                holds &= ok
                gap = abs(v[winner] - v[rival]) <= 1e-9 * max(abs(v[winner]), abs(v[rival]))
                note = ("" if ok else f" (a tie with {LABEL[rival]})" if gap else f" ({LABEL[rival]} is better)")
                # the winner's margin over its best rival, paired by sequence, with its 95 % CI
                margins[n] = _mean_ci(per_seq[unit][winner] - per_seq[unit][rival])
                span = f", epochs {a}-{b - 1}" if early else ""
                details.append(f"n={n}{span}: " + ", ".join(f"{LABEL[s]} {x:.4g}" for s, x in v.items()) + note
                               + f"; {LABEL[winner]} − {LABEL[rival]} {mean_ci_text(margins[n], '.4g', '.2g')} "
                               "(paired, 95 % CI)")
            res[unit] = {"holds": bool(holds), "details": details, "margin": margins,
                         "values": {n: vals[unit] for n, (vals, _, _) in per_n.items()}}
        return res

    return [claim(*c) for c in paper_claims(cfg, present)]
