import numpy as np
import pytest
import scipy.linalg
from systems import random_model, record

import xhat


def _hand(model, x, P, u, steps):
    xs, Ps = [], []
    for j in range(steps):
        xs.append(x)
        Ps.append(P)
        x = model.A @ x + model.B @ u[j]
        P = model.A @ P @ model.A.T + model.Q
    xs, Ps = np.array(xs), np.array(Ps)
    ys = xs @ model.C.T + u @ model.D.T
    Ys = np.array([model.C @ P @ model.C.T + model.R for P in Ps])
    return xs, Ps, ys, Ys


def test_forecast_is_the_hand_recursion_from_the_last_prediction():
    rng = np.random.default_rng(0)
    model = random_model(rng, 3, 2, 2)
    _, y, u = record(model, 40, 0, missing=0.2)
    r = xhat.kalman_filter(model, y, u, x0=np.zeros(3), P0=np.eye(3))
    uf = rng.standard_normal((7, 2))
    f = xhat.forecast(model, r, 7, uf, level=0.9)
    xs, Ps, ys, Ys = _hand(model, r.predicted_means[-1], r.predicted_covariances[-1], uf, 7)
    np.testing.assert_allclose(f.means, xs, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(f.covariances, Ps, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(f.outputs, ys, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(f.output_covariances, Ys, rtol=1e-13, atol=1e-14)
    assert f.means.shape == (7, 3) and f.output_covariances.shape == (7, 2, 2)
    lo, hi = f.interval()  # the forecast's own level, 0.9
    z = 1.6448536269514722
    np.testing.assert_allclose(hi - f.means, z * np.sqrt(np.diagonal(Ps, axis1=1, axis2=2)),
                               rtol=1e-12)
    lo, hi = f.interval(0.95, which="outputs")
    np.testing.assert_allclose(f.outputs - lo, hi - f.outputs, rtol=1e-12)
    np.testing.assert_allclose(hi - f.outputs,
                               1.959963984540054 * np.sqrt(np.diagonal(Ys, axis1=1, axis2=2)),
                               rtol=1e-12)


def test_forecast_equals_the_filter_with_missing_measurements_appended():
    rng = np.random.default_rng(1)
    model = random_model(rng, 4, 3, 1)  # with D and S
    _, y, u = record(model, 30, 1, missing=0.1)
    steps = 12
    uf = rng.standard_normal((steps, 1))
    r = xhat.kalman_filter(model, y, u, x0=np.ones(4), P0=np.eye(4))
    f = xhat.forecast(model, r, steps, uf)
    y_long = np.vstack([y, np.full((steps, 3), np.nan)])
    long = xhat.kalman_filter(model, y_long, np.vstack([u, uf]), x0=np.ones(4), P0=np.eye(4))
    N = len(y)
    np.testing.assert_allclose(f.means, long.predicted_means[N:N + steps], rtol=1e-12,
                               atol=1e-13)
    np.testing.assert_allclose(f.covariances, long.predicted_covariances[N:N + steps],
                               rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(f.output_covariances, long.innovation_covariances[N:],
                               rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(f.outputs, long.predicted_means[N:N + steps] @ model.C.T
                               + uf @ model.D.T, rtol=1e-12, atol=1e-13)
    # the smoother's last estimate is the filter's last prediction: the same forecast
    s = xhat.rts_smoother(model, y, u, x0=np.ones(4), P0=np.eye(4))
    fs = xhat.forecast(model, s, steps, uf)
    np.testing.assert_allclose(fs.means, f.means, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(fs.covariances, f.covariances, rtol=1e-12, atol=1e-13)


def test_forecast_of_the_tank_converges_to_equilibrium_and_the_lyapunov_solution():
    model = xhat.tank()
    r = xhat.kalman_filter(model, np.full(30, 2.0), np.ones(30), x0=10.0, P0=0.2)
    f = xhat.forecast(model, r, 600, np.ones(600))
    a, b = model.A[0, 0], model.B[0, 0]
    assert f.means[-1, 0] == pytest.approx(b / (1 - a) * 1.0, rel=1e-12)
    P_inf = scipy.linalg.solve_discrete_lyapunov(model.A, model.Q)
    np.testing.assert_allclose(f.covariances[-1], P_inf, rtol=1e-12)
    assert f.outputs[-1, 0] == pytest.approx(model.C[0, 0] * b / (1 - a), rel=1e-12)
    # the uncertainty grows monotonically from the filter's towards the stationary one
    var = f.covariances[:, 0, 0]
    assert (np.diff(var) >= 0).all() and var[0] < P_inf[0, 0]


def test_an_mhe_result_forecasts_means_only():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(30), 10.0, seed=2)
    mhe = xhat.MovingHorizonEstimator(model, 10, x0=10.0, P0=0.2).run(data.y, data.u)
    f = xhat.forecast(model, mhe, 5, np.ones(5))
    assert f.covariances is None and f.output_covariances is None
    xs, _, ys, _ = _hand(model, mhe.means[-1], np.eye(1), np.ones((5, 1)), 5)
    np.testing.assert_allclose(f.means, xs, rtol=1e-13)
    np.testing.assert_allclose(f.outputs, ys, rtol=1e-13)
    with pytest.raises(xhat.ShapeError, match="no covariances"):
        f.interval()
    means_only = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2, store="means")
    assert xhat.forecast(model, means_only, 3, np.ones(3)).covariances is None


def test_full_information_forecasts_like_the_smoother_or_means_only_when_constrained():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(30), 10.0, seed=3)
    b = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2)
    s = xhat.rts_smoother(model, data.y, data.u, x0=10.0, P0=0.2)
    fb, fs = xhat.forecast(model, b, 4, np.ones(4)), xhat.forecast(model, s, 4, np.ones(4))
    np.testing.assert_allclose(fb.means, fs.means, rtol=1e-12)
    np.testing.assert_allclose(fb.covariances, fs.covariances, rtol=1e-12)
    c = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2,
                            constraints=xhat.Constraints(x_min=0.0))
    fc = xhat.forecast(model, c, 4, np.ones(4))
    assert fc.covariances is None
    xs, _, _, _ = _hand(model, c.means[-1], np.eye(1), np.ones((4, 1)), 4)
    np.testing.assert_allclose(fc.means, xs, rtol=1e-13)


def test_a_batch_forecasts_every_series():
    rng = np.random.default_rng(3)
    model = random_model(rng, 2, 1, 1, cross=False)
    ys = rng.standard_normal((2, 3, 20, 1))
    ys[0, 1, 5] = np.nan  # one series with a gap: its covariance differs
    u = rng.standard_normal((20, 1))
    r = xhat.kalman_filter(model, ys, u, x0=np.zeros(2), P0=np.eye(2))
    uf = rng.standard_normal((2, 3, 4, 1))  # per series
    f = xhat.forecast(model, r, 4, uf)
    assert f.means.shape == (2, 3, 4, 2) and f.covariances.shape == (2, 3, 4, 2, 2)
    assert f.outputs.shape == (2, 3, 4, 1) and f.output_covariances.shape == (2, 3, 4, 1, 1)
    for i in range(2):
        for j in range(3):
            one = xhat.forecast(model, xhat.kalman_filter(model, ys[i, j], u, x0=np.zeros(2),
                                                          P0=np.eye(2)), 4, uf[i, j])
            np.testing.assert_allclose(f.means[i, j], one.means, rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(f.covariances[i, j], one.covariances, rtol=1e-12)
    # without gaps one covariance is shared by the series
    r = xhat.kalman_filter(model, ys[1], u, x0=np.zeros(2), P0=np.eye(2))
    f = xhat.forecast(model, r, 4, uf[1, 0])
    assert f.covariances.shape == (3, 4, 2, 2)
    np.testing.assert_array_equal(f.covariances[0], f.covariances[2])


def test_an_unstable_forecast_that_overflows_is_refused():
    model = xhat.LinearModel(1e10, None, 1.0, Q=1.0, R=1.0)
    r = xhat.kalman_filter(model, [1.0, 2.0], x0=0.0, P0=1.0)
    with pytest.raises(xhat.NumericalError, match="overflowed at step"):
        xhat.forecast(model, r, 40)


@pytest.mark.parametrize(
    ("args", "kwargs", "pattern"),
    [
        (("result", 3), {}, r"result.*KalmanResult"),
        (("r", 0), {}, r"steps"),
        (("r", 2.5), {}, r"steps"),
        (("r", 3), dict(u=None), r"\bu\b.*B or D"),
        (("r", 3), dict(u=np.ones((2, 1))), r"\bu\b"),
        (("r", 3), dict(u=np.ones((4, 3, 1))), r"\bu\b.*match"),
        (("r", 3), dict(u=[np.nan, 1.0, 1.0]), r"\bu\b.*non-finite"),
        (("r", 3), dict(u=np.ones(3), level=1.5), r"level"),
        (("other", 3), dict(u=np.ones(3)), r"result.*this model"),
    ],
)
def test_bad_forecast_requests_are_refused_naming_the_argument(args, kwargs, pattern):
    model = xhat.tank()
    r = xhat.kalman_filter(model, np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
    other = xhat.kalman_filter(xhat.LinearModel(np.eye(2), None, [1.0, 1.0], Q=np.eye(2),
                                                R=1.0), np.ones(4), x0=np.zeros(2),
                               P0=np.eye(2))
    result = {"r": r, "other": other, "result": "a result"}[args[0]]
    with pytest.raises(xhat.XhatError, match=pattern) as info:
        xhat.forecast(model, result, args[1], **kwargs)
    assert isinstance(info.value, ValueError)
    with pytest.raises(xhat.ShapeError, match="model"):
        xhat.forecast("tank", r, 3, np.ones(3))
    with pytest.raises(xhat.ShapeError, match="which"):
        xhat.forecast(model, r, 3, np.ones(3)).interval(which="filtered")
