"""Hypothesis strategies and profiles shared by the fuzz tests (``test/core/test_fuzz_*.py``).

Profiles (registered on import; every fuzz module imports this file):

``ci``
    Selected when ``CI=true``: few examples per test, no deadline, no example database, so a
    CI run is bounded (each fuzz file well under a minute on two cores).
``dev``
    The default for local runs: a few more examples than ``ci``.
``thorough``
    ``HYPOTHESIS_PROFILE=thorough``: ten times ``dev`` and longer shrinking, for a local run
    before a release (see ``docs/reliability.md`` for the measured figures).

``HYPOTHESIS_PROFILE`` always wins over ``CI``.

The strategies produce *hostile* values on purpose: numbers that are NaN, inf, huge, tiny,
negative, booleans, strings and containers where a number is expected; polygons that are
random, degenerate (zero area, collinear, duplicate vertices), self-intersecting, clockwise,
with huge or NaN coordinates, empty or not a list at all; scene dictionaries in which one or
more leaves are replaced by such values, keys dropped or unknown keys added.
"""

from __future__ import annotations

import copy
import math
import os
from typing import Any

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

# --------------------------------------------------------------------------------------------
# profiles
# --------------------------------------------------------------------------------------------
#: examples per test of each profile (the planner and simulation tests use a fraction)
PROFILE_EXAMPLES = {"ci": 30, "dev": 60, "thorough": 600}

_COMMON = dict(
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.filter_too_much],
    print_blob=True,
)
settings.register_profile("ci", max_examples=PROFILE_EXAMPLES["ci"], database=None,
                          derandomize=False, **_COMMON)
settings.register_profile("dev", max_examples=PROFILE_EXAMPLES["dev"], **_COMMON)
settings.register_profile("thorough", max_examples=PROFILE_EXAMPLES["thorough"], **_COMMON)


def selected_profile() -> str:
    """Name of the profile chosen by ``HYPOTHESIS_PROFILE`` / ``CI``."""
    name = os.environ.get("HYPOTHESIS_PROFILE", "").strip()
    if name:
        return name
    return "ci" if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes") else "dev"


PROFILE = selected_profile()
settings.load_profile(PROFILE)


def examples(fraction: float) -> int:
    """``fraction`` of the active profile's ``max_examples`` (at least 3)."""
    return max(3, int(round(settings().max_examples * fraction)))


# --------------------------------------------------------------------------------------------
# numbers and junk
# --------------------------------------------------------------------------------------------
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
EXTREME = st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 5e-324, 1e300, -1e300, 1.7e308,
                           -1.7e308, 1e9, -1e9, 1e6])
#: an int that does not fit a float (OverflowError escaped geometry and scene: fixed)
BIG_INT = 10**400
#: values that are not numbers at all
JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=8),
    st.lists(st.integers(-3, 3), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    st.just(1j),
    st.just(b"\x00\xff"),
    st.just(BIG_INT),
)


def mostly(good: st.SearchStrategy[Any], bad: st.SearchStrategy[Any],
           p_bad: float = 0.3) -> st.SearchStrategy[Any]:
    """``good`` values, and ``bad`` ones about ``p_bad`` of the time.

    (``st.one_of`` weighs its flattened branches equally, so a junk strategy with many
    branches would otherwise crowd out the valid values whose combinations matter.)
    """
    return st.floats(0.0, 1.0).flatmap(lambda u: bad if u < p_bad else good)


def floats_in(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Finite floats in ``[lo, hi]``."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def hostile_number(lo: float = -1e3, hi: float = 1e3) -> st.SearchStrategy[Any]:
    """Mostly plausible numbers in ``[lo, hi]``, often NaN/inf/extreme values or junk."""
    return st.one_of(
        floats_in(lo, hi), st.integers(int(max(lo, -1e6)), int(min(hi, 1e6))),
        NON_FINITE, EXTREME, JUNK,
    )


# --------------------------------------------------------------------------------------------
# polygons
# --------------------------------------------------------------------------------------------
@st.composite
def star_polygon(draw, center=(0.0, 0.0), r_min: float = 0.2, r_max: float = 1.0,
                 n_min: int = 3, n_max: int = 12, scale: float = 1.0) -> np.ndarray:
    """A simple (star-shaped) polygon, CCW, around ``center`` with radii ``scale * r``."""
    n = draw(st.integers(n_min, n_max))
    angles = np.sort(np.array(draw(st.lists(floats_in(0.0, 2 * math.pi - 1e-3), min_size=n,
                                            max_size=n, unique=True))))
    gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * math.pi]]))
    if gaps.min() < 1e-2 or gaps.max() > 0.9 * math.pi:
        # sorted angles around the centre give a simple polygon only if no gap reaches pi
        angles = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    radii = np.array(draw(st.lists(floats_in(r_min, r_max), min_size=n, max_size=n)))
    pts = np.column_stack([np.sin(angles), np.cos(angles)]) * radii[:, None] * scale
    pts = pts + np.asarray(center, dtype=float)
    # angle measured from +z toward +y runs clockwise in (y, z): reverse for CCW
    return pts[::-1].copy()


