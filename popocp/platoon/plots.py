"""Figures and the animation of platoon runs.

Each figure takes the runs of one scenario (the scenario's own combination
first, then those of ``compare``) and draws one panel per run, or one line
per run where lines compare better. pyplot is imported only inside the
functions, so importing :mod:`popocp.platoon` stays light.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from popocp.platoon.scenario import Waypoints
    from popocp.platoon.simulate import Run
    from popocp.platoon.tasks import ObstacleAvoidance, VehicleAvoidance

#: σ_min below this is drawn at this value on the log axes (σ_min is exactly 0 on a singular task).
SIGMA_FLOOR = 1e-12

#: Colour of the obstacles.
OBSTACLE_COLOR = "0.6"

#: Frames per second and resolution of the animation.
FPS = 10
DPI = 72


def _grid(count: int, width: float = 4.6, height: float = 3.4, columns: int = 3) -> tuple[Figure, np.ndarray]:
    import matplotlib.pyplot as plt

    cols = min(count, columns)
    rows = -(-count // cols)
    figure, axes = plt.subplots(
        rows, cols, figsize=(width * cols, height * rows), squeeze=False, constrained_layout=True
    )
    for ax in axes.flat[count:]:
        ax.set_visible(False)
    return figure, axes.flat[:count]


def _title(run: Run) -> str:
    diverged = run.diverged_at
    if diverged is None:
        return run.references.combination.label
    return f"{run.references.combination.label} ({run.diverged_stage} diverged at t = {diverged:g} s)"


def _extent(run: Run) -> tuple[tuple[float, float], tuple[float, float]]:
    """Axis limits around the vehicles' paths, the obstacles and the barycenter waypoints."""
    points: list[np.ndarray] = [run.positions.reshape(-1, 2)]
    for obstacle in run.scenario.obstacles:
        points.append(obstacle.center + obstacle.radius * np.array([[-1, -1], [1, 1]]))
    for entry in run.scenario.levels:
        if entry.kind == "barycenter":
            points.append(cast("Waypoints", entry.desired).values)  # a barycenter's reference
    stacked = np.vstack(points)
    low, high = stacked.min(axis=0) - 1.0, stacked.max(axis=0) + 1.0
    return (low[0], high[0]), (low[1], high[1])


def _aspect(run: Run) -> float:
    """Height over width of the run's extent, kept within [0.4, 1.2] for the figure size."""
    (x0, x1), (y0, y1) = _extent(run)
    return min(max((y1 - y0) / (x1 - x0), 0.4), 1.2)


def _scene(ax: Axes, run: Run) -> None:
    """Obstacles, the desired barycenter path and equal axes with the run's extent."""
    from matplotlib import patches

    for obstacle in run.scenario.obstacles:
        circle = patches.Circle(obstacle.center, obstacle.radius, color=OBSTACLE_COLOR, zorder=1)  # type: ignore[arg-type]
        ax.add_patch(circle)
    for entry in run.scenario.levels:
        if entry.kind == "barycenter":
            path = np.array([entry.desired(t)[0] for t in np.linspace(0.0, run.scenario.duration, 200)])
            ax.plot(*path.T, color="k", lw=0.8, ls=":", label="desired barycenter")
            ax.plot(*cast("Waypoints", entry.desired).values.T, "k+", ms=7)
    xlim, ylim = _extent(run)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_trajectories(runs: Sequence[Run]) -> Figure:
    """XY paths of vehicles (solid) and references (dashed), obstacles, and the platoon at the snapshot times."""
    figure, axes = _grid(len(runs), width=5.2, height=5.2 * _aspect(runs[0]) + 0.9)
    for ax, run in zip(axes, runs):
        _scene(ax, run)
        refs = run.references
        for i in range(run.scenario.vehicles.count):
            ax.plot(*refs.position[:, i].T, color=f"C{i}", lw=0.7, ls="--", alpha=0.7)
            ax.plot(*run.positions[:, i].T, color=f"C{i}", lw=1.2)
        for time in run.scenario.snapshots:
            k = min(round(time / run.scenario.dt), len(run.t) - 1)
            ax.scatter(
                *run.positions[k].T,
                c=[f"C{i}" for i in range(run.scenario.vehicles.count)],
                s=18,
                zorder=3,
                edgecolors="k",
                linewidths=0.4,
            )
            if run.scenario.vehicles.kind == "unicycle":
                heading = np.array([tr.state[k, 2] for tr in run.tracks])
                ax.quiver(
                    *run.positions[k].T, np.cos(heading), np.sin(heading), angles="xy", scale=30, width=0.003, zorder=3
                )
            ax.annotate(
                f"{run.t[k]:g} s",
                run.positions[k].mean(axis=0),
                textcoords="offset points",
                xytext=(0, 10),
                ha="center",
                fontsize=7,
            )
        ax.set_title(_title(run), fontsize=9)
    return figure


