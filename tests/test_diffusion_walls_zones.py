"""The PDE numerics beyond the paper (issue #15): diffusion, boundary types and rates by position.

References: exact solutions of the heat and transport equations, the matrix exponential of
the semi-discrete system, an independent Fourier-space solution (tests/spectral.py), finite
differences and CasADi's automatic differentiation.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import yaml

import popocp
import popocp.cli
from popocp.discretize.diffusion import metzler_exponential, second_difference
from popocp.discretize.operators import casadi_interval_map
from popocp.optimize.solve import reduced_problem
from tests.spectral import spectral_terminal_value

ROOT = Path(__file__).resolve().parents[1]
PAPER = yaml.safe_load((ROOT / "problems" / "milutinovic_lima_2006.yaml").read_text())
PLANE = yaml.safe_load((ROOT / "problems" / "plane_gather.yaml").read_text())
SCHEDULE = np.loadtxt(ROOT / "problems" / "paper_fig3_schedule.csv", delimiter=",", skiprows=1)[:, 2:]


def paper(**changes) -> dict:
    """The paper's spec with top-level keys replaced and ``diffusion`` given to the moving states."""
    data = copy.deepcopy(PAPER)
    diffusion = changes.pop("diffusion", None)
    if diffusion is not None:
        for state in data["states"][:2]:
            state["diffusion"] = diffusion
    data.update(changes)
    return data


def two_states(velocity: float, diffusion: float, boundary: str, initial: str, length: float = 1.0) -> popocp.Problem:
    """Two states with the same velocity and diffusion, joined by a control: their sum obeys one PDE."""
    return popocp.build_problem(
        {
            "name": "two",
            "domain": {"x": [0, length], "boundary": boundary},
            "horizon": 1.0,
            "intervals": 4,
            "states": [
                {"name": "a", "velocity": velocity, "diffusion": diffusion, "initial": initial},
                {"name": "b", "velocity": velocity, "diffusion": diffusion, "weight": 1},
            ],
            "controls": [{"name": "u", "min": 0, "max": 1}],
            "transitions": [{"from": "a", "to": "b", "rate": "u"}],
            "discretization": {"cells": 16, "scheme": "upwind5"},
        }
    )


def total_density(problem: popocp.Problem, cells: int, controls: np.ndarray) -> tuple[np.ndarray, object]:
    reduced = reduced_problem(problem, cells=cells)
    final = reduced.forward(controls)[-1].reshape(2, -1)
    return final.sum(axis=0), reduced.discretization.grid


# --------------------------------------------------------------------------- diffusion


def test_pure_diffusion_on_a_ring_matches_the_heat_kernel_at_second_order():
    """ρ = 1 + a cos(2πx) + b sin(4πx) decays mode by mode: e^{−D(2πk)² t}; the scheme is second order."""
    diffusion, t = 0.02, 1.0
    problem = two_states(0.0, diffusion, "periodic", "1 + 0.5 * cos(2 * pi * x) + 0.3 * sin(4 * pi * x)")
    controls = np.full((4, 1), 0.7)
    errors = []
    for cells in (16, 32, 64):
        total, grid = total_density(problem, cells, controls)
        lo, hi = grid.edges[:-1], grid.edges[1:]
        decay1, decay2 = np.exp(-diffusion * (2 * np.pi) ** 2 * t), np.exp(-diffusion * (4 * np.pi) ** 2 * t)
        exact = (
            1
            + (
                0.5 * decay1 * (np.sin(2 * np.pi * hi) - np.sin(2 * np.pi * lo)) / (2 * np.pi)
                - 0.3 * decay2 * (np.cos(4 * np.pi * hi) - np.cos(4 * np.pi * lo)) / (4 * np.pi)
            )
            / grid.dx
        )
        errors.append(np.max(np.abs(total - exact)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 1.9) & (orders < 2.1)), (errors, orders)


def test_diffusion_on_reflecting_walls_conserves_mass_and_tends_to_uniform():
    problem = two_states(0.0, 0.05, "reflecting", "exp(-(x - 0.2)**2 / 0.005) / sqrt(0.005 * pi)", length=1.0)
    problem = problem.with_settings({"horizon": 40.0})
    reduced = reduced_problem(problem, cells=50)
    states = reduced.forward(np.full((4, 1), 0.3))
    masses = reduced.discretization.mass(states.reshape(states.shape[0], 2, -1)).sum(axis=1)
    assert np.max(np.abs(masses - masses[0])) <= 1e-12 * masses[0]
    final = states[-1].reshape(2, -1).sum(axis=0)
    assert np.min(states) >= 0.0
    # the slowest mode of the discrete Neumann Laplacian decays like e^{−D λ₁ t}, λ₁ = (2 sin(π/2M)/Δx)²
    grid = reduced.discretization.grid
    slowest = np.exp(-0.05 * (2 * np.sin(np.pi / (2 * grid.cells)) / grid.dx) ** 2 * 40.0)
    assert np.max(np.abs(final - masses[0])) <= 2 * slowest * np.max(np.abs(states[0].reshape(2, -1).sum(0)))


