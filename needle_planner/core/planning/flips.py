"""Planning with bevel flips: a lattice search over arcs, local refinement, verification.

A plan may rotate the bevel by 180° at insertion depths ``f_1 < ... < f_K`` inside
``(0, d)`` (:attr:`~needle_planner.core.paths.InsertionPlan.flip_depths`); the objective is
``d + flip_cost * K`` (:class:`~.problem.PlanningProblem`). The search has three stages:

1. **Lattice search** (:func:`lattice_search`), global, in the kinematic model: from every
   start ``(y0, theta, bevel)`` of a grid the needle advances in steps of
   :data:`FLIP_STEP` (a whole number of cut steps, the flip grid); after each step it either
   keeps its bevel or flips it. A state is the tip's position and heading, its bevel side and
   the flips used; states of one step are merged on a grid of cells
   (:data:`POSITION_BIN`, :data:`HEADING_BIN`) keeping, per cell and side, only states that
   are shallower than every state with fewer flips (dynamic programming over arcs), and
   states whose lower bound ``s + |tip - t| + flip_cost * flips`` cannot beat the best plan
   known are dropped (the bound starts at the verified single-arc plan's cost). The chords
   are the kinematic model's own (a flip acts from the first cut step at or after its
   depth), so a lattice path *is* a kinematic path.
2. **Refinement** on the kinematic model: for the flip depths of a lattice plan, the default
   method's refinement (:func:`~.default._refine_on_model`: the plans through the target as
   a curve in ``(y0, theta)``, shortest clear point) on the kinematic model with those flips;
   then each flip depth is moved by a shrinking step while the plan gets shorter and stays
   clear (coordinate search, ``y0`` re-solved through the target).
3. **Verification** exactly as for a single-arc plan (:func:`~.verify.verify_plan`, its
   rules unchanged: error bounds, level climbing, space-mapping corrections, corners), with
   every simulator bound to the plan's flips (:class:`FlipBound`, :class:`_FlipLadder`).

:func:`plan_flips` runs the three stages and returns the verified flip plan; the facade
(:func:`~needle_planner.core.planning.plan_insertion`) keeps the single-arc plan when it is
feasible and its cost is not more than the flip plan's.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np
import shapely

from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.geometry import point_in_polygon
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.penalty import violation_integral
from needle_planner.core.planning import default
from needle_planner.core.planning.context import Candidate, PlanningContext
from needle_planner.core.planning.problem import BevelSummary
from needle_planner.core.planning.verify import Verification, verify_plan

#: depth between two possible flips of the lattice [m] (rounded to whole cut steps)
FLIP_STEP = 2.5e-3
#: lattice cell size in position [m] and heading [rad] (states of one cell are merged)
POSITION_BIN = 0.25e-3
HEADING_BIN = math.radians(0.25)
#: raster step [m] of the obstacle clearance the lattice checks its chords against
CLEARANCE_RASTER = 0.5e-3
#: most lattice states kept per step (the lowest lower bounds)
BEAM = 4000
#: starts of the lattice per bevel (locations x angles)
START_Y = 41
START_THETA = 41
#: lattice plans refined on the kinematic model (distinct flip lists, cheapest first)
MAX_REFINED = 2
#: lattice plans up to this much [m] costlier than the cheapest found are kept (alternatives)
PRUNE_SLACK = FLIP_STEP
#: searches again with a larger clearance after a verification missed it (tissue levels)
MARGIN_RETRIES = 1
#: coordinate-search steps of the flip depths, in units of FLIP_STEP
FLIP_SHIFTS = (0.5, 0.25, 0.125, 0.0625)


# --------------------------------------------------------------------------------------------
# simulators bound to a flip list
# --------------------------------------------------------------------------------------------
class FlipBound:
    """A simulator whose insertions all use the flip depths ``flips`` [m].

    ``simulate_path(y0, theta, bevel, depth)`` simulates with the flips shallower than
    ``depth`` (the plan inserted to ``depth``); ``simulate_batch`` likewise. Every other
    attribute is the wrapped simulator's, so the planner's code for single-arc plans (the
    refinement, the verification and its level ladder) runs unchanged on flip plans.

    Parameters
    ----------
    simulator : PathSimulator
        A simulator whose ``simulate_path`` takes ``flip_depths=`` (else a plan with flips
        raises :class:`~needle_planner.core.errors.InvalidRequestError`: never ignored).
    flips : sequence of float
        Flip depths [m], strictly increasing and positive.
    """

    def __init__(self, simulator: Any, flips: Sequence[float]) -> None:
        self.simulator = simulator
        self.flips = tuple(float(f) for f in flips)
        try:
            params = inspect.signature(simulator.simulate_path).parameters
        except (TypeError, ValueError):
            params = {}
        self._takes_flips = "flip_depths" in params

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["simulator"], name)

    def flips_before(self, depth: float) -> tuple[float, ...]:
        """The flips [m] a plan inserted to ``depth`` [m] uses (those ``< depth``)."""
        return tuple(f for f in self.flips if f < depth)

    def simulate_path(self, y0: float, theta: float, bevel: str, depth: float,
                      flip_depths: Sequence[float] | None = None) -> Any:
        """The insertion ``(y0, theta, bevel)`` to ``depth`` [m] with the bound flips.

        An explicit ``flip_depths`` (a caller that passes the plan's own flips) is used as
        given.
        """
        flips = (self.flips_before(float(depth)) if flip_depths is None
                 else tuple(float(f) for f in flip_depths))
        if not flips:
            return self.simulator.simulate_path(y0, theta, bevel, depth)
        if not self._takes_flips:
            raise InvalidRequestError("flip_depths", flips, f"{type(self.simulator).__name__}"
                                      " cannot simulate bevel flips")
        return self.simulator.simulate_path(y0, theta, bevel, depth, flip_depths=flips)

    def simulate_batch(self, y0: np.ndarray, theta: np.ndarray, bevel: str, depth: float,
                       use_numba: bool = True) -> Any:
        """The batch of the wrapped kinematic simulator, with the bound flips."""
        flips = self.flips_before(float(depth))
        return self.simulator.simulate_batch(y0, theta, bevel, depth, use_numba,
                                             flip_depths=flips)


class _FlipLadder(fidelity.LevelLadder):
    """A scene's level ladder whose simulators are bound to one flip list."""

    def __init__(self, base: fidelity.LevelLadder, flips: Sequence[float]) -> None:
        super().__init__(base.scene, base.rules, simulators={})
        self._base = base
        self._flips = tuple(flips)
        self._bound: dict[str, FlipBound] = {}

    def simulator(self, level: str | fidelity.FidelityLevel) -> Any:
        name = level.name if isinstance(level, fidelity.FidelityLevel) else level
        hit = self._bound.get(name)
        if hit is None:
            hit = FlipBound(self._base.simulator(level), self._flips)
            self._bound[name] = hit
        return hit


# --------------------------------------------------------------------------------------------
# lattice search
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LatticePlan:
    """A plan the lattice search found: kinematic start, flips [m], depth [m] and cost [m]."""

    y0: float
    theta: float
    bevel: str
    flips: tuple[float, ...]
    d: float
    cost: float


@dataclass
class _Level:
    """States after one lattice step (parallel arrays)."""

    p: np.ndarray  # (n, 2) tip [m]
    phi: np.ndarray  # (n,) heading of the last chord [rad]
    sign: np.ndarray  # (n,) current bevel sign (+1 left, -1 right)
    n: np.ndarray  # (n,) flips used
    s: np.ndarray  # (n,) insertion depth [m]
    start: np.ndarray  # (n,) index of the start
    parent: np.ndarray  # (n,) index in the previous level
    flipped: np.ndarray  # (n,) whether the step began with a flip


def _free_region(seed: Any) -> Any:
    """Prepared shapely geometry of the soft tissue (boundary minus rigid regions)."""
    free = shapely.Polygon(seed.boundary)
    for poly in getattr(seed, "rigid_polygons", ()):
        free = free.difference(shapely.Polygon(poly))
    shapely.prepare(free)
    return free


def _entry_depths(seed: Any, y: np.ndarray, th: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry point, entry depth [m] and 'entered' of each straight start ray.

    The first crossing of the ray from ``p0 = (y0, z0)`` along ``theta`` with the tissue
    boundary (depth 0 for a base inside the tissue), as the kinematic model computes it.
    """
    p0 = np.stack([y, np.full(y.size, float(seed.z0))], axis=1)
    q = np.stack([np.sin(th), np.cos(th)], axis=1)
    a = np.asarray(seed.boundary, dtype=np.float64)
    e = np.roll(a, -1, axis=0) - a
    ap = a[None, :, :] - p0[:, None, :]
    den = q[:, None, 0] * e[None, :, 1] - q[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = (ap[..., 0] * e[None, :, 1] - ap[..., 1] * e[None, :, 0]) / den
        uu = (ap[..., 0] * q[:, None, 1] - ap[..., 1] * q[:, None, 0]) / den
    hit = (np.abs(den) > 1e-300) & (uu >= -1e-12) & (uu <= 1.0 + 1e-12) & (tt >= 0.0)
    s_e = np.where(hit, tt, np.inf).min(axis=1)
    s_e[np.atleast_1d(point_in_polygon(p0, a))] = 0.0
    entered = np.isfinite(s_e)
    entry = p0 + np.where(entered, s_e, 0.0)[:, None] * q
    return entry, s_e, entered


def lattice_search(ctx: PlanningContext, seed: Any, bevels: Sequence[str], max_flips: int,
                   flip_cost: float, bound: float = math.inf) -> list[LatticePlan]:
    """Plans with 1..``max_flips`` flips reaching the target (kinematic model), cheapest first.

    See the module docstring. ``bound`` [m]: only plans cheaper than it are sought (the
    verified single-arc plan's depth); plans within :data:`PRUNE_SLACK` of the cheapest
    found are kept as alternatives for the refinement. Each returned plan's path, simulated
    by the kinematic model with its flips, enters the disk of radius ``FINE_AIM * eps_t`` at
    depth ``d`` keeping every chord's ends and midpoint ``eps_o + cut_step / 4`` from the
    obstacles (so every point of every chord keeps ``eps_o``: each lies within a quarter
    chord of a checked point). One plan per distinct start and flip count.
    """
    c = float(seed.cut_step)
    td = float(seed.deflection_angle)
    m = max(1, int(round(FLIP_STEP / c)))
    lim = ctx.problem.limits
    d_max = min(float(lim.d_max), ctx.sim_depth)
    t = ctx.target
    r = default.FINE_AIM * ctx.eps_t
    need = ctx.eps_o + 0.25 * c + max(0.02 * ctx.eps_o, 1e-5)
    obstacles = ctx.obstacles
    free = _free_region(seed)
    field = _ClearanceField(obstacles, seed.boundary) if len(obstacles) else None
    st = _start_states(ctx, seed, bevels)
    if st["y0"].size == 0:
        return []
    k = np.arange(1, m + 1, dtype=np.float64)
    level = _Level(
        p=st["entry"], phi=st["theta"].copy(), sign=st["sign"].copy(),
        n=np.zeros(st["y0"].size, dtype=np.int64), s=st["s"].copy(),
        start=np.arange(st["y0"].size), parent=np.full(st["y0"].size, -1),
        flipped=np.zeros(st["y0"].size, dtype=bool),
    )
    history: list[_Level] = [level]
    bound = float(bound)
    best = math.inf
    found: list[tuple[float, float, int, int, bool, int]] = []  # cost, d, level, parent, ...
    while level.s.size:
        ctx.check_time()
        # children: keep the bevel (all), flip it (states with flips left, not at the entry)
        can = (level.n < max_flips) & (level.s > st["s"][level.start] + 0.5 * c)
        par = np.concatenate([np.arange(level.s.size), np.flatnonzero(can)])
        flipped = np.concatenate([np.zeros(level.s.size, dtype=bool), np.ones(can.sum(), bool)])
        sign = np.where(flipped, -level.sign[par], level.sign[par])
        n = level.n[par] + flipped
        phi = level.phi[par][:, None] + sign[:, None] * td * k[None, :]
        verts = level.p[par][:, None, :] + c * np.cumsum(
            np.stack([np.sin(phi), np.cos(phi)], axis=-1), axis=1)
        s0 = level.s[par]
        flat = verts.reshape(-1, 2)
        ok = shapely.contains_xy(free, flat[:, 0], flat[:, 1]).reshape(verts.shape[:2])
        if field is not None:
            prev = np.concatenate([level.p[par][:, None, :], verts[:, :-1]], axis=1)
            mid = (0.5 * (prev + verts)).reshape(-1, 2)
            ok &= (field.clear(flat, need) & field.clear(mid, need)).reshape(ok.shape)
        ok &= (s0[:, None] + c * k[None, :]) <= d_max
        prefix = np.cumprod(ok, axis=1).astype(bool)  # vertices 1..j all valid
        # target: first chord entering the disk (segment/disk quadratic, as path_first_within)
        a = np.concatenate([level.p[par][:, None, :], verts[:, :-1]], axis=1) - t
        e = verts - (a + t)
        A = np.einsum("nij,nij->ni", e, e)
        B = np.einsum("nij,nij->ni", a, e)
        C = np.einsum("nij,nij->ni", a, a) - r * r
        disc = B * B - A * C
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.where(disc >= 0.0, (-B - np.sqrt(np.maximum(disc, 0.0))) / A, np.inf)
        u = np.where(C <= 0.0, 0.0, u)
        hit = (u >= 0.0) & (u <= 1.0) & prefix & (n[:, None] > 0)
        any_hit = hit.any(axis=1)
        for i in np.flatnonzero(any_hit):
            j = int(np.argmax(hit[i]))
            d = float(s0[i] + (j + float(u[i, j])) * c)
            cost = d + flip_cost * int(n[i])
            if cost < bound and cost < best + PRUNE_SLACK:
                found.append((cost, d, len(history), int(par[i]), bool(flipped[i]),
                              int(level.start[par[i]])))
                best = min(best, cost)
        alive = prefix[:, -1] & ~any_hit
        tip = verts[:, -1]
        s1 = s0 + m * c
        dist = np.maximum(np.hypot(tip[:, 0] - t[0], tip[:, 1] - t[1]) - r, 0.0)
        lower = s1 + dist + flip_cost * n
        alive &= (lower < min(best + PRUNE_SLACK, bound)) & (s1 + dist <= d_max)
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        idx = _merge(tip[idx], phi[idx, -1], sign[idx], n[idx], s1[idx], lower[idx], idx)
        level = _Level(p=tip[idx], phi=phi[idx, -1], sign=sign[idx], n=n[idx], s=s1[idx],
                       start=level.start[par[idx]], parent=par[idx], flipped=flipped[idx])
        history.append(level)
    found.sort()
    return _backtrack(found, history, st, c, flip_cost)


class _ClearanceField:
    """Obstacle clearance on a raster of the tissue, to decide most points without the polygons.

    The signed clearance is 1-Lipschitz, so at a point within ``r`` of a raster node it lies
    within ``r`` of the node's value: :meth:`clear` answers from the nearest node where that
    decides, and evaluates the polygons (``ObstacleSet.signed_clearance_fast``) only for the
    points within ``r`` of the threshold.
    """

    def __init__(self, obstacles: Any, boundary: np.ndarray) -> None:
        self.obstacles = obstacles
        lo = np.asarray(boundary, dtype=float).min(axis=0)
        hi = np.asarray(boundary, dtype=float).max(axis=0)
        self.step = CLEARANCE_RASTER
        self.lo = lo
        self.shape = (np.ceil((hi - lo) / self.step).astype(np.int64) + 1)
        ys = lo[0] + self.step * np.arange(self.shape[0])
        zs = lo[1] + self.step * np.arange(self.shape[1])
        nodes = np.stack(np.meshgrid(ys, zs, indexing="ij"), axis=-1).reshape(-1, 2)
        self.values = obstacles.signed_clearance_fast(nodes).reshape(tuple(self.shape))
        self.radius = self.step * math.sqrt(0.5)  # farthest a point is from its nearest node

    def clear(self, points: np.ndarray, need: float) -> np.ndarray:
        """Whether the signed clearance of each point is ``>= need`` [m] (exact answer)."""
        idx = np.rint((points - self.lo) / self.step).astype(np.int64)
        iy = np.clip(idx[:, 0], 0, self.shape[0] - 1)
        iz = np.clip(idx[:, 1], 0, self.shape[1] - 1)
        node = self.lo + self.step * np.stack([iy, iz], axis=1)
        r = np.hypot(*(points - node).T)  # distance to the node (outside the raster: larger)
        v = self.values[iy, iz]
        out = v - r >= need
        unsure = ~out & (v + r >= need)
        if np.any(unsure):
            out[unsure] = self.obstacles.signed_clearance_fast(points[unsure]) >= need
        return out


def _merge(tip: np.ndarray, phi: np.ndarray, sign: np.ndarray, n: np.ndarray, s: np.ndarray,
           lower: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Indices kept: per lattice cell and side, states shallower than any with fewer flips.

    When more than :data:`BEAM` states remain, half the beam keeps the lowest lower bounds
    (the states nearest the target) and the other half the rest spread out: their cells are
    coarsened (doubled) until they fit, so a detour that starts away from the target (around
    an obstacle) and the flip counts a dear flip cost ranks last keep representatives.
    """
    keep = _cells_best(tip, phi, sign, n, s, 1.0)
    if keep.size <= BEAM:
        return idx[keep]
    half = BEAM // 2
    part = np.argpartition(lower[keep], half)
    near, rest = keep[part[:half]], keep[part[half:]]
    factor = 1.0
    while rest.size > BEAM - half and factor < 64.0:
        factor *= 2.0
        rest = rest[_cells_best(tip[rest], phi[rest], sign[rest], n[rest], s[rest], factor,
                                per_flip_count=True)]
    if rest.size > BEAM - half:
        rest = rest[np.argpartition(lower[rest], BEAM - half)[:BEAM - half]]
    return idx[np.concatenate([near, rest])]


def _cells_best(tip: np.ndarray, phi: np.ndarray, sign: np.ndarray, n: np.ndarray,
                s: np.ndarray, factor: float, per_flip_count: bool = False) -> np.ndarray:
    """Per cell (bins times ``factor``) and side: states shallower than all with fewer flips.

    With ``per_flip_count`` the flip count is part of the cell (the shallowest state of each
    count is kept: a coarse cell holds states too different for one to dominate another).
    """
    iy = np.floor(tip[:, 0] / (POSITION_BIN * factor)).astype(np.int64)
    iz = np.floor(tip[:, 1] / (POSITION_BIN * factor)).astype(np.int64)
    ip = np.floor(phi / (HEADING_BIN * factor)).astype(np.int64)
    iy, iz, ip = iy - iy.min(), iz - iz.min(), ip - ip.min()
    key = ((iy * (iz.max() + 1) + iz) * (ip.max() + 1) + ip) * 2 + (sign > 0)
    if per_flip_count:
        key = key * (int(n.max()) + 1) + n
    _, group = np.unique(key, return_inverse=True)
    order = np.lexsort((s, n, group))
    g, sv = group[order], s[order]
    v = sv - 10.0 * g  # groups in increasing order: a running minimum restarts per group
    run = np.minimum.accumulate(v)
    prev = np.concatenate([[np.inf], run[:-1]])
    first = np.concatenate([[True], g[1:] != g[:-1]])
    return order[first | (v < prev - 1e-12)]


def _backtrack(found: list, history: list[_Level], st: dict[str, np.ndarray], c: float,
               flip_cost: float) -> list[LatticePlan]:
    """Lattice plans of the hits (flip depths from the parents' chain), one per flip list."""
    out: list[LatticePlan] = []
    seen: set[tuple] = set()
    for cost, d, lev, parent, flipped, start in found:
        depths: list[float] = []
        if flipped:
            depths.append(float(history[lev - 1].s[parent]) - 0.25 * c)
        i, j = lev - 1, parent
        while i > 0:
            node = history[i]
            if node.flipped[j]:
                depths.append(float(history[i - 1].s[node.parent[j]]) - 0.25 * c)
            j = int(node.parent[j])
            i -= 1
        flips = tuple(sorted(depths))
        bevel = "left" if st["sign"][start] > 0 else "right"
        key = (bevel, round(float(st["y0"][start]), 9), round(float(st["theta"][start]), 9),
               len(flips))
        if key in seen:
            continue
        seen.add(key)
        out.append(LatticePlan(float(st["y0"][start]), float(st["theta"][start]), bevel, flips,
                               d, cost))
        if len(out) >= MAX_REFINED:
            break
    return out


def _start_states(ctx: PlanningContext, seed: Any, bevels: Sequence[str]
                  ) -> dict[str, np.ndarray]:
    """Every start of the lattice: ``y0, theta, sign, entry point, entry depth``."""
    lim = ctx.problem.limits
    ny = START_Y if lim.y_max > lim.y_min else 1
    nt = START_THETA if lim.theta_max > lim.theta_min else 1
    Y, T = np.meshgrid(np.linspace(lim.y_min, lim.y_max, ny),
                       np.linspace(lim.theta_min, lim.theta_max, nt), indexing="ij")
    y, th = Y.ravel(), T.ravel()
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("y0", "theta", "sign", "entry", "s")}
    entry, s_e, entered = _entry_depths(seed, y, th)
    ctx.seed_evaluations += y.size
    ok = entered & (s_e < ctx.sim_depth)
    for b in bevels:
        cols["y0"].append(y[ok])
        cols["theta"].append(th[ok])
        cols["sign"].append(np.full(int(ok.sum()), 1.0 if b == "left" else -1.0))
        cols["entry"].append(entry[ok])
        cols["s"].append(s_e[ok])
    return {k: np.concatenate(v) for k, v in cols.items()}


# --------------------------------------------------------------------------------------------
# refinement on the kinematic model
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlipCandidate:
    """A flip plan evaluated on the kinematic model (tip error, clearance, cost)."""

    candidate: Candidate
    flips: tuple[float, ...]
    cost: float

    @property
    def plan(self) -> InsertionPlan:
        """The plan with its flips."""
        c = self.candidate
        return InsertionPlan(c.y0, c.theta, c.bevel, c.d, self.flips)


def _valid_flips(flips: Sequence[float], d: float) -> bool:
    return all(0.0 < f < d for f in flips) and all(b > a for a, b in zip(flips, flips[1:]))


def _through(ctx: PlanningContext, seed: Any, bevel: str, flips: tuple[float, ...],
             theta: float, y0: float) -> tuple[float, float, float] | None:
    """``(y0, theta, d)`` through the target with ``flips`` at ``theta`` (clear), or None."""
    model = default._CorrectedModel(ctx, FlipBound(seed, flips), bevel)
    sol = default._through_target(ctx, model, theta, y0)
    if sol is None or sol.blocked:
        return None
    return sol.y0, sol.theta, sol.d


def _cost(flips: Sequence[float], d: float, flip_cost: float) -> float:
    return d + flip_cost * sum(1 for f in flips if f < d)


def refine(ctx: PlanningContext, seed: Any, lp: LatticePlan, flip_cost: float
           ) -> FlipCandidate | None:
    """A lattice plan refined on the kinematic model (see the module docstring), evaluated.

    Returns None when the refined plan does not meet the tolerances on the kinematic model
    (the lattice plan itself meets them by construction, so that is rare).
    """
    flips = lp.flips
    x = (lp.y0, lp.theta, lp.d)
    model = default._CorrectedModel(ctx, FlipBound(seed, flips), lp.bevel)
    xr = default._refine_on_model(ctx, model, x, ctx.grid_dtheta)
    if xr is not None and xr[2] < x[2]:
        x = xr
    cost = _cost(flips, x[2], flip_cost)
    for shift in FLIP_SHIFTS:
        step = shift * FLIP_STEP
        improved = True
        while improved:
            improved = False
            ctx.check_time()
            trials: list[tuple[float, ...]] = []
            for i in range(len(flips)):
                trials.append(flips[:i] + flips[i + 1:])  # without flip i
                for sgn in (-1.0, 1.0):
                    trials.append(flips[:i] + (flips[i] + sgn * step,) + flips[i + 1:])
            for trial in trials:
                if not _valid_flips(trial, x[2] + step):
                    continue
                got = _through(ctx, seed, lp.bevel, trial, x[1], x[0])
                if got is None:
                    continue
                kept = tuple(f for f in trial if f < got[2])
                c_new = _cost(kept, got[2], flip_cost)
                if c_new < cost - 1e-9:
                    flips, x, cost, improved = kept, got, c_new, True
                    break
    return evaluate(ctx, seed, lp.bevel, x[0], x[1], x[2], flips, flip_cost)


def evaluate(ctx: PlanningContext, seed: Any, bevel: str, y0: float, theta: float, d: float,
             flips: tuple[float, ...], flip_cost: float) -> FlipCandidate | None:
    """The plan simulated on the kinematic model; None unless it meets both tolerances."""
    lim = ctx.problem.limits
    d = float(min(d, lim.d_max))
    flips = tuple(f for f in flips if f < d)
    ctx.seed_evaluations += 1
    sim = FlipBound(seed, flips).simulate_path(y0, theta, bevel, d)
    path, s = np.asarray(sim.path, dtype=float), np.asarray(sim.s, dtype=float)
    if str(sim.status) != "completed":
        return None
    err = float(np.hypot(*(path[-1] - ctx.target)))
    viol, cmin = violation_integral(path, s, ctx.obstacles, ctx.eps_o,
                                            ctx.sample_step)
    cand = Candidate(float(y0), float(theta), bevel, d, err, cmin, viol, "flips")
    if not cand.feasible(ctx.eps_t, ctx.eps_o):
        return None
    return FlipCandidate(cand, flips, _cost(flips, d, flip_cost))


# --------------------------------------------------------------------------------------------
# the flip search of a request
# --------------------------------------------------------------------------------------------
def _bound_verification(verification: Verification, flips: Sequence[float]) -> Verification:
    if verification.ladder is None:
        return verification
    return replace(verification, ladder=_FlipLadder(verification.ladder, flips))


def verify_flip_plan(ctx: PlanningContext, verifier: Any, verification: Verification,
                     fc: FlipCandidate, seed: Any) -> BevelSummary:
    """Verify a flip plan with :func:`~.verify.verify_plan` (its rules, flips bound)."""
    summary = verify_plan(ctx, FlipBound(verifier, fc.flips),
                          _bound_verification(verification, fc.flips), fc.candidate,
                          method="default", seed=FlipBound(seed, fc.flips))
    return _with_flips(summary, fc.flips)


def _with_flips(summary: BevelSummary, flips: Sequence[float]) -> BevelSummary:
    plan = summary.plan
    kept = tuple(f for f in flips if f < plan.d)
    return replace(summary, plan=replace(plan, flip_depths=kept))


def _search(ctx: PlanningContext, bevels: Sequence[str], seed: Any, max_flips: int,
            flip_cost: float, bound: float) -> FlipCandidate | None:
    """Lattice search and refinement: the cheapest kinematic flip plan (None: none found)."""
    lattice = lattice_search(ctx, seed, bevels, max_flips, flip_cost, bound)
    if lattice:
        ctx.iteration(lattice[0].bevel)
    refined: list[FlipCandidate] = []
    for lp in lattice:
        fc = refine(ctx, seed, lp, flip_cost)
        if fc is None:
            fc = evaluate(ctx, seed, lp.bevel, lp.y0, lp.theta, lp.d, lp.flips, flip_cost)
        if fc is not None and fc.cost < bound:
            refined.append(fc)
        ctx.iteration(lp.bevel)
    return min(refined, key=lambda f: f.cost) if refined else None


def plan_flips(ctx: PlanningContext, bevels: Sequence[str], seed: Any, verifier: Any,
               verification: Verification, *, max_flips: int, flip_cost: float,
               bound: float = math.inf) -> BevelSummary | None:
    """The verified best flip plan of a request cheaper than ``bound`` [m], or None.

    Lattice search (:func:`lattice_search`), refinement of the cheapest lattice plans
    (:func:`refine`), then verification of the cheapest refined one
    (:func:`verify_flip_plan`). None when no plan with flips beats ``bound`` on the
    kinematic model.

    A plan that fails the verification on its clearance (the tissue's deformation moved the
    path, or the clearance's error bound ate the margin) is searched again, up to
    :data:`MARGIN_RETRIES` times, keeping ``eps_o`` plus the clearance it missed by (the
    kinematic search's shortest plans graze the obstacles at ``eps_o``); the verification
    always judges against the request's own ``eps_o``. The best verdict is returned
    (feasible first, then the smaller excess).
    """
    eps_o = ctx.eps_o
    extra = 0.0
    best: BevelSummary | None = None
    for _ in range(1 + MARGIN_RETRIES):
        ctx.eps_o = eps_o + extra
        try:
            fc = _search(ctx, bevels, seed, max_flips, flip_cost, bound)
        finally:
            ctx.eps_o = eps_o
        if fc is None:
            break
        summary = verify_flip_plan(ctx, verifier, verification, fc, seed)
        if best is None or _verdict_key(summary, ctx) < _verdict_key(best, ctx):
            best = summary
        if best.feasible or "clearance" not in summary.violated or ctx.out_of_time():
            break
        bound_c = summary.clearance_bound if math.isfinite(summary.clearance_bound) else 0.0
        missed = eps_o + bound_c - summary.min_clearance
        if not missed > 0.0:
            break
        extra += missed + 0.1 * eps_o + 1e-5
    return best


def _verdict_key(summary: BevelSummary, ctx: PlanningContext) -> tuple[int, float]:
    if summary.feasible:
        return (0, summary.plan.d)
    excess = max(summary.tip_error - ctx.eps_t, 0.0) + max(ctx.eps_o - summary.min_clearance,
                                                             0.0)
    return (1, excess)


def flip_plan_wins(flipped: BevelSummary, single: BevelSummary, flip_cost: float,
                   eps_t: float, eps_o: float) -> bool:
    """Whether the flip plan replaces the single-arc plan.

    A feasible single-arc plan is kept unless the feasible flip plan costs strictly less
    (``d + flip_cost * flips``); when neither is feasible the smaller constraint excess wins
    (ties keep the single-arc plan).
    """
    if flipped.plan is None:
        return False
    if single.feasible:
        return flipped.feasible and (
            flipped.plan.d + flip_cost * flipped.plan.flips < single.plan.d)
    if flipped.feasible:
        return True

    def excess(b: BevelSummary) -> float:
        return max(b.tip_error - eps_t, 0.0) + max(eps_o - b.min_clearance, 0.0)

    return excess(flipped) < excess(single)
