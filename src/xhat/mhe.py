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

A time-varying model (some matrix per step, ``model.time_varying``) has sample k, counted from
the estimator's start, use its step k; the stream ends at its ``steps``. No two of its windows
share their matrices, so each is assembled from its own steps' blocks and solved afresh as above
(:mod:`xhat._mhe_varying`), never by a map, in O(L n^3); ``"kalman"`` runs the time-varying
filter's covariance step by step, and ``"steady"``, which has no meaning without a steady state,
is refused.

Memory is linear in the horizon: the buffers grow with the samples actually received, the
unconstrained map comes from block-tridiagonal solves (one ``n x L (p + m)`` matrix is kept), and
only the full window's map is kept. A horizon whose buffers could not fit in this machine's memory
is refused when the estimator is built, with the size it would need. Constrained windows are
solved densely by DAQP while small (up to ``_DENSE_VARS`` variables of :mod:`xhat._mhe_window`);
larger ones as sparse QPs. The full window's constrained map is held densely up to ``_MAP_VARS``
variables (:mod:`xhat._mhe_maps`).

Every window QP is solved in scaled variables (the Hessian unit-diagonal, every constraint row of
unit norm), so that the solvers' tolerances mean the same in any units. A QP that DAQP does not
solve goes to OSQP (polished to its exact active-set solution) and then Clarabel before anything
is reported: an infeasible window raises :class:`~xhat.InfeasibleError`, and only a feasible one
that every solver fails on a :class:`~xhat.SolverError`. A failed update changes nothing.

