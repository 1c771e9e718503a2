"""Scenes of the uncertainty tests: a rectangle whose needle base lies inside the tissue.

With the base inside the tissue the kinematic path starts at the base (entry at arc length 0),
so an entry-angle error rotates the whole path rigidly about the base and an entry-location
error translates it: the tip-error distribution is known in closed form.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.stats import norm

from needle_planner.core.kinematic import KinematicSimulator
from needle_planner.core.scene import Scene, scene_from_dict

Z0 = 0.01  # base inside the tissue [m]
PLAN = (0.0, 0.1, "left", 0.06)  # y0 [m], theta [rad], bevel, depth [m]


def scene_dict(curvature: float = 10.0, uncertainty: Any = None, *, target: Any = None,
               obstacles: Any = None, eps_t: float = 1.0e-3, eps_o: float = 0.0) -> dict:
    """A 0.1 m square of soft tissue, base at z0 = 0.01 m inside it."""
    d: dict[str, Any] = {
        "name": "uncertainty_box",
        "tissue": {
            "boundary": [[-0.05, 0.0], [0.05, 0.0], [0.05, 0.1], [-0.05, 0.1]],
            "material": {"youngs_modulus": 50.0e3, "poisson_ratio": 0.45},
            "fixed_edges": [1, 2, 3],
        },
        "mesh": {"kind": "triangle", "max_element_area": 4.0e-5},
        "needle": {"curvature": curvature},
        "insertion": {"z0": Z0, "y_min": -0.01, "y_max": 0.01, "theta_min": -0.3,
                      "theta_max": 0.3, "d_max": 0.08},
        "tolerances": {"target": eps_t, "clearance": eps_o},
    }
    if target is not None:
        d["target"] = [float(target[0]), float(target[1])]
    if obstacles is not None:
        d["obstacles"] = obstacles
    if uncertainty is not None:
        d["uncertainty"] = uncertainty
    return d


def nominal_tip(curvature: float = 10.0) -> np.ndarray:
    """Tip [m] of :data:`PLAN` in the kinematic model of :func:`scene_dict`."""
    sim = KinematicSimulator.from_scene(scene_from_dict(scene_dict(curvature)))
    return np.asarray(sim.simulate_path(*PLAN).path[-1], dtype=float)


def box_scene(curvature: float = 10.0, uncertainty: Any = None, **kw: Any) -> Scene:
    """The scene with its target at the nominal tip (unless ``target`` is given)."""
    kw.setdefault("target", nominal_tip(curvature))
    return scene_from_dict(scene_dict(curvature, uncertainty, **kw))


def angle_noise_probability(radius: float, eps: float, sigma: float) -> float:
    """P(|tip - t| <= eps) for theta ~ N(theta*, sigma) and a path rotated rigidly about p0.

    The tip moves on the circle of radius ``r = |t - p0|``: ``|tip - t| = 2 r |sin(dtheta /
    2)|``, within ``eps`` iff ``|dtheta| <= a = 2 asin(eps / (2 r))``: ``P = 2 Phi(a / sigma) -
    1``.
    """
    a = 2.0 * math.asin(eps / (2.0 * radius))
    return float(2.0 * norm.cdf(a / sigma) - 1.0)


def location_noise_probability(eps: float, sigma: float) -> float:
    """P(|dy| <= eps) for y0 ~ N(y0*, sigma): the path translates by dy."""
    return float(2.0 * norm.cdf(eps / sigma) - 1.0)
