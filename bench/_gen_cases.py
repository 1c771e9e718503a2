import json, sys, time
import numpy as np
from bench.bench_plans_hold import _Run  # noqa: F401  (its planner set-up is copied below)
from bench.scene_generator import generate_cases
from needle_planner.core import fidelity
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene
base = load_scene(default_scene_path())
p = ScenePlanner.from_scene(base, "balanced")
p.warm_up()
v = p.verification
for i in range(fidelity.ladder_index(v.level) + 1, fidelity.ladder_index(v.max_level) + 1):
    probe = fidelity.probe_plan(base)
    v.ladder.simulator(fidelity.ladder_level(i)).simulate_path(probe.y0, probe.theta, probe.bevel, probe.d)
rows = []
for case in generate_cases(base, int(sys.argv[2]), seed=1):
    t = time.perf_counter()
    r = p.plan(case.problem)
    pl = r.plan
    rows.append(dict(case=case.name, status=r.status.name, sims=r.simulations,
                     plan=None if pl is None else [pl.y0, pl.theta, pl.bevel, pl.depth],
                     tip=r.tip_error, bound=r.tip_error_bound, fid=r.verified_fidelity,
                     robust=r.robust, t=time.perf_counter() - t))
    print(rows[-1]["case"], rows[-1]["status"], rows[-1]["fid"], f"{rows[-1]['t']:.1f} s", flush=True)
json.dump(rows, open(sys.argv[1], "w"), indent=1)
