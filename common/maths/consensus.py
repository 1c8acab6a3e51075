"""Consensus on information (eqs. 7 and 8 of the paper).

Omega_i(l+1) = sum_{j in N_i u {i}} A_ij Omega_j(l)      (7)
q_i(l+1)     = sum_{j in N_i u {i}} A_ij q_j(l)          (8)

``combine`` is what one tracker computes from what it holds and what it received (on arrays;
``combine_flat`` is the same on flat pairs, bit for bit, and is what the robots run);
``consensus_rounds`` runs L rounds for the whole team at once (the matrix form used by tests
and by the experiment tools).
"""

from __future__ import annotations

import functools
from typing import Mapping

import numpy as np

from common.wire.messages import from_flat, to_flat  # noqa: F401 - the flat form, for callers of this module


def combine(i: int, weights_row: np.ndarray, own: tuple[np.ndarray, np.ndarray],
            received: Mapping[int, tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One tracker's step of eqs. (7)-(8).

    Parameters
    ----------
    i : int
        This tracker's label.
    weights_row : (n,) array
        Row i of the consensus weights A.
    own : (Omega_i(l), q_i(l))
    received : {j: (Omega_j(l), q_j(l))}
        The neighbours' values. A neighbour with positive weight but no value (lost or late at a
        deadline) is replaced by the tracker's own value: its weight moves onto the diagonal, so
        the step stays a convex combination.

    The sum runs over labels in increasing order so that every implementation of the team
    (in memory, over Zenoh) adds in the same order and gets the same bits.
    """
    return combine_terms(i, weight_terms(weights_row), own, received)


def weight_terms(weights_row: np.ndarray) -> list[tuple[int, float]]:
    """The nonzero entries (j, A_ij) of a weights row, in increasing label order. A tracker
    computes them once per epoch and hands them to :func:`combine_flat` (or
    :func:`combine_terms`) every round."""
    return [(j, float(weights_row[j])) for j in np.flatnonzero(weights_row).tolist()]


def combine_terms(i: int, terms: list[tuple[int, float]], own: tuple[np.ndarray, np.ndarray],
                  received: Mapping[int, tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`combine` with the row's terms precomputed, on arrays (the robots' rounds use
    :func:`combine_flat`, which gives the same bits)."""
    omega_i, q_i = own
    omega = q = None
    for j, a in terms:
        om_j, q_j = own if j == i else received.get(j, own)
        if omega is None:
            omega, q = a * om_j, a * q_j
        else:
            omega += a * om_j
            q += a * q_j
    if omega is None:  # an all-zero row (never a valid plan): nothing to add
        return np.zeros_like(omega_i), np.zeros_like(q_i)
    omega += omega.T  # numpy buffers the overlapping operand: (O + O^T) / 2 elementwise
    omega *= 0.5
    return omega, q


@functools.lru_cache(maxsize=None)
def _mirror(s: int) -> tuple[int, ...]:
    """Index of the transposed entry of each entry of a row-major s x s matrix."""
    return tuple(c * s + r for r in range(s) for c in range(s))


def combine_flat(i: int, terms: list[tuple[int, float]], own: tuple, received: Mapping[int, tuple],
                 s: int) -> tuple:
    """:func:`combine_terms` on flat pairs (``Consensus.info``: Omega row by row, then q, as
    Python floats), in plain Python: no numpy call, which in a robot's round is what costs most
    (see ``Consensus``). Bit for bit the same as :func:`combine_terms`: the same products and
    sums in the same order, each rounded once, then (Omega + Omega^T) / 2 entry by entry."""
    acc = None
    for j, a in terms:
        v = own if j == i else received.get(j, own)
        if acc is None:
            acc = [a * x for x in v]
        else:
            acc = [t + a * x for t, x in zip(acc, v, strict=True)]  # a pair of another size: ValueError
    if acc is None:  # an all-zero row (never a valid plan): nothing to add
        return (0.0,) * len(own)
    ss = s * s
    return tuple([(acc[p] + acc[m]) * 0.5 for p, m in enumerate(_mirror(s))] + acc[ss:])


def consensus_rounds(weights: np.ndarray, omegas: np.ndarray, qs: np.ndarray,
                     L: int) -> tuple[np.ndarray, np.ndarray]:
    """L rounds for the whole team: Omega(l+1) = (A kron I) Omega(l), likewise q.

    Parameters
    ----------
    weights : (n, n)
    omegas : (n, s, s)
    qs : (n, s)
    """
    for _ in range(L):
        omegas = np.einsum("ij,jab->iab", weights, omegas)
        qs = weights @ qs
    return omegas, qs
