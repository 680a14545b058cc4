"""What every direct transcription shares: the protocol, the NLP solvers behind ``casadi.nlpsol``, their options."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Protocol

import numpy as np

from popocp.errors import SpecError
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.solution import Solution


class NLPSolver(Protocol):
    """An NLP solver plugin of ``casadi.nlpsol``, with popocp's defaults for it."""

    name: str
    label: str
    #: The spec key where its options are usually given (named in errors).
    spec_key: str

    def options(self, user: Mapping[str, Any], verbose: bool) -> dict[str, Any]:
        """``nlpsol`` options: popocp's defaults, then the user's (they win)."""
        ...


class Transcription(Protocol):
    """A direct transcription: turns a :class:`ReducedProblem` into an NLP and solves it.

    Register a new one with :func:`popocp.optimize.registry.register_transcription`, or pass
    the class to :func:`popocp.solve` as ``transcription=``.
    """

    name: ClassVar[str]

    def solve(self, problem: ReducedProblem, guess: np.ndarray, solver: NLPSolver, options: Mapping[str, Any],
              verbose: bool) -> Solution:
        """Solve from ``guess`` ``(K, C)`` with the NLP solver ``solver`` and the user's ``options`` for it."""
        ...


class Ipopt:
    """Ipopt (interior point, with MUMPS), bundled with casadi."""

    name = "ipopt"
    label = "Ipopt"
    spec_key = "solver.ipopt"

    #: The tight tolerance lets the ε term of eq. (15) decide the controls on intervals where J does not
    #: depend on them.
    DEFAULTS: ClassVar[dict[str, Any]] = {"tol": 1e-10, "max_iter": 500, "mu_strategy": "adaptive"}

    def options(self, user: Mapping[str, Any], verbose: bool) -> dict[str, Any]:
        """nlpsol options: defaults, then the user's Ipopt options (they win).

        A string that reads as a number becomes one: YAML reads ``1e-9`` (no dot) as a string.
        """
        options = {**self.DEFAULTS, "print_level": 5 if verbose else 0, "sb": "yes",
                   **{key: _as_number(value) for key, value in user.items()}}
        return {"print_time": False, **{f"ipopt.{k}": v for k, v in options.items()}}


def _as_number(value: Any) -> Any:
    if isinstance(value, str):
        for kind in (int, float):
            try:
                return kind(value)
            except ValueError:
                pass
    return value


def make_solver(name: str, solver: NLPSolver, nlp: dict, options: dict) -> Any:
    """``casadi.nlpsol(name, solver.name, nlp, options)``.

    An option the solver rejects is bad input and becomes a :class:`SpecError` naming the spec key;
    any other error is a bug and propagates.
    """
    import casadi as ca

    try:
        return ca.nlpsol(name, solver.name, nlp, options)
    except RuntimeError as error:
        reason = next((line.strip() for line in str(error).splitlines() if "option" in line.lower()), None)
        if reason is None:
            raise
        raise SpecError(f"{solver.label} rejected the options: {reason}", path=solver.spec_key) from None


def summarise(solver: Any) -> tuple[str, bool, int, dict[str, Any]]:
    """``(status, success, iterations, stats)`` of a finished nlpsol."""
    stats = solver.stats()
    keep = {k: v for k, v in stats.items() if isinstance(v, (int, float, str, bool))}
    return str(stats["return_status"]), bool(stats["success"]), int(stats["iter_count"]), keep
