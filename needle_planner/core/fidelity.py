"""Fidelity: the only place that turns (scene, fidelity name, tolerance) into simulators.

A level scales the scene's own discretization (its mesh areas, cut step and frame time step;
the element is P2 where the scene's ``mesh.element`` is ``auto``) and nothing else: the
physics (integrator, material, friction law, needle) is the scene's at every level, so the
levels are discretizations of one model;
``balanced`` is the scene's own mesh, cut and time steps; ``reference`` refines only a
corridor around each plan's own path (:mod:`.plan_corridor`: a model per plan's start, the
scene's own mesh elsewhere). Every tissue level has one element
order (:data:`LEVEL_ELEMENT`, P2), so an error estimate compares discretizations of one
model and one element. ``kinematic`` drops the
FEM altogether (the constant-curvature rigid-tissue limit). ``auto`` picks the cheapest level
whose *estimated* error on the scene itself stays below a requested tolerance: each level's
:class:`ErrorEstimate` of a probe insertion (Richardson-type, from the two next coarser
discretizations), from the cheapest up. The calibration is cached per
scene (not per tolerance: a later request continues the ladder where it stopped) and stops
at a time budget when one is given.

Entry points: :data:`FIDELITY_NAMES` (every accepted name), :func:`simulator_for` (the
simulator of a name, every rule applied; the CLI and both nodes call it),
:func:`planner_simulators` (search, seed and verify simulators of a planner),
:func:`choose_level` (the resolution alone), :func:`level_simulator` (one level, no rule).

Model-reduction rules (each reported by name in results); the three switched here are flags
of one :class:`ModelRules` object:

- ``frictionless_shaft`` (in :mod:`.insertion`): a needle without friction makes no shaft
  nodes; switched off here by carrying a negligible (1e-9 N) slip force;
- ``cst_moderate_poisson`` (in :mod:`.elements`, applied by ``NeedleSimulator.from_scene``):
  ``mesh.element: auto`` takes CST when no deformable Poisson ratio reaches 0.49, else P2,
  for a scene simulated without a level (``NeedleSimulator.from_scene``); the tissue levels
  build P2 (:data:`LEVEL_ELEMENT`), so it does not fire there; switched off here by building
  P2;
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
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from needle_planner.core import richardson
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.geometry import direction, ray_polygon_entry
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.paths import InsertionPlan, PathSimulator
from needle_planner.core.plan_corridor import PlanCorridorSimulator
from needle_planner.core.scene import with_mesh, with_needle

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
    planner_derivatives: str = "resimulate"  # "path_transform" (paper) or "resimulate"
    #: element order where the scene's ``mesh.element`` is ``auto`` (None: the scene's rule,
    #: :func:`~.elements.element_for`); a scene that names its element keeps it at every level
    #: (the shipped levels: :data:`LEVEL_ELEMENT`)
    element: str | None = None
    #: memory cap [bytes] of the simulator's response stores (None: the simulator's default,
    #: ``NeedleSimulator.response_cache_bytes``); the refined checks hold one plan's corridor
    store_bytes: int | None = None
    #: fine elements only around each plan's own path (:mod:`.plan_corridor`; triangle meshes),
    #: the scene's own mesh elsewhere, instead of the whole reachable hull at this level's area
    plan_corridor: bool = False


#: the element order of every tissue level where the scene's ``mesh.element`` is ``auto``:
#: P2. Measured (``docs/convergence.md``, "Every level on P2"): with CST at ν = 0.45 the
#: ¼-area corridor moved the ``reference`` tip 0.105-0.355 mm and ``reference`` was
#: 0.051-0.426 mm from the refined check; with P2 0.004-0.010 mm and 0.014-0.082 mm; a ladder
#: that changed the element between two levels did not shrink monotonically (CST balanced is
#: 2.9 mm from P2 accurate on the axial probe); P2 balanced costs about what CST balanced does
#: warm (77 vs 71 ms at load 3; the compiled row store instead of the dense compliance)
LEVEL_ELEMENT = "p2"

LEVELS: dict[str, FidelityLevel] = {
    level.name: level
    for level in (
        FidelityLevel("kinematic", "rigid-tissue constant-curvature model, no FEM",
                      kinematic=True, planner_derivatives="path_transform"),
        FidelityLevel("fast", "coarse mesh (4x area), 2x cut and time steps",
                      mesh_area_factor=4.0, cut_step_factor=2.0, time_step_factor=2.0,
                      planner_derivatives="path_transform", element=LEVEL_ELEMENT),
        FidelityLevel("balanced", "the scene's mesh, cut and time steps",
                      element=LEVEL_ELEMENT),
        FidelityLevel("accurate", "fine mesh (1/4 area), half cut and time steps",
                      mesh_area_factor=0.25, cut_step_factor=0.5, time_step_factor=0.5,
                      element=LEVEL_ELEMENT),
        FidelityLevel("reference", "finest mesh (1/16 area) around the plan's path, quarter "
                      "cut and time steps",
                      mesh_area_factor=1.0 / 16, cut_step_factor=0.25, time_step_factor=0.25,
                      element=LEVEL_ELEMENT, plan_corridor=True),
    )
}
#: ratio of successive levels' element size, cut step and time step (area ratio 4)
REFINEMENT_RATIO = 2.0
#: response-store cap [bytes] of the refined checks: P2 at ``reference/2`` on the shipped
#: prostate scenes keeps 5,377-5,708 nodes' rows (0.9-1.0 GB, ``bench/bench_p2_levels.py``);
#: under the default 256 MB the compiled run gave way to the interpreted loop
CHECK_STORE_BYTES = 2 * 2**30


def refined_level(halvings: int = 1) -> FidelityLevel:
    """A discretization beyond ``reference``: its element size, cut and time steps halved.

    ``halvings`` times (mesh areas / 4, cut and time steps / 2 each time). No named level is
    this fine: it is the independent check a level's error is measured against.
    """
    k = int(halvings)
    if k < 1:
        raise InvalidRequestError("halvings", halvings, "must be an integer >= 1")
    ref = LEVELS["reference"]
    h = REFINEMENT_RATIO ** -k
    return FidelityLevel(f"reference/{2 ** k}", f"reference with its element size, cut and "
                         f"time steps / {2 ** k}", mesh_area_factor=ref.mesh_area_factor * h * h,
                         cut_step_factor=ref.cut_step_factor * h,
                         time_step_factor=ref.time_step_factor * h, element=ref.element,
                         store_bytes=CHECK_STORE_BYTES)


#: levels from the cheapest to the most faithful
LEVEL_ORDER: tuple[str, ...] = ("kinematic", "fast", "balanced", "accurate", "reference")
#: every name accepted where a fidelity is asked for (``auto`` resolved per tolerance)
FIDELITY_NAMES: tuple[str, ...] = (*LEVEL_ORDER, "auto")
DEFAULT_LEVEL = "balanced"
#: auto accepts a level whose estimated error (its ErrorEstimate on the probe insertion) is
#: below this fraction of the tolerance (an estimate, not a proven bound)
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
    cst_moderate_poisson : bool
        A scene whose ``mesh.element`` is ``auto`` and whose deformable Poisson ratios are all
        below ``elements.LOCKING_POISSON_RATIO`` is built with CST elements; off, with P2.
    """

    frictionless_shaft: bool = True
    kinematic_stiff_tissue: bool = True
    cst_moderate_poisson: bool = True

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
    """The scene with its mesh areas, cut step and time step scaled for ``level``.

    The integrator, material, friction law and needle are the scene's at every level, and the
    needle's curvature in rigid tissue is kept when the cut step changes: a level changes the
    discretization, never the physics. A level's element order (:data:`LEVEL_ELEMENT`)
    replaces the scene's ``mesh.element: auto``; an element the scene names is kept.
    ``level`` may be a name or any :class:`FidelityLevel` (e.g. :func:`refined_level`, beyond
    ``reference``).
    """
    level = get_level(level) if isinstance(level, str) else level
    out = scene
    spec = scene.mesh
    changes: dict = {}  # one mesh change (each goes through the scene's validation)
    if level.element is not None and spec.element == "auto":
        changes["element"] = level.element
    if level.mesh_area_factor != 1.0:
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
    if changes:
        out = with_mesh(out, **changes)
    if level.cut_step_factor != 1.0 or level.time_step_factor != 1.0:
        n = scene.needle
        out = with_needle(out, cut_step=n.cut_step * level.cut_step_factor,
                          curvature=n.curvature,
                          time_step=n.time_step * level.time_step_factor)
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

    Returns a :class:`~.kinematic.KinematicSimulator` for ``kinematic``; for a level with a
    plan corridor (``reference``) on a triangle mesh, without ``mesh``, a
    :class:`~.plan_corridor.PlanCorridorSimulator` (a model per plan); else a
    :class:`~.insertion.NeedleSimulator` on the level's mesh (``mesh`` reused when given).
    ``integrator`` overrides the level's; with ``rules.frictionless_shaft`` off a frictionless
    needle carries its shaft nodes (slip force :data:`CARRIED_SLIP_FORCE`).
    """
    level = get_level(level) if not isinstance(level, FidelityLevel) else level
    if level.kinematic:
        return KinematicSimulator.from_scene(scene)
    if level.plan_corridor and mesh is None and scene.mesh.kind == "triangle":
        return _plan_corridor_simulator(scene, level, integrator, rules)
    scaled = scene_at_level(scene, level)
    needle = scaled.needle
    if not rules.frictionless_shaft and needle.slip_force == 0 and needle.kinetic_friction == 0:
        scaled = with_needle(scaled, slip_force=CARRIED_SLIP_FORCE)
    if not rules.cst_moderate_poisson and scaled.mesh.element == "auto":
        scaled = with_mesh(scaled, element="p2")
    sim = NeedleSimulator.from_scene(scaled, integrator=integrator, mesh=mesh)
    if level.store_bytes is not None:
        sim.response_cache_bytes = int(level.store_bytes)
    return sim


def _plan_corridor_simulator(scene: Any, level: FidelityLevel, integrator: str | None,
                             rules: ModelRules) -> PlanCorridorSimulator:
    """``level`` with a fine zone around each plan's own path (:mod:`.plan_corridor`).

    The pilots run on ``balanced`` (the scene's own mesh, cut and time steps; same physics and
    rules); outside the zone the scene's own mesh; a run that leaves its zone is done on the
    level's whole-hull model (``level`` without the plan corridor).
    """
    whole = replace(level, plan_corridor=False)
    scaled = scene_at_level(scene, level)
    mesh_scene = replace(scaled, mesh=replace(scene.mesh, element=scaled.mesh.element))
    fine = scaled.mesh.needle_corridor_area or scaled.mesh.max_element_area
    out = PlanCorridorSimulator(
        pilot=level_simulator(scene, "balanced", integrator=integrator, rules=rules),
        build=lambda mesh: level_simulator(scene, whole, integrator=integrator, mesh=mesh,
                                           rules=rules),
        flat=lambda: level_simulator(scene, whole, integrator=integrator, rules=rules),
        mesh_scene=mesh_scene, fine_area=fine, needle=scaled.needle,
        pilot_depth=float(scene.insertion.d_max))
    if level.store_bytes is not None:  # its models' cap (the pilot keeps the default)
        out.response_cache_bytes = int(level.store_bytes)
    return out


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
        # a plan corridor's compliance is its models': the probe's (built, not run)
        probe_sim = (sim.prepare(probe_plan(scene)) if isinstance(sim, PlanCorridorSimulator)
                     else sim)
        deformation = predicted_tip_deformation(scene_at_level(scene, level), probe_sim)
        if deformation < STIFF_TISSUE_FRACTION * tol:
            return FidelityChoice(
                LEVELS["kinematic"], ("kinematic_stiff_tissue",),
                {"predicted_deformation": deformation},
                f"predicted tip deformation {deformation:.2e} m is below "
                f"{STIFF_TISSUE_FRACTION:g} x tolerance {tol:.2e} m")
    return FidelityChoice(level, (), {}, "requested")


@dataclass
class _Calibration:
    """Per-level error estimates of one scene's probe insertion, as far up as computed."""

    estimates: dict[str, float] = field(default_factory=dict)
    ladder: Any = None


