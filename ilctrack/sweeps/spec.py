"""Sweeps: one base config, axes over dotted keys, a row of figures per point.

A sweep file (YAML) names a base config and axes over the dotted keys of ``--set``::

    base: configs/ilc_qp.yaml
    axes:
      plant.A.0.1: {linspace: [0.1, 2.5, 49]}
      plant.A.2.3: {same_as: plant.A.0.1}
      controller.kind: [ilc_qp, ilc_lqr]
    random: {draws: 0, seed: 1}

With ``draws: 0`` the points are the grid (the Cartesian product of the axes, the first
axis slowest); with ``draws: N`` they are N independent draws, every axis a distribution
(``uniform``, ``loguniform``, ``normal``, ``choice``; a plain list is a ``choice``).

Every point is resolved on the client (base + overrides, validated) into a config mapping
and keyed by :func:`ilctrack.results.metrics.config_hash` of it; :func:`run_point`, a pure
function from that mapping to a row, is what runs on a worker (locally or on a Dask
cluster, :mod:`ilctrack.sweeps.run`). Rows are plain JSON data, stored one file per key
(:class:`PointStore`), so an interrupted sweep resumes without recomputing a point.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ilctrack.config.load import ConfigError, apply_override, parse_yaml, read_yaml, yaml_problem

# Row statuses beyond a run's own (RunStatus): the point never ran to a result.
INVALID = "invalid_config"  # the resolved config fails validation (on the client)
ERROR = "error"  # the point raised on its worker (a bug, or an unexpected input)
WORKER_DIED = "worker_died"  # the worker running it died too often (KilledWorker)
# Statuses that say nothing about the point itself: a resume runs these again.
RETRIED = (WORKER_DIED,)


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RandomDraws(_Schema):
    draws: Annotated[int, Field(ge=0, strict=True)] = Field(
        0, description="0: the grid of the axes; N: N random draws, every axis a distribution."
    )
    seed: Annotated[int, Field(strict=True)] = Field(
        0, description="Seed of the random draws (numpy's default_rng)."
    )


class SweepFile(_Schema):
    """The sweep file's schema."""

    base: str = Field(description="The base experiment config (YAML).")
    axes: dict[str, Any] = Field(
        description="Dotted key (as --set) -> values: a list, {linspace: [a, b, n]}, "
        "{logspace: [a, b, n]} (10^a .. 10^b), {range: [start, stop]} (integers), "
        "{same_as: KEY}; for random draws {uniform: [a, b]}, {loguniform: [a, b]}, "
        "{normal: [mean, std]}, {choice: [...]}."
    )
    random: RandomDraws = Field(default_factory=RandomDraws, description="Grid or draws.")
    name: str | None = Field(None, description="Names the sweep folder (default: file stem).")

    @field_validator("axes")
    @classmethod
    def _axes(cls, axes: dict[str, Any]) -> dict[str, Any]:
        if not axes:
            raise ValueError("needs at least one axis")
        for key, spec in axes.items():
            _parse_axis(key, spec, axes)
        return axes


GRID = ("linspace", "logspace", "range", "same_as")
DRAWN = ("uniform", "loguniform", "normal", "choice", "same_as")


def _pair(key: str, kind: str, value: Any, size: int) -> list[float]:
    if (
        not isinstance(value, list)
        or len(value) != size
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        or not all(math.isfinite(v) for v in value)
    ):
        names = {
            "linspace": "[start, stop, count]",
            "logspace": "[start, stop, count]",
            "range": "[start, stop]",
            "uniform": "[low, high]",
            "loguniform": "[low, high]",
            "normal": "[mean, std]",
        }
        raise ValueError(f"{key}: {kind} must be {names[kind]} (numbers), got {value!r}")
    return value


