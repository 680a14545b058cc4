"""Method of lines: eq. (1) on a finite-volume grid as the linear ODE system

    dρ/dt = (A_0 + Σ_c u_c B_c) ρ,

with ρ the stacked cell averages of all states (state-major: ``ρ[i*M + j]``
is state ``i`` in cell ``j``). ``A_0`` holds the transport of every state
(:mod:`popocp.discretize.schemes`) and the constant-rate jumps; ``B_c`` is
the jump pattern of control ``c`` (eq. (2)) acting cell by cell. The system
is linear in ρ and affine in u, which every solver in the package exploits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np
import scipy.sparse as sp

from popocp.discretize.grid import Grid
from popocp.discretize.schemes import SCHEMES, transport_matrix
from popocp.model import PopulationModel

#: RK4 steps are chosen so that (max|v|/dx + max exit rate) * dt stays below this.
DEFAULT_COURANT = 0.8


@dataclass(frozen=True)
class Discretization:
    """A :class:`PopulationModel` on a :class:`Grid` with a named scheme."""

    model: PopulationModel
    grid: Grid
    scheme_name: str

    @cached_property
    def operators(self) -> tuple[sp.csr_matrix, tuple[sp.csr_matrix, ...]]:
        """``(A_0, (B_c, ...))`` as sparse matrices of size N*M."""
        scheme = SCHEMES[self.scheme_name]
        identity = sp.identity(self.grid.cells, format="csr")
        blocks = []
        for velocity in self.model.velocities:
            face_velocity = np.broadcast_to(
                np.asarray(velocity(self.grid.edges), dtype=float), self.grid.edges.shape
            )
            blocks.append(transport_matrix(face_velocity, self.grid.dx, scheme))
        constant, per_control = self.model.switching_matrices()
        a0 = sp.block_diag(blocks, format="csr") + sp.kron(constant, identity, format="csr")
        controls = tuple(sp.kron(g, identity, format="csr") for g in per_control)
        return a0.tocsr(), controls

    @property
    def size(self) -> int:
        """Length N*M of the state vector."""
        return self.model.n_states * self.grid.cells

    @cached_property
    def initial_state(self) -> np.ndarray:
        """Cell averages of the initial densities (eq. (8)), stacked."""
        return np.concatenate([self.grid.cell_averages(f) for f in self.model.initial_densities])

    @cached_property
    def terminal_weights(self) -> np.ndarray:
        """``omega`` with ``J = omega @ ρ(T)`` (eqs. (3), (10))."""
        return np.concatenate([self.grid.functional_weights(f) for f in self.model.weights])

    @cached_property
    def max_speed(self) -> float:
        """Largest |velocity| on the faces."""
        speeds = [np.max(np.abs(np.asarray(v(self.grid.edges), dtype=float))) for v in self.model.velocities]
        return float(max(speeds))

    def rk4_steps(self, interval: float, courant: float = DEFAULT_COURANT) -> int:
        """Number of RK4 steps per control interval for a given Courant-like number."""
        stiffness = self.max_speed / self.grid.dx + self.model.max_exit_rate()
        return max(1, math.ceil(interval * stiffness / courant - 1e-12))

    def mass(self, rho: np.ndarray) -> np.ndarray:
        """Total mass ``Σ ρ dx`` over the last axis of stacked states."""
        return np.sum(rho, axis=-1) * self.grid.dx

    def casadi_rk4(self, interval: float, steps: int) -> ca.Function:
        """CasADi SX function ``Φ(ρ, u)``: ``steps`` RK4 steps across one interval."""
        rho0 = ca.SX.sym("rho", self.size)
        u = ca.SX.sym("u", self.model.n_controls)
        h = interval / steps
        rho = rho0
        for _ in range(steps):
            k1 = self._apply(rho, u)
            k2 = self._apply(rho + 0.5 * h * k1, u)
            k3 = self._apply(rho + 0.5 * h * k2, u)
            k4 = self._apply(rho + h * k3, u)
            rho = rho + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("Phi", [rho0, u], [rho], ["rho", "u"], ["rho_next"])

    def _apply(self, rho: ca.SX, u: ca.SX) -> ca.SX:
        a0, controls = self.operators
        out = ca.mtimes(_to_casadi(a0), rho)
        for c, matrix in enumerate(controls):
            if matrix.nnz:
                out += u[c] * ca.mtimes(_to_casadi(matrix), rho)
        return out


def _to_casadi(matrix: sp.spmatrix) -> ca.DM:
    csc = sp.csc_matrix(matrix)
    csc.eliminate_zeros()
    csc.sort_indices()
    sparsity = ca.Sparsity(csc.shape[0], csc.shape[1], csc.indptr.tolist(), csc.indices.tolist())
    return ca.DM(sparsity, csc.data.tolist())
