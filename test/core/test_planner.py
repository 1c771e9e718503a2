"""Insertion planning: optimality, the paper's method, the default method, statuses, hooks."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from needle_planner.core import fidelity
from needle_planner.core.errors import (
    MAX_SHOWN,
    InvalidRequestError,
    ModelTooLargeError,
    bounded_repr,
)
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.penalty import (
    ObstacleSet,
    path_first_within,
    path_point_nearest,
    violation_integral,
)
from needle_planner.core.planning import (
    PlanningCancelled,
    PlanningProblem,
    PlanStatus,
    ScenePlanner,
    normalized_obstacles,
    plan_insertion,
    status_for_error,
    straight_reachable,
    validate_problem,
)
from needle_planner.core.planning.context import Candidate
from needle_planner.core.scene import InsertionLimits, default_scene_path, load_scene
from needle_planner.core.work_bounds import MAX_OBSTACLES

BOX = np.array([[-0.05, 0.0], [0.05, 0.0], [0.05, 0.1], [-0.05, 0.1]])
THETA_D = math.radians(0.5)
CUT = 5e-4
KS = KinematicSimulator(BOX, THETA_D, CUT, -0.005)
LIMITS = InsertionLimits(
    z0=-0.005, y_min=-0.02, y_max=0.02, theta_min=-0.4, theta_max=0.4, d_max=0.1
)
#: wall with a gap on its right (y > 10 mm): the middle start of the paper's method goes into
#: it (with the gap at 8 mm the paper's descent still finds it)
WALL = np.array([[-0.05, 0.025], [0.010, 0.025], [0.010, 0.03], [-0.05, 0.03]])


def problem(target, obstacles=(), **kw) -> PlanningProblem:
    args = dict(
        target=np.asarray(target, dtype=float),
        obstacles=tuple(obstacles),
        limits=LIMITS,
        target_tolerance=1e-3,
        obstacle_clearance=5e-4,
        bevel="right",
    )
    args.update(kw)
    return PlanningProblem(**args)


def plan(pr: PlanningProblem, sim=KS, **kw):
    kw.setdefault("seed_simulator", KS)
    return plan_insertion(pr, sim, tissue_boundary=BOX, **kw)


def brute_force_d(pr: PlanningProblem, bevel: str, n: int = 161) -> float:
    """Shortest feasible depth over a dense (y0, theta) grid (depth: first entry in the disk)."""
    lim = pr.limits
    obs = ObstacleSet(pr.obstacles)
    best = math.inf
    ys = np.linspace(lim.y_min, lim.y_max, n)
    ts = np.linspace(lim.theta_min, lim.theta_max, n)
    yy, tt = (a.ravel() for a in np.meshgrid(ys, ts, indexing="ij"))
    batch = KS.simulate_batch(yy, tt, bevel, lim.d_max)
    for i in range(yy.size):
        k = int(batch.n_valid[i])
        path, s = batch.points[i, :k], batch.s[i, :k]
        hit = path_first_within(path, s, pr.target, pr.target_tolerance)
        if hit is None or hit[0] >= best:
            continue
        _, cmin = violation_integral(path, s, obs, pr.obstacle_clearance, depth=hit[0])
        if cmin >= pr.obstacle_clearance:
            best = hit[0]
    return best


def test_no_obstacles_shortest_depth_is_the_symmetric_arc() -> None:
    """From a base on the tissue boundary the shortest arc rising H is 2R asin(H / 2R).

    It starts at theta* = -asin(H / 2R) (bevel left; the discrete channel's circle is turned
    by theta_d / 2) and ends straight above the base: y0* = t_y.
    """
    ks = KinematicSimulator(BOX, THETA_D, CUT, 0.0)
    lim = replace(LIMITS, z0=0.0)
    h, ty = 0.04, 0.003
    pr = problem([ty, h], limits=lim, target_tolerance=2e-5, obstacle_clearance=0.0, bevel="left")
    res = plan(pr, ks, seed_simulator=ks)
    r = ks.radius
    half = math.asin(h / (2 * r))
    assert res.status is PlanStatus.SUCCESS and res.feasible
    assert res.plan.d == pytest.approx(2 * r * half, rel=5e-4)
    assert res.plan.d <= 2 * r * half + 1e-6
    assert res.plan.theta == pytest.approx(-half - THETA_D / 2, abs=2e-3)
    assert res.plan.y0 == pytest.approx(ty, abs=2e-4)
    assert res.tip_error <= 2e-5
    assert res.straight_reachable  # a straight needle from y0 = t_y reaches it as well


def test_default_matches_brute_force_with_an_obstacle() -> None:
    pr = problem([0.0, 0.05], [WALL])
    res = plan(pr)
    assert res.status is PlanStatus.SUCCESS
    bf = brute_force_d(pr, "right")
    assert math.isfinite(bf)
    # the grid may pass up to eps_t beside the target and stop on the eps_t circle; the
    # default method passes through the target and stops at 0.75 eps_t (verification margin)
    assert bf * 0.99 <= res.plan.d <= bf * 1.01


def test_paper_method_converges_on_an_easy_case() -> None:
    pr = problem([0.004, 0.06])
    counting = CountingSimulator(KS)
    counting.tip_at_depth = KS.tip_at_depth  # exact like KS: the depths of the plain model
    res = plan(pr, counting, method="paper")
    assert res.status is PlanStatus.SUCCESS and res.feasible
    assert res.tip_error <= 1e-3
    # 4 problems x 10 iterations, one simulation each, one to imply d, one verification (42);
    # a plan an iteration simulated already is not simulated again (the request's memo:
    # 23), and the robustness corners are 4 more calls
    assert res.iterations == 40 and res.simulations == 23 and res.corner_simulations == 4
    assert len(counting.calls) == len(set(counting.calls)) == 27
    opt = plan(pr)
    assert res.plan.d == pytest.approx(opt.plan.d, rel=0.02)


def test_default_finds_the_basin_the_single_start_misses() -> None:
    pr = problem([-0.004, 0.05], [WALL])
    paper = plan(pr, method="paper")
    default = plan(pr)
    assert not paper.feasible and paper.status is PlanStatus.INFEASIBLE
    assert "clearance" in paper.violated
    assert default.feasible and default.status is PlanStatus.SUCCESS
    assert default.plan.y0 > 0.010  # it goes through the gap on the right
    assert default.min_clearance >= pr.obstacle_clearance
    assert math.isfinite(brute_force_d(pr, "right"))
    assert default.simulations < paper.simulations


@pytest.mark.parametrize("method", ["default", "paper"])
def test_infeasible_reports_the_violated_constraint(method: str) -> None:
    wall = np.array([[-0.05, 0.025], [0.05, 0.025], [0.05, 0.03], [-0.05, 0.03]])
    res = plan(problem([0.0, 0.05], [wall]), method=method)
    assert res.status is PlanStatus.INFEASIBLE and not res.feasible
    assert res.plan is not None
    assert "clearance" in res.violated or "target" in res.violated
    assert res.min_clearance < 5e-4 or res.tip_error > 1e-3


SQUARE = np.array([[0.0, 0.02], [0.01, 0.02], [0.01, 0.03], [0.0, 0.03]])


@pytest.mark.parametrize(
    ("changes", "status"),
    [
        ({"target": np.array([0.2, 0.05])}, PlanStatus.INVALID_TARGET_OUTSIDE_TISSUE),
        ({"target": np.array([0.005, 0.025])}, PlanStatus.INVALID_TARGET_IN_OBSTACLE),
        ({"target": np.array([-0.03, 0.08])}, PlanStatus.INVALID_TARGET_IN_RIGID),
        ({"limits": replace(LIMITS, y_min=0.03)}, PlanStatus.INVALID_LIMITS),
        ({"limits": replace(LIMITS, theta_min=0.5)}, PlanStatus.INVALID_LIMITS),
        ({"limits": replace(LIMITS, theta_max=math.radians(50))}, PlanStatus.INVALID_LIMITS),
        ({"limits": replace(LIMITS, y_max=math.nan)}, PlanStatus.INVALID_LIMITS),
        ({"limits": replace(LIMITS, d_max=0.0)}, PlanStatus.INVALID_D_MAX),
        ({"limits": replace(LIMITS, d_max=math.nan)}, PlanStatus.INVALID_D_MAX),
        ({"obstacles": (np.array([[0, 0.02], [0.01, 0.02], [0.02, 0.02]]),)},
         PlanStatus.INVALID_OBSTACLES),
        ({"obstacles": (np.array([[0, 0.02], [0.01, 0.03], [0.01, 0.02], [0, 0.03]]),)},
         PlanStatus.INVALID_OBSTACLES),
        ({"obstacles": (SQUARE, SQUARE + 0.005)}, PlanStatus.INVALID_OBSTACLES),
        ({"obstacles": (np.array([[0, 0.02], [math.nan, 0.02], [0.0, 0.03]]),)},
         PlanStatus.INVALID_OBSTACLES),
        ({"target_tolerance": 0.0}, PlanStatus.INVALID_TOLERANCE),
        ({"obstacle_clearance": -1e-3}, PlanStatus.INVALID_TOLERANCE),
        ({"target_tolerance": math.nan}, PlanStatus.INVALID_TOLERANCE),
        ({"target": None}, PlanStatus.INVALID_REQUEST),
        ({"target": np.array([math.nan, 0.05])}, PlanStatus.INVALID_REQUEST),
        ({"bevel": "up"}, PlanStatus.INVALID_REQUEST),
        ({"max_planning_time": math.nan}, PlanStatus.INVALID_REQUEST),
    ],
)
def test_invalid_requests_give_their_status(changes: dict, status: PlanStatus) -> None:
    bone = np.array([[-0.05, 0.07], [-0.01, 0.07], [-0.01, 0.1], [-0.05, 0.1]])
    pr = replace(problem([0.0, 0.05], [SQUARE]), **changes)
    res = plan_insertion(pr, KS, tissue_boundary=BOX, rigid_polygons=[bone], seed_simulator=KS)
    assert res.status is status
    assert not res.feasible and res.plan is None and res.simulations == 0
    assert res.message


@pytest.mark.parametrize("method", ["default", "paper"])
def test_tiny_budget_times_out_with_a_verified_best_plan(method: str) -> None:
    pr = problem([-0.004, 0.05], [WALL], max_planning_time=1e-9, bevel="either")
    res = plan(pr, method=method)
    assert res.status is PlanStatus.TIMEOUT
    assert res.plan is not None
    check = KS.simulate_path(res.plan.y0, res.plan.theta, res.plan.bevel, res.plan.d)
    assert res.tip_error == pytest.approx(np.hypot(*(check.path[-1] - pr.target)), abs=1e-15)
    full = plan(replace(pr, max_planning_time=math.inf), method=method)
    assert full.simulations > res.simulations


def test_callback_sees_progress_and_can_cancel() -> None:
    seen = []

    def stop_at_third(info) -> bool:
        seen.append(info)
        return info.iteration >= 3

    res = plan(problem([-0.004, 0.05], [WALL]), method="paper", callback=stop_at_third)
    assert res.status is PlanStatus.CANCELLED
    assert [i.iteration for i in seen] == [1, 2, 3]
    assert seen[-1].simulations == 3 and res.plan is not None
    assert all(b.elapsed_s >= a.elapsed_s for a, b in zip(seen, seen[1:]))

    def raise_cancel(info):
        raise PlanningCancelled()

    res = plan(problem([0.0, 0.05], [WALL]), callback=raise_cancel)
    assert res.status is PlanStatus.CANCELLED and res.iterations == 1


class CountingSimulator:
    """Counts the calls of a wrapped kinematic model (exact: it declares a zero error bound)."""

    tip_error_bound = 0.0

    def __init__(self, inner) -> None:
        self.inner = inner
        self.calls = []

    def simulate_path(self, y0, theta, bevel, depth):
        self.calls.append((y0, theta, bevel, depth))
        return self.inner.simulate_path(y0, theta, bevel, depth)


def test_reported_numbers_come_from_the_verification_simulation() -> None:
    """A verify simulator with 3 % more curvature: the result reports its numbers, not ours."""
    stiffer = CountingSimulator(KinematicSimulator(BOX, THETA_D * 1.03, CUT, -0.005))
    # corners off (precisions 0): the verifier's calls are the verifications alone
    pr = problem([0.0, 0.06], bevel="either", y0_precision=0.0, theta_precision=0.0)
    res = plan(pr, verify_simulator=stiffer)
    assert len(stiffer.calls) == 2  # one verification per bevel
    for call in stiffer.calls:
        summary = res.per_bevel[call[2]]
        assert (summary.plan.y0, summary.plan.theta, summary.plan.d) == (call[0], call[1], call[3])
        again = stiffer.inner.simulate_path(*call)
        np.testing.assert_array_equal(summary.path, again.path)
        assert summary.tip_error == pytest.approx(np.hypot(*(again.path[-1] - pr.target)))
    assert res.tip_error > 1e-3 and not res.feasible
    assert res.status is PlanStatus.INFEASIBLE and "target" in res.violated


def test_space_mapping_converges_onto_a_different_simulator() -> None:
    """Seeded by the nominal model, the search corrects for a needle 8 % less curved."""
    softer = CountingSimulator(KinematicSimulator(BOX, THETA_D * 0.92, CUT, -0.005))
    pr = problem([-0.004, 0.05], [WALL])
    res = plan(pr, softer)
    assert res.status is PlanStatus.SUCCESS and res.feasible
    # every call is counted: search and verification, and the four robustness corners
    assert res.simulations + res.corner_simulations == len(softer.calls)
    assert res.simulations <= 8 and res.corner_simulations == 4
    assert res.tip_error <= 1e-3 and res.min_clearance >= 5e-4


def test_straight_reachability() -> None:
    assert straight_reachable(problem([0.0, 0.05]))
    assert not straight_reachable(problem([0.0, 0.05], [WALL]))
    # outside the angle window of every base location: |t_y - y0| / height > tan(0.4)
    assert not straight_reachable(problem([0.045, 0.02]))


def test_default_scene_both_methods_both_bevels() -> None:
    scene = load_scene(default_scene_path())
    planner = ScenePlanner.from_scene(scene, "kinematic")
    for method in ("default", "paper"):
        res = planner.plan(method=method)
        assert res.status is PlanStatus.SUCCESS, method
        assert not res.straight_reachable
        for bevel in ("left", "right"):
            assert res.per_bevel[bevel].feasible, (method, bevel)


def _both_bevels_verified(method: str) -> None:
    scene = load_scene(default_scene_path())
    planner = ScenePlanner.from_scene(scene)  # balanced: the deforming-tissue simulation
    res = planner.plan(method=method)
    assert res.status is PlanStatus.SUCCESS, method
    assert not res.straight_reachable
    for bevel in ("left", "right"):
        b = res.per_bevel[bevel]
        assert b.feasible, (method, bevel)
        assert b.tip_error <= scene.tolerances.target
        assert b.min_clearance >= scene.tolerances.clearance


def test_default_scene_both_bevels_in_deforming_tissue() -> None:
    """Fig. 1 of the paper: plans for both bevels with the tissue simulation, verified.

    The default method, with lattice shaft nodes (issue 12): left 0.172 +- 0.546 mm, right
    0.175 +- 0.516 mm, verified at ``reference`` (failed, strict xfail, while the cut step was
    not converged: 1.39 +- 0.86 / 1.71 +- 1.57 mm). With the uniform contact disk the search
    found a shorter right plan that kept 1.80 mm of clearance against 1 + 0.83 mm and could not
    be corrected with its whole bound (right failed: 1.33 +- 0.83 mm); with half of it
    (``verify.CORRECTION_CLEARANCE_FRACTIONS``) left 0.182 +- 0.543, right 0.176 +- 0.538 mm.
    With every level on P2 (``fidelity.LEVEL_ELEMENT``) both verify at ``accurate``: left
    0.152 +- 0.437, right 0.165 +- 0.422 mm; while an observed order beyond twice the formal
    one was not trusted (``fidelity.ASYMPTOTIC_ORDER_FACTOR`` = 2) both verified at
    ``reference``: left 0.222 +- 0.178, right 0.235 +- 0.323 mm; with the factor 3 at
    ``accurate`` again (0.152 +- 0.437 / 0.165 +- 0.422 mm). With the continuous cut's tip
    (``paths.continuous_cut_path``, session 20) the request for either bevel returns the right
    bevel at ``accurate`` (0.105 +- 0.467 mm) and leaves the longer left plan at ``accurate``,
    where it misses the clearance by its bound (1.549 +- 0.661 mm; a bevel that cannot win is
    not verified further), so each bevel is also requested alone: left 0.188 +- 0.137 mm at
    ``reference``, right as above.
    """
    scene = load_scene(default_scene_path())
    planner = ScenePlanner.from_scene(scene)  # balanced: the deforming-tissue simulation
    res = planner.plan(method="default")
    assert res.status is PlanStatus.SUCCESS
    assert not res.straight_reachable
    assert res.per_bevel[res.plan.bevel].feasible
    for bevel in ("left", "right"):
        one = planner.plan(planner.problem(bevel=bevel), method="default")
        assert one.status is PlanStatus.SUCCESS, bevel
        b = one.per_bevel[bevel]
        assert b.feasible, bevel
        assert b.tip_error + b.tip_error_bound <= scene.tolerances.target
        assert b.min_clearance - b.clearance_bound >= scene.tolerances.clearance


@pytest.mark.xfail(strict=True, reason=(
    "issue 13: the paper's method searches at balanced and is verified up the ladder without "
    "the default method's corrections (it stays faithful otherwise); with lattice shaft nodes, "
    "the uniform contact disk and every level on P2 its plans miss at reference: left 1.666 +- "
    "0.088 mm, right 1.660 +- 0.106 mm (eps_t 1 mm; bounds with orders up to 3 trusted); "
    "strict: fails loudly once it passes"))
def test_default_scene_both_bevels_in_deforming_tissue_paper_method() -> None:
    """The paper's method on the same request, judged the same way."""
    _both_bevels_verified("paper")


