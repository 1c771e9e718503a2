"""One thread that runs submitted jobs one at a time, in the order they came.

The nodes plan and simulate on it instead of on the executor's threads: a queued request
costs an entry in a queue, not a blocked executor thread, so parameters, cancels and
refusals are always served while plans wait (issue 18).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable

logger = logging.getLogger(__name__)


class SerialWorker:
    """A FIFO of jobs executed on one daemon thread of its own.

    Parameters
    ----------
    name : str
        Thread name (shows in logs and debuggers).
    """

    def __init__(self, name: str) -> None:
        self._jobs: queue.SimpleQueue[tuple[Callable[[], None], threading.Event] | None] = (
            queue.SimpleQueue())
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: Callable[[], None]) -> threading.Event:
        """Queue ``job``; the returned event is set when it has run (or raised)."""
        done = threading.Event()
        self._jobs.put((job, done))
        return done

    def pending(self) -> int:
        """Jobs queued and not started (approximate, for logs)."""
        return self._jobs.qsize()

    def stop(self, timeout: float = 5.0) -> None:
        """Let the queued jobs run, then end the thread (waits at most ``timeout`` s)."""
        self._jobs.put(None)
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            item = self._jobs.get()
            if item is None:
                return
            job, done = item
            try:
                job()
            except Exception:  # a job reports its own errors; this keeps the worker alive
                logger.exception("serial worker job failed")
            finally:
                done.set()
