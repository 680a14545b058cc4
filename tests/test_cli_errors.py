"""The command line on bad input: exit code 2 and exactly one ``popocp: error:`` line on stderr.

Every case here fails while loading or validating, before any optimisation starts.
"""

from __future__ import annotations

import copy
import ctypes.util
import errno
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from popocp import SpecError, SpecWarning, cli
from popocp.io import write_controls_csv

from .conftest import start_interruptible

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "milutinovic_lima_2006.yaml"
PAPER_TEXT = PAPER.read_text()
PAPER_DATA = yaml.safe_load(PAPER_TEXT)
#: The input of each command that writes an output directory: the paper's spec, or a platoon scenario.
INPUTS = {"platoon": ROOT / "problems" / "platoon_conflict.yaml"}
#: The kinds of popocp output directories, by the name in messages, and the file that marks each.
KINDS = {
    "result": "summary.json",
    "closed-loop study": "closed_loop.json",
    "sweep": "sweep.json",
    "comparison": "compare.json",
    "platoon run": "platoon.json",
    "convergence study": "convergence.json",
}


@pytest.fixture(autouse=True)
def _restore_process_state(monkeypatch, tmp_path):
    """main() replaces warnings.showwarning and may set MPLBACKEND; undo both. Run in tmp_path."""
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)


def write_spec(directory: Path, mutate=None, name: str = "spec.yaml") -> Path:
    data = copy.deepcopy(PAPER_DATA)
    if mutate is not None:
        mutate(data)
    path = directory / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run(capsys, argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_error_line(err: str, *needles: str) -> str:
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1 and err.endswith("\n"), err
    line = lines[0]
    assert line.startswith("popocp: error: ") and len(line) > len("popocp: error: ")
    for needle in needles:
        assert needle in line
    return line


def test_malformed_yaml(tmp_path, capsys):
    bad = tmp_path / "broken.yaml"
    bad.write_text(PAPER_TEXT.replace("x: [0, 5]", "x: [0, 5"))
    code, out, err = run(capsys, ["solve", bad])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(bad), "invalid YAML")


def test_unknown_key(tmp_path, capsys):
    spec = write_spec(tmp_path, lambda d: d["states"][0].update(colour="red"))
    code, out, err = run(capsys, ["solve", spec])
    assert code == 2 and out == ""
    assert_one_error_line(err, f"{spec}:", "states[0].colour", "unknown key 'colour'")


@pytest.mark.parametrize("command", ["solve", "convergence"])
def test_bad_expression(tmp_path, capsys, command):
    spec = write_spec(tmp_path, lambda d: d["states"][2].update(initial="exp(x"))
    code, out, err = run(capsys, [command, spec])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(spec), "states[2].initial", "bad expression")


def test_set_without_equals(capsys):
    code, out, err = run(capsys, ["solve", PAPER, "--set", "discretization.cells"])
    assert code == 2 and out == ""
    assert_one_error_line(err, "--set", "discretization.cells", "no '='")


def test_set_unknown_key(capsys):
    code, out, err = run(capsys, ["convergence", PAPER, "--set", "nonsense.key=1"])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(PAPER), "nonsense", "unknown key")


def test_set_invalid_value(capsys):
    code, out, err = run(capsys, ["solve", PAPER, "--set", "discretization.cells=0"])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(PAPER), "discretization.cells")


def test_missing_file(tmp_path, capsys):
    missing = tmp_path / "nope.yaml"
    code, out, err = run(capsys, ["solve", missing])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(missing), "cannot read spec")


def test_binary_file(tmp_path, capsys):
    binary = tmp_path / "figure.png"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\x00")
    code, out, err = run(capsys, ["convergence", binary])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(binary), "UTF-8")


def test_guess_csv_with_wrong_header(tmp_path, capsys):
    guess = tmp_path / "guess.csv"
    write_controls_csv(guess, ("u1", "u2", "u3"), 3.0, np.full((100, 3), 0.5))
    guess.write_text(guess.read_text().replace("u3", "w3", 1))
    code, out, err = run(capsys, ["solve", PAPER, "--guess", guess])
    assert code == 2 and out == ""
    assert_one_error_line(err, f"{guess}:1:", "header must be")


