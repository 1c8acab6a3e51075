"""The scenario flags every entry point shares (``--scenario``, ``--n``, ``--T``, ...): the flags of
``run_cluster.py``, which a node shell also accepts instead of the launcher's scenario file."""

from __future__ import annotations

import argparse

from common.errors import UsageError
from common.scenario import config
from common.scenario.sections import DISTANCE_MODELS, LOSS_MODELS, STRATEGIES


def scenario_from_args(args: argparse.Namespace) -> config.Scenario:
    return config.load(args.scenario, scenario_overrides(args))


def check_exact(args: argparse.Namespace) -> None:
    """With ``--scenario-json`` (the exact scenario), :class:`~common.errors.UsageError` naming
    ``--scenario`` and every scenario flag given beside it: the file would silently win over them."""
    if getattr(args, "scenario_json", None) is None:
        return
    given = (["--scenario"] if args.scenario is not None else []) + [
        f"--{key.replace('_', '-')}" for section in scenario_overrides(args).values() for key in section]
    if given:
        raise UsageError(", ".join(given), "cannot be combined with --scenario-json, the exact scenario "
                                           "(put the values in the file)")


def scenario_overrides(args: argparse.Namespace) -> dict:
    """The scenario fields the flags set (section -> field -> value), nothing for a flag not given."""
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
    put("run", "rate_hz", getattr(args, "rate_hz", None))
    put("run", "round_timeout", getattr(args, "round_timeout", None))
    put("run", "consensus_budget", getattr(args, "consensus_budget", None))
    put("run", "first_slot", getattr(args, "first_slot", None))
    put("link", "delay_ms", getattr(args, "delay_ms", None))
    put("link", "jitter_ms", getattr(args, "jitter_ms", None))
    put("link", "loss", getattr(args, "loss", None))
    put("link", "loss_model", getattr(args, "loss_model", None))
    put("link", "ge_p", getattr(args, "ge_p", None))
    put("link", "ge_r", getattr(args, "ge_r", None))
    put("link", "distance_model", getattr(args, "distance_model", None))
    put("link", "distance_scale", getattr(args, "distance_scale", None))
    return overrides


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--scenario", default=None,
                   help=f"a preset ({', '.join(config.PRESETS)}) or a TOML file; default: paper (n = 6)")
    g.add_argument("--n", type=int, help="team size")
    g.add_argument("--L", type=int, help="consensus rounds per epoch")
    g.add_argument("--T", type=int, help="epochs")
    g.add_argument("--strategy", choices=STRATEGIES, help="keep: an ablation, the current plan again at each event")
    g.add_argument("--n-e", dest="n_e", type=int, help="edge budget")
    g.add_argument("--seed", type=int)
    g.add_argument("--mode", choices=["lockstep", "realtime"], help="lockstep (default) or realtime")
    g.add_argument("--rate-hz", dest="rate_hz", type=float, help="realtime epoch rate")
    g.add_argument("--round-timeout", dest="round_timeout", type=float,
                   help="unused since slotted rounds (see --consensus-budget); kept for old command lines")
    g.add_argument("--consensus-budget", dest="consensus_budget", type=float,
                   help="realtime: share of the epoch period the L rounds may take, in (0, 1) (default 0.8)")
    g.add_argument("--first-slot", dest="first_slot", type=float,
                   help="realtime: share of that budget for the measurements' way and the local updates, in "
                        "[0, 1); the rounds share the rest (default 0: a slot like the rounds', 1 / (L + 1))")
    g.add_argument("--delay-ms", dest="delay_ms", type=float, help="emulated delay of every link")
    g.add_argument("--jitter-ms", dest="jitter_ms", type=float, help="emulated jitter (uniform +-) of every link")
    g.add_argument("--loss", type=float, help="emulated loss probability of every link")
    g.add_argument("--loss-model", dest="loss_model", choices=LOSS_MODELS,
                   help="emulated loss: independent per message (--loss) or bursty (--ge-p, --ge-r)")
    g.add_argument("--ge-p", dest="ge_p", type=float, help="Gilbert-Elliott: P(Good -> Bad) per message")
    g.add_argument("--ge-r", dest="ge_r", type=float, help="Gilbert-Elliott: P(Bad -> Good) per message")
    g.add_argument("--distance-model", dest="distance_model", choices=DISTANCE_MODELS,
                   help="smooth: loss 1 - exp(-((d - d_mc) / scale)^2) on a link longer than d_mc")
    g.add_argument("--distance-scale", dest="distance_scale", type=float, help="the smooth model's scale, metres")
