"""Plane geometry of the tissue slice: directions, polygons, rays and segments.

Points are ``[y, z]`` float64 arrays. An angle ``phi`` is measured from +z toward +y, so the
unit direction of ``phi`` is ``(sin phi, cos phi)``. Polygons are ``(k, 2)`` arrays, not
closed, counter-clockwise in the (y, z) plane (positive shoelace area with y as the first
coordinate); edge ``i`` joins vertex ``i`` and vertex ``(i + 1) % k``.

Everything here is plain numpy (plus shapely for the simplicity test of polygons and the
STRtree of :func:`overlapping_pairs`).
"""

from __future__ import annotations

import logging
import math
from typing import Any, Sequence

import numpy as np

from needle_planner.core.errors import InvalidRequestError, InvalidSceneError, NeedlePlannerError
from needle_planner.core.work_bounds import MAX_COORDINATE

logger = logging.getLogger(__name__)

#: relative tolerance (times the polygon's bounding-box diagonal) for "on the boundary"
BOUNDARY_RTOL = 1e-9
#: point x edge work arrays are built in chunks of at most this many entries (memory bound)
CHUNK_ENTRIES = 2_000_000


# --------------------------------------------------------------------------------------------
# directions
# --------------------------------------------------------------------------------------------
def direction(phi: float | np.ndarray) -> np.ndarray:
    """Unit direction of the angle ``phi`` [rad] measured from +z toward +y.

    Parameters
    ----------
    phi : float or ndarray
        Angle(s) [rad].

    Returns
    -------
    ndarray
        ``[sin phi, cos phi]``, shape ``(..., 2)``.
    """
    phi = np.asarray(phi, dtype=np.float64)
    return np.stack([np.sin(phi), np.cos(phi)], axis=-1)


def angle_of(q: np.ndarray) -> float:
    """Angle [rad] of the direction ``q = [y, z]`` (inverse of :func:`direction`).

    Returns ``atan2(q[0], q[1])`` in ``(-pi, pi]``.
    """
    return float(math.atan2(float(q[0]), float(q[1])))


def rotate_direction(q: np.ndarray, angle: float) -> np.ndarray:
    """Rotate direction(s) ``q`` by ``angle`` [rad] toward increasing angle.

    ``rotate_direction(direction(phi), a) == direction(phi + a)``; the length of ``q`` is kept.

    Parameters
    ----------
    q : ndarray
        Vector(s) ``[y, z]``, shape ``(2,)`` or ``(..., 2)``.
    angle : float
        Rotation [rad]; positive turns toward +y when pointing along +z (bevel ``left``).
    """
    q = np.asarray(q, dtype=np.float64)
    c, s = math.cos(angle), math.sin(angle)
    y = q[..., 0] * c + q[..., 1] * s
    z = q[..., 1] * c - q[..., 0] * s
    return np.stack([y, z], axis=-1)


def rotate_points(points: np.ndarray, center: np.ndarray, angle: float) -> np.ndarray:
    """Rotate points about ``center`` by ``angle`` [rad] toward increasing angle.

    The same rotation as :func:`rotate_direction`, applied to ``points - center``.
    """
    points = np.asarray(points, dtype=np.float64)
    center = np.asarray(center, dtype=np.float64)
    return center + rotate_direction(points - center, angle)


def bevel_sign(bevel: str) -> int:
    """Turning sign of a bevel: ``"left"`` -> +1 (increasing angle), ``"right"`` -> -1.

    Raises
    ------
    InvalidRequestError
        For any other value (key path ``bevel``).
    """
    if bevel == "left":
        return 1
    if bevel == "right":
        return -1
    raise InvalidRequestError("bevel", bevel, "must be 'left' or 'right'")


