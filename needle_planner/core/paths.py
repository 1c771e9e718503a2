"""The simulator contract: the types every simulator returns and every planner consumes.

This is the bottom of the core's import graph (it imports only :mod:`.errors` and
:mod:`.geometry`): the plan type ``X = (y0, theta, bevel, d)`` used by the core, the CLI and
the nodes; the one insertion-status enum with its integer codes (the compiled insertion kernel
reports codes, everything else the enum); the results of a simulation (:class:`InsertionResult`
with its :class:`InsertionFrame` snapshots, and the bare material path
:class:`SimulatedPath`); and the protocol a simulator implements.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.geometry import bevel_sign

#: the two bevel sides: ``left`` curves toward increasing angle, ``right`` toward decreasing
BEVELS: tuple[str, str] = ("left", "right")


def frames_to(advance: float, s_entry: float, depth: float) -> int:
    """Frames of an insertion from the entry depth ``s_entry`` to ``depth`` [m], ``advance`` each.

    The last one may be shorter (a remainder below 1e-9 of a frame is dropped). The one rule
    of the interpreted loop, the compiled kernel (``insertion_fast.frames_to``, this function
    compiled) and the kinematic model's frames.
    """
    return max(int(math.ceil((depth - s_entry) / advance - 1e-9)), 0)


#: cut intervals (insertion depth between successive cuts) averaged to place the tip of a
#: run between its last cut and the next (:func:`continuous_cut_path`)
CUT_INTERVAL_WINDOW = 4


def continuous_cut_path(path: np.ndarray, s: np.ndarray, entry_index: int,
                        depth: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The material path of the continuous cut that a run's discrete cuts approximate.

    The tissue simulation cuts in steps: at the insertion depth ``s_k`` where the tip force
    reaches the cut threshold the channel grows by one cut step, from ``X_{k-1}`` to
    ``X_k``. Just before that event the channel ends at ``X_{k-1}`` with the tip pushing at
    the threshold: the state of a continuously cut channel at depth ``s_k``. Just after it,
    the channel end leads that state by one cut step, until the next event. So the channel
    end, as a function of depth, is a staircase whose treads lead the continuous cut by
    between zero and one cut step, a sawtooth whose phase at a given depth changes
    erratically from one discretization to the next (``docs/needle_model.md``, "The tip of
    the continuous cut"). The continuous cut passes ``X_{k-1}`` at depth ``s_k``.

    Only the material path is the continuous cut's. The world shape stays the simulation's:
    its tip (``InsertionResult.tip_world``) is the channel end's place in the deformed tissue,
    which the needle pushes; at each cut the tissue springs back, and that place moves by up
    to about half a cut step, with the material interpolation mapped to the world or not
    (measured on the unit-test scene).

    Parameters
    ----------
    path, s : numpy.ndarray
        ``(k, 2)`` material path [m] (base, entry ``path[entry_index]``, then one vertex per
        cut, or the point where a stopped run stopped) and ``(k,)`` the insertion depth [m]
        at which each was reached.
    entry_index : int
        Index of the entry point (``-1``: the needle never entered).
    depth : float or None
        Insertion depth [m] a completed run ended at (``>= s[-1]``); None for a run that
        stopped: its last point (where it stopped) is kept, at its own depth.

    Returns
    -------
    tuple of numpy.ndarray
        ``(path, s)``: the cut vertices each paired with the depth of the *next* cut (the
        entry and the base keep theirs). A completed run ends at ``depth`` with the tip the
        fraction ``(depth - s_n) / Δ`` (clipped to ``[0, 1]``) of the way from ``X_{n-1}``
        to the last vertex ``X_n``, ``Δ`` the mean of the last :data:`CUT_INTERVAL_WINDOW`
        cut intervals (the next event's depth is not known yet). With fewer than two cuts,
        the input unchanged.
    """
    path = np.asarray(path, dtype=float)
    s = np.asarray(s, dtype=float)
    n = path.shape[0] - 1
    if entry_index < 0 or n - entry_index < 2:
        return path, s
    paired = np.concatenate([s[: entry_index + 1], s[entry_index + 2:]])
    if depth is None:
        return path, np.append(paired, s[n])
    k = min(CUT_INTERVAL_WINDOW, n - entry_index - 1)
    interval = (s[n] - s[n - k]) / k
    t = min(max((float(depth) - s[n]) / interval, 0.0), 1.0) if interval > 0.0 else 1.0
    if t > 0.0:
        tip = path[n - 1] + t * (path[n] - path[n - 1])
        return np.vstack([path[:n], tip]), np.append(paired, float(depth))
    return path[:n].copy(), paired


