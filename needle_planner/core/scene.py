"""Scene files: the tissue model M, the needle model N and the planning problem, in SI units.

A scene is read from YAML (``load_scene``) or a dictionary (``scene_from_dict``), validated
completely, and turned into frozen dataclasses. Every error names the key path of the
offending field (e.g. ``tissue.regions[1].polygon``) and its value. ``docs/scene_format.md``
documents every key.

Polygons are normalized to counter-clockwise (y, z) order, so ``tissue.fixed_edges`` of a
clockwise boundary are renumbered to the normalized boundary; ``scene_to_dict`` writes the
normalized form, which loads back to the same scene.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import pathlib
import sys
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from needle_planner.core.elements import ELEMENT_CHOICES
from needle_planner.core.errors import InvalidSceneError
from needle_planner.core.geometry import (
    normalize_polygon_with_index,
    overlapping_pairs,
    polygon_scale,
)
from needle_planner.core.scene_io import read_scene_yaml
from needle_planner.core.work_bounds import (
    MAX_MESH_NODES,
    MAX_REGIONS,
    SceneTooLargeError,
    check_count,
    check_insertion_work,
    check_polygon_set,
    check_vertex_count,
)

logger = logging.getLogger(__name__)

PLANES = ("strain", "stress")
INTEGRATORS = ("quasi_static", "implicit", "explicit")
MESH_KINDS = ("triangle", "regular")
DIAGONALS = ("alternate", "right", "left")
#: largest |theta| the simulation supports (paper §III-C) [rad]
THETA_LIMIT = math.pi / 4
#: largest min_angle Triangle is guaranteed to honour [deg]
MAX_MIN_ANGLE = 34.0
#: relative (to the boundary size) tolerance of "region inside the boundary"
CONTAINMENT_RTOL = 1e-9


# --------------------------------------------------------------------------------------------
# dataclasses
# --------------------------------------------------------------------------------------------
def _frozen_array(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Material:
    """Linear elastic isotropic material of one tissue type."""

    youngs_modulus: float  # E [Pa]
    poisson_ratio: float  # nu [-], -1 < nu < 0.5
    density: float  # rho [kg/m^3]
    rigid: bool = False  # nodes of elements of this material are fixed (bone)


@dataclass(frozen=True, eq=False)
class Region:
    """A tissue type: a polygon inside the boundary with its material."""

    name: str
    polygon: np.ndarray  # (k, 2) float64, CCW [m]
    material: Material


@dataclass(frozen=True, eq=False)
class Tissue:
    """The slice: outer boundary, base material, regions and boundary conditions."""

    boundary: np.ndarray  # (k, 2) float64, CCW outer polygon [m]
    material: Material  # base tissue (everything not in a region)
    regions: tuple[Region, ...]  # later entries win where regions overlap
    fixed_edges: tuple[int, ...]  # boundary edges (i joins vertex i and i+1) held fixed, sorted
    plane: str  # "strain" or "stress"
    thickness: float  # slice thickness [m]


@dataclass(frozen=True, eq=False)
class RefineZone:
    """A polygon where the mesh must be finer."""

    polygon: np.ndarray  # (k, 2) float64, CCW [m]
    max_element_area: float  # [m^2]


@dataclass(frozen=True, eq=False)
class MeshSpec:
    """How to mesh the tissue."""

    kind: str  # "triangle" (constrained Delaunay) or "regular" (right triangles)
    max_element_area: float  # [m^2] (triangle)
    min_angle: float  # [deg] (triangle)
    spacing: float | None  # grid spacing [m] (regular)
    needle_corridor_area: float | None  # max element area in the needle's reach [m^2]
    refine: tuple[RefineZone, ...]  # refinement zones (triangle)
    max_nodes: int  # refuse meshes estimated larger than this
    diagonal: str = "alternate"  # regular: "alternate" (checkerboard), "right" or "left"
    element: str = "auto"  # "cst" (3-node), "p2" (6-node quadratic) or "auto" (by nu)


@dataclass(frozen=True)
class NeedleParams:
    """Needle model N (paper §III-C..E)."""

    insertion_speed: float  # v [m/s]
    time_step: float  # h, frame duration [s]
    cut_step: float  # d_cut [m]
    deflection_angle: float  # theta_d per cut step [rad]
    cut_force: float  # f_cut [N]
    slip_force: float  # f_s-max per shaft node [N]
    kinetic_friction: float  # c_k per shaft node [N s/m]
    contact_radius: float  # radius over which point forces are spread [m]
    shaft_node_spacing: float  # spacing of shaft (friction) nodes [m]
    stick_velocity_tolerance: float  # re-stick when |relative speed| < this * v [-]

    @property
    def curvature(self) -> float:
        """Path curvature in rigid tissue, ``2 sin(theta_d / 2) / d_cut`` [1/m]."""
        return 2.0 * math.sin(0.5 * self.deflection_angle) / self.cut_step

    @property
    def radius_of_curvature(self) -> float:
        """``1 / curvature`` [m] (inf for a straight needle)."""
        k = self.curvature
        return math.inf if k == 0.0 else 1.0 / k

    @classmethod
    def build(
        cls,
        *,
        curvature: float | None = None,
        deflection_angle: float | None = None,
        **values: Any,
    ) -> NeedleParams:
        """Build from either ``curvature`` [1/m] or ``deflection_angle`` [rad] (not both).

        Other keys default as in :data:`NEEDLE_DEFAULTS`; everything is validated (key paths
        ``needle.<field>``).
        """
        d: dict[str, Any] = dict(values)
        if curvature is not None:
            d["curvature"] = curvature
        if deflection_angle is not None:
            d["deflection_angle"] = deflection_angle
        return _parse_needle(d, "needle")


@dataclass(frozen=True)
class SimulationSpec:
    """Tissue time integration settings."""

    integrator: str  # "quasi_static" | "implicit" | "explicit"
    rayleigh_alpha: float  # mass-proportional damping [1/s]
    rayleigh_beta: float  # stiffness-proportional damping [s]
    explicit_safety: float  # fraction of the explicit stability limit used per sub-step
    max_substeps: int  # refuse an explicit frame needing more sub-steps


@dataclass(frozen=True)
class InsertionLimits:
    """Limits of the plan variables (paper §IV): base at (y0, z0), y0 in [y_min, y_max]."""

    z0: float  # z of the needle base / insertion segment [m]
    y_min: float  # [m]
    y_max: float  # [m]
    theta_min: float  # [rad], >= -pi/4
    theta_max: float  # [rad], <= pi/4
    d_max: float  # maximum insertion distance [m]


@dataclass(frozen=True)
class Tolerances:
    """Feasibility tolerances of a plan."""

    target: float  # epsilon_t [m], > 0
    clearance: float  # epsilon_o [m], >= 0


#: distribution kinds of the ``uncertainty:`` block
DISTRIBUTIONS = ("lognormal", "normal", "truncated_normal")
#: uncertain material fields (per tissue type)
UNCERTAIN_MATERIAL_FIELDS = ("youngs_modulus", "poisson_ratio")
#: uncertain needle fields (``curvature`` [1/m] keeps the cut step: theta_d is recomputed)
UNCERTAIN_NEEDLE_FIELDS = ("cut_force", "slip_force", "kinetic_friction", "curvature")
#: uncertain entry fields: errors [m] and [rad] added to the plan's y0 and theta
UNCERTAIN_ENTRY_FIELDS = ("y0", "theta")
#: the largest standard-normal quantile a sample can reach (u = 1 - 2**-53); a lognormal
#: block is refused when its largest sample would leave the parameter's valid range
LARGEST_NORMAL_QUANTILE = 8.3


@dataclass(frozen=True)
class Distribution:
    """Distribution of one uncertain quantity (``docs/scene_format.md``, ``uncertainty``).

    Attributes
    ----------
    kind : str
        ``"lognormal"`` (multiplicative, mean = the nominal value, coefficient of variation
        ``cv``), ``"normal"`` (entry errors only: mean 0, standard deviation ``std``) or
        ``"truncated_normal"`` (mean parameter = the nominal value, or 0 for entry errors,
        ``std``, restricted to ``[low, high]``: absolute values for a parameter, error
        bounds for an entry error).
    cv : float
        Coefficient of variation [-] (lognormal), ``std / mean``.
    std : float
        Standard deviation of the underlying normal, in the quantity's unit (SI).
    low, high : float
        Truncation bounds (truncated normal), in the quantity's unit.
    """

    kind: str
    cv: float = 0.0
    std: float = 0.0
    low: float = -math.inf
    high: float = math.inf

    @property
    def spread(self) -> float:
        """``cv`` (lognormal) or ``std`` (normal kinds): zero means no uncertainty."""
        return self.cv if self.kind == "lognormal" else self.std


@dataclass(frozen=True)
class UncertainParameter:
    """One uncertain quantity: its key path in the block and its distribution.

    ``path`` is ``"materials.<tissue type>.<field>"`` (``tissue`` = the base material, else a
    region name), ``"needle.<field>"`` or ``"entry.<y0|theta>"``; ``nominal`` is the scene's
    value (0 for an entry error).
    """

    path: str
    distribution: Distribution
    nominal: float


@dataclass(frozen=True)
class SceneUncertainty:
    """The ``uncertainty:`` block: every uncertain quantity in a fixed order.

    The order (materials in tissue order ``tissue`` then regions, fields as in
    :data:`UNCERTAIN_MATERIAL_FIELDS`; needle fields as in :data:`UNCERTAIN_NEEDLE_FIELDS`;
    entry ``y0`` then ``theta``) is the dimension order of a sample.
    """

    parameters: tuple[UncertainParameter, ...]

    @property
    def uncertain(self) -> tuple[UncertainParameter, ...]:
        """The parameters with a non-zero spread."""
        return tuple(p for p in self.parameters if p.distribution.spread > 0.0)

    @property
    def scene_changing(self) -> bool:
        """Whether some uncertain parameter changes the tissue or needle (not only the entry)."""
        return any(not p.path.startswith("entry.") for p in self.uncertain)


@dataclass(frozen=True, eq=False)
class Scene:
    """A complete scene: tissue model, meshing, needle, simulation and planning problem."""

    name: str
    description: str
    tissue: Tissue
    mesh: MeshSpec
    needle: NeedleParams
    simulation: SimulationSpec
    insertion: InsertionLimits
    target: np.ndarray | None  # (2,) float64 [m] or None
    obstacles: tuple[np.ndarray, ...] = field(default=())  # CCW (k, 2) polygons [m]
    tolerances: Tolerances = field(default_factory=lambda: Tolerances(1.0e-3, 0.0))
    uncertainty: SceneUncertainty | None = None  # the uncertainty: block (None: deterministic)


# --------------------------------------------------------------------------------------------
# defaults
# --------------------------------------------------------------------------------------------
NEEDLE_DEFAULTS: dict[str, float] = {
    "insertion_speed": 0.05,
    "time_step": 0.01,
    "cut_step": 5.0e-4,
    "cut_force": 0.3,
    "slip_force": 0.05,
    "kinetic_friction": 1.0,
    "contact_radius": 6.0e-4,
    "shaft_node_spacing": 2.0e-3,
    "stick_velocity_tolerance": 0.05,
}
#: curvature used when neither ``curvature`` nor ``deflection_angle`` is given [1/m]
DEFAULT_CURVATURE = 10.0
SIMULATION_DEFAULTS: dict[str, Any] = {
    "integrator": "quasi_static",
    "rayleigh_alpha": 10.0,
    "rayleigh_beta": 0.0,
    "explicit_safety": 0.9,
    "max_substeps": 20000,
}
MESH_DEFAULTS: dict[str, Any] = {
    "kind": "triangle",
    "max_element_area": 2.0e-5,
    "min_angle": 28.0,
    "max_nodes": 200000,
    "diagonal": "alternate",
    "element": "auto",
}
TOLERANCE_DEFAULTS: dict[str, float] = {"target": 1.0e-3, "clearance": 0.0}
TISSUE_DEFAULTS: dict[str, Any] = {"plane": "strain", "thickness": 0.01}
#: Largest accepted slice thickness [m] (a tissue slice is millimetres to centimetres thick);
#: with ``fem.MAX_YOUNGS_MODULUS`` it keeps the stiffness and the masses finite (a thickness
#: of 1.7e308 m made the stiffness infinite, session 19)
MAX_THICKNESS = 1e3
DEFAULT_DENSITY = 1000.0


# --------------------------------------------------------------------------------------------
# small parsers
# --------------------------------------------------------------------------------------------
def _mapping(value: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise InvalidSceneError(path, value, "must be a mapping of keys to values")
    for key in value:
        if not isinstance(key, str):
            raise InvalidSceneError(f"{path}.{key}" if path else str(key), key,
                                    "keys must be strings")
    return value


def _check_keys(d: Mapping[str, Any], path: str, allowed: set[str], required: set[str]) -> None:
    prefix = f"{path}." if path else ""
    for key in d:
        if key not in allowed:
            raise InvalidSceneError(
                f"{prefix}{key}", d[key], f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )
    for key in sorted(required):
        if key not in d:
            raise InvalidSceneError(f"{prefix}{key}", None, "required key is missing")


def _number(
    value: Any,
    path: str,
    *,
    positive: bool = False,
    nonnegative: bool = False,
) -> float:
    if isinstance(value, bool) or value is None:
        raise InvalidSceneError(path, value, "must be a number")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InvalidSceneError(path, value, "must be a number") from None
    except OverflowError:
        raise InvalidSceneError(path, value, "must be finite (beyond float range)") from None
    if not math.isfinite(x):
        raise InvalidSceneError(path, value, "must be finite (no NaN or inf)")
    if positive and not x > 0.0:
        raise InvalidSceneError(path, value, "must be > 0")
    if nonnegative and not x >= 0.0:
        raise InvalidSceneError(path, value, "must be >= 0")
    return x


def _integer(value: Any, path: str, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and math.isfinite(value) and value == int(value):
            value = int(value)
        else:
            raise InvalidSceneError(path, value, "must be an integer")
    value = int(value)
    if minimum is not None and value < minimum:
        raise InvalidSceneError(path, value, f"must be >= {minimum}")
    return value


def _string(value: Any, path: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise InvalidSceneError(path, value, "must be a string")
    if choices is not None and value not in choices:
        raise InvalidSceneError(path, value, f"must be one of {', '.join(choices)}")
    return value


def _polygon(value: Any, path: str) -> np.ndarray:
    check_vertex_count(value, path, SceneTooLargeError)
    return _frozen_array(normalize_polygon_with_index(value, path)[0])


def _point(value: Any, path: str) -> np.ndarray:
    try:
        p = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InvalidSceneError(path, value, "must be a point [y, z] of two numbers") from None
    if p.shape != (2,) or isinstance(value, (str, bytes)):
        raise InvalidSceneError(path, value, "must be a point [y, z] of two numbers")
    if not np.all(np.isfinite(p)):
        raise InvalidSceneError(path, value, "must be finite (no NaN or inf)")
    return _frozen_array(p)


def _shapely_polygon(points: np.ndarray) -> Any:
    import shapely

    return shapely.Polygon(points)


# --------------------------------------------------------------------------------------------
# blocks
# --------------------------------------------------------------------------------------------
def _parse_material(
    d: Mapping[str, Any], path: str, base: Material | None, allow_extra: bool = False
) -> Material:
    """Material keys of ``d``; missing keys inherit from ``base`` (regions) or default."""
    fields = {"youngs_modulus", "poisson_ratio", "density", "rigid"}
    if not allow_extra:
        _check_keys(d, path, fields, set() if base is not None else {"youngs_modulus",
                                                                       "poisson_ratio"})
    prefix = f"{path}." if path else ""
    if "youngs_modulus" in d:
        e = _number(d["youngs_modulus"], f"{prefix}youngs_modulus", positive=True)
    elif base is not None:
        e = base.youngs_modulus
    else:
        raise InvalidSceneError(f"{prefix}youngs_modulus", None, "required key is missing")
    if "poisson_ratio" in d:
        nu = _number(d["poisson_ratio"], f"{prefix}poisson_ratio")
        if not -1.0 < nu < 0.5:
            raise InvalidSceneError(
                f"{prefix}poisson_ratio", d["poisson_ratio"], "must satisfy -1 < nu < 0.5"
            )
    elif base is not None:
        nu = base.poisson_ratio
    else:
        raise InvalidSceneError(f"{prefix}poisson_ratio", None, "required key is missing")
    if "density" in d:
        rho = _number(d["density"], f"{prefix}density", positive=True)
    else:
        rho = base.density if base is not None else DEFAULT_DENSITY
    rigid = d.get("rigid", False)
    if not isinstance(rigid, bool):
        raise InvalidSceneError(f"{prefix}rigid", rigid, "must be true or false")
    return Material(e, nu, rho, rigid)


def _parse_tissue(d: Any, path: str = "tissue") -> Tissue:
    d = _mapping(d, path)
    _check_keys(
        d,
        path,
        {"boundary", "material", "regions", "fixed_edges", "plane", "thickness"},
        {"boundary", "material"},
    )
    raw_boundary = d["boundary"]
    check_vertex_count(raw_boundary, f"{path}.boundary", SceneTooLargeError)
    boundary, index = normalize_polygon_with_index(raw_boundary, f"{path}.boundary")
    boundary = _frozen_array(boundary)
    material = _parse_material(_mapping(d["material"], f"{path}.material"),
                               f"{path}.material", None)
    if material.rigid:
        raise InvalidSceneError(f"{path}.material.rigid", True,
                                "the base tissue cannot be rigid (use a rigid region)")
    import shapely

    outer = _shapely_polygon(boundary)
    tol = CONTAINMENT_RTOL * polygon_scale(boundary)
    outer_tol = outer.buffer(tol)

    raw_regions = d.get("regions", [])
    if raw_regions is None:
        raw_regions = []
    if not isinstance(raw_regions, list):
        raise InvalidSceneError(f"{path}.regions", raw_regions, "must be a list of regions")
    check_count(len(raw_regions), MAX_REGIONS, f"{path}.regions",
                f"<{len(raw_regions)} regions>", "regions", SceneTooLargeError)
    regions: list[Region] = []
    names: set[str] = {"tissue"}
    for i, r in enumerate(raw_regions):
        rp = f"{path}.regions[{i}]"
        r = _mapping(r, rp)
        _check_keys(
            r,
            rp,
            {"name", "polygon", "youngs_modulus", "poisson_ratio", "density", "rigid"},
            {"name", "polygon"},
        )
        name = _string(r["name"], f"{rp}.name")
        if not name or name in names:
            raise InvalidSceneError(
                f"{rp}.name", name, "must be a non-empty name, unique, and not 'tissue'"
            )
        names.add(name)
        poly = _polygon(r["polygon"], f"{rp}.polygon")
        if not outer_tol.contains(shapely.Polygon(poly)):
            raise InvalidSceneError(
                f"{rp}.polygon", r["polygon"], "region is not contained in tissue.boundary"
            )
        mat = _parse_material(r, rp, material, allow_extra=True)
        regions.append(Region(name, poly, mat))

    raw_fixed = d.get("fixed_edges", [])
    if raw_fixed is None:
        raw_fixed = []
    if not isinstance(raw_fixed, list):
        raise InvalidSceneError(f"{path}.fixed_edges", raw_fixed, "must be a list of integers")
    raw_pts = np.asarray(raw_boundary, dtype=np.float64)
    k0 = raw_pts.shape[0]
    # map each input edge to the edge of the normalized boundary with the same end points
    lookup: dict[frozenset[tuple[float, float]], int] = {}
    kb = boundary.shape[0]
    for j in range(kb):
        a = tuple(boundary[j])
        b = tuple(boundary[(j + 1) % kb])
        lookup[frozenset((a, b))] = j
    fixed: set[int] = set()
    for i, e in enumerate(raw_fixed):
        ep = f"{path}.fixed_edges[{i}]"
        e = _integer(e, ep, minimum=0)
        if e >= k0:
            raise InvalidSceneError(
                ep, e, f"edge index out of range: the boundary has {k0} edges (0..{k0 - 1})"
            )
        a = tuple(raw_pts[e])
        b = tuple(raw_pts[(e + 1) % k0])
        key = frozenset((a, b))
        if a == b or key not in lookup:
            raise InvalidSceneError(ep, e, "edge has zero length (repeated boundary vertex)")
        fixed.add(lookup[key])
    del index

    plane = _string(d.get("plane", TISSUE_DEFAULTS["plane"]), f"{path}.plane", PLANES)
    thickness = _number(
        d.get("thickness", TISSUE_DEFAULTS["thickness"]), f"{path}.thickness", positive=True
    )
    if thickness > MAX_THICKNESS:
        raise InvalidSceneError(f"{path}.thickness", thickness,
                                f"thickness must be <= {MAX_THICKNESS:g} [m]")
    return Tissue(boundary, material, tuple(regions), tuple(sorted(fixed)), plane, thickness)


def _parse_mesh(d: Any, boundary: np.ndarray, path: str = "mesh") -> MeshSpec:
    d = _mapping({} if d is None else d, path)
    _check_keys(
        d,
        path,
        {"kind", "max_element_area", "min_angle", "spacing", "needle_corridor_area", "refine",
         "max_nodes", "diagonal", "element"},
        set(),
    )
    kind = _string(d.get("kind", MESH_DEFAULTS["kind"]), f"{path}.kind", MESH_KINDS)
    max_area = _number(
        d.get("max_element_area", MESH_DEFAULTS["max_element_area"]),
        f"{path}.max_element_area",
        positive=True,
    )
    min_angle = _number(d.get("min_angle", MESH_DEFAULTS["min_angle"]), f"{path}.min_angle")
    if not 0.0 <= min_angle <= MAX_MIN_ANGLE:
        raise InvalidSceneError(
            f"{path}.min_angle",
            d.get("min_angle"),
            f"must be in [0, {MAX_MIN_ANGLE}] degrees (Triangle may not terminate above ~34)",
        )
    spacing = None
    if d.get("spacing") is not None:
        spacing = _number(d["spacing"], f"{path}.spacing", positive=True)
    corridor = None
    if d.get("needle_corridor_area") is not None:
        corridor = _number(d["needle_corridor_area"], f"{path}.needle_corridor_area",
                           positive=True)
    raw_refine = d.get("refine", [])
    if raw_refine is None:
        raw_refine = []
    if not isinstance(raw_refine, list):
        raise InvalidSceneError(f"{path}.refine", raw_refine, "must be a list of zones")
    check_count(len(raw_refine), MAX_REGIONS, f"{path}.refine",
                f"<{len(raw_refine)} zones>", "refinement zones", SceneTooLargeError)
    zones = []
    for i, z in enumerate(raw_refine):
        zp = f"{path}.refine[{i}]"
        z = _mapping(z, zp)
        _check_keys(z, zp, {"polygon", "max_element_area"}, {"polygon", "max_element_area"})
        zones.append(
            RefineZone(
                _polygon(z["polygon"], f"{zp}.polygon"),
                _number(z["max_element_area"], f"{zp}.max_element_area", positive=True),
            )
        )
    max_nodes = _integer(d.get("max_nodes", MESH_DEFAULTS["max_nodes"]), f"{path}.max_nodes",
                         minimum=3)
    if max_nodes > MAX_MESH_NODES:
        raise SceneTooLargeError(f"{path}.max_nodes", max_nodes,
                                 f"must be <= {MAX_MESH_NODES} (the mesh-node work limit)")
    diagonal = _string(d.get("diagonal", MESH_DEFAULTS["diagonal"]), f"{path}.diagonal",
                       DIAGONALS)
    element = _string(d.get("element", MESH_DEFAULTS["element"]), f"{path}.element",
                      ELEMENT_CHOICES)
    if kind == "regular":
        if spacing is None:
            raise InvalidSceneError(f"{path}.spacing", None, "required for kind: regular")
        if not is_axis_aligned_rectangle(boundary):
            raise InvalidSceneError(
                f"{path}.kind",
                kind,
                "a regular mesh needs tissue.boundary to be an axis-aligned rectangle",
            )
        lo = boundary.min(axis=0)
        hi = boundary.max(axis=0)
        if spacing > float(np.min(hi - lo)):
            raise InvalidSceneError(f"{path}.spacing", spacing,
                                    "larger than the smaller side of the boundary rectangle")
    return MeshSpec(kind, max_area, min_angle, spacing, corridor, tuple(zones), max_nodes,
                    diagonal, element)


def is_axis_aligned_rectangle(polygon: np.ndarray) -> bool:
    """Whether a (normalized) polygon is a rectangle with sides parallel to the y and z axes."""
    p = np.asarray(polygon, dtype=np.float64)
    if p.shape[0] != 4:
        return False
    lo = p.min(axis=0)
    hi = p.max(axis=0)
    corners = {(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])}
    return {tuple(v) for v in p} == corners


def _parse_needle(d: Any, path: str = "needle") -> NeedleParams:
    d = _mapping({} if d is None else d, path)
    _check_keys(d, path, set(NEEDLE_DEFAULTS) | {"curvature", "deflection_angle"}, set())
    v = {k: d.get(k, default) for k, default in NEEDLE_DEFAULTS.items()}
    out: dict[str, float] = {}
    for k in ("insertion_speed", "time_step", "cut_step", "contact_radius",
              "shaft_node_spacing"):
        out[k] = _number(v[k], f"{path}.{k}", positive=True)
    for k in ("cut_force", "slip_force", "kinetic_friction", "stick_velocity_tolerance"):
        out[k] = _number(v[k], f"{path}.{k}", nonnegative=True)
    has_k = d.get("curvature") is not None
    has_t = d.get("deflection_angle") is not None
    if has_k and has_t:
        raise InvalidSceneError(
            f"{path}.deflection_angle",
            d["deflection_angle"],
            "give either needle.curvature or needle.deflection_angle, not both",
        )
    if has_t:
        theta_d = _number(d["deflection_angle"], f"{path}.deflection_angle", nonnegative=True)
        if not theta_d < math.pi:
            raise InvalidSceneError(f"{path}.deflection_angle", d["deflection_angle"],
                                    "must be < pi rad")
    else:
        kappa = _number(d.get("curvature", DEFAULT_CURVATURE), f"{path}.curvature",
                        nonnegative=True)
        half = 0.5 * kappa * out["cut_step"]
        if half >= 1.0:
            raise InvalidSceneError(
                f"{path}.curvature",
                kappa,
                "too large for needle.cut_step: needs curvature * cut_step < 2",
            )
        theta_d = 2.0 * math.asin(half)
    return NeedleParams(
        insertion_speed=out["insertion_speed"],
        time_step=out["time_step"],
        cut_step=out["cut_step"],
        deflection_angle=theta_d,
        cut_force=out["cut_force"],
        slip_force=out["slip_force"],
        kinetic_friction=out["kinetic_friction"],
        contact_radius=out["contact_radius"],
        shaft_node_spacing=out["shaft_node_spacing"],
        stick_velocity_tolerance=out["stick_velocity_tolerance"],
    )


def _parse_simulation(d: Any, path: str = "simulation") -> SimulationSpec:
    d = _mapping({} if d is None else d, path)
    _check_keys(d, path, set(SIMULATION_DEFAULTS), set())
    v = {k: d.get(k, default) for k, default in SIMULATION_DEFAULTS.items()}
    integrator = _string(v["integrator"], f"{path}.integrator", INTEGRATORS)
    alpha = _number(v["rayleigh_alpha"], f"{path}.rayleigh_alpha", nonnegative=True)
    beta = _number(v["rayleigh_beta"], f"{path}.rayleigh_beta", nonnegative=True)
    safety = _number(v["explicit_safety"], f"{path}.explicit_safety", positive=True)
    if safety > 1.0:
        raise InvalidSceneError(f"{path}.explicit_safety", v["explicit_safety"],
                                "must be in (0, 1]")
    max_sub = _integer(v["max_substeps"], f"{path}.max_substeps", minimum=1)
    return SimulationSpec(integrator, alpha, beta, safety, max_sub)


def _parse_insertion(d: Any, path: str = "insertion") -> InsertionLimits:
    d = _mapping(d, path)
    keys = {"z0", "y_min", "y_max", "theta_min", "theta_max", "d_max"}
    _check_keys(d, path, keys, keys)
    v = {k: _number(d[k], f"{path}.{k}") for k in keys}
    if v["y_min"] > v["y_max"]:
        raise InvalidSceneError(f"{path}.y_max", d["y_max"], "must be >= insertion.y_min")
    for k in ("theta_min", "theta_max"):
        if abs(v[k]) > THETA_LIMIT + 1e-12:
            raise InvalidSceneError(
                f"{path}.{k}", d[k], "must be within [-pi/4, pi/4] rad (simulation limit)"
            )
    if v["theta_min"] > v["theta_max"]:
        raise InvalidSceneError(f"{path}.theta_max", d["theta_max"],
                                "must be >= insertion.theta_min")
    if not v["d_max"] > 0.0:
        raise InvalidSceneError(f"{path}.d_max", d["d_max"], "must be > 0")
    return InsertionLimits(v["z0"], v["y_min"], v["y_max"], v["theta_min"], v["theta_max"],
                           v["d_max"])


def _parse_obstacles(d: Any, path: str = "obstacles") -> tuple[np.ndarray, ...]:
    if d is None:
        return ()
    if not isinstance(d, list):
        raise InvalidSceneError(path, d, "must be a list of polygons")
    check_polygon_set(d, path, SceneTooLargeError)
    polys = [_polygon(o, f"{path}[{i}]") for i, o in enumerate(d)]
    for i, j, inter in overlapping_pairs(polys):
        raise InvalidSceneError(
            f"{path}[{j}]", d[j], f"obstacle overlaps obstacles[{i}] (area {inter:.3g} "
            "m^2); obstacles must not overlap"
        )
    return tuple(polys)


def _parse_tolerances(d: Any, path: str = "tolerances") -> Tolerances:
    d = _mapping({} if d is None else d, path)
    _check_keys(d, path, set(TOLERANCE_DEFAULTS), set())
    target = _number(d.get("target", TOLERANCE_DEFAULTS["target"]), f"{path}.target",
                     positive=True)
    clearance = _number(d.get("clearance", TOLERANCE_DEFAULTS["clearance"]),
                        f"{path}.clearance", nonnegative=True)
    return Tolerances(target, clearance)


def _parse_distribution(d: Any, path: str, nominal: float, *, entry: bool,
                        lower: float | None, lower_open: bool, upper: float | None,
                        upper_open: bool, lognormal: bool) -> Distribution:
    """One distribution; ``lower``/``upper`` bound the parameter's valid range (None: none)."""
    d = _mapping(d, path)
    if "distribution" not in d:
        raise InvalidSceneError(f"{path}.distribution", None, "required key is missing")
    kind = _string(d["distribution"], f"{path}.distribution", DISTRIBUTIONS)
    keys = {"lognormal": {"cv"}, "normal": {"std"}, "truncated_normal": {"std", "low", "high"}}
    _check_keys(d, path, keys[kind] | {"distribution"}, keys[kind])
    if kind == "lognormal":
        if not lognormal:
            raise InvalidSceneError(
                f"{path}.distribution", kind,
                "lognormal is for positive parameters; use normal or truncated_normal"
                if entry else "lognormal can leave this parameter's range; use "
                "truncated_normal with bounds inside it")
        cv = _number(d["cv"], f"{path}.cv", nonnegative=True)
        sigma = math.sqrt(math.log1p(cv * cv))
        largest = nominal * math.exp(-0.5 * sigma * sigma + LARGEST_NORMAL_QUANTILE * sigma)
        if upper is not None and not largest < upper:
            raise InvalidSceneError(
                f"{path}.cv", d["cv"], f"too large: the largest sample ({largest:.4g}) would "
                f"reach the parameter's limit {upper:.4g}")
        return Distribution("lognormal", cv=cv)
    std = _number(d["std"], f"{path}.std", nonnegative=True)
    if kind == "normal":
        if not entry:
            raise InvalidSceneError(
                f"{path}.distribution", kind, "an unbounded normal can leave this parameter's "
                "range; use truncated_normal (or lognormal for a positive parameter)")
        return Distribution("normal", std=std)
    low = _number(d["low"], f"{path}.low")
    high = _number(d["high"], f"{path}.high")
    centre = 0.0 if entry else nominal
    if not low < high:
        raise InvalidSceneError(f"{path}.high", d["high"], f"must be > {path}.low ({low:g})")
    what = "the error 0" if entry else f"the nominal value {nominal:.6g}"
    if not low <= centre <= high:
        raise InvalidSceneError(f"{path}.low", d["low"], f"[low, high] must contain {what}")
    if lower is not None and (low < lower or (lower_open and low == lower)):
        raise InvalidSceneError(f"{path}.low", d["low"],
                                f"must be {'>' if lower_open else '>='} {lower:g}")
    if upper is not None and (high > upper or (upper_open and high == upper)):
        raise InvalidSceneError(f"{path}.high", d["high"],
                                f"must be {'<' if upper_open else '<='} {upper:g}")
    return Distribution("truncated_normal", std=std, low=low, high=high)


