"""``needle-planner robustness`` (called through its module: registered by cli.main later)."""

from __future__ import annotations

import argparse
import json

import pytest
import yaml
from test_uncertainty_scenes import PLAN, box_scene

from needle_planner.cli import robustness_cmd
from needle_planner.core.errors import InvalidRequestError, InvalidSceneError
from needle_planner.core.scene import save_scene

BLOCK = {"entry": {"theta": {"distribution": "normal", "std": 0.015}}}


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="needle-planner")
    sub = parser.add_subparsers(dest="command", required=True)
    robustness_cmd.add_parser(sub)
    return robustness_cmd.run(parser.parse_args(["robustness", *argv]))


@pytest.fixture()
def scene_file(tmp_path):
    path = tmp_path / "box.yaml"
    save_scene(box_scene(10.0, BLOCK), path)
    return path


def plan_arg() -> str:
    return ",".join(str(v) for v in PLAN)


def test_json_estimate_and_png(scene_file, tmp_path, capsys) -> None:
    png = tmp_path / "p.png"
    code = run([str(scene_file), "--plan", plan_arg(), "--samples", "300", "--seed", "2",
                "--fidelity", "kinematic", "--json", "--png", str(png)])
    assert code == 0
    out = capsys.readouterr()
    data = json.loads(out.out)
    assert data["samples"] == 300 and data["method"] == "monte_carlo"
    lo, hi = data["interval"]
    assert lo <= data["success_probability"] <= hi
    assert len(data["per_sample"]["tip_error"]) == 300
    assert data["parameters"] == ["entry.theta"]
    assert "samples: [" in out.err  # progress bar on stderr
    assert png.stat().st_size > 10_000


def test_text_degrees_qmc_and_uncertainty_file(tmp_path, capsys) -> None:
    path = tmp_path / "plain.yaml"
    save_scene(box_scene(10.0), path)  # no block in the scene
    block = tmp_path / "block.yaml"
    block.write_text(yaml.safe_dump({"uncertainty": BLOCK}))
    y0, theta, bevel, d = PLAN
    code = run([str(path), "--plan", f"{y0},{theta * 57.29577951308232},{bevel},{d}",
                "--degrees", "--samples", "256", "--qmc", "--fidelity", "kinematic",
                "--uncertainty", str(block), "--no-progress"])
    assert code == 0
    out = capsys.readouterr()
    assert "success probability:" in out.out and "sobol" in out.out
    assert out.err == ""


@pytest.mark.parametrize("plan", ["0.0,0.1,left", "0.0,x,left,0.05", "0.0,0.1,up,0.05",
                                  "0.0,1.2,left,0.05", "0.0,0.1,left,-0.01"])
def test_bad_plan_is_refused_by_option(scene_file, plan: str) -> None:
    with pytest.raises(InvalidRequestError) as info:
        run([str(scene_file), "--plan", plan, "--fidelity", "kinematic"])
    assert info.value.key_path == "--plan"


def test_bad_uncertainty_file_is_refused_by_key(scene_file, tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"entry": {"theta": {"distribution": "normal",
                                                       "std": -1.0}}}))
    with pytest.raises(InvalidSceneError) as info:
        run([str(scene_file), "--plan", plan_arg(), "--uncertainty", str(bad)])
    assert info.value.key_path == "uncertainty.entry.theta.std"


def test_min_success_json(scene_file, capsys) -> None:
    code = run([str(scene_file), "--min-success", "0.5", "--samples", "200",
                "--fidelity", "kinematic", "--screen-fidelity", "kinematic", "--json",
                "--no-progress"])
    data = json.loads(capsys.readouterr().out)
    assert code == (0 if data["status"] == "SUCCESS" else 1)
    assert data["candidates"][0]["target_factor"] == 1.0
    if data["status"] == "SUCCESS":
        assert data["success_probability"] >= 0.5
