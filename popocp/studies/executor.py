"""Where independent tasks run: in this process, on a local Dask cluster, or on an existing one.

popocp does not schedule work itself. A study of many problems (:mod:`popocp.studies.sweep`), the replicas of a
closed loop (:func:`popocp.closed_loop`) and the chunks of a large Monte Carlo (:func:`popocp.simulate`) are
lists of independent tasks, and an :class:`Executor` runs them:

- ``workers=1``: one after the other in this process, without Dask;
- ``workers=N``: on a :class:`distributed.LocalCluster` of N worker *processes* of one thread each;
- ``scheduler="tcp://host:8786"``: on an existing Dask cluster (started by ``dask scheduler`` /
  ``dask worker``, or by ``dask-jobqueue`` on Slurm or PBS), whose dashboard link is announced. A scheduler
  that does not answer within Dask's ``distributed.comm.timeouts.connect`` (30 s by default; set it in Dask's
  configuration, e.g. ``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=5s``) is an error.

A local cluster serves Dask's dashboard only when asked (``dashboard=True``, ``--dashboard``), and then on this
machine alone (``127.0.0.1``, a free port). Dask's own default listens on every network interface, and starting
it (bokeh) made a local cluster take 1.8 s to start instead of 0.9 s on the development machine; the progress
bar shows a sweep's progress without it.

Some of Dask's defaults slow popocp's solves, and a local cluster runs without them
(:data:`LOCAL_WORKER_CONFIG`):

- ``MALLOC_TRIM_THRESHOLD_=65536`` (``distributed.nanny.pre-spawn-environ``) makes glibc return freed memory to
  the system at once, and setting it also fixes glibc's mmap threshold at 128 KiB: the larger arrays of a solve
  are then mapped and unmapped afresh, and a one-start solve of the paper's problem took 2.3x as long (one run
  on the development machine: 1.18 million page faults instead of 2,300);
- the statistical profiler (``distributed.worker.profile.enabled``) samples every Python stack each 10 ms, which
  took the GIL often enough to make a solve 1.5-2x slower;
- the event loops' 20 ms tick, the 0.5 s system monitor and the 0.1 s memory monitor wake every worker and the
  scheduler often; on two cores their CPU time is taken from the solves, so they tick once a second here;
- each worker process is *spawned*: a fresh interpreter that imports Dask, and then, with its first task,
  popocp's solve stack, CasADi and matplotlib, about 1.5 s before its first solve. On Linux a local
  cluster's workers are instead forked from multiprocessing's *fork server* (:func:`start_fork_server`), which
  imports :data:`WORKER_PRELOAD` and pyplot once, while this process starts the scheduler. The fork server is a
  single-threaded process, so forking from it is safe, and each worker starts with those modules loaded.

Start remote workers without ``MALLOC_TRIM_THRESHOLD_`` and without the profiler, for example with
``distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null`` and ``distributed.worker.profile.enabled:
false`` in their Dask configuration; :class:`Executor` announces when a cluster's workers have the variable set.

Ipopt's linear solver MUMPS is not thread-safe, so a worker runs one task at a time: a local cluster has one
thread per process, and the tasks are plain functions of plain data (a spec as a dict, controls as arrays). The
CasADi functions are built inside the worker, never sent. Set ``OMP_NUM_THREADS=1`` where a remote worker starts
(the local cluster's processes inherit it from here).

A local cluster logs only Dask's critical messages: a worker whose last heartbeat met the scheduler closing
printed a traceback at the end of a good sweep (about one run in thirty here), and what a user needs to know
reaches them as a task's error or a worker's retry. A task that raises is reported as a :class:`TaskError` (its
type and message), not re-raised, so one failed task does not stop the others. A task whose worker dies is
rescheduled by Dask on another worker (the scheduler's ``distributed.scheduler.allowed-failures`` times, 3 by
default).

Dask is an optional extra: ``pip install 'popocp[dask]'``.
"""

from __future__ import annotations

import heapq
import importlib.util
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType
from typing import Any, Self

from popocp.errors import SpecError, whole_number

#: How to install the optional parallel engine, quoted in every message that needs it.
INSTALL_HINT = "pip install 'popocp[dask]' (or: pip install 'dask[distributed]')"

#: Most worker processes of a local cluster.
MAX_WORKERS = 256

