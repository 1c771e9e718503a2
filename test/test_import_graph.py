"""The import graph of needle_planner: every module imports, no cycle, the core reads bottom-up.

The graph is built from the module-top import statements (AST; imports inside functions are
not edges: only matplotlib is imported lazily, in render paths). The layers of the core, from
the bottom (``docs/design.md`` draws the same graph):

contract → scene/mesh/FEM → needle model → insertion → fidelity → planning → analysis

with ``render`` a leaf used by the CLI and the analysis, and the CLI and the ROS nodes on top.
A module may import its own layer or lower ones only; a new core module must be given a layer
here (and in the design document) before this test passes.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "needle_planner"

#: layer of every core module (and of the packages above it), bottom = 0
LAYERS: dict[str, int] = {
    # contract
    "needle_planner": 0,
    "needle_planner.core": 0,
    "needle_planner.core.errors": 0,
    "needle_planner.core.work_bounds": 0,
    "needle_planner.core.geometry": 0,
    "needle_planner.core.paths": 0,
    "needle_planner.core.richardson": 0,  # error-estimate arithmetic, numpy only
    "needle_planner.core.parallel": 0,  # the lock of numba's parallel kernels
    # scene, mesh, FEM
    "needle_planner.core.scene_io": 1,
    "needle_planner.core.scene": 1,
    "needle_planner.core.mesh": 1,
    "needle_planner.core.locate": 1,
    "needle_planner.core.elements": 1,  # element shape functions and quadrature, numpy only
    "needle_planner.core.fem": 1,
    "needle_planner.core.sparse_inverse": 1,  # K^-1 entries from fem's factorization, numba
    "needle_planner.core.integrators": 1,
    # needle model
    "needle_planner.core.contact_disk": 2,  # how a needle force is spread, numpy only
    "needle_planner.core.cutting": 2,
    "needle_planner.core.friction": 2,
    "needle_planner.core.needle_coupling": 2,
    "needle_planner.core.kinematic": 2,
    # insertion
    "needle_planner.core.insertion_fast": 3,
    "needle_planner.core.insertion": 3,
    "needle_planner.core.plan_corridor": 3,  # a model per plan, above the insertion
    # fidelity
    "needle_planner.core.fidelity": 4,
    # planning (the package and the penalty objective it optimizes)
    "needle_planner.core.penalty": 5,
    "needle_planner.core.planning": 5,
    # render: a leaf, above the core's computations
    "needle_planner.core.render": 6,
    # analysis, CLI, nodes
    "needle_planner.analysis": 7,
    "needle_planner.cli": 8,
    "needle_planner.nodes": 9,
}
LAYER_NAMES = ("contract", "scene/mesh/FEM", "needle model", "insertion", "fidelity",
               "planning", "render", "analysis", "cli", "nodes")


def module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, pathlib.Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


#: packages whose layer is their own only (their modules are listed one by one)
EXACT_ONLY = {"needle_planner", "needle_planner.core"}


def layer_of(module: str) -> int:
    """Layer of a module: its own entry, else that of its nearest listed package."""
    parts = module.split(".")
    for k in range(len(parts), 0, -1):
        key = ".".join(parts[:k])
        if key in LAYERS and (k == len(parts) or key not in EXACT_ONLY):
            return LAYERS[key]
    raise KeyError(module)


def _top_level_imports(tree: ast.Module) -> list[ast.stmt]:
    """Import statements executed at import time (module body, incl. top-level if/try)."""
    out: list[ast.stmt] = []
    stack: list[ast.stmt] = list(tree.body)
    while stack:
        node = stack.pop(0)
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        elif isinstance(node, (ast.If, ast.Try)):
            for field in ("body", "orelse", "finalbody"):
                stack.extend(getattr(node, field, []))
            for handler in getattr(node, "handlers", []):
                stack.extend(handler.body)
    return out


def import_graph() -> dict[str, set[str]]:
    """``module -> {needle_planner modules it imports at module top}``."""
    modules = all_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()
        for node in _top_level_imports(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                # "from pkg import sub" imports the submodule pkg.sub when there is one
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                           for a in node.names]
            for t in targets:
                if t.split(".")[0] != "needle_planner":
                    continue
                while t not in modules and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        colour[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if colour.get(v) == 1:
                return stack[stack.index(v):] + [v]
            if colour.get(v) is None:
                found = visit(v)
                if found:
                    return found
        stack.pop()
        colour[u] = 2
        return None

    for u in sorted(graph):
        if colour.get(u) is None:
            found = visit(u)
            if found:
                return found
    return None


def test_every_core_module_has_a_layer() -> None:
    missing = []
    for m in all_modules():
        try:
            layer_of(m)
        except KeyError:
            missing.append(m)
    assert not missing, f"give these modules a layer here and in docs/design.md: {missing}"


def test_import_graph_is_acyclic() -> None:
    cycle = find_cycle(import_graph())
    assert cycle is None, " -> ".join(cycle)


def test_the_cycle_finder_finds_cycles() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_core_reads_bottom_up() -> None:
    """Every import points to the importer's own layer or a lower one."""
    bad = []
    for mod, deps in import_graph().items():
        for dep in deps:
            if layer_of(dep) > layer_of(mod):
                bad.append(f"{mod} ({LAYER_NAMES[layer_of(mod)]}) imports {dep} "
                           f"({LAYER_NAMES[layer_of(dep)]})")
    assert not bad, "\n".join(sorted(bad))


def test_core_never_imports_analysis_cli_or_nodes() -> None:
    above = ("needle_planner.analysis", "needle_planner.cli", "needle_planner.nodes")
    bad = [(m, d) for m, deps in import_graph().items() if m.startswith("needle_planner.core")
           for d in deps if d.startswith(above)]
    assert not bad, bad


def test_render_is_a_leaf_of_the_core() -> None:
    users = {m for m, deps in import_graph().items() if "needle_planner.core.render" in deps}
    assert all(not m.startswith("needle_planner.core") for m in users), users


def test_the_graph_builder_sees_the_known_edges() -> None:
    g = import_graph()
    assert "needle_planner.core.paths" in g["needle_planner.core.kinematic"]
    assert "needle_planner.core.planning.default" in g["needle_planner.core.planning"]
    assert "needle_planner.core.fidelity" in g["needle_planner.core.planning"]
    assert "needle_planner.analysis.tradeoff" in g["needle_planner.cli.tradeoff_cmd"]


def test_every_module_imports_in_a_fresh_interpreter() -> None:
    """Import every module (nodes only when rclpy is importable) in a new interpreter."""
    names = [m for m in all_modules() if not m.startswith("needle_planner.nodes")]
    ros = importlib.util.find_spec("rclpy") is not None
    if ros:
        names += [m for m in all_modules() if m.startswith("needle_planner.nodes")]
    code = (
        "import importlib, json, sys\n"
        "failed = {}\n"
        "for name in json.loads(sys.argv[1]):\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception as exc:\n"
        "        failed[name] = f'{type(exc).__name__}: {exc}'\n"
        "print(json.dumps(failed))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(names)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    failed = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not failed, failed
    if not ros:
        pytest.skip("rclpy not importable: the nodes were not imported (core, analysis, cli were)")
