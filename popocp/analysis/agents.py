"""Monte Carlo of individual robots: the hybrid automaton of the paper's Fig. 1(b), with noise, walls and zones.

Every robot has a discrete state q and a position p in the operating space,
the interval X = [a, b] or the rectangle X = [x0, x1] × [y0, y1]. Within a
control interval the broadcast u is constant. Out of q the robot jumps at the
rate ``λ_q(p) = Σ_j rate(q → j; p)``, ``rate(q → j; p) = Σ_g d_g(p) F_u[g][j, q]``
(eq. (2) with the rate profiles of :mod:`popocp.model`), to j with probability
``rate(q → j; p)/λ_q(p)``. Between jumps it moves with its state's velocity
v_q(p) and, if its state diffuses, with noise: ``dp = v_q dt + sqrt(2 D_q(p)) dW``
(Itô, so that the density obeys ``∂ρ_q/∂t = … + Δ(D_q ρ_q)``).

**Jumps.** Where every rate is uniform (the paper's broadcast) the time to the
next jump is exponential with rate λ_q and the target is drawn from the column
of eq. (2): exact. Where rates have profiles (zones) λ_q(p) changes along the
path, and the jumps are drawn by thinning (Lewis & Shedler 1979): candidate
times at the constant bound ``λ̄_q = Σ_g max(d_g) |F_u[g][q, q]|``, each accepted
with probability ``λ_q(p)/λ̄_q`` at the robot's position p at that time, the
target then drawn from the rates at p (one uniform number decides both). This
is exact given the path at the candidate times. ``max(d_g)`` is 1 for a 0/1
zone indicator and otherwise 1% above the largest value of ``d_g`` on a dense
sample of the domain (:data:`PROFILE_SAMPLES_PER_CELL` points per cell of the
sampling grid below); a robot found where a profile exceeds its bound (a spike
that the sample missed) stops the run with an error rather than be simulated
with a wrong rate.

**Boundaries.** Each axis ends in ``outflow`` walls (a robot that leaves is
removed, as the zero-inflow boundary of eq. (13) removes its mass from the PDE,
and counted as lost), ``reflecting`` walls (zero flux: a robot that drives into
a wall stops at it, sliding along it in the plane, until it moves away; noise
is mirrored at the wall) or is ``periodic`` (a ring; positions wrap).

**Moves, and how exact they are.**

- *Constant velocities, no diffusion*: straight moves, no time step; exact,
  zones included. An outflow move is checked at its end (the domain is convex,
  so a segment with both ends inside stays inside); a reflecting axis clamps the
  move to its wall (each axis separately: the robot stops at the wall and slides
  along it); a periodic axis wraps it modulo the length.
- *Velocities that vary with the position, no diffusion*: RK4 with the user's
  step ``dt`` (the last step before a candidate jump or the interval's end
  shortened) of dp/dt = v_q(p), every stage's position clamped or wrapped as
  above; an outflow wall is checked after every step, so that a curved path that
  leaves does not come back. The thinning runs along the RK4 path, so the only
  error is RK4's, O(dt⁴), except that the step in which a robot reaches or
  leaves a reflecting wall (a kink of its path) is accurate to O(dt²) only.
- *Diffusion* (weak order 1 in dt): time steps ``h = ΔT/⌈ΔT/dt⌉ ≤ dt``. Within
  a step the candidate jumps are drawn as above, and the move to each candidate
  time (or to the step's end), τ ≤ h, is an Euler–Maruyama step
  ``y = p + Δ + sqrt(2 D_q(p) τ) Z``, Z ~ N(0, I), with D at its start (Itô) and Δ
  the straight move or one RK4 step (stages confined as above). Then each axis's
  rule. Outflow: the robot is lost if y is outside, or if its path crossed a wall
  w between the ends p and y inside, which a Brownian bridge does with probability
  ``exp(−(p − w)(y − w)/(D τ))`` (Gobet 2000; without it the loss would be of
  order ½ only). Reflecting: y is folded back by mirror images (the symmetrized
  Euler scheme of Bossy, Gobet & Talay 2004); a state without noise is clamped
  as above. Periodic: y is wrapped. A state with constant v and D moves exactly
  for any dt on a periodic axis, between reflecting walls if v = 0 (the images are
  the exact reflected kernel), and between outflow walls (the bridge is exact
  given the ends) but for the chance, below ``exp(−L²/(4 D h))``, of reaching both
  walls of an axis of length L within one step; jumps drawn at exact positions
  are exact.

A speed factor (the closed loop's disturbances) scales the velocity, not the noise.

Initial states and positions are drawn from the initial densities (eq. (8)):
state and cell from the cell masses on a fine sampling grid (``SAMPLING_CELLS``
cells on an interval, ``PLANE_SAMPLING_CELLS`` per axis in the plane), then
uniformly inside the cell.

**Mass.** The PDE carries the total initial mass ``m = Σ_q ∫ ρ_q(0)`` (1 for a
probability density, the paper's case), the robots are drawn from the densities
normalised to 1: every robot stands for the mass ``m/N`` (:func:`initial_mass`,
the sampling grid's cell averages clipped at 0). Every statistic of the robots
that is compared with the PDE is scaled by m: the empirical J, its standard
error and intervals, the estimates of the other objective terms and the
histograms. A non-positive total mass (no robot to draw) is refused.

The empirical J is m times the mean of ``w_{q_T}(p_T)`` over all robots (lost ones
contribute 0), with Student-t confidence intervals (robots − 1 degrees of freedom). Snapshots
compare histograms of every state's robots (on intervals, or rectangles in
the plane) with the PDE density of the fine grid averaged over the same bins.
"""

from __future__ import annotations

import functools
import math
import numbers
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from popocp.discretize.grid import Grid, PlaneGrid
from popocp.errors import SpecError, quote, whole_number
from popocp.model import Field, Profile
from popocp.optimize.result import SNAPSHOT_FRACTIONS, Result, problem_and_controls
from popocp.optimize.solve import evaluate, reduced_problem
from popocp.spec.limits import (
    MAX_CHUNKS,
    MAX_HISTOGRAM_BINS,
    MAX_RK4_STEPS,
    MAX_ROBOT_STEPS,
    MAX_ROBOTS,
    MAX_SPLIT_ROBOTS,
)
from popocp.spec.problem import Problem, grid_label

#: Cells of the grid the initial positions are sampled from, on an interval.
SAMPLING_CELLS = 100_000

#: Cells per axis of the grid the initial positions are sampled from, in the plane.
PLANE_SAMPLING_CELLS = 512

#: Columns of the plane's sampling grid whose cell averages are computed at once (bounds the memory).
SAMPLING_STRIP = 32

#: Points per cell (per axis) of the sampling grid that a rate profile's largest value is taken on (edges, centres).
PROFILE_SAMPLES_PER_CELL = 2

#: Robots whose jump targets are drawn at once where rates depend on the position (bounds the memory).
TARGET_CHUNK = 65_536

#: Most robots of one chunk of :func:`simulate` (its default ``chunk``). A chunk holds about 30 bytes per robot
#: (state, position, alive flag, terminal value; 8 more per axis in the plane and per running weight) and the
#: temporaries of a move: a chunk of 10⁶ robots of the paper's problem peaked at 92 MB of allocations
#: (tracemalloc), beyond the problem itself. Runs of up to this many robots are one chunk, drawn from
#: ``default_rng(seed)`` as before chunks existed.
CHUNK_ROBOTS = 1_000_000

#: The bound of a profile that is not a 0/1 indicator: its largest sampled value times 1 + this (sampling error).
PROFILE_MARGIN = 0.01

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from popocp.optimize.reduced import ReducedProblem
    from popocp.spec.expressions import Expression
    from popocp.studies.executor import Executor, TaskError

#: Velocity field of one state: ``(m, D)`` positions → ``(m, D)`` velocities.
_Field = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Snapshot:
    """Histograms of the robots against the PDE density at one time.

    Attributes
    ----------
    t
        Time of the snapshot.
    histogram
        Robots of each state per bin, divided by the bin's length (interval) or
        area (plane) and by the number of robots, times the total initial mass
        (:func:`initial_mass`): ``(N, bins)`` on an interval,
        ``(N, bins_x, bins_y)`` in the plane (``histogram[i, a, b]`` is the bin
        ``[x_a, x_{a+1}] × [y_b, y_{b+1}]``).
    density
        The PDE density of the fine grid averaged over the same bins, same shape.
    l1
        ``(N,)``: ∫ |histogram − density| over the domain, per state.
    """

    t: float
    histogram: np.ndarray
    density: np.ndarray
    l1: np.ndarray


