"""The planning problem: request, statuses, results, validation and straight-needle reach.

A request :class:`PlanningProblem` asks for a plan ``X = (y0, theta, b, d)``
(:class:`~needle_planner.core.paths.InsertionPlan`) within :class:`~.scene.InsertionLimits`;
every answer is a :class:`PlanResult` with a :class:`PlanStatus`. :func:`status_for_error` maps
a core error (which carries the status it stands for) to a status.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import shapely

from needle_planner.core.errors import InvalidRequestError, NeedlePlannerError, bounded_repr
from needle_planner.core.geometry import normalize_polygon, overlapping_pairs, point_in_polygon
from needle_planner.core.paths import InsertionPlan, finite_number
from needle_planner.core.penalty import ObstacleSet
from needle_planner.core.work_bounds import check_polygon_set

#: simulation stability range of the insertion angle (paper §III-C) [rad]
THETA_STABLE = math.radians(45.0)
#: most bevel flips a request may ask for (``PlanningProblem.max_bevel_flips``)
MAX_BEVEL_FLIPS = 10
#: default depth [m] charged per bevel flip (``PlanningProblem.flip_cost``)
DEFAULT_FLIP_COST = 2.0e-3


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
    y0_precision : float
        The robot's precision [m] in ``y0`` (>= 0, default 0.1 mm): the returned plan is
        simulated at ``y0 ± y0_precision`` (its corners) to report ``robust``.
    theta_precision : float
        The robot's precision [rad] in ``theta`` (>= 0, default 0.1°).
    max_bevel_flips : int
        Most bevel rotations by 180° the plan may use (integer ``0..MAX_BEVEL_FLIPS``;
        default 0: the paper's fixed-bevel plan, planned exactly as without flips). With
        ``K > 0`` the flip search of :mod:`.flips` runs after the single-bevel search.
    flip_cost : float
        Insertion depth [m] charged per flip (finite, >= 0; default
        :data:`DEFAULT_FLIP_COST` = 2 mm): the objective is ``d + flip_cost * flips``. A
        rotation twists the shaft (torsional wind-up that the models here ignore) and stops
        the insertion for about a second (~2 mm at 2 mm/s), so a flip must save more than
        that; the charge also exceeds a 1 mm tolerance, so a flip plan wins only by a
        margin larger than the target's size and a feasible 0-flip plan is returned unless
        the flip plan is shorter by more than ``flip_cost`` per flip.
    """

    target: Any
    obstacles: tuple = ()
    limits: Any = None
    target_tolerance: float = 1e-3
    obstacle_clearance: float = 0.0
    bevel: str = "either"
    max_planning_time: float = math.inf
    y0_precision: float = 1.0e-4
    theta_precision: float = math.radians(0.1)
    max_bevel_flips: int = 0
    flip_cost: float = DEFAULT_FLIP_COST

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
    tip_error_bound: float = math.nan
    clearance_bound: float = math.nan
    verified_fidelity: str = ""
    error_estimate: Any = None
    robust: bool | None = None
    worst_perturbed_tip_error: float = math.nan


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
        Calls of the simulator and of the verify simulator (a plan the request simulated
        already on the same simulator, among its last few, is not simulated or counted again).
    seed_evaluations : int
        Insertions made on the (cheap) seed model (a path or grid the request made already
        is not made or counted again).
    iterations : int
    wall_time_s : float
    straight_reachable : bool
        Whether a straight rigid needle within the limits could reach the target within
        ``eps_t`` keeping the clearance.
    per_bevel : dict
        ``bevel -> BevelSummary`` for every bevel searched.
    method : str
    tip_error_bound : float
        Estimated discretization error [m] of the verified tip (``fidelity.ErrorEstimate``;
        0 for a model exact at any depth, nan when the verifier has no estimate).
        ``feasible`` requires ``tip_error + tip_error_bound <= eps_t``.
    clearance_bound : float
        Estimated error [m] of ``min_clearance`` (the path's); ``feasible`` requires
        ``min_clearance - clearance_bound >= eps_o``.
    verified_fidelity : str
        The level the plan was verified at (``kinematic``, a tissue level, or ``given`` for a
        simulator passed without a ladder).
    robust : bool or None
        Whether the plan stays feasible (with the bounds) at its four corners
        ``(y0 ± y0_precision, theta ± theta_precision)`` simulated at ``verified_fidelity``;
        None when not checked (no plan, or no precision asked).
    worst_perturbed_tip_error : float
        Largest tip error [m] over those corners (nan when not checked).
    error_estimate : ErrorEstimate or None
        The estimate behind the bounds (observed order, coarser levels).
    corner_simulations : int
        Simulations of the robustness check (not in ``simulations``).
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
    tip_error_bound: float = math.nan
    clearance_bound: float = math.nan
    verified_fidelity: str = ""
    robust: bool | None = None
    worst_perturbed_tip_error: float = math.nan
    error_estimate: Any = None
    corner_simulations: int = 0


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


def status_for_error(exc: BaseException) -> PlanStatus:
    """The status a planner reports for an exception raised while handling a request.

    A :class:`~needle_planner.core.errors.NeedlePlannerError` carries the name of its status
    (``exc.status``: e.g. ``INVALID_LIMITS`` for a bad limit, ``INVALID_OBSTACLES`` for a bad
    polygon); any other core error, or one naming no status, is ``INVALID_REQUEST``; a
    :class:`PlanningCancelled` is ``CANCELLED``. Other exceptions are programming errors and
    are not mapped here (``TypeError``).
    """
    if isinstance(exc, PlanningCancelled):
        return PlanStatus.CANCELLED
    if not isinstance(exc, NeedlePlannerError):
        raise TypeError(f"not a planner error: {type(exc).__name__}")
    name = getattr(exc, "status", None)
    if isinstance(name, str) and name in PlanStatus.__members__:
        return PlanStatus[name]
    return PlanStatus.INVALID_REQUEST


def _obstacle_error(key_path: str, value: Any, reason: str) -> InvalidRequestError:
    """An invalid-obstacle error (status ``INVALID_OBSTACLES``)."""
    return InvalidRequestError(key_path, value, reason, status=PlanStatus.INVALID_OBSTACLES.name)



# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------
def _finite(*values: Any) -> bool:
    """Whether every value is a finite real number (:func:`~.paths.finite_number`)."""
    return all(finite_number(v) for v in values)


def _mm(value: float) -> str:
    """A length [m] for people: in millimetres."""
    return f"{1e3 * float(value):.4g} mm"


def _deg(value: float) -> str:
    """An angle [rad] for people: in degrees."""
    return f"{math.degrees(float(value)):.4g}°"


def validate_problem(
    problem: PlanningProblem,
    tissue_boundary: np.ndarray,
    rigid_polygons: Sequence[np.ndarray] = (),
    rigid_names: Sequence[str] = (),
) -> tuple[PlanStatus, str] | None:
    """Check a request; None if valid, else ``(INVALID_* status, message)``.

    Messages are one line, lengths in mm and angles in degrees, a rigid region by its scene
    name (``rigid_names``, parallel to ``rigid_polygons``; else by its index).

    The checks, in order: bevel and budget, target given and finite, limits (``d_max``
    positive; finite, in order, theta within ±45°), tolerances, obstacles (valid simple
    polygons, not overlapping: ``geometry.overlapping_pairs``, O(N log N)), then the target
    against the tissue, rigid regions and obstacles. The normalized (CCW) obstacles come from
    :func:`normalized_obstacles`.
    """
    p = problem
    if p.bevel not in ("left", "right", "either"):
        msg = f"bevel must be left, right or either (got {bounded_repr(p.bevel)})"
        return PlanStatus.INVALID_REQUEST, msg
    if not _finite(p.max_planning_time) and not (
        isinstance(p.max_planning_time, (int, float)) and p.max_planning_time == math.inf
    ):
        shown = bounded_repr(p.max_planning_time)
        return PlanStatus.INVALID_REQUEST, f"max_planning_time is {shown}"
    if not (_finite(p.y0_precision, p.theta_precision)
            and p.y0_precision >= 0 and p.theta_precision >= 0):
        shown = bounded_repr((p.y0_precision, p.theta_precision))
        return PlanStatus.INVALID_REQUEST, f"y0/theta precisions must be finite >= 0: {shown}"
    flips_error = flip_request_error(p)
    if flips_error is not None:
        return PlanStatus.INVALID_REQUEST, flips_error
    if p.target is None:
        return PlanStatus.INVALID_REQUEST, "no target given"
    try:
        target = np.asarray(p.target, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        return PlanStatus.INVALID_REQUEST, f"target is not a point: {bounded_repr(p.target)}"
    if target.shape != (2,) or not np.all(np.isfinite(target)):
        msg = f"target must be 2 finite numbers (got {bounded_repr(p.target)})"
        return PlanStatus.INVALID_REQUEST, msg
    lim = p.limits
    if lim is None:
        return PlanStatus.INVALID_LIMITS, "no insertion limits given"
    if not _finite(lim.d_max) or lim.d_max <= 0.0:
        msg = f"d_max must be positive and finite (got {bounded_repr(lim.d_max)})"
        return PlanStatus.INVALID_D_MAX, msg
    if not _finite(lim.z0, lim.y_min, lim.y_max, lim.theta_min, lim.theta_max):
        msg = f"limits must be finite numbers (got {bounded_repr(lim)})"
        return PlanStatus.INVALID_LIMITS, msg
    if lim.y_min > lim.y_max:
        return PlanStatus.INVALID_LIMITS, f"y_min {_mm(lim.y_min)} > y_max {_mm(lim.y_max)}"
    if lim.theta_min > lim.theta_max:
        msg = f"theta_min {_deg(lim.theta_min)} > theta_max {_deg(lim.theta_max)}"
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
        msg = f"eps_t must be > 0 (got {_mm(p.target_tolerance)})"
        return PlanStatus.INVALID_TOLERANCE, msg
    if p.obstacle_clearance < 0.0:
        msg = f"eps_o must be >= 0 (got {_mm(p.obstacle_clearance)})"
        return PlanStatus.INVALID_TOLERANCE, msg
    try:
        len(p.obstacles)
    except TypeError:
        msg = f"obstacles must be a sequence of polygons (got {bounded_repr(p.obstacles)})"
        return PlanStatus.INVALID_OBSTACLES, msg
    try:  # count and vertex bounds, before any polygon is built (O(len))
        check_polygon_set(p.obstacles, "obstacles", error=InvalidRequestError)
    except NeedlePlannerError as exc:
        return PlanStatus.INVALID_OBSTACLES, str(exc)
    obstacles = []
    for i, o in enumerate(p.obstacles):
        try:
            obstacles.append(normalize_polygon(o, f"obstacles[{i}]", error=_obstacle_error))
        except NeedlePlannerError as exc:
            return PlanStatus.INVALID_OBSTACLES, str(exc)
        except OverflowError:
            return PlanStatus.INVALID_OBSTACLES, f"obstacles[{i}] has a number beyond float range"
    overlaps = overlapping_pairs(obstacles)  # O(N log N): an STRtree
    if overlaps:
        i, j, area = overlaps[0]
        return (
            PlanStatus.INVALID_OBSTACLES,
            f"obstacles[{i}] and obstacles[{j}] overlap (area {area * 1e6:.3g} mm²)"
        )
    where = f"target (y {_mm(target[0])}, z {_mm(target[1])})"
    if not bool(point_in_polygon(target, tissue_boundary)):
        return PlanStatus.INVALID_TARGET_OUTSIDE_TISSUE, f"{where} is outside the tissue"
    for i, r in enumerate(rigid_polygons):
        if bool(point_in_polygon(target, r)):
            name = f"'{rigid_names[i]}'" if i < len(rigid_names) else str(i)
            return PlanStatus.INVALID_TARGET_IN_RIGID, f"{where} is inside rigid region {name}"
    for i, o in enumerate(obstacles):
        if bool(point_in_polygon(target, o, tol=0.0)):
            return PlanStatus.INVALID_TARGET_IN_OBSTACLE, f"{where} is inside obstacles[{i}]"
    return None


def flip_request_error(problem: PlanningProblem) -> str | None:
    """Message of a bad ``max_bevel_flips`` / ``flip_cost`` (None when both are valid).

    ``max_bevel_flips`` must be an integer (not a bool) in ``0..MAX_BEVEL_FLIPS`` and
    ``flip_cost`` a finite number ``>= 0`` [m]; the message names the field
    (:class:`~needle_planner.core.errors.InvalidRequestError`'s text).
    """
    k = problem.max_bevel_flips
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not (
            0 <= int(k) <= MAX_BEVEL_FLIPS):
        return str(InvalidRequestError(
            "max_bevel_flips", k, f"must be an integer in 0..{MAX_BEVEL_FLIPS}"))
    c = problem.flip_cost
    if isinstance(c, bool) or not _finite(c) or float(c) < 0.0:
        return str(InvalidRequestError("flip_cost", c, "must be a finite depth >= 0 [m]"))
    return None


def normalized_obstacles(problem: PlanningProblem) -> tuple[np.ndarray, ...]:
    """The request's obstacles as CCW float64 arrays (raises InvalidRequestError if invalid)."""
    return tuple(
        normalize_polygon(o, f"obstacles[{i}]", error=_obstacle_error)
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



def scene_rigid_polygons(scene: Any) -> tuple[np.ndarray, ...]:
    """Polygons of the scene's rigid regions."""
    return tuple(r.polygon for r in scene.tissue.regions if getattr(r.material, "rigid", False))


def scene_rigid_names(scene: Any) -> tuple[str, ...]:
    """Names of the scene's rigid regions (parallel to :func:`scene_rigid_polygons`)."""
    return tuple(r.name for r in scene.tissue.regions if getattr(r.material, "rigid", False))

