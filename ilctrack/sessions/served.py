"""The client side of ``ilctrack learn serve`` (:mod:`ilctrack.sessions.server`): find a live
step server of a session and hand it a ``learn step``. Standard library only: the program's
start (``ilctrack.__main__``) calls :func:`step_if_served` before it imports typer, pydantic
or numpy, so that a served step costs a bare Python start.

The protocol, one JSON line each way over the Unix domain socket ``SESSION/.serve.sock``:

1. ``{"op": "hello"}`` -> :func:`identity` of the server: the session's ``id``, its absolute
   ``folder``, the ilctrack source ``digest`` and the Python ``prefix`` it runs on, its
   ``pid``. The client goes on only when every one of them is its own (a session moved to
   another folder, a session replaced by another, an edited ilctrack, another virtual
   environment: all stepped cold), and only when the answer came within HELLO_TIMEOUT_S.
2. ``{"op": "step", "argv": [...], "cwd": ..., "env": {...}, "umask": ...}`` with the
   client's standard input, output and error passed along (``SCM_RIGHTS``): the server runs
   the very ``ilctrack learn step`` program on them, in a process forked from its warm one,
   and answers ``{"exit": CODE}`` once the step has written everything it writes. A Ctrl-C
   of the client is passed on as ``{"op": "interrupt"}``: the step then ends as a cold one
   stopped by Ctrl-C would.

``ILCTRACK_NO_SERVE=1`` in the environment: every step runs cold.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys

SOCKET_FILE = ".serve.sock"
SERVE_LOCK_FILE = ".serve.lock"  # held by the one server of a session, with its pid
HELLO_TIMEOUT_S = 0.5
PROTOCOL = 1
_PACKAGE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # .../ilctrack
# learn step's options: those that take a value, and flags (ilctrack.cli.learn.learn_step)
_VALUED = {"--measured", "--columns"}
_FLAGS = {"--resample", "--units-row", "--quiet", "-q", "--json"}


def available() -> bool:
    """Whether this platform can serve steps: Unix domain sockets, descriptor passing, fork."""
    return hasattr(socket, "AF_UNIX") and hasattr(socket, "send_fds") and hasattr(os, "fork")


def source_digest() -> str:
    """A digest of the ilctrack source this process runs: the path, size and modification
    time of every ``.py`` file of the package (an edit, a checkout or another install changes
    it), the Python version and prefix. Stat only: a few milliseconds."""
    entries = []
    for top, folders, files in os.walk(_PACKAGE):
        folders[:] = sorted(d for d in folders if d != "__pycache__")
        for name in sorted(files):
            if name.endswith(".py"):
                info = os.stat(os.path.join(top, name))
                entries.append(f"{os.path.join(top, name)}:{info.st_size}:{info.st_mtime_ns}")
    entries += [sys.version, sys.prefix]
    return hashlib.sha256("\n".join(entries).encode()).hexdigest()[:16]


def session_id(folder: str) -> str | None:
    """The ``id`` a session's ``session.json`` records (None: no such session, or one made
    before ids: then its first state file's recorded hash)."""
    try:
        with open(os.path.join(folder, "session.json"), encoding="utf-8") as handle:
            meta = json.load(handle)
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict):
        return None
    if isinstance(meta.get("id"), str):
        return meta["id"]
    files = meta.get("files")
    first = files.get("loop-000.npz") if isinstance(files, dict) else None
    return f"loop-000:{first}" if isinstance(first, str) else None


def identity(folder: str) -> dict:
    """What a server says of itself, and what a client expects of the server of ``folder``."""
    folder = os.path.realpath(folder)
    return {
        "protocol": PROTOCOL,
        "id": session_id(folder),
        "folder": folder,
        "digest": source_digest(),
        "prefix": sys.prefix,
    }


