"""Do the plans we call feasible hold at the refined check? (issue 13, a measurement).

Run from the repository root::

    scripts/run_in_env.sh python -m bench.bench_plans_hold --cases 50

For every request below, the default planner with the tissue simulation
(``ScenePlanner.from_scene(scene, "balanced")``, default request: verification on the level
ladder with error bounds) plans once; the returned plan (feasible or not) is then simulated
once more at the **refined check**, one refinement beyond ``reference``
(:func:`needle_planner.analysis.convergence.refined_level`: mesh areas / 4, cut and time
steps / 2), and judged against the request's tolerances with the planner's own clearance
function (:func:`needle_planner.core.penalty.violation_integral`, sampled at
:func:`~needle_planner.core.penalty.default_sample_step`, as the verification does):

- *generated*: ``--cases`` problems of :func:`bench.scene_generator.generate_cases` on the
  default scene, exactly as ``bench/bench_planner.py`` Part 2 builds them (same seed
  argument). They share the default scene's tissue: the planner's simulators and the refined
  simulator are built from the base scene (a generated obstacle is a planning constraint, not
  part of the mesh), so one refined model serves every case;
- *scenes*: the three shipped scenes (``config/scenes/*.yaml``), bevel ``left`` and
  ``right`` requested separately (``planner.problem(bevel=...)``).

Per plan: the reported numbers (``feasible``, ``tip_error``, ``tip_error_bound``,
``min_clearance``, ``clearance_bound``, ``verified_fidelity``, ``robust``, ``simulations``,
``wall_time_s``) and the refined ones: the true tip error, the true minimum clearance, true
feasibility (completed, tip error <= eps_t, clearance >= eps_o), a *false success* (called
feasible, misses at the refined check), and whether the refined tip lies within the reported
bound of the reported tip (``|x_refined - x_reported| <= tip_error_bound``; the same for the
clearance with ``clearance_bound``). Results are written after every plan (CSV and JSON,
``--out-dir``); ``--resume`` keeps the rows already written for the same requests, so a run
can be extended (the first ``n`` generated cases of a seed do not depend on ``--cases``).

The planner is warmed up once per scene (``ScenePlanner.warm_up``; every ladder model up to
the verification's finest level is built and run once on ``fidelity.probe_plan``) and the
ladder's per-plan run cache is emptied before every timed plan, so a request is not answered
from an earlier one's simulations. ``--quick`` is a smoke test: 2 generated cases and the
default scene's left bevel, checked at ``accurate`` instead of the refined check (its numbers
are not the refined check; written to ``plans_hold_quick.*``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import pathlib
import sys
import time
from dataclasses import asdict, dataclass, fields

import numpy as np

from bench.bench_planner import median
from bench.scene_generator import generate_cases
from needle_planner.analysis.convergence import machine_info, refined_level
from needle_planner.core import fidelity
from needle_planner.core.penalty import ObstacleSet, default_sample_step, violation_integral
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import default_scene_path, load_scene

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENES_DIR = ROOT / "config" / "scenes"
#: bounds above this are drawn at it in the figure [m]
BOUND_CLIP_M = 2.0e-3
#: the fidelity every request is planned at (the default)
PLAN_FIDELITY = "balanced"


@dataclass(frozen=True)
class HoldRow:
    """One plan as reported and as simulated at the check level (lengths [m], times [s])."""

    group: str  # "generated" or "scene"
    scene: str
    case: str
    bevel_request: str
    target_y_m: float
    target_z_m: float
    eps_t_m: float
    eps_o_m: float
    n_obstacles: int
    status: str
    feasible: bool
    has_plan: bool
    y0_m: float
    theta_rad: float
    bevel: str
    d_m: float
    flips: int
    verified_fidelity: str
    tip_error_m: float
    tip_error_bound_m: float
    min_clearance_m: float
    clearance_bound_m: float
    robust: bool | None
    worst_perturbed_tip_error_m: float
    simulations: int
    corner_simulations: int
    wall_time_s: float
    load_1min: float
    check_level: str
    check_status: str
    check_tip_error_m: float
    check_min_clearance_m: float
    check_feasible: bool
    false_success: bool
    tip_shift_m: float  # |x_check - x_reported|
    tip_within_bound: bool
    clearance_shift_m: float  # |c_check - c_reported|
    clearance_within_bound: bool
    check_time_s: float


def _f(x) -> float:
    return math.nan if x is None else float(x)


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _clearance(path: np.ndarray, s: np.ndarray, obstacles: ObstacleSet, eps_o: float) -> float:
    """Minimum clearance [m] of a path, computed as the planner's verification does."""
    _, cmin = violation_integral(path, s, obstacles, eps_o, default_sample_step(obstacles, eps_o))
    return float(cmin)


