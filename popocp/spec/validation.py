"""Checks shared by every YAML input (problem specs, platoon scenarios): one-line errors with file, line, key path.

:func:`failure` makes the error factory of one file; :func:`validate` rejects
what YAML allows but a spec never means and then checks a JSON schema,
reporting the first problem (the shallowest path) in words.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any, cast

import jsonschema

from popocp.errors import QUOTE_LENGTH, SpecError, quote, shorten
from popocp.io import read_text
from popocp.spec.limits import MAX_INPUT_BYTES, MAX_NESTING
from popocp.spec.loading import Path_, apply_overrides, format_path, read_yaml

Fail = Callable[[Iterable[str | int], str], SpecError]


def read_input(
    path: str | Path, settings: Mapping[str, Any] | Iterable[str], what: str
) -> tuple[Any, dict[Path_, int], str]:
    """``(data, lines, source)`` of a YAML file with ``key.path=value`` settings applied.

    The file must be a regular UTF-8 file of at most :data:`~popocp.spec.limits.MAX_INPUT_BYTES` bytes.

    Raises
    ------
    SpecError
        If the file cannot be read, is too large, is not valid YAML, or a setting cannot be applied.
    """
    source = str(path)
    data, lines = read_yaml(read_text(path, MAX_INPUT_BYTES, what), source)
    if settings and isinstance(data, dict):
        data = apply_overrides(data, settings)
    return data, lines, source


def package_schema(package: str) -> dict[str, Any]:
    """The ``schema.json`` shipped in ``package``."""
    schema: dict[str, Any] = json.loads(resources.files(package).joinpath("schema.json").read_text())
    return schema


def section_defaults(package: str, section: str) -> dict[str, Any]:
    """The ``default`` of every property of the top-level ``section`` of ``package``'s schema that has one."""
    properties = package_schema(package)["properties"][section]["properties"]
    return {key: value["default"] for key, value in properties.items() if "default" in value}


def failure(source: str, lines: Mapping[Path_, int] | None) -> Fail:
    """``fail(path, message)``: a :class:`SpecError` at the line of ``path`` (or of its nearest parent)."""
    lines = lines or {}

    def fail(path: Iterable[str | int], message: str) -> SpecError:
        path = tuple(path)
        line = next((lines[path[:n]] for n in range(len(path), -1, -1) if path[:n] in lines), None)
        return SpecError(message, source=source, path=format_path(path), line=line)

    return fail


def validate(data: Any, schema: Mapping[str, Any], fail: Fail, what: str = "a spec") -> None:
    """Raise the first problem of ``data`` against ``schema`` (after :func:`check_plain`)."""
    if not isinstance(data, dict):
        raise fail((), f"{what} must be a mapping of keys to values")
    check_plain(data, fail)
    errors = sorted(
        jsonschema.Draft202012Validator(schema).iter_errors(data),
        key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))),
    )
    if errors:
        error = errors[0]
        path = tuple(error.absolute_path)
        if error.validator == "additionalProperties":  # point at (the line of) the first unknown key
            path += (min(set(error.instance) - set(_schema(error).get("properties", {}))),)
        raise fail(path, schema_message(error))


def check_plain(data: dict[str, Any], fail: Fail) -> None:
    """Reject what YAML allows but a spec never means.

    Non-string keys, numbers that are not finite floats, and nesting deeper than
    :data:`~popocp.spec.limits.MAX_NESTING` (possible through ``--set`` or data built in Python).
    """
    stack: list[tuple[Path_, Any]] = [((), data)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, (dict, list)) and len(path) >= MAX_NESTING:
            raise fail(path[:MAX_NESTING], f"nested too deeply (at most {MAX_NESTING} levels)")
        if isinstance(value, dict):
            for key in value:
                if not isinstance(key, str):
                    raise fail((*path, str(key)), f"key {quote(key)} must be a string (quote it)")
            stack.extend(((*path, k), v) for k, v in reversed(value.items()))
        elif isinstance(value, list):
            stack.extend(((*path, i), v) for i, v in reversed(list(enumerate(value))))
        elif isinstance(value, int) and not isinstance(value, bool) and not abs(value) <= 1.7976931348623157e308:
            raise fail(path, "number too large for a float")
        elif isinstance(value, float) and not math.isfinite(value):
            raise fail(path, f"must be a finite number, got {value}")


def _schema(error: jsonschema.ValidationError) -> Mapping[str, Any]:
    """The (sub)schema that failed: a mapping here (the spec schemas use no boolean schemas)."""
    return cast("Mapping[str, Any]", error.schema)


def schema_message(error: jsonschema.ValidationError) -> str:
    """One line in words for a schema error (user values quoted and cut)."""
    if error.validator == "oneOf" and error.context:  # say what is wrong in the branch of the right type
        specific = [e for e in error.context if not (e.validator == "type" and not e.relative_path)]
        if specific:
            return schema_message(specific[0])
        wanted: list[Any] = []
        for e in error.context:
            wanted += e.validator_value if isinstance(e.validator_value, list) else [e.validator_value]
        return (
            f"must be {' or '.join(dict.fromkeys(wanted))}, got {type(error.instance).__name__} {quote(error.instance)}"
        )
    if error.validator == "additionalProperties":
        allowed = sorted(_schema(error).get("properties", {}))
        extra = sorted(set(cast("Mapping[str, Any]", error.instance)) - set(allowed))
        return f"unknown key {shorten(', '.join(map(repr, extra)))} (allowed: {', '.join(allowed)})"
    if error.validator == "required":
        return error.message.replace("is a required property", "is missing (a required key)")
    if error.validator == "type":
        types = error.validator_value
        kinds = " or ".join(types) if isinstance(types, list) else types
        return f"must be {kinds}, got {type(error.instance).__name__} {quote(error.instance)}"
    if len(error.message) <= 2 * QUOTE_LENGTH:
        return error.message
    return f"{quote(error.instance)} fails {error.validator} {shorten(str(error.validator_value))}"
