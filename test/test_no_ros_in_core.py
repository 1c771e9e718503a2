"""The core (needle_planner/core) never imports ROS: neither rclpy nor any message package."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "needle_planner" / "core"

#: top-level module names that belong to ROS 2 (client libraries, middleware, interfaces)
ROS_ROOTS = {
    "rclpy", "rcl_interfaces", "rosidl_runtime_py", "rosidl_parser", "rmw", "launch",
    "launch_ros", "ament_index_python", "builtin_interfaces", "std_msgs", "std_srvs",
    "geometry_msgs", "nav_msgs", "visualization_msgs", "sensor_msgs", "action_msgs",
    "needle_planner_msgs", "unique_identifier_msgs", "tf2_ros", "message_filters",
}


def is_ros_module(name: str) -> bool:
    """True for a ROS 2 module name (by top-level package, or a ``*_msgs``/``*_srvs``)."""
    root = name.split(".")[0]
    return root in ROS_ROOTS or root.endswith(("_msgs", "_srvs", "_interfaces")) or (
        root.startswith(("rcl", "rosidl", "rmw"))
    )


def imported_modules(source: str, filename: str) -> list[tuple[int, str]]:
    """Every module named by an import statement or ``importlib.import_module("...")`` call."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif (
            isinstance(node, ast.Call)
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and (
                (isinstance(node.func, ast.Name) and node.func.id == "__import__")
                or (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
            )
        ):
            found.append((node.lineno, node.args[0].value))
    return found


def test_detector_recognises_ros_imports() -> None:
    source = (
        "import os\nimport rclpy.node\nfrom geometry_msgs.msg import Point\n"
        "from . import geometry\nimportlib.import_module('needle_planner_msgs.srv')\n"
        "import numpy as np\n"
    )
    flagged = [name for _, name in imported_modules(source, "<probe>") if is_ros_module(name)]
    assert flagged == ["rclpy.node", "geometry_msgs.msg", "needle_planner_msgs.srv"]


def test_no_ros_import_statement_in_core_sources() -> None:
    files = sorted(CORE.rglob("*.py"))
    assert (CORE / "__init__.py") in files
    offending = [
        f"{path.relative_to(ROOT)}:{line}: {name}"
        for path in files
        for line, name in imported_modules(path.read_text(encoding="utf-8"), str(path))
        if is_ros_module(name)
    ]
    assert not offending, "the core must not import ROS:\n" + "\n".join(offending)


def test_importing_every_core_module_loads_no_ros_module() -> None:
    modules = sorted(
        "needle_planner.core" + (
            "." + ".".join(p.relative_to(CORE).with_suffix("").parts)
            if p.name != "__init__.py" else ""
        )
        for p in CORE.rglob("*.py")
    )
    script = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "needle_planner.core" in loaded
    ros_loaded = [name for name in loaded if is_ros_module(name)]
    assert not ros_loaded, f"importing the core loaded ROS modules: {ros_loaded}"
