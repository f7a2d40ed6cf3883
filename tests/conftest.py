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

SHARED = Path(__file__).resolve().parents[2] / "shared" / "reference"


@pytest.fixture(scope="session")
def lab_reference() -> dict:
    path = SHARED / "lab_tank.json"
    if not path.is_file():
        pytest.skip(f"reference file {path} not present")
    return json.loads(path.read_text())
