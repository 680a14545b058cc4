"""The sweep engine's targets (issue #17): parallel speed-up and overhead, measured end to end by the CLI.

Usage (from the repository root, on a quiet machine): ``OMP_NUM_THREADS=1 .venv/bin/python
benchmarks/sweep_study.py [--repeats R] [--quick]``. Writes ``benchmarks/SWEEP.md`` and ``benchmarks/sweep.json``.

1. **Speed-up**: an 8-case ε sweep of the paper's problem (its spec as it is, three starts per case, and with one
   start: ``multistart.shifts=[]``),
   ``--workers 1`` (in this process) against ``--workers 2`` (a local Dask cluster, started and stopped inside
   the timed command), alternating in one run; the wall time is the whole ``popocp sweep`` process. The
   numbers of both runs must be identical. After each pair, two ``--workers 1`` sweeps of alternate cases run
   at once (no Dask): the median of ``--workers 1`` over theirs is what two independent processes reach on
   this machine in the same run with the cases split in advance.
2. **Overhead**: a 64-case ε sweep of a tiny spec (the paper's with 16 cells and 10 intervals, with one start and
   with its own three): the whole command's wall time against the sum of the cases' solve times (``wall_time_s``
   of each case), without (and with ``--figures``, also with) the per-case figures, in this process, and on two
   workers (against half the sum). A 1-case sweep of the same
   spec, run beside each, splits the overhead into what a sweep pays once (start-up, imports, the cluster,
   sweep.png) and what it pays per case (validation, writing, scheduling).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SPEC = ROOT / "problems" / "milutinovic_lima_2006.yaml"
POPOCP = [sys.executable, "-m", "popocp.cli"]
ONE_START = ["--set", "multistart.shifts=[]"]
TINY_GRID = ["--set", "discretization.cells=16", "--set", "intervals=10"]
TINY = [*TINY_GRID, *ONE_START]
#: The speed-up sweep's ε values, 1e-8:1e-1:8:log, and the same as two halves of alternate cases
#: (:func:`halves_at_once`): the cases grow longer with ε, so each half has as many short as long ones.
EPSILONS = "epsilon=1e-8:1e-1:8:log"
HALVES = ("epsilon=1e-8,1e-6,1e-4,1e-2", "epsilon=1e-7,1e-5,1e-3,1e-1")

sys.path.insert(0, str(HERE))
from run import commit, machine  # noqa: E402


def sweep(arguments: list[str], directory: Path) -> tuple[float, dict]:
    """Run ``popocp sweep`` in a fresh process; its wall time and its sweep.json."""
    shutil.rmtree(directory, ignore_errors=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    clock = time.perf_counter()
    subprocess.run(
        [*POPOCP, "sweep", str(SPEC), *arguments, "-o", str(directory)], check=True, env=env, stdout=subprocess.DEVNULL
    )
    wall = time.perf_counter() - clock
    return wall, json.loads((directory / "sweep.json").read_text())


def halves_at_once(settings: list[str], directory: Path) -> float:
    """The wall time of two ``popocp sweep --workers 1`` processes run at once, of alternate cases (:data:`HALVES`).

    No Dask: what two independent processes reach on this machine at this moment with the cases split in advance
    (a cluster hands out cases as workers free up, and splits a case's starts).
    """
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    clock = time.perf_counter()
    runs = []
    for half, values in enumerate(HALVES):
        shutil.rmtree(directory / str(half), ignore_errors=True)
        command = [*POPOCP, "sweep", str(SPEC), *settings, "--vary", values, "--workers", "1"]
        runs.append(subprocess.Popen([*command, "-o", str(directory / str(half))], env=env, stdout=subprocess.DEVNULL))
    for run in runs:
        if run.wait() != 0:
            raise subprocess.CalledProcessError(run.returncode, run.args)
    return time.perf_counter() - clock


def numbers(summary: dict) -> list[tuple]:
    keys = ("J", "J_eps", "J_fine", "iterations", "status", "switches.u1", "switches.u2", "switches.u3")
    return [tuple(json.dumps(row.get(k)) for k in keys) for row in summary["rows"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="alternating repeats of every row (default 3)")
    parser.add_argument("--quick", action="store_true", help="tiny cases everywhere, one repeat (checks the script)")
    parser.add_argument("--figures", action="store_true", help="also time the tiny sweep with every case's figures")
    args = parser.parse_args()
    repeats = 1 if args.quick else args.repeats
    scratch = Path(tempfile.mkdtemp(prefix="popocp-sweep-bench-"))
    out: dict = {"commit": commit(), "machine": machine(), "repeats": repeats}
    try:
        out["speedup"] = []
        for label, spec_settings in (("the spec as it is (3 starts)", []), ("one start", ONE_START)):
            settings = TINY if args.quick else spec_settings
            speed: dict[int, list[float]] = {1: [], 2: []}
            halves: list[float] = []
            found = {}
            for _ in range(repeats):
                for workers in (1, 2):
                    wall, summary = sweep(
                        [*settings, "--vary", EPSILONS, "--workers", str(workers)], scratch / f"speed{workers}"
                    )
                    speed[workers].append(wall)
                    found.setdefault(workers, numbers(summary))
                    assert numbers(summary) == found[workers], "a repeat changed the numbers"
                halves.append(halves_at_once(settings, scratch / "halves"))
            serial, parallel = statistics.median(speed[1]), statistics.median(speed[2])
            out["speedup"].append(
                {
                    "run": label,
                    "walls_workers1_s": speed[1],
                    "walls_workers2_s": speed[2],
                    "walls_halves_at_once_s": halves,
                    "median_workers1_s": serial,
                    "median_workers2_s": parallel,
                    "median_halves_at_once_s": statistics.median(halves),
                    "speedup": serial / parallel,
                    "split_speedup": serial / statistics.median(halves),
                    "identical": found[1] == found[2],
                }
            )

        overhead = []
        runs = [
            ("one start, workers 1, no figures", TINY, ["--workers", "1", "--no-figures"]),
            ("one start, workers 2, no figures", TINY, ["--workers", "2", "--no-figures"]),
            ("the spec's 3 starts, workers 1, no figures", TINY_GRID, ["--workers", "1", "--no-figures"]),
            ("the spec's 3 starts, workers 2, no figures", TINY_GRID, ["--workers", "2", "--no-figures"]),
        ]
        if args.figures:
            runs.insert(1, ("one start, workers 1, figures", TINY, ["--workers", "1"]))
        for label, tiny, extra in runs:
            ratios, walls, sums, fixed, per_case = [], [], [], [], []
            parallel = 2 if "workers 2" in label else 1
            for _ in range(repeats):
                wall, summary = sweep([*tiny, "--vary", "epsilon=1e-6:1e-1:64:log", *extra], scratch / "overhead")
                total = sum(row["wall_time_s"] for row in summary["rows"])
                one_wall, one = sweep([*tiny, "--vary", "epsilon=1e-6", *extra], scratch / "overhead1")
                one_total = one["rows"][0]["wall_time_s"]
                walls.append(wall)
                sums.append(total)
                ratios.append(wall / (total / parallel) - 1)
                fixed.append(one_wall - one_total)
                per_case.append((wall - one_wall) / ((total - one_total) / parallel) - 1)
            overhead.append(
                {
                    "run": label,
                    "walls_s": walls,
                    "solve_sums_s": sums,
                    "overheads": ratios,
                    "median_overhead": statistics.median(ratios),
                    "fixed_s": fixed,
                    "per_case_overheads": per_case,
                    "median_fixed_s": statistics.median(fixed),
                    "median_per_case_overhead": statistics.median(per_case),
                }
            )
        out["overhead"] = overhead
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    (HERE / "sweep.json").write_text(json.dumps(out, indent=2) + "\n")
    how = f"medians of {repeats} alternating repeats" if repeats > 1 else "one run of each"
    lines = [
        "# Sweeps on Dask (issue #17)",
        "",
        (
            f"Made by `benchmarks/sweep_study.py` at commit {out['commit']} on {out['machine']['cpu']} "
            f"({out['machine']['cores']} cores), Python {out['machine']['python']}, casadi {out['machine']['casadi']}, "
            f"`OMP_NUM_THREADS=1`, {out['machine']['date']}; {how}. Wall times are "
            "whole `popocp sweep` processes (start-up, validation of every case, the cluster's start and stop, every "
            "file)."
        ),
        "",
        "## Parallel speed-up: 8-case ε sweep of the paper's problem (1e-8 … 1e-1)"
        + (" — QUICK: tiny cases" if args.quick else ""),
        "",
        (
            "| paper's spec | --workers 1 [s] | --workers 2 [s] | speed-up | target | numbers identical "
            "| two halves at once [s] | their speed-up |"
        ),
        "|---|---:|---:|---:|---:|---|---:|---:|",
        *(
            f"| {s['run']} | {s['median_workers1_s']:.1f} | {s['median_workers2_s']:.1f} "
            f"| **{s['speedup']:.2f}×** | ≥ 1.7× | {'yes' if s['identical'] else 'NO'} "
            f"| {s['median_halves_at_once_s']:.1f} | {s['split_speedup']:.2f}× |"
            for s in out["speedup"]
        ),
        "",
        (
            "*Two halves at once*: two `popocp sweep --workers 1` processes started together after each pair, of "
            "alternate cases (1e-8, 1e-6, 1e-4, 1e-2 and 1e-7, 1e-5, 1e-3, 1e-1), without Dask; *their speed-up* = "
            "the --workers 1 median over theirs: what two independent processes reached on this machine in the same "
            "run with the cases split in advance."
        ),
        "",
        "## Overhead: 64-case ε sweep of a tiny spec (the paper's, with 16 cells and 10 intervals)",
        "",
        (
            "Overhead = the command's wall time over the sum of the cases' solve times (on two workers: over half of "
            "it), minus 1. Target ≤ 10%."
        ),
        "",
        (
            "Split by a 1-case sweep run beside it: *once* = its wall time minus its solve time (start-up, imports, "
            "the cluster, sweep.png); *per case* = the other 63 cases' extra wall time over their solve times."
        ),
        "",
        "| run | wall [s] | sum of solve times [s] | overhead | once [s] | per case |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in out["overhead"]:
        lines.append(
            f"| {row['run']} | {statistics.median(row['walls_s']):.1f} | "
            f"{statistics.median(row['solve_sums_s']):.1f} | **{100 * row['median_overhead']:.1f}%** | "
            f"{row['median_fixed_s']:.2f} | {100 * row['median_per_case_overhead']:.1f}% |"
        )
    (HERE / "SWEEP.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
