"""Bad command-line options: one-line errors, exit code 2, checked before any work, no files.

Issue 18's CLI cases: output formats checked up front (``--png x.xyz`` for mesh, plan and
simulate), ``--png`` to an existing directory refused, no directory created, ``simulate --depth
0 --animate a.gif`` without a traceback, ``simulate --theta`` limited to ±45° like the planner,
YAML and scene errors printed as one line; and every fidelity name through the factory.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from needle_planner.cli.main import main
from needle_planner.core import fidelity
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.scene import default_scene_path, find_scene, load_scene

SQUARE = "square_three_fixed_sides"
SIM = ["--y0", "0.0", "--theta", "0.05", "--bevel", "right", "--depth", "0.05"]
#: a refused option is refused before the scene is meshed or anything simulated [s]
FAST_S = 2.0


def one_line_error(capsys, argv: list[str]) -> str:
    """Run ``argv``; assert exit 2 quickly and exactly one stderr line; return that line."""
    t0 = time.perf_counter()
    code = main(argv)
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert elapsed < FAST_S, f"{argv}: refused after {elapsed:.2f} s"
    return lines[0]


@pytest.mark.parametrize("command", [
    ["mesh", SQUARE],
    ["plan", str(default_scene_path()), "--fidelity", "kinematic"],
    ["simulate", SQUARE, *SIM],
])
def test_png_format_is_checked_up_front(capsys, tmp_path, command) -> None:
    out = tmp_path / "x.xyz"
    line = one_line_error(capsys, [*command, "--png", str(out)])
    assert "--png" in line and ".png" in line
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", [
    ["mesh", SQUARE],
    ["simulate", SQUARE, *SIM],
])
def test_png_to_an_existing_directory_is_refused(capsys, tmp_path, command) -> None:
    target = tmp_path / "figures.png"
    target.mkdir()
    line = one_line_error(capsys, [*command, "--png", str(target)])
    assert "directory" in line
    assert list(target.iterdir()) == [] and not (tmp_path / "figures.png.png").exists()


def test_no_directory_is_created(capsys, tmp_path) -> None:
    missing = tmp_path / "no" / "such" / "dir" / "mesh.png"
    line = one_line_error(capsys, ["mesh", SQUARE, "--png", str(missing)])
    assert "does not exist" in line
    assert not (tmp_path / "no").exists()


def test_animate_format_is_checked_up_front(capsys, tmp_path) -> None:
    out = tmp_path / "a.mp4"
    line = one_line_error(capsys, ["simulate", SQUARE, *SIM, "--animate", str(out)])
    assert "--animate" in line and ".gif" in line
    assert not out.exists()


def test_depth_zero_animation_is_a_one_line_error(capsys, tmp_path) -> None:
    gif = tmp_path / "a.gif"
    argv = ["simulate", SQUARE, "--y0", "0.0", "--theta", "0.0", "--bevel", "left",
            "--depth", "0", "--animate", str(gif)]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert len(err.strip().split("\n")) == 1 and "nothing to animate" in err
    assert not gif.exists()


@pytest.mark.parametrize("theta, degrees", [
    ("100", True), ("-45.5", True), (str(math.radians(46.0)), False), ("nan", False),
])
def test_simulate_theta_is_limited_like_the_planner(capsys, theta, degrees) -> None:
    argv = ["simulate", SQUARE, "--y0", "0.0", "--theta", theta, "--bevel", "left",
            "--depth", "0.02"] + (["--degrees"] if degrees else [])
    line = one_line_error(capsys, argv)
    assert "--theta" in line and "45" in line


def test_simulate_theta_at_the_limit_runs(capsys) -> None:
    argv = ["simulate", SQUARE, "--y0", "0.0", "--theta", "45", "--degrees", "--bevel",
            "left", "--depth", "0.01", "--json", "--fidelity", "kinematic"]
    assert main(argv) in (0, 1)
    out = json.loads(capsys.readouterr().out)
    assert out["plan"]["theta"] == pytest.approx(math.pi / 4, rel=1e-15)


@pytest.mark.parametrize("text", [
    "name: x\ntissue: [1, 2\n  boundary: :\n",  # YAML syntax error (several lines from yaml)
    "name: x\ntissue:\n  boundary: [[0, 0], [1, 0]]\n",  # a scene error
    "- just\n- a list\n",
])
def test_scene_file_errors_are_one_line(capsys, tmp_path, text) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    for command in (["mesh", str(f)], ["simulate", str(f), *SIM],
                    ["plan", str(f), "--fidelity", "kinematic"]):
        one_line_error(capsys, command)


def test_usage_errors_are_one_line(capsys) -> None:
    line = one_line_error(capsys, ["plan", SQUARE, "--fidelity", "ultra"])
    assert "--fidelity" in line and "auto" in line  # the choices come from FIDELITY_NAMES
    one_line_error(capsys, ["simulate", SQUARE, "--y0", "0"])  # missing required options
    one_line_error(capsys, ["simulate", SQUARE, *SIM, "--depth", "inf"])
    one_line_error(capsys, ["simulate", SQUARE, *SIM, "--frames", "-3"])


def test_help_lists_every_fidelity_name(capsys) -> None:
    for command in ("plan", "simulate"):
        assert main([command, "--help"]) == 0
        text = " ".join(capsys.readouterr().out.split())
        for name in fidelity.FIDELITY_NAMES:
            assert name in text, (command, name)


def test_simulate_kinematic_is_the_factory_model(capsys) -> None:
    """``simulate --fidelity kinematic`` plays the constant-curvature model (rigid tissue)."""
    assert main(["simulate", SQUARE, *SIM, "--fidelity", "kinematic", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    scene = load_scene(find_scene(SQUARE))
    ref = KinematicSimulator.from_scene(scene).simulate_path(0.0, 0.05, "right", 0.05)
    np.testing.assert_allclose(out["tip"], ref.path[-1], atol=1e-15)
    np.testing.assert_allclose(out["tip_world"], ref.path[-1], atol=1e-15)  # rigid tissue
    assert out["max_displacement"] == 0.0 and out["elements"] == 0
    assert out["integrator"] == "kinematic"


def test_plan_auto_is_accepted_and_resolved(capsys) -> None:
    """``plan --fidelity auto`` resolves through the factory within the planning budget."""
    code = main(["plan", str(default_scene_path()), "--fidelity", "auto", "--max-time",
                 "1e-6", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1)
    assert out["fidelity"] == "auto"
    assert out["fidelity_level"] in fidelity.LEVEL_ORDER
