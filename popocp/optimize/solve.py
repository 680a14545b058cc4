"""``solve``: discretise, transcribe, solve from one or several starts, and evaluate the winner."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from popocp.discretize.schemes import SCHEMES
from popocp.errors import SpecError
from popocp.optimize import registry
from popocp.optimize.direct.base import NLPSolver, Transcription, check_options
from popocp.optimize.indirect import NCGOptions, projected_ncg
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.result import Result, Start
from popocp.optimize.solution import Solution
from popocp.optimize.stationary import ReducibleChain, StationaryProblem, solve_nlp as solve_stationary_nlp
from popocp.optimize.switching import schedule_switching_times
from popocp.spec.limits import MAX_DIFFUSION_BAND, MAX_DIFFUSION_NUMBER, MAX_RK4_STEPS, MAX_STATE_VALUES
from popocp.spec.problem import STATIONARY, Problem, checked_problem, grid_label

if TYPE_CHECKING:
    from types import FrameType

    from popocp.discretize.grid import PlaneGrid
    from popocp.discretize.mol import Discretization
    from popocp.model import Profile, Transition


@dataclass(frozen=True)
class Evaluation:
    """J, J^ε, densities and audits of one control on one grid.

    Attributes
    ----------
    J, J_eps
        Eq. (3) and eq. (15).
    states
        ``(K + 1, N*M)``: the stacked cell averages at the interval boundaries.
    mass_out
        Mass that left the domain by T.
    min_density
        The smallest cell average at any interval boundary (an undershoot of the scheme if negative).
    shape
        Cells per axis of the grid.
    switching_times
        Control name → switching times in hours (:func:`popocp.optimize.switching.switching_times`).
    """

    J: float
    J_eps: float
    states: np.ndarray
    mass_out: float
    min_density: float
    shape: tuple[int, ...]
    switching_times: dict[str, list[float]]


def reduced_problem(problem: Problem, cells: int | tuple[int, ...] | None = None) -> ReducedProblem:
    """The discretised problem on the spec's grid (or with ``cells`` cells per axis).

    Raises
    ------
    SpecError
        If the automatic RK4 step count makes more than
        :data:`~popocp.spec.limits.MAX_RK4_STEPS` steps per sweep, naming the
        setting that causes it (a rate, a control bound or a velocity), or if
        a discretised array is not finite (see :meth:`Problem.discretize`).
    """
    disc, steps = _discretized(problem, cells)
    return ReducedProblem(disc, problem.intervals, problem.horizon, problem.objective.on(disc, problem.interval), steps)


def check_discretization(problem: Problem, method: str = "direct") -> None:
    """Refuse ``problem`` where its solve by ``method`` would, on its grid, before anything is built or solved.

    A sweep runs this on every case first. It discretises the spec (whose arrays must be finite), and for a
    finite horizon checks the RK4 steps and the diffusion's half step as :func:`reduced_problem` does; a
    stationary design, the method and NLP solver as :func:`check_stationary_method` does.

    Raises
    ------
    SpecError
        As :func:`reduced_problem` (or :meth:`Problem.discretize` and :func:`check_stationary_method` for a
        stationary design).
    """
    if problem.stationary:
        check_stationary_method(problem, method)
        problem.discretize()
    else:
        _discretized(problem, None)


def check_stationary_method(problem: Problem, method: str) -> NLPSolver:
    """The NLP solver of a ``horizon: stationary`` design, if ``method`` and the spec's solver can solve it.

    Raises
    ------
    SpecError
        At ``horizon`` for a method other than the direct one, at ``solver.name`` for a solver that needs the
        stage structure of an optimal control problem.
    """
    if method != "direct":
        raise SpecError(
            f"{STATIONARY} is solved by the direct method (Ipopt on the constant controls), not {method!r}",
            source=problem.source,
            path="horizon",
        )
    nlp = registry.nlp_solver(problem.solver.name)
    if nlp.needs_stages:
        raise SpecError(
            f"{nlp.label} needs the stage structure of an optimal control problem; horizon: "
            f"{STATIONARY} has none (use solver.name: ipopt)",
            source=problem.source,
            path="solver.name",
        )
    return nlp


def check_solver_options(problem: Problem, solver: NLPSolver) -> None:
    """Refuse the spec's options for the NLP solver ``solver`` that it refuses, before anything is solved.

    Raises
    ------
    SpecError
        As :func:`~popocp.optimize.direct.base.check_options`, at the option's key in the spec
        (``solver.options.NAME`` where the spec gives it there, else ``solver.ipopt.NAME`` for Ipopt).
    """
    try:
        check_options(solver, problem.solver.options)
    except SpecError as error:
        name = error.path.removeprefix(f"{solver.spec_key}.")
        given_as_options = name != error.path and name in problem.data.get("solver", {}).get("options", {})
        path = ("solver", "options", name) if given_as_options else tuple(error.path.split("."))
        raise problem.error(path, error.reason) from None


def _discretized(problem: Problem, cells: int | tuple[int, ...] | None) -> tuple[Discretization, int]:
    """The discretisation and the RK4 steps per interval of :func:`reduced_problem`, checked."""
    disc = problem.discretize(cells=cells)
    steps = problem.transcription.steps_per_interval
    if steps is None or cells is not None:
        steps = _automatic_steps(problem, disc)
    else:
        check_stable_steps(problem, disc, steps)
    check_diffusion(problem, disc, problem.interval / steps)
    return disc, steps


def check_stable_steps(problem: Problem, disc: Discretization, steps: int) -> None:
    """Refuse ``transcription.steps_per_interval`` when RK4 with that step is unstable on the grid.

    The step's Courant number ``h × stiffness`` (:meth:`Discretization.stiffness`, as the automatic choice
    estimates it, which keeps it at :data:`~popocp.discretize.mol.DEFAULT_COURANT`) must not exceed the scheme's
    :attr:`~popocp.discretize.schemes.Scheme.rk4_courant_limit`: beyond it the densities blow up, and J with them.

    Raises
    ------
    SpecError
        On ``transcription.steps_per_interval``, with the fewest steps that are stable.
    """
    limit = SCHEMES[disc.scheme_name].rk4_courant_limit
    with np.errstate(over="ignore"):
        courant = problem.interval / steps * disc.stiffness()
    if courant > limit:
        at_least = f"at least {disc.rk4_steps(problem.interval, limit)}" if math.isfinite(courant) else "far more"
        raise problem.error(
            ("transcription", "steps_per_interval"),
            f"{steps} per interval give RK4 steps on the {grid_label(disc.grid.shape)}-cell grid a Courant number "
            f"h × (speed / cell width + exit rate) of {courant:.3g}, above {limit:.3f}, where RK4 with "
            f"{disc.scheme_name} is unstable (the densities would blow up); use {at_least}, or auto",
        )


def check_diffusion(problem: Problem, disc: Discretization, h: float) -> None:
    """Refuse noise whose exact half step would be too wide or too inaccurate, before it is assembled.

    Raises
    ------
    SpecError
        On ``states[i].diffusion`` when ``exp((h/2) L)`` would have a band wider than
        :data:`~popocp.spec.limits.MAX_DIFFUSION_BAND` cells on an axis with more cells, when
        ``D (h/2)/Δx²`` exceeds :data:`~popocp.spec.limits.MAX_DIFFUSION_NUMBER`, or when its entries would
        exceed :data:`~popocp.spec.limits.MAX_STATE_VALUES`.
    """
    sizes = disc.diffusion_sizes(h / 2)
    label = grid_label(disc.grid.shape)
    entries = sum(disc.grid.size * band for _, _, _, band in sizes)
    for state, axis, number, band in sizes:
        cells = disc.grid.axes[axis].cells
        too_wide = band > MAX_DIFFUSION_BAND and band < cells
        if too_wide or number > MAX_DIFFUSION_NUMBER or entries > MAX_STATE_VALUES:
            raise problem.error(
                ("states", state, "diffusion"),
                (
                    f"on the {label}-cell grid with {h:.3g} h steps the exact half step of the diffusion would be "
                    f"{band} cells wide on axis {'xy'[axis]} (D (h/2)/Δx² = {number:.3g}; {entries:,} entries in all); "
                    f"the limits: {MAX_DIFFUSION_BAND} cells unless the axis has fewer, "
                    f"{MAX_DIFFUSION_NUMBER:.0e}, {MAX_STATE_VALUES:.0e} entries. Choose a smaller D, "
                    f"fewer cells or more transcription.steps_per_interval"
                ),
            )


def _spec_transition(problem: Problem, transition: Transition) -> int:
    """The index in the spec of a constant-rate transition of the model."""
    names = problem.state_names
    for j, item in enumerate(problem.data["transitions"]):
        if (
            (item["from"], item["to"]) == (names[transition.source], names[transition.target])
            and not isinstance(item["rate"], str)
            and float(item["rate"]) == transition.constant
        ):
            return j
    return 0


def _automatic_steps(problem: Problem, disc: Discretization) -> int:
    """``disc.rk4_steps`` for one control interval, within MAX_RK4_STEPS per sweep (else a SpecError on the cause)."""
    steps: float
    try:
        with np.errstate(over="ignore"):
            steps = disc.rk4_steps(problem.interval)
    except OverflowError:  # an infinite stiffness estimate
        steps = math.inf
    if problem.intervals * steps <= MAX_RK4_STEPS:
        return cast("int", steps)  # not math.inf
    spacing = np.array([axis.dx for axis in disc.grid.axes])
    transport = disc.max_speeds @ (1.0 / spacing)  # per state: Σ_axes max|v| / Δ
    with np.errstate(over="ignore"):
        rate = disc.max_exit_rate()
    if rate >= np.max(transport):
        # the spec's entries, not the model's (a control's zones are controls, and their transitions too);
        # a rate profile above 1 (a large `where`) is blamed where it is the larger factor
        spec_controls = [item["name"] for item in problem.data["controls"]]
        largest: dict[Profile | None, float] = (
            {None: 1.0}
            if disc.profiles is None
            else {p: float(np.max(d)) for p, d in zip(problem.model.profiles, disc.profiles)}
        )
        candidates = []
        for t in problem.transitions:
            size = t.constant if t.control is None else problem.controls[t.control].upper
            own = (
                ("transitions", _spec_transition(problem, t), "rate")
                if t.control is None
                else (
                    "controls",
                    spec_controls.index(problem.controls[t.control].base or problem.controls[t.control].name),
                    "max",
                )
            )
            factor = largest[t.profile]
            # factor > 1 only for a profile (None counts 1.0)
            blame = problem.profile_path(cast("Profile", t.profile)) if factor > max(size, 1.0) else own
            candidates.append((size * factor, blame))
        path = max(candidates, key=lambda item: item[0])[1]
        cause = f"the largest rate out of a state, {rate:.3g} per unit time"
    else:
        i = int(np.argmax(transport))
        path = ("states", i, "velocity")
        cause = f"speed / cell width = {transport[i]:.3g} of state {problem.state_names[i]}"
    label = grid_label(disc.grid.shape)
    shown = f"{float(steps):.3g}" if steps > 1e6 else str(steps)
    raise problem.error(
        path,
        f"{problem.intervals} intervals × {shown} automatic RK4 steps per interval on "
        f"the {label}-cell grid exceed {MAX_RK4_STEPS:,} steps per sweep (the limit); "
        f"the steps follow from {cause}",
    )


def _evaluation(problem: Problem, reduced: ReducedProblem, controls: np.ndarray) -> Evaluation:
    point = reduced.at(controls)
    mass = reduced.discretization.mass(point.states)
    return Evaluation(
        point.J,
        point.J_eps,
        point.states,
        float(mass[0] - mass[-1]),
        float(np.min(point.states)),
        reduced.discretization.grid.shape,
        schedule_switching_times(problem, point.controls),
    )


def evaluate(problem: Problem, controls: np.ndarray, *, cells: int | tuple[int, ...] | None = None) -> Evaluation:
    """Simulate ``controls`` on the spec's grid (or on ``cells`` cells per axis) and audit the densities.

    Parameters
    ----------
    problem
        From :func:`popocp.load`.
    controls
        ``(K, C)`` piecewise-constant controls, e.g. from :func:`popocp.read_controls`.
    cells
        Another grid, e.g. ``problem.discretization.fine_shape`` for J_fine.

    Returns
    -------
    Evaluation
        For a ``horizon: stationary`` problem, of the stationary density ρ* of the constant controls
        (``states`` holds it twice, at 0 and at the nominal horizon, as a Result does; no switches).

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`~popocp.Problem`.
    SpecError
        For controls that :meth:`Problem.checked_controls` refuses, as :func:`reduced_problem`, or where the chain
        of a stationary design is reducible at ``controls``.
    """
    problem = checked_problem(problem, "evaluate()")
    controls = problem.checked_controls(controls)
    if problem.stationary:
        return _stationary_evaluation(problem, controls, cells)
    return _evaluation(problem, reduced_problem(problem, cells), controls)


def _stationary_evaluation(problem: Problem, controls: np.ndarray, cells: int | tuple[int, ...] | None) -> Evaluation:
    """:func:`evaluate` of a stationary design: ``Φ(ρ*)`` of its constant controls ``(1, C)``."""
    stationary = stationary_problem(problem, cells)
    with _naming_the_controls(problem):
        point = stationary.at(controls[0])
    return Evaluation(
        point.J,
        point.J_eps,
        np.repeat(point.rho[None, :], 2, axis=0),
        float(1.0 - stationary.volumes @ point.rho),
        float(np.min(point.rho)),
        stationary.discretization.grid.shape,
        {name: [] for name in problem.control_names},
    )


@contextlib.contextmanager
def _naming_the_controls(problem: Problem) -> Iterator[None]:
    """Name the spec's ``controls`` in a :class:`ReducibleChain` raised by the design, which does not know the spec."""
    try:
        yield
    except ReducibleChain as error:
        located = problem.error(("controls",), error.reason)
        raise ReducibleChain(error.reason, source=located.source, path=located.path, line=located.line) from None


