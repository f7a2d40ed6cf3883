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

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.stats import binom, chi2, norm
from scipy.stats import t as student_t

from . import _display
from ._validate import (
    SYMMETRY_RTOL,
    as_choice,
    as_estimate_kind,
    as_positive_int,
    as_probability,
    as_real_array,
    describe,
)
from .exceptions import DataError, ShapeError

__all__ = ["ConsistencyTest", "FilterSummary", "coverage", "nees", "nis", "summary", "whiteness"]

_METHODS = ("exact", "replicates")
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


@dataclass(frozen=True, eq=False, repr=False)
class FilterSummary:
    """How well a Kalman filter's run did, as :meth:`xhat.KalmanResult.summary` reports it.

    Every statistic is the diagnostics functions' own: ``nis`` is ``nis(r, axis=None)``,
    ``sensor_nis`` is ``nis(r, axis=None, per="sensor")``, ``sensor_whiteness[j]`` is
    :func:`whiteness` of output ``j``'s innovations over its own variance. With the truth,
    ``rmse`` is the root mean square of ``truth - means`` per state, and ``nees`` and
    ``coverage`` are :func:`nees` and :func:`coverage` of the estimates with
    ``method="replicates"``: the runs of a batch, or for one run its record cut into
    ``batches`` consecutive pieces (batch means), because the errors of one run are correlated
    in time and chi-square or binomial bounds would be far too narrow for their time-average.
    Their statistics are the plain averages over everything (``nees(r, truth, axis=None)``).

    Attributes
    ----------
    level : float
        Nominal coverage of the intervals tested.
    confidence : float
        Confidence of every test's acceptance bounds.
    which : str
        The estimate judged against the truth, ``"predicted"`` or ``"filtered"``.
    samples : int
        N, the samples of the record (of each series).
    states, sensors : tuple of str
        The names of the states and outputs.
    rmse : (n,) array or None
        Root mean square error per state; None without the truth.
    coverage : ConsistencyTest or None
        Fraction of the time (and runs) each state lies inside its ``level`` interval,
        statistic (n,).
    nees : ConsistencyTest or None
        Average NEES over time and runs.
    nis : ConsistencyTest
        Average NIS of the whole innovation vector.
    sensor_nis : ConsistencyTest
        Average NIS of each output's innovation alone, statistic (p,).
    sensor_whiteness : tuple of ConsistencyTest or None
        Whiteness of each output's innovations (None for an output with nothing to test).
    verdicts : tuple of str
        One sentence per test: its numbers and what they suggest.
    """

    level: float
    confidence: float
    which: str
    samples: int
    states: tuple[str, ...]
    sensors: tuple[str, ...]
    rmse: np.ndarray | None
    coverage: ConsistencyTest | None
    nees: ConsistencyTest | None
    nis: ConsistencyTest
    sensor_nis: ConsistencyTest
    sensor_whiteness: tuple[ConsistencyTest | None, ...]
    verdicts: tuple[str, ...]

    @property
    def passed(self) -> bool:
        """Whether every test passed."""
        tests = [self.coverage, self.nees, self.nis, self.sensor_nis, *self.sensor_whiteness]
        return all(bool(t.passed) for t in tests if t is not None)

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)


