"""Files: records (CSV with a header, MATLAB ``.mat``) and estimates (CSV).

Outputs are written whole or not at all: to a temporary file beside the target, flushed, then
renamed over it (:func:`atomic_write`, which the model files and pictures use too). A symbolic
link is followed (the file it points to is replaced, not the link); a character device or a FIFO
(``/dev/null``, ``/dev/stdout``, a named pipe) is written through, once the content is complete;
anything else that is not a regular file is refused.

The readers read only regular files, of at most :data:`MAX_RECORD_BYTES` (a record) and
:data:`xhat.modelfile.MAX_MODEL_BYTES` (a model): a device (``/dev/zero``), a FIFO or a larger
file is refused before it is read. Numbers are ASCII decimal (``12``, ``-1.5e3``, ``nan``):
``float()`` alone would also take ``1_000``, ``١٢`` or ``１２``. The record readers never raise
anything but a :class:`~xhat.DataError` for a bad file, whatever its bytes. Every message names
the file and, where there is one, the line and the column (in a MATLAB file, the variable, row
and column).

MATLAB files are parsed by the private module ``xhat._matfile`` (not by ``scipy.io.loadmat``,
which can crash the interpreter on a corrupt file); this module makes records of their
variables. Model files (JSON) are :mod:`xhat.modelfile`.
"""

from __future__ import annotations

import codecs
import csv
import io as _io
import json
import math
import os
import re
import shutil
import stat
import string
import tempfile
from collections.abc import Callable, Collection
from dataclasses import dataclass, replace
from decimal import Decimal, localcontext
from pathlib import Path
from typing import Any

import numpy as np

from ._matfile import _brief, _mat_matrix, _mat_variables, _quote
from ._validate import hold_missing
from .exceptions import DataError, ShapeError

__all__ = [
    "Record",
    "atomic_write",
    "read_inputs",
    "read_record",
    "write_estimates",
    "write_json",
    "write_record",
]

MAX_RECORD_BYTES = 2 << 30  # largest record (CSV or MATLAB) or input file read (2 GiB)
_SPOOL_BYTES = 1 << 24  # output for a device or FIFO is held in memory up to this, then on disk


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


# ----------------------------------------------------------------------------------- writing
def _new_file_mode(target: Path) -> int:
    """The permissions of the file being replaced, else what the umask gives a new file."""
    try:
        return stat.S_IMODE(target.stat().st_mode)
    except OSError:
        umask = os.umask(0o022)
        os.umask(umask)
        return 0o666 & ~umask


_KINDS = ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    """What kind of file ``mode`` (``st_mode``) is, for a message."""
    return next((name for test, name in _KINDS if test(mode)), "an unknown kind of file")


def _is_stream(mode: int) -> bool:
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


def _output_target(path: str | os.PathLike[str]) -> tuple[Path, bool]:
    """Where an output named ``path`` goes, and whether it is a stream (a character device or
    a FIFO, written through) rather than a file (replaced by a rename).

    A symbolic link resolves to the file it points to, which is what gets replaced; a missing
    file is a new regular file. Anything else (a directory, a block device, a socket) is a
    :class:`~xhat.DataError`. Other failures of ``stat`` (a loop of links, no permission) are
    the ``OSError`` itself.
    """
    target = Path(path)
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        return Path(os.path.realpath(target)), False
    except ValueError as exc:  # a NUL byte in the name
        raise DataError(f"{target!r}: not a usable file name ({exc})") from None
    if stat.S_ISREG(mode):
        return Path(os.path.realpath(target)), False
    if _is_stream(mode):
        return target, True
    raise DataError(f"{target}: is {_kind(mode)}; expected a file name")


def _write_through(target: Path, write: Callable[[Any], None], binary: bool) -> None:
    """Complete the content first (so that a failing ``write`` sends nothing, and writers that
    seek, such as ``scipy.io.savemat``, work), then copy it to the device or FIFO. Opening a
    FIFO waits for a reader, as a shell redirection does."""
    with tempfile.SpooledTemporaryFile(max_size=_SPOOL_BYTES) as spool:
        if binary:
            write(spool)
        else:
            text = _io.TextIOWrapper(spool, encoding="utf-8", newline="")
            try:
                write(text)
            finally:
                text.detach()  # flushes; the spool stays open
        spool.seek(0)
        fd = os.open(target, os.O_WRONLY | os.O_NOCTTY | os.O_CLOEXEC)
        with open(fd, "wb") as out:
            mode = os.fstat(fd).st_mode
            if not _is_stream(mode):  # replaced since it was looked at
                raise DataError(f"{target}: is now {_kind(mode)}; not written")
            shutil.copyfileobj(spool, out, 1 << 20)