def _parse_uncertainty(d: Any, tissue: Tissue, needle: NeedleParams,
                       path: str = "uncertainty") -> SceneUncertainty | None:
    """The ``uncertainty:`` block (None when absent); errors name the key path and value."""
    if d is None:
        return None
    d = _mapping(d, path)
    _check_keys(d, path, {"materials", "needle", "entry"}, set())
    params: list[UncertainParameter] = []
    mats = _mapping({} if d.get("materials") is None else d["materials"], f"{path}.materials")
    types = {"tissue": tissue.material, **{r.name: r.material for r in tissue.regions}}
    _check_keys(mats, f"{path}.materials", set(types), set())
    for name, material in types.items():
        if name not in mats:
            continue
        mp = f"{path}.materials.{name}"
        block = _mapping({} if mats[name] is None else mats[name], mp)
        _check_keys(block, mp, set(UNCERTAIN_MATERIAL_FIELDS), set())
        if block and material.rigid:
            raise InvalidSceneError(mp, name, "a rigid region has no elastic parameters "
                                    "(its nodes are fixed)")
        for key in UNCERTAIN_MATERIAL_FIELDS:
            if key not in block:
                continue
            nominal = float(getattr(material, key))
            if key == "youngs_modulus":
                dist = _parse_distribution(block[key], f"{mp}.{key}", nominal, entry=False,
                                           lower=0.0, lower_open=True, upper=None,
                                           upper_open=False, lognormal=True)
            else:
                dist = _parse_distribution(block[key], f"{mp}.{key}", nominal, entry=False,
                                           lower=-1.0, lower_open=True, upper=0.5,
                                           upper_open=True, lognormal=False)
            params.append(UncertainParameter(f"materials.{name}.{key}", dist, nominal))
    nd = _mapping({} if d.get("needle") is None else d["needle"], f"{path}.needle")
    _check_keys(nd, f"{path}.needle", set(UNCERTAIN_NEEDLE_FIELDS), set())
    for key in UNCERTAIN_NEEDLE_FIELDS:
        if key not in nd:
            continue
        if key == "curvature":
            nominal = needle.curvature
            upper, upper_open = 2.0 / needle.cut_step, True  # curvature * cut_step < 2
        else:
            nominal = float(getattr(needle, key))
            upper, upper_open = None, False
        dist = _parse_distribution(nd[key], f"{path}.needle.{key}", nominal, entry=False,
                                   lower=0.0, lower_open=False, upper=upper,
                                   upper_open=upper_open, lognormal=True)
        params.append(UncertainParameter(f"needle.{key}", dist, nominal))
    ed = _mapping({} if d.get("entry") is None else d["entry"], f"{path}.entry")
    _check_keys(ed, f"{path}.entry", set(UNCERTAIN_ENTRY_FIELDS), set())
    for key in UNCERTAIN_ENTRY_FIELDS:
        if key in ed:
            dist = _parse_distribution(ed[key], f"{path}.entry.{key}", 0.0, entry=True,
                                       lower=None, lower_open=False, upper=None,
                                       upper_open=False, lognormal=False)
            params.append(UncertainParameter(f"entry.{key}", dist, 0.0))
    return SceneUncertainty(tuple(params))


