"""The impairment study (issue 18): how much network the team can take.

    python bench/impairment.py --out runs/impairment              # the whole grid, 2 seeds
    python bench/impairment.py --out /tmp/imp --delays 0 20 --losses 0 0.2 --seeds 0 \\
        --strategies none tccg --rules paper                      # a corner of it

Every cell is one real run: ``run_cluster.py --mode realtime --rate-hz 10`` over Zenoh (one OS
process per node), n = 7, L = 15, the paper's scenario with deterioration events at epochs 10, 30
and 50 of T = 60. The grid: emulated delay per link in ``--delays`` (ms, jitter a quarter of the
delay), loss in ``--losses`` under two models, Bernoulli (independent per message) and bursty
(Gilbert–Elliott with the same long-run loss and a mean burst of ``--burst`` messages: r = 1 /
burst, p = loss r / (1 - loss), loss 0 in Good and 1 in Bad); strategies none, greedy and tccg;
both correct fusion rules (paper, hybrid); paired seeds (the same seed is the same target path,
measurements and deterioration sequence in every cell). A lockstep run of each (strategy, rule,
seed) is the reference: the team as it tracks with a perfect network.

A cell whose run directory holds a summary is not run again (a rerun resumes), unless it was run
with another scenario (its ``in.json``: another ``--burst``), which is refused; a relative
``--out`` is against the working directory it is started in. ``--report`` only reads what is
there (none of the cells finished there: one line, exit code 2, nothing written) and writes
``impairment.json`` and the figures
``impairment_<rule>.png`` (team max Tr(P) / centralized, max error and the effective rounds
L_eff against delay; one curve per loss level and strategy, Bernoulli solid, bursty dashed).

Metrics per run, from its database, from epoch 5 on: ``ratio`` the team's max Tr(P) over the
centralized filter's Tr(P), averaged over the epochs; ``max_error`` the worst position error over
trackers and epochs; and as the run summary counts them (``orchestration.summary.realtime_rounds``,
every neighbour value of every round run): ``L_eff`` the mean over robot-epochs of the rounds
combined with every neighbour's value of that round, ``complete`` the share of robot-epochs with
L_eff = L, ``late`` the share of values used in a later round than their own, ``replaced`` the
share for which the robot's own value stood in, ``overran`` the robot-epochs that ended after the
next was due or were cut short.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.errors import ConfigError, UsageError  # noqa: E402
from common.scenario import config  # noqa: E402
from common.transport.cli import OneLineParser  # noqa: E402
from orchestration.rundb import open_existing  # noqa: E402
from orchestration.study_runs import check_distinct  # noqa: E402
from orchestration.summary import realtime_rounds  # noqa: E402

STRATEGIES = ("none", "greedy", "tccg")
RULES = ("paper", "hybrid")
N, L, T, RATE, WARMUP = 7, 15, 60, 10.0, 5


def scenario(c: dict, burst: float) -> config.Scenario:
    """The cell's whole scenario (mode, rate and link model included: it is given as --scenario-json)."""
    link: dict = {"delay_ms": c["delay"], "jitter_ms": c["delay"] / 4}
    if c["loss"] and c["model"] == "bursty":
        r = 1.0 / burst
        link.update(loss_model="gilbert_elliott", ge_r=r, ge_p=c["loss"] * r / (1 - c["loss"]))
    elif c["loss"]:
        link["loss"] = c["loss"]
    return config.load("paper-n7", {"team": {"L": L, "fusion": c["rule"]}, "time": {"T": T},
                                    "deterioration": {"first": 10, "every": 20},
                                    "reconfig": {"strategy": c["strategy"]},
                                    "run": {"seed": c["seed"], "mode": c["mode"], "rate_hz": RATE},
                                    "link": link if c["mode"] == "realtime" else {}})


def cells(args) -> list[dict]:
    out = []
    for seed, rule, strategy in itertools.product(args.seeds, args.rules, args.strategies):  # seed by seed
        out.append(dict(rule=rule, strategy=strategy, seed=seed, mode="lockstep", delay=0.0, loss=0.0,
                        model="none"))
        for delay, loss in itertools.product(args.delays, args.losses):
            for model in (("bernoulli", "bursty") if loss else ("bernoulli",)):
                out.append(dict(rule=rule, strategy=strategy, seed=seed, mode="realtime", delay=float(delay),
                                loss=float(loss), model=model))
    return out


def name(c: dict) -> str:
    net = "lockstep" if c["mode"] == "lockstep" else f"d{c['delay']:g}-l{c['loss']:g}-{c['model']}"
    return f"{c['rule']}-{c['strategy']}-s{c['seed']}-{net}"


