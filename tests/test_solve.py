"""Direct solves: the two transcriptions agree, results and files are complete, the paper's structure."""

from __future__ import annotations

import json

import numpy as np
import pytest

import popocp
from popocp.cli import main
from popocp.optimize.solve import evaluate, reduced_problem
from popocp.optimize.switching import switching_times

from .conftest import DENSITY_SPECS, PAPER_SPEC, two_state_problem


def test_switching_times_of_bang_bang_and_intermediate_intervals():
    assert switching_times(np.array([0, 0, 2, 2, 0]), 0, 2, 0.1) == pytest.approx([0.2, 0.4])
    # 0 → 1.5 → 2: the intermediate interval holds 3/4 of the full value, so the switch is 1/4 into it
    assert switching_times(np.array([0, 1.5, 2, 2]), 0, 2, 0.1) == pytest.approx([0.125])
    assert switching_times(np.array([2, 0.5, 0, 0]), 0, 2, 0.1) == pytest.approx([0.125])
    assert switching_times(np.full(5, 2.0), 0, 2, 0.1) == []


@pytest.fixture(scope="module")
def small_solutions():
    problem = two_state_problem(cells=30, intervals=12)
    return problem, {
        name: popocp.solve(problem.with_settings({"transcription.method": name}))
        for name in ("reduced", "multiple_shooting")
    }


def test_transcriptions_reach_the_same_optimum(small_solutions):
    _, results = small_solutions
    reduced, shooting = results["reduced"], results["multiple_shooting"]
    assert reduced.success and shooting.success
    assert reduced.J_eps == pytest.approx(shooting.J_eps, rel=1e-7)
    # Where J^ε is flat in a control (|∂J^ε/∂u| ~ 1e-8: no mass to switch), an interior-point method stops
    # at u ~ μ/|∂J^ε/∂u| off the bound; elsewhere the controls agree closely.
    gradient = reduced_problem(reduced.problem).gradient(reduced.controls)
    decisive = np.abs(gradient) > 1e-6
    assert decisive.sum() > reduced.controls.size // 2
    np.testing.assert_allclose(reduced.controls[decisive], shooting.controls[decisive], atol=1e-4)
    np.testing.assert_allclose(reduced.controls[~decisive], shooting.controls[~decisive], atol=2e-3)


def test_ipopt_multipliers_equal_the_discrete_adjoint(small_solutions):
    problem, results = small_solutions
    shooting = results["multiple_shooting"]
    adjoint = reduced_problem(problem).adjoint(shooting.controls)
    # λ_k of ρ_{k+1} = Φ(ρ_k, u_k), for min −J^ε, is −p_{k+1} = π(t_{k+1})
    np.testing.assert_allclose(shooting.multipliers, -adjoint[1:], atol=1e-7 * np.abs(adjoint).max())
    np.testing.assert_allclose(
        results["reduced"].multipliers, -reduced_problem(problem).adjoint(results["reduced"].controls)[1:]
    )


def test_result_values_are_consistent(small_solutions):
    problem, results = small_solutions
    result = results["reduced"]
    again = evaluate(problem, result.controls)
    assert result.J == pytest.approx(again.J, rel=1e-14)
    assert result.J_eps == pytest.approx(
        result.J - problem.objective.epsilon * problem.interval * np.sum(result.controls**2)
    )
    assert result.rho.shape == (2, problem.intervals + 1, problem.discretization.cells)
    assert result.fine_cells == 16 * problem.discretization.cells
    assert result.J_fine == pytest.approx(evaluate(problem, result.controls, cells=result.fine_cells).J, rel=1e-14)
    # J_fine against a twice finer reference (960 cells): 480 cells of upwind3 are 1.8e-6 relative off it
    assert result.J_fine == pytest.approx(evaluate(problem, result.controls, cells=960).J, rel=1e-5)
    # and J carries the 30-cell discretisation error, 1.224% low (the scheme smears the blob off the weight)
    assert (result.J_fine - result.J) / result.J_fine == pytest.approx(0.012245, rel=1e-3)


