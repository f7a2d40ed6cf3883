"""The command line against hostile files, options and signals: devices, FIFOs and symbolic links
as outputs and inputs, non-ASCII numbers in options, SIGTERM and SIGINT in the middle of a run.

Every test that could hang or eat memory on a regression runs the command in a subprocess with
a timeout (and, for endless devices, a memory limit), so that a regression fails instead.
"""

import json
import os
import select
import signal
import stat
import subprocess
import sys
import textwrap

import pytest

import xhat
from xhat.cli import main

TANK = {"A": [[0.9048374180359595]], "B": [[1.9032516392808083]], "C": [[0.1]], "Q": [[0.1]],
        "R": [[0.1]], "x0": [10.0], "P0": [[0.2]]}
GUARD = 60  # seconds before a subprocess counts as hung (a failure, not a timing)

root_only = pytest.mark.skipif(os.geteuid() != 0, reason="device nodes need root")


def run(args):
    return main([str(a) for a in args])


@pytest.fixture
def files(tmp_path, capsys):
    """tank.json and a simulated record data.csv (u, x, y; 40 samples)."""
    model = tmp_path / "tank.json"
    model.write_text(json.dumps(TANK))
    data = tmp_path / "data.csv"
    assert run(["simulate", "--model", model, "--samples", "40", "--seed", "5", "--input", "1",
                "--out", data]) == 0
    capsys.readouterr()
    return tmp_path, model, data


def _device(path, major, minor):
    """A private copy of a character device (1, 3) /dev/null, (1, 5) /dev/zero, (1, 7)
    /dev/full: the tests never touch the real ones, which old code would have replaced."""
    os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(major, minor))
    return path


def _estimate(model, data, out, *more):
    return ["estimate", "--model", model, "--data", data, "--out", out, *more]


def _one_error_line(capsys):
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err and "internal error" not in err, err
    return lines[0]


# ------------------------------------------------------------------------------ outputs
@root_only
def test_out_to_a_null_device_writes_through_and_keeps_the_device(files, capsys):
    folder, model, data = files
    null = _device(folder / "null", 1, 3)
    assert run(_estimate(model, data, null)) == 0
    assert stat.S_ISCHR(null.stat().st_mode)  # old code renamed a regular file over it
    assert run(["simulate", "--model", model, "--samples", "5", "--input", "1", "--seed", "1",
                "--out", null]) == 0
    assert stat.S_ISCHR(null.stat().st_mode)
    assert sorted(p.name for p in folder.iterdir()) == ["data.csv", "null", "tank.json"]


@root_only
def test_out_to_a_full_device_is_a_write_error(files, capsys):
    folder, model, data = files
    full = _device(folder / "full", 1, 7)
    assert run(_estimate(model, data, full)) == 1
    line = _one_error_line(capsys)
    assert line.startswith(f"xhat: error: {full}: cannot write the output")
    assert "No space left on device" in line
    assert stat.S_ISCHR(full.stat().st_mode)
    assert not list(folder.glob(".*.tmp"))


def test_out_to_a_fifo_writes_through_once_complete(files, capsys):
    folder, model, data = files
    fifo = folder / "pipe"
    os.mkfifo(fifo)
    # A reader that is there before the writer, so that opening for writing cannot wait.
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        os.set_blocking(reader, True)
        assert run(_estimate(model, data, fifo)) == 0
        received = b""
        while chunk := os.read(reader, 1 << 16):  # EOF: no writer is left
            received += chunk
    finally:
        os.close(reader)
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    lines = received.decode().splitlines()
    assert lines[0] == "k,xhat1,lower1,upper1" and len(lines) == 42


def test_out_through_a_symlink_replaces_the_file_it_points_to(files, capsys):
    folder, model, data = files
    (folder / "sub").mkdir()
    real = folder / "sub" / "est.csv"
    real.write_text("old")
    link = folder / "est.csv"
    link.symlink_to(real)
    assert run(_estimate(model, data, link)) == 0
    assert link.is_symlink() and os.readlink(link) == str(real)  # old code replaced the link
    assert real.read_text().startswith("k,xhat1")
    assert not list(folder.rglob(".*.tmp"))


