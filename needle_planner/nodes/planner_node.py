"""planner_node: the ``PlanInsertion`` service and action over the core's ``ScenePlanner``.

Endpoints (names relative to the node, default ``/planner_node/...``):

- service ``~/plan_insertion`` (``needle_planner_msgs/srv/PlanInsertion``);
- action ``~/plan_insertion_with_feedback`` (``needle_planner_msgs/action/PlanInsertion``):
  feedback once per planner iteration, cancel returns the best plan so far (CANCELLED);
- topics ``~/plan`` (``needle_planner_msgs/msg/InsertionPlan``) and ``~/planned_path``
  (``nav_msgs/Path``), transient local: the last successful plan, for the simulation node and
  RViz.

Concurrency (chosen on purpose): the node spins in a ``MultiThreadedExecutor``. The service
has its own mutually exclusive callback group, the action server a reentrant group (so a
cancel request is handled while its goal executes), and the parameter services stay in the
node's default group — a running plan never blocks them. Plans themselves run one at a time
(one shared simulator, CPU bound): a lock serializes them, and a queued action goal that is
cancelled while waiting returns CANCELLED at once.

Every failure inside a callback becomes a response with an error code (``SCENE_ERROR`` when
the scene could not be loaded at start-up, ``INTERNAL_ERROR`` for anything unexpected), so a
client is never left hanging.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from nav_msgs.msg import Path as PathMsg
from needle_planner_msgs.action import PlanInsertion as PlanInsertionAction
from needle_planner_msgs.msg import InsertionPlan as InsertionPlanMsg
from needle_planner_msgs.srv import PlanInsertion
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.nodes import conversions as conv
from needle_planner.nodes.logging_bridge import forward_core_logging
from needle_planner.nodes.runner import run_node
from needle_planner.nodes.scene_node import SceneNode, float_param, string_param

logger = logging.getLogger(__name__)

Codes = PlanInsertion.Response

#: planner methods a ``method`` parameter may name
METHODS = ("default", "paper")

#: requests queue while a plan runs (one at a time): the default depth of 10 would let DDS drop
#: the 11th queued request without an answer
SERVICE_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)

#: transient-local, reliable, depth 1: late subscribers get the last plan
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


def available_fidelities() -> tuple[str, ...]:
    """Fidelity names the core can plan with (``auto`` resolved per request)."""
    try:
        from needle_planner.core.fidelity import LEVEL_NAMES
    except ImportError:
        from needle_planner.core.planner import FIDELITIES as LEVEL_NAMES
    return tuple(LEVEL_NAMES)


def error_code_for(exc: NeedlePlannerError) -> int:
    """Map a request error (by the key path it names) to a ``PlanInsertion`` error code."""
    key = exc.key_path
    if key.endswith("d_max"):
        return Codes.INVALID_D_MAX
    if ".limits" in key or key.startswith("limits"):
        return Codes.INVALID_LIMITS
    if "tolerance" in key or "clearance" in key:
        return Codes.INVALID_TOLERANCE
    if "obstacles" in key:
        return Codes.INVALID_OBSTACLES
    return Codes.INVALID_REQUEST


class PlannerNode(SceneNode):
    """ROS 2 adapter of :class:`needle_planner.core.planner.ScenePlanner`.

    Parameters (``config/planner.yaml``)
    ------------------------------------
    scene_file : str
        Scene YAML; empty = the installed ``prostate_biopsy_axial.yaml``. Read-only.
    method : str
        Planner method used when a request says ``METHOD_DEFAULT``: ``default`` or ``paper``.
    fidelity : str
        Fidelity used when a request says ``FIDELITY_DEFAULT`` (one of the core's levels);
        its planner is built at start-up, others on first use.
    target_tolerance : float
        Default tip-to-target tolerance [m]; 0 = the scene's. Range [0, 0.05].
    max_planning_time : float
        Default planning-time budget [s]; 0 = no budget. Range [0, 3600].
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("planner_node", **kwargs)
        forward_core_logging(self.get_logger())
        self.declare_parameter(
            "scene_file", "", string_param("scene YAML file; empty = default scene", True)
        )
        self.declare_parameter(
            "method", "default", string_param(f"planner method, one of {METHODS}")
        )
        self.declare_parameter(
            "fidelity", "balanced", string_param("default fidelity level of the simulation")
        )
        self.declare_parameter(
            "target_tolerance",
            0.0,
            float_param("default target tolerance [m]; 0 = the scene's", 0.0, 0.05),
        )
        self.declare_parameter(
            "max_planning_time",
            60.0,
            float_param("default planning-time budget [s]; 0 = none", 0.0, 3600.0),
        )
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._plan_lock = threading.Lock()
        self._planners: dict[str, Any] = {}
        self._level_simulators: dict[str, Any] = {}  # filled by fidelity.choose_level
        self._auto_levels: dict[float, str] = {}
        self._start_scene(("method", "fidelity", "target_tolerance", "max_planning_time"))

        self._plan_pub = self.create_publisher(InsertionPlanMsg, "~/plan", LATCHED_QOS)
        self._path_pub = self.create_publisher(PathMsg, "~/planned_path", LATCHED_QOS)
        self._service_group = MutuallyExclusiveCallbackGroup()
        self._action_group = ReentrantCallbackGroup()
        self.create_service(
            PlanInsertion,
            "~/plan_insertion",
            self._on_plan_service,
            qos_profile=SERVICE_QOS,
            callback_group=self._service_group,
        )
        self._action_server = ActionServer(
            self,
            PlanInsertionAction,
            "~/plan_insertion_with_feedback",
            execute_callback=self._on_execute_goal,
            goal_callback=lambda _goal: GoalResponse.ACCEPT,
            cancel_callback=lambda _goal: CancelResponse.ACCEPT,
            callback_group=self._action_group,
        )
        self.get_logger().info("planner_node ready")

    # -- parameters -------------------------------------------------------------------------
    def _check_parameters(self, values: dict[str, Any]) -> str | None:
        """Reason why these parameter values are unacceptable, or None."""
        if "method" in values and values["method"] not in METHODS:
            return f"method must be one of {', '.join(METHODS)} (got {values['method']!r})"
        if "fidelity" in values:
            levels = available_fidelities()
            if values["fidelity"] not in levels:
                return f"fidelity must be one of {', '.join(levels)} (got {values['fidelity']!r})"
        for name in ("target_tolerance", "max_planning_time"):
            if name in values and not math.isfinite(float(values[name])):
                return f"{name} must be finite (got {values[name]!r})"
        return None

    # -- scene ------------------------------------------------------------------------------
    def _build_models(self) -> str:
        fidelity = str(self.get_parameter("fidelity").value)
        planner = self._planner_for(fidelity)
        # compile (or load from cache) the simulation kernels now, not in the first request
        warm = planner.warm_up()
        return f"{fidelity} planner built ({warm:.2f} s of it warm-up)"

    def _planner_for(self, fidelity: str) -> Any:
        from needle_planner.core.planner import ScenePlanner

        if fidelity not in self._planners:
            if fidelity == "auto":  # a start-up default of auto: the scene's tolerance
                fidelity = self._resolve_auto(float(self._scene.tolerances.target))
                return self._planner_for(fidelity)
            self._planners[fidelity] = ScenePlanner(
                self._scene, fidelity=fidelity, simulator=self._level_simulators.get(fidelity)
            )
        return self._planners[fidelity]

    def _resolve_auto(self, tolerance: float) -> str:
        """The level ``auto`` picks for this tolerance (cached per tolerance)."""
        from needle_planner.core.fidelity import choose_level

        if tolerance not in self._auto_levels:
            choice = choose_level(self._scene, "auto", tolerance=tolerance,
                                  simulators=self._level_simulators)
            self._auto_levels[tolerance] = choice.level.name
            self.get_logger().info(
                f"fidelity auto -> {choice.level.name} for tolerance {tolerance:.3g} m "
                f"({choice.reason})"
            )
        return self._auto_levels[tolerance]

    # -- planning ---------------------------------------------------------------------------
    def _problem(self, fields: conv.PlanRequestFields) -> Any:
        """The core ``PlanningProblem`` of a request, with node and scene defaults applied."""
        from needle_planner.core.planner import Limits, PlanningProblem

        scene = self._scene
        overrides: dict[str, Any] = {"target": fields.target}
        if fields.obstacles is not None:
            overrides["obstacles"] = fields.obstacles
        if fields.limits is not None:
            overrides["limits"] = Limits(z0=float(scene.insertion.z0), **fields.limits)
        tolerance = fields.target_tolerance
        if tolerance is None and float(self.get_parameter("target_tolerance").value) > 0.0:
            tolerance = float(self.get_parameter("target_tolerance").value)
        if tolerance is not None:
            overrides["target_tolerance"] = tolerance
        if fields.obstacle_clearance is not None:
            overrides["obstacle_clearance"] = fields.obstacle_clearance
        overrides["bevel"] = "either" if len(fields.bevels) > 1 else fields.bevels[0]
        budget = fields.max_planning_time
        if budget is None:
            budget = float(self.get_parameter("max_planning_time").value)
        overrides["max_planning_time"] = budget if budget > 0.0 else math.inf
        return PlanningProblem.from_scene(scene, **overrides)

    def plan_request(
        self,
        request: Any,
        response: Any,
        callback: Callable[[Any], Any] | None = None,
        is_cancelled: Callable[[], bool] = lambda: False,
    ) -> Any:
        """Plan one request (service request or action goal) into ``response``; never raises."""
        stamp = self.get_clock().now().to_msg()
        t0 = time.perf_counter()
        if self._scene_error is not None:
            return conv.fill_error_response(response, Codes.SCENE_ERROR, self._scene_error, stamp)
        try:
            fields = conv.request_to_fields(request)
            fidelity = fields.fidelity or str(self.get_parameter("fidelity").value)
            method = fields.method or str(self.get_parameter("method").value)
            if fidelity not in available_fidelities():
                return conv.fill_error_response(
                    response,
                    Codes.INVALID_REQUEST,
                    f"request.fidelity: {fidelity!r} is not available in this build "
                    f"(available: {', '.join(available_fidelities())})",
                    stamp,
                )
            problem = self._problem(fields)
        except NeedlePlannerError as exc:
            return conv.fill_error_response(response, error_code_for(exc), str(exc), stamp)
        except Exception as exc:  # noqa: BLE001 - a bad request must not kill the node
            self.get_logger().error(f"request conversion failed: {traceback.format_exc()}")
            return conv.fill_error_response(response, Codes.INTERNAL_ERROR, repr(exc), stamp)

        while not self._plan_lock.acquire(timeout=0.05):
            if is_cancelled():
                return conv.fill_error_response(
                    response, Codes.CANCELLED, "cancelled while waiting for the planner", stamp
                )
        try:
            if fidelity == "auto":
                fidelity = self._resolve_auto(float(problem.target_tolerance))
            planner = self._planner_for(fidelity)
            result = planner.plan(problem, method=method, callback=callback)
        except NeedlePlannerError as exc:
            return conv.fill_error_response(response, error_code_for(exc), str(exc), stamp)
        except Exception as exc:  # noqa: BLE001 - every failure becomes an error code
            self.get_logger().error(f"planning failed: {traceback.format_exc()}")
            return conv.fill_error_response(response, Codes.INTERNAL_ERROR, repr(exc), stamp)
        finally:
            self._plan_lock.release()
        conv.fill_plan_response(response, result, stamp)
        self.get_logger().info(
            f"plan: error_code {response.error_code} ({result.status.name}) in "
            f"{time.perf_counter() - t0:.2f} s, {result.simulations} simulations"
        )
        if response.error_code == Codes.SUCCESS:
            self._plan_pub.publish(response.plan)
            self._path_pub.publish(response.path)
        return response

    # -- endpoints --------------------------------------------------------------------------
    def _on_plan_service(self, request: Any, response: Any) -> Any:
        return self.plan_request(request, response)

    def _on_execute_goal(self, goal_handle: Any) -> Any:
        result = PlanInsertionAction.Result()

        def on_iteration(info: Any) -> bool:
            feedback = PlanInsertionAction.Feedback()
            feedback.iteration = int(info.iteration)
            feedback.best_cost = conv.finite_or(info.best_cost)
            feedback.elapsed = float(info.elapsed_s)
            if info.best_plan is not None:
                feedback.best_plan = conv.plan_to_msg(info.best_plan)
            feedback.simulations = int(info.simulations)
            goal_handle.publish_feedback(feedback)
            return bool(goal_handle.is_cancel_requested)

        self.plan_request(
            goal_handle.request,
            result,
            callback=on_iteration,
            is_cancelled=lambda: bool(goal_handle.is_cancel_requested),
        )
        if result.error_code == Codes.CANCELLED or goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif result.error_code in (Codes.SUCCESS, Codes.INFEASIBLE, Codes.TIMEOUT):
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return result

    def destroy_node(self) -> None:
        """Destroy the action server with the node."""
        self._action_server.destroy()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Run the planner node until shutdown (Ctrl-C or ``rclpy.shutdown``)."""
    run_node(PlannerNode, num_threads=4, args=args)


if __name__ == "__main__":
    main()
