"""Read a config file, apply ``--set`` overrides, validate; every failure is one line.

:class:`ConfigError` carries a message of the form ``FILE: dotted.field: what is wrong``.

YAML is parsed by libyaml (PyYAML's ``CSafeLoader``): a 500 x 500 matrix reads in some
1.5 s instead of 15-19 s with PyYAML's pure-Python parser, an 11 MB reference in 13-30 s
instead of 90-110 s (a shared 2-core machine). A file libyaml refuses is parsed again by
the pure-Python parser, whose messages are fuller. ruamel.yaml, YAML 1.2 natively, was measured
and not taken: its pure-Python parser read a 500 x 500 matrix 1.7 times slower than
PyYAML's (26 s against 15 s), its C extension is libyaml again, and the two YAML 1.2
points configs need (``1e-9`` is a number, dates are text) are two resolver lines here.
"""

from __future__ import annotations

import difflib
import re
import reprlib
import sys
import types
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import to_jsonable_python

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.core.files import UnreadableFile, read_text
from ilctrack.core.textsafe import printable
from ilctrack.experiment.build import build_experiment

# Bounds that keep a valid config working (a reference of 10^6 samples of 2 outputs is
# 3 million values in some 30 MB) and stop a file from filling memory before it is used.
MAX_CONFIG_BYTES = 64 * 2**20
# Scalars, lists and mappings, counted as written and again with every YAML alias
# expanded: libyaml keeps some 300 bytes per value, and a 300 KB file of aliased rows
# expands to a 10000 x 10000 matrix.
MAX_VALUES = 5_000_000
# A FIFO or standard input is read with the bounds of ilctrack.core.files: each wait for
# more bytes and the whole read end by a deadline.
# A file libyaml refuses is parsed again by the pure-Python parser for its fuller
# message only up to this size (that parser takes some 15 s for a megabyte).
_REPARSE_LIMIT = 256 * 1024


class ConfigError(ValueError):
    """A config that cannot be used; ``str()`` is one line for the user."""

    def __init__(self, message: str) -> None:
        # A file name, a key or a value may hold a line break or a terminal escape:
        # the message stays one line and prints as text.
        super().__init__(printable(message))


class _TooLarge(ValueError):
    """A YAML text over MAX_VALUES; ``str()`` says so without naming the file."""


_INT_TAG = "tag:yaml.org,2002:int"
_FLOAT_TAG = "tag:yaml.org,2002:float"
# Numbers that every resolver of PyYAML's and ours reads alike: decimal integers without
# a leading zero (YAML 1.1 reads 017 as octal) and decimals with a point or an exponent.
_PLAIN_INT = re.compile(r"[-+]?(?:0|[1-9][0-9]*)\Z")
_PLAIN_FLOAT = re.compile(r"[-+]?[0-9]+(?:\.[0-9]*(?:[eE][-+]?[0-9]+)?|[eE][-+]?[0-9]+)\Z")


