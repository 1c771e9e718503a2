"""planner_node over DDS: service answers match the core, errors have codes, action, params."""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest
from action_msgs.msg import GoalStatus
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from needle_planner_msgs.action import PlanInsertion as PlanInsertionAction
from needle_planner_msgs.msg import InsertionPlan
from needle_planner_msgs.srv import PlanInsertion
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.action import ActionClient

from conftest import SMALL_SCENE, wait_for_service
from needle_planner.core.planning import PlanningProblem, ScenePlanner
from needle_planner.core.scene import load_scene
from needle_planner.nodes import conversions as conv

Codes = PlanInsertion.Response
SCENE = load_scene(SMALL_SCENE)
TARGET = np.asarray(SCENE.target, dtype=float)


@pytest.fixture(scope="module")
def planner(start_node, ros):
    node = start_node("planner_node", scene_file=SMALL_SCENE, max_planning_time=120.0)
    client = ros.create_client(PlanInsertion, "/planner_node/plan_insertion")
    wait_for_service(client, node)
    yield node, client
    ros.destroy_client(client)


def _request(target=TARGET, **fields) -> PlanInsertion.Request:
    req = PlanInsertion.Request()
    req.target = conv.yz_to_point(target)
    for key, value in fields.items():
        setattr(req, key, value)
    return req


def test_service_plan_matches_core_plan_for_the_same_request(planner, call):
    _, client = planner
    res = call(client, _request(), 180.0)
    assert res.error_code == Codes.SUCCESS, res.error_msg
    assert res.feasible

    core = ScenePlanner.from_scene(SCENE, "balanced").plan(
        PlanningProblem.from_scene(SCENE, target=TARGET, max_planning_time=120.0)
    )
    assert core.feasible
    plan = core.plan
    assert res.plan.bevel == conv.bevel_to_msg(plan.bevel)
    np.testing.assert_allclose(
        [res.plan.y0, res.plan.theta, res.plan.d], [plan.y0, plan.theta, plan.d], rtol=1e-9,
        atol=1e-12,
    )
    np.testing.assert_allclose(conv.path_msg_to_array(res.path), core.path, atol=1e-12)
    assert res.tip_error == pytest.approx(core.tip_error, rel=1e-9)
    assert res.min_clearance == pytest.approx(core.min_clearance, rel=1e-9)
    # the answer is self-consistent: the path ends at the tip, tip_error is its distance to the
    # target and within the scene's tolerance, the clearance is kept
    tip = conv.path_msg_to_array(res.path)[-1]
    assert np.hypot(*(tip - TARGET)) == pytest.approx(res.tip_error, rel=1e-6, abs=1e-9)
    assert res.tip_error <= SCENE.tolerances.target
    assert res.min_clearance >= SCENE.tolerances.clearance
    assert res.path.header.frame_id == "tissue"
    assert all(p.pose.position.x == 0.0 for p in res.path.poses)
    # the plan carries what it was planned for and the fidelity that verified it
    assert res.plan.header.frame_id == "tissue"
    assert (res.plan.target.y, res.plan.target.z) == tuple(TARGET)
    assert res.plan.target_tolerance == SCENE.tolerances.target
    assert res.plan.obstacle_clearance == SCENE.tolerances.clearance
    assert len(res.plan.obstacles) == len(SCENE.obstacles)
    np.testing.assert_allclose(conv.polygon_to_array(res.plan.obstacles[0]), SCENE.obstacles[0],
                               atol=1e-7)
    # the level the core verified the plan at (the verification may climb above balanced)
    assert res.plan.fidelity == conv.fidelity_to_msg(core.verified_fidelity)
    assert res.plan.fidelity != InsertionPlan.FIDELITY_DEFAULT
    assert res.planning_time > 0.0 and res.simulations >= 1


def _bow_tie():
    return conv.array_to_polygon(
        np.array([[-0.004, 0.02], [0.004, 0.028], [0.004, 0.02], [-0.004, 0.028]])
    )


