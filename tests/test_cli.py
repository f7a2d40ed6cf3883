import contextlib
import io
import json
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import xhat
from xhat.cli import main
from xhat.io import read_record
from xhat.modelfile import write_model


def test_lab_writes_summary_data_and_pictures(tmp_path, capsys):
    out = tmp_path / "lab"
    assert main(["lab", "--out", str(out), "--samples", "60", "--seed", "7"]) == 0
    printed = capsys.readouterr().out
    assert "0.1774" in printed and "0.3981" in printed and "0.4602" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert round(summary["steady_state"]["L"][0][0], 4) == 0.3981
    assert round(summary["steady_state"]["P"][0][0], 4) == 0.4602
    for name in ("kalman", "steady", "estimator", "batch", "lmi", "mhe"):
        entry = summary["methods"][name]
        assert set(entry) >= {"rmse", "coverage", "seconds"}
        assert 0 < entry["rmse"] < 2 and 0 <= entry["coverage"] <= 1
    # the draining tank: the Kalman estimate goes negative, the constrained ones do not
    drain = summary["drain"]
    assert drain["kalman"]["min_estimate"] < 0
    assert drain["mhe"]["min_estimate"] > -1e-9 and drain["batch"]["min_estimate"] > -1e-9
    assert drain["mhe"]["rmse"] < drain["kalman"]["rmse"]
    for name in ("data.csv", "data.mat", "data.png", "estimates.png", "bounds.png", "drain.png"):
        assert (out / name).stat().st_size > 0
    assert (out / "data.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_plots(tmp_path):
    assert main(["lab", "--out", str(tmp_path), "--samples", "20", "--no-plots"]) == 0
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize(
    ("args", "word"),
    [
        (["lab", "--level", "1.5"], "--level"),
        (["lab", "--samples", "0"], "--samples"),
        (["lab", "--seed", "x"], "--seed"),
        (["nonsense"], "invalid choice"),
        ([], "required"),
    ],
)
def test_bad_options_print_one_line(args, word, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert word in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_console_script_runs_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "xhat.cli", "lab", "--level", "2"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "--level" in proc.stderr


# --------------------------------------------------------------- simulate and estimate

TANK = {"A": [[0.9048374180359595]], "B": [[1.9032516392808083]], "C": [[0.1]], "Q": [[0.1]],
        "R": [[0.1]], "x0": [10.0], "P0": [[0.2]]}
TWO = {"A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]],
       "Q": [[0.1, 0.0], [0.0, 0.1]], "R": [[0.2]], "x0": [1.0, 0.0],
       "P0": [[1.0, 0.0], [0.0, 1.0]]}


def run(args):
    return main([str(a) for a in args])


def _json(path, spec):
    path.write_text(spec if isinstance(spec, str) else json.dumps(spec, indent=1))
    return path


@pytest.fixture
def files(tmp_path, capsys):
    """tank.json and a simulated record data.csv (u, x, y; 60 samples)."""
    model = _json(tmp_path / "tank.json", TANK)
    data = tmp_path / "data.csv"
    assert run(["simulate", "--model", str(model), "--samples", "60", "--seed", "5",
                 "--input", "1", "--out", str(data)]) == 0
    capsys.readouterr()
    return tmp_path, model, data


def _snapshot(folder):
    return {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))
            if p.is_file()}


def fails(capsys, folder, args, *words, code=1):
    """Run a command that must fail: one stderr line holding ``words``, no traceback, exit code
    ``code``, every file in ``folder`` unchanged and nothing new (no output, no temporary)."""
    before = _snapshot(folder)
    assert run(args) == code
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    line = lines[0]
    assert "Traceback" not in captured.err and "internal error" not in line
    if code == 1:
        assert line.startswith("xhat: error: ")
    for word in words:
        assert str(word) in line, (word, line)
    assert _snapshot(folder) == before
    return line


def _estimate_args(model, data, out, *more):
    return ["estimate", "--model", model, "--data", data, "--out", out, *more]


def _table(path):
    header = path.read_text().splitlines()[0].split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _library(method, model, rec, **opts):
    """The estimates and bounds of the library call the CLI makes."""
    from xhat.kalman import confidence_bounds

    x0, P0 = 10.0, 0.2
    if method == "kalman":
        r = xhat.kalman_filter(model, rec.y, rec.u, x0=x0, P0=P0)
        return r.predicted_means, *r.interval(0.95)
    if method == "steady":
        r = xhat.steady_state_filter(model, rec.y, rec.u, x0=x0)
        return r.predicted_means, *r.interval(0.95)
    if method == "smoother":
        s = xhat.rts_smoother(model, rec.y, rec.u, x0=x0, P0=P0)
        return s.means, *s.interval(0.95)
    c = xhat.Constraints(x_min=opts["x_min"]) if "x_min" in opts else None
    if method == "batch":
        b = xhat.batch_estimate(model, rec.y, rec.u, x0=x0, P0=P0, constraints=c)
        if c is not None:
            return b.means, None, None
        return b.means, *confidence_bounds(b.means, b.covariances, 0.95)
    mhe = xhat.MovingHorizonEstimator(model, opts.get("horizon", 10), x0=x0, P0=P0,
                                      arrival=opts.get("arrival", "kalman"), constraints=c)
    return mhe.run(rec.y, rec.u).means, None, None


