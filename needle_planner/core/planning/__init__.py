"""Insertion planning (paper §IV): locally optimal, verified plans ``X = (y0, theta, b, d)``.

Problem: given a target ``t``, polygonal obstacles, limits ``y_min <= y0 <= y_max``,
``theta_min <= theta <= theta_max``, ``0 <= d <= d_max``, a target tolerance ``eps_t`` and a
clearance ``eps_o``, find the plan of minimal insertion depth ``d`` whose simulated tip
``p_d`` lies within ``eps_t`` of ``t`` and whose path keeps ``c_s >= eps_o`` from every obstacle.

Two methods (see ``docs/planner.md`` for the full description and measured numbers):

``method="paper"``
    The paper's penalty method, faithfully: ``d`` implied by the path point nearest the target
    after simulating to ``d_max``; penalty objective ``f̂`` (:mod:`.penalty`); gradient descent
    over ``(y0, theta)`` with the limits enforced by projection every iteration; 4 unconstrained
    problems of 10 iterations, ``mu`` multiplied by 10 after each; derivatives by translating the
    simulated path by ``Δy0`` and rotating it about ``p0`` by ``Δθ`` (no re-simulation); one start
    (the middle of the limits); bevels optimized separately. Step size: backtracking Armijo on
    the path-transform model (the paper gives none), one simulation per iteration.

``method="default"``
    Global seeding on the constant-curvature kinematic model over a dense ``(y0, theta)`` grid,
    continuous refinement of the best distinct seeds on that model (minimize ``d`` along the
    curve of plans through the target, subject to the clearance), then *space mapping* onto
    the deforming-tissue simulation: the difference ``δ(s)`` between the simulated and the
    kinematic path of the current plan corrects the kinematic model, which is re-optimized;
    repeated until the simulated tip is on target. A few simulations per bevel, not ~40.

Whatever the method, the returned plan is re-simulated with ``verify_simulator`` and the tip
error, minimum clearance and ``feasible`` come from that re-simulation only.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np

from needle_planner.core.errors import InvalidRequestError, NeedlePlannerError
from needle_planner.core.geometry import normalize_polygon, point_in_polygon, rotate_points
from needle_planner.core.paths import BEVELS, InsertionPlan, PathSimulator
from needle_planner.core.penalty import (
    ObstacleSet,
    default_sample_step,
    path_first_within,
    path_point_nearest,
    penalty_objective,
    violation_integral,
)

logger = logging.getLogger(__name__)

#: simulation stability range of the insertion angle (paper §III-C) [rad]
THETA_STABLE = math.radians(45.0)


# --------------------------------------------------------------------------------------------
# request and result
# --------------------------------------------------------------------------------------------
class PlanStatus(enum.IntEnum):
    """Outcome of a planning request (0 is never used, so an unset field never reads as ok)."""

    SUCCESS = 1
    INFEASIBLE = 2
    TIMEOUT = 3
    CANCELLED = 4
    INVALID_TARGET_OUTSIDE_TISSUE = 10
    INVALID_TARGET_IN_OBSTACLE = 11
    INVALID_TARGET_IN_RIGID = 12
    INVALID_LIMITS = 13
    INVALID_D_MAX = 14
    INVALID_OBSTACLES = 15
    INVALID_TOLERANCE = 16
    INVALID_REQUEST = 17


STATUS_MESSAGES: dict[PlanStatus, str] = {
    PlanStatus.SUCCESS: "feasible plan found and verified by re-simulation",
    PlanStatus.INFEASIBLE: "no feasible plan found; the best plan found violates a constraint",
    PlanStatus.TIMEOUT: "planning-time budget exhausted; best plan so far returned",
    PlanStatus.CANCELLED: "planning cancelled; best plan so far returned",
    PlanStatus.INVALID_TARGET_OUTSIDE_TISSUE: "the target lies outside the tissue",
    PlanStatus.INVALID_TARGET_IN_OBSTACLE: "the target lies inside an obstacle",
    PlanStatus.INVALID_TARGET_IN_RIGID: "the target lies inside a rigid region",
    PlanStatus.INVALID_LIMITS: "insertion limits out of order, not finite, or outside ±45°",
    PlanStatus.INVALID_D_MAX: "d_max must be a finite positive length",
    PlanStatus.INVALID_OBSTACLES: "an obstacle is degenerate, self-intersecting or overlapping",
    PlanStatus.INVALID_TOLERANCE: "tolerances must be finite, eps_t > 0 and eps_o >= 0",
    PlanStatus.INVALID_REQUEST: "malformed request (missing/NaN target, bad bevel or budget)",
}


@dataclass(frozen=True)
class PlanningProblem:
    """A planning request.

    Attributes
    ----------
    target : ndarray
        ``(2,)`` target ``t`` [m], material frame.
    obstacles : tuple of ndarray
        Polygons [m] the path must keep ``obstacle_clearance`` away from.
    limits : InsertionLimits
        ``z0, y_min, y_max, theta_min, theta_max, d_max``.
    target_tolerance : float
        ``eps_t`` [m] (> 0).
    obstacle_clearance : float
        ``eps_o`` [m] (>= 0).
    bevel : str
        ``"left"``, ``"right"`` or ``"either"`` (plan both, return the shorter feasible one).
    max_planning_time : float
        Budget [s] of the search; ``<= 0`` or ``inf`` means no budget. The final verification
        simulation always runs (a plan is never returned unverified).
    """

    target: Any
    obstacles: tuple = ()
    limits: Any = None
    target_tolerance: float = 1e-3
    obstacle_clearance: float = 0.0
    bevel: str = "either"
    max_planning_time: float = math.inf

    @classmethod
    def from_scene(cls, scene: Any, **overrides: Any) -> "PlanningProblem":
        """The request a scene describes (target, obstacles, limits, tolerances), overridable."""
        values = dict(
            target=None if scene.target is None else np.asarray(scene.target, dtype=float),
            obstacles=tuple(scene.obstacles),
            limits=scene.insertion,
            target_tolerance=float(scene.tolerances.target),
            obstacle_clearance=float(scene.tolerances.clearance),
        )
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True)
class BevelSummary:
    """Verified best plan of one bevel (``plan`` is None if that bevel was not searched)."""

    bevel: str
    plan: InsertionPlan | None
    feasible: bool
    tip_error: float
    min_clearance: float
    violated: tuple[str, ...]
    path: np.ndarray
    s: np.ndarray


@dataclass(frozen=True)
class PlanResult:
    """Result of :func:`plan_insertion` (always returned; only programming errors raise).

    Attributes
    ----------
    status : PlanStatus
    message : str
    feasible : bool
        True only if the verification re-simulation meets every constraint.
    plan : InsertionPlan or None
        Best plan (None only for invalid requests or when nothing was evaluated).
    path, s : ndarray
        Verified material path to depth ``plan.d`` and its arc lengths (empty if no plan).
    tip_error : float
        ``||p_d - t||`` [m] of the verification (nan if no plan).
    min_clearance : float
        Smallest signed obstacle clearance [m] on the verified path (inf without obstacles).
    violated : tuple of str
        Constraint names violated by the verified plan: ``"target"``, ``"clearance"``,
        ``"insertion:<status>"`` (the insertion stopped before ``d``), ``"limits"``.
    simulations : int
        Calls of the simulator and of the verify simulator.
    seed_evaluations : int
        Calls of the (cheap) seed model.
    iterations : int
    wall_time_s : float
    straight_reachable : bool
        Whether a straight rigid needle within the limits could reach the target within
        ``eps_t`` keeping the clearance.
    per_bevel : dict
        ``bevel -> BevelSummary`` for every bevel searched.
    method : str
    """

    status: PlanStatus
    message: str
    feasible: bool
    plan: InsertionPlan | None
    path: np.ndarray
    s: np.ndarray
    tip_error: float
    min_clearance: float
    violated: tuple[str, ...]
    simulations: int
    seed_evaluations: int
    iterations: int
    wall_time_s: float
    straight_reachable: bool
    per_bevel: dict = field(default_factory=dict)
    method: str = "default"


@dataclass(frozen=True)
class IterationInfo:
    """Progress passed to the per-iteration callback."""

    iteration: int
    bevel: str
    best_cost: float  # best d [m] of a feasible candidate, else inf
    best_plan: InsertionPlan | None
    elapsed_s: float
    simulations: int


class PlanningCancelled(Exception):  # noqa: N818 (name fixed by the API contract)
    """Raise from the callback (or return True) to cancel planning; CANCELLED is returned."""


class _StopError(Exception):
    def __init__(self, status: PlanStatus) -> None:
        super().__init__(status.name)
        self.status = status


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------
def _finite(*values: Any) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError, OverflowError):
        return False


def validate_problem(
    problem: PlanningProblem,
    tissue_boundary: np.ndarray,
    rigid_polygons: Sequence[np.ndarray] = (),
) -> tuple[PlanStatus, str] | None:
    """Check a request; None if valid, else ``(INVALID_* status, message)``.

    The checks, in order: bevel and budget, target given and finite, limits (``d_max``
    positive; finite, in order, theta within ±45°), tolerances, obstacles (valid simple
    polygons, not overlapping), then the target against the tissue, rigid regions and
    obstacles. The normalized (CCW) obstacles come from :func:`normalized_obstacles`.
    """
    p = problem
    if p.bevel not in ("left", "right", "either"):
        msg = f"bevel must be left, right or either (got {p.bevel!r})"
        return PlanStatus.INVALID_REQUEST, msg
    if not _finite(p.max_planning_time) and not (
        isinstance(p.max_planning_time, (int, float)) and p.max_planning_time == math.inf
    ):
        return PlanStatus.INVALID_REQUEST, f"max_planning_time is {p.max_planning_time!r}"
    if p.target is None:
        return PlanStatus.INVALID_REQUEST, "no target given"
    try:
        target = np.asarray(p.target, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        return PlanStatus.INVALID_REQUEST, f"target is not a point: {p.target!r}"
    if target.shape != (2,) or not np.all(np.isfinite(target)):
        msg = f"target must be 2 finite numbers (got {p.target!r})"
        return PlanStatus.INVALID_REQUEST, msg
    lim = p.limits
    if lim is None:
        return PlanStatus.INVALID_LIMITS, "no insertion limits given"
    if not _finite(lim.d_max) or lim.d_max <= 0.0:
        msg = f"d_max must be positive and finite (got {lim.d_max!r})"
        return PlanStatus.INVALID_D_MAX, msg
    if not _finite(lim.z0, lim.y_min, lim.y_max, lim.theta_min, lim.theta_max):
        return PlanStatus.INVALID_LIMITS, f"limits must be finite numbers (got {lim!r})"
    if lim.y_min > lim.y_max:
        return PlanStatus.INVALID_LIMITS, f"y_min {lim.y_min} > y_max {lim.y_max}"
    if lim.theta_min > lim.theta_max:
        msg = f"theta_min {lim.theta_min} > theta_max {lim.theta_max}"
        return PlanStatus.INVALID_LIMITS, msg
    if lim.theta_min < -THETA_STABLE - 1e-12 or lim.theta_max > THETA_STABLE + 1e-12:
        return (
            PlanStatus.INVALID_LIMITS,
            f"theta limits [{math.degrees(lim.theta_min):.3g}°, "
            f"{math.degrees(lim.theta_max):.3g}°]"
            " exceed the simulation's stability range ±45°"
        )
    if not _finite(p.target_tolerance, p.obstacle_clearance):
        return PlanStatus.INVALID_TOLERANCE, "tolerances must be finite numbers"
    if p.target_tolerance <= 0.0:
        return PlanStatus.INVALID_TOLERANCE, f"eps_t must be > 0 (got {p.target_tolerance})"
    if p.obstacle_clearance < 0.0:
        return PlanStatus.INVALID_TOLERANCE, f"eps_o must be >= 0 (got {p.obstacle_clearance})"
    obstacles = []
    for i, o in enumerate(p.obstacles):
        try:
            obstacles.append(normalize_polygon(o, f"obstacles[{i}]", error=InvalidRequestError))
        except NeedlePlannerError as exc:
            return PlanStatus.INVALID_OBSTACLES, str(exc)
        except OverflowError:
            return PlanStatus.INVALID_OBSTACLES, f"obstacles[{i}] has a number beyond float range"
    if len(obstacles) > 1:
        import shapely

        shapes = [shapely.Polygon(o) for o in obstacles]
        for i in range(len(shapes)):
            for j in range(i + 1, len(shapes)):
                area = shapes[i].intersection(shapes[j]).area
                if area > 1e-12 * min(shapes[i].area, shapes[j].area):
                    return (
                        PlanStatus.INVALID_OBSTACLES,
                        f"obstacles[{i}] and obstacles[{j}] overlap (area {area:.3g} m^2)"
                    )
    if not bool(point_in_polygon(target, tissue_boundary)):
        return PlanStatus.INVALID_TARGET_OUTSIDE_TISSUE, f"target {target.tolist()} is outside"
    for i, r in enumerate(rigid_polygons):
        if bool(point_in_polygon(target, r)):
            return PlanStatus.INVALID_TARGET_IN_RIGID, f"target is inside rigid region {i}"
    for i, o in enumerate(obstacles):
        if bool(point_in_polygon(target, o, tol=0.0)):
            return PlanStatus.INVALID_TARGET_IN_OBSTACLE, f"target is inside obstacles[{i}]"
    return None


def normalized_obstacles(problem: PlanningProblem) -> tuple[np.ndarray, ...]:
    """The request's obstacles as CCW float64 arrays (raises InvalidRequestError if invalid)."""
    return tuple(
        normalize_polygon(o, f"obstacles[{i}]", error=InvalidRequestError)
        for i, o in enumerate(problem.obstacles)
    )


