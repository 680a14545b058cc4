"""Method of lines: eq. (1) on a finite-volume grid as the linear ODE system

    dρ/dt = A(u) ρ + L ρ,    A(u) = T + F_u(u) ⊗ I,

with ρ the stacked cell averages of all states (state-major: ``ρ[i*M + j]``
is state ``i`` in cell ``j``). ``T`` holds the transport of every state
(:mod:`popocp.discretize.schemes`), block-diagonal and fixed; the switching
matrix ``F_u(u) = F_0 + Σ_c u_c G_c`` of eq. (2) acts cell by cell. The
system is linear in ρ and affine in u, which every solver in the package
exploits; :mod:`popocp.discretize.operators` applies A(u) and its RK4
polynomial. ``L`` is the diffusion of noisy states (:mod:`popocp.discretize.diffusion`;
absent in the paper), stepped exactly by splitting. Where rates depend on the
position (zones), ``F_u(u) ⊗ I`` becomes ``Σ_g F_g(u) ⊗ diag(d_g)``, with ``d_g``
the cell averages of each profile group (:attr:`Discretization.profiles`).

In the plane the transport is assembled dimension by dimension: every row
of cells along x is a one-dimensional transport with the x-velocity at its
faces, every column along y one with the y-velocity, and ``∇·(vρ)`` is their
sum. The flux through a face is its one-dimensional reconstruction times the
velocity at the face centre (seen from either side where the field jumps,
:func:`popocp.discretize.schemes.transport_matrix`), so the scheme is
conservative and, for fields that vary in the transverse direction,
second-order accurate.

scipy.sparse is imported by the methods that assemble the transport, so that
importing this module (as the spec layer does) does not load it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, cast

import numpy as np

from popocp.discretize.grid import Grid, PlaneGrid
from popocp.discretize.schemes import SCHEMES, transport_matrix
from popocp.model import PopulationModel

if TYPE_CHECKING:
    import scipy.sparse as sp

#: RK4 steps are chosen so that (max|v|/dx + max exit rate) * dt stays below this.
DEFAULT_COURANT = 0.8

#: Where the two sides of a face are sampled, in cell widths from the face.
FACE_OFFSET = 1e-9


@dataclass(frozen=True)
class Discretization:
    """A :class:`PopulationModel` on a :class:`Grid` with a named scheme."""

    model: PopulationModel
    grid: Grid | PlaneGrid
    scheme_name: str

    @cached_property
    def transport(self) -> sp.csr_matrix:
        """The transport part of ``A_0``: block-diagonal, one block per state (size N*M)."""
        import scipy.sparse as sp

        return sp.block_diag([self._transport(velocity) for velocity in self.model.velocities], format="csr")

    def _transport(self, velocity: tuple) -> sp.csr_matrix:
        """Transport matrix of one state: the sum of the line transports along every axis."""
        import scipy.sparse as sp

        scheme = SCHEMES[self.scheme_name]
        sides = self.face_velocities(velocity)  # per axis: (just left of / below every face, just right / above)
        x_boundary, *y_boundary = self.model.boundary_types
        if self.grid.dimension == 1:
            left, right = sides[0]
            return transport_matrix(left, cast("Grid", self.grid).dx, scheme, right, x_boundary)
        grid = cast("PlaneGrid", self.grid)
        nx, ny = grid.shape
        (x_left, x_right), (y_left, y_right) = sides  # (nx + 1, ny) and (nx, ny + 1)
        rows, cols, values = [], [], []
        for j in range(ny):  # the row of cells i * ny + j, i = 0 … nx − 1
            line = transport_matrix(x_left[:, j], grid.x.dx, scheme, x_right[:, j], x_boundary).tocoo()
            rows.append(line.row * ny + j)
            cols.append(line.col * ny + j)
            values.append(line.data)
        for i in range(nx):  # the column of cells i * ny + j, j = 0 … ny − 1
            line = transport_matrix(y_left[i, :], grid.y.dx, scheme, y_right[i, :], y_boundary[0]).tocoo()
            rows.append(i * ny + line.row)
            cols.append(i * ny + line.col)
            values.append(line.data)
        size = self.grid.size
        return sp.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(size, size))

    def face_velocities(self, velocity: tuple) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """The velocity component normal to every face, just before and just after it along the axis.

        Per axis a pair ``(v_L, v_R)``: evaluated at ``FACE_OFFSET`` cell widths on either side of the
        face centre (on the boundary faces: at the face), so that a field that jumps at a face (the edge
        of an obstacle) is seen from both sides, and a continuous field is its face value. Shapes ``(M + 1,)`` on an
        interval; in the plane ``(nx + 1, ny)`` on the x-faces and ``(nx, ny + 1)`` on the y-faces.
        """
        axes = self.grid.axes
        out: list[tuple[np.ndarray, np.ndarray]] = []
        for a, component in enumerate(velocity):
            sides = []
            for sign in (-1.0, 1.0):
                points = [axis.edges if b == a else axis.centers for b, axis in enumerate(axes)]
                points[a] = points[a] + sign * FACE_OFFSET * axes[a].dx
                points[a][[0, -1]] = axes[a].lower, axes[a].upper  # a boundary face: the normal velocity on it
                grid = np.meshgrid(*points, indexing="ij")
                sides.append(np.broadcast_to(np.asarray(component(*grid), dtype=float), grid[0].shape))
            out.append((sides[0], sides[1]))  # sign −1, +1
        return tuple(out)

    @property
    def size(self) -> int:
        """Length N*M of the state vector."""
        return self.model.n_states * self.grid.size

    @cached_property
    def profiles(self) -> np.ndarray | None:
        """``(P, M)``: the cell averages of every profile group's ``d_g`` (:attr:`PopulationModel.profiles`).

        None for a :attr:`~PopulationModel.uniform` model, whose one group has ``d = 1``: the generator
        then takes the paper's fast path ``F_u(u) ⊗ I``.
        """
        if self.model.uniform:
            return None
        ones = np.ones(self.grid.size)
        return np.array([ones if p is None else self.grid.cell_averages(p.function) for p in self.model.profiles])

    @cached_property
    def diffusion_coefficients(self) -> tuple[np.ndarray | None, ...]:
        """The cell averages of every state's ``D_i``, shaped like the grid (None for a state without noise)."""
        return tuple(
            None if d is None else self.grid.cell_averages(d).reshape(self.grid.shape)
            for d in self.model.diffusion_fields
        )

    @cached_property
    def diffusion(self) -> sp.csr_matrix | None:
        """``L`` (N*M, N*M), block-diagonal: ``Δ(D_i ρ_i)`` of every state (:mod:`~popocp.discretize.diffusion`).

        None when no state diffuses.
        """
        import scipy.sparse as sp

        from popocp.discretize.diffusion import diffusion_operator

        if all(d is None for d in self.diffusion_coefficients):
            return None
        zero = sp.csr_matrix((self.grid.size, self.grid.size))
        spacings = [axis.dx for axis in self.grid.axes]
        return sp.block_diag(
            [
                zero if d is None else diffusion_operator(d, spacings, self.model.boundary_types)
                for d in self.diffusion_coefficients
            ],
            format="csr",
        )

    def diffusion_sizes(self, s: float) -> list[tuple[int, int, float, int]]:
        """``(state, axis, D_max s / Δx², band)`` of every diffusing state and axis for the half step ``s``.

        The band is the predicted width, in cells, of ``exp(s L_a)`` after the entries below 1e-18 are
        dropped: a Gaussian of spread ``σ = sqrt(2 D_max s)`` is that small beyond ``9σ`` (at most the
        axis's cells). Nothing is assembled: the limits of :mod:`popocp.spec.limits` are checked on it first.
        """
        out = []
        for i, d in enumerate(self.diffusion_coefficients):
            if d is None:
                continue
            largest = float(np.max(d))
            for a, axis in enumerate(self.grid.axes):
                spread = math.sqrt(2 * largest * s) / axis.dx
                out.append((i, a, largest * s / axis.dx**2, min(axis.cells, 2 * math.ceil(9 * spread) + 1)))
        return out

    def diffusion_half_step(self, s: float) -> tuple[sp.csr_matrix, ...]:
        """``exp(s L)`` as one factor per axis (applied in order), block-diagonal over the states; () without noise.

        See :func:`popocp.discretize.diffusion.half_step_factors`.
        """
        import scipy.sparse as sp

        from popocp.discretize.diffusion import half_step_factors

        if self.diffusion is None:
            return ()
        spacings = [axis.dx for axis in self.grid.axes]
        identity = (sp.identity(self.grid.size, format="csr"),) * self.grid.dimension
        per_state = [
            identity if d is None else half_step_factors(d, spacings, self.model.boundary_types, s)
            for d in self.diffusion_coefficients
        ]
        return tuple(
            sp.block_diag([factors[a] for factors in per_state], format="csr") for a in range(self.grid.dimension)
        )

    def max_exit_rate(self) -> float:
        """Largest total rate out of any state, at any cell, over the control box (for the step-size choice)."""
        rates = self.model.exit_rates()  # (P, N)
        if self.profiles is None:
            return float(np.max(rates[0], initial=0.0))
        return float(np.max(self.profiles.T @ rates, initial=0.0))

    @cached_property
    def initial_state(self) -> np.ndarray:
        """Cell averages of the initial densities (eq. (8)), stacked."""
        return np.concatenate([self.grid.cell_averages(f) for f in self.model.initial_densities])

    @cached_property
    def max_speeds(self) -> np.ndarray:
        """``(N, D)``: the largest |velocity component| of each state on the faces normal to each axis."""
        return np.array(
            [
                [float(max(np.max(np.abs(left)), np.max(np.abs(right)))) for left, right in self.face_velocities(v)]
                for v in self.model.velocities
            ]
        )

    def rk4_steps(
        self, interval: float, courant: float = DEFAULT_COURANT, speed_scale: np.ndarray | None = None
    ) -> int:
        """Number of RK4 steps per control interval for a given Courant-like number.

        The stiffness estimate is ``max_i s_i Σ_axes max|v_{i,a}| / Δ_a + max exit rate``, with ``s_i`` the
        ``speed_scale`` of state i (1 by default). Diffusion does not count: it is stepped exactly
        (:mod:`popocp.discretize.diffusion`).
        """
        return max(1, math.ceil(interval * self.stiffness(speed_scale) / courant - 1e-12))

    def stiffness(self, speed_scale: np.ndarray | None = None) -> float:
        """``max_i s_i Σ_axes max|v_{i,a}| / Δ_a + max exit rate``: an RK4 step h has Courant number ``h ×`` this."""
        spacing = np.array([axis.dx for axis in self.grid.axes])
        transport = self.max_speeds @ (1.0 / spacing)
        if speed_scale is not None:
            transport = transport * np.asarray(speed_scale, dtype=float)
        return float(np.max(transport)) + self.max_exit_rate()

    def mass(self, rho: np.ndarray) -> np.ndarray:
        """Total mass ``Σ ρ |cell|`` over the last axis of stacked states."""
        return np.sum(rho, axis=-1) * self.grid.cell_volume
