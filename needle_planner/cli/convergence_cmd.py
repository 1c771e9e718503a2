"""``needle-planner convergence``: the convergence study of the fidelity levels on a scene."""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Any

from needle_planner.analysis import convergence
from needle_planner.cli import options
from needle_planner.core.scene import load_scene, resolve_scene_path


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``convergence`` sub-command."""
    p = subparsers.add_parser(
        "convergence",
        help="measure how the fidelity levels converge (orders, extrapolated limit, errors)",
        description="Simulate fixed plans at every tissue level and at one refinement beyond "
        "reference (mesh area / 4, cut and time steps / 2); print the successive tip "
        "differences, the observed orders, each level's error against the refined check and "
        "against the Richardson-extrapolated limit with its estimate, and the sensitivities "
        "at reference (time step / 2, cut step / 2, a 1/4-area corridor, insertion speed). "
        "The refined check is expensive (minutes on large scenes).",
    )
    p.add_argument("scene", help="scene YAML file (or the name of a shipped scene)")
    p.add_argument("--plans", nargs="+", metavar="Y0,THETA,BEVEL,D",
                   help="insertions to study, e.g. 0.0,0.1,left,0.06 (y0 [m], theta [rad], "
                   "bevel, depth [m]); default: the probe and two spanning the limits")
    p.add_argument("--no-sensitivities", action="store_true",
                   help="skip the sensitivities at reference")
    p.add_argument("--csv", metavar="FILE", help="write the per-run table as CSV (the "
                   "sensitivities go next to it as FILE_sensitivities.csv)")
    p.add_argument("--json", metavar="FILE", help="write the whole study as JSON")
    p.add_argument("--png", metavar="FILE", help="plot the errors and estimates per level")
    return p


def _mm(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1e3 * x:.3f}"


def _num(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.2f}"


def plan_table(study: convergence.ConvergenceStudy) -> str:
    """One block per plan: a line per level."""
    lines = []
    for pc in study.plans:
        y0, theta, bevel, d = pc.plan
        lines.append(f"plan y0 {y0:.4g} m, theta {theta:.4g} rad, {bevel}, d {d:.4g} m: "
                     f"limit order {_num(pc.limit_order)}, successive differences "
                     + ("shrink" if pc.monotone else "do NOT shrink monotonically"))
        head = (f"  {'level':<10} {'nodes':>7} {'time s':>8} {'status':<10} {'d next mm':>9} "
                f"{'order':>6} {'vs refined':>10} {'vs limit':>9} {'estimate':>9}")
        lines += [head, "  " + "-" * (len(head) - 2)]
        n = len(pc.runs)
        for k, r in enumerate(pc.runs):
            nxt = pc.tip_differences_m[k] if k < n - 1 else math.nan
            order = pc.tip_orders[k - 2] if k >= 2 else math.nan
            lines.append(
                f"  {r.level:<10} {r.nodes:>7} {r.time_s:>8.3g} {r.status:<10} {_mm(nxt):>9} "
                f"{_num(order):>6} {_mm(pc.error_vs_refined_m[k]):>10} "
                f"{_mm(pc.error_vs_limit_m[k]):>9} {_mm(pc.estimate_m[k]):>9}")
        lines.append("")
    lines.append("tip distances in mm; order: observed from the run and the two coarser; "
                 "estimate: Richardson from the runs up to the level")
    return "\n".join(lines)


def sensitivity_table(study: convergence.ConvergenceStudy) -> str:
    """The sensitivities at reference as fixed-width text."""
    head = f"{'change':<18} {'tip mm':>8} {'path mm':>8} {'status':<10} {'time s':>7}  note"
    lines = [head, "-" * len(head)]
    for s in study.sensitivities:
        lines.append(f"{s.change:<18} {_mm(s.tip_shift_m):>8} {_mm(s.path_shift_m):>8} "
                     f"{s.status:<10} {s.time_s:>7.3g}  {s.note}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Measure and print; returns 0."""
    options.output_file(args.csv, "--csv", (".csv",))
    options.output_file(args.json, "--json", (".json",))
    options.output_file(args.png, "--png", (".png",))
    plans = tuple(options.insertion_plan(t, "--plans") for t in args.plans) if args.plans else None
    path = resolve_scene_path(args.scene)
    scene = load_scene(path)

    def progress(text: str) -> None:
        print(f"  .. {text}", file=sys.stderr, flush=True)

    study = convergence.run_study([(scene, plans)],
                                  with_sensitivities=not args.no_sensitivities,
                                  progress=progress)
    mach = study.machine
    print(f"scene    {scene.name}  ({path})")
    print(f"machine  {mach['date']}, nproc {mach['nproc']}, {mach['cpu']}")
    print()
    print(plan_table(study))
    if study.sensitivities:
        print()
        print("sensitivities at reference on the first plan:")
        print(sensitivity_table(study))
    if args.csv:
        csv_path = pathlib.Path(args.csv)
        sens_path = csv_path.with_name(csv_path.stem + "_sensitivities.csv")
        convergence.write_csv(study, csv_path, sens_path if study.sensitivities else None)
        print(f"\ncsv      {csv_path}" + (f", {sens_path}" if study.sensitivities else ""))
    if args.json:
        print(f"json     {convergence.write_json(study, args.json)}")
    if args.png:
        print(f"plot     {convergence.plot_study(study, args.png)}")
    return 0
