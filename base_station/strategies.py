"""Reconfiguration strategies: the plan interface of the base station.

A strategy answers Problem 1 of the paper (configuration generation): given the configuration
before a deterioration event and the team's information at the event, return a new graph and
consensus weights. Strategies are pure: no transport, no clock, no global random state.

``none``    never changes the configuration (the base station does not call it).
``greedy``  the paper's baseline: one edge between the deteriorated robot and the robot with the
            lowest Tr(P) at f_p - 1, Metropolis weights on the new graph (or the fastest-mixing
            ones with ``team.weights = "fastest"``).
``accg``    agent-centric MISDP, ``tccg`` team-centric MISDP (see :mod:`base_station.misdp`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from common import graphs

# Result statuses. Every strategy returns one of these, never a raw solver status.
OPTIMAL = "optimal"  # proven optimal (exact solvers) or the rule's unique answer (greedy)
FEASIBLE = "feasible"  # a valid configuration, optimality not proven (limits hit); see gap
UNCHANGED = "unchanged"  # nothing to change (e.g. greedy with the robot already linked to all)
INFEASIBLE = "infeasible"  # no connected configuration within the edge budget
ERROR = "error"  # the solver failed; the message says why
USABLE = (OPTIMAL, FEASIBLE)


@dataclass(frozen=True)
class ReconfigRequest:
    """Everything a strategy may use, taken at the deterioration event f_p.

    Attributes
    ----------
    robot : int
        Label of the robot whose Tr(R) increased at f_p.
    epoch : int
        f_p.
    adjacency : (n, n) bool array
        Unweighted adjacency of C[f_p - 1], symmetric, False on the diagonal.
    weights : (n, n) float array
        Consensus weights of C[f_p - 1].
    omega0 : (n, s, s) float array
        Omega_j(0) of every robot at f_p (after its local update, before consensus).
    trace_P_prev : (n,) float array
        Tr(P_j) of every robot at f_p - 1 (after consensus).
    n_e : int
        Edge budget: at most n_e edges added or removed.
    mu, eps : float
        Connectivity margin of (1/n)11^T + (1 - mu) I >= A, and lower bound on diag(A).
    """

    robot: int
    epoch: int
    adjacency: np.ndarray
    weights: np.ndarray
    omega0: np.ndarray
    trace_P_prev: np.ndarray
    n_e: int = 1
    mu: float = 1e-3
    eps: float = 1e-3

    @property
    def n(self) -> int:
        return self.adjacency.shape[0]


@dataclass
class ReconfigResult:
    """A strategy's answer. ``adjacency`` and ``weights`` are set when ``status`` is usable."""

    status: str
    strategy: str
    adjacency: np.ndarray | None = None
    weights: np.ndarray | None = None
    objective: float = float("nan")
    bound: float = float("nan")
    gap: float = float("nan")
    nodes: int = 0
    solve_time: float = 0.0
    message: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        return self.status in USABLE


class Strategy(Protocol):
    name: str

    def reconfigure(self, req: ReconfigRequest) -> ReconfigResult: ...


class GreedyStrategy:
    """Connect the deteriorated robot to the robot with the lowest Tr(P) at f_p - 1 (Section VI).

    Candidates are the robots not yet linked to it; ties go to the lower label. When the robot
    is already linked to everyone, the configuration is left unchanged.
    """

    name = "greedy"

    def __init__(self, weights: str = "metropolis"):
        """``weights``: "metropolis" (the paper's) or "fastest" (:mod:`base_station.weights`)."""
        if weights not in ("metropolis", "fastest"):
            raise ValueError(f"unknown weights {weights!r}; use 'metropolis' or 'fastest'")
        self.weights = weights

    def reconfigure(self, req: ReconfigRequest) -> ReconfigResult:
        t0 = time.perf_counter()
        i = req.robot
        adj = np.array(req.adjacency, dtype=bool)
        candidates = [j for j in range(req.n) if j != i and not adj[i, j]]
        if not candidates:
            return ReconfigResult(UNCHANGED, self.name, adj, np.array(req.weights, dtype=float),
                                  message=f"robot {i} is already linked to every robot",
                                  solve_time=time.perf_counter() - t0)
        j = min(candidates, key=lambda c: (req.trace_P_prev[c], c))
        adj[i, j] = adj[j, i] = True
        if self.weights == "fastest":
            from base_station.weights import fastest_mixing_weights  # cvxpy: base station only

            weights = fastest_mixing_weights(adj, eps=req.eps).weights
        else:
            weights = graphs.metropolis_weights(adj)
        return ReconfigResult(OPTIMAL, self.name, adj, weights, objective=float(req.trace_P_prev[j]),
                              message=f"added edge ({i}, {j})", extra={"added": [(i, j)]},
                              solve_time=time.perf_counter() - t0)


_REGISTRY: dict[str, Callable[..., Strategy]] = {"greedy": GreedyStrategy}


def register(name: str, factory: Callable[..., Strategy]) -> None:
    _REGISTRY[name] = factory


def make_strategy(name: str, **options) -> Strategy | None:
    """The strategy called ``name``; None for ``none``. Unknown names raise ValueError."""
    if name == "none":
        return None
    if name in ("accg", "tccg") and name not in _REGISTRY:
        from base_station import misdp  # noqa: F401  (registers accg and tccg)
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown strategy {name!r}; known: none, {', '.join(sorted(_REGISTRY))}") from None
    return factory(**options)
