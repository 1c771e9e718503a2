"""Every fidelity name means the same at all four entry points (issue 11).

``needle-planner simulate`` / ``plan`` (the CLI, in this process), ``simulation_node``'s
``~/execute_plan`` and ``planner_node``'s ``~/plan_insertion`` (over DDS) all resolve a fidelity
name through ``core.fidelity``; here each entry point's answer for each name is compared with
the core's own answer for that name: the same simulated tip, the same plan.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from needle_planner_msgs.msg import InsertionPlan as InsertionPlanMsg
from needle_planner_msgs.srv import ExecutePlan, PlanInsertion

from conftest import SMALL_SCENE, wait_for_service
from needle_planner.cli.main import main as cli_main
from needle_planner.core import fidelity
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import PlanningProblem, ScenePlanner
from needle_planner.core.scene import load_scene
from needle_planner.nodes import conversions as conv

SCENE = load_scene(SMALL_SCENE)
PLAN = InsertionPlan(0.002, 0.1, "left", 0.03)
#: planning at every level would take minutes in CI: the levels whose plans take seconds on
#: the small scene; simulation is compared at every name
PLANNED_NAMES = ("kinematic", "fast", "balanced", "auto")


@pytest.fixture(scope="module")
def nodes(start_node, ros):
    planner = start_node("planner_node", name="planner_fid", scene_file=SMALL_SCENE,
                         max_planning_time=120.0)
    sim = start_node("simulation_node", name="sim_fid", scene_file=SMALL_SCENE,
                     plan_topic="''", time_scale=100.0)
    plan_client = ros.create_client(PlanInsertion, "/planner_fid/plan_insertion")
    exec_client = ros.create_client(ExecutePlan, "/sim_fid/execute_plan")
    wait_for_service(plan_client, planner)
    wait_for_service(exec_client, sim)
    yield plan_client, exec_client
    ros.destroy_client(plan_client)
    ros.destroy_client(exec_client)


def _cli_json(capsys, *argv: str) -> dict:
    capsys.readouterr()
    code = cli_main(list(argv))
    out = capsys.readouterr().out
    assert code in (0, 1), out
    return json.loads(out)


def test_every_name_has_one_message_constant():
    for name in fidelity.FIDELITY_NAMES:
        code = conv.fidelity_to_msg(name)
        assert code != InsertionPlanMsg.FIDELITY_DEFAULT, name
        assert conv.FIDELITY_BY_CODE[code] == name
        # the request, the plan and the execution share one numbering
        attr = f"FIDELITY_{name.upper()}"
        assert getattr(PlanInsertion.Request, attr) == code
        assert getattr(ExecutePlan.Request, attr) == code
        assert getattr(InsertionPlanMsg, attr) == code


@pytest.mark.parametrize("name", fidelity.FIDELITY_NAMES)
def test_simulation_is_the_same_at_every_entry_point(name, nodes, call, capsys):
    _, exec_client = nodes
    _, sim = fidelity.resolve(SCENE, name)
    core = sim.simulate(PLAN)
    cli = _cli_json(capsys, "simulate", str(SMALL_SCENE), "--y0", repr(PLAN.y0), "--theta",
                    repr(PLAN.theta), "--bevel", PLAN.bevel, "--depth", repr(PLAN.depth),
                    "--fidelity", name, "--json")
    np.testing.assert_allclose(cli["tip"], core.tip_material, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cli["tip_world"], core.tip_world, rtol=0, atol=1e-12)
    msg = InsertionPlanMsg(y0=PLAN.y0, theta=PLAN.theta, bevel=conv.bevel_to_msg(PLAN.bevel),
                           d=PLAN.depth)
    done = call(exec_client,
        ExecutePlan.Request(plan=msg, fidelity=conv.fidelity_to_msg(name)), 240.0)
    assert done.success, done.message
    # the node reports the tip where it is, in the deformed tissue (world frame)
    np.testing.assert_allclose([done.tip.y, done.tip.z], core.tip_world, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", PLANNED_NAMES)
def test_planning_is_the_same_at_every_entry_point(name, nodes, call, capsys):
    plan_client, _ = nodes
    problem = PlanningProblem.from_scene(SCENE, max_planning_time=120.0)
    core = ScenePlanner.from_scene(SCENE, name, tolerance=problem.target_tolerance).plan(problem)
    assert core.plan is not None
    expected = [core.plan.y0, core.plan.theta, core.plan.d]
    cli = _cli_json(capsys, "plan", str(SMALL_SCENE), "--fidelity", name, "--max-time", "120",
                    "--json")
    assert cli["status"] == core.status.name
    np.testing.assert_allclose([cli["plan"][k] for k in ("y0", "theta", "d")], expected,
                               rtol=1e-9, atol=1e-12)
    # unset request fields (tolerances, limits, obstacles) default to the scene's
    res = call(plan_client, PlanInsertion.Request(
        target=conv.yz_to_point(SCENE.target), fidelity=conv.fidelity_to_msg(name)), 240.0)
    assert res.error_code == int(core.status), res.error_msg
    np.testing.assert_allclose([res.plan.y0, res.plan.theta, res.plan.d], expected,
                               rtol=1e-9, atol=1e-12)
