"""The finest level's tissue model: fine elements around each plan's own path.

A scene's ``mesh.needle_corridor_area`` refines every region the needle can reach (the hull
of the insertion fan, :func:`.mesh.needle_corridor`): on the shipped prostate scenes 91 % of
the tissue, so at ``reference`` (1/16 of the areas) 21,689 P2 elements and 79,838 DOFs,
whose factorization, sparse-inverse factor and whole-field checks made a first insertion
cost 1.6-3 s after a 1.1-2.5 s build. One insertion needs fine elements only where its
needle goes. :class:`PlanCorridorSimulator` gives each plan a model of its own:

- a **pilot** run of the plan on the scene's own discretization (``balanced``) to the
  scene's ``insertion.d_max`` gives the needle's material path (the tissue's deflection
  included, which the kinematic arc does not have: 5.9 mm on the default scene's probe);
- the **fine zone** is that path widened by :data:`PLAN_CORRIDOR_MARGIN_M` plus twice the
  needle's contact radius (:func:`plan_corridor_half_width`), meshed at the level's corridor
  area with the graded transition of :func:`.mesh.build_mesh`; elsewhere the scene's own mesh
  (its ``max_element_area``, ``needle_corridor_area`` and refinement zones): the far field
  stays coarse;
- the level's own run must stay within :data:`PLAN_CORRIDOR_MARGIN_M` of the pilot's path
  (its contact disks then lie in fine elements); a run that leaves it is done again on the
  level's whole-hull model (:meth:`PlanCorridorSimulator.flat`), with a warning.

The model is a function of the plan's start, bevel and flips alone (the pilot runs to
``d_max`` whatever the plan's depth), so every depth of one start runs on one mesh: a run's
path up to a depth does not depend on inserting further, as the planner's
:class:`~.paths.PathSimulator` contract asks, and a plan's numbers do not depend on which
plans were simulated before. Measured in ``docs/needle_model.md`` ("A plan's own corridor at
``reference``").
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.insertion import scene_element
from needle_planner.core.mesh import TissueMesh, build_mesh, mesh_report, path_corridor
from needle_planner.core.paths import InsertionPlan

logger = logging.getLogger(__name__)

#: [m] how far a level's material path may lie from its pilot's and still have its contact
#: disks in the fine zone (whose half-width is this plus twice the contact radius). Measured
#: on the default scene's probe at ``reference``: the run lies 0.28-0.70 mm from the
#: ``balanced`` pilot on the twelve cases of the convergence study's triangle scenes; a fine
#: zone 1 / 2 / 3 mm wider than the contact disks moved the tip 0.0017 / 0.0049 / 0.0033 mm
#: from the whole-hull model's (no trend: the meshes differ)
PLAN_CORRIDOR_MARGIN_M = 2.0e-3
#: [m] how far the fine zone's outline may move when its pilot path is simplified (10 µm:
#: 1/60 of the contact radius)
OUTLINE_TOLERANCE_M = 1.0e-5
#: plans' models a simulator keeps (each its mesh, factorization and column stores: on the
#: default scene a store of 142-183 MB each): the three plans the tradeoff tool and the
#: convergence study cycle through, both bevels of a request (with 2, the tradeoff tool's
#: repeats rebuilt a model every run: 1.18 s a probe instead of 0.12 s)
KEPT_MODELS = 3


def plan_corridor_half_width(contact_radius: float,
                             margin: float = PLAN_CORRIDOR_MARGIN_M) -> float:
    """Half-width [m] of a plan's fine zone around its pilot path: ``margin + 2 a``."""
    return float(margin) + 2.0 * float(contact_radius)


