"""Stacked generalized inverses and the smoother's gains through them (``_generalized``): the
same numbers as the one-matrix-at-a-time formulas they replace, step for step."""

import numpy as np
import pytest

import xhat
from xhat import _generalized
from xhat._validate import DEFINITE_RTOL


def _one(joint: np.ndarray) -> np.ndarray:
    """The generalized inverse as the smoother formed it for one matrix."""
    sd = np.sqrt(np.diag(joint))
    sd = np.where(sd > 0, sd, 1.0)
    X = np.linalg.pinv(joint / np.outer(sd, sd), rcond=DEFINITE_RTOL, hermitian=True) \
        / np.outer(sd, sd)
    return 0.5 * (X + X.T)


def _psd_stack(rng, K: int, d: int) -> np.ndarray:
    """Covariances of every rank from 0 to d, some with a zero variance, in mixed units."""
    out = np.empty((K, d, d))
    for k in range(K):
        F = rng.standard_normal((d, k % (d + 1)))
        if k % 3 == 0 and F.shape[1]:
            F[k % d] = 0.0  # a zero variance: a zero row and column
        scale = 10.0 ** rng.uniform(-4, 4, d)
        out[k] = (F @ F.T) * np.outer(scale, scale)
    return out


def test_stacked_equals_one_at_a_time():
    rng = np.random.default_rng(1)
    stack = _psd_stack(rng, 60, 5)
    got = _generalized.generalized_inverses(stack)
    for k in range(len(stack)):
        ref = _one(stack[k])
        np.testing.assert_allclose(got[k], ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_pieces_change_nothing(monkeypatch):
    stack = _psd_stack(np.random.default_rng(2), 50, 4)
    whole = _generalized.generalized_inverses(stack)
    monkeypatch.setattr(_generalized, "PIECE", 7)
    assert np.array_equal(_generalized.generalized_inverses(stack), whole)


def test_a_generalized_inverse_is_one():
    for joint in _psd_stack(np.random.default_rng(3), 20, 6):
        X = _generalized.generalized_inverse(joint)
        scale = max(np.abs(joint).max(), 1e-300)
        np.testing.assert_allclose(joint @ X @ joint, joint, atol=1e-9 * scale)


def test_padding_gives_the_kept_blocks_quadratic_form():
    rng = np.random.default_rng(4)
    d = 6
    stack = _psd_stack(rng, 80, d)
    kept = rng.random((80, d)) < 0.6
    kept[:, 0] = True
    W = _generalized.generalized_inverses(_generalized.padded(stack, kept))
    for k in range(len(stack)):
        z = rng.standard_normal(d) * np.sqrt(np.diag(stack[k]) + 1.0)
        o = np.flatnonzero(kept[k])
        ref = z[o] @ _one(stack[k][np.ix_(o, o)]) @ z[o]
        zp = np.where(kept[k], z, 0.0)
        assert zp @ W[k] @ zp == pytest.approx(ref, rel=1e-9, abs=1e-12 * abs(ref))


def _model(correlated: bool) -> xhat.LinearModel:
    rng = np.random.default_rng(5)
    n, p = 4, 2
    A = rng.standard_normal((n, n))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    g = rng.standard_normal((n, 1))
    C = rng.standard_normal((p, n))
    S = 0.1 * g @ rng.standard_normal((1, p)) if correlated else None
    return xhat.LinearModel(A, None, C, Q=g @ g.T, R=np.eye(p), S=S)


def _reference_gains(model, missing, Pp, Pf):
    """The gains and smoothed covariances of every step by the one-matrix formulas."""
    N, n = Pf.shape[:2]
    J = np.empty((N, n, n))
    Ps = np.empty((N + 1, n, n))
    for k in range(N):
        cross = Pf[k] @ model.A.T
        o = np.flatnonzero(~missing[k])
        if o.size and np.any(model.Sxy != 0):
            PC = Pp[k] @ model.C[o].T
            Re = model.C[o] @ PC + model.Ry[np.ix_(o, o)]
            cross -= PC @ np.linalg.solve(Re, model.Sxy[:, o].T)
        J[k] = cross @ _one(Pp[k + 1])
    Ps[N] = Pp[N]
    for k in range(N - 1, -1, -1):
        S = Pf[k] + J[k] @ (Ps[k + 1] - Pp[k + 1]) @ J[k].T
        Ps[k] = 0.5 * (S + S.T)
    return J, Ps


@pytest.mark.parametrize("correlated", [False, True])
@pytest.mark.parametrize("upto", [1, 3, 40])
def test_gains_equal_the_one_matrix_formulas(correlated, upto):
    """From any step on (the kernel's share) the stacked route gives the same gains."""
    model = _model(correlated)
    N = 40
    y = xhat.simulate(model, N, np.zeros(4), seed=6).y
    y[[2, 7, 8], 0] = np.nan
    y[8, 1] = np.nan
    f = xhat.kalman_filter(model, y, x0=np.zeros(4), P0=np.zeros((4, 4)))
    Pp, Pf = f.predicted_covariances, f.filtered_covariances
    missing = np.isnan(y)
    J_ref, Ps_ref = _reference_gains(model, missing, Pp, Pf)
    J = np.full_like(J_ref, np.nan)
    Ps = np.full_like(Ps_ref, np.nan)
    J[upto:], Ps[upto:] = J_ref[upto:], Ps_ref[upto:]
    _generalized.gains(model, missing, Pp, Pf, J, Ps, upto)
    scale = np.abs(Ps_ref).max()
    np.testing.assert_allclose(J, J_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Ps, Ps_ref, rtol=1e-9, atol=1e-12 * scale)


@pytest.mark.parametrize("correlated", [False, True])
def test_smoother_with_a_known_initial_state_equals_the_formulas(correlated):
    """P0 = 0 and noise through one input: the first predictions are singular, the rest not."""
    model = _model(correlated)
    N = 60
    y = xhat.simulate(model, N, np.zeros(4), seed=7).y
    y[5, 1] = np.nan
    s = xhat.rts_smoother(model, y, x0=np.zeros(4), P0=np.zeros((4, 4)))
    f = s.filter
    J, Ps = _reference_gains(model, np.isnan(y), f.predicted_covariances,
                             f.filtered_covariances)
    scale = np.abs(Ps).max()
    np.testing.assert_allclose(s.covariances, Ps, rtol=1e-9, atol=1e-12 * scale)
    xs = np.empty_like(f.predicted_means)
    xs[N] = f.predicted_means[N]
    for k in range(N - 1, -1, -1):
        xs[k] = f.filtered_means[k] + J[k] @ (xs[k + 1] - f.predicted_means[k + 1])
    np.testing.assert_allclose(s.means, xs, rtol=1e-9, atol=1e-9 * np.abs(xs).max())


def test_a_singular_model_costs_what_a_regular_one_does():
    """No step of a singular smoother runs in Python: 20000 steps take the same handful of
    stacked calls as 200 (counted, not timed)."""
    model = _model(False)
    calls = []
    inner = _generalized.generalized_inverses

    def counted(stack):
        calls.append(len(stack))
        return inner(stack)

    for N in (200, 20000):
        y = xhat.simulate(model, N, np.zeros(4), seed=8).y
        calls.clear()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(_generalized, "generalized_inverses", counted)
            xhat.batch_estimate(model, y, x0=np.zeros(4), P0=np.zeros((4, 4)))
        assert len(calls) <= 3, calls


def _near_eigenvector_model() -> xhat.LinearModel:
    """Noise along (almost) an eigenvector of A: the predicted covariance converges to one of
    condition about 1e10 in correlation units, between the inverse's acceptance and the
    generalized inverse's cut as they were (found by review)."""
    A = np.array([[0.473528, 0.23516], [-0.337734, -0.109272]])
    v = np.linalg.eig(A)[1][:, :1].real + 1e-4 * np.array([[1.0], [0.0]])
    return xhat.LinearModel(A, None, [[0.542162, -0.612359]], Q=0.34, R=0.3,
                            G=v / np.linalg.norm(v))


@pytest.mark.parametrize("P0", [np.zeros((2, 2)), 0.5 * np.eye(2)])
def test_an_ill_conditioned_prediction_takes_one_gain_either_way(P0):
    """Where the kernel inverts, the generalized inverse keeps every direction: the backward
    recursion no longer diverges (it reached 1e52 in 40 steps) and equals the posterior."""
    from tests.test_time_varying import dense_posterior

    model = _near_eigenvector_model()
    y = np.random.default_rng(0).normal(size=(40, 1))
    y[0] = np.nan
    X, cov = dense_posterior(model, y, np.zeros((40, 0)), np.zeros(2), P0)
    s = xhat.rts_smoother(model, y, x0=np.zeros(2), P0=P0)
    b = xhat.batch_estimate(model, y, x0=np.zeros(2), P0=P0)
    # the gain's inverse of a prediction of condition 3e9 (step 5, kept by both routes) still
    # costs digits: 5e-6 in the covariances with the definite prior (an inverse-free backward
    # pass would not; the divergence this guards against was 1e52)
    np.testing.assert_allclose(s.covariances, cov, atol=2e-5 if P0.any() else 1e-7)
    np.testing.assert_allclose(s.means, X, atol=1e-4)
    np.testing.assert_allclose(b.means, X, atol=1e-4)
