import numpy as np
import pytest
from systems import random_model, record

import xhat


def _stream(model, y, u, x0, P0):
    kf = xhat.KalmanFilter(model, x0=x0, P0=P0)
    out = {k: [] for k in ("xp", "Pp", "xf", "Pf", "L", "e", "Re", "nis")}
    for k in range(len(y)):
        x_next = kf.update(y[k], None if u is None else u[k])
        np.testing.assert_array_equal(x_next, kf.predicted_mean)
        for key, value in zip(out, (kf.predicted_mean, kf.predicted_covariance,
                                    kf.filtered_mean, kf.filtered_covariance, kf.gain,
                                    kf.innovation, kf.innovation_covariance, kf.nis),
                              strict=True):
            out[key].append(value)
        assert kf.count == k + 1
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize(("n", "p", "m", "missing", "seed"),
                         [(1, 1, 1, 0.0, 0), (3, 2, 2, 0.3, 1), (4, 3, 1, 0.5, 2),
                          (2, 3, 0, 0.2, 3), (5, 2, 3, 0.0, 4)])
def test_stream_equals_the_batch_filter(n, p, m, missing, seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng, n, p, m)
    _, y, u = record(model, 60, seed, missing=missing)
    x0 = rng.standard_normal(n)
    G = rng.standard_normal((n, n))
    P0 = G @ G.T + 0.1 * np.eye(n)
    r = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    s = _stream(model, y, u, x0, P0)
    tol = dict(rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(s["xp"], r.predicted_means[1:], **tol)
    np.testing.assert_allclose(s["Pp"], r.predicted_covariances[1:], **tol)
    np.testing.assert_allclose(s["xf"], r.filtered_means, **tol)
    np.testing.assert_allclose(s["Pf"], r.filtered_covariances, **tol)
    np.testing.assert_allclose(s["L"], r.gains, **tol)
    np.testing.assert_allclose(s["e"], r.innovations, **tol)  # NaN where missing, in both
    np.testing.assert_allclose(s["Re"], r.innovation_covariances, **tol)
    # NIS of the observed components, e_o' Re_o^-1 e_o
    for k in range(len(y)):
        obs = ~np.isnan(y[k])
        if not obs.any():
            assert np.isnan(s["nis"][k])
            continue
        e, Re = r.innovations[k, obs], r.innovation_covariances[k][np.ix_(obs, obs)]
        assert s["nis"][k] == pytest.approx(e @ np.linalg.solve(Re, e), rel=1e-10)


def test_before_any_update_the_prediction_is_the_prior():
    kf = xhat.KalmanFilter(xhat.tank(), x0=10.0, P0=0.2)
    assert kf.count == 0 and np.isnan(kf.nis)
    assert kf.filtered_mean is None and kf.gain is None and kf.innovation is None
    np.testing.assert_array_equal(kf.predicted_mean, [10.0])
    np.testing.assert_array_equal(kf.predicted_covariance, [[0.2]])
    assert "count=0" in repr(kf)


def test_the_returned_prediction_is_a_copy_and_the_attributes_are_read_only():
    kf = xhat.KalmanFilter(xhat.tank(), x0=10.0, P0=0.2)
    x = kf.update(2.0, 1.0)
    x[0] = 1e6
    assert kf.predicted_mean[0] != 1e6
    with pytest.raises(ValueError):
        kf.predicted_covariance[0, 0] = 1.0
    with pytest.raises(AttributeError):
        kf.count = 5


def test_a_fully_missing_sample_is_a_pure_prediction():
    model = xhat.tank()
    kf = xhat.KalmanFilter(model, x0=10.0, P0=0.2)
    kf.update(np.nan, 1.0)
    np.testing.assert_allclose(kf.predicted_mean, model.A @ [10.0] + model.B @ [1.0])
    np.testing.assert_allclose(kf.predicted_covariance, model.A * 0.2 * model.A + model.Q)
    np.testing.assert_array_equal(kf.filtered_mean, [10.0])
    assert np.isnan(kf.nis) and not kf.gain.any()


def _state(kf):
    return (kf.count, kf.predicted_mean.copy(), kf.predicted_covariance.copy(),
            None if kf.filtered_mean is None else kf.filtered_mean.copy())


@pytest.mark.parametrize(
    ("y_k", "u_k", "error", "pattern"),
    [
        ([1.0, 2.0, 3.0], [1.0], xhat.ShapeError, r"y_k.*\(2,\)"),
        (np.ones((5, 2)), [1.0], xhat.ShapeError, r"y_k.*one sample"),
        (None, [1.0], xhat.ShapeError, r"y_k.*NaN"),
        ([np.inf, 1.0], [1.0], xhat.DataError, r"y_k.*infinite.*NaN"),
        ([1e200, 1.0], [1.0], xhat.DataError, r"y_k.*too large"),
        (["a", 1.0], [1.0], xhat.ShapeError, r"y_k"),
        ([1.0, 2.0], None, xhat.ShapeError, r"u_k.*B or D"),
        ([1.0, 2.0], [np.nan], xhat.DataError, r"u_k.*finite"),
        ([1.0, 2.0], [1.0, 2.0], xhat.ShapeError, r"u_k.*\(1,\)"),
        ([1.0, 2.0], 1j, xhat.ShapeError, r"u_k.*complex"),
    ],
)
def test_bad_samples_are_refused_and_leave_the_filter_unchanged(y_k, u_k, error, pattern):
    model = random_model(np.random.default_rng(0), 2, 2, 1)
    kf = xhat.KalmanFilter(model, x0=np.zeros(2), P0=np.eye(2))
    kf.update([0.5, -0.5], [1.0])
    before = _state(kf)
    with pytest.raises(error, match=pattern):
        kf.update(y_k, u_k)
    after = _state(kf)
    assert before[0] == after[0]
    for a, b in zip(before[1:], after[1:], strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_numerical_breakdown_is_refused_and_leaves_the_filter_unchanged():
    # unstable and unseen through the missing output: the covariance overflows
    model = xhat.LinearModel(1e150, None, 1.0, Q=1.0, R=1.0)
    kf = xhat.KalmanFilter(model, x0=1.0, P0=1.0)
    kf.update(np.nan)
    before = _state(kf)
    with pytest.raises(xhat.NumericalError, match="overflowed at sample 1"):
        kf.update(np.nan)
    assert _state(kf)[0] == before[0] == 1
    np.testing.assert_array_equal(kf.predicted_covariance, before[2])


@pytest.mark.parametrize(
    ("kwargs", "error", "pattern"),
    [
        (dict(model="tank", x0=1.0, P0=1.0), xhat.ShapeError, r"model"),
        (dict(x0=[1.0, 2.0], P0=1.0), xhat.ShapeError, r"x0"),
        (dict(x0=np.nan, P0=1.0), xhat.DataError, r"x0"),
        (dict(x0=1.0, P0=-1.0), xhat.ShapeError, r"P0"),
        (dict(x0=1.0, P0=np.eye(2)), xhat.ShapeError, r"P0"),
    ],
)
def test_bad_construction_is_refused_naming_the_argument(kwargs, error, pattern):
    model = kwargs.pop("model", xhat.tank())
    with pytest.raises(error, match=pattern):
        xhat.KalmanFilter(model, **kwargs)


def test_a_model_without_inputs_needs_none():
    model = xhat.LinearModel(0.5, None, 1.0, Q=1.0, R=1.0)
    kf = xhat.KalmanFilter(model, x0=0.0, P0=1.0)
    r = xhat.kalman_filter(model, [1.0, 2.0], x0=0.0, P0=1.0)
    kf.update(1.0)
    np.testing.assert_allclose(kf.update([2.0]), r.predicted_means[-1], rtol=1e-14)
