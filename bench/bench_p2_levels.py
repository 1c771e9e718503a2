"""P2 (quadratic) against CST elements along the fidelity ladder; why P2's refined check is slow.

Issue 12 asks ``reference`` to be within 0.1 mm of the refined check
(``fidelity.refined_level(1)``). This bench runs one plan of a shipped scene at the levels
``balanced`` / ``accurate`` / ``reference`` / ``refined`` (= ``refined_level(1)``) with the
scene's mesh forced to CST or P2 elements (``with_mesh(scene, element=...)``), and reports the
reported tip (the material channel end ``path[-1]``) and its distance to P2 at ``refined``.

Every (scene, plan, element, level) runs in its own child process (``--one``), so that its
peak memory (``VmHWM``) is its own. A child builds the level's simulator, inserts the plan
twice (``first``: with the factorization and the row store built; ``repeat``: the same plan
again, the store kept) and records:

- whether the compiled run returned None (``_InsertionRun.run_compiled`` wrapped) and why: the
  row store's cap (``NeedleSimulator._ensure_rows`` returned False: ``32 m^2`` bytes for ``m``
  store nodes above ``response_cache_bytes``) or too many passes;
- the largest store the run asked for (``m`` nodes, before the cap check) and the store held;
- ``last_passes``, the wall time of each insertion and of the build, the peak RSS.

Run from the repository root::

    scripts/run_in_env.sh python -m bench.bench_p2_levels --study cause [--caps-mb 256 1024 ...]
    scripts/run_in_env.sh python -m bench.bench_p2_levels --study ladder [--scenes ...] \
        [--plan 0] [--cap-mb 4096]

``--study cause``: P2 at ``refined`` on the probe plan of ``--scenes``'s first scene, once per
cap in ``--caps-mb``. ``--study ladder``: the table above for every scene of ``--scenes``.
Results are appended as JSON lines to ``--out`` (a re-run skips rows already there unless
``--no-cache``). The machine is shared: times are wall-clock, the load is printed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

LEVELS = ("balanced", "accurate", "reference", "refined")
ELEMENTS = ("cst", "p2")
SCENES = ("prostate_biopsy_axial", "prostate_sagittal", "square_three_fixed_sides")


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return -1


def _load() -> str:
    return " ".join(pathlib.Path("/proc/loadavg").read_text().split()[:3])


class _FellBackError(Exception):
    """The compiled run returned None (raised unless ``--full-fallback``)."""


def _timed(fn, log: dict, key: str):
    def wrapped(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            log[key] += time.perf_counter() - t0
    return wrapped


def run_one(scene_name: str, plan_index: int, element: str, level_name: str,
            cap_mb: float, repeats: int, full_fallback: bool = False,
            cleared: bool = False) -> dict:
    """One child: build the level's simulator, insert the plan ``1 + repeats`` times.

    When the compiled run returns None the child stops there (the interpreted loop would
    follow) unless ``full_fallback``; ``cleared``: one more run with the row store emptied.
    """
    from needle_planner.analysis.convergence import representative_plans
    from needle_planner.core import fidelity
    from needle_planner.core import insertion as ins_mod
    from needle_planner.core.plan_corridor import PlanCorridorSimulator
    from needle_planner.core.scene import find_scene, load_scene, with_mesh

    log: dict = {"compiled_none": 0, "cap_refusals": 0, "max_store_asked": 0,
                 "compiled_s": 0.0, "ensure_rows_s": 0.0}
    inner_run = ins_mod._InsertionRun.run_compiled

    def run_compiled(self):
        t0 = time.perf_counter()
        out = inner_run(self)
        log["compiled_s"] += time.perf_counter() - t0
        if out is None:
            log["compiled_none"] += 1
            if not full_fallback:
                raise _FellBackError(time.perf_counter() - t0)
        return out

    ins_mod._InsertionRun.run_compiled = run_compiled
    for name in ("run_quasi_static", "checked_fields"):
        log[name + "_s"] = 0.0
        setattr(ins_mod, name, _timed(getattr(ins_mod, name), log, name + "_s"))

    scene = load_scene(find_scene(scene_name))
    scene = with_mesh(scene, element=element)
    plan = representative_plans(scene)[plan_index] if plan_index else fidelity.probe_plan(scene)
    level = fidelity.refined_level(1) if level_name == "refined" else fidelity.get_level(
        level_name)
    t0 = time.perf_counter()
    sim = fidelity.level_simulator(scene, level)
    if isinstance(sim, PlanCorridorSimulator):
        sim = sim.prepare(plan)  # the plan's own model (reference): its pilot, mesh, factor
    build_s = time.perf_counter() - t0
    sim.response_cache_bytes = int(cap_mb * 2**20)
    inner_rows = sim._ensure_rows

    def ensure_rows(nodes, keep=None):
        nodes_u = np.unique(np.asarray(nodes, dtype=np.int64))
        new = nodes_u[(sim._cslot[nodes_u] < 0) & ~sim.fe_fixed[nodes_u]]
        log["max_store_asked"] = max(log["max_store_asked"], int(sim._cnodes.size + new.size))
        t1 = time.perf_counter()
        ok = inner_rows(nodes, keep)
        log["ensure_rows_s"] += time.perf_counter() - t1
        if not ok:
            log["cap_refusals"] += 1
        return ok

    sim._ensure_rows = ensure_rows
    runs = []
    for k in range(1 + repeats):
        before = dict(log)
        sim.forget_runs()  # a repeat runs from the entry, not resumed at its last frame
        t1 = time.perf_counter()
        try:
            res = sim.simulate(plan)
        except _FellBackError as fell:
            runs.append({"kind": "first" if k == 0 else "repeat", "wall_s": math.nan,
                         "status": "fell back (interpreted loop not run)", "cuts": -1,
                         "tip": [math.nan, math.nan], "passes": int(sim.last_passes),
                         "compiled_none": 1, "cap_refusals": log["cap_refusals"],
                         "to_fallback_s": fell.args[0],
                         "ensure_rows_s": log["ensure_rows_s"],
                         "store_nodes": int(sim._cnodes.size),
                         "rss_mb": _status_kb("VmRSS") / 1024.0})
            break
        wall = time.perf_counter() - t1
        runs.append({
            "kind": "first" if k == 0 else "repeat", "wall_s": wall,
            "status": str(res.status.value), "cuts": int(res.cuts),
            "tip": [float(v) for v in np.asarray(res.path[-1])],
            "passes": int(sim.last_passes),
            "compiled_none": log["compiled_none"] - before["compiled_none"],
            "cap_refusals": log["cap_refusals"] - before["cap_refusals"],
            "compiled_s": log["compiled_s"] - before["compiled_s"],
            "ensure_rows_s": log["ensure_rows_s"] - before["ensure_rows_s"],
            "kernel_s": log["run_quasi_static_s"] - before["run_quasi_static_s"],
            "checked_fields_s": log["checked_fields_s"] - before["checked_fields_s"],
            "store_nodes": int(sim._cnodes.size),
            "store_mb": sim.response_store_bytes() / 2**20,
            "rss_mb": _status_kb("VmRSS") / 1024.0,
        })
        if runs[-1]["compiled_none"] and wall > 60:
            break  # the interpreted loop ran: a repeat would take as long
    if cleared and sim.n_dofs > sim.dense_max_dofs and not runs[0]["compiled_none"]:
        # the factorization kept, the row store emptied (the plan in a new region)
        sim._cslot[:] = -1
        sim._cnodes = np.zeros(0, dtype=np.int64)
        sim.forget_runs()  # the kept states ran on the rows just emptied
        t1 = time.perf_counter()
        res = sim.simulate(plan)
        runs.append({"kind": "cleared", "wall_s": time.perf_counter() - t1,
                     "passes": int(sim.last_passes), "store_nodes": int(sim._cnodes.size),
                     "tip": [float(v) for v in np.asarray(res.path[-1])]})
    return {
        "scene": scene_name, "plan": plan_index, "element": element, "level": level_name,
        "cap_mb": cap_mb, "plan_values": [plan.y0, plan.theta, plan.bevel, plan.depth],
        "nodes": int(sim.mesh.n_nodes), "fe_nodes": int(sim.n_fe_nodes), "dofs": int(sim.n_dofs),
        "dense": bool(sim.n_dofs <= sim.dense_max_dofs),
        "build_s": build_s, "max_store_asked": log["max_store_asked"],
        "peak_rss_mb": _status_kb("VmHWM") / 1024.0, "load": _load(), "runs": runs,
    }


def _key(row: dict) -> tuple:
    return (row["scene"], row["plan"], row["element"], row["level"], float(row["cap_mb"]))


def child(scene: str, plan: int, element: str, level: str, cap_mb: float, repeats: int,
          timeout: float, extra: tuple[str, ...] = ()) -> dict:
    """Run :func:`run_one` in a new process (the worktree's code, this interpreter)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    cmd = [sys.executable, "-m", "bench.bench_p2_levels", "--one", scene, str(plan), element,
           level, str(cap_mb), "--repeats", str(repeats), *extra]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"scene": scene, "plan": plan, "element": element, "level": level,
                "cap_mb": cap_mb, "error": f"timeout after {timeout:.0f} s", "load": _load()}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("{"):
            row = json.loads(line)
            row["process_s"] = time.perf_counter() - t0
            return row
    return {"scene": scene, "plan": plan, "element": element, "level": level,
            "cap_mb": cap_mb, "error": proc.stderr[-2000:], "load": _load()}


