"""The two stages of the platoon controller, and what is measured about a run.

Stage 1 (:func:`references`) is the platoon-level algorithm: from the initial
positions in the scenario it integrates the reference positions ``p_ref`` with
``ṗ_ref = combine(levels at p_ref)`` (explicit Euler, step ``dt``). It reads
only the scenario and its own state, never a measured position, so every
vehicle can run an identical copy on board and take its own row
(:meth:`References.vehicle`); nothing has to be communicated.

Stage 2 (:func:`simulate`) lets each vehicle's controller
(:mod:`popocp.platoon.vehicles`) track that row, independently of the others.

A stage-1 run stops early (``diverged_at``) if the reference leaves the
``|p| < BLOWUP`` box or stops being finite, as undamped inverses near a
singularity can make it do. A vehicle's state is held to the same box: if
one leaves it or stops being finite (e.g. an absurd tracking gain), the run
is cut to the samples before and counts as diverged in stage 2
(:attr:`Run.diverged_at`, :attr:`Run.diverged_stage`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from popocp.platoon.priority import combine, level_from_task
from popocp.platoon.scenario import Combination, Scenario
from popocp.platoon.tasks import pairs
from popocp.platoon.vehicles import Track, track

#: A reference coordinate beyond this size counts as a blown-up run.
BLOWUP = 1e6

#: The last fraction of the duration over which "steady" errors are averaged.
STEADY_FRACTION = 0.1


@dataclass(frozen=True)
class References:
    """A stage-1 run: the reference of every vehicle and the log of every step.

    ``K + 1`` samples; ``K`` is the scenario's number of steps unless the run diverged.

    Attributes
    ----------
    combination
        The priority form and inversion used.
    names
        The levels' names, highest priority first.
    t
        ``(K + 1,)`` times.
    position, velocity
        ``(K + 1, n, 2)`` reference positions and the velocities commanded at them.
    errors
        ``(K + 1, L)`` per level: ``‖σ_d − σ‖``; for an avoidance level, how far the
        deepest row is inside its threshold, ``max(0, max_rows(σ_d − σ))``.
    activation
        ``(K + 1, L)`` per level, the largest row activation (1 for the always-on tasks).
    sigma_min, damping
        ``(K + 1, L)`` per level, ``σ_min`` of the inverted matrix and the damping used
        (``nan`` and 0 while a level has no active row).
    diverged_at
        The time at which stage 1 was stopped, or ``None``.
    """

    combination: Combination
    names: tuple[str, ...]
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    errors: np.ndarray
    activation: np.ndarray
    sigma_min: np.ndarray
    damping: np.ndarray
    diverged_at: float | None

    def vehicle(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(K + 1, 2)`` reference position and velocity of vehicle ``index``."""
        return self.position[:, index], self.velocity[:, index]

    @property
    def speed(self) -> np.ndarray:
        """``(K + 1, n)`` commanded reference speed of every vehicle."""
        return np.linalg.norm(self.velocity, axis=2)

    def head(self, samples: int) -> References:
        """The first ``samples`` samples (``diverged_at`` is kept: it is stage 1's own)."""
        keep = slice(0, samples)
        arrays = ("t", "position", "velocity", "errors", "activation", "sigma_min", "damping")
        return replace(self, **{name: getattr(self, name)[keep] for name in arrays})


def _outside(values: np.ndarray) -> np.ndarray:
    """Per leading index, whether any of the trailing values is non-finite or at least :data:`BLOWUP` in size."""
    flat = values.reshape(len(values), -1)
    return ~np.all(np.isfinite(flat), axis=1) | np.any(np.abs(np.nan_to_num(flat)) >= BLOWUP, axis=1)