#: per-scene ``auto`` calibrations (weak: a scene that is dropped drops its calibration)
_CALIBRATIONS: "weakref.WeakKeyDictionary[Any, _Calibration]" = weakref.WeakKeyDictionary()


def choose_auto(scene: Any, tolerance: float, simulators: dict | None = None, *,
                budget_s: float | None = None) -> FidelityChoice:
    """The cheapest level whose estimated tip error on the probe insertion is below tolerance.

    Each tissue level's error is its :class:`ErrorEstimate` on the probe insertion
    (Richardson-type, from the two next coarser discretizations); ``kinematic``'s is its
    tip's distance from ``fast``'s plus ``fast``'s estimate (the kinematic model is another
    model, not a discretization: the triangle inequality bounds its distance from the
    converged tissue tip by what is estimated of ``fast``). A level is accepted when its
    estimate is at most :data:`AUTO_SAFETY` times the tolerance; ``reference`` is the last
    resort. The estimates are cached per scene whatever the tolerance: a second request
    reuses them and simulates only levels not yet reached. With a budget, no further level
    is estimated once it is spent; the finest level reached is chosen.
    """
    tolerance = _tolerance(scene, tolerance)
    simulators = {} if simulators is None else simulators
    cal = _CALIBRATIONS.setdefault(scene, _Calibration())
    if cal.ladder is None:
        cal.ladder = LevelLadder(scene)
    ladder = cal.ladder
    plan = probe_plan(scene)
    t0 = time.perf_counter()
    limited = budget_s is not None and budget_s > 0 and math.isfinite(budget_s)
    previous = None
    for name in LEVEL_ORDER:
        err = cal.estimates.get(name)
        if err is None:
            if previous is not None and limited and time.perf_counter() - t0 > budget_s:
                return FidelityChoice(
                    LEVELS[previous], (), dict(cal.estimates),
                    f"calibration budget {budget_s:.3g} s spent; finest level reached")
            if name == "kinematic":
                kin = simulators.get("kinematic") or KinematicSimulator.from_scene(scene)
                simulators["kinematic"] = kin
                tip = np.asarray(kin.simulate_path(plan.y0, plan.theta, plan.bevel,
                                                   plan.depth).path[-1], dtype=float)
                fast = ladder.estimate("fast", plan)
                err = richardson.distance(tip, fast.tip) + fast.tip_error_bound
                cal.estimates["fast"] = fast.tip_error_bound
                simulators.setdefault("fast", ladder.simulator("fast"))
            else:
                err = ladder.estimate(name, plan).tip_error_bound
                simulators.setdefault(name, ladder.simulator(name))
            cal.estimates[name] = err
        if err <= AUTO_SAFETY * tolerance:
            reason = f"estimated error {err:.2e} m <= {AUTO_SAFETY} x {tolerance:.2e} m"
            return FidelityChoice(LEVELS[name], (), dict(cal.estimates), reason)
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


