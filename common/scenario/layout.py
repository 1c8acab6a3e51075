"""Where the robots start, and the initial configuration (graph and weights)."""

from __future__ import annotations

import numpy as np

from common.errors import ConfigError
from common.maths import graphs
from common.scenario.config import Scenario

GRAPHS = {"line": graphs.line_graph, "ring": graphs.ring_graph, "star": graphs.star_graph,
          "complete": graphs.complete_graph}
_GRAPHS = GRAPHS


def initial_positions(scenario: Scenario) -> np.ndarray:
    """(n, 3) start positions.

    ``formation.start_positions`` when given; else, for ``formation.initial = "line"``, a line
    along x centred on the origin, ``spacing`` apart, at ``formation.altitude`` (linked
    neighbours of the initial line graph are within [d_s, d_mc]). Synthesized start positions
    (Problem 2 for the initial graph) are the base station's annealing, which a robot must not
    run: the launcher resolves them into ``formation.start_positions``
    (:func:`orchestration.resolve.resolve`) before any node starts.
    """
    if needs_positions(scenario):
        raise ConfigError("formation.start_positions", "synthesized start positions are not resolved: the launcher "
                          "must fill them (orchestration.resolve) before the nodes start")
    f = scenario.formation
    return np.array(f.start_positions, dtype=float) if len(f.start_positions) else line_positions(scenario)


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
    launcher resolves them into ``team.initial_weights`` (:func:`orchestration.resolve.resolve`)
    before any node starts, and every node reads the same matrix from the scenario.
    """
    if needs_weights(scenario):
        raise ConfigError("team.weights", "'fastest' weights are not resolved: the launcher must fill "
                          "team.initial_weights (orchestration.resolve) before the nodes start")
    team = scenario.team
    if len(team.initial_weights):
        return np.array(team.initial_weights, dtype=float)
    return graphs.metropolis_weights(initial_adjacency(scenario))


def needs_weights(scenario: Scenario) -> bool:
    """Whether the initial weights still have to be computed by the launcher."""
    return scenario.team.weights == "fastest" and not len(scenario.team.initial_weights)


def needs_positions(scenario: Scenario) -> bool:
    """Whether the start positions still have to be synthesized by the launcher."""
    return scenario.formation.initial == "synthesized" and not len(scenario.formation.start_positions)
