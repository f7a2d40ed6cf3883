"""Records (CSV with a header, MATLAB ``.mat``) and estimates (CSV): the files xhat reads and
writes for a user, as :class:`Record` and arrays.

This module is the public face; each idea under it has its own module:

- ``xhat._files``: files written whole or not at all (:func:`atomic_write`, which the model files
  and pictures use too) and read only when they are regular files of at most
  :data:`MAX_RECORD_BYTES` (a record) or :data:`xhat.modelfile.MAX_MODEL_BYTES` (a model);
- ``xhat._numbers``: numbers are ASCII decimal (``12``, ``-1.5e3``, ``nan``): ``float()`` alone
  would also take ``1_000``, ``١٢`` or ``１２``;
- ``xhat._columns``, ``xhat._csvtable``: the columns ``u1.. x1.. y1..`` and a CSV record's table;
- ``xhat._timegrid``: a CSV record's time column and the grid of its samples;
- ``xhat._matrecord``: a record's variables in a MATLAB file, which the private module
  ``xhat._matfile`` parses (not ``scipy.io.loadmat``, which can crash the interpreter on a
  corrupt file).

The record readers never raise anything but a :class:`~xhat.DataError` for a bad file, whatever
its bytes. Every message names the file and, where there is one, the line and the column (in a
MATLAB file, the variable, row and column). Model files (JSON) are :mod:`xhat.modelfile`.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

# The private names imported "as" themselves are kept here for the command line and the model
# files, which take them from this module.
from ._columns import _HOLD_HINT, _columns, _held
from ._csvtable import _csv_table
from ._files import _decode as _decode
from ._files import _kind as _kind
from ._files import _output_target as _output_target
from ._files import _read_bytes, atomic_write, write_json
from ._matfile import _brief as _brief
from ._matfile import _mat_matrix, _mat_variables, _quote
from ._matrecord import _input_variables, _mat_check, _read_mat
from ._numbers import _decimal as _decimal
from ._numbers import _hint as _hint
from ._timegrid import _on_grid
from .exceptions import DataError, ShapeError

__all__ = [
    "Record",
    "atomic_write",
    "estimate_format",
    "read_inputs",
    "read_record",
    "write_estimates",
    "write_json",
    "write_record",
]

MAX_RECORD_BYTES = 2 << 30  # largest record (CSV or MATLAB) or input file read (2 GiB)


@dataclass(frozen=True, eq=False)
class Record:
    """A measured or simulated record, time-major.

    Attributes
    ----------
    u : (N, m) array
        Inputs, finite; ``(N, 0)`` for a record without inputs.
    y : (N, p) array
        Measurements; NaN marks a missing one.
    x : (N, n) array or None
        True states when known (simulated data).
    lines : (N,) int array or None
        The line of the CSV file each sample was read from, for messages (0 for a sample no
        line holds: a missing time stamp); None otherwise.
    times : tuple of N + 1 str, or None
        Read with a time column: the time of each sample on the grid, then of the sample one
        period after the last (where the prediction ``x(N|N-1)`` is), in the column's notation
        (see :func:`read_record`); None otherwise.
    """

    u: np.ndarray
    y: np.ndarray
    x: np.ndarray | None = None
    lines: np.ndarray | None = None
    times: tuple[str, ...] | None = None

    def locate(self, k: int) -> str:
        """Where sample ``k`` came from: ``"line 7"`` of a CSV file, else ``"row 6"``."""
        if self.lines is not None:
            if self.lines[k] == 0:  # put on the grid for a missing time stamp
                return f"sample {k} (a missing time stamp)"
            return f"line {int(self.lines[k])}"
        return f"row {k + 1}"


def _cell(value: float) -> str:
    return "" if np.isnan(value) else repr(float(value))


def _record_arrays(record: Record) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    if not isinstance(record, Record):
        raise ShapeError(f"record: expected an xhat.io.Record, got {type(record).__name__}")
    y = np.asarray(record.y, dtype=float)
    u = np.asarray(record.u, dtype=float)
    x = None if record.x is None else np.asarray(record.x, dtype=float)
    for name, arr in (("y", y), ("u", u), ("x", x)):
        if arr is not None and (arr.ndim != 2 or arr.shape[0] != y.shape[0]):
            raise ShapeError(f"record.{name}: expected a 2-D array with {y.shape[0]} rows, got "
                             f"shape {arr.shape}")
    return u, y, x


def write_record(path: str | os.PathLike[str], record: Record) -> Path:
    """Write a record atomically: CSV with columns ``u1.. x1.. y1..`` (x only when known), or,
    for a name ending in ``.mat``, a MATLAB file with variables ``u``, ``y`` (and ``x``).

    Missing measurements are empty CSV cells (NaN in a MATLAB file). Numbers are written with
    all their digits, so reading the file back gives the same floats.

    Parameters
    ----------
    path : path-like
    record : Record

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> import numpy as np, tempfile, os, xhat.io as xio
    >>> rec = xio.Record(u=np.ones((2, 1)), y=np.array([[1.5], [np.nan]]))
    >>> path = xio.write_record(os.path.join(tempfile.mkdtemp(), "d.csv"), rec)
    >>> bool(np.isnan(xio.read_record(path).y[1, 0]))
    True
    """
    u, y, x = _record_arrays(record)
    if Path(path).suffix.lower() == ".mat":
        import scipy.io

        arrays = {"u": u, "y": y} | ({} if x is None else {"x": x})
        return atomic_write(path, lambda fh: scipy.io.savemat(fh, arrays), binary=True)
    parts = [a for a in (u, x, y) if a is not None]
    header = _columns("u", u) + _columns("x", x) + _columns("y", y)
    table = np.hstack(parts)

    def write(fh: Any) -> None:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for row in table:
            w.writerow([_cell(v) for v in row])

    return atomic_write(path, write)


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
def read_record(path: str | os.PathLike[str], *, n: int | None = None,
                m: int | None = None, p: int | None = None, time: str | None = None,
                period: float | None = None, hold_inputs: bool = False) -> Record:
    """Read a record from CSV (header ``u1.. x1.. y1..``) or a MATLAB ``.mat`` file.

    CSV: one header line naming the columns ``u1..um`` (inputs, optional), ``x1..xn`` (true
    states, optional) and ``y1..yp`` (measurements), each group numbered from 1 in order
    (groups may come in any order), then one line per sample. An empty cell or ``nan`` is a
    missing measurement; inputs (unless held, see ``hold_inputs``) and true states must
    be finite. Blank lines are skipped.

    MATLAB (v4, v6, v7; not v7.3): either variables ``u``, ``y`` (and ``x``), one row per sample
    (a row vector is read as a series), or the lab's single matrix ``data = [u x y]`` (or
    ``[u y]``), split by the sizes ``n``, ``m``, ``p`` (default 1 each). Other variables are
    not decoded, and no more than ``xhat._matfile.MAX_MAT_BYTES`` are inflated in all.

    The file must be a regular file (not a device or a FIFO) of at most
    :data:`MAX_RECORD_BYTES`; CSV numbers are ASCII decimal.

    Parameters
    ----------
    path : path-like
    n, m, p : int, optional
        States, inputs and outputs of the model the record is for; they split a ``data``
        matrix and decide how a MATLAB row vector is read.
    time, period : str and float, optional
        A CSV column of time stamps (seconds, or ISO 8601 date-times such as
        ``2024-05-01T08:00:00.250``) and the sample time in seconds: the rows are put on the
        grid that starts at the first stamp, one sample every ``period``. A missing stamp is a
        sample without measurements (its ``y`` NaN, its ``lines`` entry 0; inputs cannot be
        missing unless held); a stamp off the grid, repeated, out of order or empty is an
        error. The record's ``times`` are then the grid's times, one more than the samples
        (the last is one period after the last sample), in the column's notation: a sample
        that has a line keeps that line's stamp (a number as the shortest text that reads
        back as the same float, a date-time as written), and any other gets the grid time
        ``first + k * period`` computed in decimal, a number written the same way, a
        date-time in the form and with the UTC offset of the stamp of the line before it
        (more digits only if its time needs them; an ISO form other than calendar dates
        with hours, minutes, seconds and an offset ``Z``, ``+hh:mm``, ``+hhmm`` or ``+hh``,
        extended or basic, such as a week date, gets the extended form).
    hold_inputs : bool
        A missing input (an empty or ``nan`` CSV cell, a NaN in a MATLAB file) keeps the last
        value given before it for that input, as a zero-order hold does, and with ``time`` a
        missing time stamp keeps the inputs of the line before it (otherwise either is an
        error). A missing input in the first sample is an error: there is nothing to hold.

    Returns
    -------
    Record
        With equal numbers of rows in ``u``, ``y`` and ``x``.

    Raises
    ------
    DataError
        For any unusable file, naming the file and the line and column (CSV) or the variable,
        row and column (MATLAB) of the problem.

    Examples
    --------
    >>> import os, tempfile, xhat.io as xio
    >>> path = os.path.join(tempfile.mkdtemp(), "d.csv")
    >>> with open(path, "w") as fh:
    ...     _ = fh.write("u1,y1\\n1,1.5\\n1,\\n")
    >>> rec = xio.read_record(path)
    >>> rec.u.shape, rec.y[:, 0].tolist(), rec.locate(1)
    ((2, 1), [1.5, nan], 'line 3')
    >>> with open(path, "w") as fh:
    ...     _ = fh.write("u1,y1\\n1,1.5\\n,1.6\\n")
    >>> xio.read_record(path, hold_inputs=True).u[:, 0].tolist()
    [1.0, 1.0]
    >>> with open(path, "w") as fh:
    ...     _ = fh.write("t,y1\\n0.0,1.5\\n0.5,1.6\\n1.5,1.8\\n")
    >>> rec = xio.read_record(path, time="t", period=0.5)
    >>> rec.y[:, 0].tolist(), rec.times
    ([1.5, 1.6, nan, 1.8], ('0.0', '0.5', '1.0', '1.5', '2.0'))
    """
    src = Path(path)
    if time is not None and src.suffix.lower() == ".mat":
        raise DataError(f"{src}: a time column applies to a CSV record, not a MATLAB file")
    raw = _read_bytes(src, "data", MAX_RECORD_BYTES)
    if src.suffix.lower() == ".mat":
        u, y, x = _read_mat(src, raw, n=n, m=m, p=p, hold=hold_inputs)
        return Record(u=u, y=y, x=x)
    table = _csv_table(src, raw, need="y", time=time, missing_inputs=hold_inputs,
                       hint=_HOLD_HINT)
    u, x, y = (table.columns[k] for k in "uxy")
    assert y is not None  # _csv_table checked
    record = Record(u=u if u is not None else np.zeros((y.shape[0], 0)), y=y, x=x,
                    lines=table.lines)
    if time is not None:
        if period is None or not (math.isfinite(period) and period > 0):
            raise DataError(f"{src}: the time column {_quote(time)} needs a positive sample "
                            f"time, got {period!r}")
        assert table.times is not None
        record = _on_grid(src, record, time, table.times, period, hold_inputs)
    if not hold_inputs:
        return record
    # Held on the grid, after its checks: its first sample is the earliest line, and a gap's
    # inputs are those of the line before it, missing cells and all, then filled alike.
    lines = record.lines
    assert lines is not None
    return replace(record, u=_held(record.u, lambda j: f"{src}: line {int(lines[0])}, column "
                                                       f"{table.u_names[j]!r}"))



def read_inputs(path: str | os.PathLike[str], *, m: int | None = None) -> np.ndarray:
    """Read an input sequence ``u`` (N, m): the ``u1..um`` columns of a CSV file (any ``x``,
    ``y`` columns are checked and ignored), or a MATLAB file's variable ``u`` (else the first
    ``m`` columns of ``data``).

    Parameters
    ----------
    path : path-like
    m : int, optional
        The number of inputs expected; a file with another number is an error.

    Returns
    -------
    (N, m) array
        Finite values.

    Raises
    ------
    DataError
        Naming the file, line and column.

    Examples
    --------
    >>> import os, tempfile, xhat.io as xio
    >>> path = os.path.join(tempfile.mkdtemp(), "u.csv")
    >>> with open(path, "w") as fh:
    ...     _ = fh.write("u1,u2\\n1,0\\n1,0.5\\n")
    >>> xio.read_inputs(path, m=2).tolist()
    [[1.0, 0.0], [1.0, 0.5]]
    """
    src = Path(path)
    raw = _read_bytes(src, "input", MAX_RECORD_BYTES)
    if src.suffix.lower() == ".mat":
        variables = _mat_variables(src, raw, _input_variables)
        if "u" in variables:
            u = _mat_matrix(src, variables, "u", m)
            name, labels = "u", _columns("u", u)
        elif "data" in variables:
            data = _mat_matrix(src, variables, "data", None, series=False)
            u = data[:, :1 if m is None else m]
            name, labels = "data", _columns("u", u)
        else:
            raise DataError(f"{src}: expected a variable 'u' (or 'data' = [u ...]); found "
                            f"{', '.join(repr(k) for k in sorted(variables)) or 'none'}")
        if u.size == 0:
            raise DataError(f"{src}: variable {name!r} holds no inputs (shape {u.shape})")
        _mat_check(src, name, u, labels)
        where = f"variable {name!r}"
    else:
        table = _csv_table(src, raw, need="u")
        u = table.columns["u"]
        assert u is not None  # _csv_table checked
        where = f"line {table.header_line}"
    if m is not None and u.shape[1] != m:
        raise DataError(f"{src}: {where}: {u.shape[1]} input column(s), expected m = {m}")
    return u
