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
* **shaft nodes** (channel points ``shaft_node_spacing`` apart) are STUCK — moved ``v h``
  along the needle tangent with it — or SLIPPING — loaded by the viscous dynamic friction
  ``kinetic_friction * (v - tissue tangential speed)``; see :mod:`.friction`;
* the scalar needle forces (axial at the tip, tangential on the shaft) solve one linear system;
  stuck nodes whose holding force exceeds ``slip_force`` slip within the same frame;
* when the tip force along the cutting direction exceeds ``cut_force`` the channel end advances
  ``cut_step`` (see :mod:`.cutting`); several cuts per frame are allowed, so the rigid-tissue
  limit reproduces the constant-curvature circle exactly;
* reaching a rigid region, crossing a fixed boundary edge or leaving the tissue through a free
  edge ends the insertion with the matching status. Non-finite forces, an inverted element or a
  runaway displacement end it with ``diverged``.

The material path is reported with ``s`` = the insertion depth (needle length past ``p0``) at
which the tip reached each point, so ``p_s`` up to ``s`` does not depend on inserting further:
the planner's implied-``d`` rule relies on exactly this.

Linearization: needle directions are the material tangents of the channel (the tip direction
is mapped through the tip element's deformation gradient), and the contact gap is evaluated
from the exact deformed geometry at the end of each frame, so its linearization error is
corrected in the next frame.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from needle_planner.core import cutting
from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.friction import FrictionState, update_friction_states
from needle_planner.core.geometry import bevel_sign, direction, ray_polygon_entry

logger = logging.getLogger(__name__)

#: 7-point rule on the unit disk (centre 1/4, six points at radius sqrt(2/3) with 1/8 each):
#: how one needle force is spread over the contact radius
_DISK_OFFSETS = np.vstack(
    [[0.0, 0.0]]
    + [
        [math.sqrt(2.0 / 3.0) * math.cos(a), math.sqrt(2.0 / 3.0) * math.sin(a)]
        for a in np.arange(6) * math.pi / 3.0
    ]
)
_DISK_WEIGHTS = np.array([0.25] + [0.125] * 6)
#: cap on cuts within one frame (a frame can need vh / cut_step of them)
MAX_CUTS_PER_FRAME = 100_000
#: passes of the stick→slip active-set iteration within one frame
MAX_FRICTION_PASSES = 20


class InsertionStatus(str, enum.Enum):
    """Why an insertion ended (a ``str`` enum: compares equal to its value)."""

    COMPLETED = "completed"  # reached the requested depth
    MISSED_TISSUE = "missed_tissue"  # the straight needle never meets the tissue
    HIT_RIGID = "hit_rigid"  # the tip reached a rigid region (bone), which it cannot cut
    HIT_FIXED_BOUNDARY = "hit_fixed_boundary"  # the tip reached a fixed boundary edge
    LEFT_TISSUE = "left_tissue"  # the tip left the tissue through a free boundary edge
    DIVERGED = "diverged"  # non-finite force, inverted element or runaway displacement

    def __str__(self) -> str:
        return self.value


STATUS_MESSAGES: dict[InsertionStatus, str] = {
    InsertionStatus.COMPLETED: "inserted to the requested depth",
    InsertionStatus.MISSED_TISSUE: "the needle does not meet the tissue within the depth",
    InsertionStatus.HIT_RIGID: "the tip reached a rigid region, which the needle cannot cut",
    InsertionStatus.HIT_FIXED_BOUNDARY: "the tip reached a fixed boundary edge",
    InsertionStatus.LEFT_TISSUE: "the tip left the tissue through a free boundary edge",
    InsertionStatus.DIVERGED: "the simulation diverged",
}


@dataclass(frozen=True)
class InsertionPlan:
    """A plan ``X = (y0, theta, b, d)``.

    Attributes
    ----------
    y0 : float
        Insertion location [m] on the line ``z = z0``.
    theta : float
        Insertion angle [rad] from +z toward +y.
    bevel : str
        ``"left"`` (180°, curves toward increasing angle) or ``"right"`` (0°).
    depth : float
        Insertion distance ``d`` [m]: needle length pushed past the base point ``p0``.
    """

    y0: float
    theta: float
    bevel: str
    depth: float

    def validate(self) -> None:
        """Raise :class:`InvalidRequestError` naming the bad field."""
        for name in ("y0", "theta", "depth"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating)) or not math.isfinite(value):
                raise InvalidRequestError(f"plan.{name}", value, "must be a finite number")
        bevel_sign(self.bevel)
        if self.depth < 0:
            raise InvalidRequestError("plan.depth", self.depth, "must be >= 0")


