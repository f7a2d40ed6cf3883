"""The pictures as a whole for :mod:`xhat.plot`, which re-exports them: the sets of a record
and of the lab by file stem, a figure written to a PNG, SVG or PDF file, and a figure as the
inline ``<svg>`` element of an HTML page."""

from __future__ import annotations

import hashlib
import io
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from matplotlib.figure import Figure

from . import _figures as F
from ._files import atomic_write
from ._filter_figures import _steady, plot_innovations, plot_riccati
from ._validate import as_probability
from .exceptions import ShapeError

if TYPE_CHECKING:
    from .lab import LabReport
    from .model import LinearModel

_FORMATS = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
# Dates left out so that the same figure gives the same file.
_METADATA = {"png": {}, "svg": {"Date": None}, "pdf": {"CreationDate": None}}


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
    # the single pictures are xhat.plot's, which imports this module: imported when drawing
    from .plot import _outputs, plot_bound_widths, plot_bounds, plot_data, plot_estimates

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
    from .plot import plot_bound_widths, plot_bounds, plot_data, plot_drain, plot_estimates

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
