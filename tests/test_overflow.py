"""Overflow is an error naming what overflowed and where, never a result (NaN means, a NaN or
infinite log-likelihood, a covariance that grows to infinity)."""

from __future__ import annotations

import numpy as np
import pytest

import xhat

N = 20
ESTIMATORS = {
    "filter": lambda m, y, u, **kw: xhat.kalman_filter(m, y, u, **kw),
    "square root": lambda m, y, u, **kw: xhat.kalman_filter(m, y, u, method="square_root",
                                                            **kw),
    "means only": lambda m, y, u, **kw: xhat.kalman_filter(m, y, u, store="means", **kw),
    "smoother": lambda m, y, u, **kw: xhat.rts_smoother(m, y, u, **kw),
}


def test_values_beyond_floating_point_are_refused_before_anything_runs():
    u = np.ones(N)
    u[5] = 1e308  # its square, in every weighted residual, is infinite
    for run in (*ESTIMATORS.values(),
                lambda m, y, u, **kw: xhat.batch_estimate(m, y, u, **kw)):
        with pytest.raises(xhat.DataError, match="u: value 1e\\+308 at sample 5"):
            run(xhat.tank(), np.full(N, 2.0), u, x0=10.0, P0=0.2)


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_estimates_that_overflow_in_the_recursion_are_an_error(name):
    # an unstable mode (2) that no output sees, started at 1 with no uncertainty: its mean
    # doubles every step and overflows at step 1023
    model = xhat.LinearModel(np.diag([2.0, 0.5]), None, [[0.0, 1.0]], Q=np.diag([0.0, 1.0]),
                             R=1.0)
    with pytest.raises(xhat.NumericalError,
                       match=r"state estimate overflowed at sample 1023: .*do not see"):
        ESTIMATORS[name](model, np.ones(1100), None, x0=[1.0, 0.0], P0=np.diag([0.0, 1.0]))


def test_a_log_likelihood_that_overflows_is_an_error_not_minus_infinity():
    model = xhat.LinearModel(0.9, 1e100, 0.1, Q=0.1, R=0.1)
    u = np.zeros(N)
    u[5] = 1e100  # the state reaches 1e200: its innovation's square is infinite
    y = np.full(N, 2.0)
    for run, what in ((lambda: xhat.kalman_filter(model, y, u, x0=1.0, P0=1.0), "log-lik"),
                      (lambda: xhat.steady_state_filter(model, y, u, x0=1.0), "log-lik"),
                      (lambda: xhat.batch_estimate(model, y, u, x0=1.0, P0=1.0), "cost")):
        with pytest.raises(xhat.NumericalError, match=f"{what}.* overflowed"):
            run()


def test_simulation_that_overflows_is_an_error():
    model = xhat.LinearModel(1e10, 1.0, 1.0, Q=1.0, R=1.0)
    with pytest.raises(xhat.NumericalError, match="simulated state overflowed at sample 31"):
        xhat.simulate(model, np.ones(40), 1.0, seed=1)


@pytest.mark.parametrize("method", ["standard", "square_root"])
def test_a_covariance_growing_without_bound_is_an_error(method):
    # the unstable mode 2 is not seen: its variance grows like 4^k and overflows near k = 512
    model = xhat.LinearModel([[2.0, 0.0], [0.0, 0.5]], None, [[0.0, 1.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.NumericalError,
                       match=r"predicted covariance P overflowed at sample 51\d.*detectable"):
        xhat.kalman_filter(model, np.ones(2000), x0=[0.0, 0.0], P0=np.eye(2), method=method)
    # a shorter record, where nothing overflows, is fine
    r = xhat.kalman_filter(model, np.ones(100), x0=[0.0, 0.0], P0=np.eye(2), method=method)
    assert np.isfinite(r.predicted_covariances).all()


def test_constrained_full_information_that_overflows_is_an_error():
    model = xhat.LinearModel(0.5, 1e150, 1.0, Q=1.0, R=1.0)
    u = np.zeros(N)
    u[5] = 1e150
    with pytest.raises(xhat.NumericalError, match="overflowed"):
        xhat.batch_estimate(model, np.ones(N), u, x0=0.0, P0=1.0,
                            constraints=xhat.Constraints(x_max=1e300))


def test_an_estimator_system_whose_output_overflows_is_an_error():
    est = xhat.kalman(xhat.LinearModel(0.999, 1e156, 1.0, Q=1.0, R=1.0))
    with pytest.raises(xhat.NumericalError, match="estimator's output overflowed at sample"):
        est.simulate(np.full(N, 1e154), np.ones(N), 0.0)
