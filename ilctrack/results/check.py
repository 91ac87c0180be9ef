"""Check a result folder against a re-run of its config (``ilctrack run --check DIR``).

Every key of metrics.json but the timings is compared, and every array of trials.npz;
numbers within a tolerance, since BLAS and solvers may round differently elsewhere.

A folder is data from anywhere: it is read within bounds (sizes checked before anything
is built), a file that is not what ilctrack writes is :class:`CorruptResult`, and a
recorded value that cannot match (a non-finite number in metrics.json, a string where a
number belongs) is a difference, never a pass.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ilctrack.core.files import UnreadableFile, read_bytes, read_npz
from ilctrack.core.textsafe import printable
from ilctrack.experiment.runner import RunResult
from ilctrack.results.run_folder import (
    PROVENANCE_KEYS,
    VOLATILE_KEYS,
    is_incomplete,
    metrics,
    run_arrays,
)

# metrics.json holds a few numbers per trial: a megabyte for 10^4 trials.
MAX_METRICS_BYTES = 32 * 2**20
# ... nested two levels deep (versions.numpy, error_history[3]).
MAX_METRICS_DEPTH = 32
# Bytes of all arrays of trials.npz together, as their .npy headers declare them.
MAX_TRIALS_BYTES = 512 * 2**20
# trials.npz holds four arrays (u, y, reference, planned_y).
MAX_TRIALS_ARRAYS = 64


class NotAResultFolder(ValueError):
    """A path that is not a complete run folder; ``str()`` is one line for the user."""

    def __init__(self, message: str) -> None:
        super().__init__(printable(message))


class CorruptResult(NotAResultFolder):
    """A run folder whose metrics.json or trials.npz is not what ilctrack writes:
    ``corrupt: FILE: why``."""

    def __init__(self, path: Path, why: str) -> None:
        super().__init__(f"corrupt: {path}: {why}")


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
    """Read a complete run folder; raise NotAResultFolder naming what is wrong
    (CorruptResult for a metrics.json or trials.npz that is not what ilctrack writes)."""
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
    return RecordedRun(
        folder=folder,
        metrics=read_metrics(folder / "metrics.json"),
        arrays=read_trials(folder / "trials.npz"),
    )


def _refuse_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        twice = next(key for key, _ in pairs if key in seen or seen.add(key))
        raise ValueError(f"the key {twice!r} is given twice")
    return out


def _depth(value: Any) -> int:
    """How deeply lists and objects nest in ``value`` (without recursion)."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth + 1)
            if deepest > MAX_METRICS_DEPTH:
                break
            stack.extend(
                (v, depth + 1) for v in (item.values() if isinstance(item, dict) else item)
            )
    return deepest


def read_metrics(path: Path) -> dict[str, Any]:
    """metrics.json as a dict; CorruptResult if it is too large, not UTF-8, not JSON, not
    a JSON object, nested too deeply or has a key twice. Its values are not checked
    here: a wrong one is a difference of :func:`check_run`."""
    try:
        raw = read_bytes(path, limit=MAX_METRICS_BYTES, what="metrics file")
    except UnreadableFile as exc:
        raise _unreadable(path, exc) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CorruptResult(
            path, f"not UTF-8 text: byte 0x{raw[exc.start]:02x} at offset {exc.start}"
        ) from None
    try:
        data = json.loads(text, object_pairs_hook=_refuse_duplicates)
    except json.JSONDecodeError as exc:
        raise CorruptResult(
            path, f"not JSON: line {exc.lineno}, column {exc.colno}: {exc.msg}"
        ) from None
    except RecursionError:
        raise CorruptResult(path, "not JSON that ilctrack writes: nested too deeply") from None
    except ValueError as exc:  # a key twice, an integer of more than 4300 digits
        raise CorruptResult(path, str(exc).splitlines()[0]) from None
    if not isinstance(data, dict):
        raise CorruptResult(path, f"not a JSON object but {_kind(data)}")
    if _depth(data) > MAX_METRICS_DEPTH:
        raise CorruptResult(path, f"nested more than {MAX_METRICS_DEPTH} levels deep")
    return data


