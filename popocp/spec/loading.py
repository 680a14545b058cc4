"""Reading YAML inputs with the line of every key path, and ``key.path=value`` settings."""

from __future__ import annotations

import copy
import re
from collections.abc import Iterable, Mapping
from typing import Any, cast

import yaml

from popocp.errors import QUOTE_LENGTH, SpecError, quote
from popocp.spec.limits import MAX_NESTING

Path_ = tuple[str | int, ...]

_OVERRIDE_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")
_PLAIN_KEY = re.compile(r"[^\s.\[\]'\"]+")


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with the booleans, integers and floats of YAML 1.2's core schema.

    PyYAML implements YAML 1.1, which reads ``010`` as 8 (octal), ``1:30`` as 90 (base 60) and
    ``yes``/``no``/``on``/``off`` as booleans, and wants a dot and a signed exponent in ``1e-6``. Here a number
    is what it looks like: ``010`` is 10, ``0o10`` is 8, ``0x10`` is 16, ``1e-6`` and ``2E5`` are floats, ``.inf``
    and ``.nan`` are infinity and NaN, and underscores group digits as in Python (``1_000``); ``1:30`` and
    ``yes`` are strings; ``true``/``false`` (also ``True``, ``TRUE``, …) are the booleans.
    """

    def construct_yaml_int(self, node: yaml.ScalarNode) -> int:
        """Decimal, ``0o`` octal or ``0x`` hexadecimal (what :data:`_CORE_INT` admits)."""
        value = str(self.construct_scalar(node))
        if value.startswith(("0o", "0x")):
            return int(value[2:], 8 if value[1] == "o" else 16)
        return int(value, 10)  # Python's int takes the underscores between digits


#: Decimal digits, grouped by underscores between them as in Python's literals.
_DIGITS = r"[0-9]+(?:_[0-9]+)*"

#: YAML 1.2 core schema: the booleans, integers and floats, with the first characters they can start with.
_CORE_RESOLVERS = (
    ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    ("tag:yaml.org,2002:int", rf"^(?:[-+]?{_DIGITS}|0o[0-7]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
    (
        "tag:yaml.org,2002:float",
        (
            rf"^(?:[-+]?(?:\.{_DIGITS}|{_DIGITS}(?:\.(?:{_DIGITS})?)?)(?:[eE][-+]?[0-9]+)?"
            r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
        ),
        "-+0123456789.",
    ),
)
_Loader.yaml_implicit_resolvers = {  # PyYAML's, without its YAML 1.1 booleans, integers and floats
    first: [(tag, pattern) for tag, pattern in resolvers if tag not in {t for t, _, _ in _CORE_RESOLVERS}]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
for _tag, _pattern, _first in _CORE_RESOLVERS:
    _Loader.add_implicit_resolver(_tag, re.compile(_pattern), list(_first))
_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)


def format_path(path: Iterable[str | int]) -> str:
    """``("states", 2, "initial")`` → ``"states[2].initial"``; odd or long keys are quoted and cut."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not (
            isinstance(part, str) and _PLAIN_KEY.fullmatch(part) and part.isprintable() and len(part) <= QUOTE_LENGTH
        ):
            out += f"[{quote(part)}]"  # keeps the message on one line (keys with newlines, dots, ...)
        else:
            out += f".{part}" if out else part
    return out


def read_yaml(text: str, source: str) -> tuple[Any, dict[Path_, int]]:
    """Parse YAML text and map every key path to its 1-based line.

    Numbers with an exponent and no dot (``1e-6``) are floats. Anchors and
    aliases are refused (a spec never needs them, and aliases can expand a
    few bytes into gigabytes), and so is nesting deeper than
    :data:`~popocp.spec.limits.MAX_NESTING`; both before the document is built.

    Raises
    ------
    SpecError
        On a YAML syntax error, an anchor or alias, too deep nesting, or a duplicate key.
    """
    try:
        _check_events(text, source)
        loader = _Loader(text)
        try:
            root = loader.get_single_node()
            data = None if root is None else loader.construct_document(root)
        finally:
            loader.dispose()
        lines: dict[Path_, int] = {}
        if root is not None:
            _record_lines(root, (), lines, source)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise SpecError(
            f"invalid YAML: {problem}", source=source, line=None if mark is None else mark.line + 1
        ) from None
    except SpecError:
        raise
    except ValueError as error:  # e.g. an integer with more than 4300 digits
        raise SpecError(f"invalid YAML: {str(error).split(';')[0]}", source=source) from None
    return data, lines


