"""``popocp sweep``: cases, failures, a killed worker, --resume, bad input, --scheduler, Ctrl-C (real Dask clusters)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import popocp
from popocp.cli import main
from popocp.errors import SpecError
from popocp.io import sealed
from popocp.studies.cases import combine, parse_variation
from popocp.studies.sweep import prepare

from .conftest import PAPER_SPEC, ROOT, start_interruptible

distributed = pytest.importorskip("distributed")

#: The paper's problem, small: one case solves in about a second.
SMALL = ["--set", "discretization.cells=16", "--set", "intervals=10", "--set", "multistart.shifts=[]"]


def sweep_cli(capsys, *arguments) -> tuple[int, str, str]:
    code = main(["sweep", str(PAPER_SPEC), *SMALL, "--no-figures", *map(str, arguments)])
    out, err = capsys.readouterr()
    return code, out, err


def rows(directory: Path) -> list[dict]:
    return json.loads((directory / "sweep.json").read_text())["rows"]


def numbers(row: dict) -> tuple:
    """What a case computed (not how long it took)."""
    return tuple(
        row.get(k)
        for k in (
            "J",
            "J_eps",
            "J_fine",
            "iterations",
            "status",
            "switches.u1",
            "switches.u3",
            "J_mc",
            "J_mc_ci95_low",
            "J_mc_ci95_high",
        )
    )


def stamps(directory: Path) -> dict[str, int]:
    """Every file under cases/ → its modification time in ns, to see that nothing was rewritten."""
    return {str(path.relative_to(directory)): path.stat().st_mtime_ns for path in (directory / "cases").rglob("*")}


@pytest.fixture(scope="module")
def cluster():
    """A scheduler and two single-threaded worker processes on localhost, started by the test itself."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import logging

    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR
    ) as local:
        yield local


# --- the cases ----------------------------------------------------------------------------------------------


def test_values_ranges_and_yaml_lists_are_parsed():
    assert parse_variation("epsilon=1e-3, 1e-2").values == (1e-3, 1e-2)
    assert parse_variation("discretization.cells=16:64:4").values == (16, 32, 48, 64)
    log = parse_variation("epsilon=1e-9:1e-1:9:log")
    assert log.log and np.allclose(log.values, 10.0 ** np.arange(-9, 0)) and isinstance(log.values[0], float)
    assert parse_variation("parameters.k1=0:1:3").values == (0, 0.5, 1)
    assert parse_variation("multistart.shifts=[], [1, -1]").values == ([], [1, -1])
    assert parse_variation("discretization.scheme=upwind1,upwind5").values == ("upwind1", "upwind5")
    assert parse_variation("epsilon=.5:2.:2").values == (0.5, 2.0)
    for malformed in ("1..2:3:4", ".:1:2", "1.2.3:4:5"):  # not a range: one value (a string, refused later)
        assert parse_variation(f"epsilon={malformed}").values == (malformed,)
    for bad, reason in (
        ("epsilon", "is not KEY=V1"),
        ("epsilon=", "has no values"),
        ("epsilon=0:1:0", "N must be from 1"),
        ("epsilon=0:1:3:log", "positive ends"),
        ("epsilon=[1,", "cannot read the values"),
        # a range with a wrong N or mode was one YAML string, refused later as 'must be number, got str'
        ("epsilon=1e-3:1e-1:2.5", r"a range is START:STOP:N\[:log\] with N a whole number \(got N = '2.5'\)"),
        ("epsilon=1e-3:1e-1:3:lin", r"its fourth part can only be log \(got 'lin'\)"),
    ):
        with pytest.raises(SpecError, match=reason):
            parse_variation(bad)


def test_the_product_varies_the_last_key_fastest_and_zip_pairs():
    a, b = parse_variation("a=1,2"), parse_variation("b=x,y,z")
    assert combine([a, b]) == [
        {"a": 1, "b": "x"},
        {"a": 1, "b": "y"},
        {"a": 1, "b": "z"},
        {"a": 2, "b": "x"},
        {"a": 2, "b": "y"},
        {"a": 2, "b": "z"},
    ]
    assert combine([parse_variation("a=1,2,3"), b], zipped=True) == [
        {"a": 1, "b": "x"},
        {"a": 2, "b": "y"},
        {"a": 3, "b": "z"},
    ]
    with pytest.raises(SpecError, match="same number of values"):
        combine([a, b], zipped=True)
    with pytest.raises(SpecError, match="varied twice"):
        combine([a, a])
    with pytest.raises(SpecError, match="above 10,000"):
        combine([parse_variation("a=0:1:200"), parse_variation("b=0:1:200")])


