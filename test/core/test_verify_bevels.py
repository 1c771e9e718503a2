"""The order of the bevels' verifications and the rule that spares a climb (issue 13).

``verify.verify_bevels`` verifies every bevel's candidate up to the trusted level first, then
lets a plan not feasible there climb the ladder only if no bevel has a feasible plan as short
as it, and, when one has a feasible plan, only if it does not fail by more than its own error
bounds (``verify.fails_beyond_bounds``). The climbs are replaced by a table here (what a
level says of a plan), so the test is about the order and the rules alone; the climb itself
is :func:`verify.verify_plan`'s (tested with the tissue simulation in
``test_plans_hold.py``).
"""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from needle_planner.core import fidelity
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import Verification, verify
from needle_planner.core.planning.context import Candidate
from needle_planner.core.planning.problem import BevelSummary

FIRST = fidelity.ladder_index("balanced")
TRUSTED = fidelity.ladder_index("accurate")
LAST = fidelity.ladder_index("reference")


class _Ladder:
    """A ladder whose levels cost nothing (the budget always pays)."""

    def run_cost_s(self, level, default=None):
        return 0.0

    def opening_cost_s(self, level):
        return 0.0


EPS_T = 1e-3  # target tolerance [m] of the requests here
EPS_O = 1e-3  # clearance tolerance [m]


def _ctx(obstacles=("an obstacle",)):
    limits = SimpleNamespace(d_max=0.1)
    return SimpleNamespace(problem=SimpleNamespace(limits=limits), deadline=math.inf,
                           simulations=1, elapsed=lambda: 0.0, eps_t=EPS_T, eps_o=EPS_O,
                           obstacles=obstacles)


def _verdict(feasible, plan, violated=None, tip=0.0, tip_bound=math.nan, clearance=1.0,
             clearance_bound=math.nan, level="accurate"):
    """A BevelSummary with the numbers a verdict's rules read."""
    if violated is None:
        violated = () if feasible else ("target",)
    return BevelSummary(plan.bevel, plan, feasible, tip, clearance, tuple(violated),
                        np.zeros((1, 2)), np.zeros(1), tip_error_bound=tip_bound,
                        clearance_bound=clearance_bound, verified_fidelity=level)


def _run(table, monkeypatch, order=("left", "right")):
    """verify_bevels with ``_climb`` answering from ``table[(bevel, first level)]``.

    ``table`` maps to ``(feasible, d)`` or ``(feasible, d, numbers)``: the verdict of the
    climb starting at that level (``numbers``: :func:`_verdict`'s keywords). Returns the
    verdicts and the climbs asked, ``(bevel, first, last, plan depth)``.
    """
    calls = []

    def climb(ctx, verification, plan, first, last, trusted, method, seed, run_s):
        calls.append((plan.bevel, first, last, plan.d))
        feasible, d, *numbers = table[(plan.bevel, first)]
        level = fidelity.ladder_level(last if not feasible else max(first, trusted)).name
        summary = _verdict(feasible, replace(plan, depth=d), level=level,
                           **(numbers[0] if numbers else {}))
        return summary, replace(plan, depth=d + 1e-3)  # the plan the next level starts from

    monkeypatch.setattr(verify, "_climb", climb)
    cands = {b: Candidate(0.0, 0.1, b, 0.05, 0.0, 2.0, 0.0, "search") for b in order}
    out = verify.verify_bevels(_ctx(), None, Verification(_Ladder(), "balanced"), cands,
                               method="default")
    return out, calls


def test_every_bevel_is_verified_to_the_trusted_level_before_any_climbs(monkeypatch):
    """Both infeasible at the trusted level: both climb, after both were verified there."""
    table = {("left", FIRST): (False, 0.050), ("right", FIRST): (False, 0.052),
             ("left", TRUSTED + 1): (False, 0.051), ("right", TRUSTED + 1): (False, 0.053)}
    out, calls = _run(table, monkeypatch)
    assert calls == [("left", FIRST, TRUSTED, 0.05), ("right", FIRST, TRUSTED, 0.05),
                     ("left", TRUSTED + 1, LAST, pytest.approx(0.051)),
                     ("right", TRUSTED + 1, LAST, pytest.approx(0.053))]
    assert out["left"].plan.d == 0.051 and out["right"].plan.d == 0.053


@pytest.mark.parametrize("order", [("left", "right"), ("right", "left")])
def test_a_bevel_longer_than_a_verified_plan_does_not_climb(monkeypatch, order):
    """The infeasible plan is no shorter than the feasible one: no climb, in either order."""
    table = {("left", FIRST): (True, 0.050), ("right", FIRST): (False, 0.050)}
    out, calls = _run(table, monkeypatch, order)
    assert sorted(calls) == [("left", FIRST, TRUSTED, 0.05), ("right", FIRST, TRUSTED, 0.05)]
    assert out["left"].feasible and not out["right"].feasible
    assert out["right"].verified_fidelity == "accurate"


