"""fit_noise: EM and maximum likelihood of Q, R, S, x0 and P0 from simulated records."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.stats

import xhat
from xhat import _mle
from xhat._em import expected_statistics
from xhat.fit import fit_noise

SCALAR = xhat.LinearModel(0.9, None, 1.0, Q=0.5, R=1.0)
TWO = xhat.LinearModel([[0.9, 0.2], [0.0, 0.7]], None, [[1.0, 0.0], [0.5, 1.0]],
                       Q=[[0.2, 0.05], [0.05, 0.1]], R=[[0.3, 0.1], [0.1, 0.2]])
# one noise input through G and H, correlated with v: S is identifiable (3 noise numbers, 3 in
# the innovation model)
NOISY = xhat.LinearModel([[0.8, 0.3], [0.0, 0.6]], [[1.0], [0.5]], [[1.0, 0.4]], [[0.2]],
                         Q=0.4, R=0.5, S=0.25, G=[[1.0], [0.6]], H=[[0.3]])


def _record(model, N, seed, x0=None):
    x0 = np.zeros(model.n) if x0 is None else x0
    u = N if model.m == 0 else np.sin(0.05 * np.arange(N))[:, None]
    data = xhat.simulate(model, u, x0, seed=seed)
    return data.y, (None if model.m == 0 else data.u)


def _within(fit, truth, names, k=4.0):
    for name in names:
        err = np.abs(getattr(fit.model, name) - getattr(truth, name))
        se = fit.standard_errors[name]
        assert np.all(err <= k * se + 1e-12), (name, err, se)


def _non_decreasing(history):
    steps = np.diff(history)
    # round-off of a log-likelihood summed over N terms
    assert np.all(steps >= -1e-11 * np.abs(history[1:])), steps.min()


def test_scalar_em_and_mle_find_the_truth_and_agree():
    y, _ = _record(SCALAR, 10_000, 3)
    start = SCALAR.replace(Q=1.0, R=0.2)
    em = fit_noise(start, y, x0=0.0, P0=1.0, method="em", tol=1e-12, iterations=2000)
    mle = fit_noise(start, y, x0=0.0, P0=1.0, method="mle", tol=1e-12)
    assert em.converged and mle.converged and em.method == "em" and mle.method == "mle"
    _within(em, SCALAR, "QR")
    _within(mle, SCALAR, "QR")
    _non_decreasing(em.history)
    assert em.log_likelihood == pytest.approx(mle.log_likelihood, rel=1e-6)
    for name in "QR":
        diff = np.abs(getattr(em.model, name) - getattr(mle.model, name))
        assert np.all(diff <= mle.standard_errors[name] / 100)
        np.testing.assert_allclose(em.standard_errors[name], mle.standard_errors[name],
                                   rtol=1e-2)
    # the reported log-likelihood is kalman_filter's at the fitted model
    ll = xhat.kalman_filter(mle.model, y, x0=0.0, P0=1.0).log_likelihood
    assert mle.log_likelihood == pytest.approx(ll, rel=1e-12)
    assert "NoiseFit(method='em'" in repr(em)


def test_two_state_two_output_full_covariances():
    y, _ = _record(TWO, 10_000, 4)
    start = TWO.replace(Q=0.5 * np.eye(2), R=np.eye(2))
    mle = fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), method="mle", tol=1e-12)
    em = fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), method="em", tol=1e-11,
                   iterations=1000, standard_errors=False)
    assert mle.converged and em.converged and em.standard_errors is None
    _within(mle, TWO, "QR")
    _non_decreasing(em.history)
    assert em.log_likelihood == pytest.approx(mle.log_likelihood, rel=1e-6)
    assert mle.model.A is start.A or np.array_equal(mle.model.A, start.A)  # A unchanged


def test_a_long_record_fits_fast_and_tight():
    y, _ = _record(SCALAR, 100_000, 5)
    fit = fit_noise(SCALAR.replace(Q=2.0, R=0.3), y, x0=0.0, P0=1.0, method="mle")
    _within(fit, SCALAR, "QR")
    assert fit.standard_errors["R"][0, 0] < 0.01  # ~1/sqrt(N) of the variance


def test_em_monotone_with_inputs_feedthrough_noise_inputs_and_s():
    y, u = _record(NOISY, 4000, 6)
    y = y.copy()
    y[np.random.default_rng(0).random(len(y)) < 0.2] = np.nan
    start = NOISY.replace(Q=1.0, R=1.0, S=0.0)
    kw = dict(x0=np.zeros(2), P0=np.eye(2), fit=("Q", "R", "S"))
    mle = fit_noise(start, y, u, method="mle", tol=1e-12, **kw)
    assert mle.converged
    _within(mle, NOISY, "QRS")
    # S is weakly identified through the one output: EM crawls along the ridge, every step
    # up; not converged within its iterations, it says so
    with pytest.warns(xhat.XhatWarning, match="did not converge within 100 iterations"):
        em = fit_noise(start, y, u, tol=1e-12, iterations=100, standard_errors=False, **kw)
    assert not em.converged and em.iterations == 100 and len(em.history) == 101
    _non_decreasing(em.history)
    assert em.history[-1] > em.history[0] and em.log_likelihood <= mle.log_likelihood
    # the MLE optimum is EM's fixed point: it stays there, with the same standard errors
    at = fit_noise(mle.model, y, u, tol=1e-12, **kw)
    assert at.converged and at.iterations <= 2
    assert at.log_likelihood == pytest.approx(mle.log_likelihood, rel=1e-6)
    for name in "QRS":
        assert np.all(np.abs(getattr(at.model, name) - getattr(mle.model, name))
                      <= mle.standard_errors[name] / 100)
        np.testing.assert_allclose(at.standard_errors[name], mle.standard_errors[name],
                                   rtol=1e-3)
    assert at.model.G.shape == (2, 1) and np.array_equal(at.model.H, NOISY.H)


def _loglik(model, y, u, x0, P0):
    return float(np.sum(xhat.kalman_filter(model, y, u, x0=x0, P0=P0).log_likelihood))


@pytest.mark.parametrize("case", ["two", "noisy"])
def test_the_score_is_the_gradient_of_the_exact_log_likelihood(case):
    """The check, not the method: the Fisher-identity score against central differences of
    kalman_filter's log-likelihood, with inputs, D, G, H, S, gaps, x0 and P0."""
    if case == "two":
        model, fit = TWO, ("Q", "R", "x0", "P0")
        structure = {"Q": "full", "R": "diagonal", "P0": "full"}
    else:
        model, fit, structure = NOISY, ("Q", "R", "S", "x0"), "full"
    y, u = _record(model, 300, 7)
    y = y.copy()
    y[::7, 0] = np.nan
    y3 = y.reshape(1, *y.shape)
    u3 = np.zeros((1, len(y), 0)) if u is None else u.reshape(1, *u.shape)
    P0 = np.array([[0.7, 0.1], [0.1, 0.4]])
    start = model.replace(Q=1.3 * model.Q, R=0.8 * model.R)
    blocks = _mle.Blocks(fit, {k: v for k, v in
                               (structure if isinstance(structure, dict) else
                                dict.fromkeys(("Q", "R", "P0"), structure)).items()
                               if k in fit}, dict(Q=start.Q, R=start.R, P0=P0), model.q,
                         model.p)
    params = dict(Q=np.array(start.Q), R=np.diag(np.diag(start.R)) if case == "two"
                  else np.array(start.R), S=np.array(start.S),
                  x0=np.array([[0.3, -0.2]]), P0=P0)

    def loglik(theta):
        p = _mle.from_natural(blocks, theta, params)
        m = start.replace(**{k: p[k] for k in ("Q", "R", "S") if k in fit})
        return _loglik(m, y, u, p["x0"][0], p["P0"])

    theta = _mle.natural(blocks, params)
    m = start.replace(**{k: params[k] for k in ("Q", "R", "S") if k in fit})
    stats = expected_statistics(m, y3, u3, params["x0"], params["P0"])
    score = _mle.natural_score(blocks, _mle.score_matrices(blocks, stats, params))
    h = 1e-5 * np.maximum(np.abs(theta), 0.1)
    fd = np.array([(loglik(theta + h[i] * e) - loglik(theta - h[i] * e)) / (2 * h[i])
                   for i, e in enumerate(np.eye(len(theta)))])
    np.testing.assert_allclose(score, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_structures_diagonal_and_scalar():
    y, _ = _record(TWO, 5000, 8)
    start = TWO.replace(Q=[[0.3, 0.0], [0.0, 0.2]], R=[[0.4, 0.1], [0.1, 0.3]])
    diag = fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), method="mle",
                     structure={"Q": "diagonal", "R": "scalar"}, tol=1e-12)
    em = fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), method="em", tol=1e-12,
                   iterations=3000, structure={"Q": "diagonal", "R": "scalar"})
    for fit in (diag, em):
        assert fit.model.Q[0, 1] == 0 and fit.model.Q[1, 0] == 0
        c = fit.model.R[0, 0] / start.R[0, 0]
        np.testing.assert_allclose(fit.model.R, c * start.R, rtol=1e-12)
    _non_decreasing(em.history)
    assert em.log_likelihood == pytest.approx(diag.log_likelihood, rel=1e-6)
    for name in "QR":
        assert np.all(np.abs(em.model.__getattribute__(name) - diag.model.__getattribute__(name))
                      <= diag.standard_errors[name] / 100 + 1e-15)
    # the SE of a scalar multiple is shaped like R: se(c) |R_given|
    se = diag.standard_errors["R"]
    np.testing.assert_allclose(se / se[0, 0], start.R / start.R[0, 0])
    assert diag.standard_errors["Q"][0, 1] == 0
    # the truth's diagonal is within the SEs (the diagonal model is a misfit of Q's
    # correlation 0.05/sqrt(0.02): only a loose check)
    assert np.all(np.abs(np.diag(diag.model.Q) - np.diag(TWO.Q)) < 6 * np.diag(
        diag.standard_errors["Q"]))