def _parse_axis(key: str, spec: Any, axes: dict[str, Any]) -> tuple[str, Any]:
    """``(kind, argument)`` of one axis; ValueError("KEY: ...") when it is malformed."""
    if not key or "" in key.split(".") or "=" in key:
        raise ValueError(f"{key!r}: not a dotted key such as plant.A.0.1")
    if isinstance(spec, list):
        if not spec:
            raise ValueError(f"{key}: an empty list of values")
        return "values", spec
    if not isinstance(spec, dict) or len(spec) != 1:
        raise ValueError(
            f"{key}: must be a list of values or a mapping of one of {', '.join(GRID + DRAWN)}"
            f", got {spec!r}"
        )
    ((kind, value),) = spec.items()
    if kind in ("linspace", "logspace"):
        start, stop, count = _pair(key, kind, value, 3)
        if not float(count).is_integer() or count < 1:
            raise ValueError(f"{key}: {kind} count must be a whole number >= 1, got {count!r}")
    elif kind == "range":
        start, stop = _pair(key, kind, value, 2)
        if not (float(start).is_integer() and float(stop).is_integer()) or stop <= start:
            raise ValueError(f"{key}: range must be integers [start, stop) with stop > start")
    elif kind in ("uniform", "loguniform", "normal"):
        low, high = _pair(key, kind, value, 2)
        if kind == "loguniform" and not 0 < low < high:
            raise ValueError(f"{key}: loguniform needs 0 < low < high, got {value!r}")
        if kind == "uniform" and not low < high:
            raise ValueError(f"{key}: uniform needs low < high, got {value!r}")
        if kind == "normal" and not high >= 0:
            raise ValueError(f"{key}: normal needs std >= 0, got {value!r}")
    elif kind == "choice":
        if not isinstance(value, list) or not value:
            raise ValueError(f"{key}: choice must be a non-empty list, got {value!r}")
    elif kind == "same_as":
        if value not in axes or value == key:
            raise ValueError(f"{key}: same_as names no other axis: {value!r}")
        if isinstance(axes[value], dict) and "same_as" in axes[value]:
            raise ValueError(f"{key}: same_as {value}, which is itself a same_as")
    else:
        raise ValueError(f"{key}: unknown axis kind {kind!r}; one of {', '.join(GRID + DRAWN)}")
    return kind, value


def _grid_values(key: str, kind: str, value: Any) -> list:
    if kind == "values":
        return list(value)
    # rounded to 12 significant digits: linspace's 1.0999999999999999 is the 1.1 meant
    if kind == "linspace":
        return [_round(v) for v in np.linspace(value[0], value[1], int(value[2]))]
    if kind == "logspace":
        return [_round(v) for v in np.logspace(value[0], value[1], int(value[2]))]
    if kind == "range":
        return list(range(int(value[0]), int(value[1])))
    raise ValueError(f"{key}: {kind} is a distribution: set random.draws > 0 to draw from it")


def _round(value: float) -> float:
    return float(f"{float(value):.12g}")


