"""The moving horizon estimator's arrival cost ``|x_w[0] - xbar|^2_{P_arr^-1}``: the weight that
stands for everything before the window (see :mod:`xhat.mhe` for the three kinds).

``"fixed"`` and ``"steady"`` weigh every window alike, so their weight (and whether it is
singular) is decided once. ``"kalman"`` weighs the window starting at state s by the Kalman
predictor covariance ``P(s|s-1)``, run alongside the windows in :class:`KalmanArrival`; once
that recursion has converged the weight stops changing, and the full window's precomputed map
(:mod:`xhat._mhe_maps`) serves from then on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _filter_kernels, _kernels
from ._mhe_data import grown
from .batch import prior_weight
from .exceptions import NumericalError
from .model import LinearModel

KINDS = ("kalman", "steady", "fixed")


@dataclass(frozen=True, eq=False)
class ArrivalCost:
    """One estimator's arrival weights: ``prior`` (P0's) and, for ``"steady"``, the Riccati
    solution's, each as :func:`xhat.batch.prior_weight` gives it: ``(weight, equalities)``."""

    kind: str
    prior: tuple[np.ndarray, np.ndarray]
    steady: tuple[np.ndarray, np.ndarray] | None

    def weight(self, s: int, kalman: KalmanArrival | None) -> tuple[np.ndarray, np.ndarray]:
        """The arrival weight of a window starting at state ``s`` and its equalities
        ``E (x_s - xbar) = 0`` (none unless the arrival covariance is singular: a part of the
        state known exactly, as P0 = 0, Q = 0 or a singular A with noise through G make it);
        see :func:`xhat.batch.prior_weight`, cheap for a definite covariance."""
        if s == 0 or self.kind == "fixed":
            return self.prior
        if self.kind == "steady":
            return self.steady
        return prior_weight(kalman.at(s))

    def key(self, s: int, kalman: KalmanArrival | None) -> object:
        """What identifies the weight of the window starting at state ``s`` (equal keys: equal
        weights), for the full window's map."""
        if self.kind == "kalman":
            return kalman.at(s).tobytes()
        return self.kind

    def reusable(self, s: int, kalman: KalmanArrival | None, cov: tuple | None) -> bool:
        """Whether the full window starting at state s has an arrival weight worth a map:
        fixed weights, or a Kalman arrival covariance that has converged (``cov``: this
        step's :meth:`KalmanArrival.step`)."""
        if s == 0 or cov is None:
            return s > 0 or self.kind == "fixed"  # the prior weight: used once, unless fixed
        return kalman.holds(s, cov)


def arrival_cost(model: LinearModel, P0: np.ndarray, kind: str) -> ArrivalCost:
    """The arrival weights of an estimator of ``model`` with prior covariance ``P0`` (n, n).

    Examples
    --------
    >>> import numpy as np, xhat
    >>> cost = arrival_cost(xhat.tank(), np.array([[0.2]]), "fixed")
    >>> float(cost.weight(5, None)[0][0, 0])
    5.0
    """
    steady = None
    if kind == "steady":
        from .steady import steady_state

        steady = prior_weight(steady_state(model).P)
    return ArrivalCost(kind, prior_weight(P0), steady)


def _step(M: np.ndarray, t: int) -> np.ndarray:
    """Step t of a model matrix as the step kernels read it: (1, ., .), a view."""
    return M[None] if M.ndim == 2 else M[t:t + 1]


