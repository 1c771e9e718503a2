"""The stick-slip friction rule for the needle's shaft nodes (paper §III-E), defined once.

A shaft node is either STUCK (static friction: it moves with the needle, keeping its arc-length
distance from the tip) or SLIPPING (dynamic friction: a dissipative force along the needle
tangent). Transitions:

- STUCK → SLIPPING when the tangential force needed to hold the node exceeds ``slip_force``
  (``f_s-max`` [N]) — checked within a frame's force solve (:func:`slips`) and once more at its
  end;
- SLIPPING → STUCK when the needle's speed relative to the tissue at the node falls below
  ``stick_velocity_tolerance * insertion_speed`` (:func:`sticks`), at the end of a frame.

The dynamic friction force is viscous: ``f = kinetic_friction * (v_needle - v_tissue)`` along the
tangent, ``kinetic_friction`` in [N s/m] per shaft node; with the tissue's tangential speed
``(u_t - u_t_prev) / h`` over a frame of ``h`` [s] it is the linear row of
:func:`kinetic_row`.

Shaft nodes are placed by :func:`is_new_shaft_node`. Every function is a compiled scalar
rule (``numba.njit``, callable from Python too); :func:`update_friction_states` applies
:func:`next_slipping` over arrays.
"""

from __future__ import annotations

import enum

import numba
import numpy as np


class FrictionState(enum.IntEnum):
    """Friction state of one shaft node."""

    STUCK = 0
    SLIPPING = 1


@numba.njit(cache=True)
def slips(holding_force: float, slip_force: float) -> bool:
    """A stuck node held by ``holding_force`` [N] slips (static limit ``slip_force`` [N])."""
    return abs(holding_force) > slip_force


@numba.njit(cache=True)
def sticks(relative_speed: float, stick_speed: float) -> bool:
    """A slipping node whose needle-minus-tissue speed [m/s] is below ``stick_speed`` sticks."""
    return abs(relative_speed) < stick_speed


@numba.njit(cache=True)
def next_slipping(slipping: bool, holding_force: float, relative_speed: float,
                  slip_force: float, stick_speed: float) -> bool:
    """The end-of-frame transition of one node: its new SLIPPING flag."""
    if slipping:
        return not sticks(relative_speed, stick_speed)
    return slips(holding_force, slip_force)


@numba.njit(cache=True)
def kinetic_force(kinetic_friction: float, relative_speed: float) -> float:
    """Dynamic friction force [N] on a slipping node for needle-minus-tissue speed [m/s]."""
    return kinetic_friction * relative_speed


@numba.njit(cache=True)
def kinetic_row(kinetic_friction: float, time_step: float, insertion_speed: float,
                previous_tangential: float, free_tangential: float) -> tuple[float, float]:
    """The viscous law as a linear row ``f + g * u_t(f) = rhs`` of a frame's force system.

    With ``u_t = free_tangential + (response to the needle forces)`` the node's tangential
    displacement [m] at the end of the frame and ``previous_tangential`` its value at the
    start, ``f = c (v - (u_t - previous) / h)`` reads ``f + g (u_t - free) = rhs`` with
    ``g = c / h`` [N/m] and ``rhs = c v + g (previous - free)`` [N].

    Returns
    -------
    tuple of float
        ``(g, rhs)``.
    """
    g = kinetic_friction / time_step
    return g, kinetic_friction * insertion_speed + g * (previous_tangential - free_tangential)


@numba.njit(cache=True)
def is_new_shaft_node(with_friction: bool, arc: float, last_shaft_arc: float,
                      spacing: float) -> bool:
    """The shaft-node rule: a channel point left behind by the tip carries friction.

    It does when the needle has friction at all and the point lies at least ``spacing`` [m]
    of material arc length beyond the last shaft node (``arc``/``last_shaft_arc`` [m] from the
    entry); otherwise it stays a plain path point.
    """
    return with_friction and arc - last_shaft_arc >= spacing


def update_friction_states(
    states: np.ndarray,
    holding_force: np.ndarray,
    relative_speed: np.ndarray,
    slip_force: float,
    stick_speed: float,
) -> np.ndarray:
    """Apply the end-of-frame stick-slip transitions (:func:`next_slipping`) to arrays.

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
    for i in range(states.shape[0]):
        slipping = next_slipping(bool(states[i] == FrictionState.SLIPPING),
                                 float(holding_force[i]), float(relative_speed[i]),
                                 float(slip_force), float(stick_speed))
        new[i] = FrictionState.SLIPPING if slipping else FrictionState.STUCK
    return new
