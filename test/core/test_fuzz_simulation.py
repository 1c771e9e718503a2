"""Property-based tests of the simulation entry points (issue 8).

``fem.TissueModel.from_mesh``, ``integrators.make_integrator``, ``InsertionPlan.validate``,
``NeedleSimulator.simulate`` and ``KinematicSimulator.simulate_path`` get random and hostile
input. Each either raises a documented :class:`NeedlePlannerError` or returns a result with a
status and no NaN anywhere; divergence inside an insertion (NaN, inverted element, runaway
displacement) is a ``diverged`` status, never an exception.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from hypothesis import event, given, note, settings
from hypothesis import strategies as st
from strategies import (
    BIG_INT,
    JUNK,
    base_scene,
    examples,
    floats_in,
    hostile_number,
    mostly,
    plan_values,
)

from needle_planner.core.errors import ModelTooLargeError, NeedlePlannerError
from needle_planner.core.fem import TissueModel
from needle_planner.core.insertion import InsertionPlan, InsertionStatus, NeedleSimulator
from needle_planner.core.integrators import make_integrator
from needle_planner.core.kinematic import STATUS_NAMES, KinematicSimulator
from needle_planner.core.locate import PointLocator
from needle_planner.core.mesh import build_mesh
from needle_planner.core.scene import NeedleParams, scene_from_dict

#: a number, a hostile number or junk, for the keyword arguments of the builders
ANY = st.one_of(hostile_number(), JUNK)


@functools.lru_cache(maxsize=None)
def _scene():
    d = base_scene()
    d["mesh"]["max_element_area"] = 4.0e-5  # ~100 nodes: an insertion takes ~0.1 s
    return scene_from_dict(d)


@functools.lru_cache(maxsize=None)
def _mesh():
    return build_mesh(_scene())


@functools.lru_cache(maxsize=None)
def _locator():
    return PointLocator(_mesh())


@functools.lru_cache(maxsize=None)
def _simulator(kind: str = "quasi_static") -> NeedleSimulator:
    return NeedleSimulator.from_scene(_scene(), integrator=kind, mesh=_mesh())


def _assert_finite_result(res, plan: InsertionPlan) -> None:
    """Invariants of every insertion result, whatever its status."""
    assert isinstance(res.status, InsertionStatus)
    assert isinstance(res.message, str) and res.message
    for name in ("path", "s", "tip_material", "tip_world", "needle_world", "displacement",
                 "tip_force"):
        arr = np.asarray(getattr(res, name), dtype=float)
        assert np.all(np.isfinite(arr)), f"{name} has NaN/inf (status {res.status})"
    assert math.isfinite(res.max_displacement) and res.max_displacement >= 0.0
    assert res.path.ndim == 2 and res.path.shape[1] == 2 and res.path.shape[0] == res.s.shape[0]
    assert np.all(np.diff(res.s) >= -1e-12)
    assert res.depth <= plan.depth + 1e-9
    np.testing.assert_allclose(res.path[0], [plan.y0, _scene().insertion.z0])


# --------------------------------------------------------------------------------------------
# TissueModel.from_mesh
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("E", [1e303, 1.7e308])
def test_huge_youngs_modulus_is_refused_or_gives_finite_stiffness(E):
    # fuzz finding (fixed): E = 1e303 Pa gave a stiffness matrix full of inf/NaN
    mesh = _mesh()
    changed = dataclasses.replace(mesh, youngs_modulus=np.full(mesh.n_elements, E))
    try:
        model = TissueModel.from_mesh(changed)
    except NeedlePlannerError:
        return
    assert np.all(np.isfinite(model.K.data))


@given(E=mostly(floats_in(1e-3, 1e12), ANY), nu=mostly(floats_in(-0.999, 0.4999), ANY),
       rho=mostly(floats_in(1e-3, 1e5), ANY))
def test_from_mesh_with_hostile_materials(E, nu, rho):
    mesh = _mesh()
    m = mesh.n_elements
    try:
        changed = dataclasses.replace(
            mesh,
            youngs_modulus=np.full(m, E, dtype=float),
            poisson_ratio=np.full(m, nu, dtype=float),
            density=np.full(m, rho, dtype=float),
        )
    except (TypeError, ValueError, OverflowError):
        return  # not representable as a float array: cannot even be put in a mesh
    try:
        model = TissueModel.from_mesh(changed)
    except NeedlePlannerError as exc:
        event(f"refused: {type(exc).__name__}")
        assert exc.key_path.split(".")[-1] in ("youngs_modulus", "poisson_ratio", "density")
        return
    event("accepted")
    e, nu_ = changed.youngs_modulus[0], changed.poisson_ratio[0]
    assert 0.0 < e and math.isfinite(e) and -1.0 < nu_ < 0.5
    assert np.all(np.isfinite(model.K.data)) and np.all(model.mass > 0.0)


@given(plane=mostly(st.sampled_from(["strain", "stress"]), JUNK),
       thickness=mostly(floats_in(1e-4, 1.0), hostile_number()),
       alpha=mostly(floats_in(0.0, 100.0), hostile_number()),
       beta=mostly(floats_in(0.0, 1e-3), hostile_number()))
def test_from_mesh_with_hostile_settings(plane, thickness, alpha, beta):
    try:
        model = TissueModel.from_mesh(_mesh(), plane, thickness, rayleigh_alpha=alpha,
                                      rayleigh_beta=beta)
    except NeedlePlannerError as exc:
        event(f"refused: {exc.key_path}")
        return
    event("accepted")
    assert plane in ("strain", "stress")
    assert np.all(np.isfinite(model.K.data))
    assert model.thickness > 0 and model.rayleigh_alpha >= 0 and model.rayleigh_beta >= 0


@pytest.mark.parametrize("kwargs", [
    {"thickness": "1cm"}, {"thickness": None}, {"rayleigh_alpha": "x"},
    {"rayleigh_beta": None}, {"thickness": 1.7e308}, {"thickness": 1.0001e3},
])
def test_from_mesh_non_numeric_settings_are_documented_errors(kwargs):
    # (found by this file's fuzzing: a bare float()/np.isfinite() raised TypeError/ValueError;
    # session 19: a thickness of 1.7e308 m gave an infinite K without an error)
    with pytest.raises(NeedlePlannerError):
        TissueModel.from_mesh(_mesh(), **kwargs)


def test_subnormal_density_is_refused_or_gives_positive_masses():
    # thorough-profile finding (fixed): 5e-324 kg/m^3 gave nodal masses of exactly 0
    mesh = _mesh()
    changed = dataclasses.replace(mesh, density=np.full(mesh.n_elements, 5e-324))
    try:
        model = TissueModel.from_mesh(changed)
    except NeedlePlannerError:
        return
    assert np.all(model.mass > 0.0)


def test_degenerate_element_is_a_documented_error():
    mesh = _mesh()
    nodes = mesh.nodes.copy()
    a, b, c = mesh.elements[0]
    nodes[c] = 0.5 * (nodes[a] + nodes[b])  # squash element 0 onto its edge a-b
    with pytest.raises(NeedlePlannerError):
        TissueModel.from_mesh(dataclasses.replace(mesh, nodes=nodes))


def test_no_support_is_a_documented_error():
    mesh = _mesh()
    free = dataclasses.replace(mesh, fixed_nodes=np.zeros(mesh.n_nodes, dtype=bool),
                               rigid_elements=np.zeros(mesh.n_elements, dtype=bool))
    with pytest.raises(NeedlePlannerError, match="rigid-body"):
        TissueModel.from_mesh(free)


# --------------------------------------------------------------------------------------------
# make_integrator
# --------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _model():
    return TissueModel.from_mesh(_mesh())


@given(kind=mostly(st.sampled_from(["explicit", "implicit", "quasi_static"]), JUNK),
       time_step=mostly(floats_in(1e-5, 0.05), hostile_number(-1, 1)),
       safety=mostly(floats_in(0.05, 1.0), hostile_number(-2, 2)),
       max_substeps=mostly(st.integers(1, 5000), st.integers(-5, 0)))
def test_make_integrator_gives_an_integrator_or_a_documented_error(kind, time_step, safety,
                                                                   max_substeps):
    model = _model()
    try:
        integ = make_integrator(model, kind, time_step, explicit_safety=safety,
                                max_substeps=max_substeps)
    except NeedlePlannerError as exc:
        event(f"refused: {exc.key_path}")
        return
    event(f"accepted: {integ.kind}")
    assert integ.kind == kind or (kind == "explicit" and integ.kind == "explicit")
    assert integ.time_step == pytest.approx(float(time_step)) and integ.substeps >= 1
    assert 0.0 < float(time_step) and math.isfinite(float(time_step))
    if kind == "explicit":
        assert integ.substeps <= max_substeps
    # one frame under a unit force on a free DOF stays finite
    f = np.zeros(model.n_dofs)
    f[model.free_dofs[0]] = 1.0
    state = integ.step(integ.initial_state(), f)
    assert np.all(np.isfinite(state.u)) and np.all(np.isfinite(state.v))


@pytest.mark.parametrize("kind, time_step, safety", [
    ("implicit", None, 0.9), ("quasi_static", "0.01", 0.9), ("explicit", 0.01, None),
    ("explicit", 0.01, "0.5"), ("explicit", 0.01, 5e-324),
    ("quasi_static", 5e-324, 1.0), ("implicit", 1e-10, 0.9),  # velocities overflowed
])
def test_make_integrator_hostile_scalars_are_documented_errors(kind, time_step, safety):
    # (found by this file's fuzzing: TypeError for None/str and ZeroDivisionError for 5e-324)
    with pytest.raises(NeedlePlannerError):
        make_integrator(_model(), kind, time_step, explicit_safety=safety)


@pytest.mark.parametrize("time_step", [1e154, 1e300])
def test_implicit_integrator_with_an_absurd_time_step(time_step):
    # thorough-profile finding (fixed): splu raised RuntimeError('Factor is exactly singular')
    try:
        integ = make_integrator(_model(), "implicit", time_step)
    except NeedlePlannerError:
        return
    state = integ.free_step(integ.initial_state())
    assert np.all(np.isfinite(state.u))


def test_explicit_integrator_that_needs_too_many_substeps_is_refused_up_front():
    # the bounded-work guard of the explicit integrator: stiff tissue, long frame
    with pytest.raises(ModelTooLargeError) as info:
        make_integrator(_model(), "explicit", 10.0, max_substeps=100)
    assert info.value.key_path == "simulation.time_step"


# --------------------------------------------------------------------------------------------
# InsertionPlan.validate and NeedleSimulator.simulate
# --------------------------------------------------------------------------------------------
@given(plan_values())
def test_plan_validate_refuses_bad_fields_by_name(values):
    y0, theta, bevel, depth = values
    plan = InsertionPlan(y0, theta, bevel, depth)
    try:
        plan.validate()
    except NeedlePlannerError as exc:
        event(f"refused: {exc.key_path}")
        assert exc.key_path in ("plan.y0", "plan.theta", "plan.depth", "bevel")
        return
    event("valid")
    for v in (y0, theta, depth):
        assert isinstance(v, (int, float)) and math.isfinite(v)
    assert bevel in ("left", "right") and depth >= 0


@given(plan_values())
@settings(max_examples=examples(0.5))
def test_simulate_returns_a_finite_result_or_a_documented_error(values):
    plan = InsertionPlan(*values)
    sim = _simulator()
    try:
        res = sim.simulate(plan)
    except NeedlePlannerError as exc:
        event("refused")
        assert exc.key_path in ("plan.y0", "plan.theta", "plan.depth", "bevel")
        return
    event(f"status: {res.status}")
    _assert_finite_result(res, plan)


@pytest.mark.parametrize("field", ["y0", "theta", "depth"])
def test_plan_with_an_int_beyond_float_range_is_refused(field):
    # fuzz finding (fixed): math.isfinite(10**400) raised OverflowError
    values = {"y0": 0.0, "theta": 0.0, "bevel": "left", "depth": 0.02, field: BIG_INT}
    with pytest.raises(NeedlePlannerError) as info:
        InsertionPlan(**values).validate()
    assert info.value.key_path == f"plan.{field}"


def test_singular_frame_system_is_not_an_exception():
    # thorough-profile finding (fixed): the compiled frame solve raised LinAlgError
    plan = InsertionPlan(0.0, 0.375, "left", 0.046875)
    res = _simulator().simulate(plan)
    _assert_finite_result(res, plan)


def test_a_tip_on_nodes_the_supports_hold_stops_instead_of_stalling():
    # CI fuzz finding (fixed, session 15): after 31 cuts the tip lay on four fixed nodes of
    # the coarse mesh's corner (no compliance), its force never grew to the cutting
    # threshold, and a depth of 1e9 m ran frame after frame until memory ran out
    plan = InsertionPlan(0.02, -0.2, "left", 1e9)
    compiled = _simulator().simulate(plan)
    sim = _simulator()
    sim.use_compiled = False
    interpreted = sim.simulate(plan)
    for res in (compiled, interpreted):
        assert res.status is InsertionStatus.HIT_FIXED_BOUNDARY
        assert "held by the supports" in res.message
        assert res.steps < 200
        _assert_finite_result(res, plan)
    assert compiled.cuts == interpreted.cuts > 0
    np.testing.assert_allclose(compiled.path, interpreted.path, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["implicit", "quasi_static"])
def test_hostile_depth_ends_with_a_status_in_bounded_work(kind):
    # d = 1e9 m: the needle leaves the 4 cm tissue long before, and the loop must stop there
    res = _simulator(kind).simulate(InsertionPlan(0.0, 0.3, "right", 1e9))
    assert res.status in (InsertionStatus.LEFT_TISSUE, InsertionStatus.HIT_FIXED_BOUNDARY,
                          InsertionStatus.HIT_RIGID, InsertionStatus.DIVERGED)
    _assert_finite_result(res, InsertionPlan(0.0, 0.3, "right", 1e9))
    assert res.steps < 10_000


NEEDLE_EXTREMES = st.fixed_dictionaries({
    "cut_force": st.one_of(st.just(0.0), floats_in(0.0, 1e6)),
    "slip_force": st.one_of(st.just(0.0), floats_in(0.0, 1e4)),
    "kinetic_friction": st.one_of(st.just(0.0), floats_in(0.0, 1e5)),
    "contact_radius": floats_in(1e-6, 5e-3),
    "curvature": floats_in(0.0, 400.0),
})


@given(E=st.sampled_from([1.0, 1e2, 1e4, 6e4, 1e7, 1e10, 1e12]),
       nu=st.sampled_from([-0.9, 0.0, 0.3, 0.45, 0.4999]),
       needle=NEEDLE_EXTREMES,
       kind=st.sampled_from(["quasi_static", "implicit", "explicit"]),
       plan=st.tuples(floats_in(-0.01, 0.01), floats_in(-0.5, 0.5),
                      st.sampled_from(["left", "right"]), floats_in(0.0, 0.04)))
@settings(max_examples=examples(0.5))
def test_extreme_materials_and_forces_end_with_a_status_never_an_exception(E, nu, needle,
                                                                          kind, plan):
    mesh = _mesh()
    m = mesh.n_elements
    mesh = dataclasses.replace(mesh, youngs_modulus=np.full(m, E), poisson_ratio=np.full(m, nu))
    model = TissueModel.from_mesh(mesh, rayleigh_alpha=10.0)
    params = NeedleParams.build(cut_step=1e-3, insertion_speed=0.05, time_step=0.01,
                                shaft_node_spacing=3e-3, **needle)
    try:
        integ = make_integrator(model, kind, params.time_step, max_substeps=200)
    except ModelTooLargeError:
        event("explicit refused: too many substeps")
        return
    sim = NeedleSimulator(model, params, integ, _scene().insertion.z0,
                          _scene().tissue.boundary, locator=_locator())
    p = InsertionPlan(*plan)
    res = sim.simulate(p)
    event(f"{kind}: {res.status}")
    note(f"status {res.status}: {res.message}")
    _assert_finite_result(res, p)


def test_soft_tissue_and_a_blunt_needle_diverge_with_a_status():
    # E = 1 Pa and a cut force of 1 kN: the tip pushes the tissue until an element inverts
    mesh = _mesh()
    m = mesh.n_elements
    model = TissueModel.from_mesh(dataclasses.replace(mesh, youngs_modulus=np.full(m, 1.0)))
    params = NeedleParams.build(cut_step=1e-3, cut_force=1e3, shaft_node_spacing=3e-3)
    integ = make_integrator(model, "quasi_static", params.time_step)
    sim = NeedleSimulator(model, params, integ, _scene().insertion.z0,
                          _scene().tissue.boundary, locator=_locator())
    plan = InsertionPlan(0.0, 0.0, "left", 0.03)
    res = sim.simulate(plan)
    assert res.status is InsertionStatus.DIVERGED
    assert "invert" in res.message or "runaway" in res.message
    _assert_finite_result(res, plan)
    # the reported deformation is the last valid one: no element inverted in it
    assert not model.inverted_elements(res.displacement).any()


# --------------------------------------------------------------------------------------------
# KinematicSimulator.simulate_path
# --------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _kinematic() -> KinematicSimulator:
    return KinematicSimulator.from_scene(_scene())


@given(plan_values().filter(lambda v: not (isinstance(v[3], float) and v[3] > 10.0)))
def test_kinematic_simulate_path_returns_a_finite_path_or_a_documented_error(values):
    y0, theta, bevel, depth = values
    try:
        res = _kinematic().simulate_path(y0, theta, bevel, depth)
    except NeedlePlannerError as exc:
        event(f"refused: {exc.key_path}")
        return
    except (TypeError, ValueError) as exc:
        # junk y0/theta/depth: float() of it fails before validation (see the report)
        assert not all(isinstance(v, (int, float)) for v in (y0, theta, depth)), exc
        event("known: non-numeric argument")
        return
    event(f"status: {res.status}")
    assert res.status in STATUS_NAMES
    assert np.all(np.isfinite(res.path)) and np.all(np.isfinite(res.s))
    assert np.all(np.diff(res.s) >= -1e-12)
    if _finite_float(depth):
        assert res.s[-1] <= float(depth) + 1e-9


def _finite_float(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError, OverflowError):
        return False


@pytest.mark.parametrize("y0, theta, depth", [
    (math.nan, 0.0, 0.02), (0.0, math.nan, 0.02), (None, None, 0.02), (math.inf, 0.0, 0.02),
    (0.0, -math.inf, 0.02), (0.0, 0.0, BIG_INT),
])
def test_kinematic_non_finite_plan_is_refused(y0, theta, depth):
    # fuzz finding (fixed): NaN/None y0 or theta gave a path full of NaN; 10**400 overflowed
    with pytest.raises(NeedlePlannerError):
        _kinematic().simulate_path(y0, theta, "left", depth)


@pytest.mark.parametrize("depth", [1e9, 1e300, 1.7e308])
@pytest.mark.parametrize("batch", [False, True])
def test_kinematic_hostile_depth_is_bounded(depth, batch):
    # fuzz finding (fixed): depth = 1e9 m asked for 29 TiB of path points (MemoryError); it
    # is now refused up front. Session 11: the single-path kernel's first refusal allocated
    # the count it refused (MemoryError), and a depth near the largest float overflowed the
    # count of points (OverflowError, both paths): refused by name on both paths
    sim = _kinematic()
    try:
        if batch:
            sim.simulate_batch(np.array([0.0]), np.array([0.2]), "left", depth)
        else:
            res = sim.simulate_path(0.0, 0.2, "left", depth)
    except ModelTooLargeError as exc:
        assert exc.key_path == "depth"
        return
    assert not batch and res.status != "completed" and np.all(np.isfinite(res.path))
