"""Property-based tests of the planning entry points (issue 8).

``planner.plan_insertion`` / ``ScenePlanner.plan`` never raise for a bad request: they return
a :class:`PlanResult` whose status names the fault (``INVALID_*``), and a valid request gives
SUCCESS, INFEASIBLE or TIMEOUT with a verified, NaN-free plan. Requests are generated with
exactly one fault (or none), so the expected status is known; a budget is honoured within
10 % plus the simulations that may run past it. ``fidelity.get_level`` / ``choose_level``
refuse bad names and tolerances with :class:`InvalidRequestError`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import numpy as np
import pytest
from hypothesis import event, given, note, settings
from hypothesis import strategies as st
from strategies import (
    BIG_INT,
    JUNK,
    PROFILE,
    base_scene,
    degenerate_polygon,
    examples,
    floats_in,
    star_polygon,
)

from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError, NeedlePlannerError
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.planning import (
    PlanningProblem,
    PlanResult,
    PlanStatus,
    ScenePlanner,
    plan_insertion,
    scene_rigid_polygons,
)
from needle_planner.core.scene import InsertionLimits, scene_from_dict

INVALID = {s for s in PlanStatus if s.name.startswith("INVALID_")}
VALID_OUTCOMES = {PlanStatus.SUCCESS, PlanStatus.INFEASIBLE, PlanStatus.TIMEOUT}


@functools.lru_cache(maxsize=None)
def _scene():
    d = base_scene()
    d["mesh"]["max_element_area"] = 4.0e-5
    return scene_from_dict(d)


@functools.lru_cache(maxsize=None)
def _kinematic() -> KinematicSimulator:
    return KinematicSimulator.from_scene(_scene())


@functools.lru_cache(maxsize=None)
def _scene_planner() -> ScenePlanner:
    return ScenePlanner.from_scene(_scene())  # the deforming-tissue simulation ("balanced")


def _plan(problem: PlanningProblem, simulator=None, method: str = "default") -> PlanResult:
    sc = _scene()
    sim = simulator or _kinematic()
    return plan_insertion(problem, sim, tissue_boundary=sc.tissue.boundary,
                          rigid_polygons=scene_rigid_polygons(sc), method=method,
                          seed_simulator=_kinematic())


def _base_problem(**changes) -> PlanningProblem:
    return PlanningProblem.from_scene(_scene(), **changes)


def _limits(**changes) -> InsertionLimits:
    ins = _scene().insertion
    values = dict(z0=ins.z0, y_min=ins.y_min, y_max=ins.y_max, theta_min=ins.theta_min,
                  theta_max=ins.theta_max, d_max=ins.d_max)
    values.update(changes)
    return InsertionLimits(**values)


# --------------------------------------------------------------------------------------------
# requests with one known fault
# --------------------------------------------------------------------------------------------
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
NOT_A_NUMBER = st.one_of(NON_FINITE, st.none(), st.text(max_size=4), st.just([1.0]))


@st.composite
def faulty_request(draw) -> tuple[str, PlanningProblem]:
    """``(fault, problem)``; ``fault`` is ``"none"`` or the PlanStatus name expected."""
    fault = draw(st.sampled_from([
        "none", "none", "none", "INVALID_REQUEST", "INVALID_LIMITS", "INVALID_D_MAX",
        "INVALID_TOLERANCE", "INVALID_OBSTACLES", "INVALID_TARGET_OUTSIDE_TISSUE",
        "INVALID_TARGET_IN_OBSTACLE", "INVALID_TARGET_IN_RIGID",
    ]))
    sc = _scene()
    # a target in free tissue (not in the rigid region or the obstacle)
    target = np.array([draw(floats_in(-0.015, 0.008)), draw(floats_in(0.016, 0.035))])
    ch: dict = {"target": target,
                "bevel": draw(st.sampled_from(["left", "right", "either"])),
                "max_planning_time": draw(st.sampled_from([math.inf, 0.0, -1.0, 30.0]))}
    if fault == "INVALID_REQUEST":
        kind = draw(st.sampled_from(["bevel", "budget", "target_none", "target_shape",
                                     "target_nan", "target_junk"]))
        if kind == "bevel":
            ch["bevel"] = draw(st.one_of(st.sampled_from(["LEFT", "", "up", "both"]), JUNK))
        elif kind == "budget":
            ch["max_planning_time"] = draw(st.one_of(st.sampled_from([math.nan, -math.inf]),
                                                     st.none(), st.text(max_size=3)))
        elif kind == "target_none":
            ch["target"] = None
        elif kind == "target_shape":
            ch["target"] = draw(st.sampled_from([[0.0], [0.0, 0.01, 0.02], [], [[0.0, 0.02]] * 2]))
        elif kind == "target_nan":
            t = target.copy()
            t[draw(st.integers(0, 1))] = draw(NON_FINITE)
            ch["target"] = t
        else:
            ch["target"] = draw(st.sampled_from(["centre", {"y": 0.0}, object()]))
    elif fault == "INVALID_LIMITS":
        kind = draw(st.sampled_from(["none", "nan", "y_order", "theta_order", "theta_range"]))
        if kind == "none":
            ch["limits"] = None
        elif kind == "nan":
            field = draw(st.sampled_from(["z0", "y_min", "y_max", "theta_min", "theta_max"]))
            ch["limits"] = _limits(**{field: draw(NOT_A_NUMBER)})
        elif kind == "y_order":
            ch["limits"] = _limits(y_min=0.01, y_max=-0.01)
        elif kind == "theta_order":
            ch["limits"] = _limits(theta_min=0.3, theta_max=-0.3)
        else:
            big = draw(floats_in(math.radians(45.1), 100.0))
            ch["limits"] = _limits(**{draw(st.sampled_from(["theta_min", "theta_max"])):
                                      big if draw(st.booleans()) else -big})
            lim = ch["limits"]
            if lim.theta_min > lim.theta_max:  # keep the order valid: only the range is wrong
                ch["limits"] = _limits(theta_min=min(lim.theta_min, -abs(big)),
                                       theta_max=max(lim.theta_max, abs(big)))
    elif fault == "INVALID_D_MAX":
        ch["limits"] = _limits(d_max=draw(st.one_of(NOT_A_NUMBER, floats_in(-1.0, 0.0))))
    elif fault == "INVALID_TOLERANCE":
        if draw(st.booleans()):
            ch["target_tolerance"] = draw(st.one_of(NOT_A_NUMBER, floats_in(-1.0, 0.0)))
        else:
            ch["obstacle_clearance"] = draw(st.one_of(NOT_A_NUMBER, floats_in(-1.0, -1e-12)))
    elif fault == "INVALID_OBSTACLES":
        good = list(sc.obstacles)
        if draw(st.booleans()):
            bad = draw(degenerate_polygon())[1]
        else:  # overlapping a valid obstacle
            bad = (np.asarray(good[0]) + 1e-3).tolist()
        good.insert(draw(st.integers(0, len(good))), bad)
        ch["obstacles"] = tuple(good)
    elif fault == "INVALID_TARGET_OUTSIDE_TISSUE":
        ch["target"] = draw(st.sampled_from([[0.0, -0.01], [0.05, 0.02], [0.0, 1e6],
                                             [-1e300, 0.0]]))
    elif fault == "INVALID_TARGET_IN_OBSTACLE":
        ch["target"] = [-0.002, 0.012]  # inside the scene's obstacle
    elif fault == "INVALID_TARGET_IN_RIGID":
        ch["target"] = [0.014, 0.034]  # inside the rigid region "bone"
    else:  # "none": random valid obstacles, tolerances and limits
        if draw(st.booleans()):
            ch["obstacles"] = (draw(star_polygon(center=(0.008, 0.012), r_min=0.3,
                                                 r_max=1.0, scale=0.003)),)
        ch["target_tolerance"] = draw(floats_in(5e-4, 5e-3))
        ch["obstacle_clearance"] = draw(floats_in(0.0, 5e-4))
        lo = draw(floats_in(-0.01, 0.01))
        ch["limits"] = _limits(y_min=lo, y_max=draw(floats_in(lo, 0.01)),
                               theta_min=draw(floats_in(-0.7, 0.0)),
                               theta_max=draw(floats_in(0.0, 0.7)),
                               d_max=draw(floats_in(0.005, 0.06)))
    return fault, _base_problem(**ch)


def _assert_valid_outcome(res: PlanResult, problem: PlanningProblem) -> None:
    assert res.status in VALID_OUTCOMES, (res.status, res.message)
    assert res.plan is not None
    p = res.plan
    lim = problem.limits
    for v in (p.y0, p.theta, p.d, res.tip_error):
        assert math.isfinite(v)
    assert not math.isnan(res.min_clearance)
    assert np.all(np.isfinite(res.path)) and np.all(np.isfinite(res.s))
    assert lim.y_min - 1e-12 <= p.y0 <= lim.y_max + 1e-12
    assert lim.theta_min - 1e-12 <= p.theta <= lim.theta_max + 1e-12
    assert 0.0 <= p.d <= lim.d_max + 1e-12
    if res.status is PlanStatus.SUCCESS:
        assert res.feasible
    if res.feasible:  # SUCCESS, or a TIMEOUT whose verified best plan is feasible
        assert res.status is not PlanStatus.INFEASIBLE
        assert res.tip_error <= problem.target_tolerance
        assert res.min_clearance >= problem.obstacle_clearance
        assert not res.violated
    else:
        assert res.violated


@given(faulty_request())
@settings(max_examples=examples(1.0))
def test_every_request_gets_a_result_with_the_right_status(fault_problem):
    fault, problem = fault_problem
    note(f"fault={fault}")
    res = _plan(problem)
    assert isinstance(res, PlanResult) and isinstance(res.status, PlanStatus)
    assert isinstance(res.message, str) and res.message
    event(f"{fault} -> {res.status.name}")
    if fault == "none":
        _assert_valid_outcome(res, problem)
    else:
        assert res.status is PlanStatus[fault], (res.status, res.message)
        assert res.plan is None and not res.feasible and res.simulations == 0


@given(faulty_request().filter(lambda fp: fp[0] != "none"))
@settings(max_examples=examples(0.5))
def test_invalid_requests_are_refused_by_the_paper_method_too(fault_problem):
    fault, problem = fault_problem
    res = _plan(problem, method="paper")
    assert res.status is PlanStatus[fault] and res.method == "paper"


@pytest.mark.parametrize("method", ["default", "paper"])
@pytest.mark.parametrize("field, value, status", [
    ("d_max", "0", "INVALID_D_MAX"),  # fuzz finding (fixed): TypeError on '0' <= 0.0
    ("d_max", "0.05", "INVALID_D_MAX"),  # a number as text is not a number
    ("d_max", True, "INVALID_D_MAX"),
    ("y_min", "-0.01", "INVALID_LIMITS"),
    ("theta_max", b"0.5", "INVALID_LIMITS"),
    ("target_tolerance", "0.001", "INVALID_TOLERANCE"),
    ("y0_precision", "0", "INVALID_REQUEST"),
])
def test_numbers_given_as_text_or_bools_are_refused(method, field, value, status):
    """A request field ``float()`` would read but that is not a number: refused by name."""
    if field in ("target_tolerance", "y0_precision"):
        problem = _base_problem(**{field: value})
    else:
        problem = _base_problem(limits=_limits(**{field: value}))
    res = _plan(problem, method=method)
    assert res.status is PlanStatus[status], res.message
    assert res.plan is None and res.simulations == 0


@pytest.mark.parametrize("method", ["default", "paper"])
def test_bad_method_is_a_programming_error(method):
    with pytest.raises(ValueError):
        _plan(_base_problem(), method=method.upper())


@pytest.mark.parametrize("d_max", [
    1.0,
    1e9,  # fuzz finding (fixed): MemoryError in the kinematic seeding
])
def test_hostile_d_max_is_bounded(d_max):
    res = _plan(_base_problem(limits=_limits(d_max=d_max)))
    assert res.status in VALID_OUTCOMES | {PlanStatus.INVALID_D_MAX}
    if res.plan is not None:
        assert np.all(np.isfinite(res.path)) and math.isfinite(res.tip_error)


#: obstacles per side of the hostile grid: 20 x 20 = 400 take ~20 s to plan (clearance of
#: every seed path against every obstacle), so the bounded profiles use 10 x 10
OBSTACLE_GRID = 20 if PROFILE == "thorough" else 10


def test_many_obstacles_are_handled():
    # many small disjoint squares (hostile count): validation is O(n^2) pairwise overlap
    ys = np.linspace(-0.018, 0.018, OBSTACLE_GRID)
    zs = np.linspace(0.002, 0.012, OBSTACLE_GRID)
    sq = np.array([[0, 0], [2e-4, 0], [2e-4, 2e-4], [0, 2e-4]])
    obstacles = tuple(sq + [y, z] for y in ys for z in zs)
    res = _plan(_base_problem(obstacles=obstacles, target=[0.0, 0.03]))
    assert res.status in VALID_OUTCOMES
    _assert_valid_outcome(res, _base_problem(obstacles=obstacles, target=[0.0, 0.03]))


@pytest.mark.parametrize("changes, status", [
    ({"target": [BIG_INT, 0.02]}, PlanStatus.INVALID_REQUEST),
    ({"limits": "d_max"}, PlanStatus.INVALID_D_MAX),
    ({"limits": "y_min"}, PlanStatus.INVALID_LIMITS),
    ({"target_tolerance": BIG_INT}, PlanStatus.INVALID_TOLERANCE),
    ({"max_planning_time": BIG_INT}, PlanStatus.INVALID_REQUEST),
])
def test_int_beyond_float_range_in_a_request(changes, status):
    # fuzz finding (fixed): OverflowError escaped plan_insertion
    if changes.get("limits") in ("d_max", "y_min"):
        changes = {"limits": _limits(**{changes["limits"]: BIG_INT})}
    assert _plan(_base_problem(**changes)).status is status


# --------------------------------------------------------------------------------------------
# the deforming-tissue simulation: ScenePlanner.plan and the time budget
# --------------------------------------------------------------------------------------------
def _finite_budget(value):
    """None for a valid but unbounded budget (inf or <= 0), else the value itself."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if value == math.inf or (math.isfinite(value) and value <= 0):
            return None
    return value  # finite positive, NaN, -inf or junk: keep it


