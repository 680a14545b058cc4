"""The wheel that ``pip install .`` installs, built from this checkout and used outside it (issue #18).

``pip install .`` (non-editable) builds the project's wheel through its PEP 517 backend and installs that
wheel, so building it with ``pip wheel`` and installing it into a fresh virtual environment covers the
non-editable install. The test

- builds the wheel from a copy of the checkout (so no ``build/`` or ``*.egg-info`` is left in the checkout
  and no stale ``build/lib`` of an earlier build can leak into it), without build isolation when this
  environment's setuptools meets ``[build-system] requires`` (no network), else with it (pip then fetches
  setuptools from the package index);
- checks the wheel's files: every module and every data file of the package (the schemas of
  ``[tool.setuptools.package-data]`` among them), nothing of ``tests/``, ``benchmarks/`` or the other
  top-level folders, the licence file and the licence and version in ``METADATA``;
- installs it with ``--no-deps`` into a fresh venv whose only link to this environment is a ``.pth`` file
  naming the folders of this environment's import path that do not hold popocp (its site-packages): a path
  line in a ``.pth`` file is added to ``sys.path`` but the ``.pth`` files inside that folder are not
  processed, so an editable install of popocp here is not activated there (checked: ``popocp.__file__``
  lies in the fresh venv);
- runs the fresh venv's ``popocp --version`` and ``popocp solve`` on a copy of the paper's spec, on a coarse
  grid, in a directory outside the checkout.
"""

from __future__ import annotations

import ast
import email
import json
import math
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "popocp"
#: Top-level entries of the checkout that are not copied to build the wheel (local state, not sources).
NOT_COPIED = {".git", ".venv", "build", "dist", "runs", ".pytest_cache", ".hypothesis", "__pycache__"}
#: Top-level folders of the checkout that must not be in the wheel.
NOT_SHIPPED = ("tests", "benchmarks", "notebooks", "problems", "docs")
TIMEOUT = 300  # seconds per subprocess: a slow shared machine, far above the usual few seconds


