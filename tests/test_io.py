import json
import os
import stat
import struct

import numpy as np
import pytest
import scipy.io

import xhat
from xhat.io import (
    Record,
    atomic_write,
    read_inputs,
    read_record,
    write_estimates,
    write_record,
)
from xhat.modelfile import read_model, write_model


def test_csv_round_trip_keeps_missing_values(tmp_path):
    rec = Record(u=np.ones((3, 1)), y=np.array([[1.5, np.nan], [2.0, 1.0], [np.nan, 3.0]]),
                 x=np.arange(3.0).reshape(3, 1))
    path = write_record(tmp_path / "d.csv", rec)
    back = read_record(path)
    np.testing.assert_array_equal(back.u, rec.u)
    np.testing.assert_array_equal(back.x, rec.x)
    np.testing.assert_array_equal(back.y, rec.y)
    assert not list(tmp_path.glob(".*tmp"))


def test_reads_the_labs_matlab_file(tmp_path, lab_reference):
    data = np.array(lab_reference["data_first_rows_u_x_y"])
    scipy.io.savemat(tmp_path / "lab.mat", {"data": data})
    rec = read_record(tmp_path / "lab.mat")
    np.testing.assert_array_equal(rec.u[:, 0], data[:, 0])
    np.testing.assert_array_equal(rec.x[:, 0], data[:, 1])
    np.testing.assert_array_equal(rec.y[:, 0], data[:, 2])


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("", "empty"),
        ("u1,y1\n", "no data rows"),
        ("u1,z1\n1,2\n", "column 2"),
        ("u1,y1\n1,2\n1\n", "line 3"),
        ("u1,y1\n1,abc\n", "line 2, column 'y1'"),
        ("u1,y1\n,2\n", "line 2, column 'u1'"),
        ("u1,y1\n1,inf\n", "infinite"),
    ],
)
def test_malformed_csv_names_the_place(tmp_path, text, where):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(xhat.DataError, match=where):
        read_record(path)
    assert path.read_text() == text


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(xhat.DataError, match="no such"):
        read_record(tmp_path / "none.csv")
    (tmp_path / "bad.mat").write_bytes(b"\x00\x01garbage")
    with pytest.raises(xhat.DataError, match="MATLAB"):
        read_record(tmp_path / "bad.mat")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(xhat.DataError, match=r"bin\.csv"):
        read_record(tmp_path / "bin.csv")


