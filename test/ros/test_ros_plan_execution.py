"""A plan carries its problem: the simulation node executes it as planned (issue 14).

The planner plans for a custom target and custom obstacles at the tissue model; the
simulation node (whose own fidelity is the kinematic model and whose scene has another
target) executes the returned plan at the plan's verified fidelity and reports the tip error
to the plan's target — the planner's own figure.
"""

from __future__ import annotations

import numpy as np
import pytest
from needle_planner_msgs.msg import InsertionPlan
from needle_planner_msgs.srv import ExecutePlan, PlanInsertion

from conftest import SMALL_SCENE, wait_for_service
from needle_planner.core.scene import load_scene
from needle_planner.nodes import conversions as conv

SCENE = load_scene(SMALL_SCENE)
TARGET = np.array([-0.004, 0.03])  # not the scene's (0.004, 0.035)
OBSTACLE = np.array([[0.002, 0.012], [0.006, 0.012], [0.006, 0.016], [0.002, 0.016]])


@pytest.fixture(scope="module")
def both(start_node, ros):
    planner = start_node("planner_node", name="planner_exec", scene_file=SMALL_SCENE,
                         max_planning_time=120.0)
    sim = start_node("simulation_node", name="sim_exec", scene_file=SMALL_SCENE,
                     plan_topic="''", fidelity="kinematic", time_scale=20.0)
    plan_client = ros.create_client(PlanInsertion, "/planner_exec/plan_insertion")
    exec_client = ros.create_client(ExecutePlan, "/sim_exec/execute_plan")
    wait_for_service(plan_client, planner)
    wait_for_service(exec_client, sim)
    yield plan_client, exec_client
    ros.destroy_client(plan_client)
    ros.destroy_client(exec_client)


def test_simulation_tip_error_equals_the_planners_for_a_custom_problem(both, call):
    plan_client, exec_client = both
    req = PlanInsertion.Request(target=conv.yz_to_point(TARGET),
                                obstacles=[conv.array_to_polygon(OBSTACLE)],
                                target_tolerance=2e-3)
    res = call(plan_client, req, 180.0)
    assert res.error_code == PlanInsertion.Response.SUCCESS, res.error_msg
    plan = res.plan
    # verified at the search's tissue level or above (the verification may climb the ladder)
    assert plan.fidelity in (InsertionPlan.FIDELITY_BALANCED, InsertionPlan.FIDELITY_ACCURATE,
                             InsertionPlan.FIDELITY_REFERENCE)
    assert (plan.target.y, plan.target.z) == tuple(TARGET)
    assert len(plan.obstacles) == 1 and plan.target_tolerance == 2e-3
    done = call(exec_client, ExecutePlan.Request(plan=plan), 180.0)
    assert done.success, done.message
    # the same problem and model: the planner's tip error, not one to the scene's target
    assert done.tip_error == pytest.approx(res.tip_error, rel=1e-6, abs=1e-9)
    assert done.tip_error <= 2e-3
    scene_error = np.hypot(*(conv.path_msg_to_array(res.path)[-1] - SCENE.target))
    assert abs(done.tip_error - scene_error) > 1e-3  # it would differ by millimetres
    # a bare plan (no problem attached) is judged against the scene at the node's fidelity
    bare = InsertionPlan(y0=plan.y0, theta=plan.theta, bevel=plan.bevel, d=plan.d)
    done = call(exec_client, ExecutePlan.Request(plan=bare), 180.0)
    assert done.success, done.message
    tip = np.array([done.tip.y, done.tip.z])
    assert done.tip_error == pytest.approx(np.hypot(*(tip - SCENE.target)), rel=1e-9)


class _Frames:
    """A MarkerStream stand-in that keeps what a playback sends."""

    def __init__(self) -> None:
        self.meshes: list = []
        self.displacements: list = []

    def frame(self, mesh, displacement, needle, tip, bevel) -> None:
        if mesh is not None:
            self.meshes.append(mesh)
        self.displacements.append(displacement)


class _Log:
    def info(self, *_): ...

    warning = error = info


def test_a_reference_playback_draws_the_plans_own_mesh():
    """At reference each plan has its own mesh (plan corridor): the frames fit it."""
    from needle_planner.core import fidelity
    from needle_planner.core.paths import InsertionPlan as Plan
    from needle_planner.nodes.plan_execution import PlanExecution

    stream = _Frames()
    params = {"publish_rate": 1000.0, "time_scale": 1e6, "mesh_rate": 1000.0}
    execution = PlanExecution(SCENE, stream, params.__getitem__, _Log())
    sim = fidelity.level_simulator(SCENE, "reference")
    plan = Plan(0.0, 0.1, "left", 0.02)
    result, frames = execution._play(sim, plan)
    assert frames == len(stream.displacements) > 1 and result.ok
    own = sim.for_plan(plan)
    assert all(m is own.display_mesh for m in stream.meshes)
    assert all(d.shape[0] == own.model.n_dofs for d in stream.displacements)
    assert np.allclose(result.path, sim.simulate(plan).path, rtol=0.0, atol=1e-9)
