"""Kalman filtering for one tracker, in covariance and information form (Section III.A).

Pure functions over numpy arrays; every one returns new arrays and mutates nothing.
"""

from __future__ import annotations

import numpy as np


def predict(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray,
            Bu: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Prediction step.

    eq. (2): x_{k|k-1} = F x_{k-1} + G u_{k-1}   (``Bu`` is G u, computed by the caller)
    eq. (3): P_{k|k-1} = F P_{k-1} F^T + Q
    """
    x_pred = F @ x if Bu is None else F @ x + Bu
    P_pred = F @ P @ F.T + Q
    return x_pred, 0.5 * (P_pred + P_pred.T)


def extended_predict(f_x: np.ndarray, P: np.ndarray, J: np.ndarray,
                     Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Extended Kalman prediction: the mean ``f_x`` = f(x) is computed by the caller.

    P_{k|k-1} = J P_{k-1} J^T + Q, J = df/dx at the estimate x_{k-1}.
    """
    P_pred = J @ P @ J.T + Q
    return np.array(f_x, dtype=float), 0.5 * (P_pred + P_pred.T)


def update(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray,
           R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local measurement update.

    eq. (4): K = P H^T (H P H^T + R)^-1
    eq. (5): x_{k,0} = x + K (z - H x)
    eq. (6): P_{k,0} = P - K H P, computed in Joseph form (I-KH) P (I-KH)^T + K R K^T, which is
    algebraically equal for the optimal gain and stays symmetric positive definite in floating
    point.
    """
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T  # P H^T S^-1, using S symmetric
    x_new = x + K @ (z - H @ x)
    IKH = np.eye(len(x)) - K @ H
    P_new = IKH @ P @ IKH.T + K @ R @ K.T
    return x_new, 0.5 * (P_new + P_new.T)


def to_information(x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Omega = P^-1, q = P^-1 x (the consensus variables before round 0)."""
    omega = np.linalg.inv(P)
    omega = 0.5 * (omega + omega.T)
    return omega, omega @ x


def from_information(omega: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x = Omega^-1 q, P = Omega^-1 (after the L-th consensus round)."""
    P = np.linalg.inv(omega)
    P = 0.5 * (P + P.T)
    return P @ q, P


def information_update(omega: np.ndarray, q: np.ndarray, z: np.ndarray, H: np.ndarray,
                       R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same update in information form: Omega + H^T R^-1 H, q + H^T R^-1 z."""
    HtRinv = np.linalg.solve(R, H).T
    return omega + HtRinv @ H, q + HtRinv @ z


def nees(x_est: np.ndarray, P: np.ndarray, x_true: np.ndarray) -> float:
    """Normalized estimation error squared e^T P^-1 e."""
    e = x_true - x_est
    return float(e @ np.linalg.solve(P, e))