# ------------------------------------------------------------------------ CSV, hardened
@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("  \n\n", "empty"),
        ("u1,y1\n\n\n", r"no data rows after the header \(line 1\)"),
        ("u1,y1\n1,2\n1,2,3\n", r"line 3: expected 2 values \(u1,y1\), found 3$"),
        ("u1,y1\n1,2\n1\n", r"line 3: expected 2 values \(u1,y1\), found 1 \(is the line cut"),
        ("u1,y1\n1,2\n\n\n1,x\n", r"line 5, column 'y1': not a number: 'x'"),
        ("u1,y1\nnan,2\n", r"line 2, column 'u1': missing input value 'nan'"),
        ("u1,y1\n1,2\ninf,2\n", r"line 3, column 'u1': infinite input value 'inf'"),
        ("u1,x1,y1\n1,,2\n", r"line 2, column 'x1': missing true state value"),
        ("u1,y1\n1,-inf\n", r"line 2, column 'y1': infinite value '-inf'"),
        ("u1,y1\n1,1e999\n", r"line 2, column 'y1': infinite value '1e999'"),
        ("u1,y1\n1,1+2j\n", r"line 2, column 'y1': not a number: '1\+2j'"),
        ("u1,y1,y1\n1,2,3\n", r"line 1: duplicate column 'y1' \(columns 2 and 3\)"),
        ("u1,y1,Y1\n1,2,3\n", r"line 1: duplicate column 'Y1' \(columns 2 and 3\)"),
        ("u2,u1,y1\n1,1,1\n", r"line 1, column 'u2': expected u1 here"),
        ("u1,u3,y1\n1,1,1\n", r"line 1, column 'u3': expected u2 here"),
        ("y1,y01\n1,1\n", r"line 1, column 2: unknown column name 'y01'"),
        ("u1,x1\n1,2\n", r"line 1: no measurement column"),
        ("u1,,y1\n1,2,3\n", r"line 1, column 2: empty column name"),
        ("\n\nu1,time\n1,2\n", r"line 3, column 2: unknown column name 'time'"),
        ("u1,y1\n1,2\nu1,y1\n1,2\n", r"line 3, column 'u1': not a number: 'u1'"),
        ('u1,y1\n1,"2\n', r"line \d+: unreadable CSV"),
        ("u1,y1\n1," + "9" * 200_000 + "\n", r"line 2: unreadable CSV \(field larger"),
        ("y" + "1" * 9 + "\n1\n", r"unknown column name 'y111111111'"),
    ],
)
def test_every_csv_problem_names_file_line_and_column(tmp_path, text, where):
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(xhat.DataError, match=where) as info:
        read_record(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert path.read_text(encoding="utf-8") == text


@pytest.mark.parametrize(
    ("raw", "where"),
    [
        (b"u1,y1\n1,2\xe9\n", r"line 2: not UTF-8 text \(byte 0xe9\)"),
        ("u1,y1\n1,2\n".encode("utf-16"), "UTF-16"),
        (b"u1,y1\n1\x00,2\n", "line 2: a NUL byte"),
        (bytes(range(256)) * 4, "NUL byte"),
    ],
)
def test_binary_and_wrongly_encoded_csv(tmp_path, raw, where):
    path = tmp_path / "bad.csv"
    path.write_bytes(raw)
    with pytest.raises(xhat.DataError, match=where):
        read_record(path)


def test_csv_tolerates_bom_crlf_case_quotes_and_group_order(tmp_path):
    path = tmp_path / "d.csv"
    path.write_bytes(b'\xef\xbb\xbfY1,U1\r\n"2.5",1\r\n\r\n,1\r\n')
    rec = read_record(path)
    np.testing.assert_array_equal(rec.u, [[1.0], [1.0]])
    np.testing.assert_array_equal(rec.y, [[2.5], [np.nan]])
    assert rec.x is None and rec.lines.tolist() == [2, 4]
    assert rec.locate(1) == "line 4"


def test_single_column_record_keeps_its_missing_rows(tmp_path):
    rec = Record(u=np.zeros((3, 0)), y=np.array([[1.0], [np.nan], [3.0]]))
    back = read_record(write_record(tmp_path / "y.csv", rec))
    np.testing.assert_array_equal(back.y, rec.y)
    assert back.u.shape == (3, 0)


def test_directory_and_missing_file(tmp_path):
    with pytest.raises(xhat.DataError, match="is a directory"):
        read_record(tmp_path)
    with pytest.raises(xhat.DataError, match=r"none\.mat: no such data file"):
        read_record(tmp_path / "none.mat")


# --------------------------------------------------------------------------- MATLAB files
def _mat(path, variables, **options):
    scipy.io.savemat(path, variables, **options)
    return path


@pytest.mark.parametrize("options", [{}, {"do_compression": True}, {"format": "4"}])
def test_mat_variables_in_every_format(tmp_path, options):
    u, x, y = np.ones((5, 1)), np.arange(5.0)[:, None], np.linspace(0, 1, 10).reshape(5, 2)
    path = _mat(tmp_path / "d.mat", {"u": u, "x": x, "y": y}, **options)
    rec = read_record(path)
    np.testing.assert_array_equal(rec.u, u)
    np.testing.assert_array_equal(rec.x, x)
    np.testing.assert_array_equal(rec.y, y)
    assert rec.lines is None and rec.locate(2) == "row 3"


def test_mat_small_integer_storage_and_row_vectors(tmp_path):
    # MATLAB stores integer-valued doubles in small types; a row vector is read as a series
    path = _mat(tmp_path / "d.mat", {"u": np.ones((1, 4), dtype=np.uint8),
                                     "y": np.array([[1.0, 2.0, 3.0, np.nan]])})
    rec = read_record(path)
    assert rec.u.dtype == np.float64 and rec.u.shape == (4, 1)
    np.testing.assert_array_equal(rec.y[:, 0], [1.0, 2.0, 3.0, np.nan])
    single = read_record(_mat(tmp_path / "one.mat", {"y": np.array([[1.0, 2.0]])}), p=2)
    assert single.y.shape == (1, 2)


def _big_endian_mat(name: bytes, arr: np.ndarray, *, small_name: bool) -> bytes:
    header = b"MATLAB 5.0 MAT-file, hand-made big-endian".ljust(116) + bytes(8) + b"\x01\x00MI"

    def element(kind: int, payload: bytes) -> bytes:
        return struct.pack(">II", kind, len(payload)) + payload + bytes(-len(payload) % 8)

    flags = element(6, struct.pack(">II", 6, 0))
    dims = element(5, struct.pack(">ii", *arr.shape))
    if small_name:
        label = struct.pack(">I", (len(name) << 16) | 1) + name.ljust(4, b"\0")
    else:
        label = element(1, name)
    body = flags + dims + label + element(9, arr.astype(">f8").tobytes(order="F"))
    return header + struct.pack(">II", 14, len(body)) + body


@pytest.mark.parametrize("small_name", [True, False])
def test_mat_big_endian_written_by_hand(tmp_path, small_name):
    data = np.array([[1.0, 10.0, 1.5], [1.0, 10.8, 1.9]])
    path = tmp_path / "be.mat"
    path.write_bytes(_big_endian_mat(b"data", data, small_name=small_name))
    rec = read_record(path)
    np.testing.assert_array_equal(np.hstack([rec.u, rec.x, rec.y]), data)


def test_corrupt_type_code_is_an_error_not_a_crash(tmp_path):
    # scipy.io.loadmat dereferences an unchecked table entry here and kills the interpreter
    path = _mat(tmp_path / "d.mat", {"data": np.ones((3, 3))})
    raw = bytearray(path.read_bytes())
    real_tag = raw.index(struct.pack("<II", 9, 72))
    raw[real_tag] = 0xB1
    path.write_bytes(bytes(raw))
    with pytest.raises(xhat.DataError, match="unknown data type code 177"):
        read_record(path)


@pytest.mark.parametrize(
    ("variables", "where"),
    [
        ({"data": np.array([[1 + 2j, 1.0, 1.0]])}, "variable 'data' is a complex array"),
        ({"y": np.ones((2, 1), dtype=complex)}, "variable 'y' is a complex array"),
        ({"data": np.array([1, "a"], dtype=object)}, "variable 'data' is a cell array"),
        ({"data": "text"}, "variable 'data' is a character array"),
        ({"data": np.ones((2, 3, 3))}, "variable 'data' is a 3-D array"),
        ({"measurements": np.ones((3, 1))}, r"expected a variable 'data'.*found 'measurements'"),
        ({"data": np.ones((3, 4))}, r"'data' has 4 columns; expected \[u x y\] \(3\)"),
        ({"data": np.zeros((0, 3))}, "'data' is empty"),
        ({"y": np.ones((4, 1)), "u": np.ones((3, 1))}, "'u' has 3 rows but 'y' has 4"),
        ({"data": np.array([[1.0, 1, 1], [np.nan, 1, 1]])},
         r"variable 'data', row 2, column 1 \(u1\): missing input value nan"),
        ({"data": np.array([[1.0, 1, 1], [1, 1, 1], [1, 1, -np.inf]])},
         r"variable 'data', row 3, column 3 \(y1\): infinite measurement value -inf"),
        ({"y": np.ones((2, 1)), "x": np.array([[1.0], [np.inf]])},
         r"variable 'x', row 2, column 1 \(x1\): infinite true state"),
    ],
)
def test_mat_problems_name_the_variable_row_and_column(tmp_path, variables, where):
    path = _mat(tmp_path / "d.mat", variables)
    before = path.read_bytes()
    with pytest.raises(xhat.DataError, match=where) as info:
        read_record(path)
    assert str(info.value).startswith(f"{path}: ")
    assert path.read_bytes() == before


@pytest.mark.parametrize("cut", [0, 3, 100, 127, 128, 150, -9, -1])
def test_truncated_mat_files(tmp_path, cut):
    raw = _mat(tmp_path / "full.mat", {"data": np.ones((4, 3))}).read_bytes()
    path = tmp_path / "cut.mat"
    path.write_bytes(raw[:cut])
    with pytest.raises(xhat.DataError, match=r"cut\.mat: "):
        read_record(path)


def test_hdf5_mat_file_is_refused_with_advice(tmp_path):
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 .".ljust(116)
    path = tmp_path / "v73.mat"
    path.write_bytes(header + bytes(8) + b"\x00\x02IM" + b"\x89HDF\r\n\x1a\n" + bytes(400))
    with pytest.raises(xhat.DataError, match=r"v7\.3 \(HDF5\).*-v7"):
        read_record(path)


def test_write_record_as_mat_reads_back(tmp_path):
    rec = Record(u=np.ones((4, 2)), y=np.array([[1.0], [np.nan], [2.0], [3.0]]),
                 x=np.arange(4.0)[:, None])
    back = read_record(write_record(tmp_path / "r.mat", rec))
    for a, b in ((back.u, rec.u), (back.y, rec.y), (back.x, rec.x)):
        np.testing.assert_array_equal(a, b)


def test_read_inputs(tmp_path):
    (tmp_path / "u.csv").write_text("u1,u2,y1\n1,2,3\n4,5,\n")
    np.testing.assert_array_equal(read_inputs(tmp_path / "u.csv", m=2), [[1, 2], [4, 5]])
    with pytest.raises(xhat.DataError, match=r"u\.csv: line 1: 2 input column\(s\), expected m"):
        read_inputs(tmp_path / "u.csv", m=1)
    (tmp_path / "y.csv").write_text("y1\n1\n")
    with pytest.raises(xhat.DataError, match="line 1: no input column"):
        read_inputs(tmp_path / "y.csv")
    _mat(tmp_path / "u.mat", {"u": np.ones((1, 3))})
    assert read_inputs(tmp_path / "u.mat", m=1).shape == (3, 1)
    _mat(tmp_path / "bad.mat", {"u": np.array([[1.0], [np.nan]])})
    with pytest.raises(xhat.DataError, match=r"variable 'u', row 2, column 1"):
        read_inputs(tmp_path / "bad.mat")


# ---------------------------------------------------------------------------- writing
def test_atomic_write_failure_leaves_the_target_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    target.chmod(0o640)

    def fail(fh):
        fh.write("half")
        raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        atomic_write(target, fail)
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["out.txt"]
    atomic_write(target, lambda fh: fh.write("new"))
    assert target.read_text() == "new" and stat.S_IMODE(target.stat().st_mode) == 0o640


def test_atomic_write_new_file_gets_umask_permissions(tmp_path):
    umask = os.umask(0o027)
    try:
        path = atomic_write(tmp_path / "sub" / "new.txt", lambda fh: fh.write("x"))
    finally:
        os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640


def test_write_estimates_columns(tmp_path):
    means = np.arange(6.0).reshape(3, 2)
    path = write_estimates(tmp_path / "e.csv", means)
    assert path.read_text().splitlines()[0] == "k,xhat1,xhat2"
    path = write_estimates(tmp_path / "e.csv", means, means - 1, means + 1)
    lines = path.read_text().splitlines()
    assert lines[0] == "k,xhat1,xhat2,lower1,lower2,upper1,upper2"
    assert lines[3] == "2,4.0,5.0,3.0,4.0,5.0,6.0"
    with pytest.raises(xhat.ShapeError, match="both or neither"):
        write_estimates(tmp_path / "f.csv", means, means)
    assert not (tmp_path / "f.csv").exists()



def test_write_estimates_with_a_time_column(tmp_path):
    means = np.arange(6.0).reshape(3, 2)
    path = write_estimates(tmp_path / "e.csv", means, means - 1, means + 1,
                           times=["2024-05-01T08:00:00Z", "2024-05-01T08:00:01Z", "x, y"],
                           time_column="when")
    lines = path.read_text().splitlines()
    assert lines[0] == "when,k,xhat1,xhat2,lower1,lower2,upper1,upper2"
    assert lines[1] == "2024-05-01T08:00:00Z,0,0.0,1.0,-1.0,0.0,1.0,2.0"
    assert lines[3].startswith('"x, y",2,4.0,')  # quoted as CSV needs
    with pytest.raises(xhat.ShapeError, match="times: expected 3 time stamps, one per row of "
                                              "means, got 2"):
        write_estimates(tmp_path / "f.csv", means, times=["0", "1"])
    with pytest.raises(xhat.ShapeError, match="times: expected a sequence"):
        write_estimates(tmp_path / "f.csv", means, times="012")
    with pytest.raises(xhat.DataError, match="time_column: expected the name of a column other "
                                             "than k, xhat1, xhat2, got 'xhat2'"):
        write_estimates(tmp_path / "f.csv", means, times=["0", "1", "2"], time_column="xhat2")
    assert not (tmp_path / "f.csv").exists()


def _grid_times(tmp_path, stamps, period, drop=()):
    path = tmp_path / "t.csv"
    path.write_text("t,y1\n" + "".join(f'"{s}",1\n' for k, s in enumerate(stamps)
                                       if k not in drop))
    return read_record(path, time="t", period=period).times


@pytest.mark.parametrize(("stamps", "period", "expected"), [
    # integers become floats' shortest text; 0.1 * 3 is not the grid time 0.3
    (["0", "1", None, "3"], 1, ["0.0", "1.0", "2.0", "3.0", "4.0"]),
    (["0.0", None, None, "0.3"], 0.1, ["0.0", "0.1", "0.2", "0.3", "0.4"]),
    (["1714550400.1", None, "1714550400.3"], 0.1,
     ["1714550400.1", "1714550400.2", "1714550400.3", "1714550400.4"]),
    # basic form, and an offset without a colon
    (["20240501T080000+0200", None, "20240501T080002+0200"], 1,
     ["20240501T080000+0200", "20240501T080001+0200", "20240501T080002+0200",
      "20240501T080003+0200"]),
    # minutes only: seconds where the grid time has them; a space between date and time
    (["2024-05-01 08:00+02", None, "2024-05-01 08:01+02"], 30,
     ["2024-05-01 08:00+02", "2024-05-01 08:00:30+02", "2024-05-01 08:01+02",
      "2024-05-01 08:01:30+02"]),
    # dates alone while the time is midnight, then hours
    (["2024-05-01", None, "2024-05-02"], 43200,
     ["2024-05-01", "2024-05-01T12", "2024-05-02", "2024-05-02T12"]),
    # a decimal comma; as many digits as the stamp before
    (["2024-05-01T23:59:59,5Z", None, "2024-05-02T00:00:00,5Z"], 0.5,
     ["2024-05-01T23:59:59,5Z", "2024-05-02T00:00:00,0Z", "2024-05-02T00:00:00,5Z",
      "2024-05-02T00:00:01,0Z"]),
    # more digits than microseconds are kept, and added to exactly
    (["2024-05-01T08:00:00.123456789", None, "2024-05-01T08:00:02.123456789"], 1,
     ["2024-05-01T08:00:00.123456789", "2024-05-01T08:00:01.123456789",
      "2024-05-01T08:00:02.123456789", "2024-05-01T08:00:03.123456789"]),
    # a week date: new stamps in the extended calendar form
    (["2024-W18-3T08:00+01:00", None, "2024-W18-3T10:00+01:00"], 3600,
     ["2024-W18-3T08:00+01:00", "2024-05-01T09:00:00+01:00", "2024-W18-3T10:00+01:00",
      "2024-05-01T11:00:00+01:00"]),
])
def test_grid_times_keep_the_notation_of_the_time_column(tmp_path, stamps, period, expected):
    drop = [k for k, s in enumerate(stamps) if s is None]
    times = _grid_times(tmp_path, [s or "" for s in stamps], period, drop)
    assert times == tuple(expected)
    import datetime as dt

    try:
        first = dt.datetime.fromisoformat(expected[0])
    except ValueError:  # seconds
        return
    # every date-time reads back as the grid time (to the microsecond Python keeps)
    for k, text in enumerate(times):
        assert dt.datetime.fromisoformat(text) - first == dt.timedelta(seconds=k * period)


def test_grid_times_of_a_record_without_gaps_and_of_one_without_a_time_column(tmp_path):
    assert _grid_times(tmp_path, ["0.5", "0.75"], 0.25) == ("0.5", "0.75", "1.0")
    path = tmp_path / "d.csv"
    path.write_text("y1\n1\n2\n")
    assert read_record(path).times is None


# --------------------------------------------------------------------------- model files
def _two_state(**changes):
    spec = {"A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]],
            "Q": [[0.1, 0.0], [0.0, 0.1]], "R": [[0.2]], "x0": [1.0, 0.0],
            "P0": [[1.0, 0.0], [0.0, 1.0]]}
    spec.update(changes)
    return {k: v for k, v in spec.items() if v is not None}


def _model_file(tmp_path, spec, name="m.json"):
    path = tmp_path / name
    path.write_text(spec if isinstance(spec, str) else json.dumps(spec, indent=1))
    return path


def test_model_round_trip_is_exact(tmp_path):
    model = xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], [[0.0], [1.0]], [[1.0, 0.0]],
                             [[0.5]], Q=[[0.1, 0.02], [0.02, 0.1]], R=[[0.2]],
                             S=[[0.01], [0.0]])
    path = write_model(tmp_path / "m.json", model, x0=[1.0, 2.0], P0=np.eye(2) / 3)
    back, prior = read_model(path)
    for key in "ABCDQRS":
        np.testing.assert_array_equal(getattr(back, key), getattr(model, key))
    np.testing.assert_array_equal(prior["x0"], [1.0, 2.0])
    np.testing.assert_array_equal(prior["P0"], np.eye(2) / 3)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_model_without_inputs_or_prior(tmp_path):
    model, prior = read_model(_model_file(tmp_path, {"A": 0.5, "C": 1, "Q": 1, "R": 1}))
    assert (model.n, model.m, model.p) == (1, 0, 1) and prior == {}
    back, _ = read_model(write_model(tmp_path / "w.json", model))
    assert back.m == 0


