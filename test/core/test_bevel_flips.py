"""Bevel flips (issue 15): the kinematic chain of arcs and the tissue simulation with flips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from insertion_scenes import make_scene, mirror_mesh, model_simulator, rigid_changes, simulator

from needle_planner.core import render
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.geometry import direction
from needle_planner.core.kinematic import KinematicSimulator, radius_of_curvature
from needle_planner.core.paths import InsertionPlan, InsertionStatus

BOX = np.array([[-0.2, 0.0], [0.2, 0.0], [0.2, 0.4], [-0.2, 0.4]])
THETA_D = math.radians(0.2)
CUT = 5e-4
Z0 = -0.01
Y0, THETA, DEPTH = 0.01, 0.2, 0.15
S_ENTRY = -Z0 / math.cos(THETA)  # from z = z0 to the boundary z = 0


def kin(**kw) -> KinematicSimulator:
    args = dict(boundary=BOX, deflection_angle=THETA_D, cut_step=CUT, z0=Z0)
    args.update(kw)
    return KinematicSimulator(**args)


def closed_form_chain(entry, s_entry, theta, sign, flips, depth, cut, theta_d):
    """Vertices of the discrete chain from circles (no cumulative sums of chords).

    Chord j starts at depth s_entry + (j - 1) cut and turns to the bevel side current there;
    each run of equal sides is a polygon inscribed in a circle of radius R whose tangent at
    the run's first vertex is the incoming chord heading turned by sign * theta_d / 2.
    Returns the vertices (entry first, the last full vertex possibly past the tip), the tip and
    the sides of the chords.
    """
    r = cut / (2.0 * math.sin(theta_d / 2.0))
    n_chords = math.ceil((depth - s_entry) / cut - 1e-12)
    starts = s_entry + np.arange(n_chords) * cut
    sides = np.where(np.searchsorted(np.asarray(flips, float), starts, side="right") % 2 == 0,
                     sign, -sign)
    verts = [np.asarray(entry, float)]
    psi = theta  # heading of the chord before the run
    j = 0
    while j < n_chords:
        s = int(sides[j])
        run = 1
        while j + run < n_chords and sides[j + run] == s:
            run += 1
        t0 = psi + s * theta_d / 2.0
        centre = verts[-1] + r * direction(t0 + s * math.pi / 2.0)
        for m in range(1, run + 1):
            verts.append(centre + r * direction(t0 + s * m * theta_d - s * math.pi / 2.0))
        psi = psi + s * run * theta_d
        j += run
    verts = np.array(verts)
    last = depth - starts[-1]
    tip = verts[-2] + (last / cut) * (verts[-1] - verts[-2])
    return verts, tip, sides


def continuous_chain(entry, s_entry, theta, sign, flips, depth, r):
    """Tip of the exact chain of tangent arcs of radius r, flipping at each depth in flips."""
    p, psi = np.asarray(entry, float), theta
    s_side = sign * (-1) ** sum(1 for f in flips if f <= s_entry)
    cuts = [f for f in flips if f > s_entry] + [depth]
    s_now = s_entry
    for f in cuts:
        length = f - s_now
        centre = p + r * direction(psi + s_side * math.pi / 2.0)
        psi = psi + s_side * length / r
        p = centre + r * direction(psi - s_side * math.pi / 2.0)
        s_now, s_side = f, -s_side
    return p, psi


ENTRY = np.array([Y0, Z0]) + S_ENTRY * direction(THETA)
FLIP_SETS = {
    "none": (),
    "one": (0.07,),
    "three": (0.045, 0.08, 0.121),
    "near_start": (1e-6,),  # on the straight part outside the tissue: the entry side flips
    "just_inside": (S_ENTRY + 1e-6, 0.1),
    "near_end": (0.05, DEPTH - 1e-6),
}


# ---------------------------------------------------------------------------------------------
# kinematic chain of arcs
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bevel", ["left", "right"])
@pytest.mark.parametrize("name", list(FLIP_SETS))
def test_kinematic_chain_matches_the_closed_form_chain_of_arcs(bevel: str, name: str) -> None:
    flips = FLIP_SETS[name]
    sign = 1 if bevel == "left" else -1
    res = kin().simulate_path(Y0, THETA, bevel, DEPTH, flip_depths=flips)
    assert res.status == "completed"
    verts, tip, sides = closed_form_chain(ENTRY, S_ENTRY, THETA, sign, flips, DEPTH, CUT,
                                          THETA_D)
    np.testing.assert_allclose(res.path[1], ENTRY, atol=1e-15)
    got = res.path[1:-1]  # entry and the full cut vertices
    assert got.shape[0] == verts.shape[0] - 1
    np.testing.assert_allclose(got, verts[:-1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(res.path[-1], tip, rtol=0, atol=1e-13)
    assert res.s[-1] == pytest.approx(DEPTH, abs=1e-15)
    # the side changes once per flip between the entry and the start of the last cut step
    # (a flip inside the last cut step acts on no cut)
    last_start = S_ENTRY + (sides.size - 1) * CUT
    inside = sum(1 for f in flips if S_ENTRY < f <= last_start)
    assert int(np.count_nonzero(np.diff(sides))) == inside
    if name == "near_end":
        assert inside == 1
        one = kin().simulate_path(Y0, THETA, bevel, DEPTH, flip_depths=flips[:1])
        np.testing.assert_array_equal(one.path, res.path)


@pytest.mark.parametrize("bevel", ["left", "right"])
def test_every_vertex_turns_by_theta_d_flip_vertices_included(bevel: str) -> None:
    """No kink at a flip: the channel turns by theta_d at every vertex, the side alternates."""
    flips = FLIP_SETS["three"]
    res = kin().simulate_path(Y0, THETA, bevel, DEPTH, flip_depths=flips)
    chords = np.diff(res.path[1:], axis=0)
    heading = np.arctan2(chords[:, 0], chords[:, 1])
    turn = np.diff(heading)
    np.testing.assert_allclose(np.abs(turn), THETA_D, rtol=1e-9)
    first = THETA + (1 if bevel == "left" else -1) * THETA_D
    assert heading[0] == pytest.approx(first, abs=1e-14)
    # side changes exactly at the chords starting at or after each flip depth
    starts = res.s[1:-1][1:]  # depth at the start of chords 2..k
    changes = np.flatnonzero(np.diff(np.sign(turn)) != 0) + 1
    expected = [int(np.searchsorted(starts, f, side="left")) for f in flips]
    assert changes.tolist() == expected


@pytest.mark.parametrize("bevel", ["left", "right"])
def test_chain_tends_to_tangent_arcs_at_first_order(bevel: str) -> None:
    """As d_cut -> 0 at fixed R the tip converges to the exact tangent-arc chain, O(d_cut).

    Flips on the cut-step lattice of every refinement (just before a chord start): the error
    is the entry offset theta_d / 2 of the discrete rule, first order. Flips anywhere: a flip
    acts from the next chord start, up to one cut step late, which turns the rest of the path
    by at most 2 d_cut / R; the error stays within the bound that sums these heading errors.
    """
    r = 0.12
    sign = 1 if bevel == "left" else -1
    cuts = (2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4)
    aligned = tuple(S_ENTRY + k * 2e-3 - 1e-9 for k in (15, 32, 50))
    anywhere = (0.04, 0.075, 0.11)
    for flips in (aligned, anywhere):
        exact, _ = continuous_chain(ENTRY, S_ENTRY, THETA, sign, flips, DEPTH, r)
        errors = []
        for cut in cuts:
            theta_d = 2 * math.asin(cut / (2 * r))
            res = kin(deflection_angle=theta_d, cut_step=cut).simulate_path(
                Y0, THETA, bevel, DEPTH, flip_depths=flips)
            errors.append(float(np.hypot(*(res.path[-1] - exact))))
        bound = np.array(cuts) / r * ((DEPTH - S_ENTRY) / 2 + 2 * sum(DEPTH - f for f in flips))
        assert np.all(np.array(errors) <= bound)
        if flips is aligned:
            slope = np.polyfit(np.log(cuts), np.log(errors), 1)[0]
            assert slope == pytest.approx(1.0, abs=0.02)
        assert errors[-1] < 1.5e-4  # 0.125 mm cut steps: within 0.15 mm of the exact chain


@pytest.mark.parametrize("bevel", ["left", "right"])
def test_flips_before_the_entry_are_bit_identical_to_the_fixed_bevel(bevel: str) -> None:
    """Two flips on the straight part = no flip; one = the other bevel; bit for bit."""
    ks = kin()
    other = "right" if bevel == "left" else "left"
    ref = ks.simulate_path(Y0, THETA, bevel, DEPTH)
    ref_other = ks.simulate_path(Y0, THETA, other, DEPTH)
    two = ks.simulate_path(Y0, THETA, bevel, DEPTH, flip_depths=(1e-3, 2e-3))
    one = ks.simulate_path(Y0, THETA, bevel, DEPTH, flip_depths=(1e-3,))
    np.testing.assert_array_equal(two.path, ref.path)
    np.testing.assert_array_equal(two.s, ref.s)
    np.testing.assert_array_equal(one.path, ref_other.path)
    # the default and an explicit empty list are today's call
    empty = ks.simulate_path(Y0, THETA, bevel, DEPTH, flip_depths=())
    np.testing.assert_array_equal(empty.path, ref.path)
    plan = InsertionPlan(Y0, THETA, bevel, DEPTH)
    np.testing.assert_array_equal(ks.simulate(plan).path, ref.path)


def test_kinematic_mirror_symmetry_with_flips() -> None:
    ks = kin()
    flips = FLIP_SETS["three"]
    left = ks.simulate_path(Y0, THETA, "left", DEPTH, flip_depths=flips)
    right = ks.simulate_path(Y0, THETA, "right", DEPTH, flip_depths=flips)
    p0 = np.array([Y0, Z0])
    q = direction(THETA)
    rel = right.path - p0
    mirrored = p0 + 2 * (rel @ q)[:, None] * q - rel
    np.testing.assert_allclose(left.path, mirrored, atol=1e-13)


def test_obstacle_checks_follow_the_chain() -> None:
    """A bone on the single arc is missed by the S-curve; one on the S-curve stops it."""
    flips = (0.06,)
    free = kin()
    single = free.simulate_path(Y0, THETA, "left", DEPTH)
    s_curve = free.simulate_path(Y0, THETA, "left", DEPTH, flip_depths=flips)
    # a small bone around the single arc's point at s = 0.13, away from the S-curve
    def at(res, s):
        return np.array([np.interp(s, res.s, res.path[:, 0]), np.interp(s, res.s, res.path[:, 1])])

    a, b = at(single, 0.13), at(s_curve, 0.13)
    assert np.hypot(*(a - b)) > 0.01
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * 2e-3
    bone_a, bone_b = a + square, b + square
    on_a = kin(rigid_polygons=[bone_a])
    assert on_a.simulate_path(Y0, THETA, "left", DEPTH).status == "hit_rigid"
    flipped = on_a.simulate_path(Y0, THETA, "left", DEPTH, flip_depths=flips)
    assert flipped.status == "completed"
    np.testing.assert_array_equal(flipped.path, s_curve.path)
    on_b = kin(rigid_polygons=[bone_b])
    assert on_b.simulate_path(Y0, THETA, "left", DEPTH).status == "completed"
    stop = on_b.simulate_path(Y0, THETA, "left", DEPTH, flip_depths=flips)
    assert stop.status == "hit_rigid"
    assert 0.125 < stop.s[-1] < 0.13
    # it stops on the bone's boundary, on the S-curve
    k = stop.s.size - 1
    np.testing.assert_allclose(stop.path[:k], s_curve.path[:k], atol=1e-15)
    edge = np.min(np.abs(np.abs(stop.path[-1] - b) - 2e-3))
    assert edge < 1e-12


def test_batch_numba_matches_numpy_twin_with_flips() -> None:
    rng = np.random.default_rng(11)
    bone = np.array([[0.02, 0.05], [0.04, 0.05], [0.04, 0.07], [0.02, 0.07]])
    boundary = np.array([[-0.05, 0.0], [0.05, 0.0], [0.06, 0.05], [0.04, 0.1], [-0.05, 0.09]])
    ks = KinematicSimulator(boundary, math.radians(1.0), 1e-3, -0.01, rigid_polygons=[bone],
                            fixed_edges=[2])
    y0 = rng.uniform(-0.06, 0.06, 300)
    th = rng.uniform(-0.7, 0.7, 300)
    flips = np.array([0.012, 0.03, 0.0555, 0.08])
    for bevel in ("left", "right"):
        a = ks.simulate_batch(y0, th, bevel, 0.12, use_numba=True, flip_depths=flips)
        b = ks.simulate_batch(y0, th, bevel, 0.12, use_numba=False, flip_depths=flips)
        np.testing.assert_array_equal(a.status, b.status)
        np.testing.assert_array_equal(a.n_valid, b.n_valid)
        np.testing.assert_allclose(a.points, b.points, atol=1e-14)
        np.testing.assert_allclose(a.s, b.s, atol=1e-14)
        assert len(set(a.status.tolist())) >= 3
        # each row equals its single simulation
        for i in (0, 7, 123):
            one = ks.simulate_path(y0[i], th[i], bevel, 0.12, flip_depths=flips)
            np.testing.assert_array_equal(one.path[-1], a.points[i, a.n_valid[i] - 1])


@pytest.mark.parametrize("flips, key", [
    ((0.05, 0.04), "flip_depths[1]"),
    ((0.0,), "flip_depths[0]"),
    ((DEPTH,), "flip_depths[0]"),
    ((0.02, float("nan")), "flip_depths[1]"),
    ((0.02, 0.02), "flip_depths[1]"),
    ([[0.01, 0.02]], "flip_depths"),
    ("abc", "flip_depths"),
])
def test_bad_flip_lists_are_refused_by_name(flips, key: str) -> None:
    ks = kin()
    with pytest.raises(InvalidRequestError) as err:
        ks.simulate_path(Y0, THETA, "left", DEPTH, flip_depths=flips)
    assert key in str(err.value)
    with pytest.raises(InvalidRequestError):
        ks.simulate_batch(np.array([Y0]), np.array([THETA]), "left", DEPTH, flip_depths=flips)


def test_simulate_result_carries_the_flipped_path() -> None:
    ks = kin()
    plan = InsertionPlan(Y0, THETA, "right", DEPTH, flip_depths=(0.05, 0.1))
    res = ks.simulate(plan, frame_every=10)
    ref = ks.simulate_path(Y0, THETA, "right", DEPTH, flip_depths=(0.05, 0.1))
    assert res.status is InsertionStatus.COMPLETED and res.plan == plan
    np.testing.assert_array_equal(res.path, ref.path)
    assert radius_of_curvature(CUT, THETA_D) == pytest.approx(ks.radius)


# ---------------------------------------------------------------------------------------------
# tissue simulation with flips
# ---------------------------------------------------------------------------------------------
TISSUE_FLIPS = (0.015, 0.03)  # the square test scene: entry at s = 5 mm, d = 45 mm
TISSUE_PLAN = InsertionPlan(0.0, 0.1, "left", 0.045, TISSUE_FLIPS)


def channel(res) -> np.ndarray:
    return res.path[res.entry_index:]


@pytest.fixture(scope="module")
def square_sim():
    return simulator(make_scene())


def stiff_changes(youngs_modulus: float) -> dict:
    """Stiff tissue with the square scene's cut force and friction."""
    return {"tissue__material": {"youngs_modulus": youngs_modulus, "poisson_ratio": 0.45,
                                 "density": 1000.0}}


