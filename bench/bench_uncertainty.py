"""Benchmark of success-probability estimates: in-process against 1 and 2 Dask workers.

On the default scene (``prostate_biopsy_axial``) and its default plan (the balanced planner's
plan of the scene's own request), at the default fidelity (``balanced``):

1. ``entry`` block (``docs/uncertainty/entry_precision.yaml``, robot precision only; every
   sample reuses its worker's nominal simulator): wall time of an N-sample estimate
   in-process and on local clusters of 1 and 2 workers, parallel efficiency, the per-sample
   cost against one warm simulation (the overhead), and the nominal and robust plans' P;
2. ``literature`` block (``docs/uncertainty/prostate_literature.yaml``: materials, needle,
   entry; every sample builds its own tissue model on the shared mesh, a cold simulation):
   the per-sample cost and the nominal plan's P from a smaller sample;
3. the nominal and robust plans' P (entry block, P >= 0.95) on generated problems
   (``bench/scene_generator.py``) at the kinematic level;
4. scaling on paper: the wall time of a 10,000-sample, 20-slice study on 1, 8 and 64 workers
   from the measured per-sample costs (assumptions printed).

Run from the repository root (the ``__main__`` guard is needed: Dask's worker processes are
spawned and import this module): ``.venv/bin/python -m bench.bench_uncertainty
[--samples 1000] [--literature-samples 100] [--no-robust] [--generated 10]
[--only-generated] [--json FILE] [--png FILE]``.
The machine may be shared: figures are single runs, quoted with the load average.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

from bench.scene_generator import generate_cases
from needle_planner.analysis import dask_runner, uncertainty
from needle_planner.cli.robustness_cmd import with_uncertainty_file
from needle_planner.core import fidelity
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import Tolerances, default_scene_path, load_scene

ROOT = Path(__file__).resolve().parents[1]
ENTRY = ROOT / "docs" / "uncertainty" / "entry_precision.yaml"
LITERATURE = ROOT / "docs" / "uncertainty" / "prostate_literature.yaml"
#: the study scaled on paper
PAPER_SAMPLES, PAPER_SLICES, PAPER_WORKERS = 10_000, 20, (1, 8, 64)


def summary(est: uncertainty.SuccessEstimate) -> dict:
    """The figures of one estimate."""
    return {"P": est.probability, "interval": list(est.interval), "samples": est.samples,
            "wall_s": est.wall_time_s, "sim_s": est.sim_time_s, "build_s": est.build_time_s,
            "per_sample_s": est.wall_time_s / max(est.samples, 1), "workers": est.workers,
            "tip_error_m": uncertainty.tip_error_quantiles(est.tip_errors)}


def generated_study(base, n_cases: int, samples: int, level: str, p_min: float) -> list:
    """Nominal and robust P (entry block) on ``n_cases`` generated problems at ``level``."""
    entry = with_uncertainty_file(base, str(ENTRY))
    rows = []
    for case in generate_cases(base, n_cases, seed=1):
        pr = case.problem
        scene = dataclasses.replace(
            entry, target=pr.target, obstacles=tuple(pr.obstacles),
            tolerances=Tolerances(pr.target_tolerance, pr.obstacle_clearance))
        t = time.perf_counter()
        res = uncertainty.plan_robust(scene, p_min, samples=samples, fidelity_name=level,
                                      screen_fidelity=None, workers=0)
        first = res.candidates[0]
        nominal_p = None if first.screen is None else first.screen.probability
        rows.append({"case": case.name, "status": res.status.name,
                     "nominal_P_screen": nominal_p, "robust_P": res.success_probability,
                     "extra_depth_m": res.extra_depth, "wall_s": time.perf_counter() - t})
        print(f"  {case.name}: nominal P {nominal_p} (screen sample), robust "
              f"{res.status.name} P {res.success_probability:.3f}, extra depth "
              f"{1e3 * res.extra_depth:.3f} mm ({time.perf_counter() - t:.1f} s)")
    return rows


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--literature-samples", type=int, default=100)
    ap.add_argument("--literature-workers", type=int, default=2)
    ap.add_argument("--no-robust", action="store_true")
    ap.add_argument("--generated", type=int, default=10, help="generated problems")
    ap.add_argument("--generated-fidelity", default="kinematic")
    ap.add_argument("--only-generated", action="store_true")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--png", type=Path)
    args = ap.parse_args()
    out: dict = {"load_average": os.getloadavg(), "cpus": dask_runner.default_workers()}
    base = load_scene(default_scene_path())
    if args.generated > 0:
        print(f"{args.generated} generated problems, entry block, {args.generated_fidelity}:")
        out["generated"] = generated_study(base, args.generated, args.samples,
                                           args.generated_fidelity, 0.95)
    if args.only_generated:
        if args.json is not None:
            args.json.write_text(json.dumps(out, indent=1, default=str))
        return
    t0 = time.perf_counter()
    planner = ScenePlanner.from_scene(base, "balanced")
    nominal = planner.plan()
    plan = nominal.plan
    out["default_plan"] = {"status": nominal.status.name, "y0": plan.y0, "theta": plan.theta,
                           "bevel": plan.bevel, "d": plan.depth,
                           "tip_error_m": nominal.tip_error,
                           "clearance_m": nominal.min_clearance,
                           "planning_s": time.perf_counter() - t0}
    print(f"default plan ({out['default_plan']['planning_s']:.1f} s): {plan}, tip error "
          f"{1e3 * nominal.tip_error:.3f} mm, clearance {1e3 * nominal.min_clearance:.3f} mm")
    sim = fidelity.simulator_for(base, "balanced")
    sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)  # warm (columns)
    reps = []
    for _ in range(20):
        sim.forget_runs()  # from the entry: a repeat of the plan would resume at its last frame
        t = time.perf_counter()
        sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth)
        reps.append(time.perf_counter() - t)
    single = sorted(reps)[len(reps) // 2]
    out["single_simulation_s"] = single
    print(f"one warm balanced simulation of the plan: {1e3 * single:.2f} ms (median of 20)")

    entry = with_uncertainty_file(base, str(ENTRY))
    runs = {}
    for label, workers in (("in-process", 0), ("1 worker", 1), ("2 workers", 2)):
        est = uncertainty.estimate_success(entry, plan, samples=args.samples, seed=0,
                                           fidelity_name="balanced", workers=workers)
        runs[label] = summary(est)
        print(f"entry block, {label:10s}: {est.wall_time_s:7.2f} s for {est.samples} samples "
              f"({1e3 * runs[label]['per_sample_s']:.2f} ms/sample, simulation "
              f"{1e3 * est.sim_time_s / est.samples:.2f} ms/sample), P = "
              f"{est.probability:.3f} [{est.interval[0]:.3f}, {est.interval[1]:.3f}]")
        if label == "in-process":
            reference = est
    t_in = runs["in-process"]["wall_s"]
    for label in ("1 worker", "2 workers"):
        w = 1 if label == "1 worker" else 2
        runs[label]["speedup_vs_in_process"] = t_in / runs[label]["wall_s"]
        runs[label]["efficiency_vs_1_worker"] = (runs["1 worker"]["wall_s"]
                                                 / (w * runs[label]["wall_s"]))
    overhead = runs["in-process"]["per_sample_s"] / single - 1.0
    out["entry"] = {"runs": runs, "overhead_vs_single": overhead}
    print(f"in-process overhead per sample vs one simulation: {100 * overhead:.1f} %; 2-worker "
          f"efficiency vs 1 worker: {100 * runs['2 workers']['efficiency_vs_1_worker']:.0f} %"
          f" (cluster start-up included)")
    if args.png is not None:
        uncertainty.plot_estimate(reference, entry, args.png)
        print(f"wrote {args.png}")

    if not args.no_robust:
        t = time.perf_counter()
        robust = uncertainty.plan_robust(entry, 0.95, samples=args.samples,
                                         fidelity_name="balanced",
                                         screen_fidelity="kinematic", workers=0,
                                         nominal_plan=plan)
        out["entry"]["robust"] = {
            "status": robust.status.name, "message": robust.message,
            "P": robust.success_probability, "extra_depth_m": robust.extra_depth,
            "plan": None if robust.plan is None else [robust.plan.y0, robust.plan.theta,
                                                      robust.plan.bevel, robust.plan.depth],
            "wall_s": time.perf_counter() - t,
            "rungs": [{"k": c.target_factor, "m": c.clearance_margin,
                       "screen_P": None if c.screen is None else c.screen.probability,
                       "confirm_P": None if c.confirm is None else c.confirm.probability,
                       "confirm_d": None if c.plan is None else c.plan.depth}
                      for c in robust.candidates]}
        print(f"robust plan (P >= 0.95, entry block): {robust.status.name}, {robust.message},"
              f" extra depth {1e3 * robust.extra_depth:.3f} mm, {time.perf_counter() - t:.0f} s")
        for c in robust.candidates:
            print(f"   k {c.target_factor:g} m {1e3 * c.clearance_margin:g} mm: screen P "
                  f"{'-' if c.screen is None else f'{c.screen.probability:.3f}'}, confirm P "
                  f"{'-' if c.confirm is None else f'{c.confirm.probability:.3f}'}")

    lit = with_uncertainty_file(base, str(LITERATURE))
    if args.literature_samples > 0:
        est = uncertainty.estimate_success(lit, plan, samples=args.literature_samples, seed=0,
                                           fidelity_name="balanced",
                                           workers=args.literature_workers)
        out["literature"] = summary(est)
        print(f"literature block, {est.workers} workers: {est.wall_time_s:.1f} s for "
              f"{est.samples} samples ({est.wall_time_s / est.samples:.3f} s/sample wall; per "
              f"sample: simulation {est.sim_time_s / est.samples:.3f} s, build "
              f"{est.build_time_s / est.samples:.3f} s), P = {est.probability:.3f} "
              f"[{est.interval[0]:.3f}, {est.interval[1]:.3f}], errors {est.errors}")
        if args.png is not None:
            lit_png = args.png.with_name(args.png.stem + "_literature.png")
            uncertainty.plot_estimate(est, lit, lit_png)
            print(f"wrote {lit_png}")

    # scaling on paper
    paper = {}
    costs = {"entry": runs["1 worker"]["sim_s"] / args.samples}
    if "literature" in out:
        lit_fig = out["literature"]
        costs["literature"] = (lit_fig["sim_s"] + lit_fig["build_s"]) / lit_fig["samples"]
    startup = runs["1 worker"]["wall_s"] - runs["in-process"]["wall_s"]
    for name, c in costs.items():
        total = PAPER_SAMPLES * PAPER_SLICES * c
        paper[name] = {"per_sample_s": c, "hours": {
            w: (total / w + PAPER_SLICES * max(startup, 0.0)) / 3600 for w in PAPER_WORKERS}}
        print(f"on paper, {name} block: {PAPER_SAMPLES} samples x {PAPER_SLICES} slices at "
              f"{c:.4f} s/sample: " + ", ".join(
                  f"{w} workers {h:.2f} h" for w, h in paper[name]["hours"].items()))
    out["paper"] = paper
    out["paper_assumptions"] = (
        "one core per worker; per-sample cost as measured here on 1 worker; samples "
        "independent (no shared state but the per-worker simulator); per slice one cluster "
        "start-up and nominal simulator build (the measured 1-worker minus in-process wall "
        "time); batches of <= 256 samples so every worker stays busy until the end; no "
        "network or scheduler bottleneck (a few ms per batch)")
    print("assumptions: " + out["paper_assumptions"])
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1, default=lambda o: None if (
            isinstance(o, float) and not math.isfinite(o)) else str(o)))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