def _draw(kind: str, value: Any, rng: np.random.Generator, key: str):
    if kind in ("values", "choice"):
        return copy.deepcopy(value[int(rng.integers(len(value)))])
    if kind == "uniform":
        return float(rng.uniform(value[0], value[1]))
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(value[0]), math.log(value[1]))))
    if kind == "normal":
        return float(rng.normal(value[0], value[1]))
    raise ValueError(f"{key}: {kind} is a grid: random draws need distributions")


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep: the base config mapping and one mapping of axis values a point."""

    name: str
    base_path: Path
    base: dict[str, Any]
    axes: tuple[str, ...]  # every axis key, in the file's order
    points: tuple[dict[str, Any], ...]  # axis key -> value (same_as filled in)
    text: str  # the sweep file as given (copied into the sweep folder)


def _fail(source: str, exc: ValidationError) -> ConfigError:
    error = exc.errors()[0]
    loc = ".".join(str(p) for p in error["loc"])
    msg = error["msg"].removeprefix("Value error, ")
    if error["type"] == "extra_forbidden":
        msg = "unknown key"
    where = f"{loc}: " if loc and not (loc == "axes" and ": " in msg) else ""
    if loc == "axes" and ": " in msg:
        where = "axes."
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return ConfigError(f"{source}: {where}{msg}{more}")


def parse_sweep(text: str, source: str, *, base_dir: Path | None = None) -> Sweep:
    """Parse a sweep file's text. Raises :class:`ConfigError` (one line, naming the field).

    ``base`` is resolved against the working folder, then against ``base_dir`` (the
    sweep file's folder): ``base: configs/ilc_qp.yaml`` works from the repository root
    and ``base: ilc_qp.yaml`` beside the sweep file.
    """
    try:
        data = parse_yaml(text)
    except Exception as exc:  # parse_yaml's errors are YAML's, value and recursion errors
        raise ConfigError(f"{source}: invalid YAML: {yaml_problem(exc, text)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: must be a mapping of keys (base, axes, random)")
    try:
        spec = SweepFile.model_validate(data)
    except ValidationError as exc:
        raise _fail(source, exc) from None
    base_path = Path(spec.base)
    if not base_path.is_absolute() and not base_path.exists() and base_dir is not None:
        if (base_dir / base_path).exists():
            base_path = base_dir / base_path
    try:
        base = read_yaml(base_path)
    except ConfigError as exc:
        raise ConfigError(f"{source}: base: {exc}") from None
    kinds = {key: _parse_axis(key, value, spec.axes) for key, value in spec.axes.items()}
    free = [key for key, (kind, _) in kinds.items() if kind != "same_as"]
    try:
        if spec.random.draws == 0:
            grids = [_grid_values(key, *kinds[key]) for key in free]
            combos = [dict(zip(free, values, strict=True)) for values in itertools.product(*grids)]
        else:
            rng = np.random.default_rng(spec.random.seed)
            combos = [
                {key: _draw(*kinds[key], rng, key) for key in free}
                for _ in range(spec.random.draws)
            ]
    except ValueError as exc:
        raise ConfigError(f"{source}: axes.{exc}") from None
    points = []
    for combo in combos:
        point = {}
        for key, (kind, value) in kinds.items():
            point[key] = copy.deepcopy(combo[value]) if kind == "same_as" else combo[key]
        points.append(point)
    if points:  # a key the base config has no place for is the file's error, not a row's
        try:
            resolve_point(base, points[0])
        except ConfigError as exc:
            raise ConfigError(f"{source}: axes: {str(exc).removeprefix('--set ')}") from None
    name = spec.name or Path(source).stem
    return Sweep(name, base_path, base, tuple(spec.axes), tuple(points), text)


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    return parse_sweep(text, str(path), base_dir=path.parent)


def override_text(key: str, value: Any) -> str:
    """``key=VALUE`` for :func:`ilctrack.config.load.apply_override`: JSON is YAML, and JSON's
    float text round-trips exactly."""
    return f"{key}={json.dumps(value)}"


def resolve_point(base: dict[str, Any], point: dict[str, Any]) -> dict[str, Any]:
    """The config mapping of one point: ``base`` with every axis value set.

    A ``controller.kind`` axis is applied first, and the base controller's fields the new
    law does not have are dropped (ilc_qp's ``solver`` means nothing to mpc); the fields
    the laws share (tolerance, norm, init, max_iterations, ...) are kept."""
    from ilctrack.controllers import REGISTRY

    data = copy.deepcopy(base)
    kind = point.get("controller.kind")
    if kind is not None and kind in REGISTRY:
        controller = dict(data.get("controller") or {})
        fields = REGISTRY[kind].config.model_fields
        data["controller"] = {k: v for k, v in controller.items() if k in fields}
        data["controller"]["kind"] = kind
    for key, value in point.items():
        apply_override(data, override_text(key, value))
    return data


@dataclass(frozen=True)
class Task:
    """One point, ready for a worker: its key, axis values and validated config mapping
    (None, with ``error``, when it does not validate)."""

    key: str
    values: dict[str, Any]
    config: dict[str, Any] | None
    error: str = ""


def _invalid_key(values: dict[str, Any]) -> str:
    text = json.dumps(values, sort_keys=True, default=str)
    return "invalid-" + hashlib.sha256(text.encode()).hexdigest()[:40]


def tasks(sweep: Sweep) -> list[Task]:
    """Resolve every point and validate it against the schema (on the client: a few
    milliseconds a point). Points with the same resolved config share one key and run
    once. The numerical checks on the built problem (``ilctrack.config.load.validate``) run on
    the worker, in :func:`run_point`: a point they refuse is an ``invalid_config`` row."""
    from ilctrack.config.experiment import ExperimentConfig
    from ilctrack.config.load import validate
    from ilctrack.results.metrics import config_dump, config_hash

    out = []
    for i, values in enumerate(sweep.points):
        try:
            data = resolve_point(sweep.base, values)
            try:
                cfg = ExperimentConfig.model_validate(data)
            except (ValidationError, RecursionError):
                validate(data, f"point {i}")  # raises, with the one-line message
                raise AssertionError("validate accepted what the schema refused") from None
        except ConfigError as exc:
            out.append(Task(_invalid_key(values), values, None, str(exc)))
            continue
        out.append(Task(config_hash(cfg), values, config_dump(cfg)))
    return out


def _finite(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def trial_figures(errors: list[float]) -> dict[str, Any]:
    """What a run's error history did: monotone (non-increasing at every trial) and the
    peak transient (the largest error over the first)."""
    if not errors:
        return {"monotone": None, "peak_transient": None}
    finite = all(math.isfinite(e) for e in errors)
    monotone = finite and all(b <= a for a, b in itertools.pairwise(errors))
    peak = None
    if finite and errors[0] > 0:
        peak = max(errors) / errors[0]
    return {"monotone": bool(monotone), "peak_transient": _finite(peak)}


CRITERION_COLUMNS = ("norm_2", "norm_inf", "spectral_radius")


def contraction_figures(cfg) -> dict[str, Any]:
    """Eq. 47's figures (``eq47_*``) and the law's own operator's (``law_*``), null with
    a status when they cannot be given."""
    from ilctrack.criterion.contraction import check_contraction, require_invertible_nominal

    row: dict[str, Any] = {f"{p}_{c}": None for p in ("eq47", "law") for c in CRITERION_COLUMNS}
    row.update(eq47_status=None, eq47_reason="", law_status=None)
    try:
        require_invertible_nominal(cfg)
    except ValueError as exc:
        row.update(eq47_status="not_applicable", eq47_reason=str(exc))
        return row
    report = check_contraction(cfg)
    for key, figure in report.paper.items():
        row[f"eq47_{key}"] = figure.value
    row["eq47_status"] = report.paper.figures.norm_2.status
    row["eq47_reason"] = report.paper.figures.norm_2.reason
    if report.law_operator is not None:
        for key, figure in report.law_operator.items():
            row[f"law_{key}"] = figure.value
        row["law_status"] = report.law_operator.figures.norm_2.status
    return row


def run_point(config: dict[str, Any]) -> dict[str, Any]:
    """One point, on a worker: a pure function from a validated config mapping (JSON
    data, :func:`ilctrack.results.metrics.config_dump`) to a row (JSON data). Never raises: an
    unexpected exception is a row with status ``error``."""
    start = time.perf_counter()
    try:
        import ilctrack.config.load
        import ilctrack.experiment.runner

        try:
            cfg = ilctrack.config.load.validate(config, "point")
        except ilctrack.config.load.ConfigError as exc:  # a numerical check on the built problem
            return {"status": INVALID, "message": str(exc), "wall_time_s": _since(start)}
        from ilctrack.controllers import REGISTRY

        result = ilctrack.experiment.runner.run_experiment(cfg)
        errors = list(result.error_history)
        row: dict[str, Any] = {
            "label": REGISTRY[cfg.controller.kind].label_for(cfg.controller),
            "status": result.status.value,
            "message": result.message,
            "iterations": result.iterations,
            "trials": len(errors),
            "plant_trials": result.plant_trials,
            "first_error": _finite(errors[0]) if errors else None,
            "final_error": _finite(errors[-1]) if errors else None,
            **trial_figures(errors),
        }
        row.update(contraction_figures(cfg))
    except Exception as exc:  # noqa: BLE001 - a point's failure is its row, never the sweep's
        row = {"status": ERROR, "message": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    row["wall_time_s"] = _since(start)
    return row


def _since(start: float) -> float:
    return round(time.perf_counter() - start, 6)


# The table's columns after the key and the axes, in this order.
COLUMNS = (
    "name",
    "controller",
    "label",  # the configured law's label (MPC + ILC-NO), where the kind says too little
    "status",
    "message",
    "iterations",
    "trials",
    "plant_trials",
    "monotone",
    "peak_transient",
    "first_error",
    "final_error",
    "norm",
    "tolerance",
    *(f"eq47_{c}" for c in CRITERION_COLUMNS),
    "eq47_status",
    "eq47_reason",
    *(f"law_{c}" for c in CRITERION_COLUMNS),
    "law_status",
    "wall_time_s",
)


def axis_column(key: str) -> str:
    """The table column of an axis: its dotted key, or ``axis:KEY`` when that is the name
    of a result column (an axis ``controller`` of whole controllers, ``name``)."""
    return f"axis:{key}" if key in COLUMNS or key == "key" else key


def axis_values(values: dict[str, Any]) -> dict[str, Any]:
    return {axis_column(k): v for k, v in values.items()}


def complete_row(task: Task, result: dict[str, Any]) -> dict[str, Any]:
    """The table row of a task: key, axis values, the config's name and law, the result."""
    cfg = task.config or {}
    controller = cfg.get("controller") or {}
    row = {"key": task.key, **axis_values(task.values)}
    row.update(
        name=cfg.get("name"),
        controller=controller.get("kind"),
        norm=controller.get("norm"),
        tolerance=controller.get("tolerance"),
    )
    for column in COLUMNS:
        row.setdefault(column, None)
    row.update(result)
    return row


def failed_row(task: Task, status: str, message: str) -> dict[str, Any]:
    return complete_row(task, {"status": status, "message": message})


class PointStore:
    """Finished points of a sweep: one JSON file a key under ``folder/points``, written
    atomically (a temporary file renamed), so a point is either stored whole or absent."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder) / "points"
        self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def put(self, row: dict[str, Any]) -> None:
        text = json.dumps(row, sort_keys=True, allow_nan=False)
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".", suffix=".partial")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path(row["key"]))
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def get(self, key: str) -> dict[str, Any] | None:
        try:
            return json.loads(self.path(key).read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def finished(self) -> dict[str, dict[str, Any]]:
        """Every stored row that a resume keeps (not the RETRIED statuses), by key."""
        rows = {}
        for path in self.folder.glob("[!.]*.json"):  # not a ".*.partial" being written
            row = self.get(path.stem)
            if row is not None and row.get("status") not in RETRIED:
                rows[path.stem] = row
        return rows


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def numeric_axes(sweep: Sweep) -> list[str]:
    """The axes a convergence map is drawn over (their table columns): numeric, and not a
    ``same_as`` copy of an earlier axis (plant.A.2.3 following plant.A.0.1), with at least
    two values."""
    keys = []
    for key in sweep.axes:
        values = [p[key] for p in sweep.points]
        if not all(_is_number(v) for v in values) or len(set(values)) < 2:
            continue  # a constant is no axis to map over
        if any(all(p[key] == p[other] for p in sweep.points) for other in keys):
            continue
        keys.append(key)
    return [axis_column(k) for k in keys]


def categorical_axes(sweep: Sweep) -> list[str]:
    """Axes that are not numbers (controller.kind, a solver name): one series a value.
    Their table columns."""
    keys = [k for k in sweep.axes if not all(_is_number(p[k]) for p in sweep.points)]
    return [axis_column(k) for k in keys]
