"""The 6-node quadratic triangle (P2), issue 17.

Quadrature, shape functions, patch tests, convergence rates, HRZ mass, the explicit stability
limit, and a cross-check against scikit-fem's ``ElementTriP2`` + ``linear_elasticity`` on the
same mesh.

Measured numbers are printed (run with ``-s``) and recorded as test properties.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse.linalg
import skfem
import triangle
from skfem.models.elasticity import linear_elasticity

from needle_planner.core import elements as el
from needle_planner.core import fem
from needle_planner.core import integrators as it
from needle_planner.core.mesh import assemble_mesh, quadratic_mesh, regular_mesh
from needle_planner.core.scene import Material, Region

E0, NU0, RHO0, T0 = 60.0e3, 0.3, 1000.0, 0.01
W = 0.05  # side of the square test domain [m]


def triangle_mesh(area: float, nu: float = NU0, *, fixed=(3,), regions=(), seed_hole=False):
    """Quality Delaunay mesh (Triangle, q30) of the W x W square, as a TissueMesh."""
    v = np.array([[0, 0], [W, 0], [W, W], [0, W]], float)
    seg = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    t = triangle.triangulate({"vertices": v, "segments": seg}, f"pq30a{area:.12f}")
    return assemble_mesh(t["vertices"], t["triangles"], v, list(fixed),
                         Material(E0, nu, RHO0), regions)


def boundary_node_mask(nodes):
    tol = 1e-12 * W
    return (np.abs(nodes[:, 0]) < tol) | (np.abs(nodes[:, 0] - W) < tol) | \
        (np.abs(nodes[:, 1]) < tol) | (np.abs(nodes[:, 1] - W) < tol)


def solve_dirichlet(model, force, u_boundary_dofs, values):
    """``K u = f`` with ``u[dofs] = values`` prescribed (dofs include the model's fixed DOFs)."""
    n = model.n_dofs
    fixed = np.zeros(n, bool)
    fixed[u_boundary_dofs] = True
    fixed[model.fixed_dofs] = True
    u = np.zeros(n)
    u[u_boundary_dofs] = values
    free = np.flatnonzero(~fixed)
    k = model.K.tocsr()
    rhs = force[free] - k[free][:, fixed] @ u[fixed]
    u[free] = scipy.sparse.linalg.spsolve(k[free][:, free].tocsc(), rhs)
    return u


# ----------------------------------------------------------------------------- building blocks


@pytest.mark.parametrize("points", [3, 6, 7])
def test_quadrature_rules_are_exact_to_their_degree_and_not_beyond(points):
    rule = el.quadrature(points)
    corners = np.array([[[0.01, -0.02], [0.05, 0.0], [0.02, 0.04]]])
    area = 0.5 * abs(np.linalg.det(np.array([corners[0, 1] - corners[0, 0],
                                             corners[0, 2] - corners[0, 0]])))
    assert np.isclose(rule.weights.sum(), 1.0, rtol=0, atol=1e-14)
    assert np.allclose(rule.points.sum(axis=1), 1.0, rtol=0, atol=1e-14)

    def exact(a, b, c):  # integral of L0^a L1^b L2^c over the triangle
        return 2 * area * math.factorial(a) * math.factorial(b) * math.factorial(c) / \
            math.factorial(a + b + c + 2)

    def quad(a, b, c):
        lam = rule.points
        return area * np.sum(rule.weights * lam[:, 0] ** a * lam[:, 1] ** b * lam[:, 2] ** c)

    for a in range(rule.degree + 1):
        for b in range(rule.degree + 1 - a):
            for c in range(rule.degree + 1 - a - b):
                assert quad(a, b, c) == pytest.approx(exact(a, b, c), rel=1e-12)
    # the degree is sharp: some monomial of degree + 1 is not integrated exactly
    d = rule.degree + 1
    errors = [abs(quad(a, d - a, 0) - exact(a, d - a, 0)) / exact(a, d - a, 0)
              for a in range(d + 1)]
    assert max(errors) > 1e-6


def test_p2_shape_functions_are_a_nodal_partition_of_unity_with_correct_gradients():
    nodal = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [.5, .5, 0], [0, .5, .5], [.5, 0, .5]])
    assert np.allclose(el.p2_shape_functions(nodal), np.eye(6), rtol=0, atol=1e-15)
    rng = np.random.default_rng(3)
    lam = rng.dirichlet(np.ones(3), size=20)
    assert np.allclose(el.p2_shape_functions(lam).sum(axis=1), 1.0, rtol=0, atol=1e-14)
    corners = np.array([[[0.0, 0.0], [0.03, 0.01], [0.005, 0.02]]])
    grad, area = el.p2_shape_gradients(corners, lam)
    assert area[0] == pytest.approx(0.5 * (0.03 * 0.02 - 0.005 * 0.01), rel=1e-14)
    assert np.allclose(grad.sum(axis=2), 0.0, rtol=0, atol=1e-10)  # sum N_i = 1
    # central differences in physical coordinates
    x = el.barycentric_to_points(corners, lam)[0]
    tmat = np.column_stack([corners[0, 0] - corners[0, 2], corners[0, 1] - corners[0, 2]])

    def bary_of(points):
        l01 = np.linalg.solve(tmat, (points - corners[0, 2]).T).T
        return np.column_stack([l01, 1 - l01.sum(axis=1)])

    h = 1e-7
    for d in range(2):
        dx = np.zeros(2)
        dx[d] = h
        fd = (el.p2_shape_functions(bary_of(x + dx)) - el.p2_shape_functions(bary_of(x - dx))) \
            / (2 * h)
        assert np.allclose(fd, grad[0, :, :, d], rtol=0, atol=1e-5 * np.abs(grad).max())


