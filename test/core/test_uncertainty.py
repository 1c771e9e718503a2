"""Success probability under uncertainty (in-process): closed forms, reproducibility, blocks."""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import pytest
from scipy.stats import lognorm, truncnorm
from test_uncertainty_scenes import (
    PLAN,
    Z0,
    angle_noise_probability,
    box_scene,
    location_noise_probability,
    nominal_tip,
    scene_dict,
)

from needle_planner.analysis import sampling, uncertainty
from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError, InvalidSceneError
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import PlanStatus
from needle_planner.core.scene import scene_from_dict, scene_to_dict

THETA_NOISE = {"entry": {"theta": {"distribution": "normal", "std": 0.015}}}


def plan() -> InsertionPlan:
    return InsertionPlan(*PLAN)


@pytest.mark.parametrize("curvature", [0.0, 10.0])
@pytest.mark.parametrize("method,n", [("monte_carlo", 4000), ("sobol", 4096)])
def test_angle_noise_matches_the_closed_form(curvature: float, method: str, n: int) -> None:
    scene = box_scene(curvature, THETA_NOISE)
    r = float(np.hypot(*(nominal_tip(curvature) - np.array([PLAN[0], Z0]))))
    if curvature == 0.0:
        assert r == pytest.approx(PLAN[3], rel=1e-12)  # straight: the chord is the depth
    exact = angle_noise_probability(r, 1.0e-3, 0.015)
    assert 0.6 < exact < 0.9  # a case that can fail either way
    est = uncertainty.estimate_success(scene, plan(), samples=n, seed=7, method=method,
                                       fidelity_name="kinematic", confidence=0.99)
    assert est.status is uncertainty.EstimateStatus.COMPLETED
    assert est.samples == n and est.errors == 0
    lo, hi = est.interval
    assert lo <= exact <= hi, (est.probability, exact, est.interval)
    # every sample: the tip error is the chord of the rotation, 2 r |sin(dtheta / 2)|
    dtheta = est.values[:, 0]
    np.testing.assert_allclose(est.tip_errors, 2 * r * np.abs(np.sin(0.5 * dtheta)),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(est.success, est.tip_errors <= 1.0e-3)
    if method == "sobol":  # quasi-Monte Carlo is far closer than the binomial interval
        assert abs(est.probability - exact) < 0.25 * (hi - lo)


def test_location_noise_matches_the_closed_form() -> None:
    scene = box_scene(10.0, {"entry": {"y0": {"distribution": "normal", "std": 8.0e-4}}})
    exact = location_noise_probability(1.0e-3, 8.0e-4)
    est = uncertainty.estimate_success(scene, plan(), samples=3000, seed=3,
                                       fidelity_name="kinematic", confidence=0.99)
    assert est.interval[0] <= exact <= est.interval[1]
    np.testing.assert_allclose(est.tip_errors, np.abs(est.values[:, 0]), atol=1e-12)


def test_same_seed_same_samples_for_any_batching() -> None:
    scene = box_scene(10.0, THETA_NOISE)
    a = uncertainty.estimate_success(scene, plan(), samples=100, seed=11,
                                     fidelity_name="kinematic", batch_size=7)
    b = uncertainty.estimate_success(scene, plan(), samples=100, seed=11,
                                     fidelity_name="kinematic", batch_size=100)
    c = uncertainty.estimate_success(scene, plan(), samples=100, seed=12,
                                     fidelity_name="kinematic")
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.tips, b.tips)
    assert a.probability == b.probability
    assert not np.array_equal(a.values, c.values)
    # sample i is the i-th child of SeedSequence(seed): the first 10 of 100 are the 10 of 10
    d = uncertainty.estimate_success(scene, plan(), samples=10, seed=11,
                                     fidelity_name="kinematic")
    np.testing.assert_array_equal(d.values, a.values[:10])


