"""Monte Carlo of individual robots: the stochastic hybrid automaton of the paper's Fig. 1(b).

Every robot has a discrete state q and a position x. Within a control
interval the jump rates are constant, so the time to the next jump out of q
is exponential with rate ``λ_q(u) = Σ_j rate(q → j)``, and the new state is j
with probability ``rate(q → j)/λ_q`` (the columns of eq. (2)). Between jumps a
robot moves with its state's velocity. With velocities that are constant in
each state this is simulated *exactly*: no time step, only exponential
waiting times. Velocities that vary in x need an ODE solve between jumps; then
the user chooses the step (``dt``) of the RK4 integration of dx/dt = v_q(x).

A robot that crosses the boundary of the domain is removed, as the zero-inflow
boundary of eq. (13) removes its mass from the PDE, and is counted as lost.
Initial states and positions are drawn from the initial densities (eq. (8)):
state and cell from the cell masses on a grid of ``SAMPLING_CELLS`` cells,
then uniformly inside the cell.

The empirical J is the mean of ``w_{q_T}(x_T)`` over all robots (lost ones
contribute 0), with normal-approximation confidence intervals.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from statistics import NormalDist
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp.discretize.grid import Grid
from popocp.result import SNAPSHOT_FRACTIONS, Result
from popocp.solve import evaluate, reduced_problem
from popocp.spec import Problem

#: Cells of the grid the initial positions are sampled from.
SAMPLING_CELLS = 100_000

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass(frozen=True)
class Snapshot:
    """Histograms of the robots against the PDE density at one time."""

    t: float
    histogram: np.ndarray  # (N, bins) robots per unit length / robots
    density: np.ndarray  # (N, bins) PDE density averaged over the bins (fine grid)
    l1: np.ndarray  # (N,) ∫ |histogram − density| dx per state


@dataclass(frozen=True)
class AgentSimulation:
    """Outcome of a Monte Carlo run."""

    problem: Problem
    robots: int
    seed: int
    J_mc: float
    standard_error: float
    J: float
    J_fine: float
    fine_cells: int
    lost: int
    bin_edges: np.ndarray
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
            (f"J (PDE)      {self.J:.6f} on the solve grid, J_fine {self.J_fine:.6f} ({self.fine_cells} cells)"
            f" {'inside' if low99 <= self.J_fine <= high99 else 'OUTSIDE'} the 99% interval"),
            f"lost         {self.lost} robots left the domain ({self.lost / self.robots:.2e})",
            f"wall time    {self.wall_time_s:.2f} s",
            "L1(histogram − density) per snapshot: " + "; ".join(
                f"t = {s.t:.2f} h: " + ", ".join(f"{n} {v:.4f}" for n, v in zip(self.problem.state_names, s.l1))
                for s in self.snapshots),
        ]
        return "\n".join(lines)

    def plot(self) -> Figure:
        """Histograms over the PDE density at the snapshot times (like the paper's Figs. 4-5)."""
        import matplotlib.pyplot as plt

        shown = [i for i in range(len(self.problem.states)) if any(np.any(s.density[i] > 1e-9) for s in self.snapshots)]
        figure, axes = plt.subplots(len(shown), 1, sharex=True, figsize=(7, 2.3 * len(shown) + 0.6),
                                    constrained_layout=True)
        for ax, i in zip(np.atleast_1d(axes), shown):
            for j, snap in enumerate(self.snapshots):
                ax.stairs(snap.histogram[i], self.bin_edges, color=f"C{j}", alpha=0.45, fill=True)
                ax.stairs(snap.density[i], self.bin_edges, color=f"C{j}", lw=1.2, label=f"t = {snap.t:.2f} h")
            ax.set_ylabel(f"ρ ({self.problem.state_names[i]})")
            ax.legend(fontsize="small", ncols=2)
        np.atleast_1d(axes)[0].set_title(f"{self.robots:,} robots (filled) against the PDE on {self.fine_cells} cells",
                                          fontsize="small")
        np.atleast_1d(axes)[-1].set_xlabel("x")
        return figure


def simulate(
    source: Result | Problem,
    controls: np.ndarray | None = None,
    robots: int = 100_000,
    seed: int = 0,
    dt: float | None = None,
    bins: int | None = None,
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
        RK4 step for positions when a velocity depends on x (required then; unused otherwise).
    bins
        Histogram bins (default: the problem's cell count).

    Returns
    -------
    AgentSimulation
    """
    import time

    clock = time.perf_counter()
    problem, controls = (source.problem, source.controls) if isinstance(source, Result) else (source, controls)
    if controls is None:
        raise ValueError("simulate(problem, controls): controls are required with a Problem")
    if robots < 1:
        raise ValueError(f"robots must be positive (got {robots})")
    controls = np.asarray(controls, dtype=float)
    velocities, exact = _velocities(problem)
    if not exact and (dt is None or dt <= 0):
        raise ValueError("a velocity depends on x: choose the RK4 step for the positions with dt > 0")
    rng = np.random.default_rng(seed)
    state, x = _initial(problem, robots, rng)
    alive = np.ones(robots, dtype=bool)
    bins = bins or problem.cells
    edges = np.linspace(problem.lower, problem.upper, bins + 1)
    fine = reduced_problem(problem, cells=problem.refined_shape(problem.fine_factor))
    fine_states = fine.forward(controls)
    snapshot_index = sorted({round(f * problem.intervals) for f in SNAPSHOT_FRACTIONS})
    snapshots = []
    for k, u in enumerate(controls):
        rates = problem.model.switching_matrix(u)  # F_u(u) of eq. (2); rates[i, j] = rate(j → i)
        _advance(state, x, alive, rates, velocities, problem, rng, exact, dt)
        if k + 1 in snapshot_index:
            snapshots.append(_snapshot((k + 1) * problem.interval, state, x, alive, edges, fine, fine_states[k + 1],
                                       robots))
    weights = np.zeros(robots)
    for i, s in enumerate(problem.states):
        mine = alive & (state == i)
        weights[mine] = s.weight(x=x[mine])
    coarse = evaluate(reduced_problem(problem), controls)
    return AgentSimulation(
        problem=problem, robots=robots, seed=seed,
        J_mc=float(weights.mean()), standard_error=float(weights.std(ddof=1) / np.sqrt(robots)) if robots > 1 else 0.0,
        J=coarse.J, J_fine=fine.terminal_value(fine_states), fine_cells=fine.discretization.grid.size,
        lost=int(robots - alive.sum()), bin_edges=edges, snapshots=tuple(snapshots),
        wall_time_s=time.perf_counter() - clock, exact=exact, dt=None if exact else dt,
        final_states=np.where(alive, state, -1), final_positions=x,
    )


def _velocities(problem: Problem) -> tuple[list, bool]:
    """Per-state velocity: a float when constant (exact simulation), else the expression."""
    out, exact = [], True
    for s in problem.states:
        (velocity,) = s.velocity
        if velocity.is_constant():
            out.append(float(velocity(x=np.zeros(1))[0]))
        else:
            out.append(velocity)
            exact = False
    return out, exact


def _initial(problem: Problem, robots: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    grid = Grid(problem.lower, problem.upper, SAMPLING_CELLS)
    masses = np.concatenate([np.clip(grid.cell_averages(f), 0, None) for f in problem.model.initial_densities])
    cdf = np.cumsum(masses)
    picks = np.searchsorted(cdf, rng.random(robots) * cdf[-1], side="right")
    picks = np.minimum(picks, cdf.size - 1)
    state, cell = np.divmod(picks, SAMPLING_CELLS)
    x = grid.edges[cell] + grid.dx * rng.random(robots)
    return state.astype(np.int64), x


def _advance(state, x, alive, rates, velocities, problem, rng, exact, dt) -> None:
    """Move every living robot through one control interval with constant jump rates."""
    n_states = rates.shape[0]
    exit_rate = np.abs(np.diag(rates))  # λ_q (the diagonal is ≤ 0; abs also turns −0.0 into 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        jump_cdf = np.cumsum(np.where(np.eye(n_states, dtype=bool), 0.0, rates) / np.where(exit_rate > 0, exit_rate, 1),
                             axis=0)  # column q: CDF over targets
    active = np.flatnonzero(alive)
    remaining = np.full(active.size, problem.interval)
    while active.size:
        q = state[active]
        with np.errstate(divide="ignore"):
            waiting = rng.exponential(size=active.size) / exit_rate[q]
        jumps = waiting < remaining
        sojourn = np.where(jumps, waiting, remaining)
        if exact:
            x[active] += np.asarray(velocities)[q] * sojourn
        else:
            x[active] = _move(x[active], q, sojourn, velocities, dt)
        inside = (x[active] >= problem.lower) & (x[active] <= problem.upper)
        alive[active[~inside]] = False
        jumps &= inside
        movers = active[jumps]
        if movers.size:
            draw = rng.random(movers.size)
            cdf = jump_cdf[:, state[movers]]  # (N, movers)
            state[movers] = np.minimum(np.sum(draw[None, :] >= cdf, axis=0), n_states - 1)
        remaining = remaining[jumps] - sojourn[jumps]
        active = movers


def _move(x: np.ndarray, q: np.ndarray, duration: np.ndarray, velocities, dt: float) -> np.ndarray:
    """RK4 with step ``dt`` (last step shortened) of dx/dt = v_q(x) for every robot over its own duration."""
    x = x.copy()
    left = duration.copy()
    while np.any(left > 0):
        h = np.minimum(left, dt)
        for i, v in enumerate(velocities):
            mine = (q == i) & (h > 0)
            if not np.any(mine):
                continue
            speed = (lambda y, v=v: np.full_like(y, v)) if isinstance(v, float) else (lambda y, v=v: v(x=y))
            y, hh = x[mine], h[mine]
            k1 = speed(y)
            k2 = speed(y + 0.5 * hh * k1)
            k3 = speed(y + 0.5 * hh * k2)
            k4 = speed(y + hh * k3)
            x[mine] = y + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        left -= h
    return x


def _snapshot(t, state, x, alive, edges, fine, fine_state, robots) -> Snapshot:
    grid = fine.discretization.grid
    n_states = fine.discretization.model.n_states
    width = np.diff(edges)
    histogram = np.array([np.histogram(x[alive & (state == i)], bins=edges)[0] / (robots * width)
                          for i in range(n_states)])
    # PDE density averaged over each bin: cell masses of the fine grid summed into the bins
    masses = fine_state.reshape(n_states, -1) * grid.dx
    which = np.clip(np.searchsorted(edges, grid.centers, side="right") - 1, 0, edges.size - 2)
    density = np.array([np.bincount(which, weights=m, minlength=edges.size - 1) for m in masses]) / width
    l1 = np.sum(np.abs(histogram - density) * width, axis=1)
    return Snapshot(t, histogram, density, l1)
