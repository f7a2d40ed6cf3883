"""The Rauch-Tung-Striebel smoother: the estimate of every state from the whole record."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _display, _generalized, _kernels, _large_kernels, _memory, parallel, per_series
from ._validate import DEFINITE_RTOL, as_batch, held_inputs
from .frames import take_data, with_labels
from .kalman import (
    LARGE,
    KalmanResult,
    LostDigits,
    check_estimates,
    confidence_bounds,
    kalman_filter,
)
from .model import LinearModel

__all__ = ["SmootherResult", "rts_smoother"]


@dataclass(frozen=True, eq=False, repr=False)
class SmootherResult:
    """Smoothed estimates ``x(k|N-1)`` for ``k = 0..N`` (the last is the filter's prediction).

    Row k is sample k, counted from 0 (MATLAB's row k+1): ``means[k]`` is the estimate of
    ``x[k]`` from the whole record ``y[0] .. y[N-1]``; row N, past the record, is the filter's
    prediction ``x(N|N-1)``.

    Attributes
    ----------
    means : (N+1, n) array
        ``x(k|N-1)``.
    covariances : (N+1, n, n) array
        ``P(k|N-1)``.
    filter : KalmanResult
        The forward pass the smoother ran on.
    """

    means: np.ndarray
    covariances: np.ndarray
    filter: KalmanResult
    labels: Any = field(default=None, repr=False)  # how the data were labelled (to_pandas)

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def interval(self, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        """Two-sided bounds ``means -+ z sqrt(diag(covariances))``, each (N+1, n).

        Parameters
        ----------
        level : float in (0, 1), optional
            Coverage of the bounds (0.95 by default); ``z`` is the standard normal quantile
            of ``(1 + level) / 2``.

        Returns
        -------
        lower, upper : (N+1, n) array
            The bounds of every smoothed state.

        Examples
        --------
        >>> import numpy as np, xhat
        >>> s = xhat.rts_smoother(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> [a.shape for a in s.interval(0.95)]
        [(6, 1), (6, 1)]
        """
        return confidence_bounds(self.means, self.covariances, level)

    def to_pandas(self, *, which: str | None = None, index: Any = None,
                  names: list[str] | tuple[str, ...] | None = None,
                  level: float | None = None) -> Any:
        """The estimates as a pandas DataFrame indexed like the data: see
        :func:`xhat.to_pandas` (N+1 rows).

        Parameters
        ----------
        which : {"smoothed"}, optional
            The one estimate a smoother has (the default); another is an error.
        index : pandas Index, Series or DataFrame, optional
            The time index of the data (extended by one period for the last row); by default
            the index of the data the result was estimated from, when that was a pandas object.
        names : sequence of n str, optional
            Column names of the states; by default the model's ``state_names``.
        level : float in (0, 1), optional
            Adds the columns ``<name>_lower`` and ``<name>_upper``, two-sided bounds of that
            coverage.

        Returns
        -------
        pandas.DataFrame
            One row per time, one column per state (and per bound with ``level``).

        Examples
        --------
        >>> import numpy as np, xhat
        >>> s = xhat.rts_smoother(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> s.to_pandas(names=["h"]).columns.tolist()
        ['h']
        """
        from .frames import to_pandas

        return to_pandas(self, which=which, index=index, names=names, level=level)


def rts_smoother(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any = None, P0: Any,
    inputs: str = "complete",
    series: str | None = None, gate: float | None = None, gate_by: str = "sample",
) -> SmootherResult:
    """Smooth a record with the Rauch-Tung-Striebel recursion.

    Control inputs, the feed-through D and the noise cross-covariance S are all honored (the
    smoother of filterpy drops ``B u``), and NaN in ``y`` is a missing measurement.

    Parameters
    ----------
    model : LinearModel or sequence of LinearModel
        A sequence of S models of equal dimensions is one model per series, for ``y`` of
        shape (S, N, p): the same as S separate calls (:mod:`xhat.per_series`).
    y : (..., N, p) array_like
        Leading dimensions are independent series.
    u : (N, m) or (..., N, m) array_like, optional
    x0 : (n,) or (..., n) array_like
        Prior mean of ``x[0]``.
    P0 : (n, n) array_like or str
        Prior covariance of ``x[0]``.
        Or ``"diffuse"`` (exact diffuse initialization; x0 may be omitted), ``"stationary"``
        (the Lyapunov solution of a stable model) or :class:`xhat.priors.Diffuse`.
    inputs : {"complete", "hold"}
        Missing inputs: an error, or the last value held; as in :func:`xhat.kalman_filter`.
    series : {"rows", "columns"}, optional
        The axis of a pandas ``y`` that holds the series; as in :func:`xhat.kalman_filter`.
    gate : float, optional
        An outlier gate in the forward filter (:mod:`xhat.gating`): a measurement it rejects
        is missing for the smoother too; ``result.filter.rejected`` says which.
    gate_by : {"sample", "component"}
        As in :func:`xhat.kalman_filter`.

    Returns
    -------
    SmootherResult

    Examples
    --------
    >>> import numpy as np, xhat
    >>> m = xhat.tank()
    >>> data = xhat.simulate(m, np.ones(50), 10.0, seed=1)
    >>> s = xhat.rts_smoother(m, data.y, data.u, x0=10.0, P0=0.2)
    >>> s.means.shape, bool(s.covariances[10, 0, 0] < 0.4602)
    ((51, 1), True)
    """
    from . import _dask  # imports no Dask: a Dask array does (see _dask.is_dask)
    if _dask.is_dask(y, u, x0):
        return _dask.run(rts_smoother, model, y, u, x0=x0, P0=P0, inputs=inputs,
                         series=series, gate=gate, gate_by=gate_by)
    if per_series.is_sequence_of_models(model):
        return per_series.run(rts_smoother, model, y, u, x0=x0, P0=P0, series=series,
                              inputs=inputs, gate=gate, gate_by=gate_by)
    y, u, labels = take_data(model, y, u, series)
    u = held_inputs(u, inputs, model.m)
    from . import priors  # P0="diffuse", "stationary" or priors.Diffuse

    x0, P0, diffuse = priors.resolve_prior(model, x0, P0, y, u)
    if diffuse is not None and gate is not None:
        from .gating import diffuse_refused

        raise diffuse_refused()
    if diffuse is not None:
        return with_labels(priors.rts_smoother(model, y, u, x0, diffuse), labels)
    if gate is not None or gate_by != "sample":  # the data decide what is used (xhat.gating)
        from . import gating

        return with_labels(gating.gated_smoother(model, y, u, x0, P0, gate, gate_by), labels)
    if model.time_varying:  # no steady state: every step's own matrices (xhat.varying)
        from . import varying

        return with_labels(varying.rts_smoother(model, y, u, x0, P0), labels)
    return with_labels(_smoothed(model, y, u, x0, P0), labels)


def _smoothed(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any) -> SmootherResult:
    N = as_batch(model, y, u)[0].shape[1]
    _memory.require(16.0 * (N + 1) * model.n**2, "y",
                    f"the smoother's gains and covariances of {N} samples", "split the record")
    try:
        filt = kalman_filter(model, y, u, x0=x0, P0=P0)
    except LostDigits as err:
        # (the backward pass over the square-root filter's covariances is no remedy: on a
        # prior of 1e8 with a sensor of 1e-10 it came out 4 % off, where the normal equations
        # are exact)
        raise LostDigits(f"{err}; rts_smoother has no square-root form: xhat.batch_estimate "
                         "gives the smoothed means and covariances from the normal "
                         "equations") from None
    return smooth_filtered(model, filt, _gains)


def smooth_filtered(model: LinearModel, filt: KalmanResult, gains: Any) -> SmootherResult:
    """The RTS pass over a filter's result (a batch too), with ``gains(model, innovations,
    Pp, Pf) -> (J, Ps)`` of one series: once for series that share their covariances, once
    per series otherwise. The time-varying smoother uses it with its own gains."""
    batch = filt.filtered_means.shape[:-2]
    N, n = filt.filtered_means.shape[-2:]
    flat = int(np.prod(batch, dtype=int))

    def series(arr: np.ndarray) -> np.ndarray:
        return arr.reshape(flat, *arr.shape[len(batch):])

    xp, xf = series(filt.predicted_means), series(filt.filtered_means)
    xs = np.empty((flat, N + 1, n))
    # a measurement the gate rejected is missing for the smoother: the gains read the gaps
    innovations = filt.innovations if filt.rejected is None else \
        np.where(filt.rejected, np.nan, filt.innovations)
    Pp, Pf = filt.predicted_covariances, filt.filtered_covariances
    shared = not batch or Pp.strides[0] == 0  # one covariance sequence for every series
    if shared:
        # the gains need no data: once for the batch, then every series in one pass
        first = (0,) * len(batch)
        J, Ps = gains(model, series(innovations)[0], Pp[first], Pf[first])
        parallel.run_blocks(lambda b: _kernels.rts_means(J, xp[b], xf[b], xs[b]),
                            parallel.blocks(flat, N))
        Ps_out = Ps if not batch else np.broadcast_to(Ps, (*batch, *Ps.shape))
    else:  # series with different gaps have different covariances
        Ps_all = np.empty((flat, N + 1, n, n))
        for i in range(flat):
            J, Ps_all[i] = gains(model, series(innovations)[i], series(Pp)[i],
                                 series(Pf)[i])
            _kernels.rts_means(J, xp[i:i + 1], xf[i:i + 1], xs[i:i + 1])
        Ps_out = Ps_all.reshape(*batch, N + 1, n, n)
    check_estimates(xs)
    return SmootherResult(xs.reshape(*batch, N + 1, n), Ps_out, filt)


def _gains(model: LinearModel, innovations: np.ndarray, Pp: np.ndarray, Pf: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """The smoother gains J (N, n, n) and smoothed covariances (N+1, n, n) of one series."""
    N, n = Pf.shape[0], model.n
    J = np.empty((N, n, n))
    Ps = np.empty((N + 1, n, n))
    mask = np.where(np.isnan(innovations), np.nan, 0.0)  # only the gaps matter
    kernel = _large_kernels.rts_covariances if n >= LARGE else _kernels.rts_covariances
    failed = kernel(model.A, model.C, model.Ry, model.Sxy, mask, np.ascontiguousarray(Pp),
                    np.ascontiguousarray(Pf), J, Ps, DEFINITE_RTOL)
    if failed >= 0:  # a singular P(k+1|k): the gain through a generalized inverse
        _generalized.gains(model, np.isnan(innovations), np.ascontiguousarray(Pp),
                           np.ascontiguousarray(Pf), J, Ps, failed)
    return J, Ps