def test_the_stationary_density_on_reflecting_walls_is_proportional_to_one_over_d():
    """Itô noise: zero flux means D ρ constant, on the grid as in the continuum."""
    problem = two_states(0.0, "0.02 + 0.03 * x", "reflecting", "1", length=1.0).with_settings({"horizon": 200.0})
    reduced = reduced_problem(problem, cells=40)
    final = reduced.forward(np.full((4, 1), 0.3))[-1].reshape(2, -1).sum(axis=0)
    coefficient = reduced.discretization.diffusion_coefficients[0]
    product = coefficient * final
    assert np.max(np.abs(product - product.mean())) <= 1e-9 * product.mean()


def test_the_half_step_exponential_is_exact_non_negative_and_banded():
    for boundary in ("outflow", "reflecting", "periodic"):
        operator = second_difference(60, 0.1, boundary) @ np.diag(np.linspace(0.01, 0.05, 60))
        exact = scipy.linalg.expm(0.1 * operator)
        computed = metzler_exponential(operator, 0.1)
        assert np.all(computed.data >= 0)
        assert np.max(np.abs(computed.toarray() - exact)) <= 1e-14
        assert computed.nnz < 60 * 60 / 2  # the tails below 1e-18 are dropped


def test_stiff_diffusion_needs_no_more_steps():
    """D = 0.05 on 400 cells would need ~10× the RK4 steps explicitly; the exact half steps need none more."""
    steps = [reduced_problem(popocp.build_problem(paper(diffusion=d)), cells=400).steps for d in (0, 0.05)]
    assert steps[1] == steps[0]


def test_noisy_paper_problem_agrees_with_the_spectral_solution():
    """J_fine with D = 0.01 against the Fourier-space solution (independent: no cells, no splitting)."""
    problem = popocp.build_problem(paper(diffusion=0.01))
    fine = reduced_problem(problem, cells=problem.discretization.fine_shape)
    J_fine = fine.at(SCHEDULE).J
    model = problem.model
    reference = spectral_terminal_value(
        lambda u: model.switching_matrix(u)[0],
        [-0.5, 0.25, 0.0],
        [0.01, 0.01, 0.0],
        SCHEDULE,
        problem.interval,
        model.initial_densities,
        [problem.field(s.weight) for s in problem.states],
        (-5.0, 10.0),
        4096,
    )
    assert abs(J_fine - reference) <= 1e-3 * reference
    coarse = reduced_problem(problem).at(SCHEDULE).J
    assert abs(J_fine - reference) < abs(coarse - reference)  # the finer grid is closer


# --------------------------------------------------------------------------- walls and rings


def test_periodic_transport_returns_after_one_turn_at_high_order():
    problem = two_states(1.0, 0.0, "periodic", "1 + sin(2 * pi * x)")
    errors = []
    for cells in (16, 32):
        total, grid = total_density(problem, cells, np.full((4, 1), 0.5))
        exact = 1 + (np.cos(2 * np.pi * grid.edges[:-1]) - np.cos(2 * np.pi * grid.edges[1:])) / (2 * np.pi * grid.dx)
        errors.append(np.max(np.abs(total - exact)))
    assert np.log2(errors[0] / errors[1]) > 3.5, errors


def test_reflecting_walls_keep_the_robots_that_pile_against_them():
    """Everyone drives left into the wall: no mass leaves, and the pile keeps the density ≥ −1e-6.

    Away from the wall the unlimited upwind5 scheme undershoots at the tail of the moving blob,
    by as much as with outflow ends: the wall adds nothing to it.
    """
    controls = np.zeros((100, 3))
    controls[:, 0] = 2.0  # robots switch to "left" and stay there: at 0.5 × 3 h, most reach the wall at x = 1
    runs = {}
    for boundary in ("reflecting", "outflow"):
        reduced = reduced_problem(popocp.build_problem(paper(domain={"x": [1, 5], "boundary": boundary})))
        runs[boundary] = reduced.forward(controls).reshape(101, 3, -1)
    states, grid = runs["reflecting"], reduced.discretization.grid
    masses = states.sum(axis=(1, 2)) * grid.dx
    assert np.max(np.abs(masses - masses[0])) <= 1e-10
    assert np.min(states[:, :, :10]) >= -1e-6  # the pile and its neighbourhood (x < 1.3)
    assert np.min(states) == np.min(runs["outflow"])
    lost = masses[0] - runs["outflow"].sum(axis=(1, 2))[-1] * grid.dx  # what outflow ends let go
    assert lost > 0.1
    assert states[-1, 0, 0] * grid.dx >= lost  # the wall keeps it, in its cell


