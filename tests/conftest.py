"""Shared fixtures: the lab's reference numbers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hypothesis import settings

# CI replays the same examples every run (a red CI blocks a landing on a draw of luck);
# local runs keep exploring new ones.
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

DATA = Path(__file__).resolve().parent / "data"  # copied from shared/reference (data/README.md)


@pytest.fixture(scope="session")
def lab_reference() -> dict:
    return json.loads((DATA / "lab_tank.json").read_text())