class SegmentTipSimulator:
    """The kinematic needle, declared without exact tips (as the tissue model is).

    Its tip at a depth between two path vertices lies on the segment joining them, as on the
    tissue model's path (the continuous cut's, ``paths.continuous_cut_path``), but the
    planner is not told so (``tip_at_depth`` False).
    """

    tip_at_depth = False
    tip_error_bound = 0.0  # the kinematic model is exact

    def __init__(self, inner: KinematicSimulator) -> None:
        self.inner = inner

    def simulate_path(self, y0, theta, bevel, depth):
        return self.inner.simulate_path(y0, theta, bevel, depth)


def test_depths_are_closest_approaches_for_a_simulator_without_exact_tips() -> None:
    # a simulator whose tips are not exact at any depth: the planner's depth is where the
    # simulated path comes nearest the target (on its segments), not its first entry into the
    # tolerance disk; the rest of eps_t is margin for the simulator's error
    sim = SegmentTipSimulator(KS)
    pr = problem([-0.004, 0.05], [WALL], bevel="either")
    easy = problem([0.004, 0.06], bevel="either")  # the paper's method solves this one
    for method, case in (("default", pr), ("paper", easy)):
        res = plan(case, sim, method=method)
        assert res.feasible, method
        for summary in res.per_bevel.values():
            p = summary.plan
            deeper = KS.simulate_path(p.y0, p.theta, p.bevel, p.d + 10 * CUT)
            near = path_point_nearest(deeper.path, deeper.s, case.target)
            assert p.d == pytest.approx(near.d, abs=1e-9), method
            assert summary.tip_error == pytest.approx(near.distance, abs=1e-9), method
            first = path_first_within(deeper.path, deeper.s, case.target, case.target_tolerance)
            assert first is not None and first[0] < p.d  # deeper than the first entry
    res = plan(pr, sim)
    assert res.tip_error <= 0.75e-3 + 1e-12


