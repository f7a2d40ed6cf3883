"""The time grid of a logged CSV record: time stamps (seconds, or ISO 8601 date-times) read,
put on the grid of one sample a period (a missing stamp is a missing sample), and the grid's
times written back in the column's own notation."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from decimal import Decimal, localcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._matfile import _quote
from ._numbers import _decimal
from .exceptions import DataError

if TYPE_CHECKING:
    from .io import Record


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
        return replace(record, u=record.u[last], y=spread(record.y), x=spread(record.x),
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
