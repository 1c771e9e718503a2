"""``needle-planner plan``: JSON contract, exit codes, overrides and the PNG."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from needle_planner.cli.main import main
from needle_planner.core.scene import default_scene_path, load_scene

SCENE = str(default_scene_path())


def run_json(capsys, *extra: str) -> tuple[int, dict]:
    code = main(["plan", SCENE, "--fidelity", "kinematic", "--json", *extra])
    out = capsys.readouterr().out
    return code, json.loads(out)


def test_json_has_the_contract_keys_and_a_verified_plan(capsys) -> None:
    code, out = run_json(capsys)
    assert code == 0
    for key in ("status", "feasible", "plan", "tip_error", "min_clearance", "path",
                "simulations", "wall_time_s", "straight_reachable"):
        assert key in out
    assert out["status"] == "SUCCESS" and out["feasible"] is True
    assert set(out["plan"]) == {"y0", "theta", "bevel", "d", "flip_depths"}
    assert out["plan"]["flip_depths"] == []  # the fixed-bevel plan (no --max-flips)
    scene = load_scene(SCENE)
    lim = scene.insertion
    p = out["plan"]
    assert lim.y_min <= p["y0"] <= lim.y_max and lim.theta_min <= p["theta"] <= lim.theta_max
    assert 0 < p["d"] <= lim.d_max
    path = np.array(out["path"])
    assert path.shape[1] == 2
    # the reported tip error is that of the path's last point
    tip_err = float(np.hypot(*(path[-1] - scene.target)))
    assert out["tip_error"] == pytest.approx(tip_err, rel=1e-9)
    assert out["tip_error"] <= scene.tolerances.target
    assert out["straight_reachable"] is False  # the scene is built so only a curve reaches it
    assert set(out["per_bevel"]) == {"left", "right"}
    # issue 13 fields: the kinematic model is exact at any depth (bound 0), verified there
    assert out["verified_fidelity"] == "kinematic"
    assert out["tip_error_bound"] == 0.0 and out["clearance_bound"] == 0.0
    assert out["tip_error"] + out["tip_error_bound"] <= scene.tolerances.target
    assert isinstance(out["robust"], bool) and out["corner_simulations"] == 4
    assert out["worst_perturbed_tip_error"] >= 0.0
    if out["robust"]:
        assert out["worst_perturbed_tip_error"] <= scene.tolerances.target
    for v in out["per_bevel"].values():
        assert v["verified_fidelity"] == "kinematic" and v["tip_error_bound"] == 0.0


def test_precision_options_set_the_corners(capsys) -> None:
    code, out = run_json(capsys, "--y0-precision", "0", "--theta-precision", "0")
    assert code == 0 and out["robust"] is None and out["corner_simulations"] == 0
    for option, value in (("--y0-precision", "-1e-4"), ("--theta-precision", "nan")):
        code = main(["plan", SCENE, "--fidelity", "kinematic", "--json", option, value])
        assert code == 2 and option in capsys.readouterr().err


def test_bevel_target_and_method_overrides(capsys) -> None:
    code, out = run_json(capsys, "--bevel", "left", "--method", "paper")
    assert code == 0 and out["plan"]["bevel"] == "left" and out["method"] == "paper"
    assert list(out["per_bevel"]) == ["left"]
    # 4 problems x 10 iterations, one to imply d, one verification: 42 simulations asked for,
    # 11 distinct plans (the request's memo does not simulate a plan again)
    assert out["simulations"] == 11 and out["iterations"] == 40
    # a target outside the tissue is an invalid request: exit code 2, status named
    code, out = run_json(capsys, "--target", "0.5", "0.05")
    assert code == 2 and out["status"] == "INVALID_TARGET_OUTSIDE_TISSUE"
    assert out["plan"] is None and out["feasible"] is False
    # a reachable-looking target next to the pubic arch that no plan reaches: exit code 1
    code, out = run_json(capsys, "--target", "0.005", "0.05", "--bevel", "left")
    assert code == 1 and out["status"] == "INFEASIBLE" and out["violated"]
    assert out["min_clearance"] is None or math.isfinite(out["min_clearance"])


def test_text_output_and_png(tmp_path, capsys) -> None:
    png = tmp_path / "plan.png"
    code = main(["plan", SCENE, "--fidelity", "kinematic", "--png", str(png)])
    text = capsys.readouterr().out
    assert code == 0
    assert "status: SUCCESS" in text and "left" in text and "right" in text
    with Image.open(png) as im:
        assert im.size[0] > 200 and im.size[1] > 200
        pixels = np.asarray(im.convert("RGB"), dtype=float)
    assert pixels.std() > 10.0  # something was drawn


def test_unknown_fidelity_is_a_usage_error(capsys) -> None:
    code = main(["plan", SCENE, "--fidelity", "no-such-level", "--json"])
    assert code == 2
    assert "fidelity" in capsys.readouterr().err
