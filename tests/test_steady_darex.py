"""`xhat.steady_state` on the DAREX benchmark collection (Benner, Laub & Mehrmann 1995).

The cases are stored in control form, ``A'XA - X + Q - (A'XB + S)(R + B'XB)^-1 (B'XA + S') = 0``
with the stabilizing ``X``. A Kalman filter is the dual problem (see the JSON's ``filter_dual``):
the model ``A_f = A'``, ``C_f = B'``, ``Q_f = Q``, ``R_f = R``, ``S_f = S`` (the control cross
term ``S`` is ``(n, m)``, which is exactly the filter's ``E[w v']`` of shape ``(n, p)``) has
a priori covariance ``P = X`` and predictor gain ``L = K'`` with
``K = (R + B'XB)^-1 (B'XA + S')``.

Real cases with a covariance ``Q`` (PSD) and ``R`` (PD) must be solved: residual within the case's
SciPy tolerance, gain, stable poles, and ``X`` against the exact/reference solution in the file.
The rest (complex data, indefinite ``Q``, singular ``R``, no stabilizing solution) are not
Kalman filter problems and must be refused with an ``XhatError`` that names the argument.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import xhat

REFERENCE_FILE = Path(__file__).resolve().parent / "data" / "darex_cases.json"

EPS = float(np.finfo(float).eps)
# Relative eigenvalue tolerance for deciding "indefinite Q" / "singular R" from the stored data;
# the same order as xhat's own (documented) DEFINITE_RTOL, but computed independently here.
DEFINITE_RTOL = 1e-10

# Cases whose `scipy_atol` in the JSON is a relaxed value; the reason, quoted from the JSON's
# `scipy_atol_note`. The residual is checked against the relaxed value SciPy itself uses.
RELAXED_ATOL_REASONS = {
    # "relaxed to 2.5e-13 in gh-18012 after an OpenBLAS bump (default would be 1.5e-13)"
    "scipy_dare_11": "gh-18012",
    # "relaxed to 2.0e-2 in gh-20335 for linux-aarch64 (Cirrus) with OpenBLAS from Ubuntu jammy
    # (default 1.5e-2)"; the case is badly scaled (||X|| ~ 1e12), SciPy's "numerically least
    # accurate example", so an absolute 2e-2 is a relative residual of 2e-14.
    "scipy_dare_15": "gh-20335",
    # "relaxed to 2.0e-4 in gh-20335 for OpenBLAS 3.20 on Ubuntu jammy; 'bump not needed for
    # OpenBLAS 3.26' (default 1.5e-4)"; ||X|| ~ 5e6, so this is a relative residual of 4e-11.
    "scipy_dare_16": "gh-20335",
}
# The extra cases are not in SciPy's tests, so they carry no `scipy_atol`: use a backward-stable
# solver's residual, a small multiple of eps times ||X|| (about 450 eps relative).
EXTRA_RESIDUAL_RTOL = 1e-13

# Filter-side argument name of each control-form matrix (C_f = B', the rest keep their names).
FILTER_NAME = {"A": "A", "B": "C", "Q": "Q", "R": "R", "S": "S"}


DATA = json.loads(REFERENCE_FILE.read_text())
CASES = [pytest.param(case, id=case["id"])
         for case in DATA["cases"] + DATA["extra_cases_not_in_scipy"]]


def _array(value: Any) -> np.ndarray | None:
    """Decode a matrix of the JSON (complex ones are {"re": ..., "im": ...})."""
    if value is None:
        return None
    if isinstance(value, dict):
        return np.array(value["re"], dtype=float) + 1j * np.array(value["im"], dtype=float)
    return np.array(value, dtype=float)


def _matrices(case: dict[str, Any]) -> dict[str, np.ndarray | None]:
    return {key: _array(case.get(key)) for key in ("A", "B", "Q", "R", "S")}


def _min_eig(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(0.5 * (M + M.conj().T))[0])


def _why_invalid(case: dict[str, Any]) -> set[str]:
    """Filter-side names of the arguments that make the case no Kalman filter problem.

    Empty for a case that must be solved. "model" stands for "no stabilizing solution".
    Computed from the stored data, not from xhat.
    """
    mats = _matrices(case)
    complex_names = {FILTER_NAME[k] for k, v in mats.items() if v is not None and
                     np.iscomplexobj(v)}
    if complex_names:
        return complex_names
    Q, R, S = mats["Q"], mats["R"], mats["S"]
    names = set()
    if _min_eig(Q) < -DEFINITE_RTOL * np.abs(Q).max():
        names.add("Q")
    if _min_eig(R) <= DEFINITE_RTOL * np.abs(R).max():
        names.add("R")
    if not names and S is not None and S.any():
        joint = np.block([[Q, S], [S.T, R]])
        if _min_eig(joint) < -DEFINITE_RTOL * np.abs(joint).max():
            names.add("S")
    rho = case.get("closed_loop_spectral_radius")
    if not names and (rho is None or rho >= 1.0):
        names.add("model")
    return names


def _reference_solutions(case: dict[str, Any]) -> list[tuple[str, np.ndarray, float]]:
    """(key, X, extra relative slack) for every solution the file gives for this case.

    `X_exact` is the published closed form (darex.m / SLICOT BB02AD). Where the JSON notes that
    the stored binary64 data are rounded (`X_exact_note`), `X_exact` solves the unrounded
    equation and differs from the stored data's solution by `X_exact_vs_binary64_solution_max_
    rel_diff`; that difference is added to the tolerance, and the tight comparison is against
    `X_reference_for_binary64_data`. `X_reference_derived` is a 50-digit Newton refinement.
    """
    refs = []
    if case.get("X_reference_for_binary64_data") is not None:
        refs.append(("X_reference_for_binary64_data",
                     _array(case["X_reference_for_binary64_data"]), 0.0))
    if case.get("X_exact") is not None:
        slack = float(case.get("X_exact_vs_binary64_solution_max_rel_diff") or 0.0)
        refs.append(("X_exact", _array(case["X_exact"]), 2.0 * slack))
    if case.get("X_reference_derived") is not None:
        refs.append(("X_reference_derived", _array(case["X_reference_derived"]), 0.0))
    return refs


def _control_gain(A, B, R, S, X):
    """K = (R + B'XB)^-1 (B'XA + S'), in control form."""
    return np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A + S.T)


def _mentions(message: str, name: str) -> bool:
    return re.search(rf"(?<![A-Za-z0-9_]){re.escape(name)}(?![A-Za-z0-9_])", message) is not None


def test_reference_file_covers_the_collection():
    cases = DATA["cases"] + DATA["extra_cases_not_in_scipy"]
    ids = [c["id"] for c in cases]
    assert len(ids) == len(set(ids))
    assert len(DATA["cases"]) == 19  # SciPy's TestSolveDiscreteAre list, cases 0..18
    # every relaxed tolerance used here is one the JSON documents, and vice versa
    assert {c["id"] for c in cases if c.get("scipy_atol_note")} == set(RELAXED_ATOL_REASONS)
    for case in cases:
        if case["complex"]:
            continue
        names = _why_invalid(case)
        # the JSON's own flags (where present) agree with what the data say
        if case.get("Q_indefinite") is not None:
            assert case["Q_indefinite"] == ("Q" in names), case["id"]
        if case.get("R_singular") is not None:
            assert case["R_singular"] == ("R" in names), case["id"]
        if not names:
            assert _reference_solutions(case), f"{case['id']}: no solution to compare with"


@pytest.mark.parametrize("case", CASES)
def test_darex_case(case):
    invalid = _why_invalid(case)
    if invalid:
        _check_refused(case, invalid)
    else:
        _check_solved(case)


def _check_refused(case: dict[str, Any], names: set[str]) -> None:
    m = _matrices(case)
    with pytest.raises(xhat.XhatError) as info:
        model = xhat.LinearModel(m["A"].T, None, m["B"].T, Q=m["Q"], R=m["R"], S=m["S"])
        xhat.steady_state(model)
    message = str(info.value)
    assert any(_mentions(message, name) for name in names), (
        f"{case['id']}: the error should name one of {sorted(names)}, got {message!r}"
    )
    if names == {"model"}:
        assert isinstance(info.value, xhat.NotDetectableError)
    else:
        # a bad argument is also the ValueError a Python user expects
        assert isinstance(info.value, ValueError)


def _check_solved(case: dict[str, Any]) -> None:
    mats = _matrices(case)
    A, B, Q, R = mats["A"], mats["B"], mats["Q"], mats["R"]
    S = mats["S"] if mats["S"] is not None else np.zeros(B.shape)
    n, m = B.shape
    model = xhat.LinearModel(A.T, None, B.T, Q=Q, R=R, S=mats["S"])
    ss = xhat.steady_state(model)
    X = np.asarray(ss.P)
    assert X.shape == (n, n)
    assert ss.L.shape == (n, m)

    refs = _reference_solutions(case)
    x_norm = float(np.abs(refs[0][1]).max())

    # 1. Riccati residual in control form, SciPy's absolute rule (see RELAXED_ATOL_REASONS).
    G = A.T @ X @ B + S
    residual = A.T @ X @ A - X + Q - G @ np.linalg.solve(R + B.T @ X @ B, G.T)
    atol = case.get("scipy_atol")
    if atol is None:
        atol = EXTRA_RESIDUAL_RTOL * max(1.0, x_norm)
    assert np.abs(residual).max() <= atol, (
        f"{case['id']}: residual {np.abs(residual).max():.3g} > {atol:.3g}"
    )

    # 2. Gains: L = K' for the K of this X; M = X B (R + B'XB)^-1 is the filter gain.
    K = _control_gain(A, B, R, S, X)
    k_scale = max(1.0, float(np.abs(K).max()))
    np.testing.assert_allclose(ss.L, K.T, rtol=0, atol=1e-12 * k_scale)
    M = np.linalg.solve(R + B.T @ X @ B, B.T @ X).T
    np.testing.assert_allclose(ss.M, M, rtol=0, atol=1e-12 * max(1.0, float(np.abs(M).max())))

    # 3. Poles: strictly inside the unit circle and equal to eig(A - B K) of the reference.
    rho = float(np.max(np.abs(ss.poles)))
    assert rho < 1.0
    rho_ref = float(case["closed_loop_spectral_radius"])
    if rho_ref > 0.0:
        assert rho == pytest.approx(rho_ref, abs=1e-8)
    # rho_ref == 0: the closed loop is nilpotent (a Jordan block), whose computed eigenvalues are
    # perturbed by eps**(1/size) (0.7 for the 100-state shift system), so only |pole| < 1 holds.

    # 4. X against the exact / reference solutions. Forward error <= condition x backward error:
    #    the backward error allowed is the residual tolerance relative to ||X|| (at least 64 eps)
    #    and the condition of the DARE grows like 1 / (1 - rho^2), rho the closed-loop spectral
    #    radius (the Stein operator X -> X - Acl' X Acl has inverse norm ~ 1/(1 - rho^2)).
    #    E.g. the paper machine (scipy_dare_17, rho = 1 - 2.2e-8) allows 1e-6 relative, the
    #    well-conditioned cases about 1e-14.
    rtol_x = max(64 * EPS, atol / x_norm) / (1.0 - rho_ref**2)

    # A covariance: symmetric, and positive semi-definite up to that forward error (scipy_dare_11
    # has a nearly singular X, smallest eigenvalue ~1e-11 against ||X|| ~ 50).
    assert np.array_equal(X, X.T)
    assert _min_eig(X) >= -rtol_x * x_norm
    for key, X_ref, slack in refs:
        scale = float(np.abs(X_ref).max())
        err = float(np.abs(X - X_ref).max()) / scale
        assert err <= rtol_x + slack, f"{case['id']}: |X - {key}| / |X| = {err:.3g}"
        K_ref = _control_gain(A, B, R, S, X_ref)
        np.testing.assert_allclose(
            ss.L, K_ref.T, rtol=0,
            atol=10 * (rtol_x + slack) * max(1.0, float(np.abs(K_ref).max())),
            err_msg=f"{case['id']}: gain vs the gain of {key}",
        )


@pytest.mark.parametrize("case", [c for c in CASES if not _why_invalid(c.values[0])])
def test_darex_solution_to_1e_10(case):
    """Every solvable case to 1e-10 relative (max norm) against its tightest reference, whatever
    its conditioning (scipy alone misses this on scipy_dare_17 by 2e-8 and on the badly scaled
    cases by 1e-13..1e-12): the solve is balanced and Newton-polished."""
    mats = _matrices(case)
    model = xhat.LinearModel(mats["A"].T, None, mats["B"].T, Q=mats["Q"], R=mats["R"],
                             S=mats["S"])
    X = xhat.steady_state(model).P
    _, X_ref, slack = _reference_solutions(case)[0]
    assert float(np.abs(X - X_ref).max() / np.abs(X_ref).max()) <= 1e-10 + slack


def _case(case_id: str) -> dict[str, Any]:
    for case in DATA["cases"] + DATA["extra_cases_not_in_scipy"]:
        if case["id"] == case_id:
            return case
    raise AssertionError(f"case {case_id} not in the reference file")


@pytest.mark.parametrize("variant", ["unseen_mode", "undriven_unit_mode"])
def test_no_stabilizing_solution_derived_from_darex_1(variant):
    """DAREX example 1 (scipy_dare_04) has a control A with the eigenvalue 1 (eig = 1, -0.5).

    Seen by no output (C = 0) the filter is not detectable; with Q = 0 the mode on the unit
    circle is not driven by noise and the DARE has no stabilizing solution. Either way the model
    admits no steady-state filter, which must be refused (and not returned as scipy's
    non-stabilizing answer).
    """
    mats = _matrices(_case("scipy_dare_04"))
    A, B, Q, R = mats["A"], mats["B"], mats["Q"], mats["R"]
    assert np.min(np.abs(np.linalg.eigvals(A) - 1.0)) < 1e-12
    if variant == "unseen_mode":
        model = xhat.LinearModel(A.T, None, np.zeros_like(B.T), Q=Q, R=R)
    else:
        model = xhat.LinearModel(A.T, None, B.T, Q=np.zeros_like(Q), R=R)
    with pytest.raises(xhat.NotDetectableError) as info:
        xhat.steady_state(model)
    assert _mentions(str(info.value), "model")
