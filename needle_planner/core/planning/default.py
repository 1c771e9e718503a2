"""The default method: kinematic seeding, refinement on the model, then space mapping.

Global seeding on the constant-curvature kinematic model over a dense ``(y0, theta)`` grid,
continuous refinement of the best distinct seeds on that model (minimize ``d`` along the curve
of plans through the target, subject to the clearance), then *space mapping* onto the
deforming-tissue simulation: the difference ``δ(s)`` between the simulated and the kinematic
path of the current plan corrects the kinematic model, which is re-optimized; repeated until
the simulated tip is on target. A few simulations per bevel, not ~40.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numba
import numpy as np

from needle_planner.core.kinematic import KinematicSimulator, path_kernel
from needle_planner.core.penalty import (
    clearance_at_least,
    nearest_kernel,
    padded_nearest,
    path_first_within,
    path_point_nearest,
    point_clearance,
    violation_integral,
)
from needle_planner.core.planning.context import (
    Candidate,
    PlanningContext,
    as_arrays,
)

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
    ctx: PlanningContext, seed: Any, bevel: str, model: "_CorrectedModel | None" = None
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
    pts, ss = ctx.seed_batch(seed, bevel, y, th)
    delta_s, shift_y, shift_z = ((model.delta_s, model.shift_y, model.shift_z)
                                 if model is not None else (_NONE,) * 3)
    # clearance only where it can matter: up to d and near the obstacles' bounding box
    # (elsewhere it exceeds eps_o + 1 mm, which ranks the same)
    lo, hi = ctx.obstacles.bbox if len(ctx.obstacles) else (np.zeros(2), np.zeros(2))
    pad = ctx.eps_o + 1e-3
    a, b, start = ctx.obstacles.edges
    err, d, cmin = _grid_kernel(pts, ss, delta_s, shift_y, shift_z, float(ctx.target[0]),
                                float(ctx.target[1]), len(ctx.obstacles) > 0,
                                float(lo[0] - pad), float(lo[1] - pad), float(hi[0] + pad),
                                float(hi[1] + pad), pad, a, b, start)
    return {"y0": y, "theta": th, "d": d, "err": err, "cmin": cmin, "shape": np.array([ny, nt])}


#: no correction (a ``delta(s)`` of one point, :func:`_corrected`)
_NONE = np.zeros(1)


@numba.njit(cache=True)
def _grid_kernel(pts, ss, delta_s, shift_y, shift_z, ty, tz, obstacles, lo_y, lo_z, hi_y, hi_z,
                 pad, a, b, start):
    """:func:`_grid_assess`'s numbers of the padded paths ``pts`` (n, m, 2), ``ss`` (n, m).

    Each path corrected by ``delta(s)`` (:func:`_corrected`), its nearest point to the
    target (:func:`~.penalty.padded_nearest`: distance ``err`` and depth ``d``) and, with
    ``obstacles``, its smallest clearance ``cmin`` over the points up to ``d``: each point
    inside the padded bounding box ``[lo, hi]`` by :func:`~.penalty.point_clearance`, each
    other one ``pad`` (``inf`` without obstacles). The same operations as the array code it
    replaced, point by point, so the same numbers.
    """
    n, m = ss.shape[0], ss.shape[1]
    err = np.empty(n)
    d = np.empty(n)
    cmin = np.full(n, np.inf)
    row = np.empty((m, 2))
    for r in range(n):
        _corrected(pts[r], ss[r], delta_s, shift_y, shift_z, row)
        err[r], d[r] = padded_nearest(row, ss[r], ty, tz)
        if not obstacles:
            continue
        upto = d[r] + 1e-12
        best = np.inf
        for j in range(m):
            if not ss[r, j] <= upto:
                continue
            py, pz = row[j, 0], row[j, 1]
            if py >= lo_y and pz >= lo_z and py <= hi_y and pz <= hi_z:
                c = point_clearance(py, pz, a, b, start)
            else:
                c = pad
            if c < best or c != c:  # np.min's rule: a NaN is the minimum
                best = c
                if c != c:
                    break
        cmin[r] = best
    return err, d, cmin


@dataclass
class _Seeds:
    """Grid seeds of one bevel: grid plans ``(y0, theta, d)`` in order and the grid error."""

    bevel: str
    plans: list[tuple[float, float, float]]
    slack: float  # how much shorter than its grid d a seed's optimum can be [m]


def _select_seeds(
    ctx: PlanningContext, grid: dict[str, np.ndarray], bevel: str, offer: bool = True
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
            Candidate(float(grid["y0"][k]), float(grid["theta"][k]), bevel, float(d[k]),
                       float(err[k]), float(cmin[k]), 0.0, "grid")
        )
    plans = [(float(grid["y0"][k]), float(grid["theta"][k]), float(d[k])) for k in chosen]
    return _Seeds(bevel, plans, slack=thr)


class _CorrectedModel:
    """Kinematic path plus a fixed correction ``delta(s)`` (space mapping of the fine model)."""

    def __init__(self, ctx: PlanningContext, seed: Any, bevel: str) -> None:
        self.ctx = ctx
        self.seed = seed
        self.bevel = bevel
        self.set_delta(np.zeros(1), np.zeros((1, 2)))
        self._kernel_args: tuple[float, tuple] | None = None

    def set_delta(self, s: np.ndarray, delta: np.ndarray) -> None:
        self.delta_s, self.delta = s, delta
        # its components as the compiled correction reads them (:func:`_corrected`)
        self.shift_y = np.ascontiguousarray(delta[:, 0], dtype=np.float64)
        self.shift_z = np.ascontiguousarray(delta[:, 1], dtype=np.float64)

    def kernel_args(self) -> tuple:
        """The kinematic seed's path-kernel arguments for this bevel and the request's depth.

        (:meth:`~.kinematic.KinematicSimulator.path_kernel_args`, made once per depth.)
        """
        depth = self.ctx.sim_depth
        if self._kernel_args is None or self._kernel_args[0] != depth:
            self._kernel_args = (depth, self.seed.path_kernel_args(self.bevel, depth))
        return self._kernel_args[1]

    def coarse(self, y0: float, theta: float) -> tuple[np.ndarray, np.ndarray]:
        """The seed model's path, not corrected (:meth:`~.context.PlanningContext.seed_path`)."""
        return self.ctx.seed_path(self.seed, self.bevel, y0, theta)

    def path(self, y0: float, theta: float) -> tuple[np.ndarray, np.ndarray]:
        path, s = self.coarse(y0, theta)
        if self.delta_s.size > 1:
            path = _corrected(path, s, self.delta_s, self.shift_y, self.shift_z,
                              np.empty_like(path))
        return path, s


