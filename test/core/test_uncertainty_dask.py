"""Success probability on Dask: LocalCluster results equal the in-process run; cancel frees it.

Few and small (kinematic model, tens to thousands of samples): each local cluster takes a few
seconds to start.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from distributed import Client
from test_uncertainty_scenes import PLAN, box_scene

from needle_planner.analysis import dask_runner, uncertainty
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import PlanStatus

NOISE = {"entry": {"theta": {"distribution": "normal", "std": 0.015},
                   "y0": {"distribution": "normal", "std": 5.0e-4}},
         "needle": {"curvature": {"distribution": "lognormal", "cv": 0.1}}}


@pytest.fixture(scope="module")
def cluster():
    c = dask_runner.local_cluster(2)
    client = Client(c, set_as_default=False)
    yield c, client
    client.close()
    c.close()


def _idle(client: Client, timeout_s: float = 20.0) -> bool:
    """Whether the scheduler holds no task and no worker is processing, within the timeout."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        tasks = client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))
        busy = sum(len(v) for v in client.processing().values())
        if tasks == 0 and busy == 0:
            return True
        time.sleep(0.1)
    return False


def test_local_cluster_binds_to_localhost_only(cluster) -> None:
    c, client = cluster
    assert c.scheduler_address.startswith("tcp://127.0.0.1:")
    workers = client.scheduler_info(n_workers=-1)["workers"]
    assert len(workers) == 2
    assert all(a.startswith("tcp://127.0.0.1:") for a in workers)
    assert all(w["nthreads"] == 1 for w in workers.values())
    # the scheduler's HTTP server (health/metrics; no dashboard asked) listens on 127.0.0.1
    sockets = [s.getsockname()[0] for s in c.scheduler.http_server._sockets.values()]
    assert sockets and set(sockets) == {"127.0.0.1"}


def test_same_seed_same_result_for_in_process_1_and_2_workers(cluster) -> None:
    scene = box_scene(10.0, NOISE)
    plan = InsertionPlan(*PLAN)
    ref = uncertainty.estimate_success(scene, plan, samples=40, seed=4,
                                       fidelity_name="kinematic")
    one = uncertainty.estimate_success(scene, plan, samples=40, seed=4,
                                       fidelity_name="kinematic", workers=1)
    _, client = cluster
    two = uncertainty.estimate_success(scene, plan, samples=40, seed=4,
                                       fidelity_name="kinematic", client=client)
    assert (one.workers, one.scheduler, two.workers, two.scheduler) == (1, "local", 2, "client")
    for est in (one, two):
        assert est.status is uncertainty.EstimateStatus.COMPLETED
        np.testing.assert_array_equal(est.values, ref.values)
        np.testing.assert_array_equal(est.tips, ref.tips)
        np.testing.assert_array_equal(est.success, ref.success)
        assert (est.probability, est.interval) == (ref.probability, ref.interval)
    assert 0.0 < ref.probability < 1.0


def test_cancelled_estimate_frees_the_workers(cluster) -> None:
    _, client = cluster
    scene = box_scene(10.0, NOISE)
    stop = threading.Event()
    est = uncertainty.estimate_success(
        scene, InsertionPlan(*PLAN), samples=20000, batch_size=100, fidelity_name="kinematic",
        client=client, progress=lambda done, total: stop.set(), cancel=stop)
    assert est.status is uncertainty.EstimateStatus.CANCELLED
    assert 100 <= est.samples < 20000 and est.samples % 100 == 0
    assert _idle(client)


def test_cancelled_robust_plan_frees_the_workers(cluster) -> None:
    _, client = cluster
    scene = box_scene(10.0, NOISE)
    stop = threading.Event()
    calls: list[str] = []

    def progress(phase: str, done: int, total: int) -> None:
        calls.append(phase)
        stop.set()

    res = uncertainty.plan_robust(scene, 0.95, samples=20000, screen_samples=20000,
                                  fidelity_name="kinematic", screen_fidelity=None,
                                  client=client, progress=progress, cancel=stop)
    assert res.status is PlanStatus.CANCELLED
    assert calls and calls[0] == "screen"
    assert _idle(client)
    # the cluster still works after the cancel
    again = uncertainty.estimate_success(scene, InsertionPlan(*PLAN), samples=8,
                                         fidelity_name="kinematic", client=client)
    assert again.samples == 8
