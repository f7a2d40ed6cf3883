"""Diffuse and stationary priors (xhat.priors): the exact diffuse filter, smoother, full
information and log-likelihood against the published Nile results and statsmodels; the
stationary prior against the Lyapunov equation."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

import xhat
from xhat.priors import Diffuse, resolve_prior

NILE = np.loadtxt(Path(__file__).parent / "data" / "nile.csv", delimiter=",", skiprows=1)[:, 1]
# Durbin and Koopman (2012), section 2.10.3: the maximum likelihood estimates
EPS, ETA = 15099.0, 1469.1


def local_level(eps: float = EPS, eta: float = ETA) -> xhat.LinearModel:
    return xhat.LinearModel([[1.0]], [[0.0]], [[1.0]], Q=eta, R=eps)


def local_trend(seed: int = 0, N: int = 60) -> tuple[xhat.LinearModel, np.ndarray]:
    m = xhat.LinearModel([[1.0, 1.0], [0.0, 1.0]], np.zeros((2, 1)), [[1.0, 0.0]],
                         Q=np.diag([0.5, 0.05]), R=2.0)
    y = xhat.simulate(m, np.zeros(N), [10.0, 0.3], seed=seed).y
    return m, y


def test_nile_data_is_the_published_series() -> None:
    assert NILE.shape == (100,)
    assert NILE[0] == 1120.0 and NILE[-1] == 740.0


def test_nile_first_steps_are_published_values() -> None:
    r = xhat.kalman_filter(local_level(), NILE, P0="diffuse")
    # D&K 2.9 / 5.2: a_2 = y_1, P_2 = sigma2_eps + sigma2_eta, F_2 = P_2 + sigma2_eps
    assert r.predicted_means[1, 0] == NILE[0]
    assert r.predicted_covariances[1, 0, 0] == pytest.approx(EPS + ETA, rel=1e-14)
    assert r.innovation_covariances[1, 0, 0] == pytest.approx(2 * EPS + ETA, rel=1e-14)
    assert r.filtered_covariances[0, 0, 0] == pytest.approx(EPS, rel=1e-14)
    # the prior is uninformative: infinite variance before the first measurement
    assert math.isinf(r.predicted_covariances[0, 0, 0])
    lo, hi = r.interval(0.95)
    assert lo[0, 0] == -np.inf and hi[0, 0] == np.inf and np.isfinite(lo[1:]).all()


def test_nile_diffuse_loglik_is_dk_7_4() -> None:
    """log L_d of D&K (7.4): -(n/2) log 2pi - 1/2 w_1 - 1/2 sum_{t>1} (log F_t + v_t^2/F_t),
    with w_1 = log F_inf,1 = 0, summed independently from the filter's innovations."""
    r = xhat.kalman_filter(local_level(), NILE, P0="diffuse")
    v, F = r.innovations[1:, 0], r.innovation_covariances[1:, 0, 0]
    expected = -0.5 * len(NILE) * math.log(2 * math.pi) - 0.5 * np.sum(np.log(F) + v**2 / F)
    assert r.log_likelihood == pytest.approx(expected, rel=1e-13)
    # statsmodels' exact diffuse llf_obs.sum() at these parameters (its llf drops the
    # diffuse step's -log(2 pi)/2: -632.5456251156739)
    assert r.log_likelihood == pytest.approx(-633.4645636488787, abs=1e-9)


def test_nile_published_estimates_maximize_the_diffuse_loglik() -> None:
    """The diffuse log-likelihood is maximal at D&K's 15099 and 1469.1 to their printed
    digits: moving either by one unit of its last printed digit lowers it, in both ways."""
    best = xhat.kalman_filter(local_level(), NILE, P0="diffuse").log_likelihood
    for eps, eta in ((EPS + 1, ETA), (EPS - 1, ETA), (EPS, ETA + 0.1), (EPS, ETA - 0.1)):
        # each within half a step of the optimum only if both neighbours are worse
        other = xhat.kalman_filter(local_level(eps, eta), NILE, P0="diffuse").log_likelihood
        assert other < best
    # and the optimum is well inside: a 10 % change costs visibly more
    worse = xhat.kalman_filter(local_level(1.1 * EPS, ETA), NILE, P0="diffuse").log_likelihood
    assert worse < best - 1e-3


