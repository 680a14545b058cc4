"""The platoon's two stages, its scenarios and the ``popocp platoon`` verb (issue 9)."""

from __future__ import annotations

import csv
import errno
import hashlib
import json
import math
import multiprocessing
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml

import popocp
from popocp import SpecError, cli
from popocp.io import write_error
from popocp.platoon.scenario import Combination, build_scenario, load
from popocp.platoon.simulate import references, simulate
from popocp.platoon.vehicles import Holonomic, Kanayama, LookAhead, track

from .conftest import snapshot

ROOT = Path(__file__).resolve().parents[1]
PATH = ROOT / "problems" / "platoon_path.yaml"
SINGULARITY = ROOT / "problems" / "platoon_singularity.yaml"
CONFLICT = ROOT / "problems" / "platoon_conflict.yaml"
SHORT = ("duration=6", "snapshots=[0, 3, 6]")
#: A quick run of the conflict scenario, without figures.
QUICK = ["platoon", str(CONFLICT), "--set=duration=2", "--no-figures", "-o", "out"]


def _digest(scenario_file: str, settings: tuple[str, ...], vehicle: int) -> tuple[int, str, str]:
    """Vehicle ``vehicle``'s on-board copy of stage 1: from the scenario file alone, in its own process."""
    refs = references(load(scenario_file, settings))
    whole = hashlib.sha256(refs.position.tobytes() + refs.velocity.tobytes()).hexdigest()
    own = hashlib.sha256(b"".join(a.tobytes() for a in refs.vehicle(vehicle))).hexdigest()
    return vehicle, whole, own


def test_stage1_copies_agree_bitwise():
    """Every vehicle's copy of stage 1, each run in a fresh process, yields the same bits as a central run."""
    scenario = load(PATH, SHORT)
    central = references(scenario)
    expected = hashlib.sha256(central.position.tobytes() + central.velocity.tobytes()).hexdigest()
    n = scenario.vehicles.count
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as pool:
        copies = list(pool.map(_digest, [str(PATH)] * n, [SHORT] * n, range(n)))
    assert [whole for _, whole, _ in copies] == [expected] * n
    for vehicle, _, own in copies:
        position, velocity = central.vehicle(vehicle)
        assert own == hashlib.sha256(position.tobytes() + velocity.tobytes()).hexdigest()


def test_stage1_never_reads_the_vehicles():
    """Changing the vehicles' controller changes where they go, not one bit of the references."""
    scenario = load(PATH, SHORT)
    sluggish = scenario.with_settings(["tracking.gain=0.2", "tracking.lookahead=0.5"])
    first, second = simulate(scenario), simulate(sluggish)
    assert not np.allclose(first.positions, second.positions)
    assert first.references.position.tobytes() == second.references.position.tobytes()
    assert first.references.velocity.tobytes() == second.references.velocity.tobytes()


def _circle(speed: float, radius: float = 2.0, duration: float = 30.0, dt: float = 0.01):
    """A circular reference at constant ``speed``: times, positions, velocities."""
    t = np.arange(round(duration / dt) + 1) * dt
    rate = speed / radius
    position = radius * np.column_stack([np.cos(rate * t), np.sin(rate * t)])
    velocity = speed * np.column_stack([-np.sin(rate * t), np.cos(rate * t)])
    return t, position, velocity


CONTROLLERS = {
    "holonomic": (Holonomic(gain=1.5, max_speed=1.0), np.array([2.5, -0.5])),
    "lookahead": (LookAhead(1.0, 1.5, gain=1.5, distance=0.2), np.array([2.5, -0.5, 0.0])),
    "kanayama": (Kanayama(1.0, 1.5, kx=1.0, ky=4.0, ktheta=2.0), np.array([2.5, -0.5, 0.0])),
}


