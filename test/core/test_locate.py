"""Tests of needle_planner.core.locate: point location and boundary crossings."""

from __future__ import annotations

import numpy as np
import pytest

from needle_planner.core.locate import PointLocator, barycentric
from needle_planner.core.mesh import build_mesh, regular_mesh
from needle_planner.core.scene import default_scene_path, load_scene


@pytest.fixture(scope="module")
def tri_mesh():
    return build_mesh(load_scene(default_scene_path()))


@pytest.fixture(scope="module")
def locator(tri_mesh):
    return PointLocator(tri_mesh)


def _random_points(mesh, k, seed):
    rng = np.random.default_rng(seed)
    lo = mesh.nodes.min(axis=0) - 0.005
    hi = mesh.nodes.max(axis=0) + 0.005
    return rng.uniform(lo, hi, (k, 2))


def test_locate_agrees_with_brute_force_and_reconstructs_points(tri_mesh, locator):
    pts = _random_points(tri_mesh, 4000, 1)
    elem, bary = locator.locate(pts)
    ref_elem, ref_bary = locator.locate_brute_force(pts)
    np.testing.assert_array_equal(elem, ref_elem)
    np.testing.assert_allclose(bary, ref_bary, atol=1e-14)
    inside = elem >= 0
    assert 0.5 < inside.mean() < 0.95  # the box has points both in and out
    recon = np.einsum("kj,kjd->kd", bary[inside], tri_mesh.nodes[tri_mesh.elements[elem[inside]]])
    np.testing.assert_allclose(recon, pts[inside], atol=1e-15)
    assert bary[inside].min() >= -locator.tol
    np.testing.assert_allclose(bary.sum(axis=1)[inside], 1.0, atol=1e-14)
    # an independent check of "outside": no element contains the point
    tris = tri_mesh.nodes[tri_mesh.elements]  # (m, 3, 2)
    out = pts[~inside]
    side = np.empty((out.shape[0], tris.shape[0], 3))
    for k in range(3):
        a, b = tris[:, k], tris[:, (k + 1) % 3]
        side[..., k] = ((b[:, 0] - a[:, 0]) * (out[:, None, 1] - a[:, 1])
                        - (b[:, 1] - a[:, 1]) * (out[:, None, 0] - a[:, 0]))
    assert not np.any(np.all(side >= 0, axis=2))
    # and barycentric() agrees with the locator on a few inside points
    for k in np.flatnonzero(inside)[:20]:
        np.testing.assert_allclose(barycentric(tris[elem[k]], pts[k]), bary[k], atol=1e-12)


def test_numba_kernel_and_numpy_twin_agree(tri_mesh, locator):
    pts = _random_points(tri_mesh, 20000, 2)
    e1, b1 = locator.locate(pts)
    e2, b2 = locator.locate_numpy(pts)
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(b1, b2)
    for p in pts[:300]:
        e, b = locator.locate_one(p)
        ek, bk = locator.locate(p[None, :])
        assert e == ek[0]
        np.testing.assert_array_equal(b, bk[0])


def test_points_on_edges_and_nodes_are_found(tri_mesh, locator):
    t = tri_mesh.elements
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    mids = 0.5 * (tri_mesh.nodes[edges[:, 0]] + tri_mesh.nodes[edges[:, 1]])
    for pts in (mids, tri_mesh.nodes):
        for fn in (locator.locate, locator.locate_numpy):
            elem, bary = fn(pts)
            assert np.all(elem >= 0)
            recon = np.einsum("kj,kjd->kd", bary, tri_mesh.nodes[t[elem]])
            np.testing.assert_allclose(recon, pts, atol=1e-15)
    # the element found for a node contains that node
    elem, _ = locator.locate(tri_mesh.nodes)
    assert np.all(np.any(t[elem] == np.arange(tri_mesh.n_nodes)[:, None], axis=1))


def test_outside_and_far_points():
    m = regular_mesh(0.0, 0.04, 0.0, 0.04, 0.01)
    loc = PointLocator(m)
    pts = np.array([[-1e-6, 0.02], [0.02, 0.0400001], [1.0, 1.0], [-5.0, 0.0], [0.02, 0.02]])
    elem, bary = loc.locate(pts)
    assert list(elem[:4]) == [-1, -1, -1, -1] and elem[4] >= 0
    assert np.all(bary[:4] == 0.0)
    assert loc.locate_one(np.array([3.0, 3.0]))[0] == -1
    e2, _ = loc.locate_numpy(pts)
    np.testing.assert_array_equal(elem, e2)


def test_interpolate_reproduces_linear_fields(tri_mesh, locator):
    a = np.array([[0.3, -1.2], [2.0, 0.7]])
    field = tri_mesh.nodes @ a.T + [0.01, -0.02]
    pts = _random_points(tri_mesh, 500, 3)
    got = locator.interpolate(field, pts)
    elem, _ = locator.locate(pts)
    inside = elem >= 0
    np.testing.assert_allclose(got[inside], pts[inside] @ a.T + [0.01, -0.02], atol=1e-14)
    assert np.isnan(got[~inside]).all()
    scalar = locator.interpolate(field[:, 0], pts)
    np.testing.assert_allclose(scalar[inside], got[inside, 0], atol=1e-15)


# ---------------------------------------------------------------------------------------------
# boundary crossings on a hand-made mesh: square [0, 0.04]^2, 1 cm cells, right side fixed
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def square():
    m = regular_mesh(0.0, 0.04, 0.0, 0.04, 0.01, fixed_sides=("right",))
    return m, PointLocator(m)


