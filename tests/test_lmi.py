"""The LMI designs: the lab's LMI against the Riccati equation, the robust gain's guarantee."""

import dataclasses

import numpy as np
import pytest
import scipy.linalg

import xhat
from xhat.lmi import LMIDesign, lmi_gain, robust_gain


def fixed_gain_covariance(model, L):
    """Steady-state error covariance of the predictor ``A - L C`` with gain L, independently."""
    Acl = model.A - L @ model.C
    assert np.max(np.abs(np.linalg.eigvals(Acl))) < 1
    IL = np.hstack([np.eye(model.n), -L])
    N = IL @ np.block([[model.Q, model.S], [model.S.T, model.R]]) @ IL.T
    return scipy.linalg.solve_discrete_lyapunov(Acl, N)


def riccati_map(model, P):
    A, C, Q, R, S = model.A, model.C, model.Q, model.R, model.S
    K = A @ P @ C.T + S
    return A @ P @ A.T + Q - K @ np.linalg.solve(C @ P @ C.T + R, K.T)


def min_eig(M):
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[0])


def spectral_radius(M):
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def random_model(seed, *, correlated):
    """A random detectable model, n up to 5, p up to 3, A possibly unstable, Q possibly singular."""
    rng = np.random.default_rng(seed)
    n, p = int(rng.integers(1, 6)), int(rng.integers(1, 4))
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.3, 1.3) / spectral_radius(A)
    C = rng.standard_normal((p, n))
    k = n + p if seed % 3 else p + 1  # every third model: Q of low rank
    G = rng.standard_normal((n + p, k))
    J = G @ G.T + np.diag(np.r_[np.zeros(n), 0.1 * np.ones(p)])
    S = J[:n, n:] if correlated else None
    Q = J[:n, :n] if correlated else J[:n, :n] - J[:n, n:] @ np.linalg.solve(J[n:, n:], J[n:, :n])
    return xhat.LinearModel(A, None, C, Q=Q, R=J[n:, n:], S=S)


# ---------------------------------------------------------------------------------------------
# lmi_gain: the lab's LMI is the steady-state Kalman filter


def test_tank_gain_is_the_labs_and_the_riccati_gain(lab_reference):
    design = lmi_gain(xhat.tank())
    ss = xhat.steady_state(xhat.tank())
    assert round(float(design.L[0, 0]), 4) == lab_reference["steady_state"]["L"]  # 0.3981
    assert round(float(design.P[0, 0]), 4) == lab_reference["steady_state"]["P"]
    np.testing.assert_allclose(design.L, ss.L, rtol=0, atol=1e-8)
    np.testing.assert_allclose(design.P, ss.P, rtol=1e-8)
    assert design.status == "optimal"
    assert isinstance(design, LMIDesign)


CASES = [(seed, correlated) for seed in range(12) for correlated in (False, True)]


@pytest.mark.parametrize(("seed", "correlated"), CASES)
def test_lmi_gain_equals_the_dare_on_random_detectable_models(seed, correlated):
    model = random_model(seed, correlated=correlated)
    ss = xhat.steady_state(model)  # scipy's Schur-method DARE: an independent route
    design = lmi_gain(model)
    scale = max(1.0, float(np.linalg.norm(ss.L, 2)))
    assert float(np.linalg.norm(design.L - ss.L, 2)) <= 1e-8 * scale
    assert float(np.linalg.norm(design.P - ss.P, 2)) <= 1e-8 * float(np.linalg.norm(ss.P, 2))
    assert design.L.shape == (model.n, model.p) and design.P.shape == (model.n, model.n)