def test_guess_csv_with_wrong_row_count(tmp_path, capsys):
    guess = tmp_path / "short.csv"
    write_controls_csv(guess, ("u1", "u2", "u3"), 3.0, np.full((10, 3), 0.5))
    code, out, err = run(capsys, ["solve", PAPER, "--guess", guess])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(guess), "10 rows", "100 intervals")


def test_convergence_bad_cells(capsys):
    code, out, err = run(capsys, ["convergence", PAPER, "--cells", "100", "50"])
    assert code == 2 and out == ""
    assert_one_error_line(err, "--cells: must be positive and strictly increasing (at least one), not [100, 50]")
    code, out, err = run(capsys, ["convergence", PAPER, "--schemes", "upwind2"])
    assert code == 2 and out == ""
    assert_one_error_line(err, "--schemes: unknown scheme 'upwind2' (allowed: upwind1, upwind3, upwind5)")


def test_mass_warning_is_one_line_before_the_error(tmp_path, capsys):
    def double_mass(d):
        d["states"][2]["initial"] = f"2 * ({d['states'][2]['initial']})"

    spec = write_spec(tmp_path, double_mass)
    guess = tmp_path / "guess.csv"
    guess.write_text("t_start,t_end,nope\n")
    with warnings.catch_warnings():
        warnings.simplefilter("always", SpecWarning)
        code, out, err = run(capsys, ["solve", spec, "--guess", guess])
    assert code == 2 and out == "" and "Traceback" not in err
    warning, error = err.splitlines()
    assert warning.startswith("popocp: warning: ") and "integrate to 2" in warning and str(spec) in warning
    assert error.startswith("popocp: error: ") and str(guess) in error


def test_subprocess_exit_code_and_single_stderr_line(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("name: x\nstates: [\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, "-m", "popocp.cli", "solve", str(bad)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert_one_error_line(proc.stderr, f"{bad}:", "invalid YAML")


def test_console_script_returns_the_exit_code_and_freezes_the_collector(monkeypatch, tmp_path, capsys):
    """``popocp`` (cli.console) is main() and then gc.freeze(); main() alone leaves the collector as it is."""
    import gc

    monkeypatch.setattr(sys, "argv", ["popocp", "solve", str(tmp_path / "missing.yaml")])
    assert gc.get_freeze_count() == 0
    assert cli.main() == 2 and gc.get_freeze_count() == 0
    assert_one_error_line(capsys.readouterr().err, str(tmp_path / "missing.yaml"), "cannot read")
    try:
        assert cli.console() == 2
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
    assert_one_error_line(capsys.readouterr().err, str(tmp_path / "missing.yaml"), "cannot read")


COARSE = ["--set", "discretization.cells=20", "--set", "multistart.shifts=[]"]


def test_convergence_repeated_cells_and_unknown_scheme_fail_before_solving(capsys):
    code, _, err = run(capsys, ["convergence", str(PAPER), "--cells", "50", "50"])
    assert code == 2
    assert_one_error_line(err, "strictly increasing")
    code, _, err = run(capsys, ["convergence", str(PAPER), "--cells", "20", "--schemes", "upwind5", "bogus"])
    assert code == 2
    assert_one_error_line(err, "unknown scheme 'bogus'", "upwind5")


HSL_MISSING = ctypes.util.find_library("hsl") is None


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("tol=abc", "solver.ipopt.tol: Ipopt expects a number, got 'abc'"),
        ("max_iter=abc", "solver.ipopt.max_iter: Ipopt expects a whole number, got 'abc'"),
        ("max_cpu_time=abc", "solver.ipopt.max_cpu_time: Ipopt expects a number, got 'abc'"),
        ("mu_strategy=7", "solver.ipopt.mu_strategy: Ipopt expects a string, got 7"),
        ("mu_strategy=bogus", "solver.ipopt.mu_strategy: Ipopt refuses 'bogus' (allowed: monotone, adaptive)"),
        ("max_iter=-1", "solver.ipopt.max_iter: Ipopt refuses -1 (allowed: 0 <= value <= +inf)"),
        ("bogus_option=1", "solver.ipopt.bogus_option: Ipopt has no such option"),
        (
            "nlp_scaling_method=user-scaling",  # casadi gives Ipopt no scaling: Invalid_Option when the solve starts
            (
                "solver.ipopt.nlp_scaling_method: Ipopt refused 'user-scaling' when the solve started (status "
                "Invalid_Option: User scaling chosen, but get_scaling_parameters returned false.)"
            ),
        ),
        pytest.param(
            "linear_solver=ma57",
            "solver.ipopt.linear_solver: Ipopt refused 'ma57' when the solve started (status Invalid_Option: libhsl",
            marks=pytest.mark.skipif(not HSL_MISSING, reason="the HSL solvers are installed here"),
        ),
    ],
)
def test_an_ipopt_option_ipopt_refuses_is_one_line_before_the_solve(tmp_path, capfd, setting, message):
    """Such an option was a traceback (a value of the wrong type), a result with garbage iterations
    (Invalid_Option) or Ipopt's documentation of the option on stdout before the error line."""
    out = tmp_path / "r"
    code = cli.main(["solve", str(PAPER), "--no-figures", "-o", str(out), *COARSE, "--set", f"solver.ipopt.{setting}"])
    captured = capfd.readouterr()  # at the file descriptors: what Ipopt prints would be here too
    assert code == 2
    assert_one_error_line(captured.err, f"{PAPER}:", f": {message}")
    assert captured.out == ""  # no start announced, none of Ipopt's printout
    assert not out.exists()


