"""Every knob at its limits: finite results, no inverted element, bounded energy, clear statuses.

Each case is a short insertion in a coarse mesh of the 6 cm test square, so the whole suite
runs in seconds. The invariants checked on every insertion (:func:`check_insertion`):

- path, displacement and tip forces are finite;
- no element of the final displacement field is inverted;
- the tip force never exceeds the cutting threshold ``cut_force / cos(theta_d)``;
- the strain energy is finite and below the bound ``F_max * u_max`` where ``F_max`` is the
  largest total force the needle can apply (tip threshold plus, per shaft node, the slip force
  and the kinetic friction at twice the insertion speed) and ``u_max`` the largest nodal
  displacement of the insertion. For a quasi-static insertion the strain energy is
  ``f.u / 2 <= F_max u_max / 2``; the factor 2 of margin covers the overshoot of a step load
  in the dynamic integrators (undamped worst case: exactly ``F u_max``).

A run that diverges must say so (status ``diverged`` with the reason) and still return its
last valid, uninverted state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from insertion_scenes import make_scene, scene_dict

from needle_planner.core.errors import InvalidSceneError, ModelTooLargeError, NeedlePlannerError
from needle_planner.core.insertion import InsertionPlan, InsertionStatus, NeedleSimulator
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.mesh import build_mesh, mesh_report
from needle_planner.core.planning import PlanStatus, ScenePlanner
from needle_planner.core.scene import scene_from_dict

COARSE = {"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0}
DEPTH = 0.03  # [m] insertion depth of most cases (entry at 5 mm below the tissue)
CLEAR = (InsertionStatus.COMPLETED, InsertionStatus.DIVERGED)


def scene_with(**changes):
    changes.setdefault("mesh", dict(COARSE))
    return make_scene(**changes)


def force_bound(scene, depth: float) -> float:
    """Largest total force [N] the needle can put on the tissue over ``depth``."""
    n = scene.needle
    shaft_nodes = depth / n.shaft_node_spacing + 2
    tip = n.cut_force / math.cos(n.deflection_angle)
    return tip + shaft_nodes * (n.slip_force + 2.0 * n.kinetic_friction * n.insertion_speed)


def check_insertion(sim: NeedleSimulator, scene, res) -> float:
    """Assert the invariants of the module docstring; returns the strain energy [J]."""
    assert res.status in CLEAR or res.status in (
        InsertionStatus.HIT_FIXED_BOUNDARY, InsertionStatus.LEFT_TISSUE,
        InsertionStatus.HIT_RIGID), res.status
    assert np.all(np.isfinite(res.path)) and np.all(np.isfinite(res.displacement))
    assert np.all(np.isfinite(res.tip_force)) and math.isfinite(res.max_displacement)
    assert not sim.model.inverted_elements(res.displacement).any()
    n = scene.needle
    threshold = n.cut_force / math.cos(n.deflection_angle)
    if res.tip_force.size:
        assert res.tip_force.max() <= threshold * (1 + 1e-9) + 1e-15
    energy = sim.model.strain_energy(res.displacement)
    assert math.isfinite(energy) and energy >= -1e-18
    bound = force_bound(scene, res.plan.depth) * res.max_displacement
    assert energy <= bound * (1 + 1e-9) + 1e-18, (energy, bound)
    if res.status is InsertionStatus.DIVERGED:
        assert any(w in res.message for w in ("invert", "runaway", "finite", "diverg"))
    return energy


def run(scene, plan=None, integrator=None):
    sim = NeedleSimulator.from_scene(scene, integrator=integrator)
    res = sim.simulate(plan or InsertionPlan(0.0, 0.0, "left", DEPTH))
    energy = check_insertion(sim, scene, res)
    return sim, res, energy


# --------------------------------------------------------------------------------------------
# material
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("plane", ["strain", "stress"])
@pytest.mark.parametrize("nu", [0.0, 0.3, 0.49, 0.499, 0.4999])
def test_poisson_ratio_up_to_incompressible(plane, nu):
    scene = scene_with(tissue__plane=plane,
                       tissue__material={"youngs_modulus": 5.0e4, "poisson_ratio": nu,
                                         "density": 1000.0})
    _, res, _ = run(scene)
    assert res.status is InsertionStatus.COMPLETED
    assert res.max_displacement > 0


def test_plane_strain_locks_as_nu_tends_to_half_plane_stress_does_not():
    """CST elements lock in plane strain: the deformation shrinks as nu -> 0.5."""
    umax = {}
    for plane in ("strain", "stress"):
        for nu in (0.3, 0.4999):
            scene = scene_with(tissue__plane=plane, mesh={**COARSE, "element": "cst"},
                               tissue__material={"youngs_modulus": 5.0e4, "poisson_ratio": nu,
                                                 "density": 1000.0})
            umax[plane, nu] = run(scene)[1].max_displacement
    print(umax)
    assert umax["strain", 0.4999] < 0.8 * umax["strain", 0.3]
    assert umax["stress", 0.4999] > 0.8 * umax["stress", 0.3]


def test_p2_tissue_has_an_incompressible_limit_where_cst_locks():
    """As nu -> 0.5 the bulk modulus grows without bound but the response has a limit.

    Plane strain, nu = 0.499 and 0.4999 (bulk modulus 10x apart): the 6-node element's
    insertion (every invariant of :func:`check_insertion` on its whole field, mid-edge nodes
    included) changes by less than 3 %, as a discretization of the incompressible limit must;
    the CST one loses more than half of its deformation (locking: its error grows like the
    bulk modulus). Measured: P2 0.549 / 0.539 mm, CST 0.187 / 0.058 mm (issue 17).
    """
    umax = {}
    for element in ("cst", "p2"):
        for nu in (0.499, 0.4999):
            scene = scene_with(mesh={**COARSE, "element": element},
                               tissue__material={"youngs_modulus": 5.0e4, "poisson_ratio": nu,
                                                 "density": 1000.0})
            sim, res, _ = run(scene)
            assert res.status is InsertionStatus.COMPLETED and sim.element == element
            umax[element, nu] = res.max_displacement
    print(umax)
    assert umax["p2", 0.4999] == pytest.approx(umax["p2", 0.499], rel=0.03)
    assert umax["cst", 0.4999] < 0.5 * umax["cst", 0.499]
    assert umax["cst", 0.4999] < 0.2 * umax["p2", 0.4999]


@pytest.mark.parametrize("youngs", [1.0e3, 1.0e4, 1.0e5, 1.0e7, 1.0e9],
                         ids=["1kPa", "10kPa", "100kPa", "10MPa", "1GPa"])
def test_youngs_modulus_from_1kpa_to_1gpa(youngs):
    scene = scene_with(tissue__material={"youngs_modulus": youngs, "poisson_ratio": 0.45,
                                         "density": 1000.0})
    _, res, energy = run(scene)
    if youngs >= 1.0e5:
        assert res.status is InsertionStatus.COMPLETED
    if res.status is InsertionStatus.COMPLETED and youngs >= 1.0e7:
        # stiff tissue: tiny deformation, path close to the straight start of the arc
        assert res.max_displacement < 1e-5


def test_displacement_scales_as_one_over_youngs_modulus():
    """Linear elasticity at fixed forces: u_max * E is the same from 10 MPa to 1 GPa.

    (With friction: the stuck shaft nodes hold the deformation at the frame ends, where
    ``max_displacement`` is sampled; a frictionless quasi-static needle leaves none there.)
    """
    products = []
    for youngs in (1.0e7, 1.0e8, 1.0e9):
        scene = scene_with(tissue__material={"youngs_modulus": youngs, "poisson_ratio": 0.45,
                                             "density": 1000.0})
        res = run(scene, InsertionPlan(0.0, 0.0, "left", 0.02))[1]
        products.append(res.max_displacement * youngs)
    print(products)
    assert products[0] > 0
    assert np.ptp(products) < 1e-3 * np.mean(products)


BAND = [[-0.03, 0.015], [0.03, 0.015], [0.03, 0.025], [-0.03, 0.025]]


@pytest.mark.parametrize(("base", "band"), [(5.0e4, 5.0e8), (1.0e7, 1.0e3)],
                         ids=["stiff_band_x1e4", "soft_band_x1e-4"])
def test_stiffness_ratio_1e4_across_a_region_boundary(base, band):
    scene = scene_with(
        tissue__material={"youngs_modulus": base, "poisson_ratio": 0.45, "density": 1000.0},
        tissue__regions=[{"name": "band", "polygon": BAND, "youngs_modulus": band,
                          "poisson_ratio": 0.45, "density": 1000.0}])
    sim, res, _ = run(scene, InsertionPlan(0.0, 0.0, "left", 0.04))
    assert res.status in CLEAR
    # the needle crosses both interfaces (z = 15 mm and 25 mm)
    if res.status is InsertionStatus.COMPLETED:
        assert res.path[-1][1] > 0.025


# --------------------------------------------------------------------------------------------
# insertion geometry and needle parameters
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("theta", [-math.pi / 4, math.pi / 4], ids=["-45deg", "+45deg"])
@pytest.mark.parametrize("bevel", ["left", "right"])
def test_insertion_angle_at_45_degrees(theta, bevel):
    scene = scene_with(insertion__theta_min=-math.pi / 4, insertion__theta_max=math.pi / 4)
    sim, res, _ = run(scene, InsertionPlan(0.0, theta, bevel, DEPTH))
    # enters along the requested direction: first cut segment within 10 deg of theta
    seg = res.path[res.entry_index + 1] - res.path[res.entry_index]
    angle = math.atan2(seg[0], seg[1])
    assert abs(angle - theta) < math.radians(10)


def test_angle_limit_beyond_45_degrees_is_refused():
    with pytest.raises(InvalidSceneError, match="insertion.theta_max"):
        scene_with(insertion__theta_max=math.radians(46.0))


OVERSHOOT = pytest.mark.xfail(strict=True, reason=(
    "issue 12: with 5 cuts per frame a stuck node whose slip reversed earlier in the same "
    "force solve stays stuck beyond its static limit (needle_coupling's anti-cycling rule): "
    "at cut 172 a node 1 mm behind the tip holds 0.77 N against 0.05 N and the tip 1.14 N "
    "against 0.2 N, and the one-element deformation gradient there maps that cut to a "
    "material segment 8.4 % longer (the same episode, cuts 171-176, is there with the "
    "cut-point node rule, and stretched a segment 4.5 %); strict: fails loudly once it passes"))


@pytest.mark.parametrize("cut_step", [1.0e-5, pytest.param(1.0e-4, marks=OVERSHOOT), 5.0e-4,
                                      5.0e-3],
                         ids=["10um", "100um", "0.5mm", "5mm"])
def test_cut_step_from_10_micrometres_to_5_millimetres(cut_step):
    depth = 0.006 if cut_step < 1e-4 else DEPTH
    scene = scene_with(needle__cut_step=cut_step, needle__curvature=10.0,
                       needle__shaft_node_spacing=max(2.0e-3, cut_step))
    sim, res, _ = run(scene, InsertionPlan(0.0, 0.0, "left", depth))
    assert res.status is InsertionStatus.COMPLETED
    assert res.cuts > 0
    # each cut is cut_step long in the world frame, mapped to the material frame by F^-1:
    # material segments are cut_step within the tissue strain (< 5 % here)
    # (the path's last point is the continuous cut's tip, part of the way along the last cut:
    # paths.continuous_cut_path)
    seg = np.hypot(*np.diff(res.path[res.entry_index:], axis=0).T)
    assert seg.size == res.cuts
    np.testing.assert_allclose(seg[:-1], cut_step, rtol=0.05)
    assert 0.0 < seg[-1] <= 1.05 * cut_step


@pytest.mark.parametrize(("slip", "kinetic"), [(0.0, 0.0), (0.05, 1.0), (0.5, 10.0),
                                               (10.0, 100.0)],
                         ids=["frictionless", "paper", "slip_above_cut", "slip_50x_cut"])
def test_friction_from_zero_to_far_above_the_cut_force(slip, kinetic):
    scene = scene_with(needle__slip_force=slip, needle__kinetic_friction=kinetic)
    sim, res, _ = run(scene)
    assert res.status in CLEAR
    if slip == 0 and kinetic == 0:
        assert "frictionless_shaft" in res.rules
        assert res.n_stuck.sum() == 0 and res.n_slipping.sum() == 0


def test_explicit_time_step_far_above_stability_is_substepped():
    scene = scene_with(simulation={"integrator": "explicit", "rayleigh_alpha": 10.0,
                                   "max_substeps": 20000})
    sim, res, _ = run(scene, InsertionPlan(0.0, 0.0, "left", 0.01))
    stab = sim.integrator.stability
    print(f"explicit: h = {stab.time_step} s, stable dt = {stab.dt_critical:.3e} s, "
          f"{res.substeps} sub-steps")
    assert stab.time_step > 10 * stab.dt_critical  # the frame is far above the limit
    assert res.substeps == sim.integrator.substeps
    assert res.substeps * stab.dt_critical * stab.safety >= stab.time_step * (1 - 1e-12)
    assert res.status is InsertionStatus.COMPLETED


def test_explicit_substeps_above_the_cap_is_a_clear_error():
    scene = scene_with(simulation={"integrator": "explicit", "max_substeps": 3})
    with pytest.raises(ModelTooLargeError, match="max_substeps") as info:
        NeedleSimulator.from_scene(scene)
    assert "simulation.time_step" in str(info.value)


# --------------------------------------------------------------------------------------------
# scale and mesh quality
# --------------------------------------------------------------------------------------------
def scaled_scene(f: float):
    """The test square with every length times ``f`` and forces times ``f**2``.

    Thickness is a length too, so stresses are unchanged and the solution is similar:
    ``u(f X) = f u(X)``; friction coefficients [N s/m] scale with ``f`` (speed scales with
    ``f``). The regular mesh keeps the mesh similar exactly.
    """
    d = scene_dict(mesh={"kind": "regular", "spacing": 0.004 * f})
    t = d["tissue"]
    t["boundary"] = [[f * y, f * z] for y, z in t["boundary"]]
    t["thickness"] *= f
    n = d["needle"]
    for k in ("cut_step", "contact_radius", "shaft_node_spacing", "insertion_speed"):
        n[k] *= f
    n["curvature"] /= f
    n["cut_force"] *= f * f
    n["slip_force"] *= f * f
    n["kinetic_friction"] *= f
    ins = d["insertion"]
    for k in ("z0", "y_min", "y_max", "d_max"):
        ins[k] *= f
    return scene_from_dict(d, source="scaled")


@pytest.mark.parametrize("size", [1.0e-3, 1.0], ids=["1mm", "1m"])
def test_very_small_and_very_large_scenes_are_similar(size):
    f = size / 0.06
    base, big = scaled_scene(1.0), scaled_scene(f)
    plan = InsertionPlan(0.0, 0.1, "left", DEPTH)
    _, r0, e0 = run(base, plan)
    _, r1, e1 = run(big, InsertionPlan(0.0, 0.1, "left", DEPTH * f))
    assert r1.status is r0.status is InsertionStatus.COMPLETED
    assert r1.path.shape == r0.path.shape
    np.testing.assert_allclose(r1.path / f, r0.path, atol=1e-9 * 0.06)
    assert r1.max_displacement / f == pytest.approx(r0.max_displacement, rel=1e-6)
    # energy = force x length: f**3
    assert e1 / f**3 == pytest.approx(e0, rel=1e-6)


@pytest.mark.parametrize("min_angle", [0.0, 20.7, 34.0], ids=["none", "20.7deg", "34deg"])
def test_meshes_at_the_minimum_angle(min_angle):
    scene = scene_with(mesh={"kind": "triangle", "max_element_area": 1.6e-5,
                             "min_angle": min_angle})
    report = mesh_report(build_mesh(scene))
    assert report.min_angle_deg >= min_angle - 1e-6
    _, res, _ = run(scene)
    assert res.status is InsertionStatus.COMPLETED


def test_stretched_grid_of_six_degree_elements():
    """A hand-made mesh of slivers (aspect 10:1, smallest angle 5.7 deg) on the path."""
    from insertion_scenes import HALF_WIDTH, HEIGHT

    from needle_planner.core.mesh import TissueMesh

    scene = scene_with()
    ys = np.linspace(-HALF_WIDTH, HALF_WIDTH, 11)
    zs = np.linspace(0.0, HEIGHT, 101)
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    pts = np.column_stack([Y.ravel(), Z.ravel()])
    nz = len(zs)
    tris = []
    for i in range(len(ys) - 1):
        for j in range(nz - 1):
            a, b, c, e = i * nz + j, (i + 1) * nz + j, (i + 1) * nz + j + 1, i * nz + j + 1
            tris += [[a, b, c], [a, c, e]]
    tris = np.array(tris, dtype=np.int64)
    m = len(tris)
    tol = 1e-12
    fixed = ((np.abs(np.abs(pts[:, 0]) - HALF_WIDTH) < tol) | (np.abs(pts[:, 1] - HEIGHT) < tol))
    ring_edges = np.zeros((0, 2), dtype=np.int64)
    sliver = TissueMesh(
        nodes=pts, elements=tris, element_region=np.zeros(m, np.int64),
        region_names=("tissue",), youngs_modulus=np.full(m, 5.0e4),
        poisson_ratio=np.full(m, 0.45), density=np.full(m, 1000.0),
        rigid_elements=np.zeros(m, bool), fixed_nodes=fixed, boundary_edges=ring_edges,
        boundary_edge_fixed=np.zeros(0, bool))
    assert mesh_report(sliver).min_angle_deg == pytest.approx(math.degrees(math.atan(0.1)),
                                                              abs=1e-6)
    sim = NeedleSimulator.from_scene(scene, mesh=sliver)
    res = sim.simulate(InsertionPlan(0.001, 0.0, "left", DEPTH))
    check_insertion(sim, scene, res)
    assert res.status is InsertionStatus.COMPLETED


# --------------------------------------------------------------------------------------------
# planning requests at the edges
# --------------------------------------------------------------------------------------------
def kinematic_planner(scene):
    kin = KinematicSimulator.from_scene(scene)
    return ScenePlanner(scene, simulator=kin, seed_simulator=kin)


BONE = {"name": "bone", "polygon": [[0.01, 0.045], [0.025, 0.045], [0.025, 0.055],
                                    [0.01, 0.055]], "rigid": True}


@pytest.mark.parametrize(("target", "status"), [
    # out of reach (65 mm from the base line, d_max 50 mm): the best plan, reported as such
    ([0.0, 0.06], PlanStatus.INFEASIBLE),  # on the fixed top edge
    ([-0.03, 0.06], PlanStatus.INFEASIBLE),  # the top-left corner
    # 20 mm to the side within 5 mm of depth: beyond the angle limits
    ([0.03, 0.0], PlanStatus.INFEASIBLE),  # the bottom-right corner (on the entry side)
    ([0.0, 0.0], PlanStatus.SUCCESS),  # on the free entry edge, in front of the probe
    ([0.0, 0.07], PlanStatus.INVALID_TARGET_OUTSIDE_TISSUE),
    ([0.0175, 0.05], PlanStatus.INVALID_TARGET_IN_RIGID),
], ids=["on_top_edge", "top_left_corner", "bottom_right_corner", "on_entry_edge", "outside",
        "in_rigid"])
def test_targets_on_the_boundary_in_a_corner_and_in_a_rigid_region(target, status):
    scene = scene_with(tissue__regions=[BONE])
    planner = kinematic_planner(scene)
    result = planner.plan(planner.problem(target=np.array(target)))
    print(target, result.status.name, result.message)
    assert result.status is status
    eps_t = scene.tolerances.target
    if status.name.startswith("INVALID"):
        assert result.plan is None and not result.feasible
    elif status is PlanStatus.INFEASIBLE:
        assert result.plan is not None and "target" in result.violated
        assert result.tip_error > eps_t
    else:
        assert result.feasible and result.tip_error <= eps_t
        assert np.hypot(*(result.path[-1] - target)) <= eps_t


def test_obstacle_touching_the_entry_edge_is_avoided_or_reported():
    # a 4 mm wide obstacle standing on the entry edge right in front of the probe position
    block = [[-0.002, 0.0], [0.002, 0.0], [0.002, 0.006], [-0.002, 0.006]]
    scene = scene_with(target=[0.0079, 0.0369], obstacles=[block])
    result = kinematic_planner(scene).plan()
    assert result.status in (PlanStatus.SUCCESS, PlanStatus.INFEASIBLE)
    if result.status is PlanStatus.SUCCESS:
        assert result.min_clearance >= scene.tolerances.clearance


def test_obstacle_covering_the_whole_entry_window_is_infeasible():
    wall = [[-0.02, 0.0], [0.02, 0.0], [0.02, 0.004], [-0.02, 0.004]]
    scene = scene_with(target=[0.0079, 0.0369], obstacles=[wall])
    result = kinematic_planner(scene).plan()
    assert result.status is PlanStatus.INFEASIBLE
    assert "clearance" in result.violated
    assert result.min_clearance < 0


def test_bad_scene_knobs_raise_errors_naming_the_key():
    for changes, key in (
        ({"tissue__material": {"youngs_modulus": -1.0, "poisson_ratio": 0.45,
                               "density": 1000.0}}, "youngs_modulus"),
        ({"tissue__material": {"youngs_modulus": 1e4, "poisson_ratio": 0.5,
                               "density": 1000.0}}, "poisson_ratio"),
        ({"needle__cut_step": 0.0}, "cut_step"),
    ):
        with pytest.raises(NeedlePlannerError, match=key):
            NeedleSimulator.from_scene(scene_with(**changes))
