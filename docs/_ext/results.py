"""The ``results-table`` directive: tables of the committed benchmark files, made at build time.

Usage in a MyST page::

    ```{results-table} paper
    ```

The argument names a table of :data:`TABLES`. Each reads a file of ``benchmarks/`` (``results.json``,
``closed_loop.json``, ``beyond.json``, ``shaping.json``, ``sweep.json``), writes a Markdown table, and says which
commit and machine the file records. Nothing is copied by hand: rerun a study, rebuild, and the pages follow.
A page that uses a file depends on it, so an incremental build re-reads it when it changes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.application import Sphinx
from sphinx.util.docutils import SphinxDirective

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
DASH = "–"


def load(name: str) -> dict | None:
    path = BENCHMARKS / name
    return json.loads(path.read_text()) if path.exists() else None


# --- formatting -------------------------------------------------------------------------------------------------------


def num(value, digits: int = 6) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return DASH
    return f"{value:.{digits}f}"


def sec(value) -> str:
    if value is None:
        return DASH
    return f"{value:.2f}" if value < 10 else f"{value:.1f}"


def mb(value) -> str:
    return DASH if value is None else f"{value:.0f}"


def ci(mean, interval, digits: int = 4) -> str:
    if mean is None:
        return DASH
    return f"{mean:.{digits}f} ± {(interval[1] - interval[0]) / 2:.{digits}f}"


def cell(text) -> str:
    return str(text).replace("|", "\\|")


def table(header: list[str], rows: list[list], align: list[str] | None = None) -> list[str]:
    align = align or ["---"] * len(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return lines


def commits(rows) -> str:
    found = sorted({r.get("commit") for r in rows if r.get("commit")})
    return ", ".join(f"`{c}`" for c in found) if found else "not recorded"


def machine_text(machine: dict | None) -> str:
    if not machine:
        return "not recorded in the file"
    parts = [f"{machine.get('cpu', '?')}, {machine.get('cores', '?')} cores"]
    versions = [f"{k} {machine[k]}" for k in ("python", "casadi", "numpy", "scipy") if k in machine]
    if versions:
        parts.append(", ".join(versions))
    if "date" in machine:
        parts.append(machine["date"])
    return "; ".join(parts)


def source(name: str, rows=None, commit: str | None = None, machine: dict | None = None) -> list[str]:
    """The sentence under every table: which file, which commit, which machine."""
    where = f"`{commit}`" if commit else commits(rows or [])
    return [
        "",
        f"*From `benchmarks/{name}`, at commit {where}; machine: {machine_text(machine)}.*",
        "",
    ]


# --- results.json -----------------------------------------------------------------------------------------------------


def results_rows(prefix: str) -> tuple[dict, list[dict]]:
    data = load("results.json") or {"rows": []}
    return data, [r for r in data["rows"] if r["case"].startswith(prefix)]


def vs_richardson(data: dict, J) -> str:
    R = data.get("richardson_J")
    if J is None or not R:
        return DASH
    return f"{100 * (J - R) / R:+.3f} %"


def t_richardson(_: dict) -> list[str]:
    data, rows = results_rows("scaling, direct")
    return [
        (
            f"Richardson-extrapolated J (direct solves on the three finest scaling grids): "
            f"**{num(data.get('richardson_J'))}**."
        ),
        *source("results.json", rows, machine=data.get("machine")),
    ]


def t_paper(_: dict) -> list[str]:
    data, rows = results_rows("paper,")
    body = [
        [
            r["case"].removeprefix("paper, "),
            r.get("cells", DASH),
            r.get("starts", DASH),
            num(r.get("J_eps")),
            num(r.get("J_fine")),
            vs_richardson(data, r.get("J_fine")),
            r.get("iterations", DASH),
            sec(r.get("solve_s")),
            sec(r.get("wall_s")),
            mb(r.get("peak_memory_mb")),
            r.get("commit", DASH),
        ]
        for r in rows
    ]
    header = [
        "run",
        "cells",
        "starts",
        "J^ε",
        "J_fine",
        "J_fine vs Richardson",
        "iterations",
        "solve [s]",
        "wall [s]",
        "peak memory [MB]",
        "commit",
    ]
    align = ["---", "---:", "---:", "---:", "---:", "---:", "---:", "---:", "---:", "---:", "---"]
    return [*table(header, body, align), *source("results.json", rows, machine=data.get("machine"))]


def t_monte_carlo(_: dict) -> list[str]:
    data, rows = results_rows("Monte Carlo")
    body = [
        [
            f"{r['robots']:,}",
            r.get("cells", DASH),
            ci(r.get("J_mc"), r["ci95"], 6),
            f"[{r['ci99'][0]:.6f}, {r['ci99'][1]:.6f}]",
            num(r.get("J_fine")),
            "yes" if r.get("J_fine_in_ci99") else "no",
            r.get("lost_robots", DASH),
            sec(r.get("solve_s")),
            r.get("commit", DASH),
        ]
        for r in rows
    ]
    header = [
        "robots",
        "cells",
        "robots' J (95%)",
        "99% interval",
        "J_fine (PDE)",
        "J_fine in the 99% interval",
        "robots lost",
        "simulation [s]",
        "commit",
    ]
    return [*table(header, body), *source("results.json", rows, machine=data.get("machine"))]


def t_scaling(_: dict) -> list[str]:
    data, rows = results_rows("scaling,")
    by_cells: dict[int, dict[str, dict]] = {}
    for r in rows:
        by_cells.setdefault(r["cells"], {})[r["case"].removeprefix("scaling, ")] = r
    body = []
    for cells in sorted(by_cells):
        d, i = by_cells[cells].get("direct", {}), by_cells[cells].get("indirect", {})
        body.append(
            [
                cells,
                num(d.get("J_eps")),
                vs_richardson(data, d.get("J")),
                num(d.get("J_fine")),
                sec(d.get("solve_s")),
                d.get("iterations", DASH),
                num(i.get("J_eps")),
                vs_richardson(data, i.get("J")),
                sec(i.get("solve_s")),
                i.get("iterations", DASH),
            ]
        )
    header = [
        "cells",
        "direct J^ε",
        "direct J vs Richardson",
        "direct J_fine",
        "direct solve [s]",
        "Ipopt iterations",
        "indirect J^ε",
        "indirect J vs Richardson",
        "indirect solve [s]",
        "NCG iterations",
    ]
    align = ["---:"] * len(header)
    return [*table(header, body, align), *source("results.json", rows, machine=data.get("machine"))]


def t_convergence_orders(_: dict) -> list[str]:
    """The error of the direct J against the Richardson value, and its observed order between grids."""
    data, rows = results_rows("scaling, direct")
    R = data.get("richardson_J")
    rows = sorted(rows, key=lambda r: r["cells"])
    body = []
    previous = None
    for r in rows:
        error = abs(r["J"] - R)
        order = DASH
        if previous and error > 0 and previous[1] > 0:
            order = f"{math.log(previous[1] / error) / math.log(r['cells'] / previous[0]):.2f}"
        body.append([r["cells"], num(r["J"]), f"{error:.2e}", order])
        previous = (r["cells"], error)
    header = ["cells", "J (direct)", "abs(J − Richardson J)", "observed order"]
    return [
        *table(header, body, ["---:"] * 4),
        "",
        (
            "The observed order is log(e₁/e₂)/log(M₂/M₁) between consecutive grids. The finest grids' errors are "
            "those of the extrapolation itself (it is made from them), so their orders say nothing."
        ),
        *source("results.json", rows, machine=data.get("machine")),
    ]


COLUMNS: list[tuple[str, str, Callable]] = [
    ("cells", "cells", lambda v: v),
    ("threads", "threads", lambda v: v),
    ("wall_s", "wall [s]", sec),
    ("build_s", "build [s]", sec),
    ("solve_s", "solve [s]", sec),
    ("presolve_s", "NCG presolve [s]", sec),
    ("ipopt_s", "Ipopt [s]", sec),
    ("nlp_hess_l_s", "Hessian [s]", sec),
    ("nlp_grad_f_s", "gradient [s]", sec),
    ("ipopt_internal_s", "Ipopt's own [s]", sec),
    ("iterations", "iterations", lambda v: v),
    ("J_eps", "J^ε", num),
    ("J_fine", "J_fine", num),
    ("J_open", "open-loop J", lambda v: num(v, 4)),
    ("J_closed", "closed-loop J", lambda v: num(v, 4)),
    ("recovered", "loss recovered", lambda v: f"{100 * v:.1f}%"),
    ("replan_time_s", "re-plan median / p95 [s]", lambda v: f"{v['median']:.3f} / {v['p95']:.3f}"),
    ("steps", "RK4 steps / interval", lambda v: v),
    ("peak_memory_mb", "peak memory [MB]", mb),
    ("status", "status", lambda v: v),
    ("repeats", "repeats", lambda v: v),
    ("commit", "commit", lambda v: v),
]


def t_benchmarks(_: dict) -> list[str]:
    """Every row of results.json, one table per group (the case's text before its first comma)."""
    data = load("results.json") or {"rows": []}
    groups: dict[str, list[dict]] = {}
    for r in data["rows"]:
        groups.setdefault(r["case"].split(",")[0], []).append(r)
    lines = [f"Machine: {machine_text(data.get('machine'))}.", ""]
    for group, rows in groups.items():
        columns = [c for c in COLUMNS if any(c[0] in r for r in rows)]
        body = [
            [r["case"], *(fmt(r[key]) if r.get(key) is not None else DASH for key, _, fmt in columns)] for r in rows
        ]
        lines += [f"**{group}** (commits {commits(rows)})", ""]
        lines += table(["case", *(c[1] for c in columns)], body)
        lines.append("")
    return [*lines, *source("results.json", data["rows"], machine=data.get("machine"))]


# --- the other studies ------------------------------------------------------------------------------------------------


def commit_of(data: dict, rows: list[dict] | None = None) -> str | None:
    if data.get("commit"):
        return data["commit"]
    versions = sorted({r.get("popocp_version") for r in rows or [] if r.get("popocp_version")})
    return ", ".join(versions) or None


def t_closed_loop(options: dict) -> list[str]:
    data = load("closed_loop.json")
    if data is None:
        return ["*`benchmarks/closed_loop.json` is not committed yet.*"]
    rows = [r for r in data["rows"] if ", M = " not in r["disturbance"]]
    period = [r for r in data["rows"] if ", M = " in r["disturbance"]]
    recovered = lambda r: (
        DASH if r["closed_loop"]["recovered_share"] is None else f"{100 * r['closed_loop']['recovered_share']:.1f}%"
    )
    body = [
        [
            r["disturbance"],
            ci(r["open_loop"]["J_mean"], r["open_loop"]["J_ci95"]),
            ci(r["closed_loop"]["J_mean"], r["closed_loop"]["J_ci95"]),
            ci(r["closed_loop_estimated"]["J_mean"], r["closed_loop_estimated"]["J_ci95"])
            if r.get("closed_loop_estimated")
            else DASH,
            (
                f"{r['closed_loop']['change_from_open_loop']:+.4f} [{r['closed_loop']['change_ci95'][0]:+.4f}, "
                f"{r['closed_loop']['change_ci95'][1]:+.4f}]"
            ),
            num(r["perfect_knowledge_J"], 4),
            recovered(r),
            f"{r['replan_time_s']['median']:.3f} / {r['replan_time_s']['p95']:.3f}",
        ]
        for r in rows
    ]
    header = [
        "disturbance",
        "open-loop J",
        "closed-loop J",
        "closed loop, speeds estimated",
        "change (paired, 95%)",
        "perfect knowledge",
        "loss recovered",
        "re-plan median / p95 [s]",
    ]
    lines = table(header, body)
    if period:
        lines += ["", "Re-plan period under the speed error (same robots):", ""]
        lines += table(
            ["M", "re-plans", "closed-loop J", "loss recovered"],
            [
                [
                    r["replan_every"],
                    r["replans"],
                    ci(r["closed_loop"]["J_mean"], r["closed_loop"]["J_ci95"]),
                    recovered(r),
                ]
                for r in period
            ],
            ["---:", "---:", "---:", "---:"],
        )
    first = data["rows"][0]
    lines += [
        "",
        (
            f"{data['robots']:,} robots × {data['replicas']} replicas, seed {first.get('seed')}, "
            f"{first.get('problem')}; J: the robots' mean terminal weight ± the half-width of the 95% interval over "
            "the replicas (Student's t)."
        ),
    ]
    return [*lines, *source("closed_loop.json", commit=commit_of(data, data["rows"]), machine=data.get("machine"))]


def t_beyond_diffusion(_: dict) -> list[str]:
    data = load("beyond.json") or {}
    body = [
        [
            r["D"],
            num(r["J_fine"], 5),
            num(r.get("J_spectral"), 5),
            num(r.get("plan_D0_J_fine"), 5),
            r["steps"],
            sec(r["solve_s"]),
        ]
        for r in data.get("diffusion", [])
    ]
    header = [
        "D [length²/h]",
        "J_fine, re-optimised",
        "the same, Fourier-space solution",
        "J_fine of the D = 0 plan",
        "RK4 steps / interval",
        "solve [s]",
    ]
    return [*table(header, body, ["---:"] * 6), *source("beyond.json", commit=data.get("commit"))]


def t_beyond_zones(_: dict) -> list[str]:
    data = load("beyond.json") or {}
    body = []
    for r in data.get("zones", []):
        switches = "; ".join(
            f"{c} {', '.join(f'{t:.2f}' for t in ts)}" if ts else f"{c} never on"
            for c, ts in r["switching_times"].items()
            if ts or "@" in c
        )
        body.append(
            [
                f"{r['problem']} ({', '.join(r['controls'])})",
                num(r["J"], 5),
                num(r["J_fine"], 5),
                f"{r['J_mc']:.4f} [{r['ci99'][0]:.4f}, {r['ci99'][1]:.4f}]",
                switches,
            ]
        )
    header = ["problem", "J", "J_fine", "robots: J (99% interval)", "switching times [h]"]
    return [*table(header, body), *source("beyond.json", commit=data.get("commit"))]


def t_beyond_walls(_: dict) -> list[str]:
    data = load("beyond.json") or {}
    body = [
        [
            r["case"],
            f"{r['cells']} × {r['cells']}",
            num(r["J"], 5),
            num(r["J_fine"], 5),
            f"{r['mass_out']:.1e}",
            sec(r["solve_s"]),
        ]
        for r in data.get("walls", [])
    ]
    header = ["case", "grid", "J", "J_fine", "mass that left", "solve [s]"]
    return [*table(header, body), *source("beyond.json", commit=data.get("commit"))]


def t_shaping(_: dict) -> list[str]:
    data = load("shaping.json") or {}
    body = []
    for spec, s in data.get("specs", {}).items():
        two = s["best_two_phase"]
        for label, r in (
            ("optimum", s["optimum"]),
            (f"best two-phase (a = {two['rate']}, stop at {two['switch_h']:.2f} h)", two),
        ):
            body.append([spec, label, f"{r['relative_l2']:.3f}", f"{r['l1']:.3f}", f"{r['wasserstein1']:.3f}"])
        robots = s.get("robots")
        if robots:
            body.append(
                [
                    spec,
                    f"{robots['robots']:,} robots against the PDE (L1; sampling alone: {robots['expected_l1']:.4f})",
                    DASH,
                    f"{robots['l1']:.4f}",
                    DASH,
                ]
            )
    header = ["spec", "schedule", "relative L2 at T", "L1", "W1"]
    return [
        *table(header, body, ["---", "---", "---:", "---:", "---:"]),
        *source("shaping.json", commit=data.get("commit")),
    ]


def t_sweep(_: dict) -> list[str]:
    data = load("sweep.json")
    if data is None:
        return ["*`benchmarks/sweep.json` is not committed yet: `benchmarks/sweep_study.py` writes it.*"]
    lines = []
    speedups = data.get("speedup") or []
    if speedups:
        lines += table(
            [
                "8-case ε sweep of the paper's problem",
                "--workers 1 [s]",
                "--workers 2 [s]",
                "speed-up",
                "numbers identical",
                "two halves at once [s]",
                "their speed-up",
            ],
            [
                [
                    s["run"],
                    sec(s["median_workers1_s"]),
                    sec(s["median_workers2_s"]),
                    f"{s['speedup']:.2f}×",
                    "yes" if s["identical"] else "no",
                    sec(s["median_halves_at_once_s"]) if "split_speedup" in s else "–",
                    f"{s['split_speedup']:.2f}×" if "split_speedup" in s else "–",
                ]
                for s in speedups
            ],
        )
        lines.append("")
    if data.get("overhead"):
        import statistics

        lines += table(
            [
                "64-case ε sweep of a tiny spec",
                "wall [s]",
                "sum of solve times [s]",
                "overhead",
                "once [s]",
                "per case",
            ],
            [
                [
                    r["run"],
                    sec(statistics.median(r["walls_s"])),
                    sec(statistics.median(r["solve_sums_s"])),
                    f"{100 * r['median_overhead']:.1f}%",
                    sec(r["median_fixed_s"]),
                    f"{100 * r['median_per_case_overhead']:.1f}%",
                ]
                for r in data["overhead"]
            ],
        )
    return [*lines, *source("sweep.json", commit=data.get("commit"), machine=data.get("machine"))]


TABLES: dict[str, tuple[str, Callable[[dict], list[str]]]] = {
    "richardson": ("results.json", t_richardson),
    "paper": ("results.json", t_paper),
    "monte-carlo": ("results.json", t_monte_carlo),
    "scaling": ("results.json", t_scaling),
    "convergence-orders": ("results.json", t_convergence_orders),
    "benchmarks": ("results.json", t_benchmarks),
    "closed-loop": ("closed_loop.json", t_closed_loop),
    "beyond-diffusion": ("beyond.json", t_beyond_diffusion),
    "beyond-zones": ("beyond.json", t_beyond_zones),
    "beyond-walls": ("beyond.json", t_beyond_walls),
    "shaping": ("shaping.json", t_shaping),
    "sweep": ("sweep.json", t_sweep),
}


class ResultsTable(SphinxDirective):
    required_arguments = 1
    has_content = False

    def run(self) -> list[nodes.Node]:
        name = self.arguments[0]
        if name not in TABLES:
            raise self.error(f"results-table: unknown table {name!r} (known: {', '.join(TABLES)})")
        filename, make = TABLES[name]
        self.env.note_dependency(str(BENCHMARKS / filename))
        text = make({})
        container = nodes.container(classes=["popocp-results"])
        self.state.nested_parse(StringList(text, source=f"benchmarks/{filename}"), self.content_offset, container)
        return [container]


def setup(app: Sphinx) -> dict:
    app.add_directive("results-table", ResultsTable)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