@pytest.mark.parametrize("bevel", ["left", "right"])
def test_rigid_tissue_cuts_the_kinematic_chain_exactly(bevel: str) -> None:
    """E = 1 GPa, no cut force, no friction: the channel points are the chain's vertices."""
    scene = make_scene(**rigid_changes())
    plan = InsertionPlan(0.0, 0.1, bevel, 0.045, TISSUE_FLIPS)
    res = simulator(scene).simulate(plan)
    assert res.status is InsertionStatus.COMPLETED
    kin_res = KinematicSimulator.from_scene(scene).simulate_path(
        plan.y0, plan.theta, bevel, plan.depth, flip_depths=plan.flip_depths)
    fem, ref = channel(res), kin_res.path[1:]
    assert fem.shape[0] == ref.shape[0] > 80
    # every vertex but the kinematic tip (which stops at s = d inside its last cut step)
    np.testing.assert_allclose(fem[:-1], ref[:-1], rtol=0, atol=1e-12)
    # the two flips inside the tissue are both seen: the turn changes side twice
    chords = np.diff(fem, axis=0)
    turn = np.diff(np.arctan2(chords[:, 0], chords[:, 1]))
    assert int(np.count_nonzero(np.diff(np.sign(turn)))) == 2


def test_stiff_tissue_approaches_the_kinematic_chain_as_one_over_e() -> None:
    """With cut force and friction the channel departs from the chain by ~ 1 / E.

    Measured (square scene, plan ``TISSUE_PLAN``): the largest vertex departure is 6.30e-7 m
    at E = 1e8 Pa, 6.28e-6 m at 1e7 Pa and 6.14e-5 m at 1e6 Pa (5.5e-4 m at 1e5 Pa): linear
    in 1 / E. The bound is the measured constant at 1e8 Pa plus 10 %.
    """
    departures = []
    moduli = (1.0e8, 1.0e7, 1.0e6)
    for E in moduli:
        scene = make_scene(**stiff_changes(E))
        res = simulator(scene).simulate(TISSUE_PLAN)
        assert res.status is InsertionStatus.COMPLETED
        ref = KinematicSimulator.from_scene(scene).simulate_path(
            TISSUE_PLAN.y0, TISSUE_PLAN.theta, "left", TISSUE_PLAN.depth,
            flip_depths=TISSUE_FLIPS).path[1:]
        fem = channel(res)
        n = min(fem.shape[0], ref.shape[0]) - 1
        departures.append(float(np.max(np.hypot(*(fem[:n] - ref[:n]).T))))
    for E, dep in zip(moduli, departures, strict=True):
        assert dep < 1.1 * 6.3e-7 * (1.0e8 / E)
    ratios = np.array(departures[1:]) / np.array(departures[:-1])
    np.testing.assert_allclose(ratios, 10.0, rtol=0.05)


