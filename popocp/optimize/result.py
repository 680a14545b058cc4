"""The outcome of a solve: controls, densities, costs, diagnostics; saving and plotting."""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import yaml

from popocp._version import __version__
from popocp.errors import SpecError, quote
from popocp.io import (
    OUTPUT_KINDS,
    check_seal,
    file_hashes,
    output_kind,
    read_bounded,
    read_controls_csv,
    sealed,
    write_atomic,
    write_controls_csv,
    write_directory,
    write_json,
    write_npz,
)
from popocp.optimize.solution import Solution
from popocp.optimize.switching import schedule_switching_times
from popocp.spec.limits import MAX_RESULT_FILE_BYTES
from popocp.spec.problem import Problem, load
from popocp.spec.validation import failure, validate

#: libyaml's emitter where PyYAML has it (4x faster, the same text for popocp's specs), else the Python one.
SPEC_DUMPER: type[yaml.SafeDumper] = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

#: Snapshot times as fractions of T: 0.6, 1.2, 1.8, 2.4 and 3 h for the paper (Figs. 4-5).
SNAPSHOT_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.animation import FuncAnimation
    from matplotlib.figure import Figure

    from popocp.plotting.background import FigureProcess


def problem_and_controls(
    source: Result | Problem, controls: np.ndarray | None, caller: str
) -> tuple[Problem, np.ndarray]:
    """``(problem, controls)`` of a Result, or of a Problem with the ``controls`` given for it.

    ``caller`` is the function as a message names it, e.g. ``"check()"``.

    Raises
    ------
    TypeError
        If ``source`` is neither a Result nor a Problem.
    ValueError
        A Problem without controls; a :class:`~popocp.errors.SpecError` for controls of the wrong shape, not
        finite or outside the bounds (:meth:`Problem.checked_controls`).
    """
    if isinstance(source, Result):
        return source.problem, source.controls
    if not isinstance(source, Problem):
        raise TypeError(
            f"{caller} takes a Result (popocp.solve) or a Problem (popocp.load(path)) with its controls, "
            f"not {type(source).__name__}"
        )
    if controls is None:
        raise ValueError("controls are required with a Problem (or pass a Result)")
    return source, source.checked_controls(controls)


@dataclass(frozen=True)
class Start:
    """One start of a multi-start solve, with its own Solution.

    Attributes
    ----------
    label
        Where the start came from (``spec guess``, ``random 1 (seed 0)``, ``best shifted by +3 intervals``, ...).
    J, J_eps
        Eq. (3) and eq. (15) of its optimum on the solve grid.
    solution
        The solver's outcome: controls, status, iterations, cost history and the presolve run.
    """

    label: str
    J: float
    J_eps: float
    solution: Solution

    def summary(self) -> dict[str, Any]:
        """One entry of ``summary.json``'s ``starts``."""
        presolve = self.solution.presolve
        return {
            "label": self.label,
            "J": self.J,
            "J_eps": self.J_eps,
            "status": self.solution.status,
            "success": self.solution.success,
            "iterations": self.solution.iterations,
            "presolve": None
            if presolve is None
            else {
                "iterations": presolve.iterations,
                "status": presolve.status,
                "J_eps": float(cast("np.ndarray", presolve.cost_history)[-1, 1]),  # the indirect method's
            },
        }


