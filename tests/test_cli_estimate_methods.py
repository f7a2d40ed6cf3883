"""``xhat estimate``: every method equals the library's own call on the same record, every output
format reads back to the same numbers, and bad requests are one line with their exit code."""

import csv
import io
import json
import sys

import numpy as np
import pytest
import scipy.io

import xhat
from xhat.cli import main
from xhat.io import Record, write_record
from xhat.kalman import confidence_bounds
from xhat.modelfile import write_model
from xhat.steady import estimator_from_gain

MODEL = xhat.LinearModel(A=[[0.9, 0.1], [0.0, 0.8]], B=[[0.0], [1.0]],
                         C=[[1.0, 0.0], [0.0, 1.0]], Q=np.diag([0.1, 0.05]), R=np.diag([0.2, 0.1]))
X0, P0 = np.array([1.0, 0.0]), np.eye(2)


@pytest.fixture
def files(tmp_path):
    data = xhat.simulate(MODEL, np.ones((40, 1)), X0, seed=3)
    write_model(tmp_path / "m.json", MODEL, x0=X0, P0=P0)
    write_record(tmp_path / "d.csv", Record(u=data.u, y=data.y, x=data.x[:-1]))
    return tmp_path, data


def _read_csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    table = np.array([[float(c) if c else np.nan for c in r] for r in rows[1:]])
    return rows[0], table


def _estimate(tmp_path, method, out="e.csv", *extra):
    return main(["estimate", "--model", str(tmp_path / "m.json"), "--data",
                 str(tmp_path / "d.csv"), "--method", method, "--out", str(tmp_path / out),
                 *extra])


def _library(method, data):
    """The estimates, covariances, gains and innovations of the library's own call."""
    y, u = data.y, data.u
    if method in ("kalman", "current", "steady"):
        r = (xhat.steady_state_filter(MODEL, y, u, x0=X0) if method == "steady"
             else xhat.kalman_filter(MODEL, y, u, x0=X0, P0=P0))
        if method == "current":
            return r.filtered_means, r.filtered_covariances, r.gains, r.innovations
        return r.predicted_means, r.predicted_covariances, r.gains, r.innovations
    if method in ("estimator", "lmi"):
        if method == "estimator":
            est = xhat.kalman(MODEL)
        else:
            d = xhat.lmi_gain(MODEL)
            est = estimator_from_gain(MODEL, d.L, d.P)
        means = est.simulate(u, y, X0)[:, MODEL.p:]
        e = y - means @ MODEL.C.T
        return means, np.broadcast_to(est.P, (40, 2, 2)), np.broadcast_to(est.L, (40, 2, 2)), e
    if method == "smoother":
        s = xhat.rts_smoother(MODEL, y, u, x0=X0, P0=P0)
        return s.means, s.covariances, None, None
    if method == "batch":
        b = xhat.batch_estimate(MODEL, y, u, x0=X0, P0=P0)
        return b.means, b.covariances, None, None
    r = xhat.MovingHorizonEstimator(MODEL, 10, x0=X0, P0=P0).run(y, u)
    return r.means, None, None, y - r.means[:-1] @ MODEL.C.T


@pytest.mark.parametrize("method", ["kalman", "current", "steady", "estimator", "smoother",
                                    "batch", "mhe", "lmi"])