def test_tissue_mirror_symmetry_with_flips() -> None:
    """Left start with flips at f == mirror image of the right start with flips at f."""
    scene = make_scene(needle__cut_force=0.1)
    mesh = mirror_mesh(scene, 2 * 0.03 / 21)
    sim = model_simulator(scene, mesh)
    flips = (0.012, 0.025)
    left = sim.simulate(InsertionPlan(0.0, 0.0, "left", 0.04, flips))
    right = sim.simulate(InsertionPlan(0.0, 0.0, "right", 0.04, flips))
    assert left.status is InsertionStatus.COMPLETED and right.status is InsertionStatus.COMPLETED
    assert left.path.shape == right.path.shape
    assert np.max(np.abs(left.path[:, 0])) > 2e-4  # the S-curve does leave the axis
    np.testing.assert_allclose(left.path, right.path * np.array([-1.0, 1.0]), rtol=0, atol=1e-12)
    assert left.max_displacement == pytest.approx(right.max_displacement, rel=1e-9)
    # and the flipped path is not the fixed-bevel one
    fixed = sim.simulate(InsertionPlan(0.0, 0.0, "left", 0.04))
    assert np.hypot(*(fixed.tip_material - left.tip_material)) > 1e-3


@pytest.mark.parametrize("compiled", [True, False])
def test_flips_outside_the_tissue_are_bit_identical_to_the_fixed_bevel(square_sim, compiled):
    """The flip code path with no flip in the tissue gives today's result bit for bit."""
    sim = square_sim
    sim.use_compiled = compiled
    try:
        ref = sim.simulate(InsertionPlan(0.001, 0.1, "left", 0.03))
        other = sim.simulate(InsertionPlan(0.001, 0.1, "right", 0.03))
        two = sim.simulate(InsertionPlan(0.001, 0.1, "left", 0.03, (1e-3, 2e-3)))
        one = sim.simulate(InsertionPlan(0.001, 0.1, "left", 0.03, (1e-3,)))
        empty = sim.simulate_path(0.001, 0.1, "left", 0.03, flip_depths=())
    finally:
        sim.use_compiled = True
    for a, b in ((two, ref), (one, other), (empty, ref)):
        assert a.status is b.status and a.cuts == b.cuts
        np.testing.assert_array_equal(a.path, b.path)
        np.testing.assert_array_equal(a.s, b.s)
        np.testing.assert_array_equal(a.displacement, b.displacement)
        np.testing.assert_array_equal(a.tip_force, b.tip_force)


