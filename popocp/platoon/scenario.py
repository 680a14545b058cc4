"""Platoon scenarios: validated, frozen descriptions read from YAML (see ``problems/platoon_*.yaml``).

A scenario names the vehicles (kind, initial positions and headings, body
radius, speed and turn-rate limits), the circular obstacles, the task stack,
how its levels are combined (:mod:`popocp.platoon.priority`) and inverted
(:mod:`popocp.platoon.pinv`), the stage-2 tracking controller, the duration
and the step. The structure is checked against ``platoon/schema.json``, the
meaning here; both report ``file:line: key.path: what is wrong``.

The task stack lists tasks; each becomes one priority level (an
``obstacle_avoidance`` task one level per obstacle). Levels are sorted by
``priority`` (1 is the highest; ties keep the listed order), which defaults to
avoidance (1) > barycenter (2) > shape (variance, formation: 3).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp.platoon import tasks as task_functions
from popocp.platoon.pinv import METHODS
from popocp.platoon.priority import FORMS
from popocp.platoon.vehicles import CONTROLLERS, Controller, Holonomic, Kanayama, LookAhead
from popocp.spec.limits import MAX_AVOIDANCE_JACOBIAN, MAX_FRAMES, MAX_PLATOON_STEPS, MAX_VEHICLES
from popocp.spec.loading import apply_overrides
from popocp.spec.validation import failure, package_schema, read_input, validate

if TYPE_CHECKING:
    from scipy.interpolate import PchipInterpolator

#: Default priority of each task kind (1 is the highest).
DEFAULT_PRIORITY = {"obstacle_avoidance": 1, "vehicle_avoidance": 1, "barycenter": 2, "variance": 3, "formation": 3}

#: Defaults of the optional sections.
DEFAULTS: dict[str, Any] = {
    "combination": {"form": "singularity_robust", "method": "filtered", "damping": 0.1, "threshold": 0.1},
    "tracking": {"gain": 1.0, "lookahead": 0.2, "kx": 1.0, "ky": 4.0, "ktheta": 2.0},
    "radius": 0.1,
    "frames": 40,
}

#: Tracking settings that belong to each controller.
CONTROLLER_KEYS = {"proportional": {"gain"}, "lookahead": {"gain", "lookahead"}, "kanayama": {"kx", "ky", "ktheta"}}

Desired = Callable[[float], tuple[np.ndarray, np.ndarray]]
"""``t ↦ (σ_d(t), σ̇_d(t))``."""


@dataclass(frozen=True)
class Waypoints:
    """A reference through ``(t_k, value_k)``, held constant before the first and after the last waypoint.

    The rate is the right-hand one: at ``t_0`` that of the first segment, at the last waypoint zero.

    ``interpolation`` is ``"linear"`` (piecewise linear, piecewise constant rate)
    or ``"smooth"`` (monotone piecewise cubic, PCHIP: C¹, no overshoot between
    waypoints).

    Parameters
    ----------
    times
        ``(k,)`` strictly increasing times.
    values
        ``(k, d)`` values at those times.
    interpolation
        ``"linear"`` or ``"smooth"``.
    """

    times: np.ndarray
    values: np.ndarray
    interpolation: str = "linear"
    _spline: PchipInterpolator | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        spline = None
        if self.interpolation == "smooth" and len(self.times) > 1:
            from scipy.interpolate import PchipInterpolator  # only here: `popocp --help` imports this module

            spline = PchipInterpolator(self.times, self.values, axis=0)
        object.__setattr__(self, "_spline", spline)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The value and its rate at time ``t``."""
        times, values = self.times, self.values
        if len(times) == 1 or t < times[0]:
            return values[0].copy(), np.zeros(values.shape[1])
        if t >= times[-1]:
            return values[-1].copy(), np.zeros(values.shape[1])
        if self._spline is not None:
            return self._spline(t), self._spline(t, 1)
        k = int(np.searchsorted(times, t, side="right")) - 1
        rate = (values[k + 1] - values[k]) / (times[k + 1] - times[k])
        return values[k] + rate * (t - times[k]), rate


def constant(value: np.ndarray) -> Desired:
    """A constant reference ``σ_d = value``, ``σ̇_d = 0``."""
    value = np.asarray(value, dtype=float)
    return lambda t: (value, np.zeros_like(value))


@dataclass(frozen=True)
class StackEntry:
    """One level of the task stack: a task function, its gain ``Λ = gain·I`` and its reference.

    Attributes
    ----------
    name
        Unique label, e.g. ``"barycenter"`` or ``"obstacle[1]"``.
    kind
        The task kind (a key of :data:`DEFAULT_PRIORITY`).
    task
        The task function (:mod:`popocp.platoon.tasks`).
    gain
        ``Λ = gain·I``.
    desired
        ``t ↦ (σ_d, σ̇_d)``.
    priority
        1 is the highest.
    """

    name: str
    kind: str
    task: task_functions.Task
    gain: float
    desired: Desired
    priority: int

    @property
    def avoidance(self) -> bool:
        """Whether the level is an avoidance task (active only inside its threshold)."""
        return self.kind.endswith("_avoidance")