def fine_value(problem: Problem, controls: np.ndarray) -> tuple[float, int]:
    """J of ``controls`` re-simulated on a grid ``fine_factor`` times finer per axis; returns ``(J_fine, cells)``."""
    fine = evaluate(problem, controls, cells=problem.discretization.fine_shape)
    return fine.J, int(np.prod(fine.shape))


def starting_guesses(problem: Problem) -> list[tuple[str, np.ndarray]]:
    """The spec's guess (or controls CSV) and ``multistart.random`` uniform random guesses."""
    guesses = [("controls csv" if problem.initial_guess is not None else "spec guess", problem.default_guess())]
    settings = problem.multistart
    rng = np.random.default_rng(settings.seed)
    lower, upper = problem.model.control_lower, problem.model.control_upper
    for i in range(settings.random):
        guesses.append(
            (
                f"random {i + 1} (seed {settings.seed})",
                rng.uniform(lower, upper, size=(problem.intervals, len(problem.controls))),
            )
        )
    return guesses


#: Ipopt options for ``transcription.presolve: ncg-warm``: start the barrier parameter small and keep the
#: NCG point (bang-bang controls sit on their bounds) instead of pushing it into the interior, so that Ipopt
#: polishes the NCG optimum to its KKT tolerance in a few iterations. With ``ncg`` Ipopt starts its barrier
#: path afresh from the NCG point, which costs more iterations (each with an exact Hessian) but can move to a
#: better local optimum (it does on the paper's problem).
WARM_START_IPOPT = {"mu_init": 1e-9, "mu_strategy": "monotone", "bound_push": 1e-10, "bound_frac": 1e-10}

