"""The compiled insertion steps, and the compiled quasi-static run built from them.

Every step of one insertion frame that does not depend on the integrator is a compiled
function here, called by both runs: the compiled quasi-static run :func:`run_quasi_static`
(what the planner's many insertions use) and the interpreted loop of
:class:`.insertion._InsertionRun` (dynamic integrators and frame snapshots), which calls the
same functions from Python:

- :func:`embed_force_point`: a needle force spread over the contact disk;
- :func:`embed_channel_point`: a channel point's element and barycentric coordinates;
- :func:`disk_elements` and :func:`disk_gradient`: the deformation gradient averaged over the
  contact disk (the cut direction's ``F``);
- :func:`cut_segment_end`: whether a cut leaves cuttable tissue (boundary, rigid region);
- :func:`check_field_on`: the runaway-displacement and inverted-element checks;
- the cutting rule (:mod:`.cutting`), the friction rules (:mod:`.friction`) and the frame's
  force solve (:mod:`.needle_coupling`).

The compiled run holds the tissue's static compliance as per-node response columns
restricted to a set of *rows*: ``store[slot[i], 2 * slot[j] + b, a]`` is the
displacement of node ``j`` along ``b`` under a unit force on node ``i`` along ``a``. For a
small model every node is a row (the dense compliance, ``slot[i] = i``); for a large one
the rows are the nodes the needle touches (corridors), filled on demand by the simulator
from one sparse factorization, and a run is given the rows of its own corridor: its
``store_slot`` places them, ``read_slot`` and ``read_cols`` say where their values are read in
the store (which may hold other runs' rows too). Fixed nodes without a row have zero
displacement. When the run needs a free node that has no row (a force point, a channel point
or the tip's disk), it returns :data:`NEED_COLUMNS` with the node, and the simulator adds it
(and its neighbourhood) and runs again: the run is deterministic, so the answer does not
depend on how many passes it took. The per-frame divergence checks read the rows; the
simulator checks every checked state of a large model whole (from the returned nodal forces,
sparse solves). A run records its state at the start of each of its last frames
(:class:`KernelResume`), from which a run of the same plan to a depth there goes on (the
simulator's ``_resumed``: one frame instead of all).
``test_insertion_fast.py`` checks that both runs give the same path, depths, displacement and
statuses to round-off.

Status codes: :attr:`.paths.InsertionStatus.code`; divergence reasons:
:data:`.paths.DIVERGED_REASONS`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from needle_planner.core import paths
from needle_planner.core.cutting import bevel_sign_at, material_cut
from needle_planner.core.elements import P2_EDGES, P2_NODE_BARY
from needle_planner.core.fem import quadratic_min_compiled
from needle_planner.core.friction import next_slipping, shaft_node_due
from needle_planner.core.locate import (
    LocatorArrays,
    _first_crossing_kernel,
    _locate_one_kernel,
    locate_point,
)
from needle_planner.core.needle_coupling import solve_frame_forces

#: the kernel's status codes (:attr:`.paths.InsertionStatus.code`, checked by a test)
_COMPLETED, _HIT_RIGID, _HIT_FIXED, _LEFT, _DIVERGED = range(5)
#: the run stopped because the store lacks response columns it needs (``missing`` lists them)
NEED_COLUMNS = -1
#: reason code of a LEFT_TISSUE stop at the entry: no point of the contact disk carries force
REASON_ENTRY_CANNOT_CARRY = 5
#: reason code of a HIT_FIXED_BOUNDARY stop after a cut: the new tip's contact disk lies on
#: nodes the supports hold (:func:`carries_force`), so its force could never grow
REASON_TIP_HELD = 6


class KernelMesh(NamedTuple):
    """The tissue mesh and its locator as arrays (material frame, SI units).

    The element's *FE nodes* carry the displacement: its 3 corners (CST, ``order`` 1) or its 3
    corners then the midpoints of edges (0, 1), (1, 2), (2, 0) (P2, ``order`` 2). The corner
    nodes keep their indices, so ``elements`` (the corners: geometry, point location) indexes
    ``nodes`` in both cases.
    """

    nodes: np.ndarray  # (N, 2) FE nodes: the corner nodes, then (P2) the mid-edge nodes [m]
    elements: np.ndarray  # (m, 3) corner node indices
    rigid: np.ndarray  # (m,) bool
    fixed_nodes: np.ndarray  # (N,) bool: the FE node does not move
    grad: np.ndarray  # (m, 3, 2) barycentric-coordinate (CST shape-function) gradients [1/m]
    loc: LocatorArrays
    bnd_a: np.ndarray  # (b, 2) boundary edge starts [m]
    bnd_e: np.ndarray  # (b, 2) boundary edge vectors [m]
    bnd_fixed: np.ndarray  # (b,) bool: the edge is fixed
    scale: float  # mesh diagonal [m]
    disk_offsets: np.ndarray  # (q, 2) contact-disk sample offsets (unit disk)
    disk_weights: np.ndarray  # (q,) their weights (sum 1)
    fe_elements: np.ndarray  # (m, K) FE nodes of each element (K = 3 CST, 6 P2)
    order: int  # shape-function order: 1 (CST) or 2 (P2)


class KernelParams(NamedTuple):
    """The needle and run constants of one insertion (SI units)."""

    v: float  # insertion speed [m/s]
    h: float  # frame time step [s]
    cut_step: float  # [m]
    theta_d: float  # deflection angle per cut [rad]
    f_threshold: float  # axial tip force that cuts [N]
    slip_force: float  # static friction limit per shaft node [N]
    kinetic_force: float  # dynamic friction force on a slipping node [N]
    contact_radius: float  # [m]
    shaft_node_spacing: float  # [m]
    stick_speed: float  # [m/s]
    tol_penetration: float  # [m]
    nudge: float  # [m]
    max_passes: int
    max_cuts: int
    check_every: int
    sign: float  # +1 bevel left, -1 bevel right: the starting bevel (see KernelStart.flip_depths)
    with_friction: bool


class KernelStart(NamedTuple):
    """Where the needle starts and enters (from :meth:`.insertion._InsertionRun.enter`)."""

    p0: np.ndarray  # (2,) base point [m]
    q0: np.ndarray  # (2,) unit insertion direction
    entry: np.ndarray  # (2,) entry point on the boundary [m]
    entry_in: np.ndarray  # (2,) entry point nudged inside [m]
    s_entry: float  # insertion depth at the entry [m]
    depth: float  # insertion depth to reach [m]
    flip_depths: np.ndarray  # (k,) sorted bevel-flip depths [m] (empty: fixed bevel)


class KernelResult(NamedTuple):
    """What :func:`run_quasi_static` returns."""

    status: int  # an InsertionStatus code, or NEED_COLUMNS
    reason: int  # DIVERGED_REASONS key (or REASON_ENTRY_CANNOT_CARRY)
    path: np.ndarray  # (k, 2) channel points, entry to tip [m]
    s: np.ndarray  # (k,) insertion depth when each was reached [m]
    channel_nodes: np.ndarray  # (k, K) FE nodes of each channel point's element
    channel_bary: np.ndarray  # (k, K) their interpolation weights (CST: barycentric)
    u: np.ndarray  # (2N,) last valid checked displacement [m]
    umax: float  # largest checked nodal displacement [m]
    tip_force: np.ndarray  # (steps,) [N]
    n_stuck: np.ndarray  # (steps,)
    n_slipping: np.ndarray  # (steps,)
    cuts: int
    missing: np.ndarray  # nodes whose response columns the store lacks (NEED_COLUMNS)
    n_rows_used: int  # rows of the store the run read (2 per node)
    check_ptr: np.ndarray  # (checks + 1,) check c's nodal forces: entries ptr[c]:ptr[c + 1]
    check_nodes: np.ndarray  # (entries,) FE node of each entry
    check_forces: np.ndarray  # (entries, 2) its y, z force [N] (repeated nodes add up)


#: :class:`KernelResume` ``ints``: channel points, last element, tip slot, shaft points, free
#: slots, frames run, cuts, checked states, slot capacity
_R_NCH, _R_ELEM, _R_TIP, _R_NSHAFT, _R_NFREE, _R_STEPS, _R_CUTS, _R_NCHK, _R_CAP = range(9)
#: :class:`KernelResume` ``floats``: tip direction (y, z), the next shaft node's arc [m], the
#: depth [m], the gap [m], the largest checked displacement [m], the previous frame's start
#: depth [m] (-inf: none)
_R_TDY, _R_TDZ, _R_ARC, _R_DEPTH, _R_GAP, _R_UMAX, _R_PREV = range(7)


class KernelResume(NamedTuple):
    """A compiled run's state at the start of one frame: where another run can go on from.

    :func:`run_quasi_static` records one at the start of every frame from ``keep_from`` on
    (into its ``snapshots``), and runs from one given as ``resume``: a run of the same start,
    constants and columns to a depth whose last frame is ``frame`` does the frames before it
    as the recording run did (each of their steps a whole frame), so it can start there. The
    per-slot arrays are copies; the channel, the histories and the checked states are the
    recording run's arrays (written once per entry: the first ``ints`` counts of them are the
    state's); ``u_good`` is the last good checked field (on the run's rows). The slots'
    responses ``s_du`` are not kept: the resumed run reads them from the store again (the same
    sums).
    """

    frame: int  # the frame this state starts (-1: no state: a run from the entry)
    ints: np.ndarray  # (9,) int64, see _R_NCH ...
    floats: np.ndarray  # (7,), see _R_TDY ...
    s_idx: np.ndarray
    s_w: np.ndarray
    s_C: np.ndarray
    s_S: np.ndarray
    s_dir: np.ndarray
    s_slip: np.ndarray
    s_uprev: np.ndarray
    s_target: np.ndarray
    s_active: np.ndarray
    shaft: np.ndarray
    free_slots: np.ndarray
    ch_x: np.ndarray
    ch_s: np.ndarray
    ch_arc: np.ndarray
    ch_nodes: np.ndarray
    ch_bary: np.ndarray
    ch_rows: np.ndarray
    h_tip: np.ndarray
    h_stuck: np.ndarray
    h_slip: np.ndarray
    chk_ptr: np.ndarray
    chk_nodes: np.ndarray
    chk_f: np.ndarray
    u_good: np.ndarray

    @property
    def prev_start(self) -> float:
        """The start depth [m] of the frame before (-inf: none recorded)."""
        return float(self.floats[_R_PREV])


#: the :class:`KernelResume` arrays a state holds alone (copies) and those it shares with the
#: recording run's other states (written once per entry)
RESUME_OWN_FIELDS = ("ints", "floats", "s_idx", "s_w", "s_C", "s_S", "s_dir", "s_slip",
                     "s_uprev", "s_target", "s_active", "shaft", "free_slots")
RESUME_SHARED_FIELDS = ("ch_x", "ch_s", "ch_arc", "ch_nodes", "ch_bary", "ch_rows", "h_tip",
                        "h_stuck", "h_slip", "chk_ptr", "chk_nodes", "chk_f", "u_good")


def no_resume() -> KernelResume:
    """The ``resume`` of a run from its entry (``frame`` -1, empty arrays of the types)."""
    i1 = np.zeros(0, dtype=np.int64)
    f1 = np.zeros(0)
    f2 = np.zeros((0, 2))
    i2 = np.zeros((0, 0), dtype=np.int64)
    b1 = np.zeros(0, dtype=np.bool_)
    return KernelResume(-1, np.zeros(9, dtype=np.int64), np.zeros(7), i2, np.zeros((0, 0)),
                        np.zeros((0, 0, 2, 2)), np.zeros((0, 0)), f2, b1, f2, f1, b1, i1, i1,
                        f2, f1, f1, i2, np.zeros((0, 0)), i2, f1, i1, i1, i1, i1, f2, f1)


_RESUME_TYPE = numba.typeof(no_resume())


# The typed list of a run's states is made, counted and read through these compiled (and
# disk-cached) functions: numba.typed.List's own methods, called from Python, compile on
# their first call in every process (its __getitem__ on this type took 1.1-1.3 s of a
# process's first kept run, session 20).
@numba.njit(cache=True)
def _empty_snapshots():
    return numba.typed.List.empty_list(_RESUME_TYPE)


def snapshot_list():
    """An empty typed list of :class:`KernelResume` (``run_quasi_static``'s ``snapshots``)."""
    return _empty_snapshots()


@numba.njit(cache=True)
def snapshot_count(states) -> int:
    """The number of states in a typed list of :class:`KernelResume`."""
    return len(states)


@numba.njit(cache=True)
def snapshot_at(states, i: int) -> KernelResume:
    """State ``i`` of a typed list of :class:`KernelResume`."""
    return states[i]


# ---------------------------------------------------------------------------------------------
# the shared steps
# ---------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def shape_weights(mesh, e, b0, b1, b2, scale, out_idx, out_w, offset):
    """Element ``e``'s FE nodes and ``scale`` times their shape functions at a point.

    ``(b0, b1, b2)`` are the point's barycentric coordinates in the (straight-sided) corner
    triangle. CST: the weights are the barycentric coordinates; P2: ``L_i (2 L_i - 1)`` at the
    corners and ``4 L_i L_j`` at the mid-edge nodes (:func:`.elements.p2_shape_functions`),
    which are also the consistent (work-conjugate) nodal shares of a point force there.
    Written to ``out_idx[offset:offset + K]`` / ``out_w[offset:offset + K]``.
    """
    fe = mesh.fe_elements
    K = fe.shape[1]
    for a in range(K):
        out_idx[offset + a] = fe[e, a]
    if mesh.order == 2:
        out_w[offset] = scale * (b0 * (2.0 * b0 - 1.0))
        out_w[offset + 1] = scale * (b1 * (2.0 * b1 - 1.0))
        out_w[offset + 2] = scale * (b2 * (2.0 * b2 - 1.0))
        out_w[offset + 3] = scale * (4.0 * b0 * b1)
        out_w[offset + 4] = scale * (4.0 * b1 * b2)
        out_w[offset + 5] = scale * (4.0 * b2 * b0)
    else:
        out_w[offset] = scale * b0
        out_w[offset + 1] = scale * b1
        out_w[offset + 2] = scale * b2


@numba.njit(cache=True)
def sample_gradients(mesh, e, b0, b1, b2, g, q):
    """Physical gradients ``g[q, i] = [dN_i/dy, dN_i/dz]`` [1/m] of element ``e``'s K shapes.

    At barycentric ``(b0, b1, b2)``; CST: the constant ``mesh.grad[e]``; P2:
    ``dN_i = (4 L_i - 1) dL_i`` at the corners, ``4 (L_j dL_i + L_i dL_j)`` at the mid-edge
    node of edge ``(i, j)``.
    """
    gr = mesh.grad
    if mesh.order == 2:
        lam = (b0, b1, b2)
        for d in range(2):
            for i in range(3):
                g[q, i, d] = (4.0 * lam[i] - 1.0) * gr[e, i, d]
            g[q, 3, d] = 4.0 * (b1 * gr[e, 0, d] + b0 * gr[e, 1, d])
            g[q, 4, d] = 4.0 * (b2 * gr[e, 1, d] + b1 * gr[e, 2, d])
            g[q, 5, d] = 4.0 * (b0 * gr[e, 2, d] + b2 * gr[e, 0, d])
    else:
        for i in range(3):
            for d in range(2):
                g[q, i, d] = gr[e, i, d]


@numba.njit(cache=True)
def embed_force_point(py, pz, mesh, radius, out_idx, out_w):
    """Spread a point force at ``(py, pz)`` over the contact disk of ``radius`` [m].

    The disk rule is :mod:`.contact_disk`'s (a uniform load); each sample is a point load on
    its element (its FE nodes and shape functions, :func:`shape_weights`). Samples outside
    the mesh or in rigid elements carry nothing and the others are renormalized. The
    samples' shares are merged per FE node: ``out_idx[:m]`` / ``out_w[:m]`` hold the ``m``
    distinct nodes and their weights, the rest of the arrays (width K per sample) weight 0.
    Returns False if no sample can carry the force.
    """
    fe, rigid = mesh.fe_elements, mesh.rigid
    K = fe.shape[1]
    nq = mesh.disk_offsets.shape[0] if radius > 0 else 1
    if out_idx.shape[0] < K * nq or out_w.shape[0] < K * nq:
        raise ValueError("embed_force_point: the output arrays need K * disk samples entries")
    elem = np.empty(nq, dtype=np.int64)
    bary = np.empty((nq, 3))
    wqs = np.empty(nq)
    disk_samples(py, pz, mesh, radius, elem, bary, wqs)
    total = 0.0
    for q in range(nq):
        e, wq = elem[q], wqs[q]
        if e >= 0 and not rigid[e]:
            shape_weights(mesh, e, bary[q, 0], bary[q, 1], bary[q, 2], wq, out_idx, out_w, K * q)
            total += wq
        else:
            for a in range(K):
                out_idx[K * q + a] = fe[0, a]
                out_w[K * q + a] = 0.0
    if total == 0.0:
        return False
    # merge per node (m <= p: an entry is overwritten only once it has been read)
    m = 0
    for p in range(K * nq):
        wp = out_w[p]
        if wp == 0.0:
            continue
        node = out_idx[p]
        found = False
        for r in range(m):
            if out_idx[r] == node:
                out_w[r] += wp / total
                found = True
                break
        if not found:
            out_idx[m] = node
            out_w[m] = wp / total
            m += 1
    for p in range(m, K * nq):
        out_idx[p] = out_idx[0]
        out_w[p] = 0.0
    return True


@numba.njit(cache=True)
def carries_force(idx, w, fixed_nodes):
    """Whether an embedding (:func:`embed_force_point`) loads a node that can move.

    A needle point whose loaded nodes are all fixed has no compliance: the tip there could
    push forever without its force growing to the cutting threshold (found by the fuzz test:
    a tip embedded on four fixed nodes of a coarse mesh's corner stalled, and a depth of
    1e9 m ran until memory ran out, session 15).
    """
    for p in range(idx.shape[0]):
        if w[p] != 0.0 and not fixed_nodes[idx[p]]:
            return True
    return False


@numba.njit(cache=True)
def embed_channel_point(ly, lz, xy, xz, mesh, last_elem, ch_nodes, ch_bary, c):
    """Element FE nodes and interpolation weights of channel point ``c`` (row of the arrays).

    The weights are the shape functions at the point (:func:`shape_weights`; CST: its
    barycentric coordinates). The element is looked up at ``(ly, lz)``; if that lies outside
    the mesh (a point on the boundary within round-off), the coordinates of ``(xy, xz)`` are
    extrapolated from ``last_elem``. Returns the element used.
    """
    nodes, elements = mesh.nodes, mesh.elements
    e, b0, b1, b2 = locate_point(ly, lz, mesh.loc)
    if e < 0:
        e = last_elem
        ay, az = nodes[elements[e, 0], 0], nodes[elements[e, 0], 1]
        e1y, e1z = nodes[elements[e, 1], 0] - ay, nodes[elements[e, 1], 1] - az
        e2y, e2z = nodes[elements[e, 2], 0] - ay, nodes[elements[e, 2], 1] - az
        det = e1y * e2z - e1z * e2y
        dy, dz = xy - ay, xz - az
        b1 = (e2z * dy - e2y * dz) / det
        b2 = (-e1z * dy + e1y * dz) / det
        b0 = 1.0 - b1 - b2
    shape_weights(mesh, e, b0, b1, b2, 1.0, ch_nodes[c], ch_bary[c], 0)
    return e


@numba.njit(cache=True)
def disk_elements(py, pz, mesh, radius, out_elem, out_w, out_g):
    """Elements under the contact disk's samples (-1 outside) and the samples' weights.

    Also the shape-function gradients there (``out_g[q]``, (K, 2), :func:`sample_gradients`).
    Returns the total weight of the samples inside the mesh (rigid elements included).
    """
    nq = mesh.disk_offsets.shape[0] if radius > 0 else 1
    bary = np.empty((nq, 3))
    disk_samples(py, pz, mesh, radius, out_elem, bary, out_w)
    total = 0.0
    for q in range(nq):
        e = out_elem[q]
        if e >= 0:
            total += out_w[q]
            sample_gradients(mesh, e, bary[q, 0], bary[q, 1], bary[q, 2], out_g, q)
    return total


@numba.njit(cache=True)
def disk_samples(py, pz, mesh, radius, out_elem, out_bary, out_w):
    """The contact disk's samples around ``(py, pz)``: element, barycentric coordinates, weight.

    ``out_elem[q]`` the element of sample ``q`` (-1 outside the mesh), ``out_bary[q]`` its
    coordinates there, ``out_w[q]`` its weight (:mod:`.contact_disk`'s rule; one sample of
    weight 1 at the point itself when ``radius`` is 0). The locator's arrays are read once
    for all the samples, not once a sample: each read of a tuple's array is a reference count
    taken and dropped, and those counts were a quarter of a compiled run's time (session 17).
    """
    loc = mesh.loc
    origin, inv_h, ncy, ncz = loc.origin, loc.inv_h, loc.ncy, loc.ncz
    cell_start, cell_items, affine, tol = loc.cell_start, loc.cell_items, loc.affine, loc.tol
    offsets, weights = mesh.disk_offsets, mesh.disk_weights
    for q in range(offsets.shape[0] if radius > 0 else 1):
        yq, zq, wq = py, pz, 1.0
        if radius > 0:
            yq = py + radius * offsets[q, 0]
            zq = pz + radius * offsets[q, 1]
            wq = weights[q]
        e, b0, b1, b2 = _locate_one_kernel(yq, zq, origin, inv_h, ncy, ncz, cell_start,
                                           cell_items, affine, tol)
        out_elem[q] = e
        out_bary[q, 0], out_bary[q, 1], out_bary[q, 2] = b0, b1, b2
        out_w[q] = wq


@numba.njit(cache=True)
def disk_gradient(elem, wq, total, u_disk, g):
    """Deformation gradient ``I + grad u`` averaged over the disk samples.

    ``elem``/``wq``/``total``/``g`` from :func:`disk_elements`; ``u_disk[q, i, :]`` the
    displacement of FE node ``i`` of sample ``q``'s element [m]. Identity when no sample is in
    the mesh.
    """
    F = np.zeros((2, 2))
    if total == 0.0:
        return np.eye(2)
    for q in range(elem.shape[0]):
        e = elem[q]
        if e < 0:
            continue
        for i in range(u_disk.shape[1]):
            for b in range(2):
                F[0, b] += wq[q] * u_disk[q, i, 0] * g[q, i, b]
                F[1, b] += wq[q] * u_disk[q, i, 1] * g[q, i, b]
    F /= total
    F[0, 0] += 1.0
    F[1, 1] += 1.0
    return F


@numba.njit(cache=True)
def field_deformation_gradient(py, pz, u, mesh, radius):
    """:func:`disk_gradient` at ``(py, pz)`` for a full displacement field ``u`` (2N,) [m]."""
    nq = mesh.disk_offsets.shape[0] if radius > 0 else 1
    K = mesh.fe_elements.shape[1]
    elem = np.empty(nq, dtype=np.int64)
    wq = np.empty(nq)
    g = np.zeros((nq, K, 2))
    total = disk_elements(py, pz, mesh, radius, elem, wq, g)
    u_disk = np.zeros((nq, K, 2))
    for q in range(nq):
        if elem[q] >= 0:
            for i in range(K):
                node = mesh.fe_elements[elem[q], i]
                u_disk[q, i, 0] = u[2 * node]
                u_disk[q, i, 1] = u[2 * node + 1]
    return disk_gradient(elem, wq, total, u_disk, g)


@numba.njit(cache=True)
def cut_segment_end(ay, az, dy, dz, mesh):
    """Whether the cut ``a -> a + d`` leaves cuttable tissue, and where it stops.

    Returns ``(code, has_stop, sy, sz)``: ``code`` -1 when the cut stays in soft tissue, else
    the status code (fixed boundary edge crossed, a free edge crossed or the end outside the
    mesh, a rigid element reached — its boundary found by bisection) and the stopping point.
    """
    by, bz = ay + dy, az + dz
    edge, t = _first_crossing_kernel(ay, az, by, bz, mesh.bnd_a, mesh.bnd_e, mesh.scale)
    if edge >= 0:
        code = _HIT_FIXED if mesh.bnd_fixed[edge] else _LEFT
        return code, True, ay + t * dy, az + t * dz
    en, _, _, _ = locate_point(by, bz, mesh.loc)
    if en < 0:
        return _LEFT, False, 0.0, 0.0
    if mesh.rigid[en]:
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            em, _, _, _ = locate_point(ay + mid * dy, az + mid * dz, mesh.loc)
            if em >= 0 and not mesh.rigid[em]:
                lo = mid
            else:
                hi = mid
        return _HIT_RIGID, True, ay + lo * dy, az + lo * dz
    return -1, False, 0.0, 0.0


@numba.njit(cache=True)
def runaway_reason(u, rows, scale):
    """The runaway-displacement check of a frame's displacement ``u`` [m], held on ``rows``.

    Node ``i``'s displacement is ``u[2 * rows[i] : 2 * rows[i] + 2]``; a node without a row
    (``rows[i] < 0``) is not checked (fixed: zero; free: unknown). A full field ``u`` (2n,)
    has ``rows = arange(n)``. Returns ``(reason, umax)``: reason 3 when the largest nodal
    displacement is not finite or exceeds ``scale`` [m], else 0.
    """
    # the largest squared norm first (a multiply-add a node, against a hypot); the hypot
    # only of the nodes whose squared norm is within 1e-12 of it, which hold the largest
    # hypot (each squared norm is within a few ulps of the exact one, each hypot of the exact
    # norm): the same umax as the hypot of every node. A non-finite value: every node's hypot,
    # in order (the loop keeps the last non-finite one)
    top = 0.0
    finite = True
    for i in range(rows.shape[0]):
        r = rows[i]
        if r < 0:
            continue
        a, b = u[2 * r], u[2 * r + 1]
        q = a * a + b * b
        if q > top:
            top = q
        elif not q <= top:  # NaN (or an infinite square)
            finite = False
    if not finite or not top < math.inf:
        return _runaway_every_node(u, rows, scale)
    floor = top * (1.0 - 1e-12)
    umax = 0.0
    for i in range(rows.shape[0]):
        r = rows[i]
        if r < 0:
            continue
        a, b = u[2 * r], u[2 * r + 1]
        if a * a + b * b >= floor:
            m = math.hypot(a, b)
            if m > umax:
                umax = m
    if umax > scale:
        return 3, umax
    return 0, umax


@numba.njit(cache=True)
def _runaway_every_node(u, rows, scale):
    """:func:`runaway_reason` with every node's hypot (a field with a non-finite value)."""
    umax = 0.0
    for i in range(rows.shape[0]):
        r = rows[i]
        if r < 0:
            continue
        m = math.hypot(u[2 * r], u[2 * r + 1])
        if m > umax or not np.isfinite(m):
            umax = m
    if not np.isfinite(umax) or umax > scale:
        return 3, umax
    return 0, umax


@numba.njit(cache=True)
def corner_inversion(nodes, elements, u, rows, fixed_nodes, elems):
    """Whether a deformed CST triangle is inverted (deformed signed area <= 0).

    Node values as in :func:`runaway_reason`; a fixed node without a row does not move, an
    element touching a free node without a row is skipped. ``elems``: the element indices
    checked (ascending; every element, or :func:`known_elements`). The CST element's map is
    its corner triangle, so this is its inversion check; a P2 element's is
    :func:`curved_inversion`.
    """
    x = np.empty((3, 2))
    for j in range(elems.shape[0]):
        e = elems[j]
        known = True
        for a in range(3):
            node = elements[e, a]
            r = rows[node]
            if r >= 0:
                x[a, 0] = nodes[node, 0] + u[2 * r]
                x[a, 1] = nodes[node, 1] + u[2 * r + 1]
            elif fixed_nodes[node]:
                x[a, 0] = nodes[node, 0]
                x[a, 1] = nodes[node, 1]
            else:
                known = False
        if not known:
            continue
        by = x[1, 0] - x[0, 0]
        bz = x[1, 1] - x[0, 1]
        cy = x[2, 0] - x[0, 0]
        cz = x[2, 1] - x[0, 1]
        if 0.5 * (by * cz - bz * cy) <= 0.0:
            return True
    return False


#: the P2 mid-edge node between corners c and i (-1 on the diagonal; :data:`~.elements.P2_EDGES`)
_P2_MID_NODE = np.array([[-1, 3, 5], [3, -1, 4], [5, 4, -1]], dtype=np.int64)


@numba.njit(cache=True)
def curved_inversion(mesh, u, rows, elems):
    """Whether a deformed P2 element folds: ``det(I + grad u) <= 0`` somewhere in it.

    The deformed P2 element is curved, and its map is the element: its corner triangle can
    invert while the map keeps its orientation everywhere (a strongly bent element near the
    tip), or keep its orientation while the map folds inside. ``grad u`` is linear on the
    element, so ``det(I + grad u)`` is quadratic and its values at the 6 nodes give it
    exactly; the check is its exact minimum over the element
    (:func:`~.elements.quadratic_min_on_triangle`, compiled). Node values as in
    :func:`corner_inversion`; ``elems``: the FE elements checked.
    """
    return _p2_folds(mesh.fe_elements, mesh.rigid, mesh.fixed_nodes, mesh.grad, u, rows, elems)


@numba.njit(cache=True)
def _p2_folds(fe, rigid, fixed_nodes, grad, u, rows, elems):
    """:func:`curved_inversion` on the mesh's arrays (a parallel kernel cannot take the mesh)."""
    K = fe.shape[1]
    ue = np.zeros((K, 2))
    gc = np.zeros((3, 4))  # grad u at the corners: [du_y/dy, du_y/dz, du_z/dy, du_z/dz]
    dets = np.empty(P2_NODE_BARY.shape[0])
    for j in range(elems.shape[0]):
        e = elems[j]
        if rigid[e]:
            continue
        known = True
        for a in range(K):
            node = fe[e, a]
            r = rows[node]
            if r >= 0:
                ue[a, 0] = u[2 * r]
                ue[a, 1] = u[2 * r + 1]
            elif fixed_nodes[node]:
                ue[a, 0] = 0.0
                ue[a, 1] = 0.0
            else:
                known = False
        if not known:
            continue
        # grad u at the corners (sample_gradients' formulas with L_c = 1: the corner's own
        # shape 3 dL_c, the other corners' -dL_i, its two edges' mid-nodes 4 dL_j); it is
        # linear, so at a mid-edge node it is the mean of the edge's corners
        gc[:] = 0.0
        for c in range(3):
            for i in range(3):
                if i == c:
                    vy, vz = 3.0 * ue[c, 0], 3.0 * ue[c, 1]
                else:
                    m = _P2_MID_NODE[c, i]
                    vy, vz = 4.0 * ue[m, 0] - ue[i, 0], 4.0 * ue[m, 1] - ue[i, 1]
                gy, gz = grad[e, i, 0], grad[e, i, 1]
                gc[c, 0] += vy * gy
                gc[c, 1] += vy * gz
                gc[c, 2] += vz * gy
                gc[c, 3] += vz * gz
        for p in range(6):
            a, b = (p, p) if p < 3 else (P2_EDGES[p - 3, 0], P2_EDGES[p - 3, 1])
            f00 = 1.0 + 0.5 * (gc[a, 0] + gc[b, 0])
            f01 = 0.5 * (gc[a, 1] + gc[b, 1])
            f10 = 0.5 * (gc[a, 2] + gc[b, 2])
            f11 = 1.0 + 0.5 * (gc[a, 3] + gc[b, 3])
            dets[p] = f00 * f11 - f01 * f10
        if not _bernstein_positive(dets) and quadratic_min_compiled(dets) <= 0.0:
            return True
    return False


@numba.njit(cache=True)
def _bernstein_positive(v):
    """Whether the quadratic of P2 nodal values ``v`` is clearly positive on its triangle.

    Its Bernstein coefficients are the corner values and, for edge ``(i, j)`` with mid-node
    value ``v_m``, ``2 v_m - (v_i + v_j) / 2``; the quadratic is a convex combination of them
    (the Bernstein basis is >= 0 and sums to 1), so it is at least their minimum. True when
    that minimum exceeds 1e-9 of the largest value: the exact minimum
    (:func:`~.elements.quadratic_min_on_triangle`), rounding included, is then > 0 too, and
    the fold check's verdict is the same without it. A NaN or infinite value: False.
    """
    big = 0.0
    for p in range(6):
        if not abs(v[p]) < math.inf:  # NaN or infinite
            return False
        big = max(big, abs(v[p]))
    floor = 1e-9 * big
    for p in range(3):
        if not v[p] > floor:
            return False
    for e in range(3):
        i, j = P2_EDGES[e, 0], P2_EDGES[e, 1]
        if not 2.0 * v[3 + e] - 0.5 * (v[i] + v[j]) > floor:
            return False
    return True


@numba.njit(cache=True)
def check_field(mesh, u, rows):
    """The divergence checks of a displacement ``u`` held on ``rows`` for the mesh's element.

    :func:`runaway_reason` (reason 3), then the element's inversion check (reason 2):
    :func:`corner_inversion` for CST, :func:`curved_inversion` for P2, every element.
    Returns ``(reason, umax)``.
    """
    return check_field_on(mesh, u, rows, np.arange(mesh.elements.shape[0]),
                          np.arange(mesh.fe_elements.shape[0]))


def known_elements(elements, rows, fixed_nodes):
    """The elements whose nodes all have a row or are fixed (ascending; int64).

    :func:`corner_inversion` (corner triangles) and :func:`curved_inversion` (the FE
    elements) skip every other element, so :func:`check_field_on` over these is
    :func:`check_field`.
    """
    known = (np.asarray(rows) >= 0) | np.asarray(fixed_nodes, dtype=np.bool_)
    return np.flatnonzero(known[np.asarray(elements)].all(axis=1)).astype(np.int64)


@numba.njit(cache=True)
def check_field_on(mesh, u, rows, corner_elems, fe_elems):
    """:func:`check_field` visiting only the elements it does not skip.

    ``corner_elems`` and ``fe_elems`` (:func:`known_elements` of ``mesh.elements`` and of
    ``mesh.fe_elements`` for ``rows``): the elements with a node neither fixed nor with a row
    are skipped by both checks, so the verdict and ``umax`` are :func:`check_field`'s (the
    same arithmetic on the same elements; a reason does not depend on which element failed).
    A large model's run holds rows for its corridor only: this visits its elements, not the
    whole mesh, at every checked frame.
    """
    return _field_reason(mesh.order, mesh.scale, mesh.nodes, mesh.elements, mesh.fe_elements,
                         mesh.rigid, mesh.fixed_nodes, mesh.grad, u, rows, corner_elems,
                         fe_elems)


@numba.njit(cache=True)
def _field_reason(order, scale, nodes, elements, fe, rigid, fixed_nodes, grad, u, rows,
                  corner_elems, fe_elems):
    """:func:`check_field_on` on the mesh's arrays (a parallel kernel cannot take the mesh)."""
    why, umax = runaway_reason(u, rows, scale)
    if why == 0:
        if order == 2:
            folded = _p2_folds(fe, rigid, fixed_nodes, grad, u, rows, fe_elems)
        else:
            folded = corner_inversion(nodes, elements, u, rows, fixed_nodes, corner_elems)
        if folded:
            why = 2
    return why, umax


@numba.njit(cache=True)
def check_fields(mesh, fields, rows):
    """:func:`check_field` of every column of ``fields`` (n, k), in threads.

    Returns ``(reasons, umaxes)`` (k,): each column's verdict and largest displacement, the
    numbers :func:`check_field` gives it alone. Enter it under
    :data:`~.parallel.PARALLEL_CALL`.
    """
    return _field_reasons(mesh.order, mesh.scale, mesh.nodes, mesh.elements, mesh.fe_elements,
                          mesh.rigid, mesh.fixed_nodes, mesh.grad, fields, rows)


@numba.njit(cache=True, parallel=True)
def _field_reasons(order, scale, nodes, elements, fe, rigid, fixed_nodes, grad, fields, rows):
    """:func:`check_fields` on the mesh's arrays."""
    k = fields.shape[1]
    why = np.zeros(k, dtype=np.int64)
    umax = np.zeros(k)
    corners = np.arange(elements.shape[0])
    fe_all = np.arange(fe.shape[0])
    for c in numba.prange(k):
        why[c], umax[c] = _field_reason(order, scale, nodes, elements, fe, rigid, fixed_nodes,
                                        grad, np.ascontiguousarray(fields[:, c]), rows,
                                        corners, fe_all)
    return why, umax


@numba.njit(cache=True)
def state_forces(ptr, nodes, forces, states, n_dofs):
    """Full-length nodal forces (n_dofs, len(states)) [N] of a run's checked states.

    ``ptr``/``nodes``/``forces``: a :class:`KernelResult`'s ``check_ptr``, ``check_nodes``,
    ``check_forces``; column ``k`` sums the entries of state ``states[k]`` in their order (a
    repeated node adds up), as ``np.add.at`` did at 0.25 ms a state at ``reference``.
    """
    out = np.zeros((n_dofs, states.shape[0]))
    for k in range(states.shape[0]):
        c = states[k]
        for e in range(ptr[c], ptr[c + 1]):
            out[2 * nodes[e], k] += forces[e, 0]
            out[2 * nodes[e] + 1, k] += forces[e, 1]
    return out


#: :func:`.paths.frames_to` compiled (the kernel's frames)
frames_to = numba.njit(cache=True)(paths.frames_to)


@numba.njit(cache=True)
def check_every_k(index, n_frames, k):
    """Whether frame ``index`` runs the divergence checks (every ``k`` frames and the last)."""
    return index % k == k - 1 or index == n_frames - 1


@numba.njit(cache=True)
def channel_point_at(ch_x, ch_arc, n_ch, arc):
    """The channel's material point at material arc length ``arc`` [m] from the entry.

    Linear on the segment that holds it (searched back from the channel end, where new shaft
    nodes lie); returns ``(y, z, ty, tz)``: the point [m] and the segment's unit material
    tangent.
    """
    j = n_ch - 2
    while j > 0 and ch_arc[j] > arc:
        j -= 1
    seg = ch_arc[j + 1] - ch_arc[j]
    t = (arc - ch_arc[j]) / seg if seg > 0 else 0.0
    ty = ch_x[j + 1, 0] - ch_x[j, 0]
    tz = ch_x[j + 1, 1] - ch_x[j, 1]
    y = ch_x[j, 0] + t * ty
    z = ch_x[j, 1] + t * tz
    tn = math.sqrt(ty * ty + tz * tz)
    if tn > 0:
        ty /= tn
        tz /= tn
    return y, z, ty, tz


# ---------------------------------------------------------------------------------------------
# the compiled run's slot store
# ---------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def _fill_slot(k, idx, w, dir_y, dir_z, s_idx, s_w, s_du, s_C, s_S, s_dir, s_active, s_slip,
               fixed_nodes, store, store_slot, read_slot, read_cols):
    """Store a new needle point in slot k: embedding, response, couplings with every point."""
    s_idx[k] = idx
    s_w[k] = w
    _accumulate_response(s_du, k, idx, w, fixed_nodes, store, read_slot, read_cols)
    s_active[k] = True
    s_slip[k] = False
    W = idx.shape[0]
    # the new point's loaded entries with a row (the embedding's weights are mostly zero)
    k_p = np.empty(W, dtype=np.int64)
    nk = 0
    for p in range(W):
        if s_w[k, p] != 0.0 and store_slot[s_idx[k, p]] >= 0:
            k_p[nk] = p
            nk += 1
    cjk = np.empty((2, 2))
    ckj = np.empty((2, 2))
    for j in range(s_active.shape[0]):
        if s_active[j]:
            # C_jk[a, b] = sum_p w_jp du_k[row_jp, a, b] and C_kj likewise, each over p
            # ascending (the order of the sums is the per-entry loop's)
            cjk[:] = 0.0
            ckj[:] = 0.0
            for p in range(W):
                if s_w[j, p] != 0.0:
                    rj = store_slot[s_idx[j, p]]
                    if rj >= 0:
                        for a in range(2):
                            for b in range(2):
                                cjk[a, b] += s_w[j, p] * s_du[k, 2 * rj + a, b]
            for q in range(nk):
                p = k_p[q]
                rk = store_slot[s_idx[k, p]]
                for a in range(2):
                    for b in range(2):
                        ckj[a, b] += s_w[k, p] * s_du[j, 2 * rk + a, b]
            for a in range(2):
                for b in range(2):
                    s_C[j, k, a, b] = cjk[a, b]
                    s_C[k, j, a, b] = ckj[a, b]
    s_dir[k, 0], s_dir[k, 1] = dir_y, dir_z
    _refresh_coupling(k, s_active, s_dir, s_C, s_S)


