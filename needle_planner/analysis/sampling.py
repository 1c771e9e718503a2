"""Samples of a scene's ``uncertainty:`` block: uniforms, inverse CDFs, scenes and plans.

A sample ``i`` is a point ``u_i`` of the unit cube ``(0, 1)^D`` (``D`` = number of parameters
of the block, in the block's order) mapped through each parameter's inverse CDF:

- Monte Carlo (``"monte_carlo"``): ``u_i`` is drawn by a generator seeded with
  ``SeedSequence(seed, spawn_key=(i,))``, the ``i``-th child ``SeedSequence(seed).spawn``
  would give: sample ``i`` is the same whoever computes it, in whatever batch, on however
  many workers;
- quasi-Monte Carlo (``"sobol"``): ``u_i`` is row ``i`` of a scrambled Sobol sequence
  (``scipy.stats.qmc.Sobol(D, scramble=True, seed=seed)``), computed once by the caller.

Every ``u`` is kept in ``[2**-53, 1 - 2**-53]`` so every quantile is finite (the largest
standard-normal quantile is then about 8.2, below :data:`~.scene.LARGEST_NORMAL_QUANTILE`,
which the scene's validation uses to keep every lognormal sample in range).

A sample of the scene is ``dataclasses.replace`` of the scene with the sampled materials and
needle (its ``uncertainty`` dropped: a sample is one realization); a sample of the plan adds
the sampled entry errors to ``y0`` [m] and ``theta`` [rad].
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtr, ndtri

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.paths import InsertionPlan
from needle_planner.core.scene import Distribution, Scene, SceneUncertainty

#: sampling methods
METHODS: tuple[str, ...] = ("monte_carlo", "sobol")
#: smallest distance of a uniform from 0 and 1
U_MARGIN = 2.0**-53


@dataclass(frozen=True)
class SampleDesign:
    """How the samples of a study are drawn.

    Attributes
    ----------
    uncertainty : SceneUncertainty
        The scene's block (its parameter order is the dimension order).
    n : int
        Number of samples.
    seed : int
        Seed (>= 0) of the per-sample generators (Monte Carlo) or of the scrambling (Sobol).
    method : str
        ``"monte_carlo"`` or ``"sobol"``.
    """

    uncertainty: SceneUncertainty
    n: int
    seed: int = 0
    method: str = "monte_carlo"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InvalidRequestError("method", self.method, f"must be one of {METHODS}")
        if isinstance(self.n, bool) or not isinstance(self.n, (int, np.integer)) or self.n < 1:
            raise InvalidRequestError("samples", self.n, "must be an integer >= 1")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or (
                self.seed < 0):
            raise InvalidRequestError("seed", self.seed, "must be an integer >= 0")

    @property
    def dimension(self) -> int:
        """Number of parameters ``D``."""
        return len(self.uncertainty.parameters)

    @property
    def names(self) -> tuple[str, ...]:
        """Key paths of the parameters, in dimension order."""
        return tuple(p.path for p in self.uncertainty.parameters)


def sobol_points(design: SampleDesign) -> np.ndarray:
    """``(n, D)`` scrambled Sobol points of the design (kept off 0 and 1).

    The balance properties of a Sobol sequence hold for ``n`` a power of two; other ``n``
    are accepted (the first ``n`` points).
    """
    # scipy.stats takes ~0.5 s to import: only a Sobol design pays it (not every CLI start)
    from scipy.stats import qmc

    d = max(design.dimension, 1)
    u = qmc.Sobol(d, scramble=True, seed=int(design.seed)).random(int(design.n))
    return np.clip(u[:, : design.dimension], U_MARGIN, 1.0 - U_MARGIN)


def monte_carlo_point(design: SampleDesign, index: int) -> np.ndarray:
    """``(D,)`` uniforms of sample ``index`` from its own ``SeedSequence(seed, (index,))``."""
    rng = np.random.default_rng(np.random.SeedSequence(int(design.seed),
                                                       spawn_key=(int(index),)))
    return np.clip(rng.random(design.dimension), U_MARGIN, 1.0 - U_MARGIN)


def uniforms(design: SampleDesign, indices: np.ndarray,
             sobol: np.ndarray | None = None) -> np.ndarray:
    """``(len(indices), D)`` uniforms of the samples ``indices``.

    Monte Carlo points are generated per sample; Sobol points are rows of ``sobol`` (the
    output of :func:`sobol_points`, computed once and passed in).
    """
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if design.method == "sobol":
        if sobol is None:
            sobol = sobol_points(design)
        return np.asarray(sobol, dtype=np.float64)[idx]
    return np.array([monte_carlo_point(design, int(i)) for i in idx]).reshape(idx.size,
                                                                               design.dimension)


def inverse_cdf(dist: Distribution, nominal: float, u: np.ndarray) -> np.ndarray:
    """Quantiles of one distribution at ``u`` (``docs/scene_format.md``, ``uncertainty``).

    ``lognormal``: ``exp(mu + sigma z)``, ``sigma^2 = ln(1 + cv^2)``, ``mu = ln(nominal) -
    sigma^2 / 2`` (mean = nominal); ``normal``: ``std z`` (an entry error, mean 0);
    ``truncated_normal``: the normal of mean ``nominal`` and ``std`` conditioned on
    ``[low, high]``. ``z = Phi^-1(u)``. A zero spread gives ``nominal`` everywhere.
    """
    u = np.asarray(u, dtype=np.float64)
    if dist.spread == 0.0:
        return np.full(u.shape, float(nominal))
    if dist.kind == "lognormal":
        if nominal == 0.0:
            return np.zeros(u.shape)
        sigma = math.sqrt(math.log1p(dist.cv * dist.cv))
        return nominal * np.exp(-0.5 * sigma * sigma + sigma * ndtri(u))
    if dist.kind == "normal":
        return nominal + dist.std * ndtri(u)
    a = ndtr((dist.low - nominal) / dist.std)
    b = ndtr((dist.high - nominal) / dist.std)
    x = nominal + dist.std * ndtri(a + u * (b - a))
    return np.clip(x, dist.low, dist.high)


def sample_values(design: SampleDesign, u: np.ndarray) -> np.ndarray:
    """``(m, D)`` parameter values of ``m`` samples from their ``(m, D)`` uniforms."""
    u = np.atleast_2d(np.asarray(u, dtype=np.float64))
    out = np.empty(u.shape)
    for j, p in enumerate(design.uncertainty.parameters):
        out[:, j] = inverse_cdf(p.distribution, p.nominal, u[:, j])
    return out


def sample_scene(scene: Scene, uncertainty: SceneUncertainty, values: np.ndarray) -> Scene:
    """The scene of one sample: materials and needle replaced by the sampled ``values``.

    ``values`` is one row of :func:`sample_values`. Entry errors do not change the scene.
    The returned scene has ``uncertainty=None``.
    """
    materials: dict[str, dict[str, float]] = {}
    needle: dict[str, float] = {}
    for p, v in zip(uncertainty.parameters, np.asarray(values, dtype=float)):
        parts = p.path.split(".")
        if parts[0] == "materials":
            materials.setdefault(parts[1], {})[parts[2]] = float(v)
        elif parts[0] == "needle":
            needle[parts[1]] = float(v)
    tissue = scene.tissue
    if materials:
        base = tissue.material
        if "tissue" in materials:
            base = dataclasses.replace(base, **materials["tissue"])
        regions = tuple(
            dataclasses.replace(r, material=dataclasses.replace(r.material,
                                                                **materials[r.name]))
            if r.name in materials else r
            for r in tissue.regions)
        tissue = dataclasses.replace(tissue, material=base, regions=regions)
    params = scene.needle
    if needle:
        kappa = needle.pop("curvature", None)
        if kappa is not None:
            needle["deflection_angle"] = 2.0 * math.asin(0.5 * kappa * params.cut_step)
        params = dataclasses.replace(params, **needle)
    return dataclasses.replace(scene, tissue=tissue, needle=params, uncertainty=None)


def sample_plan(plan: InsertionPlan, uncertainty: SceneUncertainty,
                values: np.ndarray) -> InsertionPlan:
    """The plan of one sample: ``y0`` and ``theta`` plus the sampled entry errors."""
    y0, theta = plan.y0, plan.theta
    for p, v in zip(uncertainty.parameters, np.asarray(values, dtype=float)):
        if p.path == "entry.y0":
            y0 = plan.y0 + float(v)
        elif p.path == "entry.theta":
            theta = plan.theta + float(v)
    return InsertionPlan(float(y0), float(theta), plan.bevel, float(plan.depth))


def material_tables(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """``(E, nu)`` per tissue type in mesh order (base tissue, then the regions) [Pa], [-]."""
    mats = [scene.tissue.material] + [r.material for r in scene.tissue.regions]
    return (np.array([m.youngs_modulus for m in mats]), np.array([m.poisson_ratio for m in mats]))


def remap_mesh(mesh: Any, scene: Scene) -> Any:
    """The mesh with each element's E and nu taken from ``scene`` (same geometry and tags).

    Valid because materials do not enter the meshing: the nominal scene's mesh with the
    sample's materials is the sample scene's mesh.
    """
    youngs, poisson = material_tables(scene)
    region = np.asarray(mesh.element_region)
    return dataclasses.replace(mesh, youngs_modulus=youngs[region],
                               poisson_ratio=poisson[region])
