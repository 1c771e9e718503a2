"""``needle-planner simulate``: one needle insertion, reported as text/JSON, PNG and GIF."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from needle_planner.cli import options
from needle_planner.core import fidelity, render
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.core.paths import InsertionPlan, InsertionResult
from needle_planner.core.plan_corridor import PlanCorridorSimulator
from needle_planner.core.scene import load_scene, resolve_scene_path


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``simulate`` sub-command."""
    p = subparsers.add_parser(
        "simulate",
        help="simulate one insertion (y0, theta, bevel, depth) through the deforming tissue",
        description="Simulate one bevel-tip needle insertion through the scene's tissue. "
        "Angles in radians unless --degrees; lengths in metres.",
    )
    p.add_argument("scene", help="scene YAML file, or the name of a shipped scene")
    p.add_argument("--y0", type=float, required=True, help="insertion location y0 [m]")
    p.add_argument("--theta", type=float, required=True, help="insertion angle [rad]")
    p.add_argument("--degrees", action="store_true", help="--theta is in degrees")
    p.add_argument("--bevel", choices=("left", "right"), required=True)
    p.add_argument("--depth", type=float, required=True, help="insertion distance d [m]")
    p.add_argument("--flip-at", type=float, nargs="+", default=(), metavar="S",
                   help="insertion depths [m] at which the bevel is rotated by 180 deg, "
                   "strictly increasing inside (0, depth); --bevel is the starting bevel")
    p.add_argument("--fidelity", default=None, choices=FIDELITY_NAMES, metavar="LEVEL",
                   help=f"fidelity, one of {', '.join(FIDELITY_NAMES)} (auto: the cheapest "
                   "level meeting the scene's target tolerance); default: the scene's own "
                   "settings (= balanced)")
    p.add_argument("--integrator", choices=("quasi_static", "implicit", "explicit"),
                   default=None, help="override the scene's integrator")
    p.add_argument("--frames", type=int, default=0,
                   help="keep a frame every N steps (default: about 40 frames with --animate)")
    p.add_argument("--error-estimate", action="store_true",
                   help="also simulate the plan at the two next coarser discretizations and "
                   "report the Richardson-type estimate of the tip's discretization error [m] "
                   "(tissue levels only)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--png", metavar="FILE", help="draw the deformed tissue and the needle")
    p.add_argument("--animate", metavar="FILE.gif", help="animate the insertion")
    return p


def result_to_dict(result: InsertionResult, sim: Any) -> dict[str, Any]:
    """JSON-ready summary of an insertion (material-frame path from entry to tip).

    ``elements`` and ``nodes`` (the mesh's corner nodes) are 0 for the kinematic model (no
    mesh); ``element`` is the tissue model's (``cst``, ``p2``; ``kinematic`` without one) and
    ``dofs`` its displacement entries (2 per FE node, mid-edge nodes included).
    """
    k = max(result.entry_index, 0)
    mesh = getattr(sim, "mesh", None)
    return {
        "status": str(result.status),
        "message": result.message,
        "plan": options.plan_dict(result.plan),
        "base": result.path[0].tolist(),
        "path": result.path[k:].tolist(),
        "s": result.s[k:].tolist(),
        "tip": result.tip_material.tolist(),
        "tip_world": result.tip_world.tolist(),
        "needle_world": result.needle_world.tolist(),
        "depth_reached": result.depth,
        "max_displacement": result.max_displacement,
        "max_tip_force": float(result.tip_force.max()) if result.tip_force.size else 0.0,
        "cuts": result.cuts,
        "elements": 0 if mesh is None else mesh.n_elements,
        "nodes": 0 if mesh is None else mesh.n_nodes,
        "element": getattr(sim, "element", "kinematic"),
        "dofs": int(getattr(sim, "n_dofs", 0)),
        "integrator": result.integrator,
        "substeps": result.substeps,
        "frames": result.steps,
        "frames_kept": len(result.frames),
        "wall_time_s": result.wall_time_s,
        "rules": list(result.rules),
    }


def draw_insertion(ax, scene, sim: Any, displacement: np.ndarray,
                   needle_world: np.ndarray, path: np.ndarray | None = None,
                   s: np.ndarray | None = None, flip_depths: Any = ()) -> None:
    """Deformed mesh (the tissue alone for the kinematic model), needle and material path.

    With the path's depths ``s`` [m], each of ``flip_depths`` [m] is marked on the path.
    """
    mesh = getattr(sim, "display_mesh", None)
    render.draw_scene(ax, scene, mesh=None)
    if mesh is not None:
        render.draw_mesh(ax, mesh, displacement=displacement, color_by="displacement")
    ax.plot(needle_world[:, 0], needle_world[:, 1], "-", color="k", lw=2.0, label="needle")
    ax.plot(needle_world[-1, 0], needle_world[-1, 1], "o", color="k", ms=4)
    if path is not None:
        ax.plot(path[:, 0], path[:, 1], "--", color="tab:orange", lw=1.0,
                label="cut path (material frame)")
        if s is not None:
            render.draw_flips(ax, path, s, flip_depths)


