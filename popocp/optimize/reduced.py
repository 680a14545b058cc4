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

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from popocp.discretize.mol import Discretization
from popocp.discretize.operators import HORNER, Generator, GeneratorFamily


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

    Notes
    -----
    The states and costates of the most recent control are kept, so that the
    objective, gradient and Hessian of one Ipopt iterate share one forward
    and one adjoint sweep.
    """

    discretization: Discretization
    intervals: int
    horizon: float
    epsilon: float
    steps: int
    _last: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    def operator(self, u: np.ndarray, transpose: bool = False) -> sp.csr_matrix:
        """``A(u) = A_0 + Σ_c u_c B_c`` (or its transpose) for one control value ``u`` (C,)."""
        return self._operators.matrix(u, transpose)

    def _sweeps(self, controls: np.ndarray, adjoint: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """States (and costates) at the interval boundaries for ``controls``, reusing the last ones."""
        key = controls.tobytes()
        if self._last.get("key") != key:
            self._last.clear()
            self._last.update(key=key, states=self.forward(controls))
        if adjoint and "costates" not in self._last:
            self._last["costates"] = self.adjoint(controls)
        return self._last["states"], self._last.get("costates")

    @property
    def interval(self) -> float:
        """Length ΔT of a control interval."""
        return self.horizon / self.intervals

    @property
    def h(self) -> float:
        """RK4 step size."""
        return self.interval / self.steps

    @cached_property
    def _operators(self) -> GeneratorFamily:
        return GeneratorFamily.build(self.discretization, self.h)

    # ------------------------------------------------------------------ sweeps
    def forward(self, controls: np.ndarray, substeps: bool = False) -> np.ndarray:
        """States at the interval boundaries ``(K + 1, N*M)``, or at every RK4 step ``(K*n + 1, N*M)``."""
        controls = self._check(controls)
        rho = self.discretization.initial_state
        out = np.empty((self.intervals * (self.steps if substeps else 1) + 1, rho.size))
        out[0] = rho
        row = 1
        for u in controls:
            a = self._operators.at(u)
            for _ in range(self.steps):
                rho = a.rk4(rho)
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
            at = self._operators.at(controls[k], transpose=True)
            for _ in range(self.steps):
                p = at.rk4(p)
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
        return self.terminal_value(self._sweeps(controls, adjoint=False)[0]) - self.penalty(controls)

    def switching_integrals(self, controls: np.ndarray, states: np.ndarray, costates: np.ndarray) -> np.ndarray:
        """``p_{k+1}ᵀ ∂_c P(u_k) ρ_k`` for all k, c: the gradient of J without the ε term.

        Returns
        -------
        numpy.ndarray
            ``(K, C)``; equal to ``−ΔT × I_c`` on interval k in the notation of eq. (14).
        """
        operators = self._operators
        n_states = self.discretization.model.n_states
        out = np.empty((self.intervals, operators.n_controls))
        for k, u in enumerate(controls):
            a, a_t = operators.at(u), operators.at(u, transpose=True)
            inner = np.zeros((n_states, n_states))
            for x, q in zip(_chain(a, states[k], self.steps), _chain(a_t, costates[k + 1], self.steps)[::-1]):
                inner += _derivative_pairing(a, a_t, x, q, self.h, n_states)
            out[k] = np.tensordot(operators.per_control, inner, axes=([1, 2], [0, 1]))  # B_c = G_c ⊗ I
        return out

    def value_and_gradient(self, controls: np.ndarray) -> tuple[float, float, np.ndarray]:
        """``(J, J^ε, ∂J^ε/∂u)`` with the gradient ``(K, C)`` by the discrete adjoint."""
        controls = self._check(controls)
        states, costates = self._sweeps(controls, adjoint=True)
        gradient = self.switching_integrals(controls, states, costates) - 2 * self.epsilon * self.interval * controls
        J = self.terminal_value(states)
        return J, J - self.penalty(controls), gradient

    def gradient(self, controls: np.ndarray) -> np.ndarray:
        """``∂J^ε/∂u``, shape ``(K, C)``, by the discrete adjoint."""
        return self.value_and_gradient(controls)[2]

    def hessian(self, controls: np.ndarray) -> np.ndarray:
        """Exact ``∂²J^ε/∂u²``, shape ``(K*C, K*C)`` with index ``k*C + c``."""
        controls = self._check(controls)
        operators = self._operators
        n_controls = operators.n_controls
        size = self.intervals * n_controls
        states, costates = self._sweeps(controls, adjoint=True)
        hessian = np.zeros((size, size))
        sensitivities = np.zeros((states.shape[1], size))  # column (k, c): ∂ρ_l/∂u_{k,c}
        rows, cols = np.triu_indices(n_controls)
        for l, u in enumerate(controls):
            a = operators.at(u)
            done = l * n_controls
            block = slice(done, done + n_controls)
            _, firsts, seconds = _rk4_derivatives(a, states[l], self.steps, second=True)
            diagonal = np.zeros((n_controls, n_controls))
            diagonal[rows, cols] = costates[l + 1] @ seconds
            diagonal[cols, rows] = diagonal[rows, cols]
            hessian[block, block] = diagonal
            if done:
                _, q, _ = _rk4_derivatives(operators.at(u, transpose=True), costates[l + 1], self.steps)
                cross = sensitivities[:, :done].T @ q  # (done, C)
                hessian[:done, block] = cross
                hessian[block, :done] = cross.T
                previous = np.ascontiguousarray(sensitivities[:, :done])
                for _ in range(self.steps):
                    previous = a.rk4(previous)
                sensitivities[:, :done] = previous
            sensitivities[:, block] = firsts
        hessian[np.diag_indices(size)] -= 2 * self.epsilon * self.interval
        return hessian

    def _check(self, controls: np.ndarray) -> np.ndarray:
        controls = np.asarray(controls, dtype=float)
        expected = (self.intervals, self.discretization.model.n_controls)
        if controls.shape != expected:
            raise ValueError(f"controls have shape {controls.shape}, expected {expected}")
        return controls


def _chain(a: Generator, x: np.ndarray, steps: int) -> list[np.ndarray]:
    """``[x, T x, …, T^{steps−1} x]`` with ``T = T(h a)``: the values at the start of every RK4 step."""
    out = [x]
    for _ in range(steps - 1):
        out.append(a.rk4(out[-1]))
    return out


def _derivative_pairing(a: Generator, a_t: Generator, x: np.ndarray, q: np.ndarray, h: float, n_states: int) -> np.ndarray:
    """``S`` (N, N) with ``qᵀ ∂T x = Σ_ab G[a, b] S[a, b]`` for every direction ``B = G ⊗ I`` of ``A``.

    ``T(hA) = Σ_{m≤4} (hA)^m / m!``, so ``∂T = Σ_m h^m/m! Σ_{i+j=m−1} A^j B A^i`` and
    ``qᵀ ∂T x = Σ_{i+j≤3} h^{i+j+1}/(i+j+1)! ((Aᵀ)^j q)ᵀ B (A^i x)``. With ``B = G ⊗ I``
    (a control acts on the states cell by cell), ``vᵀ B w = Σ_ab G[a, b] (V Wᵀ)[a, b]``
    for the state-by-cell matrices V, W: one small Gram matrix serves every control.
    """
    powers, adjoint_powers = [x], [q]
    for _ in range(3):
        powers.append(a @ powers[-1])
        adjoint_powers.append(a_t @ adjoint_powers[-1])
    coefficient = [h ** (m + 1) / math.factorial(m + 1) for m in range(4)]
    out = np.zeros((n_states, n_states))
    for i, power in enumerate(powers):
        weight = sum(coefficient[i + j] * adjoint_powers[j] for j in range(4 - i))
        out += weight.reshape(n_states, -1) @ power.reshape(n_states, -1).T
    return out


def _rk4_derivatives(
    a: Generator, x: np.ndarray, steps: int, second: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``P x`` and its first (and second) derivatives in the controls, ``P = T(h A(u))^n``.

    The derivatives of ``A`` (or of ``Aᵀ`` when ``a`` is a transpose) in the
    controls are ``a.along``. Returns ``(P x, D, S)`` with ``D[:, c] = ∂_c P x``
    and ``S[:, j] = ∂_c ∂_d P x`` for the pairs ``c ≤ d`` in ``numpy.triu_indices``
    order (None unless ``second``). The Horner form of :meth:`Generator.rk4` is
    differentiated step by step.
    """
    n = x.size
    controls = a.directions.shape[0]
    rows, cols = np.triu_indices(controls)
    first = np.zeros((n, controls))
    both = np.zeros((n, rows.size)) if second else None
    for _ in range(steps):
        z, dz, ddz = x, first, both
        for j in HORNER:
            c = a.h / j
            b_z = a.along(z)  # (n, C): B_c z
            if second:
                b_dz = a.along(dz)  # [c, :, d] = B_c dz_d
                ddz = both + c * (a @ ddz + (b_dz[rows, :, cols] + b_dz[cols, :, rows]).T)
            dz = first + c * (a @ dz + b_z)
            z = x + c * (a @ z)
        x, first, both = z, dz, ddz
    return x, first, both
