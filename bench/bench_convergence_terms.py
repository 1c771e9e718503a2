"""What the cut-step and mesh errors of ``reference`` are made of (issue 12, measurement).

Run from the repository root::

    .venv/bin/python -m bench.bench_convergence_terms [--scene NAME] [--study cut|mesh|all]

Every run is one insertion of the scene's probe plan (``fidelity.probe_plan``) at the
``reference`` level with one discretization parameter changed; runs are cached as ``.npz``
files in ``--cache`` (re-running only re-reads them; ``--no-cache`` recomputes).

``--study cut``: the cut step ``c / 2^k``, ``k = 0 .. --cut-halvings`` (``c`` = reference's),
on the reference mesh, the time step scaled with it (``--time scaled``: one frame advance
``v h`` per cut step, as the levels do) or fixed at the finest run's (``--time fixed``). For each
run, four tip estimates and the channel as a curve:

- ``end``: the channel end ``path[-1]`` (the reported tip; it jumps by ``c`` at each cut);
- ``needle``: the material point at the needle's tip, the channel end moved back along the
  channel by the contact gap (world channel length − insertion depth, when > 0);
- ``fit``: the channel end as a function of the insertion depth at the cut instants
  (``path[k]`` vs ``s[k]``), a straight line fitted over the last ``--fit-window`` of depth
  and evaluated at the final depth (the sawtooth removed, the drift kept);
- ``mid``: the same fit through the chord midpoints ``(path[k-1] + path[k]) / 2``;

and, between successive runs, the curve distance at equal arc length from the entry (largest
over the common length), the largest normal distance between the channel polylines (shape
only, any parametrization), and the channel end at the same material height ``z``; the
curvature of a circle fitted to the channel's last ``--circle-length`` of arc. Observed
orders ``p = log2(e1 / e2)`` of successive changes.

``--study mesh``: the element area of a graded zone around the reference run's own channel
(half-width ``--zone-half-width``, grading 1.3) at the reference corridor area ``/ 4^k``,
``k = 0 .. --mesh-halvings`` (``k = 0`` is the reference mesh itself), reference cut and time
steps; element size in the zone (mean edge, against the contact radius ``a``), nodes, wall time,
tips and changes as above.

``--study terms``: the change c -> c/2 -> c/4 split into vector terms: the rigid-tissue
chain of arcs (kinematic model), the mean tip load (runs with 8 frames per cut) times the
measured d tip / d cut_force, and the mean shaft-node spacing (the shipped rule replayed on
the channel) times d tip / d shaft_node_spacing (both sensitivities at c/4, +-5 %).

Distances are printed in mm. The machine is shared: times are wall-clock and indicative (the
first simulation of a process compiles the numba kernels).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import time

import numpy as np
import shapely

from needle_planner.core import fidelity, richardson
from needle_planner.core.friction import shaft_node_due
from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.mesh import build_mesh, corridor_element_mask, path_corridor
from needle_planner.core.scene import find_scene, load_scene, with_mesh, with_needle

#: ratio between successive runs of a study
RATIO = 2.0
#: observed orders accepted for a Richardson limit (outside: not in the asymptotic range)
ORDER_RANGE = (0.5, 3.0)
#: tip estimates compared
TIP_KINDS: tuple[str, ...] = ("end", "needle", "fit", "mid")


@dataclasses.dataclass(frozen=True)
class Run:
    """One probe insertion and what is derived from it (lengths in metres)."""

    label: str
    cut_step: float
    time_step: float
    nodes: int
    zone_edge: float  # mean edge of the elements touching the zone around the channel [m]
    wall_s: float
    status: str
    cuts: int
    path: np.ndarray  # (k, 2) material path: base, entry, cut points
    s: np.ndarray  # (k,) insertion depth at which each point was reached
    entry_index: int
    needle_world: np.ndarray  # (m, 2) final needle, world frame
    depth: float
    tip_force: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # (steps,)

    @property
    def channel(self) -> np.ndarray:
        """Material channel, entry to end."""
        return self.path[self.entry_index:]

    def tips(self, window: float) -> dict[str, np.ndarray]:
        """The four tip estimates of the module docstring."""
        ch = self.channel
        out = {"end": ch[-1].copy()}
        world_len = float(np.sum(np.hypot(*np.diff(self.needle_world, axis=0).T)))
        gap = world_len - self.depth
        out["needle"] = walk_back(ch, max(gap, 0.0))
        s = self.s[self.entry_index:]
        sel = s >= self.depth - window
        sel[0] = False  # the entry point is not a cut
        out["fit"] = _line_at(s[sel], ch[sel], self.depth)
        mids = 0.5 * (ch[1:] + ch[:-1])
        out["mid"] = _line_at(s[1:][sel[1:]], mids[sel[1:]], self.depth)
        return out


def walk_back(polyline: np.ndarray, length: float) -> np.ndarray:
    """The point ``length`` [m] back from the end of ``polyline`` along it."""
    seg = np.hypot(*np.diff(polyline, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    target = max(arc[-1] - length, 0.0)
    return np.array([np.interp(target, arc, polyline[:, k]) for k in range(2)])


def _line_at(s: np.ndarray, x: np.ndarray, at: float) -> np.ndarray:
    """Least-squares straight line ``x(s)`` evaluated at ``at`` (``nan`` with < 2 points)."""
    if s.size < 2:
        return np.full(2, np.nan)
    a = np.column_stack([np.ones_like(s), s - at])
    coef, *_ = np.linalg.lstsq(a, x, rcond=None)
    return coef[0]


def arc_stations(polyline: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """Points of ``polyline`` at the arc lengths ``stations`` [m] from its start."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(polyline, axis=0).T))])
    return np.column_stack([np.interp(stations, arc, polyline[:, k]) for k in range(2)])


