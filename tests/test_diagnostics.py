"""Consistency diagnostics: hand computations, scipy's distributions, and Monte Carlo runs that
a consistent filter passes and a mistuned one fails."""

import dataclasses

import numpy as np
import pytest
from scipy.stats import binom, chi2, norm
from scipy.stats import t as student_t

import xhat
from xhat.diagnostics import ConsistencyTest, coverage, nees, nis, whiteness

# ---------------------------------------------------------------------------------------------
# Hand computations


def _random_spd(rng, n, count=()):
    G = rng.standard_normal((*count, n, n))
    return G @ np.swapaxes(G, -1, -2) / n + 0.3 * np.eye(n)


def test_nees_equals_the_quadratic_form_and_chi_square_bounds():
    rng = np.random.default_rng(0)
    R, N, n = 5, 7, 3
    e = rng.standard_normal((R, N, n))
    P = _random_spd(rng, n, (R, N))
    q = np.einsum("...i,...i->...", e, np.linalg.solve(P, e[..., None])[..., 0])
    t = nees(e, P, confidence=0.9)
    assert t.name == "NEES" and t.statistic.shape == (N,)
    np.testing.assert_allclose(t.statistic, q.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(t.lower, chi2.ppf(0.05, R * n) / R, rtol=1e-12)
    np.testing.assert_allclose(t.upper, chi2.ppf(0.95, R * n) / R, rtol=1e-12)
    np.testing.assert_array_equal(t.dof, R * n)
    np.testing.assert_array_equal(t.expected, n)
    assert t.confidence == 0.9
    # every average over a choice of axes
    all_ = nees(e, P, axis=None, confidence=0.9)
    assert isinstance(all_.statistic, float) and isinstance(all_.dof, int)
    assert all_.statistic == pytest.approx(q.mean(), rel=1e-12)
    assert all_.lower == pytest.approx(chi2.ppf(0.05, R * N * n) / (R * N), rel=1e-12)
    assert all_.upper == pytest.approx(chi2.isf(0.05, R * N * n) / (R * N), rel=1e-12)
    per_run = nees(e, P, axis=-1)
    np.testing.assert_allclose(per_run.statistic, q.mean(axis=1), rtol=1e-12)
    both = nees(e, P, axis=(1, 0))
    assert both.statistic == pytest.approx(all_.statistic, rel=1e-12)
    single = nees(e[0], P[0])  # (N, n): the time-average of one run
    assert single.statistic == pytest.approx(q[0].mean(), rel=1e-12) and single.dof == N * n


def test_nees_two_samples_by_hand():
    t = nees([[1.0, 0.0], [0.0, 2.0]], np.eye(2))
    assert t.statistic == 2.5 and t.dof == 4 and t.expected == 2.0
    assert t.lower == pytest.approx(chi2.ppf(0.025, 4) / 2, rel=1e-14)
    assert t.upper == pytest.approx(chi2.ppf(0.975, 4) / 2, rel=1e-14)
    assert t.passed and t.outside == 0 and t.allowed == 0
    t = nees([[3.0, 0.0], [0.0, 4.0]], np.eye(2))  # average 12.5 > 5.57
    assert not t.passed and t.outside == 1


def test_covariances_broadcast_over_runs():
    rng = np.random.default_rng(1)
    e = rng.standard_normal((4, 6, 2))
    P = _random_spd(rng, 2, (6,))
    shared = nees(e, P)
    stacked = nees(e, np.broadcast_to(P, (4, 6, 2, 2)))
    np.testing.assert_allclose(shared.statistic, stacked.statistic, rtol=1e-13)
    constant = nees(e, P[0])
    np.testing.assert_allclose(constant.statistic,
                               nees(e, np.broadcast_to(P[0], (4, 6, 2, 2))).statistic,
                               rtol=1e-13)


def test_scalar_state_may_drop_the_last_axis():
    rng = np.random.default_rng(2)
    e = rng.standard_normal(9)
    var = rng.random(9) + 0.5
    ref = nees(e[:, None], var[:, None, None])
    for args in [(e, var), (e, var[:, None, None]), (e[:, None], var)]:
        t = nees(*args)
        assert t.statistic == pytest.approx(ref.statistic, rel=1e-14)
        assert t.statistic == pytest.approx(np.mean(e**2 / var), rel=1e-12)
    assert nees(e, 2.0).statistic == pytest.approx(np.mean(e**2) / 2, rel=1e-12)


def test_missing_components_use_the_sub_matrix_and_fewer_dof():
    P = np.array([[2.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 1.5]])
    e = np.array([[1.0, -1.0, 0.5],
                  [np.nan, 0.3, 2.0],     # components 1, 2 known
                  [np.nan, np.nan, np.nan],  # nothing known: skipped
                  [0.7, np.nan, np.nan]])
    t = nees(e, P, confidence=0.9)
    q0 = e[0] @ np.linalg.solve(P, e[0])
    q1 = e[1, 1:] @ np.linalg.solve(P[1:, 1:], e[1, 1:])
    q3 = e[3, 0] ** 2 / P[0, 0]
    assert t.statistic == pytest.approx((q0 + q1 + q3) / 3, rel=1e-12)
    assert t.dof == 3 + 2 + 1
    assert t.expected == pytest.approx(6 / 3)
    assert t.lower == pytest.approx(chi2.ppf(0.05, 6) / 3, rel=1e-12)
    assert t.upper == pytest.approx(chi2.ppf(0.95, 6) / 3, rel=1e-12)


def test_nis_with_missing_measurements_sums_the_observed_dof():
    rng = np.random.default_rng(3)
    N, p = 8, 2
    e = rng.standard_normal((N, p))
    S = _random_spd(rng, p, (N,))
    e[2, 0] = np.nan
    e[5] = np.nan
    t = nis(e, S, confidence=0.99)
    terms, dof = [], 0
    for k in range(N):
        seen = ~np.isnan(e[k])
        if seen.any():
            sub = S[k][np.ix_(seen, seen)]
            terms.append(e[k, seen] @ np.linalg.solve(sub, e[k, seen]))
            dof += int(seen.sum())
    assert t.name == "NIS"
    assert t.statistic == pytest.approx(np.mean(terms), rel=1e-12)
    assert t.dof == dof == 2 * N - 3
    assert t.upper == pytest.approx(chi2.isf(0.005, dof) / len(terms), rel=1e-12)
    # the same numbers through the per-time route (one run): axis 0 of a (1, N, p) stack
    per_time = nis(e[None], S[None])
    assert np.isnan(per_time.statistic[5]) and per_time.dof[5] == 0 and per_time.dof[2] == 1


def test_kalman_filter_innovations_with_gaps():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(60), 10.0, seed=4)
    y = data.y.copy()
    y[::7] = np.nan
    r = xhat.kalman_filter(model, y, data.u, x0=10.0, P0=0.2)
    t = nis(r.innovations, r.innovation_covariances)
    assert t.dof == 60 - len(y[::7])