def test_cli_solve_writes_every_output_file(tmp_path):
    out = tmp_path / "run"
    code = main(
        [
            "solve",
            str(PAPER_SPEC),
            "-o",
            str(out),
            "--quiet",
            "--set",
            "discretization.cells=40",
            "--set",
            "multistart.shifts=[]",
            "--set",
            "solver.ipopt.max_iter=300",
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "J",
        "J_eps",
        "J_fine",
        "status",
        "success",
        "iterations",
        "wall_time_s",
        "switching_times",
        "grid",
        "method",
        "spec_sha256",
        "popocp_version",
        "mass_out",
        "min_density",
    ):
        assert key in summary
    assert summary["grid"] == {
        "cells": 40,
        "shape": [40],
        "scheme": "upwind5",
        "fine_cells": 640,
        "rk4_steps_per_interval": 1,
    }
    lines = (out / "controls.csv").read_text().splitlines()
    assert lines[0] == "t_start,t_end,u1,u2,u3" and len(lines) == 101
    density = np.load(out / "density.npz")
    assert density["rho"].shape == (3, 101, 40) and density["x"].shape == (40,) and density["t"].shape == (101,)
    assert (out / "controls.png").stat().st_size > 0 and (out / "density.png").stat().st_size > 0
    # the written controls reproduce the reported J when read back
    problem = popocp.load(PAPER_SPEC, ["discretization.cells=40"])
    controls = popocp.io.read_controls_csv(out / "controls.csv", problem.control_names, 3.0, 100)
    assert evaluate(problem, controls).J == pytest.approx(summary["J"], rel=1e-12)


#: The specs with a finite horizon: the stationary design has no minimum principle in time to check and is
#: solved and checked in test_stationary.
FINITE_HORIZON_SPECS = [p for p in DENSITY_SPECS if not popocp.load(p).stationary]


@pytest.mark.parametrize("spec", FINITE_HORIZON_SPECS, ids=lambda p: p.stem)
def test_every_spec_solves_on_a_coarse_grid(spec):
    coarse = (
        ["discretization.cells=30"]
        if "y" not in popocp.load(spec).data["domain"]
        else ["discretization.cells=10", "intervals=20"]
    )  # in the plane: 10 × 10 cells, 100 controls
    problem = popocp.load(spec, [*coarse, "multistart.shifts=[]", "multistart.random=0"])
    result = popocp.solve(problem)
    assert result.success, result.status
    lower, upper = problem.model.control_lower, problem.model.control_upper
    assert np.all((lower <= result.controls) & (result.controls <= upper))
    # the optimum improves on its start (J^ε of the spec's guess: 0.104 → 1.298, 0.185 → 2.298, 1.1e-5 → 0.0456)
    assert result.J_eps > popocp.evaluate(problem, problem.default_guess()).J_eps
    # and satisfies the minimum principle (an independent first-order check of the same grid)
    report = popocp.check(result)
    assert report.ok, report.verdict()


@pytest.mark.slow
def test_paper_problem_default_settings_has_the_reported_structure():
    problem = popocp.load(PAPER_SPEC)
    result = popocp.solve(problem)
    u1, u2, u3 = result.controls.T
    assert result.success
    assert np.max(u2) < 1e-3  # u2 ≡ 0, hence ρ2 ≡ 0
    for name, u in (("u1", u1), ("u3", u3)):  # bang-bang: at most one intermediate interval per switch
        intermediate = (u > 1e-3) & (u < 2 - 1e-3)
        assert intermediate.sum() <= len(result.switching_times[name])
    # the README's table (run of the committed code, printed to six digits: ±5e-7, plus 5e-7 for the platform's
    # round-off in Ipopt's last iterate): above the paper's 1.3920 and its schedule re-simulated (1.393920)
    assert result.J_eps == pytest.approx(1.399538, abs=1e-6)
    assert result.J_fine == pytest.approx(1.400247, abs=1e-6)
    # README: u1 is 2 from t = 0 and switches off at 1.53 h, u3 switches on at 1.50 h (interval edges: 51·ΔT, 50·ΔT)
    assert result.switching_times == {
        "u1": pytest.approx([1.53], abs=1e-9),
        "u2": [],
        "u3": pytest.approx([1.50], abs=1e-9),
    }
    assert len(result.switching_times["u3"]) == 1 and 1.4 < result.switching_times["u3"][0] < 1.8
    assert result.switching_times["u3"][0] < result.switching_times["u1"][-1]  # u3 turns on while u1 is still 2


def test_ipopt_options_read_numbers_written_without_a_dot():
    from popocp.optimize.direct.base import Ipopt

    options = Ipopt().options({"mu_init": "1e-9", "max_iter": "50", "mu_strategy": "adaptive"}, verbose=False)
    assert options["ipopt.mu_init"] == 1e-9 and isinstance(options["ipopt.mu_init"], float)
    assert options["ipopt.max_iter"] == 50 and isinstance(options["ipopt.max_iter"], int)
    assert options["ipopt.mu_strategy"] == "adaptive"


def test_ipopt_counts_no_iterations_where_it_stopped_before_its_first():
    """casadi leaves iter_count unset where Ipopt returns before iteration 0: -1253159120 was reported once."""
    import casadi as ca

    from popocp.optimize.direct.base import Ipopt, summarise

    x = ca.MX.sym("x")
    for user, expected_status in (({}, "Solve_Succeeded"), ({"nlp_scaling_method": "user-scaling"}, "Invalid_Option")):
        nlpsol = ca.nlpsol("t", "ipopt", {"x": x, "f": (x - 1) ** 4}, Ipopt().options(user, verbose=False))
        nlpsol(x0=5)
        status, _, iterations, stats = summarise(nlpsol, Ipopt())
        assert status == expected_status
        recorded = nlpsol.stats().get("iterations", {"obj": [None]})["obj"]  # one entry per iteration from 0
        assert iterations == stats["iter_count"] == len(recorded) - 1
    assert iterations == 0  # the Invalid_Option one


def test_an_option_ipopt_refuses_when_the_solve_starts_is_a_spec_error_without_the_check():
    """A transcription called directly (not through popocp.solve, which checks the options first)."""
    from popocp.optimize.direct.base import Ipopt
    from popocp.optimize.direct.reduced_space import ReducedSpace

    problem = two_state_problem(cells=8, intervals=3)
    guess = np.full((problem.intervals, problem.model.n_controls), 0.5)
    with pytest.raises(popocp.SpecError, match=r"Ipopt refused an option when the solve started") as info:
        ReducedSpace().solve(reduced_problem(problem), guess, Ipopt(), {"nlp_scaling_method": "user-scaling"}, False)
    assert info.value.path == "solver.ipopt"


def test_an_ipopt_opt_file_in_the_current_directory_is_not_read(tmp_path, monkeypatch):
    """Ipopt read ./ipopt.opt, so a file there could change the solve or make Ipopt write a file."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ipopt.opt").write_text("output_file written_by_ipopt.txt\nmax_iter 1\n")
    problem = popocp.load(
        PAPER_SPEC, ["discretization.cells=20", "multistart.shifts=[]", "transcription.presolve=none"]
    )
    result = popocp.solve(problem)
    assert result.success and result.iterations > 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ipopt.opt"]


def test_the_ncg_presolve_stops_at_its_limit_and_ipopt_reaches_the_same_optimum():
    """transcription.presolve_max_iter caps the ncg presolve only; from the shorter presolve Ipopt ends where the
    uncapped run ends (ε = 1e-2 on a small grid, where the NCG creeps on)."""
    settings = ["discretization.cells=32", "intervals=20", "multistart.shifts=[]", "epsilon=1e-2"]
    capped = popocp.solve(popocp.load(PAPER_SPEC, [*settings, "transcription.presolve_max_iter=5"]))
    free = popocp.solve(popocp.load(PAPER_SPEC, [*settings, "transcription.presolve_max_iter=100000"]))
    capped_presolve, free_presolve = capped.starts[0].solution.presolve, free.starts[0].solution.presolve
    assert capped_presolve.iterations == 5 and capped_presolve.status == "maximum iterations reached"
    assert free_presolve.iterations > 5 and free_presolve.success
    assert capped.success and free.success
    assert capped.J_eps == pytest.approx(free.J_eps, rel=1e-9)  # Ipopt's tol is 1e-10
    warm = popocp.solve(
        popocp.load(PAPER_SPEC, [*settings, "transcription.presolve=ncg-warm", "transcription.presolve_max_iter=5"])
    )
    assert warm.starts[0].solution.presolve.iterations == free_presolve.iterations  # ncg-warm: not capped
