"""Forward the core's ``logging`` records to a node's rclpy logger."""

from __future__ import annotations

import logging
from typing import Any


class RclpyLogHandler(logging.Handler):
    """A ``logging.Handler`` writing each record to an rclpy logger at the matching severity.

    Parameters
    ----------
    ros_logger : rclpy.impl.rcutils_logger.RcutilsLogger
        Typically ``node.get_logger()``.
    """

    def __init__(self, ros_logger: Any) -> None:
        super().__init__()
        self._ros_logger = ros_logger

    def emit(self, record: logging.LogRecord) -> None:
        """Write one record (``name: message``) to the ROS logger."""
        try:
            text = f"{record.name}: {record.getMessage()}"
            if record.levelno >= logging.ERROR:
                self._ros_logger.error(text)
            elif record.levelno >= logging.WARNING:
                self._ros_logger.warning(text)
            elif record.levelno >= logging.INFO:
                self._ros_logger.info(text)
            else:
                self._ros_logger.debug(text)
        except Exception:  # noqa: BLE001 - logging must never raise into the caller
            self.handleError(record)


def forward_core_logging(ros_logger: Any, level: int = logging.INFO) -> RclpyLogHandler:
    """Attach a :class:`RclpyLogHandler` to the ``needle_planner`` logger and return it."""
    handler = RclpyLogHandler(ros_logger)
    core_logger = logging.getLogger("needle_planner")
    core_logger.addHandler(handler)
    core_logger.setLevel(level)
    return handler
