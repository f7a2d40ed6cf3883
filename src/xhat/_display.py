"""How xhat's objects read in a terminal and in a notebook: a short repr and a small HTML table.

Every result, model, estimator and test outcome is described once, as a title and a few rows
(a key, a value, the words for it); :func:`text` lays the rows out as ``Name(key=value, ...)``
within a few lines and :func:`html` as an escaped ``<table>`` (``_repr_html_``). Arrays are shown
whole only when small; a large one is named by its shape, so that a result of a million samples
prints in a few hundred characters and a notebook never receives a megabyte of digits.

The classes hold one-line hooks, ``__repr__ = _display.text`` in effect, dispatched here by the
class name so that this module imports none of them (no import cycles, and nothing loaded early).
"""

from __future__ import annotations

import html as _html
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

__all__ = ["Row", "describe", "html", "text"]

# Arrays with at most this many entries are shown entry by entry; larger ones by their shape.
SMALL = 12
# The repr wraps at the codebase's line length.
WIDTH = 100


class Row(NamedTuple):
    """One line of a description: ``key`` for the repr, ``label`` (words) for the table."""

    key: str
    value: Any
    label: str = ""


class Plain(str):
    """A value shown as it is (a shape, a count, a phrase), not quoted as a string is."""


# -- values ------------------------------------------------------------------------------------


def number(x: Any, digits: int = 6) -> str:
    """A scalar in ``digits`` significant figures (integers and booleans exactly)."""
    if isinstance(x, bool | np.bool_):
        return str(bool(x))
    if isinstance(x, int | np.integer):
        return str(int(x))
    if isinstance(x, complex | np.complexfloating):
        z = complex(x)
        if z.imag == 0:
            return number(z.real, digits)
        return f"{z.real:.{digits}g}{z.imag:+.{digits}g}j"
    try:
        return f"{float(x):.{digits}g}"
    except (TypeError, ValueError):
        return str(x)


def _is_array(value: Any) -> bool:
    return isinstance(value, np.ndarray) and value.ndim > 0


def shape_of(value: Any) -> str:
    """``(100001, 1)``: the shape of an array as the docstrings write it."""
    return "(" + ", ".join(str(s) for s in np.shape(value)) + ("," if np.ndim(value) == 1
                                                             else "") + ")"


def _entries(a: np.ndarray) -> str:
    """A small array entry by entry, as nested lists, in 4 significant figures."""
    if a.ndim == 1:
        return "[" + ", ".join(number(v, 4) for v in a) + "]"
    return "[" + ", ".join(_entries(row) for row in a) + "]"


def value_text(value: Any) -> str:
    """The repr of one value: small arrays in full, large ones by shape and range."""
    if value is None:
        return "None"
    if isinstance(value, Plain):
        return str(value)
    if isinstance(value, str):
        return repr(value)
    if _is_array(value):
        if value.size <= SMALL:
            return _entries(value)
        return f"<{shape_of(value)} array{_range(value)}>"
    if isinstance(value, np.ndarray):
        return number(value[()])
    if isinstance(value, tuple | list):
        return "(" + ", ".join(value_text(v) for v in value) + ("," if len(value) == 1 else "") \
            + ")"
    return number(value)


def _range(a: np.ndarray) -> str:
    """`` from lo to hi`` over the finite real entries of a large array (nothing otherwise)."""
    if a.dtype.kind not in "biuf" or a.size == 0:
        return ""
    finite = a[np.isfinite(a)] if a.dtype.kind == "f" else a
    if finite.size == 0:
        return ""
    return f", {number(finite.min(), 4)} to {number(finite.max(), 4)}"


def _value_html(value: Any) -> str:
    """One cell: small matrices as a nested table, everything else as escaped text."""
    if _is_array(value) and value.size <= SMALL and value.ndim <= 2:
        rows = value.reshape(1, -1) if value.ndim == 1 else value
        cells = "".join("<tr>" + "".join(f"<td>{_html.escape(number(v, 4))}</td>" for v in row)
                        + "</tr>" for row in rows)
        return f'<table class="xhat-matrix">{cells}</table>'
    shown = value_text(value)
    if isinstance(value, str) and not isinstance(value, Plain):
        shown = str(value)
    return f"<code>{_html.escape(shown)}</code>"


# -- layout ------------------------------------------------------------------------------------


