"""Verification that means something: a plan judged with its discretization error bound.

A returned plan is re-simulated at a level whose error estimate is known
(:class:`~needle_planner.core.fidelity.ErrorEstimate`, Richardson-type from the two next
coarser discretizations of the same model) and judged *with* that bound::

    feasible  <=>  completed  and  tip_error + tip_error_bound <= eps_t
                   and  min_clearance - clearance_bound >= eps_o  and  within the limits

Multi-fidelity: the verification starts at the level the search ran on and climbs the ladder
(``balanced → accurate → reference``) while the plan is not feasible with its bound; at each
level the default method first corrects the plan on that level by space mapping (the
simulated path of the level corrects the kinematic model, which is re-optimized), so a level
costs a few simulations, not a search. With both bevels (:func:`verify_bevels`) each is first
verified up to the trusted level; a plan not feasible there climbs further only if no bevel
has a feasible plan as short as it, and, when one has a feasible plan, only if it fails by no
more than its error bounds (:func:`fails_beyond_bounds`). The paper's method is only
re-verified (it stays the paper's search). The returned plan's corners
``(y0 ± δy, theta ± δθ)`` (the robot's stated precision) are simulated at the verification
level: ``robust`` and the worst tip error.

A verifier passed without a ladder is judged with the bound it declares (an attribute
``tip_error_bound`` [m]), else ``0`` when it is exact at any depth (``tip_at_depth``, the
kinematic model), else an unknown bound (nan: the plan is not feasible, ``violated`` names
``no_error_estimate``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from needle_planner.core import fidelity
from needle_planner.core.paths import InsertionPlan, PathSimulator
from needle_planner.core.penalty import path_point_nearest, violation_integral
from needle_planner.core.planning import default
from needle_planner.core.planning.context import (
    Candidate,
    PlanningContext,
    StopPlanningError,
    as_arrays,
)
from needle_planner.core.planning.problem import BevelSummary

#: space-mapping corrections tried per verification level (default method)
MAX_CORRECTIONS = 2
#: simulations at the level one correction costs (its space mapping's runs and the placed
#: deeper run and the run of its verdict), for the budget
CORRECTION_RUNS = 4
#: the tip distance a correction aims at, at least, as a fraction of eps_t (see _correct)
CORRECTION_AIM_FLOOR = 0.25
#: the clearance margins a correction keeps, as fractions of the corrected plan's clearance
#: bound, tried in turn until one moves the plan, on a level whose tip bound leaves room
#: (see _correct; elsewhere the whole bound only)
CORRECTION_CLEARANCE_FRACTIONS = (1.0, 0.5)
#: the coarsest tissue level whose error bound a verdict may rest on. Measured (issue 13,
#: ``bench/bench_plans_hold.py``, 50 generated cases and the shipped scenes re-simulated one
#: refinement beyond ``reference``): plans verified at ``balanced`` moved 0.25-1.1 mm (median
#: 0.5 mm) against bounds of median 0.12 mm (4.4x, at most 68x: the bound held for 3 of 33)
#: and all 4 false successes were verified there; at ``accurate`` and ``reference`` the shift
#: was 0.18-1.2x and 0.01-2.8x the bound with no false success (9 and 14 plans). With every
#: level on P2 (session 8, ``docs/planner.md``): verdicts at ``accurate`` and ``reference``
#: held their bounds on every plan whose refined check completed.
MIN_VERIFICATION_LEVEL = "accurate"


@dataclass(frozen=True)
class Verification:
    """Where and how a planner verifies its plans.

    Attributes
    ----------
    ladder : LevelLadder or None
        The scene's tissue levels and their error estimates (None: a bare verifier).
    level : str or None
        The tissue level verification starts at (None: verify with the bare verifier).
    max_level : str
        The finest level the verification may climb to.
    correct : bool
        Whether the default method may correct a plan on a verification level.
    min_level : str
        The coarsest level a feasible verdict may come from (:data:`MIN_VERIFICATION_LEVEL`;
        capped by ``max_level``): a plan feasible on a coarser level is verified further up
        (and corrected there when it fails); when the budget cannot pay that, it is returned
        not feasible, violated ``unverified_below_<min_level>``.
    """

    ladder: Any = None
    level: str | None = None
    max_level: str = "reference"
    correct: bool = True
    min_level: str = MIN_VERIFICATION_LEVEL


def _judge(ctx: PlanningContext, plan: InsertionPlan, sim: Any, tip_bound: float,
           clearance_bound: float, level: str, estimate: Any) -> BevelSummary:
    """The verdict of one simulation of ``plan`` with its error bounds."""
    lim = ctx.problem.limits
    path, s, status, _ = as_arrays(sim)
    tip_error = float(np.hypot(*(path[-1] - ctx.target)))
    _, cmin = violation_integral(path, s, ctx.obstacles, ctx.eps_o, ctx.sample_step)
    violated: list[str] = []
    if status != "completed":
        violated.append(f"insertion:{status}")
    if math.isnan(tip_bound):
        violated.append("no_error_estimate")
    if not tip_error + (0.0 if math.isnan(tip_bound) else tip_bound) <= ctx.eps_t:
        violated.append("target")
    cl_bound = 0.0 if (math.isnan(clearance_bound) or not len(ctx.obstacles)) else clearance_bound
    if not cmin - cl_bound >= ctx.eps_o:
        violated.append("clearance")
    in_limits = (lim.y_min <= plan.y0 <= lim.y_max and lim.theta_min <= plan.theta
                 <= lim.theta_max and 0.0 <= plan.d <= lim.d_max)
    if not in_limits:
        violated.append("limits")
    return BevelSummary(
        bevel=plan.bevel, plan=plan, feasible=not violated, tip_error=tip_error,
        min_clearance=cmin, violated=tuple(violated), path=path, s=s,
        tip_error_bound=tip_bound, clearance_bound=clearance_bound, verified_fidelity=level,
        error_estimate=estimate,
    )


def _plan_of(ctx: PlanningContext, cand: Candidate) -> InsertionPlan:
    lim = ctx.problem.limits
    return InsertionPlan(float(cand.y0), float(cand.theta), cand.bevel,
                         float(min(cand.d, lim.d_max)))


def _placed(ctx: PlanningContext, ladder: Any, level: str, plan: InsertionPlan
            ) -> InsertionPlan:
    """``plan`` with its depth placed where the tip on ``level`` comes nearest the target.

    One deeper run (four cut steps or frames past the plan; causal, so its path up to the
    plan's depth is the plan's) gives the level's path around the target; its path is the
    continuous cut's (:func:`~needle_planner.core.paths.continuous_cut_path`), so the depth
    of the point nearest the target on its segments is where a run of the plan ends nearest
    it. A nearest point on the run's last segment (extrapolated past its last cut, or the
    tip still approaching) keeps the plan's depth.
    """
    sim = ladder.simulator(level)
    needle = sim.needle
    frame = float(needle.insertion_speed * needle.time_step)  # the integrator's frame [s]
    d_max = float(ctx.problem.limits.d_max)
    deeper = min(plan.d + 4.0 * max(float(needle.cut_step), frame), d_max)
    before = ladder.simulations
    run = ladder.simulate(level, replace(plan, depth=deeper))
    ctx.simulations += ladder.simulations - before
    path, s, _, _ = as_arrays(run)
    if s.size < 3:
        return plan
    near = path_point_nearest(path, s, ctx.target)
    if near.index + 2 >= s.size:
        return plan  # still approaching where the run ended: keep the plan's depth
    return replace(plan, depth=float(min(near.d, d_max)))


def _budget_pays(ctx: PlanningContext, seconds: float) -> bool:
    """Whether the rest of the planning budget covers ``seconds`` (always without a budget)."""
    return ctx.deadline - time.perf_counter() >= seconds


def _at_level(ctx: PlanningContext, ladder: Any, level: str, plan: InsertionPlan,
              search_run_s: float) -> BevelSummary:
    """``plan`` simulated at a tissue level and judged with that level's estimate.

    The depth is first re-placed at the level's own nearest approach (:func:`_placed`),
    unless the planning budget cannot pay that deeper run and the run itself (each at the
    ladder's :meth:`~.fidelity.LevelLadder.run_cost_s`, the search's mean ``search_run_s``
    when the ladder has none): then the plan is judged at the depth the search gave it (the
    verdict stays honest; only the level's own nearest approach is not sought).
    """
    if _budget_pays(ctx, 2.0 * ladder.run_cost_s(level, default=search_run_s)):
        plan = _placed(ctx, ladder, level, plan)
    before = ladder.simulations
    sim = ladder.simulate(level, plan)
    est = ladder.estimate(level, plan, sim)
    ctx.simulations += ladder.simulations - before
    return _judge(ctx, plan, sim, est.tip_error_bound, est.path_error_bound, level, est)


def _correct(ctx: PlanningContext, ladder: Any, level: str, seed: Any, summary: BevelSummary
             ) -> InsertionPlan | None:
    """Space-map the plan onto ``level`` (the default method's correction); the new plan.

    The correction aims the tip within ``eps_t - tip_error_bound`` and keeps the clearance
    ``eps_o + clearance_bound`` (the bounds of the plan being corrected, a nearby plan). When
    the bound leaves less than :data:`CORRECTION_AIM_FLOOR` ``* eps_t`` (or is not finite),
    the level cannot certify the plan, and the correction still aims there: the best plan
    returned, and the plan the next level starts from, is as near the target as this level
    makes it (before, such plans were not corrected and ended a median 1.45 mm from their
    targets at ``reference``). When no plan near keeps ``eps_o + clearance_bound`` (the
    correction does not move the plan) and the level's tip bound leaves room, it is tried
    again keeping a part of the bound (:data:`CORRECTION_CLEARANCE_FRACTIONS`): the bound is
    the corrected plan's, another plan's may be smaller, and every verdict uses its own
    (default scene, uniform contact disk: the right bevel's shortest plan kept 1.80 mm
    against 1 + 0.83 mm; with half its bound the correction found one of 1.58 +- 0.57 mm).
    """
    bound = summary.tip_error_bound
    room = ctx.eps_t - bound if math.isfinite(bound) else 0.0
    aim = max(min(default.FINE_AIM * ctx.eps_t, room), CORRECTION_AIM_FLOOR * ctx.eps_t)
    margins = [0.0]
    if len(ctx.obstacles) and math.isfinite(summary.clearance_bound):
        # keep the clearance with its bound; when no plan near can, and the level could
        # certify a plan (its tip bound leaves room), with a part of it: the bound is this
        # plan's, another plan's may be smaller, and its verdict uses its own
        fractions = CORRECTION_CLEARANCE_FRACTIONS if room > 0.0 else (1.0,)
        margins = [summary.clearance_bound * f for f in fractions]
    saved = (ctx.simulator, ctx.exact_depth, ctx.best, ctx.eps_o)
    ctx.simulator = ladder.simulator(level)
    ctx.exact_depth = bool(getattr(ctx.simulator, "tip_at_depth", False))
    plan = summary.plan
    best = None
    try:
        for margin in margins:
            ctx.best = {}
            ctx.eps_o = saved[3] + margin
            try:
                default.space_map(ctx, seed, plan.bevel, (plan.y0, plan.theta, plan.d),
                                  aim=aim)
            except StopPlanningError:
                break
            finally:
                best = ctx.best.get(plan.bevel)
            if best is not None and best.source != "grid" and (best.y0, best.theta) != (
                    plan.y0, plan.theta):
                break
    finally:
        ctx.simulator, ctx.exact_depth, ctx.best, ctx.eps_o = saved
    if best is None or best.source == "grid":
        return None
    return _plan_of(ctx, best)


def verify_plan(ctx: PlanningContext, verifier: PathSimulator, verification: Verification,
                cand: Candidate, *, method: str, seed: Any = None) -> BevelSummary:
    """Verify (and, for the default method, correct up the ladder) one candidate plan.

    Returns the first feasible verdict, climbing from ``verification.level`` to
    ``verification.max_level``; when none is feasible, the verdict at the finest level tried.
    """
    plan = _plan_of(ctx, cand)
    ladder, level = verification.ladder, verification.level
    if ladder is None or level is None:
        ctx.simulations += 1
        sim = verifier.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d)
        exact = bool(getattr(verifier, "tip_at_depth", False))
        declared = getattr(verifier, "tip_error_bound", None)
        bound = float(declared) if declared is not None else (0.0 if exact else math.nan)
        name = "kinematic" if exact else "given"
        return _judge(ctx, plan, sim, bound, bound, name, None)
    first, trusted, last = _level_range(verification)
    search_run_s = ctx.elapsed() / max(ctx.simulations, 1)  # the search's mean simulation
    return _climb(ctx, verification, plan, first, last, trusted, method, seed, search_run_s)[0]


def _level_range(verification: Verification) -> tuple[int, int, int]:
    """Ladder indices ``(first, trusted, last)`` of a ladder verification."""
    first = fidelity.ladder_index(verification.level)
    last = max(first, fidelity.ladder_index(verification.max_level))
    trusted = min(fidelity.ladder_index(verification.min_level), last)
    return first, trusted, last


def _climb(ctx: PlanningContext, verification: Verification, plan: InsertionPlan, first: int,
           last: int, trusted: int, method: str, seed: Any, search_run_s: float
           ) -> tuple[BevelSummary, InsertionPlan]:
    """:func:`verify_plan`'s climb of the ladder from level ``first`` to ``last``.

    Returns the verdict and the plan the next level would start from (the last accepted
    correction, its depth before the level's placement).
    """
    ladder = verification.ladder
    summary = None
    for i in range(first, last + 1):
        name = fidelity.ladder_level(i).name
        summary = _at_level(ctx, ladder, name, plan, search_run_s)
        can_correct = (not summary.feasible and verification.correct and method == "default"
                       and seed is not None and ("target" in summary.violated
                                                 or "clearance" in summary.violated))
        for _ in range(MAX_CORRECTIONS if can_correct else 0):
            # corrections are optional work: the budget comes first (a correction's space
            # mapping and its verdict: about CORRECTION_RUNS runs at this level)
            if ctx.out_of_time() or not _budget_pays(
                    ctx, CORRECTION_RUNS * ladder.run_cost_s(name, default=search_run_s)):
                break
            better = _correct(ctx, ladder, name, seed, summary)
            if better is None or better == summary.plan:
                break
            again = _at_level(ctx, ladder, name, better, search_run_s)
            if again.feasible or again.tip_error < summary.tip_error:
                summary, plan = again, better
            if summary.feasible:
                break
        if summary.feasible and i >= trusted:
            return summary, plan
        if i < last and not _next_level_pays(ctx, ladder, i + 1):
            return (_unverified(summary, verification.min_level) if summary.feasible
                    else summary), plan
        # not feasible, or feasible below the trusted level: the plan goes one level up
    return summary, plan


def _next_level_pays(ctx: PlanningContext, ladder: Any, i: int) -> bool:
    """Whether the budget pays for building ladder level ``i`` and two runs there."""
    nxt = fidelity.ladder_level(i)
    return _budget_pays(ctx, 2.0 * ladder.run_cost_s(nxt) + ladder.opening_cost_s(nxt))


def verify_bevels(ctx: PlanningContext, verifier: PathSimulator, verification: Verification,
                  candidates: dict[str, Candidate], *, method: str, seed: Any = None
                  ) -> dict[str, BevelSummary]:
    """Each bevel's candidate verified: all up to the trusted level before any climbs further.

    Every candidate is first verified up to the trusted level (``min_level``); only then does
    a plan not feasible there climb further, in the candidates' order, and only if no bevel
    has a feasible plan as short as it (its climb could not change the answer unless the
    finer level placed it shorter: measured in ``docs/planner.md``, "A bevel that cannot win
    is not verified further"), and, when a bevel has a feasible plan, only if it does not
    fail by more than its bounds (:func:`fails_beyond_bounds`: then no finer level passes
    it; session 17). Without those rules the verdicts are :func:`verify_plan`'s,
    the same numbers (a simulation's result does not depend on the ones before it).
    """
    if verification.ladder is None or verification.level is None:
        return {b: verify_plan(ctx, verifier, verification, cand, method=method, seed=seed)
                for b, cand in candidates.items()}
    first, trusted, last = _level_range(verification)
    upto = max(first, trusted)
    out: dict[str, BevelSummary] = {}
    resume: dict[str, tuple[InsertionPlan, float]] = {}
    for b, cand in candidates.items():
        run_s = ctx.elapsed() / max(ctx.simulations, 1)  # as verify_plan's
        out[b], plan = _climb(ctx, verification, _plan_of(ctx, cand), first, upto, trusted,
                              method, seed, run_s)
        resume[b] = (plan, run_s)
    if upto >= last:
        return out
    for b in candidates:
        summary = out[b]
        if summary.feasible:
            continue
        if any(o.feasible and o.plan.d <= summary.plan.d for o in out.values()):
            continue  # a verified plan of another bevel is no longer: this one cannot win
        if any(o.feasible for o in out.values()) and fails_beyond_bounds(ctx, summary):
            continue  # no finer level can pass it, and another bevel has a verified plan
        if not _next_level_pays(ctx, verification.ladder, upto + 1):
            continue
        plan, run_s = resume[b]
        out[b] = _climb(ctx, verification, plan, upto + 1, last, trusted, method, seed,
                        run_s)[0]
    return out


def fails_beyond_bounds(ctx: PlanningContext, summary: BevelSummary) -> bool:
    """Whether a verdict misses the tolerances by more than its own error bounds.

    True when the run completed within the limits and its tip or its clearance fails even at
    the most favourable reading of its estimate: ``tip_error - tip_error_bound > eps_t`` or
    ``min_clearance + clearance_bound < eps_o`` (finite bounds only). If the bounds hold —
    what every feasible verdict rests on — the converged model fails this plan too, so no
    finer level can pass it; a finer level could only pass a different plan, by its
    correction. :func:`verify_bevels` uses it to spare a losing bevel's climb when another
    bevel already has a verified plan (``docs/planner.md``, session 17).
    """
    if any(v not in ("target", "clearance") for v in summary.violated):
        return False
    tip_b, cl_b = summary.tip_error_bound, summary.clearance_bound
    misses = math.isfinite(tip_b) and summary.tip_error - tip_b > ctx.eps_t
    if len(ctx.obstacles) and math.isfinite(cl_b):
        misses = misses or summary.min_clearance + cl_b < ctx.eps_o
    return bool(misses)


def _unverified(summary: BevelSummary, trusted: str) -> BevelSummary:
    """A verdict of a level below the trusted one, which the budget could not confirm."""
    return replace(summary, feasible=False,
                   violated=summary.violated + (f"unverified_below_{trusted}",))


def check_corners(ctx: PlanningContext, verifier: PathSimulator, verification: Verification,
                  summary: BevelSummary) -> BevelSummary:
    """``summary`` with ``robust`` and the worst tip error over the plan's four corners.

    Each corner ``(y0 ± y0_precision, theta ± theta_precision)`` (same depth, bevel and
    bevel flips) is simulated at the verification level and judged with the nominal plan's
    bounds (counted in ``ctx.corner_simulations``, not in ``ctx.simulations``; a tissue
    simulator's :meth:`~.insertion.NeedleSimulator.simulate_plans` runs their kernels in
    threads, the same results; at ``reference`` on the plan's own model,
    :meth:`~.plan_corridor.PlanCorridorSimulator.simulate_plans`). When the rest of the
    planning budget cannot pay four runs at the verification level
    (:meth:`~.fidelity.LevelLadder.run_cost_s`) the corners are not simulated: ``robust``
    stays None.
    """
    dy, dth = float(ctx.problem.y0_precision), float(ctx.problem.theta_precision)
    plan = summary.plan
    if plan is None or (dy == 0.0 and dth == 0.0) or ctx.out_of_time():
        return summary
    ladder = verification.ladder
    if (ladder is not None and summary.verified_fidelity in fidelity.TISSUE_LADDER
            and not _budget_pays(ctx, 4.0 * ladder.run_cost_s(
                summary.verified_fidelity, default=ctx.elapsed() / max(ctx.simulations, 1)))):
        return summary  # the four corners' runs at the verification level do not fit
    tip_bound = 0.0 if math.isnan(summary.tip_error_bound) else summary.tip_error_bound
    cl_bound = 0.0 if math.isnan(summary.clearance_bound) else summary.clearance_bound
    flips = {"flip_depths": plan.flip_depths} if plan.flip_depths else {}  # kept at corners
    worst = 0.0
    robust = summary.feasible
    corners = [InsertionPlan(plan.y0 + sy * dy, plan.theta + st * dth, plan.bevel, plan.d,
                             plan.flip_depths) for sy in (-1.0, 1.0) for st in (-1.0, 1.0)]
    if ladder is not None and summary.verified_fidelity in fidelity.TISSUE_LADDER:
        simulator = ladder.simulator(summary.verified_fidelity)
    else:
        simulator = verifier
    ctx.corner_simulations += len(corners)
    batch = getattr(simulator, "simulate_plans", None)  # their kernels in threads
    if batch is not None:
        runs = batch(corners, model_of=plan)  # at reference: on the plan's own model
    else:
        runs = [simulator.simulate_path(c.y0, c.theta, c.bevel, c.d, **flips) for c in corners]
    for sim in runs:
        path, s, status, _ = as_arrays(sim)
        err = float(np.hypot(*(path[-1] - ctx.target)))
        worst = max(worst, err)
        _, cmin = violation_integral(path, s, ctx.obstacles, ctx.eps_o, ctx.sample_step)
        cl = cl_bound if len(ctx.obstacles) else 0.0
        ok = status == "completed" and err + tip_bound <= ctx.eps_t and cmin - cl >= ctx.eps_o
        robust = robust and ok
    return replace(summary, robust=bool(robust), worst_perturbed_tip_error=worst)