def test_quadratic_minimum_on_a_triangle_is_exact_and_below_every_sample():
    """The exact minimum of a P2 field over its triangle, against dense sampling.

    Random quadratics: never above the smallest of 20,301 samples, and within the sampling's
    own error of it. Constructed ones: an interior minimum the 6 nodes do not see
    (``(s - 1/3)^2 + (t - 1/3)^2 - 0.01``: every nodal value positive, minimum -0.01), an edge
    minimum and a corner minimum.
    """
    n = 200
    st = np.array([(i / n, j / n) for i in range(n + 1) for j in range(n + 1 - i)])
    shape = el.p2_shape_functions(np.column_stack([1 - st.sum(axis=1), st]))
    rng = np.random.default_rng(11)
    values = rng.normal(size=(500, 6))
    exact = fem.quadratic_mins_on_triangles(values)
    sampled = (values @ shape.T).min(axis=1)
    assert np.all(exact <= sampled + 1e-12)
    # the compiled rule (the kernels') is the plain one
    assert all(fem.quadratic_min_compiled(v) == el.quadratic_min_on_triangle(v) for v in values)
    assert np.max(sampled - exact) < 1e-3  # the grid's spacing 1/200 squared, times the curvature

    def nodal(q):
        return np.array([q(s, t) for s, t in ((0, 0), (1, 0), (0, 1), (.5, 0), (.5, .5), (0, .5))])

    bowl = nodal(lambda s, t: (s - 1 / 3) ** 2 + (t - 1 / 3) ** 2 - 0.01)
    assert bowl.min() > 0 and el.quadratic_min_on_triangle(bowl) == pytest.approx(-0.01, abs=1e-15)
    edge = nodal(lambda s, t: (s - 0.3) ** 2 + t + 0.2)  # on t = 0 at s = 0.3
    assert el.quadratic_min_on_triangle(edge) == pytest.approx(0.2, abs=1e-15)
    slant = nodal(lambda s, t: (s - t) ** 2 - 2 * (s + t) + 3)  # on s + t = 1 at s = t = 1/2
    assert el.quadratic_min_on_triangle(slant) == pytest.approx(1.0, abs=1e-14)
    corner = nodal(lambda s, t: 2 + s - t * t)  # at corner 2 (s, t) = (0, 1)
    assert el.quadratic_min_on_triangle(corner) == pytest.approx(1.0, abs=1e-15)


def test_p2_element_stiffness_is_symmetric_psd_with_exactly_three_rigid_modes():
    corners = np.array([[[0.0, 0.0], [0.004, 0.001], [0.001, 0.0035]]])
    d = fem.constitutive_matrix(E0, NU0, "strain")[None]
    ke3 = el.p2_element_stiffness(corners, d, T0, 3)
    ke6 = el.p2_element_stiffness(corners, d, T0, 6)
    ke7 = el.p2_element_stiffness(corners, d, T0, 7)
    # full integration: the degree-2 integrand is exact with every rule
    assert np.allclose(ke3, ke6, rtol=0, atol=1e-12 * np.abs(ke3).max())
    assert np.allclose(ke3, ke7, rtol=0, atol=1e-12 * np.abs(ke3).max())
    assert np.allclose(ke3, ke3.transpose(0, 2, 1), rtol=0, atol=1e-12 * np.abs(ke3).max())
    lam = np.linalg.eigvalsh(ke3[0])
    assert np.all(lam[:3] < 1e-10 * lam[-1]) and lam[3] > 1e-3 * lam[-1]
    x6 = np.vstack([corners[0], 0.5 * (corners[0, el.P2_EDGES[:, 0]]
                                       + corners[0, el.P2_EDGES[:, 1]])])
    modes = fem.rigid_body_modes(x6)
    assert np.allclose(ke3[0] @ modes, 0.0, rtol=0, atol=1e-10 * np.abs(ke3).max() * 0.004)