@dataclass(frozen=True)
class Combination:
    """How the levels are combined and each Jacobian inverted (see :func:`popocp.platoon.priority.combine`)."""

    form: str
    method: str
    damping: float
    threshold: float

    @property
    def label(self) -> str:
        """E.g. ``"singularity_robust/filtered λ=0.1"`` or ``"nakamura/pinv"``."""
        if self.method == "pinv":
            return f"{self.form}/pinv"
        extra = f", ε={self.threshold:g}" if self.method == "filtered" else ""
        return f"{self.form}/{self.method} λ={self.damping:g}{extra}"

    @property
    def slug(self) -> str:
        """A file-name-safe :attr:`label`, e.g. ``"singularity_robust-filtered-0.1-0.1"`` or ``"nakamura-pinv"``."""
        parts = [self.form, self.method]
        if self.method != "pinv":
            parts.append(f"{self.damping:g}")
        if self.method == "filtered":
            parts.append(f"{self.threshold:g}")
        return "-".join(parts)


@dataclass(frozen=True)
class Vehicles:
    """The vehicles: kind, initial states and limits (``max_turn_rate`` is ``inf`` for holonomic ones)."""

    kind: str
    positions: np.ndarray
    headings: np.ndarray
    radius: float
    max_speed: float
    max_turn_rate: float

    @property
    def count(self) -> int:
        """Number of vehicles ``n``."""
        return len(self.positions)

    def initial_state(self, index: int) -> np.ndarray:
        """``(x, y)`` or ``(x, y, θ)`` of vehicle ``index`` at ``t = 0``."""
        if self.kind == "holonomic":
            return self.positions[index].copy()
        return np.array([*self.positions[index], self.headings[index]])


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle."""

    center: np.ndarray
    radius: float


@dataclass(frozen=True)
class Tracking:
    """The stage-2 controller (one of :data:`popocp.platoon.vehicles.CONTROLLERS`) and its gains."""

    controller: str
    gain: float
    lookahead: float
    kx: float
    ky: float
    ktheta: float


@dataclass(frozen=True)
class Scenario:
    """A validated platoon scenario. Build it with :func:`load` or :func:`build_scenario`."""

    name: str
    description: str
    duration: float
    dt: float
    vehicles: Vehicles
    obstacles: tuple[Obstacle, ...]
    levels: tuple[StackEntry, ...]
    combination: Combination
    compare: tuple[Combination, ...]
    tracking: Tracking
    snapshots: tuple[float, ...]
    frames: int
    notes: tuple[str, ...] = ()
    source: str = "<scenario>"
    data: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def steps(self) -> int:
        """Number of steps ``duration / dt``."""
        return round(self.duration / self.dt)

    @property
    def combinations(self) -> tuple[Combination, ...]:
        """The scenario's combination, then those of ``compare``, without repeats (same :attr:`~Combination.slug`)."""
        unique: dict[str, Combination] = {}
        for combination in (self.combination, *self.compare):
            unique.setdefault(combination.slug, combination)
        return tuple(unique.values())

    def controller(self) -> Controller:
        """A fresh stage-2 controller for one vehicle."""
        v, tr = self.vehicles, self.tracking
        if tr.controller == "proportional":
            return Holonomic(gain=tr.gain, max_speed=v.max_speed)
        if tr.controller == "lookahead":
            return LookAhead(v.max_speed, v.max_turn_rate, gain=tr.gain, distance=tr.lookahead)
        return Kanayama(v.max_speed, v.max_turn_rate, kx=tr.kx, ky=tr.ky, ktheta=tr.ktheta)

    def with_settings(self, settings: Mapping[str, Any] | Iterable[str]) -> Scenario:
        """A copy with ``key.path`` settings applied and validated, e.g. ``{"duration": 5}``."""
        return build_scenario(apply_overrides(dict(self.data), settings), self.source)


def load(path: str | Path, settings: Mapping[str, Any] | Iterable[str] = ()) -> Scenario:
    """Load and validate a YAML platoon scenario.

    Parameters
    ----------
    path
        The scenario file.
    settings
        ``key.path=value`` overrides applied before validation, e.g. ``"duration=5"``.

    Returns
    -------
    Scenario

    Raises
    ------
    SpecError
        For any invalid input, with file, line and key path.
    """
    data, lines, source = read_input(path, settings, "scenario")
    return build_scenario(data, source, lines)


