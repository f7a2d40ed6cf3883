import numpy as np
import pytest
from systems import random_model, record

import xhat
from xhat.smoother import rts_smoother


def _dense_smoother(model, y, u, x0, P0):
    """E[x_k | all y] by conditioning the joint Gaussian of (x_0..x_N, y_0..y_{N-1})."""
    n, p = model.n, model.p
    N = y.shape[0]
    u = np.zeros((N, model.m)) if u is None else u
    # z = (x0, w_0, v_0, ..., w_{N-1}, v_{N-1}); x_k and y_k are linear in z plus input terms
    dim = n + N * (n + p)
    cov_z = np.zeros((dim, dim))
    cov_z[:n, :n] = P0
    joint = np.block([[model.Q, model.S], [model.S.T, model.R]])
    for k in range(N):
        i = n + k * (n + p)
        cov_z[i:i + n + p, i:i + n + p] = joint
    Tx = np.zeros((N + 1, n, dim))
    mx = np.zeros((N + 1, n))
    Tx[0, :, :n] = np.eye(n)
    mx[0] = x0
    Ty = np.zeros((N, p, dim))
    my = np.zeros((N, p))
    for k in range(N):
        i = n + k * (n + p)
        Ty[k] = model.C @ Tx[k]
        Ty[k][:, i + n:i + n + p] += np.eye(p)
        my[k] = model.C @ mx[k] + model.D @ u[k]
        Tx[k + 1] = model.A @ Tx[k]
        Tx[k + 1][:, i:i + n] += np.eye(n)
        mx[k + 1] = model.A @ mx[k] + model.B @ u[k]
    obs = ~np.isnan(y.reshape(-1))
    Tyo = Ty.reshape(N * p, dim)[obs]
    Syy = Tyo @ cov_z @ Tyo.T
    innov = (y.reshape(-1) - my.reshape(-1))[obs]
    means = np.empty((N + 1, n))
    covs = np.empty((N + 1, n, n))
    for k in range(N + 1):
        Sxy = Tx[k] @ cov_z @ Tyo.T
        gain = np.linalg.solve(Syy, Sxy.T).T
        means[k] = mx[k] + gain @ innov
        covs[k] = Tx[k] @ cov_z @ Tx[k].T - gain @ Sxy.T
    return means, covs


@pytest.mark.parametrize(("n", "p", "m", "missing"), [(1, 1, 1, 0.0), (3, 2, 2, 0.0),
                                                     (4, 3, 1, 0.25), (2, 1, 0, 0.3)])
def test_smoother_equals_dense_posterior_with_inputs_feedthrough_and_cross(n, p, m, missing):
    rng = np.random.default_rng(100 + n)
    model = random_model(rng, n, p, m, radius=1.1)
    _, y, u = record(model, 12, seed=5, missing=missing)
    x0, P0 = rng.standard_normal(n), np.eye(n) * 0.5
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    means, covs = _dense_smoother(model, y, u, x0, P0)
    np.testing.assert_allclose(s.means, means, atol=1e-9 * max(1, np.abs(means).max()))
    np.testing.assert_allclose(s.covariances, covs, atol=1e-9 * max(1, np.abs(covs).max()))


def test_smoother_uses_the_inputs():
    # filterpy's smoother drops B u; with a strong input that would be far off
    model = xhat.tank()
    data = xhat.simulate(model, 5 * np.ones(30), 10.0, seed=2)
    s = rts_smoother(model, data.y, data.u, x0=10.0, P0=0.2)
    means, _ = _dense_smoother(model, data.y, data.u, np.array([10.0]), np.array([[0.2]]))
    np.testing.assert_allclose(s.means, means, rtol=1e-10)
    lo, hi = s.interval(0.95)
    assert np.all(lo <= s.means) and np.all(s.means <= hi)


def test_bad_input():
    model = xhat.tank()
    with pytest.raises(xhat.XhatError, match="u"):
        rts_smoother(model, np.ones(5), None, x0=10.0, P0=0.2)
    with pytest.raises(xhat.XhatError, match="P0"):
        rts_smoother(model, np.ones(5), np.ones(5), x0=10.0, P0=[[1.0, 0.0]])
    # no noise and a known start: P(k+1|k) = 0 is singular, and the state is known exactly
    known = xhat.tank(Q=0.0)
    s = rts_smoother(known, np.ones(5), np.ones(5), x0=10.0, P0=0.0)
    x = [10.0]
    for _ in range(5):
        x.append(float(known.A[0, 0]) * x[-1] + float(known.B[0, 0]))
    np.testing.assert_allclose(s.means[:, 0], x, rtol=1e-15)
    assert not s.covariances.any()
