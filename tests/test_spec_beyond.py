"""Tests for the spec keys beyond the paper (issue #15): diffusion, boundaries, ``where`` profiles and zones."""

from __future__ import annotations

import copy
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

import popocp
from popocp import SpecError, build_problem, cli
from popocp.io import write_controls_csv
from popocp.model import BOUNDARIES
from popocp.spec import limits
from popocp.spec.expressions import parse_expression
from popocp.spec.problem import ZONE_SAMPLES, _check_zones

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "milutinovic_lima_2006.yaml"
ZONES = ROOT / "problems" / "milutinovic_lima_2006_zones.yaml"
PLANE = ROOT / "problems" / "plane_gather.yaml"
PAPER_DATA = yaml.safe_load(PAPER.read_text())
PLANE_DATA = yaml.safe_load(PLANE.read_text())
TARGET, ELSEWHERE = "1.25 < x < 2.25", "not (1.25 < x < 2.25)"


def paper(**zones: str) -> dict:
    """A fresh copy of the paper spec, with ``zones`` on u3 if given."""
    data = copy.deepcopy(PAPER_DATA)
    if zones:
        data["controls"][2]["zones"] = zones
    return data


def spec_error(data: dict) -> SpecError:
    with pytest.raises(SpecError) as info:
        build_problem(data, "s.yaml")
    assert "\n" not in str(info.value) and str(info.value).startswith("s.yaml: ")
    return info.value


# --------------------------------------------------------------------------- the models of existing specs


@pytest.mark.parametrize("spec", [PAPER, PLANE], ids=lambda p: p.stem)
def test_existing_specs_have_the_papers_model(spec):
    problem = popocp.load(spec)
    model = problem.model
    assert model.diffusions == () and model.boundaries == ()
    assert all(t.profile is None for t in model.transitions) and model.uniform
    assert problem.boundaries == (BOUNDARIES[0],) * problem.dimension
    assert all(s.diffusion is None for s in problem.states)
    assert all(c.base is None and c.zone is None for c in problem.controls)


# --------------------------------------------------------------------------- diffusion


def test_diffusion_a_number_and_an_expression():
    data = paper()
    data["states"][0]["diffusion"] = 0.01
    data["states"][2]["diffusion"] = "0.02 * x"
    problem = build_problem(data, "s.yaml")
    assert problem.states[0].diffusion.text == "0.01" and problem.states[1].diffusion is None
    d_left, d_right, d_stop = problem.model.diffusions
    assert d_right is None
    np.testing.assert_allclose(d_left(np.array([0.0, 3.0])), [0.01, 0.01])
    np.testing.assert_allclose(d_stop(np.array([0.0, 3.0])), [0.0, 0.06])


def test_diffusion_in_the_plane():
    data = copy.deepcopy(PLANE_DATA)
    data["states"][4]["diffusion"] = "0.01 * (x + y)"
    diffusions = build_problem(data, "p.yaml").model.diffusions
    assert diffusions[:4] == (None,) * 4
    np.testing.assert_allclose(diffusions[4](np.array([1.0]), np.array([2.0])), [0.03])


@pytest.mark.parametrize(
    ("value", "wanted"),
    [
        (-0.1, "diffusion must be >= 0 (got -0.1 at x = 0)"),
        ("x - 0.3", "diffusion must be >= 0 (got -0.3 at x = 0)"),
        ("0.1 if x < 4 else -1", "diffusion must be >= 0 (got -1 at x = 4.0039"),
        ("1 / (x - 2.5)", "not finite on the domain"),
        ("log(x - 10)", "not finite on the domain"),
        ("1e300", "above 1e+100 (the limit)"),
        ("d * y", "unknown name 'd'"),
    ],
)
def test_bad_diffusion(value, wanted):
    data = paper()
    data["states"][1]["diffusion"] = value
    error = spec_error(data)
    assert error.path == "states[1].diffusion"
    assert wanted in error.reason


