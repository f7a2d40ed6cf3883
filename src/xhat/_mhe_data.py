"""What the moving horizon estimator is fed: one streamed sample, a whole record, the errors
their values cause (:class:`~xhat.MovingHorizonEstimator`'s ``update`` and ``run``) and the
buffers that keep them.

A sample is read without copying when it already is a float vector of the right size, and a
plain number goes into a buffer of the stream's own: the streaming path allocates nothing for it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._validate import LARGEST, as_batch, as_real_array, describe, held_inputs
from .exceptions import DataError, ShapeError
from .frames import take_data
from .model import LinearModel


def read_sample(value: Any, size: int, name: str, buffer: np.ndarray) -> np.ndarray:
    """One sample as a float vector (size,); a plain number goes into ``buffer``."""
    kind = type(value)
    if size == 1 and (kind is float or kind is int):
        try:
            buffer[0] = value
        except OverflowError:
            raise DataError(f"{name}: expected a finite real number, got an integer too "
                            f"large for a float ({describe(value)})") from None
        return buffer
    if (kind is np.ndarray and value.dtype == np.float64 and value.shape == (size,)
            and value.flags.c_contiguous):
        return value
    if isinstance(value, np.ma.MaskedArray):  # masked: missing in y_k, refused in u_k
        value = as_real_array(value, name, allow_nan=name == "y_k", allow_inf=True)
    try:
        arr = np.asarray(value)
    except Exception:  # ragged lists, objects numpy cannot read as numbers
        raise ShapeError(f"{name}: expected {size} real number(s), got "
                         f"{describe(value)}") from None
    if arr.dtype.kind == "O" and all(type(v) in (int, float)
                                     for v in arr.reshape(-1).tolist()):
        # plain numbers that numpy kept as objects: integers beyond int64 (or float) range
        try:
            arr = arr.astype(float)
        except OverflowError:
            raise DataError(f"{name}: expected finite real numbers, got a number too "
                            f"large for a float ({describe(value)})") from None
    if arr.dtype.kind not in "fiu":
        raise ShapeError(f"{name}: expected real numbers, got {arr.dtype} {value!r}"[:160])
    if arr.size != size:
        raise ShapeError(f"Incompatible dimensions of {name}: expected ({size},) but found "
                         f"{np.shape(value)}")
    return np.ascontiguousarray(arr, dtype=float).reshape(size)


def bad_sample(status: int, y: np.ndarray, u: np.ndarray) -> DataError:
    """The error of a sample the compiled store refused, by its ``status``."""
    if status == 2:
        return DataError(f"y_k: infinite value; use NaN for a missing measurement, got "
                         f"{y.tolist()}")
    if status in (5, 6):
        name, values = ("y_k", y) if status == 5 else ("u_k", u)
        return DataError(f"{name}: values {values.tolist()} are too large: their squares "
                         f"overflow float64 (magnitudes up to {LARGEST:.3g} are usable; "
                         "rescale the units)")
    return DataError(f"u_k: expected finite values, got {u.tolist()}")


def overflow(t: int, y: np.ndarray, u: np.ndarray) -> DataError:
    """The error of an estimate that left the float range after sample ``t``."""
    return DataError(f"y_k, u_k: the estimate after sample {t} overflowed the float range: "
                     f"the sample's values ({y.tolist()}, {u.tolist()}) are too large for "
                     "this model, or an unstable mode that the measurements do not see "
                     "grows without bound")


def no_overflow(check: Any, value: Any, name: str, n: int) -> np.ndarray:
    """``check(value, name, n)``, with a Python int beyond float range a DataError."""
    try:
        return check(value, name, n)
    except OverflowError:
        raise DataError(f"{name}: expected finite real values, got a number too large for a "
                        f"float ({describe(value)})") from None


def grown(arr: np.ndarray, size: int) -> np.ndarray:
    """A stream's buffer ``arr`` with room for ``size`` rows, its rows kept."""
    try:
        new = np.zeros((size, *arr.shape[1:]), dtype=arr.dtype)
    except MemoryError:
        raise ShapeError(f"horizon: the estimator's buffers for a window of {size} samples "
                         "do not fit in the memory left; use a shorter horizon") from None
    new[:len(arr)] = arr
    return new


def read_record(model: LinearModel, y: Any, u: Any, series: str | None, hold: bool
                ) -> tuple[np.ndarray, np.ndarray, tuple, Any]:
    """A record for :meth:`~xhat.MovingHorizonEstimator.run`: ``y3`` (S, N, p), ``u3``
    (1 or S, N, m), the batch shape and the data's labels; missing inputs held if ``hold``."""
    y, u, labels = take_data(model, y, u, series)
    if hold:
        u = held_inputs(u, "hold", model.m)
    try:
        y3, u3, batch = as_batch(model, y, u)
    except OverflowError:  # a Python int beyond float range, read by numpy
        name = "y" if isinstance(y, int) else "u"
        raise DataError(f"{name}: expected finite real values, got a number too large for "
                        f"a float ({describe(y if name == 'y' else u)})") from None
    nser, N, p = y3.shape
    if nser == 0:
        raise ShapeError(f"y: expected at least one series, got shape {(*batch, N, p)}")
    return y3, u3, batch, labels
