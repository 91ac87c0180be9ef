"""What keeps a learning session trustworthy between two steps: one step at a time, and
nothing it relies on changed behind its back.

* **One step at a time.** :func:`locked` holds an exclusive ``fcntl.flock`` on the session's
  ``.lock`` file for the whole step; a second ``learn step`` on the same session is refused at
  once (not queued: its answer would be taken for the next input), and the lock goes with the
  process, so a killed step never leaves the session locked.
* **Nothing changed.** ``session.json`` records the SHA-256 of every file the session wrote
  (``files``: config.yaml, the state files, the issued inputs and requests, the measured
  copies, the trial arrays), and its own hash over everything else it holds (``sha256``, of
  its canonical JSON without that key). :func:`verify` refuses a session whose
  ``session.json`` was edited (an ``errors`` entry changed), or one of whose files no longer
  has its recorded hash (a law swapped in ``config.yaml``, an edited issued input, a truncated
  or replaced state file). This detects edits, not an attacker who recomputes the hashes.
* **A well-formed session.json.** :func:`check_meta` names the first field that is missing
  or of the wrong type, in one line, before anything uses it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

from ilctrack.sessions.exchange import SessionError
from ilctrack.sessions.served import SERVE_LOCK_FILE, SOCKET_FILE

LOCK_FILE = ".lock"
# written by the session but not relied on, or rewritten by design
# (and the step server's socket and lock, sessions.served, there while `learn serve` runs)
_UNRECORDED = {
    "session.json",
    "progress.png",
    "final-input.csv",
    LOCK_FILE,
    SOCKET_FILE,
    SERVE_LOCK_FILE,
}


@contextlib.contextmanager
def locked(folder: Path) -> Iterator[None]:
    """Hold the session's lock for the block; SessionError at once if another process holds
    it."""
    path = Path(folder) / LOCK_FILE
    if not (Path(folder) / "session.json").exists():  # lock nothing (and write no .lock) else
        raise SessionError(f"{folder}: not a learning session (no session.json)")
    try:  # the lock file is made at init; made again if a copy left hidden files out
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        raise SessionError(f"{path}: cannot lock the session: {exc.strerror or exc}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise SessionError(
                    f"{folder}: another `learn step` is running on this session; wait for it "
                    "(its answer moves the session on), then step again"
                ) from None
            raise
        yield
    finally:
        os.close(fd)  # releases the lock


MAX_FILE_BYTES = 4 * 2**30  # far above any session file (a 100,000-sample trial is some 10 MB)


def file_hash(path: Path) -> str:
    """SHA-256 of the regular file ``path``, read in blocks; a FIFO or a device (which would
    block or never end) or a file over MAX_FILE_BYTES is refused (SessionError)."""
    import stat

    digest = hashlib.sha256()
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SessionError(f"{path}: not a regular file (a device, FIFO or folder)")
        if info.st_size > MAX_FILE_BYTES:
            raise SessionError(f"{path}: too large for a session file: {info.st_size} bytes")
        for block in iter(lambda: os.read(fd, 2**20), b""):
            digest.update(block)
    finally:
        os.close(fd)
    return digest.hexdigest()


def meta_hash(meta: dict) -> str:
    """The hash ``session.json`` carries of itself: SHA-256 of its canonical JSON without
    the ``sha256`` key."""
    rest = {k: v for k, v in meta.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, allow_nan=False).encode()).hexdigest()


FILES_DIR = "files"  # the files the config refers to, copied in at init (sessions.portable)


def _written(folder: Path) -> list[str]:
    def kept(p: Path) -> bool:
        return p.is_file() and not p.name.endswith(".tmp") and ".tmp." not in p.name

    names = [p.name for p in folder.iterdir() if kept(p) and p.name not in _UNRECORDED]
    if (folder / FILES_DIR).is_dir():
        names += [f"{FILES_DIR}/{p.name}" for p in (folder / FILES_DIR).iterdir() if kept(p)]
    return sorted(names)


def seal(folder: Path, meta: dict) -> dict:
    """``meta`` with the hash of every file of the session not yet recorded, and its own
    hash: called just before ``session.json`` is written (the step's commit point). A file
    recorded before keeps its recorded hash: a session never re-records a file it relies on."""
    recorded = dict(meta.get("files") or {})
    for name in _written(folder):
        if name not in recorded:
            recorded[name] = file_hash(folder / name)
    sealed = {k: v for k, v in meta.items() if k != "sha256"}
    sealed["files"] = recorded
    sealed["sha256"] = meta_hash(sealed)
    return sealed


def relied_on(meta: dict) -> list[str]:
    """The files the next step reads: the config, the loop where it stands (its arrays:
    the law's state, the pending plans), the pending issued file and the copied files."""
    names = {"config.yaml", meta["loop"]}
    if meta["pending"] is not None:
        names.add(meta["pending"]["file"])
    names |= {n for n in meta.get("files", {}) if n.startswith(f"{FILES_DIR}/")}
    return sorted(names)


def verify(folder: Path, meta: dict, names: list[str] | None = None) -> None:
    """Refuse ``meta`` (read from ``folder/session.json``) if it was edited, or if a file it
    recorded (``names`` of them, default all) is missing or has another hash."""
    where = folder / "session.json"
    if meta.get("sha256") != meta_hash(meta):
        raise SessionError(
            f"{where}: edited by hand (its hash no longer matches what it holds); a session "
            "is moved on by `learn step` only"
        )
    files = meta["files"]
    for name in sorted(files) if names is None else names:
        if name not in files:
            raise SessionError(f"{folder / name}: not recorded in {where}")
        path = folder / name
        try:
            actual = file_hash(path)
        except FileNotFoundError:
            raise SessionError(f"{path}: missing; the session relies on it") from None
        except OSError as exc:
            raise SessionError(f"{path}: cannot read: {exc.strerror or exc}") from None
        if actual != files[name]:
            raise SessionError(
                f"{path}: changed since the session wrote it (sha256 {actual[:12]}, recorded "
                f"{files[name][:12]}); restore it, or start a new session"
            )


def _field(where: Path, meta: dict, key: str, kind, what: str, *, none: bool = False):
    if key not in meta:
        raise SessionError(f"{where}: {key}: missing")
    value = meta[key]
    if value is None and none:
        return None
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise SessionError(f"{where}: {key}: must be {what}, got {json.dumps(value)[:40]}")
    return value


def _session_file(where: Path, key: str, name: str) -> None:
    if "/" in name or "\\" in name or name.startswith(".") or not name:
        raise SessionError(f"{where}: {key}: {name[:40]!r} is not a file of the session")


def check_meta(where: Path, meta) -> None:
    """Refuse a ``session.json`` whose fields are missing or of the wrong type, naming the
    first such field (the layout :mod:`ilctrack.sessions.session` writes)."""
    if not isinstance(meta, dict):
        raise SessionError(f"{where}: not a session file (a JSON object)")
    _field(where, meta, "law", str, "a law's name")
    step = _field(where, meta, "step", int, "an integer")
    if step < 0:
        raise SessionError(f"{where}: step: must be >= 0, got {step}")
    _session_file(where, "loop", _field(where, meta, "loop", str, "a file name"))
    _field(where, meta, "loop_state", dict, "an object (the trial loop where it stands)")
    pending = _field(
        where, meta, "pending", dict, "an object (the file issued last) or null", none=True
    )
    if pending is not None:
        for key, what in (
            ("file", "a file name"),
            ("kind", "a kind"),
            ("key", "a key"),
            ("sha256", "a hash"),
        ):
            if not isinstance(pending.get(key), str):
                raise SessionError(f"{where}: pending.{key}: must be {what}")
        _session_file(where, "pending.file", pending["file"])
    errors = _field(where, meta, "errors", list, "a list of numbers")
    for k, value in enumerate(errors):
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not number and value not in ("inf", "-inf", "nan"):
            raise SessionError(f"{where}: errors.{k}: must be a number")
    notes = _field(where, meta, "notes", list, "a list of notes")
    if not all(isinstance(n, dict) for n in notes):
        raise SessionError(f"{where}: notes: must be a list of objects")
    for key in ("status", "message", "held"):
        if meta.get(key) is not None and not isinstance(meta[key], str):
            raise SessionError(f"{where}: {key}: must be text or null")
    if meta.get("columns") is not None:
        columns = meta["columns"]
        if not isinstance(columns, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in columns.items()
        ):
            raise SessionError(f"{where}: columns: must map output names to column names")
    files = _field(where, meta, "files", dict, "an object of file hashes")
    for name, value in files.items():
        inner = name.removeprefix(f"{FILES_DIR}/")
        if not isinstance(value, str) or "/" in inner or "\\" in inner or inner in ("", ".", ".."):
            raise SessionError(f"{where}: files.{name[:40]}: not a file of the session")


MAX_META_BYTES = 64 * 2**20  # a session of 100,000 trials' errors and hashes is some 20 MB


def read_meta(path: Path, version: int) -> dict:
    """``session.json`` at ``path``: read with a bound, of format ``version``, well formed
    (:func:`check_meta`), not edited, and the files the next step relies on as recorded
    (:func:`verify`)."""
    from ilctrack.core import csvio

    try:
        text = csvio.read_text(path, max_bytes=MAX_META_BYTES)
    except csvio.CsvError as exc:
        raise SessionError(str(exc)) from None
    try:
        meta = json.loads(text)
    except RecursionError:
        raise SessionError(f"{path}: not a session file (nested too deeply)") from None
    except ValueError as exc:
        raise SessionError(f"{path}: not JSON: {str(exc).splitlines()[0]}") from None
    if not isinstance(meta, dict) or meta.get("format") != version:
        found = meta.get("format") if isinstance(meta, dict) else None
        older = " (made by an older ilctrack: finish it with that version)" if found == 1 else ""
        raise SessionError(f"{path}: not a session file of format {version}{older}")
    check_meta(path, meta)
    verify(path.parent, meta, relied_on(meta))
    return meta


def explain_answered(folder: Path, error: SessionError) -> str:
    """The message for a measured file that answers another issued file than the pending
    one: when that file was issued by this session and already answered (a step retried
    after it went through, or a second step racing the first), say so; else ``error``."""
    from ilctrack.core import csvio
    from ilctrack.sessions.exchange import AnswersAnother

    if not isinstance(error, AnswersAnother) or "/" in error.answers or "-" not in error.answers:
        return str(error)
    issued = folder / error.answers
    copy = folder / ("measured-" + error.answers.split("-", 1)[1])
    try:
        first = csvio.read_text(issued).partition("\n")[0]
        pending = json.loads(csvio.read_text(folder / "session.json"))["pending"]["file"]
    except (csvio.CsvError, ValueError, KeyError, TypeError):
        return str(error)
    if f"sha256={error.digest}" not in first or not copy.is_file():
        return str(error)
    return (
        f"{error.answers} was already answered: accepted as {copy.name} in an earlier step "
        f"(a step retried after it went through?); nothing changed; the session waits for "
        f"{pending}"
    )