def uncertainty_to_dict(u: SceneUncertainty) -> dict[str, Any]:
    """The block as a plain dictionary; :func:`scene_from_dict` of it gives the same block."""
    out: dict[str, Any] = {}
    for p in u.parameters:
        dist = p.distribution
        if dist.kind == "lognormal":
            value: dict[str, Any] = {"distribution": "lognormal", "cv": dist.cv}
        elif dist.kind == "normal":
            value = {"distribution": "normal", "std": dist.std}
        else:
            value = {"distribution": "truncated_normal", "std": dist.std, "low": dist.low,
                     "high": dist.high}
        parts = p.path.split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------
TOP_LEVEL_KEYS = {
    "name", "description", "tissue", "mesh", "needle", "simulation", "insertion", "target",
    "obstacles", "tolerances", "uncertainty",
}


def scene_from_dict(d: Any, source: str = "<dict>") -> Scene:
    """Validate a scene dictionary (as read from YAML) and build a :class:`Scene`.

    Parameters
    ----------
    d : mapping
        The scene; see ``docs/scene_format.md``.
    source : str
        Where it came from (a path or ``"<dict>"``), used for the default name and logging.

    Raises
    ------
    InvalidSceneError
        Naming the key path and value of the first problem found.
    """
    if not isinstance(d, Mapping):
        raise InvalidSceneError("<scene>", d, "a scene must be a mapping of keys to values")
    d = _mapping(d, "")
    _check_keys(d, "", TOP_LEVEL_KEYS, {"tissue", "insertion"})
    default_name = pathlib.Path(source).stem if source != "<dict>" else "scene"
    name = _string(d.get("name", default_name), "name")
    description = d.get("description", "")
    description = "" if description is None else _string(description, "description")
    tissue = _parse_tissue(d["tissue"])
    mesh = _parse_mesh(d.get("mesh"), tissue.boundary)
    needle = _parse_needle(d.get("needle"))
    simulation = _parse_simulation(d.get("simulation"))
    insertion = _parse_insertion(d["insertion"])
    target = None if d.get("target") is None else _point(d["target"], "target")
    obstacles = _parse_obstacles(d.get("obstacles"))
    check_insertion_work(insertion.d_max, needle.insertion_speed, needle.time_step,
                         needle.cut_step, needle.shaft_node_spacing, error=SceneTooLargeError)
    tolerances = _parse_tolerances(d.get("tolerances"))
    uncertainty = _parse_uncertainty(d.get("uncertainty"), tissue, needle)
    logger.debug("scene %s from %s: %d regions, %d obstacles", name, source,
                 len(tissue.regions), len(obstacles))
    return Scene(name, description, tissue, mesh, needle, simulation, insertion, target,
                 obstacles, tolerances, uncertainty)


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """Read and validate a YAML scene file.

    The file is read by :func:`needle_planner.core.scene_io.read_scene_yaml`: regular files
    only, at most :data:`~.work_bounds.MAX_SCENE_FILE_BYTES`, aliases and nesting bounded,
    duplicate keys refused (``docs/scene_format.md``).

    Raises
    ------
    InvalidSceneError
        The file cannot be read, is not a regular file, is too large, is not valid YAML, or
        fails validation (key path ``<file>`` for file-level problems; the message names the
        path and never quotes the file's content).
    """
    p = pathlib.Path(path)
    data = read_scene_yaml(p)
    if not isinstance(data, Mapping):  # e.g. a text file: name the type, not the content
        raise InvalidSceneError(
            "<file>", str(p), f"the document is a {type(data).__name__}, not a mapping of keys "
            f"to values (a scene starts with keys such as tissue:) [in {p}]")
    try:
        return scene_from_dict(data, source=str(p))
    except InvalidSceneError as exc:
        raise type(exc)(exc.key_path, exc.value, f"{exc.reason} [in {p}]") from None


