"""The reduced (control-only) form of the discretised problem and its exact derivatives.

With piecewise-constant controls ``u_k`` on K intervals and ``n`` classical
RK4 steps per interval, the discretised dynamics of eq. (1) are

    ρ_{k+1} = P(u_k) ρ_k,        P(u) = T(h A(u))^n,   T(Z) = I + Z + Z²/2 + Z³/6 + Z⁴/24,

with ``A(u) = A_0 + Σ_c u_c B_c`` (:mod:`popocp.discretize.mol`). The cost to
maximise is the discretised eq. (15),

    J^ε(u) = ωᵀ ρ_K − ε ΔT Σ_k Σ_c u_{k,c}².

The *discrete adjoint* (eq. (6) discretised consistently with the stepper)
runs backwards from ``p_K = ω`` (eq. (6) writes π(T) = −w; here ``p = −π``):

    p_k = P(u_k)ᵀ p_{k+1},

and the gradient is ``∂J^ε/∂u_{k,c} = p_{k+1}ᵀ ∂_c P(u_k) ρ_k − 2 ε ΔT u_{k,c}``.
Its first term is the discrete switching function of eq. (14) integrated over
the interval, with the sign convention ``I_c = −(1/ΔT) p_{k+1}ᵀ ∂_c P ρ_k``.

The exact Hessian follows from forward sensitivities ``S_l = ∂ρ_l/∂u``:
for ``k < l``, ``∂²J/∂u_{l,d}∂u_{k,c} = (∂_d P(u_l)ᵀ p_{l+1})ᵀ S_l e_{k,c}``, and the
diagonal blocks are ``p_{l+1}ᵀ ∂_c∂_d P(u_l) ρ_l``. Every derivative is exact to
round-off for the discretised problem; none is a finite difference.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from itertools import combinations_with_replacement

import numpy as np
import scipy.sparse as sp

from popocp.discretize.mol import Discretization


@dataclass(frozen=True)
class ReducedProblem:
    """``J^ε(u)`` of the discretised problem with its gradient and Hessian.

    Parameters
    ----------
    discretization
        Model on a grid.
    intervals
        Number K of control intervals.
    horizon
        Final time T.
    epsilon
        Regularisation weight ε of eq. (15).
    steps
        RK4 steps per control interval.
    """

    discretization: Discretization
    intervals: int
    horizon: float
    epsilon: float
    steps: int

    @property
    def interval(self) -> float:
        """Length ΔT of a control interval."""
        return self.horizon / self.intervals

    @property
    def h(self) -> float:
        """RK4 step size."""
        return self.interval / self.steps

    @cached_property
    def _control_operators(self) -> tuple[sp.csr_matrix, ...]:
        return self.discretization.operators[1]

    @cached_property
    def _control_operators_t(self) -> tuple[sp.csr_matrix, ...]:
        return tuple(b.T.tocsr() for b in self._control_operators)

    # ------------------------------------------------------------------ sweeps
    def forward(self, controls: np.ndarray, substeps: bool = False) -> np.ndarray:
        """States at the interval boundaries ``(K + 1, N*M)``, or at every RK4 step ``(K*n + 1, N*M)``."""
        controls = self._check(controls)
        rho = self.discretization.initial_state
        out = np.empty((self.intervals * (self.steps if substeps else 1) + 1, rho.size))
        out[0] = rho
        row = 1
        for u in controls:
            a = self.discretization.operator(u)
            for _ in range(self.steps):
                rho = _rk4(a, rho, self.h)
                if substeps:
                    out[row] = rho
                    row += 1
            if not substeps:
                out[row] = rho
                row += 1
        return out

    def adjoint(self, controls: np.ndarray, substeps: bool = False) -> np.ndarray:
        """Discrete adjoint ``p`` (``p = −π``) at the interval boundaries, or at every RK4 step."""
        controls = self._check(controls)
        p = self.discretization.terminal_weights
        out = np.empty((self.intervals * (self.steps if substeps else 1) + 1, p.size))
        out[-1] = p
        row = out.shape[0] - 2
        for k in range(self.intervals - 1, -1, -1):
            at = self.discretization.operator(controls[k]).T.tocsr()
            for _ in range(self.steps):
                p = _rk4(at, p, self.h)
                if substeps:
                    out[row] = p
                    row -= 1
            if not substeps:
                out[row] = p
                row -= 1
        return out

    def terminal_value(self, states: np.ndarray) -> float:
        """J of eq. (3): ``ωᵀ ρ_K``."""
        return float(self.discretization.terminal_weights @ states[-1])

    def penalty(self, controls: np.ndarray) -> float:
        """``ε ∫ Σ u² dt`` of eq. (15)."""
        return float(self.epsilon * self.interval * np.sum(np.square(controls)))

    def objective(self, controls: np.ndarray) -> float:
        """``J^ε(u)`` of eq. (15) (to be maximised)."""
        controls = self._check(controls)
        return self.terminal_value(self.forward(controls)) - self.penalty(controls)

    def switching_integrals(self, controls: np.ndarray, states: np.ndarray, costates: np.ndarray) -> np.ndarray:
        """``p_{k+1}ᵀ ∂_c P(u_k) ρ_k`` for all k, c: the gradient of J without the ε term.

        Returns
        -------
        numpy.ndarray
            ``(K, C)``; equal to ``−ΔT × I_c`` on interval k in the notation of eq. (14).
        """
        out = np.empty((self.intervals, self.discretization.model.n_controls))
        for k, u in enumerate(controls):
            a = self.discretization.operator(u)
            for c, b in enumerate(self._control_operators):
                _, tangent = _rk4_tangent_steps(a, b, states[k], np.zeros_like(states[k]), self.h, self.steps)
                out[k, c] = costates[k + 1] @ tangent
        return out

    def value_and_gradient(self, controls: np.ndarray) -> tuple[float, float, np.ndarray]:
        """``(J, J^ε, ∂J^ε/∂u)`` with the gradient ``(K, C)`` by the discrete adjoint."""
        controls = self._check(controls)
        states = self.forward(controls)
        costates = self.adjoint(controls)
        gradient = self.switching_integrals(controls, states, costates) - 2 * self.epsilon * self.interval * controls
        J = self.terminal_value(states)
        return J, J - self.penalty(controls), gradient

    def gradient(self, controls: np.ndarray) -> np.ndarray:
        """``∂J^ε/∂u``, shape ``(K, C)``, by the discrete adjoint."""
        return self.value_and_gradient(controls)[2]

    def hessian(self, controls: np.ndarray) -> np.ndarray:
        """Exact ``∂²J^ε/∂u²``, shape ``(K*C, K*C)`` with index ``k*C + c``."""
        controls = self._check(controls)
        n_controls = self.discretization.model.n_controls
        size = self.intervals * n_controls
        states = self.forward(controls)
        costates = self.adjoint(controls)
        hessian = np.zeros((size, size))
        sensitivities = np.zeros((size, states.shape[1]))  # row (k, c): ∂ρ_l/∂u_{k,c}
        pairs = list(combinations_with_replacement(range(n_controls), 2))
        for l, u in enumerate(controls):
            a = self.discretization.operator(u)
            at = a.T.tocsr()
            done = l * n_controls
            block = slice(done, done + n_controls)
            firsts, seconds = _rk4_second_steps(a, self._control_operators, pairs, states[l], self.h, self.steps)
            for (c, d), second in zip(pairs, seconds):
                hessian[done + c, done + d] = hessian[done + d, done + c] = costates[l + 1] @ second
            if done:
                for d, bt in enumerate(self._control_operators_t):
                    _, q = _rk4_tangent_steps(at, bt, costates[l + 1], np.zeros_like(costates[l + 1]), self.h, self.steps)
                    row = sensitivities[:done] @ q
                    hessian[done + d, :done] = row
                    hessian[:done, done + d] = row
                previous = sensitivities[:done].T
                for _ in range(self.steps):
                    previous = _rk4(a, previous, self.h)
                sensitivities[:done] = previous.T
            sensitivities[block] = np.asarray(firsts)
        hessian[np.diag_indices(size)] -= 2 * self.epsilon * self.interval
        return hessian

    def _check(self, controls: np.ndarray) -> np.ndarray:
        controls = np.asarray(controls, dtype=float)
        expected = (self.intervals, self.discretization.model.n_controls)
        if controls.shape != expected:
            raise ValueError(f"controls have shape {controls.shape}, expected {expected}")
        return controls


def _rk4(a: sp.spmatrix, x: np.ndarray, h: float) -> np.ndarray:
    """One classical RK4 step of ``x' = a x``."""
    k1 = a @ x
    k2 = a @ (x + 0.5 * h * k1)
    k3 = a @ (x + 0.5 * h * k2)
    k4 = a @ (x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


_STAGE_WEIGHTS = (1.0, 2.0, 2.0, 1.0)
_STAGE_SHIFTS = (0.0, 0.5, 0.5, 1.0)


def _rk4_tangent_steps(
    a: sp.spmatrix, b: sp.spmatrix, x: np.ndarray, dx: np.ndarray, h: float, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` RK4 steps of ``x' = (a + s b) x`` and their derivative in ``s`` at ``s = 0``.

    Returns ``(x_next, dx_next)`` with ``dx_next = T^n dx + (∂/∂s T(h(a + s b))^n) x``.
    """
    for _ in range(steps):
        k = dk = None
        x_next, dx_next = x.copy(), dx.copy()
        for weight, shift in zip(_STAGE_WEIGHTS, _STAGE_SHIFTS):
            y = x if k is None else x + shift * h * k
            dy = dx if dk is None else dx + shift * h * dk
            k, dk = a @ y, a @ dy + b @ y
            x_next += (h / 6.0) * weight * k
            dx_next += (h / 6.0) * weight * dk
        x, dx = x_next, dx_next
    return x, dx


def _rk4_second_steps(
    a: sp.spmatrix,
    bs: tuple[sp.spmatrix, ...],
    pairs: list[tuple[int, int]],
    x: np.ndarray,
    h: float,
    steps: int,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """First and mixed second derivatives of ``T(h A(u))^n x`` in the controls.

    Returns ``([∂_c P x for c], [∂_c ∂_d P x for (c, d) in pairs])``; ``x`` does
    not depend on ``u``.
    """
    firsts = [np.zeros_like(x) for _ in bs]
    seconds = [np.zeros_like(x) for _ in pairs]
    for _ in range(steps):
        k = None
        dk: list[np.ndarray] = []
        ddk: list[np.ndarray] = []
        x_next = x.copy()
        f_next = [f.copy() for f in firsts]
        s_next = [s.copy() for s in seconds]
        for weight, shift in zip(_STAGE_WEIGHTS, _STAGE_SHIFTS):
            if k is None:
                y, dy, ddy = x, firsts, seconds
            else:
                y = x + shift * h * k
                dy = [f + shift * h * g for f, g in zip(firsts, dk)]
                ddy = [s + shift * h * g for s, g in zip(seconds, ddk)]
            k = a @ y
            dk = [a @ dy_c + b @ y for dy_c, b in zip(dy, bs)]
            ddk = [a @ ddy_cd + bs[c] @ dy[d] + bs[d] @ dy[c] for ddy_cd, (c, d) in zip(ddy, pairs)]
            scale = (h / 6.0) * weight
            x_next += scale * k
            for f, g in zip(f_next, dk):
                f += scale * g
            for s, g in zip(s_next, ddk):
                s += scale * g
        x, firsts, seconds = x_next, f_next, s_next
    return firsts, seconds
