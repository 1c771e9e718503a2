"""The needle–tissue force system of one frame, condensed onto the needle's points.

Every needle force is a scalar along a known direction: axial at the tip (``q``), tangential on
the shaft nodes. With ``S_jk = d_j · C_jk d_k`` (``C_jk`` the 2×2 response of point j to a unit
force at point k over one frame), ``uf`` the points' displacement with no needle force, ``st``
their displacement along their direction at the start and ``s`` the needle's advance since
then, the rows are

- tip in contact: ``Σ_k S_0k f_k = st_0 - gap + s - d_0·uf_0`` (the tip carries the channel
  end to the needle tip; ``gap`` is the channel end's lead at the start); not in contact:
  ``f_0 = 0``;
- stuck shaft node: ``Σ_k S_jk f_k = st_j + s - d_j·uf_j`` (it moves with the needle);
- slipping shaft node: ``f_j = σ_j f_k`` (rate-independent dynamic friction of magnitude
  ``f_k``, :func:`~.friction.kinetic_force`, opposing the slip ``st_j + s - d_j·u_j`` of the
  needle over the tissue; ``σ_j`` = +1, the direction of insertion, for a node already
  slipping, the sign of its holding force for a node that starts slipping in this solve).

The states of an advance ``s`` are an active set (:func:`_solve_increment`, one implicit
increment from the start): stuck nodes over ``slip_force`` slip (:func:`~.friction.slips`),
first; then slips that would reverse stick (:func:`~.friction.slip_reverses`; a direction found
inconsistent is not retried within a solve, which rules out two-pass cycles); the unilateral
tip contact is revisited in every pass (the tip never pulls; a free tip never lags behind the
channel end it pushes), at most twice.

:func:`solve_frame_forces` advances the needle by the frame's remaining advance. When the tip
force would exceed the cutting threshold it returns at the advance ``used`` where it reaches
it, with the states of that advance (for fixed states every force is linear in the advance;
the states are re-solved at the advance found until they are the ones whose line gave it,
bracketed otherwise); the caller cuts and calls again with the rest of the frame. So the cut
sees the shaft moved by the advance made up to the cut, not by the whole frame.

:func:`solve_frame_forces` is compiled with numba and applies the friction rules of
:mod:`.friction` (:func:`~.friction.slips`, :func:`~.friction.slip_reverses`);
:func:`solve_frame_forces_py` is the same function run by the interpreter (numba's
``py_func``, calling the same compiled rules; a test compares them).
"""

from __future__ import annotations

import numba
import numpy as np

from needle_planner.core.friction import slip_reverses, slips


@numba.njit(cache=True)
def _solve_fixed_set(S, slipping, sigma, start_t, uf_t, contact, tip0, s, kinetic_force):
    """Forces [N] for one active set after a needle advance ``s`` [m] (see the module doc)."""
    J = S.shape[0]
    A = S.copy()
    b = np.empty(J)
    for j in range(J):
        b[j] = start_t[j] + s - uf_t[j]
    for j in range(1, J):
        if slipping[j]:
            for k in range(J):
                A[j, k] = 0.0
            A[j, j] = 1.0
            b[j] = sigma[j] * kinetic_force
    if contact:
        b[0] = tip0 + s - uf_t[0]
    else:
        for k in range(J):
            A[0, k] = 0.0
        A[0, 0] = 1.0
        b[0] = 0.0
    try:
        return np.linalg.solve(A, b)
    except Exception:  # singular: a held point that cannot move (all its nodes fixed)
        return np.linalg.lstsq(A, b)[0]


@numba.njit(cache=True)
def _solve_increment(S, slipping, sigma, start_t, uf_t, contact, tip0, s, kinetic_force,
                     slip_force, max_passes, tol_penetration):
    """The active-set solve of one load increment: the needle advanced ``s`` [m].

    ``slipping``/``sigma`` hold the states at the start of the increment and are updated in
    place; ``contact`` is the first guess of the tip's state. Returns ``(f, contact)``.
    """
    J = S.shape[0]
    reversed_sigma = np.zeros(J)  # the direction whose slip reversed in this solve (0: none)
    toggles = 0  # contact changes in this solve (bounded: no contact cycles)
    f = np.zeros(J)
    for _ in range(max_passes):
        f = _solve_fixed_set(S, slipping, sigma, start_t, uf_t, contact, tip0, s,
                             kinetic_force)
        # every violated condition of this solution changes its state at once:
        # unilateral tip contact (it never pulls; a free tip never lags behind the channel
        # end it would push), static limit, slip direction
        changed = False
        if contact and f[0] < 0.0:
            contact = False
            toggles += 1
            changed = True
        elif not contact and toggles < 2:
            u0 = uf_t[0]
            for k in range(J):
                u0 += S[0, k] * f[k]
            if u0 < tip0 + s - tol_penetration:
                contact = True
                toggles += 1
                changed = True
        # stuck nodes beyond the static limit slip first; slips that would reverse stick
        # only once no node is over its limit (a reversal seen while an overloaded
        # neighbour still holds would be premature)
        over = False
        for j in range(1, J):
            if not slipping[j] and slips(f[j], slip_force):
                direction = 1.0 if f[j] >= 0.0 else -1.0
                if direction != reversed_sigma[j]:
                    slipping[j] = True
                    sigma[j] = direction
                    changed = True
                    over = True
        if not over:
            for j in range(1, J):
                if slipping[j]:
                    ut = uf_t[j]
                    for k in range(J):
                        ut += S[j, k] * f[k]
                    if slip_reverses(sigma[j] * (start_t[j] + s - ut)):
                        slipping[j] = False
                        reversed_sigma[j] = sigma[j]
                        changed = True
        if not changed:
            break
    return f, contact


