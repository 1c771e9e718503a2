"""The speed/accuracy trade-off of the fidelity levels and of the model-reduction rules, measured.

Everything here measures; nothing prints. :func:`measure_levels` runs every fidelity level of
:mod:`needle_planner.core.fidelity` on a scene: simulation time of the probe insertion and of a few
representative plans (median of repeats), planning time of the default planner at that level
(bounded by a per-level budget, the status says when it ran out), the path error against the
``reference`` level (largest distance at equal insertion depth ``s`` and final tip distance),
the tip error of that level's plan re-simulated at ``reference``, and memory (tracemalloc peak
and the model's matrix bytes). :func:`measure_rules` measures each model-reduction rule for
time saved and error added against the model without the rule. :func:`write_csv` and
:func:`plot_front` keep the results.

Errors are distances in the material frame [m]; times are wall-clock seconds on the machine
described by :func:`machine_info`.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import pathlib
import statistics
import time
import tracemalloc
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import shapely
from shapely.geometry import LineString, Polygon

from needle_planner.analysis.convergence import (
    level_estimates,
    machine_info,
    reached_depth,
    refined_level,
    representative_plans,
    resample_path,
    write_rows,
)
from needle_planner.core import fidelity, render, richardson
from needle_planner.core.elements import LOCKING_POISSON_RATIO, MODERATE_POISSON_RULE
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.fem import TissueModel, assemble_matrix, element_stiffness
from needle_planner.core.geometry import direction
from needle_planner.core.insertion import scene_element_rules
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.mesh import build_mesh
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import scene_from_dict, scene_to_dict, with_mesh, with_needle

logger = logging.getLogger(__name__)

#: a level whose first simulation takes longer than this [s] is not repeated (one sample)
REPEAT_TIME_CAP_S = 10.0
#: the tracemalloc pass simulates the probe only for levels faster than this [s]; slower
#: levels record the peak of building the simulator only (``memory_scope = "build"``)
MEMORY_SIM_CAP_S = 15.0
#: default planning budget per level [s] (the verification simulation runs after it)
PLAN_BUDGET_S = 60.0
#: stiffness factor cap of the stiff-tissue rule's measurement
STIFF_FACTOR_MAX = 1.0e6
#: half side [m] of the far decoy obstacle of the no-obstacle rule, as a fraction of the scene
DECOY_FRACTION = 0.01


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LevelMeasurement:
    """What one fidelity level costs and how far it is from ``reference``.

    Attributes
    ----------
    level : str
    nodes, elements, free_dofs : int
        Size of the level's model (0 for ``kinematic``).
    setup_time_s : float
        Building the simulator (mesh, model, integrator) [s].
    first_sim_s : float
        First (cold) probe simulation [s], including the integrator responses it computes.
    sim_time_s : float
        Median probe simulation time over ``repeats`` [s].
    plans_time_s : float
        Median over repeats of the total time of the representative plans [s].
    repeats : int
        Samples behind the medians (1 when the first run exceeded :data:`REPEAT_TIME_CAP_S`).
    path_error_m : float
        Largest distance [m] at equal insertion depth between this level's path and the
        reference path, over the probe and representative plans (0 for ``reference``).
    tip_error_m : float
        Largest final tip distance [m] to the reference over those plans.
    statuses : tuple of str
        Insertion status of each of those simulations.
    plan_status : str
        Planner status name ("" when planning was not run).
    plan_time_s : float
        Planning wall time [s] (nan when not run).
    plan_budget_s : float
        Budget given to the planner [s].
    plan_simulations : int
    plan : tuple or None
        ``(y0, theta, bevel, d)`` of the plan.
    plan_tip_error_m : float
        The plan's tip error [m] as verified at this level.
    plan_tip_error_reference_m : float
        The plan's tip error [m] when re-simulated at ``reference``.
    tracemalloc_peak_bytes : int
    memory_scope : str
        ``"build+probe"`` or ``"build"`` (what the tracemalloc peak covers).
    matrix_bytes : int
        Bytes of the model's sparse stiffness matrices and mass vector.
    response_cache_bytes : int
        Bytes of the cached integrator responses after the measured simulations.
    tip_error_limit_m : float
        Largest tip distance [m] to the Richardson-extrapolated limit of each plan (from
        ``accurate``, ``reference`` and the refined check beyond it; nan when not measured).
    path_error_limit_m : float
        Largest distance [m] at equal depth to the extrapolated limit path.
    tip_error_refined_m : float
        Largest tip distance [m] to the refined check (one refinement beyond ``reference``).
    tip_estimate_m : float
        The level's a-posteriori tip-error estimate [m], largest over the plans (see
        :func:`measure_levels`).
    estimate_source : str
        Which estimate: ``"fidelity.estimate_tip_error"`` or ``"successive levels"``.
    """

    level: str
    nodes: int
    elements: int
    free_dofs: int
    setup_time_s: float
    first_sim_s: float
    sim_time_s: float
    plans_time_s: float
    repeats: int
    path_error_m: float
    tip_error_m: float
    statuses: tuple[str, ...]
    plan_status: str = ""
    plan_time_s: float = math.nan
    plan_budget_s: float = math.nan
    plan_simulations: int = 0
    plan: tuple | None = None
    plan_tip_error_m: float = math.nan
    plan_tip_error_reference_m: float = math.nan
    tracemalloc_peak_bytes: int = 0
    memory_scope: str = ""
    matrix_bytes: int = 0
    response_cache_bytes: int = 0
    tip_error_limit_m: float = math.nan
    path_error_limit_m: float = math.nan
    tip_error_refined_m: float = math.nan
    tip_estimate_m: float = math.nan
    estimate_source: str = ""


@dataclass(frozen=True)
class RuleMeasurement:
    """Time saved and error added by one model-reduction rule.

    ``time_with_s`` is the cost with the rule, ``time_without_s`` without it (the model the
    rule avoids); ``error_added_m`` the largest path (or displacement) difference [m] the rule
    causes. ``applies`` says whether the rule fires on the scene as written; when it does not,
    the measurement is made on the stated variant of the scene (``note``).
    """

    rule: str
    applies: bool
    measured: bool
    time_with_s: float
    time_without_s: float
    error_added_m: float
    what: str
    note: str = ""

    @property
    def time_saved_s(self) -> float:
        """``time_without_s - time_with_s`` [s]."""
        return self.time_without_s - self.time_with_s

    @property
    def speedup(self) -> float:
        """``time_without_s / time_with_s``."""
        if not (self.time_with_s > 0):
            return math.nan
        return self.time_without_s / self.time_with_s


@dataclass(frozen=True)
class TradeoffReport:
    """Levels and rules measured on one scene, with the machine and date."""

    scene: str
    levels: tuple[LevelMeasurement, ...]
    rules: tuple[RuleMeasurement, ...] = ()
    machine: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)

    def level(self, name: str) -> LevelMeasurement:
        """The measurement of level ``name``."""
        for m in self.levels:
            if m.level == name:
                return m
        raise KeyError(name)


# --------------------------------------------------------------------------------------------
# small pieces
# --------------------------------------------------------------------------------------------
def _arrays(result) -> tuple[np.ndarray, np.ndarray]:
    path = np.asarray(result.path, dtype=float).reshape(-1, 2)
    s = np.asarray(result.s, dtype=float).reshape(-1)
    return path, s


def path_distance(path_a: np.ndarray, s_a: np.ndarray, path_b: np.ndarray,
                  s_b: np.ndarray) -> tuple[float, float]:
    """(largest distance at equal depth, final tip distance) between two paths [m].

    Both paths are interpolated linearly in their depth ``s`` on the union of their samples
    within the common depth range; the tip distance compares the last points (so a path that
    stopped early shows a large tip distance).
    """
    path_a, path_b = np.asarray(path_a, float), np.asarray(path_b, float)
    s_a, s_b = np.asarray(s_a, float), np.asarray(s_b, float)
    if len(path_a) == 0 or len(path_b) == 0:
        return math.inf, math.inf
    tip = float(np.hypot(*(path_a[-1] - path_b[-1])))
    hi = min(s_a[-1], s_b[-1])
    grid = np.union1d(s_a[s_a <= hi], s_b[s_b <= hi])
    if grid.size == 0:
        return tip, tip
    pa = np.column_stack([np.interp(grid, s_a, path_a[:, k]) for k in range(2)])
    pb = np.column_stack([np.interp(grid, s_b, path_b[:, k]) for k in range(2)])
    return max(float(np.hypot(*(pa - pb).T).max()), 0.0), tip


def path_shape_distance(path_a: np.ndarray, path_b: np.ndarray) -> float:
    """Larger of the paths' Hausdorff distance and their tip distance [m].

    For a model whose points carry another depth than the tissue simulation's: the kinematic
    model's ``s`` is where its needle tip is, the tissue simulation's is the depth of the cut
    that made the channel point, up to a cut step before the needle gets there (in stiff
    tissue exactly one cut step), so :func:`path_distance` at equal depth would report the
    cut step, not the models' difference.
    """
    a, b = np.asarray(path_a, float).reshape(-1, 2), np.asarray(path_b, float).reshape(-1, 2)
    tip = float(np.hypot(*(a[-1] - b[-1])))
    if len(a) < 2 or len(b) < 2:
        return tip
    return max(float(LineString(a).hausdorff_distance(LineString(b))), tip)


def _time_runs(fn: Callable[[], Any], repeats: int, cap_s: float) -> tuple[float, float, int, Any]:
    """(first time, median time, samples, last result) of calling ``fn`` up to ``repeats``."""
    times = []
    result = None
    for k in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
        if k == 0 and times[0] > cap_s:
            break
    return times[0], float(statistics.median(times)), len(times), result


def matrix_bytes(sim) -> int:
    """Bytes of a simulator model's sparse matrices (``K``, ``K_ff``) and mass (0 if none)."""
    model = getattr(sim, "model", None)
    if model is None:
        return 0
    total = int(np.asarray(model.mass).nbytes)
    for name in ("K", "K_ff"):
        mat = getattr(model, name, None)
        if mat is not None:
            total += int(mat.data.nbytes + mat.indices.nbytes + mat.indptr.nbytes)
    return total


