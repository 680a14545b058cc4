"""Exact derivatives of the discretised J^ε: Taylor test, finite differences, CasADi AD."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from popocp.discretize.operators import casadi_interval_map
from popocp.optimize.solve import reduced_problem

from .conftest import ROOT, two_state_problem


def small():
    problem = two_state_problem(cells=24, intervals=6)
    return problem, reduced_problem(problem)


def test_gradient_passes_the_taylor_test():
    problem, reduced = small()
    rng = np.random.default_rng(3)
    u = rng.uniform(0.1, 0.9, size=(problem.intervals, 2))
    direction = rng.normal(size=u.shape)
    base, slope = reduced.objective_value(u), np.sum(reduced.gradient(u) * direction)
    remainders = [abs(reduced.objective_value(u + h * direction) - base - h * slope) for h in (1e-2, 5e-3, 2.5e-3)]
    orders = np.log2(np.array(remainders[:-1]) / np.array(remainders[1:]))
    np.testing.assert_allclose(orders, 2.0, atol=0.1)


def test_gradient_equals_casadi_automatic_differentiation():
    problem, reduced = small()
    disc = reduced.discretization
    step = casadi_interval_map(reduced.operators, reduced.steps)
    u = ca.MX.sym("u", 2, problem.intervals)
    final = step.fold(problem.intervals)(ca.DM(disc.initial_state), u)
    objective = ca.dot(
        ca.DM(np.concatenate([disc.grid.functional_weights(w) for w in problem.objective.terminal[0].weights])), final
    ) - problem.objective.epsilon * reduced.interval * ca.sumsqr(u)
    gradient = ca.Function("g", [u], [ca.gradient(objective, u)])
    controls = np.random.default_rng(4).uniform(0, 1, size=(problem.intervals, 2))
    expected = np.asarray(gradient(controls.T)).T
    np.testing.assert_allclose(reduced.gradient(controls), expected, rtol=1e-8, atol=1e-14)


def test_hessian_matches_finite_differences_of_the_gradient():
    problem, reduced = small()
    controls = np.random.default_rng(5).uniform(0.1, 0.9, size=(problem.intervals, 2))
    hessian = reduced.hessian(controls)
    h = 1e-6
    columns = []
    for i in range(controls.size):
        e = np.zeros(controls.size)
        e[i] = h
        e = e.reshape(controls.shape)
        columns.append(((reduced.gradient(controls + e) - reduced.gradient(controls - e)) / (2 * h)).ravel())
    np.testing.assert_allclose(hessian, np.array(columns).T, atol=1e-8 * np.abs(hessian).max())
    np.testing.assert_array_equal(hessian, hessian.T)


def test_batches_of_intervals_give_the_same_derivatives(monkeypatch):
    """The gradient and Hessian run the intervals in batches; one interval per batch gives the same numbers."""
    from popocp.optimize import reduced as reduced_module

    problem = two_state_problem(cells=24, intervals=7, transcription={"steps_per_interval": 3})
    reduced = reduced_problem(problem)
    controls = np.random.default_rng(6).uniform(0.1, 0.9, size=(problem.intervals, 2))
    together = reduced.gradient(controls), reduced.hessian(controls)
    assert len(list(reduced_module._batches(problem.intervals, 3 * reduced.discretization.size))) == 1
    monkeypatch.setattr(reduced_module, "BATCH_NUMBERS", 1)
    assert len(list(reduced_module._batches(problem.intervals, 1))) == problem.intervals
    one_by_one = reduced.gradient(controls), reduced.hessian(controls)
    for batched, alone in zip(together, one_by_one):
        np.testing.assert_allclose(batched, alone, rtol=1e-13, atol=1e-13 * np.abs(alone).max())


def test_discrete_duality_pairing_is_constant():
    """⟨p_k, ρ_k⟩ = ⟨P_kᵀ p_{k+1}, ρ_k⟩ = ⟨p_{k+1}, ρ_{k+1}⟩ = J at every k."""
    problem, reduced = small()
    controls = np.random.default_rng(6).uniform(0, 1, size=(problem.intervals, 2))
    pairing = np.sum(reduced.adjoint(controls) * reduced.forward(controls), axis=1)
    np.testing.assert_allclose(pairing, pairing[-1], rtol=1e-12)


def _variant(kind: str):
    """The two-state problem with zones, noise, several RK4 steps per interval or a running term; or five
    controls (plane_gather on a small grid)."""
    import popocp

    if kind == "five controls":
        return popocp.load(ROOT / "problems" / "plane_gather.yaml", ["discretization.cells=8", "intervals=9"])

    problem = two_state_problem(cells=24, intervals=9)
    data = {**problem.data}
    if kind == "zones":
        data["transitions"] = [
            {"from": "a", "to": "b", "rate": "u", "where": "x < 2"},
            {"from": "b", "to": "a", "rate": "v"},
        ]
    elif kind == "noise":
        data["states"] = [{**state, "diffusion": 0.02} for state in data["states"]]
    elif kind == "steps":
        data["transcription"] = {"steps_per_interval": 3}
    elif kind == "running":
        data["objective"] = {"running": {"weight": {"b": "exp(-(x-2)**2)"}}, "terminal": {"weight": {"b": "x"}}}
    elif kind == "one control":  # a → b at rate u only: the products with the adjoint are matrix-vector ones
        data["controls"] = data["controls"][:1]
        data["transitions"] = [{"from": "a", "to": "b", "rate": "u"}]
    elif kind == "running target":  # a running term with curvature: one owner holds every column
        data["objective"] = {"running": {"target": {"density": "exp(-(x-2)**2)"}}, "terminal": {"weight": {"b": "x"}}}
    return popocp.build_problem(data, "two_state.yaml")


@pytest.mark.parametrize(
    "kind", ["uniform", "zones", "noise", "steps", "running", "running target", "one control", "five controls"]
)
def test_the_hessian_on_several_threads_is_the_one_thread_hessian_bit_for_bit(kind, monkeypatch):
    """Owners of blocks of two intervals, on two and three threads: each steps its columns on its own.

    With five controls, a product of a column with the adjoint's derivatives gave other last bits in a wider
    block of columns (numpy's matmul here), and with one control in a strided block than in a contiguous one:
    the blocks of :data:`CROSS_INTERVALS` keep their shape and layout whatever the owners."""
    from popocp.optimize import reduced as reduced_module

    problem = _variant(kind)
    reduced = reduced_problem(problem)
    n_controls = reduced.operators.n_controls
    controls = np.random.default_rng(8).uniform(0.1, 0.9, size=(problem.intervals, n_controls))
    monkeypatch.setattr(reduced_module, "THREAD_COLUMNS", 1)
    monkeypatch.setattr(reduced_module, "CROSS_INTERVALS", 2)
    with reduced_module.use_threads(1):
        alone = reduced.hessian(controls)
    assert len(reduced_module._owners(problem.intervals, n_controls, 3)) == 3
    for threads in (2, 3):
        with reduced_module.use_threads(threads):
            assert reduced_module.hessian_threads() == threads
            np.testing.assert_array_equal(reduced.hessian(controls), alone)


def test_the_threads_of_a_hessian(monkeypatch):
    from popocp.optimize import reduced as reduced_module

    monkeypatch.setenv(reduced_module.THREADS_VARIABLE, "3")
    assert reduced_module.hessian_threads() == 3
    with reduced_module.use_threads(0):
        assert reduced_module.hessian_threads() == 1
    for ignored in ("many", "0", "-2", "²", "3.5", ""):  # not a count of threads: the CPUs decide
        monkeypatch.setenv(reduced_module.THREADS_VARIABLE, ignored)
        assert 1 <= reduced_module.hessian_threads() <= reduced_module.DEFAULT_THREADS
    for huge in ("65", "1000000", "9" * 5000):  # 5000 digits: more than int() reads from a string
        monkeypatch.setenv(reduced_module.THREADS_VARIABLE, huge)
        assert reduced_module.hessian_threads() == reduced_module.MAX_THREADS
    monkeypatch.setenv(reduced_module.THREADS_VARIABLE, " 007 ")
    assert reduced_module.hessian_threads() == 7
    with reduced_module.use_threads(10**9):
        assert reduced_module.hessian_threads() == reduced_module.MAX_THREADS
    seen: list = []
    reduced_module.ThreadPool(1, None).run(lambda tag, group: seen.append((tag, group)), "x", [1, 2, 3])
    assert seen == [("x", 1), ("x", 2), ("x", 3)]  # one thread runs every group
    assert list(reduced_module.ThreadPool(1, None).map(str, [1, 2])) == ["1", "2"]
    assert reduced_module._owners(5, 2, 4) == [[range(5)]]  # fewer than THREAD_COLUMNS columns an owner: one
    owners = reduced_module._owners(50, 2, 3)  # 7 blocks of 8 intervals (the last of 2), dealt as a snake
    assert [[block.start // 8 for block in owned] for owned in owners] == [[0, 5, 6], [1, 4], [2, 3]]
    assert sorted(k for owned in owners for block in owned for k in block) == list(range(50))
