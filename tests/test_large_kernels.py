"""The covariance recursion of larger models through BLAS equals the small kernel's loops."""

import numpy as np
import pytest
from systems import random_model, record

import xhat
from xhat import _filter_kernels, _large_kernels
from xhat.kalman import LARGE


def _pass(kernel, model, P0, observed, N):
    n, p = model.n, model.p
    last = int(np.flatnonzero(~observed.all(axis=1))[-1]) if observed.size and \
        not observed.all() else -1
    out = dict(Pp=np.empty((N + 1, n, n)), Pf=np.empty((N, n, n)), G=np.empty((N, n, p)),
               M=np.empty((N, n, p)), Re=np.empty((N, p, p)), W=np.empty((N, p, p)),
               logdet=np.empty(N))
    K, failed = kernel(model.A, model.C, model.Qx, model.Ry, model.Sxy, P0, observed, last, N,
                       *out.values())
    return K, failed, {k: v[:K + (k == "Pp")] for k, v in out.items()}


@pytest.mark.parametrize("n, p, missing, cross", [(8, 3, 0.0, True), (9, 4, 0.3, True),
                                                  (12, 6, 0.2, False), (16, 1, 0.5, True)])
def test_the_blas_pass_is_the_loop_pass(n, p, missing, cross):
    rng = np.random.default_rng(n + p)
    model = random_model(rng, n, p, 0, cross=cross)
    N = 300
    observed = rng.random((N, p)) >= missing if missing else np.ones((0, p), dtype=bool)
    P0 = np.eye(n) * 3.0
    K1, f1, small = _pass(_filter_kernels.covariance_pass, model, P0, observed, N)
    K2, f2, large = _pass(_large_kernels.covariance_pass, model, P0, observed, N)
    assert f1 == f2 == -1
    K = min(K1, K2)  # convergence may be declared a step apart on round-off
    for key in small:
        a, b = small[key][:K], large[key][:K]
        scale = np.max(np.abs(a))
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * scale, err_msg=key)


def test_the_filter_of_a_large_model_with_gaps_is_the_square_root_filter():
    rng = np.random.default_rng(3)
    model = random_model(rng, 2 * LARGE, LARGE, 2)
    _, y, u = record(model, 200, 4, missing=0.25)
    x0, P0 = np.zeros(model.n), np.eye(model.n)
    std = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    sqrt = xhat.kalman_filter(model, y, u, x0=x0, P0=P0, method="square_root")
    for key in ("predicted_means", "filtered_means", "predicted_covariances",
                "filtered_covariances"):
        a, b = getattr(std, key), getattr(sqrt, key)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.max(np.abs(b)), err_msg=key)
    assert std.log_likelihood == pytest.approx(sqrt.log_likelihood, rel=1e-11)


def test_a_variance_lost_to_cancellation_stops_the_blas_pass_too():
    # a prior far larger than the noise, with an almost exact sensor of every state
    n = LARGE
    model = xhat.LinearModel(np.eye(n) * 0.5, None, np.eye(n), Q=np.eye(n) * 1e-30,
                             R=np.eye(n) * 1e-30)
    y = np.ones((5, n))
    with pytest.raises(xhat.NumericalError, match="square_root"):
        xhat.kalman_filter(model, y, x0=np.zeros(n), P0=np.eye(n) * 1e30)
    r = xhat.kalman_filter(model, y, x0=np.zeros(n), P0=np.eye(n) * 1e30, method="square_root")
    assert np.all(np.isfinite(r.filtered_means))


@pytest.mark.parametrize("n, p, missing, cross", [(8, 3, 0.0, True), (10, 4, 0.3, True),
                                                  (12, 2, 0.2, False)])
