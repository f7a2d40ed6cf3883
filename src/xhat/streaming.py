"""The Kalman filter one sample at a time, for data that arrive as a stream."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _display
from ._validate import (
    all_finite,
    as_covariance,
    as_input_policy,
    as_real_array,
    as_state,
    check_model,
    describe,
    refuse_huge,
)
from .exceptions import DataError, NumericalError, ShapeError
from .kalman import covariance_sequence
from .model import LinearModel, _frozen

__all__ = ["KalmanFilter"]


@dataclass(frozen=True, eq=False)
class _Step:
    """What one update produced (read-only arrays)."""

    filtered_mean: np.ndarray
    filtered_covariance: np.ndarray
    predicted_mean: np.ndarray
    predicted_covariance: np.ndarray
    gain: np.ndarray
    innovation: np.ndarray
    innovation_covariance: np.ndarray
    nis: float


@dataclass(frozen=True, eq=False)
class _StepView:
    """Step k of a time-varying model as the covariance recursion reads a model: each matrix
    (1, ., .), a view of the model's own numbers (no copy, no second validation), so that the
    one-step recursion runs the very kernel ``kalman_filter`` runs for every step."""

    A: np.ndarray
    C: np.ndarray
    Qx: np.ndarray
    Ry: np.ndarray
    Sxy: np.ndarray
    n: int
    p: int


def _at_step(X: np.ndarray, k: int) -> np.ndarray:
    """Matrix X at step k as (1, ., .): its slice k when per step, else itself (zero stride)."""
    return X[k:k + 1] if X.ndim == 3 else X[None]


class KalmanFilter:
    """The time-varying Kalman filter of :func:`xhat.kalman_filter`, one sample at a time.

    A class because its state is the point: each :meth:`update` takes the measurement (and
    input) of sample k and moves the prediction from ``x(k|k-1)`` to ``x(k+1|k)``, with the
    same equations as :func:`xhat.kalman_filter` (Joseph form, NaN for a missing component,
    D and S honored), so that a stream fed sample by sample gives the batch filter's estimates
    to round-off. It is the form for real-time use, and for users of pykalman's
    ``filter_update`` or filterpy's predict/update. Each step runs the batch filter's own
    compiled covariance recursion for one sample (with its checks for a variance lost to
    round-off and for overflow) and a few small numpy operations for the means: microseconds a
    step; for a whole record at once use :func:`xhat.kalman_filter`.

    A time-varying model (``model.time_varying``) is run as :func:`xhat.kalman_filter` runs
    it: update number k (counted from 0) uses the model's step k, ``A[k]``, ``B[k]``,
    ``C[k]``, ``D[k]`` and the noise covariances of step k, so that the stream gives the
    batch filter's estimates of the same record; an update past the model's ``steps`` is a
    :class:`~xhat.ShapeError` that leaves the filter as it was.

    After each update the attributes below describe that step; they are read-only arrays
    (a new update replaces them, never writes into them). Before the first update the
    filtered and innovation attributes are None and the prediction is the prior.

    Parameters
    ----------
    model : LinearModel
    x0 : (n,) array_like
        Prior mean of ``x[0]``.
    P0 : (n, n) array_like
        Prior covariance of ``x[0]``, positive semi-definite.
    inputs : {"complete", "hold"}
        What a missing (NaN) component of ``u_k`` means: an error ("complete"), or the last
        value given for it, held as a zero-order hold would ("hold").

    Attributes
    ----------
    predicted_mean : (n,) array
        ``x(k+1|k)`` after the update of sample k (``x0`` before any).
    predicted_covariance : (n, n) array
        ``P(k+1|k)`` (``P0`` before any).
    filtered_mean : (n,) array or None
        ``x(k|k)``.
    filtered_covariance : (n, n) array or None
        ``P(k|k)``.
    gain : (n, p) array or None
        Predictor gain ``L[k]``; columns of missing components are zero.
    innovation : (p,) array or None
        ``y[k] - C x(k|k-1) - D u[k]``; NaN where ``y[k]`` is missing.
    innovation_covariance : (p, p) array or None
        ``C P(k|k-1) C' + R``.
    nis : float
        Normalized innovation squared of the observed components, ``e_o' Re_o^-1 e_o``; NaN
        before the first update and for a sample with nothing observed.
    count : int
        Number of updates so far.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> kf = xhat.KalmanFilter(xhat.tank(), x0=10.0, P0=0.2)
    >>> for y_k in [2.0, np.nan, 2.1]:
    ...     x_next = kf.update(y_k, 1.0)
    >>> kf.count, x_next.shape
    (3, (1,))
    >>> r = xhat.kalman_filter(xhat.tank(), [2.0, np.nan, 2.1], np.ones(3), x0=10.0, P0=0.2)
    >>> bool(np.allclose(x_next, r.predicted_means[-1], rtol=1e-12))
    True

    A time-varying model, here a sensor whose gain drifts over three samples:

    >>> tv = xhat.tank().replace(C=[[[0.1]], [[0.12]], [[0.14]]])
    >>> kf = xhat.KalmanFilter(tv, x0=10.0, P0=0.2)
    >>> for y_k in [2.0, np.nan, 2.1]:
    ...     x_next = kf.update(y_k, 1.0)
    >>> r = xhat.kalman_filter(tv, [2.0, np.nan, 2.1], np.ones(3), x0=10.0, P0=0.2)
    >>> bool(np.allclose(x_next, r.predicted_means[-1], rtol=1e-12)), kf.steps_left
    (True, 0)
    """

    def __init__(self, model: LinearModel, *, x0: Any = None, P0: Any,
                 inputs: str = "complete") -> None:
        check_model(model)
        self._model = model
        self._hold = as_input_policy(inputs) == "hold"
        self._u: np.ndarray | None = None  # the last input given, for inputs="hold"
        from .priors import resolve_prior

        x0, P0, diffuse = resolve_prior(model, x0, P0)
        if diffuse is not None:
            raise ShapeError("P0: a diffuse prior is not available for the streaming filter "
                             "yet; run xhat.kalman_filter(..., P0='diffuse') over the first "
                             "samples and start KalmanFilter from its last prediction")
        self._x = _frozen(as_state(x0, "x0", model.n))
        self._P = _frozen(as_covariance(P0, "P0", model.n))
        self._step: _Step | None = None
        self._count = 0

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    @property
    def model(self) -> LinearModel:
        """The model the filter runs."""
        return self._model

    @property
    def count(self) -> int:
        """Number of updates so far."""
        return self._count

    @property
    def steps_left(self) -> int | None:
        """Updates a time-varying model has steps for (``steps - count``); None when the
        model is time-invariant (no end).

        Examples
        --------
        >>> import xhat
        >>> xhat.KalmanFilter(xhat.tank(), x0=10.0, P0=0.2).steps_left is None
        True
        """
        steps = self._model.steps
        return None if steps is None else steps - self._count

    @property
    def predicted_mean(self) -> np.ndarray:
        """``x(k+1|k)``, (n,) (the prior mean before any update)."""
        return self._x

    @property
    def predicted_covariance(self) -> np.ndarray:
        """``P(k+1|k)``, (n, n) (the prior covariance before any update)."""
        return self._P

    @property
    def filtered_mean(self) -> np.ndarray | None:
        """``x(k|k)``, (n,); None before the first update."""
        return None if self._step is None else self._step.filtered_mean

    @property
    def filtered_covariance(self) -> np.ndarray | None:
        """``P(k|k)``, (n, n); None before the first update."""
        return None if self._step is None else self._step.filtered_covariance

    @property
    def gain(self) -> np.ndarray | None:
        """Predictor gain ``L[k]``, (n, p), zero columns for missing components."""
        return None if self._step is None else self._step.gain

    @property
    def innovation(self) -> np.ndarray | None:
        """``y[k] - C x(k|k-1) - D u[k]``, (p,), NaN where ``y[k]`` is missing."""
        return None if self._step is None else self._step.innovation

    @property
    def innovation_covariance(self) -> np.ndarray | None:
        """``C P(k|k-1) C' + R``, (p, p)."""
        return None if self._step is None else self._step.innovation_covariance

    @property
    def nis(self) -> float:
        """Normalized innovation squared of the observed components (NaN if none)."""
        return np.nan if self._step is None else self._step.nis

    def update(self, y_k: Any, u_k: Any = None) -> np.ndarray:
        """Take sample k and return the prediction ``x(k+1|k)``.

        Parameters
        ----------
        y_k : (p,) array_like
            The measurement of sample k (a number for a one-output model); NaN marks a missing
            component, which is skipped.
        u_k : (m,) array_like, optional
            The input of sample k; required when the model's B or D is nonzero.

        Returns
        -------
        (n,) array
            ``x(k+1|k)``, a copy (the attributes hold the rest of the step).

        Raises
        ------
        ShapeError, DataError
            For a measurement or input of the wrong shape, or not finite (NaN in ``y_k``
            excepted); a ShapeError too for an update past the steps of a time-varying model.
            The filter is left as it was.
        NumericalError
            When the step breaks down (innovation covariance not positive definite, a
            variance lost to round-off, an overflow). The filter is left as it was;
            :func:`xhat.kalman_filter` with ``method="square_root"`` is the robust route.

        Examples
        --------
        >>> import xhat
        >>> kf = xhat.KalmanFilter(xhat.tank(), x0=10.0, P0=0.2)
        >>> round(float(kf.update(2.0, 1.0)[0]), 6), round(kf.nis, 6)
        (11.129045, 9.803922)
        """
        model = self._model
        if model.steps is not None and self._count >= model.steps:
            raise ShapeError(f"y_k: sample {self._count} is past the end of the time-varying "
                             f"model, which has {model.steps} steps (samples 0 to "
                             f"{model.steps - 1}); the filter is left at its last update")
        y = _measurement(y_k, model.p)
        held = (self._u if self._u is not None else np.full(model.m, np.nan)) if self._hold \
            else None
        u = _input(u_k, model.m, model.inputs_required, held)
        step, x_next, P_next = _step(model, self._x, self._P, y, u, self._count)
        # everything computed and checked: only now does the filter change
        self._step, self._x, self._P = step, x_next, P_next
        self._u = u
        self._count += 1
        return x_next.copy()