def test_large_kappa_converges_to_the_diffuse_answer() -> None:
    m, y = local_trend()
    d = xhat.kalman_filter(m, y, P0="diffuse")
    errors = []
    for kappa in (1e2, 1e4, 1e6):
        k = xhat.kalman_filter(m, y, x0=[0.0, 0.0], P0=kappa * np.eye(2))
        # the proper prior's loglik has log|F| of the kappa-sized F: log|F_inf| + r log kappa
        ll = k.log_likelihood + 0.5 * 2 * math.log(kappa)
        errors.append((np.abs(k.predicted_means[3:] - d.predicted_means[3:]).max(),
                       np.abs(k.predicted_covariances[3:] - d.predicted_covariances[3:]).max(),
                       abs(ll - d.log_likelihood)))
    errors = np.array(errors)
    assert (np.diff(errors, axis=0) < 0).all()  # each kappa closer
    assert (errors[-1] < [1e-4, 1e-4, 1e-4]).all()
    s = xhat.rts_smoother(m, y, P0="diffuse")
    sk = xhat.rts_smoother(m, y, x0=[0.0, 0.0], P0=1e6 * np.eye(2))
    assert np.abs(sk.means - s.means).max() < 1e-4
    assert np.abs(sk.covariances - s.covariances).max() < 1e-4


def _statsmodels_llt(y: np.ndarray):
    import statsmodels.api as sm
    mod = sm.tsa.UnobservedComponents(y[:, 0], "local linear trend")
    mod.ssm.initialize_diffuse()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # params: sigma2 of the irregular, level and trend
        return mod.smooth([2.0, 0.5, 0.05])


def test_local_linear_trend_matches_statsmodels_exact_diffuse() -> None:
    m, y = local_trend(seed=3)
    y[[1, 7, 8, 20]] = np.nan  # gaps, one inside the diffuse period
    ref = _statsmodels_llt(y)
    r = xhat.kalman_filter(m, y, P0="diffuse")
    assert r.log_likelihood == pytest.approx(ref.llf_obs.sum(), abs=1e-9)
    fr = ref.filter_results
    d = 3  # y[0], (gap), y[2]: the two diffuse directions seen by samples 0 and 2
    assert np.allclose(r.predicted_means[d:-1], fr.predicted_state.T[d:-1], rtol=1e-10,
                       atol=1e-9)
    assert np.allclose(r.predicted_covariances[d:-1], fr.predicted_state_cov.T[d:-1],
                       rtol=1e-10, atol=1e-9)
    assert np.allclose(r.filtered_means[d:], fr.filtered_state.T[d:], rtol=1e-10, atol=1e-9)
    assert np.isinf(r.predicted_covariances[:d]).any(axis=(1, 2)).all()
    assert np.isfinite(r.predicted_covariances[d:]).all()
    s = xhat.rts_smoother(m, y, P0="diffuse")
    assert np.allclose(s.means[:-1], ref.smoothed_state.T, rtol=1e-10, atol=1e-8)
    assert np.allclose(s.covariances[:-1], ref.smoothed_state_cov.T, rtol=1e-9, atol=1e-9)
    b = xhat.batch_estimate(m, y, P0="diffuse")
    assert np.allclose(b.means, s.means, rtol=1e-12, atol=1e-10)
    assert b.means[-1] == pytest.approx(r.predicted_means[-1], rel=1e-10)


def test_batch_of_series_and_store_means() -> None:
    m, y = local_trend(seed=1)
    ys = np.stack([y, y + 1.0, 2 * y])
    r = xhat.kalman_filter(m, ys, P0="diffuse")
    one = [xhat.kalman_filter(m, yi, P0="diffuse") for yi in ys]
    assert r.predicted_means.shape == (3, 61, 2) and r.log_likelihood.shape == (3,)
    for i in range(3):
        assert np.allclose(r.predicted_means[i], one[i].predicted_means, rtol=1e-12)
        assert r.log_likelihood[i] == pytest.approx(one[i].log_likelihood, rel=1e-12)
    ys[1, 4] = np.nan  # different gaps: one run per series
    rg = xhat.kalman_filter(m, ys, P0="diffuse")
    assert rg.log_likelihood[1] == pytest.approx(
        xhat.kalman_filter(m, ys[1], P0="diffuse").log_likelihood, rel=1e-12)
    means = xhat.kalman_filter(m, y, P0="diffuse", store="means")
    assert means.predicted_covariances is None
    assert np.array_equal(means.predicted_means, one[0].predicted_means)
    sq = xhat.kalman_filter(m, y, P0="diffuse", method="square_root")
    assert np.allclose(sq.predicted_means, one[0].predicted_means, rtol=1e-10)
    bs = xhat.batch_estimate(m, ys, P0="diffuse")
    assert np.allclose(bs.means[1], xhat.rts_smoother(m, ys[1], P0="diffuse").means)


