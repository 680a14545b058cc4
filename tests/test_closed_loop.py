"""Closed loop: re-plans against the principle of optimality, common random numbers, each disturbance, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

import popocp
from popocp.cli import main
from popocp.control.disturbances import Disturbances, check_disturbances, parse_disturbances
from popocp.control.receding_horizon import _replan, true_problem
from popocp.errors import SpecError

from .conftest import PAPER_SPEC, two_state_problem


@pytest.fixture(scope="module")
def paper():
    problem = popocp.load(PAPER_SPEC, ["discretization.cells=48", "multistart.shifts=[]"])
    return problem, popocp.solve(problem, "indirect")


@pytest.fixture(scope="module")
def small():
    problem = two_state_problem(cells=20, intervals=10)
    return problem, popocp.solve(problem, "indirect")


def test_a_replan_from_the_exact_density_reproduces_the_rest_of_the_plan(paper):
    """The principle of optimality on the discretised problem: the tail of an optimum is optimal from its state."""
    problem, plan = paper
    disc = problem.discretize()
    objective = problem.objective.on(disc, problem.interval)
    states = popocp.evaluate(problem, plan.controls).states
    for k in (20, 55, 90):
        again = _replan(problem, disc, objective, states[k], k, plan.controls[k:], None)
        np.testing.assert_allclose(again, plan.controls[k:], atol=1e-6)


def test_nominal_closed_loop_keeps_the_plan_and_its_J(paper):
    """Without disturbance, re-plans from 20 000 robots' histogram move a switch by at most one interval."""
    problem, plan = paper
    study = popocp.closed_loop(problem, robots=20_000, replicas=2, seed=1, plan=plan)
    again = popocp.evaluate(problem, study.runs["closed_loop"].schedule)
    for name, times in plan.switching_times.items():
        assert len(again.switching_times[name]) == len(times)
        np.testing.assert_allclose(again.switching_times[name], times, atol=problem.interval + 1e-9)
    assert again.J == pytest.approx(plan.J, abs=2e-3)
    change, (low, _high) = study.change("closed_loop")
    assert abs(change) < 5e-3 and low < 5e-3  # no worse than open loop beyond the noise
    assert study.open_loop_exact is None and study.perfect_knowledge is None


@pytest.mark.parametrize(
    "disturbance",
    [
        [],
        ["command_loss=0.4"],
        ["failure_rate=0.5"],
        ["speed_spread=0.3"],
        ["observed_fraction=0.2"],
        ["speed_factor.a=0.7", "rate_factor=1.5"],
        ["initial_shift=0.3"],
    ],
)
def test_common_random_numbers_identical_policies_give_identical_robots(small, disturbance):
    """Re-planning only at the end (M = K) makes the closed loop the open loop: then every replica must be equal."""
    problem, plan = small
    study = popocp.closed_loop(
        problem, robots=3_000, replicas=2, seed=5, replan_every=problem.intervals, disturbances=disturbance, plan=plan
    )
    np.testing.assert_array_equal(study.runs["closed_loop"].J, study.runs["open_loop"].J)
    assert study.runs["open_loop"].J[0] != study.runs["open_loop"].J[1]  # the replicas differ


def test_a_zero_failure_rate_is_bit_identical_to_none(small):
    problem, plan = small
    runs = [
        popocp.closed_loop(problem, robots=3_000, replicas=1, seed=2, plan=plan, disturbances=d)
        for d in ([], ["failure_rate=0"], {"command_loss": 0.0, "speed_spread": 0, "observed_fraction": 1})
    ]
    for other in runs[1:]:
        for name in ("open_loop", "closed_loop"):
            np.testing.assert_array_equal(other.runs[name].J, runs[0].runs[name].J)


def test_robots_that_fail_at_once_stay_where_they_started(small):
    """A failure rate of 1000/h halts nearly every robot within seconds: J is the initial positions' weight."""
    problem, plan = small
    stopped = popocp.closed_loop(
        problem, robots=4_000, replicas=1, seed=3, plan=plan, disturbances=["failure_rate=1000"]
    )
    # the robots start in state a, whose weight is zero: J of robots that never switch is 0
    assert stopped.runs["open_loop"].J[0] == pytest.approx(0.0, abs=2e-3)


