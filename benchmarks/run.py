"""popocp benchmarks: writes benchmarks/RESULTS.md (a table) and benchmarks/results.json.

Usage (from the repository root, after ``pip install -e . rockit-meco``):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/run.py [--quick] [--cases paper,scaling,options,peer]

Every job runs in a fresh Python process (benchmarks/worker.py), so import and
build costs are counted and peak memory is the job's own. End-to-end times are
the wall time of that process (start-up, import, load, build, solve, write).
These are benchmarks, not tests: CI does not run them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from popocp.analysis.convergence import observed_order, richardson
from popocp.io import write_atomic, write_json

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SPEC = "problems/milutinovic_lima_2006.yaml"
PLANE_SPEC = "problems/plane_gather.yaml"
#: The direct method's budget on a plane grid (issue: the largest grid within 10 minutes and 8 GB).
PLANE_DIRECT_BUDGET_S = 600
PLANE_DIRECT_MEMORY_MB = 8192
SINGLE = ["multistart.shifts=[]"]


def run_job(
    job: dict, threads: int = 1, timeout: float = 3600, package: Path | None = None, env: dict | None = None
) -> dict:
    """Run one job in a fresh process; adds its wall time. ``package``: a checkout whose popocp the job imports;
    ``env``: more environment variables."""
    path = [str(package)] if package is not None else []
    env = {
        **os.environ,
        **(env or {}),
        "OMP_NUM_THREADS": str(threads),
        "MPLBACKEND": "Agg",
        "PYTHONPATH": os.pathsep.join([*path, str(HERE), os.environ.get("PYTHONPATH", "")]),
    }
    clock = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, str(HERE / "worker.py"), json.dumps(job)],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout:.0f} s", "wall_s": timeout}
    wall = time.perf_counter() - clock
    job_commit = commit()
    if done.returncode != 0:
        return {
            "error": done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}",
            "wall_s": wall,
            "commit": job_commit,
        }
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "wall_s": wall, "commit": job_commit}


def commit() -> str:
    """Short hash of the checked-out commit (with '+' when the working tree differs from it)."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False).stdout.strip()

    changed = git(
        "status",
        "--porcelain",
        "--untracked-files=no",
        "--",
        ".",
        ":!benchmarks/*.md",
        ":!benchmarks/*.json",
    )  # the benchmark scripts' own outputs (RESULTS.md, SWEEP.md, sweep.json, …), which a run rewrites
    return git("rev-parse", "--short", "HEAD") + ("+" if changed else "")


def fast_path_cases(repeats: int, baseline: str) -> list[dict]:
    """The paper's one-start direct solve on this checkout and on ``baseline`` (a git revision), alternating in
    one run, through the Python API (issue #15: rates by position and diffusion must keep the paper's broadcast
    at today's speed) and as the ``popocp solve`` command, end to end (issue #13)."""
    jobs = {
        "": {"kind": "solve", "spec": SPEC, "settings": SINGLE, "method": "direct"},
        "popocp solve, ": {"kind": "cli", "spec": SPEC, "settings": SINGLE},
    }
    label = subprocess.run(
        ["git", "rev-parse", "--short", baseline], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    runs: dict[str, list[dict]] = {
        f"{kind}{name}": [] for kind in jobs for name in ("this checkout", f"baseline {label}")
    }
    with tempfile.TemporaryDirectory() as directory:
        checkout = Path(directory) / "baseline"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(checkout), baseline], cwd=ROOT, check=True, capture_output=True
        )
        try:
            for _ in range(repeats):
                for kind, job in jobs.items():
                    runs[f"{kind}this checkout"].append(run_job(job))
                    runs[f"{kind}baseline {label}"].append(run_job(job, package=checkout))
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(checkout)], cwd=ROOT, check=False, capture_output=True
            )
    rows = []
    for name, done in runs.items():
        good = [r for r in done if "J_eps" in r]
        row = {"case": f"fast path, {name}", **(done[-1] if not good else good[-1]), "repeats": len(good)}
        for key in ("wall_s", "solve_s", "build_s"):
            if good and key in good[0]:
                row[key] = float(np.median([r[key] for r in good]))
        rows.append(row)
    return rows


