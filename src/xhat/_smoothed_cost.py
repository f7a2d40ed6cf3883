"""Full information read off the RTS smoother, for the problems whose normal equations the
block-tridiagonal solve cannot take: a singular noise or prior covariance, or an elimination
that cancels digits (noise far below the states' uncertainty). The smoother's trajectory is
the minimizer of the lab's cost J; this module forms its noises and weighs them, every step
and series at once (for any trajectory: the constrained time-varying QP's too).
"""

from __future__ import annotations

import numpy as np

from . import _generalized, _kernels
from .model import LinearModel

# residuals weighed per piece of this many steps: the gathered weights stay small
PIECE = 1 << 15
# up to this many distinct weights, each is applied to its own rows (a pass over the mask each)
FEW = 16


def from_smoother(model: LinearModel, means: np.ndarray, covariances: np.ndarray,
                  y3: np.ndarray, u3: np.ndarray, x03: np.ndarray, P0_weight: np.ndarray,
                  batch: tuple[int, ...]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The estimate ``(X, w, v, cost, covariances)`` of series ``y3`` (S, N, p) from the
    smoother's ``means`` (..., N+1, n) and ``covariances`` (one sequence shared by the batch,
    or one per series); ``P0_weight`` weighs ``X[:, 0] - x0`` (the prior's inverse or
    generalized inverse)."""
    K, n = means.shape[-2:]
    X = means.reshape(-1, K, n)
    cov = covariances
    if batch and all(stride == 0 for stride in cov.strides[:len(batch)]):
        cov = cov[(0,) * len(batch)]  # one sequence shared by every series
    elif batch:
        cov = cov.reshape(-1, K, n, n)
    return (X, *residuals_and_cost(model, X, y3, u3, x03, P0_weight), cov)


def residuals_and_cost(model: LinearModel, X: np.ndarray, y3: np.ndarray, u3: np.ndarray,
                       x03: np.ndarray, P0_weight: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The noises ``w`` (S, N, n), ``v`` (S, N, p) of trajectories ``X`` (S, N+1, n) and
    their cost J (S,): the prior's term by ``P0_weight``, each step's by its weight."""
    w = X[:, 1:] - _times(model.A, X[:, :-1]) - _times(model.B, u3)
    v = y3 - _times(model.C, X[:, :-1]) - _times(model.D, u3)
    d0 = X[:, 0] - x03
    cost = np.einsum("si,ij,sj->s", d0, P0_weight, d0) + noise_cost(model, w, v,
                                                                     ~np.isnan(y3))
    return w, v, cost


def _times(M: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """``M[k] @ Z[s, k]`` for every series s and step k; M constant (2-D) or per step."""
    if M.ndim == 2:
        return Z @ M.T
    return (M @ Z[..., None])[..., 0]


def noise_cost(model: LinearModel, w: np.ndarray, v: np.ndarray, observed: np.ndarray
               ) -> np.ndarray:
    """``sum_k [w_k; v_k,o]' J_k,oo^+ [w_k; v_k,o]`` of each series (S,): the noises (S, N, n)
    and (S, N, p) weighed by the generalized inverse of their joint covariance
    ``J_k = [[Q, S], [S', R]]`` at step k, restricted to the observed outputs.

    One generalized inverse per distinct (step's covariance, observation pattern): a model
    whose noise covariance is constant takes one per pattern, whatever the length. Each is
    of the joint covariance with the missing outputs' rows and columns those of the identity
    (``_generalized.padded``) and the missing residuals zero, so that all patterns share one
    stacked call.
    """
    S_, N, n = w.shape
    p = v.shape[-1]
    weights, _, which = step_weights(model, observed)
    z = np.concatenate([w, np.where(observed, v, 0.0)], axis=2).reshape(-1, n + p)
    if len(weights) == 1:
        terms = np.einsum("gi,ij,gj->g", z, weights[0], z)
    elif len(weights) <= FEW:  # a few patterns: each weight for its rows, no gathered copies
        terms = np.empty(len(z))
        for key in range(len(weights)):
            rows = which == key
            terms[rows] = np.einsum("gi,ij,gj->g", z[rows], weights[key], z[rows])
    else:  # a weight per step: gathered, a piece at a time
        terms = np.empty(len(z))
        for start in range(0, len(z), PIECE):
            part = slice(start, start + PIECE)
            terms[part] = np.einsum("gi,gij,gj->g", z[part], weights[which[part]], z[part])
    return terms.reshape(S_, N).sum(axis=1)


def step_weights(model: LinearModel, observed: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The weights of the noise ``[w; v]`` of every series and step, ``observed`` (S, N, p):
    ``(weights, kept, which)`` with one generalized inverse (U, n+p, n+p) per distinct (step's
    covariance, observation pattern), the components each keeps (U, n+p), and the index of
    each series-step's (S * N,).

    A model whose noise covariance is constant takes one weight per pattern, whatever the
    length. Each is of the joint covariance with the missing outputs' rows and columns those of
    the identity (``_generalized.padded``), so that all patterns share one stacked call; a
    residual that is zero at the missing outputs meets only its own block.
    """
    from .batch import observation_patterns  # (batch imports this module)

    S_, N, p = observed.shape
    n = model.n
    joint = joint_covariances(model)
    T = len(joint)
    patterns, which = observation_patterns(observed.reshape(-1, p))
    if T > 1:  # each step's covariance with each pattern it meets
        step = np.broadcast_to(np.arange(N), (S_, N)).reshape(-1)
        keys, which = np.unique(step * len(patterns) + which, return_inverse=True)
    else:
        keys = np.arange(len(patterns))
    kept = np.concatenate([np.ones((len(keys), n), bool), patterns[keys % len(patterns)]],
                          axis=1)
    weights = _generalized.generalized_inverses(
        _generalized.padded(joint[keys // len(patterns) if T > 1 else 0], kept))
    return weights, kept, which


def joint_covariances(model: LinearModel) -> np.ndarray:
    """``[[Q, S], [S', R]]`` of the noise ``[w; v]`` at every step (N, n+p, n+p), or once
    (1, n+p, n+p) when Q, S and R are all constant."""
    Qx, Sxy, Ry = (_kernels.as_steps(M) for M in (model.Qx, model.Sxy, model.Ry))
    n, p = model.n, model.p
    joint = np.empty((max(len(Qx), len(Sxy), len(Ry)), n + p, n + p))
    joint[:, :n, :n] = Qx
    joint[:, :n, n:] = Sxy
    joint[:, n:, :n] = np.swapaxes(Sxy, 1, 2)
    joint[:, n:, n:] = Ry
    return joint
