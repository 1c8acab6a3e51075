"""Figures of the study (PNG), in the style of the paper's Figs. 3-6. Plotting only: the numbers
come from the study (:mod:`orchestration.study`) and the run databases."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from orchestration.files import write_whole  # noqa: E402
from orchestration.rundb import loads, open_existing  # noqa: E402

COLOURS = {"none": "0.5", "greedy": "tab:orange", "accg": "tab:blue", "tccg": "tab:green",
           "centralized": "k"}
LABELS = {"none": "no reconfiguration", "greedy": "greedy", "accg": "ACCG", "tccg": "TCCG",
          "centralized": "centralized filter (limit)"}


def _save(fig, path: Path, **kw) -> None:
    """The figure into ``path`` whole or not at all (a full disk left a truncated PNG), then closed."""
    try:
        write_whole(Path(path), lambda tmp: fig.savefig(tmp, **kw))
    finally:
        plt.close(fig)


def study_figures(cfg, out: Path, series, db_path: Path, events=None, tables=None, table_ii=None) -> list[Path]:
    """Every figure of the study into ``out``: ``series(n, kind, strategy, metric)`` is a
    (sequences, T) array of one metric; ``db_path`` the run drawn in the trajectory figures;
    ``events(n, kind)`` the event epochs; ``tables`` the improvement tables per kind (with the
    log improvement per event), ``table_ii`` the journal's Table II."""
    figs = []
    for kind in cfg.kinds:
        figs.append(performance_figure(cfg, kind, out / f"performance_{kind}.png", series, events))
    for kind, table in (tables or {}).items():
        if table:
            figs.append(improvement_figure(cfg, kind, out / f"improvement_{kind}.png", table, table_ii or {}))
    figs.append(trajectory_figure(db_path, out / "trajectories.png"))
    figs.append(formation_figure(db_path, out / "formations.png"))
    return figs


def improvement_figure(cfg, kind: str, path: Path, table: list[dict], table_ii: dict) -> Path:
    """Improvement over no reconfiguration in Table II's unit (mean log ratio) per event window,
    per strategy and team size, for max Tr(P) and the error; dotted: Table II's mean over events."""
    sizes = cfg.sizes
    fig, axes = plt.subplots(2, len(sizes), figsize=(4.2 * len(sizes), 6.0), squeeze=False, sharex=True)
    for col, n in enumerate(sizes):
        for row, (key, metric) in enumerate((("log_trace_P", "trace_P"), ("log_error", "error"))):
            ax = axes[row, col]
            for r in (r for r in table if r["n"] == n):
                per = r[f"{key}_per_event"]
                ax.plot(np.arange(1, len(per) + 1), per, "o-", ms=3, color=COLOURS[r["strategy"]],
                        label=f"{LABELS[r['strategy']]} (mean {r[key][0]:.3f})", lw=1.2)
                if r["strategy"] in table_ii.get(metric, {}):
                    ax.axhline(table_ii[metric][r["strategy"]], color=COLOURS[r["strategy"]], ls=":", lw=1)
            ax.axhline(0.0, color="0.6", lw=0.8)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="best")
            if col == 0:
                ax.set_ylabel({"log_trace_P": "ln max Tr(P): none − strategy",
                               "log_error": "mean ln error: none − strategy"}[key])
        axes[0, col].set_title(f"n = {n}")
        axes[1, col].set_xlabel("event window")
        axes[1, col].xaxis.set_major_locator(MaxNLocator(integer=True))  # windows are counted
    # three lines: one team size makes the figure narrower than the title on two
    fig.suptitle(f"Improvement per event window ({kind} sequences),\nmean log ratio over {cfg.sequences} "
                 "sequences; dotted: Table II of\nthe authors' journal version (n = 7, their DKF)", fontsize=10)
    fig.tight_layout()
    _save(fig, path, dpi=110)
    return path


