"""Linear-elastic finite element model of a tissue slice: CST (default) or 6-node P2 triangles.

Formulation (see ``docs/fem.md``): small-strain linear elasticity in the y-z plane, plane strain
or plane stress, engineering shear strain ``gamma_yz = du_y/dz + du_z/dy``, strain vector
``[eps_yy, eps_zz, gamma_yz]``. Element DOFs are ordered ``[y1, z1, y2, z2, y3, z3]`` and node
``i`` of the mesh owns global DOFs ``2 i`` (y) and ``2 i + 1`` (z). The mass matrix is lumped
(each element's mass ``rho * A * t`` split in thirds to its nodes); damping is Rayleigh,
``C = alpha M + beta K`` (defaults ``alpha = 10 1/s``, ``beta = 0 s``).

Rigid elements (bone) are removed from the system; their nodes are fixed by the mesh. A node that
belongs to no deformable element is fixed too (it has neither mass nor stiffness). A model whose
supports leave a rigid-body motion free is refused with :class:`SingularModelError`.

:class:`P2TissueModel` is the same model with quadratic 6-node triangles (shape functions and
quadrature in :mod:`needle_planner.core.elements`), which does not lock as nu -> 0.5 in plane
strain where CST does; its mass is HRZ-lumped (``docs/fem.md``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numba
import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg

from needle_planner.core import elements as el
from needle_planner.core.errors import InvalidSceneError, NeedlePlannerError
from needle_planner.core.mesh import QuadraticMesh, TissueMesh, quadratic_mesh
from needle_planner.core.scene import MAX_THICKNESS

logger = logging.getLogger(__name__)

Plane = Literal["strain", "stress"]

#: An element whose area is at most this fraction of its longest edge squared is degenerate.
DEGENERATE_AREA_RATIO = 1e-12

#: :func:`~.elements.quadratic_min_on_triangle` compiled (the insertion kernels' P2 check)
quadratic_min_compiled = numba.njit(cache=True)(el.quadratic_min_on_triangle)


@numba.njit(cache=True)
def quadratic_mins_on_triangles(values: np.ndarray) -> np.ndarray:
    """:func:`~.elements.quadratic_min_on_triangle` of each row of ``values`` (m, 6) -> (m,)."""
    out = np.empty(values.shape[0])
    for e in range(values.shape[0]):
        out[e] = quadratic_min_compiled(values[e])
    return out

#: Largest accepted Young's modulus [Pa] (diamond is ~1.2e12 Pa); keeps D and K finite.
MAX_YOUNGS_MODULUS = 1e15
#: The low-rank (Woodbury) update of ``solve_static`` is dropped for a fresh factorization once
#: the changed free DOFs exceed this count.
MAX_LOW_RANK_DOFS = 400


class InvalidMaterialError(InvalidSceneError):
    """A material parameter is outside its physical range (E <= 0, nu outside (-1, 0.5), ...)."""


class DegenerateElementError(NeedlePlannerError):
    """A triangle has (near) zero or negative area, so its stiffness is undefined."""


class SingularModelError(NeedlePlannerError):
    """The supports leave a rigid-body motion free, so the stiffness matrix is singular."""


# ----------------------------------------------------------------------------- constitutive law


def lame_parameters(youngs_modulus: float, poisson_ratio: float) -> tuple[float, float]:
    """Lamé parameters ``(lambda, mu)`` [Pa] of an isotropic material.

    Parameters
    ----------
    youngs_modulus : float
        Young's modulus E [Pa], > 0.
    poisson_ratio : float
        Poisson ratio nu [-], in (-1, 0.5).
    """
    e, nu = _validate_material(youngs_modulus, poisson_ratio)
    lam = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = e / (2.0 * (1.0 + nu))
    return float(lam), float(mu)


def _validate_material(youngs_modulus, poisson_ratio, key: str = "material"):
    arrays = []
    for name, val in (("youngs_modulus", youngs_modulus), ("poisson_ratio", poisson_ratio)):
        try:
            if np.iscomplexobj(val):
                raise TypeError("complex")
            arrays.append(np.asarray(val, dtype=np.float64))
        except (TypeError, ValueError):
            raise InvalidMaterialError(f"{key}.{name}", val, "must be real numbers") from None
    e, nu = arrays
    bad_e = ~np.isfinite(e) | (e <= 0.0) | (e > MAX_YOUNGS_MODULUS)
    if np.any(bad_e):
        raise InvalidMaterialError(
            f"{key}.youngs_modulus", e[bad_e].ravel()[0] if e.ndim else float(e),
            f"Young's modulus must be a positive number <= {MAX_YOUNGS_MODULUS:g} Pa",
        )
    bad_nu = ~np.isfinite(nu) | (nu <= -1.0) | (nu >= 0.5)
    if np.any(bad_nu):
        raise InvalidMaterialError(
            f"{key}.poisson_ratio", nu[bad_nu].ravel()[0] if nu.ndim else float(nu),
            "Poisson ratio must lie in the open interval (-1, 0.5)",
        )
    return e, nu


def as_finite_float(value, key_path: str, error: type[NeedlePlannerError] = InvalidSceneError):
    """``float(value)`` for a real number, else ``error(key_path, value, ...)``.

    Strings, None, booleans, complex and non-finite values are refused with the documented error
    instead of a bare TypeError/ValueError.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)) \
            or isinstance(value, (complex, np.complexfloating)):
        raise error(key_path, value, "must be a real number")
    try:
        out = float(value)
    except (OverflowError, ValueError, TypeError):
        raise error(key_path, value, "must be a real number") from None
    if not np.isfinite(out):
        raise error(key_path, value, "must be finite")
    return out


def _validate_plane(plane: str) -> None:
    if plane not in ("strain", "stress"):
        raise InvalidSceneError("tissue.plane", plane, "plane must be 'strain' or 'stress'")


