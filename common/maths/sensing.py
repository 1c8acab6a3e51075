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


DRAWS = ("gaussian", "uniform")


def deteriorate(R: np.ndarray, rng: np.random.Generator, scale: float, draw: str = "gaussian") -> np.ndarray:
    """R <- R + M M^T with M square and random: Tr(R) strictly grows (a.s.).

    ``gaussian``: M's entries N(0, scale^2). ``uniform``: M's entries U[0, scale), the authors'
    deterioration (their ``scipy.random.rand(m, m) * mult``), so E[(M M^T)_ii] = m scale^2 / 3
    and E[(M M^T)_ij] = m scale^2 / 4 for i != j.
    """
    if draw == "uniform":
        M = rng.uniform(0.0, scale, size=R.shape)
    elif draw == "gaussian":
        M = rng.normal(0.0, scale, size=R.shape)
    else:
        raise ValueError(f"unknown deterioration draw {draw!r}; known: {', '.join(DRAWS)}")
    R_new = R + M @ M.T
    return 0.5 * (R_new + R_new.T)