@numba.njit(cache=True)
def _corrected(points, s, delta_s, shift_y, shift_z, out):
    """``out`` (k, 2): the path ``points`` (k, 2) plus the correction ``delta(s)``.

    Each component of the correction (``shift_y``, ``shift_z`` at the depths ``delta_s``) by
    ``np.interp`` at the path's depths ``s``, added point by point; without a correction
    (``delta_s`` of one point) a copy. The one rule of :meth:`_CorrectedModel.path`, the
    compiled Newton (:func:`_corrected_path`) and the grid (:func:`_grid_kernel`).
    """
    if delta_s.shape[0] > 1:
        sy = np.interp(s, delta_s, shift_y)
        sz = np.interp(s, delta_s, shift_z)
        for j in range(points.shape[0]):
            out[j, 0] = points[j, 0] + sy[j]
            out[j, 1] = points[j, 1] + sz[j]
    else:
        for j in range(points.shape[0]):
            out[j, 0] = points[j, 0]
            out[j, 1] = points[j, 1]
    return out


@dataclass
class _OnTarget:
    """A plan of the (corrected) model whose path passes through the target."""

    y0: float
    theta: float
    d: float  # first entry into the disk of radius FINE_AIM * eps_t [m]
    # slack = min(min clearance, 1 m) - eps_o - margin (margin = max(0.02 eps_o, 10 um)):
    clear: bool  # slack >= 0
    blocked: bool  # slack < 0 (neither when the clearance is not a number)


