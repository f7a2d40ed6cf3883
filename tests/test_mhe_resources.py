"""MHE memory and set-up: linear in the horizon, lazy, and refused up front when too large."""

import tracemalloc

import numpy as np
import pytest

import xhat
import xhat._memory
import xhat.mhe
from xhat.lab import drain_scenario

MB = 2**20


def _warm_up():
    """Compile the kernels first: numba's compiler allocates too, and is no part of the test."""
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(30), 10.0, seed=1)
    for c in (None, xhat.Constraints(x_max=10.5)):
        xhat.MovingHorizonEstimator(model, 3, x0=10.0, P0=0.2, constraints=c).run(data.y,
                                                                                  data.u)
    two = xhat.LinearModel(np.eye(2), None, [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    xhat.MovingHorizonEstimator(two, 3, x0=np.zeros(2), P0=np.eye(2)).run(np.ones(30))


def _peak(call):
    """``call()``'s result (or the XhatError it raised) and the peak memory it traced."""
    _warm_up()
    tracemalloc.start()
    try:
        try:
            out = call()
        except xhat.XhatError as exc:
            out = exc
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_huge_horizon_allocates_nothing_up_front():
    model = xhat.tank()
    mhe, peak = _peak(lambda: xhat.MovingHorizonEstimator(model, 10**9, x0=10.0, P0=0.2))
    assert peak < 1 * MB
    if isinstance(mhe, xhat.XhatError):  # a machine with less than ~120 GB refuses it
        assert isinstance(mhe, xhat.ShapeError)
        assert "horizon" in str(mhe) and "GB" in str(mhe)
    else:  # else the buffers grow with the samples received
        est, peak = _peak(lambda: [mhe.update(1.5, 1.0) for _ in range(100)])
        assert peak < 1 * MB
        assert np.all(np.isfinite(est))


@pytest.mark.parametrize("horizon", [10**15, 2**62, 10**400])
def test_a_horizon_beyond_memory_is_refused_with_the_size_it_needs(horizon):
    err, peak = _peak(lambda: xhat.MovingHorizonEstimator(xhat.tank(), horizon, x0=10.0,
                                                          P0=0.2))
    assert isinstance(err, xhat.ShapeError)
    assert "horizon" in str(err) and "would need" in str(err) and "memory" in str(err)
    assert len(str(err)) < 300  # 10**400 is written as a power of ten, not 400 digits
    assert peak < 1 * MB


def test_the_limit_is_the_machines_memory(monkeypatch):
    monkeypatch.setattr(xhat._memory, "available_bytes", lambda: 64 * MB)
    model = xhat.tank()
    with pytest.raises(xhat.ShapeError, match=r"horizon: a window of 1000000 samples .* would "
                                              r"need 1\d\d MB of memory, more than the 67.1 MB"):
        xhat.MovingHorizonEstimator(model, 10**6, x0=10.0, P0=0.2)
    xhat.MovingHorizonEstimator(model, 10**5, x0=10.0, P0=0.2).update(1.5, 1.0)
    # constraints need more per sample
    with pytest.raises(xhat.ShapeError, match="horizon"):
        xhat.MovingHorizonEstimator(model, 3 * 10**5, x0=10.0, P0=0.2,
                                    constraints=xhat.Constraints(x_min=0.0))


def test_run_with_a_horizon_beyond_the_record_is_full_information():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(50), 10.0, seed=3)
    kf = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    mhe = xhat.MovingHorizonEstimator(model, 10**6, x0=10.0, P0=0.2)
    r, peak = _peak(lambda: mhe.run(data.y, data.u))
    assert peak < 2 * MB
    np.testing.assert_allclose(r.means, kf.predicted_means, rtol=1e-12, atol=0)
    # the same as a horizon of the record's length, and as streaming with the huge horizon
    short = xhat.MovingHorizonEstimator(model, 51, x0=10.0, P0=0.2).run(data.y, data.u)
    np.testing.assert_array_equal(short.means, r.means)
    streamed = [mhe.update(y, u) for y, u in zip(data.y, data.u, strict=True)]
    np.testing.assert_array_equal(np.array(streamed), r.means[1:])


def test_constrained_run_with_a_horizon_beyond_the_record_is_full_information():
    model, _, y, u = drain_scenario(seed=1, samples=40)
    c = xhat.Constraints(x_min=0.0)
    mhe = xhat.MovingHorizonEstimator(model, 10**6, x0=2.0, P0=1.0, constraints=c)
    r, peak = _peak(lambda: mhe.run(y, u))
    assert peak < 4 * MB
    assert r.active.any()
    for t in (0, 5, 17, 39):
        b = xhat.batch_estimate(model, y[:t + 1], u[:t + 1], x0=2.0, P0=1.0, constraints=c)
        np.testing.assert_allclose(r.means[t + 1], b.means[-1], atol=1e-7)


def _two_state():
    model = xhat.LinearModel([[1.0, 1.0], [0.0, 1.0]], None, [[1.0, 0.0]],
                             Q=np.diag([1e-1, 1e-2]), R=1.0)
    y = xhat.simulate(model, 480, np.zeros(2), seed=2).y
    return model, y


def test_a_long_horizon_keeps_memory_linear():
    """Horizon 400 on two states: every window length used to keep its own dense Hessian and
    map (over 2 GB); now the buffers, one block-tridiagonal window and one map remain."""
    model, y = _two_state()
    mhe = xhat.MovingHorizonEstimator(model, 400, x0=np.zeros(2), P0=np.eye(2))
    est, peak = _peak(lambda: np.array([mhe.update(yk) for yk in y]))
    assert peak < 8 * MB
    assert mhe._fast is not None  # the window slid onto its precomputed map
    kf = xhat.kalman_filter(model, y, x0=np.zeros(2), P0=np.eye(2))
    scale = np.abs(kf.predicted_means).max(axis=0)
    np.testing.assert_allclose(est / scale, kf.predicted_means[1:] / scale, atol=1e-9)


def test_a_long_constrained_horizon_keeps_memory_linear():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(260), 10.0, seed=4)
    c = xhat.Constraints(x_min=0.0, w_min=-5.0, w_max=5.0)  # rows, rarely binding
    mhe = xhat.MovingHorizonEstimator(model, 250, x0=10.0, P0=0.2, constraints=c)
    r, peak = _peak(lambda: mhe.run(data.y, data.u))
    assert peak < 16 * MB
    kf = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    assert not r.active.any()
    np.testing.assert_allclose(r.means, kf.predicted_means, rtol=1e-11)


def test_gaps_rebuild_the_full_window_map_and_keep_one():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(600), 10.0, seed=4)
    y = data.y.copy()
    y[[200, 400]] = np.nan  # each gap moves the arrival covariance: a new map after it
    mhe = xhat.MovingHorizonEstimator(model, 10, x0=10.0, P0=0.2)
    keys, est = [], []
    for k in range(600):
        est.append(mhe.update(y[k], data.u[k]))
        if mhe._cache.key is not None and (not keys or keys[-1] != mhe._cache.key):
            keys.append(mhe._cache.key)
    assert len(keys) >= 2 and mhe._fast is not None
    kf = xhat.kalman_filter(model, y, data.u, x0=10.0, P0=0.2)
    np.testing.assert_allclose(np.array(est), kf.predicted_means[1:], rtol=1e-11)