def response_cache_bytes(sim) -> int:
    """Bytes a :class:`~.insertion.NeedleSimulator` holds in cached tissue responses.

    0 for a simulator without them (the kinematic model).
    """
    fn = getattr(sim, "response_store_bytes", None)
    return int(fn()) if fn is not None else 0


def _model_size(sim) -> tuple[int, int, int]:
    model = getattr(sim, "model", None)
    if model is None:
        return 0, 0, 0
    return int(model.mesh.n_nodes), int(model.mesh.n_elements), int(model.free_dofs.size)


def _simulate(sim, plan):
    """One simulation of ``plan`` from the entry.

    The simulator's kept run states are forgotten first (``NeedleSimulator.forget_runs``):
    a repeat of the same plan would otherwise resume at its last frame (session 19) and time
    one frame; the model, its columns and its checked fields stay (a warm run).
    """
    forget = getattr(sim, "forget_runs", None)
    if forget is not None:
        forget()
    return sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)


def _plan_tuple(plan) -> tuple | None:
    if plan is None:
        return None
    return (float(plan.y0), float(plan.theta), str(plan.bevel), float(plan.d))


def tip_error_of(sim, plan: tuple, target: np.ndarray) -> float:
    """Distance [m] from the tip of ``plan = (y0, theta, bevel, d)`` to ``target``.

    The plan is simulated by ``sim``.
    """
    res = sim.simulate_path(*plan)
    path, _ = _arrays(res)
    return float(np.hypot(*(path[-1] - np.asarray(target, float))))


