"""pandas at the edges: results as DataFrames, and time-stamped logs put on the sample grid.

The estimators take ``y`` and ``u`` as arrays with time along the rows, so a DataFrame or Series
in that orientation is already accepted everywhere. This module adds the two steps a pandas user
writes by hand otherwise: :func:`on_grid`, which turns a log with dropped rows into a record with
missing samples (a dropped row is a sample that was not measured, never a row to close up), and
:func:`to_pandas`, which gives an estimate back indexed like the data.

pandas is imported here only, and only when these functions run.
"""

from __future__ import annotations

import dataclasses
import datetime
import numbers
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ._validate import _check_stamps, as_choice, as_estimate_kind, check_model, describe
from .exceptions import DataError, ShapeError

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["Labels", "on_grid", "take_data", "to_pandas"]

SERIES_AXES = ("rows", "columns")


@dataclasses.dataclass(frozen=True, eq=False)
class Labels:
    """How the data of a result were labelled, for :func:`to_pandas` to give them back.

    Attributes
    ----------
    names : tuple of str
        The model's state names.
    time : pandas Index or None
        The time index of one series, when ``y`` was a pandas object.
    series : pandas Index or None
        The series' labels, for a batch read from pandas (a MultiIndex or ``series=``).
    """

    names: tuple[str, ...]
    time: Any = None
    series: Any = None


def take_data(model: Any, y: Any, u: Any, series: Any = None) -> tuple[Any, Any, Labels]:
    """``y`` and ``u`` as the estimators read them, and the labels their result keeps.

    A record with time along its rows is taken as it is (a MultiIndex ``(series, time)`` on the
    rows is a batch). ``series="columns"`` says that the columns of ``y`` are the series: each
    column of a flat DataFrame is one series of a one-output model, and a two-level column
    MultiIndex is ``(series, output)``; ``u`` is then per series when its columns carry the same
    series labels, else shared. ``series="rows"`` insists on the MultiIndex on the rows. The
    orientation is never guessed.

    Examples
    --------
    >>> import numpy as np, pandas as pd, xhat
    >>> y = pd.DataFrame({"a": [2.0, 2.1], "b": [1.9, 2.0]})
    >>> arr, _, labels = take_data(xhat.tank(), y, None, "columns")
    >>> arr.shape, list(labels.series)
    ((2, 2, 1), ['a', 'b'])
    """
    check_model(model)
    names = model.state_names
    if series is not None:
        as_choice(series, "series", SERIES_AXES)
    if type(y).__module__.partition(".")[0] != "pandas":  # pandas stays optional
        if series is not None:
            raise ShapeError(f"series: {series!r} names an axis of a pandas DataFrame; y is "
                             f"{describe(y)} (give an array of shape (S, N, p) for a batch)")
        return y, u, Labels(names)
    import pandas as pd

    rows = y.index
    if series == "columns":
        if not isinstance(y, pd.DataFrame):
            raise ShapeError(f"series: 'columns' needs y as a DataFrame, got {describe(y)}")
        _check_stamps(rows, "y")  # a dropped row would shift every later sample
        arr, labels = _column_series(y, model.p, "y")
        if isinstance(u, pd.DataFrame) and _same_series(u, labels):
            _check_stamps(u.index, "u")
            u = _column_series(_in_order(u, labels), model.m, "u")[0]
        return arr, u, Labels(names, rows, labels)
    if isinstance(rows, pd.MultiIndex):
        outer = rows.droplevel(-1)
        labels = outer.unique()
        size = len(rows) // max(len(labels), 1)
        return y, u, Labels(names, rows.get_level_values(-1)[:size], labels)
    if series == "rows":
        raise ShapeError("series: 'rows' needs y with a MultiIndex (series, time) on its rows, "
                         f"got a {type(rows).__name__}")
    if isinstance(y, pd.DataFrame) and y.shape[1] != model.p and model.p == 1 \
            and not isinstance(y.columns, pd.MultiIndex):
        raise ShapeError(f"Incompatible dimensions of y: expected (N, 1) but found {y.shape}; "
                         "if each column is one series, say so with series='columns'")
    return y, u, Labels(names, rows)


