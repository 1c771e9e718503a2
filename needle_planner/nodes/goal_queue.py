"""Action goals planned one at a time, with one rule for how each ends.

A goal whose request was refused ends at once (ABORTED with the code). A checked goal waits
in the planning thread's queue without holding an executor thread; when its turn comes it
goes EXECUTING and is planned there, with feedback per iteration. Its terminal state is set in
one place, :meth:`GoalQueue.finish`, under a lock that the cancel callback shares:

- cancel requested (before or during planning) → CANCELED, error code CANCELLED, feasible
  false, nothing published — whatever the planner found;
- else SUCCESS → the plan is published, SUCCEEDED;
- else → ABORTED with the error code and message in the result.

Once ``finish`` has started, cancels are rejected, so no goal reads CANCELED with a plan on
``~/plan``. A goal cancelled while queued is finished at once and skipped by the worker.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from needle_planner_msgs.action import PlanInsertion as PlanAction
from rclpy.action import CancelResponse

from needle_planner.nodes import conversions as conv
from needle_planner.nodes.plan_requests import Codes, SampleProgress
from needle_planner.nodes.serial_worker import SerialWorker

#: how long a cancel of a queued goal waits for rclpy to mark the goal CANCELING [s]
CANCEL_MARK_TIMEOUT_S = 5.0


class GoalQueue:
    """The action side of the planner node.

    Parameters
    ----------
    worker : SerialWorker
        The node's planning thread.
    run : callable
        ``run(prepared, result, feedback)`` plans into ``result``; ``feedback(info)`` is called
        per planner iteration (``info`` an ``IterationInfo``), per batch of uncertainty
        samples (a ``plan_requests.SampleProgress``) or to poll (None; nothing is published),
        and returns True to stop.
    publish : callable
        ``publish(result)`` publishes a feasible plan.
    """

    def __init__(self, worker: SerialWorker, run: Callable[[Any, Any, Any], None],
                 publish: Callable[[Any], None]) -> None:
        self._worker = worker
        self._run = run
        self._publish = publish
        self._lock = threading.Lock()
        self._goals: dict[bytes, tuple[str, Any]] = {}  # goal id -> (state, result)
        self._started: dict[bytes, float] = {}  # goal id -> time.monotonic() planning began

    def accept(self, goal: Any, prepared: conv.PlanRequest | None, result: Any) -> None:
        """An accepted goal: finished now when refused (``prepared`` None), else queued."""
        if prepared is None:
            goal.execute(lambda g: self.finish(g, result))
            return
        with self._lock:
            self._goals[bytes(goal.goal_id.uuid)] = ("queued", result)
        self._worker.submit(lambda: self._plan(goal, prepared, result))

    def execute(self, goal: Any) -> Any:
        """Default execute callback (unused: every goal is executed with its own)."""
        return self.finish(goal, PlanAction.Result())

    def _plan(self, goal: Any, prepared: conv.PlanRequest, result: Any) -> None:
        key = bytes(goal.goal_id.uuid)
        with self._lock:
            if self._goals.get(key, ("",))[0] != "queued":
                return  # cancelled while queued: already finished by cancel()
            self._goals[key] = ("running", result)
            self._started[key] = time.monotonic()
        done = threading.Event()
        goal.execute(lambda g: done.wait() and self.finish(g, result))
        try:
            self._run(prepared, result, lambda info: self._feedback(goal, info))
        finally:
            self._started.pop(key, None)
            done.set()

    def _feedback(self, goal: Any, info: Any) -> bool:
        if isinstance(info, SampleProgress):
            goal.publish_feedback(PlanAction.Feedback(
                phase=info.phase, samples_done=info.done, samples_total=info.total,
                elapsed=time.monotonic() - self._started.get(bytes(goal.goal_id.uuid), 0.0),
                best_cost=conv.INFINITE_DISTANCE))
        elif info is not None:
            feedback = PlanAction.Feedback(
                iteration=int(info.iteration), best_cost=conv.finite_or(info.best_cost),
                elapsed=float(info.elapsed_s), simulations=int(info.simulations),
                phase="plan")
            if info.best_plan is not None:
                feedback.best_plan = conv.plan_to_msg(info.best_plan)
            goal.publish_feedback(feedback)
        return bool(goal.is_cancel_requested)

    def cancel(self, goal: Any) -> CancelResponse:
        """Cancel callback: accepted unless the outcome is being sent; a queued goal ends now."""
        with self._lock:
            state, result = self._goals.get(bytes(goal.goal_id.uuid), ("", None))
            if state == "finishing":
                return CancelResponse.REJECT
            if state == "queued":
                self._goals[bytes(goal.goal_id.uuid)] = ("cancelled", result)
                conv.fill_error_response(result, Codes.CANCELLED, "cancelled while queued")
                threading.Thread(target=self._end_cancelled, args=(goal, result),
                                 daemon=True).start()
        return CancelResponse.ACCEPT

    def _end_cancelled(self, goal: Any, result: Any) -> None:
        """Finish a goal cancelled while queued, once rclpy has marked it CANCELING."""
        deadline = time.monotonic() + CANCEL_MARK_TIMEOUT_S
        while not goal.is_cancel_requested and time.monotonic() < deadline:
            time.sleep(0.005)
        goal.execute(lambda g: self.finish(g, result))

    def finish(self, goal: Any, result: Any) -> Any:
        """Set the goal's terminal state from its result (see the module docstring)."""
        key = bytes(goal.goal_id.uuid)
        with self._lock:
            self._goals[key] = ("finishing", result)
            if goal.is_cancel_requested:
                if result.error_code != Codes.CANCELLED:
                    result.error_msg = f"cancelled ({result.error_msg})"
                result.error_code, result.feasible = Codes.CANCELLED, False
                goal.canceled()
            elif result.error_code == Codes.SUCCESS:
                self._publish(result)
                goal.succeed()
            else:
                goal.abort()
            del self._goals[key]
        return result
