"""Point location in a triangle mesh (material frame) with a uniform grid of element buckets.

:class:`PointLocator` answers "which element contains this point, with which barycentric
coordinates" for many points (``locate``, a numba kernel with a plain-numpy twin
``locate_numpy`` that a test compares with) or for one point (``locate_one``), and "where does
this segment first cross the mesh boundary" (``first_boundary_crossing``).

Points on an edge or a node (within ``tol`` in barycentric coordinates) are found; among the
elements that contain a point, the one whose smallest barycentric coordinate is largest wins
(ties: the lowest element index), so the answer is deterministic.
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import numba
import numpy as np

from needle_planner.core.mesh import TissueMesh

logger = logging.getLogger(__name__)

#: default tolerance on barycentric coordinates (a point is inside if all are >= -tol)
BARY_TOL = 1e-9


@numba.njit(cache=True)
def _locate_one_kernel(
    py: float,
    pz: float,
    origin: np.ndarray,
    inv_h: float,
    ncy: int,
    ncz: int,
    cell_start: np.ndarray,
    cell_items: np.ndarray,
    affine: np.ndarray,
    tol: float,
) -> tuple[int, float, float, float]:  # pragma: no cover - compiled
    fy = (py - origin[0]) * inv_h
    fz = (pz - origin[1]) * inv_h
    if not (fy >= 0.0 and fz >= 0.0 and fy < ncy and fz < ncz):
        return -1, 0.0, 0.0, 0.0
    c = int(fz) * ncy + int(fy)
    best = -1
    best_min = -np.inf
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    for idx in range(cell_start[c], cell_start[c + 1]):
        e = cell_items[idx]
        dy = py - affine[e, 0]
        dz = pz - affine[e, 1]
        l1 = affine[e, 2] * dy + affine[e, 3] * dz
        l2 = affine[e, 4] * dy + affine[e, 5] * dz
        l0 = 1.0 - l1 - l2
        mn = min(l0, min(l1, l2))
        if mn > best_min:
            best_min = mn
            best = e
            b0 = l0
            b1 = l1
            b2 = l2
    if best >= 0 and best_min >= -tol:
        return best, b0, b1, b2
    return -1, 0.0, 0.0, 0.0


@numba.njit(cache=True)
def _locate_kernel(
    points: np.ndarray,
    origin: np.ndarray,
    inv_h: float,
    ncy: int,
    ncz: int,
    cell_start: np.ndarray,
    cell_items: np.ndarray,
    affine: np.ndarray,
    tol: float,
    out_elem: np.ndarray,
    out_bary: np.ndarray,
) -> None:  # pragma: no cover - compiled
    for k in range(points.shape[0]):
        e, b0, b1, b2 = _locate_one_kernel(points[k, 0], points[k, 1], origin, inv_h, ncy, ncz,
                                           cell_start, cell_items, affine, tol)
        out_elem[k] = e
        out_bary[k, 0] = b0
        out_bary[k, 1] = b1
        out_bary[k, 2] = b2


@numba.njit(cache=True)
def _first_crossing_kernel(
    py: float, pz: float, qy: float, qz: float, ba: np.ndarray, be: np.ndarray, scale: float
) -> tuple[int, float]:  # pragma: no cover - compiled
    dy = qy - py
    dz = qz - pz
    dl = math.sqrt(dy * dy + dz * dz)
    if dl == 0.0:
        return -1, 0.0
    tol_len = 1e-10 * scale
    t_tol = tol_len / dl
    nb = ba.shape[0]
    ts = np.empty(nb)
    ok = np.zeros(nb, dtype=np.bool_)
    leave = np.zeros(nb, dtype=np.bool_)
    t_first = np.inf
    for i in range(nb):
        ey = be[i, 0]
        ez = be[i, 1]
        el = math.sqrt(ey * ey + ez * ez)
        denom = dy * ez - dz * ey
        if not abs(denom) > 1e-12 * dl * el:
            continue
        apy = ba[i, 0] - py
        apz = ba[i, 1] - pz
        t = (apy * ez - apz * ey) / denom
        u = (apy * dz - apz * dy) / denom
        u_tol = tol_len / el
        if t < -t_tol or t > 1.0 + t_tol or u < -u_tol or u > 1.0 + u_tol:
            continue
        tc = min(max(t, 0.0), 1.0)
        leaving = denom > 0.0
        if not leaving and not tc > t_tol:
            continue
        ok[i] = True
        leave[i] = leaving
        ts[i] = tc
        if tc < t_first:
            t_first = tc
    best = -1
    best_leave = False
    for i in range(nb):
        if ok[i] and ts[i] <= t_first + t_tol:
            if best < 0 or (leave[i] and not best_leave):
                best = i
                best_leave = leave[i]
    if best < 0:
        return -1, 0.0
    return best, ts[best]


class LocatorArrays(NamedTuple):
    """The bucket grid of a :class:`PointLocator` as plain arrays, for compiled callers."""

    origin: np.ndarray  # (2,) lower corner of the grid [m]
    inv_h: float  # 1 / cell size [1/m]
    ncy: int  # cells along y
    ncz: int  # cells along z
    cell_start: np.ndarray  # (ncy * ncz + 1,) offsets into cell_items
    cell_items: np.ndarray  # element indices per cell
    affine: np.ndarray  # (m, 6) element origin and inverse affine map
    tol: float  # barycentric tolerance


@numba.njit(cache=True)
def locate_point(py: float, pz: float,
                 loc: LocatorArrays) -> tuple[int, float, float, float]:  # pragma: no cover
    """Compiled one-point lookup: ``(element or -1, b0, b1, b2)`` of ``(py, pz)`` [m]."""
    return _locate_one_kernel(py, pz, loc.origin, loc.inv_h, loc.ncy, loc.ncz, loc.cell_start,
                              loc.cell_items, loc.affine, loc.tol)


def barycentric(triangle: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(3,)`` of ``point`` in the triangle ``(3, 2)`` (any point)."""
    a, b, c = np.asarray(triangle, dtype=np.float64)
    m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
    l12 = np.linalg.solve(m, np.asarray(point, dtype=np.float64) - a)
    return np.array([1.0 - l12[0] - l12[1], l12[0], l12[1]])


