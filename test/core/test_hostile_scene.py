"""Hostile scene files and scene dictionaries (issue 18): each refused fast, small and by name.

Every hostile *file* is loaded in a child process (``load_scene``, as the CLI and the nodes do)
whose address space is capped, so a bomb that escaped the limits could not take the test
process or the machine down; the child reports the answer, the time ``load_scene`` took and
its peak RSS (``VmHWM``, which includes the interpreter, numpy and shapely, ~30 MB). Each
case asserts the answer (error class, key path, a one-line message naming the limit or the
problem and never quoting the file's content), the time (< 2 s) and the memory (< 200 MB).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import shapely
import yaml

from needle_planner.core import scene as sc
from needle_planner.core.errors import InvalidSceneError, ModelTooLargeError
from needle_planner.core.fidelity import LEVEL_ORDER, scene_at_level
from needle_planner.core.geometry import overlapping_pairs
from needle_planner.core.scene_io import parse_scene_yaml
from needle_planner.core.work_bounds import (
    MAX_CUTS,
    MAX_FRAMES,
    MAX_MESH_NODES,
    MAX_OBSTACLE_VERTICES,
    MAX_OBSTACLES,
    MAX_POLYGON_VERTICES,
    MAX_SCENE_FILE_BYTES,
    MAX_SHAFT_NODES,
    MAX_YAML_DEPTH,
    MAX_YAML_NODES,
    SceneTooLargeError,
)

#: issue 18's bounds for one hostile file
MAX_SECONDS = 2.0
MAX_RSS_MB = 200.0
#: the child's address-space cap [bytes]: a bomb past every limit fails there, not here
CHILD_ADDRESS_SPACE = 3 << 30
#: a string planted in hostile files: it must never appear in an error message
SECRET = "SECRET_CONTENT_7f3a"

CHILD = textwrap.dedent(
    f"""
    import json, resource, sys, time
    resource.setrlimit(resource.RLIMIT_AS, ({CHILD_ADDRESS_SPACE}, {CHILD_ADDRESS_SPACE}))
    from needle_planner.core import scene as sc
    t0 = time.perf_counter()
    try:
        sc.load_scene(sys.argv[1])
        out = {{"ok": True}}
    except BaseException as exc:
        out = {{"ok": False, "mro": [c.__name__ for c in type(exc).__mro__],
                "key_path": getattr(exc, "key_path", None), "message": str(exc)}}
    out["seconds"] = time.perf_counter() - t0
    # VmHWM: this process image's peak RSS (ru_maxrss also counts the pre-exec parent's)
    try:
        with open("/proc/self/status") as fh:
            hwm = [ln for ln in fh if ln.startswith("VmHWM:")][0]
        out["rss_mb"] = int(hwm.split()[1]) / 1024.0
    except (OSError, IndexError):
        out["rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps(out))
    """
)


def load_in_child(path: os.PathLike[str] | str) -> dict:
    """``load_scene(path)`` in a capped child process: its answer, time and peak RSS."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(path)], capture_output=True, text=True, timeout=60,
        env=os.environ.copy(),
    )
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["wall_s"] = wall
    return out


def assert_refused(out: dict, *, error: str = "InvalidSceneError", key_path: str | None = None,
                   words: tuple[str, ...] = ()) -> None:
    """The child refused the file as asked, within the time and memory bounds."""
    assert not out["ok"], out
    assert error in out["mro"], out
    assert "InvalidSceneError" in out["mro"], out
    if key_path is not None:
        assert out["key_path"] == key_path, out
    msg = out["message"]
    assert "\n" not in msg and len(msg) < 600, msg
    assert SECRET not in msg, msg
    for w in words:
        assert w in msg, (w, msg)
    assert out["seconds"] < MAX_SECONDS, out
    assert out["rss_mb"] < MAX_RSS_MB, out