# --------------------------------------------------------------------------------------------
# the levels
# --------------------------------------------------------------------------------------------
def _memory_pass(scene, name: str, probe, simulate_probe: bool) -> int:
    """Peak traced memory [bytes] of building the level's simulator (and running the probe)."""
    was = tracemalloc.is_tracing()
    if not was:
        tracemalloc.start()
    tracemalloc.reset_peak()
    base, _ = tracemalloc.get_traced_memory()
    sim = fidelity.level_simulator(scene, name)
    if simulate_probe:
        _simulate(sim, probe)
    _, peak = tracemalloc.get_traced_memory()
    if not was:
        tracemalloc.stop()
    return int(max(peak - base, 0))


def measure_levels(
    scene,
    levels: Sequence[str] = fidelity.LEVEL_ORDER,
    *,
    repeats: int = 3,
    plan: bool = True,
    plan_budget_s: float | dict = PLAN_BUDGET_S,
    memory: bool = True,
    repeat_cap_s: float = REPEAT_TIME_CAP_S,
    memory_cap_s: float = MEMORY_SIM_CAP_S,
    progress: Callable[[str], None] | None = None,
    plans: Sequence | None = None,
    refined: bool = True,
) -> tuple[LevelMeasurement, ...]:
    """Measure every level of ``levels`` on ``scene`` (``reference`` is always simulated).

    With ``refined`` (default), every level is also measured against the truth estimate: the
    plans are simulated at ``accurate``, ``reference`` and one refinement beyond it
    (:func:`~needle_planner.analysis.convergence.refined_level`), and each level's tip and
    path are compared with the Richardson-extrapolated limit of each plan
    (:mod:`needle_planner.core.richardson`; the refined run itself when no order is
    observed) and with the refined check; each level's error estimate is reported beside:
    ``fidelity.estimate_tip_error`` when the fidelity module provides it, else the
    successive-level estimate of :func:`~needle_planner.analysis.convergence.level_estimates`
    from the tissue levels up to it.

    Parameters
    ----------
    scene : Scene
    levels : sequence of str
        Names of :data:`fidelity.LEVEL_ORDER` (``auto`` is not a level to measure).
    repeats : int
        Samples of each timed simulation (median reported).
    plan : bool
        Run the default planner at each level (bounded by ``plan_budget_s``) and re-simulate
        its plan at ``reference``.
    plan_budget_s : float or dict
        Planning budget [s] per level (a dict maps level names to budgets).
    memory : bool
        Run the tracemalloc pass.
    progress : callable, optional
        Called with a short text as each piece finishes (the CLI logs it).
    plans : sequence of InsertionPlan, optional
        Insertions compared with reference, the first being the timed probe (default:
        :func:`representative_plans`).
    refined : bool
        Measure against the extrapolated limit (simulates the refined check: expensive).
    """
    names = [str(n).strip().lower() for n in levels]
    for n in names:
        if n not in fidelity.LEVEL_ORDER:
            raise InvalidRequestError("levels", n, f"must be among {fidelity.LEVEL_ORDER}")
    if int(repeats) < 1:
        raise InvalidRequestError("repeats", repeats, "must be >= 1")
    say = progress or (lambda text: logger.info("%s", text))
    order = [n for n in fidelity.LEVEL_ORDER if n in names or n == "reference"]
    plans = tuple(representative_plans(scene) if plans is None else plans)
    if not plans:
        raise InvalidRequestError("plans", plans, "need at least one insertion")
    probe = plans[0]
    seed = KinematicSimulator.from_scene(scene)
    sims: dict[str, Any] = {}
    raw: dict[str, dict] = {}
    # reference first: every other level is compared with its paths
    for name in ["reference"] + [n for n in order if n != "reference"]:
        t0 = time.perf_counter()
        sim = fidelity.level_simulator(scene, name)
        setup = time.perf_counter() - t0
        sims[name] = sim
        # each sample runs the probe (first) and the other plans, timing each; a level whose
        # first probe exceeds the cap gets one sample
        probe_times: list[float] = []
        totals: list[float] = []
        results: list = []
        for k in range(int(repeats)):
            results = []
            t_total = 0.0
            for p in plans:
                t1 = time.perf_counter()
                results.append(_simulate(sim, p))
                dt = time.perf_counter() - t1
                t_total += dt
                if p is probe:
                    probe_times.append(dt)
            totals.append(t_total)
            if k == 0 and probe_times[0] > repeat_cap_s:
                break
        first, med = probe_times[0], float(statistics.median(probe_times))
        plans_med, n_rep = float(statistics.median(totals)), len(totals)
        raw[name] = dict(setup=setup, first=first, sim=med, plans=plans_med, repeats=n_rep,
                         results=results)
        say(f"{name}: setup {setup:.3g} s, probe {med:.3g} s ({n_rep} runs), "
            f"plans {plans_med:.3g} s")

    ref_results = raw["reference"]["results"]
    against = _limit_measures(scene, plans, raw, say) if refined else {}
    target = None if scene.target is None else np.asarray(scene.target, float)
    ref_tip_cache: dict[tuple, float] = {}
    out = []
    for name in order:
        r = raw[name]
        sim = sims[name]
        errs = [path_distance(*_arrays(a), *_arrays(b))
                for a, b in zip(r["results"], ref_results, strict=True)]
        path_err = 0.0 if name == "reference" else max(e[0] for e in errs)
        tip_err = 0.0 if name == "reference" else max(e[1] for e in errs)
        statuses = tuple(str(res.status) for res in r["results"])
        extra: dict[str, Any] = {}
        if plan and target is not None:
            budget = (plan_budget_s.get(name, PLAN_BUDGET_S) if isinstance(plan_budget_s, dict)
                      else float(plan_budget_s))
            planner = ScenePlanner(scene, simulator=sim, seed_simulator=seed)
            problem = planner.problem(max_planning_time=budget)
            t0 = time.perf_counter()
            result = planner.plan(problem)
            plan_time = time.perf_counter() - t0
            ptuple = _plan_tuple(result.plan)
            ref_err = math.nan
            if ptuple is not None:
                if ptuple not in ref_tip_cache:
                    ref_tip_cache[ptuple] = tip_error_of(sims["reference"], ptuple, target)
                ref_err = ref_tip_cache[ptuple]
            extra = dict(plan_status=result.status.name, plan_time_s=plan_time,
                         plan_budget_s=budget, plan_simulations=int(result.simulations),
                         plan=ptuple, plan_tip_error_m=float(result.tip_error),
                         plan_tip_error_reference_m=ref_err)
            say(f"{name}: planning {result.status.name} in {plan_time:.3g} s "
                f"(budget {budget:g} s), tip error {result.tip_error:.3g} m, at reference "
                f"{ref_err:.3g} m")
        if memory:
            full = r["first"] < memory_cap_s
            extra["tracemalloc_peak_bytes"] = _memory_pass(scene, name, probe, full)
            extra["memory_scope"] = "build+probe" if full else "build"
        nodes, elements, free = _model_size(sim)
        out.append(LevelMeasurement(
            level=name, nodes=nodes, elements=elements, free_dofs=free,
            setup_time_s=r["setup"], first_sim_s=r["first"], sim_time_s=r["sim"],
            plans_time_s=r["plans"], repeats=r["repeats"], path_error_m=path_err,
            tip_error_m=tip_err, statuses=statuses, matrix_bytes=matrix_bytes(sim),
            response_cache_bytes=response_cache_bytes(sim), **against.get(name, {}), **extra))
    keep = [m for m in out if m.level in names]
    return tuple(keep)


