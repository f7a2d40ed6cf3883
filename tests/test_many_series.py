"""Leading batch dimensions: many series of one model give the same as separate calls."""

import numpy as np
import pytest
from systems import random_model

import xhat

SHAPE = (2, 3)


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(8)
    model = random_model(rng, 3, 2, 1, radius=0.95)
    N = 25
    y = rng.standard_normal((*SHAPE, N, 2))
    u_shared = rng.standard_normal((N, 1))
    u_each = rng.standard_normal((*SHAPE, N, 1))
    x0_each = rng.standard_normal((*SHAPE, 3))
    return model, y, u_shared, u_each, x0_each


def _each(shape):
    return [np.unravel_index(i, shape) for i in range(int(np.prod(shape)))]


ESTIMATORS = {
    "kalman_filter": (lambda m, y, u, x0: xhat.kalman_filter(m, y, u, x0=x0, P0=np.eye(3)),
                      ["predicted_means", "filtered_means", "predicted_covariances",
                       "innovations", "log_likelihood"]),
    "square_root": (lambda m, y, u, x0: xhat.kalman_filter(m, y, u, x0=x0, P0=np.eye(3),
                                                           method="square_root"),
                    ["predicted_means", "filtered_covariances", "log_likelihood"]),
    "rts_smoother": (lambda m, y, u, x0: xhat.rts_smoother(m, y, u, x0=x0, P0=np.eye(3)),
                     ["means", "covariances"]),
    "batch_estimate": (lambda m, y, u, x0: xhat.batch_estimate(m, y, u, x0=x0, P0=np.eye(3)),
                       ["means", "process_noise", "measurement_noise", "cost", "covariances"]),
    "steady_state_filter": (lambda m, y, u, x0: xhat.steady_state_filter(m, y, u, x0=x0),
                            ["predicted_means", "filtered_means", "log_likelihood"]),
}


@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("inputs", ["shared", "each"])
@pytest.mark.parametrize("gaps", [False, True])
def test_batch_equals_separate_calls(problem, name, inputs, gaps):
    model, y, u_shared, u_each, x0_each = problem
    if gaps and name == "steady_state_filter":
        pytest.skip("the fixed-gain filter refuses gaps")
    y = y.copy()
    if gaps:
        y[0, 1, 4, 0] = np.nan  # series differ in their gaps, so in their covariances
        y[1, 2, 7:9] = np.nan
    u = u_shared if inputs == "shared" else u_each
    run, fields = ESTIMATORS[name]
    together = run(model, y, u, x0_each)
    for idx in _each(SHAPE):
        alone = run(model, y[idx], u if inputs == "shared" else u[idx], x0_each[idx])
        for f in fields:
            got = np.asarray(getattr(together, f))[idx]
            np.testing.assert_allclose(got, getattr(alone, f), rtol=1e-12, atol=1e-12,
                                       err_msg=f"{name}.{f}{idx}")


def test_estimator_system_and_mhe_take_batches(problem):
    model, y, u_shared, _, x0_each = problem
    est = xhat.kalman(model)
    out = est.simulate(u_shared, y, x0_each)
    mhe = xhat.MovingHorizonEstimator(model, 4, x0=np.zeros(3), P0=np.eye(3))
    r = mhe.run(y, u_shared)
    assert out.shape == (*SHAPE, y.shape[-2], model.p + model.n)
    assert r.means.shape == (*SHAPE, y.shape[-2] + 1, 3)
    for idx in _each(SHAPE):
        np.testing.assert_allclose(out[idx], est.simulate(u_shared, y[idx], x0_each[idx]),
                                   rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(r.means[idx], mhe.run(y[idx], u_shared).means, atol=1e-13)


def test_shared_covariances_are_views_not_copies(problem):
    model, y, u_shared, _, x0_each = problem
    r = xhat.kalman_filter(model, y, u_shared, x0=x0_each, P0=np.eye(3))
    assert r.predicted_covariances.shape == (*SHAPE, y.shape[-2] + 1, 3, 3)
    assert r.predicted_covariances.strides[0] == 0
    assert np.shape(r.log_likelihood) == SHAPE


def test_batch_shape_mismatch_is_named(problem):
    model, y, _, u_each, x0_each = problem
    with pytest.raises(xhat.XhatError, match="u"):
        xhat.kalman_filter(model, y, u_each[:1], x0=x0_each, P0=np.eye(3))
    with pytest.raises(xhat.XhatError, match="x0"):
        xhat.kalman_filter(model, y, u_each, x0=x0_each[:1], P0=np.eye(3))
