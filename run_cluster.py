#!/usr/bin/env python3
"""Run a tracking scenario: by default a local Zenoh cluster, or everything in memory.

    python run_cluster.py                      # the default paper scenario on a local cluster
    python run_cluster.py --in-memory          # the same scenario, every node in this process
    python run_cluster.py --scenario my.toml --strategy tccg --seed 3 --out runs/x
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from common import config
from common.errors import ConfigError, TrackingError


def scenario_from_args(args: argparse.Namespace) -> config.Scenario:
    overrides: dict = {}

    def put(section: str, key: str, value) -> None:
        if value is not None:
            overrides.setdefault(section, {})[key] = value

    put("team", "n", args.n)
    put("team", "L", args.L)
    put("time", "T", args.T)
    put("reconfig", "strategy", args.strategy)
    put("reconfig", "n_e", args.n_e)
    put("run", "seed", args.seed)
    put("run", "mode", getattr(args, "mode", None))
    return config.load(args.scenario, overrides)


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--scenario", default=None,
                   help=f"a preset ({', '.join(config.PRESETS)}) or a TOML file; default: paper (n = 6)")
    g.add_argument("--n", type=int, help="team size")
    g.add_argument("--L", type=int, help="consensus rounds per epoch")
    g.add_argument("--T", type=int, help="epochs")
    g.add_argument("--strategy", choices=["none", "greedy", "accg", "tccg"])
    g.add_argument("--n-e", dest="n_e", type=int, help="edge budget")
    g.add_argument("--seed", type=int)


def default_out() -> Path:
    return Path("runs") / time.strftime("%Y%m%d-%H%M%S")


def run_memory(args: argparse.Namespace, scenario: config.Scenario) -> int:
    from tqdm import tqdm

    from common.runner import run_in_memory

    out = Path(args.out) if args.out else default_out()
    out.mkdir(parents=True, exist_ok=True)
    db_path = out / "run.sqlite"
    with tqdm(total=scenario.time.T, unit="epoch", desc=f"{scenario.name} in memory",
              disable=args.quiet or None) as bar:
        run = run_in_memory(scenario, db_path, on_epoch=lambda k: bar.update(1))
    summary = run.summary()
    print(f"engine: in memory   strategy: {scenario.reconfig.strategy}   seed: {scenario.run.seed}   "
          f"wall time: {run.wall_time:.2f} s ({scenario.time.T / run.wall_time:.0f} epochs/s)")
    print(summary.format())
    print(f"run database: {db_path}")
    (out / "summary.json").write_text(json.dumps(summary.as_dict(), indent=2))
    run.db.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_args(p)
    p.add_argument("--in-memory", action="store_true", help="run every node in this process (deterministic)")
    p.add_argument("--out", help="output folder for the run database and summary (default runs/<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        scenario = scenario_from_args(args)
    except ConfigError as exc:
        print(f"bad configuration: {exc}", file=sys.stderr)
        return 2
    try:
        if args.in_memory:
            return run_memory(args, scenario)
        print("the Zenoh cluster is not wired in yet; use --in-memory", file=sys.stderr)
        return 2
    except TrackingError as exc:
        print(f"run failed: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
