import numpy as np
import pytest
import scipy.io

import xhat
from xhat.io import Record, read_record, write_record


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
