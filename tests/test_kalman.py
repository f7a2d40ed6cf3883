import numpy as np
import pytest
from scipy.stats import binom, norm

import xhat


@pytest.fixture(scope="module")
def tank_run():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(100), 10.0, seed=5)
    return model, data, xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)


def test_riccati_table_matches_the_lab(lab_reference, tank_run):
    _, _, r = tank_run
    rows = np.array(lab_reference["riccati_first_rows_L_P"])
    k = len(rows)
    got = np.c_[r.gains[:k, 0, 0], r.predicted_covariances[:k, 0, 0]]
    np.testing.assert_array_equal(np.round(got, 4), rows)


def test_converged_gain_equals_the_steady_state(tank_run):
    model, _, r = tank_run
    ss = xhat.steady_state(model)
    np.testing.assert_allclose(r.gains[-1], ss.L, rtol=1e-12)
    np.testing.assert_allclose(r.predicted_covariances[-1], ss.P, rtol=1e-12)


def test_shapes_follow_the_conventions(tank_run):
    _, data, r = tank_run
    N = len(data.y)
    assert r.predicted_means.shape == (N + 1, 1)
    assert r.predicted_covariances.shape == (N + 1, 1, 1)
    assert r.filtered_means.shape == (N, 1)
    assert r.filtered_covariances.shape == (N, 1, 1)
    assert r.gains.shape == (N, 1, 1)
    assert r.innovations.shape == (N, 1)
    assert r.innovation_covariances.shape == (N, 1, 1)
    assert r.predicted_means[0, 0] == 10.0 and r.predicted_covariances[0, 0, 0] == 0.2


def test_predicted_is_the_propagated_filtered(tank_run):
    model, data, r = tank_run
    np.testing.assert_allclose(
        r.predicted_means[1:], r.filtered_means @ model.A.T + data.u @ model.B.T, rtol=1e-13)
    np.testing.assert_allclose(
        r.predicted_covariances[1:],
        model.A @ r.filtered_covariances @ model.A.T + model.Q, rtol=1e-12)


@pytest.mark.parametrize("level", [0.5, 0.9, 0.95, 0.99])
def test_interval_uses_the_normal_quantile(tank_run, level):
    _, _, r = tank_run
    lo, hi = r.interval(level)
    z = norm.ppf(0.5 + level / 2)
    sd = np.sqrt(r.predicted_covariances[:, :, 0])
    np.testing.assert_allclose(hi - r.predicted_means, z * sd, rtol=1e-12)
    np.testing.assert_allclose(r.predicted_means - lo, z * sd, rtol=1e-12)
    if level == 0.95:
        np.testing.assert_allclose(hi - r.predicted_means, 1.959964 * sd, rtol=1e-6)
    flo, _fhi = r.interval(level, which="filtered")
    assert flo.shape == r.filtered_means.shape


def test_interval_rejects_bad_arguments(tank_run):
    _, _, r = tank_run
    with pytest.raises(xhat.XhatError, match="level"):
        r.interval(1.5)
    with pytest.raises(xhat.XhatError, match="which"):
        r.interval(0.95, which="smoothed")


def _coverage_runs(Q_filter: float, runs: int = 500, N: int = 100, seed: int = 11):
    """Fraction of runs whose true x[k] is inside the 95 % predicted bounds, per k."""
    truth_model = xhat.tank()
    filt_model = xhat.tank(Q=Q_filter)
    rng = np.random.default_rng(seed)
    inside = np.zeros(N + 1)
    for _ in range(runs):
        # the prior says x[0] ~ N(10, 0.2): draw it so, or the claim at k = 0 is not testable
        x0 = 10.0 + np.sqrt(0.2) * rng.standard_normal()
        data = xhat.simulate(truth_model, np.ones(N), x0, seed=rng)
        r = xhat.kalman_filter(filt_model, data.y, data.u, x0=10.0, P0=0.2)
        lo, hi = r.interval(0.95)
        inside += (data.x[:, 0] >= lo[:, 0]) & (data.x[:, 0] <= hi[:, 0])
    return inside / runs


TIMES = [0, 1, 5, 20, 60, 100]


def _acceptance(runs: int = 500, p: float = 0.95, confidence: float = 0.999):
    # two-sided binomial acceptance region, Bonferroni over the times checked
    tail = (1 - confidence) / 2 / len(TIMES)
    return binom.ppf(tail, runs, p) / runs, binom.isf(tail, runs, p) / runs


def test_bounds_cover_at_the_nominal_rate_monte_carlo():
    frac = _coverage_runs(Q_filter=0.1)
    lo, hi = _acceptance()
    for k in TIMES:
        assert lo <= frac[k] <= hi, (k, frac[k], lo, hi)


def test_coverage_test_rejects_a_mistuned_filter():
    frac = _coverage_runs(Q_filter=0.01)  # Q ten times too small: overconfident bounds
    lo, hi = _acceptance()
    assert any(not (lo <= frac[k] <= hi) for k in TIMES[2:])


def test_log_likelihood_of_the_tank(tank_run):
    _model, _data, r = tank_run
    e = r.innovations[:, 0]
    s = r.innovation_covariances[:, 0, 0]
    expected = -0.5 * np.sum(np.log(2 * np.pi * s) + e**2 / s)
    assert r.log_likelihood == pytest.approx(expected, rel=1e-12)


def test_bad_arguments_name_the_argument():
    model = xhat.tank()
    y = np.ones(10)
    cases = [
        (dict(y=np.ones((10, 2)), u=np.ones(10), x0=10.0, P0=0.2), "y"),
        (dict(y=y, u=None, x0=10.0, P0=0.2), "u"),
        (dict(y=y, u=np.ones(9), x0=10.0, P0=0.2), "u"),
        (dict(y=y, u=np.ones(10), x0=[1.0, 2.0], P0=0.2), "x0"),
        (dict(y=y, u=np.ones(10), x0=10.0, P0=np.eye(2)), "P0"),
        (dict(y=y, u=np.ones(10), x0=10.0, P0=-1.0), "P0"),
        (dict(y=np.r_[y[:3], np.inf, y[4:]], u=np.ones(10), x0=10.0, P0=0.2), "y"),
        (dict(y=y, u=np.r_[np.ones(3), np.nan, np.ones(6)], x0=10.0, P0=0.2), "u"),
        (dict(y=y + 1j, u=np.ones(10), x0=10.0, P0=0.2), "y"),
    ]
    for kwargs, name in cases:
        with pytest.raises(xhat.XhatError, match=rf"\b{name}\b"):
            xhat.kalman_filter(model, kwargs.pop("y"), kwargs.pop("u"), **kwargs)
    with pytest.raises(xhat.XhatError, match="model"):
        xhat.kalman_filter(None, y, np.ones(10), x0=10.0, P0=0.2)
