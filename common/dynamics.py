"""Target dynamics: the linearized Dubins car of Section VI.

State x = [x, y, theta, v], input u = [v_tilde, theta_tilde] held constant (a circle of radius
v_tilde / theta_tilde). Eq. (1): x_{k+1} = F x_k + G(theta_k) u_k + w_k, w_k ~ N(0, Q).
"""

from __future__ import annotations

import numpy as np

from common.randomness import gaussian

STATE_DIM = 4

#: F of Section VI: position and heading integrate, velocity is reset by the input each step.
F_DUBINS = np.diag([1.0, 1.0, 1.0, 0.0])


def input_matrix(theta: float, dt: float) -> np.ndarray:
    """G(theta) of Section VI, shape (4, 2)."""
    return np.array([
        [np.cos(theta) * dt, 0.0],
        [np.sin(theta) * dt, 0.0],
        [0.0, dt],
        [1.0, 0.0],
    ])


def drift(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Noise-free step F x + G(theta) u, with theta taken from ``x`` itself.

    The truth uses the true heading; a tracker's prediction uses its own estimate (eq. 2).
    """
    return F_DUBINS @ x + input_matrix(float(x[2]), dt) @ u


def step(x: np.ndarray, u: np.ndarray, dt: float, Q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One true step of eq. (1) with process noise drawn from ``rng``."""
    return drift(x, u, dt) + gaussian(rng, Q)


def position3d(x: np.ndarray, altitude: float = 0.0) -> np.ndarray:
    """The target's position in 3D: (x, y) from the state, z fixed at ``altitude``."""
    return np.array([x[0], x[1], altitude])
