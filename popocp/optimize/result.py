"""The outcome of a solve: controls, densities, costs, diagnostics; saving and plotting."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from popocp._version import __version__
from popocp.io import write_atomic, write_controls_csv, write_json, write_npz
from popocp.spec.problem import Problem
from popocp.optimize.solution import Solution
from popocp.optimize.switching import schedule_switching_times

#: Snapshot times as fractions of T: 0.6, 1.2, 1.8, 2.4 and 3 h for the paper (Figs. 4-5).
SNAPSHOT_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.animation import FuncAnimation
    from matplotlib.figure import Figure


def problem_and_controls(source: Result | Problem, controls: np.ndarray | None) -> tuple[Problem, np.ndarray]:
    """``(problem, controls)`` of a Result, or of a Problem with the ``controls`` given for it.

    Raises
    ------
    ValueError
        A Problem without controls, or controls of the wrong shape.
    """
    if isinstance(source, Result):
        return source.problem, source.controls
    if controls is None:
        raise ValueError("controls are required with a Problem (or pass a Result)")
    controls = np.asarray(controls, dtype=float)
    expected = (source.intervals, len(source.controls))
    if controls.shape != expected:
        raise ValueError(f"controls have shape {controls.shape}, the problem needs {expected}")
    return source, controls


@dataclass(frozen=True)
class Start:
    """One start of a multi-start solve, with its own Solution.

    Attributes
    ----------
    label
        Where the start came from (``spec guess``, ``random 1 (seed 0)``, ``best shifted by +3 intervals``, ...).
    J, J_eps
        Eq. (3) and eq. (15) of its optimum on the solve grid.
    solution
        The solver's outcome: controls, status, iterations, cost history and the presolve run.
    """

    label: str
    J: float
    J_eps: float
    solution: Solution

    def summary(self) -> dict[str, Any]:
        """One entry of ``summary.json``'s ``starts``."""
        presolve = self.solution.presolve
        return {"label": self.label, "J": self.J, "J_eps": self.J_eps, "status": self.solution.status,
                "success": self.solution.success, "iterations": self.solution.iterations,
                "presolve": None if presolve is None else {
                    "iterations": presolve.iterations, "status": presolve.status,
                    "J_eps": float(presolve.cost_history[-1, 1])}}