def fast_path_summary(rows: list[dict]) -> list[str]:
    """The ratios of this checkout's paper solve to the baseline's (measured in one run)."""
    by_case = {r["case"]: r for r in rows if "J_eps" in r}
    mine = by_case.get("fast path, this checkout")
    base = next((r for case, r in by_case.items() if case.startswith("fast path, baseline")), None)
    if not (mine and base):
        return []
    baseline = base["case"].removeprefix("fast path, ")
    lines = [
        "",
        (
            f"Fast path (the paper's broadcast, one start, direct; medians of {mine['repeats']}, alternating in one "
            f"run): solve {mine['solve_s']:.1f} s on this checkout against {base['solve_s']:.1f} s on "
            f"{baseline}: **{mine['solve_s'] / base['solve_s']:.2f}×**; J^ε "
            f"{mine['J_eps']:.15g} against {base['J_eps']:.15g}."
        ),
    ]
    command, command_base = (
        by_case.get("fast path, popocp solve, this checkout"),
        by_case.get(f"fast path, popocp solve, {baseline}"),
    )
    if command and command_base:
        lines[-1] += (
            f" The `popocp solve` command, end to end: {command['wall_s']:.2f} s against {command_base['wall_s']:.2f} s"
            f" (**{command['wall_s'] / command_base['wall_s']:.2f}×**)."
        )
    return lines


def repeated(job: dict, repeats: int, threads: int = 1) -> dict:
    """Median wall and solve time over ``repeats`` runs (the other fields from the last run)."""
    runs = [run_job(job, threads) for _ in range(repeats)]
    last = dict(runs[-1])
    for key in ("wall_s", "solve_s", "build_s"):
        values = [r[key] for r in runs if key in r]
        if values:
            last[key] = statistics.median(values)
            last[f"{key}_all"] = values
    last["repeats"] = repeats
    return last


def paper_cases(repeats: int) -> list[dict]:
    rows = []
    for label, settings in (("single start", SINGLE), ("spec multi-start (3 starts)", [])):  # the command itself
        job = {"kind": "cli", "spec": SPEC, "settings": settings}
        rows.append({"case": f"paper, popocp solve, {label}", **repeated(job, repeats)})
    for method in ("direct", "indirect"):
        for label, settings in (("single start", SINGLE), ("spec multi-start (3 starts)", [])):
            job = {"kind": "solve", "spec": SPEC, "settings": settings, "method": method, "write": True}
            rows.append({"case": f"paper, {method}, {label}", **repeated(job, repeats)})
    return rows


def scaling_cases(cells: list[int], repeats: int) -> list[dict]:
    rows = []
    for method in ("direct", "indirect"):
        for m in cells:
            job = {"kind": "solve", "spec": SPEC, "settings": [*SINGLE, f"discretization.cells={m}"], "method": method}
            rows.append({"case": f"scaling, {method}", "cells": m, **repeated(job, repeats if m <= 400 else 1)})
    return rows


def option_cases(cells: int, shooting_cells: int) -> list[dict]:
    """Transcriptions and Ipopt options; full-space multiple shooting on a coarser grid (it is slow)."""
    variants = [
        ("reduced, NCG presolve (default)", cells, [], 1),
        ("reduced, no presolve", cells, ["transcription.presolve=none"], 1),
        (
            "reduced, no presolve, limited-memory Hessian",
            cells,
            ["transcription.presolve=none", "solver.ipopt.hessian_approximation=limited-memory"],
            1,
        ),
        ("reduced, NCG presolve, 2 threads", cells, [], 2),
        ("reduced, NCG presolve", shooting_cells, [], 1),
        (
            "multiple shooting, no presolve, MUMPS METIS (default)",
            shooting_cells,
            ["transcription.method=multiple_shooting", "transcription.presolve=none"],
            1,
        ),
        (
            "multiple shooting, no presolve, MUMPS auto ordering",
            shooting_cells,
            [
                "transcription.method=multiple_shooting",
                "transcription.presolve=none",
                "solver.ipopt.mumps_pivot_order=7",
            ],
            1,
        ),
        (
            "multiple shooting, no presolve, METIS, 2 threads",
            shooting_cells,
            ["transcription.method=multiple_shooting", "transcription.presolve=none"],
            2,
        ),
        ("multiple shooting, NCG presolve", shooting_cells, ["transcription.method=multiple_shooting"], 1),
    ]
    rows = []
    for label, m, settings, threads in variants:
        job = {
            "kind": "solve",
            "spec": SPEC,
            "settings": [*SINGLE, f"discretization.cells={m}", *settings],
            "method": "direct",
        }
        rows.append({"case": f"options, {label}", "cells": m, "threads": threads, **run_job(job, threads)})
    return rows


