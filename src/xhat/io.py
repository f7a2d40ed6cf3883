"""Reading and writing records: CSV with a header, and the lab's MATLAB files.

Outputs are written whole or not at all: to a temporary file beside the target, then renamed.
"""

from __future__ import annotations

import csv
import io as _io
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .exceptions import DataError

__all__ = ["Record", "atomic_write", "read_record", "write_json", "write_record"]


@dataclass(frozen=True, eq=False)
class Record:
    """A measured or simulated record, time-major.

    Attributes
    ----------
    u : (N, m) array
    y : (N, p) array
        NaN marks a missing measurement.
    x : (N, n) array or None
        True states when known (simulated data).
    """

    u: np.ndarray
    y: np.ndarray
    x: np.ndarray | None = None


def atomic_write(path: str | os.PathLike[str], write: Callable[[Any], None], *,
                 binary: bool = False) -> Path:
    """Write a file through ``write(handle)`` so that it appears whole or not at all."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w", newline=None if binary else "") as fh:
            write(fh)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically."""
    return atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=2) + "\n"))


def _columns(prefix: str, arr: np.ndarray | None) -> list[str]:
    if arr is None:
        return []
    return [f"{prefix}{i + 1}" for i in range(arr.shape[1])]


def write_record(path: str | os.PathLike[str], record: Record) -> Path:
    """Write a record as CSV with columns ``u1.. x1.. y1..`` (x only when known), atomically.

    Examples
    --------
    >>> import numpy as np, tempfile, os, xhat.io as xio
    >>> rec = xio.Record(u=np.ones((2, 1)), y=np.array([[1.5], [np.nan]]))
    >>> path = xio.write_record(os.path.join(tempfile.mkdtemp(), "d.csv"), rec)
    >>> bool(np.isnan(xio.read_record(path).y[1, 0]))
    True
    """
    parts = [a for a in (record.u, record.x, record.y) if a is not None]
    header = _columns("u", record.u) + _columns("x", record.x) + _columns("y", record.y)
    table = np.hstack(parts)

    def write(fh: Any) -> None:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for row in table:
            w.writerow(["" if np.isnan(v) else repr(float(v)) for v in row])

    return atomic_write(path, write)


def read_record(path: str | os.PathLike[str], *, n: int | None = None,
                m: int | None = None, p: int | None = None) -> Record:
    """Read a record from CSV (header ``u1.. x1.. y1..``) or a MATLAB ``.mat`` file.

    A MATLAB file holds either variables ``u``, ``y`` (and ``x``), or the lab's single matrix
    ``data = [u x y]`` (or ``[u y]``), split by the sizes ``n``, ``m``, ``p`` (default 1 each).
    Empty CSV cells and ``nan`` are missing measurements.

    Raises
    ------
    DataError
        Naming the file, and the line and column where the problem is.
    """
    src = Path(path)
    if not src.is_file():
        raise DataError(f"{src}: no such data file")
    if src.suffix.lower() == ".mat":
        return _read_mat(src, n=n, m=m, p=p)
    return _read_csv(src)


def _read_csv(src: Path) -> Record:
    try:
        text = src.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{src}: cannot read the file ({exc})") from None
    rows = list(csv.reader(_io.StringIO(text)))
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise DataError(f"{src}: the file is empty; expected a header such as 'u1,y1'")
    header = [h.strip() for h in rows[0]]
    groups: dict[str, list[int]] = {"u": [], "x": [], "y": []}
    for j, name in enumerate(header):
        key = name[:1].lower()
        if key not in groups or not name[1:].isdigit():
            raise DataError(f"{src}: line 1, column {j + 1}: unknown column name {name!r}; "
                            "expected u1.., x1.., y1..")
        groups[key].append(j)
    if not groups["y"]:
        raise DataError(f"{src}: line 1: no measurement column; expected y1, y2, ...")
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    if not body:
        raise DataError(f"{src}: no data rows after the header")
    table = np.empty((len(body), len(header)))
    for i, row in enumerate(body):
        if len(row) != len(header):
            raise DataError(f"{src}: line {i + 2}: expected {len(header)} values, found "
                            f"{len(row)}")
        for j, cell in enumerate(row):
            cell = cell.strip()
            try:
                table[i, j] = float(cell) if cell else np.nan
            except ValueError:
                raise DataError(f"{src}: line {i + 2}, column {header[j]!r}: not a number: "
                                f"{cell!r}") from None
            if not np.isfinite(table[i, j]) and header[j][0] != "y":
                raise DataError(f"{src}: line {i + 2}, column {header[j]!r}: expected a "
                                f"finite value, got {cell!r}")
            if np.isinf(table[i, j]):
                raise DataError(f"{src}: line {i + 2}, column {header[j]!r}: infinite value")
    pick = {k: table[:, v] if v else None for k, v in groups.items()}
    u = pick["u"] if pick["u"] is not None else np.zeros((len(body), 0))
    return Record(u=u, y=pick["y"], x=pick["x"])


def _read_mat(src: Path, *, n: int | None, m: int | None, p: int | None) -> Record:
    import scipy.io

    try:
        content = scipy.io.loadmat(src)
    except Exception as exc:  # scipy raises many types for a corrupt file
        raise DataError(f"{src}: not a readable MATLAB file ({exc})") from None

    def get(name: str) -> np.ndarray | None:
        if name not in content:
            return None
        arr = np.asarray(content[name])
        if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
            raise DataError(f"{src}: variable {name!r} is not a real numeric matrix")
        arr = arr.astype(float)
        return arr.reshape(-1, 1) if arr.ndim == 1 or arr.shape[0] == 1 else arr

    y = get("y")
    if y is not None:
        u = get("u")
        return Record(u=u if u is not None else np.zeros((y.shape[0], 0)), y=y, x=get("x"))
    data = get("data")
    if data is None:
        raise DataError(f"{src}: expected a variable 'data' = [u x y] or variables 'u', 'y'; "
                        f"found {sorted(k for k in content if not k.startswith('__'))}")
    n, m, p = n or 1, 1 if m is None else m, p or 1
    cols = data.shape[1]
    if cols == m + n + p:
        return Record(u=data[:, :m], x=data[:, m:m + n], y=data[:, m + n:])
    if cols == m + p:
        return Record(u=data[:, :m], y=data[:, m:])
    raise DataError(f"{src}: variable 'data' has {cols} columns; expected [u x y] "
                    f"({m + n + p}) or [u y] ({m + p}) for m={m}, n={n}, p={p}")