class KalmanArrival:
    """``P(t|t-1)`` for the last ``horizon + 1`` times, a ring that grows with the samples.

    Each matrix carries a version id: equal ids mean equal matrices, so a converged recursion
    is recognized without comparing them. :meth:`step` computes the next covariance without
    storing it and :meth:`commit` stores it, so that a failed update changes nothing.
    """

    __slots__ = ("P", "_full", "_work", "change", "converged", "horizon", "ids", "model",
                 "next_id")

    def __init__(self, model: LinearModel, P0: np.ndarray, horizon: int, cap: int) -> None:
        n, p = model.n, model.p
        self.model = model
        self.horizon = horizon
        self.P = np.zeros((cap, n, n))
        self.P[0] = P0
        self.ids = np.zeros(cap, dtype=np.int64)
        self.next_id = 1
        self.converged = False
        self.change = math.inf
        self._full = np.ones(p, dtype=bool)
        self._work = dict(Pp=np.empty((2, n, n)), Pf=np.empty((1, n, n)),
                          G=np.empty((1, n, p)), M=np.empty((1, n, p)),
                          Re=np.empty((1, p, p)), W=np.empty((1, p, p)), logdet=np.empty(1))

    def at(self, s: int) -> np.ndarray:
        """``P(s|s-1)``, for s among the last ``horizon + 1`` times."""
        return self.P[s % (self.horizon + 1)]

    def step(self, t: int, observed: np.ndarray | None) -> tuple:
        """``P(t+1|t)`` from ``P(t|t-1)``, not stored: ``(P, id, converged, change)``;
        ``observed``: sample t's observed outputs (p,) bool, None for all of them.

        The recursion counts as converged when the filter's own test says so: each entry's
        change, in the units of its own variances (``|dP_ij| / sqrt(P_ii P_jj)``), with the
        geometric tail of the changes still to come, is a few ulps. Then ``P`` is kept as it
        is (same id) until a measurement is missing.
        """
        Nw = self.horizon
        i = t % (Nw + 1)
        P_i = self.P[i]
        full = observed is None
        if self.converged and full:
            return P_i, int(self.ids[i]), True, self.change
        model = self.model
        w = self._work
        obs = (self._full if full else observed)[None]
        if model.time_varying:  # step t's matrices, (1, ., .) each; nothing converges
            _, failed = _filter_kernels.covariance_pass_steps(
                *(_step(M, t) for M in (model.A, model.C, model.Qx, model.Ry, model.Sxy)),
                P_i, obs, 0, 1, w["Pp"], w["Pf"], w["G"], w["M"], w["Re"], w["W"], w["logdet"])
        else:
            _, failed = _filter_kernels.covariance_pass(
                model.A, model.C, model.Qx, model.Ry, model.Sxy, P_i, obs, 0, 1,
                w["Pp"], w["Pf"], w["G"], w["M"], w["Re"], w["W"], w["logdet"])
        if failed >= 0:
            raise NumericalError(f"innovation covariance at sample {t} is not positive "
                                 "definite")
        if failed <= -2:  # the kernel stopped before writing P(t+1|t)
            raise NumericalError(f"the arrival covariance's recursion lost definiteness at "
                                 f"sample {t}: a variance came out negative or below the "
                                 "round-off of the terms it is made of (a prior far larger "
                                 "than the noise, or an almost noise-free sensor); use "
                                 "arrival='fixed'")
        P_new = w["Pp"][1].copy()
        if model.time_varying:
            return P_new, self.next_id, False, math.inf
        change = _kernels.relative_change(P_new, P_i)
        cycle = _kernels.relative_change(P_new, self.P[(t - 1) % (Nw + 1)]) if t > 0 \
            else math.inf
        if full and _kernels.settled(change, self.change, cycle):
            return P_i, int(self.ids[i]), True, change
        return P_new, self.next_id, False, change

    def commit(self, t: int, cov: tuple) -> None:
        """Store :meth:`step`'s ``cov`` as ``P(t+1|t)``."""
        j = (t + 1) % (self.horizon + 1)
        self.P[j] = cov[0]
        self.ids[j] = cov[1]
        if cov[1] == self.next_id:
            self.next_id += 1
        self.converged = cov[2]
        self.change = cov[3]

    def holds(self, s: int, cov: tuple) -> bool:
        """Whether the recursion has converged and state s's covariance is the converged one."""
        return cov[2] and int(self.ids[s % (self.horizon + 1)]) == cov[1]

    def settled(self, cov: tuple) -> bool:
        """Whether every covariance of the ring is the converged one: every later full window
        then has this arrival weight."""
        return cov[2] and bool(np.all(self.ids == cov[1]))

    def grow(self, size: int) -> None:
        """Room for ``size`` covariances."""
        self.P = grown(self.P, size)
        self.ids = grown(self.ids, size)
