"""The HTML report: one self-contained page, escaped, atomic; rendered in headless Chromium."""

import dataclasses
import os
import re
import shutil
import subprocess
import sys
from datetime import UTC, datetime
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

import xhat
from xhat.exceptions import DataError, ShapeError
from xhat.lab import run_lab
from xhat.report import Table, Verdict, estimate_report, lab_report, write_report

HOSTILE = "<script>alert('x')</script> & \"q\" </table>"
WHEN = datetime(2024, 5, 6, 7, 8, 9, tzinfo=UTC)


class _Page(HTMLParser):
    """Every start tag with its attributes, and which svg elements sit directly in a figure."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.tags, self.stack, self.figure_svgs, self.scripts = [], [], [], []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.append((tag, attrs))
        parent = self.stack[-1] if self.stack else (None, {})
        if tag == "svg" and parent[0] == "figure" and "xhat-figure" in parent[1].get("class", ""):
            self.figure_svgs.append(attrs)
        if tag == "script":
            self._in_script = True
            self.scripts.append("")
        self.stack.append((tag, attrs))

    def handle_startendtag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_endtag(self, tag):
        while self.stack:
            if self.stack.pop()[0] == tag:
                break
        if tag == "script":
            self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            self.scripts[-1] += data


def parse(text):
    p = _Page()
    p.feed(text)
    return p


def figure(title=None, label="x"):
    fig = Figure(figsize=(4, 3))
    ax = fig.subplots()
    ax.plot(np.arange(5.0), np.arange(5.0) ** 2, label=label)
    ax.legend()
    if title:
        fig.suptitle(title)
    return fig


@pytest.fixture(scope="module")
def record():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(60), 10.0, seed=4)
    return model, data


@pytest.fixture(scope="module")
def lab():
    return run_lab(samples=40)


@pytest.fixture(scope="module")
def lab_page(lab, tmp_path_factory):
    """The lab's page, built once for the structure test and the render."""
    return lab_report(lab, tmp_path_factory.mktemp("lab") / "lab.html",
                      command="xhat lab --report lab.html")


@pytest.fixture(scope="module")
def two_sensor_page(tmp_path_factory):
    """A two-sensor record whose model claims y2 ("flow") ten times noisier than it is, with
    three methods and the truth: built once for the structure test and the render."""
    true = xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], [[1.0], [0.5]], [[1.0, 0.0], [0.0, 1.0]],
                            Q=0.05 * np.eye(2), R=np.diag([0.1, 0.1]),
                            output_names=["level", "flow"])
    data = xhat.simulate(true, np.ones(120), [5.0, 2.0], seed=3)
    model = xhat.LinearModel(true.A, true.B, true.C, Q=true.Q, R=np.diag([0.1, 1.0]),
                             output_names=["level", "flow"])
    prior = {"x0": [5.0, 2.0], "P0": 0.1 * np.eye(2)}
    results = {"kalman": xhat.kalman_filter(model, data.y, data.u, **prior),
               "smoother": xhat.rts_smoother(model, data.y, data.u, **prior),
               "mhe": xhat.MovingHorizonEstimator(model, 5, **prior).run(data.y, data.u)}
    return estimate_report(tmp_path_factory.mktemp("estimate") / "e.html", model=model,
                           y=data.y, u=data.u, results=results, truth=data.x,
                           command="xhat estimate --report e.html")


# -- structure, without a browser ----------------------------------------------------------------


def test_the_page_references_nothing_outside_itself(tmp_path):
    path = write_report(tmp_path / "r.html", title="t", command="xhat lab", model=xhat.tank(),
                        tables=[Table("a", ("k", "v"), ((0, 1.0),))],
                        figures={"one": figure("first"), "two": figure()},
                        verdicts=[Verdict("NIS y1", "1 in [0.8, 1.2]", True)], created=WHEN)
    text = path.read_text(encoding="utf-8")
    # matplotlib's SVG carries namespace, DTD, creator and licence URLs: none may remain
    assert not re.search(r"(?i)\b(https?|ftp|file|wss?):", text)
    assert "@import" not in text and not re.search(r"url\((?!#)", text)
    page = parse(text)
    for tag, attrs in page.tags:
        for key in ("href", "src", "xlink:href", "action", "srcset", "poster", "data"):
            value = attrs.get(key)
            assert value is None or value.startswith(("#", "data:")), (tag, key, value)
        assert not (tag == "script" and "src" in attrs)
        assert not (tag == "link" and attrs.get("rel") != "icon")
    csp = [a["content"] for t, a in page.tags if a.get("http-equiv") == "Content-Security-Policy"]
    assert csp and "default-src 'none'" in csp[0]
    assert len(page.figure_svgs) == 2
    assert text.endswith("</html>\n")


