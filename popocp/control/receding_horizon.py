"""Closed-loop control: re-plan the rest of the horizon from the observed robots, and broadcast the new rates.

The paper's controller is open loop: a schedule u(t) computed once on the
model. Its conclusion asks for "a closed-loop version [that] would take into
account ... potential changes in the robotic population, such as failures and
commands not executed properly". This module is that loop, run on popocp's own
Monte Carlo robots (:mod:`popocp.analysis.agents`: exact waiting times and
motion where the model allows, else with its time step) with the disturbances
of :mod:`popocp.control.disturbances`:

1. plan on the model from t = 0 (:func:`popocp.solve`, the spec's method and starts);
2. every M control intervals observe the robots and estimate every state's
   density on the solve grid (:mod:`popocp.control.observers`);
3. re-solve the remaining horizon, a shrinking-horizon problem with that
   density as its initial state, by the paper's projected NCG warm-started from
   the previous plan (which is the plan shifted in time);
4. broadcast the new rates at the start of every interval; the robots run on.

The **open-loop** policy broadcasts the first plan. Both policies run on
*common random numbers*: the same initial robots, per-robot speeds, failure
times, missed broadcasts and observed subsets (each from its own seeded
stream, spawned by :class:`numpy.random.SeedSequence`), so that the
difference between them is the policy, not the noise. The jump times are drawn
from one more stream, equal in both until their rates differ.

J of a replica is the mean terminal weight of its robots (eq. (3)) times the total
initial mass, as in :func:`popocp.simulate` (each robot stands for mass/robots; the
observer's densities and the snapshots are scaled alike). The confidence intervals are over the replicas
(Student's t), and the change from open loop is the paired difference per
replica, which common random numbers make precise.

The replicas are independent tasks: ``workers``/``scheduler`` run them on Dask
(:class:`~popocp.studies.executor.Executor`), each rebuilt from plain data in
its worker and put back in replica order, so the numbers do not depend on where
they ran.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from popocp._version import __version__
from popocp.analysis.agents import (
    Motion,
    advance,
    initial_mass,
    initial_robots,
    inside,
    robot_motion,
    student_interval,
)
from popocp.control.disturbances import (
    MIN_SPEED_MULTIPLIER,
    Disturbances,
    check_disturbances,
    parse_disturbances,
)
from popocp.control.observers import check_states_distinguishable, estimate_density, fit_speed_scale, infer_states
from popocp.errors import SpecError, whole_number
from popocp.io import file_hashes, write_controls_csv, write_directory, write_json
from popocp.optimize.indirect import NCGOptions, projected_ncg
from popocp.optimize.objective import ControlCostL1
from popocp.optimize.reduced import ReducedProblem
from popocp.optimize.result import SNAPSHOT_FRACTIONS, Result
from popocp.optimize.solve import evaluate, solve
from popocp.spec.limits import MAX_ROBOT_REPLICAS, MAX_ROBOTS
from popocp.spec.problem import Problem, checked_problem
from popocp.spec.validation import section_defaults
from popocp.studies.executor import Executor, TaskError, check_workers

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from popocp.discretize.mol import Discretization
    from popocp.optimize.objective import DiscreteObjective

#: The policies, in the order they are reported.
POLICIES = ("open_loop", "closed_loop", "closed_loop_estimated")

#: Most replicas of one study.
MAX_REPLICAS = 10_000

#: The observer's two looks (``observe="positions"`` and the speed fit) are this fraction of ΔT apart.
LOOK_FRACTION = 0.25


@dataclass(frozen=True)
class PolicyRun:
    """One policy over every replica.

    Attributes
    ----------
    J
        ``(replicas,)`` the robots' mean terminal weight per replica, times the total initial mass.
    schedule
        ``(K, C)`` the rates broadcast in replica 0.
    snapshots
        ``(len(SNAPSHOT_FRACTIONS), N, M)`` replica 0's robots as densities on the solve grid at the snapshot times.
    replan_times
        Wall time of every re-plan, all replicas.
    speed_scale
        Replica 0's last fitted speed factors per state (estimated policy), else None.
    """

    J: np.ndarray
    schedule: np.ndarray
    snapshots: np.ndarray
    replan_times: tuple[float, ...] = ()
    speed_scale: np.ndarray | None = None

    def mean_and_ci(self) -> tuple[float, tuple[float, float]]:
        """The mean over replicas and its 95% interval (Student's t; ±0 for one replica)."""
        return _mean_ci(self.J)


@dataclass(frozen=True)
class ClosedLoopStudy:
    """Open and closed loop on common random numbers; the content of ``closed_loop.json``.

    Attributes
    ----------
    problem, disturbances
        The model and how the robots differ from it.
    robots, replicas, seed, replan_every, observe
        The settings of the study.
    plan
        The open-loop optimum on the model (the closed loop's first plan).
    runs
        Policy name (:data:`POLICIES`) → its :class:`PolicyRun`.
    open_loop_exact
        The PDE's J of the plan under the true model, where the disturbance is a model error (else None).
    perfect_knowledge
        The PDE's J of the optimum of the true model (else None).
    wall_time_s
        Wall time of the whole study.
    """

    problem: Problem
    disturbances: Disturbances
    robots: int
    replicas: int
    seed: int
    replan_every: int
    observe: str
    plan: Result
    runs: dict[str, PolicyRun]
    open_loop_exact: float | None
    perfect_knowledge: float | None
    wall_time_s: float
    true_problem: Problem | None = field(default=None, repr=False)

    @property
    def replan_times(self) -> np.ndarray:
        """Every re-plan's wall time, over the closed-loop policies and replicas."""
        return np.array([t for run in self.runs.values() for t in run.replan_times])

    def change(self, policy: str) -> tuple[float, tuple[float, float]]:
        """``J(policy) − J(open loop)``: the mean of the paired per-replica differences and its 95% interval."""
        return _mean_ci(self.runs[policy].J - self.runs["open_loop"].J)

    def recovered(self, policy: str) -> float | None:
        """Share of the open-loop loss recovered: ``(J − J_open) / (J_perfect − J_open)``, where it is defined."""
        if self.perfect_knowledge is None:
            return None
        loss = self.perfect_knowledge - float(np.mean(self.runs["open_loop"].J))
        return None if loss <= 0 else float(np.mean(self.runs[policy].J - self.runs["open_loop"].J)) / loss

    def summary(self) -> dict[str, Any]:
        """The content of ``closed_loop.json``."""
        out: dict[str, Any] = {}
        for name, run in self.runs.items():
            mean, ci = run.mean_and_ci()
            out[name] = {"J_mean": mean, "J_ci95": list(ci), "J": run.J.tolist()}
            if name != "open_loop":
                change, change_ci = self.change(name)
                out[name].update(
                    change_from_open_loop=change, change_ci95=list(change_ci), recovered_share=self.recovered(name)
                )
            if run.speed_scale is not None:
                out[name]["speed_scale_replica_0"] = dict(zip(self.problem.state_names, run.speed_scale.tolist()))
        times = self.replan_times
        return {
            "problem": self.problem.name,
            **out,
            "open_loop_exact_J": self.open_loop_exact,
            "perfect_knowledge_J": self.perfect_knowledge,
            "replans": int(times.size),
            "replan_time_s": {
                "median": float(np.median(times)),
                "p95": float(np.percentile(times, 95)),
                "max": float(np.max(times)),
            }
            if times.size
            else None,
            "disturbances": self.disturbances.summary(self.problem),
            "robots": self.robots,
            "replicas": self.replicas,
            "replan_every": self.replan_every,
            "observe": self.observe,
            "seed": self.seed,
            "plan_J_fine": self.plan.J_fine,
            "wall_time_s": self.wall_time_s,
            "spec_sha256": self.problem.sha256,
            "popocp_version": __version__,
        }

    def table(self) -> str:
        """Policy, J mean ± CI, and the change from open loop (Markdown)."""
        lines = [
            "| policy | J (mean over replicas) | 95% CI | change from open loop | loss recovered |",
            "|---|---:|---|---:|---:|",
        ]
        for name, run in self.runs.items():
            mean, (low, high) = run.mean_and_ci()
            if name == "open_loop":
                change, recovered = "–", "–"
            else:
                delta, (dl, dh) = self.change(name)
                change = f"{delta:+.4f} [{dl:+.4f}, {dh:+.4f}]"
                share = self.recovered(name)
                recovered = "–" if share is None else f"{100 * share:.1f}%"
            lines.append(
                f"| {name.replace('_', ' ')} | {mean:.4f} | [{low:.4f}, {high:.4f}] | {change} | {recovered} |"
            )
        extra = []
        if self.open_loop_exact is not None:
            extra.append(f"open-loop plan under the true model (PDE): J = {self.open_loop_exact:.4f}")
        if self.perfect_knowledge is not None:
            extra.append(f"optimum of the true model (PDE): J = {self.perfect_knowledge:.4f}")
        times = self.replan_times
        if times.size:
            extra.append(
                f"{times.size} re-plans: median {np.median(times):.3f} s, p95 "
                f"{np.percentile(times, 95):.3f} s, max {np.max(times):.3f} s"
            )
        return "\n".join(
            [
                (
                    f"disturbances: {self.disturbances.label(self.problem)}; {self.robots:,} robots × "
                    f"{self.replicas} replicas, re-plan every {self.replan_every} intervals, observe "
                    f"{self.observe}"
                ),
                "",
                *lines,
                "",
                *extra,
            ]
        )

    def save(self, directory: str | Path, figures: bool = True) -> Path:
        """Write ``closed_loop.json``, ``controls_closed_loop.csv`` (replica 0's broadcasts) and ``closed_loop.png``.

        The directory appears complete or not at all (:func:`popocp.io.write_directory`).
        """
        problem = self.problem

        def write(staging: Path) -> None:
            write_controls_csv(
                staging / "controls_closed_loop.csv",
                problem.control_names,
                problem.horizon,
                self.runs["closed_loop"].schedule,
            )
            write_controls_csv(
                staging / "controls_open_loop.csv", problem.control_names, problem.horizon, self.plan.controls
            )
            if figures:
                from popocp.plotting.figures import save_figure

                save_figure(self.plot(), staging / "closed_loop.png")
            write_json(staging / "closed_loop.json", {**self.summary(), "files": file_hashes(staging)})

        return write_directory(Path(directory), "closed_loop.json", write)

    def plot(self) -> Figure:
        """The broadcast schedule against the plan, J per replica, and the robots' densities against the plan."""
        from popocp.plotting.closed_loop import closed_loop_figure

        return closed_loop_figure(self)


def _mean_ci(values: np.ndarray) -> tuple[float, tuple[float, float]]:
    """The mean of ``values`` and its 95% interval (:func:`~popocp.analysis.agents.student_interval`)."""
    mean = float(np.mean(values))
    if values.size < 2:
        return mean, (mean, mean)
    standard_error = float(np.std(values, ddof=1)) / math.sqrt(values.size)
    return mean, student_interval(mean, standard_error, values.size)


def closed_loop(
    problem: Problem,
    *,
    robots: int | None = None,
    replicas: int | None = None,
    seed: int | None = None,
    replan_every: int | None = None,
    disturbances: Disturbances | Mapping[str, Any] | Iterable[str] | str | None = (),
    observe: str | None = None,
    estimate: bool | None = None,
    method: str = "direct",
    plan: Result | None = None,
    dt: float | None = None,
    announce: Callable[[str], None] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    dashboard: bool = False,
) -> ClosedLoopStudy:
    """Run open and closed loop on the same robots (see the module docstring).

    Parameters
    ----------
    problem
        The model the operator plans on.
    robots, replicas, seed
        Robots per replica, replicas, and the seed every random stream is spawned from.
    replan_every
        M: re-plan after every M control intervals (at t = M ΔT, 2M ΔT, …).
    disturbances
        How the robots differ from the model: a :class:`~popocp.control.disturbances.Disturbances`, or
        ``KEY=VALUE`` strings or a mapping (:func:`~popocp.control.disturbances.parse_disturbances`), applied
        over the spec's ``closed_loop.disturbances``; default none.
    observe
        ``"full"``: the observer sees every (observed) robot's position and state; ``"positions"``: only
        positions, twice, and infers the states from the displacements.
    estimate
        Also run ``closed_loop_estimated``, which fits a speed factor per state from the observed
        displacements and re-plans on a model with those speeds.

        Each of these six that is None is taken from the spec's ``closed_loop`` section, else from the
        schema's defaults: 100 000 robots, 4 replicas, seed 0, ``replan_every`` 5, ``observe="full"``,
        no ``estimate``.
    method
        How the first plan is found (:func:`popocp.solve`); the re-plans use the paper's projected NCG.
    plan
        The first plan, if already solved (a Result of ``problem``).
    dt
        Time step of the robots' positions where a velocity depends on the position or a state diffuses
        (as :func:`popocp.simulate`).
    announce
        Called with a one-line message before each policy and replica (in this process), or as each replica
        finishes (on Dask), and with the dashboard's link.
    workers, scheduler
        Where the replicas run (:class:`~popocp.studies.executor.Executor`), one task per replica: ``workers``
        local Dask worker processes of one thread each (no more than the replicas), or an existing Dask
        scheduler's address. Default: this process, one replica after the other (``workers=1``). A task
        receives plain data only (the spec, the first plan's controls, the disturbances, the replica's
        :class:`numpy.random.SeedSequence`) and rebuilds the problem and the robots' motion itself; the results
        are put back in replica order, so every number is the same whatever the workers.
    dashboard
        Whether a local cluster serves Dask's dashboard (on 127.0.0.1 only).

    Returns
    -------
    ClosedLoopStudy

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`~popocp.Problem`.
    SpecError
        For a non-positive total initial mass (:func:`~popocp.analysis.agents.initial_mass`), a bad setting
        (:func:`check_settings`), bad disturbances
        (:func:`~popocp.control.disturbances.parse_disturbances`,
        :func:`~popocp.control.disturbances.check_disturbances`), a bad ``workers`` or ``scheduler``
        (:func:`~popocp.studies.executor.check_workers`), or a cluster that cannot be reached.
    RuntimeError
        If a replica raised on a worker (its number and the message): a study with a missing replica is not
        a result.

    Examples
    --------
    >>> study = popocp.closed_loop(problem, robots=20_000, replicas=8, disturbances=["failure_rate=0.2"],
    ...                            workers=4)  # doctest: +SKIP
    >>> study.runs["closed_loop"].J                                                       # doctest: +SKIP
    """
    clock = time.perf_counter()
    problem = checked_problem(problem, "closed_loop()")
    spec: dict[str, Any] = {  # the schema takes 100.0 for an integer, as the spec's other counts do: a whole number
        key: int(value) if isinstance(value, float) and value.is_integer() else value
        for key, value in {**section_defaults("popocp.spec", "closed_loop"), **problem.closed_loop}.items()
    }
    given = {
        "robots": robots,
        "replicas": replicas,
        "seed": seed,
        "replan_every": replan_every,
        "observe": observe,
        "estimate": estimate,
    }
    from_spec = {key for key, value in given.items() if value is None and key in problem.closed_loop}
    robots = spec["robots"] if robots is None else robots
    replicas = spec["replicas"] if replicas is None else replicas
    seed = spec["seed"] if seed is None else seed
    replan_every = spec["replan_every"] if replan_every is None else replan_every
    observe = spec["observe"] if observe is None else observe
    estimate = spec["estimate"] if estimate is None else estimate
    if disturbances is None or isinstance(disturbances, str):  # none, or one KEY=VALUE
        disturbances = () if disturbances is None else (disturbances,)
    if not isinstance(disturbances, (Disturbances, Mapping)):
        items = list(disturbances) if isinstance(disturbances, Iterable) else None
        if items is None or not all(isinstance(item, str) for item in items):
            raise SpecError(
                f"give KEY=VALUE strings, a mapping or a Disturbances (got {disturbances!r})",
                source="closed loop",
                path="disturbances",
            )
        disturbances = items
    if isinstance(disturbances, Disturbances):
        disturbances = check_disturbances(problem, disturbances)
    else:
        pairs = [f"{k}={v}" for k, v in _flat(spec.get("disturbances", {}))]
        if pairs:  # the spec's own, checked alone first, so that an error in them names the spec
            with _blaming_the_spec(problem, ("disturbances",), None):
                parse_disturbances(problem, pairs)
        pairs += (
            [f"{k}={v}" for k, v in _flat(disturbances)] if isinstance(disturbances, Mapping) else list(disturbances)
        )
        disturbances = parse_disturbances(problem, pairs)
    with _blaming_the_spec(problem, (), from_spec):
        check_settings(problem, robots, replicas, replan_every, seed, observe, estimate)
    initial_mass(problem)  # refuses a non-positive mass (no robots to draw) before the plan is solved
    workers = check_workers(1 if workers is None and scheduler is None else workers, scheduler, source="closed loop")
    if workers is not None:  # a local worker per replica at most: the others would have nothing to do
        workers = min(workers, replicas)
    executor = Executor(workers, scheduler, announce=announce, dashboard=dashboard)
    moving = robots * replicas * (3 if estimate else 2)  # every policy's robots, for the limits
    try:
        motion = robot_motion(problem, dt, moving)
    except ValueError as error:
        raise SpecError(str(error), source="closed loop", path="dt") from None
    if plan is None:
        plan = solve(problem, method, announce=announce)
    elif not isinstance(plan, Result) or plan.controls.shape != (problem.intervals, len(problem.controls)):
        shape = getattr(getattr(plan, "controls", None), "shape", None)
        raise SpecError(
            f"must be a Result of this problem, with controls of shape {(problem.intervals, len(problem.controls))} "
            f"(got {type(plan).__name__}{'' if shape is None else f' with {shape}'})",
            source="closed loop",
            path="plan",
        )
    true = true_problem(problem, disturbances)
    open_exact = perfect = None
    if true is not None:
        open_exact = evaluate(true, plan.controls * disturbances.rate_factor).J
        perfect = solve(true, method, announce=announce).J
    policies = ["open_loop", "closed_loop"] + (["closed_loop_estimated"] if estimate else [])
    streams = np.random.SeedSequence(seed).spawn(replicas)
    if scheduler is None and workers == 1:
        found = [
            _replica(
                problem,
                disturbances,
                motion,
                robots,
                stream,
                plan.controls,
                policies,
                replan_every,
                observe,
                announce=announce,
                label=f"replica {r + 1} of {replicas}",
            )
            for r, stream in enumerate(streams)
        ]
    else:
        tasks = [
            {
                "data": problem.data,
                "source": problem.source,
                "disturbances": disturbances,
                "robots": robots,
                "stream": stream,
                "plan": plan.controls,
                "policies": policies,
                "replan_every": replan_every,
                "observe": observe,
                "dt": dt,
                "moving": moving,
            }
            for stream in streams
        ]
        found = _on_executor(executor, tasks, announce)
    outcomes = {p: [replica[p] for replica in found] for p in policies}
    runs = {
        p: PolicyRun(
            J=np.array([o[0] for o in found]),
            schedule=found[0][1],
            snapshots=found[0][2],
            replan_times=tuple(t for o in found for t in o[3]),
            speed_scale=found[0][4],
        )
        for p, found in outcomes.items()
    }
    return ClosedLoopStudy(
        problem,
        disturbances,
        robots,
        replicas,
        seed,
        replan_every,
        observe,
        plan,
        runs,
        open_exact,
        perfect,
        time.perf_counter() - clock,
        true,
    )


def _flat(settings: Mapping[str, Any]) -> list[tuple[str, Any]]:
    """The spec's disturbances as ``KEY=VALUE`` pairs (``speed_factor: {left: 0.8}`` → ``speed_factor.left``)."""
    out: list[tuple[str, Any]] = []
    for key, value in settings.items():
        if isinstance(value, Mapping):
            out += [(f"{key}.{sub}", v) for sub, v in value.items()]
        else:
            out.append((key, value))
    return out


def true_problem(problem: Problem, disturbances: Disturbances) -> Problem | None:
    """The model of the true robots where the disturbance is a model error (speeds, rates), else None.

    A speed factor scales the state's velocity expressions. A rate factor ``f`` is absorbed into the
    controls: with true rates ``w = f u``, the true problem in w has the bounds times f and ε / f², and
    the same J^ε; its optimum commands ``u = w / f``. Failures, lost commands, per-robot spread, partial
    observation and a shifted start have no deterministic model here.
    """
    others = (
        disturbances.speed_spread,
        disturbances.command_loss,
        disturbances.failure_rate,
        1.0 - disturbances.observed_fraction,
        *disturbances.initial_shift,
    )
    if not disturbances.model_is_wrong or any(others):
        return None
    data = dict(problem.data)
    factor = disturbances.rate_factor
    data["states"] = [
        {**s, "velocity": _scaled(s["velocity"], f)} for s, f in zip(problem.data["states"], disturbances.speed_factor)
    ]
    data["controls"] = [
        {
            **c,
            "min": c["min"] * factor,
            "max": c["max"] * factor,
            **({"guess": c["guess"] * factor} if "guess" in c else {}),
        }
        for c in problem.data["controls"]
    ]
    cost = problem.objective.control_cost  # ε u² and ε u for the rates scaled by the factor
    epsilon = cost.epsilon / (factor if isinstance(cost, ControlCostL1) else factor**2)
    if "control_cost" in data.get("objective", {}):
        data["objective"] = {
            **data["objective"],
            "control_cost": {**data["objective"]["control_cost"], "epsilon": epsilon},
        }
    else:
        data["epsilon"] = epsilon
    data.pop("initial_guess", None)
    return problem.with_settings({k: v for k, v in data.items() if k in ("states", "controls", "epsilon", "objective")})


def _scaled(velocity: Any, factor: float) -> Any:
    if factor == 1.0:
        return velocity
    if isinstance(velocity, list):
        return [_scaled(v, factor) for v in velocity]
    return f"({velocity}) * {factor!r}"


#: One policy on one replica: ``(J, broadcast schedule, snapshots, re-plan times, fitted speed scale)``.
Outcome = tuple[float, np.ndarray, np.ndarray, list[float], np.ndarray | None]


def _replica(
    problem: Problem,
    disturbances: Disturbances,
    motion: Motion,
    robots: int,
    stream: np.random.SeedSequence,
    plan: np.ndarray,
    policies: Sequence[str],
    replan_every: int,
    observe: str,
    announce: Callable[[str], None] | None = None,
    label: str = "",
) -> dict[str, Outcome]:
    """Every policy on one replica, its robots drawn from ``stream``: policy → :data:`Outcome`."""
    swarm = _Swarm.draw(problem, disturbances, robots, stream)
    found = {}
    for policy in policies:
        if announce:
            announce(f"{policy.replace('_', ' ')}, {label}")
        found[policy] = _run(problem, disturbances, swarm, plan, policy, replan_every, observe, motion)
    return found


def run_replica(task: Mapping[str, Any]) -> dict[str, Outcome]:
    """One replica in a worker, from plain data (:func:`closed_loop` builds the task): policy → :data:`Outcome`.

    The problem is rebuilt from its spec data and the motion from the problem, so that no CasADi function or
    closure crosses a process; the robots come from the replica's own ``SeedSequence`` as in this process.
    """
    from popocp.spec.problem import build_problem

    problem = build_problem(task["data"], task["source"])
    motion = robot_motion(problem, task["dt"], task["moving"])
    return _replica(
        problem,
        task["disturbances"],
        motion,
        task["robots"],
        task["stream"],
        task["plan"],
        task["policies"],
        task["replan_every"],
        task["observe"],
    )


def _on_executor(
    executor: Executor, tasks: Sequence[Mapping[str, Any]], announce: Callable[[str], None] | None
) -> list[dict[str, Outcome]]:
    """Every replica's outcomes, in replica order, from the tasks run on ``executor``.

    Raises
    ------
    RuntimeError
        At the first replica that raised (its number and what it raised); the others are cancelled.
    """
    found: list[dict[str, Outcome] | None] = [None] * len(tasks)
    with executor:
        for done, (r, value) in enumerate(executor.map(run_replica, tasks, progress="closed loop"), start=1):
            if isinstance(value, TaskError):  # a replica that raised, not a value of the wrong type
                raise RuntimeError(  # noqa: TRY004
                    f"closed loop: replica {r + 1} of {len(tasks)} failed on a worker: {value}"
                )
            found[r] = value
            if announce:
                announce(f"replica {r + 1} done ({done} of {len(tasks)})")
    return found  # type: ignore[return-value]  # every slot is filled: map yields every index once


@dataclass(frozen=True)
class _Swarm:
    """One replica's robots and every exogenous random draw, shared by the policies (common random numbers).

    ``mass`` is the total initial mass of the densities (:func:`~popocp.analysis.agents.initial_mass`): every
    robot stands for ``mass/robots``, so that J and the estimated densities are on the PDE's scale.
    """

    mass: float
    state: np.ndarray
    positions: np.ndarray
    speed: np.ndarray | None
    failure_time: np.ndarray
    streams: dict[str, np.random.SeedSequence]

    @classmethod
    def draw(cls, problem: Problem, disturbances: Disturbances, robots: int, stream: np.random.SeedSequence) -> _Swarm:
        names = ("initial", "spread", "failure", "command", "observe", "jumps")
        streams = dict(zip(names, stream.spawn(len(names))))
        state, positions = initial_robots(problem, robots, np.random.default_rng(streams["initial"]))
        positions = positions + np.asarray(disturbances.initial_shift)
        speed = None
        if disturbances.speed_spread:
            z = np.random.default_rng(streams["spread"]).standard_normal(robots)
            speed = np.maximum(1.0 + disturbances.speed_spread * z, MIN_SPEED_MULTIPLIER)
        failure = np.full(robots, np.inf)
        if disturbances.failure_rate:
            failure = np.random.default_rng(streams["failure"]).exponential(1.0 / disturbances.failure_rate, robots)
        return cls(initial_mass(problem), state, positions, speed, failure, streams)


def _run(
    problem: Problem,
    disturbances: Disturbances,
    swarm: _Swarm,
    plan: np.ndarray,
    policy: str,
    replan_every: int,
    observe: str,
    motion: Motion,
) -> Outcome:
    """One policy on one replica: ``(J, broadcast schedule, snapshots, re-plan times, fitted speed scale)``."""
    interval, intervals = problem.interval, problem.intervals
    robots = swarm.state.size
    motion = motion.scaled(disturbances.speed_factor)
    # a shifted start is put on the domain like a move (wrapped, clamped to a wall); off an outflow wall it is lost
    state, positions = swarm.state.copy(), motion.confine(swarm.positions.copy())
    coordinates = list(positions.T)
    alive = inside(coordinates, problem.domain)
    disc = problem.discretize()
    objective = problem.objective.on(disc, interval)
    rng = {name: np.random.default_rng(swarm.streams[name]) for name in ("command", "observe", "jumps")}
    model = problem.model
    plan = plan.copy()
    received = np.zeros(robots, dtype=np.int64)  # index of the last broadcast each robot received
    rates: list[np.ndarray] = []
    snapshot_at = sorted({round(f * intervals) for f in SNAPSHOT_FRACTIONS})
    snapshots = []
    replan_times: list[float] = []
    delta = LOOK_FRACTION * interval
    looks = policy != "open_loop" and (observe == "positions" or policy == "closed_loop_estimated")
    fit: tuple[np.ndarray, np.ndarray] | None = None
    before = np.empty((robots, problem.dimension))  # positions at the first look, δ before a re-plan
    for k in range(intervals):
        t = k * interval
        if policy != "open_loop" and k and k % replan_every == 0:
            seen = alive & (rng["observe"].random(robots) < disturbances.observed_fraction)
            states = state[seen]
            if looks:
                displacement = shortest_displacements(
                    problem, np.stack([c[seen] for c in coordinates], axis=1) - before[seen]
                )
                if observe == "positions":
                    states = infer_states(problem, displacement, delta)
                if policy == "closed_loop_estimated":
                    fit = fit_speed_scale(problem, states, displacement, delta, fit)
            density = swarm.mass * estimate_density(
                problem, states, [c[seen] for c in coordinates], robots, disturbances.observed_fraction
            )
            start = time.perf_counter()
            plan[k:] = _replan(problem, disc, objective, density, k, plan[k:], None if fit is None else fit[0])
            replan_times.append(time.perf_counter() - start)
        rates.append(model.switching_matrix(disturbances.rate_factor * plan[k]))
        if k:
            got = rng["command"].random(robots) >= disturbances.command_loss
            received[got] = k
        stacked = np.array(rates)
        next_look = looks and (k + 1) % replan_every == 0 and k + 1 < intervals
        for start, length in ((t, interval - delta), (t + interval - delta, delta)) if next_look else ((t, interval),):
            if next_look and start > t:
                before = np.stack(coordinates, axis=1).copy()
            advance(
                state,
                coordinates,
                alive,
                stacked,
                motion,
                problem,
                rng["jumps"],
                groups=received,
                speed=swarm.speed,
                duration=np.clip(swarm.failure_time - start, 0.0, length),
                responsive=swarm.failure_time > start,
            )
        if k + 1 in snapshot_at:
            snapshots.append(
                swarm.mass
                * estimate_density(problem, state[alive], [c[alive] for c in coordinates], robots, 1.0).reshape(
                    len(problem.states), -1
                )
            )
    values = problem.objective.of_robots(state, coordinates, alive)  # plan now holds what was broadcast
    return swarm.mass * float(values.mean()), plan, np.array(snapshots), replan_times, None if fit is None else fit[0]


def _replan(
    problem: Problem,
    disc: Discretization,
    objective: DiscreteObjective,
    density: np.ndarray,
    start: int,
    warm: np.ndarray,
    speed_scale: np.ndarray | None,
) -> np.ndarray:
    """The optimum of the remaining intervals from ``density``, by projected NCG warm-started from ``warm``."""
    remaining = problem.intervals - start
    scale = None if speed_scale is None else tuple(float(s) for s in speed_scale)
    steps = disc.rk4_steps(problem.interval, speed_scale=speed_scale)
    if speed_scale is None and problem.transcription.steps_per_interval is not None:
        steps = problem.transcription.steps_per_interval
    reduced = ReducedProblem(
        disc, remaining, remaining * problem.interval, objective, steps, initial=density, speed_scale=scale
    )
    return projected_ncg(reduced, warm, NCGOptions(**problem.solver.ncg)).controls


def shortest_displacements(problem: Problem, displacements: np.ndarray) -> np.ndarray:
    """``(robots, D)`` displacements between the observer's two looks, each periodic axis's taken the short way
    round its ring (a robot that crossed the seam moved a little, not nearly the whole length back)."""
    for axis, (kind, (low, high)) in enumerate(zip(problem.boundaries, problem.domain)):
        if kind == "periodic":
            length = high - low
            displacements[:, axis] = (displacements[:, axis] + length / 2) % length - length / 2
    return displacements


@contextmanager
def _blaming_the_spec(problem: Problem, prefix: tuple[str, ...], keys: set[str] | None) -> Iterator[None]:
    """Re-raise a :class:`SpecError` about a setting that came from the spec's ``closed_loop`` section as an
    error at its key and line there (``closed_loop.<prefix>.<path>``): those of ``keys``, or any if None."""
    try:
        yield
    except SpecError as error:
        path = tuple(error.path.split(".")) if error.path else ()
        if keys is not None and (not path or path[0] not in keys):
            raise
        raise problem.error(("closed_loop", *prefix, *path), error.reason) from None


def check_settings(
    problem: Problem, robots: int, replicas: int, replan_every: int, seed: int, observe: str, estimate: bool
) -> None:
    """Refuse settings of :func:`closed_loop` before anything runs (and a stationary design, which has no horizon).

    Raises
    ------
    SpecError
        One line naming the setting and what is allowed.
    """
    if problem.stationary:
        raise problem.error(
            ("horizon",),
            "a stationary design has no horizon to re-plan over; give a finite horizon for a closed loop",
        )
    counts: tuple[tuple[str, object], ...] = (
        ("robots", robots),
        ("replicas", replicas),
        ("replan_every", replan_every),
        ("seed", seed),
    )
    for name, count in counts:
        if not whole_number(count):
            raise SpecError(f"must be a whole number (got {count!r})", source="closed loop", path=name)
    if not isinstance(estimate, bool):
        raise SpecError(f"must be true or false (got {estimate!r})", source="closed loop", path="estimate")
    checks = [
        ("robots", 1 <= robots <= MAX_ROBOTS, f"from 1 to {MAX_ROBOTS:,}", robots),
        ("replicas", 1 <= replicas <= MAX_REPLICAS, f"from 1 to {MAX_REPLICAS:,}", replicas),
        (
            "replan_every",
            1 <= replan_every <= problem.intervals,
            f"from 1 to the {problem.intervals} intervals",
            replan_every,
        ),
        ("seed", seed >= 0, ">= 0", seed),
        ("observe", observe in ("full", "positions"), "full or positions", observe),
        (
            "replicas",
            robots * replicas <= MAX_ROBOT_REPLICAS,
            f"at most {MAX_ROBOT_REPLICAS:.0e} robots × replicas in all",
            f"{robots:,} × {replicas:,}",
        ),
    ]
    for name, ok, allowed, value in checks:
        if not ok:
            raise SpecError(f"must be {allowed} (got {value!r})", source="closed loop", path=name)
    if observe == "positions" or estimate:
        check_states_distinguishable(problem, "--observe positions" if observe == "positions" else "--estimate")