@numba.njit(cache=True)
def _same_set(a_slip, a_sigma, b_slip, b_sigma):
    for j in range(1, a_slip.shape[0]):
        if a_slip[j] != b_slip[j] or (a_slip[j] and a_sigma[j] != b_sigma[j]):
            return False
    return True


@numba.njit(cache=True)
def solve_frame_forces(S, C, D, slipping, start_t, uf_pts, gap, advance, kinetic_force,
                       slip_force, f_threshold, max_passes, tol_penetration):
    """Advance the needle by up to ``advance`` and solve its forces (see the module docstring).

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
    start_t : ndarray (J,)
        Displacement of each point along its direction at the start [m].
    uf_pts : ndarray (J, 2)
        Point displacements with no needle force [m].
    gap : float
        Channel end ahead of the needle tip at the start [m] (< 0: the tip penetrates).
    advance : float
        Needle advance still to make in this frame [m].
    kinetic_force : float
        Magnitude of the dynamic friction force on a slipping node [N].
    slip_force, f_threshold : float
        Static friction limit per node [N]; axial tip force that cuts [N].
    max_passes : int
        Bound of the active-set passes of one increment.
    tol_penetration : float
        Penetration [m] below which the tip is not in contact.

    Returns
    -------
    f : ndarray (J,)
        Forces [N] (at the cutting threshold when ``cut``).
    u_pts : ndarray (J, 2)
        Point displacements [m] under ``f``.
    contact : bool
        The tip is in contact at the end of the solve.
    cut : bool
        The tip force reached the cutting threshold (after the advance ``used``).
    used : float
        Needle advance made [m]: ``advance``, or less when the tip cuts.
    """
    J = S.shape[0]
    uf_t = np.zeros(J)
    for j in range(J):
        uf_t[j] = D[j, 0] * uf_pts[j, 0] + D[j, 1] * uf_pts[j, 1]
    sigma = np.ones(J)  # direction of each slipping node's kinetic force
    st = start_t.copy()
    used = 0.0
    r = max(advance, 0.0)
    cut = False
    # the tip is in contact when it reaches the channel end within the advance; it then
    # carries the channel end to the needle tip: axial displacement st[0] - gap + s
    contact = gap - r < -tol_penetration  # first guess; the solve decides
    tip0 = st[0] - gap
    slip0 = slipping.copy()
    sigma0 = sigma.copy()
    f, contact = _solve_increment(S, slipping, sigma, st, uf_t, contact, tip0, r,
                                  kinetic_force, slip_force, max_passes, tol_penetration)
    if contact and f[0] > f_threshold:
        cut = True
        # the advance in [0, r] at which the tip force reaches the threshold, with the
        # friction states of that advance: linear for a fixed set, bracketed otherwise
        sl = slip0.copy()
        sg = sigma0.copy()
        f_lo, c_lo = _solve_increment(S, sl, sg, st, uf_t, True, tip0, 0.0,
                                      kinetic_force, slip_force, max_passes,
                                      tol_penetration)
        if c_lo and f_lo[0] >= f_threshold:
            f = f_lo
            for j in range(J):
                slipping[j] = sl[j]
            r = 0.0
        else:
            lo, hi = 0.0, r
            f_hi = f.copy()
            s_hi = r
            hi_sl = slipping.copy()
            cur_sl = slipping.copy()
            cur_sg = sigma.copy()
            for _ in range(64):
                fa = _solve_fixed_set(S, cur_sl, cur_sg, st, uf_t, True, tip0, 0.0,
                                      kinetic_force)
                fb = _solve_fixed_set(S, cur_sl, cur_sg, st, uf_t, True, tip0, r,
                                      kinetic_force)
                span = fb[0] - fa[0]
                s_new = 0.5 * (lo + hi)
                linear = False
                if span > 0.0:
                    s_lin = (f_threshold - fa[0]) / span * r
                    if lo < s_lin < hi:
                        s_new = s_lin
                        linear = True
                sl = slip0.copy()
                sg = sigma0.copy()
                fn, cn = _solve_increment(S, sl, sg, st, uf_t, True, tip0, s_new,
                                          kinetic_force, slip_force, max_passes,
                                          tol_penetration)
                if cn and linear and _same_set(sl, sg, cur_sl, cur_sg):
                    # the set found at s_new is the one whose line gave s_new: exact
                    f_hi, s_hi, hi_sl = fn, s_new, sl
                    break
                if cn and fn[0] > f_threshold:
                    hi = s_new
                    f_hi, s_hi, hi_sl = fn, s_new, sl
                else:
                    lo = s_new
                cur_sl, cur_sg = sl, sg
                if hi - lo <= 1e-12 * r:
                    break
            f = f_hi
            for j in range(J):
                slipping[j] = hi_sl[j]
            r = s_hi
    used += r
    F2 = np.empty(2 * J)
    for j in range(J):
        F2[2 * j] = D[j, 0] * f[j]
        F2[2 * j + 1] = D[j, 1] * f[j]
    du = C @ F2
    u_pts = uf_pts.copy()
    for j in range(J):
        u_pts[j, 0] += du[2 * j]
        u_pts[j, 1] += du[2 * j + 1]
    return f, u_pts, contact, cut, used


#: the same solve run by the interpreter (the plain twin a test compares with the kernel)
solve_frame_forces_py = solve_frame_forces.py_func
