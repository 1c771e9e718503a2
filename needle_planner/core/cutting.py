"""The cutting rule at the bevel tip (paper §III-D).

Every frame the needle tip pushes the end of its cut channel along the needle axis ``q``. The
bevel makes the needle cut along ``r``, the tip direction turned by the deflection angle
``theta_d`` toward the bevel side. When the tip force resolved along ``r`` exceeds the cut force
``f_cut``, the channel end advances by ``cut_step`` along ``r`` in the world frame, which is
mapped to the material frame through the local deformation gradient ``F`` (``dX = F^-1 dx``).

In rigid tissue (``F = I``) with ``f_cut = 0`` every cut turns the channel by ``theta_d`` and adds
a chord of length ``cut_step``: the channel vertices lie on a circle of radius
``cut_step / (2 sin(theta_d / 2))``.
"""

from __future__ import annotations

import math

import numpy as np

from needle_planner.core.geometry import rotate_direction


def cut_direction(q_world: np.ndarray, bevel_sign: int, deflection_angle: float) -> np.ndarray:
    """World-frame cutting direction ``r``: ``q`` turned by ``theta_d`` toward the bevel.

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
    return rotate_direction(q_world, bevel_sign * deflection_angle)


def cut_threshold(cut_force: float, deflection_angle: float) -> float:
    """Axial tip force [N] whose component along ``r`` equals ``cut_force`` [N].

    The tip pushes along ``q``; its force resolved along ``r`` is ``f cos(theta_d)``, so the
    tissue is cut when the axial force exceeds ``cut_force / cos(theta_d)``.
    """
    return cut_force / math.cos(deflection_angle)


def material_cut_step(
    deformation_gradient: np.ndarray, r_world: np.ndarray, cut_step: float
) -> np.ndarray:
    """Material-frame advance ``dX = F^-1 (cut_step r)`` [m] of the channel end.

    Parameters
    ----------
    deformation_gradient : numpy.ndarray
        ``(2, 2)`` deformation gradient ``F = I + grad u`` of the element at the tip.
    r_world : numpy.ndarray
        Unit world-frame cutting direction.
    cut_step : float
        World-frame cut length ``d_cut`` [m].
    """
    (a, b), (c, d) = deformation_gradient
    det = a * d - b * c
    ry, rz = cut_step * float(r_world[0]), cut_step * float(r_world[1])
    return np.array([(d * ry - b * rz) / det, (a * rz - c * ry) / det])
