"""Tests of the three tissue integrators behind one interface.

Slow-loading limit, explicit vs implicit at small steps, energy decay without input, the
linearity contract of ``response``, the stability limit and sub-steps, the numba kernel.
"""

from __future__ import annotations

import numpy as np
import pytest

from needle_planner.core import fem
from needle_planner.core import integrators as it
from needle_planner.core.errors import InvalidRequestError, ModelTooLargeError
from needle_planner.core.mesh import TissueMesh

E0, NU0, RHO0, T0 = 60.0e3, 0.45, 1000.0, 0.01


def _grid_model(nx=6, ny=6, size=0.05, youngs=E0, alpha=10.0, beta=0.0, plane="strain"):
    """Square tissue on a right-triangle grid, bottom edge fixed."""
    s = np.linspace(0.0, size, nx + 1)
    t = np.linspace(0.0, size, ny + 1)
    yy, zz = np.meshgrid(s, t, indexing="ij")
    nodes = np.column_stack([yy.ravel(), zz.ravel()])
    i, j = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"))
    a, b = i * (ny + 1) + j, (i + 1) * (ny + 1) + j
    elements = np.vstack([np.column_stack([a, b, b + 1]), np.column_stack([a, b + 1, a + 1])])
    m = elements.shape[0]
    mesh = TissueMesh(nodes, elements, np.zeros(m, np.int64), ("base",), np.full(m, youngs),
                      np.full(m, NU0), np.full(m, RHO0), np.zeros(m, bool),
                      np.isclose(nodes[:, 1], 0.0), np.zeros((0, 2), np.int64), np.zeros(0, bool))
    return fem.TissueModel.from_mesh(mesh, plane, T0, rayleigh_alpha=alpha, rayleigh_beta=beta)


def _top_force(model, fy=1e-3, fz=-2e-3):
    nodes = model.mesh.nodes
    top = np.flatnonzero(np.isclose(nodes[:, 1], nodes[:, 1].max()))
    f = np.zeros(model.n_dofs)
    f[2 * top] = fy
    f[2 * top + 1] = fz
    return f


@pytest.fixture(scope="module")
def model():
    return _grid_model()


def test_slow_loading_limit_all_kinds_reach_static_solution(model):
    f = _top_force(model)
    u_static = model.solve_static(f)
    scale = np.abs(u_static).max()
    finals = {}
    for kind in it.KINDS:
        integ = it.make_integrator(model, kind, 0.01)
        s = integ.initial_state()
        for k in range(200):  # ramp over 2 s: slow against the lowest period (~0.04 s)
            s = integ.step(s, f * (k + 1) / 200)
        ramp_error = np.abs(s.u - u_static).max() / scale
        for _ in range(100):  # hold 1 s; the transient decays like exp(-alpha t / 2)
            s = integ.step(s, f)
        finals[kind] = s.u
        assert s.t == pytest.approx(3.0)
        assert ramp_error < 5e-3, (kind, ramp_error)
        assert np.abs(s.u - u_static).max() / scale < 1e-4, kind
        assert np.all(s.u[model.fixed_dofs] == 0.0)
    np.testing.assert_allclose(finals["quasi_static"], u_static, rtol=0, atol=1e-14 * scale)


def test_explicit_matches_implicit_at_small_steps():
    model = _grid_model(4, 4)
    f = _top_force(model)
    explicit = it.make_integrator(model, "explicit", 1e-3, explicit_safety=0.05)
    assert explicit.substeps >= 20
    implicit = it.make_integrator(model, "implicit", 1e-5)
    se, si = explicit.initial_state(), implicit.initial_state()
    ue, ui = [], []
    for _ in range(10):  # 10 ms of a step load: the tissue rings with ~1 % damping per period
        se = explicit.step(se, f)
        for _ in range(100):
            si = implicit.step(si, f)
        ue.append(se.u)
        ui.append(si.u)
    assert se.t == pytest.approx(si.t)
    scale = np.abs(ue).max()
    errors = np.abs(np.subtract(ue, ui)).max(axis=1) / scale
    print("explicit vs implicit(1e-5) relative error per ms:", np.round(errors, 5))
    assert errors.max() < 5e-3, errors
    # Coarser implicit steps are further away: backward Euler is first order.
    coarse = it.make_integrator(model, "implicit", 1e-4)
    sc = coarse.initial_state()
    for _ in range(100):
        sc = coarse.step(sc, f)
    err_coarse = np.abs(se.u - sc.u).max() / np.abs(se.u).max()
    assert err_coarse > 3 * errors[-1]


