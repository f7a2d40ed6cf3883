"""A CSV record's table: the header (``u1.. x1.. y1..``, a time column), then one line of
ASCII decimal numbers per sample, each checked where it stands (file, line, column)."""

from __future__ import annotations

import csv
import io as _io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._columns import _KIND
from ._files import _decode
from ._matfile import _brief, _quote
from ._numbers import _SPACES, _decimal, _hint
from .exceptions import DataError

_COLUMN = re.compile(r"([uxy])([1-9][0-9]{0,5})", re.IGNORECASE)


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

