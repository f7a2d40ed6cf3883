"""The pictures of a Kalman filter run for :mod:`xhat.plot`, which re-exports them: the Riccati
recursion converging to its steady state, and the innovations with their bounds and NIS."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure

from . import _figures as F
from ._figures import _pct, _z
from ._validate import as_probability
from .exceptions import NotDetectableError, NumericalError, ShapeError

if TYPE_CHECKING:
    from .model import LinearModel


def _steady(model: Any) -> Any:
    """The model's steady state, or None (time-varying, or none exists)."""
    if model is None or model.time_varying:
        return None
    from .steady import steady_state

    try:
        return steady_state(model)
    except (NotDetectableError, NumericalError):
        return None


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
