"""One model per series equals one call per series."""

import dataclasses

import numpy as np
import pytest
from systems import random_model, record

import xhat


@pytest.fixture
def fleet():
    rng = np.random.default_rng(0)
    base = random_model(rng, 3, 2, 1)
    models = [xhat.LinearModel(base.A, base.B, base.C, base.D, Q=base.Q * (1 + i),
                               R=base.R * (0.5 + i)) for i in range(4)]
    N = 60
    u = rng.standard_normal((N, 1))
    y = np.stack([record(m, N, i)[1] for i, m in enumerate(models)])
    y[1, 5] = y[3, 20, 0] = np.nan
    return models, y, u


@pytest.mark.parametrize("estimate", ["kalman", "smoother", "batch", "constrained"])
def test_each_series_is_estimated_with_its_own_model(fleet, estimate):
    models, y, u = fleet
    x0 = np.arange(12.0).reshape(4, 3) / 10
    P0 = np.eye(3) * 2.0

    def call(model, yy, x):
        if estimate == "kalman":
            r = xhat.kalman_filter(model, yy, u, x0=x, P0=P0)
            return r.predicted_means, r.predicted_covariances, r.log_likelihood
        if estimate == "smoother":
            r = xhat.rts_smoother(model, yy, u, x0=x, P0=P0)
            return r.means, r.covariances, r.filter.log_likelihood
        c = xhat.Constraints(x_min=-2.0) if estimate == "constrained" else None
        r = xhat.batch_estimate(model, yy, u, x0=x, P0=P0, constraints=c)
        return r.means, r.covariances, r.cost

    together = call(models, y, x0)
    for i, model in enumerate(models):
        alone = call(model, y[i], x0[i])
        for a, b in zip(together, alone, strict=True):
            if b is None:
                assert a is None
            else:
                np.testing.assert_array_equal(a[i], b)


def test_per_series_priors_and_labels(fleet):
    pd = pytest.importorskip("pandas")
    models, y, u = fleet
    P0 = np.stack([np.eye(3) * (i + 1) for i in range(4)])
    r = xhat.kalman_filter(models, y, u, x0=np.zeros(3), P0=P0)
    one = xhat.kalman_filter(models[2], y[2], u, x0=np.zeros(3), P0=P0[2])
    np.testing.assert_array_equal(r.filtered_means[2], one.filtered_means)
    wide = pd.DataFrame(y[:, :, 0].T, columns=["a", "b", "c", "d"])
    two = [xhat.LinearModel(m.A, m.B, m.C[:1], m.D[:1], Q=m.Q, R=m.R[:1, :1]) for m in models]
    f = xhat.kalman_filter(two, wide, u, x0=np.zeros(3), P0=np.eye(3), series="columns")
    assert list(f.to_pandas().index.get_level_values(0).unique()) == ["a", "b", "c", "d"]


def test_bad_fleets_are_refused(fleet):
    models, y, u = fleet
    with pytest.raises(xhat.ShapeError, match="y: expected one series per model"):
        xhat.kalman_filter(models, y[:3], u, x0=np.zeros(3), P0=np.eye(3))
    with pytest.raises(xhat.ShapeError, match=r"model\[1\]: expected a LinearModel"):
        xhat.kalman_filter([models[0], "tank"], y[:2], u, x0=np.zeros(3), P0=np.eye(3))
    with pytest.raises(xhat.ShapeError, match=r"model\[1\]: expected the dimensions"):
        xhat.kalman_filter([models[0], xhat.tank()], y[:2], u, x0=np.zeros(3), P0=np.eye(3))
    with pytest.raises(xhat.ShapeError, match="model: expected a LinearModel or a non-empty"):
        xhat.kalman_filter([], y, u, x0=np.zeros(3), P0=np.eye(3))
    with pytest.raises(xhat.ShapeError, match=r"P0: expected \(3, 3\) shared or \(4, 3, 3\)"):
        xhat.kalman_filter(models, y, u, x0=np.zeros(3), P0=np.ones((2, 3, 3)))


@pytest.mark.parametrize("estimate", ["kalman", "smoother", "batch"])
def test_a_batch_of_any_shape_takes_its_models_in_row_major_order(fleet, estimate):
    """y of batch shape (2, 2) with four models: the (4,) run, reshaped; x0 and P0 per series
    with the batch shape in front."""
    models, y, u = fleet
    func = {"kalman": xhat.kalman_filter, "smoother": xhat.rts_smoother,
            "batch": xhat.batch_estimate}[estimate]
    x0 = np.arange(12.0).reshape(4, 3) / 10
    P0 = np.stack([np.eye(3) * (i + 1) for i in range(4)])
    flat = func(models, y, u, x0=x0, P0=P0)
    square = func(models, y.reshape(2, 2, *y.shape[1:]), u, x0=x0.reshape(2, 2, 3),
                  P0=P0.reshape(2, 2, 3, 3))
    for f in dataclasses.fields(flat):
        a, b = getattr(square, f.name), getattr(flat, f.name)
        if isinstance(b, np.ndarray):
            assert a.shape == (2, 2, *b.shape[1:]), f.name
            np.testing.assert_array_equal(a.reshape(b.shape), b, err_msg=f.name)


def test_a_batch_of_any_shape_refuses_the_wrong_count_or_prior(fleet):
    models, y, u = fleet
    y4 = y.reshape(2, 2, *y.shape[1:])
    with pytest.raises(xhat.ShapeError, match=r"y: expected one series per model, shape "
                       r"\(3, N, 2\) \(or a batch of 3 series\) for the 3 models"):
        xhat.kalman_filter(models[:3], y4, u, x0=np.zeros(3), P0=np.eye(3))
    with pytest.raises(xhat.ShapeError, match=r"x0: expected \(3,\) shared or \(2, 2, 3\)"):
        xhat.kalman_filter(models, y4, u, x0=np.zeros((4, 3)), P0=np.eye(3))


@pytest.mark.parametrize("P0", ["stationary", "diffuse"])
def test_a_prior_by_name_is_resolved_per_model(P0):
    fleet = [xhat.tank(), xhat.tank().replace(R=[[0.2]])]
    y = np.random.default_rng(0).standard_normal((2, 20, 1)) + 2.0
    u = np.ones(20)
    for estimate in (xhat.kalman_filter, xhat.rts_smoother):
        both = estimate(fleet, y, u, P0=P0)
        for i, m in enumerate(fleet):
            alone = estimate(m, y[i], u, P0=P0)
            ours = both.means[i] if hasattr(both, "means") else both.predicted_means[i]
            theirs = alone.means if hasattr(alone, "means") else alone.predicted_means
            np.testing.assert_array_equal(ours, theirs)
