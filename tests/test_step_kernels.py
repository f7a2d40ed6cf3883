"""One kernel layer reads "matrix at step k": a constant matrix as (1, ., .), a per-step one as
(N, ., .). The time-invariant and time-varying estimators share each recursion."""

import numpy as np
import pytest
from systems import random_model, record

from xhat import _filter_kernels, _kernels, _large_kernels, _varying_kernels
from xhat._kernels import as_steps


def _copies(X, N):
    """N identical steps of a constant matrix: per-step data the kernel must read at k."""
    return np.ascontiguousarray(np.broadcast_to(X, (N, *X.shape)))


def _covariances(kernel, mats, P0, observed, last, N, n, p):
    bufs = [np.full((N + 1, n, n), 7.0), np.full((N, n, n), 7.0), np.full((N, n, p), 7.0),
            np.full((N, n, p), 7.0), np.full((N, p, p), 7.0), np.full((N, p, p), 7.0),
            np.full(N, 7.0)]
    return kernel(*mats, P0, observed, last, N, *bufs), bufs


def _same_bits(a, b):
    return a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("kernel, n, p", [(_filter_kernels.covariance_pass, 3, 2),
                                          (_large_kernels.covariance_pass, 9, 4)])
def test_per_step_matrices_run_every_step_of_the_constant_recursion(kernel, n, p):
    # the same recursion: constant (2-D) matrices stop at convergence; the same matrices given
    # per step are a time-varying model, which runs every step, through the same steps
    rng = np.random.default_rng(n)
    model = random_model(rng, n, p, 0)
    N = 400
    mats = (model.A, model.C, model.Qx, model.Ry, model.Sxy)
    observed = np.ones((0, p), dtype=bool)
    P0 = np.eye(n) * 2.0
    (K, failed), const = _covariances(kernel, mats, P0, observed, -1, N, n, p)
    assert failed == -1 and 0 < K < N
    (K2, failed2), steps = _covariances(kernel, [_copies(X, N) for X in mats], P0, observed,
                                        -1, N, n, p)
    assert failed2 == -1 and K2 == N
    for a, b in zip(const, steps, strict=True):
        if kernel is _filter_kernels.covariance_pass:
            assert _same_bits(a[:K], b[:K])
        else:  # BLAS may round a product of another array's alignment differently
            np.testing.assert_allclose(b[:K], a[:K], rtol=1e-14, atol=0)


def test_a_constant_matrix_as_one_step_is_the_time_invariant_run_bit_for_bit():
    # (1, ., .) matrices: no copy per step, the same bits as 2-D ones, and the same stop
    rng = np.random.default_rng(4)
    n, p, N = 4, 2, 300
    model = random_model(rng, n, p, 1)
    mats = (model.A, model.C, model.Qx, model.Ry, model.Sxy)
    observed = rng.random((N, p)) > 0.2
    last = int(np.flatnonzero(~observed.all(axis=1))[-1])
    P0 = np.eye(n)
    ret1, out1 = _covariances(_filter_kernels.covariance_pass_loops, mats, P0, observed, last,
                              N, n, p)
    ret2, out2 = _covariances(_filter_kernels.covariance_pass_steps,
                              [as_steps(X) for X in mats], P0, observed, last, N, n, p)
    assert ret1 == ret2
    assert all(_same_bits(a, b) for a, b in zip(out1, out2, strict=True))


def test_means_smoother_and_square_root_kernels_read_per_step_matrices():
    rng = np.random.default_rng(5)
    n, p, m, N = 4, 2, 1, 80
    model = random_model(rng, n, p, m)
    _, y, u = record(model, N, 6, missing=0.2)
    y[-1, 0] = np.nan  # a gap at the end: the recursion runs every step (K = N)
    P0, x0 = np.eye(n), np.zeros(n)
    observed = ~np.isnan(y)
    mats = (model.A, model.C, model.Qx, model.Ry, model.Sxy)
    (K, _), (Pp, Pf, G, M, _, W, logdet) = _covariances(
        _filter_kernels.covariance_pass, mats, P0, observed,
        int(np.flatnonzero(~observed.all(axis=1))[-1]), N, n, p)
    results = []
    for wrap in (lambda X: X, lambda X: _copies(X, N)):
        A, B, C, D = (wrap(X) for X in (model.A, model.B, model.C, model.D))
        xp, xf = np.empty((1, N + 1, n)), np.empty((1, N, n))
        innov, loglik = np.empty((1, N, p)), np.empty(1)
        _filter_kernels.means_pass(A, B, C, D, G, M, W, logdet, K, y[None], u[None], x0[None],
                                   xp, xf, innov, loglik, True)
        J, Ps = np.empty((N, n, n)), np.empty((N + 1, n, n))
        mask = np.where(np.isnan(y), np.nan, 0.0)
        assert _kernels.rts_covariances(A, wrap(model.C), wrap(model.Ry), wrap(model.Sxy),
                                        mask, Pp[:N + 1], Pf[:N], J, Ps, 1e-12) == -1
        noise = np.linalg.cholesky(np.block([[model.Ry, model.Sxy.T], [model.Sxy, model.Qx]]))
        sq = [np.empty(s) for s in ((N + 1, n), (N + 1, n, n), (N, n), (N, n, n), (N, n, p),
                                    (N, p), (N, p, p), (n, n))]
        ll, failed = _kernels.sqrt_kalman_loop(A, B, C, D, wrap(noise), y, u, x0,
                                               np.linalg.cholesky(P0), *sq)
        assert failed == -1
        results.append([xp, xf, innov, loglik, J, Ps, np.array(ll), *sq])
    for a, b in zip(*results, strict=True):
        assert _same_bits(a, b)


