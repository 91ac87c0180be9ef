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
import hashlib
import json
import logging
import math
import os
import threading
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
    read_bounded,
    run_points,
    tasks,
)

TABLE_FILES = ("sweep.parquet", "sweep.csv", "summary.md")
FIGURE_FILES = {"map": "convergence_map.png", "criterion": "criterion_vs_reality.png"}

OnPoint = Callable[[dict[str, Any], int, int], None]  # (row, finished, total)


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    from ilctrack.core.files import replace_atomic

    replace_atomic(path, write)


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


def spec_hash(sweep: Sweep, todo: list[Task]) -> str:
    """SHA-256 of what makes the sweep: its axes and every point's key (the hash of its
    resolved config) and axis values. Two sweep files with the same points have the same
    hash whatever their layout or name; another base, axis or value changes it."""
    text = json.dumps(
        {
            "axes": list(sweep.axes),
            "points": [[t.key, t.values] for t in todo],
        },
        sort_keys=True,
        separators=(",", ":"),
        default=str,
    )
    return hashlib.sha256(text.encode()).hexdigest()


def _manifest(sweep: Sweep, todo: list[Task]) -> dict[str, Any]:
    return {
        "name": sweep.name,
        "base": str(sweep.base_path),
        "axes": list(sweep.axes),
        "spec_sha256": spec_hash(sweep, todo),
        "points": [{"key": t.key, "values": t.values} for t in todo],
    }


class SweepMismatch(ValueError):
    """``--resume DIR`` with a sweep that is not the one DIR holds, or a DIR whose
    manifest is not what ilctrack wrote (one line for the user)."""


MAX_MANIFEST_BYTES = 64 << 20  # 100,000 points of a few axes each: ~20 MB


def stored_name(folder: Path) -> str | None:
    """The name a sweep folder's manifest records (None when it cannot be read: then
    :func:`check_resume` says why)."""
    try:
        stored = json.loads(read_bounded(Path(folder) / "manifest.json", MAX_MANIFEST_BYTES))
    except (OSError, ValueError, RecursionError):
        return None
    name = stored.get("name") if isinstance(stored, dict) else None
    return name if isinstance(name, str) else None


def check_resume(folder: Path, manifest: dict[str, Any]) -> None:
    """Refuse (SweepMismatch) to resume ``folder`` with a sweep other than the one it
    holds: its stored ``spec_sha256`` must be the new sweep's. Run before anything in the
    folder is written, so a refused resume changes nothing."""
    path = Path(folder) / "manifest.json"
    if not path.exists():
        return  # a new folder
    try:
        stored = json.loads(read_bounded(path, MAX_MANIFEST_BYTES).decode("utf-8"))
    except OSError as exc:
        raise SweepMismatch(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, RecursionError):
        raise SweepMismatch(f"{path}: not JSON text; not a manifest ilctrack wrote") from None
    except ValueError as exc:  # read_bounded's, and json's (a JSONDecodeError)
        why = "not JSON text" if isinstance(exc, json.JSONDecodeError) else str(exc)
        raise SweepMismatch(f"{path}: {why}; not a manifest ilctrack wrote") from None
    if not isinstance(stored, dict) or not isinstance(stored.get("points"), list):
        raise SweepMismatch(f"{path}: not a manifest ilctrack wrote (no list of points)")
    old = stored.get("spec_sha256")
    if old is None:  # a folder of an ilctrack before the hash: compare the points
        keys = [p.get("key") if isinstance(p, dict) else None for p in stored["points"]]
        same = keys == [p["key"] for p in manifest["points"]]
    else:
        same = old == manifest["spec_sha256"]
    if not same:
        raise SweepMismatch(
            f"--resume {folder}: the folder holds another sweep ({stored.get('name')!r}, "
            f"{len(stored['points'])} points; this one: {manifest['name']!r}, "
            f"{len(manifest['points'])} points): its points, axes or base config differ; "
            "resume it without SWEEP.yaml, or start a new sweep"
        )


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
    """``--scheduler ADDRESS`` that cannot be reached, does not speak Dask's protocol, or
    has no workers (one line for the user)."""


