"""Shared pieces of the benchmark suite: result rows, timing, comparisons, peer imports."""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass
class Row:
    """One line of the results table.

    ``seconds`` is the median wall time of one call (one run over ``n`` units); ``per_unit``
    the median time per unit (a filter step, an MHE update, a series-step, a call);
    ``ratio`` this tool's time per unit divided by the case's xhat reference time per unit
    (so a peer with ratio 1000 is 1000 times slower than xhat).
    """

    case: str
    tool: str
    n: int | None = None
    unit: str = "step"
    seconds: float | None = None
    per_unit: float | None = None
    ratio: float | None = None
    target: str = ""
    passed: bool | None = None
    max_diff: float | None = None
    diff_what: str = ""
    note: str = ""
    status: str = "ok"  # ok | unavailable | cannot | skipped | error
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key, value in d.items():
            if isinstance(value, float) and not math.isfinite(value):
                d[key] = None
        return d


@contextlib.contextmanager
def quiet_c_stdout():
    """Send file descriptor 1 to /dev/null: OSQP's C code prints "Polishing not needed"
    whatever its ``verbose`` setting."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def timed(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> tuple[float, Any, list[float]]:
    """Median wall time of ``fn()`` over ``repeats`` runs after ``warmup`` untimed runs."""
    result = None
    for _ in range(warmup):
        result = fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), result, times


def timed_group(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1
                ) -> dict[str, tuple[float, Any, list[float]]]:
    """Time several functions side by side: round-robin, so drifts in machine speed hit every
    one of them alike. Returns ``{name: (median, last result, times)}``."""
    results: dict[str, Any] = {}
    for _ in range(warmup):
        for name, fn in fns.items():
            results[name] = fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(max(1, repeats)):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            results[name] = fn()
            times[name].append(time.perf_counter() - t0)
    return {name: (float(np.median(times[name])), results[name], times[name]) for name in fns}


def rel_diff(a: Any, b: Any) -> float:
    """``max |a - b| / max |b|``: the relative maximum difference used throughout."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    scale = float(np.max(np.abs(b))) if b.size else 1.0
    return float(np.max(np.abs(a - b)) / max(scale, 1e-300)) if b.size else 0.0


def abs_diff(a: Any, b: Any) -> float:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b))) if b.size else 0.0


def optional_import(name: str) -> tuple[Any | None, str]:
    """Import a peer; on any failure return ``(None, reason)`` so the table can say so."""
    try:
        return importlib.import_module(name), ""
    except Exception as exc:  # a peer broken on this Python/numpy is "unavailable"
        return None, f"{type(exc).__name__}: {exc}"[:160]


def unavailable(case: str, tool: str, reason: str, target: str = "") -> Row:
    return Row(case, tool, target=target, status="unavailable", note=reason)


def failed_row(case: str, tool: str, exc: BaseException, target: str = "") -> Row:
    return Row(case, tool, target=target, status="error",
               note=f"{type(exc).__name__}: {exc}"[:200])


def version_of(distribution: str) -> str:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "unavailable"


def sci(n: int) -> str:
    """10**6 -> '1e6', 20000 -> '2e4', 2000 -> '2000'."""
    if n >= 10000:
        mant, exp = f"{n:.0e}".split("e")
        if float(mant) * 10 ** int(exp) == n:
            return f"{mant}e{int(exp)}"
    return str(n)
