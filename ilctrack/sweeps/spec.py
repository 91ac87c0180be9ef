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
import functools
import hashlib
import itertools
import json
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ilctrack.config.load import (
    ConfigError,
    anchor_paths,
    apply_override,
    parse_yaml,
    read_yaml,
    switch_controller_kind,
    yaml_problem,
)

# Row statuses beyond a run's own (RunStatus): the point never ran to a result.
INVALID = "invalid_config"  # the resolved config fails validation (on the client)
ERROR = "error"  # the point raised on its worker (a bug, or an unexpected input)
WORKER_DIED = "worker_died"  # the worker running it died too often (KilledWorker)
# Statuses that say nothing about the point itself: a resume runs these again.
RETRIED = (WORKER_DIED,)


# The most points a sweep may have (grid or draws), counted from the axes' sizes before
# any value is made: 100,000 points of ~0.1 s each are about 3 hours on 1 core, and the
# client holds one resolved config a point (a few kB each).
MAX_POINTS = 100_000
MAX_NAME_CHARS = 100
# A stored point (points/KEY.json) is a row of ~40 short fields; far below this.
MAX_POINT_BYTES = 1 << 20


def check_name(name: str) -> None:
    """ValueError unless ``name`` can name a folder: one path component, printable."""
    if not name or len(name) > MAX_NAME_CHARS:
        raise ValueError(f"must be 1 to {MAX_NAME_CHARS} characters")
    if "/" in name or "\\" in name:
        raise ValueError(f"{name!r} names a path; a name is one folder name (no / or \\)")
    if name.startswith("."):
        raise ValueError(f"{name!r} starts with a dot (a hidden or partial folder)")
    if any(ord(c) < 0x20 or 0x7F <= ord(c) < 0xA0 for c in name):
        raise ValueError(f"{name!r} holds a control character")