def test_replicates_bounds_by_hand():
    rng = np.random.default_rng(5)
    R, N = 6, 4
    e = rng.standard_normal((R, N, 1)) * 1.3
    var = np.full((N, 1, 1), 1.0)
    t = nees(e, var, axis=None, method="replicates", confidence=0.9)
    q = e[..., 0] ** 2
    dev = q.sum(axis=1) - N  # each run's sum minus its expectation
    half = student_t.ppf(0.95, R - 1) * np.sqrt(R * dev.var(ddof=1))
    assert t.statistic == pytest.approx(q.mean(), rel=1e-12)
    assert t.lower == pytest.approx((R * N - half) / (R * N), rel=1e-12)
    assert t.upper == pytest.approx((R * N + half) / (R * N), rel=1e-12)
    assert t.dof == R * N
    with pytest.raises(xhat.XhatError, match=r"\baxis\b"):
        nees(e, var, axis=1, method="replicates")


def test_whiteness_by_hand():
    e = np.array([1.0, -2.0, 0.5, 1.5, -1.0, 0.25, 2.0])
    t = whiteness(e, lags=3, confidence=0.9)
    N = len(e)
    den = np.sum(e**2)
    z = norm.ppf(0.95)
    assert t.name == "whiteness" and t.statistic.shape == (3, 1)
    for lag in (1, 2, 3):
        assert t.statistic[lag - 1, 0] == pytest.approx(np.sum(e[:-lag] * e[lag:]) / den,
                                                        rel=1e-13)
        sd = np.sqrt((N - lag) / (N * (N + 2)))
        assert t.upper[lag - 1, 0] == pytest.approx(z * sd, rel=1e-13)
        assert t.lower[lag - 1, 0] == pytest.approx(-z * sd, rel=1e-13)
        assert t.dof[lag - 1, 0] == N - lag
    np.testing.assert_array_equal(t.expected, 0.0)