@pytest.mark.parametrize(
    ("method", "extra", "opts"),
    [
        ("kalman", [], {}),
        ("steady", [], {}),
        ("smoother", [], {}),
        ("batch", [], {}),
        ("batch", ["--x-min", "12"], {"x_min": 12.0}),
        ("mhe", [], {}),
        ("mhe", ["--horizon", "5", "--arrival", "fixed", "--x-min", "12"],
         {"horizon": 5, "arrival": "fixed", "x_min": 12.0}),
        ("mhe", ["--arrival", "steady"], {"arrival": "steady"}),
    ],
)
def test_simulate_then_estimate_matches_the_library(files, capsys, method, extra, opts):
    folder, model_path, data = files
    out = folder / "est.csv"
    assert run(_estimate_args(model_path, data, out, "--method", method, *extra)) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) == 1 and printed[0].startswith(f"xhat: {method}: 60 samples")
    assert "rmse" in printed[0] and ("log-likelihood" in printed[0]) == (method == "kalman")
    model = xhat.LinearModel(TANK["A"], TANK["B"], TANK["C"], Q=TANK["Q"], R=TANK["R"])
    means, lower, upper = _library(method, model, read_record(data), **opts)
    header, table = _table(out)
    np.testing.assert_array_equal(table[:, 0], np.arange(61))
    np.testing.assert_allclose(table[:, 1:2], means, rtol=0, atol=1e-12)
    if lower is None:
        assert header == ["k", "xhat1"]
    else:
        assert header == ["k", "xhat1", "lower1", "upper1"]
        np.testing.assert_allclose(table[:, 2:3], lower, rtol=0, atol=1e-12)
        np.testing.assert_allclose(table[:, 3:4], upper, rtol=0, atol=1e-12)
    if "x_min" in opts:  # (row 0 of MHE is the prior mean, not an estimate)
        assert table[method == "mhe":, 1].min() >= 12.0 - 1e-7
    assert not list(folder.glob(".*.tmp"))


def test_simulate_is_reproducible_and_writes_u_x_y(files, capsys):
    folder, model, data = files
    again = folder / "again.csv"
    assert run(["simulate", "--model", model, "--samples", "60", "--seed", "5", "--input", "1",
                 "--out", again]) == 0
    assert "seed 5" in capsys.readouterr().out
    assert again.read_bytes() == data.read_bytes()
    assert data.read_text().splitlines()[0] == "u1,x1,y1"
    rec = read_record(data)
    ref = xhat.simulate(xhat.LinearModel(TANK["A"], TANK["B"], TANK["C"], Q=TANK["Q"],
                                         R=TANK["R"]), np.ones(60), 10.0, seed=5)
    np.testing.assert_array_equal(rec.x, ref.x[:-1])
    np.testing.assert_array_equal(rec.y, ref.y)


def test_simulate_from_an_inputs_file_and_x0_option_to_mat(files, capsys):
    folder, model, _ = files
    (folder / "u.csv").write_text("u1\n" + "\n".join(str(v) for v in np.linspace(0, 1, 8)))
    out = folder / "sim.mat"
    assert run(["simulate", "--model", model, "--inputs", folder / "u.csv", "--x0", "3",
                 "--seed", "1", "--out", out]) == 0
    assert "8 samples" in capsys.readouterr().out
    rec = read_record(out)
    assert rec.x[0, 0] == 3.0 and rec.u[-1, 0] == 1.0 and rec.y.shape == (8, 1)


def test_simulate_model_without_inputs_and_unseeded(tmp_path, capsys):
    model = _json(tmp_path / "m.json", {"A": 0.5, "C": 1, "Q": 1, "R": 1, "x0": 0})
    assert run(["simulate", "--model", model, "--samples", "4", "--out",
                 tmp_path / "d.csv"]) == 0
    assert "seed " in capsys.readouterr().out
    assert (tmp_path / "d.csv").read_text().splitlines()[0] == "x1,y1"
    assert run(_estimate_args(model, tmp_path / "d.csv", tmp_path / "e.csv",
                               "--method", "steady")) == 0


def test_estimate_reads_the_labs_matlab_layout(files, capsys):
    folder, model, data = files
    rec = read_record(data)
    scipy.io.savemat(folder / "lab.mat", {"data": np.hstack([rec.u, rec.x, rec.y])})
    assert run(_estimate_args(model, folder / "lab.mat", folder / "from_mat.csv")) == 0
    assert run(_estimate_args(model, data, folder / "from_csv.csv")) == 0
    assert (folder / "from_mat.csv").read_bytes() == (folder / "from_csv.csv").read_bytes()
    scipy.io.savemat(folder / "uy.mat", {"data": np.hstack([rec.u, rec.y])})
    assert run(_estimate_args(model, folder / "uy.mat", folder / "from_uy.csv")) == 0
    assert "rmse" not in capsys.readouterr().out.splitlines()[-1]
    assert (folder / "from_uy.csv").read_bytes() == (folder / "from_csv.csv").read_bytes()


