"""The page of a user's record, in pieces: each method's estimates read from its result, the
tables that compare them, each filter's consistency sensor by sensor, and a plain picture.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._report_html import Table, Verdict
from ._report_parts import _lab_meaning, _nis_meaning, _test_verdict, _white_meaning
from ._validate import describe
from .exceptions import ShapeError


@dataclass(frozen=True, eq=False)
class _Series:
    """One method's estimates of x[0..N-1] on the record, with what it knows of them."""

    name: str
    kind: str
    means: np.ndarray
    covariances: np.ndarray | None
    innovations: np.ndarray | None = None
    S: np.ndarray | None = None
    log_likelihood: float | None = None
    rejected: np.ndarray | None = None


def _rows(values: Any, name: str, N: int, n: int) -> np.ndarray:
    """The first N rows of an (N, n) or (N+1, n) array (or (N,), (N+1,) when n = 1)."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected an array of shape ({N}, {n}) or ({N + 1}, {n}), got "
                         f"{describe(values)}") from None
    if arr.ndim == 1 and n == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] not in (N, N + 1) or arr.shape[1] != n:
        raise ShapeError(f"{name}: expected an array of shape ({N}, {n}) or ({N + 1}, {n}), got "
                         f"{arr.shape}")
    return arr[:N]


def _covariance_rows(values: Any, name: str, N: int, n: int) -> np.ndarray | None:
    if values is None:
        return None
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected covariances of shape ({N}, {n}, {n}), got "
                         f"{describe(values)}") from None
    if arr.ndim == 2 and arr.shape == (n, n):
        arr = np.broadcast_to(arr, (N, n, n))
    if arr.ndim != 3 or arr.shape[0] not in (N, N + 1) or arr.shape[1:] != (n, n):
        raise ShapeError(f"{name}: expected covariances of shape ({N}, {n}, {n}) or "
                         f"({N + 1}, {n}, {n}), got {arr.shape}")
    return arr[:N]


def _series(name: str, r: Any, N: int, n: int) -> _Series:
    from .batch import BatchResult
    from .kalman import KalmanResult
    from .mhe import MHEResult
    from .smoother import SmootherResult

    where = f"results[{name!r}]"
    if isinstance(r, KalmanResult):
        if np.ndim(r.filtered_means) != 2:
            raise ShapeError(f"{where}: expected the result of one record, got a batch of "
                             f"shape {np.shape(r.filtered_means)[:-2]}")
        filtered = name.lower() in ("current", "filtered")
        means = r.filtered_means if filtered else r.predicted_means
        cov = r.filtered_covariances if filtered else r.predicted_covariances
        kind = "filtered x(k|k)" if filtered else "predicted x(k|k-1)"
        return _Series(name, kind, _rows(means, where, N, n),
                       _covariance_rows(cov, where, N, n), r.innovations,
                       r.innovation_covariances, float(np.asarray(r.log_likelihood)),
                       r.rejected)
    if isinstance(r, SmootherResult | BatchResult):
        kind = "smoothed x(k|N-1)" if isinstance(r, SmootherResult) else "full information"
        if np.ndim(r.means) != 2:
            raise ShapeError(f"{where}: expected the result of one record, got a batch")
        return _Series(name, kind, _rows(r.means, where, N, n),
                       _covariance_rows(r.covariances, where, N, n))
    if isinstance(r, MHEResult):
        if np.ndim(r.means) != 2:
            raise ShapeError(f"{where}: expected the result of one record, got a batch")
        return _Series(name, "moving horizon x(k|k-1)", _rows(r.means, where, N, n), None)
    if isinstance(r, tuple) and len(r) == 2:
        return _Series(name, "given", _rows(r[0], where, N, n),
                       _covariance_rows(r[1], where, N, n))
    if hasattr(r, "means"):
        return _Series(name, "given", _rows(r.means, where, N, n),
                       _covariance_rows(getattr(r, "covariances", None), where, N, n))
    if isinstance(r, np.ndarray | list):
        return _Series(name, "given", _rows(r, where, N, n), None)
    raise ShapeError(f"{where}: expected a KalmanResult, SmootherResult, BatchResult, MHEResult, "
                     f"(means, covariances) or an array of means, got {describe(r)}")


def _stats(a: np.ndarray) -> tuple[Any, Any, Any]:
    finite = a[np.isfinite(a)]
    if finite.size == 0:
        return None, None, None
    return float(finite.min()), float(finite.max()), float(finite.mean())


def _record_table(model: Any, y: np.ndarray, u: np.ndarray) -> Table:
    rows = []
    for j, name in enumerate(model.output_names):
        rows.append((name, "measurement", int(np.isnan(y[:, j]).sum()), *_stats(y[:, j])))
    for i, name in enumerate(model.input_names):
        rows.append((name, "input", int(np.isnan(u[:, i]).sum()), *_stats(u[:, i])))
    return Table(f"The record: {len(y)} samples", ("signal", "kind", "missing", "min", "max",
                                                   "mean"), tuple(rows))


def _estimates_table(series: Sequence[_Series], truth: np.ndarray | None, model: Any,
                     level: float) -> Table:
    from . import diagnostics
    from .kalman import confidence_bounds

    pct = f"{100 * level:g} %"
    columns = ["method", "estimate"]
    if truth is not None:
        columns += ["RMSE", f"coverage of the {pct} bounds", "NEES"]
    columns += ["log-likelihood"] + [f"last {x}" for x in model.state_names]
    rows = []
    for s in series:
        row: list[Any] = [s.name, s.kind]
        if truth is not None:
            row.append(float(np.sqrt(np.nanmean((s.means - truth) ** 2))))
            if s.covariances is None:
                row += [None, None]
            else:
                lo, hi = confidence_bounds(s.means, s.covariances, level)
                row.append(float(np.mean((truth >= lo) & (truth <= hi))))
                row.append(float(np.asarray(diagnostics.nees(
                    truth - s.means, s.covariances, axis=None).statistic)))
        row.append(s.log_likelihood)
        row += [float(v) for v in s.means[-1]]
        rows.append(tuple(row))
    return Table("The estimates", tuple(columns), tuple(rows),
                 note="last: the estimate of the record's last state x[N-1]")


def _width_table(series: Sequence[_Series], model: Any, level: float) -> Table:
    from .kalman import confidence_bounds

    columns = ["method"]
    for x in model.state_names:
        columns += [f"{x}: first", f"{x}: mean", f"{x}: last"]
    rows = []
    for s in series:
        if s.covariances is None:
            rows.append((s.name, *([None] * (3 * model.n))))
            continue
        lo, hi = confidence_bounds(s.means, s.covariances, level)
        width = hi - lo
        rows.append((s.name, *(v for j in range(model.n)
                               for v in (width[0, j], float(np.mean(width[:, j])),
                                         width[-1, j]))))
    return Table(f"Width of the {100 * level:g} % bounds", tuple(columns), tuple(rows),
                 note="a dash: the method reports no covariances")


def _differences_table(series: Sequence[_Series], model: Any) -> Table:
    rows = []
    for i, a in enumerate(series):
        for b in series[i + 1:]:
            d = np.abs(a.means - b.means)
            rows.append((a.name, b.name, *(float(np.nanmax(d[:, j])) for j in range(model.n))))
    return Table("Largest difference between the methods' estimates",
                 ("method", "and", *model.state_names), tuple(rows))


def _sensor_verdicts(s: _Series, model: Any, level: float) -> list[Verdict]:
    """NIS and whiteness of a filter's innovations, sensor by sensor, with what they suggest."""
    from . import diagnostics

    if s.innovations is None or s.S is None:
        return []
    e, S, out = s.innovations, s.S, []
    N = len(e)
    rejected = s.rejected
    for j, sensor in enumerate(model.output_names):
        ej, Sj = e[:, j:j + 1], S[:, j:j + 1, j:j + 1]
        rj = None if rejected is None else rejected[:, j:j + 1]
        nis = diagnostics.nis(ej, Sj, confidence=level, rejected=rj)
        out.append(_test_verdict(f"NIS of {s.name} for {sensor}", nis, _nis_meaning(sensor, nis)))
        observed = int(np.isfinite(ej).sum())
        if observed >= 3 and N >= 3:
            white = diagnostics.whiteness(ej, Sj, lags=min(20, N - 1), confidence=level,
                                          rejected=rj)
            out.append(_test_verdict(f"whiteness of {s.name} for {sensor}", white,
                                     _white_meaning(sensor, white)))
    return out


