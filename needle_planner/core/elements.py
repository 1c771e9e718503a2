"""Triangle finite elements: shape functions, quadrature rules and element matrices.

Two straight-sided triangles of the plane linear-elastic model (``docs/fem.md``):

- ``cst``: 3-node linear triangle (constant strain), the default; its kernels live in
  :mod:`needle_planner.core.fem`.
- ``p2``: 6-node quadratic triangle. Local nodes 0, 1, 2 are the corners (counter-clockwise),
  3, 4, 5 the midpoints of the edges (0, 1), (1, 2), (2, 0). In barycentric coordinates
  ``L = (L0, L1, L2)`` the shape functions are ``N_i = L_i (2 L_i - 1)`` (corners) and
  ``N_3 = 4 L0 L1``, ``N_4 = 4 L1 L2``, ``N_5 = 4 L2 L0``. Element DOFs are
  ``[y0, z0, y1, z1, ..., y5, z5]``.

The map from the reference triangle is affine (mid-edge nodes at the edge midpoints: the scene
boundaries are polygons, so straight sides represent them exactly), hence the strain of a P2
element is linear and ``B^T D B`` quadratic: the 3-point rule integrates the stiffness exactly
("full integration"); the 6-point rule integrates the consistent mass (degree 4) exactly.

Mass lumping of P2: the row sum of the consistent mass gives the corners zero mass, so the
diagonal (HRZ, Hinton-Rock-Zienkiewicz) scaling is used: the consistent diagonal scaled to the
element mass, i.e. ``3/57`` of ``rho A t`` at each corner and ``16/57`` at each mid-edge node,
all positive.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Names of the available elements.
ELEMENTS = ("cst", "p2")

#: What a scene may ask for (``mesh.element``, default ``auto``): an element, or ``auto`` for
#: the rule of :func:`element_for`.
ELEMENT_CHOICES = ("auto", *ELEMENTS)

#: Poisson ratio from which ``auto`` takes P2: where CST stops converging with the mesh
#: (``docs/fem.md``: on the default plan's tissue-induced deflection, CST's balanced ->
#: accurate -> reference changes are 35 % then 13 % at nu = 0.45 (converging, first order) but
#: 60 % at 0.499 and 73 % then 41 % at 0.4999 (locked); P2 changes < 0.6 % from 0.499 to
#: 0.4999 and converges at second order). 0.49 is where "nearly incompressible" begins.
LOCKING_POISSON_RATIO = 0.49


def element_for(choice: str, poisson_ratios: Sequence[float]) -> str:
    """The element a model is built with: ``choice``, or for ``auto`` the locking rule.

    ``auto`` gives ``p2`` when any deformable material has a Poisson ratio of at least
    :data:`LOCKING_POISSON_RATIO` (CST locks there), else ``cst`` (moderate ratios: CST
    converges, at a quarter of P2's cost per insertion at the same mesh).
    """
    if choice != "auto":
        return choice
    return "p2" if any(nu >= LOCKING_POISSON_RATIO for nu in poisson_ratios) else "cst"


#: The model-reduction rule (reported by name in results) of ``auto`` taking CST: every
#: deformable Poisson ratio is below :data:`LOCKING_POISSON_RATIO`.
MODERATE_POISSON_RULE = "cst_moderate_poisson"


def element_rules(choice: str, poisson_ratios: Sequence[float]) -> tuple[str, ...]:
    """The rules that fired when :func:`element_for` resolved ``choice``.

    ``(MODERATE_POISSON_RULE,)`` when ``auto`` took CST, else ``()`` (an element asked for by
    name, or P2 for a nearly incompressible material, is not a reduction).
    """
    fired = choice == "auto" and element_for(choice, poisson_ratios) == "cst"
    return (MODERATE_POISSON_RULE,) if fired else ()

#: Corner pairs of the P2 mid-edge local nodes 3, 4, 5.
P2_EDGES = np.array([[0, 1], [1, 2], [2, 0]], dtype=np.int64)
#: barycentric coordinates of the 6 P2 nodes (corners, then the mid-edge nodes of P2_EDGES)
P2_NODE_BARY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0],
                         [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])

#: HRZ lumped P2 mass fractions of ``rho A t`` (corners 0-2, mid-edge nodes 3-5); sum 1.
P2_HRZ_FRACTIONS = np.array([3.0, 3.0, 3.0, 16.0, 16.0, 16.0]) / 57.0


@dataclass(frozen=True, eq=False)
class TriangleQuadrature:
    """A quadrature rule on a triangle in barycentric coordinates.

    ``integral over T of g = area * sum_q weights[q] * g(points[q])``; exact for polynomials of
    total degree ``<= degree``.
    """

    points: np.ndarray  # (q, 3) barycentric coordinates, rows sum to 1
    weights: np.ndarray  # (q,) weights, sum 1 (fractions of the area)
    degree: int  # highest total polynomial degree integrated exactly


def _perms(a: float, b: float) -> list[list[float]]:
    return [[a, b, b], [b, a, b], [b, b, a]]


def _rule(orbits: list[tuple[float, float, float]], degree: int,
          centroid: float = 0.0) -> TriangleQuadrature:
    pts, wts = [], []
    if centroid:
        pts.append([1.0 / 3.0] * 3)
        wts.append(centroid)
    for a, b, w in orbits:
        pts += _perms(a, b)
        wts += [w] * 3
    return TriangleQuadrature(np.array(pts), np.array(wts), degree)


#: Strang-Fix 3-point rule (interior points), degree 2.
GAUSS_3 = _rule([(2.0 / 3.0, 1.0 / 6.0, 1.0 / 3.0)], 2)
#: Dunavant 6-point rule, degree 4.
GAUSS_6 = _rule([(0.108103018168070, 0.445948490915965, 0.223381589678011),
                 (0.816847572980459, 0.091576213509771, 0.109951743655322)], 4)
#: Dunavant 7-point rule, degree 5 (used for error norms and loads).
GAUSS_7 = _rule([(0.797426985353087, 0.101286507323456, 0.125939180544827),
                 (0.059715871789770, 0.470142064105115, 0.132394152788506)], 5,
                centroid=0.225)

QUADRATURES = {3: GAUSS_3, 6: GAUSS_6, 7: GAUSS_7}


def quadrature(points: int) -> TriangleQuadrature:
    """The rule with ``points`` points (3, 6 or 7)."""
    try:
        return QUADRATURES[int(points)]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"quadrature points must be one of {sorted(QUADRATURES)}, "
                         f"got {points!r}") from None


# ----------------------------------------------------------------------------- P2 shape functions


def p2_shape_functions(bary: np.ndarray) -> np.ndarray:
    """Values of the 6 P2 shape functions at barycentric points ``bary`` (..., 3) -> (..., 6)."""
    lam = np.asarray(bary, dtype=np.float64)
    l0, l1, l2 = lam[..., 0], lam[..., 1], lam[..., 2]
    return np.stack([l0 * (2 * l0 - 1), l1 * (2 * l1 - 1), l2 * (2 * l2 - 1),
                     4 * l0 * l1, 4 * l1 * l2, 4 * l2 * l0], axis=-1)


def p2_barycentric_derivatives(bary: np.ndarray) -> np.ndarray:
    """``dN_i / dL_k`` (..., 6, 3) of the P2 shape functions at barycentric points (..., 3)."""
    lam = np.asarray(bary, dtype=np.float64)
    out = np.zeros(lam.shape[:-1] + (6, 3))
    for i in range(3):
        out[..., i, i] = 4 * lam[..., i] - 1
    for e, (a, b) in enumerate(P2_EDGES):
        out[..., 3 + e, a] = 4 * lam[..., b]
        out[..., 3 + e, b] = 4 * lam[..., a]
    return out


def barycentric_gradients(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients ``dL_k/dX`` (m, 3, 2) [1/m] and signed areas (m,) [m^2] of triangles.

    ``corners`` is (m, 3, 2), counter-clockwise corner coordinates [y, z] [m].
    """
    p = np.asarray(corners, dtype=np.float64)
    y, z = p[:, :, 0], p[:, :, 1]
    two_a = (y[:, 1] - y[:, 0]) * (z[:, 2] - z[:, 0]) - (y[:, 2] - y[:, 0]) * (z[:, 1] - z[:, 0])
    b = np.roll(z, -1, axis=1) - np.roll(z, -2, axis=1)
    c = np.roll(y, -2, axis=1) - np.roll(y, -1, axis=1)
    return np.stack([b, c], axis=2) / two_a[:, None, None], 0.5 * two_a


def p2_shape_gradients(corners: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Physical gradients of the P2 shape functions at barycentric points.

    Parameters
    ----------
    corners : (m, 3, 2) array
        Counter-clockwise corners [m] (the affine map; mid-edge nodes at the midpoints).
    bary : (q, 3) array
        Barycentric points.

    Returns
    -------
    grad : (m, q, 6, 2) array
        ``grad[e, q, i] = [dN_i/dy, dN_i/dz]`` [1/m].
    area : (m,) array
        Signed areas [m^2].
    """
    dl, area = barycentric_gradients(corners)
    dn = p2_barycentric_derivatives(np.asarray(bary, dtype=np.float64))  # (q, 6, 3)
    return np.einsum("qik,ekd->eqid", dn, dl), area


def p2_strain_matrices(corners: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Strain-displacement matrices ``B`` (m, q, 3, 12) [1/m] at barycentric points.

    ``eps = [eps_yy, eps_zz, gamma_yz] = B u_e`` with ``u_e = [y0, z0, ..., y5, z5]``; also
    returns the signed areas (m,) [m^2].
    """
    grad, area = p2_shape_gradients(corners, bary)
    m, q = grad.shape[:2]
    bmat = np.zeros((m, q, 3, 12))
    bmat[:, :, 0, 0::2] = grad[..., 0]
    bmat[:, :, 1, 1::2] = grad[..., 1]
    bmat[:, :, 2, 0::2] = grad[..., 1]
    bmat[:, :, 2, 1::2] = grad[..., 0]
    return bmat, area


def p2_element_stiffness(corners: np.ndarray, dmat: np.ndarray, thickness: float,
                         points: int = 3) -> np.ndarray:
    """P2 element stiffness ``t * integral of B^T D B`` (m, 12, 12) [N/m].

    Parameters
    ----------
    corners : (m, 3, 2) array
        Counter-clockwise corners [m].
    dmat : (m, 3, 3) array
        Elasticity matrix of each element [Pa].
    thickness : float
        Slice thickness [m].
    points : {3, 6, 7}
        Quadrature points; every rule given is exact here (the integrand is quadratic).
    """
    rule = quadrature(points)
    bmat, area = p2_strain_matrices(corners, rule.points)
    w = thickness * area[:, None] * rule.weights[None, :]  # (m, q)
    db = np.matmul(np.asarray(dmat, float)[:, None], bmat)  # (m, q, 3, 12)
    wb = bmat * w[:, :, None, None]
    m = bmat.shape[0]
    # sum over points and strain components as one batched (12 x 3q) @ (3q x 12) product
    return np.matmul(wb.reshape(m, -1, 12).transpose(0, 2, 1), db.reshape(m, -1, 12))


def p2_scalar_mass(area: np.ndarray) -> np.ndarray:
    """Consistent P2 mass of a unit-density scalar field, ``integral of N_i N_j`` (m, 6, 6).

    Computed with the degree-4 rule (exact): ``A/180 * [[6, -1, -1, 0, -4, 0], ...]``.
    """
    n = p2_shape_functions(GAUSS_6.points)  # (q, 6)
    ref = np.einsum("q,qi,qj->ij", GAUSS_6.weights, n, n)
    return np.asarray(area, dtype=np.float64)[:, None, None] * ref[None]


def p2_lumped_mass_fractions() -> np.ndarray:
    """HRZ lumping of the consistent P2 mass: diagonal scaled to total 1, (6,) fractions.

    Equals :data:`P2_HRZ_FRACTIONS` (3/57 at corners, 16/57 at mid-edge nodes).
    """
    diag = np.diag(p2_scalar_mass(np.ones(1))[0])
    return diag / diag.sum()


def p2_interpolate(values: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Field at barycentric points from the 6 nodal values of elements.

    ``values`` (m, 6, k) nodal values, ``bary`` (q, 3) -> (m, q, k).
    """
    return np.einsum("qi,eik->eqk", p2_shape_functions(bary), np.asarray(values, float))


def barycentric_to_points(corners: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Physical coordinates (m, q, 2) [m] of barycentric points (q, 3) in triangles (m, 3, 2)."""
    return np.einsum("qk,ekd->eqd", np.asarray(bary, float), np.asarray(corners, float))


def quadratic_min_on_triangle(values: np.ndarray) -> float:
    """Exact minimum over its triangle of a quadratic field given by its 6 P2 nodal values.

    The field ``q = sum_i values[i] N_i(L)`` (nodes as :data:`P2_NODE_BARY`) is, in
    ``s = L1, t = L2``, ``c0 + c1 s + c2 t + c3 s^2 + c4 s t + c5 t^2``. A quadratic's
    minimum over the closed triangle is at a corner, at a critical point of one edge's
    restriction, or at the interior critical point when the Hessian is positive definite:
    all are evaluated. Used for the Jacobian determinant of a deformed P2 element, which is
    quadratic (``grad u`` is linear), so its 6 nodal values give it exactly. Plain arithmetic
    (this module stays numpy only); compiled for the kernels as
    :func:`.fem.quadratic_min_compiled` and :func:`.fem.quadratic_mins_on_triangles`.
    """
    v0, v1, v2, v3, v4, v5 = (values[0], values[1], values[2], values[3], values[4],
                              values[5])
    c0 = v0
    c3 = 2.0 * (v0 + v1 - 2.0 * v3)
    c1 = v1 - c0 - c3
    c5 = 2.0 * (v0 + v2 - 2.0 * v5)
    c2 = v2 - c0 - c5
    c4 = 4.0 * (v4 - c0 - 0.5 * c1 - 0.5 * c2 - 0.25 * c3 - 0.25 * c5)
    best = min(v0, v1, v2)
    if c3 > 0.0:  # edge t = 0
        x = -c1 / (2.0 * c3)
        if 0.0 < x < 1.0:
            best = min(best, c0 + c1 * x + c3 * x * x)
    if c5 > 0.0:  # edge s = 0
        x = -c2 / (2.0 * c5)
        if 0.0 < x < 1.0:
            best = min(best, c0 + c2 * x + c5 * x * x)
    a = c3 - c4 + c5  # edge s + t = 1, in s
    if a > 0.0:
        b = c1 - c2 + c4 - 2.0 * c5
        x = -b / (2.0 * a)
        if 0.0 < x < 1.0:
            best = min(best, (c0 + c2 + c5) + b * x + a * x * x)
    h = 4.0 * c3 * c5 - c4 * c4
    if c3 > 0.0 and h > 0.0:  # interior minimum
        s = (c4 * c2 - 2.0 * c5 * c1) / h
        t = (c4 * c1 - 2.0 * c3 * c2) / h
        if s > 0.0 and t > 0.0 and s + t < 1.0:
            best = min(best, c0 + c1 * s + c2 * t + c3 * s * s + c4 * s * t + c5 * t * t)
    return best