def arc_length(polyline: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(polyline, axis=0).T)))


def curve_distances(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(largest distance at equal arc length, largest normal (Hausdorff) distance) [m]."""
    common = min(arc_length(a), arc_length(b))
    st = np.linspace(0.0, common, 400)
    equal_arc = float(np.max(np.hypot(*(arc_stations(a, st) - arc_stations(b, st)).T)))
    la, lb = shapely.LineString(a), shapely.LineString(b)
    # normal distance over the common part: cut the longer curve at the shorter's length
    a_c = arc_stations(a, np.linspace(0.0, common, 400))
    b_c = arc_stations(b, np.linspace(0.0, common, 400))
    normal = max(max(lb.distance(shapely.Point(p)) for p in a_c[:-20]),
                 max(la.distance(shapely.Point(p)) for p in b_c[:-20]))
    return equal_arc, float(normal)


def end_at_height(polyline: np.ndarray, z: float) -> np.ndarray:
    """The first point of ``polyline`` at material height ``z`` (``nan`` if never reached)."""
    zz = polyline[:, 1]
    for i in range(len(zz) - 1):
        if (zz[i] - z) * (zz[i + 1] - z) <= 0 and zz[i + 1] != zz[i]:
            t = (z - zz[i]) / (zz[i + 1] - zz[i])
            return polyline[i] + t * (polyline[i + 1] - polyline[i])
    return np.full(2, np.nan)


def circle_fit(points: np.ndarray) -> float:
    """Curvature [1/m] of the least-squares (Kasa) circle through ``points``."""
    p = points - points.mean(axis=0)
    a = np.column_stack([2.0 * p, np.ones(len(p))])
    b = np.sum(p * p, axis=1)
    (cy, cz, c), *_ = np.linalg.lstsq(a, b, rcond=None)
    r = math.sqrt(c + cy * cy + cz * cz)
    return 1.0 / r


def tail(polyline: np.ndarray, length: float) -> np.ndarray:
    """The points of the last ``length`` [m] of arc of ``polyline``."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(polyline, axis=0).T))])
    return polyline[arc >= arc[-1] - length]


#: insertion depths [m] (from the first) at which the slack depth − channel length is compared
SLACK_DEPTHS = np.linspace(0.010, 0.0799, 15)


def slack_profile(run: Run) -> np.ndarray:
    """Insertion depth minus the channel's material length [m] at :data:`SLACK_DEPTHS`.

    The straight part outside the tissue plus what the needle's advance has not turned into
    channel (tissue compressed ahead of the tip and dragged along the shaft).
    """
    ch = run.channel
    s = run.s[run.entry_index:]
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ch, axis=0).T))])
    depths = SLACK_DEPTHS * run.depth / 0.08
    return depths - np.interp(depths, s, arc)


