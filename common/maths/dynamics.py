"""Target dynamics: the linearized Dubins car of Section VI, and a tracker's prediction of it.

State x = [x, y, theta, v], input u = [v_tilde, theta_tilde] held constant (a circle of radius
v_tilde / theta_tilde). Eq. (1): x_{k+1} = F x_k + G(theta_k) u_k + w_k, w_k ~ N(0, Q).

Prediction models (``target.model``, issue 19)
----------------------------------------------
Every filter (each tracker and the centralized reference) predicts its mean with the Dubins step
itself at its own estimate, x_{k|k-1} = f(x_{k-1}) = F x_{k-1} + G(theta_{k-1}) u (eq. 2). The
two models differ only in the covariance's transition (eq. 3, P_{k|k-1} = F' P F'^T + Q):

``paper`` (the default)
    F' = F = diag(1, 1, 1, 0), the paper's linearization. It drops d(G(theta) u)/d theta, so
    heading uncertainty never widens the position covariance: a target that nobody senses is
    tracked overconfidently (BENCHMARKS.md, "Issue 19: EKF model").
``ekf``
    F' = df/dx at the filter's own estimate (:func:`jacobian`): the extended Kalman filter of the
    same step, which adds d x / d theta = -v_tilde dt sin(theta) and d y / d theta =
    v_tilde dt cos(theta).

The MISDP's one-step model is the same in either case: ACCG and TCCG optimize
Omega_i(1) = sum_j A_ij Omega_j(0) over the information Omega_j(0) the trackers reported at the
event's epoch, taken as given constants. The prediction model enters only through those
Omega_j(0) (with ``ekf`` they come from a state-dependent F', linearized at each tracker's own
estimate); neither model's prediction of later epochs is part of the optimization.
"""

from __future__ import annotations

import numpy as np

from common.maths import kalman
from common.maths.randomness import gaussian

STATE_DIM = 4

PAPER = "paper"
EKF = "ekf"
MODELS = (PAPER, EKF)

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


def jacobian(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """d drift(x, u, dt) / d x at ``x``, shape (4, 4): F plus the heading column of G(theta) u.

    d/d theta [v_tilde dt cos(theta), v_tilde dt sin(theta), theta_tilde dt, v_tilde]
    = [-v_tilde dt sin(theta), v_tilde dt cos(theta), 0, 0].
    """
    theta = float(x[2])
    J = F_DUBINS.copy()
    J[0, 2] = -np.sin(theta) * dt * float(u[0])
    J[1, 2] = np.cos(theta) * dt * float(u[0])
    return J


def predict(x: np.ndarray, P: np.ndarray, u: np.ndarray, dt: float, Q: np.ndarray,
            model: str = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """A filter's prediction (eqs. 2-3) under ``model`` ("paper" or "ekf"); returns (x, P).

    The mean is the Dubins step at the estimate under either model (G at the estimated heading);
    the covariance uses F (``paper``) or the Jacobian of the step at ``x`` (``ekf``).
    """
    # eq. (2): G evaluated at this filter's own heading estimate
    Bu = input_matrix(float(x[2]), dt) @ u
    if model == PAPER:
        return kalman.predict(x, P, F_DUBINS, Q, Bu)
    if model != EKF:
        raise ValueError(f"unknown prediction model {model!r}; use one of {', '.join(MODELS)}")
    # extended Kalman prediction: x = f(x), P = J P J^T + Q with J = df/dx at the estimate
    return kalman.extended_predict(F_DUBINS @ x + Bu, P, jacobian(x, u, dt), Q)


def step(x: np.ndarray, u: np.ndarray, dt: float, Q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One true step of eq. (1) with process noise drawn from ``rng``."""
    return drift(x, u, dt) + gaussian(rng, Q)


def position3d(x: np.ndarray, altitude: float = 0.0) -> np.ndarray:
    """The target's position in 3D: (x, y) from the state, z fixed at ``altitude``."""
    return np.array([x[0], x[1], altitude])
