"""The one module that converts between ROS 2 messages and core objects.

Message in, core object out (or the reverse); nodes call these and the core, the core never
sees a message. The RViz marker model is in :mod:`.markers`.

Conventions (see ``docs/ros_interfaces.md``): a slice point ``[y, z]`` [m] is
``geometry_msgs/Point(x=0, y=y, z=z)`` in frame ``tissue``; angles are radians from +z toward
+y (a rotation of ``-theta`` about +x in REP 103 terms); bevels ``right``/``left`` are
``BEVEL_RIGHT`` (1) / ``BEVEL_LEFT`` (2) in both the request and the plan, 0 = either/unset; a
plan's ``bevel`` is its starting bevel and ``flip_depths`` [m] the depths of its rotations.
Numbers the core leaves NaN (an error bound it has no estimate for, a check not made) travel
as NaN; an infinite distance as :data:`INFINITE_DISTANCE`.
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
from needle_planner.core.planning import PlanningProblem, PlanResult
from needle_planner.core.scene import InsertionLimits
from needle_planner.nodes.markers import FRAME_ID

#: largest finite value sent for an infinite distance (e.g. clearance with no obstacles) [m]
INFINITE_DISTANCE = 1.0e9

_Request = PlanInsertion.Request
_Response = PlanInsertion.Response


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
        d=float(plan.depth), flip_depths=[float(f) for f in plan.flip_depths],
        fidelity=fidelity_to_msg(fidelity),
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
        A non-finite number, a negative depth, a bevel other than BEVEL_RIGHT (1) /
        BEVEL_LEFT (2), or flip depths not strictly increasing inside ``(0, d)`` (the key path
        names the field, e.g. ``plan.flip_depths[1]``: the core's
        :meth:`~needle_planner.core.paths.InsertionPlan.validate`).
    """
    if msg.bevel not in BEVEL_BY_CODE:
        raise InvalidRequestError(
            f"{key_path}.bevel", msg.bevel, "must be BEVEL_RIGHT (1) or BEVEL_LEFT (2)")
    plan = InsertionPlan(float(msg.y0), float(msg.theta), BEVEL_BY_CODE[msg.bevel], float(msg.d),
                         tuple(float(f) for f in msg.flip_depths))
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
    min_success_probability: float = 0.0  # robust planning when > 0 (in (0, 1))
    uncertainty_samples: int = 0  # samples of the confirming estimate (robust planning)
    scheduler_address: str | None = None  # Dask scheduler of the samples; None = in-process


@dataclass(frozen=True)
class NodeDefaults:
    """The node parameters a request's zero fields fall back to."""

    fidelity: str
    method: str
    target_tolerance: float  # [m]; 0 = the scene's
    max_planning_time: float  # [s]; 0 = no budget
    max_bevel_flips: int = 0  # bevel rotations a request may use by default
    uncertainty_samples: int = 1000  # samples of a robust request's confirming estimate
    scheduler_address: str = ""  # Dask scheduler of robust requests; empty = in-process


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
    0 → the node's (itself 0 = no budget); ``y0_precision``/``theta_precision`` 0 → the core's
    defaults, negative → error; ``max_bevel_flips`` 0 → the node's, negative
    (``BEVEL_FLIPS_NONE``) → 0, above the core's maximum → error (the core's validation);
    ``min_success_probability`` 0 → nominal planning, else in (0, 1);
    ``uncertainty_samples`` 0 → the node's; the Dask scheduler is the node's.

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
    for name, unit in (("y0_precision", "m"), ("theta_precision", "rad")):
        value = float(getattr(request, name))
        _number(name, value, math.isfinite(value) and value >= 0.0,
                f"must be >= 0 {unit} (0 = the planner's default)")
        if value > 0.0:
            overrides[name] = value
    flips = int(request.max_bevel_flips)
    overrides["max_bevel_flips"] = (int(defaults.max_bevel_flips) if flips == 0
                                    else max(flips, 0))
    p_min = float(request.min_success_probability)
    _number("min_success_probability", p_min, p_min == 0.0 or 0.0 < p_min < 1.0,
            "must be 0 (nominal planning) or inside (0, 1)")
    method = METHOD_BY_CODE.get(request.method, defaults.method)
    if p_min > 0.0:  # what analysis.uncertainty.plan_robust plans: both bevels, no flips
        for key, value, ok in (
                ("bevel_choice", request.bevel_choice, overrides["bevel"] == "either"),
                ("max_bevel_flips", overrides["max_bevel_flips"],
                 overrides["max_bevel_flips"] == 0),
                ("method", method, method == "default")):
            _number(key, value, ok, "robust planning (min_success_probability > 0) plans "
                    "with both bevels, no bevel flips and the default method only")
    address = str(defaults.scheduler_address).strip()
    return PlanRequest(
        problem=PlanningProblem.from_scene(scene, **overrides),
        fidelity=FIDELITY_BY_CODE.get(request.fidelity, defaults.fidelity),
        method=method,
        min_success_probability=p_min,
        uncertainty_samples=int(request.uncertainty_samples or defaults.uncertainty_samples),
        scheduler_address=address or None,
    )


