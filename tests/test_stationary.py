"""The stationary design (issue #16, part 4): ρ*, its derivatives, the spectral gap, the spec and the robots."""

from __future__ import annotations

import copy
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml

import popocp
from popocp import cli
from popocp.analysis.agents import advance, initial_robots, robot_motion
from popocp.errors import SpecError
from popocp.optimize.solve import stationary_problem
from popocp.optimize.stationary import ReducibleChain, StationaryProblem, spectral_gap
from popocp.spec.problem import build_problem

ROOT = Path(__file__).resolve().parents[1]
COVERAGE = ROOT / "problems" / "stationary_coverage.yaml"
COVERAGE_DATA = yaml.safe_load(COVERAGE.read_text())

#: An interior control of stationary_coverage (u1, u2, u3@window, u3@elsewhere).
U = np.array([0.7, 0.4, 1.3, 0.2])


def coverage(cells: int = 12, **changes) -> popocp.Problem:
    """stationary_coverage on a small grid, with top-level keys replaced."""
    data = copy.deepcopy(COVERAGE_DATA)
    data["discretization"]["cells"] = cells
    data.update(changes)
    return build_problem(data)


def small(cells: int = 12) -> StationaryProblem:
    return stationary_problem(coverage(cells))


def dense_spectrum(design: StationaryProblem, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    values, vectors = np.linalg.eig(design.generator(u).toarray())
    order = np.argsort(-values.real)
    return values[order], vectors[:, order]


def test_density_is_the_normalised_null_vector():
    design = small()
    point = design.at(U)
    values, vectors = dense_spectrum(design, U)
    assert abs(values[0]) < 1e-10
    null = vectors[:, 0].real
    null = null / (design.volumes @ null)
    np.testing.assert_allclose(point.rho, null, rtol=0, atol=1e-10 * np.max(np.abs(null)))
    assert design.volumes @ point.rho == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(design.generator(U) @ point.rho, 0.0, atol=1e-11)


def test_gap_against_dense_eigenvalues():
    design = small(40)
    values, _ = dense_spectrum(design, U)
    assert spectral_gap(design.generator(U)) == pytest.approx(-values[1].real, rel=1e-8)
    assert design.at(U).gap == pytest.approx(-values[1].real, rel=1e-8)


def casadi_objective(design: StationaryProblem) -> ca.Function:
    """J^ε(u) by CasADi's AD through a dense solve of the bordered system."""
    u = ca.MX.sym("u", len(U))
    n = design.discretization.size
    w = design.volumes
    matrix = ca.DM(design.fixed.toarray()) + sum(u[c] * ca.DM(b.toarray()) for c, b in enumerate(design.directions))
    bordered = ca.vertcat(ca.horzcat(matrix, ca.DM(w)), ca.horzcat(ca.DM(w).T, ca.DM(0)))
    rhs = ca.DM.zeros(n + 1)
    rhs[n] = 1
    rho = ca.solve(bordered, rhs)[:n]
    omega = design.objective.terminal_gradient(None)
    epsilon = design.objective.control_cost.epsilon
    value = ca.dot(ca.DM(omega), rho) - epsilon * ca.sumsqr(u)
    return ca.Function("J", [u], [value, ca.gradient(value, u), ca.hessian(value, u)[0]])


def test_gradient_and_hessian_against_casadi_and_finite_differences():
    design = small()
    point = design.at(U)
    value, gradient, hessian = (np.asarray(v) for v in casadi_objective(design)(U))
    assert point.J_eps == pytest.approx(value.item(), rel=1e-12)
    np.testing.assert_allclose(point.gradient, gradient.ravel(), rtol=1e-8, atol=1e-8 * np.max(np.abs(gradient)))
    np.testing.assert_allclose(point.hessian(), hessian, rtol=1e-8, atol=1e-8 * np.max(np.abs(hessian)))
    h = 1e-5
    central = np.array([(design.at(U + h * e).J_eps - design.at(U - h * e).J_eps) / (2 * h) for e in np.eye(len(U))])
    np.testing.assert_allclose(point.gradient, central, rtol=0, atol=1e-8 * np.max(np.abs(central)))


def test_objective_section_terms_on_the_stationary_density():
    """A terminal weight, a running target and the l1 cost: J, gradient and Hessian against CasADi."""
    data = copy.deepcopy(COVERAGE_DATA)
    data["discretization"]["cells"] = 10
    del data["epsilon"], data["states"][2]["weight"]
    data["objective"] = {
        "terminal": {"weight": {"stop": "1 if 1 < x < 2 else 0"}},
        "running": {"target": {"density": "0.1", "states": ["stop"], "scale": 2.0}},
        "control_cost": {"kind": "l1", "epsilon": 1e-3},
    }
    design = stationary_problem(build_problem(data))
    point = design.at(U)
    u = ca.MX.sym("u", len(U))
    n, w = design.discretization.size, design.volumes
    matrix = ca.DM(design.fixed.toarray()) + sum(u[c] * ca.DM(b.toarray()) for c, b in enumerate(design.directions))
    bordered = ca.vertcat(ca.horzcat(matrix, ca.DM(w)), ca.horzcat(ca.DM(w).T, ca.DM(0)))
    rhs = ca.DM.zeros(n + 1)
    rhs[n] = 1
    rho = ca.solve(bordered, rhs)[:n]
    value = sum(t.casadi(rho) for t in design.terms) - 1e-3 * ca.sum1(u)
    J, gradient, hessian = (
        np.asarray(v) for v in ca.Function("J", [u], [value, ca.gradient(value, u), ca.hessian(value, u)[0]])(U)
    )
    assert point.J_eps == pytest.approx(J.item(), rel=1e-12)
    np.testing.assert_allclose(point.gradient, gradient.ravel(), rtol=1e-8, atol=1e-8 * np.max(np.abs(gradient)))
    np.testing.assert_allclose(point.hessian(), hessian, rtol=1e-8, atol=1e-8 * np.max(np.abs(hessian)))


def test_reducible_chain_is_refused():
    """u1 = u2 = 0: a stopped robot never resumes, every stopped density is stationary."""
    design = small()
    with pytest.raises(ReducibleChain, match="reducible"):
        design.at(np.array([0.0, 0.0, 1.0, 1.0]))


def test_a_reducible_chain_is_reported_in_one_line():
    """The sparse LU's own message runs over several lines; the error keeps to one."""
    from popocp.optimize.stationary import _reducible

    error = _reducible(np.array([0.0, 0.0, 2.0, 0.0]), "failed to factorize matrix at line 110 in file\n  x.c\n")
    assert "\n" not in str(error) and "(failed to factorize matrix at line 110 in file x.c)" in str(error)


def test_spec_horizon_stationary():
    problem = coverage()
    assert problem.stationary and problem.intervals == 1 and problem.interval == 1.0
    with pytest.raises(SpecError, match="intervals must be 1"):
        coverage(intervals=5)
    domain = {**COVERAGE_DATA["domain"], "boundary": "outflow"}
    with pytest.raises(SpecError, match="reflecting or periodic"):
        coverage(domain=domain)


def test_cli_refuses_outflow_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    data = copy.deepcopy(COVERAGE_DATA)
    data["domain"]["boundary"] = "outflow"
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump(data, sort_keys=False))
    assert cli.main(["solve", str(spec), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("popocp: error: ") and "outflow" in err


def test_solve_saves_and_loads(tmp_path):
    problem = coverage(24)
    result = popocp.solve(problem)
    assert result.success and result.controls.shape == (1, 4)
    design = stationary_problem(problem)
    point = design.at(result.controls[0])
    assert result.J_eps == pytest.approx(point.J_eps, rel=1e-12)
    # first-order conditions on the box: a zero gradient, or a control at a bound (within Ipopt's barrier
    # distance) that the gradient pushes against it
    lower, upper = problem.model.control_lower, problem.model.control_upper
    projected = np.clip(result.controls[0] + point.gradient, lower, upper) - result.controls[0]
    assert np.max(np.abs(projected)) < 1e-5
    assert result.stationary["gap"] == pytest.approx(point.gap, rel=1e-10)
    assert result.stationary["relaxation_time_h"] == pytest.approx(1 / point.gap, rel=1e-10)
    saved = popocp.Result.load(result.save(tmp_path / "run", figures=False))
    assert saved.stationary == result.stationary
    np.testing.assert_array_equal(saved.controls, result.controls)
    assert (tmp_path / "run" / "controls.csv").read_text().count("\n") == 2  # header and one row


def test_evaluate_of_a_stationary_design_is_its_stationary_density():
    """popocp.evaluate simulated a 1 h transient from the initial density (J 0.38 where ρ* gives 0.75)."""
    problem = coverage(16)
    design, u = stationary_problem(problem), U[None, :]
    point = design.at(U)
    evaluation = popocp.evaluate(problem, u)
    assert (evaluation.J, evaluation.J_eps) == (point.J, point.J_eps)
    np.testing.assert_array_equal(evaluation.states, [point.rho, point.rho])
    assert evaluation.switching_times == {name: [] for name in problem.control_names}
    assert evaluation.mass_out == pytest.approx(0.0, abs=1e-12) and evaluation.min_density == np.min(point.rho)
    fine = popocp.evaluate(problem, u, cells=problem.discretization.fine_shape)
    assert fine.J == stationary_problem(problem, problem.discretization.fine_shape).at(U).J


def test_compare_and_an_indirect_sweep_refuse_a_stationary_design_before_solving(tmp_path, capsys):
    """compare ran the whole direct solve first; the sweep said '2 cases, all valid' and made two error rows."""
    problem = coverage(12)
    with pytest.raises(SpecError, match="compare solves by both methods") as caught:
        popocp.compare(problem)
    assert caught.value.path == "horizon"
    pytest.importorskip("distributed")
    settings = ["--set", "discretization.cells=12", "--vary", "epsilon=1e-3,1e-2", "--workers", "1"]
    code = cli.main(["sweep", str(COVERAGE), *settings, "--method", "indirect", "-o", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1
    assert "case 0 (epsilon=0.001): horizon: stationary is solved by the direct method" in err
    assert not (tmp_path / "s").exists()


def test_cli_check_refuses_a_stationary_result(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    controls = tmp_path / "controls.csv"
    controls.write_text("t_start,t_end,u1,u2,u3@window,u3@elsewhere\n0,1,0.5,0.5,0.5,0.5\n")
    assert cli.main(["check", str(COVERAGE), "--controls", str(controls), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "no minimum principle" in err


#: A fast-mixing zoned chain on a reflecting interval, without noise (the robots then move exactly).
ROBOTS_SPEC = {
    "name": "stationary_robots",
    "domain": {"x": [0, 2], "boundary": "reflecting"},
    "horizon": "stationary",
    "states": [
        {"name": "left", "velocity": -1.0},
        {"name": "right", "velocity": 0.5},
        {"name": "stop", "velocity": 0, "initial": 0.5, "weight": "1 if x < 1 else 0"},
    ],
    "controls": [
        {"name": "u1", "min": 0.1, "max": 3},
        {"name": "u2", "min": 0.1, "max": 3},
        {"name": "u3", "min": 0, "max": 3, "zones": {"a": "x < 1", "b": "not (x < 1)"}},
    ],
    "transitions": [
        {"from": "right", "to": "left", "rate": "u1"},
        {"from": "stop", "to": "left", "rate": "u1"},
        {"from": "left", "to": "right", "rate": "u2"},
        {"from": "stop", "to": "right", "rate": "u2"},
        {"from": "left", "to": "stop", "rate": "u3"},
        {"from": "right", "to": "stop", "rate": "u3"},
    ],
    "discretization": {"cells": 400, "scheme": "upwind5"},
}


def test_long_run_histogram_of_the_robots_matches_the_stationary_density():
    problem = build_problem(copy.deepcopy(ROBOTS_SPEC))
    u = np.array([1.0, 1.5, 2.0, 0.5])
    design = stationary_problem(problem)
    point = design.at(u)
    robots, rng = 20_000, np.random.default_rng(7)
    state, positions = initial_robots(problem, robots, rng)
    coordinates, alive = [positions[:, 0].copy()], np.ones(robots, dtype=bool)
    motion = robot_motion(problem, None, robots)
    rates = problem.model.switching_matrix(u)
    for _ in range(int(np.ceil(12 / point.gap))):  # 12 relaxation times of 1 h intervals: e^-12 of the start left
        advance(state, coordinates, alive, rates, motion, problem, rng)
    assert alive.all()
    bins, cells = 10, problem.discretization.cells
    edges = np.linspace(0, 2, bins + 1)
    counts = np.concatenate([np.histogram(coordinates[0][state == i], bins=edges)[0] for i in range(3)]) / robots
    expected = (point.rho * design.discretization.grid.cell_volume).reshape(3, bins, cells // bins).sum(axis=2).ravel()
    sigma = np.sqrt(expected * (1 - expected) / robots)
    z = (counts - expected) / sigma
    assert np.max(np.abs(z)) < 4.5, np.round(z, 1)
    assert np.mean(z**2) < 2.0


def test_recovery_after_removing_a_fifth_of_the_densest_bin_takes_one_over_the_gap():
    """The issue's recovery test, with the recovery time measured on the slowest mode.

    The robots start from ρ* (cells drawn by their stationary mass, uniform positions within the
    cell) and run 5 h; then 20% of the robots in the densest of 10 bins (all states) are removed. The
    deviation of the survivors' normalised histogram (on the solve grid) from ρ* is projected on the
    left eigenvector ℓ₂ of λ₂: in expectation ``a(t) = a(0) e^{λ₂ t}``, the slowest part of the
    recovery, and the recovery time is 1/(the decay rate fitted to log a over 0 … 1.5/γ).

    The robots do not interact, so the survivors' deficit is what the removed robots would have
    contributed: the removed ones keep moving as unseen ghosts, and ``a(t)`` is estimated with the whole
    population (stationary in expectation) as a control variate,
    ``a(t) = −(R − n)/n · ℓ₂ᵀ(h_removed/(R − n) − ρ*)``, whose noise is that of the few removed robots
    rather than of the survivors' histogram (on 100 000 robots the direct estimate of 1/gap spreads by ±30%).
    """
    import scipy.linalg

    problem = build_problem(copy.deepcopy(ROBOTS_SPEC))
    u = np.array([1.0, 1.5, 2.0, 0.5])
    design = stationary_problem(problem)
    point = design.at(u)
    grid = design.discretization.grid
    values, left = scipy.linalg.eig(design.generator(u).toarray(), left=True, right=False)
    second = np.argsort(-values.real)[1]
    assert abs(values[second].imag) < 1e-12 and -values[second].real == pytest.approx(point.gap, rel=1e-8)
    mode = left[:, second].real
    mass = np.clip(point.rho * grid.cell_volume, 0, None)
    mass /= mass.sum()
    robots, rng = 100_000, np.random.default_rng(3)
    state, cell = np.divmod(rng.choice(mass.size, size=robots, p=mass), grid.size)
    coordinates, alive = [grid.edges[cell] + grid.dx * rng.random(robots)], np.ones(robots, dtype=bool)
    motion = robot_motion(problem, None, robots)
    rates = problem.model.switching_matrix(u)
    for _ in range(5):
        advance(state, coordinates, alive, rates, motion, problem, rng)
    bins = np.clip(np.digitize(coordinates[0], np.linspace(0, 2, 11)) - 1, 0, 9)
    densest = np.flatnonzero(bins == np.argmax(np.bincount(bins, minlength=10)))
    removed = np.zeros(robots, dtype=bool)
    removed[rng.choice(densest, size=densest.size // 5, replace=False)] = True
    survivors = robots - int(removed.sum())

    def amplitude() -> float:
        counts = np.concatenate(
            [np.histogram(coordinates[0][removed & (state == i)], bins=grid.edges)[0] for i in range(3)]
        )
        return -(robots - survivors) / survivors * float(mode @ (counts / (robots - survivors) - mass))

    hours = int(np.ceil(1.5 / point.gap))
    amplitudes = [amplitude()]
    for _ in range(hours):
        advance(state, coordinates, alive, rates, motion, problem, rng)
        amplitudes.append(amplitude())
    decay = -np.polyfit(np.arange(hours + 1), np.log(np.array(amplitudes) / amplitudes[0]), 1)[0]
    assert 1 / decay == pytest.approx(1 / point.gap, rel=0.3)
