"""Outlier gating: a measurement whose innovation is beyond a chi-square gate is not used.

``gate=level`` (a probability in (0, 1), say 0.999) on :func:`xhat.kalman_filter`,
:func:`xhat.rts_smoother` and :class:`xhat.MovingHorizonEstimator` tests each measurement
against the estimator's prediction before it is used:

* ``gate_by="sample"`` (the default): the normalized innovation squared of the observed
  components, ``e_o' S_o^-1 e_o`` with ``S = C P C' + R``, against
  ``chi2.ppf(level, #observed)``; beyond it, the whole sample is rejected;
* ``gate_by="component"``: each observed component alone, ``e_r^2 / S_rr`` against
  ``chi2.ppf(level, 1)``; only the components beyond it are rejected.

A rejected measurement is treated as missing from then on: it updates neither the mean nor the
covariance, so the covariance recursion depends on the data and differs per series (each
series of a batch runs its own, in one compiled pass: :mod:`xhat._gate_kernels`). The result
is the ungated estimator run on the record with exactly the rejected entries set to NaN (to
round-off), and ``result.rejected``, a boolean array shaped like ``y``, says which they were
(False where not rejected or missing). The test is scale-free: a chi-square quantile of a
statistic in the model's own units. Under the model each observed sample is rejected with
probability ``1 - level`` given the past, whatever was rejected before, so a record of N
samples without outliers has a Binomial(N, 1 - level) number of rejections (``gate_by=
"sample"``).

Fields of a gated filter's result: ``innovations`` keeps the innovation of a rejected
measurement (NaN stays for a missing one: what the gate refused, and by how much), its gain
columns are zero, and ``log_likelihood`` is the density of the measurements accepted (a rejected
one counts as missing). The consistency tests of :mod:`xhat.diagnostics` take
``rejected=result.rejected`` to leave those out and report how many were.

Without a gate nothing changes: the filter runs as before, bit for bit and at the same cost,
and ``rejected`` is None.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import chi2

from . import _gate_kernels, _kernels, parallel
from ._validate import as_batch, as_batch_state, as_choice, as_covariance, as_probability
from .exceptions import NumericalError, ShapeError
from .model import LinearModel

__all__ = ["GATE_BY", "Gate", "StreamGate", "as_gate", "diffuse_refused", "gated_filter",
           "gated_smoother"]

GATE_BY = ("sample", "component")


@dataclass(frozen=True, eq=False)
class Gate:
    """A validated gate: its ``level``, what it tests (``by``) and the chi-square
    ``thresholds`` (p+1,): ``thresholds[j]`` for a statistic of j degrees of freedom."""

    level: float
    by: str
    thresholds: np.ndarray


def as_gate(gate: Any, gate_by: Any, p: int) -> Gate | None:
    """The gate of an estimator of ``p`` outputs, or None without one (``gate=None``).

    Parameters
    ----------
    gate : float or None
        The level, a probability in (0, 1).
    gate_by : {"sample", "component"}
        Checked even without a gate, so a misspelling is never silently ignored.
    p : int
        Number of outputs.

    Returns
    -------
    Gate or None

    Examples
    --------
    >>> g = as_gate(0.999, "sample", 2)
    >>> [round(float(t), 3) for t in g.thresholds[1:]]
    [10.828, 13.816]
    >>> as_gate(None, "sample", 2) is None
    True
    """
    by = as_choice(gate_by, "gate_by", GATE_BY)
    if gate is None:
        return None
    level = as_probability(gate, "gate")
    # from the tail, 1 - level, so that a level next to 1 keeps its digits
    thresholds = np.concatenate([[np.inf], chi2.isf(1.0 - level, np.arange(1, p + 1))])
    return Gate(level, by, np.ascontiguousarray(thresholds, dtype=np.float64))


def diffuse_refused() -> ShapeError:
    """The error of a gate asked for together with a diffuse prior: the diffuse filter's
    first steps have no finite innovation covariance to size a gate by.

    Examples
    --------
    >>> "diffuse" in str(diffuse_refused())
    True
    """
    return ShapeError("gate: an outlier gate does not run with a diffuse prior (P0='diffuse' "
                      "or xhat.priors.Diffuse): its first innovations have no finite "
                      "covariance to size the gate by; give a proper P0 (or "
                      "P0='stationary'), or leave the gate out")


def _matrices(model: LinearModel) -> tuple[np.ndarray, ...]:
    """A, B, C, D, Qx, Ry, Sxy as the step kernels read them ((N or 1, ., .))."""
    return tuple(_kernels.as_steps(M) for M in (model.A, model.B, model.C, model.D, model.Qx,
                                                model.Ry, model.Sxy))


def gated_filter(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any, gate: Gate,
                 method: str = "standard", store: str = "all") -> Any:
    """:func:`xhat.kalman_filter` with a gate (its arguments past the pandas and input-policy
    handling): every series in one compiled pass of its own.

    Parameters
    ----------
    model : LinearModel
        Time-invariant or time-varying (then ``y`` has its ``steps`` samples).
    y : (..., N, p) array_like
    u : (N, m) or (..., N, m) array_like, optional
    x0 : (n,) or (..., n) array_like
    P0 : (n, n) array_like
    gate : Gate
        From :func:`as_gate`.
    method : {"standard"}
        The square-root form is not gated (a ShapeError says so).
    store : {"all", "means"}

    Returns
    -------
    KalmanResult
        With ``rejected`` (..., N, p) bool; covariances one sequence per series.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> y = np.full(6, 2.0); y[3] = 50.0                    # one wild measurement
    >>> r = gated_filter(xhat.tank(), y, np.ones(6), 10.0, 0.2, as_gate(0.999, "sample", 1))
    >>> r.rejected[:, 0].tolist()
    [False, False, False, True, False, False]
    """
    from .kalman import _UNSEEN, KalmanResult, _require_memory, check_estimates, check_finite

    y3, u3, batch = as_batch(model, y, u)
    n, p = model.n, model.p
    x03 = as_batch_state(x0, "x0", n, batch)
    P0 = as_covariance(P0, "P0", n)
    method = as_choice(method, "method", ("standard", "square_root"))
    store = as_choice(store, "store", ("all", "means"))
    if method != "standard":
        raise ShapeError("gate: the gate runs with method='standard' only, got method="
                         f"{method!r}; leave the gate out or use the standard form")
    nser, N, _ = y3.shape
    if model.time_varying:
        from .varying import _check_length

        _check_length(model, N)
    _require_memory(n, p, nser, N, store, shared=False)
    keep = store == "all"
    K = N if keep else 0
    xp = np.empty((nser, N + 1, n))
    xf = np.empty((nser, N, n))
    rejected = np.empty((nser, N, p), dtype=bool)
    innov = np.empty((nser, K, p))
    Pp = np.empty((nser, K + 1 if keep else 0, n, n))
    Pf = np.empty((nser, K, n, n))
    G = np.empty((nser, K, n, p))
    Re = np.empty((nser, K, p, p))
    loglik = np.empty(nser)
    mats = _matrices(model)
    by_component = gate.by == "component"

    def one(i: int) -> None:
        ui = u3[i if len(u3) > 1 else 0]
        xi = x03[i if len(x03) > 1 else 0]
        ll, failed = _gate_kernels.gated_pass(*mats, P0, y3[i], ui, xi, gate.thresholds,
                                              by_component, xp[i], xf[i], innov[i], Pp[i],
                                              Pf[i], G[i], Re[i], rejected[i])
        where = f" of series {i}" if batch else ""
        if failed >= 0:
            if keep:
                check_finite(Pp[i, 1:failed + 1], f"the predicted covariance P{where}", _UNSEEN)
            raise NumericalError(f"innovation covariance C P C' + R at sample {failed}{where} "
                                 "is not positive definite")
        if failed <= -2:
            raise NumericalError(
                f"the covariance recursion lost definiteness at sample {-2 - failed}{where}: a "
                "variance came out negative or below the round-off of the terms it is made of "
                "(a prior far larger than the noise, or an almost noise-free sensor)")
        loglik[i] = ll

    def block(b: slice) -> None:
        for i in range(b.start, b.stop):
            one(i)

    parallel.run_blocks(block, parallel.blocks(nser, N * max(1, n * n)))
    if keep:
        check_finite(Pp[:, 1:], "the predicted covariance P", _UNSEEN, axis=1)
    check_estimates(xp, loglik)

    def shaped(arr: np.ndarray) -> np.ndarray:
        return arr.reshape(*batch, *arr.shape[1:])

    return KalmanResult(
        predicted_means=shaped(xp),
        predicted_covariances=shaped(Pp) if keep else None,
        filtered_means=shaped(xf),
        filtered_covariances=shaped(Pf) if keep else None,
        gains=shaped(G) if keep else None,
        innovations=shaped(innov) if keep else None,
        innovation_covariances=shaped(Re) if keep else None,
        log_likelihood=float(loglik[0]) if not batch else loglik.reshape(batch),
        rejected=shaped(rejected),
    )


def gated_smoother(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any, gate: Any,
                   gate_by: Any) -> Any:
    """:func:`xhat.rts_smoother` with ``gate`` and ``gate_by`` (unchecked): the RTS pass over
    the gated filter, the rejected measurements missing for it too.

    A time-varying model's smoother runs over the record with the rejected entries set to
    NaN (its own gains), and its ``filter`` is the gated filter.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> y = np.full(6, 2.0); y[3] = 50.0
    >>> s = gated_smoother(xhat.tank(), y, np.ones(6), 10.0, 0.2, 0.999, "sample")
    >>> s.means.shape, int(s.filter.rejected.sum())
    ((7, 1), 1)
    """
    import dataclasses

    from . import smoother

    checked = as_gate(gate, gate_by, model.p)
    if checked is None:  # gate_by alone: checked, and nothing changes
        if model.time_varying:
            from . import varying

            return varying.rts_smoother(model, y, u, x0, P0)
        return smoother._smoothed(model, y, u, x0, P0)
    filt = gated_filter(model, y, u, x0, P0, checked)
    if model.time_varying:
        from . import varying

        y3 = np.array(as_batch(model, y, u)[0], dtype=float)
        y3[filt.rejected.reshape(y3.shape)] = np.nan
        masked = y3.reshape(filt.rejected.shape)
        return dataclasses.replace(varying.rts_smoother(model, masked, u, x0, P0), filter=filt)
    N = filt.filtered_means.shape[-2]
    smoother._memory.require(16.0 * (N + 1) * model.n**2, "y",
                             f"the smoother's gains and covariances of {N} samples",
                             "split the record")
    return smoother.smooth_filtered(model, filt, smoother._gains)


class StreamGate:
    """The gate of a stream (:class:`xhat.MovingHorizonEstimator`): the Kalman predictor
    covariance ``P(t|t-1)`` of the measurements accepted so far, which sizes the next
    innovation's gate. :meth:`test` decides without changing anything and :meth:`commit`
    keeps its decision, so that a failed update leaves the stream as it was.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> g = StreamGate(xhat.tank(), np.array([[0.2]]), as_gate(0.999, "sample", 1))
    >>> y, rejected, step = g.test(np.array([50.0]), np.array([1.0]), np.array([10.0]), 0)
    >>> bool(rejected[0]), bool(np.isnan(y[0]))
    (True, True)
    """

    def __init__(self, model: LinearModel, P0: np.ndarray, gate: Gate) -> None:
        n, p, m = model.n, model.p, model.m
        self.model, self.gate = model, gate
        self.P = np.array(P0, dtype=float)
        self._xp, self._xf = np.empty((2, n)), np.empty((1, n))
        self._innov = np.empty((0, p))
        self._Pf, self._G, self._Re = np.empty((1, n, n)), np.empty((1, n, p)), np.empty((1, p, p))
        self._y, self._u = np.empty((1, p)), np.empty((1, m))
        self._mats = None if model.time_varying else _matrices(model)

    def test(self, y: np.ndarray, u: np.ndarray, x: np.ndarray, t: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample t (``y`` (p,), ``u`` (m,)) against the prediction ``x`` (n,) of ``x[t]``:
        ``(y with its rejected entries NaN (a new array when any is), rejected (p,) bool, the
        next P)``."""
        model = self.model
        mats = self._mats if self._mats is not None else tuple(
            M[t:t + 1] if M.ndim == 3 else M[None]
            for M in (model.A, model.B, model.C, model.D, model.Qx, model.Ry, model.Sxy))
        self._y[0], self._u[0] = y, u
        Pp = np.empty((2, *self.P.shape))
        rejected = np.empty((1, model.p), dtype=bool)
        _, failed = _gate_kernels.gated_pass(*mats, self.P, self._y, self._u, x,
                                             self.gate.thresholds, self.gate.by == "component",
                                             self._xp, self._xf, self._innov, Pp, self._Pf,
                                             self._G, self._Re, rejected)
        if failed >= 0:
            raise NumericalError(f"the gate's innovation covariance at sample {t} is not "
                                 "positive definite")
        if failed <= -2:
            raise NumericalError(f"the gate's covariance recursion lost definiteness at sample "
                                 f"{t} (a prior far larger than the noise, or an almost "
                                 "noise-free sensor)")
        rejected = rejected[0]
        if rejected.any():
            y = np.where(rejected, np.nan, y)
        return y, rejected, Pp[1]

    def commit(self, P: np.ndarray) -> None:
        """Keep :meth:`test`'s next covariance."""
        self.P = P