#: tissue levels whose runs feed the successive-level estimate, coarsest first
_TISSUE_LEVELS = tuple(n for n in fidelity.LEVEL_ORDER if n != "kinematic")


def _limit_measures(scene, plans: Sequence, raw: dict, say: Callable[[str], None]) -> dict:
    """Per level: errors against the extrapolated limit and the refined check, and estimate.

    Simulates the plans at the refined check (and at ``accurate`` when it was not measured).
    """
    depth = [float(p.depth) for p in plans]

    def stations(results) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for res, d in zip(results, depth, strict=True):
            path, s = _arrays(res)
            out.append((path[-1].copy(),
                        resample_path(path, s, d, reached=reached_depth(res, d))))
        return out

    runs = {name: stations(r["results"]) for name, r in raw.items()}
    extra = {}
    for name in ("accurate", REFINED_NAME):
        if name in runs:
            continue
        level = refined_level() if name == REFINED_NAME else fidelity.get_level(name)
        t0 = time.perf_counter()
        sim = fidelity.level_simulator(scene, level)
        extra[name] = [_simulate(sim, p) for p in plans]
        runs[name] = stations(extra[name])
        say(f"{name}: {_model_size(sim)[0]} nodes, plans {time.perf_counter() - t0:.3g} s "
            "(for the extrapolated limit)")
    limits = []
    for i in range(len(plans)):
        tips = [runs[n][i][0] for n in ("accurate", "reference", REFINED_NAME)]
        paths = [runs[n][i][1] for n in ("accurate", "reference", REFINED_NAME)]
        tip_limit = richardson.richardson(*tips).limit
        path_est = richardson.richardson(*paths)
        limits.append((np.asarray(tip_limit), np.asarray(path_est.limit)))
    estimate_fn = getattr(fidelity, "estimate_tip_error", None)
    chain = [n for n in _TISSUE_LEVELS if n in runs]
    successive = {}
    if chain == list(_TISSUE_LEVELS):
        for i in range(len(plans)):
            est = level_estimates([runs[n][i][0] for n in chain] + [runs[REFINED_NAME][i][0]])
            for n, e in zip(chain, est):
                successive.setdefault(n, []).append(e)
    out: dict[str, dict] = {}
    for name in raw:
        if name == "kinematic":
            source, estimates = "", [math.nan]
        elif estimate_fn is not None:
            source, estimates = "fidelity.estimate_tip_error", []
            for plan, res in zip(plans, raw[name]["results"], strict=True):
                try:
                    estimates.append(float(estimate_fn(scene, name, plan, res).tip_error_bound))
                except InvalidRequestError:
                    estimates.append(math.nan)
        else:
            source, estimates = "successive levels", successive.get(name, [math.nan])
        tip_l = [richardson.distance(runs[name][i][0], limits[i][0]) for i in range(len(plans))]
        path_l = [richardson.distance(runs[name][i][1], limits[i][1])
                  for i in range(len(plans))]
        tip_r = [richardson.distance(runs[name][i][0], runs[REFINED_NAME][i][0])
                 for i in range(len(plans))]
        out[name] = dict(tip_error_limit_m=_worst(tip_l), path_error_limit_m=_worst(path_l),
                         tip_error_refined_m=_worst(tip_r), tip_estimate_m=_worst(estimates),
                         estimate_source=source)
    return out


#: name of the refined check in messages
REFINED_NAME = "refined"


def _worst(values: Sequence[float]) -> float:
    """Largest value; a non-finite entry (a run that stopped early) makes it ``inf``."""
    vals = list(values)
    if not vals or all(math.isnan(v) for v in vals):
        return math.nan
    if any(not math.isfinite(v) for v in vals):
        return math.inf
    return float(max(vals))


def non_monotone(levels: Sequence[LevelMeasurement], key: str = "path_error_m") -> list[str]:
    """Where the front is not monotone: a faster level that is not less accurate.

    Levels are compared in the order of :data:`fidelity.LEVEL_ORDER` (cheapest first); for
    each consecutive pair ``(a, b)`` a line is returned when ``a`` is not faster than ``b`` or
    ``a``'s error ``key`` is not larger than ``b``'s.
    """
    ordered = sorted(levels, key=lambda m: fidelity.LEVEL_ORDER.index(m.level))
    notes = []
    for a, b in zip(ordered, ordered[1:]):
        ea, eb = getattr(a, key), getattr(b, key)
        if not a.sim_time_s < b.sim_time_s:
            notes.append(f"{a.level} ({a.sim_time_s:.3g} s) is not faster than {b.level} "
                         f"({b.sim_time_s:.3g} s)")
        if not ea > eb:
            notes.append(f"{a.level} ({key} {ea:.3g}) is not less accurate than {b.level} "
                         f"({eb:.3g})")
    return notes


