"""The README's Python examples run as written."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks
    namespace: dict = {}
    for block in blocks:  # later blocks build on the names of earlier ones
        exec(compile(block, str(README), "exec"), namespace)
    assert namespace["design"].L.shape == (1, 1)
    # the three users: one estimator whichever words ask for it, and on the sample grid
    ns = namespace
    assert ns["kest"].form == "filtered" and ns["out"].shape == (100, 2)
    np.testing.assert_allclose(ns["resp"].outputs.T, ns["kest"].simulate(
        ns["data"].u, ns["data"].y, 10.0), rtol=1e-12, atol=1e-12)
    assert len(ns["grid"]) == 100 and ns["grid"]["flow"].isna().sum() == 2