def test_lost_commands_keep_the_first_rates(small):
    """Missing (nearly) every broadcast, robots keep the first interval's rates: the PDE under u ≡ u_0."""
    problem, plan = small
    study = popocp.closed_loop(
        problem, robots=40_000, replicas=1, seed=4, plan=plan, disturbances=["command_loss=0.999999"]
    )
    constant = popocp.evaluate(problem, np.tile(plan.controls[0], (problem.intervals, 1))).J
    assert study.runs["open_loop"].J[0] == pytest.approx(constant, abs=4 / np.sqrt(40_000))


def test_slow_robots_follow_the_true_model_and_feedback_recovers(paper):
    problem, plan = paper
    study = popocp.closed_loop(
        problem, robots=40_000, replicas=2, seed=6, plan=plan, disturbances={"speed_factor": 0.8}, method="indirect"
    )
    # the open-loop robots agree with the PDE of the true model (4 standard errors of 40 000 robots)
    assert np.mean(study.runs["open_loop"].J) == pytest.approx(study.open_loop_exact, abs=0.03)
    assert study.perfect_knowledge > study.open_loop_exact + 0.2
    assert study.recovered("closed_loop") > 0.8


def test_true_problem_absorbs_the_rate_factor_into_the_controls(paper):
    problem, plan = paper
    true = true_problem(problem, parse_disturbances(problem, ["rate_factor=2"]))
    assert [c.upper for c in true.controls] == [4.0, 4.0, 4.0]
    assert true.objective.epsilon == pytest.approx(problem.objective.epsilon / 4)
    # the commanded u under doubled rates is the nominal model under 2u (with its bounds doubled to allow 2u)
    doubled = problem.with_settings({f"controls[{i}].max": 4.0 for i in range(3)})
    assert popocp.evaluate(true, 2 * plan.controls).J == pytest.approx(
        popocp.evaluate(doubled, 2 * plan.controls).J, rel=1e-12
    )
    assert true_problem(problem, parse_disturbances(problem, ["command_loss=0.3"])) is None


def test_positions_only_infers_the_states(paper):
    problem, plan = paper
    full = popocp.closed_loop(problem, robots=20_000, replicas=1, seed=8, plan=plan, disturbances=["speed_factor=0.8"])
    positions = popocp.closed_loop(
        problem,
        robots=20_000,
        replicas=1,
        seed=8,
        plan=plan,
        disturbances=["speed_factor=0.8"],
        observe="positions",
        estimate=True,
    )
    assert positions.runs["closed_loop"].J[0] == pytest.approx(full.runs["closed_loop"].J[0], abs=0.03)
    scale = positions.runs["closed_loop_estimated"].speed_scale
    assert scale[0] == pytest.approx(0.8, abs=0.02)  # left; no robot moves right (u2 ≡ 0), stop does not move
    assert scale[1] == scale[2] == 1.0


def test_disturbance_parsing_and_its_errors():
    problem = two_state_problem()
    assert parse_disturbances(problem, []) == Disturbances.none(problem)
    parsed = parse_disturbances(problem, ["speed_factor.b=0.5", "command_loss=1e-1", "initial_shift=-0.2"])
    assert parsed.speed_factor == (1.0, 0.5) and parsed.command_loss == 0.1 and parsed.initial_shift == (-0.2,)
    for bad, message in (
        (["speed=1"], "unknown disturbance"),
        (["command_loss=1"], "outside"),
        (["speed_factor.c=1"], "unknown state"),
        (["failure_rate=-1"], "outside"),
        (["observed_fraction=0"], "outside"),
        (["speed_factor=.nan"], "outside"),
        (["speed_factor=.inf"], "outside"),
        (["rate_factor=abc"], "must be a number"),
        (["rate_factor=1e-300"], "outside"),  # the true model divides ε by its square
        (["speed_factor=0.01"], "outside"),
        (["initial_shift=[1, 2]"], "one shift per axis"),
    ):
        with pytest.raises(SpecError, match=message):
            parse_disturbances(problem, bad)


@pytest.mark.parametrize(
    "changes, parsed",
    [
        ({"speed_factor": (-1.0, 1.0)}, ["speed_factor.a=-1"]),
        ({"speed_factor": (1.0, 20.0)}, ["speed_factor.b=20"]),
        ({"speed_factor": (1.0, float("nan"))}, ["speed_factor.b=.nan"]),
        ({"rate_factor": 0.0}, ["rate_factor=0"]),
        ({"command_loss": 1.0}, ["command_loss=1"]),
        ({"failure_rate": -1.0}, ["failure_rate=-1"]),
        ({"observed_fraction": 0.0}, ["observed_fraction=0"]),
        ({"speed_spread": 2.0}, ["speed_spread=2"]),
        ({"initial_shift": (5.0,)}, ["initial_shift=5"]),
        ({"rate_factor": "2"}, ["rate_factor='2'"]),
    ],
)
def test_a_disturbances_object_is_checked_with_the_rules_of_the_strings(changes, parsed):
    """A Disturbances given as such is refused with the parser's message (at the same key), not run."""
    problem = two_state_problem()
    with pytest.raises(SpecError) as from_strings:
        parse_disturbances(problem, parsed)
    given = Disturbances(**{"speed_factor": (1.0, 1.0), **changes})
    with pytest.raises(SpecError) as from_object:
        check_disturbances(problem, given)
    assert (from_object.value.path, from_object.value.reason) == (from_strings.value.path, from_strings.value.reason)
    assert "\n" not in str(from_object.value)