def text(obj: Any) -> str:
    """``Name(key=value, ...)``, wrapped at 100 columns: the repr of ``obj``."""
    if type(obj).__name__ == "FilterSummary":
        return _summary_text(obj)
    title, rows = describe(obj)
    return layout(title, rows)


def layout(title: str, rows: Sequence[Row]) -> str:
    """The rows as ``title(key=value, ...)``, continuation lines indented under the first."""
    items = [f"{r.key}={value_text(r.value)}" for r in rows]
    indent = " " * (len(title) + 1)
    lines, line = [], title + "("
    for i, item in enumerate(items):
        piece = item + (", " if i < len(items) - 1 else "")
        end = ")" if i == len(items) - 1 else ","
        if len(line) + len(item) + len(end) > WIDTH and line.strip() != title + "(":
            lines.append(line.rstrip())
            line = indent
        line += piece
    return "\n".join([*lines, line + ")"])


_STYLE = ("border-collapse:collapse;font-family:monospace;text-align:left")


def html(obj: Any) -> str:
    """A small ``<table>`` describing ``obj``, everything escaped: its ``_repr_html_``."""
    if type(obj).__name__ == "FilterSummary":
        return _summary_html(obj)
    title, rows = describe(obj)
    return table(title, rows)


def table(title: str, rows: Sequence[Row], *, head: Sequence[str] = ()) -> str:
    """The rows as an HTML table captioned ``title`` (labels in words, values beside them)."""
    body = "".join(f"<tr><th>{_html.escape(r.label or r.key)}</th><td>{_value_html(r.value)}"
                   f"</td></tr>" for r in rows)
    header = ("<tr>" + "".join(f"<th>{_html.escape(h)}</th>" for h in head) + "</tr>"
              if head else "")
    return (f'<table class="xhat" style="{_STYLE}"><caption>{_html.escape(title)}</caption>'
            f"{header}{body}</table>")


def grid(title: str, head: Sequence[str], cells: Sequence[Sequence[Any]]) -> str:
    """An HTML table of plain cells under column headings ``head``; every cell escaped."""
    header = "<tr>" + "".join(f"<th>{_html.escape(h)}</th>" for h in head) + "</tr>"
    def cell(c: Any) -> str:
        return f"<td>{_html.escape(c if isinstance(c, str) else value_text(c))}</td>"

    body = "".join("<tr>" + "".join(cell(c) for c in row) + "</tr>" for row in cells)
    return (f'<table class="xhat" style="{_STYLE}"><caption>{_html.escape(title)}</caption>'
            f"{header}{body}</table>")


# -- what each class shows ---------------------------------------------------------------------


def describe(obj: Any) -> tuple[str, list[Row]]:
    """The title and rows of ``obj``, by its class name (or a bare class-name repr)."""
    name = type(obj).__name__
    how = _DESCRIBERS.get(name)
    if how is None:
        return name, []
    return name, how(obj)


def _sd(P: np.ndarray) -> np.ndarray:
    """Standard deviations: the square roots of a covariance's diagonal (negatives as 0)."""
    return np.sqrt(np.clip(np.diagonal(P, axis1=-2, axis2=-1), 0.0, None))


def _batch(means: np.ndarray) -> list[Row]:
    """The series row of a batched result (leading dimensions before time and state)."""
    if means.ndim <= 2:
        return []
    return [Row("series", Plain(shape_of(np.empty(means.shape[:-2], dtype=bool))),
                "series (leading dimensions)")]


def _last(means: np.ndarray, covariances: np.ndarray | None, key: str, label: str) -> list[Row]:
    """The last estimate of a single series and its standard deviation."""
    if means.ndim != 2 or means.shape[0] == 0:
        return []
    rows = [Row(key, means[-1], label)]
    if covariances is not None:
        rows.append(Row("sd", _sd(covariances[-1]), "its standard deviation"))
    return rows


def _counted(mask: np.ndarray | None, key: str, label: str) -> list[Row]:
    if mask is None:
        return []
    return [Row(key, int(np.count_nonzero(mask)), label)]