def _column_series(frame: Any, width: int, name: str) -> tuple[np.ndarray, Any]:
    """A frame whose columns are series, as (S, N, width), and the series labels."""
    import pandas as pd

    cols = frame.columns
    if not isinstance(cols, pd.MultiIndex):
        if width != 1:
            raise ShapeError(f"{name}: with series='columns' a flat DataFrame has one column per "
                             f"series, which needs a model with one {_signal(name)}; this one "
                             f"has {width}: give the columns as a MultiIndex (series, "
                             f"{_signal(name)})")
        return frame.to_numpy(dtype=float, na_value=np.nan).T[:, :, None].copy(), cols
    if cols.nlevels != 2:
        raise ShapeError(f"{name}: with series='columns' the columns are (series, "
                         f"{_signal(name)}), two levels; got {cols.nlevels}")
    labels = cols.get_level_values(0).unique()
    blocks = []
    for label in labels:
        block = frame[label]
        if block.shape[1] != width:
            raise ShapeError(f"{name}: series {label!r} has {block.shape[1]} columns, expected "
                             f"{width} (one per {_signal(name)})")
        blocks.append(block.to_numpy(dtype=float, na_value=np.nan))
    return np.stack(blocks), labels


def _same_series(frame: Any, labels: Any) -> bool:
    """Whether the columns of ``frame`` are the series ``labels`` (in any order)."""
    import pandas as pd

    cols = frame.columns
    outer = cols.get_level_values(0).unique() if isinstance(cols, pd.MultiIndex) else cols
    return len(outer) == len(labels) and set(outer) == set(labels)


def _in_order(frame: Any, labels: Any) -> Any:
    """``frame``'s series columns in the order of ``labels`` (y's)."""
    return frame[list(labels)]


def _signal(name: str) -> str:
    return "output" if name == "y" else "input"


def with_labels(result: Any, labels: Labels) -> Any:
    """``result`` keeping how its data were labelled (for :func:`to_pandas`)."""
    return dataclasses.replace(result, labels=labels)


def to_pandas(
    result: Any, *, which: str | None = None, index: Any = None,
    names: Sequence[str] | None = None, level: float | None = None,
) -> pd.DataFrame:
    """An estimate as a DataFrame: one row per time, one column per state, optional bounds.

    Parameters
    ----------
    result : KalmanResult, SmootherResult, BatchResult or MHEResult
    which : {"predicted", "filtered"}, optional
        For a KalmanResult: the predictions ``x(k|k-1)`` (N+1 rows, the default) or the filtered
        estimates ``x(k|k)`` (N rows); MATLAB's "delayed" and "current" are aliases of them.
        Other results have one estimate (N+1 rows), named "smoothed" (SmootherResult) or
        "estimated" (BatchResult, MHEResult); giving another is an error.
    index : pandas Index, Series or DataFrame, optional
        The time index of the data (of a Series or DataFrame, its index). Rows of the N+1
        estimates take it extended by one period when it is a RangeIndex, a DatetimeIndex or a
        numeric index with a constant step (or with a ``freq``); an index of N+1 labels is used
        as it is. By default the index of the data the result was estimated from, when that
        was a pandas object (series labelled as there), else 0, 1, ...
    names : sequence of n str, optional
        Column names of the states; by default the model's ``state_names`` (``x1 .. xn``
        unless the model names them).
    level : float in (0, 1), optional
        Adds the columns ``<name>_lower`` and ``<name>_upper`` with the two-sided bounds
        ``mean -+ z sqrt(diag(P))`` of that coverage (results that carry covariances only).

    Returns
    -------
    pandas.DataFrame
        ``(rows, n)`` or ``(rows, 3 n)`` with bounds. For a batch of series (means of shape
        ``(..., rows, n)``) the rows are a MultiIndex of the series number(s) and the time.

    Examples
    --------
    >>> import numpy as np, pandas as pd, xhat
    >>> y = pd.Series([2.0, 2.1, np.nan, 2.2], index=pd.date_range("2024-01-01", periods=4,
    ...                                                              freq="min"))
    >>> r = xhat.kalman_filter(xhat.tank(), y, np.ones(4), x0=10.0, P0=0.2)
    >>> df = xhat.to_pandas(r, index=y, names=["h"], level=0.95)
    >>> list(df.columns), len(df), str(df.index[-1])
    (['h', 'h_lower', 'h_upper'], 5, '2024-01-01 00:04:00')
    """
    import pandas as pd

    means, covariances, extended = _estimate(result, which, level is not None)
    n = means.shape[-1]
    kept = getattr(result, "labels", None)
    cols = _names(kept.names if names is None and kept is not None else names, n)
    rows = means.shape[-2]
    if index is None and kept is not None:
        index = kept.time
    time = _time_index(index, rows, extended)
    blocks = [means]
    labels = list(cols)
    if level is not None:
        from .kalman import confidence_bounds

        lower, upper = confidence_bounds(means, covariances, level)
        for j, name in enumerate(cols):
            blocks += [lower[..., j:j + 1], upper[..., j:j + 1]]
            labels += [f"{name}_lower", f"{name}_upper"]
    data = np.concatenate(blocks, axis=-1).reshape(-1, len(labels))
    batch = means.shape[:-2]
    if batch:
        series = [pd.RangeIndex(s) for s in batch]
        if kept is not None and kept.series is not None and len(batch) == 1 \
                and len(kept.series) == batch[0]:
            series = [kept.series]
        names_ = ["series"] if len(batch) == 1 else [f"series{i}" for i in range(len(batch))]
        time = pd.MultiIndex.from_product([*series, time], names=[*names_, time.name])
    return pd.DataFrame(data, index=time, columns=labels)


