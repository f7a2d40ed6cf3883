"""``xhat estimate --time-column``: est.csv carries the grid time of every row, in the notation of
the input's time column, gaps and the prediction row included."""

import csv
import datetime as dt
import json
from decimal import Decimal

import numpy as np
import pandas as pd
import pytest
import scipy.io

import xhat
from xhat.cli import main
from xhat.modelfile import read_model

MODEL = {"A": [[0.9, 0.2], [0.0, 0.7]], "C": [[1.0, 0.0]], "Q": [[0.1, 0.0], [0.0, 0.2]],
         "R": [[0.3]], "x0": [0.0, 0.0], "P0": [[1.0, 0.0], [0.0, 1.0]]}
N = 16
DROPPED = (3, 4, 11)  # two in a row and one alone


def _model(folder, spec=MODEL):
    path = folder / "m.json"
    path.write_text(json.dumps(spec))
    return path


def _measurements():
    return (np.sin(0.4 * np.arange(N)) + 1.5).tolist()


def _log(folder, stamps, drop=DROPPED):
    """A no-input log with a time column ``t``, the rows ``drop`` left out."""
    y = _measurements()
    path = folder / "log.csv"
    path.write_text("t,y1\n" + "".join(f"{stamps[k]},{y[k]!r}\n" for k in range(N)
                                       if k not in drop))
    return path


def _estimate(folder, log, *more, spec=MODEL):
    out = folder / "est.csv"
    args = ["estimate", "--model", _model(folder, spec), "--data", log, "--out", out, *more]
    assert main([str(a) for a in args]) == 0
    return out


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def _library(folder, drop=DROPPED):
    """What the filter gives on the same record with NaN rows for the dropped lines, with the
    model file the command read."""
    y = np.array(_measurements())[:, None]
    y[list(drop)] = np.nan
    model, prior = read_model(folder / "m.json")
    r = xhat.kalman_filter(model, y, x0=prior["x0"], P0=prior["P0"])
    return np.hstack([r.predicted_means, *r.interval(0.95)])


def _check_estimates(folder, rows, drop=DROPPED):
    assert rows[0][1:] == ["k", "xhat1", "xhat2", "lower1", "lower2", "upper1", "upper2"]
    body = rows[1:]
    assert [int(r[1]) for r in body] == list(range(N + 1))
    np.testing.assert_array_equal(np.array([[float(v) for v in r[2:]] for r in body]),
                                  _library(folder, drop))


def test_seconds_keep_their_notation_and_the_gaps_get_grid_times(tmp_path, capsys):
    start, period = Decimal("12.5"), Decimal("0.1")
    grid = [start + k * period for k in range(N + 1)]  # exact in decimal
    log = _log(tmp_path, [str(g) for g in grid])
    out = _estimate(tmp_path, log, "--time-column", "t", "--period", "0.1")
    assert f"{N} samples, n = 2, 3 missing time stamp(s)" in capsys.readouterr().out
    rows = _rows(out)
    assert rows[0][0] == "t"
    # 12.8 and 12.9 (dropped) are 12.8 and 12.9, not 12.5 + 3 * 0.1 = 12.8000...0002
    assert [r[0] for r in rows[1:]] == [repr(float(g)) for g in grid]
    assert rows[4][0] == "12.8" and rows[-1][0] == "14.1"  # the prediction, one period on
    _check_estimates(tmp_path, rows)
    back = pd.read_csv(out)["t"]
    np.testing.assert_array_equal(back.to_numpy(), [float(g) for g in grid])


def test_a_logged_stamp_is_kept_as_read(tmp_path):
    """A stamp within round-off of the grid (a logger that adds 0.1 each time) is the line's
    own: a join with the log on ``t`` finds it."""
    stamps, t = [], 0.0
    for _ in range(N):
        stamps.append(repr(t))
        t += 0.1
    out = _estimate(tmp_path, _log(tmp_path, stamps), "--time-column", "t", "--period", "0.1")
    times = [r[0] for r in _rows(out)[1:]]
    kept = [k for k in range(N) if k not in DROPPED]
    assert [times[k] for k in kept] == [stamps[k] for k in kept]
    assert stamps[10] == "0.9999999999999999" and times[11] == "1.1"


@pytest.mark.parametrize("fraction", ["", ".250"])
def test_iso_date_times_without_an_offset(tmp_path, fraction):
    period = 0.25 if fraction else 2.0
    step = dt.timedelta(seconds=period)
    first = dt.datetime(2024, 12, 31, 23, 59, 56)  # the grid crosses midnight and the year
    grid = [first + k * step for k in range(N + 1)]
    spec = "milliseconds" if fraction else "seconds"
    text = [g.isoformat(timespec=spec) for g in grid]
    out = _estimate(tmp_path, _log(tmp_path, text), "--time-column", "t", "--period",
                    str(period))
    rows = _rows(out)
    assert [r[0] for r in rows[1:]] == text
    _check_estimates(tmp_path, rows)
    back = pd.read_csv(out, parse_dates=["t"])["t"]
    assert back.dt.tz is None
    np.testing.assert_array_equal(back.to_numpy(), np.array(grid, dtype="datetime64[ns]"))


