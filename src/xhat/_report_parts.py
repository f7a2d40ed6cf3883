"""The parts of a report page, checked and rendered: the caller's title, command, tables,
verdicts and figures read into what :func:`xhat.report.write_report` shows, the page's sections
as HTML, and what a consistency test says as a :class:`~xhat.report.Verdict` with its reading.
"""

from __future__ import annotations

import io
import shlex
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._report_html import Table, Verdict, escape, inline_svg, matrix_html
from ._validate import describe
from .exceptions import ShapeError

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


# -- verdicts: what a test says ----------------------------------------------------------------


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
