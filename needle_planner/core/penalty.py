"""The planning objective of the paper (§IV): clearance, implied depth, and the penalty f̂.

For a sampled needle path ``p_s`` (material frame, ``s`` = arc length from the base):

- ``c_s`` is the signed distance from ``p_s`` to the nearest obstacle boundary, negative inside
  an obstacle (:func:`signed_clearance`, shapely; :class:`ObstacleSet` also has a plain-numpy
  twin used on large batches);
- the implied insertion depth ``d`` is the arc length of the path point nearest the target
  (:func:`path_point_nearest`, on segments, not only vertices);
- the clearance *verdict*, the minimum clearance of a path, is exact on the polyline
  (:meth:`ObstacleSet.polyline_clearance`: the exact segment-polygon distance when the path
  stays outside every obstacle, negative when it enters one however thin), so no obstacle
  thinner than a sample step is missed;
- the clearance violation is ``V = int_0^d max(-c_s + eps_o, 0) ds`` (trapezoid rule on the
  path truncated at ``d``, with extra samples so no step is longer than ``max_step``);
- the penalty objective is
  ``f = d + mu * max(||p_d - t|| - eps_t, 0)^2 + mu * V^2`` (:func:`penalty_objective`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numba import njit

logger = logging.getLogger(__name__)


#: points evenly spaced along a path piece inside an obstacle at which the penetration depth
#: is evaluated, besides the piece's vertices and segment midpoints
#: (:meth:`ObstacleSet.polyline_clearance`)
PENETRATION_SAMPLES = 32


class ObstacleSet:
    """Polygonal obstacles prepared once for fast signed-clearance queries.

    Parameters
    ----------
    obstacles : sequence of ndarray
        ``(k, 2)`` polygons [m] (non-overlapping).
    """

    def __init__(self, obstacles: Sequence[np.ndarray]) -> None:
        import shapely

        self.polygons = tuple(np.asarray(o, dtype=np.float64) for o in obstacles)
        self._shapes = [shapely.Polygon(p) for p in self.polygons]
        self._rings = [shapely.LinearRing(p) for p in self.polygons]
        for g in self._shapes + self._rings:
            shapely.prepare(g)
        self._tree = shapely.STRtree(self._shapes) if self._shapes else None
        if self.polygons:
            self._a = np.concatenate(self.polygons)
            self._b = np.concatenate([np.roll(p, -1, axis=0) for p in self.polygons])
            lo = np.concatenate([p.min(axis=0)[None] for p in self.polygons])
            hi = np.concatenate([p.max(axis=0)[None] for p in self.polygons])
            self.bbox = (lo.min(axis=0), hi.max(axis=0))
            self.min_size = float(min(np.min(h - low) for low, h in zip(lo, hi)))
        else:
            self._a = self._b = np.zeros((0, 2))
            self.bbox = None
            self.min_size = math.inf
        sizes = [p.shape[0] for p in self.polygons]
        self._start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    def __len__(self) -> int:
        return len(self.polygons)

    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, b, start)``: the polygons' edges ``a[i] -> b[i]`` [m] in one array.

        Polygon ``k`` has the edges ``start[k]:start[k + 1]``: the arrays of the compiled
        clearance (:func:`point_clearance`).
        """
        return self._a, self._b, self._start

    def signed_clearance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [m] of each point to the nearest obstacle (negative inside), shapely.

        ``+inf`` for every point when there is no obstacle.
        """
        import shapely

        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        out = np.full(pts.shape[0], np.inf)
        if not self.polygons:
            return out
        geoms = shapely.points(pts)
        for shape, ring in zip(self._shapes, self._rings):
            dist = shapely.distance(ring, geoms)
            inside = shapely.contains_xy(shape, pts[:, 0], pts[:, 1])
            out = np.minimum(out, np.where(inside, -dist, dist))
        return out

    def polyline_clearance(self, path: np.ndarray) -> float:
        """Exact minimum signed clearance [m] of the polyline ``path`` to the obstacles.

        Outside every obstacle it is the exact minimum distance between the polyline's
        segments and the obstacle polygons (shapely/GEOS, on segments, not samples); ``0.0``
        when the path only touches an obstacle's boundary. When the path enters an obstacle's
        interior it is negative: minus the deepest penetration, the largest distance to the
        obstacle's boundary over the pieces of the path inside it (evaluated at the pieces'
        vertices, segment midpoints and :data:`PENETRATION_SAMPLES` points along each piece;
        a chord across a slab is deepest at its middle, so a wall's half thickness is exact),
        and never ``>= 0``
        (at least ``-tiny``), so a path through a wall of any thickness has a negative
        clearance. ``+inf`` without obstacles.

        Parameters
        ----------
        path : ndarray
            ``(k, 2)`` polyline ``[y, z]`` [m].
        """
        import shapely

        pts = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]  # a diverged path's NaN tail says nothing
        if not self.polygons or pts.shape[0] == 0:
            return math.inf
        keep = np.ones(pts.shape[0], dtype=bool)
        keep[1:] = np.any(pts[1:] != pts[:-1], axis=1)
        pts = pts[keep]
        if pts.shape[0] < 2:
            return float(self.signed_clearance(pts)[0])
        line = shapely.LineString(pts)
        hits = self._tree.query(line, predicate="intersects")
        if hits.size:
            touch = set(self._tree.query(line, predicate="touches").tolist())
            entered = [int(k) for k in hits if int(k) not in touch]
            if entered:
                depth = max(self._penetration(line, k) for k in entered)
                return -max(depth, np.finfo(np.float64).tiny)
            return 0.0
        _, dist = self._tree.query_nearest(line, return_distance=True, all_matches=False)
        return float(np.min(dist))

    def _penetration(self, line: Any, k: int) -> float:
        """Largest distance [m] to obstacle ``k``'s boundary of the line's pieces inside it.

        Evaluated at each piece's vertices, its segment midpoints and
        :data:`PENETRATION_SAMPLES` points evenly spaced along it.
        """
        import shapely

        inner = shapely.intersection(line, self._shapes[k])
        a = self._a[self._start[k]:self._start[k + 1]]
        b = self._b[self._start[k]:self._start[k + 1]]
        best = 0.0
        for part in shapely.get_parts(inner):
            c = shapely.get_coordinates(part)
            if c.shape[0] < 2:
                continue
            seg = np.hypot(*(c[1:] - c[:-1]).T)
            arc = np.concatenate([[0.0], np.cumsum(seg)])
            if not arc[-1] > 0.0:
                continue
            u = np.linspace(0.0, arc[-1], PENETRATION_SAMPLES + 1)
            even = np.column_stack([np.interp(u, arc, c[:, 0]), np.interp(u, arc, c[:, 1])])
            pts = np.concatenate([c, 0.5 * (c[1:] + c[:-1]), even])
            chunk = max(1, 2_000_000 // max(a.shape[0], 1))
            for i in range(0, pts.shape[0], chunk):
                dist, _ = _distance_and_inside(pts[i:i + chunk], a, b)
                best = max(best, float(dist.max()))
        return best

    def signed_clearance_fast(self, points: np.ndarray) -> np.ndarray:
        """Compiled (numba) twin of :meth:`signed_clearance`, for ``(k, 2)`` points."""
        pts = np.ascontiguousarray(np.atleast_2d(points), dtype=np.float64)
        if not self.polygons:
            return np.full(pts.shape[0], np.inf)
        return _signed_clearance_kernel(pts, self._a, self._b, self._start)

    def signed_clearance_numpy(self, points: np.ndarray) -> np.ndarray:
        """Plain-numpy twin of :meth:`signed_clearance` (vectorized over points and edges).

        Accepts ``(..., 2)`` points and returns an array of shape ``points.shape[:-1]``.
        """
        pts = np.asarray(points, dtype=np.float64)
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 2)
        if not self.polygons:
            return np.full(shape, np.inf)
        out = np.full(flat.shape[0], np.inf)
        start = 0
        for poly in self.polygons:
            k = poly.shape[0]
            a, b = self._a[start:start + k], self._b[start:start + k]
            start += k
            dist, inside = _distance_and_inside(flat, a, b)
            out = np.minimum(out, np.where(inside, -dist, dist))
        return out.reshape(shape)


def _distance_and_inside(
    pts: np.ndarray, a: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance of points to the closed polyline of edges ``a -> b`` and the crossing parity."""
    e = b - a
    ee = np.einsum("ij,ij->i", e, e)
    ry = pts[:, None, 0] - a[None, :, 0]
    rz = pts[:, None, 1] - a[None, :, 1]
    t = np.clip((ry * e[None, :, 0] + rz * e[None, :, 1]) / np.maximum(ee, 1e-300), 0.0, 1.0)
    dy = ry - t * e[None, :, 0]
    dz = rz - t * e[None, :, 1]
    dist = np.sqrt((dy * dy + dz * dz).min(axis=1))
    pz = pts[:, None, 1]
    straddle = (a[None, :, 1] > pz) != (b[None, :, 1] > pz)
    with np.errstate(divide="ignore", invalid="ignore"):
        y_cross = a[None, :, 0] + (pz - a[None, :, 1]) * e[None, :, 0] / e[None, :, 1]
    inside = (np.sum(straddle & (pts[:, None, 0] < y_cross), axis=1) % 2) == 1
    return dist, inside