def _check_events(text: str, source: str) -> None:
    """Refuse anchors, aliases and nesting deeper than MAX_NESTING while parsing (PyYAML's parser is iterative)."""
    depth = 0
    for event in yaml.parse(text, Loader=_Loader):
        line = cast("yaml.Mark", event.start_mark).line + 1  # the parser marks every event
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise SpecError(
                "YAML anchors and aliases (&name, *name) are not allowed (write the value out)",
                source=source,
                line=line,
            )
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_NESTING:
                raise SpecError(
                    f"invalid YAML: nested too deeply (at most {MAX_NESTING} levels)", source=source, line=line
                )
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1


def _record_lines(node: yaml.Node, path: Path_, lines: dict[Path_, int], source: str) -> None:
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        seen = set()
        for key_node, value_node in node.value:
            key = key_node.value
            if key in seen:
                raise SpecError(
                    "duplicate key", source=source, path=format_path((*path, key)), line=key_node.start_mark.line + 1
                )
            seen.add(key)
            _record_lines(value_node, (*path, key), lines, source)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            _record_lines(item, (*path, index), lines, source)


def apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any] | Iterable[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with ``key.path=value`` settings applied.

    ``overrides`` is either a mapping ``{"discretization.cells": 200}`` or
    strings ``"discretization.cells=200"`` (values parsed as YAML, as in a
    spec file: see :func:`read_yaml`). List items are addressed as
    ``controls[0].max``; a key has at most
    :data:`~popocp.spec.limits.MAX_NESTING` parts.

    Raises
    ------
    SpecError
        For a key that cannot be parsed or names no item, or a value that is not valid YAML.
    """
    data = copy.deepcopy(data)  # YAML data may hold dates etc. that JSON cannot
    if isinstance(overrides, str):
        raise SpecError(
            f"give a list of KEY=VALUE strings or a mapping, not one string ({quote(overrides)})", source="--set"
        )
    items = overrides.items() if isinstance(overrides, Mapping) else (_split_override(o) for o in overrides)
    for key, given in items:
        if not isinstance(key, str):
            raise SpecError(
                f"a setting's key must be a string such as discretization.cells (got {key!r})", source="--set"
            )
        value = _plain(given, key)
        tokens = [int(index) if index else name for name, index in _OVERRIDE_TOKEN.findall(key)]
        if not tokens or format_path(tokens) != key.replace(" ", ""):
            raise SpecError(
                f"cannot parse setting {quote(key)} (expected e.g. discretization.cells or controls[0].max)",
                source="--set",
            )
        if len(tokens) > MAX_NESTING:
            raise SpecError(f"setting {quote(key)} is nested too deeply (at most {MAX_NESTING} parts)", source="--set")
        target: Any = data
        for depth, token in enumerate(tokens[:-1]):
            try:
                target = target[token] if isinstance(token, int) else target.setdefault(token, {})
            except (IndexError, KeyError, TypeError, AttributeError):
                raise SpecError("no such item", source="--set", path=format_path(tokens[: depth + 1])) from None
        try:
            target[tokens[-1]] = value
        except (IndexError, TypeError):
            raise SpecError("no such item", source="--set", path=key) from None
    return data


def _plain(value: Any, key: str) -> Any:
    """``value`` as YAML would give it: numbers, strings, booleans, None, lists and mappings of them (a numpy
    scalar becomes its Python number); anything else is refused."""
    if type(value).__module__ == "numpy" and hasattr(value, "item"):
        value = value.item()
    if isinstance(value, Mapping):
        return {k: _plain(v, key) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, key) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise SpecError(
        f"the value must be a number, string, boolean, list or mapping (got {value!r})", source="--set", path=key
    )


def _split_override(text: str) -> tuple[str, Any]:
    if not isinstance(text, str):
        raise SpecError(f"a setting must be a KEY=VALUE string (got {text!r})", source="--set")
    key, sep, value = text.partition("=")
    if not sep:
        raise SpecError(f"setting {quote(text)} has no '=' (expected key.path=value)", source="--set")
    try:
        return key.strip(), read_yaml(value, "--set")[0]
    except SpecError as error:
        raise SpecError(f"cannot parse the value of {quote(key.strip())}: {error.reason}", source="--set") from None