class _ConfigRules:
    """What ilctrack's loaders add to PyYAML's safe loader: configs read as YAML 1.2
    does, and PyYAML's silent leniencies refused.

    * ``1e-9`` is a number (YAML 1.1, PyYAML's default, wants ``1.0e-9`` and would hand
      ``1e-9`` over as a string);
    * ``2024-01-01`` is a string, not a date (configs have no dates; a name may look so);
    * a key given twice in one mapping is an error (PyYAML keeps the last one);
    * more than MAX_VALUES values as written is an error, raised while the parser builds
      them (``resolve`` is called for every value without an explicit ``!tag``; those
      with one are counted in advance, by their ``!``).
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self.values_left = MAX_VALUES - stream.count("!")
        if self.values_left < 0:
            raise _TooLarge(f"holds more than {MAX_VALUES} tagged values; at most {MAX_VALUES}")

    def resolve(self, kind: type, value: Any, implicit: Any) -> str:
        self.values_left -= 1
        if self.values_left < 0:
            raise _TooLarge(f"holds more than {MAX_VALUES} values; at most {MAX_VALUES}")
        # The plain numbers of a matrix, without PyYAML's loop over its resolvers: the
        # tags it would give (tests/test_hardening2.py checks that they agree).
        if kind is yaml.ScalarNode and implicit[0]:
            if _PLAIN_INT.match(value):
                return _INT_TAG
            if _PLAIN_FLOAT.match(value):
                return _FLOAT_TAG
        return super().resolve(kind, value, implicit)

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            # what SafeConstructor makes of a plain number, without its bookkeeping
            if node.tag == _FLOAT_TAG and _PLAIN_FLOAT.match(node.value):
                return float(node.value)
            if node.tag == _INT_TAG and _PLAIN_INT.match(node.value):
                return int(node.value)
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


_IMPLICIT_RESOLVERS = {
    start: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:timestamp"]
    for start, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}


def _with_config_rules(base: type) -> type:
    loader = type(f"Config{base.__name__}", (_ConfigRules, base), {})
    loader.yaml_implicit_resolvers = {k: list(v) for k, v in _IMPLICIT_RESOLVERS.items()}
    loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"),
    )
    return loader


_PyLoader = _with_config_rules(yaml.SafeLoader)
# libyaml when PyYAML was built with it (it nearly always is), else the same rules in Python
_Loader = _with_config_rules(yaml.CSafeLoader) if yaml.__with_libyaml__ else _PyLoader


def _expanded_size(root: yaml.Node) -> int:
    """The values (scalars, lists, mappings) of ``root`` with every alias expanded, up to
    MAX_VALUES + 1. An alias is the very node it names, so a memo over nodes counts each
    shared list or mapping once: the count costs as much as the text, not as its
    expansion. Raises ComposerError for a list or mapping that contains itself."""
    size: dict[int, int] = {}  # of lists and mappings; -1 while their items are counted
    stack: list[tuple[yaml.Node, list[yaml.Node] | None]] = [(root, None)]
    while stack:
        node, items = stack.pop()
        if items is not None:  # every item is counted
            total = 1 + sum(size.get(id(item), 1) for item in items)
            size[id(node)] = min(MAX_VALUES + 1, total)
            continue
        if id(node) in size or isinstance(node, yaml.ScalarNode):
            continue
        if isinstance(node, yaml.MappingNode):
            items = [item for pair in node.value for item in pair]
        else:
            items = node.value
        size[id(node)] = -1
        stack.append((node, items))
        for item in items:
            if size.get(id(item)) == -1:
                raise yaml.composer.ComposerError(
                    None, None, "an alias inside the list or mapping it names", item.start_mark
                )
            if not isinstance(item, yaml.ScalarNode):
                stack.append((item, None))
    return size.get(id(root), 1)


def _compose(loader: Any, text: str) -> yaml.Node | None:
    """The node graph of ``text``; a text libyaml refuses raises the pure-Python
    parser's message when that parser is quick enough, else libyaml's."""
    try:
        return loader.get_single_node()
    except (yaml.MarkedYAMLError, yaml.reader.ReaderError) as exc:
        if not isinstance(loader, _PyLoader):
            _explain_refusal(exc, text)
        raise


def _explain_refusal(refused: Exception, text: str) -> typing.NoReturn:
    if len(text) <= _REPARSE_LIMIT:
        loader = _PyLoader(text)
        try:
            loader.get_single_node()  # raises its own, fuller message
        finally:
            loader.dispose()
    if isinstance(refused, yaml.reader.ReaderError):
        # libyaml counts UTF-8 bytes; the message counts characters
        head = text.encode("utf-8", "surrogatepass")[: refused.position]
        index = len(head.decode("utf-8", "ignore"))
        raise yaml.reader.ReaderError(
            refused.name, index, refused.character, refused.encoding, refused.reason
        ) from None
    raise refused


def parse_yaml(text: str):
    """The data of one YAML document. Raises yaml.YAMLError, or ValueError when the text
    holds more than MAX_VALUES values, as written or with its aliases expanded."""
    try:
        loader = _Loader(text)
    except UnicodeEncodeError:  # a lone surrogate (a non-UTF-8 argument): Python's reader
        loader = _PyLoader(text)  # names it
    try:
        node = _compose(loader, text)
        if node is None:
            return None
        if _expanded_size(node) > MAX_VALUES:
            raise _TooLarge(
                f"expands to more than {MAX_VALUES} values (YAML aliases?); at most {MAX_VALUES}"
            )
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _line_column(text: str, index: int) -> str:
    line = text.count("\n", 0, index) + 1
    column = index - (text.rfind("\n", 0, index) + 1) + 1
    return f"line {line}, column {column}"


def yaml_problem(exc: Exception, text: str) -> str:
    """One line for a failure of :func:`parse_yaml`: where, and what."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = exc.problem or exc.context or str(exc).splitlines()[0]
        if "'\\t'" in problem:
            problem += " (YAML indents with spaces, never tabs)"
        if "maximum nesting depth" in problem:  # libyaml's limit, 1000 levels
            problem = "nested too deeply"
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
        text = read_text(path, limit=MAX_CONFIG_BYTES, what="config file")
    except UnreadableFile as exc:
        raise ConfigError(str(exc)) from None
    try:
        data = parse_yaml(text)
    except _TooLarge as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except _PARSE_ERRORS as exc:
        raise ConfigError(f"{path}: invalid YAML: {yaml_problem(exc, text)}") from None
    if data is None:
        raise ConfigError(f"{path}: is empty; a config is a mapping of keys (name, dt, plant, ...)")
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: must be a mapping of keys (name, dt, plant, ...), got {_shown(data)}"
        )
    return data


