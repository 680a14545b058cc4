"""What every direct transcription shares: the protocol, the NLP solvers behind ``casadi.nlpsol``, their options."""

from __future__ import annotations

import contextlib
import io
import re
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Protocol

import numpy as np

from popocp.errors import SpecError, quote
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.solution import Solution


class NLPSolver(Protocol):
    """An NLP solver plugin of ``casadi.nlpsol``, with popocp's defaults for it."""

    name: str
    label: str
    #: The spec key where its options are usually given (named in errors).
    spec_key: str
    #: The solver needs the NLP's optimal-control stage structure (a transcription that has one gives it).
    needs_stages: bool

    def options(self, user: Mapping[str, Any], verbose: bool) -> dict[str, Any]:
        """``nlpsol`` options: popocp's defaults, then the user's (they win)."""
        ...

    def iterations(self, stats: Mapping[str, Any]) -> int:
        """The iterations of a finished solve, from the nlpsol's ``stats()``."""
        ...


class Transcription(Protocol):
    """A direct transcription: turns a :class:`ReducedProblem` into an NLP and solves it.

    Register a new one with :func:`popocp.optimize.registry.register_transcription`, or pass
    the class to :func:`popocp.solve` as ``transcription=``.
    """

    name: ClassVar[str]
    #: Whether the NLP has the stage structure of an OCP (x_0 u_0 x_1 u_1 …) that a solver such as fatrop needs.
    provides_stages: ClassVar[bool]

    def solve(
        self, problem: ReducedProblem, guess: np.ndarray, solver: NLPSolver, options: Mapping[str, Any], verbose: bool
    ) -> Solution:
        """Solve from ``guess`` ``(K, C)`` with the NLP solver ``solver`` and the user's ``options`` for it."""
        ...


class Ipopt:
    """Ipopt (interior point, with MUMPS), bundled with casadi."""

    name = "ipopt"
    label = "Ipopt"
    spec_key = "solver.ipopt"
    needs_stages = False

    #: The tight tolerance lets the ε term of eq. (15) decide the controls on intervals where J does not
    #: depend on them. Ipopt reads ``ipopt.opt`` in the current directory unless told otherwise: a solve
    #: depends on the spec only (and the spec may not name files, :data:`popocp.spec.problem.FILE_OPTIONS`).
    DEFAULTS: ClassVar[dict[str, Any]] = {
        "tol": 1e-10,
        "max_iter": 500,
        "mu_strategy": "adaptive",
        "option_file_name": "",
    }

    def options(self, user: Mapping[str, Any], verbose: bool) -> dict[str, Any]:
        """nlpsol options: defaults, then the user's Ipopt options (they win).

        A string that reads as a number becomes one: YAML reads ``1e-9`` (no dot) as a string.
        """
        options = {
            **self.DEFAULTS,
            "print_level": 5 if verbose else 0,
            "sb": "yes",
            **{key: _as_number(value) for key, value in user.items()},
        }
        return {"print_time": False, **{f"ipopt.{k}": v for k, v in options.items()}}

    def iterations(self, stats: Mapping[str, Any]) -> int:
        """``iter_count``, or 0 where Ipopt stopped before its first iteration.

        casadi records every iteration from 0 in ``stats["iterations"]``; without that record (Ipopt returned
        before iterating, as for an option it refuses only when the solve starts) ``iter_count`` was never set
        and holds whatever was in memory (-1253159120 once).
        """
        return int(stats["iter_count"]) if "iterations" in stats else 0


