"""Check a result folder against a re-run of its config (``ilctrack run --check DIR``).

Every key of metrics.json but the timings is compared, and every array of trials.npz;
numbers within a tolerance, since BLAS and solvers may round differently elsewhere.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ilctrack.results import PROVENANCE_KEYS, VOLATILE_KEYS, is_incomplete, metrics, run_arrays
from ilctrack.runner import RunResult


class NotAResultFolder(ValueError):
    """A path that is not a complete run folder; ``str()`` is one line for the user."""


@dataclass(frozen=True)
class RecordedRun:
    """What a run folder recorded: its metrics.json and the arrays of trials.npz."""

    folder: Path
    metrics: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def config_path(self) -> Path:
        return self.folder / "config.yaml"


def read_run_folder(folder: Path) -> RecordedRun:
    """Read a complete run folder; raise NotAResultFolder naming what is wrong."""
    if not folder.is_dir():
        what = "no such folder" if not folder.exists() else "not a folder"
        raise NotAResultFolder(f"{folder}: {what}")
    if is_incomplete(folder):
        raise NotAResultFolder(
            f"{folder}: an incomplete result folder (being written, or left by a killed run)"
        )
    missing = [
        name
        for name in ("config.yaml", "metrics.json", "trials.npz")
        if not (folder / name).is_file()
    ]
    if missing:
        raise NotAResultFolder(f"{folder}: not a result folder (no {', '.join(missing)})")
    try:
        recorded = json.loads((folder / "metrics.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise NotAResultFolder(f"{folder}/metrics.json: cannot read: {exc}") from None
    if not isinstance(recorded, dict):
        raise NotAResultFolder(f"{folder}/metrics.json: not a JSON object")
    try:
        with np.load(folder / "trials.npz", allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError) as exc:
        raise NotAResultFolder(f"{folder}/trials.npz: cannot read: {exc}") from None
    return RecordedRun(folder=folder, metrics=recorded, arrays=arrays)


@dataclass(frozen=True)
class Difference:
    """One value that differs: ``key`` is a dotted path into metrics.json
    (``error_history[1]``, ``versions.numpy``) or ``trials.npz:<array>[index]``."""

    key: str
    recorded: Any
    rerun: Any
    detail: str = ""


@dataclass(frozen=True)
class CheckReport:
    """A re-run against a folder. ``differences`` fail the check; ``provenance`` (other
    code: commit, versions) is for information."""

    rtol: float
    atol: float
    differences: list[Difference]
    provenance: list[Difference]

    @property
    def identical(self) -> bool:
        return not self.differences


MISSING = "(missing)"


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _close(recorded: float, rerun: float, rtol: float, atol: float) -> bool:
    # the rule of numpy.isclose, relative to the recorded value
    return abs(rerun - recorded) <= atol + rtol * abs(recorded)


def _number_detail(recorded: float, rerun: float) -> str:
    if recorded == 0:
        return f"abs. diff {abs(rerun - recorded):.2e}"
    return f"rel. diff {abs(rerun - recorded) / abs(recorded):.2e}"


def _diff_values(key: str, recorded: Any, rerun: Any, rtol: float, atol: float) -> list:
    if isinstance(recorded, dict) and isinstance(rerun, dict):
        out = []
        for name in [*recorded, *(k for k in rerun if k not in recorded)]:
            sub = f"{key}.{name}" if key else str(name)
            if name not in rerun:
                out.append(Difference(sub, recorded[name], MISSING))
            elif name not in recorded:
                out.append(Difference(sub, MISSING, rerun[name]))
            else:
                out.extend(_diff_values(sub, recorded[name], rerun[name], rtol, atol))
        return out
    if isinstance(recorded, list) and isinstance(rerun, list):
        if len(recorded) != len(rerun):
            return [Difference(key, f"{len(recorded)} values", f"{len(rerun)} values", "lengths")]
        out = []
        for i, (a, b) in enumerate(zip(recorded, rerun, strict=True)):
            out.extend(_diff_values(f"{key}[{i}]", a, b, rtol, atol))
        return out
    if _is_number(recorded) and _is_number(rerun):
        if _close(recorded, rerun, rtol, atol):
            return []
        return [Difference(key, recorded, rerun, _number_detail(recorded, rerun))]
    if type(recorded) is type(rerun) and recorded == rerun:
        return []
    return [Difference(key, recorded, rerun)]


def _diff_arrays(
    recorded: dict[str, np.ndarray], rerun: dict[str, np.ndarray], rtol: float, atol: float
) -> list[Difference]:
    out = []
    for name in [*recorded, *(k for k in rerun if k not in recorded)]:
        key = f"trials.npz:{name}"
        if name not in rerun or name not in recorded:
            shown = [f"shape {d[name].shape}" if name in d else MISSING for d in (recorded, rerun)]
            out.append(Difference(key, *shown))
            continue
        a, b = recorded[name], rerun[name]
        if a.shape != b.shape:
            out.append(Difference(key, f"shape {a.shape}", f"shape {b.shape}", "shapes"))
            continue
        bad = ~np.isclose(b, a, rtol=rtol, atol=atol, equal_nan=True)
        if not bad.any():
            continue
        gap = np.where(bad, np.nan_to_num(np.abs(b - a), nan=np.inf), -1.0)
        worst = np.unravel_index(int(np.argmax(gap)), a.shape)
        where = ",".join(str(int(i)) for i in worst)
        detail = f"{int(bad.sum())} of {a.size} values differ; the largest gap shown"
        out.append(Difference(f"{key}[{where}]", float(a[worst]), float(b[worst]), detail))
    return out


def check_run(
    recorded: RecordedRun, result: RunResult, *, rtol: float = 1e-9, atol: float = 1e-12
) -> CheckReport:
    """Compare a re-run of ``recorded``'s config with what the folder recorded: every key
    of metrics.json except VOLATILE_KEYS, and every array of trials.npz. Numbers match when
    ``|rerun - recorded| <= atol + rtol |recorded|`` (BLAS and solvers may round
    differently on another machine); everything else must be equal."""
    rerun = json.loads(json.dumps(metrics(result)))  # the types metrics.json reads back as
    differences, provenance = [], []
    for key in [*recorded.metrics, *(k for k in rerun if k not in recorded.metrics)]:
        if key in VOLATILE_KEYS:
            continue
        if key in recorded.metrics and key in rerun:
            found = _diff_values(key, recorded.metrics[key], rerun[key], rtol, atol)
        else:
            found = [Difference(key, recorded.metrics.get(key, MISSING), rerun.get(key, MISSING))]
        (provenance if key in PROVENANCE_KEYS else differences).extend(found)
    differences.extend(_diff_arrays(recorded.arrays, run_arrays(result), rtol, atol))
    return CheckReport(rtol=rtol, atol=atol, differences=differences, provenance=provenance)
