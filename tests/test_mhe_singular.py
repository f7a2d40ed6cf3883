"""Moving horizon estimation with singular noise (noise through G, q < n): every window is the
lab's problem over its first state and the noise in its own space."""

import numpy as np
import pytest
from test_batch_singular import _constrained_in_noise_space, _dense_in_noise_space, _model
from test_prior_singular import _noise_model, cvxpy_optimum, dense_optimum

import xhat
from xhat import _window_qp


def _with_H(rng, n=3, q=2, p=2, m=1):
    """Noise inputs G and H: the output noise H w + v is correlated with the state noise G w."""
    A = rng.standard_normal((n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    return xhat.LinearModel(A, rng.standard_normal((n, m)), rng.standard_normal((p, n)),
                            rng.standard_normal((p, m)), Q=0.5 * np.eye(q), R=0.3 * np.eye(p),
                            G=rng.standard_normal((n, q)), H=rng.standard_normal((p, q)))


def _case(name, N=150):
    rng = np.random.default_rng({"plain": 0, "gaps": 1, "S": 3, "H": 5}[name])
    if name == "H":
        model = _with_H(rng)
    else:
        model, _, _ = _model(rng, n=3, q=1, p=2, cross=name == "S")
    u = rng.standard_normal((N, model.m))
    y = xhat.simulate(model, u, np.zeros(model.n), seed=rng).y
    if name != "plain":
        y[5, 0] = y[17] = y[18, 1] = np.nan
    return model, y, u


@pytest.mark.parametrize("name", ["plain", "gaps", "S", "H"])
@pytest.mark.parametrize("horizon", [1, 4, 10])
def test_unconstrained_kalman_arrival_is_the_kalman_filter(name, horizon):
    model, y, u = _case(name)
    assert model.n - np.linalg.matrix_rank(model.Qx) >= 1  # the noise is singular
    x0, P0 = np.ones(3), np.eye(3)
    kf = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    r = xhat.MovingHorizonEstimator(model, horizon, x0=x0, P0=P0).run(y, u)
    scale = np.abs(kf.predicted_means).max()
    np.testing.assert_allclose(r.means, kf.predicted_means, atol=1e-10 * scale)
    assert not r.active.any()
    # streaming, sample by sample, to the precomputed map of the full gap-free window
    mhe = xhat.MovingHorizonEstimator(model, horizon, x0=x0, P0=P0)
    est = np.array([mhe.update(y[k], u[k]) for k in range(len(y))])
    np.testing.assert_allclose(est, kf.predicted_means[1:], atol=1e-10 * scale)
    assert mhe._fast is not None  # the last windows went through the fixed linear map


@pytest.mark.parametrize("arrival", ["steady", "fixed", "kalman"])
def test_each_window_is_the_problem_over_the_noise_in_its_own_space(arrival):
    rng = np.random.default_rng(4)
    model, G, Qw = _model(rng)
    N, Nw = 30, 6
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(3), seed=5).y
    x0, P0 = np.zeros(3), np.eye(3)
    r = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival).run(y, u)
    P_kf = xhat.kalman_filter(model, y, u, x0=x0, P0=P0).predicted_covariances
    P_ss = xhat.steady_state(model).P
    for t in range(N):
        L = min(t + 1, Nw)
        s = t + 1 - L
        P_arr = P0 if s == 0 else {"steady": P_ss, "fixed": P0, "kalman": P_kf[s]}[arrival]
        X, _ = _dense_in_noise_space(model, G, Qw, y[s:t + 1], u[s:t + 1], r.means[s], P_arr)
        np.testing.assert_allclose(r.means[t + 1], X[-1], atol=1e-9 * np.abs(X).max())


@pytest.mark.parametrize("arrival", ["steady", "fixed", "kalman"])
def test_a_binding_bound_is_the_window_problem_solved_by_cvxpy(arrival):
    rng = np.random.default_rng(6)
    model, G, Qw = _model(rng)
    N, Nw = 24, 5
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(3), seed=7).y
    x0, P0 = np.zeros(3), np.eye(3)
    free = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival).run(y, u)
    # a bound far from every estimate changes nothing: the unconstrained answer
    far = xhat.Constraints(x_min=-1e3 * np.abs(free.means).max())
    loose = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival,
                                        constraints=far).run(y, u)
    np.testing.assert_allclose(loose.means, free.means, rtol=1e-12,
                               atol=1e-12 * np.abs(free.means).max())
    assert not loose.active.any()
    x_min = np.quantile(free.means, 0.1, axis=0)
    r = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival,
                                    constraints=xhat.Constraints(x_min=x_min)).run(y, u)
    assert r.active.any() and not r.active.all()
    assert np.all(r.means >= x_min)
    P_kf = xhat.kalman_filter(model, y, u, x0=x0, P0=P0).predicted_covariances
    P_ss = xhat.steady_state(model).P
    for t in (0, 3, 4, 5, 9, 16, 23):  # growing, then full windows (the precomputed QP map)
        L = min(t + 1, Nw)
        s = t + 1 - L
        P_arr = P0 if s == 0 else {"steady": P_ss, "fixed": P0, "kalman": P_kf[s]}[arrival]
        want = _constrained_in_noise_space(model, G, Qw, y[s:t + 1], u[s:t + 1], r.means[s],
                                           P_arr, x_min)[-1]
        np.testing.assert_allclose(r.means[t + 1], want, atol=1e-6 * np.abs(want).max())


