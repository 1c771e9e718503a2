"""Benchmark of the compiled insertion's column corridor (issue 12) on the default scene.

For each fidelity level (``reference`` and the refined check: mesh areas / 4, cut and time steps
/ 2) and each plan (the scene's probe plan and, with ``--plan-file``, the default plan), it
reports the compiled passes of the run (``NeedleSimulator.last_passes``), the nodes whose
compliance columns were fetched, the nodes in the column store and the times of:

- ``cold``: a new simulator's first insertion (with the static factorization);
- ``warm``: the factorization kept, the column store emptied (a new region of the tissue);
- ``after``: the store holding the *other* plan's columns (the planner's next, nearby plan);
- ``cached``: the same plan again (every column it needs in the store).

Run from the repository root: ``scripts/run_in_env.sh python -m bench.bench_corridor
[--levels reference refined] [--repeats N] [--plan-file FILE.json]``. Prints medians of N
repeats (the machine is shared: medians, not means).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

from needle_planner.core import insertion as insertion_module
from needle_planner.core.fidelity import get_level, probe_plan, refined_level, scene_at_level
from needle_planner.core.insertion import InsertionPlan, NeedleSimulator
from needle_planner.core.scene import default_scene_path, load_scene


class Meter:
    """Counts the column fetches and times the kernel and the fetches of one simulator."""

    def __init__(self, sim: NeedleSimulator) -> None:
        self.sim = sim
        self.reset()
        inner = sim._ensure_rows

        def ensure_rows(nodes: np.ndarray, keep: np.ndarray | None = None) -> bool:
            before = sim._cnodes.copy()
            t0 = time.perf_counter()
            ok = inner(nodes, keep)
            self.fetch_s += time.perf_counter() - t0
            self.fetched += np.setdiff1d(sim._cnodes, before).size
            return ok

        sim._ensure_rows = ensure_rows

    def reset(self) -> None:
        """Zero the counters."""
        self.fetched = 0
        self.fetch_s = 0.0


def clear_store(sim: NeedleSimulator) -> None:
    """Empty the simulator's column store (the factorization is kept).

    The kept run states go too: they ran on rows of the store this empties (a resume on
    them would read other columns).
    """
    sim._cslot[:] = -1
    sim._cnodes = np.zeros(0, dtype=np.int64)
    sim.forget_runs()


def run_case(sim: NeedleSimulator, meter: Meter, plan: InsertionPlan) -> dict:
    """One insertion: time, passes, columns fetched, store size, tip."""
    meter.reset()
    sim.forget_runs()  # from the entry: a repeat of a plan would resume at its last frame
    t0 = time.perf_counter()
    out = sim.simulate(plan)
    wall = time.perf_counter() - t0
    return {"time_s": wall, "passes": sim.last_passes, "fetched": meter.fetched,
            "fetch_s": meter.fetch_s, "store": int(sim._cnodes.size),
            "tip": out.tip_world.tolist(), "status": out.status.value, "cuts": out.cuts}


def measure(scene, level, plans: dict[str, InsertionPlan], repeats: int,
            cases: tuple[str, ...] = ("cold", "warm", "cached", "after")) -> list[dict]:
    """The ``cases`` of every plan at one level (``repeats`` samples each)."""
    scaled = scene_at_level(scene, level)
    rows = []
    names = list(plans)
    for name in names:
        other = plans[names[(names.index(name) + 1) % len(names)]]
        samples: dict[str, list[dict]] = {"cold": [], "warm": [], "after": [], "cached": []}
        for _ in range(repeats):
            sim = NeedleSimulator.from_scene(scaled)
            meter = Meter(sim)
            samples["cold"].append(run_case(sim, meter, plans[name]))
            if "warm" in cases:
                clear_store(sim)
                samples["warm"].append(run_case(sim, meter, plans[name]))
            if "cached" in cases:
                samples["cached"].append(run_case(sim, meter, plans[name]))
            if "after" in cases and len(names) > 1:
                clear_store(sim)
                run_case(sim, meter, other)
                samples["after"].append(run_case(sim, meter, plans[name]))
        for case, runs in samples.items():
            if not runs:
                continue
            row = {"level": level.name, "plan": name, "case": case,
                   "dofs": int(sim.n_dofs), "repeats": len(runs)}
            for key in ("time_s", "fetch_s", "passes", "fetched", "store"):
                row[key] = statistics.median(r[key] for r in runs)
            row["tip"] = runs[-1]["tip"]
            row["status"] = runs[-1]["status"]
            row["cuts"] = runs[-1]["cuts"]
            rows.append(row)
            print(f"{row['level']:>12} {row['dofs']:6d} {name:>8} {case:>7}: "
                  f"{row['time_s']:8.3f} s "
                  f"(fetch {row['fetch_s']:7.3f} s) passes {row['passes']:4.0f} "
                  f"fetched {row['fetched']:6.0f} store {row['store']:6.0f} "
                  f"tip {row['tip'][0]:+.6f} {row['tip'][1]:.6f} {row['status']}",
                  flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", nargs="+", default=["reference", "refined"])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--plan-file", help="JSON with y0, theta, bevel, depth, flip_depths")
    ap.add_argument("--cases", nargs="+", default=["cold", "warm", "cached", "after"])
    ap.add_argument("--plans", nargs="+", default=["probe", "default"])
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    scene = load_scene(default_scene_path())
    plans = {"probe": probe_plan(scene)}
    if args.plan_file:
        with open(args.plan_file, encoding="utf-8") as fh:
            d = json.load(fh)
        plans["default"] = InsertionPlan(float(d["y0"]), float(d["theta"]), d["bevel"],
                                         float(d["depth"]), tuple(d.get("flip_depths", ())))
    print(f"load {os.getloadavg()[0]:.2f}; MAX_COMPILED_PASSES "
          f"{insertion_module.MAX_COMPILED_PASSES}", flush=True)
    rows = []
    for name in args.levels:
        level = refined_level(1) if name == "refined" else get_level(name)
        chosen = {k: v for k, v in plans.items() if k in args.plans}
        rows += measure(scene, level, chosen, args.repeats, tuple(args.cases))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
