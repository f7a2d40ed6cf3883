"""Time-varying models (matrices per step): the filter, smoother, full information, simulate.

Checked against independent routes: a direct per-step numpy recursion of the lab's equations,
and the dense posterior (the Gaussian conditional of the whole trajectory given y, formed as one
joint Gaussian for a short record).
"""

from __future__ import annotations

import numpy as np
import pytest

import xhat
from xhat import diagnostics
from xhat.kalman import psd_factor
from xhat.varying import steps_of

N, n, p, m = 12, 3, 2, 1


def _spd(rng: np.random.Generator, K: int, size: int, floor: float) -> np.ndarray:
    L = rng.standard_normal((K, size, size))
    return L @ L.transpose(0, 2, 1) / size + floor * np.eye(size)


def varying_model(seed: int = 0, *, cross: bool = True, noise_inputs: bool = False,
                  steps: int = N) -> xhat.LinearModel:
    """Every matrix per step, with D and a cross-covariance S (or noise inputs G, H)."""
    rng = np.random.default_rng(seed)
    A = 0.7 * np.eye(n) + 0.25 * rng.standard_normal((steps, n, n))
    B = rng.standard_normal((steps, n, m))
    C = rng.standard_normal((steps, p, n))
    D = rng.standard_normal((steps, p, m))
    J = _spd(rng, steps, n + p, 0.2) * rng.uniform(0.3, 3.0, size=(steps, 1, 1))
    if noise_inputs:
        q = 2
        G = rng.standard_normal((steps, n, q))
        H = 0.3 * rng.standard_normal((steps, p, q))
        return xhat.LinearModel(A, B, C, D, Q=_spd(rng, steps, q, 0.1), R=J[:, n:, n:],
                                G=G, H=H)
    return xhat.LinearModel(A, B, C, D, Q=J[:, :n, :n], R=J[:, n:, n:],
                            S=J[:, :n, n:] if cross else None)


def data_for(model: xhat.LinearModel, seed: int, missing: float = 0.0):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((model.steps, model.m))
    traj = xhat.simulate(model, u, rng.standard_normal(model.n), seed=rng)
    y = traj.y.copy()
    if missing:
        y[rng.random(y.shape) < missing] = np.nan
    return traj, y, u


def at(model: xhat.LinearModel, name: str, k: int) -> np.ndarray:
    X = getattr(model, name)
    return X[k] if X.ndim == 3 else X


def direct_filter(model, y, u, x0, P0):
    """The lab's predictor recursion, written out step by step with numpy (gaps skipped)."""
    x, P = np.asarray(x0, float), np.asarray(P0, float)
    xp, Pp, xf, Pf, gains, ll = [x], [P], [], [], [], 0.0
    for k in range(len(y)):
        A, B, C, D = (at(model, s, k) for s in "ABCD")
        Q, R, S = at(model, "Qx", k), at(model, "Ry", k), at(model, "Sxy", k)
        o = ~np.isnan(y[k])
        Co, Ro, So = C[o], R[np.ix_(o, o)], S[:, o]
        e = y[k, o] - Co @ x - D[o] @ u[k]
        Re = Co @ P @ Co.T + Ro
        M = P @ Co.T @ np.linalg.inv(Re)
        Gk = (A @ P @ Co.T + So) @ np.linalg.inv(Re)
        xf.append(x + M @ e)
        Pf.append(P - M @ Co @ P)
        full = np.zeros((model.n, model.p))
        full[:, o] = Gk
        gains.append(full)
        if o.any():
            ll -= 0.5 * (o.sum() * np.log(2 * np.pi) + np.linalg.slogdet(Re)[1]
                         + e @ np.linalg.solve(Re, e))
        x = A @ x + B @ u[k] + Gk @ e
        P = A @ P @ A.T + Q - Gk @ Re @ Gk.T
        P = 0.5 * (P + P.T)
        xp.append(x)
        Pp.append(P)
    return (np.array(xp), np.array(Pp), np.array(xf), np.array(Pf), np.array(gains), ll)