def test_quadratic_mesh_keeps_corner_nodes_and_fixes_mid_edge_nodes_of_fixed_edges():
    mesh = regular_mesh(0.0, 0.04, 0.0, 0.02, 0.005, fixed_sides=("bottom",))
    quad = quadratic_mesh(mesh)
    n, m = mesh.n_nodes, mesh.n_elements
    # Euler: edges = nodes + elements - 1 for a simply connected triangulation
    assert quad.edges.shape[0] == n + m - 1
    assert quad.n_nodes == n + quad.edges.shape[0]
    assert np.array_equal(quad.nodes[:n], mesh.nodes)
    assert np.array_equal(quad.elements[:, :3], mesh.elements)
    mids = quad.nodes[quad.elements[:, 3:]]
    corners = quad.nodes[quad.elements[:, :3]]
    assert np.allclose(mids, 0.5 * (corners + corners[:, [1, 2, 0]]), rtol=0, atol=1e-15)
    # every interior edge is shared by two elements: each mid node appears in 1 or 2 elements
    counts = np.bincount(quad.elements[:, 3:].ravel(), minlength=quad.n_nodes)[n:]
    assert set(np.unique(counts)) == {1, 2}
    on_bottom = np.isclose(quad.nodes[:, 1], 0.0)
    assert np.array_equal(quad.fixed_nodes, on_bottom)


def test_quadratic_mesh_fixes_the_mid_edge_nodes_of_rigid_elements():
    bone = Region("bone", np.array([[0.0, 0.0], [0.02, 0.0], [0.02, 0.01], [0.0, 0.01]]),
                  Material(1e9, 0.3, 2000.0, rigid=True))
    mesh = regular_mesh(0.0, 0.04, 0.0, 0.02, 0.005, regions=(bone,), fixed_sides=("top",))
    quad = quadratic_mesh(mesh)
    rigid_mid = np.unique(quad.elements[mesh.rigid_elements, 3:])
    assert rigid_mid.size > 0 and np.all(quad.fixed_nodes[rigid_mid])
    model = fem.P2TissueModel.from_mesh(mesh, "strain", T0)
    assert model.active_elements.size == int((~mesh.rigid_elements).sum())


# ----------------------------------------------------------------------------- mass


def test_hrz_lumped_mass_is_positive_and_totals_rho_area_thickness():
    assert np.allclose(el.p2_lumped_mass_fractions(), el.P2_HRZ_FRACTIONS, rtol=0, atol=1e-15)
    assert el.P2_HRZ_FRACTIONS.sum() == pytest.approx(1.0, abs=1e-15)
    # the plain row sum of the consistent P2 mass gives zero corner masses (why HRZ)
    row_sum = el.p2_scalar_mass(np.ones(1))[0].sum(axis=1)
    assert np.allclose(row_sum[:3], 0.0, atol=1e-15) and np.allclose(row_sum[3:], 1 / 3)
    # and the consistent mass integrates to the area
    assert el.p2_scalar_mass(np.array([2.5]))[0].sum() == pytest.approx(2.5, rel=1e-14)

    inner = Region("lesion", np.array([[0.01, 0.01], [0.03, 0.01], [0.03, 0.03], [0.01, 0.03]]),
                   Material(30e3, 0.45, 1500.0))
    mesh = triangle_mesh(2e-5, regions=(inner,))
    model = fem.P2TissueModel.from_mesh(mesh, "strain", T0)
    area = np.abs(fem._signed_areas(mesh.nodes, mesh.elements))
    expected = T0 * np.sum(mesh.density * area)
    assert mesh.density.min() < mesh.density.max()  # two densities
    used = np.unique(model.quadratic.elements)
    assert np.all(model.mass.reshape(-1, 2)[used] > 0.0)
    assert model.mass[0::2].sum() == pytest.approx(expected, rel=1e-13)
    assert model.mass[1::2].sum() == pytest.approx(expected, rel=1e-13)
    assert fem.lumped_mass_p2(model.quadratic.nodes, model.quadratic.elements, mesh.density,
                              T0) == pytest.approx(model.mass, rel=1e-15)
    with pytest.raises(fem.InvalidMaterialError, match="material.density"):
        fem.lumped_mass_p2(model.quadratic.nodes, model.quadratic.elements, 0.0, T0)


# ----------------------------------------------------------------------------- patch tests


@pytest.mark.parametrize("plane, nu", [("strain", 0.3), ("strain", 0.4999), ("stress", 0.4999)])
def test_patch_test_linear_field_is_reproduced_to_round_off(plane, nu):
    mesh = triangle_mesh(4e-5, nu=nu, fixed=())
    mesh = type(mesh)(**{**mesh.__dict__, "fixed_nodes": np.zeros(mesh.n_nodes, bool),
                         "boundary_edge_fixed": np.zeros(mesh.boundary_edges.shape[0], bool)})
    quad = quadratic_mesh(mesh)
    assert quad.nodes.shape[0] > 100
    a = np.array([[1e-3, -2e-3], [0.5e-3, 1.5e-3]])  # du/dX [-]
    c = np.array([1e-4, -3e-4])
    u_exact = (quad.nodes @ a.T + c).ravel()
    on_b = np.flatnonzero(boundary_node_mask(quad.nodes))
    dofs = np.concatenate([2 * on_b, 2 * on_b + 1])
    # no supports of its own: the boundary values are the supports (all DOFs free in the model)
    model = fem.P2TissueModel.from_mesh(mesh, plane, T0, fixed_dofs=dofs)
    u = solve_dirichlet(model, np.zeros(model.n_dofs), dofs, u_exact[dofs])
    err = np.abs(u - u_exact).max() / np.abs(u_exact).max()
    # round-off grows with the conditioning (lambda + 2 mu) / mu: 3.5 at nu = 0.3, 5e3 at 0.4999
    lam, mu = fem.lame_parameters(E0, nu)
    tol = 1e-15 * (lam + 2 * mu) / mu * 1e3
    assert err < tol
    # constant strain everywhere, at every quadrature point (gradients: x W / h ~ 10 more)
    eps = model.strain_at(u, el.GAUSS_7.points)
    eps_exact = np.array([a[0, 0], a[1, 1], a[0, 1] + a[1, 0]])
    assert np.abs(eps - eps_exact).max() < 10 * tol * np.abs(eps_exact).max()
    # interior nodes feel no force: K u_exact vanishes off the boundary
    r = model.K @ u_exact
    interior = np.setdiff1d(np.arange(model.n_dofs), dofs)
    assert np.abs(r[interior]).max() < 1e-12 * np.abs(model.K @ u_exact).max() + 1e-18 * E0


