"""Fidelity: the only place that turns (scene, fidelity name, tolerance) into simulators.

A level scales the scene's own discretization (its mesh areas, cut step and frame time step)
and picks the integrator; ``balanced`` is the scene exactly as written. ``kinematic`` drops the
FEM altogether (the constant-curvature rigid-tissue limit). ``auto`` picks the cheapest level
whose *measured* error on the scene itself stays below a requested tolerance: each level's
tip is compared with the next finer level's on a probe insertion (an a-posteriori estimate of
the kind used in adaptive refinement), from the cheapest up. The calibration is cached per
scene (not per tolerance: a later request continues the ladder where it stopped) and stops
at a time budget when one is given.

Entry points: :data:`FIDELITY_NAMES` (every accepted name), :func:`simulator_for` (the
simulator of a name, every rule applied; the CLI and both nodes call it),
:func:`planner_simulators` (search, seed and verify simulators of a planner),
:func:`choose_level` (the resolution alone), :func:`level_simulator` (one level, no rule).

Model-reduction rules (each reported by name in results); the two decided here are switched
by one :class:`ModelRules` flags object:

- ``frictionless_shaft`` (in :mod:`.insertion`): a needle without friction makes no shaft
  nodes; switched off here by carrying a negligible (1e-9 N) slip force;
- ``kinematic_stiff_tissue``: tissue so stiff that the deformation the tip can cause (cut
  force times the measured tip compliance) is far below the target tolerance is simulated
  with the kinematic model, no FEM;
- ``rigid_regions_removed`` (in :mod:`.fem`): rigid regions are dropped from the system, not
  carried as fixed DOFs;
- ``coarse_far_field`` (in :mod:`.mesh`): the mesh is fine only in the needle corridor;
- ``no_obstacles`` (in :mod:`.penalty`, used by the planning package): no clearance
  evaluation without obstacles.
"""

from __future__ import annotations

import logging
import math
import time
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.geometry import direction, ray_polygon_entry
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.paths import InsertionPlan, PathSimulator
from needle_planner.core.scene import with_mesh, with_needle, with_simulation

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FidelityLevel:
    """One named speed/accuracy setting (factors apply to the scene's own values)."""

    name: str
    description: str
    kinematic: bool = False  # constant-curvature model, no FEM
    mesh_area_factor: float = 1.0  # x the scene's max element areas (mesh size ~ sqrt)
    cut_step_factor: float = 1.0  # x the scene's cut step (curvature kept)
    time_step_factor: float = 1.0  # x the scene's frame time step
    integrator: str | None = None  # None: the scene's integrator
    planner_derivatives: str = "resimulate"  # "path_transform" (paper) or "resimulate"


LEVELS: dict[str, FidelityLevel] = {
    level.name: level
    for level in (
        FidelityLevel("kinematic", "rigid-tissue constant-curvature model, no FEM",
                      kinematic=True, planner_derivatives="path_transform"),
        FidelityLevel("fast", "coarse mesh (4x area), 2x cut and time steps, quasi-static",
                      mesh_area_factor=4.0, cut_step_factor=2.0, time_step_factor=2.0,
                      integrator="quasi_static", planner_derivatives="path_transform"),
        FidelityLevel("balanced", "the scene as written (quasi-static unless it says otherwise)"),
        FidelityLevel("accurate", "fine mesh (1/4 area), half cut and time steps, implicit "
                      "dynamics", mesh_area_factor=0.25, cut_step_factor=0.5,
                      time_step_factor=0.5, integrator="implicit"),
        FidelityLevel("reference", "finest mesh (1/16 area), quarter cut and time steps, "
                      "implicit dynamics", mesh_area_factor=1.0 / 16, cut_step_factor=0.25,
                      time_step_factor=0.25, integrator="implicit"),
    )
}
#: levels from the cheapest to the most faithful
LEVEL_ORDER: tuple[str, ...] = ("kinematic", "fast", "balanced", "accurate", "reference")
#: every name accepted where a fidelity is asked for (``auto`` resolved per tolerance)
FIDELITY_NAMES: tuple[str, ...] = (*LEVEL_ORDER, "auto")
DEFAULT_LEVEL = "balanced"
#: auto accepts a level whose estimated error is below this fraction of the tolerance (the
#: successive-level difference estimates the error of the coarser level, not a bound)
AUTO_SAFETY = 0.5
#: the kinematic model is used for a scene whose predicted tip deformation is below this
#: fraction of the target tolerance
STIFF_TISSUE_FRACTION = 0.01
#: slip force [N] that keeps the shaft nodes of a frictionless needle (frictionless rule off)
CARRIED_SLIP_FORCE = 1.0e-9


