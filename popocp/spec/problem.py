"""Problem specs: validated, frozen descriptions of a population control problem.

A spec (YAML, see ``problems/``) names the discrete states with their
velocities, initial densities (eq. (8)) and terminal weights (eq. (9)); the
controls with their bounds; the transitions of eq. (2); the domain, horizon T,
number of control intervals K and ε of eq. (15); and numerical settings. The
structure is checked against ``schema.json`` (jsonschema), the meaning by
:func:`build_problem`; both report ``file:line: key.path: what is wrong``.

Beyond the paper (see :mod:`popocp.model`), a spec may give

- ``states[i].diffusion``: a coefficient ``D(p) ≥ 0`` in length²/h (default: none);
- ``domain.boundary``: a type of :data:`popocp.model.BOUNDARIES` for every axis, or a
  mapping ``{x: ..., y: ...}`` (a missing axis: ``outflow``);
- ``transitions[i].where``: a factor ``≥ 0`` of the rate (a 0/1 condition such as
  ``"1.25 < x < 2.25"``), the transition's :class:`~popocp.model.Profile`;
- ``controls[i].zones``: ``{zone: indicator}``, for robots that sense which zone they
  are in. Each zone is a control of its own, ``<name>@<zone>``, with the bounds and
  guess of ``<name>``, in the order written; a transition at rate ``<name>`` becomes
  one transition per zone, its profile the zone's indicator times its ``where``. A
  transition at rate ``<name>@<zone>`` jumps in that zone only. The indicators must be
  ``≥ 0`` and sum to 1 on a fine sample of the domain (:data:`ZONE_SAMPLES`): 0/1
  indicators of a partition, or the weights of a fuzzy one.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import operator
import os
import re
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np

from popocp.discretize.grid import Grid, PlaneGrid
from popocp.discretize.schemes import SCHEMES
from popocp.errors import SpecError, quote, whole_number
from popocp.io import CSV_TIME_COLUMNS, read_controls_csv
from popocp.model import BOUNDARIES, Field, PopulationModel, Profile, Transition
from popocp.optimize.objective import (
    ControlCostL1,
    ControlCostL2,
    Objective,
    RunningTarget,
    RunningWeight,
    TerminalTarget,
    TerminalWeight,
)
from popocp.optimize.registry import NLP_SOLVERS, TRANSCRIPTIONS
from popocp.spec import limits
from popocp.spec.expressions import CONSTANT_NAMES, Expression, ExpressionError, parse_expression
from popocp.spec.loading import Path_, apply_overrides
from popocp.spec.validation import Fail, failure, package_schema, read_input, validate

if TYPE_CHECKING:
    from popocp.discretize.mol import Discretization

_Target = TypeVar("_Target", TerminalTarget, RunningTarget)

DEFAULTS: dict[str, Any] = {
    "intervals": 100,
    "epsilon": 0.0,
    "discretization": {"cells": 100, "scheme": "upwind5"},
    "transcription": {"method": "reduced", "steps_per_interval": "auto", "presolve": "ncg", "presolve_max_iter": 100},
    "multistart": {"random": 0, "shifts": [], "seed": 0},
    "solver": {"name": "ipopt", "ipopt": {}, "options": {}, "ncg": {}},
}


#: The value of ``horizon`` that asks for the stationary (infinite-horizon) design (:mod:`popocp.optimize.stationary`).
STATIONARY = "stationary"

#: ``horizon`` and ΔT of a stationary problem: one interval of unit length, so that the control cost of the
#: constant controls is ``ε Σ_c u_c²`` (a rate per unit time).
STATIONARY_INTERVAL = 1.0

#: Default ``discretization.fine_factor`` (refinement per axis for J_fine) by dimension.
FINE_FACTOR = {1: 16, 2: 4}

#: Names of the coordinates, by axis.
AXES = ("x", "y")

#: Sample points per axis, by dimension, on which the ``zones`` of a control must be ``≥ 0`` and sum to 1
#: (the domain's ends included): 4097 on an interval, 513² in the plane (a few ms per zone).
ZONE_SAMPLES = {1: 4097, 2: 513}

#: How far from 1 the sum of a control's zones may be.
ZONE_TOLERANCE = 1e-9

#: The numpy dtype kinds of controls: signed and unsigned integers and floats (:meth:`Problem.checked_controls`).
REAL_KINDS = "iuf"

FILE_OPTIONS = re.compile(r"file|lib$")
"""``solver.ipopt`` and ``solver.options`` names refused: every name that contains ``file`` or ends in ``lib``.

