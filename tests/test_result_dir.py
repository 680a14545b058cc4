"""Result directories: written all at once, read back by Result.load with their hashes checked."""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import io
import json
import os
import signal
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

import popocp
from popocp import Result, SpecError, cli
from popocp.analysis.compare import Comparison
from popocp.io import content_hash, write_error, write_npz
from popocp.spec import limits

from .conftest import PAPER_SPEC, snapshot

COARSE = ["discretization.cells=20", "multistart.shifts=[]"]


@pytest.fixture(scope="module")
def result() -> Result:
    return popocp.solve(popocp.load(PAPER_SPEC, COARSE), "indirect")


@pytest.fixture
def saved(result, tmp_path):
    return result.save(tmp_path / "r", figures=False)


@pytest.fixture(autouse=True)
def _restore_process_state(monkeypatch, tmp_path):
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    monkeypatch.chdir(tmp_path)


def load_error(directory) -> SpecError:
    with pytest.raises(SpecError) as info:
        Result.load(directory)
    assert "\n" not in str(info.value)
    return info.value


def test_round_trip(result, saved):
    back = Result.load(saved)
    assert back.problem.sha256 == result.problem.sha256 and back.problem.source == str(saved / "spec.yaml")
    np.testing.assert_array_equal(back.controls, result.controls)
    np.testing.assert_array_equal(back.rho, result.rho)
    np.testing.assert_array_equal(back.multipliers, result.multipliers)
    np.testing.assert_array_equal(back.cost_history, result.cost_history)
    saved_summary, loaded = result.summary(), back.summary()
    assert {**loaded, "spec": "", "starts": []} == {**saved_summary, "spec": "", "starts": []}  # J, status, grid, ...
    winner = saved_summary["starts"][result.winner]
    assert loaded["starts"] == [{**winner, "presolve": None}] and back.iterations == result.iterations
    files = json.loads((saved / "summary.json").read_text())["files"]
    assert sorted(files) == ["controls.csv", "cost_history.csv", "density.npz", "spec.yaml"]


def test_save_leaves_no_temporary_files_and_replaces_an_old_result(result, saved):
    (saved / "check.json").write_text("{}")  # written by popocp check into the result directory
    result.save(saved, figures=False)
    assert not (saved / "check.json").exists()
    assert sorted(p.name for p in saved.parent.iterdir()) == ["r"]
    assert Result.load(saved).J == result.J


