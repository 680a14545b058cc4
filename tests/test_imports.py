"""What modules load: figures only in popocp.plotting."""

from __future__ import annotations

import ast
from pathlib import Path

from .conftest import ROOT

PACKAGE = ROOT / "popocp"

#: Where figures are drawn (paths relative to the package): the plotting subpackage and the platoon's own figures.
DRAWING = ("plotting/", "platoon/plots.py")


def outside_drawing() -> list[Path]:
    """The package's modules outside :data:`DRAWING`."""
    return [p for p in sorted(PACKAGE.rglob("*.py")) if not p.relative_to(PACKAGE).as_posix().startswith(DRAWING)]


def pyplot_uses(source: str) -> list[int]:
    """Lines that import or name pyplot: ``import matplotlib.pyplot``, ``from matplotlib import pyplot``,
    ``from matplotlib.pyplot import …``, ``matplotlib.pyplot.…``, a name ``pyplot``, or the string "matplotlib.pyplot"
    (as ``importlib.import_module`` takes it)."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found = any(a.name.split(".")[:2] == ["matplotlib", "pyplot"] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            module = (node.module or "").split(".")
            found = module[:2] == ["matplotlib", "pyplot"] or (module == ["matplotlib"] and
                                                                 any(a.name == "pyplot" for a in node.names))
        elif isinstance(node, ast.Attribute):
            found = node.attr == "pyplot"
        elif isinstance(node, ast.Name):
            found = node.id == "pyplot"
        elif isinstance(node, ast.Constant):
            found = isinstance(node.value, str) and "matplotlib.pyplot" in node.value
        else:
            found = False
        if found:
            lines.append(node.lineno)
    return lines


def runtime_imports(source: str, library: str) -> list[int]:
    """Lines that import ``library`` (or a submodule of it) outside an ``if TYPE_CHECKING:`` block."""
    lines = []

    def visit(node: ast.AST, typing_only: bool) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, typing_only)
            return
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names = [node.module or ""]
        else:
            names = []
        if not typing_only and any(n == library or n.startswith(f"{library}.") for n in names):
            lines.append(node.lineno)
        for child in ast.iter_child_nodes(node):
            visit(child, typing_only)

    visit(ast.parse(source), False)
    return lines


def test_the_checks_find_every_way_of_using_pyplot_and_matplotlib():
    for snippet in ("import matplotlib.pyplot as plt", "from matplotlib import pyplot",
                    "from matplotlib import (\n    colors, pyplot)", "from matplotlib.pyplot import subplots",
                    "import matplotlib\nmatplotlib.pyplot.figure()", "importlib.import_module('matplotlib.pyplot')",
                    "def f():\n    import matplotlib.pyplot as plt"):
        assert pyplot_uses(snippet), snippet
    for snippet in ("import matplotlib", "from matplotlib.figure import Figure", "preload_pyplot = preload"):
        assert not pyplot_uses(snippet), snippet
    assert runtime_imports("def f():\n    from matplotlib.colors import Normalize", "matplotlib") == [2]
    assert runtime_imports("import matplotlib", "matplotlib") == [1]
    assert runtime_imports("if TYPE_CHECKING:\n    from matplotlib.figure import Figure", "matplotlib") == []
    assert runtime_imports("if typing.TYPE_CHECKING:\n    import matplotlib\nelse:\n    import matplotlib",
                           "matplotlib") == [4]
    assert runtime_imports("import matplotlibx\nfrom . import matplotlib", "matplotlib") == []


def test_no_module_outside_the_plotting_code_uses_pyplot():
    uses = {p.relative_to(ROOT).as_posix(): lines for p in outside_drawing() if (lines := pyplot_uses(p.read_text()))}
    assert uses == {}, "draw in popocp/plotting/ (the lines that use pyplot)"


def test_no_module_outside_the_plotting_code_imports_matplotlib_but_for_typing():
    imports = {p.relative_to(ROOT).as_posix(): lines for p in outside_drawing()
               if (lines := runtime_imports(p.read_text(), "matplotlib"))}
    assert imports == {}, "import matplotlib in popocp/plotting/, elsewhere only under TYPE_CHECKING"
