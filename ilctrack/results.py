"""Result folders: metrics.json, the resolved config, every trial, the plots.

A run is written into a hidden ``.<name>.partial`` folder beside its final place, holding
an ``INCOMPLETE`` file from its first moment, and renamed to ``<name>`` when every file is
there. So a folder without the leading dot is always complete, and whatever a kill leaves
behind is marked twice: by its name and by the file inside (which survives a copy).

metrics.json is a pure function of the config and the code, except for the keys in
:data:`VOLATILE_KEYS` (timings and timestamps) and :data:`PROVENANCE_KEYS` (which code ran
it). Two runs of one config give files that differ only on those lines;
:mod:`ilctrack.check` re-runs a folder and lists every other difference.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
from importlib import metadata
from pathlib import Path

import numpy as np
import yaml

from ilctrack.config import ExperimentConfig
from ilctrack.runner import RunResult
from ilctrack.signals import error_norm

PACKAGES = ("ilctrack", "numpy", "scipy", "cvxpy", "pydantic")
# Every file of a complete run folder.
RUN_FILES = (
    "config.yaml",
    "metrics.json",
    "trials.npz",
    "trajectory.png",
    "error.png",
    "inputs.png",
)
INCOMPLETE = "INCOMPLETE"
PARTIAL_SUFFIX = ".partial"
# metrics.json keys that change from one run to the next: never compared.
VOLATILE_KEYS = ("wall_time_s", "created")
# metrics.json keys that say which code ran: a difference is reported, not a failure.
PROVENANCE_KEYS = ("git_commit", "git_dirty", "versions")


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def _git(*args: str) -> subprocess.CompletedProcess | None:
    """Run git in the package's folder; None if git cannot be run. Its output (errors too)
    is captured, never shown. GIT_* variables of the caller (a hook's GIT_DIR, say) are
    dropped so they cannot point git elsewhere, and GIT_OPTIONAL_LOCKS=0 keeps
    ``git status`` from taking index.lock while someone commits in the same checkout."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}
    env["GIT_OPTIONAL_LOCKS"] = "0"
    try:
        return subprocess.run(
            ["git", *args],
            cwd=Path(__file__).resolve().parent,
            env=env,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None


def git_commit() -> str | None:
    """The commit of the git checkout ilctrack is imported from; None when it is not
    imported from one. A copy installed into a virtualenv that sits inside some repository
    is not that repository's code, so the package's own files must be tracked by it."""
    tracked = _git("ls-files", "--error-unmatch", "--", "__init__.py")
    if tracked is None or tracked.returncode != 0:
        return None
    head = _git("rev-parse", "--verify", "HEAD")
    if head is None or head.returncode != 0:
        return None  # a repository without commits yet
    return head.stdout.strip() or None


def git_dirty(commit: str | None) -> bool | None:
    """Whether the checkout at ``commit`` (from :func:`git_commit`) has uncommitted changes
    (then the commit alone does not say which code ran); None without a commit."""
    if commit is None:
        return None
    status = _git("status", "--porcelain")
    if status is None or status.returncode != 0:
        return None
    return bool(status.stdout.strip())


def config_dump(cfg: ExperimentConfig) -> dict:
    return cfg.model_dump(mode="json")


def config_hash(cfg: ExperimentConfig) -> str:
    text = json.dumps(config_dump(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN or inf: a non-finite number is written as null."""
    return float(value) if math.isfinite(value) else None


def _now() -> dt.datetime:
    return dt.datetime.now().astimezone()


def metrics(result: RunResult, created: dt.datetime | None = None) -> dict:
    """The metrics.json of a run. Keys come in a fixed order; only the VOLATILE_KEYS
    (``wall_time_s``, ``created``, last in the file) differ between two runs of a config
    on the same code."""
    cfg = result.config
    params = cfg.controller
    commit = git_commit()
    final = result.error_history[-1] if result.error_history else math.nan
    max_input = float(np.max(np.abs(result.inputs))) if result.inputs.size else math.nan
    limits = cfg.input_limits
    within = None
    if limits is not None and result.inputs.size:
        within = bool(np.all((result.inputs >= limits[0]) & (result.inputs <= limits[1])))
    final_errors = {}
    if result.outputs.size:
        last_error = result.reference - result.outputs[-1]
        final_errors = {n: finite_or_none(error_norm(last_error, n)) for n in ("inf", "2", "rms")}
    return {
        "name": cfg.name,
        "controller": params.kind,
        "status": result.status,
        "converged": result.converged,
        "iterations": result.iterations,
        "error_history": [finite_or_none(e) for e in result.error_history],
        "final_error": finite_or_none(final),
        "final_error_norms": final_errors,
        "tolerance": params.tolerance,
        "norm": params.norm,
        "trials": len(result.error_history),
        "plant_trials": result.plant_trials,
        "N": cfg.steps,
        "dt": cfg.dt,
        "max_abs_input": finite_or_none(max_input),
        "input_limits": list(limits) if limits is not None else None,
        "inputs_within_limits": within,
        "step_sizes": [finite_or_none(a) for a in result.step_sizes] or None,
        "constraint_residuals": [finite_or_none(r) for r in result.constraint_residuals] or None,
        "message": result.message,
        "solver_status": result.solver_status,
        "seed": cfg.seed,
        "config_hash": config_hash(cfg),
        "git_commit": commit,
        "git_dirty": git_dirty(commit),
        "versions": versions(),
        "wall_time_s": round(result.wall_time_s, 6),
        "created": (created or _now()).isoformat(timespec="seconds"),
    }


def run_arrays(result: RunResult) -> dict[str, np.ndarray]:
    """The arrays of trials.npz: ``u`` ``(K, N, ninputs)``, ``y`` ``(K, N, noutputs)``,
    ``reference`` ``(N, noutputs)`` and, for collocation, ``planned_y``."""
    arrays = {"u": result.inputs, "y": result.outputs, "reference": result.reference}
    if result.planned_outputs is not None:
        arrays["planned_y"] = result.planned_outputs
    return arrays


def write_json(path: Path, data: dict) -> None:
    """Keys in insertion order and floats as ``repr`` (the shortest text that reads back as
    the same double), so equal data always gives equal bytes."""
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


def partial_path(final: Path) -> Path:
    return final.parent / f".{final.name}{PARTIAL_SUFFIX}"


def is_incomplete(folder: Path) -> bool:
    """A folder being written, or left by a killed run."""
    name = folder.name
    partial = name.startswith(".") and name.endswith(PARTIAL_SUFFIX)
    return partial or (folder / INCOMPLETE).exists()


def _candidates(results_dir: Path, name: str, now: dt.datetime):
    base = f"{now.strftime('%Y%m%d-%H%M%S')}-{name}"
    yield results_dir / base
    n = 2
    while True:
        yield results_dir / f"{base}-{n}"
        n += 1


def _marker_text() -> str:
    return (
        f"ilctrack (process {os.getpid()}) began writing this folder at "
        f"{_now().isoformat(timespec='seconds')}. Its name and this file mean it is not a "
        "finished result: if that process is gone, the run was killed and this folder can "
        "be deleted.\n"
    )


class AtomicFolder:
    """Claim a fresh ``<YYYYmmdd-HHMMSS>-<name>`` under ``results_dir`` (``-2``, ``-3``...
    when taken), write into ``.<that>.partial`` and rename it on success; on an exception
    (Ctrl-C included) the partial folder is removed.

    Choosing the name is atomic between processes: ``mkdir`` of the partial folder fails
    if another process holds it, and the final name is checked only after our mkdir
    succeeded, so a run that renamed its folder before that is seen. The final rename
    cannot replace a finished folder (rename onto a non-empty directory fails).

    ``final`` is the folder's path once the block has been entered.
    """

    def __init__(self, results_dir: Path, name: str, now: dt.datetime | None = None) -> None:
        self.results_dir = results_dir
        self.name = name
        self.now = now or _now()
        self.final: Path | None = None
        self.tmp: Path | None = None

    def _claim(self) -> None:
        self.results_dir.mkdir(parents=True, exist_ok=True)
        for final in _candidates(self.results_dir, self.name, self.now):
            tmp = partial_path(final)
            try:
                tmp.mkdir()
            except FileExistsError:
                continue  # another run is writing this name, or was killed writing it
            self.tmp = tmp  # ours now: __enter__ removes it if anything below fails
            if final.exists():  # finished and renamed before our mkdir
                self.tmp = None
                tmp.rmdir()
                continue
            self.final = final
            return

    def __enter__(self) -> Path:
        try:
            self._claim()
            assert self.tmp is not None
            (self.tmp / INCOMPLETE).write_text(_marker_text())
        except BaseException:  # Ctrl-C included: leave no empty .partial behind
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
            raise
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self.tmp is not None and self.final is not None
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        try:
            # The marker goes just before the rename; a kill between the two leaves a
            # folder still named .partial.
            (self.tmp / INCOMPLETE).unlink()
            os.rename(self.tmp, self.final)
        except BaseException:
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise


def write_run(result: RunResult, results_dir: Path) -> Path:
    """Write one run's folder under ``results_dir`` and return its path."""
    from ilctrack import plotting

    now = _now()
    folder = AtomicFolder(results_dir, result.config.name, now)
    with folder as tmp:
        (tmp / "config.yaml").write_text(
            yaml.safe_dump(config_dump(result.config), sort_keys=False)
        )
        # numpy writes the zip members with a fixed date, so equal arrays give equal bytes
        np.savez_compressed(tmp / "trials.npz", **run_arrays(result))
        plotting.plot_run(result, tmp)
        write_json(tmp / "metrics.json", metrics(result, created=now))
    assert folder.final is not None
    return folder.final
