"""Richardson arithmetic (core/richardson.py) against analytic sequences x_h = L + C h^p."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.richardson import (
    distance,
    error_estimate,
    extrapolate,
    observed_order,
    richardson,
)


def _sequence(limit, coeff, order, h0=0.1, ratio=2.0, n=3):
    return [limit + coeff * (h0 / ratio ** k) ** order for k in range(n)]


@pytest.mark.parametrize("order", [0.5, 1.0, 2.0, 3.7])
@pytest.mark.parametrize("ratio", [2.0, 1.5, 3.0])
def test_scalar_sequence_exact(order, ratio):
    limit, coeff = 0.0123, -4.2
    xc, xm, xf = _sequence(limit, coeff, order, ratio=ratio)
    p = observed_order(xc, xm, xf, ratio)
    assert p == pytest.approx(order, rel=1e-9)
    assert extrapolate(xm, xf, p, ratio) == pytest.approx(limit, abs=1e-12)
    assert error_estimate(xm, xf, p, ratio) == pytest.approx(abs(xf - limit), rel=1e-9)


def test_point_arrays_exact():
    limit = np.array([[0.0, 0.01], [0.02, 0.011], [0.04, 0.013]])
    coeff = np.array([[0.0, 1.0], [0.3, 2.0], [0.5, 4.0]])
    xs = [limit + coeff * (0.05 / 2 ** k) ** 2 for k in range(3)]
    est = richardson(*xs)
    assert est.trusted
    assert est.order == pytest.approx(2.0, rel=1e-9)
    np.testing.assert_allclose(est.limit, limit, atol=1e-13)
    assert est.error_fine == pytest.approx(distance(xs[2], limit), rel=1e-9)
    # the largest pointwise difference of the last pair
    assert est.differences[1] == pytest.approx(
        np.max(np.linalg.norm(xs[2] - xs[1], axis=1)), rel=1e-12)


def test_distance_of_scalars_points_and_paths():
    assert distance(0.3, 0.1) == pytest.approx(0.2)
    assert distance(np.array([3.0, 4.0]), np.zeros(2)) == pytest.approx(5.0)
    a = np.zeros((3, 2))
    b = np.array([[0.0, 1.0], [3.0, 4.0], [1.0, 0.0]])
    assert distance(a, b) == pytest.approx(5.0)
    assert math.isnan(distance(np.array([np.nan, 0.0]), np.zeros(2)))


def test_non_monotone_differences_give_nan_and_fallback():
    # the second difference is larger than the first: not in the asymptotic range
    p = observed_order(1.0, 1.1, 1.4)
    assert math.isnan(p)
    assert extrapolate(1.1, 1.4, p) == 1.4
    assert error_estimate(1.1, 1.4, p) == pytest.approx(0.3)
    # oscillation about the limit (sign change) is not in the asymptotic range either
    assert math.isnan(observed_order(1.0, 0.5, 0.75))
    est = richardson(1.0, 0.5, 0.75)
    assert not est.trusted and est.limit == 0.75 and est.error_fine == pytest.approx(0.25)


def test_equal_and_converged_values():
    assert math.isnan(observed_order(2.0, 2.0, 2.0))
    assert observed_order(1.0, 2.0, 2.0) == math.inf
    assert extrapolate(2.0, 2.0, math.inf) == 2.0
    assert error_estimate(1.0, 2.0, math.inf) == 0.0
    assert math.isnan(observed_order(1.0, np.nan, 2.0))


def test_fallback_is_conservative_for_first_order_and_above():
    # at ratio 2, the last change bounds the true error of every order >= 1
    for order in (1.0, 1.5, 2.0, 4.0):
        xc, xm, xf = _sequence(1.0, 3.0, order)
        true_error = abs(xf - 1.0)
        assert error_estimate(xm, xf, math.nan) >= true_error * (1 - 1e-12)


def test_bad_input_named():
    with pytest.raises(NeedlePlannerError, match="ratio"):
        observed_order(1.0, 2.0, 2.5, ratio=1.0)
    with pytest.raises(NeedlePlannerError, match="x_fine"):
        observed_order(np.zeros(2), np.zeros(2), np.zeros(3))
    with pytest.raises(NeedlePlannerError, match="x_coarse"):
        extrapolate("a", 1.0, 2.0)