def test_simulated_candidates_outrank_seed_model_numbers() -> None:
    """A grid point that only the kinematic model calls feasible never beats a simulated plan."""
    grid = Candidate(0.0, 0.1, "left", 0.040, 5e-4, 1e-3, 0.0, "grid")
    sim_ok = Candidate(0.0, 0.1, "left", 0.045, 6e-4, 1e-3, 0.0, "entry")
    sim_bad = Candidate(0.0, 0.1, "left", 0.041, 2e-3, 1e-3, 0.0, "nearest")
    ranked = sorted([grid, sim_bad, sim_ok], key=lambda c: c.merit(1e-3, 0.0))
    assert ranked == [sim_ok, sim_bad, grid]


def test_hostile_numbers_give_results_not_exceptions() -> None:
    # a needle "1e9 m long": simulations are capped at the longest useful path
    res = plan(problem([0.004, 0.06], limits=replace(LIMITS, d_max=1e9)))
    assert res.status is PlanStatus.SUCCESS and res.plan.d < 0.2
    big = 10**400  # an int beyond float range
    cases = [
        ({"target": [big, 0.05]}, PlanStatus.INVALID_REQUEST),
        ({"limits": replace(LIMITS, d_max=big)}, PlanStatus.INVALID_D_MAX),
        ({"limits": replace(LIMITS, y_min=big)}, PlanStatus.INVALID_LIMITS),
        ({"target_tolerance": big}, PlanStatus.INVALID_TOLERANCE),
        ({"max_planning_time": big}, PlanStatus.INVALID_REQUEST),
        ({"obstacles": ([[0, 0.02], [big, 0.02], [0, 0.03]],)}, PlanStatus.INVALID_OBSTACLES),
    ]
    for changes, status in cases:
        assert plan(replace(problem([0.0, 0.05]), **changes)).status is status, changes