def build_scenario(data: Any, source: str = "<scenario>", lines: Mapping[tuple, int] | None = None) -> Scenario:
    """Validate plain data (as parsed from YAML) and build a :class:`Scenario`.

    Raises
    ------
    SpecError
        For the first problem found, with its key path and line.
    """
    fail = failure(source, lines)
    validate(data, package_schema("popocp.platoon"), fail, "a scenario")

    duration, dt = float(data["duration"]), float(data["dt"])
    if not duration / dt <= MAX_PLATOON_STEPS:
        raise fail(("dt",), f"duration / dt = {duration / dt:.3g} steps, above {MAX_PLATOON_STEPS:,} (the limit)")
    for path, count, limit in (
        (("vehicles", "positions"), len(data["vehicles"]["positions"]), MAX_VEHICLES),
        (("frames",), data.get("frames", DEFAULTS["frames"]), MAX_FRAMES),
    ):
        if count > limit:
            raise fail(path, f"{int(count):,} {path[-1]}, above {limit:,} (the limit)")
    steps = round(duration / dt)
    if steps < 1 or abs(steps * dt - duration) > 1e-9 * duration:
        raise fail(("dt",), f"duration {duration:g} must be a positive whole number of steps dt = {dt:g}")
    vehicles = _vehicles(data["vehicles"], fail)
    obstacles = tuple(Obstacle(np.array(o["center"], float), float(o["radius"])) for o in data.get("obstacles", []))
    own = data.get("combination", {})
    combination = _combination(DEFAULTS["combination"], own, ("combination",), fail)
    compare = tuple(
        _combination(combination.__dict__, item, ("compare", i), fail, own)
        for i, item in enumerate(data.get("compare", []))
    )
    requested = tuple(float(s) for s in data.get("snapshots", np.linspace(0.0, duration, 5)))
    snapshots = tuple(s for s in requested if s <= duration)
    notes: tuple[str, ...] = ()
    if len(snapshots) < len(requested):
        late = ", ".join(f"{s:g}" for s in requested if s > duration)
        notes = (f"snapshots after the end ({duration:g}) were dropped: {late}",)
    return Scenario(
        name=data["name"],
        description=data.get("description", "").strip(),
        duration=duration,
        dt=dt,
        vehicles=vehicles,
        obstacles=obstacles,
        levels=_levels(data["tasks"], vehicles.count, obstacles, fail),
        combination=combination,
        compare=compare,
        tracking=_tracking(data.get("tracking", {}), vehicles.kind, fail),
        snapshots=snapshots,
        notes=notes,
        frames=int(data.get("frames", DEFAULTS["frames"])),
        source=source,
        data=data,
    )


def _vehicles(item: dict, fail) -> Vehicles:
    positions = np.array(item["positions"], float)
    n, kind = len(positions), item["kind"]
    if item.get("count", n) != n:
        raise fail(("vehicles", "count"), f"count {item['count']} does not match the {n} positions")
    headings = np.zeros(n)
    if kind == "holonomic":
        for key in ("headings", "max_turn_rate"):
            if key in item:
                raise fail(("vehicles", key), f"{key} is for unicycles (kind: unicycle)")
    else:
        if "max_turn_rate" not in item:
            raise fail(("vehicles",), "'max_turn_rate' is missing (a required key for unicycles)")
        if "headings" in item:
            if len(item["headings"]) != n:
                raise fail(("vehicles", "headings"), f"give one heading per vehicle ({n}), got {len(item['headings'])}")
            headings = np.array(item["headings"], float)
    return Vehicles(
        kind=kind,
        positions=positions,
        headings=headings,
        radius=float(item.get("radius", DEFAULTS["radius"])),
        max_speed=float(item["max_speed"]),
        max_turn_rate=float(item.get("max_turn_rate", math.inf)),
    )


def _combination(
    defaults: Mapping[str, Any], item: Mapping[str, Any], path: tuple, fail, inherited: Mapping[str, Any] | None = None
) -> Combination:
    """Merge ``item`` over ``defaults`` and check it; an inherited bad value is blamed on ``combination.<key>``."""
    merged = {**defaults, **item}
    if merged["form"] not in FORMS:
        raise fail((*path, "form"), f"unknown form {merged['form']!r} (allowed: {', '.join(FORMS)})")
    if merged["method"] not in METHODS:
        raise fail((*path, "method"), f"unknown method {merged['method']!r} (allowed: {', '.join(METHODS)})")
    if merged["method"] == "filtered" and not merged["threshold"] > 0:
        if "threshold" not in item and inherited is not None and "threshold" in inherited:
            raise fail(
                ("combination", "threshold"),
                f"the filtered method of {path[0]}[{path[1]}] needs a threshold > 0 (inherited from here)",
            )
        raise fail((*path, "threshold"), "the filtered method needs a threshold > 0")
    return Combination(merged["form"], merged["method"], float(merged["damping"]), float(merged["threshold"]))