def _all_finite(value: Any) -> bool:
    """Whether every number in ``value`` (nested lists and mappings too) is finite."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, float) and not math.isfinite(item):
            return False
        if isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return True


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
        description="Dotted key (as --set) -> values: a list, {values: [...]}, "
        "{linspace: [a, b, n]}, {logspace: [a, b, n]} (10^a .. 10^b), {range: [start, stop]} "
        "(integers), {same_as: KEY}; for random draws {uniform: [a, b]}, "
        "{loguniform: [a, b]}, {normal: [mean, std]}, {choice: [...]}. A mapping may add "
        "label: TEXT (e.g. velocity gain), the axis's name in summary.md and the figures."
    )
    random: RandomDraws = Field(default_factory=RandomDraws, description="Grid or draws.")
    name: str | None = Field(
        None,
        description="Names the sweep folder (default: file stem): at most "
        f"{MAX_NAME_CHARS} characters, no path separator, no control character, "
        "not starting with a dot.",
    )

    @field_validator("name")
    @classmethod
    def _name(cls, name: str | None) -> str | None:
        if name is not None:
            check_name(name)
        return name

    @field_validator("axes")
    @classmethod
    def _axes(cls, axes: dict[str, Any]) -> dict[str, Any]:
        if not axes:
            raise ValueError("needs at least one axis")
        for key, spec in axes.items():
            _parse_axis(key, spec, axes)
        return axes


GRID = ("values", "linspace", "logspace", "range", "same_as")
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
    if isinstance(spec, dict) and "label" in spec:
        axis_label(key, spec)  # a label that is not a text is the file's error
        spec = {k: v for k, v in spec.items() if k != "label"}
        if not spec:
            raise ValueError(f"{key}: a label names values: {{values: [...], label: TEXT}}")
    if isinstance(spec, list):
        if not spec:
            raise ValueError(f"{key}: an empty list of values")
        if not _all_finite(spec):
            raise ValueError(f"{key}: a value is NaN or infinite; axis values must be finite")
        return "values", spec
    if not isinstance(spec, dict) or len(spec) != 1:
        raise ValueError(
            f"{key}: must be a list of values or a mapping of one of {', '.join(GRID + DRAWN)}"
            f", got {spec!r}"
        )
    ((kind, value),) = spec.items()
    if kind == "values":
        if not isinstance(value, list) or not value:
            raise ValueError(f"{key}: values must be a non-empty list, got {value!r}")
    elif kind in ("linspace", "logspace"):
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
        if not _all_finite(value):
            raise ValueError(f"{key}: a choice is NaN or infinite; axis values must be finite")
    elif kind == "same_as":
        if value not in axes or value == key:
            raise ValueError(f"{key}: same_as names no other axis: {value!r}")
        if isinstance(axes[value], dict) and "same_as" in axes[value]:
            raise ValueError(f"{key}: same_as {value}, which is itself a same_as")
    else:
        raise ValueError(f"{key}: unknown axis kind {kind!r}; one of {', '.join(GRID + DRAWN)}")
    return kind, value


def axis_label(key: str, spec: Any) -> str | None:
    """The ``label:`` of an axis mapping (None without one); ValueError when not a text."""
    if not isinstance(spec, dict) or "label" not in spec:
        return None
    text = spec["label"]
    if not isinstance(text, str) or not text.strip() or len(text) > 200:
        raise ValueError(f"{key}: label must be a short non-empty text, got {text!r}")
    return text.strip()


def _axis_size(kind: str, value: Any) -> int:
    """How many values a grid axis has, from its spec alone (nothing allocated)."""
    if kind == "values":
        return len(value)
    if kind in ("linspace", "logspace"):
        return int(value[2])
    if kind == "range":
        return int(value[1]) - int(value[0])
    return 1  # same_as follows another axis; a distribution has no grid size


def count_points(axes: dict[str, tuple[str, Any]], draws: int) -> int:
    """The number of points of a sweep: ``draws``, or the product of the grid axes'
    sizes (a ``same_as`` axis adds none). Computed before any point is made."""
    if draws:
        return draws
    return math.prod(_axis_size(kind, value) for kind, value in axes.values())


def _grid_values(key: str, kind: str, value: Any) -> list:
    if kind == "values":
        return list(value)
    # rounded to 12 significant digits: linspace's 1.0999999999999999 is the 1.1 meant
    if kind == "linspace":
        return [_round(v) for v in np.linspace(value[0], value[1], int(value[2]))]
    if kind == "logspace":
        with np.errstate(over="ignore"):  # an overflow is refused by the caller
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
        if not math.isfinite(value[1] - value[0]):
            raise ValueError(f"{key}: uniform's span {value!r} overflows; narrow it")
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
    labels: dict[str, str] = field(default_factory=dict)  # axis key -> its label:, if given

    def column_labels(self) -> dict[str, str]:
        """Table column of an axis (:func:`axis_column`) -> its label, for axes with one."""
        return {axis_column(key): text for key, text in self.labels.items()}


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
    anchor_paths(base, base_path.parent)  # its files are relative to the base config's folder
    kinds = {key: _parse_axis(key, value, spec.axes) for key, value in spec.axes.items()}
    free = [key for key, (kind, _) in kinds.items() if kind != "same_as"]
    count = count_points(kinds, spec.random.draws)
    if count > MAX_POINTS:
        what = (
            f"random.draws is {count}"
            if spec.random.draws
            else "the grid has "
            + (
                " x ".join(str(_axis_size(*kinds[k])) for k in free) + " = "
                if len(free) > 1
                else ""
            )
            + f"{count} points"
        )
        raise ConfigError(f"{source}: {what}; a sweep has at most {MAX_POINTS} points")
    try:
        if spec.random.draws == 0:
            grids = [_grid_values(key, *kinds[key]) for key in free]
            for key, values in zip(free, grids, strict=True):
                if not _all_finite(values):  # logspace: [0, 400, 3] overflows to inf
                    raise ValueError(f"{key}: makes a value that is not finite (overflow)")
            combos = [dict(zip(free, values, strict=True)) for values in itertools.product(*grids)]
        else:
            rng = np.random.default_rng(spec.random.seed)
            combos = []
            for _ in range(spec.random.draws):
                combo = {key: _draw(*kinds[key], rng, key) for key in free}
                for key, value in combo.items():
                    if not _all_finite(value):  # uniform: [-1e308, 1e308] spans inf
                        raise ValueError(f"{key}: drew a value that is not finite (overflow)")
                combos.append(combo)
    except ValueError as exc:
        raise ConfigError(f"{source}: axes.{exc}") from None
    except OverflowError as exc:  # loguniform's exp, normal's range
        raise ConfigError(f"{source}: axes: a value overflows: {exc}") from None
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
        unknown = unknown_axis_keys(base, points, spec.axes)
        if unknown:
            key, hint = unknown[0]
            raise ConfigError(f"{source}: axes.{key}: unknown key{hint}")
    name = spec.name or Path(source).stem
    labels = {key: axis_label(key, value) for key, value in spec.axes.items()}
    labels = {key: text for key, text in labels.items() if text is not None}
    return Sweep(name, base_path, base, tuple(spec.axes), tuple(points), text, labels)


def _dotted_keys(data: Any, prefix: str = "") -> list[str]:
    """Every dotted key of config data (``plant.A.0.1``; list items by index)."""
    keys, stack = [], [(prefix, data)]
    while stack:
        path, item = stack.pop()
        if path:
            keys.append(path)
        if isinstance(item, dict):
            stack.extend((f"{path}.{k}" if path else str(k), v) for k, v in item.items())
        elif isinstance(item, list):
            stack.extend((f"{path}.{i}" if path else str(i), v) for i, v in enumerate(item))
    return keys


def _names_key(loc: tuple, parts: list[str]) -> bool:
    """Whether a pydantic error location names the dotted key ``parts`` (or a key under
    it): the key's parts appear in order in ``loc``, which ends at one of them (a union's
    tag, ``controller.ilc_qp.tolerence``, is a part of ``loc`` but not of the key)."""
    where = [str(p) for p in loc]
    for end in range(1, len(parts) + 1):
        head, found = parts[:end], 0
        for item in where:
            if found < len(head) and item == head[found]:
                found += 1
        if found == len(head) and where and where[-1] == head[-1]:
            return True
    return False


def unknown_axis_keys(
    base: dict[str, Any], points: tuple[dict[str, Any], ...] | list, axes: dict[str, Any]
) -> list[tuple[str, str]]:
    """The axis keys the schema has no field for, each with a did-you-mean hint: a key is
    unknown when it is an unknown key (``extra_forbidden``) in every kind of point (one
    point a distinct combination of the ``*.kind`` axes: ``controller.kp`` is a key of
    ilc_pd, not of ilc_qp). The choices for the hint are the dotted keys of the base
    config as the schema fills it in (defaults included)."""
    import difflib

    from ilctrack.config.experiment import ExperimentConfig

    kind_axes = [k for k in axes if k == "kind" or k.endswith(".kind")]
    seen, samples = set(), []
    for point in points:
        tag = json.dumps([point.get(k) for k in kind_axes], sort_keys=True, default=str)
        if tag not in seen:
            seen.add(tag)
            samples.append(point)
    unknown_everywhere: set[str] | None = None
    from ilctrack.results.folders import sigint_held

    for point in samples:
        try:
            with sigint_held():  # pydantic turns a Ctrl-C in a discriminator into a warning
                ExperimentConfig.model_validate(resolve_point(base, point))
            return []  # one kind of point knows every key
        except (ValidationError, RecursionError) as exc:
            errors = exc.errors() if isinstance(exc, ValidationError) else []
        except ConfigError:
            continue
        extra = [tuple(e["loc"]) for e in errors if e["type"] == "extra_forbidden"]
        here = {k for k in axes if any(_names_key(loc, k.split(".")) for loc in extra)}
        unknown_everywhere = here if unknown_everywhere is None else unknown_everywhere & here
    if not unknown_everywhere:
        return []
    try:
        from ilctrack.results.metrics import config_dump

        choices = _dotted_keys(config_dump(ExperimentConfig.model_validate(base)))
    except (ValidationError, RecursionError):
        choices = _dotted_keys(base)
    out = []
    for key in (k for k in axes if k in unknown_everywhere):
        guess = difflib.get_close_matches(key, choices, n=1)
        out.append((key, f"; did you mean {guess[0]!r}?" if guess else ""))
    return out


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
    data = copy.deepcopy(base)
    if "controller.kind" in point:
        switch_controller_kind(data, point["controller.kind"])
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
    from ilctrack.results.folders import sigint_held
    from ilctrack.results.metrics import config_dump, config_hash

    out = []
    for i, values in enumerate(sweep.points):
        try:
            data = resolve_point(sweep.base, values)
            try:
                # pydantic turns a Ctrl-C inside a union's discriminator into a printed
                # warning and goes on: held back until the point is validated
                with sigint_held():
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
    from ilctrack.criterion.contraction import check_contraction, require_computable

    row: dict[str, Any] = {f"{p}_{c}": None for p in ("eq47", "law") for c in CRITERION_COLUMNS}
    row.update(eq47_status=None, eq47_reason="", law_status=None)
    try:
        require_computable(cfg)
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
    row["ilctrack_version"] = ilctrack_version()
    return row


def run_points(configs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`run_point` of each config, in order: one Dask task runs a batch of points
    (:func:`ilctrack.sweeps.run.batch_size`), so the per-task cost is paid once a batch."""
    return [run_point(config) for config in configs]