def test_estimate_with_missing_measurements_and_an_existing_output(files, capsys):
    folder, model, data = files
    lines = data.read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 1)[0] + ","  # y of sample 4 missing
    gappy = folder / "gappy.csv"
    gappy.write_text("\n".join(lines) + "\n")
    out = folder / "est.csv"
    out.write_text("old")
    out.chmod(0o640)
    assert run(_estimate_args(model, gappy, out)) == 0
    _, table = _table(out)
    assert table.shape == (61, 4) and np.isfinite(table).all()
    assert (out.stat().st_mode & 0o777) == 0o640


# ------------------------------------------------------------------------ bad inputs
def _csv(path, text):
    path.write_text(text)
    return path


def test_wrong_number_of_outputs(files, capsys):
    folder, model, _ = files
    data = _csv(folder / "two.csv", "u1,y1,y2\n1,2,3\n1,2,3\n")
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"),
          data, "line 1", "y1..y2", "tank.json", "p = 1")


def test_inputs_missing_when_b_is_nonzero(files, capsys):
    folder, model, _ = files
    data = _csv(folder / "y.csv", "y1\n1\n2\n")
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"),
          data, "no input columns", "u1", "nonzero B")


def test_wrong_number_of_inputs_and_states(files, capsys):
    folder, model, _ = files
    data = _csv(folder / "u2.csv", "u1,u2,y1\n1,2,3\n")
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"), data, "u1..u2", "m = 1")
    data = _csv(folder / "x2.csv", "u1,x1,x2,y1\n1,2,3,4\n")
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"), data, "x1..x2", "n = 1")


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"x0": [1.0, 2.0]}, ["x0", "expected (1,)"]),
        ({"P0": [[1.0, 0.0], [0.0, 1.0]]}, ["P0", "expected (1, 1)"]),
        ({"A": [[float("nan")]]}, ["A: expected finite values"]),
        ({"Q": [[float("inf")]]}, ["Q: expected finite values"]),
        ({"B": [[1e999]]}, ["B: expected finite values"]),
        ({"R": [[0.0]]}, ["R: expected a positive definite matrix"]),
        ({"R": [[-1.0]]}, ["R: expected a positive definite matrix"]),
        ({"Q": [[-0.1]]}, ["Q: expected a positive semi-definite matrix"]),
        ({"P0": [[-0.2]]}, ["P0: expected a positive semi-definite matrix"]),
        ({"A": "0.9+0.1j"}, ["A: expected a number or a matrix", "string"]),
        ({"A": [[0.9, 0.0]]}, ["A: expected a square matrix"]),
        ({"C": [[0.1, 0.2]]}, ["Incompatible dimensions of C"]),
        ({"q": 1}, ["line", "unknown key 'q'"]),
        ({"T": 0}, ["T: expected a positive sample time"]),
    ],
)
def test_bad_model_values(files, capsys, change, words):
    folder, _, data = files
    model = _json(folder / "bad.json", TANK | change)
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"),
          f"{model}: ", *words)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"Q": [[0.1, 0.05], [0.0, 0.1]]}, ["Q: expected a symmetric matrix"]),
        ({"P0": [[1.0, 0.5], [0.0, 1.0]]}, ["P0: expected a symmetric matrix"]),
        ({"Q": [[0.1, 0.3], [0.3, 0.1]]}, ["Q: expected a positive semi-definite"]),
        ({"P0": [[1.0, 2.0], [2.0, 1.0]]}, ["P0: expected a positive semi-definite"]),
    ],
)
def test_asymmetric_and_indefinite_matrices(tmp_path, capsys, change, words):
    model = _json(tmp_path / "two.json", TWO | change)
    data = _csv(tmp_path / "d.csv", "u1,y1\n1,2\n1,3\n")
    fails(capsys, tmp_path, _estimate_args(model, data, tmp_path / "e.csv"),
          f"{model}: ", *words)


def test_asymmetric_r(tmp_path, capsys):
    spec = TWO | {"C": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0, 0.2], [0.0, 1.0]]}
    model = _json(tmp_path / "two.json", spec)
    data = _csv(tmp_path / "d.csv", "u1,y1,y2\n1,2,3\n")
    fails(capsys, tmp_path, _estimate_args(model, data, tmp_path / "e.csv"),
          f"{model}: R: expected a symmetric matrix")


@pytest.mark.parametrize("extra", [["--method", "steady"], ["--method", "mhe", "--arrival",
                                                            "steady"]])
def test_undetectable_model_for_the_steady_state(tmp_path, capsys, extra):
    spec = TWO | {"A": [[1.0, 0.0], [0.0, 0.5]], "C": [[0.0, 1.0]]}
    model = _json(tmp_path / "blind.json", spec)
    data = _csv(tmp_path / "d.csv", "u1,y1\n1,2\n1,3\n")
    fails(capsys, tmp_path, _estimate_args(model, data, tmp_path / "e.csv", *extra),
          f"{model}: (A, C) is not detectable", "mode 1")
    # the time-varying filter needs no steady state
    assert run(_estimate_args(model, data, tmp_path / "e.csv")) == 0


def test_infeasible_and_misshapen_bounds(files, capsys):
    folder, model, data = files
    out = folder / "e.csv"
    for method in ("batch", "mhe"):
        fails(capsys, folder, _estimate_args(model, data, out, "--method", method,
                                             "--x-min", "5", "--x-max", "1"),
              "--x-min, --x-max: infeasible bounds", "--x-min 5 exceeds --x-max 1", "state 1")
    fails(capsys, folder, _estimate_args(model, data, out, "--method", "batch",
                                         "--x-min", "0,1"), "--x-min: expected 1 value or n = 1")