def summary(
    result: Any, truth: Any = None, *, level: float = 0.95, which: str = "predicted",
    confidence: float = 0.95, batches: int = 20,
) -> FilterSummary:
    """RMSE, coverage and NEES against a truth, and NIS and whiteness per sensor, of a run.

    Parameters
    ----------
    result : KalmanResult
        A filter run with ``store="all"`` (its innovations and covariances).
    truth : Trajectory or (..., N+1, n) array_like, optional
        The true states (N rows will do: the samples of the record); without them only the
        innovations are tested.
    level : float
        Nominal coverage of the intervals whose coverage is tested.
    which : {"predicted", "filtered", "delayed", "current"}
        The estimate judged against the truth.
    confidence : float
        Of every test's acceptance bounds.
    batches : int
        For one run: the consecutive pieces its record is cut into for the bounds of NEES and
        coverage (at least 2; fewer when the record is shorter than two samples a piece).

    Returns
    -------
    FilterSummary

    Examples
    --------
    >>> import numpy as np, xhat
    >>> model = xhat.tank()
    >>> data = xhat.simulate(model, np.ones(400), 10.0, seed=4)
    >>> r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    >>> s = xhat.diagnostics.summary(r, data)
    >>> s.rmse.shape, s.sensor_nis.statistic.shape, s.passed
    ((1,), (1,), True)
    """
    if type(result).__name__ != "KalmanResult":
        raise ShapeError(f"result: expected a KalmanResult, got {describe(result)}")
    level = as_probability(level, "level")
    confidence = as_probability(confidence, "confidence")
    which = as_estimate_kind(which, "which")
    batches = as_positive_int(batches, "batches", minimum=2)
    joint = nis(result, axis=None, confidence=confidence)
    e, S, rejected = _innovations_of(result, None, None)
    sensor_nis = nis(result, axis=None, confidence=confidence, per="sensor")
    N, p = e.shape[-2], e.shape[-1]
    white: list[ConsistencyTest | None] = []
    for j in range(p):
        try:
            white.append(whiteness(e[..., j:j + 1], S[..., j:j + 1, j:j + 1],
                                   lags=max(1, min(20, N - 1)), confidence=confidence,
                                   rejected=None if rejected is None else
                                   rejected[..., j:j + 1]))
        except (DataError, ShapeError):  # an output never observed, or a single sample
            white.append(None)
    n = result.filtered_means.shape[-1]
    labels = getattr(result, "labels", None)
    states = tuple(getattr(labels, "names", None) or (f"x{i + 1}" for i in range(n)))
    sensors = tuple(f"y{j + 1}" for j in range(p))
    rmse = cover = squared = None
    if truth is not None:
        x, means, cov = _aligned(result, truth, which)
        err = x - means
        known = ~np.isnan(err)
        lead = tuple(range(err.ndim - 1))
        count = known.sum(axis=lead)
        with np.errstate(over="ignore"):
            total = np.sum(np.where(known, err * err, 0.0), axis=lead)
        rmse = np.full(n, np.nan)
        np.sqrt(total / np.maximum(count, 1), out=rmse, where=count > 0)
        from .kalman import confidence_bounds

        lo, hi = confidence_bounds(means, cov, level)
        xb, lob, hib, eb, covb = _replicates(batches, x, lo, hi, err, cov)
        cover = coverage(xb, lob, hib, level=level, axis=(0, 1), method="replicates",
                         confidence=confidence)
        squared = nees(eb, covb, axis=(0, 1), method="replicates", confidence=confidence)
    verdicts = _verdicts(joint, sensor_nis, white, squared, cover, states, sensors)
    return FilterSummary(level=level, confidence=confidence, which=which, samples=int(N),
                         states=states, sensors=sensors, rmse=rmse, coverage=cover,
                         nees=squared, nis=joint, sensor_nis=sensor_nis,
                         sensor_whiteness=tuple(white), verdicts=verdicts)