@functools.cache
def ilctrack_version() -> str:
    """The version of the ilctrack computing a row (a worker's may differ from the
    client's on a shared cluster: each row records its own)."""
    import ilctrack

    return str(ilctrack.__version__)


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
    "ilctrack_version",  # of the process that computed the row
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
    if not row.get("ilctrack_version"):  # a row made on the client (invalid, worker died)
        row["ilctrack_version"] = ilctrack_version()
    return row


def failed_row(task: Task, status: str, message: str) -> dict[str, Any]:
    return complete_row(task, {"status": status, "message": message})


def read_bounded(path: str | Path, limit: int) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes, by the package's one bounded
    reader (:func:`ilctrack.core.files.read_bytes`). ValueError (one line, without the path:
    the caller names the file) for a larger file or one that is not a regular file (a FIFO
    or /dev/zero would never end); OSError as the system gives it."""
    from ilctrack.core.files import UnreadableFile, read_bytes

    try:
        return read_bytes(path, limit=limit, what="sweep file", regular_only=True)
    except UnreadableFile as exc:
        if exc.why.startswith(("no such file", "cannot read")):
            raise (
                FileNotFoundError(exc.why) if exc.why.startswith("no such") else OSError(exc.why)
            ) from None
        raise ValueError(exc.why) from None


def _size_text(nbytes: int) -> str:
    return f"{nbytes >> 20} MB" if nbytes >= 1 << 20 else f"{nbytes} bytes"


ROW_HASH = "row_sha256"  # stored beside a row (points/KEY.json), never in the table


def row_hash(row: dict[str, Any]) -> str:
    """SHA-256 of a row's canonical JSON (sorted keys), its own hash field left out."""
    text = json.dumps(
        {k: v for k, v in row.items() if k != ROW_HASH},
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )
    return hashlib.sha256(text.encode()).hexdigest()


