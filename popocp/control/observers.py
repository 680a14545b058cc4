"""What the operator knows at a re-plan: the density estimated from the observed robots, and their speeds.

**The density.** The observer sees some of the robots on the domain (all, or
a random share ``f``); the estimate of state i's density on the solve grid is
the histogram ``ρ̂_i = (robots of state i in the cell) / (f N |cell|)``, N the
robots at t = 0, so that robots lost through an outflow boundary lower the
mass as they lower the PDE's. It is not smoothed: J is linear in ρ, so the
histogram's unbiased estimate of every cell's mass gives an unbiased estimate
of the J that the plan predicts, while a smoothing kernel would bias both
(it smears robots across the edge of the target).

**The states, from positions alone** (``observe="positions"``). The observer
sees each robot twice, a short time δ apart, and assigns the state whose
velocity is nearest to its displacement over δ. This is honest only if no two
states move alike; :func:`check_states_distinguishable` refuses the problem
otherwise. A robot that jumps within δ is misassigned (with probability about
its exit rate times δ).

**The speeds.** With ``estimate=True`` a speed factor per moving state is
fitted from the same displacements, by least squares ``ŝ_q = Σ dᵀv_q / Σ |v_q|² δ``
over the robots seen in state q at both looks, and the re-plan uses a model
whose velocities are scaled by ŝ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from popocp.analysis.agents import bin_index
from popocp.errors import SpecError
from popocp.spec.problem import Problem

#: States whose velocities differ by less than this (relative to the largest speed) cannot be told apart.
DISTINGUISHABLE = 1e-3

#: The fitted speed factors are kept within these bounds (a fit on few robots can be wild).
SPEED_SCALE_BOUNDS = (0.1, 10.0)


def check_states_distinguishable(problem: Problem, option: str = "--observe positions") -> None:
    """Refuse ``observe="positions"`` or the speed fit (``option``: ``--estimate``) for a problem in which two
    states move alike or a velocity varies in space.

    Raises
    ------
    SpecError
        Naming the option, and the two states.
    """
    remedy = "use --observe full" if option.startswith("--observe") else f"leave out {option}"
    if not all(component.is_constant() for s in problem.states for component in s.velocity):
        raise SpecError(
            f"{option} needs constant velocities (it works from the robots' displacements); {remedy}",
            source=problem.source,
            path="states",
        )
    velocities = constant_velocities(problem)
    scale = max(float(np.max(np.abs(velocities))), 1e-300)
    for i in range(len(problem.states)):
        for j in range(i):
            if np.max(np.abs(velocities[i] - velocities[j])) < DISTINGUISHABLE * scale:
                raise SpecError(
                    f"states {problem.states[j].name!r} and {problem.states[i].name!r} move alike, so "
                    f"their robots cannot be told apart from positions ({option}); {remedy}",
                    source=problem.source,
                    path="states",
                )


def constant_velocities(problem: Problem) -> np.ndarray:
    """``(N, D)``: every state's (constant) velocity."""
    return np.array([[float(component()) for component in s.velocity] for s in problem.states])


@dataclass(frozen=True)
class Observation:
    """One look at the swarm.

    Attributes
    ----------
    density
        ``(N*M,)`` the estimated cell averages on the solve grid, stacked as the PDE's state.
    seen
        How many robots were seen.
    displacements
        ``(seen, D)`` moves over the last δ (for the speed fit and the state inference), or None.
    states
        ``(seen,)`` the states the observer assigns (the true ones with full observation).
    """

    density: np.ndarray
    seen: int
    displacements: np.ndarray | None
    states: np.ndarray


def estimate_density(
    problem: Problem, states: np.ndarray, coordinates: list[np.ndarray], total: int, fraction: float
) -> np.ndarray:
    """The histogram estimate of every state's density on the solve grid (see the module docstring)."""
    grid = problem.grid()
    edges = tuple(axis.edges for axis in grid.axes)
    cells = bin_index(coordinates, edges)
    counts = np.bincount(states * grid.size + cells, minlength=len(problem.states) * grid.size)
    return counts / (fraction * total * grid.cell_volume)


def infer_states(problem: Problem, displacements: np.ndarray, delta: float) -> np.ndarray:
    """The state whose velocity is nearest to each displacement over ``delta`` (``observe="positions"``)."""
    velocities = constant_velocities(problem)  # (N, D)
    observed = displacements / delta  # (robots, D)
    distance = np.sum((observed[:, None, :] - velocities[None, :, :]) ** 2, axis=2)
    return np.argmin(distance, axis=1)


def fit_speed_scale(
    problem: Problem,
    states: np.ndarray,
    displacements: np.ndarray,
    delta: float,
    previous: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares speed factors per state from displacements, pooled with the earlier looks.

    Returns
    -------
    (scale, weights)
        ``(N,)`` the factors (1 for a state that does not move or was not seen) and the pooled sums
        ``(N, 2)`` of ``dᵀv`` and ``|v|² δ`` to pass back next time.
    """
    velocities = constant_velocities(problem)
    n_states = len(problem.states)
    sums = np.zeros((n_states, 2)) if previous is None else previous[1].copy()
    for q in range(n_states):
        mine = states == q
        speed2 = float(velocities[q] @ velocities[q])
        if speed2 == 0 or not np.any(mine):
            continue
        sums[q, 0] += float(np.sum(displacements[mine] @ velocities[q]))
        sums[q, 1] += speed2 * delta * int(np.count_nonzero(mine))
    scale = np.ones(n_states)
    fitted = sums[:, 1] > 0
    scale[fitted] = np.clip(sums[fitted, 0] / sums[fitted, 1], *SPEED_SCALE_BOUNDS)
    return scale, sums
