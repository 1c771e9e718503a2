"""Finite element meshes of a tissue slice (material frame).

A :class:`TissueMesh` is a dataclass of arrays; builders turn a :class:`~.scene.Scene` into one
(constrained Delaunay with Triangle, or the paper's regular right-triangle mesh).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import shapely
import triangle
from scipy.spatial import cKDTree

from needle_planner.core.errors import InvalidRequestError, InvalidSceneError, ModelTooLargeError
from needle_planner.core.geometry import point_in_polygon, point_segment_distance, polygon_scale
from needle_planner.core.scene import Material, Region, Scene

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class TissueMesh:
    """Triangle mesh of a 2D tissue slice in the material frame, with per-element materials.

    Node ``i`` has degrees of freedom ``2 i`` (y) and ``2 i + 1`` (z).
    """

    nodes: np.ndarray  # (n, 2) float64, material-frame node coordinates [y, z] [m]
    elements: np.ndarray  # (m, 3) int64, node indices of each triangle, counter-clockwise
    element_region: np.ndarray  # (m,) int64, index into region_names (0 = base tissue)
    region_names: tuple[str, ...]  # names of tissue types; region_names[0] is the base tissue
    youngs_modulus: np.ndarray  # (m,) float64, Young's modulus of each element [Pa]
    poisson_ratio: np.ndarray  # (m,) float64, Poisson ratio of each element [-]
    density: np.ndarray  # (m,) float64, mass density of each element [kg/m^3]
    rigid_elements: np.ndarray  # (m,) bool, element lies in a rigid region (bone): not cut
    fixed_nodes: np.ndarray  # (n,) bool, node held fixed (fixed edge or rigid element node)
    boundary_edges: np.ndarray  # (b, 2) int64, node pairs of the outer boundary, CCW order
    boundary_edge_fixed: np.ndarray  # (b,) bool, the boundary edge is held fixed

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return int(self.nodes.shape[0])

    @property
    def n_elements(self) -> int:
        """Number of triangles."""
        return int(self.elements.shape[0])

    @property
    def n_dofs(self) -> int:
        """Number of displacement degrees of freedom (2 per node)."""
        return 2 * self.n_nodes


# --------------------------------------------------------------------------------------------
# element quality
# --------------------------------------------------------------------------------------------
def element_signed_areas(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Signed areas [m^2] of triangles, positive when counter-clockwise in (y, z); ``(m,)``."""
    p = np.asarray(nodes, dtype=np.float64)
    t = np.asarray(elements, dtype=np.int64)
    a = p[t[:, 1]] - p[t[:, 0]]
    b = p[t[:, 2]] - p[t[:, 0]]
    return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def element_angles(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Interior angles [rad] of each triangle at its three corners; ``(m, 3)``."""
    p = np.asarray(nodes, dtype=np.float64)
    t = np.asarray(elements, dtype=np.int64)
    out = np.empty((t.shape[0], 3))
    for k in range(3):
        o = p[t[:, k]]
        u = p[t[:, (k + 1) % 3]] - o
        v = p[t[:, (k + 2) % 3]] - o
        cross = np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        dot = u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1]
        out[:, k] = np.arctan2(cross, dot)
    return out


@dataclass(frozen=True, eq=False)
class ElementQuality:
    """Per-element shape measures of a triangle mesh."""

    areas: np.ndarray  # (m,) signed areas [m^2], positive when counter-clockwise
    min_angle_deg: np.ndarray  # (m,) smallest interior angle [deg]
    max_angle_deg: np.ndarray  # (m,) largest interior angle [deg]
    aspect_ratio: np.ndarray  # (m,) longest edge / (2 sqrt(3) inradius): 1 for equilateral

    @property
    def n_inverted(self) -> int:
        """Number of elements with non-positive signed area."""
        return int(np.count_nonzero(self.areas <= 0.0))


def element_quality(nodes: np.ndarray, elements: np.ndarray) -> ElementQuality:
    """Areas, extreme angles and aspect ratios of triangles (reference or deformed nodes)."""
    p = np.asarray(nodes, dtype=np.float64)
    t = np.asarray(elements, dtype=np.int64)
    areas = element_signed_areas(p, t)
    ang = np.degrees(element_angles(p, t))
    lengths = np.stack(
        [np.hypot(*(p[t[:, (k + 1) % 3]] - p[t[:, k]]).T) for k in range(3)], axis=1
    )
    semi = 0.5 * lengths.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inradius = np.abs(areas) / semi
        aspect = lengths.max(axis=1) / (2.0 * math.sqrt(3.0) * inradius)
    return ElementQuality(areas, ang.min(axis=1), ang.max(axis=1), aspect)


def inverted_elements(
    mesh: TissueMesh, displacement: np.ndarray | None = None, rel_tol: float = 1e-12
) -> np.ndarray:
    """Indices of inverted or degenerate elements, optionally of the deformed mesh.

    Parameters
    ----------
    mesh : TissueMesh
        The reference mesh.
    displacement : ndarray, optional
        Nodal displacement [m], shape ``(2 n,)`` (DOF layout) or ``(n, 2)``; the check is then
        on the deformed mesh ``X + u``.
    rel_tol : float
        An element counts as degenerate when its signed area is at most ``rel_tol`` times its
        reference area.
    """
    ref = element_signed_areas(mesh.nodes, mesh.elements)
    x = mesh.nodes
    if displacement is not None:
        x = mesh.nodes + np.asarray(displacement, dtype=np.float64).reshape(-1, 2)
    cur = element_signed_areas(x, mesh.elements)
    return np.flatnonzero(cur <= rel_tol * np.abs(ref))


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MeshReport:
    """Summary of a mesh (what ``needle-planner mesh`` prints)."""

    nodes: int
    elements: int
    min_angle_deg: float  # smallest interior angle [deg]
    max_angle_deg: float  # largest interior angle [deg]
    min_area: float  # smallest element [m^2]
    max_area: float  # largest element [m^2]
    fixed_nodes: int
    regions: dict[str, int]  # region name -> element count
    total_area: float = 0.0  # [m^2]
    boundary_edges: int = 0
    fixed_boundary_edges: int = 0
    rigid_elements: int = 0
    inverted_elements: int = 0
    corridor_elements: int | None = None  # elements touching the corridor (when given)
    far_field_elements: int | None = None  # the others

    def to_dict(self) -> dict[str, object]:
        """Plain JSON-ready dictionary (corridor counts only when a corridor was given)."""
        corridor = ({} if self.corridor_elements is None else
                    {"corridor_elements": self.corridor_elements,
                     "far_field_elements": self.far_field_elements})
        return {
            "nodes": self.nodes,
            "elements": self.elements,
            "min_angle_deg": self.min_angle_deg,
            "max_angle_deg": self.max_angle_deg,
            "min_area": self.min_area,
            "max_area": self.max_area,
            "fixed_nodes": self.fixed_nodes,
            "regions": dict(self.regions),
            "total_area": self.total_area,
            "boundary_edges": self.boundary_edges,
            "fixed_boundary_edges": self.fixed_boundary_edges,
            "rigid_elements": self.rigid_elements,
            "inverted_elements": self.inverted_elements,
            **corridor,
        }


def corridor_element_mask(mesh: TissueMesh, corridor) -> np.ndarray:
    """Elements touching ``corridor`` (a shapely geometry): centroid or a corner inside.

    The same test the refinement size field uses (:func:`build_mesh`); ``(m,)`` bool.
    """
    return _touching(mesh.nodes, mesh.elements, corridor)


def mesh_report(mesh: TissueMesh, corridor=None) -> MeshReport:
    """Node and element counts, angle and area extremes, fixed nodes, elements per region.

    With a ``corridor`` (shapely geometry, e.g. from :func:`path_corridor`), also the elements
    touching it and the far-field elements (the others).
    """
    extra: dict[str, int] = {}
    if corridor is not None:
        inside = int(np.count_nonzero(corridor_element_mask(mesh, corridor)))
        extra = {"corridor_elements": inside, "far_field_elements": mesh.n_elements - inside}
    areas = element_signed_areas(mesh.nodes, mesh.elements)
    angles = np.degrees(element_angles(mesh.nodes, mesh.elements))
    counts = np.bincount(mesh.element_region, minlength=len(mesh.region_names))
    return MeshReport(
        nodes=mesh.n_nodes,
        elements=mesh.n_elements,
        min_angle_deg=float(angles.min()),
        max_angle_deg=float(angles.max()),
        min_area=float(areas.min()),
        max_area=float(areas.max()),
        fixed_nodes=int(np.count_nonzero(mesh.fixed_nodes)),
        regions={name: int(c) for name, c in zip(mesh.region_names, counts)},
        total_area=float(areas.sum()),
        boundary_edges=int(mesh.boundary_edges.shape[0]),
        fixed_boundary_edges=int(np.count_nonzero(mesh.boundary_edge_fixed)),
        rigid_elements=int(np.count_nonzero(mesh.rigid_elements)),
        inverted_elements=int(np.count_nonzero(areas <= 0.0)),
        **extra,
    )


# --------------------------------------------------------------------------------------------
# assembling a TissueMesh from nodes and triangles
# --------------------------------------------------------------------------------------------
def _ordered_boundary(elements: np.ndarray, start_node: int) -> np.ndarray:
    """Boundary edges (directed, interior on the left) chained CCW from ``start_node``."""
    t = elements
    directed = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = int(t.max()) + 1
    key = directed[:, 0] * n + directed[:, 1]
    rkey = directed[:, 1] * n + directed[:, 0]
    is_boundary = ~np.isin(key, rkey)
    bnd = directed[is_boundary]
    nxt = {}
    for a, b in bnd:
        if int(a) in nxt:
            raise RuntimeError("mesh boundary is not a simple loop (pinched node)")
        nxt[int(a)] = int(b)
    if start_node not in nxt:
        raise RuntimeError("the start node is not on the mesh boundary")
    ordered = []
    a = start_node
    for _ in range(len(nxt)):
        b = nxt[a]
        ordered.append((a, b))
        a = b
        if a == start_node:
            break
    if len(ordered) != len(nxt):
        raise RuntimeError("mesh boundary has more than one loop (holes are not supported)")
    return np.asarray(ordered, dtype=np.int64)


def _boundary_edge_sources(nodes: np.ndarray, bedges: np.ndarray,
                           boundary: np.ndarray) -> np.ndarray:
    """Polygon edge each mesh boundary edge lies on (``bedges`` chained CCW from vertex 0).

    Walks the loop: the polygon vertices are mesh nodes in the same CCW order, so the mesh
    edges between the nodes of polygon vertices ``j`` and ``j + 1`` lie on polygon edge ``j``
    (O(b)). Falls back to the nearest polygon edge of each edge midpoint if a polygon vertex
    is not a node.
    """
    k = boundary.shape[0]
    loop = bedges[:, 0]
    dist, pos = cKDTree(nodes[loop]).query(boundary, k=1)
    if np.all(dist <= 1e-9 * polygon_scale(boundary)) and pos[0] == 0 and np.all(
            np.diff(pos) > 0):
        source = np.zeros(loop.size, dtype=np.int64)
        source[pos[1:]] = 1
        return np.cumsum(source)
    mids = 0.5 * (nodes[bedges[:, 0]] + nodes[bedges[:, 1]])
    ends = np.roll(boundary, -1, axis=0)
    chunk = max(1, 2_000_000 // k)
    return np.concatenate([
        np.argmin(point_segment_distance(mids[i:i + chunk], boundary, ends), axis=1)
        for i in range(0, mids.shape[0], chunk)
    ])


def assemble_mesh(
    nodes: np.ndarray,
    elements: np.ndarray,
    boundary: np.ndarray,
    fixed_edges: tuple[int, ...] | list[int],
    base_material: Material,
    regions: tuple[Region, ...] | list[Region] = (),
) -> TissueMesh:
    """Build a :class:`TissueMesh` from triangles covering a polygon.

    Element materials come from the last region whose polygon contains the element centroid
    (else ``base_material``); fixed nodes are the nodes on the boundary edges listed in
    ``fixed_edges`` (polygon edge numbers) and every node of a rigid element.

    Parameters
    ----------
    nodes : ndarray
        ``(n, 2)`` node coordinates [m].
    elements : ndarray
        ``(m, 3)`` triangles; clockwise ones are reoriented.
    boundary : ndarray
        ``(k, 2)`` CCW polygon the triangles cover; ``boundary[0]`` must be a node.
    fixed_edges : sequence of int
        Polygon edges held fixed.
    base_material : Material
        Material outside every region.
    regions : sequence of Region
        Tissue types; later entries win.
    """
    nodes = np.ascontiguousarray(nodes, dtype=np.float64)
    elements = np.array(elements, dtype=np.int64)
    areas = element_signed_areas(nodes, elements)
    flip = areas < 0
    elements[flip] = elements[flip][:, [0, 2, 1]]
    m = elements.shape[0]

    centroids = nodes[elements].mean(axis=1)
    element_region = np.zeros(m, dtype=np.int64)
    for i, region in enumerate(regions):
        inside = point_in_polygon(centroids, region.polygon, tol=0.0)
        element_region[inside] = i + 1
    materials = [base_material] + [r.material for r in regions]
    names = ("tissue",) + tuple(r.name for r in regions)
    youngs = np.array([mat.youngs_modulus for mat in materials])[element_region]
    poisson = np.array([mat.poisson_ratio for mat in materials])[element_region]
    density = np.array([mat.density for mat in materials])[element_region]
    rigid = np.array([mat.rigid for mat in materials], dtype=bool)[element_region]

    start = int(np.argmin(np.hypot(*(nodes - boundary[0]).T)))
    bedges = _ordered_boundary(elements, start)
    source = _boundary_edge_sources(nodes, bedges, boundary)
    edge_fixed = np.isin(source, np.asarray(list(fixed_edges), dtype=np.int64))

    fixed = np.zeros(nodes.shape[0], dtype=bool)
    fixed[bedges[edge_fixed].ravel()] = True
    fixed[elements[rigid].ravel()] = True
    return TissueMesh(
        nodes=nodes,
        elements=elements,
        element_region=element_region,
        region_names=names,
        youngs_modulus=youngs,
        poisson_ratio=poisson,
        density=density,
        rigid_elements=rigid,
        fixed_nodes=fixed,
        boundary_edges=bedges,
        boundary_edge_fixed=edge_fixed,
    )


# --------------------------------------------------------------------------------------------
# regular right-triangle mesh (the paper's)
# --------------------------------------------------------------------------------------------
def regular_grid(
    y_min: float,
    y_max: float,
    z_min: float,
    z_max: float,
    spacing: float,
    diagonal: str = "alternate",
) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and CCW triangles of a rectangle split into squares, each into two triangles.

    The number of cells along each side is ``max(1, round(length / spacing))``, so the actual
    spacing can differ slightly from the request. ``diagonal``: ``"right"`` (every square cut
    from its (y_min, z_min) corner to the opposite one), ``"left"`` (the other diagonal) or
    ``"alternate"`` (checkerboard; mirror-symmetric about the vertical centre line when the
    cell count along y is even).

    Returns
    -------
    nodes : ndarray
        ``((ny + 1) (nz + 1), 2)``; node ``j (ny + 1) + i`` is at ``(y_i, z_j)``.
    elements : ndarray
        ``(2 ny nz, 3)``.
    """
    if diagonal not in ("alternate", "right", "left"):
        raise ValueError(f"diagonal must be 'alternate', 'right' or 'left', got {diagonal!r}")
    ny = max(1, int(round((y_max - y_min) / spacing)))
    nz = max(1, int(round((z_max - z_min) / spacing)))
    ys = np.linspace(y_min, y_max, ny + 1)
    zs = np.linspace(z_min, z_max, nz + 1)
    yy, zz = np.meshgrid(ys, zs)
    nodes = np.column_stack([yy.ravel(), zz.ravel()])
    i, j = np.meshgrid(np.arange(ny), np.arange(nz))
    i, j = i.ravel(), j.ravel()
    n00 = j * (ny + 1) + i
    n10 = n00 + 1
    n01 = n00 + ny + 1
    n11 = n01 + 1
    if diagonal == "right":
        right = np.ones(i.shape, dtype=bool)
    elif diagonal == "left":
        right = np.zeros(i.shape, dtype=bool)
    else:
        right = (i + j) % 2 == 0
    t1 = np.where(right[:, None], np.column_stack([n00, n10, n11]),
                  np.column_stack([n00, n10, n01]))
    t2 = np.where(right[:, None], np.column_stack([n00, n11, n01]),
                  np.column_stack([n10, n11, n01]))
    elements = np.empty((2 * i.size, 3), dtype=np.int64)
    elements[0::2] = t1
    elements[1::2] = t2
    return nodes, elements


#: side name of a rectangle -> its edge number in the CCW boundary starting at (y_min, z_min)
RECTANGLE_SIDES = {"bottom": 0, "right": 1, "top": 2, "left": 3}


def regular_mesh(
    y_min: float,
    y_max: float,
    z_min: float,
    z_max: float,
    spacing: float,
    *,
    material: Material | None = None,
    fixed_sides: tuple[str, ...] | list[str] = (),
    diagonal: str = "alternate",
    regions: tuple[Region, ...] | list[Region] = (),
) -> TissueMesh:
    """The paper's regular right-triangle mesh of a rectangle as a :class:`TissueMesh`.

    Parameters
    ----------
    y_min, y_max, z_min, z_max : float
        The rectangle [m].
    spacing : float
        Requested square size [m] (see :func:`regular_grid`).
    material : Material, optional
        Base material (default E = 60 kPa, nu = 0.45, rho = 1000 kg/m^3).
    fixed_sides : sequence of str
        Any of ``"bottom"`` (z = z_min), ``"right"`` (y = y_max), ``"top"``, ``"left"``.
    diagonal : str
        See :func:`regular_grid`.
    regions : sequence of Region
        Tissue types assigned by element centroid (the grid does not conform to them).
    """
    if not (y_max > y_min and z_max > z_min and spacing > 0):
        raise ValueError("regular_mesh needs y_max > y_min, z_max > z_min and spacing > 0")
    unknown = set(fixed_sides) - set(RECTANGLE_SIDES)
    if unknown:
        raise ValueError(f"unknown rectangle sides {sorted(unknown)}")
    material = material or Material(60.0e3, 0.45, 1000.0)
    nodes, elements = regular_grid(y_min, y_max, z_min, z_max, spacing, diagonal)
    boundary = np.array([[y_min, z_min], [y_max, z_min], [y_max, z_max], [y_min, z_max]])
    fixed = sorted(RECTANGLE_SIDES[s] for s in fixed_sides)
    return assemble_mesh(nodes, elements, boundary, fixed, material, regions)


# constrained Delaunay mesh of a scene (Triangle)
# --------------------------------------------------------------------------------------------
#: ratio (mean element area) / (max element area) assumed for the up-front size estimate;
#: Triangle's quality meshes measured 0.55-0.65, so the estimate errs on the large side
MEAN_AREA_FRACTION = 0.45
#: margin added around the needle corridor, as a fraction of insertion.d_max
CORRIDOR_MARGIN = 0.05
#: node-count estimate reported for requests too large to count (beyond any max_nodes in use)
UNBOUNDED_NODES = 2**62
#: at most this many refinement passes for refinement zones and the needle corridor
MAX_REFINE_PASSES = 8
#: at most this many passes when graded zones are given (the size field is then continuous)
MAX_GRADED_PASSES = 16
#: default growth of the element size [m/m] per element layer away from a graded zone
GRADING = 1.3


@dataclass(frozen=True)
class GradedZone:
    """A refinement zone with a graded transition to the far field.

    Inside ``polygon`` elements are at most ``max_element_area``; at a distance ``d`` from it
    the element size ``sqrt(area)`` may grow linearly, ``sqrt(max_element_area) + (grading -
    1) d``, which is a growth by ``grading`` per element layer (each layer as thick as its
    element size), until it reaches the scene's far-field area.
    """

    polygon: object  # shapely geometry [m]
    max_element_area: float  # [m^2]
    grading: float = GRADING  # size ratio per element layer (> 1)

    def area_at(self, distance: np.ndarray) -> np.ndarray:
        """Max element area [m^2] at ``distance`` [m] from the zone (0 inside)."""
        d = np.maximum(np.asarray(distance, dtype=np.float64), 0.0)
        return (math.sqrt(self.max_element_area) + (self.grading - 1.0) * d) ** 2

    def reach(self, far_area: float) -> float:
        """Distance [m] at which the graded size reaches ``far_area``."""
        gap = math.sqrt(far_area) - math.sqrt(self.max_element_area)
        return max(gap, 0.0) / (self.grading - 1.0)


def path_corridor(paths, half_width: float):
    """The region within ``half_width`` [m] of any of ``paths`` (a shapely Polygon).

    Parameters
    ----------
    paths : sequence of array_like
        Polylines ``(n, 2)`` [m] (e.g. the kinematic paths of the plans considered);
        non-finite points (a diverged tail) are dropped, a single point gives a disk.
    half_width : float
        Buffer distance [m] (> 0): the expected deflection plus the fine-element margin.

    Returns
    -------
    shapely.Polygon or shapely.MultiPolygon
        The union of the buffered polylines (empty Polygon when no path has a finite point).
    """
    hw = float(half_width)
    if not (math.isfinite(hw) and hw > 0.0):
        raise InvalidRequestError("half_width", half_width, "must be a positive length [m]")
    parts = []
    for path in paths:
        pts = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if pts.shape[0] == 0:
            continue
        if pts.shape[0] == 1 or np.all(pts == pts[0]):
            geom = shapely.Point(pts[0])
        else:
            geom = shapely.LineString(pts)
        parts.append(geom.buffer(hw, quad_segs=8))
    if not parts:
        return shapely.Polygon()
    return shapely.unary_union(parts)


def graded_zones(zones) -> list[GradedZone]:
    """``zones`` as :class:`GradedZone` objects (validated by key path ``zones[i]``).

    Each entry is a :class:`GradedZone` or a pair ``(polygon, max_element_area)`` where the
    polygon is a shapely geometry or an ``(k, 2)`` array of vertices [m].
    """
    out = []
    for i, z in enumerate(zones or ()):
        if isinstance(z, GradedZone):
            zone = z
        else:
            try:
                poly, area = z
            except (TypeError, ValueError):
                raise InvalidRequestError(f"zones[{i}]", z,
                                          "must be (polygon, max_element_area)") from None
            if not isinstance(poly, shapely.Geometry):
                poly = shapely.Polygon(np.asarray(poly, dtype=np.float64).reshape(-1, 2))
            zone = GradedZone(poly, float(area))
        if not (math.isfinite(zone.max_element_area) and zone.max_element_area > 0.0):
            raise InvalidRequestError(f"zones[{i}].max_element_area", zone.max_element_area,
                                      "must be a positive area [m^2]")
        if not (math.isfinite(zone.grading) and zone.grading > 1.0):
            raise InvalidRequestError(f"zones[{i}].grading", zone.grading,
                                      "must be a finite ratio > 1")
        if zone.polygon.is_empty:
            continue
        out.append(zone)
    return out


def needle_corridor(scene: Scene, samples: int = 33):
    """The part of the tissue the needle can reach (shapely geometry, or None if empty).

    Convex hull of every straight and constant-curvature path (both bevels, curvature of
    ``scene.needle``) from the insertion segment ``[y_min, y_max]`` at ``z0`` with angles in
    ``[theta_min, theta_max]`` and length up to ``d_max``, widened by ``CORRIDOR_MARGIN *
    d_max`` (tissue deformation moves the path), intersected with the tissue boundary.
    """
    ins = scene.insertion
    kappa = scene.needle.curvature
    s = np.linspace(0.0, ins.d_max, samples)
    thetas = np.linspace(ins.theta_min, ins.theta_max, 9)
    pts = []
    for y0 in (ins.y_min, ins.y_max):
        base = np.array([y0, ins.z0])
        for th in thetas:
            for sign in (-1.0, 0.0, 1.0):
                if sign == 0.0 or kappa == 0.0:
                    d = np.column_stack([np.sin(th) * s, np.cos(th) * s])
                else:
                    k = sign * kappa
                    phi = th + k * s
                    d = np.column_stack(
                        [(np.cos(th) - np.cos(phi)) / k, (np.sin(phi) - np.sin(th)) / k]
                    )
                pts.append(base + d)
    hull = shapely.MultiPoint(np.concatenate(pts)).convex_hull
    hull = hull.buffer(CORRIDOR_MARGIN * ins.d_max, quad_segs=4)
    region = hull.intersection(shapely.Polygon(scene.tissue.boundary))
    if region.is_empty or region.area <= 0.0:
        return None
    return region


def _refinement_zones(scene: Scene) -> list[tuple[object, float]]:
    """(shapely polygon, max element area) of the refinement zones and the needle corridor."""
    zones: list[tuple[object, float]] = [
        (shapely.Polygon(z.polygon), z.max_element_area) for z in scene.mesh.refine
    ]
    if scene.mesh.needle_corridor_area is not None:
        corridor = needle_corridor(scene)
        if corridor is not None:
            zones.append((corridor, scene.mesh.needle_corridor_area))
    return zones


def _line_parts(geom) -> list:
    out = []
    for part in shapely.get_parts(geom):
        if part.geom_type in ("LineString", "LinearRing"):
            out.append(part)
        elif part.geom_type in ("MultiLineString", "GeometryCollection"):
            out.extend(_line_parts(part))
    return out


def _pslg(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and segments of the planar straight-line graph of a scene.

    The graph is the tissue boundary plus every region and obstacle polygon, noded together
    with shapely's snap-rounding overlay (grid ``1e-9`` of the boundary size) so that crossing,
    touching and (nearly) collinear outlines give shared vertices and segments instead of
    slivers; parts outside the boundary are dropped. Vertices that came from an input polygon
    get their exact input coordinates back (boundary vertices first), so the boundary is
    meshed exactly.
    """
    boundary = scene.tissue.boundary
    polys = [boundary] + [r.polygon for r in scene.tissue.regions] + list(scene.obstacles)
    scale = polygon_scale(boundary)
    grid = 1e-9 * scale
    rings = [shapely.LineString(np.vstack([p, p[:1]])) for p in polys]
    noded = shapely.unary_union(rings, grid_size=grid)
    lines = _line_parts(noded)
    pairs = np.concatenate(
        [np.column_stack([c[:-1], c[1:]]) for c in
         (np.asarray(line.coords, dtype=np.float64) for line in lines)]
    ).reshape(-1, 2, 2)
    # restore exact input coordinates (boundary vertices have priority: they come first)
    originals = np.concatenate(polys)
    tree = cKDTree(originals)
    flat = pairs.reshape(-1, 2)
    dist, idx = tree.query(flat, k=1)
    near = dist <= 2.0 * grid
    # among equally near originals prefer the lowest index (the boundary)
    if np.any(near):
        cand = tree.query_ball_point(flat[near], 2.0 * grid)
        idx[near] = [min(c) for c in cand]
    flat = np.where(near[:, None], originals[idx], flat)
    # new vertices (crossings of outlines) were rounded to the grid: put them back on the
    # input segments they lie on (the boundary first), so the boundary stays straight
    starts = np.concatenate(polys)
    ends = np.concatenate([np.roll(p, -1, axis=0) for p in polys])
    n_boundary = boundary.shape[0]
    moved = np.flatnonzero(~near)
    if moved.size:
        new_pts, inv = np.unique(flat[moved], axis=0, return_inverse=True)
        fixed_pts = np.array([_snap_to_segments(v, starts, ends, n_boundary, 4.0 * grid)
                              for v in new_pts])
        flat[moved] = fixed_pts[inv.ravel()]
    pairs = flat.reshape(-1, 2, 2)
    # keep segments inside the closed boundary
    mids = pairs.mean(axis=1)
    outer_tol = shapely.Polygon(boundary).buffer(4.0 * grid)
    shapely.prepare(outer_tol)
    inside = shapely.contains_xy(outer_tol, mids[:, 0], mids[:, 1])
    pairs = pairs[inside]
    verts, inverse = np.unique(pairs.reshape(-1, 2), axis=0, return_inverse=True)
    seg = inverse.reshape(-1, 2)
    seg = seg[seg[:, 0] != seg[:, 1]]
    seg = np.unique(np.sort(seg, axis=1), axis=0)
    used = np.unique(seg)
    remap = -np.ones(verts.shape[0], dtype=np.int64)
    remap[used] = np.arange(used.size)
    return verts[used], remap[seg]


def _snap_to_segments(v: np.ndarray, starts: np.ndarray, ends: np.ndarray, n_boundary: int,
                      tol: float) -> np.ndarray:
    """``v`` moved onto the input segments it is within ``tol`` of.

    On one segment: projected onto it; on two or more: the intersection of the two most
    nearly perpendicular lines, a boundary segment (index < ``n_boundary``) first, then
    projected onto that boundary segment's line.
    """
    d = point_segment_distance(v[None, :], starts, ends)[0]
    near = np.flatnonzero(d <= tol)
    if near.size == 0:
        return v
    e = ends - starts
    unit = e / np.hypot(e[:, 0], e[:, 1])[:, None]
    first = near[0]  # boundary segments come first
    out = v
    if near.size > 1:
        cross = np.abs(unit[near, 0] * unit[first, 1] - unit[near, 1] * unit[first, 0])
        other = near[int(np.argmax(cross))]
        if cross.max() > 1e-6:
            a, r = starts[first], e[first]
            b, q = starts[other], e[other]
            den = r[0] * q[1] - r[1] * q[0]
            t = ((b[0] - a[0]) * q[1] - (b[1] - a[1]) * q[0]) / den
            out = a + t * r
    # project onto the first (preferably boundary) segment's line
    a, u = starts[first], unit[first]
    out = a + float((out - a) @ u) * u
    # keep axis-parallel segments exactly axis-parallel
    if e[first, 0] == 0.0:
        out[0] = a[0]
    if e[first, 1] == 0.0:
        out[1] = a[1]
    return out


#: bands a graded transition is cut into for the up-front size estimate
ESTIMATE_BANDS = 6


def _graded_bands(zone: GradedZone, far_area: float) -> list[tuple[object, float]]:
    """(geometry, area) pieces bounding a graded zone's size field from below (estimate)."""
    reach = zone.reach(far_area)
    bands: list[tuple[object, float]] = [(zone.polygon, zone.max_element_area)]
    if reach <= 0.0:
        return bands
    edges = np.linspace(0.0, reach, ESTIMATE_BANDS + 1)
    for lo, hi in zip(edges[:-1], edges[1:]):
        bands.append((zone.polygon.buffer(float(hi), quad_segs=4),
                      float(zone.area_at(np.array(lo)))))
    return bands


def estimate_node_count(scene: Scene, zones=None) -> int:
    """Up-front estimate of the number of nodes ``build_mesh(scene, zones)`` will make.

    Regular meshes: exact. Triangle meshes: (area at each size) / (``MEAN_AREA_FRACTION`` x
    max element area) elements, half as many nodes plus a boundary term, plus every input
    polygon vertex; in practice 1.1-1.5x the actual count. A graded zone counts as bands at
    the smallest size of each (:data:`ESTIMATE_BANDS` bands out to its reach).
    """
    spec = scene.mesh
    b = scene.tissue.boundary
    if spec.kind == "regular":
        lo, hi = b.min(axis=0), b.max(axis=0)
        cells = [float(hi[k] - lo[k]) / spec.spacing for k in range(2)]
        if not all(math.isfinite(c) and c < 1e9 for c in cells):
            return UNBOUNDED_NODES
        ny, nz = (max(1, int(round(c))) for c in cells)
        return min((ny + 1) * (nz + 1), UNBOUNDED_NODES)
    outer = shapely.Polygon(b)
    pieces = list(_refinement_zones(scene))
    for zone in graded_zones(zones):
        pieces.extend(_graded_bands(zone, spec.max_element_area))
    zones = sorted(pieces, key=lambda z: z[1])
    covered = shapely.Polygon()
    elements = 0.0
    # divide by the element area first: MEAN_AREA_FRACTION * 5e-324 would underflow to 0
    for zone, area in zones:
        piece = zone.intersection(outer).difference(covered)
        elements += piece.area / area / MEAN_AREA_FRACTION
        covered = covered.union(zone)
    elements += outer.difference(covered).area / spec.max_element_area / MEAN_AREA_FRACTION
    if not (math.isfinite(elements) and elements < 2.0 * UNBOUNDED_NODES):
        return UNBOUNDED_NODES
    # every input vertex is a node too (a finely drawn outline can outnumber the size field)
    vertices = sum(p.shape[0] for p in [b] + [r.polygon for r in scene.tissue.regions]
                   + list(scene.obstacles))
    est = int(math.ceil(0.5 * elements + 2.0 * math.sqrt(elements))) + 3 + vertices
    return min(est, UNBOUNDED_NODES)


def _touching(nodes: np.ndarray, elements: np.ndarray, zone) -> np.ndarray:
    """Elements whose centroid or a corner lies in ``zone`` (shapely geometry); ``(m,)``."""
    centroids = nodes[elements].mean(axis=1)
    touch = shapely.contains_xy(zone, centroids[:, 0], centroids[:, 1])
    for k in range(3):
        corner = nodes[elements[:, k]]
        touch |= shapely.contains_xy(zone, corner[:, 0], corner[:, 1])
    return touch


def _zone_targets(nodes: np.ndarray, elements: np.ndarray, global_area: float,
                  zones: list[tuple[object, float]],
                  graded: list[GradedZone] = ()) -> np.ndarray:
    """Max area [m^2] of each element: the smallest area of the zones it touches.

    A graded zone gives, besides its own area where an element touches it, the graded area at
    the element's distance from it (the smallest over its corners and centroid).
    """
    target = np.full(elements.shape[0], global_area)
    for zone, area in zones:
        touch = _touching(nodes, elements, zone)
        target[touch] = np.minimum(target[touch], area)
    if graded:
        probes = np.concatenate([nodes[elements].mean(axis=1)[:, None, :], nodes[elements]],
                                axis=1)  # (m, 4, 2)
        for zone in graded:
            near = zone.polygon.buffer(zone.reach(global_area), quad_segs=4)
            shapely.prepare(near)
            cand = np.flatnonzero(_touching(nodes, elements, near))
            if cand.size == 0:
                continue
            pts = shapely.points(probes[cand].reshape(-1, 2))
            dist = shapely.distance(zone.polygon, pts).reshape(-1, 4).min(axis=1)
            target[cand] = np.minimum(target[cand], zone.area_at(dist))
    return target


def build_mesh(scene: Scene, zones=None) -> TissueMesh:
    """Mesh the scene's tissue slice (material frame), optionally with graded extra zones.

    ``mesh.kind: triangle`` gives a constrained Delaunay quality mesh (Triangle, switches
    ``p q<min_angle> a<max_area>``) conforming to the boundary and to every region and obstacle
    polygon (clipped to the boundary; crossings noded with shapely). Refinement zones and the
    needle corridor (:func:`needle_corridor`) are a size field, not segments: elements
    touching a zone are refined (Triangle's ``r a`` with per-triangle areas) until they meet
    its area, so no sliver is forced where a zone's outline grazes other lines.
    ``mesh.kind: regular`` gives the paper's right-triangle mesh of the (rectangular)
    boundary. The same scene always gives the identical mesh.

    ``zones`` (triangle meshes only) are extra refinement zones with a graded transition
    (:class:`GradedZone`, or pairs ``(polygon, max_element_area)`` graded by
    :data:`GRADING`), e.g. ``[(path_corridor(paths, w), a)]``: elements in a zone meet its
    area, the element size grows by the zone's grading per layer away from it, and the far
    field keeps the scene's ``max_element_area``. Region and obstacle outlines stay
    segments (the size field adds no segment).

    Raises
    ------
    ModelTooLargeError
        The estimated (or actual) node count exceeds ``scene.mesh.max_nodes``.
    InvalidSceneError
        Triangle cannot mesh the geometry (key path ``mesh``).
    """
    spec = scene.mesh
    tissue = scene.tissue
    graded = graded_zones(zones)
    if graded and spec.kind != "triangle":
        raise InvalidRequestError("zones", len(graded),
                                  f"graded zones need a triangle mesh, not {spec.kind!r}")
    est = estimate_node_count(scene, graded)
    _check_size(est, spec.max_nodes, "estimated")
    if spec.kind == "regular":
        b = tissue.boundary
        lo, hi = b.min(axis=0), b.max(axis=0)
        nodes, elements = regular_grid(lo[0], hi[0], lo[1], hi[1], spec.spacing, spec.diagonal)
        mesh = assemble_mesh(nodes, elements, b, tissue.fixed_edges, tissue.material,
                             tissue.regions)
        logger.info("regular mesh of %s: %d nodes, %d elements", scene.name, mesh.n_nodes,
                    mesh.n_elements)
        return mesh

    verts, segs = _pslg(scene)
    # Triangle reads plain decimals only: "a4e-06" would be area 4 followed by switch "e"
    angle = _decimal(spec.min_angle)
    # Triangle's S switch caps the Steiner points, so a refinement that would run away (tiny
    # input angles) stops at mesh.max_nodes instead of exhausting memory
    steiner = min(max(spec.max_nodes - verts.shape[0], 0) + 1, 2**31 - 1)
    try:
        out = triangle.triangulate(
            {"vertices": verts, "segments": segs},
            f"pq{angle}a{_decimal(spec.max_element_area)}QS{steiner}",
        )
        scene_zones = _refinement_zones(scene)
        for _ in range(MAX_GRADED_PASSES if graded else MAX_REFINE_PASSES):
            nodes = np.asarray(out["vertices"], dtype=np.float64)
            elements = np.asarray(out["triangles"], dtype=np.int64)
            target = _zone_targets(nodes, elements, spec.max_element_area, scene_zones,
                                   graded)
            areas = np.abs(element_signed_areas(nodes, elements))
            if np.all(areas <= target):
                break
            _check_size(nodes.shape[0], spec.max_nodes, "partial")
            out = triangle.triangulate(
                {
                    "vertices": nodes,
                    "triangles": elements,
                    "segments": out["segments"],
                    "triangle_max_area": target,
                },
                f"rpq{angle}aQS{min(max(spec.max_nodes - nodes.shape[0], 0) + 1, 2**31 - 1)}",
            )
    except RuntimeError as exc:
        raise InvalidSceneError(
            "mesh", scene.name, f"Triangle could not mesh the scene ({exc}); check for "
            "nearly touching polygons or lower mesh.min_angle"
        ) from None
    nodes = np.asarray(out["vertices"], dtype=np.float64)
    elements = np.asarray(out["triangles"], dtype=np.int64)
    _check_size(nodes.shape[0], spec.max_nodes, "actual")
    mesh = assemble_mesh(nodes, elements, tissue.boundary, tissue.fixed_edges,
                         tissue.material, tissue.regions)
    logger.info("triangle mesh of %s: %d nodes, %d elements (estimated %d nodes)", scene.name,
                mesh.n_nodes, mesh.n_elements, est)
    return mesh


def _decimal(x: float) -> str:
    """``x`` as a plain decimal string (no exponent), exact to the shortest repr."""
    return np.format_float_positional(float(x), unique=True, trim="-")


def _check_size(nodes: int, max_nodes: int, which: str) -> None:
    if nodes > max_nodes:
        raise ModelTooLargeError(
            "mesh.max_nodes",
            max_nodes,
            f"the {which} mesh has {nodes} nodes, more than mesh.max_nodes; raise "
            "mesh.max_element_area / needle_corridor_area or mesh.max_nodes",
        )


# --------------------------------------------------------------------------------------------
# quadratic (6-node) connectivity
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class QuadraticMesh:
    """6-node (P2) connectivity of a :class:`TissueMesh`: its nodes plus one per edge.

    Nodes ``0 .. n-1`` are the corner nodes of ``mesh`` (same indices), node ``n + k`` is the
    midpoint of ``edges[k]``. Local element nodes: corners 0, 1, 2 (as in ``mesh.elements``),
    then the midpoints of edges (0, 1), (1, 2), (2, 0). Node ``i`` owns DOFs ``2 i``, ``2 i + 1``.
    """

    mesh: TissueMesh  # the 3-node mesh (materials, regions, boundary)
    nodes: np.ndarray  # (n + e, 2) float64, corner nodes then mid-edge nodes [y, z] [m]
    elements: np.ndarray  # (m, 6) int64, corners then mid-edge nodes of each triangle
    edges: np.ndarray  # (e, 2) int64, corner nodes of each edge, lower index first
    fixed_nodes: np.ndarray  # (n + e,) bool, corner fixed nodes; mid-edge nodes of fixed edges

    @property
    def n_nodes(self) -> int:
        """Number of nodes (corners and mid-edge nodes)."""
        return int(self.nodes.shape[0])

    @property
    def n_corner_nodes(self) -> int:
        """Number of corner nodes (those of the 3-node mesh)."""
        return self.mesh.n_nodes

    @property
    def n_dofs(self) -> int:
        """Number of displacement degrees of freedom (2 per node)."""
        return 2 * self.n_nodes


def quadratic_mesh(mesh: TissueMesh) -> QuadraticMesh:
    """Add a node at the midpoint of every edge of ``mesh`` (straight-sided P2 triangles).

    A mid-edge node is fixed when its edge is a fixed boundary edge (``boundary_edge_fixed``) or
    an edge of a rigid element (whose corners the mesh fixes); a mesh without boundary edges
    (hand-made, ``boundary_edges`` empty) fixes instead each edge of a single element whose two
    corners are fixed. The existing nodes keep their indices, coordinates and fixed flags, so
    the 3-node model of ``mesh`` is unchanged. Edges are numbered in lexicographic order of
    their (lower, higher) corner indices.
    """
    elements = np.asarray(mesh.elements, dtype=np.int64)
    m, n = elements.shape[0], mesh.n_nodes
    local = np.array([[0, 1], [1, 2], [2, 0]])
    pairs = np.sort(elements[:, local].reshape(-1, 2), axis=1)  # (3 m, 2)
    edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
    inverse = inverse.reshape(m, 3)
    nodes = np.vstack([mesh.nodes, 0.5 * (mesh.nodes[edges[:, 0]] + mesh.nodes[edges[:, 1]])])
    elements6 = np.hstack([elements, n + inverse])

    fixed_edge = np.zeros(edges.shape[0], dtype=bool)
    rigid = np.asarray(mesh.rigid_elements, dtype=bool)
    fixed_edge[inverse[rigid].ravel()] = True
    bedges = np.asarray(mesh.boundary_edges, dtype=np.int64).reshape(-1, 2)
    bfixed = np.asarray(mesh.boundary_edge_fixed, dtype=bool)
    if np.any(bfixed):
        key = np.sort(bedges[bfixed], axis=1)
        pos = np.searchsorted(edges[:, 0] * n + edges[:, 1], key[:, 0] * n + key[:, 1])
        fixed_edge[pos] = True
    elif bedges.shape[0] == 0:
        on_boundary = np.bincount(inverse.ravel(), minlength=edges.shape[0]) == 1
        corner_fixed = np.asarray(mesh.fixed_nodes, dtype=bool)[edges]
        fixed_edge |= on_boundary & corner_fixed.all(axis=1)
    fixed = np.concatenate([np.asarray(mesh.fixed_nodes, dtype=bool), fixed_edge])
    return QuadraticMesh(mesh=mesh, nodes=nodes, elements=elements6, edges=edges,
                         fixed_nodes=fixed)


# --------------------------------------------------------------------------------------------
# drawing
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DisplayMesh:
    """What a picture of a (deformed) mesh draws, for 3-node and 6-node elements alike.

    ``nodes`` are the model's FE nodes (corners first), so a displacement field of the model
    (2N entries) deforms them directly. A 6-node element is drawn as 4 flat triangles through
    its mid-edge nodes and its edges as two segments each, so curved edges bend as the field
    bends them; a 3-node element is itself.
    """

    mesh: TissueMesh  # the 3-node mesh (regions, rigid elements)
    nodes: np.ndarray  # (N, 2) FE nodes [y, z] [m], the mesh's corner nodes first
    triangles: np.ndarray  # (t, 3) int64 node indices of the filled triangles
    triangle_element: np.ndarray  # (t,) int64, the mesh element each triangle belongs to
    edge_pairs: np.ndarray  # (e, 2) int64 node pairs of the element edges (halves for P2)
    outlines: np.ndarray  # (m, k) int64, each element's boundary nodes in order (k = 3 or 6)

    @property
    def n_dofs(self) -> int:
        """Number of displacement entries (2 per FE node) a drawn field must have."""
        return 2 * int(self.nodes.shape[0])


#: the 4 flat triangles of a 6-node element (local nodes: corners 0-2, mid-edges 3-5)
_P2_SUBTRIANGLES = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]], dtype=np.int64)


