"""Plans that hold (issue 13): verified with an error bound that a finer simulation respects.

Small scenes and cheap levels keep the time modest: every returned plan is re-simulated at a
finer discretization than the one it was verified at, and the finer tip must lie within the
reported bound of the verified tip (the bound estimates the distance to the converged tip, of
which the finer simulation is a closer approximation). The knife edge is gone: the depth rule
places ``d`` half-way between cut events, so perturbing ``y0`` by 10 µm or E by 2 % moves
the tip by much less than one cut step.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest

from needle_planner.core import fidelity
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import PlanStatus, ScenePlanner, Verification, verify
from needle_planner.core.scene import (
    default_scene_path,
    load_scene,
    scene_from_dict,
    scene_to_dict,
)

#: a 60 x 60 mm slice, coarse mesh (fast to simulate at every level), target reachable by arcs
SMALL = {
    "name": "plans_hold_square",
    "tissue": {
        "boundary": [[-0.03, 0.0], [0.03, 0.0], [0.03, 0.06], [-0.03, 0.06]],
        "material": {"youngs_modulus": 50.0e3, "poisson_ratio": 0.45, "density": 1000.0},
        "fixed_edges": [1, 2, 3],
        "plane": "strain",
        "thickness": 0.01,
    },
    "mesh": {"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0},
    "needle": {
        "insertion_speed": 0.05, "time_step": 0.01, "cut_step": 1.0e-3, "curvature": 10.0,
        "cut_force": 0.2, "slip_force": 0.05, "kinetic_friction": 1.0,
        "contact_radius": 6.0e-4, "shaft_node_spacing": 2.0e-3,
    },
    "simulation": {"integrator": "quasi_static"},
    "insertion": {"z0": -0.005, "y_min": -0.01, "y_max": 0.01, "theta_min": -0.4,
                  "theta_max": 0.4, "d_max": 0.055},
    "target": [0.004, 0.035],
    "tolerances": {"target": 2.0e-3, "clearance": 5.0e-4},
}


def small_scene(**changes):
    """The small scene with top-level blocks replaced (e.g. ``target=[y, z]``)."""
    d = copy.deepcopy(SMALL)
    d.update(changes)
    return scene_from_dict(d)


def finer_tip(scene, level: str, plan: InsertionPlan) -> np.ndarray:
    """The tip of ``plan`` one refinement beyond ``level`` (all parameters halved)."""
    finer = fidelity.ladder_level(fidelity.ladder_index(level) + 1)
    sim = fidelity.level_simulator(scene, finer)
    return np.asarray(sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d).path[-1])


CASES = [
    ("default", "fast", {}),
    ("paper", "fast", {}),
    ("default", "balanced", {}),
    ("default", "fast", {"target": [-0.006, 0.04]}),
]


@pytest.mark.parametrize("method,level,changes", CASES)
def test_returned_plans_hold_at_a_finer_discretization(method, level, changes) -> None:
    scene = small_scene(**changes)
    ladder = fidelity.LevelLadder(scene)
    planner = ScenePlanner.from_scene(scene, level, method=method)
    planner.verification = Verification(ladder, level, max_level="accurate")
    res = planner.plan(planner.problem(bevel="right"))
    assert res.plan is not None and res.verified_fidelity in fidelity.TISSUE_LADDER
    assert math.isfinite(res.tip_error_bound) and res.tip_error_bound > 0.0
    est = res.error_estimate
    assert est.level == res.verified_fidelity
    # the verdict is the bound-aware one
    assert res.feasible == (res.tip_error + res.tip_error_bound <= 2e-3
                            and res.min_clearance - res.clearance_bound >= 5e-4
                            and "insertion" not in " ".join(res.violated))
    tip = res.path[-1]
    check = finer_tip(scene, res.verified_fidelity, res.plan)
    moved = float(np.hypot(*(check - tip)))
    assert moved <= res.tip_error_bound, (moved, res.tip_error_bound, est)
    # and the robustness check ran at the verification level
    assert res.robust is not None and math.isfinite(res.worst_perturbed_tip_error)
    assert res.corner_simulations == 4


def test_error_estimate_formula_on_the_ladder() -> None:
    """The estimate is the Richardson arithmetic on the plan at three successive levels."""
    scene = small_scene()
    plan = InsertionPlan(0.0, 0.1, "left", 0.04)
    ladder = fidelity.LevelLadder(scene)
    est = ladder.estimate("balanced", plan)
    assert est.coarser == ("fast*2", "fast")
    tips = [np.asarray(ladder.simulate(fidelity.ladder_level(i), plan).path[-1])
            for i in (-1, 0, 1)]
    e1, e2 = (float(np.hypot(*(tips[1] - tips[0]))), float(np.hypot(*(tips[2] - tips[1]))))
    assert est.tip_changes == pytest.approx((e1, e2), rel=1e-12)
    if est.order_trusted:
        p = math.log(e1 / e2) / math.log(2.0)
        assert est.observed_order == pytest.approx(p, rel=1e-9)
        assert p <= fidelity.ASYMPTOTIC_ORDER_FACTOR * fidelity.FORMAL_ORDER
        q = min(p, fidelity.FORMAL_ORDER)
        expect = fidelity.ESTIMATE_SAFETY_OBSERVED * e2 / (2.0 ** q - 1.0)
    else:
        expect = fidelity.ESTIMATE_SAFETY_UNOBSERVED * max(e1, e2)
    assert est.tip_error_bound == pytest.approx(expect, rel=1e-9)
    assert est.path_error_bound >= est.tip_error_bound
    np.testing.assert_array_equal(est.tip, tips[2])


def test_fast_is_estimated_through_balanced() -> None:
    """``fast``'s estimate: its distance to ``balanced`` plus ``balanced``'s own estimate.

    (The triangle inequality; a three-level estimate of ``fast`` would compare it with two
    coarsenings no level uses, outside the asymptotic range on 4 of the convergence study's
    15 plans: ``fidelity.THROUGH_FINER_LEVELS``.)
    """
    scene = small_scene()
    plan = InsertionPlan(0.0, 0.1, "left", 0.04)
    ladder = fidelity.LevelLadder(scene)
    est = ladder.estimate("fast", plan)
    bal = ladder.estimate("balanced", plan)
    assert est.level == "fast" and est.through == "balanced" and bal.through == ""
    fast_tip = np.asarray(ladder.simulate("fast", plan).path[-1])
    bal_tip = np.asarray(ladder.simulate("balanced", plan).path[-1])
    shift = float(np.hypot(*(fast_tip - bal_tip)))
    assert shift > 0.0
    assert est.tip_error_bound == pytest.approx(shift + bal.tip_error_bound, rel=1e-12)
    assert est.path_error_bound > bal.path_error_bound  # plus the largest path shift
    assert est.path_error_bound >= est.tip_error_bound
    np.testing.assert_array_equal(est.tip, fast_tip)
    assert (est.coarser, est.tip_changes, est.observed_order) == (
        bal.coarser, bal.tip_changes, bal.observed_order) or math.isnan(bal.observed_order)


def test_opening_cost_of_a_level_is_extrapolated_from_the_finest_first_simulation() -> None:
    """A budgeted verification opens a finer level only when it can pay its first run."""
    scene = small_scene()
    ladder = fidelity.LevelLadder(scene)
    assert ladder.opening_cost_s("accurate") == math.inf  # nothing timed: not blindly
    plan = InsertionPlan(0.0, 0.1, "left", 0.04)
    ladder.simulate("balanced", plan)
    first = ladder.first_s[fidelity.ladder_index("balanced")]
    assert first > 0.0
    assert ladder.opening_cost_s("balanced") == 0.0
    k = fidelity.NEXT_LEVEL_COST
    assert ladder.opening_cost_s("accurate") == pytest.approx(k * first, rel=1e-12)
    assert ladder.opening_cost_s("reference") == pytest.approx(k * k * first, rel=1e-12)
    ladder.simulate("balanced", InsertionPlan(0.001, 0.1, "left", 0.04))  # a cheaper rerun
    assert ladder.first_s[fidelity.ladder_index("balanced")] == first  # the first one counts
    ladder.simulate("accurate", plan)
    assert ladder.opening_cost_s("accurate") == 0.0
    first_accurate = ladder.first_s[fidelity.ladder_index("accurate")]
    assert ladder.opening_cost_s("reference") == pytest.approx(k * first_accurate, rel=1e-12)


def test_run_cost_of_a_level_is_its_slowest_run_or_extrapolated_from_a_coarser_one() -> None:
    """What a budgeted verification expects one run at a level to cost."""
    ladder = fidelity.LevelLadder(small_scene())
    assert ladder.run_cost_s("balanced") == math.inf  # nothing timed
    assert ladder.run_cost_s("balanced", default=0.25) == 0.25
    ladder.simulate("balanced", InsertionPlan(0.0, 0.1, "left", 0.04))
    ladder.simulate("balanced", InsertionPlan(0.001, 0.1, "left", 0.04))
    i = fidelity.ladder_index("balanced")
    slowest = ladder.run_s[i]
    assert slowest >= ladder.first_s[i] > 0.0  # the first run (which builds) counts
    assert ladder.run_cost_s("balanced", default=0.25) == slowest
    k = fidelity.NEXT_LEVEL_COST
    assert ladder.run_cost_s("reference") == pytest.approx(k * k * slowest, rel=1e-12)


def test_budgeted_verification_does_not_open_a_level_it_cannot_pay_for() -> None:
    """The climb stops before a level whose estimated first run exceeds the budget left."""
    scene = small_scene(target=[0.004, 0.035])
    accurate = fidelity.ladder_index("accurate")
    for first_balanced_s, opens in ((1e3, False), (1e-6, True)):
        planner = ScenePlanner.from_scene(scene, "balanced")
        ladder = planner.verification.ladder
        ladder.first_s.clear()
        ladder.simulate("balanced", InsertionPlan(0.0, 0.0, "left", 0.04))
        ladder.first_s[fidelity.ladder_index("balanced")] = first_balanced_s  # as if measured
        ladder.first_s.pop(accurate, None)
        res = planner.plan(planner.problem(bevel="left", max_planning_time=20.0,
                                           target_tolerance=1e-6))  # never feasible: climbs
        assert (accurate in ladder.first_s) is opens, (first_balanced_s, res.verified_fidelity)


def test_a_feasible_verdict_comes_from_the_trusted_level_or_finer() -> None:
    """A plan feasible at ``balanced`` is confirmed at ``accurate`` before it is a SUCCESS.

    The balanced level's error bound did not hold where it was measured (issue 13,
    ``bench/bench_plans_hold.py``: the refined tip within the bound for 3 of 33 plans, all
    false successes verified there), so :data:`~.verify.MIN_VERIFICATION_LEVEL` is the
    coarsest level a feasible verdict may come from; explicitly lowered, the verdict comes
    from balanced again.
    """
    assert verify.MIN_VERIFICATION_LEVEL == "accurate"
    scene = small_scene(target=[0.0, 0.03])
    planner = ScenePlanner.from_scene(scene, "balanced")
    assert planner.verification.min_level == "accurate"
    loose = {"bevel": "left", "target_tolerance": 3e-3}  # feasible at balanced already
    res = planner.plan(planner.problem(**loose))
    assert res.status is PlanStatus.SUCCESS
    assert fidelity.ladder_index(res.verified_fidelity) >= fidelity.ladder_index("accurate")
    lowered = ScenePlanner.from_scene(scene, "balanced")
    lowered.verification = dataclasses.replace(lowered.verification, min_level="balanced")
    again = lowered.plan(lowered.problem(**loose))
    assert again.status is PlanStatus.SUCCESS and again.verified_fidelity == "balanced"


def test_a_budget_that_cannot_pay_the_trusted_level_gives_no_success() -> None:
    """Feasible at balanced but no budget for accurate: returned unverified, not a SUCCESS."""
    scene = small_scene(target=[0.0, 0.03])
    planner = ScenePlanner.from_scene(scene, "balanced")
    ladder = planner.verification.ladder
    ladder.first_s.clear()
    ladder.simulate("balanced", InsertionPlan(0.0, 0.0, "left", 0.04))
    ladder.first_s[fidelity.ladder_index("balanced")] = 1e3  # as if measured: accurate unpaid
    res = planner.plan(planner.problem(bevel="left", max_planning_time=20.0,
                                       target_tolerance=3e-3))  # feasible at balanced
    assert not res.feasible and res.status is not PlanStatus.SUCCESS
    assert res.verified_fidelity == "balanced"
    assert "unverified_below_accurate" in res.violated
    assert fidelity.ladder_index("accurate") not in ladder.first_s  # never opened


def test_levels_change_only_the_discretization() -> None:
    """Every level keeps the scene's integrator; each refinement halves size and steps."""
    scene = load_scene(default_scene_path())
    for i in range(-1, 5):
        lv = fidelity.ladder_level(i)
        scaled = fidelity.scene_at_level(scene, lv)
        assert scaled.simulation.integrator == scene.simulation.integrator, lv.name
        assert scaled.needle.curvature == pytest.approx(scene.needle.curvature)
        assert fidelity.ladder_index(lv) == i
        nxt = fidelity.ladder_level(i + 1)
        assert nxt.mesh_area_factor == pytest.approx(lv.mesh_area_factor / 4)
        assert nxt.cut_step_factor == pytest.approx(lv.cut_step_factor / 2)
        assert nxt.time_step_factor == pytest.approx(lv.time_step_factor / 2)