def dense_posterior(model, y, u, x0, P0, upto=None):
    """Mean and covariance of x[0..K] given the observed y[0..upto-1], as one Gaussian.

    ``z = [x0 - x0bar, (w_0, v_0), ..., (w_{K-1}, v_{K-1})]`` with its block-diagonal
    covariance; the states and outputs are affine in z. ``upto`` (default N) limits the
    measurements conditioned on."""
    K = len(y)
    upto = K if upto is None else upto
    nz = model.n + K * (model.n + model.p)
    Sz = np.zeros((nz, nz))
    Sz[:model.n, :model.n] = P0
    X_map = np.zeros((K + 1, model.n, nz))
    X_mean = np.zeros((K + 1, model.n))
    X_map[0][:, :model.n] = np.eye(model.n)
    X_mean[0] = x0
    Y_map = np.zeros((K, model.p, nz))
    Y_mean = np.zeros((K, model.p))
    for k in range(K):
        A, B, C, D = (at(model, s, k) for s in "ABCD")
        Q, R, S = at(model, "Qx", k), at(model, "Ry", k), at(model, "Sxy", k)
        j = model.n + k * (model.n + model.p)
        Sz[j:j + model.n + model.p, j:j + model.n + model.p] = np.block([[Q, S], [S.T, R]])
        Y_map[k] = C @ X_map[k]
        Y_map[k][:, j + model.n:j + model.n + model.p] += np.eye(model.p)
        Y_mean[k] = C @ X_mean[k] + D @ u[k]
        X_map[k + 1] = A @ X_map[k]
        X_map[k + 1][:, j:j + model.n] += np.eye(model.n)
        X_mean[k + 1] = A @ X_mean[k] + B @ u[k]
    Xm, Ym = X_map.reshape(-1, nz), Y_map[:upto].reshape(-1, nz)
    obs = ~np.isnan(y[:upto].ravel())
    Ym = Ym[obs]
    resid = y[:upto].ravel()[obs] - Y_mean[:upto].ravel()[obs]
    Sxy = Xm @ Sz @ Ym.T
    Syy = Ym @ Sz @ Ym.T
    mean = X_mean.ravel() + Sxy @ np.linalg.solve(Syy, resid)
    cov = Xm @ Sz @ Xm.T - Sxy @ np.linalg.solve(Syy, Sxy.T)
    blocks = np.array([cov[i * model.n:(i + 1) * model.n, i * model.n:(i + 1) * model.n]
                       for i in range(K + 1)])
    return mean.reshape(K + 1, model.n), blocks


X0 = np.array([0.5, -1.0, 2.0])
P0 = np.diag([1.0, 0.5, 2.0])


# --- the model ------------------------------------------------------------------------------

def test_per_step_model_attributes_and_time_invariant_unchanged():
    tv = varying_model()
    assert tv.time_varying and tv.steps == N
    assert tv.A.shape == (N, n, n) and tv.Q.shape == (N, n, n) and tv.Ry.shape == (N, p, p)
    assert (tv.n, tv.m, tv.p, tv.q) == (n, m, p, n)
    mixed = xhat.LinearModel(0.9, 1.9, np.full((4, 1, 1), 0.1), Q=0.1, R=0.1)
    assert mixed.A.shape == (1, 1) and mixed.C.shape == (4, 1, 1) and mixed.steps == 4
    tank = xhat.tank()
    assert not tank.time_varying and tank.steps is None and tank.A.shape == (1, 1)
    assert tank.Qx is tank.Q  # the time-invariant model keeps its own objects