def _material_dict(m: Material) -> dict[str, Any]:
    out: dict[str, Any] = {
        "youngs_modulus": m.youngs_modulus,
        "poisson_ratio": m.poisson_ratio,
        "density": m.density,
    }
    if m.rigid:
        out["rigid"] = True
    return out


def _poly_list(p: np.ndarray) -> list[list[float]]:
    return [[float(a), float(b)] for a, b in p]


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The scene as a plain dictionary (YAML-ready); ``scene_from_dict`` of it is equal.

    Polygons are written normalized (CCW) and ``needle.deflection_angle`` is written (not the
    curvature) so the round trip is exact.
    """
    t = scene.tissue
    m = scene.mesh
    mesh: dict[str, Any] = {
        "kind": m.kind,
        "max_element_area": m.max_element_area,
        "min_angle": m.min_angle,
        "max_nodes": m.max_nodes,
        "diagonal": m.diagonal,
    }
    if m.element != MESH_DEFAULTS["element"]:
        mesh["element"] = m.element
    if m.spacing is not None:
        mesh["spacing"] = m.spacing
    if m.needle_corridor_area is not None:
        mesh["needle_corridor_area"] = m.needle_corridor_area
    if m.refine:
        mesh["refine"] = [
            {"polygon": _poly_list(z.polygon), "max_element_area": z.max_element_area}
            for z in m.refine
        ]
    out: dict[str, Any] = {
        "name": scene.name,
        "description": scene.description,
        "tissue": {
            "boundary": _poly_list(t.boundary),
            "material": _material_dict(t.material),
            "regions": [
                {"name": r.name, "polygon": _poly_list(r.polygon), **_material_dict(r.material)}
                for r in t.regions
            ],
            "fixed_edges": list(t.fixed_edges),
            "plane": t.plane,
            "thickness": t.thickness,
        },
        "mesh": mesh,
        "needle": dataclasses.asdict(scene.needle),
        "simulation": dataclasses.asdict(scene.simulation),
        "insertion": dataclasses.asdict(scene.insertion),
        "obstacles": [_poly_list(o) for o in scene.obstacles],
        "tolerances": dataclasses.asdict(scene.tolerances),
    }
    if scene.target is not None:
        out["target"] = [float(scene.target[0]), float(scene.target[1])]
    if scene.uncertainty is not None:
        out["uncertainty"] = uncertainty_to_dict(scene.uncertainty)
    return out


def save_scene(scene: Scene, path: str | os.PathLike[str]) -> None:
    """Write ``scene_to_dict(scene)`` as YAML."""
    import yaml

    pathlib.Path(path).write_text(
        yaml.safe_dump(scene_to_dict(scene), sort_keys=False), encoding="utf-8"
    )


def with_changes(scene: Scene, block: str, **changes: Any) -> Scene:
    """A copy of ``scene`` with keys of one block (``"needle"``, ``"mesh"``, ...) changed.

    Goes through the dictionary form, so the result is validated like a loaded scene.
    ``with_changes(s, "needle", curvature=12.0)`` replaces the deflection angle.
    """
    d = scene_to_dict(scene)
    if block not in TOP_LEVEL_KEYS:
        raise InvalidSceneError(block, block, "unknown scene block")
    if block in ("target", "obstacles", "name", "description"):
        raise InvalidSceneError(block, changes, "use dataclasses.replace for this field")
    sub = dict(d.get(block) or {})
    if block == "needle" and "curvature" in changes:
        sub.pop("deflection_angle", None)
    if block == "needle" and "deflection_angle" in changes:
        sub.pop("curvature", None)
    sub.update(changes)
    d[block] = sub
    return scene_from_dict(d, source=f"<{scene.name} with {block} changes>")


def with_needle(scene: Scene, **changes: Any) -> Scene:
    """``with_changes(scene, "needle", **changes)``."""
    return with_changes(scene, "needle", **changes)


def with_simulation(scene: Scene, **changes: Any) -> Scene:
    """``with_changes(scene, "simulation", **changes)``."""
    return with_changes(scene, "simulation", **changes)


def with_mesh(scene: Scene, **changes: Any) -> Scene:
    """``with_changes(scene, "mesh", **changes)``."""
    return with_changes(scene, "mesh", **changes)


def scene_search_dirs() -> list[pathlib.Path]:
    """Directories searched for shipped scenes, in order.

    The source tree (``<package>/../config/scenes``), then
    ``<sys.prefix>/share/needle_planner/config/scenes``, then
    ``<p>/share/needle_planner/config/scenes`` for each ``p`` in ``AMENT_PREFIX_PATH``.
    """
    here = pathlib.Path(__file__).resolve().parent.parent
    dirs = [here.parent / "config" / "scenes"]
    share = pathlib.Path("share") / "needle_planner" / "config" / "scenes"
    dirs.append(pathlib.Path(sys.prefix) / share)
    for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if p:
            dirs.append(pathlib.Path(p) / share)
    return dirs


def find_scene(name: str) -> pathlib.Path:
    """Path of a shipped scene by file name (``"square_three_fixed_sides"`` or with ``.yaml``).

    Raises
    ------
    InvalidSceneError
        No such scene in :func:`scene_search_dirs`.
    """
    fname = name if name.endswith((".yaml", ".yml")) else f"{name}.yaml"
    for d in scene_search_dirs():
        candidate = d / fname
        if candidate.is_file():
            return candidate
    raise InvalidSceneError(
        "scene", name, f"not found in {', '.join(str(d) for d in scene_search_dirs())}"
    )


def resolve_scene_path(name: str | os.PathLike[str]) -> pathlib.Path:
    """A scene file path from a path or the name of a shipped scene.

    ``name`` itself if it exists (or has a directory part), else the shipped scene of that
    name (``"prostate_sagittal"``); :func:`load_scene` reports a missing file.
    """
    p = pathlib.Path(name)
    if p.exists() or p.parent != pathlib.Path("."):
        return p
    try:
        return find_scene(str(name))
    except InvalidSceneError:
        return p


def default_scene_path() -> pathlib.Path:
    """Path of the shipped ``prostate_biopsy_axial.yaml`` (source tree or installed share)."""
    return find_scene("prostate_biopsy_axial.yaml")
