"""What the launcher settles once before any node starts: the parts of a scenario that need the
base station's solvers, which robot and target processes never import.

* ``team.weights = "fastest"``: the fastest-mixing weights of the initial graph (an SDP), into
  ``team.initial_weights``;
* ``formation.initial = "synthesized"``: formation synthesis for the initial graph, every
  tracker seeing the prior target, into ``formation.start_positions`` (when no feasible
  formation is found: ``formation.initial = "line"``, with a warning).

Every node then reads the same numbers from the scenario it is given. For nodes started by hand
(other hosts), write the resolved scenario once and give every process the file::

    python -m orchestration.resolve --scenario paper-n5 > scenario.json
"""

from __future__ import annotations

import json
import logging
import sys

from common.scenario.config import Scenario
from common.scenario.layout import needs_positions, needs_weights

log = logging.getLogger(__name__)


def resolve(scenario: Scenario) -> Scenario:
    """``scenario`` with its initial weights and start positions filled where they must be computed."""
    if needs_weights(scenario):
        from base_station.weights import resolve_initial_weights

        scenario = resolve_initial_weights(scenario)
    if needs_positions(scenario):
        from base_station.formation_planner import initial_formation_positions

        X, msg = initial_formation_positions(scenario)
        if X is None:  # the line, as every node computes it (it may leave the box: the box binds formations)
            log.warning("initial formation: %s; starting from the line", msg)
            return scenario.replace(formation={"initial": "line"})
        scenario = scenario.replace(formation={"start_positions": X.tolist()})
    return scenario


def main(argv: list[str] | None = None) -> int:
    from common.errors import ConfigError
    from common.scenario.flags import add_scenario_args, scenario_from_args
    from common.transport.cli import OneLineParser

    ap = OneLineParser(prog="python -m orchestration.resolve",
                       description="Print the resolved scenario as JSON (for --scenario-json).")
    add_scenario_args(ap)
    try:
        scenario = resolve(scenario_from_args(ap.parse_args(argv)))
    except ConfigError as exc:  # as run_cluster.py says it: one line, exit code 2, nothing printed to stdout
        print(f"bad configuration: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(scenario.to_dict(), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
