"""``xhat lab`` on a record of one's own, with the tank's parameters or a model file."""

import json

import numpy as np
import pytest
import scipy.io

import xhat
from xhat.cli import main
from xhat.io import Record, write_record
from xhat.lab import format_report, run_lab_on
from xhat.modelfile import write_model


@pytest.fixture
def record(tmp_path):
    data = xhat.simulate(xhat.tank(), np.ones(30), 10.0, seed=4)
    write_record(tmp_path / "d.csv", Record(u=data.u, y=data.y, x=data.x[:-1]))
    write_record(tmp_path / "y.csv", Record(u=data.u, y=data.y))
    return tmp_path, data


def _lab(tmp_path, *args):
    return main(["lab", "--out", str(tmp_path / "lab"), "--no-plots", *args])


def test_lab_on_the_users_record_with_R_1_equals_the_library(record, capsys):
    tmp_path, data = record
    assert _lab(tmp_path, "--data", str(tmp_path / "d.csv"), "--R", "1", "--horizon", "5") == 0
    printed = capsys.readouterr().out
    assert "Record: " in printed and "30 samples" in printed
    summary = json.loads((tmp_path / "lab" / "summary.json").read_text())
    assert summary["model"]["R"] == [[1.0]] and summary["prior"]["horizon"] == 5
    model = xhat.tank(R=1.0)
    r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    rmse = float(np.sqrt(np.mean((r.predicted_means[:-1] - data.x[:-1]) ** 2)))
    assert summary["methods"]["kalman"]["rmse"] == pytest.approx(rmse, rel=1e-12)
    mhe = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2).run(data.y, data.u)
    rmse = float(np.sqrt(np.mean((mhe.means[:-1] - data.x[:-1]) ** 2)))
    assert summary["methods"]["mhe"]["rmse"] == pytest.approx(rmse, rel=1e-12)
    lib = run_lab_on(model, data.y, data.u, x0=[10.0], P0=[[0.2]], truth=data.x[:-1],
                     horizon=5, seed=5, source=str(tmp_path / "d.csv"))
    # the tables but the timings (from column 30 in the last one)
    strip = [line[:30] for line in format_report(lib).splitlines()]
    assert [line[:30] for line in printed.splitlines()[:len(strip)]] == strip


def test_without_true_states_no_rmse_but_the_record_consistency(record, capsys):
    tmp_path, _ = record
    assert _lab(tmp_path, "--data", str(tmp_path / "y.csv")) == 0
    printed = capsys.readouterr().out
    assert "no true states" in printed and "NIS y1" in printed and "whiteness y1" in printed
    summary = json.loads((tmp_path / "lab" / "summary.json").read_text())
    assert summary["methods"]["kalman"]["rmse"] is None
    assert summary["methods"]["kalman"]["coverage"] is None
    assert set(summary["record"]) == {"NIS y1", "whiteness y1"}
    assert "u1,y1" in (tmp_path / "lab" / "data.csv").read_text().splitlines()[0]


def test_a_mat_record_and_a_model_file_with_the_prior_overridden(record, capsys):
    tmp_path, data = record
    scipy.io.savemat(tmp_path / "d.mat", {"u": data.u, "y": data.y})
    write_model(tmp_path / "m.json", xhat.tank(Q=0.3), x0=[9.0], P0=[[1.0]])
    assert _lab(tmp_path, "--data", str(tmp_path / "d.mat"), "--model",
                str(tmp_path / "m.json"), "--x0", "11", "--level", "0.9") == 0
    summary = json.loads((tmp_path / "lab" / "summary.json").read_text())
    assert summary["prior"] == {"x0": [11.0], "P0": [[1.0]], "horizon": 10}
    assert summary["model"]["Q"] == [[0.3]] and summary["level"] == 0.9


def test_tank_parameters_without_data_simulate_that_tank(tmp_path, capsys):
    assert _lab(tmp_path, "--kv", "0.2", "--samples", "20", "--P0", "0.5") == 0
    summary = json.loads((tmp_path / "lab" / "summary.json").read_text())
    assert summary["model"]["C"] == [[0.2]] and summary["samples"] == 20
    assert summary["prior"]["P0"] == [[0.5]]
    assert summary["methods"]["kalman"]["rmse"] is not None  # simulated: the truth is known