def test_a_bevel_shorter_than_the_verified_plan_climbs_from_where_it_stopped(monkeypatch):
    """A shorter infeasible plan climbs, from the level above the trusted one and its plan."""
    table = {("left", FIRST): (True, 0.050), ("right", FIRST): (False, 0.049),
             ("right", TRUSTED + 1): (True, 0.0495)}
    out, calls = _run(table, monkeypatch)
    assert calls[2] == ("right", TRUSTED + 1, LAST, pytest.approx(0.050))
    assert out["right"].feasible and out["right"].plan.d == 0.0495


def test_a_climb_that_succeeds_spares_the_climb_of_a_longer_bevel(monkeypatch):
    """The first climber becomes feasible no longer than the second's plan: it does not climb."""
    table = {("left", FIRST): (False, 0.050), ("right", FIRST): (False, 0.052),
             ("left", TRUSTED + 1): (True, 0.051)}
    out, calls = _run(table, monkeypatch)
    assert [c[0] for c in calls] == ["left", "right", "left"]
    assert out["left"].feasible and out["right"].verified_fidelity == "accurate"


#: a verdict at the trusted level that misses the tip by more than its bound (1.6 - 0.4 mm)
TIP_BEYOND = {"tip": 1.6e-3, "tip_bound": 0.4e-3}
#: one whose clearance fails even with its bound (-0.45 + 0.44 mm < 1 mm: target (8, 55) mm)
CLEARANCE_BEYOND = {"violated": ("target", "clearance"), "tip": 1.07e-3, "tip_bound": 0.43e-3,
                    "clearance": -0.45e-3, "clearance_bound": 0.44e-3}


@pytest.mark.parametrize("numbers", [TIP_BEYOND, CLEARANCE_BEYOND])
def test_a_shorter_bevel_failing_beyond_its_bounds_does_not_climb(monkeypatch, numbers):
    """Another bevel is verified; the shorter one cannot pass at a finer level: no climb."""
    table = {("left", FIRST): (True, 0.050), ("right", FIRST): (False, 0.049, numbers)}
    out, calls = _run(table, monkeypatch)
    assert len(calls) == 2
    assert out["right"].verified_fidelity == "accurate" and not out["right"].feasible


def test_a_shorter_bevel_within_its_bounds_of_feasible_climbs(monkeypatch):
    """A miss of 1.2 mm with a 0.4 mm bound could pass at a finer level: it climbs."""
    numbers = {"tip": 1.2e-3, "tip_bound": 0.4e-3}
    table = {("left", FIRST): (True, 0.050), ("right", FIRST): (False, 0.049, numbers),
             ("right", TRUSTED + 1): (True, 0.0495)}
    out, calls = _run(table, monkeypatch)
    assert calls[2][:3] == ("right", TRUSTED + 1, LAST)
    assert out["right"].feasible


def test_without_a_verified_plan_a_bevel_failing_beyond_its_bounds_still_climbs(monkeypatch):
    """No bevel is feasible: the finer level's correction is the only chance of a plan."""
    table = {("left", FIRST): (False, 0.050, TIP_BEYOND),
             ("right", FIRST): (False, 0.052, CLEARANCE_BEYOND),
             ("left", TRUSTED + 1): (False, 0.051), ("right", TRUSTED + 1): (False, 0.053)}
    _, calls = _run(table, monkeypatch)
    assert [c[:2] for c in calls[2:]] == [("left", TRUSTED + 1), ("right", TRUSTED + 1)]


@pytest.mark.parametrize("numbers, expected", [
    (TIP_BEYOND, True),
    (CLEARANCE_BEYOND, True),
    ({"tip": 1.2e-3, "tip_bound": 0.4e-3}, False),  # within its bound of the tolerance
    ({"tip": 1.6e-3}, False),  # no finite bound: nothing is known beyond the verdict
    ({**TIP_BEYOND, "violated": ("insertion:left_tissue", "target")}, False),  # a stopped run
    ({**TIP_BEYOND, "violated": ("target", "limits")}, False),
    ({"violated": ("clearance",), "clearance": 0.5e-3, "clearance_bound": 0.4e-3}, True),
    ({"violated": ("clearance",), "clearance": 0.7e-3, "clearance_bound": 0.4e-3}, False),
])
def test_fails_beyond_bounds(numbers, expected):
    plan = InsertionPlan(0.0, 0.1, "left", 0.05)
    assert verify.fails_beyond_bounds(_ctx(), _verdict(False, plan, **numbers)) is expected


def test_fails_beyond_bounds_ignores_the_clearance_without_obstacles():
    plan = InsertionPlan(0.0, 0.1, "left", 0.05)
    verdict = _verdict(False, plan, **CLEARANCE_BEYOND)
    assert verify.fails_beyond_bounds(_ctx(), verdict)
    assert not verify.fails_beyond_bounds(_ctx(obstacles=()), verdict)  # tip 1.07 - 0.43 mm
