"""Missing measurements (NaN): every estimator skips exactly the missing components.

The reference is the same problem with those rows and columns removed: per sample, a model that
has only the observed outputs (rows of C and D, rows and columns of R, columns of S).
"""

import cvxpy as cp
import numpy as np
import pytest
from systems import random_model, record, solve_tight

import xhat


def _reduced(model, observed):
    o = np.flatnonzero(observed)
    return xhat.LinearModel(model.A, model.B if model.m else None, model.C[o],
                            model.D[o] if model.m else None, Q=model.Q,
                            R=model.R[np.ix_(o, o)], S=model.S[:, o])


def _chained_filter(model, y, u, x0, P0):
    """One sample at a time, each with the model of its observed outputs."""
    x, P, loglik, means = x0, P0, 0.0, [x0]
    for k in range(len(y)):
        obs = ~np.isnan(y[k])
        uk = u[k:k + 1] if u is not None else None
        if not obs.any():
            # nothing observed: a pure prediction
            x = model.A @ x + (model.B @ u[k] if u is not None else 0.0)
            P = model.A @ P @ model.A.T + model.Q
        else:
            r = xhat.kalman_filter(_reduced(model, obs), y[k:k + 1, obs], uk, x0=x, P0=P)
            x, P = r.predicted_means[-1], r.predicted_covariances[-1]
            loglik += r.log_likelihood
        means.append(x)
    return np.array(means), P, loglik


@pytest.mark.parametrize(("n", "p", "m"), [(2, 2, 1), (3, 3, 2), (4, 2, 0)])
def test_filter_skips_exactly_the_missing_components(n, p, m):
    rng = np.random.default_rng(n + p)
    model = random_model(rng, n, p, m, radius=1.05)
    _, y, u = record(model, 40, seed=4, missing=0.3)
    y[7] = np.nan  # a sample with nothing observed
    x0, P0 = rng.standard_normal(n), np.eye(n)
    r = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    means, P_last, loglik = _chained_filter(model, y, u, x0, P0)
    np.testing.assert_allclose(r.predicted_means, means, atol=1e-10)
    np.testing.assert_allclose(r.predicted_covariances[-1], P_last, atol=1e-10)
    assert r.log_likelihood == pytest.approx(loglik, rel=1e-10)
    assert np.all(r.gains[np.isnan(y)[:, None, :].repeat(n, axis=1)] == 0.0)
    assert np.array_equal(np.isnan(r.innovations), np.isnan(y))


def test_batch_with_missing_equals_the_problem_without_those_residuals():
    rng = np.random.default_rng(3)
    model = random_model(rng, 2, 2, 1)
    _, y, u = record(model, 25, seed=1, missing=0.3)
    x0, P0 = np.zeros(2), np.eye(2)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    X = cp.Variable((26, 2))
    cost = cp.quad_form(X[0] - x0, np.linalg.inv(P0))
    for k in range(25):
        o = np.flatnonzero(~np.isnan(y[k]))
        w = X[k + 1] - model.A @ X[k] - model.B @ u[k]
        v = y[k, o] - model.C[o] @ X[k] - model.D[o] @ u[k]
        joint = np.block([[model.Q, model.S[:, o]], [model.S[:, o].T, model.R[np.ix_(o, o)]]])
        z = cp.hstack([w, v])
        cost += cp.quad_form(z, np.linalg.inv(joint))
    prob = cp.Problem(cp.Minimize(cost))
    solve_tight(prob)
    np.testing.assert_allclose(b.means, X.value, atol=1e-6)
    assert b.cost == pytest.approx(prob.value, rel=1e-7)


def test_smoother_and_mhe_with_missing_agree_with_the_filter_at_the_end():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(60), 10.0, seed=5)
    y = data.y.copy()
    y[[3, 4, 5, 30]] = np.nan
    kf = xhat.kalman_filter(model, y, data.u, x0=10.0, P0=0.2)
    s = xhat.rts_smoother(model, y, data.u, x0=10.0, P0=0.2)
    mhe = xhat.MovingHorizonEstimator(model, 10, x0=10.0, P0=0.2).run(y, data.u)
    np.testing.assert_allclose(s.means[-1], kf.predicted_means[-1], atol=1e-10)
    np.testing.assert_allclose(mhe.means, kf.predicted_means, atol=1e-9)
    # a missing sample leaves the smoothed variance above the complete record's
    full = xhat.rts_smoother(model, data.y, data.u, x0=10.0, P0=0.2)
    assert s.covariances[4, 0, 0] > full.covariances[4, 0, 0]
    np.testing.assert_allclose(s.covariances[45:55], full.covariances[45:55], rtol=1e-3)


@pytest.mark.parametrize("bad", ["inf_y", "nan_u", "inf_u"])
def test_infinite_measurements_and_missing_inputs_name_the_sample(bad):
    model = xhat.tank()
    y, u = np.ones(10), np.ones(10)
    if bad == "inf_y":
        y[6] = np.inf
    elif bad == "nan_u":
        u[6] = np.nan
    else:
        u[6] = -np.inf
    name = "y" if bad == "inf_y" else "u"
    calls = [
        lambda: xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2),
        lambda: xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, method="square_root"),
        lambda: xhat.steady_state_filter(model, y, u, x0=10.0),
        lambda: xhat.rts_smoother(model, y, u, x0=10.0, P0=0.2),
        lambda: xhat.batch_estimate(model, y, u, x0=10.0, P0=0.2),
        lambda: xhat.MovingHorizonEstimator(model, 3, x0=10.0, P0=0.2).run(y, u),
    ]
    for call in calls:
        with pytest.raises(xhat.DataError, match=rf"^{name}\b.*sample 6"):
            call()


def test_a_record_with_nothing_observed_is_pure_prediction():
    model = xhat.tank()
    y = np.full(20, np.nan)
    u = np.ones(20)
    b = xhat.batch_estimate(model, y, u, x0=10.0, P0=0.2)
    s = xhat.rts_smoother(model, y, u, x0=10.0, P0=0.2)
    k = xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2)
    prediction = 10.0 * model.A[0, 0] ** np.arange(21) + model.B[0, 0] * np.concatenate(
        [[0.0], np.cumsum(model.A[0, 0] ** np.arange(20))[:]])
    np.testing.assert_allclose(k.predicted_means[:, 0], prediction, rtol=1e-12)
    np.testing.assert_allclose(b.means, s.means, atol=1e-10)
    np.testing.assert_allclose(s.means, k.predicted_means, atol=1e-10)
    assert k.log_likelihood == 0.0