def _kalman_result(r: Any) -> list[Row]:
    xp = r.predicted_means
    N, n = r.filtered_means.shape[-2:]
    rows = [Row("N", N, "samples"), Row("n", n, "states")]
    if r.innovations is not None:
        rows.append(Row("p", r.innovations.shape[-1], "outputs"))
    rows += _batch(xp)
    rows.append(Row("store", "all" if r.predicted_covariances is not None else "means",
                    "kept (store)"))
    rows.append(Row("log_likelihood", r.log_likelihood, "log-likelihood"))
    rows += _last(xp, r.predicted_covariances, "x_next", "x(N|N-1), the next state")
    if r.innovations is not None and r.innovations.size:
        missing = int(np.count_nonzero(np.isnan(r.innovations)))
        if missing:
            rows.append(Row("missing", missing, "missing measurements"))
    rows += _counted(r.rejected, "rejected", "measurements the gate rejected")
    return rows


def _smoother_result(s: Any) -> list[Row]:
    N, n = s.means.shape[-2] - 1, s.means.shape[-1]
    rows = [Row("N", N, "samples"), Row("n", n, "states"), *_batch(s.means)]
    if s.means.ndim == 2:
        rows.append(Row("x_first", s.means[0], "x(0|N-1), the smoothed initial state"))
        rows.append(Row("sd", _sd(s.covariances[0]), "its standard deviation"))
    rows.append(Row("log_likelihood", s.filter.log_likelihood, "log-likelihood"))
    return rows


def _batch_result(b: Any) -> list[Row]:
    N, n = b.process_noise.shape[-2:]
    rows = [Row("N", N, "samples"), Row("n", n, "states"),
            Row("p", b.measurement_noise.shape[-1], "outputs"), *_batch(b.means),
            Row("status", b.status, "status"), Row("cost", b.cost, "cost J at the estimate"),
            Row("covariances", b.covariances is not None, "posterior covariances kept")]
    rows += _last(b.means, b.covariances, "x_next", "x(N|N-1), the next state")
    return rows


def _mhe_result(r: Any) -> list[Row]:
    N, n = r.means.shape[-2] - 1, r.means.shape[-1]
    rows = [Row("N", N, "samples"), Row("n", n, "states"), *_batch(r.means),
            Row("active", int(np.count_nonzero(r.active)), "steps with an active constraint")]
    rows += _last(r.means, None, "x_next", "x(N|N-1), the next state")
    rows += _counted(r.rejected, "rejected", "measurements the gate rejected")
    return rows


def _trajectory(t: Any) -> list[Row]:
    N, n = t.y.shape[-2], t.x.shape[-1]
    rows = [Row("N", N, "samples"), Row("n", n, "states"), Row("p", t.y.shape[-1], "outputs"),
            Row("m", t.u.shape[-1], "inputs"), *_batch(t.x)]
    if t.x.ndim == 2:
        rows += [Row("x_first", t.x[0], "x[0]"), Row("x_last", t.x[-1], "x[N]")]
    return rows


def _radius(poles: np.ndarray) -> float:
    return float(np.max(np.abs(poles))) if np.size(poles) else 0.0


def _steady_state(s: Any) -> list[Row]:
    n, p = s.L.shape
    return [Row("n", n, "states"), Row("p", p, "outputs"),
            Row("L", s.L, "predictor gain L"), Row("M", s.M, "filter gain M"),
            Row("P", s.P, "a priori covariance P"), Row("Z", s.Z, "a posteriori covariance Z"),
            Row("poles", s.poles, "eigenvalues of A - L C"),
            Row("radius", _radius(s.poles), "largest |pole|")]


def _estimator(e: Any) -> list[Row]:
    n, p = e.L.shape
    return [Row("form", e.form, "form"), Row("n", n, "states"), Row("m", e.n_inputs, "inputs"),
            Row("p", p, "outputs"), Row("T", e.T, "sample time"),
            Row("L", e.L, "predictor gain L"), Row("P", e.P, "a priori covariance P"),
            Row("radius", _radius(np.linalg.eigvals(e.A)), "largest |eig(A - L C)|")]


def _forecast(f: Any) -> list[Row]:
    steps, n = f.means.shape[-2:]
    rows = [Row("steps", steps, "steps ahead"), Row("n", n, "states"),
            Row("p", f.outputs.shape[-1], "outputs"), *_batch(f.means),
            Row("level", f.level, "level of the intervals")]
    rows += _last(f.means, f.covariances, "x_last", "the last state forecast")
    return rows


