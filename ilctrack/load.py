"""Read a config file, apply ``--set`` overrides, validate; every failure is one line.

:class:`ConfigError` carries a message of the form ``FILE: dotted.field: what is wrong``.
"""

from __future__ import annotations

import difflib
import re
import reprlib
import sys
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from ilctrack.build import build_experiment
from ilctrack.config import ExperimentConfig


class ConfigError(ValueError):
    """A config that cannot be used; ``str()`` is one line for the user."""

    def __init__(self, message: str) -> None:
        # A file name or a value may hold a line break; the message stays one line.
        super().__init__(message.replace("\r", "\\r").replace("\n", "\\n"))


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, made to read configs as YAML 1.2 does and to refuse what
    PyYAML lets through silently:

    * ``1e-9`` is a number (YAML 1.1, PyYAML's default, wants ``1.0e-9`` and would hand
      ``1e-9`` over as a string);
    * ``2024-01-01`` is a string, not a date (configs have no dates; a name may look so);
    * a key given twice in one mapping is an error (PyYAML keeps the last one).
    """

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, TypeError, OverflowError) as exc:
            # `!!int abc`, an integer of over 4300 digits, ...: say where
            problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            if "integer string conversion" in problem:
                problem = f"an integer of more than {sys.get_int_max_str_digits()} digits"
            raise yaml.constructor.ConstructorError(None, None, problem, node.start_mark) from None

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            first: dict[Any, yaml.Mark] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue  # `<<: *defaults` may be overridden by the keys beside it
                key = self.construct_object(key_node, deep=True)
                try:
                    seen = key in first
                except TypeError:
                    continue  # an unhashable key: SafeConstructor reports it
                if seen:
                    raise yaml.constructor.ConstructorError(
                        None,
                        None,
                        f"duplicate key {key!r} (first given on line {first[key].line + 1})",
                        key_node.start_mark,
                    )
                first[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


_Loader.yaml_implicit_resolvers = {
    start: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:timestamp"]
    for start, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def parse_yaml(text: str):
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass


def _line_column(text: str, index: int) -> str:
    line = text.count("\n", 0, index) + 1
    column = index - (text.rfind("\n", 0, index) + 1) + 1
    return f"line {line}, column {column}"


def _yaml_problem(exc: Exception, text: str) -> str:
    """One line for a failure of :func:`parse_yaml`: where, and what."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = exc.problem or exc.context or str(exc).splitlines()[0]
        if "'\\t'" in problem:
            problem += " (YAML indents with spaces, never tabs)"
        return f"{where}{problem}"
    if isinstance(exc, yaml.reader.ReaderError):
        char = exc.character if isinstance(exc.character, int) else ord(exc.character)
        return f"{_line_column(text, exc.position)}: character #x{char:04x} is not allowed"
    if isinstance(exc, RecursionError):
        return "nested too deeply"
    # a constructor refusing its text: `!!int abc`, an integer of over 4300 digits, ...
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


_PARSE_ERRORS = (yaml.YAMLError, ValueError, TypeError, OverflowError, RecursionError)


def read_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        column = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(
            f"{path}: not UTF-8 text: line {line}, column {column}: "
            f"byte 0x{raw[exc.start]:02x} ({exc.reason})"
        ) from None
    try:
        data = parse_yaml(text)
    except _PARSE_ERRORS as exc:
        raise ConfigError(f"{path}: invalid YAML: {_yaml_problem(exc, text)}") from None
    if data is None:
        raise ConfigError(f"{path}: is empty; a config is a mapping of keys (name, dt, plant, ...)")
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: must be a mapping of keys (name, dt, plant, ...), got {_shown(data)}"
        )
    return data


def apply_override(data: dict[str, Any], override: str) -> None:
    """``a.b.c=VALUE``: set that dotted key to the YAML-parsed VALUE (list items by index)."""
    key, sep, raw = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {override}: expected KEY=VALUE, e.g. controller.tolerance=0.001")
    parts = key.split(".")
    if "" in parts:
        raise ConfigError(f"--set {override}: {key!r} has an empty part between dots")
    try:
        value = parse_yaml(raw)
    except _PARSE_ERRORS as exc:
        raise ConfigError(
            f"--set {override}: the value is not valid YAML: {_yaml_problem(exc, raw)}"
        ) from None
    node: Any = data
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            if not re.fullmatch(r"[0-9]+", part) or int(part) >= len(node):
                valid = f"0 to {len(node) - 1}" if node else "none: it is empty"
                raise ConfigError(
                    f"--set {override}: {'.'.join(parts[:i])} is a list of {len(node)}; "
                    f"{part!r} is not one of its indices ({valid})"
                )
            index = int(part)
        else:
            index = part
            if not last and node.get(part) is None:
                node[part] = {}
        if last:
            node[index] = value
            return
        node = node[index]
        if not isinstance(node, dict | list):
            raise ConfigError(
                f"--set {override}: {'.'.join(parts[: i + 1])} is a value ({_shown(node)}), "
                f"not a mapping or a list, so it has no {parts[i + 1]!r}"
            )


