"""The centralized Kalman filter: one filter that fuses every tracker's measurement at once.

It is the physical limit of estimation for the team and the reference the distributed filter
is measured against. Prediction is the same as a tracker's (eqs. 2-3, G evaluated at its own
heading estimate, the covariance under the scenario's ``target.model``); the update adds every
measurement's information (information filter form):
Omega = P_pred^-1 + sum_i H_i^T R_i^-1 H_i,   q = P_pred^-1 x_pred + sum_i H_i^T R_i^-1 z_i.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from common.maths import dynamics, kalman


class CentralizedFilter:
    def __init__(self, x0: np.ndarray, P0: np.ndarray, Q: np.ndarray, u: np.ndarray, dt: float,
                 model: str = dynamics.PAPER):
        if model not in dynamics.MODELS:
            raise ValueError(f"unknown prediction model {model!r}; use one of {', '.join(dynamics.MODELS)}")
        self.model = model
        self.x = np.array(x0, dtype=float)
        self.P = np.array(P0, dtype=float)
        self.Q = np.asarray(Q, float)
        self.u = np.asarray(u, float)
        self.dt = dt

    def step(self, measurements: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        """Predict one epoch, then fuse ``(z, H, R)`` of every tracker that sensed the target."""
        x, P = dynamics.predict(self.x, self.P, self.u, self.dt, self.Q, self.model)
        omega, q = kalman.to_information(x, P)
        for z, H, R in measurements:
            omega, q = kalman.information_update(omega, q, z, H, R)
        self.x, self.P = kalman.from_information(omega, q)
        return self.x, self.P
