"""The constant-curvature kinematic needle: the rigid limit of the cutting rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.geometry import direction, point_in_polygon
from needle_planner.core.kinematic import (
    PARALLEL_BATCH,
    STATUS_NAMES,
    KinematicSimulator,
    radius_of_curvature,
)
from needle_planner.core.paths import InsertionPlan, InsertionResult, InsertionStatus

BOX = np.array([[-0.2, 0.0], [0.2, 0.0], [0.2, 0.4], [-0.2, 0.4]])
THETA_D = math.radians(0.2)
CUT = 5e-4


def circumcenter(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    m = 2.0 * np.array([b - a, c - a])
    rhs = np.array([b @ b - a @ a, c @ c - a @ a])
    return np.linalg.solve(m, rhs)


def sim(**kw) -> KinematicSimulator:
    args = dict(boundary=BOX, deflection_angle=THETA_D, cut_step=CUT, z0=-0.01)
    args.update(kw)
    return KinematicSimulator(**args)


@pytest.mark.parametrize("bevel", ["left", "right"])
def test_vertices_lie_on_the_circle_of_radius_r(bevel: str) -> None:
    ks = sim()
    res = ks.simulate_path(0.01, 0.2, bevel, 0.15)
    assert res.status == "completed"
    verts = res.path[1:]  # entry point and cut vertices (last one is a full cut step here)
    r = radius_of_curvature(CUT, THETA_D)
    assert r == pytest.approx(CUT / (2 * math.sin(THETA_D / 2)), rel=1e-15)
    center = circumcenter(verts[0], verts[len(verts) // 2], verts[-2])
    dist = np.hypot(*(verts[:-1] - center).T)
    assert np.max(np.abs(dist - r)) < 1e-12
    # the centre is on the bevel side: left turns toward increasing angle
    sign = 1 if bevel == "left" else -1
    tangent_angle = 0.2 + sign * THETA_D / 2
    expected_center = verts[0] + r * direction(tangent_angle + sign * math.pi / 2)
    np.testing.assert_allclose(center, expected_center, atol=1e-12)


def test_straight_part_and_entry_point() -> None:
    ks = sim()
    theta = 0.3
    res = ks.simulate_path(0.02, theta, "left", 0.1)
    p0 = np.array([0.02, -0.01])
    np.testing.assert_allclose(res.path[0], p0)
    s_entry = 0.01 / math.cos(theta)  # from z = -0.01 to the boundary z = 0
    np.testing.assert_allclose(res.path[1], p0 + s_entry * direction(theta), atol=1e-15)
    assert res.s[1] == pytest.approx(s_entry, rel=1e-14)
    # arc length parameter equals the summed segment lengths and ends at the depth
    seg = np.hypot(*np.diff(res.path, axis=0).T)
    np.testing.assert_allclose(np.diff(res.s), seg, rtol=1e-12, atol=1e-15)
    assert res.s[-1] == pytest.approx(0.1, abs=1e-15)


def test_tangent_at_entry_tends_to_insertion_direction() -> None:
    """The circle's tangent at the entry is theta + theta_d/2, which -> theta as d_cut -> 0."""
    r = 0.08
    offsets, cuts = [], []
    for cut in (2e-3, 1e-3, 5e-4, 2.5e-4):
        theta_d = 2 * math.asin(cut / (2 * r))  # same radius, finer cut steps
        ks = sim(deflection_angle=theta_d, cut_step=cut)
        res = ks.simulate_path(0.0, 0.1, "left", 0.08)
        v = res.path[1:-1]
        c = circumcenter(v[0], v[len(v) // 2], v[-1])
        radial = v[0] - c
        tangent = np.array([radial[1], -radial[0]])  # radial turned toward decreasing angle
        tangent /= np.hypot(*tangent)
        offset = math.atan2(tangent[0], tangent[1]) - 0.1
        assert offset == pytest.approx(theta_d / 2, rel=1e-6)
        offsets.append(offset)
        cuts.append(cut)
    slope = np.polyfit(np.log(cuts), np.log(offsets), 1)[0]
    assert slope == pytest.approx(1.0, abs=0.01)


def test_mirror_symmetry_about_the_insertion_axis() -> None:
    ks = sim()
    y0, theta = 0.01, 0.25
    left = ks.simulate_path(y0, theta, "left", 0.2)
    right = ks.simulate_path(y0, theta, "right", 0.2)
    p0 = np.array([y0, -0.01])
    q = direction(theta)
    rel = right.path - p0
    along = rel @ q
    mirrored = p0 + 2 * along[:, None] * q - rel
    np.testing.assert_allclose(left.path, mirrored, atol=1e-13)
    np.testing.assert_allclose(left.s, right.s, atol=1e-15)


def test_straight_line_limit() -> None:
    """Deviation from the straight line is L^2 / (2R) to first order: linear in curvature."""
    depth = 0.1
    devs, kappas = [], []
    for theta_d in (1e-3, 1e-4, 1e-5):
        ks = sim(deflection_angle=theta_d)
        res = ks.simulate_path(0.0, 0.0, "right", depth)
        devs.append(float(np.max(np.abs(res.path[:, 0]))))
        kappas.append(1.0 / radius_of_curvature(CUT, theta_d))
    slope = np.polyfit(np.log(kappas), np.log(devs), 1)[0]
    assert slope == pytest.approx(1.0, abs=1e-3)
    inside = depth - 0.01
    assert devs[-1] == pytest.approx(inside**2 * kappas[-1] / 2, rel=0.02)
    straight = sim(deflection_angle=0.0).simulate_path(0.003, 0.0, "left", depth)
    np.testing.assert_allclose(straight.path[:, 0], 0.003, atol=1e-15)


def test_stops_on_rigid_region_and_when_leaving() -> None:
    bone = np.array([[-0.05, 0.05], [0.05, 0.05], [0.05, 0.06], [-0.05, 0.06]])
    ks = sim(rigid_polygons=[bone])
    res = ks.simulate_path(0.0, 0.0, "left", 0.2)
    assert res.status == "hit_rigid"
    assert res.path[-1, 1] == pytest.approx(0.05, abs=1e-12)  # stopped on the bone's face
    assert res.s[-1] < 0.2
    # a strongly curving needle leaves the narrow tissue through its side
    narrow = np.array([[-0.01, 0.0], [0.01, 0.0], [0.01, 0.3], [-0.01, 0.3]])
    ks = KinematicSimulator(narrow, math.radians(2.0), 1e-3, -0.005)
    res = ks.simulate_path(0.0, 0.0, "left", 0.2)
    assert res.status == "left_tissue"
    assert res.path[-1, 0] == pytest.approx(0.01, abs=1e-12)
    # the same exit through an edge flagged fixed
    ks = KinematicSimulator(narrow, math.radians(2.0), 1e-3, -0.005, fixed_edges=[1])
    assert ks.simulate_path(0.0, 0.0, "left", 0.2).status == "hit_fixed_boundary"
    # a needle that never meets the tissue stays straight
    res = ks.simulate_path(0.5, 0.0, "left", 0.1)
    assert res.status == "missed_tissue"
    assert res.path.shape == (2, 2)
    np.testing.assert_allclose(res.path[-1], [0.5, 0.095])


def test_the_path_up_to_s_does_not_depend_on_inserting_further() -> None:
    ks = sim()
    short = ks.simulate_path(0.0, -0.2, "right", 0.06)
    long = ks.simulate_path(0.0, -0.2, "right", 0.12)
    k = short.s.size - 1
    np.testing.assert_allclose(long.path[:k], short.path[:k], atol=1e-15)
    tip = np.array([np.interp(0.06, long.s, long.path[:, i]) for i in range(2)])
    np.testing.assert_allclose(short.path[-1], tip, atol=1e-14)


BONE = np.array([[0.02, 0.05], [0.04, 0.05], [0.04, 0.07], [0.02, 0.07]])
BONY = np.array([[-0.05, 0.0], [0.05, 0.0], [0.06, 0.05], [0.04, 0.1], [-0.05, 0.09]])


def bony_simulator() -> KinematicSimulator:
    """A tissue with a bone inside and a fixed edge: every stop status occurs."""
    return KinematicSimulator(BONY, math.radians(1.0), 1e-3, -0.01, rigid_polygons=[BONE],
                              fixed_edges=[2])


def test_numba_kernel_matches_numpy_twin() -> None:
    rng = np.random.default_rng(3)
    ks = bony_simulator()
    y0 = rng.uniform(-0.06, 0.06, 400)
    th = rng.uniform(-0.7, 0.7, 400)
    for bevel in ("left", "right"):
        a = ks.simulate_batch(y0, th, bevel, 0.12, use_numba=True)
        b = ks.simulate_batch(y0, th, bevel, 0.12, use_numba=False)
        np.testing.assert_array_equal(a.status, b.status)
        np.testing.assert_array_equal(a.n_valid, b.n_valid)
        np.testing.assert_allclose(a.points, b.points, atol=1e-14)
        np.testing.assert_allclose(a.s, b.s, atol=1e-14)
        assert len(set(a.status.tolist())) >= 3  # the sample exercises several statuses
    # every stop point lies on the boundary or the bone
    stopped = (a.status != InsertionStatus.COMPLETED.code) & (
        a.status != InsertionStatus.MISSED_TISSUE.code)
    ends = a.points[np.arange(400), a.n_valid - 1][stopped]
    on = point_in_polygon(ends, BONY) | point_in_polygon(ends, BONE)
    assert np.all(on)


def test_batch_march_in_threads_gives_the_serial_numbers() -> None:
    """A batch of >= PARALLEL_BATCH rows (numba's threads) = the same rows marched alone."""
    rng = np.random.default_rng(4)
    ks = bony_simulator()
    n = 2 * PARALLEL_BATCH + 7
    y0, th = rng.uniform(-0.06, 0.06, n), rng.uniform(-0.7, 0.7, n)
    whole = ks.simulate_batch(y0, th, "left", 0.12)
    for r in range(0, n, 37):
        one = ks.simulate_batch(y0[r : r + 1], th[r : r + 1], "left", 0.12)
        k = int(whole.n_valid[r])
        assert int(one.n_valid[0]) == k and one.status[0] == whole.status[r]
        np.testing.assert_array_equal(one.points[0, :k], whole.points[r, :k])
        np.testing.assert_array_equal(one.s[0, :k], whole.s[r, :k])


def test_single_path_kernel_is_the_batch_row_without_repeats() -> None:
    """``simulate_path`` (one compiled call) = the batch's row, zero-length steps dropped."""
    rng = np.random.default_rng(11)
    ks = bony_simulator()
    statuses = set()
    for k in range(300):
        y0, th = rng.uniform(-0.06, 0.06), rng.uniform(-0.7, 0.7)
        depth = rng.uniform(0.0, 0.12)
        flips = tuple(np.sort(rng.uniform(0.01, depth, 2))) if k % 3 == 0 and depth > 0.02 else ()
        bevel = ("left", "right")[k % 2]
        one = ks.simulate_path(y0, th, bevel, depth, flip_depths=flips)
        for use_numba in (True, False):
            b = ks.simulate_batch(np.array([y0]), np.array([th]), bevel, depth,
                                  use_numba=use_numba, flip_depths=flips)
            n = int(b.n_valid[0])
            s = b.s[0, :n]
            keep = np.concatenate([[True], np.diff(s) > 0.0])
            tol = 0.0 if use_numba else 1e-14
            np.testing.assert_allclose(one.path, b.points[0, :n][keep], rtol=0, atol=tol)
            np.testing.assert_allclose(one.s, s[keep], rtol=0, atol=tol)
            assert one.status == InsertionStatus.from_code(int(b.status[0]))
        statuses.add(str(one.status))
    assert len(statuses) >= 3  # the sample exercises several statuses
    for bad in (math.nan, "x", 1j, np.array([0.0, 0.01])):
        with pytest.raises(InvalidRequestError, match="y0"):
            ks.simulate_path(bad, 0.0, "left", 0.05)


def test_status_codes_are_the_contract_codes() -> None:
    """One status table: the batch codes are ``paths.InsertionStatus`` codes."""
    assert STATUS_NAMES == tuple(s.value for s in InsertionStatus)
    bone = np.array([[-0.05, 0.05], [0.05, 0.05], [0.05, 0.06], [-0.05, 0.06]])
    ks = sim(rigid_polygons=[bone])
    batch = ks.simulate_batch(np.array([0.0, 0.5, -0.1]), np.zeros(3), "left", 0.2)
    got = [InsertionStatus.from_code(c) for c in batch.status]
    assert got == [InsertionStatus.HIT_RIGID, InsertionStatus.MISSED_TISSUE,
                   InsertionStatus.COMPLETED]
    assert ks.simulate_path(0.0, 0.0, "left", 0.2).status is InsertionStatus.HIT_RIGID


@pytest.mark.parametrize("every", [None, 1, 7])
def test_simulate_has_the_needle_simulator_contract(every) -> None:
    """``simulate``: an ``InsertionResult`` on ``simulate_path``'s path, framed by advance.

    Frames every ``insertion_speed * time_step`` of needle advance from the tissue entry.
    """
    ks = sim(insertion_speed=0.05, time_step=0.01)  # 0.5 mm per frame
    plan = InsertionPlan(0.01, 0.2, "left", 0.06)
    seen: list = []
    res = ks.simulate(plan, frame_every=every, callback=seen.append if every else None)
    ref = ks.simulate_path(0.01, 0.2, "left", 0.06)
    assert isinstance(res, InsertionResult) and res.ok and res.plan == plan
    np.testing.assert_array_equal(res.path, ref.path)
    np.testing.assert_array_equal(res.s, ref.s)
    assert res.entry_index == 1 and res.path[1, 1] == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_array_equal(res.tip_material, res.tip_world)  # rigid tissue
    assert res.depth == pytest.approx(0.06, abs=1e-15)
    advance = 0.05 * 0.01
    s_entry = float(res.s[1])
    assert res.steps == math.ceil((0.06 - s_entry) / advance - 1e-9)
    assert res.tip_force.shape == (res.steps,) and not np.any(res.tip_force)
    assert res.cuts == math.floor((0.06 - s_entry) / CUT + 1e-9)
    if every is None:
        assert res.frames == ()
        return
    assert list(res.frames) == seen
    idx = [f.index for f in res.frames]
    expected = sorted({*range(0, res.steps, every), res.steps - 1})
    assert idx == expected
    for f in res.frames:
        depth = min(s_entry + (f.index + 1) * advance, 0.06)
        assert f.depth == pytest.approx(depth, abs=1e-15)
        assert f.time == pytest.approx(depth / 0.05, rel=1e-15)
        tip = [np.interp(depth, res.s, res.path[:, k]) for k in range(2)]
        np.testing.assert_allclose(f.tip_material, tip, atol=1e-15)
        np.testing.assert_array_equal(f.needle_world[-1], f.tip_world)
        np.testing.assert_array_equal(f.needle_world[0], res.path[0])
        # the needle shape is the path up to the tip's depth: arc length = depth
        assert float(np.hypot(*np.diff(f.needle_world, axis=0).T).sum()) == pytest.approx(
            depth, rel=1e-9)
    np.testing.assert_allclose(res.frames[-1].tip_world, res.tip_world, atol=1e-15)


def test_simulate_stops_and_misses_like_simulate_path() -> None:
    bone = np.array([[-0.05, 0.05], [0.05, 0.05], [0.05, 0.06], [-0.05, 0.06]])
    ks = sim(rigid_polygons=[bone])
    res = ks.simulate(InsertionPlan(0.0, 0.0, "left", 0.2), frame_every=1)
    assert res.status is InsertionStatus.HIT_RIGID and not res.ok
    assert res.frames[-1].depth == pytest.approx(res.depth, abs=1e-15)
    assert res.depth < 0.2
    missed = ks.simulate(InsertionPlan(0.5, 0.0, "left", 0.1), frame_every=1)
    assert missed.status is InsertionStatus.MISSED_TISSUE
    assert missed.entry_index == -1 and missed.frames == () and missed.steps == 0
    with pytest.raises(InvalidRequestError, match="frame_every"):
        ks.simulate(InsertionPlan(0.0, 0.0, "left", 0.1), frame_every=0)
    with pytest.raises(InvalidRequestError, match="depth"):
        ks.simulate(InsertionPlan(0.0, 0.0, "left", -1.0))
