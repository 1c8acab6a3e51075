"""The base station in its own process: ``python -m base_station --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. It answers plan queries (late joiners) with the current plan."""

from __future__ import annotations

import sys

from base_station.node import BaseStationNode
from common.keys import Keys
from common.shell import main_for

_served = {"ver": None}


def _extra(p) -> None:
    p.add_argument("--recover", action="store_true",
                   help="a restart mid-run: recover the current plan from the team before planning")


def _make(args, scenario):
    return 0, BaseStationNode(scenario, Keys(args.prefix), recover=args.recover)


def _recover(transport, host) -> None:
    """Ask every robot which plan it holds; the node adopts the newest (never an older version)."""
    node = host.node
    if node.recovering:
        try:
            for key, plan in transport.query(f"{node.keys.prefix}/robot/*/plan", timeout=1.0):
                host._deliver(key, plan)
        except Exception as exc:
            import logging

            logging.getLogger("base_station").warning("plan recovery query failed: %s", exc)
    _serve_plan(transport, host)


def _serve_plan(transport, host) -> None:
    plan = host.node.plan
    if _served["ver"] != plan.ver:
        transport.serve(host.node.keys.plan, plan)
        _served["ver"] = plan.ver


def main(argv: list[str] | None = None) -> int:
    return main_for("base", _make, __doc__, extra_args=_extra, after_open=_recover, after_step=_serve_plan,
                    argv=argv)


if __name__ == "__main__":
    sys.exit(main())
