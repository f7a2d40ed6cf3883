"""The full constrained MHE window by the compiled active-set iteration (xhat._mhe_kernels):
the same estimates as DAQP's route and as cvxpy + Clarabel, without calling DAQP, for definite
and singular noise, boxes and general rows; infeasible windows still raise."""

import numpy as np
import pytest
from systems import random_model
from test_prior_singular import _noise_model, cvxpy_optimum

import xhat
import xhat.mhe
from xhat import _window_qp


def _case(seed, N, noise="definite"):
    """A random 4x2 model (S = 0, as the cvxpy reference assumes), its record and a box on x
    that binds now and then (a high percentile of the simulated |x|)."""
    rng = np.random.default_rng(seed)
    if noise == "definite":
        model = random_model(rng, 4, 2, 1, cross=False, feedthrough=False)
    else:  # noise through G: a singular Qx, equality rows in every window
        model = _noise_model(rng, n=4, q=2, p=2)
    u = rng.standard_normal((N, 1))
    data = xhat.simulate(model, u, np.zeros(4), seed=rng)
    b = np.quantile(np.abs(data.x), 0.95, axis=0)
    return model, data.y, u, xhat.Constraints(x_min=-b, x_max=b)


def _stream(model, y, u, cons, horizon, monkeypatch=None, daqp=False):
    """Streamed estimates, active flags, and the samples whose window was a full one's
    precomputed QP (the compiled fast path) with a binding constraint."""
    if monkeypatch is not None and daqp:
        monkeypatch.setattr(xhat.mhe, "_ACTIVE_SET", False)
    mhe = xhat.MovingHorizonEstimator(model, horizon, x0=np.zeros(4), P0=np.eye(4),
                                      constraints=cons)
    est, active, fast = [], [], []
    for k in range(len(y)):
        on_fast = mhe._fast is not None
        est.append(mhe.update(y[k], u[k]))
        active.append(mhe.last_active)
        if on_fast and mhe.last_active:
            fast.append(k)
    if monkeypatch is not None and daqp:
        monkeypatch.setattr(xhat.mhe, "_ACTIVE_SET", True)
    return np.array(est), np.array(active), fast


def _count_daqp_windows(monkeypatch):
    seen = []
    solve_dense = _window_qp.solve_dense

    def spy(qp, f, lo, hi, t, n):
        seen.append(t)
        return solve_dense(qp, f, lo, hi, t, n)

    monkeypatch.setattr(_window_qp, "solve_dense", spy)
    return seen


@pytest.mark.parametrize("horizon", [5, 30, 60])
@pytest.mark.parametrize("noise", ["definite", "singular"])
def test_full_windows_are_solved_without_daqp(monkeypatch, horizon, noise):
    model, y, u, cons = _case(1, horizon + 100, noise)
    seen = _count_daqp_windows(monkeypatch)
    _, _, fast = _stream(model, y, u, cons, horizon)
    assert fast  # binding constraints on the fast path
    assert not set(fast) & set(seen)


@pytest.mark.parametrize(("horizon", "seed"), [(5, 2), (5, 3), (30, 2), (30, 3), (60, 2)])
@pytest.mark.parametrize("noise", ["definite", "singular"])
def test_every_window_equals_the_daqp_route(monkeypatch, horizon, noise, seed):
    model, y, u, cons = _case(seed, horizon + 100, noise)
    got, got_active, fast = _stream(model, y, u, cons, horizon)
    want, want_active, _ = _stream(model, y, u, cons, horizon, monkeypatch, daqp=True)
    assert fast
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * scale)
    np.testing.assert_array_equal(got_active, want_active)
    assert np.all(got >= cons.x_min) and np.all(got <= cons.x_max)  # bounds met exactly


