"""Model files of time-varying models: per-step matrices written, read back bit for bit, and
checked with errors that name the file, the key and the step."""

from __future__ import annotations

import json

import numpy as np
import pytest

import xhat
from xhat.cli import main
from xhat.modelfile import read_model, read_model_period, write_model

N, n, p, m = 5, 2, 2, 1
FIELDS = ("A", "B", "C", "D", "Q", "R", "S", "G", "H", "Qx", "Ry", "Sxy")


def _spd(rng: np.random.Generator, K: int, size: int) -> np.ndarray:
    L = rng.standard_normal((K, size, size))
    return L @ L.transpose(0, 2, 1) / size + 0.3 * np.eye(size)


def _models() -> dict[str, xhat.LinearModel]:
    rng = np.random.default_rng(4)
    A = 0.8 * np.eye(n) + 0.1 * rng.standard_normal((N, n, n))
    B, C = rng.standard_normal((N, n, m)), rng.standard_normal((N, p, n))
    D = rng.standard_normal((N, p, m))
    J = _spd(rng, N, n + p)
    # digits that a short repr would lose: every bit must come back
    A[0, 0, 0] = 0.1 + 2.0**-52
    return {
        "every matrix, D and S": xhat.LinearModel(A, B, C, D, Q=J[:, :n, :n],
                                                  R=J[:, n:, n:], S=J[:, :n, n:]),
        "noise inputs": xhat.LinearModel(A, B, C, Q=_spd(rng, N, 1), R=J[:, n:, n:],
                                         G=rng.standard_normal((N, n, 1)),
                                         H=0.2 * rng.standard_normal((N, p, 1))),
        "only C per step": xhat.LinearModel(A[0], B[0], C, Q=J[0, :n, :n], R=J[0, n:, n:]),
        "zero per-step D and S": xhat.LinearModel(A[0], B[0], C[0], np.zeros((N, p, m)),
                                                  Q=J[0, :n, :n], R=J[0, n:, n:],
                                                  S=np.zeros((N, n, p))),
        "no inputs, one step": xhat.LinearModel(A[:1], None, C[0], Q=J[0, :n, :n],
                                                R=J[0, n:, n:]),
    }


@pytest.mark.parametrize("name", list(_models()))
def test_a_time_varying_model_round_trips_bit_for_bit(tmp_path, name):
    model = _models()[name]
    assert model.time_varying
    x0, P0 = np.array([0.1, 1 / 3]), np.array([[2.0, 0.1], [0.1, 1 / 7]])
    path = write_model(tmp_path / "tv.json", model, x0=x0, P0=P0)
    back, prior = read_model(path)
    assert back.time_varying and back.steps == model.steps
    assert back.has_noise_inputs == model.has_noise_inputs
    for key in FIELDS:
        want, got = getattr(model, key), getattr(back, key)
        assert got.shape == want.shape, key
        assert got.tobytes() == want.tobytes(), key
    assert prior["x0"].tobytes() == x0.tobytes() and prior["P0"].tobytes() == P0.tobytes()
    # written again, the same text
    assert write_model(tmp_path / "again.json", back, x0=x0, P0=P0).read_text() == \
        path.read_text()


def test_a_per_step_matrix_is_a_list_of_matrices_laid_out_one_row_a_line(tmp_path):
    model = xhat.LinearModel(0.9, 1.0, [[[0.1]], [[0.2]], [[0.3]]], Q=0.1, R=0.2)
    path = write_model(tmp_path / "tv.json", model)
    assert json.loads(path.read_text())["C"] == [[[0.1]], [[0.2]], [[0.3]]]
    two = xhat.LinearModel(np.stack([np.eye(2), 0.5 * np.eye(2)]), None, [[1.0, 0.0]],
                           Q=np.eye(2), R=1.0)
    text = write_model(tmp_path / "two.json", two).read_text()
    assert '"A": [[[1.0, 0.0],\n' in text and "[0.0, 0.5]]]" in text
    assert json.loads(text)["A"] == two.A.tolist()