def peer_cases(grids: list[int], shooting_cells: int) -> list[dict]:
    """rockit on the identical model; popocp's same transcription where it is affordable, and its default."""
    rows = []
    for cells in grids:
        settings = [*SINGLE, f"discretization.cells={cells}"]
        rows.append(
            {
                "case": "peer, rockit MultipleShooting (RK4, exact Hessian)",
                "cells": cells,
                **run_job({"kind": "rockit", "spec": SPEC, "settings": settings}),
            }
        )
        if cells <= shooting_cells:
            rows.append(
                {
                    "case": "peer, popocp multiple_shooting, no presolve",
                    "cells": cells,
                    **run_job(
                        {
                            "kind": "solve",
                            "spec": SPEC,
                            "method": "direct",
                            "settings": [
                                *settings,
                                "transcription.method=multiple_shooting",
                                "transcription.presolve=none",
                            ],
                        }
                    ),
                }
            )
        rows.append(
            {
                "case": "peer, popocp default (reduced, NCG presolve)",
                "cells": cells,
                **run_job({"kind": "solve", "spec": SPEC, "method": "direct", "settings": settings}),
            }
        )
    return rows


def fatrop_cases(grids: list[int], spec_guess_cells: int) -> list[dict]:
    """fatrop against Ipopt on the identical multiple-shooting NLP (``solver.name``), from the same starts: the
    NCG presolve point on every grid, and the spec's guess (no presolve) where Ipopt's many iterations from it
    stay affordable."""
    rows = []
    for cells in grids:
        for presolve in ("ncg", "none") if cells <= spec_guess_cells else ("ncg",):
            for solver in ("ipopt", "fatrop"):
                settings = [
                    *SINGLE,
                    f"discretization.cells={cells}",
                    "transcription.method=multiple_shooting",
                    f"transcription.presolve={presolve}",
                    f"solver.name={solver}",
                ]
                job = {"kind": "solve", "spec": SPEC, "method": "direct", "settings": settings}
                start = "the NCG presolve point" if presolve == "ncg" else "the spec's guess"
                rows.append(
                    {"case": f"fatrop, multiple shooting, {solver}, from {start}", "cells": cells, **run_job(job)}
                )
    return rows


def diffusion_cases(cells: int, repeats: int) -> list[dict]:
    """Stiff noise (issue #15): the paper's problem with D = 0.05 on the moving states against D = 0 on the same
    grid, one start (the exact half steps of the diffusion must add no RK4 steps, and at most 3× the solve time)."""
    rows = []
    for diffusion in (0.0, 0.05):
        noise = [] if diffusion == 0 else [f"states[0].diffusion={diffusion}", f"states[1].diffusion={diffusion}"]
        job = {
            "kind": "solve",
            "spec": SPEC,
            "method": "direct",
            "settings": [*SINGLE, f"discretization.cells={cells}", *noise],
        }
        rows.append({"case": f"diffusion, D = {diffusion:g}", "cells": cells, **repeated(job, repeats)})
    return rows


def diffusion_summary(rows: list[dict]) -> list[str]:
    """The stiffness targets of issue #15 from the two diffusion rows (ratios measured in one run)."""
    cases = {r["case"]: r for r in rows if r["case"].startswith("diffusion") and "solve_s" in r}
    calm, stiff = cases.get("diffusion, D = 0"), cases.get("diffusion, D = 0.05")
    if not (calm and stiff):
        return []
    steps, solve = stiff["steps"] / calm["steps"], stiff["solve_s"] / calm["solve_s"]
    return [
        "",
        (
            f"Stiff noise, D = 0.05 against D = 0 on {stiff['cells']} cells (medians of {stiff['repeats']}): "
            f"RK4 steps per interval {stiff['steps']} against {calm['steps']} (**{steps:.2f}×**, target ≤ 2×), "
            f"solve {stiff['solve_s']:.1f} s against {calm['solve_s']:.1f} s (**{solve:.2f}×**, target ≤ 3×)."
        ),
    ]


def closed_loop_cases(robots: int, replicas: int) -> list[dict]:
    """A full closed-loop study row (issue: under a minute; re-plans median ≤ 0.3 s, p95 ≤ 0.5 s on 128 cells)."""
    job = {
        "kind": "closed_loop",
        "spec": SPEC,
        "settings": [],
        "robots": robots,
        "replicas": replicas,
        "replan_every": 5,
        "disturbances": ["speed_factor=0.8"],
    }
    return [{"case": f"closed loop, speed_factor 0.8, {robots:,} robots × {replicas} replicas, M = 5", **run_job(job)}]


