"""The direct sparse kernels against scipy's own products, on the compiled fast path and on its public fallback."""

import math
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

import popocp
from popocp.discretize import kernels
from popocp.discretize.kernels import CSR
from popocp.discretize.operators import GeneratorFamily

from .conftest import two_state_problem

#: The compiled kernels found at import; None where this scipy has none that work.
COMPILED = kernels.COMPILED_KERNELS


@pytest.fixture(params=["compiled", "public"])
def path(request, monkeypatch) -> str:
    """Run a test on the compiled kernels (where this scipy has them) and on scipy's public ``@``."""
    if request.param == "compiled":
        if COMPILED is None:
            pytest.skip("scipy's compiled CSR kernels are unavailable here: only the public path runs")
        monkeypatch.setattr(kernels, "COMPILED_KERNELS", COMPILED)
    else:
        monkeypatch.setattr(kernels, "COMPILED_KERNELS", None)
    return request.param


@pytest.mark.parametrize("columns", [None, 1, 7, (3, 5)])
def test_product_matches_scipy(columns, path):
    """Trailing axes of the operand are columns: ``(30, 3, 5)`` multiplies as its ``(30, 15)`` reshape."""
    rng = np.random.default_rng(3)
    matrix = sp.random(40, 30, density=0.2, random_state=4, format="coo")
    x = rng.normal(size=(30,) if columns is None else (30, *np.atleast_1d(columns)))
    if x.ndim == 3:
        np.testing.assert_allclose(
            CSR.of(matrix) @ x, (matrix.tocsr() @ x.reshape(30, -1)).reshape(40, *x.shape[1:]), rtol=1e-14, atol=1e-14
        )
        return
    np.testing.assert_allclose(CSR.of(matrix) @ x, matrix.tocsr() @ x, rtol=1e-14, atol=1e-14)
    start = rng.normal(size=(40,) if columns is None else (40, columns))
    out = start.copy()
    assert CSR.of(matrix).scaled(0.5).multiply_add(x, out) is out
    np.testing.assert_allclose(out, start + 0.5 * (matrix.tocsr() @ x), rtol=1e-14, atol=1e-14)


def test_non_contiguous_operand_and_shape_errors(path):
    matrix = sp.random(10, 10, density=0.3, random_state=5)
    x = np.arange(40.0).reshape(10, 4)[:, ::2]
    np.testing.assert_allclose(CSR.of(matrix) @ x, matrix.tocsr() @ x, rtol=1e-14)
    with pytest.raises(ValueError, match="shape mismatch"):
        CSR.of(matrix) @ np.ones(9)
    with pytest.raises(ValueError, match="shape mismatch"):
        CSR.of(matrix).multiply_add(np.ones((10, 2)), np.ones((2, 10)).T)  # out not C-contiguous


