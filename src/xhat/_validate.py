"""The one place where arguments are checked and normalized.

Every public function passes its arguments through here, so that a wrong shape, a non-finite
value or an invalid covariance gets the same clear message everywhere: the argument's name, what
was expected and what was given.
"""

from __future__ import annotations

import math
import numbers
import reprlib
import string
from collections.abc import Sequence
from decimal import Decimal
from typing import Any

import numpy as np

from ._memory import format_bytes
from .exceptions import DataError, ShapeError

# Relative asymmetry accepted (and symmetrized away) in covariances: round-off from products such
# as A P A' is of order 1e-15; anything far larger is a user error, not round-off.
SYMMETRY_RTOL = 1e-8
# Relative tolerance on eigenvalues when deciding semi-definiteness.
DEFINITE_RTOL = 1e-10
# Largest magnitude of a data value (state, measurement, input): every estimator weighs squared
# residuals, so a value whose square overflows float64 cannot enter its cost or likelihood. This
# is the floating-point range, not a tuning threshold.
LARGEST = math.sqrt(np.finfo(np.float64).max)

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 60
_REPR.maxlong = 40


def describe(value: Any) -> str:
    """A short description of a value for an error message (bounded, and never raising)."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} and dtype {value.dtype}"
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**20:
        return f"int of about {'-' if value < 0 else ''}10**{math.log10(abs(value)):.0f}"
    try:
        text = _REPR.repr(value)
    except Exception:  # a broken __repr__ must not hide the real error
        text = "(unprintable)"
    return f"{type(value).__name__} {text}"[:120]


def all_finite(arr: np.ndarray) -> bool:
    """Whether every entry is finite, in one pass (a sum is NaN or infinite otherwise, or it
    overflowed, in which case the entries are checked one by one)."""
    if arr.size <= _SMALL:
        # np.isfinite's mask is small here, and it needs no floating-point state switched
        # (errstate costs more than the check: 0.9 against 2.0 us for 100 numbers)
        return bool(np.isfinite(arr).all())
    with np.errstate(invalid="ignore", over="ignore"):
        total = arr.sum()
    return bool(np.isfinite(total)) or bool(np.isfinite(arr).all())


_SMALL = 1 << 16


def as_real_array(
    value: Any, name: str, *, allow_nan: bool = False, allow_inf: bool = False,
    copy: bool = True, mask_missing: bool | None = None,
) -> np.ndarray:
    """Convert to a float64 array; reject complex and non-numeric data, and NaN and infinity
    unless allowed. With ``copy=False`` a float64 array is used as it is (long records).

    Masked entries of a ``numpy.ma`` array are missing values: they become NaN when
    ``mask_missing`` (by default, when NaN is allowed) and are refused otherwise; the
    placeholders under the mask are never used as data. In an object array, None (and pandas'
    NA) is missing in the same way. Numbers beyond the float64 range (``10**400``,
    ``Decimal("1e400")``, a long double) are refused, never rounded to infinity, and running out
    of memory while converting is a DataError that gives the size.
    """
    if value is None:
        raise ShapeError(f"{name}: expected a real array, got None")
    if type(value) is np.ndarray and value.dtype == np.float64:
        arr = _copy(value, name) if copy else value  # the common case, without the type checks
    elif isinstance(value, float | int) and not isinstance(value, bool):
        arr = np.array(_to_float(value, name, ()), dtype=np.float64)
    else:
        arr = _converted(value, name, allow_nan if mask_missing is None else mask_missing, copy)
    if allow_nan and allow_inf:
        return arr
    if all_finite(arr):
        return arr
    bad = (np.isnan(arr) & (not allow_nan)) | (np.isinf(arr) & (not allow_inf))
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DataError(f"{name}: expected finite values, got {arr[where]} at index {where}")
    return arr


def _converted(value: Any, name: str, missing: bool, copy: bool) -> np.ndarray:
    """Anything array-like as a new (or, with ``copy=False``, possibly shared) float64 array."""
    mask = None
    if isinstance(value, np.ma.MaskedArray):
        mask = np.ma.getmaskarray(value)
        if not mask.any():
            mask = None
        elif not missing:
            where = tuple(int(i) for i in np.argwhere(mask)[0])
            raise DataError(f"{name}: masked (missing) entry at index {where}; {name} cannot "
                            "have missing values")
        value = np.ma.getdata(value)
    try:
        arr = np.asarray(value)
    except MemoryError:
        raise DataError(f"{name}: not enough memory to convert {describe(value)} to an "
                        "array") from None
    except Exception as exc:  # ragged lists, a failing __array__ and the like
        raise ShapeError(f"{name}: expected a real array, got {describe(value)} "
                         f"({_REPR.repr(str(exc))[1:-1]})") from None
    if arr.dtype.kind == "O":
        out = _from_objects(arr, name, missing)
    elif arr.dtype.kind == "c":
        raise ShapeError(f"{name}: expected real values, got complex {arr.dtype}")
    elif arr.dtype.kind not in "biuf":
        raise ShapeError(f"{name}: expected a real array, got {describe(value)}")
    else:
        try:
            with np.errstate(over="ignore"):  # a long double beyond float64: checked below
                out = np.array(arr, dtype=np.float64, copy=copy or mask is not None or None)
        except MemoryError:
            raise DataError(f"{name}: not enough memory for a float64 array of shape "
                            f"{arr.shape} ({format_bytes(arr.size * 8)})") from None
        if arr.dtype.kind == "f" and arr.dtype.itemsize > 8 and not all_finite(out):
            beyond = np.isinf(out) & ~np.isinf(arr)
            if beyond.any():
                where = tuple(int(i) for i in np.argwhere(beyond)[0])
                raise DataError(f"{name}: expected finite values, got {arr[where]!s} at "
                                f"index {where}, beyond the float64 range")
    if mask is not None:
        out[mask] = np.nan
    return out


def _copy(arr: np.ndarray, name: str) -> np.ndarray:
    try:
        return arr.copy()
    except MemoryError:
        raise DataError(f"{name}: not enough memory to copy an array of shape {arr.shape} "
                        f"({format_bytes(arr.size * 8)})") from None


def _from_objects(arr: np.ndarray, name: str, missing: bool) -> np.ndarray:
    """An object array (Python ints, Decimals, None, ...) as float64, entry by entry."""
    try:
        out = np.empty(arr.shape)
    except MemoryError:
        raise DataError(f"{name}: not enough memory for a float64 array of shape {arr.shape} "
                        f"({format_bytes(arr.size * 8)})") from None
    for where, item in np.ndenumerate(arr):
        if item is None or _is_pandas_na(item):
            if not missing:
                raise DataError(f"{name}: missing value ({describe(item)}) at index {where}; "
                                f"{name} cannot have missing values")
            out[where] = np.nan
        elif isinstance(item, bool | np.bool_):
            out[where] = float(item)
        elif isinstance(item, numbers.Real | Decimal):
            out[where] = _to_float(item, name, where)
        else:
            raise ShapeError(f"{name}: expected real numbers, got {describe(item)} at index "
                             f"{where}")
    return out


def _is_pandas_na(item: Any) -> bool:
    # pandas' NA marks a missing value; recognized by type so that pandas stays optional
    kind = type(item)
    return kind.__name__ in ("NAType", "NaTType") and kind.__module__.startswith("pandas")


def _to_float(item: Any, name: str, where: tuple[int, ...]) -> float:
    """A real number as a float; one beyond the float64 range is an error, not infinity."""
    at = f" at index {where}" if where else ""
    try:
        if type(item) is float:
            value = item  # (no floating-point state to switch: the common case, cheaply)
        else:
            with np.errstate(over="ignore"):  # a long double beyond float64
                value = float(item)
    except OverflowError:
        value = math.inf
    except (TypeError, ValueError):  # a signalling Decimal NaN, a broken __float__
        raise ShapeError(f"{name}: expected real numbers, got {describe(item)}{at}") from None
    if math.isinf(value) and not _is_infinite(item):
        raise DataError(f"{name}: expected finite values, got {describe(item)}{at}, beyond the "
                        f"float64 range (largest {np.finfo(np.float64).max:.4g})")
    return value


def _is_infinite(item: Any) -> bool:
    if isinstance(item, float | np.floating):
        return bool(np.isinf(item))
    return isinstance(item, Decimal) and item.is_infinite()


def as_matrix(
    value: Any,
    name: str,
    shape: tuple[int | None, int | None],
    *,
    vector_as: str = "none",
) -> np.ndarray:
    """A 2-D float array of the given shape (``None`` matches any size).

    Scalars become ``(1, 1)``. A 1-D array is read as a column (``vector_as="column"``), a row
    (``"row"``), or accepted only when it has one element (``"none"``).
    """
    arr = as_real_array(value, name)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        if vector_as == "column":
            arr = arr.reshape(-1, 1)
        elif vector_as == "row":
            arr = arr.reshape(1, -1)
        elif arr.size == 1:
            arr = arr.reshape(1, 1)
        else:
            raise ShapeError(
                f"{name}: expected a 2-D array of shape {_fmt(shape)}, got a 1-D array of "
                f"length {arr.size}"
            )
    if arr.ndim != 2 or any(
        s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)
    ):
        raise ShapeError(f"Incompatible dimensions of {name}: expected {_fmt(shape)} but found "
                         f"{arr.shape}")
    return arr


def as_square(value: Any, name: str) -> np.ndarray:
    """A square ``(n, n)`` float matrix with at least one row (a state matrix)."""
    A = as_matrix(value, name, (None, None))
    n = A.shape[0]
    if A.shape != (n, n):
        raise ShapeError(f"Incompatible dimensions of {name}: expected a square matrix but "
                         f"found {A.shape}")
    if n == 0:
        raise ShapeError(f"{name}: expected at least one state, got shape {A.shape}")
    return A


def _fmt(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"


def as_covariance(value: Any, name: str, n: int, *, positive: bool = False) -> np.ndarray:
    """A symmetric positive semi-definite (or definite) ``(n, n)`` matrix.

    Symmetry and definiteness are judged in the matrix's own units: entry ``(i, j)`` against
    ``sqrt(M_ii M_jj)``, and the eigenvalues of the correlation matrix ``D^-1 M D^-1``
    (``D = sqrt(diag M)``), so that ``diag(1e10, 1)`` is as definite as the identity and a
    verdict does not change when the states are rescaled. Asymmetry up to ``SYMMETRY_RTOL`` of
    that scale is round-off and is averaged away; more is an error.
    """
    arr = as_real_array(value, name)
    if arr.ndim == 0 and n > 1:
        raise ShapeError(f"Incompatible dimensions of {name}: expected ({n}, {n}) but found a "
                         f"scalar, which is a covariance only for one state; for {n} states "
                         f"with that variance each, give {arr[()]:g} * np.eye({n})")
    arr = as_matrix(arr, name, (n, n))
    if n == 1 and 0.0 <= arr[0, 0] <= 1e150 and (arr[0, 0] > 0.0 or not positive):
        return arr  # a variance: nothing more to check
    scale = float(np.max(np.abs(arr))) if arr.size else 0.0
    if scale > 1e150:  # its square, in the eigenvalue solver, would overflow
        raise ShapeError(f"{name}: entries up to {scale:.3g} are too large to be a usable "
                         "covariance (rescale the units)")
    var = np.diag(arr).copy()
    if (var < 0).any():
        i = int(np.argmin(var))
        raise ShapeError(f"{name}: expected a positive {'' if positive else 'semi-'}definite "
                         f"matrix, got the negative variance {var[i]:.3g} at ({i}, {i})")
    sd = np.sqrt(var)
    unit = np.outer(sd, sd)  # the scale of each entry
    asym = np.abs(arr - arr.T)
    if (asym > SYMMETRY_RTOL * unit).any():
        i, j = (int(k) for k in np.unravel_index(np.argmax(asym - SYMMETRY_RTOL * unit),
                                                 asym.shape))
        raise ShapeError(
            f"{name}: expected a symmetric matrix, got {name}[{i}, {j}] = {arr[i, j]:.6g} but "
            f"{name}[{j}, {i}] = {arr[j, i]:.6g}"
        )
    arr = 0.5 * (arr + arr.T)
    if not n:
        return arr
    live = sd > 0
    if positive and not live.all():
        i = int(np.flatnonzero(~live)[0])
        raise ShapeError(f"{name}: expected a positive definite matrix, got a zero variance at "
                         f"({i}, {i})")
    # a zero variance forces its row and column to zero
    dead_rows = np.abs(arr[~live]).max(initial=0.0) > 0
    corr = arr[np.ix_(live, live)] / unit[np.ix_(live, live)]
    low = float(np.linalg.eigvalsh(corr)[0]) if live.sum() > 1 else 1.0
    if positive and low <= DEFINITE_RTOL:
        raise ShapeError(
            f"{name}: expected a positive definite matrix, got smallest eigenvalue "
            f"{np.linalg.eigvalsh(arr)[0]:.3g} (of its correlation matrix: {low:.3g})"
        )
    if low < -DEFINITE_RTOL or dead_rows:
        raise ShapeError(
            f"{name}: expected a positive semi-definite matrix, got smallest eigenvalue "
            f"{np.linalg.eigvalsh(arr)[0]:.3g}"
            + ("" if dead_rows else f" (of its correlation matrix: {low:.3g})")
        )
    return arr


def as_state(value: Any, name: str, n: int) -> np.ndarray:
    """A state vector ``(n,)``; a scalar is accepted when ``n == 1``."""
    arr = as_real_array(value, name)
    scalar = arr.ndim == 0
    if scalar:
        arr = arr.reshape(1)
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.shape != (n,):
        hint = (f"; a scalar is a state only for n = 1: give {n} values"
                if scalar and n > 1 else "")
        raise ShapeError(f"Incompatible dimensions of {name}: expected ({n},) but found "
                         f"{arr.shape}{hint}")
    refuse_huge(arr, name)
    return arr


def squares_fit(arr: np.ndarray) -> bool:
    """Whether the sum of squares is finite, in one pass: then there is no NaN, no infinity and
    no entry above ``LARGEST`` (otherwise the caller looks closer)."""
    axes = string.ascii_letters[:arr.ndim]
    with np.errstate(over="ignore", invalid="ignore"):
        total = float(np.einsum(f"{axes},{axes}->", arr, arr))  # no temporary, any layout
    return math.isfinite(total)


def refuse_huge(arr: np.ndarray, name: str, where: str = "index") -> None:
    """Refuse a data value whose square overflows float64 (NaN and infinity pass here).

    ``where="sample"`` reports the position as sample and component of an (..., N, k) record.
    """
    if squares_fit(arr):
        return
    with np.errstate(invalid="ignore"):
        huge = np.abs(arr) > LARGEST
    if not huge.any():
        return
    idx = tuple(int(i) for i in np.argwhere(huge)[0])
    at = (f"sample {idx[-2]} (component {idx[-1]})" if where == "sample" and len(idx) >= 2
          else f"index {idx}")
    raise DataError(f"{name}: value {arr[idx]:.4g} at {at} is too large: its square overflows "
                    f"float64, and the estimators weigh squared residuals (magnitudes up to "
                    f"{LARGEST:.3g} are usable; rescale the units)")


def as_outputs(y: Any, p: int, name: str = "y") -> np.ndarray:
    """Measurements ``(..., N, p)``; NaN marks a missing value, infinity is an error.

    A 1-D array is a single series of a one-output model.
    """
    y = series_blocks(y, name)
    arr = as_real_array(y, name, allow_nan=True, allow_inf=True, copy=False)
    if arr.ndim == 1 and p == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim < 2 or arr.shape[-1] != p:
        raise ShapeError(
            f"Incompatible dimensions of {name}: expected (N, {p}) for a model with {p} "
            f"output(s) but found {arr.shape}{_transposed_hint(arr.shape, p)}"
        )
    if arr.shape[-2] == 0:
        raise ShapeError(f"{name}: expected at least one sample, got {arr.shape}")
    if not squares_fit(arr):  # NaN (missing), infinity, or a value too large
        if np.isinf(arr).any():
            idx = np.argwhere(np.isinf(arr))[0]
            raise DataError(f"{name}: infinite value at sample {int(idx[-2])} (component "
                            f"{int(idx[-1])}); use NaN for a missing measurement")
        refuse_huge(arr, name, "sample")
    return arr


# What an estimator does with a missing (NaN) input: refuse it, or hold the last value given.
INPUT_POLICIES = ("complete", "hold")


def as_input_policy(value: Any) -> str:
    """The ``inputs=`` policy of an estimator: "complete" (a missing input is an error) or
    "hold" (a missing input keeps the last value, as a zero-order hold would)."""
    return as_choice(value, "inputs", INPUT_POLICIES)


def hold_missing(arr: np.ndarray, name: str) -> np.ndarray:
    """``arr`` (..., N, m) with each NaN replaced by the last value before it in its component
    (a copy when there is one); a NaN with no value before it is an error naming the sample."""
    missing = np.isnan(arr)
    if not missing.any():
        return arr
    first = missing[..., 0, :]
    if first.any():
        idx = np.argwhere(first)[0]
        raise DataError(f"{name}: missing input at sample 0 (component {int(idx[-1])}) with "
                        "inputs='hold': there is no earlier value to hold; give the first "
                        "sample's inputs")
    N = arr.shape[-2]
    ticks = np.where(missing, 0, np.arange(N)[:, None])
    last = np.maximum.accumulate(ticks, axis=-2)
    return np.take_along_axis(arr, last, axis=-2)


def held_inputs(u: Any, inputs: Any, m: int, name: str = "u") -> Any:
    """``u`` as an estimator with the ``inputs=`` policy reads it: as it is for "complete"
    (checked later, where a missing input is an error), each NaN filled with the last value
    before it for "hold" (:func:`hold_missing`)."""
    if as_input_policy(inputs) == "complete" or u is None:
        return u
    arr = as_real_array(series_blocks(u, name), name, allow_nan=True, allow_inf=True,
                        copy=False, mask_missing=True)  # NaN, None, pd.NA, masked: held
    if arr.ndim == 1 and m == 1:
        arr = arr.reshape(-1, 1)
    return hold_missing(arr, name) if arr.ndim >= 2 and arr.shape[-2] else arr


def as_inputs(u: Any, m: int, N: int | None, *, required: bool, name: str = "u") -> np.ndarray:
    """Inputs ``(..., N, m)``. ``None`` means zero input, allowed only when not ``required``.

    ``N=None`` takes the number of samples from ``u`` itself (at least one), for a caller such as
    a simulation that has nothing else to count them by.
    """
    size = "N" if N is None else N
    if u is None:
        if required or N is None:
            raise ShapeError(f"{name}: expected inputs of shape ({size}, {m}) since the model's "
                             "B or D is nonzero, got None")
        return np.zeros((N, m))
    u = series_blocks(u, name)
    arr = as_real_array(u, name, allow_nan=True, allow_inf=True, copy=False, mask_missing=False)
    if arr.ndim == 1 and m == 1:
        arr = arr.reshape(-1, 1)
    if (arr.ndim < 2 or arr.shape[-1] != m or arr.shape[-2] == 0
            or (N is not None and arr.shape[-2] != N)):
        raise ShapeError(f"Incompatible dimensions of {name}: expected ({size}, {m}) but found "
                         f"{arr.shape}{_transposed_hint(arr.shape, m, N)}")
    if not squares_fit(arr):
        if not all_finite(arr):
            idx = np.argwhere(~np.isfinite(arr))[0]
            raise DataError(f"{name}: non-finite input {arr[tuple(idx)]} at sample "
                            f"{int(idx[-2])} (component {int(idx[-1])}); inputs cannot be "
                            "missing (inputs='hold' keeps the last value given)")
        refuse_huge(arr, name, "sample")
    return arr


def series_blocks(value: Any, name: str) -> Any:
    """A pandas record as the estimators read it. Its time stamps must be evenly spaced
    (:func:`_check_stamps`); a MultiIndex ``(series, time)`` holds one record per series,
    returned as an ``(S, N, k)`` array, the series in the order they come. Anything else is
    returned as it is."""
    if type(value).__module__.partition(".")[0] != "pandas":  # pandas stays optional
        return value
    index = getattr(value, "index", None)
    if type(index).__name__ != "MultiIndex":
        _check_stamps(index, name)
        return value
    if len(index) == 0:
        return value  # refused as an empty record by the caller
    outer = index.droplevel(-1)
    codes, labels = outer.factorize()
    starts = np.flatnonzero(np.diff(codes)) + 1
    if len(starts) != len(labels) - 1:  # a series' rows are not together
        i = int(starts[np.argmax(codes[starts] < codes[starts - 1])]) if len(starts) else 0
        raise ShapeError(f"{name}: the rows of series {outer[i]!r} are not together (row {i}); "
                         "sort the rows by series, then time")
    sizes = np.diff([0, *starts.tolist(), len(codes)])
    if (sizes != sizes[0]).any():
        j = int(np.argmax(sizes != sizes[0]))
        raise ShapeError(f"{name}: series {labels[j]!r} has {sizes[j]} rows but series "
                         f"{labels[0]!r} has {sizes[0]}; a batch needs records of one length "
                         "(pad the shorter with NaN rows, or run each series alone)")
    time, N = index.get_level_values(-1), int(sizes[0])
    for k in range(len(labels)):  # each series' time stamps, as one record's would be
        _check_stamps(time[k * N:(k + 1) * N], f"{name}[{labels[k]!r}]")
    arr = value.to_numpy()
    return arr.reshape(len(labels), N, -1)


def _check_stamps(index: Any, name: str) -> None:
    """Refuse a pandas record whose time stamps are not evenly spaced: its rows are read as
    consecutive samples, so a dropped row would silently shift every later sample."""
    if type(index).__name__ not in ("DatetimeIndex", "TimedeltaIndex") or len(index) < 2:
        return  # only time stamps can be off the grid; numbered rows are samples
    ticks = np.asarray(index.asi8)
    steps = np.diff(ticks)
    bad = (steps != steps[0]) | (steps <= 0) | (ticks[1:] == np.iinfo(np.int64).min)
    if not bad.any():
        return
    i = int(np.flatnonzero(bad)[0]) + 1
    raise DataError(f"{name}: the time stamps are not evenly spaced: row {i} is at {index[i]} "
                    f"after {index[i - 1]}, while the first step is {index[1] - index[0]}; put "
                    f"the record on the sample grid with xhat.on_grid({name}, period) (a "
                    "missing time stamp becomes a missing sample)")


def _transposed_hint(shape: tuple[int, ...], width: int, N: int | None = None) -> str:
    """The fix for a record given with time along its columns, when its shape says so."""
    if (len(shape) >= 2 and shape[-2] == width and shape[-1] != width
            and (N is None or shape[-1] == N)):
        return "; transpose it (time runs along rows, one column per signal)"
    return ""


def as_probability(level: Any, name: str = "level") -> float:
    """A probability strictly between 0 and 1: a real number (a 0-d real array will do), not a
    string, a bool or a complex number."""
    if isinstance(level, np.ndarray) and level.ndim == 0 and level.dtype.kind in "iuf":
        level = level[()]
    if isinstance(level, bool | np.bool_) or not isinstance(level, numbers.Real | Decimal):
        raise ShapeError(f"{name}: expected a number in (0, 1), got {describe(level)}")
    try:
        value = float(level)
    except (TypeError, ValueError, OverflowError):
        raise ShapeError(f"{name}: expected a number in (0, 1), got {describe(level)}") from None
    if not 0.0 < value < 1.0:
        raise ShapeError(f"{name}: expected a number in (0, 1), got {value}")
    return value


def as_choice(value: Any, name: str, choices: Sequence[str]) -> str:
    """One of a fixed set of strings."""
    if not isinstance(value, str) or value not in choices:
        given = repr(value) if isinstance(value, str) else describe(value)
        raise ShapeError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {given}")
    return str(value)


# The library's words for the two estimates of a filter, and MATLAB's (kalman's form) as aliases.
ESTIMATE_KINDS = {"predicted": "predicted", "filtered": "filtered",
                  "delayed": "predicted", "current": "filtered"}


def as_estimate_kind(value: Any, name: str) -> str:
    """"predicted" (x(k|k-1)) or "filtered" (x(k|k)); MATLAB's "delayed" and "current" are
    accepted as aliases of them."""
    if not isinstance(value, str) or value not in ESTIMATE_KINDS:
        given = repr(value) if isinstance(value, str) else describe(value)
        raise ShapeError(f"{name}: expected 'predicted' (x(k|k-1), MATLAB's 'delayed') or "
                         f"'filtered' (x(k|k), MATLAB's 'current'), got {given}")
    return ESTIMATE_KINDS[value]


def as_positive_int(value: Any, name: str, *, minimum: int = 1) -> int:
    """An integer no smaller than ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ShapeError(f"{name}: expected an integer >= {minimum}, got {describe(value)}")
    if value < minimum:
        raise ShapeError(f"{name}: expected an integer >= {minimum}, got {value}")
    return int(value)


