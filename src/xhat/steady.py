"""The steady-state Kalman filter (lab section 5) and the estimator as a system (section 6)."""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from . import _display, _filter_kernels
from ._validate import (
    all_finite,
    as_batch,
    as_batch_record,
    as_batch_state,
    as_estimate_kind,
    as_matrix,
    as_positive_int,
    as_real_array,
    as_square,
    check_model,
    held_inputs,
)
from .exceptions import DataError, NotDetectableError, ShapeError
from .frames import take_data, with_labels
from .kalman import KalmanResult, _assemble, _Covariances, _means, check_finite
from .model import LinearModel
from .riccati import UNIT_CIRCLE_TOL, check_detectable, solve_filter_riccati
from .varying import refuse_time_varying

__all__ = ["Estimator", "SteadyState", "kalman", "steady_state", "steady_state_filter"]


@dataclass(frozen=True, eq=False, repr=False)
class SteadyState:
    """The stationary Kalman filter of a time-invariant model.

    Attributes
    ----------
    P : (n, n) array
        A priori error covariance, the stabilizing solution of the filter DARE.
    L : (n, p) array
        Predictor gain ``(A P C' + S)(C P C' + R)^-1``; the estimator matrix is ``A - L C``.
    M : (n, p) array
        Filter (measurement update) gain ``P C' (C P C' + R)^-1``.
    Z : (n, n) array
        A posteriori error covariance ``P - M C P``.
    poles : (n,) complex array
        Eigenvalues of ``A - L C``, all strictly inside the unit circle.
    """

    P: np.ndarray
    L: np.ndarray
    M: np.ndarray
    Z: np.ndarray
    poles: np.ndarray

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)


def steady_state(model: LinearModel) -> SteadyState:
    """Solve the filter's discrete algebraic Riccati equation (lab section 5).

    ``P = A P A' + Q - (A P C' + S)(C P C' + R)^-1 (A P C' + S)'``, by
    ``scipy.linalg.solve_discrete_are`` on the dual (control) problem. The model is checked
    first (detectable, no undriven unit-circle mode) and the answer afterwards: scipy can return
    a non-stabilizing solution without complaint, xhat cannot.

    Parameters
    ----------
    model : LinearModel

    Returns
    -------
    SteadyState

    Raises
    ------
    NotDetectableError
        When no stabilizing solution exists.

    Examples
    --------
    >>> import xhat
    >>> ss = xhat.steady_state(xhat.tank())
    >>> round(float(ss.L[0, 0]), 4), round(float(ss.P[0, 0]), 4)
    (0.3981, 0.4602)
    """
    check_model(model)
    refuse_time_varying(model, "the steady state (the DARE)")
    cached = _SOLVED.get(model)
    if cached is not None:
        return cached
    check_detectable(model)
    A, C, R, S = model.A, model.C, model.Ry, model.Sxy
    P = solve_filter_riccati(A, C, model.Qx, R, S)
    Re = C @ P @ C.T + R
    L = np.linalg.solve(Re.T, (A @ P @ C.T + S).T).T
    M = np.linalg.solve(Re.T, (P @ C.T).T).T
    Z = P - M @ C @ P
    Z = 0.5 * (Z + Z.T)
    poles = np.linalg.eigvals(A - L @ C)
    if np.any(np.abs(poles) >= 1.0 - UNIT_CIRCLE_TOL):
        raise NotDetectableError(
            f"model: the Riccati solution is not stabilizing (|eig(A - L C)| up to "
            f"{np.max(np.abs(poles)):.6g}); the model has no stationary filter"
        )
    for arr in (P, L, M, Z, poles):
        arr.setflags(write=False)
    _SOLVED[model] = solved = SteadyState(P, L, M, Z, poles)
    return solved


