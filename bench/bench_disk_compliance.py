"""Does the needle's tip compliance converge with the mesh? (issue 12, measurement).

Run from the repository root::

    .venv/bin/python -m bench.bench_disk_compliance [--element cst|p2] [--halvings 4]

The tissue of ``prostate_biopsy_axial`` at the ``reference`` level, a graded disk zone of
radius ``--zone-radius`` around the probe plan's channel end at ``reference`` (the point
below), at the reference corridor area ``/ 4^k``, ``k = 0 .. --halvings`` (``k = 0``: the
reference mesh). At that point, a unit force along the channel's end tangent ``t``:

- ``shipped``: spread as the simulator spreads every needle force (:mod:`.contact_disk`, a
  4 x 12 ring rule of a uniform load; until session 7 it was a 7-point rule, the centre with
  weight 1/4 and six points at ``sqrt(2/3) a`` with 1/8 each, whose compliance grew without
  limit: ``docs/convergence_terms.md``, table M0), each sample a point load on its element;
  reported are the disk-averaged compliance ``t . C t``
  (``NeedleSimulator.point_compliance``) and the displacement along ``t`` of the centre point
  itself (what places the tip: the channel end moves with the field interpolated there);
- ``fine``: the same force as a uniform load on the disk, the same midpoint rule with
  ``--rings`` equal-area rings x ``--angles`` angles (default 16 x 32); the same two numbers,
  the average over that rule.

In 2D the displacement under a point load grows like ``ln(1 / r)`` (Kelvin's solution), so a
load made of a few point loads has a tip compliance that keeps growing as the mesh resolves
them; a uniform load over the disk has a finite one. Compliances are printed in mm/N (per
the scene's thickness); times are wall-clock (the machine is shared).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import shapely

from needle_planner.core import fidelity
from needle_planner.core.contact_disk import uniform_disk_rule
from needle_planner.core.mesh import build_mesh
from needle_planner.core.scene import find_scene, load_scene, with_mesh, with_needle

#: channel end [m] and its unit tangent of the axial probe plan at ``reference`` (frictionless
#: run, 618 cuts; `bench_convergence_terms --study mesh`)
POINT = np.array([0.03336363966576034, 0.06662690321777165])
TANGENT = np.array([0.7966606387356778, 0.6044268580144844])


def _at(sim, field: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The nodal field ``(2N,)`` interpolated at ``point`` (the channel's embedding)."""
    idx, w = sim._embed(np.asarray(point, float), spread=False)
    return np.array([field[2 * idx] @ w, field[2 * idx + 1] @ w])


def compliances(sim, radius: float, offsets: np.ndarray,
                weights: np.ndarray) -> tuple[float, float, float, float]:
    """``(shipped disk, shipped centre, fine disk, fine centre)`` compliances [m/N]."""
    t = TANGENT
    c_ship = float(t @ sim.point_compliance(POINT) @ t)
    du, _ = sim._responses(*sim._embed(POINT, spread=True))
    u_ship = float(_at(sim, du @ t, POINT) @ t)
    idx, w = [], []
    for p, wq in zip(offsets, weights):
        i, ww = sim._embed(POINT + radius * p, spread=False)
        idx.append(i)
        w.append(ww * wq)
    dus, _ = sim._responses(np.concatenate(idx), np.concatenate(w))
    field = dus @ t
    us = float(_at(sim, field, POINT) @ t)
    cs = float(sum(wq * (_at(sim, field, POINT + radius * p) @ t)
                   for p, wq in zip(offsets, weights)))
    return c_ship, u_ship, cs, us


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--element", choices=("cst", "p2"), default="cst")
    p.add_argument("--halvings", type=int, default=4)
    p.add_argument("--zone-radius", type=float, default=2.5e-3,
                   help="radius [m] of the refined zone around the point")
    p.add_argument("--rings", type=int, default=16)
    p.add_argument("--angles", type=int, default=32)
    args = p.parse_args(argv)
    scene = load_scene(find_scene("prostate_biopsy_axial"))
    ref = fidelity.scene_at_level(scene, "reference")
    model = with_mesh(with_needle(ref, slip_force=0.0, kinetic_friction=0.0),
                      element=args.element)
    radius = model.needle.contact_radius
    offsets, weights = uniform_disk_rule(args.rings, args.angles)
    area0 = ref.mesh.needle_corridor_area or ref.mesh.max_element_area
    zone = shapely.Point(*POINT).buffer(args.zone_radius)
    print(f"element {args.element}, a = {1e3 * radius:.2f} mm, fine rule "
          f"{args.rings} x {args.angles}; compliances along the tangent [mm/N]")
    print(f"{'k':>2s} {'nodes':>6s} {'edge mm':>7s} {'ship disk':>9s} {'ship ctr':>8s} "
          f"{'fine disk':>9s} {'fine ctr':>8s} {'s':>6s}")
    for k in range(args.halvings + 1):
        t0 = time.perf_counter()
        mesh = build_mesh(model) if k == 0 else build_mesh(model, zones=[(zone, area0 / 4 ** k)])
        sim = fidelity.level_simulator(model, "balanced", mesh=mesh)
        cen = mesh.nodes[mesh.elements].mean(axis=1)
        tri = mesh.nodes[mesh.elements[np.hypot(*(cen - POINT).T) < 1e-3]]
        edge = float(np.hypot(*(tri - np.roll(tri, 1, axis=1)).transpose(2, 0, 1)).mean())
        c_ship, u_ship, cs, us = compliances(sim, radius, offsets, weights)
        print(f"{k:2d} {mesh.n_nodes:6d} {1e3 * edge:7.3f} {1e3 * c_ship:9.4f} "
              f"{1e3 * u_ship:8.4f} {1e3 * cs:9.4f} {1e3 * us:8.4f} "
              f"{time.perf_counter() - t0:6.1f}", flush=True)


if __name__ == "__main__":
    main()
