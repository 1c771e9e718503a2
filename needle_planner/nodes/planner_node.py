"""planner_node: the ``PlanInsertion`` service and action over the core's ``ScenePlanner``.

Endpoints (relative to the node, default ``/planner_node/...``): service ``~/plan_insertion``,
action ``~/plan_insertion_with_feedback`` (feedback per planner iteration; SUCCEEDED only for
a feasible plan, ABORTED with the error code otherwise, CANCELED on cancel), topics ``~/plan``
and ``~/planned_path`` (transient local: the last feasible plan, never a cancelled one).

A managed (lifecycle) node (:mod:`.managed_node`): ``configure`` loads the scene and warms
the planner up, ``activate`` serves; ``autostart`` (default true) does both before spinning.
Its endpoints appear once an autostarted node is active; until a managed node is active every
request is answered at once with ``NOT_READY`` (``SCENE_ERROR`` when the scene failed).

Concurrency: requests are checked on the executor thread that received them (a refusal is
answered at once, no lock); checked requests queue on one planning thread (one plan at a
time, CPU bound). Queued goals hold no executor thread, so parameters, cancels and refusals
never wait for a plan. Every endpoint's queue is deep enough for a burst of a thousand.
"""

from __future__ import annotations

from typing import Any

from nav_msgs.msg import Path as PathMsg
from needle_planner_msgs.action import PlanInsertion as PlanAction
from needle_planner_msgs.msg import InsertionPlan as InsertionPlanMsg
from needle_planner_msgs.srv import PlanInsertion
from rclpy.action import ActionServer, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup

from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.core.planning import METHODS
from needle_planner.core.planning.problem import MAX_BEVEL_FLIPS
from needle_planner.nodes import conversions as conv
from needle_planner.nodes.goal_queue import GoalQueue
from needle_planner.nodes.managed_node import ManagedSceneNode
from needle_planner.nodes.plan_requests import Codes, PlanRequests
from needle_planner.nodes.runner import run_node
from needle_planner.nodes.scene_node import (
    LATCHED_QOS,
    SERVICE_QOS,
    float_param,
    int_param,
    string_param,
)
from needle_planner.nodes.serial_worker import SerialWorker

#: how long a finished goal's result is kept for a client that asks late [s] (rclpy: 10)
RESULT_TIMEOUT_S = 300