def test_missing_data():
    y, _ = _record(TWO, 8000, 9)
    y = y.copy()
    rng = np.random.default_rng(1)
    y[rng.random(y.shape) < 0.25] = np.nan
    y[100:110] = np.nan  # whole samples missing too
    start = TWO.replace(Q=0.5 * np.eye(2), R=np.eye(2))
    mle = fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), method="mle", tol=1e-12)
    em = fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), method="em", tol=1e-10,
                   iterations=2000, standard_errors=False)
    _within(mle, TWO, "QR")
    _non_decreasing(em.history)
    assert em.log_likelihood == pytest.approx(mle.log_likelihood, rel=1e-6)


def test_x0_and_p0_pooled_over_series():
    truth_x0, truth_P0 = np.array([2.0, -1.0]), np.array([[1.0, 0.3], [0.3, 0.5]])
    rng = np.random.default_rng(2)
    starts = rng.multivariate_normal(truth_x0, truth_P0, size=200)
    y = np.stack([_record(TWO, 15, 100 + s, x0=starts[s])[0] for s in range(200)])
    start = dict(x0=np.zeros(2), P0=np.eye(2))
    em = fit_noise(TWO, y, fit=("x0", "P0"), pooled=True, tol=1e-12, iterations=3000, **start)
    mle = fit_noise(TWO, y, fit=("x0", "P0"), pooled=True, method="mle", tol=1e-12, **start)
    _non_decreasing(em.history)
    assert em.x0.shape == (2,) and em.P0.shape == (2, 2)
    assert em.log_likelihood == pytest.approx(mle.log_likelihood, rel=1e-6)
    assert np.all(np.abs(mle.x0 - truth_x0) <= 4 * mle.standard_errors["x0"])
    assert np.all(np.abs(mle.P0 - truth_P0) <= 4 * mle.standard_errors["P0"])
    assert np.all(np.abs(em.x0 - mle.x0) <= mle.standard_errors["x0"] / 100)


