"""Message <-> core conversions: the zero-means-default rules, round trips, valid markers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from needle_planner_msgs.msg import InsertionLimits, InsertionPlan
from needle_planner_msgs.srv import PlanInsertion
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.mesh import regular_mesh
from needle_planner.core.planner import Plan
from needle_planner.nodes import conversions as conv
from needle_planner.nodes.marker_wire import marker_array_bytes, wire_format_ok

Req = PlanInsertion.Request


def _req(**fields):
    req = Req()
    req.target = conv.yz_to_point([0.001, 0.03])
    for k, v in fields.items():
        setattr(req, k, v)
    return req


def test_a_target_only_request_gets_every_default():
    f = conv.request_to_fields(_req())
    np.testing.assert_array_equal(f.target, [0.001, 0.03])
    assert f.obstacles is None and f.limits is None
    assert f.target_tolerance is None and f.obstacle_clearance is None
    assert f.fidelity is None and f.method is None and f.max_planning_time is None
    assert f.bevels == ("right", "left")


def test_explicit_fields_are_kept_and_clearance_sentinel_means_zero():
    lim = InsertionLimits(y_min=-0.01, y_max=0.01, theta_min=-0.2, theta_max=0.2, d_max=0.05)
    f = conv.request_to_fields(_req(
        limits=lim, target_tolerance=2e-3, obstacle_clearance=Req.OBSTACLE_CLEARANCE_NONE,
        bevel_choice=Req.BEVEL_LEFT, fidelity=Req.FIDELITY_KINEMATIC,
        method=Req.METHOD_PAPER, max_planning_time=5.0,
        obstacles=[conv.array_to_polygon(np.array([[0, 0.01], [0.002, 0.01], [0.001, 0.012]]))],
    ))
    assert f.limits == {"y_min": -0.01, "y_max": 0.01, "theta_min": -0.2, "theta_max": 0.2,
                        "d_max": 0.05}
    assert f.target_tolerance == 2e-3 and f.obstacle_clearance == 0.0
    assert f.bevels == ("left",) and f.fidelity == "kinematic" and f.method == "paper"
    assert f.max_planning_time == 5.0
    np.testing.assert_allclose(f.obstacles[0], [[0, 0.01], [0.002, 0.01], [0.001, 0.012]],
                               atol=1e-7)  # Point32 is float32
    assert conv.request_to_fields(_req(obstacle_clearance=1e-3)).obstacle_clearance == 1e-3


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"target_tolerance": -1.0}, "request.target_tolerance"),
        ({"max_planning_time": -1.0}, "request.max_planning_time"),
        ({"bevel_choice": 9}, "request.bevel_choice"),
        ({"fidelity": 42}, "request.fidelity"),
        ({"method": 7}, "request.method"),
        ({"limits": InsertionLimits(y_min=math.nan)}, "request.limits.y_min"),
    ],
)
def test_bad_fields_raise_naming_the_field(fields, key):
    with pytest.raises(InvalidRequestError) as info:
        conv.request_to_fields(_req(**fields))
    assert info.value.key_path == key
    assert key in str(info.value)


def test_plan_round_trip_and_bevel_constants():
    for bevel, code in (("right", InsertionPlan.BEVEL_RIGHT), ("left", InsertionPlan.BEVEL_LEFT)):
        msg = conv.plan_to_msg(Plan(0.002, -0.1, bevel, 0.04))
        assert msg.bevel == code
        back = conv.plan_from_msg(msg)
        assert (back.y0, back.theta, back.bevel, back.d) == (0.002, -0.1, bevel, 0.04)
    with pytest.raises(InvalidRequestError, match="plan.bevel"):
        conv.plan_from_msg(InsertionPlan(bevel=3))
    with pytest.raises(InvalidRequestError, match="plan.theta"):
        conv.plan_from_msg(InsertionPlan(theta=math.inf))


def test_path_round_trip_drops_non_finite_points():
    pts = np.array([[0.0, -0.002], [0.001, 0.01], [math.nan, 0.02], [0.002, 0.03]])
    msg = conv.path_to_msg(pts)
    assert msg.header.frame_id == "tissue"
    np.testing.assert_array_equal(conv.path_msg_to_array(msg), pts[[0, 1, 3]])


def _mesh():
    return regular_mesh(-0.01, 0.01, 0.0, 0.02, 0.005)


def test_tissue_markers_are_valid_even_with_nan_displacement():
    mesh = _mesh()
    u = np.zeros(mesh.n_dofs)
    u[::7] = np.nan
    u[1] = 1e-3
    data = conv.tissue_markers(mesh, u) + conv.needle_markers(
        np.array([[0.0, -0.002], [0.0, 0.01], [np.nan, np.nan]]), np.array([np.nan, 0.0])
    )
    array = conv.marker_array(data)
    assert conv.marker_problems(array) == []
    tri = array.markers[0]
    assert len(tri.points) == 3 * mesh.n_elements
    # node 0 moved by u[0:2] = (nan -> 0, 1 mm)
    corner = mesh.elements.reshape(-1).tolist().index(0)
    assert (tri.points[corner].y, tri.points[corner].z) == pytest.approx(
        (mesh.nodes[0, 0], mesh.nodes[0, 1] + 1e-3))
    # every interior edge is shared by two triangles: E = (3 T + boundary edges) / 2
    n_boundary = len(mesh.boundary_edges)
    assert len(array.markers[1].points) == 2 * (3 * mesh.n_elements + n_boundary) // 2


def test_marker_validator_finds_what_rviz_rejects():
    bad_tri = conv.to_marker(conv.MarkerData("a", 0, Marker.TRIANGLE_LIST, np.zeros((4, 2))))
    line, tip = conv.marker_array(
        conv.needle_markers(np.array([[0.0, 0.0], [0.0, 0.01]]), np.array([0.0, 0.01]))
    ).markers
    line.points[0].y = math.nan
    problems = conv.marker_problems(MarkerArray(markers=[bad_tri, tip, tip, line]))
    assert any("TRIANGLE_LIST with 4 points" in p for p in problems)
    assert any("duplicate" in p for p in problems)
    assert any("non-finite" in p for p in problems)


def test_scene_markers_close_each_polygon_and_have_unique_ids():
    square = np.array([[0.0, 0.0], [0.01, 0.0], [0.01, 0.01], [0.0, 0.01]])
    data = conv.scene_markers(square * 2, [square, square + 0.011], np.array([0.005, 0.015]),
                              1e-3)
    markers = conv.marker_array(data).markers
    assert conv.marker_problems(MarkerArray(markers=markers)) == []
    obstacles = [m for m in markers if m.ns == "obstacles"]
    assert [m.id for m in obstacles] == [0, 1]
    for m in obstacles:
        assert (m.points[0].y, m.points[0].z) == (m.points[-1].y, m.points[-1].z)
    ring = next(m for m in markers if m.ns == "target_tolerance")
    r = np.hypot([p.y - 0.005 for p in ring.points], [p.z - 0.015 for p in ring.points])
    np.testing.assert_allclose(r, 1e-3, rtol=1e-9)


def test_numpy_wire_bytes_decode_to_the_same_marker_array():
    """The fast serializer and rclpy's agree on a mesh frame, odd-length strings, DELETEALL."""
    mesh = _mesh()
    rng = np.random.default_rng(3)
    u = rng.normal(scale=1e-3, size=mesh.n_dofs)
    data = (
        [conv.delete_all_marker()]
        + conv.tissue_markers(mesh, u, color_by="displacement")
        + conv.needle_markers(np.array([[0.0, -0.002], [1e-3, 0.01]]), np.array([1e-3, 0.01]))
        + conv.scene_markers(np.array([[0, 0], [0.01, 0], [0, 0.01]]), [], np.array([0, 5e-3]))
        + [conv.MarkerData("x" * k, k, Marker.POINTS, rng.normal(size=(k, 2))) for k in range(5)]
    )
    stamp = Time(sec=1_700_000_000, nanosec=123_456_789)
    ours = deserialize_message(marker_array_bytes(data, stamp), MarkerArray)
    reference = deserialize_message(serialize_message(conv.marker_array(data, stamp)),
                                    MarkerArray)
    assert len(ours.markers) == len(data)
    assert ours == reference
    assert wire_format_ok()
