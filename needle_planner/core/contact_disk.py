"""The needle's contact disk: how one needle force is spread over the tissue, defined once.

Every needle force (the tip's cutting force, a shaft node's friction) acts on the tissue as a
**uniform load over a disk** of the needle's ``contact_radius`` ``a`` [m] around its point, in
the plane of the slice. The load is integrated with :func:`uniform_disk_rule`: equal-area
rings, equal weights, each sample a point load on its element (its shape functions). The same
rule averages the deformation gradient the cutting rule reads over the disk.

Why a uniform load and not a few points: in 2D the displacement under a point load grows
like ``ln(1 / r)`` (Kelvin's solution), so a load made of a few point loads has a tip
compliance that keeps growing as the mesh resolves them (the 7-point rule used before grew
0.136 mm/N per halving of the element edge, without limit; ``docs/convergence_terms.md``,
table M0). A uniform load has a finite compliance; the rule's samples are close enough
(radial 0.15 mm, angular <= 0.30 mm at ``a`` = 0.6 mm) that the rule's own error stays below
the mesh's down to element edges of ~0.2 mm (M0: 4 x 12 within 0.3 % of a 16 x 32 rule).
The strain next to the needle is more demanding: once the elements resolve the samples'
spacing, each sample's ``1 / r`` strain shows, so a simulator takes the rule of its mesh
(:func:`disk_rule_for_mesh`: the shipped 4 x 12 down to elements of ``a / 2``, more rings
below).
"""

from __future__ import annotations

import math

import numpy as np

#: equal-area rings of the shipped rule
DISK_RINGS = 4
#: samples on each ring
DISK_ANGLES = 12


def uniform_disk_rule(rings: int = DISK_RINGS,
                      angles: int = DISK_ANGLES) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint rule of a uniform load on the unit disk.

    Ring ``i`` lies at radius ``sqrt((i + 1/2) / rings)`` (the middle of ``rings`` equal-area
    annuli), with ``angles`` samples on it; odd rings are turned by half a step. The weights
    are equal and sum to 1, so the rule integrates constants and linear functions exactly
    and the second moment ``sum w r^2 = 1/2`` as the disk does.

    Parameters
    ----------
    rings, angles : int
        Rings and samples per ring (both >= 1).

    Returns
    -------
    offsets : ndarray (rings * angles, 2)
        Sample offsets on the unit disk (multiply by the contact radius [m]).
    weights : ndarray (rings * angles,)
        Their weights.
    """
    if int(rings) < 1 or int(angles) < 1:
        raise ValueError(f"rings and angles must be >= 1, got {rings}, {angles}")
    pts = []
    for i in range(int(rings)):
        r = math.sqrt((i + 0.5) / rings)
        for j in range(int(angles)):
            ang = (j + 0.5 * (i % 2)) * 2.0 * math.pi / angles
            pts.append((r * math.cos(ang), r * math.sin(ang)))
    offsets = np.ascontiguousarray(pts, dtype=np.float64)
    return offsets, np.full(len(pts), 1.0 / len(pts))


#: the shipped rule: sample offsets on the unit disk and their weights
DISK_OFFSETS, DISK_WEIGHTS = uniform_disk_rule()

#: percentile of the deformable elements' sizes taken as a mesh's finest element size (a few
#: small elements at polygon corners do not refine the rule of the whole model)
ELEMENT_SIZE_PERCENTILE = 1.0


def rings_for_element_size(radius: float, element_size: float) -> int:
    """Rings of the disk rule that resolves a mesh of ``element_size`` [m] under ``radius``.

    The samples' ring spacing ``radius / rings`` is kept within half an element
    (``rings >= 2 radius / h``; at least :data:`DISK_RINGS`, with ``3 rings`` angles the
    angular spacing is then within ~1 element). Why: the rule's point loads give
    ``|grad u| ~ 1 / r`` at each sample, which the elements see once they resolve the spacing.
    Measured with ``bench/bench_disk_near_field.py`` (a 10 kPa block under the cut force,
    ``a`` = 0.6 mm): the smallest ``det(I + grad u)`` with the 4 x 12 rule is 0.233 at
    ``h`` = 0.32 mm (0.255 with 16 x 32), then 0.016 and -0.830 at 0.16 and 0.08 mm, while the
    16 x 32 rule's converges (0.312, 0.315). The shipped levels up to the refined check
    (``h`` >= 0.3 mm at ``a`` = 0.6 mm) keep the shipped rule.
    """
    if radius <= 0 or not element_size > 0:
        return DISK_RINGS
    return max(DISK_RINGS, math.ceil(2.0 * radius / element_size - 1e-9))


def disk_rule_for_mesh(radius: float, areas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The contact-disk rule of a mesh: :func:`uniform_disk_rule` refined with its elements.

    ``areas``: the deformable elements' areas [m^2]; their size ``h = sqrt(2 A)`` at
    :data:`ELEMENT_SIZE_PERCENTILE` sets the rings (:func:`rings_for_element_size`), with
    ``3 rings`` angles (the shipped proportion). The shipped rule's own arrays where it
    suffices.
    """
    a = np.asarray(areas, dtype=float)
    a = a[a > 0]
    if a.size == 0:
        return DISK_OFFSETS, DISK_WEIGHTS
    h = float(np.sqrt(2.0 * np.percentile(a, ELEMENT_SIZE_PERCENTILE)))
    rings = rings_for_element_size(radius, h)
    if rings == DISK_RINGS:
        return DISK_OFFSETS, DISK_WEIGHTS
    return uniform_disk_rule(rings, DISK_ANGLES * rings // DISK_RINGS)
