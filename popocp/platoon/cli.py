"""The ``popocp platoon SCENARIO`` verb: run both stages, tabulate, write logs and figures.

For the scenario's own combination and each of its ``compare`` entries it
writes into the output directory (default ``runs/<scenario name>``):

* ``platoon.json`` (the scenario, its levels, notes, one row per combination,
  and the SHA-256 of every other file), ``summary.csv``, ``summary.md``: one
  row per combination (steady task errors, collisions, peak speeds, margins,
  σ_min, damping), followed by notes (e.g. snapshot times after the end,
  which are dropped);
* ``log-<combination>.csv``: per step and level σ_min, damping, activation
  and task error; ``run-<combination>.npz``: all arrays of the run;
* ``trajectories.png``, ``task_errors.png``, ``distances.png``,
  ``conditioning.png``, ``speeds.png``, ``tracking.png`` (the scenario's own
  combination) and ``animation.gif``.

The directory is written whole (:func:`popocp.io.write_directory`): it
replaces an earlier platoon run with everything in it, or is not written at
all, and a directory of another kind is refused before the runs start.

Exit codes: 0 done, 1 the scenario's own combination diverged, in stage 1
(references) or stage 2 (a vehicle's state); one line on stderr says when
and which, and the files are still written, cut before the divergence; 2 bad input (one line on stderr, raised as
:class:`popocp.errors.SpecError` and reported by :func:`popocp.cli.main`).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from popocp.platoon.scenario import Scenario
    from popocp.platoon.simulate import Run

#: What a divergence of each stage means, for the message of exit code 1.
DIVERGED: dict[str | None, str] = {
    "references": "stage 1: a reference position",
    "vehicles": "stage 2: a vehicle's state",
}

#: The file that marks a platoon run's directory (:data:`popocp.io.OUTPUT_KINDS`).
MARKER = "platoon.json"


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``platoon`` verb to the subparsers of ``popocp``'s command line."""
    sub = subparsers.add_parser(
        "platoon",
        help="platoon kinematic control (Antonelli & Chiaverini 2006): "
        "stage-1 references, stage-2 tracking, comparison, figures",
    )
    sub.add_argument("scenario", type=Path, help="platoon scenario (YAML)")
    sub.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario value, e.g. duration=10 or combination.method=dls",
    )
    sub.add_argument("-o", "--output", help="output directory (default: runs/<scenario name>)")
    sub.add_argument("--no-compare", action="store_true", help="run only the scenario's own combination")
    sub.add_argument("--no-figures", action="store_true", help="skip the PNG figures and the animation")
    sub.add_argument("--no-animation", action="store_true", help="skip the animation")
    return sub


def run(args: argparse.Namespace) -> int:
    """Run the ``platoon`` verb (see the module docstring)."""
    from popocp.cli import output_directory
    from popocp.io import replaceable
    from popocp.platoon.scenario import load
    from popocp.platoon.simulate import BLOWUP, simulate

    scenario = load(args.scenario, args.settings)
    directory = output_directory(args.output, Path("runs") / scenario.name)
    replaceable(directory, MARKER)  # a directory in the way fails now, not after the runs
    if not args.no_figures:
        from popocp.plotting.figures import preload

        preload()
    combinations = (scenario.combination,) if args.no_compare else scenario.combinations
    runs = []
    for combination in combinations:
        print(f"popocp: platoon {scenario.name}: {combination.label}", flush=True)
        runs.append(simulate(scenario, combination))
    save(scenario, runs, directory, figures=not args.no_figures, animation=not args.no_animation)
    print(markdown_table([r.summary() for r in runs]))
    for note in scenario.notes:
        print(f"note: {note}")
    print(f"written to {directory}")
    own = runs[0]
    if own.diverged_at is None:
        return 0
    print(
        f"popocp: platoon {scenario.name}: {own.references.combination.label} diverged at t = {own.diverged_at:g} s "
        f"({DIVERGED[own.diverged_stage]} stopped being finite or left the |p| < {BLOWUP:g} box); "
        "the files hold the run up to then",
        file=sys.stderr,
    )
    return 1


