"""Monte Carlo robots against exact references: shifts, matrix exponentials, the PDE, N^(-1/2)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg

import popocp
from popocp.analysis.agents import simulate
from popocp.cli import main

from .conftest import PAPER_SPEC, two_state_problem


@pytest.fixture(scope="module")
def paper_optimum():
    return popocp.solve(popocp.load(PAPER_SPEC, ["discretization.cells=50", "multistart.shifts=[]"]), "indirect")


def test_empirical_J_covers_the_fine_pde_value(paper_optimum):
    run = simulate(paper_optimum, robots=20_000, seed=3)
    low, high = run.confidence_interval(0.95)
    assert low <= run.J_fine <= high
    assert run.lost == 0
    assert run.summary()["J_fine_in_ci95"]


def test_same_seed_same_robots(paper_optimum):
    a = simulate(paper_optimum, robots=2_000, seed=7)
    b = simulate(paper_optimum, robots=2_000, seed=7)
    assert a.J_mc == b.J_mc
    np.testing.assert_array_equal(a.final_positions, b.final_positions)
    assert simulate(paper_optimum, robots=2_000, seed=8).J_mc != a.J_mc


def test_with_all_rates_zero_positions_are_exact_shifts():
    problem = two_state_problem(va=0.5, cells=40)
    zero = np.zeros((problem.intervals, 2))
    final = simulate(problem, zero, robots=5_000, seed=1).final_positions  # horizon 1: moves 0.5
    no_time = problem.with_settings({"horizon": 1e-9})
    initial = simulate(no_time, np.zeros((no_time.intervals, 2)), robots=5_000, seed=1).final_positions
    np.testing.assert_allclose(final - initial, 0.5 * problem.horizon, atol=1e-9)


def test_with_zero_velocities_occupations_follow_the_matrix_exponential():
    problem = two_state_problem(va=0.0, vb=0.0, cells=20)
    rng = np.random.default_rng(2)
    controls = rng.uniform(0, 1, size=(problem.intervals, 2))
    robots = 200_000
    run = simulate(problem, controls, robots=robots, seed=4)
    probability = np.array([1.0, 0.0])
    for u in controls:
        probability = scipy.linalg.expm(problem.model.switching_matrix(u)[0] * problem.interval) @ probability
    observed = np.bincount(run.final_states, minlength=2) / robots
    sigma = np.sqrt(probability * (1 - probability) / robots)
    assert np.all(np.abs(observed - probability) < 4 * sigma)


def test_histogram_error_falls_like_one_over_root_n(paper_optimum):
    sizes = np.array([1_000, 10_000, 100_000])
    errors = [np.mean([s.l1.sum() for s in simulate(paper_optimum, robots=int(n), seed=5).snapshots]) for n in sizes]
    slope = np.polyfit(np.log(sizes), np.log(errors), 1)[0]
    assert -0.65 < slope < -0.35, (errors, slope)


def test_x_dependent_velocity_needs_a_chosen_step():
    problem = two_state_problem(va="0.2 + 0.1*x", cells=40)
    controls = np.zeros((problem.intervals, 2))
    with pytest.raises(ValueError, match="dt"):
        simulate(problem, controls, robots=100)
    run = simulate(problem, controls, robots=2_000, seed=1, dt=0.01)
    start = simulate(
        problem.with_settings({"horizon": 1e-9}), np.zeros((problem.intervals, 2)), robots=2_000, seed=1, dt=0.01
    ).final_positions
    # dx/dt = 0.2 + 0.1 x  ⇒  x(T) = (x0 + 2) e^{0.1 T} − 2; RK4 with dt = 0.01 is exact to ~1e-12 here
    np.testing.assert_allclose(run.final_positions, (start + 2) * np.exp(0.1 * problem.horizon) - 2, rtol=1e-9)


def test_robots_leaving_the_domain_are_counted():
    problem = two_state_problem(va=2.0, cells=40).with_settings({"horizon": 2.0})
    run = simulate(problem, np.zeros((problem.intervals, 2)), robots=5_000, seed=1)
    assert run.lost == 5_000 and run.J_mc == 0.0


def test_cli_simulate_writes_json_and_figure(tmp_path, paper_optimum):
    directory = paper_optimum.save(tmp_path / "run", figures=False)
    assert main(["simulate", str(directory), "--robots", "5000", "--seed", "2"]) == 0
    summary = json.loads((directory / "simulate.json").read_text())
    assert summary["robots"] == 5000 and len(summary["snapshots"]) == 5
    assert (directory / "simulate.png").exists()
    spec = json.loads((directory / "summary.json").read_text())["spec_sha256"]
    assert summary["spec_sha256"] == spec and summary["settings"] == []
    assert main(["simulate", str(directory), "--robots", "0"]) == 2
    # with --set, the problem simulated is not the result's, and simulate.json says which it was
    assert main(["simulate", str(directory), "--robots", "1000", "--set", "parameters.k1=0.3"]) == 0
    changed = json.loads((directory / "simulate.json").read_text())
    assert changed["settings"] == ["parameters.k1=0.3"] and changed["spec_sha256"] != spec


@pytest.mark.parametrize("keywords", [{"robots": 1.5}, {"robots": "100"}, {"seed": 0.5}, {"robots": True}])
def test_robots_and_seed_of_the_wrong_type_are_refused(keywords):
    problem = two_state_problem(cells=10, intervals=4)
    with pytest.raises(TypeError, match="must be a whole number"):
        popocp.simulate(problem, problem.default_guess(), **keywords)
