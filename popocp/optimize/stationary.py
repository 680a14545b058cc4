"""The stationary (infinite-horizon) design: constant controls judged on the stationary density.

For a constant control ``u`` (C,) the discretised dynamics are ``dρ/dt = M(u) ρ`` with the generator

    M(u) = T + Σ_g F_g(u) ⊗ diag(d_g) + L

(transport, switching with the rate profiles of the zones, diffusion; :mod:`popocp.discretize.mol`),
affine in u: ``∂M/∂u_c = B_c = Σ_g G_{c,g} ⊗ diag(d_g)``, constant. With reflecting or periodic
boundaries no mass leaves, ``wᵀ M = 0`` for the cell volumes ``w``, and where the chain is irreducible
(one closed class of states and cells) ``M`` has a one-dimensional null space: the stationary density
``ρ*(u)``, normalised to mass 1, is the solution of the bordered system

    K [ρ; μ] = [0; 1],    K = [[M, w], [wᵀ, 0]]                                  (S)

(``μ = 0``, since ``wᵀ M = 0``). The objective is ``J^ε(u) = Φ(ρ*(u)) − ε Σ_c u_c²``, with ``Φ`` the
terminal and the running terms of the spec, both evaluated on ``ρ*`` (a running term's time average
``(1/T) ∫ φ(ρ(t)) dt`` tends to ``φ(ρ*)`` as T → ∞, whatever the start), and the control cost of one
interval of unit length (a cost per unit time of holding the rates; ``l1``: ``ε Σ_c u_c``).

Derivatives, from (S):

- the adjoint ``Kᵀ [λ; ν] = [∇Φ; 0]`` gives ``∂Φ/∂u_c = −λᵀ B_c ρ*``;
- the sensitivities ``[dρ_c; ·] = −K⁻¹ [B_c ρ*; 0]`` give the exact Hessian
  ``∂²Φ/∂u_c∂u_d = dρ_cᵀ ∇²Φ dρ_d − λᵀ (B_c dρ_d + B_d dρ_c)``.

One sparse LU of ``K`` serves all of them.

**Where ρ* is not unique.** If the chain is reducible at ``u`` (two closed classes: e.g. a state that no
rate leaves at ``u = 0`` and that does not move, or zones that cut the domain in parts between which
no robot passes), the null space of ``M`` has dimension ≥ 2, ``K`` is singular, and the long-run density
depends on where the robots start: there is no stationary design at that ``u``. The LU then fails or the
second eigenvalue of ``M`` is zero (the spectral gap vanishes); :func:`stationary_point` raises a
:class:`ReducibleChain` error naming ``u`` in either case. Ipopt works strictly inside the box (its
barrier), so a singular point on the boundary of the box is only reached at the limit; a spec whose
chain is reducible on a whole region should keep that region out of the bounds.

**The spectral gap** ``γ = −Re λ₂`` of ``M`` (``λ₁ = 0``; ``λ₂`` the eigenvalue of largest real part
after it) is the asymptotic relaxation rate of the swarm: a perturbation of ρ* decays like ``e^{−γ t}``,
so ``1/γ`` is the recovery time. It is computed by shift-invert Arnoldi
(``scipy.sparse.linalg.eigs``) from the :data:`GAP_EIGENVALUES` eigenvalues nearest to a small shift
:data:`GAP_SHIFT` above 0: the largest real part among those that are not the zero eigenvalue.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from popocp.errors import SpecError, shorten

if TYPE_CHECKING:
    import scipy.sparse as sp

    from popocp.discretize.mol import Discretization
    from popocp.optimize.direct.base import NLPSolver
    from popocp.optimize.objective import DiscreteObjective
    from popocp.optimize.solution import Solution

#: Eigenvalues of M computed around the shift for the spectral gap.
GAP_EIGENVALUES = 6

#: The shift of the shift-invert eigensolver, relative to the largest diagonal entry of M (M itself is singular).
GAP_SHIFT = 1e-6

#: A gap below this fraction of the largest diagonal entry of M counts as zero (a reducible chain).
GAP_TOLERANCE = 1e-9


class ReducibleChain(SpecError):
    """The generator at a control has more than one stationary density (or the bordered system is singular)."""


def switching_part(disc: Discretization, matrices: np.ndarray) -> sp.csr_matrix:
    """``Σ_g matrices[g] ⊗ diag(d_g)`` (N*M, N*M) for ``(P, N, N)`` matrices (``⊗ I`` for a uniform model)."""
    import scipy.sparse as sp

    cells = disc.grid.size
    profiles = np.ones((1, cells)) if disc.profiles is None else disc.profiles
    return sp.csr_matrix(
        sum(sp.kron(sp.csr_matrix(matrices[g]), sp.diags(profiles[g])) for g in range(matrices.shape[0]))
    )


@dataclass(frozen=True)
class StationaryPoint:
    """ρ*, J, its derivatives and the gap at one constant control; the Hessian on demand.

    Attributes
    ----------
    problem
        The design it belongs to.
    controls
        ``(C,)``.
    rho
        ``(N*M,)``: the stationary density, of mass 1.
    adjoint
        ``(N*M,)``: ``λ`` of ``Kᵀ [λ; ν] = [∇Φ; 0]``.
    J, J_eps
        ``Φ(ρ*)`` and ``Φ(ρ*) − ε Σ u²``.
    gradient
        ``(C,)``: ``∂J^ε/∂u``.
    solve
        ``rhs ↦`` the ρ-block of ``K⁻¹ [rhs; 0]`` (the LU of this point), for a vector or columns.
    """

    problem: StationaryProblem
    controls: np.ndarray
    rho: np.ndarray
    adjoint: np.ndarray
    J: float
    J_eps: float
    gradient: np.ndarray
    solve: Callable[[np.ndarray], np.ndarray] = field(repr=False)

    @cached_property
    def sensitivities(self) -> np.ndarray:
        """``(N*M, C)``: ``dρ*/du_c = −(K⁻¹ [B_c ρ*; 0])_ρ``."""
        rhs = np.column_stack([b @ self.rho for b in self.problem.directions])
        return -self.solve(rhs)

    def hessian(self) -> np.ndarray:
        """``(C, C)``: the exact ``∂²J^ε/∂u²``."""
        p = self.problem
        sens = self.sensitivities
        coupling = np.column_stack([b.T @ self.adjoint for b in p.directions])  # column c: B_cᵀ λ
        cross = coupling.T @ sens  # [c, d] = λᵀ B_c dρ_d
        hessian = -(cross + cross.T)
        curvature = p.curvature(self.rho, sens)
        if curvature is not None:
            hessian += sens.T @ curvature
        hessian -= p.objective.control_hessian_diagonal() * np.eye(len(self.controls))
        symmetric: np.ndarray = 0.5 * (hessian + hessian.T)
        return symmetric

    @cached_property
    def gap(self) -> float:
        """The spectral gap ``−Re λ₂`` of M(u) (:func:`spectral_gap`)."""
        return spectral_gap(self.problem.generator(self.controls))


@dataclass(frozen=True)
class StationaryProblem:
    """The stationary design on one grid: ``max_u Φ(ρ*(u)) − ε Σ u²`` over the control box.

    Attributes
    ----------
    discretization
        Model, grid and scheme (every axis reflecting or periodic).
    objective
        The spec's objective on the grid, with ``interval`` 1 (the control cost per unit time).
    """

    discretization: Discretization
    objective: DiscreteObjective

    @cached_property
    def fixed(self) -> sp.csr_matrix:
        """``T + Σ_g F_{0,g} ⊗ diag(d_g) + L``: the part of M that does not depend on u."""
        disc = self.discretization
        fixed = disc.transport + switching_part(disc, disc.model.switching_matrices[0])
        return (fixed if disc.diffusion is None else fixed + disc.diffusion).tocsr()

    @cached_property
    def directions(self) -> tuple[sp.csr_matrix, ...]:
        """``B_c = ∂M/∂u_c = Σ_g G_{c,g} ⊗ diag(d_g)`` of every control."""
        per_control = self.discretization.model.switching_matrices[1]
        return tuple(switching_part(self.discretization, g) for g in per_control)

    @cached_property
    def volumes(self) -> np.ndarray:
        """``w`` (N*M,): the cell volumes, so that the mass is ``wᵀ ρ``."""
        return np.full(self.discretization.size, self.discretization.grid.cell_volume)

    @property
    def terms(self) -> tuple[Any, ...]:
        """The terms of Φ: the terminal and the running terms of the objective, all evaluated on ρ*."""
        return (*self.objective.terminal, *self.objective.running)

    def value(self, rho: np.ndarray) -> float:
        """``Φ(ρ)``."""
        return float(sum(t.value(rho) for t in self.terms))

    def state_gradient(self, rho: np.ndarray) -> np.ndarray:
        """``∇Φ(ρ)`` (N*M,)."""
        return cast("np.ndarray", sum(t.gradient(rho) for t in self.terms))

    def curvature(self, rho: np.ndarray, directions: np.ndarray) -> np.ndarray | None:
        """``∇²Φ(ρ) @ directions``; None where every term is linear."""
        parts = [c for t in self.terms if (c := t.curvature(rho, directions)) is not None]
        return cast("np.ndarray", sum(parts)) if parts else None

    def generator(self, controls: np.ndarray) -> sp.csr_matrix:
        """``M(u)`` (N*M, N*M) for a constant control ``u`` (C,)."""
        matrix = self.fixed.copy()
        for u, b in zip(np.asarray(controls, dtype=float), self.directions):
            matrix = matrix + u * b
        return matrix.tocsr()

    def bordered(self, controls: np.ndarray) -> sp.csc_matrix:
        """``K = [[M, w], [wᵀ, 0]]`` of (S)."""
        import scipy.sparse as sp

        w = sp.csr_matrix(self.volumes[None, :])
        return sp.bmat([[self.generator(controls), w.T], [w, None]], format="csc")

    def at(self, controls: np.ndarray) -> StationaryPoint:
        """ρ*, J, J^ε and the gradient at ``controls`` (C,) (one LU of K).

        Raises
        ------
        ReducibleChain
            If K is singular at ``controls`` (the null space of M is not one-dimensional).
        """
        import scipy.sparse.linalg as spla

        controls = np.asarray(controls, dtype=float).ravel()
        n = self.discretization.size
        try:
            lu = spla.splu(self.bordered(controls))
        except RuntimeError as error:  # "Factor is exactly singular"
            raise _reducible(controls, str(error)) from None

        def solve(rhs: np.ndarray, trans: str = "N") -> np.ndarray:
            """The ρ-block of ``K⁻¹ [rhs; 0]`` (or of ``K⁻ᵀ``), for a vector or columns."""
            padded = np.concatenate([rhs, np.zeros((1, *rhs.shape[1:]))])
            block: np.ndarray = lu.solve(padded, trans=trans)[:n]
            return block

        unit = np.zeros(n + 1)
        unit[-1] = 1.0
        rho = lu.solve(unit)[:n]
        if not np.all(np.isfinite(rho)) or abs(self.volumes @ rho - 1.0) > 1e-8:
            raise _reducible(controls, "the bordered system is numerically singular")
        J = self.value(rho)
        adjoint = solve(self.state_gradient(rho), "T")
        gradient = -np.array([adjoint @ (b @ rho) for b in self.directions])
        cost = self.objective.control_cost
        return StationaryPoint(
            self,
            controls,
            rho,
            adjoint,
            J,
            J - cost.value(controls, self.objective.interval),
            gradient - cost.gradient(controls, self.objective.interval),
            solve,
        )


def _reducible(controls: np.ndarray, detail: str) -> ReducibleChain:
    return ReducibleChain(
        f"at the controls {np.array2string(controls, precision=4)} the chain is reducible: the "
        f"stationary density is not unique ({shorten(' '.join(detail.split()))}); keep the rates that connect the "
        f"states and zones away from 0 (control min > 0) or add diffusion"
    )


def spectral_gap(generator: sp.spmatrix) -> float:
    """``−Re λ₂`` of a generator (its eigenvalue 0 excluded), by shift-invert Arnoldi.

    Raises
    ------
    ReducibleChain
        If the gap is below :data:`GAP_TOLERANCE` times the largest diagonal entry (a second zero eigenvalue).
    """
    import scipy.sparse.linalg as spla

    scale = float(np.max(np.abs(generator.diagonal()), initial=1.0))
    size = generator.shape[0]
    if size <= GAP_EIGENVALUES + 2:
        values = np.linalg.eigvals(generator.toarray())
    else:
        values = spla.eigs(
            generator.tocsc(), k=GAP_EIGENVALUES, sigma=GAP_SHIFT * scale, which="LM", return_eigenvectors=False
        )
    values = values[np.argsort(np.abs(values))][1:]  # drop the eigenvalue 0 (the nearest to the shift)
    gap = float(-np.max(values.real))
    if gap < GAP_TOLERANCE * scale:
        raise ReducibleChain(
            f"the spectral gap of the generator is {gap:.3g}: a second stationary density "
            f"exists (the chain is reducible)"
        )
    return gap


def solve_nlp(
    problem: StationaryProblem, guess: np.ndarray, solver: NLPSolver, options: dict[str, Any], verbose: bool
) -> Solution:
    """Ipopt on ``min −J^ε(u)`` over the box, with the exact gradient and Hessian of :class:`StationaryPoint`.

    ``guess`` is ``(1, C)``; the Solution's controls are ``(1, C)`` and its multipliers ``(1, N*M)`` the
    adjoint ``λ`` at the optimum (``multipliers_source`` ``"stationary adjoint"``).
    """
    import casadi as ca

    from popocp.optimize.direct.base import make_solver, run_solver, summarise
    from popocp.optimize.direct.reduced_space import _NumpyFunction
    from popocp.optimize.solution import Solution

    shape = guess.shape
    n = guess.size
    dense = ca.Sparsity.dense
    x_sp, scalar, empty = dense(n, 1), dense(1, 1), dense(0, 1)
    cache: dict[bytes, StationaryPoint] = {}

    def at(x: np.ndarray) -> StationaryPoint:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = problem.at(x)
        return cache[key]

    keep: list[ca.Function] = []  # the callbacks must outlive the solver

    def jacobian(name: str) -> ca.Function:
        function = _NumpyFunction(name, [x_sp, scalar], [dense(1, n)], lambda x, f: [-at(x).gradient[None, :]])
        keep.append(function)
        return function

    objective = _NumpyFunction("f", [x_sp], [scalar], lambda x: [-at(x).J_eps], jacobian)
    grad_f = _NumpyFunction(
        "grad_f", [x_sp, empty], [scalar, x_sp], lambda x, p: [-at(x).J_eps, -at(x).gradient.reshape(-1, 1)]
    )
    hess_lag = _NumpyFunction(
        "hess_lag",
        [x_sp, empty, scalar, empty],
        [ca.Sparsity.upper(n)],
        lambda x, p, lam_f, lam_g: [ca.triu(ca.DM(-lam_f.item() * at(x).hessian()))],
    )
    x = ca.MX.sym("u", n)
    nlp_options = {**solver.options(options, verbose), "grad_f": grad_f, "hess_lag": hess_lag}
    nlpsol = make_solver("popocp_stationary", solver, {"x": x, "f": objective(x)}, nlp_options)
    model = problem.discretization.model
    lower, upper = model.control_lower, model.control_upper
    result = run_solver(nlpsol, solver, x0=np.clip(guess.ravel(), lower, upper), lbx=lower, ubx=upper)
    controls = np.clip(np.asarray(result["x"]).ravel(), lower, upper)
    status, success, iterations, stats = summarise(nlpsol, solver)
    return Solution(
        controls.reshape(shape),
        status,
        success,
        iterations,
        problem.at(controls).adjoint[None, :],
        "stationary adjoint",
        stats,
    )
