"""The ``ilctrack`` command line. Commands parse arguments and call the library."""

from __future__ import annotations

import json
import os
import re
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
from ilctrack.__main__ import INTERRUPTED, INTERRUPTED_MESSAGE

# The schema, the law registry, numpy and scipy load inside the commands that use them, so
# that `ilctrack --help` and a mistyped command answer at once.
if TYPE_CHECKING:
    from rich.table import Table

    from ilctrack.config import ExperimentConfig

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

# Control characters (C0, DEL, C1) and bidirectional overrides: a name, key or path that
# holds one must not reach the terminal raw (ESC [2J clears the screen).
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


def printable(text: str) -> str:
    """``text`` with every control character shown as an escape (\\x1b, \\n, \\u202e)."""
    return _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), text)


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
    from ilctrack import folders

    folders.forget_last()  # a new command: nothing written yet


def _interrupted() -> typer.Exit:
    """Say what a Ctrl-C left on disk: the folder this command was writing, if any."""
    from ilctrack.folders import last_folder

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


def _load(path: str, overrides: list[str] | None) -> ExperimentConfig:
    from ilctrack.load import ConfigError, load_config

    try:
        return load_config(path, overrides or [])
    except ConfigError as exc:
        raise fail(str(exc)) from None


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
    from ilctrack.build import build_experiment
    from ilctrack.runner import run_experiment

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


def _write_failed(exc: OSError, results_dir: Path, results: list) -> typer.Exit:
    """A result that could not be written: say why, and where the finished computation
    was kept instead (or how to retry). No folder that looks complete is left."""
    from ilctrack.results import rescue_runs

    where = f": {exc.filename}" if exc.filename else ""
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
        f"cannot write the result under {results_dir}: {exc.strerror or exc}{where}; "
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


def _summary(result) -> Table:
    from rich.table import Table

    """One run, a field a row (a row a run would cut the status short at 80 columns)."""
    params = result.config.controller
    final = f"{result.error_history[-1]:.4g}" if result.error_history else "n/a"
    table = Table(title=f"ilctrack: {result.config.name}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    rows = [
        ("controller", params.kind),
        ("status", result.status),
        ("iterations", "-" if result.iterations is None else str(result.iterations)),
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
) -> None:
    """Run one experiment and write its result folder (or, with --check, verify one)."""
    if check is not None:
        if config is not None or set_:
            raise fail("run --check DIR re-runs DIR/config.yaml as it is: no CONFIG, no --set")
        _check_folder(check, rtol=rtol, atol=atol, quiet=quiet)
        return
    if config is None:
        raise fail("run: missing argument CONFIG (or --check DIR)")
    with _exit_on_interrupt():
        from ilctrack.metrics import metrics
        from ilctrack.results import write_run

        cfg = _load(config, set_)
        _check_writable(results_dir)
        result = _run_with_progress(cfg, quiet)
        # Ctrl-C while writing: write_run removes its partial folder before this sees it.
        try:
            folder = write_run(result, results_dir)
        except OSError as exc:
            raise _write_failed(exc, results_dir, [result]) from None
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


# More differing values than this are counted, not listed.
MAX_LISTED = 30


