"""Benchmark of the element choice (issue 17): CST against P2 at every fidelity level.

For a scene (default ``prostate_biopsy_axial``) at its own Poisson ratios and at a copy with
every deformable material at nu = 0.4999, for each fidelity level (fast / balanced / accurate
/ reference, ``core/fidelity.py``) and each element (``mesh.element: cst | p2``), the
quasi-static simulator of the level is built and the default plan (middle of the insertion
limits, left bevel, full depth) inserted: free DOFs, build [s] (mesh, model, factorization),
first insertion [s] (cold: the response columns it needs are computed), the median of the
repeated insertions (warm, columns cached), frames/s, the material-frame tip and its
deflection from the rigid arc (the kinematic model's tip at the same level).

Accuracy is measured against a **check beyond the finest level**: P2 on the reference mesh
with its areas / 2 and its cut and time steps / 2 (``--check-area``, ``--check-step``: factors
of ``reference``'s), one cold insertion per Poisson ratio; each row's ``err_check_mm`` is its
material tip's distance to that check's. No level is taken as truth. (``refined_level(1)``,
areas / 4, is the natural check, but P2 there stops at 2 mm depth on
``prostate_biopsy_axial``: "an element would invert"; CST on that mesh completes.)
``--cst-check`` adds CST at the same discretization (a second, independent check row).

Run from the repository root::

    scripts/run_in_env.sh python -m bench.bench_elements --csv docs/tradeoff/elements.csv

``--quick`` runs fast and balanced only, one repeat, no check. Progress goes to stderr, the
table to stdout.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from bench.bench_insertion import FEM_LEVELS, cold_and_warm, cpu_model, default_plan, load_average
from needle_planner.core.elements import LOCKING_POISSON_RATIO, element_for
from needle_planner.core.fidelity import FidelityLevel, get_level, scene_at_level
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.scene import find_scene, load_scene

ELEMENTS = ("cst", "p2")
#: the check's name in the table and the CSV
CHECK = "check"

CSV_FIELDS = ("scene", "nu", "element", "level", "elements", "dofs", "build_s", "first_s",
              "cold_s", "warm_s", "repeats", "frames", "frames_per_s", "status", "tip_y_m",
              "tip_z_m", "deflection_mm", "err_check_mm", "rule_element")


def with_poisson(scene, nu: float):
    """The scene with every deformable material's Poisson ratio set to ``nu`` (rigid kept)."""
    tissue = scene.tissue

    def mat(m):
        return m if m.rigid else dataclasses.replace(m, poisson_ratio=float(nu))

    regions = tuple(dataclasses.replace(r, material=mat(r.material)) for r in tissue.regions)
    return dataclasses.replace(scene, tissue=dataclasses.replace(
        tissue, material=mat(tissue.material), regions=regions))


def with_element(scene, element: str):
    """The scene with ``mesh.element`` set to ``element`` (``cst``, ``p2`` or ``auto``)."""
    return dataclasses.replace(scene, mesh=dataclasses.replace(scene.mesh, element=element))


def deformable_ratios(scene) -> list[float]:
    """Poisson ratios of the scene's deformable materials (base tissue and regions)."""
    t = scene.tissue
    return [m.poisson_ratio for m in (t.material, *(r.material for r in t.regions))
            if not m.rigid]


def check_level(area: float, step: float) -> FidelityLevel:
    """The check: ``reference`` with its mesh areas x ``area`` and cut/time steps x ``step``."""
    ref = get_level("reference")
    return FidelityLevel(CHECK, f"reference with mesh areas x {area:g}, cut and time steps x "
                         f"{step:g}", mesh_area_factor=ref.mesh_area_factor * area,
                         cut_step_factor=ref.cut_step_factor * step,
                         time_step_factor=ref.time_step_factor * step)


def measure(scene, level, repeats: int, budget_s: float | None) -> dict:
    """One row: the level's quasi-static simulator, its cold and warm default insertion.

    ``level`` is a level name or a :class:`~needle_planner.core.fidelity.FidelityLevel`;
    ``repeats`` 0 measures the cold insertion only.
    """
    sc = scene_at_level(scene, level)
    plan = default_plan(sc)
    kin_tip = KinematicSimulator.from_scene(sc).simulate(plan).tip_material
    if repeats > 0:
        r = cold_and_warm(sc, plan, repeats, budget_s=budget_s)
    else:
        t = time.perf_counter()
        sim = NeedleSimulator.from_scene(sc, integrator="quasi_static")
        build = time.perf_counter() - t
        t = time.perf_counter()
        res = sim.simulate(plan)
        r = dict(elements=sim.mesh.n_elements, dofs=int(sim.model.free_dofs.size),
                 build=build, cold=time.perf_counter() - t, warm=float("nan"), repeats=0,
                 result=res)
    res = r["result"]
    return dict(elements=r["elements"], dofs=r["dofs"], build_s=r["build"],
                first_s=r["cold"], cold_s=r["build"] + r["cold"], warm_s=r["warm"],
                repeats=r["repeats"], frames=res.steps,
                frames_per_s=res.steps / r["warm"] if r["repeats"] else float("nan"),
                status=str(res.status), tip=np.asarray(res.tip_material, dtype=float),
                deflection_mm=1e3 * float(np.hypot(*(res.tip_material - kin_tip))))