def plot_task_errors(runs: Sequence[Run]) -> Figure:
    """Per level, ‖σ_d − σ‖ (avoidance: depth inside the threshold) against time."""
    figure, axes = _grid(len(runs))
    for ax, run in zip(axes, runs):
        refs = run.references
        for j, name in enumerate(refs.names):
            ax.plot(refs.t, refs.errors[:, j], label=name, color=f"C{j}")
        ax.set_yscale("log", nonpositive="mask")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("task error")
        ax.set_title(_title(run), fontsize=9)
        ax.legend(fontsize=7)
    return figure


def plot_distances(runs: Sequence[Run]) -> Figure:
    """Smallest distance of a vehicle to an obstacle's boundary, and between two vehicles, against time."""
    import matplotlib.pyplot as plt

    figure, (margin_ax, separation_ax) = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
    scenario = runs[0].scenario
    for r, run in enumerate(runs):
        margin_ax.plot(run.t, run.obstacle_margin(), color=f"C{r}", label=run.references.combination.label)
        separation_ax.plot(run.t, run.separation(), color=f"C{r}", label=run.references.combination.label)
    radius = scenario.vehicles.radius
    margin_ax.axhline(radius, color="r", lw=0.8, ls="--", label="contact (body radius)")
    separation_ax.axhline(2 * radius, color="r", lw=0.8, ls="--", label="contact (2 body radii)")
    for entry in scenario.levels:
        ax = margin_ax if entry.kind == "obstacle_avoidance" else separation_ax if entry.avoidance else None
        if ax is not None:
            ax.axhline(cast("ObstacleAvoidance | VehicleAvoidance", entry.task).threshold, color="0.4", lw=0.8, ls=":")
    margin_ax.set_title("obstacle margin (center to boundary; dotted: avoidance threshold)", fontsize=9)
    separation_ax.set_title("minimum inter-vehicle distance (dotted: avoidance threshold)", fontsize=9)
    for ax in (margin_ax, separation_ax):
        ax.set_xlabel("t [s]")
        ax.set_ylabel("[m]")
        ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
        ax.legend(fontsize=7)
    return figure


