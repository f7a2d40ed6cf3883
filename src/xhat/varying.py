"""Runs of time-varying models: the filter, the smoother, full information and simulation.

A :class:`~xhat.LinearModel` given some matrix per step (``model.time_varying``) has no steady
state, so its covariance recursion runs over every step of the record (no convergence
shortcut); the public estimators hand such a model here, and the compiled loops they share
with time-invariant models (``_filter_kernels``, ``_large_kernels``, ``_kernels``, each
``*_steps`` kernel) read each matrix at step k. A constant matrix is passed with a leading
axis of one (a zero stride), so one kernel serves any mix of constant and per-step matrices.
Results are the time-invariant estimators' own types, with the same meaning row by row.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _filter_kernels, _generalized, _kernels, _large_kernels, _memory, _varying_kernels
from ._validate import (
    DEFINITE_RTOL,
    all_finite,
    as_batch,
    as_batch_state,
    as_choice,
    as_covariance,
)
from .exceptions import NumericalError, ShapeError
from .kalman import (
    _UNSEEN,
    LARGE,
    KalmanResult,
    LostDigits,
    _assemble,
    _Covariances,
    _require_memory,
    _stack,
    check_estimates,
    check_finite,
    psd_factor,
)
from .model import LinearModel

__all__ = ["refuse_time_varying", "steps_of"]


def steps_of(X: np.ndarray) -> np.ndarray:
    """A model matrix as the kernels read it: (N, ., .) per step, or (1, ., .) when constant.

    Examples
    --------
    >>> import numpy as np
    >>> steps_of(np.eye(2)).shape, steps_of(np.zeros((5, 2, 2))).shape
    ((1, 2, 2), (5, 2, 2))
    """
    return _kernels.as_steps(X)


def refuse_time_varying(model: Any, what: str, name: str = "model") -> None:
    """A ShapeError naming ``model`` when it varies over time and ``what`` needs it constant.

    Examples
    --------
    >>> import xhat
    >>> refuse_time_varying(xhat.tank(), "the steady state")   # time-invariant: nothing
    """
    if isinstance(model, LinearModel) and model.time_varying:
        raise ShapeError(f"{name}: {what} needs a time-invariant model; this one is time-varying "
                         f"({model.steps} steps of per-step matrices), which has no steady "
                         "state (use kalman_filter, rts_smoother or batch_estimate)")


def _check_length(model: LinearModel, N: int, name: str = "y") -> None:
    if N != model.steps:
        raise ShapeError(f"{name}: expected {model.steps} samples, the steps of the "
                         f"time-varying model (the leading axis of its per-step matrices), got "
                         f"{N} samples")


def kalman_filter(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any, method: str,
                  store: str) -> KalmanResult:
    """:func:`xhat.kalman_filter` of a time-varying model (its arguments, already past the
    pandas and input-policy handling); the covariance recursion runs over every step.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> C = np.linspace(0.1, 0.2, 5).reshape(5, 1, 1)
    >>> m = xhat.LinearModel(0.9, 1.9, C, Q=0.1, R=0.1)
    >>> kalman_filter(m, np.full(5, 2.0), np.ones(5), 10.0, 0.2, "standard", "all").gains.shape
    (5, 1, 1)
    """
    y3, u3, batch = as_batch(model, y, u)
    n = model.n
    x03 = as_batch_state(x0, "x0", n, batch)
    P0 = as_covariance(P0, "P0", n)
    method = as_choice(method, "method", ("standard", "square_root"))
    store = as_choice(store, "store", ("all", "means"))
    nser, N, p = y3.shape
    _check_length(model, N)
    missing = not all_finite(y3)
    # every step's covariances are computed (no shortcut) whatever is stored
    _require_memory(n, p, nser, N, "all", shared=not missing or nser == 1)
    if method == "standard" and not (missing and nser > 1):
        observed = ~np.isnan(y3[0]) if missing else np.ones((0, p), dtype=bool)
        cov = covariance_steps(model, P0, observed)
        return _assemble(_means(model, cov, y3, u3, x03, store), cov, batch, N, store)
    runs = []
    for i in range(nser):
        yi, ui, xi = y3[i:i + 1], u3[i:i + 1] if len(u3) > 1 else u3, x03[min(i, len(x03) - 1)]
        if method == "standard":
            cov = covariance_steps(model, P0, ~np.isnan(yi[0]))
            runs.append(_assemble(_means(model, cov, yi, ui, xi[None], store), cov, (), N,
                                  store))
        else:
            runs.append(_square_root(model, yi[0], ui[0], xi, P0, store))
    return _stack(runs, batch)


def covariance_steps(model: LinearModel, P0: np.ndarray, observed: np.ndarray
                     ) -> _Covariances:
    """The covariance recursion over all ``model.steps`` steps, ``observed`` (N, p) or (0, p)
    as in :func:`xhat.kalman.covariance_sequence`; ``K`` is N (nothing repeats)."""
    n, p, N = model.n, model.p, model.steps
    Pp = np.empty((N + 1, n, n))
    Pf = np.empty((N, n, n))
    G = np.empty((N, n, p))
    M = np.empty((N, n, p))
    Re = np.empty((N, p, p))
    W = np.empty((N, p, p))
    logdet = np.empty(N)
    kernel = (_large_kernels.covariance_pass_steps if n >= LARGE
              else _filter_kernels.covariance_pass_steps)
    # last_missing = N: no stop at convergence, even when only B or D varies (every step of
    # the record is computed, as the per-step gains say)
    _, failed = kernel(steps_of(model.A), steps_of(model.C), steps_of(model.Qx),
                       steps_of(model.Ry), steps_of(model.Sxy), P0, observed, N, N, Pp, Pf,
                       G, M, Re, W, logdet)
    if failed >= 0:
        check_finite(Pp[1:failed + 1], "the predicted covariance P", _UNSEEN)
        raise LostDigits(f"innovation covariance C P C' + R at sample {failed} is not "
                         "positive definite; try method='square_root'")
    if failed <= -2:
        raise LostDigits(
            f"the covariance recursion lost definiteness at sample {-2 - failed}: a variance "
            "came out negative or below the round-off of the terms it is made of (a prior far "
            "larger than the noise, or an almost noise-free sensor); use "
            "method='square_root', which propagates a factor of P and cannot")
    check_finite(Pp[1:], "the predicted covariance P", _UNSEEN)
    return _Covariances(N, Pp, Pf, G, M, Re, W, logdet)


def _means(model: LinearModel, cov: _Covariances, y3: np.ndarray, u3: np.ndarray,
           x03: np.ndarray, store: str) -> dict[str, np.ndarray]:
    nser, N, p = y3.shape
    n = model.n
    xp = np.empty((nser, N + 1, n))
    xf = np.empty((nser, N, n))
    innov = np.empty((nser, N if store == "all" else 0, p))
    loglik = np.empty(nser)
    _filter_kernels.means_pass_steps(steps_of(model.A), steps_of(model.B), steps_of(model.C),
                                     steps_of(model.D), cov.G, cov.M, cov.W, cov.logdet, N,
                                     y3, u3, x03, xp, xf, innov, loglik, True)
    check_estimates(xp, loglik)
    return dict(xp=xp, xf=xf, innov=innov, loglik=loglik)


def _noise_factors(model: LinearModel) -> np.ndarray:
    """``F[k]`` with ``F F' = [[Ry, Sxy'], [Sxy, Qx]]`` of step k, (N or 1, p+n, p+n)."""
    Ry, Sxy, Qx = (steps_of(X) for X in (model.Ry, model.Sxy, model.Qx))
    K = max(len(Ry), len(Sxy), len(Qx))
    Ry, Sxy, Qx = (np.broadcast_to(X, (K, *X.shape[1:])) for X in (Ry, Sxy, Qx))
    return psd_factors(np.concatenate([np.concatenate([Ry, np.swapaxes(Sxy, 1, 2)], axis=2),
                                       np.concatenate([Sxy, Qx], axis=2)], axis=1))


def psd_factors(M: np.ndarray) -> np.ndarray:
    """:func:`xhat.kalman.psd_factor` of each of the matrices M (K, r, r), by one stacked
    eigen-decomposition where every variance is positive (the others one by one)."""
    d = np.sqrt(np.clip(np.diagonal(M, axis1=1, axis2=2), 0.0, None))
    live = (d > 0).all(axis=1)
    F = np.empty_like(M)
    if live.any():
        dl = d[live]
        w, V = np.linalg.eigh(M[live] / dl[:, :, None] / dl[:, None, :])
        F[live] = dl[:, :, None] * V * np.sqrt(np.clip(w, 0.0, None))[:, None, :]
    for k in np.flatnonzero(~live):
        F[k] = psd_factor(M[k])
    return np.ascontiguousarray(F)


def _square_root(model: LinearModel, y: np.ndarray, u: np.ndarray, x0: np.ndarray,
                 P0: np.ndarray, store: str) -> KalmanResult:
    """One series by the array algorithm with step k's matrices and noise factor."""
    n, p = model.n, model.p
    N = y.shape[0]
    xp, xf = np.empty((N + 1, n)), np.empty((N, n))
    Pp, Pf = np.empty((N + 1, n, n)), np.empty((N, n, n))
    gains, innov, innov_cov = np.empty((N, n, p)), np.empty((N, p)), np.empty((N, p, p))
    loglik, failed = _kernels.sqrt_kalman_steps(
        steps_of(model.A), steps_of(model.B), steps_of(model.C), steps_of(model.D),
        _noise_factors(model), y, np.ascontiguousarray(u), x0, psd_factor(P0), xp, Pp, xf, Pf,
        gains, innov, innov_cov, np.empty((n, n)))
    if failed >= 0:
        check_finite(Pp[1:failed + 1], "the predicted covariance P", _UNSEEN)
        raise NumericalError(f"innovation covariance at sample {failed} is numerically "
                             "singular even in square-root form")
    check_finite(Pp[1:], "the predicted covariance P", _UNSEEN)
    check_estimates(xp[None], np.array([loglik]))
    if store != "all":
        return KalmanResult(xp, None, xf, None, None, None, None, float(loglik))
    return KalmanResult(xp, Pp, xf, Pf, gains, innov, innov_cov, float(loglik))