class Fatrop:
    """fatrop, the structure-exploiting interior-point OCP solver bundled with casadi (multiple shooting only).

    It needs the stage sizes of the NLP (``structure_detection: manual``, given by the transcription) and
    rejects some of Ipopt's options (``mu_strategy``, ``acceptable_tol``, …) when the solve starts.
    ``expand`` stays off: expanding the RK4 map into SX made building the solver 7× slower.
    """

    name = "fatrop"
    label = "fatrop"
    spec_key = "solver.options"
    needs_stages = True

    #: As for Ipopt: the tight tolerance lets the ε term decide the controls where J does not depend on them.
    DEFAULTS: ClassVar[dict[str, Any]] = {"tol": 1e-10, "max_iter": 500}

    def options(self, user: Mapping[str, Any], verbose: bool) -> dict[str, Any]:
        """nlpsol options: defaults, then the user's fatrop options (they win)."""
        options = {
            **self.DEFAULTS,
            "print_level": 5 if verbose else 0,
            **{key: _as_number(value) for key, value in user.items()},
        }
        return {"print_time": False, "expand": False, "fatrop": options}

    def iterations(self, stats: Mapping[str, Any]) -> int:
        """fatrop's own ``iter_count`` (casadi records no iterations of fatrop)."""
        return int(stats["iter_count"])


def _as_number(value: Any) -> Any:
    if isinstance(value, str):
        for kind in (int, float):
            try:
                return kind(value)
            except ValueError:
                pass
    return value


def stage_structure(intervals: int, states: int, controls: int) -> dict[str, Any]:
    """The ``nlpsol`` options that give a solver that needs stages the sizes of an OCP's stages by hand.

    The variables are ordered ``u_0 x_1 u_1 … x_K`` (an empty stage-0 state) and every stage has only the
    dynamics as constraints.
    """
    return {
        "structure_detection": "manual",
        "N": intervals,
        "nx": [0] + [states] * intervals,
        "nu": [controls] * intervals + [0],
        "ng": [0] * (intervals + 1),
    }


#: casadi's check of an option value's type, naming the type it wanted: ``Assertion "is_double()" failed``.
_TYPE_CHECK = re.compile(r'Assertion "is_(\w+)\(\)" failed:\s*type mismatch')
#: The types of :data:`_TYPE_CHECK` as a message names them.
_TYPE_NAMES = {"double": "a number", "int": "a whole number", "string": "a string"}
#: The range in Ipopt's documentation of a numeric option, with its default in parentheses: ``0 <= (3000) <= +inf``.
_RANGE = re.compile(r"^(\S+) (<=?) \(\S+\) (<=?) (\S+)$", re.MULTILINE)

#: What is wrong with an option, given its value as a message quotes it (the text after the solver's label).
Describe = Callable[[str], str]


def check_options(solver: NLPSolver, user: Mapping[str, Any]) -> None:
    """Refuse what ``solver`` refuses of the options ``user`` before a solve: they are tried on a tiny NLP.

    It takes a few milliseconds (none without options: popocp's defaults are not checked). Where they are
    refused, each is tried alone (with popocp's defaults) to name the one at fault. The solver's own printout
    (Ipopt prints an option's documentation for a bad value) is captured, and what it says is allowed is in
    the message.

    Raises
    ------
    SpecError
        At ``solver.spec_key`` and the option's name (``solver.ipopt.tol``): what the solver wants instead;
        at ``solver.spec_key`` alone if only the options together are refused.
    """
    if not user or _refusal(solver, user) is None:
        return
    for name, value in user.items():
        describe = _refusal(solver, {name: value})
        if describe is not None:
            raise SpecError(f"{solver.label} {describe(quote(value))}", path=f"{solver.spec_key}.{name}")
    raise SpecError(f"{solver.label} refuses these options together (it takes each alone)", path=solver.spec_key)


def _refusal(solver: NLPSolver, user: Mapping[str, Any]) -> Describe | None:
    """What is wrong with the options ``user`` on a tiny NLP, or None if ``solver`` takes them.

    An error of the solver that is not about its options propagates (a bug, not bad input).
    """
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):  # casadi prints the solver's output through sys.stdout
            status = _trial_status(solver, user)
    except RuntimeError as error:
        describe = _refused_by_error(str(error), printed.getvalue())
        if describe is None:
            raise
        return describe
    if status != "Invalid_Option":
        return None
    cause = re.search(r"Exception message: (.+)", printed.getvalue())
    because = f": {cause.group(1).strip()}" if cause else ""
    return lambda value: f"refused {value} when the solve started (status Invalid_Option{because})"


