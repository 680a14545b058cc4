"""Stage 2: each vehicle's own controller tracking its reference position.

A controller sees only its vehicle's state and that vehicle's reference
``p_ref,i(t)``, ``ṗ_ref,i(t)`` (and ``p̈_ref,i`` by a backward difference of the
sampled velocity); it never sees another vehicle, so the vehicles need no
communication. Three controllers:

* :class:`Holonomic`: a velocity-controlled point, ``u = ṗ_ref + k (p_ref − p)``,
  scaled down to the speed limit;
* :class:`LookAhead`: a unicycle ``(x, y, θ)`` whose point ``z = (x, y) + b (cos θ, sin θ)``
  at distance ``b`` ahead is steered as a holonomic point through the invertible
  map ``ż = [[cos θ, −b sin θ], [sin θ, b cos θ]] (v, ω)``;
* :class:`Kanayama`: the unicycle tracking law of Kanayama et al. (1990) in the
  error posture of the vehicle frame, with the reference heading and turn rate
  taken from ``ṗ_ref`` and ``p̈_ref``.

The unicycle commands ``(v, ω)`` are scaled together by one factor so that
``|v| ≤ v_max`` and ``|ω| ≤ ω_max``; this keeps the commanded curvature ``ω/v``.
A unicycle moves exactly along the arc of its constant ``(v, ω)`` over each step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

CONTROLLERS = {"holonomic": ("proportional",), "unicycle": ("lookahead", "kanayama")}
"""Tracking controllers available for each vehicle kind."""

#: Below this reference speed a Kanayama controller keeps its last reference heading (atan2 is undefined at rest).
REST_SPEED = 1e-6


class Controller(Protocol):
    """A vehicle's tracking controller (see :func:`track`)."""

    def point(self, state: np.ndarray) -> tuple[float, float]:
        """The point of the vehicle that tracks the reference."""

    def command(self, state: np.ndarray, reference: Sample, memory: dict) -> tuple[float, ...]:
        """The saturated input for one step; ``memory`` persists between steps of one vehicle."""

    def advance(self, state: np.ndarray, command: tuple[float, ...], dt: float) -> np.ndarray:
        """The state after holding ``command`` for ``dt``."""


@dataclass(frozen=True)
class Sample:
    """The reference of one vehicle at one time: position, velocity and acceleration (each ``(x, y)``)."""

    position: tuple[float, float]
    velocity: tuple[float, float]
    acceleration: tuple[float, float]


@dataclass(frozen=True)
class Holonomic:
    """A velocity-controlled point: ``u = ṗ_ref + gain (p_ref − p)`` with ``|u| ≤ max_speed``.

    Parameters
    ----------
    gain
        Proportional gain on the position error [1/s].
    max_speed
        Speed limit.
    """

    gain: float
    max_speed: float

    def point(self, state: np.ndarray) -> tuple[float, float]:
        """The vehicle's position."""
        return float(state[0]), float(state[1])

    def command(self, state: np.ndarray, reference: Sample, memory: dict) -> tuple[float, float]:
        """The velocity ``(u_x, u_y)``, scaled to the speed limit."""
        (xr, yr), (vx, vy) = reference.position, reference.velocity
        ux, uy = vx + self.gain * (xr - state[0]), vy + self.gain * (yr - state[1])
        scale = max(1.0, math.hypot(ux, uy) / self.max_speed)
        return float(ux / scale), float(uy / scale)

    def advance(self, state: np.ndarray, command: tuple[float, ...], dt: float) -> np.ndarray:
        """Move at the commanded velocity for ``dt``."""
        return np.array([state[0] + command[0] * dt, state[1] + command[1] * dt])


