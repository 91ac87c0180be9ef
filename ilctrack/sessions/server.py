"""``ilctrack learn serve``: a warm step server for one learning session, in the foreground.

A cold ``learn step`` spends most of its time importing numpy, scipy and pydantic and
building the session's problem; the update itself takes milliseconds. :func:`serve` does that
once, then listens on the Unix domain socket ``SESSION/.serve.sock`` (mode 0600) for the
clients of :mod:`ilctrack.sessions.served`. For every step it forks a process from its warm
one, and that process runs the very program a cold step runs (``run_step``: the command
line, on the client's own standard input, output and error, in its working folder, with its
environment and umask): so a step's outcome, output and exit code are those of a cold step,
the session's lock (:func:`ilctrack.sessions.guard.locked`) is taken as a cold step takes it,
and everything the step writes is on disk before the client is answered. The server itself
keeps no state of the session beyond what :func:`ilctrack.sessions.session.warm` built from
its config: every step restores the trial loop from the files, so a server killed at any
moment loses nothing, and a cold step after it goes on.

One server per session (``SESSION/.serve.lock``, held with ``flock`` while it runs, holds its
pid). It stops on Ctrl-C or SIGTERM (after the steps it is running have finished), after
``idle_timeout`` seconds without a step, and when its session's folder is moved or removed
(the socket file it bound is no longer there): a moved session is stepped cold until a
server is started there.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import os
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from ilctrack.sessions.exchange import SessionError
from ilctrack.sessions.served import (
    SERVE_LOCK_FILE,
    SOCKET_FILE,
    available,
    identity,
    read_line,
    send_line,
)

TICK_S = 1.0  # how often the server looks at its clock, its children and its socket file
REQUEST_TIMEOUT_S = 5.0  # a client that connects and says nothing is dropped after this


_STOPPING = {signal.SIGINT, signal.SIGTERM}


class _Stop(Exception):
    """SIGTERM: stop serving."""


def _refuse_second(folder: Path, lock_fd: int) -> SessionError:
    try:
        pid = os.pread(lock_fd, 32, 0).decode().strip() or "?"
    except OSError:
        pid = "?"
    return SessionError(
        f"{folder}: already served by `ilctrack learn serve` (pid {pid}); one server per "
        "session: stop that one first (Ctrl-C in its terminal)"
    )


def _bind(path: Path) -> socket.socket:
    """A listening Unix socket at ``path``, mode 0600 (bound under umask 0177, then chmod);
    a long path is bound from its folder."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old_mask = os.umask(0o177)
    here = os.open(".", os.O_RDONLY)
    try:
        os.chdir(path.parent)
        listener.bind(path.name)
        os.chmod(path.name, 0o600)
    except BaseException:
        listener.close()
        raise
    finally:
        os.fchdir(here)
        os.close(here)
        os.umask(old_mask)
    listener.listen(16)
    return listener


def _inode(path: Path) -> tuple[int, int] | None:
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino


def serve(
    folder: Path,
    *,
    run_step: Callable[[list[str]], int],
    idle_timeout: float = 3600.0,
    say: Callable[[str], None] = lambda line: None,
) -> str:
    """Serve ``learn step`` for the session in ``folder`` until stopped; returns why it
    stopped (one line). ``run_step(argv)`` runs the command line on ``argv`` (from ``learn``)
    in a forked process and returns its exit code; ``say`` hears one line per event.
    SessionError: this platform cannot serve, or another server serves the session."""
    if not available():
        raise SessionError(
            "learn serve: needs Unix domain sockets and fork (Linux, macOS); here every "
            "`learn step` runs on its own"
        )
    folder = Path(os.path.realpath(folder))
    lock_path, sock_path = folder / SERVE_LOCK_FILE, folder / SOCKET_FILE
    try:
        lock_fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
    except OSError as exc:
        raise SessionError(f"{lock_path}: cannot open: {exc.strerror or exc}") from None
    try:
        try:
            fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise _refuse_second(folder, lock_fd) from None
            raise
        os.ftruncate(lock_fd, 0)
        os.pwrite(lock_fd, f"{os.getpid()}\n".encode(), 0)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(sock_path)  # a stale socket: its server died (we hold the lock)
        try:
            listener = _bind(sock_path)
        except OSError as exc:
            raise SessionError(f"{sock_path}: cannot listen: {exc.strerror or exc}") from None
        bound = _inode(sock_path)
        hello = {**identity(str(folder)), "pid": os.getpid()}
        say(f"serving {folder} on {sock_path} (pid {os.getpid()})")
        try:
            return _loop(listener, lock_fd, hello, run_step, idle_timeout, sock_path, bound, say)
        finally:
            listener.close()
            if _inode(sock_path) == bound:
                with contextlib.suppress(OSError):
                    os.unlink(sock_path)
    finally:
        os.close(lock_fd)  # releases the lock


