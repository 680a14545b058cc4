"""Monte Carlo robots in the plane against exact references: shifts, the PDE, the 1D problem, invariants, escapes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

import popocp
from popocp.analysis.agents import simulate
from popocp.cli import main
from popocp.io import write_controls_csv
from popocp.optimize.solve import reduced_problem

from .conftest import ROOT, extruded_problem, plane_problem, two_state_problem

PLANE_GATHER = ROOT / "problems" / "plane_gather.yaml"
SWIRL = ["sin(pi * x / 4) * cos(pi * y / 3)", "-0.75 * cos(pi * x / 4) * sin(pi * y / 3)"]  # v·n = 0 on ∂X
Z99 = stats.norm.ppf(0.995)


def random_controls(problem: popocp.Problem, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0, 1, size=(problem.intervals, len(problem.controls)))


def initial_positions(problem: popocp.Problem, robots: int, seed: int, dt: float | None = None) -> np.ndarray:
    """The robots' initial positions: the same seed with a horizon too short to move."""
    instant = problem.with_settings({"horizon": 1e-9})
    return simulate(instant, np.zeros((instant.intervals, 2)), robots=robots, seed=seed, dt=dt).final_positions


def test_constant_velocities_are_exact_and_the_interval_covers_the_fine_pde_value():
    problem = plane_problem(scheme="upwind5")
    run = simulate(problem, random_controls(problem, 1), robots=1_000_000, seed=1)
    assert run.exact and run.dt is None
    assert run.final_positions.shape == (1_000_000, 2)
    low, high = run.confidence_interval(0.99)
    assert low <= run.J_fine <= high, (run.J_mc, run.standard_error, run.J_fine)
    assert run.standard_error < 4e-4  # the interval is narrow: ±0.5% of J
    assert run.fine_cells == 64 * 48


def test_with_all_rates_zero_positions_are_exact_shifts():
    problem = plane_problem()  # a moves with (0.8, 0.4) for T = 1
    final = simulate(problem, np.zeros((problem.intervals, 2)), robots=5_000, seed=2).final_positions
    np.testing.assert_allclose(
        final - initial_positions(problem, 5_000, 2), np.broadcast_to([0.8, 0.4], final.shape), atol=1e-12
    )


def test_without_y_motion_the_statistics_are_those_of_the_one_dimensional_problem():
    line = two_state_problem(cells=40, intervals=8).with_settings({"discretization.fine_factor": 4})  # 160 cells
    plane = extruded_problem(line)
    controls = random_controls(line, 1)
    robots = 200_000
    one = simulate(line, controls, robots=robots, seed=1)
    two = simulate(plane, controls, robots=robots, seed=2)
    np.testing.assert_allclose([two.J, two.J_fine], [one.J, one.J_fine], rtol=1e-12)  # the PDEs agree (test_plane)
    assert abs(two.J_mc - one.J_mc) <= Z99 * np.hypot(one.standard_error, two.standard_error)
    for run in (one, two):
        low, high = run.confidence_interval(0.99)
        assert low <= run.J_fine <= high
    # the same distribution of final states, and of x in each state
    counts = np.array([np.bincount(run.final_states + 1, minlength=3) for run in (one, two)])  # lost, a, b
    assert stats.chi2_contingency(counts[:, counts.sum(axis=0) > 0]).pvalue > 0.01
    for state in (0, 1):
        x_line = one.final_positions[one.final_states == state]
        x_plane = two.final_positions[two.final_states == state, 0]
        assert stats.ks_2samp(x_line, x_plane).pvalue > 0.01
    # y does not move: still uniform on [0, 2]
    assert stats.kstest(two.final_positions[:, 1] / 2, "uniform").pvalue > 0.01
    # the x-marginal of the 2D snapshots is the 1D snapshot
    for a, b in zip(one.snapshots, two.snapshots):
        marginal = b.density.sum(axis=2) * np.diff(two.bin_edges[1])[0]
        np.testing.assert_allclose(marginal, a.density, rtol=1e-9, atol=1e-12)


def test_snapshots_are_histograms_of_the_robots_against_the_pde_on_the_bins():
    problem = plane_problem(scheme="upwind5")
    controls = random_controls(problem, 3)
    run = simulate(problem, controls, robots=50_000, seed=3)
    x_edges, y_edges = run.bin_edges
    assert (x_edges.size, y_edges.size) == (17, 13)
    last = run.snapshots[-1]
    assert last.t == pytest.approx(problem.horizon) and last.histogram.shape == (2, 16, 12)
    fine = reduced_problem(problem, cells=problem.discretization.fine_shape)
    # every robot carries the initial mass / robots: the PDE's (0.99997 here), not 1
    assert run.mass == pytest.approx(np.sum(fine.discretization.mass(fine.discretization.initial_state)), rel=1e-10)
    for i in range(2):  # reference: numpy's 2D histogram of the final positions
        counts = np.histogram2d(*run.final_positions[run.final_states == i].T, bins=(x_edges, y_edges))[0]
        np.testing.assert_allclose(last.histogram[i], counts * run.mass / (run.robots * 0.25 * 0.25), rtol=1e-14)
    mass = fine.discretization.mass(fine.forward(controls)[-1].reshape(2, -1))
    np.testing.assert_allclose(last.density.sum(axis=(1, 2)) * 0.25 * 0.25, mass, rtol=1e-12)
    coarse = simulate(problem, controls, robots=50_000, seed=3, bins=(8, 6))  # bins of 2 × 2 of the default ones
    for a, b in zip(run.snapshots, coarse.snapshots):
        np.testing.assert_allclose(b.histogram, a.histogram.reshape(2, 8, 2, 6, 2).mean(axis=(2, 4)), rtol=1e-12)
        np.testing.assert_allclose(b.density, a.density.reshape(2, 8, 2, 6, 2).mean(axis=(2, 4)), rtol=1e-12)