@st.composite
def degenerate_polygon(draw) -> Any:
    """A polygon the validator must refuse (or, for some kinds, repair) — kind chosen at random.

    Returns ``(kind, points)``; ``kind`` says what is wrong with it.
    """
    kind = draw(st.sampled_from([
        "empty", "one", "two", "collinear", "all_same", "bowtie", "nan", "inf", "ragged",
        "three_columns", "not_a_list", "strings", "spike_duplicates",
    ]))
    base = draw(star_polygon())
    if kind == "empty":
        return kind, []
    if kind == "one":
        return kind, base[:1].tolist()
    if kind == "two":
        return kind, base[:2].tolist()
    if kind == "collinear":
        t = np.array(draw(st.lists(floats_in(-1, 1), min_size=3, max_size=8)))
        d = np.array([draw(floats_in(-1, 1)), draw(floats_in(-1, 1))])
        if not np.any(d):
            d = np.array([1.0, 0.0])
        return kind, (t[:, None] * d[None, :]).tolist()
    if kind == "all_same":
        p = base[0].tolist()
        return kind, [p] * draw(st.integers(3, 6))
    if kind == "bowtie":
        a = draw(floats_in(0.1, 10.0))
        return kind, [[0.0, 0.0], [a, a], [a, 0.0], [0.0, a]]
    if kind in ("nan", "inf"):
        pts = base.tolist()
        i = draw(st.integers(0, len(pts) - 1))
        pts[i][draw(st.integers(0, 1))] = math.nan if kind == "nan" else -math.inf
        return kind, pts
    if kind == "ragged":
        pts = base.tolist()
        pts[draw(st.integers(0, len(pts) - 1))] = [1.0]
        return kind, pts
    if kind == "three_columns":
        return kind, np.column_stack([base, base[:, :1]]).tolist()
    if kind == "not_a_list":
        return kind, draw(st.one_of(st.none(), st.integers(), st.text(max_size=5),
                                    st.dictionaries(st.text(max_size=2), st.integers(),
                                                    max_size=2)))
    if kind == "strings":
        pts = base.tolist()
        pts[0][0] = draw(st.text(min_size=1, max_size=4).filter(lambda s: not _numeric(s)))
        return kind, pts
    # spike_duplicates: every vertex repeated, which is fine only after de-duplication;
    # combined with a zero-area spike (go out and straight back) it is not simple
    a = base[0]
    b = a + np.array([5.0, 0.0])
    pts = np.vstack([[a], [b], base])  # a, b, a, base[1], ...: out to b and straight back
    return kind, np.repeat(pts, 2, axis=0).tolist()


