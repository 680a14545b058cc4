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

The worker is this process's alone, and goes with it: it is killed, not waited for, when the
``with`` block ends in an error or Ctrl-C (so a second Ctrl-C has nothing left to interrupt),
it ends when its pipe to this process closes, and on Linux the kernel kills it when this
process dies, even by ``SIGKILL``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from multiprocessing.connection import Connection
from types import TracebackType
from typing import Any, Self

from popocp.plotting.figures import PYPLOT

#: What the worker imports before its first task: pyplot, and what it needs to unpickle and draw a Result.
WORKER_IMPORTS = (PYPLOT, "popocp.plotting.figures", "popocp.optimize.result")


class FigureProcessGone(RuntimeError):
    """The worker of a :class:`FigureProcess` stopped (killed, or out of memory) before it answered."""


class Drawing:
    """A task sent to a :class:`FigureProcess`: :meth:`result` waits for its answer."""

    def __init__(self, process: FigureProcess) -> None:
        self._process = process
        self._answer: tuple[bool, Any] | None = None

    def done(self) -> bool:
        """Whether the answer has been received (by :meth:`result`, this task's or a later one's)."""
        return self._answer is not None

    def result(self) -> Any:
        """The function's value; its exception if it raised; :class:`FigureProcessGone` if the worker stopped."""
        self._process._receive_until(self)
        assert self._answer is not None
        succeeded, value = self._answer
        if not succeeded:
            raise value
        return value

    def _answered(self, answer: tuple[bool, Any]) -> None:
        self._answer = answer


class FigureProcess:
    """One worker process that has pyplot loaded, for drawing figures beside a solve.

    Use it as a context manager, made before the solve; :meth:`submit` runs a function there, and
    the worker takes the tasks in order. Leaving the block normally waits for the tasks and stops
    the worker; leaving it by an error or Ctrl-C kills the worker (:meth:`kill`). The worker
    ignores Ctrl-C: this process handles the interrupt.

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

        context: Any = multiprocessing.get_context(start_method)  # typeshed: a BaseContext, which has no Process
        self._connection, theirs = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(theirs, self._connection, os.getpid()), name="popocp-figures", daemon=True
        )
        self._process.start()  # it imports pyplot now, while this process goes on
        theirs.close()
        self._waiting: list[Drawing] = []

    @property
    def pid(self) -> int | None:
        """The worker's process id."""
        return self._process.pid

    def submit(self, function: Callable[..., Any], *arguments: Any) -> Drawing:
        """Run ``function(*arguments)`` in the worker; the arguments and the result are pickled.

        Raises
        ------
        FigureProcessGone
            If the worker has stopped.
        """
        try:
            self._connection.send((function, arguments))
        except (OSError, EOFError):
            raise FigureProcessGone("the figure process has stopped") from None
        drawing = Drawing(self)
        self._waiting.append(drawing)
        return drawing

    def _receive_until(self, drawing: Drawing) -> None:
        """Take the worker's answers, in order, until ``drawing`` has one (each task has one)."""
        while not drawing.done():
            first = self._waiting[0]
            try:
                answer = self._connection.recv()
            except (OSError, EOFError):
                for waiting in self._waiting:
                    waiting._answered((False, FigureProcessGone("the figure process stopped before it answered")))
                self._waiting.clear()
                return
            self._waiting.pop(0)
            first._answered(answer)

    def kill(self) -> None:
        """Stop the worker at once (``SIGKILL``), whatever it is doing; its tasks get no answer."""
        self._process.kill()
        self._process.join()
        self._connection.close()

    def close(self) -> None:
        """Wait for the tasks sent, then stop the worker (killed if this is interrupted)."""
        if self._connection.closed:
            return
        try:
            if self._waiting:
                self._receive_until(self._waiting[-1])
            if self._process.is_alive():
                self._connection.send(None)
                self._process.join()
            self._connection.close()
        except BaseException:
            self.kill()
            raise

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        if error is None:
            self.close()
        elif not self._connection.closed:
            self.kill()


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


def _serve(connection: Connection, parents: Connection, parent: int) -> None:
    """The worker: end with this process's parent, ignore Ctrl-C, import :data:`WORKER_IMPORTS`, run the tasks.

    ``parents`` is the parent's end of the pipe, which a forked worker holds a copy of: closed here, so
    that the pipe closes when the parent goes.
    """
    import signal

    from popocp.plotting.figures import import_quietly

    parents.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: killed when the parent dies
    if os.getppid() != parent:  # it died before that
        return
    for name in WORKER_IMPORTS:
        import_quietly(name)
    while True:
        try:
            task = connection.recv()
        except (OSError, EOFError):  # the parent has gone
            return
        if task is None:
            return
        function, arguments = task
        try:
            answer: tuple[bool, Any] = (True, function(*arguments))
        except Exception as error:  # noqa: BLE001 (the caller gets it from Drawing.result)
            answer = (False, error)
        try:
            connection.send(answer)
        except (OSError, EOFError):
            return
        except Exception as error:  # noqa: BLE001 (a value or error that does not pickle)
            connection.send((False, RuntimeError(f"the figure process could not return its answer: {error}")))
