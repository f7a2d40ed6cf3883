"""Full information with a singular prior covariance P0 (a known initial state, P0 = 0, or a
prior that pins some directions): the exact problem, x[0] - x0 in the range of P0."""

import cvxpy as cp
import numpy as np
import pytest
from systems import random_model, rescaled

import xhat
from xhat import batch
from xhat.batch import prior_weight
from xhat.smoother import rts_smoother


def factor(P):
    """F with P = F F' and independent columns (none for P = 0)."""
    lam, V = np.linalg.eigh(P)
    keep = lam > 1e-12 * max(lam.max(), np.finfo(float).tiny)
    return V[:, keep] * np.sqrt(lam[keep])


def outside(P, d):
    """The part of d outside the range of P."""
    F = factor(P)
    return d - F @ np.linalg.lstsq(F, d, rcond=None)[0] if F.shape[1] else d


def condensed(model, y, u, x0, P0):
    """The problem over z = (a, e): x[0] = x0 + F a, x[k+1] = A x[k] + B u[k] + Fq e[k] with
    P0 = F F', Qx = Fq Fq' (S = 0), cost |a|^2 + sum |e_k|^2 + |v_k|^2_{R^-1} (observed
    outputs): an independent formulation without generalized inverses or equalities.
    Returns the states as ``Phi z + c`` (N+1, n, nz), (N+1, n) and the rows ``M z - b``."""
    n, N = model.n, len(y)
    F, Fq = factor(P0), factor(model.Qx)
    r, q = F.shape[1], Fq.shape[1]
    nz = r + N * q
    Phi = [np.hstack([F, np.zeros((n, N * q))])]
    c = [np.asarray(x0, float)]
    rows, rhs = [np.hstack([np.eye(r), np.zeros((r, N * q))])], [np.zeros(r)]
    for k in range(N):
        o = ~np.isnan(y[k])
        Lr = np.linalg.cholesky(np.linalg.inv(model.Ry[np.ix_(o, o)])).T
        rows.append(Lr @ model.C[o] @ Phi[k])
        rhs.append(Lr @ (y[k, o] - model.C[o] @ c[k] - model.D[o] @ u[k]))
        sel = np.zeros((q, nz))
        sel[:, r + k * q:r + (k + 1) * q] = np.eye(q)
        rows.append(sel)
        rhs.append(np.zeros(q))
        Phi.append(model.A @ Phi[k] + Fq @ sel)
        c.append(model.A @ c[k] + model.B @ u[k])
    return np.array(Phi), np.array(c), np.vstack(rows), np.concatenate(rhs)


def dense_optimum(model, y, u, x0, P0):
    """The unconstrained optimum of :func:`condensed`, its cost J and the posterior
    covariances of the states (M has independent columns: Cov z = (M'M)^-1)."""
    Phi, c, M, b = condensed(model, y, u, x0, P0)
    z = np.linalg.lstsq(M, b, rcond=None)[0]
    cov = Phi @ np.linalg.inv(M.T @ M) @ Phi.transpose(0, 2, 1)
    return Phi @ z + c, float(np.sum((M @ z - b) ** 2)), cov


