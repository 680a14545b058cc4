"""Method of lines against exact references: shifts, matrix exponentials, conservation, quadrature."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from popocp.discretize.grid import Grid
from popocp.discretize.schemes import SCHEMES
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.solve import reduced_problem

from .conftest import two_state_problem

SIGMA2 = 0.04


def gaussian(x, centre):
    return np.exp(-((x - centre) ** 2) / (2 * SIGMA2)) / np.sqrt(2 * np.pi * SIGMA2)


def transport_error(scheme: str, cells: int, velocity: float) -> float:
    problem = two_state_problem(va=velocity, scheme=scheme, cells=cells)
    disc = problem.discretize()
    reduced = ReducedProblem(
        disc,
        problem.intervals,
        problem.horizon,
        problem.objective.on(disc, problem.interval),
        disc.rk4_steps(problem.interval, 0.05),
    )
    final = reduced.forward(np.zeros((problem.intervals, 2)))[-1][:cells]
    exact = disc.grid.cell_averages(lambda x: gaussian(x, 1.5 + velocity * problem.horizon))
    return float(np.sum(np.abs(final - exact)) * disc.grid.dx)


@pytest.mark.parametrize("velocity", [0.5, -0.5])
@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_pure_transport_is_a_shift_converging_at_the_scheme_order(scheme, velocity):
    errors = [transport_error(scheme, cells, velocity) for cells in (80, 160, 320)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    expected = SCHEMES[scheme].order
    assert errors[-1] < errors[0]
    assert orders[-1] > expected - 0.35, (errors, orders)


def test_pure_switching_follows_the_matrix_exponential():
    problem = two_state_problem(va=0.0, vb=0.0, cells=30)
    disc = problem.discretize()
    reduced = ReducedProblem(disc, problem.intervals, problem.horizon, problem.objective.on(disc, problem.interval), 20)
    rng = np.random.default_rng(1)
    controls = rng.uniform(0, 1, size=(problem.intervals, 2))
    final = reduced.forward(controls)[-1].reshape(2, -1)
    exact = disc.initial_state.reshape(2, -1)
    for u in controls:
        exact = scipy.linalg.expm(problem.model.switching_matrix(u)[0] * problem.interval) @ exact
    np.testing.assert_allclose(final, exact, rtol=1e-10, atol=1e-12)


def test_mass_is_conserved_to_round_off_while_none_reaches_the_boundary(paper_dict):
    import popocp

    # The wide upwind stencils spread exponentially small tails a few cells per
    # step; on a domain wide enough that they never reach it, nothing may leave.
    paper_dict["domain"]["x"] = [-10.0, 15.0]
    paper_dict["discretization"]["cells"] = 500
    problem = popocp.build_problem(paper_dict, "paper.yaml")
    reduced = reduced_problem(problem)
    controls = np.random.default_rng(2).uniform(0, 2, size=(problem.intervals, 3))
    mass = reduced.discretization.mass(reduced.forward(controls))
    assert np.max(np.abs(mass - mass[0])) < 1e-12


def test_outflow_through_the_boundary_is_counted():
    problem = two_state_problem(va=2.0, cells=40, epsilon=0.0)  # the blob reaches x = 4 within T = 1? no: 1.5 + 2 = 3.5
    problem = problem.with_settings({"horizon": 2.0})  # 1.5 + 4 = 5.5: all of state a leaves at u = 0
    reduced = reduced_problem(problem)
    mass = reduced.discretization.mass(reduced.forward(np.zeros((problem.intervals, 2))))
    assert mass[0] == pytest.approx(1.0, abs=1e-6)
    assert mass[-1] < 1e-3


def test_functional_weights_are_exact_for_quadratic_densities():
    grid = Grid(0.0, 1.0, 16)
    rho = grid.cell_averages(lambda x: 1 + 2 * x - 3 * x**2)

    def weight(x):
        return np.where((x > 0.25) & (x < 0.75), np.cos(3 * x), 0.0)

    fine = np.linspace(0.25, 0.75, 200001)
    exact = np.trapezoid(np.cos(3 * fine) * (1 + 2 * fine - 3 * fine**2), fine)
    assert grid.functional_weights(weight) @ rho == pytest.approx(exact, rel=1e-8)


def test_transport_matrices_conserve_mass_in_the_interior():
    from popocp.discretize.schemes import transport_matrix

    for scheme in SCHEMES.values():
        velocity = np.sin(np.linspace(0, 6, 51))
        matrix = transport_matrix(velocity, 0.1, scheme).toarray()
        np.testing.assert_allclose(matrix[:, 3:-3].sum(axis=0), 0.0, atol=1e-12)


def test_inflow_boundary_faces_carry_no_flux():
    """Zero inflow (eq. (13)): only outflow through a boundary removes mass; nothing ever enters."""
    from popocp.discretize.schemes import transport_matrix

    for scheme in SCHEMES.values():
        for sign in (1.0, -1.0):
            matrix = transport_matrix(np.full(21, sign), 0.1, scheme).toarray()
            column_sums = matrix.sum(axis=0)  # d(mass)/dt per unit density in each cell
            assert np.all(column_sums <= 1e-12), (scheme.name, sign, column_sums)
            inflow_side = column_sums[:3] if sign > 0 else column_sums[-3:]
            np.testing.assert_allclose(inflow_side, 0.0, atol=1e-12)


def test_faces_next_to_a_stagnation_use_first_order_upwind():
    """Robots that run into an obstacle (zero velocity beyond x = 2) pile up there without undershoot.

    A face whose stencil reaches a face of zero velocity takes the first-order upwind value,
    so the cells upstream of the pile never see it; elsewhere the high-order stencil is kept.
    """
    from popocp.discretize.schemes import SCHEMES, transport_matrix

    cells, dx = 40, 0.1
    faces = np.arange(cells + 1) * dx
    velocity = np.where(faces < 2.0, 1.0, 0.0)  # faces 0..19 move right, face 20 on stops
    scheme = SCHEMES["upwind5"]
    matrix = transport_matrix(velocity, dx, scheme).toarray()
    # faces 18 and 19 reach face 20 (their stencils span faces f−3 … f+2): first order; cells 18, 19 see only them
    first_order = transport_matrix(velocity, dx, SCHEMES["upwind1"]).toarray()
    np.testing.assert_allclose(matrix[18:], first_order[18:], atol=1e-14)
    assert np.any(np.abs(matrix[17] - first_order[17]) > 1)  # face 17 is still fifth-order
    uniform = transport_matrix(np.ones(cells + 1), dx, scheme).toarray()
    np.testing.assert_allclose(matrix[4:17], uniform[4:17], atol=1e-14)
    # a blob driven into the pile stays non-negative (upwind1 is monotone there, upwind5 smooth upstream)
    rho = np.exp(-(((np.arange(cells) + 0.5) * dx - 1.0) ** 2) / 0.02)
    step = 0.02
    for _ in range(200):
        rho = (
            rho
            + step * matrix @ rho
            + step**2 / 2 * matrix @ (matrix @ rho)
            + step**3 / 6 * matrix @ (matrix @ (matrix @ rho))
            + step**4 / 24 * matrix @ (matrix @ (matrix @ (matrix @ rho)))
        )
    assert rho.min() > -1e-6 * rho.max()
    assert rho[19] * dx == pytest.approx(np.sqrt(0.02 * np.pi), rel=1e-3)  # all the mass sits in the pile, cell 19


def _face_by_face(left, right, dx, scheme, boundary):
    """Reference for ``transport_matrix``: the flux of every face and side written out one by one, densely."""
    cells = left.size - 1
    periodic = boundary == "periodic"
    if periodic:
        left, right = np.concatenate([left[-1:], left[1:-1]]), right[:-1]
    faces, low, high = left.size, min(scheme.stencil), max(scheme.stencil)
    rightward, leftward = (left > 0) & (right > 0), (left < 0) & (right < 0)
    if boundary == "reflecting":
        rightward[-1] = leftward[0] = False
    matrix = np.zeros((cells, cells))
    for face in range(faces):
        end = not periodic and face in (0, cells)
        for velocity, to_right in ((left[face], True), (right[face], False)):
            if not (velocity > 0 if to_right else velocity < 0):
                continue
            if end and (boundary == "reflecting" or (face == 0) == to_right):
                continue
            reach = range(face - 1 + low, face + high + 1) if to_right else range(face - high, face - low + 2)
            direction = rightward if to_right else leftward
            uniform = all(direction[f % faces] for f in reach if periodic or 0 <= f <= cells)
            for offset, coefficient in ({0: 1.0} if end or not uniform else scheme.stencil).items():
                cell = face - 1 + offset if to_right else face - offset
                if periodic:
                    cell %= cells
                elif not 0 <= cell < cells:
                    continue
                flux = velocity * coefficient / dx
                if periodic or face >= 1:
                    matrix[(face - 1) % cells, cell] -= flux
                if face < cells:
                    matrix[face, cell] += flux
    return matrix


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_the_rk4_courant_limit_is_where_the_step_of_the_assembled_periodic_transport_starts_to_grow(scheme):
    """The assembled matrix on a ring, not the stencil: its RK4 step has spectral radius 1 (to round-off) up to the
    limit, and above 1 beyond it; upwind1's limit is the classical 1.3926 of RK4 with first-order upwinding."""
    from popocp.discretize.schemes import transport_matrix

    cells, dx, speed = 64, 0.5, 2.0
    matrix = transport_matrix(np.full(cells + 1, speed), dx, SCHEMES[scheme], boundary="periodic").toarray()
    limit = SCHEMES[scheme].rk4_courant_limit

    def radius(courant):
        z = (courant * dx / speed) * matrix
        step = np.eye(cells) + z @ (np.eye(cells) + z / 2 @ (np.eye(cells) + z / 3 @ (np.eye(cells) + z / 4)))
        return np.max(np.abs(np.linalg.eigvals(step)))

    assert radius(0.999 * limit) <= 1 + 1e-9 and radius(limit) <= 1 + 1e-9
    assert radius(1.01 * limit) > 1 + 1e-6
    if scheme == "upwind1":
        assert limit == pytest.approx(1.3926, abs=1e-4)


