"""Extremes of the tissue model: near-incompressibility, stiffness range, slivers, regions.

Numbers measured here are printed (run pytest with ``-s``) and recorded as test properties.
"""

from __future__ import annotations

import numpy as np
import pytest
import triangle

from needle_planner.core import fem
from needle_planner.core import integrators as it
from needle_planner.core.errors import ModelTooLargeError
from needle_planner.core.mesh import TissueMesh

E0, NU0, RHO0, T0 = 60.0e3, 0.45, 1000.0, 0.01


def make_mesh(nodes, elements, fixed, youngs=E0, nu=NU0, region=None):
    m = elements.shape[0]
    return TissueMesh(
        nodes=np.asarray(nodes, float), elements=np.asarray(elements, np.int64),
        element_region=np.zeros(m, np.int64) if region is None else region,
        region_names=("base", "region"),
        youngs_modulus=np.broadcast_to(np.asarray(youngs, float), (m,)).copy(),
        poisson_ratio=np.broadcast_to(np.asarray(nu, float), (m,)).copy(),
        density=np.full(m, RHO0), rigid_elements=np.zeros(m, bool),
        fixed_nodes=np.asarray(fixed, bool), boundary_edges=np.zeros((0, 2), np.int64),
        boundary_edge_fixed=np.zeros(0, bool),
    )


def grid(nx, ny, length, height, z0=0.0):
    yy, zz = np.meshgrid(np.linspace(0, length, nx + 1), np.linspace(z0, z0 + height, ny + 1),
                         indexing="ij")
    nodes = np.column_stack([yy.ravel(), zz.ravel()])
    i, j = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"))
    a, b = i * (ny + 1) + j, (i + 1) * (ny + 1) + j
    return nodes, np.vstack([np.column_stack([a, b, b + 1]), np.column_stack([a, b + 1, a + 1])])


def min_angles_deg(nodes, elements):
    p = nodes[elements]
    ang = []
    for k in range(3):
        a = p[:, (k + 1) % 3] - p[:, k]
        b = p[:, (k + 2) % 3] - p[:, k]
        cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        ang.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.min(ang, axis=0)


def _cantilever_ratio(nx, ny, nu, plane):
    """Tip deflection of a clamped cantilever under end shear / Timoshenko beam value."""
    length, height, load = 0.08, 0.02, 0.01
    nodes, elements = grid(nx, ny, length, height, z0=-height / 2)
    model = fem.TissueModel.from_mesh(
        make_mesh(nodes, elements, np.isclose(nodes[:, 0], 0.0), nu=nu), plane, T0)
    right = np.isclose(nodes[:, 0], length)
    f = np.zeros(model.n_dofs)
    f[2 * np.flatnonzero(right) + 1] = -load / right.sum()
    u = model.solve_static(f).reshape(-1, 2)
    e_eff, nu_eff = (E0, nu) if plane == "stress" else (E0 / (1 - nu**2), nu / (1 - nu))
    inertia = T0 * height**3 / 12
    shear = e_eff / (2 * (1 + nu_eff))
    exact = load * length**3 / (3 * e_eff * inertia) + load * length / (
        5 / 6 * shear * height * T0)
    assert np.all(np.isfinite(u))
    return -u[right, 1].mean() / exact