@dataclass(frozen=True)
class AgentSimulation:
    """Outcome of a Monte Carlo run.

    Attributes
    ----------
    problem, robots, seed
        What was simulated: the problem, the number of robots and the seed (an integer or a SeedSequence).
    J_mc, standard_error
        Mean terminal weight of the robots times the total initial mass ``mass``, and its standard error.
    J, J_fine
        J of the same controls from the PDE on the spec's grid and on the grid
        ``fine_factor`` times finer per axis (``fine_cells`` cells in all).
    lost
        Robots that left the domain (through an outflow wall).
    bin_edges
        Edges of the snapshot bins: an array on an interval, ``(x_edges, y_edges)`` in the plane.
    snapshots
        Histograms against the PDE at the snapshot times (see :class:`Snapshot`).
    exact, dt, scheme
        Whether the run was exact (constant velocities, no diffusion), else the time step and how positions
        were integrated (``RK4``, or ``Euler–Maruyama`` where a state diffuses; :attr:`Motion.scheme`).
    final_states
        ``(robots,)`` final state index of every robot, −1 for a lost one; None for a run of several chunks
        (the chunks return statistics, not robots).
    terms
        The robots' estimate of every objective term beyond the terminal weights, against the fine PDE's
        (:class:`_TermEstimates`); empty for the paper's objective.
    final_positions
        Final positions: ``(robots,)`` on an interval, ``(robots, 2)`` in the
        plane (a lost robot is where it was found outside the domain, or where
        the step ended in which its noisy path crossed an outflow wall); None for a run of several chunks.
    chunks
        How many chunks the robots were simulated in (:func:`simulate`).
    mass
        The total initial mass m of the PDE's densities (:func:`initial_mass`): each robot stands for ``m/N``,
        and ``J_mc``, ``standard_error``, ``terms`` and the histograms are scaled by it.
    """

    problem: Problem
    robots: int
    seed: int | np.random.SeedSequence
    J_mc: float
    standard_error: float
    J: float
    J_fine: float
    fine_cells: int
    lost: int
    bin_edges: np.ndarray | tuple[np.ndarray, np.ndarray]
    snapshots: tuple[Snapshot, ...]
    wall_time_s: float
    exact: bool
    dt: float | None = None
    scheme: str = "exact"
    final_states: np.ndarray | None = field(repr=False, default=None)
    final_positions: np.ndarray | None = field(repr=False, default=None)
    terms: tuple[dict[str, Any], ...] = ()
    chunks: int = 1
    mass: float = 1.0

    def confidence_interval(self, level: float = 0.95) -> tuple[float, float]:
        """Confidence interval of the empirical J at ``level`` (Student's t, ``robots − 1`` degrees of freedom).

        Raises
        ------
        ValueError
            For a ``level`` that is not a number between 0 and 1.
        """
        if not (isinstance(level, numbers.Real) and 0 < level < 1):
            raise ValueError(f"the level must be a number between 0 and 1, e.g. 0.95 (got {quote(level)})")
        return student_interval(self.J_mc, self.standard_error, self.robots, level)

    def summary(self) -> dict[str, Any]:
        """The content of ``simulate.json``."""
        low95, high95 = self.confidence_interval(0.95)
        low99, high99 = self.confidence_interval(0.99)
        return {
            "robots": self.robots,
            "seed": _seed_json(self.seed),
            "chunks": self.chunks,
            "initial_mass": self.mass,
            "exact": self.exact,
            "dt": self.dt,
            "scheme": self.scheme,
            "J_mc": self.J_mc,
            "standard_error": self.standard_error,
            "ci95": [low95, high95],
            "ci99": [low99, high99],
            "J_pde": self.J,
            "J_fine": self.J_fine,
            "fine_cells": self.fine_cells,
            "J_fine_in_ci95": bool(low95 <= self.J_fine <= high95),
            "J_fine_in_ci99": bool(low99 <= self.J_fine <= high99),
            "lost_robots": self.lost,
            "lost_fraction": self.lost / self.robots,
            **({"terms": list(self.terms)} if self.terms else {}),
            "wall_time_s": self.wall_time_s,
            "snapshots": [{"t": s.t, "l1": dict(zip(self.problem.state_names, s.l1.tolist()))} for s in self.snapshots],
        }

    def text(self) -> str:
        """A readable summary."""
        low, high = self.confidence_interval(0.95)
        low99, high99 = self.confidence_interval(0.99)
        scheme = "exact" if self.exact else f"{self.scheme} dt = {self.dt}"
        lines = [
            (
                f"robots       {self.robots:,} (seed {_seed_text(self.seed)}, {scheme}"
                + (f", {self.chunks} chunks)" if self.chunks > 1 else ")")
            ),
            (
                f"J (robots)   {self.J_mc:.6f} ± {(high - low) / 2:.6f}  (95%: [{low:.6f}, {high:.6f}], "
                f"99%: [{low99:.6f}, {high99:.6f}])"
            ),
            (
                f"J (PDE)      {self.J:.6f} on the solve grid, J_fine {self.J_fine:.6f} ({self.fine_grid_label} cells)"
                f" {'inside' if low99 <= self.J_fine <= high99 else 'OUTSIDE'} the 99% interval"
            ),
            f"lost         {self.lost} robots left the domain ({self.lost / self.robots:.2e})",
            *(
                []
                if self.mass == 1.0
                else [
                    (
                        f"mass         the initial densities integrate to {self.mass:.6g}: "
                        f"each robot carries {self.mass / self.robots:.3g}"
                    )
                ]
            ),
            f"wall time    {self.wall_time_s:.2f} s",
            "L1(histogram − density) per snapshot: "
            + "; ".join(
                f"t = {s.t:.2f} h: " + ", ".join(f"{n} {v:.4f}" for n, v in zip(self.problem.state_names, s.l1))
                for s in self.snapshots
            ),
        ]
        if self.terms:
            lines[1] = lines[1].replace("J (robots)  ", "J (robots)   the terminal weights only:", 1)
            lines[2] = (
                f"J (PDE)      {self.J:.6f} on the solve grid, J_fine {self.J_fine:.6f} "
                f"({self.fine_grid_label} cells), every term"
            )
            for row in self.terms:
                error = row["standard_error"]
                spread = "" if error is None else f" ± {self._half_width(error):.6f} (95%)"
                plug = "" if error is not None else " (the histogram's plug-in value, biased)"
                lines.append(
                    f"{row['term']:<16} robots {row['robots']:.6f}{spread}{plug}, fine PDE {row['pde_fine']:.6f}"
                )
        return "\n".join(lines)

    def _half_width(self, standard_error: float, level: float = 0.95) -> float:
        """Half the width of the ``level`` interval of a mean over the robots with this ``standard_error``."""
        low, high = student_interval(0.0, standard_error, self.robots, level)
        return (high - low) / 2

    @property
    def fine_grid_label(self) -> str:
        """The fine grid's cells per axis, e.g. ``800`` or ``128×128``."""
        return grid_label(self.problem.discretization.fine_shape)

    def plot(self) -> Figure:
        """Histograms against the PDE density at the snapshot times (like the paper's Figs. 4-5).

        On an interval, one panel per state with the histograms (filled) over
        the PDE densities (lines). In the plane, one row per snapshot time and,
        for every state, the histogram and the PDE density side by side as
        heatmaps on one colour scale per state. Drawn by
        :func:`popocp.plotting.robots.plot_robots`.
        """
        from popocp.plotting.robots import plot_robots

        return plot_robots(self)


def _seed_json(seed: int | np.random.SeedSequence) -> int | dict[str, Any]:
    """The seed as JSON: the integer, or a SeedSequence's entropy and spawn key."""
    if isinstance(seed, np.random.SeedSequence):
        return {"entropy": seed.entropy, "spawn_key": list(seed.spawn_key)}
    return int(seed)


def _seed_text(seed: int | np.random.SeedSequence) -> str:
    """The seed in one line."""
    if isinstance(seed, np.random.SeedSequence):
        return f"SeedSequence({seed.entropy}, spawn_key={tuple(seed.spawn_key)})"
    return str(seed)