def test_absent_block_is_deterministic_zero_or_one() -> None:
    hit = box_scene(10.0)
    assert hit.uncertainty is None
    est = uncertainty.estimate_success(hit, plan(), samples=500, fidelity_name="kinematic")
    assert est.status is uncertainty.EstimateStatus.DETERMINISTIC
    assert (est.probability, est.samples, est.interval) == (1.0, 1, (1.0, 1.0))
    assert est.tip_errors[0] < 1e-12
    miss = box_scene(10.0, target=nominal_tip(10.0) + [0.0, 2.0e-3])
    est = uncertainty.estimate_success(miss, plan(), samples=500, fidelity_name="kinematic")
    assert (est.probability, est.interval) == (0.0, (0.0, 0.0))
    assert est.tip_errors[0] == pytest.approx(2.0e-3, rel=1e-9)
    # a block whose spreads are all zero is deterministic too
    zero = box_scene(10.0, {"entry": {"theta": {"distribution": "normal", "std": 0.0}}})
    assert uncertainty.estimate_success(zero, plan(), fidelity_name="kinematic").samples == 1


def test_clearance_counts_as_failure() -> None:
    tip = nominal_tip(10.0)
    # a wall 1.5 mm to the right of the tip, the clearance asked is 1 mm
    wall = [[tip[0] + 1.5e-3, tip[1] - 0.01], [tip[0] + 5e-3, tip[1] - 0.01],
            [tip[0] + 5e-3, tip[1] + 0.01], [tip[0] + 1.5e-3, tip[1] + 0.01]]
    scene = box_scene(10.0, {"entry": {"y0": {"distribution": "normal", "std": 1.0e-3}}},
                      obstacles=[wall], eps_t=5.0e-3, eps_o=1.0e-3)
    est = uncertainty.estimate_success(scene, plan(), samples=400, seed=1,
                                       fidelity_name="kinematic")
    dy = est.values[:, 0]
    # the path translates by dy and its largest y is the tip's, inside the wall's z span:
    # the clearance is 1.5 mm - dy while the path stays outside (exact distance; inside,
    # the penetration depth is sampled, so only its sign is checked)
    outside = dy < 1.5e-3
    np.testing.assert_allclose(est.clearances[outside], 1.5e-3 - dy[outside], atol=1e-9)
    assert np.all(est.clearances[~outside] < 0.0)
    assert 0 < np.sum(~outside) < np.sum(outside)
    np.testing.assert_array_equal(est.success, est.clearances >= 1.0e-3)
    assert 0.0 < est.probability < 1.0


def test_inverse_cdfs_match_scipy() -> None:
    u = np.linspace(0.01, 0.99, 41)
    logn = scene_from_dict(scene_dict(10.0, {"needle": {"cut_force": {
        "distribution": "lognormal", "cv": 0.4}}})).uncertainty.parameters[0]
    sigma = math.sqrt(math.log1p(0.16))
    ref = lognorm.ppf(u, sigma, scale=0.3 * math.exp(-0.5 * sigma**2))
    np.testing.assert_allclose(sampling.inverse_cdf(logn.distribution, 0.3, u), ref, rtol=1e-9)
    # mean of the lognormal is the nominal value
    assert lognorm.mean(sigma, scale=0.3 * math.exp(-0.5 * sigma**2)) == pytest.approx(0.3)
    tn = scene_from_dict(scene_dict(10.0, {"materials": {"tissue": {"poisson_ratio": {
        "distribution": "truncated_normal", "std": 0.03, "low": 0.40, "high": 0.49}}}}))
    p = tn.uncertainty.parameters[0]
    a, b = (0.40 - 0.45) / 0.03, (0.49 - 0.45) / 0.03
    np.testing.assert_allclose(sampling.inverse_cdf(p.distribution, 0.45, u),
                               truncnorm.ppf(u, a, b, loc=0.45, scale=0.03), rtol=1e-9)


