"""Constraints as rows over the stacked states: each kind, checked on a known trajectory."""

import numpy as np
import pytest

import xhat


def _model():
    return xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], [[1.0], [0.5]], [[1.0, 0.0]],
                            Q=0.1 * np.eye(2), R=0.2)


def test_rows_evaluate_states_noises_and_linear_inequalities():
    model = _model()
    rng = np.random.default_rng(0)
    N = 6
    X = rng.standard_normal((N + 1, 2))
    u = rng.standard_normal((N, 1))
    y = rng.standard_normal((N, 1))
    y[2] = np.nan
    c = xhat.Constraints(x_min=-1.0, w_max=[0.5, np.inf], v_min=-0.3, G=[[1.0, 1.0]], h=[2.0])
    A, lo, hi = c.rows(model, y, u)
    r = A @ X.ravel()
    w = X[1:] - X[:-1] @ model.A.T - u @ model.B.T
    v = (y - X[:-1] @ model.C.T)[:, 0]
    obs = ~np.isnan(y[:, 0])
    # order: state box, noise box, measurement box (observed samples only), G x <= h
    k = (N + 1) * 2
    np.testing.assert_allclose(r[:k], X.ravel())
    assert np.all(lo[:k] == -1.0) and np.all(np.isinf(hi[:k]))
    shift = (u @ model.B.T).ravel()
    np.testing.assert_allclose(r[k:k + 2 * N] - shift, w.ravel(), atol=1e-12)
    np.testing.assert_allclose(hi[k:k + 2 * N] - shift, np.tile([0.5, np.inf], N))
    k2 = k + 2 * N
    m = int(obs.sum())
    # C x in [y - v_max, y - v_min]  <=>  v in [v_min, v_max]
    np.testing.assert_allclose(y[obs, 0] - r[k2:k2 + m], v[obs], atol=1e-12)
    np.testing.assert_allclose(hi[k2:k2 + m], y[obs, 0] + 0.3)
    np.testing.assert_allclose(r[k2 + m:], X @ [1.0, 1.0])
    np.testing.assert_allclose(hi[k2 + m:], 2.0)


def test_empty_and_scalar_bounds():
    c = xhat.Constraints()
    assert c.is_empty
    A, lo, hi = c.rows(_model(), np.ones((3, 1)), np.ones((3, 1)))
    assert A.shape == (0, 8) and lo.size == hi.size == 0
    with pytest.raises(xhat.XhatError, match="x_max"):
        xhat.Constraints(x_max=[[1.0]])
    with pytest.raises(xhat.XhatError, match="G"):
        xhat.Constraints(G="abc", h=[1.0])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(x_min=np.inf), "x_min"),
        (dict(x_max=-np.inf), "x_max"),
        (dict(w_min=[0.0, np.inf]), "w_min"),
        (dict(w_max=-np.inf), "w_max"),
        (dict(v_min=np.inf), "v_min"),
        (dict(v_max=[-np.inf]), "v_max"),
        (dict(x_min=[0.0, 2.0], x_max=1.0), "x_min, x_max"),
        (dict(v_min=1.0, v_max=[2.0, 0.5]), "v_min, v_max"),
        (dict(G=[[1.0, 0.0]], h=[-np.inf]), "h"),
        (dict(G=[[0.0, 0.0]], h=[-1.0]), "G, h"),
    ],
)
def test_impossible_bounds_are_refused(kwargs, name):
    # each of these admits no estimate at all; they used to be dropped without a word
    with pytest.raises(xhat.InfeasibleError, match=name) as info:
        xhat.Constraints(**kwargs)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("name", ["x_min", "x_max", "w_min", "v_max"])
def test_nan_bounds_are_refused(name):
    with pytest.raises(xhat.XhatError, match=name):
        xhat.Constraints(**{name: [0.0, np.nan]})
    with pytest.raises(xhat.XhatError, match="h"):
        xhat.Constraints(G=[[1.0, 0.0]], h=[np.nan])


def test_open_sides_and_infinite_h_constrain_nothing():
    model = _model()
    y, u = np.ones((4, 1)), np.ones((4, 1))
    c = xhat.Constraints(x_min=-np.inf, x_max=np.inf, G=[[1.0, 0.0], [0.0, 1.0]],
                         h=[np.inf, 3.0])
    assert c.G.shape == (1, 2) and c.h.tolist() == [3.0]   # the h = inf row is no row
    A, lo, hi = c.rows(model, y, u)
    assert A.shape == (10 + 5, 10)
    assert np.all(np.isinf(lo[:10])) and np.all(np.isinf(hi[:10]))
    assert xhat.Constraints(G=[[1.0, 0.0]], h=[np.inf]).is_empty
    # x_min == x_max pins a component: allowed
    assert not xhat.Constraints(x_min=[1.0, -np.inf], x_max=[1.0, np.inf]).is_empty
    # open sides and an inactive row leave the unconstrained estimate, to rounding
    b = xhat.batch_estimate(model, y, u, x0=np.zeros(2), P0=np.eye(2), constraints=c)
    free = xhat.batch_estimate(model, y, u, x0=np.zeros(2), P0=np.eye(2))
    assert np.all(free.means[:, 1] < 3.0)
    np.testing.assert_allclose(b.means, free.means, rtol=1e-12, atol=0)
    assert b.status == "solved"
