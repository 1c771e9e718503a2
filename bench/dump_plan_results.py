"""Dump every returned number of a fixed list of planning requests, for a bit-identity check.

Run from the repository root, before and after a change that must not change any result::

    scripts/run_in_env.sh python -m bench.dump_plan_results OUT_DIR [GROUP ...]
    diff -r OUT_BEFORE OUT_AFTER

Each request is planned with ``ScenePlanner.from_scene(scene, "balanced")`` (the planner
node's default) after the ladder's run cache is emptied; one process per group, the requests
of a group in order (the simulators' caches carry over, as in a service). Written per request:
``needle-planner plan --json``'s dictionary without the wall time, and the whole
:class:`PlanResult` (per-bevel paths and error estimates included) with every float as
``float.hex`` (exact).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from needle_planner.cli.plan_cmd import result_to_dict
from needle_planner.core.planning import ScenePlanner
from needle_planner.core.scene import load_scene, resolve_scene_path

#: group -> (scene, [(name, request overrides, method)])
GROUPS = {
    "axial": ("prostate_biopsy_axial", [
        ("default", {}, None), ("default_again", {}, None), ("left", {"bevel": "left"}, None),
        ("right", {"bevel": "right"}, None), ("paper", {}, "paper")]),
    "flips": ("prostate_biopsy_axial", [("flips1", {"max_bevel_flips": 1}, None)]),
    "sagittal": ("prostate_sagittal", [("default", {}, None),
                                       ("right", {"bevel": "right"}, None)]),
    "square": ("square_three_fixed_sides", [("default", {}, None), ("paper", {}, "paper")]),
}


def exact(x):
    """``x`` as JSON with every float as its exact hex form."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: exact(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, dict):
        return {str(k): exact(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [exact(v) for v in x]
    if isinstance(x, np.ndarray):
        return exact(x.tolist())
    if isinstance(x, (float, np.floating)):
        return float(x).hex()
    if isinstance(x, np.integer):
        return int(x)
    if hasattr(x, "name") and hasattr(x, "value"):  # an enum
        return x.name
    return x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir")
    ap.add_argument("groups", nargs="*", help=f"groups (default: all): {', '.join(GROUPS)}")
    args = ap.parse_args()
    unknown = sorted(set(args.groups) - set(GROUPS))
    if unknown:
        ap.error(f"unknown group(s) {unknown}; choose from {list(GROUPS)}")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for group in args.groups or list(GROUPS):
        scene_name, requests = GROUPS[group]
        scene = load_scene(resolve_scene_path(scene_name))
        planner = ScenePlanner.from_scene(scene, "balanced")
        ladder = planner.verification.ladder
        for name, overrides, method in requests:
            ladder.forget_runs()
            res = planner.plan(planner.problem(**overrides), method=method)
            cli = result_to_dict(res, "balanced")
            cli.pop("wall_time_s")
            full = exact(dataclasses.replace(res, wall_time_s=0.0))
            (out / f"{group}_{name}.json").write_text(
                json.dumps({"cli": cli, "full": full}, indent=1, sort_keys=True))
            print(f"{group} {name}: {res.status.name}, {res.simulations} + "
                  f"{res.corner_simulations} simulations, {res.wall_time_s:.2f} s", flush=True)


if __name__ == "__main__":
    main()