def performance_figure(cfg, kind: str, path: Path, series, events=None) -> Path:
    """Max estimation error and max Tr(P) over time, per strategy and team size (Figs. 5, 6)."""
    sizes = cfg.sizes
    fig, axes = plt.subplots(2, len(sizes), figsize=(4.2 * len(sizes), 6.5), squeeze=False, sharex=True)
    t = np.arange(cfg.T)
    for col, n in enumerate(sizes):
        for strat in cfg.strategies:
            for row, metric in enumerate(("max_error", "max_trace_P")):
                data = series(n, kind, strat, metric)
                ax = axes[row, col]
                mean = data.mean(axis=0)
                ax.plot(t, mean, color=COLOURS[strat], label=LABELS[strat], lw=1.2)
                if data.shape[0] > 1:
                    lo, hi = np.percentile(data, [25, 75], axis=0)
                    ax.fill_between(t, lo, hi, color=COLOURS[strat], alpha=0.12, lw=0)
        central = series(n, kind, cfg.strategies[0], "central_trace_P").mean(axis=0)
        axes[1, col].plot(t, central, color=COLOURS["centralized"], ls="--", lw=1, label=LABELS["centralized"])
        axes[0, col].set_title(f"n = {n}")
        for row, ylabel in enumerate(("max position error (m)", "max Tr(P) (m², rad², m²/s²)")):
            ax = axes[row, col]
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            if col == 0:
                ax.set_ylabel(ylabel)
            for k in (events(n, kind) if events else range(cfg.every, cfg.T, cfg.every)):
                ax.axvline(k, color="0.85", lw=0.8, zorder=0)
        axes[1, col].set_xlabel("epoch k (dt = 1 s)" if getattr(cfg, "preset", "paper") == "journal"
                                else "epoch k (dt = 0.1 s)")
    axes[1, -1].legend(loc="upper left", fontsize=8)
    title = "random robot at each event" if kind == "random" else "the same robot at every event (worst case)"
    # two lines: one team size makes the figure narrower than the title on one line
    fig.suptitle(f"Mean over {cfg.sequences} sequences (band: inter-quartile range)\n{title}")
    fig.tight_layout()
    _save(fig, path, dpi=110)
    return path


def trajectory_figure(db_path: Path, path: Path) -> Path:
    """True against estimated target trajectories of every tracker (Fig. 4)."""
    db = open_existing(db_path)
    truth = db.truth_states()
    est = db.estimates()
    db.conn.close()
    fig, ax = plt.subplots(figsize=(6, 6))
    for i in range(est.shape[1]):
        ax.plot(est[:, i, 0], est[:, i, 1], lw=0.8, alpha=0.8, label=f"tracker {i}")
    ax.plot(truth[:, 0], truth[:, 1], "k--", lw=1.5, label="true trajectory")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"True and estimated target trajectories ({db_path.stem})")
    fig.tight_layout()
    _save(fig, path, dpi=110)
    return path


def formation_figure(db_path: Path, path: Path, max_events: int = 3) -> Path:
    """Formations before and after deterioration events, in 3D, with links (Fig. 3)."""
    db = open_existing(db_path)
    px, py, pz = db.per_epoch("px"), db.per_epoch("py"), db.per_epoch("pz")
    plans = db.plans()
    truth = db.truth_states()
    db.conn.close()
    events = [p for p in plans if p["ver"] > 0][:max_events]
    cols = max(1, len(events))
    fig = plt.figure(figsize=(4.5 * cols, 8))
    T = px.shape[0]
    for c in range(cols):
        if events:
            p = events[c]
            prev = next(q for q in reversed(plans) if q["ver"] < p["ver"])
            before_k = max(0, p["epoch"] - 1)
            after_k = min(T - 1, p["activate_at"] + 20)
            stages = [(before_k, loads(prev["adjacency"]).astype(bool),
                       f"before event at k = {p['epoch']} (robot {p['robot']})"),
                      (after_k, loads(p["adjacency"]).astype(bool), f"after: plan {p['ver']}, k = {after_k}")]
        else:
            stages = [(0, None, "k = 0"), (T - 1, None, f"k = {T - 1}")]
        for r, (k, adj, title) in enumerate(stages):
            ax = fig.add_subplot(2, cols, r * cols + c + 1, projection="3d")
            X = np.column_stack([px[k], py[k], pz[k]])
            ax.scatter(X[:, 0], X[:, 1], X[:, 2], c="tab:blue", s=30, depthshade=False)
            if events and r == 0:
                ax.scatter(*X[events[c]["robot"]], c="tab:red", s=90, depthshade=False)
            for i in range(len(X)):
                ax.text(*X[i], f" {i}", fontsize=7)
            if adj is not None:
                for i, j in zip(*np.nonzero(np.triu(adj, 1))):
                    ax.plot(*np.column_stack([X[i], X[j]]), color="0.4", lw=1)
            ax.scatter(truth[k, 0], truth[k, 1], 0.0, marker="*", c="k", s=80)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_zlabel("z (m)")
            ax.set_title(title, fontsize=9)
    fig.suptitle("Formations before and after deterioration events (red: deteriorated robot, ★: target)")
    fig.tight_layout()
    _save(fig, path, dpi=100)
    return path