def pareto_front(levels: Sequence[LevelMeasurement], key: str = "path_error_m") -> list[str]:
    """Names of the levels no other level beats in both probe time and error ``key``."""
    front = []
    for a in levels:
        ea = getattr(a, key)
        dominated = any(
            (b.sim_time_s <= a.sim_time_s and getattr(b, key) <= ea)
            and (b.sim_time_s < a.sim_time_s or getattr(b, key) < ea)
            for b in levels if b is not a)
        if not dominated:
            front.append(a.level)
    return front


# --------------------------------------------------------------------------------------------
# the model-reduction rules
# --------------------------------------------------------------------------------------------
def _scene_dict_variant(scene, edit: Callable[[dict], None]):
    d = scene_to_dict(scene)
    edit(d)
    return scene_from_dict(d, source=f"{scene.name} (tradeoff variant)")


def stiffened(scene, factor: float):
    """The scene with every deformable material's Young's modulus times ``factor``."""
    def edit(d: dict) -> None:
        tissue = d["tissue"]
        tissue["material"]["youngs_modulus"] = tissue["material"]["youngs_modulus"] * factor
        for region in tissue.get("regions") or []:
            if region.get("youngs_modulus") is not None and not region.get("rigid"):
                region["youngs_modulus"] = region["youngs_modulus"] * factor
    return _scene_dict_variant(scene, edit)


def _timed_probe(sim, plan, repeats: int) -> tuple[float, Any]:
    _, med, _, res = _time_runs(lambda: _simulate(sim, plan), repeats, REPEAT_TIME_CAP_S)
    return med, res


def _rule_frictionless(scene, repeats: int) -> RuleMeasurement:
    applies = scene.needle.slip_force == 0 and scene.needle.kinetic_friction == 0
    free = with_needle(scene, slip_force=0.0, kinetic_friction=0.0)
    # without the rule (switched off by its flag): shaft nodes made and driven through the
    # stick/slip state machine, with a slip force too small to matter
    mesh = build_mesh(free)
    plan = fidelity.probe_plan(scene)
    with_rule = fidelity.level_simulator(free, "balanced", mesh=mesh, rules=fidelity.ALL_RULES)
    off = fidelity.ModelRules.without("frictionless_shaft")
    without_rule = fidelity.level_simulator(free, "balanced", mesh=mesh, rules=off)
    t_with, r_with = _timed_probe(with_rule, plan, repeats)
    t_without, r_without = _timed_probe(without_rule, plan, repeats)
    err = max(path_distance(*_arrays(r_with), *_arrays(r_without)))
    fired = "frictionless_shaft" in tuple(r_with.rules)
    return RuleMeasurement(
        "frictionless_shaft", applies, fired, t_with, t_without, err,
        "probe insertion at balanced, zero friction: no shaft nodes vs shaft nodes with "
        "1e-9 N slip force", "" if applies else "scene has friction: measured on the "
        "frictionless variant")


def _rule_stiff(scene, repeats: int, tolerance: float) -> RuleMeasurement:
    sim = fidelity.level_simulator(scene, "balanced")
    deformation = fidelity.predicted_tip_deformation(scene, sim)
    limit = fidelity.STIFF_TISSUE_FRACTION * tolerance
    applies = deformation < limit
    factor = 1.0 if applies else min(STIFF_FACTOR_MAX, 2.0 * deformation / limit)
    stiff = scene if applies else stiffened(scene, factor)
    choice = fidelity.choose_level(stiff, "balanced", tolerance=tolerance)
    fired = "kinematic_stiff_tissue" in choice.rules
    plan = fidelity.probe_plan(scene)
    # the same request with the rule switched off by its flag, and the model it picks
    fem = fidelity.simulator_for(stiff, "balanced", tolerance=tolerance,
                                 rules=fidelity.ModelRules.without("kinematic_stiff_tissue"))
    kin = fidelity.level_simulator(stiff, "kinematic")
    t_without, r_fem = _timed_probe(fem, plan, repeats)
    t_with, r_kin = _timed_probe(kin, plan, repeats)
    err = path_shape_distance(_arrays(r_kin)[0], _arrays(r_fem)[0])
    note = (f"predicted tip deformation {deformation:.2e} m vs limit {limit:.2e} m; "
            + ("fires on the scene" if applies else
               f"measured with every E x {factor:.3g}"
               + ("" if fired else " (the rule still did not fire)")))
    return RuleMeasurement(
        "kinematic_stiff_tissue", applies, fired, t_with, t_without, err,
        "probe insertion: kinematic model vs balanced FEM in the stiff tissue", note)


def _carried_rigid_system(model, mesh, plane: str, thickness: float):
    """Full 2n system: rigid elements assembled, every fixed DOF pinned by an identity row.

    The classical way to carry fixed DOFs, for comparison with removing them.
    """
    rigid = np.flatnonzero(np.asarray(mesh.rigid_elements, bool))
    e_stiff = 1.0e3 * float(np.max(np.asarray(mesh.youngs_modulus)[~mesh.rigid_elements]))
    nodes = np.asarray(mesh.nodes, float)
    elements = np.asarray(mesh.elements, np.int64)
    ke_r = element_stiffness(nodes, elements[rigid], e_stiff, 0.3, plane, thickness)
    k = model.K + assemble_matrix(np.asarray(ke_r), elements[rigid], mesh.n_nodes)
    n2 = model.n_dofs
    keep = np.ones(n2)
    keep[model.fixed_dofs] = 0.0
    mask = scipy.sparse.diags(keep)
    pin = scipy.sparse.diags(1.0 - keep)
    return (mask @ k @ mask + pin).tocsc()