def model_and_data(model: Any, y: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
    """Check that ``model`` is a LinearModel and normalize one record ``y`` (N, p), ``u`` (N, m)."""
    check_model(model)
    return as_record(y, u, model.p, model.m, required=model.inputs_required)


def as_record(
    y: Any, u: Any, p: int, m: int, *, required: bool
) -> tuple[np.ndarray, np.ndarray]:
    """One record: measurements ``y`` (N, p) and inputs ``u`` (N, m), C-contiguous."""
    y = as_outputs(y, p)
    if y.ndim != 2:
        raise ShapeError(f"Incompatible dimensions of y: expected (N, {p}) but found {y.shape}")
    u = as_inputs(u, m, y.shape[0], required=required)
    if u.ndim != 2:
        raise ShapeError(f"Incompatible dimensions of u: expected ({y.shape[0]}, {m}) but "
                         f"found {u.shape}")
    return contiguous(y, "y"), contiguous(u, "u")


def as_batch(
    model: Any, y: Any, u: Any
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Records with leading batch dimensions: ``y`` (..., N, p) and ``u`` (N, m) shared or
    (..., N, m) per series. Returns ``y`` (S, N, p), ``u`` (1 or S, N, m), the batch shape."""
    check_model(model)
    return as_batch_record(y, u, model.p, model.m, required=model.inputs_required)


def as_batch_record(
    y: Any, u: Any, p: int, m: int, *, required: bool
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """``as_batch`` for given sizes: ``y`` (S, N, p), ``u`` (1 or S, N, m), batch shape."""
    y = as_outputs(y, p)
    batch, N = y.shape[:-2], y.shape[-2]
    if 0 in batch:
        raise ShapeError(f"y: expected at least one series, got an empty batch: shape {y.shape}")
    u = as_inputs(u, m, N, required=required)
    if u.ndim > 2 and u.shape[:-2] != batch:
        raise ShapeError(f"Incompatible dimensions of u: expected "
                         f"{_one_of((N, m), (*batch, N, m))} to match y, but found {u.shape}")
    y3 = contiguous(y.reshape(-1, N, p), "y")
    u3 = contiguous(u.reshape(int(np.prod(u.shape[:-2], dtype=int)), N, m), "u")
    return y3, u3, batch


def contiguous(arr: np.ndarray, name: str) -> np.ndarray:
    """``arr`` C-contiguous (a copy of a strided view), or a DataError giving the size."""
    try:
        return np.ascontiguousarray(arr)
    except MemoryError:
        raise DataError(f"{name}: not enough memory for a contiguous copy of shape {arr.shape} "
                        f"({format_bytes(arr.size * 8)})") from None


def as_batch_state(value: Any, name: str, n: int, batch: tuple[int, ...]) -> np.ndarray:
    """An initial state shared (n,) or per series (..., n); returns (1 or S, n)."""
    arr = as_real_array(value, name)
    if arr.ndim <= 1 or (arr.ndim == 2 and not batch and 1 in arr.shape):
        return as_state(arr, name, n).reshape(1, n)
    if arr.shape != (*batch, n):
        raise ShapeError(f"Incompatible dimensions of {name}: expected "
                         f"{_one_of((n,), (*batch, n))} but found {arr.shape}")
    refuse_huge(arr, name)
    return np.ascontiguousarray(arr.reshape(-1, n))


def _one_of(*shapes: tuple[int, ...]) -> str:
    """The distinct shapes, in order, as "(2,)" or "(2,) or (3, 2)"."""
    return " or ".join(dict.fromkeys(str(tuple(s)) for s in shapes))


def check_model(model: Any) -> None:
    """Refuse anything but an xhat.LinearModel, naming the argument ``model``."""
    from .model import LinearModel  # the model module itself validates through this one

    if not isinstance(model, LinearModel):
        raise ShapeError(f"model: expected an xhat.LinearModel, got {type(model).__name__}")
