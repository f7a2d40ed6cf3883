"""The recursive Kalman filter (lab section 4) and its confidence intervals."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import norm

from . import _kernels
from ._validate import as_choice, as_covariance, as_probability, as_state, model_and_data
from .exceptions import NumericalError
from .model import LinearModel

__all__ = ["KalmanResult", "kalman_filter"]


@dataclass(frozen=True, eq=False)
class KalmanResult:
    """What a Kalman filter run returns. Time-major; ``N`` samples, ``n`` states, ``p`` outputs.

    Attributes
    ----------
    predicted_means : (N+1, n) array
        ``x(k|k-1)``, the lab's predictor ("delayed") estimates; row 0 is the prior mean.
    predicted_covariances : (N+1, n, n) array
    filtered_means : (N, n) array
        ``x(k|k)``, the "current" estimates.
    filtered_covariances : (N, n, n) array
    gains : (N, n, p) array
        Predictor gain ``L[k]``; columns of missing measurements are zero.
    innovations : (N, p) array
        ``y[k] - C x(k|k-1) - D u[k]``; NaN where ``y`` is missing.
    innovation_covariances : (N, p, p) array
        ``C P[k] C' + R``.
    log_likelihood : float
        Log density of the observed measurements under the model.
    """

    predicted_means: np.ndarray
    predicted_covariances: np.ndarray
    filtered_means: np.ndarray
    filtered_covariances: np.ndarray
    gains: np.ndarray
    innovations: np.ndarray
    innovation_covariances: np.ndarray
    log_likelihood: float

    def interval(
        self, level: float = 0.95, which: str = "predicted"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Two-sided confidence bounds per state component, ``mean -+ z sqrt(diag(P))``.

        Parameters
        ----------
        level : float
            Coverage probability; ``z`` is the standard normal quantile of ``(1 + level) / 2``
            (1.96 for 0.95).
        which : {"predicted", "filtered"}

        Returns
        -------
        lower, upper : (N+1, n) arrays for "predicted", (N, n) for "filtered"

        Examples
        --------
        >>> import numpy as np, xhat
        >>> r = xhat.kalman_filter(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> lo, hi = r.interval(0.95)
        >>> lo.shape
        (6, 1)
        """
        return confidence_bounds(*self._moments(which), level)

    def _moments(self, which: str) -> tuple[np.ndarray, np.ndarray]:
        which = as_choice(which, "which", ("predicted", "filtered"))
        if which == "predicted":
            return self.predicted_means, self.predicted_covariances
        return self.filtered_means, self.filtered_covariances


def confidence_bounds(
    means: np.ndarray, covariances: np.ndarray, level: float
) -> tuple[np.ndarray, np.ndarray]:
    """``means -+ z sqrt(diag(covariances))`` with the normal quantile for ``level``."""
    z = float(norm.ppf(0.5 + 0.5 * as_probability(level)))
    sd = np.sqrt(np.clip(np.diagonal(covariances, axis1=-2, axis2=-1), 0.0, None))
    return means - z * sd, means + z * sd


def psd_factor(M: np.ndarray) -> np.ndarray:
    """A square ``F`` with ``F F' = M`` for a symmetric positive semi-definite M (eigh-based,
    so a singular M is fine)."""
    w, V = np.linalg.eigh(M)
    return np.ascontiguousarray(V * np.sqrt(np.clip(w, 0.0, None)))


def kalman_filter(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any, P0: Any, method: str = "standard"
) -> KalmanResult:
    """Run the time-varying Kalman filter over a record (lab section 4).

    The predictor ("delayed") recursion is

        L[k]      = (A P[k] C' + S) (C P[k] C' + R)^-1
        xhat[k+1] = A xhat[k] + B u[k] + L[k] (y[k] - C xhat[k] - D u[k])

    with the covariance updated in Joseph form, which keeps it symmetric positive semi-definite
    under round-off. NaN in ``y`` marks a missing measurement: only the observed components of
    that sample are used.

    Parameters
    ----------
    model : LinearModel
    y : (N, p) array_like
        Measurements; a 1-D array for a single-output model.
    u : (N, m) array_like, optional
        Inputs; required when the model's B or D is nonzero.
    x0 : (n,) array_like
        Prior mean of ``x[0]``.
    P0 : (n, n) array_like
        Prior covariance of ``x[0]``, positive semi-definite.
    method : {"standard", "square_root"}
        "standard" updates the covariance in Joseph form. "square_root" propagates a factor
        ``P^1/2`` by QR (the array algorithm), so the covariance is never formed by subtraction
        and stays positive semi-definite even where round-off defeats the Joseph form (huge
        prior with an almost noise-free sensor, nearly unobservable modes, Q = 0); it costs
        about twice as much.

    Returns
    -------
    KalmanResult

    Examples
    --------
    >>> import numpy as np, xhat
    >>> model = xhat.tank()
    >>> r = xhat.kalman_filter(model, np.full(100, 2.0), np.ones(100), x0=10.0, P0=0.2)
    >>> round(float(r.gains[0, 0, 0]), 4), round(float(r.predicted_covariances[1, 0, 0]), 4)
    (0.1774, 0.2605)
    """
    y, u = model_and_data(model, y, u)
    n, p = model.n, model.p
    N = y.shape[0]
    x0 = as_state(x0, "x0", n)
    P0 = as_covariance(P0, "P0", n)
    xp = np.empty((N + 1, n))
    Pp = np.empty((N + 1, n, n))
    xf = np.empty((N, n))
    Pf = np.empty((N, n, n))
    gains = np.empty((N, n, p))
    innov = np.empty((N, p))
    innov_cov = np.empty((N, p, p))
    method = as_choice(method, "method", ("standard", "square_root"))
    if method == "standard":
        loglik, failed = _kernels.kalman_step_loop(
            model.A, model.B, model.C, model.D, model.Q, model.R, model.S,
            y, u, x0, P0, xp, Pp, xf, Pf, gains, innov, innov_cov,
        )
    else:
        noise = psd_factor(np.block([[model.R, model.S.T], [model.S, model.Q]]))
        loglik, failed = _kernels.sqrt_kalman_loop(
            model.A, model.B, model.C, model.D, noise, y, u, x0, psd_factor(P0),
            xp, Pp, xf, Pf, gains, innov, innov_cov,
        )
    if failed >= 0:
        raise NumericalError(
            f"innovation covariance C P C' + R at sample {failed} is not positive definite"
        )
    return KalmanResult(xp, Pp, xf, Pf, gains, innov, innov_cov, float(loglik))
