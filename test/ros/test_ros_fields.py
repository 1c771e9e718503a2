"""The interfaces' new fields (issues 13, 15, 16): conversions both ways, NaN kept, refusals.

Conversions first (no node): bevel flips in ``InsertionPlan``, the verification and
success-probability fields of ``PlanInsertion``, the request's precisions, flips and robust
fields. Then a few calls over DDS on the small scene at kinematic fidelity (cheap): the
planner node's new fields equal the core's, a ``max_bevel_flips`` of 0 gives the plan of a
request without it, a robust request answers with its probability, and the simulation node
refuses a bad flip list by name and executes a flipped plan as the core does; a robust
action goal reports its sample batches and can be cancelled.
"""

from __future__ import annotations

import math
import time
from dataclasses import fields, replace

import numpy as np
import pytest
from action_msgs.msg import GoalStatus
from needle_planner_msgs.action import PlanInsertion as PlanAction
from needle_planner_msgs.msg import InsertionPlan as PlanMsg
from needle_planner_msgs.srv import ExecutePlan, PlanInsertion
from rclpy.action import ActionClient
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from conftest import SCENES, SMALL_SCENE, wait_for_service
from needle_planner.analysis import uncertainty
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import (
    PlanningProblem,
    PlanStatus,
    ScenePlanner,
    status_for_error,
    validate_problem,
)
from needle_planner.core.scene import load_scene, save_scene, scene_from_dict, scene_to_dict
from needle_planner.nodes import conversions as conv
from needle_planner.nodes import markers as mk
from needle_planner.nodes.plan_requests import fill_robust_response

Req, Res = PlanInsertion.Request, PlanInsertion.Response
SCENE = load_scene(SMALL_SCENE)
TARGET = np.asarray(SCENE.target, dtype=float)
DEFAULTS = conv.NodeDefaults("kinematic", "default", 0.0, 0.0)
FLIPPED = InsertionPlan(0.001, 0.1, "left", 0.04, (0.01, 0.025))


def _req(**fields) -> Req:
    req = Req()
    req.target = conv.yz_to_point(TARGET)
    for k, v in fields.items():
        setattr(req, k, v)
    return req


def _wire(msg):
    """The message after a trip through the middleware's serialization."""
    return deserialize_message(serialize_message(msg), type(msg))


@pytest.fixture(scope="module")
def kinematic_result():
    planner = ScenePlanner.from_scene(SCENE, "kinematic")
    return planner.plan(planner.problem())


# ---------------------------------------------------------------------------------------------
# bevel flips in the plan message
# ---------------------------------------------------------------------------------------------
def test_flip_depths_round_trip_and_an_unflipped_plan_is_unchanged():
    msg = _wire(conv.plan_to_msg(FLIPPED))
    assert list(msg.flip_depths) == [0.01, 0.025]
    assert conv.plan_from_msg(msg) == FLIPPED
    plain = InsertionPlan(0.001, 0.1, "right", 0.04)
    msg = _wire(conv.plan_to_msg(plain))
    assert len(msg.flip_depths) == 0 and conv.plan_from_msg(msg) == plain
    assert conv.plan_from_msg(msg).flip_depths == ()


@pytest.mark.parametrize(("flips", "key"), [
    ([0.03, 0.02], "plan.flip_depths[1]"),  # unsorted
    ([0.02, 0.02], "plan.flip_depths[1]"),  # not strictly increasing
    ([0.0], "plan.flip_depths[0]"),  # outside (0, d)
    ([0.01, 0.04], "plan.flip_depths[1]"),  # at d
    ([math.nan], "plan.flip_depths[0]"),
    ([0.01, math.inf], "plan.flip_depths[1]"),
])
def test_bad_flip_lists_are_refused_naming_the_entry(flips, key):
    msg = conv.plan_to_msg(InsertionPlan(0.001, 0.1, "left", 0.04))
    msg.flip_depths = flips
    with pytest.raises(InvalidRequestError) as info:
        conv.plan_from_msg(_wire(msg))
    assert info.value.key_path == key
    assert status_for_error(info.value) is PlanStatus.INVALID_REQUEST