def test_a_product_and_a_zip_on_two_workers_match_the_solves_one_by_one(capsys, tmp_path):
    two_keys = ("--vary", "epsilon=1e-4,1e-2", "--vary", "parameters.k2=0.2,0.3")
    code, out, _ = sweep_cli(capsys, *two_keys, "--workers", 2, "-o", tmp_path / "product")
    assert code == 0, out
    found = rows(tmp_path / "product")
    assert [(r["epsilon"], r["parameters.k2"]) for r in found] == [(1e-4, 0.2), (1e-4, 0.3), (1e-2, 0.2), (1e-2, 0.3)]
    base = popocp.load(PAPER_SPEC, SMALL[1::2])
    for row in found:  # each case is the solve of its spec, as `popocp solve --set ...` would run it
        alone = popocp.solve(base.with_settings({"epsilon": row["epsilon"], "parameters.k2": row["parameters.k2"]}))
        assert (row["J"], row["J_fine"], row["iterations"]) == (alone.J, alone.J_fine, alone.iterations)
        assert row["status"] == alone.status and row["success"] is True
        summary = json.loads((tmp_path / "product" / row["directory"] / "summary.json").read_text())
        assert summary["spec_sha256"] == alone.problem.sha256
    header = (tmp_path / "product" / "sweep.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["epsilon", "parameters.k2", "case"] and "switches.u1" in header
    assert (tmp_path / "product" / "sweep.png").stat().st_size > 0

    code, out, _ = sweep_cli(capsys, *two_keys, "--zip", "--workers", 1, "-o", tmp_path / "zip")
    assert code == 0, out
    zipped = rows(tmp_path / "zip")
    assert [(r["epsilon"], r["parameters.k2"]) for r in zipped] == [(1e-4, 0.2), (1e-2, 0.3)]
    assert numbers(zipped[0]) == numbers(found[0]) and numbers(zipped[1]) == numbers(found[3])  # same id, same numbers
    assert zipped[0]["id"] == found[0]["id"]


#: Three starts per case: the spec's guess, a random one, and (from the better) two shifted ones.
SEVERAL_STARTS = ("--set", "multistart.shifts=[-3, 3]", "--set", "multistart.random=1")


def starts_of(directory: Path, row: dict) -> list[tuple]:
    summary = json.loads((directory / row["directory"] / "summary.json").read_text())
    return [(s["label"], s["J"], s["J_eps"], s["status"], s["iterations"]) for s in summary["starts"]]


def test_on_two_workers_the_starts_of_a_case_are_tasks_of_their_own_with_the_numbers_of_one_process(capsys, tmp_path):
    arguments = (*SEVERAL_STARTS, "--vary", "epsilon=1e-4,1e-2")
    code, out, _ = sweep_cli(capsys, *arguments, "--workers", 2, "-o", tmp_path / "split")
    assert code == 0, out
    code, out, _ = sweep_cli(capsys, *arguments, "--workers", 1, "-o", tmp_path / "serial")
    assert code == 0, out
    split, serial = rows(tmp_path / "split"), rows(tmp_path / "serial")
    assert [numbers(r) for r in split] == [numbers(r) for r in serial]
    for a, b in zip(split, serial):
        assert starts_of(tmp_path / "split", a) == starts_of(tmp_path / "serial", b)
        assert len(starts_of(tmp_path / "split", a)) == 4
        controls = "controls.csv"
        assert (tmp_path / "split" / a["directory"] / controls).read_bytes() == (
            tmp_path / "serial" / b["directory"] / controls
        ).read_bytes()
        assert a["wall_time_s"] > 0


def test_a_case_plan_run_in_this_process_gives_the_result_of_solve():
    """The tasks of a split case (first guesses, shifted guesses, the Result) rebuild what solve() makes."""
    from popocp.optimize.solve import first_guesses
    from popocp.studies.executor import Executor
    from popocp.studies.tasks import CaseOutcome, CasePlan

    problem = popocp.load(PAPER_SPEC, [*SMALL[1::2], *SEVERAL_STARTS[1::2]])
    task = {"data": problem.data, "source": problem.source, "method": "direct", "robots": 0, "seed": None}
    plan = CasePlan(problem, {**task, "figures": False}, first_guesses(problem))
    outcomes, submitted = [], 0
    with Executor(workers=1) as executor, executor.queue(1) as queue:
        slots = {}
        for slot, (function, argument) in plan.tasks():
            slots[queue.submit(function, argument)] = slot
        for number, value in queue:
            more, outcome = plan.take(slots.pop(number), value)
            for slot, (function, argument) in more:
                slots[queue.submit(function, argument)] = slot
            submitted += len(more)
            outcomes += [outcome] if outcome is not None else []
    assert submitted == 2 + 1  # two shifted starts once the first two are in, then the Result
    (outcome,) = outcomes
    assert isinstance(outcome, CaseOutcome)
    alone = popocp.solve(problem)
    summary = json.loads(outcome.files["summary.json"])
    assert [(s["label"], s["J_eps"]) for s in summary["starts"]] == [(s.label, s.J_eps) for s in alone.starts]
    assert (summary["J"], summary["J_fine"]) == (alone.J, alone.J_fine)
    assert summary["winning_start"] == alone.starts[alone.winner].label


def started_and_slept(seconds: float) -> float:
    """A task for the queue tests: when it started (wall clock), after sleeping ``seconds``."""
    started = time.time()
    time.sleep(seconds)
    return started


def test_a_task_queue_in_this_process_runs_the_highest_priority_first_and_drops_what_is_cancelled():
    from popocp.studies.executor import Executor

    order = []
    with Executor(workers=1) as executor, executor.queue(1) as queue:
        first, second, third = (queue.submit(abs, -k) for k in (1, 2, 3))
        queue.cancel([third])
        for number, value in queue:
            order.append(value)
            if number == first:
                queue.submit(abs, -10, priority=1)  # submitted later, runs before `second`
    assert order == [1, 10, 2] and second == 1


def test_on_a_cluster_a_later_stage_of_higher_priority_overtakes_the_waiting_tasks(cluster):
    """Without priorities Dask runs tasks in the order they came: a case's later starts would wait for every
    other case's first ones, and no case would end until the sweep nearly had."""
    from popocp.studies.executor import Executor

    with Executor(scheduler=cluster.scheduler_address) as executor, executor.queue(1) as queue:
        waiting = [queue.submit(started_and_slept, 0.3) for _ in range(12)]  # on two workers: 6 rounds of 0.3 s
        started: dict[int, float] = {}
        later = None
        for number, value in queue:
            started[number] = value
            if later is None:
                later = queue.submit(started_and_slept, 0.0, priority=1)
    assert started[later] < min(started[number] for number in waiting[-4:])  # it waits a round at most


def test_a_task_queue_left_early_cancels_what_is_still_pending_on_the_cluster(cluster):
    from popocp.studies.executor import Executor

    with Executor(scheduler=cluster.scheduler_address) as executor:
        with executor.queue(1) as queue:
            numbers = [queue.submit(started_and_slept, 1.0) for _ in range(6)]
            queue.cancel(numbers[1:3])
            number, _ = next(iter(queue))
        assert number not in numbers[1:3]
        client = distributed.Client(cluster.scheduler_address)
        try:
            deadline = time.monotonic() + 30
            while client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)) and (
                time.monotonic() < deadline
            ):
                time.sleep(0.05)
            assert client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)) == 0
        finally:
            client.close()


