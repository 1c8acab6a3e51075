"""The run summary, computed from the run database (so it always agrees with the record).

``python -m orchestration.summary RUN`` prints a recorded run's summary as ``run_cluster.py``
printed it at the end of the run; RUN is a run folder (with ``run.sqlite``) or a run database.
A missing file or one that is not a run database is refused on one line, exit code 2.
"""

from __future__ import annotations

import json
import sqlite3
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from orchestration.rundb import RunDatabase, meta_json, open_existing, run_database, unreadable
from robot_agent.rounds import fate_counts

#: a realtime run that replaced more than this share of its consensus values gets a note saying so
REPLACED_NOTE = 0.5


@dataclass
class RunSummary:
    epochs: int
    n: int
    final_max_trace_P: float
    max_max_trace_P: float
    mean_max_trace_P: float
    max_error: float
    final_max_error: float
    centralized_mean_trace_P: float
    ratio_to_centralized: float  # mean over epochs of max_i Tr(P_i) / Tr(P_central)
    centralized_mean_nees: float
    events: int
    plans: int
    plan_versions: list
    event_statuses: dict
    reconfig_latency_s: list  # per plan: last heartbeat of the event's epoch -> plan received (Zenoh runs)
    #: per plan (ver > 0) that took effect: epochs from its activate_at to the last robot's first
    #: heartbeat under it (0: on time on every robot), from the estimates table
    plan_effect_delay: dict = None
    late_plans: int = 0  # plans robots received after starting their activation epoch (their counter)
    forged_plans: int = 0  # plans robots dropped for a missing or wrong signature (their counter)

    #: realtime runs only (None otherwise; left out of as_dict): the distribution of L_eff over
    #: robot-epochs {L_eff: count}, the share of consensus values replaced, the robot-epochs that
    #: ran into the next epoch or were cut short by it, and the robot-epochs recorded
    l_eff: dict | None = None
    replaced_share: float | None = None
    overran: int | None = None
    robot_epochs: int | None = None
    complete_share: float | None = None  # of robot-epochs, those with L_eff = L (every round complete)
    late_share: float | None = None  # of consensus values, those used in a later round than their own

    def __post_init__(self):
        if self.plan_effect_delay is None:
            self.plan_effect_delay = {}

    def as_dict(self) -> dict:
        out = asdict(self)
        if self.l_eff is None:  # a lockstep run's summary is what it was before issue 18
            for name in REALTIME_FIELDS:
                del out[name]
        return out

    def format(self) -> str:
        """The summary as the launcher prints it; a number the record does not have (NaN: no
        epoch with a value, e.g. no truth to measure the errors against) is printed as n/a."""
        lines = [
            f"epochs: {self.epochs}   trackers: {self.n}",
            f"max Tr(P) over trackers: final {_num(self.final_max_trace_P)}, worst {_num(self.max_max_trace_P)}, "
            f"mean {_num(self.mean_max_trace_P)}",
            f"centralized filter Tr(P): mean {_num(self.centralized_mean_trace_P)}  "
            # the mean of the per-epoch ratios, not the ratio of the two means beside it (.3f: .3g printed 1.004 as 1x)
            f"(team / centralized: {_num(self.ratio_to_centralized, '.3f')}x, mean over epochs of their ratio)",
            f"max position error: worst {_num(self.max_error)} m, final {_num(self.final_max_error)} m",
            f"deterioration events handled: {self.events}  "
            f"({', '.join(f'{k}: {v}' for k, v in sorted(self.event_statuses.items())) or 'none'})",
            f"plans published: {self.plans}   plan versions: {self.plan_versions}",
        ]
        if self.reconfig_latency_s:
            lat = np.array(self.reconfig_latency_s) * 1e3
            lines.append(f"reconfiguration latency (last heartbeat -> plan received): median {np.median(lat):.0f} ms, "
                         f"max {np.max(lat):.0f} ms")
        if self.plan_effect_delay or self.late_plans or self.forged_plans:
            late = {v: d for v, d in self.plan_effect_delay.items() if d > 0}
            lines.append(f"plans on time on every robot: {len(self.plan_effect_delay) - len(late)} of "
                         f"{len(self.plan_effect_delay)}" + (f" (late by epochs: {late})" if late else "")
                         + f"; late arrivals counted by the robots: {self.late_plans}; "
                         f"forged plans dropped: {self.forged_plans}")
        if self.l_eff is not None:
            lines.append(f"effective rounds L_eff per robot-epoch: {dict(sorted(self.l_eff.items()))} "
                         f"(every round complete: {_num(100 * self.complete_share, '.2f')} %); "
                         f"values replaced: {100 * self.replaced_share:.2f} %, used late: "
                         f"{100 * self.late_share:.2f} %; "
                         f"epochs that ran into the next or were cut short: {self.overran} of {self.robot_epochs}")
            if self.replaced_share > REPLACED_NOTE:  # the numbers above are the network's (or the CPU's), not the DKF's
                lines.append(f"note: {100 * self.replaced_share:.0f} % of the consensus values were replaced by the "
                             "robot's own: the links' delay, or this machine, do not keep up with the rate and slots "
                             "(run.rate_hz, run.consensus_budget); the team then hardly runs consensus")
        return "\n".join(lines)