def test_histogram_error_in_the_plane_falls_like_one_over_root_n():
    problem = plane_problem(scheme="upwind5")
    controls = random_controls(problem, 4)
    sizes = np.array([2_000, 20_000, 200_000])
    errors = [
        np.mean([s.l1.sum() for s in simulate(problem, controls, robots=int(n), seed=5).snapshots]) for n in sizes
    ]
    slope = np.polyfit(np.log(sizes), np.log(errors), 1)[0]
    assert -0.65 < slope < -0.35, (errors, slope)
    assert errors[-1] < 0.03


@pytest.mark.parametrize("bins", [0, (16,), (16, 12, 2), 2.5, "16", (16, True), (16, -1), np.array([[16, 12]])])
def test_bad_bins_are_rejected(bins):
    problem = plane_problem()
    with pytest.raises(ValueError, match="bins must be a positive integer or a pair"):
        simulate(problem, np.zeros((problem.intervals, 2)), robots=10, bins=bins)


def test_bins_of_both_axes_count_toward_the_limit_together():
    """Bins in the plane had no bound: their histograms grow with bins_x × bins_y."""
    problem = plane_problem()
    with pytest.raises(ValueError) as caught:
        simulate(problem, np.zeros((problem.intervals, 2)), robots=10, bins=(1001, 1000))
    assert str(caught.value) == (
        "bins = (1001, 1000) make 1,001,000 histogram bins, more than 1,000,000 (the limit): choose fewer"
    )


def test_a_swirl_along_the_boundary_loses_no_robot_and_keeps_its_stream_function():
    problem = plane_problem(velocity=SWIRL, scheme="upwind5", cells=[20, 15])
    with pytest.raises(ValueError, match=r"depends on the position.*dt"):
        simulate(problem, np.zeros((problem.intervals, 2)), robots=10)
    run = simulate(problem, random_controls(problem, 2), robots=100_000, seed=1, dt=0.05)
    assert run.lost == 0 and not run.exact and run.dt == 0.05
    low, high = run.confidence_interval(0.99)
    assert low <= run.J_fine <= high
    # with no jumps every robot stays on its streamline ψ = sin(πx/4) sin(πy/3) = const
    still = simulate(problem, np.zeros((problem.intervals, 2)), robots=20_000, seed=4, dt=0.05)
    start = initial_positions(problem, 20_000, 4, dt=0.05)

    def psi(p):
        return np.sin(np.pi * p[:, 0] / 4) * np.sin(np.pi * p[:, 1] / 3)

    assert still.lost == 0
    assert np.max(np.abs(still.final_positions - start)) > 0.5  # they do move
    np.testing.assert_allclose(psi(still.final_positions), psi(start), atol=1e-7)


def test_a_robot_that_leaves_and_would_come_back_is_lost():
    """v = (4 (y − 1.5), 1): x(t) = x0 + 4 (y0 − 1.5) t + 2 t², y = y0 + t, so paths dip left and return."""
    problem = plane_problem(
        velocity=["4 * (y - 1.5)", 1],
        initial="exp(-((x - 0.7)**2 + (y - 1)**2) / 0.08) / (0.08 * pi)",
        scheme="upwind5",
    )
    robots = 20_000
    run = simulate(problem, np.zeros((problem.intervals, 2)), robots=robots, seed=6, dt=0.01)
    x0, y0 = initial_positions(problem, robots, 6, dt=0.01).T
    t = np.linspace(0.0, problem.horizon, 2001)[:, None]
    x, y = x0 + 4 * (y0 - 1.5) * t + 2 * t**2, y0 + t
    margin = np.minimum.reduce([x.min(axis=0), 4 - x.max(axis=0), y.min(axis=0), 3 - y.max(axis=0)])
    clear = np.abs(margin) > 1e-3  # not grazing the boundary
    lost = run.final_states == -1
    np.testing.assert_array_equal(lost[clear], margin[clear] < 0)
    assert np.mean(margin < 0) > 0.1 and np.mean(lost & (x[-1] > 0)) > 0.05  # many leave, many of them come back
    assert run.lost == lost.sum()


def test_cli_simulate_on_the_plane_gather_spec(tmp_path, capsys):
    settings = ["discretization.cells=16", "intervals=10"]
    problem = popocp.load(PLANE_GATHER, settings)
    controls = tmp_path / "controls.csv"
    write_controls_csv(controls, problem.control_names, problem.horizon, problem.default_guess())
    common = [
        "simulate",
        str(PLANE_GATHER),
        "--controls",
        str(controls),
        "--set",
        settings[0],
        "--set",
        settings[1],
        "--robots",
        "3000",
        "-o",
        str(tmp_path / "out"),
    ]
    assert main([*common, "--dt", "0.1"]) == 0
    summary = json.loads((tmp_path / "out" / "simulate.json").read_text())
    assert summary["robots"] == 3000 and summary["dt"] == 0.1 and not summary["exact"]
    assert len(summary["snapshots"]) == 5 and set(summary["snapshots"][0]["l1"]) == set(problem.state_names)
    assert (tmp_path / "out" / "simulate.png").stat().st_size > 0
    capsys.readouterr()
    for bad in (["--dt", "0"], ["--dt", "nan"], ["--dt", "-1"], []):  # the obstacle makes the field non-constant
        assert main([*common, *bad]) == 2
        error = capsys.readouterr().err
        assert error.count("\n") == 1 and "dt" in error, error
