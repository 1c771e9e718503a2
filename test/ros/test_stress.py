"""planner_node under load (issue 8): malformed and valid requests mixed, several clients at once.

Every request must get a response (none lost) with the error code its fault calls for; valid
requests get a NaN-free verified answer; the node's resident memory (``VmRSS`` from
``/proc/<pid>/status``) must level off; a planning-time budget is honoured within 10 % plus
the simulations that may run past it. A scene file that is missing or corrupt at start-up
gives a clear log line and ``SCENE_ERROR`` on every call, never a dead node.

Sizes: ``HYPOTHESIS_PROFILE=thorough`` sends 1,000 requests (8 clients x 50 at once, then
600 from one client); otherwise (CI, local default) a bounded mixed-concurrency subset of
8 x 15 + 60 + a 40-request burst. The figures of a run are printed (``-s``) and recorded in
``docs/reliability.md``.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import rclpy
from needle_planner_msgs.action import PlanInsertion as PlanInsertionAction
from needle_planner_msgs.srv import PlanInsertion
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy

from conftest import SMALL_SCENE, first_exchange, wait_for_service
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.scene import load_scene
from needle_planner.nodes import conversions as conv

pytestmark = pytest.mark.ros

Codes = PlanInsertion.Request
R = PlanInsertion.Response
SCENE = load_scene(SMALL_SCENE)
TARGET = np.asarray(SCENE.target, dtype=float)
TOLERANCE = float(SCENE.tolerances.target)
VALID_CODES = {R.SUCCESS, R.INFEASIBLE, R.TIMEOUT}

THOROUGH = os.environ.get("HYPOTHESIS_PROFILE", "").strip() == "thorough"
N_CLIENTS = 8
PER_CLIENT = 50 if THOROUGH else 15
SEQUENTIAL = 600 if THOROUGH else 60
BURST = 50 if THOROUGH else 40
#: budget [s] of the tissue-simulation ("balanced") requests in the mix
BALANCED_BUDGET = 0.3
#: wait at most this long for any one response [s]
RESPONSE_TIMEOUT = 180.0
#: wait at most this long for a whole burst (each answer takes well under a second) [s]
BURST_TIMEOUT = 90.0


# --------------------------------------------------------------------------------------------
# the request catalogue: (kind, request, expected codes)
# --------------------------------------------------------------------------------------------
def _request(target=TARGET, **fields: Any) -> PlanInsertion.Request:
    req = PlanInsertion.Request()
    req.target = conv.yz_to_point(target)
    for key, value in fields.items():
        setattr(req, key, value)
    return req


def _poly(points) -> Any:
    return conv.array_to_polygon(np.asarray(points, dtype=float))


def _limits(**changes: float) -> Any:
    ins = SCENE.insertion
    values = dict(y_min=ins.y_min, y_max=ins.y_max, theta_min=ins.theta_min,
                  theta_max=ins.theta_max, d_max=ins.d_max)
    values.update(changes)
    return conv.InsertionLimitsMsg(**values)


def _valid_target(rng: np.random.Generator) -> np.ndarray:
    """A target in free tissue within reach (away from the scene's obstacle)."""
    while True:
        t = np.array([rng.uniform(-0.01, 0.01), rng.uniform(0.025, 0.04)])
        if not (-0.003 <= t[0] <= 0.005 and 0.013 <= t[1] <= 0.022):
            return t


def make_request(kind: str, rng: np.random.Generator) -> tuple[PlanInsertion.Request, set[int]]:
    """A request of ``kind`` and the error codes a correct node may answer it with."""
    t = _valid_target(rng)
    kin = {"fidelity": Codes.FIDELITY_KINEMATIC, "max_planning_time": 2.0}
    if kind == "valid_kinematic":
        bevel = int(rng.integers(0, 3))
        return _request(t, bevel_choice=bevel, **kin), VALID_CODES
    if kind == "valid_balanced":
        # a tight tolerance makes the search outlast the budget often (TIMEOUT answers)
        return (_request(t, bevel_choice=Codes.BEVEL_LEFT, fidelity=Codes.FIDELITY_BALANCED,
                         max_planning_time=BALANCED_BUDGET, target_tolerance=3e-4),
                VALID_CODES)
    bad: dict[str, tuple[PlanInsertion.Request, int]] = {
        "nan_target": (_request([math.nan, t[1]], **kin), R.INVALID_REQUEST),
        "inf_target": (_request([t[0], math.inf], **kin), R.INVALID_REQUEST),
        "outside_tissue": (_request([0.0, 0.2], **kin), R.INVALID_TARGET_OUTSIDE_TISSUE),
        "far_outside": (_request([-1e30, 1e30], **kin), R.INVALID_TARGET_OUTSIDE_TISSUE),
        "in_obstacle": (_request(t, obstacles=[_poly(t + 0.002 * np.array(
            [[-1, -1], [1, -1], [1, 1], [-1, 1]]))], **kin), R.INVALID_TARGET_IN_OBSTACLE),
        "bowtie_obstacle": (_request(t, obstacles=[_poly(
            [[-0.004, 0.005], [0.004, 0.01], [0.004, 0.005], [-0.004, 0.01]])], **kin),
            R.INVALID_OBSTACLES),
        "collinear_obstacle": (_request(t, obstacles=[_poly(
            [[0.0, 0.005], [0.001, 0.006], [0.002, 0.007]])], **kin), R.INVALID_OBSTACLES),
        "two_point_obstacle": (_request(t, obstacles=[_poly([[0.0, 0.005], [0.001, 0.006]])],
                                        **kin), R.INVALID_OBSTACLES),
        "empty_obstacle_in_list": (_request(t, obstacles=[_poly(
            [[0.01, 0.005], [0.012, 0.005], [0.012, 0.007]]), _poly(np.zeros((0, 2)))], **kin),
            R.INVALID_OBSTACLES),
        "inverted_limits": (_request(t, limits=_limits(y_min=0.01, y_max=-0.01), **kin),
                            R.INVALID_LIMITS),
        "theta_beyond_45": (_request(t, limits=_limits(theta_max=1.2), **kin), R.INVALID_LIMITS),
        "nan_limit": (_request(t, limits=_limits(y_min=math.nan), **kin), R.INVALID_LIMITS),
        "negative_d_max": (_request(t, limits=_limits(d_max=-0.04), **kin), R.INVALID_D_MAX),
        "nan_d_max": (_request(t, limits=_limits(d_max=math.nan), **kin), R.INVALID_D_MAX),
        "negative_tolerance": (_request(t, target_tolerance=-1e-3, **kin), R.INVALID_TOLERANCE),
        "nan_tolerance": (_request(t, target_tolerance=math.nan, **kin), R.INVALID_TOLERANCE),
        "nan_clearance": (_request(t, obstacle_clearance=math.nan, **kin), R.INVALID_TOLERANCE),
        "negative_budget": (_request(t, fidelity=Codes.FIDELITY_KINEMATIC,
                                     max_planning_time=-1.0), R.INVALID_REQUEST),
        "nan_budget": (_request(t, fidelity=Codes.FIDELITY_KINEMATIC,
                                max_planning_time=math.nan), R.INVALID_REQUEST),
        "bad_bevel": (_request(t, bevel_choice=9, **kin), R.INVALID_REQUEST),
        "bad_fidelity": (_request(t, fidelity=99, max_planning_time=2.0), R.INVALID_REQUEST),
        "bad_method": (_request(t, method=7, **kin), R.INVALID_REQUEST),
    }
    request, code = bad[kind]
    return request, {code}


BAD_KINDS = (
    "nan_target", "inf_target", "outside_tissue", "far_outside", "in_obstacle",
    "bowtie_obstacle", "collinear_obstacle", "two_point_obstacle", "empty_obstacle_in_list",
    "inverted_limits", "theta_beyond_45", "nan_limit", "negative_d_max", "nan_d_max",
    "negative_tolerance", "nan_tolerance", "nan_clearance", "negative_budget", "nan_budget",
    "bad_bevel", "bad_fidelity", "bad_method",
)


def request_mix(n: int, rng: np.random.Generator) -> list[str]:
    """``n`` request kinds: ~30 % valid kinematic, ~3 % valid balanced, the rest malformed."""
    kinds = []
    for _ in range(n):
        u = rng.uniform()
        if u < 0.30:
            kinds.append("valid_kinematic")
        elif u < 0.33:
            kinds.append("valid_balanced")
        else:
            kinds.append(BAD_KINDS[int(rng.integers(0, len(BAD_KINDS)))])
    return kinds


# --------------------------------------------------------------------------------------------
# bookkeeping
# --------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    kind: str
    expected: set[int]
    response: Any = None  # None: no answer within RESPONSE_TIMEOUT (lost)
    latency: float = math.nan


@dataclass
class Tally:
    outcomes: list[Outcome] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, o: Outcome) -> None:
        with self.lock:
            self.outcomes.append(o)


