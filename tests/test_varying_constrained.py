"""Constrained full information of time-varying models: the exact QP with step k's weights."""

import cvxpy as cp
import numpy as np
import pytest

import xhat


def _model(rng, N=15, n=2, p=1, singular=False):
    A = np.stack([np.array([[0.95, 0.1], [0.0, 0.9]]) + 0.05 * rng.standard_normal((n, n))
                  for _ in range(N)])
    C = np.stack([np.array([[1.0, 0.0]]) + 0.1 * rng.standard_normal((p, n)) for _ in range(N)])
    R = np.stack([np.eye(p) * (0.1 + 0.1 * (k % 3)) for k in range(N)])
    if singular:
        G = np.stack([np.array([[0.0], [1.0]]) + 0.05 * rng.standard_normal((n, 1))
                      for _ in range(N)])
        return xhat.LinearModel(A, np.ones((n, 1)) * 0.1, C, Q=0.2, R=R, G=G)
    Q = np.stack([np.eye(n) * (0.05 + 0.02 * k) for k in range(N)])
    return xhat.LinearModel(A, np.ones((n, 1)) * 0.1, C, Q=Q, R=R)


def _data(model, seed, missing=()):
    rng = np.random.default_rng(seed)
    N = model.steps
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, np.zeros(model.n), seed=seed).y.copy()
    for k in missing:
        y[k] = np.nan
    return y, u


def _cvxpy(model, y, u, x0, P0, cons):
    """The lab's cost over the states with step k's matrices, as cvxpy writes it."""
    N, n = y.shape[0], model.n
    X = cp.Variable((N + 1, n))
    terms = [cp.quad_form(X[0] - x0, np.linalg.inv(P0))]
    extra = []
    for k in range(N):
        w = X[k + 1] - model.A[k] @ X[k] - model.B @ u[k]
        o = ~np.isnan(y[k])
        v = y[k][o] - model.C[k][o] @ X[k]
        Qx = model.Qx[k] if model.Qx.ndim == 3 else model.Qx
        lam, V = np.linalg.eigh(Qx)
        keep = lam > 1e-10 * lam.max()
        terms.append(cp.sum_squares(np.diag(lam[keep] ** -0.5) @ V[:, keep].T @ w))
        if (~keep).any():
            extra.append(V[:, ~keep].T @ w == 0)
        if o.any():
            terms.append(cp.quad_form(v, np.linalg.inv(model.R[k][np.ix_(o, o)])))
    cons_list = extra + cons(X)
    cp.Problem(cp.Minimize(cp.sum(terms)), cons_list).solve(
        solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    return X.value


@pytest.mark.parametrize("singular", [False, True])
def test_binding_bounds_are_the_exact_optimum_and_loose_ones_change_nothing(singular):
    rng = np.random.default_rng(1)
    model = _model(rng, singular=singular)
    y, u = _data(model, 2, missing=(4,))
    x0, P0 = np.zeros(2), np.eye(2)
    free = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    loose = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                                constraints=xhat.Constraints(x_max=1e3 * np.abs(free.means).max()))
    np.testing.assert_allclose(loose.means, free.means, rtol=1e-10, atol=1e-12)
    assert loose.cost == pytest.approx(free.cost, rel=1e-10)
    cap = np.quantile(free.means[:, 1], 0.6)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                            constraints=xhat.Constraints(x_max=[np.inf, cap]))
    assert b.status == "solved" and b.means[:, 1].max() <= cap and np.any(b.means[:, 1] == cap)
    want = _cvxpy(model, y, u, x0, P0, lambda X: [X[:, 1] <= cap])
    np.testing.assert_allclose(b.means, want, atol=1e-6 * np.abs(want).max())
    if singular:  # the noise of every step stays in the range of its own G[k]
        for k in range(model.steps):
            G = model.G[k]
            r = b.process_noise[k] - G @ np.linalg.pinv(G) @ b.process_noise[k]
            assert np.abs(r).max() <= 1e-10 * np.abs(b.process_noise).max()