def _unreadable(path: Path, exc: UnreadableFile) -> NotAResultFolder:
    """A file the bounded reader refused: a read that failed (NotAResultFolder), or one
    whose content is not what ilctrack writes (CorruptResult)."""
    if exc.why.startswith(("cannot read", "no such file")):
        return NotAResultFolder(str(exc))
    return CorruptResult(path, exc.why)


_NUMERIC_KINDS = "biuf"  # bool, signed and unsigned integers, floats


def read_trials(path: Path) -> dict[str, np.ndarray]:
    """The arrays of trials.npz, read by :func:`ilctrack.core.files.read_npz`: every
    member's .npy header first, the arrays refused (CorruptResult) when they are not
    plain numbers (no objects, so no pickles) or declare more than MAX_TRIALS_BYTES
    together; only then is each read, its CRC checked."""
    try:
        return read_npz(
            path, limit=MAX_TRIALS_BYTES, max_arrays=MAX_TRIALS_ARRAYS, what="trials file"
        )
    except UnreadableFile as exc:
        raise _unreadable(path, exc) from None


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if value is None:
        return "null"
    return {dict: "an object", list: "a list", str: "a string"}.get(type(value), "a number")


def validate_tolerances(rtol: float, atol: float) -> None:
    """Raise ValueError unless both tolerances are finite, non-negative numbers (an
    infinite one would pass any value, a NaN would fail every one)."""
    for name, value in (("--rtol", rtol), ("--atol", atol)):
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not (number and math.isfinite(_as_float(value)) and value >= 0):
            shown = _number_text(value) if number else repr(value)
            raise ValueError(f"{name} must be finite and non-negative, got {shown}")