def test_every_method_equals_the_library_call(files, method, capsys):
    tmp_path, data = files
    means, cov, gains, e = _library(method, data)
    wanted = [name for name, value in (("gains", gains), ("covariances", cov),
                                       ("innovations", e)) if value is not None]
    extra = ["--columns", ",".join(wanted)] if wanted else []
    assert _estimate(tmp_path, method, "e.csv", *extra) == 0
    header, table = _read_csv(tmp_path / "e.csv")
    col = {name: i for i, name in enumerate(header)}
    K = len(means)
    assert len(table) == K
    np.testing.assert_allclose(table[:, [col["xhat1"], col["xhat2"]]], means, rtol=1e-12,
                               atol=1e-12)
    if cov is not None:
        lo, hi = confidence_bounds(means, np.asarray(cov), 0.95)
        np.testing.assert_allclose(table[:, [col["lower1"], col["lower2"]]], lo, atol=1e-12)
        np.testing.assert_allclose(table[:, [col["upper1"], col["upper2"]]], hi, atol=1e-12)
        np.testing.assert_allclose(table[:, col["P1_2"]], np.asarray(cov)[:, 0, 1], atol=1e-12)
    else:
        assert "lower1" not in col and "P1_1" not in col
    if gains is not None:
        np.testing.assert_allclose(table[:40, col["L2_1"]], gains[:, 1, 0], atol=1e-12)
    if e is not None:
        np.testing.assert_allclose(table[:40, col["e2"]], e[:, 1], atol=1e-12)
        assert np.isnan(table[40:, col["e2"]]).all()  # no innovation past the record


def test_formats_read_back_to_the_same_numbers(files, capsys):
    tmp_path, _ = files
    cols = ["--columns", "gains,covariances,innovations"]
    for out in ("e.csv", "e.mat", "e.json", "e.parquet"):
        assert _estimate(tmp_path, "kalman", out, *cols) == 0
    header, table = _read_csv(tmp_path / "e.csv")
    col = {name: i for i, name in enumerate(header)}
    mat = scipy.io.loadmat(tmp_path / "e.mat")
    np.testing.assert_array_equal(mat["xhat"], table[:, [col["xhat1"], col["xhat2"]]])
    np.testing.assert_array_equal(mat["P"][:, 1, 0], table[:, col["P2_1"]])
    np.testing.assert_array_equal(mat["L"][:40, 0, 1], table[:40, col["L1_2"]])
    assert np.isnan(mat["e"][40]).all()
    obj = json.loads((tmp_path / "e.json").read_text())
    assert obj["columns"] == header
    np.testing.assert_array_equal(np.array(obj["upper"]), mat["upper"])
    assert obj["e"][40] == [None, None]
    import pyarrow.parquet as pq

    pt = pq.read_table(tmp_path / "e.parquet")
    assert pt.column_names == header
    np.testing.assert_array_equal(pt.column("xhat2").to_numpy(), table[:, col["xhat2"]])
    assert pt.column("e1").null_count == 1


def test_stdout_is_the_csv_and_the_summary_goes_to_stderr(files, capsys):
    tmp_path, _ = files
    assert _estimate(tmp_path, "smoother", "e.csv") == 0
    capsys.readouterr()
    assert main(["estimate", "--model", str(tmp_path / "m.json"), "--data",
                 str(tmp_path / "d.csv"), "--method", "smoother", "--out", "-"]) == 0
    got = capsys.readouterr()
    assert got.out == (tmp_path / "e.csv").read_text()
    assert "xhat: smoother: 40 samples" in got.err


@pytest.mark.parametrize(("out", "words"), [
    ("e.png", "unknown output format '.png'"),
    ("d.csv", "never overwrites an input"),
    ("m.json", "never overwrites an input"),
])
def test_bad_outputs_are_refused_and_nothing_is_written(files, capsys, out, words):
    tmp_path, _ = files
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert _estimate(tmp_path, "kalman", out) == 1
    err = capsys.readouterr().err
    assert err.startswith("xhat: error: --out") and words in err
    assert len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


@pytest.mark.parametrize(("method", "columns", "words"), [
    ("smoother", "gains", "gains apply only to --method"),
    ("batch", "innovations", "innovations apply only to --method"),
    ("mhe", "covariances", "--method mhe has no covariances"),
    ("kalman", "gains,colour", "expected names from gains, covariances, innovations"),
])
def test_columns_a_method_lacks_are_a_usage_error(files, capsys, method, columns, words):
    tmp_path, _ = files
    assert _estimate(tmp_path, method, "e.csv", "--columns", columns) == 2
    err = capsys.readouterr().err
    assert err.startswith("xhat estimate: error: argument --columns") and words in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "e.csv").exists()


