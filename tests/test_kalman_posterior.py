"""The Kalman filter is the exact Gaussian posterior: property tests against a dense route.

The reference stacks every random quantity of a record, ``z = (x0, w_0..w_{N-1}, v_0..v_{N-1})``
with its joint covariance (block diagonal except the ``S`` blocks between ``w_k`` and ``v_k``),
writes all states ``x_0..x_N`` and outputs ``y_0..y_{N-1}`` as linear maps of ``z`` plus the
known input contribution, and conditions the joint Gaussian with ``numpy.linalg`` on the
observed outputs. It shares no code with xhat's recursion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

import xhat

SETTINGS = settings(max_examples=40, deadline=None)

seeds = st.integers(0, 2**32 - 1)
states = st.integers(1, 6)
outputs = st.integers(1, 3)
inputs = st.integers(0, 2)
samples = st.integers(1, 8)
# spectral radius of A: stable and unstable (the latter detectable through a generic C)
radii = st.floats(0.3, 1.3)

POSTERIOR_RTOL = 1e-8


@dataclass
class System:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    x0: np.ndarray
    P0: np.ndarray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    def model(self) -> xhat.LinearModel:
        m = self.m
        return xhat.LinearModel(
            self.A, self.B if m else None, self.C, self.D if m else None,
            Q=self.Q, R=self.R, S=self.S if self.S.any() else None,
        )


def _spd(rng: np.random.Generator, k: int, floor: float) -> np.ndarray:
    G = rng.standard_normal((k, k))
    M = G @ G.T / k + floor * np.eye(k)
    return 0.5 * (M + M.T)


def random_system(
    rng: np.random.Generator, n: int, p: int, m: int, rho: float, *, cross: bool = True
) -> System:
    """A random model with A of spectral radius ``rho``, nonzero D and (if ``cross``) S.

    The noise covariance is one joint ``G G' / k + 0.1 I`` split into Q, S, R, so that
    ``[[Q, S], [S', R]]`` is positive definite and the Schur complements are >= 0.1 I.
    """
    A = rng.standard_normal((n, n))
    A *= rho / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((p, n))
    D = rng.standard_normal((p, m))
    J = _spd(rng, n + p, 0.1)
    Q, S, R = J[:n, :n].copy(), J[:n, n:].copy(), J[n:, n:].copy()
    if not cross:
        S = np.zeros((n, p))
    x0 = rng.standard_normal(n)
    P0 = _spd(rng, n, 0.1)
    return System(A, B, C, D, Q, R, S, x0, P0)


class DenseGaussian:
    """All states and outputs of a record as one joint Gaussian, conditioned by brute force."""

    def __init__(self, sys: System, u: np.ndarray, N: int) -> None:
        n, p = sys.n, sys.p
        nz = n + N * n + N * p
        self.N, self.n, self.p = N, n, p
        mz = np.zeros(nz)
        mz[:n] = sys.x0
        Sz = np.zeros((nz, nz))
        Sz[:n, :n] = sys.P0
        for k in range(N):
            wi = slice(n + k * n, n + (k + 1) * n)
            vi = slice(n + N * n + k * p, n + N * n + (k + 1) * p)
            Sz[wi, wi] = sys.Q
            Sz[vi, vi] = sys.R
            Sz[wi, vi] = sys.S
            Sz[vi, wi] = sys.S.T
        self.mz, self.Sz = mz, Sz
        # x_k = Tx[k] z + cx[k],  y_k = Ty[k] z + cy[k]
        Tx = np.zeros((N + 1, n, nz))
        cx = np.zeros((N + 1, n))
        Ty = np.zeros((N, p, nz))
        cy = np.zeros((N, p))
        Tx[0, :, :n] = np.eye(n)
        for k in range(N):
            Ty[k] = sys.C @ Tx[k]
            Ty[k, :, n + N * n + k * p: n + N * n + (k + 1) * p] += np.eye(p)
            cy[k] = sys.C @ cx[k] + sys.D @ u[k]
            Tx[k + 1] = sys.A @ Tx[k]
            Tx[k + 1, :, n + k * n: n + (k + 1) * n] += np.eye(n)
            cx[k + 1] = sys.A @ cx[k] + sys.B @ u[k]
        T = np.vstack([Tx.reshape((N + 1) * n, nz), Ty.reshape(N * p, nz)])
        c = np.concatenate([cx.reshape(-1), cy.reshape(-1)])
        self.T, self.c = T, c
        self.mean = T @ mz + c
        self.cov = T @ Sz @ T.T
        self.data = np.full(self.mean.shape, np.nan)

    def sample_outputs(self, rng: np.random.Generator) -> np.ndarray:
        z = self.mz + np.linalg.cholesky(self.Sz) @ rng.standard_normal(self.mz.size)
        return (self.T @ z + self.c)[(self.N + 1) * self.n:].reshape(self.N, self.p)

    def set_data(self, y: np.ndarray) -> None:
        self.data[(self.N + 1) * self.n:] = y.reshape(-1)

    def x(self, k: int) -> np.ndarray:
        return np.arange(k * self.n, (k + 1) * self.n)

    def y(self, k: int, comps: np.ndarray | None = None) -> np.ndarray:
        comps = np.arange(self.p) if comps is None else comps
        return (self.N + 1) * self.n + k * self.p + comps

    def observed_until(self, observed: np.ndarray, k: int) -> np.ndarray:
        """Indices of the observed outputs at times 0..k-1."""
        idx = [self.y(j, np.flatnonzero(observed[j])) for j in range(k)]
        return np.concatenate([np.zeros(0, dtype=int), *idx])

    def condition(self, target: np.ndarray, given_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean_t = self.mean[target]
        cov_tt = self.cov[np.ix_(target, target)]
        if given_.size == 0:
            return mean_t, cov_tt
        cov_gg = self.cov[np.ix_(given_, given_)]
        cov_tg = self.cov[np.ix_(target, given_)]
        gain = np.linalg.solve(cov_gg, cov_tg.T).T
        return (mean_t + gain @ (self.data[given_] - self.mean[given_]),
                cov_tt - gain @ cov_tg.T)

    def log_likelihood(self, observed: np.ndarray) -> float:
        idx = self.observed_until(observed, self.N)
        if idx.size == 0:
            return 0.0
        dist = multivariate_normal(mean=self.mean[idx], cov=self.cov[np.ix_(idx, idx)])
        return float(dist.logpdf(self.data[idx]))


def _assert_close(actual, desired, rtol: float, what: str, scale: float | None = None) -> None:
    """max |actual - desired| <= rtol * scale (scale: max |desired| unless given)."""
    actual = np.asarray(actual, dtype=float)
    desired = np.asarray(desired, dtype=float)
    assert actual.shape == desired.shape, f"{what}: shape {actual.shape} != {desired.shape}"
    if scale is None:
        scale = float(np.max(np.abs(desired), initial=0.0))
    err = float(np.max(np.abs(actual - desired), initial=0.0))
    assert err <= rtol * max(scale, 1e-300), f"{what}: error {err:.3g}, scale {scale:.3g}"


def _check_against_dense(sys: System, u, y, observed, rtol=POSTERIOR_RTOL) -> None:
    N, n, p = y.shape[0], sys.n, sys.p
    dense = DenseGaussian(sys, u, N)
    dense.set_data(np.where(observed, y, 0.0))
    y_in = np.where(observed, y, np.nan)
    r = xhat.kalman_filter(sys.model(), y_in, u if sys.m else None, x0=sys.x0, P0=sys.P0)
    assert r.predicted_means.shape == (N + 1, n)
    assert r.predicted_covariances.shape == (N + 1, n, n)
    assert r.filtered_means.shape == (N, n)
    assert r.filtered_covariances.shape == (N, n, n)

    def moments(k, until):
        return dense.condition(dense.x(k), dense.observed_until(observed, until))

    for k in range(N + 1):
        mean, cov = moments(k, k)
        scale = max(float(np.abs(mean).max()), float(np.sqrt(np.abs(cov).max())))
        _assert_close(r.predicted_means[k], mean, rtol, f"x({k}|{k - 1})", scale)
        _assert_close(r.predicted_covariances[k], cov, rtol, f"P({k}|{k - 1})")
    for k in range(N):
        mean, cov = moments(k, k + 1)
        scale = max(float(np.abs(mean).max()), float(np.sqrt(np.abs(cov).max())))
        _assert_close(r.filtered_means[k], mean, rtol, f"x({k}|{k})", scale)
        _assert_close(r.filtered_covariances[k], cov, rtol, f"P({k}|{k})")

    for k in range(N):
        past = dense.observed_until(observed, k)
        obs = np.flatnonzero(observed[k])
        # innovation and its covariance: y_k against its prediction from the past
        y_mean, y_cov = dense.condition(dense.y(k), past)
        _assert_close(r.innovation_covariances[k], y_cov, rtol, f"Re[{k}]")
        innov = np.where(observed[k], y[k] - y_mean, np.nan)
        np.testing.assert_array_equal(np.isnan(r.innovations[k]), ~observed[k])
        _assert_close(r.innovations[k, obs], innov[obs], rtol, f"e[{k}]",
                      float(np.sqrt(np.abs(y_cov).max())))
        # predictor gain: Cov(x_{k+1}, y_k,o | past) Cov(y_k,o | past)^-1, zero where missing
        target = np.concatenate([dense.x(k + 1), dense.y(k, obs)])
        _, joint = dense.condition(target, past)
        gain = np.zeros((n, p))
        if obs.size:
            gain[:, obs] = np.linalg.solve(joint[n:, n:], joint[n:, :n]).T
        _assert_close(r.gains[k], gain, rtol, f"L[{k}]", max(1.0, float(np.abs(gain).max())))

    ll = dense.log_likelihood(observed)
    assert abs(r.log_likelihood - ll) <= rtol * max(1.0, abs(ll)), (r.log_likelihood, ll)


@SETTINGS
@given(seed=seeds, n=states, p=outputs, m=inputs, N=samples, rho=radii)
def test_filter_is_the_exact_posterior(seed, n, p, m, N, rho):
    rng = np.random.default_rng(seed)
    sys = random_system(rng, n, p, m, rho)
    u = rng.standard_normal((N, m))
    y = DenseGaussian(sys, u, N).sample_outputs(rng)
    _check_against_dense(sys, u, y, np.ones((N, p), dtype=bool))


@SETTINGS
@given(seed=seeds, n=states, p=outputs, m=inputs, N=samples, rho=radii,
       missing=st.floats(0.0, 0.8))
def test_missing_data_is_conditioning_on_the_observed_entries(seed, n, p, m, N, rho, missing):
    rng = np.random.default_rng(seed)
    sys = random_system(rng, n, p, m, rho)
    u = rng.standard_normal((N, m))
    y = DenseGaussian(sys, u, N).sample_outputs(rng)
    observed = rng.random((N, p)) >= missing
    _check_against_dense(sys, u, y, observed)


def test_missing_data_examples():
    """Deterministic corner cases: everything missing, one whole sample missing."""
    rng = np.random.default_rng(7)
    sys = random_system(rng, 3, 2, 1, 1.1)
    u = rng.standard_normal((4, 1))
    y = DenseGaussian(sys, u, 4).sample_outputs(rng)
    _check_against_dense(sys, u, y, np.zeros((4, 2), dtype=bool))
    observed = np.ones((4, 2), dtype=bool)
    observed[1] = False
    observed[3, 0] = False
    _check_against_dense(sys, u, y, observed)


@SETTINGS
@given(seed=seeds, n=states, p=outputs, m=inputs, N=samples, rho=radii,
       missing=st.floats(0.0, 0.5))
def test_prediction_propagates_the_filtered_estimate_without_cross_covariance(
    seed, n, p, m, N, rho, missing
):
    """With S = 0: x(k+1|k) = A x(k|k) + B u(k) and P(k+1|k) = A P(k|k) A' + Q."""
    rng = np.random.default_rng(seed)
    sys = random_system(rng, n, p, m, rho, cross=False)
    u = rng.standard_normal((N, m))
    y = rng.standard_normal((N, p)) * 3.0
    y[rng.random((N, p)) < missing] = np.nan
    r = xhat.kalman_filter(sys.model(), y, u if m else None, x0=sys.x0, P0=sys.P0)
    expected = r.filtered_means @ sys.A.T + u @ sys.B.T
    _assert_close(r.predicted_means[1:], expected, 1e-10, "A x(k|k) + B u(k)",
                  max(1.0, float(np.abs(expected).max())))
    for k in range(N):
        P_next = sys.A @ r.filtered_covariances[k] @ sys.A.T + sys.Q
        _assert_close(r.predicted_covariances[k + 1], P_next, 1e-10, f"A P({k}|{k}) A' + Q")


def _detectability_margin(A: np.ndarray, C: np.ndarray) -> float:
    """Smallest singular value of [lam I - A; C] over the modes with |lam| >= 1 (PBH)."""
    n = A.shape[0]
    margins = [np.linalg.svd(np.vstack([lam * np.eye(n) - A, C]), compute_uv=False)[-1]
               for lam in np.linalg.eigvals(A) if abs(lam) >= 1.0 - 1e-6]
    return float(min(margins, default=np.inf))


def _steady(sys: System):
    """steady_state of a model that, checked independently, is detectable with margin.

    Q - S R^-1 S' >= 0.1 I by construction, so no unit-circle mode is undriven; detectability
    is checked by PBH here. steady_state must then succeed.
    """
    assume(_detectability_margin(sys.A, sys.C) > 1e-6)
    return xhat.steady_state(sys.model())


@SETTINGS
@given(seed=seeds, n=states, p=outputs, m=inputs, rho=radii, cross=st.booleans())
def test_time_varying_gain_converges_to_steady_state(seed, n, p, m, rho, cross):
    rng = np.random.default_rng(seed)
    sys = random_system(rng, n, p, m, rho, cross=cross)
    ss = _steady(sys)
    assert np.max(np.abs(ss.poles)) < 1.0
    # 2000 steps contract the covariance error by rho_cl^4000; ask for enough contraction
    assume(np.max(np.abs(ss.poles)) < 0.99)
    N = 2000
    u = np.zeros((N, m))
    r = xhat.kalman_filter(sys.model(), np.zeros((N, p)), u if m else None,
                           x0=sys.x0, P0=sys.P0)
    _assert_close(r.gains[-1], ss.L, 1e-9, "L[N-1] vs L_ss")
    _assert_close(r.predicted_covariances[-1], ss.P, 1e-9, "P[N] vs P_ss")
    _assert_close(r.filtered_covariances[-1], ss.Z, 1e-9, "P(N-1|N-1) vs Z_ss")
    # and the steady-state P is the DARE's fixed point
    Re = sys.C @ ss.P @ sys.C.T + sys.R
    G = sys.A @ ss.P @ sys.C.T + sys.S
    _assert_close(sys.A @ ss.P @ sys.A.T + sys.Q - G @ np.linalg.solve(Re, G.T), ss.P, 1e-10,
                  "DARE residual")


@SETTINGS
@given(seed=seeds, n=states, p=outputs, m=inputs, N=st.integers(1, 40), rho=radii,
       cross=st.booleans())
def test_estimator_system_matches_steady_state_filter(seed, n, p, m, N, rho, cross):
    rng = np.random.default_rng(seed)
    sys = random_system(rng, n, p, m, rho, cross=cross)
    ss = _steady(sys)
    model = sys.model()
    u = rng.standard_normal((N, m))
    y = rng.standard_normal((N, p)) * 2.0
    x0 = rng.standard_normal(n)
    r = xhat.steady_state_filter(model, y, u if m else None, x0=x0)

    delayed = xhat.kalman(model).simulate(u, y, x0)
    current = xhat.kalman(model, "current").simulate(u, y, x0)
    assert delayed.shape == current.shape == (N, p + n)
    scale = max(1.0, float(np.abs(r.predicted_means).max()))
    _assert_close(delayed[:, p:], r.predicted_means[:-1], 1e-10, "delayed x(k|k-1)", scale)
    _assert_close(delayed[:, :p], r.predicted_means[:-1] @ sys.C.T + u @ sys.D.T, 1e-10,
                  "delayed y(k|k-1)", scale)
    _assert_close(current[:, p:], r.filtered_means, 1e-10, "current x(k|k)", scale)
    _assert_close(current[:, :p], r.filtered_means @ sys.C.T + u @ sys.D.T, 1e-10,
                  "current y(k|k)", scale)

    # independently: the fixed-gain recursion written out
    x = x0.copy()
    for k in range(N):
        e = y[k] - sys.C @ x - sys.D @ u[k]
        _assert_close(r.predicted_means[k], x, 1e-10, f"x({k}|{k - 1})", scale)
        _assert_close(r.filtered_means[k], x + ss.M @ e, 1e-10, f"x({k}|{k})", scale)
        x = sys.A @ x + sys.B @ u[k] + ss.L @ e
    _assert_close(r.predicted_means[N], x, 1e-10, f"x({N}|{N - 1})", scale)


@SETTINGS
@given(seed=seeds, n=states, p=outputs, m=inputs, N=samples, rho=radii, cross=st.booleans())
def test_kalman_filter_started_at_steady_state_is_the_steady_state_filter(
    seed, n, p, m, N, rho, cross
):
    """P0 = P_ss is a fixed point of the Riccati recursion: both filters and likelihoods agree."""
    rng = np.random.default_rng(seed)
    sys = random_system(rng, n, p, m, rho, cross=cross)
    ss = _steady(sys)
    model = sys.model()
    u = rng.standard_normal((N, m))
    y = rng.standard_normal((N, p)) * 2.0
    uu = u if m else None
    fixed = xhat.steady_state_filter(model, y, uu, x0=sys.x0)
    varying = xhat.kalman_filter(model, y, uu, x0=sys.x0, P0=ss.P)
    scale = max(1.0, float(np.abs(varying.predicted_means).max()))
    _assert_close(fixed.predicted_means, varying.predicted_means, 1e-8, "x(k|k-1)", scale)
    _assert_close(fixed.filtered_means, varying.filtered_means, 1e-8, "x(k|k)", scale)
    _assert_close(fixed.predicted_covariances, varying.predicted_covariances, 1e-8, "P")
    _assert_close(fixed.filtered_covariances, varying.filtered_covariances, 1e-8, "Z")
    _assert_close(fixed.gains, varying.gains, 1e-8, "L", max(1.0, float(np.abs(ss.L).max())))
    assert fixed.log_likelihood == pytest.approx(varying.log_likelihood, rel=1e-8, abs=1e-8)