def test_a_disturbances_object_of_the_wrong_shape_is_one_line(small):
    problem, plan = small
    for factors in ((1.0,), (1.0, 1.0, 1.0), 2.0):
        with pytest.raises(SpecError, match=r"speed_factor: give one speed factor per state \(2: a, b\)"):
            popocp.closed_loop(problem, plan=plan, robots=100, replicas=1, disturbances=Disturbances(factors))
    with pytest.raises(SpecError, match=r"initial_shift: give one shift per axis \(1\)"):
        check_disturbances(problem, Disturbances((1.0, 1.0), initial_shift=(0.1, 0.1)))
    with pytest.raises(TypeError, match="must be a Disturbances"):
        check_disturbances(problem, {"speed_factor": 1.0})
    good = Disturbances((np.float64(0.5), 1), rate_factor=2, initial_shift=(np.float64(-0.2),))
    checked = check_disturbances(problem, good)
    assert checked == parse_disturbances(problem, ["speed_factor.a=0.5", "rate_factor=2", "initial_shift=-0.2"])
    assert all(type(f) is float for f in (*checked.speed_factor, checked.rate_factor, *checked.initial_shift))
    study = popocp.closed_loop(problem, plan=plan, robots=200, replicas=1, disturbances=good)
    assert study.disturbances == checked