# --------------------------------------------------------------------------------------------
# straight-needle reachability
# --------------------------------------------------------------------------------------------
def straight_reachable(
    problem: PlanningProblem,
    rigid_polygons: Sequence[np.ndarray] = (),
    obstacles: ObstacleSet | None = None,
    n_y: int = 401,
    n_theta: int = 9,
) -> bool:
    """Whether a straight rigid needle within the limits reaches the target disk, keeping clear.

    A straight line from ``p0 = (y0, z0)`` reaches the target within ``eps_t`` iff it passes
    through the target disk; the checked segment runs from ``p0`` to the point nearest the
    target (its length must be ``<= d_max``) and must keep ``eps_o`` from every obstacle and
    not cross a rigid region. Dense check: ``n_y`` locations times ``n_theta`` angles inside
    the reaching window of each location.
    """
    lim = problem.limits
    t = np.asarray(problem.target, dtype=float)
    eps_t = float(problem.target_tolerance)
    obs = obstacles if obstacles is not None else ObstacleSet(normalized_obstacles(problem))
    ys = np.linspace(lim.y_min, lim.y_max, n_y if lim.y_max > lim.y_min else 1)
    rel = t[None, :] - np.stack([ys, np.full_like(ys, lim.z0)], axis=1)
    dist = np.hypot(rel[:, 0], rel[:, 1])
    aim = np.arctan2(rel[:, 0], rel[:, 1])
    half = np.arcsin(np.clip(eps_t / np.maximum(dist, 1e-300), 0.0, 1.0))
    frac = np.linspace(-1.0, 1.0, n_theta)
    th = aim[:, None] + half[:, None] * frac[None, :]
    th = np.clip(th, lim.theta_min, lim.theta_max)
    off = th - aim[:, None]
    perp = dist[:, None] * np.abs(np.sin(off))
    along = dist[:, None] * np.cos(off)
    ok = (perp <= eps_t) & (along > 0.0) & (along <= lim.d_max)
    rows, cols = np.nonzero(ok)
    if rows.size == 0:
        return False
    import shapely

    starts = np.stack([ys[rows], np.full(rows.size, lim.z0)], axis=1)
    q = np.stack([np.sin(th[rows, cols]), np.cos(th[rows, cols])], axis=1)
    ends = starts + along[rows, cols][:, None] * q
    lines = shapely.linestrings(np.stack([starts, ends], axis=1))
    clear = np.ones(rows.size, dtype=bool)
    if len(obs):
        blocked = shapely.union_all([shapely.Polygon(o) for o in obs.polygons])
        dist = shapely.distance(blocked, lines)
        clear &= ~shapely.intersects(blocked, lines) & (dist >= problem.obstacle_clearance)
    if rigid_polygons:
        bone = shapely.union_all([shapely.Polygon(r) for r in rigid_polygons])
        clear &= ~shapely.intersects(bone, lines)
    return bool(np.any(clear))


