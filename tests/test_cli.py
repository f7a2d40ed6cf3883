import json
import subprocess
import sys

import pytest

from xhat.cli import main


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
