"""Tests of the CST finite element model.

Patch test, analytic solutions, convergence rates, rigid-body modes, symmetry, kernels against
their numpy twins, local mesh changes.
"""

from __future__ import annotations

import numpy as np
import pytest
import triangle

from needle_planner.core import fem
from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.mesh import TissueMesh

E0, NU0, RHO0, T0 = 60.0e3, 0.45, 1000.0, 0.01


# ----------------------------------------------------------------------------- mesh helpers


def make_mesh(nodes, elements, fixed=None, youngs=E0, nu=NU0, rho=RHO0, rigid=None, region=None):
    nodes = np.asarray(nodes, dtype=np.float64)
    elements = np.asarray(elements, dtype=np.int64)
    m, n = elements.shape[0], nodes.shape[0]
    return TissueMesh(
        nodes=nodes, elements=elements,
        element_region=np.zeros(m, np.int64) if region is None else np.asarray(region),
        region_names=("base", "region"),
        youngs_modulus=np.broadcast_to(np.asarray(youngs, float), (m,)).copy(),
        poisson_ratio=np.broadcast_to(np.asarray(nu, float), (m,)).copy(),
        density=np.broadcast_to(np.asarray(rho, float), (m,)).copy(),
        rigid_elements=np.zeros(m, bool) if rigid is None else np.asarray(rigid, bool),
        fixed_nodes=np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool),
        boundary_edges=np.zeros((0, 2), np.int64), boundary_edge_fixed=np.zeros(0, bool),
    )


