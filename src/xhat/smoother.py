"""The Rauch-Tung-Striebel smoother: the estimate of every state from the whole record."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _kernels
from .exceptions import NumericalError
from .kalman import KalmanResult, confidence_bounds, kalman_filter
from .model import LinearModel

__all__ = ["SmootherResult", "rts_smoother"]


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """Smoothed estimates ``x(k|N-1)`` for ``k = 0..N`` (the last is the filter's prediction).

    Attributes
    ----------
    means : (N+1, n) array
    covariances : (N+1, n, n) array
    filter : KalmanResult
        The forward pass the smoother ran on.
    """

    means: np.ndarray
    covariances: np.ndarray
    filter: KalmanResult

    def interval(self, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        """Two-sided bounds ``means -+ z sqrt(diag(covariances))``, each (N+1, n).

        Examples
        --------
        >>> import numpy as np, xhat
        >>> s = xhat.rts_smoother(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> [a.shape for a in s.interval(0.95)]
        [(6, 1), (6, 1)]
        """
        return confidence_bounds(self.means, self.covariances, level)


def rts_smoother(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any, P0: Any
) -> SmootherResult:
    """Smooth a record with the Rauch-Tung-Striebel recursion.

    Control inputs, the feed-through D and the noise cross-covariance S are all honored (the
    smoother of filterpy drops ``B u``), and NaN in ``y`` is a missing measurement.

    Parameters
    ----------
    model : LinearModel
    y : (..., N, p) array_like
        Leading dimensions are independent series.
    u : (N, m) or (..., N, m) array_like, optional
    x0 : (n,) or (..., n) array_like
        Prior mean of ``x[0]``.
    P0 : (n, n) array_like
        Prior covariance of ``x[0]``.

    Returns
    -------
    SmootherResult

    Examples
    --------
    >>> import numpy as np, xhat
    >>> m = xhat.tank()
    >>> data = xhat.simulate(m, np.ones(50), 10.0, seed=1)
    >>> s = xhat.rts_smoother(m, data.y, data.u, x0=10.0, P0=0.2)
    >>> s.means.shape, bool(s.covariances[10, 0, 0] < 0.4602)
    ((51, 1), True)
    """
    filt = kalman_filter(model, y, u, x0=x0, P0=P0)
    batch = filt.filtered_means.shape[:-2]
    N, n = filt.filtered_means.shape[-2:]
    flat = int(np.prod(batch, dtype=int))
    xs = np.empty((flat, N + 1, n))
    Ps = np.empty((flat, N + 1, n, n))

    def series(arr: np.ndarray) -> np.ndarray:
        return arr.reshape(flat, *arr.shape[len(batch):])

    # One backward pass per series (the forward pass above ran them all in one call).
    innov, xp, xf = (series(a) for a in (filt.innovations, filt.predicted_means,
                                         filt.filtered_means))
    Pp, Pf = series(filt.predicted_covariances), series(filt.filtered_covariances)
    for i in range(flat):
        yv = np.where(np.isnan(innov[i]), np.nan, 0.0)  # only the missing mask is needed
        failed = _kernels.rts_backward(model.A, model.C, model.R, model.S, yv, xp[i],
                                       np.ascontiguousarray(Pp[i]), xf[i],
                                       np.ascontiguousarray(Pf[i]), xs[i], Ps[i])
        if failed >= 0:
            raise NumericalError(
                f"predicted covariance P({failed}|{failed - 1}) is singular, so the smoother "
                "gain is undefined; give Q positive definite or P0 positive definite"
            )
    return SmootherResult(xs.reshape(*batch, N + 1, n), Ps.reshape(*batch, N + 1, n, n), filt)
