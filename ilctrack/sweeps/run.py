"""Run a sweep's points on Dask's ``distributed`` and write its folder.

By default the points run on a ``LocalCluster`` of worker processes on 127.0.0.1; given a
scheduler address, on that cluster unchanged. Workers need no shared disk: each point's
row comes back to the client, which stores it as it arrives (:class:`PointStore`) and
writes the table, the summary and the figures at the end.

A sweep folder::

    sweep.yaml       the sweep file as given
    base.yaml        the base config it named (the mapping, before any axis)
    manifest.json    the points: their keys and axis values, in order
    points/KEY.json  one row a finished point (KEY: the hash of its resolved config)
    sweep.parquet, sweep.csv, summary.md, convergence_map.png, criterion_vs_reality.png
                     written when every point has a row
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ilctrack.results.folders import candidates
from ilctrack.sweeps.spec import (
    ERROR,
    INVALID,
    WORKER_DIED,
    PointStore,
    Sweep,
    Task,
    axis_values,
    categorical_axes,
    complete_row,
    failed_row,
    numeric_axes,
    run_point,
    tasks,
)

TABLE_FILES = ("sweep.parquet", "sweep.csv", "summary.md")
FIGURE_FILES = {"map": "convergence_map.png", "criterion": "criterion_vs_reality.png"}

OnPoint = Callable[[dict[str, Any], int, int], None]  # (row, finished, total)


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_text(path: Path, text: str) -> None:
    _atomic_write(path, lambda tmp: tmp.write_text(text))


def new_sweep_folder(results_dir: Path, name: str) -> Path:
    """Claim ``results_dir/<YYYYmmdd-HHMMSS>-sweep-<name>`` (``-2``, ... when taken)."""
    results_dir.mkdir(parents=True, exist_ok=True)
    for candidate in candidates(results_dir, f"sweep-{name}", dt.datetime.now()):
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate
    raise AssertionError("unreachable")


class NotASweepFolder(ValueError):
    """``--resume DIR`` on a folder no sweep wrote (one line for the user)."""


def read_sweep_file(folder: Path) -> Path:
    """The sweep file a sweep folder keeps (for ``--resume DIR`` without SWEEP.yaml)."""
    path = Path(folder) / "sweep.yaml"
    if not (Path(folder) / "manifest.json").is_file() or not path.is_file():
        raise NotASweepFolder(f"{folder}: not a sweep folder (no manifest.json and sweep.yaml)")
    return path


def _manifest(sweep: Sweep, todo: list[Task]) -> dict[str, Any]:
    return {
        "name": sweep.name,
        "base": str(sweep.base_path),
        "axes": list(sweep.axes),
        "points": [{"key": t.key, "values": t.values} for t in todo],
    }


@dataclass(frozen=True)
class SweepOutcome:
    folder: Path
    rows: list[dict[str, Any]]  # one a point, in the sweep's order
    computed: int  # points run now (the others were stored already)
    reused: int  # points found in the store (a resume)
    written: list[Path]

    @property
    def statuses(self) -> dict[str, int]:
        return dict(Counter(row["status"] for row in self.rows))


class SchedulerUnreachable(ValueError):
    """``--scheduler ADDRESS`` that cannot be reached (one line for the user)."""


@contextlib.contextmanager
def dask_client(*, workers: int | None, scheduler: str | None):
    """A ``distributed.Client``: on the cluster at ``scheduler``, or on a new
    ``LocalCluster`` of ``workers`` single-threaded processes on 127.0.0.1."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise SchedulerUnreachable(f"--scheduler {scheduler}: cannot connect: {why}") from None
        try:
            yield client
        finally:
            client.close()
        return
    cluster = LocalCluster(
        n_workers=workers or os.cpu_count() or 1,
        threads_per_worker=1,  # the points are numpy/cvxpy work: one process per core
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",  # its HTTP server: loopback, any free port
        silence_logs=logging.CRITICAL,  # a closing cluster logs lost heartbeats
    )
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def run_sweep(
    sweep: Sweep,
    folder: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    on_point: OnPoint | None = None,
    figures: bool = True,
) -> SweepOutcome:
    """Run every point of ``sweep`` not stored in ``folder`` yet, store each row as it
    finishes, then write the table, the summary and the figures.

    A point that fails is a row with its status: ``invalid_config`` (on the client),
    ``error`` (it raised on its worker), ``worker_died`` (its worker died more often than
    ``distributed.scheduler.allowed-failures``; a resume runs it again). Ctrl-C stops the
    sweep (KeyboardInterrupt): what was stored stays, and ``--resume`` continues."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    store = PointStore(folder)
    all_tasks = tasks(sweep)
    _write_text(folder / "sweep.yaml", sweep.text)
    _write_text(folder / "base.yaml", yaml.safe_dump(sweep.base, sort_keys=False))
    _write_text(folder / "manifest.json", json.dumps(_manifest(sweep, all_tasks), indent=1))
    done = store.finished()
    reused = len({t.key for t in all_tasks if t.key in done})
    todo: dict[str, Task] = {}
    for task in all_tasks:
        if task.key in done or task.key in todo:
            continue
        if task.config is None:
            row = failed_row(task, INVALID, task.error)
            store.put(row)
            done[task.key] = row
        else:
            todo[task.key] = task
    total, finished = len({t.key for t in all_tasks}), len(done)
    if todo:
        finished = _compute(todo, store, done, workers, scheduler, on_point, finished, total)
    rows = [{**done[t.key], **axis_values(t.values)} for t in all_tasks]
    written = write_outputs(rows, folder, sweep, figures=figures)
    return SweepOutcome(folder, rows, len(todo), reused, written)


def _compute(todo, store, done, workers, scheduler, on_point, finished, total) -> int:
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    with dask_client(workers=workers, scheduler=scheduler) as client:
        # The key names the point: resubmitting a finished key would return its result.
        futures = {
            client.submit(run_point, task.config, key=f"ilctrack-point-{key}", pure=False): task
            for key, task in todo.items()
        }
        try:
            for future in as_completed(futures):
                task = futures[future]
                try:
                    row = complete_row(task, future.result())
                except KilledWorker as exc:
                    row = failed_row(task, WORKER_DIED, f"the worker running it died: {exc}")
                except Exception as exc:  # noqa: BLE001 - e.g. a result that cannot be read
                    row = failed_row(task, ERROR, f"{type(exc).__name__}: {exc}")
                store.put(row)
                done[task.key] = row
                finished += 1
                future.release()
                if on_point is not None:
                    on_point(row, finished, total)
        finally:
            for future in futures:
                if not future.done():
                    future.cancel()
    return finished


def write_outputs(rows, folder: Path, sweep: Sweep, *, figures: bool = True) -> list[Path]:
    """The table (parquet and csv), summary.md and the figures, each written atomically."""
    from ilctrack.sweeps.table import summary_markdown, write_csv, write_parquet

    written = []
    for name, write in (("sweep.parquet", write_parquet), ("sweep.csv", write_csv)):
        _atomic_write(folder / name, lambda tmp, write=write: write(rows, tmp))
        written.append(folder / name)
    _write_text(folder / "summary.md", summary_markdown(rows, sweep))
    written.append(folder / "summary.md")
    if figures:
        from ilctrack.sweeps.plots import plot_convergence_map, plot_criterion_vs_reality

        mismatch, groups = numeric_axes(sweep), categorical_axes(sweep)
        for key, fig in (
            ("map", plot_convergence_map(rows, mismatch, groups)),
            ("criterion", plot_criterion_vs_reality(rows)),
        ):
            path = folder / FIGURE_FILES[key]
            fig.tight_layout()
            _atomic_write(path, lambda tmp, fig=fig: fig.savefig(tmp, dpi=120, format="png"))
            written.append(path)
    return written
