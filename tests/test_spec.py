"""Tests for popocp.spec / popocp.io: every bad spec gives one SpecError line ``FILE:LINE: key.path: message``."""

from __future__ import annotations

import copy
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

import popocp
from popocp import Problem, SpecError, SpecWarning, build_problem
from popocp.io import read_controls_csv, write_controls_csv
from popocp.spec import limits
from popocp.spec.loading import read_yaml

from .conftest import DENSITY_SPECS

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "milutinovic_lima_2006.yaml"
PAPER_TEXT = PAPER.read_text()
PAPER_DATA = yaml.safe_load(PAPER_TEXT)
NAMES = ("u1", "u2", "u3")


def paper() -> dict:
    """A fresh, mutable copy of the paper spec as plain data."""
    return copy.deepcopy(PAPER_DATA)


def write_spec(tmp_path: Path, data: dict, name: str = "spec.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=False))
    return path


def line_of(path: Path, needle: str, occurrence: int = 1) -> int:
    """1-based line of the ``occurrence``-th line of ``path`` that contains ``needle``."""
    hits = [n for n, text in enumerate(path.read_text().splitlines(), 1) if needle in text]
    return hits[occurrence - 1]


def load_error(path: Path, settings=()) -> SpecError:
    with pytest.raises(SpecError) as info:
        popocp.load(path, settings)
    error = info.value
    assert_one_line(error, path)
    return error


def assert_one_line(error: SpecError, source) -> None:
    text = str(error)
    assert "\n" not in text and "\r" not in text
    assert text.startswith(f"{source}:")
    assert error.source == str(source)
    if error.line is not None:
        assert text.startswith(f"{source}:{error.line}: ")
    if error.path:
        assert f": {error.path}: " in text


def mutated(tmp_path: Path, mutate, name: str = "spec.yaml") -> Path:
    data = paper()
    mutate(data)
    return write_spec(tmp_path, data, name)


# --------------------------------------------------------------------------- the paper spec itself


def test_paper_spec_loads_with_the_papers_values():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        problem = popocp.load(PAPER)
    assert isinstance(problem, Problem)
    assert problem.state_names == ("left", "right", "stop")
    assert problem.control_names == NAMES
    assert (problem.lower, problem.upper, problem.horizon, problem.intervals) == (0.0, 5.0, 3.0, 100)
    assert problem.objective.epsilon == 1e-7
    assert [(c.lower, c.upper, c.guess) for c in problem.controls] == [(0.0, 2.0, 0.5)] * 3
    assert (problem.discretization.cells, problem.discretization.scheme, problem.transcription.method) == (
        128,
        "upwind5",
        "reduced",
    )
    assert problem.multistart.shifts == (-3, 3)
    assert problem.source == str(PAPER)
    np.testing.assert_array_equal(problem.default_guess(), np.full((100, 3), 0.5))


def test_problem_is_frozen():
    problem = popocp.load(PAPER)
    with pytest.raises(AttributeError):
        problem.horizon = 4.0  # type: ignore[misc]


@pytest.mark.parametrize("spec", DENSITY_SPECS, ids=lambda p: p.name)
def test_every_shipped_spec_loads_cleanly(spec):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        problem = popocp.load(spec)
    assert problem.name and problem.source == str(spec)


# --------------------------------------------------------------------------- YAML-level errors


def test_missing_file_is_a_spec_error_not_oserror(tmp_path):
    path = tmp_path / "nope.yaml"
    error = load_error(path)
    assert not isinstance(error, OSError)
    assert "cannot read spec" in str(error) and "No such file" in str(error)
    assert error.line is None


def test_directory_instead_of_file(tmp_path):
    error = load_error(tmp_path)
    assert "cannot read spec" in error.reason


def test_malformed_yaml_unclosed_bracket(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(PAPER_TEXT.replace("x: [0, 5]", "x: [0, 5"))
    error = load_error(path)
    assert error.reason.startswith("invalid YAML:")
    bracket = line_of(path, "x: [0, 5")
    assert error.line in (bracket, bracket + 1)  # PyYAML reports where it noticed the bracket is open


def test_malformed_yaml_bad_indentation_has_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(PAPER_TEXT.replace("  k2: 0.25", "   k2: 0.25"))
    error = load_error(path)
    assert error.reason.startswith("invalid YAML:")
    assert error.line == line_of(path, "k2: 0.25")


def test_duplicate_key(tmp_path):
    path = tmp_path / "dup.yaml"
    path.write_text(PAPER_TEXT.replace("horizon: 3.0\n", "horizon: 3.0\nhorizon: 4.0\n"))
    error = load_error(path)
    assert error.path == "horizon"
    assert error.reason == "duplicate key"
    assert error.line == line_of(path, "horizon: 4.0")


def test_duplicate_nested_key(tmp_path):
    path = tmp_path / "dup.yaml"
    text = PAPER_TEXT.replace("  scheme: upwind5\n", "  scheme: upwind5\n  scheme: upwind3\n")
    assert text != PAPER_TEXT
    path.write_text(text)
    error = load_error(path)
    assert error.path == "discretization.scheme"
    assert error.line == line_of(path, "scheme: upwind3")


@pytest.mark.parametrize("text", ["", "# only a comment\n", "[1, 2]\n", "just a string\n"])
def test_spec_that_is_not_a_mapping(tmp_path, text):
    path = tmp_path / "notmap.yaml"
    path.write_text(text)
    error = load_error(path)
    assert "must be a mapping" in error.reason


# --------------------------------------------------------------------------- schema errors


def test_unknown_top_level_key(tmp_path):
    path = mutated(tmp_path, lambda d: d.update(colour="red"))
    error = load_error(path)
    assert error.path == "colour"
    assert "unknown key 'colour'" in error.reason and "allowed:" in error.reason
    assert error.line == line_of(path, "colour: red")


def test_unknown_key_inside_a_state(tmp_path):
    path = mutated(tmp_path, lambda d: d["states"][1].update(colour="red"))
    error = load_error(path)
    assert error.path == "states[1].colour"
    assert "unknown key 'colour'" in error.reason and "velocity" in error.reason
    assert error.line == line_of(path, "colour: red")


def test_missing_required_key(tmp_path):
    path = mutated(tmp_path, lambda d: d.pop("horizon"))
    error = load_error(path)
    assert error.path == ""
    assert "'horizon' is missing" in error.reason


def test_missing_required_key_in_a_control(tmp_path):
    path = mutated(tmp_path, lambda d: d["controls"][2].pop("max"))
    error = load_error(path)
    assert error.path == "controls[2]"
    assert "'max' is missing" in error.reason
    assert error.line == line_of(path, "name: u3")


@pytest.mark.parametrize(
    ("key", "value", "wanted"),
    [
        ("intervals", "ten", "must be integer, got str 'ten'"),
        ("horizon", [1], "must be number or string, got list [1]"),
        ("horizon", "3", "'3' does not match '^stationary$'"),
        ("intervals", 2.5, "must be integer"),
        ("horizon", True, "must be number or string, got bool True"),
    ],
)
def test_wrong_type(tmp_path, key, value, wanted):
    path = mutated(tmp_path, lambda d: d.update({key: value}))
    error = load_error(path)
    assert error.path == key
    assert wanted in error.reason
    # the line of the value: a block-style list starts on the line after its key
    assert error.line == line_of(path, f"{key}:") + isinstance(value, list)


@pytest.mark.parametrize("horizon", [0, -1, 0.0])
def test_non_positive_horizon(tmp_path, horizon):
    path = mutated(tmp_path, lambda d: d.update(horizon=horizon))
    error = load_error(path)
    assert error.path == "horizon"
    assert "minimum of 0" in error.reason
    assert error.line == line_of(path, "horizon:")


def test_zero_intervals(tmp_path):
    path = mutated(tmp_path, lambda d: d.update(intervals=0))
    error = load_error(path)
    assert error.path == "intervals"
    assert "minimum of 1" in error.reason
    assert error.line == line_of(path, "intervals:")


def test_zero_cells(tmp_path):
    path = mutated(tmp_path, lambda d: d["discretization"].update(cells=0))
    error = load_error(path)
    assert error.path == "discretization.cells"
    assert "minimum of 1" in error.reason
    assert error.line == line_of(path, "cells:")


def test_too_few_states(tmp_path):
    path = mutated(tmp_path, lambda d: d.update(states=d["states"][:1]))
    error = load_error(path)
    assert error.path == "states"
    assert "too short" in error.reason


def test_bad_state_name(tmp_path):
    path = mutated(tmp_path, lambda d: d["states"][0].update(name="2 left"))
    error = load_error(path)
    assert error.path == "states[0].name"
    assert "does not match" in error.reason


# --------------------------------------------------------------------------- expressions


@pytest.mark.parametrize(
    ("text", "wanted"),
    [
        ("exp(x", "syntax error"),
        ("__import__('os')", "not allowed"),
        ("y*2", "unknown name 'y'"),
        ("", "empty expression"),
        ("log(x - 10)", "not finite on the domain"),
    ],
)
def test_bad_expression(tmp_path, text, wanted):
    path = mutated(tmp_path, lambda d: d["states"][2].update(initial=text))
    error = load_error(path)
    assert error.path == "states[2].initial"
    assert wanted in error.reason
    assert error.line == line_of(path, "initial:")


def test_bad_velocity_expression_names_parameter_list(tmp_path):
    path = mutated(tmp_path, lambda d: d["states"][0].update(velocity="-k3"))
    error = load_error(path)
    assert error.path == "states[0].velocity"
    assert "unknown name 'k3'" in error.reason and "k1" in error.reason


# --------------------------------------------------------------------------- meaning (build_problem)


@pytest.mark.parametrize("high", [0, -1])
def test_control_max_not_above_min(tmp_path, high):
    path = mutated(tmp_path, lambda d: d["controls"][1].update(max=high))
    error = load_error(path)
    assert error.path == "controls[1].max"
    assert "must be greater than min" in error.reason
    assert error.line == line_of(path, "max:", occurrence=2)


def test_negative_control_min(tmp_path):
    path = mutated(tmp_path, lambda d: d["controls"][0].update(min=-1))
    error = load_error(path)
    assert error.path == "controls[0].min"
    assert ">= 0" in error.reason
    assert error.line == line_of(path, "min:")


def test_guess_outside_bounds(tmp_path):
    path = mutated(tmp_path, lambda d: d["controls"][2].update(guess=2.5))
    error = load_error(path)
    assert error.path == "controls[2].guess"
    assert "outside [0.0, 2.0]" in error.reason
    assert error.line == line_of(path, "guess:", occurrence=3)


def test_transition_from_unknown_state(tmp_path):
    path = mutated(tmp_path, lambda d: d["transitions"][0].update({"from": "nowhere"}))
    error = load_error(path)
    assert error.path == "transitions[0].from"
    assert "unknown state 'nowhere'" in error.reason and "left, right, stop" in error.reason
    assert error.line == line_of(path, "from: nowhere")


def test_transition_with_unknown_control(tmp_path):
    path = mutated(tmp_path, lambda d: d["transitions"][0].update(rate="u9"))
    error = load_error(path)
    assert error.path == "transitions[0].rate"
    assert "unknown control 'u9'" in error.reason
    assert error.line == line_of(path, "rate: u9")


def test_transition_to_the_same_state(tmp_path):
    path = mutated(tmp_path, lambda d: d["transitions"][0].update(to=d["transitions"][0]["from"]))
    error = load_error(path)
    assert error.path == "transitions[0].to"
    assert "must change the state" in error.reason


def test_negative_constant_rate(tmp_path):
    path = mutated(tmp_path, lambda d: d["transitions"][3].update(rate=-0.5))
    error = load_error(path)
    assert error.path == "transitions[3].rate"
    assert ">= 0" in error.reason


def test_constant_rate_is_accepted():
    data = paper()
    data["transitions"][3]["rate"] = 0.25
    problem = build_problem(data, "const.yaml")
    assert problem.transitions[3].control is None and problem.transitions[3].constant == 0.25


def test_unknown_scheme(tmp_path):
    path = mutated(tmp_path, lambda d: d["discretization"].update(scheme="upwind9"))
    error = load_error(path)
    assert error.path == "discretization.scheme"
    assert "unknown scheme 'upwind9'" in error.reason and "upwind5" in error.reason
    assert error.line == line_of(path, "scheme:")


def test_unknown_transcription(tmp_path):
    path = mutated(tmp_path, lambda d: d["transcription"].update(method="collocation"))
    error = load_error(path)
    assert error.path == "transcription.method"
    assert "unknown transcription 'collocation'" in error.reason and "multiple_shooting" in error.reason
    assert error.line == line_of(path, "method:")


def test_domain_too_small_for_the_motion(tmp_path):
    path = mutated(tmp_path, lambda d: d["domain"].update(x=[0, 0.001]))
    error = load_error(path)
    assert error.path == "domain.x"
    assert "crossed within one control interval" in error.reason
    assert error.line == line_of(path, "  x:") + 1  # the block list under the key


@pytest.mark.parametrize("ends", [[5, 0], [1, 1]])
def test_domain_upper_not_above_lower(tmp_path, ends):
    path = mutated(tmp_path, lambda d: d["domain"].update(x=ends))
    error = load_error(path)
    assert error.path == "domain.x"
    assert "must exceed lower end" in error.reason


@pytest.mark.parametrize("name", ["t_start", "t_end"])
def test_a_control_cannot_take_the_name_of_a_time_column_of_controls_csv(tmp_path, name):
    """controls.csv begins with t_start,t_end; a control of that name would be read as the times."""
    path = mutated(tmp_path, lambda d: d["controls"][0].update(name=name))
    error = load_error(path)
    assert error.path == "controls[0].name" and "time column of controls.csv" in error.reason


@pytest.mark.parametrize("shift", [100, -100, 1e300])
def test_a_shift_must_be_less_than_the_intervals(tmp_path, shift):
    path = mutated(tmp_path, lambda d: d["multistart"].update(shifts=[-3, shift]))
    error = load_error(path)
    assert error.path == "multistart.shifts[1]" and "from -99 to 99" in error.reason


@pytest.mark.parametrize("name", ["x", "y", "pi", "e"])
def test_a_parameter_cannot_take_the_name_of_a_coordinate_or_a_constant(tmp_path, name):
    """It was blamed on the first expression compiled (states[0].velocity)."""
    path = mutated(tmp_path, lambda d: d["parameters"].update({name: 1}))
    error = load_error(path)
    assert error.path == f"parameters.{name}" and "choose another name for the parameter" in error.reason


def test_duplicate_state_names(tmp_path):
    path = mutated(tmp_path, lambda d: d["states"][1].update(name="left"))
    error = load_error(path)
    assert error.path == "states[1].name"
    assert "duplicate name 'left'" in error.reason
    assert error.line == line_of(path, "name: left", occurrence=2)


def test_name_used_for_state_and_control(tmp_path):
    def mutate(d):
        d["controls"][0]["name"] = "stop"
        for t in d["transitions"]:
            t["rate"] = "stop" if t["rate"] == "u1" else t["rate"]

    error = load_error(mutated(tmp_path, mutate))
    assert error.path == "controls"
    assert "both a state and a control: stop" in error.reason


# --------------------------------------------------------------------------- regressions: values YAML allows


@pytest.mark.parametrize(
    ("mutate", "where"),
    [
        (lambda d: d["controls"][0].update(max=10**400), "controls[0].max"),
        (lambda d: d.update(horizon=10**400), "horizon"),
        (lambda d: d.update(intervals=10**400), "intervals"),
        (lambda d: d["domain"].update(x=[0, 10**400]), "domain.x[1]"),
        (lambda d: d["transitions"][0].update(rate=10**400), "transitions[0].rate"),
        (lambda d: d.update(horizon=math.nan), "horizon"),
        (lambda d: d.update(epsilon=math.nan), "epsilon"),
        (lambda d: d["controls"][1].update(max=math.inf), "controls[1].max"),
        (lambda d: d["transitions"][2].update(rate=math.nan), "transitions[2].rate"),
        (lambda d: d["parameters"].update(k1=math.inf), "parameters.k1"),
    ],
)
def test_numbers_must_be_finite_floats(mutate, where):
    """Huge integers used to raise OverflowError, NaN/inf were silently accepted."""
    data = paper()
    mutate(data)
    with pytest.raises(SpecError) as info:
        build_problem(data, "n.yaml")
    assert info.value.path == where
    assert_one_line(info.value, "n.yaml")


def test_huge_integer_in_yaml_file(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text(PAPER_TEXT.replace("intervals: 100", "intervals: " + "9" * 400))
    error = load_error(path)
    assert error.path == "intervals"
    assert error.line == line_of(path, "intervals:")


def test_integer_too_long_for_python_in_yaml_file(tmp_path):
    path = tmp_path / "long.yaml"
    path.write_text(PAPER_TEXT.replace("intervals: 100", "intervals: " + "9" * 5000))
    error = load_error(path)
    assert error.reason.startswith("invalid YAML:")


@pytest.mark.parametrize(
    ("extra", "where", "line"),
    [
        ("1: 2\nzz: 3\n", "1", "1: 2"),  # mixed key types crashed in sorted()
        ("solver:\n  ipopt:\n    2001-01-01: 1\n", "solver.ipopt.2001-01-01", "    2001-01-01: 1"),  # crashed json
        ("solver:\n  ipopt:\n    3: 1\n", "solver.ipopt.3", "    3: 1"),
    ],
)
def test_keys_must_be_strings(tmp_path, extra, where, line):
    path = tmp_path / "keys.yaml"
    path.write_text(PAPER_TEXT + extra)
    error = load_error(path)
    assert error.path == where
    assert "must be a string" in error.reason
    assert error.line == path.read_text().splitlines().index(line) + 1


def test_key_with_newline_keeps_the_error_on_one_line():
    data = paper()
    data["solver"] = {"ipopt": {"a\nb": [1]}}
    with pytest.raises(SpecError) as info:
        build_problem(data, "nl.yaml")
    assert_one_line(info.value, "nl.yaml")
    assert info.value.path == "solver.ipopt['a\\nb']"


def test_binary_file_is_a_spec_error(tmp_path):
    path = tmp_path / "image.yaml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    error = load_error(path)
    assert "cannot read spec" in error.reason and "UTF-8" in error.reason


def test_deeply_nested_yaml_is_a_spec_error(tmp_path):
    path = tmp_path / "deep.yaml"
    path.write_text("name: " + "[" * 20000 + "]" * 20000 + "\n")
    error = load_error(path)
    assert "nested too deeply" in error.reason


def test_settings_on_a_spec_with_a_date_value(tmp_path):
    """apply_overrides deep-copied through JSON, which crashed on YAML dates."""
    path = tmp_path / "date.yaml"
    path.write_text(PAPER_TEXT.replace("horizon: 3.0", "horizon: 2001-01-01"))
    error = load_error(path, ["discretization.cells=200"])
    assert error.path == "horizon"
    assert "must be number or string, got date" in error.reason


# --------------------------------------------------------------------------- settings (--set)


def test_setting_changes_cells():
    problem = popocp.load(PAPER, ["discretization.cells=120"])
    assert problem.discretization.cells == 120
    assert problem.data["discretization"]["cells"] == 120
    assert popocp.load(PAPER).discretization.cells == 128


def test_setting_changes_a_control_bound():
    problem = popocp.load(PAPER, ["controls[0].max=3"])
    assert problem.controls[0].upper == 3.0
    assert problem.controls[1].upper == 2.0


def test_settings_as_a_mapping_and_new_keys():
    problem = popocp.load(PAPER, {"solver.ipopt.max_iter": 5, "epsilon": 0})
    assert problem.solver.options == {"max_iter": 5}
    assert problem.objective.epsilon == 0.0


def test_setting_changes_the_hash():
    assert popocp.load(PAPER, ["horizon=2.5"]).sha256 != popocp.load(PAPER).sha256


def test_setting_an_unknown_key():
    error = load_error(PAPER, ["nonsense.key=1"])
    assert error.path == "nonsense"
    assert "unknown key 'nonsense'" in error.reason


def test_setting_without_equals_sign():
    with pytest.raises(SpecError) as info:
        popocp.load(PAPER, ["discretization.cells"])
    assert str(info.value).startswith("--set: ")
    assert "'discretization.cells' has no '='" in str(info.value)


@pytest.mark.parametrize(
    ("setting", "wanted"),
    [
        ("controls[7].max=3", "controls[7]: no such item"),
        ("horizon[0]=1", "no such item"),
        ("controls..max=1", "cannot parse setting"),
        ("discretization.cells=[1", "cannot parse the value"),
    ],
)
def test_unusable_settings(setting, wanted):
    with pytest.raises(SpecError) as info:
        popocp.load(PAPER, [setting])
    assert wanted in str(info.value) and "\n" not in str(info.value)


def test_setting_an_invalid_value_names_the_spec():
    error = load_error(PAPER, ["discretization.cells=0"])
    assert error.path == "discretization.cells"


def test_with_settings():
    problem = popocp.load(PAPER)
    changed = problem.with_settings({"discretization.scheme": "upwind3"})
    assert changed.discretization.scheme == "upwind3"
    assert problem.discretization.scheme == "upwind5"
    assert problem.data["discretization"]["scheme"] == "upwind5"
    assert problem.with_settings(["intervals=50"]).intervals == 50
    with pytest.raises(SpecError) as info:
        problem.with_settings({"discretization.scheme": "upwind9"})
    assert info.value.path == "discretization.scheme"
    assert_one_line(info.value, PAPER)


# --------------------------------------------------------------------------- mass warning


def test_initial_mass_two_warns(tmp_path):
    path = mutated(tmp_path, lambda d: d["states"][2].update(initial=f"2 * ({d['states'][2]['initial']})"))
    with pytest.warns(SpecWarning, match=r"integrate to 2\b") as record:
        problem = popocp.load(path)
    assert isinstance(problem, Problem)
    assert len(record) == 1 and "\n" not in str(record[0].message)
    assert str(path) in str(record[0].message)


def test_zero_initial_mass_warns():
    data = paper()
    data["states"][2]["initial"] = 0
    with pytest.warns(SpecWarning, match="integrate to 0"):
        build_problem(data, "zero.yaml")


# --------------------------------------------------------------------------- controls CSV


def test_controls_csv_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    controls = rng.uniform(0.0, 2.0, size=(7, 3))
    controls[0, 0], controls[1, 1] = 0.0, 1 / 3
    path = tmp_path / "c.csv"
    write_controls_csv(path, NAMES, 3.0, controls)
    back = read_controls_csv(path, NAMES, 3.0, 7)
    assert back.dtype == np.float64
    np.testing.assert_array_equal(back, controls)
    assert path.read_text().splitlines()[0] == "t_start,t_end,u1,u2,u3"


def test_controls_csv_columns_in_any_order(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("t_start,t_end,u3,u1,u2\n0,1.5,3,1,2\n1.5,3,6,4,5\n")
    np.testing.assert_array_equal(read_controls_csv(path, NAMES, 3.0, 2), [[1, 2, 3], [4, 5, 6]])


def csv_error(path: Path, intervals: int = 4, horizon: float = 3.0) -> SpecError:
    with pytest.raises(SpecError) as info:
        read_controls_csv(path, NAMES, horizon, intervals)
    assert_one_line(info.value, path)
    return info.value


@pytest.fixture
def good_csv(tmp_path) -> Path:
    path = tmp_path / "guess.csv"
    write_controls_csv(path, NAMES, 3.0, np.full((4, 3), 0.5))
    return path


def test_controls_csv_errors_name_the_file_s_own_line_with_blank_lines_in_it(good_csv):
    """Blank lines are skipped, but the line named is the file's: a bad value on line 6 was reported at line 4."""
    rows = good_csv.read_text().splitlines()
    spaced = ["", rows[0], "", rows[1], rows[2], "   ", rows[3].replace("0.5", "oops", 1), rows[4], ""]
    good_csv.write_text("\n".join(spaced) + "\n")
    assert csv_error(good_csv).line == 7 and "non-numeric value" in csv_error(good_csv).reason
    spaced[6] = rows[3].replace("0.5", "nan", 1)
    good_csv.write_text("\n".join(spaced) + "\n")
    error = csv_error(good_csv)
    assert error.line == 7 and error.reason == "controls must be finite (u1 = nan)"
    spaced[1] = rows[0].replace("u2", "v2", 1)
    good_csv.write_text("\n".join(spaced) + "\n")
    assert csv_error(good_csv).line == 2


def test_controls_csv_wrong_header(good_csv):
    good_csv.write_text(good_csv.read_text().replace("u2", "v2", 1))
    error = csv_error(good_csv)
    assert error.line == 1
    assert "header must be t_start,t_end,u1,u2,u3" in error.reason


def test_controls_csv_wrong_row_count(good_csv):
    error = csv_error(good_csv, intervals=5)
    assert "has 4 rows, the problem has 5 intervals" in error.reason


def test_controls_csv_non_numeric_value(good_csv):
    lines = good_csv.read_text().splitlines()
    lines[3] = lines[3].rsplit(",", 1)[0] + ",abc"
    good_csv.write_text("\n".join(lines) + "\n")
    error = csv_error(good_csv)
    assert error.line == 4
    assert "non-numeric" in error.reason


def test_controls_csv_missing_value(good_csv):
    lines = good_csv.read_text().splitlines()
    lines[2] = lines[2].rsplit(",", 1)[0]
    good_csv.write_text("\n".join(lines) + "\n")
    error = csv_error(good_csv)
    assert error.line == 3
    assert "expected 5 values, got 4" in error.reason


def test_controls_csv_misaligned_times(good_csv):
    error = csv_error(good_csv, horizon=4.0)
    assert error.line == 2
    assert "does not match [0, 1]" in error.reason


def test_controls_csv_non_finite(good_csv):
    good_csv.write_text(good_csv.read_text().replace("0.5", "nan", 1))
    assert "finite" in csv_error(good_csv).reason


def test_controls_csv_missing_empty_and_binary(tmp_path):
    assert "cannot read controls file" in csv_error(tmp_path / "missing.csv").reason
    (tmp_path / "empty.csv").write_text("\n\n")
    assert "empty" in csv_error(tmp_path / "empty.csv").reason
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00\x01")
    assert "UTF-8" in csv_error(tmp_path / "bin.csv").reason


def test_spec_guess_csv_relative_to_the_spec(tmp_path, monkeypatch):
    (tmp_path / "specs" / "guesses").mkdir(parents=True)
    values = np.tile([0.25, 1.0, 1.75], (100, 1))
    write_controls_csv(tmp_path / "specs" / "guesses" / "g.csv", NAMES, 3.0, values)
    data = paper()
    data["initial_guess"] = {"controls_csv": "guesses/g.csv"}
    spec = write_spec(tmp_path / "specs", data)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    problem = popocp.load(spec)
    np.testing.assert_array_equal(problem.default_guess(), values)
    guess = problem.default_guess()
    guess[:] = 0
    np.testing.assert_array_equal(problem.default_guess(), values)  # a copy each time


def test_spec_guess_csv_outside_the_bounds_is_refused_like_guess(tmp_path):
    """The spec's CSV used to be clipped silently, while --guess refused the same values."""
    values = np.full((100, 3), 0.5)
    values[10, 0] = 5.0
    write_controls_csv(tmp_path / "g.csv", NAMES, 3.0, values)
    data = paper()
    data["initial_guess"] = {"controls_csv": "g.csv"}
    error = load_error_for_csv(write_spec(tmp_path, data), tmp_path / "g.csv")
    assert error.line == 12 and "u1 = 5 is outside its bounds [0, 2]" in error.reason


@pytest.mark.parametrize("where", ["/dev/zero", "../g.csv", "sub/../../g.csv", ""])
def test_spec_guess_csv_must_stay_in_the_specs_directory(tmp_path, where):
    data = paper()
    data["initial_guess"] = {"controls_csv": where}
    spec = write_spec(tmp_path, data)
    error = load_error(spec)
    assert error.path == "initial_guess.controls_csv"
    assert "relative path inside the spec's directory" in error.reason


def test_spec_guess_csv_through_a_link_out_of_the_directory(tmp_path):
    (tmp_path / "spec").mkdir()
    write_controls_csv(tmp_path / "g.csv", NAMES, 3.0, np.full((100, 3), 0.5))
    (tmp_path / "spec" / "g.csv").symlink_to(tmp_path / "g.csv")
    data = paper()
    data["initial_guess"] = {"controls_csv": "g.csv"}
    error = load_error(write_spec(tmp_path / "spec", data))
    assert "leads out of the spec's directory" in error.reason


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_controls_csv_that_is_a_device_is_not_read(device):
    error = csv_error(Path(device))
    assert "not a regular file" in error.reason


def test_controls_csv_larger_than_the_limit(tmp_path):
    path = tmp_path / "big.csv"
    path.write_text("t_start,t_end,u1,u2,u3\n" + "0,1,1,1,1\n" * (limits.MAX_CSV_BYTES // 10 + 1))
    assert "larger than" in csv_error(path).reason


def test_controls_csv_content_is_not_echoed(tmp_path):
    """The first line of /etc/passwd used to be printed in the header message."""
    path = tmp_path / "passwd"
    path.write_text("root:x:0:0:root:/root:/bin/bash\n")
    error = csv_error(path)
    assert error.line == 1 and "/bin/bash" not in str(error) and "not a controls header" in error.reason
    path.write_text("t_start,t_end," + ",".join(f"secret{i}" for i in range(40)) + "\n")
    assert "secret" not in str(csv_error(path))  # a header too long to quote


def test_controls_csv_with_a_byte_order_mark(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbft_start,t_end,u1,u2,u3\n0,1.5,1,2,3\n1.5,3,4,5,6\n")
    np.testing.assert_array_equal(read_controls_csv(path, NAMES, 3.0, 2), [[1, 2, 3], [4, 5, 6]])


def test_spec_guess_csv_errors_name_the_csv(tmp_path):
    data = paper()
    data["initial_guess"] = {"controls_csv": "g.csv"}
    spec = write_spec(tmp_path, data)
    error = load_error_for_csv(spec, tmp_path / "g.csv")
    assert "cannot read controls file" in error.reason
    write_controls_csv(tmp_path / "g.csv", NAMES, 3.0, np.full((99, 3), 0.5))
    error = load_error_for_csv(spec, tmp_path / "g.csv")
    assert "has 99 rows, the problem has 100 intervals" in error.reason


def load_error_for_csv(spec: Path, csv: Path) -> SpecError:
    with pytest.raises(SpecError) as info:
        popocp.load(spec)
    assert_one_line(info.value, csv)
    return info.value


# --------------------------------------------------------------------------- fuzzing build_problem

FUZZ_BASE = {**paper(), "solver": {"ipopt": {"max_iter": 50, "mu_strategy": "adaptive"}}}

LEAVES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(allow_nan=True),
    st.text(max_size=20),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)
EDGE_NUMBERS = st.sampled_from([0, -1, 10**400, -(10**400), math.inf, -math.inf, math.nan, 1e-300, 1e300])


def _entries(node, out):
    """All (container, key) pairs of the data tree, in document order."""
    if isinstance(node, dict):
        for key, value in node.items():
            out.append((node, key))
            _entries(value, out)
    elif isinstance(node, list):
        for index, value in enumerate(node):
            out.append((node, index))
            _entries(value, out)
    return out


@st.composite
def mutated_specs(draw) -> dict:
    data = copy.deepcopy(FUZZ_BASE)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["delete", "replace", "insert", "number"]))
        entries = _entries(data, [])
        if kind == "number":  # a numeric leaf becomes an extreme value (huge ints used to raise OverflowError)
            numbers = [(c, k) for c, k in entries if isinstance(c[k], (int, float)) and not isinstance(c[k], bool)]
            if numbers:
                container, key = draw(st.sampled_from(numbers))
                container[key] = draw(EDGE_NUMBERS)
        elif kind == "delete" and entries:
            container, key = draw(st.sampled_from(entries))
            del container[key]
        elif kind == "replace":
            leaves = [(c, k) for c, k in entries if not isinstance(c[k], (dict, list))]
            if leaves:
                container, key = draw(st.sampled_from(leaves))
                container[key] = draw(LEAVES)
        else:
            targets = [data] + [c[k] for c, k in entries if isinstance(c[k], (dict, list))]
            target = draw(st.sampled_from(targets))
            if isinstance(target, dict):
                key = draw(
                    st.one_of(st.sampled_from(["name", "min", "guess", "initial", "cells", "x"]), st.text(max_size=8))
                )
                target[key] = draw(LEAVES)
            else:
                target.insert(draw(st.integers(0, len(target))), draw(LEAVES))
    return data


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(mutated_specs())
def test_fuzz_build_problem_returns_problem_or_spec_error(data):
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SpecWarning)
            problem = build_problem(data, "fuzz.yaml")
    except SpecError as error:
        assert_one_line(error, "fuzz.yaml")
        assert error.reason
        return
    # whatever was accepted must be usable
    assert isinstance(problem, Problem)
    assert math.isfinite(problem.horizon) and problem.horizon > 0
    assert problem.intervals >= 1 and problem.discretization.cells >= 1
    assert math.isfinite(problem.lower) and problem.lower < problem.upper and math.isfinite(problem.upper)
    assert all(0 <= c.lower <= c.guess <= c.upper and math.isfinite(c.upper) for c in problem.controls)
    assert len(set(problem.state_names)) == len(problem.states) >= 2
    assert len(problem.controls) >= 1 and len(problem.transitions) >= 1


def test_read_yaml_maps_key_paths_to_lines():
    data, lines = read_yaml(PAPER_TEXT, "p.yaml")
    assert data == PAPER_DATA
    text = PAPER_TEXT.splitlines()
    assert text[lines[("horizon",)] - 1].startswith("horizon:")
    assert "weight:" in text[lines[("states", 2, "weight")] - 1]
    assert "name: u2" in text[lines[("controls", 1, "max")] - 1]


# --------------------------------------------------------------------------- adversarial inputs: YAML


BILLION_LAUGHS = "a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
    f"{b}: &{b} [{', '.join([f'*{a}'] * 9)}]\n" for a, b in zip("abcdefgh", "bcdefghi")
)


def test_yaml_aliases_are_refused_before_they_expand(tmp_path):
    path = tmp_path / "lol.yaml"
    path.write_text(BILLION_LAUGHS)
    error = load_error(path)
    assert error.line == 1 and "anchors and aliases" in error.reason


@pytest.mark.parametrize("value", ["&a [*a]", "&a 1", "*b"])
def test_yaml_aliases_are_refused_in_settings(value):
    with pytest.raises(SpecError) as info:
        popocp.load(PAPER, [f"parameters.k1={value}"])
    assert str(info.value).startswith("--set: ") and "anchors and aliases" in str(info.value)


def test_settings_nested_too_deeply():
    with pytest.raises(SpecError) as info:
        popocp.load(PAPER, ["solver.ipopt.x=" + "[" * 20000 + "]" * 20000])
    assert "nested too deeply" in str(info.value)
    with pytest.raises(SpecError) as info:
        popocp.load(PAPER, [".".join(["a"] * 20000) + "=1"])
    assert "nested too deeply" in str(info.value) and len(str(info.value)) < 300
    error = load_error(PAPER, ["parameters.k1=" + "[" * 15 + "]" * 15])  # each part fine, together too deep
    assert "nested too deeply" in error.reason and error.path.startswith("parameters.k1[0]")


def test_numbers_without_a_dot_are_floats(tmp_path):
    """YAML 1.1 reads 1e-6 as a string; --set solver.ncg.gtol=1e-6 used to fail."""
    problem = popocp.load(PAPER, ["solver.ncg.gtol=1e-6", "epsilon=2E-7", "horizon=3e0"])
    assert problem.solver.ncg == {"gtol": 1e-6} and problem.objective.epsilon == 2e-7 and problem.horizon == 3.0
    path = tmp_path / "exp.yaml"
    path.write_text(PAPER_TEXT.replace("epsilon: 1.0e-7", "epsilon: 1e-9").replace("horizon: 3.0", "horizon: 3e+0"))
    assert popocp.load(path).objective.epsilon == 1e-9
    assert read_yaml("a: e5\nb: 1e\nc: 1_000\n", "s.yaml")[0] == {"a": "e5", "b": "1e", "c": 1000}


def test_numbers_are_what_they_look_like_not_yaml_1_1(tmp_path):
    """YAML 1.1 read --set intervals=010 as 8 (octal), horizon=1:30 as 90 (base 60) and yes as true."""
    problem = popocp.load(PAPER, ["intervals=010", "solver.ipopt.print_timing_statistics=yes"])
    assert problem.intervals == 10 and problem.solver.options["print_timing_statistics"] == "yes"
    with pytest.raises(SpecError, match="horizon"):  # a string now, which the schema refuses
        popocp.load(PAPER, ["horizon=1:30"])
    assert read_yaml("a: 0o10\nb: 0x10\nc: 3_0.0\nd: .inf\ne: True\nf: no\n", "s.yaml")[0] == {
        "a": 8,
        "b": 16,
        "c": 30.0,
        "d": float("inf"),
        "e": True,
        "f": "no",
    }


def test_spec_file_larger_than_the_limit(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text(PAPER_TEXT + "#" * limits.MAX_INPUT_BYTES)
    assert "larger than" in load_error(path).reason


def test_a_spec_that_is_a_device_is_not_read():
    error = load_error(Path("/dev/zero"))
    assert "not a regular file" in error.reason


def test_quoted_user_text_is_cut():
    """A 1 MB expression used to give a 1 MB error line."""
    huge = "x+" * 500_000 + "1"
    for setting in (
        f"states[2].initial={huge}",
        f"transitions[0].rate=u{'9' * 10**6}",
        f"discretization.scheme={huge}",
        f"solver.ipopt.{'a' * 10**6}_lib=1",
    ):
        with pytest.raises(SpecError) as info:
            popocp.load(PAPER, [setting])
        assert len(str(info.value)) < 400 and "…" in str(info.value)


# --------------------------------------------------------------------------- adversarial inputs: limits


@pytest.mark.parametrize(
    ("setting", "where", "wanted"),
    [
        ("intervals=1e9", "intervals", "above 10,000 (the limit)"),
        ("intervals=5000", "intervals", "intervals × controls = 15,000 unknowns"),
        ("discretization.cells=1e8", "discretization.cells", "100,000,000 cells, above 1,000,000"),
        ("discretization.cells=900000", "discretization.cells", "numbers per trajectory"),
        ("discretization.fine_factor=1000000", "discretization.fine_factor", "the fine grid"),
        ("transcription.steps_per_interval=1e9", "transcription.steps_per_interval", "RK4 steps per sweep"),
        ("multistart.random=1e6", "multistart.random", "1,000,003 starts, above 100"),
        ("multistart.shifts=[" + ",".join(["1"] * 200) + "]", "multistart.shifts", "starts, above 100"),
        ("multistart.seed=-1", "multistart.seed", "minimum of 0"),
        ("domain.x=[-1e308, 1e308]", "domain.x", "within ±1e+09"),
        ("domain.x=[1e8, 100000000.01]", "domain.x", "cannot be told apart"),
        ("states[2].initial=1e308", "states[2].initial", "above 1e+100 (the limit)"),
        ("states[2].weight=sqrt(-1) if 1.25 < x < 1.2501 else 0", "states[2].weight", "not finite"),
        ("states[2].initial=sqrt(-1) if 2.5 < x < 2.501 else 0", "states[2].initial", "not finite"),
        ("name=../../x", "name", "does not match"),
        ("name=/tmp/x", "name", "does not match"),
        ("name=" + "a" * 65, "name", "does not match"),
    ],
)
def test_sizes_and_values_beyond_their_limits(setting, where, wanted):
    error = load_error(PAPER, [setting])
    assert error.path == where
    assert wanted in error.reason


def test_too_many_states_in_the_plane_and_per_axis():
    plane = ROOT / "problems" / "plane_gather.yaml"
    error = load_error(plane, ["discretization.cells=[100000000, 1]"])
    assert error.path == "discretization.cells" and "100000000×1" in error.reason
    data = paper()
    data["states"] = [{"name": f"s{i}", "velocity": 0} for i in range(1000)]
    with pytest.raises(SpecError) as info:
        build_problem(data, "many.yaml")
    assert info.value.path == "states" and "1,000 states, above 100" in info.value.reason


@pytest.mark.parametrize("option", ["output_file", "option_file_name", "file_print_level", "hsllib", "pardisolib"])
@pytest.mark.parametrize("section", ["ipopt", "options"])
def test_ipopt_options_that_name_files_are_refused(tmp_path, option, section):
    target = tmp_path / "victim"
    target.write_text("keep me")
    error = load_error(PAPER, [f"solver.{section}.{option}={target}"])
    assert error.path == f"solver.{section}.{option}" and "files or libraries are refused" in error.reason
    assert target.read_text() == "keep me"


def test_harmless_ipopt_options_pass():
    problem = popocp.load(PAPER, ["solver.ipopt.print_level=3", "solver.ipopt.linear_solver=mumps"])
    assert problem.solver.options == {"print_level": 3, "linear_solver": "mumps"}


def test_a_density_that_is_nan_between_the_samples_fails_when_discretised():
    """The expression check samples 257 points and the mass grid 4096 cells; a grid can still meet a NaN."""
    problem = popocp.load(
        PAPER,
        [
            "discretization.cells=100000",
            "discretization.fine_factor=2",
            "states[1].initial=sqrt(-1) if 3.00001 < x < 3.00002 else 0",
        ],
    )
    with pytest.raises(SpecError) as info:
        problem.discretize()
    assert_one_line(info.value, PAPER)
    assert info.value.path == "states[1].initial" and "cell averages are not finite on the 100000-cell grid" in str(
        info.value
    )
    assert info.value.line == line_of(PAPER, "name: right")