def test_kinematic_batch_refuses_an_absurd_depth() -> None:
    with pytest.raises(ModelTooLargeError, match="depth"):
        KS.simulate_batch(np.zeros(1000), np.zeros(1000), "left", 1e6)


# --------------------------------------------------------------------------------------------
# errors carry their status; messages are bounded and one line
# --------------------------------------------------------------------------------------------
def test_errors_carry_their_plan_status() -> None:
    assert status_for_error(InvalidRequestError("request.x", 1, "bad")) is (
        PlanStatus.INVALID_REQUEST)
    named = InvalidRequestError("request.limits.d_max", -1.0, "must be > 0",
                                status="INVALID_D_MAX")
    assert status_for_error(named) is PlanStatus.INVALID_D_MAX
    assert status_for_error(ModelTooLargeError("depth", 1e9, "too long")) is (
        PlanStatus.INVALID_REQUEST)
    assert status_for_error(PlanningCancelled()) is PlanStatus.CANCELLED
    with pytest.raises(TypeError):
        status_for_error(RuntimeError("not a request error"))
    # a bad obstacle found by the core carries INVALID_OBSTACLES (no key-path matching)
    with pytest.raises(InvalidRequestError) as info:
        normalized_obstacles(problem([0.0, 0.05], [np.array([[0.0, 0.0], [1.0, 1.0]])]))
    assert status_for_error(info.value) is PlanStatus.INVALID_OBSTACLES
    # a bad tolerance given to the fidelity factory carries INVALID_TOLERANCE
    scene = load_scene(default_scene_path())
    with pytest.raises(InvalidRequestError) as info:
        fidelity.choose_level(scene, "kinematic", tolerance=-1.0)
    assert status_for_error(info.value) is PlanStatus.INVALID_TOLERANCE