def _version() -> str:
    """``__version__`` as written in ``popocp/_version.py`` (the checkout's, not an installed popocp's)."""
    tree = ast.parse((ROOT / PACKAGE / "_version.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__version__" for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError("no __version__ in popocp/_version.py")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _needs_build_isolation(pyproject: dict) -> bool:
    """True unless every ``[build-system] requires`` entry is met by this environment."""
    for line in pyproject["build-system"]["requires"]:
        requirement = Requirement(line)
        try:
            installed = metadata.version(requirement.name)
        except metadata.PackageNotFoundError:
            return True
        if not requirement.specifier.contains(installed, prereleases=True):
            return True
    return False


def _run(command: list[str | Path], **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [str(c) for c in command],
        check=False,  # the assertion below shows the output
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        stdin=subprocess.DEVNULL,
        **kwargs,
    )
    assert proc.returncode == 0, f"{command} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def _environment() -> dict[str, str]:
    """This process's environment without what would put the checkout or this Python on the fresh venv's path."""
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP"}}
    env.update(OMP_NUM_THREADS="1", MPLBACKEND="Agg", PYTHONNOUSERSITE="1")
    return env


def _build_wheel(tmp_path: Path, pyproject: dict) -> Path:
    source = tmp_path / "source"
    shutil.copytree(
        ROOT,
        source,
        ignore=lambda _dir, names: [n for n in names if n in NOT_COPIED or n.endswith(".egg-info")],
    )
    out = tmp_path / "wheelhouse"
    command = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-cache-dir", "-q", "-w", out, source]
    if not _needs_build_isolation(pyproject):
        command[4:4] = ["--no-build-isolation", "--no-index"]
    _run(command, env=_environment())
    wheels = list(out.glob(f"{PACKAGE}-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def _check_contents(wheel: Path, pyproject: dict, version: str) -> None:
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        dist_info = f"{PACKAGE}-{version}.dist-info"
        assert {name.split("/")[0] for name in names} == {PACKAGE, dist_info}, sorted(names)
        for folder in NOT_SHIPPED:
            assert not any(name.startswith(f"{folder}/") for name in names), folder

        # Every file of the package in the checkout: the modules and the data files alike.
        expected = {
            path.relative_to(ROOT).as_posix()
            for path in (ROOT / PACKAGE).rglob("*")
            if path.is_file() and "__pycache__" not in path.parts and path.suffix != ".pyc"
        }
        assert expected <= names, f"missing from the wheel: {sorted(expected - names)}"
        assert f"{PACKAGE}/spec/schema.json" in names
        assert f"{PACKAGE}/platoon/schema.json" in names
        for package, patterns in pyproject["tool"]["setuptools"]["package-data"].items():
            base = ROOT.joinpath(*package.split("."))
            for pattern in patterns:
                matched = [p.relative_to(ROOT).as_posix() for p in base.glob(pattern)]
                assert matched, f"package-data {package}: {pattern} matches no file"
                assert set(matched) <= names, f"package-data {package}: {pattern} not in the wheel"
        for name in names:
            if name.endswith(".json"):
                json.loads(archive.read(name))  # the shipped schemas are readable JSON

        # The licence and the metadata.
        assert archive.read(f"{dist_info}/licenses/LICENSE").decode() == (ROOT / "LICENSE").read_text()
        meta = email.message_from_bytes(archive.read(f"{dist_info}/METADATA"))
        assert meta["Name"] == PACKAGE and meta["Version"] == version
        assert "MIT" in (meta.get("License-Expression") or meta.get("License") or ""), meta.items()
        assert "LICENSE" in meta.get_all("License-File", []), meta.items()
        entry_points = archive.read(f"{dist_info}/entry_points.txt").decode()
        assert "popocp = popocp.cli:console" in entry_points


def _dependency_paths(fresh_path: list[str]) -> list[str]:
    """This process's import path less the fresh venv's own entries, the checkout and any folder holding popocp.

    A venv inside the checkout (as CI makes it, ``.venv``) is kept: its site-packages holds the dependencies.

    What remains are the folders the dependencies come from (this environment's site-packages, and any
    folder that a ``.pth`` file of it added), none of which can provide popocp itself.
    """
    own = {Path(entry).resolve() for entry in fresh_path if entry}
    paths: list[str] = []
    for entry in sys.path:
        path = Path(entry or ".").resolve()
        inside = path.is_relative_to(ROOT) and "site-packages" not in path.parts  # the checkout, not its .venv
        if not path.is_dir() or path in own or inside or (path / PACKAGE).exists():
            continue
        if str(path) not in paths:
            paths.append(str(path))
    return paths


def _fresh_venv(tmp_path: Path, wheel: Path) -> Path:
    """A venv with the wheel installed and this environment's dependencies (but not its .pth files) on the path."""
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv])
    python = venv / "bin" / "python"
    env = _environment()
    probe = "import json, sys, sysconfig; print(json.dumps([sysconfig.get_path('purelib'), sys.path]))"
    purelib, fresh_path = json.loads(_run([python, "-I", "-c", probe], env=env).stdout)
    paths = _dependency_paths(fresh_path)
    assert paths, "no folder of this environment's dependencies on sys.path"
    (Path(purelib) / "_parent_environment.pth").write_text("".join(f"{path}\n" for path in paths))
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", wheel], env=env)
    return venv


def test_wheel_installs_and_solves_outside_the_checkout(tmp_path):
    pyproject = _pyproject()
    version = _version()
    wheel = _build_wheel(tmp_path, pyproject)
    assert wheel.name.startswith(f"{PACKAGE}-{version}-") and wheel.name.endswith("-py3-none-any.whl")
    _check_contents(wheel, pyproject, version)

    venv = _fresh_venv(tmp_path, wheel)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = _environment()

    # The installed package, not the checkout's (nor an editable install of this environment).
    probe = (
        "import json, numpy, popocp, importlib.metadata as m, importlib.resources as r;"
        "print(json.dumps({'file': popocp.__file__, 'version': popocp.__version__, 'dist': m.version('popocp'),"
        "'schema': len(r.files('popocp.spec').joinpath('schema.json').read_text()),"
        "'platoon_schema': len(r.files('popocp.platoon').joinpath('schema.json').read_text())}))"
    )
    found = json.loads(_run([venv / "bin" / "python", "-c", probe], cwd=work, env=env).stdout)
    assert Path(found["file"]).resolve().is_relative_to(venv.resolve()), found["file"]
    assert found["version"] == found["dist"] == version
    assert found["schema"] > 0 and found["platoon_schema"] > 0

    popocp = venv / "bin" / "popocp"
    assert _run([popocp, "--version"], cwd=work, env=env).stdout.strip() == f"popocp {version}"

    # The paper's spec names no other file (no initial_guess.controls_csv), so it alone is copied.
    spec = ROOT / "problems" / "milutinovic_lima_2006.yaml"
    assert "controls_csv" not in spec.read_text()
    shutil.copy(spec, work / spec.name)
    settings = ["discretization.cells=16", "intervals=10", "multistart.shifts=[]"]
    command = [popocp, "solve", spec.name, *(a for s in settings for a in ("--set", s)), "--no-figures", "--quiet"]
    _run([*command, "-o", "out"], cwd=work, env=env)
    summary = json.loads((work / "out" / "summary.json").read_text())
    assert summary["success"] is True, summary.get("message")
    assert math.isfinite(summary["J_fine"]) and summary["J_fine"] > 0
    assert summary["popocp_version"] == version