def run(args: argparse.Namespace) -> int:
    """Simulate and report; exit code 0 when the insertion completed, 1 when it stopped."""
    options.output_file(args.png, "--png", (".png",))
    options.output_file(args.animate, "--animate", (".gif",))
    options.finite_length(args.depth, "--depth")
    if args.frames < 0:
        raise InvalidRequestError("--frames", args.frames, "must be >= 0 (0: automatic)")
    theta = math.radians(args.theta) if args.degrees else args.theta
    options.insertion_angle(theta)
    scene = load_scene(resolve_scene_path(args.scene))
    plan = options.checked_plan(
        InsertionPlan(args.y0, theta, args.bevel, args.depth, tuple(args.flip_at)))
    choice, sim = fidelity.resolve(scene, args.fidelity, integrator=args.integrator)
    level_rules = choice.rules
    if args.error_estimate and (choice.level.kinematic or args.integrator is not None):
        raise InvalidRequestError("--error-estimate", choice.level.name,
                                  "needs a tissue level with the scene's integrator")
    every = args.frames or (max(1, int(args.depth / (scene.needle.insertion_speed
                                                      * scene.needle.time_step) / 40))
                            if args.animate else None)
    progress = None
    if not args.json and sys.stderr.isatty():
        def progress(frame):
            print(f"\r  depth {frame.depth * 1e3:6.1f} mm  tip force {frame.tip_force:6.3f} N",
                  end="", file=sys.stderr, flush=True)
    result = sim.simulate(plan, frame_every=every, callback=progress)
    if progress is not None:
        print(file=sys.stderr)
    summary = result_to_dict(result, sim)
    summary["rules"] = list(level_rules) + summary["rules"]
    if isinstance(sim, PlanCorridorSimulator):  # reference: the plan's own fine zone
        summary["plan_corridor"] = sim.report(plan)
    if args.error_estimate:
        est = fidelity.estimate_tip_error(scene, choice.level, plan, result)
        summary["error_estimate"] = {
            "level": est.level, "coarser": list(est.coarser), "through": est.through or None,
            "tip_error_bound": est.tip_error_bound if math.isfinite(est.tip_error_bound)
            else None,
            "path_error_bound": est.path_error_bound if math.isfinite(est.path_error_bound)
            else None,
            "observed_order": est.observed_order if math.isfinite(est.observed_order) else None,
            "tip_changes": [c if math.isfinite(c) else None for c in est.tip_changes],
        }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"status: {summary['status']} ({summary['message']})")
        if plan.flip_depths:
            print(f"bevel {plan.bevel} flipped at " + ", ".join(
                f"{f * 1e3:.2f}" for f in plan.flip_depths) + " mm")
        print(f"tip (material) [m]: y = {result.tip_material[0]:.5f}, "
              f"z = {result.tip_material[1]:.5f}; depth reached {result.depth * 1e3:.2f} mm")
        print(f"max displacement: {result.max_displacement * 1e3:.3f} mm; cuts: {result.cuts}; "
              f"frames: {result.steps} ({result.integrator}, {result.substeps} sub-steps)")
        print(f"mesh: {summary['nodes']} nodes, {summary['elements']} {summary['element']} "
              f"elements ({summary['dofs']} DOFs); "
              f"wall time {result.wall_time_s * 1e3:.1f} ms")
        if "plan_corridor" in summary:
            pc = summary["plan_corridor"]
            print(f"plan corridor: {pc['corridor_elements']} elements in the fine zone around "
                  f"the plan's path, {pc['far_field_elements']} outside")
        if args.error_estimate:
            e = summary["error_estimate"]
            source = (f"through {e['through']}, from " if e["through"] else "from ") + \
                ", ".join(e["coarser"])
            print(f"error estimate at {e['level']} ({source}): tip "
                  f"{e['tip_error_bound']} m, path {e['path_error_bound']} m, observed order "
                  f"{e['observed_order']}")
    if args.png:
        fig, ax = render.new_figure()
        k = max(result.entry_index, 0)
        draw_insertion(ax, scene, sim, result.displacement, result.needle_world,
                       result.path[k:], result.s[k:], plan.flip_depths)
        ax.set_title(f"{scene.name}: {plan.bevel} bevel, y0 = {plan.y0 * 1e3:.1f} mm, "
                     f"theta = {math.degrees(plan.theta):.1f} deg, d = {plan.depth * 1e3:.1f} mm"
                     f" ({result.status})", fontsize=9)
        ax.legend(loc="lower right", fontsize=7)
        render.save_figure(fig, args.png)
    if args.animate:
        if not result.frames:
            raise InvalidRequestError(
                "--animate", args.animate,
                f"nothing to animate: the needle did not advance inside the tissue (depth "
                f"{args.depth:g} m, status {result.status})")
        write_animation(args.animate, scene, sim, result)
    return 0 if result.ok else 1


def write_animation(path: str, scene, sim: Any, result: InsertionResult) -> None:
    """GIF of the kept frames (Pillow writer)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, ax = render.new_figure()
    frames = result.frames

    def draw(i):
        ax.clear()
        f = frames[i]
        draw_insertion(ax, scene, sim, f.displacement, f.needle_world)
        ax.set_title(f"depth {f.depth * 1e3:.1f} mm, tip force {f.tip_force:.3f} N", fontsize=9)

    anim = FuncAnimation(fig, draw, frames=len(frames), interval=80)
    anim.save(path, writer=PillowWriter(fps=12))
    import matplotlib.pyplot as plt

    plt.close(fig)
