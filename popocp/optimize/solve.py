"""``solve``: discretise, transcribe, run Ipopt from one or several starts, and evaluate the winner."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from popocp.optimize.direct import TRANSCRIPTIONS
from popocp.errors import SpecError
from popocp.optimize.indirect import NCGOptions, projected_ncg
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.result import Result, Start
from popocp.optimize.solution import Solution
from popocp.spec.problem import Problem

METHODS = ("direct", "indirect")
"""``direct``: Ipopt on the spec's transcription; ``indirect``: the paper's adjoint method (projected NCG)."""


@dataclass(frozen=True)
class Evaluation:
    """J, J^ε, densities and audits of one control on one grid."""

    J: float
    J_eps: float
    states: np.ndarray
    mass_out: float
    min_density: float


def reduced_problem(problem: Problem, cells: int | tuple[int, ...] | None = None) -> ReducedProblem:
    """The discretised problem on the spec's grid (or with ``cells`` cells per axis)."""
    disc = problem.discretize(cells=cells)
    if problem.steps_per_interval is not None and cells is None:
        steps = problem.steps_per_interval
    else:
        steps = disc.rk4_steps(problem.interval)
    return ReducedProblem(disc, problem.intervals, problem.horizon, problem.epsilon, steps)


def evaluate(reduced: ReducedProblem, controls: np.ndarray) -> Evaluation:
    """Simulate ``controls`` and audit the densities (mass that left the domain, undershoot)."""
    states = reduced.forward(controls)
    disc = reduced.discretization
    mass = disc.mass(states)
    J = reduced.terminal_value(states)
    return Evaluation(J, J - reduced.penalty(controls), states, float(mass[0] - mass[-1]), float(np.min(states)))


def fine_value(problem: Problem, controls: np.ndarray) -> tuple[float, int]:
    """J of ``controls`` re-simulated on a grid ``fine_factor`` times finer per axis; returns ``(J_fine, cells)``."""
    fine = reduced_problem(problem, cells=problem.refined_shape(problem.fine_factor))
    return evaluate(fine, controls).J, fine.discretization.grid.size


def starting_guesses(problem: Problem) -> list[tuple[str, np.ndarray]]:
    """The spec's guess (or controls CSV) and ``multistart.random`` uniform random guesses."""
    guesses = [("controls csv" if problem.initial_guess is not None else "spec guess", problem.default_guess())]
    rng = np.random.default_rng(problem.seed)
    lower, upper = problem.model.control_lower, problem.model.control_upper
    for i in range(problem.multistart_random):
        guesses.append((f"random {i + 1} (seed {problem.seed})",
                        rng.uniform(lower, upper, size=(problem.intervals, len(problem.controls)))))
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
    return (1 - SHIFT_BLEND) * controls[index] + SHIFT_BLEND * 0.5 * (lower + upper)


