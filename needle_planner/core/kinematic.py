"""Rigid-tissue limit of the needle simulation: the constant-curvature kinematic needle.

In the limit of stiff tissue, zero cut force and zero friction the cutting rule of
:mod:`needle_planner.core.cutting` turns the cut channel by the deflection angle ``theta_d``
at every cut step ``d_cut``. The channel is then the polygon whose vertices are

    v_0 = entry point,   v_j = v_{j-1} + d_cut * direction(theta + b * j * theta_d),

(``b = +1`` bevel left, ``-1`` bevel right). Its vertices lie on a circle of radius
``R = d_cut / (2 sin(theta_d / 2))``; that circle's tangent at the entry point is the insertion
direction turned by ``b * theta_d / 2`` (the discrete rule cuts its first chord already
deflected), which tends to the insertion direction as ``d_cut -> 0``.

Bevel flips (``InsertionPlan.flip_depths``): the chord ``j`` is cut when the tip reaches its
start vertex, at insertion depth ``s_j = s_entry + (j - 1) d_cut``, and turns toward the bevel
side current there, ``b_j = b * (-1)^(number of flip depths <= s_j)``:

    v_j = v_{j-1} + d_cut * direction(theta + theta_d * (b_1 + ... + b_j)).

The channel is then a chain of polygons inscribed in circles of radius ``R`` whose sides
alternate; every vertex, a flip vertex included, turns the channel by ``theta_d``, and as
``d_cut -> 0`` the chain tends to tangent arcs of radius ``R`` joined at the flip depths (a
flip acts from the first cut step starting at or after its depth).

Before the tip touches the tissue the needle is supported and moves straight from the base
``p0 = (y0, z0)`` along ``direction(theta)``. The insertion stops where the path enters a rigid
region (``"hit_rigid"``) or leaves the tissue (``"left_tissue"``, or ``"hit_fixed_boundary"``
through an edge flagged as fixed). A ray that never meets the tissue gives a straight path and
``"missed_tissue"``.

:class:`KinematicSimulator` implements the planner's ``PathSimulator`` protocol
(``simulate_path``) and a vectorized :meth:`KinematicSimulator.simulate_batch` used for the
planner's global seeding grid. Everything is plain numpy.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numba
import numpy as np
from numba import njit, prange

from needle_planner.core.errors import InvalidRequestError, ModelTooLargeError
from needle_planner.core.geometry import (
    BOUNDARY_RTOL,
    bevel_sign,
    point_in_polygon,
    polygon_scale,
)
from needle_planner.core.parallel import PARALLEL_CALL
from needle_planner.core.paths import (
    STATUS_MESSAGES,
    InsertionFrame,
    InsertionPlan,
    InsertionResult,
    InsertionStatus,
    SimulatedPath,
    flip_array,
    frames_to,
)

logger = logging.getLogger(__name__)

#: status of each integer code of ``KinematicBatch.status``: the codes are
#: :class:`~needle_planner.core.paths.InsertionStatus` codes (``InsertionStatus.from_code``)
STATUS_NAMES: tuple[str, ...] = tuple(status.value for status in InsertionStatus)
_COMPLETED = InsertionStatus.COMPLETED.code
_HIT_RIGID = InsertionStatus.HIT_RIGID.code
_LEFT = InsertionStatus.LEFT_TISSUE.code
_FIXED = InsertionStatus.HIT_FIXED_BOUNDARY.code
_MISSED = InsertionStatus.MISSED_TISSUE.code

#: largest output of one batch call [bytes] (points and arc lengths)
MAX_BATCH_BYTES = 2**31
#: number of insertions processed together by the batch kernel (bounds the temporary arrays)
_CHUNK = 192
#: batches of at least this many insertions are marched in numba's threads (the rows are
#: independent: the same numbers for any thread count)
PARALLEL_BATCH = 256


def _finite_array(values: Any, name: str) -> np.ndarray:
    """``values`` as a 1-D float array, refused by name unless every entry is finite."""
    if type(values) is np.ndarray and values.dtype == np.float64 and values.ndim == 1:
        # already a float array (the planner's calls): only the finiteness to check
        if not np.isfinite(values).all():
            raise InvalidRequestError(name, values, "must be finite numbers")
        return values
    try:
        if np.iscomplexobj(values):
            raise TypeError("complex")
        arr = np.atleast_1d(np.asarray(values, dtype=np.float64))
    except (OverflowError, TypeError, ValueError):
        raise InvalidRequestError(name, values, "must be finite numbers") from None
    if arr.ndim != 1 or not np.all(np.isfinite(arr)):
        raise InvalidRequestError(name, values, "must be finite numbers")
    return arr


def _finite_scalar(value: Any, name: str) -> float:
    """``value`` as one finite float, refused by name otherwise (:func:`_finite_array`'s rule)."""
    if type(value) is float or type(value) is np.float64:
        if not math.isfinite(value):
            raise InvalidRequestError(name, value, "must be finite numbers")
        return float(value)
    arr = _finite_array(value, name)
    if arr.size != 1:
        raise InvalidRequestError(name, value, "must be one finite number")
    return float(arr[0])


def _depth_value(depth: Any) -> float:
    """The insertion depth [m] as a float, refused unless finite and >= 0."""
    try:
        value = float(depth)
    except (OverflowError, TypeError, ValueError):
        raise InvalidRequestError("depth", depth, "must be a finite length >= 0") from None
    if not (value >= 0.0 and math.isfinite(value)):
        raise InvalidRequestError("depth", depth, "must be a finite length >= 0")
    return value


def _too_large(n: int, m: float, depth: float) -> ModelTooLargeError:
    """The refusal of ``n`` insertions of ``m`` points: beyond :data:`MAX_BATCH_BYTES`."""
    return ModelTooLargeError(
        "depth", depth,
        f"{n} insertions of {float(m):.4g} points need {n * float(m) * 24 / 2**30:.3g} GiB "
        f"(limit {MAX_BATCH_BYTES / 2**30:.3g} GiB); ask for a shorter depth",
    )


def radius_of_curvature(cut_step: float, deflection_angle: float) -> float:
    """Radius [m] of the circle through the cut-step vertices: ``d_cut / (2 sin(theta_d/2))``.

    Returns ``inf`` for a zero deflection angle (straight needle).
    """
    s = math.sin(0.5 * abs(deflection_angle))
    return math.inf if s == 0.0 else cut_step / (2.0 * s)


@dataclass(frozen=True)
class KinematicBatch:
    """Paths of many kinematic insertions with one depth, padded to a common length.

    Attributes
    ----------
    points : ndarray
        ``(n, m, 2)`` material points ``[y, z]`` [m]: base, entry, cut vertices, tip. Entries
        past ``n_valid[i]`` repeat the last valid point (zero-length segments).
    s : ndarray
        ``(n, m)`` arc length from the base [m], non-decreasing (padding repeats the last).
    status : ndarray
        ``(n,)`` :class:`~needle_planner.core.paths.InsertionStatus` codes.
    n_valid : ndarray
        ``(n,)`` number of valid points of each path.
    """

    points: np.ndarray
    s: np.ndarray
    status: np.ndarray
    n_valid: np.ndarray


class KinematicSimulator:
    """Constant-curvature needle in rigid tissue (the rigid limit of the cutting model).

    Parameters
    ----------
    boundary : ndarray
        ``(k, 2)`` CCW tissue boundary polygon [m].
    deflection_angle : float
        Deflection angle ``theta_d`` [rad] per cut step (>= 0).
    cut_step : float
        Cut step ``d_cut`` [m] (> 0).
    z0 : float
        z coordinate [m] of the needle base ``p0 = (y0, z0)``.
    rigid_polygons : sequence of ndarray
        Rigid regions (bone); the insertion stops on entering one.
    fixed_edges : sequence of int, optional
        Indices of boundary edges (edge ``i`` joins vertex ``i`` and ``i + 1``) that are fixed;
        leaving through one of them reports ``"hit_fixed_boundary"``.
    insertion_speed : float
        Needle speed [m/s] of the frames of :meth:`simulate` (no effect on the path).
    time_step : float
        Frame time step [s] of :meth:`simulate` (no effect on the path).
    """

    #: an insertion to depth d ends exactly at arc length d (the planner may cut paths anywhere)
    tip_at_depth = True

    def __init__(
        self,
        boundary: np.ndarray,
        deflection_angle: float,
        cut_step: float,
        z0: float,
        rigid_polygons: Sequence[np.ndarray] = (),
        fixed_edges: Sequence[int] = (),
        insertion_speed: float = 0.05,
        time_step: float = 0.01,
    ) -> None:
        self.boundary = np.ascontiguousarray(boundary, dtype=np.float64)
        if not (cut_step > 0.0 and math.isfinite(cut_step)):
            raise InvalidRequestError("needle.cut_step", cut_step, "must be a positive length")
        if not (deflection_angle >= 0.0 and math.isfinite(deflection_angle)):
            raise InvalidRequestError(
                "needle.deflection_angle", deflection_angle, "must be a finite angle >= 0"
            )
        for key, value in (("needle.insertion_speed", insertion_speed),
                           ("needle.time_step", time_step)):
            if not (value > 0.0 and math.isfinite(value)):
                raise InvalidRequestError(key, value, "must be a positive finite number")
        self.insertion_speed = float(insertion_speed)
        self.time_step = float(time_step)
        self.deflection_angle = float(deflection_angle)
        self.cut_step = float(cut_step)
        self.z0 = float(z0)
        self.rigid_polygons = tuple(np.asarray(p, dtype=np.float64) for p in rigid_polygons)
        nb = self.boundary.shape[0]
        fixed = np.zeros(nb, dtype=bool)
        for i in fixed_edges:
            fixed[int(i) % nb] = True
        self.fixed_edges = fixed
        # all edges the path is tested against: boundary first, then the rigid regions
        a = [self.boundary]
        kind = [np.where(fixed, _FIXED, _LEFT)]
        for poly in self.rigid_polygons:
            a.append(poly)
            kind.append(np.full(poly.shape[0], _HIT_RIGID))
        self._edge_a = np.concatenate(a)
        self._edge_b = np.concatenate([np.roll(p, -1, axis=0) for p in a])
        self._edge_kind = np.concatenate(kind).astype(np.int64)
        self._nb = nb
        self._tol = BOUNDARY_RTOL * polygon_scale(self.boundary)
        sizes = [p.shape[0] for p in self.rigid_polygons]
        self._rigid_start = (nb + np.concatenate([[0], np.cumsum(sizes)])).astype(np.int64)

    @property
    def radius(self) -> float:
        """Radius of curvature [m] of the kinematic path (``inf`` when straight)."""
        return radius_of_curvature(self.cut_step, self.deflection_angle)

    @classmethod
    def from_scene(cls, scene: Any) -> "KinematicSimulator":
        """Build the kinematic simulator of a :class:`~needle_planner.core.scene.Scene`.

        Uses the tissue boundary, the rigid regions, the needle's cut step and deflection
        angle, the base ``z0`` of the insertion limits, the fixed boundary edges when the
        scene declares them (``scene.tissue.fixed_edges``), and the needle's speed and frame
        time step (for the frames of :meth:`simulate`).
        """
        tissue = scene.tissue
        rigid = [r.polygon for r in tissue.regions if getattr(r.material, "rigid", False)]
        fixed = tuple(getattr(tissue, "fixed_edges", ()) or ())
        return cls(
            tissue.boundary,
            scene.needle.deflection_angle,
            scene.needle.cut_step,
            scene.insertion.z0,
            rigid_polygons=rigid,
            fixed_edges=fixed,
            insertion_speed=scene.needle.insertion_speed,
            time_step=scene.needle.time_step,
        )

    # ----------------------------------------------------------------------------------------
    def simulate_path(self, y0: float, theta: float, bevel: str, depth: float,
                      flip_depths: Sequence[float] = ()) -> Any:
        """Simulate one insertion to ``depth`` [m] of arc length from the base.

        ``flip_depths`` [m] are the insertion depths of the plan's bevel rotations
        (strictly increasing inside ``(0, depth)``; ``bevel`` is the starting side).
        Returns a :class:`.paths.SimulatedPath` (path from the base through the entry point to
        the tip, arc lengths, status). The arithmetic of :meth:`simulate_batch` (its kernels,
        then the zero-length steps dropped), in one compiled call: the planner's searches
        make thousands of these.
        """
        y = _finite_scalar(y0, "y0")
        th = _finite_scalar(theta, "theta")
        args = self.path_kernel_args(bevel, depth, flip_depths)
        path, s, code = path_kernel(y, th, *args)
        if code < 0:
            raise _too_large(1, float(s[0]), args[4])
        status = InsertionStatus.from_code(int(code))
        message = "" if status == "completed" else f"stopped: {status} at s={s[-1]:.6g} m"
        return SimulatedPath(path=path, s=s, status=status, message=message)

    def path_kernel_args(self, bevel: str, depth: float, flip_depths: Sequence[float] = ()
                         ) -> tuple:
        """The arguments of :func:`path_kernel` after ``(y0, theta)`` (validated).

        :meth:`simulate_path` is ``path_kernel(y0, theta, *args)``; a compiled caller that
        makes many insertions of one bevel and depth (the default method's Newton on the
        corrected model) calls the kernel with the same arguments, so the same numbers.
        ``args[4]`` is the depth [m].
        """
        sign = bevel_sign(bevel)
        depth = _depth_value(depth)
        flips = flip_array(flip_depths, depth)
        return (self.z0, float(sign), self.deflection_angle, self.cut_step, depth, self.boundary,
                self._edge_a, self._edge_b, self._edge_kind, self._rigid_start, self._tol, flips,
                MAX_BATCH_BYTES)

    def simulate(
        self,
        plan: InsertionPlan,
        *,
        frame_every: int | None = None,
        callback: Callable[[InsertionFrame], None] | None = None,
    ) -> InsertionResult:
        """Insert the needle along ``plan``: the contract of ``NeedleSimulator.simulate``.

        The tissue is rigid, so the world and material frames coincide and there is no
        displacement (``displacement`` is empty, ``max_displacement`` 0, every tip force 0).
        Frames advance the needle by ``insertion_speed * time_step`` from the tissue entry
        (frame 0 is the first advance inside the tissue), as in the tissue simulation.

        Parameters
        ----------
        plan : InsertionPlan
            ``(y0, theta, bevel, depth)`` and its ``flip_depths``.
        frame_every : int, optional
            Keep a snapshot every this many frames (and always the last one).
        callback : callable, optional
            Called with each kept :class:`~needle_planner.core.paths.InsertionFrame` as it is
            made.

        Returns
        -------
        InsertionResult
            Never raises for a physical outcome: stops are statuses.
        """
        t_start = time.perf_counter()
        plan.validate()
        if frame_every is not None and (isinstance(frame_every, bool)
                                        or not isinstance(frame_every, int) or frame_every < 1):
            raise InvalidRequestError("frame_every", frame_every, "must be an integer >= 1")
        out = self.simulate_path(plan.y0, plan.theta, plan.bevel, plan.depth,
                                 flip_depths=plan.flip_depths)
        path, s = out.path, out.s
        status = InsertionStatus(out.status)
        entered = status is not InsertionStatus.MISSED_TISSUE and path.shape[0] > 1
        entry_index = 1 if entered else -1
        frames: list[InsertionFrame] = []
        steps = 0
        if entered:
            s_entry = float(s[1])
            reached = float(s[-1])
            advance = self.insertion_speed * self.time_step
            n_frames = frames_to(advance, s_entry, reached)
            steps = n_frames
            for index in range(n_frames):
                depth = min(s_entry + (index + 1) * advance, reached)
                last = index == n_frames - 1
                if frame_every is None or not (index % frame_every == 0 or last):
                    continue
                k = int(np.searchsorted(s, depth, side="left"))
                tip = np.array([np.interp(depth, s, path[:, 0]), np.interp(depth, s, path[:, 1])])
                needle = np.vstack([path[:k], tip[None, :]])
                frame = InsertionFrame(
                    index=index, time=depth / self.insertion_speed, depth=depth,
                    displacement=np.zeros(0), needle_world=needle, tip_world=tip.copy(),
                    tip_material=tip.copy(), tip_force=0.0,
                )
                frames.append(frame)
                if callback is not None:
                    callback(frame)
        cuts = 0
        if entered:
            cuts = int(math.floor((float(s[-1]) - float(s[1])) / self.cut_step + 1e-9))
        return InsertionResult(
            status=status,
            message=out.message or STATUS_MESSAGES[status],
            plan=plan,
            path=path,
            s=s,
            entry_index=entry_index,
            tip_material=path[-1].copy(),
            tip_world=path[-1].copy(),
            needle_world=path.copy(),
            displacement=np.zeros(0),
            max_displacement=0.0,
            frames=tuple(frames),
            tip_force=np.zeros(steps),
            n_stuck=np.zeros(steps, dtype=np.int64),
            n_slipping=np.zeros(steps, dtype=np.int64),
            cuts=cuts,
            steps=steps,
            substeps=1,
            integrator="kinematic",
            wall_time_s=time.perf_counter() - t_start,
        )

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) the batch kernel; seconds taken."""
        t0 = time.perf_counter()
        y = float(self.boundary[:, 0].mean())
        self.simulate_batch(np.array([y, y]), np.array([0.0, 0.1]), "left", 4 * self.cut_step)
        return time.perf_counter() - t0

    def simulate_batch(
        self,
        y0: np.ndarray,
        theta: np.ndarray,
        bevel: str,
        depth: float,
        use_numba: bool = True,
        *,
        flip_depths: Any = (),
    ) -> KinematicBatch:
        """Simulate many insertions ``(y0[i], theta[i])`` with one bevel to one ``depth`` [m].

        See :class:`KinematicBatch` for the padded layout. ``use_numba=False`` runs the
        vectorized plain-numpy twin of the compiled kernel (same results to rounding).
        ``flip_depths`` [m] (1-D, strictly increasing inside ``(0, depth)``, shared by the
        batch) are insertion depths at which the bevel rotates by 180°; ``bevel`` is the
        starting side (see the module docstring for the rule).
        """
        y0 = _finite_array(y0, "y0")
        theta = _finite_array(theta, "theta")
        y0, theta = np.broadcast_arrays(y0, theta)
        sign = bevel_sign(bevel)
        depth = _depth_value(depth)
        flips = flip_array(flip_depths, depth)
        n = y0.shape[0]
        p0 = np.empty((n, 2))
        p0[:, 0] = y0
        p0[:, 1] = self.z0
        if use_numba:
            s_entry = _entry_kernel(p0, theta, self.boundary, self._tol)
        else:
            q = np.stack([np.sin(theta), np.cos(theta)], axis=-1)
            s_entry = self._entry(p0, q)
        finite = np.isfinite(s_entry)
        first = float(s_entry[finite].min()) if np.any(finite) else math.inf
        need = _points_needed(depth, first, self.cut_step)
        if n * need * 3 * 8 > MAX_BATCH_BYTES:
            raise _too_large(n, need, depth)
        m = int(need)
        k_max = m - 2
        points = np.empty((n, m, 2))
        s_all = np.empty((n, m))
        status = np.zeros(n, dtype=np.int64)
        n_valid = np.empty(n, dtype=np.int64)
        if use_numba:
            args = (float(sign), self.deflection_angle, self.cut_step, depth, self.boundary,
                    self._edge_a, self._edge_b, self._edge_kind, self._rigid_start, k_max)
            threads = numba.get_num_threads() if n >= PARALLEL_BATCH else 1
            if threads > 1:
                with PARALLEL_CALL:
                    _march_parallel(p0, theta, *args, points, s_all, status, n_valid, s_entry,
                                    flips, threads)
            else:
                _march_kernel(p0, theta, *args, points, s_all, status, n_valid, s_entry, flips)
            return KinematicBatch(points=points, s=s_all, status=status, n_valid=n_valid)
        for lo in range(0, n, _CHUNK):
            hi = min(n, lo + _CHUNK)
            self._chunk(
                p0[lo:hi], q[lo:hi], theta[lo:hi], s_entry[lo:hi], sign, depth, k_max,
                points[lo:hi], s_all[lo:hi], status[lo:hi], n_valid[lo:hi], flips,
            )
        return KinematicBatch(points=points, s=s_all, status=status, n_valid=n_valid)

    # ----------------------------------------------------------------------------------------
    def _entry(self, p0: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Arc length [m] from the base to the tissue boundary along each ray (inf: missed)."""
        inside = np.atleast_1d(point_in_polygon(p0, self.boundary))
        a = self.boundary
        e = np.roll(a, -1, axis=0) - a
        ap = a[None, :, :] - p0[:, None, :]  # (n, k, 2)
        denom = q[:, None, 0] * e[None, :, 1] - q[:, None, 1] * e[None, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ap[..., 0] * e[None, :, 1] - ap[..., 1] * e[None, :, 0]) / denom
            u = (ap[..., 0] * q[:, None, 1] - ap[..., 1] * q[:, None, 0]) / denom
        ok = (np.abs(denom) > 1e-300) & (u >= -1e-12) & (u <= 1.0 + 1e-12) & (t >= 0.0)
        t = np.where(ok, t, np.inf)
        s_entry = t.min(axis=1)
        s_entry[inside] = 0.0
        return s_entry

    def _chunk(
        self,
        p0: np.ndarray,
        q: np.ndarray,
        theta: np.ndarray,
        s_entry: np.ndarray,
        sign: int,
        depth: float,
        k_max: int,
        points: np.ndarray,
        s_out: np.ndarray,
        status: np.ndarray,
        n_valid: np.ndarray,
        flips: np.ndarray,
    ) -> None:
        n = p0.shape[0]
        c = self.cut_step
        missed = ~np.isfinite(s_entry)
        s_e = np.where(missed, depth, np.minimum(s_entry, depth))
        entry = p0 + s_e[:, None] * q
        j = np.arange(1, k_max + 1, dtype=np.float64)
        # chord lengths: full cut steps, the last one truncated so the tip sits at s = depth
        lengths = np.clip(depth - s_e[:, None] - (j[None, :] - 1.0) * c, 0.0, c)
        if flips.size == 0:
            phi = theta[:, None] + sign * self.deflection_angle * j[None, :]
        else:
            # chord j turns to the bevel side current where it starts, s_e + (j - 1) c
            s_start = s_e[:, None] + (j[None, :] - 1.0) * c
            n_flips = np.searchsorted(flips, s_start, side="right")
            turns = np.cumsum(np.where(n_flips % 2 == 0, sign, -sign), axis=1)
            phi = theta[:, None] + self.deflection_angle * turns.astype(np.float64)
        chords = lengths[..., None] * np.stack([np.sin(phi), np.cos(phi)], axis=-1)
        verts = entry[:, None, :] + np.cumsum(chords, axis=1)
        points[:, 0] = p0
        points[:, 1] = entry
        points[:, 2:] = verts
        s_out[:, 0] = 0.0
        s_out[:, 1] = s_e
        s_out[:, 2:] = s_e[:, None] + np.cumsum(lengths, axis=1)
        status[:] = np.where(missed, _MISSED, _COMPLETED)
        n_valid[:] = 2 + np.count_nonzero(lengths > 0.0, axis=1)
        if k_max == 0:
            return
        # first crossing of each chord with a boundary or rigid edge (t > 0 along the chord)
        start = points[:, 1:-1]  # (n, k, 2)
        d = chords
        ea, eb = self._edge_a, self._edge_b
        ee = eb - ea
        ap = ea[None, None, :, :] - start[:, :, None, :]  # (n, k, e, 2)
        denom = d[:, :, None, 0] * ee[None, None, :, 1] - d[:, :, None, 1] * ee[None, None, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ap[..., 0] * ee[None, None, :, 1] - ap[..., 1] * ee[None, None, :, 0]) / denom
            u = (ap[..., 0] * d[:, :, None, 1] - ap[..., 1] * d[:, :, None, 0]) / denom
        hit = (
            (np.abs(denom) > 0.0) & (t > 1e-9) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)
        )
        hit &= (lengths > 0.0)[:, :, None]
        hit &= ~missed[:, None, None]
        t = np.where(hit, t, np.inf)
        t_min_e = t.min(axis=2)  # (n, k)
        first_edge = t.argmin(axis=2)
        has = np.isfinite(t_min_e)
        # the first chord also stops at once if it starts inside a rigid region
        if self.rigid_polygons:
            probe = entry + 1e-9 * (d[:, 0] / np.maximum(lengths[:, :1], 1e-300))
            in_rigid = np.zeros(n, dtype=bool)
            for poly in self.rigid_polygons:
                in_rigid |= np.atleast_1d(point_in_polygon(probe, poly, tol=0.0))
            in_rigid &= ~missed & (lengths[:, 0] > 0.0)
        else:
            in_rigid = np.zeros(n, dtype=bool)
        any_hit = has.any(axis=1)
        rows = np.flatnonzero(any_hit | in_rigid)
        for i in rows:
            if in_rigid[i]:
                kseg, tt, code = 0, 0.0, _HIT_RIGID
            else:
                kseg = int(np.argmax(has[i]))
                tt = float(t_min_e[i, kseg])
                code = int(self._edge_kind[first_edge[i, kseg]])
            stop = points[i, 1 + kseg] + tt * d[i, kseg]
            s_stop = s_out[i, 1 + kseg] + tt * lengths[i, kseg]
            points[i, 2 + kseg:] = stop
            s_out[i, 2 + kseg:] = s_stop
            n_valid[i] = 2 + kseg + (1 if tt > 0.0 else 0)
            status[i] = code
        # padding beyond the valid points repeats the last valid point
        last = n_valid - 1
        idx = np.arange(points.shape[1])[None, :]
        pad = idx > last[:, None]
        if np.any(pad):
            rows_i = np.arange(n)
            points[pad] = np.repeat(points[rows_i, last], pad.sum(axis=1), axis=0)
            s_out[pad] = np.repeat(s_out[rows_i, last], pad.sum(axis=1))