def test_continuous_model_is_discretized(tmp_path):
    path = _model_file(tmp_path, {"A": -0.1, "B": 2, "C": 0.1, "Q": 0.1, "R": 0.1, "T": 1})
    model, _ = read_model(path)
    ref = xhat.LinearModel.from_continuous(-0.1, 2.0, 0.1, T=1.0, Q=0.1, R=0.1)
    np.testing.assert_array_equal(model.A, ref.A)
    np.testing.assert_array_equal(model.B, ref.B)


@pytest.mark.parametrize(
    ("spec", "error", "where"),
    [
        ("", xhat.DataError, "the model file is empty"),
        ('{\n  "A": [[0.9]],\n  "C": [[1]]\n  "Q": 1}', xhat.DataError,
         r"line 4, column 3: invalid JSON: Expecting ',' delimiter"),
        ("[1, 2]", xhat.DataError, "expected a JSON object"),
        ('{"A": 1, "C": 1, "Q": 1, "R": 1, "Q": 2}', xhat.DataError,
         r"line 1: duplicate key 'Q'"),
        ('{"A": ' + "1" * 5000 + "}", xhat.DataError, "invalid JSON"),
        ('{"A": ' + "[" * 100_000 + "}", xhat.DataError, "nested too deeply"),
        (_two_state(q=1), xhat.DataError, r"line \d+: unknown key 'q'; expected A, B, C"),
        (_two_state(R=None), xhat.DataError, "missing key 'R'"),
        (_two_state(A=None), xhat.DataError, "missing key 'A'"),
        (_two_state(A=[[0.9, "x"], [0, 1]]), xhat.DataError,
         r"A: expected numbers, got a string '\"x\"' in row 0, column 1"),
        (_two_state(A="1+2j"), xhat.DataError, r"A: expected a number or a matrix.*string"),
        (_two_state(A=[[0.9, 0.1], [0.0]]), xhat.DataError, "rows of different lengths"),
        (_two_state(A=[[[0.9]]]), xhat.ShapeError, r"m.json: Incompatible dimensions of B"),
        (_two_state(A=[[True, 0], [0, 1]]), xhat.DataError, "got a boolean"),
        (_two_state(T=-1), xhat.DataError, "T: expected a positive sample time"),
        (_two_state(T=[1]), xhat.DataError, "T: expected a positive sample time"),
        (_two_state(A=[[float("nan"), 0], [0, 1]]), xhat.DataError, "A: expected finite"),
        (_two_state(A=[[10**400, 0], [0, 1]]), xhat.DataError, "A: expected finite"),
        (_two_state(A=[[1.0, 0.0]]), xhat.ShapeError, "A: expected a square matrix"),
        (_two_state(B=[[1.0]]), xhat.ShapeError, r"dimensions of B: expected \(2, any\)"),
        (_two_state(Q=[[0.1, 0.05], [0.0, 0.1]]), xhat.ShapeError, "Q: expected a symmetric"),
        (_two_state(Q=[[0.1, 0.0], [0.0, -0.1]]), xhat.ShapeError,
         "Q: expected a positive semi-definite"),
        (_two_state(R=[[0.0]]), xhat.ShapeError, "R: expected a positive definite"),
        (_two_state(P0=[[1.0, 0.5], [0.0, 1.0]]), xhat.ShapeError, "P0: expected a symmetric"),
        (_two_state(P0=[[1.0, 2.0], [2.0, 1.0]]), xhat.ShapeError,
         "P0: expected a positive semi-definite"),
        (_two_state(P0=[[1.0]]), xhat.ShapeError, r"dimensions of P0: expected \(2, 2\)"),
        (_two_state(x0=[1.0, 2.0, 3.0]), xhat.ShapeError, r"dimensions of x0: expected \(2,\)"),
        (_two_state(A=[[1e308, 0], [0, 1]], T=1e300), xhat.DataError,
         "numbers overflow floating point"),
        (_two_state(Q=[[1e308, 1e308], [1e308, 1e308]]), xhat.ShapeError,
         "Q: entries up to 1e.308 are too large"),
    ],
)
def test_model_file_problems(tmp_path, spec, error, where):
    path = _model_file(tmp_path, spec)
    before = path.read_bytes()
    with pytest.raises(error, match=where) as info:
        read_model(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert path.read_bytes() == before


def test_model_key_errors_give_the_line(tmp_path):
    text = '{\n  "A": 0.9,\n  "C": 1,\n  "Q": 1,\n  "R": 1,\n  "P1": 0.2\n}\n'
    with pytest.raises(xhat.DataError, match=r"m\.json: line 6: unknown key 'P1'"):
        read_model(_model_file(tmp_path, text))


def test_missing_model_file(tmp_path):
    with pytest.raises(xhat.DataError, match=r"none\.json: no such model file"):
        read_model(tmp_path / "none.json")


def test_write_model_checks_the_prior(tmp_path):
    with pytest.raises(xhat.ShapeError, match="x0"):
        write_model(tmp_path / "m.json", xhat.tank(), x0=[1.0, 2.0])
    with pytest.raises(xhat.ShapeError, match="P0"):
        write_model(tmp_path / "m.json", xhat.tank(), P0=-1.0)
    assert not list(tmp_path.iterdir())


# --------------------------------------------------- hostile files: devices, FIFOs, links
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="device nodes need root")


