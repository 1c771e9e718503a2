"""The needle–tissue force system of one frame, condensed onto the needle's points.

Every needle force is a scalar along a known direction: axial at the tip (``q``), tangential on
the shaft nodes. With ``S_jk = d_j · C_jk d_k`` (``C_jk`` the 2×2 response of point j to a unit
force at point k over one frame) and ``uf`` the points' displacement with no needle force, the
rows are

- tip in contact: ``Σ_k S_0k f_k = push - d_0·uf_0`` (the tip carries the channel end to the
  needle tip); not in contact: ``f_0 = 0``;
- stuck shaft node: ``Σ_k S_jk f_k = target_j - d_j·uf_j`` (it moves with the needle);
- slipping shaft node: ``f_j = c (v - d_j·(u_j - u_prev_j) / h)`` (viscous dynamic friction).

Stuck nodes whose holding force exceeds ``slip_force`` slip within the frame (active-set
passes); a tip that would pull is released. When the tip force exceeds the cutting threshold,
the state at the threshold is found by linear interpolation in the push (the system is
linear in it for a fixed active set).

:func:`solve_frame_forces` is compiled with numba and applies the friction rules of
:mod:`.friction` (:func:`~.friction.slips`, :func:`~.friction.kinetic_row`);
:func:`solve_frame_forces_py` is the same function run by the interpreter (numba's
``py_func``, calling the same compiled rules; a test compares them).
"""

from __future__ import annotations

import numba
import numpy as np

from needle_planner.core.friction import kinetic_row, slips


@numba.njit(cache=True)
def solve_frame_forces(S, C, D, slipping, target, up_t, uf_pts, contact, push, base, kin, h,
                          v, slip_force, f_threshold, max_passes):
    """Solve one frame's needle forces (see the module docstring).

    Parameters
    ----------
    S : ndarray (J, J)
        Scalar coupling ``d_j · C_jk d_k`` [m/N]; row/column 0 is the tip.
    C : ndarray (2J, 2J)
        2×2 blocks of the point responses [m/N].
    D : ndarray (J, 2)
        Force directions (unit) of the points.
    slipping : ndarray (J,) bool
        Shaft friction states (entry 0, the tip, ignored); updated in place.
    target : ndarray (J,)
        Tangential displacement each stuck node must have [m].
    up_t : ndarray (J,)
        Tangential displacement of each point at the end of the last frame [m].
    uf_pts : ndarray (J, 2)
        Point displacements with no needle force [m].
    contact : bool
        The tip starts the frame in contact.
    push, base : float
        Axial tip displacement the contact prescribes, and its value at zero penetration [m].
    kin, h, v : float
        Kinetic friction [N s/m], frame time step [s], insertion speed [m/s].
    slip_force, f_threshold : float
        Static friction limit per node [N]; axial tip force that cuts [N].
    max_passes : int
        Bound of the stick→slip passes.

    Returns
    -------
    f : ndarray (J,)
        Forces [N] (at the cutting threshold when ``cut``).
    u_pts : ndarray (J, 2)
        Point displacements [m] under ``f``.
    contact : bool
        The tip is in contact at the end of the solve.
    cut : bool
        The tip force reached the cutting threshold.
    """
    J = S.shape[0]
    uf_t = np.zeros(J)
    for j in range(J):
        uf_t[j] = D[j, 0] * uf_pts[j, 0] + D[j, 1] * uf_pts[j, 1]
    f = np.zeros(J)
    f_base = np.zeros(J)
    for _ in range(max_passes):
        A = S.copy()
        b = np.empty((J, 2))
        for j in range(J):
            b[j, 0] = target[j] - uf_t[j]
        for j in range(1, J):
            if slipping[j]:
                g, rhs = kinetic_row(kin, h, v, up_t[j], uf_t[j])
                for k in range(J):
                    A[j, k] *= g
                A[j, j] += 1.0
                b[j, 0] = rhs
        if contact:
            b[0, 0] = push - uf_t[0]
        else:
            for k in range(J):
                A[0, k] = 0.0
            A[0, 0] = 1.0
            b[0, 0] = 0.0
        for j in range(J):
            b[j, 1] = b[j, 0]
        b[0, 1] = base - uf_t[0] if contact else 0.0
        try:
            sol = np.linalg.solve(A, b)
        except Exception:  # singular: a held point that cannot move (all its nodes fixed)
            sol = np.linalg.lstsq(A, b)[0]
        f = sol[:, 0].copy()
        f_base = sol[:, 1].copy()
        if contact and f[0] < 0.0:
            contact = False
            continue
        changed = False
        for j in range(1, J):
            if not slipping[j] and slips(f[j], slip_force):
                slipping[j] = True
                changed = True
        if not changed:
            break
    cut = contact and f[0] > f_threshold
    if cut:
        span = f[0] - f_base[0]
        alpha = 1.0
        if span > 0.0:
            alpha = min(max((f_threshold - f_base[0]) / span, 0.0), 1.0)
        f = f_base + alpha * (f - f_base)
    F2 = np.empty(2 * J)
    for j in range(J):
        F2[2 * j] = D[j, 0] * f[j]
        F2[2 * j + 1] = D[j, 1] * f[j]
    du = C @ F2
    u_pts = uf_pts.copy()
    for j in range(J):
        u_pts[j, 0] += du[2 * j]
        u_pts[j, 1] += du[2 * j + 1]
    return f, u_pts, contact, cut


#: the same solve run by the interpreter (the plain twin a test compares with the kernel)
solve_frame_forces_py = solve_frame_forces.py_func