def grid(nx, ny, length=0.05, height=0.05, y0=0.0, z0=0.0, pattern="right"):
    """Structured right-triangle mesh of [y0, y0+L] x [z0, z0+H].

    Pattern 'mirror' flips the diagonal in the right half so the mesh is mirror-symmetric about
    y = y0 + L/2.
    """
    ys = np.linspace(y0, y0 + length, nx + 1)
    zs = np.linspace(z0, z0 + height, ny + 1)
    yy, zz = np.meshgrid(ys, zs, indexing="ij")
    nodes = np.column_stack([yy.ravel(), zz.ravel()])
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    i, j = i.ravel(), j.ravel()
    a, b = i * (ny + 1) + j, (i + 1) * (ny + 1) + j
    c, d = b + 1, a + 1
    flip = (i >= nx // 2) if pattern == "mirror" else np.zeros_like(i, bool)
    t1 = np.where(flip[:, None], np.column_stack([a, b, d]), np.column_stack([a, b, c]))
    t2 = np.where(flip[:, None], np.column_stack([b, c, d]), np.column_stack([a, c, d]))
    return nodes, np.vstack([t1, t2])


def unstructured(max_area=2e-5, min_angle=25.0, size=0.05, seed=0, perturb=0.2):
    """Quality Delaunay mesh of a square with interior nodes randomly perturbed."""
    sq = np.array([[0, 0], [size, 0], [size, size], [0, size]], float)
    segs = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    t = triangle.triangulate({"vertices": sq, "segments": segs},
                             f"pq{min_angle}a{max_area:.12f}")
    nodes, elements = t["vertices"].copy(), t["triangles"].astype(np.int64)
    rng = np.random.default_rng(seed)
    interior = t["vertex_markers"].ravel() == 0
    h = np.sqrt(max_area)
    nodes[interior] += perturb * h * rng.uniform(-1, 1, (interior.sum(), 2))
    area = fem._signed_areas(nodes, elements)
    assert np.all(area > 0)
    return nodes, elements, ~interior


def edge_load(nodes, on_edge, direction, traction, thickness=T0, axis=0):
    """Consistent nodal forces of a uniform traction [Pa] on a straight edge.

    The nodes ``on_edge`` are sorted along ``axis`` (the edge's tangent axis).
    """
    f = np.zeros(2 * nodes.shape[0])
    idx = np.flatnonzero(on_edge)
    idx = idx[np.argsort(nodes[idx, axis])]
    seg = np.diff(nodes[idx, axis])
    for k, ln in enumerate(seg):
        for node in (idx[k], idx[k + 1]):
            f[2 * node + direction] += 0.5 * traction * ln * thickness
    return f


# ----------------------------------------------------------------------------- constitutive


def test_lame_and_constitutive_matrix_values():
    lam, mu = fem.lame_parameters(E0, 0.3)
    assert lam == pytest.approx(E0 * 0.3 / (1.3 * 0.4), rel=1e-14)
    assert mu == pytest.approx(E0 / 2.6, rel=1e-14)
    d = fem.constitutive_matrix(E0, 0.3, "strain")
    np.testing.assert_allclose(d, [[lam + 2 * mu, lam, 0], [lam, lam + 2 * mu, 0], [0, 0, mu]],
                               rtol=1e-14)
    ds = fem.constitutive_matrix(E0, 0.3, "stress")
    lam_s = 2 * lam * mu / (lam + 2 * mu)
    np.testing.assert_allclose(ds, [[lam_s + 2 * mu, lam_s, 0], [lam_s, lam_s + 2 * mu, 0],
                                    [0, 0, mu]], rtol=1e-13)
    # Uniaxial stress in plane stress: strain s/E along, -nu s/E across.
    eps = np.linalg.solve(ds, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(eps, [1 / E0, -0.3 / E0, 0.0], rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("e,nu,key", [(0.0, 0.3, "youngs_modulus"), (-5.0, 0.3, "youngs_modulus"),
                                      (np.nan, 0.3, "youngs_modulus"), (1e20, 0.3, "youngs"),
                                      ("soft", 0.3, "youngs_modulus"), (1e3, None, "poisson"),
                                      (1e3, 0.5, "poisson_ratio"),
                                      (1e3, -1.0, "poisson_ratio"), (1e3, 0.7, "poisson_ratio")])
def test_bad_material_raises_named_error(e, nu, key):
    with pytest.raises(fem.InvalidMaterialError, match=key) as info:
        fem.constitutive_matrix(e, nu, "strain")
    assert isinstance(info.value, NeedlePlannerError)
    with pytest.raises(NeedlePlannerError, match="plane"):
        fem.constitutive_matrix(1e3, 0.3, "membrane")


# ----------------------------------------------------------------------------- elements


def test_numba_stiffness_matches_numpy_twin():
    nodes, elements, _ = unstructured(max_area=5e-5, seed=3)
    rng = np.random.default_rng(1)
    e = rng.uniform(1e3, 1e6, elements.shape[0])
    nu = rng.uniform(-0.5, 0.49, elements.shape[0])
    for plane in ("strain", "stress"):
        k1 = fem.element_stiffness(nodes, elements, e, nu, plane, 0.02, backend="numba")
        k2 = fem.element_stiffness(nodes, elements, e, nu, plane, 0.02, backend="numpy")
        scale = np.abs(k2).max(axis=(1, 2))[:, None, None]
        assert np.max(np.abs(k1 - k2) / scale) < 1e-13
        np.testing.assert_allclose(k1, np.transpose(k1, (0, 2, 1)), rtol=0, atol=1e-12 * k1.max())


def test_degenerate_and_clockwise_elements_raise():
    nodes = np.array([[0, 0], [1, 0], [0, 1], [2, 0]], float)
    with pytest.raises(fem.DegenerateElementError, match=r"mesh.elements\[0\]"):
        fem.element_gradients(nodes, [[0, 2, 1]])  # clockwise
    with pytest.raises(fem.DegenerateElementError):
        fem.element_stiffness(nodes, [[0, 1, 3]], E0, NU0, "strain", T0)  # collinear


def test_lumped_mass_total_and_thirds():
    nodes, elements, _ = unstructured(seed=2)
    m = fem.lumped_mass(nodes, elements, RHO0, T0)
    assert m[0::2].sum() == pytest.approx(RHO0 * 0.05 * 0.05 * T0, rel=1e-12)
    np.testing.assert_array_equal(m[0::2], m[1::2])
    one = fem.lumped_mass(nodes, elements[:1], RHO0, T0)
    a = fem._signed_areas(nodes, elements[:1])[0]
    np.testing.assert_allclose(one[2 * elements[0]], RHO0 * a * T0 / 3, rtol=1e-14)


# ----------------------------------------------------------------------------- patch test


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_patch_test_unstructured(seed):
    nodes, elements, on_boundary = unstructured(seed=seed)
    rng = np.random.default_rng(seed + 10)
    grad_u = rng.normal(size=(2, 2)) * 1e-3
    u = (nodes @ grad_u.T + rng.normal(size=2) * 1e-4).ravel()
    mesh = make_mesh(nodes, elements, fixed=on_boundary, nu=rng.uniform(0.1, 0.49))
    model = fem.TissueModel.from_mesh(mesh, "strain", T0)
    eps = model.element_strain(u)
    exact = np.array([grad_u[0, 0], grad_u[1, 1], grad_u[0, 1] + grad_u[1, 0]])
    assert np.max(np.abs(eps - exact)) <= 1e-10 * np.abs(exact).max()
    f = model.internal_force(u).reshape(-1, 2)
    f_interior = np.abs(f[~on_boundary]).max()
    f_boundary = np.abs(f[on_boundary]).max()
    assert f_boundary > 0
    assert f_interior <= 1e-10 * f_boundary
    # The stress of the patch is the constitutive law applied to the exact strain.
    sig = model.element_stress(u)
    np.testing.assert_allclose(sig, np.broadcast_to(model.element_D[0] @ exact, sig.shape),
                               rtol=1e-9, atol=1e-12 * np.abs(sig).max())


# ----------------------------------------------------------------------------- analytic


@pytest.mark.parametrize("plane", ["stress", "strain"])
@pytest.mark.parametrize("mesh_kind", ["grid", "unstructured"])
def test_block_under_uniform_traction_matches_analytic(plane, mesh_kind):
    length = height = 0.05
    if mesh_kind == "grid":
        nodes, elements = grid(6, 5, length, height)
    else:
        nodes, elements, _ = unstructured(seed=4)
    nu, p = 0.3, 500.0
    left = np.isclose(nodes[:, 0], 0.0)
    right = np.isclose(nodes[:, 0], length)
    bottom_left = np.flatnonzero(left & np.isclose(nodes[:, 1], 0.0))
    fixed_dofs = np.concatenate([2 * np.flatnonzero(left), 2 * bottom_left + 1])
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, nu=nu), plane, T0,
                                      fixed_dofs=fixed_dofs)
    u = model.solve_static(edge_load(nodes, right, 0, p, axis=1)).reshape(-1, 2)
    if plane == "stress":
        eyy, ezz = p / E0, -nu * p / E0
    else:
        eyy, ezz = (1 - nu * nu) * p / E0, -nu * (1 + nu) * p / E0
    exact = np.column_stack([eyy * nodes[:, 0], ezz * nodes[:, 1]])
    assert np.max(np.abs(u - exact)) <= 1e-10 * np.abs(exact).max()
    np.testing.assert_allclose(model.element_stress(u.ravel())[:, 0], p, rtol=1e-9)


def _manufactured(plane, nu):
    """u_y = u_z = a sin(pi y / L) sin(pi z / L) on [0, L]^2 (zero on the boundary)."""
    big_l, amp = 0.05, 1e-4
    lam, mu = fem.lame_parameters(E0, nu)
    if plane == "stress":
        lam = 2 * lam * mu / (lam + 2 * mu)
    w = np.pi / big_l

    def u(p):
        s = amp * np.sin(w * p[..., 0]) * np.sin(w * p[..., 1])
        return np.stack([s, s], axis=-1)

    def strain(p):
        cy, sy = np.cos(w * p[..., 0]), np.sin(w * p[..., 0])
        cz, sz = np.cos(w * p[..., 1]), np.sin(w * p[..., 1])
        dy, dz = amp * w * cy * sz, amp * w * sy * cz
        return np.stack([dy, dz, dz + dy], axis=-1)

    def body(p):
        ss = np.sin(w * p[..., 0]) * np.sin(w * p[..., 1])
        cc = np.cos(w * p[..., 0]) * np.cos(w * p[..., 1])
        b = amp * w * w * (2 * mu * ss - (lam + mu) * (cc - ss))
        return np.stack([b, b], axis=-1)

    return big_l, u, strain, body


@pytest.mark.parametrize("plane", ["stress", "strain"])
def test_manufactured_solution_convergence_rates(plane):
    nu = 0.3
    big_l, u_ex, strain_ex, body = _manufactured(plane, nu)
    hs, e_energy, e_l2 = [], [], []
    for n in (8, 16, 32, 64):
        nodes, elements = grid(n, n, big_l, big_l)
        on_b = (np.isclose(nodes, 0.0) | np.isclose(nodes, big_l)).any(axis=1)
        model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed=on_b, nu=nu),
                                          plane, T0)
        p = nodes[elements]  # (m, 3, 2)
        mids = 0.5 * (p + np.roll(p, -1, axis=1))  # edge midpoints: exact for quadratics
        area = model.area
        # Load: f_i = t * sum_e A/3 sum_q b(x_q) N_i(x_q); N_i = 1/2 at the 2 midpoints it touches.
        bq = body(mids)  # (m, 3, 2), midpoint q between node q and q+1
        fe = 0.5 * (bq + np.roll(bq, 1, axis=1)) * (T0 * area / 3.0)[:, None, None]
        f = np.zeros((nodes.shape[0], 2))
        np.add.at(f, elements, fe)
        uh = model.solve_static(f.ravel())
        # Energy-norm error with 3-point rule; L2 error with 3-point rule on u - u_h.
        de = strain_ex(mids) - model.element_strain(uh)[:, None, :]
        dmat = model.element_D
        e_en = np.einsum("eqi,eij,eqj->e", de, dmat, de) * area / 3.0 * T0
        uhe = uh.reshape(-1, 2)[elements]
        uh_mid = 0.5 * (uhe + np.roll(uhe, -1, axis=1))
        du = u_ex(mids) - uh_mid
        e_u = np.sum(du * du, axis=(1, 2)) * area / 3.0
        hs.append(big_l / n)
        e_energy.append(np.sqrt(e_en.sum()))
        e_l2.append(np.sqrt(e_u.sum()))
    rate_energy = np.polyfit(np.log(hs), np.log(e_energy), 1)[0]
    rate_l2 = np.polyfit(np.log(hs), np.log(e_l2), 1)[0]
    print(f"{plane}: energy rate {rate_energy:.3f}, L2 rate {rate_l2:.3f}")
    assert 0.9 < rate_energy < 1.15, rate_energy
    assert 1.85 < rate_l2 < 2.15, rate_l2
    # And the finest error is small compared with the solution itself.
    assert e_l2[-1] < 1e-2 * 1e-4 * big_l


