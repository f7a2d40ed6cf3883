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
  corrupt file);
- ``xhat._estimate_files``: estimates written as CSV, ``.mat``, JSON or Parquet
  (:func:`write_estimates`, :func:`estimate_format`).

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
from ._estimate_files import FORMATS as FORMATS
from ._estimate_files import _cell, estimate_format, write_estimates
from ._estimate_files import _estimate_columns as _estimate_columns
from ._estimate_files import _estimate_table as _estimate_table
from ._estimate_files import write_csv_table as write_csv_table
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
