"""Linear upwind-biased finite-volume reconstructions for the transport part F_∂ of eq. (1).

Each state i moves with velocity ``v_i(x)``; its density obeys
``∂ρ_i/∂t + ∂(v_i ρ_i)/∂x = 0`` (for the paper, v = (−k1, k2, 0), which is
F_∂ = diag(k1 ∂x, −k2 ∂x, 0)). The flux through a face is ``v_face * ρ_face``,
where ``ρ_face`` is a fixed linear combination of the cell averages on the
upwind side of the face. Outside the domain the density is zero (the
zero-inflow boundary of eq. (13)), so an inflow boundary face carries no flux;
an outflow boundary face takes the first-order upwind value, so that mass only
ever leaves there. Mass that flows out is reported. A ``reflecting`` axis has
no flux through its end faces (robots pile up against the wall), and a
``periodic`` one joins them into one face (a ring).

The high-order stencil is used only where the flow is uniform in direction:
a face whose stencil reaches a face with zero velocity or the opposite sign
(a stagnation point, the edge of an obstacle inside which robots stop, a
reflecting wall) takes the first-order upwind value instead. Robots that run into an obstacle pile up
in its first cell; reconstructing a face value across that pile would drain
the cells upstream of it below zero.

A scheme is one :class:`Scheme` entry in :data:`SCHEMES`; adding one is
adding its stencil. scipy.sparse is imported by :func:`transport_matrix`
only, so that the spec layer can check scheme names without loading it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import scipy.sparse as sp


@dataclass(frozen=True)
class Scheme:
    """Face reconstruction for a non-negative face velocity.

    Attributes
    ----------
    name
        Registry name used in specs (``discretization.scheme``).
    stencil
        ``{offset: coefficient}``: the face value between cells ``j`` and
        ``j + 1`` is ``sum(c * rho[j + offset])`` when the flow goes from
        ``j`` to ``j + 1``; the mirror image is used for the opposite sign.
    order
        Formal order of accuracy for smooth solutions.
    """

    name: str
    stencil: dict[int, float]
    order: int

    @cached_property
    def rk4_courant_limit(self) -> float:
        """The largest Courant number ``σ = |v| h / Δx`` at which classical RK4 is stable with this scheme.

        Von Neumann analysis of the interior stencil: the semi-discrete transport of a Fourier mode
        ``e^{ijθ}`` is ``(|v|/Δx) λ(θ)`` with ``λ(θ) = −(1 − e^{−iθ}) Σ_o c_o e^{ioθ}``, and a step multiplies it
        by ``R(σ λ(θ))``, ``R(z) = 1 + z + z²/2 + z³/6 + z⁴/24``. The limit is the largest σ with
        ``|R(σ λ(θ))| ≤ 1`` at every θ (bisection on :data:`FOURIER_MODES` angles): 1.393 for ``upwind1``,
        1.745 for ``upwind3`` and 1.732 for ``upwind5``. Beyond it the short waves grow at every step.
        """
        theta = np.linspace(0.0, 2.0 * np.pi, FOURIER_MODES)
        offsets, coefficients = np.array(list(self.stencil)), np.array(list(self.stencil.values()))
        symbol = -(1.0 - np.exp(-1j * theta)) * (coefficients[:, None] * np.exp(1j * offsets[:, None] * theta)).sum(0)
        low, high = 0.0, 4.0  # RK4's region reaches no further than 2.79 from the origin
        for _ in range(50):
            courant = 0.5 * (low + high)
            z = courant * symbol
            if np.max(np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)) <= 1.0 + 1e-12:
                low = courant
            else:
                high = courant
        return low


#: Angles θ on [0, 2π] at which :attr:`Scheme.rk4_courant_limit` checks the amplification of a Fourier mode.
FOURIER_MODES = 4097


SCHEMES: dict[str, Scheme] = {
    scheme.name: scheme
    for scheme in (
        Scheme("upwind1", {0: 1.0}, 1),  # first-order upwind (diffusive: error ≈ |v| dx / 2)
        Scheme("upwind3", {-1: -1.0 / 6.0, 0: 5.0 / 6.0, 1: 2.0 / 6.0}, 3),  # third-order upwind-biased (κ = 1/3)
        Scheme("upwind5", {-2: 2.0 / 60.0, -1: -13.0 / 60.0, 0: 47.0 / 60.0, 1: 27.0 / 60.0, 2: -3.0 / 60.0}, 5),
    )
}


def transport_matrix(
    face_velocity: np.ndarray,
    dx: float,
    scheme: Scheme,
    velocity_right: np.ndarray | None = None,
    boundary: str = "outflow",
) -> sp.csr_matrix:
    """Matrix ``T`` of the semi-discrete transport ``dρ/dt = T ρ`` for one state.

    The flux through a face is ``v_L⁺ ρ_L + v_R⁻ ρ_R``: the velocity just left
    of the face times the reconstruction from the left when it points right,
    plus the velocity just right of the face times the reconstruction from
    the right when it points left. For a continuous field ``v_L = v_R`` and
    this is plain upwinding; where the field jumps at a face (the edge of an
    obstacle), robots inside the obstacle (``v = 0`` on their side) never
    cross the face, while robots running into it do.

    Parameters
    ----------
    face_velocity
        ``(cells + 1,)`` velocity at every face, boundaries included (``v_L``,
        taken just left of the face where the field jumps).
    dx
        Cell width.
    scheme
        Face reconstruction.
    velocity_right
        ``v_R``, the velocity just right of every face; default ``face_velocity``.
    boundary
        ``outflow`` (eq. (13): zero density outside, so no inflow; the outflow is
        first-order upwind), ``reflecting`` (no flux through the end faces: robots
        pile up at the wall) or ``periodic`` (the end faces are one face: the
        stencils wrap around, with ``v_L`` of the upper end and ``v_R`` of the lower).

    Returns
    -------
    scipy.sparse.csr_matrix
        ``(cells, cells)`` matrix; its columns sum to zero except, for outflow,
        in the cells next to an outflow boundary face, whose sums are negative.
    """
    import scipy.sparse as sp

    left = np.asarray(face_velocity, dtype=float)
    right = left if velocity_right is None else np.asarray(velocity_right, dtype=float)
    cells = left.size - 1
    periodic = boundary == "periodic"
    if periodic:  # face 0 is face `cells`: seen from the left at the upper end, from the right at the lower
        left, right = np.concatenate([left[-1:], left[1:-1]]), right[:-1]
    faces = left.size
    offsets, coefficients = np.array(list(scheme.stencil)), np.array(list(scheme.stencil.values()))
    low, high = int(offsets.min()), int(offsets.max())
    rightward = (left > 0) & (right > 0)  # faces where the flow is uniformly to the right on both sides
    leftward = (left < 0) & (right < 0)
    if boundary == "reflecting":  # a wall stops the flow into it like an obstacle: robots pile up against it
        rightward[-1] = leftward[0] = False
    # Every array below is indexed [face, side, offset, cell on either side of the face], the side being
    # v_L⁺ (to the right) or v_R⁻ (to the left); the entries are taken in that (C) order.
    face = np.arange(faces)[:, None]
    to_right = np.array([True, False])[None, :]
    velocity = np.stack([left, right], axis=1)  # (faces, 2): only v_L⁺ and v_R⁻ carry flux
    carries = np.where(to_right, velocity > 0, velocity < 0)
    end = np.zeros((faces, 1), dtype=bool) if periodic else (face == 0) | (face == cells)
    # a wall, or an inflow boundary face: zero inflow (eq. (13)) means zero flux
    carries &= ~(end & ((boundary == "reflecting") | ((face == 0) == to_right)))
    # The faces around the stencil's cells: face-1+low … face+high (v > 0) or face-high … face-low+1 (v < 0).
    window = np.arange(high - low + 2)
    around = np.stack([face - 1 + low + window, face - high + window], axis=1)  # (faces, 2, window)
    direction = np.stack([rightward, leftward])  # (2, faces)
    side = np.arange(2)[None, :, None]
    if periodic:
        uniform = np.all(direction[side, around % faces], axis=2)
    else:  # faces beyond the ends are not in the stencil's reach
        inside = (around >= 0) & (around <= cells)
        uniform = np.all(direction[side, np.clip(around, 0, cells)] | ~inside, axis=2)
    # An outflow boundary face has no downwind data: first-order upwind there keeps the outflux v ρ ≥ 0.
    first_order = (end | ~uniform)[:, :, None]  # (faces, 2, 1): offset 0 with coefficient 1 only
    coefficient = np.where(first_order, np.where(offsets == 0, 1.0, 0.0), coefficients)
    used = carries[:, :, None] & (~first_order | (offsets == 0))
    cell = np.where(to_right[:, :, None], face[:, :, None] - 1 + offsets, face[:, :, None] - offsets)
    if periodic:
        cell %= cells
    else:
        used &= (cell >= 0) & (cell < cells)  # zero density outside the domain
    flux = velocity[:, :, None] * coefficient / dx
    # the flux leaves the cell on the left of the face and enters the cell on its right
    target = np.broadcast_to(np.stack([(face - 1) % cells, face], axis=-1)[:, :, None, :], (*flux.shape, 2))
    has_target = np.stack([np.full(faces, periodic) | (face[:, 0] >= 1), face[:, 0] < cells], axis=-1)
    keep = used[..., None] & has_target[:, None, None, :]
    values = np.stack([-flux, flux], axis=-1)
    columns = np.broadcast_to(cell[..., None], values.shape)
    return sp.csr_matrix((values[keep], (target[keep], columns[keep])), shape=(cells, cells))
