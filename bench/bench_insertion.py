"""Benchmark of NeedleSim: frames per second, full insertions, cost per frame vs shaft nodes.

Also, for the quasi-static physics: the full insertion and frames/s at every fidelity level of
the default scene, and at about 1k / 5k / 20k / 80k elements with the fitted exponent of the
time against the element count — each *cold* (a new simulator: the compliance columns its
corridor needs are computed, after the model's factorization) and *warm* (columns cached, as in
the planner's repeated insertions).

Run from the repository root: ``scripts/run_in_env.sh python -m bench.bench_insertion
[--repeats N] [--scene FILE] [--skip-basic] [--sizes ...] [--levels ...] [--budget S]``.
Prints medians of N repeats
(the machine is shared: medians, not means) and ratios against the paper's figures (about 100
frames/s at 1250 elements on a 1.6 GHz Pentium M) and the project's goals (10,000 frames/s at
1250 elements, one full insertion of the default scene under 50 ms).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bench.bench_planner import scene_with_elements
from needle_planner.core.elements import ELEMENT_CHOICES
from needle_planner.core.fidelity import (
    CHECK_STORE_BYTES,
    LEVEL_ELEMENT,
    level_simulator,
    scene_at_level,
)
from needle_planner.core.insertion import InsertionPlan, NeedleSimulator
from needle_planner.core.mesh import build_mesh
from needle_planner.core.plan_corridor import PlanCorridorSimulator
from needle_planner.core.scene import default_scene_path, load_scene, with_mesh, with_needle

PAPER_FPS = 100.0  # frames/s, 1250 elements, Pentium M 1.6 GHz (paper §III-F)
GOAL_FPS = 10_000.0
GOAL_INSERTION_S = 0.050
#: the FEM fidelity levels, cheapest first (``kinematic`` has no model to time)
FEM_LEVELS = ("fast", "balanced", "accurate", "reference")


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo (or the platform string)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as ``uptime`` prints them."""
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def timed_runs(fn, repeats: int, *, warm_up: bool = True,
               budget_s: float | None = None) -> tuple[list[float], object]:
    """Wall times [s] of up to ``repeats`` runs of ``fn()`` and the last result.

    One untimed warm-up run first unless ``warm_up`` is False (the caller already ran it).
    With ``budget_s`` the repeats stop once their total exceeds it (at least one timed run).
    """
    out = fn() if warm_up else None
    times: list[float] = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
        if budget_s is not None and sum(times) > budget_s:
            break
    return times, out


def from_entry(sim, plan: InsertionPlan):
    """``sim.simulate(plan)`` from the entry: the simulator's kept run states forgotten first.

    A repeat of the same plan would otherwise resume at its last frame (session 19,
    ``NeedleSimulator.forget_runs``) and time one frame; the model, its columns and its
    checked fields stay (a warm run).
    """
    sim.forget_runs()
    return sim.simulate(plan)


def median_time(fn, repeats: int) -> tuple[float, object]:
    """Median wall time [s] of ``fn()`` over ``repeats`` runs (after one warm-up) and a result."""
    times, out = timed_runs(fn, repeats)
    return statistics.median(times), out


def default_plan(scene) -> InsertionPlan:
    """A plan through the middle of the scene's limits to its full depth."""
    ins = scene.insertion
    return InsertionPlan(
        y0=0.5 * (ins.y_min + ins.y_max),
        theta=0.5 * (ins.theta_min + ins.theta_max),
        bevel="left",
        depth=ins.d_max,
    )


