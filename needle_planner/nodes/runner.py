"""The standard ``main`` of a node of this package: init, spin in an executor, shut down."""

from __future__ import annotations

import faulthandler
import signal
import warnings
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node


def run_node(make_node: Callable[[], Node], num_threads: int, args: list[str] | None) -> None:
    """Create a node and spin it in a ``MultiThreadedExecutor`` until shutdown.

    Ctrl-C and an external ``rclpy.shutdown`` end it quietly; the node is destroyed and the
    context shut down in every case. ``SIGUSR1`` (``kill -USR1 <pid>``) prints every thread's
    Python stack to stderr and lets the node run on: what a node that does not stop or answer
    is doing. A fatal signal (a crash in native code: the middleware, a compiled kernel)
    prints them too before the process dies, so its log says where it was (a CI run's planner
    node died at start-up of a general protection fault in ``libfastdds`` with an empty log,
    session 17).
    """
    faulthandler.enable(all_threads=True)
    if hasattr(signal, "SIGUSR1"):  # POSIX
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    # every reply the middleware drops is one line in the log, not only the first (rclpy
    # reports it as a RuntimeWarning, which Python shows once per place by default)
    warnings.filterwarnings("always", message="failed to send response",
                            category=RuntimeWarning)
    rclpy.init(args=args)
    node = None
    executor = None
    try:
        node = make_node()
        executor = MultiThreadedExecutor(num_threads=num_threads)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # Ctrl-C while the node was being made: its context is gone, the error is only that
    finally:
        _shut_down(node, executor)


def _shut_down(node: Node | None, executor: MultiThreadedExecutor | None = None) -> None:
    """Stop the executor, destroy the node and shut the context down.

    Even if a second Ctrl-C arrives meanwhile. The executor's thread pool is told to stop
    (its idle workers wake and end; a running callback ends first), without waiting: twice,
    a planner node was still running 10 s after SIGINT, its main thread joining a pool
    worker that waited for work nobody would send (``docs/reliability.md``).
    """
    for _ in range(2):
        try:
            if executor is not None:
                executor.shutdown(timeout_sec=0.0, wait_for_threads=False)
                executor = None
            if node is not None:
                node.destroy_node()
                node = None
            rclpy.try_shutdown()
            return
        except KeyboardInterrupt:
            continue