@pytest.mark.parametrize(("zone", "offset"), [("+02:00", 120), ("Z", 0), ("-05:30", -330)])
def test_iso_date_times_keep_their_utc_offset(tmp_path, zone, offset):
    tz = dt.timezone(dt.timedelta(minutes=offset))
    first = dt.datetime(2024, 5, 1, 8, 0, 0, 500000, tzinfo=tz)
    grid = [first + k * dt.timedelta(seconds=0.5) for k in range(N + 1)]
    text = [g.isoformat(timespec="milliseconds").replace("+00:00", zone) for g in grid]
    assert text[0].endswith(f".500{zone}")
    # the period is the model file's sample time (of a continuous-time model)
    out = _estimate(tmp_path, _log(tmp_path, text), "--time-column", "t",
                    spec=dict(MODEL, A=[[-0.1, 0.2], [0.0, -0.3]], T=0.5))
    rows = _rows(out)
    assert [r[0] for r in rows[1:]] == text
    _check_estimates(tmp_path, rows)
    back = pd.read_csv(out)["t"]
    parsed = pd.to_datetime(back)
    assert parsed.dt.tz.utcoffset(None) == dt.timedelta(minutes=offset)
    assert list(parsed) == [pd.Timestamp(g) for g in grid]


def test_a_gap_takes_the_offset_of_the_line_before_it(tmp_path):
    """Across a change of offset (summer time) a missing stamp is written in the offset of the
    line before it: the same instant as the grid's."""
    text = ["2024-03-31T01:59:58+01:00", "2024-03-31T01:59:59+01:00",
            "2024-03-31T03:00:00+02:00", "2024-03-31T03:00:01+02:00"]
    log = tmp_path / "log.csv"
    log.write_text("t,y1\n" + "".join(f"{s},1.5\n" for k, s in enumerate(text) if k != 2))
    out = _estimate(tmp_path, log, "--time-column", "t", "--period", "1")
    times = [r[0] for r in _rows(out)[1:]]
    assert times == [*text[:2], "2024-03-31T02:00:00+01:00", text[3],
                     "2024-03-31T03:00:02+02:00"]
    instants = pd.to_datetime(pd.read_csv(out)["t"], utc=True)
    assert list(instants) == list(pd.date_range("2024-03-31T00:59:58Z", periods=5, freq="s"))


def test_without_a_time_column_the_output_is_as_before(tmp_path):
    y = ["nan" if k in DROPPED else repr(v) for k, v in enumerate(_measurements())]
    log = tmp_path / "full.csv"
    log.write_text("y1\n" + "".join(f"{v}\n" for v in y))
    rows = _rows(_estimate(tmp_path, log))
    assert rows[0] == ["k", "xhat1", "xhat2", "lower1", "lower2", "upper1", "upper2"]
    expected = [[str(k), *(repr(float(v)) for v in row)]
                for k, row in enumerate(_library(tmp_path))]
    assert rows[1:] == expected


def test_a_time_column_named_like_an_output_column_is_refused(tmp_path, capsys):
    log = tmp_path / "log.csv"
    log.write_text("xhat1,y1\n0,1.5\n1,1.6\n")
    args = ["estimate", "--model", str(_model(tmp_path)), "--data", str(log), "--out",
            str(tmp_path / "est.csv"), "--time-column", "xhat1", "--period", "1"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("xhat: error: --time-column xhat1: the output has a column 'xhat1'")
    assert not (tmp_path / "est.csv").exists()
    # lower1 is free when the method writes no bounds
    log.write_text("lower1,y1\n0,1.5\n1,1.6\n")
    assert main([*args[:-4], "--time-column", "lower1", "--period", "1", "--method",
                 "mhe"]) == 0
    assert [r[0] for r in _rows(tmp_path / "est.csv")] == ["lower1", "0.0", "1.0", "2.0"]


@pytest.mark.parametrize("name, extra", [("xhat", []), ("upper", []),
                                         ("e", ["--columns", "innovations"])])
def test_a_time_column_named_like_an_array_of_the_output_is_refused(tmp_path, capsys, name,
                                                                     extra):
    # In est.mat the stamps replaced the estimates of that name; in est.json the reverse.
    log = tmp_path / "log.csv"
    log.write_text(f"{name},y1\n0,1.5\n1,1.6\n")
    assert main(["estimate", "--model", str(_model(tmp_path)), "--data", str(log), "--out",
                 str(tmp_path / "est.mat"), "--time-column", name, "--period", "1",
                 *extra]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"xhat: error: --time-column {name}: the output has an array")
    assert not (tmp_path / "est.mat").exists()


def test_a_time_column_of_a_matlab_record_is_an_error_not_ignored(tmp_path, capsys):
    data = tmp_path / "d.mat"
    scipy.io.savemat(data, {"y": np.ones((4, 1))})
    args = ["estimate", "--model", str(_model(tmp_path)), "--data", str(data), "--out",
            str(tmp_path / "est.csv"), "--time-column", "t", "--period", "1"]
    assert main(args) == 1
    assert "a time column applies to a CSV record, not a MATLAB file" in capsys.readouterr().err
    assert not (tmp_path / "est.csv").exists()


def test_a_prediction_past_the_year_9999_writes_nothing(tmp_path, capsys):
    log = tmp_path / "log.csv"
    log.write_text("t,y1\n9999-12-31T23:59:58,1.5\n9999-12-31T23:59:59,1.6\n")
    out = tmp_path / "est.csv"
    args = ["estimate", "--model", str(_model(tmp_path)), "--data", str(log), "--out",
            str(out), "--time-column", "t", "--period", "1"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "one period after the last stamp '9999-12-31T23:59:59'" in err
    assert "past the year 9999" in err and len(err.splitlines()) == 1
    assert not out.exists()