def test_higher_order_patch_test_quadratic_field_with_constant_body_force_is_exact():
    """P2 contains quadratic fields: with the body force that balances one, the solve is exact."""
    nu = 0.45
    mesh = triangle_mesh(4e-5, nu=nu, fixed=())
    quad = quadratic_mesh(mesh)
    lam, mu = fem.lame_parameters(E0, nu)  # plane strain
    # u_y = A y z, u_z = B y^2 + C z^2  ->  constant second derivatives
    a_, b_, c_ = 0.3, -0.2, 0.15  # [1/m]
    y, z = quad.nodes[:, 0], quad.nodes[:, 1]
    u_exact = np.column_stack([a_ * y * z, b_ * y * y + c_ * z * z]).ravel()
    # sigma_yy = (l + 2m) A z + 2 l C z, sigma_zz = l A z + 2 (l + 2m) C z, sigma_yz = m (A + 2B) y
    # b = -div sigma: b_y = 0, b_z = -(m (A + 2B) + l A + 2 (l + 2m) C)
    b_y = 0.0
    b_z = -(mu * (a_ + 2 * b_) + lam * a_ + (lam + 2 * mu) * 2 * c_)
    model_free = fem.P2TissueModel.from_mesh(
        mesh, "strain", T0, fixed_dofs=np.arange(2 * quad.n_nodes).reshape(-1, 2)[
            boundary_node_mask(quad.nodes)].ravel())
    # consistent load t * integral N_i b (b constant): exact with the 6-point rule
    nq = el.p2_shape_functions(el.GAUSS_6.points)
    corners = quad.nodes[quad.elements[:, :3]]
    _, area = el.barycentric_gradients(corners)
    load = T0 * area[:, None] * (el.GAUSS_6.weights @ nq)[None, :]  # (m, 6)
    f = np.zeros(model_free.n_dofs)
    np.add.at(f, 2 * quad.elements, load * b_y)
    np.add.at(f, 2 * quad.elements + 1, load * b_z)
    dofs = model_free.fixed_dofs
    u = solve_dirichlet(model_free, f, dofs, u_exact[dofs])
    assert np.abs(u - u_exact).max() < 1e-11 * np.abs(u_exact).max()


# ----------------------------------------------------------------------------- convergence


def _mms_fields(lam, mu, kind="general", amp=1e-3):
    """Smooth exact fields (u, strain, body force b = -div sigma [N/m^3]) for the MMS study.

    ``general``: u = amp [sin(a y + b z), cos(c y + d z)] (div u = O(1)); ``solenoidal``:
    u = curl psi with psi = amp / k [sin(a y + b z) + cos(c y + d z)] (div u = 0, the regime
    of a nearly incompressible solid; b = -mu lap u does not grow with lambda).
    """
    a, b, c, d = np.array([1.3, 0.7, 0.9, 1.6]) * np.pi / W

    if kind == "general":
        def u(p):
            return amp * np.stack([np.sin(a * p[..., 0] + b * p[..., 1]),
                                   np.cos(c * p[..., 0] + d * p[..., 1])], axis=-1)

        def strain(p):
            cy = amp * np.cos(a * p[..., 0] + b * p[..., 1])
            sz = -amp * np.sin(c * p[..., 0] + d * p[..., 1])
            return np.stack([a * cy, d * sz, b * cy + c * sz], axis=-1)

        def body(p):
            uu = u(p)
            uy, uz = uu[..., 0], uu[..., 1]
            by = ((lam + 2 * mu) * a * a + mu * b * b) * uy + (lam + mu) * c * d * uz
            bz = (lam + mu) * a * b * uy + (mu * c * c + (lam + 2 * mu) * d * d) * uz
            return np.stack([by, bz], axis=-1)

        return u, strain, body

    k = a  # psi scale [1/m], so that u has the amplitude amp
    ca, cb = amp / k, amp / k

    def u(p):
        cp = np.cos(a * p[..., 0] + b * p[..., 1])
        sq = np.sin(c * p[..., 0] + d * p[..., 1])
        return np.stack([ca * b * cp - cb * d * sq, -ca * a * cp + cb * c * sq], axis=-1)

    def strain(p):
        sp = np.sin(a * p[..., 0] + b * p[..., 1])
        cq = np.cos(c * p[..., 0] + d * p[..., 1])
        uyy = -ca * a * b * sp - cb * c * d * cq
        uyz = -ca * b * b * sp - cb * d * d * cq
        uzy = ca * a * a * sp + cb * c * c * cq
        return np.stack([uyy, -uyy, uyz + uzy], axis=-1)

    def body(p):
        cp = np.cos(a * p[..., 0] + b * p[..., 1])
        sq = np.sin(c * p[..., 0] + d * p[..., 1])
        k1, k2 = a * a + b * b, c * c + d * d
        return mu * np.stack([k1 * ca * b * cp - k2 * cb * d * sq,
                              -k1 * ca * a * cp + k2 * cb * c * sq], axis=-1)

    return u, strain, body