# --- robust like a batch system ------------------------------------------------------------------------------


@pytest.mark.parametrize("starts", [(), SEVERAL_STARTS], ids=["one start", "several starts"])
def test_a_failing_case_is_a_row_with_its_message_and_the_exit_code_is_1(capsys, tmp_path, starts):
    variation = "solver.ipopt={max_iter: 200},{bogus_option: 1},{max_iter: 1}"
    code, out, _ = sweep_cli(capsys, *starts, "--vary", variation, "--workers", 2, "-o", tmp_path)
    assert code == 1
    good, bad, rejected = rows(tmp_path)
    assert good["status"] == "Solve_Succeeded" and good["success"] and (tmp_path / good["directory"]).is_dir()
    assert (
        bad["status"] == "error"
        and bad["success"] is False
        and "solver.ipopt.bogus_option: Ipopt has no such option" in bad["message"]
    )
    assert PAPER_SPEC.name in bad["message"]  # on a worker as in one process: the option came from the spec
    assert not (tmp_path / bad["directory"]).exists()
    assert rejected["status"] == "Maximum_Iterations_Exceeded" and rejected["success"] is False  # not converged
    assert (tmp_path / rejected["directory"] / "summary.json").exists()  # but a result, with its files
    assert "2 of 3 cases failed or did not converge" in out
    assert json.loads((tmp_path / "sweep.json").read_text())["status"] == "complete"


def test_the_tables_are_rewritten_at_most_once_a_second_and_always_when_asked(tmp_path):
    """A sweep of many cases writes its tables at a bounded rate (each write holds every row), not per case."""
    from popocp.studies import sweep as sweep_module

    problem = popocp.load(PAPER_SPEC, SMALL[1::2])
    study = sweep_module.prepare(problem, ["epsilon=1e-3,1e-2"], figures=False)
    study.rows = {case.index: study.pending_row(case) for case in study.cases}
    now = [100.0]
    tables = sweep_module._Tables(study, tmp_path, clock=lambda: now[0])
    table = tmp_path / "sweep.json"
    tables.write()
    assert table.exists()
    table.unlink()
    now[0] += 0.5
    tables.write_soon()  # within the second: not written
    assert not table.exists()
    now[0] += 0.6
    tables.write_soon()  # the second is over
    assert table.exists() and (tmp_path / "sweep.csv").exists()
    table.unlink()
    now[0] += 0.1
    tables.write()  # at an interruption and at the end: always
    assert table.exists()


def test_a_sweep_ends_with_every_row_written_however_long_the_pause(tmp_path, monkeypatch):
    from popocp.studies import sweep as sweep_module

    monkeypatch.setattr(sweep_module._Tables, "INTERVAL_S", 1e9)  # no write while the cases run
    problem = popocp.load(PAPER_SPEC, SMALL[1::2])
    popocp.sweep(problem, ["epsilon=1e-3:1e-2:3:log"], tmp_path, workers=1, figures=False)
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert summary["status"] == "complete" and summary["complete"]
    assert [r["status"] for r in summary["rows"]] == ["Solve_Succeeded"] * 3
    assert len((tmp_path / "sweep.csv").read_text().splitlines()) == 4