def connect(path: str, timeout: float | None) -> socket.socket:
    """A connected Unix socket to ``path``. A path longer than a socket address holds (some
    100 bytes) is reached from its folder (the working folder changed for the call only)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    try:
        if len(os.fsencode(path)) < 100:
            sock.connect(path)
        else:
            here = os.open(".", os.O_RDONLY)
            try:
                os.chdir(os.path.dirname(path))
                sock.connect(os.path.basename(path))
            finally:
                os.fchdir(here)
                os.close(here)
    except BaseException:
        sock.close()
        raise
    return sock


def read_line(sock: socket.socket, limit: int = 2**20) -> dict | None:
    """One JSON line from ``sock`` (None at the end of the stream or on a line that is not
    a JSON object)."""
    data = b""
    while not data.endswith(b"\n"):
        block = sock.recv(65536)
        if not block:
            return None
        data += block
        if len(data) > limit:
            return None
    try:
        value = json.loads(data)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def send_line(sock: socket.socket, value: dict, fds: list[int] | None = None) -> None:
    data = json.dumps(value).encode() + b"\n"
    if fds:
        sent = socket.send_fds(sock, [data], fds)
        data = data[sent:]
    sock.sendall(data)


def _hello(folder: str) -> tuple[socket.socket, dict] | None:
    """A connection to the live server of the session in ``folder`` and its hello, when it
    answers within HELLO_TIMEOUT_S and is that session's, here, on this ilctrack; else None
    (no server, a stale socket left by a killed one, or another's)."""
    if not available():
        return None
    expected = identity(folder)
    path = os.path.join(expected["folder"], SOCKET_FILE)
    try:
        sock = connect(path, HELLO_TIMEOUT_S)
    except OSError:  # no socket file, or nobody listening on it (a stale one)
        return None
    try:
        send_line(sock, {"op": "hello"})
        hello = read_line(sock)
    except OSError:
        hello = None
    if hello is None or any(hello.get(k) != v for k, v in expected.items()):
        sock.close()
        return None
    return sock, hello


def probe(folder: str) -> dict | None:
    """The hello of the live server of the session in ``folder`` (``pid`` among the rest),
    or None (see :func:`_hello`)."""
    found = _hello(folder)
    if found is None:
        return None
    found[0].close()
    return found[1]


def session_argument(argv: list[str]) -> str | None:
    """The session folder of ``learn step`` arguments ``argv`` (after ``learn step``), or
    None when they are not plainly those of a step (help, an unknown option, two folders):
    then the step runs cold and typer says what is wrong."""
    positional = []
    k = 0
    while k < len(argv):
        arg = argv[k]
        name = arg.split("=", 1)[0]
        if arg.startswith("-") and arg != "-":
            if name in _VALUED:
                k += 1 if "=" in arg else 2
                continue
            if arg in _FLAGS:
                k += 1
                continue
            return None
        positional.append(arg)
        k += 1
    if k > len(argv) or len(positional) != 1:
        return None
    return positional[0]


def step_if_served(argv: list[str]) -> int | None:
    """Run ``ilctrack learn step`` (``argv`` from ``learn``) on the live server of its session
    and return its exit code; None when no server serves that session (the caller then
    steps cold). The server's step writes to this process's own standard output and error,
    so the output is that of a cold step."""
    if os.environ.get("ILCTRACK_NO_SERVE") or not available() or argv[:2] != ["learn", "step"]:
        return None
    folder = session_argument(argv[2:])
    if folder is None or not os.path.exists(os.path.join(folder, SOCKET_FILE)):
        return None
    found = _hello(folder)
    if found is None:
        return None
    sock, hello = found
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        request = {
            "op": "step",
            "argv": argv,
            "cwd": os.getcwd(),
            "env": dict(os.environ),
            "umask": _umask(),
        }
        send_line(sock, request, [0, 1, 2])
        sock.settimeout(None)  # a step takes what it takes
    except OSError:
        sock.close()
        return None  # nothing was run: the step was not sent
    return _wait_for_exit(sock, hello)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _wait_for_exit(sock: socket.socket, hello: dict) -> int:
    """The served step's exit code; a Ctrl-C is passed on (a second one leaves at once)."""
    interrupted = False
    try:
        while True:
            try:
                answer = read_line(sock)
                break
            except KeyboardInterrupt:
                if interrupted:
                    sys.stderr.write("interrupted: the served step goes on; see learn status\n")
                    return 130
                interrupted = True
                try:
                    send_line(sock, {"op": "interrupt"})
                except OSError:
                    pass
            except OSError:
                answer = None
                break
    finally:
        sock.close()
    if answer is None or not isinstance(answer.get("exit"), int):
        sys.stderr.write(
            f"error: the step server (learn serve, pid {hello.get('pid')}) stopped before it "
            "answered; `ilctrack learn status` shows whether the step went through\n"
        )
        return 1
    return answer["exit"]