def _noise_fit(f: Any) -> list[Row]:
    rows = [Row("method", f.method, "method")]
    if isinstance(f.model, list):
        return [*rows, Row("series", len(f.model), "series fitted one by one"),
                       Row("converged", Plain(f"{int(np.sum(f.converged))}/{len(f.model)}"),
                           "converged")]
    rows += [Row("log_likelihood", f.log_likelihood, "log-likelihood"),
             Row("converged", f.converged, "converged"),
             Row("iterations", f.iterations, "iterations"),
             Row("Q", f.model.Q, "fitted Q"), Row("R", f.model.R, "fitted R")]
    if f.standard_errors:
        rows += [Row(f"se_{k}", np.asarray(v), f"standard errors of {k}")
                 for k, v in f.standard_errors.items() if k in ("Q", "R")]
    rows += _counted(f.rejected, "rejected", "measurements the gate rejected")
    return rows


def _lmi_design(d: Any) -> list[Row]:
    n, p = d.L.shape
    rows = [Row("n", n, "states"), Row("p", p, "outputs"), Row("status", d.status, "status"),
            Row("L", d.L, "predictor gain L"), Row("P", d.P, "covariance (bound) P")]
    report = d.report if isinstance(d.report, dict) else {}
    for key, label in (("solver", "solver"), ("optimal_value", "optimal value")):
        if key in report:
            value = report[key]
            rows.append(Row(key, value if isinstance(value, str) else np.asarray(value), label))
    return rows


def _nonzero(M: np.ndarray) -> bool:
    return bool(np.any(M != 0))


def _linear_model(m: Any) -> list[Row]:
    rows = [Row("n", m.n, "states"), Row("m", m.m, "inputs"), Row("p", m.p, "outputs")]
    if m.has_noise_inputs:
        rows.append(Row("q", m.q, "noise inputs"))
    if m.T is not None:
        rows.append(Row("T", m.T, "sample time"))
    if m.time_varying:
        rows.append(Row("steps", m.steps, "steps (time-varying)"))
    rows += [Row("A", m.A, "A"), *([Row("B", m.B, "B")] if m.m else []), Row("C", m.C, "C")]
    for key, label, show in (("D", "feed-through D", _nonzero(m.D)),
                             ("G", "noise input G", m.has_noise_inputs),
                             ("H", "noise feed-through H", _nonzero(m.H))):
        if show:
            rows.append(Row(key, getattr(m, key), label))
    rows += [Row("Q", m.Q, "process noise Q"), Row("R", m.R, "measurement noise R")]
    if _nonzero(m.S):
        rows.append(Row("S", m.S, "cross-covariance S"))
    for key, stem, size in (("state_names", "x", m.n), ("input_names", "u", m.m),
                            ("output_names", "y", m.p)):
        names = tuple(getattr(m, key))
        if names != tuple(f"{stem}{i + 1}" for i in range(size)):
            rows.append(Row(key, names, key.replace("_", " ")))
    return rows


def _kalman_filter(kf: Any) -> list[Row]:
    m = kf.model
    rows = [Row("n", m.n, "states"), Row("p", m.p, "outputs"), Row("m", m.m, "inputs")]
    if m.time_varying:
        rows.append(Row("steps", m.steps, "steps of the model"))
    rows += [Row("count", kf.count, "updates so far"),
             Row("x_next", kf.predicted_mean, "x(k+1|k), the prediction"),
             Row("sd", _sd(kf.predicted_covariance), "its standard deviation")]
    if kf.count:
        rows.append(Row("nis", kf.nis, "NIS of the last update"))
    return rows


def _moving_horizon(e: Any) -> list[Row]:
    m = e.model
    rows = [Row("n", m.n, "states"), Row("p", m.p, "outputs"), Row("m", m.m, "inputs"),
            Row("horizon", e.horizon, "window length"), Row("arrival", e.arrival, "arrival cost"),
            Row("constrained", e.constraints is not None, "constrained")]
    gate = getattr(e, "_gate", None)
    if gate is not None:
        rows.append(Row("gate", getattr(gate, "level", True), "outlier gate level"))
    rows.append(Row("count", getattr(e, "_count", 0), "samples received"))
    return rows


