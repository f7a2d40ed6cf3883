"""Model files: a :class:`~xhat.LinearModel` and the estimator's prior, as a JSON object.

A model file is written whole or not at all (by :func:`xhat.io.atomic_write`), with every number
in all its digits, so that reading it back gives the same model. The reader never raises anything
but an :class:`~xhat.XhatError` for a bad file, whatever its bytes: a :class:`~xhat.DataError`
for an unreadable file or bad JSON, else the error of the check that failed; every message names
the file and, where there is one, the line and the key.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ._validate import as_covariance, as_state, check_model
from .exceptions import DataError, XhatError
from .io import _brief, _decode, _quote, _read_bytes, atomic_write
from .model import LinearModel

__all__ = ["read_model", "read_model_period", "write_model"]

MODEL_KEYS = ("A", "B", "C", "D", "Q", "R", "S", "G", "H", "T", "x0", "P0")
# Largest model file read (64 MiB): room for the dense matrices of about a thousand states
# written with all their digits, far less than a record may need.
MAX_MODEL_BYTES = 1 << 26
_REQUIRED = ("A", "C", "Q", "R")
# The keys that may hold a matrix per step (a time-varying model), and those of them that T
# discretizes (continuous-time, so one matrix for the whole record).
_PER_STEP = ("A", "B", "C", "D", "Q", "R", "S", "G", "H")
_DISCRETIZED = ("A", "B", "G")


class _DuplicateKey(Exception):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _key_line(text: str, key: str, occurrence: int = 1) -> str:
    """``"line L: "`` of the key's ``occurrence``-th appearance in the JSON text, if found."""
    hits = list(re.finditer(re.escape(json.dumps(key)) + r"\s*:", text))
    if len(hits) < occurrence:
        return ""
    return f"line {text.count(chr(10), 0, hits[occurrence - 1].start()) + 1}: "


def _json_number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        return float(value)
    except OverflowError:  # an integer beyond float range
        return math.inf if value > 0 else -math.inf


def _describe_json(value: Any) -> str:
    if value is None:
        return "null"
    kinds = {bool: "a boolean", str: "a string", dict: "an object", list: "a list"}
    text = json.dumps(value)
    return f"{kinds.get(type(value), type(value).__name__)} {_quote(text)}"


def _json_matrix(value: Any) -> np.ndarray | str:
    """A number, a list of numbers or a list of equal rows of numbers as an array; otherwise
    the reason it is not one."""
    number = _json_number(value)
    if number is not None:
        return np.array(number)
    if not isinstance(value, list):
        return f"expected a number or a matrix (a list of rows), got {_describe_json(value)}"
    if not any(isinstance(v, list) for v in value):
        numbers = [_json_number(v) for v in value]
        if None in numbers:
            bad = value[numbers.index(None)]
            return f"expected numbers, got {_describe_json(bad)} at index {numbers.index(None)}"
        return np.array(numbers, dtype=float)
    if not all(isinstance(v, list) for v in value):
        return "expected a list of numbers or a list of rows, got a mixture of both"
    rows = []
    for i, row in enumerate(value):
        numbers = [_json_number(v) for v in row]
        if None in numbers:
            j = numbers.index(None)
            return f"expected numbers, got {_describe_json(row[j])} in row {i}, column {j}"
        rows.append(numbers)
    lengths = sorted({len(r) for r in rows})
    if len(lengths) > 1:
        return f"rows of different lengths {lengths}; a matrix needs equal rows"
    return np.array(rows, dtype=float).reshape(len(rows), lengths[0] if rows else 0)


def _is_matrix_list(value: Any) -> bool:
    """True for a list of matrices (some element is a list of lists): per-step matrices."""
    return isinstance(value, list) and any(
        isinstance(v, list) and any(isinstance(r, list) for r in v) for v in value)


def _json_steps(value: list[Any]) -> np.ndarray | str:
    """A list of matrices of one shape as an (N, ., .) array; otherwise the reason, naming the
    step."""
    steps = []
    for k, step in enumerate(value):
        if not (isinstance(step, list) and step and all(isinstance(r, list) for r in step)):
            return (f"step {k}: expected a matrix (a list of rows) like every step of a per-step "
                    f"matrix, got {_describe_json(step)}")
        arr = _json_matrix(step)
        if isinstance(arr, str):
            return f"step {k}: {arr}"
        if steps and arr.shape != steps[0].shape:
            return (f"step {k}: expected the shape {steps[0].shape} of step 0, got "
                    f"{arr.shape}; every step of a per-step matrix has the same shape")
        steps.append(arr)
    return np.stack(steps)


@contextlib.contextmanager
def _float_trouble_as_errors() -> Iterator[None]:
    """Overflow and invalid operations raise instead of warning (or passing silently)."""
    with warnings.catch_warnings(), np.errstate(over="raise", invalid="raise", divide="raise",
                                                 under="ignore"):
        warnings.simplefilter("error")
        yield