@numba.njit(cache=True)
def _missing_columns(idx, w, fixed_nodes, store_slot):
    """The free, loaded nodes of an embedding whose columns the store lacks."""
    out = np.empty(idx.shape[0], dtype=np.int64)
    m = 0
    for p in range(idx.shape[0]):
        node = idx[p]
        if w[p] == 0.0 or fixed_nodes[node] or store_slot[node] >= 0:
            continue
        seen = False
        for q in range(m):
            if out[q] == node:
                seen = True
        if not seen:
            out[m] = node
            m += 1
    return out[:m].copy()


@numba.njit(cache=True)
def _accumulate_response(s_du, k, idx, w, fixed_nodes, store, read_slot, read_cols):
    """``s_du[k] = sum_p w_p store[node_p]`` over distinct free nodes, without temporaries.

    ``store[read_slot[node]]`` is a node's row of the store; ``read_cols[i]`` the store column
    of the run's row ``i`` (empty: the run's rows are the store's, in its order). Each entry
    is the same sum, in the same order, whichever rows are read.
    """
    n = idx.shape[0]
    nodes = np.empty(n, dtype=np.int64)
    weights = np.empty(n)
    m = 0
    for p in range(n):
        if w[p] == 0.0 or fixed_nodes[idx[p]]:
            continue
        found = False
        for q in range(m):
            if nodes[q] == idx[p]:
                weights[q] += w[p]
                found = True
                break
        if not found:
            nodes[m] = idx[p]
            weights[m] = w[p]
            m += 1
    n2 = s_du.shape[1]
    for i in range(n2):
        s_du[k, i, 0] = 0.0
        s_du[k, i, 1] = 0.0
    gather = read_cols.shape[0] > 0
    for q in range(m):
        g = store[read_slot[nodes[q]]]
        wq = weights[q]
        if gather:
            for i in range(n2):
                c = read_cols[i]
                s_du[k, i, 0] += wq * g[c, 0]
                s_du[k, i, 1] += wq * g[c, 1]
        else:
            for i in range(n2):
                s_du[k, i, 0] += wq * g[i, 0]
                s_du[k, i, 1] += wq * g[i, 1]


