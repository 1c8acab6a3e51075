"""Where the robots start, and the initial configuration (graph and weights)."""

from __future__ import annotations

import logging

import numpy as np

from common import graphs
from common.config import Scenario
from common.errors import ConfigError

log = logging.getLogger(__name__)

GRAPHS = {"line": graphs.line_graph, "ring": graphs.ring_graph, "star": graphs.star_graph,
          "complete": graphs.complete_graph}
_GRAPHS = GRAPHS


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
    """(n, n) consensus weights of the initial graph.

    ``team.initial_weights`` when given; else Metropolis for ``team.weights = "metropolis"``.
    Fastest-mixing weights need an SDP (cvxpy), which robot processes must not import: the
    launcher resolves them into ``team.initial_weights`` (:func:`base_station.weights.resolve_initial_weights`)
    before any node starts, and every node reads the same matrix from the scenario.
    """
    team = scenario.team
    if len(team.initial_weights):
        return np.array(team.initial_weights, dtype=float)
    if team.weights == "fastest":
        raise ConfigError("team.weights", "'fastest' weights are not resolved: the launcher must fill "
                          "team.initial_weights (base_station.weights.resolve_initial_weights) before the nodes start")
    return graphs.metropolis_weights(initial_adjacency(scenario))


def needs_weights(scenario: Scenario) -> bool:
    """Whether the initial weights still have to be computed by the launcher."""
    return scenario.team.weights == "fastest" and not len(scenario.team.initial_weights)
