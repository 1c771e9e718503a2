"""simulation_node over DDS: executed plans give valid markers ending at the simulated tip."""

from __future__ import annotations

import time

import numpy as np
import pytest
from needle_planner_msgs.msg import InsertionPlan
from needle_planner_msgs.srv import ExecutePlan
from rcl_interfaces.msg import ParameterType
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger
from test_ros_planner_node import _get, _set
from visualization_msgs.msg import Marker, MarkerArray

from conftest import SMALL_SCENE, wait_for_service
from needle_planner.core.fidelity import level_simulator, simulator_for
from needle_planner.core.paths import InsertionPlan as CorePlan
from needle_planner.core.scene import load_scene
from needle_planner.nodes import markers as mk
from needle_planner.nodes.marker_render import latest_markers
from needle_planner.nodes.marker_stream import MARKER_QOS
from needle_planner.nodes.marker_wire import marker_array_bytes
from needle_planner.nodes.scene_node import LATCHED_QOS

SCENE = load_scene(SMALL_SCENE)
PLAN = InsertionPlan(y0=0.004, theta=0.16, bevel=InsertionPlan.BEVEL_RIGHT, d=0.035)
Status = ExecutePlan.Response


class Recorder:
    """Keeps every MarkerArray of a topic."""

    def __init__(self, ros, topic, qos):
        self.arrays: list[MarkerArray] = []
        self.sub = ros.create_subscription(MarkerArray, topic, self.arrays.append, qos)


@pytest.fixture(scope="module")
def simulation(start_node, ros, spin):
    node = start_node("simulation_node", scene_file=SMALL_SCENE, plan_topic="/test/plan",
                      time_scale=4.0)
    markers = Recorder(ros, "/simulation_node/markers", MARKER_QOS)
    scene_markers = Recorder(ros, "/simulation_node/scene_markers", LATCHED_QOS)
    client = ros.create_client(ExecutePlan, "/simulation_node/execute_plan")
    wait_for_service(client, node)
    yield node, client, markers, scene_markers
    ros.destroy_client(client)


def _settle(spin, seconds=0.5):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        spin.executor.spin_once(timeout_sec=0.02)


def _drain(spin, recorder, quiet=1.0, timeout=15.0):
    """Spin until ``recorder`` has the latched array and then got nothing new for ``quiet`` s.

    ``~/markers`` is transient-local: the node's last array (at start, the rest mesh) reaches
    a new subscriber whenever their match completes, which on a loaded machine can be during
    the next execution; it must not count as one of that execution's frames.
    """
    end = time.monotonic() + timeout
    while time.monotonic() < end and not recorder.arrays:
        spin.executor.spin_once(timeout_sec=0.05)
    while time.monotonic() < end:
        count = len(recorder.arrays)
        _settle(spin, quiet)
        if len(recorder.arrays) == count:
            return


def test_executed_plan_gives_valid_markers_ending_at_the_simulated_tip(simulation, spin, call):
    node, client, markers, scene_markers = simulation
    _drain(spin, markers)
    markers.arrays.clear()
    res = call(client, ExecutePlan.Request(plan=PLAN), 120.0)
    assert res.status == Status.SUCCESS and res.success, res.message
    _settle(spin)
    # ~/markers keeps the last array only (depth 1, like RViz needs): a busy subscriber may
    # miss intermediate frames, never the last one (reliable)
    assert 1 <= len(markers.arrays) <= res.frames

    # the same plan in the core, with the node's snapshot interval, gives the same tip
    h = SCENE.needle.time_step
    frame_every = int(4.0 / (30.0 * h))  # time_scale 4, publish_rate 30 Hz
    core = level_simulator(SCENE, "balanced").simulate(
        CorePlan(PLAN.y0, PLAN.theta, "right", PLAN.d), frame_every=frame_every
    )
    np.testing.assert_allclose([res.tip.y, res.tip.z], core.tip_world, atol=1e-12)
    assert res.tip.x == 0.0
    assert res.tip_error == pytest.approx(np.hypot(*(core.tip_material - SCENE.target)))

    for array in markers.arrays:
        assert mk.marker_problems(array) == []
    shown = latest_markers(markers.arrays)
    needle = shown[("needle", 0)]
    last = needle.points[-1]
    np.testing.assert_allclose([last.y, last.z], [res.tip.y, res.tip.z], atol=1e-12)
    tip = shown[("tip", 0)].pose.position
    np.testing.assert_allclose([tip.y, tip.z], [res.tip.y, res.tip.z], atol=1e-12)

    # the final mesh is the core's deformed mesh: nodes + u, element by element
    tissue = shown[("tissue", 0)]
    assert tissue.type == Marker.TRIANGLE_LIST
    sim = level_simulator(SCENE, "balanced")
    view = sim.display_mesh  # P2 elements: 4 triangles through the mid-edge nodes
    world = view.nodes + core.displacement.reshape(-1, 2)
    expected = world[view.triangles.reshape(-1)]
    got = np.array([[p.y, p.z] for p in tissue.points])
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert len(tissue.colors) == len(tissue.points)

    # frames at >= 30 Hz of (scaled) simulated time: frame_every = floor(4 / (30 * h))
    assert res.frames >= res.simulated_time / (h * frame_every)
    assert res.simulated_time == pytest.approx(core.depth / SCENE.needle.insertion_speed)

    # static scene markers: boundary, the obstacle and the target
    scene = latest_markers(scene_markers.arrays)
    assert {("boundary", 0), ("obstacles", 0), ("target", 0)} <= set(scene)
    target = scene[("target", 0)].pose.position
    np.testing.assert_allclose([target.y, target.z], SCENE.target)
    assert mk.marker_problems(MarkerArray(markers=list(scene.values()))) == []


