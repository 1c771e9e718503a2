"""simulation_node: executes insertion plans in the scene and shows them in RViz.

Endpoints (relative to the node, default ``/simulation_node/...``): service ``~/execute_plan``
(``ExecutePlan``: simulate a plan and play it back, answered after the last frame), a
subscription to ``plan_topic`` (default ``/planner_node/plan``; each plan there is executed the
same way), service ``~/reset`` (stop a playback, show the undeformed tissue), and the marker
topics of :mod:`.marker_stream`. A plan that carries its problem is executed at its verified
fidelity and judged against its own target; a bare plan against the scene's, at the node's
``fidelity``.

Playback: the core simulator's frames are published as they come, paced so that one second of
simulated insertion takes ``1 / time_scale`` s of wall time, one frame every
``floor(time_scale / (publish_rate * h))`` steps (at least one). Executions share one mutually
exclusive callback group (one at a time, requests queued up to a thousand deep); reset and
parameters have their own groups and answer during a playback.
"""

from __future__ import annotations

from typing import Any

from needle_planner_msgs.msg import InsertionPlan as InsertionPlanMsg
from needle_planner_msgs.srv import ExecutePlan
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from std_srvs.srv import Trigger

from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.nodes.marker_stream import MarkerStream
from needle_planner.nodes.plan_execution import PlanExecution, Status
from needle_planner.nodes.runner import run_node
from needle_planner.nodes.scene_node import (
    LATCHED_QOS,
    SERVICE_QOS,
    SceneNode,
    bool_param,
    float_param,
    string_param,
)

#: colourings of the tissue mesh
COLOR_BY = ("tissue", "displacement")


class SimulationNode(SceneNode):
    """ROS 2 adapter of the core simulators (through :class:`.PlanExecution`).

    Parameters (``config/simulation.yaml``): ``scene_file``, ``plan_topic`` (read-only),
    ``fidelity`` (for bare plans), ``publish_rate`` [Hz] in [1, 200] (needle frames),
    ``mesh_rate`` [Hz] in [0.1, 200] (deformed-mesh frames, at most), ``time_scale`` in
    [0.1, 100], ``color_by`` (``tissue``/``displacement``), ``show_edges``.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("simulation_node", **kwargs)
        self.declare_parameter("scene_file", "", string_param("scene YAML; empty = default", True))
        self.declare_parameter("plan_topic", "/planner_node/plan",
                               string_param("InsertionPlan topic; empty = none", True))
        self.declare_parameter("fidelity", "balanced",
                               string_param(f"one of {FIDELITY_NAMES} (for bare plans)"))
        self.declare_parameter("publish_rate", 30.0, float_param("min frame rate [Hz]", 1, 200))
        self.declare_parameter("mesh_rate", 5.0, float_param("max mesh rate [Hz]", 0.1, 200))
        self.declare_parameter("time_scale", 1.0, float_param("sim s per wall s", 0.1, 100.0))
        self.declare_parameter("color_by", "tissue", string_param(f"one of {COLOR_BY}"))
        self.declare_parameter("show_edges", True, bool_param("publish the mesh edges"))
        self._stream = MarkerStream(self)
        self._start_scene(("fidelity", "color_by", "publish_rate", "time_scale"))
        if self._scene is not None:  # before the endpoints: once they appear, this is sent
            self._execution.show_scene()
            self._stream.rest(self._execution.rest_mesh)
        group = MutuallyExclusiveCallbackGroup()
        self.create_service(ExecutePlan, "~/execute_plan", self._on_execute,
                            qos_profile=SERVICE_QOS, callback_group=group)
        self.create_service(Trigger, "~/reset", self._on_reset,
                            callback_group=MutuallyExclusiveCallbackGroup())
        if topic := str(self.get_parameter("plan_topic").value):
            self.create_subscription(InsertionPlanMsg, topic, self._on_plan_topic,
                                     LATCHED_QOS, callback_group=group)
        self.get_logger().info("simulation_node ready")

    def _check_parameters(self, values: dict[str, Any]) -> str | None:
        for name, allowed in (("fidelity", FIDELITY_NAMES), ("color_by", COLOR_BY)):
            if name in values and values[name] not in allowed:
                return f"{name} must be one of {', '.join(allowed)} (got {values[name]!r})"
        return None

    def _build_models(self) -> str:
        self._execution = PlanExecution(self._scene, self._stream,
                                        lambda n: self.get_parameter(n).value, self.get_logger())
        name, sim = self._execution.simulator(str(self.get_parameter("fidelity").value))
        sim.warm_up()  # compile the kernels before "ready"
        return f"{name} simulator built"

    def execute(self, msg: Any, fidelity_code: int, response: Any) -> Any:
        """Simulate and play back one plan into an ``ExecutePlan`` response; never raises."""
        if self._scene_error is not None:
            response.success, response.status = False, Status.SCENE_ERROR
            response.message = self._scene_error
            return response
        return self._execution.execute(msg, fidelity_code, response)

    def _on_execute(self, request: Any, response: Any) -> Any:
        return self.execute(request.plan, int(request.fidelity), response)

    def _on_plan_topic(self, msg: Any) -> None:
        response = self.execute(msg, 0, ExecutePlan.Response())
        if not response.success:
            self.get_logger().warning(f"plan from topic not completed: {response.message}")

    def _on_reset(self, _request: Any, response: Any) -> Any:
        response.success, response.message = False, self._scene_error or ""
        if self._scene_error is None:
            self._execution.stop.set()
            self._stream.rest(self._execution.rest_mesh)
            response.success, response.message = True, "tissue reset to the undeformed state"
        return response


def main(args: list[str] | None = None) -> None:
    """Run the simulation node until shutdown (Ctrl-C or ``rclpy.shutdown``)."""
    run_node(SimulationNode, num_threads=3, args=args)


if __name__ == "__main__":
    main()
