"""What the pictures of :mod:`xhat.plot` share: estimates read from any result, the time axis,
the axes a drawing goes into, the words for the methods' keys and their colours, a confidence
level's z and its words."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from .exceptions import ShapeError
from .kalman import confidence_bounds

# The words a legend shows for the keys that the lab and ``xhat estimate --method`` use.
WORDS = {
    "kalman": "time-varying Kalman filter",
    "current": "Kalman filter, current x(k|k)",
    "steady": "steady-state Kalman filter",
    "estimator": "estimator system (fixed gain)",
    "smoother": "RTS smoother",
    "batch": "full information (batch)",
    "mhe": "moving horizon estimation",
    "lmi": "LMI-designed gain",
    "truth": "true state",
}
# One colour and dash per method wherever it appears, so that the figures read together; the
# dashes keep curves that coincide (the steady filter and the estimator system) both visible.
COLORS = {"kalman": "tab:red", "steady": "tab:orange", "estimator": "tab:green",
          "batch": "tab:purple", "lmi": "tab:brown", "mhe": "tab:pink", "smoother": "tab:cyan",
          "current": "tab:olive"}
_SPARE = ("tab:blue", "tab:gray", "tab:olive", "tab:cyan", "tab:pink", "tab:brown")
_DASHES: tuple[Any, ...] = ("-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)))
TRUTH = "black"


def words(key: str) -> str:
    """The legend's words for a method's key (the key itself when it is not a known one)."""
    return WORDS.get(key, key)


def style(key: str, index: int) -> dict[str, Any]:
    """Colour and dash of the ``index``-th method drawn, by its key."""
    color = COLORS.get(key, _SPARE[index % len(_SPARE)])
    return {"color": color, "linestyle": _DASHES[index % len(_DASHES)]}


@dataclass(frozen=True, eq=False)
class Series:
    """One method's estimates of ``x[0..N-1]``: means (N, n), bounds (N, n) or None."""

    key: str
    means: np.ndarray
    lower: np.ndarray | None
    upper: np.ndarray | None

    @property
    def label(self) -> str:
        return words(self.key)