@pytest.mark.parametrize(
    ("value", "wanted"),
    [
        ("x - 2.5", "an initial density must be >= 0 (got -2.5 at x = 0)"),
        (-1, "an initial density must be >= 0 (got -1 at x = 0)"),
    ],
)
def test_a_negative_initial_density_is_refused(value, wanted):
    """It was a warning about the mass, then a solve and a Monte Carlo of densities no robots can have."""
    data = paper()
    data["states"][2]["initial"] = value
    error = spec_error(data)
    assert error.path == "states[2].initial"
    assert wanted in error.reason


def test_diffusion_not_finite_between_the_samples():
    setting = "states[0].diffusion=sqrt(-1) if 2.5 < x < 2.501 else 0.1"
    with pytest.raises(SpecError) as info:
        popocp.load(PAPER, [setting])
    assert info.value.path == "states[0].diffusion"
    assert "cell averages are not finite on the 4096-cell grid" in info.value.reason
    problem = popocp.load(
        PAPER,
        [
            "discretization.cells=100000",
            "discretization.fine_factor=2",
            "states[0].diffusion=sqrt(-1) if 3.00001 < x < 3.00002 else 0",
        ],
    )
    with pytest.raises(SpecError) as info:
        problem.discretize()
    assert info.value.path == "states[0].diffusion"
    assert "cell averages are not finite on the 100000-cell grid" in info.value.reason


# --------------------------------------------------------------------------- boundaries


@pytest.mark.parametrize("kind", BOUNDARIES)
def test_one_boundary_type_for_every_axis(kind):
    data = paper()
    data["domain"]["boundary"] = kind
    problem = build_problem(data, "s.yaml")
    assert problem.boundaries == (kind,)
    assert problem.model.boundaries == (() if kind == "outflow" else (kind,))
    assert problem.model.boundary_types == (kind,)


def test_boundary_per_axis_in_the_plane():
    data = copy.deepcopy(PLANE_DATA)
    data["domain"]["boundary"] = {"y": "periodic"}
    problem = build_problem(data, "p.yaml")
    assert problem.boundaries == ("outflow", "periodic") and problem.model.boundaries == ("outflow", "periodic")
    data["domain"]["boundary"] = {"x": "reflecting", "y": "periodic"}
    assert build_problem(data, "p.yaml").boundaries == ("reflecting", "periodic")
    data["domain"]["boundary"] = {"x": "outflow"}
    assert build_problem(data, "p.yaml").model.boundaries == ()


@pytest.mark.parametrize(
    ("boundary", "where", "wanted"),
    [
        ("wall", "domain.boundary", "unknown boundary type 'wall' (allowed: outflow, reflecting, periodic)"),
        ({"x": "Periodic"}, "domain.boundary.x", "unknown boundary type 'Periodic' (allowed: outflow, reflecting"),
        ({"y": "periodic"}, "domain.boundary.y", "the domain has no y axis"),
        ({"z": "periodic"}, "domain.boundary", "unknown key 'z' (allowed: x, y)"),
        (["periodic"], "domain.boundary", "must be string or object"),
    ],
)
def test_bad_boundary(boundary, where, wanted):
    data = paper()
    data["domain"]["boundary"] = boundary
    error = spec_error(data)
    assert error.path == where
    assert wanted in error.reason


# --------------------------------------------------------------------------- where


def test_where_becomes_a_profile_grouped_by_its_text():
    data = paper()
    for t in (4, 5):
        data["transitions"][t]["where"] = TARGET
    data["transitions"][3]["where"] = "x > 2"
    model = build_problem(data, "s.yaml").model
    assert [t.profile.label if t.profile else None for t in model.transitions] == [
        None,
        None,
        None,
        "(x > 2)",
        f"({TARGET})",
        f"({TARGET})",
    ]
    assert [p.label if p else None for p in model.profiles] == [None, "(x > 2)", f"({TARGET})"]
    np.testing.assert_array_equal(model.transitions[4].profile.function(np.array([1.0, 1.5, 2.25])), [0, 1, 0])
    assert model.switching_matrices[1].shape == (3, 3, 3, 3)  # (C, P, N, N)


def test_where_on_a_constant_rate_and_a_weight():
    data = paper()
    data["transitions"][3].update(rate=0.25, where="x / 5")
    transition = build_problem(data, "s.yaml").transitions[3]
    assert transition.control is None and transition.constant == 0.25
    assert transition.profile.label == "(x / 5)"
    np.testing.assert_allclose(transition.profile.function(np.array([2.5])), [0.5])


