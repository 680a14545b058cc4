"""Monte Carlo of individual robots: the stochastic hybrid automaton of the paper's Fig. 1(b).

Every robot has a discrete state q and a position p in the operating space,
the interval X = [a, b] or the rectangle X = [x0, x1] × [y0, y1]. Within a
control interval the jump rates are constant, so the time to the next jump
out of q is exponential with rate ``λ_q(u) = Σ_j rate(q → j)``, and the new
state is j with probability ``rate(q → j)/λ_q`` (the columns of eq. (2)).
Between jumps a robot moves with its state's velocity v_q(p). When every
component of every state's velocity is constant this is simulated *exactly*:
no time step, only exponential waiting times and straight moves. Velocities
that vary with the position need an ODE solve between jumps; then the user
chooses the step (``dt``) of the RK4 integration of dp/dt = v_q(p).

A robot that leaves the domain is removed, as the zero-inflow boundary of
eq. (13) removes its mass from the PDE, and is counted as lost. A straight
move is checked at its end (the domain is convex, so a segment with both ends
inside stays inside); an RK4 move after every step, so that a curved path
that leaves the domain does not come back.

Initial states and positions are drawn from the initial densities (eq. (8)):
state and cell from the cell masses on a fine sampling grid (``SAMPLING_CELLS``
cells on an interval, ``PLANE_SAMPLING_CELLS`` per axis in the plane), then
uniformly inside the cell.

The empirical J is the mean of ``w_{q_T}(p_T)`` over all robots (lost ones
contribute 0), with normal-approximation confidence intervals. Snapshots
compare histograms of every state's robots (on intervals, or rectangles in
the plane) with the PDE density of the fine grid averaged over the same bins.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp.discretize.grid import Grid, PlaneGrid
from popocp.optimize.result import SNAPSHOT_FRACTIONS, Result, problem_and_controls
from popocp.optimize.solve import evaluate, reduced_problem
from popocp.spec.limits import MAX_ROBOT_STEPS, MAX_ROBOTS, MAX_RK4_STEPS
from popocp.spec.problem import Problem, grid_label

#: Cells of the grid the initial positions are sampled from, on an interval.
SAMPLING_CELLS = 100_000

#: Cells per axis of the grid the initial positions are sampled from, in the plane.
PLANE_SAMPLING_CELLS = 512

#: Columns of the plane's sampling grid whose cell averages are computed at once (bounds the memory).
SAMPLING_STRIP = 32

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from popocp.spec.expressions import Expression
    from popocp.optimize.reduced import ReducedProblem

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
        area (plane) and by the number of robots: ``(N, bins)`` on an interval,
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
        What was simulated: the problem, the number of robots and the seed.
    J_mc, standard_error
        Mean terminal weight of the robots and its standard error.
    J, J_fine
        J of the same controls from the PDE on the spec's grid and on the grid
        ``fine_factor`` times finer per axis (``fine_cells`` cells in all).
    lost
        Robots that left the domain.
    bin_edges
        Edges of the snapshot bins: an array on an interval, ``(x_edges, y_edges)`` in the plane.
    snapshots
        Histograms against the PDE at the snapshot times (see :class:`Snapshot`).
    exact, dt
        Whether the run was exact (constant velocities), else the RK4 step.
    final_states
        ``(robots,)`` final state index of every robot, −1 for a lost one.
    final_positions
        Final positions: ``(robots,)`` on an interval, ``(robots, 2)`` in the
        plane (a lost robot is where it was found outside the domain).
    """

    problem: Problem
    robots: int
    seed: int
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
    final_states: np.ndarray = field(repr=False, default=None)
    final_positions: np.ndarray = field(repr=False, default=None)

    def confidence_interval(self, level: float = 0.95) -> tuple[float, float]:
        """Confidence interval of the empirical J at ``level``."""
        z = NormalDist().inv_cdf(0.5 + level / 2)
        return self.J_mc - z * self.standard_error, self.J_mc + z * self.standard_error

    def summary(self) -> dict[str, Any]:
        """The content of ``simulate.json``."""
        low95, high95 = self.confidence_interval(0.95)
        low99, high99 = self.confidence_interval(0.99)
        return {
            "robots": self.robots, "seed": self.seed, "exact": self.exact, "dt": self.dt,
            "J_mc": self.J_mc, "standard_error": self.standard_error,
            "ci95": [low95, high95], "ci99": [low99, high99],
            "J_pde": self.J, "J_fine": self.J_fine, "fine_cells": self.fine_cells,
            "J_fine_in_ci95": bool(low95 <= self.J_fine <= high95),
            "J_fine_in_ci99": bool(low99 <= self.J_fine <= high99),
            "lost_robots": self.lost, "lost_fraction": self.lost / self.robots,
            "wall_time_s": self.wall_time_s,
            "snapshots": [{"t": s.t, "l1": dict(zip(self.problem.state_names, s.l1.tolist()))} for s in self.snapshots],
        }

    def text(self) -> str:
        """A readable summary."""
        low, high = self.confidence_interval(0.95)
        low99, high99 = self.confidence_interval(0.99)
        lines = [
            f"robots       {self.robots:,} (seed {self.seed}, {'exact' if self.exact else f'RK4 dt = {self.dt}'})",
            (f"J (robots)   {self.J_mc:.6f} ± {1.96 * self.standard_error:.6f}  (95%: [{low:.6f}, {high:.6f}], "
            f"99%: [{low99:.6f}, {high99:.6f}])"),
            (f"J (PDE)      {self.J:.6f} on the solve grid, J_fine {self.J_fine:.6f} ({self.fine_grid_label} cells)"
            f" {'inside' if low99 <= self.J_fine <= high99 else 'OUTSIDE'} the 99% interval"),
            f"lost         {self.lost} robots left the domain ({self.lost / self.robots:.2e})",
            f"wall time    {self.wall_time_s:.2f} s",
            "L1(histogram − density) per snapshot: " + "; ".join(
                f"t = {s.t:.2f} h: " + ", ".join(f"{n} {v:.4f}" for n, v in zip(self.problem.state_names, s.l1))
                for s in self.snapshots),
        ]
        return "\n".join(lines)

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