def _spy_on_windows(monkeypatch):
    """Record the trajectory of every window the estimator solves with its equalities: the
    equality-constrained minimizers, and the QPs handed to DAQP (solved again here)."""
    seen = []
    solve_eq, solve_dense = _window_qp.equality_solve, _window_qp.solve_dense

    def equality_solve(H, Ae, b, sample):
        out = solve_eq(H, Ae, b, sample)
        if b.ndim == 1:  # a window's data, not the columns of a precomputed map
            seen.append((sample, out[:H.shape[0]], False))
        return out

    def dense(qp, f, lo, hi, t, n):
        assert qp.eq > 0  # the equalities went to DAQP as equality rows
        z, flag, _ = _window_qp.daqp_solve(qp.H, f, qp.rest, hi, lo, qp.sense)
        assert flag == 1
        seen.append((t, z / qp.D, True))
        return solve_dense(qp, f, lo, hi, t, n)

    monkeypatch.setattr(_window_qp, "equality_solve", equality_solve)
    monkeypatch.setattr(_window_qp, "solve_dense", dense)
    monkeypatch.setattr(xhat.mhe, "_ACTIVE_SET", False)  # full windows by DAQP too
    return seen


def test_the_noise_of_every_window_stays_in_the_range_of_G(monkeypatch):
    rng = np.random.default_rng(8)
    model, G, _ = _model(rng, n=4, q=2, p=2)
    N, Nw = 30, 6
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(4), seed=9).y
    y[12, 1] = np.nan
    x0, P0 = np.zeros(4), np.eye(4)
    free = xhat.kalman_filter(model, y, u, x0=x0, P0=P0).predicted_means
    c = xhat.Constraints(x_max=np.quantile(free, 0.7))
    seen = _spy_on_windows(monkeypatch)
    r = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival="fixed",
                                    constraints=c).run(y, u)
    assert r.active.any()
    solved = {t for t, _, _ in seen}
    assert len(solved) > Nw  # growing windows, the gap's windows and the full ones' QPs
    assert any(qp and t >= 12 + Nw for t, _, qp in seen)  # a full window's precomputed QP
    for t, flat, qp in seen:
        X = flat.reshape(-1, 4)
        s = t + 1 - (len(X) - 1)
        w = X[1:] - X[:-1] @ model.A.T - u[s:t + 1] @ model.B.T
        outside = w - w @ G @ np.linalg.pinv(G)
        assert np.abs(outside).max() <= 1e-12 * np.abs(X).max()
        if qp and r.active[t]:
            np.testing.assert_allclose(X[-1], r.means[t + 1], atol=1e-12 * np.abs(X).max())


def test_constrained_with_gaps_cross_covariance_and_streaming():
    model, y, u = _case("S", N=40)
    x0, P0 = np.zeros(3), np.eye(3)
    kf = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    scale = np.abs(kf.predicted_means).max()
    loose = xhat.MovingHorizonEstimator(model, 6, x0=x0, P0=P0,
                                        constraints=xhat.Constraints(x_min=-1e3 * scale))
    np.testing.assert_allclose(loose.run(y, u).means, kf.predicted_means, atol=1e-10 * scale)
    c = xhat.Constraints(x_min=np.quantile(kf.predicted_means, 0.3))
    mhe = xhat.MovingHorizonEstimator(model, 6, x0=x0, P0=P0, constraints=c)
    r = mhe.run(y, u)
    assert r.active.any() and r.means.min() >= c.x_min.min()
    streamed = np.array([mhe.update(y[k], u[k]) for k in range(len(y))])
    np.testing.assert_array_equal(streamed, r.means[1:])
    # each window is the full-information problem over it with the arrival as its prior
    for t in (3, 5, 17, 19, 30, 39):
        s = t + 1 - min(t + 1, 6)
        P_arr = P0 if s == 0 else kf.predicted_covariances[s]
        b = xhat.batch_estimate(model, y[s:t + 1], u[s:t + 1], x0=r.means[s], P0=P_arr,
                                constraints=c)
        np.testing.assert_allclose(r.means[t + 1], b.means[-1], atol=1e-6 * scale)


