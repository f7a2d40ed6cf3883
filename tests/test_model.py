import numpy as np
import pytest
import scipy.linalg

import xhat


def test_tank_matches_the_lab_discretization(lab_reference):
    m = xhat.tank()
    kv, kb, T = (lab_reference["model"][k] for k in ("kv", "kb", "T"))
    assert m.A[0, 0] == pytest.approx(np.exp(-kv * T), rel=1e-14)
    assert m.B[0, 0] == pytest.approx((1 - np.exp(-kv * T)) * kb / kv, rel=1e-12)
    assert m.C[0, 0] == kv
    assert m.D[0, 0] == 0.0
    assert round(float(m.A[0, 0]), 12) == 0.904837418036
    assert round(float(m.B[0, 0]), 12) == 1.903251639281
    assert (m.n, m.m, m.p) == (1, 1, 1)


def test_from_continuous_matches_integral_form():
    rng = np.random.default_rng(0)
    Ac = rng.standard_normal((3, 3))
    Bc = rng.standard_normal((3, 2))
    T = 0.3
    m = xhat.LinearModel.from_continuous(Ac, Bc, np.eye(3)[:2], T=T, Q=np.eye(3), R=np.eye(2))
    # Bd = int_0^T exp(A s) ds B, by dense quadrature of the matrix exponential
    s = np.linspace(0, T, 2001)
    vals = np.array([scipy.linalg.expm(Ac * si) for si in s])
    integral = np.trapezoid(vals, s, axis=0)
    np.testing.assert_allclose(m.A, scipy.linalg.expm(Ac * T), rtol=1e-12)
    np.testing.assert_allclose(m.B, integral @ Bc, rtol=1e-6, atol=1e-9)


def test_model_is_immutable():
    m = xhat.tank()
    with pytest.raises(ValueError):
        m.A[0, 0] = 1.0
    with pytest.raises(AttributeError):
        m.A = np.eye(1)


def test_vectors_and_scalars_for_a_scalar_system():
    m = xhat.LinearModel([0.5], [1.0], [2.0], Q=[[0.1]], R=0.2)
    assert m.A.shape == m.B.shape == m.C.shape == (1, 1)
    m2 = xhat.LinearModel(np.eye(2), [1.0, 0.0], [1.0, 1.0], Q=np.eye(2), R=1.0)
    assert m2.B.shape == (2, 1) and m2.C.shape == (1, 2)


def test_no_input_model():
    m = xhat.LinearModel(0.5, None, 1.0, Q=1.0, R=1.0)
    assert m.m == 0 and not m.inputs_required


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(A=np.ones((2, 3)), B=None, C=np.ones((1, 2)), Q=np.eye(2), R=1.0), "A"),
        (dict(A=np.eye(2), B=np.ones((3, 1)), C=np.ones((1, 2)), Q=np.eye(2), R=1.0), "B"),
        (dict(A=np.eye(2), B=None, C=np.ones((1, 3)), Q=np.eye(2), R=1.0), "C"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 2)), D=np.ones((2, 1)),
              Q=np.eye(2), R=1.0), "D"),
        (dict(A=np.eye(2), B=None, C=np.ones((1, 2)), Q=np.eye(3), R=1.0), "Q"),
        (dict(A=np.eye(2), B=None, C=np.ones((1, 2)), Q=[[1.0, 0.5], [0.0, 1.0]], R=1.0), "Q"),
        (dict(A=np.eye(2), B=None, C=np.ones((1, 2)), Q=-np.eye(2), R=1.0), "Q"),
        (dict(A=np.eye(2), B=None, C=np.ones((1, 2)), Q=np.eye(2), R=0.0), "R"),
        (dict(A=np.eye(2), B=None, C=np.ones((1, 2)), Q=np.eye(2), R=-1.0), "R"),
        (dict(A=[[np.nan, 0], [0, 1]], B=None, C=np.ones((1, 2)), Q=np.eye(2), R=1.0), "A"),
        (dict(A=np.eye(2) * 1j, B=None, C=np.ones((1, 2)), Q=np.eye(2), R=1.0), "A"),
        (dict(A="abc", B=None, C=np.ones((1, 2)), Q=np.eye(2), R=1.0), "A"),
        (dict(A=np.eye(2), B=None, C=np.ones((1, 2)), Q=np.eye(2), R=1.0,
              S=[[5.0], [0.0]]), "S"),
    ],
)
def test_bad_models_are_refused_with_the_argument_named(kwargs, name):
    with pytest.raises(xhat.XhatError, match=rf"\b{name}\b") as info:
        xhat.LinearModel(**kwargs)
    assert isinstance(info.value, ValueError)


