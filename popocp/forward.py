"""Forward simulation of the method-of-lines ODE for a piecewise-constant control.

The same classical RK4 stepper as the multiple-shooting transcription, but
in sparse numpy, so that a control can be re-simulated cheaply on a much
finer grid ("J_fine") and results can be checked independently of CasADi.
"""

from __future__ import annotations

import numpy as np

from popocp.discretize.mol import Discretization


def simulate(
    discretization: Discretization,
    controls: np.ndarray,
    interval: float,
    steps: int | None = None,
) -> np.ndarray:
    """Integrate ρ across all control intervals.

    Parameters
    ----------
    discretization
        Model on a grid.
    controls
        ``(K, C)`` control values, constant on each interval.
    interval
        Length ΔT of a control interval.
    steps
        RK4 steps per interval; chosen from the Courant number when omitted.

    Returns
    -------
    numpy.ndarray
        ``(K + 1, N*M)`` states at the interval boundaries.
    """
    controls = np.atleast_2d(np.asarray(controls, dtype=float))
    steps = discretization.rk4_steps(interval) if steps is None else steps
    h = interval / steps
    rho = discretization.initial_state.copy()
    out = np.empty((controls.shape[0] + 1, rho.size))
    out[0] = rho
    for k, u in enumerate(controls):
        a = discretization.operator(u)
        for _ in range(steps):
            k1 = a @ rho
            k2 = a @ (rho + 0.5 * h * k1)
            k3 = a @ (rho + 0.5 * h * k2)
            k4 = a @ (rho + h * k3)
            rho = rho + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        out[k + 1] = rho
    return out
