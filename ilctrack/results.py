"""Result folders: metrics.json, the resolved config, every trial, the plots.

A run is written into a hidden temporary folder beside its final place and renamed
when every file is there, so a folder without the leading dot is always complete.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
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


def versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def git_commit() -> str | None:
    """The commit of the ilctrack checkout, when it is one."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return (out.stdout.strip() or None) if out.returncode == 0 else None


def config_dump(cfg: ExperimentConfig) -> dict:
    return cfg.model_dump(mode="json")


def config_hash(cfg: ExperimentConfig) -> str:
    text = json.dumps(config_dump(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN or inf: a non-finite number is written as null."""
    return float(value) if math.isfinite(value) else None


def metrics(result: RunResult) -> dict:
    """The metrics.json of a run. Timings are under ``wall_time_s`` only."""
    cfg = result.config
    params = cfg.controller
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
        "seed": cfg.seed,
        "config_hash": config_hash(cfg),
        "git_commit": git_commit(),
        "versions": versions(),
        "wall_time_s": round(result.wall_time_s, 6),
    }


def new_run_folder(results_dir: Path, name: str, now: dt.datetime | None = None) -> Path:
    """A fresh ``<YYYYmmdd-HHMMSS>-<name>`` path; ``-2``, ``-3``... when taken."""
    stamp = (now or dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
    base = f"{stamp}-{name}"
    candidate, n = results_dir / base, 1
    while candidate.exists() or (results_dir / f".{candidate.name}.partial").exists():
        n += 1
        candidate = results_dir / f"{base}-{n}"
    return candidate


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


class AtomicFolder:
    """Write into ``.<name>.partial`` and rename to ``<name>`` on success; on failure the
    partial folder is removed, so no incomplete folder looks complete."""

    def __init__(self, final: Path) -> None:
        self.final = final
        self.tmp = final.parent / f".{final.name}.partial"

    def __enter__(self) -> Path:
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir()
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            os.rename(self.tmp, self.final)
        else:
            shutil.rmtree(self.tmp, ignore_errors=True)


def write_run(result: RunResult, results_dir: Path) -> Path:
    """Write one run's folder under ``results_dir`` and return its path."""
    from ilctrack import plotting

    folder = new_run_folder(results_dir, result.config.name)
    with AtomicFolder(folder) as tmp:
        (tmp / "config.yaml").write_text(
            yaml.safe_dump(config_dump(result.config), sort_keys=False)
        )
        arrays = {"u": result.inputs, "y": result.outputs, "reference": result.reference}
        if result.planned_outputs is not None:
            arrays["planned_y"] = result.planned_outputs
        np.savez_compressed(tmp / "trials.npz", **arrays)
        plotting.plot_run(result, tmp)
        write_json(tmp / "metrics.json", metrics(result))
    return folder