def save(scenario: Scenario, runs: list[Run], directory: Path, figures: bool = True, animation: bool = True) -> Path:
    """Write the output directory of ``runs`` (see the module docstring): all of its files appear at once, or none.

    Parameters
    ----------
    scenario
        The scenario that was run.
    runs
        One run per combination, the scenario's own first.
    directory
        Where the files go. An earlier platoon run there is replaced with everything in it; any other
        non-empty directory is refused (:func:`popocp.io.write_directory`).
    figures, animation
        Also write the PNG figures, and ``animation.gif`` with them.

    Returns
    -------
    pathlib.Path
        ``directory``.

    Raises
    ------
    popocp.errors.SpecError
        If ``directory`` is in the way or cannot be written.
    """
    from popocp.io import file_hashes, write_atomic, write_directory, write_json, write_npz

    rows = [r.summary() for r in runs]

    def write(staging: Path) -> None:
        write_atomic(staging / "summary.csv", csv_table(rows))
        notes = "".join(f"\nNote: {note}.\n" for note in scenario.notes)
        write_atomic(staging / "summary.md", f"# {scenario.name}\n\n{markdown_table(rows)}\n{notes}")
        for r in runs:
            slug = r.references.combination.slug
            write_atomic(staging / f"log-{slug}.csv", step_log(r))
            write_npz(staging / f"run-{slug}.npz", **arrays(r))
        if figures:
            _figures(runs, staging, animation)
        write_json(staging / MARKER, {**summary(scenario, rows), "files": file_hashes(staging)})

    return write_directory(directory, MARKER, write)


def summary(scenario: Scenario, rows: list[dict]) -> dict[str, Any]:
    """The content of ``platoon.json`` but ``files``: the scenario and one row per combination."""
    from popocp._version import __version__

    return {
        "scenario": scenario.name,
        "source": scenario.source,
        "duration": scenario.duration,
        "dt": scenario.dt,
        "vehicles": scenario.vehicles.count,
        "kind": scenario.vehicles.kind,
        "controller": scenario.tracking.controller,
        "levels": [entry.name for entry in scenario.levels],
        "notes": list(scenario.notes),
        "runs": rows,
        "popocp_version": __version__,
    }


def _figures(runs: list[Run], directory: Path, animation: bool) -> None:
    from popocp.platoon import plots
    from popocp.plotting.figures import save_figure

    for name, make in (
        ("trajectories", plots.plot_trajectories),
        ("task_errors", plots.plot_task_errors),
        ("distances", plots.plot_distances),
        ("conditioning", plots.plot_conditioning),
        ("speeds", plots.plot_speeds),
    ):
        save_figure(make(runs), directory / f"{name}.png")
    save_figure(plots.plot_tracking(runs[0]), directory / "tracking.png")
    if animation:
        plots.save_animation(runs[0], directory / "animation.gif")


def _cell(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def markdown_table(rows: list[dict]) -> str:
    """The summary rows as a markdown table (``–`` where undefined)."""
    keys = [k for k in rows[0] if k not in ("form", "method", "damping", "threshold")]
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(_cell(row[k]) for k in keys) + " |" for row in rows]
    return "\n".join(lines)


def csv_table(rows: list[dict]) -> str:
    """The summary rows as CSV (empty where undefined)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)
    return buffer.getvalue()


def step_log(run: Run) -> str:
    """CSV with one row per step: ``t``, the peak reference speed, and per level σ_min, damping, activation, error."""
    refs = run.references
    header = ["t", "peak_reference_speed"]
    for name in refs.names:
        header += [f"sigma_min:{name}", f"damping:{name}", f"activation:{name}", f"error:{name}"]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    speed = refs.speed.max(axis=1)
    for k, t in enumerate(refs.t):
        row = [f"{t:.10g}", f"{speed[k]:.17g}"]
        for j in range(len(refs.names)):
            row += [
                f"{v:.17g}"
                for v in (refs.sigma_min[k, j], refs.damping[k, j], refs.activation[k, j], refs.errors[k, j])
            ]
        writer.writerow(row)
    return buffer.getvalue()


def arrays(run: Run) -> dict:
    """The arrays of a run for ``run-<combination>.npz``."""
    refs = run.references
    return {
        "t": refs.t,
        "levels": np.array(refs.names),
        "reference_position": refs.position,
        "reference_velocity": refs.velocity,
        "vehicle_state": np.stack([tr.state for tr in run.tracks], axis=1),
        "vehicle_command": np.stack([tr.command for tr in run.tracks], axis=1),
        "tracking_error": run.tracking_error,
        "task_error": refs.errors,
        "activation": refs.activation,
        "sigma_min": refs.sigma_min,
        "damping": refs.damping,
    }