class PointLocator:
    """Element and barycentric coordinates of material-frame points in a :class:`TissueMesh`.

    Parameters
    ----------
    mesh : TissueMesh
        The mesh (reference configuration).
    cell_size : float, optional
        Bucket size [m]; default the square root of the mean element area.
    tol : float
        Barycentric tolerance: a point is in an element if every coordinate is ``>= -tol``.
    """

    def __init__(self, mesh: TissueMesh, cell_size: float | None = None,
                 tol: float = BARY_TOL) -> None:
        self.mesh = mesh
        self.tol = float(tol)
        nodes = mesh.nodes
        tri = nodes[mesh.elements]  # (m, 3, 2)
        a = tri[:, 0]
        e1 = tri[:, 1] - a
        e2 = tri[:, 2] - a
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        if np.any(det <= 0.0):
            raise ValueError("PointLocator needs a mesh of counter-clockwise, non-degenerate "
                             "elements")
        # (a_y, a_z, inverse affine map rows): [l1, l2] = M (p - a)
        self._affine = np.ascontiguousarray(
            np.column_stack([a[:, 0], a[:, 1], e2[:, 1] / det, -e2[:, 0] / det,
                             -e1[:, 1] / det, e1[:, 0] / det])
        )
        lo = nodes.min(axis=0)
        hi = nodes.max(axis=0)
        span = hi - lo
        if cell_size is None:
            cell_size = math.sqrt(0.5 * float(det.sum()) / mesh.n_elements)
        pad = 1e-9 * float(np.hypot(*span))
        self._origin = lo - pad
        self._h = float(cell_size)
        self._inv_h = 1.0 / self._h
        self._ncy = max(1, int(math.ceil((span[0] + 2 * pad) * self._inv_h)))
        self._ncz = max(1, int(math.ceil((span[1] + 2 * pad) * self._inv_h)))
        # element bounding boxes (slightly enlarged so points on an edge find both sides)
        tlo = tri.min(axis=1) - pad - self._origin
        thi = tri.max(axis=1) + pad - self._origin
        i0 = np.clip(np.floor(tlo[:, 0] * self._inv_h).astype(np.int64), 0, self._ncy - 1)
        i1 = np.clip(np.floor(thi[:, 0] * self._inv_h).astype(np.int64), 0, self._ncy - 1)
        j0 = np.clip(np.floor(tlo[:, 1] * self._inv_h).astype(np.int64), 0, self._ncz - 1)
        j1 = np.clip(np.floor(thi[:, 1] * self._inv_h).astype(np.int64), 0, self._ncz - 1)
        ni = i1 - i0 + 1
        nj = j1 - j0 + 1
        count = ni * nj
        elem_of = np.repeat(np.arange(mesh.n_elements, dtype=np.int64), count)
        local = np.arange(elem_of.size) - np.repeat(np.cumsum(count) - count, count)
        ci = i0[elem_of] + local % ni[elem_of]
        cj = j0[elem_of] + local // ni[elem_of]
        cell = cj * self._ncy + ci
        order = np.lexsort((elem_of, cell))
        self._cell_items = np.ascontiguousarray(elem_of[order])
        ncell = self._ncy * self._ncz
        self._cell_start = np.zeros(ncell + 1, dtype=np.int64)
        np.cumsum(np.bincount(cell, minlength=ncell), out=self._cell_start[1:])
        # boundary edges for crossings
        b = mesh.boundary_edges
        self._ba = np.ascontiguousarray(nodes[b[:, 0]])
        self._be = np.ascontiguousarray(nodes[b[:, 1]] - nodes[b[:, 0]])
        self._scale = float(np.hypot(*span))
        logger.debug("PointLocator: %d x %d cells of %.3g m, %.2f elements per cell",
                     self._ncy, self._ncz, self._h, self._cell_items.size / ncell)

    # ----------------------------------------------------------------------------------------
    def arrays(self) -> LocatorArrays:
        """The bucket grid as :class:`LocatorArrays` (for :func:`locate_point`)."""
        return LocatorArrays(self._origin, self._inv_h, self._ncy, self._ncz, self._cell_start,
                             self._cell_items, self._affine, self.tol)

    def locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Containing element of each point (numba kernel).

        Parameters
        ----------
        points : ndarray
            ``(k, 2)`` material-frame points ``[y, z]`` [m].

        Returns
        -------
        element : ndarray
            ``(k,)`` int64 element index, -1 outside the mesh.
        barycentric : ndarray
            ``(k, 3)`` coordinates with respect to the element's nodes (zeros outside).
        """
        pts = np.ascontiguousarray(np.atleast_2d(points), dtype=np.float64)
        elem = np.empty(pts.shape[0], dtype=np.int64)
        bary = np.empty((pts.shape[0], 3), dtype=np.float64)
        _locate_kernel(pts, self._origin, self._inv_h, self._ncy, self._ncz, self._cell_start,
                       self._cell_items, self._affine, self.tol, elem, bary)
        return elem, bary

    def locate_numpy(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plain-numpy twin of :meth:`locate` (same answers)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        k = pts.shape[0]
        elem = -np.ones(k, dtype=np.int64)
        bary = np.zeros((k, 3))
        fy = (pts[:, 0] - self._origin[0]) * self._inv_h
        fz = (pts[:, 1] - self._origin[1]) * self._inv_h
        ok = (fy >= 0.0) & (fz >= 0.0) & (fy < self._ncy) & (fz < self._ncz)
        idx_pts = np.flatnonzero(ok)
        if idx_pts.size == 0:
            return elem, bary
        cell = fz[ok].astype(np.int64) * self._ncy + fy[ok].astype(np.int64)
        start = self._cell_start[cell]
        count = self._cell_start[cell + 1] - start
        width = int(count.max()) if count.size else 0
        if width == 0:
            return elem, bary
        slot = np.arange(width)
        valid = slot[None, :] < count[:, None]
        cand = self._cell_items[np.where(valid, start[:, None] + slot[None, :], 0)]
        aff = self._affine[cand]  # (k', w, 6)
        dy = pts[idx_pts, 0][:, None] - aff[..., 0]
        dz = pts[idx_pts, 1][:, None] - aff[..., 1]
        l1 = aff[..., 2] * dy + aff[..., 3] * dz
        l2 = aff[..., 4] * dy + aff[..., 5] * dz
        l0 = 1.0 - l1 - l2
        mn = np.minimum(l0, np.minimum(l1, l2))
        mn = np.where(valid, mn, -np.inf)
        best = np.argmax(mn, axis=1)
        rows = np.arange(idx_pts.size)
        found = mn[rows, best] >= -self.tol
        sel = idx_pts[found]
        elem[sel] = cand[rows, best][found]
        bary[sel, 0] = l0[rows, best][found]
        bary[sel, 1] = l1[rows, best][found]
        bary[sel, 2] = l2[rows, best][found]
        return elem, bary

    def locate_one(self, point: np.ndarray) -> tuple[int, np.ndarray]:
        """Fast path for one point: ``(element or -1, barycentric (3,))``."""
        e, b0, b1, b2 = _locate_one_kernel(
            float(point[0]), float(point[1]), self._origin, self._inv_h, self._ncy, self._ncz,
            self._cell_start, self._cell_items, self._affine, self.tol
        )
        return int(e), np.array([b0, b1, b2])

    def locate_brute_force(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference answer by testing every element (slow; for tests)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        aff = self._affine
        dy = pts[:, 0][:, None] - aff[None, :, 0]
        dz = pts[:, 1][:, None] - aff[None, :, 1]
        l1 = aff[None, :, 2] * dy + aff[None, :, 3] * dz
        l2 = aff[None, :, 4] * dy + aff[None, :, 5] * dz
        l0 = 1.0 - l1 - l2
        mn = np.minimum(l0, np.minimum(l1, l2))
        best = np.argmax(mn, axis=1)
        rows = np.arange(pts.shape[0])
        found = mn[rows, best] >= -self.tol
        elem = np.where(found, best, -1)
        bary = np.where(found[:, None],
                        np.column_stack([l0[rows, best], l1[rows, best], l2[rows, best]]), 0.0)
        return elem, bary

    def interpolate(self, nodal_values: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Linear interpolation of nodal values at points (NaN outside the mesh).

        ``nodal_values`` has shape ``(n,)`` or ``(n, d)``; a ``(2 n,)`` DOF vector must be
        reshaped to ``(n, 2)`` by the caller.
        """
        vals = np.asarray(nodal_values, dtype=np.float64)
        elem, bary = self.locate(points)
        nodes = self.mesh.elements[np.maximum(elem, 0)]  # (k, 3)
        if vals.ndim == 1:
            out = np.einsum("kj,kj->k", bary, vals[nodes])
            out[elem < 0] = np.nan
        else:
            out = np.einsum("kj,kjd->kd", bary, vals[nodes])
            out[elem < 0] = np.nan
        return out

    # ----------------------------------------------------------------------------------------
    def boundary_crossings(self, p: np.ndarray, q: np.ndarray) -> list[tuple[int, float, bool]]:
        """Every boundary edge the segment ``p -> q`` meets: ``(edge, t, leaving)``, sorted.

        ``t`` in ``[0, 1]`` is the fraction along the segment; ``leaving`` is whether the
        segment moves out of the tissue across that edge. Edges parallel to the segment are
        not reported (touching along an edge is not a crossing).
        """
        p = np.asarray(p, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        d = q - p
        dl = math.hypot(d[0], d[1])
        if dl == 0.0:
            return []
        e = self._be
        ap = self._ba - p
        denom = d[0] * e[:, 1] - d[1] * e[:, 0]
        el = np.hypot(e[:, 0], e[:, 1])
        ok = np.abs(denom) > 1e-12 * dl * el
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ap[:, 0] * e[:, 1] - ap[:, 1] * e[:, 0]) / denom
            u = (ap[:, 0] * d[1] - ap[:, 1] * d[0]) / denom
        tol_len = 1e-10 * self._scale
        t_tol = tol_len / dl
        u_tol = tol_len / el
        hit = ok & (t >= -t_tol) & (t <= 1.0 + t_tol) & (u >= -u_tol) & (u <= 1.0 + u_tol)
        # outward normal of a CCW boundary edge e is (e_z, -e_y)
        leaving = (d[0] * e[:, 1] - d[1] * e[:, 0]) > 0.0
        out = []
        for i in np.flatnonzero(hit):
            ti = float(min(max(t[i], 0.0), 1.0))
            out.append((int(i), ti, bool(leaving[i])))
        out.sort(key=lambda r: (r[1], not r[2], r[0]))
        return out

    def first_boundary_crossing(self, p: np.ndarray, q: np.ndarray) -> tuple[int, float] | None:
        """First boundary edge the segment ``p -> q`` crosses, as ``(edge_index, t)``.

        numba kernel; :meth:`first_boundary_crossing_numpy` is its plain-numpy twin, whose
        docstring gives the rules.
        """
        e, t = _first_crossing_kernel(float(p[0]), float(p[1]), float(q[0]), float(q[1]),
                                      self._ba, self._be, self._scale)
        if e < 0:
            return None
        return int(e), float(t)

    def first_boundary_crossing_numpy(
        self, p: np.ndarray, q: np.ndarray
    ) -> tuple[int, float] | None:
        """First boundary edge the segment ``p -> q`` crosses, as ``(edge_index, t)``.

        ``edge_index`` indexes ``mesh.boundary_edges`` (so ``mesh.boundary_edge_fixed`` tells
        a fixed edge from a free one) and ``t`` in ``[0, 1]`` is the fraction along the
        segment. Crossings both ways (leaving or entering the tissue) count; a segment that
        starts on the boundary and moves inward does not cross there. At a boundary node
        shared by two edges, the edge the segment leaves through wins, then the lower index.
        Returns None when the segment meets no boundary edge.
        """
        p = np.asarray(p, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        dl = math.hypot(q[0] - p[0], q[1] - p[1])
        t_start = 1e-10 * self._scale / dl if dl > 0 else 0.0
        hits = [h for h in self.boundary_crossings(p, q) if h[2] or h[1] > t_start]
        if not hits:
            return None
        t_first = hits[0][1]
        ties = [h for h in hits if h[1] <= t_first + t_start]
        edge, t, _ = min(ties, key=lambda h: (not h[2], h[0]))
        return edge, t
