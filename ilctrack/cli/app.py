"""The ``ilctrack`` command line. Commands parse arguments and call the library."""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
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
    from rich.table import Table

    from ilctrack.config.experiment import ExperimentConfig

try:  # Typer >= 0.25 carries its own copy of click
    from typer._click.exceptions import UsageError
except ImportError:  # older Typer depends on click
    from click.exceptions import UsageError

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


# Off a terminal (a log file, CI), a plain progress line at least this often.
HEARTBEAT_S = 2.0


class _PlainProgress:
    """Progress for a log: a line when the run starts, then at least every HEARTBEAT_S
    seconds (from a background thread, so a long trial shows the run is alive), with
    elapsed time and an estimate of the rest."""

    def __init__(self, name: str, total: int) -> None:
        self.name, self.total = name, total
        self.done, self.error = 0, "-"
        self.start = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def line(self) -> str:
        elapsed = time.perf_counter() - self.start
        rest = ""
        if 0 < self.done < self.total:
            rest = f", at most {elapsed / self.done * (self.total - self.done):.0f} s left"
        return (
            f"{self.name}: trial {self.done}/{self.total}, error {self.error}, "
            f"{elapsed:.1f} s elapsed{rest}"
        )

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            err.print(self.line(), markup=False)

    def update(self, k: int, error: float) -> None:
        self.done, self.error = k + 1, f"{error:.3g}"

    def __enter__(self):
        err.print(f"{self.name}: started, at most {self.total} trials", markup=False)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        if exc[0] is None:
            elapsed = time.perf_counter() - self.start
            err.print(
                f"{self.name}: finished after {self.done} trials, error {self.error}, "
                f"{elapsed:.1f} s",
                markup=False,
            )


def _run_with_progress(cfg: ExperimentConfig, quiet: bool = False):
    from ilctrack.experiment.build import build_experiment
    from ilctrack.experiment.runner import run_experiment

    if quiet:
        return run_experiment(cfg)
    total = build_experiment(cfg).max_trials
    if not err.is_terminal:
        with _PlainProgress(cfg.name, total) as plain:
            return run_experiment(cfg, on_trial=plain.update)
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = [
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("error {task.fields[error]}"),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
    ]
    # No redirection of sys.stdout/stderr around the bar: the library prints nothing, and
    # a Ctrl-C inside Progress.__enter__ left sys.stderr swapped for a buffer that was never
    # flushed, losing the "interrupted" line (seen in the kill tests).
    progress = Progress(
        *columns, console=err, transient=True, redirect_stdout=False, redirect_stderr=False
    )
    with progress:
        task = progress.add_task(printable(cfg.name), total=total, error="-")
        result = run_experiment(
            cfg, on_trial=lambda k, e: progress.update(task, completed=k + 1, error=f"{e:.3g}")
        )
    return result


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


def _limit_warning(result) -> str | None:
    """A learning law that left input_limits: say so (it does not enforce them)."""
    from ilctrack.controllers import REGISTRY

    limits = result.config.input_limits
    if limits is None or not REGISTRY[result.config.controller.kind].learning:
        return None
    if not result.inputs.size:
        return None
    low, high = limits
    worst = float(max(low - result.inputs.min(), result.inputs.max() - high, 0.0))
    if worst <= 0:
        return None
    return (
        f"warning: the inputs left input_limits [{low:g}, {high:g}] by up to {worst:.3g}; "
        f"{result.config.controller.kind} does not enforce them"
    )


def _iterations_text(result) -> str:
    """What the run did, in updates: the count that reached tolerance, or why there is none."""
    from ilctrack.experiment.runner import RunStatus

    trials = len(result.error_history)
    updates = max(trials - 1, 0)

    def count(n: int, word: str) -> str:
        return f"{n} {word}{'' if n == 1 else 's'}"

    return {
        RunStatus.CONVERGED: f"{result.iterations} (updates to reach tolerance)",
        RunStatus.MAX_ITERATIONS: f"none: still above tolerance after "
        f"{count(updates, 'update')} (max_iterations)",
        RunStatus.COMPLETED: f"none: does not learn ({count(trials, 'planned trial')} ran)",
        RunStatus.DIVERGED: f"none: diverged after {count(updates, 'update')}",
        RunStatus.SOLVER_FAILED: f"none: a solve failed after {count(updates, 'update')}",
    }.get(result.status, str(result.status))