# ----------------------------------------------------------------------------- K structure


def test_rigid_body_modes_symmetry_and_positive_definiteness():
    nodes, elements, on_b = unstructured(max_area=4e-5, seed=5)
    k = fem.assemble_stiffness(nodes, elements, E0, NU0, "strain", T0)
    r = fem.rigid_body_modes(nodes - nodes.mean(axis=0)) + 0.0
    r[:, 2] = fem.rigid_body_modes(nodes)[:, 2]  # rotation about the origin as well
    kr = k @ r
    scale = abs(k).max() * np.abs(r).max(axis=0)
    assert np.all(np.abs(kr).max(axis=0) <= 1e-11 * scale)
    assert abs(k - k.T).max() <= 1e-14 * abs(k).max()
    kd = k.toarray()
    ev = np.linalg.eigvalsh(kd)
    assert np.sum(np.abs(ev) < 1e-10 * ev.max()) == 3  # exactly 3 rigid modes
    fixed = np.isclose(nodes[:, 1], 0.0)
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed=fixed), "strain", T0)
    ev_ff = np.linalg.eigvalsh(model.K_ff.toarray())
    assert ev_ff.min() > 1e-8 * ev_ff.max()
    np.linalg.cholesky(model.K_ff.toarray())


def test_mirror_symmetric_mesh_and_load_give_mirror_field():
    nodes, elements = grid(8, 6, 0.04, 0.03, y0=-0.02, pattern="mirror")
    mirror = np.column_stack([-nodes[:, 0], nodes[:, 1]])
    # Map each node to its mirror image.
    keys = {tuple(np.round(p, 12)): i for i, p in enumerate(nodes)}
    partner = np.array([keys[tuple(np.round(p, 12) + 0.0)] for p in mirror])
    assert not np.array_equal(partner, np.arange(partner.size))
    fixed = np.isclose(nodes[:, 1], 0.0)
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed=fixed), "strain", T0)
    top = np.isclose(nodes[:, 1], 0.03)
    f = np.zeros(2 * nodes.shape[0])
    f += edge_load(nodes, top, 1, -200.0, axis=0)  # symmetric pressure on the top
    centre = np.flatnonzero(top & np.isclose(nodes[:, 0], 0.0))[0]
    f[2 * centre + 1] -= 0.01  # and a point force on the axis
    u = model.solve_static(f).reshape(-1, 2)
    scale = np.abs(u).max()
    assert scale > 0
    np.testing.assert_allclose(u[partner, 0], -u[:, 0], atol=1e-11 * scale)
    np.testing.assert_allclose(u[partner, 1], u[:, 1], atol=1e-11 * scale)
    assert np.abs(u[:, 0]).max() > 1e-3 * scale  # the field is not trivially symmetric


