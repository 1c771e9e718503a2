"""What both nodes share: a scene loaded at start-up and parameters checked when set.

A node of this package loads its scene from the ``scene_file`` parameter (empty: the shipped
default scene) once, at start-up, and builds its models from it. Any failure there is logged
once, in full, at ERROR and kept: the node stays up and answers every request with
SCENE_ERROR, rather than dying silently. The reason sent to clients names the file, the kind
of error, the key path and the loader's reason (:func:`client_reason`) — never the offending
value, which may quote the file's content; that is in the log only.
Parameter changes are validated by the node's ``_check_parameters`` in an on-set callback
that rejects bad values with the reason.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.scene import default_scene_path, load_scene
from needle_planner.nodes.logging_bridge import forward_core_logging

#: requests queue while a plan or playback runs: the default depth of 10 would let DDS drop
#: the 11th queued request without an answer (used for every service and action endpoint)
SERVICE_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)

#: transient-local, reliable, depth 1: late subscribers get the last message
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


def float_param(description: str, low: float, high: float,
                read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of a floating-point parameter limited to ``[low, high]``."""
    return ParameterDescriptor(
        type=ParameterType.PARAMETER_DOUBLE,
        description=description,
        floating_point_range=[FloatingPointRange(from_value=low, to_value=high, step=0.0)],
        read_only=read_only,
    )


def int_param(description: str, low: int, high: int,
              read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of an integer parameter limited to ``[low, high]``."""
    return ParameterDescriptor(
        type=ParameterType.PARAMETER_INTEGER,
        description=description,
        integer_range=[IntegerRange(from_value=low, to_value=high, step=1)],
        read_only=read_only,
    )


def string_param(description: str, read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of a string parameter."""
    return ParameterDescriptor(
        type=ParameterType.PARAMETER_STRING, description=description, read_only=read_only
    )


def bool_param(description: str, read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of a boolean parameter."""
    return ParameterDescriptor(type=ParameterType.PARAMETER_BOOL, description=description,
                               read_only=read_only)


def installed_default_scene() -> Path:
    """The default scene: from this package's share when it is installed, else the source's."""
    try:
        share = Path(get_package_share_directory("needle_planner"))
    except PackageNotFoundError:
        return default_scene_path()
    installed = share / "config" / "scenes" / default_scene_path().name
    return installed if installed.is_file() else default_scene_path()


def client_reason(exc: BaseException) -> str:
    """What a client is told about a scene error: its kind, where and why — never the value.

    A core error's key path (at most ``80`` characters) and reason (fixed words of the loader,
    at most ``160``); any other exception by its class name only. The value, which may quote
    the file, stays in the node's log.
    """
    if isinstance(exc, NeedlePlannerError):
        return f"{type(exc).__name__} at {exc.key_path[:80]}: {exc.reason[:160]}"
    return f"{type(exc).__name__} (the node's log has the detail)"


class SceneNode(Node):
    """Base class of ``planner_node`` and ``simulation_node`` (core logging forwarded)."""

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        forward_core_logging(self.get_logger())
        self._scene: Any = None
        self._scene_error: str | None = None
        self._watching_parameters = False

    def _check_parameters(self, values: dict[str, Any]) -> str | None:
        """Reason why these parameter values are not acceptable, or None (override)."""
        raise NotImplementedError

    def _build_models(self) -> str:
        """Build the node's models from ``self._scene``; returns what was built (override)."""
        raise NotImplementedError

    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        reason = self._check_parameters({p.name: p.value for p in params})
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _start_scene(self, parameter_names: tuple[str, ...]) -> None:
        """Check the start-up parameters, then load the scene (or keep why it could not be)."""
        if not self._watching_parameters:  # once, even when configured again
            self.add_on_set_parameters_callback(self._on_set_parameters)
            self._watching_parameters = True
        self._scene = None
        self._scene_error = None
        reason = self._check_parameters(
            {n: self.get_parameter(n).value for n in parameter_names})
        if reason is not None:
            self._scene_error = f"bad start-up parameters: {reason}"
            self.get_logger().error(self._scene_error)
            return
        name = str(self.get_parameter("scene_file").value)
        try:
            path = Path(name) if name else installed_default_scene()
            self._scene = load_scene(path)
            t0 = time.perf_counter()
            built = self._build_models()
            self.get_logger().info(
                f"scene {path} loaded; {built} in {time.perf_counter() - t0:.2f} s")
        except Exception as exc:  # noqa: BLE001 - any start-up failure becomes SCENE_ERROR
            self._scene = None
            self._scene_error = f"scene {name or '(default)'} could not be loaded: " + (
                client_reason(exc))
            self.get_logger().error(
                f"scene {name or '(default)'} could not be loaded: {exc}; every request will "
                "be answered with SCENE_ERROR")
