"""What the workers of a sweep run for a case: the whole case as one task, or each of its starts as its own.

A task is a plain function of plain data (the spec as a dict, controls as arrays; the CasADi functions are built
in the worker) that returns plain data. A case is run as one task, :func:`solve_case` (:func:`popocp.solve`, the
Monte Carlo, the files), unless it is on a cluster and has several starts. Then its starts are tasks of their
own, as :func:`popocp.solve` would run them one after the other (:class:`popocp.optimize.solve.StartSolver`):

1. :func:`solve_start` for each of the first guesses (the spec's guess and its random starts);
2. once they are in, :func:`solve_start` for each of the ``multistart.shifts`` of their best;
3. once those are in, :func:`finish_case`: the Result of the best start, the Monte Carlo and the files.

A start depends only on the problem and its initial controls, so the numbers are those of :func:`solve_case`.
Splitting a case lets two workers share its starts: on an 8-case sweep of the paper's three-start problem, the
cases took 5 to 10 s each, and the last long case kept one worker busy while the other had nothing left to do.
:class:`CasePlan` keeps the state of one case between its tasks, in the process that submits them.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from popocp.io import SEAL_KEY, sealed, write_json
from popocp.studies.executor import TaskError

if TYPE_CHECKING:
    import numpy as np

    from popocp.optimize.result import Result, Start
    from popocp.spec.problem import Problem

#: A task to submit: the function a worker runs and its argument.
Task = tuple[Callable[[Any], Any], dict[str, Any]]


@dataclass(frozen=True)
class CaseOutcome:
    """What a worker sends back for one case: its result files (name → bytes) and its row's values."""

    files: dict[str, bytes]
    row: dict[str, Any]


@dataclass(frozen=True)
class StartOutcome:
    """What a worker sends back for one start: the :class:`~popocp.optimize.result.Start` and the task's wall time."""

    start: Start
    wall_time_s: float


def solve_case(task: Mapping[str, Any]) -> CaseOutcome:
    """Solve one case in a worker (:func:`popocp.solve`): its files and its row; raises on any failure."""
    from popocp.optimize.solve import solve

    return _outcome(solve(_problem(task), task["method"]), task)


def solve_start(task: Mapping[str, Any]) -> StartOutcome:
    """Solve one start of a case, from ``task["controls"]`` (labelled ``task["label"]``)."""
    from popocp.optimize.solve import StartSolver

    clock = time.perf_counter()
    start = StartSolver(_problem(task), task["method"]).run(task["label"], task["controls"])
    return StartOutcome(start, time.perf_counter() - clock)


def finish_case(task: Mapping[str, Any]) -> CaseOutcome:
    """The Result of the best of ``task["starts"]``, then the case's Monte Carlo and files, as :func:`solve_case`.

    The Result's wall time adds the starts' tasks (``task["elapsed"]``) to this one.
    """
    from popocp.optimize.solve import StartSolver

    clock = time.perf_counter() - task["elapsed"]
    return _outcome(StartSolver(_problem(task), task["method"]).result(list(task["starts"]), clock), task)


def _problem(task: Mapping[str, Any]) -> Problem:
    """The task's Problem: passed as it is in this process, else built in the worker from the spec's data."""
    from popocp.spec.problem import build_problem

    problem: Problem = task.get("problem") or build_problem(task["data"], task["source"])
    return problem


def _outcome(result: Result, task: Mapping[str, Any]) -> CaseOutcome:
    """Save a case's Result (and run its robots) in a scratch directory; its files and its row."""
    with tempfile.TemporaryDirectory(prefix="popocp-case-") as scratch:
        case = result.save(Path(scratch) / "case", figures=task["figures"])
        summary = json.loads((case / "summary.json").read_bytes())
        simulation = None
        if task["robots"]:
            from popocp.analysis.agents import simulate

            simulation = simulate(result, robots=task["robots"], seed=task["seed"])
            # sealed, and tied to the case's result by the seal of its summary.json
            write_json(case / "simulate.json", sealed({**simulation.summary(), "result_sha256": summary[SEAL_KEY]}))
        files = {path.name: path.read_bytes() for path in sorted(case.iterdir()) if path.is_file()}
    return CaseOutcome(files, case_row(summary, json.loads(files["simulate.json"]) if simulation else None))