def _scaled_moduli(scene, factor: float):
    d = scene_to_dict(scene)

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "youngs_modulus" and isinstance(v, (int, float)):
                    node[k] = v * factor
                else:
                    walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(d)
    return scene_from_dict(d)


def _balanced_plan_and_tip():
    """The default scene's plan searched and judged at ``balanced``, its tip, the level."""
    scene = load_scene(default_scene_path())
    ladder = fidelity.LevelLadder(scene)
    planner = ScenePlanner.from_scene(scene, "balanced")
    planner.verification = Verification(ladder, "balanced", max_level="balanced")
    res = planner.plan()
    assert res.status in (PlanStatus.SUCCESS, PlanStatus.INFEASIBLE)
    plan = res.plan
    cut = fidelity.scene_at_level(scene, "balanced").needle.cut_step
    sim = ladder.simulator("balanced")
    tip = np.asarray(sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d).path[-1])
    np.testing.assert_allclose(tip, res.path[-1], atol=1e-12)
    return scene, plan, tip, cut, sim


def test_the_knife_edge_is_gone_on_the_default_scene() -> None:
    """Perturbing y0 by 10 µm moves the planned tip by << one cut step (no cut dropped)."""
    _, plan, tip, cut, sim = _balanced_plan_and_tip()
    moved_y = sim.simulate_path(plan.y0 + 1e-5, plan.theta, plan.bevel, plan.d).path[-1]
    assert float(np.hypot(*(np.asarray(moved_y) - tip))) < 0.1 * cut