def constitutive_matrix(youngs_modulus, poisson_ratio, plane: Plane = "strain") -> np.ndarray:
    """Elasticity matrix D with ``sigma = D eps``, ``eps = [eps_yy, eps_zz, gamma_yz]``.

    Parameters
    ----------
    youngs_modulus : float or (m,) array
        Young's modulus E [Pa].
    poisson_ratio : float or (m,) array
        Poisson ratio nu [-].
    plane : {"strain", "stress"}
        Plane strain (thick slice, eps_xx = 0) or plane stress (thin slice, sigma_xx = 0).

    Returns
    -------
    (3, 3) array, or (m, 3, 3) for array input [Pa].
    """
    _validate_plane(plane)
    e, nu = _validate_material(youngs_modulus, poisson_ratio)
    scalar = e.ndim == 0 and nu.ndim == 0
    e, nu = np.broadcast_arrays(np.atleast_1d(e), np.atleast_1d(nu))
    d = np.zeros(e.shape + (3, 3))
    if plane == "strain":
        c = e / ((1.0 + nu) * (1.0 - 2.0 * nu))
        d[:, 0, 0] = d[:, 1, 1] = c * (1.0 - nu)
        d[:, 0, 1] = d[:, 1, 0] = c * nu
        d[:, 2, 2] = c * (1.0 - 2.0 * nu) / 2.0
    else:
        c = e / (1.0 - nu * nu)
        d[:, 0, 0] = d[:, 1, 1] = c
        d[:, 0, 1] = d[:, 1, 0] = c * nu
        d[:, 2, 2] = c * (1.0 - nu) / 2.0
    return d[0] if scalar else d


# ----------------------------------------------------------------------------- element kernels