_REPR = reprlib.Repr()
_REPR.maxstring = 40
_REPR.maxother = 40
_REPR.maxlist = _REPR.maxtuple = 6
_REPR.maxdict = 4
_REPR.maxlevel = 3


def _shown(value: Any) -> str:
    """A short repr of a user's value: bounded for long or nested (or aliased) input."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 160:
        return f"an integer of {int(value.bit_length() * 0.30103)} digits"
    try:
        return _REPR.repr(value)
    except (ValueError, RecursionError):  # an int of > 4300 digits inside a list
        return _kind_of(value)


def _kind_of(value: Any) -> str:
    return {dict: "a mapping", list: "a list", str: "a string", bool: "a boolean"}.get(
        type(value), type(value).__name__
    )


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (through Optional, Union, list, ...)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out.extend(_models_in(arg))
    return out


def _containers(annotation: Any) -> list[Any]:
    """The list and tuple types an annotation can hold, outermost first."""
    origin = typing.get_origin(annotation)
    if origin in (list, tuple):
        return [annotation]
    out = []
    for arg in typing.get_args(annotation):
        out.extend(_containers(arg))
    return out


def _is_matrix(annotation: Any) -> bool:
    return any(
        typing.get_origin(c) is list and _containers(typing.get_args(c)[0])
        for c in _containers(annotation)
    )


def _tuple_length(annotation: Any) -> int | None:
    for c in _containers(annotation):
        if typing.get_origin(c) is tuple and Ellipsis not in typing.get_args(c):
            return len(typing.get_args(c))
    return None


class _Where(typing.NamedTuple):
    path: list[str]  # the dotted location, without union tags
    holder: type[BaseModel]  # the model that has the last named field
    field: Any  # the annotation of that field (None if it is unknown)
    indices: int  # list indices after the last named field
    models: list[type[BaseModel]]  # what the value at the location can be, if models
    plain_union: bool  # the location ends in the tag of a union of plain types (a weight)


def _walk(loc: tuple) -> _Where:
    """Follow a pydantic error location through the schema, dropping union tags
    (``controller.ilc_qp.tolerance`` is ``controller.tolerance`` to the user)."""
    holder: type[BaseModel] = ExperimentConfig
    models: list[type[BaseModel]] = [ExperimentConfig]
    field: Any = None
    path: list[str] = []
    indices = 0
    plain_union = False
    for part in loc:
        plain_union = False
        tags = {c.model_fields["kind"].default: c for c in models if "kind" in c.model_fields}
        if len(models) > 1 and isinstance(part, str) and part in tags:
            models = [tags[part]]
        elif isinstance(part, str) and len(models) == 1:
            holder = models[0]
            info = holder.model_fields.get(part)
            field = info.annotation if info is not None else None
            models = _models_in(field)
            path.append(part)
            indices = 0
        elif isinstance(part, str):
            plain_union = True  # Weight: 'number' or 'matrix'
        else:
            path.append(str(part))
            indices += 1
    return _Where(path, holder, field, indices, models, plain_union)


def _kinds(models: list[type[BaseModel]]) -> str:
    return ", ".join(repr(c.model_fields["kind"].default) for c in models)


def _did_you_mean(word: Any, choices: list[str]) -> str:
    guess = difflib.get_close_matches(str(word), choices, n=1)
    return f"; did you mean {guess[0]!r}?" if guess else ""


def _describe(error: dict) -> str:
    loc = tuple(error["loc"])
    at = _walk(loc)
    where = ".".join(at.path)
    kind, msg, got = error["type"], error["msg"], error.get("input")
    ctx = error.get("ctx") or {}
    fields = list(at.holder.model_fields)
    if kind == "extra_forbidden":
        hint = _did_you_mean(loc[-1], fields) or f"; known keys: {', '.join(fields)}"
        return f"{where}: unknown key{hint}"
    if kind == "invalid_key":
        return f"{where}: keys must be names, such as {fields[0]!r}"
    if kind == "missing" and at.indices == 1 and _tuple_length(at.field):
        parent = ".".join(at.path[:-1])
        return f"{parent}: must have {_tuple_length(at.field)} entries, got {_shown(got)}"
    if kind == "missing":
        return f"{where}: required, but missing"
    if kind in ("too_long", "too_short") and "actual_length" in ctx:
        n = ctx.get("max_length") if kind == "too_long" else ctx.get("min_length")
        return f"{where}: must have {n} entries, got {ctx['actual_length']}: {_shown(got)}"
    if kind in ("model_type", "model_attributes_type", "dict_type") and at.models:
        if len(at.models) > 1:
            what = f"with a 'kind', one of {_kinds(at.models)}"
        else:
            what = f"of keys {', '.join(at.models[0].model_fields)}"
        return f"{where}: must be a mapping {what}, got {_shown(got)}"
    if kind == "union_tag_invalid":
        tag = got.get("kind") if isinstance(got, dict) else got
        hint = _did_you_mean(tag, [c.model_fields["kind"].default for c in at.models])
        return f"{where}.kind: {_shown(tag)} is not one of {_kinds(at.models)}{hint}"
    if kind == "union_tag_not_found":
        return f"{where}: needs a 'kind', one of {_kinds(at.models)}"
    if kind == "literal_error":
        hint = _did_you_mean(got, re.findall(r"'([^']*)'", str(ctx.get("expected", ""))))
        return f"{where}: input should be {ctx.get('expected')}, got {_shown(got)}{hint}"
    if kind == "list_type" and at.indices == 1 and _is_matrix(at.field):
        parent = ".".join(at.path[:-1])
        return (
            f"{parent}: must be a matrix, a list of rows such as [[1, 0], [0, 1]]; "
            f"row {at.path[-1]} is {_shown(got)}"
        )
    if at.plain_union and kind == "float_type":
        what = "a number (s, meaning s I) or a matrix (a list of rows)"
        return f"{where}: must be {what}, got {_shown(got)}"
    if kind == "float_type" and isinstance(got, int) and not isinstance(got, bool):
        # a YAML integer beyond the float range (~1.8e308)
        return f"{where}: input should be a finite number, got {_shown(got)}"
    if kind == "string_pattern_mismatch" and at.path == ["name"]:
        return (
            f"{where}: may hold only letters, digits, '_', '.' and '-' (it names the result "
            f"folder), got {_shown(got)}"
        )
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
        # Cross-field checks name their own field: "x0: must have ..."
        return f"{where}: {msg}" if where else msg
    # pydantic's "..., got a number with a fractional part": the value itself says it
    msg = msg.split(", got ")[0]
    return f"{where}: {msg[0].lower() + msg[1:]}, got {_shown(got)}"


def _from_override(message: str, overrides: typing.Iterable[str]) -> str:
    """`` (set by --set KEY=VALUE)`` when that override set the field the message is about."""
    field = message.split(": ", 1)[0]
    for override in overrides:
        key = override.partition("=")[0].strip()
        if field == key or field.startswith(key + ".") or key.startswith(field + "."):
            return f" (set by --set {override})"
    return ""


def validate(
    data: dict[str, Any], source: str, overrides: typing.Iterable[str] = ()
) -> ExperimentConfig:
    try:
        cfg = ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        # An unknown key first: a misspelt key also makes the one it meant "missing".
        errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
        messages = [_describe(error) for error in errors]
        fields = {m.split(": ", 1)[0] for m in messages}
        more = f" (and {len(fields) - 1} more)" if len(fields) > 1 else ""
        first = messages[0] + _from_override(messages[0], overrides)
        raise ConfigError(f"{source}: {first}{more}") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None
    # The numerical checks on the built problem (each law's own, and what a run costs);
    # the run reuses what they built.
    try:
        build_experiment(cfg)
    except ValueError as exc:
        message = str(exc)
        raise ConfigError(f"{source}: {message}{_from_override(message, overrides)}") from None
    return cfg


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Read, override, validate. Raises ConfigError with a one-line message."""
    data = read_yaml(path)
    for override in overrides:
        try:
            apply_override(data, override)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    return validate(data, str(path), overrides)
