"""Numerical robustness: square-root form, long runs, ill-conditioned problems, the DARE limit."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from systems import random_model, record

import xhat
from xhat.kalman import covariance_sequence

FIELDS = ["predicted_means", "predicted_covariances", "filtered_means", "filtered_covariances",
          "gains", "innovation_covariances"]


def _assert_valid_covariances(P, rtol=1e-12):
    np.testing.assert_array_equal(P, np.swapaxes(P, -1, -2))
    eig = np.linalg.eigvalsh(P)
    scale = np.max(np.abs(eig), axis=-1, keepdims=True)
    assert np.all(eig >= -rtol * scale), eig.min()


@pytest.mark.parametrize(("n", "p", "m", "missing"), [(1, 1, 1, 0.0), (3, 2, 2, 0.0),
                                                     (4, 3, 1, 0.3), (5, 2, 0, 0.1)])
def test_square_root_matches_standard(n, p, m, missing):
    rng = np.random.default_rng(n)
    model = random_model(rng, n, p, m, radius=1.1)
    _, y, u = record(model, 80, seed=3, missing=missing)
    a = xhat.kalman_filter(model, y, u, x0=np.zeros(n), P0=np.eye(n))
    b = xhat.kalman_filter(model, y, u, x0=np.zeros(n), P0=np.eye(n), method="square_root")
    for f in FIELDS:
        ref = getattr(a, f)
        np.testing.assert_allclose(getattr(b, f), ref, atol=1e-10 * max(1, np.abs(ref).max()),
                                   err_msg=f)
    np.testing.assert_array_equal(np.isnan(a.innovations), np.isnan(b.innovations))
    assert b.log_likelihood == pytest.approx(a.log_likelihood, rel=1e-10)


def _ill_conditioned():
    # Q = 0, a prior of 1e12 and a sensor of variance 1e-12: the covariance collapses by 24
    # orders of magnitude in the first steps, and the second output barely sees the last state.
    A = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 1.0]]
    C = [[1.0, 0.0, 0.0], [0.0, 1.0, 1e-7]]
    return xhat.LinearModel(A, None, C, Q=np.zeros((3, 3)), R=1e-12 * np.eye(2))


def test_square_root_survives_where_the_standard_form_breaks_down():
    model = _ill_conditioned()
    data = xhat.simulate(model, 200, np.ones(3), seed=1)
    with pytest.raises(xhat.NumericalError, match="square_root"):
        xhat.kalman_filter(model, data.y, x0=np.zeros(3), P0=1e12 * np.eye(3))
    r = xhat.kalman_filter(model, data.y, x0=np.zeros(3), P0=1e12 * np.eye(3),
                           method="square_root")
    _assert_valid_covariances(r.predicted_covariances)
    _assert_valid_covariances(r.filtered_covariances)
    # and the estimates are right: noise-free dynamics, a nearly exact sensor
    np.testing.assert_allclose(r.filtered_means[-1], data.x[-2], atol=1e-5)
    assert np.all(np.isfinite(r.predicted_means))


def test_huge_prior_with_precise_sensor_stays_positive_semidefinite():
    # The Joseph form stays semi-definite here but its variances are up to 75 % wrong (checked
    # against a 60-digit recursion): it must say so, and the square-root form is exact.
    model = xhat.LinearModel([[1, 1], [0, 1]], None, [[1, 0]], Q=np.zeros((2, 2)), R=1e-12)
    data = xhat.simulate(model, 100, np.ones(2), seed=1)
    with pytest.raises(xhat.NumericalError, match=r"lost definiteness at sample 1.*square_root"):
        xhat.kalman_filter(model, data.y, x0=np.zeros(2), P0=1e12 * np.eye(2))
    r = xhat.kalman_filter(model, data.y, x0=np.zeros(2), P0=1e12 * np.eye(2),
                           method="square_root")
    _assert_valid_covariances(r.predicted_covariances, rtol=1e-9)
    np.testing.assert_allclose(r.filtered_means[-1], data.x[-2], atol=1e-4)
    exact = _exact_covariances(model, 1e12 * np.eye(2), 100)
    sd = np.sqrt(np.einsum("kii,kjj->kij", exact, exact))
    assert np.max(np.abs(r.predicted_covariances - exact) / sd) < 1e-12


def _exact_covariances(model, P0, N):
    """The predicted covariances P[0..N] by the plain recursion in 60-digit arithmetic."""
    import mpmath as mp

    with mp.workdps(60):
        A, C, Q, R, P = (mp.matrix(np.asarray(x).tolist()) for x in
                         (model.A, model.C, model.Q, model.R, P0))
        out = []
        for _ in range(N + 1):
            out.append(np.array(P.tolist(), dtype=float))
            M = P * C.T * mp.inverse(C * P * C.T + R)
            P = A * (P - M * C * P) * A.T + Q
    return np.array(out)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_standard_form_never_returns_a_covariance_it_lost(seed):
    """Huge priors, almost exact sensors, Q = 0: the standard recursion either raises (naming
    the square-root form) or its variances are right to 1e-6 against a 60-digit recursion."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    p = int(rng.integers(1, n + 1))
    A = rng.normal(size=(n, n))
    A *= 0.95 / max(abs(np.linalg.eigvals(A)))
    model = xhat.LinearModel(A, None, rng.normal(size=(p, n)), Q=np.zeros((n, n)),
                             R=10.0 ** -rng.uniform(0, 14) * np.eye(p))
    P0 = 10.0 ** rng.uniform(0, 14) * np.eye(n)
    y = rng.normal(size=(12, p))
    exact = np.diagonal(_exact_covariances(model, P0, 12), axis1=1, axis2=2)
    try:
        r = xhat.kalman_filter(model, y, x0=np.zeros(n), P0=P0)
    except xhat.NumericalError as exc:
        assert "square_root" in str(exc)
    else:
        got = np.diagonal(r.predicted_covariances, axis1=1, axis2=2)
        assert np.max(np.abs(got - exact) / exact) < 1e-6


