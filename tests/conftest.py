"""Shared fixtures: the lab's reference numbers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "reference"


@pytest.fixture(scope="session")
def lab_reference() -> dict:
    path = SHARED / "lab_tank.json"
    if not path.is_file():
        pytest.skip(f"reference file {path} not present")
    return json.loads(path.read_text())