def _number_text(value: float) -> str:
    """A number as JSON spells it: NaN, Infinity and -Infinity for the non-finite."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    return repr(value)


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


def _as_float(value: int | float) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer beyond the float range
        return math.inf if value > 0 else -math.inf


def _close(recorded: float, rerun: float, rtol: float, atol: float) -> bool:
    # the rule of numpy.isclose, relative to the recorded value; both finite
    return abs(rerun - recorded) <= atol + rtol * abs(recorded)


def _number_detail(recorded: float, rerun: float) -> str:
    if recorded == 0:
        return f"abs. diff {abs(rerun - recorded):.2e}"
    return f"rel. diff {abs(rerun - recorded) / abs(recorded):.2e}"


def _diff_numbers(
    key: str, recorded: int | float, rerun: int | float, rtol: float, atol: float
) -> list[Difference]:
    a, b = _as_float(recorded), _as_float(rerun)
    if not math.isfinite(a):
        # metrics.json is written without NaN or Infinity (null stands for them), so a
        # recorded one was put there by hand: never a match, whatever the tolerance
        what = _number_text(a) if isinstance(recorded, float) else "an integer beyond floats"
        return [Difference(key, recorded, rerun, f"recorded a non-finite number ({what})")]
    if not math.isfinite(b):
        return [Difference(key, recorded, rerun, f"the re-run gave {_number_text(b)}")]
    if isinstance(rerun, int):
        # a count (iterations, N, seed): the same integer, without tolerance
        if isinstance(recorded, int) and recorded == rerun:
            return []
    elif _close(a, b, rtol, atol):
        return []
    return [Difference(key, recorded, rerun, _number_detail(a, b))]


def _diff_values(key: str, recorded: Any, rerun: Any, rtol: float, atol: float) -> list:
    if isinstance(recorded, dict) and isinstance(rerun, dict):
        out = []
        for name in [*recorded, *(k for k in rerun if k not in recorded)]:
            sub = f"{key}.{printable(str(name))}" if key else printable(str(name))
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
        return _diff_numbers(key, recorded, rerun, rtol, atol)
    if type(recorded) is not type(rerun):
        # True is not 1, "0.5" is not 0.5, [..] is not {..}: a difference, never a match
        return [
            Difference(key, recorded, rerun, f"recorded {_kind(recorded)}, re-run {_kind(rerun)}")
        ]
    if recorded == rerun:
        return []
    return [Difference(key, recorded, rerun)]


def _diff_arrays(
    recorded: dict[str, np.ndarray], rerun: dict[str, np.ndarray], rtol: float, atol: float
) -> list[Difference]:
    out = []
    for name in [*recorded, *(k for k in rerun if k not in recorded)]:
        key = f"trials.npz:{printable(str(name))}"
        if name not in rerun or name not in recorded:
            shown = [f"shape {d[name].shape}" if name in d else MISSING for d in (recorded, rerun)]
            out.append(Difference(key, *shown))
            continue
        a, b = np.asarray(recorded[name]), np.asarray(rerun[name])
        if a.dtype.kind not in _NUMERIC_KINDS or a.dtype.fields is not None:
            out.append(Difference(key, f"{a.dtype} values", f"{b.dtype} values", "types"))
            continue
        if a.shape != b.shape:
            out.append(Difference(key, f"shape {a.shape}", f"shape {b.shape}", "shapes"))
            continue
        found = _diff_array(key, a.astype(float), b.astype(float), rtol, atol)
        out.extend(found)
    return out


def _diff_array(
    key: str, a: np.ndarray, b: np.ndarray, rtol: float, atol: float
) -> list[Difference]:
    """Recorded ``a`` against re-run ``b``, elementwise. Finite values match within the
    tolerance; a non-finite value matches only the same one at the same place. A
    diverged trial may overflow to inf or NaN, and a re-run of the same code does so at
    the same samples, so NaN there is a match; a recorded inf or NaN where the re-run is
    finite (or the other way round) is a difference."""
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(a) & np.isfinite(b)
        close = np.abs(b - a) <= atol + rtol * np.abs(a)
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        bad = ~np.where(finite, close, same)
        if not bad.any():
            return []
        gap = np.where(bad, np.nan_to_num(np.abs(b - a), nan=np.inf, posinf=np.inf), -1.0)
    # a non-finite mismatch has an infinite gap: it is the one shown
    worst = np.unravel_index(int(np.argmax(gap)), a.shape)
    where = ",".join(str(int(i)) for i in worst)
    detail = f"{int(bad.sum())} of {a.size} values differ; the largest gap shown"
    if not np.isfinite(a[worst]):
        detail = (
            f"{int(bad.sum())} of {a.size} values differ; shown: a recorded non-finite "
            f"number ({_number_text(float(a[worst]))})"
        )
    elif not np.isfinite(b[worst]):
        detail = (
            f"{int(bad.sum())} of {a.size} values differ; shown: the re-run gave "
            f"{_number_text(float(b[worst]))}"
        )
    return [Difference(f"{key}[{where}]", float(a[worst]), float(b[worst]), detail)]


def check_run(
    recorded: RecordedRun, result: RunResult, *, rtol: float = 1e-9, atol: float = 1e-12
) -> CheckReport:
    """Compare a re-run of ``recorded``'s config with what the folder recorded: every key
    of metrics.json except VOLATILE_KEYS, and every array of trials.npz. Numbers match when
    ``|rerun - recorded| <= atol + rtol |recorded|`` (BLAS and solvers may round
    differently on another machine); counts (integers) must be equal, and everything else
    too, type included. A non-finite number recorded in metrics.json never matches (the
    file is written without them); in trials.npz it matches only the same one.

    Raises ValueError for a negative or non-finite tolerance (:func:`validate_tolerances`).
    """
    validate_tolerances(rtol, atol)
    rerun = json.loads(json.dumps(metrics(result)))  # the types metrics.json reads back as
    differences, provenance = [], []
    for key in [*recorded.metrics, *(k for k in rerun if k not in recorded.metrics)]:
        if key in VOLATILE_KEYS:
            continue
        shown = printable(str(key))
        if key in recorded.metrics and key in rerun:
            found = _diff_values(shown, recorded.metrics[key], rerun[key], rtol, atol)
        else:
            found = [Difference(shown, recorded.metrics.get(key, MISSING), rerun.get(key, MISSING))]
        (provenance if key in PROVENANCE_KEYS else differences).extend(found)
    differences.extend(_diff_arrays(recorded.arrays, run_arrays(result), rtol, atol))
    return CheckReport(rtol=rtol, atol=atol, differences=differences, provenance=provenance)
