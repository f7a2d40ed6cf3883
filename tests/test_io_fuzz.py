"""Every file reader, fed any bytes, returns a consistent result or raises an XhatError.

Random bytes, valid files with bytes flipped, cut or inserted, CSV files with cells dropped,
duplicated or replaced, and model files with random JSON values under every key.
"""

import csv
import io
import json
import math

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import xhat
from xhat.io import Record, read_inputs, read_record, write_record
from xhat.modelfile import MODEL_KEYS, read_model

FUZZ = settings(max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _valid_record() -> Record:
    rng = np.random.default_rng(3)
    y = rng.standard_normal((6, 2))
    y[2, 1] = np.nan
    return Record(u=rng.standard_normal((6, 1)), y=y, x=rng.standard_normal((6, 2)))


def _mat_bytes(**options) -> bytes:
    rec = _valid_record()
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"data": np.hstack([rec.u, rec.x, rec.y]), "u": rec.u, "y": rec.y,
                           "note": "text"}, **options)
    return buf.getvalue()


VALID_MAT = [_mat_bytes(), _mat_bytes(do_compression=True), _mat_bytes(format="4")]


def check_record(rec: Record) -> None:
    """What a caller may rely on: equal lengths, 2-D float arrays, finite inputs and states."""
    assert isinstance(rec, Record)
    N = rec.y.shape[0]
    assert rec.y.ndim == 2 and N >= 1 and rec.y.shape[1] >= 1
    assert rec.y.dtype == np.float64 and not np.isinf(rec.y).any()
    assert rec.u.ndim == 2 and rec.u.shape[0] == N and rec.u.dtype == np.float64
    assert np.isfinite(rec.u).all()
    if rec.x is not None:
        assert rec.x.ndim == 2 and rec.x.shape[0] == N and rec.x.shape[1] >= 1
        assert np.isfinite(rec.x).all()
    if rec.lines is not None:
        assert rec.lines.shape == (N,) and (np.diff(rec.lines) > 0).all()


def read_or_refuse(path, **sizes) -> Record | None:
    try:
        rec = read_record(path, **sizes)
    except xhat.DataError as exc:
        assert str(exc).startswith(f"{path}: ")
        event("refused: " + str(exc)[len(str(path)) + 2:][:24])
        return None
    event("read a record")
    check_record(rec)
    return rec


# ---------------------------------------------------------------------------- raw bytes
@FUZZ
@given(raw=st.binary(max_size=3000))
def test_random_bytes_as_csv(tmp_path, raw):
    path = tmp_path / "fuzz.csv"
    path.write_bytes(raw)
    read_or_refuse(path)
    assert path.read_bytes() == raw


@FUZZ
@given(raw=st.binary(max_size=3000))
def test_random_bytes_as_mat(tmp_path, raw):
    path = tmp_path / "fuzz.mat"
    path.write_bytes(raw)
    read_or_refuse(path)


@FUZZ
@given(text=st.text(alphabet=st.sampled_from(list("uxyUXY0123456789.,-+e \n\r\"nanif")),
                    max_size=300))
def test_random_csv_like_text(tmp_path, text):
    path = tmp_path / "fuzz.csv"
    path.write_text(text, encoding="utf-8", newline="")
    read_or_refuse(path)


@st.composite
def mutated(draw, raw: bytes) -> bytes:
    data = bytearray(raw)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "delete"]))
        if not data:
            break
        at = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[at] = draw(st.integers(0, 255))
        elif op == "cut":
            del data[at:]
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        else:
            del data[at:at + draw(st.integers(1, 16))]
    return bytes(data)


@FUZZ
@given(data=st.data())
def test_mutated_mat_files(tmp_path, data):
    raw = data.draw(st.sampled_from(VALID_MAT).flatmap(mutated))
    path = tmp_path / "fuzz.mat"
    path.write_bytes(raw)
    rec = read_or_refuse(path, n=2, m=1, p=2)
    if rec is not None:
        assert rec.y.shape[1] >= 1
    try:
        u = read_inputs(path)
    except xhat.DataError:
        return
    assert u.ndim == 2 and u.shape[0] >= 1 and np.isfinite(u).all()


# ------------------------------------------------------------------------------- CSV rows
JUNK = ["", " ", "abc", "nan", "inf", "-inf", "1e999", '"', '"1"', "1+2j", "\x00", "é", "u1",
        "y1", "x3", "0x10", "1_0", "--1", "1,2", "\t2"]


