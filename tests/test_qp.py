"""The exact sparse QP of full information, on problems whose minimizer is known by construction.

Each problem is built backwards from its answer: pick the minimizer X*, the active set and
multipliers of the right sign, then the linear term that makes them satisfy the KKT
conditions. Every route through the solver (the active-set iteration from the unconstrained
minimizer, Clarabel's or OSQP's active set polished) must return X* to rounding, with the active
bounds met bitwise.
"""

import numpy as np
import pytest
import scipy.sparse as sp
from systems import random_model

import xhat
from xhat import _qp
from xhat.batch import block_tridiagonal_matrix, information_form


def _hessian(n: int = 2, N: int = 30, seed: int = 0) -> sp.csc_matrix:
    rng = np.random.default_rng(seed)
    model = random_model(rng, n, 1, 0, radius=0.95)
    y = rng.standard_normal((N, 1))
    form = information_form(model, y, np.zeros((N, 0)), np.zeros(n), np.eye(n))
    return block_tridiagonal_matrix(form.Hd, form.Hs)


def _problem(seed: int, *, degenerate: bool = False):
    """A QP with known minimizer: bounds (as unit rows and as a scaled row), two-variable rows,
    some active on either side, some inactive; ``degenerate`` adds a duplicated active row and
    a weakly active bound (on its bound with a zero multiplier)."""
    rng = np.random.default_rng(seed)
    H = _hessian(seed=seed)
    K = H.shape[0]
    X = rng.standard_normal(K)
    rows, lower, upper, mult = [], [], [], []

    def add(row, lo, hi, mu):
        rows.append(row)
        lower.append(lo)
        upper.append(hi)
        mult.append(mu)

    picked = rng.permutation(K)
    for j in picked[:8]:   # active bounds, lower then upper
        e = np.zeros(K)
        e[j] = 1.0
        side = rng.integers(2)
        add(e, X[j] if side == 0 else -np.inf, X[j] if side == 1 else np.inf,
            (-1.0 if side == 0 else 1.0) * rng.uniform(0.5, 2.0))
    for j in picked[8:14]:  # inactive bounds
        e = np.zeros(K)
        e[j] = 1.0
        add(e, X[j] - rng.uniform(0.1, 1.0), X[j] + rng.uniform(0.1, 1.0), 0.0)
    j = picked[14]          # a bound written as a scaled row: -2.5 x_j <= -2.5 X_j
    e = np.zeros(K)
    e[j] = -2.5
    add(e, -np.inf, -2.5 * X[j], 1.0)
    for k in range(6):      # rows on two variables (like w = x[k+1] - A x[k]), some active
        i, j = picked[15 + 2 * k:17 + 2 * k]
        a = np.zeros(K)
        a[i], a[j] = 1.0, -rng.uniform(0.3, 1.5)
        v = a @ X
        if k < 3:
            add(a, v if k == 0 else -np.inf, v if k > 0 else np.inf,
                (-1.0 if k == 0 else 1.0) * rng.uniform(0.5, 2.0))
        else:
            add(a, v - 0.5, v + 0.5, 0.0)
    if degenerate:
        add(rows[-6].copy(), lower[-6], upper[-6], 0.0)   # the same active row again
        j = picked[40]
        e = np.zeros(K)
        e[j] = 1.0
        add(e, X[j], np.inf, 0.0)                       # on its bound, multiplier zero
    A = sp.csr_matrix(np.array(rows))
    mu = np.array(mult)
    rhs = H @ X + A.T @ mu   # stationarity: H X - rhs + A' mu = 0
    return H, rhs, A, np.array(lower), np.array(upper), X, picked[:8]


@pytest.fixture(params=["active set", "clarabel", "osqp"])
def route(request, monkeypatch):
    """Force each route: the cold active-set iteration, or Clarabel's or OSQP's active set."""
    if request.param != "active set":
        monkeypatch.setattr(_qp, "_ITER_COLD", 0)
    if request.param == "clarabel":
        monkeypatch.setattr(_qp, "_osqp", lambda P, xu: pytest.fail("OSQP was not needed"))
    if request.param == "osqp":
        monkeypatch.setattr(_qp, "_clarabel", lambda P, xu: None)
    return request.param


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("degenerate", [False, True])
def test_known_minimizer_is_returned_exactly(route, seed, degenerate):
    H, rhs, A, lo, hi, X, bounded = _problem(seed, degenerate=degenerate)
    x, status = _qp.solve(H, rhs, A, lo, hi)
    assert status == "solved"
    scale = np.max(np.abs(X))
    assert np.max(np.abs(x - X)) <= 1e-12 * scale
    # active bounds on single variables are met bitwise
    assert np.array_equal(x[bounded], X[bounded])
    r = A @ x
    assert np.all(r >= lo - 1e-13 * scale) and np.all(r <= hi + 1e-13 * scale)