def test_pooled_identical_copies_and_per_series():
    y, _ = _record(SCALAR, 3000, 10)
    z, _ = _record(SCALAR, 3000, 11)
    start = SCALAR.replace(Q=1.0, R=0.5)
    kw = dict(x0=0.0, P0=1.0, method="mle", tol=1e-12)
    one = fit_noise(start, y, **kw)
    twice = fit_noise(start, np.stack([y, y]), pooled=True, **kw)
    np.testing.assert_allclose(twice.model.Q, one.model.Q, rtol=1e-5)
    np.testing.assert_allclose(twice.model.R, one.model.R, rtol=1e-5)
    assert twice.log_likelihood == pytest.approx(2 * one.log_likelihood, rel=1e-10)
    np.testing.assert_allclose(twice.standard_errors["Q"], one.standard_errors["Q"] / np.sqrt(2),
                               rtol=1e-3)
    each = fit_noise(start, np.stack([y, z]), **kw)
    other = fit_noise(start, z, **kw)
    assert isinstance(each.model, list) and len(each.model) == 2
    np.testing.assert_allclose(each.model[0].Q, one.model.Q, rtol=1e-12)
    np.testing.assert_allclose(each.model[1].R, other.model.R, rtol=1e-12)
    assert each.standard_errors["Q"].shape == (2, 1, 1) and each.converged.all()
    np.testing.assert_allclose(each.log_likelihood, [one.log_likelihood, other.log_likelihood])
    assert "series=2" in repr(each)


def test_standard_error_coverage_monte_carlo():
    """40 records of 400 samples: the 95% intervals cover the truth in at least as many runs as
    a binomial(40, 0.95) count exceeds with probability 0.999, and the SEs are not inflated
    (their mean matches the spread of the estimates)."""
    runs, hits = 40, {"Q": 0, "R": 0}
    estimates, errors = [], []
    for seed in range(runs):
        y, _ = _record(SCALAR, 400, 1000 + seed)
        fit = fit_noise(SCALAR, y, x0=0.0, P0=1.0, method="mle", tol=1e-10)
        for name in hits:
            err = abs(getattr(fit.model, name)[0, 0] - getattr(SCALAR, name)[0, 0])
            hits[name] += err <= 1.96 * fit.standard_errors[name][0, 0]
        estimates.append(fit.model.R[0, 0])
        errors.append(fit.standard_errors["R"][0, 0])
    least = scipy.stats.binom.ppf(0.001, runs, 0.95)
    assert min(hits.values()) >= least, (hits, least)
    # the sample SD of 40 estimates is within ~+-35% of the true SD with probability > 0.999
    assert 0.65 < np.std(estimates, ddof=1) / np.mean(errors) < 1.35


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    (dict(fit=("Q", "T")), xhat.ShapeError, r"fit: .*unknown: \['T'\]"),
    (dict(fit=()), xhat.ShapeError, "fit: expected a non-empty subset"),
    (dict(structure="banded"), xhat.ShapeError, "structure: expected one of"),
    (dict(structure={"A": "full"}), xhat.ShapeError, "structure: expected keys"),
    (dict(method="sgd"), xhat.ShapeError, "method: expected one of"),
    (dict(fit=("Q", "R", "S")), xhat.ShapeError,
     r"fit: 3 noise parameters \(Q, R, S\) are not identifiable.*innovation model"),
    (dict(fit=("S",)), xhat.ShapeError, "S is fitted jointly with Q and R"),
    (dict(fit=("P0",)), xhat.ShapeError, "P0: not identifiable from one series"),
    (dict(iterations=0), xhat.ShapeError, "iterations"),
    (dict(tol=0.0), xhat.ShapeError, "tol: expected a number in"),
])
def test_bad_requests_are_refused_by_name(kwargs, error, match):
    y, _ = _record(SCALAR, 200, 12)
    with pytest.raises(error, match=match):
        fit_noise(SCALAR, y, **{"x0": 0.0, "P0": 1.0, **kwargs})


def test_a_record_too_short_for_the_parameters():
    y, _ = _record(TWO, 3, 13)  # 6 observed scalars, Q and R full: 6 parameters
    with pytest.raises(xhat.DataError, match=r"y: too short a record.*6 free parameters.*only 6"):
        fit_noise(TWO, y, x0=np.zeros(2), P0=np.eye(2))
    y = np.full((40, 1), np.nan)
    y[:2] = 1.0
    with pytest.raises(xhat.DataError, match="only 2 observed"):
        fit_noise(SCALAR, y, x0=0.0, P0=1.0)


def test_parameters_that_are_not_identifiable_are_named():
    hidden = xhat.LinearModel([[0.9, 0.0], [0.0, 0.5]], None, [[1.0, 0.0]],
                              Q=np.eye(2), R=1.0)
    y, _ = _record(hidden, 300, 14)
    with pytest.raises(xhat.ShapeError, match="Q: not identifiable: the outputs never see "
                                              "noise input w2"):
        fit_noise(hidden, y, x0=np.zeros(2), P0=np.eye(2), structure="diagonal")
    with pytest.raises(xhat.ShapeError, match=r"x0: not identifiable.*state x2"):
        fit_noise(hidden, y, x0=np.zeros(2), P0=np.eye(2), fit=("x0",))
    twins = xhat.LinearModel([[0.9, 0.1], [0.0, 0.5]], None, [[1.0, 1.0]], Q=np.eye(2),
                             R=1.0, G=[[1.0, 2.0], [1.0, 2.0]])
    with pytest.raises(xhat.ShapeError, match=r"G: Q is not identifiable.*full column rank"):
        fit_noise(twins, y, x0=np.zeros(2), P0=np.eye(2), fit=("Q",))
    with pytest.raises(xhat.ShapeError, match="Q: a fitted covariance must start positive"):
        fit_noise(SCALAR.replace(Q=0.0), y[:, :1], x0=0.0, P0=1.0)
    correlated = SCALAR.replace(S=0.2)
    with pytest.raises(xhat.ShapeError, match="nonzero S held fixed"):
        fit_noise(correlated, y[:, :1], x0=0.0, P0=1.0)