def test_near_incompressible_plane_strain_locks_plane_stress_does_not(record_property):
    nu = 0.4999
    ratios = {(plane, n): _cantilever_ratio(2 * n, n // 2, nu, plane)
              for plane in ("strain", "stress") for n in (8, 16)}
    ref = _cantilever_ratio(32, 8, 0.3, "strain")
    shown = {f"{k[0]}-{2 * k[1] * k[1]}el": round(float(v), 3) for k, v in ratios.items()}
    print(f"CST cantilever tip deflection / Timoshenko, nu={nu}: {shown}; nu=0.3 strain {ref:.3f}")
    for key, val in ratios.items():
        record_property(f"locking_ratio_{key[0]}_{key[1]}", float(val))
    # Plane strain at nu = 0.4999 is locked: about a tenth of the beam deflection, and refining
    # the mesh 2x barely helps; it is finite and positive (no NaN, no sign flip).
    for n in (8, 16):
        assert 0.02 < ratios[("strain", n)] < 0.2
    assert ratios[("strain", 16)] < 0.5 * ratios[("stress", 16)]
    # Plane stress at the same nu behaves like a compressible material and converges.
    assert ratios[("stress", 16)] > 0.9
    assert ratios[("stress", 16)] > ratios[("stress", 8)]
    assert ref > 0.9  # and plane strain itself is fine away from incompressibility


def test_youngs_modulus_from_1kpa_to_1gpa():
    nodes, elements = grid(6, 6, 0.05, 0.05)
    fixed = np.isclose(nodes[:, 1], 0.0)
    moduli = 10.0 ** np.arange(3, 10)  # 1 kPa ... 1 GPa
    f = np.zeros(2 * nodes.shape[0])
    top = np.flatnonzero(np.isclose(nodes[:, 1], 0.05))
    f[2 * top + 1] = -1e-4  # small enough for 1 kPa to stay far from inversion
    omegas, substeps, u_static = [], [], []
    for e in moduli:
        model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed, youngs=e),
                                          "strain", T0)
        u_static.append(model.solve_static(f))
        ex = it.make_integrator(model, "explicit", 0.01)
        omegas.append(ex.stability.omega_max_exact)
        substeps.append(ex.substeps)
        s = ex.initial_state()
        for _ in range(3):
            s = ex.step(s, f)
        assert np.all(np.isfinite(s.u)) and np.all(np.isfinite(s.v))
        assert not model.inverted_elements(s.u).any()
        for kind in ("implicit", "quasi_static"):
            integ = it.make_integrator(model, kind, 0.01)
            si = integ.step(integ.initial_state(), f)
            assert np.all(np.isfinite(si.u)) and not model.inverted_elements(si.u).any()
    omegas, substeps = np.array(omegas), np.array(substeps)
    print("E [Pa] -> explicit substeps per 10 ms:", dict(zip(moduli.tolist(), substeps.tolist())))
    # omega_max ~ sqrt(E) exactly (linear model); sub-steps follow up to the ceil and damping.
    np.testing.assert_allclose(omegas / np.sqrt(moduli), omegas[0] / np.sqrt(moduli[0]),
                               rtol=1e-6)
    slope = np.polyfit(np.log(moduli[2:]), np.log(substeps[2:]), 1)[0]
    assert slope == pytest.approx(0.5, abs=0.01)
    big = substeps[-1] / substeps[-2]
    assert big == pytest.approx(np.sqrt(10.0), rel=0.01)
    # Quasi-static result ~ 1/E to round-off.
    scaled = np.array(u_static) * moduli[:, None]
    np.testing.assert_allclose(scaled, np.broadcast_to(scaled[0], scaled.shape),
                               rtol=1e-9, atol=1e-12 * np.abs(scaled).max())
    # A 1 GPa tissue at a 0.1 s frame would need ~38k sub-steps: refused, naming the step.
    stiff = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed, youngs=1e9),
                                      "strain", T0)
    with pytest.raises(ModelTooLargeError, match="simulation.time_step"):
        it.make_integrator(stiff, "explicit", 0.1)
    assert it.make_integrator(stiff, "implicit", 0.1).substeps == 1


def test_quality_mesh_slivers_at_the_minimum_angle():
    # Triangle at its strongest quality bound (33 deg): the worst elements sit at the bound.
    square = np.array([[0, 0], [0.05, 0], [0.05, 0.05], [0, 0.05]], float)
    segs = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    mesh_t = triangle.triangulate({"vertices": square, "segments": segs}, "pq33a0.000005")
    nodes, elements = mesh_t["vertices"], mesh_t["triangles"].astype(np.int64)
    angles = min_angles_deg(nodes, elements)
    print(f"quality mesh: {elements.shape[0]} elements, smallest angles "
          f"{np.sort(angles)[:3].round(2)} deg")
    assert 33.0 <= angles.min() < 34.0
    fixed = np.isclose(nodes[:, 1], 0.0)
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed), "strain", T0)
    # Patch test still exact on the worst elements.
    grad_u = np.array([[1e-3, -2e-3], [5e-4, 3e-3]])
    u_lin = (nodes @ grad_u.T).ravel()
    eps = model.element_strain(u_lin)
    np.testing.assert_allclose(eps[np.argmin(angles)], [1e-3, 3e-3, -1.5e-3], rtol=1e-10)
    f = np.zeros(model.n_dofs)
    f[2 * np.flatnonzero(np.isclose(nodes[:, 1], 0.05)) + 1] = -1e-3
    for kind in it.KINDS:
        integ = it.make_integrator(model, kind, 0.01)
        s = integ.step(integ.initial_state(), f)
        assert np.all(np.isfinite(s.u)) and not model.inverted_elements(s.u).any()