@dataclass(frozen=True)
class _Unicycle:
    """Speed and turn-rate limits and the exact motion of a unicycle ``(x, y, θ)`` with inputs ``(v, ω)``."""

    max_speed: float
    max_turn_rate: float

    def saturate(self, v: float, w: float) -> tuple[float, float]:
        """Scale ``(v, ω)`` by one factor into ``|v| ≤ max_speed``, ``|ω| ≤ max_turn_rate``."""
        scale = max(1.0, abs(v) / self.max_speed, abs(w) / self.max_turn_rate)
        return float(v / scale), float(w / scale)

    def advance(self, state: np.ndarray, command: tuple[float, ...], dt: float) -> np.ndarray:
        """Move along the arc of constant ``(v, ω)`` for ``dt``."""
        x, y, theta = state
        v, w = command
        turn = w * dt
        if abs(turn) > 1e-9:
            x += v / w * (math.sin(theta + turn) - math.sin(theta))
            y -= v / w * (math.cos(theta + turn) - math.cos(theta))
        else:
            x += v * dt * math.cos(theta + 0.5 * turn)
            y += v * dt * math.sin(theta + 0.5 * turn)
        return np.array([x, y, theta + turn])


@dataclass(frozen=True)
class LookAhead(_Unicycle):
    """A unicycle steering its look-ahead point ``z = (x, y) + b (cos θ, sin θ)`` onto the reference.

    With ``u = ṗ_ref + gain (p_ref − z)`` the inputs are
    ``v = cos θ u_x + sin θ u_y`` and ``ω = (−sin θ u_x + cos θ u_y) / b``
    (the inverse of the map from ``(v, ω)`` to ``ż``), then saturated.

    Parameters
    ----------
    max_speed, max_turn_rate
        Limits on ``|v|`` and ``|ω|``.
    gain
        Proportional gain on the error of the look-ahead point [1/s].
    distance
        The look-ahead distance ``b > 0``.
    """

    gain: float = 1.0
    distance: float = 0.2

    def point(self, state: np.ndarray) -> tuple[float, float]:
        """The look-ahead point ``z``."""
        x, y, theta = state
        return float(x + self.distance * math.cos(theta)), float(y + self.distance * math.sin(theta))

    def command(self, state: np.ndarray, reference: Sample, memory: dict) -> tuple[float, float]:
        """``(v, ω)`` that move ``z`` with ``ṗ_ref + gain (p_ref − z)``, saturated."""
        zx, zy = self.point(state)
        (xr, yr), (vx, vy) = reference.position, reference.velocity
        ux, uy = vx + self.gain * (xr - zx), vy + self.gain * (yr - zy)
        c, s = math.cos(state[2]), math.sin(state[2])
        return self.saturate(c * ux + s * uy, (-s * ux + c * uy) / self.distance)


@dataclass(frozen=True)
class Kanayama(_Unicycle):
    """Kanayama et al.'s (1990) tracking law for a unicycle.

    With the error posture in the vehicle frame
    ``e_x = cos θ Δx + sin θ Δy``, ``e_y = −sin θ Δx + cos θ Δy``, ``e_θ = θ_r − θ``
    (``Δ = p_ref − p``), the inputs are ``v = v_r cos e_θ + k_x e_x`` and
    ``ω = ω_r + v_r (k_y e_y + k_θ sin e_θ)``, then saturated. The reference
    posture comes from the reference velocity: ``θ_r = atan2(ẏ_r, ẋ_r)``,
    ``v_r = |ṗ_r|``, ``ω_r = (ẋ_r ÿ_r − ẏ_r ẍ_r) / v_r²``; while the reference
    is at rest the last ``θ_r`` is kept (initially the vehicle's heading) and
    ``ω_r = 0``.

    Parameters
    ----------
    max_speed, max_turn_rate
        Limits on ``|v|`` and ``|ω|``.
    kx, ky, ktheta
        The gains ``k_x`` [1/s], ``k_y`` [1/m²] and ``k_θ`` [1/m].
    """

    kx: float = 1.0
    ky: float = 4.0
    ktheta: float = 2.0

    def point(self, state: np.ndarray) -> tuple[float, float]:
        """The vehicle's position."""
        return float(state[0]), float(state[1])

    def command(self, state: np.ndarray, reference: Sample, memory: dict) -> tuple[float, float]:
        """``(v, ω)`` of the tracking law, saturated."""
        x, y, theta = state
        (xr, yr), (vx, vy), (ax, ay) = reference.position, reference.velocity, reference.acceleration
        speed = math.hypot(vx, vy)
        if speed > REST_SPEED:
            heading, turn_rate = math.atan2(vy, vx), (vx * ay - vy * ax) / speed**2
            memory["heading"] = heading
        else:
            heading, turn_rate = memory.setdefault("heading", float(theta)), 0.0
        c, s = math.cos(theta), math.sin(theta)
        ex, ey = c * (xr - x) + s * (yr - y), -s * (xr - x) + c * (yr - y)
        etheta = math.atan2(math.sin(heading - theta), math.cos(heading - theta))
        return self.saturate(
            speed * math.cos(etheta) + self.kx * ex, turn_rate + speed * (self.ky * ey + self.ktheta * math.sin(etheta))
        )


