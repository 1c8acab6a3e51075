"""Repairing the communication graph around robots that died, and adding them back (issue 7).

Pure functions over adjacency matrices (no transport, no clock). A dead robot keeps its row and
column (matrices keep shape n) but has no edges, so Metropolis weights give it weight 1 on its
diagonal: it is an isolated, self-contained vertex, and the survivors never wait on it.

Removing a robot can split the survivors into components (the line graph around a middle robot,
a star around its centre). The repair adds edges between components, nearest pair first (the
robots' positions are known from their heartbeats, and a short link is the one the radio can
carry), at most ``budget`` of them. If the budget does not suffice the plan still goes out (each
component keeps a consistent estimate of its own) and the caller reports it as disconnected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.maths import graphs


@dataclass(frozen=True)
class Repair:
    adjacency: np.ndarray  # (n, n) bool
    weights: np.ndarray  # (n, n) Metropolis weights; isolated rows are e_i
    added: tuple[tuple[int, int], ...]  # edges added to reconnect
    removed: tuple[tuple[int, int], ...]  # edges that touched the robots taken out
    connected: bool  # whether the robots in the graph form one component


def _distance(positions: np.ndarray | None, u: int, v: int) -> float:
    if positions is None:
        return float(abs(u - v))
    return float(np.linalg.norm(np.asarray(positions[u]) - np.asarray(positions[v])))


def repair(adjacency: np.ndarray, out: set[int] | frozenset[int], positions: np.ndarray | None = None,
           budget: int = 2) -> Repair:
    """Take robots ``out`` out of the graph and reconnect the rest with at most ``budget`` new edges.

    Parameters
    ----------
    adjacency : (n, n) bool, the current graph (robots already out may be isolated in it).
    out : labels of the robots to isolate (dead).
    positions : (n, 3) positions used to pick the shortest joining edges (None: label distance).
    budget : the most edges added.
    """
    adj = np.array(adjacency, dtype=bool)
    n = adj.shape[0]
    removed = tuple((i, j) for i, j in graphs.edges(adj) if i in out or j in out)
    for i in out:
        adj[i, :] = False
        adj[:, i] = False
    members = [i for i in range(n) if i not in out]
    added: list[tuple[int, int]] = []
    comps = graphs.components(adj, members)
    while len(comps) > 1 and len(added) < budget:
        # the shortest edge between two different components (Kruskal on components)
        best = None
        for a in range(len(comps)):
            for b in range(a + 1, len(comps)):
                for u in comps[a]:
                    for v in comps[b]:
                        d = _distance(positions, u, v)
                        if best is None or d < best[0] - 1e-12:
                            best = (d, min(u, v), max(u, v))
        _, u, v = best
        adj[u, v] = adj[v, u] = True
        added.append((u, v))
        comps = graphs.components(adj, members)
    return Repair(adj, graphs.metropolis_weights(adj), tuple(added), removed, len(comps) <= 1)


def rejoin(adjacency: np.ndarray, robot: int, out: set[int] | frozenset[int],
           positions: np.ndarray | None = None) -> Repair:
    """Add ``robot`` back with one edge to its nearest teammate still in the graph."""
    adj = np.array(adjacency, dtype=bool)
    n = adj.shape[0]
    others = [j for j in range(n) if j != robot and j not in out]
    added: tuple[tuple[int, int], ...] = ()
    if others and not adj[robot].any():
        j = min(others, key=lambda j: (_distance(positions, robot, j), j))
        adj[robot, j] = adj[j, robot] = True
        added = ((min(robot, j), max(robot, j)),)
    members = [i for i in range(n) if i not in out]
    return Repair(adj, graphs.metropolis_weights(adj), added, (), len(graphs.components(adj, members)) <= 1)