def test_whiteness_pools_runs_and_skips_missing_pairs():
    rng = np.random.default_rng(6)
    e = rng.standard_normal((3, 10, 2))
    e[1, 4, 0] = np.nan
    t = whiteness(e, lags=2)
    for j in range(2):
        x = e[..., j]
        seen = ~np.isnan(x)
        x0 = np.where(seen, x, 0.0)
        n0 = seen.sum()
        for lag in (1, 2):
            num = np.sum(x0[:, :-lag] * x0[:, lag:])
            pairs = np.sum(seen[:, :-lag] & seen[:, lag:])
            assert t.statistic[lag - 1, j] == pytest.approx(num / np.sum(x0**2), rel=1e-13)
            assert t.dof[lag - 1, j] == pairs
            assert t.upper[lag - 1, j] == pytest.approx(
                norm.ppf(0.975) * np.sqrt(pairs / (n0 * (n0 + 2))), rel=1e-13)
    assert t.dof[0, 0] == 3 * 9 - 2 and t.dof[0, 1] == 3 * 9


def test_whiteness_with_covariances_whitens_each_sample():
    rng = np.random.default_rng(7)
    N, p = 30, 2
    S = _random_spd(rng, p, (N,))
    e = rng.standard_normal((N, p))
    L = np.linalg.cholesky(S)
    white = np.linalg.solve(L, e[..., None])[..., 0]
    got = whiteness(e, S, lags=4)
    ref = whiteness(white, lags=4)
    np.testing.assert_allclose(got.statistic, ref.statistic, rtol=1e-12)
    np.testing.assert_array_equal(got.upper, ref.upper)


def test_whiteness_variance_is_exact_for_white_noise():
    # the bound's variance n_l / (n_0 (n_0 + 2)) against 4000 short white series
    rng = np.random.default_rng(8)
    N, lags, runs = 15, 3, 4000
    rho = np.array([whiteness(rng.standard_normal(N), lags=lags).statistic[:, 0]
                    for _ in range(runs)])
    expected = (N - np.arange(1, lags + 1)) / (N * (N + 2))
    # sample variance of 4000 draws: relative sd about sqrt(2 / 4000) = 2.2 %, plus kurtosis
    np.testing.assert_allclose(rho.var(axis=0), expected, rtol=0.1)
    assert np.all(np.abs(rho.mean(axis=0)) < 4 * np.sqrt(expected / runs))
    # and the 95 % bounds hold about 95 % of the draws
    outside = np.mean(np.abs(rho) > norm.ppf(0.975) * np.sqrt(expected))
    assert abs(outside - 0.05) < 4 * np.sqrt(0.05 * 0.95 / runs)


def test_coverage_by_hand():
    truth = np.array([0.0, 1.0, 2.0, 3.0, np.nan, 5.0])
    lo = np.array([-1.0, 1.0, 2.5, -np.inf, 0.0, 4.0])
    hi = np.array([1.0, 2.0, 3.0, 2.0, 1.0, np.inf])
    t = coverage(truth, lo, hi, level=0.8, confidence=0.9)  # inside: 0, 1 (end), 5
    assert t.name == "coverage" and t.statistic == pytest.approx(3 / 5)
    assert t.dof == 5 and t.expected == 0.8
    assert t.lower == binom.ppf(0.05, 5, 0.8) / 5 and t.upper == binom.isf(0.05, 5, 0.8) / 5


