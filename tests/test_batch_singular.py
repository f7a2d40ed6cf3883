"""Full information with singular state noise (noise entering through G): the RTS estimate."""

import numpy as np
import pytest

import xhat
from xhat.smoother import rts_smoother


def _model(rng, n=3, q=1, p=2, m=1, cross=False):
    A = rng.standard_normal((n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    G = rng.standard_normal((n, q))
    Qw = np.eye(q) * 0.5
    R = np.eye(p) * 0.3
    S = G @ rng.standard_normal((q, p)) * 0.1 if cross else None
    model = xhat.LinearModel(A, rng.standard_normal((n, m)), rng.standard_normal((p, n)),
                             rng.standard_normal((p, m)), Q=G @ Qw @ G.T, R=R, S=S)
    return model, G, Qw


def _dense_in_noise_space(model, G, Qw, y, u, x0, P0):
    """min |x[0] - x0|^2_{P0^-1} + sum |e_k|^2_{Qw^-1} + |v_k|^2_{R^-1} over (x[0], e) with
    x[k+1] = A x[k] + B u[k] + G e[k]: a dense least-squares problem in the noise's own space."""
    n, q = G.shape
    N = len(y)
    nv = n + N * q
    # x[k] = Phi[k] z + c[k], z = (x[0], e_0..e_{N-1})
    Phi = [np.hstack([np.eye(n), np.zeros((n, N * q))])]
    c = [np.zeros(n)]
    for k in range(N):
        step = model.A @ Phi[-1]
        step[:, n + k * q:n + (k + 1) * q] += G
        Phi.append(step)
        c.append(model.A @ c[-1] + model.B @ u[k])
    Lp = np.linalg.cholesky(np.linalg.inv(P0)).T
    Lq = np.linalg.cholesky(np.linalg.inv(Qw)).T
    Lr = np.linalg.cholesky(np.linalg.inv(model.R)).T
    rows, rhs = [Lp @ Phi[0]], [Lp @ x0]
    for k in range(N):
        sel = np.zeros((q, nv))
        sel[:, n + k * q:n + (k + 1) * q] = np.eye(q)
        rows.append(Lq @ sel)
        rhs.append(np.zeros(q))
        rows.append(Lr @ model.C @ Phi[k])
        rhs.append(Lr @ (y[k] - model.C @ c[k] - model.D @ u[k]))
    M, b = np.vstack(rows), np.concatenate(rhs)
    z = np.linalg.lstsq(M, b, rcond=None)[0]
    X = np.array([Phi[k] @ z + c[k] for k in range(N + 1)])
    return X, float(np.sum((M @ z - b) ** 2))


def test_singular_Q_gives_the_smoother_and_the_optimum_over_the_noise():
    rng = np.random.default_rng(0)
    model, G, Qw = _model(rng)
    assert np.linalg.matrix_rank(model.Q) == 1
    N = 12
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(3), seed=1).y
    x0, P0 = rng.standard_normal(3), np.eye(3) * 0.7
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    np.testing.assert_allclose(b.means, s.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.covariances, s.covariances, rtol=1e-12, atol=1e-12)
    X, J = _dense_in_noise_space(model, G, Qw, y, u, x0, P0)
    scale = np.max(np.abs(X))
    np.testing.assert_allclose(b.means, X, atol=1e-9 * scale)
    assert b.cost == pytest.approx(J, rel=1e-8)
    # the noise of the estimate lies in the range of G
    resid = b.process_noise - b.process_noise @ G @ np.linalg.pinv(G)
    assert np.max(np.abs(resid)) <= 1e-9 * np.max(np.abs(b.process_noise))
    assert b.status == "solved"


def test_singular_Q_with_gaps_cross_covariance_and_series():
    rng = np.random.default_rng(2)
    model, _, _ = _model(rng, n=4, q=2, p=2, cross=True)
    N = 15
    u = rng.standard_normal((N, 1))
    y = np.stack([xhat.simulate(model, u, np.zeros(4), seed=s).y for s in (3, 4, 5)])
    y[0, 4, 1] = y[1, 7, 0] = y[2, 2] = np.nan
    x0, P0 = np.zeros(4), np.eye(4)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    assert b.means.shape == (3, N + 1, 4) and b.cost.shape == (3,)
    np.testing.assert_allclose(b.means, s.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.covariances, s.covariances, rtol=1e-12, atol=1e-12)
    assert np.isnan(b.measurement_noise[2, 2]).all()
    # one series alone gives the same estimate and cost as in the batch
    one = xhat.batch_estimate(model, y[1], u, x0=x0, P0=P0)
    np.testing.assert_allclose(one.means, b.means[1], rtol=1e-12, atol=1e-12)
    assert one.cost == pytest.approx(float(b.cost[1]), rel=1e-12)


def test_a_definite_Q_is_unchanged_and_constraints_still_need_it():
    rng = np.random.default_rng(6)
    model, _, _ = _model(rng)
    y = xhat.simulate(model, np.zeros((5, 1)), np.zeros(3), seed=7).y
    with pytest.raises(xhat.ShapeError, match="Q: constrained full-information and moving-horizon"):
        xhat.batch_estimate(model, y, np.zeros((5, 1)), x0=np.zeros(3), P0=np.eye(3),
                            constraints=xhat.Constraints(x_min=-100.0))
    tank = xhat.tank()
    b = xhat.batch_estimate(tank, np.full(6, 2.0), np.ones(6), x0=10.0, P0=0.2)
    s = rts_smoother(tank, np.full(6, 2.0), np.ones(6), x0=10.0, P0=0.2)
    np.testing.assert_allclose(b.means, s.means, rtol=1e-10)
