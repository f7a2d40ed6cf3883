"""Constrained full information is exact: against answers obtained independently.

The references: (a) the equality-constrained least-squares problem of a known active set,
written out densely here from the model (no xhat code), with its KKT conditions checked;
(b) the constrained moving horizon estimator when its window covers the whole record; (c)
problems where clipping is provably optimal. Also: benign problems are never refused,
infeasible ones raise InfeasibleError, and the estimate transforms exactly under a rescaling
of states, outputs and inputs.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from systems import random_model, record, solve_tight

import xhat
from xhat.lab import drain_scenario


def _dense_reference(model, y, u, x0, P0, rows, lower, upper, guess):
    """The exact minimizer of J subject to ``lower <= rows @ X <= upper`` (X stacked), from
    the active set of ``guess``, checked: feasible, and multipliers of the right sign.

    J = |L_P^-1 (X0 - x0)|^2 + sum |L_Q^-1 w_k|^2 + |L_R^-1 v_k|^2 (S = 0) as one dense least
    squares ``|M X - c|^2``; the active rows are imposed as equalities through the dense KKT
    system [[2 M'M, A'], [A, 0]].
    """
    n, N = model.n, len(y)
    K = (N + 1) * n
    iQ = np.linalg.inv(np.linalg.cholesky(model.Q))
    iR = np.linalg.inv(np.linalg.cholesky(model.R))
    iP = np.linalg.inv(np.linalg.cholesky(P0))
    M, c = [], []
    blk = np.zeros((n, K))
    blk[:, :n] = iP
    M.append(blk)
    c.append(iP @ x0)
    for k in range(N):
        blk = np.zeros((n, K))
        blk[:, (k + 1) * n:(k + 2) * n] = iQ
        blk[:, k * n:(k + 1) * n] = -iQ @ model.A
        M.append(blk)
        c.append(iQ @ model.B @ u[k])
        blk = np.zeros((model.p, K))
        blk[:, k * n:(k + 1) * n] = iR @ model.C
        M.append(blk)
        c.append(iR @ (y[k] - model.D @ u[k]))
    M, c = np.vstack(M), np.concatenate(c)
    r = rows @ guess.ravel()
    width = np.max(np.abs(guess))
    on_lo = np.abs(r - lower) <= 1e-7 * width
    on_hi = np.abs(r - upper) <= 1e-7 * width
    act = np.flatnonzero(on_lo | on_hi)
    Aact, bact = rows[act], np.where(on_lo, lower, upper)[act]
    kkt = np.block([[2 * M.T @ M, Aact.T], [Aact, np.zeros((len(act), len(act)))]])
    sol = np.linalg.solve(kkt, np.concatenate([2 * M.T @ c, bact]))
    X, lam = sol[:K], sol[K:]
    # KKT: feasible, and lam >= 0 on upper sides, <= 0 on lower sides (lam = -grad share)
    r = rows @ X
    assert np.all(r >= lower - 1e-12 * width) and np.all(r <= upper + 1e-12 * width)
    sign = np.where(on_hi[act], 1.0, -1.0)
    assert np.all(sign * lam >= -1e-9 * np.max(np.abs(lam), initial=1.0)), "not the optimum"
    return X.reshape(N + 1, n), len(act)


def _rows(model, N, x_min=None, w_max=None, G=None, h=None):
    """The constraint rows written out by hand: x[k] >= x_min, w[k] <= w_max, G x[k] <= h."""
    n = model.n
    K = (N + 1) * n
    rows, lo, hi = [], [], []
    for k in range(N + 1):
        for i in range(n):
            if x_min is not None and np.isfinite(x_min[i]):
                e = np.zeros(K)
                e[k * n + i] = 1.0
                rows.append(e), lo.append(x_min[i]), hi.append(np.inf)
        if G is not None:
            for g, hh in zip(G, h, strict=True):
                e = np.zeros(K)
                e[k * n:(k + 1) * n] = g
                rows.append(e), lo.append(-np.inf), hi.append(hh)
    return np.array(rows), np.array(lo), np.array(hi)


def _w_rows(model, u, w_max):
    n, N = model.n, len(u)
    K = (N + 1) * n
    rows, hi = [], []
    for k in range(N):
        for i in range(n):
            if np.isfinite(w_max[i]):
                e = np.zeros(K)
                e[(k + 1) * n + i] = 1.0
                e[k * n:(k + 1) * n] -= model.A[i]
                rows.append(e)
                hi.append(w_max[i] + model.B[i] @ u[k])
    return np.array(rows), np.full(len(rows), -np.inf), np.array(hi)


def _cvxpy_guess(model, y, u, x0, P0, rows, lo, hi):
    prob, X = xhat.batch_problem(model, y, u, x0=x0, P0=P0)
    flat = cp.reshape(X, (X.shape[0] * X.shape[1],), order="C")
    up, dn = np.isfinite(hi), np.isfinite(lo)
    full = cp.Problem(prob.objective, [rows[up] @ flat <= hi[up], rows[dn] @ flat >= lo[dn]])
    solve_tight(full)
    return X.value


def test_drain_matches_the_dense_reference_exactly():
    # the lab's draining tank with x >= 0: the Kalman estimate dips below zero
    model, _, y, u = drain_scenario(samples=100)
    c = xhat.Constraints(x_min=0.0)
    b = xhat.batch_estimate(model, y, u, x0=2.0, P0=1.0, constraints=c)
    rows, lo, hi = _rows(model, 100, x_min=[0.0])
    y2, u2 = y[:, None], u[:, None]
    guess = _cvxpy_guess(model, y2, u2, np.array([2.0]), np.eye(1), rows, lo, hi)
    ref, active = _dense_reference(model, y2, u2, np.array([2.0]), np.eye(1), rows, lo, hi,
                                   guess)
    assert active >= 10
    assert np.max(np.abs(b.means - ref)) <= 1e-10 * np.max(np.abs(ref))
    # the active bounds are met exactly, not approached
    assert np.all(b.means[ref < 1e-9 * np.max(ref)] == 0.0)
    assert np.all(b.means >= 0.0)
    assert b.status == "solved"


@pytest.mark.parametrize("seed", [3, 8])
def test_multistate_box_rows_and_noise_rows_match_the_dense_reference(seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng, 2, 1, 1, cross=False)
    N = 30
    data, y, u = record(model, N, seed=seed)
    truth = data.x
    w_true = truth[1:] - truth[:-1] @ model.A.T - u @ model.B.T
    x_min = np.array([np.quantile(truth[:, 0], 0.2), -np.inf])
    w_max = np.array([np.inf, np.quantile(w_true[:, 1], 0.8)])
    G, h = np.array([[1.0, 1.0]]), np.array([np.quantile(truth @ [1.0, 1.0], 0.8)])
    rows1, lo1, hi1 = _rows(model, N, x_min=x_min, G=G, h=h)
    rows2, lo2, hi2 = _w_rows(model, u, w_max)
    rows, lo, hi = np.vstack([rows1, rows2]), np.concatenate([lo1, lo2]), np.concatenate(
        [hi1, hi2])
    x0, P0 = np.zeros(2), np.eye(2)
    c = xhat.Constraints(x_min=x_min, w_max=w_max, G=G, h=h)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=c)
    guess = _cvxpy_guess(model, y, u, x0, P0, rows, lo, hi)
    ref, active = _dense_reference(model, y, u, x0, P0, rows, lo, hi, guess)
    assert active >= 5
    assert np.max(np.abs(b.means - ref)) <= 1e-10 * np.max(np.abs(ref))
    at_bound = np.abs(ref[:, 0] - x_min[0]) <= 1e-9 * np.max(np.abs(ref))
    assert at_bound.any() and np.all(b.means[at_bound, 0] == x_min[0])
    assert b.status == "solved"


@pytest.mark.parametrize("case", ["drain", "two states"])
def test_final_state_equals_the_full_window_mhe(case):
    # with a window covering the whole record and the prior as the fixed arrival cost, the
    # MHE's last window is the full-information problem: same final state
    if case == "drain":
        model, _, y, u = drain_scenario(samples=60)
        x0, P0 = 2.0, 1.0
        c = xhat.Constraints(x_min=0.0)
    else:
        rng = np.random.default_rng(5)
        model = random_model(rng, 2, 1, 1)
        _, y, u = record(model, 30, seed=5)
        x0, P0 = np.zeros(2), np.eye(2)
        free = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
        c = xhat.Constraints(x_min=np.quantile(free.means, 0.2, axis=0),
                             x_max=np.quantile(free.means, 0.9, axis=0))
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=c)
    mhe = xhat.MovingHorizonEstimator(model, len(y), x0=x0, P0=P0, arrival="fixed",
                                      constraints=c)
    m = mhe.run(y, u)
    free = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    assert np.max(np.abs(free.means[-1] - b.means[-1])) > 1e-3  # the constraints matter
    assert np.max(np.abs(b.means[-1] - m.means[-1])) <= 1e-10 * np.max(np.abs(b.means))


def test_clipping_where_it_is_provably_optimal():
    # A = 0: every state has its own scalar quadratic, so the constrained minimizer is the
    # unconstrained one clipped to the box, bound for bound
    model = xhat.LinearModel([[0.0]], [[1.0]], [[2.0]], Q=0.5, R=0.3)
    rng = np.random.default_rng(2)
    u = rng.standard_normal(50)
    y = rng.standard_normal(50)
    free = xhat.batch_estimate(model, y, u, x0=0.0, P0=1.0)
    lo, hi = np.quantile(free.means, [0.25, 0.75])
    b = xhat.batch_estimate(model, y, u, x0=0.0, P0=1.0,
                            constraints=xhat.Constraints(x_min=lo, x_max=hi))
    clipped = np.clip(free.means, lo, hi)
    assert np.max(np.abs(b.means - clipped)) <= 1e-13 * np.max(np.abs(free.means))
    assert np.array_equal(b.means == lo, free.means <= lo)
    assert np.array_equal(b.means == hi, free.means >= hi)
    # a random walk pulled below zero everywhere: x = 0 satisfies the KKT conditions (every
    # gradient component points down), so the answer is exactly zero
    walk = xhat.LinearModel([[1.0]], None, [[1.0]], Q=0.1, R=0.2)
    y = -1.0 - np.abs(rng.standard_normal(40))
    b = xhat.batch_estimate(walk, y, x0=-1.0, P0=1.0, constraints=xhat.Constraints(x_min=0.0))
    assert np.all(b.means == 0.0) and b.status == "solved"


def test_pinned_states_and_rows_on_pinned_states():
    # x_min == x_max pins every state: the answer is the pin, bitwise; the rows on w then
    # involve no free state at all, and decide only whether the pin is feasible
    model = xhat.tank()
    y, u = np.full(20, 1.5), np.ones(20)
    w = 1.0 - model.A[0, 0] - model.B[0, 0]     # the process noise of the pinned trajectory
    c = xhat.Constraints(x_min=1.0, x_max=1.0, w_min=w - 0.1, w_max=w + 0.1)
    b = xhat.batch_estimate(model, y, u, x0=10.0, P0=0.2, constraints=c)
    assert np.all(b.means == 1.0) and b.status == "solved"
    with pytest.raises(xhat.InfeasibleError, match="constraints"):
        xhat.batch_estimate(model, y, u, x0=10.0, P0=0.2,
                            constraints=xhat.Constraints(x_min=1.0, x_max=1.0, w_max=w - 0.1))


def test_unstable_model_with_a_far_bound_always_solves():
    # used to fail on about a quarter of these records (Clarabel: DualInfeasible)
    model = xhat.LinearModel([[2.0]], None, [[1.0]], Q=1.0, R=1.0)
    c = xhat.Constraints(x_min=-100.0)
    for seed in range(40):
        y = xhat.simulate(model, 30, 0.0, seed=seed).y
        b = xhat.batch_estimate(model, y, x0=0.0, P0=1.0, constraints=c)
        assert b.status == "solved"
        assert np.all(b.means >= -100.0)
        free = xhat.batch_estimate(model, y, x0=0.0, P0=1.0)
        if np.all(free.means >= -100.0):
            np.testing.assert_allclose(b.means, free.means, rtol=0,
                                       atol=1e-12 * np.max(np.abs(free.means)))
        else:
            assert np.any(b.means == -100.0)


def test_huge_inactive_bound_on_a_long_record_is_the_unconstrained_answer():
    # used to be refused (Clarabel: DualInfeasible)
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(5000), 10.0, seed=1)
    free = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2)
    b = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2,
                            constraints=xhat.Constraints(x_min=-1e9))
    assert b.status == "solved"
    np.testing.assert_allclose(b.means, free.means, rtol=0, atol=1e-12 * np.max(free.means))
    # with an upper bound that binds as well, the far lower bound changes nothing
    top = float(np.quantile(free.means, 0.9))
    both = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2,
                               constraints=xhat.Constraints(x_min=-1e9, x_max=top))
    upper = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2,
                                constraints=xhat.Constraints(x_max=top))
    assert both.status == upper.status == "solved"
    assert np.max(both.means) == top
    np.testing.assert_allclose(both.means, upper.means, rtol=0, atol=1e-12 * top)


def test_infeasible_constraints_raise_infeasible_error():
    model = xhat.tank()
    y, u = np.ones(10), np.ones(10)
    for c in (xhat.Constraints(x_min=0.0, G=[[1.0]], h=[-1.0]),      # bounds cross
              xhat.Constraints(x_min=0.0, x_max=1.0, w_min=5.0),     # the box forbids w >= 5
              xhat.Constraints(v_min=0.0, v_max=0.0, w_min=1.0, w_max=1.0)):
        with pytest.raises(xhat.InfeasibleError, match="constraints") as info:
            xhat.batch_estimate(model, y, u, x0=10.0, P0=0.2, constraints=c)
        assert isinstance(info.value, ValueError)


# ------------------------------------------------------------------ scale invariance
SCALE = settings(max_examples=25, deadline=None)


@st.composite
def scaled_problems(draw):
    """A random small model with one kind of box, at quantiles of the unconstrained estimate
    (so it binds, and on its own it is always feasible), and diagonal rescalings of states,
    outputs and inputs, each factor anywhere in 1e-9..1e9."""
    seed = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(["x", "w", "v"]))
    n, m = draw(st.integers(1, 3)), draw(st.integers(0, 2))
    p = draw(st.integers(1, n if kind == "v" else 2))  # C x <= b stays feasible for p <= n
    rng = np.random.default_rng(seed)
    model = random_model(rng, n, p, m, radius=draw(st.floats(0.5, 1.2)))
    N = draw(st.integers(3, 20))
    _, y, u = record(model, N, seed=seed)
    x0 = rng.standard_normal(n)
    free = xhat.batch_estimate(model, y, u, x0=x0, P0=np.eye(n))
    lo, hi = draw(st.floats(0.05, 0.45)), draw(st.floats(0.55, 0.95))
    if kind == "x":
        box = dict(x_min=np.quantile(free.means, lo, axis=0),
                   x_max=np.quantile(free.means, hi, axis=0))
    elif kind == "w":
        box = dict(w_min=np.quantile(free.process_noise, lo, axis=0),
                   w_max=np.quantile(free.process_noise, hi, axis=0))
    else:
        box = dict(v_min=np.quantile(free.measurement_noise, lo, axis=0))
    def factors(k):
        return 10.0 ** np.array([draw(st.floats(-9.0, 9.0)) for _ in range(k)])

    return model, y, u, x0, box, factors(n), factors(p), factors(m)


@SCALE
@given(scaled_problems())
def test_rescaling_transforms_the_constrained_estimate_exactly(problem):
    model, y, u, x0, box, tx, ty, tu = problem
    m = model.m
    P0 = np.eye(model.n)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=xhat.Constraints(**box))
    Tx, Ty = np.diag(tx), np.diag(ty)
    scaled = xhat.LinearModel(
        Tx @ model.A / tx, Tx @ model.B / tu if m else None, Ty @ model.C / tx,
        Ty @ model.D / tu if m else None, Q=Tx @ model.Q @ Tx, R=Ty @ model.R @ Ty,
        S=Tx @ model.S @ Ty)
    unit = {"x_min": tx, "x_max": tx, "w_min": tx, "w_max": tx, "v_min": ty}
    bs = xhat.batch_estimate(scaled, y * ty, u * tu if m else None, x0=tx * x0,
                             P0=Tx @ P0 @ Tx,
                             constraints=xhat.Constraints(**{k: unit[k] * v
                                                             for k, v in box.items()}))
    # each state component relative to its own size along the trajectory
    size = np.max(np.abs(b.means), axis=0)
    assert np.max(np.abs(bs.means / tx - b.means) / size) <= 1e-9
    assert b.status == bs.status == "solved"