def _loop(listener, lock_fd, hello, run_step, idle_timeout, sock_path, bound, say) -> str:
    children: dict[int, float] = {}
    last = time.monotonic()

    def on_term(signum, frame):
        raise _Stop

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        try:
            while True:
                ready, _, _ = select.select([listener], [], [], TICK_S)
                if ready:
                    conn, _ = listener.accept()
                    # no Ctrl-C or SIGTERM between a fork and the step's being waited for
                    signal.pthread_sigmask(signal.SIG_BLOCK, _STOPPING)
                    try:
                        child = _answer(conn, listener, lock_fd, hello, run_step)
                        if child is not None:
                            children[child] = time.monotonic()
                    finally:
                        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOPPING)
                    if child is not None:
                        say(f"step: process {child}")
                    last = time.monotonic()
                for pid, code, cpu in _reap(children):
                    say(f"step done: process {pid}, exit {code}, {cpu:.3f} s CPU")
                    last = time.monotonic()
                if _inode(sock_path) != bound:
                    reason = f"{sock_path}: gone (the session was moved or removed)"
                    break
                if not children and time.monotonic() - last > idle_timeout:
                    reason = f"idle for {idle_timeout:g} s"
                    break
        except KeyboardInterrupt:
            reason = "interrupted (Ctrl-C)"
        except _Stop:
            reason = "terminated (SIGTERM)"
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the steps under way finish first
        listener.close()
        if _inode(sock_path) == bound:
            with contextlib.suppress(OSError):
                os.unlink(sock_path)
        while children:
            try:
                pid, status, usage = os.wait4(-1, 0)
            except KeyboardInterrupt:
                continue  # a step under way writes its session; it finishes
            except ChildProcessError:
                break
            if pid in children:
                del children[pid]
                code, cpu = os.waitstatus_to_exitcode(status), usage.ru_utime + usage.ru_stime
                say(f"step done: process {pid}, exit {code}, {cpu:.3f} s CPU")
        return reason
    finally:
        signal.signal(signal.SIGTERM, previous)


def _reap(children: dict[int, float]) -> list[tuple[int, int, float]]:
    """The steps that have ended: (pid, exit code, CPU seconds the step's process used)."""
    done = []
    for pid in list(children):
        try:
            finished, status, usage = os.wait4(pid, os.WNOHANG)
        except ChildProcessError:
            finished, status, usage = pid, 0, None
        if finished:
            del children[pid]
            cpu = 0.0 if usage is None else usage.ru_utime + usage.ru_stime
            done.append((pid, os.waitstatus_to_exitcode(status), cpu))
    return done


def _receive_step(conn: socket.socket) -> tuple[dict | None, list[int]]:
    """The step request after a hello, and the descriptors passed with it."""
    data, fds, _, _ = socket.recv_fds(conn, 2**20, 3)
    while data and not data.endswith(b"\n") and len(data) < 2**24:
        block = conn.recv(2**20)
        if not block:
            break
        data += block
    import json

    try:
        request = json.loads(data) if data else None
    except ValueError:
        request = None
    return (request if isinstance(request, dict) else None), list(fds)


def _answer(conn, listener, lock_fd, hello, run_step) -> int | None:
    """Answer one connection: a hello, and when a step follows, fork the process that runs
    it (its pid); None when nothing was run."""
    fds: list[int] = []
    try:
        conn.settimeout(REQUEST_TIMEOUT_S)
        first = read_line(conn)
        if first is None or first.get("op") != "hello":
            return None
        send_line(conn, hello)
        request, fds = _receive_step(conn)
        if (
            request is None
            or request.get("op") != "step"
            or len(fds) != 3
            or not isinstance(request.get("argv"), list)
            or request["argv"][:2] != ["learn", "step"]
            or not all(isinstance(a, str) for a in request["argv"])
            or not isinstance(request.get("cwd"), str)
            or not isinstance(request.get("env"), dict)
            or not isinstance(request.get("umask"), int)
        ):
            return None
        conn.settimeout(None)
        sys.stdout.flush()  # nothing of the server's own output may reach the client's
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the step's own process: never returns
            try:
                _child(conn, fds, request, listener, lock_fd, run_step)
            finally:
                os._exit(1)
        return pid
    except OSError:
        return None
    finally:
        for fd in fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        conn.close()


def _std_streams() -> None:
    """sys.stdin, stdout and stderr on descriptors 0, 1 and 2 as Python opens them at start:
    stdout line-buffered on a terminal, stderr always."""
    encoding, errors = sys.stdout.encoding, sys.stdout.errors
    sys.stdin = io.TextIOWrapper(
        io.BufferedReader(io.FileIO(0, "r", closefd=False)), encoding=encoding, errors=errors
    )
    sys.stdout = io.TextIOWrapper(
        io.BufferedWriter(io.FileIO(1, "w", closefd=False)),
        encoding=encoding,
        errors=errors,
        line_buffering=os.isatty(1),
    )
    sys.stderr = io.TextIOWrapper(
        io.BufferedWriter(io.FileIO(2, "w", closefd=False)),
        encoding=encoding,
        errors="backslashreplace",
        line_buffering=True,
    )


def _watch(conn: socket.socket) -> None:
    """The client's Ctrl-C, passed on: a KeyboardInterrupt in the step, as a cold one."""
    try:
        message = read_line(conn)
    except OSError:
        return
    if message is not None and message.get("op") == "interrupt":
        os.kill(os.getpid(), signal.SIGINT)


def _child(conn, fds, request, listener, lock_fd, run_step) -> None:
    code = 1
    try:
        os.setpgid(0, 0)  # a Ctrl-C in the server's terminal is not this step's
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOPPING)  # blocked by the server's fork
        listener.close()
        os.close(lock_fd)  # the server's lock stays the server's
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
        _std_streams()
        os.chdir(request["cwd"])
        os.umask(request["umask"])
        os.environ.clear()
        os.environ.update({str(k): str(v) for k, v in request["env"].items()})
        threading.Thread(target=_watch, args=(conn,), daemon=True).start()
        code = run_step(list(request["argv"]))
    except BaseException as exc:  # noqa: BLE001 - the process ends here whatever happens
        with contextlib.suppress(BaseException):
            sys.stderr.write(f"error: the served step failed: {type(exc).__name__}: {exc}\n")
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a late Ctrl-C: the step has ended
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(BaseException):
                stream.flush()
        with contextlib.suppress(BaseException):
            send_line(conn, {"exit": int(code)})
        os._exit(int(code) & 0xFF)
