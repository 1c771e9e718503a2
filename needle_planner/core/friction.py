"""The stick-slip friction rule for the needle's shaft nodes (paper §III-E).

A shaft node is either STUCK (static friction: it moves with the needle, keeping its arc-length
distance from the tip) or SLIPPING (dynamic friction: a dissipative force along the needle
tangent). Transitions happen once per frame:

- STUCK → SLIPPING when the tangential force needed to hold the node exceeds ``slip_force``
  (``f_s-max`` [N]);
- SLIPPING → STUCK when the needle's speed relative to the tissue at the node falls below
  ``stick_velocity_tolerance * insertion_speed``.

The dynamic friction force is viscous: ``f = kinetic_friction * (v_needle - v_tissue)`` along the
tangent, ``kinetic_friction`` in [N s/m] per shaft node.
"""

from __future__ import annotations

import enum

import numpy as np


class FrictionState(enum.IntEnum):
    """Friction state of one shaft node."""

    STUCK = 0
    SLIPPING = 1


def kinetic_force(kinetic_friction: float, relative_speed: np.ndarray) -> np.ndarray:
    """Dynamic friction force [N] on slipping nodes for needle-minus-tissue speed [m/s]."""
    return kinetic_friction * np.asarray(relative_speed, dtype=float)


def update_friction_states(
    states: np.ndarray,
    holding_force: np.ndarray,
    relative_speed: np.ndarray,
    slip_force: float,
    stick_speed: float,
) -> np.ndarray:
    """Apply the stick-slip transitions once.

    Parameters
    ----------
    states : numpy.ndarray
        ``(k,)`` int array of :class:`FrictionState` values.
    holding_force : numpy.ndarray
        ``(k,)`` tangential force [N] on each node this frame (the force that held the stuck
        ones in place; the dynamic friction force on the slipping ones).
    relative_speed : numpy.ndarray
        ``(k,)`` needle speed minus tissue tangential speed at each node [m/s].
    slip_force : float
        ``f_s-max`` [N]: a stuck node whose holding force exceeds it slips.
    stick_speed : float
        [m/s]: a slipping node whose relative speed magnitude is below it sticks.

    Returns
    -------
    numpy.ndarray
        New states (a new array).
    """
    states = np.asarray(states)
    new = states.copy()
    stuck = states == FrictionState.STUCK
    new[stuck & (np.abs(holding_force) > slip_force)] = FrictionState.SLIPPING
    new[~stuck & (np.abs(relative_speed) < stick_speed)] = FrictionState.STUCK
    return new
