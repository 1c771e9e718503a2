"""ROS clients misbehaving (issue 18): bursts, queued plans, cancel races, concurrent executions.

Each case asserts the answer (every request answered, with a consistent outcome), the time it
may take and the node's resident memory (``VmRSS``). Plans use the kinematic fidelity and
small budgets where the physics is not the point, so the file runs in well under a minute of
planning.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import pytest
import rclpy
from action_msgs.msg import GoalStatus
from needle_planner_msgs.action import PlanInsertion as PlanAction
from needle_planner_msgs.msg import InsertionPlan
from needle_planner_msgs.srv import ExecutePlan, PlanInsertion
from rcl_interfaces.srv import GetParameters
from rclpy.action import ActionClient
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from test_stress import rss_kib

from conftest import SMALL_SCENE, first_exchange, wait_for_service
from needle_planner.core.scene import load_scene
from needle_planner.nodes import conversions as conv

Req = PlanInsertion.Request
R = PlanInsertion.Response
SCENE = load_scene(SMALL_SCENE)
TARGET = np.asarray(SCENE.target, dtype=float)
DEEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
#: a refusal or a parameter answer while plans are queued must come within this [s]
PROMPT_S = 0.5
#: growth of the node's RSS over a burst it may show [KiB]
RSS_GROWTH_KIB = 100 * 1024


@pytest.fixture(scope="module")
def client_node(ros):
    """A client node spun in a background thread (futures complete on their own)."""
    node = rclpy.create_node("load_client")
    executor = MultiThreadedExecutor(num_threads=4)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield node
    executor.shutdown(timeout_sec=5.0)
    node.destroy_node()


@pytest.fixture(scope="module")
def planner(start_node, client_node):
    node = start_node("planner_node", name="planner_load", scene_file=SMALL_SCENE,
                      fidelity="kinematic", max_planning_time=10.0)
    service = client_node.create_client(PlanInsertion, "/planner_load/plan_insertion",
                                        qos_profile=DEEP)
    wait_for_service(service, node)
    action = ActionClient(client_node, PlanAction, "/planner_load/plan_insertion_with_feedback",
                          goal_service_qos_profile=DEEP, result_service_qos_profile=DEEP,
                          cancel_service_qos_profile=DEEP)
    assert action.wait_for_server(timeout_sec=30.0)
    # one answered refusal per endpoint before the figures count (discovery, see conftest)
    first_exchange(lambda: service.call_async(Req(target=conv.yz_to_point([math.nan, 0.03]))),
                   node)
    first_exchange(lambda: action.send_goal_async(goal_for([math.nan, 0.03])), node)
    plans: list[Any] = []
    sub = client_node.create_subscription(InsertionPlan, "/planner_load/plan", plans.append,
                                          DEEP)
    yield node, service, action, plans
    client_node.destroy_subscription(sub)
    action.destroy()


def wait(future: Any, timeout: float) -> Any:
    """The future's result (the client executor completes it); fails after ``timeout`` s."""
    done = threading.Event()
    future.add_done_callback(lambda _f: done.set())
    assert done.wait(timeout), f"no answer within {timeout} s"
    return future.result()


def goal_for(target: np.ndarray, **fields: Any) -> Any:
    goal = PlanAction.Goal()
    goal.target = conv.yz_to_point(target)
    for key, value in fields.items():
        setattr(goal, key, value)
    return goal


