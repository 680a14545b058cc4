"""How the real robots differ from the model: the disturbances of the closed-loop study.

The paper's conclusion names what a closed loop must cope with: "potential
changes in the robotic population, such as failures and commands not executed
properly", and a model that is wrong. Each disturbance acts on individual
robots of the Monte Carlo (:mod:`popocp.analysis.agents`), seeded, and the
open-loop and closed-loop policies see the same draws (common random numbers):

``speed_factor``
    True speed over model speed, for every state (``speed_factor=0.8``) or per
    state (``speed_factor.left=0.8``).
``speed_spread``
    Per-robot relative spread of the speed: robot r moves at ``(1 + s z_r)``
    times its state's (true) velocity, ``z_r`` standard normal, the factor
    clipped at :data:`MIN_SPEED_MULTIPLIER`.
``rate_factor``
    True switching rates over the commanded ones (the control-driven
    transitions; constant rates are the model's).
``command_loss``
    The probability that a robot misses a broadcast and keeps its previous
    rates. A broadcast is made at the start of every control interval (the
    rates of that interval); every robot knows the first one.
``failure_rate``
    Failures per robot and hour: at an exponential time a robot halts where it
    is, keeps its state and responds to nothing. It still counts in J with the
    weight of its state and position (a robot that stopped in the target
    counts), and the observer sees it like any other robot: it cannot tell a
    halted robot from a stopped one.
``observed_fraction``
    The share of the robots on the domain that the observer sees at each
    re-plan (a fresh random subset each time); the histogram is scaled by it.
``initial_shift``
    An offset added to every initial position (per axis in the plane, or one
    number for every axis).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

from popocp.errors import SpecError, quote
from popocp.spec.loading import read_yaml
from popocp.spec.problem import Problem

#: A robot of ``speed_spread`` never moves slower than this fraction of its state's speed (nor backwards).
MIN_SPEED_MULTIPLIER = 0.05

#: Largest ``speed_factor`` and ``rate_factor`` (a disturbance, not a different problem; the RK4 step count
#: of the robots and of the true model grows with it).
MAX_FACTOR = 10.0

#: Smallest ``speed_factor`` and ``rate_factor``: 1 / :data:`MAX_FACTOR` (the true model of a rate factor r
#: divides ε by r², which overflows for a tiny r).
MIN_FACTOR = 1 / MAX_FACTOR

#: Largest ``failure_rate`` per robot and hour.
MAX_FAILURE_RATE = 1000.0


@dataclass(frozen=True)
class Disturbances:
    """The true robots against the model (see the module docstring). The defaults are no disturbance.

    Attributes
    ----------
    speed_factor
        ``(N,)`` true speed over model speed, per state.
    speed_spread, rate_factor, command_loss, failure_rate, observed_fraction
        As in the module docstring.
    initial_shift
        ``(D,)`` offset of the initial positions, per axis.
    """

    speed_factor: tuple[float, ...]
    speed_spread: float = 0.0
    rate_factor: float = 1.0
    command_loss: float = 0.0
    failure_rate: float = 0.0
    observed_fraction: float = 1.0
    initial_shift: tuple[float, ...] = (0.0,)

    @classmethod
    def none(cls, problem: Problem) -> Disturbances:
        """No disturbance: the robots are the model."""
        return cls(speed_factor=(1.0,) * len(problem.states), initial_shift=(0.0,) * problem.dimension)

    @property
    def model_is_wrong(self) -> bool:
        """Whether the true dynamics differ from the model's (a perfect-knowledge optimum then exists apart)."""
        return any(f != 1.0 for f in self.speed_factor) or self.rate_factor != 1.0

    def summary(self, problem: Problem) -> dict[str, Any]:
        """The settings, for ``closed_loop.json``."""
        return {
            "speed_factor": dict(zip(problem.state_names, self.speed_factor)),
            "speed_spread": self.speed_spread,
            "rate_factor": self.rate_factor,
            "command_loss": self.command_loss,
            "failure_rate": self.failure_rate,
            "observed_fraction": self.observed_fraction,
            "initial_shift": list(self.initial_shift),
        }

    def label(self, problem: Problem) -> str:
        """A short text of what is disturbed: ``nominal`` or ``speed_factor 0.8, command_loss 0.3``."""
        parts = []
        factors = set(self.speed_factor)
        if factors != {1.0}:
            parts.append(
                f"speed_factor {self.speed_factor[0]:g}"
                if len(factors) == 1
                else "speed_factor "
                + ", ".join(f"{n} {f:g}" for n, f in zip(problem.state_names, self.speed_factor) if f != 1)
            )
        for name, neutral in (
            ("speed_spread", 0.0),
            ("rate_factor", 1.0),
            ("command_loss", 0.0),
            ("failure_rate", 0.0),
            ("observed_fraction", 1.0),
        ):
            if getattr(self, name) != neutral:
                parts.append(f"{name} {getattr(self, name):g}")
        if any(self.initial_shift):
            parts.append("initial_shift " + ", ".join(f"{s:g}" for s in self.initial_shift))
        return ", ".join(parts) or "nominal"


