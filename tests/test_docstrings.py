"""Every public function documents itself with a runnable example, and the example runs."""

import doctest
import importlib
import inspect
import pkgutil

import pytest

import xhat

MODULES = [importlib.import_module(f"xhat.{m.name}") for m in pkgutil.iter_modules(xhat.__path__)]


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0


@pytest.mark.parametrize("name", xhat.__all__)
def test_public_functions_have_examples(name):
    obj = getattr(xhat, name)
    if inspect.isfunction(obj):
        doc = inspect.getdoc(obj) or ""
        assert "Examples" in doc and ">>>" in doc, name
        params = [p for p in inspect.signature(obj).parameters if p not in ("self",)]
        for p in params:
            assert p in doc, f"{name}: argument {p} is not documented"