def targets(n: int, seed: int) -> np.ndarray:
    """``n`` distinct reachable targets in free tissue (so a published plan names its goal)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        t = np.array([rng.uniform(-0.006, 0.008), rng.uniform(0.025, 0.04)])
        if not (-0.003 <= t[0] <= 0.005 and 0.013 <= t[1] <= 0.022):
            out.append(t)
    return np.array(out)


def test_a_burst_of_100_goals_is_all_answered(planner):
    node, _, action, _ = planner
    rss0 = rss_kib(node.proc.pid)
    goals = [goal_for(t, max_planning_time=1.0) for t in targets(50, 1)]
    goals += [goal_for([math.nan, 0.03]) for _ in range(50)]  # refused at once
    t0 = time.monotonic()
    handles = [action.send_goal_async(g) for g in goals]
    handles = [wait(h, 60.0) for h in handles]
    assert all(h.accepted for h in handles)
    pending = [h.get_result_async() for h in handles]  # asked at once, as a client should
    results = [wait(p, 120.0) for p in pending]
    elapsed = time.monotonic() - t0
    for r in results[:50]:
        assert r.result.error_code in (R.SUCCESS, R.INFEASIBLE, R.TIMEOUT), r.result.error_msg
        ok = r.result.error_code == R.SUCCESS
        assert r.status == (GoalStatus.STATUS_SUCCEEDED if ok else GoalStatus.STATUS_ABORTED)
    for r in results[50:]:
        assert r.result.error_code == R.INVALID_REQUEST
        assert r.status == GoalStatus.STATUS_ABORTED
    assert elapsed < 120.0
    growth = rss_kib(node.proc.pid) - rss0
    print(f"\n[burst] 100 goals answered in {elapsed:.1f} s, RSS growth {growth} KiB")
    assert growth < RSS_GROWTH_KIB


def test_parameters_and_refusals_answer_at_once_while_plans_are_queued(planner, client_node):
    node, service, action, _ = planner
    params = client_node.create_client(GetParameters, "/planner_load/get_parameters")
    assert params.wait_for_service(timeout_sec=10.0)
    # one answered request on the new client first (discovery drops replies, see conftest)
    first_exchange(lambda: params.call_async(GetParameters.Request(names=["fidelity"])), node)
    # thirty plans queued (the first planning, the rest waiting on the planning thread)
    goals = [goal_for(t, max_planning_time=2.0) for t in targets(30, 2)]
    handles = [wait(action.send_goal_async(g), 30.0) for g in goals]
    pending = [h.get_result_async() for h in handles]
    latencies = {}
    t0 = time.monotonic()
    values = wait(params.call_async(GetParameters.Request(names=["fidelity"])), 10.0).values
    latencies["get_parameters"] = time.monotonic() - t0
    assert values[0].string_value == "kinematic"
    t0 = time.monotonic()
    bad = PlanInsertion.Request(target=conv.yz_to_point([0.0, 0.2]))
    res = wait(service.call_async(bad), 10.0)
    latencies["malformed service request"] = time.monotonic() - t0
    assert res.error_code == R.INVALID_TARGET_OUTSIDE_TISSUE
    t0 = time.monotonic()
    handle = wait(action.send_goal_async(goal_for([math.nan, 0.03])), 10.0)
    result = wait(handle.get_result_async(), 10.0)
    latencies["malformed goal"] = time.monotonic() - t0
    assert result.result.error_code == R.INVALID_REQUEST
    assert result.status == GoalStatus.STATUS_ABORTED
    print(f"\n[queued plans] latencies [s]: {latencies}")
    assert all(v < PROMPT_S for v in latencies.values()), latencies
    assert sum(not p.done() for p in pending) >= 10  # measured while plans were queued
    # cancelled, the queued goals end at once and the running one at its next iteration
    t0 = time.monotonic()
    for h in handles:
        h.cancel_goal_async()
    ends = [wait(p, 60.0) for p in pending]
    cancelled_in = time.monotonic() - t0
    states = [e.status for e in ends]
    print(f"[queued plans] {states.count(GoalStatus.STATUS_CANCELED)} of 30 goals cancelled, "
          f"all ended {cancelled_in:.2f} s after the cancels")
    assert states.count(GoalStatus.STATUS_CANCELED) >= 10  # most were still queued
    assert set(states) <= {GoalStatus.STATUS_CANCELED, GoalStatus.STATUS_SUCCEEDED,
                           GoalStatus.STATUS_ABORTED}
    assert cancelled_in < 5.0
    client_node.destroy_client(params)


def test_cancelled_goals_never_succeed_nor_publish_their_plan(planner):
    """Goals cancelled at random moments: CANCELED ⇔ CANCELLED, and no CANCELED plan on ~/plan."""
    _, _, action, plans = planner
    rng = np.random.default_rng(3)
    goal_targets = targets(40, 4)
    handles = []
    for t in goal_targets:
        handles.append(wait(action.send_goal_async(goal_for(t, max_planning_time=2.0)), 30.0))
        if rng.uniform() < 0.8:  # most are cancelled, at a random moment
            threading.Timer(rng.uniform(0.0, 0.4), handles[-1].cancel_goal_async).start()
    ends = [wait(h.get_result_async(), 120.0) for h in handles]
    time.sleep(0.5)  # the last plan messages
    published = {(round(p.target.y, 9), round(p.target.z, 9)) for p in plans}
    counts = {"canceled": 0, "succeeded": 0, "aborted": 0}
    for t, end in zip(goal_targets, ends, strict=True):
        key = (round(float(t[0]), 9), round(float(t[1]), 9))
        if end.status == GoalStatus.STATUS_CANCELED:
            counts["canceled"] += 1
            assert end.result.error_code == R.CANCELLED and not end.result.feasible
            assert key not in published, "a cancelled goal's plan was published"
        elif end.status == GoalStatus.STATUS_SUCCEEDED:
            counts["succeeded"] += 1
            assert end.result.error_code == R.SUCCESS and end.result.feasible
        else:
            counts["aborted"] += 1
            assert end.status == GoalStatus.STATUS_ABORTED
            assert end.result.error_code not in (R.SUCCESS, R.CANCELLED)
    print(f"\n[cancel race] {counts}")
    assert counts["canceled"] > 0 and counts["succeeded"] > 0


def test_50_simultaneous_executions_are_all_answered(start_node, client_node):
    node = start_node("simulation_node", name="sim_load", scene_file=SMALL_SCENE,
                      plan_topic="''", fidelity="kinematic", time_scale=100.0)
    client = client_node.create_client(ExecutePlan, "/sim_load/execute_plan", qos_profile=DEEP)
    wait_for_service(client, node)
    plan = InsertionPlan(y0=0.002, theta=0.05, bevel=InsertionPlan.BEVEL_LEFT, d=0.03)
    # one answered execution before the figures count (discovery drops replies, see conftest)
    first_exchange(lambda: client.call_async(ExecutePlan.Request(plan=plan)), node)
    rss0 = rss_kib(node.proc.pid)
    t0 = time.monotonic()
    futures = [client.call_async(ExecutePlan.Request(plan=plan)) for _ in range(50)]
    answers = [wait(f, 120.0) for f in futures]
    elapsed = time.monotonic() - t0
    assert all(a.success and a.status == ExecutePlan.Response.SUCCESS for a in answers)
    tips = np.array([[a.tip.y, a.tip.z] for a in answers])
    np.testing.assert_array_equal(tips, np.repeat(tips[:1], 50, axis=0))  # all the same
    growth = rss_kib(node.proc.pid) - rss0
    print(f"\n[executions] 50 answered in {elapsed:.1f} s, RSS growth {growth} KiB")
    assert elapsed < 120.0 and growth < RSS_GROWTH_KIB
    client_node.destroy_client(client)