def _rows(arr: Any, what: str, n: int, samples: int | None, depth: int) -> np.ndarray:
    """``arr`` as a float array (rows, n, ...) with ``depth`` trailing axes of size n."""
    try:
        a = np.asarray(arr, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{what}: expected numbers, got {type(arr).__name__}") from None
    if depth == 1 and a.ndim == 1 and n == 1:
        a = a[:, None]
    want = "(N, n)" if depth == 1 else "(N, n, n)"
    if a.ndim != depth + 1 or a.shape[1:] != (n,) * depth:
        raise ShapeError(f"{what}: expected an array of shape {want} with n = {n} (one series), "
                         f"got shape {a.shape}")
    if samples is not None and a.shape[0] not in (samples, samples + 1):
        raise ShapeError(f"{what}: expected N = {samples} or N + 1 = {samples + 1} rows (the "
                         f"record's samples), got {a.shape[0]}")
    return a


def _parts(result: Any) -> tuple[Any, Any, Any, Any]:
    """(means, covariances, lower, upper) of any of xhat's results, or of a plain array."""
    if hasattr(result, "predicted_means"):  # a Kalman filter run: x(k|k-1), an innovation form
        return result.predicted_means, result.predicted_covariances, None, None
    if hasattr(result, "means"):
        return (result.means, getattr(result, "covariances", None),
                getattr(result, "lower", None), getattr(result, "upper", None))
    return result, None, None, None


def series(key: str, result: Any, n: int, samples: int | None, level: float,
           what: str) -> Series:
    """A result as a :class:`Series` (its first ``samples`` rows; all when None)."""
    means, cov, lower, upper = _parts(result)
    if means is None:
        raise ShapeError(f"{what}: has no estimates (means)")
    means = _rows(means, what, n, samples, 1)
    rows = means.shape[0] if samples is None else samples
    if cov is not None:
        cov = _rows(cov, f"{what}.covariances", n, samples, 2)
        if cov.shape[0] < rows:
            raise ShapeError(f"{what}.covariances: expected {rows} rows like the means, got "
                             f"{cov.shape[0]}")
        lower, upper = confidence_bounds(means[:rows], cov[:rows], level)
    elif lower is not None and upper is not None:
        lower = _rows(lower, f"{what}.lower", n, samples, 1)[:rows]
        upper = _rows(upper, f"{what}.upper", n, samples, 1)[:rows]
    else:
        lower = upper = None
    return Series(key, means[:rows], lower, upper)


def many(results: Any, n: int, samples: int | None, level: float) -> list[Series]:
    """Every result of a mapping ``{key: result}`` as a :class:`Series`, over the samples that
    all of them cover (the record's N when ``samples`` is given)."""
    if not isinstance(results, Mapping):
        raise ShapeError(f"results: expected a dict {{name: result}}, got "
                         f"{type(results).__name__}")
    if not results:
        raise ShapeError("results: expected at least one estimate, got an empty dict")
    out = [series(str(k), r, n, samples, level, f"results[{k!r}]") for k, r in results.items()]
    rows = min(s.means.shape[0] for s in out)
    return [trim(s, rows) for s in out]


def trim(s: Series, rows: int) -> Series:
    """The first ``rows`` samples of a series."""
    lower = None if s.lower is None else s.lower[:rows]
    upper = None if s.upper is None else s.upper[:rows]
    return Series(s.key, s.means[:rows], lower, upper)


def truth_rows(truth: Any, n: int, rows: int) -> np.ndarray | None:
    """The true states (N or N+1, n) cut to ``rows`` samples; None stays None."""
    if truth is None:
        return None
    t = _rows(truth, "truth", n, None, 1)
    if t.shape[0] < rows:
        raise ShapeError(f"truth: expected at least {rows} rows (one per sample), got "
                         f"{t.shape[0]}")
    return t[:rows]


def timeline(model: Any, rows: int) -> tuple[np.ndarray, str]:
    """Times of ``rows`` samples and the axis label: the model's unit when T is known."""
    T = None if model is None else getattr(model, "T", None)
    if T is None:
        return np.arange(rows, dtype=float), "sample k"
    return T * np.arange(rows, dtype=float), "time (s)"


def state_name(model: Any, i: int) -> str:
    return f"x{i + 1}" if model is None else model.state_names[i]


def axes_for(ax: Any, count: int, *, rows: int, cols: int = 1, size: tuple[float, float],
             heights: Sequence[float] | None = None) -> tuple[Figure, list[Axes]]:
    """The ``count`` axes a drawing needs: given (``ax``) or laid out in a new figure.

    A new figure is ``rows x cols`` panels (read by columns), each ``size`` inches; a given
    ``ax`` must be exactly ``count`` Axes (one Axes when ``count`` is 1).
    """
    if ax is None:
        fig = Figure(figsize=(size[0] * cols, size[1] * rows), layout="constrained")
        grid = fig.subplots(rows, cols, squeeze=False,
                            gridspec_kw=None if heights is None else {"height_ratios": heights})
        return fig, list(grid.ravel(order="F"))[:count]
    given = [ax] if isinstance(ax, Axes) else list(np.ravel(np.asarray(ax, dtype=object)))
    if len(given) != count or not all(isinstance(a, Axes) for a in given):
        kinds = ", ".join(sorted({type(a).__name__ for a in given})) or "nothing"
        raise ShapeError(f"ax: expected {count} matplotlib Axes ({'one' if count == 1 else count}"
                         f" panel{'s' if count > 1 else ''} for this picture), got "
                         f"{len(given)} ({kinds})")
    fig = given[0].figure
    while not isinstance(fig, Figure):  # a SubFigure: its root Figure is what is saved
        fig = fig.figure
    return fig, given


def finish(ax: Axes, title: str, xlabel: str, ylabel: str) -> None:
    """Title, labels, grid and a legend when something is labelled."""
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[1]:
        ax.legend(loc="best", fontsize=8)


def limits(ax: Axes, *arrays: np.ndarray | None, margin: float = 0.15) -> None:
    """Fit the vertical axis to ``arrays`` (what the picture is about), so that a noisier
    overlay (the measurements) does not squash it; the margin is relative to their span."""
    values = [np.asarray(a, dtype=float).ravel() for a in arrays if a is not None]
    values = [v[np.isfinite(v)] for v in values]
    values = [v for v in values if v.size]
    if not values:
        return
    lo = min(float(v.min()) for v in values)
    hi = max(float(v.max()) for v in values)
    span = hi - lo if hi > lo else (abs(hi) or 1.0)  # a flat curve: its own size
    ax.set_ylim(lo - margin * span, hi + margin * span)


def _z(level: float) -> float:
    # from the tail, 1 - level, which stays exact for a level next to 1
    return -NormalDist().inv_cdf(0.5 * (1.0 - level))


def _pct(level: float) -> str:
    return f"{100 * level:g} %"