# ----------------------------------------------------------------------------- model API


def test_fields_energies_and_deformation_gradient():
    nodes, elements, on_b = unstructured(seed=6)
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed=on_b), "stress", T0)
    rng = np.random.default_rng(0)
    u = model.expand(rng.normal(size=model.free_dofs.size) * 1e-4)
    assert np.all(u[model.fixed_dofs] == 0)
    np.testing.assert_array_equal(model.restrict(model.expand(model.restrict(u))),
                                  model.restrict(u))
    # Strain energy = sum of element energies t A eps' D eps / 2.
    eps = model.element_strain(u)
    w_el = 0.5 * T0 * np.einsum("e,ei,eij,ej->", model.area, eps, model.element_D, eps)
    assert model.strain_energy(u) == pytest.approx(w_el, rel=1e-12)
    v = model.expand(rng.normal(size=model.free_dofs.size))
    assert model.kinetic_energy(v) == pytest.approx(0.5 * np.sum(model.mass * v * v), rel=1e-12)
    # F of an affine map is its matrix; deformed area = det(F) A.
    a_map = np.array([[0.2, -0.1], [0.05, -0.3]])
    ua = (nodes @ a_map.T).ravel()
    f_def = model.deformation_gradient(ua, np.arange(5))
    np.testing.assert_allclose(f_def, np.broadcast_to(np.eye(2) + a_map, (5, 2, 2)), atol=1e-12)
    np.testing.assert_allclose(model.element_areas_deformed(ua),
                               np.linalg.det(np.eye(2) + a_map) * model.area, rtol=1e-10)
    assert not model.inverted_elements(ua).any()
    flip = (nodes @ np.array([[-2.0, 0], [0, 0]]).T).ravel()  # y -> -y: every element inverts
    assert model.inverted_elements(flip).all()