class PlannerNode(ManagedSceneNode):
    """ROS 2 adapter of :class:`needle_planner.core.planning.ScenePlanner`.

    Parameters (``config/planner.yaml``): ``scene_file`` (read-only; empty = the installed
    default scene), ``method`` (``default``/``paper``), ``fidelity`` (a core fidelity name,
    ``auto`` included), ``target_tolerance`` [m] (0 = the scene's), ``max_planning_time`` [s]
    (0 = no budget), ``max_bevel_flips`` (bevel rotations a request may use by default, 0 =
    fixed bevel), ``uncertainty_samples`` and ``scheduler_address`` (robust requests: samples
    of the confirming estimate, Dask scheduler; empty = in-process), ``autostart``
    (read-only; configure and activate at start-up).
    """

    STARTUP_PARAMETERS = ("method", "fidelity", "target_tolerance", "max_planning_time")
    #: the parameters a request's zero fields fall back to (``conversions.NodeDefaults``)
    DEFAULT_PARAMETERS = ("fidelity", "method", "target_tolerance", "max_planning_time",
                          "max_bevel_flips", "uncertainty_samples", "scheduler_address")

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("planner_node", **kwargs)
        self.declare_parameter("scene_file", "", string_param("scene YAML; empty = default", True))
        self.declare_parameter("method", "default", string_param(f"one of {tuple(METHODS)}"))
        self.declare_parameter("fidelity", "balanced", string_param(f"one of {FIDELITY_NAMES}"))
        self.declare_parameter("target_tolerance", 0.0,
                               float_param("default target tolerance [m]; 0 = scene's", 0, 0.05))
        self.declare_parameter("max_planning_time", 60.0,
                               float_param("default planning budget [s]; 0 = none", 0, 3600))
        self.declare_parameter("max_bevel_flips", 0, int_param(
            "default bevel rotations a plan may use; 0 = fixed bevel", 0, MAX_BEVEL_FLIPS))
        self.declare_parameter("uncertainty_samples", 1000, int_param(
            "default samples of a robust request's success estimate", 1, 1_000_000))
        self.declare_parameter("scheduler_address", "", string_param(
            "Dask scheduler of robust requests (tcp://host:8786); empty = in-process", True))
        self._worker = SerialWorker("planner")
        self.autostart()  # before the endpoints: they appear once the node can serve
        self._plan_pub = self.create_publisher(InsertionPlanMsg, "~/plan", LATCHED_QOS)
        self._path_pub = self.create_publisher(PathMsg, "~/planned_path", LATCHED_QOS)
        self.create_service(PlanInsertion, "~/plan_insertion", self._on_service,
                            qos_profile=SERVICE_QOS,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self._goal_queue = GoalQueue(self._worker, self._run_goal, self._publish)
        self._action = ActionServer(
            self, PlanAction, "~/plan_insertion_with_feedback",
            execute_callback=self._goal_queue.execute, goal_callback=lambda _: GoalResponse.ACCEPT,
            handle_accepted_callback=self._on_goal, cancel_callback=self._goal_queue.cancel,
            callback_group=ReentrantCallbackGroup(), goal_service_qos_profile=SERVICE_QOS,
            result_service_qos_profile=SERVICE_QOS, cancel_service_qos_profile=SERVICE_QOS,
            result_timeout=RESULT_TIMEOUT_S)
        self.announce_ready()

    def _check_parameters(self, values: dict[str, Any]) -> str | None:
        for name, allowed in (("method", tuple(METHODS)), ("fidelity", FIDELITY_NAMES)):
            if name in values and values[name] not in allowed:
                return f"{name} must be one of {', '.join(allowed)} (got {values[name]!r})"
        return None

    def _build_models(self) -> str:
        self._requests = PlanRequests(self._scene, self.get_logger())
        fidelity = str(self.get_parameter("fidelity").value)
        warm = self._requests.planner(fidelity, float(self._scene.tolerances.target)).warm_up()
        return f"{fidelity} planner built ({warm:.2f} s of it warm-up)"

    def _defaults(self) -> conv.NodeDefaults:
        p = {n: self.get_parameter(n).value for n in self.DEFAULT_PARAMETERS}
        return conv.NodeDefaults(
            str(p["fidelity"]), str(p["method"]), float(p["target_tolerance"]),
            float(p["max_planning_time"]), int(p["max_bevel_flips"]),
            int(p["uncertainty_samples"]), str(p["scheduler_address"]))

    def _prepare(self, request: Any, response: Any) -> conv.PlanRequest | None:
        """The checked request, or None after filling ``response`` (refusal, SCENE_ERROR)."""
        stamp = self.get_clock().now().to_msg()
        if self._scene_error is not None:
            conv.fill_error_response(response, Codes.SCENE_ERROR, self._scene_error, stamp)
            return None
        if (reason := self.not_ready_reason()) is not None:
            conv.fill_error_response(response, Codes.NOT_READY, reason, stamp)
            return None
        return self._requests.prepare(request, response, self._defaults(), stamp)

    def _publish(self, response: Any) -> None:
        self._plan_pub.publish(response.plan)
        self._path_pub.publish(response.path)

    # -- service: answered on its own thread once planned ---------------------------------
    def _on_service(self, request: Any, response: Any) -> Any:
        prepared = self._prepare(request, response)
        if prepared is not None:
            stamp = self.get_clock().now().to_msg()
            self._worker.submit(lambda: self._requests.run(prepared, response, stamp)).wait()
            if response.error_code == Codes.SUCCESS:
                self._publish(response)
        return response

    def _run_goal(self, prepared: conv.PlanRequest, result: Any, feedback: Any) -> None:
        self._requests.run(prepared, result, self.get_clock().now().to_msg(), feedback)

    # -- action: checked here, planned on the planning thread (goal_queue) ---------------
    def _on_goal(self, goal: Any) -> None:
        result = PlanAction.Result()
        self._goal_queue.accept(goal, self._prepare(goal.request, result), result)

    def destroy_node(self) -> None:
        """Stop the planning thread and the action server (if it was made) with the node."""
        self._worker.stop(timeout=1.0)
        getattr(self, "_action", None) and self._action.destroy()  # none before activation
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Run the planner node until shutdown (Ctrl-C or ``rclpy.shutdown``)."""
    run_node(PlannerNode, num_threads=4, args=args)


if __name__ == "__main__":
    main()
