"""Monte Carlo robots against exact references: shifts, matrix exponentials, the PDE, N^(-1/2)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import scipy.linalg
import scipy.stats
import yaml

import popocp
from popocp.analysis.agents import simulate
from popocp.cli import main
from popocp.errors import SpecError
from popocp.spec.problem import SpecWarning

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


@pytest.mark.parametrize("bins", [0, -3, 2.5, "16", True, (16, 16), [[4]]])
def test_bins_must_be_one_positive_whole_number_on_an_interval(bins):
    problem = two_state_problem(cells=10, intervals=4)
    with pytest.raises(ValueError, match=r"^bins must be a positive integer \(got "):
        simulate(problem, problem.default_guess(), robots=10, bins=bins)


def test_bins_beyond_the_limit_are_refused_before_anything_is_allocated():
    """bins=10**9 allocated 7.45 GiB of bin edges (a MemoryError) before any check."""
    import tracemalloc

    from popocp.spec.limits import MAX_HISTOGRAM_BINS

    problem = two_state_problem(cells=10, intervals=4)
    tracemalloc.start()
    try:
        with pytest.raises(ValueError) as caught:
            simulate(problem, problem.default_guess(), robots=10, bins=10**9)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(caught.value) == (
        f"bins = 1000000000 make 1,000,000,000 histogram bins, more than {MAX_HISTOGRAM_BINS:,} (the limit): "
        "choose fewer"
    )
    assert peak < 10_000_000
    with pytest.raises(ValueError, match="the limit"):
        simulate(problem, problem.default_guess(), robots=10, bins=MAX_HISTOGRAM_BINS + 1)
    run = simulate(problem, problem.default_guess(), robots=10, bins=np.int64(7))
    assert run.snapshots[0].histogram.shape == (2, 7)


def few_robots(robots: int) -> popocp.AgentSimulation:
    """A run of a few robots whose terminal values differ: all jump to b, whose weight varies along x, at random
    times (a → b at the largest rate, never back)."""
    problem = two_state_problem(cells=20)
    run = simulate(problem, np.tile([2.0, 0.0], (problem.intervals, 1)), robots=robots, seed=2)
    assert run.standard_error > 0
    return run


@pytest.mark.parametrize("robots", [2, 3, 5])
def test_a_few_robots_get_students_t_intervals(robots):
    """The intervals used the normal 1.96 and 2.576 for any N: with 2 robots 6.5 and 25 times too narrow."""
    run = few_robots(robots)
    summary = run.summary()
    for level, key in ((0.95, "ci95"), (0.99, "ci99")):
        half = scipy.stats.t.ppf(0.5 + level / 2, robots - 1) * run.standard_error
        np.testing.assert_allclose(run.confidence_interval(level), [run.J_mc - half, run.J_mc + half], rtol=1e-12)
        np.testing.assert_allclose(summary[key], [run.J_mc - half, run.J_mc + half], rtol=1e-12)
    half95 = scipy.stats.t.ppf(0.975, robots - 1) * run.standard_error
    assert f"J (robots)   {run.J_mc:.6f} ± {half95:.6f}  (95%" in run.text()


def test_many_robots_get_the_normal_intervals_within_a_thousandth():
    run = simulate(two_state_problem(cells=20), two_state_problem(cells=20).default_guess(), robots=20_000, seed=1)
    for level in (0.95, 0.99):
        low, high = run.confidence_interval(level)
        z = scipy.stats.norm.ppf(0.5 + level / 2)
        assert (high - low) / 2 == pytest.approx(z * run.standard_error, rel=1e-3)
        assert (high - low) / 2 > z * run.standard_error  # t is wider than the normal, always


def test_one_robot_has_an_interval_of_no_width():
    run = simulate(two_state_problem(cells=20), two_state_problem(cells=20).default_guess(), robots=1, seed=2)
    assert run.confidence_interval(0.99) == (run.J_mc, run.J_mc)


@pytest.mark.parametrize("level", [0, 1, 95, -0.5, "0.95", None])
def test_a_confidence_level_outside_zero_to_one_is_refused(level):
    run = few_robots(2)
    with pytest.raises(ValueError, match="the level must be a number between 0 and 1"):
        run.confidence_interval(level)


def _paper_with_mass(mass: float, objective: dict | None = None) -> popocp.Problem:
    """The paper's problem on 64 cells and 30 intervals, its initial density times ``mass``."""
    data = yaml.safe_load(PAPER_SPEC.read_text())
    stop = data["states"][2]
    stop["initial"] = f"{mass} * ({stop['initial']})"
    if objective is not None:
        data["objective"] = objective
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SpecWarning)  # "initial densities integrate to 0.5, not 1"
        problem = popocp.build_problem(data, "mass.yaml")
        return problem.with_settings({"discretization.cells": 64, "intervals": 30, "multistart.shifts": []})