def test_ids_are_unique_and_every_reference_resolves(tmp_path):
    # matplotlib names its groups figure_1, axes_1, patch_1 ... in every figure alike
    path = write_report(tmp_path / "r.html", title="t", command="c", model=None, tables=[],
                        figures={"a": figure(), "b": figure(), "c": figure()}, verdicts=[])
    page = parse(path.read_text(encoding="utf-8"))
    ids = [a["id"] for _, a in page.tags if "id" in a]
    assert len(ids) == len(set(ids)) > 30
    refs = {a[k][1:] for _, a in page.tags for k in ("href", "xlink:href")
            if a.get(k, "").startswith("#")}
    assert refs and refs <= set(ids)


def test_everything_from_the_user_is_escaped(tmp_path, record):
    model = xhat.LinearModel(0.9, 1.0, 0.5, Q=0.1, R=0.2, state_names=[HOSTILE],
                             output_names=[HOSTILE + "y"], input_names=[HOSTILE + "u"])
    path = write_report(tmp_path / "r.html", title=HOSTILE, command=["xhat", HOSTILE],
                        model=model,
                        tables=[Table(HOSTILE, (HOSTILE,), ((HOSTILE,),), note=HOSTILE)],
                        figures={HOSTILE: figure(HOSTILE, label=HOSTILE)},
                        verdicts=[Verdict(HOSTILE, HOSTILE, False, HOSTILE)], notes=[HOSTILE])
    text = path.read_text(encoding="utf-8")
    assert "<script>alert" not in text and "</table> &" not in text
    page = parse(text)
    assert sum(t == "script" for t, _ in page.tags) == 1  # the page's own, nothing injected
    title = next(i for i, (t, _) in enumerate(page.tags) if t == "title")
    assert page.tags[title + 1][0] == "link"  # the title's text did not open any element
    assert text.count("&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;") >= 8


def test_the_command_is_shown_quoted_with_version_and_date(tmp_path):
    path = write_report(tmp_path / "r.html", title="t", model=None, tables=[], figures={},
                        command=["xhat", "estimate", "--out", "my est.csv"], verdicts=[],
                        created=WHEN)
    text = path.read_text(encoding="utf-8")
    assert "xhat estimate --out &#x27;my est.csv&#x27;" in text
    assert f"xhat {xhat.__version__}" in text and "2024-05-06T07:08:09+00:00" in text


def test_a_dataframe_and_consistency_tests_are_accepted(tmp_path, record):
    import pandas as pd

    from xhat import diagnostics

    model, data = record
    r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    frame = pd.DataFrame({"rmse <1>": [0.5, 0.25]}, index=pd.Index(["a", "b"], name="method"))
    nis = diagnostics.nis(r.innovations, r.innovation_covariances)
    path = write_report(tmp_path / "r.html", title="t", command="c", model=model,
                        tables={"frame": frame}, figures={}, verdicts={"NIS": nis})
    text = path.read_text(encoding="utf-8")
    assert "rmse &lt;1&gt;" in text and "<td>b</td>" in text and ">0.25<" in text
    assert f"{float(nis.statistic):.4g} in [" in text
    assert ('class="pass">pass' if nis.passed else 'class="fail">FAIL') in text


@pytest.mark.parametrize("kwargs, error, words", [
    ({"figures": {"a": 3}}, ShapeError, "figures['a']: expected a matplotlib Figure, got int"),
    ({"figures": [figure()]}, ShapeError, "figures: expected a mapping"),
    ({"tables": [("a", "b")]}, ShapeError, "tables[0]: expected an xhat.report.Table"),
    ({"tables": [Table("a", ("k",), 5)]}, ShapeError,
     "tables[0]: expected columns as a sequence of names and rows as a sequence of sequences"),
    ({"verdicts": [3]}, ShapeError, "verdicts[0]: expected a Verdict"),
    ({"model": "tank"}, ShapeError, "model: expected an xhat.LinearModel or None, got str"),
    ({"command": 3}, ShapeError, "command: expected a str or a sequence of str"),
    ({"title": None}, ShapeError, "title: expected a str, got NoneType"),
])
def test_bad_parts_are_refused_naming_them_and_the_old_page_stays(tmp_path, kwargs, error,
                                                                   words):
    path = tmp_path / "r.html"
    path.write_text("old", encoding="utf-8")
    parts = {"title": "t", "command": "c", "model": None, "tables": [], "figures": {},
             "verdicts": []} | kwargs
    with pytest.raises(error, match=re.escape(words)):
        write_report(path, **parts)
    assert path.read_text(encoding="utf-8") == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.html"]