def _num(value: float, spec: str = ".4g") -> str:
    """``value`` formatted with ``spec``, or n/a when it is NaN (nothing recorded to compute it from)."""
    return "n/a" if np.isnan(value) else format(value, spec)


def _row_max(a: np.ndarray) -> np.ndarray:
    """Per row (epoch) the largest value, NaN for a row without any (no tracker has a value that
    epoch); ``np.nanmax`` without its RuntimeWarning for such a row."""
    out = np.full(a.shape[0], np.nan)
    has = ~np.all(np.isnan(a), axis=1)
    if has.any():
        out[has] = np.max(np.where(np.isnan(a[has]), -np.inf, a[has]), axis=1)
    return out


def _nan_stat(f, a: np.ndarray) -> float:
    """``f`` (np.max, np.mean) over the values of ``a`` that are not NaN; NaN when there is none."""
    a = a[~np.isnan(a)]
    return float(f(a)) if a.size else float("nan")


REALTIME_FIELDS = ("l_eff", "replaced_share", "overran", "robot_epochs", "complete_share", "late_share")


def summarize(db: RunDatabase) -> RunSummary:
    tr = db.per_epoch("trace_P")
    err = db.per_epoch("err")
    max_tr = _row_max(tr)  # NaN for an epoch without any value (every tracker missing; no truth for err)
    max_err = _row_max(err)
    ctr = db.centralized_column("trace_P")
    cnees = np.asarray(db.centralized_column("nees"), dtype=float)  # NULL (an epoch without truth): NaN
    # the centralized Tr(P) by epoch, NaN where it has no row (an epoch without every measurement:
    # the target lost, a recorder behind a fast realtime target), so each epoch is divided by its own
    ctr_k = np.full(len(max_tr), np.nan)
    for k, v in db.conn.execute("SELECT k, trace_P FROM centralized WHERE k < ?", (len(max_tr),)):
        ctr_k[k] = np.nan if v is None else v
    events = db.events()
    statuses: dict = {}
    for e in events:
        statuses[e["status"]] = statuses.get(e["status"], 0) + 1
    plans = db.plans()
    counters = db.counters()
    return RunSummary(
        epochs=int(tr.shape[0]), n=int(tr.shape[1]),
        final_max_trace_P=float(max_tr[-1]), max_max_trace_P=_nan_stat(np.max, max_tr),
        mean_max_trace_P=_nan_stat(np.mean, max_tr),
        max_error=_nan_stat(np.max, max_err), final_max_error=float(max_err[-1]),
        centralized_mean_trace_P=_nan_stat(np.mean, ctr),
        ratio_to_centralized=_nan_stat(np.mean, max_tr / ctr_k),
        centralized_mean_nees=_nan_stat(np.mean, cnees),
        events=len(events), plans=sum(1 for p in plans if p["ver"] > 0),
        plan_versions=[p["ver"] for p in plans], event_statuses=statuses,
        reconfig_latency_s=[p["latency_time"] for p in plans if p["ver"] > 0 and p.get("latency_time")],
        plan_effect_delay=plan_effect_delay(db), late_plans=int(counters.get("robot_late_plans", 0)),
        forged_plans=int(counters.get("robot_forged_plan", 0)),
        **realtime_rounds(db),
    )


