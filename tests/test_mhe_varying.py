"""The moving horizon estimator of a time-varying model (src/xhat/_mhe_varying.py): sample k
uses the model's step k. Unconstrained with the Kalman arrival it is the time-varying filter;
constrained, each window is the QP an independent cvxpy solve of it gives; equal matrices at
every step give the time-invariant estimator's answers; and the misuses are named."""

import cvxpy as cp
import numpy as np
import pytest

import xhat
import xhat._mhe_window

N, n, p, m = 24, 3, 2, 1
X0 = np.array([0.2, -0.1, 0.0])
P0 = np.diag([0.5, 0.3, 0.4])


def varying_model(kind: str, seed: int = 0) -> xhat.LinearModel:
    """A random stable time-varying model: every matrix per step; ``kind`` "plain", "cross"
    (a correlated S) or "noise_inputs" (G, H with q = 2 < n: a singular Qx every step)."""
    rng = np.random.default_rng(seed)
    A = np.array([0.85 * np.eye(n) + 0.08 * rng.standard_normal((n, n)) for _ in range(N)])
    B = 0.3 * rng.standard_normal((N, n, m))
    C = rng.standard_normal((N, p, n))
    D = 0.1 * rng.standard_normal((N, p, m))
    R = np.array([np.diag(rng.uniform(0.05, 0.2, p)) for _ in range(N)])
    if kind == "noise_inputs":
        q = 2
        Q = np.array([np.diag(rng.uniform(0.05, 0.2, q)) for _ in range(N)])
        G = rng.standard_normal((N, n, q))
        H = 0.2 * rng.standard_normal((N, p, q))
        return xhat.LinearModel(A, B, C, D, Q=Q, R=R, G=G, H=H)
    Q = np.array([np.diag(rng.uniform(0.05, 0.2, n)) for _ in range(N)])
    S = None
    if kind == "cross":
        S = np.array([0.3 * np.sqrt(np.outer(np.diag(Qk), np.diag(Rk)))[:, :p] *
                      rng.uniform(-1, 1, (n, p)) for Qk, Rk in zip(Q, R, strict=True)])
    return xhat.LinearModel(A, B, C, D, Q=Q, R=R, S=S)


def record(model: xhat.LinearModel, seed: int = 1, gaps: bool = True):
    u = np.random.default_rng(seed).standard_normal((N, m))
    y = xhat.simulate(model, u, X0, seed=seed).y.copy()
    if gaps:
        y[3, 0] = np.nan   # one output missing
        y[9] = np.nan      # a whole sample missing
        y[15, 1] = np.nan
    return y, u


def scale(*arrays: np.ndarray) -> float:
    return max(float(np.abs(a[np.isfinite(a)]).max()) for a in arrays)


@pytest.mark.parametrize("kind", ["plain", "cross", "noise_inputs"])
@pytest.mark.parametrize("horizon", [1, 4, 11, N + 5])
def test_unconstrained_kalman_arrival_is_the_time_varying_filter(kind, horizon):
    model = varying_model(kind)
    y, u = record(model)
    kf = xhat.kalman_filter(model, y, u, x0=X0, P0=P0)
    r = xhat.MovingHorizonEstimator(model, horizon, x0=X0, P0=P0).run(y, u)
    tol = 1e-10 * scale(y, kf.predicted_means)
    np.testing.assert_allclose(r.means, kf.predicted_means, rtol=0, atol=tol)
    assert not r.active.any()
    # the stream is the same estimator as the run, sample by sample
    mhe = xhat.MovingHorizonEstimator(model, horizon, x0=X0, P0=P0)
    streamed = np.array([mhe.update(y[k], u[k]) for k in range(N)])
    np.testing.assert_array_equal(streamed, r.means[1:])


def test_a_singular_prior_and_a_batch_of_series_follow_the_filter():
    model = varying_model("cross", seed=3)
    y1, u = record(model, seed=4)
    y2, _ = record(model, seed=5, gaps=False)
    ys = np.stack([y1, y2])
    P0s = np.diag([0.5, 0.0, 0.4])  # x[0] known in one direction: equalities on the arrival
    kf = xhat.kalman_filter(model, ys, u, x0=X0, P0=P0s)
    r = xhat.MovingHorizonEstimator(model, 6, x0=X0, P0=P0s).run(ys, u)
    assert r.means.shape == (2, N + 1, n)
    np.testing.assert_allclose(r.means, kf.predicted_means, rtol=0,
                               atol=1e-10 * scale(ys, kf.predicted_means))


