"""The one module that converts between ROS 2 messages and core objects.

Message in, core object out (or the reverse); nodes call these and the core, the core never
sees a message. The RViz marker model is in :mod:`.markers`.

Conventions (see ``docs/ros_interfaces.md``): a slice point ``[y, z]`` [m] is
``geometry_msgs/Point(x=0, y=y, z=z)`` in frame ``tissue``; angles are radians from +z toward
+y (a rotation of ``-theta`` about +x in REP 103 terms); bevels ``right``/``left`` are
``BEVEL_RIGHT`` (1) / ``BEVEL_LEFT`` (2) in both the request and the plan, 0 = either/unset.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Point32, Polygon, PoseStamped
from nav_msgs.msg import Path
from needle_planner_msgs.msg import InsertionLimits as InsertionLimitsMsg
from needle_planner_msgs.msg import InsertionPlan as InsertionPlanMsg
from needle_planner_msgs.srv import PlanInsertion

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import PlanningProblem
from needle_planner.core.scene import InsertionLimits
from needle_planner.nodes.markers import FRAME_ID

#: largest finite value sent for an infinite distance (e.g. clearance with no obstacles) [m]
INFINITE_DISTANCE = 1.0e9

_Request = PlanInsertion.Request


def _constants(prefix: str, skip: str) -> dict[int, str]:
    """``{value: name}`` of the message constants ``<prefix>NAME`` (``FIDELITY_FAST`` → fast)."""
    return {
        int(getattr(_Request, n)): n[len(prefix):].lower()
        for n in dir(_Request)
        if n.startswith(prefix) and n.isupper() and n != skip
    }


#: request/plan ``fidelity`` constant -> core fidelity name (0 = default, not listed)
FIDELITY_BY_CODE: dict[int, str] = _constants("FIDELITY_", "FIDELITY_DEFAULT")
#: request ``method`` constant -> core planner method name (0 = default, not listed)
METHOD_BY_CODE: dict[int, str] = _constants("METHOD_", "METHOD_DEFAULT")
#: request ``bevel_choice`` / plan ``bevel`` constant -> core bevel name (request 0 = either)
BEVEL_BY_CODE: dict[int, str] = {
    int(InsertionPlanMsg.BEVEL_RIGHT): "right",
    int(InsertionPlanMsg.BEVEL_LEFT): "left",
}


# ---------------------------------------------------------------------------------------------
# points, polygons, paths
# ---------------------------------------------------------------------------------------------
def point_to_yz(point: Point | Point32) -> np.ndarray:
    """``geometry_msgs/Point`` (x = 0) → ``[y, z]`` float64 array [m]."""
    return np.array([float(point.y), float(point.z)])


def yz_to_point(yz: Sequence[float] | np.ndarray) -> Point:
    """``[y, z]`` [m] → ``geometry_msgs/Point(x=0, y, z)``."""
    return Point(x=0.0, y=float(yz[0]), z=float(yz[1]))


def polygon_to_array(polygon: Polygon) -> np.ndarray:
    """``geometry_msgs/Polygon`` (points in the y-z plane) → ``(k, 2)`` ``[y, z]`` array [m]."""
    return np.array([[float(p.y), float(p.z)] for p in polygon.points], dtype=float).reshape(
        -1, 2
    )


def array_to_polygon(points: np.ndarray) -> Polygon:
    """``(k, 2)`` ``[y, z]`` array [m] → ``geometry_msgs/Polygon`` (x = 0, not closed)."""
    return Polygon(
        points=[Point32(x=0.0, y=float(y), z=float(z)) for y, z in np.asarray(points, float)]
    )


def path_to_msg(path: np.ndarray, stamp: Time | None = None, frame_id: str = FRAME_ID) -> Path:
    """``(k, 2)`` ``[y, z]`` polyline [m] → ``nav_msgs/Path`` with identity orientations.

    Non-finite points are dropped so that the message is always displayable.
    """
    msg = Path()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    pts = np.asarray(path, dtype=float).reshape(-1, 2)
    for y, z in pts[np.isfinite(pts).all(axis=1)]:
        pose = PoseStamped()
        pose.header = msg.header
        pose.pose.position = Point(x=0.0, y=float(y), z=float(z))
        pose.pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def path_msg_to_array(msg: Path) -> np.ndarray:
    """``nav_msgs/Path`` → ``(k, 2)`` ``[y, z]`` array [m]."""
    return np.array(
        [[p.pose.position.y, p.pose.position.z] for p in msg.poses], dtype=float
    ).reshape(-1, 2)


def finite_or(value: float, fallback: float = INFINITE_DISTANCE) -> float:
    """``value`` as a float, with ±inf sent as ±``fallback`` and NaN as ``fallback``."""
    value = float(value)
    if math.isnan(value):
        return fallback
    if math.isinf(value):
        return math.copysign(fallback, value)
    return value


# ---------------------------------------------------------------------------------------------
# plans
# ---------------------------------------------------------------------------------------------
def bevel_to_msg(bevel: str) -> int:
    """Core bevel name → ``BEVEL_RIGHT`` (1) / ``BEVEL_LEFT`` (2)."""
    for code, name in BEVEL_BY_CODE.items():
        if name == bevel:
            return code
    raise InvalidRequestError("plan.bevel", bevel, "must be 'left' or 'right'")


def fidelity_to_msg(fidelity: str | None) -> int:
    """Core fidelity name → ``FIDELITY_*`` constant (None or unknown → ``FIDELITY_DEFAULT``)."""
    for code, name in FIDELITY_BY_CODE.items():
        if name == fidelity:
            return code
    return int(InsertionPlanMsg.FIDELITY_DEFAULT)


def plan_to_msg(
    plan: InsertionPlan,
    problem: PlanningProblem | None = None,
    fidelity: str | None = None,
    stamp: Time | None = None,
) -> InsertionPlanMsg:
    """Core plan → ``InsertionPlan`` message, with the problem it was planned for if given."""
    msg = InsertionPlanMsg(
        y0=float(plan.y0), theta=float(plan.theta), bevel=bevel_to_msg(plan.bevel),
        d=float(plan.depth), fidelity=fidelity_to_msg(fidelity),
    )
    msg.header.frame_id = FRAME_ID
    if stamp is not None:
        msg.header.stamp = stamp
    if problem is not None:
        msg.target = yz_to_point(problem.target)
        msg.obstacles = [array_to_polygon(o) for o in problem.obstacles]
        msg.target_tolerance = float(problem.target_tolerance)
        msg.obstacle_clearance = float(problem.obstacle_clearance)
    return msg


def plan_from_msg(msg: InsertionPlanMsg, key_path: str = "plan") -> InsertionPlan:
    """``InsertionPlan`` message → core :class:`~needle_planner.core.paths.InsertionPlan`.

    Raises
    ------
    InvalidRequestError
        A non-finite number, a negative depth or a bevel other than BEVEL_RIGHT (1) /
        BEVEL_LEFT (2) (the key path names the field).
    """
    if msg.bevel not in BEVEL_BY_CODE:
        raise InvalidRequestError(
            f"{key_path}.bevel", msg.bevel, "must be BEVEL_RIGHT (1) or BEVEL_LEFT (2)")
    plan = InsertionPlan(float(msg.y0), float(msg.theta), BEVEL_BY_CODE[msg.bevel], float(msg.d))
    plan.validate(key_path)
    return plan


def plan_target(msg: InsertionPlanMsg, scene: Any) -> np.ndarray | None:
    """The target a plan message is judged against: its own, or the scene's for a bare plan."""
    if float(msg.target_tolerance) > 0.0:
        return point_to_yz(msg.target)
    return None if scene.target is None else np.asarray(scene.target, dtype=float)