def _square_around(point, half=0.002):
    y, z = point
    return conv.array_to_polygon(
        np.array([[y - half, z - half], [y + half, z - half], [y + half, z + half],
                  [y - half, z + half]])
    )


BAD_REQUESTS = {
    "nan_target": (_request(target=[math.nan, 0.03]), Codes.INVALID_REQUEST),
    "outside_tissue": (_request(target=[0.0, 0.2]), Codes.INVALID_TARGET_OUTSIDE_TISSUE),
    "in_obstacle": (
        _request(obstacles=[_square_around(TARGET)]), Codes.INVALID_TARGET_IN_OBSTACLE
    ),
    "self_intersecting_obstacle": (_request(obstacles=[_bow_tie()]), Codes.INVALID_OBSTACLES),
    "inverted_limits": (
        _request(limits=conv.InsertionLimitsMsg(y_min=0.01, y_max=-0.01, theta_min=-0.3,
                                                theta_max=0.3, d_max=0.04)),
        Codes.INVALID_LIMITS,
    ),
    "negative_d_max": (
        _request(limits=conv.InsertionLimitsMsg(y_min=-0.01, y_max=0.01, theta_min=-0.3,
                                                theta_max=0.3, d_max=-0.04)),
        Codes.INVALID_D_MAX,
    ),
    "negative_tolerance": (_request(target_tolerance=-1e-3), Codes.INVALID_TOLERANCE),
    "unknown_fidelity": (_request(fidelity=99), Codes.INVALID_REQUEST),
}


@pytest.mark.parametrize("case", sorted(BAD_REQUESTS))
def test_bad_request_gets_its_error_code(planner, call, case):
    node, client = planner
    request, expected = BAD_REQUESTS[case]
    res = call(client, request, 60.0)
    assert res.error_code == expected, f"{case}: {res.error_code} {res.error_msg}"
    assert res.error_msg
    assert not res.feasible
    assert node.alive()


def test_node_keeps_serving_after_bad_requests(planner, call):
    _, client = planner
    for request, _ in BAD_REQUESTS.values():
        call(client, request, 60.0)
    res = call(client, _request(), 180.0)
    assert res.error_code == Codes.SUCCESS, res.error_msg


def test_explicit_fields_override_scene_defaults(planner, call):
    """A right-only request returns a right bevel; a tighter budget is honoured as TIMEOUT."""
    _, client = planner
    res = call(client, _request(bevel_choice=PlanInsertion.Request.BEVEL_LEFT))
    assert res.plan.bevel == InsertionPlan.BEVEL_LEFT
    assert res.error_code in (Codes.SUCCESS, Codes.INFEASIBLE), res.error_msg
    res = call(client, _request(max_planning_time=1e-6))
    assert res.error_code == Codes.TIMEOUT, res.error_msg


def test_action_reports_feedback_and_honours_cancel(planner, ros, spin, send_goal):
    _, _ = planner
    action = ActionClient(ros, PlanInsertionAction, "/planner_node/plan_insertion_with_feedback")
    assert action.wait_for_server(timeout_sec=30.0)
    feedback = []
    goal = PlanInsertionAction.Goal()
    goal.target = conv.yz_to_point(TARGET)
    goal.method = PlanInsertion.Request.METHOD_PAPER

    # uncancelled: feedback with increasing iterations, then a result
    handle = send_goal(action, goal, feedback_callback=feedback.append)
    assert handle.accepted
    wrapped = spin(handle.get_result_async(), 180.0)
    full = wrapped.result
    assert full.error_code in (Codes.SUCCESS, Codes.INFEASIBLE), full.error_msg
    # SUCCEEDED only for a feasible plan, ABORTED (code in the result) otherwise
    expected = GoalStatus.STATUS_SUCCEEDED if full.feasible else GoalStatus.STATUS_ABORTED
    assert wrapped.status == expected
    iterations = [f.feedback.iteration for f in feedback]
    assert len(iterations) >= 3
    assert iterations == sorted(iterations) and iterations[0] >= 1
    elapsed = [f.feedback.elapsed for f in feedback]
    assert elapsed == sorted(elapsed)
    assert feedback[-1].feedback.simulations <= full.simulations

    # cancelled after the third feedback: CANCELLED with the best plan so far, stopped early
    feedback.clear()
    handle = send_goal(action, goal, feedback_callback=feedback.append)
    deadline = time.monotonic() + 120.0
    while len(feedback) < 3 and time.monotonic() < deadline:
        spin.executor.spin_once(timeout_sec=0.05)
    assert len(feedback) >= 3
    spin(handle.cancel_goal_async(), 30.0)
    wrapped = spin(handle.get_result_async(), 120.0)
    result = wrapped.result
    assert result.error_code == Codes.CANCELLED, result.error_msg
    assert wrapped.status == GoalStatus.STATUS_CANCELED
    assert not result.feasible
    assert result.simulations < full.simulations
    assert result.plan.d > 0.0  # the best plan so far is returned
    action.destroy()