@pytest.mark.parametrize(
    ("where", "wanted"),
    [
        ("x - 1", "where must be >= 0 (got -1 at x = 0)"),
        ("-1 if x > 4 else 1", "where must be >= 0 (got -1 at x = 4.0039"),
        ("1 / (x - 2.5)", "not finite on the domain"),
        ("y > 1", "unknown name 'y'"),
    ],
)
def test_bad_where(where, wanted):
    data = paper()
    data["transitions"][4]["where"] = where
    error = spec_error(data)
    assert error.path == "transitions[4].where"
    assert wanted in error.reason


# --------------------------------------------------------------------------- zones


def test_zones_spec_expands_u3():
    problem = popocp.load(ZONES)
    assert problem.control_names == ("u1", "u2", "u3@target", "u3@elsewhere")
    assert [(c.base, c.zone, c.lower, c.upper, c.guess) for c in problem.controls[2:]] == [
        ("u3", "target", 0.0, 2.0, 0.5),
        ("u3", "elsewhere", 0.0, 2.0, 0.5),
    ]
    model = problem.model
    assert model.n_controls == 4 and model.diffusions == () and model.boundaries == ()
    assert [(t.source, t.target, t.control, t.profile.label if t.profile else None) for t in model.transitions][4:] == [
        (0, 2, 2, f"({TARGET})"),
        (0, 2, 3, f"({ELSEWHERE})"),
        (1, 2, 2, f"({TARGET})"),
        (1, 2, 3, f"({ELSEWHERE})"),
    ]
    assert [p.label if p else None for p in model.profiles] == [None, f"({TARGET})", f"({ELSEWHERE})"]
    x = np.array([1.0, 1.5, 2.5])
    np.testing.assert_array_equal(model.profiles[1].function(x), [0, 1, 0])
    np.testing.assert_array_equal(model.profiles[2].function(x), [1, 0, 1])
    np.testing.assert_array_equal(problem.default_guess(), np.full((100, 4), 0.5))


def test_zones_times_where():
    data = paper(target=TARGET, elsewhere=ELSEWHERE)
    data["transitions"][5]["where"] = "x > 2"
    model = build_problem(data, "s.yaml").model
    labels = [t.profile.label for t in model.transitions[4:]]
    assert labels == [f"({TARGET})", f"({ELSEWHERE})", f"({TARGET}) * (x > 2)", f"({ELSEWHERE}) * (x > 2)"]
    x = np.array([1.5, 2.1, 2.5, 3.0])
    np.testing.assert_array_equal(model.transitions[6].profile.function(x), [0, 1, 0, 0])
    np.testing.assert_array_equal(model.transitions[7].profile.function(x), [0, 0, 1, 1])
    assert len(model.profiles) == 5


def test_a_transition_at_the_rate_of_one_zone():
    data = paper(target=TARGET, elsewhere=ELSEWHERE)
    data["transitions"][5]["rate"] = "u3@target"
    problem = build_problem(data, "s.yaml")
    assert [(t.source, t.control, t.profile.label) for t in problem.transitions[4:]] == [
        (0, 2, f"({TARGET})"),
        (0, 3, f"({ELSEWHERE})"),
        (1, 2, f"({TARGET})"),
    ]


def test_a_fuzzy_partition_of_unity_is_accepted():
    problem = build_problem(paper(west="1 - x / 5", east="x / 5"), "s.yaml")
    assert problem.control_names[2:] == ("u3@west", "u3@east")
    np.testing.assert_allclose(problem.transitions[5].profile.function(np.array([1.0])), [0.2])


def test_zones_in_the_plane():
    data = copy.deepcopy(PLANE_DATA)
    data["controls"][4]["zones"] = {"target": "x > 6.25", "rest": "x <= 6.25"}
    problem = build_problem(data, "p.yaml")
    assert problem.control_names[4:] == ("u_stop@target", "u_stop@rest")
    assert len(problem.transitions) == 24
    data["controls"][4]["zones"] = {"target": "x > 6.25 and y > 5", "rest": "x <= 6.25"}
    error = spec_error(data)
    assert error.path == "controls[4].zones"
    assert "zones leave x = 6.26953, y = 0 uncovered" in error.reason


