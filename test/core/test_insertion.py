"""Physics of NeedleSim: the rigid limit, symmetry, deformation, convergence, stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from insertion_scenes import (
    make_scene,
    mirror_mesh,
    model_simulator,
    rigid_changes,
    simulator,
)

from needle_planner.core.geometry import direction, rotate_direction
from needle_planner.core.insertion import InsertionPlan, InsertionStatus
from needle_planner.core.kinematic import radius_of_curvature


def circle_error(points: np.ndarray, entry: np.ndarray, tangent: np.ndarray, sign: int,
                 radius: float) -> float:
    """Largest |distance to centre - R| of points on the circle tangent to `tangent` at entry."""
    normal = rotate_direction(tangent, sign * math.pi / 2)
    centre = entry + radius * normal
    return float(np.max(np.abs(np.hypot(*(points - centre).T) - radius)))


def arc_reference(result):
    """Channel points (entry to tip) of a result."""
    return result.path[result.entry_index:]


@pytest.fixture(scope="module")
def rigid_scene():
    return make_scene(**rigid_changes())


@pytest.mark.parametrize("bevel", ["left", "right"])
@pytest.mark.parametrize("mesh_kind", ["triangle", "regular"])
def test_rigid_limit_is_circular_arc(rigid_scene, bevel, mesh_kind):
    scene = rigid_scene
    if mesh_kind == "regular":
        scene = make_scene(**rigid_changes(), mesh={"kind": "regular", "spacing": 0.003})
    sim = simulator(scene)
    theta = 0.1
    res = sim.simulate(InsertionPlan(y0=0.0, theta=theta, bevel=bevel, depth=0.045))
    assert res.status is InsertionStatus.COMPLETED
    pts = arc_reference(res)
    assert len(pts) > 50
    needle = scene.needle
    R = radius_of_curvature(needle.cut_step, needle.deflection_angle)
    assert R == pytest.approx(1.0 / needle.curvature, rel=1e-6)
    sign = 1 if bevel == "left" else -1
    entry = pts[0]
    # tangent to the insertion direction at entry, within 0.5 % of the radius (the issue's bar)
    err = circle_error(pts, entry, direction(theta), sign, R)
    assert err < 0.005 * R
    # and the cut vertices lie on the circle of the discrete rule (tangent turned theta_d / 2)
    t_half = rotate_direction(direction(theta), sign * needle.deflection_angle / 2)
    assert circle_error(pts, entry, t_half, sign, R) < 1e-4 * R
    # the needle bends toward its bevel side
    lateral = (pts[-1] - entry) @ rotate_direction(direction(theta), sign * math.pi / 2)
    assert lateral > 0.003
    # arc length of the channel equals the depth inside the tissue (no deformation)
    length = float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))
    depth_inside = res.plan.depth - res.s[res.entry_index]
    assert length == pytest.approx(depth_inside, abs=needle.cut_step)
    assert res.max_displacement < 1e-6


def test_mirror_symmetric_scene_gives_mirror_paths():
    scene = make_scene(needle__cut_force=0.1)
    # an odd number of cells across: the axis y = 0 runs through element interiors, so every
    # element met on the axis is its own mirror image and the two runs are mirror-exact
    mesh = mirror_mesh(scene, 2 * 0.03 / 21)
    sim = model_simulator(scene, mesh)
    left = sim.simulate(InsertionPlan(0.0, 0.0, "left", 0.04))
    right = sim.simulate(InsertionPlan(0.0, 0.0, "right", 0.04))
    assert left.status is InsertionStatus.COMPLETED and right.status is InsertionStatus.COMPLETED
    assert len(left.path) == len(right.path)
    mirrored = right.path * np.array([-1.0, 1.0])
    scale = np.max(np.abs(left.path[:, 0]))
    assert scale > 1e-3  # the paths do bend
    assert np.max(np.abs(left.path - mirrored)) < 1e-12
    assert left.max_displacement == pytest.approx(right.max_displacement, rel=1e-9)
    ux_l, uz_l = left.displacement[0::2], left.displacement[1::2]
    ux_r, uz_r = right.displacement[0::2], right.displacement[1::2]
    # mirror map of the nodes
    key = {tuple(np.round(p * 1e9).astype(int)): i for i, p in enumerate(mesh.nodes)}
    mirror = np.array([key[tuple(np.round(np.array([-p[0], p[1]]) * 1e9).astype(int))]
                       for p in mesh.nodes])
    np.testing.assert_allclose(ux_l, -ux_r[mirror], atol=1e-12)
    np.testing.assert_allclose(uz_l, uz_r[mirror], atol=1e-12)


@pytest.fixture(scope="module")
def softness_series():
    """Departure of the tip from the rigid arc for decreasing stiffness."""
    out = {}
    for E in (1.0e9, 2.0e5, 5.0e4, 2.0e4):
        scene = make_scene(tissue__material={"youngs_modulus": E, "poisson_ratio": 0.45,
                                             "density": 1000.0})
        res = simulator(scene).simulate(InsertionPlan(0.0, 0.0, "left", 0.045))
        out[E] = res
    return out


def test_deformable_tissue_departs_from_arc_and_grows_as_it_softens(softness_series, rigid_scene):
    rigid = simulator(rigid_scene).simulate(InsertionPlan(0.0, 0.0, "left", 0.045))
    departures = []
    for E in (1.0e9, 2.0e5, 5.0e4, 2.0e4):
        res = softness_series[E]
        assert res.status is InsertionStatus.COMPLETED, (E, res.message)
        assert np.all(np.isfinite(res.path))
        departures.append(float(np.hypot(*(res.tip_material - rigid.tip_material))))
    assert departures[0] < 1e-5
    assert departures[1] < departures[2] < departures[3]
    assert departures[3] > 1e-3
    soft = softness_series[2.0e4]
    # the tissue ahead of the tip is displaced, and by more in softer tissue
    assert soft.max_displacement > softness_series[2.0e5].max_displacement > 1e-5
    # forces were transmitted: the tip pushed with about the cut force
    assert np.max(soft.tip_force) >= 0.2 * 0.99


def test_departure_grows_with_friction():
    deps = []
    rigid = simulator(make_scene(**rigid_changes())).simulate(
        InsertionPlan(0.0, 0.0, "left", 0.045))
    for slip, kin in ((0.0, 0.0), (0.05, 1.0), (0.2, 5.0)):
        scene = make_scene(needle__slip_force=slip, needle__kinetic_friction=kin)
        res = simulator(scene).simulate(InsertionPlan(0.0, 0.0, "left", 0.045))
        assert res.status is InsertionStatus.COMPLETED
        deps.append(float(np.hypot(*(res.tip_material - rigid.tip_material))))
        if slip > 0:
            assert res.n_stuck.max() + res.n_slipping.max() > 5
    assert deps[0] < deps[1] < deps[2]


def test_path_s_is_insertion_depth_and_prefix_independent():
    scene = make_scene()
    sim = simulator(scene)
    short = sim.simulate(InsertionPlan(0.002, 0.05, "right", 0.03))
    long = sim.simulate(InsertionPlan(0.002, 0.05, "right", 0.045))
    assert np.all(np.diff(long.s) >= 0)
    assert long.s[-1] <= 0.045 + 1e-12
    k = len(short.path)
    np.testing.assert_allclose(long.path[:k - 1], short.path[:k - 1], atol=1e-12)
    np.testing.assert_allclose(long.s[:k - 1], short.s[:k - 1], atol=1e-12)
    # only the short run's last, partial frame differs, by less than one frame's advance
    advance = scene.needle.insertion_speed * scene.needle.time_step
    assert np.hypot(*(long.path[k - 1] - short.path[k - 1])) < advance
    assert abs(long.s[k - 1] - short.s[k - 1]) < advance


@pytest.mark.parametrize("theta", [-math.pi / 4, math.pi / 4])
def test_extreme_angles_stay_finite(theta):
    scene = make_scene()
    res = simulator(scene).simulate(InsertionPlan(0.0, theta, "left", 0.05))
    assert res.status in (InsertionStatus.COMPLETED, InsertionStatus.HIT_FIXED_BOUNDARY)
    assert np.all(np.isfinite(res.path)) and np.all(np.isfinite(res.displacement))
    assert not simulator(scene).model.inverted_elements(res.displacement).any()


def test_tip_into_fixed_boundary_and_out_of_tissue():
    scene = make_scene()
    sim = simulator(scene)
    res = sim.simulate(InsertionPlan(0.0, 0.0, "left", 0.2))
    assert res.status is InsertionStatus.HIT_FIXED_BOUNDARY
    assert res.depth < 0.2
    # a free side: with the right edge free the needle leaves the tissue there
    scene_free = make_scene(tissue__fixed_edges=[2, 3])
    res2 = simulator(scene_free).simulate(InsertionPlan(0.02, 0.6, "right", 0.2))
    assert res2.status in (InsertionStatus.LEFT_TISSUE, InsertionStatus.HIT_FIXED_BOUNDARY)
    end = res2.path[-1]
    assert abs(end[0] - 0.03) < 1e-6 or abs(end[1] - 0.06) < 1e-6


def test_tip_into_bone_stops():
    scene = make_scene(tissue__regions=[
        {"name": "bone", "polygon": [[-0.01, 0.03], [0.01, 0.03], [0.01, 0.04], [-0.01, 0.04]],
         "rigid": True}])
    res = simulator(scene).simulate(InsertionPlan(0.0, 0.0, "right", 0.05))
    assert res.status is InsertionStatus.HIT_RIGID
    assert res.tip_material[1] == pytest.approx(0.03, abs=1e-4)


def test_missed_tissue_and_entry_next_to_vertex():
    scene = make_scene()
    sim = simulator(scene)
    miss = sim.simulate(InsertionPlan(0.2, 0.0, "left", 0.05))
    assert miss.status is InsertionStatus.MISSED_TISSUE
    # entering 0.1 mm from the bottom-left corner (a boundary vertex), pointing inward
    near = sim.simulate(InsertionPlan(-0.0299, 0.3, "left", 0.03))
    assert near.status in (InsertionStatus.COMPLETED, InsertionStatus.HIT_FIXED_BOUNDARY)
    assert np.all(np.isfinite(near.path))


def test_soft_tissue_high_cut_force_reports_status():
    scene = make_scene(tissue__material={"youngs_modulus": 1.0e3, "poisson_ratio": 0.45,
                                         "density": 1000.0}, needle__cut_force=5.0)
    res = simulator(scene).simulate(InsertionPlan(0.0, 0.0, "left", 0.05))
    assert res.status in (InsertionStatus.COMPLETED, InsertionStatus.DIVERGED)
    assert np.all(np.isfinite(res.displacement))
    if res.status is InsertionStatus.DIVERGED:
        assert "invert" in res.message or "runaway" in res.message


def test_friction_far_above_cut_force_is_finite():
    scene = make_scene(needle__slip_force=10.0, needle__kinetic_friction=100.0)
    sim = simulator(scene)
    res = sim.simulate(InsertionPlan(0.0, 0.0, "left", 0.045))
    assert np.all(np.isfinite(res.path))
    assert res.status in (InsertionStatus.COMPLETED, InsertionStatus.DIVERGED)
    assert not sim.model.inverted_elements(res.displacement).any()


def test_integrators_agree_in_slow_insertion():
    """Quasi-static, implicit and explicit (sub-stepped) insertions agree when it is slow."""
    scene = make_scene(needle__insertion_speed=0.01, needle__time_step=0.05,
                       mesh={"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0},
                       simulation={"integrator": "quasi_static", "rayleigh_alpha": 50.0})
    plan = InsertionPlan(0.0, 0.0, "left", 0.03)
    qs = simulator(scene).simulate(plan)
    im = simulator(scene, integrator="implicit").simulate(plan)
    ex = simulator(scene, integrator="explicit").simulate(plan)
    for res in (qs, im, ex):
        assert res.status is InsertionStatus.COMPLETED
    assert ex.substeps > 10  # h = 50 ms is far above the explicit stability limit
    bend = abs(qs.tip_material[0])
    assert bend > 2e-3
    # dynamic effects at 1 cm/s are tiny compared with the 3 mm the path bends: on the cut
    # vertices (the last one the continuous cut reached at an event)
    assert np.hypot(*(qs.path[-2] - im.path[-2])) < 1e-5
    assert np.hypot(*(im.path[-2] - ex.path[-2])) < 2e-5
    # and on the tip, which also carries the events' depths (paths.continuous_cut_path):
    # measured 0.0237 mm between the implicit and the explicit run
    assert np.hypot(*(qs.tip_material - im.tip_material)) < 1e-5
    assert np.hypot(*(im.tip_material - ex.tip_material)) < 1e-4


def test_the_tip_advances_with_the_needle_not_by_cut_steps():
    """The reported tip is the continuous cut's (``paths.continuous_cut_path``).

    The channel end jumps one cut step at each cut event and waits in between (a staircase
    in depth); the tip reported moves with the needle's advance: measured on this scene at
    advances of a tenth of a cut step, moves of 0.016-0.176 cut steps, mean 0.0996 (the
    staircase: 0 or 1).
    """
    scene = make_scene()
    sim = simulator(scene)
    c = scene.needle.cut_step
    depths = np.arange(0.030, 0.034, 0.1 * c)
    runs = [sim.simulate(InsertionPlan(0.0, 0.1, "left", float(d))) for d in depths]
    assert all(r.status is InsertionStatus.COMPLETED for r in runs)
    tips = np.array([r.tip_material for r in runs])
    moves = np.hypot(*np.diff(tips, axis=0).T) / c
    assert moves.max() < 0.25  # the staircase's largest move is a whole cut step
    assert moves.mean() == pytest.approx(0.1, rel=0.1)
    # the path ends at the tip, reached at the run's depth
    for r, d in zip(runs, depths):
        np.testing.assert_array_equal(r.tip_material, r.path[-1])
        assert r.s[-1] == pytest.approx(d, abs=1e-15)


def lateral_at(result, z: float) -> float:
    """Lateral position y [m] of the material path where it crosses the height z.

    The tip itself is quantized by one cut step (it is the last cut point), so convergence is
    measured on the path's shape at a fixed height instead.
    """
    p = result.path[result.entry_index:]
    assert p[-1, 1] > z, "the path must pass the measuring height"
    i = int(np.searchsorted(p[:, 1], z))
    a, b = p[i - 1], p[i]
    return float(a[0] + (z - a[1]) / (b[1] - a[1]) * (b[0] - a[0]))


def refinement_series(values, scene_for, z=0.035):
    """Lateral path position at height z for each refinement value; successive changes."""
    plan = InsertionPlan(0.0, 0.0, "left", 0.045)
    ys = []
    for value in values:
        scene = scene_for(value)
        res = simulator(scene).simulate(plan)
        assert res.status is InsertionStatus.COMPLETED, (value, res.message)
        ys.append(lateral_at(res, z))
    return np.array(ys), np.abs(np.diff(ys))


def test_cut_step_refinement_converges_at_first_order():
    steps = np.array([2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4])
    ys, diffs = refinement_series(steps, lambda c: make_scene(needle__cut_step=c))
    rate = np.polyfit(np.log(steps[1:]), np.log(diffs), 1)[0]
    print(f"cut-step convergence: changes {diffs} m, fitted rate {rate:.2f}")
    assert diffs[-1] < diffs[0] / 4
    assert 0.7 < rate < 1.5


def test_cut_step_refinement_frictionless_is_exactly_first_order():
    steps = np.array([2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4])
    _, diffs = refinement_series(
        steps, lambda c: make_scene(needle__cut_step=c, needle__slip_force=0.0,
                                    needle__kinetic_friction=0.0))
    rate = np.polyfit(np.log(steps[1:]), np.log(diffs), 1)[0]
    assert rate == pytest.approx(1.0, abs=0.05)
    np.testing.assert_allclose(diffs[1:] / diffs[:-1], 0.5, atol=0.02)


def test_mesh_refinement_converges():
    areas = np.array([8.0e-6, 4.0e-6, 2.0e-6, 1.0e-6, 5.0e-7])
    _, diffs = refinement_series(
        areas, lambda a: make_scene(mesh={"kind": "triangle", "max_element_area": a,
                                          "min_angle": 28.0}))
    rate = np.polyfit(np.log(np.sqrt(areas[1:])), np.log(diffs), 1)[0]
    print(f"mesh convergence: changes {diffs} m, fitted rate {rate:.2f} in element size")
    assert diffs[-1] < diffs[0]
    assert rate > 0.3
    assert diffs[-1] < 5e-5  # 0.05 mm


def test_time_step_refinement():
    """Time-step refinement of quasi-static frames.

    Without friction the path does not depend on h at all (cuts happen at the threshold
    penetration); with stick-slip friction h only times the friction events, and the path moves
    by a few hundredths of a millimetre over a 16x range of h.
    """
    hs = np.array([0.04, 0.02, 0.01, 0.005, 0.0025])
    _, d0 = refinement_series(hs, lambda h: make_scene(needle__time_step=h, needle__slip_force=0.0,
                                                       needle__kinetic_friction=0.0))
    assert np.all(d0 < 1e-9)
    ys, d1 = refinement_series(hs, lambda h: make_scene(needle__time_step=h))
    print(f"time-step series (friction): y at z = 35 mm {ys} m, changes {d1} m")
    assert np.ptp(ys) < 1.5e-4


def test_frictionless_rule_skips_shaft_nodes_without_changing_the_result():
    scene = make_scene(needle__slip_force=0.0, needle__kinetic_friction=0.0)
    sim = simulator(scene)
    plan = InsertionPlan(0.001, 0.05, "left", 0.045)
    fast = sim.simulate(plan)
    assert fast.rules == ("cst_moderate_poisson", "frictionless_shaft")  # (auto took CST)
    assert fast.n_stuck.max() == 0 and fast.n_slipping.max() == 0
    # the full model with a vanishing friction (so the rule does not fire) gives the same path
    tiny = simulator(make_scene(needle__slip_force=1e-15, needle__kinetic_friction=1e-15))
    full = tiny.simulate(plan)
    assert full.rules == ("cst_moderate_poisson",)
    assert full.n_slipping.max() > 0
    np.testing.assert_allclose(full.path, fast.path, atol=1e-9)
