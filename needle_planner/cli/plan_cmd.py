"""``needle-planner plan``: plan an insertion for a scene, report text/JSON and draw a PNG.

``--max-flips K`` lets the planner rotate the bevel up to K times; ``--min-success P`` plans
under the scene's ``uncertainty:`` block instead (:func:`~needle_planner.analysis.
uncertainty.plan_robust`, the function the planner node calls for a robust request) and
reports the success probability with its confidence interval.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from typing import Any

import numpy as np

from needle_planner.analysis import uncertainty
from needle_planner.cli import options, robustness_cmd
from needle_planner.core import render
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.core.planning import (
    IterationInfo,
    PlanResult,
    PlanStatus,
    ScenePlanner,
)
from needle_planner.core.scene import load_scene, resolve_scene_path


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``plan`` sub-command."""
    p = subparsers.add_parser(
        "plan",
        help="plan a verified insertion (y0, theta, bevel, d) reaching the scene's target",
        description="Plan the shortest insertion whose simulated tip reaches the target within "
        "the scene's tolerance while keeping the obstacle clearance. Lengths in metres, angles "
        "in radians. Exit code 0 when a verified feasible plan was found, 1 otherwise, 2 for an "
        "invalid request.",
    )
    p.add_argument("scene", help="scene YAML file")
    p.add_argument("--target", nargs=2, type=float, metavar=("Y", "Z"),
                   help="target [m] (default: the scene's target)")
    p.add_argument("--bevel", choices=("left", "right", "either"), default="either",
                   help="bevel to plan for (default: either, the shorter feasible one)")
    p.add_argument("--method", choices=("default", "paper"), default="default",
                   help="planning method (default: multi-start + space mapping; paper: the "
                   "paper's penalty gradient descent)")
    p.add_argument("--fidelity", default="balanced", choices=FIDELITY_NAMES, metavar="LEVEL",
                   help="simulation fidelity used for planning and verification, one of "
                   f"{', '.join(FIDELITY_NAMES)} (auto: the cheapest level meeting the target "
                   "tolerance on this scene; default: balanced)")
    p.add_argument("--max-time", type=float, default=math.inf, metavar="SECONDS",
                   help="planning-time budget (default: none)")
    p.add_argument("--y0-precision", type=float, default=1.0e-4, metavar="METRES",
                   help="robot precision in y0 [m]: the plan's corners y0 +/- this are simulated "
                   "to report robust (default: 1e-4)")
    p.add_argument("--theta-precision", type=float, default=math.radians(0.1), metavar="RAD",
                   help="robot precision in theta [rad] (default: 0.1 deg)")
    p.add_argument("--max-flips", type=int, default=0, metavar="K",
                   help="most 180-deg bevel rotations the plan may use (each charged the "
                   "planner's flip cost in depth; default 0: a fixed bevel)")
    p.add_argument("--min-success", type=float, default=None, metavar="P",
                   help="robust planning: the shortest plan whose estimated success "
                   "probability under the scene's uncertainty: block reaches P, in (0, 1) "
                   "(both bevels, no flips, the default method)")
    p.add_argument("--samples", type=int, default=1000, metavar="N",
                   help="--min-success: samples of the confirming estimate (default 1000)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="--min-success: address of an existing Dask scheduler running the "
                   "samples (tcp://host:8786; default: in this process)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--png", metavar="FILE", help="draw the tissue, plan(s), target, obstacles")
    return p


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _order(estimate: Any) -> float | None:
    """Observed order of a result's error estimate (None when none was observed)."""
    return None if estimate is None else _finite_or_none(estimate.observed_order)


def result_to_dict(result: PlanResult, fidelity: str) -> dict[str, Any]:
    """JSON-ready form of a plan result (non-finite numbers become null)."""
    plan_dict = options.plan_dict
    return {
        "status": result.status.name,
        "status_code": int(result.status),
        "message": result.message,
        "feasible": result.feasible,
        "plan": plan_dict(result.plan),
        "tip_error": _finite_or_none(result.tip_error),
        "tip_error_bound": _finite_or_none(result.tip_error_bound),
        "min_clearance": _finite_or_none(result.min_clearance),
        "clearance_bound": _finite_or_none(result.clearance_bound),
        "verified_fidelity": result.verified_fidelity,
        "robust": result.robust,
        "worst_perturbed_tip_error": _finite_or_none(result.worst_perturbed_tip_error),
        "observed_order": _order(result.error_estimate),
        "violated": list(result.violated),
        "path": np.asarray(result.path).tolist(),
        "s": np.asarray(result.s).tolist(),
        "simulations": result.simulations,
        "corner_simulations": result.corner_simulations,
        "seed_evaluations": result.seed_evaluations,
        "iterations": result.iterations,
        "wall_time_s": result.wall_time_s,
        "straight_reachable": result.straight_reachable,
        "method": result.method,
        "fidelity": fidelity,
        "per_bevel": {
            b: {
                "plan": plan_dict(v.plan),
                "feasible": v.feasible,
                "tip_error": _finite_or_none(v.tip_error),
                "tip_error_bound": _finite_or_none(v.tip_error_bound),
                "min_clearance": _finite_or_none(v.min_clearance),
                "clearance_bound": _finite_or_none(v.clearance_bound),
                "verified_fidelity": v.verified_fidelity,
                "violated": list(v.violated),
            }
            for b, v in result.per_bevel.items()
        },
    }


