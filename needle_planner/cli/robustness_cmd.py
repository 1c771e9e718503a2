"""``needle-planner robustness``: success probability of a plan under the scene's uncertainty.

``--plan Y0,THETA,BEVEL,D`` estimates one plan's probability; ``--min-success P`` instead
looks for the shortest plan meeting ``P`` (:func:`~needle_planner.analysis.uncertainty.
plan_robust`). Lengths in metres, angles in radians unless ``--degrees``.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Any, Mapping

from needle_planner.analysis import uncertainty
from needle_planner.analysis.sampling import METHODS
from needle_planner.cli import options
from needle_planner.core.errors import InvalidRequestError, InvalidSceneError
from needle_planner.core.fidelity import FIDELITY_NAMES
from needle_planner.core.scene import (
    Scene,
    load_scene,
    resolve_scene_path,
    scene_from_dict,
    scene_to_dict,
)
from needle_planner.core.scene_io import read_scene_yaml

#: width of the progress bar [characters]
BAR = 30


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``robustness`` sub-command."""
    p = subparsers.add_parser(
        "robustness",
        help="success probability of a plan under the scene's uncertainty: block",
        description="Sample the scene's uncertainty: block (tissue, needle, entry precision) "
        "and simulate the plan on each sample: P(tip within eps_t and clearance >= eps_o) "
        "with its confidence interval, the tip-error distribution (--png, --json). With "
        "--min-success P, plan the shortest plan whose estimated P meets P instead. Lengths "
        "in metres, angles in radians unless --degrees.",
    )
    p.add_argument("scene", help="scene YAML file, or the name of a shipped scene")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--plan", metavar="Y0,THETA,BEVEL,D",
                      help="the plan: y0 [m], theta [rad, or deg with --degrees], bevel "
                      "(left/right), insertion distance d [m], e.g. 0.0063,0.19,right,0.0565")
    what.add_argument("--min-success", type=float, metavar="P",
                      help="robust planning: the shortest plan with estimated P >= this")
    p.add_argument("--degrees", action="store_true", help="THETA of --plan is in degrees")
    p.add_argument("--uncertainty", metavar="FILE",
                   help="YAML file with an uncertainty: block replacing the scene's")
    p.add_argument("--samples", type=int, default=1000, metavar="N",
                   help="samples (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    p.add_argument("--qmc", action="store_true",
                   help="scrambled Sobol quasi-Monte Carlo (N a power of 2 is best)")
    p.add_argument("--fidelity", default="balanced", choices=FIDELITY_NAMES,
                   metavar="LEVEL", help=f"fidelity of every simulation, one of "
                   f"{', '.join(FIDELITY_NAMES)} (default balanced)")
    p.add_argument("--screen-fidelity", default="kinematic", choices=FIDELITY_NAMES,
                   metavar="LEVEL", help="--min-success: fidelity of the screening "
                   "(default kinematic)")
    p.add_argument("--workers", type=int, default=0, metavar="K",
                   help="local Dask worker processes (0: in-process, the default; -1: one per "
                   "CPU)")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="address of an existing Dask scheduler (tcp://host:8786)")
    p.add_argument("--confidence", type=float, default=0.95, help="interval level (0.95)")
    p.add_argument("--interval", choices=uncertainty.INTERVALS, default="wilson")
    p.add_argument("--png", metavar="FILE", help="tip-error histogram and tips over the scene")
    p.add_argument("--json", action="store_true", help="print JSON (per-sample data included)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


def with_uncertainty_file(scene: Scene, path: str) -> Scene:
    """The scene with the ``uncertainty:`` block of a YAML file (read by the bounded loader).

    The file holds either ``uncertainty: {...}`` or the block's keys at its top level.
    """
    data = read_scene_yaml(pathlib.Path(path))
    if not isinstance(data, Mapping):
        raise InvalidSceneError("--uncertainty", path, "must be a mapping (an uncertainty: "
                                "block)")
    block = data["uncertainty"] if "uncertainty" in data else data
    d = scene_to_dict(scene)
    d["uncertainty"] = block
    return scene_from_dict(d, source=str(scene.name))


class ProgressBar:
    """A one-line progress bar on stderr (redrawn in place on a terminal)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.last = -1

    def __call__(self, done: int, total: int, label: str = "samples") -> None:
        """Show ``done`` of ``total``."""
        if not self.enabled or total <= 0:
            return
        frac = done / total
        tenth = int(10 * frac)
        if not self.tty and tenth == self.last and done < total:
            return
        self.last = tenth
        fill = int(BAR * frac)
        line = f"{label}: [{'#' * fill}{'.' * (BAR - fill)}] {done}/{total}"
        if self.tty:
            print("\r" + line, end="\n" if done >= total else "", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)


def _mm(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1e3 * x:.3f}"


def estimate_text(est: uncertainty.SuccessEstimate) -> str:
    """Human-readable summary of an estimate."""
    lo, hi = est.interval
    q = uncertainty.tip_error_quantiles(est.tip_errors)
    p = est.plan
    lines = [
        f"plan: y0 = {p.y0 * 1e3:.3f} mm, theta = {math.degrees(p.theta):.3f} deg, "
        f"bevel {p.bevel}, d = {p.depth * 1e3:.3f} mm",
        f"success probability: {est.probability:.4f}  {100 * est.confidence:g} % "
        f"{est.interval_method} interval [{lo:.4f}, {hi:.4f}]",
        f"samples: {est.samples} of {est.requested} ({est.method}, seed {est.seed}), "
        f"{est.successes} successes, {est.errors} simulation errors; status {est.status}",
    ]
    if q:
        lines.append("tip error [mm]: " + ", ".join(f"{k} {_mm(v)}" for k, v in q.items()))
    lines.append(f"fidelity {est.fidelity}; {est.workers} workers ({est.scheduler}); wall "
                 f"{est.wall_time_s:.2f} s, simulation {est.sim_time_s:.2f} s, simulator "
                 f"builds {est.build_time_s:.2f} s")
    if est.names:
        lines.append("uncertain: " + ", ".join(est.names))
    return "\n".join(lines)


def robust_to_dict(res: uncertainty.RobustPlanResult) -> dict[str, Any]:
    """JSON-ready summary of a robust plan."""
    plan_dict = options.plan_dict
    return {
        "status": res.status.name,
        "message": res.message,
        "plan": plan_dict(res.plan),
        "success_probability": res.success_probability,
        "interval": None if res.estimate is None else list(res.estimate.interval),
        "min_success_probability": res.min_success_probability,
        "nominal_plan": plan_dict(res.nominal_plan),
        "extra_depth": res.extra_depth if math.isfinite(res.extra_depth) else None,
        "candidates": [
            {"target_factor": c.target_factor, "clearance_margin": c.clearance_margin,
             "screen_plan": plan_dict(c.screen_plan),
             "screen_probability": None if c.screen is None else c.screen.probability,
             "plan": plan_dict(c.plan),
             "probability": None if c.confirm is None else c.confirm.probability,
             "interval": None if c.confirm is None else list(c.confirm.interval)}
            for c in res.candidates],
        "estimate": None if res.estimate is None else res.estimate.to_dict(per_sample=False),
        "wall_time_s": res.wall_time_s,
    }


def run(args: argparse.Namespace) -> int:
    """Execute ``robustness``; exit 0 (estimate done or robust plan found), 1, or 2."""
    png = options.output_file(args.png, "--png", (".png",))
    if args.samples < 1:
        raise InvalidRequestError("--samples", args.samples, "must be >= 1")
    plan = (options.insertion_plan(args.plan, degrees=args.degrees)
            if args.plan is not None else None)
    scene = load_scene(resolve_scene_path(args.scene))
    if args.uncertainty is not None:
        scene = with_uncertainty_file(scene, args.uncertainty)
    if scene.uncertainty is None and not args.json:
        print("note: the scene has no uncertainty: block; one deterministic simulation",
              file=sys.stderr)
    bar = ProgressBar(not args.no_progress)
    method = METHODS[1] if args.qmc else METHODS[0]
    workers = args.workers if args.scheduler is None else None
    if plan is not None:
        est = uncertainty.estimate_success(
            scene, plan, samples=args.samples, seed=args.seed, method=method,
            fidelity_name=args.fidelity, confidence=args.confidence, interval=args.interval,
            workers=workers, scheduler_address=args.scheduler, progress=bar)
        if png is not None:
            uncertainty.plot_estimate(est, scene, png)
        if args.json:
            print(json.dumps(est.to_dict()))
        else:
            print(estimate_text(est))
            if png is not None:
                print(f"wrote {png}")
        return 0
    res = uncertainty.plan_robust(
        scene, args.min_success, samples=args.samples, seed=args.seed, method=method,
        fidelity_name=args.fidelity, screen_fidelity=args.screen_fidelity, workers=workers,
        scheduler_address=args.scheduler,
        progress=lambda phase, done, total: bar(done, total, phase))
    if png is not None and res.estimate is not None:
        uncertainty.plot_estimate(res.estimate, scene, png)
    if args.json:
        print(json.dumps(robust_to_dict(res)))
    else:
        print(f"status: {res.status.name} ({res.message})")
        if res.estimate is not None:
            print(estimate_text(res.estimate))
        if math.isfinite(res.extra_depth):
            print(f"extra depth over the nominal plan: {_mm(res.extra_depth)} mm")
        for c in res.candidates:
            sp = "-" if c.screen is None else f"{c.screen.probability:.3f}"
            cp = "-" if c.confirm is None else f"{c.confirm.probability:.3f}"
            d = "-" if c.screen_plan is None else _mm(c.screen_plan.depth)
            print(f"  rung k = {c.target_factor:g}, margin {1e3 * c.clearance_margin:g} mm: "
                  f"screen d {d} mm P {sp}; confirm P {cp}")
    return 0 if res.status.name == "SUCCESS" else 1