def test_singular_q_for_full_information(files, capsys):
    folder, _, data = files
    model = _json(folder / "exact.json", TANK | {"Q": [[0.0]]})
    # a singular Q: the full-information estimate is the smoother's, not an error
    assert run(_estimate_args(model, data, folder / "b.csv", "--method", "batch")) == 0
    assert run(_estimate_args(model, data, folder / "s.csv", "--method", "smoother")) == 0
    (hb, b), (hs, s) = _table(folder / "b.csv"), _table(folder / "s.csv")
    assert hb == hs == ["k", "xhat1", "lower1", "upper1"]
    np.testing.assert_allclose(b, s, rtol=1e-12)
    # with a bound far away, the constrained estimate over the noise's own space is the same
    assert run(_estimate_args(model, data, folder / "c.csv", "--method", "batch",
                              "--x-min", "-1e9")) == 0
    np.testing.assert_allclose(_table(folder / "c.csv")[1][:, :2], s[:, :2], rtol=1e-10)
    # the MHE optimizes over the noise in its own space too: unconstrained, it is the filter
    assert run(_estimate_args(model, data, folder / "e.csv", "--method", "mhe")) == 0
    assert run(_estimate_args(model, data, folder / "k.csv", "--method", "kalman")) == 0
    np.testing.assert_allclose(_table(folder / "e.csv")[1][:, :2],
                               _table(folder / "k.csv")[1][:, :2], rtol=1e-10)


def test_prior_missing_from_the_model_file(files, capsys):
    folder, _, data = files
    no_p0 = _json(folder / "no_p0.json", {k: v for k, v in TANK.items() if k != "P0"})
    fails(capsys, folder, _estimate_args(no_p0, data, folder / "e.csv"),
          no_p0, "no key 'P0'", "--method kalman")
    no_x0 = _json(folder / "no_x0.json", {k: v for k, v in TANK.items() if k != "x0"})
    fails(capsys, folder, _estimate_args(no_x0, data, folder / "e.csv", "--method", "steady"),
          no_x0, "no key 'x0'")
    fails(capsys, folder, ["simulate", "--model", no_x0, "--samples", "3", "--input", "1",
                           "--out", folder / "s.csv"], no_x0, "no key 'x0'", "--x0")


def test_complex_data(files, capsys):
    folder, model, _ = files
    scipy.io.savemat(folder / "c.mat", {"data": np.array([[1.0, 10.0, 1.0 + 0.5j]] * 3)})
    fails(capsys, folder, _estimate_args(model, folder / "c.mat", folder / "e.csv"),
          folder / "c.mat", "variable 'data' is a complex array")
    data = _csv(folder / "c.csv", "u1,y1\n1,2\n1,1+2j\n")
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"),
          data, "line 3, column 'y1': not a number: '1+2j'")


def test_json_syntax_error_gives_line_and_column(files, capsys):
    folder, _, data = files
    model = _json(folder / "typo.json", '{\n  "A": [[0.9]],\n  "C": [[0.1]]\n  "Q": 1\n}\n')
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"),
          model, "line 4, column 3: invalid JSON")


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("", ["the file is empty"]),
        ("u1,x1,y1\n", ["no data rows after the header"]),
        ("u1,x1,y1\n1,10,1.5\n1,10.8\n", ["line 3: expected 3 values", "found 2"]),
        ("u1,x1,y1\n1,10,1.5,7\n", ["line 2: expected 3 values", "found 4"]),
        ("u1,x1,y1\n1,10,abc\n", ["line 2, column 'y1': not a number: 'abc'"]),
        ("u1,x1,y1\n1,10,1\n,10,1.5\n", ["line 3, column 'u1': missing input"]),
        ("u1,x1,y1\nNaN,10,1.5\n", ["line 2, column 'u1': missing input"]),
        ("u1,x1,y1\n1,10,1\n1,10,inf\n", ["line 3, column 'y1': infinite value"]),
        ("u1,x1,z1\n1,10,1\n", ["line 1, column 3: unknown column name 'z1'"]),
        ("u1,y1,y1\n1,10,1\n", ["line 1: duplicate column 'y1'"]),
        ("u2,u1,y1\n1,1,1\n", ["line 1, column 'u2': expected u1"]),
        ("u1,x1\n1,10\n", ["line 1: no measurement column"]),
    ],
)
def test_malformed_data_files(files, capsys, text, words):
    folder, model, _ = files
    data = _csv(folder / "bad.csv", text)
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"), f"{data}: ", *words)


@pytest.mark.parametrize(
    ("raw", "words"),
    [
        (bytes(range(256)), ["NUL byte"]),
        (b"u1,x1,y1\n1,10,1.5\xe9\n", ["line 2: not UTF-8 text"]),
        ("u1,x1,y1\n1,10,1\n".encode("utf-16"), ["UTF-16"]),
    ],
)
def test_binary_and_wrongly_encoded_data(files, capsys, raw, words):
    folder, model, _ = files
    data = folder / "bin.csv"
    data.write_bytes(raw)
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv"), f"{data}: ", *words)


