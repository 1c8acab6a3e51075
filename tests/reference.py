"""Test oracles: one tracker's consensus step written on numpy arrays, the plain form of
:func:`common.maths.consensus.combine` (which the robots run on flat values). The same products
and sums in the same order, so the flat form must give these very bits."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from common.maths.consensus import weight_terms


def combine_pair(i: int, weights_row: np.ndarray, own: tuple[np.ndarray, np.ndarray],
                 received: Mapping[int, tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (7)-(8) for one tracker on (Omega (s, s), q (s,)) arrays; a neighbour without a value
    is replaced by ``own``; then (Omega + Omega^T) / 2."""
    omega_i, q_i = own
    omega = q = None
    for j, a in weight_terms(weights_row):
        om_j, q_j = own if j == i else received.get(j, own)
        if omega is None:
            omega, q = a * om_j, a * q_j
        else:
            omega += a * om_j
            q += a * q_j
    if omega is None:
        return np.zeros_like(omega_i), np.zeros_like(q_i)
    omega += omega.T  # numpy buffers the overlapping operand: (O + O^T) / 2 elementwise
    omega *= 0.5
    return omega, q


def combine_vector(i: int, weights_row: np.ndarray, own: np.ndarray,
                   received: Mapping[int, np.ndarray]) -> np.ndarray:
    """The same sum on a vector, from zero (the hybrid rule's indicator)."""
    out = np.zeros_like(own)
    for j in np.flatnonzero(weights_row).tolist():
        out += weights_row[j] * (own if j == i else received.get(j, own))
    return out


def combine_hybrid(i: int, weights_row: np.ndarray, own: tuple, received: Mapping[int, tuple]) -> tuple:
    """One step of the hybrid rule on (Omega^p, q^p, dOmega, dq, indicator) arrays."""
    prior = combine_pair(i, weights_row, (own[0], own[1]), {j: (r[0], r[1]) for j, r in received.items()})
    meas = combine_pair(i, weights_row, (own[2], own[3]), {j: (r[2], r[3]) for j, r in received.items()})
    ind = combine_vector(i, weights_row, own[4], {j: r[4] for j, r in received.items()})
    return prior[0], prior[1], meas[0], meas[1], ind
