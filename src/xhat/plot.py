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

import hashlib
import io
import os
import re
from collections.abc import Mapping
from pathlib import Path
from statistics import NormalDist
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure

from . import _figures as F
from ._files import atomic_write
from ._validate import as_probability
from .exceptions import NotDetectableError, NumericalError, ShapeError

if TYPE_CHECKING:
    from .lab import LabReport
    from .model import LinearModel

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

_FORMATS = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
# Dates left out so that the same figure gives the same file.
_METADATA = {"png": {}, "svg": {"Date": None}, "pdf": {"CreationDate": None}}


def _z(level: float) -> float:
    # from the tail, 1 - level, which stays exact for a level next to 1
    return -NormalDist().inv_cdf(0.5 * (1.0 - level))


def _pct(level: float) -> str:
    return f"{100 * level:g} %"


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


def _steady(model: Any) -> Any:
    """The model's steady state, or None (time-varying, or none exists)."""
    if model is None or model.time_varying:
        return None
    from .steady import steady_state

    try:
        return steady_state(model)
    except (NotDetectableError, NumericalError):
        return None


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


def plot_riccati(result: Any, model: LinearModel, *, ax: Any = None) -> Figure:
    """The Riccati recursion converging: the gain ``L[k]`` and the covariance ``P[k]`` of a
    Kalman filter run against the steady-state ``L_ss``, ``P_ss`` (dashed), and their relative
    distances ``|L[k] - L_ss| / |L_ss|``, ``|P[k] - P_ss| / |P_ss|`` (Frobenius norms) on a
    logarithmic axis, where the geometric convergence is a straight line.

    Parameters
    ----------
    result : KalmanResult
        A run that kept its gains and covariances (``store="all"``).
    model : LinearModel
        The model it ran on, time-invariant (a time-varying one has no steady state).
    ax : sequence of three Axes, optional
        Gain, covariance, distances.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.plot import plot_riccati
    >>> m = xhat.tank()
    >>> r = xhat.kalman_filter(m, np.full(20, 1.0), np.ones(20), x0=10.0, P0=0.2)
    >>> [a.get_title() for a in plot_riccati(r, m).axes][0]
    'gain L[k] and its steady state L_ss'
    """
    gains = getattr(result, "gains", None)
    P = getattr(result, "predicted_covariances", None)
    if gains is None or P is None:
        raise ShapeError("result: expected a Kalman filter run with its gains and covariances "
                         f"(store='all'), got {type(result).__name__}")
    gains, P = np.asarray(gains, dtype=float), np.asarray(P, dtype=float)
    if gains.ndim != 3 or P.ndim != 3:
        raise ShapeError(f"result: expected one series, gains of shape (N, n, p), got "
                         f"{gains.shape}")
    steady = _steady(model)
    if steady is None:
        raise ShapeError("model: has no steady state to converge to (time-varying, or no "
                         "stabilizing solution of the Riccati equation)")
    if gains.shape[1:] != steady.L.shape:
        raise ShapeError(f"result: gains of shape {gains.shape} do not belong to a model with "
                         f"n = {model.n}, p = {model.p}")
    fig, axes = F.axes_for(ax, 3, rows=3, size=(9.0, 2.7))
    t, xlabel = F.timeline(model, P.shape[0])
    n, p = steady.L.shape
    for i in range(n):
        for j in range(p):
            sub = f"[{i + 1},{j + 1}]" if n * p > 1 else ""
            line = axes[0].plot(t[:-1], gains[:, i, j], marker=".", label=f"L{sub}[k]")[0]
            axes[0].axhline(steady.L[i, j], color=line.get_color(), linestyle="--",
                            linewidth=0.9, label=f"L_ss{sub}")
    for i in range(n):
        sub = f"[{i + 1},{i + 1}]" if n > 1 else ""
        line = axes[1].plot(t, P[:, i, i], marker=".", label=f"P{sub}[k]")[0]
        axes[1].axhline(steady.P[i, i], color=line.get_color(), linestyle="--", linewidth=0.9,
                        label=f"P_ss{sub}")
    dist_L = (np.linalg.norm(gains - steady.L, axis=(1, 2))
              / (np.linalg.norm(steady.L) or 1.0))
    dist_P = np.linalg.norm(P - steady.P, axis=(1, 2)) / np.linalg.norm(steady.P)
    shown = False
    for d, tt, label in ((dist_L, t[:-1], "|L[k] - L_ss| / |L_ss|"),
                         (dist_P, t, "|P[k] - P_ss| / |P_ss|")):
        d = np.where(d > 0, d, np.nan)  # exactly converged: nothing to draw on a log axis
        if np.isfinite(d).any():
            axes[2].plot(tt, d, marker=".", label=label)
            shown = True
    if shown:
        axes[2].set_yscale("log")
    F.finish(axes[0], "gain L[k] and its steady state L_ss", xlabel, "L")
    F.finish(axes[1], "covariance P[k] = P(k|k-1) and its steady state P_ss", xlabel, "P")
    F.finish(axes[2], "relative distance to the steady state", xlabel, "relative distance")
    return fig


