"""Random test systems shared by the test modules (not a test module itself)."""

from __future__ import annotations

import numpy as np

import xhat


def random_model(rng: np.random.Generator, n: int, p: int, m: int, *, radius: float = 0.9,
                 cross: bool = True, feedthrough: bool = True) -> xhat.LinearModel:
    """A random model with spectral radius ``radius``, positive definite noise, D and S."""
    A = rng.standard_normal((n, n))
    A *= radius / max(np.max(np.abs(np.linalg.eigvals(A))), 1e-12)
    B = rng.standard_normal((n, m)) if m else None
    C = rng.standard_normal((p, n))
    D = rng.standard_normal((p, m)) if m and feedthrough else None
    G = rng.standard_normal((n + p, n + p))
    J = G @ G.T / (n + p) + 0.2 * np.eye(n + p)
    S = J[:n, n:] if cross else None
    return xhat.LinearModel(A, B, C, D, Q=J[:n, :n], R=J[n:, n:], S=S)


def record(model: xhat.LinearModel, N: int, seed: int, *, missing: float = 0.0):
    """Simulated inputs and measurements; a fraction ``missing`` of y set to NaN."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((N, model.m))
    data = xhat.simulate(model, u if model.m else N, rng.standard_normal(model.n), seed=rng)
    y = data.y.copy()
    if missing:
        y[rng.random(y.shape) < missing] = np.nan
    return data, y, (u if model.m else None)


def solve_tight(problem) -> float:
    """Solve a cvxpy problem by Clarabel with tolerances tighter than the default 1e-8."""
    return problem.solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11,
                         tol_feas=1e-11)


def rescaled(model: xhat.LinearModel, tx: np.ndarray, ty: np.ndarray,
             tu: np.ndarray | None = None) -> xhat.LinearModel:
    """The model in the units ``x' = tx x``, ``y' = ty y``, ``u' = tu u`` (diagonal factors)."""
    tu = np.ones(model.m) if tu is None else tu
    return xhat.LinearModel(
        tx[:, None] * model.A / tx, tx[:, None] * model.B / tu, ty[:, None] * model.C / tx,
        ty[:, None] * model.D / tu, Q=tx[:, None] * model.Q * tx,
        R=ty[:, None] * model.R * ty, S=tx[:, None] * model.S * ty)


def steady_or_refused(model: xhat.LinearModel, moved: xhat.LinearModel):
    """The steady state of ``model``; or None when it has none, after checking that the same
    model in other units (``moved``) is refused too."""
    try:
        return xhat.steady_state(model)
    except xhat.NotDetectableError:
        try:
            xhat.steady_state(moved)
        except xhat.NotDetectableError:
            return None
        raise AssertionError("refused in one set of units, accepted in another") from None