def cvxpy_optimum(model, y, u, x0, P0, x_min=-np.inf, x_max=np.inf):
    """The optimum of :func:`condensed` with ``x_min <= x[k] <= x_max``, by cvxpy and
    Clarabel."""
    Phi, c, M, b = condensed(model, y, u, x0, P0)
    z = cp.Variable(M.shape[1])
    K, n = c.shape
    X = Phi.reshape(K * n, -1) @ z + c.reshape(-1)
    lo, hi = (np.tile(np.broadcast_to(v, (n,)), K) for v in (x_min, x_max))
    cons = ([X >= lo] if np.isfinite(lo).all() else []) + \
        ([X <= hi] if np.isfinite(hi).all() else [])
    cp.Problem(cp.Minimize(cp.sum_squares(M @ z - b)), cons).solve(
        solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return (Phi @ z.value + c), float(np.sum((M @ z.value - b) ** 2))


def _noise_model(rng, n=3, q=1, p=2, singular_A=False):
    """Noise through G (q < n, singular Qx), no cross-covariance."""
    A = rng.standard_normal((n, n))
    if singular_A:
        A = np.outer(A[0], A[1])
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    return xhat.LinearModel(A, rng.standard_normal((n, 1)), rng.standard_normal((p, n)),
                            rng.standard_normal((p, 1)), Q=0.5 * np.eye(q), R=0.3 * np.eye(p),
                            G=rng.standard_normal((n, q)))


def _pinning(rng, n, rank):
    """A P0 of this rank whose range is not along the axes."""
    F = rng.standard_normal((n, rank))
    return F @ F.T


def _record(model, N, seed):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((N, model.m))
    return xhat.simulate(model, u, np.zeros(model.n), seed=rng).y, u


@pytest.mark.parametrize("rank", [0, 1, 2])
def test_unconstrained_is_the_smoother_and_the_optimum_over_the_range_of_P0(rank):
    rng = np.random.default_rng(rank)
    model = random_model(rng, 3, 2, 1, cross=False)
    y, u = _record(model, 14, seed=10 + rank)
    x0, P0 = rng.standard_normal(3), _pinning(rng, 3, rank)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    np.testing.assert_allclose(b.means, s.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.covariances, s.covariances, rtol=1e-12, atol=1e-12)
    X, J, cov = dense_optimum(model, y, u, x0, P0)
    scale = np.abs(X).max()
    np.testing.assert_allclose(b.means, X, atol=1e-9 * scale)
    np.testing.assert_allclose(b.covariances, cov, atol=1e-9 * np.abs(cov).max())
    assert b.cost == pytest.approx(J, rel=1e-9)  # the prior weighed by a generalized inverse
    # the estimate's x[0] - x0 lies in the range of P0
    assert np.abs(outside(P0, b.means[0] - x0)).max() <= 1e-12 * scale
    assert b.status == "solved"


def test_a_known_initial_state_is_kept_exactly():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(30), 10.0, seed=5)
    x0, P0 = np.array([10.0]), np.zeros((1, 1))
    free = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.0)
    X, J, cov = dense_optimum(model, data.y, data.u, x0, P0)
    np.testing.assert_allclose(free.means, X, atol=1e-12 * 10.0)
    np.testing.assert_allclose(free.covariances, cov, atol=1e-12 * np.abs(cov).max())
    assert free.means[0, 0] == 10.0 and free.cost == pytest.approx(J, rel=1e-10)
    x_max = np.quantile(free.means, 0.6)
    b = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.0,
                            constraints=xhat.Constraints(x_max=x_max))
    assert b.status == "solved" and b.means[0, 0] == 10.0 and b.means.max() <= x_max
    assert np.any(b.means == x_max)
    want, J = cvxpy_optimum(model, data.y, data.u, x0, P0, x_max=x_max)
    # a bound that x0 violates leaves no trajectory
    with pytest.raises(xhat.InfeasibleError):
        xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.0,
                            constraints=xhat.Constraints(x_min=10.5))
    np.testing.assert_allclose(b.means, want, atol=1e-7 * 10.0)
    assert b.cost == pytest.approx(J, rel=1e-7)


def test_singular_P0_and_singular_Q_with_gaps_and_series():
    rng = np.random.default_rng(3)
    model = _noise_model(rng, n=4, q=2)
    assert np.linalg.matrix_rank(model.Qx) == 2
    N = 16
    u = rng.standard_normal((N, 1))
    y = np.stack([xhat.simulate(model, u, np.zeros(4), seed=s).y for s in (4, 5, 6)])
    y[0, 3, 1] = y[1, 8] = y[2, 0] = y[2, 11, 0] = np.nan
    x0, P0 = rng.standard_normal(4), _pinning(rng, 4, 2)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    assert b.means.shape == (3, N + 1, 4) and b.cost.shape == (3,)
    np.testing.assert_allclose(b.means, s.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.covariances, s.covariances, rtol=1e-12, atol=1e-12)
    for i in range(3):
        X, J, cov = dense_optimum(model, y[i], u, x0, P0)
        np.testing.assert_allclose(b.means[i], X, atol=1e-9 * np.abs(X).max())
        np.testing.assert_allclose(b.covariances[i], cov, atol=1e-9 * np.abs(cov).max())
        assert float(b.cost[i]) == pytest.approx(J, rel=1e-9)


