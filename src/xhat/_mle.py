"""The parameters of a noise fit, their score by Fisher's identity, direct maximum likelihood
and the standard errors from the observed information.

Three coordinate systems for the same parameters, block by block (Q, R, or the joint
``[[Q, S], [S', R]]`` when S is fitted, then x0, P0):

* the parameter dict: ``{"Q": (q, q), "R": (p, p), "S": (q, p), "x0": (1 or S, n),
  "P0": (n, n)}``, what the model and the filter read;
* natural: the free entries (upper triangle of a full covariance, the diagonal of a diagonal
  one, the multiple c of a scalar one, every entry of S and x0), where the standard errors are;
* unconstrained: a Cholesky factor with log diagonal, log variances, log c, in which the
  optimizer moves and every point is a valid covariance.

The score is the gradient of the EM Q-function at the current parameters (Fisher's identity),
``dl/dSigma = -(N Sigma^-1 - Sigma^-1 M Sigma^-1) / 2`` with ``M = sum E[z z' | Y]``; no finite
differences of the likelihood.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from ._em import Statistics, scalar_multiple
from .exceptions import NumericalError, XhatError, XhatWarning

__all__ = ["Blocks", "maximize", "q_function", "score_matrices", "standard_errors"]


@dataclass(frozen=True)
class Blocks:
    """Which parameters are free and how: ``structure`` per fitted name, the given matrices
    (``base``, what "scalar" multiplies), the sizes q and p."""

    fit: tuple[str, ...]
    structure: dict[str, str]
    base: dict[str, np.ndarray]
    q: int
    p: int
    # (A, G) of a stationary prior: P0 = A P0 A' + G Q G' moves with Q
    lyapunov: tuple[np.ndarray, np.ndarray] | None = None
    # a nonzero cross-covariance held fixed: Q and R then enter the likelihood through the
    # joint covariance [[Q, S], [S', R]], not one by one
    coupled: bool = False

    @property
    def joint(self) -> bool:
        return "S" in self.fit

    def prior(self, params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``params`` with P0 the stationary covariance of their Q (unchanged without a
        stationary prior)."""
        if self.lyapunov is None:
            return params
        A, G = self.lyapunov
        P = scipy.linalg.solve_discrete_lyapunov(A, G @ params["Q"] @ G.T)
        return {**params, "P0": 0.5 * (P + P.T)}

    def names(self) -> list[str]:
        return [name for name in ("Q", "R", "S", "x0", "P0") if name in self.fit]


def score_matrices(blocks: Blocks, stats: Statistics, params: dict[str, np.ndarray]
                   ) -> dict[str, np.ndarray]:
    """``dl/dX`` for every fitted X, symmetric for a covariance (``dl = tr(G dX)`` over
    symmetric dX), by Fisher's identity from the E-step's statistics."""
    q, N, M = blocks.q, stats.steps, stats.second_moment
    out: dict[str, np.ndarray] = {}
    if blocks.joint or blocks.coupled:
        G = _gaussian_score(np.block([[params["Q"], params["S"]],
                                      [params["S"].T, params["R"]]]), M, N)
        scores = dict(Q=G[:q, :q], R=G[q:, q:], S=2.0 * G[:q, q:])
        out.update({k: v for k, v in scores.items() if k in blocks.fit})
    else:
        if "Q" in blocks.fit:
            out["Q"] = _gaussian_score(params["Q"], M[:q, :q], N)
        if "R" in blocks.fit:
            out["R"] = _gaussian_score(params["R"], M[q:, q:], N)
    if blocks.lyapunov is not None and "Q" in out:
        # P0 = A P0 A' + G Q G': dl = tr(F dP0) = tr(G' X G dQ) with X = A' X A + F
        A, Gn = blocks.lyapunov
        X = scipy.linalg.solve_discrete_lyapunov(A.T, _prior_score(stats, params))
        out["Q"] = out["Q"] + Gn.T @ (0.5 * (X + X.T)) @ Gn
    if "x0" in blocks.fit or "P0" in blocks.fit:
        P0 = params["P0"]
        Pinv = np.linalg.pinv(P0, hermitian=True)
        d = stats.first_means - params["x0"]
        if "x0" in blocks.fit:
            out["x0"] = Pinv @ d.sum(axis=0)
        if "P0" in blocks.fit:
            E0 = stats.first_covariances.sum(axis=0) + d.T @ d
            out["P0"] = -0.5 * (len(d) * Pinv - Pinv @ E0 @ Pinv)
    return out


