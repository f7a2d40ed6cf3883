"""MHE is scale-free: a state's arrival covariance converges on its own scale, and estimates
of a model in other units are the same estimates in those units."""

import numpy as np
import pytest

import xhat


def test_a_small_variance_state_is_not_frozen_by_a_large_one():
    """Two decoupled states, variances 1e4 and 1e-6 apart by ten orders: the MHE with the
    Kalman arrival cost is the Kalman filter of each state on its own."""
    N = 4000
    A, C = np.diag([0.5, 0.995]), np.eye(2)
    Q, R = np.diag([1e4, 1e-6]), np.diag([1e4, 1.0])
    model = xhat.LinearModel(A, None, C, Q=Q, R=R)
    x0, P0 = np.array([0.0, 1.0]), np.diag([1e4, 1e-2])
    y = xhat.simulate(model, N, x0, seed=3).y
    r = xhat.MovingHorizonEstimator(model, 5, x0=x0, P0=P0).run(y)
    for i in range(2):
        alone = xhat.LinearModel(A[i, i], None, 1.0, Q=Q[i, i], R=R[i, i])
        kf = xhat.kalman_filter(alone, y[:, i], x0=x0[i], P0=P0[i, i])
        scale = np.abs(kf.predicted_means).max()
        np.testing.assert_allclose(r.means[:, i] / scale, kf.predicted_means[:, 0] / scale,
                                   rtol=0, atol=1e-9)


def _model():
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    B = np.array([[1.0], [0.5]])
    C = np.array([[1.0, 0.5]])
    Q = np.array([[0.05, 0.01], [0.01, 0.02]])
    S = np.array([[0.01], [0.0]])
    return xhat.LinearModel(A, B, C, Q=Q, R=0.2, S=S)


def _rescaled(model, T):
    """The same system in the states ``x' = T x``."""
    Td, Ti = np.diag(T), np.diag(1.0 / T)
    return xhat.LinearModel(Td @ model.A @ Ti, Td @ model.B, model.C @ Ti, model.D,
                            Q=Td @ model.Q @ Td, R=model.R, S=Td @ model.S)


CASES = {
    "none": (lambda T: None),
    "box": (lambda T: xhat.Constraints(x_min=T * [0.0, -0.5], x_max=T * np.array([np.inf, 1.5]))),
    "box and w": (lambda T: xhat.Constraints(x_min=T * [0.0, -0.5], w_min=-0.3 * T,
                                             w_max=0.3 * T)),
    "v and G": (lambda T: xhat.Constraints(v_min=-0.8, v_max=0.8, G=[[1.0 / T[0], 1.0 / T[1]]],
                                           h=[1.2])),
}


@pytest.mark.parametrize("T", [[1e-6, 1e6], [1e6, 1e-6], [1e-3, 1e-5]], ids=str)
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("arrival", ["kalman", "fixed"])
def test_estimates_in_other_units_are_the_same_estimates(T, case, arrival):
    T = np.array(T)
    model = _model()
    u = np.where(np.arange(120) < 30, 0.3, -0.4)[:, None]
    x0, P0 = np.array([2.0, 1.0]), np.array([[1.0, 0.2], [0.2, 0.5]])
    y = xhat.simulate(model, u, x0, seed=7).y
    one = np.ones(2)
    r = xhat.MovingHorizonEstimator(model, 8, x0=x0, P0=P0, arrival=arrival,
                                    constraints=CASES[case](one)).run(y, u)
    r_T = xhat.MovingHorizonEstimator(_rescaled(model, T), 8, x0=T * x0,
                                      P0=np.diag(T) @ P0 @ np.diag(T), arrival=arrival,
                                      constraints=CASES[case](T)).run(y, u)
    if case != "none":
        assert r.active.sum() > 10  # the constraints matter
    np.testing.assert_array_equal(r_T.active, r.active)
    scale = np.abs(r.means).max(axis=0)
    np.testing.assert_allclose((r_T.means / T) / scale, r.means / scale, rtol=0, atol=1e-9)