def _rule_rigid(scene, repeats: int) -> RuleMeasurement:


    mesh = build_mesh(scene)
    n_rigid = int(np.count_nonzero(mesh.rigid_elements))
    what = ("factorize the stiffness and solve the probe's needle-node columns: free system "
            "(rigid removed) vs 2n system with rigid elements assembled and fixed DOFs pinned")
    if n_rigid == 0:
        return RuleMeasurement("rigid_regions_removed", False, False, math.nan, math.nan,
                               math.nan, what, "no rigid region in the scene")
    model = TissueModel.from_mesh(mesh, scene.tissue.plane, scene.tissue.thickness)
    carried = _carried_rigid_system(model, mesh, scene.tissue.plane, scene.tissue.thickness)
    # forces: unit y and z forces at the nodes along the probe's straight line
    plan = fidelity.probe_plan(scene)
    p0 = np.array([plan.y0, scene.insertion.z0])
    q = direction(plan.theta)
    pts = p0 + np.linspace(0.0, plan.depth, 24)[:, None] * q
    free_nodes = np.flatnonzero(~np.asarray(mesh.fixed_nodes, bool))
    near = np.unique([free_nodes[np.argmin(np.hypot(*(mesh.nodes[free_nodes] - p).T))]
                      for p in pts])
    cols = np.zeros((model.n_dofs, 2 * near.size))
    cols[2 * near, 2 * np.arange(near.size)] = 1.0
    cols[2 * near + 1, 2 * np.arange(near.size) + 1] = 1.0

    def removed():
        lu = scipy.sparse.linalg.splu(model.K_ff.tocsc())
        return model.expand(lu.solve(cols[model.free_dofs]))

    def kept():
        lu = scipy.sparse.linalg.splu(carried)
        rhs = cols.copy()
        rhs[model.fixed_dofs] = 0.0
        return lu.solve(rhs)

    _, t_with, _, u_with = _time_runs(removed, max(repeats, 3), math.inf)
    _, t_without, _, u_without = _time_runs(kept, max(repeats, 3), math.inf)
    diff = u_with - u_without
    err = float(np.hypot(diff[0::2], diff[1::2]).max())
    return RuleMeasurement(
        "rigid_regions_removed", True, True, t_with, t_without, err, what,
        f"{n_rigid} rigid elements; {model.free_dofs.size} vs {model.n_dofs} unknowns; error "
        "is the largest nodal displacement difference per unit force [m/N]")


def _rule_far_field(scene, repeats: int) -> RuleMeasurement:
    spec = scene.mesh
    what = ("probe insertion at balanced: coarse far field with a fine needle corridor vs a "
            "uniform mesh at the corridor size (setup + probe time)")
    if spec.kind != "triangle" or not spec.needle_corridor_area:
        return RuleMeasurement("coarse_far_field", False, False, math.nan, math.nan, math.nan,
                               what, f"not applicable: {spec.kind} mesh without a needle "
                               "corridor size")
    uniform = with_mesh(scene, max_element_area=spec.needle_corridor_area,
                        needle_corridor_area=None)
    plan = fidelity.probe_plan(scene)
    out = {}
    for key, sc in (("with", scene), ("without", uniform)):
        t0 = time.perf_counter()
        sim = fidelity.level_simulator(sc, "balanced")
        setup = time.perf_counter() - t0
        t, res = _timed_probe(sim, plan, repeats)
        out[key] = (setup + t, res, sim.mesh.n_nodes)
    err = max(path_distance(*_arrays(out["with"][1]), *_arrays(out["without"][1])))
    return RuleMeasurement(
        "coarse_far_field", True, True, out["with"][0], out["without"][0], err, what,
        f"{out['with'][2]} vs {out['without'][2]} nodes")


def _rule_element(scene, repeats: int) -> RuleMeasurement:
    what = ("probe insertion at balanced's discretization: CST (the rule, mesh.element auto "
            "at moderate Poisson ratios, for a scene simulated without a level; the levels "
            "build P2) vs P2 on the same mesh (setup + probe time; error: path distance)")
    auto = with_mesh(scene, element="auto")
    if not scene_element_rules(auto):
        return RuleMeasurement(MODERATE_POISSON_RULE, False, False, math.nan, math.nan,
                               math.nan, what, "not applicable: a deformable Poisson ratio is "
                               f">= {LOCKING_POISSON_RATIO} (auto takes P2)")
    plan = fidelity.probe_plan(scene)
    mesh = build_mesh(auto)
    # balanced's discretization with the scene's own element rule (the levels' P2 aside)
    as_written = replace(fidelity.get_level("balanced"), element=None)
    out = {}
    for key, rules in (("with", fidelity.ALL_RULES),
                       ("without", fidelity.ModelRules.without(MODERATE_POISSON_RULE))):
        t0 = time.perf_counter()
        sim = fidelity.level_simulator(auto, as_written, mesh=mesh, rules=rules)
        setup = time.perf_counter() - t0
        t, res = _timed_probe(sim, plan, repeats)
        out[key] = (setup + t, res, sim.n_dofs)
    err = max(path_distance(*_arrays(out["with"][1]), *_arrays(out["without"][1])))
    applies = scene.mesh.element == "auto"
    return RuleMeasurement(
        MODERATE_POISSON_RULE, applies, MODERATE_POISSON_RULE in out["with"][1].rules,
        out["with"][0], out["without"][0], err, what,
        f"{out['with'][2]} vs {out['without'][2]} DOFs" + (
            "" if applies else f"; the scene asks for {scene.mesh.element}: measured as auto"))


def decoy_obstacle(scene, plans=None) -> np.ndarray | None:
    """A small square inside deformable tissue, as far as possible from the given paths.

    Used to measure the no-obstacle rule: the plan cannot change, but clearance is evaluated.
    """
    tissue = Polygon(scene.tissue.boundary)
    blocked = [Polygon(r.polygon) for r in scene.tissue.regions
               if getattr(r.material, "rigid", False)]
    blocked += [Polygon(o) for o in scene.obstacles]
    kin = KinematicSimulator.from_scene(scene)
    plans = plans if plans is not None else representative_plans(scene)
    lines = [LineString(np.asarray(_simulate(kin, p).path)) for p in plans]
    lo, hi = np.asarray(scene.tissue.boundary).min(0), np.asarray(scene.tissue.boundary).max(0)
    half = DECOY_FRACTION * float(np.hypot(*(hi - lo)))
    ys, zs = np.meshgrid(np.linspace(lo[0], hi[0], 41), np.linspace(lo[1], hi[1], 41))
    best, best_d = None, -1.0
    for y, z in zip(ys.ravel(), zs.ravel(), strict=True):
        sq = np.array([[y - half, z - half], [y + half, z - half], [y + half, z + half],
                       [y - half, z + half]])
        poly = Polygon(sq)
        if not tissue.buffer(-half).contains(poly):
            continue
        if any(poly.buffer(half).intersects(b) for b in blocked):
            continue
        dist = min(float(shapely.distance(poly, ln)) for ln in lines)
        if dist > best_d:
            best, best_d = sq, dist
    return best


