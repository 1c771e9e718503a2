"""A request's memo of simulations and seed-model paths: the same numbers, fewer evaluations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.penalty import ObstacleSet
from needle_planner.core.planning import PlanningProblem, PlanStatus, plan_insertion
from needle_planner.core.planning.context import PlanningContext
from needle_planner.core.scene import InsertionLimits

BOX = np.array([[-0.05, 0.0], [0.05, 0.0], [0.05, 0.1], [-0.05, 0.1]])
THETA_D = math.radians(0.5)
CUT = 5e-4
KS = KinematicSimulator(BOX, THETA_D, CUT, -0.005)
LIMITS = InsertionLimits(z0=-0.005, y_min=-0.02, y_max=0.02, theta_min=-0.4, theta_max=0.4,
                         d_max=0.1)
WALL = np.array([[-0.05, 0.025], [0.010, 0.025], [0.010, 0.03], [-0.05, 0.03]])


class Counting:
    """A kinematic model that records its calls (exact: zero declared error bound)."""

    tip_error_bound = 0.0

    def __init__(self, inner: KinematicSimulator) -> None:
        self.inner = inner
        self.calls: list[tuple] = []
        self.batches = 0

    def simulate_path(self, y0, theta, bevel, depth):
        self.calls.append((y0, theta, bevel, depth))
        return self.inner.simulate_path(y0, theta, bevel, depth)

    def simulate_batch(self, y0, theta, bevel, depth):
        self.batches += 1
        return self.inner.simulate_batch(y0, theta, bevel, depth)


def problem(target, obstacles=(), **kw) -> PlanningProblem:
    args = dict(target=np.asarray(target, dtype=float), obstacles=tuple(obstacles),
                limits=LIMITS, target_tolerance=1e-3, obstacle_clearance=5e-4, bevel="right")
    args.update(kw)
    return PlanningProblem(**args)


def context(sim) -> PlanningContext:
    return PlanningContext(problem([0.0, 0.05]), sim, ObstacleSet(()), None)


def test_a_repeated_simulation_is_not_run_or_counted_again() -> None:
    sim = Counting(KS)
    ctx = context(sim)
    first = ctx.simulate(0.001, 0.1, "left", 0.06)
    assert ctx.simulate(0.001, 0.1, "left", 0.06) is first
    assert len(sim.calls) == 1 and ctx.simulations == 1
    ctx.simulate(0.001, 0.1, "left", 0.07)  # another depth: another run
    other = Counting(KS)
    ctx.simulator = other  # another simulator: its own run of the same plan
    again = ctx.simulate(0.001, 0.1, "left", 0.06)
    assert len(sim.calls) == 2 and len(other.calls) == 1 and ctx.simulations == 3
    np.testing.assert_array_equal(again.path, first.path)


def test_seed_paths_and_batches_are_evaluated_once_with_the_numbers_of_a_new_evaluation() -> None:
    seed = Counting(KS)
    ctx = context(KS)
    path, s = ctx.seed_path(seed, "right", -0.003, 0.2)
    path2, s2 = ctx.seed_path(seed, "right", -0.003, 0.2)
    assert path2 is path and s2 is s and len(seed.calls) == 1 and ctx.seed_evaluations == 1
    fresh = KS.simulate_path(-0.003, 0.2, "right", ctx.sim_depth)
    np.testing.assert_array_equal(path, fresh.path)
    np.testing.assert_array_equal(s, fresh.s)
    ctx.seed_path(seed, "left", -0.003, 0.2)  # the other bevel: another path
    assert len(seed.calls) == 2
    y, th = np.linspace(-0.02, 0.02, 5), np.linspace(-0.4, 0.4, 5)
    pts, ss = ctx.seed_batch(seed, "right", y, th)
    assert ctx.seed_batch(seed, "right", y, th)[0] is pts and seed.batches == 1
    assert ctx.seed_evaluations == 2 + y.size
    batch = KS.simulate_batch(y, th, "right", ctx.sim_depth)
    np.testing.assert_array_equal(pts, batch.points)
    np.testing.assert_array_equal(ss, batch.s)
    ctx.seed_batch(seed, "right", y[::-1].copy(), th)  # another grid: another batch
    assert seed.batches == 2


def _without_memo(monkeypatch) -> None:
    """Every simulation and seed path of a request evaluated anew (the code before the memo)."""

    def simulate(self, y0, theta, bevel, depth):
        if self.simulations > 0:
            self.check_time()
        self.simulations += 1
        return self.simulator.simulate_path(float(y0), float(theta), bevel, float(depth))

    def seed_path(self, seed, bevel, y0, theta):
        self.seed_evaluations += 1
        sim = seed.simulate_path(float(y0), float(theta), bevel, self.sim_depth)
        return np.asarray(sim.path, dtype=float), np.asarray(sim.s, dtype=float)

    def seed_batch(self, seed, bevel, y0, theta):
        batch = seed.simulate_batch(np.asarray(y0, float), np.asarray(theta, float), bevel,
                                    self.sim_depth)
        self.seed_evaluations += np.asarray(y0).size
        return batch.points, batch.s

    monkeypatch.setattr(PlanningContext, "simulate", simulate)
    monkeypatch.setattr(PlanningContext, "seed_path", seed_path)
    monkeypatch.setattr(PlanningContext, "seed_batch", seed_batch)


@pytest.mark.parametrize("method", ["default", "paper"])
def test_a_request_returns_the_same_numbers_with_and_without_the_memo(monkeypatch,
                                                                    method: str) -> None:
    """Space mapping onto a needle 8 % less curved, past a wall: the memo changes no number."""
    softer = KinematicSimulator(BOX, THETA_D * 0.92, CUT, -0.005)
    pr = problem([-0.004, 0.05], [WALL], bevel="either")
    runs = {}
    for memo in (True, False):
        if not memo:
            _without_memo(monkeypatch)
        search = Counting(softer)
        res = plan_insertion(pr, search, tissue_boundary=BOX, seed_simulator=KS, method=method)
        runs[memo] = (res, len(search.calls))
    (a, calls_a), (b, calls_b) = runs[True], runs[False]
    assert a.status is b.status
    assert a.status is PlanStatus.SUCCESS or method == "paper"
    assert a.plan == b.plan and a.tip_error == b.tip_error and a.min_clearance == b.min_clearance
    np.testing.assert_array_equal(a.path, b.path)
    for bevel, summary in a.per_bevel.items():
        assert summary.plan == b.per_bevel[bevel].plan
        assert summary.tip_error == b.per_bevel[bevel].tip_error
    # the memo only spares evaluations, and each evaluation it made is counted
    assert a.seed_evaluations <= b.seed_evaluations
    assert a.simulations <= b.simulations and calls_a <= calls_b
    assert a.simulations + a.corner_simulations == calls_a