@dataclass(frozen=True)
class Result:
    """A solved (or attempted) problem, like :class:`scipy.optimize.OptimizeResult`.

    Attributes
    ----------
    success, status, message
        Whether the solver converged, its status string and a one-line message.
    controls
        ``(K, C)`` controls, constant on each interval.
    x, y
        Cell centres along x, and along y for a plane problem (else None).
    rho
        ``(N, K + 1, M)`` cell averages at the interval boundaries ``t``; in the
        plane M = nx·ny in the cell order ``i * ny + j`` (see :meth:`density`).
    J, J_eps
        Eq. (3) and eq. (15) on the solve grid.
    J_fine
        J of the same controls re-simulated on ``fine_cells`` cells.
    multipliers
        ``(K, N*M)`` multipliers of the dynamics constraints (see
        popocp.optimize.solution.Solution for the convention).
    starts
        Every start, in the order they ran, each with its own :class:`~popocp.Solution`.
    winner
        Index into ``starts`` of the best start (the largest J^ε), whose controls these are.
    stationary
        For ``horizon: stationary`` (:func:`popocp.optimize.solve.solve_stationary`): the spectral gap
        ``gap`` (per hour) of the generator at the controls and ``relaxation_time_h`` = 1/gap; else None.
        Then ``controls`` is one row, and ``rho`` holds ρ* at both ends of the one unit interval.
    """

    problem: Problem
    method: str
    transcription: str
    success: bool
    status: str
    message: str
    controls: np.ndarray
    x: np.ndarray
    t: np.ndarray
    rho: np.ndarray
    J: float
    J_eps: float
    J_fine: float
    fine_cells: int
    wall_time_s: float
    mass_out: float
    min_density: float
    steps_per_interval: int
    multipliers: np.ndarray = field(repr=False)
    multipliers_source: str = ""
    starts: tuple[Start, ...] = ()
    winner: int = 0
    y: np.ndarray | None = None
    stationary: dict[str, float] | None = None

    @property
    def iterations(self) -> int:
        """Iterations of the winning start's solver (NCG iterations of a presolve not included).

        ``sum(s.solution.iterations for s in result.starts)`` counts every start.
        """
        return self.starts[self.winner].solution.iterations

    @property
    def cost_history(self) -> np.ndarray | None:
        """``(iterations + 1, 2)``: J and J^ε of the winning start per iteration (indirect method), else None."""
        return self.starts[self.winner].solution.cost_history

    def density(self, state: str | int, index: int) -> np.ndarray:
        """Density of one state at ``t[index]``: ``(M,)`` on an interval, ``(nx, ny)`` in the plane."""
        i = self.problem.state_names.index(state) if isinstance(state, str) else state
        density: np.ndarray = self.rho[i, index].reshape(self.problem.discretization.shape)
        return density

    @property
    def switching_times(self) -> dict[str, list[float]]:
        """Control name → switching times in hours (see :func:`popocp.optimize.switching.switching_times`)."""
        return schedule_switching_times(self.problem, self.controls)

    def summary(self) -> dict[str, Any]:
        """The content of ``summary.json``."""
        return {
            "problem": self.problem.name,
            "J": self.J,
            "J_eps": self.J_eps,
            "J_fine": self.J_fine,
            "status": self.status,
            "success": self.success,
            "message": self.message,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
            "switching_times": self.switching_times,
            "grid": {
                "cells": self.problem.discretization.cells,
                "shape": list(self.problem.discretization.shape),
                "scheme": self.problem.discretization.scheme,
                "fine_cells": self.fine_cells,
                "rk4_steps_per_interval": self.steps_per_interval,
            },
            "method": self.method,
            "transcription": self.transcription,
            "mass_out": self.mass_out,
            "min_density": self.min_density,
            "multipliers_source": self.multipliers_source,
            **({"tracking": tracking} if (tracking := self.tracking()) else {}),  # only with tracking terms
            "starts": [s.summary() for s in self.starts],
            "winning_start": self.starts[self.winner].label,
            "spec": self.problem.source,
            "spec_sha256": self.problem.sha256,
            "popocp_version": __version__,
            **({} if self.stationary is None else {"stationary": self.stationary}),
        }

    def tracking(self) -> list[dict[str, Any]]:
        """Relative L2, L1 and Wasserstein-1 distances at T of each tracking term (:mod:`popocp.analysis.distances`)."""
        from popocp.analysis.distances import tracking

        return tracking(self.problem, self.rho[:, -1, :])

    def save(self, directory: str | Path, figures: bool = True, drawer: FigureProcess | None = None) -> Path:
        """Write the result directory: all of its files appear at once, or none (:func:`popocp.io.write_directory`).

        The files are ``summary.json``, ``controls.csv``, ``density.npz``, ``spec.yaml``, ``cost_history.csv``
        for the indirect method, and the PNG figures. An existing result directory is replaced; any other
        non-empty directory is refused (a :class:`SpecError`). ``summary.json`` records the SHA-256 of every
        other file under ``files``, and of its own values as ``content_sha256`` (:func:`popocp.io.sealed`), which
        :meth:`load` checks. Returns ``directory``.

        With a ``drawer`` (:class:`popocp.plotting.background.FigureProcess`) the figures are drawn in its
        process while this one writes the other files; the files are the same.
        """

        def write(staging: Path) -> None:
            self._write_files(staging, figures, drawer)
            write_json(staging / "summary.json", sealed({**self.summary(), "files": file_hashes(staging)}))

        return write_directory(Path(directory), "summary.json", write)

    def _write_files(self, directory: Path, figures: bool, drawer: FigureProcess | None = None) -> None:
        """Every file of the result directory but ``summary.json``; the figures by ``drawer`` if given."""
        from popocp.plotting import figures as plots
        from popocp.plotting.background import FigureProcessGone

        if not figures or drawer is None:
            self._write_data(directory)
            if figures:
                plots.save_figures(self, directory)
            return
        try:
            drawn = drawer.submit(plots.save_figures, self, directory)
        except FigureProcessGone:  # killed since it started (out of memory, say): draw here
            self._write_files(directory, figures)
            return
        try:
            self._write_data(directory)
            drawn.result()  # the worker's error, if any, is raised here
        except FigureProcessGone:
            plots.save_figures(self, directory)
        finally:  # on an error or Ctrl-C the caller removes `directory`: not while the worker may write into it
            if not drawn.done():
                drawer.kill()

    def _write_data(self, directory: Path) -> None:
        """The files of the result directory but ``summary.json`` and the figures."""
        spec = {k: v for k, v in self.problem.data.items() if k != "initial_guess"}
        write_atomic(
            directory / "spec.yaml",
            f"# effective spec of this result (from {Path(self.problem.source).name})\n"
            + yaml.dump(spec, Dumper=SPEC_DUMPER, sort_keys=False, allow_unicode=True),
        )
        write_controls_csv(directory / "controls.csv", self.problem.control_names, self.problem.horizon, self.controls)
        arrays = {
            "x": self.x,
            "t": self.t,
            "rho": self.rho,
            "states": np.array(self.problem.state_names),
            "shape": np.array(self.problem.discretization.shape),
            "multipliers": self.multipliers,
        }
        if self.y is not None:
            arrays["y"] = self.y
        if self.cost_history is not None:
            arrays["cost_history"] = self.cost_history
            rows = ["iteration,J,J_eps", *(f"{k},{J:.17g},{Je:.17g}" for k, (J, Je) in enumerate(self.cost_history))]
            write_atomic(directory / "cost_history.csv", "\n".join(rows) + "\n")
        write_npz(directory / "density.npz", **arrays)

    @classmethod
    def load(cls, directory: str | Path) -> Result:
        """Read a result directory written by :meth:`save`, checking that it is complete and of one run.

        ``summary.json`` must have the values its ``content_sha256`` was made of
        (no hand edit), and every file it lists must be there with its recorded
        SHA-256; ``density.npz`` must hold the arrays of the problem in
        ``spec.yaml``, each checked by its header (shape, type, at most
        :data:`~popocp.spec.limits.MAX_RESULT_FILE_BYTES` bytes) before it is read.

        Returns
        -------
        Result
            With the problem of ``spec.yaml`` (without its initial guess).
            ``starts`` holds the winning start only, with what the files keep
            of its :class:`~popocp.Solution` (controls, multipliers, cost
            history, status and iterations; not its presolve run or solver
            statistics): the other starts' solutions are not saved, and
            ``summary.json`` lists them all.

        Raises
        ------
        SpecError
            For a directory that is not a result, or is incomplete, mixed (a
            file of another run) or corrupt, naming the file.
        """
        directory = Path(directory)
        summary_path = directory / "summary.json"
        if not summary_path.is_file():
            other = output_kind(directory)
            found = f"a popocp {OUTPUT_KINDS[other]} ({other}), " if other else ""
            inside = "; its cases are results, in cases/<id>/" if other == "sweep.json" else ""
            raise SpecError(f"{found}not a result directory (no summary.json){inside}", source=str(directory))
        summary = _read_summary(summary_path)
        for name, digest in summary["files"].items():
            if Path(name).name != name:
                raise SpecError(f"files: {name!r} is not a file name", source=str(summary_path))
            if not (directory / name).is_file():
                raise SpecError(f"incomplete result directory: {name} is missing", source=str(directory))
            data = read_bounded(directory / name, MAX_RESULT_FILE_BYTES, "result file")
            if hashlib.sha256(data).hexdigest() != digest:
                raise SpecError(
                    "does not match the hash in summary.json (changed, or from another run)",
                    source=str(directory / name),
                )
        problem = load(directory / "spec.yaml")
        controls = read_controls_csv(
            directory / "controls.csv",
            problem.control_names,
            problem.horizon,
            problem.intervals,
            (problem.model.control_lower, problem.model.control_upper),
        )
        arrays = _read_arrays(directory / "density.npz", problem)
        grid = summary["grid"]
        winner = next((s for s in summary["starts"] if s["label"] == summary["winning_start"]), None)
        if winner is None:
            raise SpecError(
                f"winning_start {quote(summary['winning_start'])} is not one of the starts", source=str(summary_path)
            )
        solution = Solution(
            controls,
            winner["status"],
            winner["success"],
            winner["iterations"],
            arrays["multipliers"],
            summary["multipliers_source"],
            cost_history=arrays.get("cost_history"),
        )
        return cls(
            problem=problem,
            method=summary["method"],
            transcription=summary["transcription"],
            success=summary["success"],
            status=summary["status"],
            message=summary["message"],
            controls=controls,
            x=arrays["x"],
            t=arrays["t"],
            rho=arrays["rho"],
            J=summary["J"],
            J_eps=summary["J_eps"],
            J_fine=summary["J_fine"],
            fine_cells=grid["fine_cells"],
            wall_time_s=summary["wall_time_s"],
            mass_out=summary["mass_out"],
            min_density=summary["min_density"],
            steps_per_interval=grid["rk4_steps_per_interval"],
            multipliers=arrays["multipliers"],
            multipliers_source=summary["multipliers_source"],
            starts=(Start(winner["label"], winner["J"], winner["J_eps"], solution),),
            winner=0,
            y=arrays.get("y"),
            stationary=summary.get("stationary"),
        )

    def plot(self) -> Figure:
        """Controls (like the paper's Fig. 3) and density snapshots (Figs. 4-5); returns the figure."""
        from popocp.plotting import figures as plots

        return plots.overview(self)

    def plot_controls(self) -> Figure:
        """The controls against time, one panel per control (the paper's Fig. 3)."""
        from popocp.plotting import figures as plots

        return plots.plot_controls(self)

    def plot_density(self) -> Figure:
        """Density snapshots of every state with mass, with the terminal weights (the paper's Figs. 4-5)."""
        from popocp.plotting import figures as plots

        return plots.plot_density(self)

    def animate(self, interval_ms: int = 80, states: Sequence[str | int] | None = None) -> FuncAnimation:
        """Animate the densities over the interval-boundary times ``t``.

        Parameters
        ----------
        interval_ms
            Delay between frames in milliseconds.
        states
            State names or indices to show; default: every state with non-zero density.

        Returns
        -------
        matplotlib.animation.FuncAnimation
            One frame per entry of ``t`` (see :func:`popocp.plotting.animation.animate`).
        """
        from popocp.plotting import animation

        return animation.animate(self, interval_ms=interval_ms, states=states)

    def snapshot_indices(self, fractions: tuple[float, ...] = SNAPSHOT_FRACTIONS) -> list[int]:
        """Indices into ``t`` nearest to the given fractions of T (0.6, 1.2, 1.8, 2.4, 3 h for the paper)."""
        return [int(np.argmin(np.abs(self.t - f * self.problem.horizon))) for f in fractions]


