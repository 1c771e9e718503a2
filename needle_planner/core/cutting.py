"""The cutting rule at the bevel tip (paper §III-D), defined once for every insertion run.

Every frame the needle tip pushes the end of its cut channel along the needle axis ``q``. The
bevel makes the needle cut along ``r``, the tip direction turned by the deflection angle
``theta_d`` toward the bevel side. When the tip force resolved along ``r`` exceeds the cut force
``f_cut``, the channel end advances by ``cut_step`` along ``r`` in the world frame, which is
mapped to the material frame through the local deformation gradient ``F`` (``dX = F^-1 dx``).

In rigid tissue (``F = I``) with ``f_cut = 0`` every cut turns the channel by ``theta_d`` and adds
a chord of length ``cut_step``: the channel vertices lie on a circle of radius
``cut_step / (2 sin(theta_d / 2))``.

Bevel flips: a plan may rotate the bevel by 180° at given insertion depths. A cut turns toward
the bevel side current at the *tip's depth* when the cut starts, the insertion depth at which
the tip reached the channel end it cuts from (:func:`bevel_sign_at`); in rigid tissue that is
``s_entry + (j - 1) cut_step`` for the ``j``-th cut, the rule of the kinematic chain of arcs
(:mod:`.kinematic`).

The rule is a handful of compiled scalar functions (:func:`cut_threshold`,
:func:`cut_direction_yz`, :func:`material_cut_step_yz` and their composition
:func:`material_cut`), called by the compiled insertion kernel and, being ``numba.njit``
functions, from Python as well; :func:`cut_direction` and :func:`material_cut_step` are array
conveniences over the same functions.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def cut_threshold(cut_force: float, deflection_angle: float) -> float:
    """Axial tip force [N] whose component along ``r`` equals ``cut_force`` [N].

    The tip pushes along ``q``; its force resolved along ``r`` is ``f cos(theta_d)``, so the
    tissue is cut when the axial force exceeds ``cut_force / cos(theta_d)``.
    """
    return cut_force / math.cos(deflection_angle)


@numba.njit(cache=True)
def bevel_sign_at(start_sign: float, flip_depths: np.ndarray, depth: float) -> float:
    """Bevel sign (+1 left, -1 right) of a cut made with the tip at insertion ``depth`` [m].

    ``start_sign`` is the plan's starting bevel, ``flip_depths`` its sorted flip depths [m]
    (may be empty): a flip at ``f`` acts on the cuts from ``depth >= f`` on (the rule of
    :meth:`.paths.InsertionPlan.bevel_at`).
    """
    flips = 0
    for f in flip_depths:
        if f <= depth:
            flips += 1
        else:
            break
    return start_sign if flips % 2 == 0 else -start_sign


@numba.njit(cache=True)
def cut_direction_yz(qy: float, qz: float, bevel_sign: float,
                     deflection_angle: float) -> tuple[float, float]:
    """World-frame cutting direction ``r = (ry, rz)``: ``q`` turned by ``theta_d`` to the bevel.

    The rotation of :func:`.geometry.rotate_direction` by ``bevel_sign * deflection_angle``
    [rad] (+1 bevel-left turns toward increasing angle).
    """
    c = math.cos(bevel_sign * deflection_angle)
    s = math.sin(bevel_sign * deflection_angle)
    return c * qy + s * qz, c * qz - s * qy


@numba.njit(cache=True)
def material_cut_step_yz(F: np.ndarray, ry: float, rz: float,
                         cut_step: float) -> tuple[float, float]:
    """Material-frame advance ``dX = F^-1 (cut_step r)`` [m] of the channel end.

    ``F`` is the ``(2, 2)`` deformation gradient ``I + grad u`` at the tip, ``(ry, rz)`` the
    unit world-frame cutting direction, ``cut_step`` the world-frame cut length [m].
    """
    det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
    sy = cut_step * ry
    sz = cut_step * rz
    return (F[1, 1] * sy - F[0, 1] * sz) / det, (F[0, 0] * sz - F[1, 0] * sy) / det


@numba.njit(cache=True)
def material_cut(F: np.ndarray, tip_dir_y: float, tip_dir_z: float, bevel_sign: float,
                 deflection_angle: float, cut_step: float) -> tuple[float, float]:
    """One cut: the material advance ``dX`` [m] of a channel whose end points along ``d``.

    The tip direction in the world is ``q = F d / |F d|`` (``d`` the unit material direction
    of the tip segment); the cut goes ``cut_step`` along ``r`` (:func:`cut_direction_yz`),
    mapped back to the material frame (:func:`material_cut_step_yz`).
    """
    qy = F[0, 0] * tip_dir_y + F[0, 1] * tip_dir_z
    qz = F[1, 0] * tip_dir_y + F[1, 1] * tip_dir_z
    qn = math.sqrt(qy * qy + qz * qz)
    if qn > 0:
        qy /= qn
        qz /= qn
    ry, rz = cut_direction_yz(qy, qz, bevel_sign, deflection_angle)
    return material_cut_step_yz(F, ry, rz, cut_step)


def cut_direction(q_world: np.ndarray, bevel_sign: int, deflection_angle: float) -> np.ndarray:
    """World-frame cutting direction ``r`` as an array (see :func:`cut_direction_yz`).

    Parameters
    ----------
    q_world : numpy.ndarray
        Unit tip direction ``[y, z]`` in the world frame.
    bevel_sign : int
        +1 for a bevel-left needle (turns toward increasing angle), -1 for bevel-right.
    deflection_angle : float
        Deflection angle ``theta_d`` [rad] per cut step.

    Returns
    -------
    numpy.ndarray
        Unit vector ``r`` [y, z].
    """
    return np.array(cut_direction_yz(float(q_world[0]), float(q_world[1]), float(bevel_sign),
                                     float(deflection_angle)))


def material_cut_step(
    deformation_gradient: np.ndarray, r_world: np.ndarray, cut_step: float
) -> np.ndarray:
    """Material-frame advance ``dX = F^-1 (cut_step r)`` [m] as an array.

    Parameters
    ----------
    deformation_gradient : numpy.ndarray
        ``(2, 2)`` deformation gradient ``F = I + grad u`` of the element at the tip.
    r_world : numpy.ndarray
        Unit world-frame cutting direction.
    cut_step : float
        World-frame cut length ``d_cut`` [m].
    """
    F = np.ascontiguousarray(deformation_gradient, dtype=np.float64)
    return np.array(material_cut_step_yz(F, float(r_world[0]), float(r_world[1]),
                                         float(cut_step)))