# ---------------------------------------------------------------------------------------------
# request fields
# ---------------------------------------------------------------------------------------------
def test_action_goal_and_result_have_the_services_fields_and_constants():
    assert PlanAction.Goal.get_fields_and_field_types() == Req.get_fields_and_field_types()
    assert PlanAction.Result.get_fields_and_field_types() == Res.get_fields_and_field_types()
    for ours, theirs in ((PlanAction.Goal, Req), (PlanAction.Result, Res)):
        names = {n for n in dir(theirs) if n.isupper()}
        assert names == {n for n in dir(ours) if n.isupper()}
        assert all(getattr(ours, n) == getattr(theirs, n) for n in names)


def test_precisions_zero_means_the_cores_default_else_kept():
    p = conv.request_to_plan_request(_req(), SCENE, DEFAULTS).problem
    assert (p.y0_precision, p.theta_precision) == (PlanningProblem.y0_precision,
                                                   PlanningProblem.theta_precision)
    p = conv.request_to_plan_request(_req(y0_precision=2e-4, theta_precision=3e-3), SCENE,
                                     DEFAULTS).problem
    assert (p.y0_precision, p.theta_precision) == (2e-4, 3e-3)


@pytest.mark.parametrize(("fields", "key"), [
    ({"y0_precision": -1e-4}, "request.y0_precision"),
    ({"theta_precision": math.nan}, "request.theta_precision"),
    ({"min_success_probability": 1.0}, "request.min_success_probability"),
    ({"min_success_probability": -0.5}, "request.min_success_probability"),
    ({"min_success_probability": math.nan}, "request.min_success_probability"),
    ({"min_success_probability": 0.9, "bevel_choice": Req.BEVEL_LEFT}, "request.bevel_choice"),
    ({"min_success_probability": 0.9, "max_bevel_flips": 2}, "request.max_bevel_flips"),
    ({"min_success_probability": 0.9, "method": Req.METHOD_PAPER}, "request.method"),
])
def test_bad_new_request_fields_are_refused_by_name(fields, key):
    with pytest.raises(InvalidRequestError) as info:
        conv.request_to_plan_request(_req(**fields), SCENE, DEFAULTS)
    assert info.value.key_path == key
    assert status_for_error(info.value) is PlanStatus.INVALID_REQUEST


@pytest.mark.parametrize(("asked", "node", "planned"), [
    (0, 0, 0), (0, 3, 3), (2, 3, 2), (Req.BEVEL_FLIPS_NONE, 3, 0), (-7, 3, 0),
])
def test_max_bevel_flips_zero_means_the_nodes(asked, node, planned):
    defaults = replace(DEFAULTS, max_bevel_flips=node)
    p = conv.request_to_plan_request(_req(max_bevel_flips=asked), SCENE, defaults).problem
    assert p.max_bevel_flips == planned


def test_more_flips_than_the_core_allows_is_the_cores_invalid_request():
    p = conv.request_to_plan_request(_req(max_bevel_flips=11), SCENE, DEFAULTS).problem
    status, message = validate_problem(p, SCENE.tissue.boundary)
    assert status is PlanStatus.INVALID_REQUEST and "max_bevel_flips" in message


def test_a_request_without_the_new_fields_asks_the_core_what_it_asked_before():
    r = conv.request_to_plan_request(_req(), SCENE, DEFAULTS)
    before = PlanningProblem.from_scene(SCENE, target=TARGET, max_planning_time=math.inf)
    for f in fields(PlanningProblem):
        mine, theirs = getattr(r.problem, f.name), getattr(before, f.name)
        if f.name in ("target", "obstacles"):
            assert all(np.array_equal(a, b) for a, b in zip(
                np.atleast_1d(mine) if f.name == "target" else mine,
                np.atleast_1d(theirs) if f.name == "target" else theirs, strict=True))
        else:
            assert mine == theirs, f.name
    assert r.min_success_probability == 0.0 and r.scheduler_address is None