# --------------------------------------------------------------------------------------------
# planning context: counters, budget, callback, candidates
# --------------------------------------------------------------------------------------------
@dataclass
class _Candidate:
    y0: float
    theta: float
    bevel: str
    d: float
    tip_error: float
    min_clearance: float
    violation: float
    source: str

    def feasible(self, eps_t: float, eps_o: float) -> bool:
        return self.tip_error <= eps_t and self.min_clearance >= eps_o

    def merit(self, eps_t: float, eps_o: float) -> tuple[int, float]:
        """Sort key: simulated candidates before seed-model-only ones, feasible first by d.

        Seed-model ("grid") numbers are not a simulation of the requested model, so such a
        candidate is returned only when nothing was simulated (e.g. an exhausted budget).
        """
        rank = 2 if self.source == "grid" else 0
        if self.feasible(eps_t, eps_o):
            return (rank, self.d)
        excess = max(self.tip_error - eps_t, 0.0) + max(eps_o - self.min_clearance, 0.0)
        return (rank + 1, excess + self.violation)


class _Context:
    def __init__(
        self,
        problem: PlanningProblem,
        simulator: PathSimulator,
        obstacles: ObstacleSet,
        callback: Callable[[IterationInfo], Any] | None,
    ) -> None:
        self.problem = problem
        self.simulator = simulator
        self.obstacles = obstacles
        self.callback = callback
        self.t0 = time.perf_counter()
        budget = float(problem.max_planning_time)
        self.deadline = self.t0 + budget if (budget > 0.0 and math.isfinite(budget)) else math.inf
        self.simulations = 0
        self.seed_evaluations = 0
        self.iterations = 0
        self.target = np.asarray(problem.target, dtype=float)
        self.eps_t = float(problem.target_tolerance)
        self.eps_o = float(problem.obstacle_clearance)
        self.best: dict[str, _Candidate] = {}
        self.sample_step = default_sample_step(obstacles, self.eps_o)
        self.grid_dtheta = math.radians(1.0)
        self.exact_depth = bool(getattr(simulator, "tip_at_depth", False))
        self.sim_depth = float(problem.limits.d_max)

    def cap_depth(self, tissue_boundary: np.ndarray) -> None:
        """Simulate no deeper than any plan can use: ``min(d_max, reach + pi * diagonal)``.

        ``reach`` bounds the straight part (base to the farthest tissue vertex) and one
        revolution inside the tissue's bounding box is at most ``pi`` times its diagonal:
        a longer constant-curvature path only retraces its circle, and a longer straight or
        weakly curved one has left the tissue.
        """
        lim = self.problem.limits
        b = np.asarray(tissue_boundary, dtype=float)
        ends = np.array([[lim.y_min, lim.z0], [lim.y_max, lim.z0]])
        reach = float(np.max(np.hypot(*(b[None, :, :] - ends[:, None, :]).transpose(2, 0, 1))))
        diag = float(np.hypot(*(b.max(axis=0) - b.min(axis=0))))
        self.sim_depth = min(float(lim.d_max), reach + math.pi * diag)

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def check_time(self) -> None:
        if time.perf_counter() > self.deadline:
            raise _StopError(PlanStatus.TIMEOUT)

    def simulate(self, y0: float, theta: float, bevel: str, depth: float) -> Any:
        if self.simulations > 0:  # the first simulation always runs: a best plan exists
            self.check_time()
        self.simulations += 1
        return self.simulator.simulate_path(float(y0), float(theta), bevel, float(depth))

    def offer(self, cand: _Candidate) -> None:
        old = self.best.get(cand.bevel)
        if old is None or cand.merit(self.eps_t, self.eps_o) < old.merit(self.eps_t, self.eps_o):
            self.best[cand.bevel] = cand

    def best_overall(self) -> _Candidate | None:
        if not self.best:
            return None
        return min(self.best.values(), key=lambda c: c.merit(self.eps_t, self.eps_o))

    def iteration(self, bevel: str) -> None:
        self.iterations += 1
        if self.callback is None:
            return
        best = self.best_overall()
        feasible = best is not None and best.feasible(self.eps_t, self.eps_o)
        info = IterationInfo(
            iteration=self.iterations,
            bevel=bevel,
            best_cost=best.d if feasible else math.inf,
            best_plan=(
                None if best is None
                else InsertionPlan(best.y0, best.theta, best.bevel, best.d)
            ),
            elapsed_s=self.elapsed(),
            simulations=self.simulations,
        )
        try:
            stop = self.callback(info)
        except PlanningCancelled:
            raise _StopError(PlanStatus.CANCELLED) from None
        if stop is True:
            raise _StopError(PlanStatus.CANCELLED)

    def assess(self, path: np.ndarray, s: np.ndarray) -> tuple[float, float, float, float]:
        """(d implied, tip error, violation integral, min clearance) of a simulated path.

        ``d`` is the arc length of the path point nearest the target, on segments when the
        simulator ends an insertion exactly there (``tip_at_depth``); otherwise (the tissue
        simulation, whose tip at a depth between two cut vertices is not on the segment
        joining them) the nearest path vertex, so re-simulating to ``d`` ends at that point.
        """
        near = path_point_nearest(path, s, self.target)
        d, err = near.d, near.distance
        if not self.exact_depth:
            dist = np.hypot(path[:, 0] - self.target[0], path[:, 1] - self.target[1])
            k = int(np.argmin(dist))
            nxt = float(s[k + 1] - s[k]) if k + 1 < s.size else 1e-3
            d, err = float(s[k] + min(1e-7, 0.01 * nxt)), float(dist[k])
        viol, cmin = violation_integral(
            path, s, self.obstacles, self.eps_o, self.sample_step, depth=d
        )
        return d, err, viol, cmin


