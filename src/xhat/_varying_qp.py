"""Constrained full information of a time-varying model: the same exact QP, step k's weights.

The cost is the lab's J with each step's own matrices: step k's joint noise
``z_k = [x[k+1] - A_k x[k] - B_k u[k]; y_o[k] - C_k,o x[k] - D_k,o u[k]]`` is weighed by the
(generalized) inverse of its own covariance, with the equalities that keep it in that
covariance's range when it is singular (``batch.noise_weight``). The normal equations are
block-tridiagonal as for a time-invariant model, assembled here step by step (no two steps
share their blocks), and solved with the constraints by the exact QP of ``_qp``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from . import _varying_batch
from ._validate import as_batch, as_batch_state, as_covariance
from .kalman import check_estimates

__all__ = ["constrained_estimate"]


def constrained_estimate(model: Any, y: Any, u: Any, x0: Any, P0: Any,
                         constraints: Any) -> Any:
    """:func:`xhat.batch_estimate` of a time-varying model with constraints, every series.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> C = np.linspace(0.1, 0.2, 5).reshape(5, 1, 1)
    >>> m = xhat.LinearModel(0.9, 1.9, C, Q=0.1, R=0.1)
    >>> b = constrained_estimate(m, np.full(5, 2.0), np.ones(5), 10.0, 0.2,
    ...                          xhat.Constraints(x_max=12.0))
    >>> bool(b.means.max() <= 12.0), b.status
    (True, 'solved')
    """
    from .batch import _reshape, _stack, prior_weight
    from .varying import _check_length

    y3, u3, batch = as_batch(model, y, u)
    _check_length(model, y3.shape[1])
    x03 = as_batch_state(x0, "x0", model.n, batch)
    P0inv, E0 = prior_weight(as_covariance(P0, "P0", model.n))
    runs = [_one(model, y3[i], u3[i if len(u3) > 1 else 0], x03[i if len(x03) > 1 else 0],
                 P0inv, E0, constraints) for i in range(len(y3))]
    return _reshape(_stack(runs), batch)


def _at(M: np.ndarray, k: int) -> np.ndarray:
    return M[k] if M.ndim == 3 else M


def _one(model: Any, y: np.ndarray, u: np.ndarray, x0: np.ndarray, P0inv: np.ndarray,
         E0: np.ndarray, constraints: Any) -> Any:
    from .batch import BatchResult, noise_weight

    N, n = y.shape[0], model.n
    if _varying_batch.definite(model):  # no step's noise needs equalities
        return _definite(model, y, u, x0, P0inv, E0, constraints)
    Hd = np.zeros((N + 1, n, n))
    Hs = np.zeros((N, n, n))
    rhs = np.zeros((N + 1, n))
    Hd[0] += P0inv
    rhs[0] += P0inv @ x0
    rows, cols, vals, eq_rhs = [], [], [], []
    weights = []
    count = 0
    for k in range(N):
        o = np.flatnonzero(~np.isnan(y[k]))
        A, B, C, D = (_at(M, k) for M in (model.A, model.B, model.C, model.D))
        Qx, Ry, Sxy = (_at(M, k) for M in (model.Qx, model.Ry, model.Sxy))
        joint = np.block([[Qx, Sxy[:, o]], [Sxy[:, o].T, Ry[np.ix_(o, o)]]])
        W, E = noise_weight(joint)
        # z_k = P x[k+1] - G x[k] - d with P = [I; 0]
        G = np.vstack([A, C[o]])
        d = np.concatenate([B @ u[k], D[o] @ u[k] - y[k, o]])
        WG = W @ G
        Hd[k] += G.T @ WG
        Hd[k + 1] += W[:n, :n]
        Hs[k] -= WG[:n]
        Wd = W @ d
        rhs[k + 1] += Wd[:n]
        rhs[k] -= G.T @ Wd
        weights.append((W, o))
        if E.shape[0]:  # E z_k = 0: E_w x[k+1] - E G x[k] = E d
            left, right = -(E @ G), E[:, :n]
            s = E.shape[0]
            r = count + np.arange(s)
            for block, first in ((left, k * n), (right, (k + 1) * n)):
                rr, cc = np.meshgrid(r, first + np.arange(n), indexing="ij")
                rows.append(rr.ravel())
                cols.append(cc.ravel())
                vals.append(block.ravel())
            eq_rhs.append(E @ d)
            count += s
    extra = []
    if count:
        extra.append((sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                            np.concatenate(cols))),
                                    shape=(count, (N + 1) * n)), np.concatenate(eq_rhs)))
    X, status = _solve(model, y, u, x0, E0, constraints, Hd, Hs, rhs, extra)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported below
        w = np.empty((N, n))
        v = np.empty((N, model.p))
        cost = float((X[0] - x0) @ P0inv @ (X[0] - x0))
        for k in range(N):
            A, B, C, D = (_at(M, k) for M in (model.A, model.B, model.C, model.D))
            w[k] = X[k + 1] - A @ X[k] - B @ u[k]
            v[k] = y[k] - C @ X[k] - D @ u[k]
            W, o = weights[k]
            z = np.concatenate([w[k], v[k, o]])
            cost += float(z @ W @ z)
    check_estimates(X[None], np.array([cost]), "full-information cost")
    return BatchResult(X[None], w[None], v[None], np.array([cost]), None, status)


def _solve(model: Any, y: np.ndarray, u: np.ndarray, x0: np.ndarray, E0: np.ndarray,
           constraints: Any, Hd: np.ndarray, Hs: np.ndarray, rhs: np.ndarray,
           extra: list) -> tuple[np.ndarray, str]:
    """The exact QP of the normal equations with the constraints, the equalities ``extra``
    and the prior's; the states (N+1, n) and the status."""
    from .batch import _solve_qp, block_tridiagonal_matrix, prior_equalities

    N, n = y.shape[0], model.n
    A_c, lower, upper = constraints.rows(model, y, u)
    if E0.shape[0]:
        extra = [*extra, prior_equalities(E0, x0, N + 1)]
    for Ae, be in extra:
        A_c = sp.vstack([A_c, Ae], format="csr")
        lower, upper = np.concatenate([lower, be]), np.concatenate([upper, be])
    flat, status = _solve_qp(block_tridiagonal_matrix(Hd, Hs), rhs.reshape(-1), A_c, lower,
                             upper, n)
    return flat.reshape(N + 1, n), status


def _definite(model: Any, y: np.ndarray, u: np.ndarray, x0: np.ndarray, P0inv: np.ndarray,
              E0: np.ndarray, constraints: Any) -> Any:
    """``_one`` for a model whose joint noise covariance is definite at every step: the
    normal equations and the cost for the whole record at once (``_varying_batch``)."""
    from ._smoothed_cost import residuals_and_cost
    from .batch import BatchResult

    Hd, Hs, rhs = _varying_batch.normal_equations(model, y, u, x0, P0inv)
    X, status = _solve(model, y, u, x0, E0, constraints, Hd, Hs, rhs, [])
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported below
        w, v, cost = residuals_and_cost(model, X[None], y[None], u[None], x0[None], P0inv)
    check_estimates(X[None], cost, "full-information cost")
    return BatchResult(X[None], w, v, cost, None, status)