These are the Ipopt options that name or control files (``output_file``,
``option_file_name``, ``file_print_level``, ``file_append``,
``ma77_file_size``) or libraries loaded at run time (``hsllib``,
``pardisolib``): through them a spec could write, read or load any file.
"""


class SpecWarning(UserWarning):
    """A spec is valid but probably not what was meant."""


@dataclass(frozen=True)
class State:
    """A discrete state q with velocity ``v(x)`` (one expression per axis), initial density, terminal weight
    and diffusion coefficient ``D(x) ≥ 0`` (None: it does not diffuse)."""

    name: str
    velocity: tuple[Expression, ...]
    initial: Expression
    weight: Expression
    diffusion: Expression | None = None


@dataclass(frozen=True)
class Control:
    """A control (a transition rate) with box bounds and a default initial guess.

    The control of zone ``zone`` of the spec's control ``base`` is named ``base@zone``, and ``indicator``
    is the zone's indicator; ``base``, ``zone`` and ``indicator`` are None for a control without zones.
    """

    name: str
    lower: float
    upper: float
    guess: float
    base: str | None = None
    zone: str | None = None
    indicator: Expression | None = field(default=None, compare=False)


@dataclass(frozen=True)
class DiscretizationSettings:
    """How the PDE is put on a grid (the spec's ``discretization`` section).

    Attributes
    ----------
    shape
        Cells per axis.
    scheme
        Name of the upwind-biased scheme (:data:`popocp.discretize.schemes.SCHEMES`).
    fine_factor
        Refinement per axis of the grid on which ``J_fine`` re-simulates a control.
    """

    shape: tuple[int, ...]
    scheme: str
    fine_factor: int

    @property
    def cells(self) -> int:
        """Number of cells of the grid (all axes)."""
        return math.prod(self.shape)

    @property
    def label(self) -> str:
        """Cells per axis as text: ``"128"`` or ``"64×64"``."""
        return grid_label(self.shape)

    @property
    def fine_shape(self) -> tuple[int, ...]:
        """Cells per axis of the ``J_fine`` grid."""
        return tuple(n * self.fine_factor for n in self.shape)


@dataclass(frozen=True)
class TranscriptionSettings:
    """How the direct method turns the problem into an NLP (the spec's ``transcription`` section).

    Attributes
    ----------
    method
        A name in :data:`popocp.optimize.registry.TRANSCRIPTIONS`.
    steps_per_interval
        RK4 steps per control interval; None: from the Courant estimate.
    presolve
        ``ncg``, ``ncg-warm`` or ``none``: whether each start is first improved by the indirect method.
    presolve_max_iter
        Iteration limit of the ``ncg`` presolve (default 100), below ``solver.ncg.max_iter``. The presolve only
        finds a basin for the NLP solver, which converges fast from there: near a singular arc the NCG can creep
        on for hundreds of iterations (671 on the paper's problem with ε = 1e-2, 20 s) for no change of the
        optimum. ``ncg-warm`` runs the NCG to its own stopping rules, since Ipopt then only polishes its optimum.
    """

    method: str
    steps_per_interval: int | None
    presolve: str
    presolve_max_iter: int


@dataclass(frozen=True)
class SolverSettings:
    """The NLP solver of the direct method and the NCG of the indirect one (the spec's ``solver`` section).

    Attributes
    ----------
    name
        A name in :data:`popocp.optimize.registry.NLP_SOLVERS` (``ipopt`` by default).
    options
        Passed to the NLP solver as they are (``solver.options``, or the shorthand ``solver.ipopt``).
    ncg
        Keyword arguments of :class:`popocp.optimize.indirect.NCGOptions`.
    """

    name: str
    options: Mapping[str, Any]
    ncg: Mapping[str, Any]


@dataclass(frozen=True)
class MultistartSettings:
    """Which starts :func:`popocp.solve` runs (the spec's ``multistart`` section).

    Attributes
    ----------
    random
        Number of uniform random guesses after the spec's guess.
    shifts
        The first optimum shifted by these numbers of intervals, as further starts (each of magnitude below K).
    seed
        Seed of the random guesses.
    """

    random: int
    shifts: tuple[int, ...]
    seed: int


@dataclass(frozen=True)
class Problem:
    """A validated problem: the model, the objective, the discretisation, the method and the solver settings.

    Build it with :func:`popocp.load` or :func:`build_problem`. ``boundaries`` holds the boundary type
    of every axis; ``controls`` and ``transitions`` are those of the model, a control's zones expanded.
    ``closed_loop`` holds the spec's ``closed_loop`` section as written (the defaults of :func:`popocp.closed_loop`).
    ``stationary`` is True for ``horizon: stationary`` (:mod:`popocp.optimize.stationary`): then ``horizon`` is
    :data:`STATIONARY_INTERVAL` and ``intervals`` 1, so that the controls are one constant row.
    """

    name: str
    description: str
    domain: tuple[tuple[float, float], ...]
    boundaries: tuple[str, ...]
    horizon: float
    intervals: int
    states: tuple[State, ...]
    controls: tuple[Control, ...]
    transitions: tuple[Transition, ...]
    objective: Objective
    discretization: DiscretizationSettings
    transcription: TranscriptionSettings
    solver: SolverSettings
    multistart: MultistartSettings
    closed_loop: Mapping[str, Any]
    initial_guess: np.ndarray | None = field(compare=False)
    source: str = "<spec>"
    data: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)
    lines: Mapping[Path_, int] = field(default_factory=dict, compare=False, repr=False)
    stationary: bool = False

    @property
    def dimension(self) -> int:
        """Dimension of the operating space: 1 (an interval) or 2 (a rectangle)."""
        return len(self.domain)

    @property
    def lower(self) -> float:
        """Lower end of the x-range."""
        return self.domain[0][0]

    @property
    def upper(self) -> float:
        """Upper end of the x-range."""
        return self.domain[0][1]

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
        """Names of the controls (``base@zone`` for a control's zone)."""
        return tuple(c.name for c in self.controls)

    @property
    def sha256(self) -> str:
        """Hash of the effective spec (after settings), for provenance."""
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()

    @cached_property
    def model(self) -> PopulationModel:
        """The grid-independent model of eqs. (1)-(2).

        Its ``diffusions`` are empty when no state diffuses and its ``boundaries`` when every axis is
        ``outflow``, so that the model of a spec without them is the paper's.
        """
        diffuses = any(s.diffusion is not None for s in self.states)
        return PopulationModel(
            state_names=self.state_names,
            control_names=self.control_names,
            control_lower=np.array([c.lower for c in self.controls]),
            control_upper=np.array([c.upper for c in self.controls]),
            velocities=tuple(tuple(self.field(v) for v in s.velocity) for s in self.states),
            initial_densities=tuple(self.field(s.initial) for s in self.states),
            transitions=self.transitions,
            diffusions=tuple(self.field(s.diffusion) if s.diffusion is not None else None for s in self.states)
            if diffuses
            else (),
            boundaries=self.boundaries if set(self.boundaries) != {BOUNDARIES[0]} else (),
        )

    def field(self, expression: Expression) -> Field:
        """An expression of the spec as a vectorised function of the coordinates (``f(x)`` or ``f(x, y)``)."""
        return _field(expression, self.dimension)

    def grid(self, cells: int | tuple[int, ...] | None = None) -> Grid | PlaneGrid:
        """The spec's grid, or one with ``cells`` cells per axis (an int: the same on every axis).

        Raises
        ------
        ValueError
            For a count that is not a whole number of at least 1, for another number of counts than axes, or
            for more than :data:`~popocp.spec.limits.MAX_CELLS` cells (the spec's own grids are checked when it
            is built).
        """
        shape = self.discretization.shape if cells is None else _shape(cells, self.dimension)
        if len(shape) != self.dimension or not all(whole_number(n) and n >= 1 for n in shape):
            raise ValueError(f"cells must be {self.dimension} whole number(s) of at least 1 (got {cells!r})")
        if math.prod(shape) > limits.MAX_CELLS:
            raise ValueError(f"{grid_label(shape)} cells, above {limits.MAX_CELLS:,} (the limit)")
        axes = [Grid(low, high, n) for (low, high), n in zip(self.domain, shape)]
        return axes[0] if self.dimension == 1 else PlaneGrid(*axes)

    def discretize(self, cells: int | tuple[int, ...] | None = None, scheme: str | None = None) -> Discretization:
        """The model on a grid (the spec's, unless ``cells``/``scheme`` are given).

        Raises
        ------
        SpecError
            If a cell average of an initial density or a diffusion coefficient, a functional weight or a
            face velocity is not finite or exceeds :data:`~popocp.spec.limits.MAX_MAGNITUDE`
            (the expressions are checked on samples only; a grid can meet what
            the samples missed), naming the state's key.
        """
        from popocp.discretize.mol import Discretization

        disc = Discretization(self.model, self.grid(cells), self.discretization.scheme if scheme is None else scheme)
        size = disc.grid.size
        label = f"{grid_label(disc.grid.shape)}-cell grid"
        for i, state in enumerate(self.states):
            faces = [side.ravel() for pair in disc.face_velocities(self.model.velocities[i]) for side in pair]
            checks = [
                ("initial", disc.initial_state[i * size : (i + 1) * size], "cell averages"),
                ("weight", disc.grid.functional_weights(self.field(state.weight)), "functional weights"),
                ("velocity", np.concatenate(faces), "face velocities"),
            ]
            if state.diffusion is not None:
                checks.append(("diffusion", disc.grid.cell_averages(self.field(state.diffusion)), "cell averages"))
            for key, values, what in checks:

                def error(message: str, path: Path_ = ("states", i, key), what: str = what) -> SpecError:
                    return self.error(path, f"{what} {message} on the {label}")

                _check_magnitude(values, error)
            if state.diffusion is not None and np.min(checks[-1][1]) < 0:
                raise self.error(
                    ("states", i, "diffusion"),
                    f"cell averages must be >= 0 on the {label} (got "
                    f"{np.min(checks[-1][1]):.6g}; the samples missed it)",
                )
        self._check_zones_on(disc.grid, label)
        self._check_objective_on(disc, label)
        if disc.profiles is not None:
            for profile, values in zip(self.model.profiles, disc.profiles):
                if profile is None:
                    continue

                def profile_error(message: str, p: Profile = profile) -> SpecError:
                    return self.error(
                        self.profile_path(p), f"rate profile {quote(p.label)}: cell averages {message} on the {label}"
                    )

                _check_magnitude(values, profile_error)
                if np.min(values) < 0:
                    raise self.error(
                        self.profile_path(profile),
                        f"rate profile {quote(profile.label)}: cell "
                        f"averages must be >= 0 on the {label} (got {np.min(values):.6g}; the samples "
                        f"missed it)",
                    )
        return disc

    def _check_zones_on(self, grid: Grid | PlaneGrid, label: str) -> None:
        """Raise unless every control's zones, averaged over each cell of ``grid``, sum to 1 (to 1e-9).

        The spec's check samples points only; a zone narrower than their spacing shows here.
        """
        totals: dict[str, np.ndarray] = {}
        for control in self.controls:
            if control.indicator is not None:
                averages = grid.cell_averages(self.field(control.indicator))
                base = cast("str", control.base)  # set for every zone's control
                totals[base] = totals.get(base, 0.0) + averages
        names = [item["name"] for item in self.data["controls"]]
        for base, total in totals.items():
            worst = int(np.argmax(np.abs(total - 1.0)))
            if abs(total[worst] - 1.0) > ZONE_TOLERANCE:
                raise self.error(
                    ("controls", names.index(base), "zones"),
                    (
                        f"the zones' cell averages sum to {total[worst]:.6g} in cell {worst} of the {label}, not 1: "
                        f"they must cover the domain without overlap (a zone narrower than a cell's quadrature?)"
                    ),
                )

    def profile_path(self, profile: Profile) -> Path_:
        """The spec key a rate profile comes from: the first transition whose ``where`` or control's zones it holds."""
        for j, item in enumerate(self.data["transitions"]):
            if "where" in item and " ".join(str(item["where"]).split()) in profile.label:
                return ("transitions", j, "where")
        return next(
            (("controls", i, "zones") for i, item in enumerate(self.data["controls"]) if "zones" in item),
            ("transitions",),
        )

    def default_guess(self) -> np.ndarray:
        """``(K, C)`` initial guess: the controls CSV if given, else each control's ``guess``."""
        if self.initial_guess is not None:
            return self.initial_guess.copy()
        return np.tile([c.guess for c in self.controls], (self.intervals, 1))

    def checked_controls(self, controls: Any, what: str = "controls") -> np.ndarray:
        """``controls`` as a ``(K, C)`` float array, if they are finite and inside the bounds of every control.

        Raises
        ------
        SpecError
            Naming ``what`` (e.g. ``guess``), for values that are not real numbers (complex, text, booleans,
            objects: casting would drop an imaginary part or read ``"0.5"`` as 0.5), another shape, a value that is
            not finite, or one outside its control's ``[min, max]`` (rates are never negative; a schedule beyond the
            bounds is not this problem's).
        """
        try:
            values = np.asarray(controls)
        except (TypeError, ValueError):  # ragged nested lists
            raise SpecError(f"must be numbers, got {type(controls).__name__}", source=what) from None
        if values.dtype.kind not in REAL_KINDS:
            raise SpecError(f"must be real numbers (integers or floats), got {_dtype_label(values.dtype)}", source=what)
        array = values.astype(float)
        expected = (self.intervals, len(self.controls))
        if array.shape != expected:
            raise SpecError(f"have shape {array.shape}, the problem needs {expected}", source=what)
        if not np.all(np.isfinite(array)):
            raise SpecError("must be finite", source=what)
        lower, upper = self.model.control_lower, self.model.control_upper
        outside = (array < lower) | (array > upper)
        if np.any(outside):
            k, c = (int(i) for i in np.argwhere(outside)[0])
            raise SpecError(
                f"{self.control_names[c]} = {array[k, c]:g} on interval {k} is outside its bounds "
                f"[{lower[c]:g}, {upper[c]:g}]",
                source=what,
            )
        return array

    def with_settings(self, settings: Mapping[str, Any] | Iterable[str]) -> Problem:
        """A copy with ``key.path`` settings applied and validated, e.g. ``{"discretization.cells": 200}``."""
        return build_problem(apply_overrides(dict(self.data), settings), self.source, self.lines)

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled as its spec: unpickling validates ``data`` again (:func:`build_problem`), in a few milliseconds.

        The expressions of a problem are compiled into functions, which do not pickle; its spec does. The
        initial guess goes as the array read, not as its ``controls_csv`` file, which unpickling does not read
        again (it may have changed or gone since).
        """
        return _unpickle_problem, (dict(self.data), self.source, dict(self.lines), self.initial_guess)

    def _check_objective_on(self, disc: Discretization, label: str) -> None:
        """The objective's arrays on a grid: finite and within :data:`~popocp.spec.limits.MAX_MAGNITUDE`, and a
        target's cell averages >= 0, as the samples of its expressions were (a grid can meet what they missed).

        The states' own weights are checked before this; a weight term that fails here fails by the objective
        section's ``weight``.
        """
        from popocp.optimize.objective import DiscreteTarget

        discrete = self.objective.on(disc, self.interval)
        for when, terms in (("terminal", discrete.terminal), ("running", discrete.running)):
            for term in terms:
                is_target = isinstance(term, DiscreteTarget)
                path: Path_ = ("objective", when, "target", "density") if is_target else ("objective", when, "weight")
                values = term.target if is_target else term.omega  # type: ignore[union-attr]
                what = "the target's cell averages" if is_target else "the functional weights"

                def error(message: str, path: Path_ = path, what: str = what) -> SpecError:
                    return self.error(path, f"{what} {message} on the {label}")

                _check_magnitude(values, error)
                if is_target and np.min(values) < 0:
                    raise self.error(
                        path,
                        f"a target density must be >= 0: its cell averages reach {np.min(values):.6g} on the "
                        f"{label} (the samples missed it)",
                    )
                if is_target and not np.max(values) > 0:  # what the distances at T are relative to
                    raise self.error(
                        path,
                        f"a target density must have a positive integral: its cell averages are 0 on the {label} "
                        "(narrower than a cell?)",
                    )

    def error(self, path: Iterable[str | int], message: str) -> SpecError:
        """A :class:`SpecError` about the spec key ``path``, at its line in the spec file (if known)."""
        return failure(self.source, self.lines)(path, message)


def checked_problem(value: object, caller: str) -> Problem:
    """``value`` if it is a :class:`Problem`, else a one-line TypeError: what ``caller`` takes and got.

    Parameters
    ----------
    value
        What was passed for the problem.
    caller
        The function as the message names it, e.g. ``"solve()"``.

    Raises
    ------
    TypeError
        For anything else, e.g. a path (give ``popocp.load(path)``) or a Result (give its ``problem``).
    """
    if isinstance(value, Problem):
        return value
    hint = "; give its .problem" if isinstance(getattr(value, "problem", None), Problem) else ""
    raise TypeError(f"{caller} takes a Problem (popocp.load(path)), not {type(value).__name__}{hint}")


def _dtype_label(dtype: np.dtype[Any]) -> str:
    """What the values of an array of ``dtype`` are, for a message: ``complex128``, ``text``, ``objects``."""
    return {"U": "text", "S": "bytes", "O": "objects", "b": "booleans"}.get(dtype.kind, dtype.name)


def _unpickle_problem(
    data: Mapping[str, Any], source: str, lines: Mapping[Path_, int], initial_guess: np.ndarray | None
) -> Problem:
    """:meth:`Problem.__reduce__`'s inverse: the problem of ``data`` without reading its ``controls_csv``."""
    unread = {key: value for key, value in data.items() if key != "initial_guess"}
    return replace(build_problem(unread, source, lines), data=data, initial_guess=initial_guess)


def _check_magnitude(values: np.ndarray, error: Callable[[str], SpecError]) -> None:
    """Raise ``error(message)`` unless every value is finite and at most MAX_MAGNITUDE in size."""
    values = np.asarray(values)
    if not np.all(np.isfinite(values)):
        raise error("are not finite")
    largest = float(np.max(np.abs(values), initial=0.0))
    if largest > limits.MAX_MAGNITUDE:
        raise error(f"reach {largest:.3g}, above {limits.MAX_MAGNITUDE:g} (the limit)")


def _field(expression: Expression, dimension: int) -> Field:
    names = AXES[:dimension]
    return lambda *coordinates: expression(**dict(zip(names, coordinates)))


def _profile(factors: list[Expression], dimension: int) -> Profile | None:
    """The product of ``factors`` as a profile labelled ``(a) * (b)`` (their texts); None for none (a uniform rate)."""
    if not factors:
        return None
    fields = [_field(factor, dimension) for factor in factors]
    label = " * ".join(f"({' '.join(factor.text.split())})" for factor in factors)
    return Profile(label, lambda *coordinates: functools.reduce(operator.mul, (f(*coordinates) for f in fields)))


def _point(variables: tuple[str, ...], samples: Sequence[np.ndarray], index: int) -> str:
    """The coordinates of sample ``index`` (a flat index) as text: ``x = 0.3`` or ``x = 0.3, y = 1``."""
    return ", ".join(f"{name} = {float(axis.flat[index]):.6g}" for name, axis in zip(variables, samples))


def grid_label(shape: tuple[int, ...]) -> str:
    """Cells per axis as text: ``"128"`` or ``"64×64"``."""
    return "×".join(map(str, shape))


def _shape(cells: Any, dimension: int) -> tuple[Any, ...]:
    """``cells`` per axis: an integer for every axis, or one per axis (checked by :meth:`Problem.grid`)."""
    if whole_number(cells):
        return (int(cells),) * dimension
    if isinstance(cells, Iterable) and not isinstance(cells, (str, bytes)):
        return tuple(int(n) if whole_number(n) else n for n in cells)
    return (cells,)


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
    data, lines, source = read_input(path, settings, "spec")
    return build_problem(data, source, lines)


def build_problem(data: Any, source: str = "<spec>", lines: Mapping[Path_, int] | None = None) -> Problem:
    """Validate plain data (as parsed from YAML) and build a :class:`Problem`.

    Parameters
    ----------
    data
        The spec as plain dicts, lists, strings and numbers.
    source
        Where the data came from, named in error messages.
    lines
        Key path → line number in ``source``, for error messages.

    Returns
    -------
    Problem

    Raises
    ------
    SpecError
        For the first problem found, with its key path and line.
    """
    fail = failure(source, lines)
    validate(data, package_schema("popocp.spec"), fail, "a spec")
    merged = _with_defaults(data)
    stationary = merged["horizon"] == STATIONARY
    if stationary:
        if int(merged["intervals"]) != 1 and "intervals" in data:
            raise fail(
                ("intervals",),
                f"horizon: {STATIONARY} has constant controls: intervals must be 1 "
                f"(or omitted), got {merged['intervals']}",
            )
        merged["intervals"] = 1
    _check_counts(merged, fail)

    parameters = merged.get("parameters", {})
    for name in parameters:
        if name in AXES or name in CONSTANT_NAMES:
            kind = "a coordinate of the domain" if name in AXES else "a constant of the expressions"
            raise fail(("parameters", name), f"{name!r} is {kind}; choose another name for the parameter")
    domain = []
    for axis in AXES:
        if axis not in merged["domain"]:
            continue
        lower, upper = (float(v) for v in merged["domain"][axis])
        if not upper > lower:
            raise fail(("domain", axis), f"upper end {upper} must exceed lower end {lower}")
        if max(abs(lower), abs(upper)) > limits.MAX_COORDINATE:
            raise fail(
                ("domain", axis),
                f"ends must lie within ±{limits.MAX_COORDINATE:g} (the limit), got [{lower:g}, {upper:g}]",
            )
        if upper - lower < limits.MIN_RELATIVE_LENGTH * max(abs(lower), abs(upper)):
            raise fail(
                ("domain", axis),
                f"length {upper - lower:g} is below {limits.MIN_RELATIVE_LENGTH:g} of its ends "
                f"(the limit: cells this small cannot be told apart)",
            )
        domain.append((lower, upper))
    dimension = len(domain)
    boundaries = _boundaries(merged["domain"].get("boundary", BOUNDARIES[0]), dimension, fail)
    if stationary and BOUNDARIES[0] in boundaries:
        raise fail(
            ("domain", "boundary"),
            f"horizon: {STATIONARY} needs reflecting or periodic boundaries on every "
            f"axis: with {BOUNDARIES[0]} the robots leave and no stationary density "
            f"exists (got {', '.join(boundaries)})",
        )
    variables = AXES[:dimension]
    samples = np.meshgrid(
        *[np.linspace(low, high, 257 if dimension == 1 else 65) for low, high in domain], indexing="ij"
    )

    def expression(path: Path_, text: Any, nonnegative: str = "") -> Expression:
        """``text`` parsed and checked on the samples (finite, not too large; ``>= 0`` if ``nonnegative`` names it)."""
        try:
            parsed = parse_expression(text, variables=variables, parameters=parameters)
            values = parsed(**dict(zip(variables, samples)))
        except ExpressionError as error:
            raise fail(path, f"bad expression {quote(text)}: {error}") from None
        _check_magnitude(
            values, lambda message: fail(path, f"expression {quote(text)}: its values {message} on the domain")
        )
        negative = np.flatnonzero(values < 0)
        if nonnegative and negative.size:
            raise fail(
                path,
                f"{nonnegative} must be >= 0 (got {values.flat[negative[0]]:.6g} "
                f"at {_point(variables, samples, negative[0])})",
            )
        return parsed

    def velocity(path: Path_, value: Any) -> tuple[Expression, ...]:
        components = value if isinstance(value, list) else [value]
        if len(components) != dimension:
            wanted = "one expression" if dimension == 1 else f"a list of {dimension} expressions [vx, vy]"
            raise fail(path, f"the domain has {dimension} dimension(s), so the velocity must be {wanted}")
        return tuple(expression((*path, i) if isinstance(value, list) else path, c) for i, c in enumerate(components))

    states = []
    for i, item in enumerate(merged["states"]):
        states.append(
            State(
                name=item["name"],
                velocity=velocity(("states", i, "velocity"), item["velocity"]),
                initial=expression(("states", i, "initial"), item.get("initial", 0), "an initial density"),
                weight=expression(("states", i, "weight"), item.get("weight", 0)),
                diffusion=_noise(
                    expression(("states", i, "diffusion"), item["diffusion"], "diffusion")
                    if "diffusion" in item
                    else None
                ),
            )
        )
    state_index = _unique_names([s.name for s in states], "states", fail)

    names = [item["name"] for item in merged["controls"]]
    _unique_names(names, "controls", fail)
    for i, name in enumerate(names):
        if name in CSV_TIME_COLUMNS:
            raise fail(
                ("controls", i, "name"), f"{name!r} is the name of a time column of controls.csv; choose another"
            )
    clash = set(state_index) & set(names)
    if clash:
        raise fail(("controls",), f"names used for both a state and a control: {', '.join(sorted(clash))}")
    zone_samples = functools.cache(
        lambda: np.meshgrid(*[np.linspace(low, high, ZONE_SAMPLES[dimension]) for low, high in domain], indexing="ij")
    )
    controls: list[Control] = []
    zones: dict[str, range] = {}  # a control with zones → the indices of its zones' controls
    indicators: dict[int, Expression] = {}  # the index of a zone's control → the zone's indicator
    for i, item in enumerate(merged["controls"]):
        low, high, guess = _bounds(item, ("controls", i), fail)
        if "zones" not in item:
            controls.append(Control(item["name"], low, high, guess))
            continue
        path = ("controls", i, "zones")
        parsed = {zone: expression((*path, zone), text) for zone, text in item["zones"].items()}
        _check_zones(path, parsed, variables, zone_samples(), fail)
        zones[item["name"]] = range(len(controls), len(controls) + len(parsed))
        indicators.update(zip(zones[item["name"]], parsed.values()))
        controls.extend(
            Control(f"{item['name']}@{zone}", low, high, guess, item["name"], zone, indicator)
            for zone, indicator in parsed.items()
        )
    control_index = {c.name: k for k, c in enumerate(controls)}

    transitions = []
    for i, item in enumerate(merged["transitions"]):
        for key in ("from", "to"):
            if item[key] not in state_index:
                raise fail(
                    ("transitions", i, key), f"unknown state {quote(item[key])} (states: {', '.join(state_index)})"
                )
        if item["from"] == item["to"]:
            raise fail(("transitions", i, "to"), "a transition must change the state")
        origin, target = state_index[item["from"]], state_index[item["to"]]
        where = [expression(("transitions", i, "where"), item["where"], "where")] if "where" in item else []
        rate = item["rate"]
        if isinstance(rate, str):
            if rate not in control_index and rate not in zones:
                raise fail(("transitions", i, "rate"), f"unknown control {quote(rate)} (controls: {', '.join(names)})")
            for k in zones[rate] if rate in zones else [control_index[rate]]:
                factors = [indicators[k], *where] if k in indicators else where
                transitions.append(Transition(origin, target, k, profile=_profile(factors, dimension)))
        else:
            if rate < 0:
                raise fail(("transitions", i, "rate"), f"a constant rate must be >= 0 (got {rate})")
            transitions.append(Transition(origin, target, None, float(rate), _profile(where, dimension)))
    groups = len(dict.fromkeys(t.profile for t in transitions))
    switching_values = len(controls) * groups * len(states) ** 2
    if groups > limits.MAX_PROFILES or switching_values > limits.MAX_SWITCHING_VALUES:
        raise fail(
            ("transitions",),
            f"{groups:,} distinct rate profiles (zones × where) for {len(controls)} controls "
            f"and {len(states)} states: controls × profiles × states² = {switching_values:,} "
            f"(the limits: {limits.MAX_PROFILES} profiles, {limits.MAX_SWITCHING_VALUES:.0e})",
        )

    disc = merged["discretization"]
    if disc["scheme"] not in SCHEMES:
        raise fail(
            ("discretization", "scheme"), f"unknown scheme {quote(disc['scheme'])} (allowed: {', '.join(SCHEMES)})"
        )
    transcription = merged["transcription"]
    if transcription["method"] not in TRANSCRIPTIONS:
        raise fail(
            ("transcription", "method"),
            f"unknown transcription {quote(transcription['method'])} (allowed: {', '.join(TRANSCRIPTIONS)})",
        )
    steps = transcription["steps_per_interval"]
    steps = steps if steps == "auto" else int(steps)

    cells = [int(n) for n in disc["cells"]] if isinstance(disc["cells"], list) else int(disc["cells"])
    if isinstance(cells, list) and len(cells) != dimension:
        raise fail(("discretization", "cells"), f"give one cell count per axis ({dimension}), or a single integer")
    fine_factor = int(disc.get("fine_factor", FINE_FACTOR[dimension]))
    horizon = STATIONARY_INTERVAL if stationary else float(merged["horizon"])
    intervals = int(merged["intervals"])
    shape = _shape(cells, dimension)
    _check_grid(shape, len(states), intervals, ("discretization", "cells"), "", fail)
    _check_grid(
        tuple(n * fine_factor for n in shape),
        len(states),
        intervals,
        ("discretization", "fine_factor"),
        "the fine grid (cells × fine_factor per axis): ",
        fail,
    )
    if steps != "auto" and intervals * steps > limits.MAX_RK4_STEPS:
        raise fail(
            ("transcription", "steps_per_interval"),
            f"intervals × steps_per_interval = {intervals * steps:,} RK4 steps per sweep, "
            f"above {limits.MAX_RK4_STEPS:,} (the limit)",
        )
    random_starts, shifts = int(merged["multistart"]["random"]), merged["multistart"]["shifts"]
    if 1 + random_starts + len(shifts) > limits.MAX_STARTS:
        raise fail(
            ("multistart", "random" if random_starts > len(shifts) else "shifts"),
            f"1 + random + shifts = {1 + random_starts + len(shifts):,} starts, above {limits.MAX_STARTS} (the limit)",
        )
    for i, shift in enumerate(shifts):
        if not -intervals < shift < intervals:
            raise fail(
                ("multistart", "shifts", i),
                f"a shift moves the optimum by whole intervals: from {1 - intervals} to {intervals - 1} "
                f"(got {shift:g})",
            )
    for section in ("ipopt", "options"):
        for key in merged["solver"].get(section, {}):
            if FILE_OPTIONS.search(key):
                raise fail(
                    ("solver", section, key),
                    "solver options that name or control files or libraries are "
                    "refused (any name that contains 'file' or ends in 'lib')",
                )

    for a, (low, high) in enumerate(domain if not stationary else ()):  # no control interval to cross
        speed = max(float(np.max(np.abs(s.velocity[a](**dict(zip(variables, samples)))))) for s in states)
        if speed * horizon / intervals >= high - low:
            raise fail(
                ("domain", AXES[a]),
                f"domain of length {high - low:g} is crossed within one control interval "
                f"(max speed {speed:g} × ΔT {horizon / intervals:g}); enlarge it",
            )

    initial_guess = None
    if "controls_csv" in merged.get("initial_guess", {}):
        csv = _guess_path(merged["initial_guess"]["controls_csv"], source, fail)
        bounds = np.array([c.lower for c in controls]), np.array([c.upper for c in controls])
        initial_guess = read_controls_csv(csv, tuple(c.name for c in controls), horizon, intervals, bounds)

    def tracking_target(path: Path_, item: dict[str, Any], kind: type[_Target]) -> _Target:
        """A tracking term: ρ* >= 0 on the samples with a finite positive integral, and known state names."""
        density = expression((*path, "density"), item["density"], "a target density")
        integral = float(np.mean(density(**dict(zip(variables, samples))))) * math.prod(h - lo for lo, h in domain)
        if not (math.isfinite(integral) and integral > 0):
            raise fail(
                (*path, "density"), f"a target density must have a finite positive integral (got {integral:.6g})"
            )
        indices = []
        for j, name in enumerate(item.get("states", list(state_index))):
            if name not in state_index:
                raise fail((*path, "states", j), f"unknown state {quote(name)} (states: {', '.join(state_index)})")
            if state_index[name] in indices:
                raise fail((*path, "states", j), f"state {quote(name)} is listed twice")
            indices.append(state_index[name])
        return kind(_field(density, dimension), tuple(indices), float(item.get("scale", 1.0)))

    def weights(path: Path_, item: dict[str, Any]) -> dict[int, Expression]:
        for name in item:
            if name not in state_index:
                raise fail((*path, name), f"unknown state {quote(name)} (states: {', '.join(state_index)})")
        return {state_index[name]: expression((*path, name), text) for name, text in item.items()}

    sections = merged.get("objective", {})
    if "control_cost" in sections and "epsilon" in data:
        raise fail(
            ("epsilon",),
            "give either epsilon (the shorthand for an l2 control cost) or objective.control_cost, not both",
        )
    cost = sections.get("control_cost", {"kind": "l2", "epsilon": merged["epsilon"]})
    epsilon = float(cost.get("epsilon", 0.0))
    if epsilon < 0:
        raise fail(("objective", "control_cost", "epsilon"), f"epsilon must be >= 0 (got {epsilon:g})")
    terminal_section, running_section = sections.get("terminal", {}), sections.get("running", {})
    extra = weights(("objective", "terminal", "weight"), terminal_section.get("weight", {}))
    fields = []
    for i, state in enumerate(states):
        given = "weight" in merged["states"][i]
        own, more = _field(state.weight, dimension), _field(extra[i], dimension) if i in extra else None
        fields.append(own if more is None else more if not given else (lambda *c, f=own, g=more: f(*c) + g(*c)))
    terminal_terms: list[TerminalWeight | TerminalTarget] = [TerminalWeight(tuple(fields))]
    if "target" in terminal_section:
        terminal_terms.append(
            tracking_target(("objective", "terminal", "target"), terminal_section["target"], TerminalTarget)
        )
    running_terms: list[RunningWeight | RunningTarget] = []
    if "weight" in running_section:
        running = weights(("objective", "running", "weight"), running_section["weight"])
        zero = parse_expression(0, variables=variables, parameters=parameters)
        running_terms.append(RunningWeight(tuple(_field(running.get(i, zero), dimension) for i in range(len(states)))))
    if "target" in running_section:
        running_terms.append(
            tracking_target(("objective", "running", "target"), running_section["target"], RunningTarget)
        )

    objective = Objective(
        terminal=tuple(terminal_terms),
        control_cost=(ControlCostL1 if cost["kind"] == "l1" else ControlCostL2)(epsilon),
        running=tuple(running_terms),
    )

    solver = merged["solver"]
    solver_name = solver.get("name", "ipopt")
    if solver_name not in NLP_SOLVERS:
        raise fail(("solver", "name"), f"unknown NLP solver {quote(solver_name)} (allowed: {', '.join(NLP_SOLVERS)})")
    if transcription["presolve"] == "ncg-warm" and solver_name != "ipopt":
        raise fail(
            ("transcription", "presolve"),
            f"ncg-warm sets Ipopt's warm-start options; solver.name is {solver_name!r} (use ncg or none)",
        )
    if solver.get("ipopt") and solver_name != "ipopt":
        raise fail(
            ("solver", "ipopt"),
            f"solver.ipopt is the shorthand for Ipopt's options, but solver.name is "
            f"{solver_name!r} (use solver.options)",
        )
    problem = Problem(
        name=merged["name"],
        description=merged.get("description", "").strip(),
        domain=tuple(domain),
        boundaries=boundaries,
        horizon=horizon,
        intervals=intervals,
        states=tuple(states),
        controls=tuple(controls),
        transitions=tuple(transitions),
        objective=objective,
        discretization=DiscretizationSettings(shape, disc["scheme"], fine_factor),
        transcription=TranscriptionSettings(
            transcription["method"],
            None if steps == "auto" else steps,
            transcription["presolve"],
            int(transcription["presolve_max_iter"]),  # JSON Schema's integer admits 5.0
        ),
        solver=SolverSettings(
            solver_name,
            {**solver.get("ipopt", {}), **solver.get("options", {})},
            {key: int(value) if key in ("max_iter", "restart") else value for key, value in solver["ncg"].items()},
        ),
        closed_loop=dict(merged.get("closed_loop", {})),
        multistart=MultistartSettings(random_starts, tuple(int(s) for s in shifts), int(merged["multistart"]["seed"])),
        initial_guess=initial_guess,
        source=source,
        data=data,
        lines=dict(lines or {}),
        stationary=stationary,
    )
    _check_on_a_fine_grid(problem)
    return problem


def _noise(diffusion: Expression | None) -> Expression | None:
    """A state's diffusion, None where it is the constant 0 (such a state moves without noise)."""
    return None if diffusion is not None and diffusion.is_constant() and float(diffusion()) == 0 else diffusion


def _check_counts(merged: dict[str, Any], fail: Fail) -> None:
    """States, controls, transitions, intervals and K·C within their limits (before anything is evaluated).

    A control's zones count as controls, and a transition at the rate of a control with zones as one per zone.
    """
    zones = {c["name"]: len(c["zones"]) for c in merged["controls"] if "zones" in c}
    counts = {
        "states": len(merged["states"]),
        "controls": len(merged["controls"]) + sum(zones.values()) - len(zones),
        "transitions": sum(zones.get(t["rate"], 1) for t in merged["transitions"]),
    }
    for key, limit in (
        ("states", limits.MAX_STATES),
        ("controls", limits.MAX_CONTROLS),
        ("transitions", limits.MAX_TRANSITIONS),
    ):
        if counts[key] > limit:
            expanded = " (with one per zone)" if counts[key] != len(merged[key]) else ""
            raise fail((key,), f"{counts[key]:,} {key}{expanded}, above {limit:,} (the limit)")
    intervals = int(merged["intervals"])
    if intervals > limits.MAX_INTERVALS:
        raise fail(("intervals",), f"{intervals:,} intervals, above {limits.MAX_INTERVALS:,} (the limit)")
    unknowns = intervals * counts["controls"]
    if unknowns > limits.MAX_CONTROL_VALUES:
        raise fail(
            ("intervals",),
            f"intervals × controls = {unknowns:,} unknowns, above {limits.MAX_CONTROL_VALUES:,} (the limit)",
        )


def _check_grid(shape: tuple[int, ...], states: int, intervals: int, path: Path_, what: str, fail: Fail) -> None:
    """Cells per axis and in all, and the numbers of one stored trajectory, within their limits."""
    cells = math.prod(shape)
    if max(shape) > limits.MAX_CELLS or cells > limits.MAX_CELLS:
        label = f"{grid_label(shape)} = " if len(shape) > 1 else ""
        raise fail(path, f"{what}{label}{cells:,} cells, above {limits.MAX_CELLS:,} (the limit)")
    values = (intervals + 1) * states * cells
    if values > limits.MAX_STATE_VALUES:
        raise fail(
            path,
            f"{what}(intervals + 1) × states × cells = {values:,} numbers per trajectory, "
            f"above {limits.MAX_STATE_VALUES:,} (the limit)",
        )


def _guess_path(text: str, source: str, fail: Fail) -> Path:
    """``initial_guess.controls_csv`` as a path: relative to the spec's directory and inside it."""
    path = ("initial_guess", "controls_csv")
    relative = Path(text)
    if relative.is_absolute() or ".." in relative.parts or not relative.parts:
        raise fail(path, f"{quote(text)} must be a relative path inside the spec's directory (no '..')")
    base = Path(source).parent if source != "<spec>" else Path()
    resolved = os.path.realpath(base / relative)
    if os.path.commonpath([resolved, os.path.realpath(base)]) != os.path.realpath(base):
        raise fail(path, f"{quote(text)} leads out of the spec's directory (through a link)")
    return base / relative


def _with_defaults(data: dict[str, Any]) -> dict[str, Any]:
    merged: dict[str, Any] = json.loads(json.dumps(data))
    for key, value in DEFAULTS.items():
        if isinstance(value, dict):
            merged[key] = {**value, **merged.get(key, {})}
        else:
            merged.setdefault(key, value)
    return merged


def _unique_names(names: list[str], section: str, fail: Fail) -> dict[str, int]:
    """Name → position in ``section``; a name given twice is an error."""
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in index:
            raise fail((section, i, "name"), f"duplicate name {name!r}")
        index[name] = i
    return index


def _bounds(item: Mapping[str, Any], path: Path_, fail: Fail) -> tuple[float, float, float]:
    """``(min, max, guess)`` of a control: ``0 <= min < max`` and the guess (default: the middle) between."""
    low, high = float(item["min"]), float(item["max"])
    if not high > low:
        raise fail((*path, "max"), f"max ({high}) must be greater than min ({low})")
    if low < 0:
        raise fail((*path, "min"), f"a control is a transition rate and must be >= 0 (got {low})")
    guess = float(item.get("guess", 0.5 * (low + high)))
    if not low <= guess <= high:
        raise fail((*path, "guess"), f"guess {guess} is outside [{low}, {high}]")
    return low, high, guess


def _boundaries(value: str | Mapping[str, str], dimension: int, fail: Fail) -> tuple[str, ...]:
    """``domain.boundary`` as the type of every axis (:data:`popocp.model.BOUNDARIES`; a missing axis: outflow)."""
    axes = AXES[:dimension]
    given = dict.fromkeys(axes, value) if isinstance(value, str) else value
    for axis, kind in given.items():
        path = ("domain", "boundary") if isinstance(value, str) else ("domain", "boundary", axis)
        if axis not in axes:
            raise fail(path, f"the domain has no {axis} axis (give domain.{axis} first)")
        if kind not in BOUNDARIES:
            raise fail(path, f"unknown boundary type {quote(kind)} (allowed: {', '.join(BOUNDARIES)})")
    return tuple(given.get(axis, BOUNDARIES[0]) for axis in axes)


def _check_zones(
    path: Path_, zones: Mapping[str, Expression], variables: tuple[str, ...], samples: Sequence[np.ndarray], fail: Fail
) -> None:
    """Raise unless the zones of a control are finite and ``>= 0`` on ``samples`` and sum to 1 there."""
    coordinates = dict(zip(variables, samples))
    values = {zone: indicator(**coordinates) for zone, indicator in zones.items()}
    for zone, zone_values in values.items():
        bad = np.flatnonzero(~(np.isfinite(zone_values) & (zone_values >= 0)))
        if bad.size:
            raise fail(
                (*path, zone),
                f"zone {zone} must be finite and >= 0 (got {zone_values.flat[bad[0]]:.6g} "
                f"at {_point(variables, samples, bad[0])})",
            )
    total = cast("np.ndarray", sum(values.values()))
    bad = np.flatnonzero(np.abs(total - 1.0) > ZONE_TOLERANCE)
    if not bad.size:
        return
    at, value = _point(variables, samples, bad[0]), float(total.flat[bad[0]])
    if value < 1.0:
        raise fail(
            path,
            f"zones leave {at}{' partly' if value > 0 else ''} uncovered (the zones sum to {value:.6g} "
            f"there; zones must cover the domain)",
        )
    present = [zone for zone, v in values.items() if v.flat[bad[0]] > 0]
    if len(present) == 1:
        raise fail(path, f"zone {present[0]} is {value:.6g} at {at} (the zones must sum to 1)")
    listed = f"{', '.join(present[:-1])} and {present[-1]}"
    raise fail(path, f"zones {listed} overlap at {at} (their sum is {value:.6g}; the zones must sum to 1)")


def _check_on_a_fine_grid(problem: Problem) -> None:
    """Check the states' expressions' cell averages on a fine grid (finite, not too large); warn unless the mass is 1.

    The grid (4096 cells, or 64² in the plane) catches much of what the samples of the
    expression check miss; :meth:`Problem.discretize` checks every grid that is used.
    """
    grid = problem.grid(4096 if problem.dimension == 1 else 64)  # 64² cells × 8² Gauss points: mass to ~1e-8
    label = f"{grid_label(grid.shape)}-cell grid"
    model = problem.model
    mass = 0.0
    for i, state in enumerate(problem.states):
        for key, functions in (
            ("initial", [model.initial_densities[i]]),
            ("weight", [problem.field(state.weight)]),
            ("velocity", model.velocities[i]),
            ("diffusion", [problem.field(state.diffusion)] if state.diffusion is not None else []),
        ):
            for function in functions:
                averages = grid.cell_averages(function)

                def error(message: str, path: Path_ = ("states", i, key)) -> SpecError:
                    return problem.error(path, f"cell averages {message} on the {label}")

                _check_magnitude(averages, error)
                if key == "initial":
                    mass += float(np.sum(averages) * grid.cell_volume)
    if abs(mass - 1.0) > 1e-3:
        warnings.warn(f"{problem.source}: initial densities integrate to {mass:.6g}, not 1", SpecWarning, stacklevel=3)
