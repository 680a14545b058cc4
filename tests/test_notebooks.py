"""The notebooks run top to bottom, are stored clean, use only the public API; ``Result.animate`` works."""

from __future__ import annotations

import gc
import io
import re

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

import popocp

from .conftest import ROOT, two_state_problem

NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
EXPECTED = [
    "01_reproduce_paper.ipynb",
    "02_direct_vs_indirect.ipynb",
    "03_minimum_principle.ipynb",
    "04_monte_carlo.ipynb",
    "05_grid_convergence.ipynb",
    "06_write_your_own_problem.ipynb",
    "07_a_population_in_the_plane.ipynb",
]

#: Private names of popocp: ``from popocp.x import _y`` (also inside a parenthesised or comma list),
#: ``import popocp._x`` and attribute access such as ``popocp.x._y``.
PRIVATE_IMPORT = re.compile(r"^\s*from\s+popocp(?:\.\w+)*\s+import\s+(?:\((?P<paren>[^)]*)\)|(?P<line>[^#\n]*))",
                            re.MULTILINE)
PRIVATE_ATTRIBUTE = re.compile(r"\bpopocp(?:\.\w+)*\._")


def imported_names(match: re.Match) -> list[str]:
    text = match.group("paren") if match.group("paren") is not None else match.group("line")
    text = re.sub(r"#[^\n]*", "", text)
    return [n.split(" as ")[0].strip() for n in text.replace("\n", ",").split(",") if n.strip()]


def code_cells(path):
    return [cell for cell in nbformat.read(path, as_version=4).cells if cell.cell_type == "code"]


def test_the_notebooks_exist():
    assert set(EXPECTED) <= {p.name for p in NOTEBOOKS}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    assert notebook.cells[0].cell_type == "markdown" and notebook.cells[0].source.startswith("# ")
    for cell in code_cells(path):
        assert cell.outputs == [], f"{path.name}: a code cell has outputs (clear them before committing)"
        assert cell.execution_count is None, f"{path.name}: a code cell has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_uses_only_the_public_api(path):
    for cell in code_cells(path):
        source = cell.source
        assert not PRIVATE_ATTRIBUTE.search(source), f"{path.name}: private attribute in\n{source}"
        for match in PRIVATE_IMPORT.finditer(source):
            names = imported_names(match)
            assert not any(n.startswith("_") for n in names), f"{path.name}: private import in\n{source}"


def test_the_public_api_pattern_catches_private_names():
    assert PRIVATE_ATTRIBUTE.search("popocp.solve._solver(problem)")
    assert PRIVATE_ATTRIBUTE.search("import popocp._private")
    assert "_advance" in imported_names(PRIVATE_IMPORT.search("from popocp.analysis.agents import simulate, _advance"))
    assert "_advance" in imported_names(PRIVATE_IMPORT.search("from popocp.analysis.agents import (\n    simulate,\n    _advance,\n)"))
    assert imported_names(PRIVATE_IMPORT.search("from popocp.optimize.solve import evaluate as ev  # x")) == ["evaluate"]
    assert not PRIVATE_ATTRIBUTE.search("popocp.solve(problem)")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = nbformat.read(path, as_version=4)
    client = NotebookClient(notebook, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": "notebooks"}})
    client.execute()  # raises CellExecutionError with the failing cell and traceback
    errors = [out for cell in notebook.cells if cell.cell_type == "code" for out in cell.outputs
              if out.output_type == "error"]
    assert not errors


UNRENDERED = pytest.mark.filterwarnings("ignore:Animation was deleted without rendering:UserWarning")


@UNRENDERED
def test_animate_has_one_frame_per_boundary_time():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    from popocp.plotting.animation import movie

    result = popocp.solve(two_state_problem(cells=20, intervals=6))
    anim = result.animate()
    try:
        assert isinstance(anim, FuncAnimation)
        frames = list(anim.new_frame_seq())
        assert len(frames) == len(result.t) == 7
        # the figure and frame function that animate wraps: draw the first and the last frame, as saving would
        figure, update = movie(result)
        update(frames[0])
        artists = update(frames[-1])
        lines = [a for a in artists if hasattr(a, "get_ydata")]
        shown = [i for i in range(result.rho.shape[0]) if np.max(np.abs(result.rho[i])) > 1e-9]
        assert len(lines) == len(shown)
        for line, i in zip(lines, shown):
            np.testing.assert_array_equal(line.get_ydata(), result.rho[i, -1])
        assert f"t = {result.t[-1]:.2f} h" in figure.axes[0].get_title()
        buffer = io.BytesIO()
        figure.savefig(buffer, format="png")
        assert buffer.getvalue().startswith(b"\x89PNG")
    finally:
        plt.close("all")
        del anim
        gc.collect()  # the "deleted without rendering" warning is raised here, inside the filter


@UNRENDERED
def test_animate_selects_states_by_name_and_rejects_unknown_ones():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = popocp.solve(two_state_problem(cells=20, intervals=6))
    try:
        anim = result.animate(states=["b"], interval_ms=10)
        figure = plt.gcf()  # the animation's figure: the last one created
        assert len(figure.axes) == 1 and "b" in figure.axes[0].get_ylabel()
        with pytest.raises(ValueError, match="unknown state"):
            result.animate(states=["nope"])
        del anim
    finally:
        plt.close("all")
        gc.collect()
