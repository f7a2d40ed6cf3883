"""Forecasts: the states and outputs after the end of a record, with their uncertainty."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _display, _memory
from ._validate import (
    all_finite,
    as_choice,
    as_inputs,
    as_positive_int,
    as_probability,
    check_model,
)
from .batch import BatchResult
from .exceptions import NumericalError, ShapeError
from .kalman import KalmanResult, confidence_bounds
from .mhe import MHEResult
from .model import LinearModel
from .smoother import SmootherResult
from .varying import refuse_time_varying

__all__ = ["Forecast", "forecast"]


@dataclass(frozen=True, eq=False, repr=False)
class Forecast:
    """The next ``steps`` states and outputs after a record of N samples.

    Row j is sample ``N + j`` given the record (samples counted from 0, MATLAB's row N+j+1):
    ``means[j] = x(N+j|N-1)``, and row 0 is the filter's last prediction ``x(N|N-1)``. With a
    batch every field has the leading batch dimensions of the result it came from.

    Attributes
    ----------
    means : (steps, n) array
        ``x(N+j|N-1)``.
    covariances : (steps, n, n) array or None
        Their covariances; None when the result carried none (an MHE result, or a filter run
        with ``store="means"``).
    outputs : (steps, p) array
        ``C x(N+j|N-1) + D u[j]``, the predicted measurements.
    output_covariances : (steps, p, p) array or None
        ``C P C' + R``: the covariance of the measurement itself, noise included.
    level : float
        The default coverage of :meth:`interval`.
    """

    means: np.ndarray
    covariances: np.ndarray | None
    outputs: np.ndarray
    output_covariances: np.ndarray | None
    level: float

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def interval(
        self, level: float | None = None, which: str = "states"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Two-sided bounds ``mean -+ z sqrt(diag(covariance))`` per component.

        Parameters
        ----------
        level : float, optional
            Coverage probability; the forecast's ``level`` when omitted.
        which : {"states", "outputs"}

        Returns
        -------
        lower, upper : (steps, n) arrays for "states", (steps, p) for "outputs"

        Examples
        --------
        >>> import numpy as np, xhat
        >>> r = xhat.kalman_filter(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> f = xhat.forecast(xhat.tank(), r, 3, np.ones(3))
        >>> [a.shape for a in f.interval(which="outputs")]
        [(3, 1), (3, 1)]
        """
        which = as_choice(which, "which", ("states", "outputs"))
        level = self.level if level is None else as_probability(level)
        means, cov = ((self.means, self.covariances) if which == "states"
                      else (self.outputs, self.output_covariances))
        if cov is None:
            raise ShapeError("which: this forecast has no covariances (it started from a "
                             "result without them: an MHE result, or a filter run with "
                             "store='means'); forecast from kalman_filter or rts_smoother "
                             "for bounds")
        return confidence_bounds(means, cov, level)


def forecast(
    model: LinearModel, result: Any, steps: int, u: Any = None, level: float = 0.95
) -> Forecast:
    """Forecast the next ``steps`` states and outputs after a record.

    Starting from the last prediction of ``result``, ``x(N|N-1)`` and ``P(N|N-1)``, the
    forecast iterates the model without measurements:

        x+ = A x + B u[j],   P+ = A P A' + Q,
        y  = C x + D u[j],   cov(y) = C P C' + R.

    This is exactly what :func:`xhat.kalman_filter` does with missing measurements appended to
    the record (what statsmodels calls forecasting). A smoother's last estimate is the filter's
    last prediction, so :func:`xhat.rts_smoother` and the unconstrained
    :func:`xhat.batch_estimate` give the same forecast; an MHE result and a constrained full
    information estimate have means only, and so does their forecast (covariances None).

    Parameters
    ----------
    model : LinearModel
        The model the result was computed with.
    result : KalmanResult, SmootherResult, BatchResult or MHEResult
        A run over a record of N samples, possibly a batch of series.
    steps : int
        Number of samples to forecast, at least 1.
    u : (steps, m) or (..., steps, m) array_like, optional
        Inputs of samples ``N .. N+steps-1``, shared or per series; required when the model's
        B or D is nonzero.
    level : float
        Default coverage of :meth:`Forecast.interval`.

    Returns
    -------
    Forecast
        Row j is sample ``N + j``.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> model = xhat.tank()
    >>> r = xhat.kalman_filter(model, np.full(50, 2.0), np.ones(50), x0=10.0, P0=0.2)
    >>> f = xhat.forecast(model, r, 200, np.ones(200))
    >>> round(float(f.means[-1, 0]), 3)  # towards the equilibrium b u / (1 - a) = 20
    20.0
    >>> lo, hi = f.interval(0.95)
    >>> lo.shape
    (200, 1)
    """
    check_model(model)
    refuse_time_varying(model, "forecast (past the model's steps)")
    steps = as_positive_int(steps, "steps")
    level = as_probability(level)
    x, P = _start(result, model.n)
    batch = x.shape[:-1]
    n, p, m = model.n, model.p, model.m
    per_series = 1 if P is None else int(np.prod(P.shape[:-2], dtype=int))
    series = int(np.prod(batch, dtype=int))
    _memory.require(8.0 * steps * (series * (n + p) + per_series * (n * n + p * p)), "steps",
                    f"a forecast of {steps} steps of {series} series", "ask for fewer steps")
    u = as_inputs(u, m, steps, required=model.inputs_required)
    if u.ndim > 2 and u.shape[:-2] != batch:
        raise ShapeError(f"Incompatible dimensions of u: expected ({steps}, {m}) or "
                         f"{(*batch, steps, m)} to match the result's series, but found "
                         f"{u.shape}")
    A, B, C, D, Q, R = model.A, model.B, model.C, model.D, model.Qx, model.Ry
    with np.errstate(over="ignore", invalid="ignore"):
        means = np.empty((*batch, steps, n))
        for j in range(steps):
            means[..., j, :] = x
            x = x @ A.T + u[..., j, :] @ B.T
        outputs = means @ C.T + u @ D.T
        if P is not None:
            covariances = np.empty((*P.shape[:-2], steps, n, n))
            for j in range(steps):
                covariances[..., j, :, :] = P
                P = A @ P @ A.T + Q
                P = 0.5 * (P + np.swapaxes(P, -1, -2))
            output_covariances = C @ covariances @ C.T + R
    checks = [("forecast mean", means, -2), ("forecast output", outputs, -2)]
    if P is not None:
        checks += [("forecast covariance", covariances, -3),
                   ("forecast output covariance", output_covariances, -3)]
    for what, arr, axis in checks:
        if not all_finite(arr):
            bad = np.moveaxis(~np.isfinite(arr), axis, 0).reshape(steps, -1).any(axis=1)
            raise NumericalError(f"the {what} overflowed at step {int(np.argmax(bad))}: an "
                                 "unstable mode grows beyond floating point over so many "
                                 "steps (ask for fewer steps, or rescale the units)")
    if P is None:
        return Forecast(means, None, outputs, None, level)
    if covariances.shape[:-3] != batch:  # one covariance shared by every series
        covariances = np.broadcast_to(covariances, (*batch, *covariances.shape[-3:]))
        output_covariances = np.broadcast_to(output_covariances,
                                             (*batch, *output_covariances.shape[-3:]))
    return Forecast(means, covariances, outputs, output_covariances, level)


def _start(result: Any, n: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The last prediction ``x(N|N-1)`` (..., n) and its covariance (..., n, n) or None; a
    covariance shared by every series (a broadcast view) comes back once, (n, n)."""
    if isinstance(result, KalmanResult):
        means, cov = result.predicted_means, result.predicted_covariances
    elif isinstance(result, SmootherResult):
        means, cov = result.means, result.covariances
    elif isinstance(result, BatchResult):  # covariances None when constrained
        means, cov = result.means, result.covariances
    elif isinstance(result, MHEResult):
        means, cov = result.means, None
    else:
        raise ShapeError("result: expected a KalmanResult (kalman_filter), a SmootherResult "
                         "(rts_smoother), a BatchResult (batch_estimate) or an MHEResult "
                         f"(MovingHorizonEstimator.run), got {type(result).__name__}")
    means = np.asarray(means)
    if means.ndim < 2 or means.shape[-1] != n:
        raise ShapeError(f"result: its means have shape {means.shape}, not (..., N+1, {n}) for "
                         f"a model with {n} state(s): was it computed with this model?")
    x = means[..., -1, :].copy()
    if cov is None:
        return x, None
    cov = np.asarray(cov)[..., -1, :, :]
    lead = cov.ndim - 2
    if lead and all(s == 0 for s in cov.strides[:lead]):
        cov = cov[(0,) * lead]
    return x, cov.copy()
