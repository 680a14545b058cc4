"""Sparse-matrix products for the sweeps, without scipy's per-call overhead.

A sweep multiplies one small sparse matrix (a few thousand non-zeros) by a
vector, or by a block of columns, hundreds of times. scipy's ``@`` checks and
converts its arguments and builds a matrix object on every call, which at this
size costs more than the product itself. :class:`CSR` keeps the three CSR
arrays and calls the compiled kernels that scipy's own ``@`` ends in
(``scipy.sparse._sparsetools.csr_matvec`` / ``csr_matvecs``); the test suite
compares it with scipy's ``@``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse import _sparsetools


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

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.multiply_add(x, np.zeros((self.shape[0], *np.shape(x)[1:])))

    def multiply_add(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out += self @ x`` in place (``out`` C-contiguous float64); returns ``out``."""
        rows, cols = self.shape
        x = np.ascontiguousarray(x, dtype=float)
        if x.shape[0] != cols or out.shape != (rows, *x.shape[1:]) or not out.flags.c_contiguous:
            raise ValueError(f"shape mismatch: matrix {self.shape} @ operand {x.shape} into {out.shape}")
        if x.ndim == 1:
            _sparsetools.csr_matvec(rows, cols, self.indptr, self.indices, self.data, x, out)
        else:
            _sparsetools.csr_matvecs(rows, cols, x.shape[1], self.indptr, self.indices, self.data, x.ravel(),
                                     out.ravel())
        return out

    def scaled(self, factor: float) -> CSR:
        """``factor × self``."""
        return self.with_data(factor * self.data)