@dataclass(frozen=True)
class ModelRules:
    """Which model-reduction rules the factory may apply (all on by default).

    Attributes
    ----------
    frictionless_shaft : bool
        A needle without friction is simulated without shaft nodes.
    kinematic_stiff_tissue : bool
        Tissue whose predicted tip deformation is below ``STIFF_TISSUE_FRACTION`` of the
        tolerance is simulated with the kinematic model.
    """

    frictionless_shaft: bool = True
    kinematic_stiff_tissue: bool = True

    @classmethod
    def without(cls, *names: str) -> "ModelRules":
        """Every rule on except ``names`` (``InvalidRequestError`` for an unknown name)."""
        known = tuple(cls.__dataclass_fields__)
        for n in names:
            if n not in known:
                raise InvalidRequestError("rules", n, f"must be one of {known}")
        return cls(**{k: k not in names for k in known})


#: every rule on
ALL_RULES = ModelRules()


@dataclass(frozen=True)
class FidelityChoice:
    """The level a request resolved to, and why."""

    level: FidelityLevel
    rules: tuple[str, ...] = ()  # model-reduction rules that fired
    estimates: dict[str, float] = field(default_factory=dict)  # level -> estimated error [m]
    reason: str = ""


@dataclass(frozen=True)
class PlannerSimulators:
    """What a planner needs for one fidelity: the resolution and three simulators."""

    choice: FidelityChoice
    search: PathSimulator  # simulated by the search
    seed: KinematicSimulator  # the default method's cheap seeding model
    verify: PathSimulator  # re-simulates every returned plan


def get_level(name: str | None) -> FidelityLevel:
    """The level called ``name`` (``None`` or ``""``: the default, ``balanced``)."""
    key = _level_key(name)
    if key not in LEVELS:
        raise InvalidRequestError("fidelity", name, f"must be one of {LEVEL_ORDER}")
    return LEVELS[key]


def _level_key(name: object) -> str:
    """Normalized name (None or "" → the default); anything but a known string is refused."""
    if name is None or name == "":
        return DEFAULT_LEVEL
    if not isinstance(name, str):
        raise InvalidRequestError("fidelity", name, f"must be one of {FIDELITY_NAMES}")
    key = name.strip().lower()
    if key not in FIDELITY_NAMES:
        raise InvalidRequestError("fidelity", name, f"must be one of {FIDELITY_NAMES}")
    return key


def _tolerance(scene: Any, tolerance: float | None) -> float:
    reason = "must be a positive length [m]"
    try:
        tol = scene.tolerances.target if tolerance is None else float(tolerance)
    except (TypeError, ValueError, OverflowError):
        raise InvalidRequestError("tolerance", tolerance, reason,
                                  status="INVALID_TOLERANCE") from None
    if not (tol > 0 and math.isfinite(tol)):
        raise InvalidRequestError("tolerance", tolerance, reason, status="INVALID_TOLERANCE")
    return tol


