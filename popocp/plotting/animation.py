"""Animation of the densities over time: the paper's Figs. 4-5 as a movie.

On an interval every state is a curve; in the plane a heatmap (see
:func:`popocp.plotting.figures.plane_heatmap`). :func:`movie` builds the
figure and its frame function; :func:`animate` wraps them in a
:class:`matplotlib.animation.FuncAnimation` and :func:`save_gif` writes their
frames. pyplot is imported only inside the functions that draw, so importing
popocp stays light.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from popocp.errors import quote, whole_number
from popocp.plotting import figures as plots
from popocp.spec.limits import MAX_ANIMATION_FRAMES

if TYPE_CHECKING:
    from matplotlib.animation import FuncAnimation
    from matplotlib.artist import Artist
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from popocp.optimize.result import Result

#: Heatmap panels per row of an animation in the plane.
PLANE_COLUMNS = 3

#: What a frame function returns: the artists it changed.
Update = Callable[[int], tuple["Artist", ...]]


def shown_states(result: Result, states: Sequence[str | int] | None = None) -> list[int]:
    """Indices of the states to draw.

    Parameters
    ----------
    result
        A solved problem.
    states
        State names or indices (one name alone is one state); ``None`` selects every state whose density is
        not identically zero (above :data:`popocp.plotting.figures.EMPTY_DENSITY` at some time).

    Returns
    -------
    list of int
        Indices into ``result.problem.states``.

    Raises
    ------
    ValueError
        For an unknown state name or an index out of range, or when nothing is left to show.
    TypeError
        For an item that is neither a name nor a whole-number index.
    """
    names = result.problem.state_names
    if states is None:
        chosen = plots.states_with_mass(result)
    else:
        chosen = []
        for item in [states] if isinstance(states, str) else states:
            if isinstance(item, str):
                if item not in names:
                    raise ValueError(f"unknown state {item!r} (states: {', '.join(names)})")
                chosen.append(names.index(item))
            else:
                if not whole_number(item):
                    raise TypeError(f"a state is a name or a whole-number index, not {quote(item)}")
                index = int(item)
                if not 0 <= index < len(names):
                    raise ValueError(f"state index {index} out of range (0 to {len(names) - 1})")
                chosen.append(index)
    if not chosen:
        raise ValueError("no state to show (every density is zero)")
    return chosen


def animate(result: Result, interval_ms: int = 80, states: Sequence[str | int] | None = None) -> FuncAnimation:
    """Animate the density of each state over the interval-boundary times ``result.t``.

    On an interval one panel per state shows its cell averages
    ``result.rho[i, k]`` against the cell centres ``result.x``, with the
    state's terminal weight as a dashed line where it is non-zero; the title
    shows the current time.

    In the plane one heatmap panel per state (up to :data:`PLANE_COLUMNS` in a
    row) shows its cell averages ``result.density(i, k)`` with x to the right
    and y up, on one colour scale over the whole horizon (with a colour bar);
    the state's terminal weight is drawn as contour lines and the obstacle
    (:func:`popocp.plotting.figures.obstacle_mask`) in grey; the figure title shows the
    current time.

    Parameters
    ----------
    result
        A solved problem (``result.rho`` has shape ``(states, times, cells)``).
    interval_ms
        Delay between frames in milliseconds.
    states
        State names or indices to show; default: every state with non-zero
        density, in both dimensions.

    Returns
    -------
    matplotlib.animation.FuncAnimation
        With one frame per entry of ``result.t``. In a notebook show it with
        ``IPython.display.HTML(anim.to_jshtml())``; save it with
        ``anim.save("density.gif")`` (Pillow) or ``.mp4`` (ffmpeg).

    Raises
    ------
    ValueError
        For an ``interval_ms`` that is not a positive number, and as :func:`shown_states`.

    Examples
    --------
    >>> anim = result.animate()                          # doctest: +SKIP
    >>> from IPython.display import HTML                 # doctest: +SKIP
    >>> HTML(anim.to_jshtml())                           # doctest: +SKIP
    """
    from matplotlib.animation import FuncAnimation

    if not (isinstance(interval_ms, numbers.Real) and not isinstance(interval_ms, bool) and 0 < interval_ms < math.inf):
        raise ValueError(f"interval_ms must be a positive number of milliseconds (got {quote(interval_ms)})")
    figure, update = movie(result, states)

    def init():
        return update(0)

    return FuncAnimation(figure, update, frames=len(result.t), init_func=init, interval=interval_ms, blit=False)


def movie(result: Result, states: Sequence[str | int] | None = None) -> tuple[Figure, Update]:
    """The figure of :func:`animate` and its frame function, without the animation around them.

    Parameters
    ----------
    result
        A solved problem.
    states
        State names or indices to show (see :func:`shown_states`).

    Returns
    -------
    figure : matplotlib.figure.Figure
        The figure at the first time ``result.t[0]``, laid out once for every frame: its constrained layout is
        run for that frame and then switched off, since the frames differ only in their data and title. (Laid
        out again at every frame, a 101-frame ``to_jshtml()`` of a 32 × 32 plane result took 89 s instead of
        47 s on the development machine.)
    update : callable
        ``update(k)`` redraws the figure at the time ``result.t[k]`` and returns
        the artists it changed: per shown state its line (on an interval) or
        image (in the plane), then the title text.

    Raises
    ------
    ValueError
        As :func:`shown_states`, or for more than :data:`~popocp.spec.limits.MAX_ANIMATION_FRAMES` frames.
    """
    check_frames(len(result.t))
    indices = shown_states(result, states)
    layout = _plane_movie if result.problem.dimension == 2 else _line_movie
    figure, update = layout(result, indices)
    update(0)
    engine = figure.get_layout_engine()
    if engine is not None:
        engine.execute(figure)
    figure.set_layout_engine("none")
    return figure, update


def check_frames(frames: int) -> None:
    """Refuse an animation of more than :data:`~popocp.spec.limits.MAX_ANIMATION_FRAMES` frames (ValueError)."""
    if frames > MAX_ANIMATION_FRAMES:
        raise ValueError(
            f"an animation has one frame per interval boundary: {frames:,} frames, above the limit of "
            f"{MAX_ANIMATION_FRAMES:,} (at most {MAX_ANIMATION_FRAMES - 1:,} intervals)"
        )


def _line_movie(result: Result, indices: list[int]) -> tuple[Figure, Update]:
    """The figure and frame function of an animation on an interval: one curve panel per state."""
    import matplotlib.pyplot as plt

    names = result.problem.state_names
    figure, axes = plt.subplots(
        len(indices), 1, sharex=True, figsize=(7, 2.0 * len(indices) + 0.8), constrained_layout=True, squeeze=False
    )
    axes = axes[:, 0]
    fine_x = np.linspace(result.problem.lower, result.problem.upper, 2001)
    lines = []
    for ax, i in zip(axes, indices):
        (line,) = ax.plot(result.x, result.rho[i, 0], color=f"C{i}", label=f"ρ ({names[i]})")
        lines.append(line)
        weight = np.asarray(result.problem.states[i].weight(x=fine_x), dtype=float) * np.ones_like(fine_x)
        top = float(np.max(result.rho[i]))
        if np.any(weight):
            ax.plot(fine_x, weight, color="k", ls="--", lw=0.8, label=f"w ({names[i]})")
            top = max(top, float(np.max(weight)))
        bottom = min(0.0, float(np.min(result.rho[i])))
        ax.set_ylim(bottom - 0.05 * (top - bottom), top + 0.05 * (top - bottom) + 1e-12)
        ax.set_xlim(result.problem.lower, result.problem.upper)
        ax.set_ylabel(f"ρ ({names[i]})")
        ax.legend(fontsize="small", loc="upper right")
    axes[-1].set_xlabel("x")
    title = axes[0].set_title("")

    def update(frame: int):
        for line, i in zip(lines, indices):
            line.set_ydata(result.rho[i, frame])
        title.set_text(f"{result.problem.name}: t = {result.t[frame]:.2f} h")
        return (*lines, title)

    return figure, update


def _plane_movie(result: Result, indices: list[int]) -> tuple[Figure, Update]:
    """The figure and frame function of an animation in the plane: one heatmap panel per state."""
    import matplotlib.pyplot as plt

    problem = result.problem
    columns = min(len(indices), PLANE_COLUMNS)
    rows = math.ceil(len(indices) / columns)
    _, height = plots.panel_size(problem)
    figure, axes = plt.subplots(
        rows,
        columns,
        squeeze=False,
        constrained_layout=True,
        figsize=((plots.PANEL_WIDTH + 0.9) * columns + 0.4, height * rows + 0.6),
    )
    for ax in axes.flat[len(indices) :]:
        figure.delaxes(ax)
    mask = plots.obstacle_mask(problem)
    images = []
    for ax, i in zip(axes.flat, indices):
        image = plots.plane_heatmap(
            ax, problem, result.density(i, 0), plots.colour_scale(result.rho[i]), plots.weight_samples(problem, i), mask
        )
        figure.colorbar(image, ax=ax, shrink=0.9)
        ax.set_title(f"ρ ({problem.state_names[i]})", fontsize="medium")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        images.append(image)
    title = figure.suptitle("", fontsize="medium")
    legend = plots.plane_legend(problem, mask)

    def update(frame: int):
        for image, i in zip(images, indices):
            image.set_data(result.density(i, frame).T)
        title.set_text(f"{problem.name}: t = {result.t[frame]:.2f} h\n{legend}")
        return (*images, title)

    return figure, update


def save_gif(result: Result, path: Path, interval_ms: int = 80) -> Path:
    """Write the frames of :func:`movie` (every state with mass) as a GIF, atomically.

    Each frame is drawn once, with the first frame's layout (:func:`movie`), and Pillow (matplotlib's
    own image dependency) assembles the GIF in memory before it is written.
    """
    import io

    import matplotlib.pyplot as plt
    from PIL import Image

    from popocp.io import write_atomic

    figure, update = movie(result)
    try:
        frames = []
        for index in range(len(result.t)):
            update(index)
            figure.canvas.draw()
            canvas = cast("FigureCanvasAgg", figure.canvas)  # MPLBACKEND=Agg or the file backends
            frames.append(Image.fromarray(np.asarray(canvas.buffer_rgba())).convert("RGB"))
    finally:
        plt.close(figure)
    buffer = io.BytesIO()
    frames[0].save(buffer, format="GIF", save_all=True, append_images=frames[1:], duration=interval_ms, loop=0)
    write_atomic(Path(path), buffer.getvalue())
    return Path(path)