def _set(ros, call, node_name, name, value, kind):
    client = ros.create_client(SetParameters, f"/{node_name}/set_parameters")
    assert client.wait_for_service(timeout_sec=30.0)
    field = {ParameterType.PARAMETER_DOUBLE: "double_value",
             ParameterType.PARAMETER_STRING: "string_value",
             ParameterType.PARAMETER_BOOL: "bool_value"}[kind]
    value_msg = ParameterValue(type=kind, **{field: value})
    req = SetParameters.Request(parameters=[Parameter(name=name, value=value_msg)])
    res = call(client, req, 30.0).results[0]
    ros.destroy_client(client)
    return res


def _get(ros, call, node_name, name):
    client = ros.create_client(GetParameters, f"/{node_name}/get_parameters")
    assert client.wait_for_service(timeout_sec=30.0)
    res = call(client, GetParameters.Request(names=[name]), 30.0)
    ros.destroy_client(client)
    return res.values[0]


@pytest.mark.parametrize(
    ("name", "value", "kind", "words"),
    [
        ("method", "simplex", ParameterType.PARAMETER_STRING, "method"),
        ("fidelity", "ultra", ParameterType.PARAMETER_STRING, "fidelity"),
        ("target_tolerance", 1.0, ParameterType.PARAMETER_DOUBLE, "target_tolerance"),
        ("max_planning_time", -5.0, ParameterType.PARAMETER_DOUBLE, "max_planning_time"),
        ("scene_file", "/tmp/other.yaml", ParameterType.PARAMETER_STRING, "scene_file"),
    ],
)
def test_out_of_range_parameters_are_rejected_with_a_reason(
    planner, ros, call, name, value, kind, words
):
    before = _get(ros, call, "planner_node", name)
    res = _set(ros, call, "planner_node", name, value, kind)
    assert not res.successful
    assert words in res.reason or "read-only" in res.reason or "range" in res.reason, res.reason
    assert _get(ros, call, "planner_node", name) == before


def test_valid_parameter_change_is_applied(planner, ros, call):
    res = _set(ros, call, "planner_node", "max_planning_time", 90.0,
               ParameterType.PARAMETER_DOUBLE)
    assert res.successful, res.reason
    assert _get(ros, call, "planner_node", "max_planning_time").double_value == 90.0


def test_parameter_services_answer_while_a_plan_runs(planner, ros, spin, call, send_goal):
    action = ActionClient(ros, PlanInsertionAction, "/planner_node/plan_insertion_with_feedback")
    assert action.wait_for_server(timeout_sec=30.0)
    goal = PlanInsertionAction.Goal()
    goal.target = conv.yz_to_point(TARGET)
    goal.method = PlanInsertion.Request.METHOD_PAPER
    feedback = []
    handle = send_goal(action, goal, feedback_callback=feedback.append)
    result_future = handle.get_result_async()
    deadline = time.monotonic() + 120.0
    while not feedback and time.monotonic() < deadline:
        spin.executor.spin_once(timeout_sec=0.05)
    assert feedback, "no feedback"
    value = _get(ros, call, "planner_node", "method")
    assert value.string_value == "default"
    assert not result_future.done(), "the plan finished before the parameter answer"
    spin(result_future, 180.0)
    action.destroy()