def test_functional_weights_integrate_constants_exactly_on_walls_and_rings():
    problem = popocp.build_problem(paper())
    grid = problem.grid(64)
    weight = problem.field(problem.states[2].weight)
    exact = scipy.integrate.quad(weight, 1.25, 2.25, points=[1.75], epsabs=1e-13)[0]
    for boundary in ("reflecting", "periodic"):
        omega = grid.functional_weights(lambda x: 1.0 + 0 * x + weight(x), (boundary,))
        assert abs(omega.sum() - (5.0 + exact)) <= 1e-12


# --------------------------------------------------------------------------- rates by position


def zoned(data: dict) -> dict:
    data = copy.deepcopy(data)
    data["controls"][2]["zones"] = {"target": "1.25 < x < 2.25", "elsewhere": "not (1.25 < x < 2.25)"}
    return data


@pytest.mark.parametrize("diffusion", [None, 0.01])
def test_zones_with_one_value_reproduce_the_broadcast(diffusion):
    broadcast = reduced_problem(popocp.build_problem(paper(diffusion=diffusion)))
    zones = reduced_problem(popocp.build_problem(zoned(paper(diffusion=diffusion))))
    u = np.random.default_rng(4).uniform(0, 2, (100, 3))
    u_zones = np.column_stack([u, u[:, 2]])
    one, two = broadcast.at(u), zones.at(u_zones)
    assert abs(one.J - two.J) <= 1e-12
    g1 = broadcast.switching_integrals(u, one.states, one.costates)
    g2 = zones.switching_integrals(u_zones, two.states, two.costates)
    assert np.max(np.abs(g1[:, :2] - g2[:, :2])) <= 1e-12
    assert np.max(np.abs(g1[:, 2] - g2[:, 2] - g2[:, 3])) <= 1e-12  # ∂/∂u3 = Σ_zones ∂/∂u3@zone


def casadi_derivatives(reduced, controls):
    import casadi as ca

    steps, intervals = reduced.steps, reduced.intervals
    interval_map = casadi_interval_map(reduced.operators, steps)
    u = ca.MX.sym("u", intervals, controls.shape[1])  # MX: its symbolic Hessian builds in half SX's time
    rho = ca.DM(reduced.discretization.initial_state)
    for k in range(intervals):
        rho = interval_map(rho, u[k, :].T)
    value = reduced.objective.casadi(rho, ca.vec(u))
    function = ca.Function("d", [u], [value, ca.gradient(value, u), ca.hessian(value, ca.vec(u))[0]])
    J, gradient, hessian = (np.array(v) for v in function(controls))
    order = np.arange(controls.size).reshape(controls.shape[1], intervals).T.ravel()  # CasADi's vec is column-major
    return J.item(), gradient, hessian[np.ix_(order, order)]


def plane_with_everything() -> popocp.Problem:
    data = copy.deepcopy(PLANE)
    data["domain"]["boundary"] = {"x": "reflecting", "y": "periodic"}
    for state in data["states"][:4]:
        state["diffusion"] = "0.1 + 0.05 * sin(x)"
    data["controls"][4]["zones"] = {"west": "x < 5", "east": "x >= 5"}
    data["transitions"][0]["where"] = "1 + 0.5 * cos(y)"
    # a short horizon, so that 3 RK4 steps per interval are stable (the exit rates reach 4.4 per unit time)
    return popocp.build_problem(data).with_settings(
        {"discretization.cells": 6, "intervals": 4, "horizon": 4.0, "transcription.steps_per_interval": 3}
    )