@pytest.mark.parametrize("value", [
    np.zeros((1000, 1000)),
    "x" * 10**6,
    list(range(10**6)),
    10**5000,
    "line one\nline two",
    {"k" * 500: [[[[[1]]]]]},
], ids=["array", "long_str", "long_list", "huge_int", "newline", "nested"])
def test_error_messages_are_bounded_one_liners(value) -> None:
    msg = str(InvalidRequestError("obstacles[0]", value, "must be a polygon"))
    assert "\n" not in msg
    assert len(msg) <= len("obstacles[0]: must be a polygon (got )") + MAX_SHOWN


def test_error_message_of_an_array_shows_shape_dtype_and_values() -> None:
    shown = bounded_repr(np.array([[np.nan, 0.053], [1.0, 2.0], [3.0, 4.0]]))
    assert shown.startswith("array(shape=(3, 2), dtype=float64, [nan, 0.053, 1.0, 2.0, ...")


def test_bounded_repr_of_a_recursive_value_is_built_without_expanding_it() -> None:
    r: list = []
    r.append(r)
    r.append(r)
    assert len(bounded_repr(r)) <= MAX_SHOWN
    # the bound does not depend on the size of the value: a huge array costs no more
    big = np.zeros(5 * 10**7, dtype=np.uint8)
    t0 = time.perf_counter()
    bounded_repr(big)
    assert time.perf_counter() - t0 < 0.05