def _prior_score(stats: Statistics, params: dict[str, np.ndarray]) -> np.ndarray:
    """``dl/dP0`` (symmetric) by Fisher's identity."""
    Pinv = np.linalg.pinv(params["P0"], hermitian=True)
    d = stats.first_means - params["x0"]
    E0 = stats.first_covariances.sum(axis=0) + d.T @ d
    return -0.5 * (len(d) * Pinv - Pinv @ E0 @ Pinv)


def q_function(blocks: Blocks, stats: Statistics, params: dict[str, np.ndarray]) -> float:
    """The EM Q-function ``E[log p(x0, z | theta) | Y, theta_old]`` (the E-step's statistics,
    ``theta = params``) up to terms free of the fitted parameters; with a stationary prior
    its prior term, which moves with Q."""
    q, N, M = blocks.q, stats.steps, stats.second_moment
    total = 0.0

    def gaussian(Sigma: np.ndarray, Mx: np.ndarray, count: int) -> float:
        sign, logdet = np.linalg.slogdet(Sigma)
        if sign <= 0:
            return -np.inf
        return -0.5 * (count * logdet + float(np.trace(np.linalg.solve(Sigma, Mx))))

    if blocks.joint or blocks.coupled:
        total += gaussian(_joint(params), M, N)
    else:
        if "Q" in blocks.fit:
            total += gaussian(params["Q"], M[:q, :q], N)
        if "R" in blocks.fit:
            total += gaussian(params["R"], M[q:, q:], N)
    if blocks.lyapunov is not None or "x0" in blocks.fit or "P0" in blocks.fit:
        d = stats.first_means - params["x0"]
        E0 = stats.first_covariances.sum(axis=0) + d.T @ d
        total += gaussian(params["P0"], E0, len(d))
    return total


def _gaussian_score(Sigma: np.ndarray, M: np.ndarray, N: int) -> np.ndarray:
    Si = np.linalg.inv(Sigma)
    G = -0.5 * (N * Si - Si @ M @ Si)
    return 0.5 * (G + G.T)


# ---- natural coordinates ------------------------------------------------------------------

def _kind(blocks: Blocks, name: str) -> str:
    return "vector" if name in ("S", "x0") else blocks.structure[name]


def natural(blocks: Blocks, params: dict[str, np.ndarray]) -> np.ndarray:
    parts = []
    for name in blocks.names():
        X, kind = params[name], _kind(blocks, name)
        if kind == "vector":
            parts.append(X.ravel())
        elif kind == "full":
            parts.append(X[np.triu_indices(len(X))])
        elif kind == "diagonal":
            parts.append(np.diag(X).copy())
        else:
            parts.append(np.array([scalar_multiple(X, blocks.base[name])]))
    return np.concatenate(parts)


def from_natural(blocks: Blocks, theta: np.ndarray, params: dict[str, np.ndarray]
                 ) -> dict[str, np.ndarray]:
    out, i = dict(params), 0
    for name in blocks.names():
        X, kind = params[name], _kind(blocks, name)
        if kind == "vector":
            out[name] = theta[i:i + X.size].reshape(X.shape)
            i += X.size
        elif kind == "full":
            iu = np.triu_indices(len(X))
            Y = np.zeros_like(X)
            Y[iu] = theta[i:i + len(iu[0])]
            out[name] = Y + np.triu(Y, 1).T
            i += len(iu[0])
        elif kind == "diagonal":
            out[name] = np.diag(theta[i:i + len(X)])
            i += len(X)
        else:
            out[name] = theta[i] * blocks.base[name]
            i += 1
    return blocks.prior(out)


def natural_score(blocks: Blocks, G: dict[str, np.ndarray]) -> np.ndarray:
    parts = []
    for name in blocks.names():
        X, kind = G[name], _kind(blocks, name)
        if kind == "vector":
            parts.append(X.ravel())
        elif kind == "full":
            iu = np.triu_indices(len(X))
            parts.append(X[iu] * np.where(iu[0] == iu[1], 1.0, 2.0))
        elif kind == "diagonal":
            parts.append(np.diag(X).copy())
        else:
            parts.append(np.array([np.sum(X * blocks.base[name])]))
    return np.concatenate(parts)


def natural_steps(blocks: Blocks, params: dict[str, np.ndarray]) -> np.ndarray:
    """Finite-difference steps in natural coordinates, each 1e-4 of its parameter's own scale
    (the standard deviations an entry is made of), so that they are free of units."""
    parts = []
    for name in blocks.names():
        X, kind = params[name], _kind(blocks, name)
        if name == "x0":
            parts.append(np.sqrt(np.diag(params["P0"])))
        elif name == "S":
            parts.append(np.sqrt(np.outer(np.diag(params["Q"]), np.diag(params["R"]))).ravel())
        elif kind == "full":
            d = np.sqrt(np.diag(X))
            parts.append(np.outer(d, d)[np.triu_indices(len(X))])
        elif kind == "diagonal":
            parts.append(np.diag(X).copy())
        else:
            parts.append(np.array([scalar_multiple(X, blocks.base[name])]))
    return 1e-4 * np.concatenate(parts)


