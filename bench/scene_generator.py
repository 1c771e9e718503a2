"""Random planning problems with targets that are reachable by construction.

Each case takes a base scene (tissue, rigid regions, needle, insertion limits), picks a random
kinematic plan ``(y0, theta, bevel, d)`` within the limits whose constant-curvature path stays
in the soft tissue, puts the target at its tip, and adds random convex obstacles that keep
``clearance + margin`` away from that path (about half of them placed right beside it, so the
cases are not trivially open). The construction plan is therefore feasible for the kinematic
model: a planner that fails on a case has missed a feasible plan.

Usage from a script::

    from bench.scene_generator import generate_cases
    cases = generate_cases(scene, 50, seed=1)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from needle_planner.core.geometry import distance_to_boundary, point_in_polygon
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.penalty import ObstacleSet, violation_integral
from needle_planner.core.planning import PlanningProblem, scene_rigid_polygons


@dataclass(frozen=True)
class GeneratedCase:
    """One generated problem and the kinematic plan that proves it feasible."""

    name: str
    problem: PlanningProblem
    construction_plan: InsertionPlan


def _random_convex(rng: np.random.Generator, center: np.ndarray, radius: float) -> np.ndarray:
    k = int(rng.integers(3, 8))
    angles = np.sort(rng.uniform(0.0, 2 * math.pi, k))
    radii = radius * rng.uniform(0.6, 1.0, k)
    pts = center + np.stack([radii * np.sin(angles), radii * np.cos(angles)], axis=1)
    hull = shapely.convex_hull(shapely.multipoints(pts))
    coords = np.asarray(hull.exterior.coords)[:-1]
    ring = shapely.LinearRing(coords)
    return coords if ring.is_ccw else coords[::-1].copy()


def generate_cases(
    scene,
    n: int,
    seed: int = 0,
    clearance: float = 5e-4,
    margin: float = 1e-3,
    max_obstacles: int = 4,
) -> list[GeneratedCase]:
    """``n`` random feasible problems on ``scene``'s tissue and limits.

    Parameters
    ----------
    scene : Scene
        Base scene (its own target and obstacles are replaced).
    n : int
        Number of cases.
    seed : int
        Random seed (cases are reproducible).
    clearance : float
        ``eps_o`` [m] of the generated problems.
    margin : float
        Extra distance [m] the obstacles keep from the construction path.
    max_obstacles : int
        Up to this many obstacles per case (at least one).
    """
    rng = np.random.default_rng(seed)
    ks = KinematicSimulator.from_scene(scene)
    lim = scene.insertion
    boundary = scene.tissue.boundary
    rigid = scene_rigid_polygons(scene)
    lo, hi = boundary.min(axis=0), boundary.max(axis=0)
    eps_t = float(scene.tolerances.target)
    cases: list[GeneratedCase] = []
    attempts = 0
    while len(cases) < n:
        attempts += 1
        if attempts > 200 * n:
            raise RuntimeError("could not generate enough feasible cases")
        bevel = "left" if rng.random() < 0.5 else "right"
        y0 = rng.uniform(lim.y_min, lim.y_max)
        theta = rng.uniform(lim.theta_min, lim.theta_max)
        d = rng.uniform(0.35, 0.95) * lim.d_max
        res = ks.simulate_path(y0, theta, bevel, d)
        if res.status != "completed" or res.path.shape[0] < 4:
            continue
        tip = res.path[-1]
        if distance_to_boundary(tip, boundary) < 3e-3:
            continue
        if any(bool(point_in_polygon(tip, r)) for r in rigid):
            continue
        inside = res.path[1:]
        path_line = shapely.LineString(inside)
        obstacles: list[np.ndarray] = []
        n_obs = int(rng.integers(1, max_obstacles + 1))
        tries = 0
        while len(obstacles) < n_obs and tries < 60:
            tries += 1
            radius = rng.uniform(2e-3, 7e-3)
            if rng.random() < 0.5:
                # right beside the path: a random path point pushed sideways
                k = int(rng.integers(1, inside.shape[0]))
                tangent = inside[k] - inside[k - 1]
                tangent /= max(np.hypot(*tangent), 1e-300)
                normal = np.array([tangent[1], -tangent[0]]) * (1 if rng.random() < 0.5 else -1)
                gap = clearance + margin + radius + rng.uniform(0.0, 3e-3)
                center = inside[k] + gap * normal
            else:
                center = rng.uniform(lo, hi)
            poly = _random_convex(rng, center, radius)
            shape = shapely.Polygon(poly)
            if not shapely.contains(shapely.Polygon(boundary), shape):
                continue
            if any(shapely.intersects(shape, shapely.Polygon(r)) for r in rigid):
                continue
            if shapely.distance(shape, path_line) < clearance + margin:
                continue
            if shapely.distance(shape, shapely.Point(tip)) < eps_t + 2e-3:
                continue
            if any(shapely.distance(shape, shapely.Polygon(o)) < 1e-3 for o in obstacles):
                continue
            obstacles.append(poly)
        if not obstacles:
            continue
        obs = ObstacleSet(obstacles)
        _, cmin = violation_integral(res.path, res.s, obs, clearance)
        if cmin < clearance + 0.5 * margin:
            continue
        problem = PlanningProblem(
            target=tip.copy(),
            obstacles=tuple(obstacles),
            limits=lim,
            target_tolerance=eps_t,
            obstacle_clearance=clearance,
            bevel="either",
        )
        cases.append(
            GeneratedCase(f"case{len(cases):03d}", problem, InsertionPlan(y0, theta, bevel, d))
        )
    return cases