def test_resume_recomputes_nothing_and_only_what_is_missing(capsys, tmp_path):
    arguments = ("--vary", "epsilon=1e-4,1e-3,1e-2", "--robots", 2000, "--workers", 1, "-o", tmp_path)
    assert sweep_cli(capsys, *arguments)[0] == 0
    first, before = rows(tmp_path), stamps(tmp_path)
    code, out, err = sweep_cli(capsys, *arguments)  # without --resume an earlier sweep is refused
    assert code == 2 and "--resume continues it" in err and stamps(tmp_path) == before
    code, out, _ = sweep_cli(capsys, *arguments, "--resume")
    assert code == 0 and "resuming: 3 of 3 cases are done" in out
    assert stamps(tmp_path) == before and [numbers(r) for r in rows(tmp_path)] == [numbers(r) for r in first]
    # a case directory that was lost (or never finished) is the only one run again
    import shutil

    shutil.rmtree(tmp_path / first[1]["directory"])
    code, out, _ = sweep_cli(capsys, *arguments, "--resume")
    assert code == 0 and "resuming: 2 of 3 cases are done" in out
    after = stamps(tmp_path)
    assert {k: v for k, v in after.items() if first[1]["id"] not in k} == {
        k: v for k, v in before.items() if first[1]["id"] not in k
    }
    assert [numbers(r) for r in rows(tmp_path)] == [numbers(r) for r in first]  # and gives the same numbers
    # so is one whose robots' file lacks a value of the row (simulate.json is not among the summary's hashes),
    # whose J_mc was edited by hand (its own hash), or that is another result's (sealed again, by result_sha256)
    simulation_path = tmp_path / first[2]["directory"] / "simulate.json"
    simulation = json.loads(simulation_path.read_text())
    other = json.loads((tmp_path / first[0]["directory"] / "summary.json").read_text())["content_sha256"]
    for damaged, wanted in (
        ('{"J_mc": 123}', "simulate.json: 'ci95' is missing"),
        (json.dumps({**simulation, "J_mc": 123}), "simulate.json: changed after popocp wrote it"),
        (json.dumps(sealed({**simulation, "result_sha256": other})), "simulate.json: result_sha256: is not that of"),
    ):
        simulation_path.write_text(damaged)
        code, out, _ = sweep_cli(capsys, *arguments, "--resume")
        assert code == 0 and "resuming: 2 of 3 cases are done" in out
        assert "case 2 (epsilon=0.01): running it again" in out and wanted in out
        assert [numbers(r) for r in rows(tmp_path)] == [numbers(r) for r in first]


#: The arguments of the two-case sweep that the tests of a damaged directory resume.
TWO_CASES = ("--vary", "epsilon=1e-3,1e-2", "--workers", 1)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished two-case sweep, run once; each test resumes a copy of it."""
    out = tmp_path_factory.mktemp("finished") / "sweep"
    assert main(["sweep", str(PAPER_SPEC), *SMALL, "--no-figures", *map(str, TWO_CASES), "-o", str(out)]) == 0
    return out


def edit_summary(folder: Path, change, seal: bool = True) -> None:
    """Change a case's summary.json, and seal it again unless ``seal`` is False (a plain hand edit)."""
    summary = json.loads((folder / "summary.json").read_text())
    change(summary)
    (folder / "summary.json").write_text(json.dumps(sealed(summary) if seal else summary))


@pytest.mark.parametrize(
    ("damage", "wanted"),
    [
        pytest.param(  # the report: J_fine changed by hand, density.npz lost
            lambda folder: (edit_summary(folder, lambda s: s.update(J_fine=123)), (folder / "density.npz").unlink()),
            "incomplete result directory: density.npz is missing",
            id="tampered-summary-and-missing-file",
        ),
        pytest.param(  # J_fine alone changed by hand: every file still matches, the summary's own hash does not
            lambda folder: edit_summary(folder, lambda s: s.update(J_fine=123), seal=False),
            "summary.json: changed after popocp wrote it: its values do not match its content_sha256",
            id="hand-edited-J_fine",
        ),
        pytest.param(
            lambda folder: edit_summary(folder, lambda s: s["switching_times"].update(u1=[0.5])),
            "summary.json: switching_times: is not that of this case and of its files",
            id="tampered-switching-times",
        ),
        pytest.param(
            lambda folder: (folder / "controls.csv").write_text((folder / "controls.csv").read_text() + "\n"),
            "controls.csv: does not match the hash in summary.json",
            id="changed-file",
        ),
        pytest.param(
            lambda folder: (folder / "spec.yaml").unlink(),
            "incomplete result directory: spec.yaml is missing",
            id="missing-file",
        ),
        pytest.param(
            lambda folder: edit_summary(folder, lambda s: s.pop("J")), "'J' is missing (a required key)", id="no-J"
        ),
        pytest.param(
            lambda folder: edit_summary(folder, lambda s: s.update(switching_times=5)),
            "summary.json: switching_times: is not that of this case",
            id="switching-times-5",
        ),
        pytest.param(
            lambda folder: (folder / "summary.json").write_text('{"popocp_version": '),
            "summary.json: not valid JSON",
            id="summary-not-json",
        ),
    ],
)
def test_resume_runs_again_a_case_whose_directory_is_incomplete_changed_or_corrupt(
    capsys, tmp_path, finished, damage, wanted
):
    out = tmp_path / "sweep"
    shutil.copytree(finished, out)
    first = rows(out)
    damaged, kept = (out / first[1]["directory"], out / first[0]["directory"])
    damage(damaged)
    before = stamps(out)
    code, stdout, err = sweep_cli(capsys, *TWO_CASES, "-o", out, "--resume")
    assert code == 0 and err == ""
    said = [line for line in stdout.splitlines() if "running it again" in line]
    assert len(said) == 1 and said[0].startswith("popocp: case 1 (epsilon=0.01): running it again, its directory is")
    assert str(damaged) in said[0] and wanted in said[0]
    assert "resuming: 1 of 2 cases are done" in stdout
    assert [numbers(r) for r in rows(out)] == [numbers(r) for r in first]  # as the first run, not the damage
    assert {k: v for k, v in stamps(out).items() if k.startswith(str(kept.relative_to(out)))} == {
        k: v for k, v in before.items() if k.startswith(str(kept.relative_to(out)))
    }
    again = popocp.Result.load(damaged)  # a complete result again, with the first run's numbers
    assert (again.J, again.J_fine, again.iterations) == (first[1]["J"], first[1]["J_fine"], first[1]["iterations"])