class _TimedSimulator:
    """Wraps a simulator and records the wall time of every ``simulate_path`` call."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.times: list[float] = []

    def simulate_path(self, y0, theta, bevel, depth):
        t0 = time.perf_counter()
        try:
            return self.inner.simulate_path(y0, theta, bevel, depth)
        finally:
            self.times.append(time.perf_counter() - t0)


@given(faulty_request())
@settings(max_examples=examples(0.1))
def test_scene_planner_with_tissue_simulation_answers_every_request(fault_problem):
    fault, problem = fault_problem
    budget = problem.max_planning_time
    if budget is not None and _finite_budget(budget) is None:  # (None is a faulty budget)
        # bounded: a 1.5 s budget (planning on the tissue model takes 1-20 s unbudgeted)
        problem = dataclasses.replace(problem, max_planning_time=1.5)
    res = _scene_planner().plan(problem)
    event(f"{fault} -> {res.status.name}")
    if fault == "none":
        _assert_valid_outcome(res, problem)
    else:
        assert res.status is PlanStatus[fault]


@pytest.mark.parametrize("budget, bevel", [(0.2, "left"), (0.6, "either")])
def test_planning_time_budget_is_honoured_within_10_percent_plus_simulations(budget, bevel):
    planner = _scene_planner()
    timed = _TimedSimulator(planner.simulator)
    problem = _base_problem(target=[0.006, 0.03], max_planning_time=budget, bevel=bevel,
                            target_tolerance=2e-4)
    t0 = time.perf_counter()
    res = plan_insertion(problem, timed, tissue_boundary=planner.tissue_boundary,
                         rigid_polygons=planner.rigid_polygons, seed_simulator=_kinematic())
    wall = time.perf_counter() - t0
    assert res.status in VALID_OUTCOMES
    n_verify = len(res.per_bevel)
    # one search simulation may be running when the budget runs out; each bevel's best
    # plan is then re-simulated once (a plan is never returned unverified)
    slowest = max(timed.times) if timed.times else 0.0
    allowed = 1.1 * budget + slowest * (1 + n_verify) + 0.05
    print(f"wall {wall:.3f} s, budget {budget}, sims {len(timed.times)}, slowest "
          f"{slowest:.3f} s, verifications {n_verify}, status {res.status.name}")
    assert wall <= allowed
    assert res.wall_time_s <= wall + 1e-6


# --------------------------------------------------------------------------------------------
# fidelity
# --------------------------------------------------------------------------------------------
@given(st.one_of(st.sampled_from(list(fidelity.FIDELITY_NAMES) + ["", None, " Fast ", "BALANCED"]),
                 st.text(max_size=10)))
def test_get_level_names(name):
    try:
        level = fidelity.get_level(name)
    except InvalidRequestError as exc:
        assert exc.key_path == "fidelity"
        event("refused")
        return
    event("accepted")
    assert level.name in fidelity.LEVELS
    assert level.name == (name or fidelity.DEFAULT_LEVEL).strip().lower()


# regression: a non-string level name was an AttributeError (fixed in fidelity.get_level)
@pytest.mark.parametrize("name", [3, ["fast"], {"level": "fast"}, 1.5])
def test_get_level_non_string_name_is_a_documented_error(name):
    with pytest.raises(InvalidRequestError):
        fidelity.get_level(name)


@given(name=st.sampled_from(["kinematic", "fast", "balanced", "nonsense", "", None]),
       tolerance=st.one_of(st.none(), floats_in(1e-6, 1e-2), NON_FINITE,
                           floats_in(-1.0, 0.0)))
@settings(max_examples=examples(0.5))
def test_choose_level_refuses_bad_names_and_tolerances(name, tolerance):
    try:
        choice = fidelity.choose_level(_scene(), name, tolerance=tolerance,
                                       simulators=_LEVEL_CACHE)
    except NeedlePlannerError as exc:
        event(f"refused: {exc.key_path}")
        assert exc.key_path in ("fidelity", "tolerance")
        return
    event(f"level: {choice.level.name}")
    assert choice.level.name in fidelity.LEVELS
    assert tolerance is None or (math.isfinite(tolerance) and tolerance > 0)


_LEVEL_CACHE: dict = {}


# regression: a non-numeric tolerance was a ValueError/TypeError (fixed in choose_level)
@pytest.mark.parametrize("tolerance", ["abc", [1e-3], {"t": 1}])
def test_choose_level_non_numeric_tolerance_is_a_documented_error(tolerance):
    with pytest.raises(InvalidRequestError):
        fidelity.choose_level(_scene(), "kinematic", tolerance=tolerance)
