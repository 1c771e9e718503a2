"""Planning with bevel flips (issue 15): S-curves, the single-arc plan kept, requests refused."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from bench.scene_generator import peer_like_scene
from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.penalty import ObstacleSet, path_first_within
from needle_planner.core.planning import (
    PlanningProblem,
    PlanStatus,
    ScenePlanner,
    plan_insertion,
    validate_problem,
)
from needle_planner.core.planning.flips import FlipBound
from needle_planner.core.scene import (
    InsertionLimits,
    default_scene_path,
    load_scene,
    scene_from_dict,
    scene_to_dict,
)

SQUARE_SCENE = default_scene_path().parent / "square_three_fixed_sides.yaml"
BOX = np.array([[-0.05, 0.0], [0.05, 0.0], [0.05, 0.1], [-0.05, 0.1]])
CUT = 5e-4
RADIUS = 0.05  # [m]: the peers' needle
KS = KinematicSimulator(BOX, CUT / RADIUS, CUT, -0.005)
#: nearly straight starts: y0 within ±2 mm, theta within ±3°
LIMITS = InsertionLimits(z0=-0.005, y_min=-0.002, y_max=0.002, theta_min=-math.radians(3.0),
                         theta_max=math.radians(3.0), d_max=0.12)
TARGET = np.array([0.0, 0.075])


def rect(y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    return np.array([[y0, z0], [y1, z0], [y1, z1], [y0, z1]])


#: a block right ahead of the starts (z 25-35 mm) and a 5 mm wide channel (z 55-80 mm) leading
#: to the target: the needle must swing around the block and enter the channel nearly straight
#: (L-R-L or R-L-R); a single arc cannot do both
S_CURVE = (rect(-0.005, 0.005, 0.025, 0.035), rect(-0.008, -0.0025, 0.055, 0.08),
           rect(0.0025, 0.008, 0.055, 0.08))


def s_curve_problem(**kw) -> PlanningProblem:
    args = dict(target=TARGET, obstacles=S_CURVE, limits=LIMITS, target_tolerance=1e-3,
                obstacle_clearance=1e-3)
    args.update(kw)
    return PlanningProblem(**args)


def plan(pr: PlanningProblem):
    return plan_insertion(pr, KS, tissue_boundary=BOX, seed_simulator=KS)


def independent_check(pr: PlanningProblem, p) -> tuple[float, float, str]:
    """Tip error [m], exact polyline clearance [m] and status of the plan's own simulation."""
    res = KS.simulate(p)
    clearance = ObstacleSet(pr.obstacles).polyline_clearance(res.path)
    return float(np.hypot(*(res.path[-1] - pr.target))), clearance, str(res.status)


def test_no_single_arc_reaches_the_s_curve_target() -> None:
    """Dense brute force over (y0, theta), both bevels: no single arc is feasible.

    With R = 50 mm and nearly straight starts no arc even comes within eps_t of the target
    (its lateral drift at 75 mm depth is tens of mm), obstacles or not.
    """
    ys = np.linspace(LIMITS.y_min, LIMITS.y_max, 81)
    ts = np.linspace(LIMITS.theta_min, LIMITS.theta_max, 121)
    yy, tt = (a.ravel() for a in np.meshgrid(ys, ts, indexing="ij"))
    obs = ObstacleSet(S_CURVE)
    reached = 0
    for bevel in ("left", "right"):
        batch = KS.simulate_batch(yy, tt, bevel, LIMITS.d_max)
        for i in range(yy.size):
            k = int(batch.n_valid[i])
            path, s = batch.points[i, :k], batch.s[i, :k]
            hit = path_first_within(path, s, TARGET, 1e-3)
            if hit is None:
                continue
            inside = path[s <= hit[0]]
            if obs.polyline_clearance(np.vstack([inside, hit[1]])) >= 1e-3:
                reached += 1
    assert reached == 0


def test_s_curve_is_infeasible_without_flips_and_feasible_with_two() -> None:
    zero = plan(s_curve_problem())
    assert zero.status is PlanStatus.INFEASIBLE and not zero.feasible
    assert zero.plan.flips == 0

    res = plan(s_curve_problem(max_bevel_flips=2))
    assert res.status is PlanStatus.SUCCESS and res.feasible
    p = res.plan
    assert 1 <= p.flips <= 2
    p.validate()  # strictly increasing, inside (0, d)
    assert all(0.0 < f < p.d for f in p.flip_depths)
    # independent check: the simulator's own path and the exact polyline clearance
    err, clearance, status = independent_check(s_curve_problem(), p)
    assert status == "completed"
    assert err <= 1e-3
    assert clearance >= 1e-3
    assert res.tip_error == pytest.approx(err, abs=1e-12)
    assert res.min_clearance == pytest.approx(clearance, abs=1e-9)
    # an S: the bevel side alternates from segment to segment
    sides = [seg[2] for seg in p.bevel_segments()]
    assert all(a != b for a, b in zip(sides, sides[1:]))
    assert res.robust is not None  # corners checked with the flips


