"""What the launcher settles once before any node starts: the parts of a scenario that need the
base station's solvers, which robot and target processes never import.

* ``team.weights = "fastest"``: the fastest-mixing weights of the initial graph (an SDP), into
  ``team.initial_weights``;
* ``formation.initial = "synthesized"``: formation synthesis for the initial graph, every
  tracker seeing the prior target, into ``formation.start_positions`` (the line when no
  feasible formation is found, with a warning).

Every node then reads the same numbers from the scenario it is given.
"""

from __future__ import annotations

import logging

from common.scenario.config import Scenario
from common.scenario.layout import line_positions, needs_positions, needs_weights

log = logging.getLogger(__name__)


def resolve(scenario: Scenario) -> Scenario:
    """``scenario`` with its initial weights and start positions filled where they must be computed."""
    if needs_weights(scenario):
        from base_station.weights import resolve_initial_weights

        scenario = resolve_initial_weights(scenario)
    if needs_positions(scenario):
        from base_station.formation_planner import initial_formation_positions

        X, msg = initial_formation_positions(scenario)
        if X is None:
            log.warning("initial formation: %s; starting from the line", msg)
            X = line_positions(scenario)
        scenario = scenario.replace(formation={"start_positions": X.tolist()})
    return scenario