def _within(shift: float, bound: float) -> bool:
    """``shift <= bound`` (False when either is not a number; inf bounds contain anything)."""
    return bool(shift <= bound) if not (math.isnan(shift) or math.isnan(bound)) else False


def measure(group: str, scene_name: str, case: str, bevel_request: str, planner: ScenePlanner,
            problem, check_sim, check_level: str) -> HoldRow:
    """Plan ``problem`` with ``planner``, then re-simulate the returned plan with ``check_sim``."""
    ladder = planner.verification.ladder if planner.verification is not None else None
    if ladder is not None:
        ladder.forget_runs()  # no answer from an earlier request's simulations
    load = os.getloadavg()[0]
    res = planner.plan(problem)
    eps_t, eps_o = float(problem.target_tolerance), float(problem.obstacle_clearance)
    obstacles = ObstacleSet(problem.obstacles)
    target = np.asarray(problem.target, dtype=float)
    plan = res.plan
    base = dict(
        group=group, scene=scene_name, case=case, bevel_request=bevel_request,
        target_y_m=float(target[0]), target_z_m=float(target[1]), eps_t_m=eps_t, eps_o_m=eps_o,
        n_obstacles=len(problem.obstacles), status=res.status.name, feasible=bool(res.feasible),
        has_plan=plan is not None,
        y0_m=_f(plan.y0 if plan else None), theta_rad=_f(plan.theta if plan else None),
        bevel=plan.bevel if plan else "", d_m=_f(plan.d if plan else None),
        flips=len(plan.flip_depths) if plan else 0,
        verified_fidelity=str(res.verified_fidelity), tip_error_m=_f(res.tip_error),
        tip_error_bound_m=_f(res.tip_error_bound), min_clearance_m=_f(res.min_clearance),
        clearance_bound_m=_f(res.clearance_bound), robust=res.robust,
        worst_perturbed_tip_error_m=_f(res.worst_perturbed_tip_error),
        simulations=int(res.simulations), corner_simulations=int(res.corner_simulations),
        wall_time_s=float(res.wall_time_s), load_1min=float(load), check_level=check_level,
    )
    if plan is None:
        return HoldRow(**base, check_status="no_plan", check_tip_error_m=math.nan,
                       check_min_clearance_m=math.nan, check_feasible=False,
                       false_success=bool(res.feasible), tip_shift_m=math.nan,
                       tip_within_bound=False, clearance_shift_m=math.nan,
                       clearance_within_bound=False, check_time_s=0.0)
    t0 = time.perf_counter()
    run = check_sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d,
                                  flip_depths=plan.flip_depths)
    check_s = time.perf_counter() - t0
    path = np.asarray(run.path, dtype=float)
    s = np.asarray(run.s, dtype=float)
    status = str(run.status)
    tip = path[-1]
    tip_err = float(np.hypot(*(tip - target)))
    cmin = _clearance(path, s, obstacles, eps_o)
    ok = status == "completed" and tip_err <= eps_t and cmin >= eps_o
    reported_tip = np.asarray(res.path, dtype=float)[-1] if len(res.path) else None
    shift = math.nan if reported_tip is None else float(np.hypot(*(tip - reported_tip)))
    cshift = (0.0 if (math.isinf(cmin) and math.isinf(res.min_clearance))
              else abs(cmin - float(res.min_clearance)))
    return HoldRow(
        **base, check_status=status, check_tip_error_m=tip_err, check_min_clearance_m=cmin,
        check_feasible=bool(ok), false_success=bool(res.feasible and not ok),
        tip_shift_m=shift, tip_within_bound=_within(shift, float(res.tip_error_bound)),
        clearance_shift_m=cshift,
        clearance_within_bound=(not len(problem.obstacles)
                                or _within(cshift, float(res.clearance_bound))),
        check_time_s=check_s)


