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

from conftest import SMALL_SCENE
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.core.mesh import display_mesh, quadratic_mesh, regular_mesh
from needle_planner.core.paths import InsertionPlan as CorePlan
from needle_planner.core.planning import PlanStatus, status_for_error
from needle_planner.core.scene import InsertionLimits as InsertionLimits_core
from needle_planner.core.scene import load_scene
from needle_planner.nodes import conversions as conv
from needle_planner.nodes import markers as mk
from needle_planner.nodes.marker_wire import marker_array_bytes, wire_format_ok

Req = PlanInsertion.Request
SCENE = load_scene(SMALL_SCENE)
DEFAULTS = conv.NodeDefaults(fidelity="balanced", method="default", target_tolerance=0.0,
                             max_planning_time=0.0)


def _req(**fields):
    req = Req()
    req.target = conv.yz_to_point([0.001, 0.03])
    for k, v in fields.items():
        setattr(req, k, v)
    return req


def test_a_target_only_request_gets_every_default():
    r = conv.request_to_plan_request(_req(), SCENE, DEFAULTS)
    p = r.problem
    np.testing.assert_array_equal(p.target, [0.001, 0.03])
    assert len(p.obstacles) == len(SCENE.obstacles)
    for mine, scene in zip(p.obstacles, SCENE.obstacles, strict=True):
        np.testing.assert_array_equal(mine, scene)
    assert p.limits == SCENE.insertion
    assert p.target_tolerance == SCENE.tolerances.target
    assert p.obstacle_clearance == SCENE.tolerances.clearance
    assert p.bevel == "either" and p.max_planning_time == math.inf  # node default 0 = none
    assert (r.fidelity, r.method) == ("balanced", "default")


def test_node_defaults_come_between_the_request_and_the_scene():
    node = conv.NodeDefaults("kinematic", "paper", target_tolerance=4e-3, max_planning_time=7.0)
    r = conv.request_to_plan_request(_req(), SCENE, node)
    assert r.problem.target_tolerance == 4e-3 and r.problem.max_planning_time == 7.0
    assert (r.fidelity, r.method) == ("kinematic", "paper")
    r = conv.request_to_plan_request(_req(target_tolerance=1e-3, max_planning_time=2.0), SCENE,
                                     node)
    assert r.problem.target_tolerance == 1e-3 and r.problem.max_planning_time == 2.0


def test_explicit_fields_are_kept_and_clearance_sentinel_means_zero():
    lim = InsertionLimits(y_min=-0.01, y_max=0.01, theta_min=-0.2, theta_max=0.2, d_max=0.05)
    r = conv.request_to_plan_request(_req(
        limits=lim, target_tolerance=2e-3, obstacle_clearance=Req.OBSTACLE_CLEARANCE_NONE,
        bevel_choice=Req.BEVEL_LEFT, fidelity=Req.FIDELITY_KINEMATIC,
        method=Req.METHOD_PAPER, max_planning_time=5.0,
        obstacles=[conv.array_to_polygon(np.array([[0, 0.01], [0.002, 0.01], [0.001, 0.012]]))],
    ), SCENE, DEFAULTS)
    p = r.problem
    assert p.limits == InsertionLimits_core(z0=SCENE.insertion.z0, y_min=-0.01, y_max=0.01,
                                            theta_min=-0.2, theta_max=0.2, d_max=0.05)
    assert p.target_tolerance == 2e-3 and p.obstacle_clearance == 0.0
    assert p.bevel == "left" and r.fidelity == "kinematic" and r.method == "paper"
    assert p.max_planning_time == 5.0
    np.testing.assert_allclose(p.obstacles[0], [[0, 0.01], [0.002, 0.01], [0.001, 0.012]],
                               atol=1e-7)  # Point32 is float32
    r = conv.request_to_plan_request(_req(obstacle_clearance=1e-3), SCENE, DEFAULTS)
    assert r.problem.obstacle_clearance == 1e-3