@pytest.mark.xfail(strict=True, reason=(
    "issue 12: no cut is dropped (the old knife edge moved 0.5 mm), but the tip's physical "
    "sensitivity to E exceeds 0.1 cut step: with every level on P2 the balanced tip is a "
    "smooth, near-linear function of E (E x 0.995 / 0.99 / 0.98 / 0.96 / 1.02 move it 0.015 / "
    "0.035 / 0.070 / 0.143 / 0.071 mm, ~3.5 mm per unit relative change; with CST it was not "
    "smooth: 0.024 / 0.068 / 0.076 / 0.094 / 0.177 mm); 0.070 > 0.05 mm; strict: fails loudly "
    "once it passes"))
def test_a_softer_tissue_moves_the_planned_tip_by_much_less_than_a_cut_step() -> None:
    """Lowering E by 2 % moves the planned tip by << one cut step."""
    scene, plan, tip, cut, _ = _balanced_plan_and_tip()
    softer = fidelity.level_simulator(_scaled_moduli(scene, 0.98), "balanced")
    moved_e = softer.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d).path[-1]
    assert float(np.hypot(*(np.asarray(moved_e) - tip))) < 0.1 * cut


@pytest.fixture(scope="module")
def default_left_plan():
    """The default scene and its default request's plan with the left bevel."""
    scene = load_scene(default_scene_path())
    planner = ScenePlanner.from_scene(scene, "balanced")
    return scene, planner.plan(planner.problem(bevel="left"))