class InsertionStatus(str, enum.Enum):
    """Why an insertion ended (a ``str`` enum: compares equal to its value).

    Each member has an integer :attr:`code` (its position in this table), the number the
    compiled insertion kernel returns; :meth:`from_code` maps it back.
    """

    COMPLETED = "completed"  # reached the requested depth
    HIT_RIGID = "hit_rigid"  # the tip reached a rigid region (bone), which it cannot cut
    HIT_FIXED_BOUNDARY = "hit_fixed_boundary"  # the tip reached a fixed boundary edge
    LEFT_TISSUE = "left_tissue"  # the tip left the tissue through a free boundary edge
    DIVERGED = "diverged"  # non-finite force, inverted element or runaway displacement
    MISSED_TISSUE = "missed_tissue"  # the straight needle never meets the tissue

    def __str__(self) -> str:
        return self.value

    @property
    def code(self) -> int:
        """Integer code of this status (``0`` = completed)."""
        return _STATUS_ORDER.index(self)

    @classmethod
    def from_code(cls, code: int) -> "InsertionStatus":
        """The status of an integer code (``ValueError`` for an unknown code)."""
        if not 0 <= int(code) < len(_STATUS_ORDER):
            raise ValueError(f"unknown insertion status code {code}")
        return _STATUS_ORDER[int(code)]


_STATUS_ORDER: tuple[InsertionStatus, ...] = tuple(InsertionStatus)

#: one line per status, for messages
STATUS_MESSAGES: dict[InsertionStatus, str] = {
    InsertionStatus.COMPLETED: "inserted to the requested depth",
    InsertionStatus.MISSED_TISSUE: "the needle does not meet the tissue within the depth",
    InsertionStatus.HIT_RIGID: "the tip reached a rigid region, which the needle cannot cut",
    InsertionStatus.HIT_FIXED_BOUNDARY: "the tip reached a fixed boundary edge",
    InsertionStatus.LEFT_TISSUE: "the tip left the tissue through a free boundary edge",
    InsertionStatus.DIVERGED: "the simulation diverged",
}

#: why a simulation diverged, by the integer reason the insertion reports
DIVERGED_REASONS: dict[int, str] = {
    1: "non-finite needle force",
    2: "an element would invert (tissue pushed too far without cutting)",
    3: "runaway displacement",
    4: "too many cuts in one frame (the tissue cannot be cut at this step)",
    5: "the tip cannot carry a force there",
}


def finite_number(value: Any) -> bool:
    """Whether ``value`` is a finite real number: an int or float (numpy's too), not a bool.

    Not a string that ``float()`` would read, either: a request's ``d_max = '0'`` passed a
    ``float()`` test and then failed on ``'0' <= 0.0`` with a ``TypeError`` (hypothesis,
    session 16).
    """
    try:
        return isinstance(value, (int, float, np.floating, np.integer)) and (
            not isinstance(value, bool)) and math.isfinite(float(value))
    except OverflowError:  # an int beyond the float range
        return False


@dataclass(frozen=True)
class InsertionPlan:
    """A plan ``X = (y0, theta, b, d)`` — the one plan type of the core, CLI and nodes.

    Attributes
    ----------
    y0 : float
        Insertion location [m] on the line ``z = z0``.
    theta : float
        Insertion angle [rad] from +z toward +y.
    bevel : str
        ``"left"`` (180°, curves toward increasing angle) or ``"right"`` (0°): the bevel the
        insertion starts with.
    depth : float
        Insertion distance ``d`` [m]: needle length pushed past the base point ``p0``
        (also readable as :attr:`d`, the paper's name).
    flip_depths : tuple of float
        Insertion depths [m] at which the bevel is rotated by 180°, strictly increasing and
        inside ``(0, d)``; empty (the default) for the paper's fixed-bevel plan. Between
        ``flip_depths[i-1]`` and ``flip_depths[i]`` the bevel is the starting one flipped
        ``i`` times (:meth:`bevel_at`, :meth:`bevel_segments`).
    """

    y0: float
    theta: float
    bevel: str
    depth: float
    flip_depths: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.flip_depths, tuple):
            try:
                object.__setattr__(self, "flip_depths", tuple(self.flip_depths))
            except TypeError:  # not iterable: validate() names it
                pass

    @property
    def d(self) -> float:
        """The insertion distance ``d`` [m] (= :attr:`depth`)."""
        return self.depth

    @property
    def flips(self) -> int:
        """Number of bevel rotations of the plan."""
        return len(self.flip_depths)

    def bevel_at(self, s: float) -> str:
        """The bevel side while the needle is pushed from depth ``s`` [m] on.

        A flip at depth ``f`` acts on the insertion beyond ``f`` (``s >= f``).
        """
        flips = sum(1 for f in self.flip_depths if f <= s)
        return self.bevel if flips % 2 == 0 else _OTHER_BEVEL[self.bevel]

    def bevel_segments(self) -> tuple[tuple[float, float, str], ...]:
        """``(start, end, bevel)`` depth intervals [m] of constant bevel, from 0 to ``d``."""
        cuts = (0.0, *map(float, self.flip_depths), float(self.depth))
        side, out = self.bevel, []
        for start, end in zip(cuts[:-1], cuts[1:], strict=True):
            out.append((start, end, side))
            side = _OTHER_BEVEL[side]
        return tuple(out)

    def validate(self, key_path: str = "plan") -> None:
        """Raise :class:`InvalidRequestError` naming the bad field."""
        for name in ("y0", "theta", "depth"):
            value = getattr(self, name)
            if not finite_number(value):
                raise InvalidRequestError(f"{key_path}.{name}", value, "must be a finite number")
        bevel_sign(self.bevel)
        if self.depth < 0:
            raise InvalidRequestError(f"{key_path}.depth", self.depth, "must be >= 0")
        flips = self.flip_depths
        if not isinstance(flips, tuple):
            raise InvalidRequestError(f"{key_path}.flip_depths", flips,
                                      "must be a sequence of depths [m]")
        for i, value in enumerate(flips):
            if not finite_number(value):
                raise InvalidRequestError(f"{key_path}.flip_depths[{i}]", value,
                                          "must be a finite number")
        flip_array(flips, self.depth, f"{key_path}.flip_depths")


