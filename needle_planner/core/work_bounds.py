"""Work bounds: the largest inputs the core accepts, stated once and checked before work starts.

Every limit here is refused by name (the key path of the field that makes the work too large,
the limit and the amount asked for) *before* the work that it bounds begins: a hostile or
mistaken input costs a fast one-line error, never minutes of simulation or gigabytes of memory.

The limits are chosen far above every shipped scene at every fidelity level. The finest level,
``reference``, quarters the cut and frame time steps and divides the element area by 16; the
shipped scenes then need at most 640 frames, 640 cuts, 40 shaft nodes and an estimated 16,000
mesh nodes, so one more refinement beyond ``reference`` (another quarter) still passes every
limit with a margin of at least 7x (2,560 frames and cuts; the levels keep the shaft spacing).

A scene file is read through :func:`needle_planner.core.scene_io.read_scene_yaml`, which
applies the file limits (:data:`MAX_SCENE_FILE_BYTES`, :data:`MAX_YAML_NODES`,
:data:`MAX_YAML_DEPTH`); :func:`needle_planner.core.scene.scene_from_dict` applies the others.
"""

from __future__ import annotations

import math
from typing import Any

from needle_planner.core.errors import InvalidSceneError, ModelTooLargeError, NeedlePlannerError


class SceneTooLargeError(InvalidSceneError, ModelTooLargeError):
    """A scene asks for more work than a limit of this module allows.

    Both a scene error and a model-too-large error, so callers catching either see it.
    """


#: largest scene file read [bytes] (1 MiB; the shipped scenes are 1.5-4.5 kB)
MAX_SCENE_FILE_BYTES = 1 << 20
#: most YAML nodes in a scene file (the shipped ones have 106-310), counted with every alias
#: expanded (a billion-laughs bomb is refused after composing only its few literal nodes,
#: since an alias adds the stored size of its anchor; a file at the size limit is refused
#: after ~0.25 s)
MAX_YAML_NODES = 50_000
#: deepest YAML nesting: keys and indices from the document root to a node (the scene format
#: needs 5: tissue.regions[i].polygon[j][k])
MAX_YAML_DEPTH = 32
#: most vertices of one polygon (boundary, region, refinement zone or obstacle)
MAX_POLYGON_VERTICES = 10_000
#: most obstacles in a scene or a planning request
MAX_OBSTACLES = 1_000
#: most obstacle vertices in all (every obstacle together)
MAX_OBSTACLE_VERTICES = 50_000
#: most tissue regions or refinement zones in a scene
MAX_REGIONS = 1_000
#: largest |coordinate| of a polygon vertex or point [m]: beyond it areas and squared lengths
#: lose the relative precision the validation tolerances assume (1e15 m squared is 1e30)
MAX_COORDINATE = 1.0e15
#: most insertion frames one insertion to ``insertion.d_max`` may need:
#: ``d_max / (insertion_speed * time_step)``
MAX_FRAMES = 20_000
#: most cut steps one insertion to ``insertion.d_max`` may need: ``d_max / cut_step``
MAX_CUTS = 20_000
#: most shaft (friction) nodes a needle inserted to ``insertion.d_max`` may carry:
#: ``d_max / shaft_node_spacing``
MAX_SHAFT_NODES = 5_000
#: largest ``mesh.max_nodes`` accepted (the default is 200,000)
MAX_MESH_NODES = 2_000_000


def check_count(
    count: float, limit: int, key_path: str, value: Any, what: str,
    error: type[NeedlePlannerError] = ModelTooLargeError,
) -> None:
    """Refuse ``count`` units of work above ``limit``.

    Parameters
    ----------
    count : float
        Units of work the input asks for (may be inf or huge).
    limit : int
        Largest accepted count.
    key_path : str
        Field named in the error.
    value : Any
        Its value, shown in the error.
    what : str
        What is counted and how, e.g. ``"frames (d_max / (insertion_speed * time_step))"``.
    error : type
        Exception class raised (:class:`SceneTooLargeError` for scene fields).

    Raises
    ------
    error
        ``count > limit`` (or ``count`` is NaN).
    """
    if not count <= limit:
        shown = f"{count:.3g}" if isinstance(count, float) else str(count)
        raise error(
            key_path, value, f"needs {shown} {what}, more than the limit of {limit}"
        )


def insertion_counts(
    depth: float, insertion_speed: float, time_step: float, cut_step: float,
    shaft_node_spacing: float,
) -> dict[str, float]:
    """Frames, cuts and shaft nodes an insertion to ``depth`` [m] needs.

    Parameters
    ----------
    depth : float
        Insertion depth [m].
    insertion_speed : float
        Needle speed ``v`` [m/s].
    time_step : float
        Frame duration ``h`` [s].
    cut_step : float
        Cut length ``d_cut`` [m].
    shaft_node_spacing : float
        Spacing of shaft nodes [m].

    Returns
    -------
    dict
        ``{"frames": depth / (v h), "cuts": depth / d_cut, "shaft_nodes": depth / spacing}``
        (floats; inf when a quotient overflows).
    """
    def ratio(num: float, den: float) -> float:
        try:
            q = num / den
        except (OverflowError, ZeroDivisionError):
            return math.inf
        return q if math.isfinite(q) else math.inf

    advance = insertion_speed * time_step
    return {
        "frames": ratio(depth, advance) if advance > 0.0 else math.inf,
        "cuts": ratio(depth, cut_step),
        "shaft_nodes": ratio(depth, shaft_node_spacing),
    }