# Models are immutable and so is their steady state: solved once per model (the estimator
# system, the steady filter and the MHE's steady arrival cost of one model share it).
_SOLVED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False, repr=False)
class Estimator:
    """The steady-state estimator as a state-space system, as MATLAB's ``kalman`` returns it.

    Input ``[u; y]``, state ``xe``; outputs ``[y_est; x_est]`` (p + n rows). The state is
    always ``x(k|k-1)``. For ``form="predicted"`` (MATLAB's "delayed") the outputs at sample k
    are ``y(k|k-1)`` and ``x(k|k-1)``; for ``"filtered"`` (MATLAB's "current") they are
    ``y(k|k)`` and ``x(k|k)``. Row k of :meth:`simulate`'s output is sample k (0-based: MATLAB's
    ``lsim`` row k+1): started at ``x0 = x(0|-1)``, its state columns are ``x(k|k-1)``, the
    ``predicted_means[k]`` of :func:`kalman_filter` started at ``P0 = P``.

    :func:`kalman` builds one; one built directly is validated like a model (shapes consistent
    with ``n_inputs``, finite entries, ``form`` one of the two) and keeps read-only copies.

    Attributes
    ----------
    A, B, C, D : arrays
        ``(n, n)``, ``(n, m + p)``, ``(p + n, n)``, ``(p + n, m + p)``.
    L, P : arrays
        Steady-state predictor gain and a priori covariance.
    M, Z : arrays
        Filter gain and a posteriori covariance (used by the "filtered" form).
    form : {"predicted", "filtered"}
        The library's word, also when the estimator was asked for by MATLAB's "delayed" or
        "current".
    n_inputs : int
        m, the number of model inputs at the front of ``[u; y]``.
    inputs_required : bool
        Whether ``simulate`` needs ``u`` (the model's B or D is nonzero).
    T : float or None
        The model's sample time, which ``to_control`` and ``to_scipy`` use by default.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    L: np.ndarray
    P: np.ndarray
    M: np.ndarray
    Z: np.ndarray
    form: str
    n_inputs: int
    inputs_required: bool
    T: float | None = None

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def __post_init__(self) -> None:
        A = as_square(self.A, "A")
        n = A.shape[0]
        m = as_positive_int(self.n_inputs, "n_inputs", minimum=0)
        B = as_matrix(self.B, "B", (n, None))
        p = B.shape[1] - m
        if p < 1:
            raise ShapeError(f"n_inputs: expected fewer than the {B.shape[1]} columns of B (the "
                             f"input [u; y] holds m inputs and at least one output), got {m}")
        arrays = dict(A=A, B=B, C=as_matrix(self.C, "C", (p + n, n)),
                      D=as_matrix(self.D, "D", (p + n, m + p)),
                      L=as_matrix(self.L, "L", (n, p)), P=as_matrix(self.P, "P", (n, n)),
                      M=as_matrix(self.M, "M", (n, p)), Z=as_matrix(self.Z, "Z", (n, n)))
        form = as_estimate_kind(self.form, "form")
        if not isinstance(self.inputs_required, bool | np.bool_):
            raise ShapeError(f"inputs_required: expected a bool, got "
                             f"{type(self.inputs_required).__name__}")
        for key, value in arrays.items():
            value = np.ascontiguousarray(value)
            value.setflags(write=False)
            object.__setattr__(self, key, value)
        object.__setattr__(self, "form", form)
        object.__setattr__(self, "n_inputs", m)
        object.__setattr__(self, "inputs_required", bool(self.inputs_required))
        if self.T is not None:
            T = as_real_array(self.T, "T")
            if T.ndim != 0 or not np.isfinite(T) or not T > 0:
                raise ShapeError(f"T: expected a positive sample time or None, got {self.T!r}")
            object.__setattr__(self, "T", float(T))

    def simulate(self, u: Any, y: Any, x0: Any) -> np.ndarray:
        """Run the estimator on a record, like MATLAB's ``lsim(KEST, [u y], x1)``.

        Parameters
        ----------
        u : (N, m) array_like
            Inputs (may be an ``(N, 0)`` array or None for a model without inputs).
        y : (N, p) array_like
        x0 : (n,) array_like
            Initial estimator state.

        Returns
        -------
        (N, p + n) array
            The estimator's outputs ``[y_est, x_est]`` per sample.

        Examples
        --------
        >>> import numpy as np, xhat
        >>> est = xhat.kalman(xhat.tank())
        >>> est.simulate(np.ones(3), np.full(3, 2.0), 10.0).shape
        (3, 2)
        """
        n = self.A.shape[0]
        m = self.n_inputs
        p = self.D.shape[1] - m
        y3, u3, batch = as_batch_record(y, u, p, m, required=self.inputs_required)
        _refuse_missing(y3)
        x03 = as_batch_state(x0, "x0", n, batch)
        out = np.empty((*y3.shape[:2], self.C.shape[0]))
        B, D = np.ascontiguousarray(self.B), np.ascontiguousarray(self.D)
        kernel = (_filter_kernels.estimator_pass_scalar if n == 1 and p == 1 and m <= 1
                  else _filter_kernels.estimator_pass)
        kernel(
            self.A, np.ascontiguousarray(B[:, :m]), np.ascontiguousarray(B[:, m:]), self.C,
            np.ascontiguousarray(D[:, :m]), np.ascontiguousarray(D[:, m:]), u3, y3, x03, out)
        check_finite(out, "the estimator's output", "the inputs, measurements or x0 are too "
                     "large for floating point with this system, or it is unstable", axis=-2)
        return out.reshape(*batch, *out.shape[1:])

    def to_control(self, T: Any = None) -> Any:
        """The estimator as a python-control ``StateSpace`` (``dt=T``; the model's sample time
        when omitted, or True when it has none).

        Inputs ``u[i]``, ``y[j]``; outputs ``y_est[j]``, ``x_est[i]``; see
        :func:`xhat.interop.estimator_to_control`.

        Parameters
        ----------
        T : float, optional
            Sample time of the system; the model's own by default, True when it has none.

        Returns
        -------
        control.StateSpace
            ``(A, B, C, D)`` of the estimator, with named signals.

        Examples
        --------
        >>> import xhat
        >>> xhat.kalman(xhat.tank(T=0.5)).to_control().dt
        0.5
        """
        from .interop import estimator_to_control

        return estimator_to_control(self, self.T if T is None else T)

    def to_scipy(self, T: Any = None) -> Any:
        """The estimator as a discrete ``scipy.signal.StateSpace`` (``dt=T``; the model's
        sample time when omitted, or True when it has none).

        Parameters
        ----------
        T : float, optional
            Sample time of the system; the model's own by default, True when it has none.

        Returns
        -------
        scipy.signal.StateSpace
            ``(A, B, C, D)`` of the estimator, discrete.

        Examples
        --------
        >>> import xhat
        >>> xhat.kalman(xhat.tank()).to_scipy().dt
        1.0
        """
        from .interop import estimator_to_scipy

        return estimator_to_scipy(self, self.T if T is None else T)


def _refuse_missing(y: np.ndarray) -> None:
    if not all_finite(y):
        k = int(np.argwhere(np.isnan(y))[0, -2])
        raise DataError(f"y: missing measurement (NaN) at sample {k}; the steady-state "
                        "estimator has a fixed gain, use kalman_filter for records with gaps")


def kalman(model: LinearModel, form: str = "predicted") -> Estimator:
    """The steady-state estimator in MATLAB's ``kalman(sys, Q, R, N, form)`` convention.

    ``xe[k+1] = (A - L C) xe[k] + [B - L D, L] [u; y]``. The "predicted" form outputs
    ``[C; I] xe + [[D, 0]; [0, 0]] [u; y]``, that is ``y(k|k-1)`` and ``x(k|k-1)``; the
    "filtered" form outputs ``y(k|k)`` and ``x(k|k)`` with ``x(k|k) = xe + M (y - C xe - D u)``.

    Parameters
    ----------
    model : LinearModel
    form : {"predicted", "filtered", "delayed", "current"}
        The library's words, as in :meth:`KalmanResult.interval`: "predicted" for ``x(k|k-1)``,
        "filtered" for ``x(k|k)``. MATLAB's "delayed" and "current" are aliases of them (the
        estimator is the same, and its ``form`` holds the library's word).

    Returns
    -------
    Estimator

    Examples
    --------
    >>> import xhat
    >>> est = xhat.kalman(xhat.tank())
    >>> round(float(est.A[0, 0]), 3), [round(float(b), 4) for b in est.B[0]]
    (0.865, [1.9033, 0.3981])
    """
    form = as_estimate_kind(form, "form")
    ss = steady_state(model)
    return estimator_from_gain(model, ss.L, ss.P, form)


def estimator_from_gain(model: LinearModel, L: np.ndarray, P: np.ndarray,
                        form: str = "predicted") -> Estimator:
    """The estimator system of a given predictor gain L and its a priori covariance P.

    ``kalman`` calls this with the Riccati solution; a gain designed otherwise (by LMIs, say)
    gets the same system. M and Z follow from P as for the Kalman filter.
    """
    form = as_estimate_kind(form, "form")
    A, B, C, D = model.A, model.B, model.C, model.D
    n, m, p = model.n, model.m, model.p
    Re = C @ P @ C.T + model.Ry
    M = np.linalg.solve(Re.T, (P @ C.T).T).T
    Z = P - M @ C @ P
    Z = 0.5 * (Z + Z.T)
    Ae = A - L @ C
    Be = np.hstack([B - L @ D, L])
    if form == "predicted":
        Ce = np.vstack([C, np.eye(n)])
        De = np.vstack([np.hstack([D, np.zeros((p, p))]), np.zeros((n, m + p))])
    else:
        ImMC = np.eye(n) - M @ C
        Ce = np.vstack([C @ ImMC, ImMC])
        De = np.vstack([
            np.hstack([D - C @ M @ D, C @ M]),
            np.hstack([-M @ D, M]),
        ])
    for arr in (Ae, Be, Ce, De, M, Z):
        arr.setflags(write=False)
    return Estimator(Ae, Be, Ce, De, L, P, M, Z, form, m, model.inputs_required, model.T)


def steady_state_filter(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any, inputs: str = "complete",
    series: str | None = None,
) -> KalmanResult:
    """The Kalman filter with the constant steady-state gain (lab section 5).

    Same recursion as :func:`kalman_filter` with ``L[k] = L_ss`` and ``P[k] = P_ss``, so the
    bounds are constant, ``xhat[k] -+ z sqrt(P_ss)``. The covariance fields of the result are
    read-only broadcast views of ``P_ss`` and ``Z_ss``, so a long record costs no covariance
    memory.

    Parameters
    ----------
    model : LinearModel
    y : (N, p) array_like
    u : (N, m) array_like, optional
    x0 : (n,) array_like
        Initial estimate.
    inputs : {"complete", "hold"}
        Missing inputs: an error, or the last value held; as in :func:`xhat.kalman_filter`.
    series : {"rows", "columns"}, optional
        The axis of a pandas ``y`` that holds the series; as in :func:`xhat.kalman_filter`.

    Returns
    -------
    KalmanResult

    Examples
    --------
    >>> import numpy as np, xhat
    >>> r = xhat.steady_state_filter(xhat.tank(), np.full(4, 2.0), np.ones(4), x0=10.0)
    >>> round(float(r.gains[0, 0, 0]), 4)
    0.3981
    """
    from . import _dask  # imports no Dask: a Dask array does (see _dask.is_dask)
    if _dask.is_dask(y, u, x0):
        return _dask.run(steady_state_filter, model, y, u, x0=x0, inputs=inputs,
                         series=series)
    y, u, labels = take_data(model, y, u, series)
    u = held_inputs(u, inputs, model.m)
    return with_labels(_steady_filter(model, y, u, x0), labels)


def _steady_filter(model: LinearModel, y: Any, u: Any, x0: Any) -> KalmanResult:
    ss = steady_state(model)
    y3, u3, batch = as_batch(model, y, u)
    _refuse_missing(y3)
    x03 = as_batch_state(x0, "x0", model.n, batch)
    Re = model.C @ ss.P @ model.C.T + model.Ry
    chol = np.linalg.cholesky(Re)
    W = scipy.linalg.cho_solve((chol, True), np.eye(model.p))
    one = np.ones((1, 1, 1))
    cov = _Covariances(K=1, Pp=ss.P * np.ones((2, 1, 1)), Pf=ss.Z * one, G=ss.L * one,
                       M=ss.M * one, Re=Re * one, W=W * one,
                       logdet=np.array([2.0 * np.sum(np.log(np.diag(chol)))]))
    return _assemble(_means(model, cov, y3, u3, x03, "all"), cov, batch, y3.shape[1], "all",
                     views=True)