def _rule_no_obstacles(scene, repeats: int) -> RuleMeasurement:
    what = ("planning at kinematic level: no obstacles (clearance skipped) vs one small decoy "
            "obstacle far from every path (clearance evaluated)")
    if scene.target is None:
        return RuleMeasurement("no_obstacles", False, False, math.nan, math.nan, math.nan,
                               what, "scene has no target")
    applies = len(scene.obstacles) == 0
    bare = scene if applies else replace(scene, obstacles=())
    decoy = decoy_obstacle(bare)
    if decoy is None:
        return RuleMeasurement("no_obstacles", applies, False, math.nan, math.nan, math.nan,
                               what, "no room for a decoy obstacle")
    kin = KinematicSimulator.from_scene(bare)
    planner = ScenePlanner(bare, simulator=kin, seed_simulator=kin)
    p_without = planner.problem(obstacles=(decoy,))
    p_with = planner.problem(obstacles=())
    _, t_with, _, r_with = _time_runs(lambda: planner.plan(p_with), max(repeats, 3), math.inf)
    _, t_without, _, r_without = _time_runs(lambda: planner.plan(p_without), max(repeats, 3),
                                            math.inf)
    if r_with.plan is None or r_without.plan is None:
        err = math.nan
    else:
        err = max(path_distance(r_with.path, r_with.s, r_without.path, r_without.s))
    note = ("" if applies else "scene has obstacles: measured on the scene without them; ")
    note += (f"statuses {r_with.status.name} / {r_without.status.name}; decoy clearance "
             f"{r_without.min_clearance:.3g} m")
    return RuleMeasurement("no_obstacles", applies, True, t_with, t_without, err, what, note)


RULES: tuple[str, ...] = ("frictionless_shaft", "kinematic_stiff_tissue",
                          "rigid_regions_removed", "coarse_far_field", "no_obstacles",
                          MODERATE_POISSON_RULE)


def measure_rules(scene, *, repeats: int = 3, tolerance: float | None = None,
                  rules: Sequence[str] = RULES,
                  progress: Callable[[str], None] | None = None) -> tuple[RuleMeasurement, ...]:
    """Measure the model-reduction rules of :mod:`needle_planner.core.fidelity` on ``scene``.

    Each rule is timed with and without it on the same request; when the rule does not fire
    on the scene as written, the measurement uses the variant stated in the result's note.
    """
    say = progress or (lambda text: logger.info("%s", text))
    tol = scene.tolerances.target if tolerance is None else float(tolerance)
    makers = {
        "frictionless_shaft": lambda: _rule_frictionless(scene, repeats),
        "kinematic_stiff_tissue": lambda: _rule_stiff(scene, repeats, tol),
        "rigid_regions_removed": lambda: _rule_rigid(scene, repeats),
        "coarse_far_field": lambda: _rule_far_field(scene, repeats),
        "no_obstacles": lambda: _rule_no_obstacles(scene, repeats),
        MODERATE_POISSON_RULE: lambda: _rule_element(scene, repeats),
    }
    out = []
    for name in rules:
        if name not in makers:
            raise InvalidRequestError("rules", name, f"must be among {RULES}")
        m = makers[name]()
        say(f"rule {name}: {m.time_with_s:.3g} s with, {m.time_without_s:.3g} s without, "
            f"error {m.error_added_m:.3g}")
        out.append(m)
    return tuple(out)


def measure_tradeoff(scene, *, levels: Sequence[str] = fidelity.LEVEL_ORDER, repeats: int = 3,
                     plan: bool = True, plan_budget_s: float | dict = PLAN_BUDGET_S,
                     rules: bool = True, memory: bool = True, refined: bool = True,
                     progress: Callable[[str], None] | None = None) -> TradeoffReport:
    """Levels and rules of one scene, with the machine description and the settings used."""
    lv = measure_levels(scene, levels, repeats=repeats, plan=plan, plan_budget_s=plan_budget_s,
                        memory=memory, progress=progress, refined=refined)
    rl = measure_rules(scene, repeats=repeats, progress=progress) if rules else ()
    settings = {"repeats": int(repeats), "plan": bool(plan),
                "plan_budget_s": plan_budget_s, "levels": list(levels),
                "refined": dataclasses.asdict(refined_level()) if refined else None}
    return TradeoffReport(scene.name, lv, rl, machine_info(), settings)


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
#: CSV columns of the level table (in order)
CSV_COLUMNS: tuple[str, ...] = (
    "scene", "level", "nodes", "elements", "free_dofs", "setup_time_s", "first_sim_s",
    "sim_time_s", "plans_time_s", "repeats", "path_error_m", "tip_error_m", "statuses",
    "plan_status", "plan_time_s", "plan_budget_s", "plan_simulations", "plan",
    "plan_tip_error_m", "plan_tip_error_reference_m", "tracemalloc_peak_bytes",
    "memory_scope", "matrix_bytes", "response_cache_bytes", "tip_error_limit_m",
    "path_error_limit_m", "tip_error_refined_m", "tip_estimate_m", "estimate_source", "date",
    "nproc", "cpu",
)
#: CSV columns of the rule table
RULE_COLUMNS: tuple[str, ...] = (
    "scene", "rule", "applies", "measured", "time_with_s", "time_without_s", "time_saved_s",
    "speedup", "error_added_m", "what", "note", "date", "nproc", "cpu",
)