def other_run(c: dict, out: Path, sc: config.Scenario) -> Path | None:
    """The cell's run folder when it holds a finished run of another scenario than the cell's (a
    bursty cell run with another ``--burst``: the burst is not in the cell's name), else None.
    ``sc``: the cell's scenario (:func:`scenario`)."""
    d = out / "runs" / name(c)
    if not (d / "summary.json").exists() or not (d / "in.json").is_file():
        return None
    try:
        ran = config.load_json(d / "in.json", "in.json").digest()
    except ConfigError:
        return d
    return None if ran == sc.digest() else d


def run_cell(c: dict, out: Path, sc: config.Scenario) -> float:
    """Run the cell (its scenario ``sc``) in its folder under ``out``, unless it finished there;
    the seconds it took (0: it had finished)."""
    # absolute against the user's working directory: run_cluster.py runs in the repository (cwd=ROOT)
    d = (out / "runs" / name(c)).absolute()
    if (d / "summary.json").exists():
        return 0.0
    d.mkdir(parents=True, exist_ok=True)
    (d / "in.json").write_text(sc.to_json())
    # --overwrite: a cell whose run failed before (no summary.json) is run again in its folder
    argv = [sys.executable, str(ROOT / "run_cluster.py"), "--quiet", "--out", str(d), "--overwrite", "--scenario-json",
            str(d / "in.json")]
    t0 = time.monotonic()
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        (d / "failed.txt").write_text(proc.stdout[-4000:] + proc.stderr[-4000:])
        raise RuntimeError(f"{name(c)}: exit {proc.returncode}, see {d / 'failed.txt'}")
    return time.monotonic() - t0


def metrics(run_dir: Path) -> dict:
    """The cell's metrics from epoch WARMUP on; the rounds' shares as the run summary counts them
    (:func:`orchestration.summary.realtime_rounds`: every neighbour value of every round run)."""
    db = open_existing(run_dir / "run.sqlite")
    try:
        trace = db.per_epoch("trace_P")  # (epochs, robots)
        central = db.centralized_column("trace_P")
        err = db.per_epoch("err")
        rounds = realtime_rounds(db, k_min=WARMUP)  # {} for a lockstep run
    finally:
        db.close()
    k = slice(WARMUP, None)
    out = {"ratio": float(np.mean(trace[k].max(axis=1) / central[k])), "max_error": float(np.nanmax(err[k])),
           "replaced": 0.0}
    if rounds:
        dist = rounds["l_eff"]
        out.update(L_eff=sum(l * c for l, c in dist.items()) / max(sum(dist.values()), 1),
                   late=rounds["late_share"], replaced=rounds["replaced_share"],
                   complete=rounds["complete_share"], overran=rounds["overran"])
    return out


def report(args, out: Path) -> dict:
    rows = []
    for c in cells(args):
        d = out / "runs" / name(c)
        if (d / "summary.json").exists():
            rows.append({**c, **metrics(d)})
    (out / "impairment.json").write_text(json.dumps(rows, indent=1))
    figures(rows, args, out)
    return {"rows": len(rows)}


def line_style(i: int):
    """The line style of the i-th loss level: solid, dashed, dotted, dash-dot, then dashes followed
    by i - 2 dots (one of its own for every level, however many --losses gives)."""
    return ("-", "--", ":", "-.")[i] if i < 4 else (0, (4, 1.5) + (1, 1.5) * (i - 2))


