"""Full-space multiple shooting: states at every interval boundary, RK4 interval map as constraints."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np

from popocp.optimize.direct.base import ipopt_options, make_solver, summarise
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.solution import Solution

#: MUMPS fill-reducing ordering METIS (5): measured 2.9× faster per iteration than the default choice on 100
#: cells (upwind3); on 30 cells the default was about 30% faster (benchmarks/RESULTS.md). Override with
#: ``solver.ipopt.mumps_pivot_order``.
MUMPS_ORDERING = 5


class MultipleShooting:
    """``min −J^ε`` over ``(u_k, ρ_{k+1})`` subject to ``ρ_{k+1} = Φ(ρ_k, u_k)``."""

    name = "multiple_shooting"

    def solve(self, problem: ReducedProblem, guess: np.ndarray, ipopt_user: Mapping[str, Any],
              verbose: bool) -> Solution:
        disc = problem.discretization
        intervals, n_controls = guess.shape
        size = disc.size
        step = disc.casadi_rk4(problem.interval, problem.steps)
        variables = ca.MX.sym("w", n_controls + size, intervals)  # column k: (u_k, ρ_{k+1})
        controls, states = variables[:n_controls, :], variables[n_controls:, :]
        previous = ca.horzcat(ca.DM(disc.initial_state), states[:, :-1])
        defects = step.map(intervals)(previous, controls) - states
        objective = (-ca.dot(ca.DM(disc.terminal_weights), states[:, -1])
                     + problem.epsilon * problem.interval * ca.sumsqr(controls))
        options = ipopt_options({"mumps_pivot_order": MUMPS_ORDERING, **ipopt_user}, verbose)
        solver = make_solver("popocp_multiple_shooting",
                             {"x": ca.vec(variables), "f": objective, "g": ca.vec(defects)}, options)
        lower = np.vstack([np.tile(disc.model.control_lower[:, None], intervals), np.full((size, intervals), -np.inf)])
        upper = np.vstack([np.tile(disc.model.control_upper[:, None], intervals), np.full((size, intervals), np.inf)])
        start = np.vstack([guess.T, problem.forward(guess)[1:].T])
        solution = solver(x0=start.T.ravel(), lbx=lower.T.ravel(), ubx=upper.T.ravel(), lbg=0, ubg=0)
        optimum = np.asarray(solution["x"]).reshape(intervals, n_controls + size)
        result_controls = np.clip(optimum[:, :n_controls], disc.model.control_lower, disc.model.control_upper)
        multipliers = np.asarray(solution["lam_g"]).reshape(intervals, size)
        status, success, iterations, stats = summarise(solver)
        return Solution(result_controls, status, success, iterations, multipliers, "ipopt", stats)