#: Shifted starts are pulled this fraction of the way to the middle of the box.
SHIFT_BLEND = 0.1


def shifted(controls: np.ndarray, shift: int, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The schedule moved by ``shift`` intervals (edge values repeated), pulled 10% towards the box middle.

    A bang-bang schedule sits at a vertex of the box, where the first-order
    conditions of the discretised problem can hold exactly (the switching
    functions have the right sign on every interval), so a projected-gradient
    method would not move from it; the pull keeps every start interior.
    """
    index = np.clip(np.arange(controls.shape[0]) - shift, 0, controls.shape[0] - 1)
    shifted: np.ndarray = (1 - SHIFT_BLEND) * controls[index] + SHIFT_BLEND * 0.5 * (lower + upper)
    return shifted


def solve(
    problem: Problem,
    method: str = "direct",
    *,
    transcription: str | type[Transcription] | None = None,
    guess: np.ndarray | None = None,
    multistart: bool = True,
    verbose: bool = False,
    announce: Callable[[str], None] | None = None,
) -> Result:
    """Solve a problem by the direct or the indirect method, from one or several starts.

    A ``horizon: stationary`` problem goes to :func:`solve_stationary` (``transcription`` does not apply).
    The starts are :func:`first_guesses`, then :func:`shifted_guesses` of the best of them, each solved by
    a :class:`StartSolver`, which also makes the Result of the best.

    Parameters
    ----------
    problem
        From :func:`popocp.load`.
    method
        A name in :data:`popocp.optimize.registry.METHODS`. ``"direct"``: the
        spec's transcription (``transcription.method``) and NLP solver
        (``solver.name``, Ipopt by default). ``"indirect"``: the paper's method,
        forward and adjoint sweeps with projected nonlinear conjugate gradient
        (:mod:`popocp.optimize.indirect`).
    transcription
        For the direct method: a registered transcription name or a class
        following :class:`popocp.optimize.direct.base.Transcription`; replaces
        the spec's ``transcription.method``.
    guess
        ``(K, C)`` initial controls; replaces the spec's guess and its random starts.
    multistart
        Run the spec's random and shifted starts (``multistart`` section); False: one start only.
    verbose
        Print the solver's iterations (Ipopt's log, or one line per NCG iteration).
    announce
        Called with a one-line message before each start (the CLI prints them).

    Returns
    -------
    Result
        The best of all starts by J^ε; ``result.starts`` holds every start with its own Solution.

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`~popocp.Problem` (a path: give ``popocp.load(path)``).
    ValueError
        For an unknown ``method``; a :class:`~popocp.errors.SpecError` for a ``guess`` that
        :meth:`Problem.checked_controls` refuses.
    """
    problem = checked_problem(problem, "solve()")
    if method not in registry.METHODS:
        raise ValueError(f"unknown method {method!r} (available: {', '.join(registry.METHODS)})")
    if problem.stationary:
        return solve_stationary(problem, method, guess=guess, multistart=multistart, verbose=verbose, announce=announce)
    clock = time.perf_counter()
    solver = StartSolver(problem, method, transcription=transcription, verbose=verbose, announce=announce)
    starts: list[Start] = []
    with _interruptible() as interrupted:
        for label, start in first_guesses(problem, guess, multistart):
            starts.append(solver.run(label, start))
            interrupted()
        for label, start in shifted_guesses(problem, starts, multistart):
            starts.append(solver.run(label, start))
            interrupted()
    return solver.result(starts, clock)


def first_guesses(
    problem: Problem, guess: np.ndarray | None = None, multistart: bool = True
) -> list[tuple[str, np.ndarray]]:
    """The starts that depend on no other: ``guess``, or :func:`starting_guesses` (the first only, without multistart).

    Returns
    -------
    list of (str, numpy.ndarray)
        ``(label, (K, C) controls)`` per start.
    """
    if guess is not None:
        return [("given guess", problem.checked_controls(guess, "guess"))]
    guesses = starting_guesses(problem)
    return guesses if multistart else guesses[:1]


def shifted_guesses(problem: Problem, starts: list[Start], multistart: bool = True) -> list[tuple[str, np.ndarray]]:
    """The spec's ``multistart.shifts``: the best of ``starts`` (the first guesses) moved by each (:func:`shifted`)."""
    if not multistart or not problem.multistart.shifts:
        return []
    best, model = _best(starts).solution.controls, problem.model
    return [
        (f"best shifted by {shift:+d} intervals", shifted(best, shift, model.control_lower, model.control_upper))
        for shift in problem.multistart.shifts
    ]


