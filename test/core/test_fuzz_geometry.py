"""Property-based tests of ``geometry.normalize_polygon`` (issue 8: bad input never crashes).

Whatever is passed, ``normalize_polygon`` either returns a counter-clockwise, simple,
finite ``(k, 2)`` float64 polygon made of the input's own vertices, or raises the error class
it was given (a :class:`NeedlePlannerError`) naming the key path. Hostile sizes must be
refused or handled in bounded time and memory.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import event, given, note
from hypothesis import strategies as st
from strategies import BIG_INT, any_polygon, degenerate_polygon, star_polygon, transformed_polygon

from needle_planner.core.errors import InvalidRequestError, InvalidSceneError, NeedlePlannerError
from needle_planner.core.geometry import normalize_polygon, polygon_signed_area

KEY = "fuzz.polygon"


def _check_normalized(out: np.ndarray, raw) -> None:
    """Invariants of an accepted polygon."""
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    assert out.ndim == 2 and out.shape[1] == 2 and out.shape[0] >= 3
    assert np.all(np.isfinite(out))
    assert polygon_signed_area(out) > 0.0  # CCW with y first
    assert shapely.LinearRing(out).is_simple
    assert not np.any(np.all(out == np.roll(out, -1, axis=0), axis=1))  # no repeated vertex
    src = {tuple(v) for v in np.asarray(raw, dtype=np.float64)}
    assert all(tuple(v) in src for v in out)  # made of the input's vertices only


@given(any_polygon(), st.sampled_from([InvalidSceneError, InvalidRequestError]))
def test_normalize_polygon_returns_valid_polygon_or_documented_error(raw, error):
    try:
        out = normalize_polygon(raw, KEY, error=error)
    except NeedlePlannerError as exc:
        event("refused")
        assert type(exc) is error
        assert exc.key_path == KEY and str(exc).startswith(KEY + ":")
        return
    event("accepted")
    _check_normalized(out, raw)


@given(transformed_polygon())
def test_orientation_duplicates_and_closure_are_normalized_not_refused(raw):
    out = normalize_polygon(raw.tolist(), KEY)
    _check_normalized(out, raw)
    # same polygon as the plain CCW one: same area as shapely's, normalizing is idempotent
    area = shapely.Polygon(raw).area
    assert polygon_signed_area(out) == pytest.approx(area, rel=1e-9)
    again = normalize_polygon(out, KEY)
    np.testing.assert_array_equal(again, out)
    # the reversed input gives the same vertex cycle
    rev = normalize_polygon(raw[::-1].tolist(), KEY)
    assert {tuple(v) for v in rev} == {tuple(v) for v in out}


@given(degenerate_polygon())
def test_degenerate_polygons_are_refused_naming_the_key(kind_raw):
    kind, raw = kind_raw
    note(f"kind={kind}")
    with pytest.raises(InvalidSceneError) as info:
        normalize_polygon(raw, KEY)
    assert info.value.key_path == KEY


@given(star_polygon(), st.integers(0, 11), st.sampled_from([math.nan, math.inf, -math.inf]))
def test_one_non_finite_coordinate_is_refused(poly, i, bad):
    raw = poly.tolist()
    raw[i % len(raw)][i % 2] = bad
    with pytest.raises(InvalidSceneError, match="finite"):
        normalize_polygon(raw, KEY)


@pytest.mark.parametrize("coord", [1e300, 1e200, 1.7e308])
def test_huge_coordinates_give_a_documented_answer(coord):
    # a right triangle whose area overflows float64: refused (or kept) but never a crash/NaN
    raw = [[0.0, 0.0], [coord, 0.0], [0.0, coord]]
    try:
        out = normalize_polygon(raw, KEY)
    except InvalidSceneError as exc:
        assert exc.key_path == KEY
    else:
        _check_normalized(out, raw)


def test_integer_too_large_for_a_float_is_a_documented_error():
    # fuzz finding (fixed): OverflowError escaped np.array(points, float64)
    with pytest.raises(InvalidSceneError):
        normalize_polygon([[BIG_INT, 0], [1, 0], [0, 1]], KEY)


def _circle(n: int) -> np.ndarray:
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.column_stack([np.sin(-t), np.cos(-t)])  # CCW in (y, z)


def test_million_vertex_polygon_is_refused_or_handled_in_bounded_time():
    # fuzz finding (fixed): a k x k collinearity array made 1e6 vertices a 7.3 TiB MemoryError
    raw = _circle(10**6)
    try:
        out = normalize_polygon(raw, KEY)
    except NeedlePlannerError as exc:
        assert exc.key_path == KEY
    else:
        _check_normalized(out, raw)