def test_energy_never_grows_without_input():
    model = _grid_model(5, 5, alpha=10.0, beta=1e-5)
    rng = np.random.default_rng(0)
    u0 = model.solve_static(_top_force(model)) + model.expand(
        rng.normal(size=model.free_dofs.size) * 1e-6)
    v0 = model.expand(rng.normal(size=model.free_dofs.size) * 1e-3)
    # Explicit: the symplectic modified energy (a positive definite form below the limit)
    # decreases at every sub-step; round-off alone could move it by ~1e-15 relative.
    ex = it.make_integrator(model, "explicit", 0.01)
    uf, vf = model.restrict(u0), model.restrict(v0)
    energy = [ex.modified_energy(uf, vf)]
    for _ in range(2000):
        uf, vf = ex.advance(uf, vf, np.zeros_like(uf), 1)
        energy.append(ex.modified_energy(uf, vf))
    energy = np.array(energy)
    assert np.all(np.diff(energy) <= 1e-13 * energy[0])
    assert energy[-1] < 0.5 * energy[0]
    # At frame sampling, the physical energy decays as well.
    s = it.TissueState(u0, v0)
    e_phys = [model.kinetic_energy(v0) + model.strain_energy(u0)]
    for _ in range(60):
        s = ex.free_step(s)
        e_phys.append(model.kinetic_energy(s.v) + model.strain_energy(s.u))
    assert e_phys[-1] < 0.1 * e_phys[0]
    # Implicit: E = KE + SE decreases strictly each frame, even with no Rayleigh damping.
    for alpha in (10.0, 0.0):
        m = _grid_model(5, 5, alpha=alpha)
        im = it.make_integrator(m, "implicit", 0.01)
        s = it.TissueState(u0, v0)
        e_prev = m.kinetic_energy(v0) + m.strain_energy(u0)
        for _ in range(50):
            s = im.free_step(s)
            e = m.kinetic_energy(s.v) + m.strain_energy(s.u)
            assert e < e_prev
            e_prev = e


def test_undamped_explicit_conserves_modified_energy():
    model = _grid_model(4, 4, alpha=0.0)
    ex = it.make_integrator(model, "explicit", 0.01)
    rng = np.random.default_rng(1)
    uf = rng.normal(size=model.free_dofs.size) * 1e-5
    vf = rng.normal(size=model.free_dofs.size) * 1e-3
    e0 = ex.modified_energy(uf, vf)
    uf, vf = ex.advance(uf, vf, np.zeros_like(uf), 5000)
    assert ex.modified_energy(uf, vf) == pytest.approx(e0, rel=1e-10)


@pytest.mark.parametrize("kind", it.KINDS)
def test_linearity_contract_of_response(model, kind):
    integ = it.make_integrator(model, kind, 0.01)
    rng = np.random.default_rng(2)
    n = model.n_dofs
    state = it.TissueState(model.expand(rng.normal(size=model.free_dofs.size) * 1e-4),
                           model.expand(rng.normal(size=model.free_dofs.size) * 1e-3), 0.5)
    forces = rng.normal(size=(n, 3)) * 1e-3
    du, dv = integ.response(forces)
    assert du.shape == dv.shape == (n, 3)
    free = integ.free_step(state)
    assert free.t == pytest.approx(0.51)
    for c in range(3):
        full = integ.step(state, forces[:, c])
        for a, b in ((full.u, free.u + du[:, c]), (full.v, free.v + dv[:, c])):
            assert np.abs(a - b).max() <= 1e-10 * np.abs(a).max()
    # response is linear in the force columns and ignores forces on fixed DOFs.
    du2, _ = integ.response(forces @ np.array([[2.0], [-1.0], [0.5]]))
    np.testing.assert_allclose(du2[:, 0], du @ [2.0, -1.0, 0.5], atol=1e-12 * np.abs(du).max())
    f_fixed = np.zeros((n, 1))
    f_fixed[model.fixed_dofs] = 1.0
    assert np.all(integ.response(f_fixed)[0] == 0.0)
    # From rest with zero force nothing moves.
    rest = integ.free_step(integ.initial_state())
    assert np.all(rest.u == 0) and np.all(rest.v == 0)


def test_quasi_static_free_step_and_response_definitions(model):
    qs = it.make_integrator(model, "quasi_static", 0.02)
    f = _top_force(model)
    s = qs.step(qs.initial_state(), f)
    np.testing.assert_allclose(s.v, s.u / 0.02)
    free = qs.free_step(s)
    assert np.all(free.u == 0) and np.allclose(free.v, -s.u / 0.02)
    du, dv = qs.response(f[:, None])
    np.testing.assert_allclose(du[:, 0], model.solve_static(f), rtol=1e-13)
    np.testing.assert_allclose(dv, du / 0.02)