def _measurement(value: Any, p: int) -> np.ndarray:
    if value is None:
        raise ShapeError(f"y_k: expected a measurement of shape ({p},), got None; use NaN for "
                         "a missing component")
    arr = as_real_array(value, "y_k", allow_nan=True, allow_inf=True)
    arr = _vector(arr, "y_k", p)
    if not all_finite(arr):
        inf = np.flatnonzero(np.isinf(arr))
        if inf.size:
            raise DataError(f"y_k: infinite value in component {int(inf[0])}; use NaN for a "
                            "missing measurement")
    refuse_huge(arr, "y_k")
    return arr


def _input(value: Any, m: int, required: bool, held: np.ndarray | None = None
           ) -> np.ndarray:
    """``u_k`` checked; with ``held`` (the last input, inputs="hold") a NaN takes its value."""
    if value is None:
        if required:
            raise ShapeError(f"u_k: expected an input of shape ({m},) since the model's B or D "
                             "is nonzero, got None")
        return np.zeros(m)
    if held is None:
        arr = _vector(as_real_array(value, "u_k"), "u_k", m)
    else:
        arr = _vector(as_real_array(value, "u_k", allow_nan=True), "u_k", m)
        arr = np.where(np.isnan(arr), held, arr)
        if np.isnan(arr).any():
            j = int(np.flatnonzero(np.isnan(arr))[0])
            raise DataError(f"u_k: missing input (component {j}) at the first update with "
                            "inputs='hold': there is no earlier value to hold")
    refuse_huge(arr, "u_k")
    return arr