def _summary(result) -> Table:
    from rich.table import Table

    """One run, a field a row (a row a run would cut the status short at 80 columns)."""
    params = result.config.controller
    final = f"{result.error_history[-1]:.4g}" if result.error_history else "n/a"
    table = Table(title=f"ilctrack: {result.config.name}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    from ilctrack.controllers import REGISTRY

    label = REGISTRY[params.kind].label_for(params)
    rows = [
        ("controller", params.kind if label == params.kind else f"{params.kind} ({label})"),
        ("status", result.status),
        ("iterations", _iterations_text(result)),
        (f"final error ({params.norm}-norm)", f"{final} (tolerance {params.tolerance:g})"),
        ("plant trials", str(result.plant_trials)),
        ("wall time", f"{result.wall_time_s:.2f} s"),
    ]
    for field, value in rows:
        table.add_row(field, value)
    return table


@app.command()
def run(
    config: Annotated[
        str | None,
        typer.Argument(help="Experiment config (YAML). Not with --check.", show_default=False),
    ] = None,
    results_dir: ResultsDir = Path("results"),
    set_: Overrides = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
    check: Annotated[
        Path | None,
        typer.Option(
            "--check",
            metavar="DIR",
            help="Re-run the result folder DIR (its config.yaml) and compare with its "
            "metrics.json and trials.npz; writes nothing. Exit 0 when equal within "
            "tolerance, 1 when not, 2 when DIR is not a complete result folder.",
            show_default=False,
        ),
    ] = None,
    rtol: Annotated[
        float, typer.Option("--rtol", min=0.0, help="--check: relative tolerance for numbers.")
    ] = 1e-9,
    atol: Annotated[
        float, typer.Option("--atol", min=0.0, help="--check: absolute tolerance for numbers.")
    ] = 1e-12,
    compress: Annotated[
        bool,
        typer.Option(
            "--compress",
            help="Deflate trials.npz (about 0.6 of the size, about 30x the time to write). "
            "Default: stored uncompressed. Both read back the same.",
        ),
    ] = False,
) -> None:
    """Run one experiment and write its result folder (or, with --check, verify one)."""
    if check is not None:
        if config is not None or set_ or compress:
            raise fail(
                "run --check DIR re-runs DIR/config.yaml as it is: no CONFIG, no --set, "
                "no --compress"
            )
        _check_folder(check, rtol=rtol, atol=atol, quiet=quiet)
        return
    if config is None:
        raise fail("run: missing argument CONFIG (or --check DIR)")
    with _exit_on_interrupt():
        from ilctrack.results.metrics import metrics
        from ilctrack.results.run_folder import write_run

        cfg = _load(config, set_, simulated="run")
        _check_writable(results_dir)
        result = _run_with_progress(cfg, quiet)
        # Ctrl-C while writing: write_run removes its partial folder before this sees it.
        notes: list[str] = []
        try:
            folder = write_run(result, results_dir, compress=compress, warnings=notes)
        except OSError as exc:
            raise _write_failed(exc, results_dir, [result]) from None
        except Exception as exc:
            if _after_interrupt(exc):
                raise
            raise _write_failed(exc, results_dir, [result]) from None
        for note in notes:
            err.print(note, markup=False)
    try:
        human = err if as_json else out
        if not quiet:
            human.print(_summary(result))
            human.print(f"written: {printable(str(folder))}", markup=False)
        if result.message:
            err.print(f"{result.status}: {printable(result.message)}", markup=False)
        warning = _limit_warning(result)
        if warning:
            err.print(warning, markup=False)
        if as_json:
            _emit_json({"folder": str(folder), "metrics": metrics(result)})
    except KeyboardInterrupt:
        err.print(f"interrupted: the result was written: {folder}", markup=False)
        _REPORTED.append("written")
        raise typer.Exit(INTERRUPTED) from None


def _plain_printer(console: Console):
    """print(text) on ``console`` as plain text, every control character of a user's
    file or folder name written as an escape (ilctrack.core.textsafe)."""

    def say(text: str) -> None:
        console.print(printable(text), markup=False, soft_wrap=True, highlight=False)

    return say


# More differing values than this are counted, not listed.
MAX_LISTED = 30


def _check_folder(folder: Path, *, rtol: float, atol: float, quiet: bool) -> None:
    """``run --check DIR``. It writes no folder: it verifies a result, and a second copy of
    the same run would only be clutter (``run DIR/config.yaml`` makes one on purpose)."""
    from ilctrack.results.check import (
        MISSING,
        NotAResultFolder,
        check_run,
        read_run_folder,
        validate_tolerances,
    )
    from ilctrack.results.run_folder import VOLATILE_KEYS

    try:
        validate_tolerances(rtol, atol)
    except ValueError as exc:
        raise fail(str(exc)) from None

    def shown(value) -> str:
        text = MISSING if value == MISSING else json.dumps(value)
        return text if len(text) <= 70 else text[:67] + "..."

    with _exit_on_interrupt():
        try:
            recorded = read_run_folder(folder)
        except NotAResultFolder as exc:
            raise fail(str(exc)) from None
        cfg = _load(str(recorded.config_path), [])
        result = _run_with_progress(cfg, quiet)
        report = check_run(recorded, result, rtol=rtol, atol=atol)
    say = _plain_printer(out)
    say(
        f"check {folder}: re-ran its config.yaml; compared metrics.json (all keys but "
        f"{', '.join(VOLATILE_KEYS)}) and trials.npz",
    )
    say(
        f"tolerance: |re-run - recorded| <= atol + rtol |recorded|, "
        f"rtol = {report.rtol:g}, atol = {report.atol:g}",
    )
    for d in report.provenance:
        say(
            f"info: {d.key}: recorded {shown(d.recorded)}, now {shown(d.rerun)} "
            "(other code; not a failure)",
        )
    for d in report.differences[:MAX_LISTED]:
        detail = f" ({d.detail})" if d.detail else ""
        say(
            f"DIFFERENT {d.key}: recorded {shown(d.recorded)}, re-run {shown(d.rerun)}{detail}",
        )
    if len(report.differences) > MAX_LISTED:
        say(f"... and {len(report.differences) - MAX_LISTED} more")
    if report.identical:
        say("identical within tolerance")
        raise typer.Exit(0)
    say(f"different: {len(report.differences)} value(s)")
    raise typer.Exit(1)


@app.command()
def compare(
    configs: Annotated[
        list[str] | None, typer.Argument(help="Configs; none: the paper's four controllers.")
    ] = None,
    results_dir: ResultsDir = Path("results"),
    set_: Overrides = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
    run_figures: Annotated[
        bool,
        typer.Option(
            "--run-figures",
            help="Also draw each run's own figures in runs/ (three per run). Default: the "
            "comparison's figure only; every run's config, metrics and trials are kept.",
        ),
    ] = False,
    paper: Annotated[
        bool,
        typer.Option(
            "--paper",
            help="Show what the paper's Table 1 says beside each law (shown without it only "
            "when every config is the paper's setup: its plant, model, reference, limits).",
        ),
    ] = False,
    against: Annotated[
        str,
        typer.Option(
            "--against",
            help="x axis of error_vs_iteration.png: 'trial' (each law's trials) or "
            "'plant-trial' (trials on the plant, a model-free law's experiments included).",
        ),
    ] = "trial",
) -> None:
    """Run several experiments and print the paper's Table 1 with measured columns (or
    read the rows of sweep tables: a sweep folder, sweep.parquet or sweep.csv)."""
    from ilctrack.results.comparison import compare as compare_runs
    from ilctrack.results.comparison import input_text, sweep_table_rows
    from ilctrack.config.load import ConfigError, apply_overrides, validate
    from ilctrack.paper.configs import COMPARED, is_paper_setup, paper_config
    from ilctrack.plots.runs import save_figure
    from ilctrack.results.run_folder import AtomicFolder, write_json, write_run
    from ilctrack.sweeps.table import is_sweep_table

    if against not in ("trial", "plant-trial"):
        raise fail(f"--against: must be 'trial' or 'plant-trial', got {printable(against)!r}")
    tables = [path for path in configs or [] if is_sweep_table(path)]
    if tables and (len(tables) < len(configs) or set_):
        raise fail("compare: give configs or sweep tables, not both (and no --set on a table)")
    if tables:  # nothing to run: the rows were measured by the sweep
        from ilctrack.sweeps.table import BadTable

        try:
            rows = [row for path in tables for row in sweep_table_rows(path, paper=paper)]
        except BadTable as exc:
            raise fail(str(exc)) from None
        summary = {"rows": rows}
    elif configs:
        cfgs = [_load(path, set_, simulated="compare") for path in configs]
    else:
        cfgs = []
        for kind in COMPARED:
            data = paper_config(kind)
            try:
                for note in apply_overrides(data, set_ or []):
                    err.print(f"note: paper setup ({kind}): {printable(note)}", markup=False)
                cfgs.append(validate(data, f"paper setup ({kind})"))
            except ConfigError as exc:
                raise fail(str(exc)) from None
    folder = None
    if not tables:
        _check_writable(results_dir)
        with _exit_on_interrupt():
            paper = paper or all(is_paper_setup(cfg) for cfg in cfgs)
            comparison = compare_runs(
                cfgs, run=lambda cfg: _run_with_progress(cfg, quiet), paper=paper
            )
            folder = AtomicFolder(results_dir, "compare")
            # The runs go inside the compare folder, so one rename publishes all of them.
            try:
                with folder as tmp:
                    notes: list[str] = []
                    runs = [
                        write_run(result, tmp / "runs", figures=run_figures, warnings=notes)
                        for result in comparison.results
                    ]
                    for note in notes:
                        err.print(note, markup=False)
                    (tmp / "table.md").write_text(comparison.markdown())
                    figure = comparison.plot(against=against.replace("-", "_"))
                    save_figure(figure, tmp / "error_vs_iteration.png")
                    summary = {"rows": comparison.rows, "runs": [p.name for p in runs]}
                    write_json(tmp / "compare.json", summary)
            except OSError as exc:
                raise _write_failed(exc, results_dir, comparison.results) from None
            except Exception as exc:  # the figure or the table failed: keep the runs
                if _after_interrupt(exc):
                    raise
                raise _write_failed(exc, results_dir, comparison.results) from None
    if as_json:
        written = {} if folder is None else {"folder": str(folder.final)}
        _emit_json({**written, **summary})
    if quiet and not as_json:
        return
    from rich.table import Table
    from rich.text import Text

    table = Table(title="Table 1, measured")
    columns = ["controller", "model required", "paper", "measured", "final error"]
    columns += ["plant trials", "max |u| (violation)"]
    if not paper:  # the paper's column describes the paper's setup only
        columns.remove("paper")
    for column in columns:
        table.add_column(column, overflow="fold")
    for row in summary["rows"]:
        final = "n/a" if row["final_error"] is None else f"{row['final_error']:.3g}"
        cells = [row["controller"], row["model_required"], row.get("paper_convergence", "")]
        cells += [row["convergence"], final, str(row["plant_trials"]), input_text(row)]
        cells = cells if paper else cells[:2] + cells[3:]
        # Text, not markup, and escapes shown: a sweep table's names are the user's text
        table.add_row(*(Text(printable(str(cell))) for cell in cells))
    human = err if as_json else out
    if not quiet:
        human.print(table)
        if folder is not None:
            human.print(f"written: {printable(str(folder.final))}", markup=False)


def _figure_text(figure) -> str:
    if figure.value is None:
        return f"{figure.status}"
    return f"{figure.value:.6g}"


@app.command("check-contraction")
def check_contraction_cmd(
    config: Annotated[str, typer.Argument(help="Experiment config (YAML).")],
    as_json: AsJson = False,
    set_: Overrides = None,
    quiet: Quiet = False,
    plot: Annotated[
        str | None,
        typer.Option(
            "--plot",
            help="Write the frequency-domain criterion |Q (1 - e^{jw lead} L P)| against "
            "frequency, with the line at 1, to this image file (laws with a time-invariant L: "
            "ilc_pd, ilc_fir).",
        ),
    ] = None,
) -> None:
    """Does the configured law contract? Its own iteration operator (e_{k+1} = (I -
    G_actual L) e_k; ILC-QP: L = G_nominal^-1, the paper's eq. 47), with eq. 47 beside it.
    Exit 0 if its 2-norm is below 1 (monotonic convergence guaranteed), 1 if not, 3 if it
    cannot be computed to a stated accuracy, 4 if the law has no linear iteration operator
    (ilc_mf, ilc_constrained) or does not learn (mpc, dc, mpc_offset_free), 2 for a bad
    config."""
    from ilctrack.criterion.contraction import check_contraction, require_computable

    cfg = _load(config, set_, simulated="check-contraction")
    try:
        require_computable(cfg)  # eq. 47, where it is the law's own criterion, needs G_nominal^-1
    except ValueError as exc:
        raise fail(f"{config}: {exc}") from None
    report = check_contraction(cfg)
    if plot is not None and report.frequency is None:
        raise fail(
            f"--plot: {cfg.controller.kind} has no time-invariant learning filter L, so there "
            "is no frequency-domain criterion to draw (ilc_pd and ilc_fir have one)"
        )
    if as_json:
        _emit_json(report.to_dict())
    elif not quiet:
        _print_contraction(report)
    if plot is not None:
        from ilctrack.plots.contraction import plot_frequency_criterion

        figure = plot_frequency_criterion(
            report.frequency, title=f"{report.law}: frequency criterion"
        )
        try:
            figure.savefig(plot, dpi=120)
        except (OSError, ValueError) as exc:
            raise fail(f"--plot: cannot write {plot}: {exc}") from None
        if not quiet:
            err.print(f"written: {printable(plot)}", markup=False)
    raise typer.Exit(report.exit_code)


def _print_contraction(report) -> None:
    """The law's verdict and figures, then the paper's eq. 47 figures beside them."""
    from rich.table import Table

    from ilctrack.criterion.contraction import GUARANTEES

    closed = report.system == "closed_loop"
    name = report.law if report.learner is None else f"{report.law} ({report.learner})"
    if report.law_operator is not None:
        table = Table(title=f"the {name} law: ||{report.operator}||")
        table.add_column("measure")
        table.add_column("value", justify="right")
        table.add_column("what it guarantees")
        for key, figure in report.law_operator.items():
            table.add_row(key, _figure_text(figure), report.meaning[key])
        out.print(table)
        for key, figure in report.law_operator.items():
            if figure.value is None:
                err.print(f"{key}: {figure.status}: {printable(figure.reason)}", markup=False)
    paper = dict(report.paper.items())
    G = ("T_actual", "T_nominal") if closed else ("G_actual", "G_nominal")
    out.print(
        f"the paper's criterion (eq. 47{' on the closed loops' if closed else ''}), "
        f"||I - {G[0]} {G[1]}^-1||: "
        + ", ".join(
            f"{label} {_figure_text(paper[key])}"
            for key, label in (
                ("norm_2", "2-norm"),
                ("norm_inf", "inf-norm"),
                ("spectral_radius", "spectral radius"),
            )
        )
        + ("" if report.law_operator is not None else f" ({GUARANTEES['norm_2']})"),
        markup=False,
        soft_wrap=True,
    )
    if closed:
        out.print(
            "T: the lifted closed loop under the MPC, from the learned feedforward to y "
            "(T_actual on the plant, T_nominal on the nominal model)",
            markup=False,
        )
    if report.system == "linearisation":
        out.print(
            "G: the plant and the nominal model linearised along trial 0's input (a "
            "nonlinear model): a local statement, for small errors near that trajectory",
            markup=False,
        )
    if report.frequency is not None:
        import math

        from ilctrack.criterion.contraction import beside_one

        frequency = report.frequency
        peak = (
            f"{beside_one(frequency.peak)} at {frequency.peak_hz:.3g} Hz"
            if math.isfinite(frequency.peak)
            else "unbounded (a pole on the unit circle)"
        )
        out.print(
            f"frequency criterion, max over w of {frequency.operator}: {peak} "
            f"({'below' if frequency.satisfied else 'not below'} 1; {frequency.note})",
            markup=False,
            soft_wrap=True,
        )
    verdict = report.verdict
    text = {
        "guaranteed": "guaranteed",
        "not_guaranteed": "NOT guaranteed",
        "not_computable": "cannot be stated",
        "not_applicable": "not applicable",
    }[verdict.status]
    out.print(
        f"monotonic convergence of {name}: {text} ({printable(verdict.reason)})",
        markup=False,
        soft_wrap=True,
    )


@app.command("validate")
def validate_cmd(
    config: Annotated[str, typer.Argument(help="Experiment config (YAML).")],
    set_: Overrides = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Check a config without running it, and say what a run will cost."""
    from ilctrack.experiment.build import build_experiment
    from ilctrack.config.load import ConfigError, load_config

    notes: list[str] = []
    try:
        cfg = load_config(config, set_ or [], notes=notes)
    except ConfigError as exc:
        if as_json:
            _emit_json({"valid": False, "error": str(exc)})
        raise fail(str(exc)) from None
    for note in notes:  # what a change of controller.kind dropped
        err.print(f"note: {printable(note)}", markup=False)
    experiment = build_experiment(cfg)
    report = {
        "valid": True,
        "controller": cfg.controller.kind,
        "N": cfg.steps,
        "nstates": cfg.nominal.nstates,
        "ninputs": cfg.nominal.ninputs,
        "noutputs": cfg.nominal.noutputs,
        "max_trials": experiment.max_trials,
        "history_bytes": experiment.kept_history_bytes(),
        "keeps_every_trial": experiment.keep_all_trials,
        "not_checked": experiment.spec.doc.validation_note or None,
    }
    if as_json:
        _emit_json(report)
        return
    if quiet:
        return
    out.print(
        f"{printable(config)}: valid ({cfg.controller.kind}, N = {cfg.steps}, "
        f"{cfg.nominal.nstates} states, {cfg.nominal.ninputs} inputs, "
        f"{cfg.nominal.noutputs} outputs; at most {experiment.max_trials} trials, "
        f"{report['history_bytes'] / 1e6:.3g} MB of trial history"
        f"{'' if experiment.keep_all_trials else ': the first and last trials kept'})",
        markup=False,
        soft_wrap=True,
    )
    if experiment.spec.doc.validation_note:
        err.print(f"note: {experiment.spec.doc.validation_note}", markup=False, soft_wrap=True)


def _law_parameters(spec) -> list[dict]:
    """The fields of a law's config model: name, default, description."""
    from pydantic import ValidationError

    try:  # the defaults as a config dump writes them (its sections' own serializers)
        dumped = spec.config().model_dump(mode="json")
    except ValidationError:  # a law with a required field
        dumped = {}
    out_fields = []
    for name, info in spec.config.model_fields.items():
        if name == "kind":
            continue
        default = None if info.is_required() else info.get_default(call_default_factory=True)
        if hasattr(default, "model_dump"):  # a section (an observer, the inner MPC)
            default = dumped.get(name, default.model_dump(mode="json"))
        out_fields.append(
            {
                "name": name,
                "required": info.is_required(),
                "default": default,
                "description": info.description or "",
            }
        )
    return out_fields


@app.command()
def laws(as_json: AsJson = False, quiet: Quiet = False) -> None:
    """List every controller kind: its update law, what it needs of the plant, its parameters."""
    from ilctrack.controllers import REGISTRY

    data = [
        {
            "kind": spec.kind,
            "label": spec.label,
            "summary": spec.doc.summary,
            "equation": spec.doc.equation,
            "learning": spec.learning,
            "model_required": spec.doc.model_required,
            "plant_access": spec.doc.plant_access,
            "parameters": _law_parameters(spec),
        }
        for spec in REGISTRY.values()
    ]
    if as_json:
        _emit_json(data)
        return
    if quiet:
        return
    for law in data:
        out.print(f"[bold]{law['kind']}[/bold] ({law['label']}): {law['summary']}")
        out.print(f"  law:    {law['equation']}", markup=False, soft_wrap=True)
        out.print(f"  model:  {law['model_required']}", markup=False, soft_wrap=True)
        out.print(f"  plant:  {law['plant_access']}", markup=False, soft_wrap=True)
        params = ", ".join(
            p["name"] + ("" if p["required"] else f"={json.dumps(p['default'])}")
            for p in law["parameters"]
        )
        out.print(f"  params: {params}", markup=False, soft_wrap=True)


@app.command()
def schema(
    markdown: Annotated[
        bool, typer.Option("--markdown", help="The config reference as Markdown instead.")
    ] = False,
    quiet: Quiet = False,
) -> None:
    """Print the JSON Schema of experiment configs (-q is accepted and changes nothing:
    the schema is the output)."""
    if markdown:
        from ilctrack.config.reference_doc import config_reference_markdown

        typer.echo(config_reference_markdown(), nl=False)
        return
    from ilctrack.config.experiment import ExperimentConfig

    typer.echo(json.dumps(ExperimentConfig.model_json_schema(), indent=2))


@app.command()
def figure(
    name: Annotated[str, typer.Argument(help="fig3 | fig4 | fig5 | fig6 | fig7 | table1")],
    configs: Annotated[list[str], typer.Argument(help="The config(s) behind it.")],
    out_path: Annotated[Path, typer.Option("--out", help="File to write.")],
    set_: Overrides = None,
    quiet: Quiet = False,
) -> None:
    """Regenerate one figure or table of the paper (used by `make reproduce-paper`)."""
    from ilctrack.paper.figures import FIGURES, make_figure

    if name not in FIGURES:
        raise fail(f"figure: unknown name {name!r}; one of {', '.join(FIGURES)}")
    cfgs = [_load(path, set_, simulated="figure") for path in configs]
    try:
        written = make_figure(name, cfgs, out_path, run=lambda c: _run_with_progress(c, quiet))
    except ValueError as exc:
        raise fail(f"figure {name}: {exc}") from None
    except OSError as exc:
        why = exc.strerror or str(exc)
        if isinstance(exc, FileExistsError | NotADirectoryError):
            why = "a part of the path is a file, not a folder"
        where = f" ({exc.filename})" if exc.filename else ""
        raise fail(f"figure --out {out_path}: cannot write: {why}{where}", 1) from None
    for path in written if not quiet else ():
        out.print(f"written: {printable(str(path))}", markup=False)


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="A complete result folder.")],
    csv: Annotated[bool, typer.Option("--csv", help="One CSV file per trial.")] = True,
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="Where to write; default RUN_DIR/csv.")
    ] = None,
    quiet: Quiet = False,
) -> None:
    """Write a run's trials as CSV: trial-NNN.csv with t_u, the inputs, t_y, the outputs and
    the reference (names from the config's signals)."""
    from ilctrack.results.check import NotAResultFolder, read_run_folder
    from ilctrack.results.export import ExportRefused, plan_export, write_export

    try:
        recorded = read_run_folder(run_dir)
    except NotAResultFolder as exc:
        raise fail(str(exc)) from None
    cfg = _load(str(recorded.config_path), [])
    target = out_dir if out_dir is not None else run_dir / "csv"
    try:
        plan = plan_export(cfg, recorded.arrays, recorded.metrics, run_dir)
    except ExportRefused as exc:
        raise fail(str(exc)) from None
    try:
        with _exit_on_interrupt():  # the partial folder is gone: "no result written" holds
            written = write_export(cfg, recorded.arrays, plan, target)
    except ExportRefused as exc:
        raise fail(str(exc)) from None
    except OSError as exc:
        raise fail(f"export --out {target}: cannot write: {exc.strerror or exc}", 1) from None
    if not quiet:
        out.print(f"written: {len(written)} trials to {printable(str(target))}", markup=False)


