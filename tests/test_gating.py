"""Outlier gating (xhat.gating): a measurement beyond the chi-square gate is treated as missing.

The reference everywhere is the ungated estimator on the same record with exactly the rejected
entries set to NaN. Outliers are planted at 20 standard deviations of the innovation the
reference filter reports for that sample (its covariances do not depend on the data, so they
are known before the outlier is planted). Gates are at level 1 - 1e-7: a clean sample is
rejected with probability 1e-7 given the past (exactly, under the model), so a false alarm
among a few hundred samples has probability below 1e-4, and a planted outlier passes only if
its own noise is beyond -14 standard deviations (chi2.isf(1e-7, 2) = 32.2 < (20 - 14.3)^2).
"""

import numpy as np
import pytest
import scipy.optimize
from scipy.stats import binom
from systems import random_model, record

import xhat
from xhat.diagnostics import nis, whiteness

LEVEL = 1 - 1e-7


def _plant(model, y, u, x0, P0, where, *, size=20.0):
    """``y`` with outliers of ``size`` innovation standard deviations at ``where`` (a bool
    mask shaped like y), and the reference filter (those entries NaN)."""
    masked = np.where(where, np.nan, y)
    ref = xhat.kalman_filter(model, masked, u, x0=x0, P0=P0)
    sd = np.sqrt(np.diagonal(ref.innovation_covariances, axis1=-2, axis2=-1))
    return np.where(where, y + size * sd, y), masked, ref


def _close(a, b, rtol=1e-11):
    scale = max(float(np.max(np.abs(b))), 1.0)
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * scale)


def _same_filter(r, ref):
    for f in ("predicted_means", "filtered_means", "predicted_covariances",
              "filtered_covariances", "gains", "innovation_covariances"):
        _close(getattr(r, f), getattr(ref, f))
    _close(r.log_likelihood, ref.log_likelihood)


def _model_2x2():
    return random_model(np.random.default_rng(7), 2, 2, 1)


def test_gated_filter_is_the_filter_with_the_outliers_missing():
    model = _model_2x2()
    _, y, u = record(model, 300, seed=3)
    where = np.zeros(y.shape, dtype=bool)
    where[[20, 95, 96, 210], :] = True
    y_out, _, ref = _plant(model, y, u, np.zeros(2), np.eye(2), where)
    r = xhat.kalman_filter(model, y_out, u, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL)
    assert r.rejected.shape == y.shape and r.rejected.dtype == bool
    np.testing.assert_array_equal(r.rejected, where)
    _same_filter(r, ref)
    # a rejected measurement's innovation is kept (what the gate refused), its gains are zero
    assert np.all(np.isfinite(r.innovations[where]))
    _close(r.innovations[~where], ref.innovations[~where])
    assert np.all(r.gains[[20, 95, 96, 210]] == 0.0)


def test_gated_tank_and_missing_data():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(400), 10.0, seed=11)
    y = data.y.copy()
    y[[5, 6, 300]] = np.nan  # missing: never "rejected"
    where = np.zeros(y.shape, dtype=bool)
    where[[50, 51, 52, 250, 399]] = True
    y_out, _, ref = _plant(model, y, data.u, 10.0, 0.2, where)
    y_out[[5, 6, 300]] = np.nan
    r = xhat.kalman_filter(model, y_out, data.u, x0=10.0, P0=0.2, gate=LEVEL)
    np.testing.assert_array_equal(r.rejected, where)
    assert not r.rejected[[5, 6, 300]].any()
    _same_filter(r, ref)
    assert np.isnan(r.innovations[[5, 6, 300]]).all()


def test_gate_by_component_rejects_only_the_bad_component():
    model = _model_2x2()
    _, y, u = record(model, 300, seed=5)
    where = np.zeros(y.shape, dtype=bool)
    where[[30, 31], 0] = True
    where[[100, 250], 1] = True
    y_out, _, ref = _plant(model, y, u, np.zeros(2), np.eye(2), where)
    r = xhat.kalman_filter(model, y_out, u, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL,
                           gate_by="component")
    np.testing.assert_array_equal(r.rejected, where)
    _same_filter(r, ref)
    # per sample, the whole sample goes
    s = xhat.kalman_filter(model, y_out, u, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL)
    np.testing.assert_array_equal(s.rejected, where.any(axis=1)[:, None] & np.ones(2, bool))


