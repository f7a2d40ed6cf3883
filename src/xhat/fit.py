"""Fitting the noise covariances (and the prior) from data: EM and maximum likelihood.

``fit_noise`` estimates any of Q, R, S, x0 and P0 of a model from a record, holding the rest
fixed: by expectation-maximization (Shumway and Stoffer 1982, 2000), whose closed-form updates
from the RTS smoother never decrease the likelihood, or by direct maximization of the exact
log-likelihood (L-BFGS-B, gradient by Fisher's identity from the same smoother statistics), or
by autocovariance least squares (:mod:`xhat.als`). Standard errors come from the observed
information at the optimum.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._em import Statistics, expected_statistics, structured
from ._fit_checks import check_fit
from ._mle import Blocks, maximize, standard_errors
from ._validate import as_batch as _as_batch
from ._validate import as_batch_state, as_choice, as_covariance, as_positive_int, held_inputs
from .exceptions import NumericalError, ShapeError, XhatError, XhatWarning
from .frames import take_data
from .model import LinearModel

__all__ = ["NoiseFit", "fit_noise"]

_NAMES = ("Q", "R", "S", "x0", "P0")
_STRUCTURES = ("full", "diagonal", "scalar")


@dataclass(frozen=True, eq=False)
class NoiseFit:
    """What :func:`fit_noise` returns.

    Attributes
    ----------
    model : LinearModel, or list of LinearModel
        The fitted model (everything not fitted unchanged); one per series for a batch fitted
        with ``pooled=False``.
    log_likelihood : float or (S,) array
        The exact log-likelihood of the data under the fitted model and prior.
    history : (iterations + 1,) array, or tuple of them
        The log-likelihood at the start and after each iteration.
    converged : bool or (S,) array
    iterations : int or (S,) array
    method : str
    standard_errors : dict of str to array, or None
        Name -> standard errors shaped like the parameter (stacked (S, ...) per series), from
        the observed information at the optimum; None where the method gives none.
    x0 : (n,) or (S, n) array
        The prior mean, fitted or as given.
    P0 : (n, n) or (S, n, n) array
        The prior covariance, fitted or as given.
    """

    model: Any
    log_likelihood: Any
    history: Any
    converged: Any
    iterations: Any
    method: str
    standard_errors: dict[str, np.ndarray] | None
    x0: np.ndarray
    P0: np.ndarray

    def __repr__(self) -> str:
        if isinstance(self.model, list):
            return (f"NoiseFit(method={self.method!r}, series={len(self.model)}, "
                    f"converged={int(np.sum(self.converged))}/{len(self.model)})")
        return (f"NoiseFit(method={self.method!r}, log_likelihood={self.log_likelihood:.6g}, "
                f"converged={self.converged}, iterations={self.iterations})")


def fit_noise(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any, P0: Any, method: str = "em",
    fit: Any = ("Q", "R"), structure: Any = "full", iterations: int = 500,
    tol: float = 1e-8, pooled: bool = False, inputs: str = "complete",
    standard_errors: bool = True,
) -> NoiseFit:
    """Fit noise covariances (and the prior) to a record by maximum likelihood.

    ``method="em"`` iterates the closed-form updates of expectation-maximization from the RTS
    smoother and its lag-one covariances (Shumway and Stoffer 1982; missing data as in Shumway
    and Stoffer 2000): the log-likelihood never decreases. ``method="mle"`` maximizes the exact
    log-likelihood of :func:`xhat.kalman_filter` with L-BFGS-B, covariances parametrized by a
    Cholesky factor with log diagonal (log variances, a log multiple), the gradient by Fisher's
    identity from the smoother. ``method="als"`` is autocovariance least squares
    (:func:`xhat.als.als_fit`). Inputs ``B u``, ``D u``, S and missing measurements (NaN) are
    honoured; with noise inputs G, Q is the (q, q) covariance of the noise w itself.

    Parameters
    ----------
    model : LinearModel
        The starting point: its Q, R, S are the initial values of the fitted ones and the
        fixed values of the others. A fitted covariance must start positive definite (EM
        cannot leave a zero variance).
    y : (N, p) or (S, N, p) array_like
        The record; a batch of S series fits one model per series, or one for all
        (``pooled=True``).
    u : (N, m) or (S, N, m) array_like, optional
    x0 : (n,) or (S, n) array_like
        Prior mean of ``x[0]``: the start when fitted, else fixed.
    P0 : (n, n) array_like
        Prior covariance of ``x[0]``: the start when fitted (positive definite), else fixed.
    method : {"em", "mle", "als"}
    fit : sequence of str
        Any of "Q", "R", "S", "x0", "P0". S is fitted jointly with Q and R (the joint
        covariance of ``[w; v]``), all "full". P0 needs several series, pooled.
    structure : {"full", "diagonal", "scalar"} or dict
        "diagonal" fits the variances only, "scalar" a multiple of the given matrix; a dict
        gives it per matrix name (Q, R, P0), "full" for the ones it omits.
    iterations : int
        At most this many iterations; a fit that has not converged by then is returned with
        ``converged=False`` and an :class:`xhat.XhatWarning`.
    tol : float
        Convergence when an iteration changes the log-likelihood by less than ``tol`` times
        its magnitude (or the number of observed scalars, if larger: a log-likelihood near
        zero is no smaller problem).
    pooled : bool
        With a batch: one model for every series (their statistics summed) instead of one
        per series.
    inputs : {"complete", "hold"}
        Missing inputs, as in :func:`xhat.kalman_filter`.
    standard_errors : bool
        Compute the standard errors (2 smoother passes per free parameter).

    Returns
    -------
    NoiseFit

    Raises
    ------
    ShapeError
        Unknown names in ``fit`` or ``structure``; a parameter that is not identifiable (G
        without full column rank, noise the outputs never see, more noise parameters than
        the innovation model has, x0 of unobservable states, P0 from one series).
    DataError
        A record with no more observed scalars than free parameters.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> truth = xhat.LinearModel(0.9, None, 1.0, Q=0.5, R=1.0)
    >>> data = xhat.simulate(truth, 2000, 0.0, seed=3)
    >>> start = truth.replace(Q=1.0, R=0.2)
    >>> result = xhat.fit_noise(start, data.y, x0=0.0, P0=1.0, method="mle")
    >>> q, r = float(result.model.Q[0, 0]), float(result.model.R[0, 0])
    >>> bool(abs(q - 0.5) < 4 * result.standard_errors["Q"][0, 0]), result.converged
    (True, True)
    """
    method = as_choice(method, "method", ("em", "mle", "als"))
    if isinstance(model, list | tuple):
        raise ShapeError("model: expected one LinearModel (the starting point), got a "
                         f"{type(model).__name__}")
    if not isinstance(model, LinearModel):
        raise ShapeError(f"model: expected a LinearModel, got {type(model).__name__}")
    if model.time_varying:
        raise ShapeError(f"model: fit_noise fits a time-invariant model; got a time-varying "
                         f"one ({model.steps} steps)")
    names = _fit_names(fit)
    structures = _structures(structure, names)
    iterations = as_positive_int(iterations, "iterations")
    if not (isinstance(tol, float | int) and not isinstance(tol, bool) and 0 < tol < 1):
        raise ShapeError(f"tol: expected a number in (0, 1), got {tol!r}")
    if not isinstance(pooled, bool | np.bool_):
        raise ShapeError(f"pooled: expected True or False, got {pooled!r}")
    y, u, _ = take_data(model, y, u, None)
    u = held_inputs(u, inputs, model.m)
    y3, u3, batch = _as_batch(model, y, u)
    if len(batch) > 1:
        raise ShapeError(f"y: expected (N, p) or (S, N, p), got shape {np.shape(y)}")
    x0s = as_batch_state(x0, "x0", model.n, batch)
    P0m = as_covariance(P0, "P0", model.n)
    if method == "als":
        return _als(model, y3, u3, x0s, P0m, names, structures, batch, pooled)
    check_fit(model, names, structures, P0m, y3, pooled, bool(batch))
    blocks = Blocks(names, structures, dict(Q=model.Q, R=model.R, P0=P0m), model.q, model.p)
    if pooled or not batch:
        one = _fit(model, blocks, y3, u3, x0s, P0m, method, iterations, float(tol),
                   standard_errors, bool(batch) and "x0" not in names)
        if not one.converged:
            warnings.warn(f"fit_noise: {method} did not converge within {iterations} "
                          f"iterations (tol={tol}); the result is the last iterate, "
                          "converged=False", XhatWarning, stacklevel=2)
        return one
    fits = [_fit(model, blocks, y3[s:s + 1], u3[min(s, len(u3) - 1):][:1],
                 x0s[min(s, len(x0s) - 1):][:1], P0m, method, iterations, float(tol),
                 standard_errors, False) for s in range(len(y3))]
    stuck = [s for s, f in enumerate(fits) if not f.converged]
    if stuck:
        warnings.warn(f"fit_noise: {method} did not converge within {iterations} iterations "
                      f"(tol={tol}) for series {stuck}; those results are their last "
                      "iterates, converged=False", XhatWarning, stacklevel=2)
    return _stacked(fits, method)


def _fit_names(fit: Any) -> tuple[str, ...]:
    if isinstance(fit, str):
        fit = (fit,)
    try:
        given = list(fit)
    except TypeError:
        raise ShapeError(f"fit: expected a sequence of names among {', '.join(_NAMES)}, got "
                         f"{type(fit).__name__}") from None
    bad = [f for f in given if not isinstance(f, str) or f not in _NAMES]
    if bad or not given:
        raise ShapeError(f"fit: expected a non-empty subset of {', '.join(map(repr, _NAMES))}, "
                         f"got {given!r}" + (f" (unknown: {bad!r})" if bad else ""))
    if len(set(given)) != len(given):
        raise ShapeError(f"fit: expected distinct names, got {given!r}")
    return tuple(name for name in _NAMES if name in given)


def _structures(structure: Any, names: tuple[str, ...]) -> dict[str, str]:
    if isinstance(structure, str):
        as_choice(structure, "structure", _STRUCTURES)
        given = {name: structure for name in ("Q", "R", "P0") if name in names}
    elif isinstance(structure, dict):
        bad = [k for k in structure if k not in ("Q", "R", "P0")]
        if bad:
            raise ShapeError(f"structure: expected keys among 'Q', 'R', 'P0' (the fitted "
                             f"covariances), got {bad!r}")
        for key, value in structure.items():
            as_choice(value, f"structure[{key!r}]", _STRUCTURES)
        given = {name: structure.get(name, "full") for name in ("Q", "R", "P0")
                 if name in names}
    else:
        raise ShapeError(f"structure: expected one of {', '.join(map(repr, _STRUCTURES))} or "
                         f"a dict of them per matrix, got {type(structure).__name__}")
    return given


def _params(model: LinearModel, x0: np.ndarray, P0: np.ndarray) -> dict[str, np.ndarray]:
    return dict(Q=np.array(model.Q), R=np.array(model.R), S=np.array(model.S),
                x0=np.array(x0), P0=np.array(P0))


def _model(model: LinearModel, params: dict[str, np.ndarray], names: tuple[str, ...]
           ) -> LinearModel:
    changes = {k: params[k] for k in ("Q", "R", "S") if k in names}
    return model.replace(**changes) if changes else model


def _fit(model: LinearModel, blocks: Blocks, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray,
         P0: np.ndarray, method: str, iterations: int, tol: float, errors: bool,
         shared_x0: bool) -> NoiseFit:
    names = blocks.fit
    observed = int(np.sum(~np.isnan(y3)))

    def evaluate(params: dict[str, np.ndarray]) -> Statistics:
        return expected_statistics(_model(model, params, names), y3, u3, params["x0"],
                                   params["P0"])

    try:
        return _fit_core(model, blocks, y3, u3, x0, P0, method, iterations, tol, errors,
                         shared_x0, observed, evaluate)
    except np.linalg.LinAlgError as exc:
        if isinstance(exc, XhatError):
            raise
        raise NumericalError(f"fit_noise: the {method} fit broke down numerically ({exc}): a "
                             "fitted covariance became singular; fit fewer parameters or a "
                             "diagonal structure") from None


def _fit_core(model: LinearModel, blocks: Blocks, y3: np.ndarray, u3: np.ndarray,
              x0: np.ndarray, P0: np.ndarray, method: str, iterations: int, tol: float,
              errors: bool, shared_x0: bool, observed: int, evaluate: Any) -> NoiseFit:
    names = blocks.fit
    params = _params(model, x0, P0)
    if method == "em":
        params, stats, history, converged, done = _em(blocks, evaluate, params, iterations,
                                                      tol, observed)
    else:
        best = maximize(blocks, evaluate, params, iterations=iterations, tol=tol,
                        scale=observed)
        params, stats, history = best.params, best.stats, best.history
        converged, done = best.converged, best.iterations
    se = standard_errors(blocks, evaluate, params) if errors else None
    x0_out = params["x0"]
    x0_out = x0_out[0] if len(x0_out) == 1 and not shared_x0 else x0_out
    return NoiseFit(_model(model, params, names), stats.log_likelihood,
                    np.array(history), converged, done, method, se, x0_out,
                    np.array(params["P0"]))


def _em(blocks: Blocks, evaluate: Any, params: dict[str, np.ndarray], iterations: int,
        tol: float, observed: int) -> tuple[dict[str, np.ndarray], Statistics, list[float],
                                            bool, int]:
    history: list[float] = []
    for done in range(iterations + 1):
        stats = evaluate(params)
        history.append(stats.log_likelihood)
        if done and abs(history[-1] - history[-2]) <= tol * max(abs(history[-1]), observed):
            return params, stats, history, True, done
        if done == iterations:
            break
        params = _m_step(blocks, stats, params)
    return params, stats, history, False, iterations


def _m_step(blocks: Blocks, stats: Statistics, params: dict[str, np.ndarray]
            ) -> dict[str, np.ndarray]:
    """The exact maximizer of the EM Q-function over the fitted parameters."""
    q, names, new = blocks.q, blocks.fit, dict(params)
    M = stats.second_moment / stats.steps
    if "S" in names:
        new.update(Q=M[:q, :q], R=M[q:, q:], S=M[:q, q:])
    else:
        # The classic update over the N - 1 transitions the record sees (Shumway-Stoffer;
        # pykalman's): a last state noise the data say nothing about adds exactly the current
        # Q to the sum, which leaves the fixed points alone but drags every iterate back by 1/N.
        free = stats.free_last
        Mw = (stats.second_moment[:q, :q] - free * params["Q"]) / (stats.steps - free)
        for name, part in (("Q", Mw), ("R", M[q:, q:])):
            if name in names:
                new[name] = structured(part, blocks.base[name], blocks.structure[name])
    if "x0" in names:
        new["x0"] = stats.first_means.mean(axis=0, keepdims=True)
    if "P0" in names:
        d = stats.first_means - new["x0"]
        E0 = (stats.first_covariances.sum(axis=0) + d.T @ d) / len(d)
        new["P0"] = structured(E0, blocks.base["P0"], blocks.structure["P0"])
    for name in ("Q", "R", "P0"):
        new[name] = 0.5 * (new[name] + new[name].T)
    return new


def _stacked(fits: list[NoiseFit], method: str) -> NoiseFit:
    se = None
    if fits[0].standard_errors is not None:
        se = {k: np.stack([f.standard_errors[k] for f in fits])  # type: ignore[index]
              for k in fits[0].standard_errors}
    return NoiseFit([f.model for f in fits], np.array([f.log_likelihood for f in fits]),
                    tuple(f.history for f in fits), np.array([f.converged for f in fits]),
                    np.array([f.iterations for f in fits]), method, se,
                    np.stack([f.x0 for f in fits]), np.stack([f.P0 for f in fits]))


def _als(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray, P0: np.ndarray,
         names: tuple[str, ...], structures: dict[str, str], batch: tuple[int, ...],
         pooled: bool) -> NoiseFit:
    """Autocovariance least squares by :func:`xhat.als.als_fit`, wrapped as a NoiseFit (one
    call per series unless pooled; no standard errors)."""
    from .als import als_fit
    from .kalman import kalman_filter

    def one(y: np.ndarray, u: np.ndarray, x: np.ndarray) -> NoiseFit:
        u = u if len(u) > 1 else u[0]
        x = x if len(x) > 1 else x[0]
        y = y if len(y) > 1 else y[0]
        fitted = als_fit(model, y, u, x0=x, P0=P0, fit=names, structure=structures).model
        loglik = float(np.sum(kalman_filter(fitted, y, u, x0=x, P0=P0).log_likelihood))
        return NoiseFit(fitted, loglik, np.array([loglik]), True, 1, "als", None, x, P0)

    if pooled or not batch:
        return one(y3, u3, x0)
    return _stacked([one(y3[s:s + 1], u3[min(s, len(u3) - 1):][:1],
                         x0[min(s, len(x0) - 1):][:1]) for s in range(len(y3))], "als")
