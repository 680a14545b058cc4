"""The public API: ``_PUBLIC`` and the ``TYPE_CHECKING`` imports of popocp/__init__.py list the same names,
and every public function and class has a numpydoc docstring."""

from __future__ import annotations

import ast
import inspect
import re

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
    import numpy as np

    problem = popocp.load(PAPER, {"discretization.cells": np.int64(50), "intervals": np.int32(20)})
    assert (problem.discretization.cells, problem.intervals) == (50, 20)