def test_non_convergence_is_a_warning_and_a_flag_never_a_silent_guess():
    y, _ = _record(SCALAR, 500, 15)
    for method in ("em", "mle"):
        with pytest.warns(xhat.XhatWarning, match=f"{method} did not converge within 2 "):
            fit = fit_noise(SCALAR.replace(Q=5.0, R=0.05), y, x0=0.0, P0=1.0, method=method,
                            iterations=2, tol=1e-14, standard_errors=False)
        assert fit.converged is False and fit.iterations == 2
    with pytest.warns(xhat.XhatWarning, match=r"for series \[0, 1\]"):
        fits = fit_noise(SCALAR.replace(Q=5.0, R=0.05), np.stack([y, y]), x0=0.0, P0=1.0,
                         iterations=2, tol=1e-14, standard_errors=False)
    assert not fits.converged.any()


def test_als_is_dispatched_and_wrapped():
    y, _ = _record(SCALAR, 5000, 16)
    fit = fit_noise(SCALAR.replace(Q=1.0, R=0.5), y, x0=0.0, P0=1.0, method="als")
    assert fit.method == "als" and fit.standard_errors is None
    assert abs(fit.model.Q[0, 0] - 0.5) < 0.2 and abs(fit.model.R[0, 0] - 1.0) < 0.2
    assert fit.log_likelihood == pytest.approx(
        xhat.kalman_filter(fit.model, y, x0=0.0, P0=1.0).log_likelihood, rel=1e-12)
    each = fit_noise(SCALAR, np.stack([y, y]), x0=0.0, P0=1.0, method="als")
    assert len(each.model) == 2


def test_em_iterates_equal_pykalman_em():
    """The same algorithm from the same start: pykalman's ``em`` over the transition and
    observation covariances gives the same iterates (the classic update over the N - 1
    transitions the record sees)."""
    import pykalman

    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    C = np.array([[1.0, 0.0], [0.5, 1.0]])
    truth = xhat.LinearModel(A, None, C, Q=[[0.3, 0.05], [0.05, 0.2]],
                             R=[[0.5, 0.1], [0.1, 0.4]])
    start = xhat.LinearModel(A, None, C, Q=np.eye(2), R=0.1 * np.eye(2))
    y = xhat.simulate(truth, 300, np.zeros(2), seed=71).y
    x0, P0 = np.zeros(2), np.eye(2)
    for iterations in (1, 4):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", xhat.XhatWarning)  # not converged: on purpose
            ours = xhat.fit_noise(start, y, x0=x0, P0=P0, method="em", iterations=iterations,
                                  tol=1e-300, standard_errors=False)
        theirs = pykalman.KalmanFilter(
            transition_matrices=A, observation_matrices=C, transition_covariance=start.Q,
            observation_covariance=start.R, initial_state_mean=x0,
            initial_state_covariance=P0,
            em_vars=["transition_covariance", "observation_covariance"]).em(
                y, n_iter=iterations)
        np.testing.assert_allclose(ours.model.Q, theirs.transition_covariance, rtol=1e-10)
        np.testing.assert_allclose(ours.model.R, theirs.observation_covariance, rtol=1e-10)


# ---- priors (diffuse, stationary) and the outlier gate (issue 11) -------------------------

NILE = np.loadtxt(__import__("pathlib").Path(__file__).parent / "data" / "nile.csv",
                  delimiter=",", skiprows=1)[:, 1]
# a local linear trend: level and slope both non-stationary, two noises
TREND = xhat.LinearModel([[1.0, 1.0], [0.0, 1.0]], None, [[1.0, 0.0]],
                         Q=[[0.5, 0.0], [0.0, 0.05]], R=2.0)


def _dense_check_problem(P0inv):
    from xhat import batch

    model = TWO.replace(B=np.zeros((2, 0)))
    y, _ = _record(TWO, 6, 21)
    y = y.copy()
    y[2, 1] = np.nan
    y3 = y[None]
    x0 = np.array([[0.2, -0.1]])
    b, Mk = batch._unconstrained(model, y3, np.zeros((1, 6, 0)), x0, P0inv, mk=True)
    form = batch.information_form(model, y, np.zeros((6, 0)), x0[0], P0inv)
    dense = np.linalg.inv(batch.block_tridiagonal_matrix(form.Hd, form.Hs).toarray())
    n = model.n
    lag = np.array([dense[k * n:(k + 1) * n, (k + 1) * n:(k + 2) * n] for k in range(6)])
    return model, y3, x0, b, Mk, lag


def test_lag_one_covariance_is_minus_mk_transpose_times_the_next_covariance():
    """Cov(x[k], x[k+1] | Y) = -Mk[k]' P(k+1|N) from the block LDL' factor: against a dense
    inverse of the full-information Hessian (with a gap) and, for a proper prior, against the
    RTS smoother's J[k] P(k+1|N); with a zero prior weight (diffuse) against the dense
    inverse."""
    P0 = np.array([[0.7, 0.1], [0.1, 0.4]])
    model, y3, x0, b, Mk, lag = _dense_check_problem(np.linalg.inv(P0))
    ours = -np.swapaxes(Mk, 1, 2) @ b.covariances[1:]
    np.testing.assert_allclose(ours, lag, rtol=1e-10, atol=1e-13)
    from xhat._em import _smoothed_posterior

    _, _, Ps, J, _ = _smoothed_posterior(model, y3, np.zeros((1, 6, 0)), x0, P0, None)
    np.testing.assert_allclose(ours, J[0] @ Ps[0, 1:], rtol=1e-9, atol=1e-12)
    _, _, _, b, Mk, lag = _dense_check_problem(np.zeros((2, 2)))
    np.testing.assert_allclose(-np.swapaxes(Mk, 1, 2) @ b.covariances[1:], lag, rtol=1e-10,
                               atol=1e-12)


