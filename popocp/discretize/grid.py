"""Uniform finite-volume grid on the interval domain X = [a, b].

The unknowns are cell averages ``rho_bar[j] = (1/dx) * int_{cell j} rho dx``.
Functions given as expressions in ``x`` (initial densities, eq. (8), and
terminal weights, eq. (9)) are turned into cell averages, and the terminal
functional J = int_X w' rho(x, T) dx of eq. (3) into a weight vector ``omega``
with ``J = omega @ rho_bar``, both by Gauss-Legendre quadrature, so that the
accuracy of J is limited by the scheme and not by the way J is evaluated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: Gauss-Legendre points per cell used for cell averages and moments.
QUADRATURE_POINTS = 8


@dataclass(frozen=True)
class Grid:
    """A uniform grid of ``cells`` finite volumes on ``[lower, upper]``."""

    lower: float
    upper: float
    cells: int

    @property
    def dx(self) -> float:
        """Cell width."""
        return (self.upper - self.lower) / self.cells

    @cached_property
    def edges(self) -> np.ndarray:
        """Cell faces, ``cells + 1`` values from ``lower`` to ``upper``."""
        return np.linspace(self.lower, self.upper, self.cells + 1)

    @cached_property
    def centers(self) -> np.ndarray:
        """Cell centres."""
        return 0.5 * (self.edges[:-1] + self.edges[1:])

    def _quadrature(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return points ``(cells, q)``, offsets ξ ∈ [-1/2, 1/2] and weights ``(q,)`` of the cell rule."""
        nodes, weights = np.polynomial.legendre.leggauss(QUADRATURE_POINTS)
        xi = 0.5 * nodes
        points = self.centers[:, None] + self.dx * xi[None, :]
        return points, xi, 0.5 * weights

    def cell_averages(self, function: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Average ``function(x)`` over every cell.

        Parameters
        ----------
        function
            Vectorised function of ``x``.

        Returns
        -------
        numpy.ndarray
            ``(cells,)`` cell averages.
        """
        points, _, weights = self._quadrature()
        values = np.broadcast_to(np.asarray(function(points), dtype=float), points.shape)
        return values @ weights

    def functional_weights(self, function: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Weight vector ``omega`` with ``omega @ rho_bar ≈ ∫ w(x) rho(x) dx``.

        In each cell ``rho`` is reconstructed as the parabola whose averages
        over the cell and its two neighbours are the given cell averages (zero
        outside the domain, eq. (13)); the integral of ``w`` times that parabola
        is exact up to the Gauss rule. The functional is therefore exact for
        quadratic ``rho`` and third-order accurate, whereas the midpoint rule
        ``dx * w_bar @ rho_bar`` is only second order and is off by several per
        cent on the paper's problem at 100 cells.

        Parameters
        ----------
        function
            Vectorised weight ``w(x)``.

        Returns
        -------
        numpy.ndarray
            ``(cells,)`` weights.
        """
        points, xi, weights = self._quadrature()
        values = np.broadcast_to(np.asarray(function(points), dtype=float), points.shape)
        m0 = values @ weights
        m1 = values @ (weights * xi)
        m2 = values @ (weights * xi**2)
        # Parabola on cell j: rho_j + (rho_{j+1} - rho_{j-1}) ξ / 2
        #                      + (rho_{j+1} - 2 rho_j + rho_{j-1}) (ξ² - 1/12) / 2
        curvature = 0.5 * (m2 - m0 / 12.0)
        own = m0 - 2.0 * curvature
        right_neighbour = 0.5 * m1 + curvature  # coefficient of rho_{j+1} in cell j
        left_neighbour = -0.5 * m1 + curvature  # coefficient of rho_{j-1} in cell j
        omega = own.copy()
        omega[1:] += right_neighbour[:-1]
        omega[:-1] += left_neighbour[1:]
        return self.dx * omega