def test_clean_record_rejects_a_binomial_number():
    # Under the model each sample is rejected with probability 1 - level given the past
    # (whatever was rejected before), so the count is exactly Binomial(N, 1 - level); the
    # bounds hold with probability 1 - 1e-6.
    model = xhat.tank()
    N, level = 20000, 0.999
    data = xhat.simulate(model, np.ones(N), 10.0, seed=2)
    r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2, gate=level)
    count = int(r.rejected.sum())
    lo, hi = binom.ppf(0.5e-6, N, 1 - level), binom.isf(0.5e-6, N, 1 - level)
    assert lo <= count <= hi, (lo, count, hi)
    # the consistency tests leave them out and say how many
    t = nis(r.innovations, r.innovation_covariances, axis=None, rejected=r.rejected)
    masked = np.where(r.rejected, np.nan, r.innovations)
    t0 = nis(masked, r.innovation_covariances, axis=None)
    assert t.rejected == count and t0.rejected == 0
    assert t.statistic == t0.statistic and t.dof == t0.dof == N - count
    w = whiteness(r.innovations, r.innovation_covariances, rejected=r.rejected)
    w0 = whiteness(masked, r.innovation_covariances)
    assert w.rejected == count
    np.testing.assert_array_equal(w.statistic, w0.statistic)
    np.testing.assert_array_equal(w.dof, w0.dof)


def test_nis_of_a_gated_run_with_outliers():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(500), 10.0, seed=4)
    where = np.zeros(data.y.shape, dtype=bool)
    where[[40, 41, 300]] = True
    y_out, _, _ = _plant(model, data.y, data.u, 10.0, 0.2, where)
    r = xhat.kalman_filter(model, y_out, data.u, x0=10.0, P0=0.2, gate=LEVEL)
    counted = nis(r.innovations, r.innovation_covariances, axis=None, rejected=r.rejected)
    naive = nis(r.innovations, r.innovation_covariances, axis=None)
    assert counted.rejected == 3 and counted.passed and counted.dof == 497
    assert naive.rejected == 0 and not naive.passed  # the outliers, counted as innovations


def test_batches_and_per_series_models():
    model = _model_2x2()
    ys, wheres, refs = [], [], []
    for i, rows in enumerate(([10, 11], [150], [])):
        _, y, u = record(model, 200, seed=20 + i)
        where = np.zeros(y.shape, dtype=bool)
        where[rows] = True
        y_out, _, ref = _plant(model, y, u, np.zeros(2), np.eye(2), where)
        ys.append(y_out)
        wheres.append(where)
        refs.append(ref)
    us = np.stack([record(model, 200, seed=20 + i)[2] for i in range(3)])
    y3 = np.stack(ys)
    r = xhat.kalman_filter(model, y3, us, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL)
    np.testing.assert_array_equal(r.rejected, np.stack(wheres))
    for i in range(3):
        one = xhat.kalman_filter(model, ys[i], us[i], x0=np.zeros(2), P0=np.eye(2), gate=LEVEL)
        for f in ("predicted_means", "filtered_means", "predicted_covariances", "gains",
                  "rejected"):
            np.testing.assert_array_equal(getattr(r, f)[i], getattr(one, f))
        assert r.log_likelihood[i] == one.log_likelihood
        _same_filter(one, refs[i])
    # a batch shape (1, 3) and one model per series pass the gate on
    r2 = xhat.kalman_filter(model, y3[None], us[None], x0=np.zeros(2), P0=np.eye(2),
                            gate=LEVEL)
    np.testing.assert_array_equal(r2.predicted_means[0], r.predicted_means)
    fleet = xhat.kalman_filter([model] * 3, y3, us, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL)
    np.testing.assert_array_equal(fleet.rejected, r.rejected)
    np.testing.assert_array_equal(fleet.predicted_means, r.predicted_means)


def test_store_means_and_no_gate():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(300), 10.0, seed=8)
    where = np.zeros(data.y.shape, dtype=bool)
    where[[100, 200]] = True
    y_out, _, _ = _plant(model, data.y, data.u, 10.0, 0.2, where)
    full = xhat.kalman_filter(model, y_out, data.u, x0=10.0, P0=0.2, gate=LEVEL)
    means = xhat.kalman_filter(model, y_out, data.u, x0=10.0, P0=0.2, gate=LEVEL,
                               store="means")
    np.testing.assert_array_equal(means.predicted_means, full.predicted_means)
    np.testing.assert_array_equal(means.filtered_means, full.filtered_means)
    np.testing.assert_array_equal(means.rejected, full.rejected)
    assert means.log_likelihood == full.log_likelihood
    assert means.predicted_covariances is None and means.innovations is None
    # without a gate: no rejected field, and gate_by alone changes nothing
    plain = xhat.kalman_filter(model, y_out, data.u, x0=10.0, P0=0.2)
    assert plain.rejected is None
    other = xhat.kalman_filter(model, y_out, data.u, x0=10.0, P0=0.2, gate_by="component")
    assert other.rejected is None
    np.testing.assert_array_equal(other.predicted_means, plain.predicted_means)
    assert other.log_likelihood == plain.log_likelihood