def cold_and_warm(scene, plan: InsertionPlan, repeats: int, mesh=None,
                  budget_s: float | None = None, store_bytes: int | None = None,
                  level: str | None = None) -> dict:
    """Build a quasi-static simulator of ``scene``; time its first and its repeated insertions.

    ``level``: the simulator is ``fidelity.level_simulator(scene, level)`` (``scene`` then the
    unscaled scene; at ``reference`` a plan-corridor simulator, whose build includes the plan's
    pilot run, mesh and factorization, ``PlanCorridorSimulator.prepare``); None:
    ``NeedleSimulator.from_scene(scene, mesh=mesh)``. ``store_bytes``: the simulator's
    response store cap (``response_cache_bytes``; None: its default). Returns the element
    count, the free DOFs, the build time [s] (mesh, model, factorization), the first insertion
    [s] (compliance columns computed), the median of the repeated ones [s] (the first run is
    their warm-up; at most ``budget_s`` of repeats), the number of timed repeats, the result,
    the compiled passes and the store's rows (nodes).
    """
    t = time.perf_counter()
    if level is None:
        sim = NeedleSimulator.from_scene(scene, integrator="quasi_static", mesh=mesh)
    else:
        sim = level_simulator(scene, level, integrator="quasi_static")
    if store_bytes is not None:
        sim.response_cache_bytes = int(store_bytes)
    if isinstance(sim, PlanCorridorSimulator):
        sim.prepare(plan)
    build = time.perf_counter() - t
    t = time.perf_counter()
    sim.simulate(plan)
    cold = time.perf_counter() - t
    passes = sim.for_plan(plan).last_passes
    times, res = timed_runs(lambda: from_entry(sim, plan), repeats, warm_up=False,
                            budget_s=budget_s)
    sim = sim.for_plan(plan)
    rows = sim.mesh.n_nodes if sim.dense_compliance() is not None else int(sim._cnodes.size)
    return dict(elements=sim.mesh.n_elements, dofs=int(sim.model.free_dofs.size), build=build,
                cold=cold, warm=statistics.median(times), repeats=len(times), result=res,
                passes=passes, rows=rows)


def print_sweep(rows: list[dict]) -> None:
    """The level/size table and the fitted exponents of time vs elements."""
    print(f"{'':<12}{'elements':>9}{'DOFs':>7}{'build [s]':>10}{'cold [ms]':>11}"
          f"{'warm [ms]':>11}{'runs':>5}{'frames':>8}{'frames/s':>10}{'rows':>7}{'passes':>7}")
    for r in rows:
        res = r["result"]
        print(f"{r['name']:<12}{r['elements']:>9d}{r['dofs']:>7d}{r['build']:>10.2f}"
              f"{1e3 * r['cold']:>11.1f}{1e3 * r['warm']:>11.1f}{r['repeats']:>5d}"
              f"{res.steps:>8d}{res.steps / r['warm']:>10.0f}{r['rows']:>7d}{r['passes']:>7d}")
    if len(rows) >= 2:
        n = np.log([r["elements"] for r in rows])
        for key in ("warm", "cold"):
            slope = np.polyfit(n, np.log([r[key] for r in rows]), 1)[0]
            print(f"fitted exponent of the {key} insertion time vs elements: {slope:.2f}")


