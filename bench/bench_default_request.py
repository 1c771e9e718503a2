"""Wall time of the default planning request (issue 13's "< 1 s with the guarantee" figure).

Run from the repository root::

    scripts/run_in_env.sh python -m bench.bench_default_request [--repeats N] [--mode M]
        [--profile FILE]

The request is ``ScenePlanner.from_scene(default scene, "balanced").plan()``, the planner
node's default (default method, both bevels, ladder verification, corners), after the node's
warm-up (``ScenePlanner.warm_up``, which plans the same request once). Modes (what is kept
from earlier requests; the factorizations and the response-column stores always are):

- ``fresh``: nothing: the ladder's run cache, the simulators' kept run states
  (``LevelLadder.forget_runs``) and their checked blocks (``insertion.CheckedStates``)
  emptied before each plan (the cost of a new request);
- ``ladder-cleared``: the ladder's run cache and kept run states emptied (the protocol of
  ``bench/bench_plans_hold.py``);
- ``node``: everything kept (the node answering the request its warm-up planned);
- ``new-targets``: the scene's request for each of :data:`NEW_TARGETS` in turn, once each
  (what a node answers when the robot asks for a target its warm-up did not plan; the
  ``reference`` model is built by the first request that climbs there; ``--repeats`` is
  ignored).

Prints each plan's wall time, CPU time and the 1-minute load (and, for ``new-targets``, its
plan and verification level), then the medians, and two calibrations: the median of 15 warm
runs of one plan on a simulator of its own at ``balanced`` (one thread; 8.2-8.4 ms on a quiet
phase of the 2-core machine, session 17; the same code took 1.3-1.4x as long on its slow
phases), and of 9 warm runs at ``accurate`` that solve and check their states whole each time
(the kernel and the threaded solves), so that figures taken at different times can be
compared.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import statistics
import time

import numpy as np

from needle_planner.core import fidelity
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene

#: targets (y, z) [m] of the ``new-targets`` mode (sessions 14-16): inside the default scene's
#: prostate, away from its own target (0, 55) mm
NEW_TARGETS = ((-6e-3, 53e-3), (4e-3, 49e-3), (-2e-3, 58e-3), (8e-3, 55e-3))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mode", choices=("fresh", "ladder-cleared", "node", "new-targets"),
                    default="fresh")
    ap.add_argument("--profile", metavar="FILE", help="cProfile of the last plan (pstats file)")
    args = ap.parse_args()
    planner = ScenePlanner.from_scene(load_scene(default_scene_path()), "balanced")
    print(f"warm-up {planner.warm_up():.2f} s")
    ladder = planner.verification.ladder
    walls, cpus = [], []
    targets = NEW_TARGETS if args.mode == "new-targets" else (None,) * args.repeats
    for i, target in enumerate(targets):
        if args.mode not in ("node", "new-targets"):
            ladder.forget_runs()
        if args.mode == "fresh":
            for sim in ladder.simulators.values():
                if getattr(sim, "checked_states", None) is not None:
                    sim.checked_states.clear()
        load = os.getloadavg()[0]
        prof = cProfile.Profile() if args.profile and i == len(targets) - 1 else None
        problem = None if target is None else planner.problem(target=np.array(target))
        c0 = time.process_time()
        if prof is not None:
            prof.enable()
        res = planner.plan(problem)
        if prof is not None:
            prof.disable()
            prof.dump_stats(args.profile)
        cpu = time.process_time() - c0
        walls.append(res.wall_time_s)
        cpus.append(cpu)
        where = "" if target is None else (
            f" target ({target[0] * 1e3:g}, {target[1] * 1e3:g}) mm:")
        print(f"plan {i}:{where} {res.wall_time_s:.3f} s wall, {cpu:.3f} s CPU, load "
              f"{load:.2f}: {res.status.name}, {res.simulations} + {res.corner_simulations} "
              f"simulations", flush=True)
        if target is not None and res.plan is not None:
            p = res.plan
            print(f"  {p.bevel}, y0 {p.y0 * 1e3:.4f} mm, theta {p.theta:.5f} rad, d "
                  f"{p.d * 1e3:.4f} mm, verified at {res.verified_fidelity}", flush=True)
    print(f"median of {len(targets)} ({args.mode}): {statistics.median(walls):.3f} s wall, "
          f"{statistics.median(cpus):.3f} s CPU")
    print(f"calibration: warm balanced run {calibration_ms():.2f} ms (median of 15)")
    accurate = calibration_ms("accurate", 9, checks=True)
    print(f"calibration: warm accurate run with its checks {accurate:.2f} ms (median of 9)")


def calibration_ms(level: str = "balanced", runs: int = 15, checks: bool = False) -> float:
    """Median wall time [ms] of warm runs of one default-scene plan at ``level``.

    On a simulator of its own (the planner's caches are not touched), after one run that
    fills its compliance store: the machine's speed at the time, in the units of the kernel
    (one thread). With ``checks`` every run solves and checks its states whole again (its
    checked states forgotten before each run): the kernel and the checks' solves in numba's
    threads, as a request's simulations at the verification level. The single-thread figure
    alone does not scale a request when another tenant takes a core (session 18: a
    ``balanced`` calibration of 10.3 ms, 1.25x session 17's quiet one, beside a new-target
    median of 1.23 s, against 0.87-0.98 s there with slower code).
    """
    sim = fidelity.level_simulator(load_scene(default_scene_path()), level)
    plan = (-1.4e-3, -0.297, "left", 0.0629)
    sim.simulate_path(*plan)
    sim = sim.for_plan(InsertionPlan(*plan))  # the plan's own model at reference
    times = []
    for _ in range(runs):
        sim.forget_runs()  # a run from the entry, not resumed from the last one's state
        if checks and getattr(sim, "checked_states", None) is not None:
            sim.checked_states.clear()
        t0 = time.perf_counter()
        sim.simulate_path(*plan)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


if __name__ == "__main__":
    main()