def simulate(
    source: Result | Problem,
    controls: np.ndarray | None = None,
    robots: int = 100_000,
    seed: int = 0,
    dt: float | None = None,
    bins: int | Sequence[int] | None = None,
) -> AgentSimulation:
    """Simulate individual robots under a piecewise-constant control.

    Parameters
    ----------
    source
        A :class:`~popocp.Result` (its controls are used), or a Problem with ``controls``.
    controls
        ``(K, C)`` controls (with a Problem).
    robots
        Number of robots N.
    seed
        Seed of :func:`numpy.random.default_rng`; the run is reproducible from it.
    dt
        RK4 step for positions when a velocity depends on the position (required then; unused otherwise).
    bins
        Histogram bins per axis: one count (the same on every axis) or, in the
        plane, a pair ``(bins_x, bins_y)``. Default: the spec's grid.

    Returns
    -------
    AgentSimulation

    Raises
    ------
    ValueError
        Without controls, for bad ``bins``, or for ``robots``, ``seed`` or ``dt``
        that :func:`check_arguments` refuses.
    SpecError
        If an initial density's cell averages on the sampling grid are not finite.
    """
    clock = time.perf_counter()
    problem, controls = problem_and_controls(source, controls)
    check_arguments(problem, robots, seed, dt)
    motion = robot_motion(problem, dt)
    edges = _bin_edges(problem, bins)
    rng = np.random.default_rng(seed)
    state, positions = initial_robots(problem, robots, rng)
    coordinates = list(positions.T)  # views: one array per axis
    alive = np.ones(robots, dtype=bool)
    fine = reduced_problem(problem, cells=problem.discretization.fine_shape)
    fine_states = fine.forward(controls)
    snapshot_index = sorted({round(f * problem.intervals) for f in SNAPSHOT_FRACTIONS})
    snapshots = []
    for k, u in enumerate(controls):
        rates = problem.model.switching_matrix(u)  # F_u(u) of eq. (2); rates[i, j] = rate(j → i)
        advance(state, coordinates, alive, rates, motion, problem, rng)
        if k + 1 in snapshot_index:
            snapshots.append(_snapshot((k + 1) * problem.interval, state, coordinates, alive, edges, fine,
                                       fine_states[k + 1], robots))
    values = problem.objective.of_robots(state, coordinates, alive)
    coarse = evaluate(problem, controls)
    return AgentSimulation(
        problem=problem, robots=robots, seed=seed,
        J_mc=float(values.mean()), standard_error=float(values.std(ddof=1) / np.sqrt(robots)) if robots > 1 else 0.0,
        J=coarse.J, J_fine=fine.objective.terminal_value(fine_states[-1]), fine_cells=fine.discretization.grid.size,
        lost=int(robots - alive.sum()), bin_edges=edges[0] if problem.dimension == 1 else edges,
        snapshots=tuple(snapshots), wall_time_s=time.perf_counter() - clock, exact=motion.exact, dt=motion.dt,
        final_states=np.where(alive, state, -1), final_positions=positions[:, 0] if problem.dimension == 1 else positions,
    )


