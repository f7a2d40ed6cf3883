"""The pieces of the HTML report: escaping, inline SVG, tables, matrices and the page itself.

Everything here is a pure function from values to text. The page loads nothing: its style and
its one script are inline, the pictures are inline SVG, and a Content-Security-Policy forbids
any other source, so that a page that tried to fetch something would say so in the console
instead of working online and breaking offline.
"""

from __future__ import annotations

import base64
import hashlib
import html
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np

from .exceptions import ShapeError

# The page's one script. It measures every picture and table as laid out, writes the size into
# ``data-rendered`` (which a headless browser's ``--dump-dom`` shows) and says in the console only
# when something is not shown, so that a clean console means a complete page.
SCRIPT = """\
(function () {
  "use strict";
  var missing = [];
  var items = document.querySelectorAll("figure.xhat-figure > svg, table");
  for (var i = 0; i < items.length; i++) {
    var box = items[i].getBoundingClientRect();
    var w = Math.round(box.width), h = Math.round(box.height);
    items[i].setAttribute("data-rendered", w + "x" + h);
    if (!(w > 0 && h > 0)) {
      var owner = items[i].closest("[id]");
      missing.push(owner ? owner.id : items[i].tagName);
    }
  }
  document.body.setAttribute("data-rendered", String(items.length));
  if (missing.length) {
    console.error("xhat report: not shown: " + missing.join(", "));
  }
})();
"""

STYLE = """\
:root { color-scheme: light; --ink: #1d2327; --soft: #5b6770; --rule: #d5dadf;
        --pass: #1a7f37; --fail: #b42318; --band: #f4f6f8; }
* { box-sizing: border-box; }
body { margin: 0 auto; max-width: 72rem; padding: 1.5rem 1.25rem 3rem; color: var(--ink);
       font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; }
h1 { font-size: 1.6rem; margin: 0 0 .75rem; }
h2 { font-size: 1.25rem; margin: 2rem 0 .75rem; padding-bottom: .25rem;
     border-bottom: 1px solid var(--rule); }
h3 { font-size: 1rem; margin: 1.25rem 0 .5rem; }
dl.meta { display: grid; grid-template-columns: max-content 1fr; gap: .25rem 1rem; margin: 0; }
dl.meta dt { color: var(--soft); }
dl.meta dd { margin: 0; min-width: 0; }
pre { margin: 0; padding: .5rem .75rem; background: var(--band); border-radius: 4px;
      overflow-x: auto; white-space: pre-wrap; word-break: break-all; }
nav ul { margin: .75rem 0 0; padding: 0; list-style: none; display: flex; flex-wrap: wrap;
         gap: .25rem 1.25rem; }
nav a, a { color: #0b5cad; }
.scroll { overflow-x: auto; margin: 0 0 1rem; }
table { border-collapse: collapse; font-variant-numeric: tabular-nums; }
caption { text-align: left; font-weight: 600; padding: 0 0 .35rem; caption-side: top; }
th, td { padding: .2rem .65rem; border-bottom: 1px solid var(--rule); vertical-align: top; }
thead th { border-bottom: 2px solid var(--ink); text-align: left; }
td.num { text-align: right; }
tbody tr:nth-child(even) { background: var(--band); }
table.matrix td { text-align: right; }
table.matrix th { color: var(--soft); font-weight: normal; }
.matrices { display: flex; flex-wrap: wrap; gap: .5rem 2rem; align-items: flex-start; }
.pass { color: var(--pass); font-weight: 600; }
.fail { color: var(--fail); font-weight: 600; }
.note { color: var(--soft); margin: .25rem 0 1rem; }
figure.xhat-figure { margin: 0 0 1.5rem; break-inside: avoid; }
figure.xhat-figure > svg { display: block; max-width: 100%; height: auto; }
figcaption { color: var(--soft); margin-top: .25rem; }
footer { margin-top: 2.5rem; color: var(--soft); font-size: .85rem; }
@media print { nav { display: none; } body { max-width: none; } }
"""


def escape(value: Any) -> str:
    """``value`` as HTML text: every ``& < > " '`` escaped (safe in text and attributes).

    Examples
    --------
    >>> escape("<b>y1 & y2</b>")
    '&lt;b&gt;y1 &amp; y2&lt;/b&gt;'
    """
    return html.escape(str(value), quote=True)


def slug(text: str, used: set[str]) -> str:
    """An HTML id from ``text`` (letters, digits and dashes only), unique within ``used``.

    Examples
    --------
    >>> used = set()
    >>> slug("Bound widths", used), slug("bound  widths!", used)
    ('bound-widths', 'bound-widths-2')
    """
    base = re.sub(r"[^a-z0-9]+", "-", str(text).lower()).strip("-") or "item"
    candidate, k = base, 2
    while candidate in used:
        candidate, k = f"{base}-{k}", k + 1
    used.add(candidate)
    return candidate