@pytest.mark.parametrize("link", ["cases", "case-file"])
def test_resume_refuses_a_symbolic_link_inside_the_sweep_and_writes_nothing_through_it(
    capsys, tmp_path, finished, link
):
    out, elsewhere = tmp_path / "sweep", tmp_path / "elsewhere"
    shutil.copytree(finished, out)
    first = rows(out)
    if link == "cases":  # the cases moved elsewhere, one of them lost
        (out / "cases").rename(elsewhere)
        shutil.rmtree(elsewhere / first[1]["id"])
        (out / "cases").symlink_to(elsewhere, target_is_directory=True)
        linked = out / "cases"
    else:  # a file of a case is a link to a file of another case elsewhere
        shutil.copytree(out / "cases", elsewhere)
        linked = out / first[1]["directory"] / "controls.csv"
        linked.unlink()
        linked.symlink_to(elsewhere / first[0]["id"] / "controls.csv")
    outside = {path: path.stat().st_mtime_ns for path in elsewhere.rglob("*")}
    tables = (out / "sweep.json").read_bytes()
    code, stdout, err = sweep_cli(capsys, *TWO_CASES, "-o", out, "--resume")
    assert code == 2 and "resuming" not in stdout and "Traceback" not in err
    message = "cannot write: is a symbolic link inside the output directory, which popocp does not write through"
    assert err.splitlines() == [f"popocp: error: {linked}: {message}; remove it or choose another -o"]
    assert {path: path.stat().st_mtime_ns for path in elsewhere.rglob("*")} == outside
    assert (out / "sweep.json").read_bytes() == tables and not list(out.glob(".*"))


def test_a_bad_value_in_one_case_exits_2_before_anything_runs(capsys, tmp_path):
    out_dir = tmp_path / "never"
    code, out, err = sweep_cli(capsys, "--vary", "discretization.cells=16,24,-3", "-o", out_dir)
    assert code == 2 and out == "" and len(err.splitlines()) == 1
    assert "case 2 (discretization.cells=-3)" in err and "discretization.cells" in err
    assert not out_dir.exists()
    for arguments, reason in (
        (["--vary", "epsilon=1,2", "--workers", 0], "--workers must be from 1"),
        (["--vary", "epsilon=1,2", "--workers", 2, "--scheduler", "tcp://x:1"], "not both"),
        (["--vary", "epsilon=1,1"], "case 1 (epsilon=1) is the same problem as case 0"),
        (["--vary", "nonsense[=3"], "cannot parse setting"),
        (["--vary", "epsilon=1", "--robots", 1], "--robots must be 0 or from 2"),
        (["--vary", "controls[0].max=2,1e300"], "case 1 (controls[0].max=1e+300): controls[0].max: 10 intervals"),
        (["--vary", "transitions[4].rate=1,1e300"], "case 1 (transitions[4].rate=1e+300): transitions[4].rate: "),
    ):
        code, out, err = sweep_cli(capsys, *arguments, "-o", out_dir)
        assert code == 2 and reason in err and len(err.splitlines()) == 1, err
        assert not out_dir.exists()


def test_a_scheduler_that_cannot_be_reached_exits_2_and_leaves_no_running_sweep(capsys, tmp_path):
    """Within Dask's connect timeout, which the user's Dask configuration sets (here 2 s instead of 30 s)."""
    import dask

    out_dir = tmp_path / "unreached"
    start = time.perf_counter()
    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        code, _, err = sweep_cli(capsys, "--vary", "epsilon=1,2", "--scheduler", "tcp://127.0.0.1:1", "-o", out_dir)
    assert time.perf_counter() - start < 20, "the configured timeout was not used"
    assert code == 2 and "cannot reach scheduler tcp://127.0.0.1:1" in err and len(err.splitlines()) == 1, err
    assert not (out_dir / "sweep.json").exists()


