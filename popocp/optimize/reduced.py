"""The reduced (control-only) form of the discretised problem and its exact derivatives.

With piecewise-constant controls ``u_k`` on K intervals and ``n`` classical
RK4 steps per interval, the discretised dynamics of eq. (1) are

    ρ_{k+1} = P(u_k) ρ_k,        P(u) = (E T(h A(u)) E)^n,   T(Z) = I + Z + Z²/2 + Z³/6 + Z⁴/24,

with ``A(u) = T + F_u(u) ⊗ I = A_0 + Σ_c u_c B_c`` (:mod:`popocp.discretize.operators`) and
``E = exp((h/2) L)`` the exact half step of the diffusion (the identity without noise). The cost
to maximise is the discretised eq. (15), a :class:`~popocp.optimize.objective.DiscreteObjective`:

    J^ε(u) = Φ(ρ_K) − ε ΔT Σ_k Σ_c u_{k,c}²,     Φ(ρ) = ωᵀ ρ for the paper's eq. (3).

The *discrete adjoint* (eq. (6) discretised consistently with the stepper)
runs backwards from ``p_K = ∂Φ/∂ρ_K`` (= ω; eq. (6) writes π(T) = −w; here ``p = −π``):

    p_k = P(u_k)ᵀ p_{k+1},

and the gradient is ``∂J^ε/∂u_{k,c} = p_{k+1}ᵀ ∂_c P(u_k) ρ_k − 2 ε ΔT u_{k,c}``.
Its first term is the discrete switching function of eq. (14) integrated over
the interval, with the sign convention ``I_c = −(1/ΔT) p_{k+1}ᵀ ∂_c P ρ_k``.

The exact Hessian follows from forward sensitivities ``S_l = ∂ρ_l/∂u``:
for ``k < l``, ``∂²J/∂u_{l,d}∂u_{k,c} = (∂_d P(u_l)ᵀ p_{l+1})ᵀ S_l e_{k,c}``, and the
diagonal blocks are ``p_{l+1}ᵀ ∂_c∂_d P(u_l) ρ_l``; a terminal term that is not linear in
ρ adds ``S_Kᵀ (∂²Φ/∂ρ²) S_K``. Running terms ``Σ_k c_k φ(ρ_k)`` (the trapezoid rule of
:class:`~popocp.optimize.objective.DiscreteObjective`) add the sources ``c_k ∇φ(ρ_k)`` to the
adjoint, ``p_k = P(u_k)ᵀ p_{k+1} + c_k ∇φ(ρ_k)``, leave the gradient formula as it is, and add
``Σ_l c_l S_lᵀ ∇²φ S_l`` to the Hessian. Every derivative is exact to round-off for the discretised
problem; none is a finite difference.

The sweeps of one control are shared: :meth:`ReducedProblem.at` gives a :class:`Point`
that runs the forward sweep when first needed and the adjoint sweep only when a
derivative is asked for, and :class:`LastPoint` keeps the most recent Point, so that
the objective, gradient and Hessian of one Ipopt iterate cost one forward and one
adjoint sweep.
"""

from __future__ import annotations

import functools
import itertools
import math
import os
from collections.abc import Callable, Iterator
from concurrent.futures import Executor
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, cast

import numpy as np

