"""The public API: ``_PUBLIC`` and the ``TYPE_CHECKING`` imports of popocp/__init__.py list the same names,
and every public function and class has a numpydoc docstring."""

from __future__ import annotations

import ast
import inspect
import re
import warnings

import numpy as np
import pytest

import popocp

from .conftest import PAPER_SPEC as PAPER, ROOT


def type_checking_imports() -> dict[str, str]:
    """Name → module of every ``from m import n as n`` inside ``if TYPE_CHECKING:`` in popocp/__init__.py."""
    tree = ast.parse((ROOT / "popocp" / "__init__.py").read_text())
    blocks = [
        node
        for node in tree.body
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"
    ]
    assert len(blocks) == 1
    names: dict[str, str] = {}
    for statement in blocks[0].body:
        assert isinstance(statement, ast.ImportFrom), ast.unparse(statement)
        for alias in statement.names:
            assert alias.asname == alias.name and alias.name not in names, alias.name  # `import X as X`: a re-export
            names[alias.name] = statement.module
    return names


def test_type_checking_imports_name_exactly_the_public_map():
    from popocp import _PUBLIC

    assert type_checking_imports() == _PUBLIC
    assert popocp.__all__ == ["__version__", *_PUBLIC]


PUBLIC = [name for name in popocp.__all__ if name != "__version__"]


def sections(doc: str) -> dict[str, str]:
    """numpydoc section title → its body."""
    parts = re.split(r"^(\w[\w ]*)\n-+\n", doc, flags=re.MULTILINE)
    return dict(zip(parts[1::2], parts[2::2]))


@pytest.mark.parametrize("name", PUBLIC)
def test_public_names_have_numpydoc_docstrings(name):
    obj = getattr(popocp, name)
    doc = inspect.getdoc(obj)
    assert doc, f"popocp.{name} has no docstring"
    summary, _, rest = doc.partition("\n")
    assert summary.strip() and summary.rstrip().endswith("."), (
        f"popocp.{name}: the first line is not a one-line summary"
    )
    assert not rest or rest.startswith("\n"), f"popocp.{name}: no blank line after the summary"
    if inspect.isclass(obj):
        return
    found = sections(doc)
    assert "Returns" in found, f"popocp.{name}: no Returns section"
    parameters = [p for p in inspect.signature(obj).parameters if p not in ("self", "cls")]
    if parameters:
        assert "Parameters" in found, f"popocp.{name}: no Parameters section"
        documented = re.findall(r"^(\w+(?:, \w+)*)(?: :.*)?$", found["Parameters"], flags=re.MULTILINE)
        documented = {n for line in documented for n in line.split(", ")}
        assert set(parameters) <= documented, f"popocp.{name}: undocumented parameters {set(parameters) - documented}"


def test_the_section_parser():
    doc = "Summary.\n\nParameters\n----------\nx, y\n    Numbers.\nz : int\n    A third.\n\nReturns\n-------\nfloat\n"
    found = sections(doc)
    assert set(found) == {"Parameters", "Returns"}
    assert re.findall(r"^(\w+(?:, \w+)*)(?: :.*)?$", found["Parameters"], flags=re.MULTILINE) == ["x, y", "z"]


@pytest.mark.parametrize("cells", [0, -1, True, 2.5, "16", [16, 16]])
def test_a_grid_of_other_cells_must_be_whole_positive_counts_per_axis(cells):
    """evaluate(cells=0) divided by zero; check with cells=-1 raised an IndexError."""
    problem = popocp.load(PAPER, ["discretization.cells=16", "intervals=10", "multistart.shifts=[]"])
    with pytest.raises(ValueError, match="cells must be 1 whole number"):
        popocp.evaluate(problem, problem.default_guess(), cells=cells)


@pytest.mark.parametrize("workers", ["2", 1.5, True])
def test_workers_of_the_wrong_type_are_one_line(workers):
    from popocp.studies.executor import check_workers

    with pytest.raises(popocp.SpecError, match="--workers must be a whole number"):
        check_workers(workers, None)
    with pytest.raises(popocp.SpecError, match="--scheduler must be an address"):
        check_workers(None, 5)


@pytest.mark.parametrize(
    "settings, message",
    [
        ({5: 1}, "a setting's key must be a string"),
        ({"epsilon": 1e-3j}, "epsilon: the value must be a number, string, boolean, list or mapping"),
        ([5], "a setting must be a KEY=VALUE string"),
        ("epsilon=1", "give a list of KEY=VALUE strings or a mapping, not one string"),
    ],
)
def test_settings_of_the_wrong_kind_are_one_line(settings, message):
    with pytest.raises(popocp.SpecError, match=message):
        popocp.load(PAPER, settings)


