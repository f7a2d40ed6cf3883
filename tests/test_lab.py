"""The lab's arguments are checked before anything runs, each error naming its argument."""

import pytest

import xhat
from xhat.lab import run_lab


@pytest.mark.parametrize(
    ("kwargs", "where"),
    [
        ({"samples": 1}, "samples: expected an integer >= 2, got 1"),
        ({"samples": 0}, "samples: expected an integer >= 2, got 0"),
        ({"samples": 2.5}, "samples: expected an integer >= 2, got float 2.5"),
        ({"seed": -1}, "seed: expected an integer >= 0, got -1"),
        ({"level": 1.0}, r"level: expected a number in \(0, 1\), got 1.0"),
        ({"level": "high"}, r"level: expected a number in \(0, 1\), got str 'high'"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, where):
    with pytest.raises(xhat.ShapeError, match=f"^{where}"):
        run_lab(**kwargs)
