"""The order of the bevels' verifications and the rule that spares a climb (issue 13).

``verify.verify_bevels`` verifies every bevel's candidate up to the trusted level first, then
lets a plan not feasible there climb the ladder only if no bevel has a feasible plan as short
as it. The climbs are replaced by a table here (what a level says of a plan), so the test is
about the order and the rule alone; the climb itself is :func:`verify.verify_plan`'s (tested
with the tissue simulation in ``test_plans_hold.py``).
"""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from needle_planner.core import fidelity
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


def _ctx():
    limits = SimpleNamespace(d_max=0.1)
    return SimpleNamespace(problem=SimpleNamespace(limits=limits), deadline=math.inf,
                           simulations=1, elapsed=lambda: 0.0)


def _run(table, monkeypatch, order=("left", "right")):
    """verify_bevels with ``_climb`` answering from ``table[(bevel, first level)]``.

    ``table`` maps to ``(feasible, d)``: the verdict of the climb starting at that level.
    Returns the verdicts and the climbs asked, ``(bevel, first, last, plan depth)``.
    """
    calls = []

    def climb(ctx, verification, plan, first, last, trusted, method, seed, run_s):
        calls.append((plan.bevel, first, last, plan.d))
        feasible, d = table[(plan.bevel, first)]
        level = fidelity.ladder_level(last if not feasible else max(first, trusted)).name
        summary = BevelSummary(plan.bevel, replace(plan, depth=d), feasible, 0.0, 1.0,
                               () if feasible else ("target",), np.zeros((1, 2)), np.zeros(1),
                               verified_fidelity=level)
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
