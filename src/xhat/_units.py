"""Exact changes of units: scale factors that are powers of two.

Multiplying by a power of two changes only a floating-point number's exponent, so a problem
rescaled by such factors is the same problem to the last bit, and its answer moves back exactly.
The balancing of the Riccati equation and the scaling of every QP use these factors.
"""

from __future__ import annotations

import numpy as np

__all__ = ["power_of_two"]


def power_of_two(x: np.ndarray) -> np.ndarray:
    """The power of two nearest (in the logarithm) to each positive, finite entry; 1 elsewhere.

    Examples
    --------
    >>> import numpy as np
    >>> power_of_two(np.array([3.0, 0.1, 0.0, np.inf])).tolist()
    [4.0, 0.125, 1.0, 1.0]
    """
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x) & (x > 0)
    out = np.ones_like(x)
    out[ok] = np.ldexp(1.0, np.round(np.log2(x[ok])).astype(np.int64))
    return out