def fill_plan_response(
    response: Any, result: Any, request: PlanRequest, fidelity: str, stamp: Time | None = None
) -> Any:
    """Copy a core ``PlanResult`` into a ``PlanInsertion`` response or action result.

    The plan (with the problem it was planned for and the fidelity that verified it), path and
    numbers are copied for every status (the best plan so far when the status is not
    SUCCESS); an infinite ``tip_error``/``min_clearance`` is sent as a large finite value,
    the verification's NaN (no estimate, no corner check) as NaN. The success-probability
    fields are left "not asked" (:func:`fill_success_fields` sets them).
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
    fill_verification_fields(response, result)
    fill_success_fields(response, None)
    return response


def robust_check_to_msg(robust: bool | None) -> int:
    """The core's ``PlanResult.robust`` (None = not checked) → ``ROBUST_*`` constant."""
    if robust is None:
        return int(_Response.ROBUST_NOT_CHECKED)
    return int(_Response.ROBUST_YES if robust else _Response.ROBUST_NO)


def robust_check_from_msg(code: int) -> bool | None:
    """``ROBUST_*`` constant → ``True``/``False``/None (not checked)."""
    return {int(_Response.ROBUST_YES): True, int(_Response.ROBUST_NO): False}.get(int(code))


def fill_verification_fields(response: Any, result: PlanResult | None) -> Any:
    """The verification fields of a response from a ``PlanResult`` (None: nothing verified).

    ``tip_error_bound``, ``clearance_bound`` and ``worst_perturbed_tip_error`` [m] keep the
    core's NaN; ``robust_check`` is ``ROBUST_NOT_CHECKED`` when the core's ``robust`` is None.
    """
    if result is None:
        response.tip_error_bound = response.clearance_bound = math.nan
        response.verified_fidelity = ""
        response.robust_check, response.robust = robust_check_to_msg(None), False
        response.worst_perturbed_tip_error = math.nan
        response.corner_simulations = 0
        return response
    response.tip_error_bound = float(result.tip_error_bound)
    response.clearance_bound = float(result.clearance_bound)
    response.verified_fidelity = str(result.verified_fidelity)
    response.robust_check = robust_check_to_msg(result.robust)
    response.robust = result.robust is True
    response.worst_perturbed_tip_error = float(result.worst_perturbed_tip_error)
    response.corner_simulations = int(result.corner_simulations)
    return response


def fill_success_fields(response: Any, estimate: Any) -> Any:
    """The success-probability fields from an ``analysis.uncertainty.SuccessEstimate``.

    None (not asked, or no plan estimated): NaN probability and interval, 0 samples.
    """
    if estimate is None:
        response.success_probability = math.nan
        response.success_probability_low = response.success_probability_high = math.nan
        response.success_samples = 0
        return response
    low, high = estimate.interval
    response.success_probability = float(estimate.probability)
    response.success_probability_low, response.success_probability_high = float(low), float(high)
    response.success_samples = int(estimate.samples)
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
    fill_verification_fields(response, None)
    fill_success_fields(response, None)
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