def figures(rows: list[dict], args, out: Path) -> None:
    """Per fusion rule: rows the loss model (loss 0 in both), columns the three metrics against
    delay; colour the strategy, line style the loss level; dotted: the strategy in lockstep."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    keys = [("ratio", "team max Tr(P) / centralized"), ("max_error", "max position error (m)"),
            ("L_eff", f"effective rounds L_eff (of {L})")]
    colours = {"none": "tab:grey", "greedy": "tab:blue", "tccg": "tab:red"}
    styles = {loss: line_style(i) for i, loss in enumerate(sorted(args.losses))}
    delays = sorted(args.delays)
    xs = range(len(delays))  # the delays evenly spaced, labelled with their values
    seeds = len(args.seeds)
    for rule in args.rules:
        fig, axes = plt.subplots(2, 3, figsize=(13, 7), squeeze=False)
        for r, model in enumerate(("bernoulli", "bursty")):
            for cidx, (key, label) in enumerate(keys):
                ax = axes[r, cidx]
                for strategy in args.strategies:
                    for loss in sorted(args.losses):
                        m = "bernoulli" if loss == 0 else model
                        ys = [np.mean([x[key] for x in rows if x["rule"] == rule and x["strategy"] == strategy
                                       and x["mode"] == "realtime" and x["loss"] == loss and x["model"] == m
                                       and x["delay"] == d and key in x] or [np.nan]) for d in delays]
                        ax.plot(xs, ys, ls=styles[loss], marker="o", ms=3, color=colours.get(strategy), lw=1.2)
                    ref = [x[key] for x in rows if x["rule"] == rule and x["strategy"] == strategy
                           and x["mode"] == "lockstep" and key in x]
                    if ref and key != "L_eff":
                        ax.axhline(np.mean(ref), color=colours.get(strategy), lw=3, alpha=0.25)
                ax.set_xticks(list(xs), [f"{d:g}" for d in delays])
                ax.set_xlabel("delay per link (ms), jitter ± a quarter")
                ax.set_ylabel(label)
                ax.set_title(f"{model} loss" + (f" (bursts of {args.burst:g} messages)" if model == "bursty" else ""),
                             fontsize=9)
                ax.grid(alpha=0.3)
        handles = ([Line2D([], [], color=c, lw=2, label=s) for s, c in colours.items() if s in args.strategies]
                   + [Line2D([], [], color="k", ls=styles[x], label=f"loss {x:.0%}") for x in sorted(args.losses)]
                   + [Line2D([], [], color="k", lw=3, alpha=0.25, label="lockstep")])
        fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=8, bbox_to_anchor=(0.5, 0.955))
        fig.suptitle(f"Impairment over Zenoh, {rule} fusion rule: n = {N}, {RATE:g} Hz realtime, L = {L}, T = {T}, "
                     f"events at 10, 30, 50; mean of {seeds} paired seed{'s' if seeds > 1 else ''}", y=0.995)
        fig.tight_layout(rect=(0, 0, 1, 0.92))
        fig.savefig(out / f"impairment_{rule}.png", dpi=100)
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/impairment"))
    ap.add_argument("--delays", type=float, nargs="+", default=[0, 2, 5, 10, 20, 50])
    ap.add_argument("--losses", type=float, nargs="+", default=[0, 0.05, 0.2])
    ap.add_argument("--strategies", nargs="+", choices=STRATEGIES, default=list(STRATEGIES))
    ap.add_argument("--rules", nargs="+", choices=RULES, default=list(RULES))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--burst", type=float, default=4.0, help="bursty loss: mean burst length, messages")
    ap.add_argument("--report", action="store_true", help="only read the runs there and write the figures")
    args = ap.parse_args(argv)
    for flag in ("delays", "losses", "strategies", "rules", "seeds"):  # a value twice: a cell run and counted twice
        try:
            check_distinct(f"--{flag}", getattr(args, flag))
        except UsageError as exc:
            ap.error(str(exc))
    if not all(0 <= x < 1 for x in args.losses):
        ap.error(f"--losses: each must be in [0, 1); got {args.losses}")
    if not (math.isfinite(args.burst) and args.burst >= 1):
        ap.error(f"--burst: must be a number of messages >= 1; got {args.burst}")
    if any(x * (1 / args.burst) / (1 - x) > 1 for x in args.losses):
        ap.error(f"--burst: a mean burst of {args.burst} messages cannot give a loss of {max(args.losses)} "
                 "(Gilbert-Elliott p = loss r / (1 - loss) must be at most 1, r = 1 / burst <= 1)")
    if not all(math.isfinite(d) and d >= 0 for d in args.delays):
        ap.error(f"--delays: each must be a finite number of ms >= 0; got {args.delays}")
    if any(x < 0 for x in args.seeds):
        ap.error(f"--seeds: each must be an integer >= 0; got {args.seeds}")
    if args.out.exists() and not args.out.is_dir():
        ap.error(f"--out: {args.out} is a file, not a folder")
    todo = cells(args)
    try:  # every cell's scenario, built once and checked before the first run (a bad one stopped the grid midway)
        scenarios = {name(c): scenario(c, args.burst) for c in todo}
    except ConfigError as exc:
        ap.error(f"a cell's scenario: {exc}")
    other = next((d for c in todo if (d := other_run(c, args.out, scenarios[name(c)]))), None)
    if other is not None:  # resumed or reported, it would stand for this cell under this cell's name
        ap.error(f"--out: {other} holds a finished run of another scenario than this cell's (its in.json: "
                 "another --burst?); give another --out, or the options it was run with")
    if args.report and not any((args.out / "runs" / name(c) / "summary.json").exists() for c in todo):
        ap.error(f"--out: nothing to report in {args.out}: no run of these cells has finished there "
                 "(run them first, without --report)")
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.report:
        t0 = time.monotonic()
        for i, c in enumerate(todo):
            dt = run_cell(c, args.out, scenarios[name(c)])
            if dt:
                print(f"[{i + 1}/{len(todo)}] {name(c)} {dt:.1f} s  load {os.getloadavg()[0]:.2f}", flush=True)
        print(f"{len(todo)} cells in {time.monotonic() - t0:.0f} s")
    print(report(args, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
