"""Benchmark of the insertion planner: the paper's method against the default method.

Run from the repository root: ``.venv/bin/python -m bench.bench_planner [options]``.

Part 1, the default scene (``config/scenes/prostate_biopsy_axial.yaml``, re-meshed to about
``--elements`` elements like the paper's 1196): for each simulator (``kinematic`` and the
deforming-tissue simulation ``balanced``) and each method, the planning wall time, the
simulations used, the achieved d and the verified tip error, and the speed-up against the
paper's ~5 minutes on a 1.6 GHz Pentium M (a ratio across 20 years of hardware, not a
like-for-like comparison).

Part 2, ``--cases`` generated problems with feasible targets (``bench/scene_generator.py``):
success rate of each method (verified feasible) and the optimality gap of d against a dense
brute-force search of (y0, theta) (``--grid`` x ``--grid`` per bevel, depth = first entry into
the target disk, clearance checked) with the kinematic model. Medians are printed (the
machine is shared). ``--fem-cases K`` also plans the first K cases with the tissue simulation
(success rate and time only: a brute force over the tissue simulation is out of reach).
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from dataclasses import replace

import numpy as np

from bench.scene_generator import generate_cases
from needle_planner.core.mesh import build_mesh
from needle_planner.core.penalty import ObstacleSet, path_first_within, violation_integral
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene

PAPER_SECONDS = 300.0  # "approximately 5 minutes" (paper §IV-C), Pentium M 1.6 GHz


def scene_with_elements(scene, target_elements: int):
    """The scene re-meshed (coarser/finer everywhere) to about ``target_elements`` elements."""
    mesh = build_mesh(scene)
    scale = mesh.n_elements / target_elements
    for _ in range(6):
        spec = scene.mesh
        corridor = spec.needle_corridor_area
        spec = replace(
            spec,
            max_element_area=spec.max_element_area * scale,
            needle_corridor_area=None if corridor is None else corridor * scale,
        )
        trial = replace(scene, mesh=spec)
        n = build_mesh(trial).n_elements
        if abs(n - target_elements) <= 0.08 * target_elements:
            return trial, n
        scale *= n / target_elements
    return trial, n


def brute_force(problem, seed, grid: int) -> float:
    """Shortest verified-feasible depth [m] over a dense (y0, theta) grid, both bevels."""
    lim = problem.limits
    obs = ObstacleSet(problem.obstacles)
    ys = np.linspace(lim.y_min, lim.y_max, grid)
    ts = np.linspace(lim.theta_min, lim.theta_max, grid)
    yy, tt = (a.ravel() for a in np.meshgrid(ys, ts, indexing="ij"))
    best = math.inf
    bevels = ("left", "right") if problem.bevel == "either" else (problem.bevel,)
    t = np.asarray(problem.target)
    for bevel in bevels:
        batch = seed.simulate_batch(yy, tt, bevel, lim.d_max)
        # cheap prefilter: paths whose vertices never come near the target
        dist = np.hypot(batch.points[..., 0] - t[0], batch.points[..., 1] - t[1]).min(axis=1)
        for i in np.flatnonzero(dist <= problem.target_tolerance + seed.cut_step):
            k = int(batch.n_valid[i])
            path, s = batch.points[i, :k], batch.s[i, :k]
            hit = path_first_within(path, s, t, problem.target_tolerance)
            if hit is None or hit[0] >= best:
                continue
            _, cmin = violation_integral(path, s, obs, problem.obstacle_clearance, depth=hit[0])
            if cmin >= problem.obstacle_clearance:
                best = hit[0]
    return best


def median(values):
    values = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.median(values) if values else math.nan


def part_default_scene(args) -> None:
    scene, n_el = scene_with_elements(load_scene(default_scene_path()), args.elements)
    print(f"== default scene {scene.name}: {n_el} elements (paper: 1196) ==")
    print(f"{'simulator':10s} {'method':8s} {'status':10s} {'time [s]':>9s} {'x paper':>8s} "
          f"{'sims':>5s} {'d [mm]':>8s} {'tip err [mm]':>12s} {'clear [mm]':>10s} bevels ok")
    for fidelity in args.fidelities:
        t0 = time.perf_counter()
        planner = ScenePlanner.from_scene(scene, fidelity)
        build = time.perf_counter() - t0
        planner.plan(planner.problem(max_planning_time=1e-9))  # warm-up (imports, JIT)
        for method in args.methods:
            if fidelity != "kinematic" and method == "paper" and args.skip_fem_paper:
                continue
            times, res = [], None
            repeats = args.repeats if fidelity == "kinematic" else 1
            for _ in range(repeats):
                res = planner.plan(method=method)
                times.append(res.wall_time_s)
            t = statistics.median(times)
            ok = ",".join(b for b, v in res.per_bevel.items() if v.feasible) or "-"
            d = res.plan.d * 1e3 if res.plan else math.nan
            print(f"{fidelity:10s} {method:8s} {res.status.name:10s} {t:9.3f} "
                  f"{PAPER_SECONDS / t:8.0f} {res.simulations:5d} {d:8.3f} "
                  f"{res.tip_error * 1e3:12.3f} {res.min_clearance * 1e3:10.3f} {ok}")
        print(f"  ({fidelity}: simulators built in {build:.2f} s; straight needle reaches the "
              f"target: {res.straight_reachable})")


def part_generated(args) -> None:
    base = load_scene(default_scene_path())
    cases = generate_cases(base, args.cases, seed=args.seed)
    if not args.fem_only:
        part_generated_kinematic(args, base, cases)
    if args.fem_cases:
        part_generated_fem(args, base, cases)


def part_generated_kinematic(args, base, cases) -> None:
    planner = ScenePlanner.from_scene(base, "kinematic")
    seed = planner.seed_simulator
    planner.plan(planner.problem(max_planning_time=1e-9))  # warm-up
    rows = {m: [] for m in args.methods}
    bf_times = []
    for case in cases:
        t0 = time.perf_counter()
        bf = brute_force(case.problem, seed, args.grid)
        bf_times.append(time.perf_counter() - t0)
        for m in args.methods:
            res = planner.plan(case.problem, method=m)
            gap = (res.plan.d - bf) / bf if (res.feasible and math.isfinite(bf)) else None
            rows[m].append((res.feasible, gap, res.wall_time_s, res.simulations, bf))
    n = len(cases)
    n_bf = sum(math.isfinite(r[4]) for r in rows[args.methods[0]])
    print(f"\n== {n} generated feasible problems (kinematic simulator; brute force "
          f"{args.grid}x{args.grid} per bevel found a plan in {n_bf}, median "
          f"{median(bf_times):.2f} s each) ==")
    print(f"{'method':8s} {'success':>8s} {'gap med':>8s} {'gap p90':>8s} {'gap max':>8s} "
          f"{'time med [s]':>12s} {'sims med':>8s}")
    for m in args.methods:
        r = rows[m]
        succ = sum(x[0] for x in r) / n
        gaps = [x[1] for x in r if x[1] is not None]
        p90 = float(np.percentile(gaps, 90)) if gaps else math.nan
        mx = max(gaps) if gaps else math.nan
        print(f"{m:8s} {succ * 100:7.1f}% {median(gaps) * 100:7.2f}% {p90 * 100:7.2f}% "
              f"{mx * 100:7.2f}% {median([x[2] for x in r]):12.3f} "
              f"{median([x[3] for x in r]):8.0f}")
    print("  gap = (d_method - d_brute_force) / d_brute_force over the cases the method solved;"
          " negative: shorter than the grid's best")


def part_generated_fem(args, base, cases) -> None:
    fem = ScenePlanner.from_scene(base, "balanced")
    ok, times, sims, errs = [], [], [], []
    for case in cases[: args.fem_cases]:
        res = fem.plan(case.problem, method="default")
        ok.append(res.feasible)
        times.append(res.wall_time_s)
        sims.append(res.simulations)
        errs.append(res.tip_error)
    print(f"\n== default method with the tissue simulation on {len(ok)} of them: success "
          f"{100 * sum(ok) / len(ok):.1f}%, median time {median(times):.2f} s, median "
          f"simulations {median(sims):.0f}, median verified tip error "
          f"{median(errs) * 1e3:.3f} mm ==")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--elements", type=int, default=1200)
    ap.add_argument("--fidelities", nargs="+", default=["kinematic", "balanced"])
    ap.add_argument("--methods", nargs="+", default=["default", "paper"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-fem-paper", action="store_true",
                    help="skip the paper's method with the tissue simulation (~1 min)")
    ap.add_argument("--cases", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--grid", type=int, default=201)
    ap.add_argument("--fem-cases", type=int, default=0)
    ap.add_argument("--fem-only", action="store_true",
                    help="generated cases: only the tissue-simulation run (--fem-cases)")
    ap.add_argument("--skip-scene", action="store_true")
    args = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, python "
          f"{platform.python_version()}")
    if not args.skip_scene:
        part_default_scene(args)
    if args.cases:
        part_generated(args)


if __name__ == "__main__":
    main()
