"""The paper's penalty method (paper §IV-B), as faithfully as the paper specifies it.

``d`` is implied by the path point nearest the target after simulating to ``d_max``; the
penalty objective ``f̂`` (:mod:`~needle_planner.core.penalty`) is minimized over
``(y0, theta)`` by gradient descent with the limits enforced by projection every iteration:
4 unconstrained problems of 10 iterations, ``mu`` multiplied by 10 after each; derivatives by
translating the simulated path by ``Δy0`` and rotating it about ``p0`` by ``Δθ`` (no
re-simulation); one start (the middle of the limits); bevels optimized separately. Step size:
backtracking Armijo on the path-transform model (the paper gives none), one simulation per
iteration.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from needle_planner.core.geometry import rotate_points
from needle_planner.core.penalty import penalty_objective
from needle_planner.core.planning.context import Candidate, PlanningContext, as_arrays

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


def _paper_bevel(ctx: PlanningContext, bevel: str, start: tuple[float, float] | None) -> None:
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
            path, s, _status, _ = as_arrays(sim)
            d, err, viol, cmin = ctx.assess(path, s)
            ctx.offer(Candidate(x[0], x[1], bevel, d, err, cmin, viol, "paper"))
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
    path, s, _status, _ = as_arrays(sim)
    d, err, viol, cmin = ctx.assess(path, s)
    ctx.offer(Candidate(x[0], x[1], bevel, d, err, cmin, viol, "paper"))



def search(
    ctx: PlanningContext,
    bevels: Sequence[str],
    *,
    seed_simulator: Any = None,
    initial_plan: tuple[float, float] | None = None,
) -> None:
    """Run the paper's method for each bevel (``seed_simulator`` is not used).

    Parameters
    ----------
    ctx : PlanningContext
        The request's shared state (candidates are offered to it).
    bevels : sequence of str
        Bevels to optimize, each separately.
    seed_simulator : optional
        Ignored (same signature as the default method's search).
    initial_plan : (y0, theta), optional
        Start of the descent [m, rad] (default: the middle of the limits).
    """
    for b in bevels:
        _paper_bevel(ctx, b, initial_plan)