def _nis(e: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``e' S^-1 e`` per step over the observed components, and their number (the chi-square
    degrees of freedom); NaN where nothing was observed."""
    observed = np.isfinite(e)
    dof = observed.sum(axis=1)
    out = np.full(e.shape[0], np.nan)
    p = e.shape[1]
    try:
        full = dof == p
        if full.any():
            ef = e[full]
            out[full] = np.einsum("ki,ki->k", ef, np.linalg.solve(S[full], ef[..., None])[..., 0])
        for k in np.flatnonzero((dof > 0) & ~full):
            o = observed[k]
            ek = e[k, o]
            out[k] = float(ek @ np.linalg.solve(S[k][np.ix_(o, o)], ek))
    except np.linalg.LinAlgError:
        raise NumericalError("result.innovation_covariances: singular, no NIS") from None
    return out, dof


def plot_innovations(result: Any, *, model: LinearModel | None = None, level: float = 0.95,
                     ax: Any = None) -> Figure:
    """The innovations ``e[k] = y[k] - C x(k|k-1) - D u[k]`` of a Kalman filter run with their
    bounds ``+-z sqrt(S[k])``, one panel per output, then the NIS ``e' S^-1 e`` of each step with
    its chi-square acceptance band ``[0, chi2.isf(1 - level, p)]``: under the model a fraction
    ``1 - level`` of the steps falls outside (the titles count them).

    Parameters
    ----------
    result : KalmanResult or SmootherResult
        A run that kept its innovations (``store="all"``); a smoother's forward filter is used.
    model : LinearModel, optional
        The time unit and the output names.
    level : float
        In (0, 1), for the bounds and the band.
    ax : sequence of Axes, optional
        One per output, then one for the NIS (p + 1).

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.plot import plot_innovations
    >>> m = xhat.tank()
    >>> r = xhat.kalman_filter(m, np.full(20, 1.0), np.ones(20), x0=10.0, P0=0.2)
    >>> plot_innovations(r, model=m).axes[1].get_title().startswith("NIS")
    True
    """
    from scipy.stats import chi2

    level = as_probability(level, "level")
    run = getattr(result, "filter", result)  # a smoother: its forward pass
    e = getattr(run, "innovations", None)
    S = getattr(run, "innovation_covariances", None)
    if e is None or S is None:
        raise ShapeError("result: expected a Kalman filter run with its innovations "
                         f"(store='all'), got {type(result).__name__}")
    e, S = np.asarray(e, dtype=float), np.asarray(S, dtype=float)
    if e.ndim != 2 or S.shape != (*e.shape, e.shape[1]):
        raise ShapeError(f"result: expected one series, innovations of shape (N, p), got "
                         f"{e.shape}")
    N, p = e.shape
    fig, axes = F.axes_for(ax, p + 1, rows=p + 1, size=(9.0, 2.7))
    t, xlabel = F.timeline(model, N)
    pct = _pct(level)
    sd = np.sqrt(np.clip(np.diagonal(S, axis1=1, axis2=2), 0.0, None))
    z = _z(level)
    for j in range(p):
        a = axes[j]
        name = f"y{j + 1}" if model is None else model.output_names[j]
        a.fill_between(t, -z * sd[:, j], z * sd[:, j], color="tab:blue", alpha=0.2, linewidth=0,
                       label=f"{pct} bounds, +-z sqrt(S)")
        a.plot(t, e[:, j], color="tab:blue", marker=".", markersize=3, linewidth=0.9,
               label="innovation")
        a.axhline(0.0, color="0.5", linewidth=0.8)
        outside = int(np.count_nonzero(np.abs(e[:, j]) > z * sd[:, j]))
        seen = int(np.count_nonzero(np.isfinite(e[:, j])))
        F.finish(a, f"innovation of {name} with its {pct} bounds: {outside} of {seen} outside "
                 f"(expected {(1 - level) * seen:.3g})", xlabel, f"e ({name})")
    nis, dof = _nis(e, S)
    # One-sided: a single small NIS is no evidence against the model, a large one is (for
    # p = 1 the band is exactly the innovation's bounds above).
    hi = np.where(dof > 0, chi2.isf(1 - level, np.maximum(dof, 1)), np.nan)
    lo = np.where(dof > 0, 0.0, np.nan)
    a = axes[p]
    a.fill_between(t, lo, hi, color="tab:green", alpha=0.2, linewidth=0,
                   label=f"{pct} acceptance band, chi-square ({p} dof)")
    a.plot(t, nis, color="tab:green", marker=".", markersize=3, linewidth=0.9, label="NIS")
    a.axhline(p, color="0.4", linestyle="--", linewidth=0.8, label=f"expected {p}")
    seen = np.isfinite(nis)
    outside = int(np.count_nonzero(nis[seen] > hi[seen]))
    F.finish(a, f"NIS e[k]' S[k]^-1 e[k] per step: {outside} of {int(seen.sum())} outside the "
             f"{pct} band (expected {(1 - level) * seen.sum():.3g})", xlabel, "NIS")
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


def _kalman_run(results: Mapping[str, Any]) -> Any:
    """The result whose innovations and Riccati recursion are drawn: "kalman" first, then any
    filter run (or a smoother's forward pass) that kept them."""
    runs = [results["kalman"]] if "kalman" in results else []
    runs += [r for k, r in results.items() if k != "kalman"]
    for r in runs:
        run = getattr(r, "filter", r)
        if getattr(run, "innovations", None) is not None and \
                getattr(run, "gains", None) is not None:
            return run
    return None


def _blocks(count: int, n: int) -> tuple[Figure, list[list[Any]]]:
    """A figure of ``count`` blocks of ``n`` panels stacked (one block per method), two blocks
    to a row so that the panels keep a readable width."""
    cols = min(2, count)
    rows = -(-count // cols)
    fig = Figure(figsize=(7.0 * cols, 3.2 * rows * n), layout="constrained")
    grid = fig.subplots(rows * n, cols, squeeze=False)
    blocks = [[grid[(j // cols) * n + i, j % cols] for i in range(n)] for j in range(count)]
    for j in range(count, rows * cols):
        for i in range(n):
            grid[(j // cols) * n + i, j % cols].set_visible(False)
    return fig, blocks


def record_figures(model: LinearModel, y: Any, results: Mapping[str, Any], *, u: Any = None,
                   truth: Any = None, level: float = 0.95) -> dict[str, Figure]:
    """The pictures of a user's own record, by file stem (what ``xhat estimate --plots DIR``
    writes).

    ``data`` (the record), ``estimates`` (overlaid, with their differences), ``bounds`` (each
    method with covariances, a column each, with the truth and ``y / C``) and ``widths`` (bound
    widths over time) when some method has covariances, ``innovations`` (with bounds and NIS)
    and ``riccati`` (L[k], P[k] converging; time-invariant models) when a Kalman filter run
    that kept them is among the results.

    Parameters
    ----------
    model : LinearModel
        The model the estimates were made with.
    y : (N, p) array_like
        The measurements.
    results : dict of str to result
        Name (``"kalman"``, ``"smoother"``, ...) to result, as for :func:`plot_estimates`.
    u : (N, m) array_like, optional
        The inputs.
    truth : (N, n) array_like, optional
        The true states, when known.
    level : float
        Confidence level of the bounds, in (0, 1).

    Returns
    -------
    dict of str to matplotlib.figure.Figure

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.plot import record_figures
    >>> m = xhat.tank()
    >>> y = np.full(20, 1.0)
    >>> r = xhat.kalman_filter(m, y, np.ones(20), x0=10.0, P0=0.2)
    >>> sorted(record_figures(m, y, {"kalman": r}, u=np.ones(20)))
    ['bounds', 'data', 'estimates', 'innovations', 'riccati', 'widths']
    """
    level = as_probability(level, "level")
    yy = _outputs(model, y)
    N = yy.shape[0]
    found = F.many(results, model.n, N, level)
    keyed = {s.key: s for s in found}
    figs = {"data": plot_data(model, yy, u=u, truth=truth),
            "estimates": plot_estimates(keyed, model=model, truth=truth)}
    with_bounds = [s for s in found if s.lower is not None]
    if with_bounds:
        fig, blocks = _blocks(len(with_bounds), model.n)
        for s, block in zip(with_bounds, blocks, strict=True):
            plot_bounds(s, model=model, y=yy, u=u, truth=truth, level=level, name=s.key,
                        ax=block)
        figs["bounds"] = fig
        figs["widths"] = plot_bound_widths({s.key: s for s in with_bounds}, model=model,
                                           level=level)
    run = _kalman_run(results)
    if run is not None:
        figs["innovations"] = plot_innovations(run, model=model, level=level)
        if _steady(model) is not None:
            figs["riccati"] = plot_riccati(run, model)
    return figs


def lab_figures(report: LabReport) -> dict[str, Figure]:
    """The lab's pictures by file stem: ``data``, ``estimates`` (the six methods overlaid and
    their differences from the Kalman filter), ``bounds`` (the Kalman and steady-state filters
    with their bounds, the truth and ``y / kv``), ``widths``, ``riccati``, ``innovations`` and
    ``drain`` (the draining tank with the constraint).

    Parameters
    ----------
    report : LabReport
        What :func:`xhat.lab.run_lab` returns.

    Returns
    -------
    dict of str to matplotlib.figure.Figure

    Examples
    --------
    >>> from xhat.lab import run_lab
    >>> from xhat.plot import lab_figures
    >>> sorted(lab_figures(run_lab(samples=20)))
    ['bounds', 'data', 'drain', 'estimates', 'innovations', 'riccati', 'widths']
    """
    model, d, truth = report.model, report.data, report.truth
    methods = {m.name: m for m in report.methods}
    figs = {"data": plot_data(model, d.y, u=d.u, truth=truth),
            "estimates": plot_estimates(methods, model=model, truth=truth)}
    shown = [k for k in ("kalman", "steady") if k in methods]
    fig, blocks = _blocks(len(shown), model.n)
    for key, block in zip(shown, blocks, strict=True):
        plot_bounds(methods[key], model=model, y=d.y, u=d.u, truth=truth, level=report.level,
                    name=key, ax=block)
    figs["bounds"] = fig
    figs["widths"] = plot_bound_widths(methods, model=model, level=report.level)
    figs["riccati"] = plot_riccati(report.filter, model)
    figs["innovations"] = plot_innovations(report.filter, model=model, level=report.level)
    from .lab import drain_scenario  # the drain is the lab's tank, whatever the record's model

    # described in full: which of them are constrained is the point of this picture
    figs["drain"] = plot_drain(report.drain_truth,
                               {m.description: m for m in report.drain_methods},
                               model=drain_scenario(samples=2)[0])
    return figs


def _format(path: str | os.PathLike[str]) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in _FORMATS:
        raise ShapeError(f"path: expected a file name ending in .png, .svg or .pdf (the format "
                         f"is taken from it), got {os.fspath(path)!r}")
    return _FORMATS[suffix]


def save_figure(path: str | os.PathLike[str], fig: Figure, *, dpi: float = 110) -> Path:
    """Write a figure atomically, in the format its file name's extension says: ``.png``,
    ``.svg`` or ``.pdf`` (any case).

    Parameters
    ----------
    path : path-like
        The file; missing parent folders are created.
    fig : matplotlib.figure.Figure
        The figure, as the drawing functions return it.
    dpi : float
        Resolution of a PNG (vector formats ignore it).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ShapeError
        For another extension, or when ``fig`` is not a Figure.

    Examples
    --------
    >>> import numpy as np, tempfile, os
    >>> from xhat.plot import plot_estimates, save_figure
    >>> fig = plot_estimates({"kalman": np.zeros((5, 1))})
    >>> p = save_figure(os.path.join(tempfile.mkdtemp(), "a.pdf"), fig)
    >>> p.read_bytes()[:4]
    b'%PDF'
    """
    fmt = _format(path)
    if not isinstance(fig, Figure):
        raise ShapeError(f"fig: expected a matplotlib Figure, got {type(fig).__name__}")
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=dpi,
                                                     metadata=_METADATA[fmt]), binary=True)


_ID = re.compile(r'\bid="([^"]+)"')


def svg_text(fig: Figure) -> str:
    """The figure as an inline ``<svg>`` element for an HTML page: no XML prolog, doctype,
    metadata or namespace declarations (the HTML parser supplies them; the element names no
    outside address), text drawn as paths (no fonts needed), and every ``id`` prefixed by a
    digest of the picture, so that several figures on one page never share an id.

    Parameters
    ----------
    fig : matplotlib.figure.Figure

    Returns
    -------
    str
        Starting ``<svg`` and ending ``</svg>``.

    Examples
    --------
    >>> import numpy as np
    >>> from xhat.plot import plot_estimates, svg_text
    >>> text = svg_text(plot_estimates({"kalman": np.zeros((5, 1))}))
    >>> text.startswith("<svg") and text.rstrip().endswith("</svg>")
    True
    """
    if not isinstance(fig, Figure):
        raise ShapeError(f"fig: expected a matplotlib Figure, got {type(fig).__name__}")
    buf = io.BytesIO()
    fig.savefig(buf, format="svg", metadata=_METADATA["svg"])
    text = buf.getvalue().decode("utf-8")
    text = text[text.index("<svg"):]
    # Inline in HTML the parser supplies the SVG namespaces, and the metadata block names only
    # outside addresses: both go, so that the page refers to nothing beyond itself.
    text = re.sub(r"\s*<metadata>.*?</metadata>", "", text, count=1, flags=re.S)
    head_end = text.index(">")
    text = re.sub(r'\s+xmlns(?::xlink)?="[^"]*"', "", text[:head_end]) + text[head_end:]
    prefix = "f" + hashlib.sha1(text.encode(), usedforsecurity=False).hexdigest()[:10] + "-"
    ids = set(_ID.findall(text))
    if ids:
        pattern = re.compile(r'(\bid="|#)(' + "|".join(map(re.escape, sorted(
            ids, key=len, reverse=True))) + r')(?=["\)\s])')
        text = pattern.sub(lambda m: m.group(1) + prefix + m.group(2), text)
    return text
