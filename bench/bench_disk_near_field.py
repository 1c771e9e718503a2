"""Does the tissue next to the needle deform the same on finer meshes? (issue 12, measurement).

Run from the repository root::

    scripts/run_in_env.sh python -m bench.bench_disk_near_field [--finest 3.125e-9]

A 20 mm x 20 mm block of homogeneous tissue (``nu`` = 0.45, plane strain, thickness 0.01 m,
three sides fixed, P2 elements), meshed uniformly at element areas from 8e-7 m^2 down to
``--finest`` (each a quarter of the one before). At its centre, the cut force (0.3 N, the
shipped scenes' ``needle.cut_force``) along +z, spread over the contact disk (radius 0.6 mm)
two ways:

- ``4x12``: the shipped rule (:mod:`needle_planner.core.contact_disk`, 4 rings x 12 angles,
  each sample a point load on its element), what every model used until session 9;
- ``model``: the simulator's rule, refined with the mesh
  (:func:`~needle_planner.core.contact_disk.disk_rule_for_mesh`; 4 x 12 down to ``h`` = 0.3 mm);
- ``fine``: the same midpoint rule with ``--rings`` x ``--angles`` (default 16 x 32).

Printed per mesh and rule: the smallest ``det(I + grad u)`` over the elements (exact on each
curved P2 element, :func:`needle_planner.core.elements.quadratic_min_on_triangle`: the
quantity the inversion check reads) for E = 10, 20 and 62 kPa (the shipped bladder, fat and
prostate; the field is linear in 1 / E), where it is, and the largest ``|grad u|`` at 10 kPa.
A uniform load over the disk has a bounded, continuous ``grad u``, so these converge; a load
made of point loads has ``|grad u| ~ 1 / r`` at each, so once the elements resolve the
samples' spacing they grow without limit.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from needle_planner.core import elements as el
from needle_planner.core.contact_disk import DISK_OFFSETS, DISK_WEIGHTS, uniform_disk_rule
from needle_planner.core.fem import quadratic_mins_on_triangles
from needle_planner.core.insertion import NeedleSimulator
from needle_planner.core.scene import scene_from_dict

HALF = 0.01  # [m]
CUT_FORCE = 0.3  # [N]
RADIUS = 6.0e-4  # [m]
MODULI = (10.0e3, 20.0e3, 62.0e3)  # [Pa]


def block(area: float, half: float = HALF) -> NeedleSimulator:
    """The block's simulator (E = 10 kPa, ``2 half`` [m] square) meshed at ``area`` [m^2]."""
    scene = scene_from_dict({
        "name": "near_field_block",
        "tissue": {"boundary": [[-half, 0.0], [half, 0.0], [half, 2 * half], [-half, 2 * half]],
                   "material": {"youngs_modulus": MODULI[0], "poisson_ratio": 0.45,
                                "density": 1000.0},
                   "fixed_edges": [1, 2, 3], "plane": "strain", "thickness": 0.01},
        "mesh": {"kind": "triangle", "max_element_area": area, "min_angle": 28.0,
                 "element": "p2", "max_nodes": 2_000_000},
        "needle": {"cut_force": CUT_FORCE, "contact_radius": RADIUS},
        "insertion": {"z0": -0.001, "y_min": -half / 2, "y_max": half / 2, "theta_min": -0.5,
                      "theta_max": 0.5, "d_max": half},
    }, source="bench_disk_near_field")
    return NeedleSimulator.from_scene(scene)


def near_field(sim: NeedleSimulator, offsets: np.ndarray,
               weights: np.ndarray) -> tuple[list[float], float, float]:
    """``(min det per modulus, its distance from the load [m], max |grad u| at 10 kPa)``.

    The cut force along +z at the block's centre, spread by the rule ``(offsets, weights)``.
    """
    centre = np.array([0.0, float(sim.mesh.nodes[:, 1].max()) / 2])
    f = np.zeros(sim.n_dofs)
    for off, w in zip(offsets, weights):
        idx, wi = sim._embed(centre + RADIUS * off, spread=False)
        np.add.at(f, 2 * idx + 1, CUT_FORCE * w * wi)
    u = sim.model.solve_static(f)
    grad = sim.model.deformation_gradient_at(u, el.P2_NODE_BARY) - np.eye(2)
    mins = []
    for E in MODULI:
        det = np.linalg.det(np.eye(2) + grad * (MODULI[0] / E))
        mins.append(quadratic_mins_on_triangles(np.ascontiguousarray(det)))
    worst = int(np.argmin(mins[0]))
    at = sim.fe_nodes[sim.fe_elements[worst, :3]].mean(axis=0)
    return [float(m.min()) for m in mins], float(np.hypot(*(at - centre))), float(
        np.abs(grad).max())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--finest", type=float, default=1.25e-8,
                    help="finest element area [m^2] (default 1.25e-8; 3.125e-9 takes minutes)")
    ap.add_argument("--rings", type=int, default=16)
    ap.add_argument("--angles", type=int, default=32)
    args = ap.parse_args(argv)
    fine = uniform_disk_rule(args.rings, args.angles)
    print("area m^2   h mm   nodes  rule       min det at 10 / 20 / 62 kPa   at [mm]  "
          "max|grad u|  time s")
    area = 8.0e-7
    while area >= args.finest * (1 - 1e-9):
        t0 = time.perf_counter()
        sim = block(area)
        rules = {"4x12": (DISK_OFFSETS, DISK_WEIGHTS),
                 f"model {len(sim.disk_weights)}": (sim.disk_offsets, sim.disk_weights),
                 "fine": fine}
        for name, (offsets, weights) in rules.items():
            mins, dist, gmax = near_field(sim, offsets, weights)
            print(f"{area:8.3g} {np.sqrt(2 * area) * 1e3:6.3f} {sim.n_fe_nodes:7d}  {name:8s}"
                  f"  {mins[0]:7.3f} / {mins[1]:6.3f} / {mins[2]:6.3f}      {dist * 1e3:6.3f}"
                  f"  {gmax:10.3f}  {time.perf_counter() - t0:6.1f}", flush=True)
        area /= 4.0


if __name__ == "__main__":
    main()
