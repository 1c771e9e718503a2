"""The simulator contract (core/paths.py): one status table, one plan type."""

from __future__ import annotations

import math

import pytest

from needle_planner.core import insertion_fast
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.paths import STATUS_MESSAGES, InsertionPlan, InsertionStatus


def test_status_codes_round_trip_and_are_dense():
    codes = [status.code for status in InsertionStatus]
    assert codes == list(range(len(InsertionStatus)))
    for status in InsertionStatus:
        assert InsertionStatus.from_code(status.code) is status
        assert status in STATUS_MESSAGES
    with pytest.raises(ValueError):
        InsertionStatus.from_code(len(InsertionStatus))
    with pytest.raises(ValueError):
        InsertionStatus.from_code(-1)


def test_compiled_kernel_codes_match_the_enum():
    assert insertion_fast._COMPLETED == InsertionStatus.COMPLETED.code
    assert insertion_fast._HIT_RIGID == InsertionStatus.HIT_RIGID.code
    assert insertion_fast._HIT_FIXED == InsertionStatus.HIT_FIXED_BOUNDARY.code
    assert insertion_fast._LEFT == InsertionStatus.LEFT_TISSUE.code
    assert insertion_fast._DIVERGED == InsertionStatus.DIVERGED.code


def test_status_is_a_string_enum():
    assert InsertionStatus.COMPLETED == "completed"
    assert str(InsertionStatus.HIT_RIGID) == "hit_rigid"


def test_plan_d_is_depth_and_positional_order_is_the_papers():
    plan = InsertionPlan(0.01, 0.1, "left", 0.05)
    assert (plan.y0, plan.theta, plan.bevel, plan.depth) == (0.01, 0.1, "left", 0.05)
    assert plan.d == plan.depth
    plan.validate()


@pytest.mark.parametrize(
    ("field", "plan"),
    [
        ("y0", InsertionPlan(math.nan, 0.0, "left", 0.01)),
        ("theta", InsertionPlan(0.0, math.inf, "left", 0.01)),
        ("depth", InsertionPlan(0.0, 0.0, "left", -1e-3)),
        ("depth", InsertionPlan(0.0, 0.0, "left", 10**400)),
        ("y0", InsertionPlan(True, 0.0, "left", 0.01)),
    ],
)
def test_plan_validate_names_the_field(field, plan):
    with pytest.raises(InvalidRequestError) as info:
        plan.validate(key_path="request.plan")
    assert info.value.key_path == f"request.plan.{field}"


def test_plan_validate_refuses_unknown_bevel():
    with pytest.raises(InvalidRequestError):
        InsertionPlan(0.0, 0.0, "up", 0.01).validate()