def test_an_option_given_in_solver_options_is_named_there(tmp_path, capsys):
    spec = write_spec(tmp_path, lambda data: data.setdefault("solver", {}).update(options={"tol": "abc"}))
    code, out, err = run(capsys, ["solve", spec, "--quiet", "--no-figures", "-o", tmp_path / "r", *COARSE])
    assert code == 2 and out == ""
    assert_one_error_line(err, f"{spec}:", "solver.options.tol: Ipopt expects a number, got 'abc'")
    assert not (tmp_path / "r").exists()


def test_output_onto_an_existing_file_is_one_line(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("x")
    code, _, err = run(capsys, ["solve", str(PAPER), "--quiet", "--no-figures", "-o", str(target), *COARSE])
    assert code == 2
    assert_one_error_line(err, str(target))


def test_result_directory_settings_may_not_change_the_control_grid(tmp_path, capsys):
    out = tmp_path / "r"
    assert run(capsys, ["solve", str(PAPER), "--quiet", "--no-figures", "-o", str(out), *COARSE])[0] == 0
    code, _, err = run(capsys, ["check", str(out), "--set", "intervals=5"])
    assert code == 2
    assert_one_error_line(err, "may not change intervals")


def test_controls_outside_their_bounds_are_refused_with_the_line(tmp_path, capsys):
    controls = np.full((100, 3), 0.5)
    controls[4, 0] = -5.0
    csv = tmp_path / "bad.csv"
    write_controls_csv(csv, ("u1", "u2", "u3"), 3.0, controls)
    code, _, err = run(capsys, ["simulate", str(PAPER), "--controls", str(csv), "--robots", "10"])
    assert code == 2
    assert_one_error_line(err, f"{csv}:6", "u1 = -5 is outside its bounds [0, 2]")


def test_ctrl_c_during_ipopt_stops_the_run_with_exit_130(tmp_path):
    """CasADi caught the KeyboardInterrupt inside Ipopt: the start failed, the others ran, and the exit was 0."""
    out = tmp_path / "r"
    settings = ["--set", "discretization.cells=800", "--set", "transcription.presolve=none"]
    proc = start_interruptible(["solve", str(PAPER), "-o", str(out), "--no-figures", *settings], cwd=tmp_path)
    try:
        for line in proc.stdout:
            if line.startswith("popocp: start 'spec guess'"):  # Ipopt starts right after this line
                break
        time.sleep(3)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    assert stderr.splitlines()[-1] == "popocp: interrupted" and "Traceback" not in stderr
    assert "start 'best shifted" not in stdout  # no further start ran
    assert not out.exists() and not list(tmp_path.glob(".r.*"))  # no result, no leftovers


def _processes_naming(text: str) -> list[int]:
    """The processes whose command line holds ``text`` (on Linux, from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and text.encode() in (entry / "cmdline").read_bytes():
                found.append(int(entry.name))
        except OSError:  # ended meanwhile
            continue
    return found


def _wait_for_no_process_naming(text: str, seconds: float = 20.0) -> list[int]:
    deadline = time.monotonic() + seconds
    while (left := _processes_naming(text)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
    reason="the figure process is forked on Linux with a second CPU",
)
def test_ctrl_c_twice_while_the_figure_process_starts_exits_130_at_once(tmp_path):
    """A second Ctrl-C used to land in the worker pool's shutdown, which then waited for ever."""
    out = tmp_path / "twice"
    settings = ["--set", "discretization.cells=200"]
    proc = start_interruptible(["solve", str(PAPER), "-o", str(out), *settings], cwd=tmp_path)
    try:
        for line in proc.stdout:
            if line.startswith("popocp: start"):  # the figure process was forked just before
                break
        proc.send_signal(signal.SIGINT)
        time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    # 130, or ended by the second SIGINT as Python exits once the first was handled: a shell shows 130 for both
    assert proc.returncode in (130, -signal.SIGINT), stderr
    assert stderr.splitlines()[-1] == "popocp: interrupted" and "Traceback" not in stderr
    assert not out.exists() and not list(tmp_path.glob(".twice.*"))
    assert _wait_for_no_process_naming(str(out)) == []  # the figure process went too


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
    reason="the figure process is forked on Linux with a second CPU",
)
def test_the_figure_process_ends_when_popocp_is_killed(tmp_path):
    out = tmp_path / "killed"
    proc = start_interruptible(["solve", str(PAPER), "-o", str(out), "--set", "discretization.cells=200"], cwd=tmp_path)
    try:
        for line in proc.stdout:
            if line.startswith("popocp: start"):
                break
        time.sleep(1.5)  # the worker has pyplot loaded and waits for its task
        assert len(_processes_naming(str(out))) == 2  # popocp and its figure process
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert _wait_for_no_process_naming(str(out)) == []


