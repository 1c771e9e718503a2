"""Exact clearance (issue 18): no obstacle thinner than a sample step is missed.

The red team's worst finding: a 1 um wall spanning the tissue in front of the target, eps_o = 0,
``plan --fidelity kinematic --method paper`` returned SUCCESS, ``feasible: true`` and
``min_clearance`` +2.07e-6 m for a path crossing the wall (clearance was sampled, and the
sample step never goes below 1e-5 m). The verdict is now exact on the polyline.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from needle_planner.core import scene as sc
from needle_planner.core.penalty import (
    PENETRATION_SAMPLES,
    ObstacleSet,
    default_sample_step,
    penalty_objective,
    refine_path,
    violation_integral,
)
from needle_planner.core.planning import PlanStatus, ScenePlanner

THICKNESS = 1e-6  # [m]
#: [m], between the insertion and the default scene's target (z = 53 mm), off the 10 um grid
#: of the clearance samples of a straight path from z = 0 (so they fall on both sides)
WALL_Z = 0.045 + 3.3e-6


def wall(y_lo: float = -0.049, y_hi: float = 0.049, z: float = WALL_Z,
         t: float = THICKNESS) -> np.ndarray:
    return np.array([[y_lo, z], [y_hi, z], [y_hi, z + t], [y_lo, z + t]])


def straight(y: float, z0: float, z1: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    z = np.linspace(z0, z1, n)
    return np.column_stack([np.full(n, y), z]), z - z0


def seg_seg_distance(p0, p1, q0, q1) -> float:
    """Brute-force distance between two closed segments (0 if they cross)."""
    def ps(p, a, b):
        e = b - a
        ee = float(e @ e)
        t = 0.0 if ee == 0.0 else min(max(float((p - a) @ e) / ee, 0.0), 1.0)
        return float(np.hypot(*(p - a - t * e)))

    def cross(u, v):
        return u[0] * v[1] - u[1] * v[0]

    r, s = p1 - p0, q1 - q0
    den = cross(r, s)
    if den != 0.0:
        t = cross(q0 - p0, s) / den
        u = cross(q0 - p0, r) / den
        if 0.0 <= t <= 1.0 and 0.0 <= u <= 1.0:
            return 0.0
    return min(ps(p0, q0, q1), ps(p1, q0, q1), ps(q0, p0, p1), ps(q1, p0, p1))


# --------------------------------------------------------------------------------------------
# the polyline verdict
# --------------------------------------------------------------------------------------------
def test_path_through_a_one_micron_wall_has_negative_clearance():
    obs = ObstacleSet([wall()])
    path, s = straight(0.0, 0.0, 0.06, 121)  # 0.5 mm steps, a vertex 0.5 mm before the wall
    # the sampled clearance misses the wall: every sample is outside it
    step = default_sample_step(obs, 0.0)
    assert step >= 1e-5 > THICKNESS
    pts, _ = refine_path(path, s, step)
    assert obs.signed_clearance(pts).min() > 0.0
    # the exact verdict: the path crosses the wall; deepest point half the thickness inside
    c = obs.polyline_clearance(path)
    assert c == pytest.approx(-0.5 * THICKNESS, rel=1e-6)
    for use_numba in (True, False):
        viol, cmin = violation_integral(path, s, obs, 0.0, use_numba=use_numba)
        assert cmin == pytest.approx(-0.5 * THICKNESS, rel=1e-6)
    value = penalty_objective(path, s, np.array([0.0, 0.053]), obs, 1e-3, 0.0, 1.0)
    assert value.min_clearance < 0.0


def test_clearance_stops_at_the_depth():
    obs = ObstacleSet([wall()])
    path, s = straight(0.0, 0.0, 0.06, 121)
    _, before = violation_integral(path, s, obs, 0.0, depth=WALL_Z - 2e-3)
    assert before == pytest.approx(2e-3, rel=1e-6)  # exact: the tip is 2 mm short of the wall
    _, through = violation_integral(path, s, obs, 0.0, depth=WALL_Z + 2e-3)
    assert through < 0.0


def test_oblique_crossing_penetration_is_the_half_thickness():
    obs = ObstacleSet([wall()])
    path = np.array([[-0.01, 0.0], [0.01, 0.09]])
    # the deepest point of a chord across a slab is on the slab's mid-plane: t/2 inside
    assert obs.polyline_clearance(path) == pytest.approx(-0.5 * THICKNESS, rel=1e-3)


def test_passing_a_wall_end_gives_the_exact_gap():
    gap = 3e-6  # [m], far below the sample step
    obs = ObstacleSet([wall(y_lo=0.0, y_hi=0.03)])
    path, _ = straight(-gap, 0.0, 0.06, 7)  # 1 cm steps
    assert obs.polyline_clearance(path) == pytest.approx(gap, rel=1e-9)
    # symmetric in the direction of travel
    assert obs.polyline_clearance(path[::-1]) == pytest.approx(gap, rel=1e-9)


def test_touching_the_boundary_is_zero_and_inside_is_negative():
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    obs = ObstacleSet([sq])
    assert obs.polyline_clearance(np.array([[-1.0, 0.0], [1.0, 2.0]])) == 0.0  # a corner
    assert obs.polyline_clearance(np.array([[-1.0, 0.0], [2.0, 0.0]])) == 0.0  # along an edge
    # a chord through the middle of the unit square: 0.5 deep
    c = obs.polyline_clearance(np.array([[-1.0, 0.5], [2.0, 0.5]]))
    assert c == pytest.approx(-0.5, abs=0.5 / PENETRATION_SAMPLES)
    # a polyline that ends inside, 0.2 from the nearest edge
    c = obs.polyline_clearance(np.array([[-1.0, 0.2], [0.5, 0.2]]))
    assert c == pytest.approx(-0.2, abs=1e-12)


def test_no_obstacles_and_single_points():
    assert ObstacleSet([]).polyline_clearance(np.array([[0.0, 0.0], [1.0, 1.0]])) == math.inf
    obs = ObstacleSet([wall()])
    one = obs.polyline_clearance(np.array([[0.0, 0.0], [0.0, 0.0]]))
    assert one == pytest.approx(WALL_Z, rel=1e-12)


def test_non_finite_path_points_are_ignored():
    obs = ObstacleSet([wall()])
    path, _ = straight(0.0, 0.0, 0.06, 13)
    bad = path.copy()
    bad[-3:] = np.nan
    assert obs.polyline_clearance(bad) == obs.polyline_clearance(path[:-3])
    assert obs.polyline_clearance(np.full((4, 2), np.nan)) == math.inf


def test_outside_clearance_equals_brute_force_segment_distances():
    rng = np.random.default_rng(18)
    for _ in range(40):
        k = int(rng.integers(3, 7))
        ang = np.sort(rng.uniform(0.0, 2.0 * math.pi, k))
        r = rng.uniform(0.05, 0.2, k)
        c = rng.uniform(0.3, 0.7, 2)
        poly = c + np.column_stack([r * np.sin(ang), r * np.cos(ang)])
        poly = poly[::-1]  # CCW in (y, z)
        path = np.cumsum(rng.normal(0.0, 0.05, (12, 2)), axis=0)
        obs = ObstacleSet([poly])
        exact = obs.polyline_clearance(path)
        brute = min(seg_seg_distance(path[i], path[i + 1], poly[j], poly[(j + 1) % k])
                    for i in range(len(path) - 1) for j in range(k))
        if brute > 0.0:
            assert exact == pytest.approx(brute, rel=1e-9, abs=1e-15)
        else:
            assert exact <= 0.0


def test_exact_verdict_is_never_above_the_samples():
    obs = ObstacleSet([wall(), wall(z=0.02, y_lo=-0.01, y_hi=0.002, t=2e-3)])
    rng = np.random.default_rng(5)
    for _ in range(30):
        y = rng.uniform(-0.02, 0.02)
        path, s = straight(y, 0.0, 0.06, int(rng.integers(2, 200)))
        _, sampled = violation_integral(path, s, obs, 0.0, max_step=1e-4, use_numba=False)
        pts, _ = refine_path(path, s, 1e-4)
        assert sampled <= obs.signed_clearance(pts).min() + 1e-15


def test_polyline_clearance_cost_is_bounded():
    obs = ObstacleSet(sc.load_scene(sc.default_scene_path()).obstacles)
    path, _ = straight(0.0, 0.0, 0.08, 400)
    obs.polyline_clearance(path)
    t0 = time.perf_counter()
    for _ in range(200):
        obs.polyline_clearance(path)
    per_call = (time.perf_counter() - t0) / 200
    assert per_call < 2e-3, per_call


# --------------------------------------------------------------------------------------------
# the plan (issue 18's reproduction)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def thin_wall_planner():
    scene = sc.load_scene(sc.default_scene_path())
    planner = ScenePlanner.from_scene(scene, "kinematic", method="paper")
    problem = planner.problem(obstacles=(*scene.obstacles, wall()), obstacle_clearance=0.0)
    return planner, problem


@pytest.mark.parametrize("method", ["paper", "default"])
def test_thin_wall_plan_is_infeasible(thin_wall_planner, method):
    planner, problem = thin_wall_planner
    res = planner.plan(problem, method=method)
    assert res.status == PlanStatus.INFEASIBLE, res.message
    assert not res.feasible
    assert "clearance" in res.violated
    assert res.min_clearance < 0.0
    assert res.min_clearance == pytest.approx(-0.5 * THICKNESS, rel=1e-3)
    # the reported path really crosses the wall: its points lie on both sides
    z = res.path[:, 1]
    assert z.min() < WALL_Z and z.max() > WALL_Z + THICKNESS
