"""Lockstep epochs/s of two commits, paired: runs alternate between them on the same machine.

    python bench/paired_rate.py e709dd7 HEAD --pairs 6 --n 7 --T 600

Each commit is checked out into its own temporary worktree and run as ``run_cluster.py`` from
there (so each side runs its own code), with no deterioration (the line graph all along) and L =
15. Reports every run's epochs/s, the medians and the ratio of medians (second / first); a pair's
ratio too, since these machines drift over minutes and alternation cancels the drift.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RATE = re.compile(r"run time: [0-9.]+ s \(([0-9.]+) epochs/s\)")


def run_once(tree: Path, scenario: Path, n: int, T: int, out: Path) -> float:
    res = subprocess.run([sys.executable, "run_cluster.py", "--scenario", str(scenario), "--n", str(n), "--T", str(T),
                          "--L", "15", "--quiet", "--out", str(out)], cwd=tree, capture_output=True, text=True,
                         timeout=900)
    m = RATE.search(res.stdout)
    if res.returncode != 0 or not m:
        raise RuntimeError(f"{tree}: exit {res.returncode}\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
    return float(m.group(1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--n", type=int, default=7)
    ap.add_argument("--T", type=int, default=600)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        trees = []
        for i, rev in enumerate((args.old, args.new)):
            tree = tmp / f"tree{i}"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(tree), rev], check=True)
            trees.append(tree)
        scenario = tmp / "steady.toml"
        scenario.write_text('[deterioration]\nmode = "none"\n')
        rates: list[list[float]] = [[], []]
        try:
            for k in range(args.pairs):
                order = (0, 1) if k % 2 == 0 else (1, 0)  # ABBA: neither side always goes first
                for side in order:
                    rates[side].append(run_once(trees[side], scenario, args.n, args.T, tmp / f"run{k}-{side}"))
                print(f"pair {k}: {args.old} {rates[0][-1]:.1f}  {args.new} {rates[1][-1]:.1f}  "
                      f"ratio {rates[1][-1] / rates[0][-1]:.3f}", flush=True)
        finally:
            for tree in trees:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
    old, new = statistics.median(rates[0]), statistics.median(rates[1])
    pair = statistics.median(b / a for a, b in zip(rates[0], rates[1], strict=True))
    print(f"median epochs/s: {args.old} {old:.1f}, {args.new} {new:.1f}; ratio of medians {new / old:.3f}, "
          f"median of paired ratios {pair:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