def solve(
    problem: Problem,
    method: str = "direct",
    *,
    guess: np.ndarray | None = None,
    multistart: bool = True,
    verbose: bool = False,
    announce: Callable[[str], None] | None = None,
) -> Result:
    """Solve a problem by the direct or the indirect method, from one or several starts.

    Parameters
    ----------
    problem
        From :func:`popocp.load`.
    method
        ``"direct"``: the spec's transcription (``transcription.method``) and
        Ipopt. ``"indirect"``: the paper's method, forward and adjoint sweeps
        with projected nonlinear conjugate gradient (:mod:`popocp.optimize.indirect`).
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
        The best of all starts by J^ε; ``result.starts`` lists every start.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (available: {', '.join(METHODS)})")
    clock = time.perf_counter()
    reduced = reduced_problem(problem)
    run_solver, name = _solver(problem, method, verbose)
    guesses = [("given guess", np.asarray(guess, dtype=float))] if guess is not None else starting_guesses(problem)
    guesses = guesses if multistart else guesses[:1]
    starts: list[Start] = []
    best = None

    def run(label: str, start: np.ndarray) -> None:
        nonlocal best
        if announce:
            announce(f"start '{label}' ({method}/{name}, {problem.grid_label(problem.grid_shape)} cells, "
                     f"{problem.scheme})")
        solution = run_solver(reduced, start)
        evaluation = evaluate(reduced, solution.controls)
        starts.append(Start(label, evaluation.J_eps, solution.status, solution.iterations))
        if best is None or evaluation.J_eps > best[2].J_eps + 1e-9 * abs(best[2].J_eps):  # ties keep the first
            best = (label, solution, evaluation)

    try:
        for label, start in guesses:
            run(label, start)
        first_best = best[1].controls
        model = problem.model
        for shift in problem.multistart_shifts if multistart else ():
            run(f"best shifted by {shift:+d} intervals",
                shifted(first_best, shift, model.control_lower, model.control_upper))
    except SpecError as error:  # e.g. Ipopt rejected an option: name the spec it came from
        if error.source != "<spec>":
            raise
        raise SpecError(error.reason, source=problem.source, path=error.path) from None
    label, solution, evaluation = best
    J_fine, fine_cells = fine_value(problem, solution.controls)
    disc = reduced.discretization
    n_states, cells = problem.model.n_states, disc.grid.size
    return Result(
        problem=problem,
        method=method,
        transcription=name,
        success=solution.success,
        status=solution.status,
        message=f"{name}: {solution.status} after {solution.iterations} iterations (start '{label}')",
        controls=solution.controls,
        x=disc.grid.axes[0].centers,
        y=disc.grid.axes[1].centers if problem.dimension == 2 else None,
        t=np.linspace(0.0, problem.horizon, problem.intervals + 1),
        rho=evaluation.states.reshape(-1, n_states, cells).transpose(1, 0, 2),
        J=evaluation.J,
        J_eps=evaluation.J_eps,
        J_fine=J_fine,
        fine_cells=fine_cells,
        iterations=sum(s.iterations for s in starts),
        wall_time_s=time.perf_counter() - clock,
        mass_out=evaluation.mass_out,
        min_density=evaluation.min_density,
        steps_per_interval=reduced.steps,
        multipliers=solution.multipliers,
        multipliers_source=solution.multipliers_source,
        starts=tuple(starts),
        winner=label,
        cost_history=solution.cost_history,
    )


def _solver(problem: Problem, method: str, verbose: bool) -> tuple[Callable[[ReducedProblem, np.ndarray], Solution], str]:
    """The solver of one start for ``method``, and its name for reports."""
    options = NCGOptions(**problem.ncg_options)
    progress = _print_ncg_iteration if verbose else None
    if method == "indirect":
        return (lambda reduced, start: projected_ncg(reduced, start, options, progress)), "projected NCG"
    transcription = TRANSCRIPTIONS[problem.transcription]()
    if problem.presolve == "none":
        return (lambda reduced, start: transcription.solve(reduced, start, problem.ipopt_options, verbose),
                transcription.name)

    warm = problem.presolve == "ncg-warm"
    ipopt = {**WARM_START_IPOPT, **problem.ipopt_options} if warm else problem.ipopt_options

    def presolved(reduced: ReducedProblem, start: np.ndarray) -> Solution:
        guess = projected_ncg(reduced, start, options, progress)
        solution = transcription.solve(reduced, guess.controls, ipopt, verbose)
        return dataclasses.replace(solution, stats={**solution.stats, "presolve_iterations": guess.iterations,
                                                    "presolve_J_eps": float(guess.cost_history[-1, 1])})

    return presolved, f"{transcription.name} ({'warm-started from the NCG presolve' if warm else 'NCG presolve'})"


def _print_ncg_iteration(iteration: int, J: float, J_eps: float, projected_gradient: float) -> None:
    if iteration == 1:
        print(f"{'iter':>5} {'J':>14} {'J_eps':>14} {'|proj grad|':>12}")
    print(f"{iteration:5d} {J:14.10f} {J_eps:14.10f} {projected_gradient:12.3e}", flush=True)