def _device(path, minor):
    """A private copy of /dev/null (1, 3) or /dev/full (1, 7): never the real ones, which the
    code before this test renamed regular files over."""
    os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, minor))
    return path


def test_atomic_write_through_a_symlink_replaces_the_file_and_keeps_the_link(tmp_path):
    (tmp_path / "real").mkdir()
    real = tmp_path / "real" / "out.txt"
    real.write_text("old")
    real.chmod(0o640)
    link = tmp_path / "out.txt"
    link.symlink_to(os.path.join("real", "out.txt"))  # relative, as ln -s makes them
    assert atomic_write(link, lambda fh: fh.write("new")) == link
    assert link.is_symlink() and real.read_text() == "new"
    assert stat.S_IMODE(real.stat().st_mode) == 0o640
    dangling = tmp_path / "new.txt"
    dangling.symlink_to(tmp_path / "real" / "made.txt")
    atomic_write(dangling, lambda fh: fh.write("made"))
    assert dangling.is_symlink() and (tmp_path / "real" / "made.txt").read_text() == "made"
    assert not list(tmp_path.rglob("*.tmp"))


@root_only
def test_atomic_write_to_a_character_device_writes_through(tmp_path):
    null, full = _device(tmp_path / "null", 3), _device(tmp_path / "full", 7)
    write_estimates(null, np.ones((3, 1)))
    write_record(null, Record(u=np.ones((2, 1)), y=np.ones((2, 1))))
    write_model(null, xhat.tank())
    with pytest.raises(OSError, match="No space left on device"):
        write_estimates(full, np.ones((3, 1)))
    assert stat.S_ISCHR(null.stat().st_mode) and stat.S_ISCHR(full.stat().st_mode)
    assert sorted(os.listdir(tmp_path)) == ["full", "null"]


