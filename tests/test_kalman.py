"""The filter core against independent oracles: a textbook Kalman filter, the batch update."""

import numpy as np
import pytest
from scipy.linalg import block_diag

from common.maths import dynamics, kalman
from common.maths.centralized import CentralizedFilter
from tests.conftest import random_spd


def textbook_update(x, P, z, H, R):
    """The plain textbook form: K = P H^T inv(S), x + K(z - Hx), (I - K H) P."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ (z - H @ x), (np.eye(len(x)) - K @ H) @ P


@pytest.mark.parametrize("s,m", [(4, 4), (4, 2), (3, 1), (6, 3)])
def test_local_update_equals_textbook_kalman(rng, s, m):
    for _ in range(20):
        x = rng.normal(size=s)
        P = random_spd(rng, s)
        H = rng.normal(size=(m, s))
        R = random_spd(rng, m, 0.3)
        z = rng.normal(size=m)
        x1, P1 = kalman.update(x, P, z, H, R)
        x2, P2 = textbook_update(x, P, z, H, R)
        np.testing.assert_allclose(x1, x2, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(P1, P2, rtol=1e-8, atol=1e-10)
        assert np.allclose(P1, P1.T) and np.min(np.linalg.eigvalsh(P1)) > 0


def test_prediction_matches_equations(rng):
    x = np.array([1.0, 2.0, 0.3, 1.5])
    P = random_spd(rng, 4)
    Q = np.diag([0.1, 0.2, 0.01, 0.05])
    u = np.array([2.0, 0.2])
    Bu = dynamics.input_matrix(x[2], 0.1) @ u
    xp, Pp = kalman.predict(x, P, dynamics.F_DUBINS, Q, Bu)
    # closed form of the Dubins step
    np.testing.assert_allclose(xp, [1 + np.cos(0.3) * 0.2, 2 + np.sin(0.3) * 0.2, 0.3 + 0.02, 2.0])
    F = dynamics.F_DUBINS
    np.testing.assert_allclose(Pp, F @ P @ F.T + Q)


def test_information_form_matches_covariance_form(rng):
    for _ in range(10):
        x = rng.normal(size=4)
        P = random_spd(rng, 4)
        H = rng.normal(size=(2, 4))
        R = random_spd(rng, 2, 0.5)
        z = rng.normal(size=2)
        om, q = kalman.to_information(x, P)
        om, q = kalman.information_update(om, q, z, H, R)
        x_info, P_info = kalman.from_information(om, q)
        x_cov, P_cov = kalman.update(x, P, z, H, R)
        np.testing.assert_allclose(x_info, x_cov, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(P_info, P_cov, rtol=1e-8, atol=1e-10)


def test_centralized_equals_batch_information_filter(rng):
    """Fusing n measurements in information form == one Kalman update with the stacked measurement."""
    Q = np.diag([1e-3, 1e-3, 1e-4, 1e-3])
    u = np.array([2.0, 0.2])
    x0 = np.array([10.0, 0.0, np.pi / 2, 2.0])
    P0 = np.diag([4.0, 4.0, 0.5, 1.0])
    cf = CentralizedFilter(x0, P0, Q, u, 0.1)
    x_ref, P_ref = x0.copy(), P0.copy()
    for _k in range(30):
        n_sensed = int(rng.integers(0, 5))
        meas = []
        for _ in range(n_sensed):
            H = rng.normal(size=(3, 4)) if rng.random() < 0.5 else np.eye(4)
            meas.append((rng.normal(size=H.shape[0]) + 5, H, random_spd(rng, H.shape[0], 0.2)))
        x_c, P_c = cf.step(meas)
        # oracle: predict, then one textbook update with everything stacked
        Bu = dynamics.input_matrix(x_ref[2], 0.1) @ u
        x_ref = dynamics.F_DUBINS @ x_ref + Bu
        P_ref = dynamics.F_DUBINS @ P_ref @ dynamics.F_DUBINS.T + Q
        if meas:
            z = np.concatenate([m[0] for m in meas])
            H = np.vstack([m[1] for m in meas])
            R = block_diag(*[m[2] for m in meas])
            x_ref, P_ref = textbook_update(x_ref, P_ref, z, H, R)
        np.testing.assert_allclose(x_c, x_ref, rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(P_c, P_ref, rtol=1e-7, atol=1e-10)


def test_nees_closed_form():
    P = np.diag([4.0, 1.0])
    assert kalman.nees(np.zeros(2), P, np.array([2.0, 1.0])) == pytest.approx(2.0)