def test_hand_made_slivers_of_one_degree():
    # A strip of 1:60 triangles (smallest angle ~1 deg): still solvable, no NaN, the element
    # frequency bound stays an upper bound, and the explicit sub-steps grow accordingly.
    nodes, elements = grid(4, 120, 0.05, 0.05)
    nodes = nodes * np.array([1.0, 1.0 / 15.0])  # squash z: elements ~ 0.0125 m x 0.00003 m
    angles = min_angles_deg(nodes, elements)
    assert angles.min() < 1.5
    fixed = np.isclose(nodes[:, 0], 0.0)
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed), "stress", T0)
    u = model.solve_static(np.where(np.arange(model.n_dofs) % 2 == 1, -1e-6, 0.0))
    assert np.all(np.isfinite(u)) and not model.inverted_elements(u).any()
    residual = model.restrict(model.internal_force(u) + 1e-6 * (np.arange(u.size) % 2))
    # The solve's residual reflects the conditioning of 1 deg elements (~1e-7 relative).
    print(f"1 deg slivers: relative residual {np.abs(residual).max() / 1e-6:.2e}")
    assert np.abs(residual).max() < 1e-6 * 1e-6
    ex = it.make_integrator(model, "explicit", 1e-4)
    assert ex.stability.omega_max_bound >= ex.stability.omega_max_exact
    assert ex.substeps > 1


def test_stiff_region_touching_the_boundary_series_bar_is_exact():
    # A bar whose right half (touching top, bottom and the loaded right edge) is 10x stiffer,
    # nu = 0 so the series solution is exact: u_y piecewise linear, sigma_yy = p everywhere.
    length, height, p = 0.06, 0.02, 300.0
    nodes, elements = grid(12, 4, length, height)
    centre = nodes[elements].mean(axis=1)
    in_region = centre[:, 0] > length / 2
    youngs = np.where(in_region, 10 * E0, E0)
    left = np.isclose(nodes[:, 0], 0.0)
    fixed_dofs = np.concatenate([2 * np.flatnonzero(left), [2 * np.flatnonzero(left)[0] + 1]])
    for plane in ("strain", "stress"):
        model = fem.TissueModel.from_mesh(
            make_mesh(nodes, elements, np.zeros(nodes.shape[0], bool), youngs=youngs, nu=0.0,
                      region=in_region.astype(np.int64)), plane, T0, fixed_dofs=fixed_dofs)
        right = np.flatnonzero(np.isclose(nodes[:, 0], length))
        right = right[np.argsort(nodes[right, 1])]
        f = np.zeros(model.n_dofs)
        for a, b in zip(right[:-1], right[1:]):
            seg = nodes[b, 1] - nodes[a, 1]
            f[2 * a] += 0.5 * p * seg * T0
            f[2 * b] += 0.5 * p * seg * T0
        u = model.solve_static(f).reshape(-1, 2)
        y = nodes[:, 0]
        exact = np.where(y <= length / 2, p * y / E0,
                         p * (length / 2) / E0 + p * (y - length / 2) / (10 * E0))
        assert np.abs(u[:, 0] - exact).max() <= 1e-10 * exact.max()
        assert np.abs(u[:, 1]).max() <= 1e-10 * exact.max()
        np.testing.assert_allclose(model.element_stress(u.ravel())[:, 0], p, rtol=1e-9)


def test_floating_piece_is_refused_with_a_clear_error():
    n1, e1 = grid(2, 2, 0.01, 0.01)
    n2, e2 = grid(2, 2, 0.01, 0.01)
    nodes = np.vstack([n1, n2 + [0.02, 0.0]])
    elements = np.vstack([e1, e2 + n1.shape[0]])
    fixed = np.zeros(nodes.shape[0], bool)
    fixed[: n1.shape[0]] = np.isclose(n1[:, 1], 0.0)  # only the first square is held
    with pytest.raises(fem.SingularModelError, match="3 rigid-body motion") as info:
        fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed), "strain", T0)
    assert "mesh.fixed_nodes" in str(info.value)
    fixed[n1.shape[0]:] = np.isclose(n2[:, 1], 0.0)
    fem.TissueModel.from_mesh(make_mesh(nodes, elements, fixed), "strain", T0)


def test_large_load_is_reported_as_inversion_not_hidden():
    nodes, elements = grid(4, 4, 0.05, 0.05)
    model = fem.TissueModel.from_mesh(make_mesh(nodes, elements, np.isclose(nodes[:, 1], 0.0),
                                                youngs=1e3), "strain", T0)
    f = np.zeros(model.n_dofs)
    f[2 * np.flatnonzero(np.isclose(nodes[:, 1], 0.05)) + 1] = -5.0  # absurd for 1 kPa
    u = model.solve_static(f)
    assert np.all(np.isfinite(u))
    assert model.inverted_elements(u).any()  # linear elasticity: flagged, the caller decides
