"""The objective J^ε as a sum of terms, written once for every solver, the checker and the robots.

The paper maximises the terminal functional of eq. (3), regularised by the
control cost of eq. (15):

    J^ε(u) = Σ_i ∫_X w_i(x) ρ_i(x, T) dx − ε ∫_0^T Σ_c u_c(t)² dt.

An :class:`Objective` holds its terms without a grid: the terminal terms
(:class:`TerminalWeight`, eq. (3); :class:`TerminalTarget`, a tracking term),
the running terms (:class:`RunningWeight`, :class:`RunningTarget`: the same
integrands averaged over [0, T]) and the control cost (:class:`ControlCostL2`,
eq. (15), or :class:`ControlCostL1`). :meth:`Objective.on` places it on a
discretisation and gives a :class:`DiscreteObjective`, which every consumer
uses:

- the reduced problem (:mod:`popocp.optimize.reduced`): the value, the seed
  ``p_K = ∂J/∂ρ_K`` of the discrete adjoint (eq. (6) with ``p = −π``) and the
  sources ``c_k ∇φ(ρ_k)`` of the running terms, the state curvature of the
  terminal and running terms for the exact Hessian, and the control cost's
  gradient and (diagonal) Hessian;
- the full-space transcription (:mod:`popocp.optimize.direct.multiple_shooting`):
  the same value as a CasADi expression;
- the checker (:mod:`popocp.analysis.pmp`): the control cost's share of the
  regularised switching function ``Ĩ = Ī + ∂/∂u (ε u²)`` (or ``Ī + ε`` for L1)
  of eqs. (16)-(17), and the running integrand's share of the Hamiltonian;
- the Monte Carlo (:mod:`popocp.analysis.agents`): the value of a terminal
  weight for individual robots, whose mean estimates it (the other terms are
  not estimated from the robots yet).

Maximisation is the convention throughout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from popocp.model import Field

if TYPE_CHECKING:
    from popocp.discretize.mol import Discretization


@dataclass(frozen=True)
class TerminalWeight:
    """``+ Σ_i ∫_X w_i(x) ρ_i(x, T) dx`` (eq. (3)): a linear terminal term.

    Attributes
    ----------
    weights
        ``w_i`` of every state, as functions of the coordinates (eq. (9) for the paper).
    """

    weights: tuple[Field, ...]

    def on(self, discretization: Discretization) -> DiscreteTerminalWeight:
        """The term on a grid: ``ω`` with ``J = ωᵀ ρ_K`` (third-order functional, :meth:`Grid.functional_weights`)."""
        grid, boundaries = discretization.grid, discretization.model.boundaries
        return DiscreteTerminalWeight(
            self, np.concatenate([grid.functional_weights(w, boundaries) for w in self.weights])
        )

    def of_robots(self, states: np.ndarray, coordinates: Sequence[np.ndarray], alive: np.ndarray) -> np.ndarray:
        """``w_{q}(p)`` of every robot (0 for a lost one): their mean estimates the term."""
        values = np.zeros(states.size)
        for i, weight in enumerate(self.weights):
            mine = alive & (states == i)
            values[mine] = weight(*(c[mine] for c in coordinates))
        return values


@dataclass(frozen=True)
class DiscreteTerminalWeight:
    """:class:`TerminalWeight` on a grid: ``ωᵀ ρ_K``."""

    term: TerminalWeight
    omega: np.ndarray

    #: J is linear in ρ: the gradient is constant and there is no curvature.
    linear = True

    def value(self, rho: np.ndarray) -> float:
        """``ωᵀ ρ``."""
        return float(self.omega @ rho)

    def gradient(self, rho: np.ndarray | None) -> np.ndarray:
        """``∂/∂ρ``: the constant ``ω`` (``rho`` is not needed)."""
        return self.omega

    def curvature(self, rho: np.ndarray, directions: np.ndarray) -> np.ndarray | None:
        """``∂²/∂ρ² @ directions``; None: the term is linear in ρ and adds no curvature."""
        return None

    def casadi(self, rho: Any) -> Any:
        """The value for a CasADi symbol ``rho``."""
        import casadi as ca

        return ca.dot(ca.DM(self.omega), rho)


@dataclass(frozen=True)
class TerminalTarget:
    """``− (scale/2) ∫_X (Σ_{i∈S} ρ_i(x, T) − ρ*(x))² dx``: tracking a target density at T.

    On a grid (:meth:`on`) it is ``− (scale/2) Σ_j |cell_j| (Σ_{i∈S} ρ_{i,j} − ρ̄*_j)²`` with
    ``ρ̄*`` the cell averages of ρ*: a quadratic in ρ, whose Hessian is constant.

    Attributes
    ----------
    density
        ρ*, as a function of the coordinates.
    states
        The indices S of the states whose densities are summed.
    scale
        The factor ``scale > 0`` of the term.
    """

    density: Field
    states: tuple[int, ...]
    scale: float

    def on(self: TerminalTarget | RunningTarget, discretization: Discretization) -> DiscreteTarget:
        """The term on a grid (cell averages of ρ*, the cells' measure)."""
        grid = discretization.grid
        return DiscreteTarget(self, grid.cell_averages(self.density), grid.cell_volume, discretization.model.n_states)


@dataclass(frozen=True)
class DiscreteTarget:
    """:class:`TerminalTarget` (or :class:`RunningTarget`) on a grid.

    With ``M`` the sum of the blocks ``i ∈ S`` of ``ρ`` (``(M ρ)_j = Σ_{i∈S} ρ_{i,j}``) and
    ``r = M ρ − ρ̄*``, the value is ``φ(ρ) = −(scale/2) |cell| rᵀ r``, the gradient
    ``−scale |cell| Mᵀ r`` and the Hessian ``−scale |cell| Mᵀ M``.
    """

    term: TerminalTarget | RunningTarget
    target: np.ndarray
    volume: float
    n_states: int

    #: J is quadratic in ρ: the gradient depends on ρ, the Hessian is constant.
    linear = False

    def total(self, rho: np.ndarray) -> np.ndarray:
        """``M ρ``: the summed density of the states S per cell (``rho`` may have trailing columns)."""
        blocks = rho.reshape(self.n_states, self.target.size, *rho.shape[1:])
        summed: np.ndarray = blocks[list(self.term.states)].sum(axis=0)
        return summed

    def _spread(self, cells: np.ndarray) -> np.ndarray:
        """``Mᵀ c``: the cell values copied onto the blocks S, zero elsewhere."""
        out = np.zeros((self.n_states, *cells.shape))
        out[list(self.term.states)] = cells
        return out.reshape(self.n_states * self.target.size, *cells.shape[1:])

    def value(self, rho: np.ndarray) -> float:
        """``−(scale/2) |cell| Σ_j (M ρ − ρ̄*)_j²``."""
        residual = self.total(rho) - self.target
        return float(-0.5 * self.term.scale * self.volume * (residual @ residual))

    def gradient(self, rho: np.ndarray) -> np.ndarray:
        """``−scale |cell| Mᵀ (M ρ − ρ̄*)``."""
        return self._spread(-self.term.scale * self.volume * (self.total(rho) - self.target))

    def curvature(self, rho: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """``−scale |cell| Mᵀ M @ directions`` (the constant Hessian; ``rho`` is not needed)."""
        return self._spread(-self.term.scale * self.volume * self.total(directions))

    def casadi(self, rho: Any) -> Any:
        """The value for a CasADi symbol ``rho``."""
        import casadi as ca

        cells = self.target.size
        total = sum(rho[i * cells : (i + 1) * cells] for i in self.term.states)
        return -0.5 * self.term.scale * self.volume * ca.sumsqr(total - ca.DM(self.target))


@dataclass(frozen=True)
class RunningWeight:
    """``+ (1/T) ∫_0^T Σ_i ∫_X q_i(x) ρ_i(x, t) dx dt``: the mean over time of a linear term.

    Attributes
    ----------
    weights
        ``q_i`` of every state, as functions of the coordinates.
    """

    weights: tuple[Field, ...]

    def on(self, discretization: Discretization) -> DiscreteTerminalWeight:
        """The integrand on a grid, as :meth:`TerminalWeight.on` (time rule: :meth:`DiscreteObjective.time_weights`)."""
        return TerminalWeight(self.weights).on(discretization)


@dataclass(frozen=True)
class RunningTarget:
    """``− scale/(2T) ∫_0^T ∫_X (Σ_{i∈S} ρ_i − ρ*)² dx dt``: tracking a target density on average over time.

    Attributes
    ----------
    density, states, scale
        As for :class:`TerminalTarget`.
    """

    density: Field
    states: tuple[int, ...]
    scale: float

    def on(self, discretization: Discretization) -> DiscreteTarget:
        """The integrand on a grid, as :meth:`TerminalTarget.on`."""
        return TerminalTarget.on(self, discretization)  # the same fields


@dataclass(frozen=True)
class ControlCostL2:
    """``− ε ∫_0^T Σ_c u_c² dt`` (eq. (15)), for piecewise-constant controls ``ε ΔT Σ_{k,c} u_{k,c}²``.

    Attributes
    ----------
    epsilon
        ε ≥ 0; eq. (19) bounds it for a given number of exact decimals of J.
    """

    epsilon: float

    def value(self, controls: np.ndarray, interval: float) -> float:
        """``ε ΔT Σ u²`` (subtracted from J)."""
        return float(self.epsilon * interval * np.sum(np.square(controls)))

    def gradient(self, controls: np.ndarray, interval: float) -> np.ndarray:
        """``∂/∂u_{k,c}`` of the value: ``2 ε ΔT u``."""
        gradient: np.ndarray = 2 * self.epsilon * interval * controls
        return gradient

    def hessian_diagonal(self, interval: float) -> float:
        """The Hessian is ``2 ε ΔT I``; its diagonal value."""
        return 2 * self.epsilon * interval

    def rate(self, controls: np.ndarray) -> np.ndarray:
        """``∂/∂u (ε u²) = 2 ε u``: the cost's share of the regularised switching function of eq. (16)."""
        rate: np.ndarray = 2 * self.epsilon * controls
        return rate

    def casadi(self, controls: Any, interval: float) -> Any:
        """The value for a CasADi symbol ``controls``."""
        import casadi as ca

        return self.epsilon * interval * ca.sumsqr(controls)


@dataclass(frozen=True)
class ControlCostL1:
    """``− ε ∫_0^T Σ_c |u_c| dt``, for piecewise-constant controls ``u ≥ 0``: ``ε ΔT Σ_{k,c} u_{k,c}``.

    The cost is linear on the box: its share of the regularised switching function
    (eq. (16)) is the constant ε, so a control sits on its lower bound while ``|Ī| < ε``
    (the dead zone) and is bang-bang elsewhere (eq. (17)).

    Attributes
    ----------
    epsilon
        ε ≥ 0.
    """

    epsilon: float

    def value(self, controls: np.ndarray, interval: float) -> float:
        """``ε ΔT Σ u`` (subtracted from J; the controls are ≥ 0, so ``|u| = u``)."""
        return float(self.epsilon * interval * np.sum(controls))

    def gradient(self, controls: np.ndarray, interval: float) -> np.ndarray:
        """``∂/∂u_{k,c}`` of the value: the constant ``ε ΔT``."""
        return np.full(np.shape(controls), self.epsilon * interval)

    def hessian_diagonal(self, interval: float) -> float:
        """The Hessian is 0."""
        return 0.0

    def rate(self, controls: np.ndarray) -> np.ndarray:
        """``∂/∂u (ε u) = ε``: the cost's share of the regularised switching function of eq. (16)."""
        return np.full(np.shape(controls), self.epsilon)

    def casadi(self, controls: Any, interval: float) -> Any:
        """The value for a CasADi symbol ``controls``."""
        import casadi as ca

        return self.epsilon * interval * ca.sum1(ca.sum2(controls))


#: A terminal term on a grid.
DiscreteTerm = DiscreteTerminalWeight | DiscreteTarget


@dataclass(frozen=True)
class Objective:
    """``J^ε`` = Σ terminal terms + Σ running terms − control cost (eq. (15)); grid-free, built from a spec.

    Attributes
    ----------
    terminal
        The terminal terms, summed.
    control_cost
        The control cost, subtracted.
    running
        The running terms, summed (none for the paper).
    """

    terminal: tuple[TerminalWeight | TerminalTarget, ...]
    control_cost: ControlCostL2 | ControlCostL1
    running: tuple[RunningWeight | RunningTarget, ...] = ()

    @property
    def epsilon(self) -> float:
        """ε of the control cost."""
        return self.control_cost.epsilon

    def on(self, discretization: Discretization, interval: float) -> DiscreteObjective:
        """The objective on a grid, for control intervals of length ``interval``."""
        return DiscreteObjective(
            tuple(t.on(discretization) for t in self.terminal),
            self.control_cost,
            interval,
            tuple(t.on(discretization) for t in self.running),
        )

    @property
    def beyond_terminal_weights(self) -> bool:
        """Whether any term is not a terminal weight (the robots then estimate each term on its own)."""
        return bool(self.running) or not all(isinstance(t, TerminalWeight) for t in self.terminal)

    def of_robots(self, states: np.ndarray, coordinates: Sequence[np.ndarray], alive: np.ndarray) -> np.ndarray:
        """The terminal weights' value for every robot (their mean estimates them; the other terms are estimated
        by :func:`popocp.analysis.agents.simulate` from the robots' histograms and paths)."""
        terms = (t.of_robots(states, coordinates, alive) for t in self.terminal if isinstance(t, TerminalWeight))
        return cast("np.ndarray", sum(terms))


@dataclass(frozen=True)
class DiscreteObjective:
    """:class:`Objective` on a grid: what the reduced problem, the transcriptions and the checker evaluate.

    The running terms ``(1/T) ∫_0^T φ(ρ(t)) dt`` are discretised in time by the trapezoid rule
    on the interval boundaries ``t_k = k ΔT``: ``Σ_k c_k φ(ρ_k)`` with
    ``c = (ΔT/2, ΔT, …, ΔT, ΔT/2) / T`` (:meth:`time_weights`), second order in ΔT.
    """

    terminal: tuple[DiscreteTerm, ...]
    control_cost: ControlCostL2 | ControlCostL1
    interval: float
    running: tuple[DiscreteTerm, ...] = ()

    def terminal_value(self, rho: np.ndarray) -> float:
        """J of eq. (3) at the final state ``ρ_K``."""
        return sum(t.value(rho) for t in self.terminal)

    @property
    def terminal_is_linear(self) -> bool:
        """Every terminal term is linear in ρ: its gradient does not depend on ``ρ_K``."""
        return all(t.linear for t in self.terminal)

    def terminal_gradient(self, rho: np.ndarray | None) -> np.ndarray:
        """``∂J/∂ρ_K``: the seed ``p_K`` of the discrete adjoint (``rho`` may be None if the terms are linear)."""
        rho = cast("np.ndarray", rho)  # None only if every term is linear: then no term reads it
        return cast("np.ndarray", sum(t.gradient(rho) for t in self.terminal))

    def terminal_curvature(self, rho: np.ndarray, directions: np.ndarray) -> np.ndarray | None:
        """``∂²J/∂ρ_K² @ directions`` summed over the terms; None where every term is linear."""
        parts = [c for t in self.terminal if (c := t.curvature(rho, directions)) is not None]
        return cast("np.ndarray", sum(parts)) if parts else None

    @staticmethod
    def time_weights(intervals: int) -> np.ndarray:
        """``c_k`` of the trapezoid rule on the K + 1 boundaries, divided by ``T = K ΔT``: ``(½, 1, …, 1, ½) / K``."""
        weights = np.full(intervals + 1, 1.0 / intervals)
        weights[[0, -1]] *= 0.5
        return weights

    def running_value(self, states: np.ndarray, linear: bool | None = None) -> float:
        """``Σ_k c_k Σ_terms φ(ρ_k)`` for the states ``(K + 1, N*M)`` at the boundaries.

        ``linear``: only the linear terms (weights, True) or only the others (targets, False); None: all.
        """
        terms = [t for t in self.running if linear is None or t.linear == linear]
        weights = self.time_weights(states.shape[0] - 1)
        return float(sum(c * sum(t.value(rho) for t in terms) for c, rho in zip(weights, states)))

    def running_integrand(self, states: np.ndarray, horizon: float) -> np.ndarray:
        """``(1/T) Σ_terms φ(ρ)`` at every row of ``states``: the running terms' share of the Hamiltonian."""
        integrand: np.ndarray = np.array([sum(t.value(rho) for t in self.running) for rho in states]) / horizon
        return integrand

    @staticmethod
    def time_weight(k: int, intervals: int) -> float:
        """``c_k`` of :meth:`time_weights` alone."""
        return (0.5 if k in (0, intervals) else 1.0) / intervals

    def running_gradient(self, k: int, intervals: int, rho: np.ndarray) -> np.ndarray:
        """``c_k Σ_terms ∇φ(ρ_k)``: the source of the discrete adjoint at boundary k."""
        gradient: np.ndarray = self.time_weight(k, intervals) * cast(
            "np.ndarray", sum(t.gradient(rho) for t in self.running)
        )
        return gradient

    @property
    def running_is_linear(self) -> bool:
        """Every running term is linear in ρ (or there is none): the running terms add no curvature."""
        return all(t.linear for t in self.running)

    def running_curvature(self, k: int, intervals: int, rho: np.ndarray, directions: np.ndarray) -> np.ndarray | None:
        """``c_k Σ_terms ∇²φ(ρ_k) @ directions``; None where every running term is linear."""
        parts = [c for t in self.running if (c := t.curvature(rho, directions)) is not None]
        return self.time_weight(k, intervals) * cast("np.ndarray", sum(parts)) if parts else None

    def penalty(self, controls: np.ndarray) -> float:
        """The control cost ``ε ∫ Σ u² dt`` of eq. (15)."""
        return self.control_cost.value(controls, self.interval)

    def value(self, rho_final: np.ndarray, controls: np.ndarray) -> float:
        """``J^ε`` without running terms (they need all ``ρ_k``: :meth:`running_value`): terminal minus control cost."""
        return self.terminal_value(rho_final) - self.penalty(controls)

    def control_gradient(self, controls: np.ndarray) -> np.ndarray:
        """``∂(control cost)/∂u``, subtracted from the gradient of J."""
        return self.control_cost.gradient(controls, self.interval)

    def control_hessian_diagonal(self) -> float:
        """The control cost's Hessian ``c I``: ``c``, subtracted from the diagonal of J's Hessian."""
        return self.control_cost.hessian_diagonal(self.interval)

    def casadi(self, rho_final: Any, controls: Any, states: Any = None) -> Any:
        """``J^ε`` for CasADi symbols; ``states`` ``(N*M, K + 1)`` at the boundaries is needed for running terms."""
        value = sum(t.casadi(rho_final) for t in self.terminal)
        if self.running:
            weights = self.time_weights(states.shape[1] - 1)
            value = value + sum(c * sum(t.casadi(states[:, k]) for t in self.running) for k, c in enumerate(weights))
        return value - self.control_cost.casadi(controls, self.interval)