def zone_edge(mesh, zone) -> float:
    """Mean edge length [m] of the elements touching ``zone``."""
    mask = corridor_element_mask(mesh, zone)
    tri = mesh.nodes[mesh.elements[mask]]
    edges = np.hypot(*(tri - np.roll(tri, 1, axis=1)).transpose(2, 0, 1))
    return float(edges.mean())


def order(e1: float, e2: float) -> float:
    """Observed order ``log2(e1 / e2)`` of two successive changes (``nan`` if undefined)."""
    if not (e1 > 0 and e2 > 0 and math.isfinite(e1) and math.isfinite(e2)):
        return math.nan
    return math.log(e1 / e2) / math.log(RATIO)


# --------------------------------------------------------------------------------------------
# runs (cached)
# --------------------------------------------------------------------------------------------
def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[
        :16]


def _save(path: pathlib.Path, run: Run) -> None:
    d = dataclasses.asdict(run)
    np.savez(path, **{k: np.asarray(v) for k, v in d.items()})


def _load(path: pathlib.Path) -> Run:
    z = np.load(path, allow_pickle=False)
    vals = {}
    for f in dataclasses.fields(Run):
        if f.name not in z.files:
            continue
        v = z[f.name]
        if f.type in ("str",):
            vals[f.name] = str(v)
        elif f.type in ("int",):
            vals[f.name] = int(v)
        elif f.type in ("float",):
            vals[f.name] = float(v)
        else:
            vals[f.name] = np.asarray(v)
    return Run(**vals)


#: needle keys and element applied to every run of a study (set from the command line)
RUN_OPTIONS: dict = {}


