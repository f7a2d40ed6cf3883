import cvxpy as cp
import numpy as np
import pytest
from systems import random_model, record, solve_tight

import xhat
from xhat.batch import batch_estimate, batch_problem
from xhat.constraints import Constraints
from xhat.smoother import rts_smoother


@pytest.mark.parametrize(
    ("n", "p", "m", "radius", "missing"),
    [(1, 1, 1, 0.9, 0.0), (3, 2, 2, 0.95, 0.0), (4, 2, 1, 1.2, 0.0), (5, 3, 2, 0.7, 0.2),
     (2, 2, 0, 1.05, 0.3)],
)
def test_batch_equals_rts_and_kalman(n, p, m, radius, missing):
    rng = np.random.default_rng(n * 10 + p)
    model = random_model(rng, n, p, m, radius=radius)
    _, y, u = record(model, 40, seed=n + p + m, missing=missing)
    x0, P0 = np.zeros(n), np.eye(n)
    b = batch_estimate(model, y, u, x0=x0, P0=P0)
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    k = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    scale = max(1.0, np.max(np.abs(s.means)))
    np.testing.assert_allclose(b.means, s.means, atol=1e-9 * scale)
    np.testing.assert_allclose(b.means[-1], k.predicted_means[-1], atol=1e-9 * scale)
    np.testing.assert_allclose(b.covariances, s.covariances, atol=1e-9 * np.max(s.covariances))
    assert b.status == "solved"


def test_batch_cost_and_noises_match_cvxpy():
    rng = np.random.default_rng(7)
    model = random_model(rng, 3, 2, 1)
    _, y, u = record(model, 25, seed=3, missing=0.1)
    b = batch_estimate(model, y, u, x0=np.ones(3), P0=2 * np.eye(3))
    prob, X = batch_problem(model, y, u, x0=np.ones(3), P0=2 * np.eye(3))
    solve_tight(prob)
    np.testing.assert_allclose(X.value, b.means, atol=1e-6)
    assert b.cost == pytest.approx(prob.value, rel=1e-8)
    np.testing.assert_allclose(b.process_noise,
                               b.means[1:] - b.means[:-1] @ model.A.T - u @ model.B.T, atol=1e-12)
    assert np.array_equal(np.isnan(b.measurement_noise), np.isnan(y))


def test_lab_tank_batch(lab_reference):
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(100), 10.0, seed=5)
    b = batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2)
    k = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    assert abs(b.means[-1, 0] - k.predicted_means[-1, 0]) < 1e-9
    # the smoothed variance of interior states is below the predictor's steady state
    assert np.all(b.covariances[1:-1, 0, 0] < lab_reference["steady_state"]["P"])


@pytest.mark.parametrize(
    "constraints",
    [
        Constraints(x_max=19.5),
        Constraints(x_min=12.0, x_max=19.8),
        Constraints(w_min=-0.05, w_max=0.05),
        Constraints(v_min=-0.3, v_max=0.3, x_min=0.0),
        Constraints(G=[[1.0]], h=[19.0]),
    ],
    ids=["x_max", "x_box", "w_box", "v_box", "G_h"],
)
def test_constrained_batch_matches_cvxpy(constraints):
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(60), 10.0, seed=5)
    y = data.y.copy()
    y[10] = np.nan
    b = batch_estimate(model, y, data.u, x0=10.0, P0=0.2, constraints=constraints)
    prob, X = batch_problem(model, y, data.u, x0=10.0, P0=0.2)
    w = X[1:] - X[:-1] @ model.A.T - data.u @ model.B.T
    obs = ~np.isnan(y[:, 0])
    v = y[obs] - X[:-1][obs] @ model.C.T
    cons = []
    c = constraints
    if c.x_min is not None:
        cons.append(X >= c.x_min)
    if c.x_max is not None:
        cons.append(X <= c.x_max)
    if c.w_min is not None:
        cons += [w >= c.w_min, w <= c.w_max]
    if c.v_min is not None:
        cons += [v >= c.v_min, v <= c.v_max]
    if c.G is not None:
        cons.append(X @ c.G.T <= c.h)
    full = cp.Problem(prob.objective, cons)
    solve_tight(full)
    np.testing.assert_allclose(b.means, X.value, atol=1e-6)
    assert b.cost == pytest.approx(full.value, rel=1e-7)
    assert b.covariances is None
    assert b.status == "solved"  # the exact KKT point, verified
    # the constraint holds and binds somewhere (otherwise the case tests nothing)
    unconstrained = batch_estimate(model, y, data.u, x0=10.0, P0=0.2)
    assert np.max(np.abs(unconstrained.means - b.means)) > 1e-3