@numba.njit(cache=True)
def _clip(x: float, lo: float, hi: float) -> float:
    """``numpy.clip`` of one float (NaN stays NaN), without the array call."""
    return lo if x < lo else hi if x > hi else x


def _through_target(
    ctx: PlanningContext, model: _CorrectedModel, theta: float, y_start: float
) -> _OnTarget | None:
    """Solve y0 (theta fixed) so the model path passes through the target.

    Newton on the signed lateral offset ``h`` of the target from the path (at the nearest
    path point); translating the path by ``dy`` changes ``h`` by ``q_z dy`` (the paper's
    path-transform derivative), exact for a flat entry boundary. Where the solution lies
    beyond a y0 limit the clipped y0 is kept if its path still enters the target disk of
    radius ``FINE_AIM * eps_t``; otherwise None. On the kinematic seed model the iteration
    runs compiled (:func:`_newton_kernel`: the same arithmetic on the same kernels, so the
    same numbers); on any other seed model, interpreted (:func:`_newton_steps`).
    """
    ctx.check_time()
    lim = ctx.problem.limits
    t = ctx.target
    y0 = _clip(float(y_start), lim.y_min, lim.y_max)
    fixed_y = not lim.y_max > lim.y_min
    solved = None
    if type(model.seed) is KinematicSimulator:
        code, y_c, path, s, evals = _newton_kernel(
            y0, float(theta), lim.y_min, lim.y_max, fixed_y, float(t[0]), float(t[1]),
            model.delta_s, model.shift_y, model.shift_z, *model.kernel_args())
        ctx.seed_evaluations += int(evals)
        if code == _NEWTON_NONE:
            return None
        if code == _NEWTON_DONE:
            solved = (float(y_c), path, s)
    if solved is None:  # another seed model, or a case the kernel leaves to the seed (errors)
        solved = _newton_steps(ctx, model, theta, y0, fixed_y)
        if solved is None:
            return None
    y0, path, s = solved
    hit = path_first_within(path, s, t, FINE_AIM * ctx.eps_t)
    if hit is None:  # (a y0 clipped at a limit may still pass close enough)
        return None
    margin = max(0.02 * ctx.eps_o, 1e-5) if len(ctx.obstacles) else 0.0
    eps_o = ctx.eps_o
    # clear: min(cmin, 1) - eps_o - margin >= 0 with cmin violation_integral's minimum
    # clearance up to the entry (clearance_at_least: that verdict, computed more cheaply)
    clear = clearance_at_least(path, s, ctx.obstacles, eps_o, ctx.sample_step, hit[0],
                               lambda c: min(c, 1.0) - eps_o - margin >= 0)
    return _OnTarget(y0, theta, hit[0], clear is True, clear is False)


def _newton_steps(ctx: PlanningContext, model: _CorrectedModel, theta: float, y0: float,
                  fixed_y: bool) -> tuple[float, np.ndarray, np.ndarray] | None:
    """:func:`_through_target`'s Newton iteration on any seed model: ``(y0, path, s)``.

    None where the path runs along the entry boundary (no y0 step moves it across the
    target). :func:`_newton_kernel` is the same iteration compiled.
    """
    lim = ctx.problem.limits
    t = ctx.target
    at = math.nan  # the y0 whose path is ``path``
    for _ in range(NEWTON_STEPS):
        path, s = model.path(y0, theta)
        at = y0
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
        y_new = _clip(y0 + off / q[1], lim.y_min, lim.y_max)
        if y_new == y0:
            break
        y0 = y_new
    if at != y0:  # (the loop stopped on a path of this y0 but after its last step)
        path, s = model.path(y0, theta)
    return y0, path, s


#: Newton steps of :func:`_through_target`
NEWTON_STEPS = 12
#: :func:`_newton_kernel`'s outcomes: solved; no solution (path along the boundary); left to
#: the interpreted iteration (a y0 that is not finite, or a path beyond the batch limit: the
#: seed model's own checks then raise its error)
_NEWTON_DONE, _NEWTON_NONE, _NEWTON_INTERPRETED = 0, 1, 2