def number(value: Any, digits: int = 4) -> str:
    """A table cell's text: numbers to ``digits`` significant digits, booleans as pass/FAIL,
    None and NaN as a dash.

    Examples
    --------
    >>> number(0.123456), number(3), number(True), number(float("nan"))
    ('0.1235', '3', 'pass', '–')
    """
    if value is None:
        return "\u2013"
    if isinstance(value, bool | np.bool_):
        return "pass" if value else "FAIL"
    if isinstance(value, Integral):
        return str(int(value))
    if isinstance(value, Real):
        v = float(value)
        return "\u2013" if math.isnan(v) else f"{v:.{digits}g}"
    return str(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool | np.bool_)


def cell(value: Any, tag: str = "td") -> str:
    """One ``<td>`` (numbers right-aligned; pass/FAIL coloured).

    Examples
    --------
    >>> cell(2.5), cell(False)
    ('<td class="num">2.5</td>', '<td class="fail">FAIL</td>')
    """
    text = number(value)
    classes = []
    if _is_number(value):
        classes.append("num")
    if isinstance(value, bool | np.bool_):
        classes.append("pass" if value else "fail")
    attr = f' class="{" ".join(classes)}"' if classes else ""
    return f"<{tag}{attr}>{escape(text)}</{tag}>"


@dataclass(frozen=True)
class Table:
    """A table of the report: a title, column names and rows of cells.

    Cells may be numbers (shown to 4 significant digits), booleans (pass/FAIL), None (a dash)
    or text; everything is HTML-escaped.

    Parameters
    ----------
    title : str
        The table's caption.
    columns : tuple of str
        The column names.
    rows : tuple of tuples
        The rows, each with one cell per column.
    note : str, optional
        A line under the table (none by default).

    Examples
    --------
    >>> from xhat.report import Table
    >>> Table("numbers", ("k", "x"), ((0, 1.5), (1, 2.25))).columns
    ('k', 'x')
    """

    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]
    note: str = ""


@dataclass(frozen=True)
class Verdict:
    """One consistency test's outcome: what was tested, the numbers, passed, what it suggests.

    Parameters
    ----------
    name : str
        What was tested (``"NIS y1"``).
    value : str
        The numbers (``"1.02 in [0.8, 1.2]"``).
    passed : bool or None
        The outcome; None when the test could not be decided.
    meaning : str, optional
        What the numbers suggest (``"R looks too large for y2"``).

    Examples
    --------
    >>> from xhat.report import Verdict
    >>> Verdict("NIS y1", "1.02 in [0.8, 1.2]", True).passed
    True
    """

    name: str
    value: str
    passed: bool | None
    meaning: str = ""


def table_html(table: Table, ident: str) -> str:
    """A ``<table>`` with a caption, a header row and the rows, inside a scrolling box.

    Examples
    --------
    >>> text = table_html(Table("rmse", ("method", "rmse"), (("kalman", 0.5),)), "t1")
    >>> "<caption>rmse</caption>" in text, '<td class="num">0.5</td>' in text
    (True, True)
    """
    head = "".join(f'<th scope="col">{escape(c)}</th>' for c in table.columns)
    body = "\n".join("<tr>" + "".join(cell(v) for v in row) + "</tr>" for row in table.rows)
    note = f'<p class="note">{escape(table.note)}</p>' if table.note else ""
    return (f'<div class="scroll" id="{ident}"><table>'
            f"<caption>{escape(table.title)}</caption>\n<thead><tr>{head}</tr></thead>\n"
            f"<tbody>\n{body}\n</tbody></table>{note}</div>")


MAX_MATRIX = 24  # rows and columns of a matrix shown; a larger one shows its leading block


def matrix_html(name: str, M: np.ndarray, rows: Sequence[str], cols: Sequence[str]) -> str:
    """A matrix as a small table whose headers are the signals' names.

    Examples
    --------
    >>> text = matrix_html("C", np.array([[0.1, 0.0]]), ["q_out"], ["x1", "x2"])
    >>> "<caption>C (1 × 2)</caption>" in text, '<th scope="row">q_out</th>' in text
    (True, True)
    """
    M = np.atleast_2d(np.asarray(M, dtype=float))
    r, c = min(M.shape[0], MAX_MATRIX), min(M.shape[1], MAX_MATRIX)
    cut = M.shape[0] > r or M.shape[1] > c
    head = '<th scope="col"></th>' + "".join(
        f'<th scope="col">{escape(cols[j]) if j < len(cols) else j + 1}</th>' for j in range(c))
    body = "\n".join(
        f'<tr><th scope="row">{escape(rows[i]) if i < len(rows) else i + 1}</th>'
        + "".join(f"<td>{escape(number(M[i, j], 6))}</td>" for j in range(c)) + "</tr>"
        for i in range(r))
    caption = f"{name} ({M.shape[0]} \u00d7 {M.shape[1]})"
    if cut:
        caption += f", first {r} \u00d7 {c} shown"
    return (f'<div class="scroll"><table class="matrix"><caption>{escape(caption)}</caption>'
            f"<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody></table></div>")