def test_the_blas_smoother_pass_is_the_loop_pass(n, p, missing, cross):
    from xhat import _kernels

    rng = np.random.default_rng(100 + n)
    model = random_model(rng, n, p, 0, cross=cross)
    N = 120
    _, y, _ = record(model, N, 5, missing=missing)
    f = xhat.kalman_filter(model, y, x0=np.zeros(n), P0=np.eye(n))
    Pp = np.ascontiguousarray(f.predicted_covariances)
    Pf = np.ascontiguousarray(f.filtered_covariances)
    mask = np.where(np.isnan(y), np.nan, 0.0)
    out = []
    for kernel in (_kernels.rts_covariances, _large_kernels.rts_covariances):
        J, Ps = np.empty((N, n, n)), np.empty((N + 1, n, n))
        assert kernel(model.A, model.C, model.Ry, model.Sxy, mask, Pp, Pf, J, Ps, 1e-10) == -1
        out.append((J, Ps))
    for a, b in zip(out[0], out[1], strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-11 * np.max(np.abs(a)))
    # a singular predicted covariance is reported, as by the loop kernel
    Pz = Pp.copy()
    Pz[5] = 0.0
    J, Ps = np.empty((N, n, n)), np.empty((N + 1, n, n))
    assert _large_kernels.rts_covariances(model.A, model.C, model.Ry, model.Sxy, mask, Pz, Pf,
                                          J, Ps, 1e-10) == 5


_MEANS_FROM = _large_kernels.MEANS_FROM


def _means_both_ways(monkeypatch, model, y, u, x0, **options):
    """The filter with a large model's converged tail through BLAS, and through the loops."""
    out = []
    for start in (_MEANS_FROM, 10**9):
        monkeypatch.setattr(_large_kernels, "MEANS_FROM", start)
        out.append(xhat.kalman_filter(model, y, u, x0=x0, P0=np.eye(model.n), **options))
    return out


@pytest.mark.parametrize("n, p, m, cross", [(12, 5, 2, True), (16, 8, 0, False),
                                            (20, 1, 3, True)])
def test_the_blas_tail_of_the_means_is_the_loop_tail(monkeypatch, n, p, m, cross):
    rng = np.random.default_rng(7 + n)
    model = random_model(rng, n, p, m, cross=cross)
    series = [record(model, 400, seed) for seed in range(3)]
    y = np.stack([s[1] for s in series])
    u = np.stack([s[2] for s in series]) if m else None
    x0 = rng.standard_normal((3, n))
    blas, loops = _means_both_ways(monkeypatch, model, y, u, x0)
    for key in ("predicted_means", "filtered_means", "innovations"):
        a, b = getattr(loops, key), getattr(blas, key)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * np.max(np.abs(a)), err_msg=key)
    np.testing.assert_allclose(blas.log_likelihood, loops.log_likelihood, rtol=1e-12)
    assert not np.array_equal(blas.filtered_means, loops.filtered_means)  # two routes ran
    # only the means kept: the same estimates without the innovations
    means, _ = _means_both_ways(monkeypatch, model, y, u, x0, store="means")
    np.testing.assert_array_equal(means.filtered_means, blas.filtered_means)


def test_a_gap_in_a_converged_tail_keeps_the_loops(monkeypatch):
    # gains that converged on a complete pattern, applied to a record with a late gap: the
    # loops skip the missing output, which the tail's matrix products cannot
    import importlib

    kalman = importlib.import_module("xhat.kalman")
    rng = np.random.default_rng(11)
    model = random_model(rng, 12, 4, 0)
    _, y, _ = record(model, 300, 2)
    y[250, 1] = np.nan
    cov = kalman.covariance_sequence(model, np.eye(12), np.ones((0, 4), dtype=bool), 300)
    assert cov.K < 250
    out = []
    for start in (_MEANS_FROM, 10**9):
        monkeypatch.setattr(_large_kernels, "MEANS_FROM", start)
        xp, xf = np.empty((1, 301, 12)), np.empty((1, 300, 12))
        loglik = np.empty(1)
        _filter_kernels.means_pass(model.A, model.B, model.C, model.D, cov.G, cov.M, cov.W,
                                   cov.logdet, cov.K, y[None], np.zeros((1, 300, 0)),
                                   np.zeros((1, 12)), xp, xf, np.empty((1, 0, 4)), loglik, True)
        out.append((xp, xf, loglik))
    for a, b in zip(*out, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.isfinite(out[0][0]))