def cvxpy_window(model, y, u, s, t, xbar, P_arr, c: xhat.Constraints) -> np.ndarray:
    """The last state of the window of samples s .. t, its first state weighed by P_arr
    about xbar, solved by cvxpy from the model's own per-step matrices (definite noise)."""
    L = t + 1 - s
    X = cp.Variable((L + 1, n))
    cost = cp.quad_form(X[0] - xbar, np.linalg.inv(P_arr))
    cons = []
    for j in range(L):
        k = s + j
        A, B, C, D = model.A[k], model.B[k], model.C[k], model.D[k]
        o = np.flatnonzero(~np.isnan(y[k]))
        Qx, Ry, Sxy = model.Qx[k], model.Ry[k], model.Sxy[k]
        joint = np.block([[Qx, Sxy[:, o]], [Sxy[:, o].T, Ry[np.ix_(o, o)]]])
        W = np.linalg.inv(joint)
        w = X[j + 1] - A @ X[j] - B @ u[k]
        z = cp.hstack([w, y[k, o] - C[o] @ X[j] - D[o] @ u[k]]) if o.size else w
        cost += cp.quad_form(z, 0.5 * (W + W.T))
        if c.w_min is not None:
            cons += [w >= c.w_min, w <= c.w_max]
    cons += [X >= c.x_min, X <= c.x_max]
    cp.Problem(cp.Minimize(cost), cons).solve(
        solver=cp.CLARABEL, canon_backend=cp.SCIPY_CANON_BACKEND, tol_gap_abs=1e-12,
        tol_gap_rel=1e-12, tol_feas=1e-12)
    return X.value[-1]


@pytest.mark.parametrize("arrival", ["fixed", "kalman"])
@pytest.mark.parametrize("dense", [True, False])
def test_constrained_windows_are_the_window_qp(arrival, dense, monkeypatch):
    if not dense:  # every window past a few samples through the sparse solvers
        monkeypatch.setattr(xhat._mhe_window, "_DENSE_VARS", 10)
    model = varying_model("cross", seed=2)
    y, u = record(model, seed=6)
    lo, hi = np.array([-0.9, -0.5, -0.9]), np.array([0.6, 1.6, 0.35])
    c = xhat.Constraints(x_min=lo, x_max=hi, w_min=-0.5, w_max=0.5)
    horizon = 5
    r = xhat.MovingHorizonEstimator(model, horizon, x0=X0, P0=P0, arrival=arrival,
                                    constraints=c).run(y, u)
    assert r.active.sum() >= N // 3  # the bounds bind in many windows
    kf = xhat.kalman_filter(model, y, u, x0=X0, P0=P0)
    tol = 1e-6 * scale(y, r.means)
    for t in (0, 3, 9, 14, N - 1):
        s = max(0, t + 1 - horizon)
        P_arr = P0 if arrival == "fixed" or s == 0 else kf.predicted_covariances[s]
        want = cvxpy_window(model, y, u, s, t, r.means[s], P_arr, c)
        np.testing.assert_allclose(r.means[t + 1], want, rtol=0, atol=tol)
    assert np.all(r.means[1:] >= lo) and np.all(r.means[1:] <= hi)


def test_constrained_singular_noise_meets_its_bounds_and_loose_ones_change_nothing():
    model = varying_model("noise_inputs", seed=7)
    y, u = record(model, seed=8)
    hi = np.array([0.4, 0.4, 0.3])
    tight = xhat.Constraints(x_max=hi)
    r = xhat.MovingHorizonEstimator(model, 6, x0=X0, P0=P0, constraints=tight).run(y, u)
    assert r.active.sum() >= N // 3
    assert np.all(r.means[1:] <= hi + 1e-12 * scale(y))
    loose = xhat.Constraints(x_min=-1e3, x_max=1e3)
    kf = xhat.kalman_filter(model, y, u, x0=X0, P0=P0)
    rl = xhat.MovingHorizonEstimator(model, 6, x0=X0, P0=P0, constraints=loose).run(y, u)
    assert not rl.active.any()
    np.testing.assert_allclose(rl.means, kf.predicted_means, rtol=0,
                               atol=1e-10 * scale(y, kf.predicted_means))


