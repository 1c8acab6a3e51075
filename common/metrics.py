"""Tracking metrics: max Tr(P) over trackers, max position error, NEES and its chi-square band."""

from __future__ import annotations

import numpy as np
from scipy import stats


def max_trace(P: np.ndarray) -> float:
    """max_i Tr(P_i) for P of shape (n, s, s)."""
    return float(np.max(np.trace(P, axis1=1, axis2=2)))


def position_errors(x_est: np.ndarray, x_true: np.ndarray) -> np.ndarray:
    """Euclidean (x, y) error of each tracker: x_est (n, s), x_true (s,)."""
    return np.linalg.norm(np.asarray(x_est)[:, :2] - np.asarray(x_true)[:2], axis=1)


def nees_band(dim: int, samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band for the average of ``samples`` NEES values of dimension ``dim``.

    If each NEES is chi2(dim) and they are independent, samples * mean ~ chi2(dim * samples).
    """
    alpha = 1.0 - confidence
    dof = dim * samples
    return (stats.chi2.ppf(alpha / 2, dof) / samples, stats.chi2.ppf(1 - alpha / 2, dof) / samples)