def _check_folder(folder: Path, *, rtol: float, atol: float, quiet: bool) -> None:
    """``run --check DIR``. It writes no folder: it verifies a result, and a second copy of
    the same run would only be clutter (``run DIR/config.yaml`` makes one on purpose)."""
    from ilctrack.check import MISSING, NotAResultFolder, check_run, read_run_folder
    from ilctrack.results import VOLATILE_KEYS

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
    out.print(
        f"check {folder}: re-ran its config.yaml; compared metrics.json (all keys but "
        f"{', '.join(VOLATILE_KEYS)}) and trials.npz",
        markup=False,
        soft_wrap=True,
    )
    out.print(
        f"tolerance: |re-run - recorded| <= atol + rtol |recorded|, "
        f"rtol = {report.rtol:g}, atol = {report.atol:g}",
        markup=False,
        soft_wrap=True,
    )
    for d in report.provenance:
        out.print(
            f"info: {d.key}: recorded {shown(d.recorded)}, now {shown(d.rerun)} "
            "(other code; not a failure)",
            markup=False,
            soft_wrap=True,
        )
    for d in report.differences[:MAX_LISTED]:
        detail = f" ({d.detail})" if d.detail else ""
        out.print(
            f"DIFFERENT {d.key}: recorded {shown(d.recorded)}, re-run {shown(d.rerun)}{detail}",
            markup=False,
            soft_wrap=True,
        )
    if len(report.differences) > MAX_LISTED:
        out.print(f"... and {len(report.differences) - MAX_LISTED} more", markup=False)
    if report.identical:
        out.print("identical within tolerance", markup=False)
        raise typer.Exit(0)
    out.print(f"different: {len(report.differences)} value(s)", markup=False)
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
) -> None:
    """Run several experiments and print the paper's Table 1 with measured columns."""
    from ilctrack.compare import compare as compare_runs
    from ilctrack.load import ConfigError, apply_override, validate
    from ilctrack.paper import COMPARED, paper_config
    from ilctrack.plotting import save_figure
    from ilctrack.results import AtomicFolder, write_json, write_run

    if configs:
        cfgs = [_load(path, set_) for path in configs]
    else:
        cfgs = []
        for kind in COMPARED:
            data = paper_config(kind)
            try:
                for override in set_ or []:
                    apply_override(data, override)
                cfgs.append(validate(data, f"paper setup ({kind})"))
            except ConfigError as exc:
                raise fail(str(exc)) from None
    _check_writable(results_dir)
    with _exit_on_interrupt():
        comparison = compare_runs(cfgs, run=lambda cfg: _run_with_progress(cfg, quiet))
        folder = AtomicFolder(results_dir, "compare")
        # The runs go inside the compare folder, so one rename publishes all of them.
        try:
            with folder as tmp:
                runs = [write_run(result, tmp / "runs") for result in comparison.results]
                (tmp / "table.md").write_text(comparison.markdown())
                save_figure(comparison.plot(), tmp / "error_vs_iteration.png")
                summary = {"rows": comparison.rows, "runs": [p.name for p in runs]}
                write_json(tmp / "compare.json", summary)
        except OSError as exc:
            raise _write_failed(exc, results_dir, comparison.results) from None
    if as_json:
        _emit_json({"folder": str(folder.final), **summary})
    if quiet and not as_json:
        return
    from rich.table import Table

    table = Table(title="Table 1, measured")
    for column in (
        "controller",
        "model required",
        "paper",
        "measured",
        "final error",
        "plant trials",
    ):
        table.add_column(column, overflow="fold")
    for row in comparison.rows:
        final = "n/a" if row["final_error"] is None else f"{row['final_error']:.3g}"
        table.add_row(
            row["controller"],
            row["model_required"],
            row["paper_convergence"],
            row["convergence"],
            final,
            str(row["plant_trials"]),
        )
    human = err if as_json else out
    if not quiet:
        human.print(table)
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
) -> None:
    """Paper eq. 47: is ||I - G_actual G_nominal^-1|| < 1? Exit 0 if so (2-norm), 1 if
    not, 3 if it cannot be computed to a stated accuracy (ill-conditioned), 2 for a bad
    config."""
    from ilctrack.contraction import GUARANTEES, check_contraction, require_invertible_nominal

    cfg = _load(config, set_)
    try:
        require_invertible_nominal(cfg)  # eq. 47 needs G_nominal^{-1}
    except ValueError as exc:
        raise fail(f"{config}: {exc}") from None
    report = check_contraction(cfg)
    if as_json:
        _emit_json(report.to_dict())
    elif not quiet:
        from rich.table import Table

        table = Table(title="||I - G_actual G_nominal^-1||  (paper eq. 47)")
        table.add_column("measure")
        table.add_column("value", justify="right")
        table.add_column("what it guarantees")
        for key, figure in report.paper.items():
            table.add_row(key, _figure_text(figure), GUARANTEES[key])
        out.print(table)
        for key, figure in report.paper.items():
            if figure.value is None:
                err.print(f"{key}: {figure.status}: {printable(figure.reason)}", markup=False)
        if report.law_operator is not None:
            law = dict(report.law_operator.items())
            out.print(
                f"the {report.law} law itself, ||I - G_actual L||: "
                f"2-norm {_figure_text(law['norm_2'])}, "
                f"inf-norm {_figure_text(law['norm_inf'])}, "
                f"spectral radius {_figure_text(law['spectral_radius'])}"
            )
        if report.paper.norm_2 is None:
            verdict = "cannot be stated (the 2-norm is not computable to its accuracy)"
        else:
            verdict = "guaranteed" if report.guaranteed else "NOT guaranteed"
        out.print(f"monotonic convergence of ILC-QP in the 2-norm: {verdict}")
    raise typer.Exit(report.exit_code)


@app.command("validate")
def validate_cmd(
    config: Annotated[str, typer.Argument(help="Experiment config (YAML).")],
    set_: Overrides = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Check a config without running it, and say what a run will cost."""
    from ilctrack.build import build_experiment
    from ilctrack.load import ConfigError, load_config

    try:
        cfg = load_config(config, set_ or [])
    except ConfigError as exc:
        if as_json:
            _emit_json({"valid": False, "error": str(exc)})
        raise fail(str(exc)) from None
    experiment = build_experiment(cfg)
    report = {
        "valid": True,
        "controller": cfg.controller.kind,
        "N": cfg.steps,
        "nstates": cfg.plant.nstates,
        "ninputs": cfg.plant.ninputs,
        "noutputs": cfg.plant.noutputs,
        "max_trials": experiment.max_trials,
        "history_bytes": experiment.history_bytes(),
    }
    if as_json:
        _emit_json(report)
        return
    if quiet:
        return
    out.print(
        f"{printable(config)}: valid ({cfg.controller.kind}, N = {cfg.steps}, "
        f"{cfg.plant.nstates} states, {cfg.plant.ninputs} inputs, "
        f"{cfg.plant.noutputs} outputs; at most {experiment.max_trials} trials, "
        f"{report['history_bytes'] / 1e6:.2g} MB of trial history)",
        markup=False,
        soft_wrap=True,
    )


def _law_parameters(spec) -> list[dict]:
    """The fields of a law's config model: name, default, description."""
    out_fields = []
    for name, info in spec.config.model_fields.items():
        if name == "kind":
            continue
        default = None if info.is_required() else info.get_default(call_default_factory=True)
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
            "summary": spec.summary,
            "equation": spec.equation,
            "learning": spec.learning,
            "model_required": spec.model_required,
            "plant_access": spec.plant_access,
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
def schema(quiet: Quiet = False) -> None:
    """Print the JSON Schema of experiment configs (-q is accepted and changes nothing:
    the schema is the output)."""
    from ilctrack.config import ExperimentConfig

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
    from ilctrack.figures import FIGURES, make_figure

    if name not in FIGURES:
        raise fail(f"figure: unknown name {name!r}; one of {', '.join(FIGURES)}")
    cfgs = [_load(path, set_) for path in configs]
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
        out.print(f"written: {path}", markup=False)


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
    from ilctrack.folders import last_folder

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