def references(scenario: Scenario, combination: Combination | None = None) -> References:
    """Stage 1: integrate the platoon's reference positions from the task references alone.

    Parameters
    ----------
    scenario
        The scenario (initial positions, task stack, step).
    combination
        Priority form and inversion; default the scenario's.

    Returns
    -------
    References
    """
    combination = combination or scenario.combination
    stack = scenario.levels
    steps, dt, n = scenario.steps, scenario.dt, scenario.vehicles.count
    shape = (steps + 1, len(stack))
    position, velocity = np.empty((steps + 1, n, 2)), np.empty((steps + 1, n, 2))
    errors, activation, sigma_min, damping = (np.empty(shape) for _ in range(4))
    p = scenario.vehicles.positions.astype(float)
    last, diverged_at = steps, None
    for k in range(steps + 1):
        t = k * dt
        levels = []
        for j, entry in enumerate(stack):
            value = entry.task.evaluate(p)
            desired, rate = entry.desired(t)
            error = desired - value.value
            errors[k, j] = max(0.0, float(np.max(error))) if entry.avoidance else float(np.linalg.norm(error))
            activation[k, j] = value.activation
            levels.append(level_from_task(value, desired, entry.gain, rate))
        step = combine(levels, combination.form, combination.method, combination.damping, combination.threshold)
        position[k], velocity[k] = p, step.velocity.reshape(n, 2)
        sigma_min[k], damping[k] = step.sigma_min, step.damping
        if k < steps:
            p = p + dt * velocity[k]
            if _outside(p[None])[0]:
                last, diverged_at = k, (k + 1) * dt
                break
    keep = slice(0, last + 1)
    return References(
        combination,
        tuple(entry.name for entry in stack),
        dt * np.arange(last + 1),
        position[keep],
        velocity[keep],
        errors[keep],
        activation[keep],
        sigma_min[keep],
        damping[keep],
        diverged_at,
    )


@dataclass(frozen=True)
class Run:
    """Both stages of one scenario under one combination, and what is measured about them.

    Attributes
    ----------
    scenario
        The scenario.
    references
        Stage 1, on the same samples as ``tracks``.
    tracks
        Stage 2, one per vehicle; cut before the first sample at which a vehicle diverged.
    diverged_at
        The time at which the run was stopped (stage 1 or 2), or ``None``.
    diverged_stage
        ``"references"`` (stage 1), ``"vehicles"`` (stage 2), or ``None``.
    """

    scenario: Scenario
    references: References
    tracks: tuple[Track, ...]
    diverged_at: float | None = None
    diverged_stage: str | None = None

    @property
    def t(self) -> np.ndarray:
        """``(K + 1,)`` times."""
        return self.references.t

    @cached_property
    def positions(self) -> np.ndarray:
        """``(K + 1, n, 2)`` the vehicles' positions."""
        return np.stack([tr.position for tr in self.tracks], axis=1)

    @property
    def steady(self) -> slice:
        """The samples of the last :data:`STEADY_FRACTION` of the duration (empty if the run diverged)."""
        if self.diverged_at is not None:
            return slice(0, 0)
        return slice(int(np.floor((1.0 - STEADY_FRACTION) * self.scenario.steps)), None)

    def obstacle_margin(self, positions: np.ndarray | None = None) -> np.ndarray:
        """``(K + 1,)`` each vehicle center's smallest distance to an obstacle's boundary (``inf`` if no obstacle)."""
        positions = self.positions if positions is None else positions
        margin = np.full(len(positions), np.inf)
        for obstacle in self.scenario.obstacles:
            distance = np.linalg.norm(positions - obstacle.center, axis=2) - obstacle.radius
            margin = np.minimum(margin, distance.min(axis=1))
        return margin

    def separation(self, positions: np.ndarray | None = None) -> np.ndarray:
        """``(K + 1,)`` the smallest distance between two vehicles' centers (``inf`` for one vehicle)."""
        positions = self.positions if positions is None else positions
        first, second = pairs(positions.shape[1])
        if first.size == 0:
            return np.full(len(positions), np.inf)
        return np.linalg.norm(positions[:, first] - positions[:, second], axis=2).min(axis=1)

    def collisions(self) -> int:
        """Number of contacts that begin during the run: a vehicle's body entering an obstacle or another body."""
        radius, positions = self.scenario.vehicles.radius, self.positions
        contact = [np.linalg.norm(positions - o.center, axis=2) < o.radius + radius for o in self.scenario.obstacles]
        first, second = pairs(positions.shape[1])
        contact.append(np.linalg.norm(positions[:, first] - positions[:, second], axis=2) < 2 * radius)
        events = 0
        for inside in contact:
            events += int(np.sum(inside[0])) + int(np.sum(inside[1:] & ~inside[:-1]))
        return events

    @property
    def tracking_error(self) -> np.ndarray:
        """``(K + 1, n)`` distance from each vehicle's tracked point to its reference."""
        return np.stack([tr.error for tr in self.tracks], axis=1)

    @property
    def vehicle_speed(self) -> np.ndarray:
        """``(K, n)`` each vehicle's speed over each step."""
        return np.stack([tr.speed for tr in self.tracks], axis=1)

    def summary(self) -> dict:
        """One row of the comparison table (plain numbers; ``None`` where undefined)."""
        refs, steady = self.references, self.steady
        row = {
            "combination": refs.combination.label,
            "form": refs.combination.form,
            "method": refs.combination.method,
            "damping": refs.combination.damping,
            "threshold": refs.combination.threshold,
            "diverged_at": self.diverged_at,
            "diverged_stage": self.diverged_stage,
            "peak_reference_speed": _finite(np.max(refs.speed)),
            "peak_vehicle_speed": _finite(np.max(self.vehicle_speed)) if len(self.t) > 1 else 0.0,
        }
        for j, entry in enumerate(self.scenario.levels):
            if not entry.avoidance:
                row[f"steady_error_{entry.name}"] = (
                    _finite(np.mean(refs.errors[steady, j])) if len(self.t[steady]) else None
                )
        row.update(
            {
                "collisions": self.collisions(),
                "min_obstacle_margin": _finite(np.min(self.obstacle_margin())),
                "min_separation": _finite(np.min(self.separation())),
                "steady_tracking_error": _finite(np.mean(self.tracking_error[steady].max(axis=1)))
                if len(self.t[steady])
                else None,
                "min_sigma": _finite(np.nanmin(refs.sigma_min)) if np.any(np.isfinite(refs.sigma_min)) else None,
                "max_damping": _finite(np.max(refs.damping)),
            }
        )
        return row


