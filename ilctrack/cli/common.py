"""What every command shares: the Typer app, the consoles, the option types, one-line failures,
config loading and the interrupt bookkeeping."""

from __future__ import annotations

import json
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

import ilctrack
from ilctrack.cli.codes import INTERRUPTED, INTERRUPTED_MESSAGE
from ilctrack.core.textsafe import printable

# The schema, the law registry, numpy and scipy load inside the commands that use them, so
# that `ilctrack --help` and a mistyped command answer at once.
if TYPE_CHECKING:
    from ilctrack.config.experiment import ExperimentConfig


app = typer.Typer(
    add_completion=True,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Trajectory tracking with MPC and iterative learning control under model mismatch.",
)


out = Console()


err = Console(stderr=True, highlight=False, soft_wrap=True)


Overrides = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a dotted config key: --set controller.tolerance=0.001"),
]


def _results_dir(value: str | Path) -> Path:
    if isinstance(value, Path):  # the default
        return value
    if not value.strip():
        raise typer.BadParameter("must name a folder (an empty path would be the working folder)")
    return Path(value)


ResultsDir = Annotated[
    Path,
    typer.Option("--results-dir", help="Where result folders are written.", parser=_results_dir),
]


Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress, no summary.")]


AsJson = Annotated[
    bool, typer.Option("--json", help="One JSON document on stdout; human text on stderr.")
]


def fail(message: str, code: int = 2) -> typer.Exit:
    err.print(f"error: {printable(message)}", markup=False)
    return typer.Exit(code)


def _emit_json(data) -> None:
    typer.echo(json.dumps(data, indent=2, allow_nan=False))


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ilctrack {ilctrack.__version__}")
        raise typer.Exit(0)


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """Trajectory tracking with MPC and iterative learning control under model mismatch."""
    from ilctrack.results import folders

    folders.forget_last()  # a new command: nothing written yet


def _interrupted() -> typer.Exit:
    """Say what a Ctrl-C left on disk: the folder this command was writing, if any."""
    from ilctrack.results.folders import last_folder

    folder = last_folder()
    state = folder.state if folder is not None else "new"
    if state == "published":
        message = f"interrupted: the result was written: {printable(str(folder.final))}"
    elif state in ("left", "claimed"):
        message = (
            f"interrupted: an incomplete folder was left: {printable(str(folder.tmp))} "
            "(marked INCOMPLETE; it can be deleted)"
        )
    else:
        message = INTERRUPTED_MESSAGE
    err.print(message, markup=False)
    _REPORTED.append(message)
    return typer.Exit(INTERRUPTED)


# What a Ctrl-C handler of a command has said. Typer turns a Ctrl-C that lands outside
# them (while it parses the arguments, before a command's guard) into a silent exit 130;
# main() then says the one line itself (nothing can have been written by then).
_REPORTED: list[str] = []


def _after_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was raised while a Ctrl-C was being handled: clean-up code that
    fails then hides the KeyboardInterrupt (numpy's savez closing its zip file mid-member
    raises ValueError, for one)."""
    seen = 0
    while exc is not None and seen < 20:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__context__, seen + 1
    return False


@contextmanager
def _exit_on_interrupt():
    """Ctrl-C inside: one line, exit 130, no traceback. Result folders clean up after
    themselves (AtomicFolder), so nothing was written."""
    try:
        yield
    except KeyboardInterrupt:
        raise _interrupted() from None
    except Exception as exc:
        if not _after_interrupt(exc):
            raise
        raise _interrupted() from None


def _load(
    path: str, overrides: list[str] | None, *, simulated: str | None = None
) -> ExperimentConfig:
    """The validated config at ``path``; ``simulated`` names a command that runs the actual
    plant, which a learning-only config (no ``plant``) cannot."""
    from ilctrack.config.load import ConfigError, load_config

    notes: list[str] = []
    try:
        cfg = load_config(path, overrides or [], notes=notes)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    for note in notes:  # what a change of controller.kind dropped
        err.print(f"note: {printable(note)}", markup=False)
    if simulated is not None and cfg.plant is None:
        raise fail(
            f"{path}: plant: {simulated} simulates the actual plant, and this config has none "
            "(a config without `plant` is for `ilctrack learn`)"
        )
    return cfg


def _check_writable(results_dir: Path) -> None:
    # A nameless temporary file (O_TMPFILE on Linux): two runs probing at once cannot
    # delete each other's probe, and a kill leaves nothing behind.
    try:
        results_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=results_dir):
            pass
    except OSError as exc:
        raise fail(f"--results-dir {results_dir}: cannot write there ({exc.strerror})") from None


def _first_line_of(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def _write_failed(exc: Exception, results_dir: Path, results: list) -> typer.Exit:
    """A result that could not be written: say why, and where the finished computation
    was kept instead (or how to retry). No folder that looks complete is left."""
    from ilctrack.results.run_folder import rescue_runs

    filename = getattr(exc, "filename", None)
    where = f": {filename}" if filename else ""
    done = ", ".join(
        f"{r.config.name} {r.status} after {len(r.error_history)} trials" for r in results
    )
    kept = rescue_runs(results)
    keep = (
        f"its config, metrics and trials were saved to {kept}"
        if kept is not None
        else "nothing could be kept; retry with --results-dir DIR on a writable disk"
    )
    message = (
        f"cannot write the result under {results_dir}: "
        f"{getattr(exc, 'strerror', None) or _first_line_of(exc)}{where}; "
        f"the computation finished ({done}): {keep}"
    )
    return fail(message, code=1)