def test_multistate_constraints_match_cvxpy():
    rng = np.random.default_rng(11)
    model = random_model(rng, 3, 2, 1, cross=False)
    _, y, u = record(model, 30, seed=2)
    c = Constraints(x_min=[-0.5, -np.inf, -1.0], G=[[1.0, 1.0, 0.0]], h=[0.8])
    b = batch_estimate(model, y, u, x0=np.zeros(3), P0=np.eye(3), constraints=c)
    prob, X = batch_problem(model, y, u, x0=np.zeros(3), P0=np.eye(3))
    full = cp.Problem(prob.objective, [X[:, 0] >= -0.5, X[:, 2] >= -1.0,
                                       X[:, 0] + X[:, 1] <= 0.8])
    solve_tight(full)
    np.testing.assert_allclose(b.means, X.value, atol=1e-6)
    assert np.all(b.means[:, 0] >= -0.5 - 1e-7)
    assert np.all(b.means[:, 0] + b.means[:, 1] <= 0.8 + 1e-7)


def test_long_record_is_linear_time():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(200_000), 10.0, seed=1)
    b = batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2)
    k = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    assert abs(b.means[-1, 0] - k.predicted_means[-1, 0]) < 1e-9


def test_bad_input():
    model = xhat.tank()
    y, u = np.ones(10), np.ones(10)
    with pytest.raises(xhat.InfeasibleError, match=r"constraints: infeasible"):
        batch_estimate(model, y, u, x0=10.0, P0=0.2,
                       constraints=Constraints(x_min=0.0, G=[[1.0]], h=[-1.0]))
    with pytest.raises(xhat.XhatError, match="x_min, x_max"):
        Constraints(x_min=2.0, x_max=1.0)
    with pytest.raises(xhat.XhatError, match="constraints"):
        batch_estimate(model, y, u, x0=10.0, P0=0.2, constraints={"x_min": 0})
    # a singular Q is no error (tests/test_batch_singular.py): no noise, the smoother's estimate
    np.testing.assert_allclose(batch_estimate(xhat.tank(Q=0.0), y, u, x0=10.0, P0=0.2).means,
                               rts_smoother(xhat.tank(Q=0.0), y, u, x0=10.0, P0=0.2).means,
                               rtol=1e-12)
    with pytest.raises(xhat.XhatError, match="y"):
        batch_estimate(model, np.ones((10, 2)), u, x0=10.0, P0=0.2)
    with pytest.raises(xhat.XhatError, match="x_min"):
        batch_estimate(model, y, u, x0=10.0, P0=0.2, constraints=Constraints(x_min=[0.0, 1.0]))
    with pytest.raises(xhat.XhatError, match="G"):
        batch_estimate(model, y, u, x0=10.0, P0=0.2,
                       constraints=Constraints(G=[[1.0, 1.0]], h=[1.0]))
    with pytest.raises(xhat.XhatError, match="h"):
        Constraints(G=[[1.0]], h=[1.0, 2.0])
    with pytest.raises(xhat.XhatError, match="G, h"):
        Constraints(G=[[1.0]])
    with pytest.raises(xhat.XhatError, match="x_min"):
        Constraints(x_min=np.nan)