FLIP_CASES = {
    "default friction": ({}, InsertionPlan(0.0, 0.1, "left", 0.045, (0.015, 0.03))),
    "frictionless": ({"needle__slip_force": 0.0, "needle__kinetic_friction": 0.0},
                     InsertionPlan(0.002, -0.2, "right", 0.045, (0.0101, 0.02, 0.0433))),
    "soft, three flips": ({"tissue__material": {"youngs_modulus": 1.0e4, "poisson_ratio": 0.45,
                                                 "density": 1000.0}},
                          InsertionPlan(-0.003, 0.2, "right", 0.045, (0.012, 0.024, 0.036))),
}


@pytest.mark.parametrize("large_model", [False, True])
@pytest.mark.parametrize("name", list(FLIP_CASES))
def test_compiled_and_interpreted_runs_agree_with_flips(name, large_model):
    changes, plan = FLIP_CASES[name]
    sim = simulator(make_scene(**changes))
    if large_model:
        sim.dense_max_dofs = 10  # columns on demand along the chained corridor
    fast = sim.simulate(plan)
    assert (sim.dense_compliance() is None) == large_model
    sim.use_compiled = False
    ref = sim.simulate(plan)
    assert fast.status is ref.status is InsertionStatus.COMPLETED, (fast.message, ref.message)
    assert fast.cuts == ref.cuts and fast.steps == ref.steps
    np.testing.assert_allclose(fast.path, ref.path, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.s, ref.s, rtol=0, atol=1e-12)
    scale = max(float(np.abs(ref.displacement).max()), 1e-12)
    np.testing.assert_allclose(fast.displacement, ref.displacement, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(fast.tip_force, ref.tip_force, rtol=1e-9, atol=1e-12)
    # the flips do act: the fixed-bevel insertion ends elsewhere
    fixed = sim.simulate(InsertionPlan(plan.y0, plan.theta, plan.bevel, plan.depth))
    assert np.hypot(*(fixed.tip_material - fast.tip_material)) > 5e-4


def test_dynamic_integrator_honours_flips():
    """The implicit (interpreted) run follows the flips as the quasi-static one does."""
    scene = make_scene(needle__insertion_speed=0.01, needle__time_step=0.05,
                       mesh={"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0},
                       simulation={"integrator": "quasi_static", "rayleigh_alpha": 50.0})
    plan = InsertionPlan(0.0, 0.0, "left", 0.03, (0.015,))
    qs = simulator(scene).simulate(plan)
    im = simulator(scene, integrator="implicit").simulate(plan)
    fixed = simulator(scene, integrator="implicit").simulate(
        InsertionPlan(0.0, 0.0, "left", 0.03))
    for res in (qs, im, fixed):
        assert res.status is InsertionStatus.COMPLETED
    assert np.hypot(*(fixed.tip_material - im.tip_material)) > 5e-4
    assert np.hypot(*(qs.tip_material - im.tip_material)) < 1e-5


def test_simulate_path_takes_flip_depths_and_refuses_bad_ones(square_sim):
    res = square_sim.simulate_path(0.0, 0.1, "left", 0.045, flip_depths=TISSUE_FLIPS)
    assert res.plan == TISSUE_PLAN
    for bad, key in (((0.03, 0.015), "plan.flip_depths[1]"), ((0.05,), "plan.flip_depths[0]"),
                     ((float("nan"),), "plan.flip_depths[0]")):
        with pytest.raises(InvalidRequestError) as err:
            square_sim.simulate_path(0.0, 0.1, "left", 0.045, flip_depths=bad)
        assert key in str(err.value)


# ---------------------------------------------------------------------------------------------
# the PNG marks each flip
# ---------------------------------------------------------------------------------------------
def test_flip_markers_sit_on_the_path_at_each_flip_depth(tmp_path) -> None:
    flips = FLIP_SETS["three"]
    res = kin().simulate_path(Y0, THETA, "left", DEPTH, flip_depths=flips)
    pts = render.flip_points(res.path, res.s, flips)
    assert pts.shape == (3, 2)
    # a chord-interior point at depth f: the chain at f, found from the closed form
    verts, _, _ = closed_form_chain(ENTRY, S_ENTRY, THETA, 1, flips, DEPTH, CUT, THETA_D)
    for f, p in zip(flips, pts, strict=True):
        j = int((f - S_ENTRY) // CUT)
        frac = (f - S_ENTRY - j * CUT) / CUT
        np.testing.assert_allclose(p, verts[j] + frac * (verts[j + 1] - verts[j]), atol=1e-13)
    # a stopped insertion marks only the flips it reached
    assert render.flip_points(res.path[:50], res.s[:50], flips).shape == (0, 2)
    assert render.flip_points(res.path[:100], res.s[:100], flips).shape == (1, 2)
    fig, ax = render.new_figure()
    ax.plot(res.path[:, 0], res.path[:, 1], "-")
    handles = render.draw_flips(ax, res.path, res.s, flips)
    assert len(handles) == 1
    np.testing.assert_allclose(np.column_stack(handles[0].get_data()), pts)
    assert [t.get_text() for t in ax.texts] == ["1", "2", "3"]
    assert render.draw_flips(ax, res.path, res.s, ()) == []
    out = render.save_figure(fig, tmp_path / "flips.png")
    assert out.stat().st_size > 1000
