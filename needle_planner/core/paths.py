"""The simulator contract: the types every simulator returns and every planner consumes.

This is the bottom of the core's import graph (it imports only :mod:`.errors` and
:mod:`.geometry`): the plan type ``X = (y0, theta, bevel, d)`` used by the core, the CLI and
the nodes; the one insertion-status enum with its integer codes (the compiled insertion kernel
reports codes, everything else the enum); the material-frame path a simulation returns; and
the protocol a simulator implements.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.geometry import bevel_sign

#: the two bevel sides: ``left`` curves toward increasing angle, ``right`` toward decreasing
BEVELS: tuple[str, str] = ("left", "right")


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


def _finite_number(value: Any) -> bool:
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
        ``"left"`` (180°, curves toward increasing angle) or ``"right"`` (0°).
    depth : float
        Insertion distance ``d`` [m]: needle length pushed past the base point ``p0``
        (also readable as :attr:`d`, the paper's name).
    """

    y0: float
    theta: float
    bevel: str
    depth: float

    @property
    def d(self) -> float:
        """The insertion distance ``d`` [m] (= :attr:`depth`)."""
        return self.depth

    def validate(self, key_path: str = "plan") -> None:
        """Raise :class:`InvalidRequestError` naming the bad field."""
        for name in ("y0", "theta", "depth"):
            value = getattr(self, name)
            if not _finite_number(value):
                raise InvalidRequestError(f"{key_path}.{name}", value, "must be a finite number")
        bevel_sign(self.bevel)
        if self.depth < 0:
            raise InvalidRequestError(f"{key_path}.depth", self.depth, "must be >= 0")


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
        """Simulate ``(y0, theta, bevel)`` to ``depth`` [m]; ``.path``, ``.s``, ``.status``."""
        ...