@st.composite
def malformed_csv(draw) -> str:
    buf = io.StringIO()
    rec = _valid_record()
    header = ["u1", "x1", "x2", "y1", "y2"]
    table = np.hstack([rec.u, rec.x, rec.y])
    rows = [header] + [["" if math.isnan(v) else repr(float(v)) for v in row] for row in table]
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(rows) - 1))
        row = rows[i]
        op = draw(st.sampled_from(["drop", "duplicate", "replace", "insert", "swap", "drop row",
                                   "repeat row", "blank"]))
        j = draw(st.integers(0, max(len(row) - 1, 0)))
        if op == "drop" and row:
            del row[j]
        elif op == "duplicate" and row:
            row.insert(j, row[j])
        elif op == "replace" and row:
            row[j] = draw(st.sampled_from(JUNK) | st.text(max_size=6))
        elif op == "insert":
            row.insert(j, draw(st.sampled_from(JUNK)))
        elif op == "swap" and len(row) > 1:
            k = draw(st.integers(0, len(row) - 1))
            row[j], row[k] = row[k], row[j]
        elif op == "drop row" and len(rows) > 1:
            del rows[i]
        elif op == "repeat row":
            rows.insert(i, list(row))
        elif op == "blank":
            rows.insert(i, [])
    csv.writer(buf, lineterminator=draw(st.sampled_from(["\n", "\r\n"]))).writerows(rows)
    text = buf.getvalue()
    if draw(st.booleans()):
        text = text[:draw(st.integers(0, len(text)))]  # cut at a random character
    return text


def _header_cells(text: str) -> list[str] | None:
    for row in csv.reader(io.StringIO(text, newline="")):
        if any(c.strip() for c in row):
            return [c.strip().lower() for c in row]
    return None


@FUZZ
@given(text=malformed_csv())
def test_malformed_rows(tmp_path, text):
    path = tmp_path / "fuzz.csv"
    path.write_text(text, encoding="utf-8", newline="")
    rec = read_or_refuse(path)
    if rec is None:
        return
    header = _header_cells(text)
    assert header is not None
    counts = {k: sum(1 for h in header if h[0] == k) for k in "uxy"}
    assert rec.u.shape[1] == counts["u"] and rec.y.shape[1] == counts["y"]
    assert (0 if rec.x is None else rec.x.shape[1]) == counts["x"]
    assert rec.u.shape[1] + rec.y.shape[1] + counts["x"] == len(header)
    # the lines the reader names hold data rows of the header's width
    lines = text.splitlines()
    assert all(0 < ln <= len(lines) for ln in rec.lines)


@FUZZ
@given(cut=st.integers(0, 2000))
def test_csv_cut_at_any_byte(tmp_path, cut):
    full = write_record(tmp_path / "full.csv", _valid_record()).read_bytes()
    path = tmp_path / "cut.csv"
    path.write_bytes(full[:cut])
    rec = read_or_refuse(path)
    if rec is not None:
        # a cut at a line end loses whole samples; a cut inside a number changes its value
        assert rec.y.shape[0] <= 6 and rec.u.shape[1] == 1 and rec.y.shape[1] == 2


# ---------------------------------------------------------------------------- model files
def check_model(path, outcome) -> None:
    model, prior = outcome
    assert isinstance(model, xhat.LinearModel)
    assert set(prior) <= {"x0", "P0"}
    if "x0" in prior:
        assert prior["x0"].shape == (model.n,) and np.isfinite(prior["x0"]).all()
    if "P0" in prior:
        assert prior["P0"].shape == (model.n, model.n)


def read_model_or_refuse(path) -> None:
    try:
        outcome = read_model(path)
    except xhat.XhatError as exc:
        assert str(exc).startswith(f"{path}: ")
        event("refused: " + str(exc)[len(str(path)) + 2:][:24])
        return
    event("read a model")
    check_model(path, outcome)


@FUZZ
@given(raw=st.binary(max_size=2000))
def test_random_bytes_as_model(tmp_path, raw):
    path = tmp_path / "fuzz.json"
    path.write_bytes(raw)
    read_model_or_refuse(path)


numbers = (st.floats(allow_nan=True, allow_infinity=True) | st.integers()
           | st.sampled_from([0, 1, -1, 0.5, 1e-300, 1e300, 10**400, -(10**400)]))