def test_robust_request_fields_and_their_node_defaults():
    node = replace(DEFAULTS, uncertainty_samples=250, scheduler_address="tcp://a:8786")
    r = conv.request_to_plan_request(_req(min_success_probability=0.9), SCENE, node)
    assert (r.min_success_probability, r.uncertainty_samples) == (0.9, 250)
    assert r.scheduler_address == "tcp://a:8786"
    r = conv.request_to_plan_request(
        _req(min_success_probability=0.5, uncertainty_samples=40), SCENE, node)
    assert (r.uncertainty_samples, r.scheduler_address) == (40, "tcp://a:8786")
    assert "scheduler_address" not in PlanInsertion.Request.get_fields_and_field_types()


# ---------------------------------------------------------------------------------------------
# response fields
# ---------------------------------------------------------------------------------------------
def test_verification_fields_are_the_cores(kinematic_result):
    result = kinematic_result
    assert result.feasible and result.robust is not None
    res = _wire(conv.fill_plan_response(Res(), result, conv.request_to_plan_request(
        _req(), SCENE, DEFAULTS), "kinematic"))
    assert res.tip_error_bound == result.tip_error_bound == 0.0  # kinematic: exact
    assert res.clearance_bound == result.clearance_bound
    assert res.verified_fidelity == result.verified_fidelity == "kinematic"
    assert res.robust == result.robust
    assert conv.robust_check_from_msg(res.robust_check) is result.robust
    assert res.worst_perturbed_tip_error == result.worst_perturbed_tip_error
    assert res.corner_simulations == result.corner_simulations == 4
    assert math.isnan(res.success_probability) and res.success_samples == 0
    assert len(res.plan.flip_depths) == 0


@pytest.mark.parametrize(("robust", "code"), [
    (None, Res.ROBUST_NOT_CHECKED), (True, Res.ROBUST_YES), (False, Res.ROBUST_NO),
])
def test_nan_and_not_checked_travel_as_such(kinematic_result, robust, code):
    result = replace(kinematic_result, tip_error_bound=math.nan, clearance_bound=math.nan,
                     robust=robust, worst_perturbed_tip_error=math.nan)
    prepared = conv.request_to_plan_request(_req(), SCENE, DEFAULTS)
    res = _wire(conv.fill_plan_response(Res(), result, prepared, "kinematic"))
    assert math.isnan(res.tip_error_bound) and math.isnan(res.clearance_bound)
    assert math.isnan(res.worst_perturbed_tip_error)
    assert res.robust_check == code and res.robust is (robust is True)
    assert conv.robust_check_from_msg(res.robust_check) is robust


def test_an_unplanned_request_has_no_verification_and_no_probability():
    res = _wire(conv.fill_error_response(Res(), Res.INVALID_REQUEST, "bad"))
    for name in ("tip_error_bound", "clearance_bound", "worst_perturbed_tip_error",
                 "success_probability", "success_probability_low",
                 "success_probability_high"):
        assert math.isnan(getattr(res, name)), name
    assert res.robust_check == Res.ROBUST_NOT_CHECKED and not res.robust
    assert res.verified_fidelity == "" and res.corner_simulations == res.success_samples == 0


def _uncertain_scene():
    d = scene_to_dict(SCENE)
    d["uncertainty"] = {"entry": {"theta": {"distribution": "normal", "std": 0.02}}}
    return scene_from_dict(d, source="small_square+uncertainty")


def test_success_fields_are_the_estimate_and_a_robust_response_carries_them():
    scene = _uncertain_scene()
    res = uncertainty.plan_robust(scene, 0.6, samples=48, fidelity_name="kinematic")
    assert res.estimate is not None and res.estimate.samples == 48
    planner = ScenePlanner.from_scene(scene, "kinematic")
    rung = next(c for c in res.candidates if c.plan == res.plan)
    prepared = conv.request_to_plan_request(_req(min_success_probability=0.6), scene, DEFAULTS)
    tightened = replace(prepared.problem,
                        target_tolerance=rung.target_factor * prepared.problem.target_tolerance,
                        obstacle_clearance=prepared.problem.obstacle_clearance
                        + rung.clearance_margin)
    verified = planner.plan(tightened)
    assert verified.plan == res.plan  # the rung planned again gives the same plan
    msg = _wire(fill_robust_response(Res(), res, (verified, "kinematic"), prepared, None))
    assert msg.success_probability == res.estimate.probability
    assert (msg.success_probability_low, msg.success_probability_high) == res.estimate.interval
    assert msg.success_probability_low <= msg.success_probability <= msg.success_probability_high
    assert msg.success_samples == 48 and msg.error_code == int(res.status)
    assert msg.feasible == (res.status is PlanStatus.SUCCESS and verified.feasible)
    assert msg.tip_error == pytest.approx(verified.tip_error, rel=1e-12)
    assert conv.plan_from_msg(msg.plan) == res.plan