def _read(out: pathlib.Path) -> dict:
    rows = {}
    if out.exists():
        for line in out.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                if "error" not in row:
                    rows[_key(row)] = row
    return rows


def _mm(a, b) -> float:
    return 1e3 * float(np.hypot(*(np.asarray(a, float) - np.asarray(b, float))))


def _split(run: dict) -> str:
    if "kernel_s" not in run:
        return f" ({run['ensure_rows_s']:.1f} + ?)"
    return (f" ({run['ensure_rows_s']:.1f} + {run['kernel_s']:.1f} + "
            f"{run['checked_fields_s']:.1f})")


def print_cause(rows: list[dict]) -> None:
    print("\n| cap MB | FE nodes | store asked (m) | 32 m^2 MB | fell back | passes | "
          "first s (rows + kernel + checked fields) | repeat s | store nodes | store MB | "
          "peak RSS MB | load |")
    print("|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['cap_mb']:.0f} | error: {r['error'][:60]} |")
            continue
        f = r["runs"][0]
        rep = [x for x in r["runs"][1:] if x.get("kind") == "repeat"]
        m = r["max_store_asked"]
        if f["compiled_none"]:
            print(f"| {r['cap_mb']:.0f} | {r['fe_nodes']} | {m} | {32 * m * m / 2**20:.0f} | "
                  f"yes, after {f['to_fallback_s']:.1f} s (row store {f['store_nodes']} nodes) "
                  f"| {f['passes']} | – | – | – | – | {r['peak_rss_mb']:.0f} | {r['load']} |")
            continue
        print(f"| {r['cap_mb']:.0f} | {r['fe_nodes']} | {m} | {32 * m * m / 2**20:.0f} | "
              f"{'yes' if f['compiled_none'] else 'no'} | {f['passes']} | {f['wall_s']:.1f}"
              f"{_split(f)} | "
              f"{', '.join(format(x['wall_s'], '.1f') + _split(x) for x in rep)} | "
              f"{f['store_nodes']} → {r['runs'][-1]['store_nodes']} | "
              f"{rep[-1]['store_mb'] if rep else f['store_mb']:.0f} | {r['peak_rss_mb']:.0f} | "
              f"{r['load']} |")


