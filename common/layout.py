"""Where the robots start, and the initial configuration (graph and weights)."""

from __future__ import annotations

import logging

import numpy as np

from common import graphs
from common.config import Scenario

log = logging.getLogger(__name__)

_GRAPHS = {"line": graphs.line_graph, "ring": graphs.ring_graph, "star": graphs.star_graph,
           "complete": graphs.complete_graph}


def initial_positions(scenario: Scenario) -> np.ndarray:
    """(n, 3) start positions.

    ``formation.initial = "line"``: a line along x centred on the origin, ``spacing`` apart, at
    ``formation.altitude``; linked neighbours of the initial line graph are within [d_s, d_mc].
    ``"synthesized"``: formation synthesis (Problem 2) for the initial graph with every tracker
    seeing the prior target position (:func:`base_station.formation_planner.initial_formation_positions`);
    when no feasible formation is found, the line, with a warning.
    """
    if scenario.formation.initial == "synthesized":
        from base_station.formation_planner import initial_formation_positions

        X, msg = initial_formation_positions(scenario)
        if X is not None:
            return X
        log.warning("initial formation: %s; starting from the line", msg)
    return line_positions(scenario)


def line_positions(scenario: Scenario) -> np.ndarray:
    """(n, 3): the line along x centred on the origin, ``spacing`` apart, at ``formation.altitude``."""
    n = scenario.team.n
    f = scenario.formation
    xs = (np.arange(n) - (n - 1) / 2.0) * f.spacing
    return np.column_stack([xs, np.zeros(n), np.full(n, f.altitude)])


def initial_adjacency(scenario: Scenario) -> np.ndarray:
    return _GRAPHS[scenario.team.initial_graph](scenario.team.n)


def initial_weights(scenario: Scenario) -> np.ndarray:
    return graphs.metropolis_weights(initial_adjacency(scenario))
