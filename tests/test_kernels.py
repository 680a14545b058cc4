"""The direct sparse kernels against scipy's own products."""

import math

import numpy as np
import pytest
import scipy.sparse as sp

from popocp.discretize.kernels import CSR
from popocp.discretize.operators import GeneratorFamily

from .conftest import two_state_problem


@pytest.mark.parametrize("columns", [None, 1, 7])
def test_product_matches_scipy(columns):
    rng = np.random.default_rng(3)
    matrix = sp.random(40, 30, density=0.2, random_state=4, format="coo")
    x = rng.normal(size=(30,) if columns is None else (30, columns))
    np.testing.assert_allclose(CSR.of(matrix) @ x, matrix.tocsr() @ x, rtol=1e-14, atol=1e-14)
    start = rng.normal(size=(40,) if columns is None else (40, columns))
    out = start.copy()
    CSR.of(matrix).scaled(0.5).multiply_add(x, out)
    np.testing.assert_allclose(out, start + 0.5 * (matrix.tocsr() @ x), rtol=1e-14, atol=1e-14)


def test_non_contiguous_operand_and_shape_errors():
    matrix = sp.random(10, 10, density=0.3, random_state=5)
    x = np.arange(40.0).reshape(10, 4)[:, ::2]
    np.testing.assert_allclose(CSR.of(matrix) @ x, matrix.tocsr() @ x, rtol=1e-14)
    with pytest.raises(ValueError, match="shape mismatch"):
        CSR.of(matrix) @ np.ones(9)


def test_generator_against_the_assembled_matrix():
    """A(u) x, A(u)ᵀ x, B_c x and the RK4 step against scipy and the dense Taylor polynomial."""
    problem = two_state_problem(cells=12, intervals=4)
    disc = problem.discretize()
    h = 0.07
    family = GeneratorFamily.build(disc, h)
    u = np.array([0.3, 0.8])
    identity = np.eye(disc.grid.size)  # the generator assembled independently: T + Σ (F_0 + Σ_c u_c G_c) ⊗ I
    constant, switching = disc.model.switching_matrices
    per_control = [np.kron(g, identity) for g in switching]
    dense = disc.transport.toarray() + np.kron(constant, identity) + u[0] * per_control[0] + u[1] * per_control[1]
    rng = np.random.default_rng(7)
    x, block = rng.normal(size=dense.shape[0]), rng.normal(size=(dense.shape[0], 3))
    for transpose, matrix in ((False, dense), (True, dense.T)):
        generator = family.at(u, transpose)
        np.testing.assert_allclose(generator @ x, matrix @ x, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(generator @ block, matrix @ block, rtol=1e-13, atol=1e-13)
        taylor = sum(np.linalg.matrix_power(h * matrix, m) / math.factorial(m) for m in range(5))
        np.testing.assert_allclose(generator.rk4(block), taylor @ block, rtol=1e-12, atol=1e-13)
        directions = [b.T if transpose else b for b in per_control]
        np.testing.assert_allclose(generator.along(x), np.array([d @ x for d in directions]).T, atol=1e-14)
        np.testing.assert_allclose(generator.along(block), np.array([d @ block for d in directions]), atol=1e-14)
