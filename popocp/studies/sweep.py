"""A study of many problems: every case of a sweep solved once, on the :class:`~popocp.studies.executor.Executor`.

The output directory holds

- ``cases/<id>/``: each case's usual result files (:meth:`popocp.Result.save`), ``simulate.json`` with
  ``robots`` (sealed, :func:`popocp.io.sealed`, and naming its result by the seal of ``summary.json``,
  ``result_sha256``); ``<id>`` is the case's hash (:func:`popocp.studies.cases.case_id`);
- ``sweep.csv`` and ``sweep.json``: one row per case, in the sweep's order (:data:`COLUMNS` after the varied
  keys), rewritten atomically when a case finishes and the last write is a second old (:class:`_Tables`),
  and always at an interruption and at the end: a row can wait for the next case to finish, while the case's
  directory is already complete;
- ``sweep.png``: J and the switching times against the varied key, or a heat map of J over two keys.

``sweep.json``'s ``status`` is ``running`` while the sweep runs, ``interrupted`` after Ctrl-C (or any error once
it has started) and ``complete`` at the end. A case's directory appears at once when the case finishes
(:func:`popocp.io.write_directory`), so ``--resume`` skips exactly the cases whose directory is there and re-runs
the rest, even if the process was killed between two writes of the tables. A directory that is there but is not
a complete, unchanged result of its case (what :meth:`popocp.Result.load` checks) is removed and its case run
again; a symbolic link anywhere in the output directory is refused, so that nothing is written through it.

The workers solve, draw and write each case into a temporary directory and send its files back; this process
is the only one that writes the output directory, so nothing needs a shared file system. On a cluster, a case
of several starts runs each start as a task of its own, and its Result in one more (:mod:`popocp.studies.tasks`),
so that the workers share the starts of the last cases; the numbers are those of one process. A case that
raises is a row with ``status: error`` and the message, and the sweep goes on.

Seeds: ``multistart.random`` starts use the spec's ``multistart.seed`` (every case the same, common random
numbers; vary it to change them). The Monte Carlo of ``robots`` draws from
``SeedSequence(seed, spawn_key=(k,))`` with k from the case's id, so a case's robots do not depend on its
position, on the other cases or on the workers.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp._version import __version__
from popocp.errors import SpecError, shorten, whole_number
from popocp.io import (
    SEAL_KEY,
    check_seal,
    in_the_way,
    read_json,
    read_output,
    refuse_links_inside,
    refuse_symlink,
    write_atomic,
    write_directory,
    write_error,
    write_json,
)
from popocp.spec.limits import MAX_ROBOTS
from popocp.spec.problem import Problem
from popocp.studies.cases import Case, Variation, build_cases, combine
from popocp.studies.executor import Executor, TaskError
from popocp.studies.tasks import CasePlan, Task, case_row

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: The columns of ``sweep.csv`` after the varied keys (``switches.<control>`` follow, then the robots' columns).
COLUMNS = ("case", "id", "status", "success", "J", "J_eps", "J_fine", "iterations", "wall_time_s")

#: The robots' columns with ``robots``.
ROBOT_COLUMNS = ("J_mc", "J_mc_ci95_low", "J_mc_ci95_high")

#: The last columns.
TAIL = ("directory", "message")

#: What a sweep's status can be.
STATUSES = ("running", "interrupted", "complete")


@dataclass
class Sweep:
    """A sweep's cases and, as they finish, their rows (the content of ``sweep.json``).

    Attributes
    ----------
    variations
        The ``--vary`` keys and values.
    cases
        Every case, validated.
    method, robots, seed, figures, zipped
        How every case is run: the method of :func:`popocp.solve`, robots of a Monte Carlo per case (0: none)
        and its seed, whether each case draws its figures, whether the variations were zipped.
    rows
        Case index → its row (:data:`COLUMNS` …); a case not finished yet has ``status: pending``.
    """

    variations: tuple[Variation, ...]
    cases: list[Case]
    method: str = "direct"
    robots: int = 0
    seed: int = 0
    figures: bool = True
    zipped: bool = False
    rows: dict[int, dict[str, Any]] = field(default_factory=dict)
    status: str = "running"
    wall_time_s: float = 0.0

    @property
    def run_settings(self) -> dict[str, Any]:
        """How each case is run, part of its id."""
        return {"method": self.method, "robots": self.robots, "seed": self.seed if self.robots else None}

    @property
    def control_names(self) -> tuple[str, ...]:
        """Every control name of any case, in order of first appearance (the ``switches.*`` columns)."""
        names: dict[str, None] = {}
        for case in self.cases:
            names.update(dict.fromkeys(case.problem.control_names))
        return tuple(names)

    @property
    def columns(self) -> list[str]:
        """The header of ``sweep.csv``."""
        return [
            *(v.key for v in self.variations),
            *COLUMNS,
            *(f"switches.{n}" for n in self.control_names),
            *(ROBOT_COLUMNS if self.robots else ()),
            *TAIL,
        ]

    @property
    def failed(self) -> list[dict[str, Any]]:
        """The rows of cases that raised or did not converge."""
        return [row for row in self.rows.values() if row["status"] == "error" or row["success"] is False]

    def pending_row(self, case: Case) -> dict[str, Any]:
        """The row of a case that has not finished."""
        return {
            **case.values,
            "case": case.index,
            "id": case.id,
            "status": "pending",
            "success": None,
            "directory": f"cases/{case.id}",
            "message": "",
        }

    def summary(self) -> dict[str, Any]:
        """The content of ``sweep.json``."""
        return {
            "popocp_version": __version__,
            "status": self.status,
            "complete": self.status == "complete",
            "method": self.method,
            "robots": self.robots,
            "seed": self.seed,
            "zip": self.zipped,
            "vary": [{"key": v.key, "values": list(v.values), "log": v.log} for v in self.variations],
            "cases": len(self.cases),
            "finished": sum(r["status"] != "pending" for r in self.rows.values()),
            "failed": len(self.failed),
            "wall_time_s": self.wall_time_s,
            "rows": [self.rows[c.index] for c in self.cases],
        }

    def csv_text(self) -> str:
        """``sweep.csv``: the header and one row per case (lists as ``a;b``, missing values empty)."""
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self.columns, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for case in self.cases:
            writer.writerow({k: _cell(v) for k, v in self.rows[case.index].items()})
        return buffer.getvalue()

    def table(self) -> str:
        """A readable table: the varied values, status, J_fine and the wall time of every case."""
        keys = [v.key for v in self.variations]
        lines = ["  ".join([*(f"{k:>14}" for k in keys), f"{'status':>10}", f"{'J_fine':>10}", f"{'wall s':>7}"])]
        for case in self.cases:
            row = self.rows[case.index]
            fine = row.get("J_fine")
            lines.append(
                "  ".join(
                    [
                        *(f"{shorten(str(_cell(row[k])), 24):>14}" for k in keys),
                        f"{_status(row):>10}",
                        f"{fine:>10.6f}" if isinstance(fine, float) else f"{'':>10}",
                        f"{row.get('wall_time_s', 0.0) or 0.0:>7.1f}",
                    ]
                )
            )
        return "\n".join(lines)

    def plot(self) -> Figure:
        """J and the switching times against the varied key, or a heat map over two (:mod:`popocp.plotting.sweep`)."""
        from popocp.plotting.sweep import plot_sweep

        return plot_sweep(self)


def sweep(
    problem: Problem,
    vary: Sequence[str],
    directory: str | Path,
    *,
    zipped: bool = False,
    method: str = "direct",
    robots: int = 0,
    seed: int = 0,
    figures: bool = True,
    workers: int | None = None,
    scheduler: str | None = None,
    dashboard: bool = False,
    resume: bool = False,
    announce: Callable[[str], None] | None = None,
) -> Sweep:
    """Solve every case of a study and write ``directory`` (module docstring): :func:`prepare`, then :func:`run`.

    Parameters
    ----------
    problem
        The base problem.
    vary
        ``KEY=V1,V2,...`` or ``KEY=START:STOP:N[:log]`` per varied key, as ``popocp sweep --vary``.
    directory
        The output directory.
    zipped, method, robots, seed, figures
        As :func:`prepare`.
    workers, scheduler, dashboard
        Where the cases run (:class:`~popocp.studies.executor.Executor`): N local worker processes (default:
        the cores; 1: this process) or an existing Dask scheduler's address; whether a local cluster serves
        Dask's dashboard (on 127.0.0.1).
    resume
        Keep the finished cases of an earlier sweep in ``directory``.
    announce
        Called with one-line messages.

    Returns
    -------
    Sweep
        Every case's row (:attr:`Sweep.rows`), also in ``sweep.csv`` and ``sweep.json``.

    Examples
    --------
    >>> study = popocp.sweep(problem, ["epsilon=1e-4:1e-1:4:log"], "runs/eps", workers=2)  # doctest: +SKIP
    >>> [row["J_fine"] for row in study.rows.values()]                                      # doctest: +SKIP
    """
    executor = Executor(workers, scheduler, announce=announce, dashboard=dashboard)
    prepared = prepare(problem, vary, zipped=zipped, method=method, robots=robots, seed=seed, figures=figures)
    return run(prepared, directory, executor, resume=resume, announce=announce)


def prepare(
    problem: Problem,
    vary: Sequence[str],
    *,
    zipped: bool = False,
    method: str = "direct",
    robots: int = 0,
    seed: int = 0,
    figures: bool = True,
) -> Sweep:
    """Parse the variations and validate every case (nothing runs yet).

    Parameters
    ----------
    problem
        The base problem (its spec, with any ``--set`` applied).
    vary
        ``KEY=V1,V2,...`` or ``KEY=START:STOP:N[:log]`` (:func:`popocp.studies.cases.parse_variation`).
    zipped
        Pair the variations value by value instead of forming their Cartesian product.
    method
        A name in :data:`popocp.optimize.registry.METHODS`.
    robots, seed
        Run a Monte Carlo of this many robots on each case's optimum (0: none), seeded per case.
    figures
        Whether each case writes its figures.

    Raises
    ------
    SpecError
        For a bad variation or the first invalid case (named), or ``robots`` outside 0 … MAX_ROBOTS.
    """
    from popocp.optimize.registry import METHODS
    from popocp.studies.cases import parse_variation

    if not isinstance(problem, Problem):
        raise SpecError(
            f"the base problem must be a Problem from popocp.load (got {type(problem).__name__})", source="sweep"
        )
    if isinstance(vary, str) or not all(isinstance(text, str) for text in vary):
        raise SpecError(f"give a list of KEY=VALUES strings (got {vary!r})", source="--vary")
    for name, count in (("--robots", robots), ("--seed", seed)):
        if not whole_number(count):
            raise SpecError(f"{name} must be a whole number (got {count!r})", source="command line")
    if method not in METHODS:
        raise SpecError(f"unknown method {method!r} (allowed: {', '.join(METHODS)})", source="--method")
    if not (robots == 0 or 2 <= robots <= MAX_ROBOTS):
        raise SpecError(f"--robots must be 0 or from 2 to {MAX_ROBOTS:,} (got {robots})", source="command line")
    if seed < 0:
        raise SpecError(f"--seed must be >= 0 (got {seed})", source="command line")
    variations = tuple(parse_variation(text) for text in vary)
    settings = combine(variations, zipped)
    sweep = Sweep(variations, [], method, robots, seed, figures, zipped)
    sweep.cases = build_cases(problem, settings, sweep.run_settings)
    if robots:
        from popocp.analysis.agents import TimeStepNeeded, check_arguments

        for case in sweep.cases:
            try:
                check_arguments(case.problem, robots, seed, None)
            except TimeStepNeeded:  # a sweep has no option for the robots' time step
                raise SpecError(
                    f"{case.label}: its robots need a time step (its velocities vary in space or a state "
                    "diffuses), which a sweep does not take; run popocp simulate --dt on its result instead",
                    source="--robots",
                ) from None
            except ValueError as error:
                raise SpecError(f"{case.label}: {error}", source="--robots") from None
    return sweep


def run(
    sweep: Sweep,
    directory: str | Path,
    executor: Executor,
    *,
    resume: bool = False,
    announce: Callable[[str], None] | None = None,
) -> Sweep:
    """Run every case not already done and write the output directory (module docstring).

    Parameters
    ----------
    sweep
        From :func:`prepare`.
    directory
        The output directory: new, empty, or (with ``resume``) one of an earlier sweep.
    executor
        Where the cases run (entered here).
    resume
        Skip the cases whose directory ``cases/<id>`` is complete and unchanged (:func:`_finished_row`); a case
        whose directory is not is run again. Without it, a directory of an earlier sweep is refused.
    announce
        Called with one-line messages (cases skipped or run again, the dashboard's address).

    Returns
    -------
    Sweep
        ``sweep`` with every row filled and ``status`` ``complete``.

    Raises
    ------
    SpecError
        If ``directory`` is a file or a symbolic link, holds something that is not a sweep or a symbolic link
        (at any depth), or (without ``resume``) holds an earlier sweep.
    KeyboardInterrupt
        After ``sweep.json`` says ``interrupted`` (as after any other error once the sweep has started) and
        holds every finished case; the cases' directories stay.
    """
    clock = time.perf_counter()
    if not str(directory).strip():  # Path("") is the current directory
        raise SpecError("the output directory name is empty (give a directory, e.g. runs/mine)", source="sweep")
    directory = Path(directory)
    _claim(directory, resume)
    todo = []
    for case in sweep.cases:
        done = _finished_row(case, directory, sweep, announce) if resume else None
        sweep.rows[case.index] = done or sweep.pending_row(case)
        if done is None:
            todo.append(case)
    if announce and resume:
        announce(f"resuming: {len(sweep.cases) - len(todo)} of {len(sweep.cases)} cases are done")
    plans = [_plan(case, sweep, in_process=not executor.parallel) for case in todo]
    from popocp.plotting.figures import preload as preload_pyplot, save_figure

    tables = _Tables(sweep, directory)
    started = False
    try:
        with executor:  # first: a cluster that cannot be reached leaves no sweep.json that says "running"
            if executor.parallel:
                preload_pyplot()  # for sweep.png, while this process waits for the workers
            sweep.status, started = "running", True
            tables.write()
            for case, outcome in _outcomes(executor, todo, plans):
                if isinstance(outcome, TaskError):
                    sweep.rows[case.index] = {
                        **sweep.pending_row(case),
                        "status": "error",
                        "success": False,
                        "message": str(outcome),
                    }
                else:
                    write_directory(
                        directory / "cases" / case.id, "summary.json", functools.partial(_unpack, outcome.files)
                    )
                    sweep.rows[case.index] = {**sweep.pending_row(case), **outcome.row}
                sweep.wall_time_s = time.perf_counter() - clock
                tables.write_soon()
            tables.write()  # every case, before the cluster stops
        save_figure(sweep.plot(), directory / "sweep.png")
    except BaseException:
        if started:  # Ctrl-C or an error: the tables say so and hold every case that finished
            sweep.status, sweep.wall_time_s = "interrupted", time.perf_counter() - clock
            tables.write()
        raise
    sweep.status, sweep.wall_time_s = "complete", time.perf_counter() - clock
    tables.write()
    return sweep


def _outcomes(executor: Executor, cases: list[Case], plans: list[CasePlan]) -> Iterator[tuple[Case, Any]]:
    """Run every case's tasks (:class:`~popocp.studies.tasks.CasePlan`); yield ``(case, outcome)`` as each ends."""
    with executor.queue(len(cases), progress="sweep") as queue:
        owner: dict[int, tuple[Case, CasePlan, int]] = {}

        def submit(case: Case, plan: CasePlan, tasks: list[tuple[int, Task]]) -> None:
            for slot, (function, argument) in tasks:
                owner[queue.submit(function, argument, priority=plan.stage)] = (case, plan, slot)

        for case, plan in zip(cases, plans):
            submit(case, plan, plan.tasks())
        for number, value in queue:
            case, plan, slot = owner.pop(number)
            more, outcome = plan.take(slot, value)
            submit(case, plan, more)
            if outcome is None:
                continue
            if isinstance(outcome, TaskError):  # the case's other starts are of no use now
                siblings = [n for n, (_, other, _) in owner.items() if other is plan]
                queue.cancel(siblings)
                for sibling in siblings:
                    del owner[sibling]
            queue.advance()
            yield case, outcome


def _plan(case: Case, sweep: Sweep, in_process: bool) -> CasePlan:
    """A case's tasks: its starts one by one on a cluster if it has several (:mod:`popocp.studies.tasks`)."""
    from popocp.optimize.solve import first_guesses

    problem = case.problem
    first = None if in_process or problem.stationary else first_guesses(problem)
    several = first is not None and len(first) + len(problem.multistart.shifts) > 1
    return CasePlan(problem, _task(case, sweep, in_process), first if several else None)


def _task(case: Case, sweep: Sweep, in_process: bool) -> dict[str, Any]:
    """What a worker needs for a case: plain data only (the CasADi functions are built in the worker).

    In this process the validated Problem itself is passed too, so that it is not built a second time.
    """
    return {
        "data": case.problem.data,
        "source": case.problem.source,
        "id": case.id,
        "method": sweep.method,
        "robots": sweep.robots,
        "seed": case_seed(sweep.seed, case.id) if sweep.robots else None,
        "figures": sweep.figures,
        **({"problem": case.problem} if in_process else {}),
    }


def case_seed(seed: int, identity: str) -> int:
    """The Monte Carlo seed of a case: from ``SeedSequence(seed, spawn_key=(k,))``, k the case id as a number."""
    return int(
        np.random.SeedSequence(seed, spawn_key=(int(identity, 16),)).generate_state(1, np.uint64)[0] >> np.uint64(1)
    )


def _finished_row(
    case: Case, directory: Path, sweep: Sweep, announce: Callable[[str], None] | None
) -> dict[str, Any] | None:
    """The row of a case whose directory ``cases/<id>`` is a complete, unchanged result of this case.

    None if there is no such directory, or if it is not such a result: then ``announce`` says why and the
    directory is removed, so that the case runs again into a new one.

    Raises
    ------
    SpecError
        If a directory that is not such a result cannot be removed.
    """
    folder = directory / "cases" / case.id
    if not folder.exists():
        return None
    try:
        summary = _case_summary(case, folder, sweep.method)
        simulation = _case_simulation(folder, summary) if sweep.robots else None
    except SpecError as error:
        if announce:
            announce(f"{case.label}: running it again, its directory is incomplete or changed: {error}")
        _remove(folder)
        return None
    return {**sweep.pending_row(case), **case_row(summary, simulation)}


def _remove(path: Path) -> None:
    """Remove a file or a directory tree (without symbolic links: :func:`_claim` refused them).

    Raises
    ------
    SpecError
        ``PATH: cannot write: <why>`` if it cannot be removed.
    """
    try:
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    except OSError as error:
        raise write_error(path, error) from None


def _case_summary(case: Case, folder: Path, method: str) -> dict[str, Any]:
    """``summary.json`` of a case's directory that :meth:`popocp.Result.load` reads (complete, every file with
    the hash that it records), of this case and method, with the iterations and switching times of its files.

    Raises
    ------
    SpecError
        Naming the file that is missing, changed or corrupt, or the value of ``summary.json`` that is wrong.
    """
    from popocp.optimize.result import Result

    result = Result.load(folder)
    path = folder / "summary.json"
    summary = read_json(path, "summary")  # an object, as the load checked
    expected = {
        "spec_sha256": case.problem.sha256,
        "method": method,
        "iterations": result.iterations,
        "switching_times": result.switching_times,
    }
    for key, value in expected.items():
        if not isinstance(summary, dict) or summary.get(key) != value:
            raise SpecError(f"{key}: is not that of this case and of its files", source=str(path))
    return summary


#: What a case's row reads of its ``simulate.json`` (:class:`popocp.analysis.agents.Simulation`).
SIMULATION_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["J_mc", "ci95", "result_sha256"],
    "properties": {
        "J_mc": {"type": "number"},
        "result_sha256": {"type": "string"},
        "ci95": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
    },
}