@pytest.mark.parametrize(
    "argv",
    [
        ["solve", PAPER, "-o", ""],
        ["convergence", PAPER, "-o", " "],
        ["platoon", ROOT / "problems" / "platoon_path.yaml", "-o", ""],
    ],
)
def test_an_empty_output_directory_is_refused(capsys, tmp_path, argv):
    code, out, err = run(capsys, argv)
    assert code == 2 and out == ""
    assert_one_error_line(err, "the output directory name is empty")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("argv", "wanted"),
    [
        (["check", PAPER, "--controls", "c.csv", "--cells", "100000000"], "--cells 100000000 gives"),
        (["convergence", PAPER, "--cells", "50", "100000000"], "--cells: 100000000: 100,000,000 cells, above"),
        (["simulate", PAPER, "--controls", "c.csv", "--robots", "1000000000000"], "robots must be from 1 to"),
        (["simulate", PAPER, "--controls", "c.csv", "--robots", "10", "--seed", "-1"], "seed must be >= 0"),
        (["simulate", "x.yaml", "--controls", "c.csv", "--robots", "10", "--dt", "1e-300"], "RK4 steps per robot"),
        (["simulate", "x.yaml", "--controls", "c.csv", "--robots", "10"], "choose the RK4 step"),
        (["solve", PAPER, "--set", "transitions[3].rate=1e300", "--quiet"], "transitions[3].rate: 100 intervals ×"),
        (
            ["platoon", ROOT / "problems" / "platoon_path.yaml", "--set", "duration=1e6", "--set", "dt=1e-3"],
            "dt: duration / dt = 1e+09 steps, above 1,000,000",
        ),
    ],
)
def test_sizes_beyond_their_limits_on_the_command_line(tmp_path, capsys, argv, wanted):
    write_controls_csv(tmp_path / "c.csv", ("u1", "u2", "u3"), 3.0, np.full((100, 3), 0.5))
    write_spec(tmp_path, lambda d: d["states"][0].update(velocity="-k1 * (1 + x / 100)"), name="x.yaml")
    code, _out, err = run(capsys, argv)
    assert code == 2
    assert_one_error_line(err, wanted)
    assert not (tmp_path / "runs").exists()