# ---------------------------------------------------------------------------------------------
# planning requests and responses
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanRequest:
    """A ``PlanInsertion`` request with every default applied: what the core is asked."""

    problem: PlanningProblem
    fidelity: str  # core fidelity name (``auto`` included)
    method: str  # core planner method name


@dataclass(frozen=True)
class NodeDefaults:
    """The node parameters a request's zero fields fall back to."""

    fidelity: str
    method: str
    target_tolerance: float  # [m]; 0 = the scene's
    max_planning_time: float  # [s]; 0 = no budget


def _number(key: str, value: float, ok: bool, reason: str, status: str | None = None) -> None:
    """Raise ``InvalidRequestError`` for ``request.<key>`` (with its planner status) unless ok."""
    if not ok:
        raise InvalidRequestError(f"request.{key}", value, reason, status=status)


def request_to_plan_request(request: Any, scene: Any, defaults: NodeDefaults) -> PlanRequest:
    """Apply the zero-means-default rules to a ``PlanInsertion`` request or goal (the one place).

    Rules (also in ``PlanInsertion.srv``): empty ``obstacles`` → the scene's; all-zero
    ``limits`` → the scene's; ``target_tolerance`` 0 → the node's, then the scene's, negative
    → error; ``obstacle_clearance`` 0 → the scene's, negative (``OBSTACLE_CLEARANCE_NONE``) →
    0 m; ``bevel_choice``/``fidelity``/``method`` 0 → either / the node's; ``max_planning_time``
    0 → the node's (itself 0 = no budget).

    Raises
    ------
    InvalidRequestError
        Unknown constants, a negative tolerance or time budget, a non-finite number
        (``key_path`` names the request field, e.g. ``request.limits.y_min``).
    """
    overrides: dict[str, Any] = {"target": point_to_yz(request.target)}
    if request.obstacles:
        overrides["obstacles"] = tuple(polygon_to_array(p) for p in request.obstacles)
    names = ("y_min", "y_max", "theta_min", "theta_max", "d_max")
    values = {n: float(getattr(request.limits, n)) for n in names}
    for n, v in values.items():
        _number(f"limits.{n}", v, math.isfinite(v), "must be a finite number",
                "INVALID_D_MAX" if n == "d_max" else "INVALID_LIMITS")
    if any(v != 0.0 for v in values.values()):
        overrides["limits"] = InsertionLimits(z0=float(scene.insertion.z0), **values)
    tol = float(request.target_tolerance)
    _number("target_tolerance", tol, math.isfinite(tol) and tol >= 0.0,
            "must be >= 0 m (0 = the node's default)", "INVALID_TOLERANCE")
    tol = tol or float(defaults.target_tolerance)
    if tol > 0.0:
        overrides["target_tolerance"] = tol
    clearance = float(request.obstacle_clearance)
    _number("obstacle_clearance", clearance, not math.isnan(clearance) and clearance < math.inf,
            "must be a finite number", "INVALID_TOLERANCE")
    if clearance != 0.0:
        overrides["obstacle_clearance"] = max(clearance, 0.0)
    budget = float(request.max_planning_time)
    _number("max_planning_time", budget, math.isfinite(budget) and budget >= 0.0,
            "must be >= 0 s (0 = the node's default)")
    budget = budget or float(defaults.max_planning_time)
    overrides["max_planning_time"] = budget if budget > 0.0 else math.inf
    if request.bevel_choice != 0 and request.bevel_choice not in BEVEL_BY_CODE:
        raise InvalidRequestError("request.bevel_choice", request.bevel_choice,
                                  "must be BEVEL_EITHER (0), BEVEL_RIGHT (1) or BEVEL_LEFT (2)")
    overrides["bevel"] = BEVEL_BY_CODE.get(request.bevel_choice, "either")
    if request.fidelity != 0 and request.fidelity not in FIDELITY_BY_CODE:
        raise InvalidRequestError("request.fidelity", request.fidelity,
                                  "must be one of the FIDELITY_* constants")
    if request.method != 0 and request.method not in METHOD_BY_CODE:
        raise InvalidRequestError("request.method", request.method,
                                  "must be one of the METHOD_* constants")
    return PlanRequest(
        problem=PlanningProblem.from_scene(scene, **overrides),
        fidelity=FIDELITY_BY_CODE.get(request.fidelity, defaults.fidelity),
        method=METHOD_BY_CODE.get(request.method, defaults.method),
    )


