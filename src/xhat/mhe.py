"""Moving horizon estimation (lab section 8): a window QP built once and solved at every sample.

At time t the estimator solves the full-information problem over the last ``horizon`` samples,
with an arrival cost ``|x_w[0] - xbar|^2_{P_arr^-1}`` standing for everything before the window;
the window's last state is the estimate of ``x[t]``. ``xbar`` is the estimator's own earlier
prediction of the window's first state. The arrival weight ``P_arr`` is

* ``"kalman"``: the Kalman predictor covariance ``P(s|s-1)`` of the window's first state, run
  alongside. Unconstrained, the estimator then *is* the Kalman filter (exactly, not in a limit);
* ``"steady"``: the Riccati solution ``P_ss``, a fixed weight;
* ``"fixed"``: ``P0`` throughout, as the lab does.

Built once, solved many times: for a window without missing samples the unconstrained estimate is
a precomputed linear map of ``(xbar, y_w, u_w)`` (two matrix-vector products a step), and with
constraints the QP's matrices are fixed and only its linear term and bounds change, which the
dual active-set solver DAQP (made for exactly these small dense MPC problems) handles in
microseconds. Windows holding a missing measurement are assembled and solved afresh.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _filter_kernels, _kernels
from ._validate import as_batch, as_choice, as_covariance, as_positive_int, as_state, check_model
from .batch import (
    _prior_information,
    _weights,
    block_tridiagonal_matrix,
    information_form,
)
from .constraints import Constraints
from .exceptions import DataError, NumericalError, ShapeError, SolverError
from .model import LinearModel

__all__ = ["MHEResult", "MovingHorizonEstimator"]

# Relative change below which the arrival covariance counts as converged: a few ulps.
_CONVERGED_RTOL = 4 * np.finfo(float).eps
_BIG = 1e30  # DAQP's stand-in for an absent bound
_PRIMAL_TOL = 1e-9  # DAQP's feasibility tolerance (its default, 1e-6, is loose for estimates)
_daqp = None  # imported on the first constrained solve


@dataclass(frozen=True, eq=False)
class MHEResult:
    """Moving-horizon estimates of a record.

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


@dataclass(frozen=True, eq=False)
class _WindowMap:
    """Window of ``L`` samples with arrival information ``Pinv``: ``H X = Rx xbar + Rd d``."""

    H: np.ndarray          # (K n, K n), K = L + 1
    Rx: np.ndarray         # (K n, n)
    Rd: np.ndarray         # (K n, L (p + m)), data ordered [y_0, u_0, y_1, u_1, ...]
    Xx: np.ndarray         # H^-1 Rx: the unconstrained window states are Xx xbar + Xd d
    Xd: np.ndarray         # H^-1 Rd
    Kx: np.ndarray         # last block row of Xx
    Kd: np.ndarray         # last block row of Xd
    G: np.ndarray | None   # constrained only: [X; rhs; lo; hi] = g0 + G [xbar; d]
    g0: np.ndarray | None


def _solve(H: np.ndarray, rhs: np.ndarray, sample: int) -> np.ndarray:
    """``H^-1 rhs`` for a window Hessian, or a NumericalError naming the sample."""
    try:
        out = np.linalg.solve(H, rhs)
    except np.linalg.LinAlgError:
        out = None
    if out is None or not np.all(np.isfinite(out)):
        raise NumericalError(f"the MHE window Hessian at sample {sample} is singular; the "
                             "model's Q (or the arrival covariance) is too ill-conditioned")
    return out


