"""The base station in its own process: ``python -m base_station --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. It answers plan queries (late joiners) with the current plan and, with
``--recover``, asks the robots for theirs (``BaseStationNode.served``, ``BaseStationNode.queries``).
With ``--plan-key FILE`` it signs every plan it issues (:mod:`common.wire.signing`)."""

from __future__ import annotations

import sys

from base_station.node import BaseStationNode
from common.transport.shell import main_for
from common.wire.keys import Keys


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


def main(argv: list[str] | None = None) -> int:
    return main_for("base", _make, __doc__, extra_args=_extra, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