# --------------------------------------------------------------------------------------------
# per-simulation error estimates (Richardson-type, from coarser discretizations of one model)
# --------------------------------------------------------------------------------------------
#: tissue levels in refinement order; index ``i`` has element areas ``4^(1 - i)``, cut and time
#: steps ``2^(1 - i)`` times the scene's (``fast`` = 0, ``balanced`` = 1, ...)
TISSUE_LADDER: tuple[str, ...] = ("fast", "balanced", "accurate", "reference")
#: safety factors of the estimate (Roache's grid convergence index): with an observed order
#: from three discretizations, and on the larger of the two changes (order not observed)
ESTIMATE_SAFETY_OBSERVED = 1.25
ESTIMATE_SAFETY_UNOBSERVED = 3.0
#: formal order of the discretization (the continuous cut's tip carries the cut events'
#: depths, whose errors in the cut step and the frame's Euler step are first order,
#: ``paths.continuous_cut_path``): an observed order above it is capped at it in the estimate
#: (the GCI procedure's rule; a larger apparent order is outside the asymptotic range)
FORMAL_ORDER = 1.0
#: an observed order above this many times :data:`FORMAL_ORDER` is not taken as observed: the
#: changes shrank faster than the discretization converges, so the last change is an accident
#: of where the finest run's cut events fell, not a scale of its error; the estimate is then
#: the unobserved-order rule (:func:`error_bound`). Measured: the square's angled plans at
#: ``reference`` (changes 0.473 -> 0.025 mm, order 4.3, 0.068 mm from the refined check) and
#: the default probe at ``fast`` (1.83 -> 0.07 mm, order 4.7, 3.63 mm from it); orders up to 3
#: occur on plans that converge (the P2 mesh term is second order), and with this factor the
#: estimate bounds all 30 of the convergence study's at ``accurate`` and ``reference``
#: (``docs/convergence.md``, "The estimate's asymptotic range")
ASYMPTOTIC_ORDER_FACTOR = 3.0
#: path stations compared between discretizations (path error estimate)
PATH_STATIONS = 64
#: tissue levels whose estimate goes through the next finer level: the change to it plus that
#: level's own estimate (the triangle inequality, as ``auto`` bounds ``kinematic`` through
#: ``fast``). A three-level estimate of ``fast`` would compare it with two coarsenings that
#: no level uses (elements 4x and 16x ``fast``'s area); with the continuous cut's tip they
#: were outside the asymptotic range on 4 of the convergence study's 15 plans, where that
#: estimate fell 1.2-15x short of ``fast``'s distance to the refined check (the default probe:
#: 0.216 against 3.219 mm), while ``balanced``'s own estimate bounded all 15
#: (``docs/convergence.md``, "The tip of the continuous cut")
THROUGH_FINER_LEVELS: tuple[str, ...] = ("fast",)