def _replicates(batches: int, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, err: np.ndarray,
                cov: np.ndarray) -> tuple[np.ndarray, ...]:
    """The arrays as (runs, time, ...) independent replicates: a batch's runs, or one run's
    record cut into ``batches`` consecutive pieces, the last padded with missing samples."""
    T, n = err.shape[-2:]
    if err.ndim > 2:
        shape = err.shape
        return tuple(np.reshape(np.broadcast_to(a, s), (-1, T, *s[len(shape) - 1:]))
                     for a, s in ((x, shape), (lo, shape), (hi, shape), (err, shape),
                                  (cov, (*shape, n))))
    pieces = max(2, min(batches, T // 2))
    length = -(-T // pieces)
    pad = pieces * length - T

    def cut(a: np.ndarray, fill: np.ndarray) -> np.ndarray:
        a = np.broadcast_to(a, (T, *a.shape[1:]))
        full = np.concatenate([a, np.broadcast_to(fill, (pad, *a.shape[1:]))])
        return full.reshape(pieces, length, *a.shape[1:])

    gap = np.full(n, np.nan)
    return (cut(x, gap), cut(lo, gap), cut(hi, gap), cut(err, gap), cut(cov, np.eye(n)))


def _judged(t: ConsistencyTest, i: Any = ()) -> tuple[str, str]:
    """``"1.02 in [0.9, 1.1]"`` for entry ``i`` of a test, and ``"ok"``, ``"high"``, ``"low"``
    or ``"no data"``."""
    stat, lo, hi = (float(np.asarray(v)[i]) for v in (t.statistic, t.lower, t.upper))
    where = f"{stat:.3g} (accepted {lo:.3g} to {hi:.3g})"
    if np.isnan(stat) or np.isnan(lo):
        return where, "no data"
    return where, "high" if stat > hi else "low" if stat < lo else "ok"


def _verdicts(joint: ConsistencyTest, sensor_nis: ConsistencyTest,
              white: list[ConsistencyTest | None], squared: ConsistencyTest | None,
              cover: ConsistencyTest | None, states: tuple[str, ...],
              sensors: tuple[str, ...]) -> tuple[str, ...]:
    out = []
    if cover is not None and squared is not None:
        where, how = _judged(squared)
        out.append(f"NEES {where}: " + {
            "ok": "the errors agree with the covariances the filter claims",
            "high": "the errors are larger than the filter claims (overconfident: Q or R too "
                    "small, or a wrong model)",
            "low": "the errors are smaller than the filter claims (pessimistic: Q or R too "
                   "large)", "no data": "nothing to test"}[how])
        for i, name in enumerate(states):
            where, how = _judged(cover, i)
            out.append(f"coverage of {name} {where}: " + {
                "ok": "as claimed", "low": "the intervals are too narrow",
                "high": "the intervals are too wide", "no data": "nothing to test"}[how])
    where, how = _judged(joint)
    out.append(f"NIS {where}: " + {
        "ok": "the innovations agree with C P C' + R",
        "high": "the innovations are larger than the filter claims (R or Q too small)",
        "low": "the innovations are smaller than the filter claims (R or Q too large)",
        "no data": "nothing observed"}[how])
    for j, name in enumerate(sensors):
        where, how = _judged(sensor_nis, j)
        out.append(f"NIS of {name} {where}: " + {
            "ok": "consistent", "high": f"R looks too small for {name} (or Q too small)",
            "low": f"R looks too large for {name} (or Q too large)",
            "no data": "never observed"}[how])
        w = white[j]
        if w is None:
            out.append(f"whiteness of {name}: nothing to test")
        else:
            lags = int(np.size(w.statistic))
            out.append(f"whiteness of {name}: {w.outside} of {lags} lags outside "
                       f"({w.allowed} allowed): " + (
                           "white" if w.passed else "correlated in time: the gain does not "
                           "suit the data (the model, Q or R is off)"))
    return tuple(out)


# -- internals ---------------------------------------------------------------------------------

_RESULTS = ("KalmanResult", "SmootherResult", "BatchResult")


def _is_result(obj: Any) -> bool:
    return type(obj).__name__ in _RESULTS and type(obj).__module__.startswith("xhat.")


def _innovations_of(innovations: Any, covariances: Any, rejected: Any, *,
                    required: bool = True) -> tuple[Any, Any, Any]:
    """Innovations, covariances and rejected entries, taken from a result when given one."""
    name = type(innovations).__name__
    if not _is_result(innovations) or name == "BatchResult":
        if covariances is None and required:
            raise ShapeError("innovation_covariances: expected the innovations' covariances "
                             "(..., p, p) (they may be omitted only with a KalmanResult), got "
                             "None")
        return innovations, covariances, rejected
    result = innovations.filter if name == "SmootherResult" else innovations
    if covariances is not None:
        raise ShapeError(f"innovation_covariances: expected none with a {name} (its own are "
                         f"used), got {describe(covariances)}")
    if result.innovations is None or result.innovation_covariances is None:
        raise ShapeError(f"innovations: the {name} kept no innovations (the filter ran with "
                         "store='means'); run it with store='all'")
    return (result.innovations, result.innovation_covariances,
            result.rejected if rejected is None else rejected)


def _marginals(innovations: Any, covariances: Any) -> tuple[np.ndarray, np.ndarray]:
    """Each output's innovation and variance as a one-component sample: (..., p, 1) values and
    (..., p, 1, 1) variances, the outputs becoming a last sample axis."""
    e = as_real_array(innovations, "innovations", allow_nan=True)
    S = as_real_array(covariances, "innovation_covariances")
    if S.ndim < 2:
        S = S[..., None, None]
    p = S.shape[-1]
    if S.shape[-2] != p or p == 0:
        raise ShapeError(f"Incompatible dimensions of innovation_covariances: expected "
                         f"(..., p, p) but found {S.shape}")
    if p == 1 and (e.ndim == 0 or e.shape[-1] != 1):
        e = e[..., None]
    if e.ndim < 2 or e.shape[-1] != p:
        raise ShapeError(f"Incompatible dimensions of innovations: expected (N, {p}) or "
                         f"(..., N, {p}) to match innovation_covariances of shape {S.shape} "
                         f"but found {np.shape(innovations)}")
    return e[..., None], np.diagonal(S, axis1=-2, axis2=-1)[..., None, None]


def _diagonal(covariances: Any) -> Any:
    """The covariances with their off-diagonal entries zeroed (each output on its own)."""
    S = as_real_array(covariances, "innovation_covariances")
    if S.ndim < 2 or S.shape[-2] != S.shape[-1]:
        return S  # variances of one output, or a shape _whiten reports
    return S * np.eye(S.shape[-1])


def estimate_errors(result: Any, truth: Any, which: str = "predicted"
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``truth - means`` of a result's estimates, and their covariances, aligned in time."""
    x, means, cov = _aligned(result, truth, which)
    return x - means, cov


def _aligned(result: Any, truth: Any, which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true states, the estimates and their covariances over the same samples: a truth of
    N+1 rows against N filtered estimates loses its last, one of N rows keeps N predictions."""
    name = type(result).__name__
    if name == "KalmanResult":
        means, cov = result._moments(which)
    else:
        means, cov = result.means, result.covariances
        if cov is None:
            raise ShapeError(f"errors: the {name} carries no covariances (a constrained "
                             "estimate); NEES needs them")
    if truth is None:
        raise ShapeError("covariances: expected the true states after a result (a Trajectory "
                         "or its x), got None")
    x = truth.x if type(truth).__name__ == "Trajectory" else truth
    x = as_real_array(x, "truth", allow_nan=True)
    n, rows = means.shape[-1], means.shape[-2]
    if n == 1 and x.ndim == means.ndim - 1 and x.ndim >= 1:
        x = x[..., None]
    if x.ndim < 2 or x.shape[-1] != n:
        raise ShapeError(f"Incompatible dimensions of truth: expected (..., {rows}, {n}) like "
                         f"the estimates but found {x.shape}")
    T = x.shape[-2]
    if T == rows + 1:
        x = x[..., :rows, :]
    elif T == rows - 1:
        means, cov = means[..., :T, :], cov[..., :T, :, :]
    elif T != rows:
        raise ShapeError(f"Incompatible dimensions of truth: expected {rows} or {rows + 1} "
                         f"samples (axis -2) but found {x.shape}")
    try:
        x = np.broadcast_to(x, np.broadcast_shapes(x.shape, means.shape))
        if x.shape != means.shape:
            raise ValueError
    except ValueError:
        raise ShapeError(f"Incompatible dimensions of truth: expected {means.shape} (the "
                         f"estimates) but found {x.shape}") from None
    return x, means, cov

# -- internals ---------------------------------------------------------------------------------


def _without_rejected(innovations: Any, rejected: Any) -> tuple[Any, int]:
    """``innovations`` with the entries a gate rejected set to NaN (missing), and how many
    observed entries that left out; unchanged (and 0) without ``rejected``."""
    if rejected is None:
        return innovations, 0
    e = as_real_array(innovations, "innovations", allow_nan=True)
    mask = np.asarray(rejected)
    if mask.dtype != bool:
        raise ShapeError(f"rejected: expected a boolean array (a gated filter's "
                         f"result.rejected), got {describe(rejected)}")
    if mask.shape != e.shape:
        if mask.size != e.size or mask.squeeze().shape != e.squeeze().shape:
            raise ShapeError(f"Incompatible dimensions of rejected: expected {e.shape} (the "
                             f"shape of innovations) but found {mask.shape}")
        mask = mask.reshape(e.shape)
    left_out = mask & ~np.isnan(e)
    return np.where(mask, np.nan, e), int(left_out.sum())


def _counted(test: ConsistencyTest, rejected: int) -> ConsistencyTest:
    """``test`` saying how many entries a gate rejected."""
    return replace(test, rejected=rejected) if rejected else test



def _whiten(values: Any, covariances: Any, vname: str, cname: str) -> tuple[np.ndarray, int]:
    """``L^-1 e`` per sample with ``L L' = P`` on the observed components; NaN stays NaN.

    Returns the whitened array, shape (..., n), and n.
    """
    v = as_real_array(values, vname, allow_nan=True)
    S = as_real_array(covariances, cname)
    if S.ndim < 2:  # variances of a scalar state
        S = S.reshape((*S.shape, 1, 1))
    n = S.shape[-1]
    if S.shape[-2] != n or n == 0:
        raise ShapeError(f"Incompatible dimensions of {cname}: expected (..., n, n) but found "
                         f"{S.shape}")
    if n == 1 and (v.ndim == 0 or v.shape[-1] != 1):
        v = v[..., None]
    if v.ndim < 2 or v.shape[-1] != n:
        raise ShapeError(f"Incompatible dimensions of {vname}: expected (N, {n}) or "
                         f"(..., N, {n}) to match {cname} of shape {S.shape} but found "
                         f"{np.shape(values)}")
    lead = v.shape[:-1]
    try:
        fits = np.broadcast_shapes(S.shape[:-2], lead) == lead
    except ValueError:
        fits = False
    if not fits:
        raise ShapeError(f"Incompatible dimensions of {cname}: its leading shape "
                         f"{S.shape[:-2]} does not broadcast to the samples {lead} of {vname}")
    chol = _cholesky(S, cname)
    flat_v = v.reshape(-1, n)
    flat_S = np.broadcast_to(S, (*lead, n, n)).reshape(-1, n, n)
    flat_L = np.broadcast_to(chol, (*lead, n, n)).reshape(-1, n, n)
    observed = ~np.isnan(flat_v)
    z = np.full(flat_v.shape, np.nan)
    full = observed.all(axis=1)
    if full.any():
        z[full] = np.linalg.solve(flat_L[full], flat_v[full][..., None])[..., 0]
    partial = observed.any(axis=1) & ~full
    if partial.any():
        rows = np.flatnonzero(partial)
        patterns, which = np.unique(observed[rows], axis=0, return_inverse=True)
        which = which.reshape(-1)
        for j, pattern in enumerate(patterns):
            r = rows[which == j]
            k = np.flatnonzero(pattern)
            sub = flat_S[r][:, k][:, :, k]
            sub_L = np.linalg.cholesky(sub)  # a principal sub-matrix of a definite matrix
            z[np.ix_(r, k)] = np.linalg.solve(sub_L, flat_v[np.ix_(r, k)][..., None])[..., 0]
    if np.isinf(z).any():
        where = tuple(int(i) for i in np.argwhere(np.isinf(z.reshape(v.shape)))[0])
        raise DataError(f"{vname}: the whitened value L^-1 e overflows float64 at index {where} "
                        f"(L L' = {cname}); the values are far outside their covariances")
    return z.reshape(v.shape), n


def _cholesky(S: np.ndarray, name: str) -> np.ndarray:
    """Cholesky factors of a stack of symmetric matrices, naming the first bad one."""
    scale = np.max(np.abs(S), axis=(-2, -1))
    with np.errstate(over="ignore"):  # an infinite asymmetry is reported as such
        asym = np.max(np.abs(S - np.swapaxes(S, -1, -2)), axis=(-2, -1))
    bad = asym > SYMMETRY_RTOL * np.maximum(scale, np.finfo(float).tiny)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ShapeError(f"{name}{_index(idx)}: expected a symmetric matrix, got one with "
                         f"asymmetry {asym[idx]:.3g} (largest entry {scale[idx]:.3g})")
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        pass
    for idx in np.ndindex(S.shape[:-2]):
        try:
            np.linalg.cholesky(S[idx])
        except np.linalg.LinAlgError:
            eig = float(np.linalg.eigvalsh(S[idx])[0])
            raise ShapeError(f"{name}{_index(idx)}: expected a positive definite matrix, got "
                             f"smallest eigenvalue {eig:.3g}") from None
    raise ShapeError(f"{name}: expected positive definite matrices")  # pragma: no cover


def _index(idx: tuple[int, ...]) -> str:
    return "[" + ", ".join(map(str, idx)) + "]" if idx else ""


def _axes(axis: Any, ndim: int, name: str) -> tuple[int, ...]:
    """Normalize ``axis`` (int, tuple or None) over the ``ndim`` sample axes of ``name``."""
    if axis is None:
        return tuple(range(ndim))
    items = axis if isinstance(axis, tuple | list) else (axis,)
    out: list[int] = []
    for a in items:
        if isinstance(a, bool) or not isinstance(a, int | np.integer) or not -ndim <= a < ndim:
            raise ShapeError(f"axis: expected None or integers in [{-ndim}, {ndim}) ({name} has "
                             f"{ndim} sample axes), got {axis!r}")
        a = int(a) % ndim
        if a in out:
            raise ShapeError(f"axis: repeated axis {a} in {axis!r}")
        out.append(a)
    return tuple(sorted(out))


def _quadratic_test(name: str, z: np.ndarray, vname: str, axis: Any, method: str,
                    confidence: float) -> ConsistencyTest:
    confidence = as_probability(confidence, "confidence")
    method = as_choice(method, "method", _METHODS)
    observed = ~np.isnan(z)
    with np.errstate(over="ignore"):
        values = np.sum(np.where(observed, z * z, 0.0), axis=-1)
    if np.isinf(values).any():
        where = tuple(int(i) for i in np.argwhere(np.isinf(values))[0])
        raise DataError(f"{vname}: the normalized square e' inv(P) e overflows float64 at "
                        f"sample {where}; the values are far outside their covariances")
    dof = observed.sum(axis=-1).astype(np.float64)
    counts = (dof > 0).astype(np.float64)
    axes = _axes(axis, values.ndim, vname)

    def exact(_c: np.ndarray, total_dof: np.ndarray, a: float) -> tuple[np.ndarray, np.ndarray]:
        return chi2.ppf(a / 2, total_dof) / _c, chi2.isf(a / 2, total_dof) / _c

    return _pooled(name, vname, values, dof, counts, axes, method, confidence, exact,
                   trials_as_dof=False, clip=(0.0, np.inf))


def _pooled(
    name: str,
    vname: str,
    values: np.ndarray,
    means: np.ndarray,
    counts: np.ndarray,
    axes: tuple[int, ...],
    method: str,
    confidence: float,
    exact: Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]],
    *,
    trials_as_dof: bool,
    clip: tuple[float, float],
) -> ConsistencyTest:
    """Average ``values`` over ``axes`` and bound the average.

    Per sample: ``values`` (0 where unused), ``means`` its expectation under the model, and
    ``counts`` 1 when used. ``exact(count, mean, a)`` gives the bounds for independent samples.
    """
    a = 1.0 - confidence
    with np.errstate(over="ignore"):
        total = np.asarray(np.sum(values, axis=axes))
    if np.isinf(total).any():
        raise DataError(f"{vname}: the sum of the {name} values overflows float64; the values "
                        "are far outside their covariances")
    mean = np.asarray(np.sum(means, axis=axes))
    count = np.asarray(np.sum(counts, axis=axes))
    ok = count > 0
    safe = np.where(ok, count, 1.0)
    statistic = np.where(ok, total / safe, np.nan)
    expected = np.where(ok, mean / safe, np.nan)
    if method == "exact":
        lo, hi = exact(safe, np.where(ok, mean, 1.0), a)
    else:
        if 0 not in axes:
            raise ShapeError(f"method: 'replicates' takes axis 0 of {vname} as the independent "
                             f"runs, so axis must include 0; got axis {axes}")
        within = tuple(ax for ax in axes if ax != 0)
        dev = np.sum(values - means, axis=within)  # (runs, ...): deviation of each run's sum
        used = np.sum(counts, axis=within) > 0
        runs = used.sum(axis=0)
        if not (runs >= 2).any():
            raise ShapeError(f"method: 'replicates' needs at least 2 runs with data along axis "
                             f"0 of {vname}, got shape {values.shape}")
        n_runs = np.maximum(runs, 2)
        # the spread in units of the largest deviation, so that its squares cannot overflow
        dev = np.where(used, dev, 0.0)
        top = np.max(np.abs(dev), axis=0)
        top = np.where(top > 0, top, 1.0)
        d = dev / top
        centre = np.sum(d, axis=0) / np.maximum(runs, 1)
        spread = np.sum(np.where(used, (d - centre) ** 2, 0.0), axis=0) / (n_runs - 1)
        half = student_t.isf(a / 2, n_runs - 1) * np.sqrt(n_runs * spread) * (top / safe)
        lo, hi = mean / safe - half, mean / safe + half
        ok = ok & (runs >= 2)
    lo = np.where(ok, np.clip(lo, *clip), np.nan)
    hi = np.where(ok, np.clip(hi, *clip), np.nan)
    statistic = np.where(ok, statistic, np.nan)
    if not ok.any():
        raise DataError(f"{vname}: no observed samples to test")
    dof = np.rint(count if trials_as_dof else mean * ok).astype(np.int64)
    return _result(name, statistic, lo, hi, expected, dof, confidence, ok)


def _result(name: str, statistic: np.ndarray, lower: np.ndarray, upper: np.ndarray,
            expected: np.ndarray, dof: np.ndarray, confidence: float,
            tested: np.ndarray) -> ConsistencyTest:
    """The decision over the ``tested`` entries (those with data behind them): a NaN among them,
    in the statistic or its bounds, counts as outside and fails the test."""
    tested = np.asarray(tested, dtype=bool)
    inside = (statistic >= lower) & (statistic <= upper)  # False where anything is NaN
    outside = int(np.sum(tested & ~inside))
    allowed = _allowed(int(tested.sum()), confidence)
    undecided = bool(np.any(tested & (np.isnan(statistic) | np.isnan(lower) | np.isnan(upper))))

    def out(arr: np.ndarray, kind: type) -> Any:
        arr = np.asarray(arr)
        if arr.ndim == 0:
            return kind(arr)
        arr = np.array(arr)
        arr.setflags(write=False)
        return arr

    return ConsistencyTest(
        name=name,
        statistic=out(statistic, float),
        lower=out(lower, float),
        upper=out(upper, float),
        expected=out(expected, float),
        dof=out(dof, int),
        confidence=confidence,
        outside=outside,
        allowed=allowed,
        passed=outside <= allowed and not undecided,
    )


def _allowed(tested: int, confidence: float) -> int:
    """Smallest k with P(Binomial(tested, 1 - confidence) <= k) >= confidence."""
    if tested <= 1:
        return 0
    a = 1.0 - confidence
    k = int(binom.ppf(confidence, tested, a))
    # ppf can land one too high when the cdf equals the target up to round-off
    while k > 0 and binom.cdf(k - 1, tested, a) >= confidence * (1.0 - 1e-12):
        k -= 1
    return k
