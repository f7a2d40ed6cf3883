"""The full-information cost of the smoother's trajectory (``_smoothed_cost``), every step at
once, against the step-by-step sum it replaces; and the observation patterns it groups by."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import xhat
from xhat import _smoothed_cost
from xhat._generalized import generalized_inverse
from xhat.batch import observation_patterns


def _reference_cost(model, w, v, observed):
    """``sum_k z' J_k,oo^+ z`` one series and step at a time (the loop it replaces)."""
    n = w.shape[-1]
    steps = lambda M: M if M.ndim == 3 else M[None]  # noqa: E731
    Qx, Sxy, Ry = steps(model.Qx), steps(model.Sxy), steps(model.Ry)
    cost = np.zeros(len(w))
    for k in range(w.shape[1]):
        at = lambda M: M[min(k, len(M) - 1)]  # noqa: E731, B023
        joint = np.block([[at(Qx), at(Sxy)], [at(Sxy).T, at(Ry)]])
        for i in range(len(w)):
            obs = observed[i, k]
            idx = np.concatenate([np.arange(n), n + np.flatnonzero(obs)])
            z = np.concatenate([w[i, k], v[i, k][obs]])
            cost[i] += z @ generalized_inverse(joint[np.ix_(idx, idx)]) @ z
    return cost


def _models(N: int):
    rng = np.random.default_rng(11)
    n, p = 3, 2
    A = rng.standard_normal((n, n))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    C = rng.standard_normal((p, n))
    g = rng.standard_normal((n, 1))
    k = np.arange(N)[:, None, None]
    Q = np.eye(n) * (1.0 + 0.5 * np.sin(k / 3.0))  # per step
    S = 0.2 * np.ones((n, p)) * np.cos(k / 5.0)
    yield "constant", xhat.LinearModel(A, None, C, Q=np.eye(n), R=np.eye(p))
    yield "singular Q", xhat.LinearModel(A, None, C, Q=g @ g.T, R=np.eye(p))
    yield "per-step Q and S", xhat.LinearModel(A, None, C, Q=Q, R=2.0 * np.eye(p), S=S)
    yield "per-step A", xhat.LinearModel(A * (1 + 0.05 * np.sin(k / 4.0)), None, C,
                                         Q=g @ g.T + 0.1 * np.eye(n), R=np.eye(p))


@pytest.mark.parametrize("name, model", list(_models(30)))
def test_cost_equals_the_step_by_step_sum(name, model):
    rng = np.random.default_rng(12)
    S_, N = 3, 30
    n, p = model.n, model.p
    w = rng.standard_normal((S_, N, n))
    v = rng.standard_normal((S_, N, p))
    observed = rng.random((S_, N, p)) < 0.7
    got = _smoothed_cost.noise_cost(model, w, np.where(observed, v, np.nan), observed)
    ref = _reference_cost(model, w, v, observed)
    np.testing.assert_allclose(got, ref, rtol=1e-11)


def test_pieces_change_nothing(monkeypatch):
    model = dict(_models(40))["per-step Q and S"]
    rng = np.random.default_rng(13)
    w, v = rng.standard_normal((2, 40, 3)), rng.standard_normal((2, 40, 2))
    observed = rng.random((2, 40, 2)) < 0.6
    whole = _smoothed_cost.noise_cost(model, w, v, observed)
    monkeypatch.setattr(_smoothed_cost, "PIECE", 5)
    np.testing.assert_allclose(_smoothed_cost.noise_cost(model, w, v, observed), whole,
                               rtol=1e-14)


@pytest.mark.parametrize("name, model", list(_models(25)))
def test_batch_estimate_cost_is_that_of_its_residuals(name, model):
    """Through the public entry: the reported cost is J of the reported trajectory."""
    N = 25
    y = np.stack([xhat.simulate(model, N, np.zeros(3), seed=s).y for s in range(2)])
    y[0, [3, 9], 0] = np.nan
    y[1, 4] = np.nan
    P0 = np.zeros((3, 3)) if name == "singular Q" else np.eye(3)
    b = xhat.batch_estimate(model, y, x0=np.zeros(3), P0=P0)
    ref = _reference_cost(model, b.process_noise, b.measurement_noise, ~np.isnan(y))
    d0 = b.means[:, 0]
    if name != "singular Q":
        ref = ref + np.einsum("si,si->s", d0, d0)
    np.testing.assert_allclose(b.cost, ref, rtol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 70), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_observation_patterns_are_the_sorted_distinct_rows(p, M, seed):
    mask = np.random.default_rng(seed).random((M, p)) < 0.8
    found, which = observation_patterns(mask)
    ref, ref_which = np.unique(mask, axis=0, return_inverse=True)
    assert np.array_equal(found, ref)
    assert np.array_equal(which, ref_which.reshape(-1))
