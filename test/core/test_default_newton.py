"""The default method's Newton through the target: compiled and interpreted, the same numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.penalty import ObstacleSet
from needle_planner.core.planning import PlanningProblem
from needle_planner.core.planning import default as dm
from needle_planner.core.planning.context import PlanningContext
from needle_planner.core.scene import InsertionLimits

BOX = np.array([[-0.05, 0.0], [0.05, 0.0], [0.05, 0.1], [-0.05, 0.1]])
KS = KinematicSimulator(BOX, math.radians(0.5), 5e-4, -0.005)
LIMITS = InsertionLimits(z0=-0.005, y_min=-0.02, y_max=0.02, theta_min=-0.4, theta_max=0.4,
                         d_max=0.1)


class Wrapped:
    """The same kinematic model behind another type: the interpreted iteration runs."""

    def __init__(self, inner: KinematicSimulator) -> None:
        self.inner = inner

    def simulate_path(self, y0, theta, bevel, depth):
        return self.inner.simulate_path(y0, theta, bevel, depth)


def context(target, limits=LIMITS) -> PlanningContext:
    pr = PlanningProblem(target=np.asarray(target, float), obstacles=(), limits=limits,
                         target_tolerance=1e-3, obstacle_clearance=5e-4, bevel="left")
    return PlanningContext(pr, KS, ObstacleSet(()), None)


def corrected(ctx: PlanningContext, seed, bevel: str, with_delta: bool) -> dm._CorrectedModel:
    model = dm._CorrectedModel(ctx, seed, bevel)
    if with_delta:  # a smooth correction as a space mapping leaves it (up to 1.5 mm)
        s = np.linspace(0.0, 0.1, 37)
        model.set_delta(s, np.stack([1.5e-3 * np.sin(31.0 * s), -4e-4 * s / 0.1], axis=1))
    return model


@pytest.mark.parametrize("with_delta", [False, True])
@pytest.mark.parametrize("bevel", ["left", "right"])
def test_the_compiled_newton_gives_the_interpreted_numbers(bevel: str, with_delta: bool) -> None:
    rng = np.random.default_rng(7)
    targets = np.column_stack([rng.uniform(-0.03, 0.03, 12), rng.uniform(0.02, 0.09, 12)])
    cases = solved = 0
    for target in targets:
        ctx_c, ctx_i = context(target), context(target)
        fast = corrected(ctx_c, KS, bevel, with_delta)
        slow = corrected(ctx_i, Wrapped(KS), bevel, with_delta)
        for theta in np.linspace(-0.4, 0.4, 9):
            y_start = float(rng.uniform(-0.03, 0.03))  # beyond the limits too: clipped
            a = dm._through_target(ctx_c, fast, float(theta), y_start)
            b = dm._through_target(ctx_i, slow, float(theta), y_start)
            cases += 1
            assert (a is None) == (b is None)
            if a is not None:
                solved += 1
                assert (a.y0, a.theta, a.d, a.clear, a.blocked) == (
                    b.y0, b.theta, b.d, b.clear, b.blocked)
    assert cases == 108 and solved > 20  # both outcomes occur, and many solutions


def test_the_compiled_newton_returns_its_path_and_counts_its_evaluations() -> None:
    ctx = context([0.004, 0.06])
    model = corrected(ctx, KS, "left", True)
    y0 = dm._clip(0.001, LIMITS.y_min, LIMITS.y_max)
    code, y, path, s, evals = dm._newton_kernel(
        y0, -0.3, LIMITS.y_min, LIMITS.y_max, False, 0.004, 0.06, model.delta_s, model.shift_y,
        model.shift_z, *KS.path_kernel_args("left", ctx.sim_depth))
    steps = dm._newton_steps(context([0.004, 0.06]), corrected(ctx, Wrapped(KS), "left", True),
                            -0.3, y0, False)
    assert code == dm._NEWTON_DONE and steps is not None and 1 <= evals <= dm.NEWTON_STEPS + 1
    assert y == steps[0]
    np.testing.assert_array_equal(path, steps[1])
    np.testing.assert_array_equal(s, steps[2])
    # the path passes through the target (Newton converged onto it, inside the limits)
    d = np.min(np.hypot(path[:, 0] - 0.004, path[:, 1] - 0.06))
    assert d < 1e-4 and LIMITS.y_min < y < LIMITS.y_max
    # a y0 that is not finite is left to the seed model's own checks (which refuse it)
    code, *_ = dm._newton_kernel(math.nan, 0.1, LIMITS.y_min, LIMITS.y_max, False, 0.004, 0.06,
                                model.delta_s, model.shift_y, model.shift_z,
                                *KS.path_kernel_args("left", ctx.sim_depth))
    assert code == dm._NEWTON_INTERPRETED


def test_the_corrected_path_is_numpys_interpolation_of_the_correction() -> None:
    """The one compiled correction rule gives numpy's ``np.interp`` of each component."""
    ctx = context([0.004, 0.06])
    model = corrected(ctx, KS, "right", True)
    checked = 0
    for y0, theta in ((0.0, 0.0), (-0.012, 0.31), (0.017, -0.2)):
        path, s = model.path(y0, theta)
        raw = KS.simulate_path(y0, theta, "right", ctx.sim_depth)
        ref = np.asarray(raw.path, float).copy()
        for k in range(2):
            ref[:, k] += np.interp(raw.s, model.delta_s, model.delta[:, k])
        np.testing.assert_array_equal(path, ref)
        checked += ref.shape[0]
    # and the model's path without a correction is the seed's own
    plain = corrected(ctx, KS, "right", False)
    np.testing.assert_array_equal(plain.path(0.0, 0.0)[0], KS.simulate_path(
        0.0, 0.0, "right", ctx.sim_depth).path)
    assert checked > 100