def profile_cases(cells: list[int]) -> list[dict]:
    """Breakdown of one direct solve (NCG presolve, then Ipopt) by where the time goes."""
    return [
        {
            "case": "profile, direct",
            "cells": m,
            **run_job({"kind": "profile", "spec": SPEC, "settings": [*SINGLE, f"discretization.cells={m}"]}),
        }
        for m in cells
    ]


def thread_cases(repeats: int, plane_cells: int) -> list[dict]:
    """One start of the direct method (the profile job) with the Hessian on 1 and on 2 threads
    (``POPOCP_NUM_THREADS``), alternating, on the paper's problem and on ``plane_gather``'s plane."""
    problems = {
        "paper": (SPEC, SINGLE),
        "plane": (PLANE_SPEC, [f"discretization.cells={plane_cells}"]),
    }
    runs: dict[tuple[str, int], list[dict]] = {(name, n): [] for name in problems for n in (1, 2)}
    for _ in range(repeats):
        for (name, n), done in runs.items():
            spec, settings = problems[name]
            job = {"kind": "profile", "spec": spec, "settings": settings}
            done.append(run_job(job, env={"POPOCP_NUM_THREADS": str(n)}))
    rows = []
    for (name, n), done in runs.items():
        good = [r for r in done if "nlp_hess_l_s" in r]
        row = {"case": f"threads, {name}, Hessian on {n}", **(good[-1] if good else done[-1]), "repeats": len(good)}
        for key in ("wall_s", "ipopt_s", "nlp_hess_l_s"):
            if good:
                row[key] = float(np.median([r[key] for r in good]))
        rows.append(row)
    return rows


def thread_summary(rows: list[dict]) -> list[str]:
    """The Hessian's time on 2 threads against 1 (medians measured alternating in one run)."""
    by_case = {r["case"]: r for r in rows if r["case"].startswith("threads") and "nlp_hess_l_s" in r}
    lines = []
    for name in ("paper", "plane"):
        one, two = by_case.get(f"threads, {name}, Hessian on 1"), by_case.get(f"threads, {name}, Hessian on 2")
        if not (one and two):
            continue
        lines += [
            "",
            (
                f"Hessian threads (`POPOCP_NUM_THREADS`), {name}, {one['cells']} cells, one start, medians of "
                f"{min(one['repeats'], two['repeats'])} alternating: the {one['hessian_calls']} Hessians took "
                f"{two['nlp_hess_l_s']:.2f} s on 2 threads against {one['nlp_hess_l_s']:.2f} s on 1 "
                f"(**{two['nlp_hess_l_s'] / one['nlp_hess_l_s']:.2f}×**); Ipopt {two['ipopt_s']:.2f} s against "
                f"{one['ipopt_s']:.2f} s, the whole process {two['wall_s']:.2f} s against {one['wall_s']:.2f} s."
            ),
        ]
    return lines


def montecarlo_cases(robots: int, repeats: int) -> list[dict]:
    """10^6 robots × 100 intervals under the direct optimum (the time is the simulation's alone)."""
    job = {"kind": "montecarlo", "spec": SPEC, "settings": SINGLE, "robots": robots, "seed": 1}
    return [{"case": f"Monte Carlo, {robots:,} robots", **repeated(job, repeats)}]


def plane_cases(indirect_grids: list[int], direct_grids: list[int]) -> list[dict]:
    """plane_gather (5 states, 100 intervals): the indirect method on growing square grids, then the direct
    method until a grid misses the budget of 10 minutes and 8 GB."""
    rows = []
    for method, grids in (("indirect", indirect_grids), ("direct", direct_grids)):
        for m in grids:
            job = {"kind": "solve", "spec": PLANE_SPEC, "settings": [f"discretization.cells={m}"], "method": method}
            row = run_job(job, timeout=PLANE_DIRECT_BUDGET_S if method == "direct" else 3600)
            rows.append({"case": f"plane, {method}", "grid": f"{m}×{m}", **row, "cells": m * m})
            if method == "direct" and ("solve_s" not in row or row["peak_memory_mb"] > PLANE_DIRECT_MEMORY_MB):
                break  # the budget is missed: larger grids will miss it too
    return rows