class MovingHorizonEstimator:
    """A streaming moving horizon estimator: feed one sample at a time with :meth:`update`.

    Parameters
    ----------
    model : LinearModel
        Q positive definite (the window cost weighs ``[[Q, S], [S', R]]^-1``).
    horizon : int
        Window length ``Nw >= 1``; before ``Nw`` samples have arrived the window grows from
        the first sample.
    x0 : (n,) array_like
        Prior mean of ``x[0]``.
    P0 : (n, n) array_like
        Prior covariance of ``x[0]``, positive definite.
    arrival : {"kalman", "steady", "fixed"}
        Arrival-cost weight, see the module documentation.
    constraints : Constraints, optional
        Bounds on states and noises and ``G x <= h``, enforced in every window.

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

    def __init__(self, model: LinearModel, horizon: int, *, x0: Any, P0: Any,
                 arrival: str = "kalman", constraints: Constraints | None = None) -> None:
        check_model(model)
        self.model = model
        self.horizon = as_positive_int(horizon, "horizon")
        self.arrival = as_choice(arrival, "arrival", ("kalman", "steady", "fixed"))
        if constraints is not None and not isinstance(constraints, Constraints):
            raise ShapeError(f"constraints: expected xhat.Constraints, got "
                             f"{type(constraints).__name__}")
        self.constraints = None if constraints is None or constraints.is_empty else constraints
        n, p, m = model.n, model.p, model.m
        self._x0 = as_state(x0, "x0", n)
        self._P0 = as_covariance(P0, "P0", n)
        self._P0inv = _prior_information(self._P0)
        self._blocks = _weights(model, np.ones(p, bool))  # refuses a singular Q up front
        if self.arrival == "steady":
            from .steady import steady_state

            self._P_steady_inv = _prior_information(steady_state(model).P)
        Nw = self.horizon
        self._data = np.zeros((2 * Nw, p + m))
        self._count = 0
        self._last_missing = -(10**18)
        self._pred = np.empty((Nw + 1, n))
        self._pred[0] = self._x0
        # "kalman" arrival: P(t|t-1) for the last Nw + 1 times, each with a version id so that
        # window maps can be cached and reused once the recursion has converged.
        self._P = np.empty((Nw + 1, n, n))
        self._P[0] = self._P0
        self._P_id = np.zeros(Nw + 1, dtype=np.int64)
        self._next_id = 1
        self._P_converged = False
        self._full = np.ones(p, dtype=bool)
        self._maps: dict[tuple[int, int], _WindowMap] = {}
        self._bases: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._sense: dict[int, np.ndarray] = {}
        self._fast: _WindowMap | None = None
        self._riccati = dict(Pp=np.empty((2, n, n)), Pf=np.empty((1, n, n)),
                             G=np.empty((1, n, p)), M=np.empty((1, n, p)),
                             Re=np.empty((1, p, p)), W=np.empty((1, p, p)),
                             logdet=np.empty(1))
        self._rest_rows: dict[tuple[int, int], np.ndarray] = {}
        self._state_box = self.constraints is not None and (
            self.constraints.x_min is not None or self.constraints.x_max is not None)
        self._y_buf = np.empty(p)
        self._u_buf = np.empty(m)
        self._u_zero = np.zeros(m)
        self._bounds: dict[int, tuple] = {}
        self.last_active = False

    # ----------------------------------------------------------------- streaming interface
    def update(self, y_k: Any, u_k: Any = None) -> np.ndarray:
        """Receive sample k (``y[k]``, ``u[k]``) and return the estimate of ``x[k+1]``.

        Parameters
        ----------
        y_k : (p,) array_like
            The measurement; NaN entries are missing.
        u_k : (m,) array_like, optional
            The input; required when the model's B or D is nonzero.

        Returns
        -------
        (n,) array

        Examples
        --------
        >>> import xhat
        >>> mhe = xhat.MovingHorizonEstimator(xhat.tank(), 10, x0=10.0, P0=0.2)
        >>> mhe.update(2.0, 1.0).shape
        (1,)
        """
        model = self.model
        p, m, Nw = model.p, model.m, self.horizon
        y = self._sample(y_k, p, "y_k", self._y_buf)
        if u_k is None:
            if model.inputs_required:
                raise ShapeError(f"u_k: expected an input of shape ({m},) since the model's B "
                                 "or D is nonzero, got None")
            u = self._u_zero
        else:
            u = self._sample(u_k, m, "u_k", self._u_buf)
        t = self._count  # index of this sample
        h = t % Nw
        fast = self._fast
        if fast is not None:
            out = self._pred[(t + 1) % (Nw + 1)]
            xbar = self._pred[(t + 1 - Nw) % (Nw + 1)]
            if fast.G is None:
                status = _filter_kernels.mhe_fast_step(self._data, h, Nw, y, u, fast.Kx,
                                                       fast.Kd, xbar, out)
            else:
                status = _filter_kernels.mhe_fast_qp_step(self._data, h, Nw, y, u, fast.G,
                                                          fast.g0, self._fast_A, xbar,
                                                          self._qp_buf)
            if status in (0, 4):
                self._count = t + 1
                if fast.G is not None:
                    out[:] = self._fast_qp(fast, status == 4)
                return out.copy()
            self._fast = None  # a gap or a bad sample: back to the general path
        else:
            status = _filter_kernels.mhe_store(self._data, h, Nw, y, u)
        if status >= 2:
            bad = ("y_k", "infinite value; use NaN for a missing measurement") if status == 2 \
                else ("u_k", "expected finite values")
            raise DataError(f"{bad[0]}: {bad[1]}, got {(y if status == 2 else u).tolist()}")
        missing = status == 1
        if missing:
            self._last_missing = t
        if self.arrival == "kalman":
            self._advance_covariance(t, ~np.isnan(y) if missing else self._full)
        self._count = t + 1
        L = min(t + 1, Nw)
        s = t + 1 - L  # window's first state
        xbar = self._pred[s % (Nw + 1)]
        start = h + Nw - L + 1
        key = (L, self._arrival_id(s))
        out = self._pred[(t + 1) % (Nw + 1)]
        if t - self._last_missing < Nw:
            out[:] = self._solve_direct(self._data[start:start + L], xbar, s, missing=True)
        elif key in self._maps or key[1] <= 0 or self._P_converged:
            # a map pays off only when it will be used again: fixed weights, or a converged
            # Kalman arrival covariance
            wm = self._window_map(L, s)
            _filter_kernels.mhe_mapped(wm.Kx, wm.Kd, self._data, start, L, xbar, out)
            if self.constraints is None:
                self.last_active = False
            else:
                out[:] = self._solve_mapped_qp(wm, start, L, xbar, out)
            # From here on every window is full, gap-free and has this arrival weight, so the
            # whole update is one compiled call (and a QP when a constraint binds) until a gap.
            if s > 0 and L == Nw and (self.arrival != "kalman" or (
                    self._P_converged and np.all(self._P_id == key[1]))):
                self._enter_fast(wm)
        else:
            out[:] = self._solve_direct(self._data[start:start + L], xbar, s, missing=False)
        return out.copy()

    def _enter_fast(self, wm: _WindowMap) -> None:
        self._fast = wm
        if wm.G is not None:
            self._fast_A = self._window_bounds_maps(self.horizon)[0]
            self._qp_buf = np.empty(wm.G.shape[0])

    def _fast_qp(self, wm: _WindowMap, solve: bool) -> np.ndarray:
        """The estimate from the QP data ``mhe_fast_qp_step`` left in ``_qp_buf``."""
        buf = self._qp_buf
        Kn = wm.H.shape[0]
        if not solve:
            self.last_active = False
            return buf[Kn - self.model.n:Kn]
        r = self._fast_A.shape[0]
        return self._qp(wm.H, buf[Kn:2 * Kn], self._fast_A, buf[2 * Kn:2 * Kn + r],
                        buf[2 * Kn + r:])

    def run(self, y: Any, u: Any = None) -> MHEResult:
        """Estimate a whole record with a fresh estimator of the same settings.

        The streaming state of this estimator is left untouched.

        Parameters
        ----------
        y : (..., N, p) array_like
            Leading dimensions are independent series, each estimated as its own stream.
        u : (N, m) or (..., N, m) array_like, optional

        Returns
        -------
        MHEResult

        Examples
        --------
        >>> import numpy as np, xhat
        >>> m = xhat.tank()
        >>> data = xhat.simulate(m, np.ones(20), 10.0, seed=1)
        >>> r = xhat.MovingHorizonEstimator(m, 5, x0=10.0, P0=0.2).run(data.y, data.u)
        >>> r.means.shape
        (21, 1)
        """
        y3, u3, batch = as_batch(self.model, y, u)
        nser, N, _ = y3.shape
        means = np.empty((nser, N + 1, self.model.n))
        active = np.zeros((nser, N), dtype=bool)
        for i in range(nser):
            # each series is its own stream (the windows' QPs are independent)
            fresh = MovingHorizonEstimator(self.model, self.horizon, x0=self._x0,
                                           P0=self._P0, arrival=self.arrival,
                                           constraints=self.constraints)
            ui = u3[i if len(u3) > 1 else 0]
            means[i, 0] = self._x0
            for k in range(N):
                means[i, k + 1] = fresh.update(y3[i, k], ui[k])
                active[i, k] = fresh.last_active
        return MHEResult(means.reshape(*batch, N + 1, self.model.n), active.reshape(*batch, N))

    # ------------------------------------------------------------------------ internals
    @staticmethod
    def _sample(value: Any, size: int, name: str, buffer: np.ndarray) -> np.ndarray:
        """One sample as a float vector (size,); a plain number goes into ``buffer``."""
        if size == 1 and isinstance(value, float | int) and not isinstance(value, bool):
            buffer[0] = value
            return buffer
        if (type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,)
                and value.flags.c_contiguous):
            return value
        arr = np.asarray(value)
        if arr.dtype.kind not in "fiu":
            raise ShapeError(f"{name}: expected real numbers, got {arr.dtype} {value!r}"[:160])
        if arr.size != size:
            raise ShapeError(f"Incompatible dimensions of {name}: expected ({size},) but found "
                             f"{np.shape(value)}")
        return np.ascontiguousarray(arr, dtype=float).reshape(size)

    def _advance_covariance(self, t: int, observed: np.ndarray) -> None:
        """P(t+1|t) from P(t|t-1), unless the recursion has converged and nothing is missing."""
        Nw = self.horizon
        i, j = t % (Nw + 1), (t + 1) % (Nw + 1)
        if self._P_converged and observed is self._full:
            self._P[j] = self._P[i]
            self._P_id[j] = self._P_id[i]
            return
        model = self.model
        # one step of the filter's own covariance recursion
        w = self._riccati
        _, failed = _filter_kernels.covariance_pass(
            model.A, model.C, model.Q, model.R, model.S, self._P[i], observed[None], 0, 1,
            w["Pp"], w["Pf"], w["G"], w["M"], w["Re"], w["W"], w["logdet"])
        if failed >= 0:
            raise NumericalError(f"innovation covariance at sample {t} is not positive "
                                 "definite")
        self._P[j] = w["Pp"][1]
        change = np.max(np.abs(self._P[j] - self._P[i]))
        if change <= _CONVERGED_RTOL * max(np.max(np.abs(self._P[i])), 1e-300):
            self._P[j] = self._P[i]
            self._P_id[j] = self._P_id[i]
            self._P_converged = observed is self._full
        else:
            self._P_id[j] = self._next_id
            self._next_id += 1
            self._P_converged = False

    def _arrival_id(self, s: int) -> int:
        """Identifies the arrival weight of a window starting at state ``s``."""
        if s == 0 or self.arrival == "fixed":
            return 0
        if self.arrival == "steady":
            return -1
        return int(self._P_id[s % (self.horizon + 1)])

    def _arrival(self, s: int) -> np.ndarray:
        """Arrival information ``P_arr^-1`` for a window starting at state ``s``."""
        pid = self._arrival_id(s)
        if pid == 0:
            return self._P0inv
        if pid == -1:
            return self._P_steady_inv
        return _prior_information(self._P[s % (self.horizon + 1)])

    def _window_base(self, L: int) -> tuple[np.ndarray, np.ndarray]:
        """Hessian of a full L-sample window without its arrival term, and the data map Rd."""
        cached = self._bases.get(L)
        if cached is not None:
            return cached
        model = self.model
        n, p, m = model.n, model.p, model.m
        blocks = self._blocks
        K = L + 1
        Hd = np.empty((K, n, n))
        Hd[:] = blocks["Hkk"] + blocks["Hnn"]
        Hd[0] = blocks["Hkk"]
        Hd[-1] = blocks["Hnn"]
        Hs = np.ascontiguousarray(np.broadcast_to(blocks["Hoff"], (L, n, n)))
        H = block_tridiagonal_matrix(Hd, Hs).toarray()
        Rd = np.zeros((K * n, L * (p + m)))
        step_k = np.hstack([blocks["Jy_k"], blocks["Ju_k"]])
        step_next = np.hstack([blocks["Jy_next"], blocks["Ju_next"]])
        for j in range(L):
            cols = slice(j * (p + m), (j + 1) * (p + m))
            Rd[j * n:(j + 1) * n, cols] = step_k
            Rd[(j + 1) * n:(j + 2) * n, cols] = step_next
        self._bases[L] = (H, Rd)
        return H, Rd

    def _window_system(self, L: int, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``H X = Rx xbar + Rd d`` for a full L-sample window starting at state s."""
        H0, Rd = self._window_base(L)
        Pinv = self._arrival(s)
        n = self.model.n
        H = H0.copy()
        H[:n, :n] += Pinv
        Rx = np.zeros((H.shape[0], n))
        Rx[:n] = Pinv
        return H, Rx, Rd

    def _window_map(self, L: int, s: int) -> _WindowMap:
        key = (L, self._arrival_id(s))
        cached = self._maps.get(key)
        if cached is not None:
            return cached
        if len(self._maps) > 4 * self.horizon + 8:
            self._maps.clear()
        H, Rx, Rd = self._window_system(L, s)
        n = self.model.n
        full = _solve(H, np.hstack([Rx, Rd]), self._count - 1)
        G = g0 = None
        if self.constraints is not None:
            _, lo0, hi0, Lo, Hi = self._window_bounds_maps(L)
            pad = np.zeros((len(lo0), n))
            G = np.ascontiguousarray(np.vstack([full, -np.hstack([Rx, Rd]),
                                                np.hstack([pad, Lo]), np.hstack([pad, Hi])]))
            g0 = np.concatenate([np.zeros(2 * H.shape[0]), lo0, hi0])
        wm = _WindowMap(H, Rx, Rd, np.ascontiguousarray(full[:, :n]),
                        np.ascontiguousarray(full[:, n:]), np.ascontiguousarray(full[-n:, :n]),
                        np.ascontiguousarray(full[-n:, n:]), G, g0)
        self._maps[key] = wm
        return wm

    def _solve_mapped_qp(self, wm: _WindowMap, start: int, L: int, xbar: np.ndarray,
                         free: np.ndarray) -> np.ndarray:
        """The constrained window from precomputed matrices; ``free`` is the unconstrained
        answer, returned as it is when the unconstrained window already satisfies every
        constraint (then it is the constrained minimizer too, and no QP is solved)."""
        A = self._window_bounds_maps(L)[0]
        out = np.empty(wm.G.shape[0])
        if _filter_kernels.mhe_qp_data(wm.G, wm.g0, A, self._data, start, L, xbar, out):
            self.last_active = False
            return free
        Kn, r = A.shape[1], A.shape[0]
        return self._qp(wm.H, out[Kn:2 * Kn], A, out[2 * Kn:2 * Kn + r], out[2 * Kn + r:])

    def _window_bounds(self, L: int, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Constraint rows of a full window, with bounds affine in the window data ``d``."""
        A, lo0, hi0, Lo, Hi = self._window_bounds_maps(L)
        return A, lo0 + Lo @ d, hi0 + Hi @ d

    def _window_bounds_maps(self, L: int) -> tuple[np.ndarray, ...]:
        """``A``, ``lo0``, ``hi0``, ``Lo``, ``Hi`` with bounds ``lo0 + Lo d``, ``hi0 + Hi d``."""
        cached = self._bounds.get(L)
        if cached is None:
            model = self.model
            p, m = model.p, model.m
            q = L * (p + m)

            def rows_for(vec: np.ndarray):
                win = vec.reshape(L, p + m)
                return self.constraints.rows(model, win[:, :p], win[:, p:])

            A, lo0, hi0 = rows_for(np.zeros(q))
            Lo = np.zeros((len(lo0), q))
            Hi = np.zeros((len(hi0), q))
            for c in range(q):
                e = np.zeros(q)
                e[c] = 1.0
                _, lo_c, hi_c = rows_for(e)
                np.subtract(lo_c, lo0, out=Lo[:, c], where=np.isfinite(lo0))
                np.subtract(hi_c, hi0, out=Hi[:, c], where=np.isfinite(hi0))
            lo0 = np.where(np.isfinite(lo0), lo0, -_BIG)
            hi0 = np.where(np.isfinite(hi0), hi0, _BIG)
            cached = (np.ascontiguousarray(A.toarray()), lo0, hi0, Lo, Hi)
            self._bounds[L] = cached
        return cached

    def _qp(self, H: np.ndarray, f: np.ndarray, A: np.ndarray, lo: np.ndarray,
            hi: np.ndarray) -> np.ndarray:
        """min 1/2 X'HX + f'X s.t. lo <= A X <= hi by DAQP; returns the window's last state.

        (The window cost is X'HX - 2 rhs'X + const, so ``f = -rhs``.)
        """
        global _daqp
        if _daqp is None:
            import daqp as _daqp
        n = self.model.n
        if A.shape[0] == 0:
            self.last_active = False
            return _solve(H, -f, self._count - 1)[-n:]
        sense = self._sense.get(len(lo))
        if sense is None:
            sense = self._sense[len(lo)] = np.zeros(len(lo), dtype=np.int32)
        # Box bounds on the states are the first rows (an identity block): DAQP takes them as
        # simple bounds, which its active-set steps handle far more cheaply than general rows.
        rest = self._rest_rows.get(A.shape)
        if rest is None:
            rest = self._rest_rows[A.shape] = np.ascontiguousarray(
                A[len(f):] if self._state_box else A)
        x, _, flag, info = _daqp.solve(H, f, rest, hi, lo, sense, primal_tol=_PRIMAL_TOL)
        if flag < 1:
            names = {-1: "primal infeasible", -2: "cycling", -3: "unbounded",
                     -4: "iteration limit", -5: "nonconvex", -6: "initial working set "
                     "overdetermined"}
            raise SolverError(f"constraints: the MHE window QP at sample {self._count - 1} "
                              f"failed: DAQP reports {names.get(flag, 'exit flag ' + str(flag))}")
        # DAQP meets bounds to its tolerance; on a state box, projecting is exact and harmless
        last = np.empty(n)
        self.last_active = _filter_kernels.qp_finish(x, info["lam"], lo, hi, self._state_box,
                                                     last)
        return last

    def _solve_direct(self, window: np.ndarray, xbar: np.ndarray, s: int, *,
                      missing: bool) -> np.ndarray:
        """Assemble and solve one window from scratch (missing samples, or a one-off weight)."""
        model = self.model
        if not missing:
            L = len(window)
            d = window.reshape(-1)
            H, Rx, Rd = self._window_system(L, s)
            rhs = Rx @ xbar + Rd @ d
            if self.constraints is None:
                self.last_active = False
                return _solve(H, rhs, self._count - 1)[-model.n:]
            return self._qp(H, -rhs, *self._window_bounds(L, d))
        p = model.p
        y_w = np.ascontiguousarray(window[:, :p])
        u_w = np.ascontiguousarray(window[:, p:])
        form = information_form(model, y_w, u_w, xbar, self._arrival(s))
        if self.constraints is None:
            Hd, Hs = form.Hd.copy(), form.Hs.copy()
            X = np.empty_like(form.rhs)
            failed = _kernels.information_solve(Hd, Hs, form.rhs, X, np.empty((0, 0, 0)), False)
            if failed >= 0:
                raise NumericalError(f"the MHE window Hessian at sample {self._count - 1} is "
                                     "not positive definite")
            self.last_active = False
            return X[-1].copy()
        A, lo, hi = self.constraints.rows(model, y_w, u_w)
        A = A.toarray()
        lo = np.where(np.isfinite(lo), lo, -_BIG)
        hi = np.where(np.isfinite(hi), hi, _BIG)
        H = block_tridiagonal_matrix(form.Hd, form.Hs).toarray()
        return self._qp(H, -form.rhs.reshape(-1), A, lo, hi)