def test_save_refuses_to_replace_a_directory_that_is_not_a_result(result, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    with pytest.raises(SpecError, match=r"a directory that is not a popocp result \(no summary.json of one\)"):
        result.save(mine)
    assert (mine / "notes.txt").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_save_into_an_empty_directory_and_onto_a_file(result, tmp_path):
    (tmp_path / "empty").mkdir()
    assert Result.load(result.save(tmp_path / "empty", figures=False)).J == result.J
    (tmp_path / "file").write_text("x")
    with pytest.raises(SpecError, match="not a directory"):
        result.save(tmp_path / "file")


def test_an_interrupted_save_leaves_nothing(result, tmp_path, monkeypatch):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("popocp.optimize.result.write_npz", interrupt)
    with pytest.raises(KeyboardInterrupt):
        result.save(tmp_path / "r", figures=False)
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def comparison(result) -> Comparison:
    return Comparison(popocp.solve(result.problem, "direct"), result)


def test_a_comparison_records_the_spec_and_the_hash_of_every_file(comparison, tmp_path):
    saved = comparison.save(tmp_path / "cmp", figures=False)
    written = json.loads((saved / "compare.json").read_text())
    assert written["spec_sha256"] == comparison.direct.problem.sha256 and written["popocp_version"]
    hashes = {name: hashlib.sha256(data).hexdigest() for name, data in snapshot(saved).items()}
    assert written["files"] == {name: digest for name, digest in hashes.items() if name != "compare.json"}
    assert {"direct/summary.json", "indirect/cost_history.csv"} <= set(written["files"])
    assert Result.load(saved / "direct").J == comparison.direct.J
    assert Result.load(saved / "indirect").J == comparison.indirect.J


def test_a_comparison_replaces_an_old_one_whole(comparison, tmp_path):
    saved = comparison.save(tmp_path / "cmp", figures=False)
    (saved / "direct" / "check.json").write_text("{}")  # files of an earlier run, e.g. of popocp check
    (saved / "notes.txt").write_text("old")
    comparison.save(saved, figures=False)
    assert not (saved / "direct" / "check.json").exists() and not (saved / "notes.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp"]


@pytest.mark.parametrize(
    "error",
    [write_error(Path("indirect/density.npz"), OSError(errno.ENOSPC, "No space left on device")), KeyboardInterrupt()],
    ids=["disk full", "ctrl-c"],
)
def test_a_comparison_that_fails_half_way_leaves_the_old_one_as_it_was(comparison, tmp_path, monkeypatch, error):
    """The indirect result cannot be written: the new direct result is not put next to the old indirect one."""
    saved = comparison.save(tmp_path / "cmp", figures=False)
    before = snapshot(saved)

    def fail_for_indirect(path, **arrays):
        if path.parent.name.startswith(".indirect."):  # the staging directory of indirect/
            raise error
        write_npz(path, **arrays)

    monkeypatch.setattr("popocp.optimize.result.write_npz", fail_for_indirect)
    newer = Comparison(dataclasses.replace(comparison.direct, wall_time_s=1e3), comparison.indirect)
    with pytest.raises(type(error)):
        newer.save(saved, figures=False)
    assert snapshot(saved) == before and sorted(p.name for p in tmp_path.iterdir()) == ["cmp"]


def test_a_comparison_refuses_a_result_directory(comparison, saved):
    before = snapshot(saved)
    with pytest.raises(SpecError, match=r"a popocp result \(summary.json\), not a comparison \(compare.json\)"):
        comparison.save(saved, figures=False)
    assert snapshot(saved) == before


@pytest.fixture(scope="module")
def drawer():
    from popocp.plotting.background import FigureProcess

    with FigureProcess() as process:
        yield process


def test_figures_drawn_by_a_second_process_are_the_same_files(result, tmp_path, drawer):
    here, there = result.save(tmp_path / "here"), result.save(tmp_path / "there", drawer=drawer)
    for name in ("controls.png", "density.png", "controls.csv", "density.npz", "spec.yaml", "summary.json"):
        assert (here / name).read_bytes() == (there / name).read_bytes(), name
    assert "controls.png" in json.loads((there / "summary.json").read_text())["files"]


def test_an_interrupted_save_kills_the_figure_process_and_leaves_nothing(result, tmp_path, monkeypatch):
    """The worker draws into the staging directory: it is killed before that is removed, so it writes nothing more."""
    from popocp.plotting.background import FigureProcess, FigureProcessGone

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("popocp.optimize.result.write_npz", interrupt)
    with FigureProcess() as drawer:
        with pytest.raises(KeyboardInterrupt):
            result.save(tmp_path / "r", drawer=drawer)
        with pytest.raises(FigureProcessGone):
            drawer.submit(int)
    time.sleep(1.0)  # time enough for a worker that still ran to write its figures
    assert list(tmp_path.iterdir()) == []


def test_the_figures_are_drawn_here_if_the_figure_process_was_killed(result, tmp_path):
    from popocp.plotting.background import FigureProcess

    with FigureProcess() as drawer:
        assert drawer.submit(int).result() == 0
        os.kill(drawer.pid, signal.SIGKILL)
        there = result.save(tmp_path / "there", drawer=drawer)
    here = result.save(tmp_path / "here")
    for name in ("controls.png", "density.png", "summary.json"):
        assert (here / name).read_bytes() == (there / name).read_bytes(), name


def test_an_error_in_the_figure_process_reaches_the_caller():
    from popocp.plotting.background import FigureProcess

    with FigureProcess() as drawer:
        with pytest.raises(ZeroDivisionError):
            drawer.submit(divmod, 1, 0).result()
        assert drawer.submit(divmod, 7, 2).result() == (3, 1)  # the worker goes on


def test_a_problem_pickles_as_its_spec(result):
    import pickle

    problem = popocp.load(PAPER_SPEC, [*COARSE, "epsilon=1e-3"])
    back = pickle.loads(pickle.dumps(problem))
    assert back.sha256 == problem.sha256 and back.source == problem.source and back.lines == problem.lines
    assert back.objective.epsilon == 1e-3 and back.discretization == problem.discretization
    assert popocp.evaluate(back, result.controls).J == popocp.evaluate(problem, result.controls).J
    again = pickle.loads(pickle.dumps(result))
    np.testing.assert_array_equal(again.rho, result.rho)
    assert again.summary() == result.summary()


def test_a_problem_pickles_with_its_guess_not_its_guess_file(tmp_path):
    """The figure process unpickles a Result after the solve: the guess file may be gone by then."""
    import pickle

    from popocp.io import write_controls_csv

    problem = popocp.load(PAPER_SPEC, COARSE)
    guess = np.linspace(0.1, 1.9, problem.intervals * 3).reshape(problem.intervals, 3)
    write_controls_csv(tmp_path / "guess.csv", problem.control_names, problem.horizon, guess)
    data = {**problem.data, "initial_guess": {"controls_csv": "guess.csv"}}
    guessed = popocp.build_problem(data, str(tmp_path / "spec.yaml"), problem.lines)
    (tmp_path / "guess.csv").unlink()
    back = pickle.loads(pickle.dumps(guessed))
    np.testing.assert_array_equal(back.initial_guess, guessed.initial_guess)
    assert back.data == guessed.data and back.sha256 == guessed.sha256 and back.source == guessed.source


def test_a_spec_error_pickles_with_its_source_path_and_line():
    """An error raised in a worker process reaches this one with the same message."""
    import pickle

    error = SpecError("must be positive", source="spec.yaml", path="discretization.cells", line=39)
    back = pickle.loads(pickle.dumps(error))
    assert str(back) == str(error) == "spec.yaml:39: discretization.cells: must be positive"
    assert (back.source, back.path, back.line, back.reason) == ("spec.yaml", "discretization.cells", 39, error.reason)


@pytest.mark.parametrize("name", ["controls.csv", "density.npz", "spec.yaml"])
def test_a_missing_file_is_an_incomplete_directory(saved, name):
    (saved / name).unlink()
    assert f"incomplete result directory: {name} is missing" in str(load_error(saved))


def test_a_file_of_another_run_is_refused(result, saved, tmp_path):
    other = popocp.solve(popocp.load(PAPER_SPEC, COARSE), "indirect", guess=np.zeros_like(result.controls))
    other.save(tmp_path / "other", figures=False)
    (saved / "controls.csv").write_bytes((tmp_path / "other" / "controls.csv").read_bytes())
    error = load_error(saved)
    assert error.source == str(saved / "controls.csv") and "does not match the hash" in error.reason


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated"])
def test_an_empty_or_truncated_npz_is_refused(saved, content):
    (saved / "density.npz").write_bytes(content)
    assert "does not match the hash" in load_error(saved).reason


def rehash(directory, name):
    """Make summary.json agree with a file changed on purpose, and seal it again (as a crafted directory would)."""
    from popocp.io import sealed

    summary = json.loads((directory / "summary.json").read_text())
    summary["files"][name] = hashlib.sha256((directory / name).read_bytes()).hexdigest()
    (directory / "summary.json").write_text(json.dumps(sealed(summary)))


def test_a_hand_edit_of_the_summary_is_refused(saved):
    """J_fine changed by hand (every file still matches its hash): the summary's own hash no longer does."""
    text = (saved / "summary.json").read_text()
    summary = json.loads(text)
    assert summary["content_sha256"] == content_hash(summary)  # of the other keys, as written
    (saved / "summary.json").write_text(text.replace(f'"J_fine": {summary["J_fine"]!r}', '"J_fine": 2.5'))
    error = load_error(saved)
    assert error.source == str(saved / "summary.json")
    assert error.reason == "changed after popocp wrote it: its values do not match its content_sha256"
    del summary["content_sha256"]  # as an earlier popocp wrote it
    (saved / "summary.json").write_text(json.dumps(summary))
    assert load_error(saved).reason == "has no content_sha256: written by an earlier popocp; run it again"


def test_the_seal_is_of_the_values_not_of_the_layout():
    """Canonical JSON: the same hash for the mapping written (numpy scalars, any key order) and the one read back."""
    written = {"b": np.float64(0.1) + np.float64(0.2), "a": [np.int64(3), "μ"], "c": {"y": 1e-300, "x": None}}
    read_back = json.loads(json.dumps(written, indent=2, default=lambda value: value.item()))
    assert content_hash(written) == content_hash(dict(reversed(list(read_back.items()))))
    assert content_hash({**read_back, "b": 0.30000000000000004}) == content_hash(written)  # the same float
    assert content_hash({**read_back, "b": 0.3}) != content_hash(written)


def test_a_truncated_npz_with_a_matching_hash_is_refused(saved):
    (saved / "density.npz").write_bytes((saved / "density.npz").read_bytes()[:1000])
    rehash(saved, "density.npz")
    assert "not a readable npz file" in load_error(saved).reason


def test_a_zip_bomb_npz_is_refused_by_its_header(saved):
    """A 16 MB zip of a huge array used to be loaded in full."""
    shape = (3, 21, limits.MAX_RESULT_FILE_BYTES)  # 8·6.3e9 bytes announced by the header
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(saved / "density.npz", "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("rho.npy", "w", force_zip64=True) as member:  # read first
            member.write(header.getvalue())
            member.write(bytes(1 << 20))
        for key in ("x", "t", "states", "shape", "multipliers"):
            archive.writestr(f"{key}.npy", b"")
    rehash(saved, "density.npz")
    error = load_error(saved)
    assert "array 'rho' has shape (3, 21, 100000000)" in error.reason and error.source == str(saved / "density.npz")


@pytest.mark.parametrize("content", ["[]", "", '{"popocp_version": "0"}', "nonsense", '{"files": 3}'])
def test_a_corrupt_summary_is_refused(saved, content):
    (saved / "summary.json").write_text(content)
    error = load_error(saved)
    assert error.source == str(saved / "summary.json")


def test_not_a_result_directory(tmp_path):
    assert load_error(tmp_path).reason == "not a result directory (no summary.json)"
    (tmp_path / "sweep.json").write_text('{"popocp_version": "0.2.0", "rows": []}')  # what a sweep writes first
    assert load_error(tmp_path).reason == (
        "a popocp sweep (sweep.json), not a result directory (no summary.json); its cases are results, in cases/<id>/"
    )


@pytest.mark.parametrize("command", [["check"], ["simulate", "--robots", "10"]])
@pytest.mark.parametrize("damage", ["empty npz", "summary []", "missing controls"])
def test_check_and_simulate_on_a_corrupt_directory_are_one_line(saved, capsys, command, damage):
    if damage == "empty npz":
        (saved / "density.npz").write_bytes(b"")
    elif damage == "summary []":
        (saved / "summary.json").write_text("[]")
    else:
        (saved / "controls.csv").unlink()
    code = cli.main([command[0], str(saved), *command[1:]])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert len(err.splitlines()) == 1 and err.startswith(f"popocp: error: {saved}")