def test_smoother_gates_in_its_forward_filter():
    model = _model_2x2()
    _, y, u = record(model, 200, seed=9)
    where = np.zeros(y.shape, dtype=bool)
    where[[60, 61, 140]] = True
    y_out, masked, _ = _plant(model, y, u, np.zeros(2), np.eye(2), where)
    s = xhat.rts_smoother(model, y_out, u, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL)
    ref = xhat.rts_smoother(model, masked, u, x0=np.zeros(2), P0=np.eye(2))
    np.testing.assert_array_equal(s.filter.rejected, where)
    _close(s.means, ref.means)
    _close(s.covariances, ref.covariances)
    # a batch: each series its own gaps
    y2 = np.stack([y_out, y])
    sb = xhat.rts_smoother(model, y2, u, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL)
    ref2 = xhat.rts_smoother(model, np.stack([masked, y]), u, x0=np.zeros(2), P0=np.eye(2))
    _close(sb.means, ref2.means)
    _close(sb.covariances, ref2.covariances)
    assert not sb.filter.rejected[1].any()


def test_mhe_with_a_gate_is_the_gated_filter_unconstrained():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(120), 10.0, seed=6)
    where = np.zeros(data.y.shape, dtype=bool)
    where[[3, 40, 41, 90]] = True
    y_out, _, _ = _plant(model, data.y, data.u, 10.0, 0.2, where)
    kf = xhat.kalman_filter(model, y_out, data.u, x0=10.0, P0=0.2, gate=LEVEL)
    mhe = xhat.MovingHorizonEstimator(model, 8, x0=10.0, P0=0.2, gate=LEVEL)
    r = mhe.run(y_out, data.u)
    np.testing.assert_array_equal(r.rejected, where)
    np.testing.assert_allclose(r.means, kf.predicted_means, rtol=0, atol=1e-9)
    # streaming: the same, sample by sample
    est = []
    for k in range(40):
        est.append(mhe.update(y_out[k], data.u[k]))
        assert bool(mhe.last_rejected[0]) == where[k, 0]
    np.testing.assert_allclose(np.array(est), kf.predicted_means[1:41], rtol=0, atol=1e-9)
    # no gate: no rejected field
    assert xhat.MovingHorizonEstimator(model, 8, x0=10.0, P0=0.2).run(
        y_out, data.u).rejected is None


def test_mhe_gate_two_outputs_by_component():
    model = _model_2x2()
    _, y, u = record(model, 80, seed=12)
    where = np.zeros(y.shape, dtype=bool)
    where[[10, 50], [0, 1]] = True
    y_out, _, _ = _plant(model, y, u, np.zeros(2), np.eye(2), where)
    kf = xhat.kalman_filter(model, y_out, u, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL,
                            gate_by="component")
    r = xhat.MovingHorizonEstimator(model, 6, x0=np.zeros(2), P0=np.eye(2), gate=LEVEL,
                                    gate_by="component").run(y_out, u)
    np.testing.assert_array_equal(r.rejected, where)
    np.testing.assert_array_equal(kf.rejected, where)
    np.testing.assert_allclose(r.means, kf.predicted_means, rtol=0, atol=1e-8)


def test_time_varying_model():
    rng = np.random.default_rng(3)
    N = 60
    C = (1.0 + 0.5 * rng.random(N)).reshape(N, 1, 1)
    model = xhat.LinearModel(0.9, 1.0, C, Q=0.1, R=0.1)
    data = xhat.simulate(model, np.ones(N), 1.0, seed=1)
    where = np.zeros(data.y.shape, dtype=bool)
    where[[10, 45]] = True
    y_out, masked, ref = _plant(model, data.y, data.u, 1.0, 0.5, where)
    r = xhat.kalman_filter(model, y_out, data.u, x0=1.0, P0=0.5, gate=LEVEL)
    np.testing.assert_array_equal(r.rejected, where)
    _same_filter(r, ref)
    s = xhat.rts_smoother(model, y_out, data.u, x0=1.0, P0=0.5, gate=LEVEL)
    _close(s.means, xhat.rts_smoother(model, masked, data.u, x0=1.0, P0=0.5).means)
    np.testing.assert_array_equal(s.filter.rejected, where)


@pytest.mark.parametrize("gate", [0, 1, 1.0, -0.1, 1.5, np.nan, "0.9", True, [0.9]])
def test_bad_gate_level(gate):
    model = xhat.tank()
    y, u = np.full(5, 2.0), np.ones(5)
    with pytest.raises(xhat.ShapeError, match="gate"):
        xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, gate=gate)
    with pytest.raises(xhat.ShapeError, match="gate"):
        xhat.rts_smoother(model, y, u, x0=10.0, P0=0.2, gate=gate)
    with pytest.raises(xhat.ShapeError, match="gate"):
        xhat.MovingHorizonEstimator(model, 3, x0=10.0, P0=0.2, gate=gate)