def scene_at_level(scene, level: FidelityLevel | str):
    """The scene with its mesh, cut step, time step and integrator set for ``level``.

    The needle's curvature in rigid tissue is kept when the cut step changes, so a level
    changes the discretization, never the physics.
    """
    level = get_level(level) if isinstance(level, str) else level
    out = scene
    if level.mesh_area_factor != 1.0:
        spec = scene.mesh
        changes: dict = {}
        if spec.kind == "regular":
            changes["spacing"] = spec.spacing * math.sqrt(level.mesh_area_factor)
        else:
            changes["max_element_area"] = spec.max_element_area * level.mesh_area_factor
            if spec.needle_corridor_area:
                changes["needle_corridor_area"] = (
                    spec.needle_corridor_area * level.mesh_area_factor)
            if spec.refine:
                changes["refine"] = [
                    {"polygon": z.polygon.tolist(),
                     "max_element_area": z.max_element_area * level.mesh_area_factor}
                    for z in spec.refine
                ]
        out = with_mesh(out, **changes)
    if level.cut_step_factor != 1.0 or level.time_step_factor != 1.0:
        n = scene.needle
        out = with_needle(out, cut_step=n.cut_step * level.cut_step_factor,
                          curvature=n.curvature,
                          time_step=n.time_step * level.time_step_factor)
    if level.integrator is not None and level.integrator != scene.simulation.integrator:
        out = with_simulation(out, integrator=level.integrator)
    return out


def probe_plan(scene: Any) -> InsertionPlan:
    """A representative insertion for calibration: mid-limits, left bevel, to full depth."""
    ins = scene.insertion
    return InsertionPlan(0.5 * (ins.y_min + ins.y_max), 0.5 * (ins.theta_min + ins.theta_max),
                         "left", ins.d_max)


def predicted_tip_deformation(scene, simulator=None) -> float:
    """Tissue displacement [m] a cut-force push causes at a tip in the corridor (measured).

    Uses the balanced model's own compliance at the probe insertion's entry point: the
    displacement under the cut force plus the slip force of the shaft nodes that fit in the
    insertion depth (an upper estimate of what friction adds).
    """
    sim = simulator or NeedleSimulator.from_scene(scene)
    plan = probe_plan(scene)
    p0 = np.array([plan.y0, scene.insertion.z0])
    q = direction(plan.theta)
    s = ray_polygon_entry(p0, q, scene.tissue.boundary)
    if s is None:
        return 0.0
    reach = min(0.25 * scene.insertion.d_max, 0.01)
    point = p0 + (s + reach) * q
    comp = sim.point_compliance(point)
    needle = scene.needle
    n_shaft = scene.insertion.d_max / max(needle.shaft_node_spacing, 1e-12)
    force = needle.cut_force + n_shaft * needle.slip_force
    return float(np.abs(comp @ q).max() * force)


def level_simulator(scene: Any, level: str | FidelityLevel | None = None, *,
                    integrator: str | None = None, mesh: Any = None,
                    rules: ModelRules = ALL_RULES) -> PathSimulator:
    """The simulator of exactly one level (no level-changing rule applied).

    Returns a :class:`~.kinematic.KinematicSimulator` for ``kinematic``, else a
    :class:`~.insertion.NeedleSimulator` on the level's mesh (``mesh`` reused when given).
    ``integrator`` overrides the level's; with ``rules.frictionless_shaft`` off a frictionless
    needle carries its shaft nodes (slip force :data:`CARRIED_SLIP_FORCE`).
    """
    level = get_level(level) if not isinstance(level, FidelityLevel) else level
    if level.kinematic:
        return KinematicSimulator.from_scene(scene)
    scaled = scene_at_level(scene, level)
    needle = scaled.needle
    if not rules.frictionless_shaft and needle.slip_force == 0 and needle.kinetic_friction == 0:
        scaled = with_needle(scaled, slip_force=CARRIED_SLIP_FORCE)
    return NeedleSimulator.from_scene(scaled, integrator=integrator, mesh=mesh)