@dataclass(frozen=True, eq=False)
class InsertionFrame:
    """Snapshot of the insertion at the end of one frame."""

    index: int  # frame number (0 = the frame the needle first touches the tissue)
    time: float  # simulated time since the start of the insertion [s]
    depth: float  # needle length past p0 [m]
    displacement: np.ndarray  # (2n,) nodal displacement u [m]
    needle_world: np.ndarray  # (k, 2) needle polyline, world frame, base to tip [m]
    tip_world: np.ndarray  # (2,) tip, world frame [m]
    tip_material: np.ndarray  # (2,) tip, material frame [m]
    tip_force: float  # axial force of the tip on the tissue [N]


@dataclass(frozen=True, eq=False)
class InsertionResult:
    """Everything NeedleSim returns for one plan (material-frame path first).

    ``status`` is a :class:`InsertionStatus`; ``path``/``s`` run from the base ``p0`` (s = 0)
    through the entry point (``path[entry_index]``) to the tip.
    """

    status: InsertionStatus
    message: str
    plan: InsertionPlan
    path: np.ndarray  # (k, 2) material-frame path [m], base, entry, cut points
    s: np.ndarray  # (k,) insertion depth at which the tip reached each point [m]
    entry_index: int  # index of the tissue entry point in path (-1: never entered)
    tip_material: np.ndarray  # (2,) final tip, material frame [m]
    tip_world: np.ndarray  # (2,) final tip, world frame [m]
    needle_world: np.ndarray  # (k, 2) final needle shape, world frame [m]
    displacement: np.ndarray  # (2n,) final nodal displacement [m]
    max_displacement: float  # largest nodal displacement magnitude over the insertion [m]
    frames: tuple[InsertionFrame, ...]  # requested snapshots
    tip_force: np.ndarray  # (steps,) peak axial tip force of each frame [N] (capped at the cut)
    n_stuck: np.ndarray  # (steps,) shaft nodes in static friction at the end of each frame
    n_slipping: np.ndarray  # (steps,) shaft nodes in dynamic friction at the end of each frame
    cuts: int  # cut events
    steps: int  # frames simulated inside the tissue
    substeps: int  # integrator sub-steps per frame
    integrator: str  # integrator kind
    wall_time_s: float  # wall-clock time of the simulation [s]
    rules: tuple[str, ...] = field(default=())  # model-reduction rules that fired

    @property
    def depth(self) -> float:
        """Depth [m] the insertion reached (``plan.depth`` unless it stopped early)."""
        return float(self.s[-1]) if len(self.s) else 0.0

    @property
    def ok(self) -> bool:
        """True when the insertion reached its requested depth."""
        return self.status is InsertionStatus.COMPLETED


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
def _gather(idx: np.ndarray, w: np.ndarray, field2n: np.ndarray) -> np.ndarray:
    """Interpolate a nodal field at embedded points.

    ``idx``/``w``: ``(J, P)`` node indices and weights; ``field2n``: ``(2n,)`` or ``(2n, c)``.
    Returns ``(J, 2)`` or ``(J, 2, c)``.
    """
    fy = field2n[2 * idx]
    fz = field2n[2 * idx + 1]
    if field2n.ndim == 1:
        return np.stack([(fy * w).sum(axis=1), (fz * w).sum(axis=1)], axis=-1)
    return np.stack(
        [(fy * w[..., None]).sum(axis=1), (fz * w[..., None]).sum(axis=1)], axis=1
    )


