"""What one run of a solver (direct or indirect) from one start returns."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Solution:
    """Outcome of one solver run from one start.

    Attributes
    ----------
    controls
        ``(K, C)`` controls.
    status, success, iterations
        The solver's own status string, whether it converged, and its iteration count.
    multipliers
        ``(K, N*M)``: multiplier of the dynamics constraint of interval k,
        ``ρ_{k+1} = Φ(ρ_k, u_k)``, with CasADi's sign convention (Lagrangian
        ``f + λᵀ g`` for ``g = Φ(ρ_k, u_k) − ρ_{k+1}``, ``f = −J^ε``). With it
        ``λ_k`` equals the paper's adjoint ``π(t_{k+1})`` of eq. (6) in its
        discrete form (cell values times dx).
    multipliers_source
        ``"ipopt"`` or ``"discrete adjoint"`` (constraints eliminated).
    stats
        The solver's own statistics (scalars of ``nlpsol.stats()``; empty for the NCG).
    cost_history
        ``(iterations + 1, 2)``: J and J^ε at the guess and after every iteration (indirect method), else None.
    wall_time_s
        Wall time of this run (of the NLP solver alone when there was a presolve).
    presolve
        The NCG run that improved the start before the NLP solver took over
        (``transcription.presolve``), or None.
    """

    controls: np.ndarray
    status: str
    success: bool
    iterations: int
    multipliers: np.ndarray
    multipliers_source: str
    stats: Mapping[str, Any] = field(default_factory=dict)
    cost_history: np.ndarray | None = None
    wall_time_s: float = 0.0
    presolve: Solution | None = None
