"""The RViz marker model: scene, tissue mesh and needle as ``visualization_msgs`` markers.

Markers are built as :class:`MarkerData` (numpy arrays), then turned into message objects by
:func:`marker_array` or into serialized bytes by
:func:`needle_planner.nodes.marker_wire.marker_array_bytes` (fast path for the large mesh).
Everything is in frame ``tissue`` (slice in the y-z plane, x = 0), metres.

The static scene (boundary, obstacles, target: :func:`scene_markers`) is published once; the
deformed mesh (:func:`tissue_markers`) and the needle (:func:`needle_markers`) per frame.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.mesh import DisplayMesh, TissueMesh, display_mesh

#: frame of every message of the suite (slice in the y-z plane, x = 0)
FRAME_ID = "tissue"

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
#: colour of the bevel-side arrow per side (as the CLI's PNG: left blue, right red)
BEVEL_COLORS: dict[str, tuple[float, float, float, float]] = {
    "left": (0.12, 0.47, 0.71, 1.0),
    "right": (0.84, 0.15, 0.16, 1.0),
}
#: length of the bevel-side arrow [m]
BEVEL_ARROW_LENGTH = 3.0e-3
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


def tissue_markers(
    mesh: TissueMesh | DisplayMesh,
    displacement: np.ndarray | None = None,
    *,
    color_by: str = "tissue",
    edges: bool = True,
) -> list[MarkerData]:
    """The (deformed) tissue mesh as a TRIANGLE_LIST (ns ``tissue``) and a LINE_LIST of edges.

    Parameters
    ----------
    mesh : TissueMesh or DisplayMesh
        A material-frame 3-node mesh, or the :class:`~needle_planner.core.mesh.DisplayMesh`
        of a simulator (``NeedleSimulator.display_mesh``; pass it when drawing many frames: it
        holds the edges, and draws 6-node elements through their mid-edge nodes so that their
        edges bend with the field).
    displacement : numpy.ndarray, optional
        ``(2N,)`` displacement [m] of the drawn nodes (the FE nodes, corners first); world
        positions are ``nodes + u``. Non-finite entries are shown undeformed so the markers
        never carry NaN.
    color_by : str
        ``"tissue"`` (one colour per region, rigid regions white) or ``"displacement"``.
    edges : bool
        Also return the element edges (ns ``tissue_edges``).
    """
    view = mesh if isinstance(mesh, DisplayMesh) else display_mesh(mesh)
    nodes = view.nodes
    if displacement is not None:
        u = np.asarray(displacement, dtype=float).reshape(-1, 2)
        u = np.where(np.isfinite(u), u, 0.0)
    else:
        u = np.zeros_like(nodes)
    world = nodes + u
    triangles = view.triangles
    if color_by == "displacement":
        rgba = displacement_colors(np.hypot(u[:, 0], u[:, 1]))[triangles.reshape(-1)]
    elif color_by == "tissue":
        regions = np.asarray(view.mesh.element_region, dtype=np.int64)
        palette = np.array(REGION_COLORS)
        elem_rgba = palette[regions % len(palette)]
        rigid = np.asarray(view.mesh.rigid_elements, dtype=bool)
        elem_rgba[rigid] = RIGID_COLOR
        rgba = np.repeat(elem_rgba[view.triangle_element], 3, axis=0)
    else:
        raise InvalidRequestError("color_by", color_by, "must be 'tissue' or 'displacement'")
    out = [
        MarkerData("tissue", 0, Marker.TRIANGLE_LIST, world[triangles.reshape(-1)], colors=rgba)
    ]
    if edges:
        out.append(
            MarkerData("tissue_edges", 0, Marker.LINE_LIST, world[view.edge_pairs.reshape(-1)],
                       color=EDGE_COLOR, scale=(2.0e-4, 2.0e-4, 2.0e-4))
        )
    return out


def bevel_direction(needle_world: np.ndarray, bevel: str) -> np.ndarray | None:
    """Unit ``[y, z]`` normal at the needle's tip toward the side the bevel turns it.

    The tip direction ``q`` is that of the needle's last segment; a ``left`` bevel turns the
    needle toward increasing angle (``dq/dtheta = (q_z, -q_y)``), a ``right`` one the other
    way. None when the needle has no segment of non-zero length.
    """
    pts = _finite_points(needle_world)
    sign = {"left": 1.0, "right": -1.0}.get(bevel)
    if sign is None:
        raise InvalidRequestError("bevel", bevel, "must be 'left' or 'right'")
    if len(pts) < 2:
        return None
    q = pts[-1] - pts[-2]
    norm = float(np.hypot(q[0], q[1]))
    if not norm > 0.0:
        return None
    return sign * np.array([q[1], -q[0]]) / norm


def needle_markers(needle_world: np.ndarray, tip_world: np.ndarray,
                   bevel: str | None = None) -> list[MarkerData]:
    """The needle as a LINE_STRIP (ns ``needle``) and its tip as a SPHERE (ns ``tip``).

    With ``bevel`` (the side at the tip's depth, ``InsertionPlan.bevel_at``), an ARROW (ns
    ``bevel``) from the tip toward the side the bevel turns the needle, coloured per side
    (:data:`BEVEL_COLORS`), :data:`BEVEL_ARROW_LENGTH` long.
    """
    pts = _finite_points(needle_world)
    tip_yz = np.asarray(tip_world, dtype=float)
    if not np.isfinite(tip_yz).all():
        tip_yz = pts[-1] if len(pts) else np.zeros(2)
    normal = None if bevel is None else bevel_direction(pts, bevel)
    if len(pts) == 1:  # a LINE_STRIP needs two points
        pts = np.vstack([pts, pts])
    out = [
        MarkerData("needle", 0, Marker.LINE_STRIP, pts, color=NEEDLE_COLOR,
                   scale=(8.0e-4, 8.0e-4, 8.0e-4)),
        MarkerData("tip", 0, Marker.SPHERE, np.zeros((0, 2)), color=TIP_COLOR,
                   scale=(1.2e-3, 1.2e-3, 1.2e-3), position=(float(tip_yz[0]), float(tip_yz[1]))),
    ]
    if normal is not None:
        # ARROW from points: scale = (shaft diameter, head diameter, head length) [m]
        arrow = np.vstack([tip_yz, tip_yz + BEVEL_ARROW_LENGTH * normal])
        out.append(MarkerData("bevel", 0, Marker.ARROW, arrow, color=BEVEL_COLORS[bevel],
                              scale=(4.0e-4, 9.0e-4, 1.0e-3)))
    return out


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
    m.pose.position = Point(x=0.0, y=float(data.position[0]), z=float(data.position[1]))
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
