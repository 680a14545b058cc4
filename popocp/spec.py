"""Problem specs: validated, frozen descriptions of a population control problem.

A spec (YAML, see ``problems/``) names the discrete states with their
velocities, initial densities (eq. (8)) and terminal weights (eq. (9)); the
controls with their bounds; the transitions of eq. (2); the domain, horizon T,
number of control intervals K and ε of eq. (15); and numerical settings. The
structure is checked against ``schema.json`` (jsonschema), the meaning by
:func:`build_problem`; both report ``file:line: key.path: what is wrong``.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np

from popocp.discretize.grid import Grid
from popocp.discretize.mol import Discretization
from popocp.discretize.schemes import SCHEMES
from popocp.errors import SpecError
from popocp.expr import Expression, ExpressionError, parse_expression
from popocp.io import apply_overrides, format_path, read_controls_csv, read_error, read_yaml
from popocp.model import PopulationModel, Transition

TRANSCRIPTIONS = ("reduced", "multiple_shooting")
"""Names accepted by ``transcription.method`` (see :mod:`popocp.direct`)."""

DEFAULTS: dict[str, Any] = {
    "intervals": 100,
    "epsilon": 0.0,
    "discretization": {"cells": 100, "scheme": "upwind5", "fine_factor": 16},
    "transcription": {"method": "reduced", "steps_per_interval": "auto", "presolve": "ncg"},
    "multistart": {"random": 0, "shifts": [], "seed": 0},
    "solver": {"ipopt": {}, "ncg": {}},
}


class SpecWarning(UserWarning):
    """A spec is valid but probably not what was meant."""


@dataclass(frozen=True)
class State:
    """A discrete state q with velocity ``v(x)``, initial density and terminal weight."""

    name: str
    velocity: Expression
    initial: Expression
    weight: Expression


@dataclass(frozen=True)
class Control:
    """A control (a transition rate) with box bounds and a default initial guess."""

    name: str
    lower: float
    upper: float
    guess: float


@dataclass(frozen=True)
class Problem:
    """A validated problem. Build it with :func:`popocp.load` or :func:`build_problem`."""

    name: str
    description: str
    lower: float
    upper: float
    horizon: float
    intervals: int
    epsilon: float
    states: tuple[State, ...]
    controls: tuple[Control, ...]
    transitions: tuple[Transition, ...]
    cells: int
    scheme: str
    fine_factor: int
    transcription: str
    steps_per_interval: int | None
    presolve: str
    ipopt_options: Mapping[str, Any]
    ncg_options: Mapping[str, Any]
    multistart_random: int
    multistart_shifts: tuple[int, ...]
    seed: int
    initial_guess: np.ndarray | None = field(compare=False)
    source: str = "<spec>"
    data: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def interval(self) -> float:
        """Length ΔT of one control interval."""
        return self.horizon / self.intervals

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the discrete states."""
        return tuple(s.name for s in self.states)

    @property
    def control_names(self) -> tuple[str, ...]:
        """Names of the controls."""
        return tuple(c.name for c in self.controls)

    @property
    def sha256(self) -> str:
        """Hash of the effective spec (after settings), for provenance."""
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()

    @cached_property
    def model(self) -> PopulationModel:
        """The grid-independent model of eqs. (1)-(2)."""
        return PopulationModel(
            state_names=self.state_names,
            control_names=self.control_names,
            control_lower=np.array([c.lower for c in self.controls]),
            control_upper=np.array([c.upper for c in self.controls]),
            velocities=tuple(_of_x(s.velocity) for s in self.states),
            initial_densities=tuple(_of_x(s.initial) for s in self.states),
            weights=tuple(_of_x(s.weight) for s in self.states),
            transitions=self.transitions,
        )

    def discretize(self, cells: int | None = None, scheme: str | None = None) -> Discretization:
        """The model on a grid (the spec's, unless ``cells``/``scheme`` are given)."""
        grid = Grid(self.lower, self.upper, self.cells if cells is None else cells)
        return Discretization(self.model, grid, self.scheme if scheme is None else scheme)

    def default_guess(self) -> np.ndarray:
        """``(K, C)`` initial guess: the controls CSV if given, else each control's ``guess``."""
        if self.initial_guess is not None:
            return self.initial_guess.copy()
        return np.tile([c.guess for c in self.controls], (self.intervals, 1))

    def with_settings(self, settings: Mapping[str, Any] | Iterable[str]) -> Problem:
        """A copy with ``key.path`` settings applied and validated, e.g. ``{"discretization.cells": 200}``."""
        return build_problem(apply_overrides(dict(self.data), settings), self.source)


def _of_x(expression: Expression):
    return lambda x: expression(x=x)