def _signed_clearance_kernel(
    pts: np.ndarray, a: np.ndarray, b: np.ndarray, start: np.ndarray
) -> np.ndarray:
    """Signed distance of points to the nearest of the polygons whose edges are a -> b."""
    return _signed_clearance_loop(pts, a, b, start)


def signed_clearance(
    points: np.ndarray, obstacles: Sequence[np.ndarray] | ObstacleSet
) -> np.ndarray:
    """Signed distance [m] from each point to the nearest obstacle boundary (negative inside).

    Parameters
    ----------
    points : ndarray
        ``(k, 2)`` points ``[y, z]`` [m].
    obstacles : sequence of ndarray or ObstacleSet
        Non-overlapping polygons.

    Returns
    -------
    ndarray
        ``(k,)``; ``+inf`` everywhere when there is no obstacle.
    """
    obs = obstacles if isinstance(obstacles, ObstacleSet) else ObstacleSet(obstacles)
    return obs.signed_clearance(points)


@dataclass(frozen=True)
class NearestPoint:
    """The path point nearest a target.

    Attributes
    ----------
    d : float
        Arc length [m] of the nearest point (the implied insertion depth).
    point : ndarray
        ``(2,)`` the nearest point [m].
    index : int
        Segment index ``i`` (between path points ``i`` and ``i + 1``).
    fraction : float
        Position in that segment, in ``[0, 1]``.
    distance : float
        Distance [m] from the nearest point to the target (the tip error at depth ``d``).
    """

    d: float
    point: np.ndarray
    index: int
    fraction: float
    distance: float