def test_without_dask_more_than_one_worker_says_how_to_install_it(tmp_path):
    script = (
        "import sys; sys.modules['distributed'] = None\n"  # as if the extra were not installed
        "from popocp.cli import main\n"
        f"sys.exit(main(['sweep', {str(PAPER_SPEC)!r}, '--vary', 'epsilon=1,2', '--workers', '2', "
        f"'-o', {str(tmp_path / 'x')!r}]))"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2 and "pip install 'popocp[dask]'" in proc.stderr and "Traceback" not in proc.stderr


def test_on_an_existing_scheduler_the_numbers_equal_the_serial_run(capsys, tmp_path, cluster):
    """Seeded work (the robots of each case) gives the same numbers on the cluster as in this process."""
    arguments = ("--vary", "epsilon=1e-3,1e-2", "--vary", "parameters.k1=0.4,0.5", "--robots", 3000, "--seed", 7)
    code, out, _ = sweep_cli(capsys, *arguments, "--scheduler", cluster.scheduler_address, "-o", tmp_path / "remote")
    assert code == 0 and f"scheduler {cluster.scheduler_address}" in out
    assert "MALLOC_TRIM_THRESHOLD_=" in out  # this cluster has Dask's defaults: the user is told
    code, _, _ = sweep_cli(capsys, *arguments, "--workers", 1, "-o", tmp_path / "serial")
    assert code == 0
    remote, serial = rows(tmp_path / "remote"), rows(tmp_path / "serial")
    assert [numbers(r) for r in remote] == [numbers(r) for r in serial]
    assert len({r["J_mc"] for r in serial}) == 4  # each case its own robots: a seed keyed by the case


def test_a_local_cluster_runs_its_workers_without_dask_malloc_trimming_and_profiler_and_preloaded():
    """Dask's MALLOC_TRIM_THRESHOLD_=65536 made a solve 2.3x slower; the local cluster's workers start without it,
    without the profiler, with one thread, and (forked from the fork server) with the solve stack imported.

    In a fresh process: a Dask cluster of Dask's defaults, as the ``cluster`` fixture, sets the variable in the
    process that starts it, and a fork server started after that would inherit it.
    """
    script = (
        "import json, sys\n"
        "import dask\n"
        "from popocp.plotting.figures import PYPLOT\n"
        "from popocp.studies.executor import Executor, WORKER_PRELOAD\n"
        "with Executor(workers=2) as executor:\n"
        "    env = dict(executor.map(__import__('os').getenv, ['MALLOC_TRIM_THRESHOLD_', 'OMP_NUM_THREADS']))\n"
        "    profiling = [v for _, v in executor.map(dask.config.get, ['distributed.worker.profile.enabled'] * 2)]\n"
        "    loaded = [v for _, v in executor.map(lambda name: name in sys.modules, [*WORKER_PRELOAD, PYPLOT])]\n"
        "print(json.dumps([env, profiling, loaded]))\n"
    )
    environment = {k: v for k, v in os.environ.items() if k not in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS")}
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False, env=environment
    )
    assert proc.returncode == 0, proc.stderr
    env, profiling, loaded = json.loads(proc.stdout.splitlines()[-1])
    assert env == {"0": None, "1": "1"}
    assert profiling == [False, False]
    fork_server = "forkserver" in __import__("multiprocessing").get_all_start_methods()
    from popocp.studies.executor import WORKER_PRELOAD

    assert loaded == [fork_server] * (len(WORKER_PRELOAD) + 1)  # and pyplot


def test_a_local_cluster_serves_a_dashboard_only_when_asked_and_then_on_127_0_0_1_only():
    """Dask's default dashboard listens on every interface; a local cluster's is off, or bound to 127.0.0.1.

    The sockets are read from /proc/net/tcp (Linux), since Dask's link names 127.0.0.1 however it is bound.
    The scheduler's HTTP server (its port from ``scheduler_info``) answers ``/status``, the dashboard's page,
    only when the dashboard is asked for; ``/health`` in both cases.
    """
    if not Path("/proc/net/tcp").exists():
        pytest.skip("reads the listening sockets from /proc/net/tcp (Linux)")
    script = (
        "import json, urllib.error, urllib.request\n"
        "from popocp.studies.executor import Executor\n"
        "def answer(port, page):\n"
        "    try:\n"
        "        return urllib.request.urlopen(f'http://127.0.0.1:{port}/{page}', timeout=20).status\n"
        "    except urllib.error.HTTPError as error:\n"
        "        return error.code\n"
        "found = []\n"
        "for dashboard in (False, True):\n"
        "    lines = []\n"
        "    executor = Executor(workers=2, dashboard=dashboard, announce=lines.append)\n"
        "    with executor:\n"
        "        link = executor.dashboard_link\n"
        "        port = executor._client.scheduler_info()['services']['dashboard']\n"
        "        pages = [answer(port, 'status'), answer(port, 'health')]\n"
        "        table = open('/proc/net/tcp').read().splitlines()[1:]\n"
        "        listening = [row.split()[1] for row in table if row.split()[3] == '0A']\n"
        "        values = sorted(v for _, v in executor.map(abs, [-1, -2]))\n"
        "    found.append([link, port, listening, lines, values, pages])\n"
        "print(json.dumps(found))\n"
    )
    environment = {k: v for k, v in os.environ.items() if k != "MALLOC_TRIM_THRESHOLD_"}  # see the test above
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False, env=environment
    )
    assert proc.returncode == 0, proc.stderr
    (off_link, off_port, off_listening, off_lines, off_values, off_pages), on = json.loads(proc.stdout.splitlines()[-1])
    link, port, listening, lines, values, pages = on
    assert off_pages == [404, 200] and pages == [200, 200]  # no dashboard page unless asked; /health always
    assert [a for a in off_listening if int(a.split(":")[1], 16) == off_port] == [f"0100007F:{off_port:04X}"]
    assert off_link is None and off_values == values == [1, 2]
    assert off_lines == ["running on 2 local worker processes"]
    assert link.startswith("http://127.0.0.1:") and lines == [f"running on 2 local worker processes; dashboard {link}"]
    bound = [address for address in listening if int(address.split(":")[1], 16) == port]
    assert bound == [f"0100007F:{port:04X}"]  # 127.0.0.1 only (little-endian hex), not 00000000: every interface
    assert link == f"http://127.0.0.1:{port}/status"