@pytest.mark.skipif(COMPILED is None, reason="scipy's compiled CSR kernels are unavailable here")
@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_kernels_and_the_public_fallback_agree(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    rows, cols = rng.integers(1, 60, size=2)
    matrix = CSR.of(sp.random(rows, cols, density=rng.uniform(0.02, 0.5), random_state=seed))
    for operand in (rng.normal(size=cols), rng.normal(size=(cols, 1)), rng.normal(size=(cols, 9))):
        start = rng.normal(size=(rows, *operand.shape[1:]))
        products = []
        for kernel in (COMPILED, None):
            monkeypatch.setattr(kernels, "COMPILED_KERNELS", kernel)
            products.append((matrix @ operand, matrix.multiply_add(operand, start.copy())))
        (fast, fast_added), (public, public_added) = products
        np.testing.assert_allclose(fast, public, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(fast_added, public_added, rtol=1e-14, atol=1e-14)


def _wrong(*args) -> None:
    """A kernel that leaves ``out`` unchanged."""


def _raises(*args) -> None:
    raise TypeError("a changed signature")


@pytest.mark.parametrize(
    "module",
    [
        None,  # the private module is gone
        SimpleNamespace(),  # it has no kernels
        SimpleNamespace(csr_matvec=_raises, csr_matvecs=_raises),
        SimpleNamespace(csr_matvec=_wrong, csr_matvecs=_wrong),
        SimpleNamespace(csr_matvec=COMPILED[0] if COMPILED else _raises, csr_matvecs=_wrong),  # one of two works
    ],
    ids=["missing", "empty", "raising", "wrong", "one-wrong"],
)
def test_a_changed_private_module_selects_the_public_fallback(module, monkeypatch):
    monkeypatch.setitem(sys.modules, kernels.SPARSETOOLS, module)
    assert kernels.compiled_kernels() is None


@pytest.mark.skipif(COMPILED is None, reason="scipy's compiled CSR kernels are unavailable here")
def test_the_compiled_kernels_are_chosen_where_they_work():
    found = kernels.compiled_kernels()
    assert found is not None and found == COMPILED
    module = sys.modules[kernels.SPARSETOOLS]
    assert found == (module.csr_matvec, module.csr_matvecs)


def test_generator_against_the_assembled_matrix(path):
    """A(u) x, A(u)ᵀ x, B_c x and the RK4 step against scipy and the dense Taylor polynomial."""
    problem = two_state_problem(cells=12, intervals=4)
    disc = problem.discretize()
    h = 0.07
    family = GeneratorFamily.build(disc, h)
    u = np.array([0.3, 0.8])
    identity = np.eye(disc.grid.size)  # the generator assembled independently: T + Σ (F_0 + Σ_c u_c G_c) ⊗ I
    constant, switching = disc.model.switching_matrices  # one profile group: the paper's broadcast
    per_control = [np.kron(g, identity) for g in switching[:, 0]]
    dense = disc.transport.toarray() + np.kron(constant[0], identity) + u[0] * per_control[0] + u[1] * per_control[1]
    rng = np.random.default_rng(7)
    x, block = rng.normal(size=dense.shape[0]), rng.normal(size=(dense.shape[0], 3))
    for transpose, matrix in ((False, dense), (True, dense.T)):
        generator = family.at(u, transpose)
        np.testing.assert_allclose(generator @ x, matrix @ x, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(generator @ block, matrix @ block, rtol=1e-13, atol=1e-13)
        taylor = sum(np.linalg.matrix_power(h * matrix, m) / math.factorial(m) for m in range(5))
        np.testing.assert_allclose(generator.rk4(block), taylor @ block, rtol=1e-12, atol=1e-13)
        directions = [b.T if transpose else b for b in per_control]
        np.testing.assert_allclose(generator.along(x), np.array([d @ x for d in directions]), atol=1e-14)
        np.testing.assert_allclose(generator.along(block), np.array([d @ block for d in directions]), atol=1e-14)


@pytest.mark.parametrize("kind", ["uniform", "noise"])
def test_one_generator_of_a_stacked_family_takes_its_first_blocks_made_once(kind, path):
    """A family that stores its matrices as B copies gives one generator the first block, the same views each
    time (made when the family is), acting exactly as the generator of a family of one copy."""
    problem = two_state_problem(cells=12, intervals=4)
    if kind == "noise":
        data = {**problem.data, "states": [{**state, "diffusion": 0.05} for state in problem.data["states"]]}
        problem = popocp.build_problem(data, problem.source)
    disc = problem.discretize()
    one, stacked = GeneratorFamily.build(disc, 0.07), GeneratorFamily.build(disc, 0.07, copies=3)
    assert stacked.transport.shape[0] == 3 * disc.size and bool(stacked.diffusion) == (kind == "noise")
    block = np.random.default_rng(5).normal(size=(disc.size, 3))
    for transpose in (False, True):
        u = np.array([0.3, 0.8])
        first, again = stacked.at(u, transpose), stacked.at(0.5 * u, transpose)
        assert first.transport is again.transport and first.transport.shape == (disc.size, disc.size)
        assert all(
            a is b for a, b in zip(first.scaled_transport + first.diffusion, again.scaled_transport + again.diffusion)
        )
        alone = one.at(u, transpose)
        for apply in (lambda a, x: a @ x, lambda a, x: a.step(x)):
            np.testing.assert_array_equal(apply(first, block), apply(alone, block))


@pytest.mark.parametrize("kind", ["uniform", "zones", "noise"])
def test_a_batch_of_generators_acts_as_each_generator_on_its_slice(kind, path):
    """``family.at(U)`` for ``(B, C)`` controls: slice b of ``(B, N*M, k)`` goes through ``A(u_b)``, exactly."""
    zoned = [{"from": "a", "to": "b", "rate": "u", "where": "x < 2"}, {"from": "b", "to": "a", "rate": "v"}]
    changes = {"transitions": zoned} if kind == "zones" else {}
    problem = two_state_problem(cells=12, intervals=4, **changes)
    if kind == "noise":
        data = {**problem.data, "states": [{**state, "diffusion": 0.05} for state in problem.data["states"]]}
        problem = popocp.build_problem(data, problem.source)
    disc = problem.discretize()
    family = GeneratorFamily.build(disc, 0.07)
    assert (family.profiles is not None) == (kind == "zones") and bool(family.diffusion) == (kind == "noise")
    rng = np.random.default_rng(11)
    controls = rng.uniform(0, 1, size=(5, 2))
    block = rng.normal(size=(5, disc.size, 3))
    for transpose in (False, True):
        batch = family.at(controls, transpose)
        assert batch.switching.ndim == 4 and batch.switching.shape[0] == len(controls)
        assert family.at(controls[0], transpose).switching.ndim == 3
        for apply in (lambda a, x: a @ x, lambda a, x: a.step(x), lambda a, x: np.moveaxis(a.along(x), 0, -1)):
            together = apply(batch, block)
            for b, u in enumerate(controls):
                alone = apply(family.at(u, transpose), block[b])
                np.testing.assert_allclose(together[b], alone, rtol=1e-14, atol=1e-15)