@numba.njit(cache=True)
def _slot_rest(k, act, Fy, Fz, s_idx, s_w, s_du, s_dir, s_uprev, s_target, store_slot,
               fixed_nodes, miss):
    """Put the new point of slot ``k`` at rest under the active slots' forces.

    Its displacement (the last frame's, ``s_uprev``) and its stuck target along its direction.
    A node without a row is at rest if fixed; a free one is recorded in ``miss[0]``.
    """
    uy, uz = 0.0, 0.0
    for pp in range(s_w.shape[1]):
        if s_w[k, pp] != 0.0:
            row = _row_of(s_idx[k, pp], store_slot, fixed_nodes, miss)
            ny, nz = (0.0, 0.0) if row < 0 else _row_u(row, act, Fy, Fz, s_du)
            uy += s_w[k, pp] * ny
            uz += s_w[k, pp] * nz
    s_uprev[k, 0], s_uprev[k, 1] = uy, uz
    s_target[k] = s_dir[k, 0] * uy + s_dir[k, 1] * uz


@numba.njit(cache=True)
def _row_of(node, store_slot, fixed_nodes, miss):
    """Row slot of a node (-1: none; a free node without one is recorded in ``miss[0]``).

    Every array is read and written in one block, without a branch: numba then drops the
    reference counts it takes on them (with the write under an ``if`` each call took and
    dropped four, a quarter of a compiled run's time in the loops that call it, session 17).
    """
    row = store_slot[node]
    fixed = fixed_nodes[node]
    old = miss[0]
    miss[0] = node if row < 0 and not fixed else old
    return row