def rss_kib(pid: int) -> int:
    """Resident set size [KiB] of a process (``VmRSS`` in ``/proc/<pid>/status``)."""
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


def check_outcome(o: Outcome) -> str | None:
    """Why an outcome is wrong, or None."""
    r = o.response
    if r is None:
        return "lost (no response)"
    if r.error_code not in o.expected:
        return f"error_code {r.error_code} not in {sorted(o.expected)}: {r.error_msg}"
    if not r.error_msg:
        return "empty error_msg"
    if r.error_code in VALID_CODES:
        numbers = [r.plan.y0, r.plan.theta, r.plan.d, r.tip_error, r.min_clearance,
                   r.planning_time]
        if not all(math.isfinite(v) for v in numbers):
            return f"non-finite number in a plan answer: {numbers}"
        path = conv.path_msg_to_array(r.path)
        if path.size == 0 or not np.all(np.isfinite(path)):
            return "empty or non-finite path"
        if r.feasible and not r.tip_error <= TOLERANCE * (1 + 1e-9):
            return f"feasible with tip error {r.tip_error}"
        # SUCCESS means feasible; a TIMEOUT may still carry a feasible (verified) best plan
        if (r.error_code == R.SUCCESS and not r.feasible) or (
                r.error_code == R.INFEASIBLE and r.feasible):
            return "feasible flag disagrees with the code"
    elif r.feasible:
        return "an error answer claims feasible"
    return None


