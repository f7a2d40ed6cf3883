"""The package's public names: loaded on first use, and never shadowed by the submodules of the
same name (``xhat.simulate``, ``xhat.kalman``)."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import xhat


def test_every_public_name_resolves_to_what_it_names():
    for name in xhat.__all__:
        obj = getattr(xhat, name)
        if name == "diagnostics":
            assert obj is importlib.import_module("xhat.diagnostics")
        else:
            assert getattr(obj, "__name__", name) == name
    assert set(xhat.__all__) <= set(dir(xhat))
    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        _ = xhat.nonexistent


def test_submodules_of_the_same_name_do_not_shadow_the_functions():
    code = ("import xhat, xhat.lab, xhat.simulate, xhat.kalman, xhat.steady\n"
            "assert callable(xhat.simulate) and xhat.simulate.__module__ == 'xhat.simulate'\n"
            "assert xhat.kalman.__module__ == 'xhat.steady'\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout == "ok\n", out.stderr


def test_import_is_cheap_until_used():
    code = "import sys, xhat\nprint('numba' in sys.modules, 'scipy' in sys.modules)\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout == "False False\n", out.stderr
