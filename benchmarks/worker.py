"""One benchmark job in a fresh process: prints one JSON line (timings, iterations, J, peak memory)."""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    job = json.loads(sys.argv[1])
    if job["kind"] == "cli":
        print(json.dumps(command(job)))
        return
    clock = time.perf_counter()
    import popocp

    out: dict = {"import_s": time.perf_counter() - clock}
    clock = time.perf_counter()
    problem = popocp.load(job["spec"], job.get("settings", []))
    out["load_s"] = time.perf_counter() - clock
    out["cells"] = problem.discretization.cells
    if job["kind"] == "profile":
        out.update(profile(problem))
    elif job["kind"] == "montecarlo":
        result = popocp.solve(problem, job.get("method", "direct"))
        clock = time.perf_counter()
        run = popocp.simulate(result, robots=job["robots"], seed=job.get("seed", 0))
        out["solve_s"] = time.perf_counter() - clock  # the simulation itself
        summary = run.summary()
        out.update(
            {key: summary[key] for key in ("robots", "J_mc", "ci95", "ci99", "J_fine", "J_fine_in_ci99", "lost_robots")}
        )
        out["J_eps"] = result.J_eps
    elif job["kind"] == "closed_loop":
        clock = time.perf_counter()
        plan = popocp.solve(problem)  # shared by every row of a study (benchmarks/closed_loop_study.py)
        out["build_s"] = time.perf_counter() - clock
        clock = time.perf_counter()
        study = popocp.closed_loop(
            problem,
            robots=job["robots"],
            replicas=job["replicas"],
            seed=1,
            replan_every=job["replan_every"],
            disturbances=job["disturbances"],
            plan=plan,
        )
        out["solve_s"] = time.perf_counter() - clock  # one row: the true model's optimum, robots and re-plans
        summary = study.summary()
        out.update(
            {
                "replan_time_s": summary["replan_time_s"],
                "replans": summary["replans"],
                "J_open": summary["open_loop"]["J_mean"],
                "J_closed": summary["closed_loop"]["J_mean"],
                "recovered": summary["closed_loop"]["recovered_share"],
            }
        )
    elif job["kind"] == "rockit":
        from rockit_peer import solve_with_rockit

        out.update(solve_with_rockit(problem, job.get("ipopt")))
    else:
        clock = time.perf_counter()
        popocp.evaluate(problem, problem.default_guess())  # discretises and runs one forward sweep
        out["build_s"] = time.perf_counter() - clock
        clock = time.perf_counter()
        result = popocp.solve(problem, job["method"])
        out["solve_s"] = time.perf_counter() - clock
        if job.get("write", False):
            clock = time.perf_counter()
            with tempfile.TemporaryDirectory() as directory:
                result.save(Path(directory) / "run")
            out["write_s"] = time.perf_counter() - clock
        out.update(
            {
                "iterations": result.iterations,
                "J": result.J,
                "J_eps": result.J_eps,
                "J_fine": result.J_fine,
                "status": result.status,
                "steps": result.steps_per_interval,
                "winner": result.starts[result.winner].label,
                "starts": len(result.starts),
            }
        )
    out["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def command(job: dict) -> dict:
    """``popocp solve`` as a user runs it (this process is the command's), its output to /dev/null; J from its files."""
    import contextlib
    import os

    from popocp.cli import main as popocp

    with tempfile.TemporaryDirectory() as directory:
        arguments = ["solve", job["spec"], *(f"--set={s}" for s in job.get("settings", [])), "-o", f"{directory}/run"]
        with open(os.devnull, "w") as sink, contextlib.redirect_stdout(sink):
            code = popocp(arguments)
        summary = json.loads(Path(directory, "run", "summary.json").read_text())
    out = {key: summary[key] for key in ("iterations", "J", "J_eps", "J_fine", "status")}
    return {**out, "exit": code, "cells": summary["grid"]["cells"], "starts": len(summary["starts"])}


def profile(problem) -> dict:
    """Where the time of one direct solve goes: NCG presolve, Ipopt's callbacks, and Ipopt itself (KKT)."""
    import popocp

    result = popocp.solve(problem, multistart=False)
    solution = result.starts[0].solution
    stats = solution.stats
    callbacks = {name: stats.get(f"t_wall_{name}", 0.0) for name in ("nlp_f", "nlp_grad_f", "nlp_hess_l")}
    return {
        "presolve_s": solution.presolve.wall_time_s,
        "ipopt_s": solution.wall_time_s,
        **{f"{k}_s": v for k, v in callbacks.items()},
        "ipopt_internal_s": solution.wall_time_s - sum(callbacks.values()),
        "iterations": solution.iterations,
        "hessian_calls": stats.get("n_call_nlp_hess_l"),
        "gradient_calls": stats.get("n_call_nlp_grad_f"),
    }


if __name__ == "__main__":
    main()
