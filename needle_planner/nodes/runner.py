"""The standard ``main`` of a node of this package: init, spin in an executor, shut down."""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node


def run_node(make_node: Callable[[], Node], num_threads: int, args: list[str] | None) -> None:
    """Create a node and spin it in a ``MultiThreadedExecutor`` until shutdown.

    Ctrl-C and an external ``rclpy.shutdown`` end it quietly; the node is destroyed and the
    context shut down in every case.
    """
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        executor = MultiThreadedExecutor(num_threads=num_threads)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