def test_parquet_without_pyarrow_names_it(files, capsys, monkeypatch):
    tmp_path, _ = files
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow now fails
    assert _estimate(tmp_path, "kalman", "e.parquet") == 1
    err = capsys.readouterr().err
    assert "pyarrow" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "e.parquet").exists()


@pytest.mark.parametrize("method", ["kalman", "lmi"])
def test_plots_and_report_of_the_users_record(files, capsys, monkeypatch, method):
    import matplotlib.figure

    import xhat.plot

    seen = {}

    def one_figure(model, y, results, **kwargs):  # the wiring, not matplotlib's speed
        seen.update(results=results, **kwargs)
        fig = matplotlib.figure.Figure(figsize=(1, 1))
        fig.add_subplot().plot(y[:, 0])
        return {"record": fig}

    monkeypatch.setattr(xhat.plot, "record_figures", one_figure)
    tmp_path, data = files
    assert _estimate(tmp_path, method, "e.csv", "--plots", str(tmp_path / "pics"),
                     "--report", str(tmp_path / "r.html")) == 0
    assert (tmp_path / "pics" / "record.png").read_bytes()[:4] == b"\x89PNG"
    assert list(seen["results"]) == [method]
    np.testing.assert_array_equal(seen["truth"], data.x[:-1])
    html = (tmp_path / "r.html").read_text()
    assert html.lstrip().lower().startswith("<!doctype html")
    assert "--report" in html  # the command that made it


class FakeTTY(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_on_a_terminal_only(files, capsys, monkeypatch):
    tmp_path, _ = files
    assert _estimate(tmp_path, "mhe", "e.csv") == 0
    assert "[" not in capsys.readouterr().err  # not a terminal: silent
    tty = FakeTTY()
    monkeypatch.setattr(sys, "stderr", tty)
    assert _estimate(tmp_path, "mhe", "e.csv") == 0
    text = tty.getvalue()
    assert "\rxhat estimate (mhe) [" in text and "2/2" in text
    assert text.endswith("\r")  # erased, so the next line starts clean


def test_pictures_and_report_of_a_fixed_gain_run_are_drawn(files, capsys):
    # Drawn for real: a fixed-gain run reaches xhat.plot as something it reads (it once got a
    # (means, covariances) tuple, which xhat.plot refused as "expected numbers, got tuple").
    tmp_path, _ = files
    assert _estimate(tmp_path, "estimator", "e.csv", "--plots", str(tmp_path / "pics"),
                     "--report", str(tmp_path / "r.html")) == 0, capsys.readouterr().err
    assert (tmp_path / "pics" / "estimates.png").read_bytes()[:4] == b"\x89PNG"
    assert "<svg" in (tmp_path / "r.html").read_text()


def test_progress_bar_counts_the_pictures_and_the_report(files, monkeypatch):
    import matplotlib.figure

    import xhat.plot

    def one_figure(model, y, results, **kwargs):  # the stages, not matplotlib's speed
        fig = matplotlib.figure.Figure(figsize=(1, 1))
        fig.add_subplot().plot(y[:, 0])
        return {"record": fig}

    monkeypatch.setattr(xhat.plot, "record_figures", one_figure)
    tmp_path, _ = files
    for extra, total in ((["--report", str(tmp_path / "r.html")], 3),
                         (["--plots", str(tmp_path / "p"), "--report", str(tmp_path / "r.html")],
                          4)):
        tty = FakeTTY()
        monkeypatch.setattr(sys, "stderr", tty)
        assert _estimate(tmp_path, "kalman", "e.csv", *extra) == 0
        assert f"{total}/{total}" in tty.getvalue(), (extra, tty.getvalue())