@dataclass(frozen=True)
class Result:
    """A solved (or attempted) problem, like :class:`scipy.optimize.OptimizeResult`.

    Attributes
    ----------
    success, status, message
        Whether the solver converged, its status string and a one-line message.
    controls
        ``(K, C)`` controls, constant on each interval.
    x, y
        Cell centres along x, and along y for a plane problem (else None).
    rho
        ``(N, K + 1, M)`` cell averages at the interval boundaries ``t``; in the
        plane M = nx·ny in the cell order ``i * ny + j`` (see :meth:`density`).
    J, J_eps
        Eq. (3) and eq. (15) on the solve grid.
    J_fine
        J of the same controls re-simulated on ``fine_cells`` cells.
    multipliers
        ``(K, N*M)`` multipliers of the dynamics constraints (see
        popocp.optimize.solution.Solution for the convention).
    starts
        Every start, in the order they ran, each with its own :class:`~popocp.Solution`.
    winner
        Index into ``starts`` of the best start (the largest J^ε), whose controls these are.
    """

    problem: Problem
    method: str
    transcription: str
    success: bool
    status: str
    message: str
    controls: np.ndarray
    x: np.ndarray
    t: np.ndarray
    rho: np.ndarray
    J: float
    J_eps: float
    J_fine: float
    fine_cells: int
    wall_time_s: float
    mass_out: float
    min_density: float
    steps_per_interval: int
    multipliers: np.ndarray = field(repr=False)
    multipliers_source: str = ""
    starts: tuple[Start, ...] = ()
    winner: int = 0
    y: np.ndarray | None = None

    @property
    def iterations(self) -> int:
        """Iterations of the winning start's solver (NCG iterations of a presolve not included).

        ``sum(s.solution.iterations for s in result.starts)`` counts every start.
        """
        return self.starts[self.winner].solution.iterations

    @property
    def cost_history(self) -> np.ndarray | None:
        """``(iterations + 1, 2)``: J and J^ε of the winning start per iteration (indirect method), else None."""
        return self.starts[self.winner].solution.cost_history

    def density(self, state: str | int, index: int) -> np.ndarray:
        """Density of one state at ``t[index]``: ``(M,)`` on an interval, ``(nx, ny)`` in the plane."""
        i = self.problem.state_names.index(state) if isinstance(state, str) else state
        return self.rho[i, index].reshape(self.problem.discretization.shape)

    @property
    def switching_times(self) -> dict[str, list[float]]:
        """Control name → switching times in hours (see :func:`popocp.optimize.switching.switching_times`)."""
        return schedule_switching_times(self.problem, self.controls)

    def summary(self) -> dict[str, Any]:
        """The content of ``summary.json``."""
        return {
            "problem": self.problem.name,
            "J": self.J,
            "J_eps": self.J_eps,
            "J_fine": self.J_fine,
            "status": self.status,
            "success": self.success,
            "message": self.message,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
            "switching_times": self.switching_times,
            "grid": {"cells": self.problem.discretization.cells, "shape": list(self.problem.discretization.shape),
                     "scheme": self.problem.discretization.scheme,
                     "fine_cells": self.fine_cells, "rk4_steps_per_interval": self.steps_per_interval},
            "method": self.method,
            "transcription": self.transcription,
            "mass_out": self.mass_out,
            "min_density": self.min_density,
            "multipliers_source": self.multipliers_source,
            "starts": [s.summary() for s in self.starts],
            "winning_start": self.starts[self.winner].label,
            "spec": self.problem.source,
            "spec_sha256": self.problem.sha256,
            "popocp_version": __version__,
        }

    def save(self, directory: str | Path, figures: bool = True) -> Path:
        """Write ``summary.json``, ``controls.csv``, ``density.npz``, ``spec.yaml`` (and PNG figures) atomically."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        spec = {k: v for k, v in self.problem.data.items() if k != "initial_guess"}
        write_atomic(directory / "spec.yaml", f"# effective spec of this result (from {Path(self.problem.source).name})\n"
                     + yaml.safe_dump(spec, sort_keys=False, allow_unicode=True))
        write_controls_csv(directory / "controls.csv", self.problem.control_names, self.problem.horizon, self.controls)
        arrays = {"x": self.x, "t": self.t, "rho": self.rho, "states": np.array(self.problem.state_names),
                  "shape": np.array(self.problem.discretization.shape), "multipliers": self.multipliers}
        if self.y is not None:
            arrays["y"] = self.y
        if self.cost_history is not None:
            arrays["cost_history"] = self.cost_history
            rows = ["iteration,J,J_eps", *(f"{k},{J:.17g},{Je:.17g}" for k, (J, Je) in enumerate(self.cost_history))]
            write_atomic(directory / "cost_history.csv", "\n".join(rows) + "\n")
        write_npz(directory / "density.npz", **arrays)
        if figures:
            from popocp.plotting import figures as plots

            plots.save_figures(self, directory)
        write_json(directory / "summary.json", self.summary())
        return directory

    def plot(self) -> Figure:
        """Controls (like the paper's Fig. 3) and density snapshots (Figs. 4-5); returns the figure."""
        from popocp.plotting import figures as plots

        return plots.overview(self)

    def plot_controls(self) -> Figure:
        """The controls against time, one panel per control (the paper's Fig. 3)."""
        from popocp.plotting import figures as plots

        return plots.plot_controls(self)

    def plot_density(self) -> Figure:
        """Density snapshots of every state with mass, with the terminal weights (the paper's Figs. 4-5)."""
        from popocp.plotting import figures as plots

        return plots.plot_density(self)

    def animate(self, interval_ms: int = 80, states: Sequence[str | int] | None = None) -> FuncAnimation:
        """Animate the densities over the interval-boundary times ``t``.

        Parameters
        ----------
        interval_ms
            Delay between frames in milliseconds.
        states
            State names or indices to show; default: every state with non-zero density.

        Returns
        -------
        matplotlib.animation.FuncAnimation
            One frame per entry of ``t`` (see :func:`popocp.plotting.animation.animate`).
        """
        from popocp.plotting import animation

        return animation.animate(self, interval_ms=interval_ms, states=states)

    def snapshot_indices(self, fractions: tuple[float, ...] = SNAPSHOT_FRACTIONS) -> list[int]:
        """Indices into ``t`` nearest to the given fractions of T (0.6, 1.2, 1.8, 2.4, 3 h for the paper)."""
        return [int(np.argmin(np.abs(self.t - f * self.problem.horizon))) for f in fractions]
