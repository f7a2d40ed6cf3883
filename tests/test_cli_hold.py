"""``xhat estimate --hold-inputs`` on any record: a missing input cell (CSV) or NaN (MATLAB)
keeps the last value given for that input, as a zero-order hold; without the option it is an
error naming the file, line and column; in the first sample there is nothing to hold."""

import json

import numpy as np
import pytest
import scipy.io

import xhat
from xhat.cli import main
from xhat.modelfile import read_model

# Two inputs, so that each is held on its own.
MODEL = {"A": [[0.9, 0.1], [0.0, 0.8]], "B": [[1.0, 0.0], [0.5, 1.0]], "C": [[1.0, 0.0]],
         "Q": [[0.1, 0.0], [0.0, 0.1]], "R": [[0.2]], "x0": [1.0, 0.0],
         "P0": [[1.0, 0.0], [0.0, 1.0]]}
N = 20
GAPS = {0: (3, 4, 5, 19), 1: (4, 11)}  # input j -> the samples where it is missing
METHODS = ("kalman", "steady", "smoother", "batch", "mhe")


@pytest.fixture
def record(tmp_path):
    """The model file, the inputs with NaN at GAPS, the same filled by hand, and y."""
    path = tmp_path / "m.json"
    path.write_text(json.dumps(MODEL))
    model, _ = read_model(path)
    rng = np.random.default_rng(3)
    u = rng.standard_normal((N, 2))
    y = xhat.simulate(model, u, MODEL["x0"], seed=4).y
    gappy = u.copy()
    held = u.copy()
    for j, ks in GAPS.items():
        gappy[list(ks), j] = np.nan
        for k in ks:
            held[k, j] = held[k - 1, j]  # ks ascend, so k - 1 is filled already
    return path, model, gappy, held, y


def _write_csv(path, u, y):
    """Missing inputs alternately as an empty cell and as the text nan."""
    rows = ["u1,u2,y1"]
    blanks = 0
    for uk, yk in zip(u, y, strict=True):
        cells = []
        for v in uk:
            if np.isnan(v):
                cells.append("" if blanks % 2 == 0 else "nan")
                blanks += 1
            else:
                cells.append(repr(float(v)))
        rows.append(",".join([*cells, repr(float(yk[0]))]))
    path.write_text("\n".join(rows) + "\n")
    return path


def _cli(args, capsys):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.err.strip()


def _estimates(path):
    header = path.read_text().splitlines()[0].split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return header, table


def _library(method, model, y, u):
    """What the CLI writes (xhat, lower, upper) for a complete record, from xhat itself."""
    from xhat.kalman import confidence_bounds

    x0, P0 = np.array(MODEL["x0"]), np.array(MODEL["P0"])
    if method == "kalman":
        r = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
        return np.hstack([r.predicted_means, *r.interval(0.95)])
    if method == "steady":
        r = xhat.steady_state_filter(model, y, u, x0=x0)
        return np.hstack([r.predicted_means, *r.interval(0.95)])
    if method == "smoother":
        s = xhat.rts_smoother(model, y, u, x0=x0, P0=P0)
        return np.hstack([s.means, *s.interval(0.95)])
    if method == "batch":
        b = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
        return np.hstack([b.means, *confidence_bounds(b.means, b.covariances, 0.95)])
    mhe = xhat.MovingHorizonEstimator(model, 10, x0=x0, P0=P0)
    return mhe.run(y, u).means


@pytest.mark.parametrize("method", METHODS)
def test_every_method_holds_missing_input_cells(tmp_path, capsys, record, method):
    path, model, gappy, held, y = record
    data = _write_csv(tmp_path / "d.csv", gappy, y)
    cells = [c for line in data.read_text().splitlines()[1:] for c in line.split(",")]
    assert cells.count("") + cells.count("nan") == 6 and "" in cells and "nan" in cells
    out = tmp_path / "est.csv"
    code, err = _cli(["estimate", "--model", path, "--data", data, "--out", out,
                      "--method", method, "--hold-inputs"], capsys)
    assert code == 0, err
    header, table = _estimates(out)
    assert header[0] == "k" and table.shape[0] == N + 1
    expected = _library(method, model, y, held)
    np.testing.assert_allclose(table[:, 1:], expected, rtol=1e-12, atol=1e-12)
    # the library's own policy gives the same
    if method == "kalman":
        r = xhat.kalman_filter(model, y, gappy, x0=MODEL["x0"], P0=MODEL["P0"],
                               inputs="hold")
        np.testing.assert_allclose(table[:, 1:3], r.predicted_means, rtol=1e-12, atol=1e-12)