#: Dask settings of a local cluster (module docstring). None unsets the variable that Dask's nanny would set
#: before it starts a worker, so that glibc trims memory by its own rules.
LOCAL_WORKER_CONFIG: dict[str, Any] = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
}

#: Where a local cluster's scheduler serves HTTP (its health and metrics, and the dashboard when asked): this
#: machine only, on a free port. Dask's default is port 8787 (on every interface for ``":8787"``).
LOCAL_DASHBOARD = "127.0.0.1:0"

#: What a local cluster's fork server imports before it forks the first worker (module docstring): Dask and the
#: solve stack with CasADi (imported lazily elsewhere); pyplot, for the figures a case draws, is added by
#: :func:`start_fork_server` (:data:`popocp.plotting.figures.PYPLOT`).
WORKER_PRELOAD = (
    "popocp.studies.interrupts",  # first: a Ctrl-C at the terminal then ends the server and its workers quietly
    "distributed",
    "casadi",
    "popocp.optimize.solve",
    "popocp.studies.tasks",
)


def start_fork_server() -> bool:
    """Start multiprocessing's fork server with :data:`WORKER_PRELOAD` and pyplot, on Linux.

    It returns at once; the server imports the modules in its own process. Its environment is this process's
    now (``OMP_NUM_THREADS`` and ``MPLBACKEND`` are set before), and its workers inherit it. A fork server that
    already runs in this process (one started earlier, here or by other code) is used as it is: its workers
    import what they need at their first task, as spawned ones do.

    A Ctrl-C at the terminal reaches every process of the foreground group: the server and its workers then
    end at once and quietly (:mod:`popocp.studies.interrupts`), and this process stops the cluster. The server
    starts with ``SIGINT`` blocked and :data:`~popocp.studies.interrupts.LOCAL_CLUSTER_VARIABLE` set; this
    process blocks it only while it starts the server, for a few milliseconds (a Ctrl-C then is delivered when
    it unblocks), and sets the variable only for that time.

    Returns
    -------
    bool
        Whether local workers are to be forked from it. False elsewhere: CPython spawns processes by default
        on macOS, where forking after system libraries have started is unsafe, and Windows has no fork.
    """
    if not sys.platform.startswith("linux") or "forkserver" not in multiprocessing.get_all_start_methods():
        return False
    from multiprocessing import forkserver, resource_tracker

    from popocp.plotting.figures import PYPLOT
    from popocp.studies.interrupts import LOCAL_CLUSTER_VARIABLE

    forkserver.set_forkserver_preload([*WORKER_PRELOAD, PYPLOT])
    resource_tracker.ensure_running()  # first: starting its process unblocks SIGINT here, and the server starts it
    shielded = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})  # the server inherits the mask
    outside = os.environ.get(LOCAL_CLUSTER_VARIABLE)  # set already in a cluster's worker, else None
    os.environ[LOCAL_CLUSTER_VARIABLE] = "1"
    try:
        forkserver.ensure_running()
    finally:
        if outside is None:
            del os.environ[LOCAL_CLUSTER_VARIABLE]
        else:
            os.environ[LOCAL_CLUSTER_VARIABLE] = outside
        signal.pthread_sigmask(signal.SIG_SETMASK, shielded)
    return True


@contextmanager
def _interrupt_deferred() -> Iterator[list[bool]]:
    """Hold a first Ctrl-C back until the block ends; the list it yields is then ``[True]``. A second one raises.

    A local cluster interrupted while it starts could not be closed: ``LocalCluster()`` had not returned it,
    and Dask's own clean-up at exit failed on its half-started workers with a traceback. In a thread other
    than the main one (where Python runs no signal handlers) the block runs as it is.
    """
    interrupted: list[bool] = []
    if threading.current_thread() is not threading.main_thread():
        yield interrupted
        return

    def hold(signum: int, frame: FrameType | None) -> None:
        if interrupted:
            raise KeyboardInterrupt
        interrupted.append(True)
        sys.stderr.write("popocp: stopping as soon as the local cluster can be closed (Ctrl-C again: at once)\n")

    previous = signal.signal(signal.SIGINT, hold)
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)


@dataclass(frozen=True)
class TaskError:
    """What a task raised, in place of its value: the exception's type name and its one-line message."""

    kind: str
    message: str

    def __str__(self) -> str:
        return f"{self.kind}: {self.message}"


