"""Constraints on the estimated trajectory: boxes on x, w and v, and ``G x <= h``.

A constraint set is plain data. ``rows`` turns it into the linear inequalities
``lower <= A_c X <= upper`` over the stacked states ``X = (x[0], ..., x[N])`` of a record, which
the full-information problem (sparse) and each moving-horizon window (dense) both solve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ._validate import as_matrix, as_real_array
from .exceptions import InfeasibleError, ShapeError

__all__ = ["Constraints"]


def _bound(value: Any, name: str) -> np.ndarray | None:
    """A lower (``*_min``) or upper (``*_max``) bound: -inf below and +inf above mean "open";
    the other infinity would admit no estimate at all and is refused, like NaN."""
    if value is None:
        return None
    arr = as_real_array(value, name, allow_inf=True)
    if arr.ndim > 1:
        raise ShapeError(f"{name}: expected a scalar or a vector, got shape {arr.shape}")
    impossible = np.inf if name.endswith("_min") else -np.inf
    if np.any(arr == impossible):
        where = "" if arr.ndim == 0 else f" at index {int(np.argmax(arr == impossible))}"
        open_side = "-inf" if impossible > 0 else "inf"
        raise InfeasibleError(f"{name}: expected finite values or {open_side} (no bound), got "
                              f"{impossible}{where}, which no estimate satisfies")
    return arr


@dataclass(frozen=True, eq=False, init=False)
class Constraints:
    """Bounds and linear inequalities on the estimates.

    Parameters
    ----------
    x_min, x_max : float or (n,) array_like, optional
        Box on every estimated state ``xhat[k]``; a scalar applies to every component, and
        ``-inf`` (lower) or ``inf`` (upper) leaves a side open. ``x_min = inf``,
        ``x_max = -inf``, NaN and ``x_min > x_max`` admit no estimate and are refused
        (:class:`InfeasibleError`); ``x_min == x_max`` pins a component.
    w_min, w_max : float or (n,) array_like, optional
        Box on the estimated process noise ``xhat[k+1] - A xhat[k] - B u[k]``.
    v_min, v_max : float or (p,) array_like, optional
        Box on the estimated measurement noise ``y[k] - C xhat[k] - D u[k]``.
    G, h : (q, n) and (q,) array_like, optional
        ``G xhat[k] <= h`` at every time. A row with ``h = inf`` constrains nothing and is
        dropped; ``h = -inf`` (or a zero row with ``h < 0``) is refused.

    Examples
    --------
    >>> import xhat
    >>> c = xhat.Constraints(x_min=0.0)
    >>> c.is_empty
    False
    """

    x_min: np.ndarray | None
    x_max: np.ndarray | None
    w_min: np.ndarray | None
    w_max: np.ndarray | None
    v_min: np.ndarray | None
    v_max: np.ndarray | None
    G: np.ndarray | None
    h: np.ndarray | None

    def __init__(self, x_min: Any = None, x_max: Any = None, w_min: Any = None,
                 w_max: Any = None, v_min: Any = None, v_max: Any = None, G: Any = None,
                 h: Any = None) -> None:
        values = dict(x_min=x_min, x_max=x_max, w_min=w_min, w_max=w_max, v_min=v_min,
                      v_max=v_max)
        for key, value in values.items():
            object.__setattr__(self, key, _bound(value, key))
        if (G is None) != (h is None):
            raise ShapeError("G, h: expected both or neither of G and h, got only "
                             f"{'G' if h is None else 'h'}")
        if G is not None:
            G = as_matrix(G, "G", (None, None), vector_as="row")
            h = as_real_array(h, "h", allow_inf=True).reshape(-1)
            if h.shape != (G.shape[0],):
                raise ShapeError(f"Incompatible dimensions of h: expected ({G.shape[0]},) but "
                                 f"found {h.shape}")
            if np.any(h == -np.inf):
                raise InfeasibleError(f"h: expected finite values or inf (no constraint), got "
                                      f"-inf at index {int(np.argmax(h == -np.inf))}, which "
                                      "no estimate satisfies")
            empty = ~np.any(G != 0, axis=1) & (h < 0)
            if empty.any():
                i = int(np.argmax(empty))
                raise InfeasibleError(f"G, h: row {i} of G is zero, so it asks 0 <= h[{i}] = "
                                      f"{h[i]}, which no estimate satisfies")
            keep = np.isfinite(h)  # a row with h = inf constrains nothing
            G, h = (G[keep], h[keep]) if keep.any() else (None, None)
        object.__setattr__(self, "G", G)
        object.__setattr__(self, "h", h)
        for lo, hi in (("x_min", "x_max"), ("w_min", "w_max"), ("v_min", "v_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None:
                try:
                    bad = np.any(np.asarray(a) > np.asarray(b))
                except ValueError:
                    raise ShapeError(f"{lo}, {hi}: incompatible shapes {a.shape} and "
                                     f"{b.shape}") from None
                if bad:
                    raise InfeasibleError(f"{lo}, {hi}: infeasible bounds, {lo} = {a} exceeds "
                                          f"{hi} = {b}")

    @property
    def is_empty(self) -> bool:
        """True when nothing is constrained."""
        return all(getattr(self, k) is None for k in
                   ("x_min", "x_max", "w_min", "w_max", "v_min", "v_max", "G"))

    def rows(self, model: Any, y: np.ndarray, u: np.ndarray
             ) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
        """The constraints as ``lower <= A_c X <= upper`` over ``X`` of length ``(N+1) n``.

        Parameters
        ----------
        model : LinearModel
            The model whose states, noises and outputs are bounded.
        y : (N, p) array
            The measurements; NaN is missing, and the bounds on v of a missing measurement are
            dropped.
        u : (N, m) array
            The inputs (``m`` may be 0).

        Returns
        -------
        A_c : scipy.sparse.csr_matrix
            ``(rows, (N+1) n)``, one row per bounded quantity.
        lower, upper : (rows,) array
            The bounds, ``-inf`` or ``inf`` on a side that is free.

        Examples
        --------
        >>> import numpy as np, xhat
        >>> A_c, lower, upper = xhat.Constraints(x_min=0.0).rows(
        ...     xhat.tank(), np.full((3, 1), 2.0), np.ones((3, 1)))
        >>> A_c.shape, lower.tolist(), upper.tolist()
        ((4, 4), [0.0, 0.0, 0.0, 0.0], [inf, inf, inf, inf])
        """
        n, p = model.n, model.p
        N = y.shape[0]
        blocks: list[sp.spmatrix] = []
        lows: list[np.ndarray] = []
        highs: list[np.ndarray] = []
        eye_states = sp.identity((N + 1) * n, format="csr")
        if self.x_min is not None or self.x_max is not None:
            blocks.append(eye_states)
            lows.append(self._side(self.x_min, n, N + 1, -np.inf, "x_min"))
            highs.append(self._side(self.x_max, n, N + 1, np.inf, "x_max"))
        if self.w_min is not None or self.w_max is not None:
            # w[k] = x[k+1] - A x[k] - B u[k]
            shift = sp.hstack([sp.csr_matrix((N * n, n)), sp.identity(N * n)])
            prop = sp.hstack([_per_step(model.A, N), sp.csr_matrix((N * n, n))])
            blocks.append((shift - prop).tocsr())
            bu = _times(model.B, u).reshape(-1)
            lows.append(self._side(self.w_min, n, N, -np.inf, "w_min") + bu)
            highs.append(self._side(self.w_max, n, N, np.inf, "w_max") + bu)
        if self.v_min is not None or self.v_max is not None:
            # v[k] = y[k] - C x[k] - D u[k], so C x[k] in [y - D u - v_max, y - D u - v_min]
            obs = ~np.isnan(y.reshape(-1))
            out = sp.hstack([_per_step(model.C, N), sp.csr_matrix((N * p, n))])
            base = (y - _times(model.D, u)).reshape(-1)
            lo = base - self._side(self.v_max, p, N, np.inf, "v_max")
            hi = base - self._side(self.v_min, p, N, -np.inf, "v_min")
            blocks.append(out.tocsr()[obs])
            lows.append(lo[obs])
            highs.append(hi[obs])
        if self.G is not None:
            if self.G.shape[1] != n:
                raise ShapeError(f"Incompatible dimensions of G: expected (q, {n}) but found "
                                 f"{self.G.shape}")
            blocks.append(sp.kron(sp.identity(N + 1), self.G, format="csr"))
            lows.append(np.full((N + 1) * self.G.shape[0], -np.inf))
            highs.append(np.tile(self.h, N + 1))
        if not blocks:
            return sp.csr_matrix((0, (N + 1) * n)), np.empty(0), np.empty(0)
        return sp.vstack(blocks, format="csr"), np.concatenate(lows), np.concatenate(highs)

    @staticmethod
    def _side(value: np.ndarray | None, size: int, times: int, default: float,
              name: str) -> np.ndarray:
        if value is None:
            return np.full(size * times, default)
        if value.ndim == 1 and value.shape != (size,):
            raise ShapeError(f"Incompatible dimensions of {name}: expected a scalar or "
                             f"({size},) but found {value.shape}")
        return np.tile(np.broadcast_to(value, (size,)), times).astype(float)


def _per_step(M: np.ndarray, N: int) -> sp.csr_matrix:
    """The block diagonal of N steps of a model matrix: the same block (a time-invariant
    model) or step k's own (a time-varying one, M of shape (N, r, c))."""
    if M.ndim == 2:
        return sp.kron(sp.identity(N), M, format="csr")
    return sp.block_diag(list(M), format="csr")


def _times(M: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``M u[k]`` for every step k: (N, r) from u (N, c), M constant or per step."""
    return u @ M.T if M.ndim == 2 else np.einsum("kij,kj->ki", M, u)
