"""fatrop (casadi's structure-exploiting OCP solver) on the multiple-shooting NLP agrees with Ipopt and the adjoint."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import popocp
from popocp.errors import SpecError

from .conftest import two_state_problem

pytestmark = pytest.mark.skipif(not ca.has_nlpsol("fatrop"), reason="this casadi has no fatrop plugin")

SHOOTING = {"transcription.method": "multiple_shooting", "transcription.presolve": "none"}


@pytest.fixture(scope="module")
def solutions():
    problem = two_state_problem(cells=20, intervals=8)
    return {
        name: popocp.solve(problem.with_settings({**SHOOTING, "solver.name": name}), multistart=False)
        for name in ("ipopt", "fatrop")
    }


def test_fatrop_reaches_ipopts_optimum(solutions):
    ipopt, fatrop = solutions["ipopt"], solutions["fatrop"]
    assert ipopt.success and fatrop.success
    assert fatrop.multipliers_source == "fatrop" and fatrop.status.startswith("SOLVER_RET_SUCCESS")
    assert fatrop.J_eps == pytest.approx(ipopt.J_eps, rel=1e-10)
    # the control v is flat in J^ε where no mass sits in b: there only the ε term decides it (≈ 6e-4)
    np.testing.assert_allclose(fatrop.controls, ipopt.controls, atol=1e-4)


def test_fatrop_multipliers_are_ipopts_and_the_discrete_adjoint(solutions):
    ipopt, fatrop = solutions["ipopt"], solutions["fatrop"]
    scale = np.abs(ipopt.multipliers).max()
    np.testing.assert_allclose(fatrop.multipliers, ipopt.multipliers, atol=1e-6 * scale)
    report = popocp.check(fatrop)  # compares λ_k with −p_{k+1} of the discrete adjoint
    assert report.multiplier_difference is not None and report.multiplier_difference < 1e-6


def test_fatrop_option_errors_and_the_reduced_transcription():
    problem = two_state_problem(cells=8, intervals=3)
    with pytest.raises(SpecError, match="fatrop does not support this option") as info:
        popocp.solve(
            problem.with_settings({**SHOOTING, "solver.name": "fatrop", "solver.options.mu_strategy": "adaptive"}),
            multistart=False,
        )
    assert info.value.path == "solver.options.mu_strategy"
    with pytest.raises(SpecError, match="stage structure") as info:
        popocp.solve(problem.with_settings({"solver.name": "fatrop"}), multistart=False)
    assert info.value.path == "solver.name"
    with pytest.raises(SpecError, match="unknown NLP solver 'snopt'"):
        problem.with_settings({"solver.name": "snopt"})