def constant_pair():
    """A time-invariant model with cross-covariance and the same model given per step."""
    rng = np.random.default_rng(11)
    A = 0.85 * np.eye(n) + 0.08 * rng.standard_normal((n, n))
    B, C, D = 0.3 * rng.standard_normal((n, m)), rng.standard_normal((p, n)), np.zeros((p, m))
    Q, R = np.diag([0.1, 0.15, 0.08]), np.diag([0.1, 0.2])
    S = np.array([[0.02, 0.0], [0.0, -0.03], [0.01, 0.01]])
    fixed = xhat.LinearModel(A, B, C, D, Q=Q, R=R, S=S)
    per_step = xhat.LinearModel(*(np.stack([M] * N) for M in (A, B, C, D)),
                                Q=np.stack([Q] * N), R=np.stack([R] * N), S=np.stack([S] * N))
    return fixed, per_step


@pytest.mark.parametrize("arrival", ["kalman", "fixed"])
@pytest.mark.parametrize("constrained", [False, True])
def test_equal_steps_give_the_time_invariant_estimator(arrival, constrained):
    fixed, per_step = constant_pair()
    assert per_step.time_varying and not fixed.time_varying
    y, u = record(fixed, seed=12)
    y[18:20] = np.nan
    c = xhat.Constraints(x_min=-0.25, x_max=0.25) if constrained else None
    runs = [xhat.MovingHorizonEstimator(model, 6, x0=X0, P0=P0, arrival=arrival,
                                        constraints=c).run(y, u)
            for model in (fixed, per_step)]
    assert runs[0].active.any() == constrained
    np.testing.assert_array_equal(runs[1].active, runs[0].active)
    np.testing.assert_allclose(runs[1].means, runs[0].means, rtol=0,
                               atol=1e-10 * scale(y, runs[0].means))


def test_a_stream_past_the_model_steps_is_refused_and_changes_nothing():
    model = varying_model("plain")
    y, u = record(model, gaps=False)
    mhe = xhat.MovingHorizonEstimator(model, 4, x0=X0, P0=P0,
                                      constraints=xhat.Constraints(x_max=10.0))
    for k in range(N):
        last = mhe.update(y[k], u[k])
    for _ in range(2):  # the failed update left the estimator as it was: the same refusal
        with pytest.raises(xhat.ShapeError, match=rf"sample {N} is past the time-varying "
                                                  rf"model's {N} steps"):
            mhe.update(y[0], u[0])
    assert mhe.last_active is False
    assert len(mhe._problem.blocks) <= 4  # the step blocks kept: the window's, not the model's
    np.testing.assert_array_equal(last, mhe.run(y, u).means[-1])


def test_a_record_of_the_wrong_length_is_refused():
    model = varying_model("plain")
    y, u = record(model)
    for c in (None, xhat.Constraints(x_min=-5.0)):
        mhe = xhat.MovingHorizonEstimator(model, 4, x0=X0, P0=P0, constraints=c)
        for k in (N - 1, N + 1):
            yk = np.resize(y, (k, p))
            uk = np.resize(u, (k, m))
            with pytest.raises(xhat.ShapeError, match=rf"y: expected {N} samples, the steps "
                                                      rf"of the time-varying model.*got {k}"):
                mhe.run(yk, uk)


def test_a_steady_arrival_is_refused_for_a_time_varying_model():
    model = varying_model("plain")
    with pytest.raises(xhat.ShapeError, match=rf"arrival: 'steady' .* time-varying model "
                                              rf"\({N} steps"):
        xhat.MovingHorizonEstimator(model, 4, x0=X0, P0=P0, arrival="steady")


@pytest.mark.parametrize("varying", [False, True])
def test_a_kalman_arrival_that_loses_definiteness_is_a_numerical_error(varying):
    # a huge prior and an exact sensor (as tests/test_robustness.py's filter): the arrival
    # covariance's step stops before writing P(2|1), which must not be read
    A, C = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0]])
    model = xhat.LinearModel(np.stack([A] * 8) if varying else A, None, C,
                             Q=np.zeros((2, 2)), R=1e-12)
    y = np.arange(8.0)
    mhe = xhat.MovingHorizonEstimator(model, 3, x0=np.zeros(2), P0=1e12 * np.eye(2))
    with pytest.raises(xhat.NumericalError, match=r"arrival covariance's recursion lost "
                                                  r"definiteness at sample 1.*'fixed'"):
        mhe.run(y)
    fixed = xhat.MovingHorizonEstimator(model, 3, x0=np.zeros(2), P0=1e12 * np.eye(2),
                                        arrival="fixed").run(y)
    assert np.all(np.isfinite(fixed.means))
