"""``ilctrack sweep``: a base config over axes, on Dask."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ilctrack.cli.codes import INTERRUPTED
from ilctrack.cli.common import (
    _REPORTED,
    AsJson,
    Quiet,
    ResultsDir,
    _after_interrupt,
    _check_writable,
    _emit_json,
    app,
    err,
    fail,
    out,
)
from ilctrack.cli.progress import _sweep_progress
from ilctrack.core.textsafe import printable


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
    import importlib.util

    missing = [m for m in ("distributed", "pyarrow") if importlib.util.find_spec(m) is None]
    if missing:  # the optional extra (make installs it)
        raise fail(
            f"sweep needs {' and '.join(missing)}, the 'sweep' extra: pip install 'ilctrack[sweep]'"
        )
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