def test_the_blas_smoother_pass_with_matrices_per_step_is_the_loop_pass():
    # a time-varying model of 9 states, with S and gaps: each step's own A, C, R and S
    from xhat import _kernels

    rng = np.random.default_rng(21)
    N, n, p = 80, 9, 3
    models = [random_model(rng, n, p, 0, cross=True) for _ in range(2)]
    pick = rng.integers(0, 2, N)
    mats = [np.ascontiguousarray(np.stack([getattr(models[i], name) for i in pick]))
            for name in ("A", "C", "Ry", "Sxy")]
    Q = np.stack([models[i].Qx for i in pick])  # each step's noise is one model's: PSD
    model = xhat.LinearModel(mats[0], None, mats[1], Q=Q, R=mats[2], S=mats[3])
    _, y, _ = record(models[0], N, 3, missing=0.2)
    f = xhat.kalman_filter(model, y, x0=np.zeros(n), P0=np.eye(n))
    Pp = np.ascontiguousarray(f.predicted_covariances)
    Pf = np.ascontiguousarray(f.filtered_covariances)
    mask = np.where(np.isnan(y), np.nan, 0.0)
    out = []
    for kernel in (_kernels.rts_covariances_steps, _large_kernels.rts_covariances_steps):
        J, Ps = np.empty((N, n, n)), np.empty((N + 1, n, n))
        assert kernel(*mats, mask, Pp, Pf, J, Ps, 1e-10) == -1
        out.append((J, Ps))
    for a, b in zip(out[0], out[1], strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-11 * np.max(np.abs(a)))


def test_matrices_in_fortran_order_run_through_blas():
    # a model built from DataFrames keeps Fortran-ordered matrices, and the steady filter's
    # gains are Fortran-ordered: the BLAS routes (covariances, the converged tail's means, the
    # smoother) must take them as the loops do
    import pandas as pd
    rng = np.random.default_rng(23)
    model = random_model(rng, 12, 3, 2)
    fortran = xhat.LinearModel(pd.DataFrame(model.A), pd.DataFrame(model.B),
                               pd.DataFrame(model.C), pd.DataFrame(model.D), Q=model.Q,
                               R=model.R, S=model.S)
    assert not fortran.C.flags.c_contiguous or not fortran.A.flags.c_contiguous
    _, y, u = record(model, 300, 4)
    x0, P0 = np.zeros(12), np.eye(12)
    for run in (lambda m: xhat.kalman_filter(m, y, u, x0=x0, P0=P0).filtered_means,
                lambda m: xhat.rts_smoother(m, y, u, x0=x0, P0=P0).means,
                lambda m: xhat.steady_state_filter(m, y, u, x0=x0).filtered_means):
        np.testing.assert_allclose(run(fortran), run(model), rtol=0, atol=1e-12)


def test_the_steady_filter_of_a_larger_model_is_the_loops_one(monkeypatch):
    rng = np.random.default_rng(29)
    model = random_model(rng, 16, 3, 1)
    _, y, u = record(model, 400, 5)
    out = []
    for start in (_MEANS_FROM, 10**9):
        monkeypatch.setattr(_large_kernels, "MEANS_FROM", start)
        out.append(xhat.steady_state_filter(model, y, u, x0=np.zeros(16)))
    for key in ("predicted_means", "filtered_means"):
        a, b = getattr(out[1], key), getattr(out[0], key)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * np.max(np.abs(a)), err_msg=key)
    np.testing.assert_allclose(out[0].log_likelihood, out[1].log_likelihood, rtol=1e-12)
