"""Reconfiguring the robots that are alive: a team-size-n request restricted to the survivors.

A robot whose process died stays in every matrix (plans keep shape n) but has no links and
weight 1 on its diagonal (:mod:`base_station.repair`). A deterioration event after a death is a
problem over the survivors only: the strategy (greedy, ACCG, TCCG) sees the sub-team as a team
of its own, with its own Theorem 1 margin ``(1/m) 1 1^T + (1 - mu) I >= A`` over the m survivors,
its own edge budget and its own Omega_j(0), and the answer is put back into shape n with the
dead robots isolated. Edges that touched a dead robot are gone already (the repair plan removed
them), so the event plan composes with the repair plan: its budget counts only edges between
survivors, measured from the repaired graph.

Pure functions over arrays: no transport, no clock.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from base_station.reconfig import ReconfigRequest, ReconfigResult
from common.maths import graphs


def restrict(req: ReconfigRequest, members: list[int]) -> ReconfigRequest:
    """The request over ``members`` (sorted labels, the deteriorated robot among them), relabelled
    0..m-1 in that order. The current weights are cleaned onto the survivors' graph (a dead robot's
    weight, if it still had one, moves onto the diagonal), so they stay doubly stochastic."""
    idx = np.asarray(members, dtype=int)
    if req.robot not in members:
        raise ValueError(f"robot {req.robot} is not among the live robots {members}")
    adj = np.asarray(req.adjacency, dtype=bool)[np.ix_(idx, idx)]
    weights = graphs.clean_weights(np.asarray(req.weights, dtype=float)[np.ix_(idx, idx)], adj)
    return dataclasses.replace(req, robot=members.index(req.robot), adjacency=adj, weights=weights,
                               omega0=np.asarray(req.omega0)[idx],
                               trace_P_prev=np.asarray(req.trace_P_prev, dtype=float)[idx])


def embed(result: ReconfigResult, members: list[int], n: int) -> ReconfigResult:
    """A sub-team's answer back in shape n: the members' block where it was, every other robot
    isolated with weight 1 on its diagonal. Labels in ``extra['added']`` are mapped back too."""
    if result.adjacency is None or result.weights is None:
        return result
    idx = np.asarray(members, dtype=int)
    adj = np.zeros((n, n), dtype=bool)
    adj[np.ix_(idx, idx)] = np.asarray(result.adjacency, dtype=bool)
    weights = np.eye(n)
    weights[np.ix_(idx, idx)] = np.asarray(result.weights, dtype=float)
    extra = dict(result.extra)
    if "added" in extra:
        extra["added"] = [(members[a], members[b]) for a, b in extra["added"]]
    extra["members"] = list(members)
    message = f"{result.message} (over the live robots {members}, labelled 0..{len(members) - 1} in that order)"
    return dataclasses.replace(result, adjacency=adj, weights=weights, extra=extra, message=message.lstrip())


def reconfigure_live(strategy, req: ReconfigRequest, members: list[int]) -> ReconfigResult:
    """``strategy.reconfigure`` over the live robots ``members`` of a team of ``req.n``."""
    if len(members) == req.n:
        return strategy.reconfigure(req)
    result = strategy.reconfigure(restrict(req, members))
    return embed(result, members, req.n)