def test_a_dashboard_without_bokeh_is_refused_at_once_and_in_this_process_it_is_a_note(monkeypatch, capsys, tmp_path):
    import importlib.util

    from popocp.studies.executor import Executor

    lines: list[str] = []
    Executor(workers=1, dashboard=True, announce=lines.append)
    assert lines == ["no dashboard: the tasks run in this process (a dashboard is a local cluster's)"]
    code, out, _ = sweep_cli(capsys, "--vary", "epsilon=1e-3", "--workers", 1, "--dashboard", "-o", tmp_path / "one")
    assert code == 0 and "popocp: no dashboard: the tasks run in this process" in out
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "bokeh" else find_spec(name, *a))
    with pytest.raises(SpecError, match=r"^--dashboard: needs bokeh, which is not installed: pip install"):
        Executor(workers=2, dashboard=True)
    code, out, err = sweep_cli(capsys, "--vary", "epsilon=1e-3", "--workers", 2, "--dashboard", "-o", tmp_path / "two")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert err.startswith("popocp: error: --dashboard: needs bokeh")
    assert not (tmp_path / "two").exists()


@pytest.mark.parametrize("starts", [(), SEVERAL_STARTS], ids=["one start", "several starts"])
def test_killing_a_worker_mid_sweep_loses_no_finished_case(tmp_path, cluster, starts):
    problem = popocp.load(PAPER_SPEC, [*SMALL[1::2], *starts[1::2]])
    client = distributed.Client(cluster)
    pids = list(client.run(os.getpid).values())
    killed: dict[str, object] = {}

    def kill_after_the_first_case() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                found = rows(tmp_path)
            except (OSError, ValueError):
                found = []
            done = [r for r in found if r["status"] != "pending"]
            if done:
                killed["snapshot"] = {r["id"]: numbers(r) for r in done}
                killed["files"] = stamps(tmp_path)
                os.kill(pids[0], signal.SIGKILL)  # the nanny starts a new worker; its case runs again
                return
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_after_the_first_case)
    watcher.start()
    study = popocp.sweep(
        problem, ["epsilon=1e-4:1e-1:6:log"], tmp_path, scheduler=cluster.scheduler_address, figures=False
    )
    watcher.join()
    client.close()
    assert "snapshot" in killed
    final = rows(tmp_path)
    assert all(r["status"] == "Solve_Succeeded" for r in final) and len(final) == 6
    assert {r["id"]: numbers(r) for r in final if r["id"] in killed["snapshot"]} == killed["snapshot"]
    files = stamps(tmp_path)
    assert all(files.get(name) == stamp for name, stamp in killed["files"].items())  # finished cases untouched
    assert study.status == "complete"
    for row in final:  # and every case is the same as in one process
        alone = popocp.solve(problem.with_settings({"epsilon": row["epsilon"]}))
        assert row["J_fine"] == alone.J_fine


def a_case_is_done(out: Path) -> bool:
    """Whether the running sweep's ``sweep.json`` shows a finished case (False while it cannot be read)."""
    try:
        return any(r["status"] != "pending" for r in rows(out))
    except (OSError, ValueError):
        return False


def test_ctrl_c_stops_the_sweep_with_exit_130_and_says_interrupted(tmp_path):
    out = tmp_path / "s"
    variation = ["--vary", "epsilon=1e-5:1e-1:40:log", "--workers", "1"]
    proc = start_interruptible(["sweep", str(PAPER_SPEC), *SMALL, "--no-figures", *variation, "-o", str(out)])
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not a_case_is_done(out):
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130 and stderr.splitlines()[-1] == "popocp: interrupted", stderr
    summary = json.loads((out / "sweep.json").read_text())
    assert summary["status"] == "interrupted" and not summary["complete"]
    done = [r for r in summary["rows"] if r["status"] != "pending"]
    assert 1 <= len(done) < 40 and all((out / r["directory"] / "summary.json").exists() for r in done)
    on_disk = {path.name for path in (out / "cases").iterdir() if (path / "summary.json").exists()}
    assert {r["id"] for r in done} <= on_disk and len(on_disk) - len(done) <= 1  # at most the case in flight