def _as_arrays(sim: Any) -> tuple[np.ndarray, np.ndarray, str, str]:
    path = np.asarray(sim.path, dtype=float)
    s = np.asarray(sim.s, dtype=float)
    return path, s, str(sim.status), str(getattr(sim, "message", ""))


# --------------------------------------------------------------------------------------------
# the paper's method
# --------------------------------------------------------------------------------------------
#: the paper gives neither units nor an initial mu: f̂ is evaluated with lengths in millimetres
#: and mu = 1, 10, 100, 1000 (1 mm of excess tip error weighs 1, ..., 1000 mm of depth)
PAPER_LENGTH_UNIT = 1e-3
PAPER_MU0 = 1.0
#: the penalty method stops with a residual violation of about d f / (2 mu); the paper's
#: method therefore aims at 0.9 eps_t and eps_o + 0.1 eps_t, so that the verification of the
#: plan it ends on meets the real tolerances (a documented deviation from the paper)
PAPER_AIM = 0.9
PAPER_PROBLEMS = 4
PAPER_ITERATIONS = 10


def _transform_path(path: np.ndarray, p0: np.ndarray, dy: float, dtheta: float) -> np.ndarray:
    """The path-transform model: rotate about ``p0`` by ``dtheta``, then translate by ``dy``."""
    out = rotate_points(path, p0, dtheta) if dtheta != 0.0 else path.copy()
    out[:, 0] += dy
    return out


def _paper_bevel(ctx: _Context, bevel: str, start: tuple[float, float] | None) -> None:
    p = ctx.problem
    lim = p.limits
    span = np.array([lim.y_max - lim.y_min, lim.theta_max - lim.theta_min])
    lo = np.array([lim.y_min, lim.theta_min])
    hi = np.array([lim.y_max, lim.theta_max])
    x = 0.5 * (lo + hi) if start is None else np.clip(np.asarray(start, dtype=float), lo, hi)
    free = span > 0.0
    # finite-difference steps of the path transforms: 0.1 mm and 0.01°... scaled by the box
    h = np.array([1e-4, math.radians(0.05)])
    mu = PAPER_MU0
    step = 0.25  # trial step length in box-scaled units, adapted between iterations

    def f_of(path: np.ndarray, s: np.ndarray, mu_: float) -> float:
        return penalty_objective(
            path, s, ctx.target, ctx.obstacles, PAPER_AIM * ctx.eps_t,
            ctx.eps_o + (1.0 - PAPER_AIM) * ctx.eps_t, mu_, ctx.sample_step,
            length_unit=PAPER_LENGTH_UNIT,
        ).f

    for _problem in range(PAPER_PROBLEMS):
        for _it in range(PAPER_ITERATIONS):
            sim = ctx.simulate(x[0], x[1], bevel, ctx.sim_depth)
            path, s, _status, _ = _as_arrays(sim)
            d, err, viol, cmin = ctx.assess(path, s)
            ctx.offer(_Candidate(x[0], x[1], bevel, d, err, cmin, viol, "paper"))
            p0 = np.array([x[0], lim.z0])
            f0 = f_of(path, s, mu)
            grad = np.zeros(2)
            for k in range(2):
                if not free[k]:
                    continue
                dv = np.zeros(2)
                dv[k] = h[k]
                fp = f_of(_transform_path(path, p0, dv[0], dv[1]), s, mu)
                fm = f_of(_transform_path(path, p0, -dv[0], -dv[1]), s, mu)
                grad[k] = (fp - fm) / (2.0 * h[k]) * span[k]  # gradient in box units
            gnorm = float(np.linalg.norm(grad))
            if gnorm > 0.0:
                alpha = min(0.5, 2.0 * step) / gnorm
                accepted = False
                for _bt in range(30):
                    xn = np.clip(x - alpha * grad * span, lo, hi)
                    dx = xn - x
                    if not np.any(dx):
                        break
                    fn = f_of(_transform_path(path, p0, dx[0], dx[1]), s, mu)
                    decrease = float(np.dot(grad, dx / np.where(span > 0, span, 1.0)))
                    if fn <= f0 + 1e-4 * decrease:
                        accepted = True
                        break
                    alpha *= 0.5
                if accepted:
                    step = float(np.linalg.norm(dx / np.where(span > 0, span, 1.0)))
                    x = xn
            ctx.iteration(bevel)
        mu *= 10.0
    # the final iterate is simulated to d_max to imply its depth
    sim = ctx.simulate(x[0], x[1], bevel, ctx.sim_depth)
    path, s, _status, _ = _as_arrays(sim)
    d, err, viol, cmin = ctx.assess(path, s)
    ctx.offer(_Candidate(x[0], x[1], bevel, d, err, cmin, viol, "paper"))


# --------------------------------------------------------------------------------------------
# the default method
# --------------------------------------------------------------------------------------------
#: seeding grid size (locations x angles) of the default method
GRID_Y = 41
GRID_THETA = 41
#: distinct seeds refined per bevel
MAX_SEEDS = 3
#: space-mapping iterations per seed
MAX_SPACE_MAPPING = 6
#: plans stop at the first path point within this fraction of eps_t of the target (the rest
#: of eps_t is margin for the verification re-simulation)
FINE_AIM = 0.75