def test_solve_static_reuses_factorization_and_checks_input():
    nodes, elements = grid(5, 5)
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements,
                                                fixed=np.isclose(nodes[:, 1], 0)), "strain", T0)
    rng = np.random.default_rng(3)
    f = rng.normal(size=model.n_dofs) * 1e-3
    u = model.solve_static(f)
    solver = model._cache["static"]
    assert model.solve_static(2 * f) is not None and model._cache["static"] is solver
    np.testing.assert_allclose(model.restrict(model.internal_force(u)), model.restrict(f),
                               rtol=1e-9, atol=1e-12 * np.abs(f).max())
    assert np.all(u[model.fixed_dofs] == 0)
    u2 = model.solve_static(np.column_stack([f, 2 * f]))
    np.testing.assert_allclose(u2[:, 1], 2 * u, rtol=1e-12, atol=1e-20)
    with pytest.raises(NeedlePlannerError, match="force"):
        model.solve_static(np.zeros(3))


def test_rigid_elements_are_removed_and_their_nodes_fixed():
    nodes, elements = grid(6, 6)
    cent = nodes[elements].mean(axis=1)
    rigid = (cent[:, 0] > 0.035) & (cent[:, 1] > 0.035)  # a bone in the corner (touches edges)
    fixed = np.zeros(nodes.shape[0], bool)
    fixed[np.unique(elements[rigid])] = True
    fixed |= np.isclose(nodes[:, 1], 0.0)
    e = np.where(rigid, np.nan, E0)  # the rigid material is never read
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed=fixed, youngs=e,
                                                rigid=rigid), "strain", T0)
    assert model.active_elements.size == (~rigid).sum()
    k_ref = fem.assemble_stiffness(nodes, elements[~rigid], E0, NU0, "strain", T0)
    assert abs(model.K - k_ref).max() <= 1e-12 * abs(k_ref).max()
    u = model.solve_static(np.ones(model.n_dofs) * 1e-3)
    assert np.all(np.isfinite(u)) and not model.inverted_elements(u).any()
    assert np.all(model.element_stress(u)[rigid] == 0.0)


@pytest.mark.parametrize("kwargs,key", [({"thickness": "1cm"}, "tissue.thickness"),
                                        ({"thickness": None}, "tissue.thickness"),
                                        ({"thickness": -0.01}, "tissue.thickness"),
                                        ({"rayleigh_alpha": "x"}, "simulation.rayleigh_alpha"),
                                        ({"rayleigh_beta": None}, "simulation.rayleigh_beta"),
                                        ({"rayleigh_beta": -1.0}, "simulation.rayleigh_beta")])
