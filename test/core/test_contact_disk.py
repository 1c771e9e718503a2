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

from bench.bench_disk_near_field import block, near_field
from needle_planner.core import fidelity
from needle_planner.core.contact_disk import (
    DISK_ANGLES,
    DISK_OFFSETS,
    DISK_RINGS,
    DISK_WEIGHTS,
    disk_rule_for_mesh,
    rings_for_element_size,
    uniform_disk_rule,
)
from needle_planner.core.mesh import build_mesh, element_signed_areas
from needle_planner.core.scene import default_scene_path, load_scene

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


def test_rule_refines_with_the_elements_and_keeps_the_shipped_one_down_to_half_the_radius():
    assert rings_for_element_size(6e-4, 1.2e-3) == DISK_RINGS
    assert rings_for_element_size(6e-4, 3.0e-4) == DISK_RINGS  # ring spacing = h / 2
    assert rings_for_element_size(6e-4, 2.9e-4) == 5
    assert rings_for_element_size(6e-4, 1.5e-4) == 8
    assert rings_for_element_size(0.0, 1e-5) == DISK_RINGS  # no disk: nothing to resolve
    off, w = disk_rule_for_mesh(6e-4, np.full(10, 0.5 * 1.5e-4 ** 2))
    assert off.shape == (8 * 24, 2) and w.sum() == pytest.approx(1.0, abs=1e-14)
    off, w = disk_rule_for_mesh(6e-4, np.full(10, 0.5 * 6e-4 ** 2))
    assert off is DISK_OFFSETS and w is DISK_WEIGHTS


@pytest.mark.parametrize("level", ["reference", "refined"])
def test_shipped_levels_keep_the_shipped_rule(level):
    """Up to the refined check the default scene's models spread forces as before."""
    lv = fidelity.refined_level(1) if level == "refined" else fidelity.get_level(level)
    mesh = build_mesh(fidelity.scene_at_level(load_scene(default_scene_path()), lv))
    areas = element_signed_areas(mesh.nodes, mesh.elements)[~mesh.rigid_elements]
    off, w = disk_rule_for_mesh(6e-4, areas)
    assert off is DISK_OFFSETS and w is DISK_WEIGHTS


def test_near_field_deformation_converges_with_the_refined_rule_not_with_4x12():
    """The smallest det(I + grad u) next to the cut force converges with the mesh.

    A 6 mm block of 10 kPa tissue under the cut force (0.3 N) spread over the disk, at
    h ~ 0.16 and ~ 0.08 mm: the simulator's rule (refined with the mesh: 13 x 39, 25 x 75)
    agrees within 0.01 with a rule of twice its rings (its own error is resolved), and the
    smallest det changes by < 0.03 between the meshes (measured 0.269, 0.248); the shipped
    4 x 12 rule there resolves its own point loads (each ``|grad u| ~ 1 / r``): the same change
    is > 0.3 (measured -0.132, -0.656; ``bench/bench_disk_near_field.py``, 20 mm block: 0.016,
    -0.830, while the refined rule gives 0.301 at 0.16 mm).
    """
    got = []
    for area in (1.25e-8, 3.125e-9):
        sim = block(area, half=0.003)
        rings = round(math.sqrt(len(sim.disk_weights) / 3))
        assert len(sim.disk_weights) == 3 * rings * rings and rings > DISK_RINGS
        model = near_field(sim, sim.disk_offsets, sim.disk_weights)[0][0]
        finer = near_field(sim, *uniform_disk_rule(2 * rings, 6 * rings))[0][0]
        shipped = near_field(sim, DISK_OFFSETS, DISK_WEIGHTS)[0][0]
        assert abs(model - finer) < 0.01
        got.append((model, shipped))
    (model0, shipped0), (model1, shipped1) = got
    assert abs(model1 - model0) < 0.03
    assert abs(shipped1 - shipped0) > 0.3
