"""The cases of a sweep: ``--vary KEY=...`` parsed, combined (Cartesian product or zip) and validated.

A case is the spec with one value of every varied key set, exactly as ``--set KEY=VALUE`` would set it. Every
case is built and validated (:meth:`popocp.Problem.with_settings`, and on its grid
:func:`~popocp.optimize.solve.check_discretization`) before anything is solved, so a bad value in case 37 fails at
once and names the case. A case's identity is the hash of its effective spec and of how it is
run (:func:`case_id`), not its position in the sweep: that is what ``--resume`` looks for.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from popocp.errors import SpecError, quote, shorten
from popocp.optimize.solve import check_discretization
from popocp.spec.loading import read_yaml
from popocp.spec.problem import Problem

#: Most cases of one sweep (the product of the varied values' counts), checked before any case is built.
MAX_CASES = 10_000

#: ``START:STOP:N`` or ``START:STOP:N:log``: N evenly (or logarithmically) spaced values from START to STOP.
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_RANGE = re.compile(
    rf"\s*(?P<start>{_NUMBER})\s*:\s*(?P<stop>{_NUMBER})\s*:\s*(?P<count>\d+)\s*(?::\s*(?P<log>log)\s*)?"
)

#: Characters of a case id (hex digits of the SHA-256).
ID_LENGTH = 12


@dataclass(frozen=True)
class Variation:
    """One ``--vary``: a spec key and the values it takes, in order.

    Attributes
    ----------
    key
        A ``--set`` key path, e.g. ``epsilon`` or ``controls[0].max``.
    values
        The values (as YAML would read them: numbers, strings, lists …).
    log
        Whether they were given as a logarithmic range (the sweep's figure then uses a log axis).
    """

    key: str
    values: tuple[Any, ...]
    log: bool = False


@dataclass(frozen=True)
class Case:
    """One problem of a sweep.

    Attributes
    ----------
    index
        Its position in the sweep (0-based), the row of ``sweep.csv``.
    values
        Varied key → its value in this case.
    problem
        The validated problem.
    id
        :func:`case_id`: the name of its directory ``cases/<id>``.
    """

    index: int
    values: Mapping[str, Any]
    problem: Problem
    id: str

    @property
    def label(self) -> str:
        """``case 37 (epsilon=0.001, cells=64)``: how messages name the case."""
        return f"case {self.index} ({shorten(', '.join(f'{k}={_text(v)}' for k, v in self.values.items()))})"


def parse_variation(text: str) -> Variation:
    """``KEY=V1,V2,...`` (values read as YAML, e.g. ``[1, 2]`` is one list value) or ``KEY=START:STOP:N[:log]``.

    Raises
    ------
    SpecError
        For no ``=``, no values, a value that is not YAML, a range with N outside 1 … :data:`MAX_CASES`, or a
        log range whose ends are not positive.
    """
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise SpecError(f"{quote(text)} is not KEY=V1,V2,... or KEY=START:STOP:N[:log]", source="--vary")
    found = _RANGE.fullmatch(values)
    if found:
        return _range(key, found)
    _refuse_a_malformed_range(key, values)
    try:
        parsed = read_yaml(f"[{values}]", "--vary")[0]
    except SpecError as error:
        raise SpecError(f"cannot read the values of {quote(key)}: {error.reason}", source="--vary") from None
    if not parsed:
        raise SpecError(f"{quote(key)} has no values (expected {key}=V1,V2,...)", source="--vary")
    if len(parsed) > MAX_CASES:
        raise SpecError(f"{quote(key)} has {len(parsed):,} values, above {MAX_CASES:,} (the limit)", source="--vary")
    return Variation(key, tuple(parsed))


def _refuse_a_malformed_range(key: str, values: str) -> None:
    """Refuse what starts as a range, ``START:STOP:…`` with numbers as the ends, but has a wrong N or mode (it would
    otherwise be read as one YAML string and fail at the key's type, with no word of the range)."""
    parts = [part.strip() for part in values.split(":")]
    if "," in values or len(parts) not in (3, 4) or not all(re.fullmatch(_NUMBER, p) for p in parts[:2]):
        return
    if not re.fullmatch(r"\d+", parts[2]):
        raise SpecError(
            f"{quote(key)}: a range is START:STOP:N[:log] with N a whole number (got N = {quote(parts[2])})",
            source="--vary",
        )
    raise SpecError(
        f"{quote(key)}: a range is START:STOP:N[:log]; its fourth part can only be log (got {quote(parts[3])})",
        source="--vary",
    )


def _range(key: str, found: re.Match) -> Variation:
    start, stop, count, log = float(found["start"]), float(found["stop"]), int(found["count"]), bool(found["log"])
    if not 1 <= count <= MAX_CASES:
        raise SpecError(f"{quote(key)}: N must be from 1 to {MAX_CASES:,} (got {count})", source="--vary")
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise SpecError(f"{quote(key)}: the range's ends must be finite", source="--vary")
    if log and not (start > 0 and stop > 0):
        raise SpecError(f"{quote(key)}: a log range needs positive ends (got {start:g}:{stop:g})", source="--vary")
    values = np.geomspace(start, stop, count) if log else np.linspace(start, stop, count)
    integers = all(re.fullmatch(r"[-+]?\d+", found[end]) for end in ("start", "stop"))
    if integers and np.all(np.abs(values - np.round(values)) <= 1e-9 * np.maximum(1.0, np.abs(values))):
        return Variation(key, tuple(round(float(v)) for v in values), log)  # 16:64:4 → 16, 32, 48, 64
    return Variation(key, tuple(float(v) for v in values), log)


def combine(variations: Sequence[Variation], zipped: bool = False) -> list[dict[str, Any]]:
    """Every case's settings: the Cartesian product of the variations (the last varies fastest), or their zip.

    Raises
    ------
    SpecError
        For no variation, a key varied twice, variations of different lengths with ``zipped``, or more than
        :data:`MAX_CASES` cases (checked before the product is formed).
    """
    if not variations:
        raise SpecError("give at least one --vary KEY=V1,V2,...", source="command line")
    keys = [v.key for v in variations]
    twice = next((k for k in keys if keys.count(k) > 1), None)
    if twice is not None:
        raise SpecError(f"{quote(twice)} is varied twice", source="--vary")
    if zipped:
        lengths = {len(v.values) for v in variations}
        if len(lengths) > 1:
            raise SpecError(
                "--zip needs the same number of values for every --vary (got "
                + ", ".join(f"{v.key}: {len(v.values)}" for v in variations)
                + ")",
                source="--vary",
            )
        rows: Iterable[tuple[Any, ...]] = zip(*(v.values for v in variations))
    else:
        total = math.prod(len(v.values) for v in variations)
        if total > MAX_CASES:
            raise SpecError(f"the product has {total:,} cases, above {MAX_CASES:,} (the limit)", source="--vary")
        rows = itertools.product(*(v.values for v in variations))
    return [dict(zip(keys, row)) for row in rows]


def case_id(problem: Problem, run: Mapping[str, Any]) -> str:
    """The first :data:`ID_LENGTH` hex digits of the SHA-256 of the effective spec and of ``run`` (how it is
    solved: method, robots, seed), so that the same problem run the same way has the same id in any sweep."""
    text = json.dumps({"spec": problem.sha256, "run": dict(run)}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:ID_LENGTH]


def build_cases(base: Problem, settings: Sequence[Mapping[str, Any]], run: Mapping[str, Any]) -> list[Case]:
    """Validate every case before any is run.

    Raises
    ------
    SpecError
        ``case 37 (key=value): <what is wrong>`` for the first case whose spec is invalid or whose solve would
        refuse it on its grid (:func:`~popocp.optimize.solve.check_discretization`: RK4 steps, diffusion), or for
        a case that repeats an earlier one (the same effective spec).
    """
    cases: list[Case] = []
    seen: dict[str, int] = {}
    for index, values in enumerate(settings):
        case = Case(index, values, base, "")
        try:
            problem = base.with_settings(values)
            check_discretization(problem, run["method"])
        except SpecError as error:
            where = f"{error.path}: " if error.path else ""
            raise SpecError(f"{case.label}: {where}{error.reason}", source=error.source, line=error.line) from None
        identity = case_id(problem, run)
        if identity in seen:
            raise SpecError(f"{case.label} is the same problem as case {seen[identity]}", source="--vary")
        seen[identity] = index
        cases.append(Case(index, values, problem, identity))
    return cases


def _text(value: Any) -> str:
    """A value as ``--vary`` would write it (``0.001``, ``upwind5``, ``[1, 2]``)."""
    return f"{value:g}" if isinstance(value, float) else json.dumps(value) if not isinstance(value, str) else value