def test_noise_inputs_per_step_give_per_step_covariances():
    tv = varying_model(noise_inputs=True)
    assert tv.has_noise_inputs
    for k in (0, 5, N - 1):
        G, H, Q, R = tv.G[k], tv.H[k], tv.Q[k], tv.R[k]
        np.testing.assert_allclose(tv.Qx[k], G @ Q @ G.T, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(tv.Ry[k], R + H @ Q @ H.T, rtol=1e-13)
        np.testing.assert_allclose(tv.Sxy[k], G @ Q @ H.T, rtol=1e-13, atol=1e-15)


# --- the filter -----------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["standard", "square_root"])
@pytest.mark.parametrize("missing", [0.0, 0.3])
@pytest.mark.parametrize("noise_inputs", [False, True])
def test_filter_equals_direct_recursion(method, missing, noise_inputs):
    model = varying_model(1, noise_inputs=noise_inputs)
    _, y, u = data_for(model, 2, missing)
    r = xhat.kalman_filter(model, y, u, x0=X0, P0=P0, method=method)
    xp, Pp, xf, Pf, gains, ll = direct_filter(model, y, u, X0, P0)
    np.testing.assert_allclose(r.predicted_means, xp, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(r.predicted_covariances, Pp, rtol=1e-10, atol=1e-11)
    np.testing.assert_allclose(r.filtered_means, xf, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(r.filtered_covariances, Pf, rtol=1e-10, atol=1e-11)
    np.testing.assert_allclose(r.gains, gains, rtol=1e-10, atol=1e-11)
    assert r.log_likelihood == pytest.approx(ll, rel=1e-11)


@pytest.mark.parametrize("missing", [0.0, 0.3])
def test_filter_and_smoother_equal_the_dense_posterior(missing):
    model = varying_model(3)
    _, y, u = data_for(model, 4, missing)
    s = xhat.rts_smoother(model, y, u, x0=X0, P0=P0)
    mean, cov = dense_posterior(model, y, u, X0, P0)
    np.testing.assert_allclose(s.means, mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s.covariances, cov, rtol=1e-9, atol=1e-10)
    for k in (1, 6, N):  # the prediction x(k|k-1) is the posterior given y[0..k-1]
        mk, ck = dense_posterior(model, y, u, X0, P0, upto=k)
        np.testing.assert_allclose(s.filter.predicted_means[k], mk[k], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(s.filter.predicted_covariances[k], ck[k], rtol=1e-9,
                                   atol=1e-10)


def test_batch_equals_smoother_equals_filter_last_state():
    model = varying_model(5)
    _, y, u = data_for(model, 6, 0.2)
    b = xhat.batch_estimate(model, y, u, x0=X0, P0=P0)
    s = xhat.rts_smoother(model, y, u, x0=X0, P0=P0)
    r = xhat.kalman_filter(model, y, u, x0=X0, P0=P0)
    np.testing.assert_allclose(b.means, s.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.covariances, s.covariances, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.means[-1], r.predicted_means[-1], rtol=1e-12, atol=1e-12)
    # the cost is the lab's J with step k's weights, at the estimate
    A, B, C, D = (steps_of(getattr(model, s)) for s in "ABCD")
    d0 = b.means[0] - X0
    J = d0 @ np.linalg.solve(P0, d0)
    for k in range(N):
        w = b.means[k + 1] - A[k] @ b.means[k] - B[k] @ u[k]
        v = y[k] - C[k] @ b.means[k] - D[k] @ u[k]
        o = ~np.isnan(y[k])
        joint = np.block([[model.Qx[k], model.Sxy[k][:, o]],
                          [model.Sxy[k][:, o].T, model.Ry[k][np.ix_(o, o)]]])
        z = np.concatenate([w, v[o]])
        J += z @ np.linalg.solve(joint, z)
    assert b.cost == pytest.approx(J, rel=1e-10)
    np.testing.assert_allclose(b.process_noise[3], b.means[4] - A[3] @ b.means[3] - B[3] @ u[3])


def test_equal_matrices_give_the_time_invariant_answer():
    rng = np.random.default_rng(7)
    from systems import random_model

    lti = random_model(rng, n, p, m)
    K = 40

    def rep(X):
        return np.repeat(X[None], K, axis=0)

    tv = xhat.LinearModel(rep(lti.A), rep(lti.B), rep(lti.C), rep(lti.D), Q=rep(lti.Q),
                          R=rep(lti.R), S=rep(lti.S))
    u = rng.standard_normal((K, m))
    a = xhat.simulate(lti, u, X0, seed=11)
    b = xhat.simulate(tv, u, X0, seed=11)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.y, a.y, rtol=1e-12, atol=1e-12)
    y = a.y.copy()
    y[[3, 17], 0] = np.nan
    for method in ("standard", "square_root"):
        ra = xhat.kalman_filter(lti, y, u, x0=X0, P0=P0, method=method)
        rb = xhat.kalman_filter(tv, y, u, x0=X0, P0=P0, method=method)
        for f in ("predicted_means", "predicted_covariances", "filtered_means", "gains",
                  "innovation_covariances"):
            np.testing.assert_allclose(getattr(rb, f), getattr(ra, f), rtol=1e-11, atol=1e-12)
        assert rb.log_likelihood == pytest.approx(ra.log_likelihood, rel=1e-12)
    sa = xhat.rts_smoother(lti, y, u, x0=X0, P0=P0)
    sb = xhat.rts_smoother(tv, y, u, x0=X0, P0=P0)
    np.testing.assert_allclose(sb.means, sa.means, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(sb.covariances, sa.covariances, rtol=1e-11, atol=1e-12)
    ba = xhat.batch_estimate(lti, y, u, x0=X0, P0=P0)
    bb = xhat.batch_estimate(tv, y, u, x0=X0, P0=P0)
    np.testing.assert_allclose(bb.means, ba.means, rtol=1e-9, atol=1e-9)
    assert bb.cost == pytest.approx(ba.cost, rel=1e-9)


def test_large_model_kernel_equals_direct_recursion():
    rng = np.random.default_rng(9)
    K, nl, pl = 8, 9, 4
    A = 0.6 * np.eye(nl) + 0.1 * rng.standard_normal((K, nl, nl))
    C = rng.standard_normal((K, pl, nl))
    J = _spd(rng, K, nl + pl, 0.3)
    model = xhat.LinearModel(A, None, C, Q=J[:, :nl, :nl], R=J[:, nl:, nl:], S=J[:, :nl, nl:])
    y = rng.standard_normal((K, pl))
    y[2, 1] = np.nan
    r = xhat.kalman_filter(model, y, x0=np.zeros(nl), P0=np.eye(nl))
    xp, Pp, _, Pf, gains, ll = direct_filter(model, y, np.zeros((K, 0)), np.zeros(nl),
                                             np.eye(nl))
    np.testing.assert_allclose(r.filtered_covariances, Pf, rtol=1e-10, atol=1e-11)
    np.testing.assert_allclose(r.predicted_means, xp, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(r.predicted_covariances, Pp, rtol=1e-10, atol=1e-11)
    np.testing.assert_allclose(r.gains, gains, rtol=1e-10, atol=1e-11)
    assert r.log_likelihood == pytest.approx(ll, rel=1e-11)


# --- batches of series and gaps -------------------------------------------------------------

@pytest.mark.parametrize("missing", [0.0, 0.25])
def test_batch_of_series_equals_separate_runs(missing):
    model = varying_model(12)
    rng = np.random.default_rng(13)
    ys = np.stack([data_for(model, s, missing)[1] for s in range(3)])
    u = rng.standard_normal((N, m))
    x0s = rng.standard_normal((3, n))
    r = xhat.kalman_filter(model, ys, u, x0=x0s, P0=P0)
    s = xhat.rts_smoother(model, ys, u, x0=x0s, P0=P0)
    b = xhat.batch_estimate(model, ys, u, x0=x0s, P0=P0)
    assert r.predicted_means.shape == (3, N + 1, n) and r.log_likelihood.shape == (3,)
    for i in range(3):
        ri = xhat.kalman_filter(model, ys[i], u, x0=x0s[i], P0=P0)
        si = xhat.rts_smoother(model, ys[i], u, x0=x0s[i], P0=P0)
        np.testing.assert_allclose(r.predicted_means[i], ri.predicted_means, rtol=1e-13)
        np.testing.assert_allclose(r.predicted_covariances[i], ri.predicted_covariances,
                                   rtol=1e-13)
        assert r.log_likelihood[i] == pytest.approx(ri.log_likelihood, rel=1e-13)
        np.testing.assert_allclose(s.means[i], si.means, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(b.means[i], si.means, rtol=1e-12, atol=1e-13)
    means_only = xhat.kalman_filter(model, ys, u, x0=x0s, P0=P0, store="means")
    assert means_only.predicted_covariances is None
    np.testing.assert_array_equal(means_only.predicted_means, r.predicted_means)


def test_a_fully_missing_sample_only_predicts():
    model = varying_model(14)
    _, y, u = data_for(model, 15)
    y[4] = np.nan
    r = xhat.kalman_filter(model, y, u, x0=X0, P0=P0)
    np.testing.assert_allclose(r.filtered_means[4], r.predicted_means[4], rtol=1e-15)
    np.testing.assert_allclose(r.predicted_means[5],
                               model.A[4] @ r.predicted_means[4] + model.B[4] @ u[4],
                               rtol=1e-13)
    np.testing.assert_allclose(r.predicted_covariances[5],
                               model.A[4] @ r.predicted_covariances[4] @ model.A[4].T
                               + model.Q[4], rtol=1e-12)


# --- simulate -------------------------------------------------------------------------------

def test_simulate_is_reproducible_and_draws_step_k_noise_from_step_k_covariance():
    model = varying_model(16)
    u = np.random.default_rng(0).standard_normal((N, m))
    a = xhat.simulate(model, u, X0, seed=3)
    b = xhat.simulate(model, u, X0, seed=3)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.x, b.x)
    # the draw exactly: standard normals through step k's factor of its joint covariance
    z = np.random.default_rng(3).standard_normal((N, n + p))
    for k in range(N):
        F = psd_factor(np.block([[model.Qx[k], model.Sxy[k]], [model.Sxy[k].T, model.Ry[k]]]))
        np.testing.assert_allclose(np.concatenate([a.w[k], a.v[k]]), F @ z[k], rtol=1e-12,
                                   atol=1e-14)
        np.testing.assert_allclose(a.x[k + 1], model.A[k] @ a.x[k] + model.B[k] @ u[k] + a.w[k],
                                   rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(a.y[k], model.C[k] @ a.x[k] + model.D[k] @ u[k] + a.v[k],
                                   rtol=1e-12, atol=1e-13)


def test_simulated_noise_has_each_steps_variance():
    # R alternates 1e-2 and 1e2: over 4000 steps of each, the sample variances are within
    # 5 standard errors (sqrt(2 / 4000) relative) of their own step's variance
    K = 8000
    R = np.where(np.arange(K) % 2 == 0, 1e-2, 1e2).reshape(K, 1, 1)
    model = xhat.LinearModel(0.5, None, 1.0, Q=0.3, R=R)
    v = xhat.simulate(model, K, 0.0, seed=21).v[:, 0]
    bound = 5 * np.sqrt(2 / (K // 2))
    assert abs(np.var(v[0::2]) / 1e-2 - 1) < bound
    assert abs(np.var(v[1::2]) / 1e2 - 1) < bound


def test_noise_inputs_simulate_through_step_k_G_and_H():
    model = varying_model(17, noise_inputs=True)
    u = np.zeros((N, m))
    t = xhat.simulate(model, u, X0, seed=4)
    z = np.random.default_rng(4).standard_normal((N, model.q + p))
    for k in range(N):
        S = at(model, "S", k)
        F = psd_factor(np.block([[model.Q[k], S], [S.T, model.R[k]]]))
        noise = F @ z[k]
        np.testing.assert_allclose(t.w[k], model.G[k] @ noise[:model.q], rtol=1e-12,
                                   atol=1e-14)
        np.testing.assert_allclose(t.v[k], noise[model.q:] + model.H[k] @ noise[:model.q],
                                   rtol=1e-12, atol=1e-14)


# --- diagnostics ----------------------------------------------------------------------------

def test_diagnostics_take_the_filters_outputs():
    # 40 runs of the model from x[0] ~ N(X0, P0): the filter is consistent, and NEES and NIS
    # (which need only its outputs) say so at their 95 % bounds (fixed seeds: deterministic)
    model = varying_model(18)
    rng = np.random.default_rng(30)
    u = rng.standard_normal((N, m))
    runs = [xhat.simulate(model, u, rng.multivariate_normal(X0, P0), seed=rng)
            for _ in range(40)]
    ys = np.stack([t.y for t in runs])
    truth = np.stack([t.x for t in runs])
    r = xhat.kalman_filter(model, ys, u, x0=X0, P0=P0)
    nees = diagnostics.nees(truth - r.predicted_means, r.predicted_covariances, axis=None)
    nis = diagnostics.nis(r.innovations, r.innovation_covariances, axis=None)
    assert nees.passed and nis.passed
    assert nees.lower < nees.statistic < nees.upper


# --- bad input ------------------------------------------------------------------------------

def test_record_of_the_wrong_length_names_both_lengths():
    model = varying_model(19)
    _, y, u = data_for(model, 20)
    for call in (xhat.kalman_filter, xhat.rts_smoother, xhat.batch_estimate):
        with pytest.raises(xhat.ShapeError, match=r"y: expected 12 samples.* got 11"):
            call(model, y[:11], u[:11], x0=X0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"u: expected 12 samples.* got 13"):
        xhat.simulate(model, np.zeros((13, m)), X0)


@pytest.mark.parametrize("changes, match", [
    (dict(Q=np.stack([np.eye(n)] * 3 + [-np.eye(n)])), r"Q\[3\]: expected a positive"),
    (dict(R=np.stack([np.eye(p), np.diag([1.0, 0.0]), np.eye(p), np.eye(p)])),
     r"R\[1\]: expected a positive definite"),
    (dict(A=np.stack([np.eye(n)] * 2 + [np.full((n, n), np.nan)] + [np.eye(n)])),
     r"A\[2\]: expected finite"),
    (dict(C=np.ones((5, p, n))), r"A, C: expected the same number of steps.*A has 4, C has 5"),
    (dict(C=np.ones((4, p, n + 1))), r"C.*per-step C"),
    (dict(A=np.zeros((0, n, n))), r"A: expected at least one step"),
])
def test_bad_per_step_matrices_name_argument_and_step(changes, match):
    args = dict(A=np.stack([0.5 * np.eye(n)] * 4), B=None, C=np.ones((p, n)), Q=np.eye(n),
                R=np.eye(p))
    args.update(changes)
    with pytest.raises(xhat.XhatError, match=match):
        xhat.LinearModel(args.pop("A"), args.pop("B"), args.pop("C"), **args)


def test_asymmetric_step_is_named():
    Q = np.stack([np.eye(2)] * 3)
    Q[1, 0, 1] = 0.5
    with pytest.raises(xhat.ShapeError, match=r"Q\[1\]: expected a symmetric"):
        xhat.LinearModel(np.eye(2), None, np.ones((1, 2)), Q=Q, R=1.0)


def test_estimators_without_a_steady_state_refuse_a_time_varying_model():
    model = varying_model(22)
    _, y, u = data_for(model, 23)
    for call in (lambda: xhat.steady_state(model), lambda: xhat.kalman(model),
                 lambda: xhat.lmi_gain(model),
                 lambda: xhat.steady_state_filter(model, y, u, x0=X0)):
        with pytest.raises(xhat.ShapeError, match=r"model: .* time-invariant model; this one "
                                                  r"is time-varying \(12 steps"):
            call()
    with pytest.raises(xhat.ShapeError, match=r"models\[1\]: robust_gain"):
        xhat.robust_gain([xhat.tank(), xhat.LinearModel(np.full((3, 1, 1), 0.9), 1.0, 0.1,
                                                        Q=0.1, R=0.1)])
    # (the moving horizon estimator takes it: tests/test_mhe_varying.py)
    with pytest.raises(xhat.ShapeError, match="batch_problem needs a time-invariant"):
        xhat.batch_problem(model, y, u, x0=X0, P0=P0)
    # (constrained full information takes it: tests/test_varying_constrained.py)
    with pytest.raises(xhat.ShapeError, match=r"time-varying model \(12 steps\) is not one"):
        model.to_control()


def test_forecasts_past_a_time_varying_model_are_refused():
    # (KalmanFilter and model files take time-varying models: tests/test_streaming_varying.py)
    model = varying_model(24)
    _, y, u = data_for(model, 25)
    r = xhat.kalman_filter(model, y, u, x0=X0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"model: forecast \(past the model's steps\)"):
        xhat.forecast(model, r, 3, u[:3])


@pytest.mark.parametrize("gaps", ["none", "shared", "per series"])
def test_varying_batch_solve_equals_the_smoothers_trajectory(gaps, monkeypatch):
    """Full information of a time-varying model by the block-tridiagonal solve and by the
    smoother (its route for singular noise): two algorithms, one minimizer."""
    from xhat import _varying_batch

    rng = np.random.default_rng(41)
    n, p, m, N = 3, 2, 1, 60
    k = np.arange(N)[:, None, None]
    A0 = rng.standard_normal((n, n))
    A0 *= 0.9 / max(abs(np.linalg.eigvals(A0)))
    model = xhat.LinearModel(A0 * (1 + 0.1 * np.sin(k / 7.0)), rng.standard_normal((n, m)),
                             rng.standard_normal((p, n)) * (1 + 0.2 * np.cos(k / 5.0)),
                             Q=np.eye(n) * (1 + 0.5 * np.sin(k / 3.0)), R=np.eye(p),
                             S=0.1 * np.ones((n, p)))
    u = rng.standard_normal((N, m))
    y = np.stack([xhat.simulate(model, u, np.zeros(n), seed=s).y for s in range(3)])
    if gaps == "shared":
        y[:, [4, 17], 0] = np.nan
        y[:, 30] = np.nan
    elif gaps == "per series":
        y[0, 4, 1] = np.nan
        y[2, 10] = np.nan
    x0, P0 = rng.standard_normal(n), 0.5 * np.eye(n)
    fast = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    monkeypatch.setattr(_varying_batch, "definite", lambda model: False)
    ref = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    scale = np.abs(ref.means).max()
    np.testing.assert_allclose(fast.means, ref.means, rtol=1e-9, atol=1e-10 * scale)
    np.testing.assert_allclose(fast.cost, ref.cost, rtol=1e-9)
    np.testing.assert_allclose(fast.covariances, ref.covariances, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.measurement_noise, ref.measurement_noise, rtol=1e-8,
                               atol=1e-10 * scale)


@pytest.mark.parametrize("varying", [False, True])
def test_normal_equations_that_cancel_take_the_covariance_form(varying):
    """A process noise variance of 1e-9 next to 1: the block elimination cancels nine digits
    of a pivot and lost four in the means (time-invariant and time-varying alike, found by
    review); such a problem is solved by the smoother's recursion, which keeps them."""
    rng = np.random.default_rng(0)
    N = 6
    A = rng.normal(size=(N, 2, 2)) * 0.3
    model = xhat.LinearModel(A if varying else A[0], None, [[1.0, 0.0]],
                             Q=np.diag([1.0, 1e-9]), R=1.0)
    y = np.random.default_rng(1).normal(size=(N, 1))
    X, cov = dense_posterior(model, y, np.zeros((N, 0)), np.zeros(2), np.eye(2))
    b = xhat.batch_estimate(model, y, x0=np.zeros(2), P0=np.eye(2))
    np.testing.assert_allclose(b.means, X, atol=1e-13)
    np.testing.assert_allclose(b.covariances, cov, atol=1e-13)
