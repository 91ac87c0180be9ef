"""Result folders of runs: metrics.json, the resolved config, every trial, the plots.

Folders are written atomically (:mod:`ilctrack.results.folders`); the metrics are the typed model
of :mod:`ilctrack.results.metrics`; :mod:`ilctrack.results.check` re-runs a folder and lists every
difference.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml

from ilctrack.core.textsafe import printable
from ilctrack.experiment.runner import RunResult
from ilctrack.results.folders import (
    INCOMPLETE,
    PARTIAL_SUFFIX,
    AtomicFolder,
    is_incomplete,
    partial_path,
)
from ilctrack.results.folders import _now as _now
from ilctrack.results.metrics import (
    PROVENANCE_KEYS,
    VOLATILE_KEYS,
    config_dump,
    config_hash,
    finite_or_none,
    metrics,
)
from ilctrack.results.provenance import git_commit, git_dirty, versions

__all__ = [
    "INCOMPLETE",
    "PARTIAL_SUFFIX",
    "PROVENANCE_KEYS",
    "RUN_FILES",
    "VOLATILE_KEYS",
    "AtomicFolder",
    "config_dump",
    "config_hash",
    "finite_or_none",
    "git_commit",
    "git_dirty",
    "is_incomplete",
    "metrics",
    "partial_path",
    "rescue_runs",
    "run_arrays",
    "versions",
    "write_json",
    "write_run",
    "write_trials",
]

# Every file of a complete run folder.
RUN_FILES = (
    "config.yaml",
    "metrics.json",
    "trials.npz",
    "trajectory.png",
    "error.png",
    "inputs.png",
)


def run_arrays(result: RunResult) -> dict[str, np.ndarray]:
    """The arrays of trials.npz: ``u`` ``(K, N, ninputs)``, ``y`` ``(K, N, noutputs)``,
    ``reference`` ``(N, noutputs)``, the time vectors ``t_u`` and ``t_y`` ``(N,)``, and
    the controller's artifacts by name (collocation: ``planned_y``)."""
    arrays = {
        "u": result.inputs,
        "y": result.outputs,
        "reference": result.reference,
        "t_u": result.t_u,
        "t_y": result.t_y,
    }
    arrays.update(result.artifacts)
    return arrays


def write_json(path: Path, data: dict) -> None:
    """Keys in insertion order and floats as ``repr`` (the shortest text that reads back as
    the same double), so equal data always gives equal bytes. Strict JSON: no NaN."""
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


def rescue_runs(results: list[RunResult]) -> Path | None:
    """When a result folder cannot be written: keep each run's config, metrics and trials
    (no plots) in a new folder under the system's temporary folder; None if that fails too.
    A file that cannot be made (metrics that do not serialise) does not stop the others."""
    import tempfile

    try:
        rescue = Path(tempfile.mkdtemp(prefix="ilctrack-rescue-"))
    except OSError:
        return None
    kept = 0
    for i, result in enumerate(results):
        target = rescue / f"{i}-{result.config.name}"
        writers = (
            (
                "config.yaml",
                lambda path, result=result: path.write_text(
                    yaml.safe_dump(config_dump(result.config), sort_keys=False)
                ),
            ),
            (
                "trials.npz",
                lambda path, result=result: np.savez_compressed(path, **run_arrays(result)),
            ),
            ("metrics.json", lambda path, result=result: write_json(path, metrics(result))),
        )
        try:
            target.mkdir()
        except OSError:
            continue
        for name, write in writers:
            try:
                write(target / name)
                kept += 1
            except (OSError, ValueError, TypeError):
                continue
    return rescue if kept else None


def write_trials(path: Path, result: RunResult, *, compress: bool = False) -> None:
    """trials.npz: stored (the default) or deflated (``compress``). On an ILC-PD run at
    N = 100,000 (4 trials, 16.0 MB stored) deflating took 29x as long as storing and gave
    9.3 MB (one process, 2.6 s against 0.09 s on the loaded 2-CPU machine). Both are zip
    archives of .npy members and read back the same (``numpy.load``,
    :func:`ilctrack.results.check.read_trials`). numpy writes the members with a fixed
    date, so equal arrays give equal bytes either way."""
    save = np.savez_compressed if compress else np.savez
    save(path, **run_arrays(result))


def write_run(
    result: RunResult,
    results_dir: Path,
    *,
    compress: bool = False,
    figures: bool = True,
    warnings: list[str] | None = None,
) -> Path:
    """Write one run's folder under ``results_dir`` and return its path (``compress``:
    trials.npz deflated, see :func:`write_trials`; ``figures=False``: no plots, for the
    runs inside a compare folder, whose figure is the comparison's).

    The computed result comes first (config.yaml, trials.npz, metrics.json); the plots
    last. A plot that cannot be drawn (matplotlib refusing a label, a font missing) does
    not lose the result: the folder is written without plots and a one-line note is
    appended to ``warnings``. A write that fails (OSError) fails the whole folder, which
    is then removed (see :class:`AtomicFolder`)."""
    now = _now()
    folder = AtomicFolder(results_dir, result.config.name, now)
    with folder as tmp:
        (tmp / "config.yaml").write_text(
            yaml.safe_dump(config_dump(result.config), sort_keys=False)
        )
        write_trials(tmp / "trials.npz", result, compress=compress)
        write_json(tmp / "metrics.json", metrics(result, created=now))
        if figures:
            from ilctrack.plots.runs import RUN_FIGURE_FILES, save_run_figures  # matplotlib

            try:
                save_run_figures(result, tmp)
            except OSError:
                raise
            except Exception as exc:  # noqa: BLE001 - any plotting failure; the result stands
                for name in RUN_FIGURE_FILES.values():
                    (tmp / name).unlink(missing_ok=True)
                why = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                note = (
                    f"warning: the plots could not be drawn ({type(exc).__name__}"
                    f"{': ' + why if why else ''}); the result was written without them"
                )
                if warnings is not None:
                    warnings.append(printable(note))
    assert folder.final is not None
    return folder.final
