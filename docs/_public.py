"""The public API whose docstrings the reference shows and numpydoc validates.

Shared by ``conf.py`` (what Sphinx's numpydoc validation leaves to the test) and
``tests/test_docs.py`` (that every name is on an API page and documents every parameter).
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect

from numpydoc.docscrape import NumpyDocString

import xhat

# modules whose own functions are public under their module's name (xhat.diagnostics.nis)
MODULES = ("diagnostics", "priors", "als", "plot", "report")


def _module_names(module) -> list[str]:
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n, v in vars(module).items() if not n.startswith("_")
                 and (inspect.isfunction(v) or inspect.isclass(v))
                 and v.__module__ == module.__name__]
    return list(names)


def public_names() -> list[str]:
    """Dotted names as the reference documents them: ``xhat.X`` and ``xhat.module.X``."""
    names = [f"xhat.{n}" for n in xhat.__all__ if not inspect.ismodule(getattr(xhat, n))]
    for mod in MODULES:
        try:
            module = importlib.import_module(f"xhat.{mod}")
        except ImportError:  # a module another part of issue 12 has not landed yet
            continue
        names += [f"xhat.{mod}.{n}" for n in _module_names(module)
                  if not inspect.ismodule(getattr(module, n))]
    return names


def resolve(name: str):
    """The object a dotted public name stands for."""
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for part in parts[cut:]:
            obj = getattr(obj, part)
        return obj
    raise ImportError(name)


def members(name: str) -> list[str]:
    """The public methods and properties of a public class, as dotted names."""
    obj = resolve(name)
    if not inspect.isclass(obj):
        return []
    out = []
    for cls in reversed(obj.__mro__):
        if cls.__module__.startswith("xhat"):
            for key, value in vars(cls).items():
                if key.startswith("_"):
                    continue
                if isinstance(value, (classmethod, staticmethod, property)) or inspect.isfunction(
                        value):
                    out.append(f"{name}.{key}")
    return sorted(set(out))


def documented_by_attributes(name: str) -> bool:
    """A dataclass the library builds (a result): its fields are documented as Attributes.

    numpydoc reads a class's parameters from ``__init__``, which for a dataclass are its fields;
    such a class documents them in an Attributes section instead, which the test checks.
    """
    obj = resolve(name)
    if not (inspect.isclass(obj) and dataclasses.is_dataclass(obj)):
        return False
    doc = NumpyDocString(inspect.getdoc(obj) or "")
    return bool(doc["Attributes"]) and not doc["Parameters"]
