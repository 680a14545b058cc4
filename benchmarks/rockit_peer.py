"""The paper's problem written as a rockit OCP on exactly popocp's discretised model (benchmark only).

Same cells, scheme, RK4 steps per interval, intervals, ε and initial guess as
popocp: the method-of-lines matrices come from popocp, the transcription,
derivatives and Ipopt call from rockit (``MultipleShooting`` with its 'rk'
integrator, i.e. classical RK4).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np


def solve_with_rockit(problem, ipopt: dict | None = None) -> dict:
    """Build and solve the OCP; returns timings, iterations and J^ε."""
    import scipy.sparse as sp
    from rockit import MultipleShooting, Ocp

    from popocp.optimize.solve import reduced_problem

    clock = time.perf_counter()
    reduced = reduced_problem(problem)
    disc = reduced.discretization
    identity = sp.identity(disc.grid.size)  # A(u) = T + (F_0 + Σ_c u_c G_c) ⊗ I, assembled for rockit
    constant, per_control = disc.model.switching_matrices  # the paper's broadcast: one profile group
    a0 = disc.transport + sp.kron(constant[0], identity)
    controls = [sp.kron(g, identity) for g in per_control[:, 0]]
    ocp = Ocp(T=problem.horizon)
    rho = ocp.state(disc.size)
    u = ocp.control(problem.model.n_controls)
    rhs = ca.mtimes(ca.DM(a0), rho)
    for c, b in enumerate(controls):
        rhs += u[c] * ca.mtimes(ca.DM(b), rho)
    ocp.set_der(rho, rhs)
    ocp.subject_to(ocp.at_t0(rho) == disc.initial_state)
    for c, control in enumerate(problem.controls):
        ocp.subject_to(control.lower <= (u[c] <= control.upper))
    ocp.add_objective(-ca.dot(ca.DM(reduced.objective.terminal[0].omega), ocp.at_tf(rho)))
    ocp.add_objective(problem.objective.epsilon * ocp.integral(ca.sumsqr(u)))
    ocp.set_initial(u, problem.default_guess()[0])
    ocp.solver(
        "ipopt",
        {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": 1e-10,
            "ipopt.max_iter": 500,
            "ipopt.mu_strategy": "adaptive",
            **(ipopt or {}),
        },
    )
    ocp.method(MultipleShooting(N=problem.intervals, M=reduced.steps, intg="rk"))
    ocp._transcribe()
    build = time.perf_counter() - clock
    clock = time.perf_counter()
    try:
        solution = ocp.solve()
        stats = solution.stats
    except RuntimeError:  # rockit raises when Ipopt does not converge; keep what it reached
        solution = ocp.non_converged_solution
        stats = solution.stats
    solve = time.perf_counter() - clock
    _, values = solution.sample(u, grid="control")
    controls_found = np.asarray(values)[:-1]
    return {
        "build_s": build,
        "solve_s": solve,
        "iterations": int(stats["iter_count"]),
        "status": str(stats["return_status"]),
        "J_eps": float(reduced.objective_value(controls_found)),
    }