def level_rows(report: TradeoffReport) -> list[dict]:
    """The level table as dictionaries keyed by :data:`CSV_COLUMNS`."""
    rows = []
    for m in report.levels:
        d = asdict(m)
        d["statuses"] = " ".join(m.statuses)
        d["plan"] = "" if m.plan is None else "{:.6g} {:.6g} {} {:.6g}".format(*m.plan)
        d.update(scene=report.scene, **{k: report.machine.get(k, "") for k in
                                        ("date", "nproc", "cpu")})
        rows.append({k: d.get(k, "") for k in CSV_COLUMNS})
    return rows


def rule_rows(report: TradeoffReport) -> list[dict]:
    """The rule table as dictionaries keyed by :data:`RULE_COLUMNS`."""
    rows = []
    for m in report.rules:
        d = asdict(m)
        d.update(scene=report.scene, time_saved_s=m.time_saved_s, speedup=m.speedup,
                 **{k: report.machine.get(k, "") for k in ("date", "nproc", "cpu")})
        rows.append({k: d.get(k, "") for k in RULE_COLUMNS})
    return rows


def write_csv(report: TradeoffReport, path, rules_path=None) -> pathlib.Path:
    """Write the level table to ``path`` (and the rule table to ``rules_path`` if given)."""
    out = write_rows(path, CSV_COLUMNS, level_rows(report))
    if rules_path is not None and report.rules:
        write_rows(rules_path, RULE_COLUMNS, rule_rows(report))
    return out


def read_csv(path, rules_path=None) -> TradeoffReport:
    """A report back from :func:`write_csv` files (to redraw a kept table)."""

    def num(text: str):
        try:
            return float(text)
        except ValueError:
            return math.nan

    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise InvalidRequestError("csv", str(path), "has no rows")
    levels = []
    ints = {"nodes", "elements", "free_dofs", "repeats", "plan_simulations",
            "tracemalloc_peak_bytes", "matrix_bytes", "response_cache_bytes"}
    for r in rows:
        kw: dict[str, Any] = {}
        for f in LevelMeasurement.__dataclass_fields__:
            text = r.get(f, "")
            if f in ("level", "plan_status", "memory_scope", "estimate_source"):
                kw[f] = text
            elif f == "statuses":
                kw[f] = tuple(text.split())
            elif f == "plan":
                parts = text.split()
                kw[f] = ((float(parts[0]), float(parts[1]), parts[2], float(parts[3]))
                         if len(parts) == 4 else None)
            elif f in ints:
                kw[f] = int(float(text)) if text else 0
            else:
                kw[f] = num(text)
        levels.append(LevelMeasurement(**kw))
    rules = []
    if rules_path is not None and pathlib.Path(rules_path).exists():
        with open(rules_path, newline="", encoding="utf-8") as fh:
            for r in csv.DictReader(fh):
                rules.append(RuleMeasurement(
                    r["rule"], r["applies"] == "True", r["measured"] == "True",
                    num(r["time_with_s"]), num(r["time_without_s"]), num(r["error_added_m"]),
                    r["what"], r["note"]))
    machine = {k: rows[0].get(k, "") for k in ("date", "nproc", "cpu")}
    return TradeoffReport(rows[0]["scene"], tuple(levels), tuple(rules), machine, {})


def plot_front(report: TradeoffReport, path, tolerance: float | None = None) -> pathlib.Path:
    """Error against time on log axes, each level labelled: simulation and planning.

    Left: probe simulation time vs path error against the extrapolated limit when measured
    (else against ``reference``, which then has zero error by definition: drawn as an open
    marker on the bottom of the axis, not joined).
    Right: planning time vs the plan's tip error re-simulated at ``reference``, with the
    target ``tolerance`` [m] as a dashed line when given.
    """
    fig, first = render.new_figure(width=12.0, height=4.8)
    first.remove()
    axes = fig.subplots(1, 2)
    fig.subplots_adjust(wspace=0.3)
    against_limit = any(math.isfinite(m.path_error_limit_m) for m in report.levels)
    panels = (
        (axes[0], "sim_time_s", "path_error_limit_m", "probe simulation time [s]",
         "path error vs extrapolated limit, max at equal s [m]") if against_limit else
        (axes[0], "sim_time_s", "path_error_m", "probe simulation time [s]",
         "path error vs reference, max at equal s [m]"),
        (axes[1], "plan_time_s", "plan_tip_error_reference_m", "planning time [s]",
         "plan's tip error re-simulated at reference [m]"),
    )
    for ax, xkey, ykey, xlabel, ylabel in panels:
        pts = [(m.level, getattr(m, xkey), getattr(m, ykey)) for m in report.levels]
        pts = [(n, x, y) for n, x, y in pts if math.isfinite(x) and x > 0 and math.isfinite(y)]
        pos = [(n, x, y) for n, x, y in pts if y > 0]
        zero = [(n, x, y) for n, x, y in pts if y <= 0]
        if pos:
            ax.plot([x for _, x, _ in pos], [y for _, _, y in pos], "-o", color="tab:blue")
            for name, x, y in pos:
                ax.annotate(name, (x, y), textcoords="offset points", xytext=(5, 5))
        floor = min((y for _, _, y in pos), default=1e-3) / 3.0
        for name, x, _ in zero:
            ax.plot([x], [floor], "o", mfc="none", color="tab:blue")
            ax.annotate(f"{name} (0 by definition)", (x, floor), textcoords="offset points",
                        xytext=(-10, 8), ha="right")
        if ykey == "plan_tip_error_reference_m" and tolerance:
            ax.axhline(tolerance, ls="--", color="tab:red", lw=1)
            ax.annotate("target tolerance", (ax.get_xlim()[0], tolerance),
                        textcoords="offset points", xytext=(4, 4), color="tab:red")
        ax.set_xscale("log")
        ax.set_yscale("log")
        # a short log range labels its minor ticks too, which overlap on the time axis
        ax.tick_params(axis="x", which="minor", labelbottom=False)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    mach = report.machine
    fig.suptitle(f"{report.scene}: speed vs accuracy ({mach.get('date', '')}, "
                 f"{mach.get('nproc', '?')} CPUs, {mach.get('cpu', '')})", fontsize=9)
    return pathlib.Path(render.save_figure(fig, path))
