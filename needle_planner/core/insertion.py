"""NeedleSim(X, M, N): bevel-tip needle insertion through deforming tissue (paper §III).

Model
-----
The needle base moves on the line ``z = z0``: the needle starts at ``p0 = (y0, z0)`` pointing
along ``direction(theta)`` and is pushed ``insertion_speed * time_step`` further every frame.
Outside the tissue it is straight and supported. Inside, it lies in the channel it has cut.

The channel is a polyline of *material* points embedded in the fixed tissue mesh (barycentric
coupling, each needle force spread over ``contact_radius``). This is the paper's "node kept at
the tip and nodes along the shaft" scheme with one change: instead of moving mesh nodes in the
material frame and re-meshing around them, the needle's points are embedded in the elements
they lie in. No element is ever moved, so no element can invert or degenerate through cutting,
the stiffness matrix and its factorization stay valid for the whole insertion, and the coupling
condenses onto the needle's points (a small dense system per frame, built from cached
integrator responses — the "condensation onto the needle's nodes" strategy).

Per frame, with ``h`` the frame time step and ``v`` the insertion speed:

* the **tip** (end of the channel) is in contact when the needle length past ``p0``,
  ``depth``, exceeds the world length of the straight part plus the deformed channel; then the
  tip pushes the channel end along the needle axis ``q`` (unilateral: it never pulls) by the
  penetration;
* **shaft nodes** (the channel's material points ``shaft_node_spacing`` apart in material arc
  length from the entry, each carrying friction once the channel end is half a spacing past
  it, :func:`.friction.shaft_node_due`) are STUCK — moved ``v h``
  along the needle tangent with it — or SLIPPING — loaded by the rate-independent dynamic
  friction force ``kinetic_friction * insertion_speed`` [N] opposing the slip, sticking again
  in the same solve when the slip would reverse under it; see :mod:`.friction`;
* the scalar needle forces (axial at the tip, tangential on the shaft) solve one linear system;
  stuck nodes whose holding force exceeds ``slip_force`` slip within the same frame;
* when the tip force along the cutting direction reaches ``cut_force`` the channel end
  advances ``cut_step`` (see :mod:`.cutting`): at the needle advance within the frame where it
  does, with the shaft moved by that advance (:mod:`.needle_coupling`), the frame continuing
  from there with the rest of its advance; several cuts per frame are allowed, so the
  rigid-tissue limit reproduces the constant-curvature circle exactly;
* a plan's bevel flips (``plan.flip_depths``) act on the cuts: each cut turns toward the bevel
  side current at the tip's depth, the insertion depth at which the tip reached the channel
  end it cuts from (the needle depth plus the contact gap, :func:`.cutting.bevel_sign_at`),
  so the rigid-tissue limit is the kinematic chain of arcs (:mod:`.kinematic`);
* reaching a rigid region, crossing a fixed boundary edge or leaving the tissue through a free
  edge ends the insertion with the matching status. Non-finite forces, an inverted element or a
  runaway displacement end it with ``diverged``.

The material path is reported with ``s`` = the insertion depth (needle length past ``p0``) at
which the tip reached each point, so ``p_s`` up to ``s`` does not depend on inserting further:
the planner's implied-``d`` rule relies on exactly this.

Linearization: needle directions are the material tangents of the channel, and the contact
gap is evaluated from the exact deformed geometry at the end of each frame, so its
linearization error is corrected in the next frame. The cut direction is mapped to the
material frame with the deformation gradient of the tissue around the tip *without the tip's
own load*: in 2D the strain under a point force is singular (its value in the tip's element
depends on the mesh and on where in the element the tip lies), while the deformation made by
the rest of the needle (shaft friction, the loads left by earlier cuts) is smooth. With this
choice the path converges at first order in the cut step and, without friction, reproduces
the rigid-tissue polygon exactly.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np
import scipy.spatial

from needle_planner.core.contact_disk import disk_rule_for_mesh
from needle_planner.core.cutting import bevel_sign_at, cut_threshold, material_cut
from needle_planner.core.elements import element_for, element_rules
from needle_planner.core.fem import shape_gradients, tissue_model
from needle_planner.core.friction import (
    FrictionState,
    kinetic_force,
    shaft_node_due,
    update_friction_states,
)
from needle_planner.core.geometry import bevel_sign, direction, ray_polygon_entry
from needle_planner.core.insertion_fast import (
    NEED_COLUMNS,
    REASON_ENTRY_CANNOT_CARRY,
    REASON_TIP_HELD,
    RESUME_OWN_FIELDS,
    RESUME_SHARED_FIELDS,
    KernelMesh,
    KernelParams,
    KernelStart,
    carries_force,
    channel_point_at,
    check_field,
    check_fields,
    cut_segment_end,
    embed_channel_point,
    embed_force_point,
    field_deformation_gradient,
    known_elements,
    no_resume,
    run_quasi_static,
    snapshot_at,
    snapshot_count,
    snapshot_list,
    state_forces,
)
from needle_planner.core.integrators import make_integrator
from needle_planner.core.locate import PointLocator
from needle_planner.core.mesh import (
    DisplayMesh,
    build_mesh,
    display_mesh,
    element_signed_areas,
    quadratic_mesh,
)
from needle_planner.core.needle_coupling import solve_frame_forces
from needle_planner.core.parallel import PARALLEL_CALL
from needle_planner.core.paths import (
    DIVERGED_REASONS,
    STATUS_MESSAGES,
    InsertionFrame,
    InsertionPlan,
    InsertionResult,
    InsertionStatus,
    continuous_cut_path,
    frames_to,
)
from needle_planner.core.sparse_inverse import ForwardPaths, SparseInverse, reserved

logger = logging.getLogger(__name__)

#: cap on cuts within one frame (a frame can need vh / cut_step of them)
MAX_CUTS_PER_FRAME = 100_000
#: a compiled run's store columns when its rows are the store's own (the dense compliance)
_NO_COLUMNS = np.zeros(0, dtype=np.int64)
_NO_RESUME = no_resume()  # the kernel's ``resume`` of a run from its entry
#: the message of a stop whose new tip lies on nodes the supports hold (REASON_TIP_HELD)
TIP_HELD_MESSAGE = ("the tip cannot carry a force there: the tissue around it is held by the "
                    "supports")
#: frames between two divergence checks (every element's orientation, the largest
#: displacement); the last frame and a stop are always checked
CHECK_EVERY = 5
#: passes of the stick→slip active-set iteration within one frame
MAX_FRICTION_PASSES = 20
#: compiled passes of one large-model insertion (each adds the response columns the last one
#: missed) before the interpreted run takes over
MAX_COMPILED_PASSES = 20


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
def _gather(idx: np.ndarray, w: np.ndarray, field2n: np.ndarray) -> np.ndarray:
    """Interpolate a nodal field at embedded points.

    ``idx``/``w``: ``(J, P)`` node indices and weights; ``field2n``: ``(2n,)`` or ``(2n, c)``.
    Returns ``(J, 2)`` or ``(J, 2, c)``.
    """
    if field2n.ndim == 1:
        out = np.empty((idx.shape[0], 2))
        out[:, 0] = np.einsum("jp,jp->j", field2n[2 * idx], w)
        out[:, 1] = np.einsum("jp,jp->j", field2n[2 * idx + 1], w)
        return out
    out = np.empty((idx.shape[0], 2, field2n.shape[1]))
    out[:, 0] = np.einsum("jpc,jp->jc", field2n[2 * idx], w)
    out[:, 1] = np.einsum("jpc,jp->jc", field2n[2 * idx + 1], w)
    return out


#: checked states whose fields :func:`checked_fields` solves in one call (a run's new states
#: go together, up to this many held at once; ``SparseInverse.solve`` runs them in passes of
#: ``sparse_inverse.SOLVE_BLOCK``)
CHECK_BLOCK = 48
#: memory cap [bytes] of a simulator's :class:`CheckedStates` (0: no cache)
CHECKED_STATES_BYTES = 64 * 2**20
#: a compiled run keeps its state at the start of each frame of its last this many cut steps
#: (or frames, the longer), so that a later run of the same plan to a depth there resumes
#: from it (:meth:`NeedleSimulator._resumed`): a plan's depth placed at a level's nearest
#: approach (``verify._placed``: a run four cut steps deeper) or a lower level's run of a
#: plan placed above, a few cut steps back
RESUME_STEPS = 20
#: threads of :meth:`NeedleSimulator.simulate_plans`'s kernel calls
BATCH_THREADS = 2
#: bytes of the kept runs' states a simulator holds at most (the last runs' are kept; a state
#: of the default scene's runs at ``accurate`` ~0.19 MB, most of it the slots' couplings)
RESUME_BYTES = 32 * 2**20


class CheckedStates:
    """The verdicts of :func:`checked_fields`' states for one model, keyed on their forces.

    A checked state's field ``K^-1 F`` is a function of its nodal forces only (the model, mesh
    and rows fixed): :meth:`~.sparse_inverse.SparseInverse.solve` gives each column the same
    numbers whatever other columns it is solved with, and without it each state is solved
    alone. So the same forces give the same field, bit for bit, and the same verdict. Runs of
    one plan ``(y0, theta, bevel)`` to different depths share their first frames (the
    insertion is causal), so every checked state but the last of the shallower run is one of
    the deeper run's: a verification's placed deeper run, the run at the plan's depth and a
    correction's run of the same plan share all but their last states. The key is the state's
    exact input (its nodes and forces as bytes; compared whole, not by a hash), the value its
    ``(reason, umax)`` and, for a state that ended a run, its field. Least recently used
    states are dropped beyond ``max_bytes``.
    """

    def __init__(self, max_bytes: int = CHECKED_STATES_BYTES) -> None:
        self.max_bytes = int(max_bytes)
        self._states: OrderedDict[bytes, tuple] = OrderedDict()
        self.nbytes = 0
        self._owner: tuple | None = None  # (model, mesh, rows) the verdicts belong to
        self.hits = 0
        self.misses = 0

    def clear(self) -> None:
        """Drop every state."""
        self._states.clear()
        self.nbytes = 0

    def bind(self, model, mesh, rows) -> None:
        """Use the cache for ``(model, mesh, rows)`` (cleared when they are not the last)."""
        owner = (model, mesh, rows)
        if self._owner is None or any(a is not b for a, b in zip(self._owner, owner)):
            self.clear()
            self._owner = owner

    def get(self, key: bytes, want_field: bool):
        """The state's ``(verdict, field)``; None when unknown or its wanted field not kept."""
        hit = self._states.get(key)
        if hit is None or (want_field and hit[1] is None):
            self.misses += 1
            return None
        self._states.move_to_end(key)
        self.hits += 1
        return hit

    @staticmethod
    def _size(key: bytes, u: np.ndarray | None) -> int:
        """Bytes one state holds (its key, 16 for its verdict, its field)."""
        return len(key) + 16 + (0 if u is None else u.nbytes)

    def put(self, key: bytes, verdict: tuple[int, float], u: np.ndarray | None) -> None:
        """Keep a state's verdict ``(reason, umax)`` (and its field ``u``, for a run's last)."""
        size = self._size(key, u)
        if size > self.max_bytes:
            return
        old = self._states.pop(key, None)
        if old is not None:
            self.nbytes -= self._size(key, old[1])
            if u is None and old[1] is not None:
                u = old[1]  # keep the field a run's end left
                size = self._size(key, u)
        self._states[key] = (verdict, u)
        self.nbytes += size
        while self.nbytes > self.max_bytes:
            k, entry = self._states.popitem(last=False)
            self.nbytes -= self._size(k, entry[1])


