"""``xhat fit``: a model file fitted to a record, written whole, read back by ``estimate``."""

import numpy as np
import pytest

import xhat
from xhat.cli import main
from xhat.io import Record, write_record
from xhat.modelfile import read_model, write_model

TRUE_Q, TRUE_R = 0.05, 0.4


@pytest.fixture
def files(tmp_path):
    """A 2-state, 1-output model file whose Q and R are 10x off, and a record of the truth."""
    A = np.array([[0.95, 0.1], [0.0, 0.9]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    truth = xhat.LinearModel(A, B, C, Q=TRUE_Q * np.eye(2), R=[[TRUE_R]])
    start = truth.replace(Q=0.5 * np.eye(2), R=[[4.0]])
    u = np.sin(np.arange(4000) / 20.0)
    data = xhat.simulate(truth, u, np.zeros(2), seed=3)
    model_file = write_model(tmp_path / "m.json", start, x0=np.zeros(2), P0=np.eye(2))
    data_file = tmp_path / "d.csv"
    write_record(data_file, Record(u=u[:, None], y=data.y))
    return model_file, data_file, truth


def test_fit_writes_a_model_file_estimate_reads(files, tmp_path, capsys):
    model_file, data_file, _ = files
    out = tmp_path / "fitted.json"
    code = main(["fit", "--model", str(model_file), "--data", str(data_file), "--out", str(out),
                 "--structure", "scalar"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    fitted, prior = read_model(out)
    # the record's own optimum, by an independent route: the library on the same numbers
    model, _ = read_model(model_file)
    ref = xhat.fit_noise(model, xhat.io.read_record(data_file, n=2, m=1, p=1).y,
                         np.sin(np.arange(4000) / 20.0)[:, None], x0=np.zeros(2),
                         P0=np.eye(2), structure="scalar")
    np.testing.assert_allclose(fitted.Q, ref.model.Q, rtol=1e-12)
    np.testing.assert_allclose(fitted.R, ref.model.R, rtol=1e-12)
    assert abs(fitted.R[0, 0] - TRUE_R) < 0.1 * TRUE_R  # N = 4000: a few per cent
    np.testing.assert_array_equal(fitted.A, model.A)
    assert set(prior) == {"x0", "P0"}
    # the report: values with standard errors, verdicts before and after
    assert "Q[1,1] = " in printed and "+- " in printed and "R[1,1] = " in printed
    nis = next(line for line in printed.splitlines() if line.strip().startswith("NIS y1:"))
    before, after = nis.split("->")
    assert "too small" in before and after.strip().endswith("consistent")
    assert "Q[1,2]" not in printed  # a scalar multiple: no free off-diagonal entry to report
    assert "wrote" in printed
    est = tmp_path / "est.csv"
    assert main(["estimate", "--model", str(out), "--data", str(data_file),
                 "--out", str(est)]) == 0
    assert est.stat().st_size > 0


def test_fit_refuses_bad_requests_with_one_line(files, tmp_path, capsys):
    model_file, data_file, _ = files
    for args, words in (
        (["--out", str(tmp_path / "f.csv")], "give a .json file name"),
        (["--out", str(model_file)], "never overwrites an input"),
        (["--out", str(tmp_path / "f.json"), "--fit", "Q,W"], "unknown W"),
    ):
        code = main(["fit", "--model", str(model_file), "--data", str(data_file), *args])
        err = capsys.readouterr().err
        assert code == 1 and len(err.strip().splitlines()) == 1 and words in err, err
    assert not (tmp_path / "f.json").exists()
    assert main(["fit", "--model", str(model_file), "--data", str(data_file), "--out",
                 str(tmp_path / "f.json"), "--method", "magic"]) == 2


def test_a_fit_that_fails_leaves_no_output(tmp_path, capsys):
    model = xhat.LinearModel([[0.9]], None, [[1.0]], Q=[[0.1]], R=[[0.1]])
    model_file = write_model(tmp_path / "m.json", model, x0=[0.0], P0=[[1.0]])
    data_file = tmp_path / "d.csv"
    write_record(data_file, Record(u=np.zeros((2, 0)), y=np.array([[1.0], [2.0]])))
    out = tmp_path / "f.json"
    code = main(["fit", "--model", str(model_file), "--data", str(data_file), "--out",
                 str(out)])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("xhat: error: ") and len(err.splitlines()) == 1
    assert not out.exists()


def test_fit_gate_leaves_outliers_out_and_says_how_many(files, tmp_path, capsys):
    model_file, _, truth = files
    u = np.sin(np.arange(4000) / 20.0)
    y = xhat.simulate(truth, u, np.zeros(2), seed=3).y.copy()
    y[[500, 1500, 2500, 3500], 0] += 40.0  # ~20 sigma of y
    data_file = write_record(tmp_path / "wild.csv", Record(u=u[:, None], y=y))
    outs = {}
    for gate in (None, "0.999"):
        out = tmp_path / f"fitted-{gate}.json"
        code = main(["fit", "--model", str(model_file), "--data", str(data_file), "--out",
                     str(out), "--structure", "scalar"] + (["--gate", gate] if gate else []))
        printed = capsys.readouterr().out
        assert code == 0, printed
        outs[gate] = (read_model(out)[0], printed)
    plain, gated = outs[None][0], outs["0.999"][0]
    assert "gate 0" not in outs[None][1]
    line = next(x for x in outs["0.999"][1].splitlines() if x.startswith("gate 0.999"))
    count = int(line.split("rejected ")[1].split(" of ")[0])
    assert 4 <= count <= 15 and "of 4000 measurements" in line
    ref = xhat.fit_noise(read_model(model_file)[0], y, u[:, None], x0=np.zeros(2),
                         P0=np.eye(2), structure="scalar", gate=0.999)
    np.testing.assert_allclose(gated.R, ref.model.R, rtol=1e-10)
    assert abs(gated.R[0, 0] - TRUE_R) < 0.1 * TRUE_R < abs(plain.R[0, 0] - TRUE_R)


def test_fit_prior_diffuse_and_stationary(tmp_path, capsys):
    walk = xhat.LinearModel(1.0, None, 1.0, Q=1.0, R=1.0)  # no stationary distribution
    y = xhat.simulate(walk.replace(Q=0.3, R=2.0), 800, 5.0, seed=4).y
    data_file = write_record(tmp_path / "d.csv", Record(u=np.zeros((800, 0)), y=y))
    model_file = write_model(tmp_path / "m.json", walk, x0=[123.0], P0=[[0.01]])
    out = tmp_path / "f.json"
    args = ["fit", "--model", str(model_file), "--data", str(data_file), "--out", str(out)]
    assert main([*args, "--prior", "diffuse"]) == 0
    printed = capsys.readouterr().out
    assert "prior: diffuse" in printed
    fitted, prior = read_model(out)
    ref = xhat.fit_noise(walk, y, P0="diffuse")
    np.testing.assert_allclose(fitted.Q, ref.model.Q, rtol=1e-10)
    np.testing.assert_allclose(fitted.R, ref.model.R, rtol=1e-10)
    assert prior["x0"].tolist() == [123.0] and prior["P0"].tolist() == [[0.01]]  # untouched
    # the file's tight, wrong prior: a different (worse) fit
    assert main(args) == 0
    capsys.readouterr()
    assert not np.allclose(read_model(out)[0].Q, ref.model.Q, rtol=1e-3)
    # stationary: refused for the random walk (named), written for a stable model
    assert main([*args, "--prior", "stationary"]) == 1
    assert "stationary" in capsys.readouterr().err
    stable = walk.replace(A=0.9)
    ys = xhat.simulate(stable.replace(Q=0.3, R=2.0), 800, 0.0, seed=5).y
    write_record(data_file, Record(u=np.zeros((800, 0)), y=ys))
    model_file = write_model(tmp_path / "s.json", stable)
    args[2] = str(model_file)
    assert main([*args, "--prior", "stationary"]) == 0
    assert "prior: stationary" in capsys.readouterr().out
    fitted, prior = read_model(out)
    np.testing.assert_allclose(prior["P0"], xhat.priors.stationary_covariance(fitted),
                               rtol=1e-10)


def test_fit_shows_a_progress_bar_on_a_terminal_only(files, tmp_path, capsys, monkeypatch):
    import io
    import sys

    class FakeTTY(io.StringIO):
        def isatty(self):
            return True

    model_file, data_file, _ = files
    args = ["fit", "--model", str(model_file), "--data", str(data_file), "--structure",
            "scalar", "--iterations", "40"]
    # (40 EM iterations are not enough: the report says "NOT converged", no warning escapes)
    assert main([*args, "--out", str(tmp_path / "a.json")]) == 0
    assert "[" not in capsys.readouterr().err  # not a terminal: silent
    tty = FakeTTY()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main([*args, "--out", str(tmp_path / "b.json")]) == 0
    text = tty.getvalue()
    assert "\rxhat fit (em) [" in text and "40/40" in text and "log-likelihood" in text
    assert text.endswith("\r")