@pytest.mark.parametrize(("args", "words"), [
    (["--model", "m.json", "--R", "1"], "argument --R: not with --model"),
    (["--data", "d.csv", "--samples", "10"], "argument --samples: not with --data"),
    (["--kv", "-1"], "argument --kv:"),
    (["--horizon", "0"], "argument --horizon:"),
    (["--R", "x"], "argument --R:"),
])
def test_bad_lab_options_are_one_usage_line(record, capsys, args, words):
    tmp_path, _ = record
    assert main(["lab", "--out", str(tmp_path / "lab"), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("xhat lab: error: ") and words in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "lab").exists()


@pytest.mark.parametrize(("content", "words"), [
    ("u1,y1,y2\n1,2,3\n1,2,3\n", "2 measurement column(s)"),
    ("u1,y1\n1,2\n", "the lab needs at least 2"),
    ("u1,y1\n1,x\n1,2\n", "line 2"),
])
def test_bad_records_are_one_error_line(tmp_path, capsys, content, words):
    (tmp_path / "bad.csv").write_text(content)
    assert _lab(tmp_path, "--data", str(tmp_path / "bad.csv")) == 1
    err = capsys.readouterr().err
    assert err.startswith("xhat: error: ") and words in err
    assert len(err.strip().splitlines()) == 1


def test_report_of_the_lab_on_the_record(record, capsys, monkeypatch):
    import matplotlib.figure

    import xhat.plot

    def one_figure(report):  # the wiring, not matplotlib's speed
        assert report.truth is None and report.source.endswith("y.csv")
        fig = matplotlib.figure.Figure(figsize=(1, 1))
        fig.add_subplot().plot(report.data.y[:, 0])
        return {"record": fig}

    monkeypatch.setattr(xhat.plot, "lab_figures", one_figure)
    tmp_path, _ = record
    assert _lab(tmp_path, "--data", str(tmp_path / "y.csv"), "--report") == 0
    html = (tmp_path / "lab" / "report.html").read_text()
    assert html.lstrip().lower().startswith("<!doctype html") and "y.csv" in html


def test_the_table_says_the_expected_nees_and_nis_of_the_models_dimensions(tmp_path, capsys):
    # The time-averaged NEES and NIS are not divided by n and p: they average n and p.
    model = xhat.LinearModel(A=[[0.9, 0.1], [0.0, 0.8]], B=[[1.0], [0.5]], C=np.eye(2),
                             Q=0.1 * np.eye(2), R=np.diag([0.2, 0.3]))
    write_model(tmp_path / "m.json", model, x0=np.zeros(2), P0=np.eye(2))
    data = xhat.simulate(model, np.ones((80, 1)), np.zeros(2), seed=3)
    write_record(tmp_path / "d.csv", Record(u=data.u, y=data.y, x=data.x[:-1]))
    assert _lab(tmp_path, "--data", str(tmp_path / "d.csv"), "--model",
                str(tmp_path / "m.json")) == 0
    printed = capsys.readouterr().out
    assert "expected n = 2 and p = 2)" in printed and "expected 1)" not in printed


def test_a_report_name_that_is_not_html_is_refused_before_anything_is_written(tmp_path,
                                                                              capsys):
    assert _lab(tmp_path, "--R", "1", "--report", str(tmp_path / "r.txt")) == 1
    err = capsys.readouterr().err
    assert err.startswith("xhat: error: --report ") and ".html" in err
    assert not (tmp_path / "lab").exists() and not (tmp_path / "r.txt").exists()


def test_a_record_with_gaps_runs_every_method_that_can_skip_a_measurement(record, capsys):
    """The Kalman filter, full information and MHE take the gaps (equal to the library on the
    same record); the fixed-gain methods say why they did not run, in the table and in
    summary.json, instead of failing the whole lab."""
    tmp_path, data = record
    y = data.y.copy()
    y[[7, 8, 20]] = np.nan
    write_record(tmp_path / "g.csv", Record(u=data.u, y=y, x=data.x[:-1]))
    assert _lab(tmp_path, "--data", str(tmp_path / "g.csv")) == 0
    printed = capsys.readouterr().out
    for name in ("steady", "estimator", "lmi"):
        line = next(s for s in printed.splitlines() if s.startswith(f"{name:<11}"))
        assert "not run: a fixed gain cannot skip" in line
    summary = json.loads((tmp_path / "lab" / "summary.json").read_text())
    assert summary["methods"]["lmi"] == {"skipped": "missing measurements"}
    m = xhat.tank()
    kf = xhat.kalman_filter(m, y, data.u, x0=10.0, P0=0.2)
    rmse = float(np.sqrt(np.mean((kf.predicted_means[:-1] - data.x[:-1]) ** 2)))
    assert summary["methods"]["kalman"]["rmse"] == pytest.approx(rmse, rel=1e-12)
    assert summary["methods"]["batch"]["rmse"] is not None
    assert summary["methods"]["mhe"]["rmse"] is not None