class StartSolver:
    """Solves the starts of a (time-dependent) problem one at a time, and makes the Result of the best.

    :func:`solve` runs every start on one; a sweep on a cluster runs each start as a task of its own, on a
    StartSolver built in the worker, and the Result in one more (:mod:`popocp.studies.tasks`). The numbers
    are the same either way: a start depends only on the problem and its initial controls.

    Parameters
    ----------
    problem, method, transcription, verbose, announce
        As :func:`solve`.
    """

    def __init__(
        self,
        problem: Problem,
        method: str = "direct",
        *,
        transcription: str | type[Transcription] | None = None,
        verbose: bool = False,
        announce: Callable[[str], None] | None = None,
    ):
        self.problem, self.method, self.announce = problem, method, announce
        self.reduced = reduced_problem(problem)
        self._run, self.name = _solver(problem, method, transcription, verbose)

    def run(self, label: str, start: np.ndarray) -> Start:
        """Solve from ``start`` ``(K, C)``; the :class:`Start` with its Solution and its J and J^ε."""
        if self.announce:
            self.announce(_start_line(self.problem, label, f"{self.method}/{self.name}"))
        try:
            solution = self._run(self.reduced, start)
        except SpecError as error:  # e.g. the NLP solver rejected an option: name the spec it came from
            if error.source != "<spec>":
                raise
            raise SpecError(error.reason, source=self.problem.source, path=error.path) from None
        point = self.reduced.at(solution.controls)
        return Start(label, point.J, point.J_eps, solution)

    def result(self, starts: list[Start], clock: float) -> Result:
        """The Result of the best of ``starts`` (in the order they were made): its densities, J, J_fine, audits.

        ``clock`` is the ``time.perf_counter()`` reading the Result's wall time counts from.
        """
        problem, reduced = self.problem, self.reduced
        winner = _best(starts)
        controls = winner.solution.controls
        evaluation = _evaluation(problem, reduced, controls)
        J_fine, fine_cells = fine_value(problem, controls)
        disc = reduced.discretization
        return _result(
            problem,
            disc,
            self.method,
            self.name,
            self.name,
            starts,
            winner,
            clock,
            t=np.linspace(0.0, problem.horizon, problem.intervals + 1),
            rho=evaluation.states.reshape(-1, problem.model.n_states, disc.grid.size).transpose(1, 0, 2),
            J=evaluation.J,
            J_eps=evaluation.J_eps,
            J_fine=J_fine,
            fine_cells=fine_cells,
            mass_out=evaluation.mass_out,
            min_density=evaluation.min_density,
            steps_per_interval=reduced.steps,
        )


