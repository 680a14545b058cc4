"""The protocol of direct transcriptions, and the Ipopt options they share."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import casadi as ca
import numpy as np

from popocp.errors import SpecError
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.solution import Solution

#: Ipopt defaults. The tight tolerance lets the ε term of eq. (15) decide the
#: controls on intervals where J does not depend on them.
IPOPT_DEFAULTS: dict[str, Any] = {"tol": 1e-10, "max_iter": 500, "mu_strategy": "adaptive"}


class Transcription(Protocol):
    """A direct transcription: turns a :class:`ReducedProblem` into an NLP and solves it."""

    name: str

    def solve(self, problem: ReducedProblem, guess: np.ndarray, ipopt_user: Mapping[str, Any],
              verbose: bool) -> Solution:
        """Solve from ``guess`` ``(K, C)``."""
        ...


def ipopt_options(user: Mapping[str, Any], verbose: bool) -> dict[str, Any]:
    """nlpsol options: defaults, then the user's Ipopt options (they win).

    A string that reads as a number becomes one: YAML reads ``1e-9`` (no dot) as a string.
    """
    options = {**IPOPT_DEFAULTS, "print_level": 5 if verbose else 0, "sb": "yes",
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


def make_solver(name: str, nlp: dict, options: dict) -> ca.Function:
    """``casadi.nlpsol(name, "ipopt", nlp, options)``; an option Ipopt rejects becomes a :class:`SpecError`."""
    try:
        return ca.nlpsol(name, "ipopt", nlp, options)
    except RuntimeError as error:
        reason = next((line.strip() for line in str(error).splitlines() if "option" in line.lower()),
                      str(error).strip().splitlines()[-1])
        raise SpecError(f"Ipopt rejected the options: {reason}", path="solver.ipopt") from None


def summarise(solver: ca.Function) -> tuple[str, bool, int, dict[str, Any]]:
    """``(status, success, iterations, stats)`` of a finished nlpsol."""
    stats = solver.stats()
    keep = {k: v for k, v in stats.items() if isinstance(v, (int, float, str, bool))}
    return str(stats["return_status"]), bool(stats["success"]), int(stats["iter_count"]), keep