def simulate(scene, label: str, *, cut_step: float, time_step: float, mesh, zone,
             cache: pathlib.Path | None, key_extra=(), element: str | None = None,
             **needle_keys) -> Run:
    """The probe plan on ``mesh`` with the given cut and time steps (cached in ``cache``).

    ``needle_keys`` change other needle keys (e.g. ``cut_force``, ``shaft_node_spacing``);
    ``element`` sets ``mesh.element`` (``"cst"`` or ``"p2"``).
    """
    plan = fidelity.probe_plan(scene)
    needle_keys = {**RUN_OPTIONS.get("needle", {}), **needle_keys}
    element = element or RUN_OPTIONS.get("element")
    key = _key(scene.name, cut_step, time_step, mesh.n_nodes, mesh.n_elements,
               float(mesh.nodes.sum()), key_extra, sorted(needle_keys.items()), element)
    file = None if cache is None else cache / f"{scene.name}_{key}.npz"
    if file is not None and file.exists():
        run = _load(file)
        return dataclasses.replace(run, label=label)
    ref = fidelity.scene_at_level(scene, "reference")
    changed = with_needle(ref, cut_step=cut_step, time_step=time_step,
                          curvature=ref.needle.curvature, **needle_keys)
    if element is not None:
        changed = with_mesh(changed, element=element)
    sim = fidelity.level_simulator(changed, "balanced", mesh=mesh)
    t0 = time.perf_counter()
    res = sim.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d)
    wall = time.perf_counter() - t0
    run = Run(label, cut_step, time_step, int(mesh.n_nodes),
              zone_edge(mesh, zone) if zone is not None else math.nan, wall, str(res.status),
              int(res.cuts), np.asarray(res.path, float), np.asarray(res.s, float),
              int(res.entry_index), np.asarray(res.needle_world, float), float(plan.d),
              np.asarray(res.tip_force, float))
    if file is not None:
        cache.mkdir(parents=True, exist_ok=True)
        _save(file, run)
    return run


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------
def mm(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{1e3 * x:.3f}"


def print_runs(runs: list[Run], args) -> None:
    print(f"{'run':>12s} {'c mm':>7s} {'h ms':>6s} {'nodes':>6s} {'edge mm':>7s} "
          f"{'edge/a':>6s} {'cuts':>5s} {'time s':>7s} {'status':>9s} {'channel mm':>10s} "
          f"{'kappa 1/m':>9s}")
    a = args.contact_radius
    for r in runs:
        kap = circle_fit(tail(r.channel, args.circle_length))
        print(f"{r.label:>12s} {1e3 * r.cut_step:7.4f} {1e3 * r.time_step:6.3f} {r.nodes:6d} "
              f"{mm(r.zone_edge):>7s} {r.zone_edge / a:6.2f} {r.cuts:5d} {r.wall_s:7.1f} "
              f"{r.status:>9s} {1e3 * arc_length(r.channel):10.3f} {kap:9.4f}")


def print_changes(runs: list[Run], args) -> dict:
    """Successive changes of every tip estimate and of the curve; orders; Richardson limits."""
    tips = [r.tips(args.fit_window) for r in runs]
    rows = {}
    for kind in TIP_KINDS:
        rows[kind] = [richardson.distance(tips[i + 1][kind], tips[i][kind])
                      for i in range(len(runs) - 1)]
    for kind in ("end", "fit"):
        along, across = [], []
        for i in range(len(runs) - 1):
            ch = runs[i + 1].channel
            t = ch[-1] - walk_back(ch, 1e-3)
            t /= np.hypot(*t)
            dv = tips[i + 1][kind] - tips[i][kind]
            along.append(abs(float(dv @ t)))
            across.append(abs(float(dv[0] * t[1] - dv[1] * t[0])))
        rows[f"{kind}, along"] = along
        rows[f"{kind}, across"] = across
    slack = [slack_profile(r) for r in runs]
    rows["slack, mean"] = [abs(float(np.mean(slack[i + 1] - slack[i])))
                           for i in range(len(runs) - 1)]
    rows["slack, largest"] = [float(np.max(np.abs(slack[i + 1] - slack[i])))
                              for i in range(len(runs) - 1)]
    z_ref = min(float(r.channel[-1, 1]) for r in runs) - 1e-3
    heights = [end_at_height(r.channel, z_ref) for r in runs]
    rows["at z"] = [richardson.distance(heights[i + 1], heights[i])
                    for i in range(len(runs) - 1)]
    curve = [curve_distances(runs[i].channel, runs[i + 1].channel)
             for i in range(len(runs) - 1)]
    rows["curve, equal arc"] = [c[0] for c in curve]
    rows["curve, normal"] = [c[1] for c in curve]
    rows["channel length"] = [abs(arc_length(runs[i + 1].channel) - arc_length(runs[i].channel))
                              for i in range(len(runs) - 1)]
    kap = [circle_fit(tail(r.channel, args.circle_length)) for r in runs]
    names = [f"{runs[i].label}->{runs[i + 1].label}" for i in range(len(runs) - 1)]
    print(f"\n{'change (mm)':>18s} " + " ".join(f"{n:>14s}" for n in names)
          + " " + " ".join(f"{'p' + str(i + 1):>6s}" for i in range(len(names) - 1)))
    for kind, vals in rows.items():
        ps = [order(vals[i], vals[i + 1]) for i in range(len(vals) - 1)]
        print(f"{kind:>18s} " + " ".join(f"{mm(v):>14s}" for v in vals) + " "
              + " ".join(f"{p:6.2f}" for p in ps))
    dk = [abs(kap[i + 1] - kap[i]) for i in range(len(kap) - 1)]
    print(f"{'kappa change 1/m':>18s} " + " ".join(f"{v:14.4f}" for v in dk) + " "
          + " ".join(f"{order(dk[i], dk[i + 1]):6.2f}" for i in range(len(dk) - 1)))
    print(f"(material height of 'at z': {1e3 * z_ref:.2f} mm)")
    if len(runs) >= 3:
        print("\nRichardson limit from the three finest runs (order observed, capped at none):")
        for kind in TIP_KINDS:
            x = [t[kind] for t in tips[-3:]]
            est = richardson.richardson(x[0], x[1], x[2], RATIO)
            usable = est.trusted and ORDER_RANGE[0] <= est.order <= ORDER_RANGE[1]
            if not usable:
                print(f"  {kind:>7s}: p = {est.order:5.2f}: outside {ORDER_RANGE}, no limit")
                continue
            lim = np.asarray(est.limit, float)
            dist = [richardson.distance(t[kind], lim) for t in tips]
            print(f"  {kind:>7s}: p = {est.order:5.2f} limit "
                  f"({1e3 * lim[0]:.3f}, {1e3 * lim[1]:.3f}) mm; distance of each run: "
                  + ", ".join(mm(d) for d in dist))
    return rows


# --------------------------------------------------------------------------------------------
# studies
# --------------------------------------------------------------------------------------------
def reference_mesh_and_zone(scene, args, cache):
    ref = fidelity.scene_at_level(scene, "reference")
    mesh = build_mesh(ref)
    n = ref.needle
    base = simulate(scene, "c", cut_step=n.cut_step, time_step=n.time_step, mesh=mesh,
                    zone=None, cache=cache)
    zone = path_corridor([base.channel], args.zone_half_width)
    return ref, mesh, zone, base


def study_cut(scene, args, cache) -> None:
    ref, mesh, zone, _ = reference_mesh_and_zone(scene, args, cache)
    n = ref.needle
    k_max = args.cut_halvings
    print(f"\n== {scene.name}: cut step study at reference (time step {args.time}) ==")
    runs = []
    for k in range(k_max + 1):
        c = n.cut_step / RATIO ** k
        h = n.time_step / RATIO ** (k if args.time == "scaled" else k_max)
        runs.append(simulate(scene, "c" if k == 0 else f"c/{2 ** k}", cut_step=c, time_step=h,
                             mesh=mesh, zone=zone, cache=cache))
        print(f"  ran {runs[-1].label}: {runs[-1].wall_s:.1f} s", flush=True)
    print_runs(runs, args)
    print_changes(runs, args)


def study_mesh(scene, args, cache) -> None:
    ref, mesh0, zone, _ = reference_mesh_and_zone(scene, args, cache)
    n = ref.needle
    area0 = ref.mesh.needle_corridor_area or ref.mesh.max_element_area
    print(f"\n== {scene.name}: corridor area study at reference (zone: the reference channel "
          f"+ {1e3 * args.zone_half_width:.1f} mm, graded 1.3) ==")
    runs = []
    for k in range(args.mesh_halvings + 1):
        area = area0 / RATIO ** (2 * k)
        t0 = time.perf_counter()
        mesh = mesh0 if k == 0 else build_mesh(ref, zones=[(zone, area)])
        t_mesh = time.perf_counter() - t0
        run = simulate(scene, "A" if k == 0 else f"A/{4 ** k}", cut_step=n.cut_step,
                       time_step=n.time_step, mesh=mesh, zone=zone, cache=cache,
                       key_extra=("zone", args.zone_half_width, area))
        runs.append(run)
        print(f"  ran {run.label}: area {area:.3g} m^2, {mesh.n_nodes} nodes, "
              f"{mesh.n_elements} elements, mesh {t_mesh:.1f} s, insertion {run.wall_s:.1f} s",
              flush=True)
    print_runs(runs, args)
    print_changes(runs, args)


def shaft_spacing(channel: np.ndarray, spacing: float) -> float:
    """Mean material arc [m] between the shaft nodes the insertion makes on ``channel``.

    Replays :func:`needle_planner.core.friction.shaft_node_due` on the final channel: the
    nodes are the lattice points ``k * spacing`` whose stretch the channel covers, so the
    mean is ``spacing`` at any cut step (the rule before it rounded every node up to the
    next cut point, ``spacing + [0, c)``: 2.085 / 2.031 / 2.016 mm for 2 mm on the axial
    probe at c, c/2, c/4).
    """
    end = float(np.sum(np.hypot(*np.diff(channel, axis=0).T)))
    nodes, arc = [], 0.0
    while shaft_node_due(arc, end, spacing):
        nodes.append(arc)
        arc += spacing
    return float(np.mean(np.diff(nodes))) if len(nodes) > 1 else math.nan


def mean_tip_force(run: Run, fraction: float = 0.5) -> float:
    """Mean of the frames' peak tip forces [N] over the last ``fraction`` of the frames."""
    f = run.tip_force
    if f.size == 0:
        return math.nan
    return float(np.mean(f[int((1.0 - fraction) * f.size):]))


def study_terms(scene, args, cache) -> None:
    """The cut-step change c -> c/2 split into measured terms (vectors, mm)."""
    ref, mesh, zone, _ = reference_mesh_and_zone(scene, args, cache)
    n = ref.needle
    plan = fidelity.probe_plan(scene)
    c0, h0 = n.cut_step, n.time_step
    cuts = [c0 / RATIO ** k for k in range(3)]
    window = args.fit_window
    print(f"\n== {scene.name}: terms of the cut-step change at reference ==")
    # 1. the rigid-tissue chain of arcs (kinematic model, same curvature)
    kin = []
    for c in cuts:
        ks = KinematicSimulator.from_scene(with_needle(ref, cut_step=c, curvature=n.curvature))
        kin.append(np.asarray(ks.simulate_path(plan.y0, plan.theta, plan.bevel, plan.d).path)[-1])
    # 2. the runs (time scaled), their tips and shaft-node spacing
    runs = [simulate(scene, f"c/{2 ** k}" if k else "c", cut_step=c, time_step=h0 * c / c0,
                     mesh=mesh, zone=zone, cache=cache) for k, c in enumerate(cuts)]
    tips = [r.tips(window) for r in runs]
    spacing = [shaft_spacing(r.channel, n.shaft_node_spacing) for r in runs]
    # 3. the mean tip force, from runs with many frames per cut (time step c/(8 v))
    hf = h0 * cuts[-1] / c0 / 2.0
    fine = [simulate(scene, f"{r.label} h/8", cut_step=c, time_step=hf, mesh=mesh, zone=zone,
                     cache=cache) for r, c in zip(runs, cuts)]
    fbar = [mean_tip_force(r) for r in fine]
    # 4. sensitivities at the finest cut step: cut force and shaft-node spacing (+-5 %)
    c2, h2 = cuts[-1], h0 * cuts[-1] / c0
    rel = 0.05
    sens = {}
    for key, base in (("cut_force", n.cut_force), ("shaft_node_spacing", n.shaft_node_spacing)):
        hi = simulate(scene, f"{key}+", cut_step=c2, time_step=h2, mesh=mesh, zone=zone,
                      cache=cache, **{key: base * (1 + rel)})
        lo = simulate(scene, f"{key}-", cut_step=c2, time_step=h2, mesh=mesh, zone=zone,
                      cache=cache, **{key: base * (1 - rel)})
        sens[key] = {kind: (hi.tips(window)[kind] - lo.tips(window)[kind]) / (2 * rel * base)
                     for kind in ("end", "fit")}
    print(f"{'run':>6s} {'cuts':>5s} {'shaft spacing mm':>16s} {'mean tip force N':>16s} "
          f"{'(h/8 run cuts)':>14s}")
    for r, sp, fb, fr in zip(runs, spacing, fbar, fine):
        print(f"{r.label:>6s} {r.cuts:5d} {1e3 * sp:16.4f} {fb:16.4f} {fr.cuts:14d}")
    for key, d in sens.items():
        unit = "mm/N" if key == "cut_force" else "mm/mm"
        scale = 1e3 if key == "cut_force" else 1.0
        print(f"d tip / d {key}: end ({scale * d['end'][0]:.3f}, {scale * d['end'][1]:.3f}), "
              f"fit ({scale * d['fit'][0]:.3f}, {scale * d['fit'][1]:.3f}) {unit}")
    heads = [f"c/{2 ** i}->c/{2 ** (i + 1)}" for i in range(2)]
    print(f"\n{'term (y, z) |.| mm':>26s} " + " ".join(f"{h:>22s}" for h in heads))

    def vec(v):
        return f"({1e3 * v[0]:7.3f},{1e3 * v[1]:7.3f}) {1e3 * np.hypot(*v):6.3f}"

    for kind in ("end", "fit"):
        meas = [tips[i + 1][kind] - tips[i][kind] for i in range(2)]
        chain = [kin[i + 1] - kin[i] for i in range(2)]
        force = [sens["cut_force"][kind] * (fbar[i + 1] - fbar[i]) for i in range(2)]
        shaft = [sens["shaft_node_spacing"][kind] * (spacing[i + 1] - spacing[i])
                 for i in range(2)]
        resid = [meas[i] - chain[i] - force[i] - shaft[i] for i in range(2)]
        print(f"-- tip '{kind}'")
        for name, vals in (("measured", meas), ("rigid chain", chain),
                           ("mean tip force", force), ("shaft spacing", shaft),
                           ("residual", resid)):
            print(f"{name:>26s} " + " ".join(f"{vec(v):>22s}" for v in vals))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="prostate_biopsy_axial")
    p.add_argument("--study", choices=("cut", "mesh", "terms", "all"), default="cut")
    p.add_argument("--cut-halvings", type=int, default=2)
    p.add_argument("--time", choices=("scaled", "fixed"), default="scaled")
    p.add_argument("--mesh-halvings", type=int, default=1)
    p.add_argument("--zone-half-width", type=float, default=3.0e-3,
                   help="half-width [m] of the graded zone around the reference channel")
    p.add_argument("--fit-window", type=float, default=2.0e-3,
                   help="depth window [m] of the 'fit' and 'mid' tip estimates")
    p.add_argument("--circle-length", type=float, default=20.0e-3,
                   help="arc length [m] of the channel's end fitted with a circle")
    p.add_argument("--cache", default=os.environ.get("TERMS_CACHE", "/tmp/convergence_terms"))
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--needle", action="append", default=[], metavar="KEY=VALUE",
                   help="a needle key changed in every run (e.g. contact_radius=1.2e-3)")
    p.add_argument("--element", choices=("cst", "p2"), default=None,
                   help="mesh.element of every run (default: the scene's)")
    args = p.parse_args(argv)
    scene = load_scene(find_scene(args.scene))
    keys = {}
    for item in args.needle:
        k, _, v = item.partition("=")
        keys[k.strip()] = float(v)
    RUN_OPTIONS.clear()
    RUN_OPTIONS.update(needle=keys, element=args.element)
    args.contact_radius = float(keys.get("contact_radius", scene.needle.contact_radius))
    cache = None if args.no_cache else pathlib.Path(args.cache)
    print(f"scene {scene.name}, probe plan {fidelity.probe_plan(scene)}, contact radius "
          f"a = {1e3 * args.contact_radius:.2f} mm; needle keys {keys or 'as the scene'}; "
          f"element {args.element or 'as the scene'}; load {os.getloadavg()[0]:.1f}")
    if args.study in ("cut", "all"):
        study_cut(scene, args, cache)
    if args.study in ("mesh", "all"):
        study_mesh(scene, args, cache)
    if args.study in ("terms", "all"):
        study_terms(scene, args, cache)


if __name__ == "__main__":
    main()
