"""In-memory engine speed: epochs per second for n = 7 and n = 50 with L = 15.

Formation synthesis is off (it has its own benchmark). Baseline, measured in the same run: the
same team filter written as matrix operations (one einsum per consensus round, no nodes, no
messages). The ratio engine / baseline says what the node logic and message passing cost on top
of the maths.

    python bench/bench_memory.py [--T 100]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # runnable from a checkout without installing, like the other benches
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.maths import graphs  # noqa: E402
from common.maths.fusion import TeamFilter  # noqa: E402
from common.scenario import config  # noqa: E402
from orchestration.engine import run_in_memory  # noqa: E402


def matrix_form_epochs_per_s(s: config.Scenario, T: int) -> float:
    """The same team filter as matrix operations (common.maths.fusion.TeamFilter, paper rule)."""
    n, L = s.team.n, s.team.L
    rng = np.random.default_rng(0)
    A = graphs.metropolis_weights(graphs.line_graph(n))
    team = TeamFilter(n, s.prior.x0, s.prior.P0_matrix, s.target.Q_matrix, s.target.u, s.time.dt,
                      s.sensing.H_matrix)
    R = s.sensing.R0_matrix
    t0 = time.perf_counter()
    for _ in range(T):
        team.step(A, L, [rng.normal(size=4) for _ in range(n)], [R] * n)
    return T / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--T", type=int, default=100)
    args = p.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print("| n | L | engine epochs/s | matrix-form epochs/s | ratio | messages/s |")
    print("|---|---|---|---|---|---|")
    for n in (7, 50):
        # formation synthesis off: this measures the filter, consensus and messages
        # (bench/bench_formation.py measures the annealing)
        s = config.load(overrides={"team": {"n": n, "L": 15}, "time": {"T": args.T},
                                   "deterioration": {"every": 25}, "formation": {"synthesize": False}})
        run = run_in_memory(s)
        eng = args.T / run.wall_time
        msgs = run.bus.stats.published / run.wall_time
        base = matrix_form_epochs_per_s(s, args.T)
        print(f"| {n} | 15 | {eng:.1f} | {base:.1f} | {eng / base:.2f} | {msgs:.0f} |")


if __name__ == "__main__":
    main()
