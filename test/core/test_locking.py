"""Volumetric locking of the tissue elements as nu -> 0.5 (plane strain), issue 17.

Reference: the exact plane-elasticity solution of a cantilever under a parabolic end shear
(Timoshenko & Goodier, sec. 21), with its displacements prescribed on the supported end and its
traction on the loaded end, so that the finite element answer converges to it exactly; plane
strain uses ``E' = E / (1 - nu^2)``, ``nu' = nu / (1 - nu)`` in the plane-stress formulas.
Measured numbers are printed (run with ``-s``) and recorded as test properties; the table is in
``docs/fem.md``.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg
import triangle
from test_p2_element import _mms_errors  # the manufactured-solution study

from needle_planner.core import fem
from needle_planner.core.mesh import assemble_mesh, regular_mesh
from needle_planner.core.scene import Material

E0, RHO0, T0 = 60.0e3, 1000.0, 0.01
LENGTH, HEIGHT, LOAD = 0.08, 0.02, 0.01  # [m], [m], end shear force [N]
NUS = (0.45, 0.49, 0.499, 0.4999)


def exact_displacement(points, nu, plane="strain"):
    """Timoshenko-Goodier cantilever: clamped-ish at y = 0, shear LOAD (+z) at y = LENGTH."""
    e, n = (E0, nu) if plane == "stress" else (E0 / (1 - nu**2), nu / (1 - nu))
    inertia = T0 * HEIGHT**3 / 12
    y, z = points[..., 0], points[..., 1]
    c = LOAD / (6 * e * inertia)
    uy = -c * z * ((6 * LENGTH - 3 * y) * y + (2 + n) * (z**2 - HEIGHT**2 / 4))
    uz = c * (3 * n * z**2 * (LENGTH - y) + (4 + 5 * n) * HEIGHT**2 * y / 4
              + (3 * LENGTH - y) * y**2)
    return np.stack([uy, uz], axis=-1)


def tip_deflection_exact(nu, plane="strain"):
    """u_z at (LENGTH, 0): P L^3 / (3 E' I) + (4 + 5 nu') P H^2 L / (24 E' I) [m]."""
    return float(exact_displacement(np.array([LENGTH, 0.0]), nu, plane)[1])


def regular_beam(cells_z: int, nu: float, diagonal: str = "right"):
    return regular_mesh(0.0, LENGTH, -HEIGHT / 2, HEIGHT / 2, HEIGHT / cells_z,
                        material=Material(E0, nu, RHO0), fixed_sides=("left",),
                        diagonal=diagonal)


def triangle_beam(max_area: float, nu: float):
    v = np.array([[0, -HEIGHT / 2], [LENGTH, -HEIGHT / 2], [LENGTH, 0.0], [LENGTH, HEIGHT / 2],
                  [0, HEIGHT / 2]])
    seg = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 0]])
    t = triangle.triangulate({"vertices": v, "segments": seg}, f"pq30a{max_area:.12f}")
    box = np.array([[0, -HEIGHT / 2], [LENGTH, -HEIGHT / 2], [LENGTH, HEIGHT / 2],
                    [0, HEIGHT / 2]])
    return assemble_mesh(t["vertices"], t["triangles"], box, [3], Material(E0, nu, RHO0))


def tip_ratio(mesh, element: str, nu: float, plane: str = "strain") -> float:
    """FE tip deflection / exact, with the exact displacements on the supported end."""
    model = fem.tissue_model(mesh, element, plane, T0)
    nodes = model.quadratic.nodes if element == "p2" else mesh.nodes
    inertia = T0 * HEIGHT**3 / 12
    f = np.zeros(model.n_dofs)
    g, w = np.polynomial.legendre.leggauss(5)
    s, w = 0.5 * (g + 1), 0.5 * w
    edges = mesh.boundary_edges
    loaded = np.all(np.isclose(mesh.nodes[edges][:, :, 0], LENGTH), axis=1)
    for a, b in edges[loaded]:
        pa, pb = mesh.nodes[a], mesh.nodes[b]
        z = pa[1] + s * (pb[1] - pa[1])
        traction = LOAD / (2 * inertia) * (HEIGHT**2 / 4 - z**2) * T0  # [N/m] along the edge
        if element == "p2":
            k = np.flatnonzero(np.all(model.quadratic.edges == sorted((a, b)), axis=1))[0]
            ids = [a, b, model.quadratic.n_corner_nodes + k]
            shape = np.stack([(1 - s) * (1 - 2 * s), s * (2 * s - 1), 4 * s * (1 - s)])
        else:
            ids, shape = [a, b], np.stack([1 - s, s])
        length = np.linalg.norm(pb - pa)
        for i, node in enumerate(ids):
            f[2 * node + 1] += length * np.sum(w * shape[i] * traction)
    assert f.sum() == pytest.approx(LOAD, rel=1e-12)  # the traction integrates to the load
    u = np.zeros(model.n_dofs)
    fixed, free = model.fixed_dofs, model.free_dofs
    u[fixed] = exact_displacement(nodes, nu, plane).ravel()[fixed]
    k = model.K.tocsr()
    rhs = f[free] - k[free][:, fixed] @ u[fixed]
    u[free] = scipy.sparse.linalg.spsolve(model.K_ff.tocsc(), rhs)
    tip = np.flatnonzero(np.isclose(nodes[:, 0], LENGTH) & np.isclose(nodes[:, 1], 0.0))
    assert tip.size == 1
    return float(u[2 * tip[0] + 1] / tip_deflection_exact(nu, plane))


