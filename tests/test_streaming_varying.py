"""xhat.KalmanFilter with a time-varying model: update k uses the model's step k.

The reference is ``xhat.kalman_filter`` on the same model and record (its time-varying path,
itself checked against a direct numpy recursion in tests/test_time_varying.py); a stream must
give its means and covariances at every step. The CLI's ``estimate`` with a model file of
per-step matrices runs the same filter.
"""

from __future__ import annotations

import numpy as np
import pytest

import xhat
from xhat.cli import main
from xhat.io import Record, write_record
from xhat.modelfile import write_model


def _spd(rng: np.random.Generator, K: int, size: int, floor: float) -> np.ndarray:
    L = rng.standard_normal((K, size, size))
    return L @ L.transpose(0, 2, 1) / size + floor * np.eye(size)


def varying_model(seed: int, n: int, p: int, m: int, N: int, kind: str) -> xhat.LinearModel:
    """Per-step matrices: "cross" every matrix with D and S; "noise" G, H and Q per step;
    "partial" only C and R per step (the rest constant, read at a zero stride)."""
    rng = np.random.default_rng(seed)
    A = 0.7 * np.eye(n) + 0.2 * rng.standard_normal((N, n, n)) / np.sqrt(n)
    B = rng.standard_normal((N, n, m)) if m else None
    C = rng.standard_normal((N, p, n))
    D = rng.standard_normal((N, p, m)) if m else None
    J = _spd(rng, N, n + p, 0.2) * rng.uniform(0.3, 3.0, size=(N, 1, 1))
    if kind == "cross":
        return xhat.LinearModel(A, B, C, D, Q=J[:, :n, :n], R=J[:, n:, n:], S=J[:, :n, n:])
    if kind == "noise":
        q = max(1, n - 1)
        return xhat.LinearModel(A, B, C, D, Q=_spd(rng, N, q, 0.1), R=J[:, n:, n:],
                                G=rng.standard_normal((N, n, q)),
                                H=0.3 * rng.standard_normal((N, p, q)))
    assert kind == "partial"
    return xhat.LinearModel(A[0], None if B is None else B[0], C, None if D is None else D[0],
                            Q=J[0, :n, :n], R=J[:, n:, n:])


def record(model: xhat.LinearModel, seed: int, missing: float):
    rng = np.random.default_rng(seed)
    N = model.steps
    u = rng.standard_normal((N, model.m))
    y = xhat.simulate(model, u, rng.standard_normal(model.n), seed=rng).y.copy()
    y[rng.random(y.shape) < missing] = np.nan
    if N > 3:
        y[3] = np.nan  # one sample with nothing observed: a pure prediction
    return y, u


