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
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

Field = Callable[..., np.ndarray]
"""A vectorised function of the coordinates: ``f(x)`` on an interval, ``f(x, y)`` in the plane."""


@dataclass(frozen=True)
class Transition:
    """A jump ``source → target`` at a control's rate or at a constant rate."""

    source: int
    target: int
    control: int | None
    constant: float = 0.0


@dataclass(frozen=True)
class PopulationModel:
    """Everything eq. (1) needs, as functions of the coordinates; built from a spec.

    ``velocities[i][a]`` is the component along axis ``a`` of state ``i``'s velocity.
    """

    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    control_lower: np.ndarray
    control_upper: np.ndarray
    velocities: tuple[tuple[Field, ...], ...]
    initial_densities: tuple[Field, ...]
    transitions: tuple[Transition, ...]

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

    @cached_property
    def switching_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``F_0`` (N, N) and ``G`` (C, N, N) with ``F_u(u) = F_0 + Σ_c u_c G_c`` (eq. (2)); read-only."""
        n = self.n_states
        constant = np.zeros((n, n))
        per_control = np.zeros((self.n_controls, n, n))
        for transition in self.transitions:
            if transition.control is None:
                matrix, rate = constant, transition.constant
            else:
                matrix, rate = per_control[transition.control], 1.0
            matrix[transition.target, transition.source] += rate
            matrix[transition.source, transition.source] -= rate
        constant.flags.writeable = per_control.flags.writeable = False
        return constant, per_control

    def switching_matrix(self, u: np.ndarray) -> np.ndarray:
        """``F_u(u)`` of eq. (2) for one control value ``u`` (C,)."""
        constant, per_control = self.switching_matrices
        return constant + np.tensordot(np.asarray(u, dtype=float), per_control, axes=1)

    def max_exit_rate(self) -> float:
        """Largest total rate out of any state over the control box (for step-size choice)."""
        constant, per_control = self.switching_matrices
        worst = -np.diag(constant) + np.sum(
            np.maximum(-np.diagonal(per_control, axis1=1, axis2=2) * self.control_upper[:, None],
                       -np.diagonal(per_control, axis1=1, axis2=2) * self.control_lower[:, None]),
            axis=0,
        )
        return float(np.max(worst, initial=0.0))
