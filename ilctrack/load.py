"""Read a config file, apply ``--set`` overrides, validate; every failure is one line.

:class:`ConfigError` carries a message of the form ``FILE: dotted.field: what is wrong``.
"""

from __future__ import annotations

import difflib
import re
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from ilctrack.config import ExperimentConfig


class ConfigError(ValueError):
    """A config that cannot be used; ``str()`` is one line for the user."""


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, reading ``1e-9`` as a number as YAML 1.2 does (YAML 1.1,
    PyYAML's default, wants ``1.0e-9`` and would hand ``1e-9`` over as a string)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def parse_yaml(text: str):
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass


def read_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a config file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        data = parse_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}: invalid YAML: {where}{problem}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: must be a mapping of keys (name, dt, plant, ...), got {type(data).__name__}"
        )
    return data


def apply_override(data: dict[str, Any], override: str) -> None:
    """``a.b.c=VALUE``: set that dotted key to the YAML-parsed VALUE (list items by index)."""
    key, sep, raw = override.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {override}: expected KEY=VALUE, e.g. controller.tolerance=0.001")
    try:
        value = parse_yaml(raw)
    except yaml.YAMLError:
        raise ConfigError(f"--set {override}: the value is not valid YAML") from None
    parts = key.strip().split(".")
    node: Any = data
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(f"--set {key}: {part!r} is not an index of a list of {len(node)}")
            if last:
                node[int(part)] = value
            else:
                node = node[int(part)]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                if not isinstance(node.get(part), dict | list):
                    node[part] = {}
                node = node[part]
        else:
            raise ConfigError(f"--set {key}: {'.'.join(parts[:i])} is a value, not a mapping")


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (through Optional, Union, list, ...)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out.extend(_models_in(arg))
    return out


def _walk(loc: tuple) -> tuple[list[str], list[str]]:
    """The dotted path of a pydantic error location without union tags, and the field
    names of the model that holds its last element."""
    model: type[BaseModel] | None = ExperimentConfig
    clean: list[str] = []
    fields: list[str] = list(ExperimentConfig.model_fields)
    i = 0
    while i < len(loc):
        part = loc[i]
        clean.append(str(part))
        i += 1
        if isinstance(part, int) or model is None:
            continue
        fields = list(model.model_fields)
        info = model.model_fields.get(part)
        if info is None:
            model = None
            continue
        candidates = _models_in(info.annotation)
        tags = {c.model_fields["kind"].default: c for c in candidates if "kind" in c.model_fields}
        if len(candidates) > 1 and i < len(loc) and loc[i] in tags:
            model = tags[loc[i]]
            i += 1
        else:
            model = candidates[0] if candidates else None
    return clean, fields


def _describe(error: dict) -> str:
    clean, fields = _walk(tuple(error["loc"]))
    where = ".".join(clean)
    kind, msg = error["type"], error["msg"]
    if kind == "extra_forbidden":
        guess = difflib.get_close_matches(str(error["loc"][-1]), fields, n=1)
        hint = f"; did you mean {guess[0]!r}?" if guess else f"; known keys: {', '.join(fields)}"
        return f"{where}: unknown key{hint}"
    if kind == "missing":
        return f"{where}: required, but missing"
    if kind == "union_tag_invalid":
        expected = error.get("ctx", {}).get("expected_tags", "")
        return f"{where}.kind: {error['input'].get('kind')!r} is not one of {expected}"
    if kind == "union_tag_not_found":
        return f"{where}: needs a 'kind'"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
        # Cross-field checks name their own field: "x0: must have ..."
        return f"{where}: {msg}" if where else msg
    got = error.get("input")
    shown = (
        repr(got) if not isinstance(got, dict | list) or len(repr(got)) < 60 else type(got).__name__
    )
    return f"{where}: {msg[0].lower() + msg[1:]}, got {shown}"


def validate(data: dict[str, Any], source: str) -> ExperimentConfig:
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ConfigError(f"{source}: {_describe(errors[0])}{more}") from None


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Read, override, validate. Raises ConfigError with a one-line message."""
    data = read_yaml(path)
    for override in overrides:
        apply_override(data, override)
    return validate(data, str(path))
