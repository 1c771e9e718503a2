"""Finite element meshes of a tissue slice (material frame).

A :class:`TissueMesh` is a dataclass of arrays; builders turn a :class:`~.scene.Scene` into one
(constrained Delaunay with Triangle, or the paper's regular right-triangle mesh).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from needle_planner.core.errors import ModelTooLargeError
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

    def to_dict(self) -> dict[str, object]:
        """Plain JSON-ready dictionary."""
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
        }


def mesh_report(mesh: TissueMesh) -> MeshReport:
    """Node and element counts, angle and area extremes, fixed nodes, elements per region."""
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
    from needle_planner.core.geometry import point_in_polygon, point_segment_distance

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
    mids = 0.5 * (nodes[bedges[:, 0]] + nodes[bedges[:, 1]])
    source = np.argmin(
        point_segment_distance(mids, boundary, np.roll(boundary, -1, axis=0)), axis=1
    )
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


# --------------------------------------------------------------------------------------------
# constrained Delaunay mesh of a scene (Triangle)
# --------------------------------------------------------------------------------------------
#: ratio (mean element area) / (max element area) assumed for the up-front size estimate;
#: Triangle's quality meshes measured about 0.45-0.6, so the estimate errs on the large side
MEAN_AREA_FRACTION = 0.4
#: margin added around the needle corridor, as a fraction of insertion.d_max
CORRIDOR_MARGIN = 0.05


def needle_corridor(scene: Scene, samples: int = 33):
    """The part of the tissue the needle can reach (shapely geometry, or None if empty).

    Convex hull of every straight and constant-curvature path (both bevels, curvature of
    ``scene.needle``) from the insertion segment ``[y_min, y_max]`` at ``z0`` with angles in
    ``[theta_min, theta_max]`` and length up to ``d_max``, widened by ``CORRIDOR_MARGIN *
    d_max`` (tissue deformation moves the path), intersected with the tissue boundary.
    """
    import shapely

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
    hull = hull.buffer(CORRIDOR_MARGIN * ins.d_max)
    region = hull.intersection(shapely.Polygon(scene.tissue.boundary))
    if region.is_empty or region.area <= 0.0:
        return None
    return region


def _line_parts(geom) -> list:
    import shapely

    out = []
    for part in shapely.get_parts(geom):
        if part.geom_type in ("LineString", "LinearRing"):
            out.append(part)
        elif part.geom_type in ("MultiLineString", "GeometryCollection"):
            out.extend(_line_parts(part))
    return out


def _closed_ring(poly: np.ndarray):
    import shapely

    return shapely.LineString(np.vstack([poly, poly[:1]]))


def _pslg(scene: Scene):
    """Vertices, segments and faces (seed, max area) of the planar straight-line graph."""
    import shapely
    from scipy.spatial import cKDTree

    boundary = scene.tissue.boundary
    outer = shapely.Polygon(boundary)
    spec = scene.mesh
    zones: list[tuple[object, float]] = [(shapely.Polygon(z.polygon), z.max_element_area)
                                         for z in spec.refine]
    if spec.needle_corridor_area is not None:
        corridor = needle_corridor(scene)
        if corridor is not None:
            zones.append((corridor, spec.needle_corridor_area))
    rings = [shapely.LineString(np.vstack([boundary, boundary[:1]]))]
    others = [r.polygon for r in scene.tissue.regions] + list(scene.obstacles)
    for poly in others:
        rings.extend(_line_parts(_closed_ring(poly).intersection(outer)))
    for zone, _ in zones:
        rings.extend(_line_parts(zone.boundary.intersection(outer)))
    noded = shapely.unary_union(rings)
    lines = _line_parts(noded)

    # vertices: boundary polygon vertices first (kept exactly), then the rest
    coords = [boundary]
    seg_pairs = []
    for line in lines:
        c = np.asarray(line.coords, dtype=np.float64)
        coords.append(c)
        seg_pairs.append(np.column_stack([c[:-1], c[1:]]))
    allc = np.concatenate(coords)
    uniq, first = np.unique(allc, axis=0, return_index=True)
    order = np.argsort(first, kind="stable")  # order of first appearance
    verts = uniq[order]
    # merge vertices closer than a tiny tolerance (noding round-off), keeping the first
    tol = 1e-10 * float(np.hypot(*(boundary.max(0) - boundary.min(0))))
    rep = np.arange(verts.shape[0])
    for i, j in sorted(cKDTree(verts).query_pairs(tol)):
        ri, rj = rep[i], rep[j]
        while rep[ri] != ri:
            ri = rep[ri]
        while rep[rj] != rj:
            rj = rep[rj]
        if ri != rj:
            rep[max(ri, rj)] = min(ri, rj)
    for i in range(rep.size):
        r = rep[i]
        while rep[r] != r:
            r = rep[r]
        rep[i] = r
    keep = np.unique(rep)
    new_index = -np.ones(verts.shape[0], dtype=np.int64)
    new_index[keep] = np.arange(keep.size)
    vmap = new_index[rep]
    verts = verts[keep]
    lookup = {tuple(v): k for k, v in enumerate(uniq[order])}
    segs = []
    for sp in seg_pairs:
        for row in sp:
            a = vmap[lookup[(row[0], row[1])]]
            b = vmap[lookup[(row[2], row[3])]]
            if a != b:
                segs.append((min(a, b), max(a, b)))
    segs = np.unique(np.asarray(segs, dtype=np.int64), axis=0)

    faces = []
    for face in shapely.get_parts(shapely.polygonize(lines)):
        seed = face.point_on_surface()
        if not outer.contains(seed):
            continue
        area = spec.max_element_area
        for zone, zarea in zones:
            if zone.contains(seed):
                area = min(area, zarea)
        faces.append((seed.x, seed.y, face.area, area))
    return verts, segs, np.asarray(faces, dtype=np.float64)


def estimate_node_count(scene: Scene) -> int:
    """Up-front estimate of the number of mesh nodes of ``build_mesh(scene)``."""
    if scene.mesh.kind == "regular":
        b = scene.tissue.boundary
        lo, hi = b.min(axis=0), b.max(axis=0)
        ny = max(1, int(round((hi[0] - lo[0]) / scene.mesh.spacing)))
        nz = max(1, int(round((hi[1] - lo[1]) / scene.mesh.spacing)))
        return (ny + 1) * (nz + 1)
    _, _, faces = _pslg(scene)
    return _estimate_from_faces(faces)


def _estimate_from_faces(faces: np.ndarray) -> int:
    elements = float(np.sum(faces[:, 2] / (MEAN_AREA_FRACTION * faces[:, 3])))
    return int(math.ceil(0.5 * elements + 2.0 * math.sqrt(elements))) + 3


def build_mesh(scene: Scene) -> TissueMesh:
    """Mesh the scene's tissue slice (material frame).

    ``mesh.kind: triangle`` gives a constrained Delaunay quality mesh (Triangle, switches
    ``p q<min_angle> A a``) conforming to the boundary and to every region, obstacle and
    refinement polygon (clipped to the boundary; intersections are noded with shapely), with
    the smaller element areas of the refinement zones and the needle corridor
    (:func:`needle_corridor`). ``mesh.kind: regular`` gives the paper's right-triangle mesh of
    the (rectangular) boundary. Same scene -> identical mesh.

    Raises
    ------
    ModelTooLargeError
        The estimated (or actual) node count exceeds ``scene.mesh.max_nodes``.
    """
    import triangle

    spec = scene.mesh
    tissue = scene.tissue
    if spec.kind == "regular":
        est = estimate_node_count(scene)
        _check_size(est, spec.max_nodes, "estimated")
        b = tissue.boundary
        lo, hi = b.min(axis=0), b.max(axis=0)
        nodes, elements = regular_grid(lo[0], hi[0], lo[1], hi[1], spec.spacing, spec.diagonal)
        mesh = assemble_mesh(nodes, elements, b, tissue.fixed_edges, tissue.material,
                             tissue.regions)
        logger.info("regular mesh of %s: %d nodes, %d elements", scene.name, mesh.n_nodes,
                    mesh.n_elements)
        return mesh

    verts, segs, faces = _pslg(scene)
    est = _estimate_from_faces(faces)
    _check_size(est, spec.max_nodes, "estimated")
    regions = np.column_stack([faces[:, 0], faces[:, 1], np.arange(1, len(faces) + 1),
                               faces[:, 3]])
    opts = f"pq{spec.min_angle:.12g}AaQ"
    out = triangle.triangulate(
        {"vertices": verts, "segments": segs, "regions": regions}, opts
    )
    nodes = np.asarray(out["vertices"], dtype=np.float64)
    elements = np.asarray(out["triangles"], dtype=np.int64)
    _check_size(nodes.shape[0], spec.max_nodes, "actual")
    mesh = assemble_mesh(nodes, elements, tissue.boundary, tissue.fixed_edges,
                         tissue.material, tissue.regions)
    logger.info("triangle mesh of %s: %d nodes, %d elements (estimated %d nodes)", scene.name,
                mesh.n_nodes, mesh.n_elements, est)
    return mesh


def _check_size(nodes: int, max_nodes: int, which: str) -> None:
    if nodes > max_nodes:
        raise ModelTooLargeError(
            "mesh.max_nodes",
            max_nodes,
            f"the {which} mesh has {nodes} nodes, more than mesh.max_nodes; raise "
            "mesh.max_element_area / needle_corridor_area or mesh.max_nodes",
        )
