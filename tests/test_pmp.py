"""The minimum-principle checker: optimum passes, wrong controls fail where they are wrong, a closed form."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import popocp
from popocp.analysis.pmp import CheckOptions, check
from popocp.cli import main
from popocp.io import write_controls_csv

from .conftest import PAPER_SPEC, two_state_problem

COARSE = ["discretization.cells=50", "multistart.shifts=[]"]


@pytest.fixture(scope="module")
def paper_optimum():
    problem = popocp.load(PAPER_SPEC, COARSE)
    return popocp.solve(problem, "indirect")


def test_optimum_passes_and_switches_sit_at_the_zeros_of_I(paper_optimum):
    report = check(paper_optimum)
    assert report.ok, report.text()
    for control in report.controls_checked:
        assert len(control.jumps) == len(control.jump_offsets)
        for offset in control.jump_offsets:
            assert offset is not None and abs(offset) <= paper_optimum.problem.interval
    u2 = report.controls_checked[1]
    assert u2.counts()["lower"] == paper_optimum.problem.intervals  # u2 ≡ 0 with I_2 > 0 throughout


def test_a_flipped_block_is_reported_at_its_intervals(paper_optimum):
    controls = paper_optimum.controls.copy()
    block = np.flatnonzero(controls[:, 0] > 1.9)[10:16]  # six intervals in the middle of u1's on-arc
    controls[block, 0] = 0.0
    report = check(paper_optimum.problem, controls)
    assert not report.ok
    violations = set(report.controls_checked[0].violations)
    assert violations and violations <= set(block)
    assert len(violations) >= len(block) - 2  # the block's ends may become switching intervals


def test_the_constant_guess_violates_almost_everywhere(paper_optimum):
    problem = paper_optimum.problem
    report = check(problem, problem.default_guess())
    assert not report.ok
    assert report.violations >= problem.intervals  # interior values where I ≠ 0, on most intervals


def closed_form_problem(intervals: int = 40, horizon: float = 2.0, rate: float = 2.0) -> popocp.Problem:
    """a →(u) b →(1) c with weights 0.5, 1, 0 and zero velocities.

    The adjoint (p = −π) gives p_b(t) = e^{−(T−t)}; with u = U after the switch,
    p_a(τ) = 0.5 e^{−Uτ} + U (e^{−τ} − e^{−Uτ})/(U − 1) with τ = T − t. The switch is where
    p_a = p_b: τ* = ln((U + 1)/2)/(U − 1); u = 0 before it and U after.
    """
    return popocp.build_problem(
        {
            "name": "chain",
            "domain": {"x": [0, 1]},
            "horizon": horizon,
            "intervals": intervals,
            "epsilon": 0.0,
            "states": [
                {"name": "a", "velocity": 0, "initial": 1, "weight": 0.5},
                {"name": "b", "velocity": 0, "weight": 1},
                {"name": "c", "velocity": 0},
            ],
            "controls": [{"name": "u", "min": 0, "max": rate}],
            "transitions": [{"from": "a", "to": "b", "rate": "u"}, {"from": "b", "to": "c", "rate": 1.0}],
            "discretization": {"cells": 4},
            "solver": {"ipopt": {"tol": 1e-12}},
        },
        "chain.yaml",
    )


def test_closed_form_switch_is_found_by_the_solvers_and_the_checker():
    problem = closed_form_problem()
    switch = problem.horizon - math.log(1.5)  # U = 2: τ* = ln(3/2)
    for method in ("direct", "indirect"):
        result = popocp.solve(problem, method)
        (found,) = result.switching_times["u"]
        # piecewise-constant controls: the discrete optimum switches at the interval boundary nearest to t*
        assert found == pytest.approx(switch, abs=0.5 * problem.interval), method
        report = check(result)
        assert report.ok, report.text()
        (zero,) = report.controls_checked[0].zero_crossings
        assert zero == pytest.approx(switch, abs=0.05 * problem.interval)
    # the sampled switching function of that control vanishes at t* itself: the checker sees through the grid;
    # the closed-form control (switch inside an interval, by equal integral) passes, its mirror image does not
    k = int(switch / problem.interval)
    bang = np.zeros((problem.intervals, 1))
    bang[k + 1 :] = 2.0
    bang[k] = 2.0 * ((k + 1) * problem.interval - switch) / problem.interval
    assert check(problem, bang).ok
    assert not check(problem, 2.0 - bang).ok


def test_ipopt_multipliers_agree_with_the_adjoint():
    problem = two_state_problem(cells=24, intervals=10).with_settings({"transcription.method": "multiple_shooting"})
    report = check(popocp.solve(problem))
    assert report.multipliers_source == "ipopt"
    assert report.multiplier_difference < 1e-6
    assert report.ok


def test_cli_check_exit_codes_and_files(tmp_path, paper_optimum):
    directory = paper_optimum.save(tmp_path / "optimum", figures=False)
    assert main(["check", str(directory)]) == 0
    summary = json.loads((directory / "check.json").read_text())
    assert summary["ok"] and (directory / "check.png").exists()
    assert summary["spec_sha256"] == json.loads((directory / "summary.json").read_text())["spec_sha256"]
    assert summary["settings"] == []
    problem = paper_optimum.problem
    csv = tmp_path / "guess.csv"
    write_controls_csv(csv, problem.control_names, problem.horizon, problem.default_guess())
    assert (
        main(["check", str(PAPER_SPEC), "--controls", str(csv), "--set", COARSE[0], "-o", str(tmp_path / "bad")]) == 1
    )
    assert not json.loads((tmp_path / "bad" / "check.json").read_text())["ok"]
    assert main(["check", str(PAPER_SPEC)]) == 2  # a spec needs --controls


def test_finer_check_grid_is_used(paper_optimum):
    report = check(paper_optimum, options=CheckOptions(cells=200))
    assert report.cells == 200
    assert report.J == pytest.approx(paper_optimum.J_fine, rel=2e-3)


@pytest.mark.parametrize(
    "keywords, error, message",
    [
        ({"rtol": 1e9}, ValueError, r"rtol must be a number in \(0, 1\) \(got 1000000000.0\)"),
        ({"rtol": float("nan")}, ValueError, r"rtol must be a number in \(0, 1\) \(got nan\)"),
        ({"rtol": 0.0}, ValueError, "rtol must be a number in"),
        ({"rtol": "1e-3"}, TypeError, "rtol must be a number"),
        ({"bound_tol": 0.5}, ValueError, r"bound_tol must be a number in \(0, 0.5\)"),
        ({"bound_tol": -1e-3}, ValueError, "bound_tol must be a number in"),
        ({"multiplier_rtol": float("inf")}, ValueError, "multiplier_rtol must be a number in"),
        ({"multiplier_rtol": True}, TypeError, "multiplier_rtol must be a number"),
        ({"substeps": 0}, ValueError, r"substeps must be from 1 to 1,000,000 \(got 0\)"),
        ({"substeps": -3}, ValueError, r"substeps must be from 1 to 1,000,000 \(got -3\)"),
        ({"substeps": 10**7}, ValueError, "substeps must be from 1 to 1,000,000"),
        ({"substeps": 2.0}, TypeError, r"substeps must be a whole number \(got 2.0\)"),
        ({"singular_intervals": 0}, ValueError, "singular_intervals must be from 1 to"),
        ({"cells": 0}, ValueError, r"cells must be >= 1 \(got 0\)"),
        ({"cells": "64"}, TypeError, "cells must be a whole number"),
    ],
)
def test_bad_check_options_are_refused_in_one_line(keywords, error, message):
    with pytest.raises(error, match=message) as raised:
        CheckOptions(**keywords)
    assert type(raised.value) is error and "\n" not in str(raised.value)


def test_check_takes_check_options_only(paper_optimum):
    with pytest.raises(TypeError, match=r"check\(\) takes options=CheckOptions\(...\) \(got str 'x'\)"):
        check(paper_optimum, options="x")
    with pytest.raises(TypeError, match="got dict"):
        check(paper_optimum, options={"rtol": 1e-3})


def test_the_check_options_ranges_are_open_ends():
    """Values just inside every range are accepted, as numpy numbers too."""
    options = CheckOptions(cells=np.int64(64), substeps=1, rtol=0.999, bound_tol=0.499, multiplier_rtol=np.float64(0.5))
    assert (options.substeps, options.rtol, options.bound_tol) == (1, 0.999, 0.499)