@pytest.mark.parametrize("case", ["interval", "plane"])
def test_derivatives_with_zones_diffusion_and_walls_match_casadi_and_pass_the_taylor_test(case):
    if case == "interval":
        problem = popocp.build_problem(
            zoned(paper(diffusion="0.005 + 0.002 * x", domain={"x": [0, 5], "boundary": "reflecting"}))
        )
        problem = problem.with_settings(
            {"discretization.cells": 24, "intervals": 8, "transcription.steps_per_interval": 2}
        )
    else:
        problem = plane_with_everything()
    reduced = reduced_problem(problem)
    rng = np.random.default_rng(7)
    u = rng.uniform(0.2, 0.8, (reduced.intervals, len(problem.controls))) * problem.model.control_upper
    point = reduced.at(u)
    J, gradient, hessian = casadi_derivatives(reduced, u)
    assert abs(point.J_eps - J) <= 1e-12 * abs(J)
    assert np.max(np.abs(point.gradient - gradient)) <= 1e-8 * np.max(np.abs(gradient))
    ours = point.hessian()
    assert np.max(np.abs(ours - hessian)) <= 1e-8 * np.max(np.abs(hessian))
    direction = rng.normal(size=u.shape)
    remainders = []
    for step in (1e-2, 5e-3):
        change = reduced.at(u + step * direction).J_eps - point.J_eps
        remainders.append(
            abs(
                change
                - step * np.sum(point.gradient * direction)
                - 0.5 * step**2 * direction.ravel() @ ours @ direction.ravel()
            )
        )
    assert np.log2(remainders[0] / remainders[1]) > 2.7  # third order: the Hessian is the exact one


def test_rates_by_position_match_the_matrix_exponential_of_the_semi_discrete_system():
    """Across an interval the step converges to exp(ΔT (A(u) + L)) at the order of RK4 and Strang."""
    problem = popocp.build_problem(zoned(paper(diffusion=0.01))).with_settings(
        {"discretization.cells": 32, "intervals": 4}
    )
    u = np.array([[0.3, 1.2, 0.5, 1.7]] * 4)
    disc = reduced_problem(problem).discretization
    operator = (disc.transport + disc.diffusion).toarray()
    switching = problem.model.switching_matrix(u[0])
    for group, profile in enumerate(disc.profiles):
        operator += np.kron(switching[group], np.diag(profile))
    exact = scipy.linalg.expm(problem.interval * operator) @ disc.initial_state
    errors = []
    for steps in (4, 8):
        reduced = dataclasses.replace(reduced_problem(problem), steps=steps)
        errors.append(np.max(np.abs(reduced.forward(u)[1] - exact)))
    assert np.log2(errors[0] / errors[1]) > 1.8, errors  # second order: the Strang splitting


# --------------------------------------------------------------------------- limits


@pytest.mark.parametrize(
    ("settings", "key", "words"),
    [
        (["states[0].diffusion=1e6"], "states[0].diffusion", "exact half step of the diffusion"),
        (
            ["states[0].diffusion=0.01*(abs(sin(pi*x*256/5)) < 1e-9) - 0.001", "intervals=10"],
            "states[0].diffusion",
            "cell averages must be >= 0 on the 128-cell grid",
        ),
        (
            ["transitions[4].where=2*(abs(sin(pi*x*256/5)) < 1e-9) - 1", "intervals=10"],
            "transitions[4].where",
            "cell averages must be >= 0 on the 128-cell grid",
        ),
        (["transitions[4].where=1e9"], "transitions[4].where", "the largest rate out of a state, 2e+09"),
    ],
)
def test_noise_and_profiles_the_samples_miss_are_refused_on_the_grid(settings, key, words, tmp_path, capsys):
    """Negative values between the spec's samples, or noise too strong for the exact half step: exit 2, one line."""
    code = popocp.cli.main(
        [
            "solve",
            str(ROOT / "problems" / "milutinovic_lima_2006.yaml"),
            *[part for s in settings for part in ("--set", s)],
            "-o",
            str(tmp_path / "out"),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and f"{key}: " in err and words in err
    assert not (tmp_path / "out").exists()


def test_zero_diffusion_is_no_noise():
    problem = popocp.build_problem(paper(diffusion=0))
    assert problem.model.diffusions == () and all(s.diffusion is None for s in problem.states)


def test_zones_that_cover_only_the_spec_samples_are_refused_on_the_grid():
    """Zones that the 4097 samples accept but whose cell averages do not sum to 1: the PDE would lose the rate."""
    data = copy.deepcopy(PAPER)
    data["controls"][2]["zones"] = {"a": "(abs(sin(pi*x*4096/5)) < 1e-9)", "b": "0"}
    problem = popocp.build_problem(data, "s.yaml")
    with pytest.raises(popocp.SpecError, match=r"controls\[2\]\.zones: the zones' cell averages sum to 0 in cell"):
        reduced_problem(problem)
