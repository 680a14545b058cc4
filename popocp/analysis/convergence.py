"""Grid convergence of J: re-optimised on every grid, and for one fixed control.

For three grids refined by the same ratio r (M/r, M and rM cells; r = 2 by default), the observed
order is ``p = log(|J_M − J_{M/r}| / |J_{rM} − J_M|) / log r`` and the Richardson estimate of the
grid-converged value is ``J_{rM} + (J_{rM} − J_M) / (r^p − 1)``. Grids that are not refined by one
ratio have no observed order.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from popocp.discretize.schemes import SCHEMES
from popocp.errors import SpecError, quote, whole_number
from popocp.optimize.solve import evaluate, solve
from popocp.spec.problem import Problem

DEFAULT_CELLS = (50, 100, 200, 400)


@dataclass(frozen=True)
class ConvergenceRow:
    """One grid of one scheme."""

    scheme: str
    cells: int
    J: float
    J_eps: float
    J_reference_control: float
    switching_times: dict[str, list[float]]
    iterations: int
    wall_time_s: float
    status: str
    order: float | None = None
    order_reference_control: float | None = None


def observed_order(values: Sequence[float], cells: Sequence[int] | None = None) -> list[float | None]:
    """Observed order for every third value of a sequence of grids.

    Parameters
    ----------
    values
        J on the grids.
    cells
        Their cell counts; default: each twice the previous (M, 2M, 4M, …).

    Returns
    -------
    list of float or None
        ``p_i = log(|J_{i-1} − J_{i-2}| / |J_i − J_{i-1}|) / log r`` where the three grids are refined by one
        ratio ``r = cells_i / cells_{i-1} = cells_{i-1} / cells_{i-2}``; None for the first two values, where the
        ratios differ, and wherever a difference is zero or does not shrink.
    """
    if cells is not None and (len(cells) != len(values) or not all(whole_number(c) and c >= 1 for c in cells)):
        raise ValueError(f"cells must be one whole number >= 1 per value ({len(values)}), got {quote(cells)}")
    orders: list[float | None] = [None] * len(values)
    for i in range(2, len(values)):
        ratio = 2.0 if cells is None else _common_ratio(cells[i - 2], cells[i - 1], cells[i])
        coarse, middle = values[i - 1] - values[i - 2], values[i] - values[i - 1]
        if ratio is not None and coarse != 0 and middle != 0 and abs(middle) < abs(coarse):
            orders[i] = math.log2(abs(coarse) / abs(middle)) / math.log2(ratio)
    return orders


def _common_ratio(coarse: int, middle: int, fine: int) -> float | None:
    """``fine / middle`` if it equals ``middle / coarse`` exactly (``coarse · fine = middle²``), else None."""
    return fine / middle if coarse * fine == middle * middle else None


def richardson(values: Sequence[float], order: float | None, ratio: float = 2.0) -> float | None:
    """Richardson extrapolation from the last two values with the given order.

    Parameters
    ----------
    values
        J on the grids.
    order
        The order p, e.g. the last of :func:`observed_order`.
    ratio
        The refinement r of the last grid over the one before it.

    Returns
    -------
    float or None
        ``J_n + (J_n − J_{n-1}) / (r^p − 1)``; None without an order or with fewer than two values.
    """
    if order is None or len(values) < 2:
        return None
    if not (ratio > 1 and order > 0):
        raise ValueError(f"Richardson needs a refinement ratio > 1 and an order > 0 (got ratio {ratio}, order {order})")
    return values[-1] + (values[-1] - values[-2]) / (ratio**order - 1.0)


def check_grids(cells: Sequence[int], schemes: Sequence[str], where: tuple[str, str] = ("cells", "schemes")) -> None:
    """Refuse cell counts that are not whole, positive and strictly increasing, and unknown or no schemes.

    ``where`` names the two in the error (the CLI's flags, or the arguments of :func:`convergence`).

    Raises
    ------
    SpecError
        One line, naming ``where[0]`` or ``where[1]``.
    """
    if isinstance(cells, str | bytes) or not all(whole_number(c) for c in cells):
        raise SpecError(f"the cell counts must be whole numbers, not {quote(cells)}", source=where[0])
    if not cells or any(c < 1 for c in cells) or any(b <= a for a, b in itertools.pairwise(cells)):
        raise SpecError(f"must be positive and strictly increasing (at least one), not {list(cells)}", source=where[0])
    if isinstance(schemes, str) or not schemes:
        raise SpecError(f"give one scheme or more, as a list (allowed: {', '.join(SCHEMES)})", source=where[1])
    unknown = [s for s in schemes if s not in SCHEMES]
    if unknown:
        raise SpecError(f"unknown scheme {quote(unknown[0])} (allowed: {', '.join(SCHEMES)})", source=where[1])
    twice = next((s for s in schemes if list(schemes).count(s) > 1), None)
    if twice is not None:
        raise SpecError(f"scheme {quote(twice)} is given twice", source=where[1])


def convergence(
    problem: Problem,
    cells: Sequence[int] = DEFAULT_CELLS,
    schemes: Sequence[str] = ("upwind1", "upwind3", "upwind5"),
    reference_controls: np.ndarray | None = None,
    announce: Callable[[str], None] | None = None,
) -> ConvergenceStudy:
    """Solve on every grid (warm-started from the previous grid) and tabulate J.

    Parameters
    ----------
    problem
        The spec; its multi-start settings are used on the first grid only.
    cells
        Strictly increasing cell counts; the observed orders need three grids refined by one ratio
        (each twice the previous, say).
    schemes
        Scheme names.
    reference_controls
        A fixed control also evaluated on every grid (default: the optimum of
        the last scheme on the finest grid), isolating discretisation error.
    announce
        Called with a one-line message before each grid.

    Returns
    -------
    ConvergenceStudy
        One row per scheme and grid, with the observed orders.

    Raises
    ------
    SpecError
        For cell counts or schemes that :func:`check_grids` refuses.
    """
    check_grids(cells, schemes)
    rows: list[ConvergenceRow] = []
    optima: dict[tuple[str, int], np.ndarray] = {}
    variants: dict[tuple[str, int], Problem] = {}
    for scheme in schemes:
        guess = None
        for m in cells:
            if announce:
                announce(f"{scheme}, {m} cells")
            variant = problem.with_settings({"discretization.cells": m, "discretization.scheme": scheme})
            result = solve(variant, guess=guess, multistart=guess is None)
            guess = result.controls
            optima[(scheme, m)] = result.controls
            variants[(scheme, m)] = variant
            rows.append(
                ConvergenceRow(
                    scheme,
                    m,
                    result.J,
                    result.J_eps,
                    float("nan"),
                    result.switching_times,
                    result.iterations,
                    result.wall_time_s,
                    result.status,
                )
            )
    if reference_controls is None:
        reference_controls = optima[(schemes[-1], cells[-1])]
    finished = []
    for scheme in schemes:
        mine = [r for r in rows if r.scheme == scheme]
        reference = [evaluate(variants[(scheme, r.cells)], reference_controls).J for r in mine]
        orders = observed_order([r.J for r in mine], cells)
        reference_orders = observed_order(reference, cells)
        for row, ref, p, q in zip(mine, reference, orders, reference_orders):
            finished.append(
                ConvergenceRow(**{**row.__dict__, "J_reference_control": ref, "order": p, "order_reference_control": q})
            )
    return ConvergenceStudy(tuple(finished))


@dataclass(frozen=True)
class ConvergenceStudy:
    """The rows of :func:`convergence`, with Richardson values and a table."""

    rows: tuple[ConvergenceRow, ...]

    @property
    def schemes(self) -> tuple[str, ...]:
        """The schemes, in the order they were run."""
        return tuple(dict.fromkeys(r.scheme for r in self.rows))

    def of(self, scheme: str) -> tuple[ConvergenceRow, ...]:
        """The rows of one scheme, coarse to fine."""
        return tuple(r for r in self.rows if r.scheme == scheme)

    def extrapolated(self, scheme: str, reference: bool = False) -> float | None:
        """Richardson-extrapolated J of one scheme (re-optimised, or of the reference control)."""
        mine = self.of(scheme)
        values = [r.J_reference_control if reference else r.J for r in mine]
        order = (mine[-1].order_reference_control if reference else mine[-1].order) if mine else None
        return richardson(values, order, mine[-1].cells / mine[-2].cells if len(mine) > 1 else 2.0)

    def summary(self) -> dict:
        """The content of ``convergence.json``."""
        return {
            "rows": [r.__dict__ for r in self.rows],
            "richardson": {
                s: {"reoptimised": self.extrapolated(s), "reference_control": self.extrapolated(s, reference=True)}
                for s in self.schemes
            },
        }

    def table(self) -> str:
        """Plain-text table (also valid Markdown)."""
        lines = [
            (
                "| scheme | cells | J (re-optimised) | order | J (reference control) | order | switching times [h] "
                "| iterations | wall [s] |"
            ),
            "|---|---:|---:|---:|---:|---:|---|---:|---:|",
        ]
        for r in self.rows:
            switches = "; ".join(f"{k}: {', '.join(f'{t:.3f}' for t in v)}" for k, v in r.switching_times.items() if v)
            lines.append(
                f"| {r.scheme} | {r.cells} | {r.J:.6f} | {_fmt(r.order)} | {r.J_reference_control:.6f} | "
                f"{_fmt(r.order_reference_control)} | {switches} | {r.iterations} | {r.wall_time_s:.1f} |"
            )
        for scheme in self.schemes:
            lines.append("")
            lines.append(
                f"{scheme}: Richardson J (re-optimised) = {_fmt(self.extrapolated(scheme), 6)}, "
                f"(reference control) = {_fmt(self.extrapolated(scheme, reference=True), 6)}"
            )
        return "\n".join(lines)


def _fmt(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"