def test_a_full_disk_names_the_file(tmp_path, capsys, monkeypatch):
    """The message used to be 'popocp: error: : No space left on device'."""

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    code, _, err = run(
        capsys,
        [
            "check",
            PAPER,
            "--controls",
            PAPER.parent / "paper_fig3_schedule.csv",
            "--set",
            "discretization.cells=20",
            "-o",
            tmp_path / "out",
        ],
    )
    assert code == 2
    assert_one_error_line(err, f"{tmp_path / 'out' / 'check.json'}: cannot write: No space left on device")


def test_an_unexpected_error_is_a_traceback_not_exit_2(monkeypatch):
    """main used to turn every OSError (and simulate every ValueError) into exit 2, hiding bugs."""

    def broken(*args, **kwargs):
        raise OSError("a bug")

    monkeypatch.setattr("popocp.analysis.agents.simulate", broken)
    with pytest.raises(OSError, match="a bug"):
        cli.main(
            ["simulate", str(PAPER), "--controls", str(PAPER.parent / "paper_fig3_schedule.csv"), "--robots", "10"]
        )


@pytest.mark.parametrize(
    ("value", "wanted"),
    [
        ("0", "presolve_max_iter"),
        ("-3", "presolve_max_iter"),
        ("1.5", "presolve_max_iter"),
        ("x", "presolve_max_iter"),
        ("true", "presolve_max_iter"),
    ],
)
def test_a_bad_presolve_limit_is_one_line_and_exit_2(capsys, value, wanted):
    code, out, err = run(capsys, ["solve", PAPER, "--set", f"transcription.presolve_max_iter={value}", "-o", "x"])
    assert code == 2 and out == "" and len(err.splitlines()) == 1 and wanted in err, err


def test_iteration_limits_written_as_floats_are_integers():
    """JSON Schema's integer admits 5.0; the limits reach range() as int (a float raised a TypeError there)."""
    import popocp

    problem = popocp.load(PAPER, ["transcription.presolve_max_iter=5.0", "solver.ncg.max_iter=7.0"])
    assert type(problem.transcription.presolve_max_iter) is int and problem.transcription.presolve_max_iter == 5
    assert type(problem.solver.ncg["max_iter"]) is int and problem.solver.ncg["max_iter"] == 7


@pytest.mark.parametrize(
    ("command", "kind"),
    [
        ("solve", "result"),
        ("closed-loop", "closed-loop study"),
        ("compare", "comparison"),
        ("platoon", "platoon run"),
        ("convergence", "convergence study"),
    ],
)
def test_a_directory_in_the_way_is_refused_before_any_solve(capsys, tmp_path, command, kind):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    code, out, err = run(capsys, [command, INPUTS.get(command, PAPER), "-o", mine])
    assert code == 2 and out == "" and "start" not in err  # no solve or run was announced
    wanted = f"a directory that is not a popocp {kind} (no {KINDS[kind]} of one) is in the way"
    assert_one_error_line(err, str(mine), wanted)
    assert (mine / "notes.txt").read_text() == "precious" and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_another_kind_of_popocp_output_in_the_way_is_named(capsys, tmp_path):
    """A sweep's directory given to solve, a solve's to sweep, compare or platoon: the message says what is there."""
    for kind, marker in KINDS.items():
        (tmp_path / kind).mkdir()
        (tmp_path / kind / marker).write_text('{"popocp_version": "0.2.0"}')
    for command, wanted, other in [
        ("solve", "result", "sweep"),
        ("solve", "result", "comparison"),
        ("solve", "result", "platoon run"),
        ("closed-loop", "closed-loop study", "result"),
        ("sweep", "sweep", "result"),
        ("sweep", "sweep", "closed-loop study"),
        ("compare", "comparison", "result"),
        ("compare", "comparison", "platoon run"),
        ("platoon", "platoon run", "result"),
        ("platoon", "platoon run", "comparison"),
        ("convergence", "convergence study", "result"),
        ("solve", "result", "convergence study"),
    ]:
        vary = ["--vary", "epsilon=1e-3,1e-2"] if command == "sweep" else []
        code, out, err = run(capsys, [command, INPUTS.get(command, PAPER), *vary, "-o", tmp_path / other])
        assert code == 2 and "start" not in out and "popocp: platoon" not in out, (command, other)
        message = f"a popocp {other} ({KINDS[other]}), not a {wanted} ({KINDS[wanted]}), is in the way"
        assert_one_error_line(err, str(tmp_path / other), message)
    assert all([p.name for p in (tmp_path / kind).iterdir()] == [marker] for kind, marker in KINDS.items())