def choose_level(scene: Any, name: str | None, *, tolerance: float | None = None,
                 simulators: dict | None = None, rules: ModelRules = ALL_RULES,
                 budget_s: float | None = None) -> FidelityChoice:
    """Resolve a fidelity name, applying the model-reduction rules and ``auto``.

    Parameters
    ----------
    scene : Scene
        The scene.
    name : str or None
        A name of :data:`FIDELITY_NAMES` (None: ``balanced``).
    tolerance : float, optional
        Accuracy asked for [m] (``auto`` and the stiff-tissue rule); default: the scene's
        target tolerance.
    simulators : dict, optional
        Cache ``level name -> simulator`` to reuse (filled in).
    rules : ModelRules
        Rules the resolution may apply.
    budget_s : float, optional
        Time budget [s] of the ``auto`` calibration (None or <= 0: none).
    """
    tol = _tolerance(scene, tolerance)
    key = _level_key(name)
    simulators = {} if simulators is None else simulators
    if key == "auto":
        return choose_auto(scene, tol, simulators, budget_s=budget_s)
    level = get_level(key)
    if not level.kinematic and rules.kinematic_stiff_tissue:
        sim = simulators.get(level.name) or level_simulator(scene, level, rules=rules)
        simulators[level.name] = sim
        deformation = predicted_tip_deformation(scene_at_level(scene, level), sim)
        if deformation < STIFF_TISSUE_FRACTION * tol:
            return FidelityChoice(
                LEVELS["kinematic"], ("kinematic_stiff_tissue",),
                {"predicted_deformation": deformation},
                f"predicted tip deformation {deformation:.2e} m is below "
                f"{STIFF_TISSUE_FRACTION:g} x tolerance {tol:.2e} m")
    return FidelityChoice(level, (), {}, "requested")


@dataclass
class _Calibration:
    """Successive-level estimates of one scene, as far up the ladder as computed so far."""

    estimates: dict[str, float] = field(default_factory=dict)
    tips: dict[str, np.ndarray] = field(default_factory=dict)


#: per-scene ``auto`` calibrations (weak: a scene that is dropped drops its calibration)
_CALIBRATIONS: "weakref.WeakKeyDictionary[Any, _Calibration]" = weakref.WeakKeyDictionary()


def choose_auto(scene: Any, tolerance: float, simulators: dict | None = None, *,
                budget_s: float | None = None) -> FidelityChoice:
    """The cheapest level whose estimated tip error on the probe insertion is below tolerance.

    The error of level k is estimated as the distance between its tip and level k+1's (for
    a convergent discretization, the finer level is closer to the limit); ``reference`` is
    the last resort and carries no estimate. The estimates are cached per scene whatever the
    tolerance: a second request reuses them and simulates only levels not yet reached. With a
    budget, no further level is simulated once it is spent; the finest level reached is chosen.
    """
    tolerance = _tolerance(scene, tolerance)
    simulators = {} if simulators is None else simulators
    cal = _CALIBRATIONS.setdefault(scene, _Calibration())
    plan = probe_plan(scene)
    t0 = time.perf_counter()
    limited = budget_s is not None and budget_s > 0 and math.isfinite(budget_s)
    previous = None
    for name in LEVEL_ORDER:
        if previous is not None:
            err = cal.estimates.get(previous)
            if err is None:
                if limited and time.perf_counter() - t0 > budget_s:
                    return FidelityChoice(
                        LEVELS[previous], (), dict(cal.estimates),
                        f"calibration budget {budget_s:.3g} s spent; finest level reached")
                if name not in cal.tips:
                    sim = simulators.get(name) or level_simulator(scene, name)
                    simulators[name] = sim
                    res = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
                    cal.tips[name] = np.asarray(res.path[-1], dtype=float).copy()
                err = float(np.hypot(*(cal.tips[previous] - cal.tips[name])))
                cal.estimates[previous] = err
            if err <= AUTO_SAFETY * tolerance:
                reason = f"estimated error {err:.2e} m <= {AUTO_SAFETY} x {tolerance:.2e} m"
                return FidelityChoice(LEVELS[previous], (), dict(cal.estimates), reason)
        elif name not in cal.tips:
            sim = simulators.get(name) or level_simulator(scene, name)
            simulators[name] = sim
            res = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
            cal.tips[name] = np.asarray(res.path[-1], dtype=float).copy()
        previous = name
    return FidelityChoice(LEVELS["reference"], (), dict(cal.estimates),
                          "no cheaper level met the tolerance")


