"""The target simulator in its own process: ``python -m target_sim --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. It emits truth and measurements and drives the epochs."""

from __future__ import annotations

import sys

from common.keys import Keys
from common.shell import main_for
from target_sim.node import TargetNode


def _make(args, scenario):
    return 0, TargetNode(scenario, Keys(args.prefix))


def main(argv: list[str] | None = None) -> int:
    return main_for("target", _make, __doc__, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