def _through_fifo(fifo, write):
    """What ``write(fifo)`` sends through a FIFO to a reader that was there first (so that
    opening it to write does not wait)."""
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        os.set_blocking(reader, True)
        write(fifo)
        received = b""
        while chunk := os.read(reader, 1 << 16):  # EOF once the writer has closed
            received += chunk
    finally:
        os.close(reader)
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    return received


def test_atomic_write_to_a_fifo_writes_through_whole_content(tmp_path):
    rec = Record(u=np.ones((3, 1)), y=np.arange(3.0)[:, None])
    received = _through_fifo(tmp_path / "pipe.csv", lambda path: write_record(path, rec))
    assert received.decode().splitlines() == ["u1,y1", "1.0,0.0", "1.0,1.0", "1.0,2.0"]
    # savemat seeks back over what it wrote: fine, since the content is complete first
    received = _through_fifo(tmp_path / "pipe.mat", lambda path: write_record(path, rec))
    (tmp_path / "copy.mat").write_bytes(received)
    np.testing.assert_array_equal(read_record(tmp_path / "copy.mat").y, rec.y)
    assert sorted(os.listdir(tmp_path)) == ["copy.mat", "pipe.csv", "pipe.mat"]


def test_atomic_write_to_a_fifo_writes_nothing_when_the_writer_fails(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        def fail(fh):
            fh.write("half")
            raise RuntimeError("stop")

        with pytest.raises(RuntimeError, match="stop"):
            atomic_write(fifo, fail)
        assert os.read(reader, 100) == b""  # nothing sent, no writer left
    finally:
        os.close(reader)
    assert stat.S_ISFIFO(fifo.stat().st_mode)


@root_only
def test_atomic_write_refuses_directories_and_block_devices(tmp_path):
    with pytest.raises(xhat.DataError, match="is a directory; expected a file name"):
        atomic_write(tmp_path, lambda fh: fh.write("x"))
    block = tmp_path / "disk"
    os.mknod(block, stat.S_IFBLK | 0o600, os.makedev(7, 250))  # never opened
    with pytest.raises(xhat.DataError, match="disk: is a block device; expected a file name"):
        atomic_write(block, lambda fh: fh.write("x"))
    assert stat.S_ISBLK(block.stat().st_mode)


@root_only
def test_readers_refuse_devices_before_reading(tmp_path):
    # /dev/zero or /dev/urandom would never end; a null device shows the check without risk
    null = _device(tmp_path / "null.csv", 3)
    for read, what in ((read_record, "data"), (read_inputs, "input"), (read_model, "model")):
        with pytest.raises(xhat.DataError, match=rf"null\.csv: is a character device, not an? "
                                                 rf"{what} file; xhat reads regular files only"):
            read(null)


def test_readers_refuse_files_over_the_size_limit(tmp_path, monkeypatch):
    import xhat.io as xio
    import xhat.modelfile as xmf

    text = "u1,y1\n1,2\n1,3\n"
    path = tmp_path / "d.csv"
    path.write_text(text)
    monkeypatch.setattr(xio, "MAX_RECORD_BYTES", len(text))
    assert read_record(path).y.shape == (2, 1)  # the limit itself is allowed
    monkeypatch.setattr(xio, "MAX_RECORD_BYTES", len(text) - 1)
    for read in (read_record, read_inputs):
        with pytest.raises(xhat.DataError, match=rf"d\.csv: the \w+ file has {len(text)} bytes; "
                                                 rf"xhat reads at most {len(text) - 1}"):
            read(path)
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:  # sparse: costs no disk, and must cost no reading either
        fh.truncate(xmf.MAX_MODEL_BYTES + 1)
    with pytest.raises(xhat.DataError, match=r"big\.json: the model file has \d+ bytes; xhat "
                                             r"reads at most 67108864 \(64 MiB\)"):
        read_model(big)


# ----------------------------------------------------------- MATLAB: the inflation budget
def test_unrelated_compressed_variables_are_never_inflated(tmp_path, monkeypatch):
    import tracemalloc

    import xhat._matfile as xmat

    data = np.hstack([np.ones((5, 1)), np.arange(5.0)[:, None], np.ones((5, 1))])
    # 30 MB of zeros compress to about 30 kB: a small file that inflated costs 30 MB
    path = _mat(tmp_path / "bomb.mat", {"junk": np.zeros(3_750_000), "data": data,
                                        "more": np.zeros((1000, 1000))}, do_compression=True)
    assert path.stat().st_size < 100_000
    tracemalloc.start()
    try:
        rec = read_record(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(np.hstack([rec.u, rec.x, rec.y]), data)
    assert peak < 2_000_000  # the code before inflated (and copied) all 38 MB
    monkeypatch.setattr(xmat, "MAX_MAT_BYTES", 100_000)  # far below what junk inflates to
    np.testing.assert_array_equal(read_record(path).y, data[:, 2:])
    np.testing.assert_array_equal(read_inputs(path), data[:, :1])


def test_a_wanted_variable_beyond_the_budget_is_a_data_error(tmp_path, monkeypatch):
    import xhat._matfile as xmat

    monkeypatch.setattr(xmat, "MAX_MAT_BYTES", 10_000)
    path = _mat(tmp_path / "big.mat", {"data": np.ones((500, 3))}, do_compression=True)
    with pytest.raises(xhat.DataError, match=r"big\.mat: variable 'data' inflates to \d+ bytes, "
                                             r"more than the 10000 bytes xhat inflates"):
        read_record(path)
    # the budget is for the whole file: three variables of 4 kB each do not fit in 10 kB
    path = _mat(tmp_path / "three.mat", {"u": np.ones((500, 1)), "x": np.ones((500, 1)),
                                         "y": np.ones((500, 1))}, do_compression=True)
    with pytest.raises(xhat.DataError, match=r"three\.mat: .*more than the 10000 bytes"):
        read_record(path)
    monkeypatch.setattr(xmat, "MAX_MAT_BYTES", 13_000)
    assert read_record(path).y.shape == (500, 1)


def test_mat_names_of_unread_variables_still_appear_in_messages(tmp_path):
    path = _mat(tmp_path / "d.mat", {"volume": np.ones((3, 1)), "note": "text"},
                do_compression=True)
    with pytest.raises(xhat.DataError, match="found 'note', 'volume'"):
        read_record(path)
    path = _mat(tmp_path / "d4.mat", {"volume": np.ones((3, 1))}, format="4")
    with pytest.raises(xhat.DataError, match="found 'volume'"):
        read_record(path)


# --------------------------------------------------------------- numbers are ASCII decimal
@pytest.mark.parametrize("cell", ["١٢", "１２", "1_000", "\u00a012", "1\u20092", "٣.٥"])
def test_csv_numbers_in_other_notations_are_refused_by_cell(tmp_path, cell):
    path = tmp_path / "d.csv"
    path.write_text(f"u1,y1\n1,2\n1,{cell}\n", encoding="utf-8")
    with pytest.raises(xhat.DataError, match=r"d\.csv: line 3, column 'y1': not a number: .*"
                                             r"ASCII digits 0-9") as info:
        read_record(path)
    assert repr(cell) in str(info.value)
    path.write_text(f"u1,y1\n{cell},2\n", encoding="utf-8")
    with pytest.raises(xhat.DataError, match=r"line 2, column 'u1': not a number"):
        read_inputs(path)


def test_csv_ascii_numbers_in_every_form(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("u1,y1\n+1,-.5\n 1. ,1E3\n1,\tNaN \n1e-2,nan\n-0,-2.5e+1\n")
    rec = read_record(path)
    np.testing.assert_array_equal(rec.u[:, 0], [1.0, 1.0, 1.0, 0.01, -0.0])
    np.testing.assert_array_equal(rec.y[:, 0], [-0.5, 1000.0, np.nan, np.nan, -25.0])


def test_model_json_numbers_are_ascii_already(tmp_path):
    # JSON's grammar has ASCII digits only (the json module's C scanner keeps to it), and a
    # number in a string is a string: a guard that this stays so.
    path = _model_file(tmp_path, '{"A": 0.9, "C": ١, "Q": 1, "R": 1}')
    with pytest.raises(xhat.DataError, match=r"line 1, column 17: invalid JSON"):
        read_model(path)
    path = _model_file(tmp_path, '{"A": 0.9, "C": "12", "Q": 1, "R": 1}')
    with pytest.raises(xhat.DataError, match=r"C: expected a number or a matrix .*got a string"):
        read_model(path)
