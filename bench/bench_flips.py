"""Benchmark of planning with bevel flips (issue 15).

Run from the repository root: ``.venv/bin/python -m bench.bench_flips [options]``.

Part 1, ``--scenes`` cluttered scenes (``bench.scene_generator.cluttered_scene``: R = 50 mm,
``--obstacles`` small obstacles, 1 mm tolerance and clearance): for each ``max_bevel_flips``
in ``--flips`` the success rate (verified feasible), the median planning time, the median
depth and flips of the solved scenes. Every planner is warmed up first (numba compiled).

Part 2, the peer-like scene (``peer_like_scene``) at 1 mm tolerance and 1 mm clearance with
``--peer-flips`` flips: status, time, depth, flips, verified tip error and clearance.

Part 3, ``--cases`` generated problems on the default scene whose single arc is feasible by
construction (``generate_cases``): the flip planner's depth against the single-arc plan's
(it must never be longer: the single-arc plan is kept unless a flip plan is cheaper).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

from bench.scene_generator import cluttered_scene, generate_cases, peer_like_scene
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene


def median(values):
    values = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.median(values) if values else math.nan


def load_note() -> str:
    """The machine's load average (the machine is shared: times are indicative)."""
    try:
        one, five, _ = os.getloadavg()
    except OSError:
        return "load unknown"
    return f"load average {one:.1f} (1 min), {five:.1f} (5 min), {os.cpu_count()} cores"


def part_cluttered(args) -> None:
    rows = {k: [] for k in args.flips}
    for seed in range(1, args.scenes + 1):
        scene = cluttered_scene(seed, args.obstacles)
        planner = ScenePlanner.from_scene(scene, args.fidelity)
        planner.plan(planner.problem(max_planning_time=1e-9))  # warm-up (imports, JIT)
        for k in args.flips:
            res = planner.plan(max_bevel_flips=k)
            rows[k].append((res.feasible, res.wall_time_s, res.plan.d if res.plan else math.nan,
                            res.plan.flips if res.plan else 0))
    n = args.scenes
    print(f"== {n} cluttered scenes ({args.obstacles} obstacles, R = 50 mm, eps_t = eps_o = "
          f"1 mm, fidelity {args.fidelity}) ==")
    print(f"{'max flips':>9s} {'success':>8s} {'time med [s]':>12s} {'time max [s]':>12s} "
          f"{'d med [mm]':>10s} {'flips med':>9s}")
    for k in args.flips:
        r = rows[k]
        ok = [x for x in r if x[0]]
        print(f"{k:9d} {100.0 * len(ok) / n:7.0f}% {median([x[1] for x in r]):12.2f} "
              f"{max(x[1] for x in r):12.2f} {median([x[2] * 1e3 for x in ok]):10.1f} "
              f"{median([x[3] for x in ok]):9.1f}")
    print("  d and flips: medians over the solved scenes; time: over all scenes")


def part_peer(args) -> None:
    scene = peer_like_scene(1e-3, 1e-3)
    planner = ScenePlanner.from_scene(scene, args.fidelity)
    planner.plan(planner.problem(max_planning_time=1e-9))  # warm-up
    print(f"\n== peer-like cluttered scene ({len(scene.obstacles)} obstacles, R = 50 mm, "
          f"eps_t = 1 mm, eps_o = 1 mm, fidelity {args.fidelity}) ==")
    for k in (0, *args.peer_flips):
        times, res = [], None
        for _ in range(args.repeats):
            res = planner.plan(max_bevel_flips=k)
            times.append(res.wall_time_s)
        p = res.plan
        flips = ", ".join(f"{f * 1e3:.1f}" for f in p.flip_depths) if p else ""
        print(f"  max_bevel_flips={k}: {res.status.name}, median time {median(times):.2f} s "
              f"(of {args.repeats}), d = {p.d * 1e3:.1f} mm, {p.flips} flips [{flips}] mm, "
              f"tip error {res.tip_error * 1e3:.3f} mm, clearance {res.min_clearance * 1e3:.3f}"
              f" mm, robust {res.robust}")


def part_single_arc(args) -> None:
    base = load_scene(default_scene_path())
    cases = generate_cases(base, args.cases, seed=args.seed)
    planner = ScenePlanner.from_scene(base, "kinematic")
    planner.plan(planner.problem(max_planning_time=1e-9))
    longer, shorter, same, both, t0s, t2s = 0, 0, 0, 0, [], []
    for case in cases:
        zero = planner.plan(case.problem)
        flip = planner.plan(case.problem, max_bevel_flips=2)
        t0s.append(zero.wall_time_s)
        t2s.append(flip.wall_time_s)
        if not (zero.feasible and flip.feasible):
            continue
        both += 1
        if flip.plan.d > zero.plan.d + 1e-12:
            longer += 1
        elif flip.plan.d < zero.plan.d - 1e-12:
            shorter += 1
        else:
            same += 1
    print(f"\n== {len(cases)} generated problems of the default scene with a feasible single "
          f"arc (kinematic) ==")
    print(f"  both feasible: {both}; flip plan shorter: {shorter}, same plan: {same}, longer: "
          f"{longer} (must be 0); median time {median(t0s):.2f} s (0 flips), "
          f"{median(t2s):.2f} s (up to 2)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--obstacles", type=int, default=40)
    ap.add_argument("--flips", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--fidelity", default="kinematic")
    ap.add_argument("--peer-flips", type=int, nargs="+", default=[5, 10])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, python "
          f"{platform.python_version()}; {load_note()}")
    t0 = time.perf_counter()
    if args.scenes:
        part_cluttered(args)
    part_peer(args)
    if args.cases:
        part_single_arc(args)
    print(f"\n(total {time.perf_counter() - t0:.0f} s; {load_note()})")


if __name__ == "__main__":
    main()