# ---------------------------------------------------------------------------------------------
# the bevel side in RViz
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bevel", ["left", "right"])
def test_bevel_arrow_points_where_the_needle_turns(bevel):
    sim = KinematicSimulator.from_scene(SCENE)
    path = np.asarray(sim.simulate_path(0.0, 0.0, bevel, 0.03).path)
    arrow = mk.needle_markers(path, path[-1], bevel)[-1]
    assert (arrow.ns, arrow.type) == ("bevel", Marker.ARROW)
    start, end = arrow.points
    np.testing.assert_allclose(start, path[-1], atol=0)
    direction = (end - start) / mk.BEVEL_ARROW_LENGTH
    tangent = (path[-1] - path[-2]) / np.hypot(*(path[-1] - path[-2]))
    assert np.hypot(*direction) == pytest.approx(1.0, abs=1e-12)
    assert abs(direction @ tangent) < 1e-12  # a normal of the tip
    bend = path[-1] - 2 * path[-2] + path[-3]  # the path's curvature vector (discrete)
    assert direction @ bend > 0.9 * np.hypot(*bend)
    assert mk.marker_problems(mk.marker_array(mk.needle_markers(path, path[-1], bevel))) == []
    assert len(mk.needle_markers(path, path[-1])) == 2  # no bevel given: no arrow


def test_the_bevel_shown_switches_at_each_flip():
    assert [FLIPPED.bevel_at(s) for s in (0.0, 0.0099, 0.01, 0.02, 0.025, 0.04)] == [
        "left", "left", "right", "right", "left", "left"]


# ---------------------------------------------------------------------------------------------
# over DDS
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def planner(start_node, ros):
    node = start_node("planner_node", name="fields_planner", scene_file=SMALL_SCENE,
                      fidelity="kinematic", max_planning_time=0.0)
    client = ros.create_client(PlanInsertion, "/fields_planner/plan_insertion")
    wait_for_service(client, node)
    yield client
    ros.destroy_client(client)


def test_node_response_fields_are_the_cores(planner, call, kinematic_result):
    res = call(planner, _req(), 120.0)
    core = kinematic_result
    assert res.error_code == Res.SUCCESS, res.error_msg
    assert conv.plan_from_msg(res.plan) == core.plan
    assert res.tip_error_bound == core.tip_error_bound == 0.0
    assert res.verified_fidelity == "kinematic" and res.plan.fidelity == PlanMsg.FIDELITY_KINEMATIC
    assert conv.robust_check_from_msg(res.robust_check) is core.robust
    assert res.worst_perturbed_tip_error == pytest.approx(core.worst_perturbed_tip_error,
                                                          rel=1e-12)
    assert res.corner_simulations == core.corner_simulations
    assert math.isnan(res.success_probability) and res.success_samples == 0
    # max_bevel_flips = 0 (and the explicit none) plan exactly what a request without it did
    for flips in (0, Req.BEVEL_FLIPS_NONE):
        again = call(planner, _req(max_bevel_flips=flips), 120.0)
        assert conv.plan_from_msg(again.plan) == core.plan
        assert again.tip_error == res.tip_error and again.min_clearance == res.min_clearance


def test_node_refuses_bad_new_fields_by_name(planner, call):
    res = call(planner, _req(y0_precision=-1.0), 60.0)
    assert res.error_code == Res.INVALID_REQUEST and "request.y0_precision" in res.error_msg
    res = call(planner, _req(max_bevel_flips=11), 60.0)
    assert res.error_code == Res.INVALID_REQUEST and "max_bevel_flips" in res.error_msg