def read_model(path: str | os.PathLike[str]) -> tuple[LinearModel, dict[str, np.ndarray]]:
    """Read a model file: a JSON object with the matrices of a :class:`~xhat.LinearModel` and,
    optionally, the estimator's prior.

    Keys: ``A``, ``C``, ``Q``, ``R`` (required); ``B`` (absent or null: no inputs), ``D``, ``S``
    (optional, zero when absent); ``T`` (optional: a positive sample time, meaning that ``A``
    and ``B`` are continuous-time and are discretized exactly, by
    :meth:`LinearModel.from_continuous`); ``x0``, ``P0`` (optional prior mean and covariance of
    ``x[0]``). A matrix is a list of rows, a vector a list of numbers, a scalar system may use
    plain numbers (JSON numbers: ASCII digits only). Any other key is an error. The file must be
    a regular file of at most :data:`MAX_MODEL_BYTES`.

    Any of ``A``, ``B``, ``C``, ``D``, ``Q``, ``R``, ``S``, ``G``, ``H`` may instead be given
    per step, as a list of N matrices of one shape (each a list of rows, so a scalar over two
    steps is ``[[[0.9]], [[0.8]]]``): the model is then time-varying with ``steps`` N, as
    :class:`~xhat.LinearModel` takes a leading axis of N, and every per-step key must have the
    same N. ``A``, ``B`` and ``G`` stay constant with ``T`` (which discretizes them).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    model : LinearModel
    prior : dict
        ``"x0"`` (n,) and ``"P0"`` (n, n) arrays, for the keys the file has.

    Raises
    ------
    XhatError
        A :class:`~xhat.DataError` for an unreadable file, invalid JSON (with its line and
        column), an unknown, missing or duplicate key, or a value that is not a matrix (for
        a per-step matrix, naming the step: ``"m.json: line 3: C: step 2: ..."``); for a
        model that fails validation, the model's own error (:class:`~xhat.ShapeError`, ...)
        with the file name in front, such as ``"m.json: Q: expected a symmetric matrix, ..."``
        or, at step 3 of a per-step Q, ``"m.json: Q[3]: ..."``.

    Examples
    --------
    >>> import json, os, tempfile
    >>> from xhat.modelfile import read_model
    >>> path = os.path.join(tempfile.mkdtemp(), "tank.json")
    >>> spec = {"A": -0.1, "B": 2.0, "C": 0.1, "Q": 0.1, "R": 0.1, "T": 1.0, "x0": 10, "P0": 0.2}
    >>> with open(path, "w") as fh:
    ...     json.dump(spec, fh)
    >>> model, prior = read_model(path)
    >>> round(float(model.A[0, 0]), 6), sorted(prior)
    (0.904837, ['P0', 'x0'])
    >>> spec["C"] = [[[0.1]], [[0.12]], [[0.14]]]  # the sensor's gain at each of three steps
    >>> with open(path, "w") as fh:
    ...     json.dump(spec, fh)
    >>> model, _ = read_model(path)
    >>> model.time_varying, model.steps, model.C.shape
    (True, 3, (3, 1, 1))
    """
    model, prior, _ = read_model_period(path)
    return model, prior


