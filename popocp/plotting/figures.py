"""Figures: controls (like the paper's Fig. 3) and density snapshots (Figs. 4-5).

On an interval the densities at the snapshot times are curves in one panel per
state; in the plane they are heatmaps, one row per state and one column per
snapshot time, with the state's terminal weight as contour lines and the
obstacle (see :func:`obstacle_mask`) as a grey mask.

pyplot is imported only inside the functions, so importing popocp stays light.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.image import AxesImage

    from popocp.optimize.result import Result
    from popocp.spec.problem import Problem

#: The module that draws: imported inside the functions, on a thread by :func:`preload`, and by the fork server
#: of a local Dask cluster before it forks the workers (:func:`popocp.studies.executor.start_fork_server`).
PYPLOT = "matplotlib.pyplot"

#: A state whose density never exceeds this (in absolute value) counts as empty and is not drawn.
EMPTY_DENSITY = 1e-9

#: Contour levels of a terminal weight in the plane, as fractions of its largest absolute value.
WEIGHT_LEVELS = (0.25, 0.5, 0.75)

#: Points per axis at which a terminal weight in the plane is sampled for its contour lines.
WEIGHT_SAMPLES = 241

#: Colour map of the densities in the plane, and colours of the weight contours and of the obstacle.
DENSITY_CMAP = "viridis"
WEIGHT_COLOR = "C3"
OBSTACLE_COLOR = "0.6"

#: Width in inches of one heatmap panel (its height follows the aspect ratio of the domain).
PANEL_WIDTH = 2.3


def preload() -> None:
    """Import pyplot on a background thread, so that a solve that ends in figures does not wait for it.

    The import then overlaps the solve (whose sparse kernels and Ipopt release
    the GIL); a later ``import matplotlib.pyplot`` waits for it to finish. A preload
    that fails is not reported: the import that needs pyplot runs again where the
    figure is drawn, and fails there with its own error. (Once, in a sweep's
    benchmark run, the thread's import raised ``No module named 'fontTools'``
    while the main thread imported other modules; the sweep's figure was drawn.)
    """
    import threading

    threading.Thread(target=import_quietly, args=(PYPLOT,), daemon=True).start()


def import_quietly(name: str) -> None:
    """Import ``name`` ahead of its use, ignoring a failure (see :func:`preload`)."""
    import contextlib
    import importlib

    with contextlib.suppress(Exception):
        importlib.import_module(name)


#: Margins of :func:`stacked_axes` in inches: (left, right, bottom, top, gap between two axes).
STACK_MARGINS = (0.85, 0.15, 0.5, 0.35, 0.12)


def stacked_axes(rows: int, row_height: float, width: float = 7.0, bottom: float | None = None) -> np.ndarray:
    """A new figure with a column of ``rows`` axes that share x, ``row_height`` inches each.

    The margins are fixed in inches (:data:`STACK_MARGINS`; ``bottom`` in inches instead of its own, for
    taller tick labels) instead of a layout engine's, which would measure every label on each draw: the
    figures of a solve are drawn about twice as fast.
    """
    import matplotlib.pyplot as plt

    left, right, default_bottom, top, gap = STACK_MARGINS
    bottom = default_bottom if bottom is None else bottom
    height = rows * row_height + (rows - 1) * gap + bottom + top
    figure, axes = plt.subplots(rows, 1, sharex=True, figsize=(width, height), squeeze=False)
    figure.subplots_adjust(
        left=left / width,
        right=1 - right / width,
        bottom=bottom / height,
        top=1 - top / height,
        hspace=gap / row_height,
    )
    return axes[:, 0]


def states_with_mass(result: Result) -> list[int]:
    """Indices of the states whose density exceeds :data:`EMPTY_DENSITY` (in absolute value) at some time."""
    return [i for i in range(result.rho.shape[0]) if np.max(np.abs(result.rho[i])) > EMPTY_DENSITY]


def plot_controls(result: Result, axes: Sequence[Axes] | None = None) -> Figure:
    """Step plot of every control against time (Fig. 3)."""

    controls = result.problem.controls
    if axes is None:
        axes = list(stacked_axes(len(controls), 1.4))
    axes = np.atleast_1d(axes)  # type: ignore[arg-type, assignment]  # an array of Axes from here on
    for i, (ax, control) in enumerate(zip(axes, controls)):
        ax.stairs(result.controls[:, i], result.t, baseline=None, color=f"C{i}")
        ax.set_ylabel(control.name)
        ax.set_ylim(
            control.lower - 0.1 * (control.upper - control.lower), control.upper + 0.1 * (control.upper - control.lower)
        )
        for switch in result.switching_times[control.name]:
            ax.axvline(switch, color="0.6", lw=0.8, ls=":")
    axes[-1].set_xlabel("t [h]")
    axes[0].set_title(f"{result.problem.name}: J = {result.J:.5f}, J_fine = {result.J_fine:.5f}")
    return axes[0].figure  # type: ignore[return-value]  # a SubFigure only for axes given in one (figure_result)


def plot_density(result: Result, axes: Sequence[Axes] | np.ndarray | None = None) -> Figure:
    """Density of every state with non-zero mass at the snapshot times (Figs. 4-5), with the weights.

    Parameters
    ----------
    result
        A solved problem.
    axes
        Where to draw; default: a new figure. On an interval one axes per state
        with mass (curves of every snapshot time and the weight, dashed); in the
        plane a ``(states with mass, snapshot times)`` grid of axes, each a
        heatmap of the cell averages (see :func:`plane_heatmap`), with one
        colour scale and colour bar per state.

    Returns
    -------
    matplotlib.figure.Figure
        The figure of the axes.
    """
    if result.problem.dimension == 2:
        return _plot_density_plane(result, axes)

    names = result.problem.state_names
    shown = states_with_mass(result)
    if axes is None:
        axes = list(stacked_axes(len(shown), 2.0))
    axes = np.atleast_1d(axes)  # type: ignore[arg-type]  # an array of Axes from here on
    fine_x = np.linspace(result.problem.lower, result.problem.upper, 2001)
    for ax, i in zip(axes, shown):
        for j, index in enumerate(result.snapshot_indices()):
            ax.plot(result.x, result.rho[i, index], color=f"C{j}", label=f"t = {result.t[index]:.2f} h")
        weight = result.problem.states[i].weight(x=fine_x)
        if np.any(weight):
            ax.plot(fine_x, weight, color="k", ls="--", lw=0.8, label=f"w ({names[i]})")
        ax.set_ylabel(f"ρ ({names[i]})")
        ax.legend(fontsize="small", ncols=2)
    axes[-1].set_xlabel("x")
    return axes[0].figure


def _plot_density_plane(result: Result, axes: Sequence[Axes] | np.ndarray | None) -> Figure:
    """Heatmaps of the states with mass (rows) at the snapshot times (columns)."""
    import matplotlib.pyplot as plt

    problem, shown, snapshots = result.problem, states_with_mass(result), result.snapshot_indices()
    if axes is None:
        width, height = panel_size(problem)
        _, axes = plt.subplots(
            len(shown),
            len(snapshots),
            sharex=True,
            sharey=True,
            squeeze=False,
            figsize=(width * len(snapshots) + 1.2, height * len(shown) + 0.8),
            constrained_layout=True,
        )
    axes = np.asarray(axes, dtype=object).reshape(len(shown), len(snapshots))
    mask = obstacle_mask(problem)
    for row, i in zip(axes, shown):
        scale = colour_scale(result.rho[i, snapshots])
        weight = weight_samples(problem, i)
        for ax, index in zip(row, snapshots):
            image = plane_heatmap(ax, problem, result.density(i, index), scale, weight, mask)
            ax.set_title(f"t = {result.t[index]:.2f} h", fontsize="medium")
        row[0].set_ylabel("y")
        row[0].figure.colorbar(image, ax=list(row), label=f"ρ ({problem.state_names[i]})", shrink=0.9)
    for ax in axes[-1]:
        ax.set_xlabel("x")
    axes[0, 0].figure.suptitle(f"{problem.name}: density; {plane_legend(problem, mask)}", fontsize="medium")
    return axes[0, 0].figure


def panel_size(problem: Problem) -> tuple[float, float]:
    """Width and height in inches of one heatmap panel (with its title) for the problem's rectangle."""
    (x0, x1), (y0, y1) = problem.domain
    return PANEL_WIDTH, float(np.clip(PANEL_WIDTH * (y1 - y0) / (x1 - x0), 1.0, 2.5 * PANEL_WIDTH)) + 0.4


def colour_scale(values: np.ndarray) -> Normalize:
    """A linear colour scale from ``min(0, min(values))`` to ``max(values)``."""
    from matplotlib.colors import Normalize

    low = min(0.0, float(np.min(values)))
    return Normalize(vmin=low, vmax=max(float(np.max(values)), low + EMPTY_DENSITY))


def obstacle_mask(problem: Problem) -> np.ndarray:
    """The obstacle of a plane problem: the cells where no state moves.

    A state *moves somewhere* when a component of its velocity is non-zero at
    some cell centre; the obstacle is the set of cells at whose centre every
    such state has zero velocity (e.g. the wall of ``problems/plane_gather.yaml``,
    where every velocity is set to 0). Empty when no state moves at all.

    Parameters
    ----------
    problem
        A problem in the plane.

    Returns
    -------
    numpy.ndarray
        ``(nx, ny)`` booleans, like :meth:`popocp.optimize.result.Result.density`.
    """
    X, Y = problem.grid().centers
    moving = []
    for state in problem.states:
        components = [np.broadcast_to(np.asarray(v(x=X, y=Y), dtype=float), X.shape) for v in state.velocity]
        moves = np.any(np.array(components) != 0, axis=0)
        if np.any(moves):
            moving.append(moves)
    if not moving:
        return np.zeros(X.shape, dtype=bool)
    return ~np.any(moving, axis=0)


def weight_samples(problem: Problem, state: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The terminal weight of a state on a fine grid, for contour lines; None where it is constant.

    Returns
    -------
    tuple of numpy.ndarray or None
        ``(X, Y, W)``, each ``(WEIGHT_SAMPLES, WEIGHT_SAMPLES)`` with x along
        the columns (as :func:`matplotlib.pyplot.contour` expects).
    """
    (x0, x1), (y0, y1) = problem.domain
    X, Y = np.meshgrid(np.linspace(x0, x1, WEIGHT_SAMPLES), np.linspace(y0, y1, WEIGHT_SAMPLES))
    W = np.broadcast_to(np.asarray(problem.states[state].weight(x=X, y=Y), dtype=float), X.shape)
    return None if np.ptp(W) == 0 else (X, Y, W)


def weight_levels(weight: np.ndarray) -> list[float]:
    """Contour levels :data:`WEIGHT_LEVELS` of the largest |w|, on the sides (positive, negative) that ``w`` takes."""
    top = float(np.max(np.abs(weight)))
    negative = [-f * top for f in reversed(WEIGHT_LEVELS)] if np.min(weight) < 0 else []
    positive = [f * top for f in WEIGHT_LEVELS] if np.max(weight) > 0 else []
    return negative + positive


def plane_heatmap(
    ax: Axes,
    problem: Problem,
    density: np.ndarray,
    scale: Normalize,
    weight: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    mask: np.ndarray | None = None,
) -> AxesImage:
    """Draw a density in the plane as a heatmap with the weight contours and the obstacle.

    Parameters
    ----------
    ax
        Where to draw.
    problem
        The problem (for its rectangle).
    density
        ``(nx, ny)`` values on equal cells of the problem's rectangle, such as the
        cell averages of :meth:`popocp.optimize.result.Result.density` or the bins
        of a robot histogram; each cell is drawn as one flat rectangle
        (transposed, origin lower left).
    scale
        The colour scale (see :func:`colour_scale`).
    weight
        ``(X, Y, W)`` from :func:`weight_samples`, drawn as contour lines at
        :func:`weight_levels` (negative levels dashed); None draws none.
    mask
        Obstacle cells (see :func:`obstacle_mask`) over the problem's rectangle,
        drawn grey; None draws none. Its grid need not be that of ``density``.

    Returns
    -------
    matplotlib.image.AxesImage
        The density image (the first image of ``ax``; update it with ``set_data(density.T)``).
    """
    from matplotlib.colors import ListedColormap

    (x0, x1), (y0, y1) = problem.domain
    extent = (x0, x1, y0, y1)
    image = ax.imshow(
        density.T, origin="lower", extent=extent, cmap=DENSITY_CMAP, norm=scale, interpolation="nearest", aspect="equal"
    )
    if weight is not None:
        ax.contour(*weight, levels=weight_levels(weight[2]), colors=WEIGHT_COLOR, linewidths=0.9)
    if mask is not None and np.any(mask):
        ax.imshow(
            np.ma.masked_array(np.ones(mask.T.shape), mask=~mask.T),
            origin="lower",
            extent=extent,
            cmap=ListedColormap([OBSTACLE_COLOR]),
            interpolation="nearest",
            aspect="equal",
        )
    return image


def plane_legend(problem: Problem, mask: np.ndarray) -> str:
    """What the contour lines and the grey cells of :func:`plane_heatmap` mean, for a title."""
    percent = "/".join(f"{100 * f:g}" for f in WEIGHT_LEVELS)
    parts = [f"lines: terminal weight at {percent} % of its max"]
    if np.any(mask):
        parts.append("grey: obstacle (no state moves)")
    return "; ".join(parts)


def overview(result: Result) -> Figure:
    """Controls and densities in one figure: the controls on the left, the densities on the right."""
    import matplotlib.pyplot as plt

    n_controls = len(result.problem.controls)
    shown = len(states_with_mass(result))
    if result.problem.dimension == 2:
        columns = len(result.snapshot_indices())
        width, height = panel_size(result.problem)
        figure = plt.figure(
            figsize=(7 + width * columns + 1.2, max(2.0 * n_controls, height * shown) + 1.0), constrained_layout=True
        )
        left, right = figure.subfigures(1, 2, width_ratios=(7, width * columns + 1.2))  # type: ignore[misc]  # 2 here
        density_axes = right.subplots(shown, columns, sharex=True, sharey=True, squeeze=False)
    else:
        figure = plt.figure(figsize=(12, max(2.0 * n_controls, 2.4 * shown) + 0.8), constrained_layout=True)
        left, right = figure.subfigures(1, 2)  # type: ignore[misc]  # an array of 2 here
        density_axes = right.subplots(shown, 1, sharex=True)
    plot_controls(result, left.subplots(n_controls, 1, sharex=True))
    plot_density(result, density_axes)
    return figure


def save_figure(figure: Figure, path: Path) -> None:
    """Write a figure as PNG atomically and close it."""
    import io

    import matplotlib.pyplot as plt

    from popocp.io import write_atomic

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    plt.close(figure)
    write_atomic(Path(path), buffer.getvalue())


def save_figures(result: Result, directory: Path) -> None:
    """Write ``controls.png`` and ``density.png`` into ``directory``."""
    for name, make in (("controls.png", plot_controls), ("density.png", plot_density)):
        save_figure(make(result), Path(directory) / name)
