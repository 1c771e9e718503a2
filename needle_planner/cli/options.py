"""Checks of command-line options shared by the sub-commands, made before any work starts.

Every refusal is an :class:`~needle_planner.core.errors.InvalidRequestError` naming the option,
which :func:`needle_planner.cli.main.main` prints as one line with exit code 2.
"""

from __future__ import annotations

import math
import pathlib

from needle_planner.core.errors import InvalidRequestError
from needle_planner.core.paths import BEVELS, InsertionPlan
from needle_planner.core.planning import THETA_STABLE


def output_file(path: str | None, option: str, suffixes: tuple[str, ...]) -> pathlib.Path | None:
    """Check an output file option up front; the path, or None when the option is unset.

    The file must end in one of ``suffixes`` (case-insensitive), must not be an existing
    directory, and its directory must exist (no directory is ever created).
    """
    if path is None:
        return None
    p = pathlib.Path(path)
    if p.is_dir():
        raise InvalidRequestError(option, path, "is a directory; give a file name")
    if p.suffix.lower() not in suffixes:
        raise InvalidRequestError(option, path, f"must be a {' or '.join(suffixes)} file")
    parent = p.parent if str(p.parent) else pathlib.Path(".")
    if not parent.is_dir():
        raise InvalidRequestError(
            option, path, f"directory {str(parent)!r} does not exist (none is created)")
    return p


def insertion_angle(theta_rad: float, option: str = "--theta") -> float:
    """Check an insertion angle [rad] against the simulation's stability range (±45°)."""
    if not math.isfinite(theta_rad) or abs(theta_rad) > THETA_STABLE + 1e-12:
        raise InvalidRequestError(
            option, theta_rad,
            f"must be within ±{math.degrees(THETA_STABLE):.0f}° (the simulation's stability "
            "range, as for the planner) [rad unless --degrees]")
    return theta_rad


def finite_length(value: float, option: str, *, positive: bool = False) -> float:
    """Check a length option [m]: finite and ``>= 0`` (``> 0`` with ``positive``)."""
    ok = math.isfinite(value) and (value > 0.0 if positive else value >= 0.0)
    if not ok:
        raise InvalidRequestError(
            option, value, "must be a finite length " + ("> 0" if positive else ">= 0") + " [m]")
    return value


def angle_precision(value: float, option: str = "--theta-precision") -> float:
    """Check an angle precision option [rad]: finite and ``>= 0``."""
    if not (math.isfinite(value) and value >= 0.0):
        raise InvalidRequestError(option, value, "must be a finite angle >= 0 [rad]")
    return value


def checked_plan(plan: InsertionPlan, flip_option: str = "--flip-at") -> InsertionPlan:
    """``plan`` after the core's :meth:`InsertionPlan.validate`, flip errors named by option.

    A bad flip list (not strictly increasing, outside ``(0, d)``, NaN) is refused as
    ``<flip_option>[i]`` (the core's ``plan.flip_depths[i]``), with the core's reason.
    """
    try:
        plan.validate("plan")
    except InvalidRequestError as exc:
        prefix = "plan.flip_depths"
        if not exc.key_path.startswith(prefix):
            raise
        raise InvalidRequestError(flip_option + exc.key_path[len(prefix):], exc.value,
                                  exc.reason) from None
    return plan


def plan_dict(plan: InsertionPlan | None) -> dict[str, object] | None:
    """JSON-ready ``{y0, theta, bevel, d, flip_depths}`` of a plan (None stays None).

    ``bevel`` is the starting bevel; ``flip_depths`` [m] lists the bevel rotations (empty for
    a fixed-bevel plan), so every plan has the same keys.
    """
    if plan is None:
        return None
    return {"y0": plan.y0, "theta": plan.theta, "bevel": plan.bevel, "d": plan.depth,
            "flip_depths": [float(f) for f in plan.flip_depths]}


def insertion_plan(text: str, option: str = "--plan", *, degrees: bool = False) -> InsertionPlan:
    """``"Y0,THETA,BEVEL,D"`` as a checked :class:`InsertionPlan` (refused by option name).

    ``Y0`` and ``D`` in metres, ``THETA`` in radians (degrees with ``degrees``), within ±45°;
    ``BEVEL`` ``left`` or ``right``; ``D > 0``.
    """
    parts = [t.strip() for t in str(text).split(",")]
    if len(parts) != 4:
        raise InvalidRequestError(option, text, "must be Y0,THETA,BEVEL,D (4 values)")
    try:
        y0, theta, depth = float(parts[0]), float(parts[1]), float(parts[3])
    except ValueError:
        raise InvalidRequestError(option, text, "Y0, THETA and D must be numbers") from None
    if parts[2] not in BEVELS:
        raise InvalidRequestError(option, text, f"the bevel must be one of {BEVELS}")
    if not all(math.isfinite(v) for v in (y0, theta, depth)) or depth <= 0.0:
        raise InvalidRequestError(option, text, "needs finite numbers and a depth D > 0 [m]")
    theta = math.radians(theta) if degrees else theta
    insertion_angle(theta, option)
    return InsertionPlan(y0, theta, parts[2], depth)