def _numeric(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


@st.composite
def transformed_polygon(draw) -> np.ndarray:
    """A valid polygon, then reversed (CW), shifted, scaled (1e-6..1e6) and given duplicates."""
    p = draw(star_polygon())
    if draw(st.booleans()):
        p = p[::-1]
    scale = 10.0 ** draw(st.integers(-6, 6))
    shift = np.array([draw(floats_in(-1e3, 1e3)), draw(floats_in(-1e3, 1e3))]) * scale
    p = p * scale + shift
    p = np.roll(p, draw(st.integers(0, len(p) - 1)), axis=0)
    if draw(st.booleans()):
        i = draw(st.integers(0, len(p) - 1))
        p = np.insert(p, i, p[i], axis=0)  # consecutive duplicate
    if draw(st.booleans()):
        p = np.vstack([p, p[:1]])  # closed ring
    return p


def any_polygon() -> st.SearchStrategy[Any]:
    """Valid, transformed, degenerate or junk polygon input (raw, as a caller would pass)."""
    return st.one_of(
        star_polygon().map(lambda p: p.tolist()),
        transformed_polygon().map(lambda p: p.tolist()),
        degenerate_polygon().map(lambda kp: kp[1]),
        st.lists(st.lists(hostile_number(), min_size=0, max_size=3), max_size=6),
    )


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------
#: a small valid scene (coarse mesh: a few hundred nodes) every scene mutation starts from
BASE_SCENE: dict[str, Any] = {
    "name": "fuzz_square",
    "description": "coarse square for fuzzing",
    "tissue": {
        "boundary": [[-0.02, 0.0], [0.02, 0.0], [0.02, 0.04], [-0.02, 0.04]],
        "material": {"youngs_modulus": 50.0e3, "poisson_ratio": 0.45, "density": 1000.0},
        "regions": [
            {"name": "soft", "polygon": [[-0.015, 0.02], [-0.005, 0.02], [-0.005, 0.03]],
             "youngs_modulus": 20.0e3},
            {"name": "bone", "polygon": [[0.01, 0.03], [0.018, 0.03], [0.018, 0.038],
                                         [0.01, 0.038]], "rigid": True},
        ],
        "fixed_edges": [1, 2, 3],
        "plane": "strain",
        "thickness": 0.01,
    },
    "mesh": {"kind": "triangle", "max_element_area": 2.0e-5, "min_angle": 25.0,
             "max_nodes": 4000},
    "needle": {"insertion_speed": 0.05, "time_step": 0.01, "cut_step": 1.0e-3,
               "curvature": 10.0, "cut_force": 0.2, "slip_force": 0.05,
               "kinetic_friction": 1.0, "contact_radius": 1.0e-3, "shaft_node_spacing": 3e-3},
    "simulation": {"integrator": "quasi_static"},
    "insertion": {"z0": -0.002, "y_min": -0.01, "y_max": 0.01, "theta_min": -0.5,
                  "theta_max": 0.5, "d_max": 0.04},
    "target": [0.002, 0.025],
    "obstacles": [[[-0.004, 0.01], [0.0, 0.01], [0.0, 0.014], [-0.004, 0.014]]],
    "tolerances": {"target": 2.0e-3, "clearance": 2.0e-4},
}


def base_scene() -> dict[str, Any]:
    """A deep copy of :data:`BASE_SCENE`."""
    return copy.deepcopy(BASE_SCENE)


def leaf_paths(d: Any, prefix: tuple = ()) -> list[tuple]:
    """Paths (tuples of keys and list indices) to every node of a nested dict/list."""
    out = [prefix] if prefix else []
    if isinstance(d, dict):
        for k, v in d.items():
            out += leaf_paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += leaf_paths(v, prefix + (i,))
    return out


def get_path(d: Any, path: tuple) -> Any:
    """The value at ``path``."""
    for p in path:
        d = d[p]
    return d


def key_path_text(path: tuple) -> str:
    """The dotted key path the core uses for ``path`` (``tissue.regions[1].polygon``)."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


@st.composite
def mutated_scene(draw, max_mutations: int = 3) -> tuple[dict[str, Any], list[tuple]]:
    """The base scene with 1..``max_mutations`` hostile edits; returns ``(dict, edited paths)``.

    An edit replaces a node by a hostile number, a junk value, a polygon (valid or not) or a
    deep copy of another node; deletes a key or list entry; or adds an unknown key.
    """
    d = base_scene()
    edited: list[tuple] = []
    for _ in range(draw(st.integers(1, max_mutations))):
        paths = leaf_paths(d)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = get_path(d, path[:-1])
        key = path[-1]
        action = draw(st.sampled_from(["number", "number", "junk", "polygon", "delete",
                                       "unknown_key", "swap"]))
        if action == "number":
            parent[key] = draw(hostile_number())
        elif action == "junk":
            parent[key] = draw(JUNK)
        elif action == "polygon":
            parent[key] = draw(any_polygon())
        elif action == "delete":
            del parent[key]
        elif action == "unknown_key":
            if isinstance(parent, dict):
                extra = draw(st.sampled_from(["colour", "E", "d_max2", "", "x"]))
                parent[extra] = 1.0
                path = path[:-1] + (extra,)
            else:
                parent[key] = draw(hostile_number())
        else:
            other = draw(st.sampled_from(paths))
            if other[: len(path)] != path:  # not a descendant of the node replaced
                parent[key] = copy.deepcopy(get_path(d, other))
        edited.append(path)
    return d, edited


@st.composite
def valid_scene_dict(draw, max_nodes: int = 3000) -> dict[str, Any]:
    """A random *valid* scene: star-shaped boundary, optional region, material and needle.

    The geometry is a few centimetres across and the mesh coarse, so meshing takes
    milliseconds; ``max_nodes`` bounds it (the mesh builder must refuse larger meshes).
    """
    scale = draw(floats_in(0.02, 0.06))
    boundary = draw(star_polygon(r_min=0.6, r_max=1.0, n_min=3, n_max=9, scale=scale))
    d: dict[str, Any] = {
        "name": "fuzz",
        "tissue": {
            "boundary": boundary.tolist(),
            "material": {"youngs_modulus": draw(floats_in(1e2, 1e9)),
                         "poisson_ratio": draw(floats_in(-0.9, 0.49)),
                         "density": draw(floats_in(10.0, 1e4))},
            "fixed_edges": sorted(set(draw(st.lists(st.integers(0, len(boundary) - 1),
                                                    min_size=1, max_size=len(boundary))))),
            "plane": draw(st.sampled_from(["strain", "stress"])),
            "thickness": draw(floats_in(1e-4, 0.1)),
        },
        "mesh": {"kind": "triangle",
                 "max_element_area": (scale ** 2) * draw(floats_in(0.004, 0.2)),
                 "min_angle": draw(floats_in(0.0, 30.0)),
                 "max_nodes": max_nodes},
        "needle": {"curvature": draw(floats_in(0.0, 50.0)), "cut_step": 1.0e-3},
        "insertion": {"z0": -1.1 * scale, "y_min": -0.3 * scale, "y_max": 0.3 * scale,
                      "theta_min": -0.4, "theta_max": 0.4, "d_max": 2.0 * scale},
    }
    if draw(st.booleans()):
        region = draw(star_polygon(r_min=0.1, r_max=0.3, n_min=3, n_max=6, scale=scale))
        d["tissue"]["regions"] = [{"name": "r", "polygon": region.tolist(),
                                   "youngs_modulus": draw(floats_in(1e2, 1e9)),
                                   "rigid": draw(st.booleans())}]
    return d


# --------------------------------------------------------------------------------------------
# plans and planning requests
# --------------------------------------------------------------------------------------------
BEVEL = st.one_of(st.sampled_from(["left", "right"]), st.sampled_from(["either", "LEFT", "",
                                                                      "up"]), JUNK)


def plan_values() -> st.SearchStrategy[tuple[Any, Any, Any, Any]]:
    """``(y0, theta, bevel, depth)``: plausible for the base scene, or hostile."""
    return st.tuples(
        mostly(floats_in(-0.03, 0.03), hostile_number(), 0.15),
        mostly(floats_in(-0.8, 0.8), hostile_number(-10, 10), 0.15),
        mostly(st.sampled_from(["left", "right"]), BEVEL, 0.15),
        mostly(floats_in(0.0, 0.06), st.one_of(hostile_number(-1, 1), st.just(1e9)), 0.15),
    )


# --------------------------------------------------------------------------------------------
# YAML documents with anchors, aliases and repeated keys (scene_io cross-check)
# --------------------------------------------------------------------------------------------
_YAML_SCALARS = st.sampled_from(["0", "1", "-2", "1.5", "1.0e-3", "x", "name", "'q'", '"q w"',
                                 "true", "null", "~", "0x1f", "1e3"])
_YAML_KEYS = st.sampled_from(["a", "b", "c", "tissue", "'a'", '"b"', "1"])


@st.composite
def yaml_with_aliases(draw, max_leaves: int = 40) -> str:
    """A flow-style YAML document with anchors, aliases and repeated keys.

    Nested lists and mappings, some collections anchored and later ones aliasing them (never
    inside themselves), keys from a small set (so repeats happen). Returns the text;
    ``yaml.safe_load`` of it is the reference answer.
    """
    anchors: list[str] = []
    budget = [max_leaves]

    def node(depth: int) -> str:
        if anchors and draw(st.integers(0, 5)) == 0:
            return "*" + draw(st.sampled_from(anchors))
        if depth >= 4 or budget[0] <= 0 or draw(st.integers(0, 2)) == 0:
            budget[0] -= 1
            return draw(_YAML_SCALARS)
        n = draw(st.integers(0, 4))
        if draw(st.booleans()):
            body = "[" + ", ".join(node(depth + 1) for _ in range(n)) + "]"
        else:
            body = "{" + ", ".join(f"{draw(_YAML_KEYS)}: {node(depth + 1)}"
                                   for _ in range(n)) + "}"
        if draw(st.integers(0, 2)) == 0:
            name = f"n{len(anchors)}"
            anchors.append(name)  # complete before any alias to it is drawn
            return f"&{name} {body}"
        return body

    items = [f"k{i}: {node(1)}" for i in range(draw(st.integers(1, 4)))]
    return "\n".join(items) + "\n"