def _result(
    problem: Problem,
    disc: Discretization,
    method: str,
    transcription: str,
    solver: str,
    starts: list[Start],
    winner: Start,
    clock: float,
    **fields: Any,
) -> Result:
    """The Result of the winning start: what every solve shares, plus ``fields`` (the densities, J, …).

    ``solver`` names what ran in the message; ``clock`` is when the solve began (its wall time ends here).
    """
    solution = winner.solution
    return Result(
        problem=problem,
        method=method,
        transcription=transcription,
        success=solution.success,
        status=solution.status,
        message=f"{solver}: {solution.status} after {solution.iterations} iterations (start '{winner.label}')",
        controls=solution.controls,
        x=disc.grid.axes[0].centers,
        y=cast("PlaneGrid", disc.grid).axes[1].centers if problem.dimension == 2 else None,
        multipliers=solution.multipliers,
        multipliers_source=solution.multipliers_source,
        starts=tuple(starts),
        winner=starts.index(winner),
        wall_time_s=time.perf_counter() - clock,
        **fields,
    )


def stationary_problem(problem: Problem, cells: int | tuple[int, ...] | None = None) -> StationaryProblem:
    """The stationary design of a ``horizon: stationary`` problem on the spec's grid (or on ``cells`` per axis)."""
    disc = problem.discretize(cells=cells)
    return StationaryProblem(disc, problem.objective.on(disc, problem.interval))