def plot_conditioning(runs: Sequence[Run]) -> Figure:
    """Per run and level, σ_min of the inverted matrix and the damping used, against time."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(
        len(runs), 2, figsize=(11, 2.6 * len(runs) + 0.4), squeeze=False, constrained_layout=True
    )
    for (sigma_ax, damping_ax), run in zip(axes, runs):
        refs = run.references
        for j, name in enumerate(refs.names):
            sigma_ax.plot(refs.t, np.maximum(refs.sigma_min[:, j], SIGMA_FLOOR), color=f"C{j}", label=name)
            damping_ax.plot(refs.t, refs.damping[:, j], color=f"C{j}", label=name)
        sigma_ax.set_yscale("log")
        sigma_ax.set_ylabel(f"σ_min (≥ {SIGMA_FLOOR:g})")
        damping_ax.set_ylabel("damping λ")
        sigma_ax.set_title(_title(run), fontsize=9)
        sigma_ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    return figure


def plot_tracking(run: Run) -> Figure:
    """Stage 2 of one run: every vehicle's tracking error, speed and (for unicycles) turn rate, with the limits."""
    import matplotlib.pyplot as plt

    vehicles = run.scenario.vehicles
    unicycle = vehicles.kind == "unicycle"
    figure, axes = plt.subplots(1, 3 if unicycle else 2, figsize=(13 if unicycle else 9, 3.6), constrained_layout=True)
    for i, tr in enumerate(run.tracks):
        axes[0].plot(tr.t, tr.error, color=f"C{i}", label=f"vehicle {i}")
        axes[1].plot(tr.t[:-1], tr.speed, color=f"C{i}")
        if unicycle:
            axes[2].plot(tr.t[:-1], tr.command[:, 1], color=f"C{i}")
    axes[0].set_yscale("log", nonpositive="mask")
    axes[0].set_ylabel("tracking error [m]")
    axes[0].legend(fontsize=7)
    axes[1].axhline(vehicles.max_speed, color="r", lw=0.8, ls="--")
    axes[1].set_ylabel("speed [m/s]")
    if unicycle:
        for sign in (1, -1):
            axes[2].axhline(sign * vehicles.max_turn_rate, color="r", lw=0.8, ls="--")
        axes[2].set_ylabel("turn rate [rad/s]")
    for ax in axes:
        ax.set_xlabel("t [s]")
    figure.suptitle(f"tracking ({run.scenario.tracking.controller}), {_title(run)}", fontsize=9)
    return figure


def plot_speeds(runs: Sequence[Run]) -> Figure:
    """The largest reference speed over the vehicles against time, for every run, with the vehicles' limit."""
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(7, 3.8), constrained_layout=True)
    for r, run in enumerate(runs):
        ax.plot(run.t, run.references.speed.max(axis=1), color=f"C{r}", label=_title(run))
    ax.axhline(runs[0].scenario.vehicles.max_speed, color="r", lw=0.8, ls="--", label="vehicle speed limit")
    ax.set_yscale("log", nonpositive="mask")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("peak reference speed [m/s]")
    ax.legend(fontsize=7)
    return figure


def save_animation(run: Run, path: Path) -> None:
    """Write a GIF of the vehicles (filled) and their references (hollow) moving, atomically.

    ``run.scenario.frames`` frames, equally spaced in time, at :data:`FPS` frames
    per second. The static scene is drawn once and each frame only redraws the
    moving artists on a copy of it (blitting); Pillow writes the GIF.
    """
    import matplotlib.pyplot as plt
    from PIL import Image

    from popocp.io import write_atomic

    figure, ax = plt.subplots(figsize=(6, 6 * _aspect(run) + 0.9), dpi=DPI)
    _scene(ax, run)
    n = run.scenario.vehicles.count
    colors = [f"C{i}" for i in range(n)]
    trails = [ax.plot([], [], color=colors[i], lw=0.8, animated=True)[0] for i in range(n)]
    x, y = run.positions[0].T
    vehicles = ax.scatter(x, y, c=colors, s=24, zorder=3, edgecolors="k", linewidths=0.4, animated=True)
    x, y = run.references.position[0].T
    targets = ax.scatter(x, y, facecolors="none", edgecolors=colors, s=40, zorder=3, animated=True)
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=8, animated=True)
    ax.set_title(run.references.combination.label, fontsize=9)
    figure.tight_layout()
    canvas = cast("FigureCanvasAgg", figure.canvas)  # MPLBACKEND=Agg or the file backends
    canvas.draw()
    background = canvas.copy_from_bbox(figure.bbox)
    images = []
    for k in np.unique(np.linspace(0, len(run.t) - 1, run.scenario.frames).round().astype(int)):
        canvas.restore_region(background)
        for i, trail in enumerate(trails):
            trail.set_data(*run.positions[: k + 1, i].T)
        vehicles.set_offsets(run.positions[k])
        targets.set_offsets(run.references.position[k])
        clock.set_text(f"t = {run.t[k]:.1f} s")
        for artist in (*trails, vehicles, targets, clock):
            ax.draw_artist(artist)
        images.append(Image.frombuffer("RGBA", canvas.get_width_height(), bytes(canvas.buffer_rgba())).convert("RGB"))
    plt.close(figure)
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / FPS), loop=0)
    write_atomic(Path(path), buffer.getvalue())