# --------------------------------------------------------------------------------------------
# polygons
# --------------------------------------------------------------------------------------------
def polygon_signed_area(points: Any) -> float:
    """Shoelace area [m^2] of a polygon, positive when counter-clockwise (y first).

    Parameters
    ----------
    points : array_like
        ``(k, 2)`` vertices ``[y, z]``, not closed.
    """
    p = np.asarray(points, dtype=np.float64)
    y, z = p[:, 0], p[:, 1]
    # subtract a reference point to limit cancellation for polygons far from the origin
    y = y - y.mean()
    z = z - z.mean()
    return float(0.5 * np.sum(y * np.roll(z, -1) - np.roll(y, -1) * z))


def polygon_area(points: Any) -> float:
    """Unsigned area [m^2] of a polygon."""
    return abs(polygon_signed_area(points))


def polygon_scale(polygon: np.ndarray) -> float:
    """Length of the bounding-box diagonal of a polygon [m] (used for tolerances)."""
    p = np.asarray(polygon, dtype=np.float64)
    return float(np.hypot(*(p.max(axis=0) - p.min(axis=0))))


def normalize_polygon_with_index(
    points: Any, key_path: str, error: type[NeedlePlannerError] = InvalidSceneError
) -> tuple[np.ndarray, np.ndarray]:
    """Validate a polygon and return it counter-clockwise, with the source vertex indices.

    Same checks as :func:`normalize_polygon`. The second array gives, for each returned vertex,
    the index of the input vertex it came from (useful to remap edge numbers). Vertex 0 stays
    vertex 0 when the orientation is reversed.
    """
    _refuse_non_numbers(points, key_path, error)
    try:
        p = np.array(points, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise error(key_path, points, f"must be a list of [y, z] number pairs ({exc})") from None
    if p.ndim != 2 or p.shape[1] != 2:
        raise error(key_path, points, "must be a list of [y, z] pairs, shape (k, 2)")
    if not np.all(np.isfinite(p)):
        raise error(key_path, points, "vertices must be finite numbers (no NaN or inf)")
    if p.size and not float(np.abs(p).max()) <= MAX_COORDINATE:
        raise error(
            key_path, points,
            f"coordinates too large: |y| or |z| up to {float(np.abs(p).max()):.3g} m, limit "
            f"{MAX_COORDINATE:.0e} m (areas and squared lengths would overflow float64)",
        )
    index = np.arange(p.shape[0], dtype=np.int64)
    if p.shape[0] > 0:
        keep = np.ones(p.shape[0], dtype=bool)
        keep[1:] = np.any(p[1:] != p[:-1], axis=1)
        p, index = p[keep], index[keep]
        while p.shape[0] > 1 and np.all(p[-1] == p[0]):
            p, index = p[:-1], index[:-1]
    if p.shape[0] < 3:
        raise error(key_path, points, "a polygon needs at least 3 distinct vertices")
    area = polygon_signed_area(p)
    scale = polygon_scale(p)
    # collinear: every vertex within round-off of the line through p[0] and the farthest one
    rel = p - p[0]
    far = rel[int(np.argmax(np.hypot(rel[:, 0], rel[:, 1])))]
    spread = float(np.abs(_cross(far[None, :], rel)).max())
    if not spread > 1e-12 * scale * scale:
        raise error(key_path, points, "polygon has zero area (all vertices collinear)")
    import shapely

    ring = shapely.LinearRing(p)
    if not ring.is_simple:
        raise error(key_path, points, "polygon is self-intersecting (not simple)")
    if not abs(area) > 1e-12 * scale * scale:
        raise error(key_path, points, "polygon has zero area")
    if area < 0.0:
        order = np.concatenate([[0], np.arange(p.shape[0] - 1, 0, -1)])
        p, index = p[order], index[order]
    return np.ascontiguousarray(p), index


def _refuse_non_numbers(points: Any, key_path: str, error: type[NeedlePlannerError]) -> None:
    """Refuse booleans as coordinates (numpy would silently turn ``True`` into 1.0).

    Numeric strings stay accepted, as for every scene number (YAML 1.1 reads ``1e-3`` as a
    string); other strings fail the float conversion. Callers bound the vertex count first
    (:func:`~.work_bounds.check_vertex_count`; the scene does), since this loops over the
    vertices; numeric arrays are not looped over.
    """
    if isinstance(points, np.ndarray):
        if points.dtype.kind == "b":
            raise error(key_path, points, "coordinates must be numbers (got booleans)")
        if points.dtype.kind != "O":
            return
    if isinstance(points, (str, bytes)):
        raise error(key_path, points, "must be a list of [y, z] number pairs (got a string)")
    try:
        vertices = list(points)
    except TypeError:
        return  # np.array reports it
    for i, v in enumerate(vertices):
        if isinstance(v, (str, bytes)):
            raise error(key_path, v, f"vertex {i} must be a [y, z] pair of numbers")
        try:
            coords = list(v)
        except TypeError:
            continue  # np.array reports the shape
        for c in coords[:3]:
            if isinstance(c, (bool, np.bool_)):
                raise error(key_path, v, f"vertex {i}: coordinates must be numbers (not "
                            "booleans)")


def normalize_polygon(
    points: Any, key_path: str, error: type[NeedlePlannerError] = InvalidSceneError
) -> np.ndarray:
    """Validate a polygon and return it as a counter-clockwise float64 ``(k, 2)`` array.

    Consecutive duplicate vertices and a repeated closing vertex are removed; a clockwise
    polygon is reversed (orientation is normalized, never an error).

    Parameters
    ----------
    points : array_like
        Vertices ``[[y, z], ...]`` [m].
    key_path : str
        Key path named in the error, e.g. ``"tissue.regions[1].polygon"``.
    error : type
        Exception class raised (default :class:`InvalidSceneError`).

    Raises
    ------
    error
        Not a ``(k, 2)`` array of finite numbers, fewer than 3 distinct vertices, zero area,
        or self-intersecting.
    """
    return normalize_polygon_with_index(points, key_path, error)[0]


def point_in_polygon(points: Any, polygon: np.ndarray, tol: float | None = None) -> np.ndarray:
    """Whether points lie in the closed polygon (boundary included within ``tol``).

    Parameters
    ----------
    points : array_like
        ``(2,)`` or ``(k, 2)`` points ``[y, z]`` [m].
    polygon : ndarray
        ``(p, 2)`` polygon (either orientation).
    tol : float, optional
        Distance [m] to the boundary counted as on it; default ``BOUNDARY_RTOL`` times the
        polygon's bounding-box diagonal.

    Returns
    -------
    ndarray of bool
        Shape ``()`` for a single point, else ``(k,)``.
    """
    pts = np.asarray(points, dtype=np.float64)
    single = pts.ndim == 1
    pts = np.atleast_2d(pts)
    poly = np.asarray(polygon, dtype=np.float64)
    if tol is None:
        tol = BOUNDARY_RTOL * polygon_scale(poly)
    chunk = max(1, CHUNK_ENTRIES // max(poly.shape[0], 1))
    if pts.shape[0] > chunk:
        result = np.concatenate([point_in_polygon(pts[i:i + chunk], poly, tol)
                                 for i in range(0, pts.shape[0], chunk)])
        return result[0] if single else result
    a = poly
    b = np.roll(poly, -1, axis=0)
    py = pts[:, 0:1]
    pz = pts[:, 1:2]
    ay, az, by, bz = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    # crossing number with a ray toward +y
    straddle = (az > pz) != (bz > pz)
    with np.errstate(divide="ignore", invalid="ignore"):
        y_cross = ay + (pz - az) * (by - ay) / (bz - az)
    crossings = np.sum(straddle & (py < y_cross), axis=1)
    inside = (crossings % 2) == 1
    near = point_segment_distance(pts, a, b).min(axis=1) <= tol
    result = inside | near
    return result[0] if single else result


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances [m] from each point to each segment ``a[j] -> b[j]``; shape ``(k, s)``."""
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    e = b - a  # (s, 2)
    ee = np.einsum("ij,ij->i", e, e)
    rel = pts[:, None, :] - a[None, :, :]  # (k, s, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ee > 0.0, np.einsum("ksj,sj->ks", rel, e) / ee, 0.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a[None, :, :] + t[..., None] * e[None, :, :]
    return np.hypot(pts[:, None, 0] - closest[..., 0], pts[:, None, 1] - closest[..., 1])


def distance_to_boundary(points: Any, polygon: np.ndarray) -> np.ndarray:
    """Distance [m] from each point to the polygon's boundary, shape ``(k,)`` (or scalar)."""
    pts = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    p2 = np.atleast_2d(pts)
    b = np.roll(poly, -1, axis=0)
    chunk = max(1, CHUNK_ENTRIES // max(poly.shape[0], 1))
    d = np.concatenate([point_segment_distance(p2[i:i + chunk], poly, b).min(axis=1)
                        for i in range(0, p2.shape[0], chunk)])
    return d[0] if pts.ndim == 1 else d


def signed_distance(points: Any, polygon: np.ndarray) -> np.ndarray:
    """Signed distance [m] to the polygon: negative inside, positive outside."""
    pts = np.asarray(points, dtype=np.float64)
    d = np.atleast_1d(distance_to_boundary(np.atleast_2d(pts), polygon))
    inside = point_in_polygon(np.atleast_2d(pts), polygon, tol=0.0)
    s = np.where(inside, -d, d)
    return s[0] if pts.ndim == 1 else s


# --------------------------------------------------------------------------------------------
# rays and segments against polygons
# --------------------------------------------------------------------------------------------
def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _line_edge_parameters(
    p: np.ndarray, d: np.ndarray, polygon: np.ndarray, t_max: float
) -> np.ndarray:
    """Parameters ``t`` in ``[0, t_max]`` where ``p + t d`` meets the polygon's boundary.

    Collinear overlaps contribute the parameters of both overlap ends.
    """
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    e = b - a
    dd = float(d @ d)
    scale = max(polygon_scale(polygon), math.sqrt(dd) * (t_max if math.isfinite(t_max) else 1))
    tol_len = BOUNDARY_RTOL * scale
    denom = _cross(d, e)  # (s,)
    ap = a - p
    t_out: list[np.ndarray] = []
    elen = np.hypot(e[:, 0], e[:, 1])
    dlen = math.sqrt(dd)
    parallel = np.abs(denom) <= 1e-12 * dlen * elen
    nz = ~parallel
    if np.any(nz):
        t = _cross(ap[nz], e[nz]) / denom[nz]
        u = _cross(ap[nz], d) / denom[nz]
        u_tol = tol_len / np.maximum(elen[nz], 1e-300)
        ok = (u >= -u_tol) & (u <= 1.0 + u_tol)
        t_out.append(t[ok])
    if np.any(parallel):
        # distance of each parallel edge's line from the ray's line
        off = np.abs(_cross(ap[parallel], d)) / dlen
        col = off <= tol_len
        if np.any(col):
            ea = a[parallel][col]
            eb = b[parallel][col]
            ta = (ea - p) @ d / dd
            tb = (eb - p) @ d / dd
            lo = np.minimum(ta, tb)
            hi = np.maximum(ta, tb)
            # the overlap of [lo, hi] with [0, t_max] contributes its two ends
            lo_c = np.maximum(lo, 0.0)
            hi_c = np.minimum(hi, t_max)
            has = lo_c <= hi_c
            t_out.append(lo_c[has])
            t_out.append(hi_c[has])
    if not t_out:
        return np.zeros(0)
    t_all = np.concatenate(t_out)
    t_tol = tol_len / dlen
    t_all = t_all[(t_all >= -t_tol) & (t_all <= t_max + t_tol)]
    return np.sort(np.clip(t_all, 0.0, t_max))


def ray_polygon_entry(origin: Any, q: Any, polygon: np.ndarray) -> float | None:
    """Smallest ``s >= 0`` such that ``origin + s q`` lies in the closed polygon.

    Parameters
    ----------
    origin : array_like
        Ray start ``[y, z]`` [m].
    q : array_like
        Ray direction ``[y, z]`` (not necessarily unit; ``s`` is in units of ``|q|``).
    polygon : ndarray
        ``(k, 2)`` polygon.

    Returns
    -------
    float or None
        0.0 if ``origin`` is already inside (or on the boundary), None if the ray misses.
    """
    p = np.asarray(origin, dtype=np.float64)
    d = np.asarray(q, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    if bool(point_in_polygon(p, poly)):
        return 0.0
    if not float(d @ d) > 0.0:
        return None
    t = _line_edge_parameters(p, d, poly, math.inf)
    if t.size == 0:
        return None
    return float(t[0])


def segment_polygon_exit(p: Any, q: Any, polygon: np.ndarray) -> float | None:
    """Fraction ``t`` in ``[0, 1]`` where the segment ``p -> q`` first leaves the polygon.

    The segment is meant to start inside the closed polygon; running along the boundary or
    touching it at a vertex is not leaving. Returns 0.0 if ``p`` is outside already, and None
    if the whole segment stays in the closed polygon.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    if not bool(point_in_polygon(p, poly)):
        return 0.0
    d = q - p
    if not float(d @ d) > 0.0:
        return None
    t = _line_edge_parameters(p, d, poly, 1.0)
    cuts = np.unique(np.concatenate([[0.0], t, [1.0]]))
    if cuts.size < 2:
        return None
    mids = 0.5 * (cuts[:-1] + cuts[1:])
    inside = point_in_polygon(p + mids[:, None] * d, poly)
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return None
    return float(cuts[outside[0]])


def segments_intersect(p1: Any, p2: Any, q1: Any, q2: Any, tol: float = 0.0) -> bool:
    """Whether the closed segments ``p1 p2`` and ``q1 q2`` share a point (within ``tol``)."""
    a = np.asarray([p1, p2], dtype=np.float64)
    b = np.asarray([q1, q2], dtype=np.float64)
    d = min(
        point_segment_distance(a, b[0:1], b[1:2]).min(),
        point_segment_distance(b, a[0:1], a[1:2]).min(),
    )
    if d <= tol:
        return True
    r = a[1] - a[0]
    s = b[1] - b[0]
    den = float(_cross(r, s))
    if den == 0.0:
        return False
    w = b[0] - a[0]
    t = float(_cross(w, s)) / den
    u = float(_cross(w, r)) / den
    return 0.0 <= t <= 1.0 and 0.0 <= u <= 1.0


# --------------------------------------------------------------------------------------------
# sets of polygons
# --------------------------------------------------------------------------------------------
def overlapping_pairs(
    polygons: Sequence[np.ndarray], rtol: float = 1e-12
) -> list[tuple[int, int, float]]:
    """Pairs of polygons whose interiors overlap, in O(N log N) (shapely STRtree).

    Parameters
    ----------
    polygons : sequence of ndarray
        ``(k, 2)`` simple polygons [m].
    rtol : float
        An overlap counts when its area exceeds ``rtol * scale**2``, ``scale`` the larger
        bounding-box diagonal of the pair (shared edges and round-off do not count).

    Returns
    -------
    list of (int, int, float)
        ``(i, j, area)`` with ``i < j`` and the overlap area [m^2], sorted by ``(j, i)`` (so
        the first entry names the earliest polygon that overlaps an earlier one).
    """
    import shapely

    if len(polygons) < 2:
        return []
    geoms = np.array([shapely.Polygon(np.asarray(p, dtype=np.float64)) for p in polygons],
                     dtype=object)
    tree = shapely.STRtree(geoms)
    left, right = tree.query(geoms, predicate="intersects")
    keep = left < right
    i, j = left[keep], right[keep]
    if i.size == 0:
        return []
    areas = shapely.area(shapely.intersection(geoms[i], geoms[j]))
    scales = np.array([polygon_scale(p) for p in polygons])
    limit = rtol * np.maximum(scales[i], scales[j]) ** 2
    hit = np.flatnonzero(areas > limit)
    pairs = [(int(i[k]), int(j[k]), float(areas[k])) for k in hit]
    return sorted(pairs, key=lambda t: (t[1], t[0]))