def fill_plan_response(
    response: Any, result: Any, request: PlanRequest, fidelity: str, stamp: Time | None = None
) -> Any:
    """Copy a core ``PlanResult`` into a ``PlanInsertion`` response or action result.

    The plan (with the problem it was planned for and the fidelity that verified it), path and
    numbers are copied for every status (the best plan so far when the status is not
    SUCCESS); non-finite distances are sent as large finite values.
    """
    response.error_code = int(result.status)
    response.error_msg = str(result.message)
    response.feasible = bool(result.feasible)
    if result.plan is not None:
        response.plan = plan_to_msg(result.plan, request.problem, fidelity, stamp)
    path = getattr(result, "path", None)
    response.path = path_to_msg(np.zeros((0, 2)) if path is None else path, stamp)
    response.tip_error = finite_or(result.tip_error)
    response.min_clearance = finite_or(result.min_clearance)
    response.simulations = int(result.simulations)
    response.planning_time = finite_or(result.wall_time_s, 0.0)
    response.straight_reachable = bool(result.straight_reachable)
    return response


def fill_error_response(
    response: Any, error_code: int, message: str, stamp: Time | None = None
) -> Any:
    """Fill a ``PlanInsertion`` response or action result for a request that was not planned."""
    response.error_code = int(error_code)
    response.error_msg = str(message)
    response.feasible = False
    response.plan = InsertionPlanMsg()
    response.path = path_to_msg(np.zeros((0, 2)), stamp)
    response.tip_error = INFINITE_DISTANCE
    response.min_clearance = INFINITE_DISTANCE
    response.simulations = 0
    response.planning_time = 0.0
    response.straight_reachable = False
    return response


def limits_to_msg(limits: InsertionLimits) -> InsertionLimitsMsg:
    """Core ``InsertionLimits`` (``y_min``, ``y_max``, ``theta_min``, ``theta_max``, ``d_max``)."""
    return InsertionLimitsMsg(
        y_min=float(limits.y_min),
        y_max=float(limits.y_max),
        theta_min=float(limits.theta_min),
        theta_max=float(limits.theta_max),
        d_max=float(limits.d_max),
    )