def _finite(value: float) -> float | None:
    """A float for JSON: ``None`` for ``inf`` or ``nan``."""
    value = float(value)
    return value if np.isfinite(value) else None


def _vehicles_outside(tracks: tuple[Track, ...]) -> np.ndarray:
    """``(K + 1,)`` whether some vehicle's state is non-finite or its position outside the :data:`BLOWUP` box."""
    states = np.stack([tr.state for tr in tracks], axis=1)
    return _outside(states[..., :2]) | ~np.all(np.isfinite(states.reshape(len(states), -1)), axis=1)


def simulate(scenario: Scenario, combination: Combination | None = None) -> Run:
    """Run stage 1 and then every vehicle's stage-2 controller on its own reference.

    Parameters
    ----------
    scenario
        The scenario.
    combination
        Priority form and inversion; default the scenario's.

    Returns
    -------
    Run
    """
    refs = references(scenario, combination)
    with np.errstate(over="ignore", invalid="ignore"):  # a vehicle that overflows is caught just below
        tracks = tuple(
            track(scenario.controller(), scenario.vehicles.initial_state(i), refs.t, *refs.vehicle(i))
            for i in range(scenario.vehicles.count)
        )
    outside = _vehicles_outside(tracks)
    if np.any(outside[1:]):
        samples = int(np.argmax(outside[1:])) + 1
        tracks = tuple(tr.head(samples) for tr in tracks)
        return Run(scenario, refs.head(samples), tracks, samples * scenario.dt, "vehicles")
    stage = None if refs.diverged_at is None else "references"
    return Run(scenario, refs, tracks, refs.diverged_at, stage)