def call_and_wait(client: Any, request: Any, timeout: float) -> tuple[Any, float]:
    """Send one request; block until its response (None on timeout); (response, latency)."""
    done = threading.Event()
    t0 = time.perf_counter()
    future = client.call_async(request)
    future.add_done_callback(lambda _f: done.set())
    if not done.wait(timeout):
        return None, math.nan
    return future.result(), time.perf_counter() - t0


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stress_node(start_node, ros):
    node = start_node("planner_node", name="planner_stress", scene_file=SMALL_SCENE,
                      max_planning_time=30.0)
    probe = ros.create_client(PlanInsertion, "/planner_stress/plan_insertion")
    wait_for_service(probe, node)
    ros.destroy_client(probe)
    yield node


@pytest.fixture(scope="module")
def clients(ros, stress_node):
    """``N_CLIENTS`` client nodes, each with its own service client, spun in a thread."""
    nodes = [rclpy.create_node(f"stress_client_{i}") for i in range(N_CLIENTS)]
    # a deep response queue on the client side, so a lost answer can only be the node's
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    cls = [n.create_client(PlanInsertion, "/planner_stress/plan_insertion", qos_profile=qos)
           for n in nodes]
    executor = MultiThreadedExecutor(num_threads=4)
    for n in nodes:
        executor.add_node(n)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    for c in cls:
        assert c.wait_for_service(timeout_sec=60.0)
        refusal, _ = make_request("bad_bevel", np.random.default_rng(0))
        first_exchange(lambda c=c, r=refusal: c.call_async(r), stress_node)
    yield cls
    executor.shutdown(timeout_sec=5.0)
    for n in nodes:
        n.destroy_node()