def test_many_obstacles_are_validated_in_n_log_n_and_bounded_by_count() -> None:
    """1,000 disjoint obstacles validate fast (an STRtree, not pairs); more are refused."""
    side = 2e-4
    squares = [np.array([[y, z], [y + side, z], [y + side, z + side], [y, z + side]])
               for y in np.linspace(-0.04, 0.04, 40) for z in np.linspace(0.07, 0.095, 25)]
    assert len(squares) == MAX_OBSTACLES
    t0 = time.perf_counter()
    assert validate_problem(problem([0.0, 0.05], squares), BOX) is None
    assert time.perf_counter() - t0 < 5.0
    overlap = [*squares[:-1], squares[0] + 0.5 * side]  # the last one overlaps the first
    status, message = validate_problem(problem([0.0, 0.05], overlap), BOX)
    assert status is PlanStatus.INVALID_OBSTACLES
    assert f"obstacles[0] and obstacles[{MAX_OBSTACLES - 1}] overlap" in message
    t0 = time.perf_counter()
    status, message = validate_problem(problem([0.0, 0.05], squares * 10), BOX)
    assert status is PlanStatus.INVALID_OBSTACLES and str(MAX_OBSTACLES) in message
    assert time.perf_counter() - t0 < 0.1  # refused before any polygon is built