def _state_key(nodes: np.ndarray, forces: np.ndarray) -> bytes:
    """The exact input of one checked state: its nodes and their forces."""
    return (np.ascontiguousarray(nodes, dtype=np.int64).tobytes()
            + np.ascontiguousarray(forces, dtype=np.float64).tobytes())


def checked_fields(model, mesh, rows: np.ndarray, out, cache: CheckedStates | None = None,
                   solve=None) -> tuple[np.ndarray, float] | None:
    """The compiled run's checked states solved and checked on every node.

    ``out`` (:class:`~.insertion_fast.KernelResult`) holds the nodal needle forces of every
    state the kernel checked (every ``check_every`` frames, the last one and a stop); each
    field ``K^-1 F`` is solved and checked whole with :func:`~.insertion_fast.check_field`,
    the interpreted loop's checks (a solve's fields together, in threads:
    :func:`~.insertion_fast.check_fields`, the same verdicts). Returns ``(u, umax)``: the last
    state's field (2N,) [m] and the largest nodal displacement of all checked states [m] (the
    undeformed tissue when none was checked: no frame ran, or the run diverged before its
    first check); None when a check fails (the interpreted loop then stops there). ``solve``:
    the fields of full-length forces (n_dofs, k), each column a function of its own forces (a
    large model's run passes its :meth:`~.sparse_inverse.SparseInverse.solve`, which visits
    only the rows the forces reach; None: ``model.solve_static`` one state at a time). The
    states ``cache`` (:class:`CheckedStates`) does not hold are solved together, up to
    :data:`CHECK_BLOCK` a solve, in order; a state it holds takes the verdict (and, for the
    last state, the field) found then: the same numbers as solving it again.
    """
    ptr = np.asarray(out.check_ptr)
    n = int(model.n_dofs)
    n_checks = ptr.size - 1
    if cache is not None:
        cache.bind(model, mesh, rows)
    umax, u = 0.0, None
    todo: list[tuple[int, bytes | None]] = []
    for c in range(n_checks):
        last = c == n_checks - 1
        key = None
        if cache is not None:
            key = _state_key(out.check_nodes[ptr[c] : ptr[c + 1]],
                             out.check_forces[ptr[c] : ptr[c + 1]])
            hit = cache.get(key, want_field=last)
            if hit is not None:
                why, frame_umax = hit[0]
                if why:
                    return None
                umax = max(umax, frame_umax)
                if last:
                    u = hit[1].copy()
                continue
        todo.append((c, key))
    step = CHECK_BLOCK if solve is not None else 1
    for b0 in range(0, len(todo), step):
        part = todo[b0 : b0 + step]
        forces = state_forces(ptr, np.asarray(out.check_nodes), np.asarray(out.check_forces),
                              np.array([c for c, _ in part], dtype=np.int64), n)
        fields = np.ascontiguousarray((solve or model.solve_static)(forces))
        if fields.ndim == 1:
            fields = fields[:, None]
        with PARALLEL_CALL:
            reasons, umaxes = check_fields(mesh, fields, rows)
        for k, (c, key) in enumerate(part):
            field = fields[:, k]
            why, frame_umax = reasons[k], umaxes[k]
            last = c == n_checks - 1
            if cache is not None:
                cache.put(key, (int(why), float(frame_umax)),
                          field.copy() if last and not why else None)
            if why:
                return None
            umax = max(umax, float(frame_umax))
            if last:
                u = field.copy()
    if u is None:
        u = np.zeros(n)
    return u, umax


def observed_curvature(path: np.ndarray, s: np.ndarray, sign: float,
                       flip_depths: np.ndarray, window: float) -> float | None:
    """Curvature [1/m] toward the bevel of a material cut path over its last ``window`` [m].

    Parameters
    ----------
    path : numpy.ndarray
        Channel points (k, 2) [m] from the entry to the tip (material frame).
    s : numpy.ndarray
        Insertion depth [m] at which each point was cut (k,).
    sign : float
        The plan's starting bevel sign (+1 left: the heading ``atan2(dy, dz)`` grows).
    flip_depths : numpy.ndarray
        The plan's bevel flip depths [m] (sorted; may be empty).
    window : float
        Arc length [m] of the path's end used.

    Returns
    -------
    float or None
        ``sum(b_i dphi_i) / sum(ds_i)`` over the segments in the window, ``dphi_i`` the heading
        turn into segment ``i``, ``ds_i`` its length and ``b_i`` the bevel sign of its cut (the
        rigid-tissue value is ``deflection_angle / cut_step``); None with fewer than three
        segments.
    """
    seg = np.diff(np.asarray(path, dtype=float), axis=0)
    ds = np.hypot(seg[:, 0], seg[:, 1])
    keep = ds > 0
    seg, ds, cut_s = seg[keep], ds[keep], np.asarray(s, dtype=float)[1:][keep]
    if len(ds) < 3:
        return None
    phi = np.arctan2(seg[:, 0], seg[:, 1])
    turn = np.angle(np.exp(1j * np.diff(phi)))
    from_end = np.cumsum(ds[::-1])[::-1]  # arc length from each segment's start to the tip
    use = from_end[1:] <= max(float(window), 0.0)
    if use.sum() < 2:
        use[-2:] = True
    flips = np.asarray(flip_depths, dtype=float)
    bevel = np.array([bevel_sign_at(float(sign), flips, float(x)) for x in cut_s[1:][use]])
    return float(np.sum(bevel * turn[use]) / np.sum(ds[1:][use]))


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > 0 else v


class _NeedleNodes:
    """The force-carrying needle points (tip and shaft nodes) and their coupling.

    A slot holds a point's embedding (node indices ``idx`` and weights ``w``), its integrator
    response columns (``du``, ``dv``: the tissue state after one frame under unit y and z forces
    at the point), its needle direction ``dirs`` (material frame), friction ``state``,
    displacement ``u_prev`` at the end of the last frame, stuck ``target`` (tangential
    displacement it must have this frame). ``compliance`` holds the 2×2
    blocks ``C_jk = B_j du_k`` between slots and ``S`` their projections on the directions,
    ``S_jk = d_j · C_jk d_k``, kept up to date as slots come and go.
    """

    def __init__(self, n_dofs: int, width: int, capacity: int = 16) -> None:
        self.n_dofs = n_dofs
        self.width = width
        self.cap = 0
        self.free_slots: list[int] = []
        self._grow(capacity)

    def _grow(self, cap: int) -> None:
        old = self.__dict__.copy() if self.cap else None
        c = self.cap
        self.idx = np.zeros((cap, self.width), dtype=np.int64)
        self.w = np.zeros((cap, self.width))
        self.du = np.zeros((self.n_dofs, 2 * cap))
        self.dv = np.zeros((self.n_dofs, 2 * cap))
        self.compliance = np.zeros((2 * cap, 2 * cap))
        self.S = np.zeros((cap, cap))
        self.dirs = np.zeros((cap, 2))
        self.state = np.zeros(cap, dtype=np.int64)
        self.u_prev = np.zeros((cap, 2))
        self.target = np.zeros(cap)
        self.active = np.zeros(cap, dtype=bool)
        if old is not None:
            for name in ("idx", "w", "dirs", "state", "u_prev", "target", "active"):
                getattr(self, name)[:c] = old[name]
            self.du[:, : 2 * c], self.dv[:, : 2 * c] = old["du"], old["dv"]
            self.compliance[: 2 * c, : 2 * c] = old["compliance"]
            self.S[:c, :c] = old["S"]
        self.free_slots.extend(range(cap - 1, c - 1, -1))
        self.cap = cap

    def add(self, idx: np.ndarray, w: np.ndarray, du: np.ndarray, dv: np.ndarray,
            direction_m: np.ndarray) -> int:
        """Store a new point; returns its slot."""
        if not self.free_slots:
            self._grow(2 * self.cap)
        k = self.free_slots.pop()
        self.idx[k], self.w[k] = idx, w
        self.du[:, 2 * k : 2 * k + 2], self.dv[:, 2 * k : 2 * k + 2] = du, dv
        self.active[k] = True
        self.state[k] = FrictionState.STUCK
        act = np.flatnonzero(self.active)
        cols = _gather(self.idx[act], self.w[act], du)  # (J, 2, 2): response at every point
        rows = _gather(idx[None, :], w[None, :], self.du)[0]  # (2, 2 cap)
        self.compliance[2 * k : 2 * k + 2, :] = rows
        blocks = self.compliance.reshape(self.cap, 2, self.cap, 2)
        blocks[act, :, k, :] = cols
        self.u_prev[k] = 0.0
        self.set_direction(k, direction_m)
        return k

    def set_direction(self, k: int, direction_m: np.ndarray) -> None:
        """Set a slot's needle direction and refresh its row and column of ``S``."""
        self.dirs[k] = direction_m
        act = np.flatnonzero(self.active)
        blocks = self.compliance.reshape(self.cap, 2, self.cap, 2)
        d_act = self.dirs[act]
        row = blocks[k][:, act].transpose(1, 0, 2)  # (J, 2, 2): C_kj
        self.S[k, act] = np.einsum("a,jab,jb->j", direction_m, row, d_act)
        self.S[act, k] = np.einsum("ja,jab,b->j", d_act, blocks[act, :, k, :], direction_m)

    def remove(self, k: int) -> None:
        """Free a slot."""
        self.active[k] = False
        self.du[:, 2 * k : 2 * k + 2] = 0.0
        self.dv[:, 2 * k : 2 * k + 2] = 0.0
        self.compliance[2 * k : 2 * k + 2, :] = 0.0
        self.compliance[:, 2 * k : 2 * k + 2] = 0.0
        self.S[k, :] = 0.0
        self.S[:, k] = 0.0
        self.free_slots.append(k)

    def at(self, slots: np.ndarray, field2n: np.ndarray) -> np.ndarray:
        """Field (2n,) interpolated at the slots' points, (J, 2)."""
        return _gather(self.idx[slots], self.w[slots], field2n)

    def columns(self, slots: np.ndarray) -> np.ndarray:
        """Column indices of the slots' y and z response columns, in slot order."""
        cols = np.empty(2 * len(slots), dtype=np.int64)
        cols[0::2] = 2 * slots
        cols[1::2] = 2 * slots + 1
        return cols


# ---------------------------------------------------------------------------------------------
# the simulator
# ---------------------------------------------------------------------------------------------
def scene_element(scene: Any) -> str:
    """The finite element of a scene's tissue model (``mesh.element``, ``auto`` resolved).

    ``auto`` applies :func:`.elements.element_for` to the Poisson ratios of the deformable
    materials (the tissue's and its non-rigid regions').
    """
    return element_for(scene.mesh.element, _deformable_poisson_ratios(scene))


def scene_element_rules(scene: Any) -> tuple[str, ...]:
    """The element rule that fired for a scene (:func:`.elements.element_rules`), or ``()``."""
    return element_rules(scene.mesh.element, _deformable_poisson_ratios(scene))


def _deformable_poisson_ratios(scene: Any) -> list[float]:
    tissue = scene.tissue
    return [tissue.material.poisson_ratio] + [
        r.material.poisson_ratio for r in tissue.regions if not r.material.rigid]


def scene_display_mesh(scene: Any) -> DisplayMesh:
    """The scene's mesh at rest as pictures draw it (6-node elements for a P2 scene)."""
    mesh = build_mesh(scene)
    return display_mesh(mesh, quadratic_mesh(mesh) if scene_element(scene) == "p2" else None)