def test_explicit_rk4_steps_beyond_the_stability_limit_are_refused_before_the_solve():
    """The reported defect: 1 step per interval on 160 cells solved to J = 947 (about 1.4 is possible), a success."""
    from popocp.errors import SpecError
    from popocp.spec.problem import load

    from .conftest import PAPER_SPEC

    settings = ["discretization.cells=160", "intervals=20", "multistart.shifts=[]"]
    with pytest.raises(SpecError, match=r"transcription\.steps_per_interval: 1 per interval give RK4 steps") as caught:
        reduced_problem(load(PAPER_SPEC, [*settings, "transcription.steps_per_interval=1"]))
    assert "Courant number h × (speed / cell width + exit rate) of 3, above 1.732" in caught.value.reason
    assert "use at least 2, or auto" in caught.value.reason
    stable = reduced_problem(load(PAPER_SPEC, [*settings, "transcription.steps_per_interval=2"]))
    densities = stable.forward(np.full((20, 3), 0.5))
    assert np.all(np.isfinite(densities)) and np.max(np.abs(densities)) < 10  # bounded: a probability density


@pytest.mark.parametrize("boundary", ["outflow", "reflecting", "periodic"])
@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_transport_matrix_equals_the_fluxes_written_face_by_face(scheme, boundary):
    """Uniform, sign-changing, stagnating and jumping velocity fields, down to a grid of one cell."""
    from popocp.discretize.schemes import transport_matrix

    rng = np.random.default_rng(7)
    for cells in (1, 2, 3, 5, 8, 17):
        fields = [
            np.full(cells + 1, 0.7),
            np.full(cells + 1, -1.3),
            rng.normal(size=cells + 1),
            rng.choice([-1.0, 0.0, 2.0], size=cells + 1),
            np.sin(np.linspace(0, 6, cells + 1)),
        ]
        for left in fields:
            for right in (left, left * rng.choice([1.0, 0.0, -1.0, 0.5], size=cells + 1)):
                matrix = transport_matrix(left, 0.1, SCHEMES[scheme], right, boundary).toarray()
                np.testing.assert_allclose(
                    matrix, _face_by_face(left, right, 0.1, SCHEMES[scheme], boundary), rtol=1e-14, atol=1e-12
                )
