"""Property-based tests of the scene entry points and the mesh builder (issue 8).

``scene_from_dict`` / ``load_scene`` take anything: a scene, or an :class:`InvalidSceneError`
naming the key path and value of the problem. YAML is read with ``safe_load`` (python tags are
refused and never executed). ``build_mesh`` returns a valid mesh no larger than
``mesh.max_nodes`` or refuses up front with :class:`ModelTooLargeError`.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from typing import Any

import numpy as np
import pytest
import shapely
import yaml
from hypothesis import event, given, note, settings
from hypothesis import strategies as st
from strategies import (
    BIG_INT,
    PROFILE,
    base_scene,
    examples,
    floats_in,
    key_path_text,
    mutated_scene,
    valid_scene_dict,
    yaml_with_aliases,
)

from needle_planner.core import scene as sc
from needle_planner.core.errors import InvalidSceneError, ModelTooLargeError, NeedlePlannerError
from needle_planner.core.geometry import polygon_signed_area
from needle_planner.core.mesh import build_mesh, element_signed_areas, estimate_node_count
from needle_planner.core.scene_io import parse_scene_yaml
from needle_planner.core.work_bounds import MAX_YAML_NODES, SceneTooLargeError


def _walk_finite(obj, where: str = "scene") -> None:
    """Every float and array inside a (nested) frozen scene dataclass is finite."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            _walk_finite(getattr(obj, f.name), f"{where}.{f.name}")
    elif isinstance(obj, (tuple, list)):
        for i, v in enumerate(obj):
            _walk_finite(v, f"{where}[{i}]")
    elif isinstance(obj, np.ndarray):
        assert np.all(np.isfinite(obj)), where
    elif isinstance(obj, float):
        assert math.isfinite(obj), where


def _top(key_path: str) -> str:
    return key_path.split(".")[0].split("[")[0]


# --------------------------------------------------------------------------------------------
# scene_from_dict
# --------------------------------------------------------------------------------------------
def test_base_scene_of_the_strategies_is_valid():
    s = sc.scene_from_dict(base_scene())
    assert s.name == "fuzz_square" and len(s.tissue.regions) == 2 and len(s.obstacles) == 1


@given(mutated_scene())
def test_mutated_scene_is_a_valid_scene_or_a_documented_error(d_edited):
    d, edited = d_edited
    note(f"edited: {[key_path_text(p) for p in edited]}")
    try:
        s = sc.scene_from_dict(d)
    except InvalidSceneError as exc:
        event("refused")
        assert isinstance(exc.key_path, str)
        assert str(exc).startswith(f"{exc.key_path}: ")
        # the error is in a block that was edited (a boundary edit can surface in the mesh
        # block, whose regular-grid and spacing checks depend on the boundary)
        blocks = {key_path_text(p[:1]) for p in edited}
        if "tissue" in blocks:
            blocks.add("mesh")
        assert _top(exc.key_path) in blocks | {""}, (exc.key_path, blocks)
        return
    event("accepted")
    _walk_finite(s)
    for poly in [s.tissue.boundary, *(r.polygon for r in s.tissue.regions), *s.obstacles]:
        assert polygon_signed_area(poly) > 0.0
    # an accepted scene round-trips exactly
    d2 = sc.scene_to_dict(s)
    assert sc.scene_to_dict(sc.scene_from_dict(d2)) == d2


@given(st.one_of(st.none(), st.integers(), st.text(max_size=10), st.lists(st.integers()),
                 st.binary(max_size=10), st.floats()))
def test_not_a_mapping_is_refused(value):
    with pytest.raises(InvalidSceneError) as info:
        sc.scene_from_dict(value)
    assert info.value.key_path == "<scene>"