def _grid_assess(
    ctx: _Context, seed: Any, bevel: str, model: "_CorrectedModel | None" = None
) -> dict[str, np.ndarray]:
    """Kinematic batch over the (y0, theta) grid: implied d, tip error, min clearance.

    With ``model``, every grid path is corrected by the model's ``delta(s)`` (space mapping).
    """
    lim = ctx.problem.limits
    ny = GRID_Y if lim.y_max > lim.y_min else 1
    nt = GRID_THETA if lim.theta_max > lim.theta_min else 1
    ys = np.linspace(lim.y_min, lim.y_max, ny)
    ts = np.linspace(lim.theta_min, lim.theta_max, nt)
    ctx.grid_dtheta = (lim.theta_max - lim.theta_min) / max(nt - 1, 1)
    Y, T = np.meshgrid(ys, ts, indexing="ij")
    y, th = Y.ravel(), T.ravel()
    if hasattr(seed, "simulate_batch"):
        batch = seed.simulate_batch(y, th, bevel, ctx.sim_depth)
        pts, ss = batch.points, batch.s
    else:
        paths = [seed.simulate_path(a, b, bevel, ctx.sim_depth) for a, b in zip(y, th)]
        m = max(len(p.s) for p in paths)
        pts = np.empty((y.size, m, 2))
        ss = np.empty((y.size, m))
        for i, p in enumerate(paths):
            k = len(p.s)
            pts[i, :k], ss[i, :k] = p.path, p.s
            pts[i, k:], ss[i, k:] = p.path[-1], p.s[-1]
    ctx.seed_evaluations += y.size
    if model is not None and model.delta_s.size > 1:
        pts = pts + np.stack(
            [np.interp(ss, model.delta_s, model.delta[:, k]) for k in range(2)], axis=-1
        )
    t = ctx.target
    a = pts[:, :-1]
    e = pts[:, 1:] - a
    ee = np.einsum("nij,nij->ni", e, e)
    f = np.clip(np.einsum("nij,nij->ni", t - a, e) / np.maximum(ee, 1e-300), 0.0, 1.0)
    cl = a + f[..., None] * e
    dist = np.hypot(cl[..., 0] - t[0], cl[..., 1] - t[1])
    idx = np.argmin(dist, axis=1)
    rows = np.arange(y.size)
    err = dist[rows, idx]
    d = ss[rows, idx] + f[rows, idx] * (ss[rows, idx + 1] - ss[rows, idx])
    if len(ctx.obstacles):
        # clearance only where it can matter: up to d and near the obstacles' bounding box
        # (elsewhere it exceeds eps_o + 1 mm, which ranks the same)
        lo, hi = ctx.obstacles.bbox
        pad = ctx.eps_o + 1e-3
        need = (ss <= d[:, None] + 1e-12) & np.all(
            (pts >= lo - pad) & (pts <= hi + pad), axis=-1
        )
        c = np.full(ss.shape, np.inf)
        c[~need & (ss <= d[:, None] + 1e-12)] = pad
        if np.any(need):
            c[need] = ctx.obstacles.signed_clearance_fast(pts[need])
        cmin = c.min(axis=1)
    else:
        cmin = np.full(y.size, np.inf)
    return {"y0": y, "theta": th, "d": d, "err": err, "cmin": cmin, "shape": np.array([ny, nt])}


@dataclass
class _Seeds:
    """Grid seeds of one bevel: grid plans ``(y0, theta, d)`` in order and the grid error."""

    bevel: str
    plans: list[tuple[float, float, float]]
    slack: float  # how much shorter than its grid d a seed's optimum can be [m]


def _select_seeds(
    ctx: _Context, grid: dict[str, np.ndarray], bevel: str, offer: bool = True
) -> _Seeds:
    """Distinct promising grid points: near the target, clear of obstacles, short first.

    With ``offer`` the best one becomes a candidate plan (so a budget that runs out right
    after seeding still returns a verified plan).
    """
    lim = ctx.problem.limits
    ny, nt = (int(v) for v in grid["shape"])
    dy = (lim.y_max - lim.y_min) / max(ny - 1, 1)
    dth = (lim.theta_max - lim.theta_min) / max(nt - 1, 1)
    reach = float(np.median(grid["d"]))
    thr = ctx.eps_t + 0.75 * (dy + reach * dth)
    err, cmin, d = grid["err"], grid["cmin"], grid["d"]
    ok = (err <= thr) & (cmin >= ctx.eps_o)
    order = np.flatnonzero(ok)[np.argsort(d[ok], kind="stable")]
    if order.size == 0:
        # nothing clean: rank by a crude penalty so the refinement can still try
        score = d + 10.0 * (np.maximum(err - ctx.eps_t, 0.0) + np.maximum(ctx.eps_o - cmin, 0))
        order = np.argsort(score, kind="stable")
    iy, it = np.unravel_index(np.arange(err.size), (ny, nt))
    chosen: list[int] = []
    for k in order:
        if all(abs(iy[k] - iy[c]) + abs(it[k] - it[c]) > 3 for c in chosen):
            chosen.append(int(k))
        if len(chosen) >= MAX_SEEDS:
            break
    for k in chosen[:1] if offer else ():
        # the best grid point is a candidate already (numbers from the seed model)
        ctx.offer(
            _Candidate(float(grid["y0"][k]), float(grid["theta"][k]), bevel, float(d[k]),
                       float(err[k]), float(cmin[k]), 0.0, "grid")
        )
    plans = [(float(grid["y0"][k]), float(grid["theta"][k]), float(d[k])) for k in chosen]
    return _Seeds(bevel, plans, slack=thr)


class _CorrectedModel:
    """Kinematic path plus a fixed correction ``delta(s)`` (space mapping of the fine model)."""

    def __init__(self, ctx: _Context, seed: Any, bevel: str) -> None:
        self.ctx = ctx
        self.seed = seed
        self.bevel = bevel
        self.delta_s = np.zeros(1)
        self.delta = np.zeros((1, 2))
        self._cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}

    def set_delta(self, s: np.ndarray, delta: np.ndarray) -> None:
        self.delta_s, self.delta = s, delta

    def coarse(self, y0: float, theta: float) -> tuple[np.ndarray, np.ndarray]:
        key = (float(y0), float(theta))
        hit = self._cache.get(key)
        if hit is None:
            self.ctx.seed_evaluations += 1
            sim = self.seed.simulate_path(key[0], key[1], self.bevel, self.ctx.sim_depth)
            hit = (np.asarray(sim.path, dtype=float), np.asarray(sim.s, dtype=float))
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    def path(self, y0: float, theta: float) -> tuple[np.ndarray, np.ndarray]:
        path, s = self.coarse(y0, theta)
        if self.delta_s.size > 1:
            dyz = np.stack(
                [np.interp(s, self.delta_s, self.delta[:, k]) for k in range(2)], axis=1
            )
            path = path + dyz
        return path, s


def _point_at(path: np.ndarray, s: np.ndarray, d: float) -> np.ndarray:
    return np.stack([np.interp(d, s, path[:, 0]), np.interp(d, s, path[:, 1])])


@dataclass
class _OnTarget:
    """A plan of the (corrected) model whose path passes through the target."""

    y0: float
    theta: float
    d: float  # first entry into the disk of radius FINE_AIM * eps_t [m]
    slack: float  # min clearance - eps_o - margin [m] (>= 0: clear)


