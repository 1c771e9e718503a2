"""The planner node's request pipeline: message → checked problem → core plan → response.

:meth:`PlanRequests.prepare` converts and validates a request without planning (it is cheap
and runs on the executor thread that received the request, so a refusal is answered at
once, never behind queued plans); :meth:`PlanRequests.run` plans a prepared request (on the
node's one planning thread). Error codes come from the core: every core error carries its
planner status (``planning.status_for_error``). Invalid requests are logged at WARN, internal
errors at ERROR with the request.

A robust request (``min_success_probability > 0``) is planned by the function the CLI's
``plan --min-success`` calls, :func:`needle_planner.analysis.uncertainty.plan_robust`, on the
scene with the request's problem (:func:`request_scene`); the returned plan's path and
verified numbers are those of the ``PlanResult`` ``plan_robust`` planned it with
(``RobustCandidate.plan_result``).
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from needle_planner_msgs.srv import PlanInsertion

from needle_planner.analysis import uncertainty
from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.core.planning import (
    PlanningProblem,
    PlanResult,
    PlanStatus,
    ScenePlanner,
    scene_rigid_names,
    scene_rigid_polygons,
    status_for_error,
    validate_problem,
)
from needle_planner.core.scene import Scene, Tolerances
from needle_planner.nodes import conversions as conv

Codes = PlanInsertion.Response

#: planners kept for ``auto`` (one per distinct tolerance asked for), oldest dropped first
MAX_AUTO_PLANNERS = 4


@dataclass(frozen=True)
class SampleProgress:
    """Progress of a robust request: ``done`` of ``total`` samples of one ``phase``.

    ``phase`` is ``"screen"`` or ``"confirm"`` (``analysis.uncertainty.plan_robust``).
    """

    phase: str
    done: int
    total: int


def request_scene(scene: Scene, problem: PlanningProblem) -> Scene:
    """The scene with a request's target, obstacles, limits and tolerances (robust planning).

    ``plan_robust`` plans the scene's own request; this is how a request's problem reaches
    it. The tissue, needle, simulation and ``uncertainty:`` block stay the scene's.
    """
    return replace(scene, target=problem.target, obstacles=tuple(problem.obstacles),
                   insertion=problem.limits,
                   tolerances=Tolerances(float(problem.target_tolerance),
                                         float(problem.obstacle_clearance)))


class PlanRequests:
    """Requests of one scene planned with the core's ``ScenePlanner`` (one per fidelity).

    Parameters
    ----------
    scene : Scene
        The node's scene.
    logger : rclpy logger
        Where refusals (WARN), plans (INFO) and internal errors (ERROR) are logged.
    """

    def __init__(self, scene: Any, logger: Any) -> None:
        self.scene = scene
        self._log = logger
        self._rigid_polygons = scene_rigid_polygons(scene)
        self._rigid_names = scene_rigid_names(scene)
        self._planners: dict[tuple[str, float | None], ScenePlanner] = {}

    def planner(self, fidelity: str, tolerance: float | None = None,
                budget_s: float | None = None) -> ScenePlanner:
        """The (cached) planner of a fidelity name, from ``ScenePlanner.from_scene``.

        The core's factory applies the CLI's rules (stiff-tissue rule; ``auto`` calibrated
        once per scene within ``budget_s``). A planner per name; for ``auto`` one per
        tolerance [m] asked for (at most ``MAX_AUTO_PLANNERS``, the oldest dropped first).
        """
        key = (fidelity, tolerance if fidelity == "auto" else None)
        if key not in self._planners:
            autos = [k for k in self._planners if k[0] == "auto"]
            if fidelity == "auto" and len(autos) >= MAX_AUTO_PLANNERS:
                del self._planners[autos[0]]
            self._planners[key] = ScenePlanner.from_scene(
                self.scene, fidelity, tolerance=tolerance, budget_s=budget_s)
        return self._planners[key]

    def refuse(self, response: Any, code: int, message: str, stamp: Time) -> Any:
        """Fill an error response for a request that is not planned (logged at WARN)."""
        self._log.warning(f"request refused: {code_name(code)}: {message}")
        return conv.fill_error_response(response, code, message, stamp)

    def prepare(self, request: Any, response: Any, defaults: conv.NodeDefaults,
                stamp: Time) -> conv.PlanRequest | None:
        """The checked request, or None after filling ``response`` with its refusal."""
        try:
            prepared = conv.request_to_plan_request(request, self.scene, defaults)
            invalid = validate_problem(
                prepared.problem, self.scene.tissue.boundary, self._rigid_polygons,
                self._rigid_names)
        except NeedlePlannerError as exc:
            self.refuse(response, int(status_for_error(exc)), str(exc), stamp)
            return None
        except Exception as exc:  # noqa: BLE001 - a bad request must not kill the node
            return self.internal_error(response, exc, request, stamp)
        if invalid is not None:
            self.refuse(response, int(invalid[0]), invalid[1], stamp)
            return None
        return prepared

    def run(
        self,
        prepared: conv.PlanRequest,
        response: Any,
        stamp: Time,
        callback: Callable[[Any], Any] | None = None,
    ) -> Any:
        """Plan a prepared request into ``response``; never raises.

        ``callback(info)`` gets each planner iteration (an ``IterationInfo``) and, for a
        robust request, each batch of samples (a :class:`SampleProgress`), and is polled with
        None; it returns True to cancel.
        """
        if prepared.min_success_probability > 0.0:
            return self._run_robust(prepared, response, stamp, callback)
        t0 = time.perf_counter()
        problem = prepared.problem
        try:
            budget = float(problem.max_planning_time)
            planner = self.planner(prepared.fidelity, float(problem.target_tolerance),
                                   budget if math.isfinite(budget) else None)
            result = planner.plan(problem, method=prepared.method, callback=callback)
        except NeedlePlannerError as exc:
            return self.refuse(response, int(status_for_error(exc)), str(exc), stamp)
        except Exception as exc:  # noqa: BLE001 - every failure becomes an error code
            return self.internal_error(response, exc, prepared, stamp)
        verified = _verified_level(result, planner, prepared.fidelity)
        conv.fill_plan_response(response, result, prepared, verified, stamp)
        self._log.info(
            f"plan: {result.status.name} at {verified} fidelity in "
            f"{time.perf_counter() - t0:.2f} s, {result.simulations} simulations")
        return response

    def _run_robust(self, prepared: conv.PlanRequest, response: Any, stamp: Time,
                    callback: Callable[[Any], Any] | None) -> Any:
        """Plan a robust request (``plan_robust``) into ``response``; never raises."""
        t0 = time.perf_counter()
        problem = prepared.problem
        budget = float(problem.max_planning_time)

        def progress(phase: str, done: int, total: int) -> None:
            if callback is not None:
                callback(SampleProgress(phase, int(done), int(total)))

        def cancelled() -> bool:
            return callback is not None and bool(callback(None))

        try:
            res = uncertainty.plan_robust(
                request_scene(self.scene, problem), prepared.min_success_probability,
                samples=prepared.uncertainty_samples, fidelity_name=prepared.fidelity,
                planning_time=budget if math.isfinite(budget) else None,
                scheduler_address=prepared.scheduler_address, progress=progress,
                cancel=cancelled)
            verified = self._robust_verification(prepared, res)
        except NeedlePlannerError as exc:
            return self.refuse(response, int(status_for_error(exc)), str(exc), stamp)
        except Exception as exc:  # noqa: BLE001 - every failure becomes an error code
            return self.internal_error(response, exc, prepared, stamp)
        fill_robust_response(response, res, verified, prepared, stamp)
        self._log.info(
            f"robust plan: {res.status.name}, P = {res.success_probability:.3f} "
            f"(min {prepared.min_success_probability:g}) in {time.perf_counter() - t0:.2f} s")
        return response

    def _robust_verification(self, prepared: conv.PlanRequest,
                             res: uncertainty.RobustPlanResult) -> tuple[PlanResult, str] | None:
        """The ``PlanResult`` (and verified level) ``plan_robust`` got for ``res.plan``.

        None when there is no plan (the verification fields are then sent as not verified).
        """
        rung = next((c for c in res.candidates if res.plan is not None and c.plan == res.plan
                     and c.plan_result is not None), None)
        if rung is None:
            return None
        planner = self.planner(prepared.fidelity, float(prepared.problem.target_tolerance))
        return rung.plan_result, _verified_level(rung.plan_result, planner, prepared.fidelity)

    def internal_error(self, response: Any, exc: BaseException, request: Any,
                       stamp: Time) -> None:
        """Fill INTERNAL_ERROR (logged at ERROR with the request and the traceback)."""
        self._log.error(f"internal error for request {describe(request)}: "
                        f"{traceback.format_exc()}")
        conv.fill_error_response(
            response, Codes.INTERNAL_ERROR, f"internal error ({type(exc).__name__})", stamp)


def _verified_level(result: PlanResult, planner: ScenePlanner, fidelity: str) -> str:
    """The fidelity name a plan was verified at (the ladder may climb above the search's)."""
    verified = str(result.verified_fidelity)
    if verified not in FIDELITY_NAMES:  # "given": a simulator without a ladder
        verified = planner.fidelity.level.name if planner.fidelity else fidelity
    return verified


def fill_robust_response(response: Any, res: uncertainty.RobustPlanResult,
                         verified: tuple[PlanResult, str] | None, prepared: conv.PlanRequest,
                         stamp: Time) -> Any:
    """A ``PlanInsertion`` response of a robust request.

    The status, message and plan are ``plan_robust``'s; the path, tip error, clearance and
    verification fields the re-planned rung's (``verified``; without it: empty path, NaN);
    ``feasible`` requires SUCCESS (``P >= min_success_probability``) and the verification's
    feasibility (at the rung's tightened tolerances, so also at the request's).
    """
    if verified is None:
        conv.fill_error_response(response, int(res.status), res.message, stamp)
        if res.plan is not None:
            response.plan = conv.plan_to_msg(res.plan, prepared.problem, None, stamp)
    else:
        result, level = verified
        conv.fill_plan_response(response, result, prepared, level, stamp)
        response.error_code, response.error_msg = int(res.status), str(res.message)
        response.feasible = bool(res.status is PlanStatus.SUCCESS and result.feasible)
    response.planning_time = float(res.wall_time_s)
    conv.fill_success_fields(response, res.estimate)
    return response


def code_name(code: int) -> str:
    """Name of a ``PlanInsertion`` error code (``INVALID_LIMITS`` for 13)."""
    for name in dir(Codes):
        if name.isupper() and getattr(Codes, name) == code:
            return name
    return str(code)


def describe(request: Any) -> str:
    """One line naming a request (a prepared one by its problem), at most 300 characters."""
    if isinstance(request, conv.PlanRequest):
        p = request.problem
        text = (f"target={np.asarray(p.target, dtype=float).tolist()} "
                f"obstacles={len(p.obstacles)} tolerance={p.target_tolerance!r} m "
                f"clearance={p.obstacle_clearance!r} m bevel={p.bevel} "
                f"budget={p.max_planning_time!r} s fidelity={request.fidelity} "
                f"method={request.method} max_bevel_flips={p.max_bevel_flips} "
                f"min_success={request.min_success_probability!r}")
    else:
        text = repr(request)
    return " ".join(text.split())[:300]
