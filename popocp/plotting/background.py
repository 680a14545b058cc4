"""Figures drawn in a second process while this one solves (:class:`FigureProcess`).

A ``popocp solve`` that ends in figures spends about a second on them in its own process:
importing pyplot (about 0.5 s) and drawing (about 0.35 s for the paper's two figures). A
thread that imports pyplot ahead (:func:`popocp.plotting.figures.preload`) holds the GIL for
most of that import, so it slows the solve by about as much as it saves. With a second core,
a worker process imports pyplot while this process solves, and draws the figures while this
process writes the other files of the result.

The CLI forks the worker as it starts to solve (:func:`figure_process`): the fork has the spec
already loaded and imports only pyplot, and unlike a spawned process it does not import the
caller's main module again.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from concurrent.futures import Future
from types import TracebackType
from typing import Any, Self

from popocp.plotting.figures import PYPLOT

#: What the worker imports before its first task: pyplot, and what it needs to unpickle and draw a Result.
WORKER_IMPORTS = (PYPLOT, "popocp.plotting.figures", "popocp.optimize.result")


class FigureProcess:
    """One worker process that has pyplot loaded, for drawing figures beside a solve.

    Use it as a context manager, made before the solve; :meth:`submit` runs a function there. On
    leaving, it waits for its tasks and stops the worker. The worker ignores Ctrl-C: this process
    handles the interrupt, and stops the worker as it leaves.

    Parameters
    ----------
    start_method
        How :mod:`multiprocessing` starts the worker: ``"spawn"`` (a fresh interpreter; it imports the
        caller's main module, which must then be guarded by ``if __name__ == "__main__"``) or, where it
        is safe, ``"fork"`` (see :func:`figure_process`).

    Examples
    --------
    >>> with FigureProcess() as drawer:  # doctest: +SKIP
    ...     result = popocp.solve(problem)
    ...     result.save("runs/paper", drawer=drawer)
    """

    def __init__(self, start_method: str = "spawn") -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        context = multiprocessing.get_context(start_method)
        self._executor = ProcessPoolExecutor(1, mp_context=context, initializer=_prepare_worker)
        self._executor.submit(int)  # the pool starts its process on the first task: now, so that pyplot loads now

    def submit(self, function: Callable[..., Any], *arguments: Any) -> Future[Any]:
        """Run ``function(*arguments)`` in the worker; the arguments and the result are pickled."""
        return self._executor.submit(function, *arguments)

    def close(self) -> None:
        """Wait for the tasks that run, drop those that wait, and stop the worker."""
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()


def figure_process() -> FigureProcess | None:
    """A forked :class:`FigureProcess` where that is safe and helps, else None (draw in this process).

    It needs a second CPU for this process, Linux (macOS has fork, but forking a process that has
    loaded its system frameworks is unsafe there), and this thread alone in the process (a fork copies
    only the thread that forks, not the locks other threads hold).
    """
    import threading

    if not sys.platform.startswith("linux") or threading.active_count() > 1:
        return None
    return FigureProcess("fork") if len(os.sched_getaffinity(0)) > 1 else None


def _prepare_worker() -> None:
    """In the worker: ignore Ctrl-C (the parent handles it) and import :data:`WORKER_IMPORTS`."""
    import signal

    from popocp.plotting.figures import import_quietly

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in WORKER_IMPORTS:
        import_quietly(name)