def test_the_time_varying_module_keeps_no_copy_of_the_recursions():
    for name in ("covariance_pass", "covariance_pass_large", "means_pass", "rts_covariances",
                 "sqrt_kalman_loop"):
        assert not hasattr(_varying_kernels, name), name


def test_rts_converged_stretches_are_copies_of_the_full_step():
    """A constant model's RTS pass copies a converged step instead of recomputing it: the
    same bits as the per-step route (which never takes the shortcut), with S and a gap early
    (the shortcut resumes after it)."""
    import xhat

    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    C = np.array([[1.0, 0.0], [0.5, 1.0]])
    m = xhat.LinearModel(A, None, C, Q=[[0.3, 0.05], [0.05, 0.2]], R=[[0.5, 0.1], [0.1, 0.4]],
                         S=[[0.05, 0.0], [0.0, 0.02]])
    y = xhat.simulate(m, 600, np.zeros(2), seed=1).y
    y[40, 0] = np.nan
    f = xhat.kalman_filter(m, y, x0=np.zeros(2), P0=np.eye(2))
    Pp, Pf = f.predicted_covariances, f.filtered_covariances
    N = len(y)
    out = []
    for per_step in (False, True):
        mats = [np.ascontiguousarray(np.broadcast_to(X, (N, *X.shape))) if per_step else X[None]
                for X in (m.A, m.C, m.Ry, m.Sxy)]
        J, Ps = np.empty((N, 2, 2)), np.empty((N + 1, 2, 2))
        assert _kernels.rts_covariances_steps(*mats, y, Pp, Pf, J, Ps, 1e-12) == -1
        out.append((J, Ps))
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
    # the shortcut did have converged stretches to copy
    assert sum(np.array_equal(Pf[k], Pf[k + 1]) for k in range(N - 1)) > N // 2


def test_rts_shortcut_with_s_also_needs_the_same_prediction_covariance():
    """With S, J[k] reads P(k|k-1) through the cross term: a step whose Pf[k], Pp[k+1] and
    pattern equal the next step's but whose Pp[k] does not is not a copy (the per-step route,
    which never copies, gives another J[k])."""
    import xhat

    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    C = np.array([[1.0, 0.0], [0.5, 1.0]])
    m = xhat.LinearModel(A, None, C, Q=[[0.3, 0.05], [0.05, 0.2]], R=[[0.5, 0.1], [0.1, 0.4]],
                         S=[[0.05, 0.0], [0.0, 0.02]])
    N = 300
    y = np.zeros((N, 2))
    f = xhat.kalman_filter(m, y, x0=np.zeros(2), P0=np.eye(2))
    Pp, Pf = f.predicted_covariances.copy(), f.filtered_covariances.copy()
    k = N // 2
    assert np.array_equal(Pf[k], Pf[k + 1]) and np.array_equal(Pp[k + 1], Pp[k + 2])
    Pp[k] *= 1.5  # only step k's cross term (and step k - 1's J) read it
    out = []
    for per_step in (False, True):
        mats = [np.ascontiguousarray(np.broadcast_to(X, (N, *X.shape))) if per_step else X[None]
                for X in (m.A, m.C, m.Ry, m.Sxy)]
        J, Ps = np.empty((N, 2, 2)), np.empty((N + 1, 2, 2))
        assert _kernels.rts_covariances_steps(*mats, y, Pp, Pf, J, Ps, 1e-12) == -1
        out.append((J, Ps))
    assert not np.array_equal(out[1][0][k], out[1][0][k + 1])
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
