"""The Riccati equation in the model's own units: accuracy against 60-digit references,
verdicts that do not depend on units, and the LMI designs polished to the same answer."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from systems import rescaled, steady_or_refused

import xhat
from xhat.riccati import balance

EPS = np.finfo(float).eps


def exact_riccati(model: xhat.LinearModel, start: np.ndarray) -> np.ndarray:
    """The stabilizing DARE solution by Newton's method in 60-digit arithmetic (from ``start``,
    a double-precision solution), each Stein equation solved through its Kronecker form."""
    import mpmath as mp

    with mp.workdps(60):
        A, C, Q, R, S, P = (mp.matrix(np.atleast_2d(x).tolist()) for x in
                            (model.A, model.C, model.Q, model.R, model.S, start))
        n = A.rows
        for _ in range(40):
            L = (A * P * C.T + S) * mp.inverse(C * P * C.T + R)
            F = A - L * C
            res = F * P * F.T + Q - S * L.T - L * S.T + L * R * L.T - P
            K = mp.eye(n * n)
            for i in range(n):
                for j in range(n):
                    for k in range(n):
                        for m in range(n):
                            K[i * n + j, k * n + m] -= F[i, k] * F[j, m]
            d = mp.lu_solve(K, mp.matrix([res[i, j] for i in range(n) for j in range(n)]))
            dP = mp.matrix(n, n)
            for i in range(n):
                for j in range(n):
                    dP[i, j] = d[i * n + j]
            P = P + dP
            if mp.norm(dP) <= mp.mpf(10) ** -45 * mp.norm(P):
                break
        return np.array(P.tolist(), dtype=float)


def relative_error(P: np.ndarray, exact: np.ndarray) -> float:
    """Entry by entry, in the units of the exact variances."""
    d = np.sqrt(np.diag(exact))
    return float(np.max(np.abs(P - exact) / np.outer(d, d)))


SLOW_INTEGRATOR = dict(A=[[1.0, 0.1], [0.0, 0.99]], C=[[1.0, 0.0]], Q=1e-8 * np.eye(2), R=1e8)


def _model(A, C, Q, R, S=None) -> xhat.LinearModel:
    return xhat.LinearModel(A, None, C, Q=Q, R=R, S=S)


def test_badly_scaled_model_is_solved_to_round_off():
    # scipy alone is off by 1e-5 here (the residual check passes all the same)
    model = _model(**SLOW_INTEGRATOR)
    ss = xhat.steady_state(model)
    assert relative_error(ss.P, exact_riccati(model, ss.P)) <= 1e-10


@pytest.mark.parametrize("q", [1e-12, 1e-14, 1e-16])
def test_tiny_process_noise_is_accepted_and_exact(q):
    # P = sqrt(q) (nearly), pole 1 - sqrt(q): slow, but a stationary filter exists
    model = _model(1.0, 1.0, q, 1.0)
    ss = xhat.steady_state(model)
    assert relative_error(ss.P, exact_riccati(model, ss.P)) <= 1e-10
    assert float(ss.P[0, 0]) == pytest.approx(np.sqrt(q), rel=1e-5)


def test_clock_in_seconds_is_the_clock_in_nanoseconds():
    # a clock's phase and frequency: Q = 1e-18 s^2 in seconds, 1 ns^2 in nanoseconds
    A, C = [[1.0, 1.0], [0.0, 1.0]], [[1.0, 0.0]]
    seconds = _model(A, C, np.diag([1e-18, 1e-20]), 1e-16)
    nanos = _model(A, C, np.diag([1.0, 1e-2]), 1e2)
    s, ns = xhat.steady_state(seconds), xhat.steady_state(nanos)
    np.testing.assert_allclose(s.P * 1e18, ns.P, rtol=1e-12)
    np.testing.assert_allclose(s.L, ns.L, rtol=1e-12)
    for est in (xhat.kalman(seconds), xhat.kalman(nanos)):  # accepted like steady_state
        assert est.A.shape == (2, 2)


def test_decoupled_states_of_very_different_scales_equal_each_alone():
    big = _model(0.9, 1.0, 1e4, 1e4)
    small = _model(1.0, 1.0, 1e-6, 1.0)
    both = _model(np.diag([0.9, 1.0]), np.eye(2), np.diag([1e4, 1e-6]), np.diag([1e4, 1.0]))
    P = xhat.steady_state(both).P
    assert P[0, 1] == 0.0
    assert P[0, 0] == pytest.approx(float(xhat.steady_state(big).P[0, 0]), rel=1e-13)
    assert P[1, 1] == pytest.approx(float(xhat.steady_state(small).P[0, 0]), rel=1e-13)


def test_balance_is_equivariant_under_power_of_two_scalings():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(3, 3))
    C = rng.normal(size=(2, 3))
    G = rng.normal(size=(3, 3))
    Q, R = G @ G.T, np.diag([3.0, 0.7])  # not at a rounding tie of the powers of two
    tx, ty = balance(A, C, Q, R)
    Tx, Ty = 2.0 ** np.array([30, -20, 7]), 2.0 ** np.array([-12, 40])
    tx2, ty2 = balance(Tx[:, None] * A / Tx, Ty[:, None] * C / Tx, Tx[:, None] * Q * Tx,
                       Ty[:, None] * R * Ty)
    np.testing.assert_array_equal(tx2 * Tx, tx)
    np.testing.assert_array_equal(ty2 * Ty, ty)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), log_tx=st.lists(st.floats(-9, 9), min_size=3,
                                                        max_size=3),
       log_ty=st.lists(st.floats(-9, 9), min_size=2, max_size=2))
def test_solution_and_verdicts_transform_exactly_with_the_units(seed, log_tx, log_ty):
    """x' = Tx x, y' = Ty y with factors in 1e-9..1e9: P' = Tx P Tx and L' = Tx L Ty^-1 to
    round-off, and a model is accepted (or refused) in every unit alike."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    A *= rng.uniform(0.5, 1.2) / max(abs(np.linalg.eigvals(A)))
    C = rng.normal(size=(2, 3))
    G = rng.normal(size=(5, 5))
    J = G @ G.T / 5 + 0.1 * np.eye(5)
    Tx, Ty = 10.0 ** np.array(log_tx), 10.0 ** np.array(log_ty)
    base = xhat.LinearModel(A, None, C, Q=J[:3, :3], R=J[3:, 3:], S=J[:3, 3:])
    moved = rescaled(base, Tx, Ty)
    if (ss := steady_or_refused(base, moved)) is None:
        return
    ss2 = xhat.steady_state(moved)
    back = ss2.P / Tx[:, None] / Tx
    assert relative_error(back, ss.P) <= 1e-10
    L_back = ss2.L / Tx[:, None] * Ty
    scale = np.sqrt(np.diag(ss.P))[:, None] / np.sqrt(np.diag(base.R))[None, :]
    assert float(np.max(np.abs(L_back - ss.L) / scale)) <= 1e-9
    np.testing.assert_allclose(np.sort_complex(ss2.poles), np.sort_complex(ss.poles),
                               atol=1e-9)


