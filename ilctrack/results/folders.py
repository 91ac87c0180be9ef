"""Atomic result folders.

A run is written into a hidden ``.<name>.partial`` folder beside its final place, holding
an ``INCOMPLETE`` file from its first moment, and renamed to ``<name>`` when every file is
there. So a folder without the leading dot is always complete, and whatever a kill leaves
behind is marked twice: by its name and by the file inside (which survives a copy).
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import signal
import threading
from contextlib import contextmanager
from pathlib import Path

INCOMPLETE = "INCOMPLETE"
PARTIAL_SUFFIX = ".partial"


def _now() -> dt.datetime:
    return dt.datetime.now().astimezone()


def partial_path(final: Path) -> Path:
    return final.parent / f".{final.name}{PARTIAL_SUFFIX}"


def is_incomplete(folder: Path) -> bool:
    """A folder being written, or left by a killed run."""
    name = folder.name
    partial = name.startswith(".") and name.endswith(PARTIAL_SUFFIX)
    return partial or (folder / INCOMPLETE).exists()


@contextmanager
def sigint_held():
    """Hold back SIGINT (Ctrl-C) for a few operations that must not be cut in two:
    publishing a folder (marker out, rename), removing a partial one, and dumping a config
    (:func:`ilctrack.results.metrics.config_dump`). A Ctrl-C that
    arrives meanwhile is delivered right after, when what is on disk is settled.

    Python runs signal handlers in the main thread only, so swapping the handler there is
    enough (blocking the signal with pthread_sigmask is not: BLAS threads may take it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught and callable(previous):
            previous(signal.SIGINT, None)  # Python's default raises KeyboardInterrupt


# The folder this process touched last, so that an interrupted command can say what is on
# disk ("written", "left incomplete", "nothing"), whichever moment the Ctrl-C came.
_last: AtomicFolder | None = None
_open = 0  # folders being written now (a compare folder holds run folders)


def last_folder() -> AtomicFolder | None:
    return _last


def forget_last() -> None:
    global _last
    _last = None


def candidates(results_dir: Path, name: str, now: dt.datetime):
    base = f"{now.strftime('%Y%m%d-%H%M%S')}-{name}"
    yield results_dir / base
    n = 2
    while True:
        yield results_dir / f"{base}-{n}"
        n += 1


def _marker_text() -> str:
    return (
        f"ilctrack (process {os.getpid()}) began writing this folder at "
        f"{_now().isoformat(timespec='seconds')}. Its name and this file mean it is not a "
        "finished result: if that process is gone, the run was killed and this folder can "
        "be deleted.\n"
    )


class AtomicFolder:
    """Claim a fresh ``<YYYYmmdd-HHMMSS>-<name>`` under ``results_dir`` (``-2``, ``-3``...
    when taken), write into ``.<that>.partial`` and rename it on success; on an exception
    (Ctrl-C included) the partial folder is removed.

    Choosing the name is atomic between processes: ``mkdir`` of the partial folder fails
    if another process holds it, and the final name is checked only after our mkdir
    succeeded, so a run that renamed its folder before that is seen. The final rename
    cannot replace a finished folder (rename onto a non-empty directory fails).

    ``final`` is the folder's path once the block has been entered.
    """

    def __init__(self, results_dir: Path, name: str, now: dt.datetime | None = None) -> None:
        self.results_dir = results_dir
        self.name = name
        self.now = now or _now()
        self.final: Path | None = None
        self.tmp: Path | None = None
        self.state = "new"  # -> claimed -> published | removed | left (partial on disk)

    def _remove_partial(self) -> None:
        with sigint_held():
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
                self.state = "left" if os.path.lexists(self.tmp) else "removed"

    def _claim(self) -> None:
        self.results_dir.mkdir(parents=True, exist_ok=True)
        for final in candidates(self.results_dir, self.name, self.now):
            tmp = partial_path(final)
            try:
                # a Ctrl-C between the mkdir and knowing the folder is ours would leave
                # it behind: it waits until self.tmp says so
                with sigint_held():
                    tmp.mkdir()
                    self.tmp = tmp  # ours now: __enter__ removes it if anything below fails
            except FileExistsError:
                continue  # another run is writing this name, or was killed writing it
            if os.path.lexists(final):  # finished before our mkdir, or any entry there
                self.tmp = None
                tmp.rmdir()
                continue
            self.final = final
            return

    def __enter__(self) -> Path:
        global _last, _open
        if _open == 0:  # the outermost folder is the one on disk that matters
            _last = self
        _open += 1
        try:
            self._claim()
            self.state = "claimed"
            assert self.tmp is not None
            (self.tmp / INCOMPLETE).write_text(_marker_text())
        except BaseException:  # Ctrl-C included: leave no empty .partial behind
            _open -= 1
            self._remove_partial()
            raise
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        global _open
        _open -= 1
        assert self.tmp is not None and self.final is not None
        if exc_type is not None:
            self._remove_partial()
            return
        try:
            # The marker goes just before the rename; a kill between the two leaves a
            # folder still named .partial. A Ctrl-C waits until both are done.
            with sigint_held():
                (self.tmp / INCOMPLETE).unlink()
                os.rename(self.tmp, self.final)
                self.state = "published"
        except BaseException:
            if self.state != "published":  # a Ctrl-C held back may land just after
                self._remove_partial()
            raise
