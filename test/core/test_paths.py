"""The simulator contract (core/paths.py): one status table, one plan type."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_planner.core import insertion_fast
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.paths import (
    CUT_INTERVAL_WINDOW,
    STATUS_MESSAGES,
    InsertionPlan,
    InsertionStatus,
    continuous_cut_path,
)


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


def _staircase(n_cuts: int, interval: float = 0.5e-3, cut: float = 0.5e-3):
    # base (s = 0), entry at depth 2 mm (s = 2 mm), then one vertex per cut, cut k at depth
    # 2 mm + k interval, vertices cut apart along z
    z = [0.0, 0.0] + [cut * k for k in range(1, n_cuts + 1)]
    path = np.column_stack([np.zeros(len(z)), z])
    s = np.array([0.0, 2e-3] + [2e-3 + interval * k for k in range(1, n_cuts + 1)])
    return path, s


def test_continuous_cut_pairs_each_vertex_with_the_next_cut_and_ends_between_cuts():
    path, s = _staircase(6)
    depth = s[-1] + 0.3 * 0.5e-3  # 30 % of an interval past the last cut
    out_p, out_s = continuous_cut_path(path, s, 1, depth)
    # the base and the entry keep their depths; vertex k is reached at cut k + 1
    np.testing.assert_array_equal(out_p[:-1], path[:-1])
    np.testing.assert_array_equal(out_s[:2], s[:2])
    np.testing.assert_array_equal(out_s[2:-1], s[3:])
    # the tip: 30 % of the way from the last-but-one vertex to the last
    np.testing.assert_allclose(out_p[-1], path[-2] + 0.3 * (path[-1] - path[-2]), atol=1e-15)
    assert out_s[-1] == depth
    assert np.all(np.diff(out_s) >= 0.0)


def test_continuous_cut_uses_the_mean_of_the_last_intervals_and_clips():
    path, s = _staircase(8)
    s = s.copy()
    s[-1] += 0.2e-3  # the last interval 0.7 mm, the ones before 0.5 mm
    k = CUT_INTERVAL_WINDOW
    mean = (s[-1] - s[-1 - k]) / k
    depth = s[-1] + 0.25e-3
    out_p, _ = continuous_cut_path(path, s, 1, depth)
    t = 0.25e-3 / mean
    np.testing.assert_allclose(out_p[-1], path[-2] + t * (path[-1] - path[-2]), atol=1e-15)
    # a depth a whole interval past the last cut: the channel end (the next cut is due)
    far, _ = continuous_cut_path(path, s, 1, s[-1] + 2.0 * mean)
    np.testing.assert_array_equal(far[-1], path[-1])
    # the run ended at its last cut: the tip is the vertex before it (no zero-length segment)
    at, at_s = continuous_cut_path(path, s, 1, s[-1])
    np.testing.assert_array_equal(at, path[:-1])
    assert at_s[-1] == s[-1] and at.shape[0] == at_s.shape[0]


def test_continuous_cut_leaves_runs_with_fewer_than_two_cuts():
    for n in (0, 1):
        path, s = _staircase(n)
        out_p, out_s = continuous_cut_path(path, s, 1, s[-1] + 1e-4)
        np.testing.assert_array_equal(out_p, path)
        np.testing.assert_array_equal(out_s, s)
    path, s = _staircase(3)
    out_p, _ = continuous_cut_path(path, s, -1, s[-1] + 1e-4)  # never entered
    np.testing.assert_array_equal(out_p, path)


def test_continuous_cut_keeps_the_point_where_a_run_stopped():
    # a run that stopped: the vertices paired alike, the stop point kept at its own depth
    path, s = _staircase(6)
    stop_p, stop_s = continuous_cut_path(path, s, 1, None)
    np.testing.assert_array_equal(stop_p, path)
    np.testing.assert_array_equal(stop_s[:2], s[:2])
    np.testing.assert_array_equal(stop_s[2:-1], s[3:])
    assert stop_s[-1] == s[-1] and stop_s.shape == s.shape