def _json_value(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def _from_json(name: str, x):
    kind = {f.name: f.type for f in fields(HoldRow)}[name]
    if x is None and kind == "float":
        return math.nan
    if x in ("inf", "-inf") and kind == "float":
        return float(x)
    return x


def _level_rank(name: str) -> int:
    """Order of a verified level (coarse to fine; names off the ladder last)."""
    try:
        return fidelity.ladder_index(name)
    except (ValueError, TypeError):
        return 99


def summarize(rows: list[HoldRow]) -> list[dict]:
    """Counts and medians per group and verified level (and per group over all levels)."""
    out = []
    for group in sorted({r.group for r in rows}):
        g = [r for r in rows if r.group == group]
        levels = sorted({r.verified_fidelity for r in g}, key=_level_rank)
        for level in (*levels, "all"):
            sel = g if level == "all" else [r for r in g if r.verified_fidelity == level]
            with_plan = [r for r in sel if r.has_plan]
            feas = [r for r in sel if r.feasible]
            out.append(dict(
                group=group, verified_fidelity=level, plans=len(sel),
                called_feasible=len(feas),
                false_success=sum(r.false_success for r in sel),
                robust=sum(r.robust is True for r in sel),
                robust_false_success=sum(r.robust is True and r.false_success for r in sel),
                check_feasible=sum(r.check_feasible for r in sel),
                tip_outside_bound=sum(not r.tip_within_bound for r in with_plan),
                tip_outside_bound_feasible=sum(not r.tip_within_bound for r in feas),
                clearance_outside_bound=sum(not r.clearance_within_bound for r in with_plan),
                median_wall_time_s=median([r.wall_time_s for r in sel]),
                median_simulations=median([r.simulations for r in sel]),
                median_tip_error_mm=median([r.tip_error_m * 1e3 for r in with_plan]),
                median_check_tip_error_mm=median([r.check_tip_error_m * 1e3 for r in with_plan]),
                median_tip_shift_mm=median([r.tip_shift_m * 1e3 for r in with_plan]),
                median_bound_mm=median([r.tip_error_bound_m * 1e3 for r in with_plan]),
            ))
    return out


def write(rows: list[HoldRow], out_dir: pathlib.Path, stem: str, meta: dict) -> None:
    """The CSV of the rows and the JSON of the rows, the summary and ``meta``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [f.name for f in fields(HoldRow)]
    with open(out_dir / f"{stem}.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for r in rows:
            w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in asdict(r).values()])
    doc = dict(meta, rows=[{k: _json_value(v) for k, v in asdict(r).items()} for r in rows],
               summary=[{k: _json_value(v) for k, v in s.items()} for s in summarize(rows)])
    tmp = out_dir / f"{stem}.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out_dir / f"{stem}.json")


def load_rows(path: pathlib.Path) -> list[HoldRow]:
    """Rows of an earlier run's JSON (empty when there is none)."""
    if not path.exists():
        return []
    doc = json.loads(path.read_text(encoding="utf-8"))
    return [HoldRow(**{k: _from_json(k, v) for k, v in r.items()}) for r in doc["rows"]]


def earlier_runs(path: pathlib.Path) -> list[dict]:
    """The invocations recorded in an earlier run's JSON (machine, command, load)."""
    if not path.exists():
        return []
    return list(json.loads(path.read_text(encoding="utf-8")).get("runs", []))


def _key(r: HoldRow) -> tuple:
    return (r.group, r.scene, r.case, r.bevel_request, round(r.target_y_m, 12),
            round(r.target_z_m, 12))


def markdown(rows: list[HoldRow]) -> str:
    """The summary table and the per-plan table (lengths in mm)."""
    lines = ["| group | verified at | plans | called feasible | false SUCCESS | feasible at "
             "check | tip outside bound (all / feasible) | clearance outside bound | median "
             "time [s] | median simulations | median tip error reported / check [mm] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summarize(rows):
        lines.append(
            f"| {s['group']} | {s['verified_fidelity']} | {s['plans']} | "
            f"{s['called_feasible']} | {s['false_success']} | {s['check_feasible']} | "
            f"{s['tip_outside_bound']} / {s['tip_outside_bound_feasible']} | "
            f"{s['clearance_outside_bound']} | {s['median_wall_time_s']:.2f} | "
            f"{s['median_simulations']:.1f} | {s['median_tip_error_mm']:.3f} / "
            f"{s['median_check_tip_error_mm']:.3f} |")
    lines += ["", "| scene | case | bevel (asked → plan) | status | verified at | tip ± bound "
              "[mm] | tip at check [mm] | shift [mm] | clearance ± bound [mm] | clearance at "
              "check [mm] | feasible → at check | time [s] | sims |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    order = sorted(rows, key=lambda r: (r.group != "scene", r.scene, r.case, r.bevel_request))
    for r in order:
        def mm(x: float) -> str:
            return "–" if math.isnan(x) else ("∞" if math.isinf(x) else f"{x * 1e3:.3f}")
        verdict = ("yes" if r.feasible else "no") + " → " + ("yes" if r.check_feasible else "no")
        if r.false_success:
            verdict += " **MISS**"
        flag = "" if r.tip_within_bound else " (out)"
        lines.append(
            f"| {r.scene} | {r.case} | {r.bevel_request} → {r.bevel or '–'} | {r.status} | "
            f"{r.verified_fidelity} | {mm(r.tip_error_m)} ± {mm(r.tip_error_bound_m)} | "
            f"{mm(r.check_tip_error_m)} | {mm(r.tip_shift_m)}{flag} | "
            f"{mm(r.min_clearance_m)} ± {mm(r.clearance_bound_m)} | "
            f"{mm(r.check_min_clearance_m)} | {verdict} | {r.wall_time_s:.2f} | "
            f"{r.simulations} |")
    return "\n".join(lines)


def plot(rows: list[HoldRow], path: pathlib.Path) -> pathlib.Path:
    """Tip shift to the check against the reported bound, and the check's tip error (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r.has_plan]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.6))
    for level in sorted({r.verified_fidelity for r in rows}, key=_level_rank):
        sel = [r for r in rows if r.verified_fidelity == level]
        b = [min(r.tip_error_bound_m, BOUND_CLIP_M) * 1e3 for r in sel]
        ax.scatter(b, [r.tip_shift_m * 1e3 for r in sel], s=18, label=f"verified at {level}")
        bx.scatter([r.tip_error_m * 1e3 for r in sel], [r.check_tip_error_m * 1e3 for r in sel],
                   s=18, label=f"verified at {level}")
    hi = max([r.tip_shift_m * 1e3 for r in rows] + [1.0])
    ax.plot([0, hi], [0, hi], "k--", lw=0.8, label="shift = bound")
    ax.set_xlabel(f"reported tip_error_bound [mm] (above {BOUND_CLIP_M * 1e3:g} mm: drawn at "
                  f"{BOUND_CLIP_M * 1e3:g})")
    ax.set_ylabel("|tip at check - reported tip| [mm]")
    ax.set_title(f"bound against the refined check ({len(rows)} plans)")
    ax.legend(fontsize=8)
    eps = max(r.eps_t_m for r in rows) * 1e3
    bx.axhline(eps, color="r", lw=0.8, label="eps_t")
    bx.plot([0, eps], [0, eps], "k--", lw=0.8)
    bx.set_xlabel("reported tip error [mm]")
    bx.set_ylabel("tip error at the refined check [mm]")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


class _Run:
    """The requests of one invocation, their planners and check simulators (built once)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.check = refined_level() if not args.quick else fidelity.get_level("accurate")
        self.stem = "plans_hold_quick" if args.quick else "plans_hold"
        self.out_dir = pathlib.Path(args.out_dir)
        self.rows = load_rows(self.out_dir / f"{self.stem}.json") if args.resume else []
        self.done = {_key(r) for r in self.rows}
        self.planners: dict[str, ScenePlanner] = {}
        self.checks: dict[str, object] = {}
        this_run = dict(
            machine=machine_info(),
            command=" ".join(["python -m bench.bench_plans_hold", *sys.argv[1:]]),
            cases=args.cases, parts=list(args.parts), load_start=os.getloadavg()[0])
        self.meta = dict(
            plan_fidelity=PLAN_FIDELITY, check_level=self.check.name,
            check_factors=dict(mesh_area=self.check.mesh_area_factor,
                               cut_step=self.check.cut_step_factor,
                               time_step=self.check.time_step_factor),
            seed=args.seed,
            runs=[*(earlier_runs(self.out_dir / f"{self.stem}.json") if args.resume else []),
                  this_run])

    def planner(self, scene) -> ScenePlanner:
        p = self.planners.get(scene.name)
        if p is None:
            t0 = time.perf_counter()
            p = ScenePlanner.from_scene(scene, PLAN_FIDELITY)
            warm = p.warm_up()
            v = p.verification
            if v is not None and v.ladder is not None:
                # every model the verification may climb to, built and run once (the probe
                # insertion), so the first request that climbs is not charged its meshing
                # and factorization
                for i in range(fidelity.ladder_index(v.level) + 1,
                               fidelity.ladder_index(v.max_level) + 1):
                    probe = fidelity.probe_plan(scene)
                    v.ladder.simulator(fidelity.ladder_level(i)).simulate_path(
                        probe.y0, probe.theta, probe.bevel, probe.d)
            _log(f"{scene.name}: planner built, warmed up and its ladder's models built in "
                 f"{time.perf_counter() - t0:.1f} s (warm-up {warm:.1f} s)")
            self.planners[scene.name] = p
        return p

    def check_sim(self, scene):
        sim = self.checks.get(scene.name)
        if sim is None:
            t0 = time.perf_counter()
            sim = fidelity.level_simulator(scene, self.check)
            n = len(getattr(getattr(sim, "mesh", None), "nodes", ()))
            _log(f"{scene.name}: check simulator ({self.check.name}, {n} nodes) built in "
                 f"{time.perf_counter() - t0:.1f} s")
            self.checks[scene.name] = sim
        return sim

    def one(self, group: str, scene, case: str, bevel_request: str, problem) -> None:
        target = np.asarray(problem.target, dtype=float)
        key = (group, scene.name, case, bevel_request, round(float(target[0]), 12),
               round(float(target[1]), 12))
        if key in self.done:
            _log(f"{scene.name} {case} {bevel_request}: kept from the earlier run")
            return
        row = measure(group, scene.name, case, bevel_request, self.planner(scene), problem,
                      self.check_sim(scene), self.check.name)
        self.rows.append(row)
        self.done.add(key)
        write(self.rows, self.out_dir, self.stem, self.meta)
        _log(f"{scene.name} {case} {bevel_request}: {row.status} feasible={row.feasible} at "
             f"{row.verified_fidelity}, tip {row.tip_error_m * 1e3:.3f} ± "
             f"{row.tip_error_bound_m * 1e3:.3f} mm, check {row.check_tip_error_m * 1e3:.3f} mm"
             f" ({row.check_status}), false_success={row.false_success}, plan "
             f"{row.wall_time_s:.1f} s / {row.simulations} sims, check {row.check_time_s:.1f} s")

    def generated(self) -> None:
        base = load_scene(default_scene_path())
        cases = generate_cases(base, self.args.cases, seed=self.args.seed)
        for case in cases[self.args.skip:]:
            self.one("generated", base, case.name, "either", case.problem)

    def scenes(self) -> None:
        paths = sorted(SCENES_DIR.glob("*.yaml"))
        default = default_scene_path().resolve()
        paths.sort(key=lambda p: p.resolve() != default)  # the default scene first
        if self.args.quick:
            paths = paths[:1]
        for path in paths:
            scene = load_scene(path)
            planner = self.planner(scene)
            for bevel in ("left",) if self.args.quick else ("left", "right"):
                self.one("scene", scene, "shipped", bevel, planner.problem(bevel=bevel))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=50,
                    help="generated problems (bench_planner's Part 2 cases, first N)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the generated problems")
    ap.add_argument("--skip", type=int, default=0,
                    help="leave out the first N generated cases (split a run over processes "
                         "with their own --out-dir)")
    ap.add_argument("--parts", nargs="+", choices=("generated", "scenes"),
                    default=["generated", "scenes"], help="what to measure, in this order")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: 2 cases, default scene left bevel, check at accurate")
    ap.add_argument("--resume", action="store_true",
                    help="keep the rows of an earlier run (same output) for the same requests")
    ap.add_argument("--out-dir", default=str(ROOT / "docs" / "planner"))
    ap.add_argument("--markdown", action="store_true",
                    help="print the tables of the rows written so far and exit")
    ap.add_argument("--plot", action="store_true",
                    help="also draw the rows written so far (plans_hold*.png)")
    args = ap.parse_args()
    if args.quick:
        args.cases = min(args.cases, 2)
    run = _Run(args)
    if not args.markdown:
        for part in args.parts:
            getattr(run, part)()
        write(run.rows, run.out_dir, run.stem, run.meta)  # this invocation recorded too
    rows = run.rows if not args.markdown else load_rows(run.out_dir / f"{run.stem}.json")
    print(markdown(rows))
    if args.plot and rows:
        _log(f"wrote {plot(rows, run.out_dir / f'{run.stem}.png')}")


if __name__ == "__main__":
    main()