def test_round_off_asymmetry_is_symmetrized():
    Q = np.array([[1.0, 0.2], [0.2 + 1e-14, 1.0]])
    m = xhat.LinearModel(np.eye(2) * 0.5, None, np.ones((1, 2)), Q=Q, R=1.0)
    np.testing.assert_array_equal(m.Q, m.Q.T)


def test_from_continuous_rejects_bad_sample_time():
    with pytest.raises(xhat.XhatError, match="T"):
        xhat.LinearModel.from_continuous(-1.0, 1.0, 1.0, T=0.0, Q=1.0, R=1.0)


def test_a_model_without_states_is_refused_naming_A():
    A = np.zeros((0, 0))
    with pytest.raises(xhat.ShapeError, match=r"A: expected at least one state"):
        xhat.LinearModel(A, None, np.zeros((1, 0)), Q=np.zeros((0, 0)), R=1.0)
    with pytest.raises(xhat.ShapeError, match=r"A: expected at least one state"):
        xhat.LinearModel.from_continuous(A, None, np.zeros((1, 0)), T=1.0, Q=np.zeros((0, 0)),
                                         R=1.0)


def test_model_entries_beyond_float64_are_refused_naming_the_matrix():
    with pytest.raises(xhat.DataError, match=r"A: expected finite values, got int of about "
                                             r"10\*\*400 at index \(0, 0\)"):
        xhat.LinearModel([[10**400]], None, 1.0, Q=1.0, R=1.0)
    with pytest.raises(xhat.DataError, match=r"kb: expected finite values"):
        xhat.tank(kb=10**400)
    with pytest.raises(xhat.DataError, match=r"T: expected finite values"):
        xhat.LinearModel.from_continuous(-1.0, 1.0, 1.0, T=10**400, Q=1.0, R=1.0)


# Continuous-time process noise, discretized by Van Loan's method (as MATLAB's kalmd)


@pytest.mark.parametrize(("k", "T"), [(0.1, 1.0), (2.0, 0.3), (1000.0, 1.0), (1e-9, 2.0)])
def test_continuous_noise_of_a_scalar_system_matches_the_closed_form(k, T):
    qc = 0.7
    m = xhat.LinearModel.from_continuous(-k, 1.0, 1.0, T=T, Qc=qc, R=0.1)
    exact = qc * -np.expm1(-2 * k * T) / (2 * k)
    assert m.Q[0, 0] == pytest.approx(exact, rel=1e-12)
    assert m.A[0, 0] == pytest.approx(np.exp(-k * T), rel=1e-14)