@pytest.mark.parametrize("spec", [SLOW_INTEGRATOR, dict(A=1.0, C=1.0, Q=1e-12, R=1.0)])
def test_lmi_and_robust_gains_meet_the_kalman_gain(spec):
    model = _model(**spec)
    ss = xhat.steady_state(model)
    for design in (xhat.lmi_gain(model), xhat.robust_gain([model])):
        np.testing.assert_allclose(design.L, ss.L, rtol=1e-10, atol=0)
        assert relative_error(design.P, ss.P) <= 1e-10


@pytest.mark.parametrize("units", [(1e-9, 1e9, 1e-9), (1.0, 1.0, 1.0), (1e9, 1e-9, 1e9)])
def test_detectability_verdict_does_not_depend_on_units(units):
    a, b, c = units  # x' = diag(a, b) x, y' = c y
    A, T = np.diag([1.2, 0.5]), np.array([a, b])

    def in_units(C):
        return _model(A, c * np.asarray(C) / T, np.diag(T**2), c**2)

    # the unstable mode 1.2 is invisible, whatever the units
    with pytest.raises(xhat.NotDetectableError, match="not seen by C"):
        xhat.steady_state(in_units([[0.0, 1.0]]))
    # ... and a weakly seen one is seen, in any units
    P = xhat.steady_state(in_units([[1e-3, 1.0]])).P / T[:, None] / T
    P1 = xhat.steady_state(_model(A, [[1e-3, 1.0]], np.eye(2), 1.0)).P
    assert relative_error(P, P1) <= 1e-10


def test_undriven_unit_circle_mode_is_refused_in_any_units():
    for t in (1e-9, 1.0, 1e9):
        model = _model(np.eye(2), [[t, t]], t**2 * np.array([[1.0, 1.0], [1.0, 1.0]]), 1.0)
        with pytest.raises(xhat.NotDetectableError):
            xhat.steady_state(model)


@pytest.mark.parametrize("log_t", [(-9.0, 9.0, 3.0), (6.0, -4.0, -9.0)])
def test_lmi_designs_transform_exactly_with_the_units(log_t):
    rng = np.random.default_rng(7)
    A = rng.normal(size=(2, 2))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    G = rng.normal(size=(3, 3))
    J = G @ G.T / 3 + 0.1 * np.eye(3)
    base = xhat.LinearModel(A, None, rng.normal(size=(1, 2)), Q=J[:2, :2], R=J[2:, 2:],
                            S=J[:2, 2:])
    tx, ty = 10.0 ** np.array(log_t[:2]), 10.0 ** np.array(log_t[2:])
    moved = rescaled(base, tx, ty)
    for design in (xhat.lmi_gain, lambda m: xhat.robust_gain([m])):
        d, d2 = design(base), design(moved)
        assert relative_error(d2.P / tx[:, None] / tx, d.P) <= 1e-10
        unit = np.sqrt(np.diag(d.P))[:, None] / np.sqrt(np.diag(base.R))[None, :]
        assert float(np.max(np.abs(d2.L / tx[:, None] * ty - d.L) / unit)) <= 1e-9