def test_long_run_keeps_covariances_valid_and_lands_on_the_dare():
    rng = np.random.default_rng(21)
    model = random_model(rng, 3, 2, 1, radius=0.99)
    u = np.zeros((1_000_000, 1))
    data = xhat.simulate(model, u, np.zeros(3), seed=2)
    r = xhat.kalman_filter(model, data.y, u, x0=np.zeros(3), P0=100 * np.eye(3))
    _assert_valid_covariances(r.predicted_covariances[::997])
    _assert_valid_covariances(r.filtered_covariances[::997])
    ss = xhat.steady_state(model)
    np.testing.assert_allclose(r.predicted_covariances[-1], ss.P, rtol=1e-12,
                               atol=1e-12 * np.abs(ss.P).max())
    np.testing.assert_allclose(r.gains[-1], ss.L, rtol=1e-11, atol=1e-12 * np.abs(ss.L).max())


@pytest.mark.parametrize("seed", range(6))
def test_converged_runs_equal_the_dare_solution(seed):
    rng = np.random.default_rng(seed)
    n, p = int(rng.integers(1, 6)), int(rng.integers(1, 4))
    model = random_model(rng, n, p, 1, radius=float(rng.uniform(0.3, 1.3)))
    ss = xhat.steady_state(model)
    if np.max(np.abs(ss.poles)) > 0.95:
        pytest.skip("slow convergence: the comparison would need too many steps")
    _, y, u = record(model, 1500, seed=seed)
    r = xhat.kalman_filter(model, y, u, x0=np.zeros(n), P0=np.eye(n))
    scale = np.abs(ss.P).max()
    np.testing.assert_allclose(r.predicted_covariances[-1], ss.P, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(r.filtered_covariances[-1], ss.Z, rtol=1e-11, atol=1e-12 * scale)


def test_random_walk_without_noise_is_refused_by_everything_that_needs_the_steady_state():
    walk = xhat.LinearModel(1.0, None, 1.0, Q=0.0, R=1.0)
    for call in (lambda: xhat.steady_state(walk), lambda: xhat.kalman(walk),
                 lambda: xhat.steady_state_filter(walk, np.ones(3), x0=0.0),
                 lambda: xhat.lmi_gain(walk)):
        with pytest.raises(xhat.NotDetectableError, match="unit circle"):
            call()
    # the time-varying filter is fine: it needs no steady state
    r = xhat.kalman_filter(walk, np.ones(3), x0=0.0, P0=1.0)
    assert np.all(np.diff(r.predicted_covariances[:, 0, 0]) < 0)


def test_ten_million_steps_with_recurring_gaps_keep_valid_covariances():
    # Gaps every 1000 samples keep the covariance moving, so the recursion is really run
    # over all 10^7 steps rather than stopped at convergence.
    N = 10_000_000
    model = xhat.tank()
    rng = np.random.default_rng(0)
    y = 2.0 + 0.3 * rng.standard_normal(N)
    y[::1000] = np.nan
    r = xhat.kalman_filter(model, y, np.ones(N), x0=10.0, P0=0.2)
    P = r.predicted_covariances[:, 0, 0]
    assert np.all(P > 0) and np.all(np.isfinite(P))
    assert np.all(r.filtered_covariances[:, 0, 0] > 0)
    ss = xhat.steady_state(model)
    # right after a gap the variance is the predicted one, just before the next it is P_ss
    assert P[999] == pytest.approx(ss.P[0, 0], rel=1e-12)
    assert P[N - 1] == pytest.approx(ss.P[0, 0], rel=1e-12)
    assert P[1001] > ss.P[0, 0]


@pytest.mark.parametrize(("n", "p"), [(1, 1), (4, 2)])
def test_stopping_the_covariance_recursion_at_convergence_changes_nothing(n, p):
    """A gap at the very last sample forbids the shortcut: that run is the plain recursion."""
    rng = np.random.default_rng(n)
    model = random_model(rng, n, p, 1, radius=0.9)
    _, y, u = record(model, 3000, seed=1)
    shortcut = xhat.kalman_filter(model, y, u, x0=np.zeros(n), P0=np.eye(n))
    assert covariance_sequence(model, np.eye(n), np.ones((0, p), bool), len(y)).K < 500
    y_plain = y.copy()
    y_plain[-1] = np.nan
    plain = xhat.kalman_filter(model, y_plain, u, x0=np.zeros(n), P0=np.eye(n))
    for f in ("predicted_means", "predicted_covariances", "filtered_means", "gains"):
        a, b = getattr(shortcut, f)[:-2], getattr(plain, f)[:-2]
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max(), err_msg=f)


def test_a_smoother_the_standard_filter_refuses_names_a_way_that_works():
    """rts_smoother has no ``method``: where the standard recursion runs out of digits its
    error names batch_estimate (it named method='square_root', which it does not take; found
    by review), and batch_estimate's estimate ends on the square-root filter's prediction."""
    model = xhat.LinearModel([[1, 1], [0, 1]], None, [[1, 0]], Q=1e-6 * np.eye(2), R=1e-10)
    y = xhat.simulate(model, 20, np.ones(2), seed=1).y
    P0 = 1e8 * np.eye(2)
    with pytest.raises(xhat.NumericalError, match="batch_estimate"):
        xhat.rts_smoother(model, y, x0=np.zeros(2), P0=P0)
    b = xhat.batch_estimate(model, y, x0=np.zeros(2), P0=P0)
    f = xhat.kalman_filter(model, y, x0=np.zeros(2), P0=P0, method="square_root")
    np.testing.assert_allclose(b.means[-1], f.predicted_means[-1], rtol=1e-9)
    np.testing.assert_allclose(b.covariances[-1], f.predicted_covariances[-1], rtol=1e-7)