def path_deviation(path: np.ndarray, pilot: np.ndarray) -> float:
    """Largest distance [m] of the points of ``path`` (k, 2) from the polyline ``pilot``.

    ``inf`` when either has no finite point (nothing shows the run stayed in the zone).
    """
    pts = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    line = np.asarray(pilot, dtype=np.float64).reshape(-1, 2)
    line = line[np.all(np.isfinite(line), axis=1)]
    if pts.shape[0] == 0 or line.shape[0] == 0:
        return float("inf")
    geom = shapely.LineString(line) if line.shape[0] > 1 else shapely.Point(line[0])
    return float(np.max(shapely.distance(shapely.points(pts), geom)))


def _outline(path: np.ndarray) -> np.ndarray:
    """``path`` without the vertices within :data:`OUTLINE_TOLERANCE_M` of its simplified line.

    The fine zone is drawn around it: its outline moves by at most the tolerance, and the
    mesh's size field (a distance from every element to the zone) costs a fraction.
    """
    pts = path[np.all(np.isfinite(path), axis=1)]
    if pts.shape[0] < 3:
        return pts
    return np.asarray(shapely.LineString(pts).simplify(OUTLINE_TOLERANCE_M).coords)


@dataclass
class _PlanModel:
    """One start's model: its pilot path, fine zone, simulator and how deep it was checked."""

    pilot_path: np.ndarray  # (k, 2) material path of the pilot run [m]
    zone: Any  # shapely geometry of the fine zone
    sim: Any  # NeedleSimulator on the plan's mesh (None once it fell back)
    checked_depth: float = 0.0  # deepest run [m] found within the margin of the pilot path
    flat: bool = False  # a run left the zone: this start runs on the whole-hull model


