"""One bounded reader for every file ilctrack reads (configs, CSV references and
disturbances, result folders, session and state files, sweep files and tables).

A path given by a user can be anything: ``/dev/zero`` (never ends), a sparse file of
2 GB (no disk used, 2 GB of memory to read it), a FIFO that no program writes to (an
``open`` that waits for ever), a pipe fed one byte a second. :func:`read_bytes`
therefore

* accepts a regular file, and a stream only when it is a FIFO (``<(...)``, a named
  pipe) or the process's own standard input (``/dev/stdin`` on a terminal); any other device
  or special file is refused before a byte is read;
* checks a regular file's size with ``fstat`` before reading, and again while reading
  (it may grow), so at most ``limit`` bytes are ever held;
* reads a stream without blocking: each wait for more bytes lasts at most
  :data:`READ_IDLE_TIMEOUT_S`, and the whole read ends by an overall deadline
  (:data:`DEADLINE_S` unless ``deadline_s`` is given), so a slow writer cannot keep it
  going for ever.

:func:`read_npz` reads an ``.npz`` archive through the same bound and builds no array
before every member's ``.npy`` header (``numpy.lib.format``) says it holds plain numbers
and all of them together fit ``limit``: a 3 MB file that declares 3.2 GB is refused by
its headers. Nothing here unpickles (no ``allow_pickle``).

Every failure is :class:`UnreadableFile` (a ValueError) whose ``str()`` is one line,
``PATH: why``; callers put the config field or the command in front.
"""

from __future__ import annotations

import io
import lzma
import math
import os
import select
import stat
import struct
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib import format as npy_format

from ilctrack.core.textsafe import printable

# A FIFO or standard input: wait this long for its next bytes, then give up.
READ_IDLE_TIMEOUT_S = 10.0
# Every read ends within this many seconds, however its bytes trickle in.
DEADLINE_S = 60.0
_CHUNK = 2**20
_NPY_HEADER_LIMIT = 10_000  # numpy's own bound on a .npy header
_MAX_DIRECTORY_BYTES = 2**20  # a zip directory entry is 46 bytes and a name
_NUMERIC_KINDS = "biuf"  # bool, signed and unsigned integers, floats


class UnreadableFile(ValueError):
    """A file that cannot be read within the bounds; ``str()`` is ``PATH: why``, one line."""

    def __init__(self, path: str | os.PathLike, why: str) -> None:
        self.path = str(path)
        self.why = why
        super().__init__(printable(f"{self.path}: {why}"))


def megabytes(size: int) -> str:
    """``size`` bytes as text: ``300 bytes``, ``64 MB``, ``2.5 MB``, ``3.2 GB``."""
    if size < 2**20 // 10:
        return f"{size} bytes"
    if size >= 2**30:
        return f"{size / 2**30:.1f} GB".replace(".0 GB", " GB")
    return f"{size / 2**20:.1f} MB".replace(".0 MB", " MB")


