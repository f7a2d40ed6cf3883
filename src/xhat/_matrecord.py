"""A record's variables in a MATLAB file: ``u``, ``y`` (and ``x``), or the lab's single
matrix ``data = [u x y]``; which variables to decode, and the checks of their values. The file
itself is parsed by :mod:`xhat._matfile`."""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path

import numpy as np

from ._columns import _HOLD_HINT, _KIND, _columns, _held
from ._matfile import _mat_matrix, _mat_variables
from .exceptions import DataError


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


def _read_mat(src: Path, raw: bytes, *, n: int | None, m: int | None, p: int | None,
              hold: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The record's ``u`` (N, m), ``y`` (N, p) and ``x`` (N, n, or None) in the MATLAB file
    ``raw``, checked; with ``hold`` its missing inputs held."""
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
        return u, y, parts["x"]
    if "data" not in variables:
        found = ", ".join(repr(k) for k in sorted(variables)) or "none"
        raise DataError(f"{src}: expected a variable 'data' = [u x y] or variables 'u', 'y' "
                        f"(and 'x'); found {found}")
    data = _mat_matrix(src, variables, "data", None, series=False)
    if data.size == 0:
        raise DataError(f"{src}: variable 'data' is empty (shape {data.shape})")
    n, m, p = n or 1, 1 if m is None else m, p or 1
    cols = data.shape[1]
    x: np.ndarray | None
    if cols == m + n + p:
        u, x, y = data[:, :m], data[:, m:m + n], data[:, m + n:]
    elif cols == m + p:
        u, x, y = data[:, :m], None, data[:, m:]
    else:
        raise DataError(f"{src}: variable 'data' has {cols} columns; expected [u x y] "
                        f"({m + n + p}) or [u y] ({m + p}) for m={m}, n={n}, p={p}")
    labels = _columns("u", u) + _columns("x", x) + _columns("y", y)
    _mat_check(src, "data", data, labels, missing_inputs=hold, hint=_HOLD_HINT)
    if hold:  # the inputs are the first columns of data
        u = _held(u, lambda j: f"{src}: variable 'data', row 1, column {j + 1} (u{j + 1})")
    return u, y, x
