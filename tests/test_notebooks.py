"""The notebooks exist, are stored clean and use only ``popocp.__all__``; ``Result.animate`` works.

That they run top to bottom is checked by ``tests/test_docs.py``: the site's build executes every notebook.
"""

from __future__ import annotations

import ast
import gc
import io

import nbformat
import numpy as np
import pytest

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
    "08_closed_loop.ipynb",
    "09_beyond_the_paper.ipynb",
    "10_shaping_the_density.ipynb",
    "11_sweeps.ipynb",
]


def public_api_violations(source: str) -> list[str]:
    """What in ``source`` goes past the public API: ``import popocp.x``, ``from popocp.x import y``,
    ``from popocp import z`` or ``popocp.z`` with ``z`` not in ``popocp.__all__`` (also under an alias)."""
    public = set(popocp.__all__)
    aliases = set()
    problems = []
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "popocp":
                    aliases.add(alias.asname or "popocp")
                elif alias.name.startswith("popocp."):
                    problems.append(f"import {alias.name}")
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "popocp":
            if node.module != "popocp" or node.level:
                problems.append(f"from {node.module} import ...")
            else:
                problems += [f"from popocp import {a.name}" for a in node.names if a.name not in public]
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and node.attr not in public
        ):
            problems.append(f"{node.value.id}.{node.attr}")
    return problems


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
        assert not public_api_violations(cell.source), f"{path.name}: beyond popocp.__all__ in\n{cell.source}"


def test_the_public_api_check_catches_internal_names():
    assert public_api_violations("import popocp.io") == ["import popocp.io"]
    assert public_api_violations("import popocp\nimport popocp.plotting.figures as f") == [
        "import popocp.plotting.figures"
    ]
    assert public_api_violations("from popocp.optimize.solve import evaluate") == [
        "from popocp.optimize.solve import ..."
    ]
    assert public_api_violations("from popocp import solve, _PUBLIC") == ["from popocp import _PUBLIC"]
    assert public_api_violations("import popocp\npopocp.io.read_controls_csv(p)") == ["popocp.io"]
    assert public_api_violations("import popocp as pp\npp.solve(pp.load(s)).plot_controls()\npp.optimize") == [
        "pp.optimize"
    ]
    assert (
        public_api_violations("import popocp\nr = popocp.solve(popocp.load(s))\nr.problem.discretization.cells") == []
    )
    assert public_api_violations("import popocp\npopocp.__version__") == []


# That the notebooks run top to bottom is tested by the documentation build (tests/test_docs.py), which executes
# every notebook once and renders its outputs; they are not executed a second time here.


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
        one = result.animate(states="b")  # one name alone is that state (it was read as its letters)
        assert len(plt.gcf().axes) == 1 and "b" in plt.gcf().axes[0].get_ylabel()
        del one
        with pytest.raises(TypeError, match=r"a state is a name or a whole-number index, not 1\.5"):
            result.animate(states=[1.5])
        for bad in (float("nan"), -10, 0, float("inf"), True, "80"):
            with pytest.raises(ValueError, match="interval_ms must be a positive number of milliseconds"):
                result.animate(interval_ms=bad)
    finally:
        plt.close("all")
        gc.collect()


def test_an_animation_of_more_frames_than_the_limit_is_refused_before_drawing(monkeypatch, tmp_path, capsys):
    """``movie`` (behind ``Result.animate`` and the GIF) refuses more than MAX_ANIMATION_FRAMES frames, and
    ``popocp solve --animation`` refuses such a spec before it solves."""
    import matplotlib.pyplot as plt

    from popocp.cli import main
    from popocp.plotting import animation

    result = popocp.solve(two_state_problem(cells=20, intervals=6))
    monkeypatch.setattr(animation, "MAX_ANIMATION_FRAMES", 6)
    figures = plt.get_fignums()
    with pytest.raises(ValueError, match="7 frames, above the limit of 6"):
        animation.movie(result)
    assert plt.get_fignums() == figures  # nothing drawn
    spec = ROOT / "problems" / "milutinovic_lima_2006.yaml"
    assert main(["solve", str(spec), "--set", "intervals=501", "--animation", "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    message = "one frame per interval boundary: 502 frames, above the limit of 501 (at most 500 intervals)"
    assert err == [f"popocp: error: --animation: {message}"]
    assert not (tmp_path / "x").exists()
