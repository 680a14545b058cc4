"""Animation of the densities over time: the paper's Figs. 4-5 as a movie.

pyplot is imported only inside :func:`animate`, so importing popocp stays light.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.animation import FuncAnimation

    from popocp.result import Result

#: A state whose density never exceeds this (in absolute value) counts as empty and is not shown by default.
EMPTY_DENSITY = 1e-9


def shown_states(result: Result, states: Sequence[str | int] | None = None) -> list[int]:
    """Indices of the states to draw.

    Parameters
    ----------
    result
        A solved problem.
    states
        State names or indices; ``None`` selects every state whose density is
        not identically zero (above :data:`EMPTY_DENSITY` at some time).

    Returns
    -------
    list of int
        Indices into ``result.problem.states``.

    Raises
    ------
    ValueError
        For an unknown state name or an index out of range, or when nothing is left to show.
    """
    names = result.problem.state_names
    if states is None:
        chosen = [i for i in range(len(names)) if np.max(np.abs(result.rho[i])) > EMPTY_DENSITY]
    else:
        chosen = []
        for item in states:
            if isinstance(item, str):
                if item not in names:
                    raise ValueError(f"unknown state {item!r} (states: {', '.join(names)})")
                chosen.append(names.index(item))
            else:
                index = int(item)
                if not 0 <= index < len(names):
                    raise ValueError(f"state index {index} out of range (0 to {len(names) - 1})")
                chosen.append(index)
    if not chosen:
        raise ValueError("no state to show (every density is zero)")
    return chosen


def animate(result: Result, interval_ms: int = 80, states: Sequence[str | int] | None = None) -> FuncAnimation:
    """Animate the density of each state over the interval-boundary times ``result.t``.

    One panel per state shows its cell averages ``result.rho[i, k]`` against
    the cell centres ``result.x``, with the state's terminal weight as a dashed
    line where it is non-zero; the title shows the current time.

    Parameters
    ----------
    result
        A solved problem (``result.rho`` has shape ``(states, times, cells)``).
    interval_ms
        Delay between frames in milliseconds.
    states
        State names or indices to show; default: every state with non-zero density.

    Returns
    -------
    matplotlib.animation.FuncAnimation
        With one frame per entry of ``result.t``. In a notebook show it with
        ``IPython.display.HTML(anim.to_jshtml())``; save it with
        ``anim.save("density.gif")`` (Pillow) or ``.mp4`` (ffmpeg).

    Examples
    --------
    >>> anim = result.animate()                          # doctest: +SKIP
    >>> from IPython.display import HTML                 # doctest: +SKIP
    >>> HTML(anim.to_jshtml())                           # doctest: +SKIP
    """
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    indices = shown_states(result, states)
    names = result.problem.state_names
    figure, axes = plt.subplots(len(indices), 1, sharex=True, figsize=(7, 2.0 * len(indices) + 0.8),
                                constrained_layout=True, squeeze=False)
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

    def init():
        return update(0)

    return FuncAnimation(figure, update, frames=len(result.t), init_func=init, interval=interval_ms, blit=False)