def solve_stationary(
    problem: Problem,
    method: str = "direct",
    *,
    guess: np.ndarray | None = None,
    multistart: bool = True,
    verbose: bool = False,
    announce: Callable[[str], None] | None = None,
) -> Result:
    """Solve a ``horizon: stationary`` problem (:mod:`popocp.optimize.stationary`) by Ipopt on the C controls.

    The arguments are those of :func:`solve`; only the direct method with an NLP solver that needs no
    stage structure applies, and the starts are the spec's guess and its random starts (a shift in time
    means nothing for constant controls). The Result holds one interval of length 1 whose two densities
    are both ρ* (it is invariant), the adjoint λ as multipliers, ``J_fine`` on the fine grid and
    ``stationary = {"gap": γ, "relaxation_time_h": 1/γ}``.

    Raises
    ------
    SpecError
        For the indirect method or a solver that needs stages, or where the chain is reducible
        (:class:`~popocp.optimize.stationary.ReducibleChain`).
    """
    nlp = check_stationary_method(problem, method)
    check_solver_options(problem, nlp)
    clock = time.perf_counter()
    stationary = stationary_problem(problem)
    given = None if guess is None else np.asarray(guess, dtype=float).reshape(1, -1)
    starts: list[Start] = []
    with _naming_the_controls(problem):
        for label, start in first_guesses(problem, given, multistart):
            if announce:
                announce(_start_line(problem, label, f"stationary/{nlp.label}"))
            solution = _timed(solve_stationary_nlp, stationary, start, nlp, problem.solver.options, verbose)
            point = stationary.at(solution.controls[0])
            starts.append(Start(label, point.J, point.J_eps, solution))
        winner = _best(starts)
        controls = winner.solution.controls
        point = stationary.at(controls[0])
        fine_J, fine_cells = fine_value(problem, controls)
        gap = point.gap
    disc = stationary.discretization
    return _result(
        problem,
        disc,
        method,
        STATIONARY,
        nlp.label,
        starts,
        winner,
        clock,
        t=np.array([0.0, problem.horizon]),
        rho=np.repeat(point.rho.reshape(problem.model.n_states, 1, disc.grid.size), 2, axis=1),
        J=point.J,
        J_eps=point.J_eps,
        J_fine=fine_J,
        fine_cells=fine_cells,
        mass_out=float(1.0 - stationary.volumes @ point.rho),
        min_density=float(np.min(point.rho)),
        steps_per_interval=0,
        stationary={"gap": gap, "relaxation_time_h": 1.0 / gap},
    )