def realtime_rounds(db: RunDatabase, k_min: int = 0) -> dict:
    """A realtime run's rounds (``rounds`` and ``fates`` tables) from epoch ``k_min`` on: the L_eff
    distribution, the replaced and late shares of every neighbour value of every round run, the
    overruns; {} for another run."""
    if not db.has_table("rounds"):
        return {}
    dist: dict[int, int] = {}
    for l_eff, count in db.conn.execute("SELECT l_eff, COUNT(*) FROM rounds WHERE k >= ? GROUP BY l_eff", (k_min,)):
        dist[int(l_eff)] = int(count)
    counts = {"delivered": 0, "late": 0, "replaced": 0}
    for (k, _), per_link in db.fates().items():
        if k >= k_min:
            for name, c in fate_counts(per_link).items():
                counts[name] += c
    run = sum(counts.values())
    overran, total = db.conn.execute("SELECT COALESCE(SUM(overran), 0), COUNT(*) FROM rounds WHERE k >= ?",
                                     (k_min,)).fetchone()
    L = int(json.loads(db.meta()["scenario"])["team"]["L"])
    return {"l_eff": dist, "replaced_share": counts["replaced"] / run if run else 0.0,
            "late_share": counts["late"] / run if run else 0.0, "overran": int(overran),
            "robot_epochs": int(total), "complete_share": dist.get(L, 0) / total if total else float("nan")}


def plan_effect_delay(db: RunDatabase) -> dict[int, int]:
    """Per plan (ver > 0) that took effect on some robot: the largest number of epochs between its
    ``activate_at`` and a robot's first heartbeat under it (or a later plan), over the robots that
    ran epoch ``activate_at`` (one that was dead then picks the plan up when it comes back: not late)."""
    out: dict[int, int] = {}
    for ver, activate_at in db.conn.execute("SELECT ver, activate_at FROM plans WHERE ver > 0 ORDER BY ver"):
        firsts = [k for (k,) in db.conn.execute(
            "SELECT MIN(k) FROM estimates WHERE plan_ver >= ? AND robot IN "
            "(SELECT robot FROM estimates WHERE k = ?) GROUP BY robot", (ver, activate_at))]
        if firsts:
            out[int(ver)] = int(max(firsts) - activate_at)
    return out


def death_lines(deaths: list[dict]) -> list[str]:
    """One line per node process that died during the run (``RunDatabase.deaths``), and what followed."""
    def ms(v):
        return "-" if v is None else f"{v * 1e3:.0f} ms"

    lines = []
    for d in deaths:
        how = d["signal"] or (f"exit code {d['exit_code']}" if d["exit_code"] is not None
                              else "not started by this launcher: exit not known")
        line = (f"death: {d['node']} (pid {d['pid']}, {how}) after epoch {d['epoch']}, "
                f"noticed by {d['noticed_by']}: {d['action']}")
        if d["node"].startswith("robot/"):
            if d["plan_ver"] is None:
                line += "; no repair plan seen"
            else:
                line += f"; repair plan {d['plan_ver']} after {ms(d['detected_time'])}, " + (
                    "not held by all" if d["repair_active_time"] is None
                    else f"held by all after {ms(d['repair_active_time'])}")
        if d["restarted_pid"] is not None:
            line += f"; restarted after {d['restart_after_time']:.2f} s as pid {d['restarted_pid']}"
            if d["node"].startswith("robot/"):
                line += (f", rejoin plan after {ms(d['rejoin_plan_time'])}, "
                         f"held by all after {ms(d['rejoin_active_time'])}")
        lines.append(line)
    return lines