def test_coverage_axes_and_binomial_region():
    rng = np.random.default_rng(9)
    R, N, n = 300, 4, 2
    x = rng.standard_normal((R, N, n))
    z = norm.ppf(0.95)
    per = coverage(x, np.full_like(x, -z), np.full_like(x, z), level=0.9, confidence=0.99)
    assert per.statistic.shape == (N, n)
    inside = np.abs(x) <= z
    np.testing.assert_allclose(per.statistic, inside.mean(axis=0), rtol=1e-14)
    np.testing.assert_allclose(per.lower, binom.ppf(0.005, R, 0.9) / R)
    np.testing.assert_allclose(per.upper, binom.isf(0.005, R, 0.9) / R)
    # the region holds at least 99 % of the binomial mass
    k_lo, k_hi = binom.ppf(0.005, R, 0.9), binom.isf(0.005, R, 0.9)
    assert binom.cdf(k_hi, R, 0.9) - binom.cdf(k_lo - 1, R, 0.9) >= 0.99
    overall = coverage(x, np.full_like(x, -z), np.full_like(x, z), level=0.9, axis=None)
    assert overall.statistic == pytest.approx(inside.mean()) and overall.dof == R * N * n
    assert overall.passed


def test_the_count_of_outside_statistics_is_binomial():
    t = nees(np.zeros((1, 40, 1)), np.ones((40, 1, 1)), confidence=0.999)  # all NEES 0: outside
    assert t.outside == 40 and not t.passed
    assert t.allowed == binom.ppf(0.999, 40, 0.001)
    e = np.ones((1, 40, 1))
    e[0, 0, 0] = 0.0
    t = nees(e, np.ones((40, 1, 1)), confidence=0.999)  # one of 40 outside: still consistent
    assert t.outside == 1 and t.allowed == 1 and t.passed


def test_result_is_immutable():
    t = nees(np.ones((3, 2, 1)), np.ones((2, 1, 1)))
    assert isinstance(t, ConsistencyTest)
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.passed = False  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        t.statistic[0] = 3.0


# ---------------------------------------------------------------------------------------------
# Monte Carlo: 200 runs of 100 samples; honest priors, x[0] drawn from N(x0, P0) per run

RUNS, N = 200, 100
TIMES = [0, 1, 5, 20, 60, 99]
CONF = 0.999
# the fixed times are checked together: 99.9 % for the family (Bonferroni)
CONF_TIMES = 1 - (1 - CONF) / len(TIMES)


def _four_state(Q_scale: float = 1.0) -> xhat.LinearModel:
    rng = np.random.default_rng(42)
    A = rng.standard_normal((4, 4))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((4, 1))
    C = rng.standard_normal((2, 4))
    G = rng.standard_normal((4, 4))
    H = rng.standard_normal((2, 2))
    Q = G @ G.T / 4 + 0.1 * np.eye(4)
    R = H @ H.T / 2 + 0.1 * np.eye(2)
    return xhat.LinearModel(A, B, C, Q=Q_scale * Q, R=R)


SYSTEMS = {
    # name: (true model, filter's model with Q ten times too small, x0, P0, u)
    "tank": (xhat.tank(), xhat.tank(Q=0.01), np.array([10.0]), np.array([[0.2]]), np.ones(N)),
    "4x2": (_four_state(), _four_state(0.1), np.zeros(4), np.eye(4),
            np.sin(0.1 * np.arange(N))[:, None]),
}


def _monte_carlo(truth, filt, x0, P0, u, seed, runs=RUNS):
    rng = np.random.default_rng(seed)
    factor = np.linalg.cholesky(P0)
    keys = ("x", "xp", "Pp", "xf", "Pf", "e", "S", "lo", "hi")
    out = {k: [] for k in keys}
    for _ in range(runs):
        data = xhat.simulate(truth, u, x0 + factor @ rng.standard_normal(len(x0)), seed=rng)
        r = xhat.kalman_filter(filt, data.y, data.u, x0=x0, P0=P0)
        lo, hi = r.interval(0.95)
        for k, v in zip(keys, (data.x, r.predicted_means, r.predicted_covariances,
                               r.filtered_means, r.filtered_covariances, r.innovations,
                               r.innovation_covariances, lo, hi), strict=True):
            out[k].append(v)
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module", params=list(SYSTEMS))
def runs(request):
    truth, mistuned, x0, P0, u = SYSTEMS[request.param]
    return (_monte_carlo(truth, truth, x0, P0, u, seed=1),
            _monte_carlo(truth, mistuned, x0, P0, u, seed=2), request.param)


