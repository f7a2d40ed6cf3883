"""MATLAB ``.mat`` files (v4, v5) read as named real matrices, whatever their bytes.

MATLAB v5 files (``save`` with ``-v6`` or the default ``-v7``) are parsed here rather than by
``scipy.io.loadmat``, whose v5 reader is not hardened against corrupt files: it can crash the
interpreter on a single flipped type byte. Only numeric matrices are read; other variables are
named in messages but never decoded. v4 files go to scipy (its v4 reader is pure Python), and
v7.3 files (HDF5) are refused with a message. A bad file is a :class:`~xhat.DataError` naming it.

Only the variables the caller asks for are decoded: of every other one just the name is read,
which for a compressed variable means inflating its first few hundred bytes. Everything inflated
from one file, names and values together, is charged to one budget of :data:`MAX_MAT_BYTES`, so
that a small file of highly compressible variables (a zip bomb) cannot exhaust memory or time.

What the variables mean (a record's ``u``, ``x``, ``y`` or ``data``) is for :mod:`xhat.io`. The
two helpers that shorten text for a one-line message live here too, at the bottom of the
readers' imports, so that :mod:`xhat.io` and :mod:`xhat.modelfile` share them without a cycle.
"""

from __future__ import annotations

import io as _io
import math
import warnings
import zlib
from collections.abc import Callable, Collection
from pathlib import Path

import numpy as np

from .exceptions import DataError

MAX_MAT_BYTES = 1 << 30  # most bytes inflated from one MATLAB file, all variables together (1 GiB)
_HEAD_BYTES = 1 << 16  # most bytes inflated to find the name of one compressed variable
_NOT_READ = "a variable xhat does not read"
_QUOTE_CHARS = 40  # longest cell, name or key quoted in a message


# -------------------------------------------------------------------------------- messages
def _quote(text: str) -> str:
    """``repr`` of a cell or name, shortened for a one-line message."""
    if len(text) > _QUOTE_CHARS:
        text = text[:_QUOTE_CHARS - 3] + "..."
    return repr(text)


