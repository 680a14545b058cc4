"""The direct sparse kernels against scipy's own products."""

import numpy as np
import pytest
import scipy.sparse as sp

from popocp.kernels import CSR
from popocp.reduced import _AffineOperator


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


def test_affine_operator_and_its_transpose():
    rng = np.random.default_rng(6)
    constant = sp.random(25, 25, density=0.15, random_state=7, format="csr")
    per_control = tuple(sp.random(25, 25, density=0.1, random_state=s, format="csr") for s in (8, 9))
    operator = _AffineOperator.build(constant, per_control)
    u = rng.uniform(size=2)
    expected = (constant + u[0] * per_control[0] + u[1] * per_control[1]).toarray()
    np.testing.assert_allclose(operator.at(u).to_scipy().toarray(), expected, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(operator.at(u, transpose=True).to_scipy().toarray(), expected.T, rtol=1e-14, atol=1e-15)