def test_reset_deletes_all_and_restores_the_undeformed_tissue(simulation, ros, spin, call):
    _, client, markers, _ = simulation
    call(client, ExecutePlan.Request(plan=PLAN), 120.0)
    _settle(spin)
    markers.arrays.clear()
    reset = ros.create_client(Trigger, "/simulation_node/reset")
    assert reset.wait_for_service(timeout_sec=30.0)
    res = call(reset, Trigger.Request(), 30.0)
    assert res.success, res.message
    _settle(spin)
    assert markers.arrays, "no markers after reset"
    first = markers.arrays[-1].markers
    assert first[0].action == Marker.DELETEALL
    shown = latest_markers(markers.arrays)
    assert ("needle", 0) not in shown
    sim = level_simulator(SCENE, "balanced")
    got = np.array([[p.y, p.z] for p in shown[("tissue", 0)].points])
    view = sim.display_mesh
    np.testing.assert_allclose(got, view.nodes[view.triangles.reshape(-1)], atol=0.0)
    ros.destroy_client(reset)


def test_plan_from_the_plan_topic_is_executed(simulation, ros, spin):
    _, _, markers, _ = simulation
    core = level_simulator(SCENE, "balanced").simulate(
        CorePlan(-0.003, -0.1, "left", 0.02), frame_every=13
    )
    markers.arrays.clear()
    pub = ros.create_publisher(InsertionPlan, "/test/plan", LATCHED_QOS)
    pub.publish(InsertionPlan(y0=-0.003, theta=-0.1, bevel=InsertionPlan.BEVEL_LEFT, d=0.02))
    deadline = time.monotonic() + 90.0
    last = None
    while time.monotonic() < deadline:
        spin.executor.spin_once(timeout_sec=0.05)
        needle = latest_markers(markers.arrays).get(("needle", 0))
        if needle is not None:
            last = needle.points[-1]
            if np.allclose([last.y, last.z], core.tip_world, atol=1e-12):
                break
    else:
        raise AssertionError(
            f"the plan published on the plan topic was not executed (last needle tip {last}, "
            f"core tip {core.tip_world}, {len(markers.arrays)} arrays)"
        )
    ros.destroy_publisher(pub)


@pytest.mark.parametrize(
    ("plan", "fidelity"),
    [
        (InsertionPlan(y0=float("nan"), theta=0.0, bevel=1, d=0.03), 0),
        (InsertionPlan(y0=0.0, theta=0.0, bevel=7, d=0.03), 0),
        (InsertionPlan(y0=0.0, theta=0.0, bevel=0, d=0.03), 0),  # BEVEL_UNSET is no plan
        (InsertionPlan(y0=0.0, theta=0.0, bevel=1, d=-0.01), 0),
        (InsertionPlan(y0=0.0, theta=0.0, bevel=1, d=0.03), 99),
    ],
)
def test_invalid_plan_is_refused_and_node_keeps_serving(simulation, call, plan, fidelity):
    node, client, _, _ = simulation
    res = call(client, ExecutePlan.Request(plan=plan, fidelity=fidelity), 30.0)
    assert res.status == Status.INVALID_PLAN, res.message
    assert not res.success and res.message
    assert node.alive()