def test_zero_flips_reproduce_the_plans_of_the_single_bevel_planner() -> None:
    """``max_bevel_flips = 0``: the plan and numbers of the planner before flips existed.

    Kinematic numbers recorded from commit 61f70db (before ``max_bevel_flips``) on the
    default scene. The ``fast`` numbers were recorded there too (SUCCESS, tip 0.797 mm,
    36 simulations) and re-recorded when the tissue physics changed (issue 12): with the
    Coulomb friction and exact cut depths (INFEASIBLE, tip error bounds 2-4 mm), then with
    shaft nodes on a fixed lattice of material arc length (``friction.shaft_node_due``:
    SUCCESS verified at ``reference``, tip 0.242 +- 0.604 mm, 53 simulations), and once more
    when corrections aimed at the target even where a level's bound leaves no room
    (``verify.CORRECTION_AIM_FLOOR``: tip 0.247 +- 0.656 mm, 67 simulations), and when the
    needle's forces became a uniform load over the contact disk (``contact_disk``) and a
    correction that cannot keep the clearance with the whole bound tries half of it
    (``verify.CORRECTION_CLEARANCE_FRACTIONS``: right bevel, tip 0.229 +- 0.562 mm,
    83 simulations), and when every tissue level became P2 (``fidelity.LEVEL_ELEMENT``:
    verified at ``accurate``, tip 0.163 +- 0.440 mm, 58 simulations), and when an observed
    order beyond twice the formal one stopped counting as observed
    (``fidelity.ASYMPTOTIC_ORDER_FACTOR`` = 2: left bevel, verified at ``reference``, tip
    0.168 +- 0.177 mm, 62 simulations), and back when that factor became 3 (the session-8
    numbers above again: right bevel at ``accurate``, 0.163 +- 0.440 mm, 58 simulations), and
    when the row store's ``K^-1`` entries became sums over forward solves
    (``sparse_inverse.ForwardPaths``, session 14: their last bits changed, and a Newton
    iteration of the corrected search that stops on ``y_new == y0`` took one seed evaluation
    fewer, 13,981 of 13,982; the plan, tip and clearance the same to 1e-13), and when a request
    kept its seed-model paths and grid batches (``PlanningContext.seed_path``/``seed_batch``,
    session 18: the same numbers, each distinct evaluation counted once: 3,973 of 3,974 and
    7,103 of 13,981) and its Newton through the target ran compiled (``default._newton_kernel``,
    the same numbers; each of its paths counted: 4,012 and 7,408), and when the tissue
    simulation's tip became the continuous cut's and ``fast`` was estimated through
    ``balanced`` (``paths.continuous_cut_path``, ``fidelity.THROUGH_FINER_LEVELS``, session 20:
    right bevel verified at ``accurate``, tip 0.177 +- 0.456 mm, 58 simulations, 7,455 seed
    evaluations; the kinematic numbers unchanged). The zero-flip planner must still reproduce
    them exactly.
    """
    scene = load_scene(default_scene_path())
    golden = {
        "kinematic": ((-0.0054048565590092, -0.2187417221069336, "left", 0.055574953357971434),
                      0.000749999999999954, 0.0010200007481283582, 6, 4012,
                      PlanStatus.SUCCESS),
        "fast": ((0.009087285481410055, 0.10198479818826577, "right", 0.05837173731880308),
                 0.0001767469670253562, 0.0016244996577661288, 58, 7455,
                 PlanStatus.SUCCESS),
    }
    for fid, (x, tip, clearance, sims, seeds, status) in golden.items():
        planner = ScenePlanner.from_scene(scene, fid)
        if planner.verification is not None:  # the verification of then: no trusted floor
            planner.verification = replace(planner.verification, min_level=fid)
        runs = (planner.plan(planner.problem(max_bevel_flips=0)),
                planner.plan(max_bevel_flips=0))
        # a fresh planner's first request simulates as many times (the ladder caches runs)
        assert (runs[0].simulations, runs[0].seed_evaluations) == (sims, seeds)
        for res in runs:
            p = res.plan
            assert res.status is status
            assert (p.y0, p.theta, p.depth) == pytest.approx((x[0], x[1], x[3]), rel=1e-12)
            assert p.bevel == x[2] and p.flip_depths == ()
            assert res.tip_error == pytest.approx(tip, rel=1e-9)
            assert res.min_clearance == pytest.approx(clearance, rel=1e-9)


