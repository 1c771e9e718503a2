"""The state one planning request shares across methods: budget, counters, candidates.

:class:`PlanningContext` counts simulations, enforces the time budget, calls the progress
callback and keeps the best :class:`Candidate` per bevel (:mod:`.verify` judges them).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from needle_planner.core.paths import InsertionPlan, PathSimulator
from needle_planner.core.penalty import (
    ObstacleSet,
    default_sample_step,
    path_point_nearest,
    violation_integral,
)
from needle_planner.core.planning.problem import (
    IterationInfo,
    PlanningCancelled,
    PlanningProblem,
    PlanStatus,
)

#: simulations of the search simulators a request keeps (:meth:`PlanningContext.simulate`)
REQUEST_RUNS = 8
#: seed-model paths a request keeps (:meth:`PlanningContext.seed_path`; ~4 KB each)
REQUEST_SEED_PATHS = 4096


class StopPlanningError(Exception):
    """Raised inside a search to end it with ``status`` (TIMEOUT or CANCELLED)."""

    def __init__(self, status: PlanStatus) -> None:
        super().__init__(status.name)
        self.status = status



@dataclass
class Candidate:
    """A plan the search evaluated, with the numbers of that evaluation (``source``: how)."""

    y0: float
    theta: float
    bevel: str
    d: float
    tip_error: float
    min_clearance: float
    violation: float
    source: str

    def feasible(self, eps_t: float, eps_o: float) -> bool:
        """Whether the evaluation met both tolerances [m]."""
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


class PlanningContext:
    """One request's shared state: budget, counters, callback and best candidate per bevel."""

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
        self.corner_simulations = 0
        self.seed_evaluations = 0
        self.iterations = 0
        self.target = np.asarray(problem.target, dtype=float)
        self.eps_t = float(problem.target_tolerance)
        self.eps_o = float(problem.obstacle_clearance)
        self.best: dict[str, Candidate] = {}
        self.sample_step = default_sample_step(obstacles, self.eps_o)
        self.grid_dtheta = math.radians(1.0)
        self.exact_depth = bool(getattr(simulator, "tip_at_depth", False))
        self.sim_depth = float(problem.limits.d_max)
        #: the request's seed-model paths and grid batches, and its last simulations, by
        #: their exact inputs (:meth:`seed_path`, :meth:`seed_batch`, :meth:`simulate`): a
        #: result is a function of its inputs alone, so a repeat is the same numbers
        self._seed_paths: dict[tuple, tuple[Any, np.ndarray, np.ndarray]] = {}
        self._seed_batches: dict[tuple, tuple[Any, np.ndarray, np.ndarray]] = {}
        self._runs: OrderedDict[tuple, Any] = OrderedDict()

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
        """Seconds since the request started."""
        return time.perf_counter() - self.t0

    def out_of_time(self) -> bool:
        """True once the budget is spent (never without a budget)."""
        return time.perf_counter() > self.deadline

    def check_time(self) -> None:
        """Raise :class:`StopPlanningError` (TIMEOUT) once the budget is spent."""
        if self.out_of_time():
            raise StopPlanningError(PlanStatus.TIMEOUT)

    def simulate(self, y0: float, theta: float, bevel: str, depth: float) -> Any:
        """Simulate with the search simulator (counted; the budget checked after the first).

        A plan this request simulated on the same simulator among its last
        :data:`REQUEST_RUNS` is not simulated again (nor counted): the same result. (A
        correction tried with several clearance margins starts each from the same plan.)
        """
        key = (id(self.simulator), float(y0), float(theta), bevel, float(depth))
        hit = self._runs.get(key)
        if hit is not None and hit[0] is self.simulator:
            self._runs.move_to_end(key)
            return hit[1]
        if self.simulations > 0:  # the first simulation always runs: a best plan exists
            self.check_time()
        self.simulations += 1
        run = self.simulator.simulate_path(key[1], key[2], bevel, key[4])
        self._runs[key] = (self.simulator, run)
        if len(self._runs) > REQUEST_RUNS:
            self._runs.popitem(last=False)
        return run

    def seed_path(self, seed: Any, bevel: str, y0: float, theta: float
                  ) -> tuple[np.ndarray, np.ndarray]:
        """``(path, s)`` of the seed model's insertion to :attr:`sim_depth` (counted once).

        Kept for the rest of the request (up to :data:`REQUEST_SEED_PATHS`, then forgotten
        all at once): the searches on the corrected model of several space mappings and
        corrections ask for many of the same plans (on the default request about a fifth).
        """
        key = (id(seed), bevel, float(y0), float(theta), self.sim_depth)
        hit = self._seed_paths.get(key)
        if hit is None or hit[0] is not seed:
            self.seed_evaluations += 1
            sim = seed.simulate_path(key[2], key[3], bevel, self.sim_depth)
            hit = (seed, np.asarray(sim.path, dtype=float), np.asarray(sim.s, dtype=float))
            if len(self._seed_paths) >= REQUEST_SEED_PATHS:
                self._seed_paths.clear()
            self._seed_paths[key] = hit
        return hit[1], hit[2]

    def seed_batch(self, seed: Any, bevel: str, y0: np.ndarray, theta: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Padded ``(points, s)`` of the seed model's insertions ``(y0[i], theta[i])``.

        One batch per seed, bevel and grid for the request (counted once): the grid of the
        search and the corrections' searches of the whole box is one grid. ``points``
        ``(n, m, 2)``, ``s`` ``(n, m)``, a short path repeating its last point; not to be
        written to.
        """
        y = np.ascontiguousarray(y0, dtype=float)
        th = np.ascontiguousarray(theta, dtype=float)
        key = (id(seed), bevel, self.sim_depth, y.tobytes(), th.tobytes())
        hit = self._seed_batches.get(key)
        if hit is None or hit[0] is not seed:
            if hasattr(seed, "simulate_batch"):
                batch = seed.simulate_batch(y, th, bevel, self.sim_depth)
                pts, ss = batch.points, batch.s
            else:
                paths = [seed.simulate_path(a, b, bevel, self.sim_depth) for a, b in zip(y, th)]
                m = max(len(p.s) for p in paths)
                pts = np.empty((y.size, m, 2))
                ss = np.empty((y.size, m))
                for i, p in enumerate(paths):
                    k = len(p.s)
                    pts[i, :k], ss[i, :k] = p.path, p.s
                    pts[i, k:], ss[i, k:] = p.path[-1], p.s[-1]
            self.seed_evaluations += y.size
            hit = (seed, pts, ss)
            self._seed_batches[key] = hit
        return hit[1], hit[2]

    def offer(self, cand: Candidate) -> None:
        """Keep ``cand`` if it beats the best candidate of its bevel."""
        old = self.best.get(cand.bevel)
        if old is None or cand.merit(self.eps_t, self.eps_o) < old.merit(self.eps_t, self.eps_o):
            self.best[cand.bevel] = cand

    def best_overall(self) -> Candidate | None:
        """The best candidate over every bevel (None before the first)."""
        if not self.best:
            return None
        return min(self.best.values(), key=lambda c: c.merit(self.eps_t, self.eps_o))

    def iteration(self, bevel: str) -> None:
        """Count an iteration and call the callback (which may cancel)."""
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
            raise StopPlanningError(PlanStatus.CANCELLED) from None
        if stop is True:
            raise StopPlanningError(PlanStatus.CANCELLED)

    def assess(self, path: np.ndarray, s: np.ndarray) -> tuple[float, float, float, float]:
        """(d implied, tip error, violation integral, min clearance) of a simulated path.

        ``d`` is the depth of the path point nearest the target, on segments: the kinematic
        model ends an insertion exactly there (``tip_at_depth``), and the tissue
        simulation's path is the continuous cut's
        (:func:`~needle_planner.core.paths.continuous_cut_path`), on which the tip of a run
        to any depth lies (to within its extrapolation past the run's last cut).
        """
        near = path_point_nearest(path, s, self.target)
        d, err = near.d, near.distance
        viol, cmin = violation_integral(
            path, s, self.obstacles, self.eps_o, self.sample_step, depth=d
        )
        return d, err, viol, cmin


def as_arrays(sim: Any) -> tuple[np.ndarray, np.ndarray, str, str]:
    """``(path, s, status, message)`` of a simulator's result as arrays and strings."""
    path = np.asarray(sim.path, dtype=float)
    s = np.asarray(sim.s, dtype=float)
    return path, s, str(sim.status), str(getattr(sim, "message", ""))