def test_out_symlinked_to_an_input_is_still_refused(files, capsys):
    folder, model, data = files
    link = folder / "link.csv"
    link.symlink_to(data)
    before = data.read_bytes()
    assert run(_estimate(model, data, link)) == 1
    assert "the same file as --data" in _one_error_line(capsys)
    assert data.read_bytes() == before and link.is_symlink()


@root_only
def test_out_to_a_block_device_or_directory_is_refused_before_the_run(files, capsys,
                                                                      monkeypatch):
    folder, model, data = files
    block = folder / "disk"
    os.mknod(block, stat.S_IFBLK | 0o600, os.makedev(7, 250))  # never opened
    monkeypatch.setattr(xhat, "kalman_filter", None)  # the run must not start
    assert run(_estimate(model, data, block)) == 1
    assert f"--out {block}: is a block device" in _one_error_line(capsys)
    assert stat.S_ISBLK(block.stat().st_mode)
    assert run(_estimate(model, data, folder)) == 1
    assert "is a directory" in _one_error_line(capsys)


@root_only
def test_lab_out_must_be_a_folder(tmp_path, capsys):
    null = _device(tmp_path / "null", 1, 3)
    assert run(["lab", "--out", null, "--samples", "5", "--no-plots"]) == 1
    assert f"--out {null}: is a character device; expected a folder" in _one_error_line(capsys)
    (tmp_path / "file").write_text("x")
    assert run(["lab", "--out", tmp_path / "file", "--samples", "5", "--no-plots"]) == 1
    assert "is a regular file; expected a folder" in _one_error_line(capsys)


LIMIT = """
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))
"""
MAIN = "from xhat.cli import main\nsys.exit(main(sys.argv[1:]))\n"
RUNS = """
import json
from xhat.cli import main
for args in json.loads(sys.argv[1]):
    print(main(args), flush=True)
"""