def _through_target(
    ctx: _Context, model: _CorrectedModel, theta: float, y_start: float
) -> _OnTarget | None:
    """Solve y0 (theta fixed) so the model path passes through the target.

    Newton on the signed lateral offset ``h`` of the target from the path (at the nearest
    path point); translating the path by ``dy`` changes ``h`` by ``q_z dy`` (the paper's
    path-transform derivative), exact for a flat entry boundary. Where the solution lies
    beyond a y0 limit the clipped y0 is kept if its path still enters the target disk of
    radius ``FINE_AIM * eps_t``; otherwise None.
    """
    ctx.check_time()
    lim = ctx.problem.limits
    t = ctx.target
    y0 = float(np.clip(y_start, lim.y_min, lim.y_max))
    fixed_y = not lim.y_max > lim.y_min
    for _ in range(12):
        path, s = model.path(y0, theta)
        near = path_point_nearest(path, s, t)
        i = min(near.index, path.shape[0] - 2)
        q = path[i + 1] - path[i]
        q = q / max(float(np.hypot(*q)), 1e-300)
        # lateral offset of the target: n . (t - p) with n = (q_z, -q_y); d off / d y0 = -q_z
        off = float(q[1] * (t[0] - near.point[0]) - q[0] * (t[1] - near.point[1]))
        if near.distance <= 1e-9 or fixed_y:
            break
        if abs(q[1]) < 1e-6:
            return None
        y_new = float(np.clip(y0 + off / q[1], lim.y_min, lim.y_max))
        if y_new == y0:
            break
        y0 = y_new
    path, s = model.path(y0, theta)
    hit = path_first_within(path, s, t, FINE_AIM * ctx.eps_t)
    if hit is None:  # (a y0 clipped at a limit may still pass close enough)
        return None
    margin = max(0.02 * ctx.eps_o, 1e-5) if len(ctx.obstacles) else 0.0
    _, cmin = violation_integral(path, s, ctx.obstacles, ctx.eps_o, ctx.sample_step, depth=hit[0])
    return _OnTarget(y0, theta, hit[0], min(cmin, 1.0) - ctx.eps_o - margin)


def _refine_on_model(
    ctx: _Context, model: _CorrectedModel, x0: tuple[float, float, float], width: float
) -> tuple[float, float, float] | None:
    """Shortest clear plan through the target near a seed, on the (corrected) model.

    The plans through the target form a curve in the (y0, theta) box, parametrized by theta
    (y0 solved by :func:`_through_target`). Along it: scan ``theta`` around the seed (steps of
    ``width / 4``, continued while d keeps decreasing), take the shortest clear point, then
    refine between its neighbours: golden-section search on d where both sides are clear, or
    bisection on the clearance where d decreases toward an obstacle. Returns ``(y0, theta, d)``
    or None when no clear plan through the target is found near the seed.
    """
    lim = ctx.problem.limits
    if not lim.theta_max > lim.theta_min:
        sol = _through_target(ctx, model, lim.theta_min, x0[0])
        return None if sol is None or sol.slack < 0 else (sol.y0, sol.theta, sol.d)
    step = max(width / 4.0, 1e-6)
    th0 = float(np.clip(x0[1], lim.theta_min, lim.theta_max))
    pts: dict[float, _OnTarget | None] = {}

    def at(theta: float, y_start: float) -> _OnTarget | None:
        theta = float(np.clip(theta, lim.theta_min, lim.theta_max))
        if theta not in pts:
            pts[theta] = _through_target(ctx, model, theta, y_start)
        return pts[theta]

    centre = at(th0, x0[0])
    # walk both ways from the seed with warm starts; keep walking while it gets shorter
    for direction_sign in (-1.0, 1.0):
        prev = centre
        y_warm = x0[0] if centre is None else centre.y0
        k = 1
        found = centre is not None
        while True:
            th = th0 + direction_sign * k * step
            if th < lim.theta_min - step or th > lim.theta_max + step:
                break
            cur = at(th, y_warm)
            if cur is not None:
                y_warm = cur.y0
                found = True
            worse = cur is None or (prev is not None and cur.d > prev.d and cur.slack >= 0)
            # at least a grid cell each way, two if nothing reaches the target yet
            if (k >= 4 and worse and found) or (k >= 8 and not found) or k >= 40:
                break
            prev = cur
            k += 1
    thetas = sorted(pts)
    clear = [th for th in thetas if pts[th] is not None and pts[th].slack >= 0]
    if not clear:
        return None
    best_th = min(clear, key=lambda th: pts[th].d)
    j = thetas.index(best_th)
    best = pts[best_th]
    for nb in (j - 1, j + 1):
        if nb < 0 or nb >= len(thetas):
            continue
        other = pts[thetas[nb]]
        if other is not None and other.slack >= 0:
            continue
        # bisection toward the blocked (or unreachable) neighbour: the clear boundary
        lo_th, hi_th = best_th, thetas[nb]
        for _ in range(30):
            mid = 0.5 * (lo_th + hi_th)
            sol = _through_target(ctx, model, mid, best.y0)
            if sol is not None and sol.slack >= 0:
                lo_th = mid
                if sol.d < best.d:
                    best = sol
            else:
                hi_th = mid
            if abs(hi_th - lo_th) < 1e-7:
                break
    # golden-section on d between clear neighbours
    lo_i, hi_i = max(j - 1, 0), min(j + 1, len(thetas) - 1)
    a_th, b_th = thetas[lo_i], thetas[hi_i]
    if all(pts[thetas[i]] is not None and pts[thetas[i]].slack >= 0 for i in (lo_i, hi_i)):
        g = (math.sqrt(5.0) - 1.0) / 2.0
        c_th = b_th - g * (b_th - a_th)
        d_th = a_th + g * (b_th - a_th)

        def dval(th: float) -> float:
            sol = _through_target(ctx, model, th, best.y0)
            if sol is None or sol.slack < 0:
                return math.inf
            nonlocal_best[0] = min(nonlocal_best[0], sol, key=lambda z: z.d)
            return sol.d

        nonlocal_best = [best]
        fc, fd = dval(c_th), dval(d_th)
        for _ in range(40):
            if abs(b_th - a_th) < 1e-7:
                break
            if fc < fd:
                b_th, d_th, fd = d_th, c_th, fc
                c_th = b_th - g * (b_th - a_th)
                fc = dval(c_th)
            else:
                a_th, c_th, fc = c_th, d_th, fd
                d_th = a_th + g * (b_th - a_th)
                fd = dval(d_th)
        best = nonlocal_best[0]
    return best.y0, best.theta, best.d


def _first_reach(
    exact: bool, path: np.ndarray, s: np.ndarray, target: np.ndarray, radius: float
) -> tuple[float, np.ndarray] | None:
    """Shortest depth at which a simulated path has its tip within ``radius`` of the target.

    For a simulator whose insertion to depth ``d`` ends exactly at ``s = d`` (``tip_at_depth``,
    the kinematic model) that is the entry into the disk on a segment; otherwise (the tissue
    simulation, whose tip advances by cut steps) it is the first path *vertex* in the disk,
    so re-simulating to that depth ends at that very vertex.
    """
    if exact:
        return path_first_within(path, s, target, radius)
    dist = np.hypot(path[:, 0] - target[0], path[:, 1] - target[1])
    inside = np.flatnonzero(dist <= radius)
    if inside.size == 0:
        return None
    k = int(inside[0])
    # a hair past the vertex's depth, well before the next vertex
    nxt = float(s[k + 1] - s[k]) if k + 1 < s.size else 1e-3
    return float(s[k] + min(1e-7, 0.01 * nxt)), path[k].copy()


