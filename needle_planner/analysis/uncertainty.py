"""Success probability of a plan under tissue uncertainty, and plans that meet one.

A plan succeeds on a sample when the sample's insertion completes, its tip is within the
target tolerance ``eps_t`` of the target and its material path keeps ``clearance >= eps_o``
from every obstacle (the exact polyline clearance of
:meth:`~needle_planner.core.penalty.ObstacleSet.polyline_clearance`). A sample is a perturbed
scene (materials, needle; :mod:`.sampling`) and a perturbed plan (entry errors).

:func:`estimate_success` estimates ``P(success)`` from ``N`` samples (Monte Carlo or scrambled
Sobol), with a Wilson (or Clopper-Pearson) interval; the samples run in batches through
:func:`.dask_runner.run_batches` (in-process or on Dask), each sample seeded by its index, so
the result is the same for any number of workers. Each worker keeps, per study, the nominal
scene's simulator (from :func:`needle_planner.core.fidelity.resolve`): samples that change
only the entry reuse it; samples that change the tissue get a simulator of their own, built
on the nominal level mesh with the sample's materials (no remeshing), through
:func:`~needle_planner.core.fidelity.simulator_for`.

:func:`plan_robust` looks for the shortest plan whose estimated ``P`` meets a minimum: it
plans nominally (the planning facade, a black box) with tightened tolerances
``(k eps_t, eps_o + m)`` for a ladder of ``(k, m)``, screens each candidate with a small
sample, and confirms in order of depth with the full sample (``docs/uncertainty.md``).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np
from scipy.special import betaincinv, ndtri

from needle_planner.analysis import sampling
from needle_planner.analysis.dask_runner import check_workers, cluster_client, run_batches
from needle_planner.core import fidelity, render
from needle_planner.core.errors import InvalidRequestError, NeedlePlannerError
from needle_planner.core.paths import InsertionPlan, InsertionStatus
from needle_planner.core.penalty import ObstacleSet
from needle_planner.core.planning import PlanStatus, ScenePlanner
from needle_planner.core.scene import Scene, SceneUncertainty

logger = logging.getLogger(__name__)

#: status code of a sample whose simulation raised a documented error (counted as a failure)
ERROR_CODE = -1
#: default batch count per worker (several batches per worker balance the load; each batch
#: costs one task round trip, a few ms)
BATCHES_PER_WORKER = 4
#: largest batch [samples] (bounds the work lost to a cancel and the progress granularity)
MAX_BATCH = 256
#: workers assumed when batching for a scheduler address (the count is not known before
#: connecting; batches stay at most MAX_BATCH samples)
REMOTE_WORKERS_GUESS = 8
#: studies whose simulators a worker process keeps
WORKER_CACHE_STUDIES = 2
INTERVALS = ("wilson", "clopper_pearson")


class EstimateStatus(str, enum.Enum):
    """How an estimate ended."""

    COMPLETED = "completed"  # every requested sample was simulated
    DETERMINISTIC = "deterministic"  # no uncertain parameter: one simulation decides
    CANCELLED = "cancelled"  # stopped early; the estimate uses the samples done

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Study:
    """What every batch of an estimate needs (sent once to each worker).

    Attributes
    ----------
    scene : Scene
        The nominal scene (with its ``uncertainty`` block).
    plan : InsertionPlan
        The nominal plan.
    design : SampleDesign
        How samples are drawn.
    fidelity : str
        Fidelity name (any of ``fidelity.FIDELITY_NAMES``).
    target : ndarray
        ``(2,)`` target [m].
    target_tolerance, clearance : float
        ``eps_t`` and ``eps_o`` [m].
    tolerance : float or None
        Accuracy the fidelity is resolved for (``auto``, stiff-tissue rule) [m].
    token : str
        Identifies the study in the workers' simulator cache.
    sobol : ndarray or None
        ``(n, D)`` Sobol points (``method="sobol"``).
    """

    scene: Scene
    plan: InsertionPlan
    design: sampling.SampleDesign
    fidelity: str
    target: np.ndarray
    target_tolerance: float
    clearance: float
    tolerance: float | None = None
    token: str = field(default_factory=lambda: uuid.uuid4().hex)
    sobol: np.ndarray | None = None


@dataclass(frozen=True)
class BatchResult:
    """Per-sample results of one batch (arrays aligned with ``indices``)."""

    indices: np.ndarray  # (m,) sample indices
    values: np.ndarray  # (m, D) sampled parameter values
    tips: np.ndarray  # (m, 2) final tip, material frame [m]
    tip_errors: np.ndarray  # (m,) ||tip - target|| [m]
    clearances: np.ndarray  # (m,) minimum signed clearance [m] (inf without obstacles)
    status: np.ndarray  # (m,) InsertionStatus codes, ERROR_CODE for a raised error
    success: np.ndarray  # (m,) bool
    sim_time_s: float  # time inside simulate_path [s]
    build_time_s: float  # time building simulators [s]
    wall_time_s: float  # whole batch [s]


@dataclass(frozen=True, eq=False)
class SuccessEstimate:
    """``P(success)`` of one plan, with its interval and the per-sample data.

    Attributes
    ----------
    status : EstimateStatus
    probability : float
        Successes / samples done (nan when no sample finished).
    interval : (float, float)
        Confidence interval of the probability (``interval_method`` at ``confidence``).
    confidence : float
    interval_method : str
    samples : int
        Samples done (1 for a deterministic estimate).
    requested : int
    successes : int
    errors : int
        Samples whose simulation raised (counted as failures).
    method : str
        ``"monte_carlo"``, ``"sobol"`` or ``"deterministic"``.
    seed : int
    plan : InsertionPlan
    fidelity : str
        The name asked for.
    names : tuple of str
        Parameter key paths (columns of ``values``).
    values, tips, tip_errors, clearances, codes, success : ndarray
        Per sample, in index order.
    workers : int
    scheduler : str
    wall_time_s : float
    sim_time_s : float
        Summed simulation time over the samples [s].
    build_time_s : float
        Summed simulator build time [s].
    """

    status: EstimateStatus
    probability: float
    interval: tuple[float, float]
    confidence: float
    interval_method: str
    samples: int
    requested: int
    successes: int
    errors: int
    method: str
    seed: int
    plan: InsertionPlan
    fidelity: str
    names: tuple[str, ...]
    values: np.ndarray
    tips: np.ndarray
    tip_errors: np.ndarray
    clearances: np.ndarray
    codes: np.ndarray
    success: np.ndarray
    workers: int
    scheduler: str
    wall_time_s: float
    sim_time_s: float
    build_time_s: float

    @property
    def lower(self) -> float:
        """Lower end of the interval."""
        return self.interval[0]

    def to_dict(self, *, per_sample: bool = True) -> dict[str, Any]:
        """JSON-ready dictionary (per-sample arrays as lists with ``per_sample``)."""
        out: dict[str, Any] = {
            "status": str(self.status),
            "success_probability": self.probability,
            "interval": list(self.interval),
            "confidence": self.confidence,
            "interval_method": self.interval_method,
            "samples": self.samples,
            "requested": self.requested,
            "successes": self.successes,
            "errors": self.errors,
            "method": self.method,
            "seed": self.seed,
            "plan": {"y0": self.plan.y0, "theta": self.plan.theta, "bevel": self.plan.bevel,
                     "d": self.plan.depth},
            "fidelity": self.fidelity,
            "parameters": list(self.names),
            "tip_error_quantiles_m": tip_error_quantiles(self.tip_errors),
            "workers": self.workers,
            "scheduler": self.scheduler,
            "wall_time_s": self.wall_time_s,
            "sim_time_s": self.sim_time_s,
            "build_time_s": self.build_time_s,
        }
        if per_sample:
            out["per_sample"] = {
                "values": self.values.tolist(),
                "tip": self.tips.tolist(),
                "tip_error": self.tip_errors.tolist(),
                "clearance": [c if math.isfinite(c) else None for c in self.clearances.tolist()],
                "status": [str(InsertionStatus.from_code(c)) if c >= 0 else "error"
                           for c in self.codes.tolist()],
                "success": self.success.tolist(),
            }
        return out


def tip_error_quantiles(errors: np.ndarray) -> dict[str, float]:
    """5/25/50/75/95 % quantiles and the mean of the finite tip errors [m]."""
    e = np.asarray(errors, dtype=float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {}
    q = np.quantile(e, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {"p05": float(q[0]), "p25": float(q[1]), "p50": float(q[2]), "p75": float(q[3]),
            "p95": float(q[4]), "mean": float(e.mean())}


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (``(0, 1)`` for ``n = 0``)."""
    if n <= 0:
        return (0.0, 1.0)
    z = float(ndtri(0.5 + 0.5 * confidence))  # the standard normal quantile
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def clopper_pearson_interval(successes: int, n: int,
                             confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion."""
    if n <= 0:
        return (0.0, 1.0)
    a = 1.0 - confidence
    # quantiles of Beta(successes, n - successes + 1) and Beta(successes + 1, n - successes)
    lo = 0.0 if successes == 0 else float(betaincinv(successes, n - successes + 1, a / 2))
    hi = 1.0 if successes == n else float(betaincinv(successes + 1, n - successes, 1 - a / 2))
    return (lo, hi)


def binomial_interval(successes: int, n: int, confidence: float = 0.95,
                      method: str = "wilson") -> tuple[float, float]:
    """The interval of ``method`` (one of :data:`INTERVALS`)."""
    if method == "wilson":
        return wilson_interval(successes, n, confidence)
    if method == "clopper_pearson":
        return clopper_pearson_interval(successes, n, confidence)
    raise InvalidRequestError("interval", method, f"must be one of {INTERVALS}")


# --------------------------------------------------------------------------------------------
# one batch (runs in a worker)
# --------------------------------------------------------------------------------------------
class _WorkerState:
    """A study's nominal simulator, level mesh and obstacles, built once per process."""

    def __init__(self, study: Study) -> None:
        scene = study.scene
        self.choice, self.simulator = fidelity.resolve(scene, study.fidelity,
                                                       tolerance=study.tolerance)
        self.mesh = getattr(self.simulator, "mesh", None)
        self.obstacles = ObstacleSet(scene.obstacles)
        self.no_stiff_rule = fidelity.ModelRules.without("kinematic_stiff_tissue")

    def simulator_for(self, scene: Scene) -> Any:
        """A simulator of a sample scene at the nominal scene's resolved level."""
        level = self.choice.level
        if level.kinematic:
            return fidelity.simulator_for(scene, "kinematic")
        # the level (and whether the stiff-tissue rule fires) is decided on the nominal
        # scene; the sample keeps that level's mesh with its own materials
        return fidelity.simulator_for(scene, level.name, tolerance=None,
                                      rules=self.no_stiff_rule,
                                      mesh=sampling.remap_mesh(self.mesh, scene))


_STATES: OrderedDict[str, _WorkerState] = OrderedDict()


def _state(study: Study) -> tuple[_WorkerState, float]:
    """The process's state of ``study`` (built on first use) and the seconds spent building."""
    state = _STATES.get(study.token)
    if state is not None:
        _STATES.move_to_end(study.token)
        return state, 0.0
    t0 = time.perf_counter()
    state = _WorkerState(study)
    _STATES[study.token] = state
    while len(_STATES) > WORKER_CACHE_STUDIES:
        _STATES.popitem(last=False)
    return state, time.perf_counter() - t0


def evaluate_batch(study: Study, indices: np.ndarray) -> BatchResult:
    """Simulate the samples ``indices`` of a study (the task each worker runs)."""
    t0 = time.perf_counter()
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    state, build = _state(study)
    design = study.design
    unc = design.uncertainty
    values = sampling.sample_values(design, sampling.uniforms(design, idx, study.sobol))
    m = idx.size
    tips = np.full((m, 2), np.nan)
    errors = np.full(m, np.nan)
    clear = np.full(m, np.nan)
    codes = np.full(m, ERROR_CODE, dtype=np.int64)
    success = np.zeros(m, dtype=bool)
    sim_time = 0.0
    changes_scene = unc.scene_changing
    for j in range(m):
        plan = sampling.sample_plan(study.plan, unc, values[j])
        try:
            if changes_scene:
                tb = time.perf_counter()
                sim = state.simulator_for(sampling.sample_scene(study.scene, unc, values[j]))
                build += time.perf_counter() - tb
            else:
                sim = state.simulator
            ts = time.perf_counter()
            res = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
            sim_time += time.perf_counter() - ts
        except NeedlePlannerError as exc:
            logger.info("sample %d: %s", int(idx[j]), exc)
            continue
        path = np.asarray(res.path, dtype=float)
        tips[j] = path[-1]
        errors[j] = float(np.hypot(*(path[-1] - study.target)))
        clear[j] = state.obstacles.polyline_clearance(path)
        codes[j] = InsertionStatus(res.status).code
        success[j] = (codes[j] == InsertionStatus.COMPLETED.code
                      and errors[j] <= study.target_tolerance and clear[j] >= study.clearance)
    return BatchResult(idx, values, tips, errors, clear, codes, success, sim_time, build,
                       time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# the estimate
# --------------------------------------------------------------------------------------------
def batch_indices(n: int, workers: int, batch_size: int | None = None) -> list[np.ndarray]:
    """Split ``range(n)`` into contiguous batches.

    ``batch_size`` samples each, or about :data:`BATCHES_PER_WORKER` batches per worker of at
    most :data:`MAX_BATCH` samples.
    """
    if batch_size is None:
        per = max(1, workers) * BATCHES_PER_WORKER
        batch_size = min(MAX_BATCH, max(1, math.ceil(n / per)))
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise InvalidRequestError("batch_size", batch_size, "must be an integer >= 1")
    return [np.arange(lo, min(n, lo + batch_size)) for lo in range(0, n, batch_size)]


def _check_probability(value: Any, key: str) -> float:
    try:
        p = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InvalidRequestError(key, value, "must be a number in (0, 1)") from None
    if not 0.0 < p < 1.0:
        raise InvalidRequestError(key, value, "must be a number in (0, 1)")
    return p


def make_study(scene: Scene, plan: InsertionPlan, *, samples: int, seed: int = 0,
               method: str = "monte_carlo", fidelity_name: str | None = "balanced",
               tolerance: float | None = None, target: Any = None,
               target_tolerance: float | None = None,
               clearance: float | None = None, token: str | None = None) -> Study:
    """A :class:`Study` of ``plan`` on ``scene`` (validated; tolerances default to the scene's)."""
    plan.validate("plan")
    if scene.uncertainty is None:
        raise InvalidRequestError("uncertainty", None, "the scene has no uncertainty: block")
    t = scene.target if target is None else target
    if t is None:
        raise InvalidRequestError("target", None, "the scene has no target; give one")
    t = np.asarray(t, dtype=float).reshape(2)
    eps_t = scene.tolerances.target if target_tolerance is None else float(target_tolerance)
    eps_o = scene.tolerances.clearance if clearance is None else float(clearance)
    if not (eps_t > 0 and math.isfinite(eps_t)):
        raise InvalidRequestError("target_tolerance", target_tolerance, "must be > 0 [m]")
    if not (eps_o >= 0 and math.isfinite(eps_o)):
        raise InvalidRequestError("clearance", clearance, "must be >= 0 [m]")
    if fidelity_name not in (None, "", "auto"):
        fidelity.get_level(fidelity_name)
    design = sampling.SampleDesign(scene.uncertainty, int(samples), int(seed), method)
    sobol = sampling.sobol_points(design) if method == "sobol" else None
    return Study(scene, plan, design, fidelity_name or "balanced", t, eps_t, eps_o, tolerance,
                 token=token or uuid.uuid4().hex, sobol=sobol)


def estimate_success(
    scene: Scene,
    plan: InsertionPlan,
    *,
    samples: int = 1000,
    seed: int = 0,
    method: str = "monte_carlo",
    fidelity_name: str | None = "balanced",
    tolerance: float | None = None,
    target: Any = None,
    target_tolerance: float | None = None,
    clearance: float | None = None,
    confidence: float = 0.95,
    interval: str = "wilson",
    workers: int | None = None,
    scheduler_address: str | None = None,
    client: Any = None,
    batch_size: int | None = None,
    progress: Callable[[int, int], Any] | None = None,
    cancel: Any = None,
    token: str | None = None,
) -> SuccessEstimate:
    """Estimate the success probability of ``plan`` under the scene's uncertainty.

    Parameters
    ----------
    scene : Scene
        Nominal scene with an ``uncertainty:`` block (none, or no parameter with a spread:
        one simulation, ``P`` is 0 or 1, status DETERMINISTIC).
    plan : InsertionPlan
        The nominal plan.
    samples : int
        ``N``.
    seed : int
        Seed of the sample (same seed, same samples, for any ``workers``).
    method : str
        ``"monte_carlo"`` or ``"sobol"`` (scrambled; ``N`` a power of two is best).
    fidelity_name : str
        Fidelity of every simulation (any of ``fidelity.FIDELITY_NAMES``).
    tolerance : float, optional
        Accuracy [m] the fidelity is resolved for (default: the scene's ``eps_t``).
    target, target_tolerance, clearance : optional
        Override the scene's target [m], ``eps_t`` [m] and ``eps_o`` [m].
    confidence : float
        Level of the interval.
    interval : str
        ``"wilson"`` or ``"clopper_pearson"``.
    workers, scheduler_address, client
        Where to run (:func:`.dask_runner.run_batches`): in-process by default.
    batch_size : int, optional
        Samples per task (default: about 4 batches per worker, at most 256).
    progress : callable, optional
        ``progress(done_samples, samples)`` after each batch.
    cancel : callable or threading.Event, optional
        Cancels the outstanding batches (status CANCELLED, estimate of the samples done).
    token : str, optional
        Key of the workers' simulator cache: estimates of the same scene, fidelity and
        tolerance that pass the same token share each worker's simulators.
    """
    confidence = _check_probability(confidence, "confidence")
    if interval not in INTERVALS:
        raise InvalidRequestError("interval", interval, f"must be one of {INTERVALS}")
    deterministic = scene.uncertainty is None or not scene.uncertainty.uncertain
    if deterministic:
        scene = replace(scene, uncertainty=scene.uncertainty or SceneUncertainty(()))
        samples = 1
    study = make_study(scene, plan, samples=samples, seed=seed, method=method,
                       fidelity_name=fidelity_name, tolerance=tolerance, target=target,
                       target_tolerance=target_tolerance, clearance=clearance, token=token)
    n = study.design.n
    n_workers = 0 if deterministic else check_workers(workers)
    remote = not deterministic and (client is not None or scheduler_address is not None)
    if remote:  # batches for the cluster's workers (an address's count is not known yet)
        n_batching = (len(client.scheduler_info(n_workers=-1).get("workers", {}))
                      if client is not None else REMOTE_WORKERS_GUESS)
    else:
        n_batching = max(1, n_workers)
    batches = batch_indices(n, max(1, n_batching), batch_size)
    sizes = [b.size for b in batches]

    def on_batch(done: int, total: int) -> None:
        if progress is not None:
            progress(int(sum(sizes[:done])), n)

    run = run_batches(evaluate_batch, study, batches,
                      workers=0 if deterministic else n_workers,
                      scheduler_address=None if not remote else scheduler_address,
                      client=None if not remote else client,
                      progress=on_batch, cancel=cancel)
    parts = [r for r in run.results if r is not None]
    d = study.design.dimension

    def cat(name: str, shape: tuple[int, ...]) -> np.ndarray:
        return np.concatenate([getattr(r, name) for r in parts]) if parts else np.zeros(shape)

    codes = cat("status", (0,)).astype(np.int64)
    success = cat("success", (0,)).astype(bool)
    done = int(success.size)
    k = int(success.sum())
    status = (EstimateStatus.DETERMINISTIC if deterministic else
              EstimateStatus.CANCELLED if run.cancelled else EstimateStatus.COMPLETED)
    return SuccessEstimate(
        status=status,
        probability=k / done if done else math.nan,
        interval=(k / done, k / done) if deterministic and done else
        binomial_interval(k, done, confidence, interval),
        confidence=confidence,
        interval_method="none" if deterministic else interval,
        samples=done,
        requested=n,
        successes=k,
        errors=int(np.sum(codes == ERROR_CODE)),
        method="deterministic" if deterministic else method,
        seed=int(seed),
        plan=plan,
        fidelity=study.fidelity,
        names=study.design.names,
        values=cat("values", (0, d)).reshape(done, d),
        tips=cat("tips", (0, 2)).reshape(done, 2),
        tip_errors=cat("tip_errors", (0,)),
        clearances=cat("clearances", (0,)),
        codes=codes,
        success=success,
        workers=run.workers,
        scheduler=run.scheduler,
        wall_time_s=run.wall_time_s,
        sim_time_s=float(sum(r.sim_time_s for r in parts)),
        build_time_s=float(sum(r.build_time_s for r in parts)),
    )



# --------------------------------------------------------------------------------------------
# picture
# --------------------------------------------------------------------------------------------
def plot_estimate(estimate: SuccessEstimate, scene: Scene, path: Any, *,
                  target: Any = None, target_tolerance: float | None = None) -> Any:
    """Write a PNG: tip-error histogram (left) and the sampled tips over the scene (right).

    The right panel is the scene (:func:`needle_planner.core.render.draw_scene`) zoomed on the
    target and the tips, successes green, failures red, the target tolerance as a circle.
    """
    from matplotlib.patches import Circle

    t = np.asarray(scene.target if target is None else target, dtype=float)
    eps_t = scene.tolerances.target if target_tolerance is None else target_tolerance
    fig, first = render.new_figure(13.0, 5.5)
    first.remove()
    ax_h = fig.add_subplot(1, 2, 1)
    ax_s = fig.add_subplot(1, 2, 2)
    e = estimate.tip_errors[np.isfinite(estimate.tip_errors)]
    if e.size:
        ax_h.hist(1e3 * e, bins=min(60, max(10, int(math.sqrt(e.size)))), color="#4c72b0")
    ax_h.axvline(1e3 * eps_t, color="#c44e52", ls="--", label=f"eps_t = {1e3 * eps_t:g} mm")
    lo, hi = estimate.interval
    ax_h.set_title(f"P = {estimate.probability:.3f} [{lo:.3f}, {hi:.3f}], "
                   f"N = {estimate.samples} ({estimate.method})")
    ax_h.set_xlabel("tip error [mm]")
    ax_h.set_ylabel("samples")
    ax_h.legend(frameon=False)
    render.draw_scene(ax_s, scene, legend=False)
    tips = estimate.tips
    ok = estimate.success
    good = np.all(np.isfinite(tips), axis=1)
    ax_s.plot(tips[good & ok, 0], tips[good & ok, 1], ".", ms=3, color="#2ca02c",
              label="tip, success")
    ax_s.plot(tips[good & ~ok, 0], tips[good & ~ok, 1], ".", ms=3, color="#d62728",
              label="tip, failure")
    ax_s.add_patch(Circle(tuple(t), eps_t, fill=False, color=render.TARGET_COLOUR, lw=1.0))
    pts = np.vstack([tips[good], t[None]]) if np.any(good) else t[None]
    span = max(float(np.max(np.ptp(pts, axis=0))), 6 * eps_t)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    ax_s.set_xlim(centre[0] - 0.6 * span, centre[0] + 0.6 * span)
    ax_s.set_ylim(centre[1] - 0.6 * span, centre[1] + 0.6 * span)
    ax_s.set_title(f"tips over {scene.name} (zoom)")
    ax_s.legend(loc="upper right", fontsize="small")
    return render.save_figure(fig, path)


# --------------------------------------------------------------------------------------------
# robust planning
# --------------------------------------------------------------------------------------------
#: (target tolerance factor k, added clearance margin m [m]) rungs tried by plan_robust: the
#: nominal plan is planned with (k eps_t, eps_o + m)
DEFAULT_LADDER: tuple[tuple[float, float], ...] = (
    (1.0, 0.0), (0.75, 0.25e-3), (0.5, 0.5e-3), (0.35, 1.0e-3), (0.25, 1.5e-3),
)


@dataclass(frozen=True, eq=False)
class RobustCandidate:
    """One rung of the ladder: the tightened request, its plans and estimates."""

    target_factor: float  # k
    clearance_margin: float  # m [m]
    screen_plan: InsertionPlan | None  # planned at the screening fidelity
    screen: SuccessEstimate | None  # its estimate (screening fidelity and sample)
    plan: InsertionPlan | None = None  # planned at the confirming fidelity (if confirmed)
    confirm: SuccessEstimate | None = None  # its estimate (confirming fidelity, full sample)
    #: the nominal planner's whole answer for ``plan`` (path, tip error, verification fields)
    plan_result: Any = None


@dataclass(frozen=True, eq=False)
class RobustPlanResult:
    """Result of :func:`plan_robust`.

    Attributes
    ----------
    status : PlanStatus
        SUCCESS (``estimate.probability >= min_success_probability``), INFEASIBLE (the most
        probable confirmed plan, with the P reached) or CANCELLED.
    message : str
    plan : InsertionPlan or None
    estimate : SuccessEstimate or None
        The returned plan's confirming estimate.
    min_success_probability : float
    nominal_plan : InsertionPlan or None
        The plan of the scene's own tolerances at the confirming fidelity, if it was planned.
    extra_depth : float
        ``plan.d - nominal_plan.d`` [m] (nan when either is missing).
    candidates : tuple of RobustCandidate
    wall_time_s : float
    """

    status: PlanStatus
    message: str
    plan: InsertionPlan | None
    estimate: SuccessEstimate | None
    min_success_probability: float
    nominal_plan: InsertionPlan | None
    extra_depth: float
    candidates: tuple[RobustCandidate, ...]
    wall_time_s: float

    @property
    def success_probability(self) -> float:
        """The returned plan's estimated P (nan without a plan)."""
        return math.nan if self.estimate is None else self.estimate.probability


class _Cancelled(Exception):  # noqa: N818 - internal control flow
    """Raised inside plan_robust when a cancel was requested."""


def plan_robust(
    scene: Scene,
    min_success_probability: float,
    *,
    samples: int = 1000,
    screen_samples: int | None = None,
    fidelity_name: str = "balanced",
    screen_fidelity: str | None = "kinematic",
    ladder: Sequence[tuple[float, float]] = DEFAULT_LADDER,
    max_confirm: int = 3,
    seed: int = 0,
    method: str = "monte_carlo",
    planning_time: float | None = None,
    workers: int | None = None,
    scheduler_address: str | None = None,
    client: Any = None,
    progress: Callable[[str, int, int], Any] | None = None,
    cancel: Any = None,
    nominal_plan: InsertionPlan | None = None,
) -> RobustPlanResult:
    """The shortest plan whose estimated success probability meets a minimum.

    Method (a heuristic over the nominal planner, documented in ``docs/uncertainty.md``):

    1. screen: for each rung ``(k, m)`` of ``ladder`` plan nominally at ``screen_fidelity``
       with ``eps_t' = k eps_t`` and ``eps_o' = eps_o + m`` (the planning facade,
       :class:`~needle_planner.core.planning.ScenePlanner`), and estimate that plan's P at
       ``screen_fidelity`` from ``screen_samples`` samples;
    2. confirm: take the rungs whose screening interval reaches the minimum, shortest
       screened plan first (else the most probable rung), plan each at ``fidelity_name`` with
       the same tightened tolerances and estimate P with ``samples`` samples at
       ``fidelity_name``; the first meeting the minimum is returned (SUCCESS); after
       ``max_confirm`` rungs (taken by screening P when none can reach the minimum) the
       most probable confirmed plan is returned (INFEASIBLE).

    ``screen_fidelity=None`` screens at ``fidelity_name`` (then a rung's plan is planned
    once). Success is always judged with the scene's own ``eps_t`` and ``eps_o``.

    Parameters
    ----------
    scene : Scene
        Scene with a target and an ``uncertainty:`` block.
    min_success_probability : float
        In (0, 1).
    samples, screen_samples : int
        Sample sizes of confirmation and screening (default ``max(32, samples // 8)``).
    fidelity_name, screen_fidelity : str
        Confirming and screening fidelities.
    ladder : sequence of (float, float)
        Rungs ``(k, m)``: ``0 < k <= 1``, ``m >= 0`` [m].
    max_confirm : int
        Largest number of rungs confirmed.
    seed, method
        Of every estimate (the same samples for every candidate: common random numbers).
    planning_time : float, optional
        Budget [s] of each nominal planning (default: the planner's, none).
    workers, scheduler_address, client
        Where the samples run; one local cluster serves the whole call.
    progress : callable, optional
        ``progress(phase, done, total)`` with phase ``"screen"`` or ``"confirm"``, after each
        batch of samples.
    cancel : callable or threading.Event, optional
        Cancels (status CANCELLED; outstanding sample batches cancelled).
    nominal_plan : InsertionPlan, optional
        The plan ``extra_depth`` is measured from (default: the rung ``(1, 0)`` planned at
        ``fidelity_name``, when it was).
    """
    t0 = time.perf_counter()
    p_min = _check_probability(min_success_probability, "min_success_probability")
    if scene.target is None:
        raise InvalidRequestError("target", None, "the scene has no target")
    rungs = []
    for i, rung in enumerate(ladder):
        try:
            k, m = (float(rung[0]), float(rung[1]))
        except (TypeError, ValueError, IndexError):
            raise InvalidRequestError(f"ladder[{i}]", rung, "must be (k, m)") from None
        if not (0.0 < k <= 1.0 and 0.0 <= m < math.inf):
            raise InvalidRequestError(f"ladder[{i}]", rung, "needs 0 < k <= 1 and m >= 0 [m]")
        rungs.append((k, m))
    if not rungs:
        raise InvalidRequestError("ladder", ladder, "must have at least one rung")
    n_screen = max(32, samples // 8) if screen_samples is None else int(screen_samples)
    screen_name = fidelity_name if screen_fidelity is None else screen_fidelity
    eps_t, eps_o = scene.tolerances.target, scene.tolerances.clearance
    planners: dict[str, ScenePlanner] = {}
    tokens = {name: uuid.uuid4().hex for name in {screen_name, fidelity_name}}
    n_workers = check_workers(workers)
    remote = client is not None or scheduler_address is not None

    def cancelled() -> bool:
        if cancel is None:
            return False
        return cancel.is_set() if hasattr(cancel, "is_set") else bool(cancel())

    results: dict[tuple[str, float, float], Any] = {}

    def plan_at(name: str, k: float, m: float) -> InsertionPlan | None:
        if cancelled():
            raise _Cancelled
        if name not in planners:
            planners[name] = ScenePlanner.from_scene(scene, name)
        planner = planners[name]
        overrides: dict[str, Any] = {"target_tolerance": k * eps_t,
                                     "obstacle_clearance": eps_o + m}
        if planning_time is not None:
            overrides["max_planning_time"] = float(planning_time)
        result = planner.plan(planner.problem(**overrides),
                              callback=lambda info: cancelled())
        if result.status == PlanStatus.CANCELLED:
            raise _Cancelled
        logger.info("rung k=%g m=%g at %s: %s %s", k, m, name, result.status.name,
                    result.plan)
        results[(name, k, m)] = result
        return result.plan

    def estimate(name: str, plan: InsertionPlan, n: int, phase: str,
                 run_client: Any) -> SuccessEstimate:
        est = estimate_success(
            scene, plan, samples=n, seed=seed, method=method, fidelity_name=name,
            client=run_client, progress=None if progress is None else
            (lambda done, total: progress(phase, done, total)), cancel=cancel,
            token=tokens[name], workers=0 if run_client is None else None)
        if est.status is EstimateStatus.CANCELLED:
            raise _Cancelled
        return est

    candidates: list[RobustCandidate] = []
    chosen: RobustCandidate | None = None
    status = PlanStatus.INFEASIBLE
    use_cluster = remote or n_workers > 0
    with contextlib.ExitStack() as stack:
        run_client = None
        if use_cluster:
            run_client, _ = stack.enter_context(
                cluster_client(n_workers, scheduler_address, client))
        try:
            for k, m in rungs:
                plan = plan_at(screen_name, k, m)
                est = None if plan is None else estimate(screen_name, plan, n_screen,
                                                         "screen", run_client)
                candidates.append(RobustCandidate(k, m, plan, est))
            order = [c for c in candidates if c.screen is not None
                     and c.screen.interval[1] >= p_min]
            order.sort(key=lambda c: c.screen_plan.depth)
            if not order:  # none can reach the minimum: confirm the most probable ones
                order = sorted((c for c in candidates if c.screen is not None),
                               key=lambda c: -c.screen.probability)
            confirmed: list[RobustCandidate] = []
            for cand in order[:max(1, int(max_confirm))]:
                if screen_name == fidelity_name:
                    plan = cand.screen_plan
                else:
                    plan = plan_at(fidelity_name, cand.target_factor, cand.clearance_margin)
                if plan is None:
                    continue
                est = (cand.screen if screen_name == fidelity_name and n_screen >= samples
                       else estimate(fidelity_name, plan, samples, "confirm", run_client))
                done = replace(cand, plan=plan, confirm=est, plan_result=results.get(
                    (fidelity_name, cand.target_factor, cand.clearance_margin)))
                candidates[candidates.index(cand)] = done
                confirmed.append(done)
                if est.probability >= p_min:
                    chosen, status = done, PlanStatus.SUCCESS
                    break
            if chosen is None and confirmed:
                chosen = max(confirmed, key=lambda c: c.confirm.probability)
            first = rungs[0]
            if nominal_plan is None and first == (1.0, 0.0):
                nominal = next((c for c in candidates if c.plan is not None and
                                (c.target_factor, c.clearance_margin) == first), None)
                nominal_plan = (nominal.plan if nominal is not None else
                                candidates[0].screen_plan if screen_name == fidelity_name
                                else None)
        except _Cancelled:
            status = PlanStatus.CANCELLED
    plan = None if chosen is None else chosen.plan
    est = None if chosen is None else chosen.confirm
    extra = (plan.depth - nominal_plan.depth
             if plan is not None and nominal_plan is not None else math.nan)
    if status is PlanStatus.SUCCESS:
        message = (f"P = {est.probability:.3f} >= {p_min:g} (k = {chosen.target_factor:g}, "
                   f"margin = {1e3 * chosen.clearance_margin:g} mm)")
    elif status is PlanStatus.CANCELLED:
        message = "cancelled"
    elif est is not None:
        message = f"no plan reached P >= {p_min:g}; best P = {est.probability:.3f}"
    else:
        message = "no rung of the ladder gave a plan"
    return RobustPlanResult(status, message, plan, est, p_min, nominal_plan, extra,
                            tuple(candidates), time.perf_counter() - t0)