def _progress(info: IterationInfo) -> None:
    best = "none yet" if not math.isfinite(info.best_cost) else f"{info.best_cost * 1e3:.2f} mm"
    print(f"\r  iteration {info.iteration:3d} ({info.bevel:5s})  best d: {best:12s}  "
          f"simulations: {info.simulations:3d}  {info.elapsed_s:6.2f} s",
          end="", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Plan and report; 0 = verified feasible, 1 = infeasible/timeout, 2 = invalid request."""
    options.output_file(args.png, "--png", (".png",))
    if args.min_success is not None:
        return run_robust(args)
    scene = load_scene(resolve_scene_path(args.scene))
    budget = args.max_time if math.isfinite(args.max_time) and args.max_time > 0 else None
    planner = ScenePlanner.from_scene(scene, args.fidelity, method=args.method, budget_s=budget)
    overrides: dict[str, Any] = {
        "bevel": args.bevel, "max_planning_time": args.max_time,
        "y0_precision": options.finite_length(args.y0_precision, "--y0-precision"),
        "theta_precision": options.angle_precision(args.theta_precision),
        "max_bevel_flips": args.max_flips,
    }
    if args.target is not None:
        overrides["target"] = np.array(args.target, dtype=float)
    problem = planner.problem(**overrides)
    callback = _progress if (not args.json and sys.stderr.isatty()) else None
    result = planner.plan(problem, callback=callback)
    if callback is not None:
        print(file=sys.stderr)
    if args.json:
        out = result_to_dict(result, args.fidelity)
        choice = planner.fidelity
        out["fidelity_level"] = choice.level.name
        out["fidelity_rules"] = list(choice.rules)
        print(json.dumps(out))
    else:
        _print_text(result)
    if args.png:
        write_png(args.png, scene, planner, result, problem.target, problem.obstacles)
    if result.status >= PlanStatus.INVALID_TARGET_OUTSIDE_TISSUE:
        return 2
    return 0 if result.feasible else 1


def run_robust(args: argparse.Namespace) -> int:
    """``plan --min-success P``: ``plan_robust``; 0 = P reached, 1 = not reached, 2 = invalid.

    The request is the scene's (``--target`` replacing its target); what ``plan_robust``
    cannot honour is refused by option name.
    """
    for option, ok in (("--bevel", args.bevel == "either"), ("--max-flips", args.max_flips == 0),
                       ("--method", args.method == "default")):
        if not ok:
            raise InvalidRequestError(option, getattr(args, option[2:].replace("-", "_")),
                                      "--min-success plans with both bevels, no bevel flips "
                                      "and the default method only")
    if args.samples < 1:
        raise InvalidRequestError("--samples", args.samples, "must be >= 1")
    scene = load_scene(resolve_scene_path(args.scene))
    if args.target is not None:
        scene = replace(scene, target=np.array(args.target, dtype=float))
    if scene.uncertainty is None and not args.json:
        print("note: the scene has no uncertainty: block; one deterministic simulation",
              file=sys.stderr)
    bar = robustness_cmd.ProgressBar(sys.stderr.isatty() or not args.json)
    budget = args.max_time if math.isfinite(args.max_time) and args.max_time > 0 else None
    res = uncertainty.plan_robust(
        scene, args.min_success, samples=args.samples, fidelity_name=args.fidelity,
        planning_time=budget, scheduler_address=args.scheduler,
        progress=lambda phase, done, total: bar(done, total, phase))
    if args.json:
        out = robustness_cmd.robust_to_dict(res)
        low, high = (math.nan, math.nan) if res.estimate is None else res.estimate.interval
        out.update(success_probability_low=_finite_or_none(low),
                   success_probability_high=_finite_or_none(high),
                   success_samples=0 if res.estimate is None else res.estimate.samples,
                   success_probability=_finite_or_none(res.success_probability))
        print(json.dumps(out))
    else:
        print(f"status: {res.status.name} ({res.message})")
        if res.estimate is not None:
            print(robustness_cmd.estimate_text(res.estimate))
        if math.isfinite(res.extra_depth):
            print(f"extra depth over the nominal plan: {res.extra_depth * 1e3:.3f} mm")
    if args.png and res.estimate is not None:
        uncertainty.plot_estimate(res.estimate, scene, args.png)
    return 0 if res.status is PlanStatus.SUCCESS else 1


def _print_text(result: PlanResult) -> None:
    print(f"status: {result.status.name} ({result.message})")
    if result.plan is not None:
        p = result.plan
        print(f"plan: y0 = {p.y0 * 1e3:.3f} mm, theta = {math.degrees(p.theta):.3f} deg, "
              f"bevel = {p.bevel}, d = {p.d * 1e3:.3f} mm")
        if p.flip_depths:
            print(f"bevel flips ({p.flips}) at depths " + ", ".join(
                f"{f * 1e3:.3f}" for f in p.flip_depths) + " mm")
        print(f"verified at {result.verified_fidelity}: tip error "
              f"{result.tip_error * 1e3:.3f} ± {result.tip_error_bound * 1e3:.3f} mm, min "
              f"clearance {result.min_clearance * 1e3:.3f} ± {result.clearance_bound * 1e3:.3f}"
              f" mm, feasible = {result.feasible}")
        if result.robust is not None:
            print(f"robust to the precision: {result.robust} (worst corner tip error "
                  f"{result.worst_perturbed_tip_error * 1e3:.3f} mm)")
    for b, v in result.per_bevel.items():
        if v.plan is not None:
            print(f"  {b:5s}: d = {v.plan.d * 1e3:.3f} mm, tip error {v.tip_error * 1e3:.3f} mm,"
                  f" feasible = {v.feasible}")
    print(f"straight needle could reach the target: {result.straight_reachable}")
    print(f"{result.method} method: {result.simulations} simulations, {result.iterations} "
          f"iterations, {result.wall_time_s:.3f} s")


BEVEL_COLORS = {"left": "tab:blue", "right": "tab:red"}


def write_png(
    path: str, scene: Any, planner: ScenePlanner, result: PlanResult, target: Any,
    obstacles: Any = None,
) -> None:
    """Draw the plan: tissue, planned needle(s), target, obstacles and insertion limits.

    The tissue is drawn deformed by the best plan when the simulator is the tissue simulation
    (the plan is simulated once more for its displacement field and world-frame needle);
    every bevel's verified path is drawn in the material frame (dotted when infeasible), with
    a numbered marker at each bevel flip (``render.draw_flips``).
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    shown = replace(
        scene,
        target=None if target is None else np.asarray(target, dtype=float),
        obstacles=scene.obstacles if obstacles is None else tuple(obstacles),
    )
    fig, ax = render.new_figure()
    sim = planner.simulator
    mesh, displacement, needle_world = None, None, None
    if result.plan is not None and hasattr(sim, "simulate") and hasattr(sim, "display_mesh"):
        sim = sim.for_plan(result.plan) if hasattr(sim, "for_plan") else sim
        full = sim.simulate(result.plan)
        mesh, displacement, needle_world = sim.display_mesh, full.displacement, full.needle_world
    render.draw_scene(ax, shown, mesh=mesh, displacement=displacement,
                      color_by="displacement" if mesh is not None else "region", legend=False)
    handles: list[Any] = []
    if needle_world is not None:
        handles += ax.plot(needle_world[:, 0], needle_world[:, 1], "-", color="k", lw=2.0,
                           label=f"needle ({result.plan.bevel}), deformed tissue")
    for b, v in result.per_bevel.items():
        if v.plan is None or len(v.path) == 0:
            continue
        note = "" if v.feasible else " (infeasible)"
        handles += ax.plot(v.path[:, 0], v.path[:, 1], "-" if v.feasible else ":",
                           color=BEVEL_COLORS[b], lw=1.4,
                           label=f"{b} bevel plan, d = {v.plan.d * 1e3:.1f} mm{note}")
        handles += render.draw_flips(ax, v.path, v.s, v.plan.flip_depths,
                                     label=f"bevel flips of the {b} plan")
    handles.append(Patch(facecolor=render.OBSTACLE_COLOUR, alpha=0.35,
                         edgecolor=render.OBSTACLE_COLOUR, label="obstacles"))
    handles.append(Line2D([], [], color=render.INSERTION_COLOUR, lw=4.0,
                          label="insertion segment, theta limits"))
    handles.append(Line2D([], [], marker="x", ms=8, mew=2.0, color=render.TARGET_COLOUR,
                          ls="none", label="target"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0) if mesh is None
              else (0.0, -0.12), fontsize="small", frameon=False)
    ax.set_title(f"{scene.name}: {result.status.name}, {result.method} method, "
                 f"{result.simulations} simulations, {result.wall_time_s:.2f} s", fontsize=9)
    render.save_figure(fig, path)
    import matplotlib.pyplot as plt

    plt.close(fig)