def _space_map(ctx: _Context, seed: Any, bevel: str, x: tuple[float, float, float]) -> bool:
    """Space mapping from a kinematic optimum onto the simulator; True when on target."""
    cut = float(getattr(seed, "cut_step", 1e-3))
    r_f = FINE_AIM * ctx.eps_t
    model = _CorrectedModel(ctx, seed, bevel)
    sim_exact = ctx.exact_depth
    for _ in range(MAX_SPACE_MAPPING):
        depth = min(ctx.sim_depth, x[2] + max(0.08 * x[2], 6.0 * cut))
        sim = ctx.simulate(x[0], x[1], bevel, depth)
        path, s, status, _ = _as_arrays(sim)
        d, err, viol, cmin = ctx.assess(path, s)
        ctx.offer(_Candidate(x[0], x[1], bevel, d, err, cmin, viol, "nearest"))
        success = False
        hit = _first_reach(sim_exact, path, s, ctx.target, r_f)
        if hit is not None:
            viol_e, cmin_e = violation_integral(
                path, s, ctx.obstacles, ctx.eps_o, ctx.sample_step, depth=hit[0]
            )
            err_e = float(np.hypot(*(hit[1] - ctx.target)))
            ctx.offer(_Candidate(x[0], x[1], bevel, hit[0], err_e, cmin_e, viol_e, "entry"))
            success = cmin_e >= ctx.eps_o
        ctx.iteration(bevel)
        if success:
            return True
        cpath, cs = model.coarse(x[0], x[1])
        cp = np.stack([np.interp(s, cs, cpath[:, k]) for k in range(2)], axis=1)
        model.set_delta(s, path - cp)
        xn = _refine_on_model(ctx, model, x, ctx.grid_dtheta)
        if xn is None:
            # nothing near the current plan: search the whole box on the corrected model
            grid = _grid_assess(ctx, seed, bevel, model)
            found = [
                _refine_on_model(ctx, model, x0, ctx.grid_dtheta)
                for x0 in _select_seeds(ctx, grid, bevel, offer=False).plans
            ]
            found = [f for f in found if f is not None]
            xn = min(found, key=lambda f: f[2]) if found else None
        if xn is None or (abs(xn[0] - x[0]) < 1e-9 and abs(xn[1] - x[1]) < 1e-9):
            return False
        x = xn
    return False


def _default_bevel(ctx: _Context, seed: Any, seeds: _Seeds) -> None:
    """Refine the seeds of one bevel lazily (shortest grid d first) until one succeeds.

    A later seed is tried only if its grid depth could still beat the best feasible plan.
    """
    model = _CorrectedModel(ctx, seed, seeds.bevel)
    done: list[tuple[float, float, float]] = []
    for x0 in seeds.plans:
        best = ctx.best.get(seeds.bevel)
        if best is not None and best.feasible(ctx.eps_t, ctx.eps_o):
            if x0[2] - seeds.slack >= best.d:
                continue
        xr = _refine_on_model(ctx, model, x0, ctx.grid_dtheta)
        if xr is None:
            continue
        if any(abs(xr[0] - u[0]) < 1e-5 and abs(xr[1] - u[1]) < 1e-4 for u in done):
            continue  # converged to a local optimum already mapped
        done.append(xr)
        _space_map(ctx, seed, seeds.bevel, xr)


# --------------------------------------------------------------------------------------------
# verification and the public entry point
# --------------------------------------------------------------------------------------------
def _verify(
    ctx: _Context, verifier: PathSimulator, cand: _Candidate
) -> tuple[BevelSummary, InsertionPlan]:
    lim = ctx.problem.limits
    plan = InsertionPlan(
        float(cand.y0), float(cand.theta), cand.bevel, float(min(cand.d, lim.d_max))
    )
    ctx.simulations += 1
    sim = verifier.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d)
    path, s, status, message = _as_arrays(sim)
    tip = path[-1]
    tip_error = float(np.hypot(*(tip - ctx.target)))
    viol, cmin = violation_integral(path, s, ctx.obstacles, ctx.eps_o, ctx.sample_step)
    violated: list[str] = []
    reached = status == "completed"
    if not reached:
        violated.append(f"insertion:{status}")
    if not tip_error <= ctx.eps_t:
        violated.append("target")
    if not cmin >= ctx.eps_o:
        violated.append("clearance")
    in_limits = (
        lim.y_min <= plan.y0 <= lim.y_max
        and lim.theta_min <= plan.theta <= lim.theta_max
        and 0.0 <= plan.d <= lim.d_max
    )
    if not in_limits:
        violated.append("limits")
    summary = BevelSummary(
        bevel=plan.bevel,
        plan=plan,
        feasible=not violated,
        tip_error=tip_error,
        min_clearance=cmin,
        violated=tuple(violated),
        path=path,
        s=s,
    )
    return summary, plan