def cores() -> int:
    """The CPU cores this process may use (its affinity where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


def dask_available() -> bool:
    """Whether ``dask.distributed`` can be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def default_workers() -> int:
    """The number of cores when Dask is installed, else 1 (in-process)."""
    return cores() if dask_available() else 1


def check_workers(workers: int | None, scheduler: str | None, source: str = "command line") -> int | None:
    """Check ``workers`` and ``scheduler`` before anything runs; return the worker count (None with a scheduler).

    Raises
    ------
    SpecError
        For both given, a count outside 1 … :data:`MAX_WORKERS`, an empty address, or more than one worker
        (or a scheduler) without Dask installed, whose message says how to install it.
    """
    if workers is not None and not whole_number(workers):
        raise SpecError(f"--workers must be a whole number (got {workers!r})", source=source)
    if scheduler is not None and not isinstance(scheduler, str):
        raise SpecError(
            f"--scheduler must be an address such as tcp://127.0.0.1:8786 (got {scheduler!r})", source=source
        )
    if workers is not None and scheduler is not None:
        raise SpecError("give --workers or --scheduler, not both", source=source)
    if scheduler is not None:
        if not scheduler.strip():
            raise SpecError("--scheduler: the address is empty (e.g. tcp://127.0.0.1:8786)", source=source)
        if not dask_available():
            raise SpecError(f"--scheduler needs Dask: {INSTALL_HINT}", source=source)
        return None
    if workers is None:
        return default_workers()
    if not 1 <= workers <= MAX_WORKERS:
        raise SpecError(f"--workers must be from 1 to {MAX_WORKERS} (got {workers})", source=source)
    if workers > 1 and not dask_available():
        raise SpecError(
            f"--workers {workers} needs Dask: {INSTALL_HINT}; --workers 1 runs in this process", source=source
        )
    return workers