def case_row(summary: Mapping[str, Any], simulation: Mapping[str, Any] | None) -> dict[str, Any]:
    """A case's row of ``sweep.csv`` from its ``summary.json`` (and ``simulate.json``)."""
    row = {
        "status": summary["status"],
        "success": summary["success"],
        "J": summary["J"],
        "J_eps": summary["J_eps"],
        "J_fine": summary["J_fine"],
        "iterations": summary["iterations"],
        "wall_time_s": summary["wall_time_s"],
        "message": "" if summary["success"] else summary["message"],
        **{f"switches.{name}": times for name, times in summary["switching_times"].items()},
    }
    if simulation is not None:
        low, high = simulation["ci95"]
        row.update({"J_mc": simulation["J_mc"], "J_mc_ci95_low": low, "J_mc_ci95_high": high})
    return row


@dataclass
class CasePlan:
    """The tasks of one case, and what it has of them so far.

    Parameters
    ----------
    problem
        The case's validated Problem (here, in the submitting process).
    task
        What every task of the case gets (:func:`popocp.studies.sweep` builds it): the spec's data, the
        method, the robots and their seed, whether to draw figures.
    first
        The case's first guesses (:func:`popocp.optimize.solve.first_guesses`), to run each start as a task
        of its own (on a cluster, for a case of several starts; see the module docstring); None: the case is
        one :func:`solve_case`.

    Attributes
    ----------
    stage
        The stage of the tasks last handed out: 0 the first guesses (or the whole case), 1 the shifted starts,
        2 the Result. Submitted with it as their priority, a case that has begun ends before the first guesses
        of the cases after it run. Without that, Dask would run every case's first guesses before any shifted
        start, the first case would end only near the end of the sweep, and Ctrl-C would find almost nothing
        finished.
    """

    problem: Problem
    task: dict[str, Any]
    first: list[tuple[str, np.ndarray]] | None
    starts: list[Start | None] = field(default_factory=list)
    pending: int = 0
    elapsed: float = 0.0
    stage: int = 0
    done: bool = False

    def tasks(self) -> list[tuple[int, Task]]:
        """The first tasks, as ``(slot, (function, argument))``: the case, or one per first guess."""
        if self.first is None:
            return [(0, (solve_case, self.task))]
        return self._starts(self.first)

    def take(self, slot: int, value: Any) -> tuple[list[tuple[int, Task]], CaseOutcome | TaskError | None]:
        """Record the value of the task in ``slot``; the tasks that follow, and the case's outcome once it has one.

        The outcome is the :class:`CaseOutcome`, or the first :class:`TaskError` of any of its tasks (the
        values of its other tasks are then dropped).
        """
        if self.done:
            return [], None
        if isinstance(value, (TaskError, CaseOutcome)):
            self.done = True
            return [], value
        self.starts[slot], self.elapsed, self.pending = value.start, self.elapsed + value.wall_time_s, self.pending - 1
        if self.pending:
            return [], None
        starts = [start for start in self.starts if start is not None]
        if self.stage == 0:
            from popocp.optimize.solve import shifted_guesses

            self.stage = 1
            later = shifted_guesses(self.problem, starts)
            if later:
                return self._starts(later), None
        self.stage, self.pending = 2, 1
        return [(len(self.starts), (finish_case, {**self.task, "starts": starts, "elapsed": self.elapsed}))], None

    def _starts(self, guesses: list[tuple[str, np.ndarray]]) -> list[tuple[int, Task]]:
        """One :func:`solve_start` per guess, in new slots."""
        first = len(self.starts)
        self.starts.extend([None] * len(guesses))
        self.pending = len(guesses)
        return [
            (first + i, (solve_start, {**self.task, "label": label, "controls": controls}))
            for i, (label, controls) in enumerate(guesses)
        ]
