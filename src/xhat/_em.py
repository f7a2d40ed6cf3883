"""The E-step of the noise fit: smoothed second moments of the noise from the RTS smoother.

The complete data are the prior state ``x[0]`` and the noise ``z[k] = [w[k]; v[k]]``
(Shumway and Stoffer 1982; with missing measurements, 2000): with G of full column rank,
``w[k] = G^+ (x[k+1] - A x[k] - B u[k])`` and ``v[k] = y[k] - C x[k] - D u[k] - H w[k]`` are
linear in the pair ``(x[k], x[k+1])``, whose posterior the smoother gives (the lag-one covariance
is ``J[k] P(k+1|N)``). A missing component of ``v[k]`` is no function of the states: given the
rest of ``z[k]`` it is Gaussian under the current parameters, which is where it enters.
The same statistics give the M-step (closed form) and, by Fisher's identity, the score.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _kernels
from .exceptions import ShapeError
from .kalman import _means as filter_means
from .kalman import check_estimates, covariance_sequence, expand, kalman_filter
from .model import LinearModel
from .priors import DiffusePrior
from .smoother import _gains, smooth_filtered

__all__ = ["Statistics", "expected_statistics", "structured"]


@dataclass(frozen=True)
class Statistics:
    """What one E-step gives: the log-likelihood of the observed data, ``sum_k E[z z' | Y]``
    over the ``steps`` noise samples, and the smoothed prior states of the series."""

    log_likelihood: float
    second_moment: np.ndarray  # (q+p, q+p)
    steps: int
    first_means: np.ndarray  # (S, n): x(0|N-1) of each series
    first_covariances: np.ndarray  # (S, n, n)
    # series whose last state noise w[N-1] the data say nothing about (S = 0 and H = 0): its
    # posterior is its prior N(0, Q) exactly, in ``second_moment`` once per such series
    free_last: int = 0
    # (S, N, p) bool: the measurements an outlier gate rejected (missing for the statistics)
    rejected: np.ndarray | None = None


def expected_statistics(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray,
                        P0: Any, *, diffuse: DiffusePrior | None = None,
                        gate: tuple[float, str] | None = None) -> Statistics:
    """The E-step over series ``y3`` (S, N, p) with inputs ``u3`` (1 or S, N, m), prior means
    ``x0`` (1 or S, n) and the prior covariance ``P0``.

    With ``diffuse`` the prior is flat on its states (P0 is then its ``P_star``): the
    log-likelihood is the diffuse one and the posterior that of the full-information problem
    with zero prior weight there. With ``gate=(level, by)`` the filter and smoother are the
    gated ones and a rejected measurement is a missing one here.
    """
    S, N, p = y3.shape
    n, q = model.n, model.q
    if diffuse is not None:
        loglik, xs, Ps, J = _diffuse_posterior(model, y3, u3, x0, diffuse)
        data, rejected = y3, None
    else:
        loglik, xs, Ps, J, rejected = _smoothed_posterior(model, y3, u3, x0, P0, gate)
        data = y3 if rejected is None else np.where(rejected, np.nan, y3)
    shared_u = u3.shape[0] == 1
    # (without noise inputs G = I and H = 0: no pseudo-inverse to take)
    Gp = np.linalg.pinv(model.G) if model.has_noise_inputs else np.eye(n)
    # z = L [x[k]; x[k+1]] + c[k]
    L = np.zeros((q + p, 2 * n))
    L[:q, :n] = -Gp @ model.A
    L[:q, n:] = Gp
    L[q:, :n] = -model.C
    if model.has_noise_inputs:
        L[q:] -= model.H @ L[:q]
    noise = np.empty((q + p, q + p))
    noise[:q, :q], noise[:q, q:], noise[q:, :q], noise[q:, q:] = \
        model.Q, model.S, model.S.T, model.R
    total = np.zeros((q + p, q + p))
    pair: np.ndarray | None = None  # (N, 2n, 2n) joint covariances, built only for gaps
    built = -1
    has_u = model.m > 0
    # the mean of z[k] = L [x[k]; x[k+1]] + [cw; cv] as matrix products into one array (the
    # measurements put in place by [0 I], not by a strided add into its columns)
    L1, L2 = np.ascontiguousarray(L[:, :n].T), np.ascontiguousarray(L[:, n:].T)
    place = np.zeros((p, q + p))
    place[:, q:] = np.eye(p)
    mean = np.empty((N, q + p))
    for s in range(S):
        g = s if len(Ps) > 1 else 0
        us = u3[0 if shared_u else s]
        observed = ~np.isnan(data[s])
        np.matmul(xs[s, :-1], L1, out=mean)
        mean += xs[s, 1:] @ L2
        mean += np.where(observed, data[s], 0.0) @ place
        if has_u:
            cw = -(us @ (Gp @ model.B).T)
            mean[:, :q] += cw
            mean[:, q:] -= us @ model.D.T + cw @ model.H.T
        if observed.all():  # only the sum over the steps is needed: no (N, 2n, 2n) array
            total += _pattern_moment(L, noise, _pair_sum(Ps[g], J[g]), mean,
                                     np.ones(q + p, bool))
            continue
        if built != g:
            cross = J[g] @ Ps[g, 1:]
            pair = np.empty((N, 2 * n, 2 * n)) if pair is None else pair
            pair[:, :n, :n] = Ps[g, :-1]
            pair[:, n:, n:] = Ps[g, 1:]
            pair[:, :n, n:] = cross
            pair[:, n:, :n] = np.swapaxes(cross, 1, 2)
            built = g
        assert pair is not None
        for rows, pattern in _patterns(observed):
            total += _pattern_moment(L, noise, pair[rows].sum(axis=0), mean[rows],
                                     np.concatenate([np.ones(q, bool), pattern]))
    free = S if not (np.any(model.S) or np.any(model.H)) else 0
    first = np.array(np.broadcast_to(Ps[:, 0], (S, n, n)))
    return Statistics(loglik, 0.5 * (total + total.T), S * N, xs[:, 0].copy(), first, free,
                      rejected)


# Up to this many states the lag-one sum is one product of the flattened sequences (faster for
# small n, where a (n, N n) x (N n, n) product has too little to do per call); beyond it, the
# flattened product's n^4 cost and memory lose (measured: 6x slower at n = 16).
_FLAT_PAIRS = 8


def _pair_sum(Ps: np.ndarray, J: np.ndarray) -> np.ndarray:
    """``sum_k Cov([x[k]; x[k+1]] | Y)`` from the smoothed covariances Ps (N+1, n, n) and the
    lag-one factors J (N, n, n), ``Cov(x[k], x[k+1] | Y) = J[k] Ps[k+1]``: matrix products
    over the steps (BLAS), not reductions of N small matrices."""
    N, n = J.shape[0], Ps.shape[1]
    flat = Ps.reshape(N + 1, n * n)
    ones = np.ones(N)
    if n <= _FLAT_PAIRS:
        # sum_k J[k] Ps[k+1]: M[(i, a), (b, j)] = sum_k J[k, i, a] Ps[k+1, b, j] by one product
        # of the flattened sequences (no copy), then its entries with a = b
        M = (J.reshape(N, n * n).T @ flat[1:]).reshape(n, n, n, n)
        c = np.einsum("iaaj->ij", M)
    else:
        # that product is O(N n^4) work and n^4 memory of which n^3 entries are read: one
        # (n, N n) x (N n, n) product instead, after one (N, n, n) copy of J, O(N n^3)
        c = np.ascontiguousarray(J.transpose(1, 0, 2)).reshape(n, N * n) @ \
            Ps[1:].reshape(N * n, n)
    out = np.empty((2 * n, 2 * n))
    out[:n, :n] = (ones @ flat[:-1]).reshape(n, n)
    out[n:, n:] = (ones @ flat[1:]).reshape(n, n)
    out[:n, n:] = c
    out[n:, :n] = c.T
    return out


def _smoothed_posterior(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray,
                        P0: Any, gate: tuple[float, str] | None
                        ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, Any]:
    """The RTS smoother's means (S, N+1, n), covariances and gains J (1 or S, ...), whose
    lag-one covariances are ``J[k] P(k+1|N)``, the log-likelihood and what a gate
    rejected."""
    S, N, _ = y3.shape
    n = model.n
    if gate is None and not model.time_varying and (S == 1 or not np.isnan(y3).any()):
        return _shared_posterior(model, y3, u3, x0, P0)
    shared_u = u3.shape[0] == 1
    options: dict[str, Any] = {} if gate is None else dict(gate=gate[0], gate_by=gate[1])
    filt = kalman_filter(model, y3, u3[0] if shared_u else u3,
                         x0=x0[0] if x0.shape[0] == 1 else x0, P0=P0, **options)
    gains: list[np.ndarray] = []

    def keep(m: LinearModel, innovations: np.ndarray, Pp: np.ndarray, Pf: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        J, Ps = _gains(m, innovations, Pp, Pf)
        gains.append(J)
        return J, Ps

    smooth = smooth_filtered(model, filt, keep)
    xs = smooth.means.reshape(S, N + 1, n)
    if len(gains) > 1:
        Ps = np.asarray(smooth.covariances).reshape(S, N + 1, n, n)
    else:
        Ps = np.asarray(smooth.covariances).reshape(-1, N + 1, n, n)[:1]
    rejected = None if filt.rejected is None else np.asarray(filt.rejected).reshape(y3.shape)
    return float(np.sum(filt.log_likelihood)), xs, Ps, np.stack(gains), rejected


def _shared_posterior(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray,
                      P0: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, None]:
    """``_smoothed_posterior`` of series sharing one covariance sequence (one series, or no
    gaps), from the filter's and smoother's own steps without their public entry points: a
    fit evaluates this dozens of times on inputs validated once, and the entry points'
    checks and the covariances the E-step does not read (gains, innovation covariances) cost
    more than the recursions. The same kernels, so the same bits (tested)."""
    S, N, p = y3.shape
    missing = np.isnan(y3[0])
    observed = ~missing if missing.any() else np.ones((0, p), dtype=bool)
    cov = covariance_sequence(model, P0, observed, N)
    means = filter_means(model, cov, y3, u3, x0, "all")
    Pp, Pf = expand(cov.Pp, N + 1), expand(cov.Pf, N)
    J, Ps = _gains(model, means["innov"][0], Pp, Pf)
    xs = np.empty((S, N + 1, model.n))
    _kernels.rts_means(J, means["xp"], means["xf"], xs)
    check_estimates(xs)
    return float(np.sum(means["loglik"])), xs, Ps[None], J[None], None


def _diffuse_posterior(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x0: np.ndarray,
                       prior: DiffusePrior
                       ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Under a flat prior on ``prior.states``: the diffuse log-likelihood (D&K 7.4) and the
    exact posterior, the full-information solve with zero prior weight on those states
    (:mod:`xhat.priors`), whose block LDL' factor gives the lag-one covariances
    ``Cov(x[k], x[k+1] | Y) = -Mk[k]' P(k+1|N)``: returned as ``J = -Mk'``, the factor
    that plays the smoother gain's part."""
    from . import batch as _batch
    from .priors import _require_determined
    from .priors import kalman_filter as diffuse_filter

    S, N, _ = y3.shape
    n = model.n
    shared_u, shared_x = u3.shape[0] == 1, x0.shape[0] == 1
    if not _batch._noise_definite(model):
        raise ShapeError("P0='diffuse' in fit_noise needs a definite joint noise covariance "
                         "[[Q, S], [S', R]] (its smoother is the full-information solve); "
                         "noise inputs G with fewer noises than states, or an exact "
                         "measurement, are not available with it yet: give a covariance P0")
    _require_determined(model, y3, u3, prior)
    filt = diffuse_filter(model, y3, u3[0] if shared_u else u3, x0[0] if shared_x else x0,
                          prior, "standard", "means")
    P0inv = prior.precision
    groups: dict[bytes, list[int]] = {}
    for s in range(S):
        groups.setdefault(np.isnan(y3[s]).tobytes(), []).append(s)
    xs = np.empty((S, N + 1, n))
    many = len(groups) > 1
    Ps = np.empty((S if many else 1, N + 1, n, n))
    J = np.empty((S if many else 1, N, n, n))
    for rows in groups.values():
        idx = np.array(rows)
        b, Mk = _batch._unconstrained(model, y3[idx], u3 if shared_u else u3[idx],
                                      x0 if shared_x else x0[idx], P0inv, mk=True)
        xs[idx] = b.means
        where = idx if many else [0]
        Ps[where] = b.covariances
        J[where] = -np.swapaxes(Mk, 1, 2)
    return float(np.sum(filt.log_likelihood)), xs, Ps, J


def _patterns(observed: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The steps (a mask) of each distinct pattern of observed components, with the pattern."""
    p = observed.shape[1]
    if p < 63:  # a pattern is a bit field: an integer sort, not a sort of rows
        codes = observed.astype(np.int64) @ (np.int64(1) << np.arange(p, dtype=np.int64))
        _, first, which = np.unique(codes, return_index=True, return_inverse=True)
        return [(which == i, observed[f]) for i, f in enumerate(first)]
    patterns, which = np.unique(observed, axis=0, return_inverse=True)
    which = which.reshape(-1)
    return [(which == i, pattern) for i, pattern in enumerate(patterns)]


def _pattern_moment(L: np.ndarray, noise: np.ndarray, pair_sum: np.ndarray, mean: np.ndarray,
                    known: np.ndarray) -> np.ndarray:
    """``sum E[z z']`` over the steps of one missing pattern: ``known`` marks the components of
    z that are functions of the states and data, the others are regressed on them under the
    current noise covariance."""
    a = np.flatnonzero(known)
    ma = mean[:, a]
    Ea = L[a] @ pair_sum @ L[a].T + ma.T @ ma
    if a.size == len(known):
        return Ea
    miss = np.flatnonzero(~known)
    # Gamma = noise[m, a] noise[a, a]^+ (a singular Q gives the regression on its range)
    Gamma = noise[np.ix_(miss, a)] @ np.linalg.pinv(noise[np.ix_(a, a)], hermitian=True)
    T = np.zeros((len(known), a.size))
    T[a, np.arange(a.size)] = 1.0
    T[miss] = Gamma
    out = T @ Ea @ T.T
    residual = noise[np.ix_(miss, miss)] - Gamma @ noise[np.ix_(a, miss)]
    out[np.ix_(miss, miss)] += len(mean) * residual
    return out


def structured(M: np.ndarray, base: np.ndarray, structure: str) -> np.ndarray:
    """The maximizer of ``-log|X| - tr(X^-1 M)`` over the structure: M itself ("full"), its
    diagonal ("diagonal"), or ``c base`` with ``c = tr(base^+ M) / rank(base)`` ("scalar")."""
    M = 0.5 * (M + M.T)
    if structure == "diagonal":
        return np.diag(np.diag(M))
    if structure == "scalar":
        return scalar_multiple(M, base) * base
    return M


def scalar_multiple(M: np.ndarray, base: np.ndarray) -> float:
    """``tr(base^+ M) / rank(base)``: the multiple of ``base`` nearest M in likelihood."""
    pinv = np.linalg.pinv(base, hermitian=True)
    rank = round(float(np.trace(pinv @ base)))
    return float(np.trace(pinv @ M)) / max(rank, 1)