@pytest.mark.parametrize(
    ("fields", "key", "status"),
    [
        ({"target_tolerance": -1.0}, "request.target_tolerance", "INVALID_TOLERANCE"),
        ({"obstacle_clearance": math.nan}, "request.obstacle_clearance", "INVALID_TOLERANCE"),
        ({"max_planning_time": -1.0}, "request.max_planning_time", "INVALID_REQUEST"),
        ({"bevel_choice": 9}, "request.bevel_choice", "INVALID_REQUEST"),
        ({"fidelity": 42}, "request.fidelity", "INVALID_REQUEST"),
        ({"method": 7}, "request.method", "INVALID_REQUEST"),
        ({"limits": InsertionLimits(y_min=math.nan)}, "request.limits.y_min", "INVALID_LIMITS"),
        ({"limits": InsertionLimits(d_max=math.inf)}, "request.limits.d_max", "INVALID_D_MAX"),
    ],
)
def test_bad_fields_raise_naming_the_field_and_carry_their_status(fields, key, status):
    with pytest.raises(InvalidRequestError) as info:
        conv.request_to_plan_request(_req(**fields), SCENE, DEFAULTS)
    assert info.value.key_path == key
    assert key in str(info.value)
    assert status_for_error(info.value) == PlanStatus[status]


def test_one_bevel_numbering_in_request_and_plan():
    assert Req.BEVEL_RIGHT == InsertionPlan.BEVEL_RIGHT == 1
    assert Req.BEVEL_LEFT == InsertionPlan.BEVEL_LEFT == 2
    assert Req.BEVEL_EITHER == InsertionPlan.BEVEL_UNSET == 0
    names = [n for n in dir(Req) if n.startswith("FIDELITY_")]
    assert names and all(getattr(Req, n) == getattr(InsertionPlan, n) for n in names)
    assert sorted(conv.FIDELITY_BY_CODE.values()) == sorted(FIDELITY_NAMES)


def test_plan_round_trip_and_bevel_constants():
    for bevel, code in (("right", InsertionPlan.BEVEL_RIGHT), ("left", InsertionPlan.BEVEL_LEFT)):
        msg = conv.plan_to_msg(CorePlan(0.002, -0.1, bevel, 0.04))
        assert msg.bevel == code and msg.header.frame_id == "tissue"
        assert msg.target_tolerance == 0.0 and not msg.obstacles  # a bare plan
        back = conv.plan_from_msg(msg)
        assert back == CorePlan(0.002, -0.1, bevel, 0.04)
    for bad in (0, 3):
        with pytest.raises(InvalidRequestError, match="plan.bevel"):
            conv.plan_from_msg(InsertionPlan(bevel=bad))
    with pytest.raises(InvalidRequestError, match="plan.theta"):
        conv.plan_from_msg(InsertionPlan(theta=math.inf, bevel=InsertionPlan.BEVEL_LEFT))
    with pytest.raises(InvalidRequestError, match="plan.depth"):
        conv.plan_from_msg(InsertionPlan(d=-1e-3, bevel=InsertionPlan.BEVEL_LEFT))


def test_plan_message_carries_its_problem_and_fidelity():
    r = conv.request_to_plan_request(_req(
        target_tolerance=2e-3, obstacle_clearance=5e-4,
        obstacles=[conv.array_to_polygon(np.array([[0, 0.01], [0.002, 0.01], [0.001, 0.012]]))],
    ), SCENE, DEFAULTS)
    stamp = Time(sec=3, nanosec=4)
    msg = conv.plan_to_msg(CorePlan(0.001, 0.1, "left", 0.03), r.problem, "fast", stamp)
    assert msg.header.stamp == stamp and msg.header.frame_id == "tissue"
    assert (msg.target.y, msg.target.z) == (0.001, 0.03)
    assert msg.target_tolerance == 2e-3 and msg.obstacle_clearance == 5e-4
    assert msg.fidelity == InsertionPlan.FIDELITY_FAST
    np.testing.assert_allclose(conv.polygon_to_array(msg.obstacles[0]),
                               [[0, 0.01], [0.002, 0.01], [0.001, 0.012]], atol=1e-7)
    np.testing.assert_array_equal(conv.plan_target(msg, SCENE), [0.001, 0.03])
    bare = conv.plan_to_msg(CorePlan(0.001, 0.1, "left", 0.03))
    np.testing.assert_array_equal(conv.plan_target(bare, SCENE), SCENE.target)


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
    data = mk.tissue_markers(mesh, u) + mk.needle_markers(
        np.array([[0.0, -0.002], [0.0, 0.01], [np.nan, np.nan]]), np.array([np.nan, 0.0])
    )
    array = mk.marker_array(data)
    assert mk.marker_problems(array) == []
    tri = array.markers[0]
    assert len(tri.points) == 3 * mesh.n_elements
    # node 0 moved by u[0:2] = (nan -> 0, 1 mm)
    corner = mesh.elements.reshape(-1).tolist().index(0)
    assert (tri.points[corner].y, tri.points[corner].z) == pytest.approx(
        (mesh.nodes[0, 0], mesh.nodes[0, 1] + 1e-3))
    # every interior edge is shared by two triangles: E = (3 T + boundary edges) / 2
    n_boundary = len(mesh.boundary_edges)
    assert len(array.markers[1].points) == 2 * (3 * mesh.n_elements + n_boundary) // 2


