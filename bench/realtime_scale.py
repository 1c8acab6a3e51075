"""Realtime scale (issue 18, item 5): how large a team completes its consensus rounds at 10 Hz.

    python bench/realtime_scale.py                       # n = 20, 30, 50; 100 epochs each
    python bench/realtime_scale.py --sizes 20 --T 300 --repeats 3

Each run is ``run_cluster.py --mode realtime --rate-hz 10 --L 15`` over Zenoh with no emulated
impairment, strategy none (the line graph throughout). A robot-epoch is *complete* when the robot
combined every neighbour's value in every one of its L rounds, each in its own round: L_eff = L in
the run database's ``rounds`` table (slotted rounds, issue 18 item 1; a value used late or an epoch
cut short is not complete). A database without that table falls back on its ``missing`` column
being 0, which does not see epochs cut short (``aborted`` in the row).
(``bench/bench_realtime_scale.py`` prints the L_eff distribution and the epoch durations too.)
Printed per run: the complete share of robot-epochs (the goal at n = 20: at least 99.9 %), the
values replaced, the epoch rate achieved, the load average before the run and the robots' CPU
seconds per epoch (from the nodes' own counts), which says what limits a team on
this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestration.rundb import open_existing  # noqa: E402


def one(n: int, T: int, L: int, rate: float, extra: list[str]) -> dict:
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, str(ROOT / "run_cluster.py"), "--quiet", "--out", tmp, "--n", str(n), "--T", str(T),
                "--L", str(L), "--mode", "realtime", "--rate-hz", str(rate), "--strategy", "none", "--force", *extra]
        proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
        if proc.returncode != 0:
            return {"n": n, "failed": proc.returncode, "tail": (proc.stdout + proc.stderr)[-600:]}
        db = open_existing(Path(tmp) / "run.sqlite")
        try:
            missing = db.per_epoch("missing")
            counters = db.counters()
            stats = json.loads(db.meta().get("wall_node_stats", "{}"))
        finally:
            db.close()
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    done = missing[~np.isnan(missing)]
    cpu = sum(v.get("cpu_s", 0.0) for k, v in stats.items() if k.startswith("robot/"))
    complete = summary.get("complete_share", float(np.mean(done == 0)))  # slotted rounds: L_eff = L
    return {"n": n, "T": T, "robot_epochs": int(done.size), "complete_share": complete,
            "late_share": summary.get("late_share"), "aborted": int(counters.get("robot_aborted_epochs", 0)),
            "replaced": int(counters.get("robot_missing", 0)), "epochs": summary["epochs"],
            "load_before": round(load, 2), "robot_cpu_s_per_epoch": round(cpu / max(summary["epochs"], 1), 4),
            "ratio_to_centralized": summary["ratio_to_centralized"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 30, 50])
    ap.add_argument("--T", type=int, default=100)
    ap.add_argument("--L", type=int, default=15)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", type=Path, help="write the rows as JSON here")
    ap.add_argument("extra", nargs="*", help="more run_cluster.py arguments (after --)")
    args = ap.parse_args(argv)
    rows = []
    for n in args.sizes:
        for _ in range(args.repeats):
            row = one(n, args.T, args.L, args.rate_hz, args.extra)
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