@numba.njit(cache=True)
def _row_u(row, act, Fy, Fz, s_du):
    """Displacement of the node of row slot ``row`` under the active slots' forces."""
    uy = 0.0
    uz = 0.0
    for r in range(act.shape[0]):
        a_ = act[r]
        uy += s_du[a_, 2 * row, 0] * Fy[r] + s_du[a_, 2 * row, 1] * Fz[r]
        uz += s_du[a_, 2 * row + 1, 0] * Fy[r] + s_du[a_, 2 * row + 1, 1] * Fz[r]
    return uy, uz


@numba.njit(cache=True)
def _slot_deformation_gradient(py, pz, act, Fy, Fz, s_du, mesh, radius, store_slot, miss):
    """:func:`disk_gradient` at ``(py, pz)`` under the slot forces (nodal values only)."""
    nq = mesh.disk_offsets.shape[0] if radius > 0 else 1
    K = mesh.fe_elements.shape[1]
    elem = np.empty(nq, dtype=np.int64)
    wq = np.empty(nq)
    g = np.zeros((nq, K, 2))
    total = disk_elements(py, pz, mesh, radius, elem, wq, g)
    u_disk = np.zeros((nq, K, 2))
    done = np.zeros(s_du.shape[1] // 2, dtype=np.bool_)
    memo = np.empty((s_du.shape[1] // 2, 2))
    fe, fixed = mesh.fe_elements, mesh.fixed_nodes
    for q in range(nq):
        if elem[q] >= 0:
            for i in range(K):
                row = _row_of(fe[elem[q], i], store_slot, fixed, miss)
                if row >= 0:
                    if not done[row]:  # the samples share their elements' nodes
                        memo[row, 0], memo[row, 1] = _row_u(row, act, Fy, Fz, s_du)
                        done[row] = True
                    u_disk[q, i, 0], u_disk[q, i, 1] = memo[row, 0], memo[row, 1]
    return disk_gradient(elem, wq, total, u_disk, g)


@numba.njit(cache=True)
def _refresh_coupling(k, active, dirs, C, S):
    for j in range(active.shape[0]):
        if active[j]:
            skj = 0.0
            sjk = 0.0
            for a in range(2):
                for b in range(2):
                    skj += dirs[k, a] * C[k, j, a, b] * dirs[j, b]
                    sjk += dirs[j, a] * C[j, k, a, b] * dirs[k, b]
            S[k, j] = skj
            S[j, k] = sjk


@numba.njit(cache=True)
def _gap_forces(ch_x, ch_rows, ch_bary, n_ch, act, Fy, Fz, s_du, p0):
    """Needle length [m] from p0 to the channel end in the world frame.

    The displacement is evaluated from the slot forces at the channel points' nodes only
    (their row slots ``ch_rows``; -1: a fixed node, at rest).
    """
    length = 0.0
    py, pz = p0[0], p0[1]
    done = np.zeros(s_du.shape[1] // 2, dtype=np.bool_)
    memo = np.empty((s_du.shape[1] // 2, 2))
    for c in range(n_ch):
        y = ch_x[c, 0]
        z = ch_x[c, 1]
        for a in range(ch_rows.shape[1]):
            row = ch_rows[c, a]
            if row < 0:
                continue
            # the points share their elements' nodes: each summed once (written out here and in
            # _slot_deformation_gradient: a numba helper for it, even inline="always", made the
            # balanced insertion 21 -> 27-41 ms)
            if not done[row]:
                uy = 0.0
                uz = 0.0
                for r in range(act.shape[0]):  # _row_u written out: no call per row
                    a_ = act[r]
                    uy += s_du[a_, 2 * row, 0] * Fy[r] + s_du[a_, 2 * row, 1] * Fz[r]
                    uz += s_du[a_, 2 * row + 1, 0] * Fy[r] + s_du[a_, 2 * row + 1, 1] * Fz[r]
                memo[row, 0], memo[row, 1] = uy, uz
                done[row] = True
            y += ch_bary[c, a] * memo[row, 0]
            z += ch_bary[c, a] * memo[row, 1]
        length += math.hypot(y - py, z - pz)
        py, pz = y, z
    return length


@numba.njit(cache=True)
def _grow_channel(ch_x, ch_s, ch_arc, ch_nodes, ch_bary, ch_rows):
    n = ch_x.shape[0]
    K = ch_nodes.shape[1]
    x = np.zeros((2 * n, 2))
    s = np.zeros(2 * n)
    arc = np.zeros(2 * n)
    nd = np.zeros((2 * n, K), dtype=np.int64)
    ba = np.zeros((2 * n, K))
    rows = np.zeros((2 * n, K), dtype=np.int64)
    rows[:n] = ch_rows
    x[:n] = ch_x
    s[:n] = ch_s
    arc[:n] = ch_arc
    nd[:n] = ch_nodes
    ba[:n] = ch_bary
    return x, s, arc, nd, ba, rows


@numba.njit(cache=True)
def _grow_slots(s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target, s_active, shaft):
    c = s_idx.shape[0]
    n = 2 * c
    idx = np.zeros((n, s_idx.shape[1]), dtype=np.int64)
    w = np.zeros((n, s_w.shape[1]))
    du = np.zeros((n, s_du.shape[1], 2))
    C = np.zeros((n, n, 2, 2))
    S = np.zeros((n, n))
    dirs = np.zeros((n, 2))
    slip = np.zeros(n, dtype=np.bool_)
    uprev = np.zeros((n, 2))
    target = np.zeros(n)
    active = np.zeros(n, dtype=np.bool_)
    idx[:c] = s_idx
    w[:c] = s_w
    du[:c] = s_du
    C[:c, :c] = s_C
    S[:c, :c] = s_S
    dirs[:c] = s_dir
    slip[:c] = s_slip
    uprev[:c] = s_uprev
    target[:c] = s_target
    active[:c] = s_active
    free = np.arange(n - 1, c - 1, -1)
    full_free = np.zeros(n, dtype=np.int64)
    full_free[: free.shape[0]] = free
    shaft_out = np.zeros(max(shaft.shape[0], n), dtype=np.int64)
    shaft_out[: shaft.shape[0]] = shaft
    return (idx, w, du, C, S, dirs, slip, uprev, target, active, shaft_out, full_free,
            free.shape[0])


# ---------------------------------------------------------------------------------------------
# the compiled quasi-static run
# ---------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def run_quasi_static(mesh, params, start, store, store_slot, n_rows,  # noqa: C901
                     check_corners, check_fe, read_slot, read_cols, resume, keep_from,
                     snapshots):
    """Run one quasi-static insertion from its entry point.

    Parameters
    ----------
    mesh : KernelMesh
    params : KernelParams
    start : KernelStart
    store : ndarray (m, >= n_rows, 2)
        Per-node static response columns [m/N] on the rows (see the module docstring).
    store_slot : ndarray (n,)
        Each node's place among the run's rows (-1: none): its rows are ``2 store_slot + a``.
    n_rows : int
        The run's rows (twice its nodes with a place).
    check_corners, check_fe : ndarray (int64)
        The corner triangles and FE elements the per-frame checks visit
        (:func:`known_elements` for ``store_slot``: those the checks do not skip).
    read_slot : ndarray (n,)
        Each node's row of ``store`` (where its column is read).
    read_cols : ndarray (n_rows,) or (0,)
        The store column of each of the run's rows; empty when the run's rows are the
        store's own (``read_slot`` is then ``store_slot``). A run given the rows of its own
        corridor does work in proportion to them, not to all the store holds.
    resume : KernelResume
        The state to start from (:class:`KernelResume`: recorded by a run of the same
        ``mesh``, ``params``, start (but its depth), store and rows, whose frames before
        ``resume.frame`` were each a whole frame of this run too); ``frame`` -1
        (:func:`no_resume`): from the entry.
    keep_from : float
        Depth [m] from which the state at the start of every frame is appended to
        ``snapshots`` (``inf``: none).
    snapshots : numba.typed.List
        Where they go (:func:`snapshot_list`).

    Returns
    -------
    KernelResult
    """
    p = params
    fixed = mesh.fixed_nodes
    n2 = n_rows
    radius = p.contact_radius
    K = mesh.fe_elements.shape[1]
    W = K * (mesh.disk_offsets.shape[0] if radius > 0 else 1)
    p0 = start.p0
    q0y, q0z = start.q0[0], start.q0[1]
    entry, entry_in = start.entry, start.entry_in
    # ---- channel (entry to tip) -------------------------------------------------------------
    cap_c = 64
    ch_x = np.zeros((cap_c, 2))
    ch_s = np.zeros(cap_c)
    ch_arc = np.zeros(cap_c)
    ch_nodes = np.zeros((cap_c, K), dtype=np.int64)
    ch_bary = np.zeros((cap_c, K))
    ch_rows = np.zeros((cap_c, K), dtype=np.int64)  # row slots of the channel points' nodes
    # ---- force slots ----------------------------------------------------------------------------
    cap = 16
    s_idx = np.zeros((cap, W), dtype=np.int64)
    s_w = np.zeros((cap, W))
    s_du = np.zeros((cap, n2, 2))
    s_C = np.zeros((cap, cap, 2, 2))
    s_S = np.zeros((cap, cap))
    s_dir = np.zeros((cap, 2))
    s_slip = np.zeros(cap, dtype=np.bool_)
    s_uprev = np.zeros((cap, 2))
    s_target = np.zeros(cap)
    s_active = np.zeros(cap, dtype=np.bool_)
    shaft = np.zeros(cap, dtype=np.int64)
    n_shaft = 0
    tmp_idx = np.zeros(W, dtype=np.int64)
    tmp_w = np.zeros(W)
    # histories
    cap_h = 64
    h_tip = np.zeros(cap_h)
    h_stuck = np.zeros(cap_h, dtype=np.int64)
    h_slip = np.zeros(cap_h, dtype=np.int64)
    steps = 0
    u_full = np.zeros(n2)
    u_good = np.zeros(n2)
    umax = 0.0
    cuts = 0
    status = _COMPLETED
    reason = 0
    missing = np.zeros(0, dtype=np.int64)
    miss = np.full(1, -1, dtype=np.int64)
    # the nodal needle forces of every checked state (the caller checks them on every node)
    chk_ptr = np.zeros(17, dtype=np.int64)
    chk_nodes = np.zeros(64, dtype=np.int64)
    chk_f = np.zeros((64, 2))
    n_chk = 0

    advance = p.v * p.h
    n_frames = frames_to(advance, start.s_entry, start.depth)
    frame0 = resume.frame
    if frame0 < 0:
        frame0 = 0
        # channel point 0: the entry
        e0, b0, b1, b2 = locate_point(entry_in[0], entry_in[1], mesh.loc)
        ch_x[0, 0], ch_x[0, 1] = entry[0], entry[1]
        ch_s[0] = start.s_entry
        ch_arc[0] = 0.0
        shape_weights(mesh, e0, b0, b1, b2, 1.0, ch_nodes[0], ch_bary[0], 0)
        for a in range(K):
            ch_rows[0, a] = _row_of(ch_nodes[0, a], store_slot, fixed, miss)
        last_elem = e0
        n_ch = 1

        # first tip slot
        ok = embed_force_point(entry_in[0], entry_in[1], mesh, radius, tmp_idx, tmp_w)
        if not ok or not carries_force(tmp_idx, tmp_w, fixed):
            return KernelResult(_LEFT, REASON_ENTRY_CANNOT_CARRY, ch_x[:n_ch].copy(),
                                ch_s[:n_ch].copy(), ch_nodes[:n_ch].copy(),
                                ch_bary[:n_ch].copy(), u_full, umax, h_tip[:0].copy(),
                                h_stuck[:0].copy(), h_slip[:0].copy(), cuts, missing, n2,
                                chk_ptr[: n_chk + 1].copy(), chk_nodes[: chk_ptr[n_chk]].copy(),
                                chk_f[: chk_ptr[n_chk]].copy())
        missing = _missing_columns(tmp_idx, tmp_w, fixed, store_slot)
        if missing.shape[0]:
            return KernelResult(NEED_COLUMNS, 0, ch_x[:n_ch].copy(), ch_s[:n_ch].copy(),
                                ch_nodes[:n_ch].copy(), ch_bary[:n_ch].copy(), u_full, umax,
                                h_tip[:0].copy(), h_stuck[:0].copy(), h_slip[:0].copy(), cuts,
                                missing, n2, chk_ptr[: n_chk + 1].copy(),
                                chk_nodes[: chk_ptr[n_chk]].copy(),
                                chk_f[: chk_ptr[n_chk]].copy())
        free_slots = np.arange(cap - 1, -1, -1)
        n_free = cap
        k = free_slots[n_free - 1]
        n_free -= 1
        _fill_slot(k, tmp_idx, tmp_w, q0y, q0z, s_idx, s_w, s_du, s_C, s_S, s_dir, s_active,
                   s_slip, fixed, store, store_slot, read_slot, read_cols)
        s_uprev[k, 0] = 0.0
        s_uprev[k, 1] = 0.0
        tip = k
        tip_dir_y, tip_dir_z = q0y, q0z
        next_node_arc = 0.0 if p.with_friction else np.inf  # the next shaft node's arc [m]
        depth = start.s_entry
        gap = 0.0
    else:
        # the recorded state (slot arrays and the channel, histories and checks copied: this
        # run writes its own)
        r_i, r_f = resume.ints, resume.floats
        n_ch, last_elem, tip = r_i[_R_NCH], r_i[_R_ELEM], r_i[_R_TIP]
        n_shaft, n_free, steps = r_i[_R_NSHAFT], r_i[_R_NFREE], r_i[_R_STEPS]
        cuts, n_chk, cap = r_i[_R_CUTS], r_i[_R_NCHK], r_i[_R_CAP]
        tip_dir_y, tip_dir_z = r_f[_R_TDY], r_f[_R_TDZ]
        next_node_arc, depth, gap, umax = r_f[_R_ARC], r_f[_R_DEPTH], r_f[_R_GAP], r_f[_R_UMAX]
        s_idx, s_w = resume.s_idx.copy(), resume.s_w.copy()
        s_C, s_S, s_dir = resume.s_C.copy(), resume.s_S.copy(), resume.s_dir.copy()
        s_slip, s_uprev = resume.s_slip.copy(), resume.s_uprev.copy()
        s_target, s_active = resume.s_target.copy(), resume.s_active.copy()
        shaft, free_slots = resume.shaft.copy(), resume.free_slots.copy()
        s_du = np.zeros((cap, n2, 2))
        for a_ in range(cap):
            if s_active[a_]:
                _accumulate_response(s_du, a_, s_idx[a_], s_w[a_], fixed, store, read_slot,
                                     read_cols)
        ch_x, ch_s, ch_arc = resume.ch_x.copy(), resume.ch_s.copy(), resume.ch_arc.copy()
        ch_nodes, ch_bary = resume.ch_nodes.copy(), resume.ch_bary.copy()
        ch_rows = resume.ch_rows.copy()
        h_tip, h_stuck, h_slip = resume.h_tip.copy(), resume.h_stuck.copy(), resume.h_slip.copy()
        chk_ptr, chk_nodes, chk_f = (resume.chk_ptr.copy(), resume.chk_nodes.copy(),
                                     resume.chk_f.copy())
        u_good = resume.u_good
        u_full = u_good
    prev_start = -np.inf  # the previous frame's start depth (a state records it)

    for _frame in range(frame0, n_frames):
        if depth >= keep_from:
            snapshots.append(KernelResume(
                _frame,
                np.array([n_ch, last_elem, tip, n_shaft, n_free, steps, cuts, n_chk, cap],
                         dtype=np.int64),
                np.array([tip_dir_y, tip_dir_z, next_node_arc, depth, gap, umax, prev_start]),
                s_idx.copy(), s_w.copy(), s_C.copy(), s_S.copy(), s_dir.copy(), s_slip.copy(),
                s_uprev.copy(), s_target.copy(), s_active.copy(), shaft.copy(),
                free_slots.copy(), ch_x, ch_s, ch_arc, ch_nodes, ch_bary, ch_rows, h_tip,
                h_stuck, h_slip, chk_ptr, chk_nodes, chk_f, u_good))
        prev_start = depth
        step = min(advance, start.depth - depth)
        frame_end = depth + step
        remaining = step
        # every point's displacement along its direction now (the start of the advance)
        s_target[tip] = s_dir[tip, 0] * s_uprev[tip, 0] + s_dir[tip, 1] * s_uprev[tip, 1]
        for i in range(n_shaft):
            a_ = shaft[i]
            s_target[a_] = s_dir[a_, 0] * s_uprev[a_, 0] + s_dir[a_, 1] * s_uprev[a_, 1]
        peak = 0.0
        stop = False
        n_cut_frame = 0
        f = np.zeros(1 + n_shaft)
        u_pts = np.zeros((1 + n_shaft, 2))
        D = np.zeros((1 + n_shaft, 2))
        while True:
            J = 1 + n_shaft
            act = np.empty(J, dtype=np.int64)
            act[0] = tip
            act[1:] = shaft[:n_shaft]
            S = np.empty((J, J))
            C = np.empty((2 * J, 2 * J))
            D = np.empty((J, 2))
            slipping = np.empty(J, dtype=np.bool_)
            target = np.empty(J)
            for r in range(J):
                a_ = act[r]
                D[r, 0], D[r, 1] = s_dir[a_, 0], s_dir[a_, 1]
                slipping[r] = s_slip[a_]
                target[r] = s_target[a_]
                for c in range(J):
                    b_ = act[c]
                    S[r, c] = s_S[a_, b_]
                    for x in range(2):
                        for y in range(2):
                            C[2 * r + x, 2 * c + y] = s_C[a_, b_, x, y]
            uf = np.zeros((J, 2))
            f, u_pts, contact, cut, used = solve_frame_forces(
                S, C, D, slipping, target, uf, gap, remaining, p.kinetic_force, p.slip_force,
                p.f_threshold, p.max_passes, p.tol_penetration)
            # the needle advanced ``used``: the depth, the gap and the points' displacements
            # at this instant
            used = min(used, remaining)
            remaining -= used
            depth = frame_end - remaining
            gap -= used
            for r in range(J):
                a_ = act[r]
                s_target[a_] = D[r, 0] * u_pts[r, 0] + D[r, 1] * u_pts[r, 1]
            for r in range(1, J):
                s_slip[act[r]] = slipping[r]
            finite = True
            for r in range(J):
                if not np.isfinite(f[r]):
                    finite = False
            if not finite:
                status, reason = _DIVERGED, 1
                stop = True
                break
            f0 = f[0] if contact else 0.0
            peak = max(peak, min(f0, p.f_threshold))
            if not cut:
                break
            if n_cut_frame >= p.max_cuts:
                status, reason = _DIVERGED, 4
                stop = True
                break
            # ---- cut: the channel end advances (the fields only where needed) -----------
            Fy = np.empty(J)
            Fz = np.empty(J)
            for r in range(J):
                Fy[r] = f[r] * D[r, 0]
                Fz[r] = f[r] * D[r, 1]
            Fy_bg = Fy.copy()
            Fz_bg = Fz.copy()
            Fy_bg[0] = 0.0  # without the tip's own load
            Fz_bg[0] = 0.0
            xt_y, xt_z = ch_x[n_ch - 1, 0], ch_x[n_ch - 1, 1]
            F = _slot_deformation_gradient(xt_y, xt_z, act, Fy_bg, Fz_bg, s_du, mesh, radius,
                                           store_slot, miss)
            if miss[0] >= 0:
                break
            # the bevel side current at the tip's depth: where it reached the channel end
            sgn = p.sign
            if start.flip_depths.shape[0]:
                sgn = bevel_sign_at(p.sign, start.flip_depths, depth + min(gap, 0.0))
            dXy, dXz = material_cut(F, tip_dir_y, tip_dir_z, sgn, p.theta_d, p.cut_step)
            xn_y, xn_z = xt_y + dXy, xt_z + dXz
            dl = math.sqrt(dXy * dXy + dXz * dXz)
            ended, has_stop, stop_y, stop_z = cut_segment_end(xt_y, xt_z, dXy, dXz, mesh)
            if ended >= 0:
                status = ended
                if has_stop and math.hypot(stop_y - xt_y, stop_z - xt_z) > 0:
                    if n_ch == ch_x.shape[0]:
                        ch_x, ch_s, ch_arc, ch_nodes, ch_bary, ch_rows = _grow_channel(
                            ch_x, ch_s, ch_arc, ch_nodes, ch_bary, ch_rows)
                    ch_x[n_ch, 0], ch_x[n_ch, 1] = stop_y, stop_z
                    ch_s[n_ch] = depth
                    ch_arc[n_ch] = ch_arc[n_ch - 1] + math.hypot(stop_y - xt_y, stop_z - xt_z)
                    last_elem = embed_channel_point(stop_y - p.nudge * dXy / dl,
                                                    stop_z - p.nudge * dXz / dl, stop_y,
                                                    stop_z, mesh, last_elem, ch_nodes, ch_bary,
                                                    n_ch)
                    for a in range(K):
                        ch_rows[n_ch, a] = _row_of(ch_nodes[n_ch, a], store_slot, fixed, miss)
                    n_ch += 1
                stop = True
                break
            ok = embed_force_point(xn_y, xn_z, mesh, radius, tmp_idx, tmp_w)
            if ok:
                missing = _missing_columns(tmp_idx, tmp_w, fixed, store_slot)
                if missing.shape[0]:
                    return KernelResult(NEED_COLUMNS, 0, ch_x[:n_ch].copy(),
                                        ch_s[:n_ch].copy(), ch_nodes[:n_ch].copy(),
                                        ch_bary[:n_ch].copy(), u_full, umax, h_tip[:0].copy(),
                                        h_stuck[:0].copy(), h_slip[:0].copy(), cuts, missing,
                                        n2,
                                        chk_ptr[: n_chk + 1].copy(),
                                        chk_nodes[: chk_ptr[n_chk]].copy(),
                                        chk_f[: chk_ptr[n_chk]].copy())
            if n_ch == ch_x.shape[0]:
                ch_x, ch_s, ch_arc, ch_nodes, ch_bary, ch_rows = _grow_channel(
                    ch_x, ch_s, ch_arc, ch_nodes, ch_bary, ch_rows)
            ch_x[n_ch, 0], ch_x[n_ch, 1] = xn_y, xn_z
            ch_s[n_ch] = depth
            ch_arc[n_ch] = ch_arc[n_ch - 1] + dl
            last_elem = embed_channel_point(xn_y, xn_z, xn_y, xn_z, mesh, last_elem, ch_nodes,
                                            ch_bary, n_ch)
            for a in range(K):
                ch_rows[n_ch, a] = _row_of(ch_nodes[n_ch, a], store_slot, fixed, miss)
            n_ch += 1
            old = tip
            if not ok:
                status = _LEFT
                stop = True
                break
            if not carries_force(tmp_idx, tmp_w, fixed):
                status, reason = _HIT_FIXED, REASON_TIP_HELD
                stop = True
                break
            if n_free == 0:
                (s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target, s_active,
                 shaft, free_slots, n_free) = _grow_slots(
                    s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target, s_active,
                    shaft)
                cap = s_idx.shape[0]
            k = free_slots[n_free - 1]
            n_free -= 1
            _fill_slot(k, tmp_idx, tmp_w, dXy / dl, dXz / dl, s_idx, s_w, s_du, s_C, s_S, s_dir,
                       s_active, s_slip, fixed, store, store_slot, read_slot, read_cols)
            # displacement at the new tip and the gap, under this solve's forces
            _slot_rest(k, act, Fy, Fz, s_idx, s_w, s_du, s_dir, s_uprev, s_target,
                       store_slot, fixed, miss)
            gap = _gap_forces(ch_x, ch_rows, ch_bary, n_ch, act, Fy, Fz, s_du, p0) - depth
            if miss[0] >= 0:
                break
            cuts += 1
            n_cut_frame += 1
            # the shaft nodes whose stretch this cut completed, stuck where they are (made
            # before the old tip's slot is released: act still reads its response)
            while shaft_node_due(next_node_arc, ch_arc[n_ch - 1], p.shaft_node_spacing):
                node_y, node_z, ty, tz = channel_point_at(ch_x, ch_arc, n_ch, next_node_arc)
                next_node_arc += p.shaft_node_spacing
                if not embed_force_point(node_y, node_z, mesh, radius, tmp_idx, tmp_w):
                    continue
                missing = _missing_columns(tmp_idx, tmp_w, fixed, store_slot)
                if missing.shape[0]:
                    miss[0] = missing[0]
                    break
                if n_free == 0:
                    (s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target, s_active,
                     shaft, free_slots, n_free) = _grow_slots(
                        s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target,
                        s_active, shaft)
                    cap = s_idx.shape[0]
                node = free_slots[n_free - 1]
                n_free -= 1
                _fill_slot(node, tmp_idx, tmp_w, ty, tz, s_idx, s_w, s_du, s_C, s_S, s_dir,
                           s_active, s_slip, fixed, store, store_slot, read_slot, read_cols)
                _slot_rest(node, act, Fy, Fz, s_idx, s_w, s_du, s_dir, s_uprev, s_target,
                           store_slot, fixed, miss)
                # (``shaft`` has a place per slot: _grow_slots grows it with them)
                shaft[n_shaft] = node
                n_shaft += 1
            if miss[0] >= 0:
                break
            # a released slot is never read again until it is overwritten by a new point
            s_active[old] = False
            free_slots[n_free] = old
            n_free += 1
            tip = k
            tip_dir_y, tip_dir_z = dXy / dl, dXz / dl
        depth = frame_end
        if miss[0] >= 0:
            break
        if status == _DIVERGED and (reason == 1 or reason == 4):
            u_full = u_good
            break
        # ---- end of frame ----------------------------------------------------------------
        J = 1 + n_shaft
        act = np.empty(J, dtype=np.int64)
        act[0] = tip
        act[1:] = shaft[:n_shaft]
        n_sl = 0
        for r in range(1, J):
            a_ = shaft[r - 1]
            du_t = D[r, 0] * (u_pts[r, 0] - s_uprev[a_, 0]) + D[r, 1] * (u_pts[r, 1]
                                                                        - s_uprev[a_, 1])
            s_slip[a_] = next_slipping(s_slip[a_], f[r], p.v - du_t / p.h, p.slip_force,
                                       p.stick_speed)
        for r in range(J):
            a_ = tip if r == 0 else shaft[r - 1]
            s_uprev[a_, 0], s_uprev[a_, 1] = u_pts[r, 0], u_pts[r, 1]
        for r in range(1, J):
            if s_slip[shaft[r - 1]]:
                n_sl += 1
        Fy = np.empty(J)
        Fz = np.empty(J)
        for r in range(J):
            Fy[r] = f[r] * D[r, 0]
            Fz[r] = f[r] * D[r, 1]
        gap = _gap_forces(ch_x, ch_rows, ch_bary, n_ch, act, Fy, Fz, s_du, p0) - depth
        if miss[0] >= 0:
            break
        if check_every_k(_frame, n_frames, p.check_every) or stop:
            u_new = np.zeros(n2)
            for r in range(J):
                a_ = act[r]
                for i in range(n2):
                    u_new[i] += s_du[a_, i, 0] * Fy[r] + s_du[a_, i, 1] * Fz[r]
            why, frame_umax = check_field_on(mesh, u_new, store_slot, check_corners,
                                             check_fe)
            if n_chk + 1 == chk_ptr.shape[0]:
                chk_ptr = np.concatenate((chk_ptr, np.zeros(chk_ptr.shape[0], np.int64)))
            e0_ = chk_ptr[n_chk]
            need = e0_ + J * W
            if need > chk_nodes.shape[0]:
                grow = max(need, 2 * chk_nodes.shape[0])
                more_n = np.zeros(grow, dtype=np.int64)
                more_n[:e0_] = chk_nodes[:e0_]
                more_f = np.zeros((grow, 2))
                more_f[:e0_] = chk_f[:e0_]
                chk_nodes, chk_f = more_n, more_f
            q = e0_  # the loaded entries only (an embedding's tail has weight 0)
            for r in range(J):
                a_ = act[r]
                for pp in range(W):
                    if s_w[a_, pp] != 0.0:
                        chk_nodes[q] = s_idx[a_, pp]
                        chk_f[q, 0] = s_w[a_, pp] * Fy[r]
                        chk_f[q, 1] = s_w[a_, pp] * Fz[r]
                        q += 1
            n_chk += 1
            chk_ptr[n_chk] = q
            if why:
                status, reason = _DIVERGED, why
            if status == _DIVERGED:
                u_full = u_good
            else:
                umax = max(umax, frame_umax)
                u_full = u_new
                u_good = u_new
        if steps == h_tip.shape[0]:
            h_tip = np.concatenate((h_tip, np.zeros(steps)))
            h_stuck = np.concatenate((h_stuck, np.zeros(steps, dtype=np.int64)))
            h_slip = np.concatenate((h_slip, np.zeros(steps, dtype=np.int64)))
        h_tip[steps] = peak
        h_stuck[steps] = n_shaft - n_sl
        h_slip[steps] = n_sl
        steps += 1
        if stop or status == _DIVERGED:
            break
    if miss[0] >= 0:
        missing = miss.copy()
        return KernelResult(NEED_COLUMNS, 0, ch_x[:n_ch].copy(), ch_s[:n_ch].copy(),
                            ch_nodes[:n_ch].copy(), ch_bary[:n_ch].copy(), u_full, umax,
                            h_tip[:0].copy(), h_stuck[:0].copy(), h_slip[:0].copy(), cuts,
                            missing, n2,
                            chk_ptr[: n_chk + 1].copy(),
                            chk_nodes[: chk_ptr[n_chk]].copy(), chk_f[: chk_ptr[n_chk]].copy())
    return KernelResult(status, reason, ch_x[:n_ch].copy(), ch_s[:n_ch].copy(),
                        ch_nodes[:n_ch].copy(), ch_bary[:n_ch].copy(), u_full, umax,
                        h_tip[:steps].copy(), h_stuck[:steps].copy(), h_slip[:steps].copy(),
                        cuts, missing[:0].copy(), n2,
                        chk_ptr[: n_chk + 1].copy(),
                        chk_nodes[: chk_ptr[n_chk]].copy(), chk_f[: chk_ptr[n_chk]].copy())