def mms_mesh(cells: int, nu: float, mesher: str):
    """W x W square: the regular mesh (``right`` diagonals) or Triangle with area (W/cells)^2/2."""
    if mesher == "triangle":
        return triangle_mesh((W / cells) ** 2 / 2, nu=nu, fixed=())
    return regular_mesh(0.0, W, 0.0, W, W / cells, material=Material(E0, nu, RHO0),
                        diagonal=mesher)


def _mms_errors(element: str, cells: int, nu: float, plane: str = "strain",
                kind: str = "general", mesher: str = "right"):
    """L2 [m^2] and energy [sqrt(J)] errors of the Dirichlet problem of a manufactured field."""
    mesh = mms_mesh(cells, nu, mesher)
    lam, mu = fem.lame_parameters(E0, nu)
    if plane == "stress":
        lam = 2 * lam * mu / (lam + 2 * mu)
    u_fn, eps_fn, body_fn = _mms_fields(lam, mu, kind)
    rule = el.GAUSS_7
    if element != "cst":
        quad = quadratic_mesh(mesh)
        nodes, elements = quad.nodes, quad.elements
        shp = el.p2_shape_functions(rule.points)  # (q, 6)
    else:
        nodes, elements = mesh.nodes, mesh.elements
        shp = rule.points  # linear shape functions are the barycentrics
    on_b = boundary_node_mask(nodes)
    dofs = np.column_stack([2 * np.flatnonzero(on_b), 2 * np.flatnonzero(on_b) + 1]).ravel()
    model = fem.tissue_model(mesh, element, plane, T0, fixed_dofs=dofs)
    corners = nodes[elements[:, :3]]
    _, area = el.barycentric_gradients(corners)
    xq = el.barycentric_to_points(corners, rule.points)  # (m, q, 2)
    wq = T0 * area[:, None] * rule.weights[None, :]
    bq = body_fn(xq)
    f = np.zeros(model.n_dofs)
    for comp in range(2):
        np.add.at(f, 2 * elements + comp, np.einsum("eq,qi,eq->ei", wq, shp, bq[..., comp]))
    u_ex = u_fn(nodes).ravel()
    u = solve_dirichlet(model, f, dofs, u_ex[dofs])
    ue = u.reshape(-1, 2)[elements]  # (m, k, 2)
    uh_q = np.einsum("qi,eid->eqd", shp, ue)
    if element != "cst":
        eps_h = model.strain_at(u, rule.points)
    else:
        eps_h = np.repeat(model.element_strain(u)[:, None, :], rule.points.shape[0], axis=1)
    de = eps_h - eps_fn(xq)
    dmat = fem.constitutive_matrix(E0, nu, "strain") if plane == "strain" else \
        fem.constitutive_matrix(E0, nu, "stress")
    l2 = np.sqrt(np.sum(wq * np.sum((uh_q - u_fn(xq)) ** 2, axis=-1)))
    energy = np.sqrt(np.sum(wq * np.einsum("eqi,ij,eqj->eq", de, dmat, de)))
    return l2, energy, W / math.sqrt(mesh.n_elements / 2)


def _rates(values, sizes):
    """Convergence rates between successive meshes, log(error) against log(size)."""
    return np.diff(np.log(values)) / np.diff(np.log(np.asarray(sizes, float)))


@pytest.mark.parametrize("mesher, kind, nu", [
    ("right", "general", 0.3), ("triangle", "general", 0.3), ("triangle", "solenoidal", 0.4999),
])
def test_manufactured_solution_rates_p2_l2_three_energy_two(mesher, kind, nu, record_property):
    cells = [4, 8, 16, 32]
    errs = np.array([_mms_errors("p2", c, nu, kind=kind, mesher=mesher) for c in cells])
    r_l2, r_en = _rates(errs[:, 0], errs[:, 2]), _rates(errs[:, 1], errs[:, 2])
    print(f"P2 MMS {mesher} {kind} nu={nu}: L2 {errs[:, 0]} rates {np.round(r_l2, 3)}; "
          f"energy {errs[:, 1]} rates {np.round(r_en, 3)}")
    record_property(f"p2_l2_rate_{mesher}_{nu}", float(r_l2[-1]))
    record_property(f"p2_energy_rate_{mesher}_{nu}", float(r_en[-1]))
    assert r_l2[-1] > 2.7 and r_l2[-2] > 2.7
    assert r_en[-1] > 1.8 and r_en[-2] > 1.8
    # and not super-optimal by accident: the rates are those of a quadratic element
    assert r_l2[-1] < 3.3 and r_en[-1] < 2.3