@numba.njit(cache=True)
def _corrected_path(y0, theta, delta_s, shift_y, shift_z, z0, sign, theta_d, cut, depth,
                    boundary, edge_a, edge_b, edge_kind, rigid_start, tol, flips, max_bytes):
    """:meth:`_CorrectedModel.path` on the kinematic model; ``code`` < 0: beyond the limit."""
    path, s, code = path_kernel(y0, theta, z0, sign, theta_d, cut, depth, boundary, edge_a,
                                edge_b, edge_kind, rigid_start, tol, flips, max_bytes)
    if code >= 0 and delta_s.shape[0] > 1:
        path = _corrected(path, s, delta_s, shift_y, shift_z, np.empty_like(path))
    return path, s, code


@numba.njit(cache=True)
def _newton_kernel(y0, theta, y_min, y_max, fixed_y, ty, tz, delta_s, shift_y, shift_z, z0, sign,
                   theta_d, cut, depth, boundary, edge_a, edge_b, edge_kind, rigid_start, tol,
                   flips, max_bytes):
    """:func:`_newton_steps` on the kinematic model, compiled: ``(code, y0, path, s, evals)``.

    The same operations in the same order (the path kernel, ``np.interp`` of the correction,
    the nearest-point kernel, ``hypot``), so the same numbers; ``code`` as
    :data:`_NEWTON_DONE`; ``evals`` the paths made.
    """
    evals = 0
    at = np.nan  # the y0 whose path is ``path``
    path = np.empty((0, 2))
    s = np.empty(0)
    steps = 0
    while at != y0:  # a path for each new y0: NEWTON_STEPS steps, then the last y0's path
        if not math.isfinite(y0):
            return _NEWTON_INTERPRETED, y0, path, s, evals
        path, s, code = _corrected_path(y0, theta, delta_s, shift_y, shift_z, z0, sign, theta_d,
                                        cut, depth, boundary, edge_a, edge_b, edge_kind,
                                        rigid_start, tol, flips, max_bytes)
        evals += 1
        if code < 0:
            return _NEWTON_INTERPRETED, y0, path, s, evals
        at = y0
        if steps == NEWTON_STEPS:
            break
        steps += 1
        i, _, cy, cz, dist = nearest_kernel(path, ty, tz)
        i = min(i, path.shape[0] - 2)
        qy = path[i + 1, 0] - path[i, 0]
        qz = path[i + 1, 1] - path[i, 1]
        n = max(np.hypot(qy, qz), 1e-300)
        qy = qy / n
        qz = qz / n
        off = qz * (ty - cy) - qy * (tz - cz)
        if dist <= 1e-9 or fixed_y:
            break
        if abs(qz) < 1e-6:
            return _NEWTON_NONE, y0, path, s, evals
        y0 = _clip(y0 + off / qz, y_min, y_max)
    return _NEWTON_DONE, y0, path, s, evals


