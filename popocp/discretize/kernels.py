"""Sparse-matrix products for the sweeps, without scipy's per-call overhead.

A sweep multiplies one small sparse matrix (a few thousand non-zeros) by a
vector, or by a block of columns, hundreds of times. scipy's ``@`` checks and
converts its arguments and builds a matrix object on every call, which at this
size costs more than the product itself. :class:`CSR` keeps the three CSR
arrays and calls the compiled kernels that scipy's own ``@`` ends in,
``csr_matvec`` and ``csr_matvecs`` of ``scipy.sparse._sparsetools``.

That module is private: scipy may rename, move or change it in any release
without a deprecation. So the kernels are a guarded fast path:
:func:`compiled_kernels` looks them up once, at import, and multiplies a tiny
matrix with them; if they are missing, raise, or give a wrong product,
:data:`COMPILED_KERNELS` is None and :class:`CSR` multiplies through scipy's
public ``csr_matrix @ x`` instead (slower per call, same result). The test
suite compares both paths.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

#: The private scipy module that holds the compiled CSR kernels.
SPARSETOOLS = "scipy.sparse._sparsetools"

#: ``(csr_matvec, csr_matvecs)``: ``out += A @ x`` for a vector and for a block of columns (C order).
Kernels = tuple[Callable[..., None], Callable[..., None]]


def compiled_kernels() -> Kernels | None:
    """scipy's compiled ``(csr_matvec, csr_matvecs)`` if they exist here and multiply correctly, else None.

    The check multiplies the 2 × 2 matrix ``[[0, 2], [3, 4]]``, with 32- and
    with 64-bit indices, by a vector and by a block of two columns, adding into
    ones, and compares with the exact products.

    Returns
    -------
    tuple of callable or None
        The two kernels, or None when the module or a kernel is missing, a call
        raises (e.g. a changed signature) or a product is wrong.
    """
    exact = np.array([[0.0, 2.0], [3.0, 4.0]])
    data, vector, block = np.array([2.0, 3.0, 4.0]), np.array([1.0, 10.0]), np.array([[1.0, 2.0], [10.0, 20.0]])
    try:
        module = importlib.import_module(SPARSETOOLS)
        matvec, matvecs = module.csr_matvec, module.csr_matvecs
        for index in (np.int32, np.int64):
            indptr, indices = np.array([0, 1, 3], dtype=index), np.array([1, 0, 1], dtype=index)
            out_vector, out_block = np.ones(2), np.ones((2, 2))
            matvec(2, 2, indptr, indices, data, vector, out_vector)
            matvecs(2, 2, 2, indptr, indices, data, block.ravel(), out_block.ravel())
            if not (np.array_equal(out_vector, 1 + exact @ vector) and np.array_equal(out_block, 1 + exact @ block)):
                return None
    except Exception:  # noqa: BLE001 — whatever a changed private API raises (ImportError, TypeError, …)
        return None
    return matvec, matvecs


#: The kernels :class:`CSR` calls (see :func:`compiled_kernels`); None: it multiplies by scipy's public ``@``.
COMPILED_KERNELS: Kernels | None = compiled_kernels()


@dataclass(frozen=True)
class CSR:
    """A float64 CSR matrix that only multiplies: ``matrix @ x`` for ``x`` of shape ``(n,)`` or ``(n, k)``."""

    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def of(cls, matrix: sp.spmatrix) -> CSR:
        """Copy a scipy sparse matrix (any format)."""
        csr = sp.csr_matrix(matrix, dtype=float)
        csr.sort_indices()
        return cls(csr.data, csr.indices, csr.indptr, csr.shape)

    def with_data(self, data: np.ndarray) -> CSR:
        """The same pattern with other values (``data`` aligned with :attr:`indices`)."""
        return CSR(data, self.indices, self.indptr, self.shape)

    def to_scipy(self) -> sp.csr_matrix:
        """A scipy copy, for callers that need the full sparse API."""
        return sp.csr_matrix((self.data.copy(), self.indices, self.indptr), shape=self.shape)

    def to_casadi(self) -> Any:
        """A CasADi ``DM`` with the same sparsity (explicit zeros dropped)."""
        import casadi as ca

        csc = self.to_scipy().tocsc()
        csc.eliminate_zeros()
        csc.sort_indices()
        sparsity = ca.Sparsity(csc.shape[0], csc.shape[1], csc.indptr.tolist(), csc.indices.tolist())
        return ca.DM(sparsity, csc.data.tolist())

    @cached_property
    def _scipy_view(self) -> sp.csr_matrix:
        """A scipy matrix on the same arrays, for the products when the compiled kernels are unavailable."""
        return sp.csr_matrix((self.data, self.indices, self.indptr), shape=self.shape, copy=False)

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.multiply_add(x, np.zeros((self.shape[0], *np.shape(x)[1:])))

    def multiply_add(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out += self @ x`` in place (``out`` C-contiguous float64); returns ``out``.

        ``x`` is ``(n,)`` or ``(n, ...)``: the trailing axes are columns, in C order.
        """
        rows, cols = self.shape
        x = np.ascontiguousarray(x, dtype=float)
        if x.shape[0] != cols or out.shape != (rows, *x.shape[1:]) or not out.flags.c_contiguous:
            raise ValueError(f"shape mismatch: matrix {self.shape} @ operand {x.shape} into {out.shape}")
        if COMPILED_KERNELS is None:
            out += (self._scipy_view @ x.reshape(cols, -1)).reshape(out.shape) if x.ndim > 2 else self._scipy_view @ x
        elif x.size == cols:  # one column: the vector kernel is several times faster than a block of one
            COMPILED_KERNELS[0](rows, cols, self.indptr, self.indices, self.data, x.ravel(), out.ravel())
        else:
            columns = x.size // cols
            COMPILED_KERNELS[1](rows, cols, columns, self.indptr, self.indices, self.data, x.ravel(), out.ravel())
        return out

    def repeated(self, copies: int) -> CSR:
        """The block-diagonal matrix of ``copies`` copies of this one: one product for ``copies`` stacked operands."""
        if copies == 1:
            return self
        rows, cols = self.shape
        nnz = self.data.size
        index = np.int32 if max(nnz, rows, cols) * copies < 2**31 else np.int64
        copy = np.arange(copies, dtype=np.int64)[:, None]
        starts = self.indptr[:-1][None, :] + nnz * copy
        indices = (self.indices[None, :] + cols * copy).ravel().astype(index)
        indptr = np.append(starts.ravel(), nnz * copies).astype(index)
        return CSR(np.tile(self.data, copies), indices, indptr, (rows * copies, cols * copies))

    def leading(self, rows: int) -> CSR:
        """The leading ``rows × rows`` block as views: of a block-diagonal matrix whose blocks end at ``rows``."""
        if rows == self.shape[0]:
            return self
        end = self.indptr[rows]
        return CSR(self.data[:end], self.indices[:end], self.indptr[: rows + 1], (rows, rows))

    def scaled(self, factor: float) -> CSR:
        """``factor × self``."""
        return self.with_data(factor * self.data)