_OTHER_BEVEL: dict[str, str] = {"left": "right", "right": "left"}


def flip_array(flip_depths: Any, depth: float, name: str = "flip_depths") -> np.ndarray:
    """``flip_depths`` [m] as a float array, refused by name unless valid for ``depth`` [m].

    Valid: finite, strictly increasing and inside ``(0, depth)`` (the one rule, also of
    :meth:`InsertionPlan.validate`); ``()`` or None gives an empty array.
    """
    if flip_depths is None or (isinstance(flip_depths, tuple) and not flip_depths):
        return np.zeros(0)  # (the planner's searches ask this thousands of times)
    try:
        if np.iscomplexobj(flip_depths):
            raise TypeError("complex")
        arr = np.asarray(flip_depths, dtype=np.float64)
    except (OverflowError, TypeError, ValueError):
        raise InvalidRequestError(name, flip_depths, "must be a sequence of depths [m]") from None
    if arr.size == 0:
        return np.zeros(0)
    if arr.ndim != 1:
        raise InvalidRequestError(name, flip_depths, "must be a 1-D sequence of depths [m]")
    for i, value in enumerate(arr):
        if not math.isfinite(value):
            raise InvalidRequestError(f"{name}[{i}]", value, "must be a finite number")
        if not 0.0 < value < depth:
            raise InvalidRequestError(f"{name}[{i}]", value,
                                      f"must be inside (0, d) = (0, {depth:g}) m")
        if i and not value > arr[i - 1]:
            raise InvalidRequestError(f"{name}[{i}]", value,
                                      "must be greater than the flip before it "
                                      "(strictly increasing)")
    return np.ascontiguousarray(arr)


@dataclass(frozen=True, eq=False)
class InsertionFrame:
    """Snapshot of the insertion at the end of one frame."""

    index: int  # frame number (0 = the frame the needle first touches the tissue)
    time: float  # simulated time since the start of the insertion [s]
    depth: float  # needle length past p0 [m]
    displacement: np.ndarray  # (2N,) FE-node displacement u [m] (corner nodes first, N = n CST)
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
    path: np.ndarray  # (k, 2) material-frame path [m]: base, entry, cut points, tip
    # (k,) insertion depth [m] at which the tip reached each point (the continuous cut's,
    # paths.continuous_cut_path)
    s: np.ndarray
    entry_index: int  # index of the tissue entry point in path (-1: never entered)
    tip_material: np.ndarray  # (2,) final tip, material frame [m]
    tip_world: np.ndarray  # (2,) final tip, world frame [m]
    needle_world: np.ndarray  # (k, 2) final needle shape, world frame [m]
    displacement: np.ndarray  # (2N,) final FE-node displacement [m] (corners first; N = n CST)
    max_displacement: float  # largest nodal displacement at the checked frame ends [m]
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


@dataclass(frozen=True)
class SimulatedPath:
    """Material-frame path of one simulated insertion (what every simulator returns).

    Attributes
    ----------
    path : ndarray
        ``(k, 2)`` points ``[y, z]`` [m] from the base ``p0 = (y0, z0)`` (s = 0) through the tissue
        entry point to the tip at ``s = depth`` (or where the insertion stopped).
    s : ndarray
        ``(k,)`` arc length from the base [m], increasing.
    status : str
        An :class:`InsertionStatus` value.
    message : str
        Human-readable detail.
    """

    path: np.ndarray
    s: np.ndarray
    status: str
    message: str = ""


class PathSimulator(Protocol):
    """Anything that simulates an insertion and returns its material path.

    The path up to arc length ``s`` must not depend on inserting further; a stopped insertion
    returns a shorter path. Both :class:`~needle_planner.core.kinematic.KinematicSimulator` and
    :class:`~needle_planner.core.insertion.NeedleSimulator` implement it.
    """

    def simulate_path(self, y0: float, theta: float, bevel: str, depth: float) -> Any:
        """Simulate ``(y0, theta, bevel)`` to ``depth`` [m]; ``.path``, ``.s``, ``.status``.

        A simulator that models bevel rotation also takes ``flip_depths=`` (the
        :attr:`InsertionPlan.flip_depths` of the plan; both of the core's simulators do) and
        refuses a flip list it cannot honour with :class:`InvalidRequestError`.
        """
        ...