def test_kinematic_execution_follows_the_constant_curvature_arc(simulation, spin, call):
    _, client, markers, _ = simulation
    markers.arrays.clear()
    req = ExecutePlan.Request(plan=PLAN, fidelity=ExecutePlan.Request.FIDELITY_KINEMATIC)
    res = call(client, req, 60.0)
    assert res.success, res.message
    _settle(spin)
    needle = latest_markers(markers.arrays)[("needle", 0)]
    pts = np.array([[p.y, p.z] for p in needle.points])
    # inside the tissue every full cut-step vertex lies on one circle of radius
    # d_cut / (2 sin(theta_d / 2)); fit the circle through three of them
    inside = pts[pts[:, 1] > 0.002]
    a, b, c = inside[0], inside[len(inside) // 2], inside[-3]
    ax, ay, bx, by, cx, cy = *a, *b, *c
    sa, sb, sc = ax**2 + ay**2, bx**2 + by**2, cx**2 + cy**2
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    ux = (sa * (by - cy) + sb * (cy - ay) + sc * (ay - by)) / d
    uy = (sa * (cx - bx) + sb * (ax - cx) + sc * (bx - ax)) / d
    radius = np.hypot(*(inside[:-2] - [ux, uy]).T)  # the last chord may be partial
    n = SCENE.needle
    expected = n.cut_step / (2 * np.sin(n.deflection_angle / 2))
    np.testing.assert_allclose(radius, expected, rtol=1e-6)


@pytest.mark.parametrize(
    ("name", "value", "kind"),
    [
        ("publish_rate", 500.0, ParameterType.PARAMETER_DOUBLE),
        ("time_scale", 0.0, ParameterType.PARAMETER_DOUBLE),
        ("color_by", "rainbow", ParameterType.PARAMETER_STRING),
        ("fidelity", "ultra", ParameterType.PARAMETER_STRING),
    ],
)
def test_simulation_parameters_out_of_range_are_rejected(simulation, ros, call, name, value,
                                                         kind):
    before = _get(ros, call, "simulation_node", name)
    res = _set(ros, call, "simulation_node", name, value, kind)
    assert not res.successful and res.reason
    assert _get(ros, call, "simulation_node", name) == before


def test_displacement_colouring_is_applied(simulation, ros, spin, call):
    _, client, markers, _ = simulation
    res = _set(ros, call, "simulation_node", "color_by", "displacement",
               ParameterType.PARAMETER_STRING)
    assert res.successful, res.reason
    markers.arrays.clear()
    assert call(client, ExecutePlan.Request(plan=PLAN), 120.0).success
    _settle(spin)
    tissue = latest_markers(markers.arrays)[("tissue", 0)]
    colours = np.array([[c.r, c.b] for c in tissue.colors])
    # red grows and blue falls with the displacement: both span (0, 1) and sum to 1
    np.testing.assert_allclose(colours.sum(axis=1), 1.0, atol=1e-6)
    assert colours[:, 0].max() == pytest.approx(1.0, abs=1e-6)
    assert colours[:, 0].min() < 0.05
    _set(ros, call, "simulation_node", "color_by", "tissue", ParameterType.PARAMETER_STRING)


def test_fast_fidelity_executes_on_the_coarse_level_mesh(simulation, spin, call):
    _, client, markers, _ = simulation
    markers.arrays.clear()
    req = ExecutePlan.Request(plan=PLAN, fidelity=ExecutePlan.Request.FIDELITY_FAST)
    res = call(client, req, 120.0)
    assert res.success, res.message
    fast = simulator_for(SCENE, "fast")
    every = int(4.0 / (30.0 * fast.integrator.time_step))
    core = fast.simulate(CorePlan(PLAN.y0, PLAN.theta, "right", PLAN.d), frame_every=every)
    np.testing.assert_allclose([res.tip.y, res.tip.z], core.tip_world, atol=1e-12)
    _settle(spin)
    tissue = latest_markers(markers.arrays)[("tissue", 0)]
    assert len(tissue.points) == 3 * len(fast.display_mesh.triangles)
    assert fast.mesh.n_elements < level_simulator(SCENE, "balanced").mesh.n_elements


def test_marker_traffic_sends_the_mesh_at_most_mesh_rate_times_a_second(
        simulation, ros, spin, call):
    """Needle every frame, the mesh (nearly all the bytes) at <= mesh_rate Hz and at the end."""
    _, client, _, _ = simulation
    arrays: list[tuple[float, int]] = []
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    sub = ros.create_subscription(MarkerArray, "/simulation_node/markers",
                                  lambda raw: arrays.append((time.monotonic(), len(raw))), qos,
                                  raw=True)
    _settle(spin)
    arrays.clear()
    res = call(client, ExecutePlan.Request(plan=PLAN), 120.0)
    assert res.success, res.message
    _settle(spin)
    ros.destroy_subscription(sub)
    sim = level_simulator(SCENE, "balanced")
    full = len(marker_array_bytes(mk.tissue_markers(sim.display_mesh, None)
                                  + mk.needle_markers(np.zeros((40, 2)), np.zeros(2))))
    with_mesh = [n for _, n in arrays if n > full // 2]
    needle_only = [n for _, n in arrays if n <= full // 2]
    mesh_rate = 5.0  # the parameter's default
    assert 1 <= len(with_mesh) <= res.wall_time * mesh_rate + 2
    assert needle_only and max(needle_only) < full / 20
    before = res.frames * full / res.wall_time  # every frame with the mesh
    after = sum(n for _, n in arrays) / res.wall_time
    print(f"\n[markers] {res.frames} frames in {res.wall_time:.2f} s: {before / 1e3:.0f} kB/s "
          f"with the mesh in every frame, {after / 1e3:.0f} kB/s sent")
    assert after < 0.5 * before