def test_bad_model_settings_raise_named_errors(kwargs, key):
    nodes, elements = grid(2, 2)
    mesh = make_mesh(nodes, elements, fixed=np.isclose(nodes[:, 1], 0))
    with pytest.raises(NeedlePlannerError, match=key):
        fem.TissueModel.from_mesh(mesh, **kwargs)


def test_no_support_raises_singular_model_error():
    nodes, elements = grid(3, 3)
    with pytest.raises(fem.SingularModelError, match="mesh.fixed_nodes"):
        fem.TissueModel.from_mesh(make_mesh(nodes, elements), "strain", T0)
    one = np.zeros(nodes.shape[0], bool)
    one[0] = True  # one pinned node leaves the rotation free
    with pytest.raises(fem.SingularModelError, match="1 rigid-body motion"):
        fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed=one), "strain", T0)
    one[5] = True
    fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed=one), "strain", T0)


# ----------------------------------------------------------------------------- local changes


def test_moved_node_patches_k_and_keeps_solves_exact():
    nodes, elements, on_b = unstructured(max_area=1e-5, seed=7)
    mesh = make_mesh(nodes, elements, fixed=np.isclose(nodes[:, 1], 0.0))
    model = fem.TissueModel.from_mesh(mesh, "strain", T0)
    rng = np.random.default_rng(5)
    f = rng.normal(size=(model.n_dofs, 3)) * 1e-3
    model.solve_static(f)  # factorize the parent
    moved = model
    interior = np.flatnonzero(~on_b)
    for node in interior[:6]:
        moved = moved.moved_node(node, moved.mesh.nodes[node] + rng.uniform(-1, 1, 2) * 5e-4)
        fresh = fem.TissueModel.from_mesh(moved.mesh, "strain", T0)
        assert abs(moved.K - fresh.K).max() <= 1e-12 * abs(fresh.K).max()
        np.testing.assert_allclose(moved.mass, fresh.mass, rtol=1e-12)
        np.testing.assert_allclose(moved.area, fresh.area, rtol=1e-12)
        u_low_rank = moved.solve_static(f)
        u_fresh = fresh.solve_static(f)
        assert np.abs(u_low_rank - u_fresh).max() <= 1e-10 * np.abs(u_fresh).max()
    assert moved._cache["static"].lu is model._cache["static"].lu  # no refactorization
    assert moved._cache["static"].changed.size > 0
    assert model.mesh.nodes[interior[0]] is not moved.mesh.nodes[interior[0]]
    np.testing.assert_array_equal(model.mesh.nodes, nodes)  # the parent is unchanged
    with pytest.raises(fem.DegenerateElementError):
        # Moving a node across its neighbours inverts an element.
        far = moved.mesh.nodes[interior[0]] + np.array([0.02, 0.02])
        moved.moved_node(interior[0], far)


def test_moved_node_refactorizes_past_the_low_rank_limit(monkeypatch):
    nodes, elements, on_b = unstructured(max_area=2e-5, seed=8)
    model = fem.TissueModel.from_mesh(
        make_mesh(nodes, elements, fixed=np.isclose(nodes[:, 1], 0.0)), "stress", T0)
    assert model.K_free is model.K_ff
    f = np.random.default_rng(9).normal(size=model.n_dofs)
    model.solve_static(f)
    interior = np.flatnonzero(~on_b)
    one = model.moved_node(interior[0], nodes[interior[0]] + 2e-4)
    assert one._cache["static"].lu is model._cache["static"].lu  # few DOFs: Woodbury
    # Lower the limit to the DOFs changed so far: the next move crosses it.
    monkeypatch.setattr(fem, "MAX_LOW_RANK_DOFS", one._cache["static"].changed.size)
    far = interior[np.argmax(np.linalg.norm(nodes[interior] - nodes[interior[0]], axis=1))]
    two = one.moved_node(far, nodes[far] - 2e-4)
    assert two._cache["static"].lu is not model._cache["static"].lu  # past it: refactorized
    assert two._cache["static"].changed.size == 0
    u_fresh = fem.TissueModel.from_mesh(two.mesh, "stress", T0).solve_static(f)
    assert np.abs(two.solve_static(f) - u_fresh).max() <= 1e-10 * np.abs(u_fresh).max()