def test_a_fixed_entry_point_takes_one_path() -> None:
    """With y0 fixed by its limits there is nothing to solve: the path of that y0."""
    lim = InsertionLimits(z0=-0.005, y_min=0.002, y_max=0.002, theta_min=-0.4, theta_max=0.4,
                          d_max=0.1)
    ctx = context([0.004, 0.06], lim)
    before = ctx.seed_evaluations
    got = dm._through_target(ctx, corrected(ctx, KS, "left", False), 0.05, -0.01)
    assert ctx.seed_evaluations - before == 1
    ref = dm._through_target(ctx, corrected(ctx, Wrapped(KS), "left", False), 0.05, -0.01)
    assert (got is None) == (ref is None)
    if got is not None:
        assert (got.y0, got.d) == (ref.y0, ref.d) and got.y0 == 0.002


def _grid_by_arrays(ctx: PlanningContext, seed, bevel: str, model) -> dict:
    """The grid assessment as whole-array numpy code (the implementation before session 18)."""
    from needle_planner.core.penalty import paths_nearest

    lim = ctx.problem.limits
    Y, T = np.meshgrid(np.linspace(lim.y_min, lim.y_max, dm.GRID_Y),
                       np.linspace(lim.theta_min, lim.theta_max, dm.GRID_THETA), indexing="ij")
    batch = seed.simulate_batch(Y.ravel(), T.ravel(), bevel, ctx.sim_depth)
    pts, ss = batch.points, batch.s
    if model is not None and model.delta_s.size > 1:
        pts = pts + np.stack(
            [np.interp(ss, model.delta_s, model.delta[:, k]) for k in range(2)], axis=-1)
    err, d = paths_nearest(pts, ss, ctx.target)
    lo, hi = ctx.obstacles.bbox
    pad = ctx.eps_o + 1e-3
    need = (ss <= d[:, None] + 1e-12) & np.all((pts >= lo - pad) & (pts <= hi + pad), axis=-1)
    c = np.full(ss.shape, np.inf)
    c[~need & (ss <= d[:, None] + 1e-12)] = pad
    if np.any(need):
        c[need] = ctx.obstacles.signed_clearance_fast(pts[need])
    return {"d": d, "err": err, "cmin": c.min(axis=1)}


@pytest.mark.parametrize("with_delta", [False, True])
def test_the_compiled_grid_gives_the_numbers_of_the_array_code(with_delta: bool) -> None:
    wall = np.array([[-0.05, 0.025], [0.010, 0.025], [0.010, 0.03], [-0.05, 0.03]])
    disk = np.column_stack([0.012 + 0.004 * np.cos(np.linspace(0, 2 * np.pi, 24, False)),
                            0.05 + 0.004 * np.sin(np.linspace(0, 2 * np.pi, 24, False))])
    pr = PlanningProblem(target=np.array([-0.004, 0.05]), obstacles=(wall, disk),
                         limits=LIMITS, target_tolerance=1e-3, obstacle_clearance=5e-4,
                         bevel="either")
    ctx = PlanningContext(pr, KS, ObstacleSet(pr.obstacles), None)
    for bevel in ("left", "right"):
        model = corrected(ctx, KS, bevel, with_delta)
        got = dm._grid_assess(ctx, KS, bevel, model)
        ref = _grid_by_arrays(ctx, KS, bevel, model)
        for key in ("d", "err", "cmin"):
            np.testing.assert_array_equal(got[key], ref[key])
        # the clearance was computed on some paths and ranks some as blocked
        assert np.any(got["cmin"] < pr.obstacle_clearance)
        assert np.any(np.isfinite(got["cmin"]) & (got["cmin"] > pr.obstacle_clearance))