def print_ladder(rows: dict, scene: str, plan: int, cap_mb: float) -> None:
    ref = rows.get((scene, plan, "p2", "refined", float(cap_mb)))
    ref_tip = ref["runs"][0]["tip"] if ref and "error" not in ref else None
    print(f"\n{scene}, plan {plan}, cap {cap_mb:.0f} MB; distances to P2 refined (mm)")
    print("| element | level | FE nodes | status | cuts | tip y, z (mm) | to P2 refined | "
          "to next finer | first s | repeat / cleared s | fell back | passes | peak RSS MB |")
    print("|---|---|---:|---|---:|---|---:|---:|---:|---:|---|---:|---:|")
    for element in ELEMENTS:
        for i, level in enumerate(LEVELS):
            r = rows.get((scene, plan, element, level, float(cap_mb)))
            if r is None or "error" in r:
                why = r["error"][:40] if r else "not run"
                print(f"| {element} | {level} | – | {why} |")
                continue
            f = r["runs"][0]
            tip = f["tip"]
            d = f"{_mm(tip, ref_tip):.3f}" if ref_tip else "–"
            d = "–" if d == "nan" else d
            nxt = rows.get((scene, plan, element, LEVELS[i + 1], float(cap_mb))) if i < 3 else None
            dn = f"{_mm(tip, nxt['runs'][0]['tip']):.3f}" if nxt else "–"
            dn = "–" if dn == "nan" else dn
            rep = ", ".join(f"{x['wall_s']:.2f}" for x in r["runs"][1:]
                            if x.get("kind") == "repeat")
            cl = [x["wall_s"] for x in r["runs"] if x.get("kind") == "cleared"]
            rep += f" / {cl[0]:.2f}" if cl else ""
            print(f"| {element} | {level} | {r['fe_nodes']} | {f['status']} | {f['cuts']} | "
                  f"{1e3 * tip[0]:.3f}, {1e3 * tip[1]:.3f} | {d} | {dn} | {f['wall_s']:.2f} | "
                  f"{rep} | {'yes' if f['compiled_none'] else 'no'} | {f['passes']} | "
                  f"{r['peak_rss_mb']:.0f} |")
        # observed order of the element's last three levels
        t = [rows.get((scene, plan, element, lv, float(cap_mb))) for lv in LEVELS]
        if all(x and "error" not in x for x in t):
            tips = [np.asarray(x["runs"][0]["tip"]) for x in t]
            e = [_mm(tips[k], tips[k + 1]) for k in range(3)]
            ps = [np.log2(e[k] / e[k + 1]) if e[k + 1] > 0 else float("inf") for k in range(2)]
            print(f"{element}: successive changes {', '.join(f'{v:.3f}' for v in e)} mm; "
                  f"observed orders {', '.join(f'{v:.2f}' for v in ps)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--one", nargs=5, metavar=("SCENE", "PLAN", "ELEMENT", "LEVEL", "CAP_MB"))
    ap.add_argument("--study", choices=("cause", "ladder"), default="ladder")
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--plan", type=int, default=0,
                    help="index in convergence.representative_plans (0: the probe plan)")
    ap.add_argument("--elements", nargs="+", default=list(ELEMENTS))
    ap.add_argument("--levels", nargs="+", default=list(LEVELS))
    ap.add_argument("--caps-mb", nargs="+", type=float, default=[256, 1024, 2048, 4096])
    ap.add_argument("--cap-mb", type=float, default=4096)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=900)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("/tmp/bench_p2_levels.jsonl"))
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--full-fallback", action="store_true",
                    help="when the compiled run falls back, run the interpreted loop (slow)")
    ap.add_argument("--cleared", action="store_true",
                    help="one more run with the row store emptied (factorization kept)")
    args = ap.parse_args()
    if args.one:
        scene, plan, element, level, cap = args.one
        print(json.dumps(run_one(scene, int(plan), element, level, float(cap), args.repeats,
                                 args.full_fallback, args.cleared)))
        return
    done = {} if args.no_cache else _read(args.out)
    todo = []
    if args.study == "cause":
        todo = [(args.scenes[0], 0, "p2", "refined", c) for c in args.caps_mb]
    else:
        todo = [(s, args.plan, e, lv, args.cap_mb) for s in args.scenes for e in args.elements
                for lv in args.levels]
    rows = []
    for scene, plan, element, level, cap in todo:
        key = (scene, plan, element, level, float(cap))
        if key in done:
            rows.append(done[key])
            continue
        print(f"[{time.strftime('%H:%M:%S')}] {scene} plan {plan} {element} {level} "
              f"cap {cap:.0f} MB (load {_load()})", flush=True)
        extra = (("--full-fallback",) if args.full_fallback else ()) + (
            ("--cleared",) if args.cleared else ())
        row = child(scene, plan, element, level, cap, args.repeats, args.timeout, extra)
        with args.out.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        rows.append(row)
        done[key] = row
        if "error" in row:
            print("  error:", row["error"][-400:], flush=True)
        else:
            print("  " + ", ".join(f"{x['wall_s']:.2f} s" for x in row["runs"])
                  + f", fell back {row['runs'][0]['compiled_none']}"
                  f", asked {row['max_store_asked']}"
                  f", peak {row['peak_rss_mb']:.0f} MB", flush=True)
    if args.study == "cause":
        print_cause(rows)
    else:
        for scene in args.scenes:
            print_ladder(done, scene, args.plan, args.cap_mb)


if __name__ == "__main__":
    main()