class Executor:
    """Runs tasks in this process, on a local Dask cluster or on an existing Dask scheduler.

    Use it as a context manager; the cluster (if any) starts on entry and stops on exit, also on Ctrl-C.
    :meth:`map` runs independent tasks; :meth:`queue` takes tasks that depend on earlier ones' values.

    Parameters
    ----------
    workers
        Worker processes of a local cluster (one thread each); 1 runs in this process without Dask.
        Default: :func:`default_workers`.
    scheduler
        Address of an existing Dask scheduler instead (``tcp://host:port``).
    announce
        Called with one line: where the tasks run, and the dashboard's link when there is one.
    dashboard
        Serve Dask's dashboard for a local cluster, on ``127.0.0.1`` only (module docstring); its link is
        announced. It needs bokeh (in the ``dask`` extra). An existing cluster's (``scheduler``) is announced
        whatever this says; in this process there is none, and ``announce`` says so at once.

    Raises
    ------
    SpecError
        For bad ``workers`` or ``scheduler`` (:func:`check_workers`), or a local cluster's ``dashboard``
        without bokeh installed.

    Examples
    --------
    >>> with Executor(workers=1) as executor:
    ...     sorted(value for _, value in executor.map(abs, [-2, 1]))
    [1, 2]
    """

    def __init__(
        self,
        workers: int | None = None,
        scheduler: str | None = None,
        announce: Callable[[str], None] | None = None,
        *,
        dashboard: bool = False,
    ):
        self.workers = check_workers(workers, scheduler, source="Executor")
        self.scheduler = scheduler
        self.announce = announce
        self.dashboard = dashboard
        if dashboard and self.parallel and scheduler is None and importlib.util.find_spec("bokeh") is None:
            raise SpecError(
                "needs bokeh, which is not installed: pip install 'popocp[dask]' (or pip install bokeh)",
                source="--dashboard",
            )
        if dashboard and not self.parallel and announce is not None:
            announce("no dashboard: the tasks run in this process (a dashboard is a local cluster's)")
        self._client: Any = None
        self._cluster: Any = None
        self._config: Any = None

    @property
    def parallel(self) -> bool:
        """Whether tasks run on Dask (not in this process)."""
        return self.scheduler is not None or (self.workers or 1) > 1

    @property
    def dashboard_link(self) -> str | None:
        """The Dask dashboard's address while a cluster is in use; None in this process or when a local cluster
        serves none."""
        if self._client is None or (self._cluster is not None and not self.dashboard):
            return None
        link: str | None = self._client.dashboard_link
        return link

    def __enter__(self) -> Self:
        if not self.parallel:
            return self
        os.environ.setdefault("OMP_NUM_THREADS", "1")  # the local workers inherit it: one thread per solve
        os.environ.setdefault("MPLBACKEND", "Agg")
        config = dict(LOCAL_WORKER_CONFIG)
        if self.scheduler is None and start_fork_server():  # first: it imports while Dask is imported here
            config["distributed.worker.multiprocessing-method"] = "forkserver"
        import dask
        from distributed import Client, LocalCluster

        self._config = dask.config.set(config)
        self._config.__enter__()

        try:
            if self.scheduler is not None:
                self._client = Client(self.scheduler)  # waits distributed.comm.timeouts.connect (30 s)
            else:
                with _interrupt_deferred() as interrupted:
                    try:
                        self._cluster = LocalCluster(
                            n_workers=self.workers,
                            threads_per_worker=1,
                            processes=True,
                            dashboard_address=LOCAL_DASHBOARD,  # the scheduler's HTTP server, in any case
                            scheduler_kwargs={"dashboard": self.dashboard},
                            silence_logs=logging.CRITICAL,  # not a worker's heartbeat racing the scheduler's close
                        )
                        self._client = Client(self._cluster)
                    except Exception:
                        if not interrupted:  # else the Ctrl-C ended the workers as they started: it is the cause
                            raise
                if interrupted:
                    raise KeyboardInterrupt
        except (OSError, TimeoutError, ValueError) as error:
            self.__exit__(None, None, None)
            where = f"scheduler {self.scheduler}" if self.scheduler else f"a local cluster of {self.workers} workers"
            raise SpecError(
                f"cannot reach {where}: {str(error).splitlines()[0] if str(error) else type(error).__name__}",
                source="--scheduler" if self.scheduler else "--workers",
            ) from None
        except BaseException:  # Ctrl-C while the cluster starts: stop what started, restore the configuration
            self.__exit__(None, None, None)
            raise
        if self.announce is not None:
            where = f"scheduler {self.scheduler}" if self.scheduler else f"{self.workers} local worker processes"
            link = self.dashboard_link
            self.announce(f"running on {where}" + (f"; dashboard {link}" if link else ""))
            trimming = self._malloc_trimming()
            if trimming:
                self.announce(
                    f"note: the workers run with MALLOC_TRIM_THRESHOLD_={','.join(trimming)} (Dask sets 65536 by "
                    "default), which makes solves up to 2x slower; start them without it (see popocp.studies.executor)"
                )
        return self

    def _malloc_trimming(self) -> list[str]:
        """The workers' values of ``MALLOC_TRIM_THRESHOLD_`` where set; [] if they cannot be asked (only a note)."""
        try:
            found = self._client.run(os.getenv, "MALLOC_TRIM_THRESHOLD_")
        except Exception:  # noqa: BLE001 - a worker that cannot answer only costs the note
            return []
        return sorted({value for value in found.values() if value is not None})

    def __exit__(self, *exc: object) -> None:
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        if self._config is not None:
            self._config.__exit__(None, None, None)
        self._client = self._cluster = self._config = None

    def map(
        self, function: Callable[[Any], Any], items: Sequence[Any], *, progress: str | None = None
    ) -> Iterator[tuple[int, Any]]:
        """Run ``function(item)`` for every item; yield ``(index, value)`` as each finishes.

        ``value`` is a :class:`TaskError` where the task raised (KeyboardInterrupt and SystemExit propagate).
        In this process the tasks run in order; on Dask in any order. With ``progress``, a progress bar
        (tqdm) with that label is shown on a terminal's standard error.
        """
        with self.queue(len(items), progress=progress) as queue:
            for item in items:
                queue.submit(function, item)
            for index, value in queue:
                queue.advance()
                yield index, value

    def queue(self, total: int, *, progress: str | None = None) -> TaskQueue:
        """A :class:`TaskQueue` on this executor, for tasks that are submitted as earlier ones finish.

        Parameters
        ----------
        total
            The length of the progress bar, which :meth:`TaskQueue.advance` moves: a unit of work (a sweep's
            case) may take several tasks.
        progress
            The progress bar's label; None: no bar.

        Returns
        -------
        TaskQueue

        Raises
        ------
        RuntimeError
            For a parallel executor outside its ``with`` block.
        """
        if self.parallel and self._client is None:
            raise RuntimeError("Executor.queue runs on Dask only inside 'with Executor(...)'")
        return TaskQueue(self._client, total, progress)