def _brief(exc: BaseException) -> str:
    """An exception as a short one-line text."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 160 else text[:157] + "..."


# --------------------------------------------------------------------------------- parsing
class _MatError(Exception):
    """Corrupt or unsupported content of a MATLAB file (turned into a DataError)."""


class _Short(_MatError):
    """An element runs past the end of the bytes at hand."""


class _TooLarge(_MatError):
    """The file inflates to more than the budget."""


class _Budget:
    """What remains of :data:`MAX_MAT_BYTES` for one file; every inflation is charged to it."""

    def __init__(self) -> None:
        self.left = MAX_MAT_BYTES

    def inflate(self, inflater, data, most: int) -> bytes:
        """Up to ``most`` further bytes of ``inflater`` fed ``data``."""
        try:
            out = inflater.decompress(data, min(most, self.left + 1))
        except zlib.error as exc:
            raise _MatError(f"a compressed variable is corrupt ({_brief(exc)})") from None
        if len(out) > self.left:
            raise _TooLarge(f"its compressed variables inflate to more than {MAX_MAT_BYTES} "
                            "bytes, the most xhat inflates from one file")
        self.left -= len(out)
        return out


_MI_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 9: "f8", 12: "i8",
              13: "u8"}
_MI_MATRIX, _MI_COMPRESSED = 14, 15
_MX_NUMERIC = range(6, 16)
_MX_OTHER = {1: "a cell array", 2: "a struct", 3: "an object", 4: "a character array",
             5: "a sparse matrix", 16: "a function handle", 17: "a MATLAB object"}


def _mat5_element(buf, pos: int, order: str) -> tuple[int, memoryview, int]:
    """One tagged data element of ``buf`` (a memoryview, so that nothing is copied) at ``pos``:
    its type code, its bytes and the next position."""
    if pos + 8 > len(buf):
        raise _Short(f"truncated at byte {pos} (an element tag needs 8 bytes, "
                     f"{len(buf) - pos} remain)")
    byteorder = "little" if order == "<" else "big"
    word = int.from_bytes(buf[pos:pos + 4], byteorder)
    if word >> 16:  # small data element: type and size share the tag, data in the next 4 bytes
        nbytes = word >> 16
        if nbytes > 4:
            raise _MatError(f"bad small element at byte {pos} ({nbytes} bytes, at most 4)")
        return word & 0xFFFF, buf[pos + 4:pos + 4 + nbytes], pos + 8
    nbytes = int.from_bytes(buf[pos + 4:pos + 8], byteorder)
    end = pos + 8 + nbytes
    if end > len(buf):
        raise _Short(f"truncated: the element at byte {pos} claims {nbytes} bytes, "
                     f"{len(buf) - pos - 8} remain")
    return word, buf[pos + 8:end], end if word == _MI_COMPRESSED else end + (-nbytes % 8)


def _mat5_head(data, order: str) -> tuple[int, list[int] | None, str, int]:
    """The array flags word, dimensions (None for an opaque object), name and the position
    after the name, of the content of a non-empty miMATRIX element."""
    kind, flags, pos = _mat5_element(data, 0, order)
    if kind != 6 or len(flags) != 8:
        raise _MatError("bad array flags")
    word = int.from_bytes(flags[:4], "little" if order == "<" else "big")
    kind, name_or_dims, pos = _mat5_element(data, pos, order)
    if word & 0xFF == 17:  # opaque objects have no dimensions: the name comes first
        return word, None, _mat5_name(kind, name_or_dims), pos
    if kind not in (5, 6) or len(name_or_dims) % 4 or len(name_or_dims) < 8:
        raise _MatError("bad array dimensions")
    dims = [int(d) for d in np.frombuffer(name_or_dims, order + ("i4" if kind == 5 else "u4"))]
    if min(dims) < 0:
        raise _MatError(f"negative array dimensions {dims}")
    kind, name_bytes, pos = _mat5_element(data, pos, order)
    return word, dims, _mat5_name(kind, name_bytes), pos


def _mat5_matrix(data, order: str) -> np.ndarray | str:
    """The value of one miMATRIX element: a 2-D float array, or why it is not one."""
    if not data:
        return "an empty element"
    word, dims, name, pos = _mat5_head(data, order)
    mclass = word & 0xFF
    if dims is None:
        return _MX_OTHER[17]
    if mclass not in _MX_NUMERIC:
        return _MX_OTHER.get(mclass, f"an array of unknown class {mclass}")
    if word & 0x0200:
        return "a logical array"
    if word & 0x0800:
        return "a complex array"
    kind, real, pos = _mat5_element(data, pos, order)
    if kind not in _MI_DTYPES:
        raise _MatError(f"variable {_quote(name)}: unknown data type code {kind}")
    dtype = np.dtype(order + _MI_DTYPES[kind])
    count, rest = divmod(len(real), dtype.itemsize)
    if rest or math.prod(dims) != count:
        raise _MatError(f"variable {_quote(name)}: dimensions {dims} do not match its "
                        f"{len(real)} bytes of data")
    if len(dims) != 2:
        return f"a {len(dims)}-D array"
    return np.frombuffer(real, dtype).astype(np.float64).reshape(dims, order="F")


def _mat5_name(kind: int, raw) -> str:
    if kind not in (1, 2, 16):
        raise _MatError(f"bad variable name (data type code {kind})")
    return bytes(raw).rstrip(b"\0").decode("utf-8", "replace")


def _compressed_head(data, order: str, budget: _Budget) -> tuple[str, int]:
    """Name and inflated size of a compressed variable, inflating no more than its header."""
    byteorder = "little" if order == "<" else "big"
    inflater = zlib.decompressobj()
    head, feed, want, nbytes = b"", data, 256, _HEAD_BYTES
    while True:
        head += budget.inflate(inflater, feed, want - len(head))
        feed = inflater.unconsumed_tail
        try:
            if len(head) < 8:
                raise _Short("truncated compressed variable (no element tag)")
            kind = int.from_bytes(head[:4], byteorder)
            nbytes = int.from_bytes(head[4:8], byteorder)
            if kind != _MI_MATRIX:
                raise _MatError(f"expected a matrix in a compressed variable, found data type "
                                f"code {kind}")
            if nbytes == 0:
                return "", 8
            return _mat5_head(memoryview(head)[8:8 + nbytes], order)[2], 8 + nbytes
        except _Short:
            # More may help unless the stream has ended, the element is all here, or the
            # header is longer than any real one.
            if len(head) < want or len(head) >= 8 + nbytes or want >= _HEAD_BYTES:
                raise
            want *= 4


def _inflate_matrix(data, size: int, name: str, order: str, budget: _Budget) -> memoryview:
    """The miMATRIX content of a compressed variable that inflates to ``size`` bytes."""
    if size > budget.left:
        raise _TooLarge(f"variable {_quote(name)} inflates to {size} bytes, more than the "
                        f"{MAX_MAT_BYTES} bytes xhat inflates from one file")
    out = memoryview(budget.inflate(zlib.decompressobj(), data, size))
    return _mat5_element(out, 0, order)[1]


def _mat5_variables(raw: bytes, order: str, wanted: Callable[[Collection[str]], Collection[str]]
                    ) -> dict[str, np.ndarray | str]:
    buf = memoryview(raw)
    budget = _Budget()
    found: dict[str, tuple[int, memoryview, int]] = {}  # name: (type code, bytes, inflated size)
    pos = 128
    while pos < len(buf):
        start = pos
        kind, data, pos = _mat5_element(buf, pos, order)
        if kind == _MI_COMPRESSED:
            name, size = _compressed_head(data, order, budget)
        elif kind == _MI_MATRIX:
            name, size = (_mat5_head(data, order)[2] if data else ""), len(data)
        else:
            raise _MatError(f"expected a matrix at byte {start}, found data type code {kind}")
        found[name] = (kind, data, size)
    chosen = set(wanted(found))
    variables: dict[str, np.ndarray | str] = {}
    for name, (kind, data, size) in found.items():
        if name not in chosen:
            variables[name] = _NOT_READ
            continue
        if kind == _MI_COMPRESSED:
            data = _inflate_matrix(data, size, name, order, budget)
        variables[name] = _mat5_matrix(data, order)
    return variables


def _mat4_variables(raw: bytes, wanted: Callable[[Collection[str]], Collection[str]]
                    ) -> dict[str, np.ndarray | str]:
    import scipy.io

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        names = [entry[0] for entry in scipy.io.whosmat(_io.BytesIO(raw))]
        picked = set(wanted(names))
        chosen = [name for name in names if name in picked]
        content = scipy.io.loadmat(_io.BytesIO(raw), variable_names=chosen) if chosen else {}
    out: dict[str, np.ndarray | str] = dict.fromkeys(names, _NOT_READ)
    for name, value in content.items():
        if name.startswith("__"):
            continue
        arr = value if isinstance(value, np.ndarray) else None
        if arr is None:
            out[name] = "a sparse matrix"
        elif np.iscomplexobj(arr):
            out[name] = "a complex array"
        elif arr.dtype.kind not in "fiu" or arr.ndim != 2:
            out[name] = f"an array of type {arr.dtype}"
        else:
            out[name] = arr.astype(np.float64)
    return out


def _mat_variables(src: Path, raw: bytes, wanted: Callable[[Collection[str]], Collection[str]]
                   ) -> dict[str, np.ndarray | str]:
    """Every variable of a MATLAB file by name; the values of those ``wanted(names)`` picks are
    decoded (a float array, or a text saying what the variable is), the others are not."""
    if len(raw) >= 4 and 0 in raw[:4]:  # v4: the first word is a small type code
        try:
            return _mat4_variables(raw, wanted)
        except Exception as exc:  # scipy's v4 reader raises many types for a corrupt file
            raise DataError(f"{src}: not a readable MATLAB file ({_brief(exc)})") from None
    if len(raw) < 128:
        raise DataError(f"{src}: not a MATLAB file (only {len(raw)} bytes; a MATLAB header has "
                        "128)")
    order = {b"IM": "<", b"MI": ">"}.get(raw[126:128])
    if order is None:
        raise DataError(f"{src}: not a MATLAB file (no byte-order mark at byte 126)")
    version = int.from_bytes(raw[124:126], "little" if order == "<" else "big")
    if version == 0x0200:
        raise DataError(f"{src}: a MATLAB v7.3 (HDF5) file, which xhat does not read; save it "
                        "with save(name, ..., '-v7')")
    if version != 0x0100:
        raise DataError(f"{src}: not a MATLAB file (unknown version 0x{version:04x})")
    try:
        return _mat5_variables(raw, order, wanted)
    except _TooLarge as exc:
        raise DataError(f"{src}: {exc}") from None
    except _MatError as exc:
        raise DataError(f"{src}: not a readable MATLAB file ({exc})") from None


def _mat_matrix(src: Path, variables: dict[str, np.ndarray | str], name: str,
                columns: int | None, *, series: bool = True) -> np.ndarray:
    """A numeric variable as (N, k). With ``series``, a row vector is read as a series (a
    column) unless it has ``columns`` entries."""
    value = variables[name]
    if isinstance(value, str):
        raise DataError(f"{src}: variable {name!r} is {value}; expected a real numeric matrix")
    if series and value.shape[0] == 1 and value.shape[1] not in (1, columns):
        value = value.T
    return value