def _barycentric(tri: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of ``x`` in the triangle ``tri`` (3, 2) (may lie outside)."""
    T = np.array([tri[1] - tri[0], tri[2] - tri[0]]).T
    l12 = np.linalg.solve(T, x - tri[0])
    return np.array([1.0 - l12.sum(), l12[0], l12[1]])


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > 0 else v


class _ForceNodes:
    """Slots of the needle points that carry a force (tip and shaft nodes)."""

    def __init__(self, n_dofs: int, width: int, capacity: int = 16) -> None:
        self.n_dofs = n_dofs
        self.width = width
        self._alloc(capacity)
        self.free_slots: list[int] = list(range(capacity - 1, -1, -1))

    def _alloc(self, cap: int) -> None:
        self.cap = cap
        self.idx = np.zeros((cap, self.width), dtype=np.int64)
        self.w = np.zeros((cap, self.width))
        self.du = np.zeros((self.n_dofs, 2 * cap))
        self.dv = np.zeros((self.n_dofs, 2 * cap))
        self.compliance = np.zeros((2 * cap, 2 * cap))  # C[2j:2j+2, 2k:2k+2] = B_j du_k
        self.active = np.zeros(cap, dtype=bool)

    def grow(self) -> None:
        old = (self.idx, self.w, self.du, self.dv, self.compliance, self.active, self.cap)
        self._alloc(2 * old[-1])
        c = old[-1]
        self.idx[:c], self.w[:c], self.active[:c] = old[0], old[1], old[5]
        self.du[:, : 2 * c], self.dv[:, : 2 * c] = old[2], old[3]
        self.compliance[: 2 * c, : 2 * c] = old[4]
        self.free_slots.extend(range(2 * c - 1, c - 1, -1))

    def add(self, idx: np.ndarray, w: np.ndarray, du: np.ndarray, dv: np.ndarray) -> int:
        if not self.free_slots:
            self.grow()
        k = self.free_slots.pop()
        self.idx[k], self.w[k] = idx, w
        self.du[:, 2 * k : 2 * k + 2], self.dv[:, 2 * k : 2 * k + 2] = du, dv
        self.active[k] = True
        act = np.flatnonzero(self.active)
        # column block: response of every active point to the new point's forces
        cols = _gather(self.idx[act], self.w[act], du)  # (J, 2, 2)
        rows = _gather(idx[None, :], w[None, :], self.du)[0]  # (2, 2cap)
        self.compliance[2 * k : 2 * k + 2, :] = rows
        for j, a in enumerate(act):
            self.compliance[2 * a : 2 * a + 2, 2 * k : 2 * k + 2] = cols[j]
        return k

    def remove(self, k: int) -> None:
        self.active[k] = False
        self.du[:, 2 * k : 2 * k + 2] = 0.0
        self.dv[:, 2 * k : 2 * k + 2] = 0.0
        self.compliance[2 * k : 2 * k + 2, :] = 0.0
        self.compliance[:, 2 * k : 2 * k + 2] = 0.0
        self.free_slots.append(k)


# ---------------------------------------------------------------------------------------------
# the simulator
# ---------------------------------------------------------------------------------------------
class NeedleSimulator:
    """Simulate bevel-tip needle insertions in one tissue model (mesh and model built once).

    Parameters
    ----------
    model : needle_planner.core.fem.TissueModel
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
    """

    def __init__(self, model, needle, integrator, z0: float, boundary: np.ndarray, locator=None):
        self.model = model
        self.mesh = model.mesh
        self.needle = needle
        self.integrator = integrator
        self.z0 = float(z0)
        self.boundary = np.asarray(boundary, dtype=float)
        if locator is None:
            from needle_planner.core.locate import PointLocator

            locator = PointLocator(self.mesh)
        self.locator = locator
        self._response_cache: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}
        lo, hi = self.mesh.nodes.min(axis=0), self.mesh.nodes.max(axis=0)
        self.scale = float(np.hypot(*(hi - lo)))

    # -- construction from a scene ----------------------------------------------------------
    @classmethod
    def from_scene(cls, scene, *, integrator: str | None = None, mesh=None, needle=None):
        """Mesh the scene, build its tissue model and integrator, and wrap them.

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
        from needle_planner.core.fem import TissueModel
        from needle_planner.core.integrators import make_integrator
        from needle_planner.core.mesh import build_mesh

        mesh = build_mesh(scene) if mesh is None else mesh
        sim = scene.simulation
        model = TissueModel.from_mesh(
            mesh,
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
        return cls(model, needle, integ, scene.insertion.z0, scene.tissue.boundary)

    # -- embedding --------------------------------------------------------------------------
    def _embed(self, point: np.ndarray, spread: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """Node indices and weights interpolating a (spread) point force at ``point``."""
        radius = self.needle.contact_radius if spread else 0.0
        if radius > 0:
            pts = point[None, :] + radius * _DISK_OFFSETS
            wq = _DISK_WEIGHTS
        else:
            pts, wq = point[None, :], np.ones(1)
        elem, bary = self.locator.locate(pts)
        ok = elem >= 0
        if ok.any():
            ok &= ~self.mesh.rigid_elements[np.where(ok, elem, 0)]
        if not ok[0] and not ok.any():
            return None
        wq = np.where(ok, wq, 0.0)
        wq = wq / wq.sum()
        elem_ok = np.where(ok, elem, 0)
        idx = self.mesh.elements[elem_ok].reshape(-1)
        w = (bary * wq[:, None]).reshape(-1)
        return idx, w

    def _responses(self, idx: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integrator response (du, dv), each (2n, 2), to unit y and z forces spread on idx/w."""
        n2 = self.mesh.n_dofs
        cols = np.zeros((n2, 2))
        np.add.at(cols[:, 0], 2 * idx, w)
        np.add.at(cols[:, 1], 2 * idx + 1, w)
        free = ~self.mesh.fixed_nodes[idx]
        if not free.any():
            return np.zeros((n2, 2)), np.zeros((n2, 2))
        du, dv = self.integrator.response(cols)
        return np.asarray(du), np.asarray(dv)

    def _deformation_gradient(self, element: int, u: np.ndarray) -> np.ndarray:
        nodes = self.mesh.elements[element]
        X = self.mesh.nodes[nodes]
        ue = np.stack([u[2 * nodes], u[2 * nodes + 1]], axis=1)  # (3, 2)
        dX = np.array([X[1] - X[0], X[2] - X[0]]).T  # columns: edge vectors
        du = np.array([ue[1] - ue[0], ue[2] - ue[0]]).T
        return np.eye(2) + du @ np.linalg.inv(dX)

    # -- the simulation ---------------------------------------------------------------------
    def simulate_path(self, y0: float, theta: float, bevel: str, depth: float) -> InsertionResult:
        """Planner entry point: simulate ``(y0, theta, bevel)`` to ``depth`` [m], no frames."""
        return self.simulate(InsertionPlan(float(y0), float(theta), bevel, float(depth)))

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
            ``(y0, theta, bevel, depth)``.
        frame_every : int, optional
            Keep a snapshot every this many frames (and always the last one).
        callback : callable, optional
            Called with each kept :class:`InsertionFrame` as it is made (progress display,
            streaming to RViz).
        """
        plan.validate()
        t_start = time.perf_counter()
        needle = self.needle
        sign = bevel_sign(plan.bevel)
        h = float(self.integrator.time_step)
        v = float(needle.insertion_speed)
        advance = v * h
        theta_d = float(needle.deflection_angle)
        p0 = np.array([plan.y0, self.z0])
        q0 = direction(plan.theta)
        mesh = self.mesh
        n2 = mesh.n_dofs

        path: list[np.ndarray] = [p0.copy()]
        svals: list[float] = [0.0]
        zero_u = np.zeros(n2)

        def finish(status, message, *, entry_index=-1, u=zero_u, needle_w=None, tip_w=None,
                   frames=(), tip_f=(), n_st=(), n_sl=(), cuts=0, steps=0, umax=0.0):
            path_arr = np.array(path)
            tip_m = path_arr[-1].copy()
            return InsertionResult(
                status=status,
                message=message or STATUS_MESSAGES[status],
                plan=plan,
                path=path_arr,
                s=np.array(svals),
                entry_index=entry_index,
                tip_material=tip_m,
                tip_world=tip_m.copy() if tip_w is None else tip_w,
                needle_world=path_arr.copy() if needle_w is None else needle_w,
                displacement=u,
                max_displacement=float(umax),
                frames=tuple(frames),
                tip_force=np.asarray(tip_f, dtype=float),
                n_stuck=np.asarray(n_st, dtype=np.int64),
                n_slipping=np.asarray(n_sl, dtype=np.int64),
                cuts=cuts,
                steps=steps,
                substeps=int(self.integrator.substeps),
                integrator=str(self.integrator.kind),
                wall_time_s=time.perf_counter() - t_start,
            )

        s_entry = ray_polygon_entry(p0, q0, self.boundary)
        if s_entry is None or s_entry >= plan.depth:
            reach = plan.depth
            path.append(p0 + reach * q0)
            svals.append(reach)
            if s_entry is None:
                return finish(InsertionStatus.MISSED_TISSUE, None)
            return finish(InsertionStatus.COMPLETED, "depth reached before the tissue")
        entry = p0 + s_entry * q0
        if s_entry > 0:
            path.append(entry.copy())
            svals.append(float(s_entry))
        entry_index = len(path) - 1
        # the entry point, nudged inside to locate it robustly
        nudge = 1e-9 * self.scale
        entry_in = entry + nudge * q0
        e_elem, _ = self.locator.locate(entry_in[None, :])
        if e_elem[0] < 0:
            return finish(InsertionStatus.LEFT_TISSUE, "the entry point is not inside the mesh",
                          entry_index=entry_index)
        if mesh.rigid_elements[e_elem[0]]:
            return finish(InsertionStatus.HIT_RIGID, "the needle enters the tissue at a rigid "
                          "region", entry_index=entry_index)
        crossing = self.locator.first_boundary_crossing(p0 + max(s_entry - 1e-6, 0) * q0,
                                                        entry_in)
        if crossing is not None and mesh.boundary_edge_fixed[crossing[0]]:
            return finish(InsertionStatus.HIT_FIXED_BOUNDARY, "the needle enters the tissue "
                          "through a fixed boundary edge", entry_index=entry_index)

        # ---- needle points --------------------------------------------------------------
        width = 3 * (len(_DISK_WEIGHTS) if needle.contact_radius > 0 else 1)
        fn = _ForceNodes(n2, width)
        path_elem: list[int] = []  # element and barycentric coords of each channel point
        path_bary: list[np.ndarray] = []

        def embed_path_point(x: np.ndarray) -> None:
            el, ba = self.locator.locate(x[None, :])
            if el[0] < 0 and path_elem:
                # on the boundary within round-off: extrapolate from the previous element
                el = np.array([path_elem[-1]])
                ba = _barycentric(mesh.nodes[mesh.elements[el[0]]], x)[None, :]
            path_elem.append(int(el[0]))
            path_bary.append(ba[0])

        def new_force_node(x: np.ndarray) -> int | None:
            emb = self._embed(x, spread=True)
            if emb is None:
                return None
            du, dv = self._responses(*emb)
            return fn.add(emb[0], emb[1], du, dv)

        embed_path_point(entry_in)
        tip_slot = new_force_node(entry_in)
        if tip_slot is None:
            return finish(InsertionStatus.LEFT_TISSUE, "the entry point cannot carry a force",
                          entry_index=entry_index)
        # per-slot state
        cap_state = {"dir": {}, "state": {}, "u": {}, "path_index": {}}
        dirs = cap_state["dir"]
        fstate = cap_state["state"]
        u_prev = cap_state["u"]
        slot_path = cap_state["path_index"]
        dirs[tip_slot] = q0.copy()
        u_prev[tip_slot] = np.zeros(2)
        slot_path[tip_slot] = entry_index
        shaft: list[int] = []  # slots of shaft nodes, base to tip
        last_shaft_s = -math.inf  # material arc position of the last shaft node
        arc = [0.0]  # material arc length of each channel point from the entry
        tip_dir_m = q0.copy()  # material direction of the tip segment

        state = self.integrator.initial_state()
        depth = float(s_entry)
        n_frames_total = max(math.ceil((plan.depth - s_entry) / advance - 1e-9), 0)
        tip_f_hist: list[float] = []
        n_st_hist: list[int] = []
        n_sl_hist: list[int] = []
        frames: list[InsertionFrame] = []
        cuts = 0
        umax = 0.0
        gap = 0.0  # channel end ahead of the needle tip along the needle [m]
        quasi_static = self.integrator.kind == "quasi_static"
        kin = needle.kinetic_friction
        stick_speed = needle.stick_velocity_tolerance * v
        tol_pen = 1e-9 * max(needle.cut_step, 1e-12)
        f_threshold = needle.cut_force / math.cos(theta_d)  # axial tip force that cuts [N]
        status = InsertionStatus.COMPLETED
        status_msg = None
        u_full = zero_u
        u_good = zero_u

        def solve_forces(u_free_pts, contact: bool, push: float, targets: dict):
            """Scalar forces of the active slots; returns (slots, f, u_pts (J,2))."""
            act = [tip_slot] + shaft
            J = len(act)
            D = np.array([dirs[a] for a in act])  # (J, 2)
            ix = np.array([[2 * a, 2 * a + 1] for a in act]).reshape(-1)
            C = fn.compliance[np.ix_(ix, ix)].reshape(J, 2, J, 2)
            S = np.einsum("ja,jakb,kb->jk", D, C, D)
            A = np.zeros((J, J))
            b = np.zeros(J)
            uf_t = np.einsum("ja,ja->j", D, u_free_pts)
            for r, a in enumerate(act):
                if r == 0:
                    if contact:
                        A[0] = S[0]
                        b[0] = push - uf_t[0]
                    else:
                        A[0, 0] = 1.0
                elif fstate[a] == FrictionState.STUCK:
                    A[r] = S[r]
                    b[r] = targets[a] - uf_t[r]
                else:
                    g = kin / h
                    A[r] = g * S[r]
                    A[r, r] += 1.0
                    b[r] = kin * v + g * (float(dirs[a] @ u_prev[a]) - uf_t[r])
            try:
                f = np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                f = np.linalg.lstsq(A, b, rcond=None)[0]
            u_pts = u_free_pts + np.einsum("jakb,kb,k->ja", C, D, f)
            return act, f, u_pts, D

        def field_from(free_u, act, f, D):
            F2 = np.zeros(2 * fn.cap)
            for r, a in enumerate(act):
                F2[2 * a : 2 * a + 2] = f[r] * D[r]
            return free_u + fn.du @ F2, F2

        def world_path(u):
            pe = np.array(path_elem)
            nodes = mesh.elements[pe]  # (K, 3)
            bary = np.array(path_bary)
            uy = (u[2 * nodes] * bary).sum(axis=1)
            uz = (u[2 * nodes + 1] * bary).sum(axis=1)
            channel = np.array(path[entry_index:]) + np.stack([uy, uz], axis=1)
            return channel

        def needle_length_to_channel_end(u):
            ch = world_path(u)
            straight = float(np.hypot(*(ch[0] - p0)))
            return straight + float(np.sum(np.hypot(*np.diff(ch, axis=0).T))), ch

        stop = False
        frame_index = 0
        for frame_index in range(n_frames_total):
            step_adv = min(advance, plan.depth - depth)
            depth += step_adv
            free = self.integrator.free_step(state)
            free_u = np.asarray(free.u)
            # stuck targets: move with the needle
            targets = {}
            for a in shaft:
                if fstate[a] == FrictionState.STUCK:
                    targets[a] = float(dirs[a] @ u_prev[a]) + step_adv
            gap -= step_adv
            cuts_this_frame = 0
            peak_tip_force = 0.0
            while True:
                act_slots = [tip_slot] + shaft
                if quasi_static:
                    u_free_pts = np.zeros((len(act_slots), 2))
                else:
                    u_free_pts = _gather(fn.idx[act_slots], fn.w[act_slots], free_u)
                contact = gap < -tol_pen
                push = float(dirs[tip_slot] @ u_prev[tip_slot]) - gap if contact else 0.0
                for _ in range(MAX_FRICTION_PASSES):
                    act, f, u_pts, D = solve_forces(u_free_pts, contact, push, targets)
                    if contact and f[0] < 0.0:
                        contact = False
                        continue
                    over = [
                        r
                        for r in range(1, len(act))
                        if fstate[act[r]] == FrictionState.STUCK and abs(f[r]) > needle.slip_force
                    ]
                    if not over:
                        break
                    for r in over:
                        fstate[act[r]] = FrictionState.SLIPPING
                if not np.all(np.isfinite(f)):
                    status, status_msg = InsertionStatus.DIVERGED, "non-finite needle force"
                    stop = True
                    break
                tip_force = float(f[0]) if contact else 0.0
                peak_tip_force = max(peak_tip_force, min(tip_force, f_threshold))
                if not (contact and cutting.should_cut(tip_force, theta_d, needle.cut_force)):
                    break
                if cuts_this_frame >= MAX_CUTS_PER_FRAME:
                    break
                # ---- cut ------------------------------------------------------------
                # the forces are linear in the penetration (same active set): the cut happens
                # at the penetration where the tip force first reaches the threshold, not at
                # the end of the frame's push
                _, f_z, u_z, _ = solve_forces(u_free_pts, True, push + gap, targets)
                f_thr = f_threshold
                span = f[0] - f_z[0]
                alpha = 1.0 if span <= 0 else min(max((f_thr - f_z[0]) / span, 0.0), 1.0)
                f = f_z + alpha * (f - f_z)
                u_pts = u_z + alpha * (u_pts - u_z)
                u_now, _ = field_from(free_u, act, f, D)
                x_tip_m = path[-1]
                el_tip = path_elem[-1]
                Fg = self._deformation_gradient(el_tip, u_now)
                q_world = _unit(Fg @ tip_dir_m)
                r_world = cutting.cut_direction(q_world, sign, theta_d)
                dX = cutting.material_cut_step(Fg, r_world, needle.cut_step)
                x_new = x_tip_m + dX
                ended = self._check_cut_segment(x_tip_m, x_new)
                if ended is not None:
                    status, status_msg, x_stop = ended
                    if x_stop is not None and np.hypot(*(x_stop - x_tip_m)) > 0:
                        path.append(x_stop)
                        svals.append(depth)
                        embed_path_point(x_stop - nudge * _unit(dX))
                    stop = True
                    break
                cuts += 1
                cuts_this_frame += 1
                path.append(x_new)
                svals.append(depth)
                embed_path_point(x_new)
                arc.append(arc[-1] + float(np.hypot(*dX)))
                # the old tip becomes a shaft node or a plain path point
                old_tip = tip_slot
                new_slot = new_force_node(x_new)
                if new_slot is None:
                    status, status_msg = InsertionStatus.LEFT_TISSUE, None
                    stop = True
                    break
                u_prev[old_tip] = u_pts[0]
                old_arc = arc[slot_path[old_tip] - entry_index]
                if old_arc - last_shaft_s >= needle.shaft_node_spacing:
                    shaft.append(old_tip)
                    last_shaft_s = old_arc
                    prev_pt = path[max(slot_path[old_tip] - 1, entry_index)]
                    dirs[old_tip] = _unit(x_new - prev_pt) if slot_path[old_tip] > entry_index \
                        else _unit(dX)
                    fstate[old_tip] = FrictionState.STUCK
                    targets[old_tip] = float(dirs[old_tip] @ u_prev[old_tip])
                else:
                    fn.remove(old_tip)
                    for dct in (dirs, fstate, u_prev, slot_path):
                        dct.pop(old_tip, None)
                tip_slot = new_slot
                tip_dir_m = _unit(dX)
                dirs[tip_slot] = tip_dir_m.copy()
                slot_path[tip_slot] = len(path) - 1
                u_new_tip = _gather(fn.idx[[tip_slot]], fn.w[[tip_slot]], u_now)[0]
                u_prev[tip_slot] = u_new_tip
                length, _ = needle_length_to_channel_end(u_now)
                gap = length - depth
            if stop and status is not InsertionStatus.COMPLETED and not np.all(np.isfinite(f)):
                break
            # ---- end of frame: state, friction transitions, bookkeeping -------------------
            u_full, F2 = field_from(free_u, act, f, D)
            if not quasi_static:
                state = type(free)(u=u_full, v=np.asarray(free.v) + fn.dv @ F2,
                                   t=getattr(free, "t", 0.0))
            rel = []
            for r, a in enumerate(act):
                if r > 0:
                    rel.append(v - float(D[r] @ (u_pts[r] - u_prev[a])) / h)
                u_prev[a] = u_pts[r]
            if len(act) > 1:
                new_states = update_friction_states(
                    np.array([fstate[a] for a in act[1:]]),
                    f[1:],
                    np.array(rel),
                    needle.slip_force,
                    stick_speed,
                )
                for a, st in zip(act[1:], new_states, strict=True):
                    fstate[a] = FrictionState(int(st))
            length, channel_w = needle_length_to_channel_end(u_full)
            gap = length - depth
            tip_f_hist.append(peak_tip_force)
            n_sl = sum(1 for a in shaft if fstate[a] == FrictionState.SLIPPING)
            n_st_hist.append(len(shaft) - n_sl)
            n_sl_hist.append(n_sl)
            disp = np.hypot(u_full[0::2], u_full[1::2])
            frame_umax = float(disp.max()) if disp.size else 0.0
            if not np.isfinite(frame_umax) or frame_umax > self.scale:
                status, status_msg = InsertionStatus.DIVERGED, "runaway displacement"
            elif self.model.inverted_elements(u_full).any():
                status = InsertionStatus.DIVERGED
                status_msg = "an element would invert (tissue pushed too far without cutting)"
            if status is InsertionStatus.DIVERGED:
                stop = True
                u_full = u_good  # report the last valid deformation
                length, channel_w = needle_length_to_channel_end(u_full)
            else:
                umax = max(umax, frame_umax)
            u_good = u_full
            last = stop or frame_index == n_frames_total - 1
            if frame_every is not None and (frame_index % frame_every == 0 or last):
                frm = self._frame(frame_index, depth, v, u_full, p0, channel_w, tip_force)
                frames.append(frm)
                if callback is not None:
                    callback(frm)
            if stop:
                break

        steps = len(tip_f_hist)
        if steps == 0:
            u_full = zero_u
        length, channel_w = needle_length_to_channel_end(u_full)
        needle_w = self._needle_shape(p0, channel_w)
        return finish(
            status,
            status_msg,
            entry_index=entry_index,
            u=u_full,
            needle_w=needle_w,
            tip_w=needle_w[-1].copy(),
            frames=frames,
            tip_f=tip_f_hist,
            n_st=n_st_hist,
            n_sl=n_sl_hist,
            cuts=cuts,
            steps=steps,
            umax=umax,
        )

    # -- pieces -------------------------------------------------------------------------------
    @staticmethod
    def _needle_shape(p0: np.ndarray, channel_w: np.ndarray) -> np.ndarray:
        """World needle polyline: base, straight to the entry, along the channel to the tip."""
        return np.vstack([p0[None, :], channel_w])

    def _frame(self, index, depth, v, u, p0, channel_w, tip_force) -> InsertionFrame:
        shape = self._needle_shape(p0, channel_w)
        return InsertionFrame(
            index=index,
            time=depth / v,
            depth=depth,
            displacement=u.copy(),
            needle_world=shape,
            tip_world=shape[-1].copy(),
            tip_material=np.asarray(channel_w[-1]),
            tip_force=tip_force,
        )

    def _check_cut_segment(self, a: np.ndarray, b: np.ndarray):
        """Status, message and stopping point if the cut a→b leaves cuttable tissue."""
        crossing = self.locator.first_boundary_crossing(a, b)
        if crossing is not None:
            edge, t = crossing
            x_stop = a + t * (b - a)
            if self.mesh.boundary_edge_fixed[edge]:
                return InsertionStatus.HIT_FIXED_BOUNDARY, None, x_stop
            return InsertionStatus.LEFT_TISSUE, None, x_stop
        el, _ = self.locator.locate(b[None, :])
        if el[0] < 0:
            return InsertionStatus.LEFT_TISSUE, None, None
        if self.mesh.rigid_elements[el[0]]:
            # bisect for the rigid region's boundary along the cut
            lo, hi = 0.0, 1.0
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                e, _ = self.locator.locate((a + mid * (b - a))[None, :])
                if e[0] >= 0 and not self.mesh.rigid_elements[e[0]]:
                    lo = mid
                else:
                    hi = mid
            return InsertionStatus.HIT_RIGID, None, a + lo * (b - a)
        return None