class ClusterFailed(RuntimeError):
    """The local cluster did not start, twice (one line for the user)."""


# Seconds for the TCP connect and Dask's handshake with a scheduler. distributed's own
# connect timeout does not bound the handshake: a server that accepts and says nothing
# hangs Client() for good (measured, distributed 2025.x).
CONNECT_TIMEOUT_S = 10.0
# Seconds to wait for a scheduler to have at least one worker before giving up.
WORKER_TIMEOUT_S = 60.0
# Starts of the local cluster before giving up (a Nanny fails to start now and then:
# "RuntimeError: Nanny failed to start", seen once in ~100 starts on this machine).
LOCAL_CLUSTER_STARTS = 2


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def probe_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Connect to ``address`` and complete Dask's handshake within ``timeout`` seconds,
    or raise SchedulerUnreachable. A garbage server makes distributed's frame reader
    raise anything (struct.error, ValueError, a MemoryError for a 3 EiB frame): every
    such failure is the one line "does not answer as a Dask scheduler"."""
    import asyncio

    from distributed.comm import connect

    async def handshake() -> None:
        comm = await asyncio.wait_for(connect(address, timeout=timeout), timeout)
        await comm.close()

    try:
        asyncio.run(handshake())
    except TimeoutError:
        raise SchedulerUnreachable(
            f"--scheduler {address}: no Dask handshake within {timeout:g} s "
            "(nothing answers there, or not a Dask scheduler)"
        ) from None
    except OSError as exc:
        raise SchedulerUnreachable(
            f"--scheduler {address}: cannot connect: {_first_line(exc)}"
        ) from None
    except (ValueError, TypeError) as exc:
        if "address" in str(exc).lower() or "scheme" in str(exc).lower():
            raise SchedulerUnreachable(
                f"--scheduler {address}: cannot connect: {_first_line(exc)}"
            ) from None
        raise SchedulerUnreachable(
            f"--scheduler {address}: does not answer as a Dask scheduler ({type(exc).__name__})"
        ) from None
    except Exception as exc:  # noqa: BLE001 - struct.error, MemoryError, protocol errors
        raise SchedulerUnreachable(
            f"--scheduler {address}: does not answer as a Dask scheduler ({type(exc).__name__})"
        ) from None


def _start_local_cluster(workers: int):
    """A LocalCluster of ``workers`` single-threaded processes on 127.0.0.1, started up to
    LOCAL_CLUSTER_STARTS times; ClusterFailed (one line) when every start fails."""
    from distributed import LocalCluster

    for attempt in range(1, LOCAL_CLUSTER_STARTS + 1):
        try:
            return LocalCluster(
                n_workers=workers,
                threads_per_worker=1,  # the points are numpy/cvxpy work: one process per core
                processes=True,
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",  # its HTTP server: loopback, any free port
                silence_logs=logging.CRITICAL,  # a closing cluster logs lost heartbeats
            )
        except Exception as exc:  # noqa: BLE001 - "Nanny failed to start", a port taken
            if attempt == LOCAL_CLUSTER_STARTS:
                raise ClusterFailed(
                    f"sweep: the local Dask cluster did not start ({attempt} tries): "
                    f"{_first_line(exc)}"
                ) from None
    raise AssertionError("unreachable")


def _wait_for_workers(client, what: str, timeout: float) -> None:
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (TimeoutError, OSError) as exc:
        if isinstance(exc, OSError) and not isinstance(exc, TimeoutError):
            raise SchedulerUnreachable(f"{what}: lost the scheduler: {_first_line(exc)}") from None
        raise SchedulerUnreachable(
            f"{what}: no worker joined within {timeout:g} s (start workers with: "
            "dask worker ADDRESS, or pass --worker-timeout)"
        ) from None


@contextlib.contextmanager
def dask_client(
    *,
    workers: int | None,
    scheduler: str | None,
    worker_timeout: float = WORKER_TIMEOUT_S,
    connect_timeout: float = CONNECT_TIMEOUT_S,
):
    """A ``distributed.Client`` with at least one worker: on the cluster at ``scheduler``
    (probed first, :func:`probe_scheduler`; SchedulerUnreachable when it has no worker
    within ``worker_timeout`` seconds), or on a new ``LocalCluster`` of ``workers``
    single-threaded processes on 127.0.0.1."""
    from distributed import Client

    if scheduler is not None:
        probe_scheduler(scheduler, connect_timeout)
        try:
            client = Client(scheduler, timeout=f"{connect_timeout}s")
        except Exception as exc:  # noqa: BLE001 - it answered the probe, then failed
            raise SchedulerUnreachable(
                f"--scheduler {scheduler}: cannot connect: {_first_line(exc)}"
            ) from None
        try:
            _wait_for_workers(client, f"--scheduler {scheduler}", worker_timeout)
            yield client
        finally:
            client.close()
        return
    from ilctrack.results.folders import sigint_held

    cluster = None
    try:
        # A Ctrl-C while the cluster starts is held back until it has started (1-3 s),
        # then raised here and the cluster closed below: cut in the middle, distributed
        # leaves a half-started cluster that its exit hook fails to close
        # (AssertionError: Status.init, a traceback after the interrupt line).
        with sigint_held():
            cluster = _start_local_cluster(workers or os.cpu_count() or 1)
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


@dataclass
class SweepProgress:
    """What a sweep has written so far, for the line a Ctrl-C prints: ``tables`` once
    sweep.parquet, sweep.csv and summary.md are on disk for every point."""

    tables: bool = False


def run_sweep(
    sweep: Sweep,
    folder: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    on_point: OnPoint | None = None,
    figures: bool = True,
    worker_timeout: float = WORKER_TIMEOUT_S,
    progress: SweepProgress | None = None,
) -> SweepOutcome:
    """Run every point of ``sweep`` not stored in ``folder`` yet, store each row as it
    finishes, then write the table, the summary and the figures.

    A point that fails is a row with its status: ``invalid_config`` (on the client),
    ``error`` (it raised on its worker), ``worker_died`` (its worker died more often than
    ``distributed.scheduler.allowed-failures``; a resume runs it again). Ctrl-C stops the
    sweep (KeyboardInterrupt): what was stored stays, and ``--resume`` continues.

    Refused before anything in ``folder`` changes: a folder that holds another sweep
    (SweepMismatch, :func:`check_resume`) and a stored point that is not what the store
    wrote (CorruptPoint)."""
    folder = Path(folder)
    progress = progress if progress is not None else SweepProgress()
    all_tasks = tasks(sweep)
    manifest = _manifest(sweep, all_tasks)
    check_resume(folder, manifest)
    folder.mkdir(parents=True, exist_ok=True)
    store = PointStore(folder)
    done = store.finished({t.key for t in all_tasks})  # CorruptPoint: before any write
    _write_text(folder / "sweep.yaml", sweep.text)
    _write_text(folder / "base.yaml", yaml.safe_dump(sweep.base, sort_keys=False))
    _write_text(folder / "manifest.json", json.dumps(manifest, indent=1))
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
    cluster = contextlib.ExitStack()
    closing = None
    try:
        if todo:
            client = cluster.enter_context(
                dask_client(workers=workers, scheduler=scheduler, worker_timeout=worker_timeout)
            )
            finished = _compute(client, todo, store, done, on_point, finished, total)
            # The cluster closes (1-1.5 s of waiting for worker processes to exit) while
            # the table and figures are written (CPU work): not one after the other.
            closing = threading.Thread(target=cluster.close, name="ilctrack-cluster-close")
            closing.start()
        rows = [{**done[t.key], **axis_values(t.values)} for t in all_tasks]
        written = write_outputs(rows, folder, sweep, figures=figures, progress=progress)
    finally:
        if closing is not None:
            closing.join()
        else:
            cluster.close()
    return SweepOutcome(folder, rows, len(todo), reused, written)


# Points a task: enough tasks for each worker to get several (load balance, and a
# killed worker loses little), few enough that Dask's per-task cost (~1-3 ms of
# scheduling, pickling and transfer, measured) stays far below a point's work.
TASKS_PER_WORKER = 4
MAX_POINTS_PER_TASK = 16


def batch_size(points: int, workers: int) -> int:
    """How many points go into one task: ``ceil(points / (TASKS_PER_WORKER x workers))``
    between 1 and MAX_POINTS_PER_TASK."""
    return max(1, min(MAX_POINTS_PER_TASK, math.ceil(points / (TASKS_PER_WORKER * workers))))


def _compute(client, todo, store, done, on_point, finished, total) -> int:
    """Run ``todo``'s points on ``client``'s cluster in batches (:func:`batch_size`),
    storing each row as its batch returns; the count of finished points."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    nworkers = max(1, len(client.scheduler_info(n_workers=-1).get("workers", {})))
    items = list(todo.items())
    size = batch_size(len(items), nworkers)
    batches = [items[i : i + size] for i in range(0, len(items), size)]
    # The key names the batch by its points: resubmitting a finished key would return
    # its result.
    futures = {}
    for batch in batches:
        name = hashlib.sha256("".join(k for k, _ in batch).encode()).hexdigest()[:40]
        configs = [task.config for _, task in batch]
        future = client.submit(run_points, configs, key=f"ilctrack-points-{name}", pure=False)
        futures[future] = [task for _, task in batch]
    try:
        for future in as_completed(futures):
            batch_tasks = futures[future]
            try:
                results = future.result()
                rows = [complete_row(t, r) for t, r in zip(batch_tasks, results, strict=True)]
            except KilledWorker as exc:
                why = f"the worker running it died: {_first_line(exc)}"
                rows = [failed_row(t, WORKER_DIED, why) for t in batch_tasks]
            except Exception as exc:  # noqa: BLE001 - e.g. a result that cannot be read
                why = f"{type(exc).__name__}: {_first_line(exc)}"
                rows = [failed_row(t, ERROR, why) for t in batch_tasks]
            future.release()
            for task, row in zip(batch_tasks, rows, strict=True):
                store.put(row)
                done[task.key] = row
                finished += 1
                if on_point is not None:
                    on_point(row, finished, total)
    finally:
        for future in futures:
            if not future.done():
                future.cancel()
    return finished