def test_unconstrained_minimizer_when_feasible_and_far_bounds():
    H = _hessian(seed=4)
    rng = np.random.default_rng(4)
    rhs = rng.standard_normal(H.shape[0])
    K = H.shape[0]
    free = sp.linalg.spsolve(H.tocsc(), rhs)
    x, status = _qp.solve(H, rhs, sp.identity(K, format="csr"), np.full(K, -1e12),
                          np.full(K, 1e12))
    assert status == "solved"
    np.testing.assert_allclose(x, free, rtol=0, atol=1e-13 * np.max(np.abs(free)))


def test_rounding_ties_are_equalities_and_crossings_infeasible():
    H = _hessian(seed=5)
    K = H.shape[0]
    rhs = np.ones(K)
    A = sp.csr_matrix(np.vstack([np.eye(K)[3], 3.0 * np.eye(K)[3]]))
    # 0.1 <= x3 and 3 x3 <= 0.3 pin x3 = 0.1 although 0.3 / 3 rounds below 0.1
    assert 0.3 / 3.0 < 0.1
    x, status = _qp.solve(H, rhs, A, np.array([0.1, -np.inf]), np.array([np.inf, 0.3]))
    assert status == "solved" and x[3] == 0.1
    with pytest.raises(xhat.InfeasibleError, match=r"constraints: infeasible.*x\[3\]"):
        _qp.solve(H, rhs, A, np.array([0.1, -np.inf]), np.array([np.inf, 0.29]),
                  where=lambda j: f"x[{j}]")


@pytest.mark.parametrize("solver", ["clarabel", "osqp"])
def test_infeasible_rows_raise_infeasible_error(monkeypatch, solver):
    H = _hessian(seed=6)
    K = H.shape[0]
    if solver == "osqp":
        monkeypatch.setattr(_qp, "_clarabel", lambda P, xu: None)
    # x2 + x3 >= 1 and x2 - x3 >= 1 give x2 >= 1; x2 + x4 <= 0 and x4 - x2 >= 0 give x2 <= 0
    A = np.zeros((4, K))
    A[0, [2, 3]] = 1.0, 1.0
    A[1, [2, 3]] = 1.0, -1.0
    A[2, [2, 4]] = 1.0, 1.0
    A[3, [2, 4]] = -1.0, 1.0
    A = sp.csr_matrix(A)
    lo = np.array([1.0, 1.0, -np.inf, 0.0])
    hi = np.array([np.inf, np.inf, 0.0, np.inf])
    with pytest.raises(xhat.InfeasibleError, match="constraints"):
        _qp.solve(H, np.zeros(K), A, lo, hi)


def test_unpolished_answer_is_the_solvers_with_its_status(monkeypatch):
    # when no active set verifies, the interior-point answer is returned for what it is
    H, rhs, A, lo, hi, X, _ = _problem(1)
    monkeypatch.setattr(_qp, "_ITER_COLD", 0)
    monkeypatch.setattr(_qp, "_ITER_WARM", 0)
    monkeypatch.setattr(_qp, "_osqp", lambda P, xu: None)
    x, status = _qp.solve(H, rhs, A, lo, hi)
    assert status in ("Clarabel: Solved", "Clarabel: AlmostSolved")
    assert np.max(np.abs(x - X)) <= 1e-6 * np.max(np.abs(X))
    bounds = np.diff(A.indptr) == 1
    r = A @ x
    assert np.all(r[bounds] >= lo[bounds]) and np.all(r[bounds] <= hi[bounds])


def test_breakdown_of_every_route_is_a_solver_error(monkeypatch):
    H, rhs, A, lo, hi, _, _ = _problem(0)
    monkeypatch.setattr(_qp, "_ITER_COLD", 0)
    monkeypatch.setattr(_qp, "_clarabel", lambda P, xu: None)
    monkeypatch.setattr(_qp, "_osqp", lambda P, xu: None)
    with pytest.raises(xhat.SolverError, match="constraints"):
        _qp.solve(H, rhs, A, lo, hi)
