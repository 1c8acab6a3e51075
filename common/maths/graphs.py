"""Graph utilities for communication configurations.

Adjacency matrices are (n, n) boolean arrays, symmetric, with a False diagonal (no self loops);
weight matrices are (n, n) float arrays with the graph's support plus a positive diagonal.
"""

from __future__ import annotations

import numpy as np


def line_graph(n: int) -> np.ndarray:
    """Path 0 - 1 - ... - (n-1)."""
    adj = np.zeros((n, n), dtype=bool)
    idx = np.arange(n - 1)
    adj[idx, idx + 1] = adj[idx + 1, idx] = True
    return adj


def ring_graph(n: int) -> np.ndarray:
    adj = line_graph(n)
    if n > 2:
        adj[0, n - 1] = adj[n - 1, 0] = True
    return adj


def complete_graph(n: int) -> np.ndarray:
    return ~np.eye(n, dtype=bool)


def star_graph(n: int, center: int = 0) -> np.ndarray:
    adj = np.zeros((n, n), dtype=bool)
    adj[center, :] = adj[:, center] = True
    adj[center, center] = False
    return adj


def from_edges(n: int, edges) -> np.ndarray:
    adj = np.zeros((n, n), dtype=bool)
    for i, j in edges:
        if i == j:
            raise ValueError(f"self loop ({i}, {j}) is not an edge")
        adj[i, j] = adj[j, i] = True
    return adj


def edges(adj: np.ndarray) -> list[tuple[int, int]]:
    """Undirected edges (i < j), sorted."""
    i, j = np.nonzero(np.triu(adj, 1))
    return list(zip(i.tolist(), j.tolist()))


def neighbours(adj: np.ndarray, i: int) -> list[int]:
    return np.flatnonzero(adj[i]).tolist()


def is_valid_adjacency(adj: np.ndarray) -> bool:
    adj = np.asarray(adj)
    return (adj.ndim == 2 and adj.shape[0] == adj.shape[1] and adj.dtype == bool
            and bool(np.all(adj == adj.T)) and not bool(np.any(np.diag(adj))))


def _reach(adj: np.ndarray, start: int, free: np.ndarray) -> list[int]:
    """Nodes reachable from ``start`` through ``free`` nodes, breadth-first (start first); marks
    them not free."""
    free[start] = False
    seen, frontier = [start], [start]
    while frontier:
        nxt = np.flatnonzero(np.any(adj[frontier], axis=0) & free)
        free[nxt] = False
        frontier = nxt.tolist()
        seen += frontier
    return seen


def is_connected(adj: np.ndarray) -> bool:
    """Breadth-first search from node 0."""
    n = adj.shape[0]
    return n == 0 or len(_reach(adj, 0, np.ones(n, dtype=bool))) == n


def components(adj: np.ndarray, members=None) -> list[list[int]]:
    """Connected components of the graph induced by ``members`` (default: every node), each
    sorted, in the order of their smallest node."""
    n = adj.shape[0]
    free = np.zeros(n, dtype=bool)
    free[list(range(n)) if members is None else list(members)] = True
    out = []
    for start in range(n):
        if free[start]:
            out.append(sorted(_reach(adj, start, free)))
    return out


def edge_changes(old: np.ndarray, new: np.ndarray) -> int:
    """Number of undirected edges added or removed.

    Equals ||Pi - Abar||_F^2 / 2 with unit diagonals on both (the budget constraint of the paper).
    """
    return int(np.count_nonzero(np.triu(np.asarray(old, bool) != np.asarray(new, bool), 1)))


def metropolis_weights(adj: np.ndarray) -> np.ndarray:
    """Metropolis-Hastings weights: A_ij = 1 / (1 + max(d_i, d_j)) on edges, rows sum to one.

    Symmetric, doubly stochastic, positive diagonal, supported on the graph.
    """
    adj = np.asarray(adj, dtype=bool)
    deg = adj.sum(axis=1)
    w = np.where(adj, 1.0 / (1.0 + np.maximum.outer(deg, deg)), 0.0)
    np.fill_diagonal(w, 0.0)
    np.fill_diagonal(w, 1.0 - w.sum(axis=1))
    return w


def second_largest_eigenvalue(weights: np.ndarray) -> float:
    """Second-largest eigenvalue magnitude of a symmetric doubly stochastic matrix.

    It bounds the convergence rate of consensus: the disagreement shrinks at least as fast as
    lambda_2^l.
    """
    ev = np.sort(np.abs(np.linalg.eigvalsh(np.asarray(weights, float))))[::-1]
    return float(ev[1]) if ev.size > 1 else 0.0


def support(weights: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Adjacency implied by the off-diagonal support of a weight matrix."""
    adj = np.abs(np.asarray(weights)) > tol
    np.fill_diagonal(adj, False)
    return adj | adj.T


def check_weights(weights: np.ndarray, adj: np.ndarray, tol: float = 1e-8) -> list[str]:
    """Reasons why ``weights`` is not a valid consensus matrix for ``adj`` (empty when valid)."""
    w = np.asarray(weights, float)
    problems = []
    n = adj.shape[0]
    if w.shape != (n, n):
        return [f"shape {w.shape} is not ({n}, {n})"]
    if not np.all(np.isfinite(w)):
        return ["not finite"]
    if np.max(np.abs(w - w.T)) > tol:
        problems.append("not symmetric")
    if np.max(np.abs(w.sum(axis=1) - 1.0)) > tol:
        problems.append("rows do not sum to one")
    if np.min(np.diag(w)) <= 0:
        problems.append("diagonal not positive")
    off = ~np.eye(n, dtype=bool)
    if np.any(w[off] < -tol):
        problems.append("negative off-diagonal weight")
    if np.any(np.abs(w[off & ~adj]) > tol):
        problems.append("weight on a non-edge")
    return problems


def clean_weights(weights: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """Project solver weights onto the graph's support exactly.

    Off-support entries (solver round-off) become 0, the matrix is symmetrized, and the
    diagonal takes what makes every row sum to one, so the weights are exactly doubly
    stochastic on the graph and no tracker ever waits on a non-neighbour.
    """
    w = np.where(np.asarray(adj, bool), np.asarray(weights, float), 0.0)
    w = np.clip(0.5 * (w + w.T), 0.0, None)
    np.fill_diagonal(w, 0.0)
    np.fill_diagonal(w, 1.0 - w.sum(axis=1))
    return w