matrices = st.integers(0, 3).flatmap(
    lambda r: st.integers(0, 3).flatmap(
        lambda c: st.lists(st.lists(numbers, min_size=c, max_size=c), min_size=r, max_size=r)))
json_values = st.recursive(
    st.none() | st.booleans() | numbers | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=2), inner,
                                                                max_size=2),
    max_leaves=8)
key_values = numbers | st.lists(numbers, max_size=3) | matrices | json_values

VALID_MODEL = {"A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]],
               "Q": [[0.1, 0.0], [0.0, 0.1]], "R": [[0.2]], "x0": [1.0, 0.0],
               "P0": [[1.0, 0.0], [0.0, 1.0]]}


def _shaped(key: str):
    """Random numbers in the shape the valid model has under ``key``."""
    shape = np.shape(VALID_MODEL.get(key, 1.0))
    cells = st.floats(-1e3, 1e3) | numbers
    return st.lists(cells, min_size=math.prod(shape), max_size=math.prod(shape)).map(
        lambda v: np.reshape(np.array(v, dtype=object), shape).tolist())


changes_strategy = st.dictionaries(
    st.sampled_from(MODEL_KEYS), st.just(None), max_size=4).flatmap(
    lambda keys: st.fixed_dictionaries({k: _shaped(k) | key_values for k in keys}))


@FUZZ
@given(changes=changes_strategy,
       drop=st.lists(st.sampled_from(MODEL_KEYS), max_size=2),
       extra=st.tuples(st.integers(0, 3), st.text(max_size=3), json_values))
def test_random_json_values_for_each_key(tmp_path, changes, drop, extra):
    spec = {k: v for k, v in (VALID_MODEL | changes).items() if k not in drop}
    if extra[0] == 3 and extra[1] not in spec:  # an unknown key, now and then
        spec[extra[1]] = extra[2]
    path = tmp_path / "fuzz.json"
    path.write_text(json.dumps(spec))
    read_model_or_refuse(path)


@FUZZ
@given(data=st.data())
def test_mutated_model_text(tmp_path, data):
    text = json.dumps(VALID_MODEL | {"T": 1.0}, indent=1).encode()
    path = tmp_path / "fuzz.json"
    path.write_bytes(data.draw(mutated(text)))
    read_model_or_refuse(path)


@pytest.mark.parametrize("key", MODEL_KEYS)
def test_every_key_alone_is_checked(tmp_path, key):
    # each key with a value of the wrong kind is refused, naming the key
    path = tmp_path / "m.json"
    path.write_text(json.dumps(VALID_MODEL | {key: {"not": "a matrix"}}))
    with pytest.raises(xhat.DataError, match=rf"m\.json: line \d+: {key}: expected"):
        read_model(path)


# ------------------------------------------------------------------- ASCII decimal numbers
_NUMBERISH = st.text(alphabet=st.sampled_from(list("0123456789+-.eEnaifty_ \t")), max_size=12)


@FUZZ
@given(text=st.one_of(_NUMBERISH, st.text(max_size=8)))
def test_decimal_is_float_restricted_to_ascii(text):
    """The one number parser takes exactly what float() takes of ASCII text without '_', and
    nothing else (float() alone also takes '1_000', '١٢', '１２' and Unicode spaces)."""
    from xhat.io import _decimal

    core = text.strip(" \t\n\r\x0b\x0c")
    try:
        expected = float(core) if core.isascii() and "_" not in core else None
    except ValueError:
        expected = None
    try:
        value = _decimal(text)
    except ValueError as exc:
        assert expected is None
        assert bool(str(exc)) == (not core.isascii() or "_" in core)  # the hint, when it helps
        return
    assert expected is not None
    assert value == expected or (math.isnan(value) and math.isnan(expected))


@FUZZ
@given(digits=st.text(alphabet=st.characters(categories=["Nd"]), min_size=1, max_size=4))
def test_csv_cells_of_any_script_digits_are_ascii_or_refused(tmp_path, digits):
    path = tmp_path / "d.csv"
    path.write_text(f"u1,y1\n1,{digits}\n", encoding="utf-8")
    if digits.isascii():
        assert read_record(path).y[0, 0] == float(digits)
    else:
        with pytest.raises(xhat.DataError, match=r"line 2, column 'y1': not a number"):
            read_record(path)