def test_continuous_noise_matches_quadrature_of_the_integral():
    import scipy.integrate

    rng = np.random.default_rng(3)
    A = rng.standard_normal((3, 3))
    G = rng.standard_normal((3, 3))
    Qc = G @ G.T
    T = 0.4
    m = xhat.LinearModel.from_continuous(A, rng.standard_normal((3, 1)), np.eye(3)[:2], T=T,
                                         Qc=Qc, R=np.eye(2))

    def integrand(s):
        E = scipy.linalg.expm(A * s)
        return E @ Qc @ E.T

    integral, _ = scipy.integrate.quad_vec(integrand, 0.0, T, epsabs=1e-13, epsrel=1e-13)
    np.testing.assert_allclose(m.Q, integral, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(m.Q, m.Q.T)
    np.testing.assert_allclose(m.A, scipy.linalg.expm(A * T), rtol=1e-12)


def test_continuous_noise_is_positive_semi_definite_also_when_singular():
    rng = np.random.default_rng(4)
    for _ in range(20):
        A = rng.standard_normal((3, 3))
        b = rng.standard_normal((3, 1))
        m = xhat.LinearModel.from_continuous(A, None, np.ones(3), T=rng.uniform(0.01, 2.0),
                                             Qc=b @ b.T, R=1.0)
        w = np.linalg.eigvalsh(m.Q)
        assert w[0] >= -1e-12 * w[-1]
    # a state the noise does not reach, uncoupled, stays exactly noise-free
    m = xhat.LinearModel.from_continuous(np.diag([-1.0, -2.0]), None, [1.0, 1.0], T=1.0,
                                         Qc=np.diag([1.0, 0.0]), R=1.0)
    assert m.Q[1, 1] == m.Q[0, 1] == 0.0
    assert m.Q[0, 0] == pytest.approx(-np.expm1(-2.0) / 2, rel=1e-12)


def test_continuous_noise_over_a_short_sample_is_intensity_times_time():
    rng = np.random.default_rng(5)
    A = rng.standard_normal((2, 2))
    Qc = np.array([[2.0, 0.3], [0.3, 1.0]])
    for T in (1e-4, 1e-6):
        m = xhat.LinearModel.from_continuous(A, None, [1.0, 0.0], T=T, Qc=Qc, R=1.0)
        # Q = Qc T + (A Qc + Qc A') T^2 / 2 + O(T^3)
        np.testing.assert_allclose(m.Q, Qc * T + (A @ Qc + Qc @ A.T) * T**2 / 2,
                                   rtol=1e-7 * T / 1e-4 + 1e-11)
        np.testing.assert_allclose(m.Q / T, Qc, rtol=10 * T * np.abs(A).sum())


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(Q=0.1, Qc=0.1), r"\bQ\b.*\bQc\b.*both"),
        (dict(), r"\bQ\b.*\bQc\b.*neither"),
        (dict(Qc=np.eye(3)), r"\bQc\b"),
        (dict(Qc=[[1.0, 2.0], [2.0, 1.0]]), r"\bQc\b.*semi-definite"),
        (dict(Qc=-np.eye(2)), r"\bQc\b.*negative"),
        (dict(Qc=[[1.0, 0.5], [0.0, 1.0]]), r"\bQc\b.*symmetric"),
        (dict(Qc=[[np.nan, 0.0], [0.0, 1.0]]), r"\bQc\b.*finite"),
        (dict(Qc="abc"), r"\bQc\b"),
    ],
)
def test_bad_continuous_noise_is_refused_naming_the_argument(kwargs, pattern):
    with pytest.raises(xhat.XhatError, match=pattern) as info:
        xhat.LinearModel.from_continuous(-np.eye(2), None, [1.0, 1.0], T=1.0, R=1.0, **kwargs)
    assert isinstance(info.value, ValueError)


def test_a_fits_candidate_model_equals_the_validated_one():
    """``_with_valid_noise`` (a fit's candidates, not validated again) builds the same model
    as ``replace``, with and without noise inputs."""
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    plain = xhat.LinearModel(A, None, np.eye(2), Q=np.eye(2), R=np.eye(2))
    noisy = xhat.LinearModel(A, None, np.eye(2), Q=[[1.0]], R=np.eye(2), G=[[1.0], [0.5]],
                             H=[[0.2], [0.0]])
    for model, Q, R, S in ((plain, [[0.3, 0.1], [0.1, 0.2]], [[0.5, 0.0], [0.0, 0.4]],
                            [[0.01, 0.0], [0.0, 0.02]]),
                           (noisy, [[0.3]], [[0.5, 0.1], [0.1, 0.4]], [[0.01, 0.02]])):
        fast = model._with_valid_noise(np.array(Q), np.array(R), np.array(S))
        slow = model.replace(Q=Q, R=R, S=S)
        for name in ("A", "B", "C", "D", "Q", "R", "S", "G", "H", "Qx", "Ry", "Sxy"):
            assert np.array_equal(getattr(fast, name), getattr(slow, name)), name
        assert fast.has_noise_inputs == slow.has_noise_inputs
        assert not fast.Q.flags.writeable and not fast.Ry.flags.writeable