@dataclass(frozen=True)
class Motion:
    """How robots move between jumps: straight at constant speeds (exact), or by RK4 with step ``dt``."""

    speeds: tuple[np.ndarray, ...] | None = None  # per axis, the (N,) speeds of the states, when all are constant
    fields: tuple[_Field, ...] = ()  # per state, otherwise
    dt: float | None = None

    @property
    def exact(self) -> bool:
        """Whether the moves are exact (every velocity is constant)."""
        return self.speeds is not None

    def scaled(self, factors: Sequence[float]) -> Motion:
        """The motion with state q's velocity multiplied by ``factors[q]`` (robots faster or slower than the model)."""
        if self.speeds is not None:
            return Motion(speeds=tuple(speed * np.asarray(factors, dtype=float) for speed in self.speeds))
        return Motion(fields=tuple(_times(field, float(f)) for field, f in zip(self.fields, factors)), dt=self.dt)

    def move(self, start: list[np.ndarray], q: np.ndarray, duration: np.ndarray,
             domain: tuple[tuple[float, float], ...]) -> list[np.ndarray]:
        """Positions (one array per axis) of robots in states ``q`` after moving for ``duration`` from ``start``."""
        if self.speeds is not None:
            return [p + speed[q] * duration for p, speed in zip(start, self.speeds)]
        return list(_rk4(np.stack(start, axis=1), q, duration, self.fields, self.dt, domain).T)


def check_arguments(problem: Problem, robots: int, seed: int, dt: float | None) -> None:
    """Check the arguments of :func:`simulate` before anything is allocated.

    Raises
    ------
    ValueError
        For ``robots`` outside 1 … :data:`~popocp.spec.limits.MAX_ROBOTS`, a
        negative ``seed``, or, when a velocity varies in space, a missing,
        non-positive or non-finite ``dt``, or one that makes more RK4 steps
        than :data:`~popocp.spec.limits.MAX_RK4_STEPS` per robot over the horizon
        or :data:`~popocp.spec.limits.MAX_ROBOT_STEPS` robot-steps.
    """
    if not 1 <= robots <= MAX_ROBOTS:
        raise ValueError(f"robots must be from 1 to {MAX_ROBOTS:,} (got {robots})")
    if seed < 0:
        raise ValueError(f"the seed must be >= 0 (got {seed})")
    if all(component.is_constant() for s in problem.states for component in s.velocity):
        return
    if dt is None or not (math.isfinite(dt) and dt > 0):
        where = "x" if problem.dimension == 1 else "the position"
        raise ValueError(f"a velocity depends on {where}: choose the RK4 step for the positions with dt > 0 "
                         f"(got {dt})")
    steps = problem.intervals * math.ceil(min(problem.interval / dt, 1e300))
    if steps > MAX_RK4_STEPS or steps * robots > MAX_ROBOT_STEPS:
        raise ValueError(f"dt = {dt:g} makes {float(steps):.3g} RK4 steps per robot over the horizon for "
                         f"{robots:,} robots (the limits: {MAX_RK4_STEPS:,} steps, {MAX_ROBOT_STEPS:.0e} "
                         f"robot-steps); choose a larger dt or fewer robots")


def robot_motion(problem: Problem, dt: float | None) -> Motion:
    """Exact moves when every velocity component is constant, else RK4 with the step ``dt`` (see check_arguments)."""
    if all(component.is_constant() for s in problem.states for component in s.velocity):
        return Motion(speeds=tuple(np.array([float(s.velocity[a]()) for s in problem.states])
                                    for a in range(problem.dimension)))
    return Motion(fields=tuple(_field(velocity) for velocity in problem.model.velocities), dt=float(dt))


def _times(field: _Field, factor: float) -> _Field:
    return lambda points: factor * field(points)


def _field(velocity: tuple[Callable[..., np.ndarray], ...]) -> _Field:
    """The velocity of one state as a function of ``(m, D)`` positions."""
    return lambda points: np.stack([component(*points.T) for component in velocity], axis=1)