learn_app = typer.Typer(
    no_args_is_help=True,
    help="Learn on a real machine: issue inputs as CSV files, read the measured trials back.",
)
app.add_typer(learn_app, name="learn")

_REQUEST_TEXT = {
    "trial": "the next learning trial",
    "time_reversed_error": "an extra trial for the adjoint: apply this input (the last error, "
    "time-reversed) as it is",
    "zero_input": "an extra trial with zero input, to measure the free response",
    "gradient_direction": "an extra trial along the gradient direction, to check the step "
    "before it is taken",
}


def _say_next(issued, as_json: bool, quiet: bool, extra: dict | None = None) -> None:
    what = _REQUEST_TEXT.get(issued.kind, issued.kind)
    folder = issued.path.parent
    data = {"next": str(issued.path), "kind": issued.kind, "trial": issued.trial, **(extra or {})}
    if as_json:
        _emit_json(data)
    elif not quiet:
        out.print(
            f"next: apply {printable(str(issued.path))} ({what}; trial {issued.trial}); then "
            f"ilctrack learn step {printable(str(folder))} --measured FILE",
            markup=False,
            soft_wrap=True,
        )


@learn_app.command("init")
def learn_init(
    config: Annotated[str, typer.Argument(help="Experiment config (YAML); plant optional.")],
    session: Annotated[Path, typer.Option("--session", help="New folder for the session.")],
    clip: Annotated[
        bool, typer.Option("--clip", help="Clip issued inputs to input_limits (else refuse).")
    ] = False,
    set_: Overrides = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Start a learning session: write the first input to apply. The files the config
    refers to are copied into the session, so that it can be moved."""
    from ilctrack.sessions import portable
    from ilctrack.sessions import session as sessions

    cfg = _load(config, set_)
    try:
        issued, warnings = portable.start(cfg, session, clip=clip)
    except (sessions.SessionError, OSError) as exc:
        raise fail(str(exc)) from None
    for warning in warnings:
        err.print(warning, markup=False)
    _say_next(issued, as_json, quiet)


@learn_app.command("step")
def learn_step(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    measured: Annotated[Path, typer.Option("--measured", help="The measured trial (CSV).")],
    resample: Annotated[
        bool, typer.Option("--resample", help="Interpolate a trial sampled at other times.")
    ] = False,
    columns: Annotated[
        str | None,
        typer.Option(
            "--columns",
            help="Read outputs from columns named otherwise: x=pos_x,y=pos_y (t=time too); "
            "kept in the session for the next steps.",
        ),
    ] = None,
    units_row: Annotated[
        bool, typer.Option("--units-row", help="The row after the header holds units.")
    ] = False,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Read the measured answer to the last issued file; write the next one."""
    from ilctrack.core.csvio import parse_column_map
    from ilctrack.sessions import guard
    from ilctrack.sessions import session as sessions

    try:
        column_map = None if columns is None else parse_column_map(columns)
    except ValueError as exc:
        raise fail(str(exc)) from None
    with _exit_on_interrupt():
        try:
            with guard.locked(session):  # one step at a time (issue 22, item 3)
                issued, size, warnings = sessions.step(
                    session, measured, resample=resample, columns=column_map, units_row=units_row
                )
                _, meta = sessions.load(session)
        except sessions.SessionError as exc:
            raise fail(guard.explain_answered(session, exc)) from None
        except OSError as exc:
            raise fail(str(exc)) from None
    for warning in warnings:
        err.print(printable(warning), markup=False)
    if size is not None and not quiet and not as_json:
        out.print(f"measured trial {len(meta['errors']) - 1}: error {size:.4g}", markup=False)
    if issued is None:
        _say_stopped(session, meta, as_json, quiet, {"error": size})
        return
    _say_next(issued, as_json, quiet, {"error": size, "status": None})


def _say_stopped(folder: Path, meta: dict, as_json: bool, quiet: bool, extra: dict) -> None:
    """A session that issues nothing more: it stopped (converged, diverged, ...) or holds
    its next input back at the input limits."""
    data = {"next": None, "status": meta.get("status"), "message": meta.get("message"),
            "held": meta.get("held"), **extra}
    if as_json:
        _emit_json(data)
        return
    if quiet:
        return
    if meta.get("held"):
        out.print(f"held: {printable(meta['held'])}: nothing issued", markup=False)
    else:
        why = f": {printable(meta['message'])}" if meta.get("message") else ""
        out.print(f"session {meta.get('status')}{why}; nothing more to apply", markup=False)


@learn_app.command("go-on")
def learn_go_on(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    clip: Annotated[
        bool, typer.Option("--clip", help="Issue the held input clipped to the limits.")
    ] = False,
    limits: Annotated[
        str | None,
        typer.Option("--limits", help="New input limits LOW,HIGH for the held input and after."),
    ] = None,
    trials: Annotated[
        int | None, typer.Option("--trials", help="After a stop: run this many more trials.")
    ] = None,
    note: Annotated[str, typer.Option("--note", help="Why; recorded in the session.")] = "",
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Go on where the session waits for a person: an input held back at the limits
    (--clip, --limits) or a session that stopped (--trials N); recorded in session.json."""
    from ilctrack.sessions import guard
    from ilctrack.sessions import session as sessions

    bounds = None
    if limits is not None:
        try:
            low, high = (float(v) for v in limits.split(","))
            if not (low < high) or not all(map(lambda v: abs(v) < float("inf"), (low, high))):
                raise ValueError
        except ValueError:
            raise fail(f"--limits: expected LOW,HIGH with LOW < HIGH, got {limits!r}") from None
        bounds = (low, high)
    with _exit_on_interrupt():
        try:
            with guard.locked(session):
                issued, warnings = sessions.go_on(
                    session, clip=clip, limits=bounds, trials=trials, note=note
                )
                _, meta = sessions.load(session)
        except (sessions.SessionError, OSError) as exc:
            raise fail(str(exc)) from None
    for warning in warnings:
        err.print(printable(warning), markup=False)
    if issued is None:
        _say_stopped(session, meta, as_json, quiet, {})
        return
    _say_next(issued, as_json, quiet, {"status": None})


@learn_app.command("status")
def learn_status(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """The error of every measured trial, the status, the files issued, accepted and
    pending, the final input; draws progress.png (the errors with their unit and the
    tolerance, the last measured output against the reference)."""
    from ilctrack.plots.runs import save_figure
    from ilctrack.sessions import guard
    from ilctrack.sessions import session as sessions

    try:
        cfg, meta = sessions.load(session)
        guard.verify(session, meta)  # every file, the measured copies too
        errors = [float(x) for x in meta["errors"]]  # a non-finite one is stored by name
        final = sessions.final_input(session, cfg, meta) if errors else None
        save_figure(sessions.progress_figure(cfg, session, meta), session / "progress.png")
    except (sessions.SessionError, OSError) as exc:
        raise fail(str(exc)) from None
    pending = meta.get("pending")
    files = sessions.session_files(session, meta)
    data = {
        "law": meta["law"],
        "errors": meta["errors"],
        "tolerance": cfg.controller.tolerance,
        "norm": cfg.controller.norm,
        "status": meta.get("status"),  # converged, diverged, max_iterations; None: learning
        "converged": meta.get("status") == "converged",
        "message": meta.get("message") or None,
        "held": meta.get("held"),
        "next": None if pending is None else str(session / pending["file"]),
        "next_kind": None if pending is None else pending["kind"],
        "files": files,
        "final_input": None if final is None else final.file,
        "final_trial": None if final is None else final.trial,
        "progress": str(session / "progress.png"),
    }
    if as_json:
        _emit_json(data)
        return
    if quiet:
        return
    out.print(
        f"session {printable(str(session))}: {printable(meta['law'])} ({cfg.name})", markup=False
    )
    for k, size in enumerate(errors):
        flag = " (below tolerance)" if size < cfg.controller.tolerance else ""
        out.print(f"  trial {k}: {cfg.controller.norm}-norm error {size:.4g}{flag}", markup=False)
    if data["next"] is not None:
        out.print(f"next: {printable(data['next'])} ({printable(data['next_kind'])})", markup=False)
    elif data["held"]:
        out.print(f"held: {printable(data['held'])}: nothing issued", markup=False)
    else:
        why = f": {printable(data['message'])}" if data["message"] else ""
        out.print(f"status: {data['status']}{why}; nothing more to apply", markup=False)
    out.print(f"issued: {_listed(files['issued'])}", markup=False, soft_wrap=True)
    out.print(f"accepted: {_listed(files['accepted'])}", markup=False, soft_wrap=True)
    out.print(f"pending: {printable(files['pending'] or 'nothing')}", markup=False)
    if final is not None:
        keep = "keep on the machine" if data["status"] else "best so far"
        out.print(
            f"final input ({keep}): {final.file} (trial {final.trial}, error {final.error:.4g}); "
            f"ilctrack learn export {printable(str(session))} writes it",
            markup=False,
            soft_wrap=True,
        )
    out.print(f"drawn: {printable(data['progress'])}", markup=False)


def _listed(names: list[str]) -> str:
    if not names:
        return "none"
    shown = names if len(names) <= 6 else [*names[:3], "...", *names[-2:]]
    return f"{len(names)}: " + printable(", ".join(shown))


@learn_app.command("export")
def learn_export(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    out_file: Annotated[
        Path | None,
        typer.Option("--out", help="Where to write; default SESSION/final-input.csv."),
    ] = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Write the final learned input (the measured trial with the smallest error: the last
    one once converged) with its times as CSV: t, then one column per input."""
    from ilctrack.core.csvio import write_atomic
    from ilctrack.sessions import session as sessions

    target = out_file if out_file is not None else session / "final-input.csv"
    try:
        cfg, meta = sessions.load(session)
        final = sessions.final_input(session, cfg, meta)
        text = sessions.final_input_text(cfg, meta, final)
    except (sessions.SessionError, OSError) as exc:
        raise fail(str(exc)) from None
    try:
        write_atomic(target, text)
    except OSError as exc:
        raise fail(f"learn export --out {target}: cannot write: {exc.strerror or exc}", 1) from None
    data = {"written": str(target), "file": final.file, "trial": final.trial,
            "error": final.error, "status": meta.get("status")}
    if as_json:
        _emit_json(data)
    elif not quiet:
        out.print(
            f"written: {printable(str(target))} ({final.file}, trial {final.trial}, error "
            f"{final.error:.4g}; session {meta.get('status') or 'still learning'})",
            markup=False,
            soft_wrap=True,
        )


class _PlainPointProgress:
    """Sweep progress for a log: a line every HEARTBEAT_S seconds at most often, and at
    the end."""

    def __init__(self, name: str) -> None:
        self.name, self.last = name, 0.0
        self.start = time.perf_counter()

    def update(self, row: dict, finished: int, total: int) -> None:
        now = time.perf_counter()
        if now - self.last >= HEARTBEAT_S or finished == total:
            self.last = now
            err.print(
                f"{self.name}: point {finished}/{total} ({row['status']}), "
                f"{now - self.start:.1f} s elapsed",
                markup=False,
            )


@contextmanager
def _sweep_progress(name: str, total: int, quiet: bool):
    """A callback (row, finished, total) that shows finished points: a rich bar on a
    terminal, a plain line off one, nothing with -q."""
    if quiet:
        yield None
        return
    if not err.is_terminal:
        err.print(f"{name}: {total} points, starting", markup=False)
        yield _PlainPointProgress(name).update
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("points"),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        redirect_stdout=False,
        redirect_stderr=False,
    )
    with progress:
        task = progress.add_task(printable(name), total=total)
        yield lambda row, finished, total: progress.update(task, completed=finished, total=total)


@app.command()
def sweep(
    sweep_file: Annotated[
        str | None,
        typer.Argument(
            metavar="SWEEP.yaml",
            help="Sweep file: a base config and axes over dotted keys. Optional with "
            "--resume (the folder keeps its sweep.yaml).",
            show_default=False,
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers", min=1, help="Worker processes of the local cluster (default: cores)."
        ),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            metavar="ADDRESS",
            help="Run on an existing Dask cluster (tcp://host:port) instead of a local one.",
        ),
    ] = None,
    results_dir: ResultsDir = Path("results"),
    resume: Annotated[
        Path | None,
        typer.Option(
            "--resume",
            metavar="DIR",
            help="Continue the sweep folder DIR: run only the points it has no row for.",
            show_default=False,
        ),
    ] = None,
    worker_timeout: Annotated[
        float,
        typer.Option(
            "--worker-timeout",
            min=0.1,
            max=86400,
            metavar="SECONDS",
            help="With --scheduler: how long to wait for a worker to join.",
        ),
    ] = 60.0,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Run a config over a grid or random draws of dotted keys, on Dask, into one table
    (sweep.parquet, sweep.csv), summary.md and the convergence-map figures."""
    from ilctrack.sweeps.run import (
        ClusterFailed,
        NotASweepFolder,
        SchedulerUnreachable,
        SweepMismatch,
        SweepProgress,
        new_sweep_folder,
        read_sweep_file,
        run_sweep,
        stored_name,
    )
    from ilctrack.sweeps.spec import CorruptPoint, load_sweep, versions_text

    if workers is not None and scheduler is not None:
        raise fail("sweep: --workers is for the local cluster; not with --scheduler")
    if sweep_file is None and resume is None:
        raise fail("sweep: missing argument SWEEP.yaml (or --resume DIR)")
    try:
        kept_file = read_sweep_file(resume) if resume is not None else None
    except NotASweepFolder as exc:
        raise fail(f"--resume {exc}") from None
    from ilctrack.config.load import ConfigError

    try:
        spec = load_sweep(sweep_file if sweep_file is not None else kept_file)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    if sweep_file is None and resume is not None:  # the kept sweep.yaml: keep its name too
        import dataclasses

        spec = dataclasses.replace(spec, name=stored_name(resume) or spec.name)
    if resume is not None:
        folder = resume
    else:
        _check_writable(results_dir)
        folder = new_sweep_folder(results_dir, spec.name)
    # Not _exit_on_interrupt: a Ctrl-C keeps every finished point, and says how to resume.
    progress = SweepProgress()

    def interrupted() -> typer.Exit:
        where = printable(str(folder))
        if progress.tables:
            message = (
                f"interrupted: every point and the table are written in {where} "
                f"(a figure may be missing: ilctrack sweep --resume {where} draws them)"
            )
        else:
            message = (
                f"interrupted: finished points are kept in {where}; no table written; "
                f"continue with: ilctrack sweep --resume {where}"
            )
        err.print(message, markup=False)
        _REPORTED.append(message)  # main() adds no "no result written" after it
        return typer.Exit(INTERRUPTED)

    try:
        with _sweep_progress(spec.name, len(spec.points), quiet or as_json) as on_point:
            outcome = run_sweep(
                spec,
                folder,
                workers=workers,
                scheduler=scheduler,
                on_point=on_point,
                worker_timeout=worker_timeout,
                progress=progress,
            )
    except KeyboardInterrupt:
        raise interrupted() from None
    except (SchedulerUnreachable, ClusterFailed) as exc:
        _forget_new_folder(folder, resume)
        raise fail(str(exc), 1) from None
    except (SweepMismatch, CorruptPoint) as exc:
        _forget_new_folder(folder, resume)
        raise fail(str(exc)) from None
    except Exception as exc:
        if _after_interrupt(exc):  # clean-up that failed while a Ctrl-C was handled
            raise interrupted() from None
        if isinstance(exc, OSError):
            raise fail(f"sweep: cannot write under {folder}: {exc.strerror or exc}", 1) from None
        raise
    mixed = versions_text(outcome.rows)
    if mixed:
        err.print(f"note: {printable(mixed)}", markup=False)
    statuses = ", ".join(f"{n} {s}" for s, n in sorted(outcome.statuses.items()))
    if as_json:
        _emit_json(
            {
                "folder": str(outcome.folder),
                "points": len(outcome.rows),
                "computed": outcome.computed,
                "reused": outcome.reused,
                "statuses": outcome.statuses,
                "files": [p.name for p in outcome.written],
            }
        )
    elif not quiet:
        out.print(
            f"{printable(spec.name)}: {len(outcome.rows)} points ({statuses}); "
            f"{outcome.computed} computed, {outcome.reused} reused",
            markup=False,
            soft_wrap=True,
        )
        out.print(f"written: {printable(str(outcome.folder))}", markup=False)


def _forget_new_folder(folder: Path, resume: Path | None) -> None:
    """Remove the sweep folder this command made when nothing was computed into it (the
    scheduler could not be reached): a new folder only, never one given to --resume."""
    if resume is not None:
        return
    import shutil

    points = folder / "points"
    if not points.is_dir() or not any(points.glob("[!.]*.json")):
        shutil.rmtree(folder, ignore_errors=True)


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