def test_only_an_html_file_name_is_taken(tmp_path):
    with pytest.raises(DataError, match=r"path: expected a file name ending \.html or \.htm, got"):
        write_report(tmp_path / "r.png", title="t", command="c", model=None, tables=[],
                     figures={}, verdicts=[])
    with pytest.raises(DataError):
        write_report(tmp_path, title="t", command="c", model=None, tables=[], figures={},
                     verdicts=[])


def test_estimate_report_compares_the_methods_and_reads_each_sensor(two_sensor_page):
    path = two_sensor_page
    text = path.read_text(encoding="utf-8")
    for title in ("The record: 120 samples", "The estimates", "Width of the 95 % bounds",
                  "Largest difference between the methods"):
        assert f"<caption>{title}" in text
    assert "R looks too large for flow" in text
    assert "NIS of kalman for level" in text and "NEES of smoother against the truth" in text
    row = re.search(r"<tr><td>NIS of kalman for level</td><td>[^<]*</td><td class=\"(\w+)\"",
                    text)
    assert row.group(1) == "pass"
    assert "predicted x(k|k-1)" in text and "smoothed x(k|N-1)" in text


def test_estimate_report_shows_more_verdicts_it_is_given(tmp_path, record):
    model, data = record
    r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    path = estimate_report(tmp_path / "e.html", model=model, y=data.y, u=data.u,
                           results={"current": r}, command="c",
                           verdicts=["R <looks> too large for y2", Verdict("mine", "1", False)])
    text = path.read_text(encoding="utf-8")
    assert "<td>what the tests suggest</td><td></td><td>\u2013</td>" in text
    assert "R &lt;looks&gt; too large for y2" in text and "<td>mine</td>" in text
    assert "filtered x(k|k)" in text  # the name "current" asks for x(k|k)
    with pytest.raises(ShapeError, match="verdicts: expected a sequence, got str"):
        estimate_report(tmp_path / "e.html", model=model, y=data.y, u=data.u,
                        results={"kalman": r}, command="c", verdicts="bad")


def test_a_record_with_almost_nothing_measured_says_so_without_warnings(tmp_path):
    model = xhat.tank()
    y = np.full(30, np.nan)
    y[[0, 5]] = 2.0  # pytest turns any warning (an all-NaN mean, say) into an error
    r = xhat.kalman_filter(model, y, np.ones(30), x0=10.0, P0=0.2)
    text = estimate_report(tmp_path / "e.html", model=model, y=y, u=np.ones(30),
                           results={"kalman": r}, command="c").read_text(encoding="utf-8")
    assert '<td class="num">28</td>' in text  # the missing measurements, counted
    assert "NIS of kalman for q_out" in text


def test_a_device_is_written_through_whatever_its_name(tmp_path):
    assert write_report(os.devnull, title="t", command="c", model=None, tables=[], figures={},
                        verdicts=[]) == Path(os.devnull)


def test_estimate_report_refuses_a_result_that_does_not_fit(tmp_path, record):
    model, data = record
    with pytest.raises(ShapeError, match=re.escape(
            "results['mine']: expected an array of shape (60, 1) or (61, 1), got (7, 1)")):
        estimate_report(tmp_path / "e.html", model=model, y=data.y, u=data.u,
                        results={"mine": np.zeros((7, 1))}, command="c")
    with pytest.raises(ShapeError, match=r"results\['x'\]: expected a KalmanResult"):
        estimate_report(tmp_path / "e.html", model=model, y=data.y, u=data.u,
                        results={"x": "estimates"}, command="c")
    with pytest.raises(ShapeError, match="results: expected a non-empty mapping"):
        estimate_report(tmp_path / "e.html", model=model, y=data.y, u=data.u, results={},
                        command="c")
    assert not (tmp_path / "e.html").exists()


def test_lab_report_has_the_lab_tables_verdicts_and_pictures(tmp_path, lab, lab_page):
    text = lab_page.read_text(encoding="utf-8")
    assert "<caption>Riccati recursion" in text and "<caption>The estimators on the record" in text
    assert "<caption>Constraints: the tank draining to empty" in text
    for m in lab.methods:
        assert f"<td>{m.name}</td><td>{m.description}</td>" in text.replace("&gt;", ">")
    assert "NEES of the Kalman filter over the Monte Carlo runs" in text
    page = parse(text)
    assert len(page.figure_svgs) >= 1
    body = next(a for t, a in page.tags if t == "body")
    assert int(body["data-figures"]) == len(page.figure_svgs)
    with pytest.raises(ShapeError, match=r"report: expected an xhat\.lab\.LabReport"):
        lab_report({}, tmp_path / "x.html", command="c")


