"""``needle-planner tradeoff``: measure the fidelity levels and model-reduction rules."""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Any

from needle_planner.analysis import tradeoff
from needle_planner.cli import options
from needle_planner.core import fidelity
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.scene import load_scene, resolve_scene_path


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``tradeoff`` sub-command."""
    p = subparsers.add_parser(
        "tradeoff",
        help="measure speed versus accuracy of each fidelity level and each model rule",
        description="Run each fidelity level on the scene and print simulation time (median "
        "of N runs of the probe and of representative insertions), planning time (default "
        "planner, a time budget per level), tip and path error against the Richardson-"
        "extrapolated limit (from accurate, reference and a refined check beyond it) with "
        "each level's error estimate beside, path error against the reference level (max at "
        "equal depth and final tip distance), the plan's tip error re-simulated at reference, "
        "and memory; then the time saved and error added by each model-reduction rule.",
    )
    p.add_argument("scene", help="scene YAML file (or the name of a shipped scene)")
    p.add_argument("--csv", metavar="FILE", help="write the level table as CSV (the rule "
                   "table goes next to it as FILE_rules.csv)")
    p.add_argument("--png", metavar="FILE", help="plot error against time (log axes)")
    p.add_argument("--levels", nargs="+", default=list(fidelity.LEVEL_ORDER),
                   choices=list(fidelity.LEVEL_ORDER), metavar="LEVEL",
                   help=f"levels to measure (default: all of {', '.join(fidelity.LEVEL_ORDER)};"
                   " reference is always simulated as the yardstick)")
    p.add_argument("--repeats", type=int, default=3, metavar="N",
                   help="timing samples per simulation (median; levels whose first run takes "
                   f"over {tradeoff.REPEAT_TIME_CAP_S:g} s are run once)")
    p.add_argument("--no-plan", action="store_true", help="skip the planning columns")
    p.add_argument("--plan-budget", type=float, default=tradeoff.PLAN_BUDGET_S, metavar="S",
                   help="planning-time budget per level [s] (default %(default)g); the "
                   "verification simulation runs after it")
    p.add_argument("--no-rules", action="store_true", help="skip the model-reduction rules")
    p.add_argument("--no-memory", action="store_true", help="skip the tracemalloc pass")
    p.add_argument("--no-limit", action="store_true",
                   help="skip the refined check beyond reference and the errors against the "
                   "extrapolated limit (only against reference)")
    p.add_argument("--json", metavar="FILE", help="write the whole report as JSON")
    return p


def _mm(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1e3 * x:.3f}"


def _s(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.3g}"


def level_table(report: tradeoff.TradeoffReport) -> str:
    """The level table as fixed-width text."""
    head = (f"{'level':<10} {'nodes':>6} {'setup s':>8} {'probe s':>8} {'n':>2} "
            f"{'plans s':>8} {'tip@lim':>8} {'estim.':>8} {'path@lim':>8} {'tip@chk':>8} "
            f"{'path mm':>8} {'tip mm':>8} {'plan':<9} {'plan s':>7} "
            f"{'budget':>6} {'tip@lvl':>8} {'tip@ref':>8} {'peak MB':>8} {'K MB':>6}")
    lines = [head, "-" * len(head)]
    for m in report.levels:
        peak = (f"{m.tracemalloc_peak_bytes / 2**20:.1f}" + ("*" if m.memory_scope == "build"
                                                              else "")
                if m.memory_scope else "-")
        lines.append(
            f"{m.level:<10} {m.nodes:>6} {_s(m.setup_time_s):>8} {_s(m.sim_time_s):>8} "
            f"{m.repeats:>2} {_s(m.plans_time_s):>8} {_mm(m.tip_error_limit_m):>8} "
            f"{_mm(m.tip_estimate_m):>8} {_mm(m.path_error_limit_m):>8} "
            f"{_mm(m.tip_error_refined_m):>8} {_mm(m.path_error_m):>8} "
            f"{_mm(m.tip_error_m):>8} {(m.plan_status or '-'):<9} {_s(m.plan_time_s):>7} "
            f"{_s(m.plan_budget_s):>6} {_mm(m.plan_tip_error_m):>8} "
            f"{_mm(m.plan_tip_error_reference_m):>8} {peak:>8} "
            f"{m.matrix_bytes / 2**20:>6.2f}")
    source = next((m.estimate_source for m in report.levels if m.estimate_source), "")
    lines.append("tip@lim / path@lim: vs the Richardson-extrapolated limit (accurate, "
                 "reference, refined check); estim.: the level's error estimate"
                 + (f" ({source})" if source else "") + "; tip@chk: vs the refined check")
    lines.append("path/tip mm: vs reference over the probe and representative insertions; "
                 "tip@lvl / tip@ref: the level's plan, verified at the level / re-simulated "
                 "at reference; peak MB* = building the simulator only")
    return "\n".join(lines)


def rule_table(report: tradeoff.TradeoffReport) -> str:
    """The rule table as fixed-width text."""
    head = (f"{'rule':<24} {'fires':>5} {'with s':>9} {'without s':>9} {'saved s':>9} "
            f"{'speedup':>8} {'error':>9}  note")
    lines = [head, "-" * len(head)]
    for r in report.rules:
        err = "-" if not math.isfinite(r.error_added_m) else f"{r.error_added_m:.2e}"
        lines.append(
            f"{r.rule:<24} {('yes' if r.applies else 'no'):>5} {_s(r.time_with_s):>9} "
            f"{_s(r.time_without_s):>9} {_s(r.time_saved_s):>9} {_s(r.speedup):>8} "
            f"{err:>9}  {r.note}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Measure and print; returns 0."""
    if args.repeats < 1:
        raise InvalidRequestError("--repeats", args.repeats, "must be >= 1")
    if not (args.plan_budget > 0):
        raise InvalidRequestError("--plan-budget", args.plan_budget, "must be > 0 [s]")
    options.output_file(args.csv, "--csv", (".csv",))
    options.output_file(args.png, "--png", (".png",))
    options.output_file(args.json, "--json", (".json",))
    path = resolve_scene_path(args.scene)
    scene = load_scene(path)

    def progress(text: str) -> None:
        print(f"  .. {text}", file=sys.stderr, flush=True)

    report = tradeoff.measure_tradeoff(
        scene, levels=args.levels, repeats=args.repeats, plan=not args.no_plan,
        plan_budget_s=args.plan_budget, rules=not args.no_rules, memory=not args.no_memory,
        refined=not args.no_limit, progress=progress)
    mach = report.machine
    print(f"scene    {scene.name}  ({path})")
    print(f"machine  {mach['date']}, nproc {mach['nproc']}, {mach['cpu']}, "
          f"python {mach['python']}, numpy {mach['numpy']}")
    print()
    print(level_table(report))
    notes = tradeoff.non_monotone(report.levels)
    print()
    print("Pareto front (probe time vs path error): "
          + ", ".join(tradeoff.pareto_front(report.levels)))
    for note in notes:
        print(f"not monotone: {note}")
    if report.rules:
        print()
        print(rule_table(report))
    if args.csv:
        csv_path = pathlib.Path(args.csv)
        rules_path = csv_path.with_name(csv_path.stem + "_rules.csv")
        tradeoff.write_csv(report, csv_path, rules_path if report.rules else None)
        print(f"\ncsv      {csv_path}" + (f", {rules_path}" if report.rules else ""))
    if args.png:
        png = tradeoff.plot_front(report, args.png, tolerance=scene.tolerances.target)
        print(f"plot     {png}")
    if args.json:
        out = {"scene": report.scene, "machine": report.machine, "settings": report.settings,
               "levels": tradeoff.level_rows(report), "rules": tradeoff.rule_rows(report),
               "pareto_front": tradeoff.pareto_front(report.levels), "not_monotone": notes}
        pathlib.Path(args.json).write_text(json.dumps(out, indent=2, default=str))
        print(f"json     {args.json}")
    return 0
