"""Requests that cannot fit in memory are refused up front, naming the argument and the size;
long records with store='means' stay bounded by their outputs, converged or not."""

from __future__ import annotations

import importlib
import tracemalloc

import numpy as np
import pytest

import xhat
import xhat._memory

filter_module = importlib.import_module("xhat.kalman")  # xhat.kalman is the estimator system


@pytest.fixture
def small_machine(monkeypatch):
    """A machine with 1 MB available (and every request sized against it)."""
    monkeypatch.setattr(xhat._memory, "available_bytes", lambda: 10**6)
    monkeypatch.setattr(xhat._memory, "SMALL", 0)


def test_keeping_every_covariance_is_refused_with_its_size(small_machine):
    model = xhat.LinearModel(np.eye(4), None, np.eye(2, 4), Q=np.eye(4), R=np.eye(2))
    y = np.zeros((20_000, 2))
    with pytest.raises(xhat.ShapeError, match=r"store: .* would need 8\.\d+ MB .*store='means'"):
        xhat.kalman_filter(model, y, x0=np.zeros(4), P0=np.eye(4))
    with pytest.raises(xhat.ShapeError, match=r"y: .*full-information.* would need"):
        xhat.batch_estimate(model, y, x0=np.zeros(4), P0=np.eye(4))
    with pytest.raises(xhat.ShapeError, match=r"y: .*smoother.* would need"):
        xhat.rts_smoother(model, y, x0=np.zeros(4), P0=np.eye(4))
    r = xhat.kalman_filter(model, y[:2000], x0=np.zeros(4), P0=np.eye(4), store="means")
    assert r.predicted_covariances is None


def test_means_only_even_beyond_memory_is_refused_before_allocating(small_machine):
    with pytest.raises(xhat.ShapeError, match=r"y: the estimates of 1 series x 100000 samples"):
        xhat.kalman_filter(xhat.tank(), np.zeros(100_000), np.ones(100_000), x0=1.0, P0=1.0,
                           store="means")


RANDOM_WALK = xhat.LinearModel(np.eye(2), None, [[1.0, 0.0]], Q=np.zeros((2, 2)), R=1.0)
CONVERGING = xhat.LinearModel(np.diag([0.9, 0.5]), None, [[1.0, 1.0]], Q=np.eye(2), R=1.0)


@pytest.mark.parametrize(("method", "model"), [("standard", RANDOM_WALK),
                                               ("square_root", RANDOM_WALK),
                                               ("standard", CONVERGING)])
def test_means_only_memory_is_bounded_by_the_outputs(monkeypatch, method, model):
    # a random walk observed without process noise: P ~ 1/k never converges, so today's
    # covariance buffers would grow with the record; in pieces they stay at PIECE_BYTES. A
    # covariance that converges leaves no record-long temporary either.
    monkeypatch.setattr(filter_module, "PIECE_BYTES", 1 << 16)
    N = 100_000 if method == "standard" else 30_000
    y = np.random.default_rng(0).normal(size=(N, 1))
    outputs = 2 * 8 * 2 * (N + 1)  # predicted and filtered means
    xhat.kalman_filter(model, y[:300], x0=[0.0, 0.0], P0=np.eye(2), method=method,
                       store="means")  # compile first: the compiler's memory is not the run's
    tracemalloc.start()
    try:
        r = xhat.kalman_filter(model, y, x0=[0.0, 0.0], P0=np.eye(2), method=method,
                               store="means")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert r.predicted_covariances is None and r.gains is None
    assert peak < 1.5 * outputs + (1 << 20), (peak, outputs)


@pytest.mark.parametrize(("method", "model"), [("standard", RANDOM_WALK),
                                               ("square_root", RANDOM_WALK),
                                               ("standard", CONVERGING)])
def test_means_in_pieces_equal_the_whole_run(monkeypatch, method, model):
    monkeypatch.setattr(filter_module, "PIECE_BYTES", 1 << 12)
    rng = np.random.default_rng(3)
    y = rng.normal(size=(2, 1500, 1))
    y[0, rng.random(1500) < 0.1] = np.nan  # different gaps per series: one run each
    for yy in (y, y[1]):
        whole = xhat.kalman_filter(model, yy, x0=[0.0, 0.0], P0=np.eye(2), method=method)
        parts = xhat.kalman_filter(model, yy, x0=[0.0, 0.0], P0=np.eye(2), method=method,
                                   store="means")
        np.testing.assert_array_equal(parts.predicted_means, whole.predicted_means)
        np.testing.assert_array_equal(parts.filtered_means, whole.filtered_means)
        np.testing.assert_allclose(parts.log_likelihood, whole.log_likelihood, rtol=1e-13)


def test_a_simulation_too_long_for_memory_is_refused_with_its_size():
    model = xhat.LinearModel(0.5, None, 1.0, Q=1.0, R=1.0)
    for N, size in ((10**12, "32 TB"), (10**400, r"about 10\^401 bytes")):
        with pytest.raises(xhat.ShapeError, match=f"u: a simulation of .* would need {size}"):
            xhat.simulate(model, N, 0.0)


@pytest.mark.parametrize("method", ["standard", "square_root"])
def test_an_error_in_a_later_piece_names_the_records_sample(monkeypatch, method):
    # the unseen unstable mode overflows its variance at step 511 whatever the piece size
    monkeypatch.setattr(filter_module, "PIECE_BYTES", 1 << 12)
    model = xhat.LinearModel(np.diag([2.0, 0.5]), None, [[0.0, 1.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.NumericalError, match="overflowed at sample 511:"):
        xhat.kalman_filter(model, np.ones(2000), x0=[0.0, 0.0], P0=np.eye(2), method=method,
                           store="means")
    with pytest.raises(xhat.NumericalError, match="overflowed at sample 511:"):
        xhat.kalman_filter(model, np.ones(2000), x0=[0.0, 0.0], P0=np.eye(2), method=method)
