"""Figure of a sweep (:mod:`popocp.studies.sweep`): J and the switching times against the varied key, or a heat
map of J over two keys."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import numpy as np

from popocp.plotting.figures import STACK_MARGINS, stacked_axes

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from popocp.studies.sweep import Sweep


def plot_sweep(sweep: Sweep) -> Figure:
    """J and the switching times against the varied key, or a heat map of J_fine for a product of two keys.

    With one key (or zipped keys, plotted against the first): a panel of J, J^ε and J_fine (and the robots'
    J with its 95% interval, if the sweep ran them), then one panel per control with its switching times on
    [0, T] (none for a stationary design, which has no switching times).
    A numeric key varied over more than two decades, or as a log range, gets a log axis; a key of names
    (schemes, say) one tick per value. Cases that failed are left out (and counted in the title).

    With the Cartesian product of two keys: a heat map of J_fine over them, each cell labelled with its value.

    Parameters
    ----------
    sweep
        A sweep whose rows are filled (:func:`popocp.studies.sweep.run`).

    Returns
    -------
    matplotlib.figure.Figure
        A new figure.
    """
    rows = [sweep.rows[c.index] for c in sweep.cases]
    failed = sum(row["status"] != "pending" and not row["success"] for row in rows)
    note = f" ({failed} of {len(rows)} cases failed or did not converge)" if failed else ""
    if len(sweep.variations) == 2 and not sweep.zipped:
        return _heat_map(sweep, rows, note)
    variation = sweep.variations[0]
    x, labels = _positions(variation.values)
    ok = np.array([row["status"] != "error" and row.get("J") is not None for row in rows])
    names = [] if all(case.problem.stationary for case in sweep.cases) else sweep.control_names  # no switches
    slanted = None if labels is None else 0.5 * 0.075 * max(len(label) for label in labels)  # 30°, ~0.075 in a letter
    axes = stacked_axes(1 + len(names), 1.6, bottom=None if slanted is None else STACK_MARGINS[2] + 0.1 + slanted)
    top = axes[0]
    for column, style in (
        ("J", {"marker": "o", "color": "C0"}),
        ("J_eps", {"ls": ":", "color": "k"}),
        ("J_fine", {"marker": "s", "ms": 3, "color": "C2"}),
    ):
        values = np.array([row[column] if ok[i] else np.nan for i, row in enumerate(rows)], dtype=float)
        top.plot(x, values, label=column.replace("J_eps", "J^ε"), **style)
    if sweep.robots:
        mean = np.array([row.get("J_mc", np.nan) if ok[i] else np.nan for i, row in enumerate(rows)], dtype=float)
        low = np.array([row.get("J_mc_ci95_low", np.nan) if ok[i] else np.nan for i, row in enumerate(rows)], float)
        high = np.array([row.get("J_mc_ci95_high", np.nan) if ok[i] else np.nan for i, row in enumerate(rows)], float)
        top.errorbar(
            x,
            mean,
            yerr=[mean - low, high - mean],
            fmt="none",
            color="C3",
            capsize=3,
            label=f"robots ({sweep.robots:,}), 95%",
        )
    top.set_ylabel("J")
    top.legend(fontsize="small")
    top.set_title(f"{sweep.cases[0].problem.name}: {len(rows)} cases{note}", fontsize="medium")
    horizon = max(case.problem.horizon for case in sweep.cases if not case.problem.stationary) if names else 0.0
    for ax, name in zip(axes[1:], names):
        points = [(xi, t) for xi, row, good in zip(x, rows, ok) if good for t in row.get(f"switches.{name}") or []]
        ax.plot([p[0] for p in points], [p[1] for p in points], "o", color="C1", ms=4)
        ax.set_ylim(0, horizon)  # a switching time lies in [0, T]
        if not points and ok.any():
            ax.text(0.5, 0.5, "no switch", transform=ax.transAxes, ha="center", va="center", color="0.5")
        ax.set_ylabel(f"{name}\nswitches [h]")
    _axis(axes[-1], variation, x, labels)
    return cast("Figure", top.figure)


def _heat_map(sweep: Sweep, rows: list[dict[str, Any]], note: str) -> Figure:
    import matplotlib.pyplot as plt

    first, second = sweep.variations
    values = np.full((len(first.values), len(second.values)), np.nan)
    for index, row in enumerate(rows):  # the product: the second key varies fastest
        if row["status"] != "error" and row.get("J_fine") is not None:
            values[divmod(index, len(second.values))] = row["J_fine"]
    figure, ax = plt.subplots(
        figsize=(1.2 + 0.8 * len(second.values), 1.4 + 0.6 * len(first.values)), constrained_layout=True
    )
    image = ax.imshow(values, origin="lower", aspect="auto", cmap="viridis")
    figure.colorbar(image, ax=ax, label="J_fine")
    if values.size <= 400:
        finite = values[np.isfinite(values)]
        middle = 0.5 * (finite.min() + finite.max()) if finite.size else 0.0
        for (i, j), value in np.ndenumerate(values):
            if np.isfinite(value):
                ax.text(
                    j,
                    i,
                    f"{value:.4f}",
                    ha="center",
                    va="center",
                    fontsize="x-small",
                    color="k" if value > middle else "w",
                )
    ax.set_xticks(range(len(second.values)), [_label(v) for v in second.values], rotation=45, ha="right")
    ax.set_yticks(range(len(first.values)), [_label(v) for v in first.values])
    ax.set_xlabel(second.key)
    ax.set_ylabel(first.key)
    ax.set_title(f"{sweep.cases[0].problem.name}: J_fine{note}", fontsize="medium")
    return figure


def _positions(values: tuple[Any, ...]) -> tuple[np.ndarray, list[str] | None]:
    """Numeric values as themselves; anything else at 0, 1, 2 … with its text as the tick label."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return np.array(values, dtype=float), None
    return np.arange(len(values), dtype=float), [_label(v) for v in values]


def _axis(ax: Axes, variation: Any, x: np.ndarray, labels: list[str] | None) -> None:
    """Ticks of the varied key; a log axis over many decades has no minor ticks (they took 60% of the drawing)."""
    from matplotlib.ticker import NullLocator

    if labels is not None:
        ax.set_xticks(x, labels, rotation=30, ha="right")
    elif variation.log or (np.all(x > 0) and x.max() > 100 * x.min()):
        ax.set_xscale("log")
        if x.max() > 1e3 * x.min():
            ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xlabel(variation.key)


def _label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)