def test_missing_scene_answers_scene_error(start_node, ros, call):
    node = start_node("planner_node", name="planner_bad_scene",
                      scene_file="/nonexistent/scene.yaml")
    client = ros.create_client(PlanInsertion, "/planner_bad_scene/plan_insertion")
    wait_for_service(client, node)
    for _ in range(2):  # every call, not just the first
        res = call(client, _request(), 30.0)
        assert res.error_code == Codes.SCENE_ERROR
        assert "/nonexistent/scene.yaml" in res.error_msg
        assert "InvalidSceneError" in res.error_msg  # the kind of error, not its detail
    assert "could not be loaded" in node.log()
    ros.destroy_client(client)
    assert node.stop() == 0


def test_requested_fidelity_level_is_the_one_planned_with(planner, call):
    """FIDELITY_KINEMATIC plans on the constant-curvature model: same plan as the core's."""
    _, client = planner
    res = call(client, _request(fidelity=PlanInsertion.Request.FIDELITY_KINEMATIC))
    core = ScenePlanner.from_scene(SCENE, "kinematic").plan(
        PlanningProblem.from_scene(SCENE, target=TARGET, max_planning_time=120.0)
    )
    assert res.error_code == int(core.status), res.error_msg
    np.testing.assert_allclose(
        [res.plan.y0, res.plan.theta, res.plan.d], [core.plan.y0, core.plan.theta, core.plan.d],
        rtol=1e-9, atol=1e-12,
    )


#: a wall across the tissue just in front of the target: no plan can reach it
_WALL = conv.array_to_polygon(
    np.array([[-0.0195, 0.028], [0.0195, 0.028], [0.0195, 0.030], [-0.0195, 0.030]]))


@pytest.mark.parametrize(
    ("fields", "code"),
    [
        ({"max_planning_time": 1e-6}, Codes.TIMEOUT),
        ({"obstacles": [_WALL], "fidelity": PlanInsertion.Request.FIDELITY_KINEMATIC},
         Codes.INFEASIBLE),
        ({"target": conv.yz_to_point([0.0, 0.2])}, Codes.INVALID_TARGET_OUTSIDE_TISSUE),
    ],
)
def test_action_aborts_with_the_code_when_no_feasible_plan(planner, ros, spin, send_goal,
                                                          fields, code):
    action = ActionClient(ros, PlanInsertionAction, "/planner_node/plan_insertion_with_feedback")
    assert action.wait_for_server(timeout_sec=30.0)
    plans = []
    sub = ros.create_subscription(InsertionPlan, "/planner_node/plan", plans.append, 10)
    goal = PlanInsertionAction.Goal()
    goal.target = conv.yz_to_point(TARGET)
    for key, value in fields.items():
        setattr(goal, key, value)
    handle = send_goal(action, goal)
    assert handle.accepted
    wrapped = spin(handle.get_result_async(), 180.0)
    assert wrapped.result.error_code == code, wrapped.result.error_msg
    assert wrapped.status == GoalStatus.STATUS_ABORTED
    assert wrapped.result.error_msg and not wrapped.result.feasible
    spin.executor.spin_once(timeout_sec=0.2)
    assert all(p.obstacles != [_WALL] for p in plans)  # an unfeasible plan is not published
    ros.destroy_subscription(sub)
    action.destroy()