def test_nile_diffuse_fit_reproduces_durbin_and_koopman():
    """D&K (2012, sections 2.10 and 7.2) print sigma2_eps = 15099 and sigma2_eta = 1469.1 for
    the Nile local level model under a diffuse prior. The exact maximizer of the diffuse
    log-likelihood is (15098.52, 1469.176): statsmodels' UnobservedComponents("local level",
    use_exact_diffuse=True) finds the same point and log-likelihood (-633.46456363625). R
    rounds to D&K's 15099; Q is within one unit of their last printed digit (1469.1 is the
    best on their grid of printed digits with R = 15099, tests/test_priors.py)."""
    start = xhat.LinearModel(1.0, None, 1.0, Q=1000.0, R=10000.0)
    mle = fit_noise(start, NILE, P0="diffuse", method="mle", tol=1e-12)
    em = fit_noise(start, NILE, P0="diffuse", method="em", tol=1e-14, iterations=2000)
    dk = xhat.kalman_filter(start.replace(Q=1469.1, R=15099.0), NILE, P0="diffuse")
    for fit in (mle, em):
        R, Q = float(fit.model.R[0, 0]), float(fit.model.Q[0, 0])
        assert fit.converged and fit.P0 == "diffuse"
        assert abs(R - 15099.0) < 0.5 and abs(Q - 1469.1) < 0.1, (R, Q)
        assert abs(R - 15098.52) < 0.1 and abs(Q - 1469.176) < 0.05, (R, Q)  # the exact point
        ll = xhat.kalman_filter(fit.model, NILE, P0=fit.P0).log_likelihood
        assert fit.log_likelihood == pytest.approx(ll, rel=1e-12)
        assert fit.log_likelihood == pytest.approx(-633.46456363625, rel=1e-6)
        assert fit.log_likelihood >= dk.log_likelihood - 1e-9
    _non_decreasing(em.history)
    # the standard errors are the observed information's: second differences of the exact
    # diffuse log-likelihood at the optimum give the same (statsmodels' default OPG and its
    # "oim" differ: 2590/846 and 2580/814)
    theta = np.array([mle.model.R[0, 0], mle.model.Q[0, 0]])
    h = 1e-3 * theta
    hess = np.empty((2, 2))

    def ll(t):
        m = start.replace(R=t[0], Q=t[1])
        return xhat.kalman_filter(m, NILE, P0="diffuse").log_likelihood

    for i in range(2):
        for j in range(2):
            ei, ej = np.eye(2)[i] * h[i], np.eye(2)[j] * h[j]
            hess[i, j] = (ll(theta + ei + ej) - ll(theta + ei - ej) - ll(theta - ei + ej)
                          + ll(theta - ei - ej)) / (4 * h[i] * h[j])
    se = np.sqrt(np.diag(np.linalg.inv(-hess)))
    np.testing.assert_allclose([mle.standard_errors["R"][0, 0], mle.standard_errors["Q"][0, 0]],
                               se, rtol=1e-3)
    np.testing.assert_allclose(se, [3145.5, 1280.4], rtol=1e-3)


def test_diffuse_em_never_decreases_the_diffuse_likelihood_and_agrees_with_mle():
    y, _ = _record(TREND, 400, 22)
    start = TREND.replace(Q=np.diag([2.0, 0.5]), R=0.5)
    kw = dict(P0="diffuse", structure="diagonal", tol=1e-11)
    em = fit_noise(start, y, method="em", iterations=3000, standard_errors=False, **kw)
    mle = fit_noise(start, y, method="mle", **kw)
    _non_decreasing(em.history)
    assert em.history[-1] > em.history[0] + 10
    assert em.log_likelihood == pytest.approx(mle.log_likelihood, rel=1e-7)
    # every entry of the history is the diffuse log-likelihood of an iterate: the last one
    assert em.history[-1] == pytest.approx(
        xhat.kalman_filter(em.model, y, P0="diffuse").log_likelihood, rel=1e-12)
    # a partially diffuse prior: the slope known around 0 with variance 0.1
    part = xhat.priors.Diffuse(states=[0], P_star=np.diag([0.0, 0.1]))
    fit = fit_noise(start, y, x0=[0.0, 0.0], P0=part, method="mle", structure="diagonal")
    assert fit.P0 is part and fit.log_likelihood == pytest.approx(
        xhat.kalman_filter(fit.model, y, x0=[0.0, 0.0], P0=part).log_likelihood, rel=1e-12)


