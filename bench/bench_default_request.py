"""Wall time of the default planning request (issue 13's "< 1 s with the guarantee" figure).

Run from the repository root::

    scripts/run_in_env.sh python -m bench.bench_default_request [--repeats N] [--mode M]
        [--profile FILE]

The request is ``ScenePlanner.from_scene(default scene, "balanced").plan()``, the planner
node's default (default method, both bevels, ladder verification, corners), after the node's
warm-up (``ScenePlanner.warm_up``, which plans the same request once). Modes (what is kept
from earlier requests; the factorizations and the response-column stores always are):

- ``fresh``: nothing: the ladder's run cache and the simulators' checked blocks
  (``insertion.CheckedStates``) emptied before each plan (the cost of a new request);
- ``ladder-cleared``: the ladder's run cache emptied (the protocol of
  ``bench/bench_plans_hold.py``);
- ``node``: everything kept (the node answering the request its warm-up planned).

Prints each plan's wall time, CPU time and the 1-minute load, then the medians.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import statistics
import time

from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mode", choices=("fresh", "ladder-cleared", "node"), default="fresh")
    ap.add_argument("--profile", metavar="FILE", help="cProfile of the last plan (pstats file)")
    args = ap.parse_args()
    planner = ScenePlanner.from_scene(load_scene(default_scene_path()), "balanced")
    print(f"warm-up {planner.warm_up():.2f} s")
    ladder = planner.verification.ladder
    walls, cpus = [], []
    for i in range(args.repeats):
        if args.mode != "node":
            ladder._runs.clear()
        if args.mode == "fresh":
            for sim in ladder.simulators.values():
                if getattr(sim, "checked_states", None) is not None:
                    sim.checked_states.clear()
        load = os.getloadavg()[0]
        prof = cProfile.Profile() if args.profile and i == args.repeats - 1 else None
        c0 = time.process_time()
        if prof is not None:
            prof.enable()
        res = planner.plan()
        if prof is not None:
            prof.disable()
            prof.dump_stats(args.profile)
        cpu = time.process_time() - c0
        walls.append(res.wall_time_s)
        cpus.append(cpu)
        print(f"plan {i}: {res.wall_time_s:.3f} s wall, {cpu:.3f} s CPU, load {load:.2f}: "
              f"{res.status.name}, {res.simulations} + {res.corner_simulations} simulations",
              flush=True)
    print(f"median of {args.repeats} ({args.mode}): {statistics.median(walls):.3f} s wall, "
          f"{statistics.median(cpus):.3f} s CPU")


if __name__ == "__main__":
    main()