def ladder_level(index: int) -> FidelityLevel:
    """The tissue level at ``index`` of the refinement ladder (any integer).

    ``0..3`` are ``fast, balanced, accurate, reference``; above, :func:`refined_level`;
    below 0, coarsenings of ``fast`` by the same ratio (used only as the coarser
    discretizations an estimate of ``fast`` compares with). Every one has the element order
    :data:`LEVEL_ELEMENT`: an estimate compares discretizations of one model and one element.
    """
    i = int(index)
    if 0 <= i < len(TISSUE_LADDER):
        return LEVELS[TISSUE_LADDER[i]]
    if i >= len(TISSUE_LADDER):
        return refined_level(i - len(TISSUE_LADDER) + 1)
    h = REFINEMENT_RATIO ** (1 - i)
    return FidelityLevel(f"fast*{2 ** -i}", f"fast with element size, cut and time steps x "
                         f"{2 ** -i}", mesh_area_factor=h * h, cut_step_factor=h,
                         time_step_factor=h, element=LEVELS["fast"].element)


def ladder_index(level: str | FidelityLevel) -> int:
    """Index of a tissue level on the ladder (``InvalidRequestError`` for ``kinematic``)."""
    name = level.name if isinstance(level, FidelityLevel) else _level_key(level)
    if name in TISSUE_LADDER:
        return TISSUE_LADDER.index(name)
    if name.startswith("reference/"):
        return len(TISSUE_LADDER) - 1 + int(round(math.log2(int(name.split("/")[1]))))
    if name.startswith("fast*"):
        return -int(round(math.log2(int(name.split("*")[1]))))
    raise InvalidRequestError("fidelity", name, f"must be a tissue level {TISSUE_LADDER}")