#: Files that every result directory has (``summary.json`` lists them with their hashes).
RESULT_FILES = ("spec.yaml", "controls.csv", "density.npz")

_NUMBER = {"type": "number"}
_INTEGER = {"type": "integer", "minimum": 0}
_STRING = {"type": "string"}

#: What :meth:`Result.load` needs of ``summary.json`` (written by :meth:`Result.save`; other keys are not read).
SUMMARY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": [
        "method",
        "transcription",
        "success",
        "status",
        "message",
        "J",
        "J_eps",
        "J_fine",
        "wall_time_s",
        "mass_out",
        "min_density",
        "multipliers_source",
        "starts",
        "winning_start",
        "grid",
        "files",
    ],
    "properties": {
        **dict.fromkeys(("J", "J_eps", "J_fine", "wall_time_s", "mass_out", "min_density"), _NUMBER),
        **dict.fromkeys(
            ("method", "transcription", "status", "message", "multipliers_source", "winning_start"), _STRING
        ),
        "success": {"type": "boolean"},
        "stationary": {
            "type": "object",
            "required": ["gap", "relaxation_time_h"],
            "properties": {"gap": _NUMBER, "relaxation_time_h": _NUMBER},
        },
        "grid": {
            "type": "object",
            "required": ["fine_cells", "rk4_steps_per_interval"],
            "properties": {"fine_cells": _INTEGER, "rk4_steps_per_interval": _INTEGER},
        },
        "starts": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["label", "J", "J_eps", "status", "success", "iterations"],
                "properties": {
                    "label": _STRING,
                    "J": _NUMBER,
                    "J_eps": _NUMBER,
                    "status": _STRING,
                    "success": {"type": "boolean"},
                    "iterations": _INTEGER,
                },
            },
        },
        "files": {
            "type": "object",
            "required": list(RESULT_FILES),
            "additionalProperties": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
        },
    },
}