# --------------------------------------------------------------------------------------------
# numba kernel (the plain-numpy twin is KinematicSimulator._chunk)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _march_kernel(
    p0: np.ndarray,
    theta: np.ndarray,
    sign: float,
    theta_d: float,
    cut: float,
    depth: float,
    boundary: np.ndarray,
    edge_a: np.ndarray,
    edge_b: np.ndarray,
    edge_kind: np.ndarray,
    rigid_start: np.ndarray,
    k_max: int,
    points: np.ndarray,
    s_out: np.ndarray,
    status: np.ndarray,
    n_valid: np.ndarray,
    s_entry: np.ndarray,
    flips: np.ndarray,
) -> None:
    """Entry and cut-step march of each insertion; same arithmetic as the numpy twin.

    ``flips`` (sorted insertion depths [m], may be empty): chord ``j`` turns toward the bevel
    side current at its start depth ``s_entry + (j - 1) cut``.
    """
    n = p0.shape[0]
    ne = edge_a.shape[0]
    nf = flips.shape[0]
    for i in range(n):
        py = p0[i, 0]
        pz = p0[i, 1]
        qy = math.sin(theta[i])
        qz = math.cos(theta[i])
        se = s_entry[i]
        missed = not math.isfinite(se)
        if missed:
            se = depth
        elif se > depth:
            se = depth
        ey = py + se * qy
        ez = pz + se * qz
        points[i, 0, 0] = py
        points[i, 0, 1] = pz
        points[i, 1, 0] = ey
        points[i, 1, 1] = ez
        s_out[i, 0] = 0.0
        s_out[i, 1] = se
        status[i] = _MISSED if missed else _COMPLETED
        cy = ey
        cz = ez
        sc = se
        nv = 2
        stopped = False
        fi = 0
        turns = 0.0
        for j in range(1, k_max + 1):
            length = depth - se - (j - 1.0) * cut
            if length > cut:
                length = cut
            if length < 0.0:
                length = 0.0
            if missed or stopped or length <= 0.0:
                points[i, 1 + j, 0] = cy
                points[i, 1 + j, 1] = cz
                s_out[i, 1 + j] = sc
                continue
            if nf == 0:
                phi = theta[i] + sign * theta_d * j
            else:
                s_start = se + (j - 1.0) * cut
                while fi < nf and flips[fi] <= s_start:
                    fi += 1
                turns += sign if fi % 2 == 0 else -sign
                phi = theta[i] + theta_d * turns
            dy = length * math.sin(phi)
            dz = length * math.cos(phi)
            if j == 1 and rigid_start.shape[0] > 1:
                # a first chord starting inside a rigid region stops at once
                inv = 1e-9 / length
                ty = cy + dy * inv
                tz = cz + dz * inv
                for r in range(rigid_start.shape[0] - 1):
                    crossings = 0
                    for k in range(rigid_start[r], rigid_start[r + 1]):
                        az = edge_a[k, 1]
                        bz = edge_b[k, 1]
                        if (az > tz) != (bz > tz):
                            ey = edge_b[k, 0] - edge_a[k, 0]
                            yc = edge_a[k, 0] + (tz - az) * ey / (bz - az)
                            if ty < yc:
                                crossings += 1
                    if crossings % 2 == 1:
                        stopped = True
                if stopped:
                    status[i] = _HIT_RIGID
                    points[i, 1 + j, 0] = cy
                    points[i, 1 + j, 1] = cz
                    s_out[i, 1 + j] = sc
                    continue
            t_best = np.inf
            k_best = -1
            for k in range(ne):
                ay = edge_a[k, 0]
                az = edge_a[k, 1]
                ry = edge_b[k, 0] - ay
                rz = edge_b[k, 1] - az
                den = dy * rz - dz * ry
                if den == 0.0:
                    continue
                apy = ay - cy
                apz = az - cz
                t = (apy * rz - apz * ry) / den
                u = (apy * dz - apz * dy) / den
                if t > 1e-9 and t <= 1.0 and u >= 0.0 and u <= 1.0 and t < t_best:
                    t_best = t
                    k_best = k
            if k_best >= 0:
                cy = cy + t_best * dy
                cz = cz + t_best * dz
                sc = sc + t_best * length
                status[i] = edge_kind[k_best]
                stopped = True
            else:
                cy = cy + dy
                cz = cz + dz
                sc = sc + length
            points[i, 1 + j, 0] = cy
            points[i, 1 + j, 1] = cz
            s_out[i, 1 + j] = sc
            nv += 1
        n_valid[i] = nv


