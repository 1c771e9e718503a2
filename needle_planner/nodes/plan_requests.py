"""The planner node's request pipeline: message → checked problem → core plan → response.

:meth:`PlanRequests.prepare` converts and validates a request without planning (it is cheap
and runs on the executor thread that received the request, so a refusal is answered at
once, never behind queued plans); :meth:`PlanRequests.run` plans a prepared request (on the
node's one planning thread). Error codes come from the core: every core error carries its
planner status (``planning.status_for_error``). Invalid requests are logged at WARN, internal
errors at ERROR with the request.
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from needle_planner_msgs.srv import PlanInsertion

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.core.planning import (
    ScenePlanner,
    scene_rigid_polygons,
    status_for_error,
    validate_problem,
)
from needle_planner.nodes import conversions as conv

Codes = PlanInsertion.Response

#: planners kept for ``auto`` (one per distinct tolerance asked for), oldest dropped first
MAX_AUTO_PLANNERS = 4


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
                prepared.problem, self.scene.tissue.boundary, self._rigid_polygons)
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
        """Plan a prepared request into ``response``; never raises."""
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
        verified = str(result.verified_fidelity)  # the ladder may climb above the search's
        if verified not in FIDELITY_NAMES:  # "given": a simulator without a ladder
            verified = planner.fidelity.level.name if planner.fidelity else prepared.fidelity
        conv.fill_plan_response(response, result, prepared, verified, stamp)
        self._log.info(
            f"plan: {result.status.name} at {verified} fidelity in "
            f"{time.perf_counter() - t0:.2f} s, {result.simulations} simulations")
        return response

    def internal_error(self, response: Any, exc: BaseException, request: Any,
                       stamp: Time) -> None:
        """Fill INTERNAL_ERROR (logged at ERROR with the request and the traceback)."""
        self._log.error(f"internal error for request {describe(request)}: "
                        f"{traceback.format_exc()}")
        conv.fill_error_response(
            response, Codes.INTERNAL_ERROR, f"internal error ({type(exc).__name__})", stamp)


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
                f"method={request.method}")
    else:
        text = repr(request)
    return " ".join(text.split())[:300]
