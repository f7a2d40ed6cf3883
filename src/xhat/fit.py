"""Fitting the noise covariances (and the prior) from data: EM and maximum likelihood.

``fit_noise`` estimates any of Q, R, S, x0 and P0 of a model from a record, holding the rest
fixed: by expectation-maximization (Shumway and Stoffer 1982, 2000), whose closed-form updates
from the RTS smoother never decrease the likelihood, or by direct maximization of the exact
log-likelihood (L-BFGS-B, gradient by Fisher's identity from the same smoother statistics), or
by autocovariance least squares (:mod:`xhat.als`). Standard errors come from the observed
information at the optimum.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize

from . import _display
from ._em import Statistics, expected_statistics, structured
from ._fit_checks import check_fit, check_prior
from ._mle import (
    Blocks,
    from_unconstrained,
    maximize,
    q_function,
    score_matrices,
    standard_errors,
    unconstrained,
    unconstrained_score,
)
from ._validate import as_batch as _as_batch
from ._validate import as_batch_state, as_choice, as_covariance, as_positive_int, held_inputs
from .exceptions import NumericalError, ShapeError, XhatError, XhatWarning
from .frames import take_data
from .model import LinearModel

__all__ = ["NoiseFit", "fit_noise"]

_NAMES = ("Q", "R", "S", "x0", "P0")
_STRUCTURES = ("full", "diagonal", "scalar")


@dataclass(frozen=True, eq=False, repr=False)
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
        The prior mean, fitted or as given (zero on the diffuse states of a diffuse prior).
    P0 : (n, n) or (S, n, n) array, or the diffuse prior as given
        The prior covariance, fitted or as given; with ``P0="stationary"`` the stationary
        covariance of the fitted model; with a diffuse prior the ``P0`` given ("diffuse" or
        :class:`xhat.priors.Diffuse`). Either way ``kalman_filter(fit.model, y, x0=fit.x0,
        P0=fit.P0)`` has the fit's log-likelihood.
    rejected : (N, p) or (S, N, p) bool array, or None
        With a gate: the measurements the gate rejected at the fitted model (missing for the
        fit); None without one.
    """

    model: Any
    log_likelihood: Any
    history: Any
    converged: Any
    iterations: Any
    method: str
    standard_errors: dict[str, np.ndarray] | None
    x0: np.ndarray
    P0: Any
    rejected: np.ndarray | None = None

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)