def test_diffuse_prior_refusals_are_named():
    y, _ = _record(TREND, 200, 23)
    for names in (("Q", "R", "x0"), ("Q", "R", "P0")):
        with pytest.raises(xhat.ShapeError, match="nothing to fit"):
            fit_noise(TREND, np.stack([y] * 4), P0="diffuse", fit=names, pooled=True,
                      structure="diagonal")
    with pytest.raises(xhat.ShapeError, match="diffuse"):
        fit_noise(TREND, y, P0="diffuse", gate=0.999, structure="diagonal")
    blind = xhat.LinearModel(np.eye(2), None, [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.DataError, match="does not determine x"):
        fit_noise(blind, y, P0="diffuse", fit=("R",))
    with pytest.raises(xhat.ShapeError, match="P0 is not fitted with P0='stationary'"):
        fit_noise(SCALAR, np.stack([y] * 4), P0="stationary", fit=("Q", "R", "P0"),
                  pooled=True)
    with pytest.raises(xhat.ShapeError, match="gate: method='als'"):
        fit_noise(SCALAR, y, x0=0.0, P0=1.0, method="als", gate=0.999)


def test_stationary_score_is_the_gradient_through_the_lyapunov_equation():
    """With P0 = A P0 A' + G Q G', the MLE score (adjoint Lyapunov term included) against
    central differences of kalman_filter(P0="stationary")'s log-likelihood; with G (q < n)."""
    model = xhat.LinearModel([[0.8, 0.3], [-0.2, 0.6]], None, [[1.0, 0.5]], Q=[[0.4]],
                             R=0.3, G=[[1.0], [0.7]])
    y, _ = _record(model, 60, 24)
    y3, u3 = y[None], np.zeros((1, 60, 0))
    blocks = _mle.Blocks(("Q", "R"), {"Q": "full", "R": "full"},
                         dict(Q=model.Q, R=model.R, P0=np.eye(2)), 1, 1, (model.A, model.G))
    params = blocks.prior(dict(Q=np.array([[0.6]]), R=np.array([[0.2]]), S=np.zeros((1, 1)),
                               x0=np.zeros((1, 2)), P0=np.eye(2)))
    np.testing.assert_allclose(params["P0"], xhat.priors.stationary_covariance(
        model.replace(Q=0.6)), rtol=1e-12)

    def loglik(theta):
        m = model.replace(Q=theta[0], R=theta[1])
        return xhat.kalman_filter(m, y, x0=np.zeros(2), P0="stationary").log_likelihood

    m = model.replace(Q=0.6, R=0.2)
    stats = expected_statistics(m, y3, u3, params["x0"], params["P0"])
    score = _mle.natural_score(blocks, _mle.score_matrices(blocks, stats, params))
    theta, h = np.array([0.6, 0.2]), 1e-6
    fd = [(loglik(theta + h * e) - loglik(theta - h * e)) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(score, fd, rtol=1e-6)
    # without the Lyapunov term the score is visibly wrong on a record this short
    plain = _mle.Blocks(("Q", "R"), blocks.structure, blocks.base, 1, 1)
    wrong = _mle.natural_score(plain, _mle.score_matrices(plain, stats, params))
    assert abs(wrong[0] - fd[0]) > 1e-3 * abs(fd[0])


def test_stationary_em_is_monotone_and_agrees_with_mle():
    """EM under a stationary prior: the M-step maximizes the Q-function with the prior term
    numerically (a generalized EM step), so the likelihood never decreases; at the end EM
    and MLE agree and P0 is the stationary covariance of the fitted model."""
    truth = xhat.LinearModel(0.8, None, 1.0, Q=0.5, R=1.0)
    y, _ = _record(truth, 200, 25)
    start = truth.replace(Q=1.5, R=0.3)
    kw = dict(P0="stationary", tol=1e-12)
    em = fit_noise(start, y, method="em", iterations=3000, standard_errors=False, **kw)
    mle = fit_noise(start, y, method="mle", **kw)
    _non_decreasing(em.history)
    assert em.converged and mle.converged
    assert em.log_likelihood == pytest.approx(mle.log_likelihood, rel=1e-9)
    assert abs(em.model.Q[0, 0] - mle.model.Q[0, 0]) < mle.standard_errors["Q"][0, 0] / 100
    for fit in (em, mle):
        np.testing.assert_allclose(fit.P0, xhat.priors.stationary_covariance(fit.model),
                                   rtol=1e-10)
        assert fit.log_likelihood == pytest.approx(xhat.kalman_filter(
            fit.model, y, P0="stationary").log_likelihood, rel=1e-12)
    # the prior matters on this record: the fit with the prior held at the start's is another
    fixed = fit_noise(start, y, x0=0.0, P0=xhat.priors.stationary_covariance(start),
                      method="mle", tol=1e-12)
    assert abs(fixed.log_likelihood - mle.log_likelihood) > 1e-6


def _outliers(seed=31, N=2000, count=6):
    y, _ = _record(SCALAR, N, seed)
    y = y.copy()
    rng = np.random.default_rng(seed)
    where = rng.choice(np.arange(50, N), count, replace=False)
    sd = np.sqrt(SCALAR.Q[0, 0] / (1 - 0.81) + SCALAR.R[0, 0])  # of y itself
    y[where, 0] += 20 * sd * rng.choice([-1.0, 1.0], count)
    return y, where


def test_the_gate_makes_the_fit_robust_to_planted_outliers():
    """The issue's showcase: six 20-sigma outliers in 2000 samples make R many standard
    errors too large; with gate=0.999 R is within a few standard errors of the truth (EM and
    MLE), and ``rejected`` holds the planted ones (and a handful of false alarms)."""
    y, where = _outliers()
    start = SCALAR.replace(Q=1.0, R=0.3)
    for method in ("em", "mle"):
        plain = fit_noise(start, y, x0=0.0, P0=1.0, method=method)
        assert plain.rejected is None
        err = plain.model.R[0, 0] - SCALAR.R[0, 0]
        assert err > 10 * plain.standard_errors["R"][0, 0], (err, plain.standard_errors)
        gated = fit_noise(start, y, x0=0.0, P0=1.0, method=method, gate=0.999)
        _within(gated, SCALAR, "QR", k=3.0)
        assert gated.rejected.shape == y.shape and gated.rejected.dtype == bool
        assert gated.rejected[where, 0].all() and gated.rejected.sum() <= len(where) + 10
        # the reported log-likelihood is the gated filter's at the fitted model
        r = xhat.kalman_filter(gated.model, y, x0=0.0, P0=1.0, gate=0.999)
        assert gated.log_likelihood == pytest.approx(r.log_likelihood, rel=1e-10)
        np.testing.assert_array_equal(gated.rejected, r.rejected)


def test_the_gate_per_component_and_per_series():
    y, _ = _record(TWO, 1500, 32)
    y = y.copy()
    y[[100, 700], 1] += 30.0
    start = TWO.replace(Q=0.5 * np.eye(2), R=np.eye(2))
    fit = fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), method="mle", gate=0.9999,
                    gate_by="component", standard_errors=False)
    assert fit.rejected[[100, 700], 1].all() and not fit.rejected[[100, 700], 0].any()
    each = fit_noise(start, np.stack([y, y]), x0=np.zeros(2), P0=np.eye(2), method="mle",
                     gate=0.9999, standard_errors=False)
    assert each.rejected.shape == (2, *y.shape)
    np.testing.assert_array_equal(each.rejected[0], each.rejected[1])
    with pytest.raises(xhat.ShapeError, match="gate_by"):
        fit_noise(start, y, x0=np.zeros(2), P0=np.eye(2), gate=0.99, gate_by="sensor")