def _trial_status(solver: NLPSolver, user: Mapping[str, Any]) -> str:
    """The status of ``min (x_1 − 1)² + u_0²`` subject to ``x_1 = u_0`` (one stage) solved with ``user``'s options."""
    import casadi as ca

    variables = ca.MX.sym("w", 2)  # (u_0, x_1)
    control, state = variables[0], variables[1]
    options = solver.options(user, verbose=True)  # Ipopt tells why a library does not load only at print_level > 0
    if solver.needs_stages:
        options.update(stage_structure(intervals=1, states=1, controls=1))
    nlp = {"x": variables, "f": (state - 1) ** 2 + control**2, "g": state - control}
    nlpsol = ca.nlpsol("popocp_option_check", solver.name, nlp, options)
    nlpsol(x0=0, lbg=0, ubg=0)
    return str(nlpsol.stats()["return_status"])


def _refused_by_error(message: str, printed: str) -> Describe | None:
    """What a solver's error ``message`` (and its printout ``printed``) says is wrong with an option; None if
    the error is not about an option."""
    wanted = _TYPE_CHECK.search(message)
    if wanted:
        kind = _TYPE_NAMES.get(wanted.group(1), f"a value of casadi's type {wanted.group(1)}")
        return lambda value: f"expects {kind}, got {value}"
    if "Invalid options were detected by Ipopt" in message:
        allowed = _allowed(printed)
        return lambda value: f"refuses {value}" + (f" (allowed: {allowed})" if allowed else "")
    if "No such IPOPT option: " in message:
        return lambda value: "has no such option"
    if "Fatrop option not supported: " in message:
        return lambda value: "does not support this option"
    return None


def _allowed(printed: str) -> str:
    """What Ipopt's documentation of an option (printed for a value it refuses) allows: the valid settings of a
    string option, or the range of a numeric one (``0 <= value <= +inf``); empty if it says neither."""
    _, listed, settings = printed.partition("Valid Settings:")
    if listed:
        return ", ".join(re.findall(r"^\t(\S+)", settings, re.MULTILINE))
    bounds = _RANGE.search(printed)
    if bounds is None:
        return ""
    low, low_relation, high_relation, high = bounds.groups()
    return f"{low} {low_relation} value {high_relation} {high}"


def make_solver(name: str, solver: NLPSolver, nlp: dict[str, Any], options: dict[str, Any]) -> Any:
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


def run_solver(nlpsol: Any, solver: NLPSolver, **inputs: Any) -> dict[str, Any]:
    """Call a built nlpsol; an option the solver rejects only now becomes a :class:`SpecError`.

    fatrop rejects an option it does not support when the solve starts; Ipopt returns ``Invalid_Option``
    for one it cannot use (a linear solver whose library does not load), without a solution.
    """
    try:
        outputs: dict[str, Any] = nlpsol(**inputs)
    except RuntimeError as error:
        reason = next((line.strip() for line in str(error).splitlines() if "option not supported" in line), None)
        if reason is None:
            raise
        raise SpecError(
            f"{solver.label} rejected the options: {reason.split(': ', 1)[-1]}", path=solver.spec_key
        ) from None
    if nlpsol.stats()["return_status"] == "Invalid_Option":
        raise SpecError(
            f"{solver.label} refused an option when the solve started (status Invalid_Option)", path=solver.spec_key
        )
    return outputs


def summarise(nlpsol: Any, solver: NLPSolver) -> tuple[str, bool, int, dict[str, Any]]:
    """``(status, success, iterations, stats)`` of a finished nlpsol of ``solver``.

    The status is the solver's own text (Ipopt's ``return_status``; for fatrop, whose own status is a number,
    casadi's ``unified_return_status``). The iterations are :meth:`NLPSolver.iterations`, in ``stats`` too.
    """
    stats = nlpsol.stats()
    iterations = solver.iterations(stats)
    keep = {k: v for k, v in stats.items() if isinstance(v, (int, float, str, bool))} | {"iter_count": iterations}
    status = stats["return_status"]
    if not isinstance(status, str):
        status = f"{stats.get('unified_return_status', 'SOLVER_RET_UNKNOWN')} (return code {status})"
    return status, bool(stats["success"]), iterations, keep