def print_table(rows: list[dict]) -> None:
    """The rows as a fixed-width table on stdout."""
    print(f"{'nu':>7} {'elem':<5}{'level':<12}{'elements':>9}{'DOFs':>8}{'build s':>9}"
          f"{'first s':>9}{'warm ms':>10}{'runs':>5}{'frames/s':>10}{'defl mm':>9}"
          f"{'err@chk mm':>11}  status")
    for r in rows:
        err = r.get("err_check_mm", float("nan"))
        print(f"{r['nu']:>7.4f} {r['element']:<5}{r['level']:<12}{r['elements']:>9d}"
              f"{r['dofs']:>8d}{r['build_s']:>9.2f}{r['first_s']:>9.2f}"
              f"{1e3 * r['warm_s']:>10.1f}{r['repeats']:>5d}{r['frames_per_s']:>10.0f}"
              f"{r['deflection_mm']:>9.3f}{err:>11.3f}  {r['status']}")


def write_csv(path: Path, rows: list[dict]) -> None:
    """The rows as CSV (tip in metres, errors and deflections in millimetres)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            out = {k: r.get(k, "") for k in CSV_FIELDS}
            out["tip_y_m"], out["tip_z_m"] = (f"{x:.9f}" for x in r["tip"])
            for k in ("build_s", "first_s", "cold_s", "warm_s", "frames_per_s",
                      "deflection_mm", "err_check_mm"):
                if isinstance(out[k], float):
                    out[k] = f"{out[k]:.6g}"
            w.writerow(out)


def main() -> int:
    """Run the element benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="prostate_biopsy_axial",
                        help="shipped scene name or YAML path")
    parser.add_argument("--nus", type=float, nargs="*", default=None,
                        help="Poisson ratio given to every deformable material, one run each "
                             "(default: the scene's largest, and 0.4999)")
    parser.add_argument("--levels", nargs="*", default=list(FEM_LEVELS), choices=FEM_LEVELS)
    parser.add_argument("--elements", nargs="*", default=list(ELEMENTS), choices=ELEMENTS)
    parser.add_argument("--repeats", type=int, default=5, help="warm insertions per row")
    parser.add_argument("--budget", type=float, default=60.0,
                        help="stop a row's warm repeats once they took this long [s]")
    parser.add_argument("--no-check", action="store_true",
                        help="skip the refined P2 check")
    parser.add_argument("--check-area", type=float, default=0.5,
                        help="the check's mesh areas as a fraction of reference's")
    parser.add_argument("--check-step", type=float, default=0.5,
                        help="the check's cut and time steps as a fraction of reference's")
    parser.add_argument("--cst-check", action="store_true",
                        help="also run CST at the check's discretization")
    parser.add_argument("--quick", action="store_true",
                        help="fast and balanced, one repeat, no check")
    parser.add_argument("--csv", type=Path, default=None, help="write the rows here")
    args = parser.parse_args()
    if args.quick:
        args.levels = [lv for lv in args.levels if lv in ("fast", "balanced")]
        args.repeats = 1
        args.no_check = True

    path = Path(args.scene)
    base = load_scene(path if path.suffix in (".yaml", ".yml") else find_scene(args.scene))
    own = deformable_ratios(base)
    nus = args.nus if args.nus is not None else [max(own), 0.4999]
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"scene: {base.name} (deformable nu {own}), default plan {default_plan(base)}")
    print(f"start {time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC, load average "
          f"{load_average()}")
    # compile the kernels once (not timed)
    NeedleSimulator.from_scene(scene_at_level(base, "fast")).warm_up()

    check = check_level(args.check_area, args.check_step)
    rows: list[dict] = []
    for nu in nus:
        scene_nu = with_poisson(base, nu)
        rule = element_for("auto", deformable_ratios(scene_nu))
        runs = [(element, level) for element in args.elements for level in args.levels]
        if not args.no_check:
            runs.append(("p2", check))
            if args.cst_check:
                runs.append(("cst", check))
        first = len(rows)
        for element, level in runs:
            name = level if isinstance(level, str) else CHECK
            print(f"[{time.strftime('%H:%M:%S', time.gmtime())}] nu {nu} {element} {name} "
                  f"(load {load_average()})", file=sys.stderr, flush=True)
            row = measure(with_element(scene_nu, element), level,
                          args.repeats if name != CHECK else 0, args.budget)
            rows.append(dict(scene=base.name, nu=nu, element=element, level=name,
                             rule_element=rule, **row))
            print(f"    {row['cold_s']:.1f} s cold, {1e3 * row['warm_s']:.1f} ms warm, "
                  f"deflection {row['deflection_mm']:.3f} mm", file=sys.stderr, flush=True)
            if name == CHECK and element == "p2":
                ok = row["status"] == "completed"
                for r in rows[first:]:
                    r["err_check_mm"] = (1e3 * float(np.hypot(*(r["tip"] - row["tip"])))
                                         if ok else float("nan"))
            elif name == CHECK:  # the CST check: its distance to the P2 check
                p2_check = [r for r in rows[first:-1] if r["level"] == CHECK]
                if p2_check and p2_check[0]["status"] == "completed":
                    rows[-1]["err_check_mm"] = 1e3 * float(
                        np.hypot(*(row["tip"] - p2_check[0]["tip"])))
            if args.csv:  # after every row: a long run interrupted keeps what it measured
                write_csv(args.csv, rows)
    print(f"\nrule: mesh.element auto -> P2 when any deformable nu >= {LOCKING_POISSON_RATIO}; "
          f"check = P2 at {check.description}")
    print_table(rows)
    print(f"end {time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} UTC, load average "
          f"{load_average()}")
    if args.csv:
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