def test_bad_gate_by_and_method():
    model = xhat.tank()
    y, u = np.full(5, 2.0), np.ones(5)
    for gate in (None, 0.99):
        with pytest.raises(xhat.ShapeError, match="gate_by"):
            xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, gate=gate, gate_by="samples")
        with pytest.raises(xhat.ShapeError, match="gate_by"):
            xhat.rts_smoother(model, y, u, x0=10.0, P0=0.2, gate=gate, gate_by=1)
        with pytest.raises(xhat.ShapeError, match="gate_by"):
            xhat.MovingHorizonEstimator(model, 3, x0=10.0, P0=0.2, gate=gate, gate_by="all")
    with pytest.raises(xhat.ShapeError, match="square_root"):
        xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, gate=0.99, method="square_root")
    r = xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, gate=0.99)
    with pytest.raises(xhat.ShapeError, match="rejected"):
        nis(r.innovations, r.innovation_covariances, rejected=r.rejected.astype(int))
    with pytest.raises(xhat.ShapeError, match="rejected"):
        nis(r.innovations, r.innovation_covariances, rejected=np.zeros(4, dtype=bool))


def _fitted_R(y, u, gate):
    """R of the tank by maximum likelihood over log R (Q held), and the standard error of
    log R from the curvature of the log-likelihood there (the observed information)."""
    def loglik(log_r):
        m = xhat.tank(R=float(np.exp(log_r)))
        return xhat.kalman_filter(m, y, u, x0=10.0, P0=0.2, gate=gate,
                                  store="means").log_likelihood

    best = scipy.optimize.minimize_scalar(lambda a: -loglik(a), bounds=(np.log(1e-3),
                                          np.log(10.0)), method="bounded",
                                          options={"xatol": 1e-5})
    h = 0.05
    curvature = (loglik(best.x + h) - 2 * loglik(best.x) + loglik(best.x - h)) / h**2
    return float(best.x), float(1.0 / np.sqrt(-curvature))


def test_showcase_fitted_R_is_right_with_the_gate_and_wrong_without():
    model = xhat.tank()  # R = 0.1
    data = xhat.simulate(model, np.ones(1000), 10.0, seed=21)
    where = np.zeros(data.y.shape, dtype=bool)
    where[[100, 300, 301, 600, 900]] = True
    y_out, _, _ = _plant(model, data.y, data.u, 10.0, 0.2, where)
    true = np.log(0.1)
    gated, se = _fitted_R(y_out, data.u, 0.9999)
    plain, _ = _fitted_R(y_out, data.u, None)
    assert abs(gated - true) < 4 * se, (np.exp(gated), se)
    assert plain - true > 10 * se, (np.exp(plain), se)
    r = xhat.kalman_filter(xhat.tank(R=float(np.exp(gated))), y_out, data.u, x0=10.0,
                           P0=0.2, gate=0.9999)
    assert r.rejected[where].all()


def test_gate_with_priors():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(50), 10.0, seed=1)
    with pytest.raises(xhat.ShapeError, match="diffuse"):
        xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0="diffuse", gate=0.999)
    with pytest.raises(xhat.ShapeError, match="diffuse"):
        xhat.rts_smoother(model, data.y, data.u, x0=10.0, P0="diffuse", gate=0.999)
    # a stationary prior is a proper one: gated as any P0
    r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0="stationary", gate=0.999)
    P = xhat.priors.resolve_prior(model, 10.0, "stationary", data.y, data.u)[1]
    ref = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=P, gate=0.999)
    np.testing.assert_array_equal(r.predicted_means, ref.predicted_means)


def test_dask_batch_is_the_in_memory_gated_run():
    da = pytest.importorskip("dask.array")
    model = xhat.tank()
    y = np.stack([xhat.simulate(model, np.ones(200), 10.0, seed=s).y for s in range(4)])
    y[1, 50] += 5.0
    y[3, 120] += 5.0
    ref = xhat.kalman_filter(model, y, np.ones(200), x0=10.0, P0=0.2, gate=LEVEL)
    r = xhat.kalman_filter(model, da.from_array(y, chunks=(2, 200, 1)), np.ones(200),
                           x0=10.0, P0=0.2, gate=LEVEL)
    np.testing.assert_array_equal(r.rejected.compute(), ref.rejected)
    np.testing.assert_array_equal(r.predicted_means.compute(), ref.predicted_means)
    assert ref.rejected.sum() == 2 and ref.rejected[1, 50, 0] and ref.rejected[3, 120, 0]