@pytest.mark.parametrize("case", ["one series with gaps", "three series with inputs and S"])
def test_the_e_steps_shared_posterior_is_the_public_smoother_bit_for_bit(case):
    """The E-step reads the filter and smoother through their kernels, not their entry points
    (``_em._shared_posterior``): the same numbers as ``kalman_filter`` and ``rts_smoother``."""
    from xhat._em import _shared_posterior

    rng = np.random.default_rng(5)
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    if case.startswith("one"):
        model = xhat.LinearModel(A, None, [[1.0, 0.0]], Q=0.1 * np.eye(2), R=[[0.3]])
        u = None
        y = xhat.simulate(model, 300, np.zeros(2), seed=1).y[None]
        y[0, [5, 40, 41]] = np.nan
        x0 = np.array([[0.5, -0.2]])
    else:
        model = xhat.LinearModel(A, [[0.0], [1.0]], np.eye(2), [[0.1], [0.0]],
                                 Q=0.1 * np.eye(2), R=0.3 * np.eye(2),
                                 S=[[0.02, 0.0], [0.0, 0.01]])
        u = rng.standard_normal((3, 300, 1))
        y = np.stack([xhat.simulate(model, u[s], np.zeros(2), seed=s).y for s in range(3)])
        x0 = rng.standard_normal((3, 2))
    P0 = np.array([[1.0, 0.2], [0.2, 0.5]])
    u3 = np.zeros((1, 300, 0)) if u is None else u
    loglik, xs, Ps, _J, rejected = _shared_posterior(model, y, u3, x0, P0)
    ref = xhat.rts_smoother(model, y if len(y) > 1 else y[0], u if u is not None else None,
                            x0=x0 if len(x0) > 1 else x0[0], P0=P0)
    assert np.array_equal(xs.reshape(ref.means.shape), ref.means)
    covs = ref.covariances if ref.covariances.ndim == 3 else ref.covariances[0]
    assert np.array_equal(Ps[0], covs)
    assert loglik == float(np.sum(ref.filter.log_likelihood)) and rejected is None


@pytest.mark.parametrize("n", [2, 32])
def test_the_e_steps_lag_one_sum_is_the_sum_of_products_in_memory_linear_in_the_record(n):
    """``_em._pair_sum``: ``sum_k Cov([x[k]; x[k+1]])`` with ``Cov(x[k], x[k+1]) = J[k]
    Ps[k+1]``, built without an (n^2, n^2) intermediate (at n = 32 that is 8 MB for a record
    of 3 steps, 30 times the inputs)."""
    import tracemalloc

    from xhat._em import _pair_sum

    rng = np.random.default_rng(2)
    N = 3
    Ps, J = rng.standard_normal((N + 1, n, n)), rng.standard_normal((N, n, n))
    tracemalloc.start()
    try:
        out = _pair_sum(Ps, J)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    cross = sum(J[k] @ Ps[k + 1] for k in range(N))
    np.testing.assert_allclose(out[:n, n:], cross, rtol=1e-12, atol=1e-12 * np.abs(cross).max())
    np.testing.assert_allclose(out[n:, :n], cross.T, rtol=1e-12,
                               atol=1e-12 * np.abs(cross).max())
    np.testing.assert_allclose(out[:n, :n], Ps[:-1].sum(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[n:, n:], Ps[1:].sum(axis=0), rtol=1e-12, atol=1e-12)
    assert peak <= 4 * (Ps.nbytes + J.nbytes) + 4096  # (+ a few array headers)


def test_a_pooled_fit_returns_a_held_x0_as_given_and_the_filter_reads_it_back():
    """``NoiseFit.x0`` is (n,) or (S, n) and ``kalman_filter(fit.model, y, x0=fit.x0,
    P0=fit.P0)`` has the fit's log-likelihood: a shared x0 held fixed in a pooled fit was
    returned as (1, n), which the filter refuses for S series."""
    model = xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], None, np.eye(2), Q=np.eye(2),
                             R=np.eye(2))
    y = np.stack([xhat.simulate(model, 200, np.zeros(2), seed=s).y for s in range(3)])
    start = model.replace(Q=0.5 * np.eye(2))
    for x0, shape in ((np.zeros(2), (2,)), (np.zeros((3, 2)), (3, 2))):
        fit = fit_noise(start, y, x0=x0, P0=np.eye(2), pooled=True, standard_errors=False)
        assert np.shape(fit.x0) == shape
        again = xhat.kalman_filter(fit.model, y, x0=fit.x0, P0=fit.P0).log_likelihood
        assert float(np.sum(again)) == pytest.approx(fit.log_likelihood, rel=1e-10)
    one = fit_noise(start, y[:1], x0=np.zeros((1, 2)), P0=np.eye(2), pooled=True,
                    standard_errors=False)
    assert np.shape(one.x0) == (1, 2)