def display_mesh(mesh: TissueMesh, quadratic: QuadraticMesh | None = None) -> DisplayMesh:
    """The :class:`DisplayMesh` of ``mesh`` (3-node), or of its 6-node ``quadratic`` mesh."""
    if quadratic is None:
        elements = np.asarray(mesh.elements, dtype=np.int64)
        pairs = np.concatenate([elements[:, [0, 1]], elements[:, [1, 2]], elements[:, [2, 0]]])
        return DisplayMesh(mesh=mesh, nodes=np.asarray(mesh.nodes, dtype=np.float64),
                           triangles=elements,
                           triangle_element=np.arange(elements.shape[0], dtype=np.int64),
                           edge_pairs=np.unique(np.sort(pairs, axis=1), axis=0),
                           outlines=elements)
    six = np.asarray(quadratic.elements, dtype=np.int64)
    mid = quadratic.n_corner_nodes + np.arange(quadratic.edges.shape[0], dtype=np.int64)
    halves = np.concatenate([np.column_stack([quadratic.edges[:, 0], mid]),
                             np.column_stack([mid, quadratic.edges[:, 1]])])
    return DisplayMesh(mesh=mesh, nodes=np.asarray(quadratic.nodes, dtype=np.float64),
                       triangles=six[:, _P2_SUBTRIANGLES].reshape(-1, 3),
                       triangle_element=np.repeat(np.arange(six.shape[0], dtype=np.int64), 4),
                       edge_pairs=halves, outlines=six[:, [0, 3, 1, 4, 2, 5]])