def resolve(scene: Any, name: str | None = None, *, tolerance: float | None = None,
            rules: ModelRules = ALL_RULES, integrator: str | None = None, mesh: Any = None,
            budget_s: float | None = None, simulators: dict | None = None
            ) -> tuple[FidelityChoice, PathSimulator]:
    """``(choice, simulator)`` of a fidelity name with every rule of ``rules`` applied.

    See :func:`simulator_for` for the parameters; ``simulators`` is a ``level -> simulator``
    cache (reused and filled; not used when ``integrator`` or ``mesh`` is given).
    """
    simulators = {} if simulators is None else simulators
    custom = integrator is not None or mesh is not None
    choice = choose_level(scene, name, tolerance=tolerance, simulators={} if custom else
                          simulators, rules=rules, budget_s=budget_s)
    level = choice.level
    if level.kinematic:
        sim = simulators.get("kinematic") or KinematicSimulator.from_scene(scene)
        simulators["kinematic"] = sim
        return choice, sim
    if custom:
        return choice, level_simulator(scene, level, integrator=integrator, mesh=mesh,
                                       rules=rules)
    sim = simulators.get(level.name) or level_simulator(scene, level, rules=rules)
    simulators[level.name] = sim
    return choice, sim


def simulator_for(scene: Any, name: str | None = None, *, tolerance: float | None = None,
                  rules: ModelRules = ALL_RULES, integrator: str | None = None,
                  mesh: Any = None, budget_s: float | None = None) -> PathSimulator:
    """The simulator of a fidelity name for a scene, every model-reduction rule applied.

    Parameters
    ----------
    scene : Scene
        The scene.
    name : str, optional
        Any of :data:`FIDELITY_NAMES` (None: ``balanced``).
    tolerance : float, optional
        Target tolerance [m] (``auto`` and the stiff-tissue rule); default: the scene's.
    rules : ModelRules
        Rules allowed to fire (default: all).
    integrator : str, optional
        Integrator overriding the level's (tissue levels only).
    mesh : Mesh, optional
        A mesh to reuse (it must be the level's mesh of this scene).
    budget_s : float, optional
        Time budget [s] of an ``auto`` calibration.

    Returns
    -------
    PathSimulator
        A :class:`~.kinematic.KinematicSimulator` (``kinematic``, or a tissue level whose
        stiff-tissue rule fired) or a :class:`~.insertion.NeedleSimulator`.
    """
    return resolve(scene, name, tolerance=tolerance, rules=rules, integrator=integrator,
                   mesh=mesh, budget_s=budget_s)[1]


def planner_simulators(scene: Any, name: str | None = "balanced", *,
                       tolerance: float | None = None, rules: ModelRules | None = None,
                       budget_s: float | None = None,
                       simulators: dict | None = None) -> PlannerSimulators:
    """Search, seed and verify simulators of a planner at a fidelity name.

    The seed model is always the scene's kinematic model (the same object as the search and
    verify simulators when the name resolves to ``kinematic``); the returned plan is verified
    with the search simulator.
    """
    simulators = {} if simulators is None else simulators
    choice, search = resolve(scene, name, tolerance=tolerance, rules=rules or ALL_RULES,
                             budget_s=budget_s, simulators=simulators)
    seed = simulators.get("kinematic") or KinematicSimulator.from_scene(scene)
    simulators["kinematic"] = seed
    return PlannerSimulators(choice, search, seed, search)