def test_feasible_single_arc_plan_is_kept_unless_a_flip_plan_is_cheaper() -> None:
    scene = load_scene(default_scene_path())
    planner = ScenePlanner.from_scene(scene, "kinematic")
    zero = planner.plan()
    res = planner.plan(max_bevel_flips=3)
    assert res.feasible
    cost = res.plan.d + planner.problem().flip_cost * res.plan.flips
    assert cost <= zero.plan.d + 1e-12  # never worse than the single arc
    if res.plan.flips == 0:
        assert res.plan == zero.plan
    # a prohibitive flip cost: exactly the single-arc plan
    dear = planner.plan(planner.problem(max_bevel_flips=3, flip_cost=1.0))
    assert dear.plan == zero.plan and dear.tip_error == zero.tip_error


def test_a_dearer_flip_never_buys_more_flips() -> None:
    """The objective ``d + flip_cost * flips`` trades depth for flips.

    With flips free (cost 0) the plan may use more of them; a prohibitive cost (1 m per flip)
    keeps the fewest that reach the target (the single arc is infeasible here, so a flip plan
    still beats it).
    """
    free = plan(s_curve_problem(max_bevel_flips=3, flip_cost=0.0))
    dear = plan(s_curve_problem(max_bevel_flips=3, flip_cost=1.0))
    assert free.feasible and dear.feasible
    assert 1 <= dear.plan.flips <= free.plan.flips
    assert free.plan.d <= dear.plan.d + 2.5e-3  # free flips: not longer (one flip-grid step)


def test_the_requested_bevel_is_the_starting_bevel() -> None:
    for bevel in ("left", "right"):
        res = plan(s_curve_problem(max_bevel_flips=2, bevel=bevel))
        assert res.feasible
        assert res.plan.bevel == bevel
        assert set(res.per_bevel) == {bevel}


@pytest.mark.parametrize("changes, field", [
    ({"max_bevel_flips": 11}, "max_bevel_flips"),
    ({"max_bevel_flips": -1}, "max_bevel_flips"),
    ({"max_bevel_flips": True}, "max_bevel_flips"),
    ({"max_bevel_flips": 2.0}, "max_bevel_flips"),
    ({"flip_cost": math.nan}, "flip_cost"),
    ({"flip_cost": -1e-3}, "flip_cost"),
    ({"flip_cost": math.inf}, "flip_cost"),
])
def test_bad_flip_requests_are_refused_by_name(changes: dict, field: str) -> None:
    pr = s_curve_problem(**changes)
    status, message = validate_problem(pr, BOX)
    assert status is PlanStatus.INVALID_REQUEST
    assert message.startswith(f"{field}:")
    res = plan(pr)
    assert res.status is PlanStatus.INVALID_REQUEST and res.plan is None
    assert field in res.message


def test_max_flips_bounds_are_accepted() -> None:
    for k in (0, 10):
        assert validate_problem(s_curve_problem(max_bevel_flips=k), BOX) is None
    assert validate_problem(s_curve_problem(max_bevel_flips=np.int64(3), flip_cost=0), BOX) \
        is None


def test_a_simulator_that_cannot_flip_refuses_rather_than_ignores() -> None:
    class OneArc:
        tip_at_depth = True

        def simulate_path(self, y0, theta, bevel, depth):
            return KS.simulate_path(y0, theta, bevel, depth)

    bound = FlipBound(OneArc(), (0.02,))
    assert bound.tip_at_depth is True
    bound.simulate_path(0.0, 0.0, "left", 0.015)  # no flip before 15 mm: simulated
    with pytest.raises(InvalidRequestError, match="flip_depths"):
        bound.simulate_path(0.0, 0.0, "left", 0.05)
    # with a simulator that can: the flips shallower than the depth only
    run = FlipBound(KS, (0.02, 0.06)).simulate_path(0.0, 0.0, "left", 0.05)
    ref = KS.simulate_path(0.0, 0.0, "left", 0.05, flip_depths=(0.02,))
    np.testing.assert_array_equal(run.path, ref.path)
    assert not np.array_equal(run.path, KS.simulate_path(0.0, 0.0, "left", 0.05).path)
    # a caller passing the plan's own flips (the level ladder) is obeyed as given
    given = FlipBound(KS, (0.02, 0.06)).simulate_path(0.0, 0.0, "left", 0.05,
                                                      flip_depths=(0.03,))
    ref = KS.simulate_path(0.0, 0.0, "left", 0.05, flip_depths=(0.03,))
    np.testing.assert_array_equal(given.path, ref.path)