def test_robots_carry_the_initial_mass_of_the_pde():
    """With initial densities of mass 0.5 every robot carries 0.5/N: J, its interval, the per-term estimates and
    the histograms are on the PDE's scale. The references: the fine PDE of the same problem, and the run of mass
    1 (halving the sampling CDF is exact in binary, so the same seed draws the same robots)."""
    objective = {
        "terminal": {"weight": {"stop": "exp(-(x - 1.75)**2 / 0.02)"}},
        "running": {"weight": {"stop": "1"}},
    }
    half, unit = _paper_with_mass(0.5, objective), _paper_with_mass(1.0, objective)
    controls = np.tile([0.5, 0.2, 0.8], (30, 1))
    run = simulate(half, controls, robots=40_000, seed=3)
    reference = simulate(unit, controls, robots=40_000, seed=3)
    fine = popocp.evaluate(half, controls, cells=half.discretization.fine_shape)
    assert run.mass == pytest.approx(0.5, rel=1e-5) and run.mass == 0.5 * reference.mass
    assert run.J_fine == pytest.approx(fine.J, rel=1e-12)
    assert run.J_fine == pytest.approx(0.5 * reference.J_fine, rel=1e-9)  # the PDE is linear in ρ
    weight = {row["term"]: row for row in run.terms}["running.weight"]
    assert abs(weight["robots"] - weight["pde_fine"]) <= 2.576 * weight["standard_error"]
    low, high = run.confidence_interval(0.99)  # of the terminal weights only: J_fine less the running weight
    assert low <= run.J_fine - weight["pde_fine"] <= high
    np.testing.assert_array_equal(run.final_states, reference.final_states)
    assert run.J_mc == pytest.approx(0.5 * reference.J_mc, rel=1e-12)
    assert run.standard_error == pytest.approx(0.5 * reference.standard_error, rel=1e-12)
    unit_weight = {row["term"]: row for row in reference.terms}["running.weight"]
    assert weight["robots"] == pytest.approx(0.5 * unit_weight["robots"], rel=1e-12)
    for snapshot, unit_snapshot in zip(run.snapshots, reference.snapshots):
        assert snapshot.l1.sum() < 0.05  # the histograms against the PDE densities
        np.testing.assert_allclose(snapshot.density, 0.5 * unit_snapshot.density, rtol=1e-9, atol=1e-12)
    edges = run.bin_edges
    alive = run.final_states >= 0
    direct = np.array(
        [np.histogram(run.final_positions[alive & (run.final_states == i)], edges)[0] for i in range(3)]
    ) * (run.mass / (run.robots * np.diff(edges)))
    np.testing.assert_allclose(run.snapshots[-1].histogram, direct, rtol=1e-12, atol=1e-12)
    assert run.summary()["initial_mass"] == run.mass and "each robot carries" in run.text()


def test_a_target_term_is_estimated_from_the_histogram_of_the_mass():
    """A terminal target is not linear in ρ: its plug-in value is right only with the histogram scaled by m."""
    objective = {
        "terminal": {"target": {"density": "exp(-(x-1.75)**2/0.02)/sqrt(0.02*pi)", "states": ["stop"]}},
    }
    problem = _paper_with_mass(0.5, objective)
    run = simulate(problem, np.tile([0.5, 0.2, 0.8], (30, 1)), robots=40_000, seed=3)
    target = {row["term"]: row for row in run.terms}["terminal.target"]
    assert abs(target["robots"] - target["pde_fine"]) <= 0.05 * abs(target["pde_fine"])


def test_a_zero_initial_mass_is_refused():
    """A negative density is refused by the spec; a zero one leaves no robot to draw, in both Monte Carlos."""
    with pytest.warns(SpecWarning, match="integrate to 0, not 1"):
        problem = two_state_problem(initial="0", cells=20)
    controls = np.zeros((problem.intervals, 2))
    with pytest.raises(SpecError, match=r"states: the total initial mass .* is 0: there are no robots to draw"):
        simulate(problem, controls, robots=100)
    with pytest.raises(SpecError, match="the total initial mass"):
        popocp.closed_loop(problem, robots=100, replicas=1)
