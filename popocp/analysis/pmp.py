"""Minimum-principle checker: is a given control optimal, by its adjoint and switching functions?

For a control ``u`` the checker solves the state equation (1) forwards and
the discrete adjoint of eq. (6) backwards (``π = −p``, ``π(T) = −w``) with its
own RK4 stepper (at least ``substeps`` steps per control interval, optionally
on a finer grid), and forms the switching functions of eq. (14),

    I_c(t) = ⟨π(t), G_c ρ(t)⟩,

the coefficients of ``u_c`` in the Hamiltonian H = ⟨π, F(u)ρ⟩ of eq. (4). The
minimum principle (7), with the ε term of eqs. (16)-(17), asks on every
interval for the regularised coefficient ``Ĩ_c = Ī_c + 2 ε u_c`` (``Ī_c`` the
interval average, exactly the discrete gradient of J^ε divided by −ΔT) to be

- ``> 0`` where ``u_c`` is at its lower bound,
- ``< 0`` where it is at its upper bound,
- ``0`` where it is in between (then ``u_c = −Ī_c/(2ε)`` clipped, eq. (17)).

An interval on which ``I_c`` changes sign is a switching interval and may take
any value. Where ``|Ĩ_c|`` stays below the tolerance over several intervals the
control does not matter to first order: a candidate singular arc. The problem
is autonomous, so H(t) is constant along an optimal trajectory; its variation
is reported. For a direct multiple-shooting result the Ipopt multipliers of
the dynamics constraints are compared with the adjoint.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import numbers
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp.errors import SpecError, quote, whole_number
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.registry import NLP_SOLVERS
from popocp.optimize.result import Result, problem_and_controls
from popocp.optimize.solve import reduced_problem
from popocp.optimize.switching import switching_times
from popocp.spec.limits import MAX_INTERVALS, MAX_RK4_STEPS, MAX_STATE_VALUES
from popocp.spec.problem import Problem

MULTIPLIER_CONVENTION = (
    "λ_k is CasADi's multiplier of g_k = Φ(ρ_k, u_k) − ρ_{k+1} in the Lagrangian f + λᵀg with f = −J^ε; "
    "it equals π(t_{k+1}) = −p_{k+1}, the discrete adjoint of eq. (6) (cell values × dx)"
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure


#: The upper end of ``CheckOptions.rtol`` and ``multiplier_rtol`` (excluded): a relative tolerance of 1 or more
#: would accept any switching function as zero, any multipliers as the adjoint.
MAX_RELATIVE_TOLERANCE = 1.0

#: The upper end of ``CheckOptions.bound_tol`` (excluded): beyond half the control's range a value would be on
#: both bounds at once.
MAX_BOUND_TOLERANCE = 0.5


@dataclass(frozen=True)
class CheckOptions:
    """Tolerances of the checker, checked when made.

    Attributes
    ----------
    cells
        Grid for the check: a whole number >= 1 of cells per axis (default None: the solve's grid).
    substeps
        Minimum number of time samples of I per control interval, a whole number from 1 to
        :data:`~popocp.spec.limits.MAX_RK4_STEPS` (the check keeps every sample: its memory grows with it).
    rtol
        ``|I|`` below ``rtol × max|Ī|`` counts as zero; in (0, :data:`MAX_RELATIVE_TOLERANCE`).
    bound_tol
        A control within ``bound_tol × (max − min)`` of a bound is on it; in (0, :data:`MAX_BOUND_TOLERANCE`).
    singular_intervals
        Minimum length, in intervals, of a candidate singular arc, a whole number from 1 to
        :data:`~popocp.spec.limits.MAX_INTERVALS`.
    multiplier_rtol
        Largest accepted relative difference between multipliers and adjoint; in
        (0, :data:`MAX_RELATIVE_TOLERANCE`).

    Raises
    ------
    TypeError
        For a count that is not a whole number, or a tolerance that is not a real number.
    ValueError
        For a value outside its range (a NaN or infinite tolerance included).
    """

    cells: int | None = None
    substeps: int = 8
    rtol: float = 1e-3
    bound_tol: float = 1e-3
    singular_intervals: int = 3
    multiplier_rtol: float = 1e-4

    def __post_init__(self) -> None:
        """Refuse an option of the wrong type or outside its range (the class docstring)."""
        if self.cells is not None:
            _check_count("cells", self.cells, 1)
        _check_count("substeps", self.substeps, 1, MAX_RK4_STEPS)
        _check_count("singular_intervals", self.singular_intervals, 1, MAX_INTERVALS)
        for name, value, high in (
            ("rtol", self.rtol, MAX_RELATIVE_TOLERANCE),
            ("bound_tol", self.bound_tol, MAX_BOUND_TOLERANCE),
            ("multiplier_rtol", self.multiplier_rtol, MAX_RELATIVE_TOLERANCE),
        ):
            if not isinstance(value, numbers.Real) or isinstance(value, bool):
                raise TypeError(f"CheckOptions: {name} must be a number (got {quote(value)})")
            if not (math.isfinite(value) and 0 < value < high):
                raise ValueError(f"CheckOptions: {name} must be a number in (0, {high:g}) (got {quote(value)})")


def _check_count(name: str, value: object, low: int, high: int | None = None) -> None:
    """Refuse an option of :class:`CheckOptions` that is not a whole number from ``low`` to ``high`` (if any).

    Raises
    ------
    TypeError
        If ``value`` is not a whole number.
    ValueError
        If it is outside the range.
    """
    if not whole_number(value):
        raise TypeError(f"CheckOptions: {name} must be a whole number (got {quote(value)})")
    number = int(value)  # type: ignore[call-overload]  # an Integral, checked above
    if number < low or (high is not None and number > high):
        allowed = f">= {low}" if high is None else f"from {low} to {high:,}"
        raise ValueError(f"CheckOptions: {name} must be {allowed} (got {number})")


@dataclass(frozen=True)
class ControlCheck:
    """The verdict for one control."""

    name: str
    classes: tuple[str, ...]
    interval_average: np.ndarray
    violations: tuple[int, ...]
    singular_arcs: tuple[tuple[float, float], ...]
    zero_crossings: tuple[float, ...]
    jumps: tuple[float, ...]
    jump_offsets: tuple[float | None, ...]

    def counts(self) -> dict[str, int]:
        """How many intervals fall into each class."""
        return {c: self.classes.count(c) for c in ("lower", "upper", "interior", "switch", "flat", "violation")}


@dataclass(frozen=True)
class CheckReport:
    """Everything the checker found; ``ok`` is the verdict."""

    problem: Problem
    cells: int
    J: float
    controls_checked: tuple[ControlCheck, ...]
    t: np.ndarray
    switching_functions: np.ndarray
    controls: np.ndarray
    hamiltonian: np.ndarray
    hamiltonian_variation: float
    hamiltonian_scale: float
    multiplier_difference: float | None
    multipliers_source: str
    options: CheckOptions

    @property
    def violations(self) -> int:
        """Number of (interval, control) pairs that violate the minimum principle."""
        return sum(len(c.violations) for c in self.controls_checked)

    @property
    def ok(self) -> bool:
        """No violation, and (where there are Ipopt multipliers) they agree with the adjoint."""
        multipliers_ok = (
            self.multiplier_difference is None or self.multiplier_difference <= self.options.multiplier_rtol
        )
        return self.violations == 0 and multipliers_ok

    def verdict(self) -> str:
        """One line."""
        if self.ok:
            return (
                f"OPTIMAL (first order): the minimum principle holds on every interval outside the switches "
                f"({self.cells} cells)"
            )
        parts = [f"{self.violations} violation(s) of the minimum principle"] if self.violations else []
        if not (self.multiplier_difference is None or self.multiplier_difference <= self.options.multiplier_rtol):
            parts.append(f"multipliers differ from the adjoint by {self.multiplier_difference:.2e}")
        return "NOT OPTIMAL: " + "; ".join(parts)

    def summary(self) -> dict[str, Any]:
        """The content of ``check.json``."""
        interval = self.problem.interval
        return {
            "ok": self.ok,
            "verdict": self.verdict(),
            "cells": self.cells,
            "J": self.J,
            "controls": {
                c.name: {
                    "counts": c.counts(),
                    "violations": [
                        {
                            "interval": k,
                            "t_start": k * interval,
                            "t_end": (k + 1) * interval,
                            "u": float(self.controls[k, i]),
                            "I_average": float(c.interval_average[k]),
                        }
                        for k in c.violations
                    ],
                    "singular_arcs": [list(a) for a in c.singular_arcs],
                    "zero_crossings_of_I": list(c.zero_crossings),
                    "control_jumps": list(c.jumps),
                    "jump_minus_nearest_crossing": list(c.jump_offsets),
                    "classes": list(c.classes),
                }
                for i, c in enumerate(self.controls_checked)
            },
            "hamiltonian": {
                "variation": self.hamiltonian_variation,
                "scale": self.hamiltonian_scale,
                "relative_variation": self.hamiltonian_variation / self.hamiltonian_scale,
            },
            "multipliers": {
                "source": self.multipliers_source,
                "relative_difference": self.multiplier_difference,
                "convention": MULTIPLIER_CONVENTION,
            },
            "options": dataclasses.asdict(self.options),
        }

    def text(self) -> str:
        """A readable report."""
        lines = [self.verdict(), ""]
        for c in self.controls_checked:
            counts = ", ".join(f"{k} {v}" for k, v in c.counts().items() if v)
            lines.append(f"{c.name}: {counts}")
            if c.jumps or c.zero_crossings:
                lines.append(f"  control jumps [h]       {_join(c.jumps)}")
                lines.append(f"  zeros of I [h]          {_join(c.zero_crossings)}")
                lines.append(
                    "  jump − nearest zero [h] "
                    + (", ".join("–" if d is None else f"{d:+.4f}" for d in c.jump_offsets) or "none")
                )
            for k in c.violations:
                lines.append(
                    f"  VIOLATION on interval {k} [{k * self.problem.interval:.3f}, "
                    f"{(k + 1) * self.problem.interval:.3f}] h: u = {self.controls[k, self._index(c)]:.4g}, "
                    f"Ī = {c.interval_average[k]:.3e}"
                )
            for start, end in c.singular_arcs:
                lines.append(f"  candidate singular arc (|I| ≈ 0): {start:.3f}–{end:.3f} h")
        lines.append("")
        lines.append(
            f"Hamiltonian H(t): variation {self.hamiltonian_variation:.3e} "
            f"({100 * self.hamiltonian_variation / self.hamiltonian_scale:.2f}% of J/T)"
        )
        if self.multiplier_difference is None:
            lines.append(f"multipliers: {self.multipliers_source or 'none given'} (nothing to compare)")
        else:
            lines.append(
                f"multipliers ({self.multipliers_source}) against the adjoint: relative difference "
                f"{self.multiplier_difference:.2e}"
            )
            lines.append(f"  convention: {MULTIPLIER_CONVENTION}")
        return "\n".join(lines)

    def _index(self, control: ControlCheck) -> int:
        return [c.name for c in self.controls_checked].index(control.name)

    def plot(self) -> Figure:
        """u_c and I_c on shared time axes, violations shaded (see :func:`popocp.plotting.check.plot_check`)."""
        from popocp.plotting.check import plot_check

        return plot_check(self)


def _join(values) -> str:
    return ", ".join(f"{t:.4f}" for t in values) or "none"


def check(
    source: Result | Problem,
    controls: np.ndarray | None = None,
    multipliers: np.ndarray | None = None,
    multipliers_source: str = "",
    options: CheckOptions = CheckOptions(),
) -> CheckReport:
    """Check the minimum principle for a control (see the module docstring).

    Parameters
    ----------
    source
        A :class:`~popocp.Result` (its controls and multipliers are checked),
        or the :class:`~popocp.Problem` that ``controls`` are for.
    controls
        ``(K, C)`` piecewise-constant control (with a Problem).
    multipliers
        ``(K, N*M)`` dynamics multipliers on the problem's own grid (from a
        direct solve), compared with the adjoint when ``multipliers_source``
        names an NLP solver (``"ipopt"``, ``"fatrop"``).
    multipliers_source
        Where ``multipliers`` came from (:attr:`popocp.Result.multipliers_source`); only an NLP solver's
        are compared with the adjoint (a ``"discrete adjoint"`` is the adjoint).
    options
        Grid and tolerances (a :class:`CheckOptions`).

    Returns
    -------
    CheckReport

    Raises
    ------
    TypeError
        If ``source`` is neither a Result nor a Problem, or ``options`` is not a :class:`CheckOptions`.
    SpecError
        For ``controls`` that :meth:`Problem.checked_controls` refuses, or if the checker's trajectory, which
        keeps every RK4 step, would exceed :data:`~popocp.spec.limits.MAX_STATE_VALUES` numbers or
        :data:`~popocp.spec.limits.MAX_RK4_STEPS` steps (``--cells`` or the spec's grid too fine).
    """
    if not isinstance(options, CheckOptions):
        raise TypeError(f"check() takes options=CheckOptions(...) (got {type(options).__name__} {quote(options)})")
    problem, controls = problem_and_controls(source, controls, "check()")
    if isinstance(source, Result):
        multipliers, multipliers_source = source.multipliers, source.multipliers_source
    coarse = reduced_problem(problem)
    base = reduced_problem(problem, cells=options.cells) if options.cells else coarse
    sampled = dataclasses.replace(base, steps=max(base.steps, options.substeps))
    n = sampled.steps
    kept = (problem.intervals * n + 1) * sampled.discretization.size
    if problem.intervals * n > MAX_RK4_STEPS or kept > MAX_STATE_VALUES:
        message = (
            f"the check keeps every RK4 step: {problem.intervals} intervals × {n} steps × "
            f"{sampled.discretization.size:,} states × cells = {kept:,} numbers, above "
            f"{MAX_STATE_VALUES:,} (the limit; at most {MAX_RK4_STEPS:,} steps); check on fewer cells"
        )
        if options.cells:
            raise SpecError(message, source="--cells")
        raise problem.error(("discretization", "cells"), message)
    states = sampled.forward(controls, substeps=True)
    costates = sampled.adjoint(controls, substeps=True, states=states[::n] if sampled.objective.running else None)
    t = np.linspace(0.0, problem.horizon, problem.intervals * n + 1)
    # I_c(t_j) = ⟨π, G_c ρ⟩ = −p_jᵀ B_c ρ_j, with B_c = G_c ⊗ I (the same for every control value)
    generator, columns = sampled.operators.at(controls[0]), np.ascontiguousarray(states.T)
    switching = np.array([-np.einsum("ji,ij->j", costates, generator.mix(g, columns)) for g in generator.directions])
    boundaries_states = states[::n]
    boundaries_costates = costates[::n]
    average = -sampled.switching_integrals(controls, boundaries_states, boundaries_costates) / sampled.interval
    checks = tuple(
        _check_control(control, controls[:, i], average[:, i], switching[i], problem, options, n)
        for i, control in enumerate(problem.controls)
    )
    hamiltonian = _hamiltonian(sampled, controls, states, costates)
    J = sampled.objective.terminal_value(boundaries_states[-1])
    if sampled.objective.running:
        J += sampled.objective.running_value(boundaries_states)
    difference = None
    if multipliers is not None and multipliers_source in NLP_SOLVERS:
        adjoint = coarse.adjoint(controls)[1:]
        if multipliers.shape == adjoint.shape:  # else the spec's grid was changed after the solve
            difference = float(np.linalg.norm(multipliers + adjoint) / np.linalg.norm(adjoint))
        else:
            multipliers_source = f"{multipliers_source} (from another grid: not compared)"
    return CheckReport(
        problem=problem,
        cells=sampled.discretization.grid.size,
        J=J,
        controls_checked=checks,
        t=t,
        switching_functions=switching,
        controls=controls,
        hamiltonian=hamiltonian,
        hamiltonian_variation=float(np.max(hamiltonian) - np.min(hamiltonian)),
        hamiltonian_scale=max(abs(J) / problem.horizon, 1e-300),
        multiplier_difference=difference,
        multipliers_source=multipliers_source,
        options=options,
    )


def _hamiltonian(reduced: ReducedProblem, controls: np.ndarray, states: np.ndarray, costates: np.ndarray) -> np.ndarray:
    """H(t_j) = ⟨π, F(u)ρ⟩ − ℓ = −p_jᵀ (A(u_k) + L) ρ_j − ℓ(ρ_j) at the samples inside every interval k.

    L is the diffusion and ``ℓ = (1/T) Σ φ`` the integrand of the running terms (none for the paper).
    The discrete adjoint takes their sources at the interval boundaries only, so with running terms
    H varies by O(ΔT) across an interval even at an optimum.
    """
    n = reduced.steps
    diffusion = reduced.discretization.diffusion
    values = []
    for k, u in enumerate(controls):
        a = reduced.operators.at(u)
        block = slice(k * n, (k + 1) * n)
        columns = np.ascontiguousarray(states[block].T)
        rates = a @ columns if diffusion is None else a @ columns + diffusion @ columns
        values.append(-np.einsum("ij,ji->i", costates[block], rates))
    hamiltonian = np.concatenate(values)
    if reduced.objective.running:
        hamiltonian -= reduced.objective.running_integrand(states[:-1], reduced.horizon)
    return hamiltonian


def _check_control(control, values, average, samples, problem, options, n) -> ControlCheck:
    width = control.upper - control.lower
    scale = max(float(np.max(np.abs(average))), 1e-300)
    tol = options.rtol * scale
    regularised = average + problem.objective.control_cost.rate(values)
    at_lower = values <= control.lower + options.bound_tol * width
    at_upper = values >= control.upper - options.bound_tol * width
    classes = []
    for k in range(problem.intervals):
        window = samples[k * n : (k + 1) * n + 1]
        switch = np.max(window) > tol and np.min(window) < -tol
        if switch:
            classes.append("switch")
        elif abs(regularised[k]) <= tol:
            classes.append("flat")
        elif at_lower[k]:
            classes.append("lower" if regularised[k] > 0 else "violation")
        elif at_upper[k]:
            classes.append("upper" if regularised[k] < 0 else "violation")
        else:
            classes.append("violation")  # interior although Ĩ ≠ 0: eq. (17) would clip it to a bound
    # a jump of the control next to a switching interval belongs to that switch
    for k, c in enumerate(classes):
        if (
            c == "violation"
            and any(classes[j] == "switch" for j in (k - 1, k + 1) if 0 <= j < len(classes))
            and _adjacent_jump(values, k, width, options.bound_tol)
        ):
            classes[k] = "switch"
    violations = tuple(k for k, c in enumerate(classes) if c == "violation")
    arcs = _runs(classes, "flat", options.singular_intervals, problem.interval)
    crossings = _zero_crossings(samples, tol, problem.horizon / (problem.intervals * n), n)
    jumps = tuple(switching_times(values, control.lower, control.upper, problem.interval))
    offsets = tuple(min((j - z for z in crossings), key=abs) if crossings else None for j in jumps)
    return ControlCheck(control.name, tuple(classes), average, violations, arcs, crossings, jumps, offsets)


def _adjacent_jump(values: np.ndarray, k: int, width: float, tol: float) -> bool:
    neighbours = [values[j] for j in (k - 1, k + 1) if 0 <= j < values.size]
    return any(abs(v - values[k]) > tol * width for v in neighbours)


def _runs(classes: list[str], kind: str, minimum: int, interval: float) -> tuple[tuple[float, float], ...]:
    runs, start = [], None
    for k, c in enumerate([*classes, None]):
        if c == kind and start is None:
            start = k
        elif c != kind and start is not None:
            if k - start >= minimum:
                runs.append((start * interval, k * interval))
            start = None
    return tuple(runs)


def _zero_crossings(samples: np.ndarray, tol: float, dt: float, n: int) -> tuple[float, ...]:
    """Sign changes of I between samples beyond ±tol at most one control interval apart (linear interpolation)."""
    significant = np.flatnonzero(np.abs(samples) > tol)
    crossings = []
    for a, b in itertools.pairwise(significant):
        if np.sign(samples[a]) != np.sign(samples[b]) and b - a <= n:
            j = a + int(np.flatnonzero(np.sign(samples[a : b + 1]) != np.sign(samples[a]))[0]) - 1
            fraction = samples[j] / (samples[j] - samples[j + 1])
            crossings.append(float((j + fraction) * dt))
    return tuple(crossings)