def test_supported_end_of_the_reference_is_fixed_on_p2_mid_edge_nodes_too():
    mesh = regular_beam(4, 0.3)
    model = fem.tissue_model(mesh, "p2", "strain", T0)
    x = model.quadratic.nodes
    on_support = np.isclose(x[:, 0], 0.0)
    assert np.array_equal(np.unique(model.fixed_dofs // 2), np.flatnonzero(on_support))
    # compressible control: both elements converge to the exact solution
    assert tip_ratio(regular_beam(8, 0.3), "p2", 0.3) == pytest.approx(1.0, abs=2e-4)
    assert tip_ratio(regular_beam(8, 0.3), "cst", 0.3) == pytest.approx(1.0, abs=0.06)


def test_cantilever_locking_table_cst_locks_p2_does_not(record_property):
    """16 x 4 cells, uniform diagonals (128 elements, the round-1 CST locking mesh)."""
    table = {(e, nu): tip_ratio(regular_beam(4, nu), e, nu) for e in ("cst", "p2") for nu in NUS}
    fine = {nu: tip_ratio(regular_beam(8, nu), "p2", nu) for nu in NUS}
    for (e, nu), r in table.items():
        record_property(f"tip_ratio_{e}_{nu}", float(r))
    print("tip / exact (128 el):", {f"{e} {nu}": round(r, 5) for (e, nu), r in table.items()},
          "P2 512 el:", {nu: round(r, 6) for nu, r in fine.items()})
    cst = np.array([table[("cst", nu)] for nu in NUS])
    p2 = np.array([table[("p2", nu)] for nu in NUS])
    # CST locks: its deflection falls with nu, to a tenth at 0.4999 (the issue's -91 %)
    assert np.all(np.diff(cst) < 0.0)
    assert cst[-1] < 0.15
    # P2 is within 2 % of the exact value at every nu (measured 5e-4), smooth in nu, and
    # converges under refinement
    assert np.all(np.abs(p2 - 1.0) < 0.02)
    assert np.abs(p2 - 1.0).max() < 1e-3
    assert np.ptp(p2) < 1e-3
    for nu in NUS:
        assert abs(fine[nu] - 1.0) <= abs(table[("p2", nu)] - 1.0) + 1e-6


def test_cantilever_on_triangle_meshes_p2_within_two_percent_at_0_4999(record_property):
    nu = 0.4999
    coarse, fine = triangle_beam(2e-5, nu), triangle_beam(5e-6, nu)
    ratios = {(e, m.n_elements): tip_ratio(m, e, nu) for e in ("cst", "p2") for m in (coarse,
                                                                                       fine)}
    print("Triangle meshes, nu=0.4999, tip / exact:",
          {f"{e} {n} el": round(r, 5) for (e, n), r in ratios.items()})
    for key, r in ratios.items():
        record_property(f"triangle_tip_ratio_{key[0]}_{key[1]}", float(r))
    for n in (coarse.n_elements, fine.n_elements):
        assert abs(ratios[("p2", n)] - 1.0) < 0.02
        assert abs(ratios[("p2", n)] - 1.0) < 1e-3  # measured < 5e-5
        assert ratios[("cst", n)] < 0.85  # measured 0.50 and 0.75: CST locked, slowly converging


def test_p2_locks_mildly_on_uniform_diagonal_meshes_not_on_triangle_meshes(record_property):
    """Plain P2 is not locking-free on every mesh: measured, a known limit.

    On the regular mesh with all diagonals one way, at nu = 0.4999 the L2 error of a
    divergence-free field is ~30x the compressible one (pre-asymptotic rate ~2.4), while on
    Triangle (quality Delaunay) meshes, which the scenes use, it is ~4x at rate 3.
    """
    err = {(mesher, nu): _mms_errors("p2", 32, nu, kind="solenoidal", mesher=mesher)[0]
           for mesher in ("right", "triangle") for nu in (0.3, 0.4999)}
    ratio = {m: err[(m, 0.4999)] / err[(m, 0.3)] for m in ("right", "triangle")}
    print(f"P2 L2 error nu=0.4999 / nu=0.3 at 32 cells: {ratio}")
    for m, r in ratio.items():
        record_property(f"p2_incompressible_error_ratio_{m}", float(r))
    assert ratio["triangle"] < 6.0
    assert ratio["right"] > 10.0
