"""Fidelity levels: scaling, the kinematic rule, and auto meeting its tolerance."""

from __future__ import annotations

import numpy as np
import pytest
from insertion_scenes import make_scene, rigid_changes

from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.kinematic import KinematicSimulator

COARSE = {"mesh": {"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0}}


def test_levels_scale_the_discretization_not_the_physics():
    scene = make_scene()
    for name in ("fast", "accurate", "reference"):
        level = fidelity.get_level(name)
        scaled = fidelity.scene_at_level(scene, level)
        assert scaled.mesh.max_element_area == pytest.approx(
            scene.mesh.max_element_area * level.mesh_area_factor)
        assert scaled.needle.cut_step == pytest.approx(
            scene.needle.cut_step * level.cut_step_factor)
        assert scaled.needle.time_step == pytest.approx(
            scene.needle.time_step * level.time_step_factor)
        # the rigid-tissue curvature, the forces and the tissue stay as they were
        assert scaled.needle.curvature == pytest.approx(scene.needle.curvature, rel=1e-9)
        assert scaled.needle.cut_force == scene.needle.cut_force
        assert scaled.tissue.material == scene.tissue.material
    # balanced keeps the scene's mesh, cut and time steps (its element: the next test)
    balanced = fidelity.scene_at_level(scene, "balanced")
    assert balanced.mesh.max_element_area == scene.mesh.max_element_area
    assert balanced.needle == scene.needle


def test_simulator_kinds_and_bad_names():
    scene = make_scene(**COARSE)
    assert isinstance(fidelity.simulator_for(scene, "kinematic"), KinematicSimulator)
    assert isinstance(fidelity.simulator_for(scene, "fast"), NeedleSimulator)
    with pytest.raises(InvalidRequestError, match="fidelity"):
        fidelity.get_level("ultra")


def test_finer_levels_are_slower_and_more_elements():
    scene = make_scene(**COARSE)
    sizes = [fidelity.simulator_for(scene, n).mesh.n_elements
             for n in ("fast", "balanced", "accurate")]
    assert sizes[0] < sizes[1] < sizes[2]


def test_stiff_tissue_uses_the_kinematic_model():
    stiff = make_scene(**rigid_changes(), **COARSE)
    choice = fidelity.choose_level(stiff, "balanced")
    assert choice.level.name == "kinematic"
    assert choice.rules == ("kinematic_stiff_tissue",)
    soft = make_scene(**COARSE)
    assert fidelity.choose_level(soft, "balanced").level.name == "balanced"
    # the rule is right: in stiff tissue the FEM path and the kinematic path coincide
    plan = (0.0, 0.1, "left", 0.045)
    fem = fidelity.level_simulator(stiff, "balanced").simulate_path(*plan)
    kin = fidelity.simulator_for(stiff, "kinematic").simulate_path(*plan)
    # (within one cut step: the two models end their sampled paths differently)
    assert np.hypot(*(np.asarray(fem.path[-1]) - np.asarray(kin.path[-1]))) < 5e-4


@pytest.mark.parametrize("tolerance", [1.0e-3, 2.5e-4])
def test_auto_meets_its_tolerance_against_reference(tolerance):
    scene = make_scene(**COARSE)
    sims: dict = {}
    choice = fidelity.choose_level(scene, "auto", tolerance=tolerance, simulators=sims)
    plan = fidelity.probe_plan(scene)
    args = (plan.y0, plan.theta, plan.bevel, plan.depth)
    chosen = sims[choice.level.name].simulate_path(*args)
    reference = sims.get("reference") or fidelity.level_simulator(scene, "reference")
    ref = reference.simulate_path(*args)
    err = float(np.hypot(*(np.asarray(chosen.path[-1]) - np.asarray(ref.path[-1]))))
    print(f"auto({tolerance:g}) -> {choice.level.name}: estimates {choice.estimates}, "
          f"error vs reference {err:.2e} m")
    assert err <= tolerance
    # and it is the cheapest such level among those it estimated
    order = fidelity.LEVEL_ORDER
    for name in order[: order.index(choice.level.name)]:
        assert choice.estimates[name] > fidelity.AUTO_SAFETY * tolerance


def test_every_fidelity_name_builds_through_the_factory():
    scene = make_scene(**COARSE)
    assert fidelity.FIDELITY_NAMES == (*fidelity.LEVEL_ORDER, "auto")
    for name in ("kinematic", "fast", "balanced"):
        sims = fidelity.planner_simulators(scene, name)
        assert sims.choice.level.name == name
        assert isinstance(sims.seed, KinematicSimulator)
        assert sims.verify is sims.search
        kind = KinematicSimulator if name == "kinematic" else NeedleSimulator
        assert isinstance(sims.search, kind)
    with pytest.raises(InvalidRequestError, match="fidelity"):
        fidelity.simulator_for(scene, "ultra")


def test_simulator_for_applies_the_stiff_tissue_rule_and_its_flag_switches_it_off():
    stiff = make_scene(**rigid_changes(), **COARSE)
    assert isinstance(fidelity.simulator_for(stiff, "balanced"), KinematicSimulator)
    off = fidelity.ModelRules(kinematic_stiff_tissue=False)
    assert off == fidelity.ModelRules.without("kinematic_stiff_tissue")
    assert isinstance(fidelity.simulator_for(stiff, "balanced", rules=off), NeedleSimulator)
    # the planner gets the same model as the CLI and the nodes
    sims = fidelity.planner_simulators(stiff, "balanced")
    assert sims.choice.rules == ("kinematic_stiff_tissue",)
    assert isinstance(sims.search, KinematicSimulator) and sims.search is sims.seed
    with pytest.raises(InvalidRequestError, match="rules"):
        fidelity.ModelRules.without("no_such_rule")


def test_frictionless_rule_flag_keeps_the_shaft_nodes_and_the_path():
    scene = make_scene(needle__slip_force=0.0, needle__kinetic_friction=0.0, **COARSE)
    plan = fidelity.probe_plan(scene)
    on = fidelity.level_simulator(scene, "balanced").simulate(plan)
    off_rules = fidelity.ModelRules.without("frictionless_shaft")
    off = fidelity.level_simulator(scene, "balanced", rules=off_rules).simulate(plan)
    assert "frictionless_shaft" in on.rules and "frictionless_shaft" not in off.rules
    # a 1e-9 N slip force changes the path by far less than a micrometre
    assert float(np.hypot(*(on.tip_material - off.tip_material))) < 1e-6


def test_auto_calibration_is_cached_per_scene_not_per_tolerance():
    scene = make_scene(**COARSE)
    first: dict = {}
    choice = fidelity.choose_level(scene, "auto", tolerance=1.0e-3, simulators=first)
    assert first  # the calibration simulated levels
    again: dict = {}
    for tol in (1.0e-3, 1.0001e-3, 0.9999e-3, 2.0e-3):
        other = fidelity.choose_level(scene, "auto", tolerance=tol, simulators=again)
        assert other.level.name in fidelity.LEVEL_ORDER
    assert again == {}  # nothing simulated again for a slightly different tolerance
    assert fidelity.choose_level(scene, "auto", tolerance=1.0e-3).level == choice.level


def test_auto_respects_its_budget():
    scene = make_scene(**COARSE)
    sims: dict = {}
    choice = fidelity.choose_level(scene, "auto", tolerance=1e-9, simulators=sims,
                                   budget_s=1e-9)
    # the budget is spent after the first (cheapest) level's estimate, which needs the
    # kinematic tip and fast's own estimate (fast and its two coarsenings): nothing finer;
    # the finest level reached (estimated) is fast
    assert choice.level.name == "fast" and "budget" in choice.reason
    assert set(sims) == {"kinematic", "fast"}
    assert set(choice.estimates) == {"kinematic", "fast"}


def test_every_level_is_p2_where_the_scene_leaves_the_element_to_the_rule():
    """One element order on the whole ladder: its estimates compare one model.

    A scene that names CST keeps it; a scene simulated without a level keeps the CST rule.
    """
    scene = make_scene(**COARSE)
    assert scene.mesh.element == "auto"
    for i in range(-2, 5):
        assert fidelity.ladder_level(i).element == "p2", i
    built = {n: fidelity.level_simulator(scene, n).element
             for n in ("fast", "balanced", "accurate", "reference")}
    assert set(built.values()) == {"p2"}
    assert NeedleSimulator.from_scene(scene).element == "cst"  # cst_moderate_poisson
    assert fidelity.scene_at_level(scene, "balanced").mesh.element == "p2"
    named = make_scene(mesh={**COARSE["mesh"], "element": "cst"})
    assert fidelity.scene_at_level(named, "balanced") is named
    assert fidelity.level_simulator(named, "reference").element == "cst"


def test_refined_checks_hold_a_larger_response_store():
    scene = make_scene(**COARSE)
    check = fidelity.level_simulator(scene, fidelity.refined_level(1))
    assert check.response_cache_bytes == fidelity.CHECK_STORE_BYTES
    assert fidelity.level_simulator(scene, "reference").response_cache_bytes < (
        fidelity.CHECK_STORE_BYTES)
