"""The simulation node's execution of a plan: message → core simulation → paced frames → reply.

A plan that carries its problem (``target_tolerance > 0``) is executed at its verified fidelity
(unless the request names one) and judged against its own target and obstacles; a bare plan
at the node's ``fidelity`` against the scene's. Simulators come from the core's factory
(:func:`needle_planner.core.fidelity.resolve`, cached per level); every simulator streams its
frames through the same callback (:class:`~needle_planner.core.paths.InsertionFrame`).
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np
from needle_planner_msgs.srv import ExecutePlan

from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError, NeedlePlannerError
from needle_planner.core.insertion import scene_display_mesh
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.nodes import conversions as conv
from needle_planner.nodes.marker_stream import MarkerStream
from needle_planner.nodes.plan_requests import describe

Status = ExecutePlan.Response


class PlaybackStoppedError(Exception):
    """Playback stopped by ``~/reset``."""


class PlanExecution:
    """Executes plans in one scene and plays them back on a :class:`MarkerStream`.

    Parameters
    ----------
    scene : Scene
        The node's scene.
    stream : MarkerStream
        Where frames and scene markers go.
    parameter : callable
        ``parameter(name)`` → the node's current value (``fidelity``, ``publish_rate``,
        ``time_scale``).
    logger : rclpy logger
        Refusals at WARN, executions at INFO, internal errors at ERROR.
    """

    def __init__(self, scene: Any, stream: MarkerStream, parameter: Callable[[str], Any],
                 logger: Any) -> None:
        self.scene = scene
        #: the tissue at rest as the markers draw it: the default level's mesh and element
        #: (P2 where the scene says auto, fidelity.LEVEL_ELEMENT)
        self.rest_mesh = scene_display_mesh(fidelity.scene_at_level(scene,
                                                                    fidelity.DEFAULT_LEVEL))
        self.stop = threading.Event()
        self._stream = stream
        self._param = parameter
        self._log = logger
        self._simulators: dict[str, Any] = {}  # level name -> simulator (fidelity's cache)

    def simulator(self, name: str, tolerance: float | None = None) -> tuple[str, Any]:
        """``(level name, simulator)`` of a fidelity name (cached per level)."""
        choice, sim = fidelity.resolve(self.scene, name, tolerance=tolerance,
                                       simulators=self._simulators)
        return choice.level.name, sim

    def show_scene(self, msg: Any = None) -> None:
        """The static scene markers of a plan's own problem (None or bare: the scene's)."""
        s = self.scene
        if msg is None or msg.target_tolerance <= 0.0:
            self._stream.scene(s.tissue.boundary, s.obstacles, s.target, s.tolerances.target)
        else:
            self._stream.scene(s.tissue.boundary,
                               [conv.polygon_to_array(p) for p in msg.obstacles],
                               conv.point_to_yz(msg.target), float(msg.target_tolerance))

    def execute(self, msg: Any, fidelity_code: int, response: Any) -> Any:
        """Simulate and play back one plan into an ``ExecutePlan`` response; never raises."""
        t0, response.success = time.perf_counter(), False
        try:
            plan = conv.plan_from_msg(msg)
            code = fidelity_code or msg.fidelity
            name = conv.FIDELITY_BY_CODE.get(code) if code else str(self._param("fidelity"))
            if name is None:
                raise InvalidRequestError("request.fidelity", code,
                                          "must be one of the FIDELITY_* constants")
            level, sim = self.simulator(name, float(msg.target_tolerance) or None)
            self.show_scene(msg)
            self.stop.clear()
            result, frames = self._play(sim, plan)
        except PlaybackStoppedError:
            response.status, response.message = Status.SIMULATION_FAILED, "stopped by reset"
            return response
        except NeedlePlannerError as exc:
            self._log.warning(f"plan refused: {exc}")
            response.status, response.message = Status.INVALID_PLAN, str(exc)
            return response
        except Exception as exc:  # noqa: BLE001 - every failure becomes a status
            self._log.error(f"execution of {describe(msg)} failed: {traceback.format_exc()}")
            response.status = Status.INTERNAL_ERROR
            response.message = f"internal error ({type(exc).__name__})"
            return response
        response.success = bool(result.ok)
        response.status = Status.SUCCESS if result.ok else Status.SIMULATION_FAILED
        response.message = result.message or str(result.status)
        response.tip = conv.yz_to_point(result.tip_world)
        target = conv.plan_target(msg, self.scene)
        response.tip_error = (conv.INFINITE_DISTANCE if target is None else
                              float(np.hypot(*(np.asarray(result.tip_material) - target))))
        response.frames = frames
        response.simulated_time = result.depth / float(self.scene.needle.insertion_speed)
        response.wall_time = time.perf_counter() - t0
        self._log.info(
            f"executed plan at {level}: {result.status}, {frames} frames, tip error "
            f"{response.tip_error:.4g} m, {response.wall_time:.2f} s")
        return response

    def _play(self, sim: Any, plan: Any) -> tuple[Any, int]:
        """Simulate with paced frame publication; the result and the frames published.

        Every frame carries the needle and its bevel side at the frame's depth (flips played
        back as the tip passes them); the deformed mesh (most of the bytes) goes at most
        ``mesh_rate`` times per wall second, and always with the last frame.
        """
        kinematic = isinstance(sim, KinematicSimulator)
        if not kinematic:
            sim = sim.for_plan(plan)  # the model the plan runs on (a mesh per plan at reference)
        mesh = self.rest_mesh if kinematic else sim.display_mesh
        h = float(sim.time_step if kinematic else sim.integrator.time_step)
        rate, scale = float(self._param("publish_rate")), float(self._param("time_scale"))
        mesh_period = 1.0 / float(self._param("mesh_rate"))
        wall_start, count, mesh_wall = time.perf_counter(), [0], [-math.inf]

        def on_frame(frame: Any) -> None:
            delay = wall_start + float(frame.time) / scale - time.perf_counter()
            if self.stop.is_set() or (delay > 0.0 and self.stop.wait(delay)):
                raise PlaybackStoppedError
            now = time.perf_counter()
            with_mesh = now - mesh_wall[0] >= mesh_period
            shown = None if kinematic else frame.displacement
            self._stream.frame(mesh if with_mesh else None, shown, frame.needle_world,
                               frame.tip_world, plan.bevel_at(float(frame.depth)))
            mesh_wall[0] = now if with_mesh else mesh_wall[0]
            count[0] += 1

        result = sim.simulate(plan, frame_every=max(1, math.floor(scale / (rate * h))),
                              callback=on_frame)
        # the last frame as the simulation ended, mesh included (what stays on the topic)
        shown = None if kinematic else result.displacement
        self._stream.frame(mesh, shown, result.needle_world, result.tip_world,
                           plan.bevel_at(result.depth))
        return result, count[0] + 1