def write(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def minimal_scene_text(extra: str = "") -> str:
    """A valid small scene (the square of the fuzz strategies) plus ``extra`` YAML lines."""
    return textwrap.dedent(
        """\
        tissue:
          boundary: [[-0.02, 0.0], [0.02, 0.0], [0.02, 0.04], [-0.02, 0.04]]
          material: {youngs_modulus: 1.0e4, poisson_ratio: 0.3}
        insertion: {z0: -0.001, y_min: -0.005, y_max: 0.005, theta_min: -0.3, theta_max: 0.3,
                    d_max: 0.05}
        """
    ) + extra


def laughs(levels: int = 9, fan: int = 9, leaf: str = SECRET) -> tuple[list[str], str]:
    """Anchor lines of a billion-laughs bomb (``fan ** levels`` leaves) and its last alias."""
    lines = [f"  - &a0 [{', '.join([repr(leaf)] * fan)}]"]
    for i in range(1, levels):
        lines.append(f"  - &a{i} [{', '.join([f'*a{i - 1}'] * fan)}]")
    return lines, f"*a{levels - 1}"


# --------------------------------------------------------------------------------------------
# YAML bombs, recursive aliases, nesting, duplicates
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("where", ["unknown_key", "name", "boundary", "description"])
def test_billion_laughs_is_refused_within_a_second_and_a_few_mb(tmp_path, where):
    anchors, top = laughs()
    head = "zzz_anchors:\n" + "\n".join(anchors) + "\n"
    body = minimal_scene_text()
    if where == "unknown_key":
        text = body + head + f"colour: {top}\n"
    elif where == "name":
        text = head + f"name: {top}\n" + body
    elif where == "description":
        text = head + f"description: {top}\n" + body
    else:
        text = head + body.replace("boundary: [[-0.02, 0.0], [0.02, 0.0], [0.02, 0.04], "
                                   "[-0.02, 0.04]]", f"boundary: {top}")
    out = load_in_child(write(tmp_path, "laughs.yaml", text))
    # 9**9 = 387,420,489 leaves; the expanded count passes the limit in the anchors already
    assert_refused(out, error="SceneTooLargeError", words=(f"more than {MAX_YAML_NODES} nodes",
                                                           "alias"))
    assert out["key_path"].startswith("zzz_anchors["), out
    assert out["seconds"] < 1.0 and out["rss_mb"] < 100.0, out


@pytest.mark.parametrize("where", ["boundary", "name", "unknown_key"])
def test_bomb_used_once_under_any_key_is_refused(tmp_path, where):
    # the bomb's anchors inside the key that uses it (no separate anchor list)
    bomb = "[" + ", ".join(["&b0 [x, x, x, x, x, x, x, x, x, x]"]
                           + [f"&b{i} [" + ", ".join([f"*b{i - 1}"] * 10) + "]"
                              for i in range(1, 8)]) + "]"
    body = minimal_scene_text()
    if where == "boundary":
        text = body.replace("boundary: [[-0.02, 0.0], [0.02, 0.0], [0.02, 0.04], [-0.02, 0.04]]",
                            f"boundary: {bomb}")
        expect = "tissue.boundary["
    elif where == "name":
        text = body + f"name: {bomb}\n"
        expect = "name["
    else:
        text = body + f"tissue_extra: {bomb}\n"
        expect = "tissue_extra["
    out = load_in_child(write(tmp_path, "bomb.yaml", text))
    assert_refused(out, error="SceneTooLargeError", words=(f"more than {MAX_YAML_NODES} nodes",))
    assert out["key_path"].startswith(expect), out
    assert out["seconds"] < 1.0, out


@pytest.mark.parametrize("text,key_path", [
    ("tissue: {boundary: &r [*r, *r], material: {youngs_modulus: 1, poisson_ratio: 0.3}}\n",
     "tissue.boundary[0]"),
    ("name: &r [*r]\n", "name[0]"),
    ("colour: &r {a: *r}\n", "colour.a"),
])
def test_recursive_alias_is_refused_by_name(tmp_path, text, key_path):
    # issue 18: `&r [*r, *r]` in boundary reached 3.3 GB as the planner node's scene_file
    out = load_in_child(write(tmp_path, "recursive.yaml", text))
    assert_refused(out, key_path=key_path, words=("recursive alias *r",))
    assert out["seconds"] < 0.5, out


@pytest.mark.parametrize("depth", [MAX_YAML_DEPTH + 1, 500, 5000])
def test_deep_nesting_is_refused_without_recursion_error(tmp_path, depth):
    # issue 18: nesting >= 500 deep gave a RecursionError traceback
    text = minimal_scene_text(f"colour: {'[' * depth}{SECRET}{']' * depth}\n")
    out = load_in_child(write(tmp_path, "deep.yaml", text))
    assert "RecursionError" not in out["mro"], out
    # libyaml refuses flow nesting beyond 1000 itself (a YAML error); below, the depth limit
    assert_refused(out, words=("nest",))
    if depth <= 1000:
        assert "SceneTooLargeError" in out["mro"], out
        assert f"deeper than {MAX_YAML_DEPTH} levels" in out["message"]


def test_deep_block_mapping_nesting_is_refused(tmp_path):
    text = minimal_scene_text("colour:\n" + "".join(" " * (i + 1) + f"k{i}:\n"
                                                   for i in range(200)) + " " * 201 + "v\n")
    out = load_in_child(write(tmp_path, "deepmap.yaml", text))
    assert_refused(out, error="SceneTooLargeError", words=(f"deeper than {MAX_YAML_DEPTH}",))
    assert out["key_path"].startswith("colour.k0.k1."), out


@pytest.mark.parametrize("text,key_path", [
    ("name: a\nname: b\n", "name"),
    (minimal_scene_text().replace("  material:", "  boundary: [[0, 0], [1, 0], [0, 1]]\n"
                                  "  material:"), "tissue.boundary"),
    (minimal_scene_text("needle: {cut_step: 1.0e-3, cut_step: 2.0e-3}\n"), "needle.cut_step"),
    (minimal_scene_text("needle: {'cut_step': 1.0e-3, \"cut_step\": 2.0e-3}\n"),
     "needle.cut_step"),
])
def test_duplicate_keys_are_refused_by_name(tmp_path, text, key_path):
    # issue 18: duplicate YAML keys silently overrode each other
    out = load_in_child(write(tmp_path, "dup.yaml", text))
    assert_refused(out, key_path=key_path, words=("duplicate key",))


def test_merge_keys_are_not_duplicates():
    text = minimal_scene_text("needle: {<<: {cut_step: 1.0e-3}, time_step: 0.01}\n")
    plain = yaml.safe_load(text)
    assert plain["needle"] == {"cut_step": 1.0e-3, "time_step": 0.01}
    assert parse_scene_yaml(text) == plain


# --------------------------------------------------------------------------------------------
# special files and sizes
# --------------------------------------------------------------------------------------------
def test_fifo_is_refused_without_blocking(tmp_path):
    # issue 18: a FIFO blocked the CLI and the planner node forever
    fifo = tmp_path / "scene.yaml"
    os.mkfifo(fifo)
    out = load_in_child(fifo)
    assert_refused(out, key_path="<file>", words=("not a regular file", "FIFO"))
    assert out["wall_s"] < 30.0


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
def test_dev_zero_is_refused_up_front():
    # issue 18: /dev/zero gave a MemoryError traceback at 5.3 GB
    out = load_in_child("/dev/zero")
    assert_refused(out, key_path="<file>", words=("not a regular file", "character device"))
    assert out["rss_mb"] < 100.0


def test_directory_and_symlink_to_a_device_are_refused(tmp_path):
    out = load_in_child(tmp_path)
    assert_refused(out, key_path="<file>", words=("not a regular file", "directory"))
    if os.path.exists("/dev/zero"):
        link = tmp_path / "zero.yaml"
        link.symlink_to("/dev/zero")
        assert_refused(load_in_child(link), key_path="<file>", words=("character device",))


def test_file_above_the_size_limit_is_refused_before_reading(tmp_path):
    # a million-vertex boundary as YAML: ~21 MB (issue 18: refused only after 95 s, 2.8 GB)
    n = 10**6
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    pts = 0.02 * np.column_stack([-np.sin(t), np.cos(t)])
    body = ", ".join(f"[{a:.6f}, {b:.6f}]" for a, b in pts)
    path = write(tmp_path, "huge.yaml", minimal_scene_text().replace(
        "boundary: [[-0.02, 0.0], [0.02, 0.0], [0.02, 0.04], [-0.02, 0.04]]",
        f"boundary: [{body}]"))
    assert path.stat().st_size > MAX_SCENE_FILE_BYTES
    out = load_in_child(path)
    assert_refused(out, error="SceneTooLargeError", key_path="<file>",
                   words=(f"more than the limit of {MAX_SCENE_FILE_BYTES}",))
    assert out["seconds"] < 0.1 and out["rss_mb"] < 100.0, out


def test_sparse_file_above_the_size_limit_is_refused(tmp_path):
    path = tmp_path / "sparse.yaml"
    with open(path, "wb") as fh:
        fh.truncate(50 * MAX_SCENE_FILE_BYTES)
    out = load_in_child(path)
    assert_refused(out, error="SceneTooLargeError", key_path="<file>")
    assert out["seconds"] < 0.1


def test_file_just_under_the_size_limit_is_refused_by_the_node_count(tmp_path):
    # the largest file the size limit lets through: its nodes are counted while composing
    n = (MAX_SCENE_FILE_BYTES - 500) // len("[0,0],")
    text = minimal_scene_text("colour: [" + ",".join(["[0,0]"] * n) + "]\n")
    path = write(tmp_path, "many.yaml", text)
    assert path.stat().st_size <= MAX_SCENE_FILE_BYTES
    out = load_in_child(path)
    assert_refused(out, error="SceneTooLargeError",
                   words=(f"more than {MAX_YAML_NODES} nodes",))
    assert out["key_path"].startswith("colour["), out


def test_yaml_syntax_error_is_one_line_without_the_source(tmp_path):
    # issue 18: YAML errors printed as 4-7 lines, quoting the file
    text = f"name: {SECRET}\ntissue: [a\n  b: {SECRET}\n"
    out = load_in_child(write(tmp_path, "bad.yaml", text))
    assert_refused(out, key_path="<file>", words=("not valid YAML", "line"))


@pytest.mark.parametrize("text", [f"{SECRET} is a password\n", f"- {SECRET}\n- 2\n",
                                  f"'{SECRET}'\n"])
def test_a_document_that_is_not_a_mapping_is_refused_without_its_content(tmp_path, text):
    # issue 18: the SCENE_ERROR message quoted the first ~117 characters of the scene file
    out = load_in_child(write(tmp_path, "text.yaml", text))
    assert_refused(out, key_path="<file>", words=("not a mapping",))


def test_valid_scene_loads_in_the_child(tmp_path):
    out = load_in_child(write(tmp_path, "ok.yaml", minimal_scene_text()))
    assert out["ok"], out
    assert out["rss_mb"] < MAX_RSS_MB


@pytest.mark.parametrize("path", sorted(p for d in sc.scene_search_dirs()[:1]
                                        for p in d.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_scene_loads_and_passes_every_fidelity_level(path):
    s = sc.load_scene(path)
    for level in LEVEL_ORDER:
        scene_at_level(s, level)  # validated through scene_from_dict (work bounds included)
    # one refinement beyond reference (another quarter of the steps, 1/16 of the area) passes
    n = scene_at_level(s, "reference").needle
    finer = sc.with_needle(scene_at_level(s, "reference"), cut_step=n.cut_step / 4,
                           time_step=n.time_step / 4, curvature=n.curvature)
    assert finer.needle.cut_step == pytest.approx(s.needle.cut_step / 16)
    ins = s.insertion
    assert ins.d_max / (finer.needle.insertion_speed * finer.needle.time_step) < MAX_FRAMES / 5
    assert ins.d_max / finer.needle.cut_step < MAX_CUTS / 5
    assert ins.d_max / finer.needle.shaft_node_spacing < MAX_SHAFT_NODES / 5


# --------------------------------------------------------------------------------------------
# numbers and sizes in scene dictionaries
# --------------------------------------------------------------------------------------------
def base() -> dict:
    return yaml.safe_load(minimal_scene_text())


@pytest.mark.parametrize("coord", [1e300, -1e300, 1.7e308, 1e200, 1e16])
def test_huge_boundary_coordinates_are_reported_as_too_large(coord):
    # issue 18: a +-1e300 boundary was reported as "collinear" (the area overflowed)
    d = base()
    d["tissue"]["boundary"] = [[0.0, 0.0], [coord, 0.0], [0.0, coord]]
    with pytest.raises(InvalidSceneError) as info:
        sc.scene_from_dict(d)
    assert info.value.key_path == "tissue.boundary"
    msg = str(info.value)
    assert "too large" in msg and "collinear" not in msg and "zero area" not in msg
    assert "1e+15 m" in msg


def test_numeric_strings_stay_accepted_as_coordinates():
    # the documented YAML 1.1 rule for every scene number: `1e-3` is read as a string
    d = base()
    d["tissue"]["boundary"] = [[-0.02, 0.0], [0.02, 0.0], [0.02, "4e-2"], [-0.02, 0.04]]
    assert sc.scene_from_dict(d).tissue.boundary[2, 1] == 0.04


@pytest.mark.parametrize("bad", [True, False, np.True_])
def test_booleans_are_refused_as_coordinates(bad):
    # issue 18: booleans were accepted as polygon coordinates (True -> 1.0)
    d = base()
    d["tissue"]["boundary"] = [[-0.02, 0.0], [0.02, 0.0], [0.02, bad], [-0.02, 0.04]]
    with pytest.raises(InvalidSceneError) as info:
        sc.scene_from_dict(d)
    assert info.value.key_path == "tissue.boundary"
    assert "vertex 2" in str(info.value) and "not booleans" in str(info.value)
    d = base()
    d["obstacles"] = [[[0.0, 0.01], [0.001, 0.01], [True, False]]]
    with pytest.raises(InvalidSceneError) as info:
        sc.scene_from_dict(d)
    assert info.value.key_path == "obstacles[0]"


@pytest.mark.parametrize("as_array", [False, True])
def test_million_vertex_boundary_is_refused_up_front_by_the_vertex_limit(as_array):
    # issue 18: refused only after 95 s and 2.8 GB; now len() is the first thing looked at
    n = 10**6
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    pts = 0.02 * np.column_stack([-np.sin(t), np.cos(t)])
    d = base()
    d["tissue"]["boundary"] = pts if as_array else pts.tolist()
    t0 = time.perf_counter()
    with pytest.raises(SceneTooLargeError) as info:
        sc.scene_from_dict(d)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.05, elapsed
    assert info.value.key_path == "tissue.boundary"
    assert f"at most {MAX_POLYGON_VERTICES} vertices" in str(info.value)
    assert f"has {n}" in str(info.value)
    assert isinstance(info.value, ModelTooLargeError)


def test_polygon_at_the_vertex_limit_is_accepted():
    n = MAX_POLYGON_VERTICES
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    d = base()
    d["tissue"]["boundary"] = (0.02 * np.column_stack([-np.sin(t), np.cos(t)])).tolist()
    s = sc.scene_from_dict(d)
    assert s.tissue.boundary.shape == (n, 2)


@pytest.mark.parametrize("block,key,value,key_path,what", [
    ("needle", "time_step", 1e-9, "needle.time_step", "frames"),
    ("needle", "insertion_speed", 1e-9, "needle.insertion_speed", "frames"),
    ("needle", "cut_step", 1e-6, "needle.cut_step", "cut steps"),
    ("needle", "shaft_node_spacing", 1e-7, "needle.shaft_node_spacing", "shaft nodes"),
    ("insertion", "d_max", 1e3, "insertion.d_max", "frames"),
    ("insertion", "d_max", 1e300, "insertion.d_max", "frames"),
])
def test_unbounded_insertion_work_is_refused_before_it_starts(block, key, value, key_path, what):
    # issue 18: cut_step 1e-6 m, time_step or insertion_speed 1e-9 simulated for minutes
    d = base()
    d.setdefault(block, {})[key] = value
    t0 = time.perf_counter()
    with pytest.raises(SceneTooLargeError) as info:
        sc.scene_from_dict(d)
    assert time.perf_counter() - t0 < 0.1
    assert info.value.key_path == key_path
    limit = {"frames": MAX_FRAMES, "cut steps": MAX_CUTS, "shaft nodes": MAX_SHAFT_NODES}[what]
    assert what in str(info.value) and f"limit of {limit}" in str(info.value)


def test_work_at_the_limits_is_accepted():
    d = base()
    d["insertion"]["d_max"] = 0.05
    up = 1.0 + 1e-9  # a hair above the limit's step, so round-off cannot tip it over
    d["needle"] = {"insertion_speed": 0.05, "time_step": up * 0.05 / (0.05 * MAX_FRAMES),
                   "cut_step": up * 0.05 / MAX_CUTS, "curvature": 1.0,
                   "shaft_node_spacing": up * 0.05 / MAX_SHAFT_NODES}
    s = sc.scene_from_dict(d)
    assert s.insertion.d_max / s.needle.cut_step == pytest.approx(MAX_CUTS)
    d["needle"]["cut_step"] = 0.05 / MAX_CUTS / 1.01
    with pytest.raises(SceneTooLargeError):
        sc.scene_from_dict(d)


def test_mesh_max_nodes_above_the_limit_is_refused():
    d = base()
    d["mesh"] = {"max_nodes": MAX_MESH_NODES + 1}
    with pytest.raises(SceneTooLargeError) as info:
        sc.scene_from_dict(d)
    assert info.value.key_path == "mesh.max_nodes" and str(MAX_MESH_NODES) in str(info.value)


def _squares(n: int, size: float = 2e-4, pitch: float = 3e-4) -> list[list[list[float]]]:
    k = math.ceil(math.sqrt(n))
    out = []
    for i in range(n):
        y0 = -0.015 + (i % k) * pitch
        z0 = 0.005 + (i // k) * pitch
        out.append([[y0, z0], [y0 + size, z0], [y0 + size, z0 + size], [y0, z0 + size]])
    return out


def test_too_many_obstacles_are_refused_by_count_up_front():
    # issue 18: 10,000 obstacles took 317 s (an O(N^2) overlap check)
    d = base()
    d["obstacles"] = _squares(10 * MAX_OBSTACLES)
    t0 = time.perf_counter()
    with pytest.raises(SceneTooLargeError) as info:
        sc.scene_from_dict(d)
    assert time.perf_counter() - t0 < 0.05
    assert info.value.key_path == "obstacles"
    assert f"limit of {MAX_OBSTACLES}" in str(info.value)


def test_obstacle_vertex_limits_are_refused_by_name_up_front():
    d = base()
    ring = 1e-4 * np.column_stack([np.sin(np.linspace(0, 6.28, 100, endpoint=False)),
                                   np.cos(np.linspace(0, 6.28, 100, endpoint=False))])
    d["obstacles"] = [(ring + [0.0, 0.02]).tolist()] * (MAX_OBSTACLE_VERTICES // 100 + 1)
    t0 = time.perf_counter()
    with pytest.raises(SceneTooLargeError) as info:
        sc.scene_from_dict(d)
    assert time.perf_counter() - t0 < 0.05
    assert info.value.key_path == "obstacles"
    assert f"limit of {MAX_OBSTACLE_VERTICES}" in str(info.value)
    d["obstacles"] = [[[0.0, 0.0]] * (MAX_POLYGON_VERTICES + 1)]
    with pytest.raises(SceneTooLargeError) as info:
        sc.scene_from_dict(d)
    assert info.value.key_path == "obstacles[0]"


def test_path_with_a_nul_byte_is_a_scene_error():
    with pytest.raises(InvalidSceneError) as info:
        sc.load_scene("scene\0.yaml")
    assert info.value.key_path == "<file>" and "NUL" in str(info.value)


def test_obstacles_at_the_limit_load_in_bounded_time_and_overlaps_are_found():
    d = base()
    d["obstacles"] = _squares(MAX_OBSTACLES)
    t0 = time.perf_counter()
    s = sc.scene_from_dict(d)
    assert time.perf_counter() - t0 < 2.0
    assert len(s.obstacles) == MAX_OBSTACLES
    # one overlapping pair among them is named (the later one, and the one it overlaps)
    d["obstacles"][700] = [[p[0] + 1e-4, p[1]] for p in d["obstacles"][699]]
    with pytest.raises(InvalidSceneError) as info:
        sc.scene_from_dict(d)
    assert info.value.key_path == "obstacles[700]" and "overlaps obstacles[699]" in str(
        info.value)


def test_overlapping_pairs_matches_the_pairwise_check():
    # cross-check of the STRtree search against the O(N^2) definition on random squares
    rng = np.random.default_rng(18)
    polys = []
    for _ in range(150):
        c = rng.uniform(0.0, 1.0, 2)
        h = rng.uniform(0.005, 0.06)
        polys.append(np.array([c + [-h, -h], c + [h, -h], c + [h, h], c + [-h, h]]))
    edge = polys[3][1, 0] - polys[3][0, 0]
    polys.append(polys[3] + [edge, 0.0])  # shares an edge with polygon 3: not an overlap
    fast = overlapping_pairs(polys)
    shp = [shapely.Polygon(p) for p in polys]
    slow = []
    for j in range(len(polys)):
        for i in range(j):
            a = shp[i].intersection(shp[j]).area
            scale = max(np.hypot(*np.ptp(polys[i], axis=0)), np.hypot(*np.ptp(polys[j], axis=0)))
            if a > 1e-12 * scale * scale:
                slow.append((i, j, a))
    assert [(i, j) for i, j, _ in fast] == [(i, j) for i, j, _ in slow]
    assert np.allclose([a for *_, a in fast], [a for *_, a in slow], rtol=1e-12)
    assert len(fast) > 10  # the test means something


def test_overlapping_pairs_is_n_log_n_on_ten_thousand_polygons():
    polys = [np.array(p) for p in _squares(10_000, size=1e-4, pitch=2e-4)]
    t0 = time.perf_counter()
    assert overlapping_pairs(polys) == []
    assert time.perf_counter() - t0 < 1.0


# --------------------------------------------------------------------------------------------
# the node count is exact
# --------------------------------------------------------------------------------------------
def _expanded_size(fan: int, levels: int) -> int:
    """Nodes of ``colour: [&a0 [x]*fan, &a1 [*a0]*fan, ...]`` with every alias expanded."""
    sizes = [1 + fan]
    for _ in range(1, levels):
        sizes.append(1 + fan * sizes[-1])
    return 3 + sum(sizes)  # the mapping, the key, the outer list


@pytest.mark.parametrize("fan,levels", [(10, 4), (10, 5), (2, 14), (2, 15), (3, 9), (3, 10),
                                        (220, 2), (230, 2)])
def test_alias_expansion_is_counted_exactly(fan, levels):
    items = ["&a0 [" + ", ".join(["x"] * fan) + "]"]
    items += [f"&a{i} [" + ", ".join([f"*a{i - 1}"] * fan) + "]" for i in range(1, levels)]
    text = "colour: [" + ", ".join(items) + "]\n"
    n = _expanded_size(fan, levels)
    if n <= MAX_YAML_NODES:
        data = parse_scene_yaml(text)
        assert len(data["colour"]) == levels
    else:
        with pytest.raises(SceneTooLargeError, match=f"more than {MAX_YAML_NODES} nodes"):
            parse_scene_yaml(text)


@pytest.mark.parametrize("extra,accepted", [(0, True), (1, False)])
def test_node_limit_is_exact_on_a_flat_list(extra, accepted):
    n = MAX_YAML_NODES - 3 + extra  # + the mapping, the key and the list
    text = "colour: [" + ",".join(["0"] * n) + "]\n"
    if accepted:
        assert len(parse_scene_yaml(text)["colour"]) == n
    else:
        with pytest.raises(SceneTooLargeError):
            parse_scene_yaml(text)


@pytest.mark.parametrize("depth,accepted", [(MAX_YAML_DEPTH, True), (MAX_YAML_DEPTH + 1, False)])
def test_depth_limit_is_exact(depth, accepted):
    # the value of `colour` is 1 key below the root, each list one more: "0" is `depth` below
    text = "colour: " + "[" * (depth - 1) + "0" + "]" * (depth - 1) + "\n"
    if accepted:
        parse_scene_yaml(text)
    else:
        with pytest.raises(SceneTooLargeError, match="nested deeper"):
            parse_scene_yaml(text)