def prior(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    F = rng.standard_normal((n, n))
    return rng.standard_normal(n), F @ F.T / n + 0.5 * np.eye(n)


FIELDS = ("predicted_mean", "predicted_covariance", "filtered_mean", "filtered_covariance",
          "gain", "innovation", "innovation_covariance", "nis")


def stream(model, y, u, x0, P0, **options):
    kf = xhat.KalmanFilter(model, x0=x0, P0=P0, **options)
    out: dict[str, list] = {f: [] for f in FIELDS}
    for k in range(len(y)):
        x_next = kf.update(y[k], None if u is None else u[k])
        np.testing.assert_array_equal(x_next, kf.predicted_mean)
        for f in FIELDS:
            out[f].append(getattr(kf, f))
    return kf, {f: np.array(v) for f, v in out.items()}


def batch_fields(r: xhat.KalmanResult, y: np.ndarray) -> dict[str, np.ndarray]:
    nis = []
    for k in range(len(y)):
        o = ~np.isnan(y[k])
        e, Re = r.innovations[k, o], r.innovation_covariances[k][np.ix_(o, o)]
        nis.append(e @ np.linalg.solve(Re, e) if o.any() else np.nan)
    return dict(predicted_mean=r.predicted_means[1:],
                predicted_covariance=r.predicted_covariances[1:],
                filtered_mean=r.filtered_means, filtered_covariance=r.filtered_covariances,
                gain=r.gains, innovation=r.innovations,
                innovation_covariance=r.innovation_covariances, nis=np.array(nis))


def assert_close(got: dict, want: dict) -> None:
    """Equal to round-off relative to each quantity's own scale over the record."""
    for f in FIELDS:
        scale = np.nanmax(np.abs(want[f]))
        np.testing.assert_allclose(got[f], want[f], rtol=1e-10, atol=1e-12 * scale,
                                   err_msg=f)


@pytest.mark.parametrize(("n", "p", "m", "missing", "kind"),
                         [(1, 1, 1, 0.0, "cross"), (3, 2, 1, 0.3, "cross"),
                          (4, 3, 2, 0.4, "noise"), (2, 2, 0, 0.2, "noise"),
                          (3, 2, 2, 0.3, "partial"), (9, 4, 2, 0.3, "cross")])
def test_stream_equals_the_batch_filter_at_every_step(n, p, m, missing, kind):
    model = varying_model(n + p + m, n, p, m, 15, kind)
    assert model.time_varying
    y, u = record(model, 7 * n + p, missing)
    x0, P0 = prior(n, n)
    r = xhat.kalman_filter(model, y, u if m else None, x0=x0, P0=P0)
    kf, got = stream(model, y, u if m else None, x0, P0)
    assert_close(got, batch_fields(r, y))
    assert kf.count == 15 and kf.steps_left == 0


def test_a_held_input_with_a_time_varying_model_is_the_batch_filters():
    model = varying_model(3, 3, 2, 2, 12, "cross")
    y, u = record(model, 4, 0.2)
    u[[2, 5, 6], 1] = np.nan
    u[7, 0] = np.nan
    x0, P0 = prior(3, 5)
    r = xhat.kalman_filter(model, y, u, x0=x0, P0=P0, inputs="hold")
    _, got = stream(model, y, u, x0, P0, inputs="hold")
    assert_close(got, batch_fields(r, y))


def test_equal_matrices_at_every_step_give_the_time_invariant_answers():
    rng = np.random.default_rng(11)
    n, p, m, N = 3, 2, 1, 20
    A = 0.8 * np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B, C, D = rng.standard_normal((n, m)), rng.standard_normal((p, n)), rng.standard_normal((p, m))
    J = _spd(rng, 1, n + p, 0.3)[0]
    fixed = xhat.LinearModel(A, B, C, D, Q=J[:n, :n], R=J[n:, n:], S=J[:n, n:])

    def rep(X):
        return np.repeat(X[None], N, axis=0)

    varying = xhat.LinearModel(rep(A), rep(B), rep(C), rep(D), Q=rep(J[:n, :n]),
                               R=rep(J[n:, n:]), S=rep(J[:n, n:]))
    y, u = record(varying, 2, 0.25)
    x0, P0 = prior(n, 3)
    _, tv = stream(varying, y, u, x0, P0)
    _, ti = stream(fixed, y, u, x0, P0)
    assert_close(tv, ti)
    assert_close(tv, batch_fields(xhat.kalman_filter(fixed, y, u, x0=x0, P0=P0), y))


def _state(kf: xhat.KalmanFilter) -> tuple:
    return (kf.count, kf.steps_left, *(getattr(kf, f) for f in FIELDS))


def _same(a: tuple, b: tuple) -> bool:
    return all(x is y or (x is None and y is None) or np.array_equal(x, y, equal_nan=True)
               for x, y in zip(a, b, strict=True))


def test_an_update_past_the_steps_names_both_numbers_and_changes_nothing():
    model = varying_model(1, 2, 1, 1, 4, "cross")
    y, u = record(model, 1, 0.0)
    kf = xhat.KalmanFilter(model, x0=np.zeros(2), P0=np.eye(2))
    assert "steps=4" in repr(kf) and kf.steps_left == 4
    for k in range(4):
        kf.update(y[k], u[k])
    before = _state(kf)
    with pytest.raises(xhat.ShapeError, match=r"y_k: sample 4 is past .* 4 steps"):
        kf.update(y[0], u[0])
    assert _same(_state(kf), before)
    assert kf.steps_left == 0 and "count=4" in repr(kf)


def test_a_refused_update_does_not_advance_the_step():
    """After a bad sample k the next update is still step k: the stream stays the batch's."""
    model = varying_model(2, 3, 2, 1, 8, "cross")
    y, u = record(model, 2, 0.0)
    x0, P0 = prior(3, 1)
    kf = xhat.KalmanFilter(model, x0=x0, P0=P0)
    got = []
    for k in range(8):
        if k == 5:
            before = _state(kf)
            with pytest.raises(xhat.ShapeError, match="y_k"):
                kf.update(y[k, :1], u[k])
            with pytest.raises(xhat.DataError, match="u_k"):
                kf.update(y[k], [np.inf])
            with pytest.raises(xhat.ShapeError, match="u_k"):
                kf.update(y[k])
            assert _same(_state(kf), before)
        got.append(kf.update(y[k], u[k]))
    r = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    np.testing.assert_allclose(got, r.predicted_means[1:], rtol=1e-10,
                               atol=1e-12 * np.abs(r.predicted_means).max())


def test_a_step_that_overflows_is_named_and_leaves_the_filter_as_it_was():
    n = 2
    A = np.repeat(0.9 * np.eye(n)[None], 5, axis=0)
    A[3] = 1e160 * np.eye(n)  # P(4|3) = A P A' + Q overflows at sample 3
    model = xhat.LinearModel(A, None, [[1.0, 0.0]], Q=0.1 * np.eye(n), R=0.2)
    kf = xhat.KalmanFilter(model, x0=np.zeros(n), P0=np.eye(n))
    for k in range(3):
        kf.update(0.5 * k)
    before = _state(kf)
    with pytest.raises(xhat.NumericalError, match="sample 3"):
        kf.update(1.0)
    assert _same(_state(kf), before) and kf.steps_left == 2


def test_a_time_invariant_model_has_no_end():
    kf = xhat.KalmanFilter(xhat.tank(), x0=10.0, P0=0.2)
    assert kf.steps_left is None and "steps" not in repr(kf)
    for _ in range(3):
        kf.update(2.0, 1.0)
    assert kf.steps_left is None and kf.count == 3


# ------------------------------------------------------------------------------- the CLI
def test_cli_estimate_with_a_model_file_of_per_step_matrices_runs_the_varying_filter(
        tmp_path, capsys):
    model = varying_model(5, 2, 1, 1, 30, "cross")
    y, u = record(model, 6, 0.1)
    x0, P0 = prior(2, 2)
    path = write_model(tmp_path / "tv.json", model, x0=x0, P0=P0)
    data = tmp_path / "data.csv"
    write_record(data, Record(u=u, y=y))
    out = tmp_path / "est.csv"
    assert main(["estimate", "--model", str(path), "--data", str(data), "--out", str(out)]) == 0
    capsys.readouterr()
    header = out.read_text().splitlines()[0].split(",")
    assert header[:3] == ["k", "xhat1", "xhat2"]
    table = np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)
    r = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    scale = np.abs(r.predicted_means).max()
    np.testing.assert_allclose(table[:, 1:3], r.predicted_means, rtol=1e-9, atol=1e-12 * scale)
    # a time-invariant model with step 0's matrices gives other estimates: the steps were used
    first = xhat.LinearModel(*(getattr(model, k)[0] for k in "ABCD"), Q=model.Q[0],
                             R=model.R[0], S=model.S[0])
    fixed = xhat.kalman_filter(first, y, u, x0=x0, P0=P0).predicted_means
    assert np.abs(table[:, 1:3] - fixed).max() > 1e-3 * scale


def test_cli_estimate_with_a_record_of_other_length_than_the_steps_is_one_line(
        tmp_path, capsys):
    model = varying_model(5, 2, 1, 1, 10, "cross")
    y, u = record(model, 6, 0.0)
    path = write_model(tmp_path / "tv.json", model, x0=np.zeros(2), P0=np.eye(2))
    data = tmp_path / "data.csv"
    write_record(data, Record(u=u[:7], y=y[:7]))
    out = tmp_path / "est.csv"
    assert main(["estimate", "--model", str(path), "--data", str(data), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("xhat: error: ")
    assert "10 samples" in err[0] and "7 samples" in err[0]
    assert not out.exists()