@pytest.mark.parametrize("command", ["solve", "closed-loop", "compare", "platoon", "convergence"])
def test_a_symlink_or_the_current_directory_as_output_is_refused_before_any_solve(
    capsys, tmp_path, monkeypatch, command
):
    """solve and closed-loop used to fail only after the solve, when the result was renamed into place; compare and
    platoon wrote into them."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    source = INPUTS.get(command, PAPER)
    code, out, err = run(capsys, [command, source, "-o", tmp_path / "link"])
    assert code == 2 and out == "" and "start" not in err
    assert_one_error_line(err, str(tmp_path / "link"), "is a symbolic link")
    monkeypatch.chdir(tmp_path / "empty")
    code, out, err = run(capsys, [command, source, "-o", "."])
    assert code == 2 and out == "" and "start" not in err
    assert_one_error_line(err, "is the current directory or holds it")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "link"] and not any((tmp_path / "empty").iterdir())


@pytest.mark.parametrize(
    "arguments",
    [
        ["sweep", PAPER, "--vary", "epsilon=1e-3,1e-2"],
        ["compare", PAPER],
        ["check", PAPER, "--controls", "c.csv"],
        ["simulate", PAPER, "--controls", "c.csv", "--robots", "10"],
    ],
    ids=lambda arguments: arguments[0],
)
def test_a_symlink_as_output_is_refused_by_every_command_as_by_solve(capsys, tmp_path, arguments):
    """They wrote into the directory that the link names, which the user did not name."""
    write_controls_csv(tmp_path / "c.csv", ("u1", "u2", "u3"), 3.0, np.full((100, 3), 0.5))
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere")
    code, out, err = run(capsys, [*arguments, "-o", tmp_path / "link"])
    assert code == 2 and "start" not in out and "start" not in err
    assert_one_error_line(err, f"{tmp_path / 'link'}: cannot write: is a symbolic link; name the directory itself")
    assert not any((tmp_path / "elsewhere").iterdir())


@pytest.mark.parametrize("command", ["compare", "platoon"])
def test_a_file_as_output_is_refused_before_any_solve(capsys, tmp_path, command):
    """compare failed only after both solves; platoon after its runs."""
    (tmp_path / "file").write_text("x")
    code, out, err = run(capsys, [command, INPUTS.get(command, PAPER), "-o", tmp_path / "file"])
    assert code == 2 and out == ""
    assert_one_error_line(err, str(tmp_path / "file"), "exists and is not a directory")
    assert (tmp_path / "file").read_text() == "x"


def test_an_output_directory_that_cannot_be_read_is_one_line(tmp_path, monkeypatch):
    from popocp.io import replaceable

    def refuse(self):
        raise PermissionError(13, "Permission denied")

    (tmp_path / "locked").mkdir()
    monkeypatch.setattr(Path, "iterdir", refuse)
    with pytest.raises(SpecError, match=r"locked: cannot write: Permission denied$"):
        replaceable(tmp_path / "locked", "summary.json")


def test_a_fifo_is_not_read_and_does_not_block(tmp_path):
    from popocp.io import read_bounded

    os.mkfifo(tmp_path / "summary.json")
    with pytest.raises(SpecError) as caught:
        read_bounded(tmp_path / "summary.json", 1000, "summary")
    assert str(caught.value) == f"{tmp_path / 'summary.json'}: cannot read summary: not a regular file"  # once


def test_a_read_only_result_in_the_way_is_refused_before_any_solve(capsys, tmp_path, monkeypatch):
    """It was replaced, but the old one could not be removed: exit 2 with the new result in place, and a .old left."""
    out = tmp_path / "kept"
    code, _, _ = run(capsys, ["solve", PAPER, "-o", out, "--no-figures", *COARSE])
    assert code == 0
    before = (out / "summary.json").read_bytes()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if Path(path) == out else real_access(path, mode))
    code, stdout, err = run(capsys, ["solve", PAPER, "-o", out, "--no-figures", *COARSE])
    assert code == 2 and "start" not in stdout and "start" not in err
    assert_one_error_line(err, str(out), "the result in the way is read-only")
    assert (out / "summary.json").read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["kept"]


def test_a_sweep_into_a_directory_under_a_file_is_one_line(capsys, tmp_path):
    (tmp_path / "afile").write_text("hi")
    code, _, err = run(capsys, ["sweep", PAPER, "--vary", "epsilon=1e-3,1e-2", "-o", tmp_path / "afile" / "sub"])
    assert code == 2
    assert_one_error_line(err, f"{tmp_path / 'afile' / 'sub'}: cannot write: Not a directory")


def test_a_comparison_with_a_read_only_result_in_it_is_refused_before_any_solve(capsys, tmp_path, monkeypatch):
    """Replaced, its indirect/ could not be removed: the new comparison was in place, a half-removed .old left."""
    out = tmp_path / "cmp"
    for marker in ("compare.json", "direct/summary.json", "indirect/summary.json"):
        (out / marker).parent.mkdir(parents=True, exist_ok=True)
        (out / marker).write_text('{"popocp_version": "0.2.0"}')
    real_access = os.access
    locked = out / "indirect"
    monkeypatch.setattr(os, "access", lambda path, mode: False if Path(path) == locked else real_access(path, mode))
    code, stdout, err = run(capsys, ["compare", PAPER, "-o", out])
    assert code == 2 and stdout == ""
    assert_one_error_line(err, str(locked), "the result in the way is read-only")
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == [
        "compare.json",
        "direct",
        "direct/summary.json",
        "indirect",
        "indirect/summary.json",
    ]


@pytest.mark.parametrize(
    "arguments, needle",
    [
        (["convergence", PAPER, "--schemes"], "popocp convergence: error: argument --schemes: expected at least one"),
        (["nonsense"], "popocp: error: argument command: invalid choice: 'nonsense'"),
        (["solve"], "popocp solve: error: the following arguments are required: spec"),
        (["solve", PAPER, "--cells", "3"], "popocp: error: unrecognized arguments: --cells 3"),
    ],
)
def test_usage_errors_are_one_line_with_where_to_look(capsys, arguments, needle):
    """argparse printed its usage block before the error."""
    with pytest.raises(SystemExit) as done:
        cli.main([str(a) for a in arguments])
    err = capsys.readouterr().err
    assert done.value.code == 2 and len(err.splitlines()) == 1 and err.startswith(needle)
    assert err.rstrip().endswith("--help)")


def test_convergence_writes_its_directory_whole_and_replaces_its_own(capsys, tmp_path):
    """It wrote file by file into any directory, through a symbolic link too."""
    arguments = ["convergence", PAPER, "--set", "intervals=4", "--cells", "8", "16", "--schemes", "upwind1"]
    out = tmp_path / "conv"
    assert run(capsys, [*arguments, "-o", out])[0] == 0
    (out / "stale.txt").write_text("from before")  # a file that the next study does not write
    assert run(capsys, [*arguments, "-o", out])[0] == 0
    assert sorted(p.name for p in out.iterdir()) == ["convergence.json", "convergence.md"]
    assert json.loads((out / "convergence.json").read_text())["popocp_version"]