def load(path: str | Path, settings: Mapping[str, Any] | Iterable[str] = ()) -> Problem:
    """Load and validate a YAML problem spec.

    Parameters
    ----------
    path
        The spec file.
    settings
        ``key.path=value`` overrides applied before validation, as strings or a mapping.

    Returns
    -------
    Problem

    Raises
    ------
    SpecError
        For any invalid input, with file, line and key path.
    """
    source = str(path)
    try:
        text = Path(path).read_text()
    except (OSError, ValueError) as error:  # ValueError: not UTF-8, or a NUL in the path
        raise SpecError(f"cannot read spec: {read_error(error)}", source=source) from None
    data, lines = read_yaml(text, source)
    data = apply_overrides(data, settings) if settings else data
    return build_problem(data, source, lines)


def _schema() -> dict:
    return json.loads(resources.files("popocp").joinpath("schema.json").read_text())


def build_problem(data: Any, source: str = "<spec>", lines: Mapping[tuple, int] | None = None) -> Problem:
    """Validate plain data (as parsed from YAML) and build a :class:`Problem`.

    Raises
    ------
    SpecError
        For the first problem found, with its key path and line.
    """
    lines = lines or {}

    def fail(path: Iterable[str | int], message: str) -> SpecError:
        path = tuple(path)
        line = next((lines[path[:n]] for n in range(len(path), -1, -1) if path[:n] in lines), None)
        return SpecError(message, source=source, path=format_path(path), line=line)

    if not isinstance(data, dict):
        raise fail((), "a spec must be a mapping of keys to values")
    _check_plain(data, fail)
    validator = jsonschema.Draft202012Validator(_schema())
    errors = sorted(validator.iter_errors(data), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if errors:
        error = errors[0]
        path = tuple(error.absolute_path)
        if error.validator == "additionalProperties":  # point at (the line of) the first unknown key
            path += (min(set(error.instance) - set(error.schema.get("properties", {}))),)
        raise fail(path, _schema_message(error))
    merged = _with_defaults(data)

    parameters = merged.get("parameters", {})
    lower, upper = (float(v) for v in merged["domain"]["x"])
    if not upper > lower:
        raise fail(("domain", "x"), f"upper end {upper} must exceed lower end {lower}")

    def expression(path: tuple, text: Any) -> Expression:
        try:
            parsed = parse_expression(text, variables=("x",), parameters=parameters)
            values = parsed(x=np.linspace(lower, upper, 257))
        except ExpressionError as error:
            raise fail(path, f"bad expression {text!r}: {error}") from None
        if not np.all(np.isfinite(values)):
            raise fail(path, f"expression {text!r} is not finite on the domain")
        return parsed

    states = []
    for i, item in enumerate(merged["states"]):
        states.append(State(
            name=item["name"],
            velocity=expression(("states", i, "velocity"), item["velocity"]),
            initial=expression(("states", i, "initial"), item.get("initial", 0)),
            weight=expression(("states", i, "weight"), item.get("weight", 0)),
        ))
    state_index = _unique_names(states, "states", fail)

    controls = []
    for i, item in enumerate(merged["controls"]):
        low, high = float(item["min"]), float(item["max"])
        if not high > low:
            raise fail(("controls", i, "max"), f"max ({high}) must be greater than min ({low})")
        if low < 0:
            raise fail(("controls", i, "min"), f"a control is a transition rate and must be >= 0 (got {low})")
        guess = float(item.get("guess", 0.5 * (low + high)))
        if not low <= guess <= high:
            raise fail(("controls", i, "guess"), f"guess {guess} is outside [{low}, {high}]")
        controls.append(Control(item["name"], low, high, guess))
    control_index = _unique_names(controls, "controls", fail)
    clash = set(state_index) & set(control_index)
    if clash:
        raise fail(("controls",), f"names used for both a state and a control: {', '.join(sorted(clash))}")

    transitions = []
    for i, item in enumerate(merged["transitions"]):
        for key in ("from", "to"):
            if item[key] not in state_index:
                raise fail(("transitions", i, key), f"unknown state {item[key]!r} (states: {', '.join(state_index)})")
        if item["from"] == item["to"]:
            raise fail(("transitions", i, "to"), "a transition must change the state")
        rate = item["rate"]
        if isinstance(rate, str):
            if rate not in control_index:
                raise fail(("transitions", i, "rate"), f"unknown control {rate!r} (controls: {', '.join(control_index)})")
            transitions.append(Transition(state_index[item["from"]], state_index[item["to"]], control_index[rate]))
        else:
            if rate < 0:
                raise fail(("transitions", i, "rate"), f"a constant rate must be >= 0 (got {rate})")
            transitions.append(Transition(state_index[item["from"]], state_index[item["to"]], None, float(rate)))

    disc = merged["discretization"]
    if disc["scheme"] not in SCHEMES:
        raise fail(("discretization", "scheme"), f"unknown scheme {disc['scheme']!r} (allowed: {', '.join(SCHEMES)})")
    transcription = merged["transcription"]
    if transcription["method"] not in TRANSCRIPTIONS:
        raise fail(("transcription", "method"),
                   f"unknown transcription {transcription['method']!r} (allowed: {', '.join(TRANSCRIPTIONS)})")
    steps = transcription["steps_per_interval"]

    horizon, intervals = float(merged["horizon"]), int(merged["intervals"])
    grid = np.linspace(lower, upper, 257)
    max_speed = max(float(np.max(np.abs(s.velocity(x=grid)))) for s in states)
    if max_speed * horizon / intervals >= upper - lower:
        raise fail(("domain", "x"), f"domain of length {upper - lower:g} is crossed within one control interval "
                                    f"(max speed {max_speed:g} × ΔT {horizon / intervals:g}); enlarge it")

    guess = None
    if "controls_csv" in merged.get("initial_guess", {}):
        csv = Path(merged["initial_guess"]["controls_csv"])
        if not csv.is_absolute() and source != "<spec>":
            csv = Path(source).parent / csv
        guess = read_controls_csv(csv, tuple(c.name for c in controls), horizon, intervals)
        lows, highs = np.array([c.lower for c in controls]), np.array([c.upper for c in controls])
        guess = np.clip(guess, lows, highs)

    problem = Problem(
        name=merged["name"],
        description=merged.get("description", "").strip(),
        lower=lower,
        upper=upper,
        horizon=horizon,
        intervals=intervals,
        epsilon=float(merged["epsilon"]),
        states=tuple(states),
        controls=tuple(controls),
        transitions=tuple(transitions),
        cells=int(disc["cells"]),
        scheme=disc["scheme"],
        fine_factor=int(disc["fine_factor"]),
        transcription=transcription["method"],
        steps_per_interval=None if steps == "auto" else int(steps),
        presolve=transcription["presolve"],
        ipopt_options=dict(merged["solver"]["ipopt"]),
        ncg_options=dict(merged["solver"]["ncg"]),
        multistart_random=int(merged["multistart"]["random"]),
        multistart_shifts=tuple(int(s) for s in merged["multistart"]["shifts"]),
        seed=int(merged["multistart"]["seed"]),
        initial_guess=guess,
        source=source,
        data=data,
    )
    _warn_about_mass(problem)
    return problem


def _check_plain(data: dict, fail) -> None:
    """Reject what YAML allows but a spec never means: non-string keys, numbers that are not finite floats."""
    stack: list[tuple[tuple, Any]] = [((), data)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, dict):
            for key in value:
                if not isinstance(key, str):
                    raise fail((*path, str(key)), f"key {key!r} must be a string (quote it)")
            stack.extend(((*path, k), v) for k, v in reversed(value.items()))
        elif isinstance(value, list):
            stack.extend(((*path, i), v) for i, v in reversed(list(enumerate(value))))
        elif isinstance(value, int) and not isinstance(value, bool) and not abs(value) <= 1.7976931348623157e308:
            raise fail(path, "number too large for a float")
        elif isinstance(value, float) and not math.isfinite(value):
            raise fail(path, f"must be a finite number, got {value}")


def _schema_message(error: jsonschema.ValidationError) -> str:
    if error.validator == "additionalProperties":
        allowed = sorted(error.schema.get("properties", {}))
        extra = sorted(set(error.instance) - set(allowed))
        return f"unknown key {', '.join(map(repr, extra))} (allowed: {', '.join(allowed)})"
    if error.validator == "required":
        return error.message.replace("is a required property", "is missing (a required key)")
    if error.validator == "type":
        wanted = error.validator_value
        wanted = " or ".join(wanted) if isinstance(wanted, list) else wanted
        return f"must be {wanted}, got {type(error.instance).__name__} {error.instance!r}"
    return error.message


def _with_defaults(data: dict) -> dict:
    merged = json.loads(json.dumps(data))
    for key, value in DEFAULTS.items():
        if isinstance(value, dict):
            merged[key] = {**value, **merged.get(key, {})}
        else:
            merged.setdefault(key, value)
    return merged


def _unique_names(items, section: str, fail) -> dict[str, int]:
    index: dict[str, int] = {}
    for i, item in enumerate(items):
        if item.name in index:
            raise fail((section, i, "name"), f"duplicate name {item.name!r}")
        index[item.name] = i
    return index


def _warn_about_mass(problem: Problem) -> None:
    grid = Grid(problem.lower, problem.upper, 4096)
    mass = sum(float(np.sum(grid.cell_averages(f)) * grid.dx) for f in problem.model.initial_densities)
    if abs(mass - 1.0) > 1e-3:
        warnings.warn(f"{problem.source}: initial densities integrate to {mass:.6g}, not 1", SpecWarning, stacklevel=3)