class PlanCorridorSimulator:
    """A tissue level whose fine mesh follows each plan's own path (see the module).

    Parameters
    ----------
    pilot : NeedleSimulator
        The scene's own discretization (``balanced``), same physics: the plans' pilot runs.
    build : callable
        ``build(mesh) -> NeedleSimulator``: the level's simulator on a given mesh.
    flat : callable
        ``flat() -> NeedleSimulator``: the level on its whole-hull mesh (a run that leaves its
        zone; built once, on first need).
    mesh_scene : Scene
        The scene whose mesh spec gives the elements outside the fine zone (the scene's own)
        and the level's element order.
    fine_area : float
        Largest element area [m^2] in the fine zone (the level's corridor area).
    needle : NeedleParams
        The level's needle (cut and time steps scaled).
    pilot_depth : float
        Depth [m] every pilot runs to (the scene's ``insertion.d_max``).
    margin : float
        :data:`PLAN_CORRIDOR_MARGIN_M`.
    """

    def __init__(self, pilot: Any, build: Callable[[TissueMesh], Any],
                 flat: Callable[[], Any], mesh_scene: Any, fine_area: float, needle: Any,
                 pilot_depth: float, margin: float = PLAN_CORRIDOR_MARGIN_M) -> None:
        if not (np.isfinite(fine_area) and fine_area > 0.0):
            raise NeedlePlannerError("fine_area", fine_area, "must be a positive area [m^2]")
        self.pilot = pilot
        self._build = build
        self._make_flat = flat
        self._flat = None
        self.mesh_scene = mesh_scene
        self.fine_area = float(fine_area)
        self.needle = needle
        self.pilot_depth = float(pilot_depth)
        self.margin = float(margin)
        self.half_width = plan_corridor_half_width(needle.contact_radius, margin)
        self._models: OrderedDict[tuple, _PlanModel] = OrderedDict()
        self._last = None
        self._store_bytes: int | None = None
        #: plans' models built, and runs that left their zone (done on the whole-hull model)
        self.models_built = 0
        self.fallbacks = 0

    # -- the models -------------------------------------------------------------------------
    def _key(self, plan: InsertionPlan) -> tuple:
        depth = max(self.pilot_depth, float(plan.depth))
        return (float(plan.y0), float(plan.theta), plan.bevel, tuple(plan.flip_depths), depth)

    def _model(self, plan: InsertionPlan) -> _PlanModel:
        key = self._key(plan)
        hit = self._models.get(key)
        if hit is not None:
            self._models.move_to_end(key)
            return hit
        pilot = self.pilot.simulate(InsertionPlan(plan.y0, plan.theta, plan.bevel, key[-1],
                                                  plan.flip_depths))
        path = np.asarray(pilot.path, dtype=np.float64).reshape(-1, 2)
        zone = path_corridor([_outline(path)], self.half_width)
        model = _PlanModel(path, zone, self._capped(self._build(self.plan_mesh(zone))))
        self.models_built += 1
        self._models[key] = model
        while len(self._models) > KEPT_MODELS:
            self._models.popitem(last=False)
        return model

    def prepare(self, plan: InsertionPlan) -> Any:
        """The model of ``plan``'s start, built (pilot run, mesh, factorization), not run.

        Its first :meth:`simulate` of ``plan`` checks it (and may still fall back).
        """
        model = self._model(plan)
        return self.flat() if model.flat else model.sim

    def plan_mesh(self, zone: Any, extra_zones: tuple = ()) -> TissueMesh:
        """The scene's own mesh with ``zone`` at :attr:`fine_area` (graded), and ``extra_zones``.

        ``extra_zones``: further ``(polygon, max_element_area)`` pairs (the convergence study's
        ¼-area corridor).
        """
        return build_mesh(self.mesh_scene, zones=[(zone, self.fine_area), *extra_zones])

    def flat(self) -> Any:
        """The level's whole-hull model (every reachable region fine), built on first use."""
        if self._flat is None:
            self._flat = self._capped(self._make_flat())
        return self._flat

    def _capped(self, sim: Any) -> Any:
        """``sim`` with the store cap set on this simulator (if any)."""
        if self._store_bytes is not None:
            sim.response_cache_bytes = self._store_bytes
        return sim

    def _stays(self, model: _PlanModel, run: Any) -> bool:
        """Whether ``run`` lies within the margin of ``model``'s pilot path (its fine zone)."""
        return path_deviation(run.path, model.pilot_path) <= self.margin

    def _checked(self, plan: InsertionPlan) -> tuple[Any, Any]:
        """The simulator ``plan`` runs on, and its run when checking it just made one."""
        model = self._model(plan)
        if model.flat:
            return self.flat(), None
        if float(plan.depth) <= model.checked_depth:
            return model.sim, None
        run = model.sim.simulate(plan)
        if self._stays(model, run):
            model.checked_depth = float(plan.depth)
            return model.sim, run
        self.fallbacks += 1
        logger.warning("plan (y0=%.4g m, theta=%.4g rad, %s) left its fine zone (%.3g mm from "
                       "the pilot path, margin %.3g mm): simulated on the whole-hull model",
                       plan.y0, plan.theta, plan.bevel,
                       path_deviation(run.path, model.pilot_path) * 1e3, self.margin * 1e3)
        model.flat, model.sim = True, None
        return self.flat(), None

    def for_plan(self, plan: InsertionPlan) -> Any:
        """The :class:`~.insertion.NeedleSimulator` that ``plan`` runs on (checked to its depth).

        Its ``mesh``, ``display_mesh`` and ``integrator`` are the plan's (a playback draws
        them); :meth:`simulate` of the plan gives the numbers its ``simulate`` does.
        """
        plan.validate()
        sim, _ = self._checked(plan)
        self._last = sim
        return sim

    def corridor(self, plan: InsertionPlan) -> Any:
        """The fine zone (shapely geometry) of ``plan``'s model."""
        return self._model(plan).zone

    def report(self, plan: InsertionPlan) -> dict[str, int]:
        """Elements of ``plan``'s model: all, touching its fine zone, and outside it."""
        sim = self.for_plan(plan)
        rep = mesh_report(sim.mesh, self._model(plan).zone)
        return {"elements": rep.elements, "corridor_elements": rep.corridor_elements,
                "far_field_elements": rep.far_field_elements}

    # -- the simulator's interface ----------------------------------------------------------
    def simulate(self, plan: InsertionPlan, *, frame_every: int | None = None,
                 callback: Callable[[Any], None] | None = None) -> Any:
        """:meth:`.insertion.NeedleSimulator.simulate` of ``plan`` on its own model."""
        plan.validate()
        sim, run = self._checked(plan)
        self._last = sim
        if run is not None and frame_every is None and callback is None:
            return run
        return sim.simulate(plan, frame_every=frame_every, callback=callback)

    def simulate_path(self, y0: float, theta: float, bevel: str, depth: float,
                      flip_depths=()) -> Any:
        """Planner entry point (:class:`~.paths.PathSimulator`): no frames."""
        return self.simulate(InsertionPlan(float(y0), float(theta), bevel, float(depth),
                                           tuple(flip_depths)))

    def simulate_plans(self, plans, model_of: InsertionPlan | None = None) -> list:
        """:meth:`simulate` of each plan, each on its own model; or all on ``model_of``'s.

        With ``model_of`` (a plan: the verifier's placement corners of it), the plans run on
        that plan's model, their first kernel calls in threads
        (:meth:`.insertion.NeedleSimulator.simulate_plans`): a corner then differs from its
        plan by the placement alone, not by a mesh of its own. A run that leaves the margin
        of that model's pilot path is done on its own model (:meth:`simulate`).
        """
        if model_of is None:
            return [self.simulate(plan) for plan in plans]
        sim = self.for_plan(model_of)
        model = self._model(model_of)
        runs = sim.simulate_plans(plans)
        if model.flat:
            return runs
        return [run if self._stays(model, run) else self.simulate(plan)
                for plan, run in zip(plans, runs)]

    def warm_up(self) -> float:
        """Compile what a first insertion needs: the pilot's warm-up plan on its own model."""
        seconds = self.pilot.warm_up()
        plan = self.pilot.warm_up_plan()
        if plan is not None:
            t0 = time.perf_counter()
            self.simulate(plan)
            seconds += time.perf_counter() - t0
        return seconds

    def forget_runs(self) -> None:
        """Every model's kept run states dropped (the models and their stores stay)."""
        for sim in [self.pilot, self._flat] + [m.sim for m in self._models.values()]:
            if sim is not None:
                sim.forget_runs()

    @property
    def response_cache_bytes(self) -> int:
        """Cap [bytes] of each plan model's response stores (default: the simulator's)."""
        return int(self.pilot.response_cache_bytes if self._store_bytes is None
                   else self._store_bytes)

    @response_cache_bytes.setter
    def response_cache_bytes(self, value: int) -> None:
        self._store_bytes = int(value)
        for sim in [self._flat] + [m.sim for m in self._models.values()]:
            if sim is not None:
                self._capped(sim)

    def _latest(self) -> Any:
        if self._last is None:
            raise NeedlePlannerError("plan", None, "a plan-corridor simulator has a mesh per "
                                     "plan: simulate a plan (or call for_plan) first")
        return self._last

    @property
    def mesh(self) -> TissueMesh:
        """The mesh of the last plan simulated (each plan has its own)."""
        return self._latest().mesh

    @property
    def model(self) -> Any:
        """The tissue model of the last plan simulated."""
        return self._latest().model

    @property
    def display_mesh(self) -> Any:
        """How pictures draw the last plan's mesh."""
        return self._latest().display_mesh

    @property
    def n_dofs(self) -> int:
        """DOFs of the last plan's model."""
        return int(self._latest().n_dofs)

    @property
    def element(self) -> str:
        """The element order of every plan's model (``"cst"`` or ``"p2"``)."""
        return scene_element(self.mesh_scene)

    @property
    def integrator(self) -> Any:
        """The last plan's integrator (the level's kind and time step, as every plan's)."""
        return self._latest().integrator
