"""Insertion planning (paper §IV): locally optimal, verified plans ``X = (y0, theta, b, d)``.

Problem: given a target ``t``, polygonal obstacles, limits ``y_min <= y0 <= y_max``,
``theta_min <= theta <= theta_max``, ``0 <= d <= d_max``, a target tolerance ``eps_t`` and a
clearance ``eps_o``, find the plan of minimal insertion depth ``d`` whose simulated tip
``p_d`` lies within ``eps_t`` of ``t`` and whose path keeps ``c_s >= eps_o`` from every obstacle.

The package, one concept per module (as ``scipy.optimize.minimize(method=)`` dispatches):

- :mod:`.problem`: the request, statuses, results, validation, straight-needle reach;
- :mod:`.context`: the state a request shares (budget, counters, candidates, verification);
- :mod:`.paper`: ``method="paper"``, the paper's penalty method;
- :mod:`.default`: ``method="default"``, kinematic seeding, refinement and space mapping;
- :mod:`.flips`: plans with bevel flips (``PlanningProblem.max_bevel_flips > 0``): a lattice
  search over arcs in the kinematic model, refinement, and the same verification;
- this facade: :func:`plan_insertion` (dispatch on ``method``) and :class:`ScenePlanner`.

Whatever the method, the returned plan is re-simulated with ``verify_simulator`` and the tip
error, minimum clearance and ``feasible`` come from that re-simulation only. See
``docs/planner.md`` for the methods and their measured numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any, Callable, Sequence

import numpy as np

from needle_planner.core import fidelity as fidelity_factory
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.paths import BEVELS, InsertionPlan, PathSimulator
from needle_planner.core.penalty import ObstacleSet
from needle_planner.core.planning import default, flips, paper
from needle_planner.core.planning.context import PlanningContext, StopPlanningError
from needle_planner.core.planning.problem import (
    STATUS_MESSAGES,
    THETA_STABLE,
    BevelSummary,
    IterationInfo,
    PlanningCancelled,
    PlanningProblem,
    PlanResult,
    PlanStatus,
    normalized_obstacles,
    scene_rigid_names,
    scene_rigid_polygons,
    status_for_error,
    straight_reachable,
    validate_problem,
)
from needle_planner.core.planning.verify import Verification, check_corners, verify_bevels

__all__ = [
    "METHODS",
    "STATUS_MESSAGES",
    "THETA_STABLE",
    "BevelSummary",
    "Verification",
    "InsertionPlan",
    "IterationInfo",
    "PlanResult",
    "PlanStatus",
    "PlanningCancelled",
    "PlanningProblem",
    "ScenePlanner",
    "normalized_obstacles",
    "plan_insertion",
    "scene_rigid_names",
    "scene_rigid_polygons",
    "status_for_error",
    "straight_reachable",
    "validate_problem",
]

#: planning methods by name: ``search(ctx, bevels, *, seed_simulator, initial_plan)``
METHODS: dict[str, Callable[..., None]] = {"default": default.search, "paper": paper.search}


def plan_insertion(
    problem: PlanningProblem,
    simulator: PathSimulator,
    *,
    tissue_boundary: np.ndarray,
    rigid_polygons: Sequence[np.ndarray] = (),
    rigid_names: Sequence[str] = (),
    method: str = "default",
    seed_simulator: PathSimulator | None = None,
    verify_simulator: PathSimulator | None = None,
    callback: Callable[[IterationInfo], Any] | None = None,
    initial_plan: tuple[float, float] | None = None,
    verification: Verification | None = None,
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
    rigid_names : sequence of str
        Their scene names, for messages (default: by index).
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
    verification : Verification, optional
        The scene's level ladder and the level verification starts at
        (:mod:`.verify`); None: ``verify_simulator`` alone (bound 0 if it is exact at any
        depth, else unknown and the plan not feasible).

    With ``problem.max_bevel_flips > 0`` the flip search (:func:`.flips.plan_flips`, which
    needs ``seed_simulator``) runs after the single-bevel search and its verification; its
    verified plan replaces the single-arc plan only when it is feasible and cheaper
    (``d + flip_cost * flips``), or when neither is feasible and it misses by less.
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise ValueError(f"method must be one of {tuple(METHODS)} (got {method!r})")
    invalid = validate_problem(problem, tissue_boundary, rigid_polygons, rigid_names)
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
    ctx = PlanningContext(problem, simulator, obstacles, callback)
    ctx.cap_depth(tissue_boundary)
    verifier = verify_simulator if verify_simulator is not None else simulator
    bevels = BEVELS if problem.bevel == "either" else (problem.bevel,)
    reachable = straight_reachable(problem, rigid_polygons, obstacles)
    stop_status: PlanStatus | None = None
    try:
        METHODS[method](
            ctx, bevels, seed_simulator=seed_simulator, initial_plan=initial_plan
        )
    except StopPlanningError as stop:
        stop_status = stop.status

    verification = verification or Verification()
    per_bevel = verify_bevels(ctx, verifier, verification, dict(ctx.best), method=method,
                              seed=seed_simulator)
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
    flip_note = ""
    if problem.max_bevel_flips > 0 and stop_status is None:
        best, flip_note, stop_status = _with_flip_search(
            ctx, problem, bevels, best, per_bevel, seed_simulator, verifier, verification)
    best = check_corners(ctx, verifier, verification, best)
    per_bevel[best.bevel] = best
    if stop_status is not None:
        status = stop_status
    else:
        status = PlanStatus.SUCCESS if best.feasible else PlanStatus.INFEASIBLE
    message = STATUS_MESSAGES[status]
    if best.violated:
        message += f"; violated: {', '.join(best.violated)}"
    message += flip_note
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
        tip_error_bound=best.tip_error_bound,
        clearance_bound=best.clearance_bound,
        verified_fidelity=best.verified_fidelity,
        robust=best.robust,
        worst_perturbed_tip_error=best.worst_perturbed_tip_error,
        error_estimate=best.error_estimate,
        corner_simulations=ctx.corner_simulations,
    )


def _with_flip_search(ctx: PlanningContext, problem: PlanningProblem, bevels: Sequence[str],
                      best: BevelSummary, per_bevel: dict[str, BevelSummary], seed: Any,
                      verifier: PathSimulator, verification: Verification
                      ) -> tuple[BevelSummary, str, PlanStatus | None]:
    """The flip search of a request: ``(best summary, message note, stop status)``."""
    if seed is None:
        return best, "; bevel flips not searched (no kinematic seed model)", None
    cost = float(problem.flip_cost)
    bound = best.plan.d if (best.feasible and best.plan is not None) else math.inf
    try:
        flipped = flips.plan_flips(ctx, bevels, seed, verifier, verification,
                                   max_flips=int(problem.max_bevel_flips), flip_cost=cost,
                                   bound=bound)
    except StopPlanningError as stop:
        return best, "", stop.status
    except InvalidRequestError as exc:  # a verifier that cannot simulate flips
        return best, f"; flip plan not verified: {exc}", None
    if flipped is None:
        return best, "; no plan with bevel flips is cheaper", None
    if not flips.flip_plan_wins(flipped, best, cost, ctx.eps_t, ctx.eps_o):
        return best, f"; the plan with {flipped.plan.flips} flip(s) is not better", None
    return flipped, f"; plan with {flipped.plan.flips} bevel flip(s)", None


class ScenePlanner:
    """A scene bound once to its simulators, planning many requests.

    The planner receives its simulators; :meth:`from_scene` gets them for a fidelity name from
    :mod:`needle_planner.core.fidelity` (the only simulator factory).

    Parameters
    ----------
    scene : Scene
        The scene (tissue boundary and rigid regions for validation, default request).
    simulator : PathSimulator
        The model the search simulates.
    seed_simulator : KinematicSimulator
        The cheap model of the default method's seeding.
    verify_simulator : PathSimulator, optional
        Re-simulates every returned plan (default: ``simulator``).
    method : str
        Default method of :meth:`plan` (a key of :data:`METHODS`).
    fidelity : FidelityChoice, optional
        What the simulators were built for (reported, not used).
    verification : Verification, optional
        Where returned plans are verified (:mod:`.verify`; default: ``verify_simulator``).
    """

    def __init__(
        self,
        scene: Any,
        *,
        simulator: PathSimulator,
        seed_simulator: Any,
        verify_simulator: PathSimulator | None = None,
        method: str = "default",
        fidelity: Any = None,
        verification: Verification | None = None,
    ) -> None:
        self.scene = scene
        self.simulator = simulator
        self.seed_simulator = seed_simulator
        self.verify_simulator = verify_simulator
        self.method = method
        self.fidelity = fidelity
        self.verification = verification
        self.tissue_boundary = np.asarray(scene.tissue.boundary, dtype=float)
        self.rigid_polygons = scene_rigid_polygons(scene)
        self.rigid_names = scene_rigid_names(scene)

    @classmethod
    def from_scene(
        cls,
        scene: Any,
        fidelity: str | None = "balanced",
        *,
        tolerance: float | None = None,
        rules: fidelity_factory.ModelRules | None = None,
        budget_s: float | None = None,
        method: str = "default",
    ) -> "ScenePlanner":
        """The planner of ``scene`` at a fidelity name (any of ``fidelity.FIDELITY_NAMES``).

        Parameters
        ----------
        scene : Scene
            The scene.
        fidelity : str, optional
            Fidelity name (``auto`` resolved from ``tolerance`` and the scene).
        tolerance : float, optional
            Target tolerance [m] the fidelity is chosen for (default: the scene's).
        rules : ModelRules, optional
            Model-reduction rules switched on or off (default: all on).
        budget_s : float, optional
            Time budget [s] of the ``auto`` calibration.
        method : str
            Default method of :meth:`plan`.
        """
        sims = fidelity_factory.planner_simulators(
            scene, fidelity, tolerance=tolerance, rules=rules, budget_s=budget_s
        )
        level = sims.choice.level
        verification = None
        if not level.kinematic:
            ladder = fidelity_factory.scene_ladder(scene, rules or fidelity_factory.ALL_RULES)
            ladder.simulators.setdefault(level.name, sims.search)
            verification = Verification(ladder, level.name)
        return cls(
            scene,
            simulator=sims.search,
            seed_simulator=sims.seed,
            verify_simulator=sims.verify,
            method=method,
            fidelity=sims.choice,
            verification=verification,
        )

    def problem(self, **overrides: Any) -> PlanningProblem:
        """The scene's own request, with overrides."""
        return PlanningProblem.from_scene(self.scene, **overrides)

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) every kernel a plan uses; seconds taken.

        Plans the scene's own request once when the scene has a target (that touches every
        kernel), else warms the simulators; and builds the model of the first verification
        level above the search level (a request whose verification climbs there, often a
        budgeted one, is not charged its meshing and factorization). A service calls this at
        start-up so that its first request is not charged the compile time.
        """
        t0 = time.perf_counter()
        if self.scene.target is not None:
            self.plan()
        else:
            for sim in (self.simulator, self.seed_simulator, self.verify_simulator):
                fn = getattr(sim, "warm_up", None)
                if fn is not None:
                    fn()
        v = self.verification
        if v is not None and v.ladder is not None and v.level is not None:
            nxt = fidelity_factory.ladder_index(v.level) + 1
            if nxt <= fidelity_factory.ladder_index(v.max_level):
                v.ladder.simulator(fidelity_factory.ladder_level(nxt))
        return time.perf_counter() - t0

    def plan(
        self,
        problem: PlanningProblem | None = None,
        *,
        method: str | None = None,
        callback: Callable[[IterationInfo], Any] | None = None,
        verify_simulator: PathSimulator | None = None,
        max_bevel_flips: int | None = None,
    ) -> PlanResult:
        """Plan ``problem`` (default: the scene's request).

        ``max_bevel_flips`` (optional) overrides ``problem.max_bevel_flips``.
        """
        problem = problem if problem is not None else self.problem()
        if max_bevel_flips is not None:
            problem = replace(problem, max_bevel_flips=max_bevel_flips)
        return plan_insertion(
            problem,
            self.simulator,
            tissue_boundary=self.tissue_boundary,
            rigid_polygons=self.rigid_polygons,
            rigid_names=self.rigid_names,
            method=method or self.method,
            seed_simulator=self.seed_simulator,
            verify_simulator=verify_simulator or self.verify_simulator,
            callback=callback,
            verification=None if verify_simulator is not None else self.verification,
        )
