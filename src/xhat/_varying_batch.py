"""Unconstrained full information of a time-varying model by the block-tridiagonal solve.

The normal equations of a time-varying model are block-tridiagonal as for a constant one; only
no two steps share their blocks. Each step's blocks are formed here for the whole record at
once (stacked matrix products), and the time-invariant estimate's kernels (``_batch_kernels``)
solve them with every step its own "pattern" and no convergence shortcut. A step whose joint
noise covariance is singular has no such blocks (its weight is not an inverse), and an
elimination that cancels digits (``batch.CANCELLED``) would lose them: the caller takes the
smoother's route then (``_smoothed_cost``).
"""

from __future__ import annotations

import numpy as np

from . import _batch_kernels, _kernels
from ._smoothed_cost import joint_covariances, step_weights
from ._validate import DEFINITE_RTOL
from .model import LinearModel


def definite(model: LinearModel) -> bool:
    """Whether ``[[Q, S], [S', R]]`` is positive definite at every step, judged on its
    correlation matrix as ``batch._joint_definite`` judges a constant one (every observed
    subset of a definite covariance is definite too)."""
    joint = joint_covariances(model)
    sd = np.sqrt(np.diagonal(joint, axis1=1, axis2=2))
    if not (sd > 0).all():
        return False
    corr = joint / (sd[:, :, None] * sd[:, None, :])
    return bool((np.linalg.eigvalsh(corr)[:, 0] > DEFINITE_RTOL).all())


def estimate(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x03: np.ndarray,
             P0inv: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(X, w, v, cost, covariances)`` of series ``y3`` (S, N, p) that share one observation
    pattern, for a model whose joint noise covariance is definite at every step (``definite``)
    and a definite prior weight ``P0inv``; ``batch.Cancelled`` when the elimination loses
    digits (``batch.CANCELLED``)."""
    from .batch import factored_solve

    N = y3.shape[1]
    blocks, W = step_blocks(model, ~np.isnan(y3[0]))
    ABCD = tuple(_kernels.as_steps(M) for M in (model.A, model.B, model.C, model.D))
    # every step its own blocks; no convergence shortcut (last_missing = N)
    return factored_solve(np.arange(N), blocks, W, P0inv, N, ABCD, y3, u3, x03,
                          exact=True)[:5]


def step_blocks(model: LinearModel, observed: np.ndarray
                ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The normal-equation blocks of every step (``_batch_kernels.step_blocks``) of a record
    whose observed outputs are ``observed`` (N, p), and the weights W (N, n+p, n+p), zero at
    the missing outputs; the joint noise covariance definite at every step."""
    N, p = observed.shape
    n, m = model.n, model.m
    # one weight per distinct (step's noise covariance, pattern): the generalized inverse,
    # here the inverse; zero at the missing outputs, where G has C's rows
    weights, kept, which = step_weights(model, observed[None])
    W = np.where(kept[:, :, None] & kept[:, None, :], weights, 0.0)
    A, B, C, D = (_kernels.as_steps(M) for M in (model.A, model.B, model.C, model.D))
    blocks = {k: np.empty((N, n, c)) for k, c in (("Hkk", n), ("Hnn", n), ("Hoff", n),
                                                  ("Ju_next", m), ("Jy_next", p),
                                                  ("Ju_k", m), ("Jy_k", p))}
    _batch_kernels.step_blocks(A, B, C, D, W, which, *blocks.values())
    return blocks, W[which]


def normal_equations(model: LinearModel, y: np.ndarray, u: np.ndarray, x0: np.ndarray,
                     P0inv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The block-tridiagonal normal equations ``H X = rhs`` of one series ``y`` (N, p):
    diagonal blocks (N+1, n, n), sub-diagonal blocks (N, n, n) and rhs (N+1, n)."""
    blocks, _ = step_blocks(model, ~np.isnan(y))
    N, n = y.shape[0], model.n
    y0 = np.where(np.isnan(y), 0.0, y)  # (a missing output's weight is zero)
    Hd = np.zeros((N + 1, n, n))
    Hd[0] = P0inv
    Hd[:N] += blocks["Hkk"]
    Hd[1:] += blocks["Hnn"]
    rhs = np.zeros((N + 1, n))
    rhs[0] = P0inv @ x0
    rhs[:N] += (blocks["Ju_k"] @ u[:, :, None] + blocks["Jy_k"] @ y0[:, :, None])[..., 0]
    rhs[1:] += (blocks["Ju_next"] @ u[:, :, None] + blocks["Jy_next"] @ y0[:, :, None])[..., 0]
    return Hd, blocks["Hoff"], rhs
