"""``xhat check`` (and ``estimate --check``): NIS and whiteness per sensor, what they suggest, exit
code 0 whether consistent or not and 1 on bad input; ``--version``, ``python -m xhat``, help."""

import subprocess
import sys

import numpy as np
import pytest

import xhat
from xhat.cli import main
from xhat.io import Record, write_record
from xhat.modelfile import write_model

TRUE = xhat.LinearModel(A=[[0.95, 0.0], [0.0, 0.9]], B=None, C=np.eye(2), Q=np.diag([1.0, 0.5]),
                        R=np.diag([0.1, 0.2]))
X0, P0 = np.zeros(2), np.eye(2)


@pytest.fixture
def record(tmp_path):
    data = xhat.simulate(TRUE, np.zeros((400, 0)), X0, seed=8)
    write_record(tmp_path / "d.csv", Record(u=data.u, y=data.y))
    return tmp_path


def _check(tmp_path, model, *args):
    write_model(tmp_path / "m.json", model, x0=X0, P0=P0)
    return main(["check", "--model", str(tmp_path / "m.json"), "--data",
                 str(tmp_path / "d.csv"), *args])


def _with(**changes):
    fields = dict(A=TRUE.A, B=None, C=TRUE.C, Q=TRUE.Q, R=TRUE.R)
    return xhat.LinearModel(**(fields | changes))


def test_the_true_model_is_consistent(record, capsys):
    assert _check(record, TRUE) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("xhat: check: 400 samples, p = 2") and "; consistent" in lines[0]
    assert [line.split(":")[0].strip() for line in lines[1:]] == ["y1", "y2"]
    assert all("y" in line and ": consistent:" in line for line in lines[1:])


def test_R_too_large_for_one_sensor_is_named(record, capsys):
    assert _check(record, _with(R=np.diag([0.1, 20.0]))) == 0  # a report, not a failure
    out = capsys.readouterr().out
    assert "NOT consistent" in out.splitlines()[0]
    y1, y2 = out.splitlines()[1:]
    assert "R looks too large for y2" in y2 and "y1" not in y2
    assert "R looks too large" not in y1


def test_Q_too_small_shows_as_correlated_innovations(record, capsys):
    assert _check(record, _with(Q=np.diag([1e-4, 0.5]))) == 0
    y1 = capsys.readouterr().out.splitlines()[1]
    assert y1.startswith("  y1: NOT consistent") and "Q may be too small: innovations are " \
                                                      "correlated" in y1


def test_estimate_check_prints_the_same_verdicts(record, capsys):
    model = _with(R=np.diag([0.1, 20.0]))
    assert _check(record, model, "--level", "0.99") == 0
    verdicts = capsys.readouterr().out.splitlines()[1:]
    assert main(["estimate", "--model", str(record / "m.json"), "--data",
                 str(record / "d.csv"), "--out", str(record / "e.csv"), "--check",
                 "--level", "0.99"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("xhat: kalman: 400 samples")
    assert [line.strip() for line in printed[1:]] == [line.strip() for line in verdicts]


@pytest.mark.parametrize(("args", "code", "start"), [
    (["check", "--model", "nowhere.json", "--data", "d.csv"], 1, "xhat: error: nowhere.json"),
    (["check", "--model", "m.json"], 2, "xhat check: error: the following arguments"),
    (["check", "--model", "m.json", "--data", "d.csv", "--level", "2"], 2,
     "xhat check: error: argument --level"),
    (["estimate", "--model", "m.json", "--data", "d.csv", "--out", "e.csv", "--method",
      "kalmann"], 2, "xhat estimate: error: argument --method"),
])
def test_bad_input_is_one_line_and_its_exit_code(record, capsys, monkeypatch, args, code, start):
    write_model(record / "m.json", TRUE, x0=X0, P0=P0)
    monkeypatch.chdir(record)
    assert main(args) == code
    err = capsys.readouterr().err
    assert err.startswith(start) and len(err.strip().splitlines()) == 1


def test_a_model_without_its_prior_is_refused(record, capsys):
    write_model(record / "m.json", TRUE)
    assert main(["check", "--model", str(record / "m.json"), "--data",
                 str(record / "d.csv")]) == 1
    assert "no key 'x0'" in capsys.readouterr().err


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"xhat {xhat.__version__}"


@pytest.mark.parametrize("command", ["lab", "simulate", "estimate", "check", "fit"])
def test_help_of_every_command_has_an_example_and_explains_the_files(command, capsys):
    assert main([command, "--help"]) == 0
    text = capsys.readouterr().out
    assert "example" in text and f"xhat {command} " in text.split("example", 1)[1]
    if command != "simulate":
        assert "y1..yp" in text  # the data columns
    if command != "fit":
        assert "A, C, Q, R" in text and "x0, P0" in text  # the model file's keys


def test_python_dash_m_xhat(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "xhat", "--version"], capture_output=True,
                          text=True, cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.strip() == f"xhat {xhat.__version__}"


def test_a_sensor_that_measured_nothing_is_said_so_and_the_others_are_tested(tmp_path,
                                                                            capsys):
    data = xhat.simulate(TRUE, np.zeros((400, 0)), X0, seed=8)
    y = data.y.copy()
    y[:, 1] = np.nan  # y2 dead for the whole record
    write_record(tmp_path / "d.csv", Record(u=data.u, y=y))
    assert _check(tmp_path, TRUE) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "; consistent" in lines[0]
    assert lines[1].startswith("  y1: consistent")
    assert lines[2] == "  y2: not tested: fewer than 2 measurements of it in the record"