def test_stability_limit_and_substeps(model):
    ex = it.make_integrator(model, "explicit", 0.01)
    st = ex.stability
    assert st.omega_max_bound >= st.omega_max_exact > 0
    # The exact frequency really is the largest of the generalized problem.
    s = 1.0 / np.sqrt(model.mass_free)
    lam = np.linalg.eigvalsh((model.K_ff.toarray() * s[:, None]) * s[None, :])
    assert st.omega_max_exact == pytest.approx(np.sqrt(lam.max()), rel=1e-8)
    assert ex.substep <= 0.9 * st.dt_critical * (1 + 1e-12)
    assert ex.substeps == int(np.ceil(0.01 / (0.9 * st.dt_critical)))
    assert ex.substeps > 1  # 0.01 s is above the limit and is not integrated as is
    bound = it.make_integrator(model, "explicit", 0.01, eigenvalue="bound")
    assert bound.substeps >= ex.substeps
    assert bound.stability.omega_max_used == st.omega_max_bound
    # Per mode, the amplification matrix has spectral radius < 1 just below dt_crit, > 1 above.
    for omega, alpha, beta in ((st.omega_max_exact, 10.0, 0.0), (3000.0, 50.0, 1e-4),
                               (100.0, 0.0, 0.0)):
        dt_c = it.symplectic_euler_dt_critical(omega, alpha, beta)
        c = alpha + beta * omega**2
        for factor, stable in ((0.999, True), (1.001, False)):
            dt = factor * dt_c
            amp = np.array([[1 - dt * dt * omega**2, dt * (1 - dt * c)],
                            [-dt * omega**2, 1 - dt * c]])
            rho = np.abs(np.linalg.eigvals(amp)).max()
            # Undamped modes sit on the unit circle below the limit (marginally stable).
            assert (rho <= 1.0 + 1e-9) == stable, (omega, alpha, beta, factor, rho)
    assert it.symplectic_euler_dt_critical(100.0, 0.0, 0.0) == pytest.approx(0.02)


def test_explicit_stays_bounded_at_its_substep_but_not_above():
    model = _grid_model(4, 4, alpha=0.0)
    ex = it.make_integrator(model, "explicit", 0.01)
    rng = np.random.default_rng(4)
    u = rng.normal(size=model.free_dofs.size) * 1e-5
    uf, vf = ex.advance(u, np.zeros_like(u), np.zeros_like(u), 3000)
    assert np.abs(uf).max() < 10 * np.abs(u).max()
    # The same kernel with a sub-step 10 % above the limit blows up.
    ex.substep = 1.1 * ex.stability.dt_critical
    uf, _ = ex.advance(u, np.zeros_like(u), np.zeros_like(u), 3000)
    assert not np.all(np.abs(uf) < 1e3 * np.abs(u).max())


def test_numba_substep_kernel_matches_numpy_twin():
    model = _grid_model(5, 4, alpha=7.0, beta=2e-5)
    rng = np.random.default_rng(3)
    nf = model.free_dofs.size
    u, v, f = (rng.normal(size=(nf, 3)) * s for s in (1e-5, 1e-3, 1e-3))
    ex = it.make_integrator(model, "explicit", 0.005)
    un, vn = ex.advance(u, v, f, 25)
    k = model.K_ff
    ut, vt = it.symplectic_substeps_numpy(k, 1.0 / model.mass_free, 7.0, 2e-5, ex.substep,
                                          25, u, v, f)
    assert np.abs(un - ut).max() <= 1e-12 * np.abs(ut).max()
    assert np.abs(vn - vt).max() <= 1e-12 * np.abs(vt).max()
    u1, v1 = ex.advance(u[:, 1], v[:, 1], f[:, 1], 25)  # 1-D path
    np.testing.assert_allclose(u1, un[:, 1], rtol=0, atol=1e-15 * np.abs(un).max())
    numpy_ex = it.SymplecticEuler(model, 0.005, backend="numpy")
    s = it.TissueState(model.expand(u[:, 0]), model.expand(v[:, 0]))
    a, b = ex.step(s, model.expand(f[:, 0])), numpy_ex.step(s, model.expand(f[:, 0]))
    assert np.abs(a.u - b.u).max() <= 1e-12 * np.abs(b.u).max()


def test_too_many_substeps_and_bad_requests_raise(model):
    with pytest.raises(ModelTooLargeError, match="simulation.time_step") as info:
        it.make_integrator(model, "explicit", 1.0, max_substeps=100)
    assert "sub-steps" in str(info.value)
    with pytest.raises(InvalidRequestError, match="simulation.integrator"):
        it.make_integrator(model, "leapfrog", 0.01)
    with pytest.raises(InvalidRequestError, match="simulation.time_step"):
        it.make_integrator(model, "implicit", -0.01)
    with pytest.raises(InvalidRequestError, match="explicit_safety"):
        it.make_integrator(model, "explicit", 0.01, explicit_safety=1.5)
    for kwargs, key in (({"time_step": None}, "simulation.time_step"),
                        ({"time_step": "10ms"}, "simulation.time_step"),
                        ({"explicit_safety": None}, "simulation.explicit_safety"),
                        ({"max_substeps": 2.5}, "simulation.max_substeps"),
                        ({"max_substeps": "many"}, "simulation.max_substeps")):
        args = {"time_step": 0.01, **kwargs}
        with pytest.raises(InvalidRequestError, match=key):
            it.make_integrator(model, "explicit", args.pop("time_step"), **args)
    # A subnormal safety factor asks for ~1e320 sub-steps: refused, not a ZeroDivisionError.
    with pytest.raises(ModelTooLargeError, match="simulation.time_step"):
        it.make_integrator(model, "explicit", 0.01, explicit_safety=5e-324)
    integ = it.make_integrator(model, "implicit", 0.01)
    with pytest.raises(InvalidRequestError, match="force"):
        integ.step(integ.initial_state(), np.zeros(5))
    with pytest.raises(InvalidRequestError, match="force"):
        integ.step(integ.initial_state(), np.full(model.n_dofs, np.nan))