def fit_noise(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any = None, P0: Any, method: str = "em",
    fit: Any = ("Q", "R"), structure: Any = "full", iterations: int = 500,
    tol: float = 1e-8, pooled: bool = False, inputs: str = "complete",
    standard_errors: bool = True, gate: float | None = None, gate_by: str = "sample",
    callback: Callable[[float], None] | None = None,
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

    Priors (:mod:`xhat.priors`): with ``P0="diffuse"`` (or :class:`xhat.priors.Diffuse`) both
    methods maximize the exact diffuse log-likelihood (Durbin and Koopman 2012, eq. 7.4), EM
    from the exact posterior under the flat prior (the full-information solve with zero prior
    weight; the diffuse likelihood is the marginal likelihood under the flat prior up to a
    constant, so EM still never decreases it). With ``P0="stationary"`` the prior covariance
    is the stationary one of the current Q (``P0 = A P0 A' + G Q G'``), recomputed at every
    step: the MLE score carries its derivative (an adjoint Lyapunov equation), and the EM
    M-step, which has no closed form then, maximizes the EM Q-function numerically from the
    closed-form step (a generalized EM step: the likelihood still never decreases).

    With ``gate=level`` the filter and smoother of every iteration are the gated ones
    (:mod:`xhat.gating`): a measurement they reject is missing for that iteration. The
    rejected set can change between iterations, so EM is no longer monotone; the standard
    errors are those of the fit with the final rejected set held missing.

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
        Prior mean of ``x[0]``: the start when fitted (pooled: one for every series, from
        the mean of those given), else fixed.
    P0 : (n, n) array_like, "diffuse", "stationary" or xhat.priors.Diffuse
        Prior covariance of ``x[0]``: the start when fitted (positive definite), else fixed;
        or a prior of :mod:`xhat.priors` (x0 may then be omitted: ignored on the diffuse
        states, the stationary mean by default), with which P0 is not fitted (nor x0 with a
        diffuse prior).
    method : {"em", "mle", "als"}
    fit : sequence of str
        Any of "Q", "R", "S", "x0", "P0". S is fitted jointly with Q and R (the joint
        covariance of ``[w; v]``), all "full". A nonzero S held fixed couples Q and R
        through that joint covariance: ``"mle"`` fits them (EM has no closed-form update
        then and is refused). P0 needs several series, pooled.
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
        Compute the standard errors (one more smoother pass per free parameter).
    gate : float, optional
        An outlier gate of this level (a probability, say 0.999) in the filter and smoother
        of every iteration; the result's ``rejected`` says what it rejected at the end. Not
        with a diffuse prior (no finite innovation covariance to size it by) nor with "als".
    gate_by : {"sample", "component"}
        As in :func:`xhat.kalman_filter`.
    callback : callable, optional
        Called with the log-likelihood after every evaluation of it: once per EM iteration;
        for ``"mle"`` once per function evaluation, line searches and the standard errors'
        included. A progress hook (``xhat fit`` draws its bar with it); it must not raise.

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
        A record with no more observed scalars than free parameters, or one that does not
        determine ``x[0]`` under a diffuse prior.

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
    >>> walk = xhat.LinearModel(1.0, None, 1.0, Q=1.0, R=1.0)  # a random walk: no stationary
    >>> diffuse = xhat.fit_noise(walk, xhat.simulate(walk, 500, 0.0, seed=1).y, P0="diffuse")
    >>> diffuse.P0, diffuse.converged
    ('diffuse', True)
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
    from . import priors
    from .gating import as_gate

    checked_gate = as_gate(gate, gate_by, model.p)
    gate_spec = None if checked_gate is None else (checked_gate.level, checked_gate.by)
    x0r, P0r, diffuse = priors.resolve_prior(model, x0, P0, None, u)
    stationary = diffuse is None and isinstance(P0, str)
    check_prior(names, method, diffuse is not None, stationary, gate_spec is not None, P0)
    x0s = as_batch_state(x0r, "x0", model.n, batch)
    if pooled and "x0" in names:
        # a pooled fit has one x0 for every series (the M-step's and the score's): it starts
        # from the mean of those given
        x0s = x0s.mean(axis=0, keepdims=True)
    P0m = as_covariance(P0r, "P0", model.n)
    if method == "als":
        return _als(model, y3, u3, x0s, P0 if isinstance(P0, str) else P0m, names,
                    structures, batch, pooled)
    check_fit(model, names, structures, P0m, y3, pooled, bool(batch), method)
    lyapunov = (model.A, model.G) if stationary and "Q" in names else None
    blocks = Blocks(names, structures, dict(Q=model.Q, R=model.R, P0=P0m), model.q, model.p,
                    lyapunov, coupled="S" not in names and bool(np.any(model.S)))
    prior = _Prior(diffuse, P0 if diffuse is not None else None, gate_spec)
    if pooled or not batch:
        # an x0 held fixed is returned as it was given: one (n,) for every series, or one
        # per series (also a batch of one)
        per_series_x0 = bool(batch) and "x0" not in names and np.ndim(x0r) >= 2
        one = _fit(model, blocks, y3, u3, x0s, P0m, method, iterations, float(tol),
                   standard_errors, per_series_x0, prior, callback)
        if not one.converged:
            warnings.warn(f"fit_noise: {method} did not converge within {iterations} "
                          f"iterations (tol={tol}); the result is the last iterate, "
                          "converged=False", XhatWarning, stacklevel=2)
        if one.rejected is not None and not batch:
            one = dataclasses.replace(one, rejected=one.rejected[0])
        return one
    fits = [_fit(model, blocks, y3[s:s + 1], u3[min(s, len(u3) - 1):][:1],
                 x0s[min(s, len(x0s) - 1):][:1], P0m, method, iterations, float(tol),
                 standard_errors, False, prior, callback) for s in range(len(y3))]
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


@dataclass(frozen=True, eq=False)
class _Prior:
    """What the E-step needs besides the parameters: a diffuse prior (and the P0 it was
    given as, returned as the fit's P0), an outlier gate (level, by)."""

    diffuse: Any
    given: Any
    gate: tuple[float, str] | None


def _params(model: LinearModel, x0: np.ndarray, P0: np.ndarray) -> dict[str, np.ndarray]:
    return dict(Q=np.array(model.Q), R=np.array(model.R), S=np.array(model.S),
                x0=np.array(x0), P0=np.array(P0))


def _model(model: LinearModel, params: dict[str, np.ndarray], names: tuple[str, ...],
           *, candidate: bool = False) -> LinearModel:
    """The model with the fitted covariances; a ``candidate`` of an iteration (whose
    parametrization keeps it valid) without validating it again, the result validated."""
    changes = {k: params[k] for k in ("Q", "R", "S") if k in names}
    if not changes:
        return model
    if candidate and not model.time_varying:
        return model._with_valid_noise(changes.get("Q", model.Q), changes.get("R", model.R),
                                       changes.get("S", model.S))
    return model.replace(**changes)


def _fit(model: LinearModel, blocks: Blocks, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray,
         P0: np.ndarray, method: str, iterations: int, tol: float, errors: bool,
         shared_x0: bool, prior: _Prior,
         callback: Callable[[float], None] | None = None) -> NoiseFit:
    names = blocks.fit
    observed = int(np.sum(~np.isnan(y3)))

    def evaluate(params: dict[str, np.ndarray], data: np.ndarray = y3,
                 gate: Any = prior.gate) -> Statistics:
        # (with a fixed nonzero S, Q and R from their own factors may make the joint
        # covariance indefinite: such a candidate is validated, and refused as a step too far)
        stats = expected_statistics(_model(model, params, names, candidate=not blocks.coupled),
                                    data, u3, params["x0"],
                                    params["P0"], diffuse=prior.diffuse, gate=gate)
        if callback is not None:
            callback(stats.log_likelihood)
        return stats

    try:
        return _fit_core(model, blocks, y3, u3, x0, P0, method, iterations, tol, errors,
                         shared_x0, observed, evaluate, prior)
    except np.linalg.LinAlgError as exc:
        if isinstance(exc, XhatError):
            raise
        raise NumericalError(f"fit_noise: the {method} fit broke down numerically ({exc}): a "
                             "fitted covariance became singular; fit fewer parameters or a "
                             "diagonal structure") from None


def _fit_core(model: LinearModel, blocks: Blocks, y3: np.ndarray, u3: np.ndarray,
              x0: np.ndarray, P0: np.ndarray, method: str, iterations: int, tol: float,
              errors: bool, shared_x0: bool, observed: int, evaluate: Any,
              prior: _Prior) -> NoiseFit:
    names = blocks.fit
    params = blocks.prior(_params(model, x0, P0))
    if method == "em":
        params, stats, history, converged, done = _em(blocks, evaluate, params, iterations,
                                                      tol, observed)
    elif prior.gate is None:
        best = maximize(blocks, evaluate, params, iterations=iterations, tol=tol,
                        scale=observed)
        params, stats, history = best.params, best.stats, best.history
        converged, done = best.converged, best.iterations
    else:
        params, stats, history, converged, done = _gated_mle(blocks, evaluate, params, y3,
                                                             iterations, tol, observed)
    if errors and stats.rejected is not None:
        # the information of the fit with its final rejected set held missing: the gate's
        # decisions are no smooth function of the parameters to differentiate
        masked = np.where(stats.rejected, np.nan, y3)
        se = standard_errors(blocks, lambda p: evaluate(p, masked, None), params)
    else:
        se = standard_errors(blocks, evaluate, params, stats) if errors else None
    x0_out = params["x0"]
    x0_out = x0_out[0] if len(x0_out) == 1 and not shared_x0 else x0_out
    P0_out = prior.given if prior.diffuse is not None else np.array(params["P0"])
    return NoiseFit(_model(model, params, names), stats.log_likelihood,
                    np.array(history), converged, done, method, se, x0_out, P0_out,
                    stats.rejected)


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
        new = _m_step(blocks, stats, params)
        params = new if blocks.lyapunov is None else _stationary_step(blocks, stats, params,
                                                                       new)
    return params, stats, history, False, iterations


def _gated_mle(blocks: Blocks, evaluate: Any, params: dict[str, np.ndarray], y3: np.ndarray,
               iterations: int, tol: float, observed: int
               ) -> tuple[dict[str, np.ndarray], Statistics, list[float], bool, int]:
    """Maximum likelihood with a gate: the gated likelihood jumps where the gate's decisions
    change, which a quasi-Newton search cannot cross, so the rejected set is held while the
    smooth likelihood of the rest is maximized, then renewed by the gated filter at the
    optimum, until it repeats: a model whose gate rejects exactly the measurements it was
    fitted without."""
    stats = evaluate(params)
    history, done, converged, seen = [stats.log_likelihood], 0, False, set()
    while done < iterations:
        key = np.packbits(stats.rejected).tobytes()
        if key in seen:  # the set repeats (a fixed point, or a cycle: then not converged)
            break
        seen.add(key)
        masked = np.where(stats.rejected, np.nan, y3)
        best = maximize(blocks, lambda p, m=masked: evaluate(p, m, None), params,
                        iterations=iterations - done, tol=tol, scale=observed)
        params, done = best.params, done + max(best.iterations, 1)
        history += best.history[1:]
        previous, stats = stats.rejected, evaluate(params)
        history.append(stats.log_likelihood)
        converged = best.converged and np.array_equal(previous, stats.rejected)
        if converged:
            break
    return params, stats, history, converged, min(done, iterations)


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
    return blocks.prior(new)


def _stationary_step(blocks: Blocks, stats: Statistics, old: dict[str, np.ndarray],
                     params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The M-step under a stationary prior, whose covariance moves with Q: the EM Q-function
    (prior term included) maximized over the noise parameters by L-BFGS-B with its exact
    gradient, from the better of the closed-form step ``params`` and the previous iterate
    ``old`` (at which ``stats`` were taken; x0 updated). Any increase of the Q-function is a
    generalized EM step, which never decreases the likelihood; the best candidate is kept."""
    noise = tuple(name for name in blocks.fit if name in ("Q", "R", "S"))
    sub = dataclasses.replace(blocks, fit=noise,
                              structure={k: v for k, v in blocks.structure.items()
                                         if k in noise})
    old = sub.prior({**old, "x0": params["x0"]})
    candidates = [c for c in (params, old) if np.isfinite(q_function(sub, stats, c))]
    start = max(candidates, key=lambda c: q_function(sub, stats, c))
    scale = float(stats.steps)

    def objective(phi: np.ndarray) -> tuple[float, np.ndarray]:
        try:
            trial = from_unconstrained(sub, phi, start)
            value = q_function(sub, stats, trial)
            if not np.isfinite(value):
                raise np.linalg.LinAlgError("not a covariance")
            g = unconstrained_score(sub, score_matrices(sub, stats, trial), trial)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            return np.inf, np.zeros_like(phi)
        return -value / scale, -g / scale

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # exp overflow in a trial step: inf
        res = scipy.optimize.minimize(objective, unconstrained(sub, start), jac=True,
                                      method="L-BFGS-B", options=dict(maxiter=100))
    best = from_unconstrained(sub, np.asarray(res.x, float), start)
    if not q_function(sub, stats, best) >= q_function(sub, stats, start):
        best = start
    return {**params, **{k: best[k] for k in ("Q", "R", "S", "P0")}}


def _stacked(fits: list[NoiseFit], method: str) -> NoiseFit:
    se = None
    if fits[0].standard_errors is not None:
        se = {k: np.stack([f.standard_errors[k] for f in fits])  # type: ignore[index]
              for k in fits[0].standard_errors}
    P0 = np.stack([f.P0 for f in fits]) if isinstance(fits[0].P0, np.ndarray) else fits[0].P0
    rejected = None if fits[0].rejected is None else \
        np.concatenate([f.rejected for f in fits])  # type: ignore[misc]
    return NoiseFit([f.model for f in fits], np.array([f.log_likelihood for f in fits]),
                    tuple(f.history for f in fits), np.array([f.converged for f in fits]),
                    np.array([f.iterations for f in fits]), method, se,
                    np.stack([f.x0 for f in fits]), P0, rejected)


def _als(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray, P0: Any,
         names: tuple[str, ...], structures: dict[str, str], batch: tuple[int, ...],
         pooled: bool) -> NoiseFit:
    """Autocovariance least squares by :func:`xhat.als.als_fit`, wrapped as a NoiseFit (one
    call per series unless pooled; no standard errors)."""
    from .als import als_fit
    from .kalman import kalman_filter
    from .priors import stationary_covariance

    def one(y: np.ndarray, u: np.ndarray, x: np.ndarray) -> NoiseFit:
        u = u if len(u) > 1 else u[0]
        x = x if len(x) > 1 else x[0]
        y = y if len(y) > 1 else y[0]
        fitted = als_fit(model, y, u, x0=x, P0=P0, fit=names, structure=structures).model
        loglik = float(np.sum(kalman_filter(fitted, y, u, x0=x, P0=P0).log_likelihood))
        P0_out = stationary_covariance(fitted) if isinstance(P0, str) and P0 == "stationary" \
            else P0
        return NoiseFit(fitted, loglik, np.array([loglik]), True, 1, "als", None, x, P0_out)

    if pooled or not batch:
        return one(y3, u3, x0)
    return _stacked([one(y3[s:s + 1], u3[min(s, len(u3) - 1):][:1],
                         x0[min(s, len(x0) - 1):][:1]) for s in range(len(y3))], "als")
