"""What both nodes share: a scene loaded at start-up and parameters checked when set.

A node of this package loads its scene from the ``scene_file`` parameter (empty: the shipped
default scene) once, at start-up, and builds its models from it. Any failure there is logged
once and kept: the node stays up and answers every request with SCENE_ERROR and that reason,
rather than dying silently. Parameter changes are validated by the node's
``_check_parameters`` in an on-set callback that rejects bad values with the reason.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.node import Node


def float_param(description: str, low: float, high: float,
                read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of a floating-point parameter limited to ``[low, high]``."""
    return ParameterDescriptor(
        type=ParameterType.PARAMETER_DOUBLE,
        description=description,
        floating_point_range=[FloatingPointRange(from_value=low, to_value=high, step=0.0)],
        read_only=read_only,
    )


def string_param(description: str, read_only: bool = False) -> ParameterDescriptor:
    """Descriptor of a string parameter."""
    return ParameterDescriptor(
        type=ParameterType.PARAMETER_STRING, description=description, read_only=read_only
    )


def bool_param(description: str) -> ParameterDescriptor:
    """Descriptor of a boolean parameter."""
    return ParameterDescriptor(type=ParameterType.PARAMETER_BOOL, description=description)


class SceneNode(Node):
    """Base class of ``planner_node`` and ``simulation_node``."""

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
        self._scene: Any = None
        self._scene_error: str | None = None
        reason = self._check_parameters(
            {n: self.get_parameter(n).value for n in parameter_names})
        if reason is not None:
            self._scene_error = f"bad start-up parameters: {reason}"
            self.get_logger().error(self._scene_error)
            return
        from needle_planner.core.scene import default_scene_path, load_scene

        name = str(self.get_parameter("scene_file").value)
        try:
            path = Path(name) if name else default_scene_path()
            self._scene = load_scene(path)
            t0 = time.perf_counter()
            built = self._build_models()
            self.get_logger().info(
                f"scene {path} loaded; {built} in {time.perf_counter() - t0:.2f} s")
        except Exception as exc:  # noqa: BLE001 - any start-up failure becomes SCENE_ERROR
            self._scene = None
            self._scene_error = f"scene {name or '(default)'} could not be loaded: {exc}"
            self.get_logger().error(
                self._scene_error + "; every request will be answered with SCENE_ERROR")