def test_node_robust_request_on_a_deterministic_scene(planner, call):
    # the small scene has no uncertainty: block, so one simulation decides (P is 0 or 1)
    res = call(planner, _req(min_success_probability=0.5, uncertainty_samples=8), 300.0)
    assert res.success_samples == 1 and res.success_probability in (0.0, 1.0)
    assert res.error_code == (Res.SUCCESS if res.success_probability >= 0.5 else Res.INFEASIBLE)
    assert res.feasible == (res.error_code == Res.SUCCESS and res.tip_error <= 2.5e-3)
    assert res.verified_fidelity == "kinematic"


@pytest.fixture(scope="module")
def simulation(start_node, ros):
    node = start_node("simulation_node", name="fields_sim", scene_file=SMALL_SCENE,
                      fidelity="kinematic", plan_topic="''", time_scale=1.0)
    client = ros.create_client(ExecutePlan, "/fields_sim/execute_plan")
    wait_for_service(client, node)
    yield client
    ros.destroy_client(client)


def test_simulation_node_refuses_a_bad_flip_list_and_plays_a_good_one(simulation, call):
    bad = conv.plan_to_msg(InsertionPlan(0.0, 0.05, "left", 0.04))
    bad.flip_depths = [0.03, 0.02]
    res = call(simulation, ExecutePlan.Request(plan=bad), 60.0)
    assert res.status == ExecutePlan.Response.INVALID_PLAN and not res.success
    assert "plan.flip_depths[1]" in res.message
    plan = InsertionPlan(0.0, 0.05, "left", 0.04, (0.015, 0.03))
    res = call(simulation, ExecutePlan.Request(plan=conv.plan_to_msg(plan)), 120.0)
    assert res.status == ExecutePlan.Response.SUCCESS, res.message
    core = KinematicSimulator.from_scene(SCENE).simulate(plan)
    np.testing.assert_allclose(conv.point_to_yz(res.tip), core.tip_world, rtol=0, atol=1e-12)
    unflipped = KinematicSimulator.from_scene(SCENE).simulate(replace(plan, flip_depths=()))
    assert np.hypot(*(core.tip_world - unflipped.tip_world)) > 1e-3  # the flips were played


def test_rviz_bevel_arrow_follows_the_flips(simulation, call, ros, spin):
    arrays = []
    sub = ros.create_subscription(MarkerArray, "/fields_sim/markers", arrays.append, 100)
    plan = InsertionPlan(0.0, 0.05, "left", 0.04, (0.015, 0.03))
    res = call(simulation, ExecutePlan.Request(plan=conv.plan_to_msg(plan)), 120.0)
    assert res.status == ExecutePlan.Response.SUCCESS, res.message
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        spin.executor.spin_once(timeout_sec=0.05)
    ros.destroy_subscription(sub)
    colours = []
    for array in arrays:
        by_ns = {m.ns: m for m in array.markers}
        if "bevel" not in by_ns:
            continue
        arrow, needle = by_ns["bevel"], by_ns["needle"]
        a = np.array([[p.y, p.z] for p in arrow.points])
        n = np.array([[p.y, p.z] for p in needle.points[-2:]])
        tangent = (n[1] - n[0]) / np.hypot(*(n[1] - n[0]))
        assert abs((a[1] - a[0]) @ tangent) < 1e-9  # a normal at the tip
        colours.append((arrow.color.r, arrow.color.g, arrow.color.b, arrow.color.a))
    left, right = (pytest.approx(mk.BEVEL_COLORS[b], abs=1e-6) for b in ("left", "right"))
    assert len(colours) >= 3, f"{len(arrays)} arrays"
    assert all(c == left or c == right for c in colours)
    assert colours[-1] == left  # bevel_at(d): left again after two flips
    assert any(c == right for c in colours)  # the middle segment, 15 mm (~9 frames)


@pytest.fixture(scope="module")
def robust_action(start_node, ros, tmp_path_factory):
    path = tmp_path_factory.mktemp("uncertain") / "small_uncertain.yaml"
    save_scene(_uncertain_scene(), path)
    node = start_node("planner_node", name="fields_robust", scene_file=path,
                      fidelity="kinematic", max_planning_time=0.0)
    action = ActionClient(ros, PlanAction, "/fields_robust/plan_insertion_with_feedback")
    deadline = time.monotonic() + 120.0
    while not action.wait_for_server(timeout_sec=0.5):
        assert node.alive() and time.monotonic() < deadline, node.log()
    yield action
    action.destroy()


