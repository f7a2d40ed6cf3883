"""The columns of a record, in CSV and MATLAB files alike: ``u1..`` inputs, ``x1..`` true
states, ``y1..`` measurements; and inputs held over a gap (``--hold-inputs``)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ._validate import hold_missing
from .exceptions import DataError

_KIND = {"u": "input", "x": "true state", "y": "measurement"}


def _columns(prefix: str, arr: np.ndarray | None) -> list[str]:
    if arr is None:
        return []
    return [f"{prefix}{i + 1}" for i in range(arr.shape[1])]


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