def test_the_closed_loop_is_on_the_scale_of_the_initial_mass(small):
    """Initial densities of mass 0.5: each robot carries 0.5/N, so that the open loop's J is the PDE's and the
    observer's densities (re-plans, snapshots) carry the mass. The references: the PDE of the plan, and the same
    robots (the same seed: halving the sampling CDF is exact) at mass 1."""
    problem, plan = small
    with pytest.warns(popocp.SpecWarning, match="integrate to 0.5"):
        half = two_state_problem(cells=20, intervals=10, initial="0.5*exp(-(x-1.5)**2/(2*0.04))/sqrt(2*pi*0.04)")
    study = popocp.closed_loop(half, plan=plan, robots=20_000, replicas=4, seed=2)
    unit = popocp.closed_loop(problem, plan=plan, robots=20_000, replicas=4, seed=2)
    open_loop = study.runs["open_loop"]
    np.testing.assert_allclose(open_loop.J, 0.5 * unit.runs["open_loop"].J, rtol=1e-12)
    np.testing.assert_allclose(open_loop.snapshots, 0.5 * unit.runs["open_loop"].snapshots, rtol=1e-12)
    pde = popocp.evaluate(half, plan.controls)
    assert pde.J == pytest.approx(0.5 * popocp.evaluate(problem, plan.controls).J, rel=1e-9)
    assert abs(open_loop.J.mean() - pde.J) < 4 * open_loop.J.std(ddof=1) / 2 + 5e-3
    # the re-plans from densities of mass 0.5 keep the plan's J on the PDE's scale
    closed = study.runs["closed_loop"]
    assert popocp.evaluate(half, closed.schedule).J == pytest.approx(pde.J, abs=5e-3)
    np.testing.assert_allclose(closed.snapshots.sum(axis=(1, 2)) * half.grid().dx, 0.5, atol=1e-9)


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["--disturb", "wind=3"], "unknown disturbance"),
        (["--disturb", "command_loss=1.5"], "outside"),
        (["--replan-every", "0"], "replan_every"),
        (["--robots", "0"], "robots"),
        (["--replicas", "0"], "replicas"),
        (["--seed", "-1"], "seed"),
        (["--robots", "10000000", "--replicas", "11"], "robots × replicas"),
        (["--disturb", "rate_factor=1e-160"], "rate_factor: 1e-160 is outside [0.1, 10]"),
    ],
)
def test_bad_input_exits_2(tmp_path, capsys, arguments, message):
    assert main(["closed-loop", str(PAPER_SPEC), *arguments, "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("popocp: error: ") and message in err[0]
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "setting, message",
    [
        (
            "closed_loop.disturbances={speed_factor: {nosuch: 2}}",
            "closed_loop.disturbances.speed_factor.nosuch: unknown state 'nosuch'",
        ),
        ("closed_loop.disturbances={initial_shift: [1, 2]}", "closed_loop.disturbances.initial_shift: give one shift"),
        ("closed_loop.replan_every=1000", "closed_loop.replan_every: must be from 1 to the 100 intervals (got 1000)"),
        ("closed_loop.robots=0", "closed_loop.robots: 0 is less than the minimum of 1"),  # the schema
    ],
)
def test_a_bad_setting_of_the_spec_section_is_named_in_the_spec(tmp_path, capsys, setting, message):
    """They were blamed on --disturb, or on 'closed loop', flags and arguments that were not given."""
    assert main(["closed-loop", str(PAPER_SPEC), "--set", setting, "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"popocp: error: {PAPER_SPEC}:") and message in err[0]
    assert not (tmp_path / "x").exists()


def test_a_stationary_design_has_no_closed_loop(tmp_path, capsys):
    spec = PAPER_SPEC.parent / "stationary_coverage.yaml"
    assert main(["closed-loop", str(spec), "--replan-every", "1", "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "horizon: a stationary design has no horizon to re-plan over" in err[0]
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "keywords, message",
    [
        ({"robots": "100"}, "robots: must be a whole number"),
        ({"replicas": 2.5}, "replicas: must be a whole number"),
        ({"seed": 1.5}, "seed: must be a whole number"),
        ({"replan_every": True}, "replan_every: must be a whole number"),
        ({"estimate": "no"}, "estimate: must be true or false"),
    ],
)
def test_wrong_types_of_the_settings_are_refused(small, keywords, message):
    problem, plan = small
    with pytest.raises(SpecError, match=message):
        popocp.closed_loop(problem, plan=plan, **keywords)


def test_whole_floats_in_the_spec_section_are_counts(small):
    """The schema takes 100.0 as an integer; the section's counts then act as 100."""
    problem, plan = small
    spec = popocp.build_problem({**problem.data, "closed_loop": {"robots": 300.0, "replicas": 1.0, "seed": 2.0}})
    study = popocp.closed_loop(spec, plan=plan)
    assert (study.robots, study.replicas, study.seed) == (300, 1, 2)
    assert all(isinstance(v, int) for v in (study.robots, study.replicas, study.seed))


def test_positions_refused_where_states_move_alike(tmp_path):
    problem = two_state_problem(va=0.0, vb=0.0)
    with pytest.raises(SpecError, match="move alike"):
        popocp.closed_loop(problem, robots=10, observe="positions")
    with pytest.raises(
        SpecError,
        match=r"move alike, so their robots cannot be told apart from positions \(--estimate\); leave out --estimate",
    ):
        popocp.closed_loop(problem, robots=10, estimate=True)


def test_cli_writes_the_study(tmp_path, capsys):
    spec = tmp_path / "spec.yaml"
    spec.write_text(
        PAPER_SPEC.read_text() + "closed_loop:\n  robots: 5000\n  replicas: 2\n  disturbances:\n"
        "    speed_factor: {left: 0.8}\n"
    )
    code = main(
        [
            "closed-loop",
            str(spec),
            "--set",
            "discretization.cells=32",
            "--set",
            "multistart.shifts=[]",
            "--method",
            "indirect",
            "--replan-every",
            "10",
            "-o",
            str(tmp_path / "out"),
        ]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "| closed loop |" in out and "speed_factor left 0.8" in out
    summary = json.loads((tmp_path / "out" / "closed_loop.json").read_text())
    assert summary["robots"] == 5000 and summary["replicas"] == 2 and summary["replans"] == 2 * 9
    assert summary["disturbances"]["speed_factor"]["left"] == 0.8
    for key in ("J_mean", "J_ci95", "J"):
        assert key in summary["open_loop"] and key in summary["closed_loop"]
    assert set(summary["replan_time_s"]) == {"median", "p95", "max"}
    header = (tmp_path / "out" / "controls_closed_loop.csv").read_text().splitlines()[0]
    assert header == "t_start,t_end,u1,u2,u3"
    assert (tmp_path / "out" / "closed_loop.png").read_bytes().startswith(b"\x89PNG")


def test_the_spec_section_sets_the_settings_and_the_arguments_override_it(small, capsys):
    """``closed_loop:`` in the spec replaces the schema's defaults; a keyword replaces both; ``--help`` names them."""
    from popocp.spec.validation import section_defaults

    problem, plan = small
    defaults = section_defaults("popocp.spec", "closed_loop")
    assert defaults == {
        "robots": 100_000, "replicas": 4, "seed": 0, "replan_every": 5, "observe": "full", "estimate": False
    }  # fmt: skip
    section = {"robots": 500, "replicas": 2, "seed": 3, "replan_every": 4}
    spec = popocp.build_problem({**problem.data, "closed_loop": section}, problem.source)
    study = popocp.closed_loop(spec, plan=plan)
    assert (study.robots, study.replicas, study.seed, study.replan_every, study.observe) == (500, 2, 3, 4, "full")
    again = popocp.closed_loop(spec, plan=plan, replicas=1, seed=4)
    assert (again.robots, again.replicas, again.seed, again.replan_every) == (500, 1, 4, 4)
    with pytest.raises(SystemExit):
        main(["closed-loop", "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    for key in ("robots", "replicas", "seed", "replan_every", "observe"):
        assert f"(default: the spec's closed_loop.{key}, else {defaults[key]})" in shown


def test_displacements_across_the_seam_of_a_periodic_axis_are_short(tmp_path):
    """A robot at 3.05 that moves 0.1 on the ring [1.9, 3.1] is seen at 1.95: it moved +0.1, not −1.1."""
    from popocp.control.receding_horizon import shortest_displacements

    problem = popocp.load(PAPER_SPEC, ["domain.x=[1.9, 3.1]", "domain.boundary=periodic"])
    moved = shortest_displacements(problem, np.array([[1.95 - 3.05], [3.05 - 1.95], [0.3], [-0.3]]))
    np.testing.assert_allclose(moved[:, 0], [0.1, -0.1, 0.3, -0.3], atol=1e-12)
    outflow = popocp.load(PAPER_SPEC)
    np.testing.assert_array_equal(shortest_displacements(outflow, np.array([[-1.1]]))[:, 0], [-1.1])


def test_speeds_fitted_on_a_ring_are_the_true_ones():
    """Positions only, on a periodic axis where many robots cross the seam between the two looks: the fitted
    speed factors of the moving states are 1 (the model is right), within the robots' noise."""
    settings = ["discretization.cells=32", "intervals=10", "multistart.shifts=[]", "domain.x=[1.9, 3.1]"]
    problem = popocp.load(PAPER_SPEC, [*settings, "domain.boundary=periodic"])
    study = popocp.closed_loop(problem, robots=2000, replicas=1, estimate=True, observe="positions", replan_every=2)
    fitted = study.summary()["closed_loop_estimated"]["speed_scale_replica_0"]
    assert fitted["left"] == pytest.approx(1.0, abs=0.05) and fitted["right"] == pytest.approx(1.0, abs=0.05)


def test_disturbances_and_plan_of_the_wrong_kind_are_one_line(small):
    problem, plan = small
    with pytest.raises(SpecError, match="disturbances: give KEY=VALUE strings"):
        popocp.closed_loop(problem, plan=plan, disturbances=[1, 2])
    longer = popocp.solve(problem.with_settings({"intervals": 20}), "indirect")
    with pytest.raises(SpecError, match=r"plan: must be a Result of this problem, with controls of shape \(10, 2\)"):
        popocp.closed_loop(problem, plan=longer)
    none = popocp.closed_loop(problem, plan=plan, robots=200, replicas=1, disturbances=None)
    one = popocp.closed_loop(problem, plan=plan, robots=200, replicas=1, disturbances="failure_rate=0.2")
    assert none.disturbances == Disturbances.none(problem) and one.disturbances.failure_rate == 0.2


def test_no_more_local_workers_than_replicas_are_started(small, monkeypatch):
    """--workers 4 with one replica started four worker processes, three of them idle."""
    from popocp.control import receding_horizon

    problem, plan = small
    asked = []

    class Recording(receding_horizon.Executor):
        def __init__(self, workers, *arguments, **keywords):
            asked.append(workers)
            super().__init__(1, *arguments, **keywords)  # run here: the count asked for is what is tested

    monkeypatch.setattr(receding_horizon, "Executor", Recording)
    popocp.closed_loop(problem, plan=plan, robots=200, replicas=1, workers=4)
    popocp.closed_loop(problem, plan=plan, robots=200, replicas=3, workers=2)
    assert asked == [1, 2]