def _bin_edges(problem: Problem, bins: int | Sequence[int] | None) -> tuple[np.ndarray, ...]:
    """Edges of the histogram bins along every axis (default: the spec's grid)."""
    if bins is None:
        counts = problem.discretization.shape
    else:
        counts = (bins,) * problem.dimension if isinstance(bins, (int, np.integer)) else tuple(np.atleast_1d(bins))
        if len(counts) != problem.dimension or not all(
                isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 1 for n in counts):
            pair = " or a pair of them" if problem.dimension == 2 else ""
            raise ValueError(f"bins must be a positive integer{pair} (got {bins!r})")
    return tuple(np.linspace(low, high, int(n) + 1) for (low, high), n in zip(problem.domain, counts))


def initial_robots(problem: Problem, robots: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """States ``(robots,)`` and positions ``(robots, D)`` drawn from the initial densities."""
    grid = problem.grid(SAMPLING_CELLS if problem.dimension == 1 else PLANE_SAMPLING_CELLS)
    masses = []
    for i, (s, density) in enumerate(zip(problem.states, problem.model.initial_densities)):
        masses.append(_sampling_masses(grid, s.initial, density))
        if not np.all(np.isfinite(masses[-1])):
            raise problem.error(("states", i, "initial"), f"cell averages are not finite on the "
                                                          f"{grid_label(grid.shape)}-cell sampling grid")
    masses = np.concatenate(masses)
    cdf = np.cumsum(masses)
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
    edges, columns = grid.x.edges, grid.x.cells
    strips = [PlaneGrid(Grid(edges[s], edges[min(s + SAMPLING_STRIP, columns)], min(SAMPLING_STRIP, columns - s)),
                        grid.y) for s in range(0, columns, SAMPLING_STRIP)]
    return np.clip(np.concatenate([strip.cell_averages(density) for strip in strips]), 0, None)


def advance(state: np.ndarray, coordinates: list[np.ndarray], alive: np.ndarray, rates: np.ndarray,
            motion: Motion, problem: Problem, rng: np.random.Generator, *, groups: np.ndarray | None = None,
            speed: np.ndarray | None = None, duration: np.ndarray | None = None,
            responsive: np.ndarray | None = None) -> None:
    """Move the robots through one control interval with constant jump rates (in place), exactly.

    Parameters
    ----------
    state, coordinates, alive
        Every robot's state index, position (one array per axis) and whether it is on the domain.
    rates
        ``F_u(u)`` of eq. (2) for every robot, ``(N, N)`` with ``rates[i, j] = rate(j → i)``; or ``(G, N, N)``,
        one matrix per group of robots, with ``groups``.
    motion
        How robots move between jumps (:func:`_motion`).
    problem, rng
        The problem (domain, ΔT) and the random generator.
    groups
        ``(robots,)``: the index into ``rates`` of every robot (robots that follow different broadcasts).
    speed
        ``(robots,)``: every robot's speed over its state's velocity. Moving at ``s v(p)`` for a time τ ends
        where moving at ``v(p)`` for ``s τ`` does (the motion is autonomous), so the moves stay exact.
    duration
        ``(robots,)``: how long each robot runs within the interval (default ΔT; shorter for one that fails).
    responsive
        ``(robots,)``: the robots that move and jump at all (default: every living one; a failed robot halts).
    """
    if rates.ndim == 2:
        rates, groups = rates[None], np.zeros(state.size, dtype=np.int64)
    n_states = rates.shape[1]
    exit_rate = np.abs(np.diagonal(rates, axis1=1, axis2=2))  # (G, N): λ_q (abs also turns −0.0 into 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        off_diagonal = np.where(np.eye(n_states, dtype=bool), 0.0, rates)
        jump_cdf = np.cumsum(off_diagonal / np.where(exit_rate > 0, exit_rate, 1)[:, None, :],
                             axis=1)  # [g, :, q]: CDF over targets
    active = np.flatnonzero(alive if responsive is None else alive & responsive)
    remaining = np.full(active.size, problem.interval) if duration is None else duration[active]
    while active.size:
        q, g = state[active], groups[active]
        with np.errstate(divide="ignore"):
            waiting = rng.exponential(size=active.size) / exit_rate[g, q]
        jumps = waiting < remaining
        sojourn = np.where(jumps, waiting, remaining)
        moved = motion.move([c[active] for c in coordinates], q, sojourn if speed is None else sojourn * speed[active],
                            problem.domain)
        for c, values in zip(coordinates, moved):
            c[active] = values
        inside = _inside(moved, problem.domain)
        alive[active[~inside]] = False
        jumps &= inside
        movers = active[jumps]
        if movers.size:
            draw = rng.random(movers.size)
            cdf = jump_cdf[groups[movers], :, state[movers]].T  # (N, movers)
            state[movers] = np.minimum(np.sum(draw[None, :] >= cdf, axis=0), n_states - 1)
        remaining = remaining[jumps] - sojourn[jumps]
        active = movers


def _inside(coordinates: Sequence[np.ndarray], domain: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Whether each point (one array per axis) lies in the closed domain."""
    return functools.reduce(np.logical_and, [(c >= low) & (c <= high) for c, (low, high) in zip(coordinates, domain)])


def _rk4(points: np.ndarray, q: np.ndarray, duration: np.ndarray, fields: tuple[_Field, ...], dt: float,
         domain: tuple[tuple[float, float], ...]) -> np.ndarray:
    """RK4 with step ``dt`` (last step shortened) of dp/dt = v_q(p) for every robot over its own duration.

    ``points`` is ``(m, D)``. The robots of each state are integrated together,
    longest duration first, so that the ones still moving are a leading slice.
    """
    points = points.copy()
    for i, velocity in enumerate(fields):
        mine = np.flatnonzero(q == i)
        order = mine[np.argsort(-duration[mine], kind="stable")]
        points[order] = _rk4_sorted(points[order], duration[order], velocity, dt, domain)
    return points


def _rk4_sorted(y: np.ndarray, left: np.ndarray, velocity: _Field, dt: float,
                domain: tuple[tuple[float, float], ...]) -> np.ndarray:
    """RK4 of robots sorted by decreasing duration ``left``; a robot found outside the domain after a step stops."""
    left = left.copy()
    outside = np.zeros(left.size, dtype=bool)
    moving = np.count_nonzero(left > 0)
    while moving:
        p, h = y[:moving], np.minimum(left[:moving], dt)
        hh = h[:, None]
        k1 = velocity(p)
        k2 = velocity(p + 0.5 * hh * k1)
        k3 = velocity(p + 0.5 * hh * k2)
        k4 = velocity(p + hh * k3)
        y[:moving] = np.where(outside[:moving, None], p, p + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        left[:moving] -= h
        outside[:moving] |= ~_inside(y[:moving].T, domain)
        moving = np.count_nonzero(left[:moving] > 0)
    return y


def bin_index(coordinates: Sequence[np.ndarray], edges: tuple[np.ndarray, ...]) -> np.ndarray:
    """Flat (C-order) bin of every point; a point on the last edge of an axis is in the last bin."""
    index = np.zeros(np.shape(coordinates[0]), dtype=np.int64)
    for c, e in zip(coordinates, edges):
        index = index * (e.size - 1) + np.clip(np.searchsorted(e, c, side="right") - 1, 0, e.size - 2)
    return index


def _snapshot(t: float, state: np.ndarray, coordinates: list[np.ndarray], alive: np.ndarray,
              edges: tuple[np.ndarray, ...], fine: ReducedProblem, fine_state: np.ndarray, robots: int) -> Snapshot:
    """Histograms of the living robots of every state against the fine PDE density averaged over the bins."""
    grid = fine.discretization.grid
    n_states = fine.discretization.model.n_states
    shape = tuple(e.size - 1 for e in edges)
    bins = math.prod(shape)
    volume = functools.reduce(np.multiply.outer, [np.diff(e) for e in edges])  # bin lengths or areas, `shape`
    labels = state[alive] * bins + bin_index([c[alive] for c in coordinates], edges)
    counts = np.bincount(labels, minlength=n_states * bins).reshape(n_states, *shape)
    histogram = counts / (robots * volume)
    # PDE density averaged over each bin: the masses of the fine cells summed into the bins of their centres
    masses = fine_state.reshape(n_states, -1) * grid.cell_volume
    centres = [c.ravel() for c in np.meshgrid(*(axis.centers for axis in grid.axes), indexing="ij")]
    which = bin_index(centres, edges)
    density = np.array([np.bincount(which, weights=m, minlength=bins) for m in masses]).reshape(n_states, *shape)
    density = density / volume
    l1 = np.sum((np.abs(histogram - density) * volume).reshape(n_states, -1), axis=1)
    return Snapshot(t, histogram, density, l1)
