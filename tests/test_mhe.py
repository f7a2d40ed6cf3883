import cvxpy as cp
import numpy as np
import pytest
from systems import random_model, record, solve_tight

import xhat
from xhat.batch import batch_problem


def drain(seed=1, N=100):
    """The tank draining towards empty, measured so noisily that the Kalman estimate dips < 0."""
    model = xhat.tank(Q=0.05, R=0.2)
    rng = np.random.default_rng(seed)
    x = 2.0 * model.A[0, 0] ** np.arange(N + 1)
    y = model.C[0, 0] * x[:-1] + np.sqrt(0.2) * rng.standard_normal(N)
    return model, x, y, np.zeros(N)


@pytest.mark.parametrize("horizon", [1, 3, 10])
def test_unconstrained_kalman_arrival_is_the_kalman_filter(horizon):
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(150), 10.0, seed=5)
    kf = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    r = xhat.MovingHorizonEstimator(model, horizon, x0=10.0, P0=0.2).run(data.y, data.u)
    np.testing.assert_allclose(r.means, kf.predicted_means, atol=1e-9)
    assert not r.active.any()


@pytest.mark.parametrize(("n", "p", "m", "missing"), [(3, 2, 2, 0.0), (4, 2, 1, 0.15),
                                                     (2, 3, 0, 0.3)])
def test_unconstrained_mhe_equals_kalman_on_random_systems(n, p, m, missing):
    rng = np.random.default_rng(n + 7 * p)
    model = random_model(rng, n, p, m, radius=1.1)
    _, y, u = record(model, 60, seed=9, missing=missing)
    x0, P0 = np.zeros(n), np.eye(n)
    kf = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    r = xhat.MovingHorizonEstimator(model, 6, x0=x0, P0=P0).run(y, u)
    scale = max(1.0, np.abs(kf.predicted_means).max())
    np.testing.assert_allclose(r.means, kf.predicted_means, atol=1e-9 * scale)


def _window_by_cvxpy(model, y_w, u_w, xbar, P_arr, constraints=None):
    prob, X = batch_problem(model, y_w, u_w, x0=xbar, P0=P_arr)
    cons = []
    if constraints is not None and constraints.x_min is not None:
        cons.append(X >= constraints.x_min)
    if constraints is not None and constraints.w_min is not None:
        w = X[1:] - X[:-1] @ model.A.T - u_w @ model.B.T
        cons += [w >= constraints.w_min, w <= constraints.w_max]
    problem = cp.Problem(prob.objective, cons)
    solve_tight(problem)
    return X.value[-1]


@pytest.mark.parametrize("arrival", ["steady", "fixed", "kalman"])
@pytest.mark.parametrize("constrained", [False, True])
def test_each_window_is_the_lab_problem(arrival, constrained):
    """Every estimate is the window problem (arrival = own earlier prediction) solved by cvxpy."""
    model, _, y, u = drain()
    Nw = 10
    c = xhat.Constraints(x_min=0.0) if constrained else None
    r = xhat.MovingHorizonEstimator(model, Nw, x0=2.0, P0=1.0, arrival=arrival,
                                    constraints=c).run(y, u)
    P_steady = xhat.steady_state(model).P
    kf_P = xhat.kalman_filter(model, y, u, x0=2.0, P0=1.0).predicted_covariances
    for t in [0, 4, 9, 10, 11, 30, 57, 99]:
        L = min(t + 1, Nw)
        s = t + 1 - L
        P_arr = {"steady": P_steady, "fixed": np.eye(1), "kalman": kf_P[s]}[arrival]
        if s == 0:
            P_arr = np.eye(1)
        expected = _window_by_cvxpy(model, y[s:t + 1], u[s:t + 1], r.means[s], P_arr, c)
        np.testing.assert_allclose(r.means[t + 1], expected, atol=1e-6)


def test_constrained_mhe_respects_x_min_and_differs_only_where_active():
    model, x, y, u = drain()
    kf = xhat.kalman_filter(model, y, u, x0=2.0, P0=1.0)
    assert kf.predicted_means.min() < -0.05  # the scenario is what it claims
    c = xhat.Constraints(x_min=0.0)
    mhe = xhat.MovingHorizonEstimator(model, 10, x0=2.0, P0=1.0, constraints=c)
    r = mhe.run(y, u)
    assert r.means.min() >= -1e-9
    assert r.active.any()
    # where no constraint is active the QP's answer is the unconstrained window solution
    for t in range(len(y)):
        L = min(t + 1, 10)
        s = t + 1 - L
        P_arr = np.eye(1) if s == 0 else kf.predicted_covariances[s]
        b = xhat.batch_estimate(model, y[s:t + 1], u[s:t + 1], x0=r.means[s], P0=P_arr)
        if r.active[t]:
            assert b.means[-1, 0] < -1e-9 or np.min(b.means) < -1e-9
        else:
            np.testing.assert_allclose(r.means[t + 1], b.means[-1], atol=1e-9)
    # and the constraint helps: closer to the truth than the Kalman filter
    err_mhe = np.sqrt(np.mean((r.means[:, 0] - x) ** 2))
    err_kf = np.sqrt(np.mean((kf.predicted_means[:, 0] - x) ** 2))
    assert err_mhe < err_kf