class TaskQueue:
    """Tasks that may depend on the values of earlier ones: submit some, and submit more as they finish.

    Use it as a context manager (from :meth:`Executor.queue`); on exit the tasks still pending are cancelled.
    Iterating yields ``(number, value)`` as tasks finish (number: the order of :meth:`submit`), until none
    is pending, including those submitted meanwhile. ``value`` is a :class:`TaskError` where the task raised.
    Among the tasks waiting for a worker, the one of highest ``priority`` starts first, and of equal
    priority the one submitted first. In this process the tasks run one at a time, in that order, as the
    iteration reaches them.

    Examples
    --------
    >>> with Executor(workers=1) as executor, executor.queue(2) as queue:
    ...     first = queue.submit(abs, -3)
    ...     values = {}
    ...     for number, value in queue:
    ...         values[number] = value
    ...         if number == first:
    ...             _ = queue.submit(abs, -value - 1)
    >>> values
    {0: 3, 1: 4}
    """

    def __init__(self, client: Any, total: int, progress: str | None):
        from tqdm import tqdm

        self._client = client
        self._bar = tqdm(total=total, desc=progress, unit="task", disable=None if progress else True, leave=False)
        self._waiting: list[tuple[int, int, Callable[[Any], Any], Any]] = []  # in this process: a heap
        self._futures: dict[int, Any] = {}  # on Dask: number → future
        self._numbers: dict[str, int] = {}  # future key → number
        self._finished: Any = None
        self._submitted = 0

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.cancel(list(self._futures))
        finally:
            self._waiting.clear()
            self._bar.close()

    def submit(self, function: Callable[[Any], Any], item: Any, *, priority: int = 0) -> int:
        """Queue ``function(item)``.

        Parameters
        ----------
        function, item
            The task: a function of one argument, both picklable for Dask.
        priority
            Tasks of higher priority start first (Dask's ``priority``).

        Returns
        -------
        int
            The task's number, the one iteration yields with its value.
        """
        number, self._submitted = self._submitted, self._submitted + 1
        if self._client is None:
            heapq.heappush(self._waiting, (-priority, number, function, item))
            return number
        from distributed import as_completed

        future = self._client.submit(_guarded, function, item, pure=False, priority=priority)
        self._futures[number], self._numbers[future.key] = future, number
        if self._finished is None:
            self._finished = as_completed([future], loop=self._client.loop)
        else:
            self._finished.add(future)
        return number

    def cancel(self, numbers: Iterable[int]) -> None:
        """Cancel these tasks if they have not finished; iteration will not yield them."""
        numbers = set(numbers)
        if self._client is None:
            self._waiting = [task for task in self._waiting if task[1] not in numbers]
            heapq.heapify(self._waiting)
            return
        futures = [self._futures.pop(number) for number in numbers if number in self._futures]
        if futures:
            self._client.cancel(futures)

    def advance(self) -> None:
        """Move the progress bar by one unit of work."""
        self._bar.update()

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        if self._client is None:
            while self._waiting:
                _, number, function, item = heapq.heappop(self._waiting)
                yield number, _guarded(function, item)
            return
        from distributed import KilledWorker

        while self._finished is not None and not self._finished.is_empty():
            future = next(self._finished)
            number = self._numbers.pop(future.key)
            if self._futures.pop(number, None) is None:  # cancelled
                continue
            try:
                value = future.result()
            except KilledWorker as error:  # its workers died more often than the scheduler allows
                value = TaskError("KilledWorker", str(error).splitlines()[0])
            yield number, value


def _guarded(function: Callable[[Any], Any], item: Any) -> Any:
    """``function(item)``, or a :class:`TaskError` for what it raised (the first line of its message).

    On one thread: beside the other tasks of a worker, and the other workers, more threads only compete.
    """
    from popocp.optimize.reduced import use_threads

    try:
        with use_threads(1):
            return function(item)
    except Exception as error:  # noqa: BLE001 - reported per task, never swallowed: the caller sees it
        lines = str(error).splitlines()
        return TaskError(type(error).__name__, lines[0] if lines else "")