def test_unreadable_data_and_missing_files(files, capsys):
    folder, model, data = files
    (folder / "adir").mkdir()
    fails(capsys, folder, _estimate_args(model, folder / "adir", folder / "e.csv"),
          "adir: is a directory")
    fails(capsys, folder, _estimate_args(model, folder / "none.csv", folder / "e.csv"),
          "none.csv: no such data file")
    fails(capsys, folder, _estimate_args(folder / "none.json", data, folder / "e.csv"),
          "none.json: no such model file")
    fails(capsys, folder, ["simulate", "--model", folder / "none.json", "--samples", "3",
                           "--out", folder / "s.csv"], "none.json: no such model file")


def test_steady_refuses_a_missing_measurement_by_line(files, capsys):
    folder, model, data = files
    lines = data.read_text().splitlines()
    lines[7] = lines[7].rsplit(",", 1)[0] + ","
    gappy = _csv(folder / "gappy.csv", "\n".join(lines) + "\n")
    fails(capsys, folder, _estimate_args(model, gappy, folder / "e.csv", "--method", "steady"),
          gappy, "line 8, column 'y1': missing measurement", "--method kalman")


@pytest.mark.parametrize(
    ("variables", "words"),
    [
        ({"volume": np.ones((3, 1))}, ["expected a variable 'data'", "found 'volume'"]),
        ({"data": np.ones((3, 5))}, ["'data' has 5 columns"]),
        ({"data": np.array([[1.0, 10, 1], [np.nan, 10, 1]])},
         ["variable 'data', row 2, column 1 (u1): missing input"]),
        ({"data": np.array([[1.0, 10, 1], [1, 10, np.inf]])},
         ["variable 'data', row 2, column 3 (y1): infinite measurement"]),
    ],
)
def test_bad_mat_files(files, capsys, variables, words):
    folder, model, _ = files
    scipy.io.savemat(folder / "bad.mat", variables)
    fails(capsys, folder, _estimate_args(model, folder / "bad.mat", folder / "e.csv"),
          folder / "bad.mat", *words)


def _corrupt_mat(path):
    scipy.io.savemat(path, {"data": np.ones((3, 3))})
    raw = bytearray(path.read_bytes())
    raw[raw.index(struct.pack("<II", 9, 72))] = 0xB1  # crashes scipy.io.loadmat
    path.write_bytes(bytes(raw))
    return path


def test_corrupt_and_truncated_mat_files(files, capsys):
    folder, model, _ = files
    bad = _corrupt_mat(folder / "corrupt.mat")
    fails(capsys, folder, _estimate_args(model, bad, folder / "e.csv"),
          bad, "unknown data type code 177")
    cut = folder / "cut.mat"
    cut.write_bytes(bad.read_bytes()[:150])
    fails(capsys, folder, _estimate_args(model, cut, folder / "e.csv"), cut, "truncated")
    garbage = folder / "garbage.mat"
    garbage.write_bytes(b"\x00\x01garbage")
    fails(capsys, folder, _estimate_args(model, garbage, folder / "e.csv"), garbage, "MATLAB")


def test_out_may_not_be_an_input(files, capsys):
    folder, model, data = files
    fails(capsys, folder, _estimate_args(model, data, data),
          "--out", "the same file as --data", "never overwrites")
    fails(capsys, folder, _estimate_args(model, data, model), "the same file as --model")
    other = folder / "sub"
    other.mkdir()
    fails(capsys, folder, _estimate_args(model, data, other / ".." / "data.csv"),
          "the same file as --data")
    os.symlink(data, folder / "link.csv")
    fails(capsys, folder, _estimate_args(model, data, folder / "link.csv"),
          "the same file as --data")
    os.link(model, folder / "hard.json")
    fails(capsys, folder, _estimate_args(model, data, folder / "hard.json"),
          "the same file as --model")
    fails(capsys, folder, _estimate_args(model, data, other), "is a directory")
    fails(capsys, folder, ["simulate", "--model", model, "--samples", "3", "--input", "1",
                           "--out", model], "the same file as --model")
    (folder / "u.csv").write_text("u1\n1\n")
    fails(capsys, folder, ["simulate", "--model", model, "--inputs", folder / "u.csv",
                           "--out", folder / "u.csv"], "the same file as --inputs")


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--method", "ekf"], ["argument --method: invalid choice: 'ekf'"]),
        (["--level", "1.5"], ["argument --level"]),
        (["--method", "mhe", "--horizon", "0"], ["argument --horizon"]),
        (["--method", "batch", "--x-min", "abc"], ["argument --x-min"]),
        (["--method", "batch", "--x-max", "nan"], ["argument --x-max: expected finite"]),
        (["--x-min", "0"], ["argument --x-min: applies only to --method batch or mhe"]),
        (["--method", "smoother", "--x-max", "0"], ["argument --x-max", "not smoother"]),
        (["--horizon", "5"], ["argument --horizon: applies only to --method mhe"]),
        (["--method", "batch", "--arrival", "fixed"], ["argument --arrival"]),
        (["--method", "mhe", "--level", "0.9"], ["argument --level", "no covariances"]),
        (["--bogus"], ["unrecognized arguments: --bogus"]),
    ],
)
def test_bad_estimate_options(files, capsys, extra, words):
    folder, model, data = files
    fails(capsys, folder, _estimate_args(model, data, folder / "e.csv", *extra), *words, code=2)


