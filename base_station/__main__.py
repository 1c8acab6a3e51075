"""The base station in its own process: ``python -m base_station --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. It answers plan queries (late joiners) with the current plan.
With ``--plan-key FILE`` it signs every plan it issues (:mod:`common.wire.signing`)."""

from __future__ import annotations

import sys

from base_station.node import BaseStationNode
from common.wire.keys import Keys
from common.transport.shell import main_for

_served = {"ver": None}


def _extra(p) -> None:
    p.add_argument("--recover", action="store_true",
                   help="a restart mid-run: recover the current plan from the team before planning")
    p.add_argument("--plan-key", default=None, metavar="FILE",
                   help="sign every plan with this Ed25519 private key (PEM, written per run by the "
                        "launcher; common.wire.signing); without it plans go unsigned")


def _make(args, scenario):
    signer = verifier = None
    if args.plan_key:
        from common.wire import signing

        signer = signing.load_signer(args.plan_key)  # ValueError: one line, exit 2 (common.transport.shell)
        verifier = signer.verifier()
    return 0, BaseStationNode(scenario, Keys(args.prefix), recover=args.recover, signer=signer, verifier=verifier)


def _recover(transport, host) -> None:
    """Ask every robot which plan it holds; the node adopts the newest (never an older version)."""
    node = host.node
    if node.recovering:
        try:
            for key, plan in transport.query(node.keys.all_robot_plans, timeout=1.0):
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