def exponent(rows: list[dict], method: str, group: str = "scaling") -> float | None:
    """Least-squares slope of log(solve time) against log(cells)."""
    points = [(r["cells"], r["solve_s"]) for r in rows if r["case"] == f"{group}, {method}" and "solve_s" in r]
    if len(points) < 2:
        return None
    cells, times = np.log(np.array(points)).T
    return float(np.polyfit(cells, times, 1)[0])


def richardson_value(rows: list[dict]) -> float | None:
    """Richardson value of the direct J from the three finest scaling grids (popocp.convergence's formulas)."""
    values = [r["J"] for r in rows if r["case"] == "scaling, direct" and "J" in r][-3:]
    if len(values) < 3:
        return None
    return richardson(values, observed_order(values)[-1])


def targets(rows: list[dict], reference: float | None) -> list[str]:
    """The speed issue's targets against the measured rows, saying by how much a missed one is missed."""
    by_case = {r["case"]: r for r in rows}
    out = ["", "## Targets", ""]
    direct = by_case.get("paper, direct, single start")
    if direct and "wall_s" in direct:
        verdict = (
            "met" if direct["wall_s"] <= 5 else f"missed by {direct['wall_s'] - 5:.1f} s ({direct['wall_s'] / 5:.2f}×)"
        )
        out.append(
            f"- Paper's problem, direct, end-to-end ≤ 5 s: {direct['wall_s']:.2f} s on {direct['cells']} cells "
            f"(solve {direct['solve_s']:.2f} s): **{verdict}**; stretch ≤ 2 s: "
            f"{'met' if direct['wall_s'] <= 2 else 'missed'}."
        )
    command = by_case.get("paper, popocp solve, single start")
    if command and "wall_s" in command:
        verdict = "met" if command["wall_s"] <= 3 else f"missed by {command['wall_s'] - 3:.1f} s"
        out.append(
            f"- Restructuring target, `popocp solve` with one start end-to-end ≤ 3 s: "
            f"{command['wall_s']:.2f} s (the command, figures drawn beside the solve): **{verdict}**."
        )
    multistart = by_case.get("paper, popocp solve, spec multi-start (3 starts)")
    if multistart and "wall_s" in multistart:
        out.append(f"  The README's command runs the spec's three starts: {multistart['wall_s']:.2f} s end-to-end.")
    profiles = [r for r in rows if r["case"] == "profile, direct" and "ipopt_s" in r]
    profile = next(
        (r for r in profiles if direct and r["cells"] == direct.get("cells")), profiles[0] if profiles else None
    )
    if profile:
        total = profile["presolve_s"] + profile["ipopt_s"]
        out.append(
            f"  Where the time goes (profile on {profile['cells']} cells): the exact dense Hessian of the reduced "
            f"problem, {profile['nlp_hess_l_s']:.2f} s of {total:.2f} s "
            f"({100 * profile['nlp_hess_l_s'] / total:.0f}%, {profile['hessian_calls']} evaluations); "
            f"Ipopt's own work (KKT solves) is {profile['ipopt_internal_s']:.2f} s."
            + (
                f" Python start-up, imports and writing the files and figures add "
                f"{direct['wall_s'] - direct['solve_s']:.1f} s to the end-to-end time."
                if direct
                else ""
            )
        )
    indirect = by_case.get("paper, indirect, single start")
    if indirect and "wall_s" in indirect:
        out.append(
            f"- Paper's problem, indirect ≤ 1 s: solve {indirect['solve_s']:.2f} s "
            f"(**{'met' if indirect['solve_s'] <= 1 else 'missed'}** for the solve); end-to-end "
            f"{indirect['wall_s']:.2f} s (**{'met' if indirect['wall_s'] <= 1 else 'missed'}** end-to-end: "
            f"start-up, imports, J_fine on the 16× grid and the figures)."
        )
    loops = [r for r in rows if r["case"].startswith("closed loop") and "replan_time_s" in r]
    for r in loops:
        times = r["replan_time_s"]
        ok = times["median"] <= 0.3 and times["p95"] <= 0.5
        out.append(
            f"- Closed loop, re-plans on 128 cells median ≤ 0.3 s and p95 ≤ 0.5 s: median {times['median']:.3f} s, "
            f"p95 {times['p95']:.3f} s over {r['replans']} re-plans: **{'met' if ok else 'missed'}**; the "
            f"study row ({r['case'].split(', ', 2)[2]}; the first plan, shared by a study's rows, took "
            f"{r['build_s']:.1f} s before it) in under a minute: {r['solve_s']:.1f} s: "
            f"**{'met' if r['solve_s'] < 60 else 'missed'}**; loss recovered "
            f"{100 * r['recovered']:.1f}% (J {r['J_open']:.4f} → {r['J_closed']:.4f})."
        )
    peers = [r for r in rows if r["case"].startswith("peer")]
    if peers:
        largest = max(r["cells"] for r in peers)
        rockit = next((r for r in peers if "rockit" in r["case"] and r["cells"] == largest and "J_eps" in r), None)
        ours = next((r for r in peers if "default" in r["case"] and r["cells"] == largest and "J_eps" in r), None)
        if rockit and ours:
            speedup = rockit["wall_s"] / ours["wall_s"]
            out.append(
                f"- ≥ 5× faster than rockit on the identical model ({largest} cells): {speedup:.0f}× "
                f"(**{'met' if speedup >= 5 else 'missed'}**). J^ε: popocp {ours['J_eps']:.6f}, rockit "
                f"{rockit['J_eps']:.6f}"
                + (
                    " (the same)."
                    if abs(ours["J_eps"] - rockit["J_eps"]) < 1e-6 * abs(rockit["J_eps"])
                    else " – different local optima of the same discretised problem: from u = 0.5 rockit's Ipopt "
                    "stops at the optimum popocp's indirect method also finds, popocp's NCG presolve plus "
                    "Ipopt reaches the better one. With the identical transcription (popocp "
                    "multiple_shooting, no presolve) both reach the same J^ε on 30 cells, and there popocp "
                    "is not faster than rockit: the speed comes from the reduced formulation."
                )
            )
    biggest = next((r for r in rows if r["case"] == "scaling, direct" and r.get("cells") == 1600), None)
    if biggest:
        memory = biggest.get("peak_memory_mb", float("nan"))
        out.append(
            f"- M = 1600, direct: {'finished' if 'solve_s' in biggest else 'did not finish'} in "
            f"{biggest.get('wall_s', float('nan')):.0f} s, peak memory {memory:.0f} MB "
            f"(**{'met' if 'solve_s' in biggest and memory < 4096 else 'missed'}**, limit 4 GB)."
        )
    if reference is not None and direct and "J" in direct:
        deviation = 100 * abs(direct["J"] - reference) / reference
        out.append(
            f"- J within 0.1% of the Richardson value: {deviation:.3f}% on {direct['cells']} cells "
            f"(**{'met' if deviation <= 0.1 else 'missed'}**)."
        )
    return out