def test_a_pooled_x0_fit_from_per_series_starts_is_one_x0_for_every_series():
    """Pooled, x0 is one mean for all series (the M-step's and the score's); started from one
    x0 per series, MLE's standard errors broke with a raw ValueError (S n parameters, n
    steps) and EM and MLE fitted different things."""
    model = xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], None, np.eye(2), Q=np.eye(2),
                             R=np.eye(2))
    y = np.stack([xhat.simulate(model, 300, np.ones(2), seed=s).y for s in range(3)])
    start = model.replace(Q=0.5 * np.eye(2))
    starts = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 1.0]])
    fits = {method: fit_noise(start, y, x0=starts, P0=np.eye(2), pooled=True,
                              fit=("Q", "R", "x0"), method=method, tol=1e-12)
            for method in ("em", "mle")}
    for fit in fits.values():
        assert fit.x0.shape == (2,) and fit.standard_errors["x0"].shape == (2,)
        assert np.all(np.isfinite(fit.standard_errors["x0"]))
    np.testing.assert_allclose(fits["em"].x0, fits["mle"].x0,
                               atol=0.05 * fits["mle"].standard_errors["x0"].max())
    assert fits["em"].log_likelihood == pytest.approx(fits["mle"].log_likelihood, abs=1e-3)


def test_als_through_fit_noise_with_a_covariance_prior_of_several_states():
    """``method="als"`` with a matrix P0 of n >= 2: comparing it with "stationary" gave an
    array (numpy 2), whose truth value was a raw ValueError."""
    model = xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], None, np.eye(2), Q=np.eye(2),
                             R=np.eye(2))
    y = xhat.simulate(model, 5000, np.zeros(2), seed=1).y
    P0 = np.array([[1.0, 0.2], [0.2, 0.5]])
    fit = fit_noise(model.replace(Q=0.5 * np.eye(2)), y, x0=np.zeros(2), P0=P0,
                    method="als", structure="diagonal")
    assert fit.method == "als" and np.array_equal(fit.P0, P0)
    direct = xhat.als.als_fit(model.replace(Q=0.5 * np.eye(2)), y, x0=np.zeros(2), P0=P0,
                              structure="diagonal")
    np.testing.assert_array_equal(fit.model.Q, direct.Q)
    assert fit.log_likelihood == pytest.approx(
        float(xhat.kalman_filter(fit.model, y, x0=np.zeros(2), P0=P0).log_likelihood),
        rel=1e-12)


def test_q_and_r_by_mle_with_a_nonzero_s_held_fixed():
    """A fixed nonzero S couples Q and R through the joint covariance of [w; v]: the MLE finds
    the optimum of the exact likelihood (its finite-difference gradient vanishes there, on the
    scale of the standard errors) and the truth lies within a few standard errors; EM, which
    has no closed-form update here, is refused pointing to MLE."""
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    S = np.array([[0.05, 0.0], [0.02, 0.03]])
    truth = xhat.LinearModel(A, None, [[1.0, 0.5], [0.0, 1.0]], Q=[[0.2, 0.03], [0.03, 0.1]],
                             R=[[0.3, 0.05], [0.05, 0.2]], S=S)
    y = xhat.simulate(truth, 8000, np.zeros(2), seed=11).y
    start = truth.replace(Q=0.5 * np.eye(2), R=np.eye(2))
    x0, P0 = np.zeros(2), np.eye(2)
    fit = fit_noise(start, y, x0=x0, P0=P0, method="mle")
    assert fit.converged
    np.testing.assert_array_equal(fit.model.S, S)

    def loglik(Q, R):
        m = truth.replace(Q=Q, R=R)
        return float(xhat.kalman_filter(m, y, x0=x0, P0=P0).log_likelihood)

    assert fit.log_likelihood >= loglik(truth.Q, truth.R)
    assert abs(fit.log_likelihood - loglik(fit.model.Q, fit.model.R)) <= 1e-9 * abs(
        fit.log_likelihood)
    Q, R = fit.model.Q, fit.model.R
    for name, i, j in (("Q", 0, 0), ("Q", 0, 1), ("Q", 1, 1), ("R", 0, 0), ("R", 0, 1),
                       ("R", 1, 1)):
        se = fit.standard_errors[name][i, j]
        h = 1e-3 * se
        E = np.zeros((2, 2))
        E[i, j] = E[j, i] = 1.0
        up = loglik(Q + h * E, R) if name == "Q" else loglik(Q, R + h * E)
        down = loglik(Q - h * E, R) if name == "Q" else loglik(Q, R - h * E)
        assert abs((up - down) / (2 * h)) * se < 0.05, name  # flat on the scale of its SE
        true = (truth.Q if name == "Q" else truth.R)[i, j]
        assert abs((Q if name == "Q" else R)[i, j] - true) <= 4 * se, name
    with pytest.raises(xhat.ShapeError, match="method='mle'"):
        fit_noise(start, y, x0=x0, P0=P0, method="em")


@pytest.mark.parametrize("method", ["mle", "em"])
def test_a_start_the_filter_refuses_is_its_numerical_error(method):
    """A prior of 1e12 with a sensor of variance 1e-12: the standard filter refuses the very
    first model; the fit says so with the filter's own error (MLE raised a raw KeyError of the
    optimizer's cache, found by review)."""
    model = xhat.LinearModel([[1, 1], [0, 1]], None, [[1, 0]], Q=1e-14 * np.eye(2), R=1e-12)
    y = xhat.simulate(model, 100, np.ones(2), seed=1).y
    with pytest.raises(xhat.NumericalError, match="lost definiteness"):
        xhat.fit_noise(model, y, x0=np.zeros(2), P0=1e12 * np.eye(2), method=method,
                       fit=("R",))
