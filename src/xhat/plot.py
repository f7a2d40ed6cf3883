"""Pictures of estimates (the lab's section 9, and a user's own record), drawn with matplotlib's
object API: every figure is a :class:`matplotlib.figure.Figure` of its own, no pyplot state is
touched, and nothing needs a screen.

Each drawing function returns the figure and accepts ``ax=``, the axes to draw into (one per
panel the picture has, in the order its docstring gives); without it the function lays out a new
figure. The time axis is in seconds when the model knows its sample time ``T``, in samples k
otherwise. :func:`lab_figures` and :func:`record_figures` draw whole sets, :func:`save_figure`
writes one as PNG, SVG or PDF by the file's extension and :func:`svg_text` gives the inline
``<svg>`` element of an HTML page.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure

from . import _figures as F
from ._figure_sets import lab_figures, record_figures, save_figure, svg_text
from ._figures import _pct, _z
from ._filter_figures import _steady, plot_innovations, plot_riccati
from ._validate import as_probability
from .exceptions import ShapeError

if TYPE_CHECKING:
    from .model import LinearModel

# Every public name is here: a Kalman run's pictures live in xhat._filter_figures, the sets of
# pictures and their files in xhat._figure_sets (which takes the single pictures from here).
__all__ = [
    "lab_figures",
    "plot_bound_widths",
    "plot_bounds",
    "plot_data",
    "plot_drain",
    "plot_estimates",
    "plot_innovations",
    "plot_riccati",
    "record_figures",
    "save_figure",
    "svg_text",
]


def _n(model: Any, fallback: int) -> int:
    return fallback if model is None else int(model.n)


def _first_width(results: Mapping[str, Any]) -> int:
    """The number of states, read from the first result (when no model is given)."""
    means = F._parts(next(iter(results.values())))[0] if isinstance(results, Mapping) and \
        results else None
    a = np.asarray(means, dtype=float) if means is not None else np.zeros((0, 1))
    return 1 if a.ndim < 2 else int(a.shape[-1])


def plot_estimates(results: Mapping[str, Any], *, model: LinearModel | None = None,
                   truth: Any = None, reference: str | None = None, ax: Any = None) -> Figure:
    """Several methods' estimates overlaid, and their differences from a reference.

    For each state i, two panels: the estimates of ``x_i`` (and the true state) overlaid, then
    ``means - reference`` for every other method, where the methods that look alike above can be
    told apart. The vertical axes fit the estimates, never a noisier measurement.

    Parameters
    ----------
    results : dict of str to result
        Name to estimate: a :class:`~xhat.KalmanResult` (its predictions ``x(k|k-1)``), a
        smoother, batch or MHE result, the lab's ``MethodResult``, or an (N, n) array. Known
        names (``"kalman"``, ``"steady"``, ``"mhe"``, ...) are shown in words.
    model : LinearModel, optional
        Gives the time unit (``model.T``) and the state names.
    truth : (N, n) array_like, optional
        The true states, drawn in black.
    reference : str, optional
        The name in ``results`` that the differences are taken from, or ``"truth"`` (the
        errors). Default: the first name; the truth when there is one result and a truth.
        With one result and no truth there is no second panel.
    ax : Axes or sequence of Axes, optional
        Two per state (overlay, differences), or one per state without differences.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> import numpy as np
    >>> from xhat.plot import plot_estimates
    >>> fig = plot_estimates({"kalman": np.zeros((5, 1)), "mhe": np.ones((5, 1))})
    >>> [a.get_title() for a in fig.axes][1]
    'x1: difference from the time-varying Kalman filter'
    """
    n = _n(model, _first_width(results))
    found = F.many(results, n, None, 0.95)
    rows = found[0].means.shape[0]
    x_true = F.truth_rows(truth, n, rows)
    if reference is None:
        reference = found[0].key if len(found) > 1 or x_true is None else "truth"
    by_key = {s.key: s for s in found}
    if reference == "truth" and x_true is None:
        raise ShapeError("reference: 'truth' needs the truth= argument, which is None")
    if reference != "truth" and reference not in by_key:
        raise ShapeError(f"reference: expected one of {sorted(by_key)} or 'truth', got "
                         f"{reference!r}")
    compare = len(found) > 1 or reference == "truth"
    per = 2 if compare else 1
    fig, axes = F.axes_for(ax, per * n, rows=per * n, size=(9.0, 2.6),
                           heights=[3, 2] * n if compare else None)
    t, xlabel = F.timeline(model, rows)
    ref = x_true if reference == "truth" else by_key[reference].means
    ref_words = "the true state" if reference == "truth" else f"the {F.words(reference)}"
    for i in range(n):
        name = F.state_name(model, i)
        top = axes[per * i]
        if x_true is not None:
            top.plot(t, x_true[:, i], color=F.TRUTH, linewidth=1.6, label="true state")
        for j, s in enumerate(found):
            top.plot(t, s.means[:, i], linewidth=1.2, label=s.label, **F.style(s.key, j))
        F.limits(top, x_true, *(s.means[:, i] for s in found))
        F.finish(top, f"{name}: estimates of {len(found)} method"
                 f"{'s' if len(found) > 1 else ''} overlaid", xlabel, name)
        if not compare:
            continue
        low = axes[per * i + 1]
        low.axhline(0.0, color="0.5", linewidth=0.8)
        for j, s in enumerate(found):
            if s.key != reference:
                low.plot(t, s.means[:, i] - ref[:, i], linewidth=1.2, label=s.label,
                         **F.style(s.key, j))
        F.finish(low, f"{name}: difference from {ref_words}", xlabel, f"{name} - reference")
    return fig


def _measured_states(model: Any, y: Any, u: Any, rows: int) -> tuple[np.ndarray, str] | None:
    """``pinv(C) (y - D u)``, the states the measurements alone suggest, when C has full
    column rank (for the tank ``y / kv``); None otherwise."""
    if model is None or y is None or model.time_varying:
        return None
    C = model.C
    if np.linalg.matrix_rank(C) < model.n:
        return None
    yy = _outputs(model, y)[:rows]
    label = "y / C" if C.shape == (1, 1) else "pinv(C) y"
    if u is not None and model.m and model.D.any():
        yy = yy - _inputs(model, u, yy.shape[0])[:rows] @ model.D.T
        label = "(y - D u) / C" if C.shape == (1, 1) else "pinv(C) (y - D u)"
    return yy @ np.linalg.pinv(C).T, label


def _outputs(model: Any, y: Any) -> np.ndarray:
    p = int(model.p)
    try:
        a = np.asarray(y, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"y: expected numbers, got {type(y).__name__}") from None
    if a.ndim == 1 and p == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[1] != p or a.shape[0] < 1:
        raise ShapeError(f"y: expected an array of shape (N, {p}) (p = {p} outputs of the "
                         f"model), got shape {a.shape}")
    return a


def _inputs(model: Any, u: Any, rows: int) -> np.ndarray:
    m = int(model.m)
    try:
        a = np.asarray(u, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"u: expected numbers, got {type(u).__name__}") from None
    if a.ndim == 1 and m == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[1] != m or a.shape[0] < rows:
        raise ShapeError(f"u: expected an array of shape ({rows}, {m}) (one row per sample of "
                         f"y, m = {m} inputs of the model), got shape {a.shape}")
    return a[:rows]


def plot_bounds(result: Any, *, model: LinearModel | None = None, y: Any = None, u: Any = None,
                truth: Any = None, level: float = 0.95, name: str = "kalman",
                ax: Any = None) -> Figure:
    """One method's estimate with its confidence bounds, the true state and the measurements
    mapped to the states (``y / C``, when C has full column rank); one panel per state.

    Parameters
    ----------
    result : result or (N, n) array
        As a value of :func:`plot_estimates`' ``results``; the bounds come from its
        covariances at ``level`` (none drawn when it has none).
    model : LinearModel, optional
        The time unit, the state names and C, D for ``y / C``.
    y : (N, p) array_like, optional
        The measurements; drawn as dots (the axes fit the estimate, so some may fall outside).
    u : (N, m) array_like, optional
        The inputs, for ``y - D u`` when D is not zero.
    truth : (N, n) array_like, optional
        The true states.
    level : float
        Confidence level of the bounds, in (0, 1).
    name : str
        The method's name, shown in words (``"kalman"``: "time-varying Kalman filter").
    ax : Axes or sequence of Axes, optional
        One per state.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.plot import plot_bounds
    >>> m = xhat.tank()
    >>> r = xhat.kalman_filter(m, np.full(20, 1.0), np.ones(20), x0=10.0, P0=0.2)
    >>> plot_bounds(r, model=m, y=np.full(20, 1.0)).axes[0].get_title()
    'V: time-varying Kalman filter with its 95 % bounds'
    """
    level = as_probability(level, "level")
    n = _n(model, _first_width({"r": result}))
    samples = None if y is None or model is None else _outputs(model, y).shape[0]
    s = F.series(str(name), result, n, samples, level, "result")
    rows = s.means.shape[0]
    x_true = F.truth_rows(truth, n, rows)
    fig, axes = F.axes_for(ax, n, rows=n, size=(9.0, 3.4))
    t, xlabel = F.timeline(model, rows)
    measured = _measured_states(model, y, u, rows)
    pct = _pct(level)
    color = F.style(s.key, 0)["color"]
    for i, a in enumerate(axes):
        state = F.state_name(model, i)
        if s.lower is not None:
            a.fill_between(t, s.lower[:, i], s.upper[:, i], color=color, alpha=0.2, linewidth=0,
                           label=f"{pct} bounds")
        if measured is not None:
            a.plot(t, measured[0][:, i], ".", color="tab:green", markersize=3, alpha=0.6,
                   label=measured[1])
        if x_true is not None:
            a.plot(t, x_true[:, i], color=F.TRUTH, linewidth=1.4, label="true state")
        a.plot(t, s.means[:, i], color=color, linewidth=1.3, label="estimate")
        F.limits(a, s.means[:, i], x_true if x_true is None else x_true[:, i],
                 None if s.lower is None else s.lower[:, i],
                 None if s.upper is None else s.upper[:, i], margin=0.25)
        what = f"with its {pct} bounds" if s.lower is not None else "(no covariances: no bounds)"
        F.finish(a, f"{state}: {s.label} {what}", xlabel, state)
    return fig


def plot_bound_widths(results: Mapping[str, Any], *, model: LinearModel | None = None,
                      level: float = 0.95, ax: Any = None) -> Figure:
    """The width of each method's confidence interval over time, one panel per state: the
    time-varying filter's narrowing from the prior to the steady width ``2 z sqrt(P_ss)``
    (dashed, when the model has a steady state), the steady filter's constant width, a
    smoother's narrower one.

    Parameters
    ----------
    results : dict of str to result
        As for :func:`plot_estimates`; those without covariances are left out.
    model : LinearModel, optional
        The time unit, the state names and the steady state.
    level : float
        Confidence level, in (0, 1).
    ax : Axes or sequence of Axes, optional
        One per state.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ShapeError
        When no result has covariances.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.plot import plot_bound_widths
    >>> m = xhat.tank()
    >>> r = xhat.kalman_filter(m, np.full(20, 1.0), np.ones(20), x0=10.0, P0=0.2)
    >>> len(plot_bound_widths({"kalman": r}, model=m).axes[0].lines)
    2
    """
    level = as_probability(level, "level")
    n = _n(model, _first_width(results))
    found = [s for s in F.many(results, n, None, level) if s.lower is not None]
    if not found:
        raise ShapeError(f"results: none of {sorted(results)} has covariances, so there are no "
                         "bounds to measure")
    rows = found[0].means.shape[0]
    fig, axes = F.axes_for(ax, n, rows=n, size=(9.0, 3.0))
    t, xlabel = F.timeline(model, rows)
    steady = _steady(model)
    pct = _pct(level)
    for i, a in enumerate(axes):
        state = F.state_name(model, i)
        for j, s in enumerate(found):
            a.plot(t, s.upper[:, i] - s.lower[:, i], linewidth=1.3, label=s.label,
                   **F.style(s.key, j))
        if steady is not None:
            a.axhline(2 * _z(level) * np.sqrt(steady.P[i, i]), color="0.3", linestyle="--",
                      linewidth=1.0, label="steady state, 2 z sqrt(P_ss)")
        F.finish(a, f"{state}: width of the {pct} bounds over time", xlabel,
                 f"width of {state}")
    return fig


def plot_drain(truth: Any, results: Mapping[str, Any], *, model: LinearModel | None = None,
               floor: float = 0.0, ax: Any = None) -> Figure:
    """The draining tank: the true volume falling to empty and the estimates of methods with
    and without the constraint ``x >= floor``, the forbidden region shaded; one panel per state.

    Parameters
    ----------
    truth : (N, n) array_like
        The true states.
    results : dict of str to result
        As for :func:`plot_estimates`.
    model : LinearModel, optional
        The time unit and the state names.
    floor : float
        The constraint's lower bound.
    ax : Axes or sequence of Axes, optional
        One per state.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> import numpy as np
    >>> from xhat.plot import plot_drain
    >>> x = 2.0 * 0.9 ** np.arange(10)
    >>> fig = plot_drain(x, {"kalman": x - 0.5, "mhe": np.maximum(x - 0.5, 0.0)})
    >>> len(fig.axes[0].lines)
    4
    """
    n = _n(model, _first_width(results))
    found = F.many(results, n, None, 0.95)
    rows = found[0].means.shape[0]
    x_true = F.truth_rows(truth, n, rows)
    if x_true is None:
        raise ShapeError("truth: expected the true states, got None")
    try:
        floor = float(floor)
    except (TypeError, ValueError):
        raise ShapeError(f"floor: expected a number, got {type(floor).__name__}") from None
    fig, axes = F.axes_for(ax, n, rows=n, size=(9.0, 3.6))
    t, xlabel = F.timeline(model, rows)
    for i, a in enumerate(axes):
        state = F.state_name(model, i)
        a.plot(t, x_true[:, i], color=F.TRUTH, linewidth=1.6, label="true state")
        for j, s in enumerate(found):
            a.plot(t, s.means[:, i], linewidth=1.3, label=s.label, **F.style(s.key, j))
        a.axhline(floor, color="tab:red", linewidth=0.9, label=f"constraint {state} >= {floor:g}")
        F.limits(a, x_true[:, i], *(s.means[:, i] for s in found))
        bottom = a.get_ylim()[0]
        if bottom < floor:
            a.axhspan(bottom, floor, color="tab:red", alpha=0.08, linewidth=0)
        F.finish(a, f"draining tank: {state} falls to empty; estimates with and without "
                 f"{state} >= {floor:g}", xlabel, state)
    return fig


def plot_data(model: LinearModel, y: Any, *, u: Any = None, truth: Any = None,
              ax: Any = None) -> Figure:
    """The record: the measurements, the inputs (when given and the model has some) and the
    true states (when given), one panel each.

    Parameters
    ----------
    model : LinearModel
        Sizes, names and the time unit.
    y : (N, p) array_like
        The measurements (NaN where missing).
    u : (N, m) array_like, optional
        The inputs.
    truth : (N, n) array_like, optional
        The true states.
    ax : Axes or sequence of Axes, optional
        One per panel drawn, in the order above.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.plot import plot_data
    >>> fig = plot_data(xhat.tank(), np.full(5, 1.0), u=np.ones(5))
    >>> [a.get_title() for a in fig.axes]
    ['measurements y', 'inputs u']
    """
    yy = _outputs(model, y)
    N = yy.shape[0]
    uu = _inputs(model, u, N) if u is not None and model.m else None
    x_true = F.truth_rows(truth, model.n, N)
    panels = [("measurements y", yy, model.output_names, ".-")]
    if uu is not None:
        panels.append(("inputs u", uu, model.input_names, "-"))
    if x_true is not None:
        panels.append(("true states x", x_true, model.state_names, "-"))
    fig, axes = F.axes_for(ax, len(panels), rows=len(panels), size=(9.0, 2.6))
    t, xlabel = F.timeline(model, N)
    for a, (title, values, names, fmt) in zip(axes, panels, strict=True):
        for k, name in enumerate(names):
            a.plot(t, values[:, k], fmt, markersize=3, linewidth=1.0, label=name)
        F.finish(a, title, xlabel, ", ".join(names))
    return fig