@pytest.mark.parametrize("horizon", [5, 30, 60])
@pytest.mark.parametrize("noise", ["definite", "singular"])
def test_binding_windows_equal_cvxpy_and_clarabel(horizon, noise):
    model, y, u, cons = _case(4, horizon + 100, noise)
    est, _, fast = _stream(model, y, u, cons, horizon)
    assert fast
    means = np.vstack([np.zeros(4), est])
    kf = xhat.kalman_filter(model, y, u, x0=np.zeros(4), P0=np.eye(4))
    for t in fast[:: max(1, len(fast) // 3)][:3]:
        s = t + 1 - horizon
        X, _ = cvxpy_optimum(model, y[s:t + 1], u[s:t + 1], means[s],
                             kf.predicted_covariances[s], cons.x_min, cons.x_max)
        np.testing.assert_allclose(est[t], X[-1], rtol=0, atol=1e-7 * np.abs(X).max())


def test_general_rows_with_data_dependent_bounds_equal_the_daqp_route(monkeypatch):
    # bounds on v (y - C x - D u: their bounds move with the data), on w and rows G x <= h:
    # every kind of row, each shifted by one sample from one window to the next
    model, y, u, box = _case(5, 120)
    kf = xhat.kalman_filter(model, y, u, x0=np.zeros(4), P0=np.eye(4))
    v = y - kf.predicted_means[:-1] @ model.C.T
    w = kf.predicted_means[1:] - kf.predicted_means[:-1] @ model.A.T - u @ model.B.T
    cons = xhat.Constraints(x_max=box.x_max, v_min=np.quantile(v, 0.05, axis=0),
                            w_max=np.quantile(np.abs(w), 0.9, axis=0),
                            G=[[1.0, 1.0, 0.0, 0.0]],
                            h=[np.quantile(kf.predicted_means[:, :2].sum(axis=1), 0.9)])
    got, got_active, fast = _stream(model, y, u, cons, 12)
    want, want_active, _ = _stream(model, y, u, cons, 12, monkeypatch, daqp=True)
    assert len(fast) > 10
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.abs(want).max())
    np.testing.assert_array_equal(got_active, want_active)


def test_an_infeasible_full_window_raises_and_changes_nothing():
    model, y, u, box = _case(6, 100)
    kf = xhat.kalman_filter(model, y, u, x0=np.zeros(4), P0=np.eye(4))
    v = 3.0 * np.abs(y - kf.predicted_means[:-1] @ model.C.T).max(axis=0)
    cons = xhat.Constraints(x_min=box.x_min, x_max=box.x_max, v_min=-v, v_max=v)
    hit = xhat.MovingHorizonEstimator(model, 20, x0=np.zeros(4), P0=np.eye(4),
                                      constraints=cons)
    clean = xhat.MovingHorizonEstimator(model, 20, x0=np.zeros(4), P0=np.eye(4),
                                        constraints=cons)
    bad_at = 80
    # a measurement far outside what the box and |v| <= 1 allow
    outlier = y[bad_at] + 1e3 * (np.abs(y).max() + 1.0)
    a, b = [], []
    for k in range(len(y)):
        if k == bad_at:
            assert hit._fast is not None  # the compiled active-set path
            with pytest.raises(xhat.InfeasibleError, match=rf"at sample {k} is infeasible"):
                hit.update(outlier, u[k])
        a.append(hit.update(y[k], u[k]))
        b.append(clean.update(y[k], u[k]))
    np.testing.assert_array_equal(np.array(a), np.array(b))


def test_a_window_the_iteration_does_not_verify_goes_to_daqp(monkeypatch):
    # an iteration that fails every time (as one would on dependent active rows) leaves the
    # window to DAQP's route, with the same estimates
    from xhat import _mhe_kernels

    model, y, u, cons = _case(7, 100)
    want, want_active, fast = _stream(model, y, u, cons, 10)
    assert fast
    real = _mhe_kernels.active_fast_step

    def never_verified(*args):
        status = real(*args)
        return _mhe_kernels.FALLBACK if status == _mhe_kernels.SOLVED else status

    monkeypatch.setattr(_mhe_kernels, "active_fast_step", never_verified)
    seen = _count_daqp_windows(monkeypatch)
    got, got_active, _ = _stream(model, y, u, cons, 10)
    assert set(fast) <= set(seen)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.abs(want).max())
    np.testing.assert_array_equal(got_active, want_active)
