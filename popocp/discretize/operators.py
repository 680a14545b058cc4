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

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from popocp.discretize.kernels import CSR
from popocp.discretize.mol import Discretization
from popocp.model import PopulationModel

#: The Horner divisors of the RK4 polynomial, in the order they are applied.
HORNER = (4.0, 3.0, 2.0, 1.0)

Vector = TypeVar("Vector")


def rk4_horner(x: Vector, stage: Callable[[int, Vector, Vector], Vector]) -> Vector:
    """One classical RK4 step of a linear system, ``T(hA) x``, in Horner form.

    ``stage(j, y, x)`` must return ``x + (h / HORNER[j]) A y``; applied for
    j = 0 … 3 from ``y = x`` it gives ``x + hA x + (hA)² x/2 + (hA)³ x/6 + (hA)⁴ x/24``.
    The numpy sweeps (:meth:`Generator.rk4`) and the CasADi interval map
    (:func:`casadi_interval_map`) both step through this function.
    """
    y = x
    for j in range(len(HORNER)):
        y = stage(j, y, x)
    return y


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
        """Number of discrete states N."""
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

    def _stage(self, j: int, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        out = self.mix((self.h / HORNER[j]) * self.switching, y)
        out += x
        return self.scaled_transport[j].multiply_add(y, out)

    def rk4(self, x: np.ndarray) -> np.ndarray:
        """One RK4 step ``T(hA) x`` (:func:`rk4_horner`, the transport pre-scaled by ``h/j``)."""
        return rk4_horner(x, self._stage)


@dataclass(frozen=True)
class GeneratorFamily:
    """The fixed parts of ``A(u)`` for one discretisation and RK4 step ``h``; :meth:`at` picks a control."""

    transport: CSR
    transport_transpose: CSR
    scaled: tuple[CSR, ...]
    scaled_transpose: tuple[CSR, ...]
    model: PopulationModel
    h: float

    @property
    def per_control(self) -> np.ndarray:
        """``(C, N, N)``: the switching pattern ``G_c`` of every control (eq. (2))."""
        return self.model.switching_matrices[1]

    @property
    def n_controls(self) -> int:
        """Number of controls C."""
        return self.per_control.shape[0]

    @classmethod
    def build(cls, discretization: Discretization, h: float,
              speed_scale: np.ndarray | None = None) -> GeneratorFamily:
        """From a discretisation's transport and its model's switching matrices (eq. (2)).

        ``speed_scale`` ``(N,)`` multiplies every state's velocity. The upwind fluxes are linear in the
        velocity and take their side from its sign only, so the transport of state i scales by ``s_i > 0``
        exactly: ``T(s) = (diag(s) ⊗ I) T``.
        """
        matrix = discretization.transport
        if speed_scale is not None:
            import scipy.sparse as sp

            rows = np.repeat(np.asarray(speed_scale, dtype=float), discretization.grid.size)
            matrix = sp.diags(rows) @ matrix
        transport = CSR.of(matrix)
        transpose = CSR.of(matrix.T)
        return cls(transport, transpose, tuple(transport.scaled(h / j) for j in HORNER),
                   tuple(transpose.scaled(h / j) for j in HORNER), discretization.model, h)

    def at(self, u: np.ndarray, transpose: bool = False) -> Generator:
        """``A(u)`` (or ``A(u)ᵀ``) for one control value ``u`` (C,)."""
        switching = self.model.switching_matrix(u)
        if transpose:
            return Generator(self.transport_transpose, self.scaled_transpose, switching.T,
                             self.per_control.transpose(0, 2, 1), self.h)
        return Generator(self.transport, self.scaled, switching, self.per_control, self.h)


def casadi_interval_map(family: GeneratorFamily, steps: int) -> Any:
    """CasADi SX function ``Φ(ρ, u)``: ``steps`` RK4 steps (:func:`rk4_horner`) across one control interval."""
    import casadi as ca

    transport = family.transport.to_casadi()
    constant, per_control = family.model.switching_matrices
    n_states = constant.shape[0]
    size = transport.size1()
    rho0 = ca.SX.sym("rho", size)
    u = ca.SX.sym("u", family.n_controls)
    switching = ca.DM(constant) + sum((u[c] * ca.DM(g) for c, g in enumerate(per_control) if np.any(g)),
                                      ca.SX.zeros(n_states, n_states))
    cells = size // n_states

    def apply(y: Any) -> Any:  # A(u) y = T y + (F_u(u) ⊗ I) y
        blocks = ca.reshape(y, cells, n_states)  # column i: state i (CasADi reshapes column-major)
        return ca.mtimes(transport, y) + ca.vec(ca.mtimes(blocks, switching.T))

    def stage(j: int, y: Any, x: Any) -> Any:
        return x + (family.h / HORNER[j]) * apply(y)

    rho = rho0
    for _ in range(steps):
        rho = rk4_horner(rho, stage)
    return ca.Function("Phi", [rho0, u], [rho], ["rho", "u"], ["rho_next"])
