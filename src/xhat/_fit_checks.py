"""What a noise fit cannot estimate, refused before it starts, naming the parameter."""

from __future__ import annotations

import numpy as np

from .exceptions import DataError, ShapeError
from .model import LinearModel

__all__ = ["check_fit", "check_prior"]


def check_prior(names: tuple[str, ...], method: str, diffuse: bool, stationary: bool,
                gated: bool, P0: object) -> None:
    """Refuse a prior or a gate the fit cannot use, naming it."""
    if diffuse and {"x0", "P0"} & set(names):
        which = [k for k in ("x0", "P0") if k in names]
        raise ShapeError(f"fit: nothing to fit in {', '.join(which)} with a diffuse prior "
                         "(P0='diffuse' or xhat.priors.Diffuse): the prior of the diffuse "
                         "states is flat, with no mean or covariance; fit Q, R, S only, or "
                         "give a covariance P0")
    if stationary and "P0" in names:
        raise ShapeError("fit: P0 is not fitted with P0='stationary': it is the stationary "
                         "covariance of A and Q (P0 = A P0 A' + G Q G'), which moves with Q; "
                         "give a covariance P0 to fit it")
    if gated and diffuse:
        from .gating import diffuse_refused

        raise diffuse_refused()
    if method == "als":
        if gated:
            raise ShapeError("gate: method='als' takes no outlier gate (its autocovariances "
                             "are those of a fixed-gain filter over the whole record); use "
                             "method='em' or 'mle' with gate=")
        if diffuse and not isinstance(P0, str):
            raise ShapeError("P0: method='als' takes P0='diffuse' for a diffuse prior, not "
                             "xhat.priors.Diffuse (a partially diffuse one)")


def check_fit(model: LinearModel, names: tuple[str, ...], structures: dict[str, str],
               P0: np.ndarray, y3: np.ndarray, pooled: bool, batched: bool,
               method: str = "em") -> None:
    """Refuse what cannot be estimated, naming the parameter and the reason."""
    n, p, q = model.n, model.p, model.q
    if "S" in names:
        if not {"Q", "R"} <= set(names):
            raise ShapeError(f"fit: S is fitted jointly with Q and R (the covariance of "
                             f"[w; v]); got fit={list(names)!r}: add Q and R")
        if any(structures[k] != "full" for k in ("Q", "R")):
            raise ShapeError(f"structure: with S fitted, Q and R must be 'full' (the joint "
                             f"covariance has no closed-form constrained update); got "
                             f"{structures!r}")
    elif np.any(model.S) and ({"Q", "R"} & set(names)) and method == "em":
        raise ShapeError("fit: the model has a nonzero S held fixed, with which Q and R have "
                         "no closed-form EM update; use method='mle', fit S too "
                         "(fit=('Q', 'R', 'S')) or give S=0")
    for name, M in (("Q", model.Q), ("R", model.R), ("P0", P0)):
        if name in names and np.linalg.eigvalsh(M)[0] <= 1e-12 * np.abs(M).max():
            raise ShapeError(f"{name}: a fitted covariance must start positive definite (EM "
                             f"and the Cholesky parametrization cannot leave a zero variance); "
                             f"got eigenvalues {np.linalg.eigvalsh(M).tolist()}")
    if "x0" in names and np.linalg.eigvalsh(P0)[0] <= 1e-12 * np.abs(P0).max():
        raise ShapeError("P0: fitting x0 needs a positive definite P0 (its prior density "
                         f"enters the fit); got eigenvalues {np.linalg.eigvalsh(P0).tolist()}")
    if {"Q", "S"} & set(names) and model.has_noise_inputs:
        sv = np.linalg.svd(model.G, compute_uv=False)
        if sv[-1] <= 1e-10 * sv[0] or q > n:
            raise ShapeError(f"G: Q is not identifiable when the noise inputs G ({n} x {q}) "
                             f"lack full column rank (singular values {sv.tolist()}): two "
                             "noise inputs enter the state the same way; merge them")
    obs = _observability(model)
    if "Q" in names:
        seen = np.vstack([model.H, obs @ model.G])
        _require_seen(seen, structures["Q"], "Q", "noise input", [f"w{i + 1}" for i in range(q)])
    if "x0" in names:
        _require_seen(obs, "full", "x0", "state", list(model.state_names))
    count = {"Q": _count(q, structures.get("Q")), "R": _count(p, structures.get("R")),
             "S": q * p}
    noise = sum(count[k] for k in ("Q", "R", "S") if k in names)
    innovation = n * p + p * (p + 1) // 2
    if noise > innovation:
        which = ", ".join(k for k in "QRS" if k in names)
        raise ShapeError(f"fit: {noise} noise parameters ({which}) are not identifiable: the "
                         f"output spectrum determines only the "
                         f"{innovation} numbers of the innovation model (the gain K, {n} x {p}, "
                         f"and the innovation covariance, {p} x {p}); fit fewer (e.g. without S, "
                         "or a diagonal or scalar structure)")
    if "P0" in names:
        need = n + 1 if "x0" in names else n
        if not (pooled and batched and len(y3) >= need):
            source = "separate series" if batched else "one series"
            raise ShapeError(f"P0: not identifiable from {source} (one draw of x[0] "
                             f"each); fit it pooled over at least {need} "
                             f"series (pooled=True), got {len(y3)} series, pooled={pooled}")
    total = (noise + (n if "x0" in names else 0)
             + (_count(n, structures.get("P0")) if "P0" in names else 0))
    observed = np.sum(~np.isnan(y3), axis=(1, 2))
    least = int(observed.sum()) if pooled else int(observed.min())
    if least <= total:
        raise DataError(f"y: too short a record for the requested parameters: {total} free "
                        f"parameters ({', '.join(names)}) but only {least} observed "
                        f"measurements{'' if pooled or len(y3) == 1 else ' in a series'}; "
                        "give a longer record or fit fewer parameters")


def _count(size: int, structure: str | None) -> int:
    return {"full": size * (size + 1) // 2, "diagonal": size, "scalar": 1}.get(structure or "",
                                                                               0)


def _observability(model: LinearModel) -> np.ndarray:
    """``[C; C A; ..; C A^(n-1)]`` with each block row scaled to its own size, so that a fast
    or slow mode does not decide the rank by its units."""
    rows, M = [], model.C.copy()
    for _ in range(model.n):
        size = np.abs(M).max()
        rows.append(M / size if size > 0 else M)
        M = M @ model.A
    return np.vstack(rows)


def _require_seen(seen: np.ndarray, structure: str, name: str, what: str,
                  labels: list[str]) -> None:
    """Each column of ``seen`` (the map from a parameter's direction to the outputs) must be
    visible; for a full or scalar structure also every combination (rank)."""
    size = np.abs(seen).max() if seen.size else 0.0
    dead = [labels[i] for i in range(seen.shape[1])
            if not np.abs(seen[:, i]).max() > 1e-10 * size]
    if dead:
        raise ShapeError(f"{name}: not identifiable: the outputs never see {what}"
                         f"{'s' if len(dead) > 1 else ''} {', '.join(dead)} (unobservable); "
                         f"hold {name} fixed or change the model")
    if structure == "full":
        sv = np.linalg.svd(seen, compute_uv=False)
        if sv[-1] <= 1e-10 * sv[0]:
            raise ShapeError(f"{name}: not identifiable: a combination of the {what}s "
                             f"{', '.join(labels)} never reaches the outputs (unobservable); "
                             f"fit a diagonal {name} or hold it fixed")