def test_near_incompressible_p2_error_stays_close_to_the_compressible_one_cst_does_not():
    """Locking-free: the error of a divergence-free field barely grows from nu = 0.3 to 0.4999.

    Triangle meshes of the square (the project's mesher), 32 cells per side (2.3k elements).
    """
    errs = {(e, nu): _mms_errors(e, 32, nu, kind="solenoidal", mesher="triangle")
            for e in ("p2", "cst") for nu in (0.3, 0.4999)}
    ratio = {e: errs[(e, 0.4999)][0] / errs[(e, 0.3)][0] for e in ("p2", "cst")}
    cst_rates = _rates(*np.array([_mms_errors("cst", c, nu, kind="solenoidal",
                                              mesher="triangle")[::2]
                                  for c in (16, 32) for nu in (0.3,)]).T)
    print(f"L2 error nu=0.4999 / nu=0.3: P2 {ratio['p2']:.2f}, CST {ratio['cst']:.2f}; "
          f"P2 {errs[('p2', 0.4999)][0]:.3e} vs CST {errs[('cst', 0.4999)][0]:.3e} m^2; "
          f"CST L2 rate at nu=0.3 {cst_rates[0]:.3f}")
    assert ratio["p2"] < 6.0  # measured 4.3
    assert ratio["cst"] > 10.0  # measured 60+: CST locks
    assert errs[("cst", 0.4999)][0] > 100 * errs[("p2", 0.4999)][0]
    assert 1.8 < cst_rates[0] < 2.2  # CST is second order in L2 when compressible


# ----------------------------------------------------------------------------- scikit-fem


def _skfem_system(nodes, elements6, nu, plane):
    mesh = skfem.MeshTri(np.ascontiguousarray(nodes.T), np.ascontiguousarray(elements6[:, :3].T))
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTriP2()))
    lam, mu = fem.lame_parameters(E0, nu)
    if plane == "stress":
        lam = 2 * lam * mu / (lam + 2 * mu)
    k = skfem.asm(linear_elasticity(lam, mu), basis) * T0
    return mesh, basis, k


def _dof_map(quad, mesh, basis):
    """Our DOF index -> scikit-fem DOF index."""
    n = quad.n_corner_nodes
    ours = np.empty(2 * quad.n_nodes, dtype=np.int64)
    ours[0:2 * n:2] = basis.nodal_dofs[0]
    ours[1:2 * n:2] = basis.nodal_dofs[1]
    facets = np.sort(mesh.facets.T, axis=1)
    key_sk = facets[:, 0] * n + facets[:, 1]
    key_us = quad.edges[:, 0] * n + quad.edges[:, 1]
    order = np.argsort(key_sk)
    pos = order[np.searchsorted(key_sk[order], key_us)]
    assert np.array_equal(key_sk[pos], key_us)
    ours[2 * n::2] = basis.facet_dofs[0][pos]
    ours[2 * n + 1::2] = basis.facet_dofs[1][pos]
    return ours


@pytest.mark.parametrize("plane", ["strain", "stress"])
def test_stiffness_and_static_solve_equal_scikit_fem_p2_to_round_off(plane, record_property):
    nu = 0.4999 if plane == "strain" else 0.45
    inner = Region("lesion", np.array([[0.01, 0.01], [0.03, 0.01], [0.03, 0.03], [0.01, 0.03]]),
                   Material(E0, nu, 1500.0))  # same elasticity: scikit-fem gets one material
    mesh = triangle_mesh(3e-5, nu=nu, fixed=(0,), regions=(inner,))
    model = fem.P2TissueModel.from_mesh(mesh, plane, T0)
    quad = model.quadratic
    skmesh, basis, k_sk = _skfem_system(quad.nodes[:quad.n_corner_nodes], quad.elements,
                                        nu, plane)
    assert basis.N == model.n_dofs
    perm = _dof_map(quad, skmesh, basis)
    k_ours = model.K.tocsr()
    k_sk_perm = k_sk.tocsr()[perm][:, perm]
    diff = abs(k_ours - k_sk_perm).max() / abs(k_ours).max()
    print(f"P2 stiffness vs scikit-fem ({plane}, nu={nu}, {quad.n_nodes} nodes): "
          f"max rel diff {diff:.2e}")
    record_property(f"skfem_stiffness_diff_{plane}", float(diff))
    assert diff < 1e-12

    # static solve: bottom fixed (our supports), a body load plus a point load
    rng = np.random.default_rng(7)
    f = np.zeros(model.n_dofs)
    f[model.free_dofs] = rng.normal(size=model.free_dofs.size) * 1e-3
    u = model.solve_static(f)
    f_sk = np.zeros(basis.N)
    f_sk[perm] = f
    fixed_sk = perm[model.fixed_dofs]
    u_sk = skfem.solve(*skfem.condense(k_sk, f_sk, D=fixed_sk))
    err = np.abs(u_sk[perm] - u).max() / np.abs(u).max()
    print(f"P2 static solve vs scikit-fem: max rel diff {err:.2e}")
    record_property(f"skfem_solve_diff_{plane}", float(err))
    assert err < 1e-10
    # our bottom supports are exactly scikit-fem's facet+vertex DOFs on z = 0
    bottom = np.sort(basis.get_dofs(lambda x: np.isclose(x[1], 0.0)).all())
    assert np.array_equal(bottom, np.sort(fixed_sk))