@pytest.mark.parametrize(("seed", "correlated"), CASES[::3])
def test_raw_lmi_solution_is_a_riccati_bound_close_to_the_dare(seed, correlated):
    model = random_model(seed, correlated=correlated)
    ss = xhat.steady_state(model)
    design = lmi_gain(model)
    raw_P, raw_L = design.report["raw_P"], design.report["raw_L"]
    norm = float(np.linalg.norm(ss.P, 2))
    # P >= Ric(P): an upper bound on the error covariance, to the solver's tolerance (1e-8).
    assert min_eig(raw_P - riccati_map(model, raw_P)) >= -1e-6 * norm
    assert design.report["raw_riccati_slack"] >= -1e-6
    # and the smallest one: P_ss, to about the solver's tolerance ...
    assert float(np.linalg.norm(raw_P - ss.P, 2)) <= 1e-4 * norm
    # ... while the gain, on which the cost is flat at the optimum, is only about its square root
    # accurate; the Newton refinement takes it the rest of the way.
    assert float(np.linalg.norm(raw_L - ss.L, 2)) <= 1e-2 * max(1.0, np.linalg.norm(ss.L, 2))
    assert design.report["refinement_gain_change"] == pytest.approx(
        float(np.linalg.norm(design.L - raw_L, 2)))
    assert 1 <= design.report["refinement_iterations"] <= 6


def test_report_carries_the_solver_statistics():
    report = lmi_gain(xhat.tank()).report
    assert report["solver"] == "CLARABEL"
    assert report["iterations"] > 0 and report["solve_time"] >= 0
    assert report["optimal_value"] == pytest.approx(0.46021325, rel=1e-6)  # trace(X) = P_ss


@pytest.mark.parametrize(
    "model",
    [
        # Q of rank one, P_ss > 0 (the noise reaches both states through A)
        xhat.LinearModel([[1.1, 1.0], [0.0, 0.8]], None, [[1.0, 0.0]], Q=np.diag([0.0, 1.0]),
                         R=0.5),
        # P_ss singular: a stable mode the noise never drives (the LMI optimum is at Y -> inf)
        xhat.LinearModel(np.diag([0.5, 0.9]), None, [[1.0, 1.0]], Q=np.diag([0.0, 1.0]), R=1.0),
        # no process noise at all, unstable: P_ss > 0 from the unstable mode alone
        xhat.LinearModel(1.2, None, 1.0, Q=0.0, R=1.0),
    ],
    ids=["rank-one-Q", "singular-P", "zero-Q-unstable"],
)
def test_singular_process_noise(model):
    ss = xhat.steady_state(model)
    design = lmi_gain(model)
    np.testing.assert_allclose(design.L, ss.L, rtol=0, atol=1e-8)
    np.testing.assert_allclose(design.P, ss.P, rtol=0, atol=1e-8 * max(1, np.linalg.norm(ss.P)))