@pytest.mark.parametrize(
    ("extra", "words", "code"),
    [
        ([], ["--samples (or --inputs)"], 2),
        (["--samples", "-3"], ["argument --samples"], 2),
        (["--samples", "3", "--seed", "x"], ["argument --seed"], 2),
        (["--samples", "3", "--input", "1", "--inputs", "u.csv"], ["not allowed with"], 2),
        (["--samples", "3"], ["--input or --inputs is required", "m = 1"], 1),
        (["--samples", "3", "--input", "1,2"], ["--input: expected 1 value or m = 1"], 1),
        (["--samples", "3", "--input", "1", "--x0", "1,2"], ["--x0: expected n = 1"], 1),
    ],
)
def test_bad_simulate_options(files, capsys, extra, words, code):
    folder, model, _ = files
    fails(capsys, folder, ["simulate", "--model", model, "--out", folder / "s.csv", *extra],
          *words, code=code)


def test_bad_inputs_file_for_simulate(files, capsys):
    folder, model, _ = files
    u = _csv(folder / "u.csv", "u1\n1\n\nx\n")
    fails(capsys, folder, ["simulate", "--model", model, "--inputs", u, "--out",
                           folder / "s.csv"], u, "line 4, column 'u1': not a number")
    u = _csv(folder / "u2.csv", "u1,u2\n1,2\n")
    fails(capsys, folder, ["simulate", "--model", model, "--inputs", u, "--out",
                           folder / "s.csv"], u, "2 input column(s), expected m = 1")
    u = _csv(folder / "u3.csv", "u1\n1\n2\n")
    fails(capsys, folder, ["simulate", "--model", model, "--inputs", u, "--samples", "5",
                           "--out", folder / "s.csv"], "--samples 5", "2 samples")


def test_an_unstable_simulation_writes_nothing(tmp_path, capsys):
    model = _json(tmp_path / "m.json", {"A": 1e200, "C": 1, "Q": 1, "R": 1, "x0": 1.0})
    fails(capsys, tmp_path, ["simulate", "--model", model, "--samples", "50", "--seed", "1",
                             "--out", tmp_path / "s.csv"], "overflow")


def test_unexpected_exceptions_are_one_line_exit_3(files, capsys, monkeypatch):
    folder, model, data = files

    def broken(*args, **kwargs):
        raise ValueError("a bug\nin two lines")

    monkeypatch.setattr(xhat, "kalman_filter", broken)
    before = _snapshot(folder)
    assert run(_estimate_args(model, data, folder / "e.csv")) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("xhat: error: internal error: ValueError: a bug in two lines")
    assert _snapshot(folder) == before


def test_an_estimator_failure_leaves_no_output(files, capsys, monkeypatch):
    folder, model, data = files
    out = folder / "e.csv"

    def fail(*args, **kwargs):
        raise xhat.NumericalError("innovation covariance C P C' + R at sample 3 is not "
                                  "positive definite")

    monkeypatch.setattr(xhat, "rts_smoother", fail)
    fails(capsys, folder, _estimate_args(model, data, out, "--method", "smoother"),
          f"{data} with {model}: innovation covariance")


def test_help_exits_zero(capsys):
    assert run(["estimate", "--help"]) == 0
    assert "--x-min" in capsys.readouterr().out


def test_subprocess_bad_inputs_print_one_line_without_traceback(tmp_path):
    model = write_model(tmp_path / "tank.json", xhat.tank(), x0=10.0, P0=0.2)
    bad = _corrupt_mat(tmp_path / "corrupt.mat")
    asym = _json(tmp_path / "asym.json", TWO | {"Q": [[0.1, 0.05], [0.0, 0.1]]})
    runs = [
        (_estimate_args(model, bad, tmp_path / "e.csv"), "corrupt.mat", 1),
        (_estimate_args(asym, tmp_path / "d.csv", tmp_path / "e.csv"), "asym.json: Q", 1),
        (_estimate_args(model, bad, tmp_path / "e.csv", "--level", "7"), "--level", 2),
    ]
    for args, word, code in runs:
        proc = subprocess.run([sys.executable, "-m", "xhat.cli", *map(str, args)],
                              capture_output=True, text=True, cwd=tmp_path)
        assert proc.returncode == code, proc.stderr
        assert "Traceback" not in proc.stderr and word in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["asym.json", "corrupt.mat",
                                                         "tank.json"]


def test_negative_option_values_need_no_equals_sign(files, capsys):
    folder, model, data = files
    assert run(_estimate_args(model, data, folder / "e.csv", "--method", "batch",
                              "--x-min", "-1e3", "--x-max", "1e3")) == 0
    assert run(["simulate", "--model", model, "--samples", "5", "--input", "-1", "--x0", "-2",
                "--seed", "1", "--out", folder / "s.csv"]) == 0
    assert read_record(folder / "s.csv").x[0, 0] == -2.0


def test_estimate_output_of_an_unknown_format_is_refused(files, capsys):
    folder, model, data = files
    fails(capsys, folder, _estimate_args(model, data, folder / "e.png"), "--out",
          "unknown output format '.png'")


