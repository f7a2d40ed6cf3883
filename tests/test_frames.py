"""pandas at the edges: Series and DataFrames as records, results as DataFrames, time stamps on
the sample grid (xhat.frames and the record checks in xhat._validate)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from systems import random_model, record

import xhat

X0, P0 = 10.0, 0.2


def _tank_data(N=8):
    y = 2.0 + 0.1 * np.sin(np.arange(N))
    u = np.ones(N)
    return y, u


# --- records given as pandas objects ----------------------------------------------------------

def test_a_dataframe_and_a_series_are_records_like_arrays():
    model = random_model(np.random.default_rng(1), 2, 2, 1)
    _, y, u = record(model, 20, 2, missing=0.2)
    ref = xhat.kalman_filter(model, y, u, x0=np.zeros(2), P0=np.eye(2))
    frame = pd.DataFrame(y, columns=["a", "b"], index=pd.date_range("2024", periods=20,
                                                                      freq="s"))
    got = xhat.kalman_filter(model, frame, pd.Series(u[:, 0]), x0=np.zeros(2), P0=np.eye(2))
    np.testing.assert_array_equal(got.predicted_means, ref.predicted_means)
    np.testing.assert_array_equal(got.filtered_means, ref.filtered_means)


@pytest.mark.parametrize("column", [
    pd.Series([2.0, None, 2.1, 2.2], dtype=object),
    pd.array([2.0, pd.NA, 2.1, 2.2], dtype="Float64"),
    pd.Series([2.0, np.nan, 2.1, 2.2]),
], ids=["object-None", "Float64-NA", "float-NaN"])
def test_pandas_missing_values_are_missing_samples(column):
    model = xhat.tank()
    y = pd.DataFrame({"h": column})
    ref = xhat.kalman_filter(model, np.array([2.0, np.nan, 2.1, 2.2]), np.ones(4), x0=X0, P0=P0)
    got = xhat.kalman_filter(model, y, np.ones(4), x0=X0, P0=P0)
    np.testing.assert_array_equal(got.predicted_means, ref.predicted_means)


def test_an_object_column_of_numbers_works():
    y = pd.DataFrame({"h": pd.Series([2, 2.5, 3], dtype=object)})
    got = xhat.kalman_filter(xhat.tank(), y, np.ones(3), x0=X0, P0=P0)
    ref = xhat.kalman_filter(xhat.tank(), np.array([2.0, 2.5, 3.0]), np.ones(3), x0=X0, P0=P0)
    np.testing.assert_array_equal(got.filtered_means, ref.filtered_means)


def test_a_missing_input_in_a_frame_is_refused():
    u = pd.Series(pd.array([1.0, pd.NA, 1.0], dtype="Float64"))
    with pytest.raises(xhat.DataError, match=r"u: .*inputs cannot be missing"):
        xhat.kalman_filter(xhat.tank(), np.full(3, 2.0), u, x0=X0, P0=P0)


def test_a_frame_with_time_along_its_columns_says_transpose_it():
    model = random_model(np.random.default_rng(3), 2, 2, 1)
    _, y, u = record(model, 6, 4)
    with pytest.raises(xhat.ShapeError, match=r"y.*\(2, 6\); transpose it \(time runs along"):
        xhat.kalman_filter(model, pd.DataFrame(y).T, u, x0=np.zeros(2), P0=np.eye(2))
    with pytest.raises(xhat.ShapeError, match=r"u.*\(1, 6\); transpose it"):
        xhat.kalman_filter(model, y, pd.DataFrame(u).T, x0=np.zeros(2), P0=np.eye(2))


def test_a_frame_with_dropped_time_stamps_is_refused_and_names_the_gap():
    t = pd.date_range("2024-01-01", periods=10, freq="min").delete([4])
    y = pd.Series(np.full(9, 2.0), index=t)
    with pytest.raises(xhat.DataError, match=r"row 4 is at 2024-01-01 00:05:00 .*on_grid"):
        xhat.kalman_filter(xhat.tank(), y, np.ones(9), x0=X0, P0=P0)
    with pytest.raises(xhat.DataError, match=r"u: the time stamps are not evenly spaced"):
        xhat.kalman_filter(xhat.tank(), np.full(9, 2.0), y, x0=X0, P0=P0)


def test_import_xhat_does_not_import_pandas():
    code = ("import sys, xhat\nxhat.to_pandas, xhat.on_grid\n"
            "import xhat.kalman\nprint('pandas' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout == "False\n", out.stderr


# --- results as DataFrames ---------------------------------------------------------------------

def test_predicted_means_extend_a_datetime_index_by_one_period():
    y, u = _tank_data()
    t = pd.date_range("2024-03-01 12:00", periods=len(y), freq="10s", name="time")
    r = xhat.kalman_filter(xhat.tank(), pd.Series(y, index=t), u, x0=X0, P0=P0)
    df = r.to_pandas(index=t, names=["level"])
    assert list(df.columns) == ["level"]
    assert df.index.name == "time"
    assert df.index[-1] == pd.Timestamp("2024-03-01 12:01:20")
    assert (df.index[:-1] == t).all()
    np.testing.assert_array_equal(df.to_numpy(), r.predicted_means)
    filtered = xhat.to_pandas(r, which="filtered", index=pd.Series(y, index=t))
    # the model names its state
    assert (filtered.index == t).all() and list(filtered.columns) == ["V"]
    np.testing.assert_array_equal(filtered.to_numpy(), r.filtered_means)


def test_an_irregular_datetime_index_without_freq_is_extended_by_its_constant_step():
    t = pd.DatetimeIndex(["2024-01-01 00:00", "2024-01-01 00:02", "2024-01-01 00:04"])
    r = xhat.kalman_filter(xhat.tank(), np.full(3, 2.0), np.ones(3), x0=X0, P0=P0)
    assert xhat.to_pandas(r, index=t).index[-1] == pd.Timestamp("2024-01-01 00:06")


def test_a_range_index_with_a_step_is_extended():
    r = xhat.kalman_filter(xhat.tank(), np.full(4, 2.0), np.ones(4), x0=X0, P0=P0)
    df = xhat.to_pandas(r, index=pd.RangeIndex(100, 140, 10))
    assert df.index.tolist() == [100, 110, 120, 130, 140]
    assert xhat.to_pandas(r).index.tolist() == [0, 1, 2, 3, 4]


def test_a_real_valued_time_index_is_extended_despite_round_off():
    grid = xhat.on_grid(pd.Series(np.ones(30), index=0.1 * np.arange(30)), 0.1)
    r = xhat.kalman_filter(xhat.tank(), grid, np.ones(30), x0=X0, P0=P0)
    assert xhat.to_pandas(r, index=grid).index[-1] == pytest.approx(3.0, rel=1e-14)
    with pytest.raises(xhat.ShapeError, match="cannot extend"):
        xhat.to_pandas(r, index=pd.Index(np.r_[0.1 * np.arange(29), 3.5]))


def test_bounds_are_the_interval_columns():
    model = random_model(np.random.default_rng(5), 2, 1, 1)
    _, y, u = record(model, 10, 6)
    r = xhat.kalman_filter(model, y, u, x0=np.zeros(2), P0=np.eye(2))
    df = r.to_pandas(level=0.9)
    assert list(df.columns) == ["x1", "x2", "x1_lower", "x1_upper", "x2_lower", "x2_upper"]
    lo, hi = r.interval(0.9)
    np.testing.assert_array_equal(df[["x1_lower", "x2_lower"]].to_numpy(), lo)
    np.testing.assert_array_equal(df[["x1_upper", "x2_upper"]].to_numpy(), hi)
    lo, hi = r.interval(0.9, which="filtered")
    f = r.to_pandas(which="filtered", level=0.9)
    np.testing.assert_array_equal(f["x2_upper"].to_numpy(), hi[:, 1])


def test_every_result_kind_converts():
    model = random_model(np.random.default_rng(7), 2, 1, 1)
    _, y, u = record(model, 12, 8)
    kw = {"x0": np.zeros(2), "P0": np.eye(2)}
    t = pd.date_range("2024", periods=12, freq="h")
    s = xhat.rts_smoother(model, y, u, **kw)
    b = xhat.batch_estimate(model, y, u, **kw)
    m = xhat.MovingHorizonEstimator(model, horizon=4, **kw).run(y, u)
    for res, bounded in ((s, True), (b, True), (m, False)):
        df = res.to_pandas(index=t, names=("p", "v"), level=0.95 if bounded else None)
        assert len(df) == 13 and df.index[-1] == t[-1] + pd.Timedelta("1h")
        np.testing.assert_array_equal(df[["p", "v"]].to_numpy(), res.means)
    np.testing.assert_array_equal(s.to_pandas(level=0.95)["x2_upper"],
                                  s.interval(0.95)[1][:, 1])
    assert s.to_pandas(which="smoothed").shape == (13, 2)
    with pytest.raises(xhat.ShapeError, match="level: a MHEResult has no covariances"):
        m.to_pandas(level=0.95)
    with pytest.raises(xhat.ShapeError, match="which: expected one of 'smoothed'"):
        s.to_pandas(which="filtered")


def test_a_batch_of_series_gets_a_multiindex():
    model = xhat.tank()
    y = np.full((3, 5, 1), 2.0)
    r = xhat.kalman_filter(model, y, np.ones((5, 1)), x0=X0, P0=P0)
    df = r.to_pandas(index=pd.RangeIndex(5))
    assert df.index.names == ["series", None]
    assert df.shape == (18, 1)
    np.testing.assert_array_equal(df.loc[2].to_numpy(), r.predicted_means[2])


def test_bad_arguments_to_to_pandas_say_what_was_expected():
    r = xhat.kalman_filter(xhat.tank(), np.full(4, 2.0), np.ones(4), x0=X0, P0=P0)
    with pytest.raises(xhat.ShapeError, match="names: expected 1 str"):
        r.to_pandas(names=["a", "b"])
    with pytest.raises(xhat.ShapeError, match="index: expected 4 or 5 labels"):
        r.to_pandas(index=pd.RangeIndex(3))
    with pytest.raises(xhat.ShapeError, match="cannot extend"):
        r.to_pandas(index=pd.Index(["a", "b", "c", "d"]))
    with pytest.raises(xhat.ShapeError, match="result: expected a KalmanResult"):
        xhat.to_pandas(np.zeros((3, 1)))
    means_only = xhat.kalman_filter(xhat.tank(), np.full(4, 2.0), np.ones(4), x0=X0, P0=P0,
                                    store="means")
    assert means_only.to_pandas().shape == (5, 1)
    with pytest.raises(xhat.ShapeError, match="store='means'"):
        means_only.to_pandas(level=0.9)


# --- time stamps on the grid -------------------------------------------------------------------

def test_a_log_with_seven_dropped_rows_equals_the_record_with_nan_rows():
    model = random_model(np.random.default_rng(11), 2, 2, 0)
    _, y, _ = record(model, 600, 12)
    t = pd.date_range("2024-05-01 08:00", periods=600, freq="250ms", name="t")
    full = pd.DataFrame(y, index=t, columns=["y1", "y2"])
    dropped = [3, 77, 78, 300, 451, 598, 140]
    log = full.drop(index=t[dropped])
    assert len(log) == 593
    gridded = xhat.on_grid(log, "250ms")
    assert gridded.shape == (600, 2) and (gridded.index == t).all()
    assert gridded.iloc[dropped].isna().all().all()
    nan_rows = y.copy()
    nan_rows[dropped] = np.nan
    kw = {"x0": np.zeros(2), "P0": np.eye(2)}
    ref = xhat.kalman_filter(model, nan_rows, **kw)
    got = xhat.kalman_filter(model, gridded, **kw)
    np.testing.assert_array_equal(got.predicted_means, ref.predicted_means)
    np.testing.assert_array_equal(got.filtered_means, ref.filtered_means)
    assert got.log_likelihood == ref.log_likelihood
    assert xhat.to_pandas(got, index=gridded).index[-1] == t[-1] + pd.Timedelta("250ms")


def test_on_grid_takes_seconds_timedeltas_and_numeric_time():
    t = pd.to_datetime(["2024-01-01 00:00:00", "2024-01-01 00:00:02", "2024-01-01 00:00:03"])
    s = pd.Series([1, 2, 3], index=t)
    for period in (1, 1.0, "1s", pd.Timedelta(seconds=1), np.timedelta64(1, "s")):
        out = xhat.on_grid(s, period)
        assert out.tolist()[:1] == [1.0] and np.isnan(out.iloc[1]) and len(out) == 4
    numeric = pd.DataFrame({"y": [1.0, 2.0, 4.0]}, index=[0.0, 0.1, 0.30000000000000004])
    out = xhat.on_grid(numeric, 0.1)
    assert len(out) == 4 and np.isnan(out["y"].iloc[2]) and out["y"].iloc[3] == 4.0
    ints = xhat.on_grid(pd.DataFrame({"y": [1.0, 2.0]}, index=[10, 14]), 2)
    assert ints.index.tolist() == [10, 12, 14]


@pytest.mark.parametrize(("stamps", "message"), [
    (["00:00", "00:01", "00:01", "00:03"], r"00:01:00 \(row 2\) repeats row 1"),
    (["00:00", "00:02", "00:01", "00:03"], r"00:01:00 \(row 2\) comes after the later"),
    (["00:00:00", "00:01:00", "00:02:30", "00:04:00", "00:04:10"],
     r"00:02:30 \(row 2\) is off the grid"),
    (["00:00", "00:01", None], r"NaT \(row 2\) is missing"),
])
def test_bad_time_stamps_are_refused_naming_the_first(stamps, message):
    t = pd.to_datetime([None if s is None else f"2024-01-01 {s}" for s in stamps])
    with pytest.raises(xhat.DataError, match=message):
        xhat.on_grid(pd.Series(np.ones(len(t)), index=t), "1min")


def test_on_grid_refuses_what_is_not_a_time_stamped_frame():
    with pytest.raises(xhat.ShapeError, match="frame: expected a pandas DataFrame"):
        xhat.on_grid(np.ones(3), 1.0)
    with pytest.raises(xhat.ShapeError, match="expected a DatetimeIndex or a numeric"):
        xhat.on_grid(pd.Series([1.0], index=["a"]), 1.0)
    s = pd.Series([1.0, 2.0], index=pd.date_range("2024", periods=2, freq="s"))
    for bad in (0, -1.0, "soon", "-1s", None):
        with pytest.raises(xhat.ShapeError, match="period: expected"):
            xhat.on_grid(s, bad)
    with pytest.raises(xhat.ShapeError, match="period: expected a positive number"):
        xhat.on_grid(pd.Series([1.0], index=[0.0]), "1s")


# --- many series: a MultiIndex (series, time) ---------------------------------------------------

def _panel(y, t, names=("unit", "time")):
    S, N, p = y.shape
    index = pd.MultiIndex.from_product([[f"s{i}" for i in range(S)], t], names=names)
    return pd.DataFrame(y.reshape(S * N, p), index=index, columns=[f"y{j}" for j in range(p)])


def test_a_multiindex_frame_is_a_batch_of_series():
    model = random_model(np.random.default_rng(21), 2, 2, 1)
    rng = np.random.default_rng(22)
    y = rng.standard_normal((3, 15, 2))
    y[1, 4] = np.nan
    u = rng.standard_normal((3, 15, 1))
    t = pd.date_range("2024", periods=15, freq="min")
    kw = {"x0": np.zeros(2), "P0": np.eye(2)}
    ref = xhat.kalman_filter(model, y, u, **kw)
    got = xhat.kalman_filter(model, _panel(y, t), _panel(u, t)["y0"], **kw)
    np.testing.assert_array_equal(got.predicted_means, ref.predicted_means)
    df = got.to_pandas(index=t)
    assert df.shape == (3 * 16, 2) and df.index.names == ["series", None]
    s = xhat.rts_smoother(model, _panel(y, t), u, **kw)
    np.testing.assert_array_equal(s.means, xhat.rts_smoother(model, y, u, **kw).means)


def test_a_multiindex_frame_must_hold_whole_series_of_one_length():
    model = xhat.tank()
    t = pd.RangeIndex(4)
    frame = _panel(np.ones((2, 4, 1)), t)
    with pytest.raises(xhat.ShapeError, match=r"y: the rows of series 's0' are not together"):
        xhat.kalman_filter(model, frame.iloc[[0, 1, 4, 2, 3, 5, 6, 7]], np.ones(4), x0=X0,
                           P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"y: series 's1' has 3 rows but series 's0' has 4"):
        xhat.kalman_filter(model, frame.iloc[:7], np.ones(4), x0=X0, P0=P0)
    stamps = pd.date_range("2024", periods=5, freq="s").delete([2])
    gappy = _panel(np.ones((2, 4, 1)), stamps)
    with pytest.raises(xhat.DataError, match=r"y\['s0'\]: the time stamps are not evenly"):
        xhat.kalman_filter(model, gappy, np.ones(4), x0=X0, P0=P0)


# --- common mistakes say the fix ---------------------------------------------------------------

def test_a_scalar_prior_for_several_states_says_what_to_give():
    model = random_model(np.random.default_rng(31), 2, 1, 1)
    with pytest.raises(xhat.ShapeError, match=r"P0: expected \(2, 2\) but found a scalar.*"
                                              r"give 0\.5 \* np\.eye\(2\)"):
        xhat.kalman_filter(model, np.ones(3), np.ones(3), x0=np.zeros(2), P0=0.5)
    with pytest.raises(xhat.ShapeError, match=r"x0: expected \(2,\) but found \(1,\); a scalar "
                                              r"is a state only for n = 1"):
        xhat.kalman_filter(model, np.ones(3), np.ones(3), x0=0.0, P0=np.eye(2))


def test_hold_keeps_the_inputs_over_missing_time_stamps():
    model = random_model(np.random.default_rng(41), 2, 1, 1)
    _, y, u = record(model, 50, 42)
    t = pd.date_range("2024", periods=50, freq="2s")
    dropped = [5, 6, 7, 20, 49 - 1]
    log = pd.DataFrame({"y": y[:, 0], "u": u[:, 0]}, index=t).drop(t[dropped])
    grid = xhat.on_grid(log, "2s", hold=["u"])
    held = u.copy()
    for k in sorted(dropped):
        held[k] = held[k - 1]
    np.testing.assert_array_equal(grid["u"].to_numpy(), held[:, 0])
    assert grid["y"].iloc[dropped].isna().all()
    nan_rows = y.copy()
    nan_rows[dropped] = np.nan
    kw = {"x0": np.zeros(2), "P0": np.eye(2)}
    got = xhat.kalman_filter(model, grid["y"], grid["u"], **kw)
    ref = xhat.kalman_filter(model, nan_rows, held, **kw)
    np.testing.assert_array_equal(got.filtered_means, ref.filtered_means)
    with pytest.raises(xhat.DataError, match="inputs cannot be missing"):
        xhat.kalman_filter(model, grid["y"], xhat.on_grid(log, "2s")["u"], **kw)
    series = xhat.on_grid(log["u"], 2, hold=True)
    np.testing.assert_array_equal(series.to_numpy(), held[:, 0])
    with pytest.raises(xhat.ShapeError, match=r"hold: no column 'v'; the columns are"):
        xhat.on_grid(log, "2s", hold="v")
    with pytest.raises(xhat.ShapeError, match="hold: a Series has no columns"):
        xhat.on_grid(log["u"], "2s", hold="u")


def test_results_come_back_indexed_like_the_data_and_named_like_the_model():
    t = pd.date_range("2024-03-01", periods=6, freq="min", name="time")
    y = pd.Series([2.0, 2.1, np.nan, 2.2, 2.0, 1.9], index=t)
    model = xhat.tank()
    for r in (xhat.kalman_filter(model, y, np.ones(6), x0=10.0, P0=0.2),
              xhat.rts_smoother(model, y, np.ones(6), x0=10.0, P0=0.2),
              xhat.batch_estimate(model, y, np.ones(6), x0=10.0, P0=0.2)):
        df = r.to_pandas(level=0.9)
        assert list(df.columns) == ["V", "V_lower", "V_upper"]
        assert (df.index[:-1] == t).all() and df.index[-1] == t[-1] + pd.Timedelta("1min")
        assert df.index.name == "time"
    # arrays carry no time: rows are numbered, states named by the model
    r = xhat.kalman_filter(model, y.to_numpy(), np.ones(6), x0=10.0, P0=0.2)
    assert list(r.to_pandas().index) == list(range(7))


def _wide(rng, units=("north", "south", "east"), N=30):
    model = xhat.tank()
    t = pd.date_range("2024-03-01", periods=N, freq="10s", name="time")
    cols = {}
    for i, name in enumerate(units):
        cols[name] = xhat.simulate(model, np.ones(N), 10.0 + i, seed=i).y[:, 0]
    y = pd.DataFrame(cols, index=t)
    y.iloc[4, 1] = np.nan
    return model, y


def test_series_along_columns_equal_each_series_alone():
    model, y = _wide(np.random.default_rng(0))
    r = xhat.kalman_filter(model, y, np.ones(len(y)), x0=10.0, P0=0.2, series="columns")
    assert r.predicted_means.shape == (3, len(y) + 1, 1)
    for i, name in enumerate(y.columns):
        one = xhat.kalman_filter(model, y[name], np.ones(len(y)), x0=10.0, P0=0.2)
        np.testing.assert_array_equal(r.predicted_means[i], one.predicted_means)
    df = r.to_pandas()
    assert df.index.names == ["series", "time"]
    assert list(df.index.get_level_values(0).unique()) == ["north", "south", "east"]
    assert df.loc["south"].index[0] == y.index[0]
    np.testing.assert_array_equal(df.loc["east"].to_numpy(), r.predicted_means[2])
    s = xhat.rts_smoother(model, y, np.ones(len(y)), x0=10.0, P0=0.2, series="columns")
    b = xhat.batch_estimate(model, y, np.ones(len(y)), x0=10.0, P0=0.2, series="columns")
    np.testing.assert_allclose(b.means, s.means, rtol=1e-10)


def test_per_series_inputs_and_outputs_in_two_column_levels():
    rng = np.random.default_rng(1)
    model = xhat.LinearModel(np.diag([0.9, 0.5]), np.eye(2), np.eye(2), Q=np.eye(2),
                             R=np.eye(2))
    N = 12
    t = pd.RangeIndex(N, name="k")
    ys = rng.standard_normal((2, N, 2))
    us = rng.standard_normal((2, N, 2))
    ycols = pd.MultiIndex.from_product([["a", "b"], ["y1", "y2"]])
    ucols = pd.MultiIndex.from_product([["a", "b"], ["u1", "u2"]])
    y = pd.DataFrame(np.hstack([ys[0], ys[1]]), index=t, columns=ycols)
    u = pd.DataFrame(np.hstack([us[0], us[1]]), index=t, columns=ucols)
    r = xhat.kalman_filter(model, y, u, x0=np.zeros(2), P0=np.eye(2), series="columns")
    want = xhat.kalman_filter(model, ys, us, x0=np.zeros(2), P0=np.eye(2))
    np.testing.assert_array_equal(r.filtered_means, want.filtered_means)
    # inputs shared by every series: a plain (N, m) frame
    shared = pd.DataFrame(us[0], index=t, columns=["u1", "u2"])
    r2 = xhat.kalman_filter(model, y, shared, x0=np.zeros(2), P0=np.eye(2), series="columns")
    want2 = xhat.kalman_filter(model, ys, us[0], x0=np.zeros(2), P0=np.eye(2))
    np.testing.assert_array_equal(r2.filtered_means, want2.filtered_means)


def test_the_orientation_is_never_guessed():
    model, y = _wide(np.random.default_rng(2))
    with pytest.raises(xhat.ShapeError, match="series='columns'"):
        xhat.kalman_filter(model, y, np.ones(len(y)), x0=10.0, P0=0.2)
    with pytest.raises(xhat.ShapeError, match="series: 'rows' needs y with a MultiIndex"):
        xhat.kalman_filter(model, y, np.ones(len(y)), x0=10.0, P0=0.2, series="rows")
    with pytest.raises(xhat.ShapeError, match="series: expected one of 'rows', 'columns'"):
        xhat.kalman_filter(model, y, np.ones(len(y)), x0=10.0, P0=0.2, series="cols")
    with pytest.raises(xhat.ShapeError, match="series: 'columns' names an axis of a pandas"):
        xhat.kalman_filter(model, y.to_numpy(), np.ones(len(y)), x0=10.0, P0=0.2,
                           series="columns")
    two = xhat.LinearModel(np.eye(2) * 0.5, None, np.eye(2), Q=np.eye(2), R=np.eye(2))
    with pytest.raises(xhat.ShapeError, match="y: with series='columns' a flat DataFrame"):
        xhat.kalman_filter(two, y, x0=np.zeros(2), P0=np.eye(2), series="columns")
    bad = pd.DataFrame(np.zeros((3, 3)),
                       columns=pd.MultiIndex.from_tuples([("a", "y1"), ("a", "y2"), ("b", "y1")]))
    with pytest.raises(xhat.ShapeError, match="y: series 'b' has 1 columns, expected 2"):
        xhat.kalman_filter(two, bad, x0=np.zeros(2), P0=np.eye(2), series="columns")


def test_a_multiindex_on_the_rows_keeps_its_series_labels():
    model, y = _wide(np.random.default_rng(3))
    long = y.stack(future_stack=True).swaplevel().sort_index(level=0, sort_remaining=False)
    long = long.loc[["north", "south", "east"]]
    r = xhat.kalman_filter(model, long, np.ones(len(y)), x0=10.0, P0=0.2, series="rows")
    wide = xhat.kalman_filter(model, y, np.ones(len(y)), x0=10.0, P0=0.2, series="columns")
    np.testing.assert_array_equal(r.predicted_means, wide.predicted_means)
    df = r.to_pandas()
    assert list(df.index.get_level_values(0).unique()) == ["north", "south", "east"]
    assert df.loc["north"].index[0] == y.index[0]


def test_the_mhe_result_comes_back_labelled_too():
    model, y = _wide(np.random.default_rng(4))
    mhe = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2)
    r = mhe.run(y, np.ones(len(y)), series="columns")
    for i, name in enumerate(y.columns):
        np.testing.assert_array_equal(r.means[i], mhe.run(y[name], np.ones(len(y))).means)
    df = r.to_pandas()
    assert list(df.index.get_level_values(0).unique()) == list(y.columns)
    assert df.loc["north"].index[0] == y.index[0] and list(df.columns) == ["V"]