@pytest.mark.parametrize("dimension", [1, 2])
def test_the_zone_check_is_fast(dimension):
    variables = ("x", "y")[:dimension]
    zones = {"a": parse_expression("x < 2.5", variables), "b": parse_expression("not (x < 2.5)", variables)}
    times = []
    for _ in range(3):  # the best of three, on a shared machine
        start = time.perf_counter()
        samples = np.meshgrid(*[np.linspace(0, 5, ZONE_SAMPLES[dimension])] * dimension, indexing="ij")
        _check_zones(("controls", 0, "zones"), zones, variables, samples, None)
        times.append(time.perf_counter() - start)
    assert min(times) < 0.1


@pytest.mark.parametrize(
    ("zones", "where", "wanted"),
    [
        (
            {"target": TARGET, "elsewhere": "x <= 1.25 or x >= 2"},
            "controls[2].zones",
            "zones target and elsewhere overlap at x = 2.00073 (their sum is 2; the zones must sum to 1)",
        ),
        (
            {"a": "x < 3", "b": "x > 2.5", "c": "x > 2.5"},
            "controls[2].zones",
            "zones a, b and c overlap at x = 2.50122 (their sum is 3;",
        ),
        (
            {"target": TARGET, "elsewhere": "x > 2.25"},
            "controls[2].zones",
            "zones leave x = 0 uncovered (the zones sum to 0 there; zones must cover the domain)",
        ),
        ({"low": "x < 1.25", "high": "x > 1.25"}, "controls[2].zones", "zones leave x = 1.25 uncovered"),
        (
            {"low": "0.5 * (x < 2)", "high": "x >= 2"},
            "controls[2].zones",
            "leave x = 0 partly uncovered (the zones sum to 0.5",
        ),
        (
            {"a": "2 if x < 1 else 0", "b": "0 if x < 1 else 1"},
            "controls[2].zones",
            "zone a is 2 at x = 0 (the zones must sum to 1)",
        ),
        ({"a": "x - 1", "b": "2 - x"}, "controls[2].zones.a", "zone a must be finite and >= 0 (got -1 at x = 0)"),
        (
            {"a": "sqrt(-1) if 2.5 < x < 2.502 else 0.5", "b": 0.5},
            "controls[2].zones.a",
            "zone a must be finite and >= 0 (got nan at x = 2.50122)",
        ),
        ({"a": "y > 1", "b": 1}, "controls[2].zones.a", "unknown name 'y'"),
        ({"1bad": TARGET, "ok": ELSEWHERE}, "controls[2].zones", "'1bad' does not match"),
        ({"a@b": TARGET, "ok": ELSEWHERE}, "controls[2].zones", "'a@b' does not match"),
        ({}, "controls[2].zones", "should be non-empty"),
    ],
)
def test_bad_zones(zones, where, wanted):
    data = paper()
    data["controls"][2]["zones"] = zones
    error = spec_error(data)
    assert error.path == where
    assert wanted in error.reason


def test_zones_of_two_controls_of_one_name():
    """``base@zone`` cannot be an identifier, so expanded names meet only when two controls have one name."""
    data = paper(target=TARGET, elsewhere=ELSEWHERE)
    data["controls"].append(copy.deepcopy(data["controls"][2]))
    error = spec_error(data)
    assert error.path == "controls[3].name" and "duplicate name 'u3'" in error.reason


def test_a_zone_may_share_its_name_with_a_control_or_a_state():
    problem = build_problem(paper(u1=TARGET, stop=ELSEWHERE), "s.yaml")
    assert problem.control_names == ("u1", "u2", "u3@u1", "u3@stop")


def test_unknown_zone_in_a_rate():
    data = paper(target=TARGET, elsewhere=ELSEWHERE)
    data["transitions"][4]["rate"] = "u3@nowhere"
    error = spec_error(data)
    assert error.path == "transitions[4].rate" and "unknown control 'u3@nowhere' (controls: u1, u2, u3)" in error.reason


