"""Command line: ``popocp solve | compare | check | simulate | convergence | closed-loop | sweep | platoon``.

Exit codes: 0 solved, 1 the solver did not converge (files are still
written and ``status`` says why), 2 bad input (one line on stderr), 130
interrupted (Ctrl-C; no result is written). Any other error is a bug and
shows its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from popocp._version import __version__
from popocp.errors import SpecError
from popocp.optimize.registry import METHODS
from popocp.spec.limits import MAX_ANIMATION_FRAMES
from popocp.spec.validation import section_defaults


class OneLineParser(argparse.ArgumentParser):
    """An :class:`argparse.ArgumentParser` whose usage errors are one line, as every other error of popocp is:
    ``popocp solve: error: <what> (see popocp solve --help)``, exit code 2. Its subcommands' parsers are too."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="popocp", description="Optimal control of robot populations via their density PDE.")
    parser.add_argument("--version", action="version", version=f"popocp {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    def common(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("spec", type=Path, help="problem spec (YAML)")
        sub.add_argument(
            "--set",
            dest="settings",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override a spec value, e.g. discretization.cells=200 or solver.ipopt.max_iter=50",
        )

    solve = commands.add_parser(
        "solve", help="solve a problem and write summary.json, controls.csv, density.npz, figures"
    )
    common(solve)
    solve.add_argument("-o", "--output", help="output directory (default: runs/<problem name>)")
    solve.add_argument(
        "--method",
        choices=list(METHODS),
        default="direct",
        help="; ".join(f"{name}: {text}" for name, text in METHODS.items()),
    )
    solve.add_argument("--guess", type=Path, metavar="CONTROLS.csv", help="initial guess (replaces the spec's)")
    solve.add_argument("--quiet", action="store_true", help="do not show Ipopt's iterations")
    solve.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    solve.add_argument("--animation", action="store_true", help="also write animation.gif (one frame per interval)")

    comp = commands.add_parser("compare", help="direct and indirect method side by side on the same grid")
    common(comp)
    comp.add_argument("-o", "--output", help="output directory (default: runs/<problem name>-compare)")

    def parallel(
        sub: argparse.ArgumentParser,
        workers: str = "local Dask worker processes of one thread each (default: the cores); 1: this process",
    ) -> None:
        sub.add_argument("--workers", type=int, metavar="N", help=workers)
        sub.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://head:8786")
        sub.add_argument(
            "--dashboard", action="store_true", help="serve a local cluster's Dask dashboard (on 127.0.0.1 only)"
        )

    def controlled(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("source", type=Path, help="a result directory (from popocp solve) or a spec (with --controls)")
        sub.add_argument("--controls", type=Path, metavar="FILE.csv", help="controls to use with SPEC")
        sub.add_argument(
            "--set", dest="settings", action="append", default=[], metavar="KEY=VALUE", help="override a spec value"
        )
        sub.add_argument(
            "-o", "--output", help="output directory (default: the result directory, or runs/<problem name>-<command>)"
        )

    chk = commands.add_parser("check", help="minimum-principle check of a result directory or of SPEC --controls FILE")
    controlled(chk)
    chk.add_argument("--cells", type=int, help="check on this many cells (default: the solve's grid)")

    sim = commands.add_parser("simulate", help="Monte Carlo of individual robots under a result's or a file's controls")
    controlled(sim)
    sim.add_argument("--robots", type=int, default=100_000, help="number of robots (default 100000)")
    sim.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sim.add_argument(
        "--dt",
        type=float,
        help="time step of the positions, needed only for velocities that depend on the position (RK4) "
        "or states that diffuse (Euler–Maruyama)",
    )
    parallel(
        sim,
        "run the chunks of a large run (more than 10^6 robots) on N local Dask worker processes of one "
        "thread each (default 1: in this process, one after the other)",
    )

    conv = commands.add_parser("convergence", help="J and switching times against cells for each scheme")
    common(conv)
    conv.add_argument("--cells", type=int, nargs="+", help="cell counts (default: 50 100 200 400)")
    conv.add_argument("--schemes", nargs="+", help="schemes (default: upwind1 upwind3 upwind5)")
    conv.add_argument("-o", "--output", help="output directory (default: runs/<problem name>-convergence)")

    loop = commands.add_parser(
        "closed-loop",
        help="open against closed loop (re-planning from the observed robots) "
        "under disturbances, on common random numbers",
    )
    common(loop)
    defaults = section_defaults("popocp.spec", "closed_loop")

    def default(key: str) -> str:
        return f"(default: the spec's closed_loop.{key}, else {defaults[key]})"

    loop.add_argument("--robots", type=int, help=f"robots per replica {default('robots')}")
    loop.add_argument("--replicas", type=int, help=f"replicas {default('replicas')}")
    loop.add_argument("--seed", type=int, help=f"seed of every random stream {default('seed')}")
    loop.add_argument(
        "--replan-every", type=int, metavar="M", help=f"re-plan every M control intervals {default('replan_every')}"
    )
    loop.add_argument(
        "--disturb",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="speed_factor[.STATE], speed_spread, rate_factor, command_loss, failure_rate, "
        "observed_fraction, initial_shift (repeatable)",
    )
    loop.add_argument("--observe", choices=["full", "positions"], help=f"what the observer sees {default('observe')}")
    loop.add_argument(
        "--estimate",
        action="store_true",
        default=None,
        help="also re-plan on speeds fitted to the observed displacements (default: the spec's closed_loop.estimate)",
    )
    loop.add_argument("--method", choices=list(METHODS), default="direct", help="how the first plan is found")
    loop.add_argument(
        "--dt",
        type=float,
        help="time step of the positions, needed only for velocities that depend on the position (RK4) "
        "or states that diffuse (Euler–Maruyama)",
    )
    parallel(
        loop,
        "run the replicas on N local Dask worker processes of one thread each (default 1: in this "
        "process, one after the other); the numbers are the same for any N",
    )
    loop.add_argument("--no-figures", action="store_true", help="skip closed_loop.png")
    loop.add_argument("-o", "--output", help="output directory (default: runs/<problem name>-closed-loop)")

    sweep = commands.add_parser(
        "sweep",
        help="solve every case of a study (--vary KEY=V1,V2,... or START:STOP:N[:log]) "
        "in parallel on Dask; sweep.csv, sweep.json, sweep.png, cases/<id>/",
    )
    common(sweep)
    sweep.add_argument(
        "--vary",
        action="append",
        default=[],
        required=True,
        metavar="KEY=VALUES",
        help="a --set key and its values: V1,V2,... (YAML, e.g. 1e-3,1e-2) or START:STOP:N[:log]; "
        "several form their Cartesian product",
    )
    sweep.add_argument("--zip", action="store_true", help="pair the --vary values one by one instead")
    sweep.add_argument("--method", choices=list(METHODS), default="direct", help="how every case is solved")
    sweep.add_argument("--robots", type=int, default=0, help="also simulate this many robots on each optimum (J_mc)")
    sweep.add_argument("--seed", type=int, default=0, help="seed of the robots, spawned per case (default 0)")
    parallel(sweep)
    sweep.add_argument("--resume", action="store_true", help="keep the finished cases of an earlier run of -o")
    sweep.add_argument("--no-figures", action="store_true", help="skip each case's PNG figures (not sweep.png)")
    sweep.add_argument("-o", "--output", help="output directory (default: runs/<problem name>-sweep)")

    from popocp.platoon.cli import add_parser as add_platoon_parser

    add_platoon_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``popocp`` console script."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    warnings.showwarning = _one_line_warning
    args = _parser().parse_args(argv)
    try:
        return {
            "solve": _solve,
            "compare": _compare,
            "check": _check,
            "simulate": _simulate,
            "convergence": _convergence,
            "closed-loop": _closed_loop,
            "sweep": _sweep,
            "platoon": _platoon,
        }[args.command](args)
    except SpecError as error:
        print(f"popocp: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("popocp: interrupted", file=sys.stderr)
        return 130


def console() -> int:
    """The ``popocp`` console script: :func:`main`, then an exit that skips the last garbage collections.

    When the command has returned, every object still alive moves to the collector's permanent generation
    (:func:`gc.freeze`), so the collections of the interpreter's shutdown do not walk the objects of every
    library loaded (126 000 with Dask and the solve stack imported). That saved 0.1 s at the end of a solve and 0.3 s
    after a sweep on Dask on the development machine. Nothing that popocp writes waits for a collection: its
    files are closed and in place before the command returns. :func:`main`, called from Python, leaves the
    collector as it is.
    """
    code = main()
    gc.freeze()
    return code


def output_directory(given: str | None, default: Path) -> Path:
    """The directory of ``-o`` (``default`` without it); an empty name is refused, not read as the current directory.

    Raises
    ------
    SpecError
        For ``-o ''``.
    """
    if given is None:
        return default
    if not given.strip():
        raise SpecError(
            "-o: the output directory name is empty (give a directory, e.g. -o runs/mine)", source="command line"
        )
    return Path(given)


def _platoon(args) -> int:
    from popocp.platoon.cli import run

    return run(args)


def _announce(message: str) -> None:
    """Print a progress line of a command (``popocp: <message>``) at once."""
    print(f"popocp: {message}", flush=True)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"popocp: warning: {message}", file=sys.stderr)


def _load(args):
    from popocp.spec.problem import load

    return load(args.spec, args.settings)


def _solve(args) -> int:
    from popocp.io import read_controls, replaceable
    from popocp.optimize.solve import solve
    from popocp.plotting.background import figure_process
    from popocp.plotting.figures import preload as preload_pyplot

    problem = _load(args)
    directory = output_directory(args.output, Path("runs") / problem.name)
    replaceable(directory, "summary.json")  # a directory in the way fails now, not after the solve
    guess = None
    if args.guess is not None:
        guess = read_controls(args.guess, problem)
    if args.animation and problem.intervals + 1 > MAX_ANIMATION_FRAMES:
        raise SpecError(
            f"one frame per interval boundary: {problem.intervals + 1:,} frames, above the limit of "
            f"{MAX_ANIMATION_FRAMES:,} (at most {MAX_ANIMATION_FRAMES - 1:,} intervals)",
            source="--animation",
        )
    drawer = None if args.no_figures else figure_process()  # pyplot loads in its process while this one solves
    if drawer is None and not args.no_figures:
        preload_pyplot()
    with drawer or contextlib.nullcontext():
        result = solve(
            problem,
            args.method,
            guess=guess,
            verbose=not args.quiet,
            announce=_announce,
        )
        result.save(directory, figures=not args.no_figures, drawer=drawer)
    if args.animation:
        from popocp.plotting.animation import save_gif

        save_gif(result, directory / "animation.gif")
    print(_summary_text(result, directory))
    return 0 if result.success else 1


def _summary_text(result, directory: Path) -> str:
    lines = [
        "",
        (
            f"problem      {result.problem.name}  ({result.method}/{result.transcription}, "
            f"{result.problem.discretization.label} cells, {result.problem.discretization.scheme}, "
            f"{result.problem.intervals} intervals)"
        ),
        f"status       {result.status}  ({'success' if result.success else 'NOT CONVERGED'})",
        f"J            {result.J:.6f}",
        f"J_eps        {result.J_eps:.6f}",
        f"J_fine       {result.J_fine:.6f}  ({result.fine_cells} cells)",
        f"iterations   {result.iterations}  (winning start: {result.starts[result.winner].label})",
        f"wall time    {result.wall_time_s:.1f} s",
        f"mass out     {result.mass_out:.3g}   min density {result.min_density:.3g}",
    ]
    if result.stationary is not None:  # constant controls: the gap and the controls instead of switches
        gap = result.stationary
        lines.append(f"gap          {gap['gap']:.6g} per h  (relaxation time 1/gap = {gap['relaxation_time_h']:.4g} h)")
        lines.extend(
            f"control      {name} = {value:.6g}"
            for name, value in zip(result.problem.control_names, result.controls[0])
        )
    else:
        for name, times in result.switching_times.items():
            lines.append(f"switches     {name}: {', '.join(f'{t:.3f} h' for t in times) or 'none'}")
        for term in result.tracking():
            lines.append(
                f"tracking     {term['term']} at T: relative L2 {term['relative_l2']:.4g}, L1 {term['l1']:.4g}, "
                f"W1 {term['wasserstein1']:.4g}"
            )
    lines.append(f"written to   {directory}")
    return "\n".join(lines)


def _compare(args) -> int:
    from popocp.analysis.compare import compare, replaceable

    problem = _load(args)
    directory = output_directory(args.output, Path("runs") / f"{problem.name}-compare")
    replaceable(directory)  # a directory in the way fails now, not after both solves
    comparison = compare(problem, announce=_announce)
    comparison.save(directory)
    print(comparison.table())
    print(f"written to {directory}")
    return 0 if comparison.direct.success and comparison.indirect.success else 1


def _controlled_source(args, command: str):
    """``(problem, controls, multipliers, multipliers_source, output directory)`` of ``check``/``simulate``."""
    from popocp.io import read_controls
    from popocp.optimize.result import Result
    from popocp.spec.problem import load

    if args.source.is_dir():
        if args.controls is not None:
            raise SpecError("--controls is for a spec, not a result directory", source=str(args.source))
        result = Result.load(args.source)
        problem, controls = result.problem, result.controls
        multipliers, source = result.multipliers, result.multipliers_source
        if args.settings:
            changed = problem.with_settings(args.settings)
            if (changed.intervals, changed.horizon, changed.control_names) != (
                problem.intervals,
                problem.horizon,
                problem.control_names,
            ):
                raise SpecError(
                    "--set may not change intervals, horizon or controls of a result's controls",
                    source=str(args.source),
                )
            problem = changed
        return problem, controls, multipliers, source, output_directory(args.output, args.source)
    if args.controls is None:
        raise SpecError("give a result directory, or a spec with --controls FILE.csv", source=str(args.source))
    problem = load(args.source, args.settings)
    controls = read_controls(args.controls, problem)
    return problem, controls, None, "", output_directory(args.output, Path("runs") / f"{problem.name}-{command}")


def _check(args) -> int:
    from popocp.analysis.pmp import CheckOptions, check
    from popocp.io import refuse_symlink, write_json
    from popocp.plotting.figures import save_figure
    from popocp.spec.limits import MAX_CELLS

    if args.cells is not None and args.cells < 1:
        raise SpecError(f"--cells must be positive (got {args.cells})", source="command line")
    problem, controls, multipliers, source, directory = _controlled_source(args, "check")
    refuse_symlink(directory)
    if problem.stationary:
        raise SpecError(
            "a stationary design has no minimum principle in time to check; its optimum satisfies the "
            "first-order conditions of the box on the exact gradient (popocp.optimize.stationary)",
            source=problem.source,
            path="horizon",
        )
    if args.cells is not None and args.cells**problem.dimension > MAX_CELLS:
        raise SpecError(
            f"--cells {args.cells} gives {args.cells**problem.dimension:,} cells, above {MAX_CELLS:,} (the limit)",
            source="command line",
        )
    report = check(problem, controls, multipliers, source, CheckOptions(cells=args.cells))
    write_json(directory / "check.json", {**report.summary(), **_provenance(problem, args)})
    save_figure(report.plot(), directory / "check.png")
    print(report.text())
    print(f"written to {directory}")
    return 0 if report.ok else 1


def _provenance(problem, args) -> dict:
    """What ``check.json`` and ``simulate.json`` were made of: the effective spec's hash and the ``--set`` given,
    so that a file written beside a result from a changed problem says so (its hash differs from summary.json's)."""
    return {"spec_sha256": problem.sha256, "settings": list(args.settings)}


def _check_parallel(args) -> None:
    """Refuse bad ``--workers``/``--scheduler`` before anything is loaded (the defaults need no check)."""
    from popocp.studies.executor import check_workers

    if args.workers is not None or args.scheduler is not None:
        check_workers(args.workers, args.scheduler)


def _simulate(args) -> int:
    from popocp.analysis.agents import check_arguments, simulate
    from popocp.io import refuse_symlink, write_json
    from popocp.plotting.figures import save_figure

    if args.robots < 2:
        raise SpecError(f"--robots must be at least 2 (got {args.robots})", source="command line")
    _check_parallel(args)
    problem, controls, _, _, directory = _controlled_source(args, "simulate")
    refuse_symlink(directory)
    try:
        check_arguments(problem, args.robots, args.seed, args.dt)
    except ValueError as error:
        raise SpecError(str(error), source="command line") from None
    run = simulate(
        problem,
        controls,
        robots=args.robots,
        seed=args.seed,
        dt=args.dt,
        workers=args.workers,
        scheduler=args.scheduler,
        dashboard=args.dashboard,
        announce=_announce,
    )
    write_json(directory / "simulate.json", {**run.summary(), **_provenance(problem, args)})
    save_figure(run.plot(), directory / "simulate.png")
    print(run.text())
    print(f"written to {directory}")
    return 0


def _convergence(args) -> int:
    from popocp.analysis.convergence import DEFAULT_CELLS, check_grids, convergence
    from popocp.discretize.schemes import SCHEMES
    from popocp.io import replaceable, write_atomic, write_directory, write_json

    problem = _load(args)
    cells = args.cells or list(DEFAULT_CELLS)
    schemes = args.schemes or list(SCHEMES)
    check_grids(cells, schemes, ("--cells", "--schemes"))
    try:
        problem.with_settings({"discretization.cells": cells[-1]})  # the limits of the finest grid
    except SpecError as error:
        raise SpecError(f"{cells[-1]}: {error.reason}", source="--cells") from None
    directory = output_directory(args.output, Path("runs") / f"{problem.name}-convergence")
    replaceable(directory, "convergence.json")  # a directory in the way fails now, not after the study
    study = convergence(problem, cells, schemes, announce=_announce)
    table = study.table()
    print(table)

    def write(staging: Path) -> None:
        write_atomic(staging / "convergence.md", table + "\n")
        summary = {"spec": str(args.spec), "popocp_version": __version__, **study.summary()}
        write_json(staging / "convergence.json", summary)

    write_directory(directory, "convergence.json", write)  # both files at once, like every other output
    print(f"written to {directory}")
    return 0


def _closed_loop(args) -> int:
    from popocp.control.receding_horizon import closed_loop
    from popocp.io import replaceable

    _check_parallel(args)
    problem = _load(args)
    directory = output_directory(args.output, Path("runs") / f"{problem.name}-closed-loop")
    replaceable(directory, "closed_loop.json")
    study = closed_loop(
        problem,
        robots=args.robots,
        replicas=args.replicas,
        seed=args.seed,
        replan_every=args.replan_every,
        disturbances=args.disturb,
        observe=args.observe,
        estimate=args.estimate,
        method=args.method,
        dt=args.dt,
        workers=args.workers,
        scheduler=args.scheduler,
        dashboard=args.dashboard,
        announce=_announce,
    )
    study.save(directory, figures=not args.no_figures)
    print(study.table())
    print(f"written to {directory}")
    return 0


def _sweep(args) -> int:
    from popocp.studies.executor import Executor, check_workers
    from popocp.studies.sweep import prepare, run

    workers = check_workers(args.workers, args.scheduler)
    executor = Executor(workers, args.scheduler, announce=_announce, dashboard=args.dashboard)
    problem = _load(args)
    directory = output_directory(args.output, Path("runs") / f"{problem.name}-sweep")
    sweep = prepare(
        problem,
        args.vary,
        zipped=args.zip,
        method=args.method,
        robots=args.robots,
        seed=args.seed,
        figures=not args.no_figures,
    )
    _announce(f"{len(sweep.cases)} cases, all valid; running them")
    run(sweep, directory, executor, resume=args.resume, announce=_announce)
    print(sweep.table())
    failed = sweep.failed
    if failed:
        print(f"{len(failed)} of {len(sweep.cases)} cases failed or did not converge (see status and message)")
    print(f"written to {directory}")
    return 1 if failed else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console())
