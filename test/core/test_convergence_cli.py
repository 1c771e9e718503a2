"""``needle-planner convergence`` (cli/convergence_cmd.py) on a very coarse scene."""

from __future__ import annotations

import argparse
import csv
import json

import pytest
import yaml
from insertion_scenes import scene_dict

from needle_planner.cli import convergence_cmd, options
from needle_planner.core.errors import InvalidRequestError

VERY_COARSE = {"mesh": {"kind": "triangle", "max_element_area": 1.0e-4, "min_angle": 28.0}}


def _parse(argv):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    convergence_cmd.add_parser(sub)
    return parser.parse_args(["convergence", *argv])


def test_parse_plan_and_its_errors():
    plan = options.insertion_plan("0.001,-0.1,right,0.03", "--plans")
    assert (plan.y0, plan.theta, plan.bevel, plan.depth) == (0.001, -0.1, "right", 0.03)
    for bad, what in (("0,0,left", "Y0,THETA,BEVEL,D"), ("a,0,left,0.03", "numbers"),
                      ("0,0,left,-1", "depth"), ("0,2.0,left,0.03", "45"),
                      ("0,0,up,0.03", "bevel")):
        with pytest.raises(InvalidRequestError, match=what):
            options.insertion_plan(bad, "--plans")


def test_output_options_checked_before_any_simulation(tmp_path):
    args = _parse([str(tmp_path / "missing.yaml"), "--csv", str(tmp_path / "no" / "x.csv")])
    with pytest.raises(InvalidRequestError, match="--csv"):
        convergence_cmd.run(args)


def test_command_prints_and_writes_the_study(tmp_path, capsys):
    scene_file = tmp_path / "coarse.yaml"
    scene_file.write_text(yaml.safe_dump(scene_dict(**VERY_COARSE)))
    out_csv, out_json = tmp_path / "c.csv", tmp_path / "c.json"
    args = _parse([str(scene_file), "--plans", "0.0,0.0,left,0.03", "--no-sensitivities",
                   "--csv", str(out_csv), "--json", str(out_json)])
    assert convergence_cmd.run(args) == 0
    text = capsys.readouterr().out
    for level in ("fast", "balanced", "accurate", "reference", "refined"):
        assert level in text
    with open(out_csv, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["level"] for r in rows] == ["fast", "balanced", "accurate", "reference",
                                          "refined"]
    nodes = [int(r["nodes"]) for r in rows]
    assert nodes == sorted(nodes) and nodes[0] < nodes[-1]
    assert float(rows[-1]["error_vs_refined_m"]) == 0.0
    data = json.loads(out_json.read_text())
    (plan,) = data["plans"]
    assert plan["plan"] == [0.0, 0.0, "left", 0.03]
    assert len(plan["tip_orders"]) == 3
    assert data["settings"]["refined"]["mesh_area_factor"] == pytest.approx(1 / 64)