def rts_smoother(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any) -> Any:
    """:func:`xhat.rts_smoother` of a time-varying model: the RTS gains with step k's A, C,
    Ry and Sxy, shared by the series of one observation pattern.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> C = np.linspace(0.1, 0.2, 5).reshape(5, 1, 1)
    >>> m = xhat.LinearModel(0.9, 1.9, C, Q=0.1, R=0.1)
    >>> rts_smoother(m, np.full(5, 2.0), np.ones(5), 10.0, 0.2).means.shape
    (6, 1)
    """
    from .smoother import smooth_filtered

    N = as_batch(model, y, u)[0].shape[1]
    _memory.require(16.0 * (N + 1) * model.n**2, "y",
                    f"the smoother's gains and covariances of {N} samples", "split the record")
    try:
        filt = kalman_filter(model, y, u, x0, P0, "standard", "all")
    except LostDigits as err:  # as the constant model's smoother (smoother._smoothed)
        raise LostDigits(f"{err}; rts_smoother has no square-root form: xhat.batch_estimate "
                         "gives the smoothed means and covariances from the normal "
                         "equations") from None
    return smooth_filtered(model, filt, _gains)


def _gains(model: LinearModel, innovations: np.ndarray, Pp: np.ndarray, Pf: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    N, n = Pf.shape[0], model.n
    J = np.empty((N, n, n))
    Ps = np.empty((N + 1, n, n))
    mask = np.where(np.isnan(innovations), np.nan, 0.0)
    Pp, Pf = np.ascontiguousarray(Pp), np.ascontiguousarray(Pf)
    # (the loops' last product is n^4 a step: a larger model's through BLAS)
    kernel = (_large_kernels.rts_covariances_steps if n >= LARGE
              else _kernels.rts_covariances_steps)
    failed = kernel(steps_of(model.A), steps_of(model.C), steps_of(model.Ry),
                    steps_of(model.Sxy), mask, Pp, Pf, J, Ps, DEFINITE_RTOL)
    if failed >= 0:  # a singular P(k+1|k): the gain through a generalized inverse
        _generalized.gains(model, np.isnan(innovations), Pp, Pf, J, Ps, failed)
    return J, Ps


def batch_estimate(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any,
                   constraints: Any) -> Any:
    """:func:`xhat.batch_estimate` of a time-varying model, unconstrained: the minimizer of
    the lab's cost J with step k's matrices, J weighing step k's noise by the (generalized)
    inverse of its own joint covariance. With every step's noise and the prior definite, the
    block-tridiagonal normal equations are solved as for a constant model
    (``_varying_batch``); otherwise, or when their elimination cancels digits, the minimizer
    is read off the smoother (the mean of the states given the record, as for singular noise
    in the time-invariant case). ``xhat.batch_estimate`` hands constrained problems to
    ``_varying_qp`` instead; an empty ``Constraints`` is none.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> C = np.linspace(0.1, 0.2, 5).reshape(5, 1, 1)
    >>> m = xhat.LinearModel(0.9, 1.9, C, Q=0.1, R=0.1)
    >>> batch_estimate(m, np.full(5, 2.0), np.ones(5), 10.0, 0.2, None).means.shape
    (6, 1)
    """
    from . import _varying_batch
    from ._generalized import generalized_inverse
    from ._smoothed_cost import from_smoother
    from .batch import BatchResult, Cancelled, _reshape, _stack, prior_weight
    from .constraints import Constraints

    if constraints is not None and not isinstance(constraints, Constraints):
        raise ShapeError(f"constraints: expected xhat.Constraints, got "
                         f"{type(constraints).__name__}")
    y3, u3, batch = as_batch(model, y, u)
    x03 = as_batch_state(x0, "x0", model.n, batch)
    P0 = as_covariance(P0, "P0", model.n)
    P0inv, E0 = prior_weight(P0)
    if not E0.shape[0] and _varying_batch.definite(model):
        # the block-tridiagonal solve, as for a constant model (one factorization for series
        # that share their gaps)
        _check_length(model, y3.shape[1])
        try:
            if len(y3) == 1 or (np.isnan(y3) == np.isnan(y3[:1])).all():
                result = BatchResult(*_varying_batch.estimate(model, y3, u3, x03, P0inv),
                                     "solved")
            else:
                result = _stack([BatchResult(*_varying_batch.estimate(
                    model, y3[i:i + 1], u3[i:i + 1] if len(u3) > 1 else u3,
                    x03[i:i + 1] if len(x03) > 1 else x03, P0inv), "solved")
                    for i in range(len(y3))])
            return _reshape(result, batch)  # (factored_solve checked the estimates)
        except Cancelled:
            pass
    # singular noise or prior, or normal equations that cancel: the smoother's trajectory is
    # the minimizer
    s = rts_smoother(model, y, u, x0, P0)
    X, w, v, cost, cov = from_smoother(model, s.means, s.covariances, y3, u3, x03,
                                       generalized_inverse(P0) if E0.shape[0] else P0inv,
                                       batch)
    check_estimates(X, cost, "full-information cost")
    return _reshape(BatchResult(X, w, v, cost, cov, "solved"), batch)


def simulate(model: LinearModel, u: np.ndarray, x0: np.ndarray, rng: np.random.Generator
             ) -> Any:
    """:func:`xhat.simulate` of a time-varying model (``u`` (N, m) and ``x0`` validated):
    step k's noise is drawn from step k's joint covariance, from the same standard normal
    draws as a time-invariant model, so that equal matrices at every step give its record.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> C = np.linspace(0.1, 0.2, 5).reshape(5, 1, 1)
    >>> m = xhat.LinearModel(0.9, 1.9, C, Q=0.1, R=0.1)
    >>> simulate(m, np.ones((5, 1)), np.array([10.0]), np.random.default_rng(0)).y.shape
    (5, 1)
    """
    from .simulate import Trajectory

    N = u.shape[0]
    _check_length(model, N, "u")
    n, p = model.n, model.p
    if model.has_noise_inputs:
        q = model.q
        Q, S, R, G, H = (steps_of(M) for M in (model.Q, model.S, model.R, model.G, model.H))
        factor = _joint_factors(Q, S, R)
        z = rng.standard_normal((N, q + p))
        noise = np.einsum("kij,kj->ki", factor, z) if len(factor) > 1 else z @ factor[0].T
        w = np.ascontiguousarray(np.einsum("kij,kj->ki", G, noise[:, :q]) if len(G) > 1
                                 else noise[:, :q] @ G[0].T)
        hw = (np.einsum("kij,kj->ki", H, noise[:, :q]) if len(H) > 1
              else noise[:, :q] @ H[0].T)
        v = np.ascontiguousarray(noise[:, q:] + hw)
    else:
        factor = _joint_factors(*(steps_of(M) for M in (model.Qx, model.Sxy, model.Ry)))
        z = rng.standard_normal((N, n + p))
        noise = np.einsum("kij,kj->ki", factor, z) if len(factor) > 1 else z @ factor[0].T
        w = np.ascontiguousarray(noise[:, :n])
        v = np.ascontiguousarray(noise[:, n:])
    x = np.empty((N + 1, n))
    y = np.empty((N, p))
    _varying_kernels.simulate(steps_of(model.A), steps_of(model.B), steps_of(model.C),
                              steps_of(model.D), np.ascontiguousarray(u), w, v, x0, x, y)
    check_finite(x, "the simulated state", "the inputs or x0 are too large for floating point "
                 "with this model, or the model is unstable over this many samples")
    check_finite(y, "the simulated output", "the inputs or states are too large for floating "
                 "point with this model")
    return Trajectory(x, y, u, w, v)


def _joint_factors(Q: np.ndarray, S: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Factors of ``[[Q[k], S[k]], [S[k]', R[k]]]``, one per step (or one when constant)."""
    K = max(len(Q), len(S), len(R))
    Q, S, R = (np.broadcast_to(X, (K, *X.shape[1:])) for X in (Q, S, R))
    return psd_factors(np.concatenate([np.concatenate([Q, S], axis=2),
                                       np.concatenate([np.swapaxes(S, 1, 2), R], axis=2)],
                                      axis=1))