@dataclass(frozen=True)
class ErrorEstimate:
    """Estimated discretization error of one simulation of a plan at one level.

    From the plan simulated at ``level`` and at the two next coarser discretizations
    (``coarser``, ratio :data:`REFINEMENT_RATIO` in element size, cut and time steps):
    observed order ``p = log(e1 / e2) / log r`` of the successive tip changes ``e1, e2``, and
    the error of the ``level`` tip ``≈ e2 / (r^q − 1)`` with ``q = min(p, FORMAL_ORDER)``
    (``needle_planner.core.richardson``), times :data:`ESTIMATE_SAFETY_OBSERVED`; when no
    order is observed (changes that do not shrink or reverse) or ``p`` exceeds
    :data:`ASYMPTOTIC_ORDER_FACTOR` times the formal order, ``max(e1, e2)`` times
    :data:`ESTIMATE_SAFETY_UNOBSERVED`. The assumption is the asymptotic range
    (``x_h = L + C h^p``); it is an estimate, not a proof of a bound (``order_trusted``
    says whether the order was observed). ``inf`` when a simulation did
    not complete.

    Attributes
    ----------
    level : str
        The level whose simulation is estimated.
    coarser : tuple of str
        The two coarser discretizations it is compared with (coarsest first).
    tip : ndarray
        ``(2,)`` tip [m] at ``level``.
    tip_error_bound : float
        Estimated distance [m] of the tip from the converged tip.
    path_error_bound : float
        Estimated largest distance [m] of the path (at :data:`PATH_STATIONS` stations of
        equal arc length along each path) from the converged path, and at least
        ``tip_error_bound``; it bounds the change of any obstacle clearance.
    observed_order : float
        Observed order of the tip (``nan`` when not observed).
    order_trusted : bool
        Whether ``observed_order`` was observed within the asymptotic range (else the
        unobserved-order rule was used).
    tip_changes : tuple of float
        ``(e1, e2)`` [m]: tip changes coarsest → middle → ``level`` (→ ``through`` when set).
    through : str
        For a level of :data:`THROUGH_FINER_LEVELS`: the next finer level the estimate goes
        through (the bounds are the distance to its run plus its own estimate, whose
        ``coarser``, order and changes these fields then hold); else ``""``.
    """

    level: str
    coarser: tuple[str, str]
    tip: np.ndarray
    tip_error_bound: float
    path_error_bound: float
    observed_order: float
    order_trusted: bool
    tip_changes: tuple[float, float]
    through: str = ""