def test_refusals_are_one_line_in_mm_and_degrees_with_scene_names() -> None:
    """Messages for people: units where the field is, the rigid region by its scene name."""
    scene = load_scene(default_scene_path())
    planner = ScenePlanner.from_scene(scene, "kinematic")
    bone = next(r for r in scene.tissue.regions if r.material.rigid)
    inside = np.asarray(bone.polygon, dtype=float).mean(axis=0)
    cases = [
        ({"target": inside}, PlanStatus.INVALID_TARGET_IN_RIGID,
         [f"rigid region '{bone.name}'", f"y {1e3 * inside[0]:.4g} mm"]),
        ({"target": [1.0, 1.0]}, PlanStatus.INVALID_TARGET_OUTSIDE_TISSUE,
         ["target (y 1000 mm, z 1000 mm) is outside the tissue"]),
        ({"limits": replace(scene.insertion, y_min=0.01, y_max=-0.01)},
         PlanStatus.INVALID_LIMITS, ["y_min 10 mm > y_max -10 mm"]),
        ({"limits": replace(scene.insertion, theta_min=0.2, theta_max=-0.2)},
         PlanStatus.INVALID_LIMITS, [f"theta_min {math.degrees(0.2):.4g}°"]),
        ({"target_tolerance": -1e-3}, PlanStatus.INVALID_TOLERANCE, ["got -1 mm"]),
    ]
    for changes, status, words in cases:
        res = planner.plan(planner.problem(**changes))
        assert res.status is status, (changes, res.message)
        assert "\n" not in res.message
        for w in words:
            assert w in res.message, (w, res.message)