def _consistency_test(t: Any) -> list[Row]:
    rows = [Row("name", t.name, "test"), Row("statistic", (t.statistic), "statistic"),
            Row("lower", (t.lower), "lower bound"),
            Row("upper", (t.upper), "upper bound"),
            Row("expected", (t.expected), "expected under the model"),
            Row("dof", (t.dof), "degrees of freedom / trials"),
            Row("confidence", t.confidence, "confidence")]
    if np.ndim(t.statistic):
        rows.append(Row("outside", Plain(f"{t.outside}/{np.size(t.statistic)}"),
                        "outside their bounds"))
        rows.append(Row("allowed", t.allowed, "allowed outside"))
    if t.rejected:
        rows.append(Row("rejected", t.rejected, "entries the gate rejected"))
    rows.append(Row("passed", bool(t.passed), "passed"))
    return rows


_DESCRIBERS: dict[str, Callable[[Any], list[Row]]] = {
    "KalmanResult": _kalman_result,
    "SmootherResult": _smoother_result,
    "BatchResult": _batch_result,
    "MHEResult": _mhe_result,
    "Trajectory": _trajectory,
    "SteadyState": _steady_state,
    "Estimator": _estimator,
    "Forecast": _forecast,
    "NoiseFit": _noise_fit,
    "LMIDesign": _lmi_design,
    "LinearModel": _linear_model,
    "KalmanFilter": _kalman_filter,
    "MovingHorizonEstimator": _moving_horizon,
    "ConsistencyTest": _consistency_test,
}


# -- a filter's summary ------------------------------------------------------------------------

# Components listed one by one in a summary's repr; more are counted, not shown.
SHOWN = 6


def _summary_lines(s: Any) -> list[tuple[str, str, str, str]]:
    """(quantity, component, value with bounds, verdict) for every test of a summary."""
    out: list[tuple[str, str, str, str]] = []

    def judged(t: Any, i: Any = ()) -> tuple[str, str]:
        stat, lo, hi = (float(np.asarray(v)[i]) for v in (t.statistic, t.lower, t.upper))
        if np.isnan(stat) or np.isnan(lo):
            return number(stat, 4), "no data"
        verdict = "ok" if lo <= stat <= hi else "too large" if stat > hi else "too small"
        return f"{number(stat, 4)} in [{number(lo, 4)}, {number(hi, 4)}]", verdict

    if s.rmse is not None:
        for i, name in enumerate(s.states):
            out.append(("RMSE", name, number(s.rmse[i], 4), ""))
        for i, name in enumerate(s.states):
            out.append((f"coverage {number(100 * s.level, 4)}%", name, *judged(s.coverage, i)))
        out.append(("NEES", "all", *judged(s.nees)))
    out.append(("NIS", "joint", *judged(s.nis)))
    for j, name in enumerate(s.sensors):
        out.append(("NIS per sensor", name, *judged(s.sensor_nis, j)))
    for name, w in zip(s.sensors, s.sensor_whiteness, strict=True):
        if w is None:
            out.append(("whiteness", name, "", "no data"))
        else:
            out.append(("whiteness", name, f"{w.outside}/{np.size(w.statistic)} lags outside, "
                        f"{w.allowed} allowed", "ok" if w.passed else "correlated"))
    return out


def _summary_text(s: Any) -> str:
    head = layout("FilterSummary", [Row("N", s.samples), Row("level", s.level),
                                    Row("which", s.which), Row("passed", s.passed)])
    lines = [head]
    groups: dict[str, list[str]] = {}
    for quantity, component, value, verdict in _summary_lines(s):
        groups.setdefault(quantity, []).append(
            " ".join(x for x in (component if component != "all" else "", value, verdict) if x))
    width = max(len(q) for q in groups) + 4
    for quantity, items in groups.items():
        shown = items[:SHOWN] + ([f"... ({len(items) - SHOWN} more)"] if len(items) > SHOWN
                                 else [])
        line = f"  {quantity:<{width - 2}}"
        for i, item in enumerate(shown):
            piece = item + (";" if i < len(shown) - 1 else "")
            if len(line) + len(piece) + 1 > WIDTH and line.strip() != quantity:
                lines.append(line.rstrip())
                line = " " * width
            line += piece + " "
        lines.append(line.rstrip())
    return "\n".join(lines)


def _summary_html(s: Any) -> str:
    title = (f"FilterSummary: N = {s.samples}, level {s.level:g}, {s.which} estimates, "
             f"{'passed' if s.passed else 'failed'}")
    table_html = grid(title, ("quantity", "component", "value", "verdict"), _summary_lines(s))
    verdicts = "".join(f"<li>{_html.escape(v)}</li>" for v in s.verdicts)
    return f'<div class="xhat-summary">{table_html}<ul>{verdicts}</ul></div>'
