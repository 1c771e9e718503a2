"""Tests of needle_planner.core.scene: schema, defaults, validation errors, round trip."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import shapely
import yaml

from needle_planner.core import scene as sc
from needle_planner.core.errors import InvalidSceneError

SHIPPED = ["prostate_biopsy_axial", "prostate_sagittal", "square_three_fixed_sides"]

MINIMAL = {
    "tissue": {
        "boundary": [[0.0, 0.0], [0.04, 0.0], [0.04, 0.03], [0.0, 0.03]],
        "material": {"youngs_modulus": 50.0e3, "poisson_ratio": 0.45},
    },
    "insertion": {"z0": -0.001, "y_min": 0.01, "y_max": 0.03, "theta_min": -0.3,
                  "theta_max": 0.3, "d_max": 0.05},
}


def full_dict() -> dict:
    """A scene using every block (so every key path can be broken)."""
    d = copy.deepcopy(MINIMAL)
    d["name"] = "full"
    d["tissue"]["regions"] = [
        {"name": "soft", "polygon": [[0.005, 0.005], [0.02, 0.005], [0.02, 0.02]],
         "youngs_modulus": 10e3},
        {"name": "bone", "polygon": [[0.03, 0.02], [0.04, 0.02], [0.04, 0.03], [0.03, 0.03]],
         "rigid": True},
    ]
    d["tissue"]["fixed_edges"] = [1, 2]
    d["mesh"] = {"kind": "triangle", "max_element_area": 1e-5, "min_angle": 25.0,
                 "needle_corridor_area": 4e-6,
                 "refine": [{"polygon": [[0.01, 0.0], [0.02, 0.0], [0.02, 0.01]],
                             "max_element_area": 2e-6}]}
    d["needle"] = {"curvature": 8.0, "cut_force": 0.2}
    d["simulation"] = {"integrator": "implicit"}
    d["target"] = [0.02, 0.02]
    d["obstacles"] = [[[0.025, 0.01], [0.03, 0.01], [0.03, 0.015]]]
    d["tolerances"] = {"target": 5e-4, "clearance": 1e-4}
    return d


def test_minimal_scene_gets_documented_defaults():
    s = sc.scene_from_dict(MINIMAL)
    assert s.name == "scene" and s.description == ""
    assert s.tissue.plane == "strain" and s.tissue.thickness == 0.01
    assert s.tissue.material.density == 1000.0 and not s.tissue.material.rigid
    assert s.tissue.regions == () and s.tissue.fixed_edges == ()
    n = s.needle
    assert (n.insertion_speed, n.time_step, n.cut_step) == (0.05, 0.01, 5.0e-4)
    assert n.curvature == pytest.approx(10.0, rel=1e-12)
    assert n.deflection_angle == pytest.approx(2 * math.asin(10.0 * 5e-4 / 2), rel=1e-15)
    assert (n.cut_force, n.slip_force, n.kinetic_friction) == (0.3, 0.05, 1.0)
    assert (n.contact_radius, n.shaft_node_spacing, n.stick_velocity_tolerance) == (
        6.0e-4, 2.0e-3, 0.05)
    assert s.simulation == sc.SimulationSpec("quasi_static", 10.0, 0.0, 0.9, 20000)
    assert s.mesh.kind == "triangle" and s.mesh.max_element_area == 2.0e-5
    assert s.mesh.min_angle == 28.0 and s.mesh.max_nodes == 200000
    assert s.mesh.refine == () and s.mesh.needle_corridor_area is None
    assert s.tolerances == sc.Tolerances(1.0e-3, 0.0)
    assert s.target is None and s.obstacles == ()


def test_region_inherits_unspecified_material_from_base():
    s = sc.scene_from_dict(full_dict())
    soft, bone = s.tissue.regions
    assert soft.material == sc.Material(10e3, 0.45, 1000.0, False)
    assert bone.material.rigid and bone.material.youngs_modulus == 50e3


def test_curvature_and_deflection_forms_agree():
    kappa, d_cut = 12.0, 5e-4
    theta_d = 2 * math.asin(kappa * d_cut / 2)
    a = sc.NeedleParams.build(curvature=kappa)
    b = sc.NeedleParams.build(deflection_angle=theta_d)
    assert a.deflection_angle == pytest.approx(theta_d, rel=1e-15)
    assert b.curvature == pytest.approx(kappa, rel=1e-12)
    assert b.radius_of_curvature == pytest.approx(1 / kappa, rel=1e-12)
    # the paper's circle radius d_cut / (2 sin(theta_d / 2))
    assert a.radius_of_curvature == pytest.approx(d_cut / (2 * math.sin(theta_d / 2)))
    assert sc.NeedleParams.build(curvature=0.0).radius_of_curvature == math.inf
    with pytest.raises(InvalidSceneError) as err:
        sc.NeedleParams.build(curvature=1.0, deflection_angle=0.001)
    assert err.value.key_path == "needle.deflection_angle"


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenes_round_trip_exactly(name, tmp_path):
    s = sc.load_scene(sc.find_scene(name))
    d = sc.scene_to_dict(s)
    assert sc.scene_to_dict(sc.scene_from_dict(d)) == d
    # through a YAML file too
    path = tmp_path / "s.yaml"
    sc.save_scene(s, path)
    assert sc.scene_to_dict(sc.load_scene(path)) == d
    assert s.name == name


def test_full_scene_round_trip_keeps_values():
    s = sc.scene_from_dict(full_dict())
    d = sc.scene_to_dict(s)
    s2 = sc.scene_from_dict(d)
    assert sc.scene_to_dict(s2) == d
    assert s2.needle == s.needle and s2.simulation == s.simulation
    assert s2.insertion == s.insertion and s2.tolerances == s.tolerances
    np.testing.assert_array_equal(s2.tissue.boundary, s.tissue.boundary)
    np.testing.assert_array_equal(s2.target, [0.02, 0.02])
    assert s2.tissue.fixed_edges == (1, 2)
    assert s2.mesh.refine[0].max_element_area == 2e-6


def test_clockwise_boundary_is_normalized_and_fixed_edges_follow_the_edges():
    d = copy.deepcopy(MINIMAL)
    cw = [[0.0, 0.0], [0.0, 0.03], [0.04, 0.03], [0.04, 0.0]]  # clockwise
    d["tissue"]["boundary"] = cw
    d["tissue"]["fixed_edges"] = [0, 3]  # (0,0)-(0,.03) left side; (.04,0)-(0,0) bottom
    s = sc.scene_from_dict(d)
    b = s.tissue.boundary
    assert sc.polygon_scale(b) > 0 and shapely.Polygon(b).exterior.is_ccw
    k = b.shape[0]
    got = {frozenset((tuple(b[e]), tuple(b[(e + 1) % k]))) for e in s.tissue.fixed_edges}
    want = {frozenset(((0.0, 0.0), (0.0, 0.03))), frozenset(((0.04, 0.0), (0.0, 0.0)))}
    assert got == want


def test_closing_vertex_and_duplicates_do_not_shift_fixed_edges():
    d = copy.deepcopy(MINIMAL)
    d["tissue"]["boundary"] = [[0, 0], [0.04, 0], [0.04, 0], [0.04, 0.03], [0, 0.03], [0, 0]]
    d["tissue"]["fixed_edges"] = [2]  # (0.04,0)-(0.04,0.03), the right side
    s = sc.scene_from_dict(d)
    (e,) = s.tissue.fixed_edges
    b = s.tissue.boundary
    assert {tuple(b[e]), tuple(b[(e + 1) % 4])} == {(0.04, 0.0), (0.04, 0.03)}
    d["tissue"]["fixed_edges"] = [1]  # the zero-length edge
    with pytest.raises(InvalidSceneError, match="zero length"):
        sc.scene_from_dict(d)


def _set(d, path, value):
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value


class _Delete:
    """Marker of a key to delete, with one name in test ids.

    A plain ``object()`` would put its address there, which differs between processes.
    """

    def __repr__(self) -> str:
        return "<delete>"


_DELETE = _Delete()
NAN = float("nan")
INF = float("inf")
BAD = [
    # (where to change, new value, expected key path)
    (("colour",), "red", "colour"),
    (("tissue", "boundry"), [], "tissue.boundry"),
    (("tissue",), _DELETE, "tissue"),
    (("insertion",), _DELETE, "insertion"),
    (("tissue", "boundary"), [[0, 0], [1, 1], [1, 0], [0, 1]], "tissue.boundary"),
    (("tissue", "boundary"), [[0, 0], [1, 0], [2, 0]], "tissue.boundary"),
    (("tissue", "boundary"), [[0, 0], [NAN, 0], [0, 1]], "tissue.boundary"),
    (("tissue", "material", "youngs_modulus"), 0.0, "tissue.material.youngs_modulus"),
    (("tissue", "material", "youngs_modulus"), -5.0, "tissue.material.youngs_modulus"),
    (("tissue", "material", "youngs_modulus"), NAN, "tissue.material.youngs_modulus"),
    (("tissue", "material", "youngs_modulus"), "stiff", "tissue.material.youngs_modulus"),
    (("tissue", "material", "poisson_ratio"), 0.5, "tissue.material.poisson_ratio"),
    (("tissue", "material", "poisson_ratio"), 0.51, "tissue.material.poisson_ratio"),
    (("tissue", "material", "poisson_ratio"), -1.0, "tissue.material.poisson_ratio"),
    (("tissue", "material", "density"), 0.0, "tissue.material.density"),
    (("tissue", "material", "density"), INF, "tissue.material.density"),
    (("tissue", "material", "stiffness"), 1.0, "tissue.material.stiffness"),
    (("tissue", "material", "poisson_ratio"), _DELETE, "tissue.material.poisson_ratio"),
    (("tissue", "material", "rigid"), True, "tissue.material.rigid"),
    (("tissue", "regions", 1, "polygon"), [[0, 0], [1, 1], [1, 0], [0, 1]],
     "tissue.regions[1].polygon"),
    (("tissue", "regions", 1, "polygon"), [[0.03, 0.02], [0.05, 0.02], [0.05, 0.03]],
     "tissue.regions[1].polygon"),  # sticks out of the boundary
    (("tissue", "regions", 0, "poisson_ratio"), 0.5, "tissue.regions[0].poisson_ratio"),
    (("tissue", "regions", 0, "youngs_modulus"), -1.0, "tissue.regions[0].youngs_modulus"),
    (("tissue", "regions", 0, "colour"), "red", "tissue.regions[0].colour"),
    (("tissue", "regions", 0, "rigid"), "yes", "tissue.regions[0].rigid"),
    (("tissue", "regions", 1, "name"), "soft", "tissue.regions[1].name"),
    (("tissue", "regions", 0, "name"), _DELETE, "tissue.regions[0].name"),
    (("tissue", "fixed_edges"), [4], "tissue.fixed_edges[0]"),
    (("tissue", "fixed_edges"), [1, -1], "tissue.fixed_edges[1]"),
    (("tissue", "fixed_edges"), [True], "tissue.fixed_edges[0]"),
    (("tissue", "fixed_edges"), [1.5], "tissue.fixed_edges[0]"),
    (("tissue", "plane"), "membrane", "tissue.plane"),
    (("tissue", "thickness"), 0.0, "tissue.thickness"),
    (("tissue", "thickness"), 1.7e308, "tissue.thickness"),
    (("mesh", "kind"), "quad", "mesh.kind"),
    (("mesh", "max_element_area"), 0.0, "mesh.max_element_area"),
    (("mesh", "min_angle"), 40.0, "mesh.min_angle"),
    (("mesh", "needle_corridor_area"), -1.0, "mesh.needle_corridor_area"),
    (("mesh", "refine", 0, "max_element_area"), NAN, "mesh.refine[0].max_element_area"),
    (("mesh", "refine", 0, "polygon"), [[0, 0], [1, 0]], "mesh.refine[0].polygon"),
    (("mesh", "max_nodes"), 0, "mesh.max_nodes"),
    (("mesh", "kind"), "regular", "mesh.spacing"),  # regular needs a spacing
    (("mesh", "spacing"), -0.001, "mesh.spacing"),
    (("needle", "insertion_speed"), 0.0, "needle.insertion_speed"),
    (("needle", "time_step"), -0.01, "needle.time_step"),
    (("needle", "cut_step"), 0.0, "needle.cut_step"),
    (("needle", "cut_force"), -0.1, "needle.cut_force"),
    (("needle", "slip_force"), -0.1, "needle.slip_force"),
    (("needle", "kinetic_friction"), -1.0, "needle.kinetic_friction"),
    (("needle", "kinetic_friction"), NAN, "needle.kinetic_friction"),
    (("needle", "contact_radius"), 0.0, "needle.contact_radius"),
    (("needle", "deflection_angle"), 0.01, "needle.deflection_angle"),  # both given
    (("needle", "curvature"), -1.0, "needle.curvature"),
    (("needle", "curvature"), 5000.0, "needle.curvature"),  # kappa * d_cut >= 2
    (("needle", "bevel"), "left", "needle.bevel"),
    (("simulation", "integrator"), "rk4", "simulation.integrator"),
    (("simulation", "rayleigh_alpha"), -1.0, "simulation.rayleigh_alpha"),
    (("simulation", "explicit_safety"), 1.5, "simulation.explicit_safety"),
    (("simulation", "max_substeps"), 0, "simulation.max_substeps"),
    (("insertion", "y_min"), 0.04, "insertion.y_max"),  # out of order
    (("insertion", "theta_min"), 0.5, "insertion.theta_max"),  # out of order
    (("insertion", "theta_max"), 0.9, "insertion.theta_max"),  # beyond pi/4
    (("insertion", "theta_min"), -0.8, "insertion.theta_min"),
    (("insertion", "d_max"), 0.0, "insertion.d_max"),
    (("insertion", "z0"), NAN, "insertion.z0"),
    (("insertion", "z0"), _DELETE, "insertion.z0"),
    (("insertion", "speed"), 1.0, "insertion.speed"),
    (("target",), [0.01, NAN], "target"),
    (("target",), [0.01, 0.02, 0.03], "target"),
    (("target",), "centre", "target"),
    (("obstacles",), [[[0, 0], [1, 1], [1, 0], [0, 1]]], "obstacles[0]"),
    (("obstacles",), [[[0.0, 0.0], [0.01, 0.0], [0.01, 0.01]],
                      [[0.005, 0.0], [0.02, 0.0], [0.02, 0.01]]], "obstacles[1]"),  # overlap
    (("obstacles",), "none", "obstacles"),
    (("tolerances", "target"), 0.0, "tolerances.target"),
    (("tolerances", "clearance"), -1e-3, "tolerances.clearance"),
    (("tolerances", "margin"), 1e-3, "tolerances.margin"),
    (("name",), 5, "name"),
]


@pytest.mark.parametrize("where, value, key_path", BAD,
                         ids=[f"{'.'.join(map(str, w))}={v!r}"[:60] for w, v, _ in BAD])
def test_validation_errors_name_key_path_and_value(where, value, key_path):
    d = full_dict()
    _set(d, where, value)
    with pytest.raises(InvalidSceneError) as err:
        sc.scene_from_dict(d)
    assert err.value.key_path == key_path
    assert str(err.value).startswith(f"{key_path}:")
    if value is not _DELETE and not (isinstance(value, float) and math.isnan(value)):
        # the message shows the offending value (or the container holding it)
        assert repr(err.value.value)[:10] in str(err.value)


def test_regular_mesh_kind_needs_a_rectangle():
    d = full_dict()
    d["mesh"] = {"kind": "regular", "spacing": 0.002}
    assert sc.scene_from_dict(d).mesh.spacing == 0.002
    d["tissue"]["boundary"] = [[0, 0], [0.04, 0], [0.03, 0.03], [0, 0.03]]
    d["tissue"]["regions"] = []
    with pytest.raises(InvalidSceneError) as err:
        sc.scene_from_dict(d)
    assert err.value.key_path == "mesh.kind"


def test_touching_obstacles_are_allowed_overlapping_are_not():
    d = full_dict()
    d["obstacles"] = [[[0.0, 0.0], [0.01, 0.0], [0.01, 0.01]],
                      [[0.01, 0.0], [0.02, 0.0], [0.01, 0.01]]]  # share an edge
    assert len(sc.scene_from_dict(d).obstacles) == 2


def test_region_touching_boundary_is_contained():
    d = full_dict()
    s = sc.scene_from_dict(d)  # the bone region shares two boundary edges
    assert s.tissue.regions[1].name == "bone"


def test_load_scene_file_errors_name_the_path(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(InvalidSceneError) as err:
        sc.load_scene(missing)
    assert str(missing) in str(err.value)
    bad = tmp_path / "bad.yaml"
    bad.write_text("tissue: [unclosed\n")
    with pytest.raises(InvalidSceneError, match="not valid YAML"):
        sc.load_scene(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(InvalidSceneError, match="empty"):
        sc.load_scene(empty)
    wrong = tmp_path / "wrong.yaml"
    d = full_dict()
    d["tissue"]["thickness"] = -1.0
    wrong.write_text(yaml.safe_dump(d))
    with pytest.raises(InvalidSceneError) as err:
        sc.load_scene(wrong)
    assert err.value.key_path == "tissue.thickness" and str(wrong) in str(err.value)


def test_load_scene_name_defaults_to_file_stem(tmp_path):
    p = tmp_path / "my_slice.yaml"
    p.write_text(yaml.safe_dump(MINIMAL))
    assert sc.load_scene(p).name == "my_slice"


def test_default_scene_path_and_installed_share_lookup(tmp_path, monkeypatch):
    p = sc.default_scene_path()
    assert p.name == "prostate_biopsy_axial.yaml" and p.is_file()
    share = tmp_path / "share" / "needle_planner" / "config" / "scenes"
    share.mkdir(parents=True)
    (share / "only_installed.yaml").write_text(yaml.safe_dump(MINIMAL))
    with pytest.raises(InvalidSceneError):
        sc.find_scene("only_installed")
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"/nonexistent:{tmp_path}")
    assert sc.find_scene("only_installed") == share / "only_installed.yaml"


def test_with_needle_revalidates_and_switches_form():
    s = sc.scene_from_dict(full_dict())
    s2 = sc.with_needle(s, curvature=15.0)
    assert s2.needle.curvature == pytest.approx(15.0, rel=1e-12)
    assert s2.needle.cut_force == s.needle.cut_force
    s3 = sc.with_needle(s, deflection_angle=0.004)
    assert s3.needle.deflection_angle == 0.004
    with pytest.raises(InvalidSceneError) as err:
        sc.with_needle(s, cut_step=-1.0)
    assert err.value.key_path == "needle.cut_step"
    assert sc.with_simulation(s, integrator="explicit").simulation.integrator == "explicit"


def test_scene_arrays_are_read_only():
    s = sc.scene_from_dict(full_dict())
    with pytest.raises(ValueError):
        s.tissue.boundary[0, 0] = 1.0
    with pytest.raises(ValueError):
        s.target[0] = 1.0


# ---------------------------------------------------------------------------------------------
# the axial biopsy scene: the target needs a curved needle
# ---------------------------------------------------------------------------------------------
def _arc(y0, z0, theta, sign, kappa, s, boundary=None):
    """Rigid-tissue needle path at depths ``s``.

    Straight from (y0, z0) until it meets ``boundary`` (if given), then a circle of
    curvature ``kappa`` turning by ``sign``.
    """
    from needle_planner.core.geometry import direction, ray_polygon_entry

    base = np.array([y0, z0])
    q = direction(theta)
    s_in = 0.0
    if boundary is not None:
        s_in = ray_polygon_entry(base, q, boundary)
        if s_in is None:
            return np.full((len(s), 2), np.inf)
    entry = base + s_in * q
    a = np.maximum(np.asarray(s) - s_in, 0.0)
    k = sign * kappa
    phi = theta + k * a
    arc = np.column_stack([entry[0] + (np.cos(theta) - np.cos(phi)) / k,
                           entry[1] + (np.sin(phi) - np.sin(theta)) / k])
    straight = base + np.asarray(s)[:, None] * q
    return np.where((np.asarray(s) < s_in)[:, None], straight, arc)


def test_axial_scene_target_unreachable_straight_reachable_curved():
    s = sc.load_scene(sc.default_scene_path())
    ins, t = s.insertion, s.target
    obstacles = [shapely.Polygon(o) for o in s.obstacles]
    prostate = next(r for r in s.tissue.regions if r.name == "prostate")
    assert shapely.Polygon(prostate.polygon).contains(shapely.Point(t))
    # straight: for each base y0 the only straight line through the target
    blocked = 0
    for y0 in np.linspace(ins.y_min, ins.y_max, 201):
        theta = math.atan2(t[0] - y0, t[1] - ins.z0)
        if not ins.theta_min <= theta <= ins.theta_max:
            blocked += 1
            continue
        line = shapely.LineString([(y0, ins.z0), tuple(t)])
        if any(line.intersects(o) for o in obstacles):
            blocked += 1
    assert blocked == 201
    # curved: constant-curvature arcs of the scene's curvature, both bevels
    kappa = s.needle.curvature
    srange = np.linspace(0.0, ins.d_max, 1601)
    best = {}
    for sign, bevel in ((1, "left"), (-1, "right")):
        for y0 in np.linspace(ins.y_min, ins.y_max, 11):
            for theta in np.linspace(ins.theta_min, ins.theta_max, 141):
                p = _arc(y0, ins.z0, theta, sign, kappa, srange, s.tissue.boundary)
                dist = np.hypot(*(p - t).T)
                i = int(np.argmin(dist))
                if dist[i] > s.tolerances.target:
                    continue
                path = shapely.LineString(p[: i + 1])
                clearance = min(path.distance(o) for o in obstacles)
                best[bevel] = max(best.get(bevel, 0.0), clearance)
    assert best["left"] > 1.5e-3 and best["right"] > 1.5e-3


# ---------------------------------------------------------------------------------------------
# docs/scene_format.md stays in step with the schema
# ---------------------------------------------------------------------------------------------
DOC = sc.scene_search_dirs()[0].parent.parent / "docs" / "scene_format.md"


def test_every_schema_key_is_documented():
    text = DOC.read_text()
    keys = set(sc.TOP_LEVEL_KEYS) | set(sc.NEEDLE_DEFAULTS) | set(sc.SIMULATION_DEFAULTS)
    keys |= set(sc.MESH_DEFAULTS) | set(sc.TOLERANCE_DEFAULTS) | set(sc.TISSUE_DEFAULTS)
    keys |= {"boundary", "material", "regions", "fixed_edges", "youngs_modulus",
             "poisson_ratio", "density", "rigid", "polygon", "spacing", "needle_corridor_area",
             "refine", "curvature", "deflection_angle", "z0", "y_min", "y_max", "theta_min",
             "theta_max", "d_max"}
    missing = sorted(k for k in keys if f"`{k}`" not in text)
    assert missing == []


def test_documented_example_loads():
    text = DOC.read_text()
    block = text.split("## Example")[1].split("```yaml")[1].split("```")[0]
    s = sc.scene_from_dict(yaml.safe_load(block))
    assert s.name == "small_square" and s.tissue.fixed_edges == (1, 2, 3)
    assert s.mesh.kind == "regular"


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_targets_lie_in_tissue_clear_of_obstacles_and_in_reach(name):
    s = sc.load_scene(sc.find_scene(name))
    t = shapely.Point(s.target)
    assert shapely.Polygon(s.tissue.boundary).contains(t)
    for r in s.tissue.regions:
        if r.material.rigid:
            assert not shapely.Polygon(r.polygon).covers(t)
    assert all(shapely.Polygon(o).distance(t) > 2e-3 for o in s.obstacles)
    ins = s.insertion
    base = np.array([0.5 * (ins.y_min + ins.y_max), ins.z0])
    assert np.hypot(*(s.target - base)) < ins.d_max
    # some constant-curvature arc (either bevel, the scene's curvature) reaches the target
    srange = np.linspace(0.0, ins.d_max, 801)
    reach = min(
        np.hypot(*(_arc(y0, ins.z0, th, sign, s.needle.curvature, srange,
                        s.tissue.boundary) - s.target).T).min()
        for y0 in np.linspace(ins.y_min, ins.y_max, 9)
        for th in np.linspace(ins.theta_min, ins.theta_max, 61)
        for sign in (1, -1)
    )
    assert reach < s.tolerances.target


def test_square_scene_target_is_on_the_rigid_bevel_left_arc():
    s = sc.load_scene(sc.find_scene("square_three_fixed_sides"))
    # 2 mm straight to the tissue at z = 0, then 40 mm of arc
    p = _arc(0.0, s.insertion.z0, 0.0, 1, s.needle.curvature, np.array([0.042]),
             s.tissue.boundary)[0]
    assert np.hypot(*(p - s.target)) < 1e-4


@pytest.mark.parametrize("where", [("needle", "cut_force"), ("insertion", "z0"),
                                   ("tissue", "material", "youngs_modulus"),
                                   ("tolerances", "target"), ("target",)])
def test_integer_beyond_float_range_is_a_scene_error(where):
    d = full_dict()
    _set(d, where, 10**400 if where != ("target",) else [10**400, 0])
    with pytest.raises(InvalidSceneError) as err:
        sc.scene_from_dict(d)
    assert err.value.key_path == ".".join(where)


@pytest.mark.parametrize("data", [b"\x80", b"name: \xff\xfe\n", b"\x89PNG\r\n\x1a\n\x00"])
def test_file_that_is_not_utf8_is_a_scene_error(tmp_path, data):
    p = tmp_path / "binary.yaml"
    p.write_bytes(data)
    with pytest.raises(InvalidSceneError, match="UTF-8") as err:
        sc.load_scene(p)
    assert err.value.key_path == "<file>"


@pytest.mark.parametrize("d, key_path", [
    ([1, 2, 3], "<scene>"),
    ("tissue", "<scene>"),
    ({1: "x", "tissue": {}, "insertion": {}}, "1"),
    ({"tissue": [], "insertion": {}}, "tissue"),
    ({"tissue": MINIMAL["tissue"], "insertion": {**MINIMAL["insertion"], 2: 0}}, "insertion.2"),
])
def test_malformed_structure_is_a_scene_error(d, key_path):
    with pytest.raises(InvalidSceneError) as err:
        sc.scene_from_dict(d)
    assert err.value.key_path == key_path