def grid_figure(path: Path, panels: list[dict], sizes, Ls, title: str) -> Path:
    """Heat maps of the topology grid (:mod:`orchestration.study_grid`): one column per panel
    (a strategy with or without formation synthesis, or the complete-graph bound), a row for max
    Tr(P) and one for the max error; in each, x is the team size n and y the consensus rounds L.
    Each ``panels`` entry has a ``title`` and (len(Ls), len(sizes)) arrays ``log_<metric>`` (the
    colour: Table II's mean log ratio, 0 white, blue better, red worse, one symmetric scale per row)
    and ``<metric>`` (the ratio of run means), both written in the cell; nan: not run (grey)."""
    # the error's two units are the study's: the ratio of run means of the max error, the log
    # ratio of the per-robot mean of ln error (the authors'), so the two may differ in sign
    rows = (("trace_P", "max Tr(P)", "max Tr(P)"), ("error", "error (×: max error,\nlog: robots' mean ln error)",
                                                     "error"))
    fig, axes = plt.subplots(len(rows), len(panels), figsize=(2.7 * len(panels) + 1.2, 2.9 * len(rows) + 0.9),
                             squeeze=False)
    cmap = plt.get_cmap("RdBu").with_extremes(bad="0.85")
    for r, (key, label, short) in enumerate(rows):
        logs = np.array([p[f"log_{key}"] for p in panels])
        vmax = max(0.02, float(np.nanmax(np.abs(logs))) if np.isfinite(logs).any() else 0.02)
        for c, panel in enumerate(panels):
            ax = axes[r, c]
            log, ratio = np.asarray(panel[f"log_{key}"], float), np.asarray(panel[key], float)
            im = ax.imshow(np.ma.masked_invalid(log), cmap=cmap, vmin=-vmax, vmax=vmax, origin="lower", aspect="auto")
            for i in range(len(Ls)):
                for j in range(len(sizes)):
                    if np.isfinite(log[i, j]):
                        dark = abs(log[i, j]) > 0.6 * vmax
                        ax.text(j, i, f"×{ratio[i, j]:.2f}\n{log[i, j]:+.2f}", ha="center", va="center",
                                fontsize=7, color="w" if dark else "k")
                    else:
                        ax.text(j, i, "not run", ha="center", va="center", fontsize=7)
            ax.set_xticks(range(len(sizes)), [str(n) for n in sizes])
            ax.set_yticks(range(len(Ls)), [str(L) for L in Ls])
            if r == len(rows) - 1:
                ax.set_xlabel("team size n")
            if c == 0:
                ax.set_ylabel(f"{label}\nconsensus rounds L")
            if r == 0:
                ax.set_title(panel["title"], fontsize=9)
        fig.colorbar(im, ax=list(axes[r]), fraction=0.025, pad=0.01,
                     label=f"log improvement ({short})")
    fig.suptitle(title + "\ncell: ratio of run means over the whole run (×) and Table II's mean log ratio over "
                 "the event windows (from the first event on); colour: the log ratio (blue: better than none)",
                 fontsize=9)
    _save(fig, path, dpi=110, bbox_inches="tight")
    return path
