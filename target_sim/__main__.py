"""The target simulator in its own process: ``python -m target_sim --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. It emits truth and measurements and drives the epochs."""

from __future__ import annotations

import sys

from common.transport.shell import main_for
from common.wire.keys import Keys
from target_sim.node import TargetNode


def _extra(p) -> None:
    p.add_argument("--resume-after", type=int, default=None, metavar="K",
                   help="a restart mid-run: replay epochs 0..K from the seed and go on with K+1")


def _make(args, scenario):
    return 0, TargetNode(scenario, Keys(args.prefix), resume_after=args.resume_after)


def main(argv: list[str] | None = None) -> int:
    return main_for("target", _make, __doc__, extra_args=_extra, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
