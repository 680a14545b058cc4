"""The generator ``A(u) = T + F_u(u) ⊗ I`` of the discretised dynamics, its RK4 polynomial and one step.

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

Beyond the paper, rates that depend on the position make the switching part
``Σ_g F_g(u) ⊗ diag(d_g)``, one term per profile group (a uniform model keeps the
one dense product), and noisy states add a diffusion ``L`` that a step splits
off and applies exactly on both sides: ``E T(hA) E`` with ``E = exp((h/2) L)``
(Strang). The derivatives in u pass through ``T(hA)`` only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar, cast

import numpy as np
from numpy.typing import ArrayLike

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
    """One step of the discretised dynamics for one control value, and ``A(u)`` (or their transposes).

    ``A(u) x = T x + Σ_g (F_g ⊗ diag(d_g)) x`` (``(F ⊗ I) x`` for a uniform model), and one step is
    ``E_after T(h A) E_before x`` with the exact half-step diffusion ``E = exp((h/2) L)`` (identity
    without noise; :mod:`popocp.discretize.diffusion`). ``x`` is a state vector ``(N*M,)`` or a block
    of columns ``(N*M, k)``.

    A *batch* holds the generators of B control values at once (``switching`` ``(B, P, N, N)``,
    from :meth:`GeneratorFamily.at` with ``(B, C)`` controls) and acts on ``(B, N*M, ...)`` arrays:
    slice b by ``A(u_b)``. Its sparse matrices are block diagonal, B copies of the generator's, so
    that ``T`` acts on every slice in one product and the switching part is one batched N × N
    product. The sweeps across the intervals of one control run as one batch where they do not
    depend on each other (the derivatives of every interval's step).
    """

    transport: CSR  # T, or B copies of it on the diagonal for a batch; likewise the other sparse matrices
    scaled_transport: tuple[CSR, ...]  # (h/j) T for j in HORNER
    switching: np.ndarray  # (P, N, N): F_g(u) of every profile group, or their transposes; (B, P, N, N): a batch
    directions: np.ndarray  # (C, P, N, N): G_{c,g}, or their transposes — the derivatives of A in u
    h: float
    profiles: np.ndarray | None = None  # (P, M): d_g at the cells; None: one group with d = 1
    diffusion: tuple[CSR, ...] = ()  # the factors of E_before, applied in order; E_after applies them reversed

    @property
    def n_states(self) -> int:
        """Number of discrete states N."""
        return self.switching.shape[-1]

    @property
    def batch(self) -> int | None:
        """B for a batch of generators, None for one."""
        return self.switching.shape[0] if self.switching.ndim == 4 else None

    def _rows(self, x: np.ndarray) -> np.ndarray:
        """``x`` with the rows of the sparse matrices first: a batch's ``(B, N*M, ...)`` as ``(B*N*M, ...)``."""
        return x if self.batch is None else x.reshape(-1, *x.shape[2:])

    def mix(self, matrix: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``Σ_g (matrix[g] ⊗ diag(d_g)) x`` for ``(P, N, N)`` matrices: ``(matrix[0] ⊗ I) x`` if uniform.

        For a ``(B, P, N, N)`` batch, ``x`` is ``(B, N*M, ...)`` and slice b is mixed by ``matrix[b]``.
        """
        if matrix.ndim == 4:  # one batched product over the slices, each seen as (N, M*k)
            slices = x.reshape(x.shape[0], self.n_states, -1)
            if self.profiles is None:
                return np.matmul(matrix[:, 0], slices).reshape(x.shape)
            cells = slices.reshape(x.shape[0], self.n_states, self.profiles.shape[1], -1)
            mixed = sum(
                np.matmul(matrix[:, g], (cells * d[:, None]).reshape(slices.shape)) for g, d in enumerate(self.profiles)
            )
            return cast("np.ndarray", mixed).reshape(x.shape)
        if self.profiles is None:
            return matrix[0].dot(x.reshape(self.n_states, -1)).reshape(x.shape)  # dot: half the call cost of @ here
        blocks = x.reshape(self.n_states, self.profiles.shape[1], -1)
        return np.einsum("gab,gbmk->amk", matrix, self.profiles[:, None, :, None] * blocks).reshape(x.shape)

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        out = self.mix(self.switching, x)
        self.transport.multiply_add(self._rows(x), self._rows(out))
        return out

    def along(self, x: np.ndarray) -> np.ndarray:
        """``[B_c x]`` for every control, ``(C, *x.shape)``; the ``B_c`` do not depend on u, nor on a batch."""
        n_controls = self.directions.shape[0]
        if self.batch is None:
            if self.profiles is None:
                mixed = np.matmul(self.directions[:, 0], x.reshape(self.n_states, -1))  # (C, N, M*k)
            else:
                blocks = x.reshape(1, self.n_states, self.profiles.shape[1], -1) * self.profiles[:, None, :, None]
                mixed = np.matmul(self.directions, blocks.reshape(blocks.shape[0], self.n_states, -1)).sum(axis=1)
            return mixed.reshape(n_controls, *x.shape)
        slices = x.reshape(x.shape[0], self.n_states, -1)  # (B, N, M*k): every slice by the same B_c
        if self.profiles is None:
            mixed = np.matmul(self.directions[:, None, 0], slices[None])  # (C, B, N, M*k)
        else:  # (B, P, N, M, k): each slice weighted by every group's d_g, then summed over the groups
            cells = slices.reshape(x.shape[0], 1, self.n_states, self.profiles.shape[1], -1)
            weighted = (cells * self.profiles[:, None, :, None]).reshape(x.shape[0], -1, *slices.shape[1:])
            mixed = np.matmul(self.directions[:, None], weighted[None]).sum(axis=2)
        return mixed.reshape(n_controls, *x.shape)

    def _stage(self, j: int, y: np.ndarray, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``x + (h / HORNER[j]) A y``, into ``out`` if given (one generator of a uniform model: :meth:`rk4`)."""
        matrix = (self.h / HORNER[j]) * self.switching
        if out is None:
            out = self.mix(matrix, y)
        else:
            np.dot(matrix[0], y.reshape(self.n_states, -1), out=out.reshape(self.n_states, -1))
        out += x
        self.scaled_transport[j].multiply_add(self._rows(y), self._rows(out))
        return out

    def rk4(self, x: np.ndarray, work: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The RK4 polynomial ``T(hA) x`` (:func:`rk4_horner`, the transport pre-scaled by ``h/j``).

        With ``work``, two C-ordered arrays of the shape of ``x``, one generator of a uniform model steps a
        block of columns without allocating: stage j writes into ``work[j % 2]`` (it reads what stage j − 1
        wrote into the other), so the result is ``work[1]``. The numbers are the same.
        """
        if work is None or self.batch is not None or self.profiles is not None:
            return rk4_horner(x, self._stage)
        return rk4_horner(x, lambda j, y, start: self._stage(j, y, start, work[j % 2]))

    def diffuse_before(self, x: np.ndarray) -> np.ndarray:
        """``E_before x``: the half-step diffusion that opens a step (``x`` itself without noise)."""
        for factor in self.diffusion:
            x = (factor @ self._rows(x)).reshape(x.shape)
        return x

    def diffuse_after(self, x: np.ndarray) -> np.ndarray:
        """``E_after x``: the half-step diffusion that closes a step (the factors in reverse order)."""
        for factor in reversed(self.diffusion):
            x = (factor @ self._rows(x)).reshape(x.shape)
        return x

    def step(self, x: np.ndarray, work: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """One step ``E_after T(hA) E_before x`` (Strang splitting; ``T(hA) x`` without noise).

        ``work`` as in :meth:`rk4`; without noise the result may then be ``work[1]``.
        """
        if not self.diffusion:
            return self.rk4(x, work)
        return self.diffuse_after(self.rk4(self.diffuse_before(x), work))


@dataclass(frozen=True)
class GeneratorFamily:
    """The fixed parts of ``A(u)`` for one discretisation and RK4 step ``h``; :meth:`at` picks a control.

    Its sparse matrices are stored ``copies`` times on the diagonal, so that a batch of up to ``copies``
    generators takes its block-diagonal matrices as views (:meth:`CSR.leading`), and one generator the
    first block, whose views are made once (``single``: the transport, its scaled copies and the diffusion's
    factors, and their transposes), since a solve asks for one generator some ten thousand times.
    """

    transport: CSR
    transport_transpose: CSR
    scaled: tuple[CSR, ...]
    scaled_transpose: tuple[CSR, ...]
    model: PopulationModel
    h: float
    profiles: np.ndarray | None = None
    diffusion: tuple[CSR, ...] = ()
    diffusion_transpose: tuple[CSR, ...] = ()
    copies: int = 1
    single: dict[bool, tuple[CSR, tuple[CSR, ...], tuple[CSR, ...]]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        single = {transpose: self._sparse(transpose, 1) for transpose in (False, True)}
        object.__setattr__(self, "single", single)  # derived once from the fields, never changed

    @property
    def per_control(self) -> np.ndarray:
        """``(C, P, N, N)``: the switching pattern ``G_{c,g}`` of every control and profile group (eq. (2))."""
        return self.model.switching_matrices[1]

    @property
    def n_controls(self) -> int:
        """Number of controls C."""
        return self.per_control.shape[0]

    @classmethod
    def build(
        cls, discretization: Discretization, h: float, speed_scale: ArrayLike | None = None, copies: int = 1
    ) -> GeneratorFamily:
        """From a discretisation's transport, profiles and diffusion and its model's switching matrices (eq. (2)).

        ``speed_scale`` ``(N,)`` multiplies every state's velocity. The upwind fluxes are linear in the
        velocity and take their side from its sign only, so the transport of state i scales by ``s_i > 0``
        exactly: ``T(s) = (diag(s) ⊗ I) T``. ``copies``: the largest batch whose matrices are made now (a
        larger one makes its own).
        """
        matrix = discretization.transport
        if speed_scale is not None:
            import scipy.sparse as sp

            rows = np.repeat(np.asarray(speed_scale, dtype=float), discretization.grid.size)
            matrix = sp.diags(rows) @ matrix
        transport = CSR.of(matrix)
        transpose = CSR.of(matrix.T)
        diffusion = discretization.diffusion_half_step(h / 2)
        return cls(
            transport.repeated(copies),
            transpose.repeated(copies),
            tuple(transport.scaled(h / j).repeated(copies) for j in HORNER),
            tuple(transpose.scaled(h / j).repeated(copies) for j in HORNER),
            discretization.model,
            h,
            discretization.profiles,
            tuple(CSR.of(f).repeated(copies) for f in diffusion),
            tuple(CSR.of(f.T).repeated(copies) for f in diffusion),
            copies,
        )

    def blocks(self, matrix: CSR, copies: int) -> CSR:
        """``copies`` blocks of one of this family's stacked matrices: views, or made here beyond :attr:`copies`."""
        size = matrix.shape[0] // self.copies
        return matrix.leading(copies * size) if copies <= self.copies else matrix.leading(size).repeated(copies)

    def _sparse(self, transpose: bool, copies: int) -> tuple[CSR, tuple[CSR, ...], tuple[CSR, ...]]:
        """The transport, its scaled copies and the diffusion's factors (or their transposes) of ``copies``
        generators (:meth:`blocks`)."""
        transport, scaled, diffusion = (
            (self.transport_transpose, self.scaled_transpose, self.diffusion_transpose)
            if transpose
            else (self.transport, self.scaled, self.diffusion)
        )
        return (
            self.blocks(transport, copies),
            tuple(self.blocks(matrix, copies) for matrix in scaled),
            tuple(self.blocks(matrix, copies) for matrix in diffusion),
        )

    def at(self, u: np.ndarray, transpose: bool = False) -> Generator:
        """``A(u)`` and its step (or their transposes) for one control value ``u`` (C,), or a batch ``(B, C)``."""
        switching = self.model.switching_matrix(u)
        transport, scaled, diffusion = (  # one generator: the first blocks; a batch: block diagonal
            self.single[transpose] if switching.ndim == 3 else self._sparse(transpose, switching.shape[0])
        )
        return Generator(
            transport,
            scaled,
            np.swapaxes(switching, -1, -2) if transpose else switching,
            self.per_control.transpose(0, 1, 3, 2) if transpose else self.per_control,
            self.h,
            self.profiles,
            diffusion,
        )


def casadi_interval_map(family: GeneratorFamily, steps: int) -> Any:
    """CasADi SX function ``Φ(ρ, u)``: ``steps`` steps (:meth:`Generator.step`) across one control interval."""
    import casadi as ca

    transport = family.blocks(family.transport, 1).to_casadi()
    diffusion = [family.blocks(factor, 1).to_casadi() for factor in family.diffusion]
    constant, per_control = family.model.switching_matrices
    n_states = constant.shape[-1]
    size = transport.size1()
    rho0 = ca.SX.sym("rho", size)
    u = ca.SX.sym("u", family.n_controls)
    switching = [
        ca.DM(constant[g])
        + sum(
            (u[c] * ca.DM(per_control[c, g]) for c in range(family.n_controls) if np.any(per_control[c, g])),
            ca.SX.zeros(n_states, n_states),
        )
        for g in range(constant.shape[0])
    ]
    cells = size // n_states
    profiles = (
        None if family.profiles is None else [ca.DM(np.repeat(d[:, None], n_states, axis=1)) for d in family.profiles]
    )

    def apply(y: Any) -> Any:  # A(u) y = T y + Σ_g (F_g(u) ⊗ diag(d_g)) y
        blocks = ca.reshape(y, cells, n_states)  # column i: state i (CasADi reshapes column-major)
        mixed: Any
        if profiles is None:
            mixed = ca.mtimes(blocks, switching[0].T)
        else:
            mixed = sum(ca.mtimes(ca.times(blocks, d), f.T) for d, f in zip(profiles, switching))
        return ca.mtimes(transport, y) + ca.vec(mixed)

    def stage(j: int, y: Any, x: Any) -> Any:
        return x + (family.h / HORNER[j]) * apply(y)

    rho = rho0
    for _ in range(steps):
        for factor in diffusion:
            rho = ca.mtimes(factor, rho)
        rho = rk4_horner(rho, stage)
        for factor in reversed(diffusion):
            rho = ca.mtimes(factor, rho)
    return ca.Function("Phi", [rho0, u], [rho], ["rho", "u"], ["rho_next"])