@pytest.mark.parametrize("name", CONTROLLERS)
def test_tracker_converges_to_a_moving_reference_within_its_limits(name):
    controller, initial = CONTROLLERS[name]
    t, position, velocity = _circle(speed=0.6)
    run = track(controller, initial, t, position, velocity)
    assert run.error[0] > 0.4
    assert np.max(run.error[t > 20]) < 1e-3
    _assert_within_limits(controller, run.command)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_tracker_saturates_a_reference_faster_than_its_limits(name):
    controller, initial = CONTROLLERS[name]
    t, position, velocity = _circle(speed=3.0, duration=5.0)
    run = track(controller, initial, t, position, velocity)
    _assert_within_limits(controller, run.command)
    assert np.max(run.speed) == pytest.approx(controller.max_speed)
    assert np.max(run.error) > 1.0  # it cannot keep up


def _assert_within_limits(controller, command: np.ndarray) -> None:
    tolerance = 1e-12
    if isinstance(controller, Holonomic):
        assert np.all(np.hypot(*command.T) <= controller.max_speed + tolerance)
    else:
        assert np.all(np.abs(command[:, 0]) <= controller.max_speed + tolerance)
        assert np.all(np.abs(command[:, 1]) <= controller.max_turn_rate + tolerance)


def test_damped_solution_stays_bounded_where_the_undamped_one_blows_up():
    """Vehicles on a line, an obstacle against the barycenter motion: undamped inverses blow up, damped do not."""
    scenario = load(SINGULARITY, ["duration=8"])
    limit = scenario.vehicles.max_speed
    for form in ("nakamura", "singularity_robust"):
        undamped = references(scenario, Combination(form, "pinv", 0.0, 0.1))
        assert np.max(undamped.speed) > 1e3 * limit
        for method in ("dls", "filtered"):
            damped = references(scenario, Combination(form, method, 0.1, 0.1))
            assert damped.diverged_at is None and np.all(np.isfinite(damped.position))
            assert np.max(damped.speed) < 10 * limit
            # nearly singular once nudged off the line (the exact zero row at the start is not inverted, not logged)
            assert np.nanmin(damped.sigma_min[:, damped.names.index("variance")]) < 1e-3
            assert np.max(damped.damping) == pytest.approx(0.1)


def test_conflicting_tasks_blow_up_the_classic_form_only():
    """Full-rank tasks in conflict (an algorithmic singularity): (J2 N1)^+ blows up, J2^+ does not."""
    scenario = load(CONFLICT, ["duration=12"])
    limit = scenario.vehicles.max_speed
    speed = {
        (form, method): np.max(references(scenario, Combination(form, method, 0.1, 0.1)).speed)
        for form in ("nakamura", "singularity_robust")
        for method in ("pinv", "dls", "filtered")
    }
    assert speed["nakamura", "pinv"] > 1e4 * speed["singularity_robust", "pinv"]
    assert speed["singularity_robust", "pinv"] < limit
    for form in ("nakamura", "singularity_robust"):
        for method in ("dls", "filtered"):
            assert speed[form, method] < 5 * limit
    run = simulate(scenario)
    assert run.collisions() == 0 and np.min(run.obstacle_margin()) > 0.2


def test_levels_follow_the_default_priorities():
    scenario = load(PATH)
    assert [entry.name for entry in scenario.levels] == [
        "obstacle[0]",
        "obstacle[1]",
        "vehicles",
        "barycenter",
        "variance",
    ]
    data = yaml.safe_load(PATH.read_text())
    data["tasks"][3]["priority"] = 1  # variance before everything else; ties keep the listed order
    assert [entry.name for entry in build_scenario(data).levels][:2] == ["obstacle[0]", "obstacle[1]"]
    assert [entry.name for entry in build_scenario(data).levels][3] == "variance"


