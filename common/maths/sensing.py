"""Sensing: the sensing disc, noisy measurements and sensor deterioration."""

from __future__ import annotations

import numpy as np

from common.maths.randomness import gaussian


def in_range(robot_position: np.ndarray, target_position: np.ndarray, d_sen: float) -> bool:
    """Whether the target is inside the robot's sensing disc (closed ball of radius d_sen)."""
    return bool(np.linalg.norm(np.asarray(robot_position) - np.asarray(target_position)) <= d_sen)


def measure(x: np.ndarray, H: np.ndarray, R: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """z = H x + v, v ~ N(0, R) (the measurement model of Section III.A)."""
    return H @ x + gaussian(rng, R)


def deteriorate(R: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """R <- R + M M^T with M random (entries N(0, scale^2)): Tr(R) strictly grows (a.s.)."""
    M = rng.normal(0.0, scale, size=R.shape)
    R_new = R + M @ M.T
    return 0.5 * (R_new + R_new.T)
