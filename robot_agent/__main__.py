"""A tracker in its own process: ``python -m robot_agent --id 3 --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. Never imports cvxpy (the solvers live in the base station).
It asks for the current plan as it starts and serves the plan it holds (``RobotNode.queries``,
``RobotNode.served``); the launcher's link faults go to its link emulator, whose distance model
reads the node's dead-reckoned team (``TeamMotion.distance``).
With ``--plan-pubkey HEX`` it drops plans the base station did not sign (:mod:`common.wire.signing`)."""

from __future__ import annotations

import sys

from common.errors import ConfigError, UsageError
from common.transport.linkemu import LinkEmulator
from common.transport.shell import main_for
from common.wire.keys import Keys
from robot_agent.node import RobotNode


def _extra(p) -> None:
    p.add_argument("--id", type=int, required=True, help="this tracker's label, 0 .. n-1")
    p.add_argument("--rejoin", action="store_true",
                   help="a restart mid-run: start the filter from a teammate's estimate, not the prior")
    p.add_argument("--link", action="append", default=[], metavar="I-J=DELAY_MS[,JITTER_MS[,LOSS]]",
                   help="emulated quality of the link between robots I and J (repeatable); "
                        "other links use the scenario's [link] table")
    p.add_argument("--plan-pubkey", default=None, metavar="HEX",
                   help="the base station's Ed25519 public key (64 hex digits): plans not signed by it "
                        "are dropped (common.wire.signing); without it plans are not checked")


def _make(args, scenario):
    if not 0 <= args.id < scenario.team.n:
        raise UsageError("--id", f"{args.id} is not a robot of this team (labels 0-{scenario.team.n - 1})")
    verifier = None
    if args.plan_pubkey:
        from common.wire import signing

        verifier = signing.verifier_from_hex(args.plan_pubkey)  # ValueError: one line, exit 2 (common.transport.shell)
    return args.id, RobotNode(args.id, scenario, Keys(args.prefix), rejoin=args.rejoin, verifier=verifier)


def _link(args, scenario, robot, node):
    # the distance model reads this robot's dead-reckoned team (robot_agent.motion.TeamMotion)
    try:
        return LinkEmulator.for_robot(scenario, robot, args.link, distance=node.motion.distance)
    except ConfigError:
        raise
    except ValueError as exc:  # a spec that does not parse: named by its flag, as the launcher does
        if not args.link:
            raise
        raise ValueError(f"--link: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    return main_for("robot", _make, __doc__, extra_args=_extra, link_for=_link, link_faults=True, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