_PROLOG = re.compile(r"\A.*?(?=<svg\b)", re.S)
_COMMENT = re.compile(r"<!--.*?-->", re.S)
_METADATA = re.compile(r"<metadata\b.*?</metadata>", re.S)
_XMLNS = re.compile(r'\s+xmlns(?::[\w-]+)?\s*=\s*"[^"]*"')
_ID = re.compile(r'\bid="([^"]+)"')
_REF = re.compile(r'((?:xlink:)?href=")#([^"]+)"')
_URL = re.compile(r"url\(\s*#([^)\s]+)\s*\)")


def inline_svg(text: str, prefix: str, label: str) -> str:
    """An SVG document as an element to put inside HTML.

    The XML prolog, DOCTYPE, comments and metadata go (they carry URLs and text the page does
    not need), and so do the namespace declarations, which HTML does not use. Every id gets
    ``prefix``, and every reference to it follows: matplotlib numbers its groups ``figure_1``,
    ``axes_1``... and its glyphs by name, the same in every figure, so two pictures on one page
    would otherwise share ids and one picture's clip paths could cut another's.

    Examples
    --------
    >>> svg = ('<?xml version="1.0"?><svg xmlns="http://www.w3.org/2000/svg">'
    ...        '<path id="a"/><use xlink:href="#a"/></svg>')
    >>> inline_svg(svg, "f0-", "a picture")
    '<svg role="img" aria-label="a picture"><path id="f0-a"/><use xlink:href="#f0-a"/></svg>'
    """
    start = text.find("<svg")
    end = text.rfind("</svg>")
    if start < 0 or end < start:
        raise ShapeError(f"figure {label!r}: its SVG text has no <svg> element")
    svg = text[start:end + len("</svg>")]
    svg = _METADATA.sub("", _COMMENT.sub("", svg))
    svg = _XMLNS.sub("", svg)
    svg = _ID.sub(lambda m: f'id="{prefix}{m.group(1)}"', svg)
    svg = _REF.sub(lambda m: f'{m.group(1)}#{prefix}{m.group(2)}"', svg)
    svg = _URL.sub(lambda m: f"url(#{prefix}{m.group(1)})", svg)
    return svg.replace("<svg", f'<svg role="img" aria-label="{escape(label)}"', 1)


def script_hash() -> str:
    """The CSP source that lets exactly :data:`SCRIPT` run and nothing else.

    Examples
    --------
    >>> script_hash().startswith("'sha256-")
    True
    """
    digest = hashlib.sha256(SCRIPT.encode("utf-8")).digest()
    return "'sha256-" + base64.b64encode(digest).decode("ascii") + "'"


def page(*, title: str, header: str, nav: Sequence[tuple[str, str]], sections: Sequence[str],
         footer: str, counts: dict[str, int], generator: str) -> str:
    """The whole document. ``sections`` and ``header`` are HTML already; ``nav`` is (id, text).

    Examples
    --------
    >>> text = page(title="t", header="<h1>t</h1>", nav=[("a", "A")], sections=[],
    ...             footer="", counts={"figures": 0}, generator="xhat")
    >>> text.startswith("<!DOCTYPE html>"), '<body data-figures="0">' in text
    (True, True)
    """
    csp = ("default-src 'none'; style-src 'unsafe-inline'; img-src data:; "
           f"script-src {script_hash()}; base-uri 'none'; form-action 'none'")
    links = "".join(f'<li><a href="#{ident}">{escape(text)}</a></li>' for ident, text in nav)
    data = " ".join(f'data-{key}="{value}"' for key, value in counts.items())
    return "\n".join([
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{csp}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f'<meta name="generator" content="{escape(generator)}">',
        f"<title>{escape(title)}</title>",
        '<link rel="icon" href="data:,">',
        f"<style>\n{STYLE}</style>",
        "</head>",
        f"<body {data}>",
        f"<header>\n{header}\n<nav><ul>{links}</ul></nav>\n</header>",
        "<main>",
        *sections,
        "</main>",
        f"<footer>{footer}</footer>",
        f"<script>{SCRIPT}</script>",
        "</body>",
        "</html>",
        "",
    ])
