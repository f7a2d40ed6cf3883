"""Files whole or not at all, and files read within limits: the byte level under the readers
and writers of records (:mod:`xhat.io`), model files (:mod:`xhat.modelfile`) and pictures.

Outputs are written whole or not at all: to a temporary file beside the target, flushed, then
renamed over it (:func:`atomic_write`). A symbolic link is followed (the file it points to is
replaced, not the link); a character device or a FIFO (``/dev/null``, ``/dev/stdout``, a named
pipe) is written through, once the content is complete; anything else that is not a regular file
is refused.

Inputs are read only from regular files, of at most a given size (:func:`_read_bytes`): a device
(``/dev/zero``), a FIFO or a larger file is refused before it is read, and text must be UTF-8
(:func:`_decode`). Every failure is a :class:`~xhat.DataError` naming the file.
"""

from __future__ import annotations

import codecs
import io as _io
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .exceptions import DataError

__all__ = ["atomic_write", "write_json"]

_SPOOL_BYTES = 1 << 24  # output for a device or FIFO is held in memory up to this, then on disk


# ----------------------------------------------------------------------------------- writing
def _new_file_mode(target: Path) -> int:
    """The permissions of the file being replaced, else what the umask gives a new file."""
    try:
        return stat.S_IMODE(target.stat().st_mode)
    except OSError:
        umask = os.umask(0o022)
        os.umask(umask)
        return 0o666 & ~umask


_KINDS = ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    """What kind of file ``mode`` (``st_mode``) is, for a message."""
    return next((name for test, name in _KINDS if test(mode)), "an unknown kind of file")


def _is_stream(mode: int) -> bool:
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


def _output_target(path: str | os.PathLike[str]) -> tuple[Path, bool]:
    """Where an output named ``path`` goes, and whether it is a stream (a character device or
    a FIFO, written through) rather than a file (replaced by a rename).

    A symbolic link resolves to the file it points to, which is what gets replaced; a missing
    file is a new regular file. Anything else (a directory, a block device, a socket) is a
    :class:`~xhat.DataError`. Other failures of ``stat`` (a loop of links, no permission) are
    the ``OSError`` itself.
    """
    target = Path(path)
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        return Path(os.path.realpath(target)), False
    except ValueError as exc:  # a NUL byte in the name
        raise DataError(f"{target!r}: not a usable file name ({exc})") from None
    if stat.S_ISREG(mode):
        return Path(os.path.realpath(target)), False
    if _is_stream(mode):
        return target, True
    raise DataError(f"{target}: is {_kind(mode)}; expected a file name")


def _write_through(target: Path, write: Callable[[Any], None], binary: bool) -> None:
    """Complete the content first (so that a failing ``write`` sends nothing, and writers that
    seek, such as ``scipy.io.savemat``, work), then copy it to the device or FIFO. Opening a
    FIFO waits for a reader, as a shell redirection does."""
    with tempfile.SpooledTemporaryFile(max_size=_SPOOL_BYTES) as spool:
        if binary:
            write(spool)
        else:
            text = _io.TextIOWrapper(spool, encoding="utf-8", newline="")
            try:
                write(text)
            finally:
                text.detach()  # flushes; the spool stays open
        spool.seek(0)
        fd = os.open(target, os.O_WRONLY | os.O_NOCTTY | os.O_CLOEXEC)
        with open(fd, "wb") as out:
            mode = os.fstat(fd).st_mode
            if not _is_stream(mode):  # replaced since it was looked at
                raise DataError(f"{target}: is now {_kind(mode)}; not written")
            shutil.copyfileobj(spool, out, 1 << 20)


