"""Fixtures of the node tests: nodes in their own processes, a client node in this one.

DDS stays on this machine and on a domain of this run: the domain id is claimed (with a lock
held for the whole session) before rclpy is initialised, and the node processes inherit it.
The ROS environment comes from ``scripts/env.sh`` (``make test`` runs pytest inside it).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from needle_planner.nodes.dds_isolation import claim_domain_id

ROOT = Path(__file__).resolve().parents[2]
SCENES = Path(__file__).resolve().parent / "scenes"
SMALL_SCENE = SCENES / "small_square.yaml"

DOMAIN_ID = claim_domain_id()

try:
    import rclpy
    from needle_planner_msgs.srv import PlanInsertion  # noqa: F401 - availability check
    from rclpy.executors import SingleThreadedExecutor
except ImportError as exc:  # pragma: no cover - environment problem, reported loudly
    raise RuntimeError(
        "the node tests need the ROS 2 environment of this tree: run `make test`, or "
        f"`source scripts/env.sh` after `make setup` (import failed: {exc})"
    ) from exc


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test of this folder ``ros`` (deselect them with ``-m "not ros"``)."""
    here = Path(__file__).resolve().parent
    for item in items:
        if here in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.ros)


class NodeProcess:
    """A node started as ``python -m needle_planner.nodes.<module>`` from the source tree."""

    def __init__(
        self, module: str, params: dict[str, Any], log_path: Path, name: str | None = None
    ) -> None:
        args = ["--ros-args"] + (["-r", f"__node:={name}"] if name else [])
        for key, value in params.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            args += ["-p", f"{key}:={text}"]
        self.log_path = log_path
        self._log = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in stop()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
        env["PYTHONUNBUFFERED"] = "1"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", f"needle_planner.nodes.{module}", *args],
            cwd=ROOT,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )

    def log(self) -> str:
        """Everything the node printed so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def alive(self) -> bool:
        """True while the process runs."""
        return self.proc.poll() is None

    def stop(self) -> int:
        """SIGINT, then wait (kill after 10 s); returns the exit code.

        A node still running after 10 s is asked for its threads' stacks first (``SIGUSR1``,
        ``nodes/runner.py``), so that the log says where it hung.
        """
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._log.write("\n[test] no exit 10 s after SIGINT; the node's threads:\n")
                self._log.flush()
                self.proc.send_signal(signal.SIGUSR1)
                try:
                    self.proc.wait(timeout=2)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        if not self._log.closed:
            self._log.write(f"\n[test] the node process ended with exit code "
                            f"{self.proc.returncode}\n")
            self._log.close()
        return self.proc.returncode


@pytest.fixture(scope="session")
def ros() -> Iterator[Any]:
    """Initialise rclpy for this test process and yield a client node."""
    rclpy.init()
    node = rclpy.create_node("test_client")
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


@pytest.fixture(scope="session")
def spin(ros: Any) -> Callable[..., Any]:
    """``spin(future, timeout)``: spin the client node until the future is done."""
    executor = SingleThreadedExecutor()
    executor.add_node(ros)

    def run(future: Any, timeout: float = 60.0) -> Any:
        executor.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done(), f"no answer within {timeout} s"
        return future.result()

    run.executor = executor  # type: ignore[attr-defined]
    return run


@pytest.fixture(scope="session")
def start_node(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., NodeProcess]]:
    """Factory starting node processes; all are stopped at the end of the session."""
    started: list[NodeProcess] = []
    logs = tmp_path_factory.mktemp("node_logs")

    def start(module: str, name: str | None = None, **params: Any) -> NodeProcess:
        log = logs / f"{name or module}_{len(started)}.log"
        node = NodeProcess(module, params, log, name)
        started.append(node)
        return node

    start.started = started  # type: ignore[attr-defined]
    yield start
    for node in started:
        node.stop()


#: what rclpy logs when the middleware drops a reply: Fast DDS waits 100 ms for the client's
#: response reader to match the service's response writer and then drops the response
#: (ros2/rmw_fastrtps#390, #467). It happens to an immediate reply (a refused request, a
#: scene error) sent right after a client has discovered the service on a loaded machine.
DROPPED_REPLY = "failed to send response (timeout)"


def dropped_replies(nodes: list[NodeProcess]) -> int:
    """How many replies the middleware of these node processes dropped so far."""
    return sum(node.log().count(DROPPED_REPLY) for node in nodes)


def first_exchange(send: Callable[[], Any], node: NodeProcess, timeout: float = 30.0) -> Any:
    """One answered request of a client spun in its own thread, before a test's figures count.

    ``send()`` sends the request (a service call or an action goal) and returns its future.
    The middleware may drop an immediate reply to a client it has just discovered
    (:data:`DROPPED_REPLY`); that is discovery, not the node, so the request is sent again
    1, 2, 4, ... s later, and only when the node's log shows the drop.
    """
    for attempt in range(5):
        dropped = dropped_replies([node])
        future = send()
        done = threading.Event()
        future.add_done_callback(lambda _f, done=done: done.set())
        if done.wait(timeout):
            return future.result()
        assert dropped_replies([node]) > dropped, f"no answer in {timeout} s:\n{node.log()}"
        time.sleep(2.0 ** attempt)  # discovery is still under way: give it time
    raise AssertionError(f"five replies dropped in a row:\n{node.log()}")


def _answered(spin: Callable[..., Any], nodes: list, send: Callable[[], Any],
              forget: Callable[[Any], None], timeout: float, what: str) -> Any:
    """Spin until the future of ``send()`` is done; send again after a logged dropped reply.

    Like a careful client: when a node's log shows that the middleware dropped a reply
    (:data:`DROPPED_REPLY`) while this request waited, it is sent again 1, 2, 4, ... s after
    the drop (discovery may still be under way), at most five times (``forget(future)`` drops
    the old one); any other missing answer fails after ``timeout`` seconds.
    """
    deadline = time.monotonic() + timeout
    dropped = dropped_replies(nodes)
    future = send()
    resend_at, backoff, sends = math.inf, 1.0, 1
    while time.monotonic() < deadline:
        spin.executor.spin_until_future_complete(future, timeout_sec=0.25)
        if future.done():
            return future.result()
        now = time.monotonic()
        if resend_at == math.inf and dropped_replies(nodes) > dropped:
            resend_at = now + backoff  # discovery is still under way: give it time
        if now >= resend_at and sends < 6:
            forget(future)
            dropped = dropped_replies(nodes)
            future = send()
            resend_at, backoff, sends = math.inf, 2.0 * backoff, sends + 1
    raise AssertionError(f"no answer from {what} within {timeout} s ({sends} sends)")


@pytest.fixture(scope="session")
def call(spin: Callable[..., Any], start_node: Any) -> Callable[..., Any]:
    """``call(client, request, timeout)``: one service call and its response.

    Re-sent after a logged dropped reply (:func:`_answered`).
    """

    def run(client: Any, request: Any, timeout: float = 60.0) -> Any:
        return _answered(spin, start_node.started, lambda: client.call_async(request),
                         client.remove_pending_request, timeout, client.srv_name)

    return run


@pytest.fixture(scope="session")
def send_goal(spin: Callable[..., Any], start_node: Any) -> Callable[..., Any]:
    """``send_goal(action_client, goal, timeout, feedback_callback=None)``: the goal handle.

    Re-sent after a logged dropped goal response (:func:`_answered`); a goal whose response
    was dropped may still run on the server, and its feedback and result are not this one's.
    """

    def run(action: Any, goal: Any, timeout: float = 60.0,
            feedback_callback: Callable[[Any], None] | None = None) -> Any:
        return _answered(
            spin, start_node.started,
            lambda: action.send_goal_async(goal, feedback_callback=feedback_callback),
            lambda _future: None, timeout, action._action_name)

    return run


def wait_for_service(client: Any, node: NodeProcess, timeout: float = 120.0) -> None:
    """Wait for a service of a node process (fail early with its log if it died)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if client.wait_for_service(timeout_sec=0.5):
            return
        assert node.alive(), f"node exited:\n{node.log()}"
    raise AssertionError(f"service {client.srv_name} not up after {timeout} s:\n{node.log()}")