def simulate(
    source: Result | Problem,
    controls: np.ndarray | None = None,
    robots: int = 100_000,
    seed: int | np.random.SeedSequence = 0,
    dt: float | None = None,
    bins: int | Sequence[int] | None = None,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    dashboard: bool = False,
    chunk: int | None = None,
    announce: Callable[[str], None] | None = None,
) -> AgentSimulation:
    """Simulate individual robots under a piecewise-constant control.

    The robots are split into chunks of at most ``chunk`` robots (:data:`CHUNK_ROBOTS`), which run one after
    the other in this process or on Dask workers (:class:`~popocp.studies.executor.Executor`). Each chunk
    returns sufficient statistics, not robots: the count, mean and sum of squared deviations of its terminal
    values (combined by Chan, Golub & LeVeque's pairwise formula), its lost robots and the integer counts of
    its histograms (summed). The numbers depend on ``robots``, ``seed`` and ``chunk`` only, not on where the
    chunks run; a run of one chunk draws from ``default_rng(seed)`` itself.

    Parameters
    ----------
    source
        A :class:`~popocp.Result` (its controls are used), or a Problem with ``controls``.
    controls
        ``(K, C)`` controls (with a Problem).
    robots
        Number of robots N (more than one chunk: up to :data:`~popocp.spec.limits.MAX_SPLIT_ROBOTS`).
    seed
        Seed of :func:`numpy.random.default_rng`, an integer >= 0 or a :class:`numpy.random.SeedSequence`; the
        run is reproducible from it. With several chunks, chunk i draws from the i-th child of
        ``SeedSequence(seed)`` (``SeedSequence(seed).spawn(n)[i]``; a given SeedSequence is not changed).
    dt
        The time step of the positions (required then; unused otherwise): of RK4 when a velocity depends on
        the position, of Euler–Maruyama when a state diffuses (module docstring).
    bins
        Histogram bins per axis: one count (the same on every axis) or, in the
        plane, a pair ``(bins_x, bins_y)``; at most :data:`~popocp.spec.limits.MAX_HISTOGRAM_BINS` bins in all.
        Default: the spec's grid.
    workers, scheduler
        Where the chunks run: ``workers`` local Dask worker processes, or the Dask scheduler at the address
        ``scheduler``. Default: one after the other in this process. A run of one chunk always runs here
        (``announce`` says so when workers or a scheduler were asked for).
    dashboard
        Whether a local cluster serves Dask's dashboard (on 127.0.0.1 only).
    chunk
        Most robots of one chunk, from 1 to :data:`~popocp.spec.limits.MAX_ROBOTS` (default
        :data:`CHUNK_ROBOTS`).
    announce
        Called with one line where the chunks run on Dask: the workers and the dashboard's link.

    Returns
    -------
    AgentSimulation
        With several chunks its ``final_states`` and ``final_positions`` are None (the robots are not kept).

    Raises
    ------
    TypeError
        If ``source`` is neither a Result nor a Problem; for ``robots``, ``seed`` or ``chunk`` of the wrong type
        (:func:`check_arguments`).
    ValueError
        Without controls, for ``bins`` that are not whole numbers >= 1 or more than
        :data:`~popocp.spec.limits.MAX_HISTOGRAM_BINS` in all, or for ``robots``, ``seed``, ``dt`` or ``chunk``
        that :func:`check_arguments` refuses.
    SpecError
        If an initial density's cell averages on the sampling grid are not finite or their total mass is not
        positive (:func:`initial_mass`), or a rate profile or a
        diffusion is negative or not finite, or a profile exceeds its bound where a robot is (:class:`Zones`);
        for bad ``workers`` or ``scheduler`` (:func:`~popocp.studies.executor.check_workers`); with several
        chunks, these name the chunk.
    RuntimeError
        Naming the chunk, for any other error raised in a chunk of a run of several chunks.
    """
    clock = time.perf_counter()
    problem, controls = problem_and_controls(source, controls, "simulate()")
    chunk = CHUNK_ROBOTS if chunk is None else chunk
    check_arguments(problem, robots, seed, dt, chunk)
    edges = _bin_edges(problem, bins)
    mass = initial_mass(problem)
    sizes = chunk_sizes(robots, chunk)
    if len(sizes) > 1:
        from popocp.studies.executor import Executor, check_workers

        workers = check_workers(1 if workers is None and scheduler is None else workers, scheduler, source="simulate")
        if workers is not None:  # a local worker per chunk at most
            workers = min(workers, len(sizes))
    motion = robot_motion(problem, dt, robots)
    if len(sizes) == 1:
        if announce is not None and (scheduler is not None or (workers or 1) > 1 or dashboard):
            announce(f"{robots:,} robots are one chunk (at most {chunk:,}): they run in this process, not on Dask")
        total = _run_chunk(problem, controls, robots, seed, motion, edges, keep=True)
    else:
        total = _run_chunks(
            problem,
            controls,
            sizes,
            chunk_seeds(seed, len(sizes)),
            motion,
            edges,
            Executor(workers, scheduler, announce, dashboard=dashboard),
        )
    fine = reduced_problem(problem, cells=problem.discretization.fine_shape)
    fine_states = fine.forward(controls)
    snapshot_index = _snapshot_index(problem)
    snapshots = tuple(
        _snapshot(k * problem.interval, counts, edges, fine, fine_states[k], robots, mass)
        for k, counts in zip(snapshot_index, total.snapshots)
    )
    terms = (
        ()
        if total.counts is None
        else _TermEstimates(problem, 0).summary(fine, fine_states, total.per_robot, total.counts, robots, mass)
    )
    coarse = evaluate(problem, controls)
    J_fine = fine.objective.terminal_value(fine_states[-1])
    if fine.objective.running:
        J_fine += fine.objective.running_value(fine_states)
    positions = total.final_positions
    return AgentSimulation(
        problem=problem,
        robots=robots,
        seed=seed,
        J_mc=mass * total.values.mean,
        standard_error=mass * total.values.standard_error,
        J=coarse.J,
        J_fine=J_fine,
        fine_cells=fine.discretization.grid.size,
        lost=total.lost,
        bin_edges=edges[0] if problem.dimension == 1 else cast("tuple[np.ndarray, np.ndarray]", edges),
        snapshots=snapshots,
        wall_time_s=time.perf_counter() - clock,
        exact=motion.exact,
        dt=motion.dt,
        terms=terms,
        scheme=motion.scheme,
        final_states=total.final_states,
        final_positions=None if positions is None else positions[:, 0] if problem.dimension == 1 else positions,
        chunks=len(sizes),
        mass=mass,
    )