def plane_summary(rows: list[dict]) -> list[str]:
    """The plane issue's targets: indirect on 64×64 ≤ 60 s; the direct method's largest grid; exponents."""
    plane = [r for r in rows if r["case"].startswith("plane")]
    if not plane:
        return []
    out = ["", f"Plane (`{PLANE_SPEC}`, 5 states, 100 intervals, upwind5; cells = nx·ny):"]
    target = next((r for r in plane if r["case"] == "plane, indirect" and r.get("grid") == "64×64"), None)
    if target and "solve_s" in target:
        verdict = "met" if target["solve_s"] <= 60 else f"missed by {target['solve_s'] - 60:.0f} s"
        out.append(
            f"- indirect on 64×64: solve {target['solve_s']:.1f} s, wall {target['wall_s']:.1f} s, "
            f"{target['iterations']} iterations, J^ε {target['J_eps']:.6f}, peak memory "
            f"{target['peak_memory_mb']:.0f} MB (target ≤ 60 s: **{verdict}**)."
        )
    finished = [
        r
        for r in plane
        if r["case"] == "plane, direct" and "solve_s" in r and r["peak_memory_mb"] <= PLANE_DIRECT_MEMORY_MB
    ]
    missed = [r for r in plane if r["case"] == "plane, direct" and r not in finished]
    if finished:
        best = max(finished, key=lambda r: r["cells"])
        out.append(
            f"- largest grid the direct method (the spec's reduced transcription, exact Hessian, warm-started "
            f"from the NCG presolve) solves "
            f"within 10 minutes and 8 GB: **{best['grid']}** ({best['solve_s']:.0f} s, "
            f"{best['peak_memory_mb']:.0f} MB)"
            + (
                f"; {missed[0]['grid']} did not ({missed[0].get('error', 'over the memory limit')})."
                if missed
                else "; no larger grid was tried."
            )
        )
    for method in ("indirect", "direct"):
        slope = exponent(rows, method, "plane")
        if slope is not None:
            out.append(f"- fitted exponent of solve time against cells, {method}: **{slope:.2f}**.")
    return out


