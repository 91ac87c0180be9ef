"""Configs: the schema (pydantic), YAML loading, ``--set`` overrides, one-line errors."""
