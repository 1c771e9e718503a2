"""The contact disk (issue 12): a needle force is a uniform load over the needle's radius.

The rule's moments are the disk's, and the compliance of the tissue under the load converges
as the mesh around it is refined; under the 7-point rule used before (a few point loads) it
grows by about the same amount at every halving of the element size, without a limit (in 2D
a point load's own displacement grows like ln(1 / r)).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from insertion_scenes import make_scene, simulator

from needle_planner.core.contact_disk import (
    DISK_ANGLES,
    DISK_OFFSETS,
    DISK_RINGS,
    DISK_WEIGHTS,
    uniform_disk_rule,
)
from needle_planner.core.mesh import build_mesh

#: the rule before session 7: centre 1/4, six points at sqrt(2/3) with 1/8 each
SEVEN_POINT_OFFSETS = np.vstack([[0.0, 0.0]] + [
    [math.sqrt(2.0 / 3.0) * math.cos(a), math.sqrt(2.0 / 3.0) * math.sin(a)]
    for a in np.arange(6) * math.pi / 3.0])
SEVEN_POINT_WEIGHTS = np.array([0.25] + [0.125] * 6)


@pytest.mark.parametrize("rings,angles", [(DISK_RINGS, DISK_ANGLES), (1, 6), (16, 32)])
def test_rule_has_the_moments_of_the_uniform_disk(rings, angles) -> None:
    off, w = uniform_disk_rule(rings, angles)
    assert off.shape == (rings * angles, 2) and w.shape == (rings * angles,)
    assert w.sum() == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(w @ off, 0.0, atol=1e-15)  # centred
    # second moments of the unit disk / pi: <y^2> = <z^2> = 1/4, <y z> = 0
    np.testing.assert_allclose(w @ (off[:, 0] ** 2), 0.25, rtol=1e-12)
    np.testing.assert_allclose(w @ (off[:, 1] ** 2), 0.25, rtol=1e-12)
    np.testing.assert_allclose(w @ (off[:, 0] * off[:, 1]), 0.0, atol=1e-15)
    # rings in the middle of equal-area annuli, all inside the disk
    radii = np.unique(np.round(np.hypot(*off.T), 12))
    np.testing.assert_allclose(radii ** 2, (np.arange(rings) + 0.5) / rings, rtol=1e-10)


def test_shipped_rule_is_the_documented_one() -> None:
    off, w = uniform_disk_rule()
    np.testing.assert_array_equal(off, DISK_OFFSETS)
    np.testing.assert_array_equal(w, DISK_WEIGHTS)
    assert len(DISK_WEIGHTS) == 48
    with pytest.raises(ValueError):
        uniform_disk_rule(0, 12)


def _compliances(sim, point, tangent, rule=None) -> float:
    """``t . C t`` [m/N] of the needle's spread force at ``point`` (optionally another rule)."""
    if rule is not None:
        sim.kernel_mesh = sim.kernel_mesh._replace(disk_offsets=rule[0], disk_weights=rule[1])
    return float(tangent @ sim.point_compliance(point) @ tangent)


def test_tip_compliance_converges_under_the_uniform_load() -> None:
    """Refining a zone around the point: the changes shrink (they do not with 7 points).

    Measured (CST, zone areas 3.5e-7 m^2 / 4^k, k = 0..4): uniform load 1.792 / 1.897 /
    1.939 / 1.956 / 1.965 mm/N, increments 0.105 / 0.042 / 0.017 / 0.009 (ratio 0.4-0.5);
    7 points 1.792 / 1.909 / 1.967 / 2.032 / 2.080, increments 0.117 / 0.058 / 0.065 / 0.048
    (they stay: the ln 2 * sum w^2 term of Kelvin's solution).
    """
    scene = make_scene()
    point = np.array([0.002, 0.03])
    tangent = np.array([0.0, 1.0])
    zone = shapely.Point(*point).buffer(2.5e-3)
    uniform, seven = [], []
    for k in range(4):
        mesh = build_mesh(scene, zones=[(zone, 3.5e-7 / 4 ** k)])
        sim = simulator(scene, mesh=mesh)
        uniform.append(_compliances(sim, point, tangent))
        seven.append(_compliances(sim, point, tangent,
                                  (SEVEN_POINT_OFFSETS, SEVEN_POINT_WEIGHTS)))
    du = np.diff(uniform)
    d7 = np.diff(seven)
    assert np.all(du > 0) and np.all(d7 > 0)  # a finer mesh is softer
    assert du[1] < 0.6 * du[0] and du[2] < 0.6 * du[1], uniform
    # the point loads' increments do not shrink: the test can tell the rules apart
    assert d7[2] > 0.8 * d7[1], seven
    assert seven[-1] - uniform[-1] > 2.0 * (du[2]), (seven, uniform)