def test_partially_diffuse_prior() -> None:
    """A diffuse level with a known-variance slope: the kappa limit of P0 = diag(kappa, s)."""
    m, y = local_trend(seed=2)
    prior = Diffuse(states=[0], P_star=np.diag([0.0, 0.04]))
    r = xhat.kalman_filter(m, y, x0=[5.0, 0.2], P0=prior)
    k = xhat.kalman_filter(m, y, x0=[5.0, 0.2], P0=np.diag([1e8, 0.04]))
    assert np.abs(r.predicted_means[2:] - k.predicted_means[2:]).max() < 1e-5
    assert r.log_likelihood == pytest.approx(k.log_likelihood + 0.5 * math.log(1e8), abs=1e-5)
    assert r.predicted_means[0, 1] == 0.2  # the slope keeps its prior mean
    s = xhat.rts_smoother(m, y, x0=[5.0, 0.2], P0=prior)
    sk = xhat.rts_smoother(m, y, x0=[5.0, 0.2], P0=np.diag([1e8, 0.04]))
    assert np.abs(s.means - sk.means).max() < 1e-5


def test_constrained_full_information_with_diffuse_prior() -> None:
    m, y = local_trend(seed=4, N=30)
    loose = xhat.batch_estimate(m, y, P0="diffuse", constraints=xhat.Constraints(x_min=-1e6))
    free = xhat.batch_estimate(m, y, P0="diffuse")
    assert np.allclose(loose.means, free.means, rtol=1e-6, atol=1e-6)
    floor = float(np.median(free.means[:, 0]))
    tight = xhat.batch_estimate(m, y, P0="diffuse",
                                constraints=xhat.Constraints(x_min=[floor, -1e6]))
    assert tight.means[:, 0].min() >= floor - 1e-9


def test_diffuse_with_correlated_noise_and_inputs() -> None:
    """S != 0, inputs and D: the exact diffuse answer is the kappa limit."""
    A = np.array([[1.0, 0.2], [0.0, 0.7]])
    m = xhat.LinearModel(A, [[0.0], [1.0]], [[1.0, 0.0], [0.0, 1.0]], [[0.1], [0.0]],
                         Q=np.diag([0.3, 0.2]), R=np.array([[1.0, 0.3], [0.3, 0.5]]),
                         S=np.array([[0.1, 0.0], [0.0, 0.05]]))
    data = xhat.simulate(m, np.sin(np.arange(40.0))[:, None], [3.0, 0.0], seed=7)
    y = data.y.copy()
    y[0, 1] = np.nan  # only the first output at sample 0: F_inf singular there
    d = xhat.kalman_filter(m, y, data.u, P0="diffuse")
    k = xhat.kalman_filter(m, y, data.u, x0=[0.0, 0.0], P0=1e7 * np.eye(2))
    assert np.abs(d.predicted_means[2:] - k.predicted_means[2:]).max() < 1e-5
    assert np.abs(d.gains[2:] - k.gains[2:]).max() < 1e-6
    assert d.log_likelihood == pytest.approx(k.log_likelihood + math.log(1e7), abs=1e-5)
    s = xhat.rts_smoother(m, y, data.u, P0="diffuse")
    sk = xhat.rts_smoother(m, y, data.u, x0=[0.0, 0.0], P0=1e7 * np.eye(2))
    assert np.abs(s.means - sk.means).max() < 1e-5


def test_record_that_does_not_determine_x0_is_refused() -> None:
    m, y = local_trend()
    short = y[:1]  # one measurement of a two-state model: the slope is free
    with pytest.raises(xhat.DataError, match=r"does not determine x\[0\].*states \[1\]"):
        xhat.rts_smoother(m, short, P0="diffuse")
    gappy = y.copy()
    gappy[1:] = np.nan
    with pytest.raises(xhat.DataError, match="not observable over its 60 samples"):
        xhat.batch_estimate(m, gappy, P0="diffuse")
    # the filter still runs and says so: the undetermined direction stays infinite
    r = xhat.kalman_filter(m, short, P0="diffuse")
    assert np.isinf(r.predicted_covariances[-1]).any()
    # a direction A forgets unseen (here a state the output never sees and A zeroes)
    dead = xhat.LinearModel([[1.0, 0.0], [0.0, 0.0]], np.zeros((2, 1)), [[1.0, 0.0]],
                            Q=np.eye(2), R=1.0)
    yd = np.arange(5.0)
    rd = xhat.kalman_filter(dead, yd, P0="diffuse")
    assert np.isfinite(rd.predicted_covariances[1:]).all()
    with pytest.raises(xhat.DataError, match=r"states \[1\]"):
        xhat.rts_smoother(dead, yd, P0="diffuse")