class CorruptPoint(ValueError):
    """A stored point that is not what ilctrack wrote: edited, truncated, not a row.
    ``str()`` is one line naming the file."""

    def __init__(self, path: Path, why: str) -> None:
        super().__init__(
            f"{path}: {why}; not a point this sweep stored (delete the file to compute "
            "the point again)"
        )
        self.path = path


def _check_row(path: Path, raw: bytes) -> dict[str, Any]:
    try:
        row = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise CorruptPoint(path, "not JSON text") from None
    if not isinstance(row, dict) or not row:
        what = "an empty object" if row == {} else f"a JSON {type(row).__name__}"
        raise CorruptPoint(path, f"{what}, not a row")
    if row.get("key") != path.stem:
        raise CorruptPoint(path, "its key is not its file name")
    if not isinstance(row.get("status"), str):
        raise CorruptPoint(path, "no status")
    if ROW_HASH not in row:
        raise CorruptPoint(path, f"no {ROW_HASH} (not written by this ilctrack)")
    try:
        expected = row_hash(row)
    except (TypeError, ValueError):  # NaN in a row ilctrack never writes
        raise CorruptPoint(path, "a value that is not strict JSON") from None
    if row[ROW_HASH] != expected:
        raise CorruptPoint(path, "edited since it was stored (its hash does not match)")
    return row


class PointStore:
    """Finished points of a sweep: one JSON file a key under ``folder/points``, written
    atomically (a temporary file renamed), so a point is either stored whole or absent.

    Each row is stored with :data:`ROW_HASH`, the SHA-256 of the rest of it, and a row's
    ``key`` is the hash of the resolved config it was computed from
    (:func:`ilctrack.results.metrics.config_hash`): a resume uses a stored row only when
    both match (an edited row raises :class:`CorruptPoint`; a row of another config has
    another key, and is not looked up)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder) / "points"
        self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def put(self, row: dict[str, Any]) -> None:
        row = {k: v for k, v in row.items() if k != ROW_HASH}
        row[ROW_HASH] = row_hash(row)
        text = json.dumps(row, sort_keys=True, allow_nan=False)
        from ilctrack.core.files import write_atomic

        write_atomic(self.path(row["key"]), text)

    def get(self, key: str) -> dict[str, Any] | None:
        """The stored row of ``key`` (without its hash), None when there is none;
        CorruptPoint when the file is not a row this store wrote."""
        path = self.path(key)
        try:
            raw = read_bounded(path, MAX_POINT_BYTES)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise CorruptPoint(path, f"cannot read: {exc.strerror or exc}") from None
        except ValueError as exc:
            raise CorruptPoint(path, str(exc)) from None
        row = _check_row(path, raw)
        row.pop(ROW_HASH)
        return row

    def finished(self, keys: set[str] | None = None) -> dict[str, dict[str, Any]]:
        """Every stored row that a resume keeps (not the RETRIED statuses), by key; only
        those of ``keys`` when given (the points of the sweep being run)."""
        rows = {}
        for path in self.folder.glob("[!.]*.json"):  # not a ".*.tmp" being written
            if keys is not None and path.stem not in keys:
                continue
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


def versions(rows: list[dict[str, Any]]) -> dict[str, int]:
    """ilctrack version -> how many rows it computed (a resume may mix versions)."""
    return dict(Counter(str(row.get("ilctrack_version")) for row in rows))


def versions_text(rows: list[dict[str, Any]]) -> str | None:
    """One line when the rows were computed by more than one ilctrack version."""
    counts = versions(rows)
    if len(counts) < 2:
        return None
    parts = ", ".join(f"{v} ({n} points)" for v, n in sorted(counts.items()))
    return f"the rows of this sweep were computed by different ilctrack versions: {parts}"