@pytest.mark.parametrize(
    "change, where, message",
    [
        (lambda d: d["vehicles"].update(max_sped=1.0), "vehicles.max_sped", "unknown key 'max_sped'"),
        (lambda d: d["combination"].update(form="classic"), "combination.form", "unknown form 'classic'"),
        (lambda d: d["vehicles"].update(headings=[0.0]), "vehicles.headings", "one heading per vehicle"),
        (lambda d: d["tasks"][2]["path"]["waypoints"][2].update(t=1), "tasks[2].path.waypoints[2].t", "must increase"),
        (
            lambda d: d["tracking"].update(controller="proportional"),
            "tracking.controller",
            "not a controller for unicycle",
        ),
        (lambda d: d.update(dt=0.03), "dt", "whole number of steps"),
    ],
)
def test_bad_scenarios_name_the_key(change, where, message):
    data = yaml.safe_load(PATH.read_text())
    change(data)
    with pytest.raises(SpecError) as error:
        build_scenario(data, "s.yaml")
    assert error.value.path == where and message in error.value.reason


@pytest.fixture
def in_tmp(monkeypatch, tmp_path):
    """main() replaces warnings.showwarning; undo it. Run in tmp_path with a headless backend."""
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)
    return tmp_path


FIGURES = (
    "trajectories.png",
    "task_errors.png",
    "distances.png",
    "conditioning.png",
    "speeds.png",
    "tracking.png",
    "animation.gif",
)


@pytest.mark.parametrize(
    "scenario, settings",
    [(PATH, ("duration=10", "snapshots=[0, 5, 10]", "frames=10")), (SINGULARITY, ("duration=8", "frames=10"))],
)
def test_cli_writes_every_output(in_tmp, capsys, scenario, settings):
    from PIL import Image

    argv = ["platoon", str(scenario), "-o", "out"] + [f"--set={s}" for s in settings]
    assert cli.main(argv) == 0
    out = in_tmp / "out"
    summary = json.loads((out / "platoon.json").read_text())
    loaded = load(scenario, settings)
    assert [row["combination"] for row in summary["runs"]] == [c.label for c in loaded.combinations]
    assert summary["levels"] == [entry.name for entry in loaded.levels]
    for name in (*FIGURES, "summary.csv", "summary.md"):
        assert (out / name).stat().st_size > 0, name
    assert Image.open(out / "animation.gif").n_frames == 10
    with open(out / "summary.csv") as handle:
        assert len(list(csv.DictReader(handle))) == len(loaded.combinations)
    for combination in loaded.combinations:
        with open(out / f"log-{combination.slug}.csv") as handle:
            rows = list(csv.DictReader(handle))
        run = np.load(out / f"run-{combination.slug}.npz")
        assert len(rows) == len(run["t"]) and len(run["t"]) <= loaded.steps + 1
        for entry in loaded.levels:
            assert {f"sigma_min:{entry.name}", f"damping:{entry.name}"} <= set(rows[0])
    hashes = {name: hashlib.sha256(data).hexdigest() for name, data in snapshot(out).items()}
    assert summary["files"] == {name: digest for name, digest in hashes.items() if name != "platoon.json"}
    assert sorted(p.name for p in in_tmp.iterdir()) == ["out"]  # no staging directory left
    table = capsys.readouterr().out
    assert "| combination |" in table and "written to out" in table
    if scenario == SINGULARITY:
        diverged = {row["combination"]: row["diverged_at"] for row in summary["runs"]}
        assert diverged["nakamura/pinv"] is not None and diverged[loaded.combination.label] is None
        assert all(math.isfinite(row["peak_reference_speed"]) for row in summary["runs"] if row["diverged_at"] is None)