def machine() -> dict:
    import casadi
    import scipy

    cpu = "unknown"
    if Path("/proc/cpuinfo").exists():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "casadi": casadi.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "platform": platform.platform(),
        "date": time.strftime("%Y-%m-%d"),
    }


def fmt(value, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "–"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def write_results(rows: list[dict], info: dict) -> None:
    reference = richardson_value(rows)
    lines = [
        "# popocp benchmarks",
        "",
        (
            f"Last run: {info['cpu']}, {info['cores']} cores; Python {info['python']}, casadi {info['casadi']} "
            f"(bundled Ipopt + MUMPS), numpy {info['numpy']}, scipy {info['scipy']}; {info['date']}. "
            "Each row was measured on the machine of its commit: "
            + "; ".join(
                f"{cpu}: {', '.join(sorted({str(r.get('commit', '–')) for r in rows if r.get('machine') == cpu}))}"
                for cpu in sorted({str(r.get("machine")) for r in rows})
            )
            + "."
        ),
        (
            "Written by `benchmarks/run.py`. Every job runs in a fresh process; *wall* is that process's whole life "
            "(start-up, imports, load, build, solve, and for the paper cases writing all files and figures). "
            "Times are medians over the repeats shown; `OMP_NUM_THREADS=1` unless the threads column says otherwise."
        ),
        "",
    ]
    if reference is not None:
        lines += [f"Richardson-extrapolated J (direct, three finest scaling grids): **{reference:.6f}**.", ""]
    lines += [
        (
            "| case | cells | threads | wall [s] | build [s] | solve [s] | iterations | J^ε | J vs Richardson | "
            "peak memory [MB] | status | repeats | commit |"
        ),
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|",
    ]
    for r in rows:
        paper = not r["case"].startswith("plane")  # the Richardson value is the paper problem's
        deviation = (100 * (r["J"] - reference) / reference) if reference and "J" in r and paper else None
        lines.append(
            f"| {r['case']} | {r.get('cells', '–')} | {r.get('threads', 1)} | {fmt(r.get('wall_s'))} | "
            f"{fmt(r.get('build_s'))} | {fmt(r.get('solve_s'))} | {fmt(r.get('iterations'))} | "
            f"{fmt(r.get('J_eps'), 6)} | {fmt(deviation, 3) + ' %' if deviation is not None else '–'} | "
            f"{fmt(r.get('peak_memory_mb'), 0)} | {r.get('status', r.get('error', ''))} | {r.get('repeats', 1)} | "
            f"{r.get('commit', '–')} |"
        )
    profiles = [r for r in rows if r["case"] == "profile, direct" and "ipopt_s" in r]
    if profiles:
        lines += [
            "",
            "Where the time of a direct solve goes (one run each; Ipopt's callbacks are popocp's numpy code):",
            "",
            (
                "| cells | NCG presolve [s] | Ipopt [s] | of which Hessian [s] | gradient [s] | objective [s] | "
                "Ipopt itself (KKT, line search) [s] | iterations | Hessian calls |"
            ),
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in profiles:
            lines.append(
                f"| {r['cells']} | {r['presolve_s']:.2f} | {r['ipopt_s']:.2f} | {r['nlp_hess_l_s']:.2f} | "
                f"{r['nlp_grad_f_s']:.2f} | {r['nlp_f_s']:.2f} | {r['ipopt_internal_s']:.2f} | "
                f"{r['iterations']} | {r['hessian_calls']} |"
            )
    for r in (r for r in rows if r["case"].startswith("Monte Carlo") and "J_mc" in r):
        lines += [
            "",
            (
                f"{r['case']}: simulation {r['solve_s']:.2f} s (median of {r['repeats']}); empirical J "
                f"{r['J_mc']:.6f}, 99% interval [{r['ci99'][0]:.6f}, {r['ci99'][1]:.6f}], PDE J_fine "
                f"{r['J_fine']:.6f} ({'inside' if r['J_fine_in_ci99'] else 'OUTSIDE'}); {r['lost_robots']} lost."
            ),
        ]
    for method in ("direct", "indirect"):
        slope = exponent(rows, method)
        if slope is not None:
            lines.append("")
            lines.append(
                f"Fitted exponent of solve time against cells, {method}: **{slope:.2f}** (time ∝ M^{slope:.2f})."
            )
    lines += plane_summary(rows)
    lines += diffusion_summary(rows)
    lines += fast_path_summary(rows)
    lines += thread_summary(rows)
    for cells in sorted({r["cells"] for r in rows if r["case"].startswith("peer")}):
        peers = {r["case"]: r for r in rows if r["case"].startswith("peer") and r["cells"] == cells}
        rockit = peers.get("peer, rockit MultipleShooting (RK4, exact Hessian)")
        if not rockit or "wall_s" not in rockit or "J_eps" not in rockit:
            continue
        lines.append("")
        lines.append(
            f"Peer comparison on {cells} cells (same model, intervals, ε, RK4 steps and initial guess u = 0.5):"
        )
        for name, r in peers.items():
            if r is rockit or "J_eps" not in r:
                continue
            lines.append(
                f"- {name.removeprefix('peer, ')}: wall {r['wall_s']:.1f} s against rockit's "
                f"{rockit['wall_s']:.1f} s, ratio popocp/rockit = **{r['wall_s'] / rockit['wall_s']:.3f}**; "
                f"J^ε {r['J_eps']:.6f} against rockit's {rockit['J_eps']:.6f}"
            )
    lines += targets(rows, reference)
    write_atomic(HERE / "RESULTS.md", "\n".join(lines) + "\n")
    write_json(HERE / "results.json", {"machine": info, "richardson_J": reference, "rows": rows})


def stored_rows(stored: dict) -> list[dict]:
    """The rows of a results.json, each with the machine it ran on (rows written before rows had one: the file's)."""
    return [{"machine": stored["machine"]["cpu"], **row} for row in stored["rows"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat, small grids (checks the script)")
    parser.add_argument("--report", action="store_true", help="only rewrite RESULTS.md from results.json")
    parser.add_argument(
        "--cases",
        default="profile,Monte Carlo,paper,scaling,options,peer,fatrop,diffusion,fast path,threads,closed loop,plane",
        help="comma-separated case groups (default: all)",
    )
    parser.add_argument("--baseline", default="main", help="git revision the 'fast path' group compares with")
    args = parser.parse_args()
    if args.report:
        stored = json.loads((HERE / "results.json").read_text())
        write_results(stored_rows(stored), stored["machine"])
        return
    cases = set(args.cases.split(","))
    repeats = 1 if args.quick else 3
    rows: list[dict] = []
    info = machine()
    previous = HERE / "results.json"
    if previous.exists():  # keep the rows of the case groups not rerun now
        rows = [r for r in stored_rows(json.loads(previous.read_text())) if r["case"].split(",")[0] not in cases]
    for name, make in (
        ("profile", lambda: profile_cases([100, 128, 200, 400])),  # grids of the 1D paper problem
        ("Monte Carlo", lambda: montecarlo_cases(10**4 if args.quick else 10**6, repeats)),
        ("paper", lambda: paper_cases(repeats)),
        ("scaling", lambda: scaling_cases([50, 100] if args.quick else [100, 128, 200, 400, 800, 1600], repeats)),
        ("options", lambda: option_cases(50 if args.quick else 100, 20 if args.quick else 30)),
        ("peer", lambda: peer_cases([20] if args.quick else [30, 50, 100], 20 if args.quick else 50)),
        ("fatrop", lambda: fatrop_cases([20] if args.quick else [30, 50], 20 if args.quick else 30)),
        ("diffusion", lambda: diffusion_cases(100 if args.quick else 400, repeats)),
        ("fast path", lambda: fast_path_cases(repeats, args.baseline)),
        ("threads", lambda: thread_cases(1 if args.quick else 5, 8 if args.quick else 16)),
        ("closed loop", lambda: closed_loop_cases(10**4 if args.quick else 10**5, 2 if args.quick else 4)),
        (
            "plane",
            lambda: plane_cases(
                [8, 16] if args.quick else [16, 24, 32, 48, 64], [8] if args.quick else [8, 16, 24, 32, 48, 64, 96]
            ),
        ),
    ):
        if name in cases:
            print(f"benchmarks: {name} …", flush=True)
            rows += [{**row, "machine": info["cpu"]} for row in make()]
            write_results(rows, info)  # keep what has been measured if a later case is interrupted
    print((HERE / "RESULTS.md").read_text())


if __name__ == "__main__":
    main()