def _case_simulation(folder: Path, summary: Mapping[str, Any]) -> dict[str, Any]:
    """``simulate.json`` of a case's directory, with what its row needs, of the result whose ``summary`` is given.

    Raises
    ------
    SpecError
        If it is missing, is not JSON, lacks a value of the row, was changed since it was written (its seal,
        :func:`popocp.io.sealed`) or is of another result (its ``result_sha256``).
    """
    from popocp.spec.validation import failure, validate

    path = folder / "simulate.json"
    simulation = read_json(path, "simulation")
    validate(simulation, SIMULATION_SCHEMA, failure(str(path), None), "simulate.json")
    check_seal(simulation, path)
    if simulation["result_sha256"] != summary[SEAL_KEY]:
        raise SpecError(f"result_sha256: is not that of summary.json's {SEAL_KEY}", source=str(path))
    return dict(simulation)


def _claim(directory: Path, resume: bool) -> None:
    """Refuse an output directory that is a file or a symbolic link, holds something else or a symbolic link, or
    (without ``resume``) an old sweep."""
    refuse_symlink(directory)
    if directory.exists():
        if not directory.is_dir():
            raise SpecError("cannot write: exists and is not a directory", source=str(directory))
        if any(directory.iterdir()):
            earlier = read_output(directory, "sweep.json")
            if earlier is None:
                raise in_the_way(directory, "sweep.json")
            if not resume:
                raise SpecError(
                    f"holds an earlier sweep ({earlier.get('status', '?')}): --resume continues it "
                    "(finished cases are kept), or choose another -o",
                    source=str(directory),
                )
            refuse_links_inside(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:  # a parent that is a file, or no permission
        raise write_error(directory, error) from None


class _Tables:
    """Writes ``sweep.csv`` and ``sweep.json`` atomically; :meth:`write_soon` at most once per :data:`INTERVAL_S`.

    Each write holds every row, so writing after every case would cost time quadratic in the cases (a sweep of
    :data:`~popocp.studies.cases.MAX_CASES` cases: 10^8 rows written). The pause after a write is also at least
    ten times the write's own duration, so that writing stays a small part of this process's time.
    """

    INTERVAL_S = 1.0

    def __init__(self, sweep: Sweep, directory: Path, clock: Callable[[], float] = time.perf_counter):
        self.sweep, self.directory, self.clock = sweep, directory, clock
        self.due = 0.0

    def write(self) -> None:
        start = self.clock()
        write_atomic(self.directory / "sweep.csv", self.sweep.csv_text())
        write_json(self.directory / "sweep.json", self.sweep.summary())
        end = self.clock()
        self.due = end + max(self.INTERVAL_S, 10 * (end - start))

    def write_soon(self) -> None:
        """Write if the pause after the last write is over (a case finished)."""
        if self.clock() >= self.due:
            self.write()


def _unpack(files: Mapping[str, bytes], staging: Path) -> None:
    """Write a worker's files (name → bytes) into the staging directory of a case."""
    for name, data in files.items():
        (staging / name).write_bytes(data)


def _cell(value: Any) -> Any:
    """A value as a CSV cell: lists as ``a;b``, None as empty."""
    if value is None:
        return ""
    if isinstance(value, (list, tuple)):
        return ";".join(str(_cell(v)) for v in value)
    if isinstance(value, dict):
        return json.dumps(value)
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:.10g}"
    return value


def _status(row: Mapping[str, Any]) -> str:
    if row["status"] in ("pending", "error"):
        return row["status"]
    return "ok" if row["success"] else "not conv."