def _read_summary(path: Path) -> dict[str, Any]:
    """``summary.json``, checked against :data:`SUMMARY_SCHEMA`."""
    try:
        summary: dict[str, Any] = json.loads(read_bounded(path, MAX_RESULT_FILE_BYTES, "summary"))
    except ValueError as error:
        if isinstance(error, SpecError):
            raise
        raise SpecError(f"not valid JSON: {str(error).splitlines()[0]}", source=str(path)) from None
    if isinstance(summary, dict) and "popocp_version" in summary and "files" not in summary:
        raise SpecError("written by a popocp without file hashes; solve again", source=str(path))
    validate(summary, SUMMARY_SCHEMA, failure(str(path), None), "summary.json")
    check_seal(summary, path)
    return summary


def _read_arrays(path: Path, problem: Problem) -> dict[str, np.ndarray]:
    """The arrays of ``density.npz``, each header checked against the problem's shapes before it is read."""
    states, intervals, shape = len(problem.states), problem.intervals, problem.discretization.shape
    cells = problem.discretization.cells
    expected: dict[str, tuple[int | None, ...]] = {
        "x": (shape[0],),
        "t": (intervals + 1,),
        "rho": (states, intervals + 1, cells),
        "states": (states,),
        "shape": (problem.dimension,),
        "multipliers": (intervals, states * cells),
        "cost_history": (None, 2),
    }
    if problem.dimension == 2:
        expected["y"] = (shape[1],)
    required = {"x", "t", "rho", "states", "shape", "multipliers"} | ({"y"} if problem.dimension == 2 else set())
    source = str(path)
    try:
        with zipfile.ZipFile(path) as archive:
            members = {name.removesuffix(".npy"): name for name in archive.namelist()}
            missing = sorted(required - set(members))
            if missing:
                raise SpecError(f"has no array {missing[0]!r}", source=source)
            arrays = {}
            for key, name in members.items():
                if key not in expected:
                    raise SpecError(f"unexpected array {key!r}", source=source)
                with archive.open(name) as handle:
                    version = np.lib.format.read_magic(handle)
                    if version not in ((1, 0), (2, 0)):
                        raise SpecError(f"array {key!r}: unsupported .npy version {version}", source=source)
                    shape, _, dtype = (
                        np.lib.format.read_array_header_1_0(handle)
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0(handle)
                    )
                wanted = expected[key]
                if (
                    dtype.hasobject
                    or len(shape) != len(wanted)
                    or any(w is not None and n != w for n, w in zip(shape, wanted))
                    or int(np.prod(shape, dtype=np.int64)) * dtype.itemsize > MAX_RESULT_FILE_BYTES
                ):
                    raise SpecError(
                        f"array {key!r} has shape {shape} of {dtype}, not the problem's "
                        f"{tuple('any' if w is None else w for w in wanted)}",
                        source=source,
                    )
                with archive.open(name) as handle:
                    arrays[key] = np.lib.format.read_array(handle, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as error:
        if isinstance(error, SpecError):
            raise
        raise SpecError(
            f"not a readable npz file: {str(error).splitlines()[0] if str(error) else type(error).__name__}",
            source=source,
        ) from None
    return arrays
