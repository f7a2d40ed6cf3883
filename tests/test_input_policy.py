"""inputs="hold": a missing input keeps the last value given (a zero-order hold)."""

import numpy as np
import pytest

import xhat


@pytest.fixture
def record():
    model = xhat.tank()
    rng = np.random.default_rng(0)
    u = 1.0 + 0.3 * rng.standard_normal(40)
    data = xhat.simulate(model, u, 10.0, seed=1)
    gappy = u.copy()
    gappy[[5, 6, 7, 20, 39]] = np.nan
    held = gappy.copy()
    for k in range(1, len(held)):
        if np.isnan(held[k]):
            held[k] = held[k - 1]
    return model, data.y, gappy, held


@pytest.mark.parametrize("estimate", [
    lambda m, y, u, **kw: xhat.kalman_filter(m, y, u, x0=10.0, P0=0.2, **kw).predicted_means,
    lambda m, y, u, **kw: xhat.rts_smoother(m, y, u, x0=10.0, P0=0.2, **kw).means,
    lambda m, y, u, **kw: xhat.batch_estimate(m, y, u, x0=10.0, P0=0.2, **kw).means,
    lambda m, y, u, **kw: xhat.batch_estimate(
        m, y, u, x0=10.0, P0=0.2, constraints=xhat.Constraints(x_min=0.0), **kw).means,
    lambda m, y, u, **kw: xhat.steady_state_filter(m, y, u, x0=10.0, **kw).predicted_means,
])
def test_hold_equals_the_record_filled_by_hand(record, estimate):
    model, y, gappy, held = record
    np.testing.assert_array_equal(estimate(model, y, gappy, inputs="hold"),
                                  estimate(model, y, held))
    with pytest.raises(xhat.DataError, match=r"inputs cannot be missing .inputs='hold'"):
        estimate(model, y, gappy)


def test_hold_per_component_and_per_series():
    rng = np.random.default_rng(2)
    model = xhat.LinearModel(np.diag([0.9, 0.5]), np.eye(2), np.ones((1, 2)), Q=np.eye(2), R=1.0)
    u = rng.standard_normal((3, 10, 2))
    u[0, 4, 1] = u[2, 9, 0] = u[1, 3] = np.nan
    held = u.copy()
    held[0, 4, 1], held[2, 9, 0], held[1, 3] = u[0, 3, 1], u[2, 8, 0], u[1, 2]
    y = rng.standard_normal((3, 10, 1))
    got = xhat.kalman_filter(model, y, u, x0=np.zeros(2), P0=np.eye(2), inputs="hold")
    want = xhat.kalman_filter(model, y, held, x0=np.zeros(2), P0=np.eye(2))
    np.testing.assert_array_equal(got.filtered_means, want.filtered_means)


def test_hold_takes_pandas_inputs():
    pd = pytest.importorskip("pandas")
    model = xhat.tank()
    idx = pd.RangeIndex(6)
    u = pd.Series([1.0, 1.2, np.nan, np.nan, 0.8, 1.0], index=idx)
    y = pd.Series(np.full(6, 2.0), index=idx)
    got = xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, inputs="hold")
    want = xhat.kalman_filter(model, y.to_numpy(), u.ffill().to_numpy(), x0=10.0, P0=0.2)
    np.testing.assert_array_equal(got.predicted_means, want.predicted_means)


def test_the_stream_holds_the_last_input():
    model = xhat.tank()
    kf = xhat.KalmanFilter(model, x0=10.0, P0=0.2, inputs="hold")
    ref = xhat.KalmanFilter(model, x0=10.0, P0=0.2)
    for y_k, u_k, u_held in [(2.0, 1.1, 1.1), (2.1, np.nan, 1.1), (1.9, np.nan, 1.1),
                             (2.0, 0.7, 0.7), (np.nan, np.nan, 0.7)]:
        np.testing.assert_array_equal(kf.update(y_k, u_k), ref.update(y_k, u_held))
    with pytest.raises(xhat.DataError, match=r"u_k: .*finite"):
        ref.update(2.0, np.nan)


def test_nothing_to_hold_is_an_error_naming_the_sample():
    model = xhat.tank()
    u = np.array([np.nan, 1.0, 1.0])
    with pytest.raises(xhat.DataError, match=r"u: missing input at sample 0 .component 0. with "
                                             "inputs='hold'"):
        xhat.kalman_filter(model, np.full(3, 2.0), u, x0=10.0, P0=0.2, inputs="hold")
    with pytest.raises(xhat.DataError, match=r"u_k: missing input .component 0. at the first"):
        xhat.KalmanFilter(model, x0=10.0, P0=0.2, inputs="hold").update(2.0, np.nan)
    # an infinite input is not a missing one
    with pytest.raises(xhat.DataError, match="u: non-finite input inf"):
        xhat.kalman_filter(model, np.full(3, 2.0), [1.0, np.inf, 1.0], x0=10.0, P0=0.2,
                           inputs="hold")


@pytest.mark.parametrize("bad", ["ffill", None, 1, "HOLD"])
def test_a_bad_policy_is_named(bad):
    with pytest.raises(xhat.ShapeError, match="inputs: expected one of 'complete', 'hold'"):
        xhat.kalman_filter(xhat.tank(), np.full(3, 2.0), np.ones(3), x0=10.0, P0=0.2,
                           inputs=bad)
    with pytest.raises(xhat.ShapeError, match="inputs: expected one of"):
        xhat.KalmanFilter(xhat.tank(), x0=10.0, P0=0.2, inputs=bad)


def test_the_mhe_holds_inputs_in_run_and_in_the_stream(record):
    model, y, gappy, held = record
    box = xhat.Constraints(x_min=0.0)
    for constraints in (None, box):
        kw = dict(x0=10.0, P0=0.2, constraints=constraints)
        want = xhat.MovingHorizonEstimator(model, 6, **kw).run(y, held).means
        got = xhat.MovingHorizonEstimator(model, 6, inputs="hold", **kw).run(y, gappy).means
        np.testing.assert_array_equal(got, want)
        stream = xhat.MovingHorizonEstimator(model, 6, inputs="hold", **kw)
        out = [stream.update(a, b) for a, b in zip(y, gappy, strict=True)]
        np.testing.assert_array_equal(out, want[1:])
    with pytest.raises(xhat.DataError, match="u_k"):
        xhat.MovingHorizonEstimator(model, 6, x0=10.0, P0=0.2).update(y[0], np.nan)
    first = xhat.MovingHorizonEstimator(model, 6, x0=10.0, P0=0.2, inputs="hold")
    with pytest.raises(xhat.DataError, match=r"u_k: missing input .component 0. at the first"):
        first.update(y[0], np.nan)
    assert first.update(y[0], 1.0).shape == (1,)  # a refused sample changed nothing
    with pytest.raises(xhat.ShapeError, match="inputs: expected one of"):
        xhat.MovingHorizonEstimator(model, 6, x0=10.0, P0=0.2, inputs="ffill")