def _inside(t, index=()):
    stat = t.statistic[index] if index != () else t.statistic
    lo = t.lower[index] if index != () else t.lower
    hi = t.upper[index] if index != () else t.upper
    return bool(lo <= stat <= hi)


def test_consistent_filter_passes_nees(runs):
    mc = runs[0]
    for errors, covs in [(mc["x"] - mc["xp"], mc["Pp"]), (mc["x"][:, :-1] - mc["xf"], mc["Pf"])]:
        at = nees(errors, covs, confidence=CONF_TIMES)  # over the runs, exact chi2(RUNS n)
        for k in TIMES:
            assert _inside(at, k), (k, at.statistic[k], at.lower[k], at.upper[k])
        per_time = nees(errors, covs, confidence=CONF)
        assert per_time.passed, (per_time.outside, per_time.allowed)
        average = nees(errors, covs, axis=None, method="replicates", confidence=CONF)
        assert average.passed, (average.statistic, average.lower, average.upper)


def test_consistent_filter_passes_nis(runs):
    mc = runs[0]
    per_time = nis(mc["e"], mc["S"], confidence=CONF_TIMES)
    for k in TIMES:
        assert _inside(per_time, k), (k, per_time.statistic[k])
    for method in ("exact", "replicates"):  # innovations are white: chi2 holds over time too
        average = nis(mc["e"], mc["S"], axis=None, method=method, confidence=CONF)
        assert average.passed, (method, average.statistic, average.lower, average.upper)


def test_consistent_filter_passes_whiteness(runs):
    mc = runs[0]
    t = whiteness(mc["e"], mc["S"], lags=20, confidence=CONF)
    assert t.statistic.shape == (20, mc["e"].shape[-1])
    assert t.passed, (t.outside, t.allowed, t.statistic[:3])


def test_consistent_filter_covers_at_the_nominal_rate(runs):
    mc = runs[0]
    per_time = coverage(mc["x"], mc["lo"], mc["hi"], level=0.95, confidence=CONF_TIMES)
    for k in TIMES:
        assert np.all((per_time.lower[k] <= per_time.statistic[k])
                      & (per_time.statistic[k] <= per_time.upper[k])), k
    average = coverage(mc["x"], mc["lo"], mc["hi"], level=0.95, axis=None,
                       method="replicates", confidence=CONF)
    assert average.passed, (average.statistic, average.lower, average.upper)


def test_mistuned_filter_is_rejected(runs):
    _, mc, name = runs
    for errors, covs in [(mc["x"] - mc["xp"], mc["Pp"]), (mc["x"][:, :-1] - mc["xf"], mc["Pf"])]:
        for method in ("exact", "replicates"):
            t = nees(errors, covs, axis=None, method=method, confidence=CONF)
            assert t.statistic > t.upper, (method, t.statistic, t.upper)
        assert not nees(errors, covs, confidence=CONF).passed
    for method in ("exact", "replicates"):
        c = coverage(mc["x"], mc["lo"], mc["hi"], axis=None, method=method, confidence=CONF)
        assert c.statistic < c.lower, (method, c.statistic, c.lower)
        if name != "tank":  # the tank's NIS needs more runs: see the next test
            t = nis(mc["e"], mc["S"], axis=None, method=method, confidence=CONF)
            assert t.statistic > t.upper, (method, t.statistic, t.upper)
    assert not whiteness(mc["e"], mc["S"], confidence=CONF).passed


def _expected_nis(truth, filt, x0, P0, u):
    """E[average NIS] of a filter run on data from ``truth``: propagate the true error
    covariance through the filter's own gains, ``Pt <- F Pt F' + Q + L R L'``."""
    r = xhat.kalman_filter(filt, np.zeros((len(u), truth.p)), u, x0=x0, P0=P0)
    Pt, total = np.array(P0), 0.0
    for k in range(len(u)):
        L, S = r.gains[k], r.innovation_covariances[k]
        total += np.trace(np.linalg.solve(S, truth.C @ Pt @ truth.C.T + truth.R))
        F = truth.A - L @ truth.C
        Pt = F @ Pt @ F.T + truth.Q + L @ truth.R @ L.T
    return total / len(u)