class _Resumable(NamedTuple):
    """A compiled run's states near its end (:meth:`NeedleSimulator._resumed`)."""

    depth: float  # the run's depth [m]
    states: Any  # its KernelResume at the start of each frame of its end (a typed list)
    first: int  # the frame of its first state
    count: int  # how many states
    # the run's rows: store_slot, read_cols, n_rows, the checks' corner and FE elements
    rows: tuple
    epoch: int  # the row store's epoch when it ran (a compacted store moved its columns)
    nbytes: int  # bytes of its states' arrays, at most (one the states share counted once)


class NeedleSimulator:
    """Simulate bevel-tip needle insertions in one tissue model (mesh and model built once).

    The needle's points are embedded in the model's elements: with CST through the barycentric
    coordinates of the point in its triangle, with P2 (``model.element == "p2"``) through the
    six quadratic shape functions at those coordinates (the triangle's sides are straight, so
    point location is the same); the needle forces are spread with the same weights.

    Parameters
    ----------
    model : needle_planner.core.fem.TissueModel or P2TissueModel
        Linear-elastic tissue model (its ``mesh`` is the material frame).
    needle : needle_planner.core.scene.NeedleParams
        Needle model N.
    integrator : Integrator
        Time integrator of the tissue (``quasi_static``, ``implicit`` or ``explicit``); its
        ``time_step`` is the frame duration ``h``.
    z0 : float
        The base line ``z = z0`` [m].
    boundary : numpy.ndarray
        Outer tissue polygon (CCW, material frame) used to find the entry point.
    locator : needle_planner.core.locate.PointLocator, optional
        Point locator of ``model.mesh`` (built when omitted).
    model_rules : tuple of str
        Model-reduction rules that built ``model``, reported in every result's ``rules``.
    """

    def __init__(self, model, needle, integrator, z0: float, boundary: np.ndarray, locator=None,
                 model_rules: tuple[str, ...] = ()):
        self.model = model
        self.mesh = model.mesh
        self.needle = needle
        self.integrator = integrator
        self.z0 = float(z0)
        self.boundary = np.asarray(boundary, dtype=float)
        if locator is None:
            locator = PointLocator(self.mesh)
        self.locator = locator
        #: run quasi-static insertions without frames in the compiled kernel
        #: (:mod:`.insertion_fast`); False forces the interpreted reference run
        self.use_compiled = True
        #: largest model (DOFs) whose compliance columns are all computed at once (one
        #: multi-right-hand-side solve); larger models compute the columns the needle touches
        self.dense_max_dofs = 4000
        self._dense = False
        #: memory cap of the per-node response store [bytes]
        self.response_cache_bytes = 256 * 2**20
        #: half-width [m] (beyond the contact radius) of the corridor around a plan's
        #: rigid-tissue arc whose columns a large model computes before a compiled run
        self.corridor_margin = 0.5e-3
        #: radius [m] of the neighbourhood whose columns are added when a compiled run
        #: reaches a node outside the corridor
        self.fetch_radius = 1.5e-3
        #: the corridor of a large model follows the curvature of the needle's material path
        #: (observed in the failed pass, or in the last run); False: the rigid-tissue arc (the
        #: rule before issue 12's friction, kept for comparison)
        self.follow_curvature = True
        #: arc length [m] of the end of a failed pass's path whose curvature predicts the path
        #: ahead (:func:`observed_curvature`)
        self.curvature_window = 5.0e-3
        #: material-path curvature over the rigid-tissue curvature observed in this
        #: simulator's last compiled run of a large model (``curvature_seen``; 1 before any):
        #: the next plan's first corridor follows it
        self.curvature_ratio = 1.0
        self.curvature_seen = False
        #: before any curvature is seen, a first corridor of more than ``scout_min_nodes``
        #: nodes is fetched only for the first ``scout_length`` [m] past the entry: a first
        #: pass runs that stretch (a scout) and the corridor of the rest follows the curvature
        #: it showed
        self.scout_length = 25.0e-3
        self.scout_min_nodes = 300
        self._dynamic = integrator.kind != "quasi_static"
        #: model-reduction rules that built this model (reported in every result's ``rules``;
        #: :meth:`from_scene` passes the element rule, :func:`.elements.element_rules`)
        self.model_rules = tuple(model_rules)
        #: the element (``"cst"`` or ``"p2"``) and its FE nodes: the nodes carrying the
        #: displacement (corner nodes first, with the mesh's indices), their connectivity
        #: (m, 3) or (m, 6) and which do not move
        self.element = str(getattr(model, "element", "cst"))
        if self.element == "p2":
            self.fe_nodes = model.quadratic.nodes
            self.fe_elements = model.quadratic.elements
            fixed = np.zeros(model.n_dofs, dtype=bool)
            fixed[model.fixed_dofs] = True
            self.fe_fixed = fixed[0::2] & fixed[1::2]
            grad = shape_gradients(self.mesh.nodes, self.mesh.elements)[0]
        else:
            self.fe_nodes = self.mesh.nodes
            self.fe_elements = self.mesh.elements
            self.fe_fixed = self.mesh.fixed_nodes
            grad = model.grad
        self.n_fe_nodes = int(self.fe_nodes.shape[0])
        self.n_dofs = 2 * self.n_fe_nodes
        self._store_slot = np.full(self.n_fe_nodes, -1, dtype=np.int64)
        self._store_used = 0
        self._store_du = np.zeros((0, self.n_dofs, 2))
        self._store_dv = np.zeros((0, self.n_dofs, 2))
        self._node_tree: scipy.spatial.cKDTree | None = None
        # the compiled run's column store of a large model: columns restricted to the rows of
        # the nodes that have one (see :mod:`.insertion_fast`)
        self._cslot = np.full(self.n_fe_nodes, -1, dtype=np.int64)
        self._cnodes = np.zeros(0, dtype=np.int64)
        self._cstore = np.zeros((0, 0, 2))
        self._cstore_high = 0  # the most nodes it held (the part of it written: its bytes)
        self._all_rows = np.arange(self.n_fe_nodes, dtype=np.int64)
        #: a large model's compliance columns are computed on the store's rows only, from the
        #: factorization's triangular factors (:class:`SparseInverse`); False: full solves
        self.sparse_columns = True
        self._inverse: SparseInverse | None = None
        self._inverse_solver = None  # the factorization ``_inverse`` was built (or not) for
        self._cpaths: ForwardPaths | None = None  # the row store's forward solves (sparse)
        self._store_epoch = 0  # changes when the row store is compacted (its columns move)
        #: compiled runs done from a kept run's state (:meth:`_resumed`)
        self.resumed_runs = 0
        #: the last compiled runs' states near their ends (:meth:`_resumed`): start key ->
        #: list of ``_Resumable``
        self._resumables: OrderedDict[tuple, list[_Resumable]] = OrderedDict()
        lo, hi = self.mesh.nodes.min(axis=0), self.mesh.nodes.max(axis=0)
        self.scale = float(np.hypot(*(hi - lo)))
        loc = self.locator
        #: the contact disk's samples (unit-disk offsets, weights), refined with the mesh
        #: (:func:`.contact_disk.disk_rule_for_mesh`)
        self.disk_offsets, self.disk_weights = disk_rule_for_mesh(
            float(self.needle.contact_radius),
            element_signed_areas(self.mesh.nodes, self.mesh.elements)[
                ~np.asarray(self.mesh.rigid_elements, dtype=bool)])
        self.kernel_mesh = KernelMesh(
            nodes=np.ascontiguousarray(self.fe_nodes, dtype=np.float64),
            elements=np.ascontiguousarray(self.mesh.elements, dtype=np.int64),
            rigid=np.ascontiguousarray(self.mesh.rigid_elements, dtype=np.bool_),
            fixed_nodes=np.ascontiguousarray(self.fe_fixed, dtype=np.bool_),
            grad=np.ascontiguousarray(grad, dtype=np.float64),
            loc=loc.arrays(),
            bnd_a=loc._ba,
            bnd_e=loc._be,
            bnd_fixed=np.ascontiguousarray(self.mesh.boundary_edge_fixed, dtype=np.bool_),
            scale=float(loc._scale),
            disk_offsets=np.ascontiguousarray(self.disk_offsets, dtype=np.float64),
            disk_weights=np.ascontiguousarray(self.disk_weights, dtype=np.float64),
            fe_elements=np.ascontiguousarray(self.fe_elements, dtype=np.int64),
            order=2 if self.element == "p2" else 1,
        )
        #: number of compiled passes of the last compiled run (1 unless columns were missing)
        self.last_passes = 0
        #: the verdicts of the whole-field checks of a large model's compiled runs
        #: (:func:`checked_fields`), reused for the same checked states; None: no cache
        self.checked_states: CheckedStates | None = CheckedStates()

    # -- construction from a scene ----------------------------------------------------------
    @classmethod
    def from_scene(cls, scene, *, integrator: str | None = None, mesh=None, needle=None):
        """Mesh the scene, build its tissue model and integrator, and wrap them.

        The model's element is ``scene.mesh.element`` (``"cst"`` or ``"p2"``,
        :func:`.fem.tissue_model`; ``"auto"`` by the Poisson ratio: :func:`scene_element`).

        Parameters
        ----------
        scene : needle_planner.core.scene.Scene
            The scene (tissue, mesh spec, needle, simulation settings, insertion line).
        integrator : str, optional
            Override of ``scene.simulation.integrator``.
        mesh : TissueMesh, optional
            A mesh already built for this scene.
        needle : NeedleParams, optional
            Override of ``scene.needle``.
        """
        mesh = build_mesh(scene) if mesh is None else mesh
        sim = scene.simulation
        model = tissue_model(
            mesh,
            scene_element(scene),
            scene.tissue.plane,
            scene.tissue.thickness,
            rayleigh_alpha=sim.rayleigh_alpha,
            rayleigh_beta=sim.rayleigh_beta,
        )
        needle = scene.needle if needle is None else needle
        kind = integrator or sim.integrator
        integ = make_integrator(
            model,
            kind,
            needle.time_step,
            explicit_safety=sim.explicit_safety,
            max_substeps=sim.max_substeps,
        )
        return cls(model, needle, integ, scene.insertion.z0, scene.tissue.boundary,
                   model_rules=scene_element_rules(scene))

    # -- embedding --------------------------------------------------------------------------
    def _embed(self, point: np.ndarray, spread: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """Node indices and weights interpolating a (spread) point force at ``point``.

        See :func:`.insertion_fast.embed_force_point`; None if no disk sample carries force.
        """
        radius = float(self.needle.contact_radius) if spread else 0.0
        width = self.fe_elements.shape[1] * (len(self.disk_weights) if radius > 0 else 1)
        idx = np.zeros(width, dtype=np.int64)
        w = np.zeros(width)
        if not embed_force_point(float(point[0]), float(point[1]), self.kernel_mesh, radius,
                                 idx, w):
            return None
        return idx, w

    def _ensure_columns(self, nodes: np.ndarray) -> None:
        """Compute the full response columns of ``nodes`` missing from the store.

        The columns (unit y and z forces on one node, one frame of the integrator) come from
        the integrator's factorization in batches. When the store would exceed
        ``response_cache_bytes`` it starts afresh (with at least ``nodes``).
        """
        n2 = self.n_dofs
        missing = nodes[self._store_slot[nodes] < 0]
        if missing.size == 0:
            return
        per_node = (2 if self._dynamic else 1) * n2 * 2 * 8
        need = self._store_used + missing.size
        if need * per_node > self.response_cache_bytes:
            self._store_slot[:] = -1
            self._store_used = 0
            self._dense = False
            missing = nodes
            need = missing.size
        if need > self._store_du.shape[0]:
            cap = max(need, 2 * self._store_du.shape[0], 16)
            if self.response_cache_bytes // per_node > need:
                cap = min(cap, self.response_cache_bytes // per_node)
            names = ("_store_du", "_store_dv") if self._dynamic else ("_store_du",)
            for name in names:
                old = getattr(self, name)
                new = np.zeros((cap, n2, 2))
                new[: old.shape[0]] = old[: new.shape[0]]
                setattr(self, name, new)
        batch = max(1, min(missing.size, (64 * 2**20) // (2 * n2 * 8 * 2)))
        for b0 in range(0, missing.size, batch):
            part = missing[b0 : b0 + batch]
            cols = np.zeros((n2, 2 * part.size))
            k = np.arange(part.size)
            cols[2 * part, 2 * k] = 1.0
            cols[2 * part + 1, 2 * k + 1] = 1.0
            rdu, rdv = self.integrator.response(cols)
            rows = self._store_used + k
            self._store_du[rows] = np.asarray(rdu).reshape(n2, part.size, 2).transpose(1, 0, 2)
            if self._dynamic:
                self._store_dv[rows] = (
                    np.asarray(rdv).reshape(n2, part.size, 2).transpose(1, 0, 2))
            self._store_slot[part] = rows
            self._store_used += part.size

    def _responses(self, idx: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integrator response (du, dv), each (2n, 2), to unit y and z forces spread on idx/w.

        Built from per-node responses (unit forces on one node), which are computed in one
        batched integrator call for the nodes not seen before and kept for the simulator's
        lifetime (up to ``response_cache_bytes``, then the store starts afresh): the
        planner's many insertions through the same region reuse them. For the quasi-static
        integrator ``dv = du / h``.
        """
        n2 = self.n_dofs
        nodes, inverse = np.unique(idx, return_inverse=True)
        weights = np.bincount(inverse, weights=w, minlength=len(nodes))
        keep = ~self.fe_fixed[nodes] & (weights != 0)
        nodes, weights = nodes[keep], weights[keep]
        if nodes.size == 0:
            return np.zeros((n2, 2)), np.zeros((n2, 2))
        self._ensure_columns(nodes)
        slots = self._store_slot[nodes]
        du = np.tensordot(weights, self._store_du[slots], axes=1)
        if self._dynamic:
            dv = np.tensordot(weights, self._store_dv[slots], axes=1)
        else:
            dv = du / self.integrator.time_step
        return du, dv

    def point_compliance(self, point: np.ndarray) -> np.ndarray:
        """Displacement [m] per unit force [N] at ``point`` (2×2), force spread as the needle's.

        For the quasi-static integrator this is the static compliance; for the dynamic ones
        the response after one frame. Zero where the point cannot carry a force.
        """
        emb = self._embed(np.asarray(point, dtype=float), spread=True)
        if emb is None:
            return np.zeros((2, 2))
        idx, w = emb
        du, _ = self._responses(idx, w)
        return _gather(idx[None, :], w[None, :], du)[0]

    def _deformation_gradient(self, point: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Deformation gradient ``F = I + grad u`` at ``point``, averaged over the contact disk.

        A point force makes the constant-strain field around its own point mesh-dependent
        (its rotation at the load point is zero in the continuum by symmetry, not so in one
        element); the average over the contact disk, with the same rule that spreads the
        force, keeps the cut direction from depending on where in an element the tip lies.
        See :func:`.insertion_fast.field_deformation_gradient`.
        """
        return field_deformation_gradient(float(point[0]), float(point[1]),
                                          np.ascontiguousarray(u, dtype=np.float64),
                                          self.kernel_mesh, float(self.needle.contact_radius))

    # -- the simulation ---------------------------------------------------------------------
    def simulate_path(self, y0: float, theta: float, bevel: str, depth: float,
                      flip_depths: Sequence[float] = ()) -> InsertionResult:
        """Planner entry point: simulate ``(y0, theta, bevel)`` to ``depth`` [m], no frames.

        ``flip_depths`` [m]: the insertion depths of the plan's bevel rotations (strictly
        increasing inside ``(0, depth)``; ``bevel`` is the starting side).
        """
        return self.simulate(InsertionPlan(float(y0), float(theta), bevel, float(depth),
                                           flip_depths))

    def simulate(
        self,
        plan: InsertionPlan,
        *,
        frame_every: int | None = None,
        callback: Callable[[InsertionFrame], None] | None = None,
    ) -> InsertionResult:
        """Insert the needle along ``plan`` and return the cut path and the deformation.

        Parameters
        ----------
        plan : InsertionPlan
            ``(y0, theta, bevel, depth)`` and its ``flip_depths`` (bevel rotations, honoured
            by every integrator and by the compiled run).
        frame_every : int, optional
            Keep a snapshot every this many frames (and always the last one).
        callback : callable, optional
            Called with each kept :class:`InsertionFrame` as it is made (progress display,
            streaming to RViz).

        Returns
        -------
        InsertionResult
            Never raises for a physical outcome: stops and divergence are statuses.
        """
        plan.validate()
        run = _InsertionRun(self, plan, frame_every, callback)
        if (frame_every is None and callback is None and self.use_compiled
                and not self._dynamic):
            result = run.run_compiled()
            if result is not None:
                return result
            run = _InsertionRun(self, plan, frame_every, callback)
        return run.run()

    def simulate_plans(self, plans: Sequence[InsertionPlan],
                       model_of: InsertionPlan | None = None) -> list[InsertionResult]:
        """:meth:`simulate` of each plan (no frames), their first compiled kernel calls in threads.

        ``model_of`` changes nothing here (every plan runs on this simulator's mesh); a
        :class:`~.plan_corridor.PlanCorridorSimulator` runs the plans on that plan's model.

        Each run is prepared in turn (its entry, corridor and columns), their first kernel
        calls run together in :data:`BATCH_THREADS` threads (the kernel releases the GIL), and
        each run is finished in turn (any further pass, its whole-field checks). The results
        are the ones :meth:`simulate` gives each plan alone: a run's numbers do not depend on
        the columns the store holds besides its own, and the runs are finished in their
        order. When a preparation compacted the row store (moving the columns of the runs
        prepared before it), every run is done alone instead.
        """
        if not (self.use_compiled and not self._dynamic) or len(plans) < 2:
            return [self.simulate(plan) for plan in plans]
        for plan in plans:
            plan.validate()
        epoch = self._store_epoch
        calls, done = [], {}
        for i, plan in enumerate(plans):
            gen = _InsertionRun(self, plan, None, None).compiled()
            try:
                calls.append((i, gen, next(gen)))
            except StopIteration as stop:
                done[i] = stop.value
        if self._store_epoch != epoch:  # a preparation moved the columns of those before it
            return [self.simulate(plan) for plan in plans]
        with ThreadPoolExecutor(max_workers=BATCH_THREADS) as pool:
            firsts = list(pool.map(lambda call: run_quasi_static(*call[2]), calls))
        # finished only once every kernel call is done: a finish may add columns to the store
        # or compact it, which a kernel still running would read
        for (i, gen, _), first in zip(calls, firsts):
            done[i] = _drive(gen, first)
        out = []
        for i, plan in enumerate(plans):
            result = done[i]
            if result is None:  # the compiled run could not be done: the interpreted loop
                result = _InsertionRun(self, plan, None, None).run()
            out.append(result)
        return out

    def warm_up(self) -> float:
        """Compile (or load from numba's disk cache) what a first insertion needs; seconds.

        Runs one short insertion from the middle of the base line toward the tissue's centre,
        which also builds the dense compliance of a small model. A service calls this at
        start-up so that its first request is not charged the compile time.
        """
        t0 = time.perf_counter()
        plan = self.warm_up_plan()
        if plan is not None:
            self.simulate(plan)
        return time.perf_counter() - t0

    def warm_up_plan(self) -> InsertionPlan | None:
        """:meth:`warm_up`'s insertion: three frames into the tissue from the base line's middle.

        None when that line misses the tissue.
        """
        y0 = float(self.boundary[:, 0].mean())
        s_entry = ray_polygon_entry(np.array([y0, self.z0]), direction(0.0), self.boundary)
        if s_entry is None:
            return None
        advance = self.needle.insertion_speed * self.integrator.time_step
        return InsertionPlan(y0, 0.0, "left", s_entry + 3 * advance)

    def for_plan(self, plan: InsertionPlan) -> NeedleSimulator:
        """The simulator ``plan`` runs on: this one (every plan shares its mesh).

        A :class:`~.plan_corridor.PlanCorridorSimulator` gives each plan its own; a playback
        asks this before it draws the mesh.
        """
        return self

    @functools.cached_property
    def display_mesh(self) -> DisplayMesh:
        """How pictures draw the (deformed) elements: the FE nodes, curved P2 edges.

        Built on first use (a planner's simulators never draw).
        """
        return display_mesh(self.mesh, self.model.quadratic if self.element == "p2" else None)

    def response_store_bytes(self) -> int:
        """Bytes held in cached tissue responses (column stores, factor copy, checked states).

        The column stores are capped by ``response_cache_bytes``; the sparse inverse's copy
        of the factor ``L`` (:class:`~.sparse_inverse.SparseInverse`) and the whole-field
        checks' :class:`CheckedStates` (capped by their own ``max_bytes``) are held besides.
        """
        inverse = self._inverse.nbytes() if self._inverse is not None else 0
        states = self.checked_states.nbytes if self.checked_states is not None else 0
        return int(self._store_du.nbytes + self._store_dv.nbytes + self._row_store_bytes()
                   + self._paths_bytes() + inverse + states)

    def _row_store_bytes(self) -> int:
        """Bytes the row store's written rows span (it is allocated at its cap, mapped lazily).

        The rows of the most nodes it held, each its whole length: the memory those pages take
        (with numpy's huge pages a row's untouched tail is mapped too: 100 rows of 2,000 of a
        5,792-column store held 8.4 MB, their span 9.3 MB, their data 3.2 MB); they stay after
        an eviction. At most the cap, ``response_cache_bytes``.
        """
        return self._cstore_high * (self._cstore[0].nbytes if self._cstore.shape[0] else 0)

    def _paths_bytes(self) -> int:
        """Bytes of the row store's forward solves (:class:`ForwardPaths`; 0 without)."""
        return self._cpaths.nbytes if self._cpaths is not None else 0

    def _ensure_rows(self, nodes: np.ndarray, keep: np.ndarray | None = None) -> bool:
        """Add ``nodes`` (free ones) to the compiled run's row store of a large model.

        With the sparse inverse, each new node's DOFs are solved forward once
        (:class:`~.sparse_inverse.ForwardPaths`, kept with the store) and their entries
        against every node of the store, new and old, come from those paths: the same numbers
        both ways and whatever the store held before. Without it, full solves (in batches)
        give the new columns at every node of the store and, by the symmetry of the
        compliance (``C[2j+a, 2i+b] = C[2i+b, 2j+a]``), the new rows of the old columns. When
        the store (with its paths) would exceed ``response_cache_bytes`` every node but
        ``nodes`` and ``keep`` (the running insertion's) is evicted (:meth:`_keep_rows`, no
        solve); False when they do not fit together.
        """
        nodes = np.unique(np.asarray(nodes, dtype=np.int64))
        new = nodes[(self._cslot[nodes] < 0) & ~self.fe_fixed[nodes]]
        if new.size == 0:
            return True
        m0 = self._cnodes.size
        m1 = m0 + new.size
        if self._store_bytes(m1, new.size) > self.response_cache_bytes:
            kept = nodes if keep is None else np.concatenate([nodes, np.asarray(keep, np.int64)])
            self._keep_rows(kept)
            new = nodes[(self._cslot[nodes] < 0) & ~self.fe_fixed[nodes]]
            m0 = self._cnodes.size
            m1 = m0 + new.size
            if self._store_bytes(m1, new.size) > self.response_cache_bytes:
                logger.warning(
                    "the rows of %d nodes one insertion needs (%.0f MB) exceed the response "
                    "store's cap (response_cache_bytes, %.0f MB): this run takes the "
                    "interpreted loop (same result, much slower)", m1,
                    self._store_bytes(m1, new.size) / 2**20, self.response_cache_bytes / 2**20)
                return False
            if new.size == 0:
                return True
        cap = self._cstore.shape[0]
        if m1 > cap:
            # at its capacity at once: numpy's zeros are mapped lazily, a page is touched when
            # a row or column reaches it, so the store never grows by a copy into a larger one
            # (growing from 1,680 to 2,896 nodes copied 86 MB into 256 MB for 0.38 s of one
            # request, session 17)
            full = max(m1, int(math.isqrt(self.response_cache_bytes // 32)))
            grow = min(full, max(m1, 2 * cap, 64))  # where the cap cannot be reserved
            grown = reserved((full, 2 * full, 2), (grow, 2 * grow, 2), zeros=True)
            grown[:m0, : 2 * m0] = self._cstore[:m0, : 2 * m0]
            self._cstore = grown
        self._cstore_high = max(self._cstore_high, m1)
        self._cslot[new] = np.arange(m0, m1)
        self._cnodes = np.concatenate([self._cnodes, new])
        dofs = np.empty(2 * m1, dtype=np.int64)
        dofs[0::2] = 2 * self._cnodes
        dofs[1::2] = 2 * self._cnodes + 1
        src = dofs[2 * m0 :]
        nn = m1 - m0
        inverse = self._sparse_inverse()
        if inverse is not None:
            if self._cpaths is None or self._cpaths.inverse is not inverse:
                self._cpaths = ForwardPaths(inverse, reserve_bytes=self.response_cache_bytes)
            self._cpaths.add(dofs)  # the new nodes' (and, for new paths, the store's) DOFs
            # the new rows and the old rows' new columns, straight from the paths
            self._cpaths.node_rows_into(src, self._cstore, self._cslot)
            return True
        n2 = self.n_dofs
        for b0 in range(0, nn, 8):
            part = new[b0 : b0 + 8]
            k = np.arange(part.size)
            cols = np.zeros((n2, 2 * part.size))
            cols[2 * part, 2 * k] = 1.0
            cols[2 * part + 1, 2 * k + 1] = 1.0
            du = np.asarray(self.model.solve_static(cols))[dofs]  # (2 m1, 2 b)
            self._cstore[m0 + b0 + k, : 2 * m1] = du.reshape(
                2 * m1, part.size, 2).transpose(1, 0, 2)
        if m0:
            x = self._cstore[m0:m1, : 2 * m0].reshape(nn, m0, 2, 2)
            self._cstore[:m0, 2 * m0 : 2 * m1] = x.transpose(1, 0, 3, 2).reshape(m0, 2 * nn, 2)
        return True

    def forget_runs(self) -> None:
        """Drop the kept run states (:meth:`_resumed`): later runs go from their entries.

        The same numbers either way; a benchmark of runs from the entry calls it.
        """
        self._resumables.clear()

    @staticmethod
    def _resume_key(start: KernelStart, params: KernelParams) -> tuple:
        """What two compiled runs share when one can resume from the other's state.

        Everything a run's frames read but its depth: the start (base, direction, entry,
        bevel flips) and the constants (the simulator's mesh and store are its own).
        """
        return (params, start.p0.tobytes(), start.q0.tobytes(), start.entry.tobytes(),
                start.entry_in.tobytes(), float(start.s_entry), start.flip_depths.tobytes())

    def _keep_resumable(self, key: tuple, depth: float, states: Any, rows: tuple,
                        epoch: int) -> None:
        """Keep a completed compiled run's states (the last runs', :data:`RESUME_BYTES`).

        ``rows``: the rows it ran on, taken from the store at its ``epoch``.
        """
        count = snapshot_count(states)
        if not count:
            return
        # its size from its last state (the largest: slots and arrays only grow), its own
        # arrays once a state and those the states share (the channel's, the histories',
        # the checks', the fields) once: reading each state out of the typed list would
        # cost more than the run saves
        last = snapshot_at(states, count - 1)
        own = sum(getattr(last, f).nbytes for f in RESUME_OWN_FIELDS)
        size = count * own + sum(getattr(last, f).nbytes for f in RESUME_SHARED_FIELDS)
        runs = self._resumables.setdefault(key, [])
        runs.append(_Resumable(float(depth), states, int(snapshot_at(states, 0).frame), count,
                               rows, epoch, size))
        self._resumables.move_to_end(key)
        while sum(r.nbytes for v in self._resumables.values() for r in v) > RESUME_BYTES:
            oldest = next(iter(self._resumables))
            self._resumables[oldest].pop(0)
            if not self._resumables[oldest]:
                del self._resumables[oldest]

    def _resumed(self, key: tuple, start: KernelStart, params: KernelParams, store: Any,
                 read_slot: np.ndarray):
        """The compiled run of ``start`` from a kept run's state, or None when none serves.

        A generator of the kernel's calls (:func:`_drive`), as :meth:`_InsertionRun.compiled`.

        A kept run of the same start and constants (:meth:`_resume_key`) that recorded the
        state at the start of this run's last frame, and whose frames before it were whole
        frames of this run too (this run's depth is at least one frame past the start of
        the one before), did everything this run does before that frame: the kernel goes on
        from there, on that run's rows (the store must not have been compacted since), and
        does the last frame. Its result is the run's from the entry on those rows: each
        number the same (the kernel's sums do not depend on the rows it is given, only on
        the columns), the checked states the same (their verdicts come from
        :class:`CheckedStates` or are solved again). None also when the last frame needs a
        column the store lacks (the caller then runs from the entry).
        """
        runs = self._resumables.get(key)
        if not runs:
            return None
        advance = params.v * params.h
        last = frames_to(advance, start.s_entry, start.depth) - 1
        for run in reversed(runs):
            if run.epoch != self._store_epoch or run.depth < start.depth:
                continue
            i = last - run.first
            if i < 0 or i >= run.count:
                continue
            state = snapshot_at(run.states, i)
            if last > 0 and not start.depth - state.prev_start >= advance:
                continue
            km = self.kernel_mesh
            slots, read_cols, n_rows, corners, fe = run.rows
            out = yield (km, params, start, store, slots, n_rows, corners, fe, read_slot,
                         read_cols, state, math.inf, snapshot_list())
            if out.status == NEED_COLUMNS:
                return None
            self.resumed_runs += 1
            self.last_passes = 1
            return out
        return None

    def _kernel_store(self, dense: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(store, read_slot)`` a compiled run reads its columns from, as they are now.

        The dense compliance for a small model, else the row store (which a fetch may grow,
        so a run takes it again at each pass).
        """
        if dense:
            return self._store_du, self._store_slot
        return self._cstore, self._cslot

    def run_rows(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows of one compiled run: the row store's nodes among ``nodes``, in store order.

        Returns ``(place, columns)``: each node's place among them (-1: not one of them; the
        kernel's ``store_slot``) and the store column of each of their rows (``2 slot + a``,
        the kernel's ``read_cols``). A run given the nodes it asked for works on its own
        corridor's rows, however many the store holds for the runs before it (each of its
        numbers is the same sum over the same columns): the same warm run at ``accurate``
        took 20.5 ms beside a store of its own ~420 nodes and 31.8 ms beside 2,314 (session
        16). A node the run reaches outside them is fetched as one the store lacks (no solve
        when the store holds it).
        """
        nodes = np.unique(np.asarray(nodes, dtype=np.int64))
        held = nodes[self._cslot[nodes] >= 0]
        held = held[np.argsort(self._cslot[held], kind="stable")]
        place = np.full(self.n_fe_nodes, -1, dtype=np.int64)
        place[held] = np.arange(held.size)
        cols = np.empty(2 * held.size, dtype=np.int64)
        cols[0::2] = 2 * self._cslot[held]
        cols[1::2] = 2 * self._cslot[held] + 1
        return place, cols

    def _store_bytes(self, m1: int, new: int) -> int:
        """Bytes of a row store of ``m1`` nodes, ``new`` of them to add, with its paths.

        The new nodes' paths are estimated by the mean of the paths held
        (:meth:`~.sparse_inverse.ForwardPaths.column_bytes`: their values and rows, not the
        maps, whose 8 bytes per DOF of the model divided among a few kept columns made the
        estimate of a corridor 1 GB at ``reference``, session 15; none held: 0).
        """
        paths = self._paths_bytes()
        per_dof = self._cpaths.column_bytes() if self._cpaths is not None else 0.0
        return int(32 * m1 * m1 + paths + 2 * new * per_dof)

    def _sparse_inverse(self) -> SparseInverse | None:
        """The model's :class:`SparseInverse` (built once per factorization), or None."""
        if not self.sparse_columns:
            return None
        solver = self.model.static_solver()
        if self._inverse_solver is not solver:
            self._inverse = SparseInverse.of(self.model)
            self._inverse_solver = solver
        return self._inverse

    def _keep_rows(self, nodes: np.ndarray) -> None:
        """Evict from the row store every node not in ``nodes``, compacting it in place.

        The kept nodes' columns restricted to the kept rows are moved down (slot order kept),
        and their forward solves are kept (:meth:`~.sparse_inverse.ForwardPaths.keep`), so no
        column is solved again.
        """
        nodes = np.unique(np.asarray(nodes, dtype=np.int64))
        slots = np.sort(self._cslot[nodes][self._cslot[nodes] >= 0])
        dofs = np.empty(2 * slots.size, dtype=np.int64)
        dofs[0::2] = 2 * slots
        dofs[1::2] = 2 * slots + 1
        for i, k in enumerate(slots):  # k >= i: row k is read before any write reaches it
            self._cstore[i, : dofs.size] = self._cstore[k, dofs]
        kept = self._cnodes[slots]
        self._store_epoch += 1  # the kept states' columns moved: they cannot resume
        self._cslot[:] = -1
        self._cslot[kept] = np.arange(kept.size)
        self._cnodes = kept
        if self._cpaths is not None:
            self._cpaths.keep(np.concatenate([2 * kept, 2 * kept + 1]))

    def dense_compliance(self) -> np.ndarray | None:
        """Per-node static responses ``G[i, :, a]`` (n, 2n, 2) [m/N] of every node, or None.

        Only for the quasi-static integrator and models of at most ``dense_max_dofs`` DOFs
        (the array takes ``8 * 4 n^2`` bytes: 18 MB at 1500 DOFs): computed once, with one
        multi-right-hand-side solve, it becomes the column store (row ``i`` is node ``i``).
        Larger models compute columns on demand (:meth:`_ensure_columns`).
        """
        if self._dynamic or self.n_dofs > self.dense_max_dofs:
            return None
        if not self._dense:
            n, n2 = self.n_fe_nodes, self.n_dofs
            du, _ = self.integrator.response(np.eye(n2))
            du = np.asarray(du)
            du[:, np.repeat(self.fe_fixed, 2)] = 0.0
            self._store_du = np.ascontiguousarray(du.reshape(n2, n, 2).transpose(1, 0, 2))
            self._store_dv = np.zeros((0, n2, 2))
            self._store_slot = np.arange(n, dtype=np.int64)
            self._store_used = n
            self._dense = True
        return self._store_du

    def corridor_nodes(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Free nodes of the elements within ``radius`` [m] of any of ``points`` (k, 2) [m].

        The disks are sampled on a 9 x 9 grid (and the nodes within ``radius`` added), so an
        element a needle force or a deformation gradient there reads is included.
        """
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        radius = max(float(radius), 0.0)
        g = np.linspace(-1.0, 1.0, 9)
        gy, gz = np.meshgrid(g, g)
        inside = gy * gy + gz * gz <= 1.0
        offsets = radius * np.column_stack([gy[inside], gz[inside]])
        cloud = (pts[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
        elem, _ = self.locator.locate(cloud)
        nodes = self.fe_elements[np.unique(elem[elem >= 0])].reshape(-1)
        if self._node_tree is None:
            self._node_tree = scipy.spatial.cKDTree(self.fe_nodes)
        hits = self._node_tree.query_ball_point(pts, r=radius)
        near = [np.asarray(h, dtype=np.int64) for h in hits]
        nodes = np.unique(np.concatenate([nodes.astype(np.int64), *near]))
        return nodes[~self.fe_fixed[nodes]]

    def rigid_arc(self, theta: float, sign: int, start: np.ndarray, length: float,
                  flip_depths: Sequence[float] = (), s_start: float = 0.0) -> np.ndarray:
        """The rigid-tissue channel (k, 2) [m] cut from ``start`` along ``direction(theta)``.

        Each cut turns the channel by the deflection angle toward the bevel (``sign`` +1
        left, -1 right, flipped at each of ``flip_depths`` [m] when ``start`` is at insertion
        depth ``s_start`` [m]) and adds one cut step, for ``length`` [m]: where a needle in
        undeformed tissue would go (:meth:`needle_arc` with the rigid curvature).
        """
        return self.needle_arc(theta, sign, start, length, flip_depths, s_start)

    def needle_arc(self, theta: float, sign: int, start: np.ndarray, length: float,
                   flip_depths: Sequence[float] = (), s_start: float = 0.0,
                   curvature: float | None = None) -> np.ndarray:
        """A channel (k, 2) [m] of constant ``curvature`` [1/m] toward the bevel, by cut steps.

        As :meth:`rigid_arc` (the default ``curvature`` is the rigid-tissue one, the
        deflection angle per cut step); used to predict where a compiled run's needle goes
        from the curvature its path showed so far (:func:`observed_curvature`).
        """
        needle = self.needle
        turn = (needle.deflection_angle if curvature is None
                else float(curvature) * needle.cut_step)
        n_cuts = max(int(math.ceil(length / needle.cut_step)), 0)
        if len(flip_depths):
            starts = s_start + needle.cut_step * np.arange(n_cuts)
            flips = np.searchsorted(np.asarray(flip_depths, dtype=float), starts, side="right")
            turns = np.cumsum(np.where(flips % 2 == 0, sign, -sign))
            angles = turn * turns
        else:
            angles = sign * turn * np.arange(1, n_cuts + 1)
        q = direction(theta)
        c, s = np.cos(angles), np.sin(angles)
        steps = needle.cut_step * np.column_stack([q[0] * c + q[1] * s, q[1] * c - q[0] * s])
        return np.vstack([start[None, :], start + np.cumsum(steps, axis=0)])

    def _ahead_corridor(self, path: np.ndarray, s: np.ndarray, sign: int,
                        flip_depths: np.ndarray, depth: float, reach: float,
                        fallback: float) -> np.ndarray:
        """Nodes of the corridor a failed compiled pass needs next (see ``run_compiled``).

        The end of the path the pass took (``curvature_window`` of it) and the channel
        predicted from its tip to ``depth`` [m] with the curvature that end showed
        (:func:`observed_curvature`, else ``fallback`` [1/m]), within ``reach`` [m]. Without
        ``follow_curvature``: the rigid-tissue arc from the tip within ``reach``.
        """
        if not self.follow_curvature:
            kappa = self.needle.deflection_angle / self.needle.cut_step
        else:
            kappa = observed_curvature(path, s, sign, flip_depths, self.curvature_window)
            if kappa is None:
                kappa = fallback
        if len(path) > 1:
            dy, dz = path[-1] - path[-2]
        else:
            dy, dz = 0.0, 1.0
        ahead = self.needle_arc(math.atan2(dy, dz), sign, path[-1],
                                max(depth - float(s[-1]), 0.0), flip_depths, float(s[-1]),
                                kappa)
        if not self.follow_curvature:
            return self.corridor_nodes(ahead, reach)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        behind = path[arc >= arc[-1] - self.curvature_window]
        return self.corridor_nodes(np.vstack([behind, ahead]), reach)

    # -- pieces -------------------------------------------------------------------------------
    def _check_cut_segment(self, a: np.ndarray, b: np.ndarray):
        """Status, message and stopping point if the cut a→b leaves cuttable tissue.

        See :func:`.insertion_fast.cut_segment_end`; None when the cut stays in soft tissue.
        """
        code, has_stop, sy, sz = cut_segment_end(float(a[0]), float(a[1]), float(b[0] - a[0]),
                                                 float(b[1] - a[1]), self.kernel_mesh)
        if code < 0:
            return None
        return InsertionStatus.from_code(code), None, np.array([sy, sz]) if has_stop else None


def _drive(run, first=None):
    """Run a compiled run's generator (:meth:`_InsertionRun.compiled`) to its result.

    Each kernel call it yields is made here, in this thread; ``first``: the result of its
    first call, made elsewhere (:meth:`NeedleSimulator.simulate_plans`).
    """
    try:
        args = next(run) if first is None else run.send(first)
        while True:
            args = run.send(run_quasi_static(*args))
    except StopIteration as stop:
        return stop.value


class _InsertionRun:
    """One insertion while it runs: the channel, the needle nodes and the tissue state."""

    def __init__(self, sim: NeedleSimulator, plan: InsertionPlan, frame_every, callback):
        self.sim = sim
        self.plan = plan
        self.frame_every = frame_every
        self.callback = callback
        self.t_start = time.perf_counter()
        needle = sim.needle
        self.needle = needle
        self.mesh = sim.mesh
        self.sign = bevel_sign(plan.bevel)  # the starting bevel
        self.flips = np.asarray(plan.flip_depths, dtype=np.float64).reshape(-1)
        self.h = float(sim.integrator.time_step)
        self.v = float(needle.insertion_speed)
        self.theta_d = float(needle.deflection_angle)
        self.p0 = np.array([plan.y0, sim.z0])
        self.q0 = direction(plan.theta)
        self.nudge = 1e-9 * sim.scale
        self.quasi_static = sim.integrator.kind == "quasi_static"
        self.f_threshold = cut_threshold(needle.cut_force, self.theta_d)  # [N]
        self.force_solver = solve_frame_forces
        self.tol_penetration = 1e-9 * max(needle.cut_step, 1e-12)  # [m]
        self.stick_speed = needle.stick_velocity_tolerance * self.v  # [m/s]
        self.kinetic_force = kinetic_force(float(needle.kinetic_friction), self.v)  # [N]
        # material path: base, entry, cut points; s = insertion depth when reached
        self.path: list[np.ndarray] = [self.p0.copy()]
        self.svals: list[float] = [0.0]
        self.entry_index = -1
        # channel points (entry to tip): material position, element nodes and barycentric
        # coordinates, in arrays grown by doubling
        self.n_channel = 0
        self.last_elem = -1
        # (interpolation weights: barycentric for CST, the P2 shape functions for P2)
        self.channel_nodes = np.zeros((0, sim.fe_elements.shape[1]), dtype=np.int64)
        self.channel_bary = np.zeros((0, sim.fe_elements.shape[1]))
        self.channel_x = np.zeros((0, 2))
        self.arc: list[float] = []  # material arc length of channel points from the entry
        self.zero_u = np.zeros(sim.n_dofs)
        self.u_full = self.zero_u
        self.u_good = self.zero_u
        self.umax = 0.0
        self.tip_force_hist: list[float] = []
        self.n_stuck_hist: list[int] = []
        self.n_slip_hist: list[int] = []
        self.frames: list[InsertionFrame] = []
        self.cuts = 0
        self.status = InsertionStatus.COMPLETED
        self.message: str | None = None
        self.last_tip_force = 0.0
        # model only what the needle requires: without friction no shaft node can carry a
        # force, so none is made (the results are the same; see test_frictionless_rule)
        self.with_friction = needle.slip_force > 0 or needle.kinetic_friction > 0
        self.rules: tuple[str, ...] = sim.model_rules + (
            () if self.with_friction else ("frictionless_shaft",))

    # -- result ----------------------------------------------------------------------------
    def result(self, status: InsertionStatus | None = None, message: str | None = None):
        """The frozen result of the run so far."""
        if status is not None:
            self.status, self.message = status, message
        path, s = np.array(self.path), np.array(self.svals)
        if self.entry_index >= 0 and self.n_channel:
            channel_w = self.world_channel(self.u_full)
            needle_w = np.vstack([self.p0[None, :], channel_w])
        else:
            needle_w = path.copy()
        # the reported material path is the continuous cut's, not the cut-step staircase's
        # (a run that stopped keeps the point where it stopped); the world shape is the
        # needle's, its tip pushing the channel end
        depth = float(self.plan.depth) if self.status is InsertionStatus.COMPLETED else None
        path, s = continuous_cut_path(path, s, self.entry_index, depth)
        return InsertionResult(
            status=self.status,
            message=self.message or STATUS_MESSAGES[self.status],
            plan=self.plan,
            path=path,
            s=s,
            entry_index=self.entry_index,
            tip_material=path[-1].copy(),
            tip_world=needle_w[-1].copy(),
            needle_world=needle_w,
            displacement=self.u_full.copy(),
            max_displacement=float(self.umax),
            frames=tuple(self.frames),
            tip_force=np.asarray(self.tip_force_hist, dtype=float),
            n_stuck=np.asarray(self.n_stuck_hist, dtype=np.int64),
            n_slipping=np.asarray(self.n_slip_hist, dtype=np.int64),
            cuts=self.cuts,
            steps=len(self.tip_force_hist),
            substeps=int(self.sim.integrator.substeps),
            integrator=str(self.sim.integrator.kind),
            wall_time_s=time.perf_counter() - self.t_start,
            rules=self.rules,
        )

    # -- geometry of the channel --------------------------------------------------------------
    def embed_path_point(self, x: np.ndarray, lookup: np.ndarray | None = None) -> None:
        """Record the nodes and barycentric coordinates of a new channel point ``x``.

        The element is looked up at ``lookup`` (default ``x``; see
        :func:`.insertion_fast.embed_channel_point`).
        """
        look = x if lookup is None else lookup
        k = self.n_channel
        if k == len(self.channel_nodes):
            grow = 2 * max(k, 16)
            width = self.channel_nodes.shape[1]
            self.channel_nodes = np.resize(self.channel_nodes, (grow, width))
            self.channel_bary = np.resize(self.channel_bary, (grow, width))
            self.channel_x = np.resize(self.channel_x, (grow, 2))
        self.last_elem = int(embed_channel_point(
            float(look[0]), float(look[1]), float(x[0]), float(x[1]), self.sim.kernel_mesh,
            self.last_elem, self.channel_nodes, self.channel_bary, k))
        self.channel_x[k] = self.path[-1] if k else self.path[self.entry_index]
        self.n_channel = k + 1

    def world_channel(self, u: np.ndarray) -> np.ndarray:
        """World positions (k, 2) of the channel points (entry to tip) under ``u``."""
        k = self.n_channel
        return self.channel_x[:k] + _gather(self.channel_nodes[:k], self.channel_bary[:k], u)

    def gap(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        """Channel end ahead of the needle tip along the needle [m] (< 0: tip pushes)."""
        ch = self.world_channel(u)
        straight = float(np.hypot(*(ch[0] - self.p0)))
        length = straight + float(np.sum(np.hypot(*np.diff(ch, axis=0).T)))
        return length - self.depth, ch

    # -- start -------------------------------------------------------------------------------
    def enter(self, create_nodes: bool = True) -> InsertionResult | None:
        """Find the entry point and create the first tip node; a result if it cannot enter."""
        sim, plan, q0, p0 = self.sim, self.plan, self.q0, self.p0
        s_entry = ray_polygon_entry(p0, q0, sim.boundary)
        if s_entry is None or s_entry >= plan.depth:
            self.path.append(p0 + plan.depth * q0)
            self.svals.append(plan.depth)
            if s_entry is None:
                return self.result(InsertionStatus.MISSED_TISSUE)
            return self.result(InsertionStatus.COMPLETED, "depth reached before the tissue")
        self.s_entry = float(s_entry)
        entry = p0 + s_entry * q0
        if s_entry > 0:
            self.path.append(entry.copy())
            self.svals.append(self.s_entry)
        self.entry_index = len(self.path) - 1
        entry_in = entry + self.nudge * q0  # nudged inside to locate it robustly
        el, _ = sim.locator.locate(entry_in[None, :])
        if el[0] < 0:
            return self.result(InsertionStatus.LEFT_TISSUE, "the entry point is not in the mesh")
        if self.mesh.rigid_elements[el[0]]:
            return self.result(InsertionStatus.HIT_RIGID, "the needle enters at a rigid region")
        crossing = sim.locator.first_boundary_crossing(p0 + max(s_entry - 1e-6, 0.0) * q0,
                                                       entry_in)
        if crossing is not None and self.mesh.boundary_edge_fixed[crossing[0]]:
            return self.result(InsertionStatus.HIT_FIXED_BOUNDARY,
                               "the needle enters through a fixed boundary edge")
        self.entry_in = entry_in
        self.depth = self.s_entry
        if not create_nodes:
            return None
        width = sim.fe_elements.shape[1] * (len(sim.disk_weights)
                                            if self.needle.contact_radius > 0 else 1)
        self.nodes = _NeedleNodes(sim.n_dofs, width)
        self.embed_path_point(entry_in)
        self.arc.append(0.0)
        emb = sim._embed(entry_in, spread=True)
        if emb is None or not carries_force(emb[0], emb[1], sim.kernel_mesh.fixed_nodes):
            return self.result(InsertionStatus.LEFT_TISSUE, "the entry point cannot carry a force")
        tip = self._add_node(emb, q0)
        self.tip = tip
        self.shaft: list[int] = []  # shaft slots, base to tip
        # the next shaft node's material arc from the entry [m] (friction.shaft_node_due)
        self.next_node_arc = 0.0 if self.with_friction else math.inf
        self.tip_dir_m = q0.copy()  # material direction of the tip segment
        self.depth = self.s_entry
        self.state = sim.integrator.initial_state()
        return None

    def kernel_params(self) -> KernelParams:
        """The run's constants for :func:`.insertion_fast.run_quasi_static`."""
        needle = self.needle
        return KernelParams(
            v=self.v, h=self.h, cut_step=float(needle.cut_step), theta_d=self.theta_d,
            f_threshold=float(self.f_threshold), slip_force=float(needle.slip_force),
            kinetic_force=float(self.kinetic_force),
            contact_radius=float(needle.contact_radius),
            shaft_node_spacing=float(needle.shaft_node_spacing),
            stick_speed=float(self.stick_speed), tol_penetration=float(self.tol_penetration),
            nudge=float(self.nudge), max_passes=MAX_FRICTION_PASSES,
            max_cuts=MAX_CUTS_PER_FRAME, check_every=CHECK_EVERY, sign=float(self.sign),
            with_friction=bool(self.with_friction))

    def _compiled_passes(self, start: KernelStart, params: KernelParams, dense: bool,
                         rigid_kappa: float):
        """The compiled kernel's passes of :meth:`run_compiled` from the entry.

        Returns ``(out, rows, states, epoch)``: the kernel's result of the whole plan, the
        rows it ran on (``store_slot``, ``read_cols``, their count, the checks' corner and FE
        elements), its states near its end (:data:`RESUME_STEPS`) and the row store's epoch
        the rows were taken at; None when the columns do not fit or after
        :data:`MAX_COMPILED_PASSES` passes. A generator of the kernel's calls (:func:`_drive`).
        """
        sim = self.sim
        reach = float(self.needle.contact_radius) + sim.corridor_margin
        depth = float(self.plan.depth)
        if not dense:
            ratio = sim.curvature_ratio if sim.follow_curvature else 1.0
            arc = sim.needle_arc(self.plan.theta, self.sign, start.entry,
                                 depth - self.s_entry, self.flips, self.s_entry,
                                 ratio * rigid_kappa)
            first = sim.corridor_nodes(arc, reach)
            if (sim.follow_curvature and not sim.curvature_seen
                    and first.size > sim.scout_min_nodes
                    and depth - self.s_entry > 2.0 * sim.scout_length):
                # no curvature seen yet: scout the first stretch on the rigid arc's corridor
                depth = self.s_entry + sim.scout_length
                first = sim.corridor_nodes(arc[: int(sim.scout_length / self.needle.cut_step)
                                               + 2], reach)
            wanted = [first]  # every node this run asked for (kept if the store is full)
            if not sim._ensure_rows(first):
                return None
        start = start._replace(depth=depth)
        keep_from = float(self.plan.depth) - RESUME_STEPS * max(float(self.needle.cut_step),
                                                                 params.v * params.h)
        sim.last_passes = 0
        while True:
            sim.last_passes += 1
            km = sim.kernel_mesh
            store, read_slot = sim._kernel_store(dense)
            if dense:
                slots, read_cols = read_slot, _NO_COLUMNS
            else:
                slots, read_cols = sim.run_rows(np.concatenate(wanted))
            epoch = sim._store_epoch  # of the rows' columns (a later compaction moves them)
            # the elements the per-frame checks do not skip (all nodes with a row or fixed)
            corners = known_elements(km.elements, slots, km.fixed_nodes)
            fe = corners if km.order == 1 else known_elements(km.fe_elements, slots,
                                                              km.fixed_nodes)
            n_rows = sim.n_dofs if dense else read_cols.size
            states = snapshot_list()
            out = yield (km, params, start, store, slots, n_rows, corners, fe, read_slot,
                         read_cols, _NO_RESUME, keep_from, states)
            scouting = start.depth < self.plan.depth
            if out.status != NEED_COLUMNS and not scouting:
                return out, (slots, read_cols, n_rows, corners, fe), states, epoch
            if dense or sim.last_passes > MAX_COMPILED_PASSES:
                return None
            # the needle left the corridor (or the scout ended): the missing node's
            # neighbourhood, the end of the path this pass took and the channel ahead with the
            # curvature it showed; the next pass runs the whole plan (only a whole run's
            # result is returned)
            need = [sim._ahead_corridor(out.path, out.s, self.sign, self.flips,
                                        float(self.plan.depth), reach,
                                        sim.curvature_ratio * rigid_kappa)]
            if out.status == NEED_COLUMNS:
                need += [sim.corridor_nodes(sim.fe_nodes[out.missing], sim.fetch_radius),
                         out.missing]
            wanted += need
            if not sim._ensure_rows(np.concatenate(need), keep=np.concatenate(wanted)):
                return None
            start = start._replace(depth=float(self.plan.depth))

    def run_compiled(self) -> InsertionResult | None:
        """The same run in the compiled quasi-static kernel (:meth:`compiled`, driven here)."""
        return _drive(self.compiled())

    def compiled(self):
        """The same run in the compiled quasi-static kernel (see :mod:`.insertion_fast`).

        A generator: it yields each call of :func:`.insertion_fast.run_quasi_static` it needs
        (its arguments), is sent the kernel's result, and returns the run's result
        (:func:`_drive` runs it; :meth:`NeedleSimulator.simulate_plans` runs several runs'
        first calls in threads).

        The kernel reads the tissue's compliance from the simulator's column store: every
        node's for a small model (:meth:`NeedleSimulator.dense_compliance`), else the rows of
        the nodes this run asked for (:meth:`NeedleSimulator.run_rows`), first those within
        ``reach = contact_radius + corridor_margin`` of the plan's channel predicted with the
        curvature the simulator's last run showed (``curvature_ratio`` times the rigid-tissue
        one; the rigid arc before any run). When the run reaches a node outside its rows, the
        ``fetch_radius`` neighbourhood of that node, the end of the path the pass took and
        the channel predicted from its tip with the curvature that end showed
        (:meth:`NeedleSimulator._ahead_corridor`) are added (no solve for a node the store
        holds for another run) and the run is repeated: the kernel is exact given the
        columns, so the result does not depend on the passes. None when the columns one run
        needs exceed the store's memory cap or after ``MAX_COMPILED_PASSES`` passes (the
        caller runs the interpreted loop instead).

        A run of a plan the simulator ran deeper a moment ago (the same start and constants,
        its last frame among the :data:`RESUME_STEPS` last of that run's) goes on from that
        run's state at the start of its last frame, on that run's rows
        (:meth:`NeedleSimulator._resumed`): the same numbers as the run from the entry (a
        large model's ``max_displacement`` is the whole-field checks' for that reason), for
        one frame's work and the checks of its last state.
        """
        early = self.enter(create_nodes=False)
        if early is not None:
            return early
        sim = self.sim
        entry = np.asarray(self.path[self.entry_index], dtype=float)
        dense = sim.dense_compliance() is not None
        rigid_kappa = self.theta_d / float(self.needle.cut_step)  # [1/m]
        params = self.kernel_params()
        start = KernelStart(p0=self.p0, q0=self.q0, entry=entry, entry_in=self.entry_in,
                            s_entry=float(self.s_entry), depth=float(self.plan.depth),
                            flip_depths=np.ascontiguousarray(self.flips))
        key = sim._resume_key(start, params)
        states = None
        out = yield from sim._resumed(key, start, params, *sim._kernel_store(dense))
        if out is None:
            passes = yield from self._compiled_passes(start, params, dense, rigid_kappa)
            if passes is None:
                return None
            out, rows, states, epoch = passes
        if not dense and rigid_kappa > 0:
            kappa = observed_curvature(out.path, out.s, self.sign, self.flips, math.inf)
            if kappa is not None and math.isfinite(kappa):
                sim.curvature_ratio = min(max(kappa / rigid_kappa, -2.0), 2.0)
                sim.curvature_seen = True
        u = out.u
        umax = float(out.umax)
        if not dense:
            # the kernel checked its states on the store's rows; every checked state is now
            # checked whole, as the interpreted loop does (a failure there: that loop runs)
            inverse = sim._sparse_inverse()
            checked = checked_fields(sim.model, sim.kernel_mesh, sim._all_rows, out,
                                     sim.checked_states,
                                     inverse.solve if inverse is not None else None)
            if checked is None:
                return None
            # every node's largest displacement (the kernel's, on its rows only, is the
            # same maximum to round-off: not kept, so that a run's number does not depend on
            # the rows it was given)
            u, umax = checked
        if states is not None:
            sim._keep_resumable(key, start.depth, states, rows, epoch)
        self.path = self.path[: self.entry_index] + list(out.path)
        self.svals = self.svals[: self.entry_index] + list(out.s)
        self.n_channel = len(out.path)
        self.channel_x, self.channel_nodes = out.path, out.channel_nodes
        self.channel_bary = out.channel_bary
        self.u_full = u
        self.umax = umax
        self.tip_force_hist = list(out.tip_force)
        self.n_stuck_hist = list(out.n_stuck)
        self.n_slip_hist = list(out.n_slipping)
        self.cuts = int(out.cuts)
        status = InsertionStatus.from_code(out.status)
        reason = int(out.reason)
        message = DIVERGED_REASONS.get(reason) if status is InsertionStatus.DIVERGED else None
        if status is InsertionStatus.LEFT_TISSUE and reason == REASON_ENTRY_CANNOT_CARRY:
            message = "the entry point cannot carry a force"
        if status is InsertionStatus.HIT_FIXED_BOUNDARY and reason == REASON_TIP_HELD:
            message = TIP_HELD_MESSAGE
        return self.result(status, message)

    def new_node(self, x: np.ndarray, direction_m: np.ndarray) -> int | None:
        """A force-carrying needle point at ``x``; None if it cannot be embedded."""
        emb = self.sim._embed(x, spread=True)
        if emb is None:
            return None
        return self._add_node(emb, direction_m)

    def _add_node(self, emb: tuple[np.ndarray, np.ndarray], direction_m: np.ndarray) -> int:
        """The needle point of embedding ``emb`` (:meth:`NeedleSimulator._embed`)."""
        du, dv = self.sim._responses(*emb)
        return self.nodes.add(emb[0], emb[1], du, dv, direction_m)

    # -- the loop --------------------------------------------------------------------------
    def run(self) -> InsertionResult:
        """Simulate to the plan's depth (or until a stop) and return the result."""
        early = self.enter()
        if early is not None:
            return early
        advance = self.v * self.h
        n_frames = frames_to(advance, self.s_entry, self.plan.depth)
        self.gap_now = 0.0
        for index in range(n_frames):
            step = min(advance, self.plan.depth - self.depth)
            check = index % CHECK_EVERY == CHECK_EVERY - 1 or index == n_frames - 1
            stop = self.frame(step, check)
            last = stop or index == n_frames - 1
            if self.frame_every is not None and (index % self.frame_every == 0 or last):
                self.keep_frame(index)
            if stop:
                break
        return self.result()

    def active(self) -> np.ndarray:
        """Active slots, tip first, then the shaft from base to tip."""
        return np.array([self.tip, *self.shaft], dtype=np.int64)

    def solve(self, act: np.ndarray, u_free_pts: np.ndarray, gap: float, advance: float):
        """Advance the needle up to ``advance`` [m] from the gap ``gap`` [m] and solve its forces.

        See :mod:`.needle_coupling`. Returns ``(f (J,), u_pts (J, 2), contact, cut, used)``;
        the friction states found in the solve are written to the slots.
        """
        nd, needle = self.nodes, self.needle
        S = nd.S[np.ix_(act, act)]
        cols = nd.columns(act)
        C = nd.compliance[np.ix_(cols, cols)]
        D = nd.dirs[act]
        slipping = nd.state[act] == FrictionState.SLIPPING
        f, u_pts, contact, cut, used = self.force_solver(
            S, C, D, slipping, nd.target[act], u_free_pts, gap, advance, self.kinetic_force,
            float(needle.slip_force), self.f_threshold, MAX_FRICTION_PASSES,
            self.tol_penetration)
        shaft = act[1:]
        nd.state[shaft] = np.where(slipping[1:], FrictionState.SLIPPING, FrictionState.STUCK)
        return f, u_pts, bool(contact), bool(cut), float(used)

    def slot_forces(self, act: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Force vector (2 cap,) over all slots' y/z columns (zero on inactive slots)."""
        F2 = np.zeros(2 * self.nodes.cap)
        F2[self.nodes.columns(act)] = (self.nodes.dirs[act] * f[:, None]).reshape(-1)
        return F2

    def field(self, free_u: np.ndarray, act: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Full displacement (2n,) for needle forces ``f`` on the active slots."""
        return free_u + self.nodes.du @ self.slot_forces(act, f)

    def frame(self, step: float, check: bool) -> bool:
        """Advance one frame; True when the insertion must stop."""
        nd = self.nodes
        free = self.sim.integrator.free_step(self.state)
        free_u = np.asarray(free.u)
        act = self.active()
        # every point's displacement along its direction now (the start of the advance)
        nd.target[act] = np.einsum("ja,ja->j", nd.dirs[act], nd.u_prev[act])
        frame_end = self.depth + step
        remaining = step
        peak = 0.0
        stop = False
        for _ in range(MAX_CUTS_PER_FRAME):
            act = self.active()
            if self.quasi_static:
                u_free_pts = np.zeros((len(act), 2))
            else:
                u_free_pts = nd.at(act, free_u)
            f, u_pts, contact, cut, used = self.solve(act, u_free_pts, self.gap_now, remaining)
            # the needle advanced ``used``: the depth, the gap and the points' displacements
            # at this instant
            used = min(used, remaining)
            remaining -= used
            self.depth = frame_end - remaining
            self.gap_now -= used
            nd.target[act] = np.einsum("ja,ja->j", nd.dirs[act], u_pts)
            if not np.all(np.isfinite(f)):
                self.status, self.message = InsertionStatus.DIVERGED, DIVERGED_REASONS[1]
                self.u_full = self.u_good
                return True
            peak = max(peak, min(float(f[0]) if contact else 0.0, self.f_threshold))
            if not cut:
                break
            stop = self.cut(free_u, act, f)
            if stop:
                break
        else:
            self.depth = frame_end
            self.status = InsertionStatus.DIVERGED
            self.message = DIVERGED_REASONS[4]
            self.u_full = self.u_good
            return True
        self.depth = frame_end
        self.end_frame(free, free_u, act, f, u_pts, peak, check or stop)
        return stop or self.status is InsertionStatus.DIVERGED

    def cut(self, free_u, act, f) -> bool:
        """Advance the channel end by one cut step; True when the insertion must stop."""
        nd, needle, sim = self.nodes, self.needle, self.sim
        x_tip = self.path[-1]
        # the deformation of the tissue around the tip, without the tip's own (singular) load
        F2 = self.slot_forces(act, f)
        tip_cols = F2[2 * self.tip : 2 * self.tip + 2].copy()
        F2[2 * self.tip : 2 * self.tip + 2] = 0.0
        u_background = free_u + nd.du @ F2
        u_now = u_background + nd.du[:, 2 * self.tip : 2 * self.tip + 2] @ tip_cols
        Fg = sim._deformation_gradient(x_tip, u_background)
        # the bevel side current at the tip's depth: where it reached the channel end
        sign = float(self.sign)
        if self.flips.size:
            sign = bevel_sign_at(sign, self.flips, self.depth + min(self.gap_now, 0.0))
        dX = np.array(material_cut(Fg, float(self.tip_dir_m[0]), float(self.tip_dir_m[1]),
                                   sign, self.theta_d, float(needle.cut_step)))
        x_new = x_tip + dX
        code, has_stop, sy, sz = cut_segment_end(float(x_tip[0]), float(x_tip[1]),
                                                 float(dX[0]), float(dX[1]), sim.kernel_mesh)
        if code >= 0:
            self.status, self.message = InsertionStatus.from_code(code), None
            x_stop = np.array([sy, sz])
            if has_stop and np.hypot(*(x_stop - x_tip)) > 0:
                self.path.append(x_stop)
                self.svals.append(self.depth)
                self.embed_path_point(x_stop, lookup=x_stop - self.nudge * _unit(dX))
                self.arc.append(self.arc[-1] + float(np.hypot(*(x_stop - x_tip))))
            return True
        self.path.append(x_new)
        self.svals.append(self.depth)
        self.embed_path_point(x_new)
        self.arc.append(self.arc[-1] + float(np.hypot(*dX)))
        old = self.tip
        emb = sim._embed(x_new, spread=True)
        if emb is None:
            self.status, self.message = InsertionStatus.LEFT_TISSUE, None
            return True
        if not carries_force(emb[0], emb[1], sim.kernel_mesh.fixed_nodes):
            self.status, self.message = InsertionStatus.HIT_FIXED_BOUNDARY, TIP_HELD_MESSAGE
            return True
        new = self._add_node(emb, _unit(dX))
        self.cuts += 1
        nd.remove(old)
        self.tip = new
        self.tip_dir_m = _unit(dX)
        self.rest(new, u_now)
        # the shaft nodes whose stretch this cut completed, stuck where they are
        spacing = float(needle.shaft_node_spacing)
        while shaft_node_due(self.next_node_arc, self.arc[-1], spacing):
            y, z, ty, tz = channel_point_at(self.channel_x, np.asarray(self.arc), self.n_channel,
                                            self.next_node_arc)
            self.next_node_arc += spacing
            node = self.new_node(np.array([y, z]), np.array([ty, tz]))
            if node is not None:
                self.rest(node, u_now)
                self.shaft.append(node)
        self.gap_now, _ = self.gap(u_now)
        return False

    def rest(self, k: int, u: np.ndarray) -> None:
        """Put the new point of slot ``k`` at rest in the field ``u`` (2n,) [m].

        Its last displacement and its stuck target along its direction.
        """
        nd = self.nodes
        nd.u_prev[k] = nd.at(np.array([k]), u)[0]
        nd.state[k] = FrictionState.STUCK
        nd.target[k] = float(nd.dirs[k] @ nd.u_prev[k])

    def end_frame(self, free, free_u, act, f, u_pts, peak: float, check: bool) -> None:
        """Tissue state, friction transitions, divergence checks and history of one frame.

        The divergence checks (every element's orientation, the largest displacement) run when
        ``check``: every :data:`CHECK_EVERY` frames, at the last frame and at a stop. A
        failed check ends the run with the last checked, valid deformation.
        """
        nd, sim = self.nodes, self.sim
        u_full = self.field(free_u, act, f)
        if not self.quasi_static:
            v_full = np.asarray(free.v) + nd.dv @ self.slot_forces(act, f)
            self.state = type(free)(u=u_full, v=v_full, t=free.t)
        shaft = act[1:]
        if shaft.size:
            du_t = np.einsum("ja,ja->j", nd.dirs[shaft], u_pts[1:] - nd.u_prev[shaft])
            rel = self.v - du_t / self.h
            nd.state[shaft] = update_friction_states(nd.state[shaft], f[1:], rel,
                                                     self.needle.slip_force, self.stick_speed)
        nd.u_prev[act] = u_pts
        self.u_full = u_full
        self.gap_now, _ = self.gap(u_full)
        if check:
            why, frame_umax = check_field(sim.kernel_mesh, np.ascontiguousarray(u_full),
                                          sim._all_rows)
            if why:
                self.status, self.message = InsertionStatus.DIVERGED, DIVERGED_REASONS[int(why)]
            if self.status is InsertionStatus.DIVERGED:
                self.u_full = self.u_good  # report the last valid deformation
            else:
                self.umax = max(self.umax, frame_umax)
                self.u_good = u_full
        self.tip_force_hist.append(peak)
        n_slip = int(np.count_nonzero(nd.state[shaft] == FrictionState.SLIPPING))
        self.n_stuck_hist.append(len(shaft) - n_slip)
        self.n_slip_hist.append(n_slip)
        self.last_tip_force = peak

    def keep_frame(self, index: int) -> None:
        """Store a snapshot (and hand it to the callback)."""
        channel_w = self.world_channel(self.u_full)
        shape = np.vstack([self.p0[None, :], channel_w])
        frame = InsertionFrame(
            index=index,
            time=self.depth / self.v,
            depth=self.depth,
            displacement=self.u_full.copy(),
            needle_world=shape,
            tip_world=shape[-1].copy(),
            tip_material=self.path[-1].copy(),
            tip_force=self.last_tip_force,
        )
        self.frames.append(frame)
        if self.callback is not None:
            self.callback(frame)