def _truth_verdicts(s: _Series, truth: np.ndarray, level: float) -> list[Verdict]:
    from . import diagnostics
    from .kalman import confidence_bounds

    nees = diagnostics.nees(truth - s.means, s.covariances, axis=None, confidence=level)
    lo, hi = confidence_bounds(s.means, s.covariances, level)
    cov = diagnostics.coverage(truth, lo, hi, level=level, axis=None, confidence=level)
    return [_test_verdict(f"NEES of {s.name} against the truth", nees, _lab_meaning("nees", nees)),
            _test_verdict(f"coverage of {s.name} against the truth", cov,
                          _lab_meaning("coverage", cov))]


def _record_figures(model: Any, y: np.ndarray, u: np.ndarray, results: Any,
                    truth: np.ndarray | None, level: float) -> dict[str, Any]:
    from . import plot

    record_figures = getattr(plot, "record_figures", None)
    if callable(record_figures):
        return dict(record_figures(model, y, results, u=u, truth=truth, level=level))
    N = len(y)
    series = [_series(str(k), r, N, model.n) for k, r in results.items()]
    return {"estimates": _overlay("The estimates", truth,
                                  [(s.name, s.means, s.covariances, level) for s in series],
                                  model)}


def _overlay(title: str, truth: np.ndarray | None, curves: Sequence[tuple], model: Any) -> Any:
    """A plain picture, for as long as :mod:`xhat.plot` draws none: every method's estimate of
    each state in one panel, the first method's bounds shaded."""
    from matplotlib.figure import Figure

    from .kalman import confidence_bounds

    n = model.n
    fig = Figure(figsize=(7.0, 2.6 * n), layout="constrained")
    fig.suptitle(title)
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    for j, ax in enumerate(axes):
        if truth is not None:
            ax.plot(truth[:, j], color="black", linewidth=1.0, label="truth")
        for k, (name, means, cov, lvl) in enumerate(curves):
            t = np.arange(len(means))
            ax.plot(t, means[:, j], linewidth=1.0, label=name)
            if k == 0 and cov is not None:
                lo, hi = confidence_bounds(means, cov[:len(means)], lvl)
                ax.fill_between(t, lo[:, j], hi[:, j], alpha=0.2, linewidth=0,
                                label=f"{name}: {100 * lvl:g} % bounds")
        ax.set_ylabel(model.state_names[j])
        ax.set_xlabel("sample k")
        ax.legend(loc="best", fontsize=8)
    return fig
