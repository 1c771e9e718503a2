"""The convergence study (analysis/convergence.py): arithmetic on analytic runs, a real ladder.

The real ladder is a small scene at coarse levels (areas x4, x1, x1/4 of a coarse square, its
cut and time steps x2, x1, x1/2; 58 / 198 / 748 nodes), so the test is fast; the physics
asserted is that the discretization converges there (successive differences shrink, the
observed order is positive, the extrapolated limit is closer to the finest run than the
finest run's change).
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from insertion_scenes import make_scene

from needle_planner.analysis import convergence as C  # noqa: N812
from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.paths import InsertionPlan

COARSE = {"mesh": {"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0}}
PLAN = InsertionPlan(0.0, 0.0, "left", 0.04)


def _synthetic_runs(limit, coeff, order, n=4):
    runs = []
    for k in range(n):
        h = 0.5 ** k
        tip = limit + coeff * h ** order
        path = np.linspace(0.0, 1.0, 5)[:, None] * tip[None, :]
        runs.append(C.LevelRun(f"l{k}", 10 * 4 ** k, 0.0, "completed", tip, path))
    return runs


def test_analyse_recovers_an_analytic_sequence():
    limit = np.array([0.01, 0.05])
    coeff = np.array([2e-3, -1e-3])
    runs = _synthetic_runs(limit, coeff, 2.0)
    pc = C.analyse("synthetic", PLAN, runs)
    assert pc.levels == ("l0", "l1", "l2", "l3")
    assert pc.monotone
    for p in pc.tip_orders + pc.path_orders:
        assert p == pytest.approx(2.0, rel=1e-9)
    np.testing.assert_allclose(pc.limit_tip, limit, atol=1e-15)
    assert pc.limit_order == pytest.approx(2.0)
    norm = float(np.hypot(*coeff))
    for k in range(len(runs)):
        assert pc.error_vs_limit_m[k] == pytest.approx(norm * 0.25 ** k, rel=1e-9)
        assert pc.error_vs_refined_m[k] == pytest.approx(norm * (0.25 ** k - 0.25 ** 3),
                                                         rel=1e-9)
    # the estimate of run k >= 2 is its true error (exact order); run 1 the last change
    assert math.isnan(pc.estimate_m[0])
    assert pc.estimate_m[1] == pytest.approx(norm * 0.75, rel=1e-9)
    for k in (2, 3):
        assert pc.estimate_m[k] == pytest.approx(pc.error_vs_limit_m[k], rel=1e-9)
    # the verification's bound: the order capped at the formal one (1) and the safety factor,
    # so it is 1.25 x the last change, above the true error of this second-order sequence
    assert math.isnan(pc.bound_m[0]) and math.isnan(pc.bound_m[1])
    for k in (2, 3):
        change = norm * 0.75 * 0.25 ** (k - 1)
        assert pc.bound_m[k] == pytest.approx(fidelity.ESTIMATE_SAFETY_OBSERVED * change,
                                              rel=1e-9)
        assert pc.bound_m[k] > pc.error_vs_limit_m[k]


def test_an_order_beyond_the_asymptotic_range_is_not_trusted():
    """Changes that shrink faster than ``ASYMPTOTIC_ORDER_FACTOR`` x the formal order (3).

    The square scene's angled plans: changes 0.473 -> 0.025 mm (order 4.3) at reference, then
    0.068 mm to the refined check, which 1.25 x 0.025 mm did not bound; the default probe at
    fast: changes 1.83 -> 0.07 mm (order 4.7), 3.63 mm from the refined check, which 3 x
    0.07 mm did not bound. Outside the asymptotic range the bound is 3 x the larger change,
    the order still reported. Up to three times the formal order (1.74 and 2.51 here, the
    study's plans reach 2.43) the observed rule stays.
    """
    assert fidelity.ASYMPTOTIC_ORDER_FACTOR * fidelity.FORMAL_ORDER == pytest.approx(3.0)
    x0 = np.array([0.0, 0.0])
    for e1, e2, trusted in ((0.473e-3, 0.025e-3, False), (0.4e-3, 0.12e-3, True),
                            (0.4e-3, 0.07e-3, True), (0.4e-3, 0.049e-3, False)):
        tips = [x0, x0 + [e1, 0.0], x0 + [e1 + e2, 0.0]]
        bound, order, ok = fidelity.error_bound(tips)
        assert order == pytest.approx(math.log2(e1 / e2), rel=1e-12)
        assert ok is trusted
        expected = (fidelity.ESTIMATE_SAFETY_OBSERVED * e2 if trusted
                    else fidelity.ESTIMATE_SAFETY_UNOBSERVED * e1)
        assert bound == pytest.approx(expected, rel=1e-12)
    assert fidelity.error_bound([x0, x0 + [0.473e-3, 0], x0 + [0.498e-3, 0]])[0] >= 0.068e-3
    # the probe at fast: 3 x 1.829 mm bounds its 3.632 mm (3 x 0.071 did not)
    assert fidelity.error_bound([x0, x0 + [1.829e-3, 0], x0 + [1.9e-3, 0]])[0] >= 3.632e-3
    # changes that grow: the last (larger) one is the scale
    bound, order, ok = fidelity.error_bound([x0, x0 + [0.1e-3, 0], x0 + [0.4e-3, 0]])
    assert not ok and math.isnan(order)
    assert bound == pytest.approx(fidelity.ESTIMATE_SAFETY_UNOBSERVED * 0.3e-3, rel=1e-12)


def test_analyse_of_a_non_converging_sequence_falls_back():
    limit = np.array([0.01, 0.05])
    runs = _synthetic_runs(limit, np.array([1e-3, 0.0]), -1.0)  # differences grow
    pc = C.analyse("diverging", PLAN, runs)
    assert not pc.monotone
    assert all(math.isnan(p) for p in pc.tip_orders)
    assert math.isnan(pc.limit_order)
    np.testing.assert_array_equal(pc.limit_tip, runs[-1].tip)  # documented fallback
    assert pc.estimate_m[3] == pytest.approx(pc.tip_differences_m[2])
    assert pc.bound_m[3] == pytest.approx(
        fidelity.ESTIMATE_SAFETY_UNOBSERVED * pc.tip_differences_m[2])
    with pytest.raises(InvalidRequestError, match="runs"):
        C.analyse("short", PLAN, runs[:2])


def test_refined_level_halves_every_reference_parameter():
    ref = fidelity.get_level("reference")
    r = C.refined_level()
    assert r.name == C.REFINED and not r.kinematic
    assert r.mesh_area_factor == pytest.approx(ref.mesh_area_factor / 4)
    assert r.cut_step_factor == pytest.approx(ref.cut_step_factor / 2)
    assert r.time_step_factor == pytest.approx(ref.time_step_factor / 2)
    scene = make_scene(**COARSE)
    a = fidelity.scene_at_level(scene, ref)
    b = fidelity.scene_at_level(scene, r)
    assert b.mesh.max_element_area == pytest.approx(a.mesh.max_element_area / 4)
    assert b.needle.cut_step == pytest.approx(a.needle.cut_step / 2)
    assert b.needle.time_step == pytest.approx(a.needle.time_step / 2)
    assert b.needle.curvature == pytest.approx(a.needle.curvature)  # physics unchanged


def test_resample_path_marks_an_early_stop():
    s = np.array([0.0, 0.01, 0.02])
    path = np.column_stack([np.zeros(3), s])
    out = C.resample_path(path, s, 0.04, 5)
    np.testing.assert_allclose(out[:3, 1], [0.0, 0.01, 0.02])
    assert np.all(np.isnan(out[3:]))


def test_resample_path_of_a_completed_run_keeps_its_last_cut_to_the_depth():
    # a completed tissue run's last point is its last cut, up to a cut step before the depth
    s = np.array([0.0, 0.01, 0.02])
    path = np.column_stack([np.zeros(3), s])
    out = C.resample_path(path, s, 0.04, 5, reached=0.04)
    np.testing.assert_allclose(out[:, 1], [0.0, 0.01, 0.02, 0.02, 0.02])


def _coarse_ladder():
    # three discretizations refined by 2 each (mesh area / 4, cut and time steps / 2)
    return tuple(fidelity.FidelityLevel(f"x{f:g}", "test ladder", mesh_area_factor=f * f,
                                        cut_step_factor=f, time_step_factor=f)
                 for f in (2.0, 1.0, 0.5))


@pytest.fixture(scope="module")
def ladder():
    scene = make_scene(**COARSE)
    return C.study_scene(scene, [PLAN], levels=_coarse_ladder(), stations=11)


def test_real_ladder_converges(ladder):
    (pc,) = ladder
    assert all(r.status == "completed" for r in pc.runs)
    assert pc.runs[0].nodes < pc.runs[1].nodes < pc.runs[2].nodes
    d = pc.tip_differences_m
    assert d[0] > d[1] > 0.0
    assert pc.monotone
    (order,) = pc.tip_orders
    assert order > 0.0
    # the extrapolated limit lies beyond the finest run by its last change / (2^p - 1), and
    # nearer it than the coarsest run (the order observed on this coarse CST ladder is below
    # one, 0.67 with the continuous cut's tip, so the limit lies beyond the last change; with
    # the channel end's staircase the order was 1.72 and the limit within the last change)
    assert pc.error_vs_limit_m[-1] == pytest.approx(d[-1] / (2.0 ** order - 1.0), rel=1e-9)
    assert 0.0 < pc.error_vs_limit_m[-1] < pc.error_vs_limit_m[0]
    assert pc.error_vs_refined_m[-1] == 0.0
    # the finest run's estimate is its distance to the limit (same arithmetic, same order)
    assert pc.estimate_m[-1] == pytest.approx(pc.error_vs_limit_m[-1], rel=1e-9)


def test_outputs_of_a_study(ladder, tmp_path):
    study = C.ConvergenceStudy(ladder, (C.Sensitivity("s", "time_step/2", 1e-5, 2e-5,
                                                      "completed", 0.1, "n"),),
                               {"date": "today"}, {"ratio": 2.0})
    out = C.write_csv(study, tmp_path / "runs.csv", tmp_path / "sens.csv")
    with open(out, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["level"] for r in rows] == ["x2", "x1", "x0.5"]
    assert float(rows[1]["difference_to_next_m"]) == pytest.approx(
        ladder[0].tip_differences_m[1], rel=1e-5)
    assert rows[0]["order"] == "nan" and float(rows[2]["order"]) > 0
    with open(tmp_path / "sens.csv", newline="", encoding="utf-8") as fh:
        assert list(csv.DictReader(fh))[0]["change"] == "time_step/2"
    data = json.loads(C.write_json(study, tmp_path / "s.json").read_text())
    assert data["plans"][0]["levels"] == ["x2", "x1", "x0.5"]
    assert data["plans"][0]["estimate_m"][0] is None  # nan as null
    assert data["sensitivities"][0]["tip_shift_m"] == pytest.approx(1e-5)
    png = C.plot_study(study, tmp_path / "s.png")
    assert png.stat().st_size > 1000


def test_sensitivities_measure_each_change():
    scene = make_scene(**{"mesh": {"kind": "triangle", "max_element_area": 6.4e-5,
                                   "min_angle": 28.0, "needle_corridor_area": 1.6e-5}})
    # a coarse stand-in for reference (the sensitivities are at "reference" of this scene)
    sens = {s.change: s for s in C.sensitivities(scene, PLAN, speeds=(5e-3,), stations=11)}
    assert set(sens) == {"time_step/2", "cut_step/2", "corridor_area/4", "speed=0.005 m/s"}
    for s in sens.values():
        assert s.status == "completed"
        assert math.isfinite(s.tip_shift_m) and s.tip_shift_m >= 0.0
        assert s.path_shift_m >= s.tip_shift_m - 1e-15  # the tip is one of the stations
    assert "graded corridor" in sens["corridor_area/4"].note
    # a finer corridor changes the model (not a no-op)
    assert sens["corridor_area/4"].tip_shift_m > 0.0

