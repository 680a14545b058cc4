"""Shared fixtures: the paper's spec and small synthetic problems built from dicts."""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import popocp

if "PYTEST_XDIST_WORKER" in os.environ:  # one worker process per core: a Hessian on more threads only competes
    os.environ.setdefault("POPOCP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
PAPER_SPEC = ROOT / "problems" / "milutinovic_lima_2006.yaml"
#: The density-control specs under problems/ (the platoon_*.yaml files are platoon scenarios).
DENSITY_SPECS = sorted(p for p in (ROOT / "problems").glob("*.yaml") if not p.stem.startswith("platoon_"))


@pytest.fixture(scope="session")
def paper_data() -> dict:
    return yaml.safe_load(PAPER_SPEC.read_text())


@pytest.fixture
def paper_dict(paper_data) -> dict:
    return copy.deepcopy(paper_data)


def two_state_problem(**changes) -> popocp.Problem:
    """A tiny problem: states a (velocity va) and b (velocity vb), a→b at rate u, b→a at rate v."""
    data = {
        "name": "two_state",
        "domain": {"x": [0.0, 4.0]},
        "horizon": 1.0,
        "intervals": 10,
        "epsilon": 1e-4,
        "states": [
            {
                "name": "a",
                "velocity": changes.pop("va", 0.5),
                "initial": changes.pop("initial", "exp(-(x-1.5)**2/(2*0.04))/sqrt(2*pi*0.04)"),
            },
            {"name": "b", "velocity": changes.pop("vb", 0.0), "weight": changes.pop("weight", "exp(-(x-2)**2/0.1)")},
        ],
        "controls": [{"name": "u", "min": 0, "max": 2, "guess": 0.5}, {"name": "v", "min": 0, "max": 1, "guess": 0.5}],
        "transitions": [{"from": "a", "to": "b", "rate": "u"}, {"from": "b", "to": "a", "rate": "v"}],
        "discretization": {"cells": changes.pop("cells", 40), "scheme": changes.pop("scheme", "upwind3")},
    }
    data.update(changes)
    return popocp.build_problem(data, "two_state.yaml")


def extruded_problem(line: popocp.Problem) -> popocp.Problem:
    """A 1D problem of :func:`two_state_problem` extruded into the plane: y ∈ [0, 2], no y-motion, 7 rows.

    The initial density is halved, so that the mass stays 1; the weight does not depend on y.
    """
    first, second = line.data["states"]
    return popocp.build_problem(
        {
            **line.data,
            "domain": {"x": line.data["domain"]["x"], "y": [0.0, 2.0]},
            "states": [
                {**first, "velocity": [first["velocity"], 0], "initial": f"({first['initial']}) / 2"},
                {**second, "velocity": [second["velocity"], 0]},
            ],
            "discretization": {**line.data["discretization"], "cells": [line.data["discretization"]["cells"], 7]},
        },
        "plane.yaml",
    )


#: A Gaussian blob of mass 1 in [0, 4] × [0, 3] (the default initial density of :func:`plane_problem`).
BLOB = "exp(-((x - 1.5)**2 + (y - 1.2)**2) / (2 * 0.09)) / (2 * pi * 0.09)"


def plane_problem(**changes) -> popocp.Problem:
    """Two states in [0, 4] × [0, 3]: a moves with (vx, vy), b stops; a→b at rate u, b→a at rate v."""
    data = {
        "name": "plane",
        "domain": {"x": [0.0, 4.0], "y": [0.0, 3.0]},
        "horizon": 1.0,
        "intervals": changes.pop("intervals", 6),
        "epsilon": 1e-4,
        "states": [
            {"name": "a", "velocity": changes.pop("velocity", [0.8, 0.4]), "initial": changes.pop("initial", BLOB)},
            {"name": "b", "velocity": [0, 0], "weight": changes.pop("weight", "exp(-((x-2)**2 + (y-1.5)**2)/0.3)")},
        ],
        "controls": [{"name": "u", "min": 0, "max": 2, "guess": 0.5}, {"name": "v", "min": 0, "max": 1, "guess": 0.5}],
        "transitions": [{"from": "a", "to": "b", "rate": "u"}, {"from": "b", "to": "a", "rate": "v"}],
        "discretization": {"cells": changes.pop("cells", [16, 12]), "scheme": changes.pop("scheme", "upwind3")},
    }
    data.update(changes)
    return popocp.build_problem(data, "plane.yaml")


def start_interruptible(
    arguments: list[str], cwd: Path | None = None, *, session: bool = False
) -> subprocess.Popen[str]:
    """``popocp ARGUMENTS`` in a child process that a test will interrupt, its output on text pipes.

    With ``session`` the child leads a session and process group of its own, as a terminal's foreground
    job: ``os.killpg(child.pid, SIGINT)`` is then a Ctrl-C at that terminal, which reaches its every process.

    The child handles Ctrl-C as in a terminal, whatever this process inherited: a shell starts
    background jobs (``cmd &``) with SIGINT ignored, and children inherit an ignored signal, so a
    suite run in the background would see its child ignore the test's Ctrl-C. A caught signal is
    reset to its default in a child, so SIGINT is caught here while the child starts.
    """
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "popocp.cli", *arguments],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=session,
        )
    finally:
        signal.signal(signal.SIGINT, previous)


def snapshot(directory: Path) -> dict[str, bytes]:
    """The bytes of every file under ``directory`` by its path there: equal snapshots, a directory left as it was."""
    return {str(path.relative_to(directory)): path.read_bytes() for path in directory.rglob("*") if path.is_file()}