def _stations(path: np.ndarray, s: np.ndarray, stations: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(stations, s, path[:, k]) for k in range(2)], axis=1)


def _tip(run: Any) -> np.ndarray:
    return np.asarray(run.path, dtype=float)[-1].copy()


def _sampled_paths(runs: Sequence[Any]) -> tuple[list[np.ndarray], list[np.ndarray]] | None:
    """Each run's path, and each sampled at :data:`PATH_STATIONS` stations of equal arc length.

    The stations run up to the shortest path's length; None unless every run completed
    with a finite path of two points or more.
    """
    paths = [np.asarray(r.path, dtype=float) for r in runs]
    ok = all(str(r.status) == "completed" for r in runs) and all(
        p.shape[0] >= 2 and np.all(np.isfinite(p)) for p in paths)
    if not ok:
        return None
    arcs = [np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
            for p in paths]
    st = np.linspace(0.0, min(float(a[-1]) for a in arcs), PATH_STATIONS)
    return paths, [_stations(p, a, st) for p, a in zip(paths, arcs)]


def error_bound(values: Sequence[np.ndarray]) -> tuple[float, float, bool]:
    """The verification's error estimate of the finest of three discretizations.

    Parameters
    ----------
    values : sequence of numpy.ndarray
        A tip ``(2,)`` [m] or sampled path ``(k, 2)`` [m] at three successive levels,
        coarsest first (ratio :data:`REFINEMENT_RATIO`).

    Returns
    -------
    tuple
        ``(bound [m], observed order, trusted)``: the Richardson error of the last change
        with the observed order capped at :data:`FORMAL_ORDER`, times
        :data:`ESTIMATE_SAFETY_OBSERVED`; the larger of the two changes times
        :data:`ESTIMATE_SAFETY_UNOBSERVED` (not trusted) when no order is observed (order
        ``nan``) or the observed one exceeds :data:`ASYMPTOTIC_ORDER_FACTOR` times the formal
        order (outside the asymptotic range; the order is returned). The rule of
        :class:`ErrorEstimate`.
    """
    est = richardson.richardson(values[0], values[1], values[2], REFINEMENT_RATIO)
    if est.trusted and est.order <= ASYMPTOTIC_ORDER_FACTOR * FORMAL_ORDER:
        used = min(est.order, FORMAL_ORDER)
        err = richardson.error_estimate(values[1], values[2], used, REFINEMENT_RATIO)
        return ESTIMATE_SAFETY_OBSERVED * err, est.order, True
    # outside the asymptotic range neither change is known to be the smaller scale: the larger
    change = max(richardson.distance(values[2], values[1]),
                 richardson.distance(values[1], values[0]))
    return ESTIMATE_SAFETY_UNOBSERVED * change, est.order if est.trusted else float("nan"), False


