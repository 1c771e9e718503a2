"""The stick-slip friction rule for the needle's shaft nodes (paper §III-E), defined once.

A shaft node is either STUCK (static friction: it moves with the needle, keeping its arc-length
distance from the tip) or SLIPPING (dynamic friction: a dissipative force along the needle
tangent). Transitions:

- STUCK → SLIPPING when the tangential force needed to hold the node exceeds ``slip_force``
  (``f_s-max`` [N]) — checked within a frame's force solve (:func:`slips`) and once more at its
  end;
- SLIPPING → STUCK within the frame's solve when the needle's slip over the tissue at the
  node would reverse under the kinetic force (:func:`slip_reverses`: the tissue would overtake
  the needle), and at the end of a frame when the slip speed falls below
  ``stick_velocity_tolerance * insertion_speed`` (:func:`sticks`).

The dynamic friction force is rate-independent (Coulomb-type, the paper's "dissipative force
applied along the needle tangent in the direction of needle insertion"): a slipping node
carries a force of fixed magnitude ``f_k`` [N] along the tangent, opposing the needle's slip
over the tissue, treated implicitly in the frame's force system (a node whose slip would reverse
under it sticks instead). The magnitude comes from the scene's existing keys,
``f_k = kinetic_friction * insertion_speed`` (:func:`kinetic_force`): the scene's viscous
coefficient [N s/m] times its insertion speed, i.e. the force the viscous law gave a node
slipping at the full insertion speed (0.05 N for the shipped scenes, equal to their
``slip_force``). At fixed ``f_k`` a quasi-static insertion depends neither on the time step nor
on the speed (see ``docs/needle_model.md``).

Shaft nodes are placed by :func:`shaft_node_due` on a fixed lattice of material arc length.
Every function is a compiled scalar rule (``numba.njit``, callable from Python too);
:func:`update_friction_states` applies :func:`next_slipping` over arrays.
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
def kinetic_force(kinetic_friction: float, insertion_speed: float) -> float:
    """Magnitude ``f_k`` [N] of the dynamic friction force on a slipping node.

    ``kinetic_friction`` [N s/m] times ``insertion_speed`` [m/s]: the force the scene's
    coefficient gives a node slipping at the insertion speed, held constant while it slips
    (rate-independent; see the module docstring).
    """
    return kinetic_friction * insertion_speed


@numba.njit(cache=True)
def slip_reverses(slip: float) -> bool:
    """A slipping node whose needle-minus-tissue tangential motion [m] would be negative.

    The kinetic force opposes the slip, so it cannot make the tissue overtake the needle: a
    node whose slip over the frame would reverse under it sticks instead.
    """
    return slip < 0.0


#: a shaft node carries friction once the channel end is this many node spacings past it
#: (the node stands for the shaft within half a spacing of it; see :func:`shaft_node_due`)
SHAFT_NODE_LEAD = 0.5


@numba.njit(cache=True)
def shaft_node_due(node_arc: float, channel_end_arc: float, spacing: float) -> bool:
    """The shaft-node rule: whether the node at ``node_arc`` [m] now carries friction.

    Shaft nodes are the channel's material points at arc lengths ``k * spacing`` [m] from the
    entry (``k = 0, 1, ...``; the caller passes the next one, ``inf`` without friction). The
    node at ``k * spacing`` stands for the shaft within ``spacing / 2`` of it and carries
    friction from the cut that brings the channel end (``channel_end_arc`` [m] from the entry)
    to ``(k + SHAFT_NODE_LEAD) * spacing`` or beyond, i.e. once its stretch of the channel
    is cut.

    The nodes' places and number do not depend on the cut step: they are interpolated on the
    channel, not rounded to its cut points (rounded up to the first cut point ``spacing``
    past the last node, as before, the nodes were ``spacing + [0, c)`` apart, a first-order
    error in the cut step ``c`` worth 0.126 mm of the 0.167 mm change of the reference probe
    tip when ``c`` was halved, ``docs/convergence_terms.md``). The lead keeps every node at
    least ``spacing / 2`` behind the channel end (1 mm in the shipped scenes, beyond the
    0.6 mm contact radius), so the tip's contact and a node's stick never hold nearly the
    same point; a node made as soon as the tip passed it made the tip jitter with the time
    step (0.03-0.12 mm per halving).
    """
    return channel_end_arc >= node_arc + SHAFT_NODE_LEAD * spacing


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
