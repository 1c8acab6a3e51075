"""The base station in its own process: ``python -m base_station --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. It answers plan queries (late joiners) with the current plan."""

from __future__ import annotations

import sys

from base_station.node import BaseStationNode
from common.keys import Keys
from common.shell import main_for

_served = {"ver": None}


def _make(args, scenario):
    return 0, BaseStationNode(scenario, Keys(args.prefix))


def _serve_plan(transport, host) -> None:
    plan = host.node.plan
    if _served["ver"] != plan.ver:
        transport.serve(host.node.keys.plan, plan)
        _served["ver"] = plan.ver


def main(argv: list[str] | None = None) -> int:
    return main_for("base", _make, __doc__, after_open=_serve_plan, after_step=_serve_plan, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
