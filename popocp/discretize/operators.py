"""The generator ``A(u) = T + F_u(u) ⊗ I`` of the discretised dynamics and its RK4 polynomial.

After the method of lines (:mod:`popocp.discretize.mol`) the densities obey
``dρ/dt = A(u) ρ`` with ``T`` the transport of every state (sparse, fixed)
and ``F_u(u) = F_0 + Σ_c u_c G_c`` the N × N switching matrix of eq. (2),
which acts on the states cell by cell: ``(F ⊗ I) ρ`` is ``F @ ρ.reshape(N, M)``.
Only the small matrix depends on u, so an operator for a new control costs
nothing to assemble, and its switching part is one dense N × N product.

A classical RK4 step of a linear system is the Taylor polynomial
``T(hA) = I + hA + (hA)²/2 + (hA)³/6 + (hA)⁴/24``, evaluated in Horner form
``y ← x + (h/j) A y`` for j = 4, 3, 2, 1; the transport is stored scaled by
each ``h/j`` once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from popocp.discretize.mol import Discretization
from popocp.discretize.kernels import CSR

#: The Horner divisors of the RK4 polynomial, in the order they are applied.
HORNER = (4.0, 3.0, 2.0, 1.0)


@dataclass(frozen=True)
class Generator:
    """``A(u)`` (or its transpose) for one control value: ``x ↦ T x + (F ⊗ I) x``.

    ``x`` is a state vector ``(N*M,)`` or a block of columns ``(N*M, k)``.
    """

    transport: CSR
    scaled_transport: tuple[CSR, ...]  # (h/j) T for j in HORNER
    switching: np.ndarray  # (N, N): F_u(u), or its transpose
    directions: np.ndarray  # (C, N, N): G_c, or their transposes — the derivatives of A in u
    h: float

    @property
    def n_states(self) -> int:
        return self.switching.shape[0]

    def mix(self, matrix: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``(matrix ⊗ I) x`` for an N × N ``matrix``."""
        return (matrix @ x.reshape(self.n_states, -1)).reshape(x.shape)

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.transport.multiply_add(x, self.mix(self.switching, x))

    def along(self, x: np.ndarray) -> np.ndarray:
        """``[B_c x]`` for every control: ``(N*M, C)`` for a vector, ``(C, N*M, k)`` for columns."""
        n_controls = self.directions.shape[0]
        if x.ndim == 1:
            return np.einsum("cab,bm->cam", self.directions, x.reshape(self.n_states, -1)).reshape(n_controls, -1).T
        columns = x.shape[1]
        mixed = np.einsum("cab,bmk->camk", self.directions, x.reshape(self.n_states, -1, columns))
        return mixed.reshape(n_controls, -1, columns)

    def rk4(self, x: np.ndarray) -> np.ndarray:
        """One RK4 step ``T(hA) x`` (Horner form)."""
        y = x
        for j, transport in zip(HORNER, self.scaled_transport):
            out = self.mix((self.h / j) * self.switching, y)
            out += x
            y = transport.multiply_add(y, out)
        return y


@dataclass(frozen=True)
class GeneratorFamily:
    """The fixed parts of ``A(u)`` for one discretisation and RK4 step ``h``; :meth:`at` picks a control."""

    transport: CSR
    transport_transpose: CSR
    scaled: tuple[CSR, ...]
    scaled_transpose: tuple[CSR, ...]
    constant: np.ndarray  # F_0
    per_control: np.ndarray  # (C, N, N): G_c
    h: float

    @property
    def n_controls(self) -> int:
        return self.per_control.shape[0]

    @classmethod
    def build(cls, discretization: Discretization, h: float) -> GeneratorFamily:
        """From a discretisation's transport and its model's switching matrices (eq. (2))."""
        transport = CSR.of(discretization.transport)
        transpose = CSR.of(discretization.transport.T)
        constant, per_control = discretization.model.switching_matrices()
        return cls(transport, transpose, tuple(transport.scaled(h / j) for j in HORNER),
                   tuple(transpose.scaled(h / j) for j in HORNER), constant, per_control, h)

    def switching(self, u: np.ndarray) -> np.ndarray:
        """``F_u(u)`` (N, N) of eq. (2)."""
        return self.constant + np.tensordot(np.asarray(u, dtype=float), self.per_control, axes=1)

    def at(self, u: np.ndarray, transpose: bool = False) -> Generator:
        """``A(u)`` (or ``A(u)ᵀ``) for one control value ``u`` (C,)."""
        if transpose:
            return Generator(self.transport_transpose, self.scaled_transpose, self.switching(u).T,
                             self.per_control.transpose(0, 2, 1), self.h)
        return Generator(self.transport, self.scaled, self.switching(u), self.per_control, self.h)

    def matrix(self, u: np.ndarray, transpose: bool = False) -> sp.csr_matrix:
        """``A(u)`` (or its transpose) as a scipy sparse matrix."""
        cells = self.transport.shape[0] // self.constant.shape[0]
        switching = self.switching(u).T if transpose else self.switching(u)
        transport = (self.transport_transpose if transpose else self.transport).to_scipy()
        return (transport + sp.kron(switching, sp.identity(cells), format="csr")).tocsr()
