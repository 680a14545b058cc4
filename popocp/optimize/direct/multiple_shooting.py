"""Full-space multiple shooting: states at every interval boundary, RK4 interval map as constraints."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np

from popocp.discretize.operators import casadi_interval_map
from popocp.optimize.direct.base import NLPSolver, make_solver, run_solver, stage_structure, summarise
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.solution import Solution

#: MUMPS fill-reducing ordering METIS (5): measured 2.9× faster per iteration than the default choice on 100
#: cells (upwind3); on 30 cells the default was about 30% faster (benchmarks/RESULTS.md). Override with
#: ``solver.ipopt.mumps_pivot_order``.
MUMPS_ORDERING = 5


class MultipleShooting:
    """``min −J^ε`` over ``(u_k, ρ_{k+1})`` subject to ``ρ_{k+1} = Φ(ρ_k, u_k)``.

    The variables are ordered per interval as ``(u_k, ρ_{k+1})``, which is the
    stage order ``x_0 u_0 x_1 u_1 … x_K`` of an OCP solver such as fatrop with an
    empty stage-0 state (``ρ_0`` is data). For such a solver the stage sizes are
    given by hand, and the gap constraints are written ``ρ_{k+1} − Φ(ρ_k, u_k)``
    (the sign fatrop's interface checks); the multipliers are returned in
    Ipopt's convention for ``g_k = Φ(ρ_k, u_k) − ρ_{k+1}`` either way.
    """

    name = "multiple_shooting"
    provides_stages = True

    def solve(
        self, problem: ReducedProblem, guess: np.ndarray, solver: NLPSolver, options: Mapping[str, Any], verbose: bool
    ) -> Solution:
        disc = problem.discretization
        intervals, n_controls = guess.shape
        size = disc.size
        step = casadi_interval_map(problem.operators, problem.steps)
        variables = ca.MX.sym("w", n_controls + size, intervals)  # column k: (u_k, ρ_{k+1})
        controls, states = variables[:n_controls, :], variables[n_controls:, :]
        previous = ca.horzcat(ca.DM(disc.initial_state), states[:, :-1])
        defects = step.map(intervals)(previous, controls) - states
        objective = -problem.objective.casadi(states[:, -1], controls, ca.horzcat(ca.DM(disc.initial_state), states))
        nlp_options = solver.options(
            {"mumps_pivot_order": MUMPS_ORDERING, **options} if solver.name == "ipopt" else options, verbose
        )
        sign = 1.0
        if solver.needs_stages:  # x_{k+1} − F(x_k, u_k) = 0: the negated defects, and negated multipliers
            sign = -1.0
            nlp_options.update(stage_structure(intervals, size, n_controls))
        nlpsol = make_solver(
            "popocp_multiple_shooting",
            solver,
            {"x": ca.vec(variables), "f": objective, "g": sign * ca.vec(defects)},
            nlp_options,
        )
        lower = np.vstack([np.tile(disc.model.control_lower[:, None], intervals), np.full((size, intervals), -np.inf)])
        upper = np.vstack([np.tile(disc.model.control_upper[:, None], intervals), np.full((size, intervals), np.inf)])
        start = np.vstack([guess.T, problem.forward(guess)[1:].T])
        solution = run_solver(
            nlpsol, solver, x0=start.T.ravel(), lbx=lower.T.ravel(), ubx=upper.T.ravel(), lbg=0, ubg=0
        )
        optimum = np.asarray(solution["x"]).reshape(intervals, n_controls + size)
        result_controls = np.clip(optimum[:, :n_controls], disc.model.control_lower, disc.model.control_upper)
        multipliers = sign * np.asarray(solution["lam_g"]).reshape(intervals, size)
        status, success, iterations, stats = summarise(nlpsol, solver)
        return Solution(result_controls, status, success, iterations, multipliers, solver.name, stats)
