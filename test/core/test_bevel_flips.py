"""Bevel flips (issue 15): the kinematic chain of arcs and the tissue simulation with flips."""

from __future__ import annotations

import math

import numpy as np
import pytest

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


def test_mirror_symmetry_with_flips() -> None:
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
