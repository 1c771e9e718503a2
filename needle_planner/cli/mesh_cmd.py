"""``needle-planner mesh``: mesh a scene, print the mesh report, optionally draw it."""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Any

from needle_planner.cli import options
from needle_planner.core import render
from needle_planner.core.mesh import build_mesh, estimate_node_count, mesh_report
from needle_planner.core.scene import Scene, load_scene, resolve_scene_path


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``mesh`` sub-command."""
    p = subparsers.add_parser(
        "mesh",
        help="mesh a scene and report nodes, elements, angles and areas",
        description="Mesh the scene's tissue slice and print the mesh report (nodes, "
        "elements, smallest and largest angle and element, fixed nodes, elements per tissue "
        "type). --png draws the mesh coloured by tissue type with obstacles (red), target "
        "(blue cross), fixed edges and insertion limits.",
    )
    p.add_argument("scene", help="scene YAML file (or the name of a shipped scene)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--png", metavar="FILE", help="draw the meshed scene into FILE")
    return p


def _text(scene: Scene, path: pathlib.Path, report: dict[str, Any], estimate: int) -> str:
    spec = scene.mesh
    if spec.kind == "regular":
        how = f"regular right triangles, spacing {spec.spacing:g} m ({spec.diagonal} diagonals)"
    else:
        how = (f"constrained Delaunay (Triangle), max element area {spec.max_element_area:g} "
               f"m^2, min angle {spec.min_angle:g} deg")
        if spec.needle_corridor_area is not None:
            how += f", needle corridor {spec.needle_corridor_area:g} m^2"
        if spec.refine:
            how += f", {len(spec.refine)} refinement zone(s)"
    lines = [
        f"scene      {scene.name}  ({path})",
        f"mesh       {how}",
        f"nodes      {report['nodes']}  (estimated up front: {estimate})",
        f"elements   {report['elements']}",
        f"angles     {report['min_angle_deg']:.2f} .. {report['max_angle_deg']:.2f} deg",
        f"areas      {report['min_area']:.3e} .. {report['max_area']:.3e} m^2  "
        f"(total {report['total_area']:.6e} m^2)",
        f"fixed      {report['fixed_nodes']} nodes, {report['fixed_boundary_edges']} of "
        f"{report['boundary_edges']} boundary edges, {report['rigid_elements']} rigid elements",
        "regions    " + ", ".join(f"{k} {v}" for k, v in report["regions"].items()),
        f"inverted   {report['inverted_elements']}",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Mesh the scene and print the report; returns 0."""
    options.output_file(args.png, "--png", (".png",))
    path = resolve_scene_path(args.scene)
    scene = load_scene(path)
    estimate = estimate_node_count(scene)
    mesh = build_mesh(scene)
    report = mesh_report(mesh).to_dict()
    png = None
    if args.png:
        fig, ax = render.new_figure(width=9.0, height=6.5)
        render.draw_scene(ax, scene, mesh=mesh)
        ax.set_title(f"{scene.name}: {report['nodes']} nodes, {report['elements']} elements, "
                     f"min angle {report['min_angle_deg']:.1f} deg")
        png = str(render.save_figure(fig, args.png))
    if args.json:
        out = {"scene": scene.name, "path": str(path), "kind": scene.mesh.kind,
               "estimated_nodes": estimate, **report}
        if png:
            out["png"] = png
        print(json.dumps(out, indent=2))
    else:
        print(_text(scene, path, report, estimate))
        if png:
            print(f"picture    {png}")
    return 0
