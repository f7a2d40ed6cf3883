"""Sphinx configuration of xhat's documentation: the API reference from the docstrings
(numpydoc) and a tutorial per lab section. ``make docs`` builds it; tests/test_docs.py builds it
with warnings as errors and runs the tutorials."""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
from pathlib import Path

from docutils import nodes
from docutils.parsers.rst import Directive

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "src"))  # the source tree, installed or not

from _public import documented_by_attributes, public_names  # noqa: E402

import xhat  # noqa: E402

project = "xhat"
author = "the xhat developers"
copyright = "the xhat developers"
release = version = xhat.__version__

extensions = ["sphinx.ext.autodoc", "numpydoc"]
exclude_patterns = ["_build"]
html_theme = "alabaster"
html_static_path: list[str] = []
templates_path: list[str] = []

autodoc_typehints = "none"  # the numpydoc sections say the types, with shapes
autodoc_member_order = "bysource"
numpydoc_show_class_members = False  # each page lists the members it means with :members:
numpydoc_xref_param_type = False
# Every public parameter documented (PR01), none documented that does not exist (PR02).
numpydoc_validation_checks = {"PR01", "PR02"}
# A result dataclass documents its fields as Attributes, not as constructor parameters; the
# test checks those Attributes against the fields instead (tests/test_docs.py).
numpydoc_validation_exclude = {
    "^" + re.escape(name) + "$" for name in public_names() if documented_by_attributes(name)
}


class CommandHelp(Directive):
    """``.. xhat-help::``: the ``--help`` of ``xhat`` and of each sub-command, as printed."""

    has_content = False

    @staticmethod
    def _help(argv: list[str]) -> str:
        from xhat.cli import main

        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            main([*argv, "--help"])
        return out.getvalue().rstrip()

    def run(self) -> list[nodes.Node]:
        os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal; the page is fixed
        top = self._help([])
        found = re.search(r"\{([a-z,-]+)\}", top)
        commands = found.group(1).split(",") if found else []
        out: list[nodes.Node] = [self._block(top)]
        for command in commands:
            out += [nodes.rubric(text=f"xhat {command}"), self._block(self._help([command]))]
        return out

    @staticmethod
    def _block(text: str) -> nodes.literal_block:
        block = nodes.literal_block(text, text)
        block["language"] = "text"  # printed as it is, not highlighted as Python
        return block


def setup(app):
    app.add_directive("xhat-help", CommandHelp)
    return {"parallel_read_safe": True}
