"""``NeedleSimulator.simulate_plans``: the runs' kernels in threads, each run's own result."""

from __future__ import annotations

import dataclasses

from insertion_scenes import assert_same_result, make_scene, simulator

from needle_planner.core.paths import InsertionPlan


def _corners(plan: InsertionPlan, dy: float, dth: float) -> list[InsertionPlan]:
    return [dataclasses.replace(plan, y0=plan.y0 + sy * dy, theta=plan.theta + st * dth)
            for sy in (-1.0, 1.0) for st in (-1.0, 1.0)]


def test_a_batch_gives_each_plan_its_own_result():
    """Four corners of a plan (a large model, P2 with a bevel flip) and one that misses."""
    for changes, plan in (({}, InsertionPlan(0.001, 0.05, "left", 0.045)),
                          ({"mesh__element": "p2"},
                           InsertionPlan(0.0, 0.02, "right", 0.045, (0.02,)))):
        plans = _corners(plan, 1e-4, 2e-3) + [dataclasses.replace(plan, y0=1.0)]
        sim = simulator(make_scene(**changes))
        sim.dense_max_dofs = 10  # columns on demand: each run fetches its own
        got = sim.simulate_plans(plans)
        assert len(got) == len(plans)
        assert got[-1].status.value == "missed_tissue"
        alone = simulator(make_scene(**changes))
        alone.dense_max_dofs = 10
        for g, p in zip(got, plans):
            assert g.plan == p
            assert_same_result(g, alone.simulate(p))
        assert all(g.status.value == "completed" for g in got[:4])
