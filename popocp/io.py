"""Reading problem specs (YAML, with line numbers for errors) and writing result files atomically."""

from __future__ import annotations

import copy
import json
import os
import re
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from popocp.errors import SpecError

Path_ = tuple[str | int, ...]

_OVERRIDE_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")
_PLAIN_KEY = re.compile(r"[^\s.\[\]'\"]+")


def format_path(path: Iterable[str | int]) -> str:
    """``("states", 2, "initial")`` → ``"states[2].initial"``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not (isinstance(part, str) and _PLAIN_KEY.fullmatch(part) and part.isprintable()):
            out += f"[{part!r}]"  # keeps the message on one line (keys with newlines, dots, ...)
        else:
            out += f".{part}" if out else part
    return out


def read_yaml(text: str, source: str) -> tuple[Any, dict[Path_, int]]:
    """Parse YAML text and map every key path to its 1-based line.

    Raises
    ------
    SpecError
        On a YAML syntax error or a duplicate key.
    """
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
        lines: dict[Path_, int] = {}
        if root is not None:
            _record_lines(root, (), lines, source)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise SpecError(f"invalid YAML: {problem}", source=source, line=None if mark is None else mark.line + 1) from None
    except SpecError:
        raise
    except RecursionError:
        raise SpecError("invalid YAML: nested too deeply", source=source) from None
    except ValueError as error:  # e.g. an integer with more than 4300 digits
        raise SpecError(f"invalid YAML: {str(error).split(';')[0]}", source=source) from None
    return data, lines


def _record_lines(node: yaml.Node, path: Path_, lines: dict[Path_, int], source: str) -> None:
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        seen = set()
        for key_node, value_node in node.value:
            key = key_node.value
            if key in seen:
                raise SpecError("duplicate key", source=source, path=format_path((*path, key)),
                                line=key_node.start_mark.line + 1)
            seen.add(key)
            _record_lines(value_node, (*path, key), lines, source)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            _record_lines(item, (*path, index), lines, source)


def apply_overrides(data: dict, overrides: Mapping[str, Any] | Iterable[str]) -> dict:
    """Return a copy of ``data`` with ``key.path=value`` settings applied.

    ``overrides`` is either a mapping ``{"discretization.cells": 200}`` or
    strings ``"discretization.cells=200"`` (values parsed as YAML scalars).
    List items are addressed as ``controls[0].max``.
    """
    data = copy.deepcopy(data)  # YAML data may hold dates etc. that JSON cannot
    items = overrides.items() if isinstance(overrides, Mapping) else (_split_override(o) for o in overrides)
    for key, value in items:
        tokens = [int(index) if index else name for name, index in _OVERRIDE_TOKEN.findall(key)]
        if not tokens or format_path(tokens) != key.replace(" ", ""):
            raise SpecError(f"cannot parse setting {key!r} (expected e.g. discretization.cells or controls[0].max)",
                            source="--set")
        target: Any = data
        for depth, token in enumerate(tokens[:-1]):
            try:
                if isinstance(token, int):
                    target = target[token]
                else:
                    target = target.setdefault(token, {})
            except (IndexError, KeyError, TypeError, AttributeError):
                raise SpecError("no such item", source="--set", path=format_path(tokens[: depth + 1])) from None
        try:
            target[tokens[-1]] = value
        except (IndexError, TypeError):
            raise SpecError("no such item", source="--set", path=key) from None
    return data


def _split_override(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep:
        raise SpecError(f"setting {text!r} has no '=' (expected key.path=value)", source="--set")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError:
        raise SpecError(f"cannot parse the value of {key.strip()!r}", source="--set") from None


def read_error(error: OSError | ValueError) -> str:
    """One-line reason why a file could not be read as text."""
    if isinstance(error, UnicodeDecodeError):
        return f"not UTF-8 text (byte {error.start})"
    return (error.strerror if isinstance(error, OSError) else None) or str(error).splitlines()[0]


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write a file so that readers see either the old or the complete new content."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Atomically write ``data`` as indented JSON."""
    write_atomic(path, json.dumps(data, indent=2, default=_json_default) + "\n")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot serialise {type(value).__name__}")


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Atomically write a compressed ``.npz`` file."""
    import io as _io

    buffer = _io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    write_atomic(path, buffer.getvalue())


def write_controls_csv(path: Path, names: tuple[str, ...], horizon: float, controls: np.ndarray) -> None:
    """Write ``t_start,t_end,<names>``, one row per control interval."""
    intervals = controls.shape[0]
    edges = np.linspace(0.0, horizon, intervals + 1)
    rows = [",".join(("t_start", "t_end", *names))]
    for k in range(intervals):
        rows.append(",".join([f"{edges[k]:.12g}", f"{edges[k + 1]:.12g}", *(f"{v:.17g}" for v in controls[k])]))
    write_atomic(path, "\n".join(rows) + "\n")


def read_controls_csv(path: Path, names: tuple[str, ...], horizon: float, intervals: int,
                      bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Read a controls CSV written by :func:`write_controls_csv` (or by hand).

    The header must be ``t_start,t_end`` followed by the spec's control names
    (any order). Rows must tile ``[0, horizon]`` into the spec's intervals.
    With ``bounds = (lower, upper)`` every value must lie inside them.

    Raises
    ------
    SpecError
        Naming the file and line for any mismatch.
    """
    source = str(path)
    try:
        lines = [line for line in Path(path).read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as error:  # ValueError: not UTF-8, or a NUL in the path
        raise SpecError(f"cannot read controls file: {read_error(error)}", source=source) from None
    if not lines:
        raise SpecError("controls file is empty", source=source)
    header = [h.strip() for h in lines[0].split(",")]
    if header[:2] != ["t_start", "t_end"] or sorted(header[2:]) != sorted(names):
        raise SpecError(f"header must be t_start,t_end,{','.join(names)} (got {','.join(header)})", source=source, line=1)
    columns = [header.index(name) for name in names]
    if len(lines) - 1 != intervals:
        raise SpecError(f"has {len(lines) - 1} rows, the problem has {intervals} intervals", source=source)
    edges = np.linspace(0.0, horizon, intervals + 1)
    out = np.empty((intervals, len(names)))
    for k, line in enumerate(lines[1:]):
        fields = line.split(",")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise SpecError("non-numeric value", source=source, line=k + 2) from None
        if len(values) != len(header):
            raise SpecError(f"expected {len(header)} values, got {len(values)}", source=source, line=k + 2)
        if not np.allclose(values[:2], edges[k : k + 2], atol=1e-9 * max(horizon, 1.0)):
            raise SpecError(f"interval [{values[0]}, {values[1]}] does not match [{edges[k]:.6g}, {edges[k + 1]:.6g}]",
                            source=source, line=k + 2)
        out[k] = [values[c] for c in columns]
    if not np.all(np.isfinite(out)):
        raise SpecError("controls must be finite", source=source)
    if bounds is not None:
        outside = (out < bounds[0]) | (out > bounds[1])
        if np.any(outside):
            k, c = np.argwhere(outside)[0]
            raise SpecError(f"{names[c]} = {out[k, c]:g} is outside its bounds [{bounds[0][c]:g}, {bounds[1][c]:g}]",
                            source=source, line=int(k) + 2)
    return out