def write_outputs(
    rows, folder: Path, sweep: Sweep, *, figures: bool = True, progress: SweepProgress | None = None
) -> list[Path]:
    """The table (parquet and csv), summary.md and the figures, each written atomically."""
    from ilctrack.sweeps.table import summary_markdown, write_csv, write_parquet

    written = []
    for name, write in (("sweep.parquet", write_parquet), ("sweep.csv", write_csv)):
        _atomic_write(folder / name, lambda tmp, write=write: write(rows, tmp))
        written.append(folder / name)
    _write_text(folder / "summary.md", summary_markdown(rows, sweep))
    written.append(folder / "summary.md")
    if progress is not None:
        progress.tables = True
    if figures:
        from ilctrack.sweeps.plots import plot_convergence_map, plot_criterion_vs_reality

        mismatch, groups = numeric_axes(sweep), categorical_axes(sweep)
        for key, fig in (
            ("map", plot_convergence_map(rows, mismatch, groups, labels=sweep.column_labels())),
            ("criterion", plot_criterion_vs_reality(rows)),
        ):
            path = folder / FIGURE_FILES[key]
            fig.tight_layout()
            _atomic_write(path, lambda tmp, fig=fig: fig.savefig(tmp, dpi=120, format="png"))
            written.append(path)
    return written