def not_applied_line(rec: dict) -> str:
    """A scheduled fault that was not applied (``{fault, why}``), as the launcher reports it."""
    return f"fault not applied: {rec.get('fault')} ({rec.get('why')})"


def failed_text(failures: list) -> str:
    """A failed run's reasons, as the launcher reports them: one per line, indented."""
    return "run FAILED:\n  " + "\n  ".join(str(f).replace("\n", "\n    ") for f in failures)


def fault_lines(records: list[dict]) -> list[str]:
    """One line per fault applied (the meta table's ``faults``, the launcher's records), with the
    base station's timings of a repair; deaths and their restarts are listed with the deaths."""
    lines = []
    for rec in records:
        if rec.get("action") == "died" or str(rec.get("fault", "")).startswith("restart after death"):
            continue
        times = ", ".join(f"{k} {rec[k]:.3f} s" for k in ("detected_s", "plan_s", "active_s") if rec.get(k) is not None)
        lines.append(f"fault at epoch {rec.get('epoch')}: {rec.get('fault')}" + (f" ({times})" if times else ""))
    return lines


def end_lines(db: RunDatabase, epochs: int) -> list[str]:
    """How a recorded run ended, as the launcher told it (its record in the meta table): the
    faults applied and those not applied, the deaths, then a failure (an in-memory run's interrupt
    too) or an early end; a run that left no record of its end (its launcher killed, its disk
    full) is said to be incomplete, a replay of a run cut short (``fates --out``) to be one.
    ``epochs``: those the summary counted."""
    meta = db.meta()
    lines = fault_lines(meta_json(meta, "faults", []))
    lines += [not_applied_line(r) for r in meta_json(meta, "faults_not_applied", [])]
    lines += death_lines(db.deaths())
    time = meta_json(meta, "scenario", {}).get("time")
    T = time.get("T") if isinstance(time, dict) else None
    failures, early = meta_json(meta, "failures", []), meta.get("ended_early")  # ended_early: a string, as it is
    if failures:  # a cluster run's, or an in-memory run's interrupt
        lines.append(failed_text(failures))
    elif early:
        lines.append(f"run ended early: {early}")
    elif meta.get("replay_of") is not None and T is not None and epochs < T:  # orchestration.fates --out
        lines.append(f"replay of {meta['replay_of']}: {epochs} of {T} epochs, as far as that run recorded every "
                     "robot's estimate")
    elif meta.get("engine") is None and T is not None and epochs < T:
        lines.append(f"run incomplete: {epochs} of {T} epochs recorded, and no record of how it ended (its "
                     "launcher was killed or interrupted, its disk filled up, or the run is still going)")
    return lines


def main(argv: list[str] | None = None) -> int:
    import argparse

    from common.transport.cli import OneLineParser, say

    p = OneLineParser(prog="python -m orchestration.summary",
                      description="Print a recorded run's summary, as run_cluster.py printed it.",
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a run folder (with run.sqlite) or a run database")
    args = p.parse_args(argv)
    path = run_database(args.run)
    if not path.is_file():
        print(f"summary: {path}: no run database there", file=sys.stderr)
        return 2
    db = open_existing(path)
    try:
        if not db.has_estimates():
            print(f"summary: {path}: no tracker estimate recorded, nothing to summarize", file=sys.stderr)
            return 1
        summary = summarize(db)
        ending = end_lines(db, summary.epochs)
    except (sqlite3.DatabaseError, KeyError, ValueError, TypeError) as exc:
        # not SQLite, no run tables, no scenario in meta, another version's layout
        print(f"summary: {path}: {unreadable(path, exc)}", file=sys.stderr)
        return 2
    finally:
        db.conn.close()
    say(summary.format())  # a reader that has gone (| head) ends the output, not with a traceback
    for line in ending:
        say(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