@njit(cache=True, parallel=True)
def _march_parallel(p0, theta, sign, theta_d, cut, depth, boundary, edge_a, edge_b, edge_kind,
                    rigid_start, k_max, points, s_out, status, n_valid, s_entry, flips,
                    threads):
    """:func:`_march_kernel` on ``threads`` contiguous parts of the batch (rows independent)."""
    n = p0.shape[0]
    for w in prange(threads):
        lo = w * n // threads
        hi = (w + 1) * n // threads
        _march_kernel(p0[lo:hi], theta[lo:hi], sign, theta_d, cut, depth, boundary, edge_a,
                      edge_b, edge_kind, rigid_start, k_max, points[lo:hi], s_out[lo:hi],
                      status[lo:hi], n_valid[lo:hi], s_entry[lo:hi], flips)


@njit(cache=True)
def _entry_kernel(
    p0: np.ndarray, theta: np.ndarray, boundary: np.ndarray, tol: float
) -> np.ndarray:
    """Arc length from each base to the boundary along its ray (0 inside, inf missed)."""
    n = p0.shape[0]
    nb = boundary.shape[0]
    out = np.empty(n)
    for i in range(n):
        py = p0[i, 0]
        pz = p0[i, 1]
        qy = math.sin(theta[i])
        qz = math.cos(theta[i])
        crossings = 0
        dmin = np.inf
        best = np.inf
        for k in range(nb):
            ay = boundary[k, 0]
            az = boundary[k, 1]
            by = boundary[(k + 1) % nb, 0]
            bz = boundary[(k + 1) % nb, 1]
            ey = by - ay
            ez = bz - az
            if (az > pz) != (bz > pz):
                if py < ay + (pz - az) * ey / ez:
                    crossings += 1
            ee = ey * ey + ez * ez
            f = ((py - ay) * ey + (pz - az) * ez) / ee if ee > 0.0 else 0.0
            f = min(max(f, 0.0), 1.0)
            dd = math.hypot(py - ay - f * ey, pz - az - f * ez)
            dmin = min(dmin, dd)
            den = qy * ez - qz * ey
            if abs(den) > 1e-300:
                apy = ay - py
                apz = az - pz
                t = (apy * ez - apz * ey) / den
                u = (apy * qz - apz * qy) / den
                if u >= -1e-12 and u <= 1.0 + 1e-12 and t >= 0.0 and t < best:
                    best = t
        out[i] = 0.0 if (crossings % 2 == 1 or dmin <= tol) else best
    return out