#: The range of every number of a :class:`Disturbances` but ``initial_shift`` (within ± the axis's length):
#: ``(low, high, low_closed, high_closed)``; ``speed_factor``'s is that of each state's factor.
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "speed_factor": (MIN_FACTOR, MAX_FACTOR, True, True),
    "speed_spread": (0.0, 1.0, True, True),
    "rate_factor": (MIN_FACTOR, MAX_FACTOR, True, True),
    "command_loss": (0.0, 1.0, True, False),
    "failure_rate": (0.0, MAX_FAILURE_RATE, True, True),
    "observed_fraction": (0.0, 1.0, False, True),
}

#: The keys of ``--disturb`` and of the spec's ``closed_loop.disturbances``, with what each allows.
KEYS: dict[str, str] = {
    "speed_factor": f"a number in [{MIN_FACTOR:g}, {MAX_FACTOR:g}], or speed_factor.<state>",
    "speed_spread": "a number in [0, 1]",
    "rate_factor": f"a number in [{MIN_FACTOR:g}, {MAX_FACTOR:g}]",
    "command_loss": "a probability in [0, 1)",
    "failure_rate": f"a number in [0, {MAX_FAILURE_RATE:g}] per robot and hour",
    "observed_fraction": "a fraction in (0, 1]",
    "initial_shift": "a number, or a list of one number per axis",
}


def parse_disturbances(
    problem: Problem, settings: Mapping[str, Any] | Iterable[str], source: str = "--disturb"
) -> Disturbances:
    """Disturbances from ``KEY=VALUE`` strings (``--disturb``) or a mapping (the spec's ``closed_loop`` section).

    Raises
    ------
    SpecError
        For an unknown key or state, or a value outside what :data:`KEYS` allows.
    """
    items = settings.items() if isinstance(settings, Mapping) else (_split(text, source) for text in settings)
    values: dict[str, Any] = {}
    factors = [1.0] * len(problem.states)
    for key, value in items:
        name, _, state = str(key).partition(".")
        if name not in KEYS or (state and name != "speed_factor"):
            raise SpecError(f"unknown disturbance {quote(key)} (allowed: {', '.join(KEYS)})", source=source, path=key)
        if name == "speed_factor":
            if isinstance(value, Mapping):  # the spec's form {left: 0.8}
                for sub, number in value.items():
                    factors[_state(problem, sub, source, key)] = _number(number, name, source, f"{key}.{sub}")
            elif state:
                factors[_state(problem, state, source, key)] = _number(value, name, source, key)
            else:
                factors = [_number(value, name, source, key)] * len(problem.states)
        elif name == "initial_shift":
            shifts = value if isinstance(value, list) else [value] * problem.dimension
            values[name] = _shifts(problem, shifts, source, key)
        else:
            values[name] = _number(value, name, source, key)
    return Disturbances(
        speed_factor=tuple(factors), initial_shift=values.pop("initial_shift", (0.0,) * problem.dimension), **values
    )


