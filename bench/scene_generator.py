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

:func:`cluttered_scene` builds a different kind of case, after the cluttered scenes of the
kinematic peers that flip the bevel (issue 15): a 100 mm x 120 mm block of tissue, a needle of
radius R = 50 mm, and many small obstacles (about 2-4 mm across) scattered between the entry
and a target near the far side; feasibility is not built in (the planners are compared on
how many they solve). :func:`peer_like_scene` is one fixed layout of that kind.
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass

import numpy as np
import shapely

from needle_planner.core.geometry import distance_to_boundary, point_in_polygon
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.penalty import ObstacleSet, violation_integral
from needle_planner.core.planning import PlanningProblem, scene_rigid_polygons
from needle_planner.core.scene import (
    Scene,
    load_scene,
    scene_from_dict,
    scene_to_dict,
)

#: the homogeneous square scene the cluttered scenes are built from (material, needle)
_BASE_SCENE = (pathlib.Path(__file__).resolve().parents[1] / "config" / "scenes"
               / "square_three_fixed_sides.yaml")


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


# --------------------------------------------------------------------------------------------
# cluttered scenes (peers of issue 15)
# --------------------------------------------------------------------------------------------
#: cluttered tissue block [m]: y in [-W/2, W/2], z in [0, H]
CLUTTER_WIDTH = 0.100
CLUTTER_HEIGHT = 0.120
#: needle radius of curvature of the cluttered scenes [m] (the peers' R = 50 mm)
CLUTTER_RADIUS = 0.050


def _regular_polygon(rng: np.random.Generator, center: np.ndarray, radius: float) -> np.ndarray:
    """A CCW polygon of 6-8 vertices on a circle of ``radius`` [m] (a small round obstacle)."""
    k = int(rng.integers(6, 9))
    a = rng.uniform(0.0, 2 * math.pi) + np.linspace(0.0, 2 * math.pi, k, endpoint=False)
    pts = center + radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    ring = shapely.LinearRing(pts)
    return pts if ring.is_ccw else pts[::-1].copy()


def cluttered_scene(
    seed: int,
    n_obstacles: int = 40,
    radius_range: tuple[float, float] = (1.0e-3, 2.0e-3),
    target_tolerance: float = 1.0e-3,
    clearance: float = 1.0e-3,
    base: Scene | None = None,
) -> Scene:
    """A random cluttered scene: many small round obstacles between the entry and the target.

    Parameters
    ----------
    seed : int
        Random seed (the scene is reproducible).
    n_obstacles : int
        Obstacles placed (fewer if the rejection sampling runs out of room).
    radius_range : (float, float)
        Obstacle radii [m] (uniform); the default gives 2-4 mm wide obstacles.
    target_tolerance, clearance : float
        ``eps_t`` and ``eps_o`` [m] of the scene's request.
    base : Scene, optional
        Scene whose material, mesh and needle (cut step) are kept (default: the square
        scene); the needle's curvature becomes ``1 / CLUTTER_RADIUS``.

    The tissue is ``CLUTTER_WIDTH x CLUTTER_HEIGHT`` (entry side ``z = 0`` free, the other
    three fixed), the base ``z0 = -2 mm``, ``y0`` within ±10 mm, ``theta`` within ±20°,
    ``d_max = 150 mm``. The target lies at ``z`` in 85-105 mm, ``|y| <= 25 mm``; obstacles
    lie at ``z`` in 12-100 mm, keep 1.5 mm from each other and ``eps_t + eps_o + 2 mm`` from
    the target.
    """
    rng = np.random.default_rng(seed)
    base = base if base is not None else load_scene(_BASE_SCENE)
    w, h = CLUTTER_WIDTH, CLUTTER_HEIGHT
    target = np.array([rng.uniform(-0.025, 0.025), rng.uniform(0.085, 0.105)])
    obstacles: list[np.ndarray] = []
    shapes: list = []
    tries = 0
    while len(obstacles) < n_obstacles and tries < 200 * n_obstacles:
        tries += 1
        r = rng.uniform(*radius_range)
        center = np.array([rng.uniform(-0.04, 0.04), rng.uniform(0.012, 0.100)])
        if np.hypot(*(center - target)) < r + target_tolerance + clearance + 2e-3:
            continue
        poly = _regular_polygon(rng, center, r)
        shape = shapely.Polygon(poly)
        if any(shapely.distance(shape, o) < 1.5e-3 for o in shapes):
            continue
        obstacles.append(poly)
        shapes.append(shape)
    d = scene_to_dict(base)
    d["name"] = f"cluttered_{seed}"
    d["description"] = (f"{len(obstacles)} small obstacles, R = {CLUTTER_RADIUS * 1e3:g} mm "
                        f"(bench/scene_generator.cluttered_scene, seed {seed})")
    d["tissue"]["boundary"] = [[-w / 2, 0.0], [w / 2, 0.0], [w / 2, h], [-w / 2, h]]
    d["tissue"]["fixed_edges"] = [1, 2, 3]
    d["tissue"]["regions"] = []
    d["mesh"] = {"kind": "triangle", "max_element_area": 2.0e-5, "min_angle": 28.0,
                 "max_nodes": 200000, "diagonal": "alternate"}
    needle = dict(d["needle"])
    needle.pop("deflection_angle", None)
    needle["curvature"] = 1.0 / CLUTTER_RADIUS
    d["needle"] = needle
    d["insertion"] = {"z0": -0.002, "y_min": -0.010, "y_max": 0.010,
                      "theta_min": -math.radians(20.0), "theta_max": math.radians(20.0),
                      "d_max": 0.150}
    d["obstacles"] = [o.tolist() for o in obstacles]
    d["target"] = target.tolist()
    d["tolerances"] = {"target": target_tolerance, "clearance": clearance}
    return scene_from_dict(d, source=d["name"])


#: the seed of :func:`peer_like_scene` (a layout the single-arc planner cannot solve)
PEER_LIKE_SEED = 7


def peer_like_scene(target_tolerance: float = 1.0e-3, clearance: float = 1.0e-3) -> Scene:
    """One fixed cluttered layout like the peers' (R = 50 mm, 40 small obstacles)."""
    return cluttered_scene(PEER_LIKE_SEED, 40, target_tolerance=target_tolerance,
                           clearance=clearance)


def cluttered_problem(scene: Scene, **overrides) -> PlanningProblem:
    """The request of a cluttered scene (``PlanningProblem.from_scene`` with overrides)."""
    return PlanningProblem.from_scene(scene, **overrides)