#: reference scales used to decide which field a too-large insertion is blamed on: the depth
#: when it exceeds REFERENCE_DEPTH by more than the needle steps fall short of their defaults
REFERENCE_DEPTH = 0.1  # [m]
REFERENCE_SPEED = 0.05  # [m/s]
REFERENCE_TIME_STEP = 0.01  # [s]
REFERENCE_ADVANCE = REFERENCE_SPEED * REFERENCE_TIME_STEP  # needle advance per frame [m]
REFERENCE_CUT_STEP = 5.0e-4  # [m]
REFERENCE_SHAFT_SPACING = 2.0e-3  # [m]


def check_insertion_work(
    depth: float, insertion_speed: float, time_step: float, cut_step: float,
    shaft_node_spacing: float, depth_key: str = "insertion.d_max",
    needle_key: str = "needle", error: type[NeedlePlannerError] = ModelTooLargeError,
) -> None:
    """Refuse an insertion to ``depth`` [m] needing more than the frame, cut or shaft limits.

    The refusal names the field that makes the work large: ``depth_key`` when the depth is
    further above :data:`REFERENCE_DEPTH` than the needle step is below its reference (the
    default needle's), else ``needle.insertion_speed`` or ``needle.time_step`` (frames),
    ``needle.cut_step`` (cuts) or ``needle.shaft_node_spacing`` (shaft nodes); the message
    gives the depth, the step and the limit. A simulator may call this with the depth it was
    asked for (``depth_key`` names that field).

    Raises
    ------
    error
        More than :data:`MAX_FRAMES` frames, :data:`MAX_CUTS` cuts or :data:`MAX_SHAFT_NODES`
        shaft nodes (default :class:`ModelTooLargeError`).
    """
    n = insertion_counts(depth, insertion_speed, time_step, cut_step, shaft_node_spacing)
    depth_excess = depth / REFERENCE_DEPTH
    advance = insertion_speed * time_step
    # a frame count is blamed on the speed or the time step, whichever is further below the
    # default needle's (0.05 m/s, 0.01 s)
    slow = REFERENCE_SPEED / insertion_speed >= REFERENCE_TIME_STEP / time_step
    frame_field, frame_value = (("insertion_speed", insertion_speed) if slow
                                else ("time_step", time_step))
    checks = (
        ("frames", MAX_FRAMES, frame_field, frame_value,
         REFERENCE_ADVANCE / advance if advance > 0.0 else math.inf,
         f"frames ({depth:.6g} m / (insertion_speed {insertion_speed:.6g} m/s * time_step "
         f"{time_step:.6g} s))"),
        ("cuts", MAX_CUTS, "cut_step", cut_step, REFERENCE_CUT_STEP / cut_step,
         f"cut steps ({depth:.6g} m / cut_step {cut_step:.6g} m)"),
        ("shaft_nodes", MAX_SHAFT_NODES, "shaft_node_spacing", shaft_node_spacing,
         REFERENCE_SHAFT_SPACING / shaft_node_spacing,
         f"shaft nodes ({depth:.6g} m / shaft_node_spacing {shaft_node_spacing:.6g} m)"),
    )
    for name, limit, field_name, value, step_excess, what in checks:
        if n[name] <= limit:
            continue
        if depth_excess >= step_excess:
            check_count(n[name], limit, depth_key, depth, f"{what} at this depth", error)
        check_count(n[name], limit, f"{needle_key}.{field_name}", value,
                    f"{what} to reach {depth_key}", error)


def check_vertex_count(
    points: Any, key_path: str, error: type[NeedlePlannerError] = ModelTooLargeError
) -> None:
    """Refuse a polygon with more than :data:`MAX_POLYGON_VERTICES` vertices, in O(1).

    Only ``len(points)`` is taken (nothing is converted), so a million-vertex list is refused
    before any O(N) work. Objects without a length are left to the polygon validation.

    Raises
    ------
    error
        Too many vertices (key path ``key_path``; the value shown is the count).
    """
    if isinstance(points, (str, bytes)):
        return
    try:
        n = len(points)
    except TypeError:
        return
    if n > MAX_POLYGON_VERTICES:
        raise error(
            key_path, f"<{n} vertices>",
            f"a polygon may have at most {MAX_POLYGON_VERTICES} vertices (has {n})",
        )


def check_polygon_set(
    polygons: Any, key_path: str, error: type[NeedlePlannerError] = ModelTooLargeError
) -> None:
    """Refuse a list of obstacle polygons above the count and vertex limits, in O(len).

    Checks :data:`MAX_OBSTACLES`, :data:`MAX_POLYGON_VERTICES` for each polygon and
    :data:`MAX_OBSTACLE_VERTICES` in all, looking only at ``len()`` of the list and of each
    polygon (nothing is converted). Meant for scene obstacles and for planning requests
    before their (O(N log N)) validation starts.

    Raises
    ------
    error
        Key path ``key_path`` (the count) or ``key_path[i]`` (a polygon's vertices).
    """
    try:
        n = len(polygons)
    except TypeError:
        return
    check_count(n, MAX_OBSTACLES, key_path, f"<{n} obstacles>", "obstacles", error)
    total = 0
    for i, poly in enumerate(polygons):
        check_vertex_count(poly, f"{key_path}[{i}]", error)
        try:
            total += 0 if isinstance(poly, (str, bytes)) else len(poly)
        except TypeError:
            continue
    check_count(total, MAX_OBSTACLE_VERTICES, key_path, f"<{total} vertices>",
                "obstacle vertices in all", error)