def main() -> int:
    """Run the benchmark and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--sizes", type=int, nargs="*", default=[1000, 5000, 20000, 80000],
                        help="element counts of the size sweep (quasi-static)")
    parser.add_argument("--skip-basic", action="store_true",
                        help="only the level and size sweeps")
    parser.add_argument("--scene", type=Path, default=None,
                        help="scene YAML of the level and size sweeps (default: the shipped "
                             "default scene)")
    parser.add_argument("--levels", nargs="*", default=list(FEM_LEVELS),
                        choices=FEM_LEVELS, help="fidelity levels of the level sweep")
    parser.add_argument("--budget", type=float, default=None,
                        help="stop a row's warm repeats once they took this long [s]")
    parser.add_argument("--element", choices=ELEMENT_CHOICES, default=LEVEL_ELEMENT,
                        help="element of the size sweep's models (default: the levels' "
                             f"element, {LEVEL_ELEMENT}; auto: the scene's rule)")
    parser.add_argument("--store-mb", type=float, default=CHECK_STORE_BYTES / 2**20,
                        help="response store cap of the size sweep's models [MB] (default: "
                             "the refined checks'; a P2 model of ~80k elements needs ~650 MB "
                             "of rows, beyond a simulator's default 256 MB)")
    args = parser.parse_args()
    scene = load_scene(args.scene or default_scene_path())
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"load average (1, 5, 15 min): {load_average()}")
    print(f"scene: {scene.name}")

    if not args.skip_basic:
        basic(scene, args.repeats)

    # 4. every fidelity level, quasi-static physics (kernels compiled first, not timed)
    NeedleSimulator.from_scene(scene_at_level(scene, "fast")).warm_up()
    print("\n== fidelity levels of the default scene, quasi-static (full insertion, default "
          "plan)")
    rows = []
    for level in args.levels:
        rows.append(dict(name=level, **cold_and_warm(scene, default_plan(scene), args.repeats,
                                                     budget_s=args.budget, level=level)))
    print_sweep(rows)

    # 5. model size, quasi-static
    print(f"\n== model size (default scene re-meshed, {args.element} elements, quasi-static, "
          "full insertion)")
    rows = []
    sized = scene if args.element == "auto" else with_mesh(scene, element=args.element)
    for target in args.sizes:
        sc, _ = scene_with_elements(sized, target)
        rows.append(dict(name=f"~{target}", **cold_and_warm(
            sc, default_plan(sc), max(1, args.repeats // 2), budget_s=args.budget,
            store_bytes=int(args.store_mb * 2**20))))
    if rows:
        print_sweep(rows)
    print(f"load average at the end: {load_average()}")
    return 0


def basic(scene, repeats: int) -> None:
    """Sections 1-3: integrators at 1250 elements, the default scene, shaft-node cost."""
    # 1. frames/s at about 1250 elements, per integrator, and full insertion time
    s1250, _ = scene_with_elements(scene, 1250)
    mesh1250 = build_mesh(s1250)
    plan = default_plan(s1250)
    print(f"\n== about 1250 elements ({mesh1250.n_elements} elements, {mesh1250.n_nodes} nodes)")
    print(f"{'integrator':<14}{'substeps':>9}{'frames':>8}{'insertion [ms]':>16}"
          f"{'frames/s':>11}{'x paper':>9}{'x goal':>8}")
    for kind in ("quasi_static", "implicit", "explicit"):
        sim = NeedleSimulator.from_scene(s1250, integrator=kind, mesh=mesh1250)
        t, res = median_time(lambda sim=sim: from_entry(sim, plan), repeats)
        fps = res.steps / t
        print(f"{kind:<14}{res.substeps:>9}{res.steps:>8}{1e3 * t:>16.1f}{fps:>11.0f}"
              f"{fps / PAPER_FPS:>9.1f}{fps / GOAL_FPS:>8.2f}")

    # 2. one full insertion of the default scene (its own mesh)
    mesh = build_mesh(scene)
    print(f"\n== default scene, full insertion ({mesh.n_elements} elements, d = "
          f"{scene.insertion.d_max * 1e3:.0f} mm)")
    for kind in ("quasi_static", "implicit", "explicit"):
        sim = NeedleSimulator.from_scene(scene, integrator=kind, mesh=mesh)
        t, res = median_time(lambda sim=sim: from_entry(sim, default_plan(scene)), repeats)
        print(f"{kind:<14} {1e3 * t:8.1f} ms  ({res.steps} frames, {res.cuts} cuts, "
              f"status {res.status}; goal {1e3 * GOAL_INSERTION_S:.0f} ms: "
              f"{'met' if t < GOAL_INSERTION_S else 'not met'})")

    # 3. cost per frame against the number of shaft nodes (paper: linear)
    print("\n== cost per frame vs shaft nodes (quasi-static, 1250 elements)")
    print(f"{'spacing [mm]':>13}{'shaft nodes':>12}{'ms/frame':>10}")
    rows = []
    for spacing in (8e-3, 4e-3, 2e-3, 1e-3, 5e-4):
        sc = with_needle(s1250, shaft_node_spacing=spacing)
        sim = NeedleSimulator.from_scene(sc, mesh=mesh1250)
        t, res = median_time(lambda sim=sim, sc=sc: from_entry(sim, default_plan(sc)), repeats)
        n_shaft = int(res.n_stuck[-1] + res.n_slipping[-1]) if res.steps else 0
        rows.append((n_shaft, 1e3 * t / max(res.steps, 1)))
        print(f"{spacing * 1e3:>13.1f}{n_shaft:>12d}{rows[-1][1]:>10.3f}")
    n, c = np.array(rows).T
    slope = np.polyfit(np.log(n), np.log(c), 1)[0]
    print(f"fitted exponent of ms/frame vs shaft nodes: {slope:.2f} (1 = linear)")


if __name__ == "__main__":
    sys.exit(main())
