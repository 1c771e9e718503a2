"""The one module that converts between ROS 2 messages and core objects.

Everything here is a pure function: message in, plain numbers/arrays or core objects out, or
the reverse. Nodes call these and the core; the core never sees a message.

Conventions (see ``docs/ros_interfaces.md``): a slice point ``[y, z]`` [m] is
``geometry_msgs/Point(x=0, y=y, z=z)`` in frame ``tissue``; angles are radians from +z toward
+y; bevel ``"right"``/``"left"`` ↔ ``InsertionPlan.BEVEL_RIGHT``/``BEVEL_LEFT``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Point32, Polygon, PoseStamped
from nav_msgs.msg import Path
from needle_planner_msgs.msg import InsertionLimits as InsertionLimitsMsg
from needle_planner_msgs.msg import InsertionPlan as InsertionPlanMsg
from needle_planner_msgs.srv import PlanInsertion
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from needle_planner.core.errors import InvalidRequestError

#: frame of every message of the suite (slice in the y-z plane, x = 0)
FRAME_ID = "tissue"

#: largest finite value sent for an infinite distance (e.g. clearance with no obstacles) [m]
INFINITE_DISTANCE = 1.0e9

#: request ``fidelity`` constant -> core fidelity level name (0 = node default, not listed)
FIDELITY_NAMES: dict[int, str] = {
    PlanInsertion.Request.FIDELITY_FAST: "fast",
    PlanInsertion.Request.FIDELITY_BALANCED: "balanced",
    PlanInsertion.Request.FIDELITY_ACCURATE: "accurate",
    PlanInsertion.Request.FIDELITY_REFERENCE: "reference",
    PlanInsertion.Request.FIDELITY_AUTO: "auto",
    PlanInsertion.Request.FIDELITY_KINEMATIC: "kinematic",
}

#: request ``method`` constant -> core planner method name (0 = node default, not listed)
METHOD_NAMES: dict[int, str] = {
    PlanInsertion.Request.METHOD_PAPER: "paper",
}

#: request ``bevel_choice`` constant -> allowed bevels
BEVEL_CHOICES: dict[int, tuple[str, ...]] = {
    PlanInsertion.Request.BEVEL_EITHER: ("right", "left"),
    PlanInsertion.Request.BEVEL_RIGHT: ("right",),
    PlanInsertion.Request.BEVEL_LEFT: ("left",),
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
    """Core bevel name → ``InsertionPlan.BEVEL_*``."""
    if bevel == "right":
        return InsertionPlanMsg.BEVEL_RIGHT
    if bevel == "left":
        return InsertionPlanMsg.BEVEL_LEFT
    raise InvalidRequestError("plan.bevel", bevel, "must be 'left' or 'right'")


def bevel_from_msg(bevel: int) -> str:
    """``InsertionPlan.BEVEL_*`` → core bevel name."""
    if bevel == InsertionPlanMsg.BEVEL_RIGHT:
        return "right"
    if bevel == InsertionPlanMsg.BEVEL_LEFT:
        return "left"
    raise InvalidRequestError(
        "plan.bevel", bevel, "must be BEVEL_RIGHT (0) or BEVEL_LEFT (1)"
    )


def plan_depth(plan: Any) -> float:
    """Insertion depth [m] of a core plan (``d`` on planner plans, ``depth`` on simulator ones)."""
    return float(plan.d if hasattr(plan, "d") else plan.depth)


def plan_to_msg(plan: Any) -> InsertionPlanMsg:
    """Core plan (attributes ``y0``, ``theta``, ``bevel`` and ``d`` or ``depth``) → message."""
    return InsertionPlanMsg(
        y0=float(plan.y0),
        theta=float(plan.theta),
        bevel=bevel_to_msg(plan.bevel),
        d=plan_depth(plan),
    )


@dataclass(frozen=True)
class PlanFields:
    """The plain values of an ``InsertionPlan`` message (SI units, bevel by name)."""

    y0: float  # insertion location [m]
    theta: float  # insertion angle [rad] from +z toward +y
    bevel: str  # "right" or "left"
    d: float  # insertion depth [m]


def plan_from_msg(msg: InsertionPlanMsg, key_path: str = "plan") -> PlanFields:
    """``InsertionPlan`` message → :class:`PlanFields`, validated.

    Raises
    ------
    InvalidRequestError
        A non-finite number, a negative depth or an unknown bevel constant (the key path names
        the field).
    """
    for name in ("y0", "theta", "d"):
        value = float(getattr(msg, name))
        if not math.isfinite(value):
            raise InvalidRequestError(f"{key_path}.{name}", value, "must be a finite number")
    if msg.d < 0.0:
        raise InvalidRequestError(f"{key_path}.d", msg.d, "must be >= 0")
    try:
        bevel = bevel_from_msg(msg.bevel)
    except InvalidRequestError as exc:
        raise InvalidRequestError(f"{key_path}.bevel", msg.bevel, exc.reason) from None
    return PlanFields(float(msg.y0), float(msg.theta), bevel, float(msg.d))


# ---------------------------------------------------------------------------------------------
# planning requests and responses
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanRequestFields:
    """A ``PlanInsertion`` request with the message's zero-means-default rules applied.

    ``None`` means "use the scene's (or node's) default"; every other field is an explicit
    value in SI units, not yet validated against the scene (the core does that).
    """

    target: np.ndarray  # (2,) [y, z] [m], material frame
    obstacles: tuple[np.ndarray, ...] | None  # (k, 2) polygons [m]; None = scene's
    limits: dict[str, float] | None  # y_min, y_max, theta_min, theta_max, d_max; None = scene's
    target_tolerance: float | None  # [m]; None = node/scene default
    obstacle_clearance: float | None  # [m]; None = scene default
    bevels: tuple[str, ...]  # allowed bevels
    fidelity: str | None  # core fidelity level; None = node default
    method: str | None  # core planner method; None = node default
    max_planning_time: float | None  # [s]; None = node default


def request_to_fields(request: Any) -> PlanRequestFields:
    """Apply the documented zero-means-default rules to a ``PlanInsertion`` request or goal.

    Rules (also in ``PlanInsertion.srv``): empty ``obstacles`` → the scene's; all-zero
    ``limits`` → the scene's; ``target_tolerance`` 0 → default, negative → error;
    ``obstacle_clearance`` 0 → scene default, negative (``OBSTACLE_CLEARANCE_NONE``) → 0 m;
    ``bevel_choice``/``fidelity``/``method`` 0 → default; ``max_planning_time`` 0 → default.

    Raises
    ------
    InvalidRequestError
        Unknown constants, a negative tolerance or time budget, a non-finite number
        (``key_path`` names the request field, e.g. ``request.limits.y_min``).
    """
    target = point_to_yz(request.target)
    obstacles = (
        tuple(polygon_to_array(p) for p in request.obstacles) if request.obstacles else None
    )
    lim = request.limits
    names = ("y_min", "y_max", "theta_min", "theta_max", "d_max")
    values = {n: float(getattr(lim, n)) for n in names}
    for n, v in values.items():
        if not math.isfinite(v):
            raise InvalidRequestError(f"request.limits.{n}", v, "must be a finite number")
    limits = None if all(v == 0.0 for v in values.values()) else values

    tol = float(request.target_tolerance)
    if not math.isfinite(tol) or tol < 0.0:
        raise InvalidRequestError(
            "request.target_tolerance", tol, "must be >= 0 (0 = the node's default)"
        )
    clearance = float(request.obstacle_clearance)
    if math.isnan(clearance):
        raise InvalidRequestError("request.obstacle_clearance", clearance, "must be a number")
    if not math.isfinite(clearance) and clearance > 0:
        raise InvalidRequestError("request.obstacle_clearance", clearance, "must be finite")
    budget = float(request.max_planning_time)
    if not math.isfinite(budget) or budget < 0.0:
        raise InvalidRequestError(
            "request.max_planning_time", budget, "must be >= 0 s (0 = the node's default)"
        )
    if request.bevel_choice not in BEVEL_CHOICES:
        raise InvalidRequestError(
            "request.bevel_choice", request.bevel_choice, "must be BEVEL_EITHER, _RIGHT or _LEFT"
        )
    if request.fidelity != 0 and request.fidelity not in FIDELITY_NAMES:
        raise InvalidRequestError(
            "request.fidelity", request.fidelity, "must be one of the FIDELITY_* constants"
        )
    if request.method != 0 and request.method not in METHOD_NAMES:
        raise InvalidRequestError(
            "request.method", request.method, "must be one of the METHOD_* constants"
        )
    return PlanRequestFields(
        target=target,
        obstacles=obstacles,
        limits=limits,
        target_tolerance=tol if tol > 0.0 else None,
        obstacle_clearance=None if clearance == 0.0 else max(clearance, 0.0),
        bevels=BEVEL_CHOICES[request.bevel_choice],
        fidelity=FIDELITY_NAMES.get(request.fidelity),
        method=METHOD_NAMES.get(request.method),
        max_planning_time=budget if budget > 0.0 else None,
    )


def fill_plan_response(response: Any, result: Any, stamp: Time | None = None) -> Any:
    """Copy a core ``PlanResult`` into a ``PlanInsertion`` response or action result.

    The plan, path and numbers are copied for every status (the best plan so far when the
    status is not SUCCESS); non-finite distances are sent as large finite values.
    """
    response.error_code = int(result.status)
    response.error_msg = str(result.message)
    response.feasible = bool(result.feasible)
    if result.plan is not None:
        response.plan = plan_to_msg(result.plan)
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


def limits_to_msg(limits: Any) -> InsertionLimitsMsg:
    """Core ``InsertionLimits`` (``y_min``, ``y_max``, ``theta_min``, ``theta_max``, ``d_max``)."""
    return InsertionLimitsMsg(
        y_min=float(limits.y_min),
        y_max=float(limits.y_max),
        theta_min=float(limits.theta_min),
        theta_max=float(limits.theta_max),
        d_max=float(limits.d_max),
    )


# ---------------------------------------------------------------------------------------------
# RViz markers
# ---------------------------------------------------------------------------------------------
#: RGBA colours of tissue types by region index (0 = base tissue); cycled when there are more
REGION_COLORS: tuple[tuple[float, float, float, float], ...] = (
    (0.93, 0.70, 0.66, 0.85),  # base tissue
    (0.55, 0.75, 0.95, 0.85),
    (0.98, 0.85, 0.45, 0.85),
    (0.70, 0.90, 0.65, 0.85),
    (0.80, 0.65, 0.90, 0.85),
)
RIGID_COLOR = (0.92, 0.92, 0.88, 1.0)
NEEDLE_COLOR = (0.15, 0.15, 0.15, 1.0)
TIP_COLOR = (0.9, 0.1, 0.1, 1.0)
TARGET_COLOR = (0.1, 0.7, 0.1, 1.0)
OBSTACLE_COLOR = (0.85, 0.1, 0.6, 1.0)
BOUNDARY_COLOR = (0.3, 0.3, 0.3, 1.0)
EDGE_COLOR = (0.35, 0.2, 0.2, 0.6)
WHITE = (1.0, 1.0, 1.0, 1.0)


@dataclass(frozen=True, eq=False)
class MarkerData:
    """One RViz marker as arrays, before it becomes a ``visualization_msgs/Marker``.

    :func:`marker_array` turns a list of these into a ``MarkerArray`` message and
    :func:`needle_planner.nodes.marker_wire.marker_array_bytes` into the same message's
    serialized bytes (fast path for the large per-frame mesh markers).
    """

    ns: str  # marker namespace
    id: int  # id within the namespace
    type: int  # Marker.TRIANGLE_LIST, LINE_LIST, LINE_STRIP, SPHERE, ...
    points: np.ndarray  # (k, 2) [y, z] [m] (x = 0); finite
    color: tuple[float, float, float, float] = WHITE  # RGBA of the whole marker
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # [m]
    colors: np.ndarray | None = None  # (k, 4) per-point RGBA, or None
    position: tuple[float, float] = (0.0, 0.0)  # pose position [y, z] [m]
    action: int = Marker.ADD  # ADD or DELETEALL


def _finite_points(yz: np.ndarray) -> np.ndarray:
    pts = np.asarray(yz, dtype=float).reshape(-1, 2)
    return pts[np.isfinite(pts).all(axis=1)]


def displacement_colors(magnitude: np.ndarray) -> np.ndarray:
    """``(n,)`` displacement magnitudes [m] → ``(n, 4)`` RGBA (blue = 0 → red = max)."""
    mag = np.nan_to_num(np.asarray(magnitude, dtype=float), nan=0.0, posinf=0.0)
    top = float(mag.max()) if mag.size else 0.0
    t = mag / top if top > 0.0 else np.zeros_like(mag)
    return np.column_stack([t, np.full_like(t, 0.2), 1.0 - t, np.full_like(t, 0.85)])


def mesh_edges(elements: np.ndarray) -> np.ndarray:
    """``(e, 2)`` unique node pairs of the edges of a triangle mesh."""
    el = np.asarray(elements, dtype=np.int64)
    pairs = np.concatenate([el[:, [0, 1]], el[:, [1, 2]], el[:, [2, 0]]], axis=0)
    return np.unique(np.sort(pairs, axis=1), axis=0)


def tissue_markers(
    mesh: Any,
    displacement: np.ndarray | None = None,
    *,
    color_by: str = "tissue",
    edges: bool = True,
    edge_pairs: np.ndarray | None = None,
) -> list[MarkerData]:
    """The (deformed) tissue mesh as a TRIANGLE_LIST (ns ``tissue``) and a LINE_LIST of edges.

    Parameters
    ----------
    mesh : TissueMesh
        Material-frame mesh (``nodes``, ``elements``, ``element_region``, ``rigid_elements``).
    displacement : numpy.ndarray, optional
        ``(2n,)`` nodal displacement [m]; world positions are ``nodes + u``. Non-finite entries
        are shown undeformed so the markers never carry NaN.
    color_by : str
        ``"tissue"`` (one colour per region, rigid regions white) or ``"displacement"``.
    edges : bool
        Also return the element edges (ns ``tissue_edges``).
    edge_pairs : numpy.ndarray, optional
        Precomputed :func:`mesh_edges` of the mesh (saves work per frame).
    """
    nodes = np.asarray(mesh.nodes, dtype=float)
    if displacement is not None:
        u = np.asarray(displacement, dtype=float).reshape(-1, 2)
        u = np.where(np.isfinite(u), u, 0.0)
    else:
        u = np.zeros_like(nodes)
    world = nodes + u
    elements = np.asarray(mesh.elements, dtype=np.int64)
    if color_by == "displacement":
        rgba = displacement_colors(np.hypot(u[:, 0], u[:, 1]))[elements.reshape(-1)]
    elif color_by == "tissue":
        regions = np.asarray(mesh.element_region, dtype=np.int64)
        palette = np.array(REGION_COLORS)
        elem_rgba = palette[regions % len(palette)]
        rigid = np.asarray(getattr(mesh, "rigid_elements", np.zeros(len(elements), bool)))
        elem_rgba[rigid] = RIGID_COLOR
        rgba = np.repeat(elem_rgba, 3, axis=0)
    else:
        raise InvalidRequestError("color_by", color_by, "must be 'tissue' or 'displacement'")
    out = [
        MarkerData("tissue", 0, Marker.TRIANGLE_LIST, world[elements.reshape(-1)], colors=rgba)
    ]
    if edges:
        pairs = mesh_edges(elements) if edge_pairs is None else edge_pairs
        out.append(
            MarkerData("tissue_edges", 0, Marker.LINE_LIST, world[pairs.reshape(-1)],
                       color=EDGE_COLOR, scale=(2.0e-4, 2.0e-4, 2.0e-4))
        )
    return out


def needle_markers(needle_world: np.ndarray, tip_world: np.ndarray) -> list[MarkerData]:
    """The needle as a LINE_STRIP (ns ``needle``) and its tip as a SPHERE (ns ``tip``)."""
    pts = _finite_points(needle_world)
    tip_yz = np.asarray(tip_world, dtype=float)
    if not np.isfinite(tip_yz).all():
        tip_yz = pts[-1] if len(pts) else np.zeros(2)
    if len(pts) == 1:  # a LINE_STRIP needs two points
        pts = np.vstack([pts, pts])
    return [
        MarkerData("needle", 0, Marker.LINE_STRIP, pts, color=NEEDLE_COLOR,
                   scale=(8.0e-4, 8.0e-4, 8.0e-4)),
        MarkerData("tip", 0, Marker.SPHERE, np.zeros((0, 2)), color=TIP_COLOR,
                   scale=(1.2e-3, 1.2e-3, 1.2e-3), position=(float(tip_yz[0]), float(tip_yz[1]))),
    ]


def _closed(poly: np.ndarray) -> np.ndarray:
    p = np.asarray(poly, dtype=float)
    return np.vstack([p, p[:1]])


def scene_markers(
    boundary: np.ndarray,
    obstacles: Sequence[np.ndarray],
    target: np.ndarray | None,
    target_tolerance: float = 0.0,
) -> list[MarkerData]:
    """Static scene markers: boundary (ns ``boundary``), obstacles, target and its tolerance."""
    out = [MarkerData("boundary", 0, Marker.LINE_STRIP, _closed(boundary),
                      color=BOUNDARY_COLOR, scale=(5.0e-4, 5.0e-4, 5.0e-4))]
    for i, obstacle in enumerate(obstacles):
        out.append(MarkerData("obstacles", i, Marker.LINE_STRIP, _closed(obstacle),
                              color=OBSTACLE_COLOR, scale=(6.0e-4, 6.0e-4, 6.0e-4)))
    if target is not None:
        t = (float(target[0]), float(target[1]))
        out.append(MarkerData("target", 0, Marker.SPHERE, np.zeros((0, 2)), color=TARGET_COLOR,
                              scale=(2.5e-3, 2.5e-3, 2.5e-3), position=t))
        if target_tolerance > 0.0:
            a = np.linspace(0.0, 2.0 * math.pi, 49)
            ring = np.asarray(t)[None, :] + target_tolerance * np.column_stack(
                [np.cos(a), np.sin(a)]
            )
            out.append(MarkerData("target_tolerance", 0, Marker.LINE_STRIP, ring,
                                  color=TARGET_COLOR, scale=(3.0e-4, 3.0e-4, 3.0e-4)))
    return out


def delete_all_marker() -> MarkerData:
    """A ``DELETEALL`` marker (clears every marker of the publisher's topic in RViz)."""
    return MarkerData("", 0, Marker.ARROW, np.zeros((0, 2)), action=Marker.DELETEALL)


def _color(rgba: Iterable[float]) -> ColorRGBA:
    r, g, b, a = (float(c) for c in rgba)
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _points(yz: np.ndarray) -> list[Point]:
    return [Point(x=0.0, y=float(y), z=float(z)) for y, z in np.asarray(yz).reshape(-1, 2)]


def to_marker(data: MarkerData, stamp: Time | None = None) -> Marker:
    """One :class:`MarkerData` → ``visualization_msgs/Marker`` in frame ``tissue``."""
    m = Marker()
    m.header.frame_id = FRAME_ID
    if stamp is not None:
        m.header.stamp = stamp
    m.ns = data.ns
    m.id = int(data.id)
    m.type = int(data.type)
    m.action = int(data.action)
    if data.action == Marker.DELETEALL:
        return m
    m.pose.position = yz_to_point(data.position)
    m.pose.orientation.w = 1.0
    m.scale.x, m.scale.y, m.scale.z = (float(v) for v in data.scale)
    m.color = _color(data.color)
    m.frame_locked = True
    m.points = _points(data.points)
    if data.colors is not None:
        m.colors = [_color(c) for c in data.colors]
    return m


def marker_array(markers: Iterable[MarkerData], stamp: Time | None = None) -> MarkerArray:
    """:class:`MarkerData` list → ``MarkerArray`` message (all with the same stamp)."""
    return MarkerArray(markers=[to_marker(m, stamp) for m in markers])


def marker_problems(array: MarkerArray) -> list[str]:
    """Every reason RViz would reject or misdraw a ``MarkerArray`` (empty list = valid).

    Checks: finite coordinates/scales/colours, TRIANGLE_LIST point count a multiple of 3,
    LINE_LIST count even, per-vertex colour count equal to the point count, unique (ns, id)
    among ADD markers, the ``tissue`` frame.
    """
    problems: list[str] = []
    seen: set[tuple[str, int]] = set()
    for m in array.markers:
        if m.action == Marker.DELETEALL:
            continue
        key = (m.ns, m.id)
        if key in seen:
            problems.append(f"duplicate marker (ns, id) = {key}")
        seen.add(key)
        if m.header.frame_id != FRAME_ID:
            problems.append(f"{key}: frame_id {m.header.frame_id!r}")
        coords = np.array([[p.x, p.y, p.z] for p in m.points], dtype=float).reshape(-1, 3)
        pose = [m.pose.position.x, m.pose.position.y, m.pose.position.z]
        scale = [m.scale.x, m.scale.y, m.scale.z]
        if not (np.isfinite(coords).all() and np.isfinite(pose).all()):
            problems.append(f"{key}: non-finite coordinates")
        if not np.isfinite(scale).all() or min(scale) <= 0.0:
            problems.append(f"{key}: bad scale {scale}")
        if m.type == Marker.TRIANGLE_LIST and len(m.points) % 3:
            problems.append(f"{key}: TRIANGLE_LIST with {len(m.points)} points")
        if m.type == Marker.LINE_LIST and len(m.points) % 2:
            problems.append(f"{key}: LINE_LIST with {len(m.points)} points")
        if m.type in (Marker.LINE_STRIP, Marker.LINE_LIST, Marker.TRIANGLE_LIST) and not m.points:
            problems.append(f"{key}: no points")
        if m.colors and len(m.colors) != len(m.points):
            problems.append(f"{key}: {len(m.colors)} colours for {len(m.points)} points")
        cols = [(c.r, c.g, c.b, c.a) for c in m.colors] + [
            (m.color.r, m.color.g, m.color.b, m.color.a)
        ]
        if not np.isfinite(np.array(cols, dtype=float)).all():
            problems.append(f"{key}: non-finite colour")
    return problems