def _binding(N=20, Nw=5):
    rng = np.random.default_rng(12)
    model, G, Qw = _model(rng)
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(3), seed=13).y
    x0, P0 = np.zeros(3), np.eye(3)
    kf = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    return model, G, Qw, y, u, x0, P0, xhat.Constraints(x_min=np.quantile(kf.predicted_means,
                                                                          0.3))


@pytest.mark.parametrize("failing", [("daqp",), ("daqp", "osqp")])
def test_the_sparse_fallbacks_keep_the_equalities(monkeypatch, failing):
    model, _, _, y, u, x0, P0, c = _binding()
    want = xhat.MovingHorizonEstimator(model, 5, x0=x0, P0=P0, arrival="fixed",
                                       constraints=c).run(y, u)
    assert want.active.any()
    if "daqp" in failing:
        monkeypatch.setattr(_window_qp, "daqp_solve",
                            lambda H, f, A, hi, lo, sense: (np.zeros(len(f)), -4, np.zeros(0)))
    if "osqp" in failing:
        monkeypatch.setattr(_window_qp, "osqp_solve", lambda H, f, A, lo, hi: (None, "failed"))
    got = xhat.MovingHorizonEstimator(model, 5, x0=x0, P0=P0, arrival="fixed",
                                      constraints=c).run(y, u)
    np.testing.assert_allclose(got.means, want.means, atol=1e-6 * np.abs(want.means).max())


@pytest.mark.filterwarnings("ignore:Objective contains too many subexpressions")
def test_a_window_too_large_for_the_dense_solver_is_solved_sparse():
    model, G, Qw, y, u, x0, P0, c = _binding(N=72, Nw=70)
    Nw = 70  # (Nw + 1) n > 200 variables: the sparse QP with the equalities as lo == hi rows
    r = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival="fixed",
                                    constraints=c).run(y, u)
    assert r.active.any() and r.means.min() >= c.x_min.min()
    for t in (71,):
        s = t + 1 - min(t + 1, Nw)
        want = _constrained_in_noise_space(model, G, Qw, y[s:t + 1], u[s:t + 1], r.means[s],
                                           P0, c.x_min)[-1]
        np.testing.assert_allclose(r.means[t + 1], want, atol=1e-6 * np.abs(want).max())


def test_noise_free_tank():
    """Q = 0: the volume follows the inputs exactly, the estimator weighs only the data."""
    model = xhat.tank(Q=0.0)
    data = xhat.simulate(xhat.tank(), np.ones(40), 10.0, seed=1)
    kf = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    r = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2).run(data.y, data.u)
    np.testing.assert_allclose(r.means, kf.predicted_means, atol=1e-12 * 10.0)
    # the steady-state covariance is zero: the window's first state is its prior, exactly
    # (tests below: the singular arrival covariances)


def _singular_A(seed=31, N=40):
    """A singular A with noise through G (q < n): P(k|k-1) and P_ss are singular."""
    rng = np.random.default_rng(seed)
    model = _noise_model(rng, singular_A=True)
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(3), seed=rng).y
    return model, y, u


def _arrivals(model, y, u, x0, P0):
    P_kf = xhat.kalman_filter(model, y, u, x0=x0, P0=P0).predicted_covariances
    P_ss = xhat.steady_state(model).P
    return lambda arrival, s: P0 if s == 0 else {"steady": P_ss, "fixed": P0,
                                                 "kalman": P_kf[s]}[arrival]


def test_a_zero_steady_state_covariance_keeps_the_window_on_its_prior():
    model = xhat.tank(Q=0.0)
    data = xhat.simulate(xhat.tank(), np.ones(30), 10.0, seed=1)
    assert xhat.steady_state(model).P[0, 0] == 0.0
    mhe = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2, arrival="steady")
    r = mhe.run(data.y, data.u)
    arrival = _arrivals(model, data.y, data.u, np.array([10.0]), np.array([[0.2]]))
    for t in range(30):
        s = t + 1 - min(t + 1, 5)
        X, _, _ = dense_optimum(model, data.y[s:t + 1], data.u[s:t + 1], r.means[s],
                                arrival("steady", s))
        np.testing.assert_allclose(r.means[t + 1], X[-1], rtol=1e-12)
    streamed = np.array([mhe.update(data.y[k], data.u[k]) for k in range(30)])
    np.testing.assert_allclose(streamed, r.means[1:], rtol=1e-12)
    assert mhe._fast is not None  # the full windows' map carries the arrival's equality


