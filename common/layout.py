"""Where the robots start, and the initial configuration (graph and weights)."""

from __future__ import annotations

import numpy as np

from common import graphs
from common.config import Scenario

_GRAPHS = {"line": graphs.line_graph, "ring": graphs.ring_graph, "star": graphs.star_graph,
           "complete": graphs.complete_graph}


def initial_positions(scenario: Scenario) -> np.ndarray:
    """(n, 3) start positions: a line along x centred on the origin, ``spacing`` apart, at
    ``formation.altitude``. Linked neighbours of the initial line graph are within [d_s, d_mc]."""
    n = scenario.team.n
    f = scenario.formation
    xs = (np.arange(n) - (n - 1) / 2.0) * f.spacing
    return np.column_stack([xs, np.zeros(n), np.full(n, f.altitude)])


def initial_adjacency(scenario: Scenario) -> np.ndarray:
    return _GRAPHS[scenario.team.initial_graph](scenario.team.n)


def initial_weights(scenario: Scenario) -> np.ndarray:
    return graphs.metropolis_weights(initial_adjacency(scenario))