def _tracking(item: dict, kind: str, fail) -> Tracking:
    allowed = CONTROLLERS[kind]
    controller = item.get("controller", allowed[0])
    if controller not in allowed:
        raise fail(
            ("tracking", "controller"),
            f"{controller!r} is not a controller for {kind} vehicles (allowed: {', '.join(allowed)})",
        )
    for key in item:
        if key != "controller" and key not in CONTROLLER_KEYS[controller]:
            raise fail(
                ("tracking", key),
                f"{key} is not a setting of the {controller} controller "
                f"(its settings: {', '.join(sorted(CONTROLLER_KEYS[controller]))})",
            )
    merged = {**DEFAULTS["tracking"], **item}
    return Tracking(controller, *(float(merged[k]) for k in ("gain", "lookahead", "kx", "ky", "ktheta")))


def _waypoints(item: dict, key: str, width: int, path: tuple, fail) -> Waypoints:
    points = item["waypoints"]
    times = np.array([p["t"] for p in points], float)
    for k in range(1, len(times)):
        if not times[k] > times[k - 1]:
            raise fail(
                (*path, "waypoints", k, "t"), f"waypoint times must increase ({times[k]:g} after {times[k - 1]:g})"
            )
    values = np.array([np.broadcast_to(np.asarray(p[key], float), (width,)) for p in points])
    return Waypoints(times, values, item.get("interpolation", "linear"))


def _check_avoidance_size(n: int, path: tuple, fail) -> None:
    """Refuse a ``vehicle_avoidance`` task whose dense Jacobian exceeds :data:`MAX_AVOIDANCE_JACOBIAN` numbers."""
    rows = n * (n - 1) // 2
    if rows * 2 * n > MAX_AVOIDANCE_JACOBIAN:
        raise fail(
            path,
            f"a vehicle_avoidance task of {n:,} vehicles has a {rows:,} × {2 * n:,} Jacobian "
            f"({rows * 2 * n:,} numbers), above {MAX_AVOIDANCE_JACOBIAN:,} (the limit)",
        )


def _levels(items: list, n: int, obstacles: tuple[Obstacle, ...], fail) -> tuple[StackEntry, ...]:
    levels: list[StackEntry] = []
    seen: dict[str, int] = {}
    for i, item in enumerate(items):
        kind, path = item["kind"], ("tasks", i)
        if kind in seen:
            raise fail((*path, "kind"), f"task {kind!r} is already listed (tasks[{seen[kind]}])")
        seen[kind] = i
        if kind in ("vehicle_avoidance", "variance", "formation") and n < 2:
            raise fail((*path, "kind"), f"a {kind} task needs at least 2 vehicles")
        common = {
            "kind": kind,
            "gain": float(item["gain"]),
            "priority": int(item.get("priority", DEFAULT_PRIORITY[kind])),
        }
        if kind == "obstacle_avoidance":
            if not obstacles:
                raise fail((*path, "kind"), "an obstacle_avoidance task needs obstacles")
            for k, obstacle in enumerate(obstacles):
                obstacle_task = task_functions.ObstacleAvoidance(
                    obstacle.center,
                    obstacle.radius,
                    float(item["threshold"]),
                    width=float(item.get("width", 0.5)),
                    vehicles=n,
                    name=f"obstacle[{k}]",
                )
                levels.append(
                    StackEntry(
                        obstacle_task.name, task=obstacle_task, desired=constant(obstacle_task.desired(n)), **common
                    )
                )
        elif kind == "vehicle_avoidance":
            _check_avoidance_size(n, (*path, "kind"), fail)
            vehicle_task = task_functions.VehicleAvoidance(
                float(item["threshold"]), width=float(item.get("width", 0.5)), vehicles=n
            )
            levels.append(
                StackEntry(vehicle_task.name, task=vehicle_task, desired=constant(vehicle_task.desired(n)), **common)
            )
        elif kind == "barycenter":
            levels.append(
                StackEntry(
                    "barycenter",
                    task=task_functions.Barycenter(),
                    desired=_waypoints(item["path"], "position", 2, (*path, "path"), fail),
                    **common,
                )
            )
        elif kind == "variance":
            levels.append(
                StackEntry(
                    "variance",
                    task=task_functions.Variance(),
                    desired=_waypoints(item["schedule"], "value", 2, (*path, "schedule"), fail),
                    **common,
                )
            )
        else:
            if len(item["offsets"]) != n:
                raise fail((*path, "offsets"), f"give one offset per vehicle ({n}), got {len(item['offsets'])}")
            formation = task_functions.Formation(np.array(item["offsets"], float))
            levels.append(StackEntry("formation", task=formation, desired=constant(formation.desired), **common))
    return tuple(sorted(levels, key=lambda level: level.priority))