def apply_override(data: dict[str, Any], override: str) -> None:
    """``a.b.c=VALUE``: set that dotted key to the YAML-parsed VALUE (list items by index).

    A key on the way that the data lacks is filled with the schema's default, so
    ``collocation.waypoints.2.position=[1, -1]`` changes the third default waypoint."""
    key, sep, raw = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {override}: expected KEY=VALUE, e.g. controller.tolerance=0.001")
    parts = key.split(".")
    if "" in parts:
        raise ConfigError(f"--set {override}: {key!r} has an empty part between dots")
    try:
        value = parse_yaml(raw)
    except _TooLarge as exc:
        raise ConfigError(f"--set {override}: the value {exc}") from None
    except _PARSE_ERRORS as exc:
        raise ConfigError(
            f"--set {override}: the value is not valid YAML: {yaml_problem(exc, raw)}"
        ) from None
    node: Any = data
    schema: Any = ExperimentConfig  # the annotation of what `node` holds; None: unknown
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
            schema = _item_annotation(schema, index)
        else:
            index = part
            field = _field_of(schema, node, part)
            schema = field.annotation if field is not None else None
            if not last and node.get(part) is None:
                default = _default_data(field)
                node[part] = default if isinstance(default, dict | list) else {}
        if last:
            node[index] = value
            return
        node = node[index]
        if not isinstance(node, dict | list):
            raise ConfigError(
                f"--set {override}: {'.'.join(parts[: i + 1])} is a value ({_shown(node)}), "
                f"not a mapping or a list, so it has no {parts[i + 1]!r}"
            )


def kind_tag(model: type[BaseModel]) -> str | None:
    """The ``kind`` that selects ``model`` in a union: the value of its ``Literal`` (a
    required ``kind: Literal["tf"]`` has no default to read it from), or None."""
    field = model.model_fields.get("kind")
    if field is None:
        return None
    values = typing.get_args(field.annotation)
    if typing.get_origin(field.annotation) is typing.Literal and len(values) == 1:
        return values[0]
    return None


def switch_controller_kind(data: dict[str, Any], kind: Any) -> list[str]:
    """Make ``data``'s controller a ``kind`` controller: its fields that law has are kept
    (tolerance, norm, init, max_iterations, ...), the others dropped (ilc_qp's ``solver``
    means nothing to mpc). Returns the dropped field names. A kind that is not registered
    is left for validation to refuse, and nothing is dropped.

    The one rule for a change of law, shared by ``--set controller.kind=...``
    (:func:`apply_overrides`) and a sweep's ``controller.kind`` axis."""
    from ilctrack.controllers import REGISTRY

    if not isinstance(kind, str) or kind not in REGISTRY:
        return []
    controller = data.get("controller")
    controller = dict(controller) if isinstance(controller, dict) else {}
    fields = REGISTRY[kind].config.model_fields
    dropped = [key for key in controller if key not in fields and key != "kind"]
    data["controller"] = {k: v for k, v in controller.items() if k in fields}
    data["controller"]["kind"] = kind
    return dropped


def apply_overrides(data: dict[str, Any], overrides: typing.Iterable[str]) -> list[str]:
    """Apply ``--set`` overrides in order (:func:`apply_override`), a ``controller.kind``
    override first, as a change of law (:func:`switch_controller_kind`): so
    ``--set controller.kind=mpc --set controller.horizon=30`` works in either order.
    Returns one note per change of law that dropped fields, for the caller to show."""
    overrides = list(overrides)
    notes = []
    for override in overrides:
        key, sep, raw = override.partition("=")
        if sep and key.strip() == "controller.kind":
            try:
                kind = parse_yaml(raw)
            except (_TooLarge, *_PARSE_ERRORS):
                continue  # apply_override below says what is wrong with it
            controller = data.get("controller")
            old = controller.get("kind") if isinstance(controller, dict) else None
            dropped = switch_controller_kind(data, kind)
            if dropped:
                notes.append(
                    f"--set {override}: dropped the {old or 'previous'} controller's fields "
                    f"that {kind} does not have: {', '.join(dropped)}"
                )
    for override in overrides:
        apply_override(data, override)
    return notes


