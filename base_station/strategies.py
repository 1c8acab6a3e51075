"""Reconfiguration strategies: the plan interface of the base station.

A strategy answers Problem 1 of the paper (configuration generation): given the configuration
before a deterioration event and the team's information at the event
(:class:`base_station.reconfig.ReconfigRequest`), return a new graph and consensus weights.
Strategies are pure: no transport, no clock, no global random state.

``none``    never changes the configuration (the base station does not call it).
``greedy``  the paper's baseline: one edge between the deteriorated robot and the robot with the
            lowest Tr(P) at f_p - 1, Metropolis weights on the new graph (or the fastest-mixing
            ones with ``team.weights = "fastest"``).
``accg``    agent-centric MISDP, ``tccg`` team-centric MISDP (see :mod:`base_station.misdp`).
``keep``    an ablation, not a strategy of the paper (issue 16): at every event a plan of the current
            graph and weights, sent as a reconfiguration (no positions), so that under the
            authors' fusion rule only the self-loop of their rebuilt graph changes.

Every strategy checks its request first (:func:`base_station.reconfig.validate_request`); no
exception escapes ``reconfigure``. cvxpy is imported only when an MISDP (or greedy's fastest-mixing
weights, ``team.weights = "fastest"``) is solved: a base station running none, keep, or greedy with
Metropolis weights never loads it.

A new strategy: a class with ``name`` and ``reconfigure(req) -> ReconfigResult`` here, its factory
in ``_REGISTRY`` (:func:`make_strategy`), its name in ``common.scenario.sections.STRATEGIES`` (the
scenario's check and ``--strategy``; ``tests/test_config.py`` checks that the two lists agree), and
any scenario options it takes in ``base_station.node._strategy_options``. The base station checks
every usable answer before it sends a plan (:class:`base_station.reconfig.ReconfigResult`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from base_station.reconfig import (
    ACCG,
    ERROR,
    OPTIMAL,
    TCCG,
    UNCHANGED,
    ReconfigRequest,
    ReconfigResult,
    invalid_result,
    validate_request,
)
from common.maths import graphs


class Strategy(Protocol):
    name: str

    def reconfigure(self, req: ReconfigRequest) -> ReconfigResult: ...


class GreedyStrategy:
    """Connect the deteriorated robot to the robot with the lowest Tr(P) at f_p - 1 (Section VI).

    Candidates are the robots not yet linked to it; ties go to the lower label. When the robot
    is already linked to everyone, or the edge budget is 0, the configuration is left unchanged.
    """

    name = "greedy"

    def __init__(self, weights: str = "metropolis"):
        """``weights``: "metropolis" (the paper's) or "fastest" (:mod:`base_station.weights`)."""
        if weights not in ("metropolis", "fastest"):
            raise ValueError(f"unknown weights {weights!r}; use 'metropolis' or 'fastest'")
        self.weights = weights

    def reconfigure(self, req: ReconfigRequest) -> ReconfigResult:
        problems = validate_request(req)
        if problems:
            return invalid_result(self.name, problems)
        try:
            return self._reconfigure(req)
        except Exception as exc:  # a bug must not take the base station down
            return ReconfigResult(ERROR, self.name, message=f"{type(exc).__name__}: {exc}")

    def _reconfigure(self, req: ReconfigRequest) -> ReconfigResult:
        t0 = time.perf_counter()
        i = int(req.robot)
        adj = np.array(req.adjacency, dtype=bool)
        candidates = [j for j in range(req.n) if j != i and not adj[i, j]]
        if not candidates:
            return ReconfigResult(UNCHANGED, self.name, adj, np.array(req.weights, dtype=float),
                                  message=f"robot {i} is already linked to every robot",
                                  solve_time=time.perf_counter() - t0)
        if req.n_e < 1:
            return ReconfigResult(UNCHANGED, self.name, adj, np.array(req.weights, dtype=float),
                                  message="edge budget n_e = 0: no edge may be added",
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


class KeepStrategy:
    """The current configuration, returned as a usable plan (``keep``, an ablation of issue 16).

    The base station sends it as a new plan (:attr:`sends_unchanged`) without positions, and the
    robots adopt it as a strategy's plan (``PlanBook.reconfigured``): under the authors' fusion
    rule the only change is the self-loop their rebuilt graph gets; under the other rules it
    changes nothing at all.
    """

    name = "keep"
    sends_unchanged = True  # a plan equal to the current one is sent all the same

    def reconfigure(self, req: ReconfigRequest) -> ReconfigResult:
        problems = validate_request(req)
        if problems:
            return invalid_result(self.name, problems)
        return ReconfigResult(OPTIMAL, self.name, np.array(req.adjacency, dtype=bool),
                              np.array(req.weights, dtype=float), message="kept the current graph and weights")


class MISDPStrategy:
    """ACCG or TCCG as a base-station strategy.

    Parameters
    ----------
    kind : {"accg", "tccg"}
    method : {"bnb", "enumerate"}
        Exact branch-and-bound (default) or brute-force enumeration.
    time_limit : float
        Seconds; the search stops with FEASIBLE (and its gap) when it runs out.
    node_limit : int
        Maximum search nodes (SDPs of the branch-and-bound).
    tccg_form : {"small", "big"}
        n small LMIs or one big LMI (TCCG only).
    rel_tol : float
        Relative optimality tolerance of the pruning.
    leaf : {None, "barrier", "cvxpy"}
        Fixed-support solver of the branch-and-bound (:mod:`base_station.leaves`): the numpy
        barrier (default for the small TCCG form and ACCG) or the compiled cvxpy + Clarabel
        formulation (default for tccg_form="big").

    The compiled formulations are kept per (n, s) shape inside the instance, so a base station
    that keeps one strategy object pays the cvxpy compilation once per team size.
    """

    def __init__(self, kind: str, method: str = "bnb", time_limit: float = 30.0,
                 node_limit: int = 100_000, tccg_form: str = "small", rel_tol: float = 1e-6,
                 leaf: str | None = None):
        if kind not in (ACCG, TCCG):
            raise ValueError(f"unknown MISDP kind {kind!r}")
        if method not in ("bnb", "enumerate"):
            raise ValueError(f"unknown method {method!r}; use 'bnb' or 'enumerate'")
        if tccg_form not in ("small", "big"):
            raise ValueError(f"unknown tccg_form {tccg_form!r}; use 'small' or 'big'")
        self.name = kind
        self.kind, self.method, self.time_limit, self.node_limit = kind, method, time_limit, node_limit
        self.tccg_form, self.rel_tol = tccg_form, rel_tol
        if leaf not in (None, "barrier", "cvxpy"):
            raise ValueError(f"unknown leaf solver {leaf!r}; use 'barrier' or 'cvxpy'")
        self.leaf = leaf
        self._solver = None

    def solve(self, inst):
        """The :class:`base_station.misdp.MISDPResult` of an :class:`base_station.misdp.Instance`."""
        if self.method == "enumerate":
            from base_station.misdp import enumerate_solve

            return enumerate_solve(inst, self.tccg_form, fresh=False, time_limit=self.time_limit)
        if self._solver is None:
            from base_station.bnb import BranchAndBound

            self._solver = BranchAndBound(self.tccg_form, leaf=self.leaf)
        return self._solver.solve(inst, time_limit=self.time_limit, node_limit=self.node_limit,
                                  rel_tol=self.rel_tol)

    def reconfigure(self, req: ReconfigRequest) -> ReconfigResult:
        problems = validate_request(req, positive_definite=self.kind == TCCG)
        if problems:
            return invalid_result(self.name, problems)
        try:
            from base_station.misdp import Instance

            inst = Instance(self.kind, req)
            res = self.solve(inst)
        except Exception as exc:  # a solver bug must not take the base station down
            return ReconfigResult(ERROR, self.name, message=f"{type(exc).__name__}: {exc}")
        return res.to_reconfig(self.name, inst.adjacency)


_REGISTRY: dict[str, Callable[..., Strategy]] = {
    "greedy": GreedyStrategy,
    "keep": KeepStrategy,
    ACCG: lambda **options: MISDPStrategy(ACCG, **options),
    TCCG: lambda **options: MISDPStrategy(TCCG, **options),
}


def make_strategy(name: str, **options) -> Strategy | None:
    """The strategy called ``name``; None for ``none``. Unknown names raise ValueError."""
    if name == "none":
        return None
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown strategy {name!r}; known: none, {', '.join(sorted(_REGISTRY))}") from None
    return factory(**options)