def test_default_scene_plan_holds_at_a_finer_discretization(default_left_plan) -> None:
    """The default scene's plan, re-simulated one refinement beyond its level, is in bound.

    Whatever the verdict: the reported tip error bound must hold. Failed (strict xfail)
    while verdicts could come from ``balanced`` (bound 0.11 mm, the tip moved 0.18 / 0.31 /
    0.65 mm at accurate / reference / the refined check).
    """
    scene, res = default_left_plan
    assert res.plan is not None and res.verified_fidelity in fidelity.TISSUE_LADDER
    assert fidelity.ladder_index(res.verified_fidelity) >= fidelity.ladder_index(
        verify.MIN_VERIFICATION_LEVEL)
    check = finer_tip(scene, res.verified_fidelity, res.plan)
    assert float(np.hypot(*(check - res.path[-1]))) <= res.tip_error_bound


def test_default_scene_plan_is_feasible(default_left_plan) -> None:
    """The default request (left bevel) is a verified SUCCESS."""
    _, res = default_left_plan
    assert res.feasible


def test_level_ladder_simulates_a_plan_with_its_bevel_flips() -> None:
    """The ladder's cache tells a flipped plan from the same plan without flips."""
    ladder = fidelity.LevelLadder(small_scene())
    plain = InsertionPlan(0.0, 0.0, "left", 0.045)
    flipped = InsertionPlan(0.0, 0.0, "left", 0.045, (0.025,))
    a = np.asarray(ladder.simulate("fast", plain).path[-1])
    b = np.asarray(ladder.simulate("fast", flipped).path[-1])
    direct = fidelity.level_simulator(small_scene(), "fast").simulate_path(
        0.0, 0.0, "left", 0.045, flip_depths=(0.025,))
    np.testing.assert_array_equal(b, np.asarray(direct.path[-1]))
    assert np.hypot(*(a - b)) > 1e-3  # a flip 20 mm before the tip bends it the other way
    assert ladder.simulations == 2