def test_p2_tissue_markers_bend_the_edges_through_the_mid_edge_nodes():
    """A 6-node mesh is drawn as 4 triangles per element and 2 segments per edge."""
    mesh = _mesh()
    view = display_mesh(mesh, quadratic_mesh(mesh))
    x = view.nodes
    u = np.column_stack([0.0 * x[:, 0], 0.5 * x[:, 0] ** 2 / 0.01]).reshape(-1)  # bends
    array = mk.marker_array(mk.tissue_markers(view, u, color_by="displacement"))
    assert mk.marker_problems(array) == []
    tri, edges = array.markers
    assert len(tri.points) == 3 * 4 * mesh.n_elements == 3 * len(view.triangles)
    n_edges = (3 * mesh.n_elements + len(mesh.boundary_edges)) // 2
    assert len(edges.points) == 2 * 2 * n_edges
    # each edge is drawn through its mid-edge node where the field puts it, off the chord
    drawn = {tuple(np.round((p.y, p.z), 12)) for p in edges.points}
    uu = u.reshape(-1, 2)
    mid = view.nodes[mesh.n_nodes:] + uu[mesh.n_nodes:]
    assert all(tuple(np.round(m, 12)) in drawn for m in mid)
    ends = quadratic_mesh(mesh).edges
    chord = 0.5 * (view.nodes[ends[:, 0]] + uu[ends[:, 0]] + view.nodes[ends[:, 1]]
                   + uu[ends[:, 1]])
    assert np.abs(mid - chord).max() > 1e-4  # a 5 mm horizontal edge sags 0.5 (2.5 mm)^2 / 1 cm
    tissue = mk.tissue_markers(view)  # at rest, coloured by region
    assert len(tissue[0].colors) == len(tissue[0].points)


def test_marker_validator_finds_what_rviz_rejects():
    bad_tri = mk.to_marker(mk.MarkerData("a", 0, Marker.TRIANGLE_LIST, np.zeros((4, 2))))
    line, tip = mk.marker_array(
        mk.needle_markers(np.array([[0.0, 0.0], [0.0, 0.01]]), np.array([0.0, 0.01]))
    ).markers
    line.points[0].y = math.nan
    problems = mk.marker_problems(MarkerArray(markers=[bad_tri, tip, tip, line]))
    assert any("TRIANGLE_LIST with 4 points" in p for p in problems)
    assert any("duplicate" in p for p in problems)
    assert any("non-finite" in p for p in problems)


def test_scene_markers_close_each_polygon_and_have_unique_ids():
    square = np.array([[0.0, 0.0], [0.01, 0.0], [0.01, 0.01], [0.0, 0.01]])
    data = mk.scene_markers(square * 2, [square, square + 0.011], np.array([0.005, 0.015]),
                              1e-3)
    markers = mk.marker_array(data).markers
    assert mk.marker_problems(MarkerArray(markers=markers)) == []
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
        [mk.delete_all_marker()]
        + mk.tissue_markers(mesh, u, color_by="displacement")
        + mk.needle_markers(np.array([[0.0, -0.002], [1e-3, 0.01]]), np.array([1e-3, 0.01]))
        + mk.scene_markers(np.array([[0, 0], [0.01, 0], [0, 0.01]]), [], np.array([0, 5e-3]))
        + [mk.MarkerData("x" * k, k, Marker.POINTS, rng.normal(size=(k, 2))) for k in range(5)]
    )
    stamp = Time(sec=1_700_000_000, nanosec=123_456_789)
    ours = deserialize_message(marker_array_bytes(data, stamp), MarkerArray)
    reference = deserialize_message(serialize_message(mk.marker_array(data, stamp)),
                                    MarkerArray)
    assert len(ours.markers) == len(data)
    assert ours == reference
    assert wire_format_ok()