def test_mistuned_tank_nis_is_rejected_with_1000_runs():
    # The tank measures c V with c = 0.1, so the state error is under 5 % of the innovation
    # variance: Q ten times too small raises the expected NIS only to 1.044, against a 99.9 %
    # bound of 1.033 for 200 runs of 100 (a coin flip); 1000 runs put the bound at 1.015.
    truth, mistuned, x0, P0, u = SYSTEMS["tank"]
    expected = _expected_nis(truth, mistuned, x0, P0, u)
    assert 1.04 < expected < 1.05
    assert _expected_nis(truth, truth, x0, P0, u) == pytest.approx(1.0, rel=1e-12)
    mc = _monte_carlo(truth, mistuned, x0, P0, u, seed=5, runs=1000)
    for method in ("exact", "replicates"):
        t = nis(mc["e"], mc["S"], axis=None, method=method, confidence=CONF)
        assert t.statistic > t.upper, (method, t.statistic, t.upper)
    # and the Monte Carlo average agrees with the expectation, within 4 standard errors
    per_run = nis(mc["e"], mc["S"], axis=1).statistic
    assert abs(per_run.mean() - expected) < 4 * per_run.std(ddof=1) / np.sqrt(len(per_run))


def test_time_average_of_nees_is_not_chi_square():
    # Why "replicates": the errors of one run are correlated in time, so the per-run
    # time-average of NEES spreads far wider than chi2(N n) / N; the innovations are white,
    # so NIS keeps its chi-square spread.
    truth, _, x0, P0, u = SYSTEMS["tank"]
    mc = _monte_carlo(truth, truth, x0, P0, u, seed=3)
    n = 1
    nees_runs = nees(mc["x"] - mc["xp"], mc["Pp"], axis=1).statistic
    nis_runs = nis(mc["e"], mc["S"], axis=1).statistic
    assert nees_runs.var(ddof=1) > 3 * (2 * n / (N + 1))
    assert 0.6 < nis_runs.var(ddof=1) / (2 / N) < 1.5


# ---------------------------------------------------------------------------------------------
# Bad input


