"""One self-contained HTML page that shows a run: pictures, tables, the model, the verdicts.

``write_report`` writes the page from parts; ``lab_report`` and ``estimate_report`` build the
parts from the lab's :class:`~xhat.lab.LabReport` and from a user's record with its results.
The page loads nothing from anywhere (its pictures are inline SVG, its style and script are in
the page, and its Content-Security-Policy forbids every other source), so it opens offline and
can be mailed as one file. Everything that comes from the user (file names, column and signal
names, the command) is HTML-escaped.
"""

from __future__ import annotations

import io
import os
import platform
import shlex
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from ._report_html import (
    Table,
    Verdict,
    escape,
    inline_svg,
    matrix_html,
    page,
    slug,
    table_html,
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


# -- the parts of write_report -----------------------------------------------------------------


def _stream(target: Path) -> bool:
    """Whether ``target`` is a character device or a FIFO (``/dev/stdout``, a pipe), which is
    written through whatever its name."""
    import stat

    try:
        mode = target.stat().st_mode
    except OSError:
        return False
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


def _text(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise ShapeError(f"{name}: expected a str, got {describe(value)}")
    return value


def _command(command: Any) -> str:
    if isinstance(command, str):
        return command
    if isinstance(command, Sequence) and all(isinstance(a, str) for a in command):
        return shlex.join(command)
    raise ShapeError(f"command: expected a str or a sequence of str, got {describe(command)}")


def _tables(tables: Any) -> list[Table]:
    if isinstance(tables, Mapping):
        items = list(tables.items())
    elif isinstance(tables, Sequence) and not isinstance(tables, str):
        items = [(None, t) for t in tables]
    else:
        raise ShapeError(f"tables: expected a sequence of Table or a mapping of title to table, "
                         f"got {describe(tables)}")
    out = []
    for i, (title, t) in enumerate(items):
        where = f"tables[{title!r}]" if title is not None else f"tables[{i}]"
        if isinstance(t, Table):
            _check_table(t, where)
            out.append(t if title is None else Table(str(title), t.columns, t.rows, t.note))
        elif _is_dataframe(t):
            out.append(_frame_table(str(title if title is not None else i + 1), t))
        else:
            raise ShapeError(f"{where}: expected an xhat.report.Table or a pandas DataFrame, "
                             f"got {describe(t)}")
    return out


def _check_table(t: Table, where: str) -> None:
    """A table's columns are a sequence and its rows sequences of cells."""
    rows = t.rows
    if (isinstance(t.columns, str) or not isinstance(t.columns, Sequence)
            or isinstance(rows, str) or not isinstance(rows, Sequence)
            or any(isinstance(r, str) or not isinstance(r, Sequence) for r in rows)):
        raise ShapeError(f"{where}: expected columns as a sequence of names and rows as a "
                         f"sequence of sequences of cells, got columns {describe(t.columns)} "
                         f"and rows {describe(rows)}")


def _is_dataframe(value: Any) -> bool:
    return type(value).__name__ == "DataFrame" and hasattr(value, "itertuples")


def _frame_table(title: str, frame: Any) -> Table:
    index = ", ".join(str(n) for n in frame.index.names if n is not None)
    columns = (index, *(str(c) for c in frame.columns))
    rows = tuple((str(k), *(_plain(v) for v in row)) for k, *row in frame.itertuples())
    return Table(title, columns, rows)


def _plain(value: Any) -> Any:
    """A numpy scalar as the Python number it holds (for formatting), anything else as is."""
    return value.item() if isinstance(value, np.generic) else value


def _verdicts(verdicts: Any) -> list[Verdict]:
    if isinstance(verdicts, Mapping):
        return [_test_verdict(str(k), v, "") if not isinstance(v, Verdict) else v
                for k, v in verdicts.items()]
    if not isinstance(verdicts, Sequence) or isinstance(verdicts, str):
        raise ShapeError(f"verdicts: expected a sequence of Verdict or a mapping of name to "
                         f"ConsistencyTest, got {describe(verdicts)}")
    out = []
    for i, v in enumerate(verdicts):
        if isinstance(v, Verdict):
            out.append(v)
        elif (isinstance(v, tuple) and len(v) in (2, 3) and all(isinstance(s, str) for s in v[:2])
              and (len(v) == 2 or v[2] is None or isinstance(v[2], bool | np.bool_))):
            out.append(Verdict(v[0], v[1], None if len(v) == 2 else v[2]))
        else:
            raise ShapeError(f"verdicts[{i}]: expected a Verdict or a (name, text[, passed]) "
                             f"tuple, got {describe(v)}")
    return out


def _pictures(figures: Any) -> list[tuple[str, str, str]]:
    """(name, inline svg, caption) of each figure."""
    from matplotlib.figure import Figure

    if not isinstance(figures, Mapping):
        raise ShapeError(f"figures: expected a mapping of name to matplotlib Figure, got "
                         f"{describe(figures)}")
    out = []
    for k, (name, fig) in enumerate(figures.items()):
        if not isinstance(fig, Figure):
            raise ShapeError(f"figures[{name!r}]: expected a matplotlib Figure, got "
                             f"{describe(fig)}")
        caption = fig.get_suptitle() or str(name)
        out.append((str(name), inline_svg(_svg(fig), f"f{k}-", caption), caption))
    return out


def _svg(fig: Any) -> str:
    """The figure as SVG text: the pictures module's when it has one, else matplotlib's."""
    from . import plot

    svg_text = getattr(plot, "svg_text", None)
    if callable(svg_text):
        return svg_text(fig)
    buffer = io.StringIO()
    # No date and no creator: the same figure gives the same bytes, and the page no URL.
    fig.savefig(buffer, format="svg", metadata={"Date": None, "Creator": None})
    return buffer.getvalue()


def _section(ident: str, heading: str, parts: Sequence[str]) -> str:
    return f'<section id="{ident}">\n<h2>{escape(heading)}</h2>\n' + "\n".join(parts) + \
        "\n</section>"


def _figure_html(name: str, svg: str, caption: str, ident: str) -> str:
    label = caption if caption == name else f"{caption} ({name})"
    return (f'<figure class="xhat-figure" id="figure-{ident}">\n{svg}\n'
            f"<figcaption>{escape(label)}</figcaption>\n</figure>")


def _verdict_section(verdicts: Sequence[Verdict]) -> str:
    rows = []
    for v in verdicts:
        if v.passed is None:
            status = "<td>\u2013</td>"
        else:
            status = (f'<td class="{"pass" if v.passed else "fail"}">'
                      f'{"pass" if v.passed else "FAIL"}</td>')
        rows.append(f"<tr><td>{escape(v.name)}</td><td>{escape(v.value)}</td>{status}"
                    f"<td>{escape(v.meaning)}</td></tr>")
    failed = sum(v.passed is False for v in verdicts)
    summary = (f"{failed} of {len(verdicts)} tests failed." if failed
               else f"All {len(verdicts)} tests passed." if all(v.passed for v in verdicts)
               else f"No test failed ({len(verdicts)} shown).")
    return _section("verdicts", "Consistency", [
        f'<p class="{"fail" if failed else "pass"}">{summary}</p>',
        '<div class="scroll" id="table-verdicts"><table><caption>The consistency tests'
        "</caption>\n<thead><tr><th scope=\"col\">test</th><th scope=\"col\">value</th>"
        "<th scope=\"col\">verdict</th><th scope=\"col\">what it suggests</th></tr></thead>\n"
        "<tbody>\n" + "\n".join(rows) + "\n</tbody></table></div>"])


def _model_html(model: Any) -> list[str]:
    from .model import LinearModel

    if not isinstance(model, LinearModel):
        raise ShapeError(f"model: expected an xhat.LinearModel or None, got {describe(model)}")
    x, u, yn = model.state_names, model.input_names, model.output_names
    q = model.Q.shape[-1]
    w = tuple(f"w{i + 1}" for i in range(q))

    def step(M: np.ndarray) -> np.ndarray:
        return M[0] if M.ndim == 3 else M

    parts = [("A", model.A, x, x), ("B", model.B, x, u), ("C", model.C, yn, x),
             ("D", model.D, yn, u), ("Q", model.Q, w, w), ("R", model.R, yn, yn),
             ("S", model.S, w, yn), ("G", model.G, x, w), ("H", model.H, yn, w)]
    shown = []
    for name, M, rows, cols in parts:
        M = step(np.asarray(M, dtype=float))
        if M.size == 0:
            continue  # no inputs: B and D are empty
        if name in ("D", "S", "H") and not M.any():
            continue
        if name == "G" and M.shape[0] == M.shape[1] and np.array_equal(M, np.eye(M.shape[0])):
            continue
        shown.append(matrix_html(name, M, rows, cols))
    facts = [f"n = {model.n} state(s), m = {model.m} input(s), p = {model.p} output(s)"]
    facts.append("sample time T = " + (f"{model.T:g}" if model.T is not None else "not given"))
    if model.time_varying:
        facts.append(f"time-varying over {model.steps} steps: step 0 is shown")
    omitted = [n for n in ("D", "S", "H") if not step(np.asarray(getattr(model, n))).any()]
    if omitted:
        facts.append(f"{', '.join(omitted)} zero")
    if not any(s.startswith('<div class="scroll"><table class="matrix"><caption>G ')
               for s in shown):
        facts.append("G = I")
    return [f'<p class="note">{escape("; ".join(facts))}</p>',
            '<div class="matrices">' + "\n".join(shown) + "</div>"]


# -- the lab ------------------------------------------------------------------------------------


def _lab_truth(report: Any) -> np.ndarray | None:
    x = getattr(report.data, "x", None)
    return None if x is None else report.truth


def _statistic(test: Any) -> float | None:
    return None if test is None else float(np.asarray(test.statistic))


def _test_verdict(name: str, test: Any, meaning: str) -> Verdict:
    from .diagnostics import ConsistencyTest

    if not isinstance(test, ConsistencyTest):
        raise ShapeError(f"verdicts[{name!r}]: expected a ConsistencyTest or a Verdict, got "
                         f"{describe(test)}")
    stat = np.asarray(test.statistic, dtype=float)
    if not np.isfinite(stat).any():
        return Verdict(name, "no data", None, "nothing to test (no observed data)")
    if stat.ndim == 0:
        value = (f"{float(stat):.4g} in [{float(np.asarray(test.lower)):.4g}, "
                 f"{float(np.asarray(test.upper)):.4g}]")
    else:
        bound = float(np.nanmax(test.upper))
        value = f"{test.outside} of {stat.size} outside \u00b1{bound:.3g} (allowed {test.allowed})"
    if test.rejected:
        value += f", {test.rejected} rejected by the gate"
    return Verdict(name, value, bool(test.passed), meaning)


def _lab_meaning(key: str, test: Any) -> str:
    if test.passed:
        return "consistent with the model"
    key = key.lower()
    if key == "whiteness":
        return ("the innovations are correlated in time: the dynamics, or the split between Q "
                "and R, look wrong")
    high = float(np.asarray(test.statistic)) > float(np.asarray(test.upper))
    if key == "coverage":
        return ("the bounds are too wide: the covariances look too large" if high else
                "the bounds are too narrow: the filter is over-confident")
    what = "errors" if key == "nees" else "innovations"
    return (f"the {what} are larger than the covariances say: Q or R looks too small" if high
            else f"the {what} are smaller than the covariances say: Q or R looks too large")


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


# -- a user's record ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Series:
    """One method's estimates of x[0..N-1] on the record, with what it knows of them."""

    name: str
    kind: str
    means: np.ndarray
    covariances: np.ndarray | None
    innovations: np.ndarray | None = None
    S: np.ndarray | None = None
    log_likelihood: float | None = None
    rejected: np.ndarray | None = None


def _rows(values: Any, name: str, N: int, n: int) -> np.ndarray:
    """The first N rows of an (N, n) or (N+1, n) array (or (N,), (N+1,) when n = 1)."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected an array of shape ({N}, {n}) or ({N + 1}, {n}), got "
                         f"{describe(values)}") from None
    if arr.ndim == 1 and n == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] not in (N, N + 1) or arr.shape[1] != n:
        raise ShapeError(f"{name}: expected an array of shape ({N}, {n}) or ({N + 1}, {n}), got "
                         f"{arr.shape}")
    return arr[:N]


def _covariance_rows(values: Any, name: str, N: int, n: int) -> np.ndarray | None:
    if values is None:
        return None
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected covariances of shape ({N}, {n}, {n}), got "
                         f"{describe(values)}") from None
    if arr.ndim == 2 and arr.shape == (n, n):
        arr = np.broadcast_to(arr, (N, n, n))
    if arr.ndim != 3 or arr.shape[0] not in (N, N + 1) or arr.shape[1:] != (n, n):
        raise ShapeError(f"{name}: expected covariances of shape ({N}, {n}, {n}) or "
                         f"({N + 1}, {n}, {n}), got {arr.shape}")
    return arr[:N]


def _series(name: str, r: Any, N: int, n: int) -> _Series:
    from .batch import BatchResult
    from .kalman import KalmanResult
    from .mhe import MHEResult
    from .smoother import SmootherResult

    where = f"results[{name!r}]"
    if isinstance(r, KalmanResult):
        if np.ndim(r.filtered_means) != 2:
            raise ShapeError(f"{where}: expected the result of one record, got a batch of "
                             f"shape {np.shape(r.filtered_means)[:-2]}")
        filtered = name.lower() in ("current", "filtered")
        means = r.filtered_means if filtered else r.predicted_means
        cov = r.filtered_covariances if filtered else r.predicted_covariances
        kind = "filtered x(k|k)" if filtered else "predicted x(k|k-1)"
        return _Series(name, kind, _rows(means, where, N, n),
                       _covariance_rows(cov, where, N, n), r.innovations,
                       r.innovation_covariances, float(np.asarray(r.log_likelihood)),
                       r.rejected)
    if isinstance(r, SmootherResult | BatchResult):
        kind = "smoothed x(k|N-1)" if isinstance(r, SmootherResult) else "full information"
        if np.ndim(r.means) != 2:
            raise ShapeError(f"{where}: expected the result of one record, got a batch")
        return _Series(name, kind, _rows(r.means, where, N, n),
                       _covariance_rows(r.covariances, where, N, n))
    if isinstance(r, MHEResult):
        if np.ndim(r.means) != 2:
            raise ShapeError(f"{where}: expected the result of one record, got a batch")
        return _Series(name, "moving horizon x(k|k-1)", _rows(r.means, where, N, n), None)
    if isinstance(r, tuple) and len(r) == 2:
        return _Series(name, "given", _rows(r[0], where, N, n),
                       _covariance_rows(r[1], where, N, n))
    if hasattr(r, "means"):
        return _Series(name, "given", _rows(r.means, where, N, n),
                       _covariance_rows(getattr(r, "covariances", None), where, N, n))
    if isinstance(r, np.ndarray | list):
        return _Series(name, "given", _rows(r, where, N, n), None)
    raise ShapeError(f"{where}: expected a KalmanResult, SmootherResult, BatchResult, MHEResult, "
                     f"(means, covariances) or an array of means, got {describe(r)}")


def _stats(a: np.ndarray) -> tuple[Any, Any, Any]:
    finite = a[np.isfinite(a)]
    if finite.size == 0:
        return None, None, None
    return float(finite.min()), float(finite.max()), float(finite.mean())


def _record_table(model: Any, y: np.ndarray, u: np.ndarray) -> Table:
    rows = []
    for j, name in enumerate(model.output_names):
        rows.append((name, "measurement", int(np.isnan(y[:, j]).sum()), *_stats(y[:, j])))
    for i, name in enumerate(model.input_names):
        rows.append((name, "input", int(np.isnan(u[:, i]).sum()), *_stats(u[:, i])))
    return Table(f"The record: {len(y)} samples", ("signal", "kind", "missing", "min", "max",
                                                   "mean"), tuple(rows))


def _estimates_table(series: Sequence[_Series], truth: np.ndarray | None, model: Any,
                     level: float) -> Table:
    from . import diagnostics
    from .kalman import confidence_bounds

    pct = f"{100 * level:g} %"
    columns = ["method", "estimate"]
    if truth is not None:
        columns += ["RMSE", f"coverage of the {pct} bounds", "NEES"]
    columns += ["log-likelihood"] + [f"last {x}" for x in model.state_names]
    rows = []
    for s in series:
        row: list[Any] = [s.name, s.kind]
        if truth is not None:
            row.append(float(np.sqrt(np.nanmean((s.means - truth) ** 2))))
            if s.covariances is None:
                row += [None, None]
            else:
                lo, hi = confidence_bounds(s.means, s.covariances, level)
                row.append(float(np.mean((truth >= lo) & (truth <= hi))))
                row.append(float(np.asarray(diagnostics.nees(
                    truth - s.means, s.covariances, axis=None).statistic)))
        row.append(s.log_likelihood)
        row += [float(v) for v in s.means[-1]]
        rows.append(tuple(row))
    return Table("The estimates", tuple(columns), tuple(rows),
                 note="last: the estimate of the record's last state x[N-1]")


def _width_table(series: Sequence[_Series], model: Any, level: float) -> Table:
    from .kalman import confidence_bounds

    columns = ["method"]
    for x in model.state_names:
        columns += [f"{x}: first", f"{x}: mean", f"{x}: last"]
    rows = []
    for s in series:
        if s.covariances is None:
            rows.append((s.name, *([None] * (3 * model.n))))
            continue
        lo, hi = confidence_bounds(s.means, s.covariances, level)
        width = hi - lo
        rows.append((s.name, *(v for j in range(model.n)
                               for v in (width[0, j], float(np.mean(width[:, j])),
                                         width[-1, j]))))
    return Table(f"Width of the {100 * level:g} % bounds", tuple(columns), tuple(rows),
                 note="a dash: the method reports no covariances")


def _differences_table(series: Sequence[_Series], model: Any) -> Table:
    rows = []
    for i, a in enumerate(series):
        for b in series[i + 1:]:
            d = np.abs(a.means - b.means)
            rows.append((a.name, b.name, *(float(np.nanmax(d[:, j])) for j in range(model.n))))
    return Table("Largest difference between the methods' estimates",
                 ("method", "and", *model.state_names), tuple(rows))


def _sensor_verdicts(s: _Series, model: Any, level: float) -> list[Verdict]:
    """NIS and whiteness of a filter's innovations, sensor by sensor, with what they suggest."""
    from . import diagnostics

    if s.innovations is None or s.S is None:
        return []
    e, S, out = s.innovations, s.S, []
    N = len(e)
    rejected = s.rejected
    for j, sensor in enumerate(model.output_names):
        ej, Sj = e[:, j:j + 1], S[:, j:j + 1, j:j + 1]
        rj = None if rejected is None else rejected[:, j:j + 1]
        nis = diagnostics.nis(ej, Sj, confidence=level, rejected=rj)
        out.append(_test_verdict(f"NIS of {s.name} for {sensor}", nis, _nis_meaning(sensor, nis)))
        observed = int(np.isfinite(ej).sum())
        if observed >= 3 and N >= 3:
            white = diagnostics.whiteness(ej, Sj, lags=min(20, N - 1), confidence=level,
                                          rejected=rj)
            out.append(_test_verdict(f"whiteness of {s.name} for {sensor}", white,
                                     _white_meaning(sensor, white)))
    return out


def _nis_meaning(sensor: str, nis: Any) -> str:
    """What one sensor's NIS says: its innovations larger or smaller than the model's."""
    if nis.passed:
        return "consistent with the model"
    if float(np.asarray(nis.statistic)) > float(np.asarray(nis.upper)):
        return (f"the innovations of {sensor} are larger than the model says: R looks too small "
                f"for {sensor} (or Q too small)")
    return (f"the innovations of {sensor} are smaller than the model says: R looks too large "
            f"for {sensor} (or Q too large)")


def _white_meaning(sensor: str, white: Any) -> str:
    if white.passed:
        return "white, as the model says"
    return (f"the innovations of {sensor} are correlated in time: the dynamics, or the split "
            f"between Q and R, look wrong for {sensor}")


def _truth_verdicts(s: _Series, truth: np.ndarray, level: float) -> list[Verdict]:
    from . import diagnostics
    from .kalman import confidence_bounds

    nees = diagnostics.nees(truth - s.means, s.covariances, axis=None, confidence=level)
    lo, hi = confidence_bounds(s.means, s.covariances, level)
    cov = diagnostics.coverage(truth, lo, hi, level=level, axis=None, confidence=level)
    return [_test_verdict(f"NEES of {s.name} against the truth", nees, _lab_meaning("nees", nees)),
            _test_verdict(f"coverage of {s.name} against the truth", cov,
                          _lab_meaning("coverage", cov))]


def _record_figures(model: Any, y: np.ndarray, u: np.ndarray, results: Any,
                    truth: np.ndarray | None, level: float) -> dict[str, Any]:
    from . import plot

    record_figures = getattr(plot, "record_figures", None)
    if callable(record_figures):
        return dict(record_figures(model, y, results, u=u, truth=truth, level=level))
    N = len(y)
    series = [_series(str(k), r, N, model.n) for k, r in results.items()]
    return {"estimates": _overlay("The estimates", truth,
                                  [(s.name, s.means, s.covariances, level) for s in series],
                                  model)}


def _overlay(title: str, truth: np.ndarray | None, curves: Sequence[tuple], model: Any) -> Any:
    """A plain picture, for as long as :mod:`xhat.plot` draws none: every method's estimate of
    each state in one panel, the first method's bounds shaded."""
    from matplotlib.figure import Figure

    from .kalman import confidence_bounds

    n = model.n
    fig = Figure(figsize=(7.0, 2.6 * n), layout="constrained")
    fig.suptitle(title)
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    for j, ax in enumerate(axes):
        if truth is not None:
            ax.plot(truth[:, j], color="black", linewidth=1.0, label="truth")
        for k, (name, means, cov, lvl) in enumerate(curves):
            t = np.arange(len(means))
            ax.plot(t, means[:, j], linewidth=1.0, label=name)
            if k == 0 and cov is not None:
                lo, hi = confidence_bounds(means, cov[:len(means)], lvl)
                ax.fill_between(t, lo[:, j], hi[:, j], alpha=0.2, linewidth=0,
                                label=f"{name}: {100 * lvl:g} % bounds")
        ax.set_ylabel(model.state_names[j])
        ax.set_xlabel("sample k")
        ax.legend(loc="best", fontsize=8)
    return fig