def test_sample_scene_changes_only_the_sampled_fields() -> None:
    block = {"materials": {"tissue": {"youngs_modulus": {"distribution": "lognormal",
                                                         "cv": 0.3}}},
             "needle": {"curvature": {"distribution": "lognormal", "cv": 0.1},
                        "kinetic_friction": {"distribution": "lognormal", "cv": 0.5}},
             "entry": {"theta": {"distribution": "normal", "std": 0.01}}}
    scene = box_scene(10.0, block)
    values = np.array([61.0e3, 2.5, 12.0, 0.02])  # E, kinetic friction, curvature, dtheta
    names = [p.path for p in scene.uncertainty.parameters]
    assert names == ["materials.tissue.youngs_modulus", "needle.kinetic_friction",
                     "needle.curvature", "entry.theta"]
    s = sampling.sample_scene(scene, scene.uncertainty, values)
    assert s.uncertainty is None
    assert s.tissue.material.youngs_modulus == 61.0e3
    assert s.tissue.material.poisson_ratio == scene.tissue.material.poisson_ratio
    assert s.needle.kinetic_friction == 2.5
    assert s.needle.curvature == pytest.approx(12.0, rel=1e-12)
    assert s.needle.cut_step == scene.needle.cut_step
    assert s.needle.cut_force == scene.needle.cut_force
    p = sampling.sample_plan(plan(), scene.uncertainty, values)
    assert (p.y0, p.theta, p.bevel, p.depth) == (PLAN[0], PLAN[1] + 0.02, PLAN[2], PLAN[3])


def test_block_round_trips() -> None:
    block = {"materials": {"tissue": {"poisson_ratio": {
        "distribution": "truncated_normal", "std": 0.02, "low": 0.4, "high": 0.49}}},
        "entry": {"y0": {"distribution": "truncated_normal", "std": 5e-4, "low": -1e-3,
                         "high": 1e-3}}}
    scene = box_scene(10.0, block)
    again = scene_from_dict(scene_to_dict(scene))
    assert again.uncertainty == scene.uncertainty
    assert "uncertainty" not in scene_to_dict(box_scene(10.0))


LOG = {"distribution": "lognormal", "cv": 0.2}


@pytest.mark.parametrize("block,key_path", [
    ({"needle": {"cut_force": {"distribution": "lognormal", "cv": -0.1}}},
     "uncertainty.needle.cut_force.cv"),
    ({"needle": {"stiffness": LOG}}, "uncertainty.needle.stiffness"),
    ({"materials": {"liver": {"youngs_modulus": LOG}}}, "uncertainty.materials.liver"),
    ({"materials": {"tissue": {"density": LOG}}}, "uncertainty.materials.tissue.density"),
    ({"entry": {"theta": {"distribution": "normal", "std": float("nan")}}},
     "uncertainty.entry.theta.std"),
    ({"entry": {"phi": {"distribution": "normal", "std": 0.1}}}, "uncertainty.entry.phi"),
    ({"entry": {"theta": {"distribution": "lognormal", "cv": 0.1}}},
     "uncertainty.entry.theta.distribution"),
    ({"needle": {"cut_force": {"distribution": "normal", "std": 0.1}}},
     "uncertainty.needle.cut_force.distribution"),
    ({"needle": {"cut_force": {"distribution": "gamma", "cv": 0.1}}},
     "uncertainty.needle.cut_force.distribution"),
    ({"needle": {"cut_force": {"cv": 0.1}}}, "uncertainty.needle.cut_force.distribution"),
    ({"needle": {"cut_force": {"distribution": "lognormal", "std": 0.1}}},
     "uncertainty.needle.cut_force.std"),
    ({"needle": {"curvature": {"distribution": "lognormal", "cv": 40.0}}},
     "uncertainty.needle.curvature.cv"),
    ({"materials": {"tissue": {"poisson_ratio": {"distribution": "truncated_normal",
                                                  "std": 0.02, "low": 0.4, "high": 0.5}}}},
     "uncertainty.materials.tissue.poisson_ratio.high"),
    ({"materials": {"tissue": {"poisson_ratio": {"distribution": "truncated_normal",
                                                  "std": 0.02, "low": 0.46, "high": 0.49}}}},
     "uncertainty.materials.tissue.poisson_ratio.low"),
    ({"materials": {"tissue": {"youngs_modulus": {"distribution": "truncated_normal",
                                                   "std": 1e3, "low": 0.0, "high": 1e5}}}},
     "uncertainty.materials.tissue.youngs_modulus.low"),
    ({"entry": {"y0": {"distribution": "truncated_normal", "std": 1e-3, "low": 1e-3,
                       "high": 2e-3}}}, "uncertainty.entry.y0.low"),
    ({"entry": {"y0": {"distribution": "normal", "std": True}}}, "uncertainty.entry.y0.std"),
    ({"bone": {}}, "uncertainty.bone"),
    ([1, 2], "uncertainty"),
])
def test_bad_blocks_are_refused_by_name(block, key_path: str) -> None:
    with pytest.raises(InvalidSceneError) as info:
        scene_from_dict(scene_dict(10.0, block))
    assert info.value.key_path == key_path, str(info.value)