def atomic_write(path: str | os.PathLike[str], write: Callable[[Any], None], *,
                 binary: bool = False) -> Path:
    """Write a file through ``write(handle)`` so that it appears whole or not at all.

    The content goes to a temporary file beside the target, is flushed to disk and renamed over
    the target. If ``write`` raises (or the process is interrupted), the temporary file is
    removed, the target is left as it was, and the exception propagates. A replaced file keeps
    its permissions; a new one gets those the umask allows. A symbolic link is followed: the
    file it points to is replaced, the link stays. A character device or a FIFO (``/dev/null``,
    ``/dev/stdout``, a named pipe) is written through, with no rename, once ``write`` has
    finished; a write error there (``/dev/full``) is an ``OSError``.

    Parameters
    ----------
    path : path-like
        The target; missing parent folders are created.
    write : callable
        Called with the open handle (text, UTF-8, ``newline=""``; or binary).
    binary : bool
        Open the handle in binary mode.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    DataError
        When ``path`` is a directory, a block device or a socket.
    OSError
        When the file cannot be written.

    Examples
    --------
    >>> import os, tempfile, xhat.io as xio
    >>> target = os.path.join(tempfile.mkdtemp(), "note.txt")
    >>> xio.atomic_write(target, lambda fh: fh.write("whole")).read_text()
    'whole'
    """
    target, stream = _output_target(path)
    if stream:
        _write_through(target, write, binary)
        return Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    mode = _new_file_mode(target)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name[:100]}.", suffix=".tmp",
                                   dir=target.parent)
        options: dict[str, Any] = {} if binary else {"newline": "", "encoding": "utf-8"}
        with os.fdopen(fd, "wb" if binary else "w", **options) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return Path(path)


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically.

    Parameters
    ----------
    path : path-like
    obj : JSON-serializable object

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> import json, os, tempfile, xhat.io as xio
    >>> path = xio.write_json(os.path.join(tempfile.mkdtemp(), "s.json"), {"L": 0.3981})
    >>> json.loads(path.read_text())
    {'L': 0.3981}
    """
    return atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=2) + "\n"))


# ------------------------------------------------------------------------------- reading
def _size(count: int) -> str:
    return f"{count / 2**30:g} GiB" if count >= 2**30 else f"{count / 2**20:g} MiB"


def _check_input(src: Path, what: str, info: os.stat_result, limit: int) -> None:
    a = "an" if what[0] in "aeiou" else "a"
    if stat.S_ISDIR(info.st_mode):
        raise DataError(f"{src}: is a directory, not {a} {what} file")
    if not stat.S_ISREG(info.st_mode):
        raise DataError(f"{src}: is {_kind(info.st_mode)}, not {a} {what} file; xhat reads "
                        "regular files only (save it to a file first)")
    if info.st_size > limit:
        raise DataError(f"{src}: the {what} file has {info.st_size} bytes; xhat reads at most "
                        f"{limit} ({_size(limit)})")


def _read_at_most(fh: Any, size: int, limit: int) -> bytes:
    """At most ``limit + 1`` bytes: the ``size`` the file has at once, then, should it grow
    meanwhile, in pieces."""
    chunks, total, ask = [], 0, min(size, limit) + 1
    while total <= limit:
        ask = min(ask, limit + 1 - total)
        chunk = fh.read(ask)
        chunks.append(chunk)
        total += len(chunk)
        if len(chunk) < ask:  # the end of the file
            break
        ask = 1 << 24
    return b"".join(chunks)


def _unreadable(src: Path, what: str, exc: OSError) -> DataError:
    if isinstance(exc, FileNotFoundError):
        return DataError(f"{src}: no such {what} file")
    return DataError(f"{src}: cannot read the {what} file ({exc.strerror or exc})")


def _read_bytes(src: Path, what: str, limit: int) -> bytes:
    """The content of a regular file of at most ``limit`` bytes, else a DataError naming it.

    A device or a FIFO is refused before it is opened (``/dev/zero`` never ends; a FIFO without
    a writer would block), and it is opened without blocking and checked again, in case it was
    replaced in between; no more than ``limit + 1`` bytes are read, even from a growing file.
    """
    try:
        info = os.stat(src)
    except OSError as exc:
        raise _unreadable(src, what, exc) from None
    except ValueError as exc:  # a NUL byte in the name
        raise DataError(f"{src!r}: not a usable file name ({exc})") from None
    _check_input(src, what, info, limit)
    try:
        fh = open(os.open(src, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC), "rb")
    except OSError as exc:
        raise _unreadable(src, what, exc) from None
    with fh:
        info = os.fstat(fh.fileno())
        _check_input(src, what, info, limit)
        try:
            raw = _read_at_most(fh, info.st_size, limit)
        except OSError as exc:
            raise _unreadable(src, what, exc) from None
    if len(raw) > limit:
        raise DataError(f"{src}: the {what} file has more than {limit} bytes; xhat reads at "
                        f"most {limit} ({_size(limit)})")
    return raw


def _decode(src: Path, raw: bytes) -> str:
    """UTF-8 text (a byte-order mark is dropped), or a DataError naming the line."""
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise DataError(f"{src}: the file is UTF-16 (or UTF-32) text; save it as UTF-8")
    nul = raw.find(b"\0")
    if nul >= 0:
        line = raw.count(b"\n", 0, nul) + 1
        raise DataError(f"{src}: line {line}: a NUL byte; this is a binary file, not text")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise DataError(f"{src}: line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x}); "
                        "save the file as UTF-8") from None

