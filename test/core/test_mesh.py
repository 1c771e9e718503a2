"""Tests of needle_planner.core.mesh: conformity, quality, areas, fixed nodes, regular grid."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import shapely

from needle_planner.core import mesh as M  # noqa: N812
from needle_planner.core.errors import ModelTooLargeError
from needle_planner.core.geometry import point_segment_distance
from needle_planner.core.scene import Material, find_scene, load_scene, scene_from_dict, with_mesh


def rect(y0, z0, y1, z1):
    return [[y0, z0], [y1, z0], [y1, z1], [y0, z1]]


BASE = {
    "name": "mesh_test",
    "tissue": {
        # edges: 0 bottom, 1 right, 2 top, 3 left
        "boundary": rect(0.0, 0.0, 0.06, 0.04),
        "material": {"youngs_modulus": 20e3, "poisson_ratio": 0.45},
        "regions": [
            {"name": "a", "polygon": rect(0.01, 0.01, 0.03, 0.03), "youngs_modulus": 60e3},
            {"name": "b", "polygon": rect(0.02, 0.005, 0.04, 0.02), "youngs_modulus": 90e3},
            {"name": "bone", "polygon": rect(0.05, 0.03, 0.06, 0.04), "rigid": True},
        ],
        "fixed_edges": [1, 2],
    },
    "mesh": {"kind": "triangle", "max_element_area": 1.0e-5, "min_angle": 30.0,
             "needle_corridor_area": 2.0e-6,
             "refine": [{"polygon": rect(0.0, 0.03, 0.01, 0.04), "max_element_area": 5e-7}]},
    "insertion": {"z0": -0.001, "y_min": 0.025, "y_max": 0.035, "theta_min": -0.1,
                  "theta_max": 0.1, "d_max": 0.03},
    "obstacles": [
        rect(0.045, 0.01, 0.07, 0.02),  # sticks out through the right side
        [[0.005, 0.032], [0.015, 0.032], [0.01, 0.038]],
    ],
}


@pytest.fixture(scope="module")
def scene():
    return scene_from_dict(BASE)


@pytest.fixture(scope="module")
def mesh(scene):
    return M.build_mesh(scene)


def _node_set(mesh):
    return {tuple(p) for p in mesh.nodes}


def test_every_region_and_obstacle_vertex_inside_is_a_node(scene, mesh):
    nodes = _node_set(mesh)
    outer = shapely.Polygon(scene.tissue.boundary)
    polys = [scene.tissue.boundary] + [r.polygon for r in scene.tissue.regions]
    polys += list(scene.obstacles)
    for poly in polys:
        for v in poly:
            if outer.covers(shapely.Point(v)):
                assert tuple(v) in nodes, v
    # where the obstacle crosses the boundary there are nodes too
    assert (0.06, 0.01) in nodes and (0.06, 0.02) in nodes


def test_element_regions_follow_the_last_containing_polygon_and_conform(scene, mesh):
    areas = M.element_signed_areas(mesh.nodes, mesh.elements)
    outer = shapely.Polygon(scene.tissue.boundary)
    regions = scene.tissue.regions
    assert mesh.region_names == ("tissue", "a", "b", "bone")
    for i, r in enumerate(regions):
        later = shapely.unary_union([shapely.Polygon(q.polygon) for q in regions[i + 1:]])
        expected = shapely.Polygon(r.polygon).intersection(outer).difference(later).area
        got = areas[mesh.element_region == i + 1].sum()
        assert got == pytest.approx(expected, rel=1e-12)
        # all three nodes of the region's elements lie in the closed polygon
        inside = shapely.covers(shapely.Polygon(r.polygon).buffer(1e-12),
                                shapely.points(mesh.nodes[mesh.elements[mesh.element_region ==
                                                                        i + 1]].reshape(-1, 2)))
        assert inside.all()
    # conformity to obstacles: elements whose centroid is in an obstacle tile it exactly
    cent = mesh.nodes[mesh.elements].mean(axis=1)
    for obst in scene.obstacles:
        p = shapely.Polygon(obst)
        in_o = shapely.contains_xy(p, cent[:, 0], cent[:, 1])
        assert areas[in_o].sum() == pytest.approx(p.intersection(outer).area, rel=1e-12)
    # materials per element
    e = np.array([20e3, 60e3, 90e3, 20e3])[mesh.element_region]
    np.testing.assert_array_equal(mesh.youngs_modulus, e)
    np.testing.assert_array_equal(mesh.rigid_elements, mesh.element_region == 3)
    assert np.all(mesh.poisson_ratio == 0.45) and np.all(mesh.density == 1000.0)


def test_quality_area_orientation(scene, mesh):
    angles = np.degrees(M.element_angles(mesh.nodes, mesh.elements))
    np.testing.assert_allclose(angles.sum(axis=1), 180.0, atol=1e-9)
    assert angles.min() >= scene.mesh.min_angle - 0.05
    areas = M.element_signed_areas(mesh.nodes, mesh.elements)
    assert areas.min() > 0.0  # CCW, none inverted or degenerate
    assert areas.sum() == pytest.approx(0.06 * 0.04, rel=1e-12)
    assert M.inverted_elements(mesh).size == 0
    assert areas.max() <= scene.mesh.max_element_area * (1 + 1e-12)
    assert mesh.nodes.dtype == np.float64 and mesh.elements.dtype == np.int64
    # every node is used
    assert np.unique(mesh.elements).size == mesh.n_nodes


def test_refinement_zones_and_needle_corridor_get_their_element_size(scene, mesh):
    areas = M.element_signed_areas(mesh.nodes, mesh.elements)
    cent = mesh.nodes[mesh.elements].mean(axis=1)
    zone = shapely.Polygon(rect(0.0, 0.03, 0.01, 0.04))
    in_zone = shapely.contains_xy(zone, cent[:, 0], cent[:, 1])
    assert in_zone.sum() > 20 and areas[in_zone].max() <= 5e-7
    corridor = M.needle_corridor(scene)
    assert corridor is not None
    in_c = shapely.contains_xy(corridor, cent[:, 0], cent[:, 1])
    assert areas[in_c].max() <= 2.0e-6
    # the corridor holds the straight rays of the insertion fan
    for y0 in (0.025, 0.035):
        for th in (-0.1, 0.1):
            end = np.array([y0, -0.001]) + 0.03 * np.array([np.sin(th), np.cos(th)])
            ray = shapely.LineString([(y0, -0.001), tuple(end)]).intersection(
                shapely.Polygon(scene.tissue.boundary))
            assert corridor.buffer(1e-12).covers(ray)
    # coarser away from the needle: the refined mesh has many more elements than without
    coarse = M.build_mesh(with_mesh(scene, needle_corridor_area=None, refine=[]))
    assert coarse.n_elements < 0.6 * mesh.n_elements


def test_fixed_nodes_are_exactly_fixed_edges_plus_rigid_nodes(scene, mesh):
    b = scene.tissue.boundary
    k = b.shape[0]
    fixed_edges = scene.tissue.fixed_edges
    d = point_segment_distance(mesh.nodes, b[list(fixed_edges)],
                               b[[(e + 1) % k for e in fixed_edges]]).min(axis=1)
    expected = d <= 1e-14
    expected[mesh.elements[mesh.rigid_elements].ravel()] = True
    np.testing.assert_array_equal(mesh.fixed_nodes, expected)
    assert expected.sum() > 10


def test_boundary_edges_ccw_loop_with_fixed_flags(scene, mesh):
    be = mesh.boundary_edges
    np.testing.assert_array_equal(be[1:, 0], be[:-1, 1])
    assert be[-1, 1] == be[0, 0]
    assert tuple(mesh.nodes[be[0, 0]]) == tuple(scene.tissue.boundary[0])
    loop = mesh.nodes[be[:, 0]]
    y, z = loop[:, 0], loop[:, 1]
    assert 0.5 * np.sum(y * np.roll(z, -1) - np.roll(y, -1) * z) == pytest.approx(0.0024)
    mids = 0.5 * (mesh.nodes[be[:, 0]] + mesh.nodes[be[:, 1]])
    on_right_or_top = (np.abs(mids[:, 0] - 0.06) < 1e-15) | (np.abs(mids[:, 1] - 0.04) < 1e-15)
    np.testing.assert_array_equal(mesh.boundary_edge_fixed, on_right_or_top)


def test_same_scene_gives_identical_mesh(scene, mesh):
    again = M.build_mesh(scene_from_dict(copy.deepcopy(BASE)))
    for name in ("nodes", "elements", "element_region", "fixed_nodes", "boundary_edges",
                 "boundary_edge_fixed", "youngs_modulus"):
        np.testing.assert_array_equal(getattr(again, name), getattr(mesh, name))


def test_region_touching_boundary_and_nearly_collinear_outline():
    d = copy.deepcopy(BASE)
    # a rigid region whose edge runs along a slanted boundary edge: its vertex on that edge
    # is only on it up to round-off
    d["tissue"]["boundary"] = [[0.0, 0.0], [0.06, 0.0], [0.06, 0.03], [0.04, 0.04], [0.0, 0.04]]
    d["tissue"]["regions"] = [{"name": "bone",
                               "polygon": [[0.046, 0.037], [0.04, 0.04], [0.04, 0.03],
                                           [0.05, 0.03]], "rigid": True}]
    d["tissue"]["fixed_edges"] = [1]
    d["obstacles"] = []
    d["mesh"] = {"max_element_area": 2e-5, "min_angle": 28.0}
    s = scene_from_dict(d)
    m = M.build_mesh(s)
    angles = np.degrees(M.element_angles(m.nodes, m.elements))
    assert angles.min() >= 28.0 - 0.05
    areas = M.element_signed_areas(m.nodes, m.elements)
    assert areas.sum() == pytest.approx(shapely.Polygon(s.tissue.boundary).area, rel=1e-12)
    assert areas[m.rigid_elements].sum() == pytest.approx(
        shapely.Polygon(s.tissue.regions[0].polygon).area, rel=1e-9)


def test_model_too_large_is_refused_up_front(scene):
    small = with_mesh(scene, max_nodes=100)
    with pytest.raises(ModelTooLargeError) as err:
        M.build_mesh(small)
    assert err.value.key_path == "mesh.max_nodes" and "estimated" in str(err.value)
    huge = with_mesh(scene, max_element_area=1e-9, needle_corridor_area=None, refine=[])
    assert M.estimate_node_count(huge) > 1_000_000
    with pytest.raises(ModelTooLargeError):
        M.build_mesh(huge)


@pytest.mark.parametrize("name", ["prostate_biopsy_axial", "prostate_sagittal"])
def test_shipped_triangle_scenes(name):
    s = load_scene(find_scene(name))
    m = M.build_mesh(s)
    r = M.mesh_report(m)
    assert 1000 <= r.elements <= 1600  # the paper used 1196 and 1250
    assert r.min_angle_deg >= s.mesh.min_angle - 0.05
    assert r.inverted_elements == 0
    assert r.total_area == pytest.approx(shapely.Polygon(s.tissue.boundary).area, rel=1e-12)
    est = M.estimate_node_count(s)
    assert r.nodes <= est <= 2 * r.nodes
    assert r.regions["pubic_bone"] == r.rigid_elements > 0
    nodes = _node_set(m)
    for obst in s.obstacles:
        assert all(tuple(v) in nodes for v in obst)


def test_regular_grid_counts_shape_and_symmetry():
    nodes, el = M.regular_grid(0.0, 0.06, 0.0, 0.03, 0.003)
    assert nodes.shape == (21 * 11, 2) and el.shape == (2 * 20 * 10, 3)
    areas = M.element_signed_areas(nodes, el)
    np.testing.assert_allclose(areas, 0.003**2 / 2, rtol=1e-10)
    ang = np.sort(np.degrees(M.element_angles(nodes, el)), axis=1)
    np.testing.assert_allclose(ang, np.tile([45.0, 45.0, 90.0], (el.shape[0], 1)), atol=1e-9)
    # checkerboard diagonals with an even cell count: mirror image about y = 0.03 is the mesh
    mirrored = nodes * [-1, 1] + [0.06, 0]
    key = {tuple(np.round(p, 12)): i for i, p in enumerate(nodes)}
    image = np.array([key[tuple(np.round(p, 12))] for p in mirrored])
    tri = {tuple(sorted(t)) for t in el}
    assert {tuple(sorted(image[t])) for t in el} == tri
    for diag in ("right", "left"):
        _, e2 = M.regular_grid(0.0, 0.06, 0.0, 0.03, 0.003, diag)
        assert {tuple(sorted(image[t])) for t in e2} != {tuple(sorted(t)) for t in e2}
    # spacing that does not divide: rounded cell count, exact corners
    nodes, el = M.regular_grid(-0.01, 0.01, 0.0, 0.0105, 0.004)
    assert el.shape[0] == 2 * 5 * 3
    assert nodes[:, 0].max() == 0.01 and nodes[:, 1].max() == 0.0105


def test_regular_mesh_fixed_sides_and_report():
    m = M.regular_mesh(-0.03, 0.03, 0.0, 0.06, 0.0024, fixed_sides=("right", "top", "left"),
                       material=Material(60e3, 0.45, 1040.0))
    r = M.mesh_report(m)
    assert (r.nodes, r.elements) == (26 * 26, 1250)
    assert r.min_angle_deg == pytest.approx(45.0) and r.max_angle_deg == pytest.approx(90.0)
    assert r.min_area == pytest.approx(0.0024**2 / 2) and r.max_area == pytest.approx(r.min_area)
    assert r.fixed_nodes == 26 * 3 - 2  # three sides, two shared corners
    fixed = m.nodes[m.fixed_nodes]
    on = (np.isclose(fixed[:, 0], 0.03) | np.isclose(fixed[:, 0], -0.03)
          | np.isclose(fixed[:, 1], 0.06))
    assert on.all()
    assert r.fixed_boundary_edges == 75 and r.boundary_edges == 100
    assert r.regions == {"tissue": 1250}
    d = r.to_dict()
    assert d["nodes"] == 676 and d["elements"] == 1250 and "min_angle_deg" in d


def test_square_scene_is_the_papers_regular_mesh():
    s = load_scene(find_scene("square_three_fixed_sides"))
    m = M.build_mesh(s)
    assert m.n_elements == 1250 and m.n_nodes == 676
    bottom = np.isclose(m.nodes[:, 1], 0.0)
    assert not m.fixed_nodes[bottom & (np.abs(m.nodes[:, 0]) < 0.03 - 1e-9)].any()
    assert m.fixed_nodes[~bottom & ((np.abs(m.nodes[:, 0]) > 0.03 - 1e-12)
                                    | (m.nodes[:, 1] > 0.06 - 1e-12))].all()


def test_inverted_elements_detects_a_flip():
    m = M.regular_mesh(0.0, 0.01, 0.0, 0.01, 0.005)
    u = np.zeros(m.n_dofs)
    centre = np.flatnonzero(np.all(np.isclose(m.nodes, 0.005), axis=1))[0]
    u[2 * centre] = 0.008  # push the centre node beyond the right side
    bad = M.inverted_elements(m, u)
    assert bad.size >= 2
    assert M.inverted_elements(m, np.zeros(m.n_dofs)).size == 0


@pytest.mark.parametrize("max_area", [4.0e-6, 1.0e-5, 3.3e-7])
def test_global_max_area_is_honoured_without_zones(max_area):
    d = copy.deepcopy(BASE)
    d["mesh"] = {"max_element_area": max_area, "min_angle": 28.0}
    d["obstacles"] = []
    s = scene_from_dict(d)
    m = M.build_mesh(s)
    areas = M.element_signed_areas(m.nodes, m.elements)
    assert areas.max() <= max_area
    # Triangle's quality meshes average 0.4-0.8 of the bound
    assert 0.4 < areas.mean() / max_area < 0.8
    assert m.n_nodes <= M.estimate_node_count(s) <= 2 * m.n_nodes


def test_element_quality_measures():
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3) / 2], [1.0, 1.0], [3.0, 0.0]])
    el = np.array([[0, 1, 2], [0, 4, 3], [0, 2, 1]])  # equilateral, obtuse, clockwise
    q = M.element_quality(nodes, el)
    np.testing.assert_allclose(q.areas, [np.sqrt(3) / 4, 1.5, -np.sqrt(3) / 4])
    np.testing.assert_allclose(q.min_angle_deg[0], 60.0)
    np.testing.assert_allclose(q.max_angle_deg[0], 60.0)
    np.testing.assert_allclose(q.aspect_ratio[0], 1.0)
    assert q.aspect_ratio[1] > 1.5
    # angles of (0,0), (3,0), (1,1): 45 at the origin, atan(1/2) at (3,0), the rest at (1,1)
    np.testing.assert_allclose(q.min_angle_deg[1], np.degrees(np.arctan(0.5)))
    np.testing.assert_allclose(q.max_angle_deg[1], 180 - 45 - np.degrees(np.arctan(0.5)))
    assert q.n_inverted == 1


@pytest.mark.parametrize("area", [1e-12, 1e-300, 5e-324])
def test_absurdly_small_elements_are_refused_up_front(scene, area):
    s = with_mesh(scene, max_element_area=area, needle_corridor_area=None, refine=[])
    assert M.estimate_node_count(s) > 10**9
    with pytest.raises(ModelTooLargeError):
        M.build_mesh(s)
    reg = with_mesh(scene, kind="regular", spacing=area)
    assert M.estimate_node_count(reg) > 10**9
    with pytest.raises(ModelTooLargeError):
        M.build_mesh(reg)


def test_mesh_is_identical_in_a_fresh_process():
    import hashlib
    import subprocess
    import sys

    code = (
        "import hashlib\n"
        "from needle_planner.core.mesh import build_mesh\n"
        "from needle_planner.core.scene import default_scene_path, load_scene\n"
        "m = build_mesh(load_scene(default_scene_path()))\n"
        "h = hashlib.sha256(m.nodes.tobytes() + m.elements.tobytes()"
        " + m.fixed_nodes.tobytes()).hexdigest()\n"
        "print(h)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=str(find_scene("prostate_biopsy_axial").parents[2]))
    m = M.build_mesh(load_scene(find_scene("prostate_biopsy_axial")))
    here = hashlib.sha256(m.nodes.tobytes() + m.elements.tobytes()
                          + m.fixed_nodes.tobytes()).hexdigest()
    assert out.stdout.strip() == here


# --------------------------------------------------------------------------------------------
# graded needle corridor (extra zones of build_mesh)
# --------------------------------------------------------------------------------------------
CORRIDOR_SCENE = {
    "name": "corridor_test",
    "tissue": {
        "boundary": rect(0.0, 0.0, 0.07, 0.04),
        "material": {"youngs_modulus": 20e3, "poisson_ratio": 0.45},
        "regions": [{"name": "a", "polygon": rect(0.025, 0.01, 0.035, 0.03),
                     "youngs_modulus": 60e3}],
        "fixed_edges": [1, 2, 3],
    },
    "mesh": {"kind": "triangle", "max_element_area": 2.0e-5, "min_angle": 28.0},
    "insertion": {"z0": -0.001, "y_min": 0.015, "y_max": 0.025, "theta_min": -0.1,
                  "theta_max": 0.1, "d_max": 0.03},
    "obstacles": [rect(0.005, 0.025, 0.01, 0.03)],
}
#: a straight and a curved needle path through the square (material frame) [m]
_ARC = np.column_stack([0.02 + 0.05 * (1 - np.cos(np.linspace(0, 0.6, 30))),
                        0.05 * np.sin(np.linspace(0, 0.6, 30))])
CORRIDOR_PATHS = [np.array([[0.02, 0.0], [0.02, 0.03]]), _ARC]
CORRIDOR_AREA = 4.0e-7
CORRIDOR_HALF_WIDTH = 2.0e-3


@pytest.fixture(scope="module")
def corridor_case():
    scene = scene_from_dict(CORRIDOR_SCENE)
    corridor = M.path_corridor(CORRIDOR_PATHS, CORRIDOR_HALF_WIDTH)
    zone = M.GradedZone(corridor, CORRIDOR_AREA, 1.3)
    return scene, corridor, zone, M.build_mesh(scene, zones=[zone])


def _neighbour_pairs(mesh):
    t = mesh.elements
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(t.shape[0]), 3)
    key = edges[:, 0] * mesh.n_nodes + edges[:, 1]
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    return owner[order][:-1][same], owner[order][1:][same]


def test_path_corridor_is_the_union_of_buffered_paths():
    corridor = M.path_corridor(CORRIDOR_PATHS, CORRIDOR_HALF_WIDTH)
    line = shapely.LineString(CORRIDOR_PATHS[0])
    # a straight segment buffered by w: area 2 w L + pi w^2 (the union only adds the arc)
    assert line.buffer(CORRIDOR_HALF_WIDTH, quad_segs=64).area == pytest.approx(
        2 * CORRIDOR_HALF_WIDTH * 0.03 + np.pi * CORRIDOR_HALF_WIDTH ** 2, rel=1e-3)
    for path in CORRIDOR_PATHS:
        for p in path:
            assert corridor.contains(shapely.Point(p))
    assert not corridor.contains(shapely.Point(0.02 - 1.01 * CORRIDOR_HALF_WIDTH, 0.015))
    # non-finite points dropped, a single point gives a disk, nothing gives an empty polygon
    nan_tail = np.vstack([CORRIDOR_PATHS[0], [[np.nan, np.nan]]])
    assert M.path_corridor([nan_tail], 1e-3).equals(M.path_corridor(CORRIDOR_PATHS[:1], 1e-3))
    disk = M.path_corridor([np.array([[0.01, 0.01]])], 1e-3)
    assert disk.area == pytest.approx(np.pi * 1e-6, rel=1e-2)
    assert M.path_corridor([np.full((2, 2), np.nan)], 1e-3).is_empty
    with pytest.raises(M.InvalidRequestError, match="half_width"):
        M.path_corridor(CORRIDOR_PATHS, 0.0)


def test_graded_corridor_sizes_quality_and_far_field(corridor_case):
    scene, corridor, zone, mesh = corridor_case
    q = M.element_quality(mesh.nodes, mesh.elements)
    assert q.n_inverted == 0
    assert q.min_angle_deg.min() >= scene.mesh.min_angle - 1e-6
    areas = np.abs(q.areas)
    inside = M.corridor_element_mask(mesh, corridor)
    assert areas[inside].max() <= CORRIDOR_AREA * (1 + 1e-9)
    # every element meets the graded size field at its distance from the corridor
    centroids = mesh.nodes[mesh.elements].mean(axis=1)
    corners = mesh.nodes[mesh.elements]
    probes = np.concatenate([centroids[:, None], corners], axis=1).reshape(-1, 2)
    dist = shapely.distance(corridor, shapely.points(probes)).reshape(-1, 4).min(axis=1)
    assert np.all(areas <= zone.area_at(dist) * (1 + 1e-9))
    # the far field is at the scene's coarse size: elements far beyond the transition
    far = dist > zone.reach(scene.mesh.max_element_area) + 1e-3
    assert far.sum() > 10
    assert areas[far].max() <= scene.mesh.max_element_area * (1 + 1e-9)
    assert np.median(areas[far]) > 0.25 * scene.mesh.max_element_area
    report = M.mesh_report(mesh, corridor)
    assert report.corridor_elements == int(inside.sum()) > 0
    assert report.corridor_elements + report.far_field_elements == mesh.n_elements
    assert "corridor_elements" in report.to_dict()
    assert "corridor_elements" not in M.mesh_report(mesh).to_dict()


def test_graded_transition_has_no_abrupt_size_jump(corridor_case):
    scene, corridor, zone, mesh = corridor_case
    a, b = _neighbour_pairs(mesh)
    areas = np.abs(M.element_signed_areas(mesh.nodes, mesh.elements))
    size_ratio = np.sqrt(np.maximum(areas[a], areas[b]) / np.minimum(areas[a], areas[b]))
    # the same zone ungraded (size jumps from the corridor to the far field at once)
    abrupt = M.build_mesh(scene, zones=[M.GradedZone(corridor, CORRIDOR_AREA, 1e3)])
    a2, b2 = _neighbour_pairs(abrupt)
    ar2 = np.abs(M.element_signed_areas(abrupt.nodes, abrupt.elements))
    ratio2 = np.sqrt(np.maximum(ar2[a2], ar2[b2]) / np.minimum(ar2[a2], ar2[b2]))
    # neighbouring sizes (measured: graded p99 1.58, max 2.01; ungraded p99 1.73, max 2.60):
    # the graded mesh stays within the quality mesh's own spread, the ungraded jumps further
    assert np.percentile(size_ratio, 99) <= 1.6
    assert size_ratio.max() <= 2.1
    assert ratio2.max() > size_ratio.max()
    assert np.percentile(ratio2, 99) > np.percentile(size_ratio, 99)
    # the graded field spends more elements in a transition band than the abrupt one
    band = corridor.buffer(3e-3).difference(corridor)
    n_band = M.corridor_element_mask(mesh, band).sum()
    n_band2 = M.corridor_element_mask(abrupt, band).sum()
    assert n_band > n_band2


def test_graded_corridor_keeps_every_outline_and_is_far_below_uniform(corridor_case):
    scene, corridor, zone, mesh = corridor_case
    # conformity: every boundary, region and obstacle edge is a union of mesh edges
    edges = np.concatenate([mesh.elements[:, [0, 1]], mesh.elements[:, [1, 2]],
                            mesh.elements[:, [2, 0]]])
    p, q = mesh.nodes[edges[:, 0]], mesh.nodes[edges[:, 1]]
    polys = [scene.tissue.boundary, scene.tissue.regions[0].polygon, scene.obstacles[0]]
    for poly in polys:
        ends = np.roll(poly, -1, axis=0)
        for s0, s1 in zip(poly, ends):
            on = (point_segment_distance(p, s0[None], s1[None])[:, 0] < 1e-12) & (
                point_segment_distance(q, s0[None], s1[None])[:, 0] < 1e-12)
            covered = np.sum(np.hypot(*(q[on] - p[on]).T)) / 2.0  # each edge seen twice inside
            length = np.hypot(*(s1 - s0))
            # boundary edges appear once (one element), interior outlines twice
            assert covered == pytest.approx(length, rel=1e-9) or covered == pytest.approx(
                length / 2.0, rel=1e-9)
    # far fewer elements than a uniform mesh at the corridor size
    uniform_estimate = 0.07 * 0.04 / CORRIDOR_AREA / 0.65
    assert mesh.n_elements < 0.3 * uniform_estimate
    # the up-front estimate bounds the node count within the documented factor
    est = M.estimate_node_count(scene, [zone])
    assert mesh.n_nodes <= est <= 2.0 * mesh.n_nodes


def test_graded_zones_refused_by_name():
    scene = scene_from_dict(CORRIDOR_SCENE)
    corridor = M.path_corridor(CORRIDOR_PATHS, CORRIDOR_HALF_WIDTH)
    with pytest.raises(M.InvalidRequestError, match=r"zones\[0\].max_element_area"):
        M.build_mesh(scene, zones=[(corridor, -1.0)])
    with pytest.raises(M.InvalidRequestError, match=r"zones\[0\].grading"):
        M.build_mesh(scene, zones=[M.GradedZone(corridor, 1e-6, 1.0)])
    with pytest.raises(M.InvalidRequestError, match=r"zones\[0\]"):
        M.build_mesh(scene, zones=[corridor])
    square = load_scene(find_scene("square_three_fixed_sides"))
    with pytest.raises(M.InvalidRequestError, match="zones"):
        M.build_mesh(square, zones=[(corridor, 1e-6)])
    # a zone given as a vertex array is the same zone as its polygon
    box = np.array(rect(0.015, 0.0, 0.025, 0.01))
    m1 = M.build_mesh(scene, zones=[(box, 1e-6)])
    m2 = M.build_mesh(scene, zones=[(shapely.Polygon(box), 1e-6)])
    np.testing.assert_array_equal(m1.nodes, m2.nodes)


@pytest.mark.parametrize("grading", [1.2, 1.3, 1.5])
def test_graded_size_field_grows_by_the_grading_per_layer(grading):
    # a layer as thick as its element size h(d) ends where the size is h(d) * grading
    zone = M.GradedZone(shapely.Point(0.0, 0.0).buffer(1e-3), 1e-7, grading)
    for d in (0.0, 1e-3, 5e-3):
        h = np.sqrt(zone.area_at(np.array(d)))
        assert np.sqrt(zone.area_at(np.array(d + h))) / h == pytest.approx(grading, rel=1e-12)
    assert zone.area_at(np.array(-1.0)) == pytest.approx(1e-7)
    far = 2e-5
    assert zone.area_at(np.array(zone.reach(far))) == pytest.approx(far, rel=1e-12)