def _vector(arr: np.ndarray, name: str, size: int) -> np.ndarray:
    if arr.ndim == 0:
        arr = arr.reshape(1)
    elif arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.shape != (size,):
        raise ShapeError(f"Incompatible dimensions of {name}: expected ({size},) for one "
                         f"sample but found {arr.shape} ({describe(arr)}); feed one sample "
                         "per update, or use xhat.kalman_filter for a record")
    return arr


def _step(model: LinearModel, x: np.ndarray, P: np.ndarray, y: np.ndarray, u: np.ndarray,
          k: int) -> tuple[_Step, np.ndarray, np.ndarray]:
    """One step of ``kalman_filter``: its own compiled covariance recursion run for one sample
    (Joseph forms, and the same checks for a variance lost to round-off or an overflow), then
    the means. A time-varying model's step k is read as ``xhat.varying`` reads it."""
    obs = ~np.isnan(y)
    if model.time_varying:
        view = _StepView(*(_at_step(X, k) for X in (model.A, model.C, model.Qx, model.Ry,
                                                      model.Sxy)), model.n, model.p)
        cov = covariance_sequence(view, P, obs[None], 1, first=k)  # type: ignore[arg-type]
        A, B, C, D = (_at_step(X, k)[0] for X in (model.A, model.B, model.C, model.D))
    else:
        cov = covariance_sequence(model, P, obs[None], 1, first=k)
        A, B, C, D = model.A, model.B, model.C, model.D
    innovation = y - C @ x - D @ u
    e = np.where(obs, innovation, 0.0)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported below
        x_filtered = x + cov.M[0] @ e
        x_next = A @ x + B @ u + cov.G[0] @ e
        nis = float(e @ cov.W[0] @ e) if obs.any() else np.nan
    for what, value in (("state estimate", x_next), ("filtered state estimate", x_filtered)):
        if not all_finite(value):
            raise NumericalError(f"the {what} overflowed at sample {k}: the measurements, "
                                 "inputs or state are too large for floating point with this "
                                 "model (rescale the units), or an unstable mode the "
                                 "measurements do not see grows without bound")
    step = _Step(
        filtered_mean=_frozen(x_filtered), filtered_covariance=_frozen(cov.Pf[0].copy()),
        predicted_mean=_frozen(x_next), predicted_covariance=_frozen(cov.Pp[1].copy()),
        gain=_frozen(cov.G[0].copy()), innovation=_frozen(innovation),
        innovation_covariance=_frozen(cov.Re[0].copy()), nis=nis)
    return step, step.predicted_mean, step.predicted_covariance