# ----------------------------------------------------------------------------- dynamics


def test_p2_explicit_stability_limit_bound_exact_and_energy():
    mesh = regular_mesh(0.0, 0.03, 0.0, 0.03, 0.006, material=Material(E0, 0.45, RHO0),
                        fixed_sides=("bottom", "left", "right"))
    p2 = fem.P2TissueModel.from_mesh(mesh, "strain", T0, rayleigh_alpha=0.0)
    cst = fem.TissueModel.from_mesh(mesh, "strain", T0, rayleigh_alpha=0.0)
    bound, exact = it.element_frequency_bound(p2), it.exact_max_frequency(p2)
    dense = np.linalg.eigvalsh(p2.K_ff.toarray() / np.sqrt(np.outer(p2.mass_free,
                                                                    p2.mass_free)))
    print(f"P2 omega_max exact {exact:.4g} bound {bound:.4g} rad/s; "
          f"CST exact {it.exact_max_frequency(cst):.4g} rad/s")
    assert exact == pytest.approx(np.sqrt(dense[-1]), rel=1e-6)
    assert bound >= exact * (1 - 1e-9)
    assert dense[0] > 0.0
    integ = it.make_integrator(p2, "explicit", 1e-3)
    dt = integ.stability.dt_critical
    assert dt == pytest.approx(2.0 / exact, rel=1e-12)
    # below the limit: undamped modified energy conserved; above: the top mode grows
    rng = np.random.default_rng(0)
    u0 = rng.normal(size=p2.free_dofs.size) * 1e-5
    v0 = np.zeros_like(u0)
    e0 = integ.modified_energy(u0, v0)
    u1, v1 = integ.advance(u0, v0, np.zeros_like(u0), 3000)
    assert integ.modified_energy(u1, v1) == pytest.approx(e0, rel=1e-9)
    fast = it.SymplecticEuler(p2, 1e-3)
    fast.substep = 1.02 * dt
    u2, _ = fast.advance(u0, v0, np.zeros_like(u0), 200)  # growth ~1.2 per sub-step
    assert np.abs(u2).max() > 1e3 * np.abs(u0).max()
    # the quasi-static and implicit integrators work on the P2 model unchanged
    f = np.zeros(p2.n_dofs)
    top = np.flatnonzero(np.isclose(p2.quadratic.nodes[:, 1], 0.03))
    f[2 * top + 1] = -1e-3 / top.size
    qs = it.make_integrator(p2, "quasi_static", 0.01).step(it.make_integrator(
        p2, "quasi_static", 0.01).initial_state(), f)
    imp = it.make_integrator(p2, "implicit", 0.01)
    s = imp.initial_state()
    for _ in range(400):
        s = imp.step(s, f)
    assert np.allclose(s.u, qs.u, rtol=0, atol=1e-6 * np.abs(qs.u).max())


def _lowest_frequencies(model, k=3):
    s = scipy.sparse.diags(1.0 / np.sqrt(model.mass_free))
    a = (s @ model.K_ff @ s).tocsc()
    lam = scipy.sparse.linalg.eigsh(a, k=k, sigma=0, which="LM", return_eigenvectors=False)
    return np.sqrt(np.sort(lam))


@pytest.mark.parametrize("nu", [0.45, 0.4999])
def test_hrz_lumped_p2_frequencies_converge_faster_than_cst(nu, record_property):
    """Lowest 3 eigenfrequencies of the 5 cm square fixed on 3 sides (the docs' 80 Hz mode)."""
    def square(h):
        return regular_mesh(0.0, W, 0.0, W, h, material=Material(E0, nu, RHO0),
                            fixed_sides=("bottom", "left", "right"))

    ref = _lowest_frequencies(fem.P2TissueModel.from_mesh(square(W / 40), "strain", T0))
    p2 = _lowest_frequencies(fem.P2TissueModel.from_mesh(square(W / 10), "strain", T0))
    cst = _lowest_frequencies(fem.TissueModel.from_mesh(square(W / 10), "strain", T0))
    cst_fine = _lowest_frequencies(fem.TissueModel.from_mesh(square(W / 40), "strain", T0))
    err_p2, err_cst = np.abs(p2 / ref - 1), np.abs(cst / ref - 1)
    print(f"nu={nu} omega [rad/s]: ref P2 40x40 {np.round(ref, 2)}, P2 10x10 {np.round(p2, 2)}, "
          f"CST 10x10 {np.round(cst, 2)}, CST 40x40 {np.round(cst_fine, 2)}")
    record_property(f"p2_frequency_error_{nu}", float(err_p2.max()))
    assert 490.0 < ref[0] < 560.0  # the ~80 Hz fundamental of docs/fem.md
    assert err_p2.max() < 5e-3  # measured 1.8e-3 (0.45) and 2.8e-3 (0.4999)
    assert err_p2.max() < 0.5 * err_cst.max()
    # the CST fine mesh agrees with the P2 reference: both approximate one model
    assert np.abs(cst_fine / ref - 1).max() < 1e-2