@dataclass(frozen=True)
class Track:
    """One vehicle's tracking run on the reference's time grid.

    Attributes
    ----------
    t
        ``(T + 1,)`` times.
    state
        ``(T + 1, d)`` states: ``(x, y)`` or ``(x, y, θ)``.
    point
        ``(T + 1, 2)`` the tracked point (the look-ahead point, or the position).
    command
        ``(T, c)`` the saturated inputs held over each step: ``(u_x, u_y)`` or ``(v, ω)``.
    error
        ``(T + 1,)`` distance from the tracked point to the reference.
    """

    t: np.ndarray
    state: np.ndarray
    point: np.ndarray
    command: np.ndarray
    error: np.ndarray

    @property
    def position(self) -> np.ndarray:
        """``(T + 1, 2)`` the vehicle's position."""
        return self.state[:, :2]

    @property
    def speed(self) -> np.ndarray:
        """``(T,)`` the vehicle's speed over each step."""
        return np.hypot(*self.command.T) if self.state.shape[1] == 2 else np.abs(self.command[:, 0])

    def head(self, samples: int) -> Track:
        """The first ``samples`` samples and the ``samples − 1`` commands between them."""
        return Track(
            self.t[:samples],
            self.state[:samples],
            self.point[:samples],
            self.command[: samples - 1],
            self.error[:samples],
        )


def track(
    controller: Controller, initial: np.ndarray, t: np.ndarray, position: np.ndarray, velocity: np.ndarray
) -> Track:
    """Run one vehicle's controller against its own sampled reference.

    Parameters
    ----------
    controller
        A :class:`Holonomic`, :class:`LookAhead` or :class:`Kanayama`.
    initial
        The vehicle's initial state ``(x, y)`` or ``(x, y, θ)``.
    t
        ``(T + 1,)`` sample times, equally spaced.
    position, velocity
        ``(T + 1, 2)`` the vehicle's reference position and velocity at ``t``.
        The acceleration is their backward difference (zero at the start).

    Returns
    -------
    Track
    """
    steps = len(t) - 1
    dt = float(t[1] - t[0]) if steps else 0.0
    acceleration = np.zeros_like(velocity)
    if steps:
        acceleration[1:] = np.diff(velocity, axis=0) / dt
    states = np.empty((steps + 1, len(initial)))
    states[0] = initial
    commands = np.empty((steps, 2))
    memory: dict = {}
    for k in range(steps):
        sample = Sample(tuple(position[k]), tuple(velocity[k]), tuple(acceleration[k]))
        commands[k] = controller.command(states[k], sample, memory)
        states[k + 1] = controller.advance(states[k], tuple(commands[k]), dt)
    points = np.array([controller.point(s) for s in states])
    return Track(
        t=np.asarray(t, float), state=states, point=points, command=commands, error=np.hypot(*(points - position).T)
    )