def _cases():
    e = np.zeros((5, 2))
    P = np.broadcast_to(np.eye(2), (5, 2, 2))
    bad_P = np.array(P)
    bad_P[3] = [[1.0, 2.0], [2.0, 1.0]]
    asym = np.array(P)
    asym[1, 0, 1] = 0.5
    nan_P = np.array(P)
    nan_P[2, 0, 0] = np.nan
    x = np.zeros(10)
    lo, hi = -np.ones(10), np.ones(10)
    crossed = lo.copy()
    crossed[4] = 2.0
    return [
        (lambda: nees(np.zeros((5, 3)), P), "errors"),
        (lambda: nees(e, np.ones((5, 2, 3))), "covariances"),
        (lambda: nees(e, np.broadcast_to(np.eye(2), (6, 2, 2))), "covariances"),
        (lambda: nees(e, bad_P), r"covariances\[3\]"),
        (lambda: nees(e, asym), r"covariances\[1\]"),
        (lambda: nees(e, nan_P), "covariances"),
        (lambda: nees(np.array([1.0, np.inf]), 1.0), "errors"),
        (lambda: nees(e + 1j, P), "errors"),
        (lambda: nees(None, P), "errors"),
        (lambda: nees(np.zeros(2), np.eye(2)), "errors"),
        (lambda: nees(e, P, confidence=1.5), "confidence"),
        (lambda: nees(e, P, axis=2), "axis"),
        (lambda: nees(e, P, axis=(0, 0)), "axis"),
        (lambda: nees(e, P, axis=0.5), "axis"),
        (lambda: nees(e, P, method="bootstrap"), "method"),
        (lambda: nees(e[None], P[None], axis=None, method="replicates"), "method"),
        (lambda: nees(np.full((5, 2), np.nan), P), "errors"),
        (lambda: nis(np.zeros((5, 3)), P), "innovations"),
        (lambda: nis(e, np.ones((4, 2, 2))), "innovation_covariances"),
        (lambda: nis(e, -np.array(P)), r"innovation_covariances\[0\]"),
        (lambda: nis(e, P, confidence=0.0), "confidence"),
        (lambda: nis(np.full((5, 2), np.nan), P), "innovations"),
        (lambda: whiteness(np.zeros((10, 1)) + 1.0, lags=10), "lags"),
        (lambda: whiteness(np.ones(10), lags=0), "lags"),
        (lambda: whiteness(np.ones(10), lags=2.5), "lags"),
        (lambda: whiteness(np.ones(10), lags=True), "lags"),
        (lambda: whiteness(np.ones(1), lags=1), "innovations"),
        (lambda: whiteness(3.0), "innovations"),
        (lambda: whiteness(np.ones((10, 2)), np.ones((9, 2, 2)), lags=2),
         "innovation_covariances"),
        (lambda: whiteness(np.ones((10, 1)), confidence=1.0), "confidence"),
        (lambda: whiteness(np.array([1.0, np.inf, 1.0])), "innovations"),
        (lambda: whiteness(np.full((6, 1), np.nan), lags=2), "innovations"),
        (lambda: coverage(x, lo, hi, level=1.5), "level"),
        (lambda: coverage(x, lo, hi, confidence=-0.1), "confidence"),
        (lambda: coverage(x, lo[:9], hi), "lower"),
        (lambda: coverage(x, lo, hi[:, None]), "upper"),
        (lambda: coverage(x, crossed, hi), "lower"),
        (lambda: coverage(np.r_[x[:9], np.inf], lo, hi), "truth"),
        (lambda: coverage(1.0, -1.0, 1.0), "truth"),
        (lambda: coverage(x, lo, hi, axis=1), "axis"),
        (lambda: coverage(x[None], lo[None], hi[None], method="replicates"), "method"),
        (lambda: coverage(np.full(10, np.nan), lo, hi), "truth"),
        # values that overflow, and values that are not numbers
        (lambda: nees(e + 1e200, P), "errors"),
        (lambda: nees(e + 1.0, np.array(P) * 1e-310), "errors"),
        (lambda: nis(e + 1e160, P, axis=None), "innovations"),
        (lambda: nees(np.full((3, 5, 2), 1e200), P, axis=(0, 1), method="replicates"),
         "errors"),
        (lambda: nees(np.full((300, 2), 1e153), np.eye(2), axis=None), "errors"),
        (lambda: nees([[10**400, 0.0]], np.eye(2)), "errors"),
        (lambda: nis(e, np.full((5, 2, 2), 10**400)), "innovation_covariances"),
        (lambda: nees(e, np.ma.masked_array(P, mask=np.eye(2, dtype=bool) * np.ones((5, 1, 1),
                                                                                bool))),
         "covariances"),
        (lambda: nees(e, [[1e308, -1e308], [1e308, 1e308]]), "covariances"),
        (lambda: whiteness([[1.0], ["x"], [2.0]], lags=1), "innovations"),
        (lambda: nees(e, P, confidence="0.95"), "confidence"),
        (lambda: nis(e, P, confidence=True), "confidence"),
        (lambda: whiteness(np.ones((10, 1)), confidence=np.complex128(0.5)), "confidence"),
        (lambda: coverage(x, lo, hi, level="0.9"), "level"),
        (lambda: coverage(x, lo, hi, level=np.array([0.9])), "level"),
        (lambda: coverage(x, lo, hi, method=["exact"]), "method"),
    ]


CASES = _cases()


@pytest.mark.parametrize(("call", "name"), CASES,
                         ids=[f"{i}-{name.split(chr(92))[0]}" for i, (_, name) in enumerate(CASES)])
def test_bad_arguments_name_the_argument(call, name):
    with pytest.raises(xhat.XhatError, match=rf"\b{name}(?!\w)"):
        call()


def test_bad_arguments_are_value_errors():
    with pytest.raises(ValueError, match="level"):
        coverage(np.zeros(3), -np.ones(3), np.ones(3), level=1.5)
    with pytest.raises(ValueError, match="positive definite"):
        nees(np.zeros((2, 1)), [[[1.0]], [[0.0]]])


