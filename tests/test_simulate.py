import numpy as np
import pytest

import xhat


def test_same_seed_same_record_and_rises_to_equilibrium():
    m = xhat.tank()
    a = xhat.simulate(m, np.ones(400), 10.0, seed=3)
    b = xhat.simulate(m, np.ones(400), 10.0, seed=3)
    c = xhat.simulate(m, np.ones(400), 10.0, seed=4)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y, b.y)
    assert not np.array_equal(a.y, c.y)
    assert a.x[0, 0] == 10.0
    equilibrium = m.B[0, 0] / (1 - m.A[0, 0])
    assert equilibrium == pytest.approx(20.0, rel=1e-12)
    assert abs(np.mean(a.x[200:, 0]) - equilibrium) < 0.5


def test_record_satisfies_the_model_equations():
    rng = np.random.default_rng(1)
    n, m, p = 3, 2, 2
    G = rng.standard_normal((n + p, n + p))
    J = G @ G.T
    model = xhat.LinearModel(rng.standard_normal((n, n)) * 0.3, rng.standard_normal((n, m)),
                             rng.standard_normal((p, n)), rng.standard_normal((p, m)),
                             Q=J[:n, :n], R=J[n:, n:], S=J[:n, n:])
    u = rng.standard_normal((50, m))
    t = xhat.simulate(model, u, np.zeros(n), seed=2)
    np.testing.assert_allclose(t.x[1:], t.x[:-1] @ model.A.T + u @ model.B.T + t.w, atol=1e-12)
    np.testing.assert_allclose(t.y, t.x[:-1] @ model.C.T + u @ model.D.T + t.v, atol=1e-12)


def test_noise_has_the_model_covariance():
    rng = np.random.default_rng(1)
    G = rng.standard_normal((3, 3))
    J = G @ G.T + 0.1 * np.eye(3)
    model = xhat.LinearModel(0.5 * np.eye(2), None, [[1.0, 0.0]], Q=J[:2, :2], R=J[2:, 2:],
                             S=J[:2, 2:])
    t = xhat.simulate(model, 200_000, np.zeros(2), seed=0)
    emp = np.cov(np.hstack([t.w, t.v]).T)
    # standard error of a covariance estimate ~ sqrt(2/N) * scale; 6 sigma
    assert np.max(np.abs(emp - J)) < 6 * np.sqrt(2 / 200_000) * np.max(np.diag(J))


def test_bad_arguments():
    m = xhat.tank()
    with pytest.raises(xhat.XhatError, match="u"):
        xhat.simulate(m, np.ones((5, 2)), 10.0)
    with pytest.raises(xhat.XhatError, match="x0"):
        xhat.simulate(m, np.ones(5), [1.0, 2.0])
    with pytest.raises(xhat.XhatError, match="u"):
        xhat.simulate(m, None, 10.0)
    with pytest.raises(xhat.XhatError, match="u"):
        xhat.simulate(m, [1.0, np.nan], 10.0)
    with pytest.raises(xhat.XhatError, match="model"):
        xhat.simulate("tank", np.ones(5), 10.0)