def session_processes(session: int) -> list[str]:
    """The command lines of the live processes of this session (Linux's /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[3]) == session and fields[0] != "Z":
                found.append((stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
        except (OSError, IndexError, ValueError):  # it ended while being read
            pass
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the fork server and /proc are Linux's")
@pytest.mark.parametrize("moment", ["while the cluster starts", "while the cases run"])
def test_ctrl_c_at_the_terminal_stops_a_local_cluster_quietly_and_leaves_no_process(tmp_path, moment):
    """The terminal's SIGINT reaches the whole foreground group: popocp, the fork server and the workers.

    Before, the fork server died in its imports and each worker in its event loop, each with a traceback of
    its KeyboardInterrupt, and an interrupt while the cluster started ended in Dask's own traceback at exit.
    """
    out = tmp_path / "s"
    variation = ["--vary", "epsilon=1e-5:1e-1:40:log", "--workers", "2"]
    proc = start_interruptible(
        ["sweep", str(PAPER_SPEC), *SMALL, "--no-figures", *variation, "-o", str(out)], session=True
    )
    try:
        deadline = time.monotonic() + 120
        starting = moment == "while the cluster starts"
        while time.monotonic() < deadline:
            if any("forkserver" in c for c in session_processes(proc.pid)) if starting else a_case_is_done(out):
                break
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
        while session_processes(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = session_processes(proc.pid)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr
    assert stderr.splitlines()[-1] == "popocp: interrupted", stderr
    assert not left, left


def test_the_sweep_figure_shows_each_rows_values_and_switching_times_on_zero_to_t():
    """One key: J, J^ε, J_fine against it, then one panel per control with its switching times on [0, T]."""
    import matplotlib.pyplot as plt

    sweep = prepare(popocp.load(PAPER_SPEC, SMALL[1::2]), ["epsilon=1e-4,1e-2,1e-1"])
    values = [(1.2, 1.1, 1.3, [1.5, 2.0]), (1.0, 0.9, 1.05, [0.5]), (None, None, None, None)]
    for case, (J, J_eps, J_fine, u1) in zip(sweep.cases, values):
        done = J is not None
        sweep.rows[case.index] = {
            **sweep.pending_row(case),
            "status": "Solve_Succeeded" if done else "error",
            "success": done,
            "J": J,
            "J_eps": J_eps,
            "J_fine": J_fine,
            **({"switches.u1": u1, "switches.u2": [], "switches.u3": []} if done else {}),
        }
    figure = sweep.plot()
    top, *panels = figure.axes
    assert [ax.get_ylabel() for ax in panels] == [f"{name}\nswitches [h]" for name in ("u1", "u2", "u3")]
    lines = {line.get_label(): line for line in top.get_lines()}
    assert np.array_equal(lines["J"].get_xdata(), [1e-4, 1e-2, 1e-1])
    np.testing.assert_array_equal(lines["J"].get_ydata(), [1.2, 1.0, np.nan])  # the failed case is left out
    np.testing.assert_array_equal(lines["J^ε"].get_ydata(), [1.1, 0.9, np.nan])
    np.testing.assert_array_equal(lines["J_fine"].get_ydata(), [1.3, 1.05, np.nan])
    assert "1 of 3 cases failed" in top.get_title()
    (switches,) = panels[0].get_lines()
    assert list(zip(switches.get_xdata(), switches.get_ydata())) == [(1e-4, 1.5), (1e-4, 2.0), (1e-2, 0.5)]
    assert all(ax.get_ylim() == (0.0, 3.0) for ax in panels)  # the horizon T = 3 h
    assert [t.get_text() for t in panels[1].texts] == ["no switch"] and not panels[0].texts
    assert panels[-1].get_xscale() == "log"
    plt.close(figure)


def test_the_sweep_figure_keeps_slanted_names_inside_and_has_no_switch_panels_for_a_stationary_design():
    import matplotlib.pyplot as plt

    schemes = prepare(popocp.load(PAPER_SPEC, SMALL[1::2]), ["discretization.scheme=upwind1,upwind3,upwind5"])
    failed = prepare(popocp.load(PAPER_SPEC, SMALL[1::2]), ["epsilon=1e-3,1e-2"])
    stationary = prepare(popocp.load(ROOT / "problems" / "stationary_coverage.yaml"), ["epsilon=1e-3,1e-2"])
    for sweep, good in ((schemes, True), (failed, False), (stationary, True)):
        for case in sweep.cases:
            sweep.rows[case.index] = {
                **sweep.pending_row(case),
                **(
                    {"status": "Solve_Succeeded", "success": True, "J": 1.0, "J_eps": 1.0, "J_fine": 1.0}
                    if good
                    else {"status": "error", "success": False, "message": "ValueError: broken"}
                ),
                **{f"switches.{name}": [] for name in sweep.control_names},
            }
    figure = schemes.plot()
    figure.canvas.draw()
    renderer = figure.canvas.get_renderer()
    bottom = figure.axes[-1]
    texts = [bottom.xaxis.label, *bottom.get_xticklabels()]
    assert [t.get_text() for t in texts] == ["discretization.scheme", "upwind1", "upwind3", "upwind5"]
    assert all(t.get_window_extent(renderer).y0 >= 0 for t in texts)  # inside the figure, not cut off below it
    plt.close(figure)
    figure = failed.plot()
    assert "2 of 2 cases failed" in figure.axes[0].get_title()
    assert not any(ax.texts for ax in figure.axes)  # "no switch" would claim what was not computed
    plt.close(figure)
    figure = stationary.plot()
    assert len(figure.axes) == 1  # J only: a stationary design has no switching times
    plt.close(figure)


def test_the_python_api_refuses_arguments_of_the_wrong_kind_before_anything_is_written(tmp_path):
    problem = popocp.load(PAPER_SPEC, SMALL[1::2])
    for call, message in (
        (lambda: popocp.sweep(problem, [5], tmp_path / "x"), "give a list of KEY=VALUES strings"),
        (lambda: popocp.sweep(problem, "epsilon=1,2", tmp_path / "x"), "give a list of KEY=VALUES strings"),
        (lambda: popocp.sweep(str(PAPER_SPEC), ["epsilon=1,2"], tmp_path / "x"), "must be a Problem"),
        (lambda: popocp.sweep(problem, ["epsilon=1,2"], tmp_path / "x", robots=2.5), "--robots must be a whole"),
        (lambda: popocp.sweep(problem, ["epsilon=1,2"], ""), "the output directory name is empty"),
    ):
        with pytest.raises(SpecError, match=message):
            call()
    assert not (tmp_path / "x").exists()


def test_robots_of_a_sweep_that_need_a_time_step_are_refused_with_what_to_do(capsys, tmp_path):
    """A sweep has no --dt: the message said to give --dt."""
    spec = ROOT / "problems" / "arena_walls.yaml"
    arguments = ["sweep", str(spec), "--set", "discretization.cells=8", "--set", "intervals=4", "--robots", "100"]
    code = main([*arguments, "--workers", "1", "--vary", "epsilon=1e-3,1e-2", "-o", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "which a sweep does not take; run popocp simulate --dt" in err[0]
    assert not (tmp_path / "x").exists()