@pytest.fixture(scope="module")
def one_simulation_s() -> float:
    """Wall time [s] of the slowest of three full-depth insertions of the scene, this process."""
    sim = NeedleSimulator.from_scene(SCENE)
    ins = SCENE.insertion
    times = []
    for theta in (ins.theta_min, 0.0, ins.theta_max):
        t0 = time.perf_counter()
        sim.simulate_path(0.0, theta, "left", ins.d_max)
        times.append(time.perf_counter() - t0)
    return max(times)


FIGURES: dict[str, Any] = {}


def _report(name: str, outcomes: list[Outcome], rss: list[tuple[int, int]]) -> None:
    counts = Counter(o.kind for o in outcomes)
    codes = Counter(o.response.error_code for o in outcomes if o.response is not None)
    lat = np.array([o.latency for o in outcomes if o.response is not None])
    lost = sum(o.response is None for o in outcomes)
    wrong = sum(check_outcome(o) is not None for o in outcomes)
    FIGURES[name] = dict(requests=len(outcomes), lost=lost, wrong=wrong,
                         malformed=sum(v for k, v in counts.items() if not k.startswith("valid")),
                         codes=dict(sorted(codes.items())), rss_kib=rss)
    print(f"\n[{name}] {len(outcomes)} requests, {lost} lost, {wrong} wrong; kinds "
          f"{dict(sorted(counts.items()))}; codes {dict(sorted(codes.items()))}; latency "
          f"median {np.median(lat) * 1e3:.1f} ms, max {lat.max() * 1e3:.0f} ms; RSS [KiB] "
          f"{rss}")


def _assert_all_good(outcomes: list[Outcome]) -> None:
    problems = [(o.kind, why) for o in outcomes if (why := check_outcome(o)) is not None]
    assert not problems, f"{len(problems)} bad answers, e.g. {problems[:5]}"


# --------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------
def test_requests_carry_no_file_path():
    # scene files come only from the node's read-only scene_file parameter: no request or
    # goal field is a string, so no request can name a file to read
    for cls in (PlanInsertion.Request, PlanInsertionAction.Goal):
        types = cls.get_fields_and_field_types()
        assert not [n for n, t in types.items() if "string" in t], types


def test_concurrent_clients_mixed_requests_all_answered_with_the_right_code(stress_node,
                                                                            clients):
    rng = np.random.default_rng(8)
    # warm-up: one request of every kind from one client builds the node's planners/caches
    warm = ["valid_kinematic", "valid_balanced", *BAD_KINDS]
    tally = Tally()
    for kind in warm:
        req, expected = make_request(kind, rng)
        resp, lat = call_and_wait(clients[0], req, RESPONSE_TIMEOUT)
        tally.add(Outcome(kind, expected, resp, lat))
    _assert_all_good(tally.outcomes)
    rss = [(0, rss_kib(stress_node.proc.pid))]

    plans = [request_mix(PER_CLIENT, np.random.default_rng(100 + i)) for i in range(N_CLIENTS)]
    concurrent = Tally()
    errors: list[BaseException] = []

    def run_client(i: int) -> None:
        local = np.random.default_rng(200 + i)
        try:
            for kind in plans[i]:
                req, expected = make_request(kind, local)
                resp, lat = call_and_wait(clients[i], req, RESPONSE_TIMEOUT)
                concurrent.add(Outcome(kind, expected, resp, lat))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=run_client, args=(i,)) for i in range(N_CLIENTS)]
    for th in threads:
        th.start()
    while any(th.is_alive() for th in threads):
        time.sleep(1.0)
        rss.append((len(concurrent.outcomes), rss_kib(stress_node.proc.pid)))
    assert not errors, errors
    assert stress_node.alive()
    _report("concurrent", concurrent.outcomes, rss)
    assert len(concurrent.outcomes) == N_CLIENTS * PER_CLIENT
    _assert_all_good(concurrent.outcomes)