def check_disturbances(problem: Problem, disturbances: Disturbances, source: str = "Disturbances") -> Disturbances:
    """A :class:`Disturbances` given as such, checked against ``problem`` by the rules of :func:`parse_disturbances`.

    Parameters
    ----------
    problem
        The problem the disturbances act on (its states and axes).
    disturbances
        The disturbances to check.
    source
        Where they came from, for the messages.

    Returns
    -------
    Disturbances
        The same settings, every number a float.

    Raises
    ------
    TypeError
        If ``disturbances`` is not a :class:`Disturbances`.
    SpecError
        For a ``speed_factor`` that is not one number per state, an ``initial_shift`` that is not one number per
        axis, or a number outside what :data:`KEYS` allows (the message of :func:`parse_disturbances`, at the
        state's key ``speed_factor.<state>``).
    """
    if not isinstance(disturbances, Disturbances):
        raise TypeError(f"disturbances must be a Disturbances (got {type(disturbances).__name__})")
    names = problem.state_names
    factors = disturbances.speed_factor
    if not isinstance(factors, (tuple, list)) or len(factors) != len(names):
        got = f"{len(factors)}" if isinstance(factors, (tuple, list)) else quote(factors)
        raise SpecError(
            f"give one speed factor per state ({len(names)}: {', '.join(names)}), got {got}",
            source=source,
            path="speed_factor",
        )
    shifts = disturbances.initial_shift
    if not isinstance(shifts, (tuple, list)):
        raise SpecError(
            f"give one shift per axis ({problem.dimension}), got {quote(shifts)}", source=source, path="initial_shift"
        )
    scalars = {
        f.name: _number(getattr(disturbances, f.name), f.name, source, f.name)
        for f in fields(Disturbances)
        if f.name in RANGES and f.name != "speed_factor"
    }
    return Disturbances(
        speed_factor=tuple(
            _number(f, "speed_factor", source, f"speed_factor.{state}") for f, state in zip(factors, names)
        ),
        initial_shift=_shifts(problem, shifts, source, "initial_shift"),
        **scalars,
    )


def _shifts(problem: Problem, shifts: list[Any] | tuple[Any, ...], source: str, key: str) -> tuple[float, ...]:
    """The initial shifts, one per axis, each within ± the axis's length."""
    if len(shifts) != problem.dimension:
        raise SpecError(f"give one shift per axis ({problem.dimension}), or one number", source=source, path=key)
    lengths = [high - low for low, high in problem.domain]
    return tuple(_in_range(s, -length, length, True, True, source, key) for s, length in zip(shifts, lengths))


def _split(text: str, source: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise SpecError(f"{quote(text)} is not KEY=VALUE (keys: {', '.join(KEYS)})", source=source)
    try:
        return key.strip(), read_yaml(value, source)[0]
    except SpecError as error:
        raise SpecError(
            f"cannot read the value {quote(value)}: {error.reason}", source=source, path=key.strip()
        ) from None


def _state(problem: Problem, name: Any, source: str, key: str) -> int:
    if name not in problem.state_names:
        raise SpecError(
            f"unknown state {quote(name)} (states: {', '.join(problem.state_names)})", source=source, path=key
        )
    return problem.state_names.index(name)


def _number(value: Any, name: str, source: str, key: str) -> float:
    """``value`` as a float if it is in the range :data:`RANGES` gives ``name``, else a SpecError at ``key``."""
    return _in_range(value, *RANGES[name], source, key)


def _in_range(value: Any, low: float, high: float, low_closed: bool, high_closed: bool, source: str, key: str) -> float:
    """``value`` as a float if it is a real number in the range, else a SpecError at ``key``."""
    allowed = f"{'[' if low_closed else '('}{low:g}, {high:g}{']' if high_closed else ')'}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SpecError(f"must be a number in {allowed}, got {quote(value)}", source=source, path=key)
    number = float(value)
    inside = (low <= number if low_closed else low < number) and (number <= high if high_closed else number < high)
    if not (math.isfinite(number) and inside):
        raise SpecError(f"{number:g} is outside {allowed}", source=source, path=key)
    return number
