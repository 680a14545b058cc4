"""Figures: controls (like the paper's Fig. 3) and density snapshots (Figs. 4-5).

pyplot is imported only inside the functions, so importing popocp stays light.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from popocp.result import Result


def preload() -> None:
    """Import pyplot on a background thread, so that a solve that ends in figures does not wait for it.

    The import then overlaps the solve (whose sparse kernels and Ipopt release
    the GIL); a later ``import matplotlib.pyplot`` waits for it to finish.
    """
    import importlib
    import threading

    threading.Thread(target=importlib.import_module, args=("matplotlib.pyplot",), daemon=True).start()


def plot_controls(result: Result, axes: Sequence[Axes] | None = None) -> Figure:
    """Step plot of every control against time (Fig. 3)."""
    import matplotlib.pyplot as plt

    controls = result.problem.controls
    if axes is None:
        _, axes = plt.subplots(len(controls), 1, sharex=True, figsize=(7, 1.6 * len(controls) + 0.6),
                               constrained_layout=True)
    axes = np.atleast_1d(axes)
    for i, (ax, control) in enumerate(zip(axes, controls)):
        ax.stairs(result.controls[:, i], result.t, baseline=None, color=f"C{i}")
        ax.set_ylabel(control.name)
        ax.set_ylim(control.lower - 0.1 * (control.upper - control.lower),
                    control.upper + 0.1 * (control.upper - control.lower))
        for switch in result.switching_times[control.name]:
            ax.axvline(switch, color="0.6", lw=0.8, ls=":")
    axes[-1].set_xlabel("t [h]")
    axes[0].set_title(f"{result.problem.name}: J = {result.J:.5f}, J_fine = {result.J_fine:.5f}")
    return axes[0].figure


def plot_density(result: Result, axes: Sequence[Axes] | None = None) -> Figure:
    """Density of every state with non-zero mass at the snapshot times (Figs. 4-5), with the weights."""
    import matplotlib.pyplot as plt

    names = result.problem.state_names
    shown = [i for i in range(len(names)) if np.max(np.abs(result.rho[i])) > 1e-9]
    if axes is None:
        _, axes = plt.subplots(len(shown), 1, sharex=True, figsize=(7, 2.2 * len(shown) + 0.6), constrained_layout=True)
    axes = np.atleast_1d(axes)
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


def overview(result: Result) -> Figure:
    """Controls and densities in one figure."""
    import matplotlib.pyplot as plt

    n_controls = len(result.problem.controls)
    shown = sum(np.max(np.abs(result.rho[i])) > 1e-9 for i in range(result.rho.shape[0]))
    figure = plt.figure(figsize=(12, max(2.0 * n_controls, 2.4 * shown) + 0.8), constrained_layout=True)
    left, right = figure.subfigures(1, 2)
    plot_controls(result, left.subplots(n_controls, 1, sharex=True))
    plot_density(result, right.subplots(shown, 1, sharex=True))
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