def _estimate(result: Any, which: str | None,
              bounds: bool) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Means, covariances (None when not needed) and whether there are N+1 rows."""
    from .batch import BatchResult
    from .kalman import KalmanResult
    from .mhe import MHEResult
    from .smoother import SmootherResult

    if isinstance(result, KalmanResult):
        which = as_estimate_kind("predicted" if which is None else which, "which")
        if bounds:
            means, cov = result._moments(which)
            return means, cov, which == "predicted"
        means = result.predicted_means if which == "predicted" else result.filtered_means
        return means, None, which == "predicted"
    kinds = {SmootherResult: "smoothed", BatchResult: "estimated", MHEResult: "estimated"}
    kind = next((k for cls, k in kinds.items() if isinstance(result, cls)), None)
    if kind is None:
        raise ShapeError("result: expected a KalmanResult, SmootherResult, BatchResult or "
                         f"MHEResult, got {describe(result)}")
    if which is not None:
        as_choice(which, "which", (kind,))
    cov = getattr(result, "covariances", None)
    if bounds and cov is None:
        raise ShapeError(f"level: a {type(result).__name__} "
                         + ("of a constrained problem " if isinstance(result, BatchResult)
                            else "") + "has no covariances, so no bounds; leave level out")
    return result.means, cov if bounds else None, True


def _names(names: Sequence[str] | None, n: int) -> list[str]:
    if names is None:
        return [f"x{i + 1}" for i in range(n)]
    if isinstance(names, str) or not isinstance(names, Sequence):
        raise ShapeError(f"names: expected a sequence of {n} str, got {describe(names)}")
    out = list(names)
    if len(out) != n or not all(isinstance(s, str) for s in out):
        raise ShapeError(f"names: expected {n} str (one per state), got {describe(names)}")
    if len(set(out)) != n:
        raise ShapeError(f"names: expected {n} distinct names, got {out}")
    return out


def _time_index(index: Any, rows: int, extended: bool) -> pd.Index:
    """The row labels: ``index`` (of N or, for N+1 rows, N+1 labels), extended if needed."""
    import pandas as pd

    if index is None:
        return pd.RangeIndex(rows)
    if isinstance(index, pd.Series | pd.DataFrame):
        index = index.index
    if not isinstance(index, pd.Index):
        try:
            index = pd.Index(index)
        except Exception:
            raise ShapeError(f"index: expected a pandas Index, got {describe(index)}") from None
    if isinstance(index, pd.MultiIndex):
        raise ShapeError("index: expected the time index of one series, got a MultiIndex")
    if len(index) == rows:
        return index
    if not (extended and len(index) == rows - 1):
        need = f"{rows - 1} or {rows}" if extended else str(rows)
        raise ShapeError(f"index: expected {need} labels (the data's time index), got "
                         f"{len(index)}")
    step = _step(index)
    if step is None:
        raise ShapeError(f"index: cannot extend {type(index).__name__} by one period for the "
                         f"last prediction (it has no constant step); give {rows} labels")
    return index.append(pd.Index([index[-1] + step])).rename(index.name)


def _step(index: pd.Index) -> Any:
    """The constant step of an index, or None."""
    import pandas as pd

    if isinstance(index, pd.RangeIndex):
        return index.step
    if isinstance(index, pd.DatetimeIndex | pd.TimedeltaIndex) and index.freq is not None:
        return index.freq
    if len(index) < 2 or not (isinstance(index, pd.DatetimeIndex | pd.TimedeltaIndex)
                              or pd.api.types.is_numeric_dtype(index.dtype)):
        return None
    values = np.asarray(index)
    diffs = np.diff(values)
    if values.dtype.kind == "f":  # a grid such as 0.1 k, whose steps differ by round-off
        step = (values[-1] - values[0]) / (len(values) - 1)
        slack = 64 * np.finfo(np.float64).eps * float(np.max(np.abs(values)))
        if not (np.isfinite(step) and step > 0 and (np.abs(diffs - step) <= slack).all()):
            return None
        return step
    if not (diffs == diffs[0]).all() or not diffs[0] > diffs[0] * 0:
        return None
    return index[1] - index[0]


def on_grid(frame: Any, period: Any, *, hold: Any = ()) -> Any:
    """A time-stamped log on the regular sample grid: a missing time stamp becomes a row of NaN.

    The grid starts at the first time stamp and has one row every ``period`` up to the last.
    A row dropped from the log (a sample not recorded) becomes a missing sample, which every
    estimator skips; closing the rows up instead would shift the later samples in time.
    Inputs logged with the measurements can be kept over the gap with ``hold``.

    Parameters
    ----------
    frame : pandas DataFrame or Series
        Indexed by time: a DatetimeIndex, or numbers (seconds, sample counts, ...).
    period : pandas Timedelta, str, datetime.timedelta or number
        The sample time. For a DatetimeIndex a number is in seconds; for a numeric index it is
        in the index's units.
    hold : column label, sequence of labels, or True
        Columns (inputs, typically) whose value is held over a missing time stamp, as a
        zero-order hold keeps an input: a row added for a missing stamp takes them from the
        row before it (the estimators refuse a missing input). True holds every column (of a
        Series, its values). By default nothing is held.

    Returns
    -------
    pandas DataFrame or Series
        The same columns on the grid (integer columns become float where a row is added); a
        DatetimeIndex gets ``freq=period``.

    Raises
    ------
    DataError
        A time stamp duplicated, out of order, missing (NaT, NaN) or off the grid, naming the
        first of them.

    Examples
    --------
    >>> import pandas as pd, xhat
    >>> t = pd.to_datetime(["2024-01-01 00:00", "2024-01-01 00:01", "2024-01-01 00:03"])
    >>> xhat.on_grid(pd.Series([2.0, 2.1, 2.3], index=t), "1min").tolist()
    [2.0, 2.1, nan, 2.3]
    >>> log = pd.DataFrame({"y": [2.0, 2.1, 2.3], "u": [1.0, 0.5, 0.7]}, index=t)
    >>> xhat.on_grid(log, "1min", hold="u")["u"].tolist()
    [1.0, 0.5, 0.5, 0.7]
    """
    import pandas as pd

    if not isinstance(frame, pd.DataFrame | pd.Series):
        raise ShapeError(f"frame: expected a pandas DataFrame or Series, got {describe(frame)}")
    held = _held(frame, hold)
    index = frame.index
    if len(index) == 0:
        raise ShapeError("frame: expected at least one row, got none")
    if isinstance(index, pd.DatetimeIndex):
        step = _timedelta(period)
        ticks = index.asi8 if index.unit == "ns" else index.as_unit("ns").asi8
        offsets, bad, why = grid_positions(ticks, step.value, np.asarray(index.isna()))
    elif (pd.api.types.is_numeric_dtype(index.dtype) and not pd.api.types.is_bool_dtype(
            index.dtype) and not isinstance(index, pd.MultiIndex)):
        step = _number(period)
        t = np.asarray(index, dtype=np.float64)
        offsets, bad, why = grid_positions(t, step, np.isnan(t))
    else:
        raise ShapeError(f"frame: expected a DatetimeIndex or a numeric time index, got "
                         f"{type(index).__name__} of dtype {index.dtype}")
    if bad is not None:
        raise DataError(f"frame: time stamp {index[bad]} (row {bad}) "
                        + _reason(why, bad, period, index[0], index[bad - 1]))
    size = int(offsets[-1]) + 1
    try:
        out = frame.set_axis(pd.Index(offsets)).reindex(range(size))
        if held and size > len(offsets):
            added = np.setdiff1d(np.arange(size), offsets)
            before = offsets[np.searchsorted(offsets, added) - 1]  # the last row logged
            if isinstance(out, pd.Series):
                out.iloc[added] = out.iloc[before].to_numpy()
            else:
                cols = [out.columns.get_loc(c) for c in held]
                out.iloc[added, cols] = out.iloc[before, cols].to_numpy()
    except MemoryError:
        raise DataError(f"frame: the grid from {index[0]} to {index[-1]} every {period} has "
                        f"{size} rows, more than fit in memory") from None
    if isinstance(index, pd.DatetimeIndex):
        grid = pd.date_range(index[0], periods=size, freq=step, name=index.name)
    else:
        grid = pd.Index(index[0] + step * np.arange(size), name=index.name)
    return out.set_axis(grid)


def _held(frame: Any, hold: Any) -> list[Any]:
    """The columns to hold over missing time stamps (of a Series, ``[None]`` for its values)."""
    import pandas as pd

    if hold is True:
        return [None] if isinstance(frame, pd.Series) else list(frame.columns)
    if hold is False or (not isinstance(hold, str) and isinstance(hold, Sequence)
                         and not hold):
        return []
    if isinstance(frame, pd.Series):
        raise ShapeError(f"hold: a Series has no columns; expected True or False, got "
                         f"{describe(hold)}")
    labels = [hold] if isinstance(hold, str) or not isinstance(hold, Sequence) else list(hold)
    for label in labels:
        if label not in frame.columns:
            raise ShapeError(f"hold: no column {label!r}; the columns are "
                             f"{list(frame.columns)}")
    return labels


def _timedelta(period: Any) -> Any:
    import pandas as pd

    # before numbers: numpy's timedelta64 is registered as an integer
    if isinstance(period, str | datetime.timedelta | np.timedelta64 | pd.Timedelta):
        try:
            period = pd.Timedelta(period)
        except (ValueError, TypeError, OverflowError):
            raise ShapeError(f"period: expected a time span such as '1s' or '10min', got "
                             f"{period!r}") from None
    elif isinstance(period, numbers.Real) and not isinstance(period, bool):
        value = float(period)
        if not np.isfinite(value) or value <= 0:
            raise ShapeError(f"period: expected a positive time, got {period!r}")
        period = pd.Timedelta(seconds=value)
    else:
        raise ShapeError(f"period: expected a time span (pandas Timedelta, str such as '1s', "
                         f"or seconds), got {describe(period)}")
    if period is pd.NaT or period.value <= 0:
        raise ShapeError(f"period: expected a positive time span, got {period}")
    return period


def _number(period: Any) -> float:
    if (isinstance(period, bool | np.timedelta64) or not isinstance(period, numbers.Real)):
        raise ShapeError(f"period: expected a positive number (the index's units), got "
                         f"{describe(period)}")
    value = float(period)
    if not (np.isfinite(value) and value > 0):
        raise ShapeError(f"period: expected a positive number, got {period!r}")
    return value


def grid_positions(t: np.ndarray, step: Any,
                   missing: np.ndarray) -> tuple[np.ndarray, int | None, str]:
    """The grid positions of time stamps ``t`` on the grid ``t[0] + k step``, and the first
    stamp that is missing, off the grid, repeated or out of order (its row and which of
    "missing", "off", "repeat", "order"), or None.

    Integer stamps (nanoseconds, say) with an integer step are placed exactly; real ones up to
    the round-off of their own magnitude (``0.1 * 3`` is not ``0.3``).
    """
    if t.dtype.kind in "iu":
        rel = t - t[0]
        offsets, exact = rel // step, rel % step == 0
    else:
        with np.errstate(invalid="ignore", over="ignore"):
            k = np.rint((t - t[0]) / step)
            slack = 64 * np.finfo(np.float64).eps * np.maximum(np.abs(t), np.abs(t[0]) + step)
            exact = np.abs(t - (t[0] + k * step)) <= slack
        k[~np.isfinite(k)] = 0
        offsets = k.astype(np.int64)
    order = np.zeros(len(t), dtype=bool)
    order[1:] = np.diff(offsets) <= 0
    bad = missing | ~exact | order
    if missing[0] or not bad.any():
        return offsets, (0 if missing[0] else None), "missing"
    i = int(np.flatnonzero(bad)[0])
    if missing[i]:
        return offsets, i, "missing"
    if not exact[i]:
        return offsets, i, "off"
    return offsets, i, "repeat" if offsets[i] == offsets[i - 1] else "order"


def _reason(why: str, i: int, period: Any, first: Any, previous: Any) -> str:
    """The end of the message on a bad stamp at row ``i``."""
    if why == "missing":
        return "is missing"
    if why == "off":
        return f"is off the grid of period {period} that starts at {first}"
    if why == "repeat":
        return f"repeats row {i - 1}"
    return f"comes after the later {previous} (row {i - 1}); sort the rows by time"