def test_a_hand_written_file_with_a_per_step_sensor_and_a_sample_time(tmp_path):
    spec = {"A": -0.1, "B": 2.0, "C": [[[0.1]], [[0.12]]], "Q": 0.1, "R": [[[0.1]], [[0.3]]],
            "T": 1.0, "x0": 10, "P0": 0.2}
    path = tmp_path / "m.json"
    path.write_text(json.dumps(spec))
    model, prior, T = read_model_period(path)
    ref = xhat.LinearModel.from_continuous(-0.1, 2.0, [[[0.1]], [[0.12]]], T=1.0, Q=0.1,
                                           R=[[[0.1]], [[0.3]]])
    assert T == 1.0 and model.steps == 2 and sorted(prior) == ["P0", "x0"]
    for key in FIELDS:
        np.testing.assert_array_equal(getattr(model, key), getattr(ref, key))


def _file(tmp_path, **changes):
    spec = {"A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [1.0]],
            "C": [[[1.0, 0.0]], [[0.5, 0.5]], [[0.0, 1.0]]], "Q": [[0.1, 0.0], [0.0, 0.1]],
            "R": [[[0.2]], [[0.3]], [[0.4]]], "x0": [1.0, 0.0], "P0": [[1.0, 0.0], [0.0, 1.0]]}
    spec.update(changes)
    path = tmp_path / "m.json"
    path.write_text(json.dumps({k: v for k, v in spec.items() if v is not None}, indent=1))
    return path


def test_the_valid_per_step_file_of_the_error_cases_reads(tmp_path):
    model, _ = read_model(_file(tmp_path))
    assert model.steps == 3 and model.C.shape == (3, 1, 2) and model.A.shape == (2, 2)


@pytest.mark.parametrize(
    ("changes", "error", "where"),
    [
        ({"C": [[[1.0, 0.0]], [[0.5, "x"]], [[0.0, 1.0]]]}, xhat.DataError,
         r"line \d+: C: step 1: expected numbers, got a string '\"x\"' in row 0, column 1"),
        ({"C": [[[1.0, 0.0]], [[0.5, 0.5], [1.0, 1.0]], [[0.0, 1.0]]]}, xhat.DataError,
         r"line \d+: C: step 1: expected the shape \(1, 2\) of step 0, got \(2, 2\)"),
        ({"C": [[[1.0, 0.0]], [1.0, 0.0]]}, xhat.DataError,
         r"line \d+: C: step 1: expected a matrix \(a list of rows\).*got a list"),
        ({"C": [[[1.0, 0.0]], []]}, xhat.DataError, r"C: step 1: expected a matrix"),
        ({"C": [[[1.0, 0.0]], [[0.5, [0.5]]]]}, xhat.DataError,
         r"C: step 1: expected numbers, got a list"),
        ({"C": [[[1.0, 0.0]], [[0.5, 0.5]], [[0.0, 1e999]]]}, xhat.DataError,
         r"C\[2\]: expected finite values"),
        ({"R": [[[0.2]], [[0.3]], [[-0.4]]]}, xhat.ShapeError,
         r"R\[2\]: expected a positive definite matrix"),
        ({"Q": [[[0.1, 0.0], [0.0, 0.1]]] * 2 + [[[0.1, 0.05], [0.0, 0.1]]]},
         xhat.ShapeError, r"Q\[2\]: expected a symmetric"),
        ({"R": [[[0.2]], [[0.3]]]}, xhat.ShapeError,
         r"C, R: expected the same number of steps.*C has 3, R has 2"),
        ({"A": [[[0.9, 0.1], [0.0, 0.8]]] * 3, "T": 1.0}, xhat.DataError,
         r"line \d+: A: per-step matrices with T"),
        ({"C": [[[1.0, 0.0, 0.0]]] * 3}, xhat.ShapeError, r"C: expected \(any, 2\).*step 0"),
        ({"P0": [[[1.0, 0.0], [0.0, 1.0]]]}, xhat.DataError,
         r"line \d+: P0: expected numbers, got a list"),
    ],
)
def test_bad_per_step_matrices_name_the_file_the_key_and_the_step(tmp_path, changes, error,
                                                                  where):
    path = _file(tmp_path, **changes)
    with pytest.raises(error, match=where) as info:
        read_model(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message


def test_the_cli_prints_a_bad_step_as_one_line(tmp_path, capsys):
    path = _file(tmp_path, R=[[[0.2]], [[0.3]], [[-0.4]]])
    data = tmp_path / "d.csv"
    data.write_text("u1,y1\n" + "1,2\n" * 3)
    out = tmp_path / "e.csv"
    assert main(["estimate", "--model", str(path), "--data", str(data), "--out", str(out)]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"xhat: error: {path}: R[2]: ")
    assert not out.exists()