def _kind_of(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISFIFO, "a FIFO"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _is_stdin(info: os.stat_result) -> bool:
    try:
        own = os.fstat(0)
    except OSError:
        return False
    return (own.st_dev, own.st_ino) == (info.st_dev, info.st_ino)


def read_bytes(
    path: str | os.PathLike,
    *,
    limit: int,
    what: str = "file",
    deadline_s: float | None = None,
    regular_only: bool = False,
) -> bytes:
    """At most ``limit`` bytes of ``path`` (a regular file, a FIFO or standard input),
    read by ``deadline_s`` seconds from now (default :data:`DEADLINE_S`). ``what`` names
    the file in messages (``"config file"``, ``"reference CSV"``). ``regular_only``: a
    FIFO or standard input is refused too (files a session or a sweep wrote, a measured
    CSV: always regular files). The one bounded reader of the package; raises
    :class:`UnreadableFile`."""
    allowed = DEADLINE_S if deadline_s is None else deadline_s
    deadline = time.monotonic() + allowed
    name = os.fspath(path)
    try:
        # O_NONBLOCK: opening a FIFO would otherwise wait for a writer, for ever
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise UnreadableFile(name, "no such file") from None
    except IsADirectoryError:
        raise UnreadableFile(name, f"is a directory, not a {what}") from None
    except OSError as exc:
        raise UnreadableFile(name, f"cannot read: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if stat.S_ISREG(info.st_mode):
            return _read_regular(fd, name, info.st_size, limit, deadline, allowed)
        if stat.S_ISDIR(info.st_mode):
            raise UnreadableFile(name, f"is a directory, not a {what}")
        if regular_only:
            raise UnreadableFile(name, "not a regular file (a device, FIFO or socket)")
        if stat.S_ISFIFO(info.st_mode) or _is_stdin(info):
            return _read_stream(fd, name, limit, deadline, allowed)
        raise UnreadableFile(
            name, f"is {_kind_of(info.st_mode)}, not a {what} (a regular file or a pipe)"
        )
    except OSError as exc:
        raise UnreadableFile(name, f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _too_large(name: str, size: str, limit: int) -> UnreadableFile:
    return UnreadableFile(name, f"too large: {size}, at most {megabytes(limit)}")


def _past_deadline(name: str, done: int, allowed: float) -> UnreadableFile:
    return UnreadableFile(name, f"not read within {allowed:g} s ({done} bytes came)")


def _read_regular(
    fd: int, name: str, size: int, limit: int, deadline: float, allowed: float
) -> bytes:
    if size > limit:
        raise _too_large(name, megabytes(size), limit)
    os.set_blocking(fd, True)
    # the size fstat gave and one byte more, to see growth: one read, no copies
    chunks = [os.read(fd, size + 1)]
    done = len(chunks[0])
    while done > size:  # it grew since fstat: read on, within the limit
        if done > limit:
            raise _too_large(name, f"more than {megabytes(limit)} (it grew while read)", limit)
        if time.monotonic() > deadline:
            raise _past_deadline(name, done, allowed)
        chunk = os.read(fd, min(_CHUNK, limit + 1 - done))
        if not chunk:
            break
        chunks.append(chunk)
        done += len(chunk)
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def _read_stream(fd: int, name: str, limit: int, deadline: float, allowed: float) -> bytes:
    os.set_blocking(fd, False)
    chunks: list[bytes] = []
    done = 0
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise _past_deadline(name, done, allowed)
        wait = min(READ_IDLE_TIMEOUT_S, left)
        ready, _, _ = select.select([fd], [], [], wait)
        if not ready:
            if wait < READ_IDLE_TIMEOUT_S:
                raise _past_deadline(name, done, allowed)
            raise UnreadableFile(
                name,
                f"nothing to read for {READ_IDLE_TIMEOUT_S:g} s (a FIFO no program writes to?)",
            )
        try:
            chunk = os.read(fd, min(_CHUNK, limit + 1 - done))
        except BlockingIOError:
            continue
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)
        done += len(chunk)
        if done > limit:
            raise _too_large(name, f"more than {megabytes(limit)} (and still going?)", limit)


def read_text(
    path: str | os.PathLike,
    *,
    limit: int,
    what: str = "file",
    deadline_s: float | None = None,
    regular_only: bool = False,
) -> str:
    """:func:`read_bytes` decoded as UTF-8 (a byte-order mark is dropped); a byte that is
    not UTF-8 is :class:`UnreadableFile` naming its line and column."""
    raw = read_bytes(path, limit=limit, what=what, deadline_s=deadline_s, regular_only=regular_only)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        column = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise UnreadableFile(
            path,
            f"not UTF-8 text: line {line}, column {column}: byte 0x{raw[exc.start]:02x} "
            f"({exc.reason})",
        ) from None


# --- .npz archives ---------------------------------------------------------------------


def read_npz(
    path: str | os.PathLike,
    *,
    limit: int,
    max_arrays: int = 64,
    what: str = "npz archive",
    deadline_s: float | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` archive, by member name without ``.npy``. The file is
    read with :func:`read_bytes` (at most ``limit`` bytes); then every member's ``.npy``
    header, and the archive is refused unless each holds plain numbers (no objects, so
    no pickles) and all together declare at most ``limit`` bytes; only then is each
    array allocated (its declared size) and filled, its CRC checked by reading to its
    end. Raises :class:`UnreadableFile`."""
    raw = read_bytes(path, limit=limit, what=what, deadline_s=deadline_s)
    name = os.fspath(path)
    try:
        _check_zip_directory(name, raw, max_arrays)
        with zipfile.ZipFile(io.BytesIO(raw)) as archive:
            members = archive.infolist()
            if len(members) > max_arrays:
                raise UnreadableFile(name, f"{len(members)} members; at most {max_arrays}")
            names = [info.filename for info in members]
            if len(set(names)) != len(names):
                twice = next(n for n in names if names.count(n) > 1)
                raise UnreadableFile(name, f"member {twice!r} is given twice")
            headers = {}
            for info in members:
                with archive.open(info) as member:
                    headers[info.filename] = _npy_header(name, info.filename, member)
            total = sum(nbytes for _, _, _, nbytes in headers.values())
            if total > limit:
                raise UnreadableFile(
                    name,
                    f"its arrays declare {megabytes(total)}, more than the "
                    f"{megabytes(limit)} it may hold",
                )
            arrays = {}
            for info in members:
                with archive.open(info) as member:
                    header = headers[info.filename]
                    if _npy_header(name, info.filename, member) != header:  # read past it
                        raise UnreadableFile(name, f"{info.filename}: changed while read")
                    key = info.filename.removesuffix(".npy")
                    arrays[key] = _read_npy(name, info.filename, member, header)
    except UnreadableFile:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, zlib.error, lzma.LZMAError) as exc:
        # EOFError above all: click would take it for Ctrl-D and exit as interrupted
        raise UnreadableFile(name, f"not a readable zip archive ({_first_line(exc)})") from None
    except (ValueError, NotImplementedError, RuntimeError, struct.error) as exc:
        # an encrypted member, an unknown compression, a bad .npy header, ...
        raise UnreadableFile(name, _first_line(exc)) from None
    except MemoryError:
        raise UnreadableFile(name, "its arrays do not fit in memory") from None
    return arrays


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _check_zip_directory(name: str, raw: bytes, max_arrays: int) -> None:
    """Refuse a zip whose central directory is larger than a few arrays need, from its
    end record, before zipfile builds a Python object per member it lists."""
    tail = raw[-(22 + 65535) :]  # the end record and the longest comment
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        return  # no end record: zipfile says so
    if at >= 20 and tail[at - 20 : at - 16] == b"PK\x06\x07":
        # ZIP64 is for more than 65535 members or 4 GB: more than ilctrack writes
        raise UnreadableFile(name, "a ZIP64 archive, larger than ilctrack writes")
    entries, directory_bytes = struct.unpack("<HL", tail[at + 10 : at + 16])
    if entries > max_arrays or directory_bytes > _MAX_DIRECTORY_BYTES:
        raise UnreadableFile(
            name,
            f"a zip of {entries} members ({directory_bytes} bytes of directory); "
            f"at most {max_arrays} arrays",
        )


def _npy_header(
    name: str, member_name: str, member: Any
) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, nbytes) of a .npy member, nothing else read."""
    if not member_name.endswith(".npy"):
        raise UnreadableFile(name, f"member {member_name!r} is not an array (.npy)")
    version = npy_format.read_magic(member)
    if version == (1, 0):
        header = npy_format.read_array_header_1_0(member, max_header_size=_NPY_HEADER_LIMIT)
    elif version in ((2, 0), (3, 0)):
        header = npy_format.read_array_header_2_0(member, max_header_size=_NPY_HEADER_LIMIT)
    else:
        raise UnreadableFile(name, f"{member_name}: .npy version {version} is unknown")
    shape, fortran_order, dtype = header
    if dtype.hasobject or dtype.kind not in _NUMERIC_KINDS or dtype.fields is not None:
        raise UnreadableFile(name, f"{member_name}: holds {dtype} values, not plain numbers")
    if any(n < 0 for n in shape):
        raise UnreadableFile(name, f"{member_name}: a negative dimension in shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize  # Python integers: no overflow
    return shape, fortran_order, dtype, nbytes


def _read_npy(name: str, member_name: str, member: Any, header: tuple) -> np.ndarray:
    shape, fortran_order, dtype, nbytes = header
    array = np.empty(shape[::-1] if fortran_order else shape, dtype=dtype)
    view = memoryview(array.reshape(-1).view(np.uint8)) if nbytes else memoryview(b"")
    done = 0
    while done < nbytes:
        got = member.readinto(view[done : done + 2**24])
        if not got:
            raise UnreadableFile(name, f"{member_name}: ends after {done} of {nbytes} bytes")
        done += got
    if member.read(1):  # also reads to the member's end, where zipfile checks the CRC
        raise UnreadableFile(name, f"{member_name}: more bytes than its header declares")
    return array.T if fortran_order else array


__all__ = [
    "DEADLINE_S",
    "READ_IDLE_TIMEOUT_S",
    "UnreadableFile",
    "megabytes",
    "read_bytes",
    "read_npz",
    "read_text",
]


# --- writing --------------------------------------------------------------------------


def replace_atomic(path: str | os.PathLike, write: Callable[[Path], object]) -> Path:
    """Write ``path`` by ``write(tmp)`` into a hidden temporary file beside it (``.NAME.*
    .tmp``), flushed to disk, then renamed over ``path``: a reader sees the old file or the
    whole new one, never a part. The temporary file is removed if anything fails (a
    Ctrl-C included). The one atomic write of the package."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_atomic(path: str | os.PathLike, data: str | bytes) -> Path:
    """:func:`replace_atomic` of ``data`` (text is written as UTF-8)."""
    raw = data.encode() if isinstance(data, str) else data
    return replace_atomic(path, lambda tmp: tmp.write_bytes(raw))
