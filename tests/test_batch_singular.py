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


def _constrained_in_noise_space(model, G, Qw, y, u, x0, P0, x_min):
    """The constrained problem over (x[0], e) in the noise's own space, by cvxpy and Clarabel:
    an independent route (dense, condensed) to the same optimum."""
    import cvxpy as cp

    n, q = G.shape
    N = len(y)
    x = [cp.Variable(n)]
    e = cp.Variable((N, q))
    for k in range(N):
        x.append(model.A @ x[-1] + model.B @ u[k] + G @ e[k])
    Rinv = np.linalg.inv(model.R)
    terms = [cp.quad_form(x[0] - x0, np.linalg.inv(P0)),
             cp.sum([cp.quad_form(e[k], np.linalg.inv(Qw)) for k in range(N)])]
    terms += [cp.quad_form(y[k] - model.C @ x[k] - model.D @ u[k], Rinv) for k in range(N)]
    cons = [xk >= x_min for xk in x]
    cp.Problem(cp.Minimize(cp.sum(terms)), cons).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                                       tol_gap_rel=1e-12, tol_feas=1e-12)
    return np.array([xk.value for xk in x])


def test_constrained_singular_Q_optimizes_over_the_noise_in_its_own_space():
    rng = np.random.default_rng(6)
    model, G, Qw = _model(rng)
    N = 12
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(3), seed=7).y
    x0, P0 = np.zeros(3), np.eye(3)
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    # a bound far from the estimate changes nothing: the smoother's answer, exactly
    loose = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                                constraints=xhat.Constraints(x_min=-1e3 * np.abs(s.means).max()))
    assert loose.status == "solved"
    np.testing.assert_allclose(loose.means, s.means, rtol=1e-11, atol=1e-11)
    # a binding one: the optimum over (x[0], e), met exactly at the active bounds
    x_min = np.quantile(s.means, 0.4)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                            constraints=xhat.Constraints(x_min=x_min))
    assert b.status == "solved" and np.any(s.means < x_min)
    assert b.means.min() >= x_min and np.any(b.means == x_min)
    want = _constrained_in_noise_space(model, G, Qw, y, u, x0, P0, x_min)
    np.testing.assert_allclose(b.means, want, atol=1e-6 * np.abs(want).max())
    # the noise of the estimate stays in the range of G: the dynamics hold exactly
    resid = b.process_noise - b.process_noise @ G @ np.linalg.pinv(G)
    assert np.max(np.abs(resid)) <= 1e-12 * np.max(np.abs(b.process_noise))
    # and the cvxpy problem of the same model says the same
    import cvxpy as cp

    prob, X = xhat.batch_problem(model, y, u, x0=x0, P0=P0)
    cp.Problem(prob.objective, [*prob.constraints, X >= x_min]).solve(solver="CLARABEL")
    np.testing.assert_allclose(X.value, b.means[:], atol=1e-5 * np.abs(want).max())


def test_a_model_with_noise_inputs_G_is_the_same_model():
    rng = np.random.default_rng(8)
    model, G, Qw = _model(rng, n=4, q=2, p=2)
    with_g = xhat.LinearModel(model.A, model.B, model.C, model.D, Q=Qw, R=model.R, G=G)
    np.testing.assert_allclose(with_g.Qx, model.Q, rtol=1e-15)
    N = 20
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(4), seed=9).y
    y[3, 0] = y[11] = np.nan
    x0, P0 = np.zeros(4), np.eye(4)
    c = xhat.Constraints(x_max=np.nanquantile(np.abs(y), 0.5))
    got = []
    for cons in (None, c):
        one = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=cons)
        two = xhat.batch_estimate(with_g, y, u, x0=x0, P0=P0, constraints=cons)
        np.testing.assert_allclose(two.means, one.means, rtol=1e-10, atol=1e-10)
        got.append(two.means)
    assert got[0].max() > c.x_max.max() and got[1].max() <= c.x_max.max()
    k1 = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    k2 = xhat.kalman_filter(with_g, y, u, x0=x0, P0=P0)
    np.testing.assert_array_equal(k2.predicted_means, k1.predicted_means)


def test_constrained_singular_noise_with_gaps_and_cross_covariance():
    rng = np.random.default_rng(10)
    model, _, _ = _model(rng, n=4, q=2, p=2, cross=True)
    N = 25
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(4), seed=11).y
    y[4, 1] = y[9] = y[17, 0] = np.nan
    x0, P0 = np.zeros(4), np.eye(4)
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    loose = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                                constraints=xhat.Constraints(x_min=-1e3 * np.abs(s.means).max()))
    np.testing.assert_allclose(loose.means, s.means, rtol=1e-10, atol=1e-10)
    tight = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                                constraints=xhat.Constraints(x_min=np.quantile(s.means, 0.3)))
    assert tight.status == "solved" and tight.means.min() >= np.quantile(s.means, 0.3)
    # the joint noise [w; v] of every step stays in the range of its covariance
    joint = np.block([[model.Qx, model.Sxy], [model.Sxy.T, model.Ry]])
    lam, V = np.linalg.eigh(joint)
    null = V[:, lam < 1e-10 * lam[-1]]
    assert null.shape[1] == 2
    z = np.hstack([tight.process_noise, tight.measurement_noise])
    full = ~np.isnan(z).any(axis=1)
    assert np.max(np.abs(z[full] @ null)) <= 1e-10 * np.max(np.abs(z[full]))


def test_a_definite_Q_is_unchanged():
    tank = xhat.tank()
    b = xhat.batch_estimate(tank, np.full(6, 2.0), np.ones(6), x0=10.0, P0=0.2)
    s = rts_smoother(tank, np.full(6, 2.0), np.ones(6), x0=10.0, P0=0.2)
    np.testing.assert_allclose(b.means, s.means, rtol=1e-10)
