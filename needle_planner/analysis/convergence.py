"""The convergence study of the fidelity levels: measured, not assumed (issue 12).

Everything here measures; nothing prints. For a scene and a few fixed plans,
:func:`study_scene` simulates every tissue level of :mod:`needle_planner.core.fidelity`
(``fast``, ``balanced``, ``accurate``, ``reference``) and one refinement beyond ``reference``
that no level produces (:func:`refined_level`: mesh areas / 4, cut step / 2, time step / 2,
through :func:`fidelity.scene_at_level`), and derives, with the one Richardson implementation
(:mod:`needle_planner.core.richardson`):

- the successive-level differences of the tip and of the path (sampled at equal insertion
  depth) and whether they shrink monotonically;
- the observed order of convergence of every three successive levels;
- the Richardson-extrapolated limit of the tip from the three finest discretizations
  (``accurate``, ``reference``, refined; the refined tip itself when the order there is not
  trusted, see :mod:`~needle_planner.core.richardson`);
- each level's measured error against the refined check and against the extrapolated limit,
  and its a-posteriori estimate from the levels up to it (:func:`level_estimates`).

:func:`sensitivities` measures the separate effects the issue's Done-when lists, at
``reference`` on the scene's default (probe) plan: halving the time step, halving the cut
step, a ¼-area graded corridor around the plans' kinematic paths
(:func:`needle_planner.core.mesh.path_corridor`), and the insertion speed (quasi-static, the
frame advance kept). :func:`write_csv`, :func:`to_json_dict` and :func:`plot_study` keep the
results.

Distances are in the material frame [m]; times are wall-clock seconds.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
import logging
import math
import os
import pathlib
import platform
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from needle_planner.core import fidelity, render, richardson
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.mesh import build_mesh, path_corridor
from needle_planner.core.paths import InsertionPlan, InsertionStatus
from needle_planner.core.plan_corridor import PlanCorridorSimulator, plan_corridor_half_width
from needle_planner.core.scene import with_mesh, with_needle

logger = logging.getLogger(__name__)

#: tissue levels of the study, coarsest first (kinematic is a different model, not a level
#: of the discretization sequence)
STUDY_LEVELS: tuple[str, ...] = ("fast", "balanced", "accurate", "reference")
#: name of the refinement beyond ``reference``
REFINED = "refined"
#: refinement ratio between successive study levels (every parameter halved)
RATIO = richardson.DEFAULT_RATIO
#: stations along the insertion depth at which paths are compared
PATH_STATIONS = 41
#: insertion speeds [m/s] of the speed sensitivity (the issue's 0.5-5 mm/s)
SPEEDS_M_S: tuple[float, ...] = (0.5e-3, 1.0e-3, 5.0e-3)
#: half-width [m] of the ¼-area corridor around the kinematic paths, beyond the largest
#: measured deflection (tissue deformation moves the path off the kinematic arc)
CORRIDOR_MARGIN_M = 2.0e-3
#: the accuracy the issue asks of ``reference`` against the refined check [m] (eps_t / 10)
REFERENCE_GOAL_M = 1.0e-4


def refined_level() -> fidelity.FidelityLevel:
    """``reference`` with every discretization parameter refined once more (not a named level).

    :func:`needle_planner.core.fidelity.refined_level` (mesh areas / 4, element size / 2, cut
    step / 2, time step / 2, ``reference``'s element order; the physics is the scene's, as at
    every level), named :data:`REFINED` in the study's tables.
    """
    return dataclasses.replace(fidelity.refined_level(1), name=REFINED)


def machine_info() -> dict:
    """Date (UTC), host CPU count usable by this process, CPU model, Python and numpy."""
    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        nproc = os.cpu_count() or 0
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "nproc": nproc,
        "cpu": model,
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def representative_plans(scene) -> tuple:
    """The probe insertion and two others spanning the limits (both bevels, 80 % depth).

    Returns a tuple of :class:`~.insertion.InsertionPlan`.
    """
    ins = scene.insertion
    probe = fidelity.probe_plan(scene)

    def at(fy: float, ft: float, bevel: str) -> InsertionPlan:
        return InsertionPlan(ins.y_min + fy * (ins.y_max - ins.y_min),
                             ins.theta_min + ft * (ins.theta_max - ins.theta_min),
                             bevel, 0.8 * ins.d_max)

    return (probe, at(0.25, 0.25, "right"), at(0.75, 0.75, "left"))


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LevelRun:
    """One plan simulated at one discretization.

    Attributes
    ----------
    level : str
    nodes : int
        Mesh nodes of the level's model.
    time_s : float
        Wall time of the simulation [s] (the simulator built once per level, not counted).
    status : str
        Insertion status.
    tip : numpy.ndarray
        ``(2,)`` final tip [m].
    path : numpy.ndarray
        ``(PATH_STATIONS, 2)`` tip path at equal insertion depths [m].
    """

    level: str
    nodes: int
    time_s: float
    status: str
    tip: np.ndarray
    path: np.ndarray


@dataclass(frozen=True)
class PlanConvergence:
    """The convergence of one plan on one scene over the study levels.

    Attributes
    ----------
    scene : str
    plan : tuple
        ``(y0, theta, bevel, d)``.
    runs : tuple of LevelRun
        Coarsest first; the last is the refined check.
    tip_differences_m : tuple of float
        ``|tip_{k+1} − tip_k|`` of successive runs [m].
    path_differences_m : tuple of float
        Largest distance at equal depth between successive paths [m].
    tip_orders : tuple of float
        Observed order of every three successive runs (tips; ``nan`` when untrusted).
    path_orders : tuple of float
        The same for the paths.
    limit_tip : numpy.ndarray
        Richardson-extrapolated tip [m] from the three finest runs.
    limit_order : float
        The order used for it (``nan``: untrusted, the refined tip is the limit).
    error_vs_refined_m : tuple of float
        Tip distance of each run to the refined check [m] (0 for the check itself).
    error_vs_limit_m : tuple of float
        Tip distance of each run to the extrapolated limit [m].
    estimate_m : tuple of float
        A-posteriori tip-error estimate of each run from the runs up to it
        (:func:`level_estimates`; ``nan`` for the coarsest).
    bound_m : tuple of float
        The verification's estimate of each run from the two runs before it
        (:func:`needle_planner.core.fidelity.error_bound`, the estimate every verified plan
        reports; ``nan`` for the two coarsest).
    """

    scene: str
    plan: tuple
    runs: tuple[LevelRun, ...]
    tip_differences_m: tuple[float, ...]
    path_differences_m: tuple[float, ...]
    tip_orders: tuple[float, ...]
    path_orders: tuple[float, ...]
    limit_tip: np.ndarray
    limit_order: float
    error_vs_refined_m: tuple[float, ...]
    error_vs_limit_m: tuple[float, ...]
    estimate_m: tuple[float, ...]
    bound_m: tuple[float, ...]

    @property
    def levels(self) -> tuple[str, ...]:
        """Names of the runs, coarsest first."""
        return tuple(r.level for r in self.runs)

    @property
    def monotone(self) -> bool:
        """True if the successive tip differences shrink strictly, coarsest to finest."""
        d = self.tip_differences_m
        return all(b < a for a, b in zip(d, d[1:]))

    @property
    def reference_error_m(self) -> float:
        """Tip distance to the refined check [m] of the run before it (``reference``)."""
        return self.error_vs_refined_m[-2]


@dataclass(frozen=True)
class Sensitivity:
    """The tip shift of one change at ``reference`` on the default plan.

    Attributes
    ----------
    scene : str
    change : str
        What was changed (``time_step/2``, ``cut_step/2``, ``corridor_area/4``,
        ``speed=<v> m/s``).
    tip_shift_m : float
        Distance between the changed and the unchanged tip [m].
    path_shift_m : float
        Largest distance at equal depth [m].
    status : str
        Insertion status of the changed run.
    time_s : float
        Wall time of the changed run [s].
    note : str
        Details (sizes, how the change was made).
    """

    scene: str
    change: str
    tip_shift_m: float
    path_shift_m: float
    status: str
    time_s: float
    note: str = ""


@dataclass(frozen=True)
class ConvergenceStudy:
    """Plans and sensitivities of one or more scenes, with the machine and the settings."""

    plans: tuple[PlanConvergence, ...]
    sensitivities: tuple[Sensitivity, ...] = ()
    machine: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------------------------
def _plan_tuple(plan: InsertionPlan) -> tuple:
    return (float(plan.y0), float(plan.theta), str(plan.bevel), float(plan.d))


def resample_path(path: np.ndarray, s: np.ndarray, depth: float,
                  stations: int = PATH_STATIONS, reached: float | None = None) -> np.ndarray:
    """The path at ``stations`` equal insertion depths from 0 to ``depth`` [m].

    ``reached`` is the insertion depth the run got to [m] (default: its last point's
    ``s``, which for a completed tissue run is ``depth``: its path ends at the continuous
    cut's tip, ``paths.continuous_cut_path``). Stations more than half a station spacing
    beyond it (a run that stopped early) are ``nan``, so a comparison with it is ``nan``
    rather than a small number.
    """
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    s = np.asarray(s, dtype=float).reshape(-1)
    grid = np.linspace(0.0, float(depth), int(stations))
    out = np.column_stack([np.interp(grid, s, path[:, k]) for k in range(2)])
    spacing = float(depth) / max(int(stations) - 1, 1)
    end = float(s[-1]) if reached is None else float(reached)
    out[grid > end + 0.5 * spacing] = np.nan
    return out


def reached_depth(result, depth: float) -> float:
    """Insertion depth [m] a run to ``depth`` got to: ``depth`` when it completed."""
    if str(result.status) == InsertionStatus.COMPLETED:
        return float(depth)
    return float(np.asarray(result.s, dtype=float).reshape(-1)[-1])


def _run(sim, level: str, plan: InsertionPlan, stations: int) -> LevelRun:
    t0 = time.perf_counter()
    res = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
    dt = time.perf_counter() - t0
    path = np.asarray(res.path, dtype=float).reshape(-1, 2)
    model = getattr(sim, "model", None)
    nodes = int(model.mesh.n_nodes) if model is not None else 0
    return LevelRun(level, nodes, dt, str(res.status), path[-1].copy(),
                    resample_path(path, res.s, plan.depth, stations,
                                  reached_depth(res, plan.depth)))


def level_estimates(tips: Sequence[np.ndarray], ratio: float = RATIO) -> tuple[float, ...]:
    """A-posteriori tip-error estimate of each run from the runs up to it.

    Run ``k ≥ 2``: :func:`richardson.error_estimate` of the last two with the observed order
    of the last three (the documented fallback, the last change, when that order is not
    trusted); run 1: the last change (no order yet); run 0: ``nan`` (nothing to compare).
    """
    out = [math.nan]
    for k in range(1, len(tips)):
        order = (richardson.observed_order(tips[k - 2], tips[k - 1], tips[k], ratio)
                 if k >= 2 else math.nan)
        out.append(richardson.error_estimate(tips[k - 1], tips[k], order, ratio))
    return tuple(out)


def analyse(scene_name: str, plan: InsertionPlan, runs: Sequence[LevelRun],
            ratio: float = RATIO) -> PlanConvergence:
    """The convergence figures of one plan's runs (coarsest first, the refined check last)."""
    runs = tuple(runs)
    if len(runs) < 3:
        raise InvalidRequestError("runs", len(runs), "need at least three discretizations")
    tips = [r.tip for r in runs]
    paths = [r.path for r in runs]
    tip_d = tuple(richardson.distance(b, a) for a, b in zip(tips, tips[1:]))
    path_d = tuple(richardson.distance(b, a) for a, b in zip(paths, paths[1:]))
    tip_p = tuple(richardson.observed_order(*tips[k:k + 3], ratio)
                  for k in range(len(tips) - 2))
    path_p = tuple(richardson.observed_order(*paths[k:k + 3], ratio)
                   for k in range(len(paths) - 2))
    est = richardson.richardson(*tips[-3:], ratio)
    limit = np.asarray(est.limit, dtype=float)
    return PlanConvergence(
        scene=scene_name, plan=_plan_tuple(plan), runs=runs, tip_differences_m=tip_d,
        path_differences_m=path_d, tip_orders=tip_p, path_orders=path_p, limit_tip=limit,
        limit_order=est.order if est.trusted else math.nan,
        error_vs_refined_m=tuple(richardson.distance(t, tips[-1]) for t in tips),
        error_vs_limit_m=tuple(richardson.distance(t, limit) for t in tips),
        estimate_m=level_estimates(tips, ratio),
        bound_m=(math.nan, math.nan) + tuple(fidelity.error_bound(tips[k - 2:k + 1])[0]
                                             for k in range(2, len(tips))))


def study_levels() -> tuple[fidelity.FidelityLevel, ...]:
    """The study's discretizations, coarsest first: :data:`STUDY_LEVELS` and the refined."""
    return tuple(fidelity.get_level(n) for n in STUDY_LEVELS) + (refined_level(),)


def study_scene(scene, plans: Sequence[InsertionPlan] | None = None, *,
                levels: Sequence[fidelity.FidelityLevel] | None = None,
                stations: int = PATH_STATIONS,
                progress: Callable[[str], None] | None = None) -> tuple[PlanConvergence, ...]:
    """Simulate ``plans`` at every study level of ``scene`` and analyse each plan.

    Parameters
    ----------
    scene : Scene
    plans : sequence of InsertionPlan, optional
        Default: :func:`representative_plans` (the probe
        and two plans spanning the limits, both bevels).
    levels : sequence of FidelityLevel, optional
        Discretizations refined by :data:`RATIO` each, coarsest first (default:
        :func:`study_levels`); at least three.
    stations : int
        Depth stations of the path comparison.
    progress : callable, optional
        Called with a short text as each level finishes.
    """
    say = progress or (lambda text: logger.info("%s", text))
    plans = tuple(representative_plans(scene) if plans is None else plans)
    if not plans:
        raise InvalidRequestError("plans", plans, "need at least one insertion")
    levels = tuple(study_levels() if levels is None else levels)
    if len(levels) < 3:
        raise InvalidRequestError("levels", len(levels), "need at least three levels")
    runs: list[list[LevelRun]] = [[] for _ in plans]
    for level in levels:
        t0 = time.perf_counter()
        sim = fidelity.level_simulator(scene, level)
        setup = time.perf_counter() - t0
        for i, plan in enumerate(plans):
            runs[i].append(_run(sim, level.name, plan, stations))
        say(f"{scene.name} {level.name}: {runs[0][-1].nodes} nodes, setup {setup:.3g} s, "
            f"runs {sum(r[-1].time_s for r in runs):.3g} s")
        del sim
    return tuple(analyse(scene.name, p, r) for p, r in zip(plans, runs))


def _shift(base: LevelRun, other: LevelRun) -> tuple[float, float]:
    return (richardson.distance(other.tip, base.tip),
            richardson.distance(other.path, base.path))


def corridor_half_width(scene, plans: Sequence[InsertionPlan],
                        reference_runs: Sequence[LevelRun] | None = None) -> float:
    """Half-width [m] of a corridor around the plans' kinematic paths.

    The largest distance of the measured ``reference`` paths from the kinematic ones (the
    deflection the tissue causes; 0 when not given) plus :data:`CORRIDOR_MARGIN_M` and twice
    the needle's contact radius.
    """
    kin = KinematicSimulator.from_scene(scene)
    deflection = 0.0
    if reference_runs is not None:
        for plan, run in zip(plans, reference_runs):
            res = kin.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
            kp = resample_path(res.path, res.s, plan.depth, run.path.shape[0])
            d = richardson.distance(kp, run.path)
            if math.isfinite(d):
                deflection = max(deflection, d)
    return plan_corridor_half_width(scene.needle.contact_radius,
                                    margin=deflection + CORRIDOR_MARGIN_M)


def quarter_area_corridor_mesh(scene, plans: Sequence[InsertionPlan], half_width: float,
                               level: str | fidelity.FidelityLevel = "reference",
                               simulator=None):
    """The level's mesh with a graded corridor at ¼ of its finest area around the plans.

    Triangle meshes: the level's scene meshed with an extra graded zone
    (:func:`~needle_planner.core.mesh.path_corridor` of the plans' kinematic paths) whose
    area is ¼ of the level's needle-corridor area (or of its max element area without one);
    for a level with a plan corridor (``simulator``: its
    :class:`~needle_planner.core.plan_corridor.PlanCorridorSimulator`), the first plan's own
    mesh with that zone added. Regular meshes (no zones): the level's mesh at half the
    spacing (¼ area everywhere). Returns ``(mesh, corridor or None, area of the zone [m²] or
    nan)``.
    """
    scaled = fidelity.scene_at_level(scene, level)
    spec = scaled.mesh
    if spec.kind != "triangle":
        return build_mesh(with_mesh(scaled, spacing=spec.spacing / RATIO)), None, math.nan
    kin = KinematicSimulator.from_scene(scene)
    paths = [kin.simulate_path(p.y0, p.theta, p.bevel, p.depth).path for p in plans]
    corridor = path_corridor(paths, half_width)
    finest = spec.needle_corridor_area or spec.max_element_area
    area = finest / (RATIO * RATIO)
    if isinstance(simulator, PlanCorridorSimulator):
        own = simulator.corridor(plans[0])
        return simulator.plan_mesh(own, extra_zones=((corridor, area),)), corridor, area
    return build_mesh(scaled, zones=[(corridor, area)]), corridor, area


def sensitivities(scene, plan: InsertionPlan | None = None, *,
                  plans_for_corridor: Sequence[InsertionPlan] | None = None,
                  speeds: Sequence[float] = SPEEDS_M_S, stations: int = PATH_STATIONS,
                  progress: Callable[[str], None] | None = None) -> tuple[Sensitivity, ...]:
    """Tip shifts at ``reference`` on ``plan`` (default: the probe) of the separate changes.

    ``time_step/2`` and ``cut_step/2`` (curvature kept) on the plan's reference mesh (its own
    plan corridor on triangle meshes); ``corridor_area/4`` (:func:`quarter_area_corridor_mesh`
    around ``plans_for_corridor``, default: the plan itself); ``speed=v`` for each of
    ``speeds``: the insertion speed set to ``v`` with the time step scaled by ``v0 / v`` so each
    frame advances the needle by the same distance, at ``reference`` (its plan corridor
    around the path at that speed, which moves by millimetres). The quasi-static model then
    changes only through the kinetic friction force
    ``f_k = kinetic_friction * insertion_speed`` (Coulomb-type, rate-independent at fixed
    ``f_k``; ``docs/needle_model.md``): the rows measure how much a scene written with a
    speed-proportional ``f_k`` depends on the speed.
    """
    say = progress or (lambda text: logger.info("%s", text))
    plan = fidelity.probe_plan(scene) if plan is None else plan
    corridor_plans = tuple(plans_for_corridor or (plan,))
    ref = fidelity.get_level("reference")
    base_sim = fidelity.level_simulator(scene, ref)
    base = _run(base_sim, "reference", plan, stations)
    mesh = base_sim.for_plan(plan).mesh  # the plan's own at a level with a plan corridor
    scaled = fidelity.scene_at_level(scene, ref)
    needle = scaled.needle
    out: list[Sensitivity] = []

    def record(change: str, sim, note: str) -> None:
        run = _run(sim, change, plan, stations)
        tip, path = _shift(base, run)
        out.append(Sensitivity(scene.name, change, tip, path, run.status, run.time_s, note))
        say(f"{scene.name} {change}: tip shift {tip:.3g} m ({run.time_s:.3g} s)")

    # the changed scenes are built from the reference scene and simulated as "balanced"
    # (no further scaling), on the reference mesh where the mesh is unchanged
    half_dt = with_needle(scaled, time_step=needle.time_step / RATIO, curvature=needle.curvature)
    record("time_step/2", fidelity.level_simulator(half_dt, "balanced", mesh=mesh),
           f"time step {needle.time_step:.4g} -> {needle.time_step / RATIO:.4g} s")
    half_cut = with_needle(scaled, cut_step=needle.cut_step / RATIO, curvature=needle.curvature)
    record("cut_step/2", fidelity.level_simulator(half_cut, "balanced", mesh=mesh),
           f"cut step {needle.cut_step:.4g} -> {needle.cut_step / RATIO:.4g} m")
    width = corridor_half_width(scene, (plan,), (base,))
    qmesh, corridor, area = quarter_area_corridor_mesh(scene, corridor_plans, width,
                                                       simulator=base_sim)
    note = (f"{mesh.n_elements} -> {qmesh.n_elements} elements; "
            + (f"graded corridor area {area:.3g} m^2, half-width {width:.3g} m"
               if corridor is not None else "regular mesh: spacing / 2 everywhere"))
    # a model finer than reference in the corridor: it holds a refined check's response store
    check = dataclasses.replace(fidelity.get_level("balanced"),
                                store_bytes=fidelity.CHECK_STORE_BYTES)
    record("corridor_area/4", fidelity.level_simulator(scaled, check, mesh=qmesh), note)
    v0 = needle.insertion_speed
    for v in speeds:
        # the scene at another speed, at reference: a plan corridor follows its own path
        slow = with_needle(scene, insertion_speed=float(v), curvature=scene.needle.curvature,
                           time_step=scene.needle.time_step * v0 / float(v))
        record(f"speed={v:g} m/s", fidelity.level_simulator(slow, ref),
               f"speed {v0:g} -> {v:g} m/s, time step x {v0 / v:.3g} (same frame advance)")
    return tuple(out)


def run_study(scenes: Sequence[tuple[Any, Sequence[InsertionPlan] | None]], *,
              with_sensitivities: bool = True, stations: int = PATH_STATIONS,
              progress: Callable[[str], None] | None = None) -> ConvergenceStudy:
    """The whole study: :func:`study_scene` (and :func:`sensitivities`) of every scene.

    ``scenes`` holds ``(scene, plans or None)`` pairs (None: the representative plans).
    """
    plans_out: list[PlanConvergence] = []
    sens: list[Sensitivity] = []
    for scene, plans in scenes:
        plans_out.extend(study_scene(scene, plans, stations=stations, progress=progress))
        if with_sensitivities:
            chosen = tuple(plans) if plans else representative_plans(scene)
            sens.extend(sensitivities(scene, chosen[0], plans_for_corridor=chosen,
                                      stations=stations, progress=progress))
    settings = {"levels": [lv.name for lv in study_levels()], "ratio": RATIO,
                "stations": stations, "speeds_m_s": list(SPEEDS_M_S),
                "refined": dataclasses.asdict(refined_level())}
    return ConvergenceStudy(tuple(plans_out), tuple(sens), machine_info(), settings)


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
#: CSV columns of the per-run table
CSV_COLUMNS: tuple[str, ...] = (
    "scene", "plan", "level", "nodes", "time_s", "status", "tip_y_m", "tip_z_m",
    "difference_to_next_m", "order", "error_vs_refined_m", "error_vs_limit_m", "estimate_m",
    "bound_m",
)
#: CSV columns of the sensitivity table
SENSITIVITY_COLUMNS: tuple[str, ...] = (
    "scene", "change", "tip_shift_m", "path_shift_m", "status", "time_s", "note",
)


def _plan_text(plan: tuple) -> str:
    return "{:.6g} {:.6g} {} {:.6g}".format(*plan)


def run_rows(study: ConvergenceStudy) -> list[dict]:
    """The per-run table as dictionaries keyed by :data:`CSV_COLUMNS`.

    ``order`` is the observed order of the triple ending at the run (``nan`` before the
    third run); ``difference_to_next_m`` the tip change to the next finer run.
    """
    rows = []
    for pc in study.plans:
        n = len(pc.runs)
        for k, run in enumerate(pc.runs):
            rows.append({
                "scene": pc.scene, "plan": _plan_text(pc.plan), "level": run.level,
                "nodes": run.nodes, "time_s": run.time_s, "status": run.status,
                "tip_y_m": float(run.tip[0]), "tip_z_m": float(run.tip[1]),
                "difference_to_next_m": pc.tip_differences_m[k] if k < n - 1 else math.nan,
                "order": pc.tip_orders[k - 2] if k >= 2 else math.nan,
                "error_vs_refined_m": pc.error_vs_refined_m[k],
                "error_vs_limit_m": pc.error_vs_limit_m[k], "estimate_m": pc.estimate_m[k],
                "bound_m": pc.bound_m[k],
            })
    return rows


def sensitivity_rows(study: ConvergenceStudy) -> list[dict]:
    """The sensitivity table as dictionaries keyed by :data:`SENSITIVITY_COLUMNS`."""
    return [dataclasses.asdict(s) for s in study.sensitivities]


def write_rows(path, columns, rows) -> pathlib.Path:
    """Write ``rows`` (dicts) as CSV with ``columns``; floats to 6 significant digits.

    A key missing from a row is written empty. Returns the path.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        for row in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v)
                        for k, v in ((k, row.get(k, "")) for k in columns)})
    return path


def write_csv(study: ConvergenceStudy, path, sensitivity_path=None) -> pathlib.Path:
    """Write the per-run table to ``path`` (and the sensitivities to ``sensitivity_path``)."""
    out = write_rows(path, CSV_COLUMNS, run_rows(study))
    if sensitivity_path is not None and study.sensitivities:
        write_rows(sensitivity_path, SENSITIVITY_COLUMNS, sensitivity_rows(study))
    return out


def _json_number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def to_json_dict(study: ConvergenceStudy) -> dict:
    """The study as a JSON-ready dictionary (non-finite numbers as ``null``)."""
    plans = []
    for pc in study.plans:
        plans.append({
            "scene": pc.scene, "plan": list(pc.plan), "levels": list(pc.levels),
            "nodes": [r.nodes for r in pc.runs], "statuses": [r.status for r in pc.runs],
            "times_s": [r.time_s for r in pc.runs],
            "tips_m": [[float(v) for v in r.tip] for r in pc.runs],
            "tip_differences_m": [_json_number(x) for x in pc.tip_differences_m],
            "path_differences_m": [_json_number(x) for x in pc.path_differences_m],
            "tip_orders": [_json_number(x) for x in pc.tip_orders],
            "path_orders": [_json_number(x) for x in pc.path_orders],
            "limit_tip_m": [float(v) for v in pc.limit_tip],
            "limit_order": _json_number(pc.limit_order),
            "error_vs_refined_m": [_json_number(x) for x in pc.error_vs_refined_m],
            "error_vs_limit_m": [_json_number(x) for x in pc.error_vs_limit_m],
            "estimate_m": [_json_number(x) for x in pc.estimate_m],
            "bound_m": [_json_number(x) for x in pc.bound_m],
            "monotone": pc.monotone,
            "reference_within_goal": bool(pc.reference_error_m < REFERENCE_GOAL_M),
        })
    sens = [{k: (_json_number(v) if isinstance(v, float) else v) for k, v in row.items()}
            for row in sensitivity_rows(study)]
    return {"plans": plans, "sensitivities": sens, "machine": study.machine,
            "settings": study.settings}


def write_json(study: ConvergenceStudy, path) -> pathlib.Path:
    """Write :func:`to_json_dict` to ``path``."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(to_json_dict(study), indent=1) + "\n", encoding="utf-8")
    return path


def plot_study(study: ConvergenceStudy, path) -> pathlib.Path:
    """Per plan: successive tip differences, error vs refined, vs limit and the estimate.

    Log scale on the error axis; the levels on the horizontal axis, coarsest left.
    """
    fig, ax = render.new_figure(width=9.0, height=5.0)
    for i, pc in enumerate(study.plans):
        color = f"C{i % 10}"
        x = np.arange(len(pc.runs))
        label = f"{pc.scene} {pc.plan[2]} y0={pc.plan[0]:.3g}"
        ev = np.array(pc.error_vs_limit_m)
        ax.semilogy(x, np.where(ev > 0, ev, np.nan), "-o", color=color, label=label)
        est = np.array(pc.estimate_m)
        ax.semilogy(x, np.where(est > 0, est, np.nan), ":", color=color)
    ax.axhline(REFERENCE_GOAL_M, ls="--", color="k", lw=1)
    names = list(study.plans[0].levels) if study.plans else []
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names)
    ax.set_ylabel("tip error vs extrapolated limit [m] (dotted: estimate)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6)
    mach = study.machine
    ax.set_title(f"convergence of the tip ({mach.get('date', '')})", fontsize=9)
    return pathlib.Path(render.save_figure(fig, path))
