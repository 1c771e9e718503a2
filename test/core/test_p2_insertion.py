"""The needle in P2 (6-node quadratic) tissue: embedding, cutting rule, limits, locking (issue 17).

The channel and force points are embedded with the P2 shape functions at their barycentric
coordinates in the straight-sided corner triangle, the cut direction's deformation gradient
uses the P2 gradients there, and the compiled run works on the 6-node elements as on CST.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from insertion_scenes import make_scene, rigid_changes, simulator

from needle_planner.core import elements as el
from needle_planner.core import fidelity
from needle_planner.core.contact_disk import DISK_WEIGHTS
from needle_planner.core.errors import InvalidSceneError
from needle_planner.core.fem import P2TissueModel, TissueModel
from needle_planner.core.fidelity import probe_plan, scene_at_level
from needle_planner.core.geometry import direction, rotate_direction
from needle_planner.core.insertion import scene_element
from needle_planner.core.insertion_fast import (
    check_field,
    check_field_on,
    embed_force_point,
    field_deformation_gradient,
)
from needle_planner.core.kinematic import KinematicSimulator, radius_of_curvature
from needle_planner.core.paths import InsertionPlan, InsertionStatus
from needle_planner.core.scene import (
    find_scene,
    load_scene,
    scene_from_dict,
    scene_to_dict,
    with_mesh,
    with_needle,
)

P2 = {"mesh": {"kind": "triangle", "max_element_area": 4.0e-6, "min_angle": 28.0,
               "element": "p2"}}


def p2_scene(**changes):
    """The square test scene with P2 elements."""
    return make_scene(**P2, **changes)


@pytest.fixture(scope="module")
def p2_sim():
    return simulator(p2_scene())


# ------------------------------------------------------------------------------- the scene key


def test_mesh_element_key_defaults_to_auto_and_round_trips():
    auto = make_scene()
    assert auto.mesh.element == "auto" and scene_element(auto) == "cst"  # nu = 0.45
    assert "element" not in scene_to_dict(auto)["mesh"]  # the default is not written
    cst = make_scene(mesh={"kind": "triangle", "max_element_area": 4.0e-6, "element": "cst"})
    assert scene_to_dict(cst)["mesh"]["element"] == "cst"
    p2 = p2_scene()
    assert p2.mesh.element == "p2"
    again = scene_from_dict(scene_to_dict(p2))
    assert again.mesh.element == "p2" and scene_to_dict(again) == scene_to_dict(p2)
    # every fidelity level keeps the element (a level changes the discretization's size only)
    for level in ("fast", "accurate", "reference"):
        assert scene_at_level(p2, level).mesh.element == "p2"
        assert scene_at_level(cst, level).mesh.element == "cst"
    with pytest.raises(InvalidSceneError) as err:
        make_scene(mesh={"kind": "triangle", "max_element_area": 4.0e-6, "element": "q4"})
    assert err.value.key_path == "mesh.element" and "q4" in str(err.value)
    with pytest.raises(InvalidSceneError) as err:
        make_scene(mesh={"kind": "triangle", "max_element_area": 4.0e-6, "element": 2})
    assert err.value.key_path == "mesh.element"


def test_from_scene_builds_the_element_asked_for(p2_sim):
    cst = simulator(make_scene())
    assert isinstance(cst.model, TissueModel) and cst.element == "cst"
    assert cst.n_dofs == cst.mesh.n_dofs and cst.fe_elements.shape[1] == 3
    assert isinstance(p2_sim.model, P2TissueModel) and p2_sim.element == "p2"
    quad = p2_sim.model.quadratic
    assert p2_sim.n_dofs == quad.n_dofs == 2 * (cst.mesh.n_nodes + quad.edges.shape[0])
    assert p2_sim.fe_elements.shape == (cst.mesh.n_elements, 6)
    # the fixed FE nodes are the model's: corners as the mesh's, mid nodes of fixed edges
    fixed = np.zeros(p2_sim.n_dofs, dtype=bool)
    fixed[p2_sim.model.fixed_dofs] = True
    np.testing.assert_array_equal(np.repeat(p2_sim.fe_fixed, 2), fixed)
    np.testing.assert_array_equal(p2_sim.fe_fixed[: cst.mesh.n_nodes], cst.mesh.fixed_nodes)


# ------------------------------------------------------------------------- embedding, gradient


def _interior_points(sim, k: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.02, 0.02, k), rng.uniform(0.01, 0.05, k)])


def test_point_weights_are_the_p2_shape_functions(p2_sim):
    """A point force's nodal shares are the shape functions N_i(b) at the point.

    They sum to 1 and reproduce the point itself and every quadratic field exactly (the
    embedding interpolates, the load is work-conjugate).
    """
    km = p2_sim.kernel_mesh
    nodes = p2_sim.fe_nodes
    quad_field = np.column_stack([
        1e-3 * (1 + 30 * nodes[:, 0] - 20 * nodes[:, 1] + 900 * nodes[:, 0] * nodes[:, 1]),
        1e-3 * (400 * nodes[:, 0] ** 2 - 700 * nodes[:, 1] ** 2 + 5 * nodes[:, 1])]).ravel()
    cst = simulator(make_scene())
    cst_err = []
    for x in _interior_points(p2_sim, 20):
        idx = np.zeros(6, dtype=np.int64)
        w = np.zeros(6)
        assert embed_force_point(x[0], x[1], km, 0.0, idx, w)
        e, bary = p2_sim.locator.locate(x[None, :])
        np.testing.assert_array_equal(idx, p2_sim.fe_elements[e[0]])
        np.testing.assert_allclose(w, el.p2_shape_functions(bary[0]), rtol=0, atol=1e-15)
        assert w.sum() == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(w @ nodes[idx], x, rtol=0, atol=1e-15)
        y, z = x
        exact = 1e-3 * np.array([1 + 30 * y - 20 * z + 900 * y * z,
                                 400 * y * y - 700 * z * z + 5 * z])
        got = np.array([w @ quad_field[2 * idx], w @ quad_field[2 * idx + 1]])
        np.testing.assert_allclose(got, exact, rtol=0, atol=1e-15)
        # CST's barycentric weights interpolate the same field with an O(h^2) error
        ic, wc = np.zeros(3, dtype=np.int64), np.zeros(3)
        assert embed_force_point(x[0], x[1], cst.kernel_mesh, 0.0, ic, wc)
        np.testing.assert_allclose(wc, bary[0], rtol=0, atol=1e-15)
        cst_err.append(np.abs(np.array([wc @ quad_field[2 * ic], wc @ quad_field[2 * ic + 1]])
                              - exact).max())
    assert max(cst_err) > 1e-7
    # the disk-spread force (a uniform load: 6 weights per disk sample, merged per node),
    # still summing to 1 and centred on x; every loaded node once
    width = 6 * len(DISK_WEIGHTS)
    idx = np.zeros(width, dtype=np.int64)
    w = np.zeros(width)
    x = np.array([0.003, 0.02])
    assert embed_force_point(x[0], x[1], km, p2_sim.needle.contact_radius, idx, w)
    assert w.sum() == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(w @ nodes[idx], x, rtol=0, atol=1e-15)
    loaded = idx[w != 0.0]
    assert loaded.size == np.unique(loaded).size > 6
    # arrays too narrow for the rule are refused, not overrun
    with pytest.raises(ValueError):
        embed_force_point(x[0], x[1], km, p2_sim.needle.contact_radius, idx[:42], w[:42])


def test_cut_rule_gradient_is_the_p2_gradient(p2_sim):
    """The cut rule's F = I + grad u comes from the P2 gradients.

    Exact for a quadratic field at the point, and its contact-disk average is the gradient at
    the centre (the disk rule averages linear fields exactly); CST's constant-strain gradient
    is off for the same field.
    """
    km = p2_sim.kernel_mesh
    nodes = p2_sim.fe_nodes
    a, b = 2.0, -3.0
    u = np.column_stack([1e-3 * a * nodes[:, 0] * nodes[:, 1] * 100,
                         1e-3 * b * nodes[:, 0] ** 2 * 100]).ravel()

    def exact(y, z):
        return np.eye(2) + 0.1 * np.array([[a * z, a * y], [2 * b * y, 0.0]])

    for x in _interior_points(p2_sim, 10, seed=5):
        F = field_deformation_gradient(x[0], x[1], u, km, 0.0)
        np.testing.assert_allclose(F, exact(*x), rtol=0, atol=1e-14)
        Fd = field_deformation_gradient(x[0], x[1], u, km, p2_sim.needle.contact_radius)
        np.testing.assert_allclose(Fd, exact(*x), rtol=0, atol=1e-14)
    cst = simulator(make_scene())
    uc = u[: 2 * cst.mesh.n_nodes]
    errs = [np.abs(field_deformation_gradient(x[0], x[1], uc, cst.kernel_mesh, 0.0)
                   - exact(*x)).max() for x in _interior_points(p2_sim, 10, seed=5)]
    assert max(errs) > 1e-5


def test_a_folded_p2_element_is_diverged_although_its_corners_are_not(p2_sim):
    """A mid-edge node pushed across its element folds the curved P2 element.

    The corner triangle keeps its orientation, yet the divergence check reports an inverted
    element.
    """
    km = p2_sim.kernel_mesh
    rows = np.arange(p2_sim.n_fe_nodes, dtype=np.int64)
    u = np.zeros(p2_sim.n_dofs)
    assert check_field(km, u, rows) == (0, 0.0)
    free_el = [e for e in range(p2_sim.fe_elements.shape[0])
               if not p2_sim.fe_fixed[p2_sim.fe_elements[e]].any()]
    e = free_el[len(free_el) // 2]
    corners = p2_sim.fe_nodes[p2_sim.fe_elements[e, :3]]
    mid = p2_sim.fe_elements[e, 3]  # midpoint of edge (0, 1)
    # move it to the far corner 2 and beyond: the edge curve folds back through the element
    u[2 * mid: 2 * mid + 2] = 1.5 * (corners[2] - 0.5 * (corners[0] + corners[1]))
    why, umax = check_field(km, u, rows)
    assert why == 2 and umax == pytest.approx(float(np.hypot(*u[2 * mid: 2 * mid + 2])))
    # the model's own check agrees: exactly this element folds, its corner triangle does not
    folded = p2_sim.model.inverted_elements(u)
    assert folded[e] and np.flatnonzero(folded).tolist() == [
        f for f in np.flatnonzero(folded) if mid in p2_sim.fe_elements[f]]
    assert not p2_sim.model.inverted_elements(np.zeros(p2_sim.n_dofs)).any()
    corner_u = u[: 2 * p2_sim.mesh.n_nodes]
    assert not TissueModel.from_mesh(p2_sim.mesh).inverted_elements(corner_u).any()
    # a small move of the same node keeps the element valid
    u *= 0.05
    assert check_field(km, u, rows)[0] == 0
    assert not p2_sim.model.inverted_elements(u).any()


def test_a_bent_p2_element_whose_corner_triangle_inverts_is_not_diverged(p2_sim):
    """The P2 element's map is the element: a chord triangle that flips is no fold.

    The field ``u_z = k (Y - Yc)^2`` has ``det F = 1`` everywhere (a pure bending), and P2
    represents it exactly; with ``k`` large enough the corner triangle of an element whose
    middle vertex (in Y) lies above its chord turns over. The P2 check (compiled and the
    model's) passes it, CST's corner check, the straight element's own rule, does not.
    (Found on a refined check at the entry: a corner triangle at -0.046 of its area while the
    curved element's ``det F`` was >= 0.345 everywhere.)
    """
    km = p2_sim.kernel_mesh
    fe, x = p2_sim.fe_elements, p2_sim.fe_nodes
    free = [e for e in range(fe.shape[0]) if not p2_sim.fe_fixed[fe[e]].any()]
    e = free[len(free) // 2]
    c = x[fe[e, :3]]
    mid = int(np.argsort(c[:, 0])[1])
    lo, hi = c[np.argsort(c[:, 0])[[0, 2]]]
    chord_z = lo[1] + (c[mid, 0] - lo[0]) / (hi[0] - lo[0]) * (hi[1] - lo[1])
    sign = 1.0 if c[mid, 1] > chord_z else -1.0
    # the parabola lowers the middle vertex against the chord by k (y_mid - y_lo)(y_hi - y_mid)
    k = sign * 2.0 * abs(c[mid, 1] - chord_z) / ((c[mid, 0] - lo[0]) * (hi[0] - c[mid, 0]))
    yc = c[:, 0].mean()
    u = np.zeros(p2_sim.n_dofs)
    u[1::2] = k * (x[:, 0] - yc) ** 2
    rows = np.full(p2_sim.n_fe_nodes, -1, dtype=np.int64)
    rows[fe[e]] = fe[e]  # the element's own nodes only (the field is not zero on the fixed ones)
    one = np.array([e], dtype=np.int64)
    b, d = c[1:] + u.reshape(-1, 2)[fe[e, 1:3]] - c[0] - u.reshape(-1, 2)[fe[e, 0]]
    assert b[0] * d[1] - b[1] * d[0] < 0  # the chord triangle has turned over
    assert check_field_on(km, u, rows, one, one)[0] == 0
    assert not p2_sim.model.inverted_elements(u)[e]
    F = p2_sim.model.deformation_gradient_at(u, el.GAUSS_7.points)[e]
    np.testing.assert_allclose(np.linalg.det(F), 1.0, rtol=0, atol=1e-9)
    corner_u = u[: 2 * p2_sim.mesh.n_nodes]
    assert TissueModel.from_mesh(p2_sim.mesh).inverted_elements(corner_u)[e]
    cst = simulator(make_scene())  # the same corner mesh, CST elements
    np.testing.assert_array_equal(cst.mesh.elements, fe[:, :3])
    cst_rows = np.full(cst.mesh.n_nodes, -1, dtype=np.int64)
    cst_rows[fe[e, :3]] = fe[e, :3]
    assert check_field_on(cst.kernel_mesh, corner_u, cst_rows, one, one)[0] == 2


def test_p2_deformation_gradient_is_exact_for_a_quadratic_field(p2_sim):
    """P2 interpolates a quadratic field exactly, so F = I + grad u is exact at any point."""
    x = p2_sim.fe_nodes
    u = np.column_stack([1e-3 * x[:, 0] ** 2 / 0.03 + 0.01 * x[:, 1],
                         -2e-3 * x[:, 0] * x[:, 1] / 0.03]).reshape(-1)
    bary = el.GAUSS_7.points
    F = p2_sim.model.deformation_gradient_at(u, bary)  # (m, q, 2, 2)
    corners = p2_sim.fe_nodes[p2_sim.fe_elements[:, :3]]
    pts = el.barycentric_to_points(corners, bary)  # (m, q, 2)
    y, z = pts[..., 0], pts[..., 1]
    exact = np.empty_like(F)
    exact[..., 0, 0] = 1 + 2e-3 * y / 0.03
    exact[..., 0, 1] = 0.01
    exact[..., 1, 0] = -2e-3 * z / 0.03
    exact[..., 1, 1] = 1 - 2e-3 * y / 0.03
    np.testing.assert_allclose(F, exact, rtol=0, atol=1e-13)


def test_display_mesh_draws_p2_elements_through_their_mid_edge_nodes(p2_sim):
    """4 flat triangles per element cover it; each edge is drawn as its two halves."""
    view, mesh = p2_sim.display_mesh, p2_sim.mesh
    quad = p2_sim.model.quadratic
    assert view.nodes.shape == quad.nodes.shape and view.n_dofs == p2_sim.n_dofs
    assert view.triangles.shape == (4 * mesh.n_elements, 3)

    def areas(x, tri):
        a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
        return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])

    sub = areas(view.nodes, view.triangles)
    assert (sub > 0).all()  # counter-clockwise, as the elements
    np.testing.assert_allclose(np.bincount(view.triangle_element, weights=sub),
                               areas(mesh.nodes, mesh.elements), rtol=1e-12)
    assert view.edge_pairs.shape == (2 * quad.edges.shape[0], 2)
    half = np.linalg.norm(np.diff(view.nodes[view.edge_pairs], axis=1)[:, 0], axis=1)
    full = np.linalg.norm(np.diff(mesh.nodes[quad.edges], axis=1)[:, 0], axis=1)
    np.testing.assert_allclose(np.sort(half), np.sort(np.concatenate([full, full]) / 2),
                               rtol=1e-12)
    # the outline runs corner, mid, corner, ... around each element
    assert view.outlines.shape == (mesh.n_elements, 6)
    np.testing.assert_array_equal(view.outlines[:, 0::2], mesh.elements)
    # deformed by a quadratic field, the drawn mid-edge points lie on the exact curved edges
    x = view.nodes
    u = np.column_stack([1e-3 * x[:, 1] ** 2 / 0.03, 2e-3 * x[:, 0] ** 2 / 0.03])
    world = x + u
    mids = world[view.outlines[:, 1::2]]
    edge_mid = 0.5 * (mesh.nodes[mesh.elements] + np.roll(mesh.nodes[mesh.elements], -1, axis=1))
    exact = edge_mid + np.stack([1e-3 * edge_mid[..., 1] ** 2 / 0.03,
                                 2e-3 * edge_mid[..., 0] ** 2 / 0.03], axis=-1)
    np.testing.assert_allclose(mids, exact, rtol=0, atol=1e-15)


# ------------------------------------------------------------------ runs: compiled, corridor


@pytest.mark.parametrize("changes, plan", [
    ({}, InsertionPlan(0.0, 0.1, "left", 0.045)),
    ({"needle__slip_force": 0.0, "needle__kinetic_friction": 0.0},
     InsertionPlan(0.002, -0.2, "right", 0.045)),
    ({}, InsertionPlan(0.0, 0.0, "left", 0.2)),  # into the fixed top
    ({}, InsertionPlan(-0.001, 0.05, "right", 0.045, (0.015, 0.03))),  # two bevel flips
])
def test_p2_compiled_run_equals_the_interpreted_run(changes, plan):
    coarse = {"mesh": {"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0,
                       "element": "p2"}}
    sim = simulator(make_scene(**coarse, **changes))
    assert sim.dense_compliance() is not None  # small enough for the dense compliance
    fast = sim.simulate(plan)
    large = simulator(make_scene(**coarse, **changes))
    large.dense_max_dofs = 10  # columns on demand (the corridor)
    corridor = large.simulate(plan)
    assert 0 < large._cnodes.size < large.n_fe_nodes
    sim.use_compiled = False
    ref = sim.simulate(plan)
    assert fast.status is ref.status is corridor.status, (fast.message, ref.message)
    assert fast.cuts == ref.cuts == corridor.cuts and fast.steps == ref.steps
    for run in (fast, corridor):
        np.testing.assert_allclose(run.path, ref.path, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.s, ref.s, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.needle_world, ref.needle_world, rtol=0, atol=1e-12)
        scale = max(float(np.abs(ref.displacement).max()), 1e-12)
        np.testing.assert_allclose(run.displacement, ref.displacement, rtol=0,
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(run.tip_force, ref.tip_force, rtol=1e-9, atol=1e-12)
        assert run.max_displacement == pytest.approx(ref.max_displacement, rel=1e-9)
    # the reported field is the whole P2 field (corner nodes first, then the mid-edge nodes):
    # the model's invariants apply to it as to a CST result
    assert ref.displacement.shape == (sim.n_dofs,) == (sim.model.n_dofs,)
    assert not sim.model.inverted_elements(ref.displacement).any()
    moved = np.abs(ref.displacement).max() > 0.0  # (a frictionless needle leaves none)
    assert (sim.model.strain_energy(ref.displacement) > 0.0) == moved
    mid = ref.displacement[sim.mesh.n_dofs:]
    assert (np.abs(mid).max() > 0.0) == moved  # mid-edge nodes carry their own displacement


def test_p2_integrators_agree_in_slow_insertion():
    """Quasi-static, implicit and explicit P2 insertions agree when it is slow (as CST's)."""
    scene = make_scene(needle__insertion_speed=0.01, needle__time_step=0.05,
                       mesh={"kind": "triangle", "max_element_area": 1.6e-5, "min_angle": 28.0,
                             "element": "p2"},
                       simulation={"integrator": "quasi_static", "rayleigh_alpha": 50.0})
    plan = InsertionPlan(0.0, 0.0, "left", 0.03)
    qs = simulator(scene).simulate(plan)
    im = simulator(scene, integrator="implicit").simulate(plan)
    ex = simulator(scene, integrator="explicit").simulate(plan)
    for res in (qs, im, ex):
        assert res.status is InsertionStatus.COMPLETED
    assert im.integrator == "implicit" and ex.substeps > 10
    bend = abs(qs.tip_material[0])
    assert bend > 2e-3
    assert np.hypot(*(qs.tip_material - im.tip_material)) < 1e-5
    assert np.hypot(*(im.tip_material - ex.tip_material)) < 2e-5


# --------------------------------------------------------------------------------- physics


def _circle_error(points, entry, tangent, sign, radius):
    normal = rotate_direction(tangent, sign * math.pi / 2)
    centre = entry + radius * normal
    return float(np.max(np.abs(np.hypot(*(points - centre).T) - radius)))


@pytest.mark.parametrize("bevel", ["left", "right"])
def test_p2_stiff_tissue_approaches_the_rigid_arc(bevel):
    scene = p2_scene(**rigid_changes())
    sim = simulator(scene)
    assert sim.element == "p2"
    theta = 0.1
    res = sim.simulate(InsertionPlan(0.0, theta, bevel, 0.045))
    assert res.status is InsertionStatus.COMPLETED
    pts = res.path[res.entry_index:]
    assert len(pts) > 50
    needle = scene.needle
    R = radius_of_curvature(needle.cut_step, needle.deflection_angle)
    sign = 1 if bevel == "left" else -1
    # within 0.5 % of the radius of the tangent circle, as CST, and on the discrete rule's
    assert _circle_error(pts, pts[0], direction(theta), sign, R) < 0.005 * R
    t_half = rotate_direction(direction(theta), sign * needle.deflection_angle / 2)
    assert _circle_error(pts, pts[0], t_half, sign, R) < 1e-4 * R
    assert res.max_displacement < 1e-6


def _tip_deflection(scene, plan, kin_tip) -> float:
    res = simulator(scene).simulate(plan)
    assert res.status is InsertionStatus.COMPLETED
    return float(np.hypot(*(res.tip_world - kin_tip)))


def _with_nu(scene, nu: float):
    d = scene_to_dict(scene)
    d["tissue"]["material"]["poisson_ratio"] = nu
    for r in d["tissue"].get("regions", []):
        if "poisson_ratio" in r:
            r["poisson_ratio"] = nu
    return scene_from_dict(d)


def test_p2_does_not_lock_at_nu_0_4999_where_cst_does():
    """P2 has a limit as nu -> 0.5; CST's deflection collapses.

    The default plan of prostate_biopsy_axial (balanced mesh, quasi-static): with P2 the
    tissue's tip deflection from the rigid arc changes by < 1 % from nu = 0.499 to 0.4999 (a
    1e-4 perturbation of an incompressible material), while CST loses a third of it there and
    stays below half of P2's (measured with h / 4 and the viscous friction: 2.94 vs 0.83 mm;
    with the Coulomb friction and h / 8: P2 4.537 / 4.507 mm at nu = 0.499 / 0.4999, a 0.66 %
    change, CST 1.545 / 0.883 mm).
    """
    base = load_scene(find_scene("prostate_biopsy_axial"))
    # a fine time step: at the scene's (one cut per frame) the stick/slip events of the
    # discrete insertion move the tip by a few per cent between neighbouring materials; with
    # the Coulomb friction h / 4 still leaves 1.1 % of time-step error in the P2 change (the
    # balanced level's first-order error between cuts), h / 8 0.7 %, h / 16 0.8 %
    base = with_needle(base, time_step=base.needle.time_step / 8)
    plan = probe_plan(base)
    kin_tip = KinematicSimulator.from_scene(base).simulate(plan).tip_world
    p2 = {nu: _tip_deflection(with_mesh(_with_nu(base, nu), element="p2"), plan, kin_tip)
          for nu in (0.45, 0.499, 0.4999)}
    cst = {nu: _tip_deflection(with_mesh(_with_nu(base, nu), element="cst"), plan, kin_tip)
           for nu in (0.499, 0.4999)}
    assert abs(p2[0.4999] - p2[0.499]) < 0.01 * p2[0.499]
    assert 0.7 * p2[0.45] < p2[0.4999] < p2[0.45]  # smooth, mildly stiffer in shear-volume
    assert cst[0.4999] < 0.8 * cst[0.499]
    assert cst[0.4999] < 0.5 * p2[0.4999]


def _square_deflection(area: float, element: str, nu: float) -> float:
    """Material-tip deflection [m] from the rigid arc on the square, contact disk of 3 mm."""
    scene = make_scene(mesh={"kind": "triangle", "max_element_area": area, "min_angle": 28.0,
                             "element": element},
                       needle__contact_radius=3.0e-3,
                       tissue__material={"youngs_modulus": 50.0e3, "poisson_ratio": nu,
                                         "density": 1000.0})
    plan = InsertionPlan(0.0, 0.1, "left", 0.045)
    kin = KinematicSimulator.from_scene(scene).simulate(plan)
    res = simulator(scene).simulate(plan)
    assert res.status is InsertionStatus.COMPLETED
    return float(np.hypot(*(res.tip_material - kin.tip_material)))


@pytest.mark.xfail(strict=True, reason=(
    "issue 12: with the Coulomb friction the deflections changed and converge slowly: P2 "
    "0.466 / 0.416 / 0.700 mm and CST 0.532 / 0.564 / 0.446 / 0.723 mm (1.6e-5 ... 2.5e-7 "
    "m^2, lattice shaft nodes) at this time step (the frame advance is not resolved: the "
    "tip moves by a cut event between meshes); with cut-point shaft nodes at h / 4 "
    "(= h / 16 within 3 um) P2 0.710 / 0.692 / 0.678 and CST "
    "0.411 (one cut more) / 0.730 / 0.702 / 0.682 mm: one limit, but P2 changes 2.5 % on the "
    "first refinement (not < 1 %), an observed order ~0.5; strict: fails loudly once it "
    "passes"))
def test_cst_and_p2_converge_to_one_deflection_at_nu_0_45():
    """At nu = 0.45 both elements converge to the same cut path as the mesh is refined.

    The needle's loads are resolved by a 3 mm contact disk; the material tip's deflection from
    the rigid arc (measured 0.399, 0.397, 0.397 mm with P2 on 1.6e-5 / 4e-6 / 1e-6 m^2
    elements; CST 0.459, 0.405, 0.398 mm): P2 is within 1 % on the coarsest mesh, CST is 15 %
    off there and comes within 1 % of P2 on the mesh 16x finer.
    """
    p2_coarse = _square_deflection(1.6e-5, "p2", 0.45)
    p2_fine = _square_deflection(4e-6, "p2", 0.45)
    cst = [_square_deflection(a, "cst", 0.45) for a in (1.6e-5, 4e-6, 1e-6)]
    assert p2_fine > 1e-4  # the tissue does bend the path
    assert abs(p2_coarse - p2_fine) < 0.01 * p2_fine
    errors = [abs(c - p2_fine) for c in cst]
    assert errors[0] > 0.1 * p2_fine
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.01 * p2_fine


def test_auto_element_is_chosen_by_the_poisson_ratio():
    """``mesh.element: auto`` builds P2 where CST locks (nu >= 0.49), else CST."""
    def scene(nu, element="auto"):
        return make_scene(mesh={"kind": "triangle", "max_element_area": 4.0e-6,
                                "element": element},
                          tissue__material={"youngs_modulus": 50.0e3, "poisson_ratio": nu,
                                            "density": 1000.0})
    for nu, expected in ((0.3, "cst"), (0.45, "cst"), (0.4899, "cst"), (0.49, "p2"),
                         (0.4999, "p2")):
        assert scene(nu).mesh.element == "auto"
        assert scene_element(scene(nu)) == expected, nu
        assert el.element_for("auto", [nu]) == expected
    assert scene_from_dict(scene_to_dict(scene(0.3))).mesh.element == "auto"  # round trip
    # an explicit element is kept whatever the material
    assert scene_element(scene(0.4999, "cst")) == "cst"
    assert scene_element(scene(0.3, "p2")) == "p2"
    assert simulator(scene(0.4999)).element == "p2"
    assert simulator(scene(0.45)).element == "cst"
    # the rule is reported in every result when auto took CST, and only then
    plan = InsertionPlan(0.0, 0.0, "left", 0.02)
    assert el.MODERATE_POISSON_RULE in simulator(scene(0.45)).simulate(plan).rules
    for sc in (scene(0.4999), scene(0.45, "cst"), scene(0.45, "p2")):
        assert el.MODERATE_POISSON_RULE not in simulator(sc).simulate(plan).rules
    # switched off by its flag, the same auto scene is built with P2; the fidelity levels
    # build P2 anyway (fidelity.LEVEL_ELEMENT), a level with the scene's own rule CST
    off = fidelity.ModelRules.without(el.MODERATE_POISSON_RULE)
    as_written = dataclasses.replace(fidelity.get_level("fast"), element=None)
    assert fidelity.level_simulator(scene(0.45), as_written, rules=off).element == "p2"
    assert fidelity.level_simulator(scene(0.45), as_written).element == "cst"
    assert fidelity.level_simulator(scene(0.45), "fast").element == "p2"
    # a region's material counts too
    assert el.element_for("auto", [0.45, 0.495]) == "p2"
    assert el.LOCKING_POISSON_RATIO == 0.49