@njit(cache=True)
def path_kernel(
    y0: float, theta: float, z0: float, sign: float, theta_d: float, cut: float, depth: float,
    boundary: np.ndarray, edge_a: np.ndarray, edge_b: np.ndarray, edge_kind: np.ndarray,
    rigid_start: np.ndarray, tol: float, flips: np.ndarray, max_bytes: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """One insertion: :func:`_entry_kernel`, :func:`_march_kernel`, zero-length steps dropped.

    Returns ``(path, s, status code)``; code ``-1``, nothing allocated and ``s`` the number
    of points needed when the march would exceed ``max_bytes`` (the batch's limit).
    """
    p0 = np.empty((1, 2))
    p0[0, 0] = y0
    p0[0, 1] = z0
    th = np.empty(1)
    th[0] = theta
    s_entry = _entry_kernel(p0, th, boundary, tol)
    need = _points_needed(depth, s_entry[0], cut)
    if need * 3.0 * 8.0 > max_bytes:
        out = np.empty(1)
        out[0] = need
        return np.empty((0, 2)), out, -1
    m = int(need)
    points = np.empty((1, m, 2))
    s_all = np.empty((1, m))
    status = np.zeros(1, dtype=np.int64)
    n_valid = np.empty(1, dtype=np.int64)
    _march_kernel(p0, th, sign, theta_d, cut, depth, boundary, edge_a, edge_b, edge_kind,
                  rigid_start, m - 2, points, s_all, status, n_valid, s_entry, flips)
    j = 0
    for k in range(n_valid[0]):  # keep the first point of each run of equal arc lengths
        if k == 0 or s_all[0, k] - s_all[0, k - 1] > 0.0:
            s_all[0, j] = s_all[0, k]
            points[0, j] = points[0, k]
            j += 1
    return points[0, :j].copy(), s_all[0, :j].copy(), status[0]


@njit(cache=True)
def _points_needed(depth: float, s_entry: float, cut: float) -> float:
    """Points of a march to ``depth`` [m] entering at ``s_entry`` [m] (inf: never enters).

    The base, the entry and one per chord of ``cut`` [m]; a float, so that a depth near the
    largest float is counted (inf) and refused rather than overflowing an integer.
    """
    chords = 0.0
    if math.isfinite(s_entry):
        chords = np.ceil(max(depth - s_entry, 0.0) / cut)
    return chords + 2.0
