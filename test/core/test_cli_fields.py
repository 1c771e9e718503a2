"""The command line's new fields: bevel flips (issue 15) and robust planning (issue 16).

``simulate --flip-at`` and ``plan --max-flips`` / ``plan --min-success``: values equal to the
core's, the geometry of a flipped kinematic path, bad flip lists refused by option name, and a
fixed-bevel request unchanged by the new options.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_uncertainty_scenes import box_scene

from needle_planner.analysis import uncertainty
from needle_planner.cli.main import main
from needle_planner.core import fidelity
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene, save_scene

SCENE = str(default_scene_path())
PLAN = ["--y0", "0.0", "--theta", "0.1", "--bevel", "right", "--depth", "0.05"]
BLOCK = {"entry": {"theta": {"distribution": "normal", "std": 0.01}}}


#: test_flip_planning's S-curve as a scene: no single arc is feasible, two flips are
S_CURVE_FILE = Path(__file__).resolve().parents[1] / "ros" / "scenes" / "s_curve.yaml"


def simulate_json(capsys, *extra: str) -> tuple[int, dict]:
    code = main(["simulate", SCENE, *PLAN, "--fidelity", "kinematic", "--json", *extra])
    return code, json.loads(capsys.readouterr().out)


def heading(path: list) -> float:
    """Direction [rad, from +z toward +y] of a path's last segment."""
    (y1, z1), (y2, z2) = path[-2], path[-1]
    return math.atan2(y2 - y1, z2 - z1)


def test_simulate_flip_at_is_the_cores_chain_of_arcs(capsys) -> None:
    code, straight = simulate_json(capsys)
    assert code == 0 and straight["plan"]["flip_depths"] == []  # a fixed bevel
    entry = straight["s"][0]  # the needle turns from the tissue entry on
    chord = straight["s"][1] - straight["s"][0]  # the path's chord length [m]
    kappa = load_scene(SCENE).needle.curvature
    turned = 0.1 - heading(straight["path"])  # right bevel: theta decreases by kappa * arc
    # the last chord's heading is the tangent's within one chord's turning (kappa * chord)
    assert abs(turned - kappa * (0.05 - entry)) <= kappa * chord
    flip = 0.5 * (entry + 0.05)  # equal arcs each side: the heading returns to theta
    code, flipped = simulate_json(capsys, "--flip-at", repr(flip))
    assert code == 0 and flipped["plan"]["flip_depths"] == [flip]
    assert abs(heading(flipped["path"]) - 0.1) <= kappa * chord < 0.02 * turned
    # the CLI's tip is the core's (same plan, same model)
    core = KinematicSimulator.from_scene(load_scene(SCENE)).simulate(
        InsertionPlan(0.0, 0.1, "right", 0.05, (flip,)))
    np.testing.assert_allclose(flipped["tip"], core.tip_material, rtol=0, atol=1e-15)
    # an S-curve ends nearer the straight line than one arc: |dy| shrinks
    assert abs(flipped["tip"][0] - 0.05 * math.sin(0.1)) < abs(straight["tip"][0])