def _refine_on_model(
    ctx: PlanningContext, model: _CorrectedModel, x0: tuple[float, float, float], width: float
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
        return None if sol is None or sol.blocked else (sol.y0, sol.theta, sol.d)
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
            worse = cur is None or (prev is not None and cur.d > prev.d and cur.clear)
            # at least a grid cell each way, two if nothing reaches the target yet
            if (k >= 4 and worse and found) or (k >= 8 and not found) or k >= 40:
                break
            prev = cur
            k += 1
    thetas = sorted(pts)
    clear = [th for th in thetas if pts[th] is not None and pts[th].clear]
    if not clear:
        return None
    best_th = min(clear, key=lambda th: pts[th].d)
    j = thetas.index(best_th)
    best = pts[best_th]
    for nb in (j - 1, j + 1):
        if nb < 0 or nb >= len(thetas):
            continue
        other = pts[thetas[nb]]
        if other is not None and other.clear:
            continue
        # bisection toward the blocked (or unreachable) neighbour: the clear boundary
        lo_th, hi_th = best_th, thetas[nb]
        for _ in range(30):
            mid = 0.5 * (lo_th + hi_th)
            sol = _through_target(ctx, model, mid, best.y0)
            if sol is not None and sol.clear:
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
    if all(pts[thetas[i]] is not None and pts[thetas[i]].clear for i in (lo_i, hi_i)):
        g = (math.sqrt(5.0) - 1.0) / 2.0
        c_th = b_th - g * (b_th - a_th)
        d_th = a_th + g * (b_th - a_th)

        def dval(th: float) -> float:
            sol = _through_target(ctx, model, th, best.y0)
            if sol is None or sol.blocked:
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
    """Depth at which a simulated path has its tip within ``radius`` of the target (or None).

    For a simulator whose insertion to depth ``d`` ends exactly at ``s = d`` (``tip_at_depth``,
    the kinematic model, exact at any depth) that is the shortest such depth: the entry into
    the disk on a segment. Otherwise (the tissue simulation, whose path is the continuous
    cut's, :func:`~needle_planner.core.paths.continuous_cut_path`, and carries a
    discretization error) it is the closest approach on the path's segments, so the rest of
    ``eps_t`` is margin for the error bound.
    """
    if exact:
        return path_first_within(path, s, target, radius)
    near = path_point_nearest(path, s, target)
    if near.distance > radius:
        return None
    return near.d, near.point.copy()


def space_map(ctx: PlanningContext, seed: Any, bevel: str, x: tuple[float, float, float],
              aim: float | None = None) -> bool:
    """Space mapping from a kinematic optimum onto ``ctx.simulator``; True when on target.

    ``aim``: the tip must come within this distance [m] of the target (default
    ``FINE_AIM * eps_t``); the verification passes ``eps_t`` minus the level's error bound.
    """
    cut = float(getattr(seed, "cut_step", 1e-3))
    r_f = FINE_AIM * ctx.eps_t if aim is None else float(aim)
    model = _CorrectedModel(ctx, seed, bevel)
    sim_exact = ctx.exact_depth
    for _ in range(MAX_SPACE_MAPPING):
        depth = min(ctx.sim_depth, x[2] + max(0.08 * x[2], 6.0 * cut))
        sim = ctx.simulate(x[0], x[1], bevel, depth)
        path, s, status, _ = as_arrays(sim)
        d, err, viol, cmin = ctx.assess(path, s)
        ctx.offer(Candidate(x[0], x[1], bevel, d, err, cmin, viol, "nearest"))
        success = False
        hit = _first_reach(sim_exact, path, s, ctx.target, r_f)
        if hit is not None:
            viol_e, cmin_e = violation_integral(
                path, s, ctx.obstacles, ctx.eps_o, ctx.sample_step, depth=hit[0]
            )
            err_e = float(np.hypot(*(hit[1] - ctx.target)))
            ctx.offer(Candidate(x[0], x[1], bevel, hit[0], err_e, cmin_e, viol_e, "entry"))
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


def _default_bevel(ctx: PlanningContext, seed: Any, seeds: _Seeds) -> None:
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
        space_map(ctx, seed, seeds.bevel, xr)



def search(
    ctx: PlanningContext,
    bevels: Sequence[str],
    *,
    seed_simulator: Any = None,
    initial_plan: tuple[float, float] | None = None,
) -> None:
    """Run the default method: seed every bevel, then refine the most promising bevel first.

    Parameters
    ----------
    ctx : PlanningContext
        The request's shared state (candidates are offered to it).
    bevels : sequence of str
        Bevels to plan.
    seed_simulator : KinematicSimulator
        The cheap model of the seeding and of the space mapping (``simulate_batch`` used when
        it has one). Required.
    initial_plan : optional
        Ignored (same signature as the paper's method).
    """
    if seed_simulator is None:
        raise ValueError("method='default' needs a seed_simulator (a KinematicSimulator)")
    seeds = {}
    for b in bevels:
        seeds[b] = _select_seeds(ctx, _grid_assess(ctx, seed_simulator, b), b)
        ctx.iteration(b)
    order = sorted(bevels, key=lambda b: seeds[b].plans[0][2] if seeds[b].plans else math.inf)
    for b in order:
        _default_bevel(ctx, seed_simulator, seeds[b])
