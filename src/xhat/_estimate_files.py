"""Estimates written to a file: CSV, MATLAB ``.mat``, JSON or Parquet by the name's extension,
whole or not at all. :mod:`xhat.io` is the public face (``write_estimates``,
``estimate_format``); the command line's ``xhat estimate`` writes its extra columns (gains,
covariances, innovations) through :func:`write_csv_table` and the same writers.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

import numpy as np

from ._files import atomic_write
from .exceptions import DataError, ShapeError


def _cell(value: float) -> str:
    return "" if np.isnan(value) else repr(float(value))


FORMATS = (".csv", ".mat", ".json", ".parquet")  # what write_estimates writes, by extension


def _estimate_columns(n: int, bounds: bool) -> list[str]:
    """The columns :func:`write_estimates` writes after any time column."""
    prefixes = ("xhat", "lower", "upper") if bounds else ("xhat",)
    return ["k", *(f"{prefix}{i + 1}" for prefix in prefixes for i in range(n))]


def _group_columns(name: str, arr: np.ndarray) -> list[str]:
    """``e1..ep`` for a (K, p) group, ``L1_1, L1_2, ..`` (row-major) for a (K, n, p) one."""
    if arr.ndim == 2:
        return [f"{name}{i + 1}" for i in range(arr.shape[1])]
    return [f"{name}{i + 1}_{j + 1}" for i in range(arr.shape[1]) for j in range(arr.shape[2])]


def estimate_format(path: str | os.PathLike[str]) -> str:
    """The format :func:`write_estimates` writes to ``path``, by its extension: ``".csv"`` (also
    for a name without one, such as ``/dev/stdout``), ``".mat"``, ``".json"`` or
    ``".parquet"``.

    Raises
    ------
    DataError
        For any other extension (``est.png``), naming the ones known.

    Examples
    --------
    >>> from xhat.io import estimate_format
    >>> estimate_format("est.MAT"), estimate_format("/dev/stdout")
    ('.mat', '.csv')
    """
    suffix = Path(path).suffix.lower()
    if suffix == "":
        return ".csv"
    if suffix not in FORMATS:
        raise DataError(f"{path}: unknown output format {suffix!r}; expected a name ending in "
                        f"{', '.join(FORMATS[:-1])} or {FORMATS[-1]}")
    return suffix


def write_estimates(path: str | os.PathLike[str], means: Any, lower: Any = None,
                    upper: Any = None, *, times: Any = None, time_column: str = "t",
                    extra: dict[str, Any] | None = None) -> Path:
    """Write estimates, atomically, in the format of the file name's extension.

    CSV (``.csv``, or no extension): columns ``k, xhat1..xhatn`` (and ``lower1..n,
    upper1..n``), after a column ``time_column`` of ``times`` when they are given, then the
    columns of ``extra``; a missing value is an empty cell. Parquet (``.parquet``, needs
    pyarrow): the same columns, a missing value null. MATLAB (``.mat``, readable by ``load``):
    one variable per group, ``k`` (K, 1), ``xhat`` (K, n), ``lower``, ``upper``, each ``extra``
    array as it is (a 3-D one stays 3-D) and ``times`` as a cell array of strings under the
    name ``time_column`` (``t`` when that is no MATLAB name); NaN for a missing value. JSON
    (``.json``): an object with ``columns`` (the CSV header) and the same groups as nested
    lists, null for a missing value.

    Parameters
    ----------
    path : path-like
    means : (K, n) array_like
        ``xhat[k]`` for ``k = 0..K-1``.
    lower, upper : (K, n) array_like, optional
        Confidence bounds, both or neither.
    times : sequence of K str, optional
        The time of each row, written as given (``str`` of each item): a record's
        :attr:`Record.times`, say.
    time_column : str
        The name of the time column (with ``times`` only); it may not be one of the others.
    extra : dict of str to array_like, optional
        More groups of columns, each (K, a) (columns ``name1..a``) or (K, a, b) (columns
        ``name1_1, name1_2, ..``, row-major): gains, covariances, innovations.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ShapeError
        For arrays, or ``times``, of the wrong shape or length.
    DataError
        For a ``time_column`` that is the name of another column, an unknown extension, or
        ``.parquet`` without pyarrow installed.

    Examples
    --------
    >>> import numpy as np, tempfile, os, xhat.io as xio
    >>> path = xio.write_estimates(os.path.join(tempfile.mkdtemp(), "e.csv"), np.ones((2, 1)),
    ...                            np.zeros((2, 1)), np.full((2, 1), 2.0))
    >>> path.read_text().splitlines()[:2]
    ['k,xhat1,lower1,upper1', '0,1.0,0.0,2.0']
    >>> path = xio.write_estimates(path, np.ones((2, 1)), times=["0.5", "0.75"])
    >>> path.read_text().splitlines()
    ['t,k,xhat1', '0.5,0,1.0', '0.75,1,1.0']
    >>> import scipy.io
    >>> mat = xio.write_estimates(path.with_suffix(".mat"), np.ones((2, 1)),
    ...                           extra={"e": [[0.5], [np.nan]]})
    >>> scipy.io.loadmat(mat)["e"].shape
    (2, 1)
    """
    kind = estimate_format(path)
    header, stamps, groups = _estimate_table(means, lower, upper, times, time_column, extra)
    if kind == ".mat":
        return _write_mat(path, groups, stamps, time_column)
    if kind == ".json":
        return _write_json_table(path, header, groups, stamps, time_column)
    if kind == ".parquet":
        return _write_parquet(path, header, groups, stamps)
    return atomic_write(path, lambda fh: write_csv_table(fh, header, groups, stamps))


def _estimate_table(means: Any, lower: Any, upper: Any, times: Any, time_column: str,
                    extra: dict[str, Any] | None
                    ) -> tuple[list[str], list[str] | None, dict[str, np.ndarray]]:
    """The header, the time stamps (or None) and the groups ``k, xhat, lower, upper, ..``."""
    xs = np.asarray(means, dtype=float)
    if xs.ndim != 2:
        raise ShapeError(f"means: expected a 2-D array (K, n), got shape {xs.shape}")
    if (lower is None) != (upper is None):
        raise ShapeError("lower, upper: expected both or neither")
    bounds = [] if lower is None else [np.asarray(lower, float), np.asarray(upper, float)]
    for name, arr in zip(("lower", "upper"), bounds, strict=False):
        if arr.shape != xs.shape:
            raise ShapeError(f"Incompatible dimensions of {name}: expected {xs.shape} but found "
                             f"{arr.shape}")
    header = _estimate_columns(xs.shape[1], bool(bounds))
    stamps: list[str] = []
    if times is not None:
        if isinstance(times, str) or not hasattr(times, "__len__"):
            raise ShapeError(f"times: expected a sequence of {len(xs)} time stamps, one per row "
                             f"of means, got {type(times).__name__}")
        stamps = [str(s) for s in times]
        if len(stamps) != len(xs):
            raise ShapeError(f"times: expected {len(xs)} time stamps, one per row of means, "
                             f"got {len(stamps)}")
        if not isinstance(time_column, str) or time_column in header:
            raise DataError(f"time_column: expected the name of a column other than "
                            f"{', '.join(header)}, got {time_column!r}")
        header = [time_column, *header]
    groups = {"k": np.arange(len(xs))[:, None], "xhat": xs}
    if bounds:
        groups["lower"], groups["upper"] = bounds
    for name, value in (extra or {}).items():
        arr = np.asarray(value, dtype=float)
        if arr.ndim not in (2, 3) or arr.shape[0] != len(xs):
            raise ShapeError(f"extra[{name!r}]: expected {len(xs)} rows, one per row of means, "
                             f"of a 2-D or 3-D array, got shape {arr.shape}")
        if name in groups or any(c in header for c in _group_columns(name, arr)):
            raise ShapeError(f"extra[{name!r}]: the name of columns the table has already")
        header += _group_columns(name, arr)
        groups[name] = arr
    return header, (stamps if times is not None else None), groups


def _flat(groups: dict[str, np.ndarray]) -> np.ndarray:
    """The groups after ``k`` side by side, (K, columns)."""
    return np.hstack([a.reshape(len(a), -1) for name, a in groups.items() if name != "k"])


def write_csv_table(fh: Any, header: list[str], groups: dict[str, np.ndarray],
                    stamps: list[str] | None) -> None:
    """The CSV text of an estimate table on the text stream ``fh`` (a file, or stdout)."""
    w = csv.writer(fh, lineterminator="\n")
    w.writerow(header)
    table = _flat(groups)
    for k, row in enumerate(table):
        cells = [k, *(_cell(v) for v in row)]
        w.writerow(cells if stamps is None else [stamps[k], *cells])


def _write_mat(path: str | os.PathLike[str], groups: dict[str, np.ndarray],
               stamps: list[str] | None, time_column: str) -> Path:
    import scipy.io

    arrays: dict[str, Any] = dict(groups)
    if stamps is not None:
        name = time_column if time_column.isidentifier() and time_column.isascii() else "t"
        cells = np.empty((len(stamps), 1), dtype=object)
        cells[:, 0] = stamps  # a cell array of strings, MATLAB's column of text
        arrays[name] = cells
    return atomic_write(path, lambda fh: scipy.io.savemat(fh, arrays), binary=True)


def _json_values(arr: np.ndarray) -> Any:
    return np.where(np.isnan(arr), None, arr).tolist() if arr.dtype.kind == "f" else arr.tolist()


def _write_json_table(path: str | os.PathLike[str], header: list[str],
                      groups: dict[str, np.ndarray], stamps: list[str] | None,
                      time_column: str) -> Path:
    import json

    obj: dict[str, Any] = {"columns": header}
    if stamps is not None:
        obj[time_column] = stamps
    obj["k"] = groups["k"][:, 0].tolist()
    for name, arr in groups.items():
        if name != "k":
            obj[name] = _json_values(arr)
    return atomic_write(path, lambda fh: fh.write(json.dumps(obj) + "\n"))


def _write_parquet(path: str | os.PathLike[str], header: list[str],
                   groups: dict[str, np.ndarray], stamps: list[str] | None) -> Path:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise DataError(f"{path}: writing Parquet needs pyarrow, which is not installed "
                        "(pip install pyarrow), or give a .csv, .mat or .json name") from None
    table = _flat(groups)
    columns: list[Any] = [] if stamps is None else [pa.array(stamps, pa.string())]
    columns.append(pa.array(groups["k"][:, 0], pa.int64()))
    columns += [pa.array(table[:, j], pa.float64(), mask=np.isnan(table[:, j]))
                for j in range(table.shape[1])]
    out = pa.Table.from_arrays(columns, names=header)
    return atomic_write(path, lambda fh: pq.write_table(out, fh), binary=True)


# -------------------------------------------------------------------------- reading: records