def test_linear_field_energy_and_forces_agree_between_cst_and_p2():
    """Both elements are exact for linear fields: same strain energy, same resultant forces."""
    mesh = triangle_mesh(5e-5, nu=0.49, fixed=(0,))
    cst = fem.TissueModel.from_mesh(mesh, "strain", T0)
    p2 = fem.P2TissueModel.from_mesh(mesh, "strain", T0)
    a = np.array([[2e-3, 1e-3], [-0.5e-3, -1e-3]])
    u1 = (mesh.nodes @ a.T).ravel()
    u2 = (p2.quadratic.nodes @ a.T).ravel()
    e1 = 0.5 * u1 @ (cst.K @ u1)
    e2 = 0.5 * u2 @ (p2.K @ u2)
    eps = np.array([a[0, 0], a[1, 1], a[0, 1] + a[1, 0]])
    exact = 0.5 * eps @ fem.constitutive_matrix(E0, 0.49, "strain") @ eps * W * W * T0
    assert e1 == pytest.approx(exact, rel=1e-12)
    assert e2 == pytest.approx(exact, rel=1e-12)
    f1, f2 = cst.K @ u1, p2.K @ u2
    assert np.allclose(f1.reshape(-1, 2).sum(axis=0), 0.0, atol=1e-12 * np.abs(f1).max())
    assert np.allclose(f2.reshape(-1, 2).sum(axis=0), 0.0, atol=1e-12 * np.abs(f2).max())
    # the P2 interpolant of a quadratic field is the field itself
    q = np.column_stack([p2.quadratic.nodes[:, 0] ** 2, p2.quadratic.nodes[:, 0]
                         * p2.quadratic.nodes[:, 1]]).ravel()
    pts = el.barycentric_to_points(p2.quadratic.nodes[p2.quadratic.elements[:, :3]],
                                   el.GAUSS_7.points)
    want = np.stack([pts[..., 0] ** 2, pts[..., 0] * pts[..., 1]], axis=-1)
    assert np.allclose(p2.displacement_at(q, el.GAUSS_7.points), want, rtol=0, atol=1e-16)


def test_p2_model_refuses_bad_input_with_named_errors():
    mesh = triangle_mesh(2e-4, fixed=())
    with pytest.raises(fem.SingularModelError, match="rigid-body"):
        fem.P2TissueModel.from_mesh(mesh, "strain", T0)
    fixed_mesh = triangle_mesh(2e-4)
    with pytest.raises(fem.InvalidSceneError, match="mesh.element"):
        fem.tissue_model(fixed_mesh, "p3")
    with pytest.raises(fem.InvalidSceneError, match="tissue.thickness"):
        fem.P2TissueModel.from_mesh(fixed_mesh, "strain", -1.0)
    with pytest.raises(fem.NeedlePlannerError, match="fixed_dofs"):
        fem.P2TissueModel.from_mesh(fixed_mesh, "strain", T0, fixed_dofs=[10**9])
    bad = type(fixed_mesh)(**{**fixed_mesh.__dict__,
                              "poisson_ratio": np.full(fixed_mesh.n_elements, 0.5)})
    with pytest.raises(fem.InvalidMaterialError, match="poisson_ratio"):
        fem.P2TissueModel.from_mesh(bad, "strain", T0)
    flipped = type(fixed_mesh)(**{**fixed_mesh.__dict__,
                                  "elements": fixed_mesh.elements[:, [0, 2, 1]]})
    with pytest.raises(fem.DegenerateElementError, match="mesh.elements"):
        fem.P2TissueModel.from_mesh(flipped, "strain", T0)
    with pytest.raises(ValueError, match="quadrature points"):
        el.quadrature(4)


def test_hand_made_mesh_without_boundary_edges_fixes_mid_nodes_between_fixed_corners():
    """The round-1 helper meshes carry no boundary edges: the clamp must hold the mid nodes."""
    ref = regular_mesh(0.0, 0.04, 0.0, 0.01, 0.005, fixed_sides=("left",), diagonal="right")
    bare = type(ref)(**{**ref.__dict__, "boundary_edges": np.zeros((0, 2), np.int64),
                        "boundary_edge_fixed": np.zeros(0, bool)})
    q_ref, q_bare = quadratic_mesh(ref), quadratic_mesh(bare)
    assert np.array_equal(q_ref.fixed_nodes, q_bare.fixed_nodes)
    assert np.array_equal(np.flatnonzero(q_bare.fixed_nodes),
                          np.flatnonzero(np.isclose(q_bare.nodes[:, 0], 0.0)))