NEAR_SINGULAR = {"A": [[-1.0, 0.0326], [-0.3, -1.0]], "B": [[1.0], [0.0]],
                 "C": [[0.0725, -0.4604], [-0.3, -0.608]],
                 "Q": [[2.0, 1.3599631813538602e-09], [1.3599631813538602e-09, 1.85e-18]],
                 "R": [[0.00744, -0.02588], [-0.02588, 1.104]], "x0": [0.0, 0.0],
                 "P0": [[1.9e-19, 4.4e-19], [4.4e-19, 4.0]]}


def test_an_ill_conditioned_model_is_a_runtime_error_not_an_internal_one(tmp_path, capsys):
    model = _json(tmp_path / "ill.json", NEAR_SINGULAR)
    rng = np.random.default_rng(0)
    rows = "\n".join(f"{u:.3f},{a:.3f},{b:.3f}" for u, a, b in rng.standard_normal((12, 3)))
    data = _csv(tmp_path / "d.csv", "u1,y1,y2\n" + rows + "\n")
    for method in METHODS_ALL:
        code = run(_estimate_args(model, data, tmp_path / f"{method}.csv", "--method", method))
        err = capsys.readouterr().err
        assert code in (0, 1) and err.count("\n") == code, (method, err)
        assert "internal error" not in err and "Traceback" not in err
        if code:
            assert "ill.json" in err and not (tmp_path / f"{method}.csv").exists()


METHODS_ALL = ("kalman", "steady", "smoother", "batch", "mhe")

_cells = st.sampled_from([0.0, 1.0, -1.0, 0.5, 2.0, 1e-9, 1e9, -1e150, 1e300, 1e-300])
_sizes = st.tuples(st.integers(1, 2), st.integers(0, 1), st.integers(1, 2))


@st.composite
def _model_and_record(draw):
    n, m, p = draw(_sizes)

    def matrix(r, c):
        return draw(st.lists(st.lists(_cells, min_size=c, max_size=c), min_size=r, max_size=r))

    def gram(k):
        M = np.array(matrix(k, k))
        with np.errstate(over="ignore"):
            return (M @ M.T + draw(st.sampled_from([0.0, 1e-3, 1.0])) * np.eye(k)).tolist()

    spec = {"A": matrix(n, n), "C": matrix(p, n), "Q": gram(n), "R": gram(p),
            "x0": draw(st.lists(_cells, min_size=n, max_size=n)), "P0": gram(n)}
    if m:
        spec["B"] = matrix(n, m)
    N = draw(st.integers(1, 15))
    rows = [[draw(_cells) for _ in range(m + p)] for _ in range(N)]
    header = [f"u{i + 1}" for i in range(m)] + [f"y{i + 1}" for i in range(p)]
    return spec, header, rows


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=_model_and_record(), method=st.sampled_from(METHODS_ALL))
def test_random_models_and_records_never_reach_the_internal_error(tmp_path, case, method):
    spec, header, rows = case
    try:
        text = json.dumps(spec, allow_nan=False)
    except ValueError:  # the Gram matrix overflowed
        return
    (tmp_path / "m.json").write_text(text)
    (tmp_path / "d.csv").write_text(",".join(header) + "\n"
                                    + "\n".join(",".join(map(repr, r)) for r in rows) + "\n")
    out = tmp_path / "e.csv"
    out.unlink(missing_ok=True)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = run(_estimate_args(tmp_path / "m.json", tmp_path / "d.csv", out,
                                  "--method", method))
    assert code in (0, 1), err.getvalue()
    assert err.getvalue().count("\n") == code and "Traceback" not in err.getvalue()
    assert out.exists() == (code == 0)
    assert not list(tmp_path.glob(".*.tmp"))


# ------------------------------------------------------------------- time-stamped records
NO_INPUT = {"A": [[0.9, 0.2], [0.0, 0.7]], "C": [[1.0, 0.0]], "Q": [[0.1, 0.0], [0.0, 0.2]],
            "R": [[0.3]], "x0": [0.0, 0.0], "P0": [[1.0, 0.0], [0.0, 1.0]]}
_DROPPED = [2, 3, 9, 17]


def _stamped(folder, stamps, *, drop=(), name="t"):
    """A no-input record with a time column (and the same record on the full grid with the
    dropped rows' measurements left empty)."""
    y = (np.sin(0.3 * np.arange(len(stamps))) + 1.0).tolist()
    rows = [f"{s},{v!r}" for k, (s, v) in enumerate(zip(stamps, y, strict=True))
            if k not in drop]
    stamped = folder / "stamped.csv"
    stamped.write_text(f"{name},y1\n" + "\n".join(rows) + "\n")
    full = folder / "full.csv"
    full.write_text("y1\n" + "\n".join("nan" if k in drop else repr(v) for k, v in enumerate(y))
                    + "\n")
    return stamped, full


def _split_time(path):
    """The first column of a CSV file, and the text of the others."""
    lines = path.read_text().splitlines(keepends=True)
    cut = [line.split(",", 1) for line in lines]
    return [first for first, _ in cut], "".join(rest for _, rest in cut)


