"""Tests of ``needle-planner simulate`` (through needle_planner.cli.main.main)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from needle_planner.cli.main import main
from needle_planner.core import fidelity, richardson
from needle_planner.core.insertion import InsertionPlan
from needle_planner.core.scene import find_scene, load_scene

ARGS = ["--y0", "0.0", "--theta", "0.05", "--bevel", "right", "--depth", "0.05"]


def test_json_matches_the_core_simulation(capsys):
    assert main(["simulate", "square_three_fixed_sides", *ARGS, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("path", "s", "tip", "status", "max_displacement", "elements", "nodes",
                "frames", "wall_time_s"):
        assert key in out
    scene = load_scene(find_scene("square_three_fixed_sides"))
    res = fidelity.level_simulator(scene, "balanced").simulate(
        InsertionPlan(0.0, 0.05, "right", 0.05))
    assert out["status"] == "completed"
    np.testing.assert_allclose(out["tip"], res.tip_material, atol=1e-12)
    np.testing.assert_allclose(out["path"], res.path[res.entry_index:], atol=1e-12)
    assert len(out["s"]) == len(out["path"])
    assert out["path"][0][1] == pytest.approx(scene.tissue.boundary[:, 1].min(), abs=1e-9)
    assert out["elements"] == 1250 and out["frames"] == res.steps
    # auto at nu = 0.45: the levels' P2 (fidelity.LEVEL_ELEMENT), not the CST rule
    assert out["element"] == "p2" and out["dofs"] > 2 * out["nodes"]
    assert "cst_moderate_poisson" not in out["rules"]
    # the right bevel bends toward -y
    assert out["tip"][0] < 0.05 * 0.05


def test_png_and_gif_are_written(tmp_path, capsys):
    png, gif = tmp_path / "sim.png", tmp_path / "sim.gif"
    code = main(["simulate", "square_three_fixed_sides", *ARGS, "--png", str(png),
                 "--animate", str(gif), "--frames", "20"])
    assert code == 0
    text = capsys.readouterr().out
    assert "status: completed" in text and "max displacement" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(gif) as im:
        assert im.n_frames >= 5  # 100 frames, one kept every 20, and the last


def test_stopped_insertion_exits_1_and_bad_input_exits_2(capsys):
    # straight into the fixed top edge of the square
    code = main(["simulate", "square_three_fixed_sides", "--y0", "0", "--theta", "0",
                 "--bevel", "left", "--depth", "0.5", "--json"])
    assert code == 1
    assert json.loads(capsys.readouterr().out)["status"] == "hit_fixed_boundary"
    assert main(["simulate", "square_three_fixed_sides", "--y0", "nan", "--theta", "0",
                 "--bevel", "left", "--depth", "0.05"]) == 2
    assert "plan.y0" in capsys.readouterr().err
    assert main(["simulate", "no_such_scene.yaml", *ARGS]) == 2
    assert main(["simulate", "square_three_fixed_sides", *ARGS, "--fidelity", "ultra"]) == 2


def test_fidelity_levels_from_the_command_line(capsys):
    assert main(["simulate", "square_three_fixed_sides", *ARGS, "--fidelity", "fast",
                 "--json"]) == 0
    fast = json.loads(capsys.readouterr().out)
    assert main(["simulate", "square_three_fixed_sides", *ARGS, "--json"]) == 0
    balanced = json.loads(capsys.readouterr().out)
    assert fast["elements"] < balanced["elements"]
    assert np.hypot(*(np.subtract(fast["tip"], balanced["tip"]))) < 2e-3


def test_error_estimate_from_the_command_line(capsys):
    """--error-estimate: the Richardson arithmetic on the plan at fast*2, fast and balanced."""
    assert main(["simulate", "square_three_fixed_sides", *ARGS, "--error-estimate",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    est = out["error_estimate"]
    assert est["level"] == "balanced" and est["coarser"] == ["fast*2", "fast"]
    scene = load_scene(find_scene("square_three_fixed_sides"))
    plan = InsertionPlan(0.0, 0.05, "right", 0.05)
    tips = [fidelity.level_simulator(scene, fidelity.ladder_level(i)).simulate_path(
        plan.y0, plan.theta, plan.bevel, plan.depth).path[-1] for i in (-1, 0, 1)]
    np.testing.assert_allclose(tips[2], out["tip"], atol=1e-12)
    r = richardson.richardson(*tips)
    if r.trusted and r.order <= fidelity.ASYMPTOTIC_ORDER_FACTOR * fidelity.FORMAL_ORDER:
        # the observed order, capped at the formal order
        q = min(r.order, fidelity.FORMAL_ORDER)
        expect = fidelity.ESTIMATE_SAFETY_OBSERVED * richardson.error_estimate(
            tips[1], tips[2], q)
    else:
        expect = fidelity.ESTIMATE_SAFETY_UNOBSERVED * max(r.differences[0], r.differences[1])
    assert est["tip_error_bound"] == pytest.approx(expect, rel=1e-9)
    assert main(["simulate", "square_three_fixed_sides", *ARGS, "--fidelity", "kinematic",
                 "--error-estimate"]) == 2