def test_zones_count_toward_the_limits():
    many = {f"z{i}": f"{i} <= x * 20 < {i + 1}" if i < 99 else "x * 20 >= 99" for i in range(100)}
    error = spec_error(paper(**many))
    assert error.path == "controls" and "102 controls (with one per zone), above 100 (the limit)" in error.reason
    data = paper(target=TARGET, elsewhere=ELSEWHERE)
    data["intervals"] = 3000  # 3 controls: 9,000 unknowns, within the limit; with the zones 12,000
    error = spec_error(data)
    assert error.path == "intervals" and "intervals × controls = 12,000 unknowns" in error.reason
    data = paper(**{f"z{i}": f"{i} <= x < {i + 1}" if i < 4 else "x >= 4" for i in range(5)})
    data["transitions"] = [data["transitions"][4]] * (limits.MAX_TRANSITIONS // 5 + 1)
    error = spec_error(data)
    assert error.path == "transitions" and "10,005 transitions (with one per zone)" in error.reason


def test_a_guess_csv_with_the_zones_columns(tmp_path):
    names = ("u1", "u2", "u3@target", "u3@elsewhere")
    values = np.tile([0.25, 1.0, 1.75, 0.0], (100, 1))
    write_controls_csv(tmp_path / "g.csv", names, 3.0, values)
    data = yaml.safe_load(ZONES.read_text())
    data["initial_guess"] = {"controls_csv": "g.csv"}
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    np.testing.assert_array_equal(popocp.load(tmp_path / "spec.yaml").default_guess(), values)
    write_controls_csv(tmp_path / "g.csv", ("u1", "u2", "u3"), 3.0, values[:, :3])
    with pytest.raises(SpecError) as info:
        popocp.load(tmp_path / "spec.yaml")
    assert "header must be t_start,t_end,u1,u2,u3@target,u3@elsewhere (got t_start,t_end,u1,u2,u3)" in str(info.value)


def test_the_zones_spec_with_a_closed_loop_section():
    problem = popocp.load(ZONES, ["closed_loop.robots=1000", "closed_loop.replan_every=10"])
    assert problem.closed_loop == {"robots": 1000, "replan_every": 10}
    assert problem.control_names[2:] == ("u3@target", "u3@elsewhere")


# --------------------------------------------------------------------------- the command line


@pytest.fixture
def _cli_state(monkeypatch, tmp_path):
    """main() replaces warnings.showwarning and may set MPLBACKEND; undo both. Run in tmp_path."""
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)


@pytest.mark.usefixtures("_cli_state")
@pytest.mark.parametrize(
    ("mutate", "where", "wanted"),
    [
        (lambda d: d["states"][0].update(diffusion=-0.1), "states[0].diffusion", "diffusion must be >= 0"),
        (lambda d: d["states"][0].update(diffusion="1 / (x - 2.5)"), "states[0].diffusion", "not finite"),
        (lambda d: d["transitions"][0].update(where="x - 1"), "transitions[0].where", "where must be >= 0"),
        (lambda d: d["domain"].update(boundary="wall"), "domain.boundary", "unknown boundary type 'wall'"),
        (
            lambda d: d["controls"][2]["zones"].update(elsewhere="x <= 1.25 or x >= 2"),
            "controls[2].zones",
            "zones target and elsewhere overlap",
        ),
        (lambda d: d["controls"][2]["zones"].update(elsewhere="x > 2.25"), "controls[2].zones", "uncovered"),
        (lambda d: d["controls"][2]["zones"].update({"1bad": 0}), "controls[2].zones", "does not match"),
    ],
)
def test_the_command_line_refuses_bad_keys_in_one_line(tmp_path, capsys, mutate, where, wanted):
    data = yaml.safe_load(ZONES.read_text())
    mutate(data)
    spec = tmp_path / "bad.yaml"
    spec.write_text(yaml.safe_dump(data, sort_keys=False))
    code = cli.main(["solve", str(spec)])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert "Traceback" not in captured.err
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"popocp: error: {spec}:")
    assert f": {where}: " in lines[0] and wanted in lines[0]
