"""Figure of a minimum-principle check (:mod:`popocp.analysis.pmp`): every control against its switching function."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from popocp.analysis.pmp import CheckReport


def plot_check(report: CheckReport) -> Figure:
    """``u_c`` and ``I_c`` on shared time axes, one panel per control.

    Each panel draws the control as steps over the control intervals (left
    axis, within its bounds plus a 10 % margin) and its switching function
    ``I_c(t)`` as a black line with the zero line (right axis); the intervals
    that violate the minimum principle are shaded red. The title is the
    report's verdict.

    Parameters
    ----------
    report
        The outcome of :func:`popocp.analysis.pmp.check`.

    Returns
    -------
    matplotlib.figure.Figure
        A new figure.
    """
    import matplotlib.pyplot as plt

    problem = report.problem
    n = len(report.controls_checked)
    figure, axes = plt.subplots(n, 1, sharex=True, figsize=(7, 2.0 * n + 0.6), constrained_layout=True)
    axes = np.atleast_1d(axes)
    edges = np.linspace(0, problem.horizon, problem.intervals + 1)
    for i, (ax, c) in enumerate(zip(axes, report.controls_checked)):
        ax.stairs(report.controls[:, i], edges, baseline=None, color=f"C{i}", label=c.name)
        bounds = problem.controls[i]
        margin = 0.1 * (bounds.upper - bounds.lower)
        ax.set_ylim(bounds.lower - margin, bounds.upper + margin)
        ax.set_ylabel(c.name)
        twin = ax.twinx()
        twin.plot(report.t, report.switching_functions[i], color="k", lw=0.9, label=f"I_{c.name}")
        twin.axhline(0, color="0.6", lw=0.6)
        twin.set_ylabel(f"I ({c.name})")
        for k in c.violations:
            ax.axvspan(edges[k], edges[k + 1], color="r", alpha=0.25)
    axes[-1].set_xlabel("t [h]")
    axes[0].set_title(report.verdict(), fontsize="small")
    return figure
