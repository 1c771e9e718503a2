"""The finest level's plan corridor: a fine zone around each plan's own path (issue 12)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely
from insertion_scenes import make_scene

from needle_planner.core import fidelity
from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.mesh import element_signed_areas
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.plan_corridor import (
    PLAN_CORRIDOR_MARGIN_M,
    PlanCorridorSimulator,
    path_deviation,
    plan_corridor_half_width,
)

COARSE = {"mesh": {"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0}}
PLAN = InsertionPlan(0.002, 0.15, "left", 0.03)


@pytest.fixture(scope="module")
def scene():
    return make_scene(**COARSE)


@pytest.fixture(scope="module")
def reference(scene):
    sim = fidelity.level_simulator(scene, "reference")
    assert isinstance(sim, PlanCorridorSimulator)
    return sim


def test_path_deviation_is_the_largest_distance_from_the_polyline():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    pts = np.array([[0.5, 0.25], [1.5, 0.5], [0.0, -0.1]])
    assert path_deviation(pts, line) == pytest.approx(0.5, abs=1e-15)
    assert path_deviation(line, line) == 0.0
    assert path_deviation(np.array([[np.nan, 0.0]]), line) == np.inf
    assert path_deviation(pts, np.array([[0.0, 0.0]])) == pytest.approx(np.hypot(1.5, 0.5))


def test_half_width_is_the_margin_plus_the_contact_disks(scene):
    a = scene.needle.contact_radius
    assert plan_corridor_half_width(a) == pytest.approx(PLAN_CORRIDOR_MARGIN_M + 2 * a)


def test_the_fine_zone_follows_the_plan_and_the_far_field_stays_coarse(scene, reference):
    sim = reference.for_plan(PLAN)
    assert isinstance(sim, NeedleSimulator) and reference.mesh is sim.mesh
    zone = reference.corridor(PLAN)
    mesh = sim.mesh
    areas = element_signed_areas(mesh.nodes, mesh.elements)
    centroids = mesh.nodes[mesh.elements].mean(axis=1)
    inside = shapely.contains_xy(zone, centroids[:, 0], centroids[:, 1])
    fine = fidelity.scene_at_level(scene, "reference").mesh.max_element_area
    assert inside.sum() > 100
    assert areas[inside].max() <= fine * (1 + 1e-9)  # every element in the zone is fine
    assert areas[~inside].max() > 4 * fine  # the far field keeps the scene's own size
    rep = reference.report(PLAN)
    assert rep["elements"] == mesh.n_elements
    assert rep["corridor_elements"] + rep["far_field_elements"] == rep["elements"]
    assert rep["elements"] < 0.6 * reference.flat().mesh.n_elements
    # the run stays within the margin of its pilot's path
    run = reference.simulate(PLAN)
    pilot = reference.pilot.simulate(dataclasses.replace(PLAN, depth=scene.insertion.d_max))
    assert path_deviation(run.path, pilot.path) <= PLAN_CORRIDOR_MARGIN_M
    assert reference.fallbacks == 0


def test_every_depth_of_one_start_runs_on_one_model(reference):
    deep = reference.simulate(PLAN)
    built = reference.models_built
    shallow_plan = dataclasses.replace(PLAN, depth=0.02)
    shallow = reference.simulate(shallow_plan)
    assert reference.models_built == built
    assert reference.for_plan(shallow_plan) is reference.for_plan(PLAN)
    # causal: the shallower run's cut vertices are the deeper run's, to the last bit
    s_sh, s_dp = np.asarray(shallow.s), np.asarray(deep.s)
    k = int(np.count_nonzero(s_sh < 0.02 - 1e-3))
    assert k > 10
    assert np.array_equal(np.asarray(shallow.path)[:k], np.asarray(deep.path)[:k])
    assert np.array_equal(s_sh[:k], s_dp[:k])


def test_a_plans_numbers_do_not_depend_on_the_plans_before(scene, reference):
    alone = fidelity.level_simulator(scene, "reference").simulate(PLAN)
    other = InsertionPlan(-0.004, -0.2, "right", 0.03)
    fresh = fidelity.level_simulator(scene, "reference")
    fresh.simulate(other)
    after = fresh.simulate(PLAN)
    assert np.array_equal(np.asarray(after.path), np.asarray(alone.path))
    assert np.array_equal(np.asarray(after.path), np.asarray(reference.simulate(PLAN).path))


def test_the_plan_corridor_agrees_with_the_whole_hull_model(reference):
    own = reference.simulate(PLAN)
    whole = reference.flat().simulate(PLAN)
    shift = float(np.hypot(*(np.asarray(own.path)[-1] - np.asarray(whole.path)[-1])))
    # the default scene's twelve study cases: 0.003-0.032 mm (docs/needle_model.md)
    assert shift < 0.02e-3


def test_a_run_that_leaves_its_zone_is_done_on_the_whole_hull_model(scene):
    sim = fidelity.level_simulator(scene, "reference")
    sim.margin = 1e-7  # no run stays this close to its pilot
    run = sim.simulate(PLAN)
    assert sim.fallbacks == 1
    whole = sim.flat().simulate(PLAN)
    assert np.array_equal(np.asarray(run.path), np.asarray(whole.path))
    assert sim.for_plan(PLAN) is sim.flat()


def test_frames_and_the_mesh_come_from_the_plans_model(reference):
    frames = []
    res = reference.simulate(PLAN, frame_every=20, callback=frames.append)
    assert frames and res.status == reference.simulate(PLAN).status
    assert frames[-1].displacement.shape[0] == reference.for_plan(PLAN).model.n_dofs


def test_a_plan_corridor_simulator_has_no_mesh_before_a_plan(scene):
    sim = fidelity.level_simulator(scene, "reference")
    with pytest.raises(NeedlePlannerError, match="simulate a plan"):
        _ = sim.mesh
    needle = NeedleSimulator.from_scene(scene)
    assert needle.for_plan(PLAN) is needle


def test_regular_meshes_and_the_refined_check_keep_one_model(scene):
    regular = make_scene(mesh={"kind": "regular", "spacing": 0.006})
    assert isinstance(fidelity.level_simulator(regular, "reference"), NeedleSimulator)
    assert not fidelity.refined_level(1).plan_corridor
    assert fidelity.get_level("reference").plan_corridor
    assert not fidelity.get_level("accurate").plan_corridor


def test_placement_corners_run_on_their_plans_model(scene):
    sim = fidelity.level_simulator(scene, "reference")
    corners = [dataclasses.replace(PLAN, y0=PLAN.y0 + dy, theta=PLAN.theta + dt)
               for dy in (-5e-4, 5e-4) for dt in (-0.01, 0.01)]
    on_plan = sim.simulate_plans(corners, model_of=PLAN)
    assert sim.models_built == 1  # the corners made no model of their own
    model = sim.for_plan(PLAN)
    for corner, run in zip(corners, on_plan):
        assert np.array_equal(np.asarray(run.path), np.asarray(model.simulate(corner).path))
    own = sim.simulate_plans(corners)  # each on its own model: a mesh apart, no more
    assert sim.models_built == 1 + len(corners)
    for a, b in zip(on_plan, own):
        assert float(np.hypot(*(np.asarray(a.path)[-1] - np.asarray(b.path)[-1]))) < 0.02e-3



def test_the_cli_reports_the_plans_own_model(tmp_path, capsys):
    import json

    import yaml
    from insertion_scenes import scene_dict

    from needle_planner.cli.main import main

    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(scene_dict(**COARSE)))
    code = main(["simulate", str(path), "--fidelity", "reference", "--y0", str(PLAN.y0),
                 "--theta", str(PLAN.theta), "--bevel", PLAN.bevel, "--depth", str(PLAN.depth),
                 "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    pc = summary["plan_corridor"]
    assert pc["elements"] == summary["elements"] > 0
    assert pc["corridor_elements"] + pc["far_field_elements"] == pc["elements"]
    assert summary["element"] == "p2" and summary["dofs"] > summary["nodes"]