def _robust_goal(samples: int) -> PlanAction.Goal:
    goal = PlanAction.Goal()
    goal.target = conv.yz_to_point(TARGET)
    goal.min_success_probability, goal.uncertainty_samples = 0.6, samples
    return goal


def test_robust_goal_reports_sample_batches_and_the_cores_probability(robust_action, spin,
                                                                     send_goal):
    feedback = []
    handle = send_goal(robust_action, _robust_goal(64),
                       feedback_callback=lambda f: feedback.append(f.feedback))
    assert handle.accepted
    wrapped = spin(handle.get_result_async(), 300.0)
    result = wrapped.result
    core = uncertainty.plan_robust(_uncertain_scene(), 0.6, samples=64,
                                   fidelity_name="kinematic")
    assert result.error_code == int(core.status), result.error_msg
    assert result.success_probability == core.success_probability
    assert result.success_samples == 64
    assert conv.plan_from_msg(result.plan) == core.plan
    assert wrapped.status == (GoalStatus.STATUS_SUCCEEDED if result.error_code == Res.SUCCESS
                              else GoalStatus.STATUS_ABORTED)
    batches = [f for f in feedback if f.phase in ("screen", "confirm")]
    assert {f.phase for f in batches} == {"screen", "confirm"}  # 32 screen, 64 confirm
    assert all(0 < f.samples_done <= f.samples_total for f in batches)
    assert max(f.samples_total for f in batches if f.phase == "confirm") == 64


def test_cancelled_robust_goal_ends_cancelled(robust_action, spin, send_goal):
    feedback = []
    handle = send_goal(robust_action, _robust_goal(20000),
                       feedback_callback=lambda f: feedback.append(f.feedback))
    deadline = time.monotonic() + 120.0
    while not any(f.phase == "screen" for f in feedback) and time.monotonic() < deadline:
        spin.executor.spin_once(timeout_sec=0.05)
    assert feedback, "no feedback before the deadline"
    spin(handle.cancel_goal_async(), 30.0)
    wrapped = spin(handle.get_result_async(), 120.0)
    assert wrapped.status == GoalStatus.STATUS_CANCELED
    assert wrapped.result.error_code == Res.CANCELLED and not wrapped.result.feasible


#: test_flip_planning's S-curve as a scene: no single arc is feasible, two flips are
S_CURVE_FILE = SCENES / "s_curve.yaml"


@pytest.fixture(scope="module")
def flip_planner(start_node, ros):
    path = S_CURVE_FILE
    node = start_node("planner_node", name="fields_flips", scene_file=path,
                      fidelity="kinematic", max_planning_time=0.0, max_bevel_flips=2)
    client = ros.create_client(PlanInsertion, "/fields_flips/plan_insertion")
    wait_for_service(client, node)
    yield client, load_scene(path)
    ros.destroy_client(client)


def test_node_flip_plan_is_the_cores_and_the_parameter_is_the_default(flip_planner, call):
    client, scene = flip_planner
    target = np.asarray(scene.target, dtype=float)
    req = Req(target=conv.yz_to_point(target))  # max_bevel_flips 0: the node's 2
    res = call(client, req, 120.0)
    planner = ScenePlanner.from_scene(scene, "kinematic")
    core = planner.plan(planner.problem(max_bevel_flips=2))
    assert core.feasible and core.plan.flips >= 1
    assert res.error_code == Res.SUCCESS, res.error_msg
    assert list(res.plan.flip_depths) == list(core.plan.flip_depths)
    assert conv.plan_from_msg(res.plan) == core.plan
    assert res.tip_error == pytest.approx(core.tip_error, rel=1e-12)
    req.max_bevel_flips = Req.BEVEL_FLIPS_NONE  # a fixed bevel cannot reach it
    res = call(client, req, 120.0)
    assert res.error_code == Res.INFEASIBLE and len(res.plan.flip_depths) == 0
