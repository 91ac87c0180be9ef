"""The ``ilctrack`` command line. Commands parse arguments and call the library; each command
group is a module of this package (common, run, inspect, learn, sweep), registered on the
one Typer app by importing it here."""

from __future__ import annotations

import os
import sys

import typer

from ilctrack.cli.codes import INTERRUPTED, INTERRUPTED_MESSAGE

try:  # Typer >= 0.25 carries its own copy of click
    from typer._click.exceptions import UsageError
except ImportError:  # older Typer depends on click
    from click.exceptions import UsageError
import ilctrack.cli
from ilctrack.cli import learn  # registers its commands
from ilctrack.cli.common import _REPORTED, _interrupted, app, err

# The program started as `ilctrack learn ...` (ilctrack.cli.LEARN_ONLY, set by the program's
# start) needs no other command group: a step, which a machine waits for between two
# trials, does not import them. Every other use registers them all.
if not ilctrack.cli.LEARN_ONLY:
    from ilctrack.cli import (
        inspect,  # noqa: F401 - registers its commands
        run,  # noqa: F401 - registers its commands
        sweep,  # noqa: F401 - registers its commands
    )


def program() -> None:
    """The program (``ilctrack.__main__`` once this module is imported; a step of ``learn
    serve`` too): :func:`main`, and a Ctrl-C between its own guards (its clean-up, say) said
    in one line naming what was written."""
    try:
        main()
    except KeyboardInterrupt:
        folders = sys.modules.get("ilctrack.results.folders")
        folder = folders.last_folder() if folders is not None else None
        if folder is not None and folder.state == "published":
            sys.stderr.write(f"interrupted: the result was written: {folder.final}\n")
        else:
            sys.stderr.write(INTERRUPTED_MESSAGE + "\n")
        raise SystemExit(INTERRUPTED) from None


def served_step(argv: list[str]) -> int:
    """A step in the process ``learn serve`` forked (:mod:`ilctrack.sessions.server`): the
    program a cold ``ilctrack learn step`` runs, on ``argv``, and its exit code. The command
    line's modules are imported afresh, as a cold start imports them, so that their consoles
    look at this step's terminal (the client's), not the server's."""
    for name in [n for n in sys.modules if n == "ilctrack.cli" or n.startswith("ilctrack.cli.")]:
        del sys.modules[name]
    sys.argv = ["ilctrack", *argv]
    try:
        try:
            import ilctrack.cli

            ilctrack.cli.LEARN_ONLY = True  # as the program's start sets it for `learn`
            from ilctrack.cli import app as fresh
        except KeyboardInterrupt:
            sys.stderr.write(INTERRUPTED_MESSAGE + "\n")
            return INTERRUPTED
        fresh.program()
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            return exc.code or 0
        sys.stderr.write(f"{exc.code}\n")
        return 1
    return 0


learn.served_program = served_step  # what `learn serve` runs for each step


def main() -> None:
    """The program: Typer's own usage errors (an unknown option, a missing argument) get
    the same one line and exit code 2 as a bad config, not a boxed panel."""
    try:
        code = app(prog_name="ilctrack", standalone_mode=False)
    except UsageError as exc:
        # no message: no arguments at all, and the help has been shown already
        if exc.format_message():
            command = exc.ctx.command_path if exc.ctx is not None else "ilctrack"
            err.print(f"error: {exc.format_message()} (see: {command} --help)", markup=False)
        raise SystemExit(2) from None
    except typer.Abort:
        err.print(INTERRUPTED_MESSAGE, markup=False)
        raise SystemExit(INTERRUPTED) from None
    except KeyboardInterrupt:
        # a Ctrl-C outside every command's guard (a lazy import, Typer's own parsing):
        # the same one line, saying what is on disk
        raise SystemExit(_interrupted().exit_code) from None
    except OSError as exc:  # standard output on a full disk or a closed pipe
        _output_failed(exc)
    if code == INTERRUPTED and not _REPORTED:
        err.print(INTERRUPTED_MESSAGE, markup=False)
    try:
        sys.stdout.flush()
    except OSError as exc:
        _output_failed(exc)
    raise SystemExit(code if isinstance(code, int) else 0)


def _output_failed(exc: OSError) -> None:
    """One line on stderr; what was buffered for stdout is dropped so that Python's own
    flush at exit does not fail a second time."""
    from ilctrack.results.folders import last_folder

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    folder = last_folder()
    written = (
        f"; the result was written: {folder.final}"
        if folder is not None and folder.state == "published"
        else ""
    )
    err.print(
        f"error: cannot write to standard output: {exc.strerror or exc}{written}", markup=False
    )
    raise SystemExit(1) from None