def test_lab_report_on_a_record_without_truth(tmp_path, lab):
    measured = dataclasses.replace(lab, data=dataclasses.replace(lab.data, x=None))
    text = lab_report(measured, tmp_path / "lab.html", command="xhat lab --data d.csv",
                      title="mine").read_text(encoding="utf-8")
    assert "no RMSE, coverage or NEES" in text and ">RMSE<" not in text.split("Constraints")[0]
    assert "<title>mine</title>" in text and "NIS of kalman on the record" in text


# -- rendered in headless Chromium ---------------------------------------------------------------

CONSOLE = re.compile(r":CONSOLE[:(]\d*\)?\] (.*)")
DEBIAN_CHROMIUM = Path("/usr/bin/chromium")


def _chromium() -> str:
    found = shutil.which("chromium") or (str(DEBIAN_CHROMIUM) if DEBIAN_CHROMIUM.exists()
                                         else None)
    if found is None:
        pytest.fail("chromium is not installed: the report is rendered in Debian's headless "
                    "chromium; install it with `apt-get install -y chromium` (.ci/run does)")
    return found


def _run(tmp_path: Path, page: Path, *args: str) -> subprocess.CompletedProcess:
    command = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
               "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}", *args,
               page.resolve().as_uri()]
    return subprocess.run(command, capture_output=True, text=True, timeout=180, check=False)


def render(tmp_path: Path, page: Path, *args: str) -> tuple[_Page, list[str]]:
    """The page as Chromium laid it out (its DOM after the script ran) and its console."""
    done = _run(tmp_path, page, "--enable-logging=stderr", "--v=0", "--dump-dom", *args)
    assert done.returncode == 0, done.stderr[-2000:]
    return parse(done.stdout), CONSOLE.findall(done.stderr)


def shown(tmp_path: Path, page: Path, *args: str) -> _Page:
    """Render ``page`` and check that its console is silent and every picture and table has a
    size; return the DOM."""
    dom, console = render(tmp_path, page, *args)
    assert console == []
    body = next(a for t, a in dom.tags if t == "body")
    sizes = [a.get("data-rendered") for t, a in dom.tags if t == "table"]
    sizes += [a.get("data-rendered") for a in dom.figure_svgs]
    assert len(dom.figure_svgs) == int(body["data-figures"]) > 0
    assert sum(t == "table" for t, _ in dom.tags) >= int(body["data-tables"]) > 0
    assert int(body["data-rendered"]) == len(sizes)
    for size in sizes:
        w, h = (int(v) for v in size.split("x"))
        assert w > 0 and h > 0, size
    return dom


def test_a_missing_chromium_fails_saying_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.setattr(sys.modules[__name__], "DEBIAN_CHROMIUM", tmp_path / "no-chromium")
    with pytest.raises(pytest.fail.Exception, match=r"apt-get install -y chromium"):
        _chromium()


def test_lab_report_renders_in_chromium_with_a_screenshot(tmp_path, lab_page):
    shot = tmp_path / "lab.png"  # the screenshot stays with the test's output
    shown(tmp_path, lab_page, f"--screenshot={shot}", "--window-size=1280,4000",
          "--hide-scrollbars")
    data = shot.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 10_000


def test_estimate_report_renders_in_chromium(tmp_path, two_sensor_page):
    shown(tmp_path, two_sensor_page)


def test_the_render_check_catches_errors_and_hidden_pictures(tmp_path):
    # the check above is only worth something if it fails: a script error, anything the page
    # would load from outside, and a picture laid out with no size must all reach the console
    page = write_report(tmp_path / "r.html", title="t", command="c", model=None,
                        tables=[Table("a", ("k",), ((1,),))], figures={"f": figure()},
                        verdicts=[])
    text = page.read_text(encoding="utf-8")
    broken = tmp_path / "broken.html"
    broken.write_text(text.replace(
        "</head>", "<style>figure.xhat-figure > svg { display: none; }</style>"
                   '<link rel="stylesheet" href="https://example.invalid/x.css"></head>').replace(
        "</main>", "<script>undefinedFunction();</script></main>"), encoding="utf-8")
    _, console = render(tmp_path, broken)
    joined = "\n".join(console)
    assert "xhat report: not shown: figure-f" in joined
    assert "Content Security Policy" in joined  # the injected script and stylesheet, refused
    assert len(console) >= 3
