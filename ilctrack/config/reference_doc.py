"""The config reference (docs/config-reference.md), generated from the schema so that it
cannot drift: ``ilctrack schema --markdown`` prints it, and a test compares it with the
committed file."""

from __future__ import annotations

import json

from ilctrack.config.experiment import ExperimentConfig


def _type(prop: dict, defs: dict) -> str:
    if "$ref" in prop:
        return f"[{prop['$ref'].rsplit('/', 1)[1]}](#{prop['$ref'].rsplit('/', 1)[1].lower()})"
    if "const" in prop:
        return f"`{prop['const']}`"
    if "enum" in prop:
        return " \\| ".join(f"`{v}`" for v in prop["enum"])
    for key in ("anyOf", "oneOf"):
        if key in prop:
            return " or ".join(_type(p, defs) for p in prop[key])
    kind = prop.get("type", "any")
    if kind == "array":
        if "prefixItems" in prop:
            return "[" + ", ".join(_type(p, defs) for p in prop["prefixItems"]) + "]"
        return f"list of {_type(prop.get('items', {}), defs)}"
    return {
        "number": "number",
        "integer": "integer",
        "string": "string",
        "boolean": "boolean",
        "null": "null",
        "object": "mapping",
    }.get(kind, kind)


def _default(prop: dict) -> str:
    if "default" not in prop:
        return "required"
    text = json.dumps(prop["default"])
    return f"`{text}`" if len(text) <= 40 else f"`{text[:37]}...`"


def _section(name: str, schema: dict, defs: dict) -> list[str]:
    lines = [f"## {name}", ""]
    if schema.get("description"):
        lines += [" ".join(schema["description"].split()), ""]
    lines += ["| field | type | default | description |", "|---|---|---|---|"]
    for field, prop in schema.get("properties", {}).items():
        description = " ".join(prop.get("description", "").split()).replace("|", "\\|")
        lines.append(f"| `{field}` | {_type(prop, defs)} | {_default(prop)} | {description} |")
    return [*lines, ""]


def config_reference_markdown() -> str:
    schema = ExperimentConfig.model_json_schema()
    defs = schema.get("$defs", {})
    lines = [
        "# Config reference",
        "",
        "Generated from the schema by `ilctrack schema --markdown` (a test keeps this file",
        "current). Every config is YAML; `ilctrack validate` checks one, and `ilctrack laws`",
        "describes each controller's update law.",
        "",
    ]
    lines += _section("ExperimentConfig", schema, defs)
    for name in sorted(defs):
        lines += _section(name, defs[name], defs)
    return "\n".join(lines).rstrip() + "\n"