def read_model_period(
    path: str | os.PathLike[str],
) -> tuple[LinearModel, dict[str, np.ndarray], float | None]:
    """:func:`read_model`, and the file's sample time ``T`` (None when it has none).

    Examples
    --------
    >>> import json, os, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), "m.json")
    >>> with open(path, "w") as fh:
    ...     json.dump({"A": -0.1, "C": 1, "Q": 0.1, "R": 0.1, "T": 0.5}, fh)
    >>> read_model_period(path)[2]
    0.5
    """
    src = Path(path)
    text = _decode(src, _read_bytes(src, "model", MAX_MODEL_BYTES))
    if not text.strip():
        raise DataError(f"{src}: the model file is empty; expected a JSON object with keys "
                        "A, C, Q, R (and B, D, S, G, H, T, x0, P0)")
    try:
        obj = json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise DataError(f"{src}: {_key_line(text, exc.key, 2)}duplicate key "
                        f"{_quote(exc.key)}") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{src}: line {exc.lineno}, column {exc.colno}: invalid JSON: "
                        f"{exc.msg}") from None
    except RecursionError:
        raise DataError(f"{src}: invalid JSON: nested too deeply") from None
    except ValueError as exc:  # such as an integer of more than 4300 digits
        raise DataError(f"{src}: invalid JSON: {_brief(exc)}") from None
    if not isinstance(obj, dict):
        raise DataError(f"{src}: expected a JSON object with keys A, C, Q, R, ...; got "
                        f"{_describe_json(obj)}")
    for key in obj:
        if key not in MODEL_KEYS:
            raise DataError(f"{src}: {_key_line(text, key)}unknown key {_quote(key)}; expected "
                            f"{', '.join(MODEL_KEYS)}")
    for key in _REQUIRED:
        if obj.get(key) is None:
            raise DataError(f"{src}: missing key {key!r}; a model needs A, C, Q and R (B, D, S, "
                            "G, H, T, x0 and P0 are optional)")
    values: dict[str, Any] = {}
    for key in MODEL_KEYS:
        if obj.get(key) is None:
            values[key] = None
            continue
        if key == "T":
            T = _json_number(obj[key])
            if T is None or not math.isfinite(T) or T <= 0:
                raise DataError(f"{src}: {_key_line(text, key)}T: expected a positive sample "
                                f"time, got {_describe_json(obj[key])}")
            values[key] = T
            continue
        if key in _PER_STEP and _is_matrix_list(obj[key]):
            if key in _DISCRETIZED and obj.get("T") is not None:
                raise DataError(f"{src}: {_key_line(text, key)}{key}: per-step matrices with T: "
                                "T makes A, B and G continuous-time, discretized once for the "
                                f"whole record; give {key} as one matrix, or the discrete-time "
                                "per-step matrices without T")
            value = _json_steps(obj[key])
        else:
            value = _json_matrix(obj[key])
        if isinstance(value, str):
            raise DataError(f"{src}: {_key_line(text, key)}{key}: {value}")
        values[key] = value
    matrices = {k: values[k] for k in ("A", "B", "C", "D")}
    noise = {k: values[k] for k in ("Q", "R", "S", "G", "H")}
    try:
        with _float_trouble_as_errors():
            if values["T"] is None:
                model = LinearModel(**matrices, **noise)
            else:
                model = LinearModel.from_continuous(**matrices, T=values["T"], **noise)
            prior = {}
            if values["x0"] is not None:
                prior["x0"] = as_state(values["x0"], "x0", model.n)
            if values["P0"] is not None:
                prior["P0"] = as_covariance(values["P0"], "P0", model.n)
    except XhatError as exc:
        raise type(exc)(f"{src}: {exc}") from None
    except (ArithmeticError, Warning, np.linalg.LinAlgError) as exc:
        raise DataError(f"{src}: the model's numbers overflow floating point ({_brief(exc)}); "
                        "rescale the model") from None
    return model, prior, values["T"]


def _json_value_text(arr: np.ndarray, indent: int) -> str:
    if arr.ndim == 3:  # one matrix per step, each laid out as a constant one
        steps = [_json_value_text(step, indent + 1) for step in arr]
        return "[" + (",\n" + " " * (indent + 1)).join(steps) + "]"
    if arr.ndim < 2 or arr.shape[0] <= 1:
        return json.dumps(arr.tolist())
    rows = [json.dumps(row) for row in arr.tolist()]
    return "[" + (",\n" + " " * (indent + 1)).join(rows) + "]"


def write_model(path: str | os.PathLike[str], model: LinearModel, x0: Any = None,
                P0: Any = None) -> Path:
    """Write a model file that :func:`read_model` reads back exactly, atomically.

    ``B`` is written when the model has inputs, ``D`` and ``S`` when they are nonzero; every
    number is written with all its digits. A time-varying model's per-step matrices are
    written per step (a list of N matrices), always, so that the model read back has the
    same arrays, bit for bit and shape for shape.

    Parameters
    ----------
    path : path-like
    model : LinearModel
    x0 : (n,) array_like, optional
        Prior mean of ``x[0]``.
    P0 : (n, n) array_like, optional
        Prior covariance of ``x[0]``.

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> import os, tempfile, numpy as np, xhat
    >>> from xhat.modelfile import read_model, write_model
    >>> path = write_model(os.path.join(tempfile.mkdtemp(), "tank.json"), xhat.tank(),
    ...                    x0=10.0, P0=0.2)
    >>> model, prior = read_model(path)
    >>> bool(np.array_equal(model.A, xhat.tank().A)), prior["P0"].tolist()
    (True, [[0.2]])
    >>> tv = xhat.tank().replace(R=[[[0.1]], [[0.2]]])
    >>> read_model(write_model(path, tv))[0].R.tolist()
    [[[0.1]], [[0.2]]]
    """
    check_model(model)

    def kept(X: np.ndarray) -> bool:
        # a per-step matrix is written even when zero: read back, it keeps its steps
        return X.ndim == 3 or bool(X.any())

    entries: dict[str, np.ndarray] = {"A": model.A}
    if model.m or model.B.ndim == 3:
        entries["B"] = model.B
    entries["C"] = model.C
    if kept(model.D):
        entries["D"] = model.D
    entries["Q"], entries["R"] = model.Q, model.R
    if kept(model.S):
        entries["S"] = model.S
    if model.has_noise_inputs:
        entries["G"] = model.G
        if kept(model.H):
            entries["H"] = model.H
    if x0 is not None:
        entries["x0"] = as_state(x0, "x0", model.n)
    if P0 is not None:
        entries["P0"] = as_covariance(P0, "P0", model.n)
    lines = [f'  "{k}": ' + _json_value_text(v, len(f'  "{k}": ')) for k, v in entries.items()]
    text = "{\n" + ",\n".join(lines) + "\n}\n"
    return atomic_write(path, lambda fh: fh.write(text))