@pytest.mark.parametrize("method", ["kalman", "smoother", "batch", "mhe"])
def test_time_column_with_dropped_rows_equals_the_record_with_missing_samples(
        tmp_path, capsys, method):
    model = _json(tmp_path / "m.json", NO_INPUT)
    stamps = [f"{100 + 0.25 * k:.2f}" for k in range(24)]
    stamped, full = _stamped(tmp_path, stamps, drop=_DROPPED)
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert run(_estimate_args(model, full, a, "--method", method)) == 0
    assert run(_estimate_args(model, stamped, b, "--method", method, "--time-column", "t",
                              "--period", "0.25")) == 0
    assert "24 samples" in capsys.readouterr().out
    times, rest = _split_time(b)
    assert rest == a.read_text()
    assert times == ["t"] + [repr(100 + 0.25 * k) for k in range(25)]
    assert len(a.read_text().splitlines()) == 26  # header and N+1 estimates


def test_iso_time_stamps_use_the_model_files_sample_time(tmp_path, capsys):
    spec = {"A": [[-0.5]], "C": [[1.0]], "Q": [[0.1]], "R": [[0.2]], "T": 0.5, "x0": [0.0],
            "P0": [[1.0]]}
    model = _json(tmp_path / "m.json", spec)
    stamps = [f"2024-05-01T23:59:{50 + k // 2:02d}.{5 * (k % 2)}" if k < 20
              else f"2024-05-02T00:00:{(k - 20) // 2:02d}.{5 * (k % 2)}" for k in range(30)]
    stamped, full = _stamped(tmp_path, stamps, drop=[4, 21, 22])
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert run(_estimate_args(model, full, a)) == 0
    assert run(_estimate_args(model, stamped, b, "--time-column", "t")) == 0
    assert "3 missing time stamp(s)" in capsys.readouterr().out
    times, rest = _split_time(b)
    assert rest == a.read_text()
    assert times == ["t", *stamps, "2024-05-02T00:00:05.0"]  # the gaps written like the rest


@pytest.mark.parametrize(("stamps", "words"), [
    (["0", "1", "2.5", "3"], ("line 4", "'t'", "'2.5'", "off the grid of period 1 s")),
    (["0", "1", "1", "3"], ("line 4", "'1'", "repeats line 3")),
    (["0", "2", "1", "3"], ("line 4", "comes after the later '2' (line 3)", "sort")),
    (["0", "1", "", "3"], ("line 4", "(empty) is missing")),
    (["0", "1", "2024-01-01T00:00:02", "3"], ("line 4", "not a number of seconds")),
])
def test_bad_time_stamps_name_the_first_line(tmp_path, capsys, stamps, words):
    model = _json(tmp_path / "m.json", NO_INPUT)
    stamped, _ = _stamped(tmp_path, stamps)
    fails(capsys, tmp_path, _estimate_args(model, stamped, tmp_path / "o.csv", "--time-column",
                                           "t", "--period", "1"), *words)


def test_time_column_needs_a_sample_time_and_a_column(tmp_path, capsys):
    model = _json(tmp_path / "m.json", NO_INPUT)
    stamped, full = _stamped(tmp_path, ["0", "1", "2"])
    out = tmp_path / "o.csv"
    fails(capsys, tmp_path, _estimate_args(model, stamped, out, "--time-column", "t"),
          "no sample time T", "--period")
    fails(capsys, tmp_path, _estimate_args(model, stamped, out, "--time-column", "time",
                                           "--period", "1"),
          "unknown column name 't'", "time column 'time'")
    fails(capsys, tmp_path, _estimate_args(model, full, out, "--period", "1"),
          "--period", "only with --time-column", code=2)
    fails(capsys, tmp_path, _estimate_args(model, stamped, out, "--time-column", "t",
                                           "--period", "0"), "--period", code=2)


def test_a_missing_time_stamp_cannot_hide_missing_inputs(tmp_path, capsys):
    model = _json(tmp_path / "tank.json", TANK)
    data = tmp_path / "d.csv"
    data.write_text("t,u1,y1\n0,1,2.0\n1,1,2.1\n3,1,2.2\n")
    fails(capsys, tmp_path, _estimate_args(model, data, tmp_path / "o.csv", "--time-column", "t",
                                           "--period", "1"),
          "no line for the sample 2 periods after '0' (after line 3)", "inputs")


def test_hold_inputs_keeps_the_last_inputs_over_a_missing_time_stamp(tmp_path, capsys):
    model = _json(tmp_path / "tank.json", TANK)
    data = tmp_path / "d.csv"
    data.write_text("t,u1,y1\n0,1,2.0\n1,0.5,2.1\n4,1.5,2.2\n5,1,2.3\n")
    full = tmp_path / "full.csv"
    full.write_text("u1,y1\n1,2.0\n0.5,2.1\n0.5,nan\n0.5,nan\n1.5,2.2\n1,2.3\n")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert run(_estimate_args(model, full, a, "--method", "smoother")) == 0
    assert run(_estimate_args(model, data, b, "--method", "smoother", "--time-column", "t",
                              "--period", "1", "--hold-inputs")) == 0
    assert "6 samples, n = 1, 2 missing time stamp(s)" in capsys.readouterr().out
    times, rest = _split_time(b)
    assert rest == a.read_text()
    assert times == ["t", "0.0", "1.0", "2.0", "3.0", "4.0", "5.0", "6.0"]
    # without a time column it holds missing input cells only: a complete record is as it is
    c = tmp_path / "c.csv"
    assert run(_estimate_args(model, full, c, "--method", "smoother", "--hold-inputs")) == 0
    assert c.read_text() == a.read_text()