from popocp.discretize.mol import Discretization
from popocp.discretize.operators import HORNER, Generator, GeneratorFamily
from popocp.optimize.objective import DiscreteObjective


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
    objective
        The objective on the same grid (terminal terms and control cost).
    steps
        RK4 steps per control interval.
    initial
        ``ρ_0`` (N*M,); default: the cell averages of the model's initial densities. A closed loop
        re-plans the rest of the horizon from an observed density.
    speed_scale
        ``(N,)`` factors on the states' velocities (a model with estimated speeds); default: the model's.
    """

    discretization: Discretization
    intervals: int
    horizon: float
    objective: DiscreteObjective
    steps: int
    initial: np.ndarray | None = field(default=None, compare=False)
    speed_scale: tuple[float, ...] | None = None

    @property
    def interval(self) -> float:
        """Length ΔT of a control interval."""
        return self.horizon / self.intervals

    @property
    def h(self) -> float:
        """RK4 step size."""
        return self.interval / self.steps

    @cached_property
    def operators(self) -> GeneratorFamily:
        """The generator ``A(u)`` of the RK4 step ``h``."""
        size, n_controls = self.discretization.size, self.discretization.model.n_controls
        copies = min(self.intervals, max(_batch_width(n) for n in _batch_numbers(size, self.steps, n_controls)))
        return GeneratorFamily.build(self.discretization, self.h, self.speed_scale, copies)

    def at(self, controls: np.ndarray) -> Point:
        """The problem at one control: its sweeps run once, when first needed."""
        return Point(self, self._check(controls))

    # ------------------------------------------------------------------ sweeps
    def forward(self, controls: np.ndarray, substeps: bool = False) -> np.ndarray:
        """States at the interval boundaries ``(K + 1, N*M)``, or at every RK4 step ``(K*n + 1, N*M)``."""
        controls = self._check(controls)
        rho = self.discretization.initial_state if self.initial is None else self.initial
        out = np.empty((self.intervals * (self.steps if substeps else 1) + 1, rho.size))
        out[0] = rho
        row = 1
        for u in controls:
            a = self.operators.at(u)
            for _ in range(self.steps):
                rho = a.step(rho)
                if substeps:
                    out[row] = rho
                    row += 1
            if not substeps:
                out[row] = rho
                row += 1
        return out

    def adjoint(
        self,
        controls: np.ndarray,
        substeps: bool = False,
        final: np.ndarray | None = None,
        states: np.ndarray | None = None,
    ) -> np.ndarray:
        """Discrete adjoint ``p`` (``p = −π``) at the interval boundaries, or at every RK4 step.

        ``final`` is ``ρ_K`` and ``states`` the ``ρ_k`` at the boundaries (from :meth:`forward`
        when needed and not given): the adjoint starts from ``p_K = ∂Φ/∂ρ_K + c_K ∇φ(ρ_K)``,
        which for a linear terminal term and no running term does not depend on them, and
        running terms add the sources ``c_k ∇φ(ρ_k)`` at the boundaries.
        """
        controls = self._check(controls)
        objective, intervals = self.objective, self.intervals
        if states is None and objective.running:
            states = self.forward(controls)
        if final is None and states is not None:
            final = states[-1]
        if final is None and not objective.terminal_is_linear:
            final = self.forward(controls)[-1]
        p = objective.terminal_gradient(final)
        if objective.running:
            p = p + objective.running_gradient(intervals, intervals, cast("np.ndarray", final))  # from `states`
        out = np.empty((intervals * (self.steps if substeps else 1) + 1, p.size))
        out[-1] = p
        row = out.shape[0] - 2
        for k in range(intervals - 1, -1, -1):
            at = self.operators.at(controls[k], transpose=True)
            for step in range(self.steps):
                p = at.step(p)
                if objective.running and step == self.steps - 1:  # the source at boundary k
                    p = p + objective.running_gradient(k, intervals, cast("np.ndarray", states)[k])  # set above
                if substeps:
                    out[row] = p
                    row -= 1
            if not substeps:
                out[row] = p
                row -= 1
        return out

    def switching_integrals(self, controls: np.ndarray, states: np.ndarray, costates: np.ndarray) -> np.ndarray:
        """``p_{k+1}ᵀ ∂_c P(u_k) ρ_k`` for all k, c: the gradient of J without the control cost.

        The intervals do not depend on each other here, so they run as batches (:func:`_batches`).

        Returns
        -------
        numpy.ndarray
            ``(K, C)``; equal to ``−ΔT × I_c`` on interval k in the notation of eq. (14).
        """
        operators = self.operators
        n_states = self.discretization.model.n_states
        out = np.empty((self.intervals, operators.n_controls))
        for batch in _batches(self.intervals, _batch_numbers(states.shape[1], self.steps, operators.n_controls)[0]):
            a, a_t = operators.at(controls[batch]), operators.at(controls[batch], transpose=True)
            rho, p = states[batch], costates[batch.start + 1 : batch.stop + 1]  # (B, N*M): the layout of a batch
            inner: float | np.ndarray = 0.0
            for x, q in zip(_chain(a, rho, self.steps), _chain(a_t, p, self.steps)[::-1]):
                # qᵀ ∂(E T E) x = (Eᵀ q)ᵀ ∂T (E x): the diffusion does not depend on u
                inner = inner + _derivative_pairing(
                    a, a_t, a.diffuse_before(x), a_t.diffuse_before(q), self.h, n_states
                )
            out[batch] = np.einsum("cgab,lgab->lc", operators.per_control, inner)  # B_c = Σ_g G_cg ⊗ D_g
        return out

    def objective_value(self, controls: np.ndarray) -> float:
        """``J^ε(u)`` of eq. (15) (to be maximised); one forward sweep."""
        return self.at(controls).J_eps

    def value_and_gradient(self, controls: np.ndarray) -> tuple[float, float, np.ndarray]:
        """``(J, J^ε, ∂J^ε/∂u)`` with the gradient ``(K, C)`` by the discrete adjoint."""
        return self.at(controls).value_and_gradient()

    def gradient(self, controls: np.ndarray) -> np.ndarray:
        """``∂J^ε/∂u``, shape ``(K, C)``, by the discrete adjoint."""
        return self.at(controls).gradient

    def hessian(self, controls: np.ndarray) -> np.ndarray:
        """Exact ``∂²J^ε/∂u²``, shape ``(K*C, K*C)`` with index ``k*C + c``."""
        return self.at(controls).hessian()

    def _check(self, controls: np.ndarray) -> np.ndarray:
        controls = np.asarray(controls, dtype=float)
        expected = (self.intervals, self.discretization.model.n_controls)
        if controls.shape != expected:
            raise ValueError(f"controls have shape {controls.shape}, expected {expected}")
        return controls


@dataclass(frozen=True)
class Point:
    """The reduced problem at one control ``u``: states, costates, J, J^ε and derivatives, each computed once."""

    problem: ReducedProblem
    controls: np.ndarray

    @cached_property
    def states(self) -> np.ndarray:
        """``ρ_k`` at the interval boundaries, ``(K + 1, N*M)``: the forward sweep."""
        return self.problem.forward(self.controls)

    @cached_property
    def costates(self) -> np.ndarray:
        """``p_k`` at the interval boundaries, ``(K + 1, N*M)``: the adjoint sweep."""
        return self.problem.adjoint(
            self.controls, final=self.states[-1], states=self.states if self.problem.objective.running else None
        )

    @cached_property
    def J(self) -> float:
        """J of eq. (3): the terminal terms at ``ρ_K``, plus the running terms (trapezoid rule) if any."""
        objective = self.problem.objective
        value = objective.terminal_value(self.states[-1])
        return value + objective.running_value(self.states) if objective.running else value

    @cached_property
    def J_eps(self) -> float:
        """``J^ε`` of eq. (15)."""
        return self.J - self.problem.objective.penalty(self.controls)

    @cached_property
    def gradient(self) -> np.ndarray:
        """``∂J^ε/∂u`` ``(K, C)`` by the discrete adjoint."""
        problem = self.problem
        gradient: np.ndarray = problem.switching_integrals(
            self.controls, self.states, self.costates
        ) - problem.objective.control_gradient(self.controls)
        return gradient

    def value_and_gradient(self) -> tuple[float, float, np.ndarray]:
        """``(J, J^ε, ∂J^ε/∂u)``."""
        return self.J, self.J_eps, self.gradient

    def hessian(self) -> np.ndarray:
        """Exact ``∂²J^ε/∂u²``, shape ``(K*C, K*C)`` with index ``k*C + c``.

        The sensitivity columns of the intervals are shared among up to :func:`hessian_threads` owners
        (:func:`_owners`), each stepping its own columns through every later interval on a thread of its own
        (the sparse and dense products release the GIL), without waiting for the others; a column's numbers do
        not depend on its owner.
        """
        with _threads(hessian_threads()) as pool:
            return self._hessian(pool)

    def _hessian(self, pool: ThreadPool) -> np.ndarray:
        problem = self.problem
        n_controls, size = problem.operators.n_controls, problem.intervals * problem.operators.n_controls
        objective = problem.objective
        hessian = np.zeros((size, size))
        derivatives = list(self._step_derivatives(pool))
        rows, cols = _pairs(n_controls)
        for l, (_, _, second) in enumerate(derivatives):  # noqa: E741 (l: the interval, as in S_l)
            block = hessian[l * n_controls : (l + 1) * n_controls, l * n_controls : (l + 1) * n_controls]
            block[rows, cols] = second
            block[cols, rows] = second
        # A running term with curvature pairs every column with every other at every boundary: one owner then.
        owners = _owners(problem.intervals, n_controls, pool.threads if objective.running_is_linear else 1)
        sensitivities = np.empty((self.states.shape[1], size))  # ∂ρ_K/∂u, column k*C + c, filled by the owners
        pool.run(self._sweep, derivatives, hessian, sensitivities, owners)
        states = self.states
        curvature = objective.terminal_curvature(states[-1], sensitivities)
        if objective.running:
            running = objective.running_curvature(problem.intervals, problem.intervals, states[-1], sensitivities)
            if running is not None:
                curvature = running if curvature is None else curvature + running
        if curvature is not None:
            hessian += _symmetric(sensitivities.T @ curvature)
        hessian[np.diag_indices(size)] -= problem.objective.control_hessian_diagonal()
        return hessian

    def _sweep(
        self,
        derivatives: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
        hessian: np.ndarray,
        sensitivities: np.ndarray,
        owned: list[range],
    ) -> None:
        """The cross blocks of the Hessian in the rows of the blocks of intervals ``owned``, and their columns of
        ``∂ρ_K/∂u``.

        At every boundary l the owned columns ``S_l e_{k,c}`` (k < l) meet ``∂_d P(u_l)ᵀ p_{l+1}``, which gives
        the blocks ``(k, l)`` and ``(l, k)``: one product for each block of intervals (:data:`CROSS_INTERVALS`),
        copied side by side first, so that neither its shape nor its layout depends on the owners, and neither
        do the numbers (BLAS gave other last bits for a wider block, and for a strided one). Then the columns
        step through ``P(u_l)``, and interval l's own columns ``∂_c P(u_l) ρ_l`` join them if it is owned. They
        live side by side in one of three arrays (made once per owner), and the two others take the RK4 stages
        (:meth:`Generator.step`), so that a uniform model without noise steps them without allocating; a column
        joins by one copy of the columns into a free array, once per owned interval. A running term's curvature
        at boundary l is added here, where one owner holds every column.
        """
        problem, states = self.problem, self.states
        objective, operators, steps = problem.objective, problem.operators, problem.steps
        n_controls, n_rows = operators.n_controls, states.shape[1]
        joining = {k for intervals in owned for k in intervals}
        # The Hessian's index k*C + c of every column, in the order they join (the first `width` have joined).
        index = np.concatenate([np.arange(b.start * n_controls, b.stop * n_controls) for b in owned])
        starts = np.cumsum([0, *(n_controls * len(intervals) for intervals in owned)])  # each block's first column
        arrays = np.empty((3, n_rows * index.size))
        cross = np.empty((index.size, n_controls))  # the owned rows of the Hessian's block column l
        scratch = np.empty(n_rows * n_controls * CROSS_INTERVALS)  # one block's columns, side by side
        home: int | None = 0  # the array that holds the columns; None: one of their own (a step with noise or zones)
        columns = arrays[0, :0].reshape(n_rows, 0)
        for l, (u, (firsts, q, _)) in enumerate(zip(self.controls, derivatives)):  # noqa: E741
            interval = slice(l * n_controls, (l + 1) * n_controls)  # interval l's rows and columns of the Hessian
            width = columns.shape[1]
            if width:
                if not objective.running_is_linear:  # c_l S_lᵀ ∇²φ S_l; one owner: the columns are 0 … l*C − 1
                    running = cast("np.ndarray", objective.running_curvature(l, problem.intervals, states[l], columns))
                    hessian[:width, :width] += _symmetric(columns.T @ running)
                for first, stop in itertools.pairwise(starts):
                    if first >= width:
                        break
                    part = scratch[: n_rows * (min(stop, width) - first)].reshape(n_rows, -1)
                    np.copyto(part, columns[:, first : min(stop, width)])  # contiguous, whatever the owners hold
                    np.matmul(part.T, q, out=cross[first : min(stop, width)])
                hessian[index[:width], interval] = cross[:width]
                hessian[interval, index[:width]] = cross[:width].T
                a = operators.at(u)
                for _ in range(steps):
                    spare = [i for i in range(3) if i != home][:2]
                    work = (
                        arrays[spare[0], : columns.size].reshape(columns.shape),
                        arrays[spare[1], : columns.size].reshape(columns.shape),
                    )
                    stepped = a.step(columns, work)
                    home = spare[1] if stepped is work[1] else None
                    columns = stepped
            if l in joining:
                free = next(i for i in range(3) if i != home)
                joined = arrays[free, : n_rows * (width + n_controls)].reshape(n_rows, width + n_controls)
                joined[:, :width] = columns
                joined[:, width:] = firsts
                columns, home = joined, free
        sensitivities[:, index] = columns

    def _step_derivatives(self, pool: ThreadPool) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per interval l, in order: ``∂_c P(u_l) ρ_l`` and ``∂_c P(u_l)ᵀ p_{l+1}`` ``(N*M, C)``, and
        ``p_{l+1}ᵀ ∂_c ∂_d P(u_l) ρ_l`` for the pairs ``c ≤ d`` of ``numpy.triu_indices``.

        They do not depend on each other, so they are computed in batches of intervals (:func:`_batches`),
        one after another, or all at once on the threads of ``pool``.
        """
        problem = self.problem
        numbers = _batch_numbers(self.states.shape[1], problem.steps, problem.operators.n_controls)[1]
        for batch in pool.map(self._batch_derivatives, list(_batches(problem.intervals, numbers))):
            yield from batch

    def _batch_derivatives(self, batch: slice) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`_step_derivatives` of the intervals in ``batch``."""
        problem, controls, states, costates = self.problem, self.controls, self.states, self.costates
        operators, steps = problem.operators, problem.steps
        ahead = costates[batch.start + 1 : batch.stop + 1]
        _, firsts, seconds = _rk4_derivatives(operators.at(controls[batch]), states[batch], steps, True)
        _, q, _ = _rk4_derivatives(operators.at(controls[batch], transpose=True), ahead, steps)
        diagonal = np.einsum("ln,lnp->lp", ahead, cast("np.ndarray", seconds))
        return [(firsts[i], q[i], diagonal[i]) for i in range(batch.stop - batch.start)]


class LastPoint:
    """The :class:`Point` of the most recent control, reused while the control stays the same.

    Ipopt asks for the objective, the gradient and the Hessian of one iterate
    in separate callbacks; with this they share one forward and one adjoint sweep.
    """

    def __init__(self, problem: ReducedProblem):
        self.problem = problem
        self._point: Point | None = None

    def __call__(self, controls: np.ndarray) -> Point:
        """The Point at ``controls``: the previous one if the control is bit-for-bit the same."""
        controls = np.asarray(controls, dtype=float)
        if self._point is None or self._point.controls.tobytes() != controls.tobytes():
            self._point = self.problem.at(controls)
        return self._point


#: The environment variable that caps the threads of a Hessian (:func:`hessian_threads`).
THREADS_VARIABLE = "POPOCP_NUM_THREADS"

#: Sensitivity columns of a Hessian per owner of them at least (:func:`_owners`): fewer cost more than a thread
#: of their own saves.
THREAD_COLUMNS = 32

#: Intervals whose sensitivity columns go to one owner and meet the adjoint's derivatives in one product
#: (:meth:`Point._sweep`): the product's shape and layout, and so a column's numbers, do not depend on the owners.
CROSS_INTERVALS = 8

_THREADS: ContextVar[int | None] = ContextVar("popocp_hessian_threads", default=None)


#: The most threads a Hessian takes by default (the GIL keeps more from helping much).
DEFAULT_THREADS = 8

#: The most threads a Hessian takes: a larger ``POPOCP_NUM_THREADS`` or :func:`use_threads` is taken as this.
#: (It never starts more threads than it has owners of columns, :func:`_owners`, or batches of step derivatives,
#: and its memory does not depend on its threads.)
MAX_THREADS = 64


def hessian_threads() -> int:
    """The threads a Hessian uses: :func:`use_threads`'s, else ``POPOCP_NUM_THREADS``, else this process's CPUs (≤ 8).

    ``POPOCP_NUM_THREADS`` counts if it is a whole number of at least 1 (ASCII digits; at most
    :data:`MAX_THREADS` are used); anything else is ignored, as OpenMP ignores a bad ``OMP_NUM_THREADS``. A
    task of an :class:`~popocp.studies.executor.Executor` (a sweep's case, a closed loop's replica) runs with
    one, on a Dask worker or in this process: the workers are the parallelism.
    """
    chosen = _THREADS.get()
    if chosen is not None:
        return chosen
    digits = os.environ.get(THREADS_VARIABLE, "").strip().lstrip("0")
    if digits.isascii() and digits.isdigit():  # "" (unset, or zero) is not
        return MAX_THREADS if len(digits) > len(str(MAX_THREADS)) else min(int(digits), MAX_THREADS)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return min(cpus, DEFAULT_THREADS)


@contextmanager
def use_threads(threads: int) -> Iterator[None]:
    """Let the Hessians computed in this context use ``threads`` threads (at least one, at most :data:`MAX_THREADS`)."""
    token = _THREADS.set(min(max(1, threads), MAX_THREADS))
    try:
        yield
    finally:
        _THREADS.reset(token)


class ThreadPool:
    """Runs one function on groups of work: the first group in this thread, the others on ``threads − 1`` more."""

    def __init__(self, threads: int, executor: Executor | None):
        self.threads, self._executor = threads, executor

    def run(self, function: Callable[..., None], *arguments: Any) -> None:
        """``function(*arguments[:-1], group)`` for every group of ``arguments[-1]``; returns when all are done."""
        *fixed, groups = arguments
        executor = self._executor
        others = [executor.submit(function, *fixed, g) for g in groups[1:]] if executor else []
        for group in groups[:1] if executor else groups:
            function(*fixed, group)
        for other in others:
            other.result()

    def map(self, function: Callable[[Any], Any], items: list[Any]) -> Iterator[Any]:
        """``function(item)`` for every item, in order: one at a time as they are taken on one thread; else every
        other item on the other threads, all done before the first is returned."""
        if self._executor is None:
            yield from map(function, items)
            return
        others = {i: self._executor.submit(function, item) for i, item in enumerate(items) if i % self.threads}
        here = {i: function(item) for i, item in enumerate(items) if not i % self.threads}
        yield from (here[i] if i in here else others[i].result() for i in range(len(items)))


@contextmanager
def _threads(threads: int) -> Iterator[ThreadPool]:
    if threads <= 1:
        yield ThreadPool(1, None)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads - 1) as executor:
        yield ThreadPool(threads, executor)


def _owners(intervals: int, n_controls: int, threads: int) -> list[list[range]]:
    """The blocks of :data:`CROSS_INTERVALS` intervals whose sensitivity columns each of up to ``threads`` owners
    steps, dealt out as a snake (0, 1, …, T−1, T−1, …, 0, 0, 1, …), so that with many blocks the owners' work is
    about equal; at most one owner per block and per :data:`THREAD_COLUMNS` columns of the Hessian."""
    blocks = [range(k, min(k + CROSS_INTERVALS, intervals)) for k in range(0, intervals, CROSS_INTERVALS)]
    parts = max(1, min(threads, len(blocks), intervals * n_controls // THREAD_COLUMNS))
    owners: list[list[range]] = [[] for _ in range(parts)]
    for number, block in enumerate(blocks):
        turn, place = divmod(number, parts)
        owners[place if turn % 2 == 0 else parts - 1 - place].append(block)
    return owners


@functools.cache
def _pairs(n_controls: int) -> tuple[np.ndarray, np.ndarray]:
    """``numpy.triu_indices(n_controls)``, the pairs ``c ≤ d`` of the second derivatives, made once (read-only)."""
    pairs = np.triu_indices(n_controls)
    for index in pairs:
        index.flags.writeable = False
    return pairs


def _symmetric(matrix: np.ndarray) -> np.ndarray:
    """``(M + Mᵀ)/2``: ``Sᵀ (∇²φ S)`` is symmetric up to round-off; the Hessian is kept exactly symmetric."""
    symmetric: np.ndarray = 0.5 * (matrix + matrix.T)
    return symmetric


#: Numbers a batch of intervals may hold (:func:`_batches`, counted by :func:`_batch_numbers`): 2^18, 2 MiB. On the
#: paper's problem the step derivatives of a Hessian took 22 ms in batches of 22 intervals, against 30 ms in batches of
#: 5 (2^16) and 31 ms in one of 91 (2^20): fewer numpy calls, while what one stage works on stays in a core's cache.
#: The numbers do not depend on the batches beyond round-off; on the paper's problem the solve's bits were the same.
BATCH_NUMBERS = 2**18


def _batch_numbers(size: int, steps: int, n_controls: int) -> tuple[int, int]:
    """Numbers per interval in the batches of :meth:`ReducedProblem.switching_integrals` and of the Hessian's
    step derivatives: ``2 N*M (n + 4)`` (the states and costates at every step, and four powers of each) and
    ``3 N*M (1 + C + C(C+1)/2)`` (a state, its first and second derivatives, in three arrays)."""
    return 2 * size * (steps + 4), 3 * size * (1 + n_controls + n_controls * (n_controls + 1) // 2)


def _batch_width(numbers_per_interval: int) -> int:
    """Intervals in a batch of :data:`BATCH_NUMBERS` numbers (at least one)."""
    return max(1, BATCH_NUMBERS // max(1, numbers_per_interval))


def _batches(intervals: int, numbers_per_interval: int) -> Iterator[slice]:
    """Consecutive slices of the K intervals of at most :data:`BATCH_NUMBERS` numbers each (at least one interval)."""
    width = _batch_width(numbers_per_interval)
    for start in range(0, intervals, width):
        yield slice(start, min(start + width, intervals))


def _chain(a: Generator, x: np.ndarray, steps: int) -> list[np.ndarray]:
    """``[x, T x, …, T^{steps−1} x]`` with ``T = T(h a)``: the values at the start of every RK4 step."""
    out = [x]
    for _ in range(steps - 1):
        out.append(a.step(out[-1]))
    return out


def _derivative_pairing(
    a: Generator, a_t: Generator, x: np.ndarray, q: np.ndarray, h: float, n_states: int
) -> np.ndarray:
    """``S`` (K, P, N, N) with ``q_kᵀ ∂T x_k = Σ_gab G[g, a, b] S[k, g, a, b]`` for every ``B = Σ_g G_g ⊗ diag(d_g)``.

    ``x`` and ``q`` are ``(K, N*M)``: one row per interval k of the batch ``a``.
    ``T(hA) = Σ_{m≤4} (hA)^m / m!``, so ``∂T = Σ_m h^m/m! Σ_{i+j=m−1} A^j B A^i`` and
    ``qᵀ ∂T x = Σ_{i+j≤3} h^{i+j+1}/(i+j+1)! ((Aᵀ)^j q)ᵀ B (A^i x)``. With ``B = G ⊗ I``
    (a control acts on the states cell by cell), ``vᵀ B w = Σ_ab G[a, b] (V Wᵀ)[a, b]``
    for the state-by-cell matrices V, W: one small Gram matrix serves every control; with
    profiles, one per group, ``V diag(d_g) Wᵀ``.
    """
    powers, adjoint_powers = [x], [q]
    for _ in range(3):
        powers.append(a @ powers[-1])
        adjoint_powers.append(a_t @ adjoint_powers[-1])
    coefficient = [h ** (m + 1) / math.factorial(m + 1) for m in range(4)]
    profiles = np.ones((1, x.shape[1] // n_states)) if a.profiles is None else a.profiles
    out = np.zeros((x.shape[0], profiles.shape[0], n_states, n_states))
    for i, power in enumerate(powers):
        weight = cast("np.ndarray", sum(coefficient[i + j] * adjoint_powers[j] for j in range(4 - i)))
        rows, cells = weight.reshape(len(weight), n_states, -1), power.reshape(len(power), n_states, -1)  # (K, N, M)
        for g, d in enumerate(profiles):
            out[:, g] += rows @ (cells if a.profiles is None else cells * d).transpose(0, 2, 1)
    return out


def _rk4_derivatives(
    a: Generator, x: np.ndarray, steps: int, second: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``P x`` and its first (and second) derivatives in the controls, ``P = T(h A(u))^n``.

    ``a`` is a batch of B generators (or one) and ``x`` ``(B, N*M)`` (or ``(N*M,)``). The derivatives of
    ``A`` (or of ``Aᵀ`` when ``a`` is a transpose) in the controls are ``a.along``. Returns
    ``(P x, D, S)`` with ``D[..., c] = ∂_c P x`` and ``S[..., j] = ∂_c ∂_d P x`` for the pairs
    ``c ≤ d`` in ``numpy.triu_indices`` order (None unless ``second``), each with the shape of ``x``
    and one more axis. The Horner form of :meth:`Generator.rk4` is differentiated step by step,
    between the half steps of the diffusion.
    """
    controls = a.directions.shape[0]
    rows, cols = _pairs(controls)
    first = np.zeros((*x.shape, controls))
    both = np.zeros((*x.shape, rows.size)) if second else None
    for _ in range(steps):
        if a.diffusion:  # E T(hA) E: the exact diffusion is linear and does not depend on u
            x, first = a.diffuse_before(x), a.diffuse_before(first)
            both = a.diffuse_before(cast("np.ndarray", both)) if second else None
        z, dz, ddz = x, first, both
        for j in HORNER:
            c = a.h / j
            b_z = np.moveaxis(a.along(z), 0, -1)  # [..., c]: B_c z
            if second:
                b_dz = a.along(dz)  # [c, ..., d] = B_c dz_d
                pairs = np.moveaxis(b_dz[rows, ..., cols] + b_dz[cols, ..., rows], 0, -1)
                ddz = cast("np.ndarray", both) + c * (a @ cast("np.ndarray", ddz) + pairs)
            dz = first + c * (a @ dz + b_z)
            z = x + c * (a @ z)
        x, first, both = z, dz, ddz
        if a.diffusion:
            x, first = a.diffuse_after(x), a.diffuse_after(first)
            both = a.diffuse_after(cast("np.ndarray", both)) if second else None
    return x, first, both
