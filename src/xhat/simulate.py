"""Reproducible noisy data from a model (lab section 2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _display, _kernels, _memory, varying
from ._validate import as_inputs, as_positive_int, as_state, check_model, contiguous
from .exceptions import ShapeError
from .kalman import check_finite, psd_factor
from .model import LinearModel

__all__ = ["Trajectory", "simulate"]


@dataclass(frozen=True, eq=False, repr=False)
class Trajectory:
    """A simulated record.

    Attributes
    ----------
    x : (N+1, n) array
        True states ``x[0..N]``.
    y : (N, p) array
        Measurements.
    u : (N, m) array
        Inputs.
    w : (N, n) array
        Process noise drawn, as it enters the state (``G w`` for a model with noise inputs).
    v : (N, p) array
        Measurement noise drawn, as it enters the output (``H w + v``).
    """

    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    w: np.ndarray
    v: np.ndarray

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)


def simulate(
    model: LinearModel, u: Any, x0: Any, *, seed: int | np.random.Generator | None = None
) -> Trajectory:
    """Simulate ``N`` steps of the model with Gaussian noise.

    ``[w; v]`` is drawn jointly from ``N(0, [[Q, S], [S', R]])`` with numpy's ``Generator``, so
    the same seed gives the same record on every machine.

    Parameters
    ----------
    model : LinearModel
    u : (N, m) array_like, or int
        Inputs; for a model without inputs, the number of steps N.
    x0 : (n,) array_like
        Initial state ``x[0]`` (deterministic).
    seed : int or numpy.random.Generator, optional

    Returns
    -------
    Trajectory

    Examples
    --------
    >>> import numpy as np, xhat
    >>> data = xhat.simulate(xhat.tank(), np.ones(100), 10.0, seed=5)
    >>> data.x.shape, data.y.shape
    ((101, 1), (100, 1))
    """
    check_model(model)
    n, m, p = model.n, model.m, model.p
    if isinstance(u, int | np.integer) and not isinstance(u, bool):
        if m:
            raise ShapeError(f"u: expected inputs of shape (N, {m}), got the integer {u}")
        N = as_positive_int(u, "u")
        _memory.require(8 * (N + 1) * (2 * n + 2 * p), "u",  # exact integers: N may be huge
                        f"a simulation of {_memory.format_count(N)} samples",
                        "simulate fewer samples")
        u = np.zeros((N, 0))
    if u is None:
        raise ShapeError(f"u: expected inputs of shape (N, {m}) (or N for a model without "
                         "inputs), got None")
    u = contiguous(as_inputs(u, m, None, required=True), "u")  # counts the samples
    N = u.shape[-2]
    if u.ndim != 2:
        raise ShapeError(f"Incompatible dimensions of u: expected ({N}, {m}) but found {u.shape}")
    x0 = as_state(x0, "x0", n)
    if not (seed is None or isinstance(seed, np.random.Generator)
            or (isinstance(seed, int | np.integer) and not isinstance(seed, bool) and seed >= 0)):
        raise ShapeError(f"seed: expected a non-negative integer, a numpy Generator or None, "
                         f"got {seed!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if model.time_varying:  # step k's noise and matrices (xhat.varying)
        return varying.simulate(model, u, x0, rng)
    # eigh rather than Cholesky: Q may be singular (noise-free states); in the joint
    # covariance's own units, so that rescaled models draw exactly rescaled noise.
    if model.has_noise_inputs:
        # drawn in the noise's own space and put through G and H, so that the state noise lies
        # in the range of G to round-off (a factor of the singular G Q G' would leave it 1e-8)
        q = model.q
        factor = psd_factor(np.block([[model.Q, model.S], [model.S.T, model.R]]))
        noise = rng.standard_normal((N, q + p)) @ factor.T
        w = np.ascontiguousarray(noise[:, :q] @ model.G.T)
        v = np.ascontiguousarray(noise[:, q:] + noise[:, :q] @ model.H.T)
    else:
        factor = psd_factor(np.block([[model.Qx, model.Sxy], [model.Sxy.T, model.Ry]]))
        noise = rng.standard_normal((N, n + p)) @ factor.T
        w = np.ascontiguousarray(noise[:, :n])
        v = np.ascontiguousarray(noise[:, n:])
    # x[k+1] = A x + [B I] [u; w],  y = C x + [D 0 I] [u; w; v]
    Bw = np.hstack([model.B, np.eye(n), np.zeros((n, p))])
    Dw = np.hstack([model.D, np.zeros((p, n)), np.eye(p)])
    x = np.empty((N + 1, n))
    y = np.empty((N, p))
    _kernels.lti_simulate(model.A, Bw, model.C, Dw, np.hstack([u, w, v]), x0, x, y)
    check_finite(x, "the simulated state", "the inputs or x0 are too large for floating point "
                 "with this model, or the model is unstable over this many samples")
    check_finite(y, "the simulated output", "the inputs or states are too large for floating "
                 "point with this model")
    return Trajectory(x, y, u, w, v)
