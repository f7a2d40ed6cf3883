"""Uninformative (diffuse) and stationary priors on ``x[0]``.

Every public estimator that takes ``P0`` accepts, besides a covariance matrix:

- ``P0="stationary"``: the stationary covariance of a stable model, the solution of
  ``P = A P A' + Qx``; ``x0`` defaults to the stationary mean.
- ``P0="diffuse"``: an uninformative prior, ``P0 = P_star + kappa P_inf`` with
  ``kappa -> infinity`` (Koopman 1997; Durbin and Koopman, *Time Series Analysis by State Space
  Methods*, 2nd ed., 2012, sections 5.2-5.3 and 7.2). Every state is diffuse and ``x0`` is
  ignored (it may be omitted). ``P0=Diffuse(states=[...], P_star=...)`` makes only some states
  diffuse, the others having the prior mean ``x0`` and covariance ``P_star``.

The filter runs the exact diffuse recursions (observation by observation, the univariate form
of Koopman and Durbin 2000, which needs no case split on a singular ``F_inf``) for the few steps
until ``P_inf`` vanishes, in numpy, then hands the mean and ``P_star`` of that step to the
compiled filter. The log-likelihood is the diffuse log-likelihood of D&K eq. (7.4): a step
whose observation sees the diffuse part contributes ``log|F_inf|`` (with ``P_inf`` the
identity on the diffuse states) instead of ``log|F| + v' F^-1 v``; the ``log 2 pi`` of every
observed measurement is kept, as in (7.4) (statsmodels' ``llf`` drops it for the diffuse
steps: its ``llf_obs.sum()`` is the same number).

The smoother and the full-information estimate under a diffuse prior solve the
full-information problem with no prior term on the diffuse directions (the block-tridiagonal
normal equations with a zero prior weight there): its minimizer and inverse Hessian are the
posterior means and covariances under the flat prior, which is what the exact diffuse smoother
(D&K 5.3) computes, the ``kappa -> infinity`` limit of the RTS smoother (each RTS smoother is
the full-information solution with prior weight ``1/kappa``, and the solution is continuous in
that weight while the Hessian stays definite). That needs the record to determine ``x[0]``,
which is checked (and refused with a message naming the undetermined states otherwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from ._validate import as_batch, as_batch_state, as_covariance, as_real_array
from .exceptions import DataError, NotDetectableError, NumericalError, ShapeError
from .model import LinearModel

__all__ = ["Diffuse", "DiffusePrior", "resolve_prior", "stationary_covariance"]

# A diffuse direction counts as seen by a measurement when its loading, against the largest it
# could have for the same row and the same diffuse factor (Cauchy-Schwarz), exceeds this: a
# ratio, free of the units of the states and outputs. Round-off leaves ratios near eps.
_SEEN_RTOL = 1e-9
# A stable model: spectral radius below 1 by more than this (moduli are free of units).
_STABLE_MARGIN = 1e-8


@dataclass(frozen=True, eq=False)
class Diffuse:
    """A partially (or wholly) diffuse prior on ``x[0]``, for ``P0=``.

    Attributes
    ----------
    states : sequence of int, optional
        The diffuse states (all when omitted, the same as ``P0="diffuse"``).
    P_star : (n, n) array_like, optional
        Prior covariance of the other states, around ``x0`` (zero when omitted: known exactly).
        Its rows and columns of diffuse states are ignored: the limit ``kappa -> infinity``
        leaves the other states with their marginal prior, whatever the cross terms.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.priors import Diffuse
    >>> A = np.array([[1.0, 1.0], [0.0, 0.9]])
    >>> m = xhat.LinearModel(A, np.zeros((2, 1)), [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    >>> y = np.array([1.0, 2.0, 2.5, 3.0])
    >>> r = xhat.kalman_filter(m, y, x0=[0.0, 0.5], P0=Diffuse(states=[0], P_star=np.eye(2)))
    >>> float(r.filtered_means[0, 0])
    1.0
    """

    states: Any = None
    P_star: Any = None


@dataclass(frozen=True, eq=False)
class DiffusePrior:
    """A resolved diffuse prior: ``P0 = P_star + kappa E E'``, kappa -> infinity.

    Attributes
    ----------
    E : (n, r) array
        Columns of the identity selecting the diffuse states.
    P_star : (n, n) array
        Covariance of the other states (zero rows and columns for the diffuse ones).
    states : (r,) int array
        The diffuse states' indices.
    """

    E: np.ndarray
    P_star: np.ndarray
    states: np.ndarray

    @property
    def precision(self) -> np.ndarray:
        """The prior weight of ``x[0] - x0`` in the limit: zero on the diffuse states, the
        inverse of ``P_star``'s block on the others (ShapeError when that block is singular).

        Examples
        --------
        >>> import numpy as np, xhat
        >>> m = xhat.tank()
        >>> xhat.priors.resolve_prior(m, None, "diffuse")[2].precision
        array([[0.]])
        """
        n = len(self.P_star)
        keep = np.setdiff1d(np.arange(n), self.states)
        W = np.zeros((n, n))
        if keep.size:
            block = self.P_star[np.ix_(keep, keep)]
            try:
                chol = np.linalg.cholesky(block)
            except np.linalg.LinAlgError:
                raise ShapeError("P0: the P_star of a partially diffuse prior must be positive "
                                 "definite on the states that are not diffuse "
                                 f"({keep.tolist()}) for the smoother and the full-information "
                                 "estimate") from None
            inv = scipy.linalg.cho_solve((chol, True), np.eye(keep.size))
            W[np.ix_(keep, keep)] = 0.5 * (inv + inv.T)
        return W


def stationary_covariance(model: LinearModel) -> np.ndarray:
    """The stationary covariance of a stable model: ``P = A P A' + Qx``.

    Parameters
    ----------
    model : LinearModel
        Time-invariant, with every eigenvalue of A inside the unit circle.

    Returns
    -------
    (n, n) array

    Raises
    ------
    NotDetectableError
        A has an eigenvalue on or outside the unit circle: no stationary distribution.

    Examples
    --------
    >>> import xhat
    >>> m = xhat.tank()
    >>> P = xhat.priors.stationary_covariance(m)
    >>> bool(abs(P[0, 0] - (m.A[0, 0] ** 2 * P[0, 0] + m.Qx[0, 0])) < 1e-9 * P[0, 0])
    True
    """
    _time_invariant(model, "stationary")
    moduli = np.abs(np.linalg.eigvals(model.A))
    rho = float(moduli.max()) if moduli.size else 0.0
    if rho >= 1.0 - _STABLE_MARGIN:
        raise NotDetectableError(
            f"P0='stationary': the model has no stationary distribution: A has an eigenvalue "
            f"of modulus {rho:.12g}, which is not below 1 (a stable A is required); use "
            "P0='diffuse' for non-stationary states")
    P = scipy.linalg.solve_discrete_lyapunov(model.A, model.Qx)
    return 0.5 * (P + P.T)


def resolve_prior(model: LinearModel, x0: Any, P0: Any, y: Any = None, u: Any = None
                  ) -> tuple[Any, Any, DiffusePrior | None]:
    """Turn the ``P0`` any public estimator accepts into a prior mean, a covariance and,
    for a diffuse prior, its description.

    Parameters
    ----------
    model : LinearModel
    x0 : (n,) or (..., n) array_like or None
        Prior mean; may be None for ``P0="diffuse"`` and ``P0="stationary"``.
    P0 : (n, n) array_like, "diffuse", "stationary" or Diffuse
    y : array_like, optional
        The record (unused today; kept so that callers pass what a prior may depend on).
    u : (..., N, m) array_like, optional
        The inputs: a stationary prior's default mean is the equilibrium
        ``(I - A)^-1 B u[0]`` of the first input.

    Returns
    -------
    x0, P0, diffuse
        For a covariance P0: ``x0`` and ``P0`` unchanged (validated by the estimator) and
        ``diffuse=None``. For "stationary": the stationary mean (or the given x0) and the
        Lyapunov solution. For a diffuse prior: the mean (zero on diffuse states), ``P_star``
        and the :class:`DiffusePrior`.

    Examples
    --------
    >>> import xhat
    >>> x0, P0, d = xhat.priors.resolve_prior(xhat.tank(), None, "stationary")
    >>> x0, d is None
    (array([0.]), True)
    """
    n = model.n
    if isinstance(P0, str):
        kind = P0.strip().lower()
        if kind == "stationary":
            P = stationary_covariance(model)
            return (_stationary_mean(model, u) if x0 is None else x0), P, None
        if kind == "diffuse":
            _time_invariant(model, "diffuse")
            prior = DiffusePrior(np.eye(n), np.zeros((n, n)), np.arange(n))
            return np.zeros(n), prior.P_star, prior
        raise ShapeError(f"P0: expected a covariance matrix, 'diffuse', 'stationary' or "
                         f"xhat.priors.Diffuse, got the string {P0!r}")
    if isinstance(P0, Diffuse):
        _time_invariant(model, "diffuse")
        states = _states(P0.states, n)
        keep = np.setdiff1d(np.arange(n), states)
        P_star = np.zeros((n, n)) if P0.P_star is None else \
            as_covariance(P0.P_star, "P0.P_star", n).copy()
        P_star[states, :] = 0.0
        P_star[:, states] = 0.0
        if keep.size and x0 is None:
            raise ShapeError(f"x0: a partially diffuse prior needs the prior mean of the states "
                             f"that are not diffuse ({keep.tolist()}); got None")
        if x0 is None:
            x0 = np.zeros(n)
        else:
            x0 = np.array(as_real_array(x0, "x0"), dtype=float)
            if x0.ndim == 0:
                x0 = x0.reshape(1)
            if x0.shape[-1:] != (n,):
                raise ShapeError(f"Incompatible dimensions of x0: expected ({n},) or (..., {n})"
                                 f" but found {x0.shape}")
            x0[..., states] = 0.0
        return x0, P_star, DiffusePrior(np.eye(n)[:, states], P_star, states)
    if x0 is None:
        raise ShapeError("x0: the prior mean of x[0] is required with a covariance P0 (only "
                         "P0='diffuse' or 'stationary' supply one); got None")
    return x0, P0, None


def _time_invariant(model: LinearModel, kind: str) -> None:
    if model.time_varying:
        raise ShapeError(f"P0={kind!r} is not available for a time-varying model yet: give a "
                         "covariance matrix")


def _states(states: Any, n: int) -> np.ndarray:
    if states is None:
        return np.arange(n)
    arr = np.atleast_1d(np.asarray(states))
    if arr.dtype == bool and arr.shape == (n,):
        arr = np.flatnonzero(arr)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer) or arr.size == 0:
        raise ShapeError(f"P0.states: expected a non-empty sequence of state indices, got "
                         f"{states!r}")
    if (arr < -n).any() or (arr >= n).any():
        raise ShapeError(f"P0.states: indices must lie in 0 .. {n - 1}, got {arr.tolist()}")
    arr = np.mod(arr, n)
    if len(set(arr.tolist())) != arr.size:
        raise ShapeError(f"P0.states: repeated state indices in {np.asarray(states).tolist()}")
    return np.sort(arr)


def _stationary_mean(model: LinearModel, u: Any) -> np.ndarray:
    if u is None or not np.any(model.B):
        return np.zeros(model.n)
    first = np.asarray(u, dtype=float)
    first = first.reshape(-1, model.m) if first.ndim <= 1 else first[..., 0, :]
    first = first[0] if first.ndim == 2 and np.asarray(u).ndim <= 2 else first
    return np.linalg.solve(np.eye(model.n) - model.A, (first @ model.B.T).T).T


# --- the exact diffuse filter ----------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _DiffuseSteps:
    """The first ``d`` steps of the filter under a diffuse prior, for S series sharing their
    observation pattern; ``Z`` (n, r) is the factor of ``P_inf`` at step d (r = 0 once it has
    vanished); ``lost`` (r0, k) are directions of the diffuse coordinates of x[0] that the
    model forgot (A maps them to zero unseen): the record can never determine them."""

    d: int
    xp: np.ndarray  # (S, d+1, n): x(k|k-1), row d the hand-off mean
    xf: np.ndarray  # (S, d, n)
    Pp: np.ndarray  # (d+1, n, n): P_star, inf where P_inf is nonzero
    Pf: np.ndarray  # (d, n, n)
    G: np.ndarray  # (d, n, p)
    innov: np.ndarray  # (S, d, p)
    Re: np.ndarray  # (d, p, p)
    loglik: np.ndarray  # (S,)
    P_star: np.ndarray  # (n, n) at step d
    Z: np.ndarray
    V: np.ndarray  # (r0, r): the still-undetermined diffuse coordinates of x[0]
    lost: np.ndarray


def _compress(Z: np.ndarray, V: np.ndarray, before: float, lost: list[np.ndarray]
              ) -> tuple[np.ndarray, np.ndarray]:
    """Drop the columns of Z that the transition mapped to (round-off of) zero."""
    if not Z.shape[1]:
        return Z, V
    U, s, Wt = np.linalg.svd(Z, full_matrices=False)
    keep = s > (Z.shape[0] * np.finfo(float).eps) * before
    if keep.all():
        return Z, V
    lost.append(V @ Wt[~keep].T)
    return U[:, keep] * s[keep], V @ Wt[keep].T


def _diffuse_steps(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x03: np.ndarray,
                   prior: DiffusePrior, *, stop: bool = True) -> _DiffuseSteps:
    """Run the exact diffuse recursion (univariate form) until P_inf vanishes (or the end)."""
    S, N, p = y3.shape
    n = model.n
    A, B, C, D = model.A, model.B, model.C, model.D
    Qx, Ry, Sxy = model.Qx, model.Ry, model.Sxy
    Z = prior.E.copy()
    V = np.eye(Z.shape[1])
    lost: list[np.ndarray] = []
    Ps = prior.P_star.copy()
    x = np.broadcast_to(x03, (S, n)).copy()
    xp, xf, Pp, Pf, G, innov, Re = [], [], [], [], [], [], []
    loglik = np.zeros(S)
    obs_all = ~np.isnan(y3[0])
    k = 0
    while k < N and (Z.shape[1] or not stop):
        uk = u3[:, k] if len(u3) > 1 else np.broadcast_to(u3[0, k], (S, u3.shape[-1]))
        o = np.flatnonzero(obs_all[k])
        xp.append(x.copy())
        Pp.append(_shown(Ps, Z))
        e = np.full((S, p), np.nan)
        F = np.zeros((p, p))
        gain = np.zeros((n, p))
        if o.size:
            Ro = Ry[np.ix_(o, o)]
            try:
                Lc = np.linalg.cholesky(Ro)
            except np.linalg.LinAlgError:
                raise NumericalError(
                    f"P0='diffuse': the measurement noise covariance of the outputs observed at "
                    f"sample {k} ({o.tolist()}) is not positive definite; the exact diffuse "
                    "filter needs it definite") from None
            Co = C[o]
            resid = y3[:, k][:, o] - uk @ D[o].T  # y_o - D_o u
            e[:, o] = resid - x @ Co.T
            F[np.ix_(o, o)] = Co @ Ps @ Co.T + Ro
            Finf = Co @ Z @ Z.T @ Co.T
            F[np.ix_(o, o)] = np.where(Finf != 0.0, np.inf, F[np.ix_(o, o)])
            Ct = scipy.linalg.solve_triangular(Lc, Co, lower=True)
            yt = scipy.linalg.solve_triangular(Lc, resid.T, lower=True).T
            loglik -= 0.5 * (o.size * math.log(2.0 * math.pi)
                             + 2.0 * float(np.log(np.diag(Lc)).sum()))
            Kt = np.zeros((n, o.size))  # d x(k|k) / d yt, for the reported gain
            for i in range(o.size):
                c = Ct[i]
                v = yt[:, i] - x @ c
                Ms = Ps @ c
                Fs = float(c @ Ms) + 1.0
                z = Z.T @ c
                bound = float(np.abs(c) @ np.linalg.norm(Z, axis=1)) if Z.shape[1] else 0.0
                unit = np.zeros(o.size)
                unit[i] = 1.0
                if Z.shape[1] and float(np.linalg.norm(z)) > _SEEN_RTOL * bound:
                    Minf = Z @ z
                    Finf_i = float(z @ z)
                    kvec = Minf / Finf_i
                    x += v[:, None] * kvec[None, :]
                    Ps = (Ps - (np.outer(Ms, kvec) + np.outer(kvec, Ms))
                          + np.outer(kvec, kvec) * Fs)
                    loglik -= 0.5 * math.log(Finf_i)
                    # the direction z of the diffuse coordinates is now determined
                    H = np.linalg.qr(z[:, None], mode="complete")[0][:, 1:]
                    Z, V = Z @ H, V @ H
                else:
                    kvec = Ms / Fs
                    x += v[:, None] * kvec[None, :]
                    Ps = Ps - np.outer(Ms, Ms) / Fs
                    loglik -= 0.5 * (math.log(Fs) + v * v / Fs)
                Kt += np.outer(kvec, unit - c @ Kt)
                Ps = 0.5 * (Ps + Ps.T)
            Kf = scipy.linalg.solve_triangular(Lc, Kt.T, lower=True, trans="T").T  # d/d y_o
            SR = scipy.linalg.cho_solve((Lc, True), Sxy[:, o].T).T  # S_o R_oo^-1
            Abar = A - SR @ Co
            gain[:, o] = Abar @ Kf + SR
        else:
            SR = np.zeros((n, 0))
            Abar = A
            resid = np.zeros((S, 0))
        xf.append(x.copy())
        Pf.append(_shown(Ps, Z))
        G.append(gain)
        innov.append(e)
        Re.append(F)
        # x(k+1|k) = A x(k|k) + B u + S_o R^-1 (y_o - D_o u - C_o x(k|k)): the noise w split
        # into its part correlated with v_o and an independent rest
        x = x @ Abar.T + uk @ B.T + resid @ SR.T
        Ps = Abar @ Ps @ Abar.T + Qx - SR @ Sxy[:, o].T if o.size else A @ Ps @ A.T + Qx
        Ps = 0.5 * (Ps + Ps.T)
        if Z.shape[1]:
            before = float(np.linalg.norm(Abar, 2) * np.linalg.norm(Z, 2))
            Z, V = _compress(Abar @ Z, V, before, lost)
        k += 1
    xp.append(x.copy())
    Pp.append(_shown(Ps, Z))

    def stack(items: list[np.ndarray], shape: tuple[int, ...], axis: int = 0) -> np.ndarray:
        return np.stack(items, axis=axis) if items else np.empty(shape)

    return _DiffuseSteps(
        k, stack(xp, (S, 0, n), 1), stack(xf, (S, 0, n), 1), stack(Pp, (0, n, n)),
        stack(Pf, (0, n, n)), stack(G, (0, n, p)), stack(innov, (S, 0, p), 1),
        stack(Re, (0, p, p)), loglik, Ps, Z, V,
        np.hstack(lost) if lost else np.empty((prior.E.shape[1], 0)))


def _shown(Ps: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """The covariance as reported: P_star, infinite wherever P_inf = Z Z' is nonzero."""
    if not Z.shape[1]:
        return Ps.copy()
    return np.where(Z @ Z.T != 0.0, np.inf, Ps)


def kalman_filter(model: LinearModel, y: Any, u: Any, x0: Any, prior: DiffusePrior,
                  method: str, store: str) -> Any:
    """The filter under a diffuse prior (see the module's docstring): the exact diffuse
    steps, then the compiled filter from the step where P_inf vanished. Covariances of the
    diffuse steps are infinite in the directions the data have not yet determined."""
    from .kalman import _stack

    y3, u3, batch = as_batch(model, y, u)
    x03 = as_batch_state(x0, "x0", model.n, batch)
    if store not in ("all", "means"):
        from ._validate import as_choice

        store = as_choice(store, "store", ("all", "means"))
    nser = y3.shape[0]
    missing = np.isnan(y3).any()
    if nser > 1 and missing:  # different gaps, different covariances: one series at a time
        runs = [_one_pattern(model, y3[i:i + 1], u3[i:i + 1] if len(u3) > 1 else u3,
                             x03[min(i, len(x03) - 1)][None], prior, method, store, ())
                for i in range(nser)]
        return _stack(runs, batch)
    return _one_pattern(model, y3, u3, x03, prior, method, store, batch)


def _one_pattern(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x03: np.ndarray,
                 prior: DiffusePrior, method: str, store: str, batch: tuple[int, ...]) -> Any:
    from .kalman import KalmanResult, _kalman_filter, check_estimates

    S, N, _ = y3.shape
    steps = _diffuse_steps(model, y3, u3, x03, prior)
    d = steps.d
    keep = store == "all"
    if d < N:
        tail_u = u3[:, d:] if len(u3) > 1 else u3[0, d:]
        if batch or S > 1:
            tail = _kalman_filter(model, y3[:, d:], tail_u, steps.xp[:, -1], steps.P_star,
                                  method, store)
        else:
            tail = _kalman_filter(model, y3[0, d:], tail_u, steps.xp[0, -1], steps.P_star,
                                  method, store)

        def series(arr: np.ndarray | None) -> np.ndarray:
            return np.asarray(arr).reshape(S, *np.shape(arr)[np.ndim(arr) - 2:])

        def first(arr: np.ndarray | None, dims: int) -> np.ndarray:
            a = np.asarray(arr)
            return a.reshape(-1, *a.shape[a.ndim - dims:])[0]

        xp = np.concatenate([steps.xp[:, :d], series(tail.predicted_means)], axis=1)
        xf = np.concatenate([steps.xf, series(tail.filtered_means)], axis=1)
        loglik = steps.loglik + np.asarray(tail.log_likelihood).reshape(S)
        if keep:
            Pp = np.concatenate([steps.Pp[:d], first(tail.predicted_covariances, 3)])
            Pf = np.concatenate([steps.Pf, first(tail.filtered_covariances, 3)])
            G = np.concatenate([steps.G, first(tail.gains, 3)])
            Re = np.concatenate([steps.Re, first(tail.innovation_covariances, 3)])
            innov = np.concatenate([steps.innov, series(tail.innovations)], axis=1)
    else:
        xp, xf, loglik = steps.xp, steps.xf, steps.loglik
        Pp, Pf, G, Re, innov = steps.Pp, steps.Pf, steps.G, steps.Re, steps.innov
        check_estimates(xp, loglik)

    def shaped(arr: np.ndarray) -> np.ndarray:
        return arr.reshape(*batch, *arr.shape[1:]) if batch else arr[0]

    def shared(arr: np.ndarray) -> np.ndarray:
        return np.broadcast_to(arr, (*batch, *arr.shape)) if batch else arr

    return KalmanResult(
        predicted_means=shaped(xp), filtered_means=shaped(xf),
        predicted_covariances=shared(Pp) if keep else None,
        filtered_covariances=shared(Pf) if keep else None,
        gains=shared(G) if keep else None,
        innovations=shaped(innov) if keep else None,
        innovation_covariances=shared(Re) if keep else None,
        log_likelihood=float(loglik[0]) if not batch else loglik.reshape(batch))


# --- smoother and full information ---------------------------------------------------------

def _require_determined(model: LinearModel, y3: np.ndarray, u3: np.ndarray,
                        prior: DiffusePrior) -> None:
    """Refuse a record that leaves some diffuse direction of x[0] undetermined."""
    patterns = {np.isnan(y).tobytes(): i for i, y in enumerate(y3)}
    for i in patterns.values():
        steps = _diffuse_steps(model, y3[i:i + 1], u3[:1] * 0.0 if len(u3) else u3,
                               np.zeros((1, model.n)), prior)
        free = np.hstack([steps.lost, steps.V]) if steps.V.size or steps.lost.size else None
        if free is not None and free.shape[1]:
            # a basis of the free directions of x[0], in the state coordinates
            basis = prior.E @ free
            states = np.flatnonzero(np.abs(basis).max(axis=1) > _SEEN_RTOL *
                                    np.abs(basis).max()).tolist()
            where = f" (series {i})" if len(y3) > 1 else ""
            raise DataError(
                f"y: the record{where} does not determine x[0] under the diffuse prior: "
                f"{free.shape[1]} direction(s) of the initial state, involving states "
                f"{states}, are not observable over its {y3.shape[1]} samples (with its gaps); "
                "give a longer record or a proper prior (a covariance P0, or "
                "xhat.priors.Diffuse on fewer states)")


def batch_estimate(model: LinearModel, y: Any, u: Any, x0: Any, prior: DiffusePrior,
                   constraints: Any) -> Any:
    """The full-information estimate with no prior term on the diffuse directions: exact."""
    from . import batch as _batch
    from .constraints import Constraints

    y3, u3, shape = as_batch(model, y, u)
    x03 = as_batch_state(x0, "x0", model.n, shape)
    if constraints is not None and not isinstance(constraints, Constraints):
        raise ShapeError(f"constraints: expected xhat.Constraints, got "
                         f"{type(constraints).__name__}")
    if not _batch._noise_definite(model):
        raise ShapeError("P0='diffuse' with a singular joint noise covariance [[Q, S], [S', R]] "
                         "(noise inputs G with fewer noises than states, or an exact "
                         "measurement) is not available for the smoother and the "
                         "full-information estimate yet; the filter accepts it")
    _require_determined(model, y3, u3, prior)
    P0inv = prior.precision
    constrained = constraints is not None and not constraints.is_empty
    none = np.zeros((0, model.n))
    if not constrained and not (np.isnan(y3).any() and len(y3) > 1):
        return _batch._reshape(_solve(_batch, model, y3, u3, x03, P0inv), shape)
    runs = []
    for i in range(len(y3)):
        yi, ui = y3[i:i + 1], u3[i:i + 1] if len(u3) > 1 else u3
        xi = x03[i:i + 1] if len(x03) > 1 else x03
        runs.append(_batch._constrained(model, yi[0], ui[0], xi[0], P0inv, none, constraints)
                    if constrained else _solve(_batch, model, yi, ui, xi, P0inv))
    return _batch._reshape(_batch._stack(runs), shape)


def _solve(_batch: Any, model: LinearModel, y3: np.ndarray, u3: np.ndarray, x03: np.ndarray,
           P0inv: np.ndarray) -> Any:
    try:
        return _batch._unconstrained(model, y3, u3, x03, P0inv)
    except NumericalError as err:  # determined, yet too ill-conditioned to factor
        raise NumericalError(f"P0='diffuse': {err}") from None


def rts_smoother(model: LinearModel, y: Any, u: Any, x0: Any, prior: DiffusePrior) -> Any:
    """Smoothed means and covariances under a diffuse prior (the exact full-information
    posterior, see the module's docstring), with the diffuse filter's result."""
    from .smoother import SmootherResult

    filt = kalman_filter(model, y, u, x0, prior, "standard", "all")
    b = batch_estimate(model, y, u, x0, prior, None)
    return SmootherResult(b.means, b.covariances, filt)