@pytest.mark.parametrize("block", ["needle", "insertion", "tissue.material", "tolerances"])
def test_integer_beyond_float_range_in_any_number_field(block):
    # fuzz finding (fixed): float(10**400) raised OverflowError out of scene._number
    d = base_scene()
    node = d
    for p in block.split("."):
        node = node[p]
    key = next(iter(node))
    node[key] = BIG_INT
    with pytest.raises(InvalidSceneError) as info:
        sc.scene_from_dict(d)
    assert info.value.key_path == f"{block}.{key}"


# --------------------------------------------------------------------------------------------
# load_scene: files
# --------------------------------------------------------------------------------------------
PYTHON_TAGS = [
    "!!python/object/apply:os.system ['touch {canary}']\n",
    "tissue: !!python/object/apply:os.system ['touch {canary}']\n",
    "name: !!python/object/new:subprocess.check_output [['touch', '{canary}']]\n",
    "!!python/name:os.system\n",
    "a: !!python/object:builtins.object {{}}\n",
]


@pytest.mark.parametrize("template", PYTHON_TAGS)
def test_yaml_with_python_tags_is_refused_and_never_executed(tmp_path, template):
    canary = tmp_path / "executed"
    path = tmp_path / "evil.yaml"
    path.write_text(template.format(canary=canary), encoding="utf-8")
    with pytest.raises(InvalidSceneError) as info:
        sc.load_scene(path)
    assert info.value.key_path == "<file>" and "YAML" in str(info.value)
    assert not canary.exists()


@given(st.binary(max_size=300))
@settings(max_examples=examples(1.0))
def test_arbitrary_bytes_give_a_scene_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("bytes") / "junk.yaml"
    path.write_bytes(data)
    with pytest.raises(InvalidSceneError):
        sc.load_scene(path)


@pytest.mark.parametrize("data", [b"\x80", b"name: \xff\xfe\n", b"\x89PNG\r\n\x1a\n\x00"])
def test_file_that_is_not_utf8_gives_a_scene_error(tmp_path, data):
    # fuzz finding (fixed): UnicodeDecodeError escaped load_scene
    path = tmp_path / "binary.yaml"
    path.write_bytes(data)
    with pytest.raises(InvalidSceneError) as info:
        sc.load_scene(path)
    assert info.value.key_path == "<file>"


