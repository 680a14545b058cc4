"""The population model of eqs. (1)-(2), independent of any grid.

A robot is a stochastic hybrid automaton: a discrete state ``q`` and a
position ``x`` (a point of an interval, or of a rectangle in the plane). In
state ``i`` it moves with velocity ``v_i(x)``; it jumps from state ``j`` to
state ``i`` at a rate that is either a control or a constant. The densities
``ρ_i(x, t)`` obey

    ∂ρ/∂t = F_u(u) ρ − ∇·(v ρ),                                     (1)

where the column ``j`` of the switching matrix ``F_u`` holds the rates out of
``j`` (eq. (2)): ``F_u[i, j] = rate(j → i)`` and
``F_u[j, j] = −Σ_i rate(j → i)``. The control enters affinely,
``F_u(u) = F_0 + Σ_c u_c G_c``.

Beyond the paper (Prorok, Correll & Martinoli 2011; Berman et al. 2009):

- **Diffusion.** A state may move with noise, ``dp = v dt + sqrt(2 D(p)) dW``
  (Itô); its density then obeys ``∂ρ_i/∂t = … + Δ(D_i ρ_i)``.
- **Boundaries.** Each axis ends in ``outflow`` walls (zero inflow, eq. (13):
  robots that leave are lost), ``reflecting`` walls (zero flux: robots stop at
  the wall, their noise is mirrored) or is ``periodic`` (a ring).
- **Rates by position.** A transition's rate may carry a spatial profile
  ``d(p) ≥ 0`` (a zone indicator, for robots that sense which zone they are
  in): ``rate(j → i; p) = u_c d(p)``. Grouping the transitions by profile,

      F_u(u; p) = Σ_g d_g(p) (F_{0,g} + Σ_c u_c G_{c,g}),

  where group g = 0 is the uniform profile d = 1 when any transition has none.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

Field = Callable[..., np.ndarray]
"""A vectorised function of the coordinates: ``f(x)`` on an interval, ``f(x, y)`` in the plane."""


#: The boundary types of an axis (``domain.boundary``); the first is the default.
BOUNDARIES = ("outflow", "reflecting", "periodic")


@dataclass(frozen=True)
class Profile:
    """A spatial factor ``d(p) ≥ 0`` of a transition's rate; profiles with equal labels are the same.

    Attributes
    ----------
    label
        What the profile is, as written in the spec (e.g. ``"(1.25 < x < 2.25) * (x > 0)"``).
    function
        ``d`` as a vectorised function of the coordinates.
    """

    label: str
    function: Field = field(compare=False, hash=False)


@dataclass(frozen=True)
class Transition:
    """A jump ``source → target`` at a control's rate or at a constant rate, times an optional profile."""

    source: int
    target: int
    control: int | None
    constant: float = 0.0
    profile: Profile | None = None


@dataclass(frozen=True)
class PopulationModel:
    """Everything eq. (1) needs, as functions of the coordinates; built from a spec.

    ``velocities[i][a]`` is the component along axis ``a`` of state ``i``'s velocity; ``diffusions[i]``
    is state ``i``'s diffusion coefficient ``D_i(p) ≥ 0`` (None: none; an empty tuple: no state diffuses);
    ``boundaries[a]`` is the boundary type of axis ``a`` (:data:`BOUNDARIES`; empty: all ``outflow``).
    """

    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    control_lower: np.ndarray
    control_upper: np.ndarray
    velocities: tuple[tuple[Field, ...], ...]
    initial_densities: tuple[Field, ...]
    transitions: tuple[Transition, ...]
    diffusions: tuple[Field | None, ...] = ()
    boundaries: tuple[str, ...] = ()

    @property
    def dimension(self) -> int:
        """Dimension of the operating space (1 or 2)."""
        return len(self.velocities[0])

    @property
    def n_states(self) -> int:
        """Number of discrete states N."""
        return len(self.state_names)

    @property
    def n_controls(self) -> int:
        """Number of controls."""
        return len(self.control_names)

    @property
    def boundary_types(self) -> tuple[str, ...]:
        """The boundary type of every axis (``outflow`` where none is given)."""
        return self.boundaries or (BOUNDARIES[0],) * self.dimension

    @property
    def diffusion_fields(self) -> tuple[Field | None, ...]:
        """``D_i`` of every state, None for a state that does not diffuse."""
        return self.diffusions or (None,) * self.n_states

    @cached_property
    def profiles(self) -> tuple[Profile | None, ...]:
        """The distinct profiles of the transitions in order of appearance; None is the uniform profile d = 1."""
        return tuple(dict.fromkeys(t.profile for t in self.transitions)) or (None,)

    @property
    def uniform(self) -> bool:
        """Whether every rate is the same everywhere (the paper's broadcast): one group, of profile 1."""
        return self.profiles == (None,)

    @cached_property
    def switching_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``F_0`` (P, N, N) and ``G`` (C, P, N, N), one slice per profile group (:attr:`profiles`); read-only.

        ``F_u(u; p) = Σ_g d_g(p) (F_0[g] + Σ_c u_c G[c, g])`` (eq. (2) with rates by position).
        """
        n, groups = self.n_states, {profile: g for g, profile in enumerate(self.profiles)}
        constant = np.zeros((len(groups), n, n))
        per_control = np.zeros((self.n_controls, len(groups), n, n))
        for transition in self.transitions:
            g = groups[transition.profile]
            if transition.control is None:
                matrix, rate = constant[g], transition.constant
            else:
                matrix, rate = per_control[transition.control, g], 1.0
            matrix[transition.target, transition.source] += rate
            matrix[transition.source, transition.source] -= rate
        constant.flags.writeable = per_control.flags.writeable = False
        return constant, per_control

    def switching_matrix(self, u: np.ndarray) -> np.ndarray:
        """``F_0[g] + Σ_c u_c G[c, g]`` of every profile group g, ``(P, N, N)``, for one control value ``u`` (C,).

        For a :attr:`uniform` model the one slice is ``F_u(u)`` of eq. (2). Controls ``(B, C)`` give
        ``(B, P, N, N)``, one set per row.
        """
        constant, per_control = self.switching_matrices
        u = np.asarray(u, dtype=float)
        return constant + u.dot(per_control.reshape(u.shape[-1], -1)).reshape(*u.shape[:-1], *constant.shape)

    def exit_rates(self) -> np.ndarray:
        """``(P, N)``: per profile group, the largest total rate out of each state over the control box."""
        constant, per_control = self.switching_matrices
        out_of = -np.diagonal(per_control, axis1=2, axis2=3)  # (C, P, N)
        return -np.diagonal(constant, axis1=1, axis2=2) + np.sum(
            np.maximum(out_of * self.control_upper[:, None, None], out_of * self.control_lower[:, None, None]), axis=0
        )