def test_bounded_process_noise_matches_cvxpy():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(40), 10.0, seed=3)
    c = xhat.Constraints(w_min=-0.1, w_max=0.1)
    r = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2, arrival="steady",
                                    constraints=c).run(data.y, data.u)
    assert r.active.any()
    P_ss = xhat.steady_state(model).P
    for t in [2, 5, 20, 39]:
        L = min(t + 1, 5)
        s = t + 1 - L
        P_arr = np.array([[0.2]]) if s == 0 else P_ss
        expected = _window_by_cvxpy(model, data.y[s:t + 1], data.u[s:t + 1], r.means[s], P_arr,
                                    c)
        np.testing.assert_allclose(r.means[t + 1], expected, atol=1e-6)


def test_streaming_equals_run_and_run_leaves_state_alone():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(30), 10.0, seed=2)
    mhe = xhat.MovingHorizonEstimator(model, 4, x0=10.0, P0=0.2,
                                      constraints=xhat.Constraints(x_max=15.0))
    first = mhe.update(data.y[0], data.u[0])
    r = mhe.run(data.y, data.u)
    np.testing.assert_array_equal(r.means[1], first)
    streamed = [first] + [mhe.update(data.y[k], data.u[k]) for k in range(1, 30)]
    np.testing.assert_array_equal(np.array(streamed), r.means[1:])


def test_missing_samples_in_streaming():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(40), 10.0, seed=2)
    y = data.y.copy()
    y[[5, 6, 20]] = np.nan
    kf = xhat.kalman_filter(model, y, data.u, x0=10.0, P0=0.2)
    mhe = xhat.MovingHorizonEstimator(model, 8, x0=10.0, P0=0.2)
    est = np.array([mhe.update(y[k], data.u[k]) for k in range(40)])
    np.testing.assert_allclose(est, kf.predicted_means[1:], atol=1e-9)


def test_bad_input():
    model = xhat.tank()
    for bad in (0, -1, 2.5, "10", True):
        with pytest.raises(xhat.XhatError, match="horizon"):
            xhat.MovingHorizonEstimator(model, bad, x0=10.0, P0=0.2)
    with pytest.raises(xhat.XhatError, match="arrival"):
        xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2, arrival="smoothed")
    with pytest.raises(xhat.XhatError, match="x0"):
        xhat.MovingHorizonEstimator(model, 5, x0=[1.0, 2.0], P0=0.2)
    with pytest.raises(xhat.XhatError, match="constraints"):
        xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2, constraints=[0.0])
    with pytest.raises(xhat.NotDetectableError):
        undetectable = xhat.LinearModel(np.diag([1.2, 0.5]), None, [[0.0, 1.0]], Q=np.eye(2),
                                        R=1.0)
        xhat.MovingHorizonEstimator(undetectable, 5, x0=np.zeros(2), P0=np.eye(2),
                                    arrival="steady")
    mhe = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2)
    with pytest.raises(xhat.XhatError, match="y_k"):
        mhe.update([1.0, 2.0], 1.0)
    with pytest.raises(xhat.XhatError, match="y_k"):
        mhe.update(np.inf, 1.0)
    with pytest.raises(xhat.XhatError, match="y_k"):
        mhe.update(1j, 1.0)
    with pytest.raises(xhat.XhatError, match="u_k"):
        mhe.update(1.0)
    with pytest.raises(xhat.XhatError, match="u_k"):
        mhe.update(1.0, np.nan)
    infeasible = xhat.MovingHorizonEstimator(
        model, 5, x0=10.0, P0=0.2, constraints=xhat.Constraints(x_min=0.0, G=[[1.0]], h=[-1.0]))
    with pytest.raises(xhat.InfeasibleError, match="infeasible"):
        infeasible.update(1.0, 1.0)


def test_near_singular_window_is_a_numerical_error_not_a_crash():
    # Q passes as positive definite, but the window Hessian is numerically singular
    model = xhat.LinearModel([[-1.0, 0.0326], [-0.3, -1.0]], [[1.0], [0.0]],
                             [[0.0725, -0.4604], [-0.3, -0.608]],
                             Q=[[2.0, 1.3599631813538602e-09], [1.3599631813538602e-09, 1.85e-18]],
                             R=[[0.00744, -0.02588], [-0.02588, 1.104]])
    rng = np.random.default_rng(0)
    y, u = rng.standard_normal((12, 2)), rng.standard_normal((12, 1))
    P0 = [[1.9e-19, 4.4e-19], [4.4e-19, 4.0]]
    try:
        xhat.MovingHorizonEstimator(model, 4, x0=np.zeros(2), P0=P0).run(y, u)
    except xhat.XhatError as exc:
        assert isinstance(exc, xhat.NumericalError | ValueError)
