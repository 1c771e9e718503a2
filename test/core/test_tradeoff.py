"""The measured speed/accuracy trade-off on a small scene: a real front, auto, outputs, rules.

Speed is not asserted (benchmarks print it); the cost of a level is asserted through the size
of its model (nodes, free DOFs) and its accuracy through the distance to ``reference``.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import yaml
from insertion_scenes import make_scene, scene_dict
from PIL import Image

from needle_planner.analysis import tradeoff
from needle_planner.cli.main import main
from needle_planner.core import fidelity

COARSE = {"mesh": {"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0}}
TARGET = [0.008, 0.037]  # reachable by a bevel-left arc from the middle of the limits


@pytest.fixture(scope="module")
def scene():
    return make_scene(**COARSE, target=TARGET)


@pytest.fixture(scope="module")
def levels(scene):
    # the probe and one insertion of the other bevel near the lower limits
    plans = tradeoff.representative_plans(scene)[:2]
    return {m.level: m for m in tradeoff.measure_levels(scene, repeats=1, plan=False,
                                                        memory=False, plans=plans,
                                                        refined=False)}


@pytest.fixture(scope="module")
def auto_simulators():
    return {}


def test_path_distance_of_offset_and_shorter_paths():
    s = np.linspace(0.0, 0.04, 9)
    a = np.column_stack([np.zeros_like(s), s])
    b = a + [3e-4, 0.0]  # parallel, 0.3 mm to the side
    assert tradeoff.path_distance(a, s, b, s) == pytest.approx((3e-4, 3e-4))
    assert tradeoff.path_distance(a, s, a, s) == (0.0, 0.0)
    # differently sampled copy of the same line: zero at equal depth
    s2 = np.linspace(0.0, 0.04, 5)
    c = np.column_stack([np.zeros_like(s2), s2])
    assert tradeoff.path_distance(a, s, c, s2)[0] == pytest.approx(0.0, abs=1e-15)
    # a path that stopped 1 cm early: same where both exist, tips 1 cm apart
    mx, tip = tradeoff.path_distance(a, s, a[:7], s[:7])
    assert mx == pytest.approx(0.0, abs=1e-15)
    assert tip == pytest.approx(0.01)


def test_fem_levels_form_a_real_front(levels):
    """Each cheaper FEM level has a smaller model and a larger error against reference."""
    fem_levels = ["fast", "balanced", "accurate", "reference"]
    for cheap, rich in zip(fem_levels, fem_levels[1:]):
        a, b = levels[cheap], levels[rich]
        print(f"{cheap}: {a.nodes} nodes, path error {a.path_error_m:.3e} m, tip "
              f"{a.tip_error_m:.3e} m; {rich}: {b.nodes} nodes, {b.path_error_m:.3e} m")
        assert a.nodes < b.nodes and a.free_dofs < b.free_dofs
        assert a.path_error_m > b.path_error_m
        assert a.matrix_bytes < b.matrix_bytes
    assert levels["reference"].path_error_m == 0.0
    # "measurably": the accurate level is still a resolved distance away from reference
    assert levels["accurate"].path_error_m > 1e-5
    for m in levels.values():
        assert all(st == "completed" for st in m.statuses)


def test_kinematic_level_ignores_the_tissue(levels):
    """The kinematic level has no model and is further from reference than ``accurate``.

    Not monotone on this scene: the kinematic error (the tissue deformation it leaves out,
    ~0.8 mm) is *smaller* than the error of ``fast``, whose 58-node mesh misrepresents the
    deformation by more than the deformation itself; ``non_monotone`` says so.
    """
    kin = levels["kinematic"]
    assert kin.nodes == 0 and kin.matrix_bytes == 0
    assert kin.path_error_m > levels["accurate"].path_error_m
    notes = tradeoff.non_monotone(levels.values())
    ordered_errors = [levels[n].path_error_m for n in fidelity.LEVEL_ORDER]
    flagged = any("not less accurate" in n for n in notes)
    assert flagged == any(a <= b for a, b in zip(ordered_errors, ordered_errors[1:]))


def test_non_monotone_and_pareto_on_made_up_numbers():
    def m(name, t, e):
        return tradeoff.LevelMeasurement(name, 0, 0, 0, 0.0, t, t, t, 1, e, e, ())

    ok = [m("kinematic", 0.01, 1e-3), m("fast", 0.1, 5e-4), m("balanced", 1.0, 1e-4)]
    assert tradeoff.non_monotone(ok) == []
    assert tradeoff.pareto_front(ok) == ["kinematic", "fast", "balanced"]
    bad = [m("kinematic", 0.01, 1e-3), m("fast", 0.1, 2e-3), m("balanced", 1.0, 1e-4)]
    notes = tradeoff.non_monotone(bad)
    assert len(notes) == 1 and notes[0].startswith("kinematic")
    assert tradeoff.pareto_front(bad) == ["kinematic", "balanced"]


@pytest.mark.parametrize("tolerance", [1.0e-3, 4.0e-4])
def test_auto_meets_its_tolerance_checked_against_reference(scene, levels, auto_simulators,
                                                            tolerance):
    """The level auto picks is within its tolerance of reference.

    Checked on the probe auto calibrates with and on a second insertion of the other bevel
    (``levels`` holds their tip distances to reference).
    """
    choice = fidelity.choose_level(scene, "auto", tolerance=tolerance,
                                   simulators=auto_simulators)
    chosen = levels[choice.level.name]
    print(f"auto({tolerance:g}) -> {choice.level.name}: estimates {choice.estimates}, worst "
          f"tip error vs reference {chosen.tip_error_m:.3e} m")
    assert chosen.tip_error_m <= tolerance
    # the cheaper levels were rejected by their estimates
    for name in fidelity.LEVEL_ORDER[: fidelity.LEVEL_ORDER.index(choice.level.name)]:
        assert choice.estimates[name] > fidelity.AUTO_SAFETY * tolerance


def test_csv_has_the_columns_and_the_png_is_written(scene, levels, tmp_path):
    rules = tradeoff.measure_rules(scene, repeats=1, rules=("frictionless_shaft",))
    report = tradeoff.TradeoffReport(scene.name, tuple(levels.values()), rules,
                                     tradeoff.machine_info(), {"repeats": 1})
    out = tradeoff.write_csv(report, tmp_path / "t.csv", tmp_path / "t_rules.csv")
    with open(out, newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == tradeoff.CSV_COLUMNS
        rows = list(reader)
    assert [r["level"] for r in rows] == list(fidelity.LEVEL_ORDER)
    for r in rows:
        assert math.isfinite(float(r["sim_time_s"])) and float(r["sim_time_s"]) > 0
        assert float(r["path_error_m"]) >= 0
        assert int(r["nproc"]) >= 1 and r["date"]
    with open(tmp_path / "t_rules.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == tradeoff.RULE_COLUMNS
        assert [r["rule"] for r in reader] == ["frictionless_shaft"]
    back = tradeoff.read_csv(out, tmp_path / "t_rules.csv")
    for a, b in zip(back.levels, report.levels, strict=True):
        assert a.level == b.level and a.nodes == b.nodes and a.statuses == b.statuses
        assert a.path_error_m == pytest.approx(b.path_error_m, rel=1e-5)
    assert back.rules[0].error_added_m == pytest.approx(rules[0].error_added_m, abs=1e-15)
    png = tradeoff.plot_front(report, tmp_path / "front.png", tolerance=1e-3)
    with Image.open(png) as img:
        assert img.format == "PNG" and img.size[0] > 300 and img.size[1] > 200


def test_cli_prints_the_tables(tmp_path, capsys):
    path = tmp_path / "tiny.yaml"
    tiny = {"mesh": {"kind": "triangle", "max_element_area": 6.4e-5, "min_angle": 28.0}}
    path.write_text(yaml.safe_dump(scene_dict(**tiny, target=TARGET)))
    code = main(["tradeoff", str(path), "--levels", "kinematic", "fast", "--repeats", "1",
                 "--no-memory", "--no-rules", "--no-plan", "--csv", str(tmp_path / "a.csv")])
    out = capsys.readouterr().out
    assert code == 0
    assert "kinematic" in out and "fast" in out and "Pareto front" in out
    with open(tmp_path / "a.csv", newline="") as fh:
        assert [r["level"] for r in csv.DictReader(fh)] == ["kinematic", "fast"]
    assert main(["tradeoff", str(path), "--repeats", "0"]) == 2


def test_frictionless_and_no_obstacle_rules_add_no_error(scene):
    fr, obst = tradeoff.measure_rules(scene, repeats=1,
                                      rules=("frictionless_shaft", "no_obstacles"))
    assert fr.measured and not fr.applies  # the scene has friction: variant measured
    assert fr.error_added_m <= 1e-12
    assert obst.applies and obst.measured
    assert obst.error_added_m == 0.0
    assert "SUCCESS / SUCCESS" in obst.note


def test_stiff_tissue_rule_error_is_below_its_limit(scene):
    (m,) = tradeoff.measure_rules(scene, repeats=1, rules=("kinematic_stiff_tissue",))
    assert m.measured  # fired on the stiffened variant
    tol = scene.tolerances.target
    assert m.error_added_m < fidelity.STIFF_TISSUE_FRACTION * tol


def test_rigid_removal_is_exact_and_smaller():
    bone = make_scene(**COARSE, tissue__regions=[
        {"name": "bone", "polygon": [[-0.03, 0.045], [0.03, 0.045], [0.03, 0.06],
                                     [-0.03, 0.06]], "rigid": True}])
    (m,) = tradeoff.measure_rules(bone, repeats=1, rules=("rigid_regions_removed",))
    assert m.applies and m.measured
    # compliance differences [m/N] at round-off level of a ~1e-4 m/N compliance
    assert m.error_added_m < 1e-12
    free, total = (int(x) for x in m.note.split(";")[1].split("unknowns")[0]
                   .replace("vs", " ").split())
    assert free < total


def test_coarse_far_field_rule_is_smaller_and_close():
    sc = make_scene(mesh={"kind": "triangle", "max_element_area": 2.5e-5, "min_angle": 28.0,
                          "needle_corridor_area": 5.0e-6})
    (m,) = tradeoff.measure_rules(sc, repeats=1, rules=("coarse_far_field",))
    assert m.applies and m.measured
    n_with, n_without = (int(x) for x in m.note.replace("nodes", "").split("vs"))
    assert n_with < n_without
    print(f"coarse far field: {m.note}, path difference {m.error_added_m:.3e} m")
    assert m.error_added_m < sc.tolerances.target


def test_levels_measured_against_the_extrapolated_limit():
    """Every level against the Richardson limit of accurate/reference/refined, estimate beside.

    A very coarse square (1e-4 m^2 elements as written) keeps the refined check cheap.
    """
    scene = make_scene(mesh={"kind": "triangle", "max_element_area": 1.0e-4, "min_angle": 28.0})
    plan = fidelity.probe_plan(scene)
    plan = type(plan)(plan.y0, plan.theta, plan.bevel, 0.03)
    got = {m.level: m for m in tradeoff.measure_levels(
        scene, ("fast", "balanced", "accurate", "reference"), repeats=1, plan=False,
        memory=False, plans=[plan])}
    ref = got["reference"]
    for m in got.values():
        assert math.isfinite(m.tip_error_limit_m) and math.isfinite(m.tip_error_refined_m)
        assert m.path_error_limit_m >= m.tip_error_limit_m - 1e-15  # the tip is a station
        assert m.estimate_source
        # triangle inequality through the limit: |e_lim - e_chk| <= |limit - check|
        gap = abs(ref.tip_error_limit_m - ref.tip_error_refined_m)
        assert abs(m.tip_error_limit_m - m.tip_error_refined_m) <= (
            ref.tip_error_limit_m + ref.tip_error_refined_m + 1e-15)
        assert gap <= ref.tip_error_limit_m + ref.tip_error_refined_m + 1e-15
    # reference is no longer its own yardstick: it has a measured, non-zero error
    assert ref.tip_error_limit_m > 0.0 and ref.tip_error_refined_m > 0.0
    assert ref.tip_error_m == 0.0  # against itself, as before
    for name in ("accurate", "reference"):
        assert math.isfinite(got[name].tip_estimate_m) and got[name].tip_estimate_m >= 0.0


def test_timed_repeats_run_from_the_entry_not_resumed(scene):
    # a repeat of the same plan must simulate it, not resume the kept state of the run before
    # (NeedleSimulator._resumed): the tool times insertions
    sim = fidelity.level_simulator(scene, "balanced")
    plan = fidelity.probe_plan(scene)
    first = tradeoff._simulate(sim, plan)
    again = tradeoff._simulate(sim, plan)
    assert sim.resumed_runs == 0
    np.testing.assert_array_equal(first.path, again.path)
    # without forgetting, the same call resumes (what the tool used to time)
    sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
    assert sim.resumed_runs == 1