def _edge_points(m, edge):
    return m.nodes[m.boundary_edges[edge]]


def test_crossing_through_fixed_side(square):
    m, loc = square
    p, q = np.array([0.02, 0.02]), np.array([0.05, 0.025])
    edge, t = loc.first_boundary_crossing(p, q)
    assert t == pytest.approx(2.0 / 3.0, rel=1e-12)
    a, b = _edge_points(m, edge)
    np.testing.assert_allclose([a[0], b[0]], [0.04, 0.04])
    x = p + t * (q - p)
    assert min(a[1], b[1]) <= x[1] <= max(a[1], b[1])
    assert m.boundary_edge_fixed[edge]


def test_crossing_through_free_side_and_entering(square):
    m, loc = square
    # leaving through the bottom (free)
    edge, t = loc.first_boundary_crossing(np.array([0.015, 0.01]), np.array([0.015, -0.01]))
    assert t == pytest.approx(0.5) and not m.boundary_edge_fixed[edge]
    np.testing.assert_allclose(_edge_points(m, edge)[:, 1], 0.0)
    # entering from below counts too
    edge2, t2 = loc.first_boundary_crossing(np.array([0.015, -0.01]), np.array([0.015, 0.01]))
    assert edge2 == edge and t2 == pytest.approx(0.5)


def test_no_crossing_inside_and_start_on_boundary(square):
    _, loc = square
    assert loc.first_boundary_crossing(np.array([0.01, 0.01]), np.array([0.03, 0.035])) is None
    # starting on the boundary and moving inward is not a crossing
    assert loc.first_boundary_crossing(np.array([0.015, 0.0]), np.array([0.015, 0.01])) is None
    # starting on the boundary and moving out is one, at t = 0
    edge, t = loc.first_boundary_crossing(np.array([0.015, 0.0]), np.array([0.015, -0.01]))
    assert t == 0.0
    # running along the boundary is not a crossing
    assert loc.first_boundary_crossing(np.array([0.005, 0.0]), np.array([0.015, 0.0])) is None


def test_crossing_exactly_through_boundary_nodes(square):
    m, loc = square
    # through the node (0.04, 0.02) between two right-side edges
    edge, t = loc.first_boundary_crossing(np.array([0.02, 0.02]), np.array([0.06, 0.02]))
    assert t == pytest.approx(0.5, abs=1e-12)
    assert np.any(np.all(np.isclose(_edge_points(m, edge), [0.04, 0.02]), axis=1))
    assert m.boundary_edge_fixed[edge]
    # through the corner (0.04, 0.04): one of the two corner edges (lowest index wins ties)
    edge, t = loc.first_boundary_crossing(np.array([0.03, 0.03]), np.array([0.05, 0.05]))
    assert t == pytest.approx(0.5, abs=1e-12)
    corner_edges = [i for i in range(m.boundary_edges.shape[0])
                    if np.any(np.all(np.isclose(_edge_points(m, i), [0.04, 0.04]), axis=1))]
    assert edge == min(corner_edges)


def test_first_of_several_crossings():
    # an L-shaped tissue: a segment leaves through the notch and re-enters
    from needle_planner.core.scene import scene_from_dict

    s = scene_from_dict({
        "tissue": {"boundary": [[0, 0], [0.04, 0], [0.04, 0.02], [0.02, 0.02], [0.02, 0.04],
                                [0, 0.04]],
                   "material": {"youngs_modulus": 1e4, "poisson_ratio": 0.4},
                   "fixed_edges": [2]},
        "mesh": {"max_element_area": 2e-5},
        "insertion": {"z0": -0.001, "y_min": 0.01, "y_max": 0.01, "theta_min": 0,
                      "theta_max": 0, "d_max": 0.03},
    })
    m = build_mesh(s)
    loc = PointLocator(m)
    # leaves through the notch floor (fixed edge 2) at t = 0.25 and re-enters through the
    # notch wall (edge 3) at t = 0.4
    p, q = np.array([0.03, 0.015]), np.array([0.005, 0.035])
    hits = loc.boundary_crossings(p, q)
    assert [round(h[1], 12) for h in hits] == [0.25, 0.4]
    assert [h[2] for h in hits] == [True, False]
    edge, t = loc.first_boundary_crossing(p, q)
    assert t == pytest.approx(0.25, rel=1e-12)
    assert m.boundary_edge_fixed[edge]
    assert not m.boundary_edge_fixed[hits[1][0]]


def test_crossing_kernel_and_numpy_twin_agree(tri_mesh, locator):
    rng = np.random.default_rng(7)
    lo = tri_mesh.nodes.min(axis=0) - 0.01
    hi = tri_mesh.nodes.max(axis=0) + 0.01
    p = rng.uniform(lo, hi, (3000, 2))
    q = p + rng.normal(0.0, 0.02, (3000, 2))
    # also segments through boundary nodes and from boundary nodes
    b = tri_mesh.nodes[tri_mesh.boundary_edges[:, 0]]
    c = tri_mesh.nodes.mean(axis=0)
    p = np.vstack([p, c + 0.0 * b, b, b])
    q = np.vstack([q, 2 * b - c, b + 0.01 * (b - c), b - 0.01 * (b - c)])
    n_hit = 0
    for a, z in zip(p, q):
        fast = locator.first_boundary_crossing(a, z)
        ref = locator.first_boundary_crossing_numpy(a, z)
        assert (fast is None) == (ref is None)
        if fast is not None:
            n_hit += 1
            assert fast[0] == ref[0]
            assert fast[1] == pytest.approx(ref[1], abs=1e-15)
    assert n_hit > 1000
