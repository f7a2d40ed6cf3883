"""Is the filter consistent? NEES, NIS, innovation whiteness and interval coverage.

A Kalman filter claims that its errors are zero-mean with the covariances it reports, that its
innovations are white with covariance ``C P C' + R``, and that its intervals cover at their
nominal level. Each function here measures one of these claims and returns the statistic with its
two-sided acceptance bounds at a given ``confidence``: chi-square bounds for NEES and NIS, normal
bounds for the autocorrelation of the innovations, binomial bounds for coverage.

Independence matters. The chi-square and binomial bounds (``method="exact"``) are exact when the
pooled samples are independent: the runs of a Monte Carlo study, or the innovations of one run at
different times (white under the model). The estimation errors of one run are *not* independent
in time (``e[k+1] = (A - L C) e[k] + ...``), so a time-average of NEES or of coverage keeps its
expected value but spreads far wider than chi-square or binomial bounds allow. For those
averages use ``method="replicates"``, which treats axis 0 as independent runs and takes the
bounds from the spread between runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import binom, norm

from . import _display
from ._pooling import (
    _METHODS,
    _axes,
    _counted,
    _diagonal,
    _marginals,
    _pooled,
    _quadratic_test,
    _result,
    _whiten,
    _without_rejected,
)
from ._summary import FilterSummary, _innovations_of, _is_result, estimate_errors, summary
from ._validate import (
    as_choice,
    as_positive_int,
    as_probability,
    as_real_array,
    describe,
)
from .exceptions import DataError, ShapeError

__all__ = ["ConsistencyTest", "FilterSummary", "coverage", "nees", "nis", "summary", "whiteness"]

_PER = ("joint", "sensor")


@dataclass(frozen=True, eq=False, repr=False)
class ConsistencyTest:
    """A consistency statistic with its acceptance bounds.

    Array fields have the shape of the statistic; a scalar statistic has float (or int) fields.
    Entries with no data behind them are NaN and take no part in the decision; a statistic with
    data behind it that is not a number counts as outside and fails the test.

    Attributes
    ----------
    name : str
        ``"NEES"``, ``"NIS"``, ``"whiteness"`` or ``"coverage"``.
    statistic : float or array
        Average NEES or NIS, autocorrelation per lag, or fraction covered.
    lower, upper : float or array
        Two-sided acceptance bounds: under the filter's model each statistic falls outside
        ``[lower, upper]`` with probability at most ``1 - confidence`` (exactly, for NEES and
        NIS with ``method="exact"``).
    expected : float or array
        The statistic's value under the model: the average number of components for NEES and NIS
        (``n`` without missing values), 0 for whiteness, the nominal level for coverage.
    dof : int or array
        Size of the reference distribution: chi-square degrees of freedom (NEES, NIS), number of
        lagged products (whiteness), number of binomial trials (coverage).
    confidence : float
    outside : int
        How many statistics fall outside their bounds.
    allowed : int
        The most statistics that may fall outside while the whole set stays consistent: the
        ``confidence`` quantile of Binomial(number tested, 1 - confidence). Zero for a scalar.
    passed : bool
        ``outside <= allowed``, and no tested statistic is NaN. For a scalar statistic, simply
        whether it is inside its bounds.
        The count is binomial when the statistics are independent (lags of a white sequence,
        independent components); per-time statistics from the same runs are correlated in time,
        which makes the decision somewhat stricter than ``confidence`` says.
    rejected : int
        How many innovation entries (sample components) were left out because an outlier gate
        rejected them (``rejected=`` of :func:`nis` and :func:`whiteness`); 0 otherwise.
    """

    name: str
    statistic: float | np.ndarray
    lower: float | np.ndarray
    upper: float | np.ndarray
    expected: float | np.ndarray
    dof: int | np.ndarray
    confidence: float
    outside: int
    allowed: int
    passed: bool
    rejected: int = 0

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)


def nees(
    errors: Any,
    covariances: Any,
    *,
    axis: int | tuple[int, ...] | None = 0,
    method: str = "exact",
    confidence: float = 0.95,
    which: str = "predicted",
) -> ConsistencyTest:
    """Normalized estimation error squared, averaged over runs and/or time.

    Each sample gives ``e' P^-1 e`` (by a Cholesky solve, never an inverse), distributed
    chi-square with ``n`` degrees of freedom when the filter is consistent. The statistic is the
    average over ``axis``; for ``K`` independent samples ``K * average ~ chi2(K n)``, so the
    bounds are ``chi2.ppf([a/2, 1 - a/2], K n) / K`` with ``a = 1 - confidence``.

    NaN in ``errors`` marks an unknown component: a sample counts with its known components only
    (the sub-vector and the sub-matrix of its covariance, so fewer degrees of freedom), and a
    sample with none is skipped.

    Parameters
    ----------
    errors : (..., n) array_like, or a result
        True minus estimated state, for example ``data.x - result.predicted_means`` (N+1, n), or
        a Monte Carlo stack (runs, N+1, n). With ``n = 1`` the last axis may be left out.
        Or the result itself (:class:`~xhat.KalmanResult`, :class:`~xhat.SmootherResult`, an
        unconstrained :class:`~xhat.BatchResult`), with the true states in place of
        ``covariances``: ``nees(r, truth)`` is ``nees(truth - means, covariances)`` of the
        result's estimates (``which`` of a filter's).
    covariances : (..., n, n) array_like, or the true states
        The filter's error covariances; their leading shape must broadcast to that of
        ``errors`` (one (N+1, n, n) stack serves all runs). Positive definite. With ``n = 1``,
        variances of shape (...) will do. After a result: the true states, a
        :class:`~xhat.Trajectory` or its ``x`` (N+1 rows, or N: the samples of the record).
    axis : int, tuple of int or None
        The leading (sample) axes of ``errors`` to average over; ``None`` averages over all. The
        default 0 gives, for (runs, time, n), one statistic per time averaged over runs, and for
        (time, n), the time-average of one run.
    method : {"exact", "replicates"}
        ``"exact"``: chi-square bounds, exact when the averaged samples are independent (runs;
        not the times of one run, whose errors are correlated, see the module notes).
        ``"replicates"``: axis 0 (which ``axis`` must include) holds independent runs; the
        bounds are ``expected -+ t_{1-a/2} * sd / sqrt(runs)`` from the spread of the per-run
        sums, valid however the samples within a run are correlated. Use it for time-averages.
    confidence : float
        Probability, in (0, 1), that a consistent filter's statistic lands inside the bounds.
    which : {"predicted", "filtered", "delayed", "current"}
        With a Kalman filter's result: its ``x(k|k-1)`` or its ``x(k|k)``. Ignored otherwise.

    Returns
    -------
    ConsistencyTest
        ``statistic`` has the shape of the leading axes of ``errors`` without ``axis``.

    Examples
    --------
    >>> import numpy as np
    >>> from xhat.diagnostics import nees
    >>> e = np.array([[1.0, 0.0], [0.0, 2.0]])          # two samples of a two-state error
    >>> t = nees(e, np.eye(2))                           # NEES 1 and 4: average 2.5, 4 dof
    >>> t.statistic, round(t.lower, 4), round(t.upper, 4), t.dof, t.passed
    (2.5, 0.2422, 5.5716, 4, True)

    A result and the true states:

    >>> import xhat
    >>> data = xhat.simulate(xhat.tank(), np.ones(50), 10.0, seed=1)
    >>> r = xhat.kalman_filter(xhat.tank(), data.y, data.u, x0=10.0, P0=0.2)
    >>> nees(r, data).statistic == nees(data.x - r.predicted_means,
    ...                                 r.predicted_covariances).statistic
    True
    """
    if _is_result(errors):
        errors, covariances = estimate_errors(errors, covariances, which)
    z, _ = _whiten(errors, covariances, "errors", "covariances")
    return _quadratic_test("NEES", z, "errors", axis, method, confidence)


def nis(
    innovations: Any,
    innovation_covariances: Any = None,
    *,
    axis: int | tuple[int, ...] | None = 0,
    method: str = "exact",
    confidence: float = 0.95,
    rejected: Any = None,
    per: str = "joint",
) -> ConsistencyTest:
    """Normalized innovation squared, averaged over runs and/or time.

    Each sample gives ``e' S^-1 e`` with ``S = C P C' + R``; under the model the innovations
    are independent in time as well as between runs, so the chi-square bounds of
    ``method="exact"`` hold for time-averages too. NaN marks a missing measurement component:
    the sample counts with its observed sub-vector and sub-matrix (its chi-square degrees of
    freedom are the number observed), so ``expected`` is the average number of observed
    components; a sample with nothing observed is skipped.

    Parameters
    ----------
    innovations : (..., p) array_like, or a result
        For example ``result.innovations`` (N, p), or a stack (runs, N, p). Or the result
        itself (a :class:`~xhat.KalmanResult`, or a :class:`~xhat.SmootherResult`: its filter's),
        which gives its innovations, their covariances and, when gated, its ``rejected``.
    innovation_covariances : (..., p, p) array_like
        ``result.innovation_covariances``; the leading shape must broadcast to that of
        ``innovations``. Positive definite. Omitted with a result.
    axis : int, tuple of int or None
        Leading axes of ``innovations`` to average over (``None``: all). As for :func:`nees`.
    method : {"exact", "replicates"}
        As for :func:`nees`.
    confidence : float
        In (0, 1).
    rejected : bool array_like, optional
        A gated filter's ``result.rejected`` (shaped like ``innovations``): the measurements
        its gate rejected were not used, so they are no observed innovations and are left out
        as missing; the result's ``rejected`` says how many were.
    per : {"joint", "sensor"}
        ``"joint"``: the NIS of the whole innovation vector. ``"sensor"``: one statistic per
        output ``j``, the NIS of its innovation alone (``e_j^2 / S_jj``, chi-square with one
        degree of freedom; independent in time under the model, so the same bounds hold); the
        statistic then has a last axis of length p.

    Returns
    -------
    ConsistencyTest

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.diagnostics import nis
    >>> model = xhat.tank()
    >>> data = xhat.simulate(model, np.ones(100), 10.0, seed=3)
    >>> r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    >>> t = nis(r.innovations, r.innovation_covariances, confidence=0.99)
    >>> t.dof, round(t.lower, 3), round(t.upper, 3), bool(t.passed)
    (100, 0.673, 1.402, True)
    >>> nis(r, confidence=0.99).statistic == t.statistic      # the result itself
    True
    >>> nis(r, per="sensor").statistic.shape                  # one per output
    (1,)
    """
    innovations, innovation_covariances, rejected = _innovations_of(
        innovations, innovation_covariances, rejected)
    per = as_choice(per, "per", _PER)
    innovations, count = _without_rejected(innovations, rejected)
    if per == "sensor":
        e, S = _marginals(innovations, innovation_covariances)
        axes = _axes(axis, e.ndim - 2, "innovations")  # the sensor axis is never averaged
        z, _ = _whiten(e, S, "innovations", "innovation_covariances")
        return _counted(_quadratic_test("NIS", z, "innovations", axes, method, confidence),
                        count)
    z, _ = _whiten(innovations, innovation_covariances, "innovations", "innovation_covariances")
    return _counted(_quadratic_test("NIS", z, "innovations", axis, method, confidence), count)


def whiteness(
    innovations: Any,
    innovation_covariances: Any = None,
    *,
    lags: int = 20,
    confidence: float = 0.95,
    rejected: Any = None,
    per: str = "joint",
) -> ConsistencyTest:
    """Normalized autocorrelation of the innovations at lags 1..``lags``, per component.

    ``rho[l] = sum_k e[k] e[k+l] / sum_k e[k]^2``, summed over time and over runs, with only the
    pairs where both values are observed (NaN is missing). The mean is *not* removed: under the
    model the innovations have mean zero, and subtracting the sample mean would bias every
    ``rho`` by about ``-1/N``, which dominates once many runs are pooled. For an independent
    Gaussian sequence of constant variance, ``rho[l]`` has mean 0 and variance
    ``n_l / (n_0 (n_0 + 2))`` exactly (``n_l`` pairs, ``n_0`` squares; about ``1/N`` for one
    run, ``1/(runs N)`` pooled); the bounds are ``-+ z_{1-a/2}`` times its square root.

    With ``innovation_covariances`` each innovation is first whitened by its Cholesky factor, so
    the sequence is standard normal and independent under the model, even while the filter's
    covariance is still converging; component ``j`` is then the ``j``-th output standardized
    given the earlier outputs of the same sample. Without them the raw components are used, which
    assumes a steady state.

    The lags of a white sequence give nearly independent statistics, so ``passed`` (no more lags
    outside than a binomial count allows) is a test of whiteness at level ``confidence``.

    Parameters
    ----------
    innovations : (N, p), (runs, N, p) or (N,) array_like, or a result
        Time is the second-to-last axis; all axes before it are pooled runs. Or a
        :class:`~xhat.KalmanResult` (or :class:`~xhat.SmootherResult`): its innovations, their
        covariances and its ``rejected``.
    innovation_covariances : (..., N, p, p) array_like, optional
        Must broadcast to the samples of ``innovations``; positive definite.
    lags : int
        Largest lag, from 1 up to ``N - 1``.
    confidence : float
        In (0, 1).
    rejected : bool array_like, optional
        A gated filter's ``result.rejected``: those entries are left out as missing, as for
        :func:`nis`.
    per : {"joint", "sensor"}
        With covariances: ``"joint"`` whitens each innovation vector by the Cholesky factor (as
        above); ``"sensor"`` standardizes each output by its own variance ``S_jj``, so that
        column ``j`` of the statistic is sensor ``j``'s own autocorrelation.

    Returns
    -------
    ConsistencyTest
        ``statistic[l - 1, j]`` is the autocorrelation of component ``j`` at lag ``l``, shape
        (lags, p); ``dof`` is the number of products behind it.

    Examples
    --------
    >>> import numpy as np
    >>> from xhat.diagnostics import whiteness
    >>> e = np.random.default_rng(0).standard_normal((500, 2))
    >>> t = whiteness(e, lags=10)
    >>> t.statistic.shape, round(float(t.upper[0, 0]), 4), bool(t.passed)
    ((10, 2), 0.0874, True)
    """
    innovations, innovation_covariances, rejected = _innovations_of(
        innovations, innovation_covariances, rejected, required=False)
    per = as_choice(per, "per", _PER)
    confidence = as_probability(confidence, "confidence")
    innovations, count = _without_rejected(innovations, rejected)
    if per == "sensor" and innovation_covariances is not None:
        innovation_covariances = _diagonal(innovation_covariances)
    if innovation_covariances is None:
        e = as_real_array(innovations, "innovations", allow_nan=True)
        if e.ndim == 1:
            e = e.reshape(-1, 1)
    else:
        e, _ = _whiten(innovations, innovation_covariances, "innovations",
                       "innovation_covariances")
    if e.ndim < 2:
        raise ShapeError(f"Incompatible dimensions of innovations: expected (N, p) or "
                         f"(runs, N, p) but found {e.shape}")
    N, p = e.shape[-2], e.shape[-1]
    if N < 2:
        raise ShapeError(f"innovations: expected at least 2 samples in time (axis -2), got "
                         f"shape {e.shape}")
    lags = as_positive_int(lags, "lags")
    if lags >= N:
        raise ShapeError(f"lags: expected an integer smaller than the number of samples "
                         f"N = {N}, got {lags}")
    e = e.reshape(-1, N, p)
    observed = ~np.isnan(e)
    e0 = np.where(observed, e, 0.0)
    # rho is scale-free: dividing each component by its largest magnitude keeps every product
    # below 1, so innovations of any finite size give the same rho without overflow
    top = np.max(np.abs(e0), axis=(0, 1))
    e0 = e0 / np.where(top > 0, top, 1.0)
    n0 = observed.sum(axis=(0, 1))
    den = np.sum(e0 * e0, axis=(0, 1))
    num = np.empty((lags, p))
    pairs = np.empty((lags, p), dtype=np.int64)
    for lag in range(1, lags + 1):
        num[lag - 1] = np.sum(e0[:, :-lag] * e0[:, lag:], axis=(0, 1))
        pairs[lag - 1] = np.sum(observed[:, :-lag] & observed[:, lag:], axis=(0, 1))
    ok = (pairs > 0) & (den > 0)
    rho = np.full((lags, p), np.nan)
    np.divide(num, den, out=rho, where=ok)
    sd = np.full((lags, p), np.nan)
    np.sqrt(pairs / np.maximum(n0 * (n0 + 2.0), 1.0), out=sd, where=ok)
    if not ok.any():
        raise DataError("innovations: no component has observed, nonzero values to correlate")
    if (den == 0).any():  # nothing to test there: a "pass" would say nothing about it
        c = int(np.flatnonzero(den == 0)[0])
        raise DataError(f"innovations: component {c} is zero (or missing) throughout, so its "
                        "whiteness cannot be tested; leave it out")
    z = float(norm.isf(0.5 * (1.0 - confidence)))
    return _counted(_result("whiteness", rho, -z * sd, z * sd, np.zeros((lags, p)), pairs,
                            confidence, ok), count)


def coverage(
    truth: Any,
    lower: Any,
    upper: Any,
    *,
    level: float = 0.95,
    axis: int | tuple[int, ...] | None = 0,
    method: str = "exact",
    confidence: float = 0.95,
) -> ConsistencyTest:
    """Fraction of true values inside their intervals ``[lower, upper]``, with binomial bounds.

    Every element is one trial (inside or not, bounds included); the statistic is the fraction
    inside over ``axis``. Under the claim that each interval covers with probability ``level``,
    ``K`` independent trials give a Binomial(K, level) count, and the bounds are its two-sided
    acceptance region at ``confidence``: ``binom.ppf(a/2, K, level) / K`` and
    ``binom.isf(a/2, K, level) / K``. NaN in any of the three arrays drops that trial.

    Parameters
    ----------
    truth : array_like
        True values, for example ``data.x`` (N+1, n), or a stack (runs, N+1, n).
    lower, upper : array_like
        The interval ends, same shape as ``truth`` (``result.interval(level)``); infinite ends
        are allowed, ``lower <= upper``.
    level : float
        Nominal coverage of the intervals, in (0, 1).
    axis : int, tuple of int or None
        Axes of ``truth`` to pool (``None``: all). The default 0 gives, for (runs, N+1, n), the
        coverage of each time and component over the runs, and for (N, n) the coverage of each
        component over time.
    method : {"exact", "replicates"}
        ``"exact"``: binomial bounds, exact for independent trials (runs; the times of one run
        are correlated, see the module notes). ``"replicates"``: axis 0 (which ``axis`` must
        include) holds independent runs; the bounds come from the spread of the per-run counts,
        as for :func:`nees`.
    confidence : float
        In (0, 1).

    Returns
    -------
    ConsistencyTest
        ``dof`` is the number of trials behind each fraction.

    Examples
    --------
    >>> import numpy as np
    >>> from xhat.diagnostics import coverage
    >>> x = np.random.default_rng(1).standard_normal(400)
    >>> t = coverage(x, np.full(400, -1.96), np.full(400, 1.96), level=0.95)
    >>> t.dof, t.lower, t.upper, bool(t.passed)
    (400, 0.9275, 0.97, True)
    """
    level = as_probability(level, "level")
    confidence = as_probability(confidence, "confidence")
    method = as_choice(method, "method", _METHODS)
    x = as_real_array(truth, "truth", allow_nan=True)
    lo = as_real_array(lower, "lower", allow_nan=True, allow_inf=True)
    hi = as_real_array(upper, "upper", allow_nan=True, allow_inf=True)
    if x.ndim == 0:
        raise ShapeError(f"truth: expected an array of trials, got {describe(truth)}")
    for name, arr in (("lower", lo), ("upper", hi)):
        if arr.shape != x.shape:
            raise ShapeError(f"Incompatible dimensions of {name}: expected {x.shape} (the shape "
                             f"of truth) but found {arr.shape}")
    used = ~(np.isnan(x) | np.isnan(lo) | np.isnan(hi))
    crossed = used & (lo > hi)
    if crossed.any():
        where = tuple(int(i) for i in np.argwhere(crossed)[0])
        raise DataError(f"lower: expected lower <= upper, got lower {lo[where]} > upper "
                        f"{hi[where]} at index {where}")
    inside = used & (lo <= x) & (x <= hi)
    axes = _axes(axis, x.ndim, "truth")
    counts = used.astype(np.float64)

    def exact(trials: np.ndarray, _mean: np.ndarray, a: float) -> tuple[np.ndarray, np.ndarray]:
        return (binom.ppf(a / 2, trials, level) / trials,
                binom.isf(a / 2, trials, level) / trials)

    return _pooled("coverage", "truth", inside.astype(np.float64), level * counts, counts,
                   axes, method, confidence, exact, trials_as_dof=True, clip=(0.0, 1.0))

