"""One self-contained HTML page that shows a run: pictures, tables, the model, the verdicts.

``write_report`` writes the page from parts; ``lab_report`` and ``estimate_report`` build the
parts from the lab's :class:`~xhat.lab.LabReport` and from a user's record with its results.
The page loads nothing from anywhere (its pictures are inline SVG, its style and script are in
the page, and its Content-Security-Policy forbids every other source), so it opens offline and
can be mailed as one file. Everything that comes from the user (file names, column and signal
names, the command) is HTML-escaped.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from ._report_html import Table, Verdict, escape, page, slug, table_html
from ._report_parts import (
    _command,
    _figure_html,
    _lab_meaning,
    _model_html,
    _nis_meaning,
    _pictures,
    _section,
    _stream,
    _tables,
    _test_verdict,
    _text,
    _verdict_section,
    _verdicts,
    _white_meaning,
)
from ._report_record import (
    _differences_table,
    _estimates_table,
    _overlay,
    _record_figures,
    _record_table,
    _rows,
    _sensor_verdicts,
    _series,
    _truth_verdicts,
    _width_table,
)
from ._validate import as_probability, describe, model_and_data
from .exceptions import DataError, ShapeError

__all__ = ["Table", "Verdict", "estimate_report", "lab_report", "write_report"]

SUFFIXES = (".html", ".htm")


def write_report(path: str | os.PathLike[str], *, title: str, command: str | Sequence[str],
                 model: Any, tables: Any, figures: Mapping[str, Any], verdicts: Any,
                 notes: Iterable[str] = (), created: datetime | None = None) -> Path:
    """Write one self-contained HTML page, atomically (whole or not at all).

    The page shows, in this order, the consistency verdicts, the tables, the pictures (inline
    SVG), the model's matrices and the notes, under a header with the title, the command that
    made it, xhat's version and the date. It references no file and no URL.

    Parameters
    ----------
    path : path-like
        The page, ending ``.html`` or ``.htm`` (or a character device or FIFO, such as
        ``/dev/stdout``, written through); missing folders are created.
    title : str
        The page's title.
    command : str or sequence of str
        The command that made the page (an argument list is quoted as a shell would need).
    model : LinearModel or None
        The model whose matrices are shown (none when None).
    tables : sequence of Table, or mapping of title to Table or pandas DataFrame
        The tables; a DataFrame shows its index as the first column.
    figures : mapping of str to matplotlib Figure
        The pictures by name (a file stem such as ``"estimates"``); each caption is the
        figure's title (``suptitle``) when it has one, else the name.
    verdicts : sequence of Verdict or (name, text[, passed]) tuples, or mapping of name to a
        :class:`~xhat.diagnostics.ConsistencyTest`
        The consistency tests and what they say.
    notes : iterable of str
        Paragraphs at the end.
    created : datetime, optional
        The date shown; now when omitted.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    DataError
        When ``path`` does not end ``.html`` or ``.htm`` or is a directory.
    ShapeError
        When a part has the wrong type, naming it (``"figures['a']: expected a matplotlib
        Figure, got int 3"``).
    OSError
        When the file cannot be written.

    Examples
    --------
    >>> import os, tempfile, xhat
    >>> from xhat.report import Table, Verdict, write_report
    >>> path = write_report(os.path.join(tempfile.mkdtemp(), "run.html"), title="a run",
    ...                     command="xhat estimate --model m.json", model=xhat.tank(),
    ...                     tables=[Table("numbers", ("k", "x"), ((0, 1.5), (1, 2.25)))],
    ...                     figures={}, verdicts=[Verdict("NIS y1", "1.02 in [0.8, 1.2]", True)])
    >>> text = path.read_text(encoding="utf-8")
    >>> text.startswith("<!DOCTYPE html>"), "https:" in text
    (True, False)
    """
    from . import __version__
    from .io import atomic_write

    target = Path(os.fspath(path))
    if target.suffix.lower() not in SUFFIXES and not _stream(target):
        raise DataError(f"path: expected a file name ending .html or .htm, got {str(target)!r}")
    title = _text(title, "title")
    command = _command(command)
    tables = _tables(tables)
    verdicts = _verdicts(verdicts)
    notes = [_text(n, "notes") for n in ([notes] if isinstance(notes, str) else notes)]
    pictures = _pictures(figures)
    when = (datetime.now().astimezone() if created is None else created)
    if not isinstance(when, datetime):
        raise ShapeError(f"created: expected a datetime, got {describe(when)}")
    stamp = when.isoformat(timespec="seconds")
    generator = f"xhat {__version__}"
    made = (f"{generator} (Python {platform.python_version()}, NumPy {np.__version__}), "
            f"<time datetime=\"{escape(stamp)}\">{escape(stamp)}</time>")

    header = (f"<h1>{escape(title)}</h1>\n<dl class=\"meta\">"
              f"<dt>command</dt><dd><pre><code>{escape(command)}</code></pre></dd>"
              f"<dt>made by</dt><dd>{made}</dd></dl>")
    nav, sections = [], []
    used = {"verdicts", "tables", "pictures", "model", "notes"}
    if verdicts:
        nav.append(("verdicts", "Consistency"))
        sections.append(_verdict_section(verdicts))
    if tables:
        nav.append(("tables", "Tables"))
        sections.append(_section("tables", "Tables", [
            table_html(t, "table-" + slug(t.title, used)) for t in tables]))
    if pictures:
        nav.append(("pictures", "Pictures"))
        sections.append(_section("pictures", "Pictures", [
            _figure_html(name, svg, caption, slug(name, used)) for name, svg, caption in pictures
        ]))
    if model is not None:
        nav.append(("model", "Model"))
        sections.append(_section("model", "Model", _model_html(model)))
    if notes:
        nav.append(("notes", "Notes"))
        sections.append(_section("notes", "Notes", [f"<p>{escape(n)}</p>" for n in notes]))
    document = page(
        title=title, header=header, nav=nav, sections=sections,
        footer=f"Made by {made}. This page is self-contained: it loads nothing.",
        counts={"figures": len(pictures), "tables": len(tables) + bool(verdicts)},
        generator=generator)
    return atomic_write(target, lambda fh: fh.write(document))


def lab_report(report: Any, path: str | os.PathLike[str], *, command: str | Sequence[str],
               title: str | None = None, created: datetime | None = None) -> Path:
    """The lab's page: the Riccati table, the estimators compared, the constrained tank, the
    consistency tests, the lab's pictures and the tank model.

    Parameters
    ----------
    report : LabReport
        What :func:`xhat.lab.run_lab` returned.
    path : path-like
        The page (``.html``).
    command : str or sequence of str
        The command that ran the lab, shown on the page.
    title : str, optional
        The page's title; by default it names the samples and the seed.
    created : datetime, optional
        The date shown; now when omitted.

    Returns
    -------
    pathlib.Path
        ``path``.

    Examples
    --------
    >>> import os, tempfile
    >>> from xhat.lab import run_lab
    >>> from xhat.report import lab_report
    >>> page = lab_report(run_lab(samples=30), os.path.join(tempfile.mkdtemp(), "lab.html"),
    ...                   command="xhat lab --report lab.html")
    >>> "Riccati recursion" in page.read_text(encoding="utf-8")
    True
    """
    from .lab import LabReport, riccati_rows

    if not isinstance(report, LabReport):
        raise ShapeError(f"report: expected an xhat.lab.LabReport, got {describe(report)}")
    truth = _lab_truth(report)
    model, data = report.model, report.data
    pct = f"{100 * report.level:g} %"
    steady = report.steady
    riccati = Table(
        "Riccati recursion",
        ("k", "L[k]", "P[k]"),
        tuple((k, L, P) for k, (L, P) in enumerate(riccati_rows(report))),
        note=(f"k = 0, 1, ... until P[k] has converged; steady state: L = {steady.L[0, 0]:.4f}, "
              f"P = {steady.P[0, 0]:.4f}, pole of A - L C = {steady.poles[0].real:.4f}"))
    rows = []
    for m in report.methods:
        nis = m.nis(model, data)
        row = [m.name, m.description]
        if truth is not None:
            row += [m.rmse(truth), _statistic(m.coverage(truth)), _statistic(m.nees(truth))]
        rows.append((*row, _statistic(nis), m.seconds))
    columns = ("method", "what it is", *(("RMSE", f"coverage of the {pct} bounds",
                                          "NEES") if truth is not None else ()),
               "NIS", "seconds")
    tables = [riccati, Table("The estimators on the record", columns, tuple(rows),
                             note="NEES and NIS are time-averages, expected 1; a dash: the "
                                  "method has no covariances (or is not a predictor, for NIS)")]
    if report.drain_methods:
        tables.append(Table(
            "Constraints: the tank draining to empty (true volume >= 0)",
            ("method", "what it is", "RMSE", "lowest estimate", "seconds"),
            tuple((m.name, m.description, m.rmse(report.drain_truth), float(m.means.min()),
                   m.seconds) for m in report.drain_methods)))
    words = {"nees": "NEES", "nis": "NIS"}
    verdicts = [_test_verdict(f"{words.get(key, key)} of the Kalman filter over the Monte Carlo "
                              "runs", test, _lab_meaning(key, test))
                for key, test in (report.monte_carlo or {}).items()]
    for key, test in (getattr(report, "record_tests", None) or {}).items():
        kind, _, sensor = str(key).partition(" ")
        sensor = _sensor_name(model, sensor)
        meaning = (_white_meaning(sensor, test) if kind.lower() == "whiteness"
                   else _nis_meaning(sensor, test))
        verdicts.append(_test_verdict(f"{kind} of the Kalman filter for {sensor} on the record",
                                      test, meaning))
    for m in report.methods:
        nis = m.nis(model, data)
        if nis is not None:
            verdicts.append(_test_verdict(f"NIS of {m.name} on the record", nis,
                                          _lab_meaning("nis", nis)))
    N = len(data.y)
    source = getattr(report, "source", None) or f"simulated tank, seed {report.seed}"
    notes = [f"The record: {source}, {N} samples; bounds at {pct}, consistency tests at 99 %."]
    if report.monte_carlo:
        notes.append("The Monte Carlo tests draw the true initial state from the prior, so that "
                     "the filter's claim holds from the first sample.")
    if truth is None:
        notes.append("The true states are not known: no RMSE, coverage or NEES.")
    return write_report(
        path, title=title or f"xhat lab: {source}, {N} samples", command=command, model=model,
        tables=tables, figures=_lab_figures(report), verdicts=verdicts, notes=notes,
        created=created)


def _sensor_name(model: Any, key: str) -> str:
    """The sensor's name for a test key's ``y2`` (the model's own name when it has one)."""
    names = model.output_names
    if key in names:
        return key
    if key[:1] == "y" and key[1:].isdigit() and 1 <= int(key[1:]) <= len(names):
        return names[int(key[1:]) - 1]
    return key


def estimate_report(path: str | os.PathLike[str], *, model: Any, y: Any, results: Any,
                    command: str | Sequence[str], u: Any = None, truth: Any = None,
                    level: float = 0.95, title: str | None = None, verdicts: Any = (),
                    created: datetime | None = None) -> Path:
    """The page of a user's own record: the record, the estimates of each method compared, their
    bounds, the consistency of each filter per sensor, the pictures and the model.

    Parameters
    ----------
    path : path-like
        The page (``.html``).
    model : LinearModel
        The model the estimates used; its signal names label the tables.
    y : (N, p) array_like
        The measurements (NaN missing).
    results : mapping of str to a result
        Each method's result by name: a KalmanResult (its predictions ``x(k|k-1)``, or its
        filtered estimates ``x(k|k)`` when the name is ``"current"`` or ``"filtered"``), a
        SmootherResult, BatchResult or MHEResult, an object with ``means`` (and
        ``covariances``), a ``(means, covariances)`` pair or an (N or N+1, n) array of means.
    command : str or sequence of str
        The command that made the estimates, shown on the page.
    u : (N, m) array_like, optional
        The inputs, when the model has any.
    truth : (N or N+1, n) array_like, optional
        The true states, when known (simulated data): RMSE, coverage and NEES are then shown.
    level : float
        Level of the bounds and confidence of the tests, in (0, 1).
    title : str, optional
        The page's title; by default it names the methods and the record's size.
    verdicts : sequence, optional
        More verdicts, after the page's own: as for :func:`write_report`, and a plain str is a
        reading of the tests ("R looks too large for y2").
    created : datetime, optional
        The date shown; now when omitted.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ShapeError
        For a result that is none of the above or does not fit the record, naming it
        (``"results['mine']: expected means of shape (100, 1) or (101, 1), got (7, 1)"``).

    Examples
    --------
    >>> import os, tempfile, numpy as np, xhat
    >>> from xhat.report import estimate_report
    >>> model = xhat.tank()
    >>> data = xhat.simulate(model, np.ones(40), 10.0, seed=1)
    >>> r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    >>> page = estimate_report(os.path.join(tempfile.mkdtemp(), "est.html"), model=model,
    ...                        y=data.y, u=data.u, results={"kalman": r},
    ...                        command="xhat estimate --report est.html")
    >>> model.output_names
    ('q_out',)
    >>> "NIS of kalman for q_out" in page.read_text(encoding="utf-8")
    True
    """
    level = as_probability(level, "level")
    y, u = model_and_data(model, y, u)
    N = len(y)
    if not isinstance(results, Mapping) or not results:
        raise ShapeError(f"results: expected a non-empty mapping of method name to result, got "
                         f"{describe(results)}")
    series = [_series(str(name), r, N, model.n) for name, r in results.items()]
    truth_arr = None if truth is None else _rows(truth, "truth", N, model.n)
    if isinstance(verdicts, str) or not isinstance(verdicts, Sequence):
        raise ShapeError(f"verdicts: expected a sequence, got {describe(verdicts)}")
    extra = _verdicts([Verdict("what the tests suggest", "", None, v) if isinstance(v, str)
                       else v for v in verdicts])
    tables = [_record_table(model, y, u)]
    tables.append(_estimates_table(series, truth_arr, model, level))
    tables.append(_width_table(series, model, level))
    if len(series) > 1:
        tables.append(_differences_table(series, model))
    shown = []
    for s in series:
        shown += _sensor_verdicts(s, model, level)
        if truth_arr is not None and s.covariances is not None:
            shown += _truth_verdicts(s, truth_arr, level)
    names = ", ".join(s.name for s in series)
    notes = [f"{N} samples, n = {model.n} state(s), p = {model.p} output(s), m = {model.m} "
             f"input(s); bounds at {100 * level:g} %, tests at the same confidence.",
             "Row k of every estimate is the estimate of x[k], counted from 0; a predictor's "
             "uses y[0..k-1], a filtered estimate y[0..k], a smoothed one the whole record."]
    return write_report(
        path, title=title or f"xhat estimate: {names} on {N} samples", command=command,
        model=model, tables=tables, figures=_record_figures(model, y, u, results, truth_arr,
                                                            level),
        verdicts=shown + extra, notes=notes, created=created)


# -- the lab ------------------------------------------------------------------------------------


def _lab_truth(report: Any) -> np.ndarray | None:
    x = getattr(report.data, "x", None)
    return None if x is None else report.truth


def _statistic(test: Any) -> float | None:
    return None if test is None else float(np.asarray(test.statistic))


def _lab_figures(report: Any) -> dict[str, Any]:
    from . import plot

    lab_figures = getattr(plot, "lab_figures", None)
    if callable(lab_figures):
        return dict(lab_figures(report))
    truth = _lab_truth(report)
    return {"estimates": _overlay(
        "The estimators on the record", truth,
        [(m.name, m.means, m.covariances, report.level) for m in report.methods],
        report.model)}