@pytest.mark.parametrize("case", ["reset", "random", "gaps", "P0=0"])
@pytest.mark.parametrize("horizon", [1, 4, 10])
def test_a_singular_kalman_arrival_is_still_the_kalman_filter(case, horizon):
    if case == "reset":  # state 1 is reset to zero at every step and no noise reaches it
        model = xhat.LinearModel(np.diag([0.0, 0.5]), None, [[1.0, 1.0]],
                                 Q=np.diag([0.0, 1.0]), R=1.0)
        y, u = np.random.default_rng(0).standard_normal((30, 1)), np.zeros((30, 0))
        x0, P0 = np.zeros(2), np.eye(2)
    else:
        model, y, u = _singular_A()
        x0, P0 = np.ones(3), (np.zeros((3, 3)) if case == "P0=0" else np.eye(3))
        if case == "gaps":
            y[5, 0] = y[17] = y[18, 1] = np.nan
    kf = xhat.kalman_filter(model, y, u if u.size else None, x0=x0, P0=P0)
    assert np.linalg.matrix_rank(kf.predicted_covariances[-1]) < model.n
    scale = np.abs(kf.predicted_means).max()
    mhe = xhat.MovingHorizonEstimator(model, horizon, x0=x0, P0=P0)
    r = mhe.run(y, u if u.size else None)
    np.testing.assert_allclose(r.means, kf.predicted_means, atol=1e-10 * scale)
    est = np.array([mhe.update(y[k], u[k] if u.size else None) for k in range(len(y))])
    np.testing.assert_allclose(est, kf.predicted_means[1:], atol=1e-10 * scale)
    if case == "reset":
        assert np.all(r.means[1:, 0] == 0.0)  # the noise-free state, exactly


@pytest.mark.parametrize("arrival", ["steady", "fixed", "kalman"])
def test_each_window_with_a_singular_arrival_is_the_problem_over_its_range(arrival):
    model, y, u = _singular_A(N=30)
    x0, P0 = np.zeros(3), np.diag([1.0, 0.0, 2.0])  # P0 pins one direction
    Nw = 6
    r = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival).run(y, u)
    P_arr = _arrivals(model, y, u, x0, P0)
    for t in range(len(y)):
        s = t + 1 - min(t + 1, Nw)
        X, _, _ = dense_optimum(model, y[s:t + 1], u[s:t + 1], r.means[s], P_arr(arrival, s))
        np.testing.assert_allclose(r.means[t + 1], X[-1], atol=1e-9 * np.abs(X).max())


@pytest.mark.parametrize("arrival", ["steady", "fixed", "kalman"])
def test_a_binding_bound_with_a_singular_arrival_is_the_window_problem(arrival):
    model, y, u = _singular_A(N=24)
    x0, P0 = np.zeros(3), np.diag([1.0, 0.0, 2.0])
    Nw = 5
    free = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival).run(y, u)
    far = xhat.Constraints(x_min=-1e3 * np.abs(free.means).max())
    loose = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival,
                                        constraints=far).run(y, u)
    np.testing.assert_allclose(loose.means, free.means, atol=1e-11 * np.abs(free.means).max())
    x_min = np.minimum(np.quantile(free.means, 0.2, axis=0), -0.1)  # x0 = 0 meets it
    mhe = xhat.MovingHorizonEstimator(model, Nw, x0=x0, P0=P0, arrival=arrival,
                                      constraints=xhat.Constraints(x_min=x_min))
    r = mhe.run(y, u)
    assert r.active.any() and np.all(r.means >= x_min)
    P_arr = _arrivals(model, y, u, x0, P0)
    for t in range(len(y)):  # growing, then full windows (the precomputed QP map)
        s = t + 1 - min(t + 1, Nw)
        want, _ = cvxpy_optimum(model, y[s:t + 1], u[s:t + 1], r.means[s], P_arr(arrival, s),
                                x_min)
        np.testing.assert_allclose(r.means[t + 1], want[-1], atol=1e-6 * np.abs(want).max())
    streamed = np.array([mhe.update(y[k], u[k]) for k in range(len(y))])
    np.testing.assert_allclose(streamed, r.means[1:], atol=1e-12 * np.abs(r.means).max())
