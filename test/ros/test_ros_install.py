"""The colcon install tree: executables where `ros2 run` looks, share files, importable msgs."""

from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
INSTALL = ROOT / "install"
LIB = INSTALL / "needle_planner" / "lib" / "needle_planner"
SHARE = INSTALL / "needle_planner" / "share" / "needle_planner"


@pytest.mark.parametrize("name", ["planner_node", "simulation_node", "needle-planner"])
def test_executables_are_installed_in_lib_package(name):
    exe = LIB / name
    assert exe.is_file() and os.access(exe, os.X_OK), f"{exe} missing (run `make setup`)"


def test_share_holds_marker_package_xml_config_launch_and_rviz():
    index = INSTALL / "needle_planner" / "share" / "ament_index" / "resource_index"
    assert (index / "packages" / "needle_planner").is_file()
    for rel in ("package.xml", "config/planner.yaml", "config/simulation.yaml",
                "config/scenes/prostate_biopsy_axial.yaml", "launch/needle_planner.launch.py",
                "rviz/needle_planner.rviz"):
        assert (SHARE / rel).is_file(), rel
    msgs = INSTALL / "needle_planner_msgs" / "share" / "needle_planner_msgs"
    for rel in ("msg/InsertionPlan.msg", "msg/InsertionLimits.msg", "srv/PlanInsertion.srv",
                "srv/ExecutePlan.srv", "action/PlanInsertion.action"):
        assert (msgs / rel).is_file(), rel


def test_msgs_import_after_sourcing_install_setup():
    """`source install/setup.bash` alone (plus the venv) gives importable interfaces."""
    script = (
        f"source {INSTALL / 'setup.bash'} && {sys.executable} -c "
        "'from needle_planner_msgs.srv import PlanInsertion, ExecutePlan; "
        "from needle_planner_msgs.action import PlanInsertion as A; "
        "print(PlanInsertion.Response.SUCCESS, A.Feedback().iteration)'"
    )
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH")}
    out = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "0"]


def test_error_codes_equal_the_core_plan_status_values():
    from needle_planner_msgs.srv import PlanInsertion

    from needle_planner.core.planning import PlanStatus

    for status in PlanStatus:
        assert getattr(PlanInsertion.Response, status.name) == status.value, status
    assert PlanInsertion.Response.UNKNOWN == 0
    assert PlanInsertion.Response().error_code == PlanInsertion.Response.UNKNOWN


@pytest.mark.parametrize("name", ["planner_node", "simulation_node"])
def test_installed_node_starts_and_stops_cleanly(name, tmp_path):
    log = tmp_path / f"{name}.log"
    with open(log, "w", encoding="utf-8") as handle:
        proc = subprocess.Popen(
            [str(LIB / name), "--ros-args", "-p", "scene_file:=/nonexistent.yaml"],
            stdout=handle, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and f"{name} ready" not in log.read_text():
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)
        text = log.read_text()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=20)
    assert f"{name} ready" in text, text
    assert "could not be loaded" in text
    assert code == 0, log.read_text()


def test_launch_file_starts_both_installed_executables_with_their_yaml():
    tree = ast.parse((ROOT / "launch" / "needle_planner.launch.py").read_text())
    names = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)}
    assert {"planner_node", "simulation_node", "planner.yaml", "simulation.yaml"} <= names
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert "generate_launch_description" in functions


def test_needle_planner_is_on_path_after_the_readme_set_up(tmp_path):
    """A fresh shell, `source scripts/env.sh` (README), then `needle-planner` from anywhere."""
    script = (f"source {ROOT / 'scripts' / 'env.sh'} && cd {tmp_path} && "
              "command -v needle-planner && needle-planner --help")
    env = {"HOME": os.environ.get("HOME", "/root"), "PATH": "/usr/bin:/bin"}
    out = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    where, rest = out.stdout.split("\n", 1)
    assert Path(where) == INSTALL / "needle_planner" / "bin" / "needle-planner"
    assert Path(where).resolve() == (LIB / "needle-planner").resolve()
    assert "usage: needle-planner" in rest


def test_default_scene_of_the_nodes_is_the_installed_share():
    from needle_planner.nodes.scene_node import installed_default_scene

    path = installed_default_scene()
    assert path == SHARE / "config" / "scenes" / "prostate_biopsy_axial.yaml"
    assert path.is_file()


#: third-party rosdep keys of package.xml, each checked in ros/rosdistro rosdep/python.yaml to
#: resolve on Ubuntu 24.04 (apt package of the same name; python3-triangle-pip: pip)
CHECKED_ROSDEP_KEYS = {
    "python3-numpy", "python3-scipy", "python3-numba", "python3-shapely",
    "python3-triangle-pip", "python3-yaml", "python3-matplotlib", "python3-pil",
    "python3-pytest", "python3-hypothesis",
}


#: core requirements rosdistro has no key for (checked): installed with pip
PIP_ONLY = {"dask", "distributed"}


def test_package_xml_declares_only_checked_rosdep_keys_and_every_core_dependency():
    import xml.etree.ElementTree as ET

    text = (ROOT / "package.xml").read_text(encoding="utf-8")
    root = ET.fromstring(text)
    keys = {e.text for e in root if e.tag.endswith("depend") and e.text.startswith("python3-")}
    assert keys <= CHECKED_ROSDEP_KEYS, keys - CHECKED_ROSDEP_KEYS
    lines = (ROOT / "requirements" / "core.txt").read_text(encoding="utf-8").splitlines()
    core = [line.split("#")[0].strip() for line in lines]
    names = {"pyyaml": "yaml", "pillow": "pil", "llvmlite": "numba"}  # llvmlite: numba's
    for req in (r.split("=")[0].split("<")[0].split(">")[0].lower() for r in core if r):
        if req in PIP_ONLY:  # no rosdep key: package.xml must say how to install it
            assert f"{req}" in text and "pip only" in text, req
            continue
        key = f"python3-{names.get(req, req)}"
        assert key in keys or f"{key}-pip" in keys, f"{req} has no rosdep key in package.xml"
