"""The terms of the ``objective:`` section: values, exact derivatives (CasADi AD, Taylor), the L1 dead zone, errors."""

from __future__ import annotations

import copy
import dataclasses
import json

import casadi as ca
import numpy as np
import pytest
import yaml

import popocp
from popocp.analysis.distances import distances, wasserstein1_line
from popocp.analysis.pmp import CheckOptions, _check_control
from popocp.discretize.operators import casadi_interval_map
from popocp.errors import SpecError
from popocp.optimize.objective import ControlCostL1, DiscreteObjective
from popocp.optimize.solve import reduced_problem

from .conftest import PAPER_SPEC, ROOT, plane_problem, two_state_problem

TARGET_1D = "exp(-(x-2.5)**2/0.2)"
TARGET_2D = "exp(-((x-2.5)**2 + (y-1.5)**2)/0.4)"

#: Objective sections, one per new term (and all of them together).
TERMS = {
    "terminal.target": lambda target: {"terminal": {"target": {"density": target, "states": ["b"], "scale": 2.0}}},
    "running.weight": lambda target: {"running": {"weight": {"b": target, "a": 0.3}}},
    "running.target": lambda target: {"running": {"target": {"density": target, "scale": 1.5}}},
    "l1": lambda target: {"control_cost": {"kind": "l1", "epsilon": 1e-3}},
    "all": lambda target: {
        "terminal": {"target": {"density": target, "states": ["b"]}},
        "running": {"weight": {"b": target}, "target": {"density": target, "states": ["a", "b"]}},
        "control_cost": {"kind": "l1", "epsilon": 1e-3},
    },
}


@pytest.mark.parametrize(
    ("setting", "path", "wanted"),
    [  # features narrower than the samples' spacing: the grids meet what the samples missed
        (
            "objective.terminal.target={density: '-1e6 if 1.0 < x < 1.003 else 0.2', states: [stop]}",
            "objective.terminal.target.density",
            "a target density must be >= 0: its cell averages reach",
        ),
        (
            "objective.terminal.target={density: '1 if abs(x - 0.99609375) < 0.001 else 0', states: [stop]}",
            "objective.terminal.target.density",
            "a target density must have a positive integral: its cell averages are 0 on the 32-cell grid",
        ),
        (
            "objective.running.weight.stop=sqrt(-1) if 1.0 < x < 1.003 else 0",
            "objective.running.weight",
            "the functional weights are not finite on the 32-cell grid",
        ),
        (
            "objective.terminal.weight.left=sqrt(-1) if 1.0 < x < 1.003 else 0",
            "objective.terminal.weight",
            "the functional weights are not finite on the 32-cell grid",
        ),
    ],
)
def test_objective_expressions_are_checked_on_the_grid(setting, path, wanted):
    """They were checked on the samples only: the solve then said success with a NaN relative L2 and W1 (invalid
    JSON in summary.json), or J = -2.6e9 for a target that dips below 0 between the samples."""
    problem = popocp.load(PAPER_SPEC, ["epsilon=0", "discretization.cells=32", "intervals=20", setting])
    with pytest.raises(SpecError) as caught:
        problem.discretize()
    assert caught.value.path == path and wanted in caught.value.reason


def build(plane: bool, term: str) -> popocp.Problem:
    """A small 1D or plane problem with the objective section ``term`` added (epsilon moved into it for l1)."""
    base = plane_problem(cells=[8, 6], intervals=4) if plane else two_state_problem(cells=20, intervals=5)
    data = copy.deepcopy(base.data)
    data["objective"] = TERMS[term](TARGET_2D if plane else TARGET_1D)
    if "control_cost" in data["objective"]:
        del data["epsilon"]
    return popocp.build_problem(data, "objectives.yaml")


def controls_for(problem: popocp.Problem, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.1, 0.9, size=(problem.intervals, 2))


