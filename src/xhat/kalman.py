"""The recursive Kalman filter (lab section 4) and its confidence intervals."""

from __future__ import annotations

from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import numpy as np

from . import _display, _filter_kernels, _kernels, _large_kernels, _memory, parallel, per_series
from ._validate import (
    all_finite,
    as_batch,
    as_batch_state,
    as_choice,
    as_covariance,
    as_estimate_kind,
    as_probability,
    held_inputs,
)
from .exceptions import NumericalError, ShapeError
from .frames import take_data, with_labels
from .model import LinearModel

__all__ = ["KalmanResult", "kalman_filter"]


@dataclass(frozen=True, eq=False, repr=False)
class KalmanResult:
    """What a Kalman filter run returns. Time-major; ``N`` samples, ``n`` states, ``p`` outputs.

    Row k is sample k, counted from 0 (MATLAB's row k+1): ``y[k]`` is the k-th row of the
    record, row k of ``predicted_means`` is ``x(k|k-1)`` (the estimate of ``x[k]`` from
    ``y[0] .. y[k-1]``) and row k of ``filtered_means`` is ``x(k|k)`` (from ``y[0] .. y[k]``).
    "predicted" and "filtered" are the library's words for the two; MATLAB's ``kalman`` calls
    them "delayed" and "current", accepted as aliases wherever a ``which`` or ``form`` is asked.

    Covariance, gain and innovation fields are None when the filter ran with
    ``store="means"``. With a gate each series has its own covariances, its gains are zero
    for the rejected measurements, and ``innovations`` keeps a rejected measurement's
    innovation (what the gate refused).

    Attributes
    ----------
    predicted_means : (N+1, n) array
        ``x(k|k-1)``, the predictions (MATLAB's "delayed"); row 0 is the prior mean ``x0``, row N
        the prediction of the sample after the record.
    predicted_covariances : (N+1, n, n) array
        ``P(k|k-1)``; row 0 is ``P0``.
    filtered_means : (N, n) array
        ``x(k|k)``, the filtered estimates (MATLAB's "current").
    filtered_covariances : (N, n, n) array
        ``P(k|k)``.
    gains : (N, n, p) array
        Predictor gain ``L[k]``; columns of missing measurements are zero.
    innovations : (N, p) array
        ``y[k] - C x(k|k-1) - D u[k]``; NaN where ``y`` is missing.
    innovation_covariances : (N, p, p) array
        ``C P[k] C' + R``.
    log_likelihood : float or array
        Log density of the observed measurements under the model (one per series in a
        batch).

    rejected : (..., N, p) bool array or None
        With a gate (``gate=level``): the measurements the gate rejected, which the filter
        then treated as missing (False where accepted or missing; see :mod:`xhat.gating`).
        None without a gate.
    """

    predicted_means: np.ndarray
    predicted_covariances: np.ndarray | None
    filtered_means: np.ndarray
    filtered_covariances: np.ndarray | None
    gains: np.ndarray | None
    innovations: np.ndarray | None
    innovation_covariances: np.ndarray | None
    log_likelihood: float | np.ndarray
    labels: Any = field(default=None, repr=False)  # how the data were labelled (to_pandas)
    rejected: np.ndarray | None = None

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def summary(self, truth: Any = None, *, level: float = 0.95, which: str = "predicted",
                confidence: float = 0.95) -> Any:
        """How well the run did: RMSE, coverage and NEES against a truth when given, NIS and
        whiteness per sensor, each with its verdict (:func:`xhat.diagnostics.summary`).

        Parameters
        ----------
        truth : Trajectory or (..., N+1, n) array_like, optional
            The true states; without them only the innovations are tested.
        level : float
            Nominal coverage of the intervals tested.
        which : {"predicted", "filtered", "delayed", "current"}
            The estimate judged against the truth.
        confidence : float
            Of every test's acceptance bounds.

        Returns
        -------
        xhat.diagnostics.FilterSummary

        Examples
        --------
        >>> import numpy as np, xhat
        >>> data = xhat.simulate(xhat.tank(), np.ones(200), 10.0, seed=2)
        >>> r = xhat.kalman_filter(xhat.tank(), data.y, data.u, x0=10.0, P0=0.2)
        >>> s = r.summary(data)
        >>> s.samples, s.nis.name, len(s.verdicts) > 0
        (200, 'NIS', True)
        """
        from .diagnostics import summary

        return summary(self, truth, level=level, which=which, confidence=confidence)

    def interval(
        self, level: float = 0.95, which: str = "predicted"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Two-sided confidence bounds per state component, ``mean -+ z sqrt(diag(P))``.

        Parameters
        ----------
        level : float
            Coverage probability; ``z`` is the standard normal quantile of ``(1 + level) / 2``
            (1.96 for 0.95).
        which : {"predicted", "filtered", "delayed", "current"}
            ``x(k|k-1)`` (predicted, MATLAB's "delayed") or ``x(k|k)`` (filtered, MATLAB's
            "current"); the MATLAB words are aliases of the library's.

        Returns
        -------
        lower, upper : (N+1, n) arrays for "predicted", (N, n) for "filtered"

        Examples
        --------
        >>> import numpy as np, xhat
        >>> r = xhat.kalman_filter(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> lo, hi = r.interval(0.95)
        >>> lo.shape
        (6, 1)
        """
        return confidence_bounds(*self._moments(which), level)

    def to_pandas(self, *, which: str | None = None, index: Any = None,
                  names: list[str] | tuple[str, ...] | None = None,
                  level: float | None = None) -> Any:
        """The estimates as a pandas DataFrame indexed like the data: see
        :func:`xhat.to_pandas` (which is "predicted", N+1 rows, or "filtered", N rows).

        Parameters
        ----------
        which : {"predicted", "filtered"}, optional
            The predictions ``x(k|k-1)`` (N+1 rows, the default) or the filtered estimates
            ``x(k|k)`` (N rows); "delayed" and "current" are aliases.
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
        >>> r = xhat.kalman_filter(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> r.to_pandas(which="filtered", level=0.9).shape
        (5, 3)
        """
        from .frames import to_pandas

        return to_pandas(self, which=which, index=index, names=names, level=level)

    def _moments(self, which: str) -> tuple[np.ndarray, np.ndarray]:
        which = as_estimate_kind(which, "which")
        means, cov = ((self.predicted_means, self.predicted_covariances) if which == "predicted"
                      else (self.filtered_means, self.filtered_covariances))
        if cov is None:
            raise ShapeError("which: the covariances were not kept (the filter ran with "
                             "store='means'); run it with store='all' for intervals")
        return means, cov


def confidence_bounds(
    means: np.ndarray, covariances: np.ndarray, level: float
) -> tuple[np.ndarray, np.ndarray]:
    """``means -+ z sqrt(diag(covariances))`` with the normal quantile for ``level``."""
    # from the tail, 1 - level, which stays exact (and positive) for a level next to 1
    z = -NormalDist().inv_cdf(0.5 * (1.0 - as_probability(level)))
    means, covariances = np.asarray(means), np.asarray(covariances)
    if covariances.shape[-2:] != (means.shape[-1],) * 2 or covariances.shape[:-1] != means.shape:
        raise ShapeError(f"covariances: expected the shape {(*means.shape, means.shape[-1])} of "
                         f"the means {means.shape}, got {covariances.shape}")
    sd = np.sqrt(np.clip(np.diagonal(covariances, axis1=-2, axis2=-1), 0.0, None))
    return means - z * sd, means + z * sd


def psd_factor(M: np.ndarray) -> np.ndarray:
    """A square ``F`` with ``F F' = M`` for a symmetric positive semi-definite M (eigh-based,
    so a singular M is fine).

    The eigen-decomposition is taken of the correlation matrix ``D^-1 M D^-1`` and scaled back,
    ``F = D V sqrt(w)``: an eigensolver resolves small eigenvalues only to eps times the largest,
    so a covariance in badly scaled units (variances 1e-12 and 1e6) would otherwise lose its
    small directions, and the factor of ``T M T`` is then exactly ``T`` times that of ``M``.
    """
    d = np.sqrt(np.clip(np.diag(M), 0.0, None))
    live = d > 0
    F = np.zeros_like(M)
    if live.any():
        dl = d[live]
        w, V = np.linalg.eigh(M[np.ix_(live, live)] / dl[:, None] / dl[None, :])
        F[np.ix_(live, np.flatnonzero(live))] = dl[:, None] * V * np.sqrt(np.clip(w, 0.0, None))
    return np.ascontiguousarray(F)


def kalman_filter(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any = None, P0: Any,
    method: str = "standard",
    store: str = "all", inputs: str = "complete", series: str | None = None,
    gate: float | None = None, gate_by: str = "sample",
) -> KalmanResult:
    """Run the time-varying Kalman filter over a record (lab section 4).

    The predictor ("delayed") recursion is

        L[k]      = (A P[k] C' + S) (C P[k] C' + R)^-1
        xhat[k+1] = A xhat[k] + B u[k] + L[k] (y[k] - C xhat[k] - D u[k])

    with the covariance updated in Joseph form, which keeps it symmetric positive semi-definite
    under round-off. NaN in ``y`` marks a missing measurement: only the observed components of
    that sample are used.

    The covariance recursion does not depend on the data, so it runs once, only until it has
    converged (to a few ulps; later steps reuse the converged gains, which changes nothing
    beyond round-off), and is shared by every series of a batch. The mean recursion of all
    series then runs in one compiled loop.

    Parameters
    ----------
    model : LinearModel or sequence of LinearModel
        A sequence of S models of equal dimensions is one model per series, for ``y`` of
        shape (S, N, p): the same as S separate calls (:mod:`xhat.per_series`).
    y : (..., N, p) array_like
        Measurements; a 1-D array for a single-output model. Leading dimensions are independent
        series of the same model (a batch).
    u : (N, m) or (..., N, m) array_like, optional
        Inputs, shared by every series or one per series; required when the model's B or D is
        nonzero.
    x0 : (n,) or (..., n) array_like
        Prior mean of ``x[0]``, shared or per series.
    P0 : (n, n) array_like or str
        Prior covariance of ``x[0]``, positive semi-definite.
        Or ``"diffuse"`` (exact diffuse initialization; x0 may be omitted), ``"stationary"``
        (the Lyapunov solution of a stable model) or :class:`xhat.priors.Diffuse`.
    method : {"standard", "square_root"}
        "standard" updates the covariance in Joseph form. "square_root" propagates a factor
        ``P^1/2`` by QR (the array algorithm), so the covariance is never formed by subtraction
        and stays positive semi-definite even where round-off defeats the Joseph form (huge
        prior with an almost noise-free sensor, nearly unobservable modes, Q = 0); it costs
        more and does not use convergence.
    store : {"all", "means"}
        "means" keeps only ``predicted_means``, ``filtered_means`` and ``log_likelihood`` (the
        other fields are None), so a record of 10^8 samples fits in memory.
    inputs : {"complete", "hold"}
        What a missing (NaN) input means: an error ("complete"), or the last value given before
        it, held as a zero-order hold would ("hold").
    series : {"rows", "columns"}, optional
        Which axis of a pandas ``y`` holds the series of a batch: "columns" for a DataFrame
        whose columns are the series (two column levels: series, output), "rows" for a
        MultiIndex ``(series, time)`` on the rows (read as a batch without it too). Never
        guessed from the shape; the result's ``to_pandas`` labels the series as given.
    gate : float, optional
        A level in (0, 1), say 0.999: a measurement whose innovation is beyond the chi-square
        quantile of ``level`` is treated as missing and reported in ``result.rejected``
        (:mod:`xhat.gating`). None (the default): no gate, and nothing changes.
    gate_by : {"sample", "component"}
        What the gate tests: each sample's normalized innovation squared over its observed
        components against ``chi2.ppf(level, #observed)``, or each component's
        ``e_r^2 / S_rr`` against ``chi2.ppf(level, 1)``.

    Returns
    -------
    KalmanResult
        With a batch, means are ``(..., N+1, n)``, ``log_likelihood`` is an array of the batch
        shape, and covariances shared by the series are read-only broadcast views.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> model = xhat.tank()
    >>> r = xhat.kalman_filter(model, np.full(100, 2.0), np.ones(100), x0=10.0, P0=0.2)
    >>> round(float(r.gains[0, 0, 0]), 4), round(float(r.predicted_covariances[1, 0, 0]), 4)
    (0.1774, 0.2605)
    """
    from . import _dask  # imports no Dask: a Dask array does (see _dask.is_dask)
    if _dask.is_dask(y, u, x0):
        return _dask.run(kalman_filter, model, y, u, x0=x0, P0=P0, method=method,
                         store=store, inputs=inputs, series=series, gate=gate,
                         gate_by=gate_by)
    if per_series.is_sequence_of_models(model):
        return per_series.run(kalman_filter, model, y, u, x0=x0, P0=P0, series=series,
                              method=method, store=store, inputs=inputs, gate=gate,
                              gate_by=gate_by)
    y, u, labels = take_data(model, y, u, series)
    u = held_inputs(u, inputs, model.m)
    from . import priors  # P0="diffuse", "stationary" or priors.Diffuse

    x0, P0, diffuse = priors.resolve_prior(model, x0, P0, y, u)
    if diffuse is not None and gate is not None:
        from .gating import diffuse_refused

        raise diffuse_refused()
    if diffuse is not None:
        return with_labels(priors.kalman_filter(model, y, u, x0, diffuse, method, store), labels)
    if gate is not None or gate_by != "sample":  # the data decide what is used (xhat.gating)
        from . import gating

        checked = gating.as_gate(gate, gate_by, model.p)
        if checked is not None:
            return with_labels(gating.gated_filter(model, y, u, x0, P0, checked, method,
                                                   store), labels)
    if model.time_varying:  # no steady state: every step's own matrices (xhat.varying)
        from . import varying

        return with_labels(varying.kalman_filter(model, y, u, x0, P0, method, store), labels)
    return with_labels(_kalman_filter(model, y, u, x0, P0, method, store), labels)


def _kalman_filter(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any, method: str,
                   store: str) -> KalmanResult:
    y3, u3, batch = as_batch(model, y, u)
    n = model.n
    x03 = as_batch_state(x0, "x0", n, batch)
    P0 = as_covariance(P0, "P0", n)
    method = as_choice(method, "method", ("standard", "square_root"))
    store = as_choice(store, "store", ("all", "means"))
    nser, N, p = y3.shape
    missing = not all_finite(y3)  # infinities were refused: NaN marks a gap
    _require_memory(n, p, nser, N, store, shared=not missing or nser == 1)
    if method == "standard" and not (missing and nser > 1):
        observed = ~np.isnan(y3[0]) if missing else np.ones((0, p), dtype=bool)
        return _standard_run(model, P0, observed, y3, u3, x03, store, batch)
    # Series with different gaps have different covariances: one run each.
    def one(i: int) -> KalmanResult:
        yi, ui, xi = y3[i:i + 1], u3[i:i + 1] if len(u3) > 1 else u3, x03[min(i, len(x03) - 1)]
        if method == "standard":
            return _standard_run(model, P0, ~np.isnan(yi[0]), yi, ui, xi[None], store, ())
        return _square_root_run(model, yi[0], ui[0], xi, P0, store)

    def block(b: slice) -> list[KalmanResult]:
        return [one(i) for i in range(b.start, b.stop)]

    parts = parallel.run_blocks(block, parallel.blocks(nser, N * max(1, n * n // 4)))
    return _stack([r for part in parts for r in part], batch)


# Covariance buffers of a record whose covariance does not converge are filled this many bytes at
# a time when only the means are kept, so that memory stays bounded by the outputs.
PIECE_BYTES = 1 << 26


def _piece(n: int, p: int) -> int:
    return max(64, PIECE_BYTES // (8 * (2 * n * n + 2 * n * p + 2 * p * p + 2 * n + p + 1)))


def _require_memory(n: int, p: int, nser: int, N: int, store: str, *, shared: bool) -> None:
    """Refuse up front a run whose outputs (and, with store='all', covariances) cannot fit."""
    means = 8.0 * nser * (2 * N + 1) * n
    if store == "means":
        _memory.require(means, "y", f"the estimates of {nser} series x {N} samples",
                        "split the record or the batch")
        return
    per_step = 8.0 * (2 * n * n + n * p + p * p) * (1 if shared else nser)
    _memory.require(means + 8.0 * nser * N * p + per_step * (N + 1), "store",
                    f"keeping every covariance of {nser} series x {N} samples (store='all')",
                    "use store='means' for long records")


def _standard_run(model: LinearModel, P0: np.ndarray, observed: np.ndarray, y3: np.ndarray,
                  u3: np.ndarray, x03: np.ndarray, store: str, batch: tuple[int, ...]
                  ) -> KalmanResult:
    """Series sharing one observation pattern: one covariance recursion, one means pass (or,
    when only the means are kept and the covariance does not converge early, both in pieces)."""
    N = y3.shape[1]
    piece = _piece(model.n, model.p)
    if store == "all" or N <= piece:
        cov = covariance_sequence(model, P0, observed, N)
        return _assemble(_means(model, cov, y3, u3, x03, store), cov, batch, N, store)
    nser, n = y3.shape[0], model.n
    xp = np.empty((nser, N + 1, n))
    xf = np.empty((nser, N, n))
    loglik = np.zeros(nser)
    P, x, start, steady = P0, x03, 0, None
    while start < N:
        stop = min(N, start + piece)
        if steady is None:
            obs = observed[start:stop] if observed.size else observed
            cov = covariance_sequence(model, P, obs, stop - start, first=start)
            if cov.K < stop - start and not (observed.size and not observed[stop:].all()):
                # converged, and nothing is missing later: the last gains hold to the end
                steady = _Covariances(1, cov.Pp[[-1, -1]], *(getattr(cov, f)[-1:] for f in
                                                             ("Pf", "G", "M", "Re", "W",
                                                              "logdet")))
        else:
            cov = steady
        # the means in pieces too, so that no temporary is longer than a piece; one series
        # writes straight into the outputs (its slices are contiguous)
        into = (xp[:, start:stop + 1], xf[:, start:stop]) if nser == 1 else (None, None)
        part = _means(model, cov, np.ascontiguousarray(y3[:, start:stop]),
                      np.ascontiguousarray(u3[:, start:stop]), x, "means", *into,
                      first=start)
        if nser > 1:
            xp[:, start:stop + 1] = part["xp"]
            xf[:, start:stop] = part["xf"]
        loglik += part["loglik"]
        P, x, start = cov.Pp[-1], np.ascontiguousarray(part["xp"][:, -1]), stop
    means = dict(xp=xp, xf=xf, innov=np.empty((nser, 0, model.p)), loglik=loglik)
    return _assemble(means, cov, batch, N, store)


@dataclass(frozen=True, eq=False)
class _Covariances:
    """The covariance recursion up to convergence: step ``k >= K`` equals step ``K - 1``."""

    K: int
    Pp: np.ndarray  # (K+1, n, n)
    Pf: np.ndarray  # (K, n, n)
    G: np.ndarray  # (K, n, p)
    M: np.ndarray  # (K, n, p)
    Re: np.ndarray  # (K, p, p)
    W: np.ndarray  # (K, p, p)
    logdet: np.ndarray  # (K,)


def covariance_sequence(model: LinearModel, P0: np.ndarray, observed: np.ndarray,
                        N: int, *, first: int = 0) -> _Covariances:
    """Run the data-independent covariance recursion once, as far as it has to go.

    ``first`` is the record's sample number of step 0 (a piece of a longer record, or one
    sample of a stream), so that an error names the sample the user knows."""
    n, p = model.n, model.p
    last = int(np.flatnonzero(~observed.all(axis=1))[-1]) if observed.size and not \
        observed.all() else -1
    cap = N if observed.size else min(N, 512)
    while True:
        Pp = np.empty((cap + 1, n, n))
        Pf = np.empty((cap, n, n))
        G = np.empty((cap, n, p))
        M = np.empty((cap, n, p))
        Re = np.empty((cap, p, p))
        W = np.empty((cap, p, p))
        logdet = np.empty(cap)
        kernel = _large_kernels.covariance_pass if n >= LARGE else _filter_kernels.covariance_pass
        K, failed = kernel(model.A, model.C, model.Qx, model.Ry, model.Sxy, P0, observed, last,
                           N, Pp, Pf, G, M, Re, W, logdet)
        if failed >= 0:
            check_finite(Pp[1:failed + 1], "the predicted covariance P", _UNSEEN, first=first)
            raise LostDigits(f"innovation covariance C P C' + R at sample {first + failed} "
                             "is not positive definite; try method='square_root'")
        if failed <= -2:
            raise LostDigits(
                f"the covariance recursion lost definiteness at sample {first - 2 - failed}: a "
                "variance came out negative or below the round-off of the terms it is made of "
                "(a prior far larger than the noise, or an almost noise-free sensor); use "
                "method='square_root', which propagates a factor of P and cannot")
        if K > 0:  # (Pp[j] comes from step j - 1: the step that overflowed is named)
            check_finite(Pp[1:K + 1], "the predicted covariance P", _UNSEEN, first=first)
            return _Covariances(K, Pp[:K + 1], Pf[:K], G[:K], M[:K], Re[:K], W[:K], logdet[:K])
        cap = min(N, 8 * cap)


class LostDigits(NumericalError):
    """The standard covariance recursion ran out of digits: the square-root form is the remedy
    (the smoother and the fits, which have no ``method``, take it themselves)."""


# From this many states on, the covariance recursion runs through BLAS (``_large_kernels``).
# Below it the small kernel's loops keep the Joseph forms, which hold where the standard form
# runs out of digits (an almost exact sensor), at a few microseconds a step at most; the BLAS
# pass is the faster from 4 states (with 20 % gaps: 0.45 against 0.96 us a step at n = 4, 0.77
# against 4.3 at n = 8, measured).
LARGE = 8

_UNSEEN = ("an unstable mode that the measurements do not see grows without bound; (A, C) "
           "must be detectable over the record")


def check_finite(arr: np.ndarray, what: str, why: str, axis: int = 0, *,
                 first: int = 0) -> None:
    """Raise NumericalError naming ``what`` and the first sample (index along ``axis``, plus
    ``first``) where ``arr`` overflowed: an overflow is an error, never a result."""
    if all_finite(arr):
        return
    sample = int(np.argwhere(~np.isfinite(np.moveaxis(arr, axis, 0)))[0, 0])
    if axis != 0 and arr.shape[axis] > 1:
        sample = max(sample - 1, 0)  # means[k + 1] overflows at sample k
    raise NumericalError(f"{what} overflowed at sample {first + sample}: {why}")


def _means(model: LinearModel, cov: _Covariances, y3: np.ndarray, u3: np.ndarray,
           x03: np.ndarray, store: str, xp: np.ndarray | None = None,
           xf: np.ndarray | None = None, first: int = 0) -> dict[str, np.ndarray]:
    """The mean recursion of every series; into ``xp``, ``xf`` when given (C-contiguous);
    ``first`` is the record's sample number of step 0 (for error messages)."""
    nser, N, p = y3.shape
    n = model.n
    xp = np.empty((nser, N + 1, n)) if xp is None else xp
    xf = np.empty((nser, N, n)) if xf is None else xf
    innov = np.empty((nser, N if store == "all" else 0, p))
    loglik = np.empty(nser)
    scalar = model.n == 1 and model.p == 1 and model.m <= 1
    kernel = _filter_kernels.means_pass_scalar if scalar else _filter_kernels.means_pass

    def block(b: slice) -> None:  # series b of every array (shared u, x0 stay whole)
        kernel(model.A, model.B, model.C, model.D, cov.G, cov.M, cov.W, cov.logdet, cov.K,
               y3[b], u3[b] if len(u3) > 1 else u3, x03[b] if len(x03) > 1 else x03, xp[b],
               xf[b], innov[b], loglik[b], True)

    parallel.run_blocks(block, parallel.blocks(nser, N))
    check_estimates(xp, loglik, first=first)
    return dict(xp=xp, xf=xf, innov=innov, loglik=loglik)


_TOO_LARGE = ("the inputs, measurements or prior mean x0 are too large for floating point "
              "with this model (rescale the units), or an unstable mode that the measurements "
              "do not see grows without bound")


def check_estimates(means: np.ndarray, loglik: np.ndarray | None = None,
                    what: str = "log-likelihood", *, first: int = 0) -> None:
    """Refuse means (S, N+1, n) that overflowed, and a log-likelihood (or cost) that did (an
    innovation so large that its square is infinite), naming the first sample.

    A non-finite entry contaminates every later mean of a recursion (every entry of
    ``A x`` has a term ``A_ij x_j``, and ``0 * inf`` is NaN) and, in the full-information
    solve, every earlier one too (the back substitution runs from the last state): the first and
    last rows tell, so the whole record is scanned only to name the sample.
    """
    if not all_finite(means[..., [0, -1], :]):
        check_finite(means, "the state estimate", _TOO_LARGE, axis=-2, first=first)
    if loglik is not None and not all_finite(loglik):
        raise NumericalError(f"the {what} overflowed: {_TOO_LARGE}")


def expand(compact: np.ndarray, total: int) -> np.ndarray:
    """The full sequence of a converged recursion: ``compact``, then its last entry repeated
    (``compact`` itself when it is whole: a recursion that never converged, as with gaps)."""
    if len(compact) == total:
        return compact
    out = np.empty((total, *compact.shape[1:]))
    K = min(len(compact), total)
    out[:K] = compact[:K]
    out[K:] = compact[-1]
    return out


def _assemble(means: dict[str, np.ndarray], cov: _Covariances, batch: tuple[int, ...],
              N: int, store: str, *, views: bool = False) -> KalmanResult:
    """The result; with ``views`` a constant covariance sequence is a read-only broadcast."""

    def shaped(arr: np.ndarray) -> np.ndarray:
        return arr.reshape(*batch, *arr.shape[1:])

    def shared(arr: np.ndarray) -> np.ndarray:
        return arr if not batch else np.broadcast_to(arr, (*batch, *arr.shape))

    def _expand(compact: np.ndarray, total: int) -> np.ndarray:
        if views:
            return np.broadcast_to(compact[-1], (total, *compact.shape[1:]))
        return expand(compact, total)

    loglik = means["loglik"]
    keep = store == "all"
    return KalmanResult(
        predicted_means=shaped(means["xp"]),
        predicted_covariances=shared(_expand(cov.Pp, N + 1)) if keep else None,
        filtered_means=shaped(means["xf"]),
        filtered_covariances=shared(_expand(cov.Pf, N)) if keep else None,
        gains=shared(_expand(cov.G, N)) if keep else None,
        innovations=shaped(means["innov"]) if keep else None,
        innovation_covariances=shared(_expand(cov.Re, N)) if keep else None,
        log_likelihood=float(loglik[0]) if not batch else loglik.reshape(batch),
    )


def _square_root_run(model: LinearModel, y: np.ndarray, u: np.ndarray, x0: np.ndarray,
                     P0: np.ndarray, store: str = "all") -> KalmanResult:
    """One series by the array algorithm; with store='means' in pieces, carrying the factor."""
    n, p = model.n, model.p
    N = y.shape[0]
    noise = psd_factor(np.block([[model.Ry, model.Sxy.T], [model.Sxy, model.Qx]]))
    keep = store == "all"
    piece = N if keep else min(N, _piece(n, p))
    xp = np.empty((N + 1, n))
    xf = np.empty((N, n))
    bufs = [np.empty(s) for s in ((piece + 1, n, n), (piece, n, n), (piece, n, p), (piece, p),
                                  (piece, p, p))]
    factor, x = psd_factor(P0), x0
    loglik, start = 0.0, 0
    while start < N:
        stop = min(N, start + piece)
        L = stop - start
        xpp, xfp = np.empty((L + 1, n)), np.empty((L, n))
        Pp, Pf, gains, innov, innov_cov = (b[:L + 1] if i == 0 else b[:L]
                                           for i, b in enumerate(bufs))
        last_factor = np.empty((n, n))
        part, failed = _kernels.sqrt_kalman_loop(
            model.A, model.B, model.C, model.D, noise, y[start:stop],
            np.ascontiguousarray(u[start:stop]), x, factor, xpp, Pp, xfp, Pf, gains, innov,
            innov_cov, last_factor)
        if failed >= 0:
            check_finite(Pp[1:failed + 1], "the predicted covariance P", _UNSEEN, first=start)
            raise NumericalError(f"innovation covariance at sample {start + failed} is "
                                 "numerically singular even in square-root form")
        check_finite(Pp[1:], "the predicted covariance P", _UNSEEN, first=start)
        xp[start:stop + 1], xf[start:stop] = xpp, xfp
        loglik += part
        x, factor, start = xpp[-1].copy(), last_factor, stop
    check_estimates(xp[None], np.array([loglik]))
    if not keep:
        return KalmanResult(xp, None, xf, None, None, None, None, float(loglik))
    Pp, Pf, gains, innov, innov_cov = bufs
    return KalmanResult(xp, Pp, xf, Pf, gains, innov, innov_cov, float(loglik))


def _stack(runs: list[KalmanResult], batch: tuple[int, ...]) -> KalmanResult:
    if not batch:
        return runs[0]

    def join(name: str) -> np.ndarray | None:
        parts = [getattr(r, name) for r in runs]
        if parts[0] is None:
            return None
        return np.stack(parts).reshape(*batch, *parts[0].shape)

    fields = [f for f in KalmanResult.__dataclass_fields__ if f not in ("log_likelihood",
                                                                          "labels")]
    loglik = np.array([r.log_likelihood for r in runs]).reshape(batch)
    return KalmanResult(**{f: join(f) for f in fields}, log_likelihood=loglik)
