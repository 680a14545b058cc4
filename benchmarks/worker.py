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
    clock = time.perf_counter()
    import popocp
    from popocp.solve import reduced_problem

    out: dict = {"import_s": time.perf_counter() - clock}
    clock = time.perf_counter()
    problem = popocp.load(job["spec"], job.get("settings", []))
    out["load_s"] = time.perf_counter() - clock
    if job["kind"] == "rockit":
        from rockit_peer import solve_with_rockit

        out.update(solve_with_rockit(problem, job.get("ipopt")))
    else:
        clock = time.perf_counter()
        reduced = reduced_problem(problem)
        reduced.objective(problem.default_guess())  # builds the operators once
        out["build_s"] = time.perf_counter() - clock
        clock = time.perf_counter()
        result = popocp.solve(problem, job["method"])
        out["solve_s"] = time.perf_counter() - clock
        if job.get("write", False):
            clock = time.perf_counter()
            with tempfile.TemporaryDirectory() as directory:
                result.save(Path(directory) / "run")
            out["write_s"] = time.perf_counter() - clock
        out.update({"iterations": result.iterations, "J": result.J, "J_eps": result.J_eps, "J_fine": result.J_fine,
                    "status": result.status, "steps": result.steps_per_interval, "winner": result.winner,
                    "starts": len(result.starts)})
    out["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


if __name__ == "__main__":
    main()
