import numpy as np
import pytest

import xhat


def test_tank_steady_state_matches_the_lab(lab_reference):
    ss = xhat.steady_state(xhat.tank())
    assert round(float(ss.L[0, 0]), 4) == lab_reference["steady_state"]["L"]
    assert round(float(ss.P[0, 0]), 4) == lab_reference["steady_state"]["P"]
    assert abs(ss.poles[0]) < 1


def test_estimator_system_matches_matlab_kalman(lab_reference):
    ref = lab_reference["kest_delayed"]
    est = xhat.kalman(xhat.tank())
    assert round(float(est.A[0, 0]), 3) == ref["A"]
    np.testing.assert_allclose(est.B[0], ref["B"], atol=5e-4)
    np.testing.assert_array_equal(est.C, ref["C"])
    np.testing.assert_array_equal(est.D, ref["D"])


def test_current_form_is_matlabs():
    rng = np.random.default_rng(3)
    n, m, p = 3, 2, 2
    A = rng.standard_normal((n, n)) * 0.4
    B, C, D = rng.standard_normal((n, m)), rng.standard_normal((p, n)), rng.standard_normal((p, m))
    model = xhat.LinearModel(A, B, C, D, Q=np.eye(n), R=np.eye(p))
    est = xhat.kalman(model, "current")
    ss = xhat.steady_state(model)
    data = xhat.simulate(model, rng.standard_normal((30, m)), np.zeros(n), seed=1)
    out = est.simulate(data.u, data.y, np.zeros(n))
    # x(k|k) = x(k|k-1) + M (y - C x(k|k-1) - D u); y(k|k) = C x(k|k) + D u
    xp = xhat.steady_state_filter(model, data.y, data.u, x0=np.zeros(n)).predicted_means[:-1]
    xf = xp + (data.y - xp @ C.T - data.u @ D.T) @ ss.M.T
    np.testing.assert_allclose(out[:, p:], xf, atol=1e-12)
    np.testing.assert_allclose(out[:, :p], xf @ C.T + data.u @ D.T, atol=1e-12)


def test_estimator_equals_the_steady_state_filter():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(200), 10.0, seed=2)
    out = xhat.kalman(model).simulate(data.u, data.y, 10.0)
    r = xhat.steady_state_filter(model, data.y, data.u, x0=10.0)
    np.testing.assert_allclose(out[:, 1:], r.predicted_means[:-1], rtol=1e-13)
    np.testing.assert_allclose(out[:, :1], r.predicted_means[:-1] @ model.C.T, rtol=1e-13)
    lo, hi = r.interval(0.95)
    np.testing.assert_allclose(hi - lo, 2 * 1.959963984540054 * np.sqrt(0.46021325), rtol=1e-6)


def test_steady_state_with_cross_covariance_solves_its_riccati_equation():
    rng = np.random.default_rng(4)
    n, p = 4, 2
    G = rng.standard_normal((n + p, n + p))
    J = G @ G.T
    model = xhat.LinearModel(rng.standard_normal((n, n)) * 0.6, None, rng.standard_normal((p, n)),
                             Q=J[:n, :n], R=J[n:, n:], S=J[:n, n:])
    ss = xhat.steady_state(model)
    A, C, Q, R, S, P = model.A, model.C, model.Q, model.R, model.S, ss.P
    K = (A @ P @ C.T + S) @ np.linalg.inv(C @ P @ C.T + R)
    np.testing.assert_allclose(ss.L, K, rtol=1e-10)
    np.testing.assert_allclose(A @ P @ A.T + Q - K @ (A @ P @ C.T + S).T, P, rtol=1e-9,
                               atol=1e-12)
    assert np.all(np.abs(ss.poles) < 1)


def test_random_walk_without_process_noise_is_refused():
    # scipy returns P = 0 and a pole on the unit circle here; xhat must not.
    model = xhat.LinearModel(1.0, None, 1.0, Q=0.0, R=1.0)
    with pytest.raises(xhat.NotDetectableError, match="unit circle"):
        xhat.steady_state(model)


def test_undetectable_model_is_refused():
    model = xhat.LinearModel(np.diag([1.2, 0.5]), None, [[0.0, 1.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.NotDetectableError, match="detectable") as info:
        xhat.steady_state(model)
    assert isinstance(info.value, np.linalg.LinAlgError)
    with pytest.raises(xhat.XhatError):
        xhat.kalman(model)


def test_stable_unobservable_mode_is_fine():
    model = xhat.LinearModel(np.diag([0.9, 0.5]), None, [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    ss = xhat.steady_state(model)
    assert ss.P[1, 1] == pytest.approx(1 / (1 - 0.25), rel=1e-10)


def test_bad_arguments():
    with pytest.raises(xhat.XhatError, match="form"):
        xhat.kalman(xhat.tank(), form="predictor")
    with pytest.raises(xhat.XhatError, match="model"):
        xhat.steady_state(np.eye(2))
    est = xhat.kalman(xhat.tank())
    with pytest.raises(xhat.XhatError, match="y"):
        est.simulate(np.ones(3), np.ones((3, 2)), 10.0)
    with pytest.raises(xhat.XhatError, match="x0"):
        est.simulate(np.ones(3), np.ones(3), [1.0, 2.0])
    with pytest.raises(xhat.XhatError, match="y"):
        est.simulate(np.ones(3), [1.0, np.nan, 1.0], 10.0)
