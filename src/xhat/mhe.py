"""Moving horizon estimation (lab section 8): a window QP built once and solved at every sample.

At time t the estimator solves the full-information problem over the last ``horizon`` samples,
with an arrival cost ``|x_w[0] - xbar|^2_{P_arr^-1}`` standing for everything before the window;
the window's last state is the estimate of ``x[t+1]``. ``xbar`` is the estimator's own earlier
prediction of the window's first state. The arrival weight ``P_arr`` is

* ``"kalman"``: the Kalman predictor covariance ``P(s|s-1)`` of the window's first state, run
  alongside. Unconstrained, the estimator then *is* the Kalman filter (exactly, not in a limit);
* ``"steady"``: the Riccati solution ``P_ss``, a fixed weight;
* ``"fixed"``: ``P0`` throughout, as the lab does.

A singular arrival covariance (P0 = 0 for a known initial state, ``P_ss`` of a model with a
part of the state that no noise reaches, a Kalman covariance made singular by a singular A with
noise through G) is no error: the window's first state then stays in ``xbar`` plus the
covariance's range (equalities on it, like the noise's below) and is weighed there by a
generalized inverse (:func:`xhat.batch.prior_weight`). Whether it is singular is decided once
for ``"fixed"`` and ``"steady"``, and for ``"kalman"`` per window by a test as cheap as the
inverse it needs anyway, on the correlation matrix (free of units).

The window cost weighs each step's joint noise ``z_k = [w_k; v_k]`` by the inverse of its
covariance ``[[Qx, Sxy], [Sxy', Ry]]``. When that covariance is singular (noise entering through
G with q < n, the usual case, python-control's ``dlqe`` default) the window optimizes over its
first state and the noise in its own space: the equalities ``E z_k = 0`` of
:func:`xhat.batch.noise_weight` join every window (equality rows of the QP; without
constraints the exact equality-constrained least-squares solution, still a fixed linear map of
the window's data), with the generalized inverse as the weight. Everything below holds for it.

Built once, solved many times: once the window is full, gap-free and its arrival weight has
stopped changing, the unconstrained estimate is a precomputed linear map of ``(xbar, y_w, u_w)``
(one compiled call a step), and with constraints the QP's matrices are fixed and only its linear
term and bounds change. Its Hessian's inverse is then precomputed too, and a compiled
primal-dual active-set iteration on the few rows that bind, warm-started from the previous
window's active set, solves it in the same call (:mod:`xhat._mhe_kernels`: O(r a) a step for r
rows, a of them active, the KKT conditions verified on the problem's own scale); a window it
does not verify goes to the dual active-set solver DAQP. Every other window (while the window
grows from the first sample, holds a missing measurement, or the arrival weight still moves) is
assembled and solved afresh in its block-tridiagonal form, in O(L n^3) for L samples (with
singular noise, its banded KKT system by a sparse LU, also linear in L).

Memory is linear in the horizon: the buffers grow with the samples actually received, the
unconstrained map comes from block-tridiagonal solves (one ``n x L (p + m)`` matrix is kept), and
only the full window's map is kept. A horizon whose buffers could not fit in this machine's memory
is refused when the estimator is built, with the size it would need. Constrained windows are
solved densely by DAQP while small (up to ``_DENSE_VARS`` variables); larger ones as sparse QPs.
The full window's constrained map is held densely up to ``_MAP_VARS`` variables.

Every window QP is solved in scaled variables (the Hessian unit-diagonal, every constraint row of
unit norm), so that the solvers' tolerances mean the same in any units. A QP that DAQP does not
solve goes to OSQP (polished to its exact active-set solution) and then Clarabel before anything
is reported: an infeasible window raises :class:`~xhat.InfeasibleError`, and only a feasible one
that every solver fails on a :class:`~xhat.SolverError`. A failed update changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from . import _filter_kernels, _kernels, _memory, _mhe_kernels, _window_qp
from ._units import power_of_two
from ._validate import (
    LARGEST,
    as_batch,
    as_choice,
    as_covariance,
    as_input_policy,
    as_positive_int,
    as_real_array,
    as_state,
    check_model,
    describe,
    held_inputs,
)
from .batch import (
    InformationForm,
    _weights,
    block_tridiagonal_matrix,
    information_form,
    noise_equalities,
    prior_equalities,
    prior_weight,
)
from .constraints import Constraints
from .exceptions import DataError, NumericalError, ShapeError
from .frames import take_data
from .model import LinearModel
from .varying import refuse_time_varying

__all__ = ["MHEResult", "MovingHorizonEstimator"]

# Dense window QPs (DAQP, a precomputed map) up to this many variables and bytes; past that an
# active-set step costs more than a sparse solve of the whole window (OSQP, polished)
_DENSE_VARS = 200
# The full window's precomputed map and active-set data, up to this many variables: its
# update costs O(Kn (n + q) + r a) (a active rows), far below a sparse solve of the window
_MAP_VARS = 640
# Full windows by the compiled active-set solve (False: by DAQP, as every other window; tests)
_ACTIVE_SET = True
_DENSE_CAP = 64 * 2**20
_EMPTY3 = np.empty((0, 0, 0))


def _stream_bytes(n: int, p: int, m: int, horizon: int, rows: int) -> int:
    """Bytes a stream with this horizon keeps once its window is full (exact integers).

    Per sample: the doubled sample ring, the predictions, the arrival covariances and their
    ids, one window's block normal equations and its map; with ``rows`` constraint rows per
    sample, their sparse form, its scaled copy and the QP solver's factorization.
    """
    q = p + m
    per = 8 * (2 * q + n + n * n + 1 + 4 * n * n + 3 * n + n * q)
    if rows:
        per += 8 * (rows * (3 * n + 4) + 6 * n * n + 4 * n)
    return per * (horizon + 1)


def _dense_bytes(Kn: int, r: int, q: int, n: int) -> int:
    """Bytes of a dense window QP with ``Kn`` variables and ``r`` rows and its precomputed
    map: the Hessian, its scaled copy and inverse, the rows three times, the map ``G``,
    ``[Rx, Rd]``, the active-set solve's ``S = A M A'`` and ``T``."""
    return 8 * (3 * Kn * Kn + 3 * r * Kn + (3 * Kn + 2 * r) * (n + q) + 2 * r * q
                + r * r + r * n)


@dataclass(frozen=True, eq=False)
class MHEResult:
    """Moving-horizon estimates of a record.

    Row k is sample k, counted from 0 (MATLAB's row k+1): ``means[k]`` estimates ``x[k]`` from
    ``y[0] .. y[k-1]`` (through the last window), so it is a prediction like the Kalman filter's
    ``predicted_means[k] = x(k|k-1)``, which it equals unconstrained with ``arrival="kalman"``.

    Attributes
    ----------
    means : (N+1, n) array
        ``means[0]`` is the prior mean, ``means[k+1]`` the estimate of ``x[k+1]`` after
        sample k (a prediction, like the lab's ``x(k+1|k)``).
    active : (N,) bool array
        Whether a constraint was active in the window QP at that step.
    """

    means: np.ndarray
    active: np.ndarray
    labels: Any = field(default=None, repr=False)  # how the data were labelled (to_pandas)

    def to_pandas(self, *, which: str | None = None, index: Any = None,
                  names: list[str] | tuple[str, ...] | None = None,
                  level: float | None = None) -> Any:
        """The estimates as a pandas DataFrame indexed like the data: see
        :func:`xhat.to_pandas` (N+1 rows, no bounds).

        Examples
        --------
        >>> import numpy as np, xhat
        >>> mhe = xhat.MovingHorizonEstimator(xhat.tank(), horizon=3, x0=10.0, P0=0.2)
        >>> mhe.run(np.full(5, 2.0), np.ones(5)).to_pandas().shape
        (6, 1)
        """
        from .frames import to_pandas

        return to_pandas(self, which=which, index=index, names=names, level=level)


@dataclass(frozen=True, eq=False)
class _LinearMap:
    """The unconstrained full window: its last state is ``Kx xbar + Kd vec(window data)``."""

    Kx: np.ndarray  # (n, n)
    Kd: np.ndarray  # (n, L (p + m)), data ordered [y_0, u_0, y_1, u_1, ...]


@dataclass(frozen=True, eq=False)
class _QPMap:
    """The constrained full window: ``[X; f; lo; hi] = g0 + G [xbar; vec(window data)]``.

    X is the unconstrained minimizer (unscaled), ``f``, ``lo`` and ``hi`` the QP's linear term
    and bounds in the scaled problem ``qp``.
    """

    qp: _window_qp.ScaledQP
    G: np.ndarray
    g0: np.ndarray
    active: _window_qp.ActiveSet  # the compiled active-set solve's data


class _Cache:
    """What the full window reuses, shared by the series of one :meth:`~MovingHorizonEstimator.run`:
    its map for one arrival weight (only the newest is kept) and its constraint rows."""

    __slots__ = ("bounds", "key", "map")

    def __init__(self) -> None:
        self.key: Any = None
        self.map: _LinearMap | _QPMap | None = None
        self.bounds: tuple | None = None


class MovingHorizonEstimator:
    """A streaming moving horizon estimator: feed one sample at a time with :meth:`update`.

    Parameters
    ----------
    model : LinearModel
        The window cost weighs the joint noise by ``[[Qx, Sxy], [Sxy', Ry]]^-1``; a singular
        one (noise through G, q < n) confines each step's noise to its own space, as
        :func:`~xhat.batch_estimate` does (see the module documentation).
    horizon : int
        Window length ``Nw >= 1``; before ``Nw`` samples have arrived the window grows from
        the first sample. Memory grows with the samples received, up to a size linear in
        ``Nw``; :meth:`run` treats a horizon longer than the record as the whole record.
    x0 : (n,) array_like
        Prior mean of ``x[0]``.
    P0 : (n, n) array_like
        Prior covariance of ``x[0]``, positive semi-definite (a singular one: see the
        module documentation).
    arrival : {"kalman", "steady", "fixed"}
        Arrival-cost weight, see the module documentation.
    constraints : Constraints, optional
        Bounds on states and noises and ``G x <= h``, enforced in every window.
    inputs : {"complete", "hold"}
        What a missing (NaN) input means, in :meth:`update` and :meth:`run`: an error
        ("complete"), or the last value given for it, held as a zero-order hold would ("hold").

    Raises
    ------
    ShapeError
        A wrong argument: ``horizon`` not an integer >= 1, or so long that the estimator's
        buffers (linear in it) would not fit in this machine's memory (the message gives the
        size); ``x0``, ``P0`` or ``constraints`` of the wrong shape or type.
    DataError
        ``x0`` or ``P0`` with non-finite values or numbers too large for a float.
    NotDetectableError
        ``arrival="steady"`` for a model without a steady-state filter.

    :meth:`update` and :meth:`run` raise ``ShapeError`` and ``DataError`` for wrong or unusable
    samples, :class:`~xhat.InfeasibleError` when no window trajectory meets the constraints,
    :class:`~xhat.NumericalError` when a window's normal equations lose definiteness (an
    ill-conditioned noise or arrival covariance), and :class:`~xhat.SolverError` only when
    every QP solver fails on a feasible window. All are ``XhatError``; after any of them the
    estimator is exactly as before the call.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> m = xhat.tank()
    >>> data = xhat.simulate(m, np.ones(30), 10.0, seed=5)
    >>> mhe = xhat.MovingHorizonEstimator(m, 10, x0=10.0, P0=0.2)
    >>> est = [mhe.update(y, u) for y, u in zip(data.y, data.u)]
    >>> kf = xhat.kalman_filter(m, data.y, data.u, x0=10.0, P0=0.2)
    >>> bool(np.allclose(np.array(est), kf.predicted_means[1:], atol=1e-9))
    True
    """

    # settings shared (read-only) by the fresh estimators of :meth:`run`
    _SHARED = ("model", "arrival", "constraints", "_n", "_p", "_m", "_x0", "_P0", "_P0w",
               "_blocks", "_stack", "_P_steady_w", "_state_box", "_rows_per_sample",
               "_dense_budget", "_singular", "_hold")

    def __init__(self, model: LinearModel, horizon: int, *, x0: Any, P0: Any,
                 arrival: str = "kalman", constraints: Constraints | None = None,
                 inputs: str = "complete") -> None:
        check_model(model)
        refuse_time_varying(model, "the moving horizon estimator (for now)")
        horizon = as_positive_int(horizon, "horizon")
        self._hold = as_input_policy(inputs) == "hold"
        self.model = model
        self.arrival = as_choice(arrival, "arrival", ("kalman", "steady", "fixed"))
        if constraints is not None and not isinstance(constraints, Constraints):
            raise ShapeError(f"constraints: expected xhat.Constraints, got "
                             f"{type(constraints).__name__}")
        self.constraints = None if constraints is None or constraints.is_empty else constraints
        n, p, m = model.n, model.p, model.m
        self._n, self._p, self._m = n, p, m
        self._x0 = _no_overflow(as_state, x0, "x0", n)
        self._P0 = _no_overflow(as_covariance, P0, "P0", n)
        # (weight, equalities): a singular P0 keeps x[0] - x0 in its range (prior_weight)
        self._P0w = prior_weight(self._P0)
        self._blocks = _weights(model, np.ones(p, bool))
        # a singular joint noise covariance (noise through G, q < n): every window carries the
        # equalities E z_k = 0 that keep its noise in its own space; decided once, here, so
        # that a definite model's hot paths do no new work
        self._singular = bool(self._blocks["E"].shape[0])
        self._stack = {k: np.ascontiguousarray(v[None]) for k, v in self._blocks.items()
                       if k != "E"}
        c = self.constraints
        self._rows_per_sample = 0
        self._state_box = False
        if c is not None:
            # the constraints' own shape checks, once for all, before any sample arrives
            c.rows(model, np.zeros((1, p)), np.zeros((1, m)))
            self._state_box = c.x_min is not None or c.x_max is not None
            self._rows_per_sample = (n * self._state_box
                                     + n * (c.w_min is not None or c.w_max is not None)
                                     + p * (c.v_min is not None or c.v_max is not None)
                                     + (0 if c.G is None else c.G.shape[0]))
        _memory.require(_stream_bytes(n, p, m, horizon, self._rows_per_sample), "horizon",
                        f"a window of {_memory.format_count(horizon)} samples (the estimator's "
                        "buffers and window solves)", "use a shorter horizon")
        self._dense_budget = min(_DENSE_CAP, _memory.available_bytes() // 16)
        self._P_steady_w = None
        if self.arrival == "steady":
            from .steady import steady_state

            self._P_steady_w = prior_weight(steady_state(model).P)
        self._start(horizon, _Cache())

    def _start(self, horizon: int, cache: _Cache) -> None:
        """Empty streaming state; buffers start small and grow with the samples."""
        n, p, m = self._n, self._p, self._m
        self.horizon = horizon
        self._count = 0
        self._u_last: np.ndarray | None = None  # the last input received, for inputs="hold"
        self._last_missing = -(horizon + 1)
        cap = min(horizon + 1, 16)
        self._data = np.zeros((min(horizon, 16), p + m))
        self._pred = np.zeros((cap, n))
        self._pred[0] = self._x0
        self._P = None
        if self.arrival == "kalman":
            # P(t|t-1) for the last horizon + 1 times, each with a version id: equal ids mean
            # equal matrices, so a converged recursion is recognized without comparing them
            self._P = np.zeros((cap, n, n))
            self._P[0] = self._P0
            self._P_id = np.zeros(cap, dtype=np.int64)
            self._next_id = 1
            self._P_converged = False
            self._P_change = math.inf
            self._riccati = dict(Pp=np.empty((2, n, n)), Pf=np.empty((1, n, n)),
                                 G=np.empty((1, n, p)), M=np.empty((1, n, p)),
                                 Re=np.empty((1, p, p)), W=np.empty((1, p, p)),
                                 logdet=np.empty(1))
        self._full = np.ones(p, dtype=bool)
        self._cache = cache
        self._fast: _LinearMap | _QPMap | None = None
        self._qp_buf = None
        # the last full window's active rows (+1 upper, -1 lower): the next one's first guess
        self._side = self._side_next = self._v = None
        self._y_buf = np.empty(p)
        self._u_buf = np.empty(m)
        self._u_zero = np.zeros(m)
        self.last_active = False

    def _fresh(self, horizon: int, cache: _Cache) -> MovingHorizonEstimator:
        """A new stream with these settings (nothing validated or computed again)."""
        other = object.__new__(MovingHorizonEstimator)
        for name in self._SHARED:
            setattr(other, name, getattr(self, name))
        other._start(horizon, cache)
        return other

    # ----------------------------------------------------------------- streaming interface
    def update(self, y_k: Any, u_k: Any = None) -> np.ndarray:
        """Receive sample k (``y[k]``, ``u[k]``) and return the estimate of ``x[k+1]``.

        The update is all or nothing: if it raises, the estimator is exactly as before the
        call (the sample was not received), so a bad sample can be skipped or corrected.

        Parameters
        ----------
        y_k : (p,) array_like
            The measurement; NaN entries are missing.
        u_k : (m,) array_like, optional
            The input; required when the model's B or D is nonzero.

        Returns
        -------
        (n,) array

        Raises
        ------
        ShapeError
            ``y_k`` or ``u_k`` of the wrong size or not real numbers; ``u_k`` missing.
        DataError
            An infinite ``y_k`` (use NaN for a missing value), a non-finite ``u_k``, a number
            too large for a float.
        InfeasibleError
            No trajectory of the window meets the constraints with this sample.
        NumericalError
            The window's normal equations (or the arrival covariance's recursion) lost
            definiteness.
        SolverError
            Every QP solver failed on a feasible window.

        Examples
        --------
        >>> import xhat
        >>> mhe = xhat.MovingHorizonEstimator(xhat.tank(), 10, x0=10.0, P0=0.2)
        >>> mhe.update(2.0, 1.0).shape
        (1,)
        """
        if not self._hold or u_k is None:
            return self._receive(y_k, u_k)
        u = as_real_array(u_k, "u_k", allow_nan=True).reshape(-1)
        if u.shape == (self._m,) and np.isnan(u).any():
            if self._u_last is None:
                j = int(np.flatnonzero(np.isnan(u))[0])
                raise DataError(f"u_k: missing input (component {j}) at the first update with "
                                "inputs='hold': there is no earlier value to hold")
            u = np.where(np.isnan(u), self._u_last, u)
        est = self._receive(y_k, u)
        self._u_last = u.copy()  # only once the sample was received
        return est

    def _receive(self, y_k: Any, u_k: Any) -> np.ndarray:
        """:meth:`update` of a sample whose input is complete (or None)."""
        y = self._sample(y_k, self._p, "y_k", self._y_buf)
        if u_k is None:
            if self.model.inputs_required:
                raise ShapeError(f"u_k: expected an input of shape ({self._m},) since the "
                                 "model's B or D is nonzero, got None")
            u = self._u_zero
        else:
            u = self._sample(u_k, self._m, "u_k", self._u_buf)
        t = self._count  # index of this sample
        fast = self._fast
        if fast is None:
            return self._general(y, u, t, -1)
        # A full, gap-free window with a fixed arrival weight: one compiled call, constraints
        # and all (DAQP only for a window the active-set solve does not verify). The kernels
        # write the sample into ring slot t % Nw and the estimate into prediction slot t + 1;
        # both held data of time t - Nw, which no later window reads, so a failure below
        # leaves nothing that matters changed.
        Nw = self.horizon
        out = self._pred[(t + 1) % (Nw + 1)]
        xbar = self._pred[(t + 1 - Nw) % (Nw + 1)]
        if self.constraints is None:
            status = _filter_kernels.mhe_fast_step(self._data, t % Nw, Nw, y, u, fast.Kx,
                                                   fast.Kd, xbar, out)
            if status == 0 and all(map(math.isfinite, out.tolist())):
                self._count = t + 1
                return out.copy()
        else:
            status = _mhe_kernels.active_fast_step(self._data, t % Nw, Nw, y, u, xbar, self._v,
                                                   *fast.active.args, self._side,
                                                   self._side_next, out)
            if status in (0, _mhe_kernels.SOLVED, _mhe_kernels.FALLBACK):
                est, active = self._constrained_estimate(fast, t % Nw + 1, xbar, status, t,
                                                         out)
                if not all(map(math.isfinite, est.tolist())):
                    raise self._overflow(t, y, u)
                out[:] = est
                self._side, self._side_next = self._side_next, self._side
                self.last_active = active
                self._count = t + 1
                return est
        if status >= 2:
            raise self._bad_sample(status, y, u)
        if status == 0:
            raise self._overflow(t, y, u)
        return self._general(y, u, t, status)  # a missing measurement

    def run(self, y: Any, u: Any = None, *, series: str | None = None) -> MHEResult:
        """Estimate a whole record with a fresh estimator of the same settings.

        The streaming state of this estimator is left untouched. A horizon longer than the
        record is the whole record (the window never slides), and costs memory for the record
        only.

        Parameters
        ----------
        y : (..., N, p) array_like
            Leading dimensions are independent series, each estimated as its own stream.
        u : (N, m) or (..., N, m) array_like, optional
        series : {"rows", "columns"}, optional
            The axis of a pandas ``y`` that holds the series; as in :func:`xhat.kalman_filter`.

        Returns
        -------
        MHEResult

        Raises
        ------
        ShapeError, DataError, InfeasibleError, NumericalError, SolverError
            As :meth:`update`; also for a batch without any series or samples. A window that
            fails stops the run (the message names the sample).

        Examples
        --------
        >>> import numpy as np, xhat
        >>> m = xhat.tank()
        >>> data = xhat.simulate(m, np.ones(20), 10.0, seed=1)
        >>> r = xhat.MovingHorizonEstimator(m, 5, x0=10.0, P0=0.2).run(data.y, data.u)
        >>> r.means.shape
        (21, 1)
        """
        y, u, labels = take_data(self.model, y, u, series)
        if self._hold:
            u = held_inputs(u, "hold", self._m)
        try:
            y3, u3, batch = as_batch(self.model, y, u)
        except OverflowError:  # a Python int beyond float range, read by numpy
            name = "y" if isinstance(y, int) else "u"
            raise DataError(f"{name}: expected finite real values, got a number too large for "
                            f"a float ({describe(y if name == 'y' else u)})") from None
        nser, N, p = y3.shape
        if nser == 0:
            raise ShapeError(f"y: expected at least one series, got shape {(*batch, N, p)}")
        n = self._n
        # horizon N + 1: the window grows over the whole record, as it would with any longer
        horizon = min(self.horizon, N + 1)
        cache = _Cache()  # the series share the full window's map and rows
        means = np.empty((nser, N + 1, n))
        active = np.zeros((nser, N), dtype=bool)
        for i in range(nser):
            fresh = self._fresh(horizon, cache)
            ui = u3[i if len(u3) > 1 else 0]
            means[i, 0] = self._x0
            for k in range(N):
                means[i, k + 1] = fresh.update(y3[i, k], ui[k])
                active[i, k] = fresh.last_active
        return MHEResult(means.reshape(*batch, N + 1, n), active.reshape(*batch, N), labels)

    # ------------------------------------------------------------------------ internals
    @staticmethod
    def _sample(value: Any, size: int, name: str, buffer: np.ndarray) -> np.ndarray:
        """One sample as a float vector (size,); a plain number goes into ``buffer``."""
        kind = type(value)
        if size == 1 and (kind is float or kind is int):
            try:
                buffer[0] = value
            except OverflowError:
                raise DataError(f"{name}: expected a finite real number, got an integer too "
                                f"large for a float ({describe(value)})") from None
            return buffer
        if (kind is np.ndarray and value.dtype == np.float64 and value.shape == (size,)
                and value.flags.c_contiguous):
            return value
        if isinstance(value, np.ma.MaskedArray):  # masked: missing in y_k, refused in u_k
            value = as_real_array(value, name, allow_nan=name == "y_k", allow_inf=True)
        try:
            arr = np.asarray(value)
        except Exception:  # ragged lists, objects numpy cannot read as numbers
            raise ShapeError(f"{name}: expected {size} real number(s), got "
                             f"{describe(value)}") from None
        if arr.dtype.kind == "O" and all(type(v) in (int, float)
                                         for v in arr.reshape(-1).tolist()):
            # plain numbers that numpy kept as objects: integers beyond int64 (or float) range
            try:
                arr = arr.astype(float)
            except OverflowError:
                raise DataError(f"{name}: expected finite real numbers, got a number too "
                                f"large for a float ({describe(value)})") from None
        if arr.dtype.kind not in "fiu":
            raise ShapeError(f"{name}: expected real numbers, got {arr.dtype} {value!r}"[:160])
        if arr.size != size:
            raise ShapeError(f"Incompatible dimensions of {name}: expected ({size},) but found "
                             f"{np.shape(value)}")
        return np.ascontiguousarray(arr, dtype=float).reshape(size)

    @staticmethod
    def _bad_sample(status: int, y: np.ndarray, u: np.ndarray) -> DataError:
        if status == 2:
            return DataError(f"y_k: infinite value; use NaN for a missing measurement, got "
                             f"{y.tolist()}")
        if status in (5, 6):
            name, values = ("y_k", y) if status == 5 else ("u_k", u)
            return DataError(f"{name}: values {values.tolist()} are too large: their squares "
                             f"overflow float64 (magnitudes up to {LARGEST:.3g} are usable; "
                             "rescale the units)")
        return DataError(f"u_k: expected finite values, got {u.tolist()}")

    @staticmethod
    def _overflow(t: int, y: np.ndarray, u: np.ndarray) -> DataError:
        return DataError(f"y_k, u_k: the estimate after sample {t} overflowed the float range: "
                         f"the sample's values ({y.tolist()}, {u.tolist()}) are too large for "
                         "this model, or an unstable mode that the measurements do not see "
                         "grows without bound")

    def _general(self, y: np.ndarray, u: np.ndarray, t: int, status: int) -> np.ndarray:
        """Every update outside the fast path: compute into locals, then commit."""
        Nw, n = self.horizon, self._n
        if status < 0:  # not stored yet
            self._reserve(t)
            if t < Nw:  # growing: sample t in slot t (the doubled ring comes at t = Nw)
                status = _filter_kernels.mhe_store(self._data, t, 0, y, u)
            else:
                status = _filter_kernels.mhe_store(self._data, t % Nw, Nw, y, u)
            if status >= 2:
                raise self._bad_sample(status, y, u)
        missing = status == 1
        observed = ~np.isnan(y) if missing else self._full
        cov = None if self._P is None else self._covariance_step(t, observed)
        L = min(t + 1, Nw)
        s = t + 1 - L  # window's first state
        start = 0 if t < Nw else t % Nw + 1
        xbar = self._pred[s % (Nw + 1)]
        last_missing = t if missing else self._last_missing
        wm = None
        if L == Nw and t - last_missing >= Nw and self._reusable(s, cov):
            wm = self._full_map(s, t)
        if wm is None:
            est, active = self._solve_window(self._data[start:start + L], xbar, s, t,
                                             t - last_missing < Nw)
        elif self.constraints is None:
            est = np.empty(n)
            _filter_kernels.mhe_mapped(wm.Kx, wm.Kd, self._data, start, L, xbar, est)
            active = False
        else:
            self._active_buffers(wm)
            est = np.empty(n)
            status = _mhe_kernels.active_data_window(self._data, start, L, xbar, self._v,
                                                     *wm.active.args, self._side,
                                                     self._side_next, est)
            est, active = self._constrained_estimate(wm, start, xbar, status, t, est)
        if not all(map(math.isfinite, est.tolist())):
            raise self._overflow(t, y, u)
        # ---- commit
        if missing:
            self._last_missing = t
            self._fast = None  # the next Nw windows hold the gap
        if cov is not None:
            j = (t + 1) % (Nw + 1)
            self._P[j] = cov[0]
            self._P_id[j] = cov[1]
            if cov[1] == self._next_id:
                self._next_id += 1
            self._P_converged = cov[2]
            self._P_change = cov[3]
        self._pred[(t + 1) % (Nw + 1)] = est
        self._count = t + 1
        self.last_active = active
        if wm is not None and self.constraints is not None:
            self._side, self._side_next = self._side_next, self._side  # the next one's guess
        # From here on every window is full, gap-free and has this arrival weight, so the
        # whole update is one compiled call until a gap.
        if wm is not None and s > 0 and (cov is None or (
                cov[2] and bool(np.all(self._P_id == cov[1])))):
            self._fast = wm
        return est

    def _reserve(self, t: int) -> None:
        """Room for sample t and prediction t + 1 (growing by doubling, up to the horizon)."""
        Nw = self.horizon
        need = 2 * Nw if t >= Nw else t + 1
        if len(self._data) < need:
            size = need if t >= Nw else min(max(2 * len(self._data), need), Nw)
            self._data = self._grown(self._data, size)
        need = min(t + 2, Nw + 1)
        if len(self._pred) < need:
            size = min(max(2 * len(self._pred), need), Nw + 1)
            self._pred = self._grown(self._pred, size)
            if self._P is not None:
                self._P = self._grown(self._P, size)
                self._P_id = self._grown(self._P_id, size)

    def _grown(self, arr: np.ndarray, size: int) -> np.ndarray:
        try:
            new = np.zeros((size, *arr.shape[1:]), dtype=arr.dtype)
        except MemoryError:
            raise ShapeError(f"horizon: the estimator's buffers for a window of {size} samples "
                             "do not fit in the memory left; use a shorter horizon") from None
        new[:len(arr)] = arr
        return new

    def _covariance_step(self, t: int, observed: np.ndarray) -> tuple:
        """``P(t+1|t)`` from ``P(t|t-1)``, not stored: ``(P, id, converged, change)``.

        The recursion counts as converged when the filter's own test says so: each entry's
        change, in the units of its own variances (``|dP_ij| / sqrt(P_ii P_jj)``), with the
        geometric tail of the changes still to come, is a few ulps. Then ``P`` is kept as it
        is (same id) until a measurement is missing.
        """
        Nw = self.horizon
        i = t % (Nw + 1)
        P_i = self._P[i]
        if self._P_converged and observed is self._full:
            return P_i, int(self._P_id[i]), True, self._P_change
        model = self.model
        w = self._riccati
        _, failed = _filter_kernels.covariance_pass(
            model.A, model.C, model.Qx, model.Ry, model.Sxy, P_i, observed[None], 0, 1,
            w["Pp"], w["Pf"], w["G"], w["M"], w["Re"], w["W"], w["logdet"])
        if failed >= 0:
            raise NumericalError(f"innovation covariance at sample {t} is not positive "
                                 "definite")
        P_new = w["Pp"][1].copy()
        change = _kernels.relative_change(P_new, P_i)
        cycle = _kernels.relative_change(P_new, self._P[(t - 1) % (Nw + 1)]) if t > 0 \
            else math.inf
        if observed is self._full and _kernels.settled(change, self._P_change, cycle):
            return P_i, int(self._P_id[i]), True, change
        return P_new, self._next_id, False, change

    def _reusable(self, s: int, cov: tuple | None) -> bool:
        """Whether the full window starting at state s has an arrival weight worth a map:
        fixed weights, or a Kalman arrival covariance that has converged."""
        if s == 0 or cov is None:
            return s > 0 or self.arrival == "fixed"  # the prior weight: used once, unless fixed
        return cov[2] and int(self._P_id[s % (self.horizon + 1)]) == cov[1]

    def _arrival(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """The arrival weight of a window starting at state ``s`` and its equalities
        ``E (x_s - xbar) = 0`` (none unless the arrival covariance is singular: a part of the
        state known exactly, as P0 = 0, Q = 0 or a singular A with noise through G make it);
        see :func:`xhat.batch.prior_weight`, cheap for a definite covariance."""
        if s == 0 or self.arrival == "fixed":
            return self._P0w
        if self.arrival == "steady":
            return self._P_steady_w
        return prior_weight(self._P[s % (self.horizon + 1)])

    # ------------------------------------------------------------- the full window's map
    def _full_map(self, s: int, t: int) -> _LinearMap | _QPMap | None:
        """The map of the full window with the arrival weight of state s, built once (None:
        a constrained window too large to hold densely, solved sparse at each step)."""
        if self.arrival == "kalman":
            key: Any = self._P[s % (self.horizon + 1)].tobytes()
        else:
            key = self.arrival
        cache = self._cache
        if cache.key != key:
            Pinv, Ea = self._arrival(s)
            cache.map = self._linear_map(Pinv, Ea, t) if self.constraints is None \
                else self._qp_map(Pinv, Ea, t)
            cache.key = key
        return cache.map

    def _full_hessian(self, Pinv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The full gap-free window's block normal equations: diagonal and sub-diagonal."""
        n, L = self._n, self.horizon
        b = self._blocks
        Hd = np.empty((L + 1, n, n))
        Hd[:] = b["Hkk"] + b["Hnn"]
        Hd[0] = b["Hkk"] + Pinv
        Hd[-1] = b["Hnn"]
        return Hd, np.ascontiguousarray(np.broadcast_to(b["Hoff"], (L, n, n)))

    def _full_equalities(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """The full gap-free window's equalities ``E z_k = 0`` on its states, step by step:
        ``Ae X = Be d`` with ``Ae`` (L s, (L + 1) n) and, per step, ``Be`` (s, p + m) on that
        step's data ``[y_j, u_j]`` (see :func:`xhat.batch.noise_equalities`)."""
        model = self.model
        n, L = self._n, self.horizon
        E = self._blocks["E"]
        Ew, Ev = E[:, :n], E[:, n:]
        left = -(Ew @ model.A + Ev @ model.C)
        Ae = (sp.kron(sp.eye(L, L + 1), left) + sp.kron(sp.eye(L, L + 1, k=1), Ew)).tocsr()
        return Ae, np.hstack([-Ev, Ew @ model.B + Ev @ model.D])

    def _window_equalities(self, Ea: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
        """The full window's equalities: those of the noise (:meth:`_full_equalities`, if
        any), then the arrival's ``Ea x_s = Ea xbar`` (if any); and, per step, the noise
        rows' ``Be`` (s, p + m)."""
        n, L = self._n, self.horizon
        if self._singular:
            Ae, Be = self._full_equalities()
        else:
            Ae, Be = sp.csr_matrix((0, (L + 1) * n)), np.zeros((0, self._p + self._m))
        if Ea.shape[0]:
            Ae = sp.vstack([Ae, prior_equalities(Ea, np.zeros(n), L + 1)[0]], format="csr")
        return Ae, Be

    def _linear_map(self, Pinv: np.ndarray, Ea: np.ndarray, t: int) -> _LinearMap:
        """``Kx``, ``Kd`` from the last block column of ``H^-1`` (n block-tridiagonal solves):
        O(L n^3) time and O(L n (n + p + m)) memory, no dense window matrix; ``Ea``: the
        arrival's equalities (a singular arrival covariance)."""
        if self._singular or Ea.shape[0]:
            return self._linear_map_constrained(Pinv, Ea, t)
        n, L = self._n, self.horizon
        b = self._blocks
        K = L + 1
        Hd, Hs = self._full_hessian(Pinv)
        Z = np.empty((n, K, n))
        for c in range(n):
            rhs = np.zeros((K, n))
            rhs[-1, c] = 1.0
            failed = _kernels.information_solve(Hd.copy(), Hs.copy(), rhs, Z[c], _EMPTY3, False)
            if failed >= 0 or not np.all(np.isfinite(Z[c])):
                raise NumericalError(f"the MHE window Hessian at sample {t} is not positive "
                                     "definite; the model's Q (or the arrival covariance) is "
                                     "too ill-conditioned")
        # the window's last state is Z' (Rx xbar + Rd d), Rx = [Pinv; 0], and sample j's data
        # enter blocks j (step_k) and j + 1 (step_next) of Rd
        step_k = np.hstack([b["Jy_k"], b["Ju_k"]])
        step_next = np.hstack([b["Jy_next"], b["Ju_next"]])
        Kd = Z[:, :-1] @ step_k + Z[:, 1:] @ step_next
        return _LinearMap(np.ascontiguousarray(Z[:, 0] @ Pinv),
                          np.ascontiguousarray(Kd.reshape(n, -1)))

    def _linear_map_constrained(self, Pinv: np.ndarray, Ea: np.ndarray, t: int
                                ) -> _LinearMap:
        """``_linear_map`` with the window's equalities: the last state of the exact
        equality-constrained least-squares solution, ``[X; lam] = KKT^-1 [R v; Be d; Ea
        xbar]``, is read from the last block column of ``KKT^-1`` (n solves of the banded KKT
        system: still O(L) time and memory)."""
        n, L = self._n, self.horizon
        b = self._blocks
        K = L + 1
        Hd, Hs = self._full_hessian(Pinv)
        Ae, Be = self._window_equalities(Ea)
        s = Be.shape[0]
        e_last = np.zeros((Ae.shape[1] + Ae.shape[0], n))
        e_last[L * n:K * n] = np.eye(n)
        Z = _window_qp.equality_solve(block_tridiagonal_matrix(Hd, Hs), Ae, e_last, t)
        ZX = Z[:K * n].reshape(K, n, n)  # ZX[k, i, c]: state k, component i; column c
        Zl = Z[K * n:K * n + L * s].reshape(L, s, n)
        Za = Z[K * n + L * s:]  # the arrival's rows, whose right side is Ea xbar
        step_k = np.hstack([b["Jy_k"], b["Ju_k"]])
        step_next = np.hstack([b["Jy_next"], b["Ju_next"]])
        Kd = (np.einsum("kic,ij->ckj", ZX[:-1], step_k)
              + np.einsum("kic,ij->ckj", ZX[1:], step_next)
              + np.einsum("kic,ij->ckj", Zl, Be))
        return _LinearMap(np.ascontiguousarray(ZX[0].T @ Pinv + Za.T @ Ea),
                          np.ascontiguousarray(Kd.reshape(n, -1)))

    def _qp_map(self, Pinv: np.ndarray, Ea: np.ndarray, t: int) -> _QPMap | None:
        """The constrained full window's dense QP data as affine maps of ``[xbar; d]``."""
        n, p, m, L = self._n, self._p, self._m, self.horizon
        q = L * (p + m)
        K = L + 1
        Kn = K * n
        bounds = self._full_bounds()
        if bounds is None:
            return None
        A, lo0, hi0, Lo, Hi = bounds
        b = self._blocks
        Hd, Hs = self._full_hessian(Pinv)
        H = _window_qp.dense_hessian(Hd, Hs)
        R = np.zeros((Kn, n + q))  # [Rx, Rd]: H X = R [xbar; d]
        R[:n, :n] = Pinv
        step_k = np.hstack([b["Jy_k"], b["Ju_k"]])
        step_next = np.hstack([b["Jy_next"], b["Ju_next"]])
        for j in range(L):
            cols = slice(n + j * (p + m), n + (j + 1) * (p + m))
            R[j * n:(j + 1) * n, cols] = step_k
            R[(j + 1) * n:(j + 2) * n, cols] = step_next
        if not self._singular and not Ea.shape[0]:
            X = _window_qp.dense_solve(H, R, t)
            qp = _window_qp.scaled_qp(H, A, n, self._state_box, t)
            eq_rows = np.zeros((0, n + q))
            # H^-1 from the scaled Hessian (unit diagonal), scaled back by powers of two
            M = _window_qp.dense_solve(qp.H, np.eye(Kn), t) / qp.D[:, None] / qp.D[None, :]
            # each update's unconstrained minimizer by the stage structure, not by X's map
            stage = _window_qp.stage_factor(Hd, Hs, Pinv, step_k, step_next, t)
        else:
            # X: the equality-constrained minimizer; the equalities Ae X = Be [xbar; d] (the
            # noise's on d, the arrival's on xbar) go to DAQP as equality rows, their right
            # side appended to the map's bounds
            Ae, Be1 = self._window_equalities(Ea)
            Be = np.vstack([np.hstack([np.zeros((L * len(Be1), n)), np.kron(np.eye(L), Be1)]),
                            np.hstack([Ea, np.zeros((len(Ea), q))])])
            e = Be.shape[0]
            # with the identity beside the data: M, the inverse on the equalities' null space
            Z = _window_qp.equality_solve(sp.csc_matrix(H), Ae,
                                          np.vstack([np.hstack([R, np.eye(Kn)]),
                                                     np.hstack([Be, np.zeros((e, Kn))])]), t)
            X, M = Z[:Kn, :n + q], Z[:Kn, n + q:]
            M = 0.5 * (M + M.T)
            stage = None  # the equalities' minimizer by its dense map
            qp = _window_qp.scaled_qp(H, np.vstack([A, Ae.toarray()]), n, self._state_box, t,
                                      eq=e)
            eq_rows = Be * qp.scale[len(lo0):, None]
        slo, shi = qp.bounds(lo0, hi0)
        pad = np.zeros((len(lo0), n))
        r = len(lo0)
        G = np.vstack([X, -R / qp.D[:, None], np.hstack([pad, Lo * qp.scale[:r, None]]),
                       np.hstack([pad, Hi * qp.scale[:r, None]]), eq_rows])
        g0 = np.concatenate([np.zeros(2 * Kn), slo, shi, np.zeros(len(eq_rows))])
        G = np.ascontiguousarray(G)
        src = _window_qp.row_shift(self.constraints, n, self._p, L + 1, r)
        return _QPMap(qp, G, g0, _window_qp.active_set(qp, M, G, g0, n, src, stage))

    def _full_bounds(self) -> tuple[np.ndarray, ...] | None:
        """The full gap-free window's constraint rows, dense, with bounds affine in its data
        d: ``A``, ``lo0``, ``hi0``, ``Lo``, ``Hi`` with bounds ``lo0 + Lo d``, ``hi0 + Hi d``
        (absent ones +-_window_qp.BIG); None when the window is too large to hold densely."""
        cache = self._cache
        if cache.bounds is not None:
            return cache.bounds or None
        model = self.model
        n, p, m, L = self._n, self._p, self._m, self.horizon
        q = L * (p + m)
        eq = L * self._blocks["E"].shape[0]
        if not self._dense_ok((L + 1) * n, self._rows_per_sample * (L + 1) + eq, q,
                              _MAP_VARS):
            cache.bounds = ()
            return None

        def rows_for(vec: np.ndarray):
            win = vec.reshape(L, p + m)
            return self.constraints.rows(model, win[:, :p], win[:, p:])

        A, lo0, hi0 = rows_for(np.zeros(q))
        Lo = np.zeros((len(lo0), q))
        Hi = np.zeros((len(hi0), q))
        for c in range(q):  # column by column: the bounds are affine in the data
            e = np.zeros(q)
            e[c] = 1.0
            _, lo_c, hi_c = rows_for(e)
            np.subtract(lo_c, lo0, out=Lo[:, c], where=np.isfinite(lo0))
            np.subtract(hi_c, hi0, out=Hi[:, c], where=np.isfinite(hi0))
        lo0 = np.where(np.isfinite(lo0), lo0, -_window_qp.BIG)
        hi0 = np.where(np.isfinite(hi0), hi0, _window_qp.BIG)
        cache.bounds = (np.ascontiguousarray(A.toarray()), lo0, hi0, Lo, Hi)
        return cache.bounds

    def _dense_ok(self, Kn: int, r: int, q: int, most: int | None = None) -> bool:
        """Whether a window QP of Kn variables, r rows and q data is solved densely (the
        full window's map: held densely, up to ``most`` variables)."""
        most = _DENSE_VARS if most is None else most
        return Kn <= most and _dense_bytes(Kn, r, q, self._n) <= self._dense_budget

    def _active_buffers(self, wm: _QPMap) -> None:
        """The active-set solve's per-stream buffers: its sides and the window vector."""
        r = len(wm.active.slo0)
        if self._side is None or len(self._side) != r:
            self._side, self._side_next = np.zeros(r, np.int8), np.zeros(r, np.int8)
            self._v = np.empty(wm.G.shape[1])
            self._qp_buf = np.empty(wm.G.shape[0])

    def _constrained_estimate(self, wm: _QPMap, start: int, xbar: np.ndarray, status: int,
                              t: int, est: np.ndarray) -> tuple[np.ndarray, bool]:
        """The full window's estimate after the compiled active-set solve (its ``status``,
        its estimate ``est``): that one when verified, else DAQP's (and the sparse solvers')
        on the same window's QP data."""
        if status == _mhe_kernels.FEASIBLE or (status == _mhe_kernels.SOLVED and _ACTIVE_SET):
            return est.copy(), status == _mhe_kernels.SOLVED
        buf = self._qp_buf
        _filter_kernels.mhe_qp_data(wm.G, wm.g0, wm.qp.rows, self._data, start, self.horizon,
                                    xbar, buf)
        return self._map_estimate(wm, buf, True, t)

    def _map_estimate(self, wm: _QPMap, buf: np.ndarray, solve: bool, t: int
                      ) -> tuple[np.ndarray, bool]:
        """The estimate from the QP data a map put in ``buf``: the unconstrained window's last
        state when it is feasible (then it is the constrained minimizer too), else the QP's."""
        qp = wm.qp
        Kn = len(qp.D)
        if not solve:
            return buf[Kn - self._n:Kn].copy(), False
        r = len(qp.scale) - qp.eq
        lo, hi = buf[2 * Kn:2 * Kn + r], buf[2 * Kn + r:2 * Kn + 2 * r]
        if qp.eq:
            lo = np.concatenate([lo, buf[2 * Kn + 2 * r:]])
            hi = np.concatenate([hi, buf[2 * Kn + 2 * r:]])
        return _window_qp.solve_dense(qp, buf[Kn:2 * Kn], lo, hi, t, self._n)

    # --------------------------------------------------------------------- one window
    def _solve_window(self, window: np.ndarray, xbar: np.ndarray, s: int, t: int,
                      missing: bool) -> tuple[np.ndarray, bool]:
        """Assemble and solve one window (L, p + m) from scratch, in block-tridiagonal form;
        ``missing``: whether it holds a missing measurement."""
        model = self.model
        n, p = self._n, self._p
        L = len(window)
        y_w = np.ascontiguousarray(window[:, :p])
        u_w = np.ascontiguousarray(window[:, p:])
        Pinv, Ea = self._arrival(s)
        eqs = None
        if self._singular:
            form = information_form(model, y_w, u_w, xbar, Pinv)
            Hd, Hs, rhs = form.Hd, form.Hs, form.rhs
            eqs = self._equalities(form, y_w, u_w)
        elif missing:
            form = information_form(model, y_w, u_w, xbar, Pinv)
            Hd, Hs, rhs = form.Hd, form.Hs, form.rhs
        else:
            st = self._stack
            Hd, Hs, rhs = np.empty((L + 1, n, n)), np.empty((L, n, n)), np.empty((L + 1, n))
            _kernels.information_assemble(np.zeros(L, dtype=np.int64), st["Hkk"], st["Hnn"],
                                          st["Hoff"], st["Ju_next"], st["Jy_next"], st["Ju_k"],
                                          st["Jy_k"], y_w, u_w, Pinv, Pinv @ xbar, Hd, Hs, rhs)
        if Ea.shape[0]:  # a singular arrival covariance: x_s - xbar stays in its range
            rows, right = prior_equalities(Ea, xbar, L + 1)
            eqs = (rows, right) if eqs is None else (
                sp.vstack([eqs[0], rows], format="csr"), np.concatenate([eqs[1], right]))
        if eqs is None:
            X = np.empty_like(rhs)
            failed = _kernels.information_solve(Hd.copy(), Hs.copy(), rhs, X, _EMPTY3, False)
            if failed >= 0:
                raise NumericalError(f"the MHE window Hessian at sample {t} is not positive "
                                     "definite; the model's Q (or the arrival covariance) is "
                                     "too ill-conditioned")
        else:  # the exact minimizer on the equalities
            Z = _window_qp.equality_solve(block_tridiagonal_matrix(Hd, Hs), eqs[0],
                                          np.concatenate([rhs.reshape(-1), eqs[1]]), t)
            X = Z[:rhs.size].reshape(rhs.shape)
        if self.constraints is None:
            return X[-1].copy(), False
        bounds = None if missing or L < self.horizon else self._full_bounds()
        if bounds is None:
            A, lo, hi = self.constraints.rows(model, y_w, u_w)
            AX = A @ X.reshape(-1)
        else:
            A, lo0, hi0, Lo, Hi = bounds
            d = window.reshape(-1)
            lo, hi = lo0 + Lo @ d, hi0 + Hi @ d
            AX = A @ X.reshape(-1)
        if np.all(lo <= AX) and np.all(AX <= hi):
            return X[-1].copy(), False  # the unconstrained minimizer is feasible
        lo = np.where(lo > -_window_qp.BIG, lo, -_window_qp.BIG)
        hi = np.where(hi < _window_qp.BIG, hi, _window_qp.BIG)
        Kn = X.size
        eq = 0
        if eqs is not None:  # the equalities join the rows, last, with lo == hi
            eq = len(eqs[1])
            A = sp.vstack([sp.csr_matrix(A), eqs[0]], format="csr")
            lo, hi = np.concatenate([lo, eqs[1]]), np.concatenate([hi, eqs[1]])
        if self._dense_ok(Kn, len(lo), 0):
            A = A if isinstance(A, np.ndarray) else A.toarray()
            qp = _window_qp.scaled_qp(_window_qp.dense_hessian(Hd, Hs), A, n, self._state_box, t,
                                      eq=eq)
            slo, shi = qp.bounds(lo, hi)
            return _window_qp.solve_dense(qp, -rhs.reshape(-1) / qp.D, slo, shi, t, self._n)
        # too large for a dense active-set solver: the same scaled problem, sparse
        H = block_tridiagonal_matrix(Hd, Hs)
        D = _window_qp.scaling(H.diagonal(), t)
        Dinv = sp.diags(1.0 / D)
        AD = (sp.csr_matrix(A) @ Dinv).tocsr()
        scale = 1.0 / power_of_two(np.sqrt(np.asarray(AD.multiply(AD).sum(axis=1))
                                            .reshape(-1)))
        slo = np.where(lo > -_window_qp.BIG, lo * scale, -_window_qp.BIG)
        shi = np.where(hi < _window_qp.BIG, hi * scale, _window_qp.BIG)
        z = _window_qp.solve_sparse((Dinv @ H @ Dinv).tocsc(), -rhs.reshape(-1) / D,
                                    (sp.diags(scale) @ AD).tocsr(), slo, shi, t, None)
        _window_qp.within_stand_ins(z, t)
        last = z[-n:] / D[-n:]
        if self._state_box:  # the solver meets bounds to its tolerance; projecting is exact
            np.clip(last, lo[Kn - n:Kn], hi[Kn - n:Kn], out=last)
        return last, True

    def _equalities(self, form: InformationForm, y_w: np.ndarray, u_w: np.ndarray
                    ) -> tuple[sp.csr_matrix, np.ndarray] | None:
        """A window's equalities ``Ae X = be`` (every step's noise in the range of its
        covariance); None when none of its observation patterns has any."""
        if not any(_weights(self.model, obs)["E"].shape[0] for obs in form.observed):
            return None
        return noise_equalities(self.model, form, y_w, u_w)


def _no_overflow(check: Any, value: Any, name: str, n: int) -> np.ndarray:
    """``check(value, name, n)``, with a Python int beyond float range a DataError."""
    try:
        return check(value, name, n)
    except OverflowError:
        raise DataError(f"{name}: expected finite real values, got a number too large for a "
                        f"float ({describe(value)})") from None
