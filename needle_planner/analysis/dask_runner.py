"""Independent batches of work, in-process or on a Dask ``distributed`` cluster.

:func:`run_batches` calls ``function(payload, batch)`` for every batch and returns the results
in batch order, whoever computed them:

- ``workers`` 0 or None and no ``scheduler_address``: a plain loop in this process (the same
  function, the same batches);
- ``scheduler_address``: an existing cluster (``tcp://host:8786``, a dask-jobqueue or
  Kubernetes scheduler), used unchanged and left running;
- ``workers = K``: a ``LocalCluster`` of ``K`` worker processes with one thread each, bound
  to 127.0.0.1 only, no dashboard, closed at the end (``workers = -1``: one per CPU).

The payload is sent to the workers once (``Client.scatter(broadcast=True)``), the batches as
tasks; a progress callback is called after each batch, and a cancel request (a callback
returning True, or a set ``threading.Event``) cancels every outstanding future, so the
cluster's workers are free for the next job.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from needle_planner.core.errors import InvalidRequestError

logger = logging.getLogger(__name__)

#: address the local cluster binds to (never a public interface)
LOCAL_HOST = "127.0.0.1"
#: how often [s] a running job checks a cancel Event between batch completions
CANCEL_POLL_S = 0.05


@dataclass(frozen=True)
class BatchRun:
    """Outcome of :func:`run_batches`.

    Attributes
    ----------
    results : list
        ``results[k]`` is ``function(payload, batches[k])``, or None if batch ``k`` did not
        finish (cancelled).
    cancelled : bool
        Whether the run was cancelled before every batch finished.
    workers : int
        Worker processes that ran the batches (0: in-process).
    scheduler : str
        ``"in-process"``, ``"local"`` (a LocalCluster made here) or the scheduler address.
    wall_time_s : float
        Wall-clock time including starting and stopping a local cluster [s].
    """

    results: list
    cancelled: bool
    workers: int
    scheduler: str
    wall_time_s: float


def default_workers() -> int:
    """Worker processes of a default local cluster: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _should_cancel(cancel: Any) -> bool:
    if cancel is None:
        return False
    if isinstance(cancel, threading.Event):
        return cancel.is_set()
    return bool(cancel())


def check_workers(workers: Any) -> int:
    """``workers`` as an int: 0 (in-process), -1 (one per CPU) or a positive count."""
    if workers is None:
        return 0
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < -1:
        raise InvalidRequestError("workers", workers,
                                  "must be an integer: 0 in-process, -1 one per CPU, or K > 0")
    return default_workers() if workers == -1 else workers


def local_cluster(workers: int) -> Any:
    """A ``LocalCluster`` of ``workers`` processes (1 thread each) on 127.0.0.1, no dashboard."""
    # Dask is imported by what uses it (~0.3 s, not charged to every CLI start or node)
    from distributed import LocalCluster

    # no dashboard; the scheduler's bare HTTP server (health, metrics) is on 127.0.0.1 too,
    # at a free port (not 8787, which another cluster may hold)
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                        host=LOCAL_HOST, dashboard_address=None,
                        worker_dashboard_address=None, silence_logs=logging.ERROR,
                        scheduler_kwargs={"dashboard_address": f"{LOCAL_HOST}:0"})


@contextlib.contextmanager
def cluster_client(workers: int | None = None, scheduler_address: str | None = None,
                   client: Any = None) -> Iterator[tuple[Any, str]]:
    """``(client, scheduler name)`` of a run, closing on exit only what it made.

    ``client`` itself, a client of an existing ``scheduler_address``, or a new
    :func:`local_cluster` of ``workers`` processes (at least one); a given client or cluster
    is left running.
    """
    if client is not None:
        yield client, "client"
        return
    from distributed import Client  # (see local_cluster)

    if scheduler_address is not None:
        if not isinstance(scheduler_address, str) or not scheduler_address.strip():
            raise InvalidRequestError("scheduler_address", scheduler_address,
                                      "must be a scheduler address such as tcp://host:8786")
        own = Client(scheduler_address, set_as_default=False)
        try:
            yield own, scheduler_address
        finally:
            own.close()
        return
    cluster = local_cluster(max(1, check_workers(workers)))
    try:
        own = Client(cluster, set_as_default=False)
        try:
            yield own, "local"
        finally:
            own.close()
    finally:
        cluster.close()


def run_batches(
    function: Callable[[Any, Any], Any],
    payload: Any,
    batches: Sequence[Any],
    *,
    workers: int | None = None,
    scheduler_address: str | None = None,
    client: Any = None,
    progress: Callable[[int, int], Any] | None = None,
    cancel: Any = None,
) -> BatchRun:
    """Run ``function(payload, batch)`` for each batch; results in batch order.

    Parameters
    ----------
    function : callable
        A module-level function (picklable by reference).
    payload : object
        Shared input, sent once to each worker.
    batches : sequence
        One item per task.
    workers : int, optional
        0 or None: in-process; K > 0: a local cluster of K processes; -1: one per CPU.
    scheduler_address : str, optional
        Address of an existing scheduler (takes precedence over ``workers``).
    client : distributed.Client, optional
        An existing client (takes precedence over both).
    progress : callable, optional
        ``progress(done_batches, total_batches)`` after each finished batch.
    cancel : callable or threading.Event, optional
        Checked after each batch in-process, every :data:`CANCEL_POLL_S` on a cluster;
        True/set cancels the outstanding batches (their futures are cancelled, so the
        workers are free once their running task returns).
    """
    t0 = time.perf_counter()
    n = len(batches)
    results: list = [None] * n
    n_workers = check_workers(workers)
    if client is None and scheduler_address is None and n_workers == 0:
        for k, batch in enumerate(batches):
            if _should_cancel(cancel):
                return BatchRun(results, True, 0, "in-process", time.perf_counter() - t0)
            results[k] = function(payload, batch)
            if progress is not None:
                progress(k + 1, n)
        return BatchRun(results, False, 0, "in-process", time.perf_counter() - t0)

    cancelled = False
    with cluster_client(n_workers, scheduler_address, client) as (client, scheduler):
        n_running = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        shared = client.scatter(payload, broadcast=True)
        futures = [client.submit(function, shared, batch, pure=False) for batch in batches]
        index = {f.key: k for k, f in enumerate(futures)}
        done = 0
        pending = list(futures)
        try:
            while pending:
                if _should_cancel(cancel):
                    cancelled = True
                    break
                finished = [f for f in pending if f.done()]
                if not finished:
                    time.sleep(CANCEL_POLL_S)
                    continue
                keys = {f.key for f in finished}
                pending = [f for f in pending if f.key not in keys]
                for fut in finished:
                    results[index[fut.key]] = fut.result()
                    done += 1
                    if progress is not None:
                        progress(done, n)
        finally:
            # whatever stopped the loop (cancel, an error), nothing of this run stays queued
            client.cancel([f for f in futures if not f.done()] + [shared], force=True)
            del futures, pending
    return BatchRun(results, cancelled, n_running, scheduler, time.perf_counter() - t0)