def test_numpy_numbers_in_settings_count_as_numbers():
    problem = popocp.load(PAPER, {"discretization.cells": np.int64(50), "intervals": np.int32(20)})
    assert (problem.discretization.cells, problem.intervals) == (50, 20)


# --------------------------------------------------------------------------- a Problem or a Result, of the right kind


@pytest.fixture(scope="module")
def small_problem() -> popocp.Problem:
    return popocp.load(PAPER, ["discretization.cells=16", "intervals=10", "multistart.shifts=[]"])


@pytest.fixture(scope="module")
def small_result(small_problem) -> popocp.Result:
    return popocp.solve(small_problem, "indirect", multistart=False)


SCHEDULE = ROOT / "problems" / "paper_fig3_schedule.csv"


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: popocp.solve(str(PAPER)), "solve() takes a Problem (popocp.load(path)), not str"),
        (lambda: popocp.evaluate(PAPER, None), "evaluate() takes a Problem (popocp.load(path)), not PosixPath"),
        (lambda: popocp.compare(str(PAPER)), "compare() takes a Problem (popocp.load(path)), not str"),
        (lambda: popocp.closed_loop(str(PAPER)), "closed_loop() takes a Problem (popocp.load(path)), not str"),
        (
            lambda: popocp.read_controls(SCHEDULE, "x"),
            "read_controls(path, problem) takes a Problem (popocp.load(path)), not str",
        ),
        (
            lambda: popocp.check(str(PAPER)),
            "check() takes a Result (popocp.solve) or a Problem (popocp.load(path)) with its controls, not str",
        ),
        (
            lambda: popocp.simulate({"robots": 5}),
            "simulate() takes a Result (popocp.solve) or a Problem (popocp.load(path)) with its controls, not dict",
        ),
    ],
)
def test_an_entry_point_given_no_problem_says_what_it_takes(call, message):
    """solve('spec.yaml') raised AttributeError: 'str' object has no attribute 'stationary' (and the others alike)."""
    with pytest.raises(TypeError) as caught:
        call()
    assert str(caught.value) == message


def test_compare_given_a_result_points_to_its_problem(small_result):
    """compare(result) raised AttributeError: 'Result' object has no attribute 'discretize'."""
    with pytest.raises(TypeError, match=r"^compare\(\) takes a Problem \(popocp.load\(path\)\), not Result; give its "):
        popocp.compare(small_result)


def test_read_controls_takes_the_problem_second():
    paper = popocp.load(PAPER)
    controls = popocp.read_controls(SCHEDULE, paper)
    assert controls.shape == (paper.intervals, len(paper.controls))
    with pytest.raises(TypeError, match="not PosixPath"):
        popocp.read_controls(paper, SCHEDULE)  # the arguments swapped


# --------------------------------------------------------------------------- controls: real numbers only


def entry_points(problem: popocp.Problem):
    """Every public way to give controls for ``problem``, each a function of the controls."""
    return {
        "evaluate": lambda controls: popocp.evaluate(problem, controls),
        "check": lambda controls: popocp.check(problem, controls),
        "simulate": lambda controls: popocp.simulate(problem, controls, robots=10),
        "solve guess": lambda controls: popocp.solve(problem, "indirect", guess=controls),
    }


@pytest.mark.parametrize(
    "value, kind", [(0.5 + 3j, "complex128"), (0.5 + 0j, "complex128"), ("0.5", "text"), (True, "booleans")]
)
@pytest.mark.parametrize("entry", ["evaluate", "check", "simulate", "solve guess"])
def test_controls_that_are_not_real_numbers_are_refused(small_problem, entry, value, kind):
    """evaluate() dropped the imaginary part of complex controls (with a ComplexWarning only) and read "0.5" as 0.5."""
    controls = np.full((small_problem.intervals, len(small_problem.controls)), value)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused before any cast
        with pytest.raises(popocp.SpecError) as caught:
            entry_points(small_problem)[entry](controls)
    where = "guess" if entry == "solve guess" else "controls"
    assert str(caught.value) == f"{where}: must be real numbers (integers or floats), got {kind}"


def test_controls_as_python_objects_are_refused(small_problem):
    controls = np.full((small_problem.intervals, len(small_problem.controls)), None)
    with pytest.raises(popocp.SpecError, match=r"must be real numbers \(integers or floats\), got objects$"):
        popocp.evaluate(small_problem, controls)


def test_integer_controls_and_nested_lists_are_the_same_floats(small_problem):
    ones = np.ones((small_problem.intervals, len(small_problem.controls)))
    reference = popocp.evaluate(small_problem, ones).J
    for same in (ones.astype(np.int64), ones.astype(np.uint8), ones.tolist(), ones.astype(int).tolist()):
        assert popocp.evaluate(small_problem, same).J == reference
