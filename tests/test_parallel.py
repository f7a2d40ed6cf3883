"""Batched work on several threads gives exactly the one-thread results."""

import numpy as np
import pytest
from systems import random_model, record

import xhat
from xhat import parallel


@pytest.fixture
def batch():
    rng = np.random.default_rng(0)
    model = random_model(rng, 3, 2, 1)
    S, N = 64, 400  # 25 600 series-steps: above parallel.MIN_WORK, so threads are used
    u = rng.standard_normal((N, 1))
    y = np.stack([record(model, N, seed)[1] for seed in range(S)])
    gappy = y.copy()
    gappy[rng.random(y.shape) < 0.1] = np.nan
    return model, y, gappy, u


def _runs(model, y, u):
    x0, P0 = np.zeros(model.n), np.eye(model.n)
    k = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    s = xhat.rts_smoother(model, y, u, x0=x0, P0=P0)
    b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    f = xhat.steady_state_filter(model, y if not np.isnan(y).any() else np.nan_to_num(y), u,
                                 x0=x0)
    return [k.predicted_means, k.filtered_means, k.log_likelihood, k.predicted_covariances,
            s.means, s.covariances, b.means, b.cost, f.predicted_means, f.log_likelihood]


@pytest.mark.parametrize("gaps", [False, True])
def test_two_threads_give_the_one_thread_results_bit_for_bit(batch, gaps, monkeypatch):
    model, y, gappy, u = batch
    data = gappy if gaps else y
    with xhat.workers(1):
        one = _runs(model, data, u)
        assert parallel.blocks(len(data), data.shape[1]) == [slice(0, len(data))]
    with xhat.workers(2):
        assert len(parallel.blocks(len(data), data.shape[1])) == 2
        two = _runs(model, data, u)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, b)


def test_an_error_in_a_thread_reaches_the_caller():
    def work(b):
        if b.start > 0:
            raise xhat.NumericalError(f"block {b.start}")
        return b.stop

    with pytest.raises(xhat.NumericalError, match="block 2"):
        parallel.run_blocks(work, [slice(0, 2), slice(2, 4)])
    assert parallel.run_blocks(lambda b: b.stop, [slice(0, 2), slice(2, 5)]) == [2, 5]


def test_the_setting_and_its_default(monkeypatch):
    monkeypatch.delenv("XHAT_WORKERS", raising=False)
    assert xhat.get_workers() == parallel.available_cores()
    monkeypatch.setenv("XHAT_WORKERS", "3")
    assert xhat.get_workers() == 3
    with xhat.workers(1):
        assert xhat.get_workers() == 1
    assert xhat.get_workers() == 3
    monkeypatch.setenv("XHAT_WORKERS", "zero")
    with pytest.raises(xhat.ShapeError, match="XHAT_WORKERS: expected a positive integer"):
        xhat.get_workers()
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(xhat.ShapeError, match="count: expected a positive integer"):
            xhat.set_workers(bad)
    # small batches stay on the calling thread
    monkeypatch.setenv("XHAT_WORKERS", "2")
    assert parallel.blocks(3, 10) == [slice(0, 3)]
    assert parallel.blocks(4, 100_000) == [slice(0, 2), slice(2, 4)]


@pytest.mark.parametrize("gaps", [False, True])
def test_a_larger_model_through_blas_on_two_threads_is_bit_for_bit(gaps):
    # n >= MEANS_FROM: the covariance passes and (without gaps) the converged means run through
    # BLAS, with one BLAS thread per calling thread
    rng = np.random.default_rng(1)
    model = random_model(rng, 12, 5, 0)
    y = np.stack([record(model, 2000, seed)[1] for seed in range(16)])
    if gaps:
        y[rng.random(y.shape) < 0.1] = np.nan
    runs = []
    for count in (1, 2):
        with xhat.workers(count):
            r = xhat.kalman_filter(model, y, x0=np.zeros(12), P0=np.eye(12))
            s = xhat.rts_smoother(model, y, x0=np.zeros(12), P0=np.eye(12))
            runs.append([r.filtered_means, r.predicted_covariances, r.log_likelihood,
                         s.means, s.covariances])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(parallel.blocks(16, 2000)) == 2  # the two-thread run was split
