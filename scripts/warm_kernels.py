"""Compile the numba kernels into the tree's cache (``make setup`` runs this once per core hash).

After it, the first ``needle-planner plan`` and the first node start load the compiled kernels
from ``NUMBA_CACHE_DIR`` instead of compiling them (tens of seconds). It runs what those do on
the shipped default scene: a plan at the default fidelity (search, seeding and verification
kernels), a frame-by-frame insertion (the playback path of the simulation node) and the
kinematic model's batch kernel.
"""

from __future__ import annotations

import os
import sys
import time

from needle_planner.core.fidelity import simulator_for
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene


def main() -> int:
    """Warm every kernel a default plan and a playback use; print the time taken."""
    t0 = time.perf_counter()
    scene = load_scene(default_scene_path())
    ScenePlanner.from_scene(scene, "balanced").warm_up()
    sim = simulator_for(scene, "balanced")
    ins = scene.insertion
    plan = InsertionPlan(0.5 * (ins.y_min + ins.y_max), 0.0, "left", 0.25 * ins.d_max)
    sim.simulate(plan, frame_every=5, callback=lambda _frame: None)
    simulator_for(scene, "kinematic").warm_up()
    print(f"warm_kernels: numba kernels cached in {os.environ.get('NUMBA_CACHE_DIR', '?')} "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