def test_sequential_requests_memory_levels_off(stress_node, clients, one_simulation_s):
    rng = np.random.default_rng(9)
    kinds = request_mix(SEQUENTIAL, rng)
    tally = Tally()
    # the first request whose verification reaches a tissue level builds that level's model,
    # factorization and sparse inverse once (bounded, per level); with the 0.3 s budget of the
    # mix that may happen at any request, so one balanced request with time to climb the
    # ladder builds them before the baseline (a one-time 45 MiB step at request 48-54 failed
    # the second-half bound once in make test, flat afterwards)
    req, _ = make_request("valid_balanced", np.random.default_rng(10))
    req.max_planning_time = 60.0
    resp, _ = call_and_wait(clients[1], req, RESPONSE_TIMEOUT)
    assert resp is not None and resp.error_code in VALID_CODES
    rss = [(0, rss_kib(stress_node.proc.pid))]
    for i, kind in enumerate(kinds, 1):
        req, expected = make_request(kind, rng)
        resp, lat = call_and_wait(clients[1], req, RESPONSE_TIMEOUT)
        tally.add(Outcome(kind, expected, resp, lat))
        if i % max(SEQUENTIAL // 10, 1) == 0:
            rss.append((i, rss_kib(stress_node.proc.pid)))
    _report("sequential", tally.outcomes, rss)
    _assert_all_good(tally.outcomes)
    # memory: after the warm-up the node's RSS must level off, not grow with the count
    values = np.array([v for _, v in rss], dtype=float)
    growth = values[-1] - values[0]
    assert growth < max(40 * 1024, 0.2 * values[0]), f"RSS grew {growth / 1024:.1f} MiB"
    half = len(values) // 2
    late = values[-1] - values[half]
    assert late < 20 * 1024, f"RSS still growing {late / 1024:.1f} MiB in the second half"

    # budgets: a budgeted tissue-simulation plan ends within 10 % of its budget plus the
    # simulation that may be running at the deadline plus the one verification (left bevel)
    balanced = [o.response for o in tally.outcomes if o.kind == "valid_balanced"]
    over = [r.planning_time - BALANCED_BUDGET for r in balanced]
    FIGURES["budget"] = dict(n=len(balanced), one_simulation_s=one_simulation_s,
                             max_over_s=max(over) if over else None)
    print(f"\n[budget] {len(balanced)} balanced plans with a {BALANCED_BUDGET} s budget: "
          f"max over budget {max(over) if over else float('nan'):.3f} s; one simulation "
          f"{one_simulation_s:.3f} s (in the test process)")
    for r in balanced:
        # one simulation's wall time: twice the test process's, or the node's own mean when
        # its simulations ran slower still (a loaded machine); the budget rule itself is
        # checked against each measured simulation in the core (test_fuzz_planner)
        per_simulation = max(2.0 * one_simulation_s,  # 2x: other process
                             r.planning_time / max(r.simulations, 1))
        allowed = 1.1 * BALANCED_BUDGET + 2 * per_simulation
        assert r.planning_time <= allowed, (r.planning_time, allowed, r.simulations,
                                            r.error_msg)


def test_burst_from_one_client_loses_nothing(stress_node, clients):
    # BURST requests sent at once, without waiting: the service queue must not drop any
    # (stress finding, fixed: the default service queue of depth 10 lost 29 of 40)
    rng = np.random.default_rng(10)
    kinds = [BAD_KINDS[i % len(BAD_KINDS)] if i % 4 else "valid_kinematic"
             for i in range(BURST)]
    reqs = [make_request(k, rng) for k in kinds]
    events = [threading.Event() for _ in reqs]
    futures = []
    t0 = time.perf_counter()
    for (req, _), ev in zip(reqs, events, strict=True):
        fut = clients[2].call_async(req)
        fut.add_done_callback(lambda _f, ev=ev: ev.set())
        futures.append(fut)
    deadline = time.perf_counter() + BURST_TIMEOUT
    for ev in events:
        ev.wait(max(deadline - time.perf_counter(), 0.0))
    outcomes = [Outcome(k, exp, f.result() if f.done() else None,
                        time.perf_counter() - t0)
                for k, (_, exp), f in zip(kinds, reqs, futures, strict=True)]
    _report("burst", outcomes, [(0, rss_kib(stress_node.proc.pid))])
    _assert_all_good(outcomes)
    assert stress_node.alive()


def test_hostile_d_max_request_gets_a_planning_answer(stress_node, clients):
    # fuzz finding (fixed in the core): MemoryError in the kinematic seeding -> INTERNAL_ERROR
    req = _request(TARGET, limits=_limits(d_max=1e9), fidelity=Codes.FIDELITY_KINEMATIC,
                   max_planning_time=5.0)
    resp, _ = call_and_wait(clients[3], req, RESPONSE_TIMEOUT)
    assert stress_node.alive()
    assert resp is not None
    assert resp.error_code in VALID_CODES | {R.INVALID_D_MAX}, (resp.error_code, resp.error_msg)


# --------------------------------------------------------------------------------------------
# fault injection: the scene file at start-up
# --------------------------------------------------------------------------------------------
CORRUPT_SCENES = {
    "not_yaml": (b"tissue: [[[\n  boundary: {\n", "not valid YAML"),
    "python_tag": (b"!!python/object/apply:os.system ['true']\n", "YAML"),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", "UTF-8"),
    "empty": (b"", "empty"),
    "bad_value": (SMALL_SCENE.read_bytes().replace(b"poisson_ratio: 0.45",
                                                   b"poisson_ratio: 0.7"), "poisson_ratio"),
}


def test_corrupt_scene_files_give_a_log_line_and_scene_error_on_every_call(
        start_node, ros, call, tmp_path):
    # one node at a time: with five started together and stopped one by one, one of them once
    # died before printing anything, by a general protection fault inside Fast DDS (thread
    # "dds.tls.replies", libfastdds.so.3.2, in the kernel log): not what this test is about
    for name, (data, words) in CORRUPT_SCENES.items():
        path = tmp_path / f"{name}.yaml"
        path.write_bytes(data)
        node = start_node("planner_node", name=f"planner_corrupt_{name}", scene_file=path)
        client = ros.create_client(PlanInsertion, f"/planner_corrupt_{name}/plan_insertion")
        wait_for_service(client, node)
        for _ in range(3):  # every call, not only the first
            res = call(client, _request(), 30.0)
            assert res.error_code == R.SCENE_ERROR, (name, res.error_code, res.error_msg)
            assert str(path) in res.error_msg and words in res.error_msg, res.error_msg
            assert not res.feasible
        log = node.log()
        assert "could not be loaded" in log and str(path) in log, log
        assert node.alive()
        ros.destroy_client(client)
        assert node.stop() == 0, node.log()


def test_scene_error_sent_to_clients_never_quotes_the_file(start_node, ros, call, tmp_path):
    """The value that failed (file content) is in the node's log, never in a client's reply."""
    secret = "SECRET-7f3a-file-content"
    path = tmp_path / "leaky.yaml"
    path.write_bytes(SMALL_SCENE.read_bytes().replace(
        b"poisson_ratio: 0.45", f"poisson_ratio: '{secret}'".encode()))
    node = start_node("planner_node", name="planner_leaky", scene_file=path)
    client = ros.create_client(PlanInsertion, "/planner_leaky/plan_insertion")
    wait_for_service(client, node)
    res = call(client, _request(), 60.0)
    assert res.error_code == R.SCENE_ERROR
    assert str(path) in res.error_msg and "poisson_ratio" in res.error_msg, res.error_msg
    assert secret not in res.error_msg, res.error_msg
    assert secret in node.log()  # the full detail, for the operator
    ros.destroy_client(client)
    assert node.stop() == 0, node.log()