def chunk_sizes(robots: int, chunk: int = CHUNK_ROBOTS) -> list[int]:
    """The robots of every chunk: ``⌈robots/chunk⌉`` chunks as equal as can be (the first ones one larger).

    Examples
    --------
    >>> chunk_sizes(10, 4)
    [4, 3, 3]
    """
    n = -(-robots // chunk)
    base, extra = divmod(robots, n)
    return [base + 1] * extra + [base] * (n - extra)


def chunk_seeds(seed: int | np.random.SeedSequence, n: int) -> list[np.random.SeedSequence]:
    """The seeds of n chunks: the children of ``SeedSequence(seed)``, ``SeedSequence(seed).spawn(n)``.

    A given SeedSequence is not spawned from (that would change it): its children are built from its
    entropy and spawn key, as the first n of its own :meth:`~numpy.random.SeedSequence.spawn` would be.
    """
    base = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return [
        np.random.SeedSequence(base.entropy, spawn_key=(*base.spawn_key, i), pool_size=base.pool_size) for i in range(n)
    ]


def _snapshot_index(problem: Problem) -> list[int]:
    """The interval boundaries k of the snapshots (:data:`~popocp.optimize.result.SNAPSHOT_FRACTIONS` of K)."""
    return sorted({round(f * problem.intervals) for f in SNAPSHOT_FRACTIONS})


def student_interval(mean: float, standard_error: float, count: int, level: float = 0.95) -> tuple[float, float]:
    """``mean ± t·standard_error``: the two-sided ``level`` interval of a mean of ``count`` values.

    ``t`` is the ``(1 + level)/2`` quantile of Student's t with ``count − 1`` degrees of freedom (2.571 for 95%
    and 6 values; 1.960 in the limit), so that the interval holds for few values too, if they are normal.

    Parameters
    ----------
    mean, standard_error
        The mean and ``s/sqrt(count)``, s the sample standard deviation (ddof 1).
    count
        How many values; for fewer than two the interval is ``(mean, mean)`` (no spread to measure).
    level
        The confidence level, between 0 and 1.

    Returns
    -------
    tuple of float
        ``(low, high)``.
    """
    if count < 2:
        return mean, mean
    from scipy.special import stdtrit  # here: scipy is slow to import, and few runs need it

    half = float(stdtrit(count - 1, 0.5 + level / 2)) * standard_error
    return mean - half, mean + half


@dataclass(frozen=True)
class _Moments:
    """Count, mean and sum of squared deviations (M2) of some values, combined exactly (Chan et al. 1979)."""

    count: int
    mean: float
    m2: float

    @classmethod
    def of(cls, values: np.ndarray) -> _Moments:
        """Of an array (the mean and M2 as :meth:`numpy.ndarray.std` computes them)."""
        mean = values.mean()
        return cls(int(values.size), float(mean), float(np.sum((values - mean) ** 2)))

    def __add__(self, other: _Moments) -> _Moments:
        """The moments of both sets of values together (Chan, Golub & LeVeque's pairwise update)."""
        count = self.count + other.count
        delta = other.mean - self.mean
        return _Moments(
            count,
            self.mean + delta * (other.count / count),
            self.m2 + other.m2 + delta * delta * (self.count * other.count / count),
        )

    @property
    def standard_error(self) -> float:
        """``s/sqrt(n)``, s the sample standard deviation (ddof 1); 0 for one value."""
        return float(np.sqrt(self.m2 / (self.count - 1)) / np.sqrt(self.count)) if self.count > 1 else 0.0


@dataclass(frozen=True)
class _ChunkStatistics:
    """What one chunk of robots returns (:func:`simulate`): sufficient statistics, summed by ``+``.

    Attributes
    ----------
    values
        The moments of the robots' terminal values.
    lost
        Robots that left the domain.
    snapshots
        At every snapshot time, the integer robots of every state per bin, ``(N, *bins)``.
    per_robot, counts
        The running weights' per-robot sums (moments; None without running weights), and at every interval
        boundary whose target terms need it, the integer robots per state and cell of the solve grid,
        ``{k: (N*M,)}``; both None for the paper's objective (:class:`_TermEstimates`).
    final_states, final_positions
        The robots themselves, only for a run of one chunk (else None).
    """

    values: _Moments
    lost: int
    snapshots: tuple[np.ndarray, ...]
    per_robot: _Moments | None = None
    counts: dict[int, np.ndarray] | None = None
    final_states: np.ndarray | None = None
    final_positions: np.ndarray | None = None

    def __add__(self, other: _ChunkStatistics) -> _ChunkStatistics:
        """Both chunks together (without robots)."""
        return _ChunkStatistics(
            self.values + other.values,
            self.lost + other.lost,
            tuple(a + b for a, b in zip(self.snapshots, other.snapshots)),
            # the chunks of one simulation have the same statistics
            None if self.per_robot is None else self.per_robot + cast("_Moments", other.per_robot),
            None
            if self.counts is None
            else {k: c + cast("dict[int, np.ndarray]", other.counts)[k] for k, c in self.counts.items()},
        )


def _run_chunk(
    problem: Problem,
    controls: np.ndarray,
    robots: int,
    seed: int | np.random.SeedSequence,
    motion: Motion,
    edges: tuple[np.ndarray, ...],
    keep: bool = False,
) -> _ChunkStatistics:
    """Simulate one chunk of robots from ``default_rng(seed)``; with ``keep`` also return the robots."""
    rng = np.random.default_rng(seed)
    state, positions = initial_robots(problem, robots, rng)
    coordinates = list(positions.T)  # views: one array per axis
    alive = np.ones(robots, dtype=bool)
    snapshot_index = _snapshot_index(problem)
    snapshots = []
    terms = _TermEstimates(problem, robots) if problem.objective.beyond_terminal_weights else None
    if terms is not None:
        terms.record(0, state, coordinates, alive)
    for k, u in enumerate(controls):
        rates = problem.model.switching_matrix(u)  # (P, N, N): F_u(u) of eq. (2) per profile group
        advance(state, coordinates, alive, rates, motion, problem, rng)
        if terms is not None:
            terms.record(k + 1, state, coordinates, alive)
        if k + 1 in snapshot_index:
            snapshots.append(_snapshot_counts(state, coordinates, alive, edges, problem.model.n_states))
    values = problem.objective.of_robots(state, coordinates, alive)
    return _ChunkStatistics(
        values=_Moments.of(values),
        lost=int(robots - alive.sum()),
        snapshots=tuple(snapshots),
        per_robot=None if terms is None or not terms.weights else _Moments.of(terms.per_robot),
        counts=None if terms is None else terms.counts,
        final_states=np.where(alive, state, -1) if keep else None,
        final_positions=positions if keep else None,
    )


def _chunk_task(task: dict[str, Any], problem: Problem | None = None, motion: Motion | None = None) -> _ChunkStatistics:
    """One chunk of :func:`simulate` from plain data (the spec's dict and source, the controls, the seed).

    In a worker the problem and its motion are rebuilt from the spec (:func:`~popocp.spec.problem.build_problem`);
    in this process they are given.
    """
    if problem is None:
        from popocp.spec.problem import build_problem

        problem = build_problem(task["data"], task["source"])
        motion = robot_motion(problem, task["dt"], task["robots"])
    return _run_chunk(
        problem,
        np.asarray(task["controls"], dtype=float),
        task["robots"],
        task["seed"],
        cast("Motion", motion),  # given with the problem
        task["edges"],
    )


def _run_chunks(
    problem: Problem,
    controls: np.ndarray,
    sizes: Sequence[int],
    seeds: Sequence[np.random.SeedSequence],
    motion: Motion,
    edges: tuple[np.ndarray, ...],
    executor: Executor,
) -> _ChunkStatistics:
    """Run the chunks on an :class:`~popocp.studies.executor.Executor` and add them up in chunk order.

    The chunks are added in their order whatever order they finish in, so that the floating-point sums do
    not depend on the workers; a finished chunk waits only for the ones before it.
    """
    from popocp.studies.executor import TaskError

    tasks = [
        {
            "data": problem.data,
            "source": problem.source,
            "controls": np.asarray(controls, dtype=float),
            "robots": size,
            "seed": s,
            "dt": motion.dt,
            "edges": edges,
        }
        for size, s in zip(sizes, seeds)
    ]
    pending: dict[int, _ChunkStatistics] = {}
    total, added = None, 0
    with executor:
        function = _chunk_task if executor.parallel else functools.partial(_chunk_task, problem=problem, motion=motion)
        for index, value in executor.map(function, tasks, progress="robot chunks"):
            if isinstance(value, TaskError):
                raise _chunk_failure(value, index, sizes, problem.source)
            pending[index] = value
            while added in pending:
                part = pending.pop(added)
                total = part if total is None else total + part
                added += 1
    return cast("_ChunkStatistics", total)  # at least one chunk


def _chunk_failure(error: TaskError, index: int, sizes: Sequence[int], source: str) -> Exception:
    """The exception for a chunk that raised ``error``: a SpecError stays one (bad input), else a RuntimeError."""
    where = f"robot chunk {index + 1} of {len(sizes)} ({sizes[index]:,} robots)"
    if error.kind == "SpecError":
        return SpecError(f"{where}: {error.message.removeprefix(f'{source}: ')}", source=source)
    return RuntimeError(f"{where} failed: {error}")


@dataclass(frozen=True)
class Zones:
    """Where the rates apply: the profile ``d_g`` of every rate group and the bound that thinning draws with.

    Attributes
    ----------
    profiles
        :attr:`popocp.model.PopulationModel.profiles`: per group, its :class:`~popocp.model.Profile` (None: d = 1).
    bounds
        ``(P,)``: ``max(d_g)`` of the module docstring, ``λ̄_q = Σ_g bounds[g] |F_u[g][q, q]|``.
    source
        The spec file, for the error messages.
    """

    profiles: tuple[Profile | None, ...]
    bounds: np.ndarray
    source: str = "<spec>"

    @classmethod
    def of(cls, problem: Problem) -> Zones | None:
        """The zones of a problem's model, None where every rate is uniform.

        Raises
        ------
        SpecError
            If a profile is negative or not finite on the sample of the domain.
        """
        model = problem.model
        if model.uniform:
            return None
        points = _dense_sample(problem)
        bounds = []
        for profile in model.profiles:
            if profile is None:
                bounds.append(1.0)
                continue
            values = _values(profile.function, points)
            bad = ~(np.isfinite(values) & (values >= 0))
            if np.any(bad):
                raise SpecError(
                    f"the rate profile {quote(profile.label)} must be finite and >= 0 on the domain "
                    f"(it is {values[bad][0]:g} at a point)",
                    source=problem.source,
                )
            indicator = bool(np.all((values == 0) | (values == 1)))
            bounds.append(1.0 if indicator else float(np.max(values)) * (1 + PROFILE_MARGIN))
        return cls(model.profiles, np.array(bounds), problem.source)

    def at(self, coordinates: Sequence[np.ndarray]) -> np.ndarray:
        """``(P, m)``: every ``d_g`` at the points (one array per axis).

        Raises
        ------
        SpecError
            Where a profile is negative, not finite or above its bound (then thinning would be wrong).
        """
        values = np.ones((len(self.profiles), coordinates[0].size))
        for g, (profile, bound) in enumerate(zip(self.profiles, self.bounds)):
            if profile is None:
                continue
            values[g] = _values(profile.function, coordinates)
            bad = ~((values[g] >= 0) & (values[g] <= bound))  # also NaN
            if np.any(bad):
                k = int(np.flatnonzero(bad)[0])
                point = ", ".join(f"{float(c[k]):.9g}" for c in coordinates)
                raise SpecError(
                    f"the rate profile {quote(profile.label)} is {values[g, k]:.6g} at ({point}), outside "
                    f"[0, {bound:.6g}], the bound its jumps are drawn with (from a dense sample of the "
                    f"domain): a spike narrower than the sample's spacing cannot be simulated exactly",
                    source=self.source,
                )
        return values


@dataclass(frozen=True)
class Motion:
    """How robots move between jumps, and where their rates apply (see the module docstring).

    Attributes
    ----------
    domain, boundaries
        The domain's ends and every axis's boundary type (:data:`popocp.model.BOUNDARIES`).
    speeds
        Per axis, the ``(N,)`` speeds of the states when every velocity is constant (straight moves), else None.
    fields
        Per state, its velocity as a function of ``(m, D)`` positions (RK4 moves), when ``speeds`` is None.
    diffusions
        Per state, ``D_q`` as a function of the coordinates (None: no noise); empty when no state diffuses.
    dt
        The time step (RK4, or Euler–Maruyama with diffusion); None for exact moves.
    zones
        The rate profiles (:class:`Zones`), None where every rate is uniform.
    source
        The spec file, for the error messages.
    """

    domain: tuple[tuple[float, float], ...]
    boundaries: tuple[str, ...]
    speeds: tuple[np.ndarray, ...] | None = None
    fields: tuple[_Field, ...] = ()
    diffusions: tuple[Field | None, ...] = ()
    dt: float | None = None
    zones: Zones | None = None
    source: str = "<spec>"

    @property
    def exact(self) -> bool:
        """Whether the moves are exact: every velocity is constant and no state diffuses."""
        return self.speeds is not None and not self.diffusions

    @property
    def scheme(self) -> str:
        """How positions are integrated: ``exact``, ``RK4`` or ``Euler–Maruyama``."""
        return "exact" if self.exact else "Euler–Maruyama" if self.diffusions else "RK4"

    def scaled(self, factors: Sequence[float]) -> Motion:
        """The motion with state q's velocity (not its noise) multiplied by ``factors[q]``."""
        if self.speeds is not None:
            return replace(self, speeds=tuple(speed * np.asarray(factors, dtype=float) for speed in self.speeds))
        return replace(self, fields=tuple(_times(field, float(f)) for field, f in zip(self.fields, factors)))

    def confine(self, points: np.ndarray, mirror: bool = False) -> np.ndarray:
        """``(m, D)`` positions put on the domain by every axis's rule (the array itself if every axis is outflow).

        A reflecting axis clamps to its walls, or with ``mirror`` folds by mirror images (noise); a periodic axis
        wraps modulo its length; an outflow axis leaves the positions as they are.
        """
        if all(rule == "outflow" for rule in self.boundaries):
            return points
        return np.stack(
            [
                _onto(points[:, a], low, high, rule, mirror)
                for a, ((low, high), rule) in enumerate(zip(self.domain, self.boundaries))
            ],
            axis=1,
        )

    def move(
        self,
        start: list[np.ndarray],
        q: np.ndarray,
        duration: np.ndarray,
        rng: np.random.Generator,
        speed: np.ndarray | None = None,
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """Move robots in states ``q`` for ``duration`` from ``start`` (one array per axis).

        ``speed`` (per robot) scales the velocity: moving at ``s v(p)`` for τ ends where moving at ``v(p)`` for
        ``s τ`` does; the noise runs for τ. With diffusion ``duration`` is at most one step (:func:`advance`).

        Returns
        -------
        positions, escaped
            The positions (one array per axis; an escaped robot's is where it was found outside, or where its
            step ended when its path crossed an outflow wall in between), and which robots left the domain.
        """
        drift = duration if speed is None else duration * speed
        if self.diffusions:
            points, crossed = self._diffuse(np.stack(start, axis=1), q, duration, drift, rng)
            moved = list(points.T)
            return moved, ~inside(moved, self.domain) | crossed
        if self.speeds is not None:
            moved = [
                _onto(p + s[q] * drift, low, high, rule)
                for p, s, (low, high), rule in zip(start, self.speeds, self.domain, self.boundaries)
            ]
        else:
            dt = cast("float", self.dt)  # set for velocity fields
            moved = list(_rk4(np.stack(start, axis=1), q, drift, self.fields, dt, self.confine, self.domain).T)
        return moved, ~inside(moved, self.domain)

    def _diffuse(
        self, points: np.ndarray, q: np.ndarray, duration: np.ndarray, drift: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """One Euler–Maruyama step per robot (module docstring): the ends ``(m, D)`` and the bridge crossings."""
        end = np.empty_like(points)
        crossed = np.zeros(points.shape[0], dtype=bool)
        for i, diffusion in enumerate(self.diffusions):
            mine = np.flatnonzero(q == i)
            if not mine.size:
                continue
            p = points[mine]
            if self.speeds is not None:
                y = p + np.array([speed[i] for speed in self.speeds]) * drift[mine, None]
            else:
                y = _rk4_step(p, drift[mine], self.fields[i], self.confine)
            if diffusion is None:
                end[mine] = self.confine(y)
                continue
            d = _values(diffusion, p.T)
            bad = ~(np.isfinite(d) & (d >= 0))
            if np.any(bad):
                k = int(np.flatnonzero(bad)[0])
                point = ", ".join(f"{float(c):.9g}" for c in p[k])
                raise SpecError(
                    f"the diffusion of state {i + 1} is {d[k]:.6g} at ({point}): it must be finite and >= 0",
                    source=self.source,
                )
            variance = d * duration[mine]  # D_q(p) τ: half the variance per axis
            y = y + np.sqrt(2 * variance)[:, None] * rng.standard_normal(p.shape)
            crossed[mine] = self._bridge_crossed(p, y, variance, rng)
            end[mine] = self.confine(y, mirror=True)
        return end, crossed

    def _bridge_crossed(
        self, start: np.ndarray, end: np.ndarray, variance: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """Robots whose Brownian bridge from ``start`` to ``end`` crossed an outflow wall (``variance``: D τ).

        For a wall w of an outflow axis the bridge of variance ``2 D τ`` per axis from x to y crosses it with
        probability ``exp(−(x − w)(y − w)/(D τ))`` (1 if an end is on the wall or beyond, 0 without noise); the
        axes and walls are taken as independent.
        """
        outflow = [a for a, rule in enumerate(self.boundaries) if rule == "outflow"]
        if not outflow:
            return np.zeros(start.shape[0], dtype=bool)
        survive = np.ones(start.shape[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            for a in outflow:
                for wall in self.domain[a]:
                    gap = (start[:, a] - wall) * (end[:, a] - wall)
                    survive *= np.where(variance > 0, np.where(gap > 0, -np.expm1(-gap / variance), 0.0), 1.0)
        return rng.random(start.shape[0]) >= survive


class _TermEstimates:
    """The robots' estimate of every objective term beyond the terminal weights (issue #16).

    - running weights ``(1/T) ∫∫ q ρ``: the mean over robots of ``Σ_k c_k q_{q_k}(p_k)`` (the trapezoid rule
      of :meth:`DiscreteObjective.time_weights` on the interval boundaries), with its standard error;
    - target terms: the plug-in value of the robots' histogram on the solve grid, stacked like the PDE's
      cell averages. It is biased (the histogram's sampling variance adds ``Σ_j p_j (1 − p_j)/(n |cell_j|)``
      to the squared error), so no interval is given.

    One instance records one chunk of robots: the per-robot sums and the integer histograms (:attr:`counts`).
    :meth:`summary` takes them added over every chunk, so that the plug-in values are those of the histogram
    of all the robots.
    """

    def __init__(self, problem: Problem, robots: int):
        from popocp.optimize.objective import RunningWeight, TerminalWeight

        self.problem, self.robots = problem, robots
        self.grid = problem.grid()
        disc = problem.discretize()
        objective = problem.objective
        self.weights = [TerminalWeight(t.weights) for t in objective.running if isinstance(t, RunningWeight)]
        self.running_targets = [t.on(disc) for t in objective.running if not isinstance(t, RunningWeight)]
        self.terminal_targets = [t.on(disc) for t in objective.terminal if not isinstance(t, TerminalWeight)]
        self.per_robot = np.zeros(robots)
        self.counts: dict[int, np.ndarray] = {}

    def record(self, k: int, state: np.ndarray, coordinates: list[np.ndarray], alive: np.ndarray) -> None:
        """Add boundary k's share (k = 0 … K); at k = K also the terminal targets."""
        from popocp.optimize.objective import DiscreteObjective

        intervals = self.problem.intervals
        weight = DiscreteObjective.time_weight(k, intervals)
        for term in self.weights:
            self.per_robot += weight * term.of_robots(state, coordinates, alive)
        if self.running_targets or (k == intervals and self.terminal_targets):
            self.counts[k] = self.histogram(state, coordinates, alive)

    def histogram(self, state: np.ndarray, coordinates: list[np.ndarray], alive: np.ndarray) -> np.ndarray:
        """The living robots per state and cell of the solve grid (integers), stacked like the PDE's ``(N*M,)``."""
        size = self.grid.size
        cells = bin_index([c[alive] for c in coordinates], tuple(axis.edges for axis in self.grid.axes))
        return np.bincount(state[alive] * size + cells, minlength=self.problem.model.n_states * size)

    def plugins(self, counts: dict[int, np.ndarray], robots: int, mass: float) -> tuple[float, float]:
        """The plug-in values of the running and the terminal target terms from the histograms ``counts``.

        ``counts`` maps the interval boundaries k that :meth:`record` kept to the robots per state and cell (of
        every chunk, summed); ``robots`` is how many robots there were in all, each of mass ``mass/robots``.
        The density is ``mass counts / (robots |cell|)``, and the running terms are summed with the trapezoid
        weights over k.
        """
        from popocp.optimize.objective import DiscreteObjective

        intervals = self.problem.intervals
        running = final = 0.0
        for k in sorted(counts):
            density = counts[k] * (mass / robots) / self.grid.cell_volume
            running += DiscreteObjective.time_weight(k, intervals) * sum(t.value(density) for t in self.running_targets)
            if k == intervals:
                final = sum(t.value(density) for t in self.terminal_targets)
        return running, final

    def summary(
        self,
        fine: ReducedProblem,
        fine_states: np.ndarray,
        per_robot: _Moments | None,
        counts: dict[int, np.ndarray],
        robots: int,
        mass: float,
    ) -> tuple[dict[str, Any], ...]:
        """Per kind of term: the robots' value (with a standard error where it is a mean) and the fine PDE's.

        ``per_robot`` are the moments of the running weights' per-robot sums and ``counts`` the histograms
        (:meth:`plugins`) of all ``robots``, from every chunk; the robots' values are scaled by the total
        initial mass ``mass`` (:func:`initial_mass`).
        """
        running_plugin, final_plugin = self.plugins(counts, robots, mass)
        objective = fine.objective
        rows = []
        if self.weights:
            rows.append(
                {
                    "term": "running.weight",
                    "robots": mass * cast("_Moments", per_robot).mean,  # given with running weights
                    "standard_error": mass * cast("_Moments", per_robot).standard_error,
                    "pde_fine": objective.running_value(fine_states, linear=True),
                }
            )
        if self.running_targets:
            rows.append(
                {
                    "term": "running.target",
                    "robots": float(running_plugin),
                    "standard_error": None,
                    "pde_fine": objective.running_value(fine_states, linear=False),
                }
            )
        if self.terminal_targets:
            pde = sum(t.value(fine_states[-1]) for t in objective.terminal if not t.linear)
            rows.append(
                {
                    "term": "terminal.target",
                    "robots": float(final_plugin),
                    "standard_error": None,
                    "pde_fine": float(pde),
                }
            )
        return tuple(rows)


class TimeStepNeeded(ValueError):
    """The robots need a time step ``dt`` (a velocity varies in space or a state diffuses), and none was given
    or it is not a positive number."""


def check_arguments(
    problem: Problem, robots: int, seed: int | np.random.SeedSequence, dt: float | None, chunk: int = CHUNK_ROBOTS
) -> None:
    """Check the arguments of :func:`simulate` before anything is allocated.

    Raises
    ------
    TypeError
        For ``robots`` or ``chunk`` that is not a whole number, or a ``seed`` that is neither one nor a
        :class:`numpy.random.SeedSequence`.
    ValueError
        For a stationary design, for ``chunk`` outside 1 … :data:`~popocp.spec.limits.MAX_ROBOTS`, ``robots``
        outside 1 … :data:`~popocp.spec.limits.MAX_SPLIT_ROBOTS` or in more than
        :data:`~popocp.spec.limits.MAX_CHUNKS` chunks, a negative integer ``seed``, or, when a velocity varies in
        space or a state
        diffuses, a missing, non-positive or non-finite ``dt``, or one that
        makes more RK4 or Euler–Maruyama steps than :data:`~popocp.spec.limits.MAX_RK4_STEPS`
        per robot over the horizon or :data:`~popocp.spec.limits.MAX_ROBOT_STEPS` robot-steps.
    """
    if problem.stationary:
        raise ValueError(
            "horizon: stationary has no horizon to simulate (its density is the long-run one); set a "
            "finite horizon of many relaxation times with the constant controls to watch the robots"
        )
    for name, count in (("robots", robots), ("the chunk", chunk)):
        if not whole_number(count):
            raise TypeError(f"{name} must be a whole number (got {count!r})")
    if not isinstance(seed, np.random.SeedSequence) and not whole_number(seed):
        raise TypeError(f"the seed must be a whole number or a numpy SeedSequence (got {seed!r})")
    if not 1 <= chunk <= MAX_ROBOTS:
        raise ValueError(f"the chunk must be from 1 to {MAX_ROBOTS:,} robots (got {chunk})")
    if not 1 <= robots <= MAX_SPLIT_ROBOTS:
        raise ValueError(f"robots must be from 1 to {MAX_SPLIT_ROBOTS:,} (got {robots})")
    if -(-robots // chunk) > MAX_CHUNKS:
        raise ValueError(
            f"{robots:,} robots in chunks of {chunk:,} make {-(-robots // chunk):,} chunks, more than "
            f"{MAX_CHUNKS:,} (the limit): choose a larger chunk"
        )
    if not isinstance(seed, np.random.SeedSequence) and seed < 0:
        raise ValueError(f"the seed must be >= 0 (got {seed})")
    _check_step(problem, dt, robots)


def _check_step(problem: Problem, dt: float | None, robots: int) -> None:
    """Refuse a missing or bad ``dt`` where the moves need one (see :func:`check_arguments`)."""
    diffusing = [name for name, d in zip(problem.state_names, problem.model.diffusion_fields) if d is not None]
    if diffusing:
        need, scheme = f"state {quote(diffusing[0])} diffuses: choose the Euler–Maruyama step", "Euler–Maruyama"
    elif not _constant_velocities(problem):
        where = "x" if problem.dimension == 1 else "the position"
        need, scheme = f"a velocity depends on {where}: choose the RK4 step for the positions", "RK4"
    else:
        return
    if dt is None or not (math.isfinite(dt) and dt > 0):
        raise TimeStepNeeded(f"{need} with dt > 0 (--dt; {'none given' if dt is None else f'got {dt}'})")
    steps = problem.intervals * math.ceil(min(problem.interval / dt, 1e300))
    if steps > MAX_RK4_STEPS or steps * robots > MAX_ROBOT_STEPS:
        raise ValueError(
            f"dt = {dt:g} makes {float(steps):.3g} {scheme} steps per robot over the horizon for "
            f"{robots:,} robots (the limits: {MAX_RK4_STEPS:,} steps, {MAX_ROBOT_STEPS:.0e} "
            f"robot-steps); choose a larger dt or fewer robots"
        )


def _constant_velocities(problem: Problem) -> bool:
    return all(component.is_constant() for s in problem.states for component in s.velocity)


def robot_motion(problem: Problem, dt: float | None, robots: int = 1) -> Motion:
    """How the problem's robots move: exact where possible, else with the step ``dt`` (see the module docstring).

    ``robots`` is how many robots will move in all (every replica and policy of a closed loop), for the limits.

    Raises
    ------
    ValueError
        Where the moves need a step and ``dt`` is missing, not positive, not finite or makes more than
        :data:`~popocp.spec.limits.MAX_RK4_STEPS` steps per robot or :data:`~popocp.spec.limits.MAX_ROBOT_STEPS`
        robot-steps (:func:`check_arguments`); or where thinning would propose more than
        :data:`~popocp.spec.limits.MAX_ROBOT_STEPS` candidate jumps at the controls' upper bounds.
    SpecError
        If a rate profile is negative or not finite on the domain (:meth:`Zones.of`).
    """
    _check_step(problem, dt, robots)
    zones = Zones.of(problem)
    if zones is not None:
        bound = float(np.max(zones.bounds @ problem.model.exit_rates(), initial=0.0))  # λ̄ at the upper bounds
        candidates = robots * bound * problem.horizon
        if candidates > MAX_ROBOT_STEPS:
            raise ValueError(
                f"the rate profiles' bounds make about {candidates:.3g} candidate jumps for {robots:,} "
                f"robots at the controls' upper bounds (the limit: {MAX_ROBOT_STEPS:.0e}); the "
                f"largest rate bound is {bound:.3g} per hour: choose fewer robots or a flatter profile"
            )
    model = problem.model
    diffusions = model.diffusion_fields if any(d is not None for d in model.diffusion_fields) else ()
    fields: tuple[Callable[[np.ndarray], np.ndarray], ...]
    if _constant_velocities(problem):
        speeds, fields = (
            tuple(np.array([float(s.velocity[a]()) for s in problem.states]) for a in range(problem.dimension)),
            (),
        )
    else:
        speeds, fields = None, tuple(_field(velocity) for velocity in model.velocities)
    return Motion(
        domain=problem.domain,
        boundaries=model.boundary_types,
        speeds=speeds,
        fields=fields,
        diffusions=diffusions,
        dt=float(cast("float", dt)) if diffusions or speeds is None else None,
        zones=zones,
        source=problem.source,
    )


def _times(field: _Field, factor: float) -> _Field:
    return lambda points: factor * field(points)


def _field(velocity: tuple[Callable[..., np.ndarray], ...]) -> _Field:
    """The velocity of one state as a function of ``(m, D)`` positions."""
    return lambda points: np.stack([component(*points.T) for component in velocity], axis=1)


def _values(function: Callable[..., np.ndarray], coordinates: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """``function`` of the coordinates (one array per axis) as floats of their shape (a constant is broadcast)."""
    return np.broadcast_to(np.asarray(function(*coordinates), dtype=float), np.shape(coordinates[0])).copy()


def _dense_sample(problem: Problem) -> list[np.ndarray]:
    """The points the profiles' bounds are taken on: every cell edge and centre of the sampling grid, per axis."""
    cells = SAMPLING_CELLS if problem.dimension == 1 else PLANE_SAMPLING_CELLS
    axes = [np.linspace(low, high, PROFILE_SAMPLES_PER_CELL * cells + 1) for low, high in problem.domain]
    return [c.ravel() for c in np.meshgrid(*axes, indexing="ij")]


def _onto(values: np.ndarray, low: float, high: float, rule: str, mirror: bool = False) -> np.ndarray:
    """One axis's coordinates put on ``[low, high]`` by its boundary rule (:meth:`Motion.confine`)."""
    if rule == "periodic":
        return low + np.mod(values - low, high - low)
    if rule == "reflecting":
        if mirror:
            length = high - low
            folded = np.mod(values - low, 2 * length)
            values = low + np.where(folded > length, 2 * length - folded, folded)
        return np.clip(values, low, high)
    return values


def _bin_edges(problem: Problem, bins: int | Sequence[int] | None) -> tuple[np.ndarray, ...]:
    """Edges of the histogram bins along every axis (default: the spec's grid), checked by :func:`_bin_counts`."""
    counts = problem.discretization.shape if bins is None else _bin_counts(problem.dimension, bins)
    return tuple(np.linspace(low, high, int(n) + 1) for (low, high), n in zip(problem.domain, counts))


def _bin_counts(dimension: int, bins: object) -> tuple[int, ...]:
    """The bins per axis of :func:`simulate`'s ``bins``: one whole number >= 1 for every axis, or one per axis.

    Raises
    ------
    ValueError
        For anything else, or for more than :data:`~popocp.spec.limits.MAX_HISTOGRAM_BINS` bins in all.
    """
    if whole_number(bins):
        counts: tuple[object, ...] = (bins,) * dimension
    elif isinstance(bins, (list, tuple)) or (isinstance(bins, np.ndarray) and bins.ndim == 1):
        counts = tuple(bins)
    else:
        counts = ()
    valid = len(counts) == dimension and all(whole_number(n) for n in counts)
    checked = tuple(int(cast("int", n)) for n in counts) if valid else ()
    if not checked or min(checked) < 1:
        pair = " or a pair of them" if dimension == 2 else ""
        raise ValueError(f"bins must be a positive integer{pair} (got {quote(bins)})")
    if math.prod(checked) > MAX_HISTOGRAM_BINS:
        raise ValueError(
            f"bins = {quote(bins)} make {math.prod(checked):,} histogram bins, more than "
            f"{MAX_HISTOGRAM_BINS:,} (the limit): choose fewer"
        )
    return checked


def initial_mass(problem: Problem) -> float:
    """The total initial mass ``m = Σ_q ∫ ρ_q(0)`` the robots stand for: ``m/N`` each (module docstring).

    It is the mass of the distribution the robots are drawn from: the initial densities' cell averages on the
    sampling grid, clipped at 0.

    Raises
    ------
    SpecError
        If an initial density's cell averages on the sampling grid are not finite, or their total is not
        positive (there is no robot to draw).
    """
    grid, cdf = _initial_cdf(problem)
    return float(cdf[-1] * grid.cell_volume)


def _initial_cdf(problem: Problem) -> tuple[Grid | PlaneGrid, np.ndarray]:
    """The sampling grid and the cumulated cell averages of every state's initial density on it, states in order.

    Raises
    ------
    SpecError
        As :func:`initial_mass`.
    """
    grid = problem.grid(SAMPLING_CELLS if problem.dimension == 1 else PLANE_SAMPLING_CELLS)
    label = f"{grid_label(grid.shape)}-cell sampling grid"
    masses = []
    for i, (s, density) in enumerate(zip(problem.states, problem.model.initial_densities)):
        masses.append(_sampling_masses(grid, s.initial, density))
        if not np.all(np.isfinite(masses[-1])):
            raise problem.error(("states", i, "initial"), f"cell averages are not finite on the {label}")
    cdf = np.cumsum(np.concatenate(masses))
    if not cdf[-1] > 0:
        raise problem.error(
            ("states",),
            f"the total initial mass (every state's initial density, clipped at 0, on the {label}) is "
            f"{float(cdf[-1] * grid.cell_volume):.6g}: there are no robots to draw; give a state a positive initial",
        )
    return grid, cdf


def initial_robots(problem: Problem, robots: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """States ``(robots,)`` and positions ``(robots, D)`` drawn from the initial densities normalised to 1.

    Raises
    ------
    SpecError
        As :func:`initial_mass`.
    """
    grid, cdf = _initial_cdf(problem)
    picks = np.searchsorted(cdf, rng.random(robots) * cdf[-1], side="right")
    picks = np.minimum(picks, cdf.size - 1)
    state, cell = np.divmod(picks, grid.size)
    corner = np.stack([axis.edges[i] for axis, i in zip(grid.axes, np.unravel_index(cell, grid.shape))], axis=1)
    spacing = np.array([axis.dx for axis in grid.axes])
    return state.astype(np.int64), corner + spacing * rng.random((robots, problem.dimension))


def _sampling_masses(grid: Grid | PlaneGrid, initial: Expression, density: Callable[..., np.ndarray]) -> np.ndarray:
    """Cell averages (clipped at 0) of one state's initial density on the sampling grid, in cell order."""
    if initial.is_constant():
        return np.full(grid.size, max(float(initial()), 0.0))
    if grid.dimension == 1:
        return np.clip(grid.cell_averages(density), 0, None)
    grid = cast("PlaneGrid", grid)
    edges, columns = grid.x.edges, grid.x.cells
    strips = [
        PlaneGrid(Grid(edges[s], edges[min(s + SAMPLING_STRIP, columns)], min(SAMPLING_STRIP, columns - s)), grid.y)
        for s in range(0, columns, SAMPLING_STRIP)
    ]
    return np.clip(np.concatenate([strip.cell_averages(density) for strip in strips]), 0, None)


def advance(
    state: np.ndarray,
    coordinates: list[np.ndarray],
    alive: np.ndarray,
    rates: np.ndarray,
    motion: Motion,
    problem: Problem,
    rng: np.random.Generator,
    *,
    groups: np.ndarray | None = None,
    speed: np.ndarray | None = None,
    duration: np.ndarray | None = None,
    responsive: np.ndarray | None = None,
) -> None:
    """Move the robots through one control interval with constant broadcast rates (in place).

    Exact for constant velocities without diffusion, zones included; otherwise with the step of ``motion``
    (the module docstring: RK4 or Euler–Maruyama, and their orders).

    Parameters
    ----------
    state, coordinates, alive
        Every robot's state index, position (one array per axis) and whether it is on the domain.
    rates
        ``(P, N, N)``: :meth:`~popocp.model.PopulationModel.switching_matrix` of the broadcast, one slice per
        profile group, ``rates[g, i, j] = rate(j → i)`` of profile group g; or ``(G, P, N, N)``, one per
        group of robots, with ``groups``.
    motion
        How robots move between jumps and where their rates apply (:func:`robot_motion`).
    problem, rng
        The problem (ΔT) and the random generator.
    groups
        ``(robots,)``: the index into ``rates`` of every robot (robots that follow different broadcasts).
    speed
        ``(robots,)``: every robot's speed over its state's velocity (:meth:`Motion.move`); the noise is not scaled.
    duration
        ``(robots,)``: how long each robot runs within the interval (default ΔT; shorter for one that fails).
    responsive
        ``(robots,)``: the robots that move and jump at all (default: every living one; a failed robot halts).
    """
    if rates.ndim == 3:
        rates, groups = rates[None], np.zeros(state.size, dtype=np.int64)
    broadcast = _Rates.of(rates, motion.zones)
    active = np.flatnonzero(alive if responsive is None else alive & responsive)
    remaining = np.full(active.size, problem.interval) if duration is None else duration[active]
    groups = cast("np.ndarray", groups)  # given with (G, P, N, N) rates
    if not motion.diffusions:
        _run(state, coordinates, alive, active, remaining, broadcast, groups, motion, rng, speed)
        return
    steps = math.ceil(problem.interval / cast("float", motion.dt))  # set with diffusion
    h = problem.interval / steps  # at most dt
    for n in range(steps):
        left = np.clip(remaining - n * h, 0.0, h)
        running = (left > 0) & alive[active]
        _run(state, coordinates, alive, active[running], left[running], broadcast, groups, motion, rng, speed)


@dataclass(frozen=True)
class _Rates:
    """The broadcast rates of one control interval, arranged for drawing jumps (module docstring).

    Attributes
    ----------
    bound
        ``(G, N)``: λ̄_q, the rate the candidate jumps are drawn at (λ_q itself where every rate is uniform).
    off_diagonal
        ``(G, P, N, N)``: the rates without the diagonal.
    cdf
        ``(G, N, N)``, uniform rates only: ``cdf[g, :, q]`` is the CDF over the targets out of q.
    zones
        The profiles (None: every rate is uniform).
    """

    bound: np.ndarray
    off_diagonal: np.ndarray
    cdf: np.ndarray | None
    zones: Zones | None

    @classmethod
    def of(cls, rates: np.ndarray, zones: Zones | None) -> _Rates:
        """From ``(G, P, N, N)`` rates."""
        n_states = rates.shape[-1]
        exit_rate = np.abs(np.diagonal(rates, axis1=2, axis2=3))  # (G, P, N); abs also turns −0.0 into 0.0
        off_diagonal = np.where(np.eye(n_states, dtype=bool), 0.0, rates)
        if zones is not None:
            return cls(np.sum(exit_rate * zones.bounds[:, None], axis=1), off_diagonal, None, zones)
        exit_rate = exit_rate[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            cdf = np.cumsum(off_diagonal[:, 0] / np.where(exit_rate > 0, exit_rate, 1)[:, None, :], axis=1)
        return cls(exit_rate, off_diagonal, cdf, None)

    def targets(self, draw: np.ndarray, g: np.ndarray, q: np.ndarray, at: list[np.ndarray]) -> np.ndarray:
        """The states after the candidate jumps of robots in groups ``g``, states ``q``, at positions ``at``.

        ``draw`` is one uniform number per robot. Uniform rates: every candidate jumps, to the target whose CDF
        interval holds ``draw``. Zones (thinning): ``draw λ̄_q`` falls among the cumulated rates at the position,
        ``rate(q → i; p)``, or beyond their sum λ_q(p): then the robot stays in q.
        """
        if self.zones is None:
            cdf = cast("np.ndarray", self.cdf)[g, :, q].T  # (N, m); set without zones
            return np.minimum(np.sum(draw[None, :] >= cdf, axis=0), cdf.shape[0] - 1)
        out = np.empty(q.size, dtype=q.dtype)
        for start in range(0, q.size, TARGET_CHUNK):  # bounds the (m, P, N) temporaries
            part = slice(start, start + TARGET_CHUNK)
            rate = np.einsum(
                "pm,mpi->mi", self.zones.at([c[part] for c in at]), self.off_diagonal[g[part], :, :, q[part]]
            )  # (m, N): rate(q → i; p)
            target = np.sum((draw[part] * self.bound[g[part], q[part]])[:, None] >= np.cumsum(rate, axis=1), axis=1)
            out[part] = np.where(target < rate.shape[1], target, q[part])
        return out


def _run(
    state: np.ndarray,
    coordinates: list[np.ndarray],
    alive: np.ndarray,
    active: np.ndarray,
    remaining: np.ndarray,
    rates: _Rates,
    groups: np.ndarray,
    motion: Motion,
    rng: np.random.Generator,
    speed: np.ndarray | None,
) -> None:
    """Jumps and moves of the robots ``active`` for their ``remaining`` times (in place).

    Candidate jumps come at the exponential times of the rate ``rates.bound``; a robot moves to its next
    candidate (or to the end of its time), is lost if it escaped, and else jumps (:meth:`_Rates.targets`).
    """
    while active.size:
        q, g = state[active], groups[active]
        with np.errstate(divide="ignore"):
            waiting = rng.exponential(size=active.size) / rates.bound[g, q]
        jumps = waiting < remaining
        sojourn = np.where(jumps, waiting, remaining)
        moved, escaped = motion.move(
            [c[active] for c in coordinates], q, sojourn, rng, None if speed is None else speed[active]
        )
        for c, values in zip(coordinates, moved):
            c[active] = values
        alive[active[escaped]] = False
        jumps &= ~escaped
        movers = active[jumps]
        if movers.size:
            state[movers] = rates.targets(
                rng.random(movers.size), groups[movers], state[movers], [c[movers] for c in coordinates]
            )
        remaining = remaining[jumps] - sojourn[jumps]
        active = movers


def inside(coordinates: Sequence[np.ndarray] | np.ndarray, domain: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Whether each point (one array per axis) lies in the closed domain."""
    return functools.reduce(np.logical_and, [(c >= low) & (c <= high) for c, (low, high) in zip(coordinates, domain)])


def _rk4(
    points: np.ndarray,
    q: np.ndarray,
    duration: np.ndarray,
    fields: tuple[_Field, ...],
    dt: float,
    confine: Callable[[np.ndarray], np.ndarray],
    domain: tuple[tuple[float, float], ...],
) -> np.ndarray:
    """RK4 with step ``dt`` (last step shortened) of dp/dt = v_q(p) for every robot over its own duration.

    ``points`` is ``(m, D)``; ``confine`` puts positions on the domain (:meth:`Motion.confine`). The robots of
    each state are integrated together, longest duration first, so that the ones still moving are a leading slice.
    """
    points = points.copy()
    for i, velocity in enumerate(fields):
        mine = np.flatnonzero(q == i)
        order = mine[np.argsort(-duration[mine], kind="stable")]
        points[order] = _rk4_sorted(points[order], duration[order], velocity, dt, confine, domain)
    return points


def _rk4_sorted(
    y: np.ndarray,
    left: np.ndarray,
    velocity: _Field,
    dt: float,
    confine: Callable[[np.ndarray], np.ndarray],
    domain: tuple[tuple[float, float], ...],
) -> np.ndarray:
    """RK4 of robots sorted by decreasing duration ``left``; a robot found outside the domain after a step stops."""
    left = left.copy()
    outside = np.zeros(left.size, dtype=bool)
    moving = np.count_nonzero(left > 0)
    while moving:
        p, h = y[:moving], np.minimum(left[:moving], dt)
        y[:moving] = np.where(outside[:moving, None], p, confine(_rk4_step(p, h, velocity, confine)))
        left[:moving] -= h
        outside[:moving] |= ~inside(y[:moving].T, domain)
        moving = np.count_nonzero(left[:moving] > 0)
    return y


def _rk4_step(
    p: np.ndarray, h: np.ndarray, velocity: _Field, confine: Callable[[np.ndarray], np.ndarray]
) -> np.ndarray:
    """One RK4 step of length ``h`` (per robot) of dp/dt = v(p) from ``(m, D)`` positions, the stages confined."""
    hh = h[:, None]
    k1 = velocity(p)
    k2 = velocity(confine(p + 0.5 * hh * k1))
    k3 = velocity(confine(p + 0.5 * hh * k2))
    k4 = velocity(confine(p + hh * k3))
    return p + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def bin_index(coordinates: Sequence[np.ndarray], edges: tuple[np.ndarray, ...]) -> np.ndarray:
    """Flat (C-order) bin of every point; a point on the last edge of an axis is in the last bin."""
    index = np.zeros(np.shape(coordinates[0]), dtype=np.int64)
    for c, e in zip(coordinates, edges):
        index = index * (e.size - 1) + np.clip(np.searchsorted(e, c, side="right") - 1, 0, e.size - 2)
    return index


def _snapshot_counts(
    state: np.ndarray, coordinates: list[np.ndarray], alive: np.ndarray, edges: tuple[np.ndarray, ...], n_states: int
) -> np.ndarray:
    """The living robots of every state per bin (integers), ``(N, *bins)``."""
    shape = tuple(e.size - 1 for e in edges)
    bins = math.prod(shape)
    labels = state[alive] * bins + bin_index([c[alive] for c in coordinates], edges)
    return np.bincount(labels, minlength=n_states * bins).reshape(n_states, *shape)


def _snapshot(
    t: float,
    counts: np.ndarray,
    edges: tuple[np.ndarray, ...],
    fine: ReducedProblem,
    fine_state: np.ndarray,
    robots: int,
    mass: float,
) -> Snapshot:
    """The histograms of ``counts`` (:func:`_snapshot_counts`, of all ``robots``, each of mass ``mass/robots``)
    against the fine PDE density averaged over the bins."""
    grid = fine.discretization.grid
    n_states = fine.discretization.model.n_states
    shape = tuple(e.size - 1 for e in edges)
    bins = math.prod(shape)
    volume = functools.reduce(np.multiply.outer, [np.diff(e) for e in edges])  # bin lengths or areas, `shape`
    histogram = counts * (mass / robots) / volume
    # PDE density averaged over each bin: the masses of the fine cells summed into the bins of their centres
    masses = fine_state.reshape(n_states, -1) * grid.cell_volume
    centres = [c.ravel() for c in np.meshgrid(*(axis.centers for axis in grid.axes), indexing="ij")]
    which = bin_index(centres, edges)
    density = np.array([np.bincount(which, weights=m, minlength=bins) for m in masses]).reshape(n_states, *shape)
    density = density / volume
    l1 = np.sum((np.abs(histogram - density) * volume).reshape(n_states, -1), axis=1)
    return Snapshot(t, histogram, density, l1)
