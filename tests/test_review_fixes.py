"""Regressions found by reviewing the noise-input, per-series, frames and threading changes."""

import numpy as np
import pandas as pd
import pytest

import xhat
from xhat import parallel
from xhat.interop import model_to_control


def test_a_feedthrough_H_alone_keeps_the_noise_on_every_state():
    m = xhat.LinearModel([[0.9, 0], [0, 0.8]], None, [[1, 0]], Q=np.eye(2) * 0.1, R=1.0,
                         H=[[0.5, 0.0]])
    np.testing.assert_array_equal(m.G, np.eye(2))
    np.testing.assert_allclose(m.Qx, np.eye(2) * 0.1)
    np.testing.assert_allclose(m.Sxy, np.eye(2) * 0.1 @ np.array([[0.5], [0.0]]))
    with pytest.raises(xhat.ShapeError, match="H: without G the noise enters every state"):
        xhat.LinearModel([[0.9, 0], [0, 0.8]], None, [[1, 0]], Q=0.1, R=1.0, H=[[0.5]])


def test_a_sample_time_of_true_is_refused():
    with pytest.raises(xhat.ShapeError, match="T: expected a positive number, got True"):
        xhat.LinearModel(0.9, None, 1.0, Q=1.0, R=1.0, T=True)


def test_constrained_time_varying_records_of_the_wrong_length_are_refused():
    m = xhat.LinearModel(0.9, 1.9, np.linspace(0.1, 0.2, 3).reshape(3, 1, 1), Q=0.1, R=0.1)
    for N in (2, 5):
        with pytest.raises(xhat.ShapeError, match=f"y: expected 3 samples.*got {N}"):
            xhat.batch_estimate(m, np.full(N, 2.0), np.ones(N), x0=10.0, P0=0.2,
                                constraints=xhat.Constraints(x_max=12.0))
    with pytest.raises(xhat.ShapeError, match="model: a python-control StateSpace"):
        model_to_control(m)


def test_a_fleet_holds_its_inputs():
    fleet = [xhat.tank(R=r) for r in (0.1, 0.3)]
    y = np.full((2, 6, 1), 2.0)
    u = np.array([1.0, 1.1, np.nan, np.nan, 0.9, 1.0])
    got = xhat.kalman_filter(fleet, y, u, x0=10.0, P0=0.2, inputs="hold")
    held = np.array([1.0, 1.1, 1.1, 1.1, 0.9, 1.0])
    want = xhat.kalman_filter(fleet, y, held, x0=10.0, P0=0.2)
    np.testing.assert_array_equal(got.predicted_means, want.predicted_means)


def test_singular_noise_in_a_direction_never_observed_with_constraints():
    m = xhat.LinearModel(0.9, None, [[1.0], [1.0]], Q=1.0, R=np.eye(2), S=[[1.0, 0.0]])
    y = np.random.default_rng(0).standard_normal((8, 2))
    y[:, 0] = np.nan  # the output correlated with w is never seen: no equality is left
    free = xhat.batch_estimate(m, y, x0=0.0, P0=1.0)
    loose = xhat.batch_estimate(m, y, x0=0.0, P0=1.0, constraints=xhat.Constraints(x_min=-1e6))
    np.testing.assert_allclose(loose.means, free.means, rtol=1e-10, atol=1e-12)


def test_wide_frames_are_checked_for_their_time_stamps_and_matched_by_label():
    t = pd.to_datetime(["2024-01-01 00:00", "2024-01-01 00:01", "2024-01-01 00:05",
                        "2024-01-01 00:06"])
    wide = pd.DataFrame({"a": [2.0, 2.1, 2.0, 1.9], "b": [1.8, 2.0, 2.2, 2.1]}, index=t)
    with pytest.raises(xhat.DataError, match="time stamps are not evenly spaced"):
        xhat.kalman_filter(xhat.tank(), wide, np.ones(4), x0=10.0, P0=0.2, series="columns")
    grid = wide.set_axis(pd.date_range("2024-01-01", periods=4, freq="min"))
    u = pd.DataFrame({"b": [0.5] * 4, "a": [1.5] * 4}, index=grid.index)  # other order
    r = xhat.kalman_filter(xhat.tank(), grid, u, x0=10.0, P0=0.2, series="columns")
    a = xhat.kalman_filter(xhat.tank(), grid["a"], np.full(4, 1.5), x0=10.0, P0=0.2)
    np.testing.assert_array_equal(r.predicted_means[0], a.predicted_means)


def test_missing_inputs_written_as_none_or_masked_are_held():
    y = np.full(4, 2.0)
    want = xhat.kalman_filter(xhat.tank(), y, [1.0, 1.0, 1.0, 0.5], x0=10.0, P0=0.2)
    for u in ([1.0, None, 1.0, 0.5],
              np.ma.masked_array([1.0, 7.0, 1.0, 0.5], mask=[0, 1, 0, 0])):
        got = xhat.kalman_filter(xhat.tank(), y, u, x0=10.0, P0=0.2, inputs="hold")
        np.testing.assert_array_equal(got.predicted_means, want.predicted_means)


def test_a_larger_pool_never_breaks_a_call_already_submitted():
    import threading

    started, release = threading.Event(), threading.Event()

    def slow(b):
        started.set()
        release.wait(5)
        return b.start

    out = []
    caller = threading.Thread(target=lambda: out.append(
        parallel.run_blocks(slow, [slice(0, 1), slice(1, 2)])))
    caller.start()
    started.wait(5)
    busy = parallel._pool
    wide = [slice(i, i + 1) for i in range(parallel.available_cores() + 3)]
    assert parallel.run_blocks(lambda b: b.start, wide) == list(range(len(wide)))
    assert parallel._pool is not busy and not busy._shutdown  # grown, the old one left running
    release.set()
    caller.join(5)
    assert out == [[0, 1]]