def test_without_hold_inputs_a_missing_input_cell_is_an_error(tmp_path, capsys, record):
    path, _, gappy, _, y = record
    data = _write_csv(tmp_path / "d.csv", gappy, y)
    out = tmp_path / "est.csv"
    code, err = _cli(["estimate", "--model", path, "--data", data, "--out", out], capsys)
    assert code == 1 and len(err.splitlines()) == 1
    # sample 3 is line 5; its u1 is the first missing cell, an empty one
    assert err.startswith(f"xhat: error: {data}: line 5, column 'u1': missing input value")
    assert "--hold-inputs holds the last value" in err
    assert not out.exists()
    nan_only = tmp_path / "n.csv"
    nan_only.write_text("u1,u2,y1\n1,2,0.5\n1,nan,0.6\n")
    code, err = _cli(["estimate", "--model", path, "--data", nan_only, "--out", out], capsys)
    assert code == 1
    assert f"{nan_only}: line 3, column 'u2': missing input value 'nan'" in err
    assert "--hold-inputs holds the last value" in err


@pytest.mark.parametrize("time", [False, True])
def test_a_missing_input_in_the_first_sample_has_nothing_to_hold(tmp_path, capsys, record,
                                                                 time):
    path = record[0]
    data = tmp_path / "d.csv"
    if time:  # the first line of the log is the first sample of the grid
        data.write_text("t,U1,U2,y1\n0,1,,0.5\n2,1,2,0.6\n")
        more = ["--time-column", "t", "--period", "1"]
    else:
        data.write_text("U1,U2,y1\n\n1,,0.5\n1,2,0.6\n")  # a blank line: the first is line 3
        more = []
    out = tmp_path / "est.csv"
    code, err = _cli(["estimate", "--model", path, "--data", data, "--out", out,
                      "--hold-inputs", *more], capsys)
    line = 2 if time else 3
    assert code == 1 and len(err.splitlines()) == 1, err
    assert err.startswith(f"xhat: error: {data}: line {line}, column 'U2': missing input value "
                          "in the first sample: nothing to hold")
    assert not out.exists()


def test_hold_inputs_with_a_time_column_fills_cells_and_gaps(tmp_path, capsys, record):
    path = record[0]
    log = tmp_path / "log.csv"
    log.write_text("t,u1,u2,y1\n0,1,2,0.5\n1,,3,0.6\n3,4,nan,0.7\n4,,,0.8\n")
    full = tmp_path / "full.csv"  # the grid 0..4, filled by hand
    full.write_text("u1,u2,y1\n1,2,0.5\n1,3,0.6\n1,3,nan\n4,3,0.7\n4,3,0.8\n")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert _cli(["estimate", "--model", path, "--data", full, "--out", a], capsys)[0] == 0
    code, err = _cli(["estimate", "--model", path, "--data", log, "--out", b,
                      "--time-column", "t", "--period", "1", "--hold-inputs"], capsys)
    assert code == 0, err
    rows = [line.split(",", 1)[1] for line in b.read_text().splitlines()]
    assert "\n".join(rows) + "\n" == a.read_text()


@pytest.mark.parametrize("layout", ["variables", "data"])
def test_mat_record_with_nan_inputs(tmp_path, capsys, record, layout):
    path, model, gappy, held, y = record
    data = tmp_path / "d.mat"
    variables = ({"u": gappy, "y": y} if layout == "variables"
                 else {"data": np.hstack([gappy, y])})
    scipy.io.savemat(data, variables)
    out = tmp_path / "est.csv"
    name = "u" if layout == "variables" else "data"
    code, err = _cli(["estimate", "--model", path, "--data", data, "--out", out], capsys)
    assert code == 1
    assert (f"{data}: variable '{name}', row 4, column 1 (u1): missing input value nan" in err
            and "--hold-inputs holds the last value" in err), err
    code, err = _cli(["estimate", "--model", path, "--data", data, "--out", out,
                      "--method", "smoother", "--hold-inputs"], capsys)
    assert code == 0, err
    np.testing.assert_allclose(_estimates(out)[1][:, 1:], _library("smoother", model, y, held),
                               rtol=1e-12, atol=1e-12)
    first = gappy.copy()
    first[0, 1] = np.nan
    variables = ({"u": first, "y": y} if layout == "variables"
                 else {"data": np.hstack([first, y])})
    scipy.io.savemat(data, variables)
    out.unlink()
    code, err = _cli(["estimate", "--model", path, "--data", data, "--out", out,
                      "--hold-inputs"], capsys)
    assert code == 1 and not out.exists()
    assert f"{data}: variable '{name}', row 1, column 2 (u2): missing input value in the first " \
           "sample: nothing to hold" in err


def test_an_infinite_input_stays_an_error_when_held(tmp_path, capsys, record):
    path = record[0]
    data = tmp_path / "d.csv"
    data.write_text("u1,u2,y1\n1,2,0.5\n1,-inf,0.6\n")
    code, err = _cli(["estimate", "--model", path, "--data", data, "--out", tmp_path / "e.csv",
                      "--hold-inputs"], capsys)
    assert code == 1
    assert f"{data}: line 3, column 'u2': infinite input value '-inf'" in err