def casadi_reference(reduced, controls: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``J^ε``, its gradient ``(K, C)`` and Hessian ``(K*C, K*C)`` by CasADi's AD of the RK4 interval map."""
    step = casadi_interval_map(reduced.operators, reduced.steps)
    intervals, n_controls = controls.shape
    u = ca.MX.sym("u", n_controls, intervals)
    initial = ca.DM(reduced.discretization.initial_state)
    states = ca.horzcat(initial, step.mapaccum(intervals)(initial, u))
    value = reduced.objective.casadi(states[:, -1], u, states)
    function = ca.Function("J", [u], [value, ca.gradient(value, u), ca.hessian(value, ca.vec(u))[0]])
    j, g, h = function(controls.T)
    return float(j), np.asarray(g).T, np.asarray(h)


def by_hand(problem: popocp.Problem, reduced, controls: np.ndarray, plane: bool) -> float:
    """The discretised J^ε written out from the definitions (cell averages, trapezoid rule), not using the classes."""
    disc = reduced.discretization
    grid = disc.grid
    states = reduced.forward(controls)
    size = grid.size
    a, b = states[:, :size], states[:, size:]
    target = grid.cell_averages(
        problem.field(
            popocp.spec.expressions.parse_expression(
                TARGET_2D if plane else TARGET_1D, variables=("x", "y") if plane else ("x",)
            )
        )
    )
    weight = np.concatenate(
        [grid.functional_weights(problem.field(s.weight), disc.model.boundaries) for s in problem.states]
    )
    value = float(weight @ states[-1])
    time = np.full(problem.intervals + 1, 1.0)
    time[[0, -1]] = 0.5
    time /= problem.intervals
    section = problem.data["objective"]
    terminal, running = section.get("terminal", {}), section.get("running", {})
    if "target" in terminal:
        scale = terminal["target"].get("scale", 1.0)
        value -= scale / 2 * grid.cell_volume * np.sum((b[-1] - target) ** 2)
    if "weight" in running:
        q = {"a": 0.0, "b": 0.0, **running["weight"]}
        omega = np.concatenate(
            [
                grid.functional_weights(
                    problem.field(
                        popocp.spec.expressions.parse_expression(q[name], variables=("x", "y") if plane else ("x",))
                    ),
                    disc.model.boundaries,
                )
                for name in ("a", "b")
            ]
        )
        value += float(time @ (states @ omega))
    if "target" in running:
        scale = running["target"].get("scale", 1.0)
        total = a + b if len(running["target"].get("states", ["a", "b"])) == 2 else b
        value -= scale / 2 * grid.cell_volume * float(time @ np.sum((total - target) ** 2, axis=1))
    cost = section.get("control_cost", {"kind": "l2", "epsilon": problem.data.get("epsilon", 0.0)})
    epsilon = cost["epsilon"]
    penalty = np.sum(controls) if cost["kind"] == "l1" else np.sum(controls**2)
    return value - epsilon * problem.interval * penalty


@pytest.mark.parametrize("plane", [False, True], ids=["line", "plane"])
@pytest.mark.parametrize("term", list(TERMS))
def test_value_gradient_and_hessian_equal_casadi_automatic_differentiation(plane, term):
    problem = build(plane, term)
    reduced = reduced_problem(problem)
    controls = controls_for(problem, 7)
    point = reduced.at(controls)
    value, gradient, hessian = casadi_reference(reduced, controls)
    expected = by_hand(problem, reduced, controls, plane)
    np.testing.assert_allclose(point.J_eps, expected, rtol=1e-12)
    np.testing.assert_allclose(point.J_eps, value, rtol=1e-12)
    np.testing.assert_allclose(point.gradient, gradient, rtol=1e-8, atol=1e-8 * np.abs(gradient).max())
    ours = point.hessian()
    np.testing.assert_allclose(ours, hessian, rtol=1e-8, atol=1e-8 * np.abs(hessian).max())
    np.testing.assert_array_equal(ours, ours.T)


@pytest.mark.parametrize("plane", [False, True], ids=["line", "plane"])
def test_the_second_order_taylor_remainder_falls_like_the_cube(plane):
    problem = build(plane, "all")
    reduced = reduced_problem(problem)
    u = controls_for(problem, 8)
    direction = np.random.default_rng(9).normal(size=u.shape)
    point = reduced.at(u)
    slope = np.sum(point.gradient * direction)
    curvature = direction.ravel() @ point.hessian() @ direction.ravel()
    steps = (4e-2, 2e-2, 1e-2)
    remainders = [
        abs(reduced.objective_value(u + h * direction) - point.J_eps - h * slope - h * h / 2 * curvature) for h in steps
    ]
    orders = np.log2(np.array(remainders[:-1]) / np.array(remainders[1:]))
    np.testing.assert_allclose(orders, 3.0, atol=0.15)


def test_the_old_keys_are_bit_identical_to_the_objective_section():
    old = two_state_problem(cells=20, intervals=5)
    data = copy.deepcopy(old.data)
    weight = data["states"][1].pop("weight")
    data["objective"] = {
        "terminal": {"weight": {"b": weight}},
        "control_cost": {"kind": "l2", "epsilon": data.pop("epsilon")},
    }
    new = popocp.build_problem(data, "objective.yaml")
    controls = controls_for(old, 10)
    a, b = reduced_problem(old).at(controls), reduced_problem(new).at(controls)
    assert a.J_eps == b.J_eps and a.J == b.J
    np.testing.assert_array_equal(a.gradient, b.gradient)
    np.testing.assert_array_equal(a.hessian(), b.hessian())


def test_a_terminal_weight_in_both_places_is_summed():
    old = two_state_problem(cells=20, intervals=5)
    data = copy.deepcopy(old.data)
    data["objective"] = {"terminal": {"weight": {"b": 1.0, "a": 2.0}}}
    new = popocp.build_problem(data, "objective.yaml")
    controls = controls_for(old, 11)
    mass = reduced_problem(old).forward(controls)[-1]
    size = mass.size // 2
    added = reduced_problem(new).at(controls).J - reduced_problem(old).at(controls).J
    cell = old.grid().cell_volume
    np.testing.assert_allclose(added, cell * (mass[size:].sum() + 2 * mass[:size].sum()), rtol=1e-12)


def test_the_time_weights_are_the_trapezoid_rule_over_t():
    np.testing.assert_allclose(DiscreteObjective.time_weights(4), [0.125, 0.25, 0.25, 0.25, 0.125])
    assert DiscreteObjective.time_weights(7).sum() == pytest.approx(1.0, abs=1e-15)


def test_l1_control_on_its_lower_bound_inside_the_dead_zone_is_lower():
    """With l1, Ĩ = Ī + ε: a control on its lower bound with 0 < −Ī < ε satisfies eq. (17)."""
    problem = build(False, "l1")
    assert isinstance(problem.objective.control_cost, ControlCostL1)
    epsilon = problem.objective.control_cost.epsilon
    control = problem.controls[0]
    values = np.full(problem.intervals, control.lower)
    average = np.full(problem.intervals, -0.5 * epsilon)  # negative, inside the dead zone
    n = 4
    samples = np.full(problem.intervals * n + 1, -0.5 * epsilon)
    check = _check_control(control, values, average, samples, problem, CheckOptions(), n)
    assert check.counts()["lower"] == problem.intervals and not check.violations
    l2 = two_state_problem(cells=20, intervals=5, epsilon=epsilon)  # the same numbers with l2: Ĩ = Ī < 0
    check = _check_control(control, values, average, samples, l2, CheckOptions(), n)
    assert len(check.violations) == problem.intervals


BAD = {
    "unknown term": (lambda d: d.update(objective={"terminal": {"mass": 1}}), "objective.terminal.mass"),
    "negative target": (
        lambda d: d.update(objective={"terminal": {"target": {"density": "x - 1"}}}),
        "objective.terminal.target.density",
    ),
    "target of zero integral": (
        lambda d: d.update(objective={"running": {"target": {"density": 0}}}),
        "finite positive integral",
    ),
    "unknown state in target": (
        lambda d: d.update(objective={"terminal": {"target": {"density": 1, "states": ["parked"]}}}),
        "unknown state 'parked'",
    ),
    "a state twice in a target": (
        lambda d: d.update(objective={"running": {"target": {"density": 1, "states": ["stop", "stop"]}}}),
        "objective.running.target.states[1]: state 'stop' is listed twice",
    ),
    "a target of huge scale": (
        lambda d: d.update(objective={"terminal": {"target": {"density": 1, "scale": 1e300}}}),
        "objective.terminal.target.scale: 1e+300 is greater than the maximum of 1e+100",
    ),
    "unknown state in weight": (
        lambda d: d.update(objective={"running": {"weight": {"parked": 1}}}),
        "unknown state 'parked'",
    ),
    "negative l1 epsilon": (
        lambda d: (d.pop("epsilon"), d.update(objective={"control_cost": {"kind": "l1", "epsilon": -1e-3}})),
        "epsilon must be >= 0",
    ),
    "epsilon and control cost": (
        lambda d: d.update(objective={"control_cost": {"kind": "l1", "epsilon": 1e-3}}),
        "not both",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_objectives_exit_2_with_one_line(case, tmp_path, capsys, monkeypatch):
    from .test_cli_errors import assert_one_error_line, run, write_spec

    monkeypatch.chdir(tmp_path)
    mutate, needle = BAD[case]
    spec = write_spec(tmp_path, mutate)
    code, out, err = run(capsys, ["solve", spec])
    assert code == 2 and out == ""
    assert_one_error_line(err, needle)


def test_wasserstein1_on_a_line_is_the_shift_of_a_box_and_the_integral_of_the_cdfs():
    box, shifted = np.zeros(40), np.zeros(40)
    box[:10], shifted[5:15] = 1.0, 3.0  # normalised to unit mass: the same box moved by 0.5
    assert wasserstein1_line(box, shifted, 0.1) == pytest.approx(0.5, rel=1e-13)
    rng = np.random.default_rng(12)
    a, b = rng.uniform(0, 1, 30), rng.uniform(0, 1, 30)
    x = np.linspace(0.0, 3.0, 30 * 1000 + 1)  # F − F* on a fine mesh, linear between the cell edges
    edges = np.linspace(0.0, 3.0, 31)
    difference = np.interp(x, edges, np.concatenate([[0], np.cumsum(a) / a.sum() - np.cumsum(b) / b.sum()]))
    reference = np.sum(np.abs(difference[1:]) + np.abs(difference[:-1])) / 2 * (x[1] - x[0])
    assert wasserstein1_line(a, b, 0.1) == pytest.approx(reference, rel=1e-6)


def test_distances_in_the_plane_are_the_mean_of_the_marginals():
    rng = np.random.default_rng(13)
    fx, fy, gx, gy = rng.uniform(0.1, 1, 8), rng.uniform(0.1, 1, 6), rng.uniform(0.1, 1, 8), rng.uniform(0.1, 1, 6)
    out = distances(np.outer(fx, fy), np.outer(gx, gy), (0.5, 0.25))
    expected = (wasserstein1_line(fx, gx, 0.5) + wasserstein1_line(fy, gy, 0.25)) / 2
    assert out["wasserstein1"] == pytest.approx(expected, rel=1e-12)
    residual = np.outer(fx, fy) - np.outer(gx, gy)
    assert out["l1"] == pytest.approx(0.125 * np.abs(residual).sum(), rel=1e-12)
    assert out["relative_l2"] == pytest.approx(np.linalg.norm(residual) / np.linalg.norm(np.outer(gx, gy)), rel=1e-12)
    assert distances(np.outer(gx, gy), np.outer(gx, gy), (0.5, 0.25)) == {
        "relative_l2": 0.0,
        "l1": 0.0,
        "wasserstein1": 0.0,
    }


def small_spec(tmp_path, **objective) -> tuple[dict, str]:
    data = copy.deepcopy(two_state_problem(cells=20, intervals=5).data)
    data["objective"] = objective
    if "control_cost" in objective:
        del data["epsilon"]
    path = tmp_path / "tracking.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return data, str(path)


def test_tracking_distances_in_the_summary_the_cli_and_both_transcriptions(tmp_path, capsys, monkeypatch):
    from .test_cli_errors import run

    monkeypatch.chdir(tmp_path)
    data, path = small_spec(
        tmp_path,
        terminal={"target": {"density": TARGET_1D, "states": ["b"]}},
        running={"target": {"density": TARGET_1D}},
    )
    problem = popocp.build_problem(data, path)
    reduced, shooting = (popocp.solve(problem, transcription=name) for name in ("reduced", "multiple_shooting"))
    assert reduced.success and shooting.success
    np.testing.assert_allclose(shooting.J_eps, reduced.J_eps, rtol=1e-6)
    terms = reduced.summary()["tracking"]
    assert [t["term"] for t in terms] == ["terminal.target", "running.target"]
    final = reduced.rho[:, -1, :]
    target = problem.grid().cell_averages(problem.objective.terminal[1].density)
    np.testing.assert_allclose(terms[0]["l1"], problem.grid().dx * np.abs(final[1] - target).sum(), rtol=1e-12)
    assert "tracking" not in popocp.solve(two_state_problem(cells=20, intervals=5)).summary()
    code, out, err = run(capsys, ["solve", path, "--no-figures", "--quiet", "-o", tmp_path / "run"])
    assert code == 0, err
    assert "tracking     terminal.target at T: relative L2" in out
    assert "tracking" in json.loads((tmp_path / "run" / "summary.json").read_text())


def test_the_checker_counts_the_running_terms_in_j_and_the_hamiltonian():
    """H(t_j) = −p_jᵀ A(u_k) ρ_j − (1/T) φ(ρ_j), with the adjoint that has the running sources."""
    problem = build(False, "running.target")
    controls = controls_for(problem, 14)
    report = popocp.check(problem, controls)
    reduced = reduced_problem(problem)
    sampled = dataclasses.replace(reduced, steps=max(reduced.steps, CheckOptions().substeps))  # the checker's steps
    assert report.J == pytest.approx(sampled.at(controls).J, rel=1e-12)
    n = sampled.steps
    states, costates = sampled.forward(controls, substeps=True), sampled.adjoint(controls, substeps=True)
    expected = []
    for j in range(problem.intervals * n):
        rate = sampled.operators.at(controls[j // n]) @ states[j]
        residual = (
            states[j, : states.shape[1] // 2]
            + states[j, states.shape[1] // 2 :]
            - problem.grid().cell_averages(problem.objective.running[0].density)
        )
        running = -1.5 / 2 * problem.grid().dx * residual @ residual / problem.horizon
        expected.append(-costates[j] @ rate - running)
    np.testing.assert_allclose(report.hamiltonian, expected, rtol=1e-10, atol=1e-14)


def test_a_rate_factor_scales_the_control_cost_of_the_objective_section():
    """Rates ×f: the cost ε u of l1 becomes (ε/f) (f u); ε u² of l2 becomes (ε/f²) (f u)²."""
    from popocp.control.disturbances import parse_disturbances
    from popocp.control.receding_horizon import true_problem

    for kind, expected in (("l1", 1e-3 / 2), ("l2", 1e-3 / 4)):
        data = copy.deepcopy(two_state_problem(cells=20, intervals=5).data)
        del data["epsilon"]
        data["objective"] = {"control_cost": {"kind": kind, "epsilon": 1e-3}}
        problem = popocp.build_problem(data, "scaled.yaml")
        true = true_problem(problem, parse_disturbances(problem, ["rate_factor=2"]))
        assert type(true.objective.control_cost) is type(problem.objective.control_cost)
        assert true.objective.epsilon == pytest.approx(expected, rel=1e-15)


def test_the_monte_carlo_report_has_j_fine_with_the_running_terms():
    problem = build(False, "all")
    controls = controls_for(problem, 15)
    run = popocp.simulate(problem, controls, robots=1000, seed=1)
    fine = popocp.evaluate(problem, controls, cells=problem.discretization.fine_shape)
    assert run.J_fine == pytest.approx(fine.J, rel=1e-12)


def test_the_robots_estimate_every_term():
    """A running weight is a mean over robots (its 99% interval holds the fine PDE's value, same time rule);
    a terminal target is the histogram's plug-in value, close to the PDE's."""
    data = yaml.safe_load((ROOT / "problems" / "milutinovic_lima_2006.yaml").read_text())
    data["objective"] = {
        "running": {"weight": {"stop": "1"}},
        "terminal": {"target": {"density": "exp(-(x-1.75)**2/0.02)/sqrt(0.02*pi)", "states": ["stop"]}},
    }
    problem = popocp.build_problem(data).with_settings({"discretization.cells": 64, "intervals": 30})
    controls = np.tile([0.5, 0.2, 0.8], (30, 1))
    run = popocp.simulate(problem, controls, robots=40_000, seed=3)
    rows = {row["term"]: row for row in run.terms}
    weight = rows["running.weight"]
    assert abs(weight["robots"] - weight["pde_fine"]) <= 2.576 * weight["standard_error"]
    target = rows["terminal.target"]
    assert target["standard_error"] is None and abs(target["robots"] - target["pde_fine"]) <= 0.05 * abs(
        target["pde_fine"]
    )
    assert run.summary()["terms"] == list(run.terms)
