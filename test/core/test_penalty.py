"""The planning objective: clearance, implied depth, violation integral, penalty f̂."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_planner.core.penalty import (
    ObstacleSet,
    path_first_within,
    path_point_nearest,
    paths_nearest,
    penalty_objective,
    refine_path,
    signed_clearance,
    truncate_path,
    violation_integral,
)

A = 0.01  # half side of the square obstacle [m]
SQUARE = np.array([[-A, -A], [A, -A], [A, A], [-A, A]])


def straight(z0: float, z1: float, y: float = 0.0, n: int = 2) -> tuple[np.ndarray, np.ndarray]:
    z = np.linspace(z0, z1, n)
    return np.stack([np.full(n, y), z], axis=1), z - z0


def test_signed_clearance_known_values_and_twins_agree() -> None:
    tri = np.array([[0.03, 0.0], [0.05, 0.0], [0.04, 0.02]])
    obs = ObstacleSet([SQUARE, tri])
    pts = np.array([[0.0, 0.0], [0.0, 0.004], [0.02, 0.0], [0.0, 0.013], [0.04, 0.005]])
    c = signed_clearance(pts, [SQUARE, tri])
    assert c[0] == pytest.approx(-A, abs=1e-15)  # centre: a half side inside
    assert c[1] == pytest.approx(-(A - 0.004), abs=1e-15)
    assert c[2] == pytest.approx(0.01, abs=1e-15)  # between the two: 10 mm from each
    assert c[3] == pytest.approx(0.003, abs=1e-15)
    assert c[4] < 0.0  # inside the triangle
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.03, 0.07, size=(2000, 2))
    ref = obs.signed_clearance(cloud)
    np.testing.assert_allclose(obs.signed_clearance_numpy(cloud), ref, atol=1e-14)
    np.testing.assert_allclose(obs.signed_clearance_fast(cloud), ref, atol=1e-14)
    assert np.all(np.isinf(signed_clearance(cloud[:5], [])))


@pytest.mark.parametrize("use_numba", [True, False])
def test_violation_integral_of_a_straight_path_through_a_square(use_numba: bool) -> None:
    """Along y = 0 the integrand is the tent a + eps - |z|: the integral is (a + eps)^2."""
    eps = 0.002
    path, s = straight(-0.05, 0.05)
    obs = ObstacleSet([SQUARE])
    # samples every 0.1 mm hit the tent's kinks (z = 0, ±(a + eps)): trapezoid rule is exact
    v, cmin = violation_integral(path, s, obs, eps, max_step=1e-4, use_numba=use_numba)
    assert v == pytest.approx((A + eps) ** 2, rel=1e-9)
    assert cmin == pytest.approx(-A, abs=1e-12)
    # off the kinks the trapezoid rule converges at second order
    errs, steps = [], []
    for n in (37, 73, 145, 289):
        step = 0.1 / n
        v, _ = violation_integral(path, s, obs, eps, max_step=step, use_numba=use_numba)
        errs.append(abs(v - (A + eps) ** 2))
        steps.append(step)
    slope = np.polyfit(np.log(steps), np.log(errs), 1)[0]
    assert slope == pytest.approx(2.0, abs=0.15)
    # a path offset by y = a/2 is inside over |z| < a: tent clipped at depth a/2 ...
    path2, s2 = straight(-0.05, 0.05, y=A / 2)
    v2, cmin2 = violation_integral(path2, s2, obs, 0.0, max_step=1e-5, use_numba=use_numba)
    # integrand min(a - |z|, a/2) on |z| < a: area = 2 * (a/2 * a/2 + 0.5 * (a/2)^2)
    assert v2 == pytest.approx(2 * ((A / 2) ** 2 + 0.5 * (A / 2) ** 2), rel=1e-6)
    assert cmin2 == pytest.approx(-A / 2, abs=1e-12)
    # ... and truncating at depth d integrates only the part before it
    v3, _ = violation_integral(path, s, obs, eps, max_step=1e-4, depth=0.05, use_numba=use_numba)
    assert v3 == pytest.approx(0.5 * (A + eps) ** 2, rel=1e-9)


def test_nearest_point_is_on_segments() -> None:
    path = np.array([[0.0, 0.0], [0.0, 0.01], [0.01, 0.02]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    near = path_point_nearest(path, s, np.array([0.003, 0.004]))
    assert near.index == 0 and near.fraction == pytest.approx(0.4)
    assert near.d == pytest.approx(0.004)
    assert near.distance == pytest.approx(0.003)
    np.testing.assert_allclose(near.point, [0.0, 0.004])
    near = path_point_nearest(path, s, np.array([0.01, 0.01]))
    assert near.index == 1
    assert near.d == pytest.approx(0.01 + 0.5 * math.sqrt(2) * 0.01)
    assert near.distance == pytest.approx(math.sqrt(2) * 0.005)


def test_first_point_within_a_disk() -> None:
    path, s = straight(0.0, 0.1)
    h, r = 0.0006, 0.001
    hit = path_first_within(path, s, np.array([h, 0.05]), r)
    assert hit is not None
    assert hit[0] == pytest.approx(0.05 - math.sqrt(r * r - h * h), rel=1e-12)
    assert path_first_within(path, s, np.array([0.002, 0.05]), r) is None
    assert path_first_within(path, s, np.array([0.0, 0.0005]), r)[0] == 0.0


def test_nearest_and_first_within_agree_with_dense_sampling() -> None:
    """The compiled segment rules against points sampled every 1e-4 of each segment."""
    rng = np.random.default_rng(5)
    u = np.linspace(0.0, 1.0, 10001)
    for _ in range(40):
        n = int(rng.integers(2, 12))
        path = np.cumsum(rng.normal(size=(n, 2)) * 1e-3, axis=0)
        path[int(rng.integers(1, n))] = path[int(rng.integers(0, n))]  # a zero-length step
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        dense = np.concatenate([path[i] + u[:, None] * (path[i + 1] - path[i])
                                for i in range(n - 1)])
        ds = np.concatenate([s[i] + u * (s[i + 1] - s[i]) for i in range(n - 1)])
        t = rng.normal(size=2) * 2e-3
        step = float(np.diff(s).max()) * 1e-4  # the densest sampling's spacing [m]
        dist = np.hypot(*(dense - t).T)
        near = path_point_nearest(path, s, t)
        assert near.distance <= dist.min() + 1e-15
        assert near.distance == pytest.approx(dist.min(), abs=step)
        assert near.distance == pytest.approx(np.hypot(*(near.point - t)), rel=1e-12)
        r = float(rng.uniform(0.2, 1.5) * dist.min())
        hit = path_first_within(path, s, t, r)
        inside = np.flatnonzero(dist <= r)
        if inside.size == 0:
            assert hit is None
            continue
        assert hit is not None
        assert np.hypot(*(hit[1] - t)) == pytest.approx(r, rel=1e-9) or hit[0] == 0.0
        assert ds[inside[0]] - step <= hit[0] <= ds[inside[0]] + 1e-12
    # NaN (a diverged path): the first NaN distance, as numpy's argmin
    path = np.array([[0.0, 0.0], [0.0, 0.01], [np.nan, 0.02], [0.0, 0.03]])
    near = path_point_nearest(path, np.array([0.0, 0.01, 0.02, 0.03]), np.array([0.0, 0.03]))
    assert near.index == 1 and math.isnan(near.distance)


def test_truncate_and_refine_keep_the_polyline() -> None:
    path = np.array([[0.0, 0.0], [0.0, 0.01], [0.01, 0.02]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    tp, ts = truncate_path(path, s, 0.012)
    assert ts[-1] == pytest.approx(0.012)
    np.testing.assert_allclose(tp[-1], [0.002 / math.sqrt(2), 0.01 + 0.002 / math.sqrt(2)])
    rp, rs = refine_path(path, s, 1e-3)
    assert np.max(np.diff(rs)) <= 1e-3 + 1e-15
    np.testing.assert_allclose(np.diff(rs), np.hypot(*np.diff(rp, axis=0).T), atol=1e-15)
    assert all(any(np.allclose(p, q) for q in rp) for p in path)


def test_penalty_objective_by_hand() -> None:
    """Straight path at y = 0 through the square; target 3 mm to the side at z = 0.03."""
    eps_t, eps_o, mu = 1e-3, 2e-3, 50.0
    path, s = straight(-0.05, 0.05)
    target = np.array([0.003, 0.03])
    val = penalty_objective(path, s, target, [SQUARE], eps_t, eps_o, mu, max_step=1e-4)
    assert val.d == pytest.approx(0.08)
    assert val.tip_error == pytest.approx(0.003)
    assert val.violation == pytest.approx((A + eps_o) ** 2, rel=1e-9)
    expected = 0.08 + mu * (0.003 - eps_t) ** 2 + mu * ((A + eps_o) ** 2) ** 2
    assert val.f == pytest.approx(expected, rel=1e-12)
    # the same objective in millimetres: every length divided by 1e-3
    mm = penalty_objective(path, s, target, [SQUARE], eps_t, eps_o, mu, 1e-4, length_unit=1e-3)
    assert mm.f == pytest.approx(80.0 + mu * 2.0**2 + mu * (12.0**2) ** 2, rel=1e-9)
    # a target within eps_t and no obstacles leaves f = d
    free = penalty_objective(path, s, np.array([0.0005, 0.03]), [], eps_t, eps_o, mu)
    assert free.f == pytest.approx(0.08) and math.isinf(free.min_clearance)


def _arc(y0: float, theta: float, kappa: float, length: float, n: int):
    """A circular-arc polyline from (y0, -0.03) heading ``theta`` with curvature ``kappa``."""
    s = np.linspace(0.0, length, n)
    phi = theta + kappa * s
    dy = np.concatenate([[0.0], np.cumsum(np.sin(phi[:-1]) * np.diff(s))])
    dz = np.concatenate([[0.0], np.cumsum(np.cos(phi[:-1]) * np.diff(s))])
    return np.stack([y0 + dy, -0.03 + dz], axis=1), s


def test_clearance_at_least_gives_the_verdict_of_the_minimum_clearance() -> None:
    """``clearance_at_least(..., accept)`` is ``accept`` of violation_integral's clearance.

    For non-decreasing predicates: thresholds on either side of the clearance (to 1e-15 m and
    exactly at it), the planner's ``min(c, 1) - eps_o - margin >= 0``; paths clear of,
    grazing and through the obstacles (a thin wall too).
    """
    from needle_planner.core.penalty import clearance_at_least

    wall = np.array([[0.012, -0.002], [0.0122, -0.002], [0.0122, 0.002], [0.012, 0.002]])
    tri = np.array([[-0.02, 0.01], [-0.012, 0.012], [-0.016, 0.02]])
    obs = ObstacleSet([SQUARE, wall, tri])
    rng = np.random.default_rng(7)
    shortcut: list[bool] = []
    fallback: list[bool] = []
    n_cases = 0
    for _ in range(300):
        path, s = _arc(rng.uniform(-0.025, 0.025), rng.uniform(-0.4, 0.4),
                       rng.uniform(-20.0, 20.0), 0.07, int(rng.integers(2, 120)))
        depth = float(rng.uniform(0.0, 0.08))
        step = float(rng.choice([1e-3, 2.5e-4]))
        eps = float(rng.choice([0.0, 5e-4, 1e-3]))
        _, cmin = violation_integral(path, s, obs, eps, step, depth=depth)
        margin = max(0.02 * eps, 1e-5)
        other = float(rng.uniform(-0.01, 0.02))
        accepts = [lambda c, t=cmin: c >= t, lambda c, t=cmin: c > t,
                   lambda c, t=cmin: c >= t - 1e-15, lambda c, t=cmin: c >= t + 1e-15,
                   lambda c, e=eps, m=margin: min(c, 1.0) - e - m >= 0,
                   lambda c, t=other: c >= t]
        for accept in accepts:
            n_cases += 1
            got = clearance_at_least(path, s, obs, eps, step, depth, accept)
            assert got == bool(accept(cmin))
        # the planner's predicate is mostly decided without shapely; a threshold at the
        # clearance itself needs the exact clearance whenever the samples accept it
        for accept, counts in ((accepts[4], shortcut), (accepts[0], fallback)):
            calls = []
            exact = obs.polyline_clearance
            obs.polyline_clearance = lambda p, calls=calls, exact=exact: (
                calls.append(1) or exact(p))
            try:
                clearance_at_least(path, s, obs, eps, step, depth, accept)
            finally:
                del obs.polyline_clearance
            counts.append(bool(calls))
    assert n_cases == 1800
    assert shortcut.count(False) > 250 and fallback.count(True) > 50
    assert clearance_at_least(*straight(-0.03, 0.03, y=0.05), ObstacleSet([]), 1e-3, 1e-3,
                              0.06, lambda c: c == math.inf)
    # paths with a NaN point: the same verdict, or None where the minimum is NaN
    for k in (0, 1, 4):
        bad, s_bad = straight(-0.03, 0.03, y=0.05, n=5)
        bad[k] = np.nan
        cmin = violation_integral(bad, s_bad, obs, 1e-3, 1e-3, depth=0.06)[1]
        want = None if math.isnan(cmin) else bool(cmin >= 0.0)
        assert clearance_at_least(bad, s_bad, obs, 1e-3, 1e-3, 0.06, lambda c: c >= 0.0) is want


def test_polyline_edge_distance_is_the_exact_distance_outside_the_obstacles() -> None:
    """The compiled segment distance is shapely's to round-off (the bound allows 1e-9 m).

    It is 0 for a path through an obstacle.
    """
    from needle_planner.core.penalty import _polyline_edge_distance

    obs = ObstacleSet([SQUARE])
    rng = np.random.default_rng(3)
    for _ in range(200):
        path, s = _arc(rng.uniform(-0.03, 0.03), rng.uniform(-0.4, 0.4),
                       rng.uniform(-30.0, 30.0), 0.07, int(rng.integers(1, 60)))
        got = _polyline_edge_distance(np.ascontiguousarray(path), obs._a, obs._b)
        exact = obs.polyline_clearance(path)
        if exact > 0.0:
            assert abs(got - exact) <= 1e-15
        else:
            assert got <= 1e-15


def test_paths_nearest_is_the_single_path_rule_on_every_row() -> None:
    """The seeding grid's batch nearest points = ``path_point_nearest`` row by row."""
    rng = np.random.default_rng(8)
    pts = np.cumsum(rng.normal(size=(30, 25, 2)) * 1e-3, axis=1)
    pts[:, -4:] = pts[:, -5:-4]  # the batch's padding: the last point repeated
    ss = np.concatenate([np.zeros((30, 1)), np.cumsum(
        np.hypot(*np.moveaxis(np.diff(pts, axis=1), -1, 0)), axis=1)], axis=1)
    t = np.array([0.5e-3, 2e-3])
    err, d = paths_nearest(pts, ss, t)
    for r in range(30):
        near = path_point_nearest(pts[r], ss[r], t)
        assert err[r] == near.distance and d[r] == near.d