def test_lifecycle_transitions_and_not_ready_until_active(start_node, ros, call):
    """Autostart false: NOT_READY at once until configured and activated; transitions work."""
    node = start_node("planner_node", name="planner_managed", scene_file=SMALL_SCENE,
                      fidelity="kinematic", autostart=False)
    client = ros.create_client(PlanInsertion, "/planner_managed/plan_insertion")
    wait_for_service(client, node)
    change = ros.create_client(ChangeState, "/planner_managed/change_state")
    get = ros.create_client(GetState, "/planner_managed/get_state")
    assert change.wait_for_service(timeout_sec=30.0) and get.wait_for_service(timeout_sec=30.0)

    def state() -> int:
        return call(get, GetState.Request(), 30.0).current_state.id

    def go(transition: int) -> None:
        req = ChangeState.Request(transition=Transition(id=transition))
        assert call(change, req, 120.0).success

    def answer() -> tuple[int, float]:
        t0 = time.monotonic()
        res = call(client, _request(), 60.0)
        return res.error_code, time.monotonic() - t0

    assert state() == State.PRIMARY_STATE_UNCONFIGURED
    # the first exchange of a new client is discovery as well: the middleware may drop an
    # immediate reply to it (conftest.DROPPED_REPLY) and the call is sent again 1 s later
    # (1.26 s once, in a clean-clone run); the refusal's own speed is timed on the calls after it
    assert answer()[0] == Codes.NOT_READY
    for _ in range(3):
        code, latency = answer()
        assert code == Codes.NOT_READY and latency < 0.5
    go(Transition.TRANSITION_CONFIGURE)  # loads the scene, warms the planner up
    assert state() == State.PRIMARY_STATE_INACTIVE
    assert answer()[0] == Codes.NOT_READY
    go(Transition.TRANSITION_ACTIVATE)
    assert state() == State.PRIMARY_STATE_ACTIVE
    assert answer()[0] == Codes.SUCCESS
    go(Transition.TRANSITION_DEACTIVATE)
    assert state() == State.PRIMARY_STATE_INACTIVE and answer()[0] == Codes.NOT_READY
    go(Transition.TRANSITION_CLEANUP)
    assert state() == State.PRIMARY_STATE_UNCONFIGURED and answer()[0] == Codes.NOT_READY
    go(Transition.TRANSITION_CONFIGURE)
    go(Transition.TRANSITION_ACTIVATE)
    assert answer()[0] == Codes.SUCCESS  # configured again from scratch
    for c in (client, change, get):
        ros.destroy_client(c)
    assert node.stop() == 0, node.log()


def test_sigusr1_prints_every_threads_stack_and_the_node_runs_on(start_node, ros, call):
    """``kill -USR1`` shows what a node is doing (its threads' stacks) without stopping it."""
    node = start_node("planner_node", name="planner_stacks", scene_file=SMALL_SCENE,
                      fidelity="kinematic")
    client = ros.create_client(PlanInsertion, "/planner_stacks/plan_insertion")
    wait_for_service(client, node)
    node.proc.send_signal(signal.SIGUSR1)
    deadline = time.monotonic() + 10.0  # the main thread's stack is printed last
    while "in run_node" not in node.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    log = node.log()
    assert log.count("(most recent call first)") >= 2, log  # the executor's threads and more
    assert "runner.py" in log and "in run_node" in log, log  # the main thread, spinning
    assert node.alive()
    assert call(client, _request(), 60.0).error_code == Codes.SUCCESS  # still serving
    ros.destroy_client(client)
    assert node.stop() == 0, node.log()


def test_a_crashing_node_leaves_every_threads_stack_in_its_log(start_node, ros):
    """A fatal signal (a crash in native code) prints the threads' stacks, then it dies."""
    node = start_node("planner_node", name="planner_crash", scene_file=SMALL_SCENE,
                      fidelity="kinematic")
    client = ros.create_client(PlanInsertion, "/planner_crash/plan_insertion")
    wait_for_service(client, node)
    ros.destroy_client(client)
    node.proc.send_signal(signal.SIGSEGV)
    assert node.proc.wait(timeout=30.0) == -signal.SIGSEGV
    log = node.log()
    assert "Fatal Python error: Segmentation fault" in log, log
    assert log.count("(most recent call first)") >= 2 and "in run_node" in log, log


def test_autostart_node_is_active_when_its_service_answers(planner, ros, call):
    get = ros.create_client(GetState, "/planner_node/get_state")
    assert get.wait_for_service(timeout_sec=30.0)
    res = call(get, GetState.Request(), 30.0)
    assert res.current_state.id == State.PRIMARY_STATE_ACTIVE
    ros.destroy_client(get)
