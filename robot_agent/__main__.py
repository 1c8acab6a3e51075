"""A tracker in its own process: ``python -m robot_agent --id 3 --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. Never imports cvxpy (the solvers live in the base station)."""

from __future__ import annotations

import sys

from common.keys import Keys
from common.linkemu import LinkEmulator
from common.shell import main_for
from robot_agent.node import RobotNode


def _extra(p) -> None:
    p.add_argument("--id", type=int, required=True, help="this tracker's label, 0 .. n-1")
    p.add_argument("--link", action="append", default=[], metavar="I-J=DELAY_MS[,JITTER_MS[,LOSS]]",
                   help="emulated quality of the link between robots I and J (repeatable); "
                        "other links use the scenario's [link] table")


def _make(args, scenario):
    return args.id, RobotNode(args.id, scenario, Keys(args.prefix))


def _link(args, scenario, robot):
    return LinkEmulator.for_robot(scenario, robot, args.link)


def _ask_for_plan(transport, host) -> None:
    """A late joiner asks the base station for the current plan instead of waiting for a push."""
    keys = host.node.keys
    try:
        for key, plan in transport.query(keys.plan, timeout=0.5):
            host._deliver(key, plan)
    except Exception as exc:  # no base station yet: the pushes will come
        import logging

        logging.getLogger("robot_agent").info("plan query failed: %s", exc)


def main(argv: list[str] | None = None) -> int:
    return main_for("robot", _make, __doc__, extra_args=_extra, link_for=_link, after_open=_ask_for_plan,
                    argv=argv)


if __name__ == "__main__":
    sys.exit(main())
