"""Tests of needle_planner.core.geometry: directions, polygons, rays, segments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_planner.core import geometry as g
from needle_planner.core.errors import InvalidRequestError, InvalidSceneError

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # (y, z); CCW


def test_direction_and_angle_are_inverse():
    phis = np.linspace(-3.0, 3.0, 13)
    q = g.direction(phis)
    assert q.shape == (13, 2)
    np.testing.assert_allclose(np.hypot(q[:, 0], q[:, 1]), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose([g.angle_of(v) for v in q], phis, atol=1e-14)
    np.testing.assert_allclose(g.direction(0.0), [0.0, 1.0])  # theta = 0 is +z
    np.testing.assert_allclose(g.direction(math.pi / 2), [1.0, 0.0], atol=1e-16)


def test_rotate_direction_adds_angles_and_keeps_length():
    for phi in (-1.0, 0.0, 0.3, 2.5):
        for a in (-0.7, 0.0, 0.01, 1.9):
            np.testing.assert_allclose(
                g.rotate_direction(g.direction(phi), a), g.direction(phi + a), atol=1e-15
            )
    v = np.array([[3.0, 4.0], [-1.0, 2.0]])
    r = g.rotate_direction(v, 0.4)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), np.linalg.norm(v, axis=1))
    # left turn from +z goes toward +y
    assert g.rotate_direction(np.array([0.0, 1.0]), 0.1)[0] > 0


def test_rotate_points_about_center():
    c = np.array([1.0, 2.0])
    p = c + 2.0 * g.direction(0.2)
    np.testing.assert_allclose(g.rotate_points(p, c, 0.5), c + 2.0 * g.direction(0.7))


def test_bevel_sign():
    assert g.bevel_sign("left") == 1
    assert g.bevel_sign("right") == -1
    with pytest.raises(InvalidRequestError) as err:
        g.bevel_sign("up")
    assert err.value.key_path == "bevel"
    assert "'up'" in str(err.value)


def test_signed_area_orientation():
    assert g.polygon_signed_area(SQUARE) == pytest.approx(1.0)
    assert g.polygon_signed_area(SQUARE[::-1]) == pytest.approx(-1.0)
    tri = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 2.0]])
    assert g.polygon_area(tri) == pytest.approx(3.0)
    far = tri + 1.0e6
    assert g.polygon_signed_area(far) == pytest.approx(3.0, rel=1e-9)


def test_normalize_polygon_reverses_cw_and_strips_duplicates():
    cw = [[0, 0], [0, 1], [0, 1], [1, 1], [1, 0], [0, 0]]
    p, idx = g.normalize_polygon_with_index(cw, "x")
    assert p.dtype == np.float64 and p.shape == (4, 2)
    assert g.polygon_signed_area(p) == pytest.approx(1.0)
    np.testing.assert_array_equal(p[0], [0.0, 0.0])  # vertex 0 kept first
    np.testing.assert_array_equal(p, np.asarray(cw, float)[idx])
    ccw = g.normalize_polygon(SQUARE, "x")
    np.testing.assert_array_equal(ccw, SQUARE)


@pytest.mark.parametrize(
    "pts, words",
    [
        ([[0, 0], [1, 0]], "at least 3"),
        ([[0, 0], [1, 0], [1, 0], [0, 0]], "at least 3"),
        ([[0, 0], [1, 0], [2, 0]], "zero area"),
        ([[0, 0], [1, 1], [1, 0], [0, 1]], "self-intersecting"),  # bow tie
        ([[0, 0], [1, 0], [float("nan"), 1]], "finite"),
        ([[0, 0], [1, 0], [float("inf"), 1]], "finite"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "shape"),
        ([[0, 0], [1, "a"], [0, 1]], "number"),
        ([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], "self-intersecting"),  # touches an edge
    ],
)
def test_normalize_polygon_errors_name_key_path(pts, words):
    with pytest.raises(InvalidSceneError) as err:
        g.normalize_polygon(pts, "tissue.regions[1].polygon")
    assert err.value.key_path == "tissue.regions[1].polygon"
    assert str(err.value).startswith("tissue.regions[1].polygon:")
    assert words in str(err.value)


def test_normalize_polygon_custom_error():
    with pytest.raises(InvalidRequestError):
        g.normalize_polygon([[0, 0], [1, 0]], "request.obstacles[0]", error=InvalidRequestError)


def test_point_in_polygon_interior_boundary_exterior():
    pts = np.array([[0.5, 0.5], [1.0, 0.5], [0.0, 0.0], [1.5, 0.5], [-1e-3, 0.2], [0.5, 1.0]])
    np.testing.assert_array_equal(
        g.point_in_polygon(pts, SQUARE), [True, True, True, False, False, True]
    )
    assert bool(g.point_in_polygon(np.array([0.2, 0.2]), SQUARE))
    # concave L shape: the notch is outside
    ell = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float)
    assert not g.point_in_polygon(np.array([1.5, 1.5]), ell)
    assert g.point_in_polygon(np.array([0.5, 1.5]), ell)


def test_point_in_polygon_matches_shapely_on_random_points():
    import shapely

    rng = np.random.default_rng(3)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 11))
    rad = rng.uniform(0.4, 1.0, 11)
    poly = np.column_stack([rad * np.sin(ang), rad * np.cos(ang)])
    pts = rng.uniform(-1, 1, (2000, 2))
    ours = g.point_in_polygon(pts, poly, tol=0.0)
    ref = shapely.contains_xy(shapely.Polygon(poly), pts[:, 0], pts[:, 1])
    np.testing.assert_array_equal(ours, ref)


def test_signed_distance():
    d = g.signed_distance(np.array([[0.5, 0.5], [2.0, 0.5], [0.5, -0.25]]), SQUARE)
    np.testing.assert_allclose(d, [-0.5, 1.0, 0.25])


def test_ray_polygon_entry_cases():
    # from below, straight up: enters at z = 0
    assert g.ray_polygon_entry([0.5, -2.0], [0.0, 1.0], SQUARE) == pytest.approx(2.0)
    # non-unit direction: s in units of |q|
    assert g.ray_polygon_entry([0.5, -2.0], [0.0, 2.0], SQUARE) == pytest.approx(1.0)
    # already inside
    assert g.ray_polygon_entry([0.5, 0.5], [0.0, 1.0], SQUARE) == 0.0
    # on the boundary counts as inside
    assert g.ray_polygon_entry([0.5, 0.0], [0.0, -1.0], SQUARE) == 0.0
    # pointing away / missing
    assert g.ray_polygon_entry([0.5, -2.0], [0.0, -1.0], SQUARE) is None
    assert g.ray_polygon_entry([2.0, -2.0], [0.0, 1.0], SQUARE) is None
    # diagonal through a vertex
    s = g.ray_polygon_entry([-1.0, -1.0], [1.0, 1.0], SQUARE)
    assert s == pytest.approx(1.0)
    # grazing along an edge line: collinear with the bottom edge
    assert g.ray_polygon_entry([-3.0, 0.0], [1.0, 0.0], SQUARE) == pytest.approx(3.0)
    # angled entry: from (0.5 - 2 tan a, -2) along direction(a)
    a = 0.3
    o = np.array([0.5, 0.0]) - 2.0 * g.direction(a)
    assert g.ray_polygon_entry(o, g.direction(a), SQUARE) == pytest.approx(2.0)


def test_segment_polygon_exit_cases():
    assert g.segment_polygon_exit([0.5, 0.5], [0.5, 0.9], SQUARE) is None
    assert g.segment_polygon_exit([0.5, 0.5], [0.5, 1.5], SQUARE) == pytest.approx(0.5)
    assert g.segment_polygon_exit([0.5, 0.5], [2.5, 0.5], SQUARE) == pytest.approx(0.25)
    assert g.segment_polygon_exit([2.0, 2.0], [3.0, 3.0], SQUARE) == 0.0
    # running along the boundary is not leaving
    assert g.segment_polygon_exit([0.0, 0.0], [0.0, 1.0], SQUARE) is None
    # concave: leaves through the notch and would come back
    ell = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float)
    assert g.segment_polygon_exit([0.5, 1.5], [2.5, 1.5], ell) == pytest.approx(0.25)
    # ends exactly on the boundary: stays in the closed polygon
    assert g.segment_polygon_exit([0.5, 0.5], [0.5, 1.0], SQUARE) is None


def test_segments_intersect():
    assert g.segments_intersect([0, 0], [1, 1], [0, 1], [1, 0])
    assert not g.segments_intersect([0, 0], [1, 0], [0, 1], [1, 1])
    assert g.segments_intersect([0, 0], [1, 0], [1, 0], [2, 5])  # shared end point
    assert not g.segments_intersect([0, 0], [1, 0], [2, 0], [3, 0])  # collinear, apart


def test_integer_beyond_float_range_is_a_documented_error():
    with pytest.raises(InvalidSceneError) as err:
        g.normalize_polygon([[10**400, 0], [1, 0], [0, 1]], "p")
    assert err.value.key_path == "p"


def test_many_vertex_polygon_normalizes_in_linear_memory():
    t = np.linspace(0.0, 2.0 * np.pi, 200_000, endpoint=False)
    cw = np.column_stack([np.cos(t), np.sin(t)])  # clockwise in (y, z)
    p = g.normalize_polygon(cw, "p")
    assert p.shape == cw.shape
    assert g.polygon_signed_area(p) == pytest.approx(np.pi, rel=1e-9)
    # a many-vertex collinear "polygon" is still refused as zero area
    line = np.column_stack([t, 2.0 * t])
    with pytest.raises(InvalidSceneError, match="zero area"):
        g.normalize_polygon(np.vstack([line, line[::-1][1:-1]]), "p")