def _models_at(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models a value of ``annotation`` can be (through Optional, unions and
    Annotated, not into lists: see :func:`_models_in` for that)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _models_at(typing.get_args(annotation)[0])
    if origin is typing.Union or origin is types.UnionType:
        return [m for arg in typing.get_args(annotation) for m in _models_at(arg)]
    return []


def _field_of(annotation: Any, data: dict, name: str) -> FieldInfo | None:
    """The schema field ``name`` of the mapping ``data``, whose annotation is
    ``annotation``; a union's member is chosen by the ``kind`` already in ``data``."""
    models = _models_at(annotation)
    if len(models) > 1:
        tags = {kind_tag(m): m for m in models if kind_tag(m) is not None}
        try:
            models = [tags[data.get("kind")]]
        except (KeyError, TypeError):  # no kind, an unknown one or an unhashable one
            return None
    return models[0].model_fields.get(name) if models else None


def _item_annotation(annotation: Any, index: int) -> Any:
    """What item ``index`` of a list or tuple of ``annotation`` holds, if known."""
    for container in _containers(annotation):
        args = typing.get_args(container)
        if typing.get_origin(container) is list and args:
            return args[0]
        if args and Ellipsis not in args:
            return args[min(index, len(args) - 1)]
        return args[0] if args else None
    return None


def _default_data(field: FieldInfo | None) -> Any:
    """A field's default as config data (mappings, lists, numbers), or None."""
    if field is None or field.is_required():
        return None
    try:
        default = field.get_default(call_default_factory=True)
        return to_jsonable_python(default)
    except (TypeError, ValueError):  # a factory that needs the other fields, or no JSON form
        return None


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
        tags = {kind_tag(c): c for c in models if kind_tag(c) is not None}
        if len(models) > 1 and isinstance(part, str) and part in tags:
            models = [tags[part]]
        elif isinstance(part, str) and len(models) == 1:
            holder = models[0]
            info = holder.model_fields.get(part)
            field = info.annotation if info is not None else None
            models = _models_in(field)
            path.append(part)
            indices = 0
        elif isinstance(part, str) and typing.get_origin(field) is dict and not models:
            path.append(part)  # a key of a mapping field (kind: ode's parameters.m)
            field = typing.get_args(field)[1]
        elif isinstance(part, str):
            plain_union = True  # Weight: 'number' or 'matrix'
        else:
            path.append(str(part))
            indices += 1
    return _Where(path, holder, field, indices, models, plain_union)


def _kinds(models: list[type[BaseModel]]) -> str:
    return ", ".join(repr(kind_tag(c)) for c in models)


def _did_you_mean(word: Any, choices: list[str]) -> str:
    """``; did you mean 'x'?`` for the closest of ``choices``, ignoring case, or ``""``."""
    by_lower = {str(choice).lower(): choice for choice in choices}
    guess = difflib.get_close_matches(str(word)[:200].lower(), list(by_lower), n=1)
    return f"; did you mean {by_lower[guess[0]]!r}?" if guess else ""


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
        hint = _did_you_mean(tag, [str(kind_tag(c)) for c in at.models])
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
        # A model's own check may name its sub-field ("dynamics.omega: ..."): join the paths
        head = re.split(r"[.:]", msg, maxsplit=1)[0]
        if where and len(at.models) == 1 and head in at.models[0].model_fields:
            return f"{where}.{msg}"
        # Cross-field checks name their own field: "x0: must have ..."; a section's own
        # check names a field of that section ("den: ..." of plant is plant.den)
        field = re.match(r"([A-Za-z_][A-Za-z0-9_]*): ", msg)
        if where and field and any(field[1] in m.model_fields for m in at.models):
            return f"{where}.{msg}"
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


# How deeply mappings and lists may nest in config data given as a mapping (a MIMO
# transfer function's coefficients are the deepest a config needs: 6 levels). Checked
# before copy.deepcopy and pydantic, which recurse: data nested 100,000 deep ended in
# RecursionError. (YAML text is bounded by libyaml's own limit, 1000 levels.)
MAX_DEPTH = 64


def check_data_size(data: Any, source: str) -> None:
    """ConfigError unless ``data`` nests at most MAX_DEPTH levels and holds at most
    MAX_VALUES values (counted without recursion, so a mapping that contains itself
    stops at the depth bound)."""
    containers = (dict, list, tuple)
    stack = [(data, 1)] if isinstance(data, containers) else []
    values = 1
    while stack:
        item, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ConfigError(
                f"{source}: nested more than {MAX_DEPTH} levels deep (a config nests "
                "a few levels: controller.mpc.observer, a matrix's rows)"
            )
        children = item.values() if isinstance(item, dict) else item
        values += len(children)  # scalars are counted here, containers when popped too
        if values > MAX_VALUES:
            raise ConfigError(
                f"{source}: holds more than {MAX_VALUES} values; at most {MAX_VALUES}"
            )
        stack.extend((child, depth + 1) for child in children if isinstance(child, containers))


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


def check_overrides(overrides: Any) -> list[str]:
    """``overrides`` as a list of ``KEY=VALUE`` strings; TypeError for a single string
    (which would be read character by character) or anything else that is not a list or
    tuple of strings."""
    if isinstance(overrides, str | bytes) or not isinstance(overrides, list | tuple):
        raise TypeError(
            "overrides: must be a list of 'KEY=VALUE' strings, such as "
            f"['controller.tolerance=1e-4'], got {_kind_of(overrides)}"
            + (f" {_shown(overrides)}: put it in a list" if isinstance(overrides, str) else "")
        )
    for i, override in enumerate(overrides):
        if not isinstance(override, str):
            raise TypeError(
                f"overrides[{i}]: must be a 'KEY=VALUE' string, got {_kind_of(override)}"
            )
    return list(overrides)


def revalidate(cfg: Any, source: str = "config") -> ExperimentConfig:
    """A config validated afresh from ``cfg``'s fields as they are now: a config whose
    lists were changed in place (``cfg.plant.A[0][1] = 2.5``) or that was copied with
    ``model_copy(update=...)`` (which pydantic does not validate) runs as it reads, or is
    refused with a ConfigError. TypeError if ``cfg`` is not an ExperimentConfig."""
    import warnings

    from pydantic_core import PydanticSerializationError

    if not isinstance(cfg, ExperimentConfig):
        raise TypeError(
            f"{source}: must be an ExperimentConfig (ilctrack.load_config), got {_kind_of(cfg)}"
        )
    try:
        with warnings.catch_warnings():
            # a changed value of the wrong type: pydantic warns, and validation says what
            warnings.simplefilter("ignore")
            data = cfg.model_dump(mode="json")
    except (PydanticSerializationError, ValueError, TypeError, RecursionError) as exc:
        problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"{source}: cannot be read back as data: {problem}") from None
    return validate(data, source)