def test_flip_plans_on_the_tissue_simulation_are_verified_with_their_flips() -> None:
    """A verifier that cannot simulate flips: the single-arc plan, with the reason."""
    class NoFlips:
        tip_at_depth = True

        def simulate_path(self, y0, theta, bevel, depth):
            return KS.simulate_path(y0, theta, bevel, depth)

    pr = s_curve_problem(max_bevel_flips=2)
    res = plan_insertion(pr, KS, tissue_boundary=BOX, seed_simulator=KS,
                         verify_simulator=NoFlips())
    assert res.plan.flips == 0 and not res.feasible
    assert "cannot simulate bevel flips" in res.message


def test_a_tiny_budget_returns_a_verified_plan() -> None:
    pr = replace(s_curve_problem(max_bevel_flips=2), max_planning_time=1e-9)
    res = plan(pr)
    assert res.status is PlanStatus.TIMEOUT
    assert res.plan is not None and math.isfinite(res.tip_error)


def s_curve_scene():
    """The S-curve problem as a scene of soft tissue (the square scene's material, R = 50 mm)."""
    d = scene_to_dict(load_scene(SQUARE_SCENE))
    d["name"] = "s_curve"
    d["tissue"]["boundary"] = BOX.tolist()
    d["tissue"]["fixed_edges"] = [1, 2, 3]
    d["mesh"] = {"kind": "triangle", "max_element_area": 2.0e-5, "min_angle": 28.0,
                 "max_nodes": 200000, "diagonal": "alternate"}
    needle = {k: v for k, v in d["needle"].items() if k != "deflection_angle"}
    d["needle"] = {**needle, "cut_step": CUT, "curvature": 1.0 / RADIUS}
    d["insertion"] = {"z0": LIMITS.z0, "y_min": LIMITS.y_min, "y_max": LIMITS.y_max,
                      "theta_min": LIMITS.theta_min, "theta_max": LIMITS.theta_max,
                      "d_max": LIMITS.d_max}
    d["obstacles"] = [o.tolist() for o in S_CURVE]
    d["target"] = TARGET.tolist()
    d["tolerances"] = {"target": 1e-3, "clearance": 1e-3}
    return scene_from_dict(d, source="s_curve")


def test_flip_plan_verified_on_the_tissue_simulation_with_its_flips() -> None:
    """At a tissue fidelity the flip plan is verified on the deforming tissue with its flips.

    The peer-like cluttered scene (R = 50 mm, 40 obstacles, 1 mm tolerance and clearance;
    verification climbing to ``balanced`` only, to keep the test short): the single arc
    misses by tens of mm, so the flip plan is returned, judged with its error bounds at a
    tissue level; re-simulating it there (flips passed explicitly) reproduces the reported
    tip error, so the simulations of the verification carried the flips.
    """
    scene = peer_like_scene()
    planner = ScenePlanner.from_scene(scene, "fast")
    planner.verification = replace(planner.verification, max_level="balanced")
    res = planner.plan(max_bevel_flips=3)
    p = res.plan
    assert p.flips >= 1
    p.validate()
    assert res.verified_fidelity in ("fast", "balanced")
    sim = fidelity.level_simulator(scene, res.verified_fidelity)
    again = sim.simulate_path(p.y0, p.theta, p.bevel, p.d, flip_depths=p.flip_depths)
    tip = np.asarray(again.path)[-1]
    assert float(np.hypot(*(tip - scene.target))) == pytest.approx(res.tip_error, abs=1e-12)
    assert math.isfinite(res.tip_error_bound) and res.tip_error_bound > 0.0
    if res.feasible:
        assert res.tip_error + res.tip_error_bound <= 1e-3
        assert res.min_clearance - res.clearance_bound >= 1e-3
    else:  # an honest verdict: what failed is named, never an unverified success
        assert res.status is PlanStatus.INFEASIBLE
        assert set(res.violated) & {"target", "clearance"}


def test_robustness_corners_of_a_flip_plan_keep_its_flips() -> None:
    """The four (y0, theta) corners are simulated with the plan's flips, not as single arcs."""
    dy, dth = 1e-4, math.radians(0.1)
    pr = s_curve_problem(max_bevel_flips=2, y0_precision=dy, theta_precision=dth)
    res = plan(pr)
    assert res.status is PlanStatus.SUCCESS and res.plan.flip_depths, res.message
    p = res.plan
    worst = max(
        float(np.hypot(*(KS.simulate(InsertionPlan(p.y0 + sy * dy, p.theta + st * dth,
                                                   p.bevel, p.d, p.flip_depths)).path[-1]
                         - pr.target)))
        for sy in (-1.0, 1.0) for st in (-1.0, 1.0))
    assert res.corner_simulations == 4
    assert res.worst_perturbed_tip_error == pytest.approx(worst, rel=1e-12)
    assert worst < pr.target_tolerance  # a single-arc corner would miss by tens of mm