def _start_line(problem: Problem, label: str, how: str) -> str:
    """What a start announces: its label, how it is solved and on which grid."""
    return f"start '{label}' ({how}, {problem.discretization.label} cells, {problem.discretization.scheme})"


def _best(starts: list[Start]) -> Start:
    """The start with the largest J^ε; a later one must beat it by more than 1e-9 relative (ties keep the first)."""
    best = starts[0]
    for start in starts[1:]:
        if start.J_eps > best.J_eps + 1e-9 * abs(best.J_eps):
            best = start
    return best


@contextlib.contextmanager
def _interruptible() -> Iterator[Callable[[], None]]:
    """Make Ctrl-C stop a solve even inside Ipopt; yields ``interrupted()``, to call after each start.

    CasADi catches the KeyboardInterrupt raised in its Python callbacks and
    ends Ipopt with ``NonIpopt_Exception_Thrown`` as if the start had failed.
    While Python's own SIGINT handler is installed (in the main thread), a
    handler that also records the interrupt replaces it, and ``interrupted()``
    raises KeyboardInterrupt when one was recorded.
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield lambda: None
        return
    seen = False

    def handler(signum: int, frame: FrameType | None) -> None:
        nonlocal seen
        seen = True
        signal.default_int_handler(signum, frame)

    def interrupted() -> None:
        if seen:
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _solver(
    problem: Problem, method: str, transcription: str | type[Transcription] | None, verbose: bool
) -> tuple[Callable[[ReducedProblem, np.ndarray], Solution], str]:
    """The solver of one start for ``method``, and its name for reports."""
    ncg = NCGOptions(**problem.solver.ncg)
    progress = _print_ncg_iteration if verbose else None
    if method == "indirect":
        return (lambda reduced, start: _timed(projected_ncg, reduced, start, ncg, progress)), "projected NCG"
    chosen = registry.transcription(transcription or problem.transcription.method)()
    nlp = registry.nlp_solver(problem.solver.name)
    if nlp.needs_stages and not chosen.provides_stages:
        raise SpecError(
            f"{nlp.label} needs the stage structure of an optimal control problem, which the "
            f"{chosen.name!r} transcription does not have (use transcription.method: multiple_shooting)",
            source=problem.source,
            path="solver.name",
        )
    check_solver_options(problem, nlp)
    presolve = problem.transcription.presolve
    user = problem.solver.options
    if presolve == "none":
        return (lambda reduced, start: _timed(chosen.solve, reduced, start, nlp, user, verbose), chosen.name)

    warm = presolve == "ncg-warm"
    options = {**WARM_START_IPOPT, **user} if warm else user
    limit = problem.transcription.presolve_max_iter
    basin = ncg if warm else dataclasses.replace(ncg, max_iter=min(ncg.max_iter, limit))

    def presolved(reduced: ReducedProblem, start: np.ndarray) -> Solution:
        guess = _timed(projected_ncg, reduced, start, basin, progress)
        return dataclasses.replace(_timed(chosen.solve, reduced, guess.controls, nlp, options, verbose), presolve=guess)

    return presolved, f"{chosen.name} ({'warm-started from the NCG presolve' if warm else 'NCG presolve'})"


def _timed(run: Callable[..., Solution], *arguments: Any) -> Solution:
    """``run(*arguments)`` with its wall time recorded in the Solution."""
    clock = time.perf_counter()
    solution = run(*arguments)
    return dataclasses.replace(solution, wall_time_s=time.perf_counter() - clock)


def _print_ncg_iteration(iteration: int, J: float, J_eps: float, projected_gradient: float) -> None:
    if iteration == 1:
        print(f"{'iter':>5} {'J':>14} {'J_eps':>14} {'|proj grad|':>12}")
    print(f"{iteration:5d} {J:14.10f} {J_eps:14.10f} {projected_gradient:12.3e}", flush=True)