def test_rigid_region_has_no_elastic_uncertainty() -> None:
    d = scene_dict(10.0, {"materials": {"bone": {"youngs_modulus": LOG}}})
    d["tissue"]["regions"] = [{"name": "bone", "rigid": True, "polygon": [
        [-0.01, 0.09], [0.01, 0.09], [0.01, 0.1], [-0.01, 0.1]]}]
    with pytest.raises(InvalidSceneError) as info:
        scene_from_dict(d)
    assert info.value.key_path == "uncertainty.materials.bone"


def test_bad_requests_are_refused_by_name() -> None:
    scene = box_scene(10.0, THETA_NOISE)
    cases = [({"samples": 0}, "samples"), ({"seed": -1}, "seed"),
             ({"method": "latin"}, "method"), ({"confidence": 1.0}, "confidence"),
             ({"interval": "exact"}, "interval"), ({"workers": -2}, "workers"),
             ({"fidelity_name": "ultra"}, "fidelity")]
    for kwargs, key in cases:
        with pytest.raises(InvalidRequestError) as info:
            uncertainty.estimate_success(scene, plan(), **{"fidelity_name": "kinematic",
                                                           **kwargs})
        assert info.value.key_path == key


def test_intervals() -> None:
    # Wilson: the textbook value for 8 of 10 at 95 %
    lo, hi = uncertainty.wilson_interval(8, 10, 0.95)
    assert (lo, hi) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    lo, hi = uncertainty.clopper_pearson_interval(8, 10, 0.95)
    assert (lo, hi) == pytest.approx((0.4439, 0.9748), abs=1e-4)
    assert uncertainty.clopper_pearson_interval(0, 10)[0] == 0.0
    assert uncertainty.clopper_pearson_interval(10, 10)[1] == 1.0


def test_cancel_in_process_keeps_the_samples_done() -> None:
    scene = box_scene(10.0, THETA_NOISE)
    stop = threading.Event()
    seen: list[int] = []

    def progress(done: int, total: int) -> None:
        seen.append(done)
        stop.set()

    est = uncertainty.estimate_success(scene, plan(), samples=100, batch_size=10,
                                       fidelity_name="kinematic", progress=progress,
                                       cancel=stop)
    assert est.status is uncertainty.EstimateStatus.CANCELLED
    assert (est.samples, est.requested, seen) == (10, 100, [10])
    full = uncertainty.estimate_success(scene, plan(), samples=100,
                                        fidelity_name="kinematic")
    np.testing.assert_array_equal(est.tips, full.tips[:10])