def _signed_areas(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    p = nodes[elements]
    d1 = p[:, 1] - p[:, 0]
    d2 = p[:, 2] - p[:, 0]
    return 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def _check_areas(nodes: np.ndarray, elements: np.ndarray, area: np.ndarray, key: str) -> None:
    p = nodes[elements]
    edges = p - np.roll(p, -1, axis=1)
    longest2 = np.max(np.sum(edges * edges, axis=2), axis=1)
    bad = ~(area > DEGENERATE_AREA_RATIO * longest2)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise DegenerateElementError(
            f"{key}[{i}]", elements[i].tolist(),
            f"triangle has signed area {area[i]:.3e} m^2 (degenerate or clockwise); "
            f"{int(bad.sum())} such element(s)",
        )


def shape_gradients(nodes: np.ndarray, elements: np.ndarray, key: str = "mesh.elements"):
    """Gradients of the linear shape functions of each triangle.

    Returns
    -------
    grad : (m, 3, 2) array
        ``grad[e, i] = [dN_i/dy, dN_i/dz]`` [1/m].
    area : (m,) array
        Triangle areas [m^2].

    Raises
    ------
    DegenerateElementError
        If a triangle is clockwise or its area is <= ``DEGENERATE_AREA_RATIO`` times its
        longest edge squared.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    elements = np.asarray(elements, dtype=np.int64)
    area = _signed_areas(nodes, elements)
    _check_areas(nodes, elements, area, key)
    p = nodes[elements]
    y, z = p[:, :, 0], p[:, :, 1]
    # dN_i/dy = (z_j - z_k) / 2A, dN_i/dz = (y_k - y_j) / 2A with (i, j, k) cyclic.
    b = np.roll(z, -1, axis=1) - np.roll(z, -2, axis=1)
    c = np.roll(y, -2, axis=1) - np.roll(y, -1, axis=1)
    grad = np.stack([b, c], axis=2) / (2.0 * area)[:, None, None]
    return grad, area


def element_gradients(nodes: np.ndarray, elements: np.ndarray, key: str = "mesh.elements"):
    """Strain-displacement matrices of the CST elements.

    Parameters
    ----------
    nodes : (n, 2) array
        Node coordinates [y, z] [m].
    elements : (m, 3) int array
        Counter-clockwise node indices.

    Returns
    -------
    B : (m, 3, 6) array
        ``eps = B @ u_e`` with ``u_e = [y1, z1, y2, z2, y3, z3]`` [1/m].
    area : (m,) array
        Triangle areas [m^2].
    """
    grad, area = shape_gradients(nodes, elements, key)
    m = grad.shape[0]
    bmat = np.zeros((m, 3, 6))
    bmat[:, 0, 0::2] = grad[:, :, 0]
    bmat[:, 1, 1::2] = grad[:, :, 1]
    bmat[:, 2, 0::2] = grad[:, :, 1]
    bmat[:, 2, 1::2] = grad[:, :, 0]
    return bmat, area


@numba.njit(cache=True)
def _element_stiffness_kernel(p, dmat, thickness):  # pragma: no cover - compiled
    """CST stiffness ``t A B^T D B`` of each element (numba twin of the numpy version)."""
    m = p.shape[0]
    out = np.zeros((m, 6, 6))
    bm = np.zeros((3, 6))
    db = np.zeros((3, 6))
    for e in range(m):
        y1, z1 = p[e, 0, 0], p[e, 0, 1]
        y2, z2 = p[e, 1, 0], p[e, 1, 1]
        y3, z3 = p[e, 2, 0], p[e, 2, 1]
        two_a = (y2 - y1) * (z3 - z1) - (y3 - y1) * (z2 - z1)
        b = (z2 - z3, z3 - z1, z1 - z2)
        c = (y3 - y2, y1 - y3, y2 - y1)
        bm[:, :] = 0.0
        for i in range(3):
            bm[0, 2 * i] = b[i] / two_a
            bm[1, 2 * i + 1] = c[i] / two_a
            bm[2, 2 * i] = c[i] / two_a
            bm[2, 2 * i + 1] = b[i] / two_a
        for r in range(3):
            for j in range(6):
                s = 0.0
                for k in range(3):
                    s += dmat[e, r, k] * bm[k, j]
                db[r, j] = s
        w = thickness * 0.5 * two_a
        for i in range(6):
            for j in range(6):
                s = 0.0
                for k in range(3):
                    s += bm[k, i] * db[k, j]
                out[e, i, j] = w * s
    return out


def element_stiffness(
    nodes: np.ndarray,
    elements: np.ndarray,
    youngs_modulus,
    poisson_ratio,
    plane: Plane,
    thickness: float,
    *,
    backend: Literal["numba", "numpy"] = "numba",
) -> np.ndarray:
    """Element stiffness matrices ``t A B^T D B`` of CST elements.

    Parameters
    ----------
    nodes, elements : arrays
        Mesh coordinates [m] and CCW triangles.
    youngs_modulus, poisson_ratio : float or (m,) arrays
        Material of each element [Pa], [-].
    plane : {"strain", "stress"}
    thickness : float
        Slice thickness t [m].
    backend : {"numba", "numpy"}
        Compiled kernel or the vectorized numpy twin (same numbers to round-off).

    Returns
    -------
    (m, 6, 6) array [N/m].
    """
    thickness = _validate_thickness(thickness)
    elements = np.asarray(elements, dtype=np.int64)
    m = elements.shape[0]
    dmat = constitutive_matrix(
        np.broadcast_to(np.asarray(youngs_modulus, float), (m,)),
        np.broadcast_to(np.asarray(poisson_ratio, float), (m,)), plane,
    ).reshape(m, 3, 3)
    if backend == "numpy":
        bmat, area = element_gradients(nodes, elements)
        return thickness * area[:, None, None] * np.einsum("eki,ekl,elj->eij", bmat, dmat, bmat)
    if backend != "numba":
        raise InvalidSceneError("backend", backend, "backend must be 'numba' or 'numpy'")
    nodes = np.asarray(nodes, dtype=np.float64)
    _check_areas(nodes, elements, _signed_areas(nodes, elements), "mesh.elements")
    return _element_stiffness_kernel(np.ascontiguousarray(nodes[elements]), dmat, thickness)


def _validate_thickness(thickness: float) -> float:
    t = as_finite_float(thickness, "tissue.thickness")
    if not 0.0 < t <= MAX_THICKNESS:
        raise InvalidSceneError("tissue.thickness", thickness,
                                f"thickness must be > 0 and <= {MAX_THICKNESS:g} [m]")
    return t


def _element_dofs(elements: np.ndarray) -> np.ndarray:
    dofs = np.empty((elements.shape[0], 2 * elements.shape[1]), dtype=np.int64)
    dofs[:, 0::2] = 2 * elements
    dofs[:, 1::2] = 2 * elements + 1
    return dofs


def assemble_matrix(element_matrices: np.ndarray, elements: np.ndarray, n_nodes: int):
    """Assemble (m, 2k, 2k) element matrices of k-node elements (m, k) into a (2n, 2n) csr.

    COO -> CSR with duplicates summed (k = 3 for CST, 6 for P2).
    """
    dofs = _element_dofs(np.asarray(elements, dtype=np.int64))
    rows = np.broadcast_to(dofs[:, :, None], element_matrices.shape).ravel()
    cols = np.broadcast_to(dofs[:, None, :], element_matrices.shape).ravel()
    n = 2 * n_nodes
    return scipy.sparse.coo_matrix(
        (element_matrices.ravel(), (rows, cols)), shape=(n, n)
    ).tocsr()


def assemble_stiffness(
    nodes, elements, youngs_modulus, poisson_ratio, plane: Plane, thickness: float
):
    """Global stiffness matrix (2n, 2n) csr [N/m] of a CST mesh (no supports applied)."""
    ke = element_stiffness(nodes, elements, youngs_modulus, poisson_ratio, plane, thickness)
    return assemble_matrix(ke, elements, np.asarray(nodes).shape[0])


def lumped_mass(nodes, elements, density, thickness: float) -> np.ndarray:
    """Lumped nodal mass (2n,) [kg]: each element's ``rho A t`` split in thirds, both DOFs."""
    thickness = _validate_thickness(thickness)
    nodes = np.asarray(nodes, dtype=np.float64)
    elements = np.asarray(elements, dtype=np.int64)
    rho = np.broadcast_to(np.asarray(density, dtype=np.float64), (elements.shape[0],))
    if np.any(~np.isfinite(rho) | (rho <= 0.0)):
        bad = rho[~np.isfinite(rho) | (rho <= 0.0)][0]
        raise InvalidMaterialError("material.density", float(bad), "density must be > 0")
    area = np.abs(_signed_areas(nodes, elements))
    element_third = rho * area * thickness / 3.0
    if np.any(element_third <= 0.0) or not np.all(np.isfinite(element_third)):
        bad = float(rho[(element_third <= 0.0) | ~np.isfinite(element_third)][0])
        raise InvalidMaterialError("material.density", bad, "density gives element masses "
                                   "that underflow or overflow in floating point [kg/m^3]")
    node_mass = np.bincount(
        elements.ravel(), weights=np.repeat(element_third, 3), minlength=nodes.shape[0],
    )
    return np.repeat(node_mass, 2)


def rigid_body_modes(nodes: np.ndarray) -> np.ndarray:
    """(2n, 3) displacement fields of the rigid motions: y-, z-translation, rotation about 0."""
    nodes = np.asarray(nodes, dtype=np.float64)
    n = nodes.shape[0]
    r = np.zeros((2 * n, 3))
    r[0::2, 0] = 1.0
    r[1::2, 1] = 1.0
    r[0::2, 2] = -nodes[:, 1]
    r[1::2, 2] = nodes[:, 0]
    return r


def check_rigid_supports(nodes: np.ndarray, elements: np.ndarray, fixed_dofs: np.ndarray) -> None:
    """Refuse supports that leave a rigid-body motion of a piece of tissue free.

    Parameters
    ----------
    nodes : (n, 2) array
        Node coordinates [m].
    elements : (a, k) int array
        The deformable elements (k = 3 corner nodes, or 6 for P2).
    fixed_dofs : int array
        DOFs held at zero.

    Raises
    ------
    SingularModelError
        If, for a connected piece of the elements, the rigid modes restricted to its fixed DOFs
        have rank < 3.
    """
    elements = np.asarray(elements, dtype=np.int64)
    nodes = np.asarray(nodes, dtype=np.float64)
    n, k = nodes.shape[0], elements.shape[1]
    rows = np.repeat(elements, k, axis=1).ravel()
    cols = np.tile(elements, (1, k)).ravel()
    graph = scipy.sparse.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    n_comp, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    used = np.zeros(n, dtype=bool)
    used[elements.ravel()] = True
    modes = rigid_body_modes(nodes)
    fixed = np.zeros(2 * n, dtype=bool)
    fixed[fixed_dofs] = True
    for comp in np.unique(label[used]):
        in_comp = np.repeat(label == comp, 2)
        nodes_c = nodes[label == comp]
        scale = max(float(np.ptp(nodes_c, axis=0).max()), 1e-300)
        r = modes[in_comp & fixed].copy()
        r[:, 2] /= scale
        rank = np.linalg.matrix_rank(r, tol=1e-9) if r.size else 0
        if rank < 3:
            raise SingularModelError(
                "mesh.fixed_nodes", int(fixed[in_comp].sum()),
                f"the fixed DOFs leave {3 - rank} rigid-body motion(s) of a tissue piece of "
                f"{int((label == comp).sum())} nodes free (stiffness matrix singular); fix "
                "an edge or at least two non-coincident nodes",
            )


# ----------------------------------------------------------------------------- solvers


def spd_splu(matrix) -> scipy.sparse.linalg.SuperLU:
    """``splu`` of a sparse symmetric positive definite matrix.

    Symmetric mode (minimum degree on A^T + A, diagonal pivots) keeps about half the fill of the
    default COLAMD ordering on CST stiffness matrices, so solves are faster (``docs/fem.md``);
    diagonal pivoting is stable for SPD matrices.
    """
    return scipy.sparse.linalg.splu(
        scipy.sparse.csc_matrix(matrix), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
        options={"SymmetricMode": True},
    )


class _FactorizedSolver:
    """``splu`` factorization of a sparse SPD matrix, optionally with a low-rank correction.

    After a local change ``A_new = A_0 + P D P^T`` (P selects the changed DOFs ``c``), solves use
    the Woodbury identity in the form that needs no inverse of D:
    ``A_new^-1 b = x0 - Z (I + D Z_c)^-1 D x0_c`` with ``x0 = A_0^-1 b``, ``Z = A_0^-1 P``.
    """

    def __init__(self, matrix: scipy.sparse.csr_matrix):
        self.base = matrix.tocsc()
        self.lu = spd_splu(self.base)
        self.changed = np.zeros(0, dtype=np.int64)
        self.z = np.zeros((matrix.shape[0], 0))
        self.capacitance = None
        self.delta = None

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = self.lu.solve(np.ascontiguousarray(b))
        if self.capacitance is None:
            return x
        c = self.changed
        rhs = self.delta @ x[c]
        y = scipy.linalg.lu_solve(self.capacitance, rhs)
        return x - self.z @ y

    def updated(self, new_matrix: scipy.sparse.csr_matrix, changed: np.ndarray):
        """A solver of ``new_matrix``, which differs from this one's in rows/cols ``changed``."""
        c = np.union1d(self.changed, changed).astype(np.int64)
        if c.size > MAX_LOW_RANK_DOFS:
            return _FactorizedSolver(new_matrix)
        out = object.__new__(_FactorizedSolver)
        out.base, out.lu = self.base, self.lu
        # Reuse the columns of Z already computed, solve only for the new DOFs.
        new = np.setdiff1d(c, self.changed)
        z = np.empty((self.base.shape[0], c.size))
        pos_old = np.searchsorted(c, self.changed)
        pos_new = np.searchsorted(c, new)
        z[:, pos_old] = self.z
        if new.size:
            e = np.zeros((self.base.shape[0], new.size))
            e[new, np.arange(new.size)] = 1.0
            z[:, pos_new] = self.lu.solve(e)
        delta = (new_matrix[c][:, c] - self.base[c][:, c]).toarray()
        out.changed, out.z, out.delta = c, z, delta
        out.capacitance = scipy.linalg.lu_factor(np.eye(c.size) + delta @ z[c])
        return out


# ----------------------------------------------------------------------------- the model


def fixed_dof_mask(fixed_nodes: np.ndarray, active_elements: np.ndarray,
                   fixed_dofs: Any = None) -> np.ndarray:
    """Boolean (2n,) mask of the DOFs held at zero.

    The DOFs of ``fixed_nodes`` (or the explicit ``fixed_dofs`` indices, checked by name),
    plus every DOF of a node no active (deformable) element uses.
    """
    n = int(fixed_nodes.shape[0])
    used = np.zeros(n, dtype=bool)
    used[np.asarray(active_elements).ravel()] = True
    if fixed_dofs is None:
        fixed = np.repeat(fixed_nodes, 2)
    else:
        try:
            idx = np.asarray(fixed_dofs, dtype=np.int64).ravel()
        except (TypeError, ValueError):
            raise NeedlePlannerError("fixed_dofs", fixed_dofs, "need DOF indices") from None
        if idx.size and (idx.min() < 0 or idx.max() >= 2 * n):
            raise NeedlePlannerError("fixed_dofs", fixed_dofs,
                                     f"DOF indices must lie in [0, {2 * n})")
        fixed = np.zeros(2 * n, dtype=bool)
        fixed[idx] = True
    return fixed | np.repeat(~used, 2)


class _FreeDofModel:
    """The parts every tissue model (CST, P2) computes the same way.

    From its ``K``, ``K_ff``, ``mass``, ``free_dofs`` and ``_cache``: the DOF vectors (2N
    entries: N nodes of the model, corners and mid-edge nodes for P2), the energies and the
    cached factorization.
    """

    @property
    def n_dofs(self) -> int:
        """Number of DOFs 2N."""
        return int(self.K.shape[0])

    def expand(self, u_free: np.ndarray) -> np.ndarray:
        """Full-length (2N, ...) array from free-DOF values (zeros on fixed DOFs)."""
        u_free = np.asarray(u_free, dtype=np.float64)
        out = np.zeros((self.n_dofs,) + u_free.shape[1:])
        out[self.free_dofs] = u_free
        return out

    def restrict(self, u: np.ndarray) -> np.ndarray:
        """Free-DOF part of a full-length array."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape[0] != self.n_dofs:
            raise NeedlePlannerError("u", u.shape, f"expected leading size {self.n_dofs}")
        return u[self.free_dofs]

    @property
    def mass_free(self) -> np.ndarray:
        """Lumped masses of the free DOFs [kg]."""
        return self.mass[self.free_dofs]

    def strain_energy(self, u: np.ndarray) -> float:
        """``0.5 u^T K u`` [J] (fixed DOFs count as zero)."""
        uf = self.restrict(u)
        return 0.5 * float(uf @ (self.K_ff @ uf))

    def kinetic_energy(self, v: np.ndarray) -> float:
        """``0.5 v^T M v`` [J] over the free DOFs."""
        vf = self.restrict(v)
        return 0.5 * float(np.sum(self.mass_free * vf * vf))

    def internal_force(self, u: np.ndarray) -> np.ndarray:
        """Elastic nodal force ``K u`` (2N,) [N] of a full displacement (fixed DOFs included)."""
        return self.K @ np.asarray(u, dtype=np.float64)

    def static_solver(self) -> _FactorizedSolver:
        """The factorization of ``K_ff`` the static solves use (built once, then cached).

        Its ``lu`` is SuperLU's symmetric-mode factorization (:func:`spd_splu`); after a
        low-rank update its ``capacitance`` is set (:meth:`_FactorizedSolver.updated`).
        """
        solver = self._cache.get("static")
        if solver is None:
            solver = _FactorizedSolver(self.K_ff)
            self._cache["static"] = solver
        return solver


@dataclass(frozen=True, eq=False)
class TissueModel(_FreeDofModel):
    """Linear-elastic CST model of a tissue mesh (material frame), with supports and damping.

    Use :meth:`from_mesh`. Vectors are full-length (2n) unless named ``*_free``; forces on fixed
    DOFs are ignored and displacements of fixed DOFs are zero.
    """

    mesh: TissueMesh  # the mesh (nodes may differ from the input after moved_node)
    plane: str  # "strain" or "stress"
    thickness: float  # slice thickness [m]
    K: scipy.sparse.csr_matrix  # (2n, 2n) full stiffness of the deformable elements [N/m]
    mass: np.ndarray  # (2n,) lumped nodal masses [kg]
    free_dofs: np.ndarray  # (f,) int64, DOFs that move
    fixed_dofs: np.ndarray  # (2n - f,) int64, DOFs held at zero
    K_ff: scipy.sparse.csr_matrix  # (f, f) stiffness restricted to free DOFs [N/m]
    rayleigh_alpha: float  # mass-proportional damping [1/s]
    rayleigh_beta: float  # stiffness-proportional damping [s]
    active_elements: np.ndarray  # (a,) int64, indices of the deformable (non-rigid) elements
    element_matrices: np.ndarray  # (a, 6, 6) stiffness of each active element [N/m]
    element_D: np.ndarray  # (m, 3, 3) elasticity matrix per element (zeros if rigid) [Pa]
    grad: np.ndarray  # (m, 3, 2) shape function gradients [1/m]
    area: np.ndarray  # (m,) reference element areas [m^2]
    # Cached factorizations; init=False so dataclasses.replace() never carries a stale one.
    _cache: dict = field(default_factory=dict, repr=False, init=False)

    element = "cst"  # the element kind (class constant; see P2TissueModel for "p2")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mesh(
        cls,
        mesh: TissueMesh,
        plane: Plane = "strain",
        thickness: float = 0.01,
        *,
        rayleigh_alpha: float = 10.0,
        rayleigh_beta: float = 0.0,
        fixed_dofs: np.ndarray | None = None,
    ) -> TissueModel:
        """Assemble the model of ``mesh``.

        Parameters
        ----------
        mesh : TissueMesh
        plane : {"strain", "stress"}
        thickness : float
            Slice thickness [m].
        rayleigh_alpha : float
            Mass-proportional damping [1/s] (default 10).
        rayleigh_beta : float
            Stiffness-proportional damping [s] (default 0).
        fixed_dofs : int array, optional
            DOF indices to hold fixed instead of both DOFs of ``mesh.fixed_nodes`` (e.g. roller
            supports). Nodes touching no deformable element are fixed in any case.

        Raises
        ------
        InvalidMaterialError, DegenerateElementError, SingularModelError
        """
        _validate_plane(plane)
        thickness = _validate_thickness(thickness)
        for key, val in (("simulation.rayleigh_alpha", rayleigh_alpha),
                         ("simulation.rayleigh_beta", rayleigh_beta)):
            if as_finite_float(val, key) < 0.0:
                raise InvalidSceneError(key, val, "Rayleigh coefficients must be finite, >= 0")
        nodes = np.asarray(mesh.nodes, dtype=np.float64)
        elements = np.asarray(mesh.elements, dtype=np.int64)
        n = nodes.shape[0]
        rigid = np.asarray(mesh.rigid_elements, dtype=bool)
        active = np.flatnonzero(~rigid)
        if active.size == 0:
            raise SingularModelError("mesh.rigid_elements", int(rigid.sum()),
                                     "every element is rigid: nothing can deform")
        grad, area = shape_gradients(nodes, elements)
        e_act, nu_act = _validate_material(
            mesh.youngs_modulus[active], mesh.poisson_ratio[active], "tissue.material")
        d_all = np.zeros((elements.shape[0], 3, 3))
        d_all[active] = constitutive_matrix(e_act, nu_act, plane).reshape(-1, 3, 3)
        ke = _element_stiffness_kernel(
            np.ascontiguousarray(nodes[elements[active]]), d_all[active], thickness)
        k_full = assemble_matrix(ke, elements[active], n)
        mass = lumped_mass(nodes, elements[active], mesh.density[active], thickness)

        fixed = fixed_dof_mask(np.asarray(mesh.fixed_nodes, dtype=bool), elements[active],
                               fixed_dofs)
        model = cls._build(mesh, plane, thickness, k_full, mass, fixed, float(rayleigh_alpha),
                           float(rayleigh_beta), active, ke, d_all, grad, area)
        model._check_supports()
        logger.debug("TissueModel: %d nodes, %d active elements, %d free DOFs",
                     n, active.size, model.free_dofs.size)
        return model

    @classmethod
    def _build(cls, mesh, plane, thickness, k_full, mass, fixed, alpha, beta, active, ke,
               d_all, grad, area) -> TissueModel:
        free = np.flatnonzero(~fixed)
        k_ff = k_full[free][:, free].tocsr()
        return cls(mesh=mesh, plane=plane, thickness=thickness, K=k_full, mass=mass,
                   free_dofs=free, fixed_dofs=np.flatnonzero(fixed), K_ff=k_ff,
                   rayleigh_alpha=float(alpha), rayleigh_beta=float(beta),
                   active_elements=active, element_matrices=ke, element_D=d_all,
                   grad=grad, area=area)

    def _check_supports(self) -> None:
        """Each connected piece of deformable tissue must have its 3 rigid motions blocked."""
        check_rigid_supports(self.mesh.nodes, np.asarray(self.mesh.elements)[self.active_elements],
                             self.fixed_dofs)

    # ------------------------------------------------------------------ vectors
    @property
    def K_free(self) -> scipy.sparse.csr_matrix:  # noqa: N802 - math name, as K_ff
        """Alias of ``K_ff`` (the name used in ``docs/design.md``)."""
        return self.K_ff

    # ------------------------------------------------------------------ energies, fields
    def _grad_u(self, u: np.ndarray, elements: np.ndarray | None = None) -> np.ndarray:
        idx = slice(None) if elements is None else np.asarray(elements, dtype=np.int64)
        ue = np.asarray(u, dtype=np.float64).reshape(-1, 2)[self.mesh.elements[idx]]  # (k,3,2)
        return np.einsum("eia,eib->eab", ue, self.grad[idx])  # du_a / dX_b

    def element_strain(self, u: np.ndarray) -> np.ndarray:
        """Small strain ``[eps_yy, eps_zz, gamma_yz]`` of every element (m, 3) [-]."""
        g = self._grad_u(u)
        return np.stack([g[:, 0, 0], g[:, 1, 1], g[:, 0, 1] + g[:, 1, 0]], axis=1)

    def element_stress(self, u: np.ndarray) -> np.ndarray:
        """In-plane stress ``[s_yy, s_zz, s_yz]`` (m, 3) [Pa]; zero in rigid elements."""
        return np.einsum("eij,ej->ei", self.element_D, self.element_strain(u))

    def deformation_gradient(self, u: np.ndarray, elements: np.ndarray | None = None):
        """Deformation gradient ``F = I + du/dX`` (k, 2, 2) of the given (or all) elements."""
        return np.eye(2) + self._grad_u(u, elements)

    def element_areas_deformed(self, u: np.ndarray) -> np.ndarray:
        """Signed areas (m,) [m^2] of the triangles of ``x = X + u`` (<= 0 means inverted)."""
        x = self.mesh.nodes + np.asarray(u, dtype=np.float64).reshape(-1, 2)
        return _signed_areas(x, self.mesh.elements)

    def inverted_elements(self, u: np.ndarray) -> np.ndarray:
        """Boolean (m,) mask of elements whose deformed signed area is <= 0."""
        return self.element_areas_deformed(u) <= 0.0

    # ------------------------------------------------------------------ static solves
    def solve_static(self, force: np.ndarray) -> np.ndarray:
        """Equilibrium displacement ``u`` (2n,) or (2n, k) of ``K u = f`` [m].

        The factorization of ``K_ff`` is computed once and reused (a model made by
        :func:`moved_node` reuses its parent's through a low-rank update).
        """
        f = np.asarray(force, dtype=np.float64)
        if f.shape[0] != self.n_dofs or not np.all(np.isfinite(f)):
            raise NeedlePlannerError("force", f.shape, f"need finite ({self.n_dofs}, ...) force")
        return self.expand(self.static_solver().solve(f[self.free_dofs]))

    # ------------------------------------------------------------------ local changes
    def moved_node(self, node: int, new_position) -> TissueModel:
        """Model with node ``node`` moved to ``new_position`` [y, z] [m] in the material frame.

        Only the elements around the node are recomputed and patched into K, the mass and the
        element data; the static factorization is carried over by a low-rank (Woodbury) update
        (see ``docs/fem.md`` for the measured alternatives).
        """
        return moved_node(self, node, new_position)


def moved_node(model: TissueModel, node: int, new_position) -> TissueModel:
    """See :meth:`TissueModel.moved_node`."""
    mesh = model.mesh
    node = int(node)
    if not 0 <= node < mesh.n_nodes:
        raise NeedlePlannerError("node", node, f"node index outside [0, {mesh.n_nodes})")
    pos = np.asarray(new_position, dtype=np.float64)
    if pos.shape != (2,) or not np.all(np.isfinite(pos)):
        raise NeedlePlannerError("new_position", new_position, "need a finite [y, z] point")
    nodes = mesh.nodes.copy()
    nodes[node] = pos
    touched = np.flatnonzero(np.any(mesh.elements == node, axis=1))
    grad_t, area_t = shape_gradients(nodes, mesh.elements[touched])
    grad = model.grad.copy()
    area = model.area.copy()
    grad[touched], area[touched] = grad_t, area_t

    pos_in_active = np.searchsorted(model.active_elements, touched)
    is_active = (pos_in_active < model.active_elements.size) & (
        model.active_elements[np.minimum(pos_in_active, model.active_elements.size - 1)]
        == touched)
    act_t = touched[is_active]
    act_pos = pos_in_active[is_active]
    ke = model.element_matrices.copy()
    k_full, mass = model.K, model.mass
    if act_t.size:
        elems = mesh.elements[act_t]
        new_ke = _element_stiffness_kernel(
            np.ascontiguousarray(nodes[elems]), model.element_D[act_t], model.thickness)
        dk = assemble_matrix(new_ke - ke[act_pos], elems, mesh.n_nodes)
        ke[act_pos] = new_ke
        k_full = (model.K + dk).tocsr()
        k_full.sort_indices()
        rho = mesh.density[act_t]
        old_a = np.abs(_signed_areas(mesh.nodes, elems))
        dm = np.bincount(elems.ravel(), weights=np.repeat(
            rho * (area_t[is_active] - old_a) * model.thickness / 3.0, 3),
            minlength=mesh.n_nodes)
        mass = model.mass + np.repeat(dm, 2)
    new_mesh = replace(mesh, nodes=nodes)
    fixed = np.zeros(model.n_dofs, dtype=bool)
    fixed[model.fixed_dofs] = True
    out = TissueModel._build(new_mesh, model.plane, model.thickness, k_full, mass, fixed,
                             model.rayleigh_alpha, model.rayleigh_beta, model.active_elements,
                             ke, model.element_D, grad, area)
    solver = model._cache.get("static")
    if solver is not None and act_t.size:
        changed_nodes = np.unique(mesh.elements[act_t])
        changed = np.concatenate([2 * changed_nodes, 2 * changed_nodes + 1])
        changed_free = np.flatnonzero(np.isin(out.free_dofs, changed))
        out._cache["static"] = solver.updated(out.K_ff, changed_free)
    elif solver is not None:
        out._cache["static"] = solver
    return out


# ----------------------------------------------------------------------------- quadratic (P2)


def _corners(nodes: np.ndarray, elements: np.ndarray, key: str) -> np.ndarray:
    nodes = np.asarray(nodes, dtype=np.float64)
    corners = np.asarray(elements, dtype=np.int64)[:, :3]
    _check_areas(nodes, corners, _signed_areas(nodes, corners), key)
    return np.ascontiguousarray(nodes[corners])


def element_stiffness_p2(
    nodes: np.ndarray,
    elements: np.ndarray,
    youngs_modulus,
    poisson_ratio,
    plane: Plane,
    thickness: float,
    *,
    quadrature_points: int = 3,
) -> np.ndarray:
    """Element stiffness matrices ``t * integral of B^T D B`` of 6-node (P2) triangles.

    Parameters
    ----------
    nodes : (N, 2) array
        Node coordinates (corners and mid-edge nodes) [m].
    elements : (m, 6) int array
        Counter-clockwise corners, then the midpoints of edges (0, 1), (1, 2), (2, 0)
        (see :mod:`needle_planner.core.elements`); the map uses the corners (straight sides).
    youngs_modulus, poisson_ratio : float or (m,) arrays
        Material of each element [Pa], [-].
    plane : {"strain", "stress"}
    thickness : float
        Slice thickness t [m].
    quadrature_points : {3, 6, 7}
        Gauss rule; all are exact for straight-sided P2 (integrand of degree 2).

    Returns
    -------
    (m, 12, 12) array [N/m], DOFs ``[y0, z0, ..., y5, z5]``.
    """
    thickness = _validate_thickness(thickness)
    elements = np.asarray(elements, dtype=np.int64)
    m = elements.shape[0]
    dmat = constitutive_matrix(
        np.broadcast_to(np.asarray(youngs_modulus, float), (m,)),
        np.broadcast_to(np.asarray(poisson_ratio, float), (m,)), plane,
    ).reshape(m, 3, 3)
    corners = _corners(nodes, elements, "mesh.elements")
    return el.p2_element_stiffness(corners, dmat, thickness, quadrature_points)


def assemble_stiffness_p2(
    nodes, elements, youngs_modulus, poisson_ratio, plane: Plane, thickness: float
):
    """Global stiffness matrix (2N, 2N) csr [N/m] of a P2 mesh (no supports applied)."""
    ke = element_stiffness_p2(nodes, elements, youngs_modulus, poisson_ratio, plane, thickness)
    return assemble_matrix(ke, elements, np.asarray(nodes).shape[0])


def element_lumped_mass_p2(nodes, elements, density, thickness: float) -> np.ndarray:
    """HRZ-lumped mass of each P2 element per DOF (m, 12) [kg], all entries > 0.

    ``rho A t * 3/57`` on both DOFs of each corner, ``rho A t * 16/57`` on each mid-edge node
    (the consistent diagonal scaled to the element mass; the row sum would give the corners 0).
    """
    thickness = _validate_thickness(thickness)
    elements = np.asarray(elements, dtype=np.int64)
    rho = np.broadcast_to(np.asarray(density, dtype=np.float64), (elements.shape[0],))
    bad = ~np.isfinite(rho) | (rho <= 0.0)
    if np.any(bad):
        raise InvalidMaterialError("material.density", float(rho[bad][0]), "density must be > 0")
    area = np.abs(_signed_areas(np.asarray(nodes, np.float64), elements[:, :3]))
    node_mass = (rho * area * thickness)[:, None] * el.P2_HRZ_FRACTIONS[None, :]
    if np.any(node_mass <= 0.0) or not np.all(np.isfinite(node_mass)):
        i = int(np.flatnonzero(np.any((node_mass <= 0.0) | ~np.isfinite(node_mass), axis=1))[0])
        raise InvalidMaterialError("material.density", float(rho[i]), "density gives element "
                                   "masses that underflow or overflow in floating point "
                                   "[kg/m^3]")
    return np.repeat(node_mass, 2, axis=1)


def lumped_mass_p2(nodes, elements, density, thickness: float) -> np.ndarray:
    """HRZ-lumped nodal mass (2N,) [kg] of a P2 mesh; total ``sum rho A t``, every entry > 0.

    Nodes that belong to no element get 0 (the model fixes them).
    """
    me = element_lumped_mass_p2(nodes, elements, density, thickness)
    dofs = _element_dofs(np.asarray(elements, dtype=np.int64))
    return np.bincount(dofs.ravel(), weights=me.ravel(), minlength=2 * np.asarray(nodes).shape[0])


@dataclass(frozen=True, eq=False)
class P2TissueModel(_FreeDofModel):
    """Linear-elastic model of a tissue mesh with 6-node quadratic triangles (P2).

    Same model, supports and damping as :class:`TissueModel` (CST, the default element), with
    the DOFs of :class:`~needle_planner.core.mesh.QuadraticMesh`: node ``i`` of ``quadratic``
    owns DOFs ``2 i``, ``2 i + 1``; the first ``mesh.n_nodes`` nodes are the corner nodes of
    ``mesh``. The mass is HRZ-lumped (positive). Vectors are full-length (2N) unless named
    ``*_free``; use :meth:`from_mesh`.
    """

    mesh: TissueMesh  # the 3-node mesh (materials, regions, boundary)
    quadratic: QuadraticMesh  # its 6-node connectivity
    plane: str  # "strain" or "stress"
    thickness: float  # slice thickness [m]
    K: scipy.sparse.csr_matrix  # (2N, 2N) full stiffness of the deformable elements [N/m]
    mass: np.ndarray  # (2N,) HRZ-lumped nodal masses [kg]
    free_dofs: np.ndarray  # (f,) int64, DOFs that move
    fixed_dofs: np.ndarray  # (2N - f,) int64, DOFs held at zero
    K_ff: scipy.sparse.csr_matrix  # (f, f) stiffness restricted to free DOFs [N/m]
    rayleigh_alpha: float  # mass-proportional damping [1/s]
    rayleigh_beta: float  # stiffness-proportional damping [s]
    active_elements: np.ndarray  # (a,) int64, indices of the deformable (non-rigid) elements
    element_matrices: np.ndarray  # (a, 12, 12) stiffness of each active element [N/m]
    element_mass: np.ndarray  # (a, 12) HRZ-lumped mass of each active element per DOF [kg]
    element_D: np.ndarray  # (m, 3, 3) elasticity matrix per element (zeros if rigid) [Pa]
    area: np.ndarray  # (m,) reference element areas [m^2]
    _cache: dict = field(default_factory=dict, repr=False, init=False)

    element = "p2"

    @classmethod
    def from_mesh(
        cls,
        mesh: TissueMesh,
        plane: Plane = "strain",
        thickness: float = 0.01,
        *,
        rayleigh_alpha: float = 10.0,
        rayleigh_beta: float = 0.0,
        fixed_dofs: np.ndarray | None = None,
        quadrature_points: int = 3,
    ) -> P2TissueModel:
        """Assemble the P2 model of ``mesh`` (arguments as :meth:`TissueModel.from_mesh`).

        ``fixed_dofs`` are DOF indices of the quadratic mesh (2N); by default both DOFs of
        ``quadratic_mesh(mesh).fixed_nodes`` (fixed corners, mid-edge nodes of fixed boundary
        edges and of rigid elements). ``quadrature_points`` picks the Gauss rule (3, 6 or 7;
        all exact for the stiffness).

        Raises
        ------
        InvalidMaterialError, DegenerateElementError, SingularModelError
        """
        _validate_plane(plane)
        thickness = _validate_thickness(thickness)
        for key, val in (("simulation.rayleigh_alpha", rayleigh_alpha),
                         ("simulation.rayleigh_beta", rayleigh_beta)):
            if as_finite_float(val, key) < 0.0:
                raise InvalidSceneError(key, val, "Rayleigh coefficients must be finite, >= 0")
        quad = quadratic_mesh(mesh)
        nodes, elements = quad.nodes, quad.elements
        n = quad.n_nodes
        rigid = np.asarray(mesh.rigid_elements, dtype=bool)
        active = np.flatnonzero(~rigid)
        if active.size == 0:
            raise SingularModelError("mesh.rigid_elements", int(rigid.sum()),
                                     "every element is rigid: nothing can deform")
        _, area = shape_gradients(mesh.nodes, mesh.elements)
        e_act, nu_act = _validate_material(
            mesh.youngs_modulus[active], mesh.poisson_ratio[active], "tissue.material")
        d_all = np.zeros((elements.shape[0], 3, 3))
        d_all[active] = constitutive_matrix(e_act, nu_act, plane).reshape(-1, 3, 3)
        ke = el.p2_element_stiffness(np.ascontiguousarray(nodes[elements[active, :3]]),
                                     d_all[active], thickness, quadrature_points)
        k_full = assemble_matrix(ke, elements[active], n)
        me = element_lumped_mass_p2(nodes, elements[active], mesh.density[active], thickness)
        dofs = _element_dofs(elements[active])
        mass = np.bincount(dofs.ravel(), weights=me.ravel(), minlength=2 * n)

        fixed = fixed_dof_mask(np.asarray(quad.fixed_nodes, dtype=bool), elements[active],
                               fixed_dofs)
        free = np.flatnonzero(~fixed)
        model = cls(mesh=mesh, quadratic=quad, plane=plane, thickness=thickness, K=k_full,
                    mass=mass, free_dofs=free, fixed_dofs=np.flatnonzero(fixed),
                    K_ff=k_full[free][:, free].tocsr(), rayleigh_alpha=float(rayleigh_alpha),
                    rayleigh_beta=float(rayleigh_beta), active_elements=active,
                    element_matrices=ke, element_mass=me, element_D=d_all, area=area)
        check_rigid_supports(nodes, elements[active], model.fixed_dofs)
        logger.debug("P2TissueModel: %d nodes, %d active elements, %d free DOFs",
                     n, active.size, free.size)
        return model

    # ------------------------------------------------------------------ vectors
    # ------------------------------------------------------------------ energies, fields
    def displacement_at(self, u: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Displacement (m, q, 2) [m] at barycentric points (q, 3) of every element."""
        ue = np.asarray(u, dtype=np.float64).reshape(-1, 2)[self.quadratic.elements]
        return el.p2_interpolate(ue, bary)

    def strain_at(self, u: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Strain ``[eps_yy, eps_zz, gamma_yz]`` (m, q, 3) [-] at barycentric points (q, 3)."""
        corners = self.quadratic.nodes[self.quadratic.elements[:, :3]]
        bmat, _ = el.p2_strain_matrices(corners, bary)
        ue = np.asarray(u, dtype=np.float64).reshape(-1, 2)[self.quadratic.elements]
        return np.einsum("eqkj,ej->eqk", bmat, ue.reshape(ue.shape[0], 12))

    def stress_at(self, u: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """In-plane stress ``[s_yy, s_zz, s_yz]`` (m, q, 3) [Pa]; zero in rigid elements."""
        return np.einsum("eij,eqj->eqi", self.element_D, self.strain_at(u, bary))

    def deformation_gradient_at(self, u: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """``F = I + du/dX`` (m, q, 2, 2) at barycentric points (q, 3) of every element."""
        corners = self.quadratic.nodes[self.quadratic.elements[:, :3]]
        grad, _ = el.p2_shape_gradients(corners, bary)  # (m, q, 6, 2)
        ue = np.asarray(u, dtype=np.float64).reshape(-1, 2)[self.quadratic.elements]
        return np.eye(2) + np.einsum("eia,eqib->eqab", ue, grad)

    def inverted_elements(self, u: np.ndarray) -> np.ndarray:
        """Boolean (m,) mask of elements whose deformed (curved) map folds.

        A deformed P2 element is curved and its map is the element: its corner triangle can
        invert while the map keeps its orientation, or keep it while the map folds inside.
        ``det F`` is quadratic on the element, given exactly by its values at the 6 nodes
        (:data:`~.elements.P2_NODE_BARY`); the mask is its exact minimum over the element
        ``<= 0`` (:func:`quadratic_mins_on_triangles`), the rule the compiled
        insertion checks too. Rigid elements are never inverted (they do not move).
        """
        det = np.linalg.det(self.deformation_gradient_at(u, el.P2_NODE_BARY))
        folded = quadratic_mins_on_triangles(np.ascontiguousarray(det)) <= 0.0
        folded[np.asarray(self.mesh.rigid_elements, dtype=bool)] = False
        return folded

    def element_frequency_bound(self) -> float:
        """Upper bound [rad/s] of the highest eigenfrequency of the lumped-mass P2 model.

        Max over deformable elements of ``sqrt(lambda_max(K_e, M_e))`` with the element's HRZ
        mass ``M_e`` (Irons-Treharne: the global M is the sum of the element M_e).
        """
        s = 1.0 / np.sqrt(self.element_mass)
        lam = np.linalg.eigvalsh(s[:, :, None] * self.element_matrices * s[:, None, :])[:, -1]
        return float(np.sqrt(max(lam.max(), 0.0)))

    # ------------------------------------------------------------------ static solves
    def solve_static(self, force: np.ndarray) -> np.ndarray:
        """Equilibrium displacement ``u`` (2N,) or (2N, k) of ``K u = f`` [m] (cached splu)."""
        f = np.asarray(force, dtype=np.float64)
        if f.shape[0] != self.n_dofs or not np.all(np.isfinite(f)):
            raise NeedlePlannerError("force", f.shape, f"need finite ({self.n_dofs}, ...) force")
        return self.expand(self.static_solver().solve(f[self.free_dofs]))


def tissue_model(mesh: TissueMesh, element: str = "cst", plane: Plane = "strain",
                 thickness: float = 0.01, **options) -> TissueModel | P2TissueModel:
    """The tissue model of ``mesh`` with ``element`` ``"cst"`` (default) or ``"p2"``.

    ``options`` are passed to :meth:`TissueModel.from_mesh` / :meth:`P2TissueModel.from_mesh`.
    """
    if element == "cst":
        return TissueModel.from_mesh(mesh, plane, thickness, **options)
    if element == "p2":
        return P2TissueModel.from_mesh(mesh, plane, thickness, **options)
    raise InvalidSceneError("mesh.element", element,
                            f"element must be one of {list(el.ELEMENTS)}")
