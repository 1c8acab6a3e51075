"""Consensus on information (eqs. 7 and 8 of the paper).

Omega_i(l+1) = sum_{j in N_i u {i}} A_ij Omega_j(l)      (7)
q_i(l+1)     = sum_{j in N_i u {i}} A_ij q_j(l)          (8)

:func:`combine` is what one tracker computes from what it holds and what it received, on a
*flat* consensus value (a tuple of floats whose :class:`Layout` says which runs are s x s
matrices and which are vectors); it is what the robots run, whatever the fusion rule
(:mod:`common.maths.rules`). :func:`consensus_rounds` runs L rounds for the whole team at once
(the matrix form used by tests and by the experiment tools).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

MATRIX = "matrix"
VECTOR = "vector"


class Layout:
    """Where the matrices and vectors of a flat consensus value are: ``blocks`` in order, each
    ``("matrix", s)`` (s x s, row by row, symmetrized after every step) or ``("vector", m)``.

    Flat because a round runs in plain Python: no numpy call, which in a robot's round is what
    costs most (BENCHMARKS.md, issue 3).
    """

    def __init__(self, *blocks: tuple[str, int]):
        self.blocks = blocks
        segments = []
        start = 0
        for kind, m in blocks:
            if kind == MATRIX:
                segments.append((start, start + m * m, _mirror(start, m)))
                start += m * m
            elif kind == VECTOR:
                if segments and segments[-1][2] is None:  # one slice for adjacent vectors
                    segments[-1] = (segments[-1][0], start + m, None)
                else:
                    segments.append((start, start + m, None))
                start += m
            else:
                raise ValueError(f"unknown block kind {kind!r}")
        self.size = start
        self.segments = tuple(segments)  # (start, stop, (entry, its transpose) pairs or None)

    def flat(self, *arrays: np.ndarray) -> tuple:
        """The flat value of one array per block (matrices row by row), as Python floats."""
        out: list = []
        for a in arrays:
            out += np.asarray(a, dtype=np.float64).ravel().tolist()
        return tuple(out)

    def arrays(self, value: tuple) -> list[np.ndarray]:
        """One fresh array per block (views of one new array)."""
        a = np.array(value, dtype=np.float64)
        out = []
        start = 0
        for kind, m in self.blocks:
            if kind == MATRIX:
                out.append(a[start:start + m * m].reshape(m, m))
                start += m * m
            else:
                out.append(a[start:start + m])
                start += m
        return out


@functools.cache
def _mirror(start: int, s: int) -> tuple[tuple[int, int], ...]:
    """(index, index of the transposed entry) of each entry of a row-major s x s matrix at ``start``."""
    return tuple((start + r * s + c, start + c * s + r) for r in range(s) for c in range(s))


def weight_terms(weights_row: np.ndarray) -> list[tuple[int, float]]:
    """The nonzero entries (j, A_ij) of a weights row, in increasing label order. A tracker
    computes them once per epoch and hands them to :func:`combine` every round."""
    return [(j, float(weights_row[j])) for j in np.flatnonzero(weights_row).tolist()]


def combine(i: int, terms: list[tuple[int, float]], own: tuple, received: Mapping[int, tuple],
            layout: Layout) -> tuple:
    """One tracker's step of eqs. (7)-(8) on flat values.

    Parameters
    ----------
    i : int
        This tracker's label.
    terms : [(j, A_ij)]
        The nonzero entries of row i of the consensus weights (:func:`weight_terms`).
    own : tuple
        The tracker's value of this round.
    received : {j: value}
        The neighbours' values. A neighbour with positive weight but no value (lost or late at a
        deadline) is replaced by the tracker's own value: its weight moves onto the diagonal, so
        the step stays a convex combination. A value of another length raises ValueError.
    layout : where the matrices are: each is replaced by (M + M^T) / 2 entry by entry after the sum.

    The sum runs over labels in increasing order, each product and sum rounded once, so that
    every implementation of the team (in memory, over Zenoh) adds in the same order and gets
    the same bits (the array form of this sum, in the tests, gets them too).
    """
    acc = None
    for j, a in terms:
        v = own if j == i else received.get(j, own)
        if acc is None:
            acc = [a * x for x in v]
        else:
            acc = [t + a * x for t, x in zip(acc, v, strict=True)]  # a value of another size: ValueError
    if acc is None:  # an all-zero row (never a valid plan): nothing to add
        return (0.0,) * len(own)
    out: list = []
    for start, stop, pairs in layout.segments:
        if pairs is None:
            out += acc[start:stop]
        else:
            out += [(acc[p] + acc[m]) * 0.5 for p, m in pairs]
    return tuple(out)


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