@pytest.mark.parametrize("noise", ["definite", "singular"])
def test_constrained_is_the_exact_qp_over_the_range_of_P0(noise):
    rng = np.random.default_rng(7)
    model = random_model(rng, 3, 2, 1, cross=False) if noise == "definite" \
        else _noise_model(rng)
    N = 14
    y, u = _record(model, N, seed=8)
    if noise == "singular":
        y[4, 0] = y[9] = np.nan
    x0, P0 = rng.standard_normal(3), _pinning(rng, 3, 1)
    free = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    scale = np.abs(free.means).max()
    if noise == "definite":  # P(k+1|k) is definite: the smoother's own recursion is exact
        s = rts_smoother(model, y, u, x0=x0, P0=P0)
        np.testing.assert_allclose(free.means, s.means, rtol=1e-12, atol=1e-12 * scale)
    # a bound far from the estimate changes nothing: the smoother's answer
    loose = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                                constraints=xhat.Constraints(x_min=-1e3 * scale))
    assert loose.status == "solved"
    np.testing.assert_allclose(loose.means, free.means, rtol=1e-10, atol=1e-10 * scale)
    # a binding one (that x0 meets): the condensed problem by cvxpy, the bound met exactly
    x_min = np.minimum(np.quantile(free.means, 0.35, axis=0), x0 - 0.1 * scale)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=xhat.Constraints(x_min=x_min))
    assert b.status == "solved" and np.any(free.means < x_min)
    assert np.all(b.means >= x_min) and np.any(b.means == x_min)
    want, J = cvxpy_optimum(model, y, u, x0, P0, x_min)
    np.testing.assert_allclose(b.means, want, atol=1e-6 * scale)
    assert b.cost == pytest.approx(J, rel=1e-6)
    # x[0] - x0 stays in the range of P0, to round-off
    assert np.abs(outside(P0, b.means[0] - x0)).max() <= 1e-12 * scale
    # the cvxpy problem of batch_problem carries the prior's equality and says the same
    prob, X = xhat.batch_problem(model, y, u, x0=x0, P0=P0)
    assert prob.constraints
    cp.Problem(prob.objective, [*prob.constraints, X >= np.tile(x_min, (len(y) + 1, 1))]).solve(
        solver="CLARABEL")
    np.testing.assert_allclose(X.value, b.means, atol=1e-5 * scale)


def test_the_verdict_is_free_of_units():
    rng = np.random.default_rng(11)
    model = random_model(rng, 3, 2, 1, cross=False)
    y, u = _record(model, 12, seed=12)
    x0, P0 = rng.standard_normal(3), _pinning(rng, 3, 2)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    tx = np.array([1e-6, 1.0, 1e6])
    moved = rescaled(model, tx, np.ones(2))
    bm = xhat.batch_estimate(moved, y, u, x0=tx * x0, P0=tx[:, None] * P0 * tx)
    np.testing.assert_allclose(bm.means / tx, b.means, rtol=1e-8,
                               atol=1e-9 * np.abs(b.means).max())
    assert bm.cost == pytest.approx(b.cost, rel=1e-8)
    c = xhat.Constraints(x_min=np.quantile(b.means, 0.3, axis=0))
    bc = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=c)
    cm = xhat.Constraints(x_min=tx * c.x_min)
    bmc = xhat.batch_estimate(moved, y, u, x0=tx * x0, P0=tx[:, None] * P0 * tx, constraints=cm)
    np.testing.assert_allclose(bmc.means / tx, bc.means, rtol=1e-7,
                               atol=1e-8 * np.abs(bc.means).max())