def test_bounds_on_the_noises_use_each_steps_matrices():
    rng = np.random.default_rng(3)
    model = _model(rng)
    y, u = _data(model, 4)
    x0, P0 = np.zeros(2), np.eye(2)
    free = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    wmax = 0.8 * np.abs(free.process_noise).max()
    vmax = 0.8 * np.abs(free.measurement_noise).max()
    c = xhat.Constraints(w_min=-wmax, w_max=wmax, v_min=-vmax, v_max=vmax)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=c)
    assert np.abs(b.process_noise).max() <= wmax * (1 + 1e-12)
    assert np.abs(b.measurement_noise).max() <= vmax * (1 + 1e-12)

    def rows(X):
        out = []
        for k in range(model.steps):
            w = X[k + 1] - model.A[k] @ X[k] - model.B @ u[k]
            v = y[k] - model.C[k] @ X[k]
            out += [w <= wmax, w >= -wmax, v <= vmax, v >= -vmax]
        return out

    want = _cvxpy(model, y, u, x0, P0, rows)
    np.testing.assert_allclose(b.means, want, atol=1e-6 * np.abs(want).max())


def test_equal_matrices_give_the_time_invariant_answer():
    rng = np.random.default_rng(5)
    A = np.array([[0.9, 0.2], [0.0, 0.8]])
    C = np.array([[1.0, 0.5]])
    ti = xhat.LinearModel(A, [[0.1], [0.2]], C, Q=np.eye(2) * 0.1, R=0.2)
    N = 20
    tv = xhat.LinearModel(np.stack([A] * N), [[0.1], [0.2]], np.stack([C] * N),
                          Q=np.eye(2) * 0.1, R=0.2)
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(ti, u, np.zeros(2), seed=6).y
    y[3] = np.nan
    c = xhat.Constraints(x_min=np.quantile(xhat.rts_smoother(ti, y, u, x0=np.zeros(2),
                                                             P0=np.eye(2)).means, 0.3))
    a = xhat.batch_estimate(ti, y, u, x0=np.zeros(2), P0=np.eye(2), constraints=c)
    b = xhat.batch_estimate(tv, y, u, x0=np.zeros(2), P0=np.eye(2), constraints=c)
    np.testing.assert_allclose(b.means, a.means, rtol=1e-10, atol=1e-12)
    assert b.cost == pytest.approx(float(a.cost), rel=1e-10)
    # a batch of series, each its own QP
    ys = np.stack([y, xhat.simulate(ti, u, np.zeros(2), seed=7).y])
    both = xhat.batch_estimate(tv, ys, u, x0=np.zeros(2), P0=np.eye(2), constraints=c)
    np.testing.assert_allclose(both.means[0], b.means, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("P0", [np.eye(2) * 0.3, np.diag([0.3, 0.0])])
def test_whole_record_assembly_equals_the_step_by_step_one(P0, monkeypatch):
    """A model definite at every step has its normal equations formed for the whole record at
    once (``_varying_batch``); the step-by-step assembly that singular steps need gives the same
    QP and the same answer, with a known state component (P0 singular) too."""
    from xhat import _varying_batch

    rng = np.random.default_rng(51)
    model = _model(rng, N=30)
    y, u = _data(model, 52, missing=(3, 11))
    cons = xhat.Constraints(x_min=[-0.2, -np.inf], x_max=[0.25, np.inf])
    fast = xhat.batch_estimate(model, y, u, x0=np.zeros(2), P0=P0, constraints=cons)
    monkeypatch.setattr(_varying_batch, "definite", lambda model: False)
    ref = xhat.batch_estimate(model, y, u, x0=np.zeros(2), P0=P0, constraints=cons)
    assert fast.status == ref.status
    np.testing.assert_allclose(fast.means, ref.means, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(fast.cost, ref.cost, rtol=1e-9)
    np.testing.assert_allclose(fast.measurement_noise, ref.measurement_noise, rtol=1e-9,
                               atol=1e-11)
    x = fast.means[:, 0]
    assert x.max() <= 0.25 + 1e-12 and x.min() >= -0.2 - 1e-12
    assert np.isclose(x, 0.25, rtol=0, atol=1e-12).any()  # the bound is active
