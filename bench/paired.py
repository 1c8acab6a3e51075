"""Paired epoch rates of two checkouts: alternate ``run_cluster.py`` runs of each, same arguments.

    python bench/paired.py --old /tmp/old --new . --pairs 6 -- --n 7 --T 200 --strategy none

Each pair runs both checkouts back to back, the order swapped every other pair (ABBA), so a
drift of the host's speed falls on both alike. Prints each pair's epochs/s (from the summary
line "run time: ... (X epochs/s)") and the robots' CPU seconds summed (their processes' own
count, in the run database), the ratio new / old of each pair and their median (robust to a
host whose speed jumps mid-session), and the ratios new / old of the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sqlite3
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

RATE = re.compile(r"\(([0-9.]+) epochs/s\)")


def rate(checkout: Path, args: list[str]) -> tuple[float, float]:
    """(epochs/s, robots' CPU seconds) of one run."""
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, str(checkout / "run_cluster.py"), "--quiet", "--out", tmp, *args],
                             cwd=checkout, capture_output=True, text=True, check=True).stdout
        conn = sqlite3.connect(Path(tmp) / "run.sqlite")
        stats = json.loads(conn.execute("SELECT value FROM meta WHERE key = 'wall_node_stats'").fetchone()[0])
        conn.close()
    m = RATE.search(out)
    if m is None:
        raise RuntimeError(f"{checkout}: no epochs/s in the output:\n{out[-2000:]}")
    return float(m.group(1)), sum(v.get("cpu_s", 0.0) for k, v in stats.items() if k.startswith("robot/"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", type=Path, required=True)
    ap.add_argument("--new", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("run_args", nargs="*", help="arguments of run_cluster.py (after --)")
    args = ap.parse_args(argv)
    old, new, cpu_old, cpu_new = [], [], [], []
    print(f"load average before: {os.getloadavg()[0]:.2f}", flush=True)
    for p in range(args.pairs):
        order = [("old", args.old), ("new", args.new)]
        if p % 2:
            order.reverse()
        got = {name: rate(path.resolve(), args.run_args) for name, path in order}
        old.append(got["old"][0])
        new.append(got["new"][0])
        cpu_old.append(got["old"][1])
        cpu_new.append(got["new"][1])
        print(f"pair {p + 1} ({order[0][0]} first): old {old[-1]:.1f}, new {new[-1]:.1f} epochs/s; robots' CPU "
              f"old {cpu_old[-1]:.2f}, new {cpu_new[-1]:.2f} s (load {os.getloadavg()[0]:.2f})", flush=True)
    mo, mn = statistics.median(old), statistics.median(new)
    co, cn = statistics.median(cpu_old), statistics.median(cpu_new)
    ratios = sorted(n / o for o, n in zip(old, new))
    print("per-pair new / old: " + ", ".join(f"{r:.3f}" for r in ratios)
          + f"; their median {statistics.median(ratios):.3f}")
    print(f"median old {mo:.1f}, new {mn:.1f} epochs/s; new / old {mn / mo:.3f}; "
          f"new faster in {sum(n > o for o, n in zip(old, new))} of {args.pairs} pairs; "
          f"robots' CPU median old {co:.2f}, new {cn:.2f} s (new / old {cn / co:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
