"""The size-compiled converged tail (``_steady_tail``) against the generic mean recursion: the
same bits, for every output, batch form and gap pattern that reaches it."""

import numpy as np
import pytest

import xhat
from xhat import _steady_tail


def _model(n: int, p: int, m: int, seed: int) -> xhat.LinearModel:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    G = rng.standard_normal((n, n))
    H = rng.standard_normal((p, p))
    return xhat.LinearModel(A, rng.standard_normal((n, m)) if m else None,
                            rng.standard_normal((p, n)),
                            rng.standard_normal((p, m)) if m else None,
                            Q=G @ G.T / n + 0.1 * np.eye(n), R=H @ H.T / p + 0.1 * np.eye(p))


@pytest.fixture
def counted(monkeypatch):
    """Every converged tail takes the compiled kernel; the calls are counted."""
    calls = []
    run = _steady_tail.steady_tail

    def spy(*args):
        calls.append(args[8].shape)
        return run(*args)

    monkeypatch.setattr(_steady_tail, "LONG", 1)
    monkeypatch.setattr(_steady_tail, "steady_tail", spy)
    return calls


def _generic(monkeypatch, fn):
    with monkeypatch.context() as mp:
        mp.setattr(_steady_tail, "LONG", 10**18)
        return fn()


FIELDS = ("predicted_means", "filtered_means", "innovations", "log_likelihood",
          "predicted_covariances", "gains")


@pytest.mark.parametrize("n, p, m", [(4, 2, 1), (2, 3, 0), (3, 1, 2)])
def test_tail_equals_the_generic_loops_bit_for_bit(n, p, m, counted, monkeypatch):
    model = _model(n, p, m, seed=n + 10 * p + 100 * m)
    S, N = 3, 400
    rng = np.random.default_rng(1)
    u = rng.standard_normal((S, N, m)) if m else None
    y = np.stack([xhat.simulate(model, u[s] if m else N, rng.standard_normal(n), seed=s).y
                  for s in range(S)])
    y[:, 3, 0] = np.nan  # a gap before convergence: the tail starts after it
    x0 = rng.standard_normal((S, n))
    for store in ("all", "means"):
        def run(store=store):
            return xhat.kalman_filter(model, y, u, x0=x0, P0=np.eye(n), store=store)

        fast = run()
        slow = _generic(monkeypatch, run)
        for f in FIELDS:
            a, b = getattr(fast, f, None), getattr(slow, f, None)
            if a is not None:
                assert np.array_equal(a, b, equal_nan=True), (store, f)
    assert counted, "the compiled tail never ran"


def test_shared_input_and_prior_across_series(counted, monkeypatch):
    model = _model(4, 2, 1, seed=3)
    N = 300
    u = np.sin(np.arange(N) / 7.0)
    Y = np.stack([xhat.simulate(model, u, np.zeros(4), seed=s).y for s in range(4)])

    def run():
        return xhat.kalman_filter(model, Y, u, x0=np.zeros(4), P0=np.eye(4))

    fast, slow = run(), _generic(monkeypatch, run)
    assert counted
    for f in FIELDS:
        assert np.array_equal(getattr(fast, f), getattr(slow, f)), f


def test_only_small_constant_models_with_long_tails_take_it():
    assert _steady_tail.use_tail(4, 2, 1, _steady_tail.LONG)
    assert not _steady_tail.use_tail(4, 2, 1, _steady_tail.LONG - 1)
    assert not _steady_tail.use_tail(_steady_tail.SMALL + 1, 2, 1, 10**9)


def test_a_time_varying_model_keeps_the_generic_loops(counted):
    model = _model(2, 1, 0, seed=4)
    N = 50
    A = np.broadcast_to(model.A, (N, 2, 2)).copy()
    tv = xhat.LinearModel(A, None, model.C, Q=model.Q, R=model.R)
    y = xhat.simulate(model, N, np.zeros(2), seed=1).y
    r_tv = xhat.kalman_filter(tv, y, x0=np.zeros(2), P0=np.eye(2))
    assert not counted
    r = xhat.kalman_filter(model, y, x0=np.zeros(2), P0=np.eye(2))
    np.testing.assert_allclose(r_tv.predicted_means, r.predicted_means, rtol=1e-12, atol=1e-12)