def path_point_nearest(path: np.ndarray, s: np.ndarray, target: np.ndarray) -> NearestPoint:
    """Nearest point to ``target`` on the polyline ``path`` (segments included).

    Ties are resolved toward the smallest arc length (a NaN distance counts as the smallest,
    as ``numpy.argmin`` has it).
    """
    path = np.ascontiguousarray(path, dtype=np.float64)
    s = np.ascontiguousarray(s, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    i, fr, cy, cz, dist = nearest_kernel(path, float(t[0]), float(t[1]))
    d = float(s[i] + fr * (s[i + 1] - s[i])) if path.shape[0] > 1 else float(s[0])
    return NearestPoint(d, np.array([cy, cz]), int(i), float(fr), float(dist))


@njit(cache=True)
def nearest_kernel(path: np.ndarray, ty: float, tz: float
                   ) -> tuple[int, float, float, float, float]:
    """``(segment, fraction, point y, point z, distance)`` of the nearest polyline point."""
    if path.shape[0] == 1:
        return 0, 0.0, path[0, 0], path[0, 1], math.hypot(path[0, 0] - ty, path[0, 1] - tz)
    best_i = 0
    best_f = 0.0
    best_y = 0.0
    best_z = 0.0
    best_d = np.inf
    for i in range(path.shape[0] - 1):
        ay = path[i, 0]
        az = path[i, 1]
        ey = path[i + 1, 0] - ay
        ez = path[i + 1, 1] - az
        ee = ey * ey + ez * ez
        f = ((ty - ay) * ey + (tz - az) * ez) / max(ee, 1e-300)
        if f < 0.0:
            f = 0.0
        elif f > 1.0:
            f = 1.0
        if not ee > 0.0:
            f = 0.0
        cy = ay + f * ey
        cz = az + f * ez
        dist = math.hypot(cy - ty, cz - tz)
        if dist < best_d or (math.isnan(dist) and not math.isnan(best_d)) or i == 0:
            best_i, best_f, best_y, best_z, best_d = i, f, cy, cz, dist
            if math.isnan(dist):
                break
    return best_i, best_f, best_y, best_z, best_d


def paths_nearest(points: np.ndarray, s: np.ndarray, target: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`path_point_nearest` of each padded path of a batch, in one compiled pass.

    ``points`` ``(n, m, 2)`` and ``s`` ``(n, m)`` (a path shorter than ``m`` repeats its last
    point). Returns the distances [m] ``(n,)`` and the depths ``d`` [m] ``(n,)``.
    """
    t = np.asarray(target, dtype=np.float64)
    return _paths_nearest_kernel(np.ascontiguousarray(points, dtype=np.float64),
                                 np.ascontiguousarray(s, dtype=np.float64),
                                 float(t[0]), float(t[1]))


@njit(cache=True)
def _paths_nearest_kernel(points: np.ndarray, s: np.ndarray, ty: float, tz: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    n = s.shape[0]
    dist = np.empty(n)
    d = np.empty(n)
    for r in range(n):
        dist[r], d[r] = padded_nearest(points[r], s[r], ty, tz)
    return dist, d


@njit(cache=True)
def padded_nearest(points: np.ndarray, s: np.ndarray, ty: float, tz: float
                   ) -> tuple[float, float]:
    """``(distance, d)``: the nearest point of one (padded) path to the target and its depth.

    ``points`` (m, 2), ``s`` (m,); :func:`nearest_kernel`'s segment and fraction, the depth
    interpolated on that segment (``s[0]`` for a single point).
    """
    i, fr, _, _, dist = nearest_kernel(points, ty, tz)
    d = s[i] + fr * (s[i + 1] - s[i]) if s.shape[0] > 1 else s[0]
    return dist, d


def path_first_within(
    path: np.ndarray, s: np.ndarray, target: np.ndarray, radius: float
) -> tuple[float, np.ndarray] | None:
    """Smallest arc length ``d`` [m] at which the polyline enters the disk ``|p - t| <= radius``.

    Exact on segments (a quadratic per segment). Returns ``(d, p_d)`` or None if the path
    never comes within ``radius`` of the target. This is the shortest depth that meets the
    target constraint along a given path.
    """
    path = np.ascontiguousarray(path, dtype=np.float64)
    s = np.ascontiguousarray(s, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    i, u, py, pz = _first_within_kernel(path, float(t[0]), float(t[1]), float(radius))
    if i < 0:
        return None
    if i == 0 and u < 0.0:  # the path starts inside the disk
        return float(s[0]), path[0].copy()
    return float(s[i] + u * (s[i + 1] - s[i])), np.array([py, pz])


@njit(cache=True)
def _first_within_kernel(path: np.ndarray, ty: float, tz: float, radius: float
                         ) -> tuple[int, float, float, float]:
    """``(segment, fraction, y, z)`` of the polyline's entry into the disk; segment -1: never.

    Fraction ``-1`` on segment 0: the first point is inside.
    """
    r2 = radius * radius
    ry = path[0, 0] - ty
    rz = path[0, 1] - tz
    if ry * ry + rz * rz <= r2:
        return 0, -1.0, path[0, 0], path[0, 1]
    for i in range(path.shape[0] - 1):
        ay = path[i, 0] - ty
        az = path[i, 1] - tz
        ey = path[i + 1, 0] - path[i, 0]
        ez = path[i + 1, 1] - path[i, 1]
        a_ = ey * ey + ez * ez
        bh = ay * ey + az * ez
        c = (ay * ay + az * az) - r2
        disc = bh * bh - a_ * c
        ok = a_ > 0.0 and disc >= 0.0
        if c <= 0.0:
            u = 0.0
        elif ok:
            u = (-bh - math.sqrt(max(disc, 0.0))) / a_
        else:
            u = np.inf
        if (ok and u >= 0.0 and u <= 1.0) or c <= 0.0:
            return i, u, path[i, 0] + u * ey, path[i, 1] + u * ez
    return -1, 0.0, 0.0, 0.0


def truncate_path(path: np.ndarray, s: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """The part of the polyline with arc length ``<= d`` (interpolating the end point)."""
    path = np.asarray(path, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    if d >= s[-1]:
        return path, s
    if d <= s[0]:
        return path[:1].copy(), s[:1].copy()
    i = int(np.searchsorted(s, d, side="right")) - 1
    w = (d - s[i]) / (s[i + 1] - s[i]) if s[i + 1] > s[i] else 0.0
    end = path[i] + w * (path[i + 1] - path[i])
    keep = s[: i + 1] < d
    return (
        np.concatenate([path[: i + 1][keep], end[None]]),
        np.concatenate([s[: i + 1][keep], [d]]),
    )


def refine_path(
    path: np.ndarray, s: np.ndarray, max_step: float
) -> tuple[np.ndarray, np.ndarray]:
    """Insert samples so that no step of the polyline is longer than ``max_step`` [m]."""
    path = np.asarray(path, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    if path.shape[0] < 2 or not (max_step > 0.0 and math.isfinite(max_step)):
        return path, s
    ds = np.diff(s)
    n_sub = np.maximum(1, np.ceil(ds / max_step).astype(np.int64))
    if np.all(n_sub == 1):
        return path, s
    seg = np.repeat(np.arange(ds.size), n_sub)
    first = np.cumsum(n_sub) - n_sub
    offsets = (np.arange(seg.size) - first[seg]) / n_sub[seg]
    pts = path[seg] + offsets[:, None] * (path[seg + 1] - path[seg])
    ss = s[seg] + offsets * ds[seg]
    return np.concatenate([pts, path[-1:]]), np.concatenate([ss, s[-1:]])


def violation_integral(
    path: np.ndarray,
    s: np.ndarray,
    obstacles: ObstacleSet,
    clearance: float,
    max_step: float | None = None,
    depth: float | None = None,
    use_numba: bool = True,
) -> tuple[float, float]:
    """``int_0^d max(-c_s + eps_o, 0) ds`` [m^2] (trapezoid rule) and the minimum clearance [m].

    Parameters
    ----------
    path, s : ndarray
        The polyline and its arc lengths.
    obstacles : ObstacleSet
        Obstacles.
    clearance : float
        Required clearance ``eps_o`` [m].
    max_step : float, optional
        Longest step between samples [m]; default :func:`default_sample_step`.
    depth : float, optional
        Integrate up to this arc length only (default: the whole path).
    use_numba : bool
        Use the compiled kernel (default) or its plain-numpy twin (truncate, refine, sample).

    Returns
    -------
    (float, float)
        The violation integral (sampled) and the minimum clearance ``min_s c_s`` up to the
        depth: exact on the polyline (:meth:`ObstacleSet.polyline_clearance`, negative when
        the path enters an obstacle however thin) and never above the smallest sample;
        ``inf`` without obstacles.
    """
    if len(obstacles) == 0:
        return 0.0, math.inf
    if max_step is None:
        max_step = default_sample_step(obstacles, clearance)
    path = np.ascontiguousarray(path, dtype=np.float64)
    s = np.ascontiguousarray(s, dtype=np.float64)
    d = float(s[-1]) if depth is None else float(depth)
    if use_numba:
        integral, sampled = _compiled_samples(path, s, obstacles, clearance, max_step, d)
        return integral, min(sampled, obstacles.polyline_clearance(truncate_path(path, s, d)[0]))
    tp, ts = truncate_path(path, s, d)
    pts, ss = refine_path(tp, ts, max_step)
    c = obstacles.signed_clearance_numpy(pts)
    g = np.maximum(clearance - c, 0.0)
    integral = float(np.sum(0.5 * (g[1:] + g[:-1]) * np.diff(ss))) if ss.size > 1 else 0.0
    return integral, min(float(c.min()), obstacles.polyline_clearance(tp))


def _compiled_samples(path: np.ndarray, s: np.ndarray, obstacles: ObstacleSet,
                      clearance: float, max_step: float, depth: float) -> tuple[float, float]:
    """The compiled samples' violation integral and minimum clearance.

    ``path`` and ``s`` contiguous float64; the polyline up to ``depth`` [m] sampled at most
    ``max_step`` apart (:func:`_violation_kernel`).
    """
    out = _violation_kernel(path, s, depth, float(max_step), float(clearance),
                            obstacles._a, obstacles._b, obstacles._start)
    return float(out[0]), float(out[1])


#: tolerance [m] by which :func:`clearance_at_least`'s compiled polyline distance is lowered
#: before it may stand for the exact one (both are rounded computations of one distance
#: between points within metres of the origin: they differ by about 1e-17 m)
DISTANCE_LOWER_TOL = 1e-9


def clearance_at_least(
    path: np.ndarray,
    s: np.ndarray,
    obstacles: ObstacleSet,
    clearance: float,
    max_step: float,
    depth: float,
    accept: Any,
) -> bool | None:
    """``accept(violation_integral(path, s, obstacles, clearance, max_step, depth)[1])``.

    The same verdict as the minimum clearance of :func:`violation_integral` passed to
    ``accept``, a non-decreasing predicate (``accept(x)`` and ``y >= x`` imply ``accept(y)``,
    e.g. ``lambda c: min(c, 1.0) - eps_o - margin >= 0``), without the exact (shapely)
    polyline clearance when it cannot change the verdict. That minimum is
    ``min(sampled, exact)``, so ``accept`` of it is ``accept(sampled) and accept(exact)``:

    - when the sampled minimum (the compiled samples, computed anyway) is not accepted,
      neither is the minimum: False;
    - else every sample is outside every obstacle (when ``accept`` refuses clearances
      ``<= 0``, as a required clearance does), and a lower bound of the exact clearance is
      the compiled minimum distance between the path's segments and the obstacles' edges
      (0 where they cross) minus :data:`DISTANCE_LOWER_TOL`: accepted, the exact clearance is
      accepted too: True;
    - else the exact clearance decides, as in :func:`violation_integral`.

    None when that minimum is not a number (a path with NaN samples: it is NaN exactly when
    the sampled minimum is), where a caller's comparisons may differ from ``accept``'s.
    """
    if len(obstacles) == 0:
        return bool(accept(math.inf))
    path = np.ascontiguousarray(path, dtype=np.float64)
    s = np.ascontiguousarray(s, dtype=np.float64)
    _, sampled = _compiled_samples(path, s, obstacles, clearance, max_step, float(depth))
    if math.isnan(sampled):
        return None
    if not accept(sampled):
        return False
    tp = truncate_path(path, s, float(depth))[0]
    if not accept(0.0) and np.all(np.isfinite(tp)):
        lower = float(_polyline_edge_distance(np.ascontiguousarray(tp), obstacles._a,
                                              obstacles._b)) - DISTANCE_LOWER_TOL
        if accept(lower):
            return True
    return bool(accept(min(sampled, obstacles.polyline_clearance(tp))))


@njit(cache=True)
def _segment_distance(py, pz, qy, qz, ay, az, by, bz):
    """Distance between the segments ``p q`` and ``a b`` (0 when they cross)."""
    d1 = (qy - py) * (az - pz) - (qz - pz) * (ay - py)
    d2 = (qy - py) * (bz - pz) - (qz - pz) * (by - py)
    d3 = (by - ay) * (pz - az) - (bz - az) * (py - ay)
    d4 = (by - ay) * (qz - az) - (bz - az) * (qy - ay)
    if ((d1 > 0.0 and d2 < 0.0) or (d1 < 0.0 and d2 > 0.0)) and (
            (d3 > 0.0 and d4 < 0.0) or (d3 < 0.0 and d4 > 0.0)):
        return 0.0
    # not crossing: the nearest pair has an end point of one segment (finite inputs)
    best = min(_point_segment_sq(py, pz, ay, az, by - ay, bz - az),
               _point_segment_sq(qy, qz, ay, az, by - ay, bz - az),
               _point_segment_sq(ay, az, py, pz, qy - py, qz - pz),
               _point_segment_sq(by, bz, py, pz, qy - py, qz - pz))
    return math.sqrt(best)


@njit(cache=True)
def _polyline_edge_distance(pts, a, b):
    """Smallest distance between the polyline ``pts`` (or its one point) and edges ``a -> b``.

    0 where a segment crosses an edge.
    """
    best = np.inf
    n = pts.shape[0]
    for k in range(a.shape[0]):
        if n == 1:
            best = min(best, _segment_distance(pts[0, 0], pts[0, 1], pts[0, 0], pts[0, 1],
                                               a[k, 0], a[k, 1], b[k, 0], b[k, 1]))
        for i in range(n - 1):
            best = min(best, _segment_distance(pts[i, 0], pts[i, 1], pts[i + 1, 0],
                                               pts[i + 1, 1], a[k, 0], a[k, 1], b[k, 0],
                                               b[k, 1]))
    return best


@njit(cache=True)
def _point_segment_sq(py: float, pz: float, ay: float, az: float, ey: float,
                      ez: float) -> float:
    """Squared distance [m^2] from ``(py, pz)`` to the segment ``a -> a + e``."""
    ee = ey * ey + ez * ez
    f = ((py - ay) * ey + (pz - az) * ez) / ee if ee > 0.0 else 0.0
    f = min(max(f, 0.0), 1.0)
    dy = py - ay - f * ey
    dz = pz - az - f * ez
    return dy * dy + dz * dz


@njit(cache=True)
def point_clearance(
    py: float, pz: float, a: np.ndarray, b: np.ndarray, start: np.ndarray
) -> float:
    """Signed distance [m] of the point ``(py, pz)`` to the nearest polygon (< 0 inside).

    Polygons as :attr:`ObstacleSet.edges`; ``inf`` without one.
    """
    best = np.inf
    for p in range(start.shape[0] - 1):
        dmin = np.inf
        crossings = 0
        for k in range(start[p], start[p + 1]):
            ay = a[k, 0]
            az = a[k, 1]
            ey = b[k, 0] - ay
            ez = b[k, 1] - az
            dmin = min(dmin, _point_segment_sq(py, pz, ay, az, ey, ez))
            if (az > pz) != (b[k, 1] > pz):
                if py < ay + (pz - az) * ey / ez:
                    crossings += 1
        dist = math.sqrt(dmin)
        if crossings % 2 == 1:
            dist = -dist
        best = min(best, dist)
    return best


@njit(cache=True)
def _signed_clearance_loop(
    pts: np.ndarray, a: np.ndarray, b: np.ndarray, start: np.ndarray
) -> np.ndarray:
    out = np.empty(pts.shape[0])
    for i in range(pts.shape[0]):
        out[i] = point_clearance(pts[i, 0], pts[i, 1], a, b, start)
    return out


@njit(cache=True)
def _violation_kernel(
    path: np.ndarray,
    s: np.ndarray,
    depth: float,
    step: float,
    eps: float,
    a: np.ndarray,
    b: np.ndarray,
    start: np.ndarray,
) -> np.ndarray:
    """(violation integral, min clearance) of the polyline up to ``depth``, sampled at ``step``."""
    out = np.empty(2)
    c0 = point_clearance(path[0, 0], path[0, 1], a, b, start)
    cmin = c0
    g_prev = max(eps - c0, 0.0)
    s_prev = s[0]
    total = 0.0
    for i in range(path.shape[0] - 1):
        if s[i] >= depth:
            break
        seg = s[i + 1] - s[i]
        if seg <= 0.0:
            continue
        end = min(s[i + 1], depth)
        w = (end - s[i]) / seg
        ey = w * (path[i + 1, 0] - path[i, 0])
        ez = w * (path[i + 1, 1] - path[i, 1])
        length = end - s[i]
        n_sub = max(1, int(math.ceil(length / step)))
        for k in range(1, n_sub + 1):
            f = k / n_sub
            c = point_clearance(path[i, 0] + f * ey, path[i, 1] + f * ez, a, b, start)
            cmin = min(cmin, c)
            g = max(eps - c, 0.0)
            sk = s[i] + f * length
            total += 0.5 * (g + g_prev) * (sk - s_prev)
            g_prev = g
            s_prev = sk
    out[0] = total
    out[1] = cmin
    return out


def default_sample_step(obstacles: ObstacleSet, clearance: float) -> float:
    """Sample spacing [m] used for clearance integrals: fine relative to obstacles and eps_o."""
    step = obstacles.min_size / 10.0 if math.isfinite(obstacles.min_size) else 1e-3
    if clearance > 0.0:
        step = min(step, clearance / 4.0)
    return max(step, 1e-5)


@dataclass(frozen=True)
class PenaltyValue:
    """The penalty objective of one path and its parts.

    Attributes
    ----------
    f : float
        ``d + mu max(err - eps_t, 0)^2 + mu violation^2``, lengths in ``length_unit``.
    d : float
        Implied insertion depth [m] (arc length of the path point nearest the target).
    tip_error : float
        ``||p_d - t||`` [m].
    violation : float
        ``int_0^d max(-c_s + eps_o, 0) ds`` [m^2].
    min_clearance : float
        Smallest signed clearance [m] on the path up to ``d`` (``inf`` without obstacles).
    tip : ndarray
        ``p_d`` [m].
    """

    f: float
    d: float
    tip_error: float
    violation: float
    min_clearance: float
    tip: np.ndarray


def penalty_objective(
    path: np.ndarray,
    s: np.ndarray,
    target: np.ndarray,
    obstacles: Sequence[np.ndarray] | ObstacleSet,
    eps_t: float,
    eps_o: float,
    mu: float,
    max_step: float | None = None,
    length_unit: float = 1.0,
) -> PenaltyValue:
    """The paper's penalty objective f̂ of a path with implied depth (nearest point to target).

    Parameters
    ----------
    path, s : ndarray
        ``(k, 2)`` path [m] from the base and ``(k,)`` arc lengths [m].
    target : ndarray
        ``(2,)`` target [m].
    obstacles : sequence of ndarray or ObstacleSet
        Obstacles.
    eps_t, eps_o : float
        Target tolerance and obstacle clearance [m].
    mu : float
        Penalty factor, applied to lengths measured in ``length_unit``.
    max_step : float, optional
        Sample spacing for the violation integral (see :func:`violation_integral`).
    length_unit : float
        Unit [m] in which the objective is evaluated: ``f`` is
        ``d/u + mu ((err - eps_t)/u)^2 + mu (V/u^2)^2`` with ``u = length_unit`` (the paper's
        f̂ mixes a length, a squared length and a squared area, so ``mu`` only means something
        together with a unit). The other fields of the result stay in SI units.
    """
    obs = obstacles if isinstance(obstacles, ObstacleSet) else ObstacleSet(obstacles)
    near = path_point_nearest(path, s, target)
    violation, cmin = violation_integral(path, s, obs, eps_o, max_step, depth=near.d)
    u = float(length_unit)
    excess = max(near.distance - eps_t, 0.0) / u
    area = violation / (u * u)
    f = near.d / u + mu * excess * excess + mu * area * area
    return PenaltyValue(f, near.d, near.distance, violation, cmin, near.point)