def plan_insertion(
    problem: PlanningProblem,
    simulator: PathSimulator,
    *,
    tissue_boundary: np.ndarray,
    rigid_polygons: Sequence[np.ndarray] = (),
    method: str = "default",
    seed_simulator: PathSimulator | None = None,
    verify_simulator: PathSimulator | None = None,
    callback: Callable[[IterationInfo], Any] | None = None,
    initial_plan: tuple[float, float] | None = None,
) -> PlanResult:
    """Plan an insertion; always returns a :class:`PlanResult`.

    Parameters
    ----------
    problem : PlanningProblem
        The request (validated here; invalid requests give an ``INVALID_*`` status).
    simulator : PathSimulator
        The deforming-tissue simulation used by the search.
    tissue_boundary : ndarray
        Tissue polygon [m] (for validation).
    rigid_polygons : sequence of ndarray
        Rigid regions [m] (validation and the straight-needle check).
    method : str
        ``"default"`` or ``"paper"``.
    seed_simulator : PathSimulator, optional
        Cheap model for the default method's seeding (a ``KinematicSimulator``; it should have
        ``simulate_batch``). Required by ``method="default"``.
    verify_simulator : PathSimulator, optional
        Re-simulates the returned plan (default: ``simulator``).
    callback : callable, optional
        ``callback(IterationInfo)`` once per iteration; returning True or raising
        :class:`PlanningCancelled` cancels (status CANCELLED, best plan so far).
    initial_plan : (y0, theta), optional
        Start of the paper's method (default: the middle of the limits).
    """
    t0 = time.perf_counter()
    if method not in ("default", "paper"):
        raise ValueError(f"method must be 'default' or 'paper' (got {method!r})")
    invalid = validate_problem(problem, tissue_boundary, rigid_polygons)
    empty = np.zeros((0, 2))
    if invalid is not None:
        status, message = invalid
        return PlanResult(
            status, f"{STATUS_MESSAGES[status]}: {message}", False, None, empty, np.zeros(0),
            math.nan, math.nan, (), 0, 0, 0, time.perf_counter() - t0, False, {}, method,
        )
    problem = replace(
        problem,
        target=np.asarray(problem.target, dtype=float).reshape(2),
        obstacles=normalized_obstacles(problem),
    )
    obstacles = ObstacleSet(problem.obstacles)
    ctx = _Context(problem, simulator, obstacles, callback)
    ctx.cap_depth(tissue_boundary)
    verifier = verify_simulator if verify_simulator is not None else simulator
    bevels = BEVELS if problem.bevel == "either" else (problem.bevel,)
    reachable = straight_reachable(problem, rigid_polygons, obstacles)
    stop_status: PlanStatus | None = None
    try:
        if method == "paper":
            for b in bevels:
                _paper_bevel(ctx, b, initial_plan)
        else:
            if seed_simulator is None:
                raise ValueError("method='default' needs a seed_simulator (a KinematicSimulator)")
            seeds = {}
            for b in bevels:
                seeds[b] = _select_seeds(ctx, _grid_assess(ctx, seed_simulator, b), b)
                ctx.iteration(b)
            order = sorted(
                bevels, key=lambda b: seeds[b].plans[0][2] if seeds[b].plans else math.inf
            )
            for b in order:
                _default_bevel(ctx, seed_simulator, seeds[b])
    except _StopError as stop:
        stop_status = stop.status

    per_bevel: dict[str, BevelSummary] = {}
    for b, cand in ctx.best.items():
        per_bevel[b], _ = _verify(ctx, verifier, cand)
    if not per_bevel:
        status = stop_status or PlanStatus.INFEASIBLE
        return PlanResult(
            status, f"{STATUS_MESSAGES[status]} (no plan evaluated)", False, None, empty,
            np.zeros(0), math.nan, math.nan, (), ctx.simulations, ctx.seed_evaluations,
            ctx.iterations, time.perf_counter() - t0, reachable, {}, method,
        )

    def key(summary: BevelSummary) -> tuple[int, float]:
        if summary.feasible:
            return (0, summary.plan.d)
        excess = max(summary.tip_error - ctx.eps_t, 0.0)
        return (1, excess + max(ctx.eps_o - summary.min_clearance, 0.0))

    best = min(per_bevel.values(), key=key)
    if stop_status is not None:
        status = stop_status
    else:
        status = PlanStatus.SUCCESS if best.feasible else PlanStatus.INFEASIBLE
    message = STATUS_MESSAGES[status]
    if best.violated:
        message += f"; violated: {', '.join(best.violated)}"
    if not reachable:
        message += "; no straight needle within the limits reaches the target"
    return PlanResult(
        status=status,
        message=message,
        feasible=best.feasible,
        plan=best.plan,
        path=best.path,
        s=best.s,
        tip_error=best.tip_error,
        min_clearance=best.min_clearance,
        violated=best.violated,
        simulations=ctx.simulations,
        seed_evaluations=ctx.seed_evaluations,
        iterations=ctx.iterations,
        wall_time_s=time.perf_counter() - t0,
        straight_reachable=reachable,
        per_bevel=per_bevel,
        method=method,
    )


# --------------------------------------------------------------------------------------------
# simulators of a scene and the scene-bound planner
# --------------------------------------------------------------------------------------------
#: fidelity names understood by :func:`build_simulators`
FIDELITIES = ("kinematic", "balanced")


def build_simulators(scene: Any, fidelity: str = "balanced") -> tuple[PathSimulator, Any]:
    """Build ``(simulator, seed_simulator)`` of a scene for a fidelity name.

    ``"kinematic"``: the constant-curvature model for both (rigid-tissue limit). Any other
    name is resolved by ``fidelity.simulator_for(scene, name)`` when that module exists; until
    then ``"balanced"`` is the scene's own tissue simulation (``insertion.NeedleSimulator``).
    The seed simulator is always the scene's kinematic model.
    """
    from needle_planner.core.kinematic import KinematicSimulator

    seed = KinematicSimulator.from_scene(scene)
    if fidelity == "kinematic":
        return seed, seed
    try:
        from needle_planner.core.fidelity import simulator_for
    except ImportError:
        simulator_for = None
    if simulator_for is not None:
        return simulator_for(scene, fidelity), seed
    if fidelity == "balanced":
        from needle_planner.core.insertion import NeedleSimulator

        return NeedleSimulator.from_scene(scene), seed
    raise InvalidRequestError("fidelity", fidelity, f"must be one of {', '.join(FIDELITIES)}")


def scene_rigid_polygons(scene: Any) -> tuple[np.ndarray, ...]:
    """Polygons of the scene's rigid regions."""
    return tuple(r.polygon for r in scene.tissue.regions if getattr(r.material, "rigid", False))


class ScenePlanner:
    """A scene bound once (simulators built once), planning many requests.

    Parameters
    ----------
    scene : Scene
    simulator : PathSimulator, optional
        Default: built by :func:`build_simulators` at ``fidelity``.
    seed_simulator : optional
        Default: the scene's kinematic model.
    method : str
        Default method of :meth:`plan`.
    fidelity : str
        Fidelity name used when ``simulator`` is not given.
    """

    def __init__(
        self,
        scene: Any,
        *,
        simulator: PathSimulator | None = None,
        seed_simulator: Any = None,
        method: str = "default",
        fidelity: str = "balanced",
    ) -> None:
        self.scene = scene
        if simulator is None or seed_simulator is None:
            built, seed = build_simulators(scene, fidelity)
            simulator = simulator if simulator is not None else built
            seed_simulator = seed_simulator if seed_simulator is not None else seed
        self.simulator = simulator
        self.seed_simulator = seed_simulator
        self.method = method
        self.tissue_boundary = np.asarray(scene.tissue.boundary, dtype=float)
        self.rigid_polygons = scene_rigid_polygons(scene)

    def problem(self, **overrides: Any) -> PlanningProblem:
        """The scene's own request, with overrides."""
        return PlanningProblem.from_scene(self.scene, **overrides)

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) every kernel a plan uses; seconds taken.

        Plans the scene's own request once when the scene has a target (that touches every
        kernel), else warms the simulators. A service calls this at start-up so that its first
        request is not charged the compile time.
        """
        t0 = time.perf_counter()
        if self.scene.target is not None:
            self.plan()
        else:
            for sim in (self.simulator, self.seed_simulator):
                fn = getattr(sim, "warm_up", None)
                if fn is not None:
                    fn()
        return time.perf_counter() - t0

    def plan(
        self,
        problem: PlanningProblem | None = None,
        *,
        method: str | None = None,
        callback: Callable[[IterationInfo], Any] | None = None,
        verify_simulator: PathSimulator | None = None,
    ) -> PlanResult:
        """Plan ``problem`` (default: the scene's request)."""
        return plan_insertion(
            problem if problem is not None else self.problem(),
            self.simulator,
            tissue_boundary=self.tissue_boundary,
            rigid_polygons=self.rigid_polygons,
            method=method or self.method,
            seed_simulator=self.seed_simulator,
            verify_simulator=verify_simulator,
            callback=callback,
        )