def test_design_is_immutable():
    design = lmi_gain(xhat.tank())
    with pytest.raises(dataclasses.FrozenInstanceError):
        design.L = np.zeros((1, 1))
    with pytest.raises(ValueError, match="read-only"):
        design.L[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        design.report["raw_P"][0, 0] = 1.0


def test_lmi_gain_refuses_bad_input():
    with pytest.raises(xhat.ShapeError, match="model"):
        lmi_gain("tank")
    with pytest.raises(xhat.ShapeError, match="solver"):
        lmi_gain(xhat.tank(), solver="NO_SUCH_SOLVER")
    with pytest.raises(xhat.ShapeError, match=r"solver.*semidefinite"):
        lmi_gain(xhat.tank(), solver="OSQP")  # installed, but a QP solver
    with pytest.raises(xhat.ShapeError, match="solver"):
        lmi_gain(xhat.tank(), solver=None)
    undetectable = xhat.LinearModel(np.diag([1.2, 0.5]), None, [[0.0, 1.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.NotDetectableError, match="detectable"):
        lmi_gain(undetectable)
    with pytest.raises(xhat.NotDetectableError, match="unit circle"):
        lmi_gain(xhat.LinearModel(1.0, None, 1.0, Q=0.0, R=1.0))


def test_lowercase_solver_name_is_accepted():
    assert lmi_gain(xhat.tank(), solver="clarabel").report["solver"] == "CLARABEL"


# ---------------------------------------------------------------------------------------------
# robust_gain: one gain, a guaranteed bound on every model of the polytope

KV = (0.08, 0.12)


@pytest.fixture(scope="module")
def tank_design():
    return robust_gain([xhat.tank(kv=kv) for kv in KV])


def test_robust_bound_holds_on_every_vertex_and_in_between(tank_design):
    L, P = tank_design.L, tank_design.P
    for kv in (0.08, 0.09, 0.1, 0.11, 0.12):
        actual = fixed_gain_covariance(xhat.tank(kv=kv), L)
        assert min_eig(P - actual) >= -1e-8, kv
    # The tank's A = exp(-kv) is curved in kv; the theorem covers the segment between the vertex
    # matrices, so check that too.
    a, b = xhat.tank(kv=KV[0]), xhat.tank(kv=KV[1])
    for t in np.linspace(0, 1, 7):
        mid = xhat.LinearModel((1 - t) * a.A + t * b.A, None, (1 - t) * a.C + t * b.C, Q=a.Q,
                               R=a.R)
        assert min_eig(P - fixed_gain_covariance(mid, L)) >= -1e-8, t
    assert np.all(tank_design.report["vertex_slack"] >= -1e-12)
    assert tank_design.report["certificate_scale"] >= 0


def test_nominal_riccati_gain_breaks_the_guarantees_the_robust_gain_keeps(tank_design):
    nominal = xhat.steady_state(xhat.tank())
    worst = xhat.tank(kv=0.08)
    # The nominal design promises P_ss = 0.4602; at the slow vertex its error covariance is 22 %
    # larger, beyond its own promise ...
    actual = fixed_gain_covariance(worst, nominal.L)
    assert float(actual[0, 0]) > 1.2 * float(nominal.P[0, 0])
    # ... and beyond the robust bound too (by a little: the robust gain is the minimax gain),
    assert min_eig(tank_design.P - actual) < -1e-6
    # while the robust gain's actual covariance stays below its bound at every vertex.
    for kv in KV:
        assert min_eig(tank_design.P - fixed_gain_covariance(xhat.tank(kv=kv), tank_design.L)) >= 0


def test_pole_radius_met_on_every_vertex_where_the_nominal_gain_misses_it():
    radius = 0.88
    nominal = xhat.steady_state(xhat.tank()).L
    assert spectral_radius(xhat.tank(kv=0.08).A - nominal @ xhat.tank(kv=0.08).C) > 0.89
    design = robust_gain([xhat.tank(kv=kv) for kv in KV], radius=radius)
    for kv in (0.08, 0.09, 0.1, 0.11, 0.12):
        m = xhat.tank(kv=kv)
        assert spectral_radius(m.A - design.L @ m.C) <= radius * (1 + 1e-6), kv
        assert min_eig(design.P - fixed_gain_covariance(m, design.L)) >= -1e-8, kv
    np.testing.assert_array_less(design.report["spectral_radii"], radius * (1 + 1e-6))


def test_robust_gain_stabilizes_a_range_where_the_nominal_gain_diverges():
    # y = c x with the sensor gain c known only to lie in [0.5, 2]; the Kalman gain for c = 1
    # puts the pole at 1.5 - 2 L = -1.27 when c = 2, so its error covariance is infinite there.
    def model(c):
        return xhat.LinearModel(1.5, None, c, Q=0.1, R=0.01)

    nominal = xhat.steady_state(model(1.0)).L
    assert spectral_radius(model(2.0).A - nominal @ model(2.0).C) > 1
    design = robust_gain([model(0.5), model(2.0)])
    for c in np.linspace(0.5, 2.0, 13):
        assert min_eig(design.P - fixed_gain_covariance(model(c), design.L)) >= -1e-8, c


def test_one_vertex_is_the_kalman_filter():
    model = random_model(5, correlated=True)
    ss = xhat.steady_state(model)
    design = robust_gain([model])
    np.testing.assert_allclose(design.P, ss.P, rtol=1e-4, atol=1e-4 * np.linalg.norm(ss.P))
    assert float(np.linalg.norm(design.L - ss.L)) <= 1e-3 * max(1, np.linalg.norm(ss.L))


def test_bound_holds_on_the_hull_and_along_a_switching_model():
    rng = np.random.default_rng(11)
    n, p = 3, 2
    A0 = rng.standard_normal((n, n))
    A0 *= 0.95 / spectral_radius(A0)
    C0 = rng.standard_normal((p, n))
    vertices = []
    for _ in range(3):
        G = rng.standard_normal((n + p, n + p))
        J = G @ G.T / 5
        vertices.append(xhat.LinearModel(A0 + 0.1 * rng.standard_normal((n, n)), None,
                                         C0 + 0.1 * rng.standard_normal((p, n)),
                                         Q=J[:n, :n], R=J[n:, n:], S=J[:n, n:]))
    design = robust_gain(vertices)
    L, P = design.L, design.P
    tol = 1e-8 * float(np.linalg.norm(P, 2))

    def blend(w):
        return xhat.LinearModel(*(sum(wi * getattr(v, k) for wi, v in zip(w, vertices, strict=True))
                                  for k in "ABC"),
                                **{k: sum(wi * getattr(v, k) for wi, v in
                                          zip(w, vertices, strict=True)) for k in "QRS"})

    for v in vertices:
        assert min_eig(P - fixed_gain_covariance(v, L)) >= -tol
    for w in rng.dirichlet(np.ones(3), 10):
        assert min_eig(P - fixed_gain_covariance(blend(w), L)) >= -tol
    # A model that jumps around inside the hull every step: the covariance recursion stays below P.
    IL = np.hstack([np.eye(n), -L])
    Pk = np.zeros((n, n))
    for w in rng.dirichlet(np.ones(3), 200):
        m = blend(w)
        Acl = m.A - L @ m.C
        Pk = Acl @ Pk @ Acl.T + IL @ np.block([[m.Q, m.S], [m.S.T, m.R]]) @ IL.T
        assert min_eig(P - Pk) >= -tol


def test_no_common_gain_is_an_infeasible_error():
    # c = -1 and c = 1: the hull contains c = 0, where the unstable mode is invisible.
    models = [xhat.LinearModel(1.5, None, c, Q=0.1, R=0.01) for c in (-1.0, 1.0)]
    with pytest.raises(xhat.InfeasibleError, match="status"):
        robust_gain(models)
    # |1.5 - 0.5 L| <= 0.8 and |1.5 - 2 L| <= 0.8 have no common solution L.
    models = [xhat.LinearModel(1.5, None, c, Q=0.1, R=0.01) for c in (0.5, 2.0)]
    with pytest.raises(xhat.InfeasibleError, match="status"):
        robust_gain(models, radius=0.8)


def test_robust_gain_refuses_bad_input():
    tank = xhat.tank()
    with pytest.raises(xhat.ShapeError, match=r"models.*empty"):
        robust_gain([])
    with pytest.raises(xhat.ShapeError, match="models"):
        robust_gain(tank)  # a model, not a list of them
    with pytest.raises(xhat.ShapeError, match=r"models\[1\]"):
        robust_gain([tank, "tank"])
    two_states = xhat.LinearModel(np.eye(2) * 0.5, None, [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.ShapeError, match=r"models\[1\].*n = 1"):
        robust_gain([tank, two_states])
    two_outputs = xhat.LinearModel(0.5, None, [[1.0], [1.0]], Q=1.0, R=np.eye(2))
    with pytest.raises(xhat.ShapeError, match=r"models\[1\].*p = 1"):
        robust_gain([tank, two_outputs])
    with pytest.raises(xhat.ShapeError, match="solver"):
        robust_gain([tank], solver="NO_SUCH_SOLVER")
    undetectable = xhat.LinearModel(np.diag([1.2, 0.5]), None, [[0.0, 1.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.NotDetectableError, match=r"models\[1\].*detectable"):
        robust_gain([two_states, undetectable])
    for radius in (0.0, -0.5, 1.5, float("nan"), "0.9", True):
        with pytest.raises(xhat.ShapeError, match="radius"):
            robust_gain([tank], radius=radius)