# ---------------------------------------------------------------------------------------------
# Overflow and NaN: never a pass


def _ar1(rng, N, phi=0.6):
    e = np.empty(N)
    e[0] = rng.standard_normal()
    for k in range(1, N):
        e[k] = phi * e[k - 1] + rng.standard_normal()
    return e


@pytest.mark.parametrize("scale", [1e-200, 1e160, 1e300])
def test_whiteness_is_the_same_at_any_scale(scale):
    rng = np.random.default_rng(8)
    e = np.column_stack([_ar1(rng, 400), rng.standard_normal(400)])
    reference = whiteness(e, lags=5)
    t = whiteness(e * scale, lags=5)
    np.testing.assert_allclose(t.statistic, reference.statistic, rtol=1e-12)
    assert not np.isnan(t.statistic).any()
    assert not t.passed and t.outside == reference.outside >= 3  # component 0 is correlated


def test_a_single_huge_innovation_is_not_an_overflow():
    e = np.random.default_rng(2).standard_normal((300, 1))
    e[7] = 1e300
    t = whiteness(e, lags=4)
    assert np.isfinite(t.statistic).all()
    np.testing.assert_allclose(t.statistic, 0.0, atol=1e-12)  # one sample dominates every sum


def test_replicates_bounds_of_huge_deviations_are_finite():
    # per-run deviations of about 1e200: their squares overflow, the bounds do not
    e = np.zeros((3, 2))
    e[0, 0] = 1e100
    t = nees(e, 1.0, axis=(0, 1), method="replicates")
    half = student_t.isf(0.025, 2) * 1e200 / 6  # spread 1/3 in units of 1e200, 3 runs, 6 samples
    assert t.statistic == pytest.approx(1e200 / 6, rel=1e-12)
    assert t.upper == pytest.approx(1.0 + half, rel=1e-12) and np.isfinite(t.upper)
    assert t.lower == 0.0


def test_a_nan_statistic_with_data_behind_it_fails():
    # the decision itself: whatever produced it, a NaN that is not "no data" cannot pass
    from xhat._pooling import _result

    stat, lo, hi = np.array([0.1, np.nan, 0.0]), np.full(3, -1.0), np.full(3, 1.0)
    dof = np.ones(3, dtype=np.int64)
    t = _result("whiteness", stat, lo, hi, np.zeros(3), dof, 0.5, np.ones(3, bool))
    assert not t.passed and t.outside == 1
    t = _result("whiteness", stat, lo, hi, np.zeros(3), dof, 0.5, np.array([True, False, True]))
    assert t.passed and t.outside == 0  # a NaN without data takes no part
    t = _result("NEES", np.array(1.0), np.array(np.nan), np.array(2.0), np.array(1.0),
                np.array(1), 0.95, np.array(True))
    assert not t.passed


def test_masked_entries_are_missing_values():
    rng = np.random.default_rng(3)
    e = rng.standard_normal((50, 2))
    mask = rng.random(e.shape) < 0.2
    masked = np.ma.masked_array(np.where(mask, 1e6, e), mask=mask)
    with_nan = np.where(mask, np.nan, e)
    P = np.eye(2) * 1.3
    for f in (lambda v: nis(v, P, axis=None), lambda v: nees(v, P), lambda v: whiteness(v, lags=3)):
        a, b = f(masked), f(with_nan)
        np.testing.assert_array_equal(a.statistic, b.statistic)
        np.testing.assert_array_equal(a.dof, b.dof)
    t = coverage(np.ma.masked_array(np.zeros(4), mask=[0, 0, 0, 1]), -np.ones(4), np.ones(4),
                 axis=None)
    assert t.dof == 3


def test_whiteness_of_a_component_that_is_zero_throughout_is_not_a_pass():
    e = np.random.default_rng(0).normal(size=(200, 2))
    e[:, 1] = 0.0  # a stuck sensor: nothing to test, so no verdict
    with pytest.raises(xhat.DataError, match="component 1 is zero"):
        whiteness(e)