def test_cli_bad_scenario_key_exits_2_with_one_line(in_tmp, capsys):
    bad = in_tmp / "bad.yaml"
    bad.write_text(PATH.read_text().replace("max_speed: 1.2", "max_sped: 1.2"))
    line = next(n for n, text in enumerate(bad.read_text().splitlines(), 1) if "max_sped" in text)
    assert cli.main(["platoon", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"popocp: error: {bad}:{line}: vehicles.max_sped: unknown key 'max_sped'")
    assert not (in_tmp / "runs").exists()


def test_avoidance_width_reaches_the_task():
    default = load(PATH)
    changed = load(PATH, ["tasks[0].width=0.2", "tasks[1].width=0.9"])
    widths = {entry.name: entry.task.width for entry in changed.levels if entry.avoidance}
    assert widths == {"obstacle[0]": 0.2, "obstacle[1]": 0.2, "vehicles": 0.9}
    assert all(entry.task.width == 0.5 for entry in default.levels if entry.avoidance)


@pytest.mark.parametrize("method", ["pinv", "dls"])
def test_threshold_zero_is_accepted_where_it_is_ignored(method):
    scenario = load(
        SINGULARITY,
        ["duration=0.2", f"combination.method={method}", "combination.threshold=0", "compare=[{form: nakamura}]"],
    )
    assert [c.threshold for c in scenario.combinations] == [0.0, 0.0]
    assert references(scenario).diverged_at is None


def test_inherited_bad_threshold_blames_the_key_written(in_tmp, capsys):
    with pytest.raises(SpecError) as error:
        load(SINGULARITY, ["combination.method=pinv", "combination.threshold=0"])  # compare[2] is filtered
    assert error.value.path == "combination.threshold" and "compare[2]" in error.value.reason
    with pytest.raises(SpecError) as error:
        load(SINGULARITY, ["compare[2].threshold=0"])
    assert error.value.path == "compare[2].threshold"
    assert (
        cli.main(["platoon", str(SINGULARITY), "--set=combination.method=pinv", "--set=combination.threshold=0"]) == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "combination.threshold" in err


def test_snapshots_after_the_end_are_dropped_with_a_note(in_tmp, capsys):
    scenario = load(PATH, ["duration=5"])
    assert scenario.snapshots == (0.0,) and "10, 20, 28, 40" in scenario.notes[0]
    assert load(PATH).notes == ()
    argv = ["platoon", str(PATH), "--set=duration=5", "--no-compare", "--no-animation", "-o", "out"]
    assert cli.main(argv) == 0
    assert "dropped" in (in_tmp / "out" / "summary.md").read_text()
    assert json.loads((in_tmp / "out" / "platoon.json").read_text())["notes"] == list(scenario.notes)
    assert "note: snapshots after the end" in capsys.readouterr().out


def test_a_rerun_replaces_the_whole_directory(in_tmp):
    """With fewer combinations the second time, the first run's logs do not stay behind."""
    assert cli.main(QUICK) == 0
    assert len(list((in_tmp / "out").glob("log-*.csv"))) == len(load(CONFLICT).combinations) > 1
    assert cli.main([*QUICK, "--no-compare"]) == 0
    slug = load(CONFLICT).combination.slug
    wanted = [f"log-{slug}.csv", "platoon.json", f"run-{slug}.npz", "summary.csv", "summary.md"]
    assert sorted(p.name for p in (in_tmp / "out").iterdir()) == wanted
    assert len(json.loads((in_tmp / "out" / "platoon.json").read_text())["runs"]) == 1


def test_a_result_directory_is_refused_before_any_run(in_tmp, capsys):
    paper = ROOT / "problems" / "milutinovic_lima_2006.yaml"
    problem = popocp.load(paper, ["discretization.cells=16", "intervals=10", "multistart.shifts=[]"])
    solved = popocp.solve(problem, "direct")
    saved = solved.save(in_tmp / "out", figures=False)
    before = snapshot(saved)
    assert cli.main(QUICK) == 2
    captured = capsys.readouterr()
    assert "popocp: platoon" not in captured.out and captured.err.count("\n") == 1
    assert "a popocp result (summary.json), not a platoon run (platoon.json), is in the way" in captured.err
    assert snapshot(saved) == before and popocp.Result.load(saved).J == solved.J


@pytest.mark.parametrize(
    ("error", "code"),
    [(write_error(Path("run.npz"), OSError(errno.ENOSPC, "No space left on device")), 2), (KeyboardInterrupt(), 130)],
    ids=["disk full", "ctrl-c"],
)
def test_a_run_that_fails_while_writing_leaves_the_old_directory_as_it_was(in_tmp, monkeypatch, error, code):
    assert cli.main([*QUICK, "--no-compare"]) == 0
    before = snapshot(in_tmp / "out")

    def fail(run):
        raise error

    monkeypatch.setattr("popocp.platoon.cli.step_log", fail)  # after summary.csv and summary.md are written
    assert cli.main([*QUICK, "--set=duration=3"]) == code
    assert snapshot(in_tmp / "out") == before and sorted(p.name for p in in_tmp.iterdir()) == ["out"]


#: An absurd stage-2 gain and speed limit: the vehicles' states overflow to NaN within a few steps.
ABSURD = ("duration=2", "tracking.gain=1e200", "vehicles.max_speed=1e200")


def test_a_vehicle_that_blows_up_stops_the_run_in_stage_2():
    """Non-finite vehicle states end the run: it is cut before them, and every number left is finite."""
    scenario = load(PATH, ABSURD)
    assert references(scenario).diverged_at is None  # stage 1 alone is fine
    run = simulate(scenario)
    assert run.diverged_stage == "vehicles" and 0 < run.diverged_at < scenario.duration
    assert len(run.t) == round(run.diverged_at / scenario.dt)  # the samples before the first bad one
    assert len(run.references.position) == len(run.t)
    for tr in run.tracks:
        assert len(tr.state) == len(run.t) and len(tr.command) == len(run.t) - 1
        assert np.all(np.isfinite(tr.state)) and np.all(np.isfinite(tr.error))
    row = run.summary()
    assert row["diverged_at"] == run.diverged_at and row["steady_tracking_error"] is None
    assert simulate(load(PATH, SHORT)).diverged_at is None


def test_cli_exits_1_with_one_line_and_finite_files_when_a_vehicle_blows_up(in_tmp, capsys):
    argv = ["platoon", str(PATH), "--no-compare", "--no-animation", "-o", "out", *(f"--set={s}" for s in ABSURD)]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "diverged" in line]
    assert len(lines) == 1 and "stage 2" in lines[0] and "Traceback" not in err
    out = in_tmp / "out"
    run = np.load(next(out.glob("run-*.npz")))
    for name in ("vehicle_state", "vehicle_command", "tracking_error", "reference_position"):
        assert np.all(np.isfinite(run[name])), name
    for name in FIGURES[:-1]:
        assert (out / name).stat().st_size > 0, name
    row = json.loads((out / "platoon.json").read_text())["runs"][0]
    assert row["diverged_stage"] == "vehicles" and row["diverged_at"] == pytest.approx(run["t"][-1] + 0.02)


def test_vehicle_avoidance_of_too_many_vehicles_is_refused_at_load(in_tmp, capsys):
    """The pairwise Jacobian of 293 vehicles exceeds MAX_AVOIDANCE_JACOBIAN; 292 is the largest allowed."""
    data = yaml.safe_load(PATH.read_text())
    data["tasks"] = [task for task in data["tasks"] if task["kind"] in ("vehicle_avoidance", "barycenter")]
    data["vehicles"]["positions"] = [[float(i), 0.0] for i in range(292)]
    for key in ("headings", "count"):
        data["vehicles"].pop(key, None)
    assert build_scenario(data).vehicles.count == 292
    data["vehicles"]["positions"].append([292.0, 0.0])
    with pytest.raises(SpecError) as error:
        build_scenario(data, "s.yaml")
    assert error.value.path == "tasks[0].kind" and "42,778 × 586 Jacobian" in error.value.reason
    big = in_tmp / "big.yaml"
    data["vehicles"]["positions"] = [[float(i), 0.0] for i in range(1000)]
    big.write_text(yaml.safe_dump(data))
    assert cli.main(["platoon", str(big), "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("popocp: error: ") and "tasks[0].kind" in err
    assert "above 25,000,000 (the limit)" in err
