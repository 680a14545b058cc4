"""A Ctrl-C at the terminal ends a local cluster's processes at once and without a traceback.

The terminal sends ``SIGINT`` to every process of its foreground group: this process, and the fork server and
worker processes of a local cluster (:func:`popocp.studies.executor.start_fork_server`). This process stops the
sweep and the cluster (:class:`~popocp.studies.executor.Executor`); the others need only end. With Python's own
handler each of them raised ``KeyboardInterrupt`` in its imports or its event loop and printed its traceback;
with ``SIGINT`` ignored instead, the cluster's close waited some seconds for each busy worker to stop.

The fork server imports this module first (:data:`~popocp.studies.executor.WORKER_PRELOAD`), so its handler,
:func:`end_quietly`, is the one every worker it forks restores (multiprocessing's fork server ignores ``SIGINT``
itself once its imports are done). The server starts with ``SIGINT`` blocked, so that a Ctrl-C during its
interpreter's start-up waits; this module unblocks it once its handler is in place (where ``SIGINT`` was ignored,
as in a shell's background job, it stays ignored). It does so only in a process
started with :data:`LOCAL_CLUSTER_VARIABLE` set, as the fork server is: imported anywhere else (by the
documentation's build, say) it changes nothing.
"""

from __future__ import annotations

import os
import signal
from types import FrameType

#: Set (to "1") in the environment the fork server of a local cluster starts with, and so its workers have.
LOCAL_CLUSTER_VARIABLE = "POPOCP_LOCAL_CLUSTER"


def end_quietly(signum: int, frame: FrameType | None) -> None:
    """End this process at once with exit code ``128 + signum`` (130 for ``SIGINT``), running no clean-up.

    Used only in a local cluster's fork server and workers: what they hold is the cluster's, which the
    interrupted main process closes.
    """
    os._exit(128 + signum)


if os.environ.get(LOCAL_CLUSTER_VARIABLE) == "1":
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # ignored (a background job): it stays so
        signal.signal(signal.SIGINT, end_quietly)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