def test_simulate_flip_at_on_the_tissue_is_the_cores(capsys, tmp_path) -> None:
    png = tmp_path / "flips.png"
    code = main(["simulate", SCENE, *PLAN, "--fidelity", "fast", "--json", "--png", str(png),
                 "--flip-at", "0.02", "0.035"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["plan"]["flip_depths"] == [0.02, 0.035]
    _, sim = fidelity.resolve(load_scene(SCENE), "fast")
    plan = InsertionPlan(0.0, 0.1, "right", 0.05, (0.02, 0.035))
    core = sim.simulate(plan)
    np.testing.assert_allclose(out["tip"], core.tip_material, rtol=0, atol=1e-15)
    fixed = sim.simulate(InsertionPlan(0.0, 0.1, "right", 0.05))
    assert np.hypot(*(core.tip_material - fixed.tip_material)) > 1e-3  # the flips were made
    assert png.stat().st_size > 0


@pytest.mark.parametrize(("flips", "key", "reason"), [
    (["0.03", "0.02"], "--flip-at[1]", "strictly increasing"),
    (["0.02", "0.02"], "--flip-at[1]", "strictly increasing"),
    (["0.06"], "--flip-at[0]", "inside (0, d)"),
    (["0.0"], "--flip-at[0]", "inside (0, d)"),
    (["-0.01"], "--flip-at[0]", "inside (0, d)"),
    (["0.01", "nan"], "--flip-at[1]", "finite"),
])
def test_simulate_refuses_bad_flip_lists_by_option(capsys, flips, key, reason) -> None:
    code = main(["simulate", SCENE, *PLAN, "--fidelity", "kinematic", "--flip-at", *flips])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert key in err and reason in err


def test_plan_max_flips_zero_is_todays_plan(capsys) -> None:
    base = ["plan", SCENE, "--fidelity", "kinematic", "--json"]
    assert main(base) == 0
    before = json.loads(capsys.readouterr().out)
    assert main([*base, "--max-flips", "0"]) == 0
    after = json.loads(capsys.readouterr().out)
    for key in ("status", "plan", "tip_error", "tip_error_bound", "min_clearance", "path",
                "robust", "worst_perturbed_tip_error", "verified_fidelity"):
        assert after[key] == before[key], key
    assert after["plan"]["flip_depths"] == []


@pytest.fixture(scope="module")
def s_curve_file():
    return S_CURVE_FILE


def test_plan_max_flips_returns_the_cores_flip_plan(s_curve_file, tmp_path, capsys) -> None:
    base = ["plan", str(s_curve_file), "--fidelity", "kinematic", "--json"]
    assert main(base) == 1  # no single arc is feasible
    assert json.loads(capsys.readouterr().out)["status"] == "INFEASIBLE"
    png = tmp_path / "flips.png"
    assert main([*base, "--max-flips", "2", "--png", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    planner = ScenePlanner.from_scene(load_scene(s_curve_file), "kinematic")
    core = planner.plan(planner.problem(max_bevel_flips=2))
    assert out["status"] == "SUCCESS" and core.feasible
    flips = out["plan"]["flip_depths"]
    assert flips == list(core.plan.flip_depths) and 1 <= len(flips) <= 2
    assert out["plan"]["d"] == core.plan.depth and out["tip_error"] == core.tip_error
    assert out["tip_error"] + out["tip_error_bound"] <= 1.0e-3
    assert png.stat().st_size > 0


def test_plan_refuses_more_flips_than_the_core_allows(capsys) -> None:
    code = main(["plan", SCENE, "--fidelity", "kinematic", "--json", "--max-flips", "11"])
    out = json.loads(capsys.readouterr().out)
    assert code == 2 and out["status"] == "INVALID_REQUEST"
    assert "max_bevel_flips" in out["message"] and "0..10" in out["message"]


@pytest.fixture(scope="module")
def box_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("box") / "box.yaml"
    save_scene(box_scene(10.0, BLOCK, eps_t=1.5e-3), path)
    return path


def test_plan_min_success_reports_the_cores_probability(box_file, capsys) -> None:
    code = main(["plan", str(box_file), "--fidelity", "kinematic", "--min-success", "0.8",
                 "--samples", "64", "--json"])
    out = json.loads(capsys.readouterr().out)
    core = uncertainty.plan_robust(load_scene(box_file), 0.8, samples=64,
                                   fidelity_name="kinematic")
    assert out["status"] == core.status.name
    assert code == (0 if core.status.name == "SUCCESS" else 1)
    assert out["success_probability"] == core.success_probability
    assert out["success_samples"] == 64
    low, high = out["success_probability_low"], out["success_probability_high"]
    assert [low, high] == list(core.estimate.interval)
    assert 0.0 <= low <= out["success_probability"] <= high <= 1.0
    assert out["plan"]["d"] == core.plan.depth
    assert (out["success_probability"] >= 0.8) == (out["status"] == "SUCCESS")


@pytest.mark.parametrize(("extra", "option"), [
    (["--min-success", "0.9", "--bevel", "left"], "--bevel"),
    (["--min-success", "0.9", "--max-flips", "2"], "--max-flips"),
    (["--min-success", "0.9", "--method", "paper"], "--method"),
    (["--min-success", "0.9", "--samples", "0"], "--samples"),
    (["--min-success", "1.5"], "min_success_probability"),
])
def test_plan_min_success_refuses_what_it_cannot_plan(box_file, capsys, extra, option) -> None:
    code = main(["plan", str(box_file), "--fidelity", "kinematic", *extra])
    err = capsys.readouterr().err
    assert code == 2 and option in err and err.count("\n") == 1