def test_material_samples_use_the_tissue_model(tmp_path) -> None:
    """A stiffer/softer tissue moves the tip: the FEM is rebuilt per sample on one mesh."""
    scene = box_scene(10.0, {"materials": {"tissue": {"youngs_modulus": {
        "distribution": "lognormal", "cv": 0.5}}}})
    p = InsertionPlan(0.0, 0.1, "left", 0.03)
    est = uncertainty.estimate_success(scene, p, samples=3, seed=2, fidelity_name="fast",
                                       target=nominal_tip(10.0))
    assert est.errors == 0 and est.samples == 3
    assert np.unique(est.values[:, 0]).size == 3
    assert np.unique(est.tips[:, 0]).size == 3  # each E gives its own deformation
    # a sample equals a direct simulation of its scene
    s0 = sampling.sample_scene(scene, scene.uncertainty, est.values[0])
    direct = fidelity.simulator_for(dataclasses.replace(s0), "fast").simulate_path(
        p.y0, p.theta, p.bevel, p.depth)
    np.testing.assert_allclose(est.tips[0], direct.path[-1], atol=1e-9)
    out = uncertainty.plot_estimate(est, scene, tmp_path / "p.png")
    assert out.stat().st_size > 10_000


def test_robust_plan_buys_probability_with_depth() -> None:
    """A tighter eps_t' = k eps_t buys success probability with depth.

    The shortest nominal plan stops near the edge of the target disk, so under entry noise
    it often misses; a plan for k eps_t goes deeper, toward the middle.
    """
    block = {"entry": {"y0": {"distribution": "normal", "std": 0.8e-3}}}
    scene = box_scene(10.0, block, eps_t=1.5e-3)
    res = uncertainty.plan_robust(scene, 0.9, samples=400, screen_samples=100,
                                  fidelity_name="kinematic", screen_fidelity=None, seed=5)
    assert res.status is PlanStatus.SUCCESS, res.message
    first = res.candidates[0]
    assert (first.target_factor, first.clearance_margin) == (1.0, 0.0)
    assert first.screen.interval[1] < 0.9  # the nominal plan was screened out
    assert res.estimate.probability >= 0.9 and res.estimate.samples == 400
    assert res.nominal_plan == first.screen_plan
    assert res.extra_depth > 0.0
    assert res.plan.depth == pytest.approx(res.nominal_plan.depth + res.extra_depth)
    # the returned plan is the shallowest confirmed plan meeting the minimum
    confirmed = [c for c in res.candidates if c.confirm is not None]
    winners = [c for c in confirmed if c.confirm.probability >= 0.9]
    assert res.plan == min(winners, key=lambda c: c.plan.depth).plan
    # each confirmed rung keeps the nominal planner's answer its plan came from
    for c in confirmed:
        assert c.plan_result is not None and c.plan_result.plan == c.plan
        assert c.plan_result.feasible  # planned to the rung's tightened tolerance
        assert c.plan_result.tip_error <= c.target_factor * 1.5e-3 * (1 + 1e-9)
    # y0 noise only: P is the 1-D closed form 2 Phi(eps / sigma) - 1 at most (tip centred)
    assert res.estimate.probability <= location_noise_probability(1.5e-3, 0.8e-3) + 0.05
    # the estimate is reproducible
    again = uncertainty.estimate_success(scene, res.plan, samples=400, seed=5,
                                         fidelity_name="kinematic")
    assert again.probability == res.estimate.probability


def test_entry_only_samples_reuse_one_simulator_per_process() -> None:
    scene = box_scene(10.0, THETA_NOISE)
    uncertainty._STATES.clear()
    first = uncertainty.estimate_success(scene, plan(), samples=50, fidelity_name="kinematic",
                                         batch_size=10, token="h7-reuse")
    state = uncertainty._STATES["h7-reuse"]
    second = uncertainty.estimate_success(scene, plan(), samples=50, fidelity_name="kinematic",
                                          batch_size=10, token="h7-reuse")
    assert uncertainty._STATES["h7-reuse"] is state  # nothing rebuilt for the second study
    assert first.build_time_s > 0.0 and second.build_time_s == 0.0
    np.testing.assert_array_equal(first.tips, second.tips)
    # the cache keeps a bounded number of studies
    for k in range(uncertainty.WORKER_CACHE_STUDIES + 2):
        uncertainty.estimate_success(scene, plan(), samples=2, fidelity_name="kinematic",
                                     token=f"h7-{k}")
    assert len(uncertainty._STATES) == uncertainty.WORKER_CACHE_STUDIES