@given(st.text(alphabet=st.sampled_from(list("{}[]:,-&*!|>'\"#%@` \n\tab01.")), max_size=200))
@settings(max_examples=examples(1.0))
def test_yaml_punctuation_soup_gives_a_scene_error(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("soup") / "soup.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InvalidSceneError):
        sc.load_scene(path)


def test_missing_directory_and_empty_files_are_scene_errors(tmp_path):
    empty = tmp_path / "empty.yaml"
    empty.write_text("", encoding="utf-8")
    for p in (tmp_path / "nope.yaml", tmp_path, empty):
        with pytest.raises(InvalidSceneError) as info:
            sc.load_scene(p)
        assert info.value.key_path == "<file>" and str(p) in str(info.value)


def test_corrupt_shipped_scene_names_the_file(tmp_path):
    text = sc.default_scene_path().read_text(encoding="utf-8")
    path = tmp_path / "truncated.yaml"
    path.write_text(text[: len(text) // 2] + "\n  boundary: [[0, 0], [1\n", encoding="utf-8")
    with pytest.raises(InvalidSceneError) as info:
        sc.load_scene(path)
    assert str(path) in str(info.value)


def _bomb(levels: int) -> str:
    """A YAML 'billion laughs' document: 9**levels points behind aliases in tissue.boundary."""
    lines = ["obstacles:", "  - &l0 [0.0, 0.0]"]
    for i in range(1, levels + 1):
        lines.append(f"  - &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    lines += [
        f"tissue: {{boundary: *l{levels}, material: {{youngs_modulus: 1.0e4, "
        "poisson_ratio: 0.3}}",
        "insertion: {z0: 0, y_min: 0, y_max: 0, theta_min: 0, theta_max: 0, d_max: 1}",
    ]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("levels", [3, 6])
def test_yaml_alias_bomb_is_refused(tmp_path, levels):
    # aliases are shared by safe_load, so the YAML itself is small; the validator must not
    # expand 9**levels nested lists into an unbounded array before refusing the shape.
    # 9**3 points (2,917 nodes) pass the YAML node limit and are refused as a boundary of the
    # wrong shape; 9**6 points are refused while composing, where the expanded node count
    # first passes MAX_YAML_NODES: under obstacles, the first key that expands the bomb
    path = tmp_path / "bomb.yaml"
    path.write_text(_bomb(levels), encoding="utf-8")
    with pytest.raises(InvalidSceneError) as info:
        sc.load_scene(path)
    if levels == 3:
        assert info.value.key_path == "tissue.boundary"
    else:
        assert isinstance(info.value, SceneTooLargeError)
        assert info.value.key_path.startswith("obstacles[")
        assert f"more than {MAX_YAML_NODES} nodes" in str(info.value)


# --------------------------------------------------------------------------------------------
# hostile sizes
# --------------------------------------------------------------------------------------------
def _circle_scene(n: int) -> dict:
    d = base_scene()
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    d["tissue"]["boundary"] = (0.02 * np.column_stack([-np.sin(t), np.cos(t)])).tolist()
    d["tissue"]["regions"] = []
    d["tissue"]["fixed_edges"] = [0]
    return d


#: 1e6 vertices took ~16 s in scene_from_dict (a Python loop over the boundary edges); the
#: vertex limit now refuses both sizes up front (test_hostile_scene times it)
HOSTILE_VERTICES = 10**6 if PROFILE == "thorough" else 2 * 10**5


def test_million_vertex_boundary_is_refused_or_accepted_without_memory_error():
    # fuzz finding (fixed): the k x k collinearity array made this a MemoryError
    d = base_scene()
    t = np.linspace(0.0, 2.0 * math.pi, HOSTILE_VERTICES, endpoint=False)
    d["tissue"]["boundary"] = (0.02 * np.column_stack([-np.sin(t), np.cos(t)])).tolist()
    d["tissue"]["regions"] = []
    d["tissue"]["fixed_edges"] = [0]
    try:
        sc.scene_from_dict(d)
    except NeedlePlannerError:
        pass


def test_boundary_with_more_vertices_than_max_nodes_is_refused_up_front():
    # fuzz finding (fixed): the estimate ignored the polygon vertices (97 nodes estimated for
    # a 3e5-vertex boundary), and meshing it then needed an 84 GiB array
    s = sc.scene_from_dict(_circle_scene(10**4))
    assert s.mesh.max_nodes == 4000
    # the up-front estimate must know the mesh has at least the boundary's 1e4 vertices
    assert estimate_node_count(s) >= 10**4


@pytest.mark.parametrize("max_element_area", [
    1e-9, 1e-12, 1e-20, 1e-300,
    5e-324,
])
def test_tiny_elements_are_refused_up_front_by_the_node_estimate(max_element_area):
    d = base_scene()
    d["mesh"]["max_element_area"] = max_element_area
    s = sc.scene_from_dict(d)
    assert estimate_node_count(s) > s.mesh.max_nodes
    with pytest.raises(ModelTooLargeError) as info:
        build_mesh(s)
    assert info.value.key_path == "mesh.max_nodes"


def test_default_max_nodes_caps_a_huge_request():
    # without a max_nodes in the file the documented default still refuses 1e-12 m^2 elements
    d = base_scene()
    del d["mesh"]["max_nodes"]
    d["mesh"]["max_element_area"] = 1e-12
    with pytest.raises(ModelTooLargeError):
        build_mesh(sc.scene_from_dict(d))


# --------------------------------------------------------------------------------------------
# build_mesh on random valid scenes
# --------------------------------------------------------------------------------------------
@given(valid_scene_dict())
@settings(max_examples=examples(0.5))
def test_build_mesh_gives_a_valid_bounded_mesh_or_a_documented_error(d):
    try:
        s = sc.scene_from_dict(d)
    except InvalidSceneError as exc:  # e.g. the region pokes out of the boundary
        event("refused: scene")
        note(f"scene refused: {exc}")
        return
    try:
        m = build_mesh(s)
    except (ModelTooLargeError, InvalidSceneError) as exc:
        event(f"refused: mesh ({type(exc).__name__})")
        note(f"mesh refused: {exc}")
        return
    event("meshed")
    assert m.n_nodes <= s.mesh.max_nodes
    assert np.all(np.isfinite(m.nodes))
    areas = element_signed_areas(m.nodes, m.elements)
    assert np.all(areas > 0.0)
    boundary = shapely.Polygon(s.tissue.boundary)
    assert areas.sum() == pytest.approx(boundary.area, rel=1e-9)
    assert np.all(shapely.distance(boundary, shapely.points(m.nodes)) <= 1e-12)
    assert m.youngs_modulus.shape == (m.n_elements,) and np.all(m.youngs_modulus > 0)


@given(valid_scene_dict(max_nodes=50), floats_in(0.0005, 0.004))
@settings(max_examples=examples(0.3))
def test_low_max_nodes_is_never_exceeded(d, shrink):
    d["mesh"]["max_element_area"] *= shrink
    try:
        s = sc.scene_from_dict(d)
        m = build_mesh(s)
    except (ModelTooLargeError, InvalidSceneError) as exc:
        event(f"refused: {type(exc).__name__}")
        return
    event("meshed")
    assert m.n_nodes <= 50


@pytest.mark.parametrize("name", ["prostate_biopsy_axial", "prostate_sagittal",
                                  "square_three_fixed_sides"])
def test_shipped_scenes_survive_yaml_round_trip(tmp_path, name):
    s = sc.load_scene(sc.find_scene(name))
    path = pathlib.Path(tmp_path) / f"{name}.yaml"
    sc.save_scene(s, path)
    assert yaml.safe_load(path.read_text(encoding="utf-8")) == sc.scene_to_dict(s)
    assert sc.scene_to_dict(sc.load_scene(path)) == sc.scene_to_dict(s)


# --------------------------------------------------------------------------------------------
# the bounded YAML loader against PyYAML
# --------------------------------------------------------------------------------------------
def _expanded_nodes(value: Any) -> int:
    """YAML nodes of a loaded value with shared (aliased) parts counted every time."""
    if isinstance(value, list):
        return 1 + sum(_expanded_nodes(v) for v in value)
    if isinstance(value, dict):
        return 1 + sum(_expanded_nodes(k) + _expanded_nodes(v) for k, v in value.items())
    return 1


def _has_repeated_key(text: str) -> bool:
    """Whether some mapping of the document repeats a key (composed with PyYAML)."""
    def walk(node: yaml.Node) -> bool:
        if isinstance(node, yaml.MappingNode):
            keys = [(k.tag, k.value) for k, _ in node.value if isinstance(k, yaml.ScalarNode)]
            if len(keys) != len(set(keys)):
                return True
            return any(walk(k) or walk(v) for k, v in node.value)
        if isinstance(node, yaml.SequenceNode):
            return any(walk(v) for v in node.value)
        return False

    return walk(yaml.compose(text, Loader=yaml.SafeLoader))


@given(yaml_with_aliases())
@settings(max_examples=examples(2.0))
def test_bounded_loader_agrees_with_pyyaml(text):
    # the composer was re-implemented with counters: it must build exactly what PyYAML builds,
    # refuse exactly the documents with a repeated key, and count aliases expanded
    note(text)
    expected = yaml.safe_load(text)
    if _has_repeated_key(text):
        event("repeated key")
        with pytest.raises(InvalidSceneError, match="duplicate key"):
            parse_scene_yaml(text)
        return
    if _expanded_nodes(expected) > MAX_YAML_NODES:
        event("too many nodes")
        with pytest.raises(SceneTooLargeError):
            parse_scene_yaml(text)
        return
    event("parsed")
    assert parse_scene_yaml(text) == expected
