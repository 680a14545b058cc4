"""Closed loop on Dask: replicas on worker processes give the serial numbers bit for bit; bad --workers is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from popocp.cli import main
from popocp.control.receding_horizon import _on_executor
from popocp.studies.executor import Executor, dask_available

from .conftest import PAPER_SPEC, two_state_problem


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    """A tiny two-state spec on disk, with a closed_loop section: few robots, 4 replicas, failures."""
    data = dict(two_state_problem(cells=20, intervals=10).data)
    data["closed_loop"] = {
        "robots": 1500,
        "replicas": 4,
        "seed": 3,
        "replan_every": 3,
        "disturbances": {"failure_rate": 0.2},
    }
    path = tmp_path_factory.mktemp("spec") / "two_state.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.skipif(not dask_available(), reason="needs dask[distributed]")
def test_two_workers_give_the_serial_numbers_bit_for_bit(spec, tmp_path, capsys):
    """The replicas run on a LocalCluster of 2 processes, in any order; closed_loop.json is the serial one's."""
    summaries, schedules = {}, {}
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        code = main(
            [
                "closed-loop",
                str(spec),
                "--method",
                "indirect",
                "--estimate",
                "--workers",
                workers,
                "--dashboard",
                "--no-figures",
                "-o",
                str(out),
            ]
        )
        assert code == 0
        summaries[workers] = json.loads((out / "closed_loop.json").read_text())
        schedules[workers] = (out / "controls_closed_loop.csv").read_bytes()
    out = capsys.readouterr().out
    assert "popocp: no dashboard: the tasks run in this process" in out  # --workers 1
    assert "popocp: running on 2 local worker processes; dashboard http://127.0.0.1:" in out
    serial, parallel = summaries["1"], summaries["2"]
    for policy in ("open_loop", "closed_loop", "closed_loop_estimated"):
        assert len(serial[policy]["J"]) == 4
        assert parallel[policy]["J"] == serial[policy]["J"]  # exact floats, replica by replica
        assert parallel[policy]["J_ci95"] == serial[policy]["J_ci95"]
    assert (
        parallel["closed_loop_estimated"]["speed_scale_replica_0"]
        == serial["closed_loop_estimated"]["speed_scale_replica_0"]
    )
    assert parallel["replans"] == serial["replans"] == 2 * 4 * 3  # 2 policies × 4 replicas × re-plans at k = 3, 6, 9
    assert schedules["2"] == schedules["1"]  # replica 0's broadcasts
    assert len(set(serial["open_loop"]["J"])) == 4  # the replicas differ: their order is tested
    assert not np.array_equal(serial["closed_loop"]["J"], serial["open_loop"]["J"])


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--workers", "0"], "--workers must be from 1 to"),
        (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "not both"),
        (["--scheduler", " "], "the address is empty"),
    ],
)
def test_bad_workers_exit_2_with_one_line(tmp_path, capsys, arguments, message):
    assert main(["closed-loop", str(PAPER_SPEC), *arguments, "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("popocp: error: ") and message in err[0]
    assert not (tmp_path / "x").exists()


def test_a_replica_that_raises_is_an_error_naming_it():
    """A failed task is not a missing row: the study stops with the replica's number and what it raised."""
    bad = {"data": {"name": "broken"}, "source": "broken.yaml"}
    with pytest.raises(RuntimeError, match=r"replica 1 of 1 failed on a worker: SpecError"):
        _on_executor(Executor(workers=1), [bad], None)
