"""The documentation (docs/): Sphinx builds it with warnings as errors, every public name has a
reference entry documenting every parameter (numpydoc's validation), and every tutorial's code
runs as written, Python (doctest) and shell (``$ xhat ...``) alike."""

from __future__ import annotations

import doctest
import inspect
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpydoc.validate
import pytest
from numpydoc.docscrape import NumpyDocString

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
TUTORIALS = sorted((DOCS / "tutorials").glob("*.rst"))
sys.path.insert(0, str(DOCS))
from _public import documented_by_attributes, members, public_names, resolve  # noqa: E402

NAMES = public_names()
EVERY = sorted({*NAMES, *(m for name in NAMES for m in members(name))})
CHECKS = ("PR01", "PR02")  # a parameter not documented; a documented one that does not exist


@pytest.fixture(scope="module")
def html(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("docs") / "html"
    done = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html",
         str(DOCS), str(out)], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-4000:]
    return out


def test_build_has_no_warnings(html):
    assert (html / "index.html").is_file()
    for page in ("api/kalman", "api/cli", "tutorials/kalman"):
        assert (html / f"{page}.html").is_file(), page


def test_cli_page_shows_every_command(html):
    page = (html / "api" / "cli.html").read_text()
    for command in ("lab", "simulate", "estimate", "fit"):
        assert f"xhat {command}" in page and f"usage: xhat {command}" in page, command


@pytest.mark.parametrize("name", EVERY)
def test_reference_has_entry(html, name):
    """Every public name, and every public method of a public class, is on an API page."""
    pages = getattr(test_reference_has_entry, "pages", None)
    if pages is None:
        pages = "".join(p.read_text() for p in (html / "api").glob("*.html"))
        test_reference_has_entry.pages = pages
    assert f'id="{name}"' in pages, f"{name} is on no page of docs/api"


@pytest.mark.parametrize("name", [n for n in EVERY if not documented_by_attributes(n)])
def test_parameters_documented(name):
    errors = [f"{code} {message}" for code, message in numpydoc.validate.validate(name)["errors"]
              if code in CHECKS]
    assert not errors, f"{name}: {errors}"


@pytest.mark.parametrize("name", [n for n in NAMES if documented_by_attributes(n)])
def test_fields_documented(name):
    """A result dataclass documents each field as an Attribute, and no attribute it lacks."""
    cls = resolve(name)
    doc = NumpyDocString(inspect.getdoc(cls) or "")
    documented = {part.strip() for entry in doc["Attributes"] for part in entry.name.split(",")}
    fields = {f.name for f in cls.__dataclass_fields__.values() if f.init and f.repr}
    attributes = fields | {k for k in dir(cls) if not k.startswith("_")}
    assert fields <= documented, f"{name}: fields not documented: {sorted(fields - documented)}"
    assert documented <= attributes, f"{name}: no such attribute: {sorted(documented - attributes)}"


def _parameters_of(name: str) -> set[str]:
    return set(inspect.signature(resolve(name)).parameters) - {"self", "cls"}


def test_validation_sees_undocumented_parameters():
    """The checks catch a parameter missing from Parameters (the failure they exist for)."""

    def f(model, level=0.95):
        """Do something.

        Parameters
        ----------
        model : LinearModel
            The model.
        """

    sys.modules[__name__].undocumented = f
    codes = [code for code, _ in numpydoc.validate.validate(f"{__name__}.undocumented")["errors"]]
    assert "PR01" in codes


CONSOLE = re.compile(r"^\.\. code-block:: console\n\n((?:   .*\n|\n)+)", re.M)


def _segments(text: str) -> list[tuple[str, str, int]]:
    """The page in order: ("python", text, line) between console blocks, and ("shell",
    command, line) for each ``$ xhat ...`` line of a console block."""
    out, at = [], 0
    for block in CONSOLE.finditer(text):
        out.append(("python", text[at:block.start()], text.count("\n", 0, at)))
        line = text.count("\n", 0, block.start(1))
        for i, row in enumerate(block.group(1).splitlines()):
            if row.strip().startswith("$ xhat "):
                out.append(("shell", row.strip()[2:], line + i))
        at = block.end()
    out.append(("python", text[at:], text.count("\n", 0, at)))
    return out


@pytest.mark.parametrize("page", TUTORIALS, ids=lambda p: p.stem)
def test_tutorial_runs(page, tmp_path, monkeypatch, capsys):
    """The page's examples and commands, in the page's order, in a fresh folder: Python as
    doctests (their output checked), each ``$ xhat ...`` line by the command line's ``main``."""
    from xhat.cli import main

    monkeypatch.chdir(tmp_path)
    parser = doctest.DocTestParser()
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    names: dict = {"__name__": page.stem}
    ran = 0
    for kind, text, line in _segments(page.read_text()):
        if kind == "shell":
            assert main(shlex.split(text)[1:]) == 0, f"{page.name}:{line + 1}: {text}"
            ran += 1
            continue
        test = parser.get_doctest(text, names, page.stem, str(page), line)
        result = runner.run(test, clear_globs=False)
        names = test.globs  # a DocTest runs in a copy: the next segment goes on from it
        ran += result.attempted
        if result.failed:
            pytest.fail(f"{page.name}: examples failed:\n{capsys.readouterr().out}")
    assert ran > 0, f"{page.name} runs no code"


def test_every_tutorial_is_listed():
    index = (DOCS / "index.rst").read_text()
    for page in TUTORIALS:
        assert f"tutorials/{page.stem}\n" in index, page.name
