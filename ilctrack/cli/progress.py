"""Progress of a run's trials and of a sweep's points, one helper for both: a rich bar on a
terminal, a plain line at least every HEARTBEAT_S seconds off one (a log file, CI), nothing
with ``-q``."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from ilctrack.cli.common import err
from ilctrack.core.textsafe import printable

if TYPE_CHECKING:
    from ilctrack.config.experiment import ExperimentConfig

# Off a terminal (a log file, CI), a plain progress line at least this often.
HEARTBEAT_S = 2.0

Tick = Callable[[int, str], None]  # (how many are done, what the last one said)


class PlainProgress:
    """Progress for a log: a line when the work starts, then at least every HEARTBEAT_S
    seconds (from a background thread, so a long trial shows the run is alive), with the
    elapsed time and an estimate of the rest, and a line at the end. ``unit`` names what
    is counted (``trial``, ``point``); ``detail`` is the last one's (``error 0.12``)."""

    def __init__(self, name: str, total: int, unit: str = "trial") -> None:
        self.name, self.total, self.unit = name, total, unit
        self.done, self.detail = 0, "-"
        self.start = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def line(self) -> str:
        elapsed = time.perf_counter() - self.start
        rest = ""
        if 0 < self.done < self.total:
            rest = f", at most {elapsed / self.done * (self.total - self.done):.0f} s left"
        return (
            f"{self.name}: {self.unit} {self.done}/{self.total}, {self.detail}, "
            f"{elapsed:.1f} s elapsed{rest}"
        )

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            err.print(self.line(), markup=False)

    def tick(self, done: int, detail: str) -> None:
        self.done, self.detail = done, detail

    def __enter__(self) -> PlainProgress:
        err.print(f"{self.name}: started, at most {self.total} {self.unit}s", markup=False)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        if exc[0] is None:
            elapsed = time.perf_counter() - self.start
            err.print(
                f"{self.name}: finished after {self.done} {self.unit}s, {self.detail}, "
                f"{elapsed:.1f} s",
                markup=False,
            )


@contextmanager
def progress(name: str, total: int, *, unit: str, quiet: bool) -> Iterator[Tick]:
    """A ``tick(done, detail)`` that shows how far the work is (see the module docstring)."""
    if quiet:
        yield lambda done, detail: None
        return
    if not err.is_terminal:
        with PlainProgress(name, total, unit) as plain:
            yield plain.tick
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    # No redirection of sys.stdout/stderr around the bar: the library prints nothing, and
    # a Ctrl-C inside Progress.__enter__ left sys.stderr swapped for a buffer that was never
    # flushed, losing the "interrupted" line (seen in the kill tests).
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[detail]}"),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        redirect_stdout=False,
        redirect_stderr=False,
    )
    with bar:
        task = bar.add_task(printable(name), total=total, detail="")
        yield lambda done, detail: bar.update(task, completed=done, detail=detail)


def _run_with_progress(cfg: ExperimentConfig, quiet: bool = False):
    """``run_experiment(cfg)`` with its trials shown."""
    from ilctrack.experiment.build import build_experiment
    from ilctrack.experiment.runner import run_experiment

    if quiet:
        return run_experiment(cfg)
    total = build_experiment(cfg).max_trials
    with progress(cfg.name, total, unit="trial", quiet=quiet) as tick:
        return run_experiment(cfg, on_trial=lambda k, e: tick(k + 1, f"error {e:.3g}"))


@contextmanager
def _sweep_progress(name: str, total: int, quiet: bool):
    """A callback ``(row, finished, total)`` that shows a sweep's finished points."""
    with progress(name, total, unit="point", quiet=quiet) as tick:
        yield lambda row, finished, total: tick(finished, str(row["status"]))
