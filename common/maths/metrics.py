"""Tracking metrics: the chi-square band of an average NEES, and the Monte-Carlo ANEES (the NEES
of one epoch is :func:`common.maths.kalman.nees`; the recorder writes each epoch's Tr(P), position
error and NEES into the run database, :mod:`orchestration.summary` takes their maxima)."""

from __future__ import annotations

import numpy as np
from scipy import stats


def nees_band(dim: int, samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band for the average of ``samples`` NEES values of dimension ``dim``.

    If each NEES is chi2(dim) and they are independent, samples * mean ~ chi2(dim * samples).
    """
    alpha = 1.0 - confidence
    dof = dim * samples
    return (stats.chi2.ppf(alpha / 2, dof) / samples, stats.chi2.ppf(1 - alpha / 2, dof) / samples)


def anees(nees: np.ndarray, epochs: np.ndarray | None = None) -> float | np.ndarray:
    """Monte-Carlo ANEES: NEES averaged over the runs at each epoch, then over the epochs.

    Parameters
    ----------
    nees : (runs, T) or (runs, T, n) array
        One filter's (or each of n trackers') NEES per run and epoch.
    epochs : (T,) bool array, optional
        The epochs to average over (default: all).

    Returns a float, or an (n,) array per tracker (NaN where ``epochs`` selects none). Averaging
    over the runs first keeps the samples independent; compare with :func:`nees_band` (dim, runs).
    """
    per_epoch = np.asarray(nees, float).mean(axis=0)
    if epochs is not None:
        per_epoch = per_epoch[np.asarray(epochs, bool)]
    if per_epoch.shape[0] == 0:  # no epoch to average over: NaN, without numpy's warning
        return np.full(per_epoch.shape[1:], np.nan) if per_epoch.ndim > 1 else float("nan")
    out = per_epoch.mean(axis=0)
    return float(out) if np.ndim(out) == 0 else out
