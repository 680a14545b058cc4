"""Monte Carlo runs split into chunks (issue #17): the chunks' statistics combine exactly, wherever they run.

A run of several chunks draws chunk i from ``SeedSequence(seed).spawn(n)[i]``; a run of one chunk from
``default_rng(seed)`` itself. So every chunk of a split run can be rerun alone, keeping its robots, and the split
run's numbers are checked against those computed directly from all the robots put together.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import yaml

import popocp
from popocp.analysis import agents
from popocp.analysis.agents import _TermEstimates, chunk_seeds, chunk_sizes, simulate
from popocp.cli import main
from popocp.errors import SpecError
from popocp.io import write_controls_csv
from popocp.optimize.objective import DiscreteObjective

from .conftest import ROOT, plane_problem, two_state_problem

TARGET = "exp(-(x-1.75)**2/0.02)/sqrt(0.02*pi)"


@pytest.fixture(scope="module")
def with_terms() -> tuple[popocp.Problem, np.ndarray]:
    """The paper's problem, small, with a running weight, a running target and a terminal target."""
    data = yaml.safe_load((ROOT / "problems" / "milutinovic_lima_2006.yaml").read_text())
    data["objective"] = {
        "running": {"weight": {"stop": "1"}, "target": {"density": TARGET}},
        "terminal": {"target": {"density": TARGET, "states": ["stop"]}},
    }
    problem = popocp.build_problem(data).with_settings({"discretization.cells": 32, "intervals": 10})
    return problem, np.tile([0.5, 0.2, 0.8], (10, 1))


def test_chunks_are_as_equal_as_can_be_and_seeded_by_spawning():
    assert chunk_sizes(10, 4) == [4, 3, 3]
    assert chunk_sizes(8, 4) == [4, 4]
    assert chunk_sizes(3, 10) == [3]
    seed = np.random.SeedSequence(11)
    spawned = np.random.SeedSequence(11).spawn(3)
    for mine, theirs in zip(chunk_seeds(11, 3), spawned):
        assert mine.generate_state(4).tolist() == theirs.generate_state(4).tolist()
    chunk_seeds(seed, 3)
    assert seed.n_children_spawned == 0  # a given SeedSequence is left as it was
    grandchildren = chunk_seeds(spawned[1], 2)
    assert (
        grandchildren[1].generate_state(4).tolist()
        == np.random.SeedSequence(11).spawn(3)[1].spawn(2)[1].generate_state(4).tolist()
    )


def test_one_chunk_is_the_plain_run():
    problem = two_state_problem(cells=20)
    controls = np.full((problem.intervals, 2), 0.4)
    plain = simulate(problem, controls, robots=2_000, seed=4)
    again = simulate(problem, controls, robots=2_000, seed=4, chunk=2_000)
    assert plain.chunks == again.chunks == 1
    assert (plain.J_mc, plain.standard_error) == (again.J_mc, again.standard_error)
    np.testing.assert_array_equal(plain.final_positions, again.final_positions)