def shaped_errors(blocks: Blocks, se: np.ndarray, params: dict[str, np.ndarray]
                  ) -> dict[str, np.ndarray]:
    """Standard errors in natural coordinates as arrays shaped like the parameters (zero for an
    entry held at zero by the structure; ``se(c) |base|`` for a scalar multiple)."""
    zero = {name: np.zeros_like(params[name]) for name in blocks.names()}
    out = from_natural(dataclasses.replace(blocks, lyapunov=None), se, zero)
    for name in blocks.names():
        if _kind(blocks, name) == "scalar":
            out[name] = np.abs(out[name])
        if name == "x0":
            out[name] = out[name].reshape(-1)
    return out


# ---- unconstrained coordinates ------------------------------------------------------------

def _joint(params: dict[str, np.ndarray]) -> np.ndarray:
    return np.block([[params["Q"], params["S"]], [params["S"].T, params["R"]]])


def _matrix_blocks(blocks: Blocks) -> list[tuple[str, str]]:
    """(name, kind) in unconstrained order: the joint "QRS" replaces Q, R and S."""
    out = [("QRS", "full")] if blocks.joint else []
    for name in blocks.names():
        if blocks.joint and name in ("Q", "R", "S"):
            continue
        out.append((name, _kind(blocks, name)))
    return out


def unconstrained(blocks: Blocks, params: dict[str, np.ndarray]) -> np.ndarray:
    parts = []
    for name, kind in _matrix_blocks(blocks):
        X = _joint(params) if name == "QRS" else params[name]
        if kind == "vector":
            parts.append(X.ravel())
        elif kind == "full":
            L = np.linalg.cholesky(X)
            il = np.tril_indices(len(X))
            L[np.diag_indices(len(X))] = np.log(np.diag(L))
            parts.append(L[il])
        elif kind == "diagonal":
            parts.append(np.log(np.diag(X)))
        else:
            parts.append(np.array([np.log(scalar_multiple(X, blocks.base[name]))]))
    return np.concatenate(parts)


def from_unconstrained(blocks: Blocks, phi: np.ndarray, params: dict[str, np.ndarray]
                       ) -> dict[str, np.ndarray]:
    out, i, q = dict(params), 0, blocks.q
    for name, kind in _matrix_blocks(blocks):
        X = _joint(params) if name == "QRS" else params[name]
        if kind == "vector":
            out[name] = phi[i:i + X.size].reshape(X.shape)
            i += X.size
            continue
        if kind == "full":
            il = np.tril_indices(len(X))
            L = np.zeros_like(X)
            L[il] = phi[i:i + len(il[0])]
            L[np.diag_indices(len(X))] = np.exp(np.diag(L))
            Y = L @ L.T
            i += len(il[0])
        elif kind == "diagonal":
            Y = np.diag(np.exp(phi[i:i + len(X)]))
            i += len(X)
        else:
            Y = np.exp(phi[i]) * blocks.base[name]
            i += 1
        if name == "QRS":
            out.update(Q=Y[:q, :q], R=Y[q:, q:], S=Y[:q, q:])
        else:
            out[name] = Y
    return blocks.prior(out)


def unconstrained_score(blocks: Blocks, G: dict[str, np.ndarray],
                        params: dict[str, np.ndarray]) -> np.ndarray:
    parts = []
    for name, kind in _matrix_blocks(blocks):
        if name == "QRS":
            X = _joint(params)
            Gx = np.block([[G["Q"], 0.5 * G["S"]], [0.5 * G["S"].T, G["R"]]])
        else:
            X, Gx = params[name], G[name]
        if kind == "vector":
            parts.append(Gx.ravel())
        elif kind == "full":
            L = np.linalg.cholesky(X)
            dL = 2.0 * Gx @ L  # dl = tr(Gx dX), dX = dL L' + L dL'
            dL[np.diag_indices(len(X))] *= np.diag(L)
            parts.append(dL[np.tril_indices(len(X))])
        elif kind == "diagonal":
            parts.append(np.diag(Gx) * np.diag(X))
        else:
            parts.append(np.array([np.sum(Gx * X)]))
    return np.concatenate(parts)


# ---- the optimizer and the information ----------------------------------------------------