def load_config(
    path: str | Path,
    overrides: list[str] | tuple[str, ...] = (),
    *,
    notes: list[str] | None = None,
) -> ExperimentConfig:
    """Read, override (:func:`apply_overrides`), validate. Raises ConfigError with a
    one-line message. ``notes``, when given, receives what the overrides changed beyond
    the keys they name (the fields a change of ``controller.kind`` dropped)."""
    overrides = check_overrides(overrides)
    data = read_yaml(path)
    try:
        changed = apply_overrides(data, overrides)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    if notes is not None:
        notes.extend(changed)
    anchor_paths(data, Path(path).parent)
    return validate(data, str(path), overrides)


def anchor_paths(data: dict[str, Any], base: Path) -> None:
    """Files a config names (``reference.path``, ``disturbance.repeating.file``,
    ``controller.output_bounds.file``) are relative to the config's folder; made absolute
    here, so the resolved config (config.yaml of a result) still finds them. The one place
    this rule lives: every reader of a config file (``load_config``, a sweep's ``base``)
    calls it. A mapping given to the Python API has no file, and its relative paths are the
    working directory's."""
    for section, inner, key in (
        ("reference", None, "path"),
        ("disturbance", "repeating", "file"),
        ("controller", "output_bounds", "file"),
    ):
        node = data.get(section)
        if inner is not None and isinstance(node, dict):
            node = node.get(inner)
        if isinstance(node, dict) and isinstance(node.get(key), str) and node[key]:
            path = Path(node[key]).expanduser()
            if not path.is_absolute():
                node[key] = str((base / path).resolve())
