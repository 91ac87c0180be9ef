"""Progress of trials and of sweep points: a rich bar on a terminal, a plain line at least
every HEARTBEAT_S seconds off one."""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from typing import TYPE_CHECKING

from ilctrack.core.textsafe import printable

if TYPE_CHECKING:
    from ilctrack.config.experiment import ExperimentConfig
from ilctrack.cli.common import err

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