Evaluate = Callable[[dict[str, np.ndarray]], Statistics]


@dataclass(frozen=True)
class Optimum:
    params: dict[str, np.ndarray]
    stats: Statistics
    history: list[float]
    converged: bool
    iterations: int


def maximize(blocks: Blocks, evaluate: Evaluate, params: dict[str, np.ndarray], *,
             iterations: int, tol: float, scale: float) -> Optimum:
    """Maximize the exact log-likelihood by L-BFGS-B in unconstrained coordinates with the
    Fisher-identity gradient. ``scale`` (the number of observed scalars) makes the stopping
    rules relative: the objective is ``-l / scale``, whose natural size is one."""
    cache: dict[bytes, tuple[dict[str, np.ndarray], Statistics]] = {}

    values: dict[bytes, tuple[float, np.ndarray]] = {}

    def objective(phi: np.ndarray) -> tuple[float, np.ndarray]:
        key = phi.tobytes()
        if key in values:  # (scipy evaluates the start once more): the same numbers
            f, g = values[key]
            return f, g.copy()
        try:
            trial = from_unconstrained(blocks, phi, params)
            stats = evaluate(trial)
        except (XhatError, np.linalg.LinAlgError, FloatingPointError):
            return np.inf, np.zeros_like(phi)  # outside the valid models: the search backs off
        cache[key] = (trial, stats)
        g = unconstrained_score(blocks, score_matrices(blocks, stats, trial), trial)
        values[key] = (-stats.log_likelihood / scale, -g / scale)
        return values[key][0], values[key][1].copy()

    phi0 = unconstrained(blocks, params)
    f0, _ = objective(phi0)
    if phi0.tobytes() not in cache:
        # the starting model itself fails: its own error says why (a filter that lost its
        # digits, an overflow), not a search that had nowhere to start
        evaluate(from_unconstrained(blocks, phi0, params))
        raise NumericalError("fit: the log-likelihood of the starting Q and R cannot be "
                             "evaluated; give a start closer to the data's noise levels")
    history = [-f0 * scale]

    def record(phi: np.ndarray) -> None:
        hit = cache.get(phi.tobytes())
        if hit is not None:
            history.append(hit[1].log_likelihood)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # exp overflow in a trial step: inf
        res = scipy.optimize.minimize(
            objective, phi0, jac=True, method="L-BFGS-B", callback=record,
            options=dict(maxiter=iterations, ftol=tol, gtol=tol, maxcor=20))
    phi = np.asarray(res.x, float)
    if phi.tobytes() not in cache:
        objective(phi)
    if phi.tobytes() not in cache:  # the search ended where the model fails: its best point
        phi = max(cache, key=lambda k: cache[k][1].log_likelihood)
        phi = np.frombuffer(phi, dtype=float)
    best, stats = cache[phi.tobytes()]
    converged = bool(res.success) and res.nit < iterations
    return Optimum(best, stats, history, converged, int(res.nit))


def standard_errors(blocks: Blocks, evaluate: Evaluate, params: dict[str, np.ndarray],
                    stats: Statistics | None = None) -> dict[str, np.ndarray]:
    """Standard errors from the observed information, the Hessian of ``-l`` in natural
    coordinates: forward differences of the analytic score (a Jacobian of the Fisher-identity
    gradient, not second differences of the likelihood). Steps of 1e-4 of each parameter's
    scale leave a relative error of about 1e-4 in the information, far below the standard
    errors' own sampling error, at k + 1 evaluations instead of central differences' 2 k."""
    theta = natural(blocks, params)
    h = natural_steps(blocks, params)
    k = theta.size
    hess = np.empty((k, k))
    # the score at the optimum: from the fit's own last statistics when it hands them over
    at = natural_score(blocks, score_matrices(blocks, evaluate(params) if stats is None
                                              else stats, params))
    for i in range(k):
        t = theta.copy()
        t[i] += h[i]
        trial = from_natural(blocks, t, params)
        step = natural_score(blocks, score_matrices(blocks, evaluate(trial), trial))
        hess[:, i] = (step - at) / h[i]
    info = -0.5 * (hess + hess.T)
    try:
        np.linalg.cholesky(info)
        cov = np.linalg.inv(info)
        se = np.sqrt(np.diag(cov))
    except np.linalg.LinAlgError:
        warnings.warn("fit_noise: the observed information at the optimum is not positive "
                      "definite (a parameter is not identifiable from these data, or the "
                      "optimum lies on the boundary); the standard errors are NaN",
                      XhatWarning, stacklevel=4)
        se = np.full(k, np.nan)
    return shaped_errors(blocks, se, params)