def test_prior_weight(monkeypatch):
    rng = np.random.default_rng(13)
    calls = []
    real = batch.noise_weight
    monkeypatch.setattr(batch, "noise_weight", lambda P: calls.append(P) or real(P))
    # a definite P0: its inverse, no equalities, and no decomposition beyond the Cholesky
    P = _pinning(rng, 4, 4) + 0.1 * np.eye(4)
    W, E = prior_weight(P)
    np.testing.assert_allclose(W, np.linalg.inv(P), rtol=1e-10)
    assert E.shape == (0, 4) and not calls
    W, E = prior_weight(np.array([[0.2]]))
    assert W[0, 0] == 5.0 and E.shape == (0, 1)
    for units in (1e-8, 1.0, 1e8):
        for rank in (0, 1, 3):
            P = units * _pinning(rng, 4, rank)
            W, E = prior_weight(P)
            assert E.shape == (4 - rank, 4)
            assert np.all(np.linalg.eigvalsh(W * units) > 0)  # definite
            F = factor(P)
            np.testing.assert_allclose(E @ F, 0.0, atol=1e-12 * np.abs(E).max() * np.sqrt(units))
            np.testing.assert_allclose(P @ W @ P, P, atol=1e-10 * units)  # generalized inverse
    # Cholesky succeeds but the correlation matrix is singular to the model's tolerance
    P = _pinning(rng, 3, 2) + 1e-14 * np.eye(3)
    np.linalg.cholesky(P)
    assert prior_weight(P)[1].shape == (1, 3)


@pytest.mark.parametrize("case", ["P0", "A"])
def test_singular_predicted_covariances_take_the_generalized_gain(case):
    # rank(P0) + q < n, or a singular A with noise through G: P(k+1|k) is singular, where the
    # smoother's gain P(k|k) A' P(k+1|k)^-1 is round-off; the estimate is still the optimum
    rng = np.random.default_rng(21)
    model = _noise_model(rng, singular_A=case == "A")
    N = 12
    u = rng.standard_normal((N, 1))
    y = np.stack([xhat.simulate(model, u, np.zeros(3), seed=s).y for s in (22, 23)])
    y[1, 3] = y[1, 7, 0] = np.nan  # the two series have different covariances
    x0 = rng.standard_normal(3)
    P0 = _pinning(rng, 3, 1) if case == "P0" else np.eye(3)
    P1 = xhat.kalman_filter(model, y[0], u, x0=x0, P0=P0).predicted_covariances[1]
    assert np.linalg.matrix_rank(P1) < 3
    for ys in (y, y[:1].repeat(2, axis=0)):  # per-series covariances, then shared ones
        b = xhat.batch_estimate(model, ys, u, x0=x0, P0=P0)
        s = xhat.rts_smoother(model, ys, u, x0=x0, P0=P0)  # the smoother itself, too
        for i in range(2):
            X, J, cov = dense_optimum(model, ys[i], u, x0, P0)
            scale = np.abs(X).max()
            for means, covs in ((b.means[i], b.covariances[i]), (s.means[i], s.covariances[i])):
                np.testing.assert_allclose(means, X, atol=1e-9 * scale)
                np.testing.assert_allclose(covs, cov, atol=1e-9 * np.abs(cov).max())
            assert float(b.cost[i]) == pytest.approx(J, rel=1e-9)


def test_a_cross_covariance_with_a_singular_prior():
    rng = np.random.default_rng(24)
    n, p, q = 3, 2, 1
    A = rng.standard_normal((n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    model = xhat.LinearModel(A, rng.standard_normal((n, 1)), rng.standard_normal((p, n)),
                             None, Q=0.5 * np.eye(q), R=0.3 * np.eye(p),
                             G=rng.standard_normal((n, q)), H=rng.standard_normal((p, q)))
    assert np.abs(model.Sxy).max() > 0
    y, u = _record(model, 14, seed=25)
    y[5, 1] = np.nan
    x0, P0 = rng.standard_normal(n), _pinning(rng, n, 1)
    free = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    scale = np.abs(free.means).max()
    # the QP with the equalities of noise and prior (a far bound): an independent route
    loose = xhat.batch_estimate(model, y, u, x0=x0, P0=P0,
                                constraints=xhat.Constraints(x_min=-1e3 * scale))
    np.testing.assert_allclose(free.means, loose.means, atol=1e-10 * scale)
    assert free.cost == pytest.approx(loose.cost, rel=1e-9)
