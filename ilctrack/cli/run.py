"""``ilctrack run``, ``compare``, ``figure`` and ``export``: experiments and their result
folders."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

from ilctrack.cli.codes import INTERRUPTED
from ilctrack.core.textsafe import printable

if TYPE_CHECKING:
    from rich.table import Table

from ilctrack.cli.common import (
    _REPORTED,
    AsJson,
    Overrides,
    Quiet,
    ResultsDir,
    _after_interrupt,
    _check_writable,
    _emit_json,
    _exit_on_interrupt,
    _load,
    _write_failed,
    app,
    err,
    fail,
    out,
)
from ilctrack.cli.progress import _run_with_progress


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
    from ilctrack.config.load import ConfigError, apply_overrides, validate
    from ilctrack.paper.configs import COMPARED, is_paper_setup, paper_config
    from ilctrack.plots.runs import save_figure
    from ilctrack.results.comparison import compare as compare_runs
    from ilctrack.results.comparison import input_text, sweep_table_rows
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