def test_stationary_prior_is_the_lyapunov_solution() -> None:
    A = np.array([[0.9, 0.3], [-0.2, 0.7]])
    m = xhat.LinearModel(A, np.zeros((2, 1)), [[1.0, 0.0]], Q=np.array([[1.0, 0.2],
                                                                        [0.2, 0.5]]), R=1.0)
    x0, P, diffuse = resolve_prior(m, None, "stationary")
    assert diffuse is None and np.array_equal(x0, np.zeros(2))
    assert np.allclose(P, A @ P @ A.T + m.Qx, rtol=1e-13, atol=0)
    assert np.allclose(P, scipy.linalg.solve_discrete_lyapunov(A, m.Qx), rtol=1e-14)
    # on a record with every measurement missing, the predicted covariance stays stationary
    r = xhat.kalman_filter(m, np.full(25, np.nan), P0="stationary")
    assert np.allclose(r.predicted_covariances, P, rtol=1e-12, atol=0)
    assert np.array_equal(r.predicted_means, np.zeros((26, 2)))
    same = xhat.kalman_filter(m, np.arange(5.0), x0=[0.0, 0.0], P0=P)
    st = xhat.kalman_filter(m, np.arange(5.0), P0="stationary")
    assert np.array_equal(st.predicted_means, same.predicted_means)
    kf = xhat.KalmanFilter(m, P0="stationary")
    assert np.allclose(kf.predicted_covariance, P)
    s = xhat.rts_smoother(m, np.arange(5.0), P0="stationary")
    assert np.allclose(s.means, xhat.rts_smoother(m, np.arange(5.0), x0=[0, 0], P0=P).means)


def test_stationary_mean_with_inputs() -> None:
    m = xhat.tank()
    x0, _, _ = resolve_prior(m, None, "stationary", u=np.ones((10, 1)))
    assert x0 @ np.ones(1) == pytest.approx(
        float(np.linalg.solve(np.eye(1) - m.A, m.B @ np.ones(1))[0]), rel=1e-14)
    given, _, _ = resolve_prior(m, 3.0, "stationary")
    assert given == 3.0


@pytest.mark.parametrize("A, modulus", [([[1.0]], "1"), ([[1.2]], "1.2"),
                                        ([[0.0, -1.0], [1.0, 0.0]], "1")])
def test_stationary_refuses_unstable_and_marginal_models(A, modulus) -> None:
    n = len(A)
    m = xhat.LinearModel(A, np.zeros((n, 1)), np.eye(1, n), Q=np.eye(n), R=1.0)
    with pytest.raises(xhat.NotDetectableError, match=f"modulus {modulus}.*not below 1"):
        xhat.kalman_filter(m, np.zeros(3), P0="stationary")


def test_bad_prior_input() -> None:
    m = xhat.tank()
    with pytest.raises(xhat.ShapeError, match="P0: expected a covariance matrix, 'diffuse'"):
        xhat.kalman_filter(m, np.ones(3), np.ones(3), x0=1.0, P0="flat")
    with pytest.raises(xhat.ShapeError, match="x0: the prior mean of x\\[0\\] is required"):
        xhat.kalman_filter(m, np.ones(3), np.ones(3), P0=0.2)
    with pytest.raises(xhat.ShapeError, match="x0: the prior mean of x\\[0\\] is required"):
        xhat.batch_estimate(m, np.ones(3), np.ones(3), P0=0.2)
    m2, y = local_trend()
    with pytest.raises(xhat.ShapeError, match=r"P0\.states: indices must lie in 0 \.\. 1"):
        xhat.kalman_filter(m2, y, x0=[0, 0], P0=Diffuse(states=[2]))
    with pytest.raises(xhat.ShapeError, match=r"P0\.states: repeated"):
        xhat.kalman_filter(m2, y, x0=[0, 0], P0=Diffuse(states=[0, 0]))
    with pytest.raises(xhat.ShapeError, match="x0: a partially diffuse prior needs"):
        xhat.kalman_filter(m2, y, P0=Diffuse(states=[0]))
    with pytest.raises(xhat.ShapeError, match="positive definite on the states that are not"):
        xhat.rts_smoother(m2, y, x0=[0, 0], P0=Diffuse(states=[0]))
    with pytest.raises(xhat.ShapeError, match="streaming filter"):
        xhat.KalmanFilter(m2, P0="diffuse")
    tv = xhat.tank().replace(C=[[[0.1]], [[0.12]], [[0.14]]])
    with pytest.raises(xhat.ShapeError, match="time-varying"):
        xhat.kalman_filter(tv, np.ones(3), np.ones(3), P0="diffuse")
    G = xhat.LinearModel([[1.0, 1.0], [0.0, 1.0]], np.zeros((2, 1)), [[1.0, 0.0]],
                         Q=[[0.1]], R=1.0, G=[[0.0], [1.0]])
    yg = np.arange(10.0)
    assert np.isfinite(xhat.kalman_filter(G, yg, P0="diffuse").log_likelihood)
    with pytest.raises(xhat.ShapeError, match="singular joint noise covariance"):
        xhat.rts_smoother(G, yg, P0="diffuse")
