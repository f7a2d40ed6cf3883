"""A filter run judged as a whole, and the tests taking a result in place of arrays.

:func:`summary` gathers the tests of :mod:`xhat.diagnostics` on one Kalman filter run into a
:class:`FilterSummary` with a verdict per test. The adapters below let those tests take a result
(:class:`~xhat.KalmanResult`, :class:`~xhat.SmootherResult`, :class:`~xhat.BatchResult`): its
innovations and their covariances, or its estimates aligned in time with the true states.
Both are re-exported by :mod:`xhat.diagnostics`, which this module imports only inside
:func:`summary` (the tests live there, and import this module).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import _display
from ._validate import as_estimate_kind, as_positive_int, as_probability, as_real_array, describe
from .exceptions import DataError, ShapeError

if TYPE_CHECKING:
    from .diagnostics import ConsistencyTest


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
    from .diagnostics import coverage, nees, nis, whiteness  # that module imports this one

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



# -- a result in place of arrays ---------------------------------------------------------------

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
