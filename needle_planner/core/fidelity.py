"""Fidelity levels: how much model a simulation or a plan spends, and what it buys.

A level scales the scene's own discretization (its mesh areas, cut step and frame time step)
and picks the integrator; ``balanced`` is the scene exactly as written. ``kinematic`` drops the
FEM altogether (the constant-curvature rigid-tissue limit). ``auto`` picks the cheapest level
whose *measured* error on the scene itself stays below a requested tolerance: each level's
tip is compared with the next finer level's on a probe insertion (an a-posteriori estimate of
the kind used in adaptive refinement), from the cheapest up.

Model-reduction rules (each reported by name in results):

- ``frictionless_shaft`` (in :mod:`.insertion`): a needle without friction makes no shaft
  nodes;
- ``kinematic_stiff_tissue``: tissue so stiff that the deformation the tip can cause (cut
  force times the measured tip compliance) is far below the target tolerance is simulated
  with the kinematic model, no FEM;
- ``rigid_regions_removed`` (in :mod:`.fem`): rigid regions are dropped from the system, not
  carried as fixed DOFs;
- ``coarse_far_field`` (in :mod:`.mesh`): the mesh is fine only in the needle corridor;
- ``no_obstacles`` (in :mod:`.planner`): no clearance evaluation without obstacles.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from needle_planner.core.errors import InvalidRequestError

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
#: names accepted where a level is asked for (``auto`` needs a tolerance)
LEVEL_NAMES: tuple[str, ...] = (*LEVEL_ORDER, "auto")
DEFAULT_LEVEL = "balanced"
#: auto accepts a level whose estimated error is below this fraction of the tolerance (the
#: successive-level difference estimates the error of the coarser level, not a bound)
AUTO_SAFETY = 0.5
#: the kinematic model is used for a scene whose predicted tip deformation is below this
#: fraction of the target tolerance
STIFF_TISSUE_FRACTION = 0.01


def get_level(name: str | None) -> FidelityLevel:
    """The level called ``name`` (``None`` or ``""``: the default, ``balanced``)."""
    key = _level_key(name)
    if key not in LEVELS:
        raise InvalidRequestError("fidelity", name, f"must be one of {LEVEL_NAMES}")
    return LEVELS[key]


def _level_key(name: object) -> str:
    """Normalized level name (None or "" → the default); anything but a string is refused."""
    if name is None or name == "":
        return DEFAULT_LEVEL
    if not isinstance(name, str):
        raise InvalidRequestError("fidelity", name, f"must be one of {LEVEL_NAMES}")
    return name.strip().lower()


def scene_at_level(scene, level: FidelityLevel | str):
    """The scene with its mesh, cut step, time step and integrator set for ``level``.

    The needle's curvature in rigid tissue is kept when the cut step changes, so a level
    changes the discretization, never the physics.
    """
    from needle_planner.core.scene import with_mesh, with_needle, with_simulation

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


@dataclass(frozen=True)
class FidelityChoice:
    """The level a request resolved to, and why."""

    level: FidelityLevel
    rules: tuple[str, ...] = ()  # model-reduction rules that fired
    estimates: dict[str, float] = field(default_factory=dict)  # level -> estimated error [m]
    reason: str = ""


def probe_plan(scene):
    """A representative insertion for calibration: mid-limits, left bevel, to full depth."""
    from needle_planner.core.insertion import InsertionPlan

    ins = scene.insertion
    return InsertionPlan(0.5 * (ins.y_min + ins.y_max), 0.5 * (ins.theta_min + ins.theta_max),
                         "left", ins.d_max)


def predicted_tip_deformation(scene, simulator=None) -> float:
    """Tissue displacement [m] a cut-force push causes at a tip in the corridor (measured).

    Uses the balanced model's own compliance at the probe insertion's entry point: the
    displacement under the cut force plus the slip force of the shaft nodes that fit in the
    insertion depth (an upper estimate of what friction adds).
    """
    from needle_planner.core.geometry import direction, ray_polygon_entry
    from needle_planner.core.insertion import NeedleSimulator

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


def choose_level(scene, name: str | None, *, tolerance: float | None = None,
                 simulators: dict | None = None) -> FidelityChoice:
    """Resolve a level name, applying the model-reduction rules and ``auto``.

    Parameters
    ----------
    scene : Scene
        The scene.
    name : str or None
        A name of :data:`LEVEL_NAMES` (None: ``balanced``).
    tolerance : float, optional
        Accuracy asked for [m] (``auto`` and the stiff-tissue rule); default: the scene's
        target tolerance.
    simulators : dict, optional
        Cache ``level name -> simulator`` to reuse (filled in).
    """
    reason = "must be a positive length [m]"
    try:
        tol = scene.tolerances.target if tolerance is None else float(tolerance)
    except (TypeError, ValueError, OverflowError):
        raise InvalidRequestError("tolerance", tolerance, reason) from None
    if not (tol > 0 and math.isfinite(tol)):
        raise InvalidRequestError("tolerance", tolerance, reason)
    key = _level_key(name)
    simulators = {} if simulators is None else simulators
    if key != "auto":
        level = get_level(key)
        if not level.kinematic:
            sim = simulators.get(level.name) or simulator_for(scene, level.name)
            simulators[level.name] = sim
            deformation = predicted_tip_deformation(scene_at_level(scene, level), sim)
            if deformation < STIFF_TISSUE_FRACTION * tol:
                return FidelityChoice(
                    LEVELS["kinematic"], ("kinematic_stiff_tissue",),
                    {"predicted_deformation": deformation},
                    f"predicted tip deformation {deformation:.2e} m is below "
                    f"{STIFF_TISSUE_FRACTION:g} x tolerance {tol:.2e} m")
        return FidelityChoice(level, (), {}, "requested")
    return choose_auto(scene, tol, simulators)


def choose_auto(scene, tolerance: float, simulators: dict | None = None) -> FidelityChoice:
    """The cheapest level whose estimated tip error on the probe insertion is below tolerance.

    The error of level k is estimated as the distance between its tip and level k+1's (for
    a convergent discretization, the finer level is closer to the limit); ``reference`` is
    the last resort and carries no estimate.
    """
    simulators = {} if simulators is None else simulators
    plan = probe_plan(scene)
    estimates: dict[str, float] = {}
    previous = None
    order = LEVEL_ORDER
    tips = {}
    for name in order:
        sim = simulators.get(name) or simulator_for(scene, name)
        simulators[name] = sim
        res = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
        tips[name] = np.asarray(res.path[-1])
        if previous is not None:
            err = float(np.hypot(*(tips[previous] - tips[name])))
            estimates[previous] = err
            if err <= AUTO_SAFETY * tolerance:
                reason = f"estimated error {err:.2e} m <= {AUTO_SAFETY} x {tolerance:.2e} m"
                return FidelityChoice(LEVELS[previous], (), estimates, reason)
        previous = name
    return FidelityChoice(LEVELS["reference"], (), estimates,
                          "no cheaper level met the tolerance")


def simulator_for(scene, level: str | FidelityLevel | None = None, *, integrator=None,
                  mesh=None):
    """A path simulator for the scene at ``level``.

    Returns a :class:`~.kinematic.KinematicSimulator` for ``kinematic``, else a
    :class:`~.insertion.NeedleSimulator` on the level's mesh. ``integrator`` overrides the
    level's.
    """
    level = get_level(level) if not isinstance(level, FidelityLevel) else level
    if level.kinematic:
        from needle_planner.core.kinematic import KinematicSimulator

        return KinematicSimulator.from_scene(scene)
    from needle_planner.core.insertion import NeedleSimulator

    scaled = scene_at_level(scene, level)
    return NeedleSimulator.from_scene(scaled, integrator=integrator, mesh=mesh)
