"""simulation_node: executes insertion plans in the scene and shows them in RViz.

Endpoints (names relative to the node, default ``/simulation_node/...``):

- ``~/markers`` (``visualization_msgs/MarkerArray``): the deformed tissue mesh (TRIANGLE_LIST,
  ns ``tissue``, coloured by tissue type or displacement), its edges (LINE_LIST, ns
  ``tissue_edges``), the needle (LINE_STRIP, ns ``needle``) and its tip (SPHERE, ns ``tip``),
  one array per played-back frame; a ``DELETEALL`` starts the array after a reset;
- ``~/scene_markers`` (``MarkerArray``, transient local): boundary, obstacles, target;
- ``~/needle_path`` (``nav_msgs/Path``): the needle of the last frame, world frame;
- service ``~/execute_plan`` (``needle_planner_msgs/srv/ExecutePlan``): simulate a plan and play
  it back; returns after the last frame is published;
- subscription to ``plan_topic`` (default ``/planner_node/plan``, transient local): every
  plan received there is executed the same way;
- service ``~/reset`` (``std_srvs/Trigger``): stop any playback and show the undeformed tissue.

All markers are in frame ``tissue`` (slice in the y-z plane, x = 0), metres.

Playback: frames are computed by the core simulation and published as they come, paced so
that one second of simulated insertion takes ``1 / time_scale`` seconds of wall time, with a
frame every ``floor(time_scale / (publish_rate * h))`` simulation steps (at least one), so
the rate is at least ``publish_rate`` whenever the simulation keeps up.

Concurrency: executions (service and topic) share one mutually exclusive callback group and
run one at a time; ``~/reset`` and the parameter services are in other groups of a
``MultiThreadedExecutor`` so they answer during a playback.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from typing import Any

import numpy as np
from nav_msgs.msg import Path as PathMsg
from needle_planner_msgs.msg import InsertionPlan as InsertionPlanMsg
from needle_planner_msgs.srv import ExecutePlan
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.nodes import conversions as conv
from needle_planner.nodes.logging_bridge import forward_core_logging
from needle_planner.nodes.marker_wire import marker_array_bytes, wire_format_ok
from needle_planner.nodes.runner import run_node
from needle_planner.nodes.scene_node import SceneNode, bool_param, float_param, string_param

Status = ExecutePlan.Response

try:  # simulation fidelities this node can execute with
    from needle_planner.core.fidelity import LEVEL_ORDER as FIDELITIES
except ImportError:  # pragma: no cover - the fidelity module is optional for this node
    FIDELITIES = ("kinematic", "balanced")
#: colourings of the tissue mesh
COLOR_BY = ("tissue", "displacement")

LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
#: the markers topic keeps the last array for late RViz subscribers too
MARKER_QOS = LATCHED_QOS


class _PlaybackStoppedError(Exception):
    """Playback stopped by ``~/reset``."""


class SimulationNode(SceneNode):
    """ROS 2 adapter of :class:`needle_planner.core.insertion.NeedleSimulator`.

    Parameters (``config/simulation.yaml``)
    ---------------------------------------
    scene_file : str
        Scene YAML; empty = the installed ``prostate_biopsy_axial.yaml``. Read-only.
    plan_topic : str
        Topic of plans to execute (``InsertionPlan``, transient local); empty = do not
        subscribe. Read-only.
    fidelity : str
        ``balanced`` (deforming tissue) or ``kinematic`` (rigid tissue, constant curvature).
    publish_rate : float
        Minimum marker frame rate [Hz] of a playback. Range [1, 200].
    time_scale : float
        Simulated seconds per wall-clock second of playback (1 = real time). Range [0.1, 100].
    color_by : str
        ``tissue`` (one colour per tissue type) or ``displacement``.
    show_edges : bool
        Also publish the mesh edges.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("simulation_node", **kwargs)
        forward_core_logging(self.get_logger())
        self.declare_parameter(
            "scene_file", "", string_param("scene YAML; empty = default scene", read_only=True))
        self.declare_parameter(
            "plan_topic", "/planner_node/plan",
            string_param("InsertionPlan topic; empty = none", read_only=True))
        self.declare_parameter("fidelity", "balanced", string_param(f"one of {FIDELITIES}"))
        self.declare_parameter(
            "publish_rate", 30.0, float_param("minimum playback frame rate [Hz]", 1.0, 200.0))
        self.declare_parameter(
            "time_scale", 1.0,
            float_param("simulated seconds per wall second (1 = real time)", 0.1, 100.0))
        self.declare_parameter("color_by", "tissue", string_param(f"one of {COLOR_BY}"))
        self.declare_parameter("show_edges", True, bool_param("publish the mesh edges"))
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._stop = threading.Event()
        self._edge_pairs: dict[int, np.ndarray] = {}  # id(mesh) -> its edges
        self._fast_wire = wire_format_ok()
        if not self._fast_wire:
            self.get_logger().warning(
                "Marker wire layout differs on this ROS install; publishing message objects "
                "(slower for large meshes)"
            )
        self._simulators: dict[str, Any] = {}
        self._start_scene(("fidelity", "color_by", "publish_rate", "time_scale"))

        self._markers_pub = self.create_publisher(MarkerArray, "~/markers", MARKER_QOS)
        self._scene_pub = self.create_publisher(MarkerArray, "~/scene_markers", LATCHED_QOS)
        self._path_pub = self.create_publisher(PathMsg, "~/needle_path", 10)
        self._exec_group = MutuallyExclusiveCallbackGroup()
        self._reset_group = MutuallyExclusiveCallbackGroup()
        self.create_service(
            ExecutePlan, "~/execute_plan", self._on_execute, callback_group=self._exec_group
        )
        self.create_service(Trigger, "~/reset", self._on_reset, callback_group=self._reset_group)
        plan_topic = str(self.get_parameter("plan_topic").value)
        if plan_topic:
            self.create_subscription(
                InsertionPlanMsg,
                plan_topic,
                self._on_plan_topic,
                LATCHED_QOS,
                callback_group=self._exec_group,
            )
        if self._scene is not None:
            self._publish_scene()
            self._publish_rest(delete_all=True)
        self.get_logger().info("simulation_node ready")

    # -- parameters -------------------------------------------------------------------------
    @staticmethod
    def _check_parameters(values: dict[str, Any]) -> str | None:
        if "fidelity" in values and values["fidelity"] not in FIDELITIES:
            return f"fidelity must be one of {', '.join(FIDELITIES)} (got {values['fidelity']!r})"
        if "color_by" in values and values["color_by"] not in COLOR_BY:
            return f"color_by must be one of {', '.join(COLOR_BY)} (got {values['color_by']!r})"
        for name in ("publish_rate", "time_scale"):
            if name in values and not (
                math.isfinite(float(values[name])) and float(values[name]) > 0.0
            ):
                return f"{name} must be a positive finite number (got {values[name]!r})"
        return None

    # -- scene ------------------------------------------------------------------------------
    def _build_models(self) -> str:
        self._simulator(str(self.get_parameter("fidelity").value))
        return "simulator built"

    def _simulator(self, fidelity: str) -> Any:
        """The (cached) simulator of the scene at a fidelity level.

        ``balanced`` is the scene as written (its mesh is the one shown at rest), ``kinematic``
        the constant-curvature model, other levels ``fidelity.simulator_for`` on their mesh.
        """
        if "balanced" not in self._simulators:
            from needle_planner.core.insertion import NeedleSimulator

            self._simulators["balanced"] = NeedleSimulator.from_scene(self._scene)
            self._simulators["balanced"].warm_up()  # compile the kernels before "ready"
        if fidelity not in self._simulators:
            if fidelity == "kinematic":
                from needle_planner.core.kinematic import KinematicSimulator

                self._simulators[fidelity] = KinematicSimulator.from_scene(self._scene)
            else:
                from needle_planner.core.fidelity import simulator_for

                self._simulators[fidelity] = simulator_for(self._scene, fidelity)
        return self._simulators[fidelity]

    @property
    def mesh(self) -> Any:
        """Material-frame mesh of the scene (``TissueMesh``)."""
        return self._simulator("balanced").mesh

    def _publish_scene(self) -> None:
        scene = self._scene
        markers = conv.scene_markers(
            scene.tissue.boundary, scene.obstacles, scene.target, float(scene.tolerances.target)
        )
        self._scene_pub.publish(conv.marker_array(markers, self.get_clock().now().to_msg()))

    def _tissue(self, displacement: np.ndarray | None, mesh: Any = None) -> list[Any]:
        mesh = self.mesh if mesh is None else mesh
        if id(mesh) not in self._edge_pairs:
            self._edge_pairs[id(mesh)] = conv.mesh_edges(mesh.elements)
        return conv.tissue_markers(
            mesh,
            displacement,
            color_by=str(self.get_parameter("color_by").value),
            edges=bool(self.get_parameter("show_edges").value),
            edge_pairs=self._edge_pairs[id(mesh)],
        )

    def _publish_markers(self, markers: list[conv.MarkerData], stamp: Any) -> None:
        """Publish on ``~/markers``: serialized with numpy when the wire check passed."""
        if self._fast_wire:
            self._markers_pub.publish(marker_array_bytes(markers, stamp))
        else:
            self._markers_pub.publish(conv.marker_array(markers, stamp))

    def _publish_rest(self, delete_all: bool) -> None:
        """Publish the undeformed tissue (after a DELETEALL when ``delete_all``)."""
        markers = [conv.delete_all_marker()] if delete_all else []
        self._publish_markers(markers + self._tissue(None), self.get_clock().now().to_msg())

    def _publish_frame(
        self, displacement: Any, needle: np.ndarray, tip: np.ndarray, mesh: Any = None
    ) -> None:
        stamp = self.get_clock().now().to_msg()
        markers = self._tissue(displacement, mesh) + conv.needle_markers(needle, tip)
        self._publish_markers(markers, stamp)
        self._path_pub.publish(conv.path_to_msg(needle, stamp))

    # -- execution --------------------------------------------------------------------------
    def execute(self, plan_msg: Any, fidelity_code: int, response: Any) -> Any:
        """Simulate and play back one plan into an ``ExecutePlan`` response; never raises."""
        t0 = time.perf_counter()
        response.success = False
        if self._scene_error is not None:
            response.status, response.message = Status.SCENE_ERROR, self._scene_error
            return response
        try:
            plan = conv.plan_from_msg(plan_msg)
            if fidelity_code == 0:
                fidelity = str(self.get_parameter("fidelity").value)
            else:
                fidelity = conv.FIDELITY_NAMES.get(fidelity_code, f"code {fidelity_code}")
                if fidelity not in FIDELITIES:
                    response.status = Status.INVALID_PLAN
                    response.message = (
                        f"request.fidelity: {fidelity!r} is not available here "
                        f"(available: {', '.join(FIDELITIES)})"
                    )
                    return response
        except NeedlePlannerError as exc:
            response.status, response.message = Status.INVALID_PLAN, str(exc)
            return response
        self._stop.clear()
        try:
            if fidelity == "kinematic":
                final = self._play_kinematic(plan)
            else:
                final = self._play_deforming(plan, fidelity)
        except _PlaybackStoppedError:
            response.status, response.message = Status.SIMULATION_FAILED, "stopped by reset"
            response.wall_time = time.perf_counter() - t0
            return response
        except NeedlePlannerError as exc:
            response.status, response.message = Status.INVALID_PLAN, str(exc)
            return response
        except Exception as exc:  # noqa: BLE001 - every failure becomes a status
            self.get_logger().error(f"execution failed: {traceback.format_exc()}")
            response.status, response.message = Status.INTERNAL_ERROR, repr(exc)
            return response
        status, message, tip_world, tip_material, frames, sim_time = final
        completed = status == "completed"
        response.status = Status.SUCCESS if completed else Status.SIMULATION_FAILED
        response.success = completed
        response.message = message or status
        response.tip = conv.yz_to_point(tip_world)
        target = self._scene.target
        response.tip_error = (
            float(np.hypot(*(np.asarray(tip_material) - np.asarray(target))))
            if target is not None
            else conv.INFINITE_DISTANCE
        )
        response.frames = int(frames)
        response.simulated_time = float(sim_time)
        response.wall_time = time.perf_counter() - t0
        self.get_logger().info(
            f"executed plan: {status}, {frames} frames, tip error {response.tip_error:.4g} m, "
            f"{response.wall_time:.2f} s"
        )
        return response

    def _pace(self, wall_start: float, sim_time: float) -> None:
        """Sleep until the wall time of ``sim_time``; raise on reset."""
        if self._stop.is_set():
            raise _PlaybackStoppedError
        scale = float(self.get_parameter("time_scale").value)
        delay = wall_start + sim_time / scale - time.perf_counter()
        if delay > 0.0 and self._stop.wait(delay):
            raise _PlaybackStoppedError

    def _frame_every(self, time_step: float) -> int:
        rate = float(self.get_parameter("publish_rate").value)
        scale = float(self.get_parameter("time_scale").value)
        return max(1, int(math.floor(scale / (rate * time_step))))

    def _play_deforming(self, plan: conv.PlanFields, fidelity: str) -> tuple:
        from needle_planner.core.insertion import InsertionPlan

        sim = self._simulator(fidelity)
        h = float(sim.integrator.time_step)
        wall_start = time.perf_counter()
        count = [0]

        def on_frame(frame: Any) -> None:
            self._pace(wall_start, float(frame.time))
            self._publish_frame(frame.displacement, frame.needle_world, frame.tip_world, sim.mesh)
            count[0] += 1

        result = sim.simulate(
            InsertionPlan(plan.y0, plan.theta, plan.bevel, plan.d),
            frame_every=self._frame_every(h),
            callback=on_frame,
        )
        if count[0] == 0 or not result.frames:
            # the needle never entered the tissue: show the straight needle once
            self._publish_frame(
                result.displacement, result.needle_world, result.tip_world, sim.mesh
            )
            count[0] += 1
        sim_time = result.depth / float(sim.needle.insertion_speed)
        return (
            str(result.status), result.message, result.tip_world, result.tip_material,
            count[0], sim_time,
        )

    def _play_kinematic(self, plan: conv.PlanFields) -> tuple:
        sim = self._simulator("kinematic")
        out = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d)
        path, s = np.asarray(out.path), np.asarray(out.s)
        speed = float(self._scene.needle.insertion_speed)
        h = float(self._scene.needle.time_step)
        step = self._frame_every(h) * h * speed  # needle advance per frame [m]
        depths = np.append(np.arange(step, s[-1], step), s[-1]) if s[-1] > 0 else s[-1:]
        wall_start = time.perf_counter()
        for depth in depths:
            k = int(np.searchsorted(s, depth, side="right"))
            tip = np.interp(depth, s, path[:, 0]), np.interp(depth, s, path[:, 1])
            needle = np.vstack([path[:k], np.array(tip)[None, :]])
            self._pace(wall_start, depth / speed)
            self._publish_frame(None, needle, needle[-1])
        return (out.status, out.message, path[-1], path[-1], len(depths), s[-1] / speed)

    # -- endpoints --------------------------------------------------------------------------
    def _on_execute(self, request: Any, response: Any) -> Any:
        return self.execute(request.plan, int(request.fidelity), response)

    def _on_plan_topic(self, msg: Any) -> None:
        response = self.execute(msg, 0, ExecutePlan.Response())
        if not response.success:
            self.get_logger().warning(f"plan from topic not completed: {response.message}")

    def _on_reset(self, _request: Any, response: Any) -> Any:
        self._stop.set()
        if self._scene_error is not None:
            response.success, response.message = False, self._scene_error
            return response
        try:
            self._publish_rest(delete_all=True)
        except Exception as exc:  # noqa: BLE001 - answer, never hang the client
            response.success, response.message = False, repr(exc)
            return response
        response.success, response.message = True, "tissue reset to the undeformed state"
        return response


def main(args: list[str] | None = None) -> None:
    """Run the simulation node until shutdown (Ctrl-C or ``rclpy.shutdown``)."""
    run_node(SimulationNode, num_threads=3, args=args)


if __name__ == "__main__":
    main()