#: cost of one simulation (or of building the model) on the next finer level, in units of the
#: current level's (a level quarters the element area and halves the cut and time steps)
NEXT_LEVEL_COST = 8.0


def _from_coarser(times: dict[int, float], index: int, default: float) -> float:
    """A time [s] at ladder ``index`` from the finest coarser one in ``times``.

    :data:`NEXT_LEVEL_COST` per level in between times it; ``default`` when ``times`` has no
    coarser level.
    """
    timed = [(j, t) for j, t in times.items() if j < index]
    if not timed:
        return default
    j, t = max(timed)
    return t * NEXT_LEVEL_COST ** (index - j)


class LevelLadder:
    """One scene's tissue levels: cached simulators and per-plan error estimates.

    Parameters
    ----------
    scene : Scene
        The scene.
    rules : ModelRules
        Rules passed to :func:`level_simulator` (the frictionless-shaft rule).
    simulators : dict, optional
        ``level name -> simulator`` cache to reuse (filled in).
    """

    def __init__(self, scene: Any, rules: ModelRules = ALL_RULES,
                 simulators: dict | None = None) -> None:
        self.scene = scene
        self.rules = rules
        self.simulators = {} if simulators is None else simulators
        self.simulations = 0
        self._runs: dict[tuple, Any] = {}
        #: wall time [s] of the first simulation at each level, by ladder index: it includes
        #: what a level builds lazily (factorization, the response columns along the path)
        self.first_s: dict[int, float] = {}
        #: wall time [s] of the slowest simulation at each level (the first one, which builds,
        #: included; a run through a new region fetches columns): what a budget must expect a
        #: run there to cost (:meth:`run_cost_s`)
        self.run_s: dict[int, float] = {}

    def simulator(self, level: str | FidelityLevel) -> PathSimulator:
        """The (cached) simulator of a tissue level of the ladder."""
        lv = level if isinstance(level, FidelityLevel) else (
            LEVELS[level] if level in LEVELS else ladder_level(ladder_index(level)))
        sim = self.simulators.get(lv.name)
        if sim is None or isinstance(sim, KinematicSimulator):
            sim = level_simulator(self.scene, lv, rules=self.rules)
            self.simulators[lv.name] = sim
        return sim

    def forget_runs(self) -> None:
        """Forget every answer from earlier simulations (runs cached, run states kept).

        The run cache and each simulator's kept run states
        (:meth:`.insertion.NeedleSimulator.forget_runs`): what a benchmark of a new request
        clears; the models, factorizations and column stores stay. The numbers of later runs
        do not change, only their cost.
        """
        self._runs.clear()
        for sim in self.simulators.values():
            forget = getattr(sim, "forget_runs", None)
            if forget is not None:
                forget()

    def simulate(self, level: str | FidelityLevel, plan: InsertionPlan) -> Any:
        """The plan simulated at a level (cached per level and plan, bevel flips included)."""
        name = level.name if isinstance(level, FidelityLevel) else level
        key = (name, plan.y0, plan.theta, plan.bevel, plan.d, plan.flip_depths)
        hit = self._runs.get(key)
        if hit is None:
            if len(self._runs) > 64:
                self._runs.clear()
            self.simulations += 1
            index = ladder_index(level)
            sim = self.simulator(level)
            flips = {"flip_depths": plan.flip_depths} if plan.flip_depths else {}
            t0 = time.perf_counter()
            hit = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d, **flips)
            dt = time.perf_counter() - t0
            self.run_s[index] = max(dt, self.run_s.get(index, 0.0))
            self.first_s.setdefault(index, dt)
            self._runs[key] = hit
        return hit

    def opening_cost_s(self, level: str | FidelityLevel) -> float:
        """Estimated wall time [s] of the first simulation at ``level`` beyond a usual one.

        0 once this ladder has simulated there; else :data:`NEXT_LEVEL_COST` per level in
        between times the first simulation at the finest level it has simulated (a first
        simulation builds the level's model lazily; a level has ~4x the nodes and the
        factorization grows faster than linearly); ``inf`` when it has simulated none (a
        budgeted request then does not open a level blindly).
        """
        i = ladder_index(level)
        if i in self.first_s:
            return 0.0
        return _from_coarser(self.first_s, i, math.inf)

    def run_cost_s(self, level: str | FidelityLevel, default: float = math.inf) -> float:
        """Expected wall time [s] of one (new) simulation at ``level``.

        The slowest one there (:attr:`run_s`); else :data:`NEXT_LEVEL_COST` per level in
        between times the slowest one at the finest coarser level this ladder simulated; else
        ``default`` (a budgeted request then does not count on a level it knows nothing of).
        """
        i = ladder_index(level)
        if i in self.run_s:
            return self.run_s[i]
        return _from_coarser(self.run_s, i, float(default))

    def estimate(self, level: str | FidelityLevel, plan: InsertionPlan,
                 result: Any = None) -> ErrorEstimate:
        """The :class:`ErrorEstimate` of ``plan`` simulated at ``level`` (``result`` reused).

        A level of :data:`THROUGH_FINER_LEVELS` is estimated through the next finer one:
        its distance to that level's run (tip, and path at :data:`PATH_STATIONS` stations)
        plus that level's estimate.
        """
        i = ladder_index(level)
        name = ladder_level(i).name
        run = result if result is not None else self.simulate(ladder_level(i), plan)
        if name in THROUGH_FINER_LEVELS:
            finer = self.estimate(ladder_level(i + 1), plan)
            other = self.simulate(ladder_level(i + 1), plan)
            sampled = _sampled_paths([run, other])
            if sampled is None or not math.isfinite(finer.tip_error_bound):
                return replace(finer, level=name, tip=_tip(run), tip_error_bound=math.inf,
                               path_error_bound=math.inf, observed_order=float("nan"),
                               order_trusted=False, through=finer.level)
            tips = [p[-1] for p in sampled[0]]
            shift = float(np.max(np.hypot(*(sampled[1][0] - sampled[1][1]).T)))
            tip_bound = richardson.distance(tips[0], tips[1]) + finer.tip_error_bound
            return replace(finer, level=name, tip=tips[0].copy(), tip_error_bound=tip_bound,
                           path_error_bound=max(shift + finer.path_error_bound, tip_bound),
                           through=finer.level)
        names = [ladder_level(i - 2).name, ladder_level(i - 1).name, name]
        runs = [self.simulate(ladder_level(i - 2), plan), self.simulate(ladder_level(i - 1), plan),
                run]
        sampled = _sampled_paths(runs)
        if sampled is None:
            return ErrorEstimate(names[2], (names[0], names[1]), _tip(run), math.inf,
                                 math.inf, float("nan"), False, (math.nan, math.nan))
        tips = [p[-1] for p in sampled[0]]
        tip_bound, order, trusted = error_bound(tips)
        path_bound, _, _ = error_bound(sampled[1])
        changes = (richardson.distance(tips[1], tips[0]), richardson.distance(tips[2], tips[1]))
        return ErrorEstimate(names[2], (names[0], names[1]), tips[2].copy(), tip_bound,
                             max(path_bound, tip_bound), order, trusted, changes)


#: per-scene ladders of :func:`estimate_tip_error` (weak: dropped with the scene)
_LADDERS: "weakref.WeakKeyDictionary[Any, LevelLadder]" = weakref.WeakKeyDictionary()


def scene_ladder(scene: Any, rules: ModelRules = ALL_RULES) -> LevelLadder:
    """The scene's shared :class:`LevelLadder` (one per scene while the scene lives)."""
    ladder = _LADDERS.get(scene)
    if ladder is None or ladder.rules != rules:
        ladder = LevelLadder(scene, rules)
        _LADDERS[scene] = ladder
    return ladder


def estimate_tip_error(scene: Any, level: str | FidelityLevel, plan: InsertionPlan,
                       result: Any = None) -> ErrorEstimate:
    """Error estimate of ``plan`` simulated at a tissue ``level`` of ``scene``.

    Simulates the plan at the two next coarser discretizations (and at ``level`` unless its
    ``result`` is given); see :class:`ErrorEstimate` for the formula and its assumption.
    """
    return scene_ladder(scene).estimate(level, plan, result)