def atomic_write(path: str | os.PathLike[str], write: Callable[[Any], None], *,
                 binary: bool = False) -> Path:
    """Write a file through ``write(handle)`` so that it appears whole or not at all.

    The content goes to a temporary file beside the target, is flushed to disk and renamed over
    the target. If ``write`` raises (or the process is interrupted), the temporary file is
    removed, the target is left as it was, and the exception propagates. A replaced file keeps
    its permissions; a new one gets those the umask allows. A symbolic link is followed: the
    file it points to is replaced, the link stays. A character device or a FIFO (``/dev/null``,
    ``/dev/stdout``, a named pipe) is written through, with no rename, once ``write`` has
    finished; a write error there (``/dev/full``) is an ``OSError``.

    Parameters
    ----------
    path : path-like
        The target; missing parent folders are created.
    write : callable
        Called with the open handle (text, UTF-8, ``newline=""``; or binary).
    binary : bool
        Open the handle in binary mode.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    DataError
        When ``path`` is a directory, a block device or a socket.
    OSError
        When the file cannot be written.

    Examples
    --------
    >>> import os, tempfile, xhat.io as xio
    >>> target = os.path.join(tempfile.mkdtemp(), "note.txt")
    >>> xio.atomic_write(target, lambda fh: fh.write("whole")).read_text()
    'whole'
    """
    target, stream = _output_target(path)
    if stream:
        _write_through(target, write, binary)
        return Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    mode = _new_file_mode(target)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name[:100]}.", suffix=".tmp",
                                   dir=target.parent)
        options: dict[str, Any] = {} if binary else {"newline": "", "encoding": "utf-8"}
        with os.fdopen(fd, "wb" if binary else "w", **options) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return Path(path)


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically.

    Parameters
    ----------
    path : path-like
    obj : JSON-serializable object

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> import json, os, tempfile, xhat.io as xio
    >>> path = xio.write_json(os.path.join(tempfile.mkdtemp(), "s.json"), {"L": 0.3981})
    >>> json.loads(path.read_text())
    {'L': 0.3981}
    """
    return atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=2) + "\n"))


def _columns(prefix: str, arr: np.ndarray | None) -> list[str]:
    if arr is None:
        return []
    return [f"{prefix}{i + 1}" for i in range(arr.shape[1])]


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


def _estimate_columns(n: int, bounds: bool) -> list[str]:
    """The columns :func:`write_estimates` writes after any time column."""
    prefixes = ("xhat", "lower", "upper") if bounds else ("xhat",)
    return ["k", *(f"{prefix}{i + 1}" for prefix in prefixes for i in range(n))]


def write_estimates(path: str | os.PathLike[str], means: Any, lower: Any = None,
                    upper: Any = None, *, times: Any = None, time_column: str = "t") -> Path:
    """Write estimates as CSV with columns ``k, xhat1..xhatn`` (and ``lower1..n, upper1..n``),
    after a column ``time_column`` of ``times`` when they are given.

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

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ShapeError
        For arrays, or ``times``, of the wrong shape or length.
    DataError
        For a ``time_column`` that is the name of another column.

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
    """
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
    table = np.hstack([xs, *bounds])

    def write(fh: Any) -> None:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        if times is None:
            for k, row in enumerate(table):
                w.writerow([k, *(_cell(v) for v in row)])
        else:
            for k, (stamp, row) in enumerate(zip(stamps, table, strict=True)):
                w.writerow([stamp, k, *(_cell(v) for v in row)])

    return atomic_write(path, write)


# ------------------------------------------------------------------------- reading: common
def _size(count: int) -> str:
    return f"{count / 2**30:g} GiB" if count >= 2**30 else f"{count / 2**20:g} MiB"


def _check_input(src: Path, what: str, info: os.stat_result, limit: int) -> None:
    a = "an" if what[0] in "aeiou" else "a"
    if stat.S_ISDIR(info.st_mode):
        raise DataError(f"{src}: is a directory, not {a} {what} file")
    if not stat.S_ISREG(info.st_mode):
        raise DataError(f"{src}: is {_kind(info.st_mode)}, not {a} {what} file; xhat reads "
                        "regular files only (save it to a file first)")
    if info.st_size > limit:
        raise DataError(f"{src}: the {what} file has {info.st_size} bytes; xhat reads at most "
                        f"{limit} ({_size(limit)})")


def _read_at_most(fh: Any, size: int, limit: int) -> bytes:
    """At most ``limit + 1`` bytes: the ``size`` the file has at once, then, should it grow
    meanwhile, in pieces."""
    chunks, total, ask = [], 0, min(size, limit) + 1
    while total <= limit:
        ask = min(ask, limit + 1 - total)
        chunk = fh.read(ask)
        chunks.append(chunk)
        total += len(chunk)
        if len(chunk) < ask:  # the end of the file
            break
        ask = 1 << 24
    return b"".join(chunks)


def _unreadable(src: Path, what: str, exc: OSError) -> DataError:
    if isinstance(exc, FileNotFoundError):
        return DataError(f"{src}: no such {what} file")
    return DataError(f"{src}: cannot read the {what} file ({exc.strerror or exc})")


def _read_bytes(src: Path, what: str, limit: int) -> bytes:
    """The content of a regular file of at most ``limit`` bytes, else a DataError naming it.

    A device or a FIFO is refused before it is opened (``/dev/zero`` never ends; a FIFO without
    a writer would block), and it is opened without blocking and checked again, in case it was
    replaced in between; no more than ``limit + 1`` bytes are read, even from a growing file.
    """
    try:
        info = os.stat(src)
    except OSError as exc:
        raise _unreadable(src, what, exc) from None
    except ValueError as exc:  # a NUL byte in the name
        raise DataError(f"{src!r}: not a usable file name ({exc})") from None
    _check_input(src, what, info, limit)
    try:
        fh = open(os.open(src, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC), "rb")
    except OSError as exc:
        raise _unreadable(src, what, exc) from None
    with fh:
        info = os.fstat(fh.fileno())
        _check_input(src, what, info, limit)
        try:
            raw = _read_at_most(fh, info.st_size, limit)
        except OSError as exc:
            raise _unreadable(src, what, exc) from None
    if len(raw) > limit:
        raise DataError(f"{src}: the {what} file has more than {limit} bytes; xhat reads at "
                        f"most {limit} ({_size(limit)})")
    return raw


def _decode(src: Path, raw: bytes) -> str:
    """UTF-8 text (a byte-order mark is dropped), or a DataError naming the line."""
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise DataError(f"{src}: the file is UTF-16 (or UTF-32) text; save it as UTF-8")
    nul = raw.find(b"\0")
    if nul >= 0:
        line = raw.count(b"\n", 0, nul) + 1
        raise DataError(f"{src}: line {line}: a NUL byte; this is a binary file, not text")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise DataError(f"{src}: line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x}); "
                        "save the file as UTF-8") from None


# --------------------------------------------------------------------------------- numbers
# ASCII decimal numbers, as the CSV readers and the command line's options take them. float() and
# int() alone also take "1_000", other scripts' digits ("١٢", "１２") and Unicode spaces: a
# number written so is a mistake (or a different number) to refuse, not to guess.
_SPACES = string.whitespace
_DECIMAL = re.compile(r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:e[+-]?[0-9]+)?|nan|inf(?:inity)?)",
                      re.ASCII | re.IGNORECASE)
_INTEGER = re.compile(r"[+-]?[0-9]{1,4000}", re.ASCII)
_DIGITS_HINT = "numbers are written with the ASCII digits 0-9, without '_' separators"


def _decimal(text: str, *, integer: bool = False) -> float | int:
    """The ASCII decimal number ``text`` (blanks around it allowed) as a float, or with
    ``integer`` as an int; else ``ValueError``, whose message is a hint for the user when the
    text looks like a number in another notation (and empty otherwise)."""
    core = text.strip(_SPACES)
    if (_INTEGER if integer else _DECIMAL).fullmatch(core):
        return int(core) if integer else float(core)
    foreign = not core.isascii() or "_" in core
    raise ValueError(_DIGITS_HINT if foreign else "")


def _hint(exc: ValueError) -> str:
    return f" ({exc})" if str(exc) else ""


# ----------------------------------------------------------------------------- reading: CSV
_COLUMN = re.compile(r"([uxy])([1-9][0-9]{0,5})", re.IGNORECASE)
_KIND = {"u": "input", "x": "true state", "y": "measurement"}


@dataclass(frozen=True)
class _Table:
    columns: dict[str, np.ndarray | None]  # "u", "x", "y" -> (N, k) or None when absent
    lines: np.ndarray
    header_line: int
    times: list[str] | None = None  # the time column's cells, when asked for
    u_names: tuple[str, ...] = ()  # the input columns' names as the header writes them


def _csv_rows(src: Path, text: str) -> list[tuple[int, list[str]]]:
    reader = csv.reader(_io.StringIO(text, newline=""), strict=True)
    rows = []
    try:
        for row in reader:
            if row:  # a blank line
                rows.append((reader.line_num, row))
    except csv.Error as exc:
        raise DataError(f"{src}: line {reader.line_num}: unreadable CSV ({_brief(exc)})") from None
    return rows


def _csv_header(src: Path, line: int, cells: list[str], time: str | None = None) -> list[str]:
    names = [c.strip() for c in cells]
    count = {"u": 0, "x": 0, "y": 0}
    seen: dict[str, int] = {}
    for j, name in enumerate(names):
        if time is not None and name == time:
            if "t" in seen:
                raise DataError(f"{src}: line {line}: duplicate time column {_quote(name)} "
                                f"(columns {seen['t'] + 1} and {j + 1})")
            seen["t"] = j
            continue
        match = _COLUMN.fullmatch(name)
        if not match:
            what = "empty column name" if not name else f"unknown column name {_quote(name)}"
            also = "" if time is None else f" and the time column {_quote(time)}"
            raise DataError(f"{src}: line {line}, column {j + 1}: {what}; expected u1.., x1.., "
                            f"y1.. (inputs, true states, measurements){also}")
        kind, index = match.group(1).lower(), int(match.group(2))
        key = f"{kind}{index}"
        if key in seen:
            raise DataError(f"{src}: line {line}: duplicate column {_quote(name)} (columns "
                            f"{seen[key] + 1} and {j + 1})")
        seen[key] = j
        count[kind] += 1
        if index != count[kind]:
            raise DataError(f"{src}: line {line}, column {_quote(name)}: expected "
                            f"{kind}{count[kind]} here; the {_KIND[kind]} columns must be "
                            f"numbered {kind}1, {kind}2, ... in order, without gaps")
    return names


def _csv_table(src: Path, raw: bytes, *, need: str, time: str | None = None,
               missing_inputs: bool = False, hint: str = "") -> _Table:
    """Parse and check a CSV record; ``need`` is the column kind that must be present, ``time``
    the name of a time column, kept as text. With ``missing_inputs`` a missing input is NaN,
    else an error, whose message ends with ``hint``."""
    rows = _csv_rows(src, _decode(src, raw))
    while rows and not any(c.strip() for c in rows[0][1]):
        rows.pop(0)  # leading lines of blanks
    if not rows:
        raise DataError(f"{src}: the file is empty; expected a header such as 'u1,y1'")
    header_line, cells = rows[0]
    names = _csv_header(src, header_line, cells, time)
    kinds = ["t" if name == time else name[0].lower() for name in names]
    if time is not None and "t" not in kinds:
        raise DataError(f"{src}: line {header_line}: no time column {_quote(time)}; the "
                        f"columns are {','.join(names)}")
    if need not in kinds:
        raise DataError(f"{src}: line {header_line}: no {_KIND[need]} column; expected "
                        f"{need}1, {need}2, ...")
    ncol = len(names)
    # In a file of one column an empty cell is a missing value; otherwise a line holding
    # nothing but blanks is a blank line.
    body = [(ln, r) for ln, r in rows[1:] if ncol == 1 or len(r) > 1 or r[0].strip()]
    if not body:
        raise DataError(f"{src}: no data rows after the header (line {header_line})")
    table = np.empty((len(body), ncol))
    times: list[str] = []
    for i, (line, row) in enumerate(body):
        if len(row) != ncol:
            hint = " (is the line cut short?)" if len(row) < ncol else ""
            raise DataError(f"{src}: line {line}: expected {ncol} values ({','.join(names)}), "
                            f"found {len(row)}{hint}")
        for j, cell in enumerate(row):
            text = cell.strip(_SPACES)
            if kinds[j] == "t":
                times.append(text)
                table[i, j] = math.nan
                continue
            where = f"{src}: line {line}, column {names[j]!r}"
            if not text:
                value = math.nan
            else:
                try:
                    value = _decimal(text)
                except ValueError as exc:
                    raise DataError(f"{where}: not a number: {_quote(text)}"
                                    f"{_hint(exc)}") from None
            if kinds[j] == "y" or (kinds[j] == "u" and missing_inputs):
                if math.isinf(value):
                    fix = ("leave the cell empty (or write nan) for a missing measurement"
                           if kinds[j] == "y" else "input values must be finite")
                    raise DataError(f"{where}: infinite {'' if kinds[j] == 'y' else 'input '}"
                                    f"value {_quote(text)}; {fix}")
            elif not math.isfinite(value):
                what = "missing" if not text or math.isnan(value) else "infinite"
                rule = "cannot be missing" if what == "missing" else "must be finite"
                tail = hint if what == "missing" and kinds[j] == "u" else ""
                raise DataError(f"{where}: {what} {_KIND[kinds[j]]} value {_quote(text)}; "
                                f"{_KIND[kinds[j]]} values {rule}{tail}")
            table[i, j] = value
    columns = {k: (table[:, [j for j, c in enumerate(kinds) if c == k]] if k in kinds else None)
               for k in "uxy"}
    return _Table(columns, np.array([ln for ln, _ in body]), header_line,
                  times if time is not None else None,
                  tuple(name for name, kind in zip(names, kinds, strict=True) if kind == "u"))


# ------------------------------------------------------------------- reading: .mat records
def _mat_check(src: Path, name: str, arr: np.ndarray, labels: list[str], *,
               missing_inputs: bool = False, hint: str = "") -> None:
    """Inputs and true states finite, measurements never infinite; labels name each column.
    With ``missing_inputs`` an input may be NaN (missing); else that is an error, whose message
    ends with ``hint``."""
    for j, label in enumerate(labels):
        col = arr[:, j]
        nan_ok = label[0] == "y" or (label[0] == "u" and missing_inputs)
        bad = np.isinf(col) if nan_ok else ~np.isfinite(col)
        if bad.any():
            i = int(np.argmax(bad))
            kind = _KIND[label[0]]
            rule = "must be finite" if np.isinf(col[i]) else "cannot be missing"
            tail = hint if label[0] == "u" and np.isnan(col[i]) else ""
            fix = ("; use NaN for a missing measurement" if label[0] == "y" else
                   f"; {kind} values {rule}{tail}")
            raise DataError(f"{src}: variable {name!r}, row {i + 1}, column {j + 1} ({label}): "
                            f"{'infinite' if np.isinf(col[i]) else 'missing'} {kind} value "
                            f"{col[i]}{fix}")


# The variables a record, or an input sequence, is read from (the only ones decoded).
def _record_variables(names: Collection[str]) -> tuple[str, ...]:
    return ("y", "u", "x") if "y" in names else ("data",)


def _input_variables(names: Collection[str]) -> tuple[str, ...]:
    return ("u",) if "u" in names else ("data",)


def _held(u: np.ndarray, first: Callable[[int], str]) -> np.ndarray:
    """``u`` with each missing (NaN) input replaced by the last value given before it in its
    column, as a zero-order hold; a missing input at the first sample is an error at
    ``first(j)`` (the file, line or row, and column ``j``)."""
    gaps = np.isnan(u[:1]).any(axis=0)
    if gaps.any():
        j = int(np.argmax(gaps))
        raise DataError(f"{first(j)}: missing input value in the first sample: nothing to hold "
                        "(--hold-inputs keeps the last value given before a missing input, and "
                        "there is none); give the first sample's inputs")
    return hold_missing(u, "u")


# The end of the message for a missing input when a record is read: how to read it anyway.
_HOLD_HINT = " (--hold-inputs holds the last value given)"


def _read_mat(src: Path, raw: bytes, *, n: int | None, m: int | None,
              p: int | None, hold: bool = False) -> Record:
    variables = _mat_variables(src, raw, _record_variables)
    if "y" in variables:
        y = _mat_matrix(src, variables, "y", p)
        N = y.shape[0]
        if y.size == 0:
            raise DataError(f"{src}: variable 'y' is empty (shape {y.shape})")
        parts = {"u": np.zeros((N, 0)), "x": None}
        for name, size in (("u", m), ("x", n)):
            if name in variables:
                arr = _mat_matrix(src, variables, name, size)
                if arr.size == 0 and name == "u":
                    continue
                if arr.shape[0] != N:
                    raise DataError(f"{src}: variable {name!r} has {arr.shape[0]} rows but 'y' "
                                    f"has {N}; expected one row per sample")
                parts[name] = arr
        for name, arr in (("u", parts["u"]), ("x", parts["x"]), ("y", y)):
            if arr is not None:
                _mat_check(src, name, arr, _columns(name, arr), missing_inputs=hold,
                           hint=_HOLD_HINT)
        u = parts["u"]
        if hold:
            u = _held(u, lambda j: f"{src}: variable 'u', row 1, column {j + 1} (u{j + 1})")
        return Record(u=u, y=y, x=parts["x"])
    if "data" not in variables:
        found = ", ".join(repr(k) for k in sorted(variables)) or "none"
        raise DataError(f"{src}: expected a variable 'data' = [u x y] or variables 'u', 'y' "
                        f"(and 'x'); found {found}")
    data = _mat_matrix(src, variables, "data", None, series=False)
    if data.size == 0:
        raise DataError(f"{src}: variable 'data' is empty (shape {data.shape})")
    n, m, p = n or 1, 1 if m is None else m, p or 1
    cols = data.shape[1]
    if cols == m + n + p:
        rec = Record(u=data[:, :m], x=data[:, m:m + n], y=data[:, m + n:])
    elif cols == m + p:
        rec = Record(u=data[:, :m], y=data[:, m:])
    else:
        raise DataError(f"{src}: variable 'data' has {cols} columns; expected [u x y] "
                        f"({m + n + p}) or [u y] ({m + p}) for m={m}, n={n}, p={p}")
    labels = _columns("u", rec.u) + _columns("x", rec.x) + _columns("y", rec.y)
    _mat_check(src, "data", data, labels, missing_inputs=hold, hint=_HOLD_HINT)
    if hold:  # the inputs are the first columns of data
        rec = replace(rec, u=_held(rec.u, lambda j: f"{src}: variable 'data', row 1, column "
                                                    f"{j + 1} (u{j + 1})"))
    return rec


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
        return _read_mat(src, raw, n=n, m=m, p=p, hold=hold_inputs)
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


def _stamps(src: Path, column: str, cells: list[str],
            lines: np.ndarray) -> tuple[np.ndarray, bool]:
    """Time stamps as seconds (NaN for an empty cell): numbers, or ISO 8601 date-times counted
    from the first (all of one kind); and whether they are numbers."""
    import datetime as dt

    first = next((c for c in cells if c), None)
    if first is None:
        raise DataError(f"{src}: column {_quote(column)}: no time stamps")
    try:
        _decimal(first)
        numeric = True
    except ValueError:
        numeric = False
    out = np.full(len(cells), math.nan)
    origin: dt.datetime | None = None
    for i, text in enumerate(cells):
        if not text:
            continue
        where = f"{src}: line {int(lines[i])}, column {_quote(column)}"
        try:
            if numeric:
                value = float(_decimal(text))
                if not math.isfinite(value):
                    raise ValueError("")
                out[i] = value
                continue
            stamp = dt.datetime.fromisoformat(text)
        except ValueError:
            kind = "a number of seconds" if numeric else "an ISO 8601 date-time"
            raise DataError(f"{where}: time stamp {_quote(text)} is not {kind} like the first, "
                            f"{_quote(first)}") from None
        if origin is None:
            origin = stamp
        if (stamp.tzinfo is None) != (origin.tzinfo is None):
            raise DataError(f"{where}: time stamp {_quote(text)} mixes a time zone with stamps "
                            "without one")
        out[i] = (stamp - origin).total_seconds()
    return out, numeric


def _on_grid(src: Path, record: Record, column: str, cells: list[str],
             period: float, hold: bool) -> Record:
    """The record on the grid of its time stamps: a missing stamp becomes a missing sample."""
    from .frames import grid_positions

    lines = record.lines
    assert lines is not None
    t, numeric = _stamps(src, column, cells, lines)
    offsets, bad, why = grid_positions(t, period, np.isnan(t))
    if bad is not None:
        where = f"{src}: line {int(lines[bad])}, column {_quote(column)}: time stamp"
        stamp = _quote(cells[bad]) if cells[bad] else "(empty)"
        previous = f"{_quote(cells[bad - 1])} (line {int(lines[bad - 1])})" if bad else ""
        reason = {"missing": "is missing",
                  "off": f"is off the grid of period {period:g} s that starts at "
                         f"{_quote(cells[0])}",
                  "repeat": f"repeats line {int(lines[bad - 1])}" if bad else "",
                  "order": f"comes after the later {previous}; sort the rows by time"}[why]
        raise DataError(f"{where} {stamp} {reason}")
    size = int(offsets[-1]) + 1
    if size == len(offsets):
        return replace(record, times=_grid_times(src, cells, t, numeric, offsets, period))
    if record.u.shape[1] and not hold:
        k = int(np.flatnonzero(np.diff(offsets) > 1)[0])
        k = int(offsets[k]) + 1
        before = int(lines[np.searchsorted(offsets, k) - 1])
        raise DataError(f"{src}: no line for the sample {k} periods after {_quote(cells[0])} "
                        f"(after line {before}): a missing time stamp is a missing "
                        "measurement, but the inputs u1.. cannot be missing (hold the last "
                        "ones over a gap with --hold-inputs)")

    def spread(arr: np.ndarray | None) -> np.ndarray | None:
        if arr is None:
            return None
        out = np.full((size, arr.shape[1]), math.nan, dtype=arr.dtype)
        out[offsets] = arr
        return out

    try:
        grid_lines = np.zeros(size, dtype=lines.dtype)
        grid_lines[offsets] = lines
        # the inputs of the last line logged (a zero-order hold); only with hold, or none
        last = np.searchsorted(offsets, np.arange(size), side="right") - 1
        return Record(u=record.u[last], y=spread(record.y), x=spread(record.x),
                      lines=grid_lines,
                      times=_grid_times(src, cells, t, numeric, offsets, period))
    except (MemoryError, ValueError):
        raise DataError(f"{src}: the time stamps from {_quote(cells[0])} to "
                        f"{_quote(cells[-1])} every {period:g} s make {size} samples, more "
                        "than fit in memory") from None


# Enough digits that first + k * period is exact for any stamp and period a CSV holds (a float's
# repr has at most 17 significant digits; k at most 19).
_TIME_DIGITS = 100
# The ISO 8601 forms whose notation a new stamp copies: calendar dates, extended or basic, with
# hours, minutes, seconds, a fraction and a UTC offset, each but the date optional.
_ISO_FORM = re.compile(
    r"(?P<date>[0-9]{4}(?P<dash>-?)[0-9]{2}(?P=dash)[0-9]{2})"
    r"(?:(?P<sep>.)[0-9]{2}(?:(?P<colon>:?)(?P<minute>[0-9]{2})"
    r"(?:(?P=colon)(?P<second>[0-9]{2})(?:(?P<mark>[.,])(?P<fraction>[0-9]+))?)?)?"
    r"(?P<zone>[Zz]|[+-][0-9]{2}(?::?[0-9]{2})?)?)?",
    re.ASCII | re.DOTALL)


@dataclass(frozen=True)
class _IsoForm:
    """How a date-time stamp is written: its separators, its precision (0 the date alone, 1 the
    hour, 2 minutes, 3 seconds, 4 a fraction of ``digits`` digits) and its offset as written."""

    dash: str = "-"
    sep: str = "T"
    colon: str = ":"
    precision: int = 3
    digits: int = 0
    mark: str = "."
    zone: str = ""


def _iso_form(text: str, stamp: Any) -> _IsoForm:
    """The form of ``text``, which ``datetime.fromisoformat`` read as ``stamp``."""
    match = _ISO_FORM.fullmatch(text)
    if match is None:  # a week date, say: the extended calendar form, the offset as +hh:mm
        return _IsoForm(zone="" if stamp.tzinfo is None else _offset_text(stamp))
    fraction = match["fraction"] or ""
    precision = (4 if fraction else 3 if match["second"] else 2 if match["minute"] else
                 1 if match["sep"] else 0)
    return _IsoForm(dash=match["dash"], sep=match["sep"] or "T", colon=match["colon"] or "",
                    precision=precision, digits=len(fraction), mark=match["mark"] or ".",
                    zone=match["zone"] or "")


def _offset_text(stamp: Any) -> str:
    """The UTC offset of an aware date-time as ``+hh:mm`` (``:ss`` and a fraction if any)."""
    text = stamp.isoformat()
    return text[len(stamp.replace(tzinfo=None).isoformat()):]


def _iso_text(stamp: Any, fraction: Decimal, form: _IsoForm) -> str:
    """The date-time ``stamp`` (whole seconds) plus ``fraction`` of a second, written in
    ``form``, with more precision than the form only where the time needs it."""
    date = f"{stamp.year:04d}{form.dash}{stamp.month:02d}{form.dash}{stamp.day:02d}"
    digits = 0 if fraction == 0 else -int(fraction.normalize().as_tuple().exponent)
    need = (4 if digits else 3 if stamp.second else 2 if stamp.minute else
            1 if stamp.hour else 0)
    precision = max(form.precision, need)
    if precision == 0:
        return date
    clock = [f"{stamp.hour:02d}", f"{stamp.minute:02d}", f"{stamp.second:02d}"][:precision]
    text = f"{date}{form.sep}{form.colon.join(clock)}"
    if precision == 4:
        places = max(digits, form.digits)
        text += form.mark + f"{fraction:.{places}f}"[2:]
    return text + form.zone


def _grid_times(src: Path, cells: list[str], t: np.ndarray, numeric: bool,
                offsets: np.ndarray, period: float) -> tuple[str, ...]:
    """The time of each sample of the grid and of the one after the last, as text in the
    notation of the time column's ``cells`` (``t`` read from them, at grid ``offsets``)."""
    import datetime as dt

    size = int(offsets[-1]) + 1
    out = [""] * (size + 1)
    free = np.ones(size + 1, dtype=bool)
    free[offsets] = False
    with localcontext(prec=_TIME_DIGITS):
        step = Decimal(repr(float(period)))
        if numeric:
            for i, k in enumerate(offsets.tolist()):
                out[k] = repr(float(t[i]))
            first = Decimal(cells[0])
            for k in np.flatnonzero(free).tolist():
                value = float(first + k * step)
                if not math.isfinite(value):  # only one period past the last can be
                    raise DataError(f"{src}: the time of the prediction, one period after the "
                                    f"last stamp {_quote(cells[-1])}, is too large for a "
                                    "float")
                out[k] = repr(value)
            return tuple(out)
        for i, k in enumerate(offsets.tolist()):
            out[k] = cells[i]
        origin = dt.datetime.fromisoformat(cells[0])
        match = _ISO_FORM.fullmatch(cells[0])
        # the fraction as written: fromisoformat keeps only microseconds
        start = (Decimal(f"0.{match['fraction']}") if match and match["fraction"]
                 else Decimal(origin.microsecond).scaleb(-6))
        origin = origin.replace(microsecond=0)
        before = -1
        for k in np.flatnonzero(free).tolist():
            j = int(np.searchsorted(offsets, k)) - 1  # the last line before sample k
            if j != before:  # the form of the stamp of that line
                before = j
                stamp = dt.datetime.fromisoformat(cells[j])
                form = _iso_form(cells[j], stamp)
            total = start + k * step
            whole = int(total)
            try:
                when = origin + dt.timedelta(seconds=whole)
                if stamp.tzinfo is not None:
                    when = when.astimezone(stamp.tzinfo)
            except OverflowError:  # only one period past the last can be
                raise DataError(f"{src}: the time of the prediction, one period after the "
                                f"last stamp {_quote(cells[-1])}, is past the year 9999, "
                                "the last an ISO 8601 date-time can write") from None
            out[k] = _iso_text(when, total - whole, form)
    return tuple(out)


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