def test_the_chunks_combine_exactly_into_the_statistics_of_all_their_robots(with_terms):
    problem, controls = with_terms
    robots, chunk, seed = 3_001, 1_001, 9  # chunks of 1001, 1000 and 1000 robots
    split = simulate(problem, controls, robots=robots, seed=seed, chunk=chunk)
    sizes = chunk_sizes(robots, chunk)
    assert split.chunks == len(sizes) == 3 and split.final_states is None and split.final_positions is None
    parts = [
        simulate(problem, controls, robots=n, seed=s) for n, s in zip(sizes, np.random.SeedSequence(seed).spawn(3))
    ]
    assert all(p.chunks == 1 for p in parts)

    # the terminal values of all the robots, from their final states and positions
    final_states = np.concatenate([p.final_states for p in parts])
    alive = final_states >= 0
    coordinates = [np.concatenate([p.final_positions for p in parts])]
    states = np.where(alive, final_states, 0)
    values = problem.objective.of_robots(states, coordinates, alive)
    mass = split.mass  # every robot carries mass/robots (the initial densities' total, not quite 1 here)
    assert mass == agents.initial_mass(problem) == parts[0].mass
    assert split.J_mc == pytest.approx(mass * values.mean(), abs=1e-12)
    assert split.standard_error == pytest.approx(mass * values.std(ddof=1) / np.sqrt(robots), abs=1e-12)
    assert split.lost == sum(p.lost for p in parts) == robots - alive.sum()

    # the histograms: the robots of every chunk per bin, added; the last one also from the robots directly
    for s, *chunks in zip(split.snapshots, *(p.snapshots for p in parts)):
        added = sum(c.histogram * n for c, n in zip(chunks, sizes)) / robots
        np.testing.assert_allclose(s.histogram, added, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(s.density, chunks[0].density)
    edges = split.bin_edges
    direct = np.array(
        [np.histogram(coordinates[0][alive & (final_states == i)], edges)[0] for i in range(problem.model.n_states)]
    ) * (mass / (robots * np.diff(edges)))
    np.testing.assert_allclose(split.snapshots[-1].histogram, direct, rtol=0, atol=1e-12)

    rows = {row["term"]: row for row in split.terms}
    # the running weight: the pooled mean and variance of the chunks' means and standard errors
    means = np.array([{r["term"]: r for r in p.terms}["running.weight"]["robots"] for p in parts])
    errors = np.array([{r["term"]: r for r in p.terms}["running.weight"]["standard_error"] for p in parts])
    n = np.array(sizes)
    mean = n @ means / robots
    m2 = np.sum((n - 1) * n * errors**2) + np.sum(n * (means - mean) ** 2)
    assert rows["running.weight"]["robots"] == pytest.approx(mean, abs=1e-12)
    assert rows["running.weight"]["standard_error"] == pytest.approx(np.sqrt(m2 / (robots - 1) / robots), abs=1e-12)

    # the target terms: the plug-in values of the histogram of all the robots on the solve grid
    estimates = _TermEstimates(problem, 0)
    grid = estimates.grid
    terminal = np.concatenate(
        [
            np.histogram(coordinates[0][alive & (final_states == i)], grid.edges)[0]
            for i in range(problem.model.n_states)
        ]
    ) * (mass / (robots * grid.cell_volume))
    expected = sum(t.value(terminal) for t in estimates.terminal_targets)
    assert rows["terminal.target"]["robots"] == pytest.approx(expected, abs=1e-12)
    motion = agents.robot_motion(problem, None)
    edges_ = agents._bin_edges(problem, None)
    counts = [
        agents._run_chunk(problem, controls, n, s, motion, edges_).counts for n, s in zip(sizes, chunk_seeds(seed, 3))
    ]
    np.testing.assert_allclose(
        sum(c[problem.intervals] for c in counts) * (mass / (robots * grid.cell_volume)), terminal, rtol=1e-15
    )
    running = sum(
        DiscreteObjective.time_weight(k, problem.intervals)
        * sum(
            t.value(sum(c[k] for c in counts) * (mass / (robots * grid.cell_volume))) for t in estimates.running_targets
        )
        for k in range(problem.intervals + 1)
    )
    assert rows["running.target"]["robots"] == pytest.approx(running, abs=1e-12)
    assert rows["running.target"]["pde_fine"] == {r["term"]: r for r in parts[0].terms}["running.target"]["pde_fine"]
    assert split.J_fine == parts[0].J_fine


def test_in_the_plane_the_chunks_combine_too():
    problem = plane_problem(cells=[8, 6], intervals=4)
    controls = np.full((problem.intervals, 2), 0.3)
    split = simulate(problem, controls, robots=1_000, seed=2, chunk=500)
    parts = [simulate(problem, controls, robots=500, seed=s) for s in np.random.SeedSequence(2).spawn(2)]
    values = np.concatenate([p.final_states for p in parts])
    positions = np.concatenate([p.final_positions for p in parts])
    alive = values >= 0
    direct = problem.objective.of_robots(np.where(alive, values, 0), list(positions.T), alive)
    mass = agents.initial_mass(problem)  # every robot carries mass/robots
    assert split.mass == mass
    assert split.J_mc == pytest.approx(mass * direct.mean(), abs=1e-12)
    assert split.standard_error == pytest.approx(mass * direct.std(ddof=1) / np.sqrt(1_000), abs=1e-12)
    np.testing.assert_allclose(
        split.snapshots[-1].histogram, sum(p.snapshots[-1].histogram for p in parts) / 2, rtol=0, atol=1e-12
    )


def test_two_workers_give_the_numbers_of_one(with_terms):
    problem, controls = with_terms
    one = simulate(problem, controls, robots=4_000, seed=3, chunk=1_000, workers=1)
    lines = []
    two = simulate(
        problem, controls, robots=4_000, seed=3, chunk=1_000, workers=2, dashboard=True, announce=lines.append
    )
    assert lines and lines[0].startswith("running on 2 local worker processes; dashboard http://127.0.0.1:")
    assert (one.J_mc, one.standard_error, one.lost, one.terms) == (two.J_mc, two.standard_error, two.lost, two.terms)
    for a, b in zip(one.snapshots, two.snapshots):
        np.testing.assert_array_equal(a.histogram, b.histogram)
        np.testing.assert_array_equal(a.l1, b.l1)


def test_a_split_run_covers_the_fine_pde_value():
    problem = two_state_problem(cells=40)
    controls = np.tile([0.6, 0.3], (problem.intervals, 1))
    run = simulate(problem, controls, robots=400_000, seed=1, chunk=100_000)
    assert run.chunks == 4
    low, high = run.confidence_interval(0.99)
    assert low <= run.J_fine <= high, (run.J_mc, run.standard_error, run.J_fine)
    summary = run.summary()
    assert summary["J_fine_in_ci99"] and summary["chunks"] == 4
    json.dumps(summary)


def test_a_seed_sequence_is_a_seed():
    problem = two_state_problem(cells=20)
    controls = np.full((problem.intervals, 2), 0.4)
    seed = np.random.SeedSequence(5, spawn_key=(2,))
    run = simulate(problem, controls, robots=500, seed=seed)
    assert run.J_mc == simulate(problem, controls, robots=500, seed=np.random.SeedSequence(5).spawn(3)[2]).J_mc
    assert json.loads(json.dumps(run.summary()))["seed"] == {"entropy": 5, "spawn_key": [2]}
    assert "spawn_key=(2,)" in run.text()


def test_a_chunk_that_raises_is_named(monkeypatch):
    problem = two_state_problem(cells=20)
    controls = np.full((problem.intervals, 2), 0.4)
    plain = agents._run_chunk

    def failing(problem, controls, robots, seed, *args, **kwargs):
        if seed.spawn_key == (1,):
            raise ArithmeticError("boom")
        return plain(problem, controls, robots, seed, *args, **kwargs)

    monkeypatch.setattr(agents, "_run_chunk", failing)
    with pytest.raises(RuntimeError, match=r"robot chunk 2 of 3 \(100 robots\) failed: ArithmeticError: boom"):
        simulate(problem, controls, robots=300, seed=0, chunk=100)


def test_the_limits_of_a_split_run():
    problem = two_state_problem(cells=20)
    controls = np.full((problem.intervals, 2), 0.4)
    with pytest.raises(ValueError, match="robots must be from 1 to 1,000,000,000"):
        simulate(problem, controls, robots=10**9 + 1)
    with pytest.raises(ValueError, match="chunk must be from 1 to 10,000,000"):
        simulate(problem, controls, robots=100, chunk=0)
    with pytest.raises(ValueError, match="more than 100,000"):
        simulate(problem, controls, robots=200_001, chunk=2)
    with pytest.raises(SpecError, match="--workers must be from 1"):
        simulate(problem, controls, robots=300, chunk=100, workers=0)
    # robot-steps count every robot of every chunk
    curved = two_state_problem(va="0.2 + 0.1*x", cells=20)
    with pytest.raises(ValueError, match="robot-steps"):
        simulate(curved, controls, robots=200_000_000, dt=1e-3)


def test_cli_workers_and_scheduler_are_checked(tmp_path, capsys):
    problem = two_state_problem(cells=20)
    spec = tmp_path / "two_state.yaml"
    spec.write_text(yaml.safe_dump(copy.deepcopy(dict(problem.data))))
    controls = tmp_path / "controls.csv"
    write_controls_csv(controls, problem.control_names, problem.horizon, np.full((problem.intervals, 2), 0.4))
    base = ["simulate", str(spec), "--controls", str(controls), "-o", str(tmp_path / "out"), "--robots", "1000"]
    assert main([*base, "--workers", "0"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.count("\n") == 0 and "--workers must be from 1" in error
    assert main([*base, "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main([*base, "--workers", "1"]) == 0
    summary = json.loads((tmp_path / "out" / "simulate.json").read_text())
    assert summary["robots"] == 1000 and summary["chunks"] == 1
    assert "not on Dask" not in capsys.readouterr().out
    # one chunk runs here even when a scheduler is named, and says so (the address is never contacted)
    assert main([*base, "--scheduler", "tcp://127.0.0.1:1"]) == 0
    expected = "1,000 robots are one chunk (at most 1,000,000): they run in this process, not on Dask"
    assert expected in capsys.readouterr().out