def _python(code, args, *, cwd):
    """``code`` in a fresh interpreter limited to 3 GB of address space (so that reading an
    endless device fails fast instead of exhausting the machine), with a time-out (so that a
    FIFO that blocks fails instead of hanging the tests)."""
    return subprocess.run([sys.executable, "-c", LIMIT + code, *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=GUARD)


def _xhat_runs(runs, *, cwd):
    """Several ``xhat`` commands in one fresh interpreter: their exit codes and stderr lines."""
    proc = _python(RUNS, [json.dumps([[str(a) for a in args] for args in runs])], cwd=cwd)
    assert proc.returncode == 0, proc.stderr
    return [int(c) for c in proc.stdout.split()], proc.stderr.splitlines()


def test_out_to_stdout_gives_the_csv_alone_on_stdout(files):
    folder, model, data = files
    stdout = folder / "stdout"
    stdout.symlink_to("/proc/self/fd/1")  # what /dev/stdout is
    proc = _python(MAIN, _estimate(model, data, stdout), cwd=folder)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "k,xhat1,lower1,upper1" and len(lines) == 42
    assert proc.stderr.startswith("xhat: kalman: 40 samples") and proc.stderr.count("\n") == 1
    assert stdout.is_symlink()


# ------------------------------------------------------------------------------- inputs
def test_fifos_and_endless_devices_as_inputs_fail_at_once(files):
    folder, model, data = files
    fifo = folder / "fifo.csv"
    os.mkfifo(fifo)
    cases = [
        (_estimate(model, fifo, folder / "e.csv"), f"{fifo}: is a FIFO (named pipe), not a "
                                                   "data file"),
        (_estimate(fifo, data, folder / "e.csv"), f"{fifo}: is a FIFO (named pipe), not a "
                                                  "model file"),
        (["simulate", "--model", model, "--inputs", fifo, "--out", folder / "s.csv"],
         f"{fifo}: is a FIFO (named pipe), not an input file"),
    ]
    if os.geteuid() == 0:
        zero = _device(folder / "zero", 1, 5)
        cases.append((_estimate(model, zero, folder / "e.csv"),
                      f"{zero}: is a character device, not a data file"))
    codes, lines = _xhat_runs([args for args, _ in cases], cwd=folder)
    assert codes == [1] * len(cases) and len(lines) == len(cases), lines
    for (_, where), line in zip(cases, lines, strict=True):
        assert line.startswith(f"xhat: error: {where}") and "regular files" in line, line
    assert not (folder / "e.csv").exists() and not (folder / "s.csv").exists()


# ------------------------------------------------------------------------------ signals
# The run stops itself at a known point (in the middle of writing the output, or of the
# estimation), says so on stderr, and waits there for the signal: no timing involved.
STALL_IN_WRITE = """
import signal, sys, xhat.io, xhat._estimate_files
real = xhat.io.atomic_write
def stalled(path, write, **options):
    def stall(fh):
        write(fh)
        fh.flush()
        print("stalled", file=sys.stderr, flush=True)
        signal.pause()
    return real(path, stall, **options)
xhat.io.atomic_write = stalled
xhat._estimate_files.atomic_write = stalled  # where the estimate writers take it from
"""
STALL_IN_RUN = """
import signal, sys, xhat
def stalled(*args, **kwargs):
    print("stalled", file=sys.stderr, flush=True)
    signal.pause()
xhat.kalman_filter = stalled
"""


@pytest.mark.parametrize(("prelude", "signum"), [(STALL_IN_WRITE, signal.SIGTERM),
                                                 (STALL_IN_RUN, signal.SIGTERM),
                                                 (STALL_IN_WRITE, signal.SIGINT)],
                         ids=["SIGTERM-writing", "SIGTERM-estimating", "SIGINT-writing"])
def test_a_signal_leaves_no_output_and_no_temporary_file(files, prelude, signum):
    folder, model, data = files
    out_dir = folder / "out"
    out_dir.mkdir()
    code = textwrap.dedent(prelude) + MAIN
    args = _estimate(model, data, out_dir / "est.csv")
    with subprocess.Popen([sys.executable, "-c", code, *map(str, args)], cwd=folder,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        try:
            ready, _, _ = select.select([proc.stderr], [], [], GUARD)
            assert ready and proc.stderr.readline() == "stalled\n"
            proc.send_signal(signum)
            out, err = proc.communicate(timeout=GUARD)
        finally:
            proc.kill()
    assert proc.returncode == 128 + signum, err  # old code: killed by SIGTERM (-15)
    name = "terminated" if signum == signal.SIGTERM else "interrupted"
    assert err == f"xhat: {name}\n" and out == ""
    assert list(out_dir.iterdir()) == []


def test_main_puts_the_sigterm_handler_back(files, capsys):
    folder, model, data = files
    before = signal.getsignal(signal.SIGTERM)
    assert run(_estimate(model, data, folder / "e.csv")) == 0
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("first", ["numpy", "scipy", "numba"])
def test_an_interrupt_while_importing_is_one_line(tmp_path, first):
    # Ctrl-C during the half second of imports, made deterministic: the first import of numba
    # raises KeyboardInterrupt, as the signal would.
    prelude = textwrap.dedent("""
        import builtins
        real_import = builtins.__import__
        def interrupted(name, *args, **kwargs):
            if name.startswith(FIRST):
                builtins.__import__ = real_import
                raise KeyboardInterrupt
            return real_import(name, *args, **kwargs)
        builtins.__import__ = interrupted
    """)
    # the console script's own entry point (pyproject's [project.scripts])
    launch = "from xhat._launch import main\nsys.exit(main())\n"
    proc = _python(f"FIRST = {first!r}\n" + prelude + launch,
                   ["lab", "--samples", "5", "--no-plots", "--out", tmp_path / "lab"],
                   cwd=tmp_path)
    assert proc.returncode == 130 and proc.stderr == "xhat: interrupted\n", proc.stderr


# ----------------------------------------------------------------- numbers in options
FOREIGN = ["١٢", "１２", "1_2", "1\u00a02"]  # Arabic-Indic, full-width, underscore, no-break space


@pytest.mark.parametrize("text", FOREIGN)
@pytest.mark.parametrize(("command", "option"), [
    ("lab", "--samples"), ("lab", "--seed"), ("lab", "--level"),
    ("simulate", "--samples"), ("simulate", "--seed"), ("simulate", "--input"),
    ("simulate", "--x0"),
    ("estimate", "--horizon"), ("estimate", "--level"), ("estimate", "--x-min"),
    ("estimate", "--x-max"),
])
def test_numbers_in_options_are_ascii_decimal(files, capsys, command, option, text):
    folder, model, data = files
    value = "0." + text.replace("1", "9") if option == "--level" else text
    if command == "lab":
        args = ["lab", "--out", folder / "lab", "--no-plots"]
        options = {option: value}
    elif command == "simulate":
        args = ["simulate", "--model", model, "--out", folder / "s.csv"]
        options = {"--samples": "3", "--input": "1", "--seed": "1"} | {option: value}
    else:
        args = _estimate(model, data, folder / "e.csv")
        method = "mhe" if option == "--horizon" else "batch" if "--x-" in option else "kalman"
        options = {"--method": method, option: value}
    args += [word for pair in options.items() for word in pair]
    assert run(args) == 2
    line = _one_error_line(capsys)
    assert f"argument {option}: expected" in line and repr(value) in line
    assert "ASCII digits" in line
    assert sorted(p.name for p in folder.iterdir()) == ["data.csv", "tank.json"]


def test_ascii_numbers_in_options_still_work(files, capsys):
    folder, model, data = files
    assert run(_estimate(model, data, folder / "e.csv", "--method", "mhe", "--horizon", " 5",
                         "--x-min", "-1E+3", "--x-max", " +.5e3")) == 0
    assert run(["simulate", "--model", model, "--out", folder / "s.csv", "--samples", "+3",
                "--input", "1.", "--x0", "-0", "--seed", "007"]) == 0


# ------------------------------------------------------------------ options to blame
@pytest.mark.parametrize(("args", "words"), [
    (["--samples", "1"], ["argument --samples", "expected an integer >= 2, got 1"]),
    (["--samples", "0"], ["argument --samples", "got 0"]),
    (["--seed", "-1"], ["argument --seed", "expected an integer >= 0, got -1"]),
    (["--level", "0.99999999999999994"], ["argument --level", "round-off"]),
    (["--level", "1"], ["argument --level", "(0, 1)"]),
])
def test_lab_options_are_blamed_by_name(tmp_path, capsys, args, words):
    assert run(["lab", "--out", tmp_path / "lab", "--no-plots", *args]) == 2
    line = _one_error_line(capsys)
    assert line.startswith("xhat lab: error: argument --")
    for word in words:
        assert word in line, line
    assert not (tmp_path / "lab").exists()


def test_estimate_level_next_to_one_is_an_option_error(files, capsys):
    folder, model, data = files
    assert run(_estimate(model, data, folder / "e.csv", "--level", "0.99999999999999994")) == 2
    assert "argument --level" in _one_error_line(capsys)


def test_a_horizon_longer_than_the_record_is_the_record(files, capsys):
    folder, model, data = files
    for horizon, out in (("1000000000", "long.csv"), ("40", "whole.csv")):
        assert run(_estimate(model, data, folder / out, "--method", "mhe", "--horizon",
                             horizon)) == 0, capsys.readouterr().err
    assert (folder / "long.csv").read_bytes() == (folder / "whole.csv").read_bytes()