The estimator here is the streaming state machine: its buffers, the fast path and the commit of
an update. Each of its ideas is a module of its own: the arrival cost (:mod:`xhat._arrival_cost`),
one window assembled and solved afresh (:mod:`xhat._mhe_window`), the full window and its
precomputed maps (:mod:`xhat._mhe_maps`), the compiled active-set solve
(:mod:`xhat._mhe_kernels`), the window QP's scaling and solvers (:mod:`xhat._window_qp`), and what
the estimator is fed, sample by sample or as a record (:mod:`xhat._mhe_data`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _display, _filter_kernels, _memory, _mhe_kernels
from ._arrival_cost import KINDS, KalmanArrival, arrival_cost
from ._mhe_data import (
    bad_sample,
    grown,
    no_overflow,
    overflow,
    read_record,
    read_sample,
)
from ._mhe_maps import FullWindow, LinearMap, QPMap, map_estimate
from ._mhe_varying import check_arrival, past_the_steps, solve_varying_window, varying_problem
from ._mhe_window import solve_window, window_problem
from ._validate import (
    as_choice,
    as_covariance,
    as_input_policy,
    as_positive_int,
    as_real_array,
    as_state,
    check_model,
)
from .constraints import Constraints
from .exceptions import DataError, ShapeError
from .gating import StreamGate, as_gate
from .model import LinearModel
from .varying import _check_length

__all__ = ["MHEResult", "MovingHorizonEstimator"]

# Full windows by the compiled active-set solve (False: by DAQP, as every other window; tests)
_ACTIVE_SET = True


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


@dataclass(frozen=True, eq=False, repr=False)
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
    rejected : (N, p) bool array or None
        With a gate: the measurements it rejected, missing in every window (False where
        accepted or missing); None without one.
    """

    means: np.ndarray
    active: np.ndarray
    labels: Any = field(default=None, repr=False)  # how the data were labelled (to_pandas)
    rejected: np.ndarray | None = None

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def to_pandas(self, *, which: str | None = None, index: Any = None,
                  names: list[str] | tuple[str, ...] | None = None,
                  level: float | None = None) -> Any:
        """The estimates as a pandas DataFrame indexed like the data: see
        :func:`xhat.to_pandas` (N+1 rows, no bounds).

        Parameters
        ----------
        which : {"estimated"}, optional
            The one estimate an MHE result has (the default); another is an error.
        index : pandas Index, Series or DataFrame, optional
            The time index of the data (extended by one period for the last row); by default
            the index of the data the result was estimated from, when that was a pandas object.
        names : sequence of n str, optional
            Column names of the states; by default the model's ``state_names``.
        level : float in (0, 1), optional
            Refused: an MHE result has no covariances, so no bounds (leave it out).

        Returns
        -------
        pandas.DataFrame
            One row per time, one column per state (and per bound with ``level``).

        Examples
        --------
        >>> import numpy as np, xhat
        >>> mhe = xhat.MovingHorizonEstimator(xhat.tank(), horizon=3, x0=10.0, P0=0.2)
        >>> mhe.run(np.full(5, 2.0), np.ones(5)).to_pandas().shape
        (6, 1)
        """
        from .frames import to_pandas

        return to_pandas(self, which=which, index=index, names=names, level=level)


class MovingHorizonEstimator:
    """A streaming moving horizon estimator: feed one sample at a time with :meth:`update`.

    Parameters
    ----------
    model : LinearModel
        The window cost weighs the joint noise by ``[[Qx, Sxy], [Sxy', Ry]]^-1``; a singular
        one (noise through G, q < n) confines each step's noise to its own space, as
        :func:`~xhat.batch_estimate` does (see the module documentation). A time-varying
        model's step k serves sample k: it takes at most ``model.steps`` samples, and
        :meth:`run` records of exactly that many.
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
    gate : float, optional
        An outlier gate (:mod:`xhat.gating`), a level in (0, 1): a measurement whose
        innovation against the estimator's prediction (with the Kalman predictor covariance of
        the measurements accepted so far, ``C P C' + R``) is beyond the chi-square quantile of
        ``level`` is treated as missing in every window; :attr:`last_rejected` (and
        :meth:`run`'s ``rejected``) say which. Unconstrained with ``arrival="kalman"`` the
        estimator is then the gated Kalman filter.
    gate_by : {"sample", "component"}
        What the gate tests, as in :func:`xhat.kalman_filter`.

    Raises
    ------
    ShapeError
        A wrong argument: ``horizon`` not an integer >= 1, or so long that the estimator's
        buffers (linear in it) would not fit in this machine's memory (the message gives the
        size); ``x0``, ``P0`` or ``constraints`` of the wrong shape or type;
        ``arrival="steady"`` for a time-varying model.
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
    _SHARED = ("model", "arrival", "constraints", "_n", "_p", "_m", "_x0", "_P0", "_problem",
               "_arrival_cost", "_hold", "_gate")

    def __init__(self, model: LinearModel, horizon: int, *, x0: Any, P0: Any,
                 arrival: str = "kalman", constraints: Constraints | None = None,
                 inputs: str = "complete", gate: float | None = None,
                 gate_by: str = "sample") -> None:
        check_model(model)
        self._gate = as_gate(gate, gate_by, model.p)
        horizon = as_positive_int(horizon, "horizon")
        self._hold = as_input_policy(inputs) == "hold"
        self.model = model
        self.arrival = as_choice(arrival, "arrival", KINDS)
        check_arrival(model, self.arrival)
        if constraints is not None and not isinstance(constraints, Constraints):
            raise ShapeError(f"constraints: expected xhat.Constraints, got "
                             f"{type(constraints).__name__}")
        self.constraints = None if constraints is None or constraints.is_empty else constraints
        n, p, m = model.n, model.p, model.m
        self._n, self._p, self._m = n, p, m
        self._x0 = no_overflow(as_state, x0, "x0", n)
        self._P0 = no_overflow(as_covariance, P0, "P0", n)
        self._problem = varying_problem(model, self.constraints) if model.time_varying \
            else window_problem(model, self.constraints)
        _memory.require(_stream_bytes(n, p, m, horizon, self._problem.rows_per_sample),
                        "horizon", f"a window of {_memory.format_count(horizon)} samples (the "
                        "estimator's buffers and window solves)", "use a shorter horizon")
        # a singular P0 keeps x[0] - x0 in its range (prior_weight): no error
        self._arrival_cost = arrival_cost(model, self._P0, self.arrival)
        self._start(horizon, FullWindow(self._problem, horizon))

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def _start(self, horizon: int, full: FullWindow) -> None:
        """Empty streaming state; buffers start small and grow with the samples."""
        n, p, m = self._n, self._p, self._m
        self.horizon = horizon
        self._steps = self.model.steps  # None: time-invariant
        self._count = 0
        self._u_last: np.ndarray | None = None  # the last input received, for inputs="hold"
        self._last_missing = -(horizon + 1)
        cap = min(horizon + 1, 16)
        self._data = np.zeros((min(horizon, 16), p + m))
        self._pred = np.zeros((cap, n))
        self._pred[0] = self._x0
        self._kalman = None if self.arrival != "kalman" else \
            KalmanArrival(self.model, self._P0, horizon, cap)
        self._cache = full
        self._fast: LinearMap | QPMap | None = None
        self._qp_buf = None
        # the last full window's active rows (+1 upper, -1 lower): the next one's first guess
        self._side = self._side_next = self._v = None
        self._y_buf = np.empty(p)
        self._u_buf = np.empty(m)
        self._u_zero = np.zeros(m)
        self.last_active = False
        self._screen = None if self._gate is None else StreamGate(self.model, self._P0,
                                                                  self._gate)
        self.last_rejected = np.zeros(p, dtype=bool)  # the last sample's, by the gate

    def _fresh(self, horizon: int, full: FullWindow) -> MovingHorizonEstimator:
        """A new stream with these settings (nothing validated or computed again)."""
        other = object.__new__(MovingHorizonEstimator)
        for name in self._SHARED:
            setattr(other, name, getattr(self, name))
        other._start(horizon, full)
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
            ``y_k`` or ``u_k`` of the wrong size or not real numbers; ``u_k`` missing; a
            sample past a time-varying model's steps.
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
        y = read_sample(y_k, self._p, "y_k", self._y_buf)
        if u_k is None:
            if self.model.inputs_required:
                raise ShapeError(f"u_k: expected an input of shape ({self._m},) since the "
                                 "model's B or D is nonzero, got None")
            u = self._u_zero
        else:
            u = read_sample(u_k, self._m, "u_k", self._u_buf)
        t = self._count  # index of this sample
        screen = self._screen
        if screen is None or (self._steps is not None and t >= self._steps):
            return self._estimate(y, u, t)
        # the gate: a measurement beyond it is missing, decided before the window sees it
        y, rejected, P = screen.test(y, u, self._pred[t % (self.horizon + 1)], t)
        est = self._estimate(y, u, t)
        screen.commit(P)
        self.last_rejected = rejected
        return est

    def _estimate(self, y: np.ndarray, u: np.ndarray, t: int) -> np.ndarray:
        """:meth:`update` of sample t, read (and past the gate)."""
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
                    raise overflow(t, y, u)
                out[:] = est
                self._side, self._side_next = self._side_next, self._side
                self.last_active = active
                self._count = t + 1
                return est
        if status >= 2:
            raise bad_sample(status, y, u)
        if status == 0:
            raise overflow(t, y, u)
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
            As :meth:`update`; also for a batch without any series or samples, or a record
            whose length is not a time-varying model's steps. A window that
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
        y3, u3, batch, labels = read_record(self.model, y, u, series, self._hold)
        nser, N, _ = y3.shape
        if self._steps is not None:
            _check_length(self.model, N)
        n = self._n
        # horizon N + 1: the window grows over the whole record, as it would with any longer
        horizon = min(self.horizon, N + 1)
        full = FullWindow(self._problem, horizon)  # the series share its map and rows
        means = np.empty((nser, N + 1, n))
        active = np.zeros((nser, N), dtype=bool)
        rejected = np.zeros((nser, N, self._p), dtype=bool)
        for i in range(nser):
            fresh = self._fresh(horizon, full)
            ui = u3[i if len(u3) > 1 else 0]
            means[i, 0] = self._x0
            for k in range(N):
                means[i, k + 1] = fresh.update(y3[i, k], ui[k])
                active[i, k] = fresh.last_active
                rejected[i, k] = fresh.last_rejected
        return MHEResult(means.reshape(*batch, N + 1, n), active.reshape(*batch, N), labels,
                         None if self._gate is None else
                         rejected.reshape(*batch, N, self._p))

    # ------------------------------------------------------------------------ internals
    def _general(self, y: np.ndarray, u: np.ndarray, t: int, status: int) -> np.ndarray:
        """Every update outside the fast path: compute into locals, then commit."""
        Nw, n = self.horizon, self._n
        if self._steps is not None and t >= self._steps:
            raise past_the_steps(self.model, t)
        if status < 0:  # not stored yet
            self._reserve(t)
            if t < Nw:  # growing: sample t in slot t (the doubled ring comes at t = Nw)
                status = _filter_kernels.mhe_store(self._data, t, 0, y, u)
            else:
                status = _filter_kernels.mhe_store(self._data, t % Nw, Nw, y, u)
            if status >= 2:
                raise bad_sample(status, y, u)
        missing = status == 1
        kalman, cost = self._kalman, self._arrival_cost
        cov = None if kalman is None else kalman.step(t, ~np.isnan(y) if missing else None)
        L = min(t + 1, Nw)
        s = t + 1 - L  # window's first state
        start = 0 if t < Nw else t % Nw + 1
        xbar = self._pred[s % (Nw + 1)]
        last_missing = t if missing else self._last_missing
        wm = None
        if self._steps is None and L == Nw and t - last_missing >= Nw \
                and cost.reusable(s, kalman, cov):
            wm = self._full_map(s, t)
        if self._steps is not None:  # a time-varying model: every window its own QP
            est, active = solve_varying_window(self._problem, self._data[start:start + L], s,
                                               xbar, cost.weight(s, kalman), t)
        elif wm is None:
            est, active = solve_window(self._problem, self._data[start:start + L], xbar,
                                       cost.weight(s, kalman), t, t - last_missing < Nw,
                                       self._cache)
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
            raise overflow(t, y, u)
        # ---- commit
        if missing:
            self._last_missing = t
            self._fast = None  # the next Nw windows hold the gap
        if cov is not None:
            kalman.commit(t, cov)
        self._pred[(t + 1) % (Nw + 1)] = est
        self._count = t + 1
        self.last_active = active
        if wm is not None and self.constraints is not None:
            self._side, self._side_next = self._side_next, self._side  # the next one's guess
        # From here on every window is full, gap-free and has this arrival weight, so the
        # whole update is one compiled call until a gap.
        if wm is not None and s > 0 and (cov is None or kalman.settled(cov)):
            self._fast = wm
        return est

    def _reserve(self, t: int) -> None:
        """Room for sample t and prediction t + 1 (growing by doubling, up to the horizon)."""
        Nw = self.horizon
        need = 2 * Nw if t >= Nw else t + 1
        if len(self._data) < need:
            size = need if t >= Nw else min(max(2 * len(self._data), need), Nw)
            self._data = grown(self._data, size)
        need = min(t + 2, Nw + 1)
        if len(self._pred) < need:
            size = min(max(2 * len(self._pred), need), Nw + 1)
            self._pred = grown(self._pred, size)
            if self._kalman is not None:
                self._kalman.grow(size)

    def _full_map(self, s: int, t: int) -> LinearMap | QPMap | None:
        """The map of the full window with the arrival weight of state s, built once (None:
        a constrained window too large to hold densely, solved sparse at each step)."""
        cost, kalman, full = self._arrival_cost, self._kalman, self._cache
        key = cost.key(s, kalman)
        if full.key != key:
            full.build(key, cost.weight(s, kalman), t)
        return full.map

    def _active_buffers(self, wm: QPMap) -> None:
        """The active-set solve's per-stream buffers: its sides and the window vector."""
        r = len(wm.active.slo0)
        if self._side is None or len(self._side) != r:
            self._side, self._side_next = np.zeros(r, np.int8), np.zeros(r, np.int8)
            self._v = np.empty(wm.G.shape[1])
            self._qp_buf = np.empty(wm.G.shape[0])

    def _constrained_estimate(self, wm: QPMap, start: int, xbar: np.ndarray, status: int,
                              t: int, est: np.ndarray) -> tuple[np.ndarray, bool]:
        """The full window's estimate after the compiled active-set solve (its ``status``,
        its estimate ``est``): that one when verified, else DAQP's (and the sparse solvers')
        on the same window's QP data."""
        if status == _mhe_kernels.FEASIBLE or (status == _mhe_kernels.SOLVED and _ACTIVE_SET):
            return est.copy(), status == _mhe_kernels.SOLVED
        buf = self._qp_buf
        _filter_kernels.mhe_qp_data(wm.G, wm.g0, wm.qp.rows, self._data, start, self.horizon,
                                    xbar, buf)
        return map_estimate(wm, buf, True, t, self._n)
