"""Compiled quasi-static insertion: the algorithm of :class:`.insertion._InsertionRun` in numba.

The interpreted run in :mod:`.insertion` is the reference (and serves every integrator and
frame snapshots); this kernel runs the same steps — the same embedding, friction passes,
threshold cuts, shaft-node rule, stops and divergence checks — for the quasi-static
integrator with the tissue's compliance held as one dense per-node response array
``G[i, :, a]`` (the displacement under a unit force on node ``i`` along axis ``a``). It is what
the planner's many insertions use. ``test_insertion_fast.py`` checks that both give the same
path, depths, displacement and statuses to round-off.

Status codes: :attr:`.paths.InsertionStatus.code`; divergence reasons:
:data:`.paths.DIVERGED_REASONS`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from needle_planner.core.locate import _first_crossing_kernel, _locate_one_kernel
from needle_planner.core.needle_coupling import solve_frame_forces

#: the kernel's status codes (:attr:`.paths.InsertionStatus.code`, checked by a test)
_COMPLETED, _HIT_RIGID, _HIT_FIXED, _LEFT, _DIVERGED = range(5)


@numba.njit(cache=True)
def _locate(py, pz, loc):
    origin, inv_h, ncy, ncz, cell_start, cell_items, affine, tol = loc
    return _locate_one_kernel(py, pz, origin, inv_h, ncy, ncz, cell_start, cell_items, affine,
                              tol)


@numba.njit(cache=True)
def _embed(py, pz, radius, offsets, weights, elements, rigid, loc, out_idx, out_w):
    """Spread a point force over the contact disk; False if no sample point can carry it."""
    nq = offsets.shape[0] if radius > 0 else 1
    total = 0.0
    for q in range(nq):
        if radius > 0:
            e, b0, b1, b2 = _locate(py + radius * offsets[q, 0], pz + radius * offsets[q, 1],
                                    loc)
            wq = weights[q]
        else:
            e, b0, b1, b2 = _locate(py, pz, loc)
            wq = 1.0
        ok = e >= 0 and not rigid[e]
        ee = e if ok else 0
        for a in range(3):
            out_idx[3 * q + a] = elements[ee, a]
        if ok:
            out_w[3 * q] = wq * b0
            out_w[3 * q + 1] = wq * b1
            out_w[3 * q + 2] = wq * b2
            total += wq
        else:
            out_w[3 * q] = 0.0
            out_w[3 * q + 1] = 0.0
            out_w[3 * q + 2] = 0.0
    if total == 0.0:
        return False
    for p in range(3 * nq):
        out_w[p] /= total
    return True


@numba.njit(cache=True)
def _fill_slot(k, idx, w, path_index, dir_y, dir_z, s_idx, s_w, s_du, s_C, s_S, s_dir,
               s_active, s_slip, s_path, fixed_nodes, G):
    """Store a new needle point in slot k: embedding, response, couplings with every point."""
    s_idx[k] = idx
    s_w[k] = w
    _accumulate_response(s_du, k, idx, w, fixed_nodes, G)
    s_active[k] = True
    s_slip[k] = False
    s_path[k] = path_index
    W = idx.shape[0]
    for j in range(s_active.shape[0]):
        if s_active[j]:
            for a in range(2):
                for b in range(2):
                    cjk = 0.0
                    ckj = 0.0
                    for p in range(W):
                        cjk += s_w[j, p] * s_du[k, 2 * s_idx[j, p] + a, b]
                        ckj += s_w[k, p] * s_du[j, 2 * s_idx[k, p] + a, b]
                    s_C[j, k, a, b] = cjk
                    s_C[k, j, a, b] = ckj
    s_dir[k, 0], s_dir[k, 1] = dir_y, dir_z
    _refresh_coupling(k, s_active, s_dir, s_C, s_S)


@numba.njit(cache=True)
def _accumulate_response(s_du, k, idx, w, fixed_nodes, G):
    """``s_du[k] = sum_p w_p G[idx_p]`` over distinct free nodes, without temporaries."""
    n = idx.shape[0]
    nodes = np.empty(n, dtype=np.int64)
    weights = np.empty(n)
    m = 0
    for p in range(n):
        if w[p] == 0.0 or fixed_nodes[idx[p]]:
            continue
        found = False
        for q in range(m):
            if nodes[q] == idx[p]:
                weights[q] += w[p]
                found = True
                break
        if not found:
            nodes[m] = idx[p]
            weights[m] = w[p]
            m += 1
    n2 = s_du.shape[1]
    for i in range(n2):
        s_du[k, i, 0] = 0.0
        s_du[k, i, 1] = 0.0
    for q in range(m):
        g = G[nodes[q]]
        wq = weights[q]
        for i in range(n2):
            s_du[k, i, 0] += wq * g[i, 0]
            s_du[k, i, 1] += wq * g[i, 1]


@numba.njit(cache=True)
def _nodal_u(node, act, Fy, Fz, s_du):
    """Displacement of one node under the slot forces (Fy, Fz) of the active slots."""
    uy = 0.0
    uz = 0.0
    for r in range(act.shape[0]):
        a_ = act[r]
        uy += s_du[a_, 2 * node, 0] * Fy[r] + s_du[a_, 2 * node, 1] * Fz[r]
        uz += s_du[a_, 2 * node + 1, 0] * Fy[r] + s_du[a_, 2 * node + 1, 1] * Fz[r]
    return uy, uz


@numba.njit(cache=True)
def _deformation_gradient(py, pz, act, Fy, Fz, s_du, radius, offsets, weights, elements, grad,
                          loc):
    """Deformation gradient averaged over the contact disk (rigid elements included)."""
    nq = offsets.shape[0] if radius > 0 else 1
    F = np.zeros((2, 2))
    total = 0.0
    for q in range(nq):
        if radius > 0:
            e, _, _, _ = _locate(py + radius * offsets[q, 0], pz + radius * offsets[q, 1], loc)
            wq = weights[q]
        else:
            e, _, _, _ = _locate(py, pz, loc)
            wq = 1.0
        if e < 0:
            continue
        total += wq
        for i in range(3):
            node = elements[e, i]
            uy, uz = _nodal_u(node, act, Fy, Fz, s_du)
            for b in range(2):
                F[0, b] += wq * uy * grad[e, i, b]
                F[1, b] += wq * uz * grad[e, i, b]
    if total == 0.0:
        return np.eye(2)
    F /= total
    F[0, 0] += 1.0
    F[1, 1] += 1.0
    return F


@numba.njit(cache=True)
def _any_inverted(nodes, elements, u):
    for e in range(elements.shape[0]):
        i, j, k = elements[e, 0], elements[e, 1], elements[e, 2]
        ay = nodes[i, 0] + u[2 * i]
        az = nodes[i, 1] + u[2 * i + 1]
        by = nodes[j, 0] + u[2 * j] - ay
        bz = nodes[j, 1] + u[2 * j + 1] - az
        cy = nodes[k, 0] + u[2 * k] - ay
        cz = nodes[k, 1] + u[2 * k + 1] - az
        if 0.5 * (by * cz - bz * cy) <= 0.0:
            return True
    return False


@numba.njit(cache=True)
def run_quasi_static(  # noqa: C901 - one kernel mirrors one algorithm
    nodes, elements, rigid, fixed_nodes, grad, G, loc, bnd_a, bnd_e, bnd_fixed, scale,
    offsets, weights, params, p0, q0, entry, entry_in, s_entry, depth_goal, sign,
    with_friction,
):
    """Run one quasi-static insertion from its entry point.

    ``params`` = (v, h, cut_step, theta_d, f_threshold, slip_force, kinetic_friction,
    contact_radius, shaft_node_spacing, stick_speed, tol_penetration, nudge, max_passes,
    max_cuts_per_frame, check_every).

    Returns
    -------
    tuple
        ``(status, reason, path (k, 2), s (k,), channel_nodes, channel_bary, u (2n,), umax,
        tip_force (steps,), n_stuck (steps,), n_slip (steps,), cuts)``.
    """
    v, h, cut_step, theta_d, f_thr = params[0], params[1], params[2], params[3], params[4]
    slip_force, kin, radius, spacing, stick_speed = (params[5], params[6], params[7],
                                                     params[8], params[9])
    tol_pen, nudge = params[10], params[11]
    max_passes = int(params[12])
    max_cuts = int(params[13])
    check_every = int(params[14])
    n2 = 2 * nodes.shape[0]
    W = 3 * (offsets.shape[0] if radius > 0 else 1)
    q0y, q0z = q0[0], q0[1]
    # ---- channel (entry to tip) -------------------------------------------------------------
    cap_c = 64
    ch_x = np.zeros((cap_c, 2))
    ch_s = np.zeros(cap_c)
    ch_arc = np.zeros(cap_c)
    ch_nodes = np.zeros((cap_c, 3), dtype=np.int64)
    ch_bary = np.zeros((cap_c, 3))
    n_ch = 0
    # ---- force slots ----------------------------------------------------------------------------
    cap = 16
    s_idx = np.zeros((cap, W), dtype=np.int64)
    s_w = np.zeros((cap, W))
    s_du = np.zeros((cap, n2, 2))
    s_C = np.zeros((cap, cap, 2, 2))
    s_S = np.zeros((cap, cap))
    s_dir = np.zeros((cap, 2))
    s_slip = np.zeros(cap, dtype=np.bool_)
    s_uprev = np.zeros((cap, 2))
    s_target = np.zeros(cap)
    s_path = np.zeros(cap, dtype=np.int64)
    s_active = np.zeros(cap, dtype=np.bool_)
    shaft = np.zeros(cap, dtype=np.int64)
    n_shaft = 0
    tmp_idx = np.zeros(W, dtype=np.int64)
    tmp_w = np.zeros(W)
    # histories
    cap_h = 64
    h_tip = np.zeros(cap_h)
    h_stuck = np.zeros(cap_h, dtype=np.int64)
    h_slip = np.zeros(cap_h, dtype=np.int64)
    steps = 0
    u_full = np.zeros(n2)
    u_good = np.zeros(n2)
    umax = 0.0
    cuts = 0
    status = _COMPLETED
    reason = 0

    # ---- helpers as inline code blocks (numba has no closures over mutable state) -------
    # channel point 0: the entry
    e0, b0, b1, b2 = _locate(entry_in[0], entry_in[1], loc)
    ch_x[0, 0], ch_x[0, 1] = entry[0], entry[1]
    ch_s[0] = s_entry
    ch_arc[0] = 0.0
    for a in range(3):
        ch_nodes[0, a] = elements[e0, a]
    ch_bary[0, 0], ch_bary[0, 1], ch_bary[0, 2] = b0, b1, b2
    last_elem = e0
    n_ch = 1
    entry_index = 0  # channel index of the entry (the caller prepends the base)

    # first tip slot
    ok = _embed(entry_in[0], entry_in[1], radius, offsets, weights, elements, rigid, loc,
                tmp_idx, tmp_w)
    if not ok:
        return (_LEFT, 5, ch_x[:n_ch].copy(), ch_s[:n_ch].copy(), ch_nodes[:n_ch].copy(),
                ch_bary[:n_ch].copy(), u_full, umax, h_tip[:0].copy(), h_stuck[:0].copy(),
                h_slip[:0].copy(), cuts)
    free_slots = np.arange(cap - 1, -1, -1)
    n_free = cap
    k = free_slots[n_free - 1]
    n_free -= 1
    _fill_slot(k, tmp_idx, tmp_w, 0, q0y, q0z, s_idx, s_w, s_du, s_C, s_S, s_dir, s_active,
               s_slip, s_path, fixed_nodes, G)
    s_uprev[k, 0] = 0.0
    s_uprev[k, 1] = 0.0
    tip = k
    tip_dir_y, tip_dir_z = q0y, q0z
    last_shaft_arc = -np.inf
    depth = s_entry
    advance = v * h
    n_frames = max(int(math.ceil((depth_goal - s_entry) / advance - 1e-9)), 0)
    gap = 0.0
    c_th = math.cos(sign * theta_d)
    s_th = math.sin(sign * theta_d)

    for _frame in range(n_frames):
        step = min(advance, depth_goal - depth)
        depth += step
        for i in range(n_shaft):
            a_ = shaft[i]
            s_target[a_] = s_dir[a_, 0] * s_uprev[a_, 0] + s_dir[a_, 1] * s_uprev[a_, 1] + step
        gap -= step
        peak = 0.0
        stop = False
        n_cut_frame = 0
        f = np.zeros(1 + n_shaft)
        u_pts = np.zeros((1 + n_shaft, 2))
        D = np.zeros((1 + n_shaft, 2))
        while True:
            J = 1 + n_shaft
            act = np.empty(J, dtype=np.int64)
            act[0] = tip
            act[1:] = shaft[:n_shaft]
            S = np.empty((J, J))
            C = np.empty((2 * J, 2 * J))
            D = np.empty((J, 2))
            slipping = np.empty(J, dtype=np.bool_)
            target = np.empty(J)
            up_t = np.empty(J)
            for r in range(J):
                a_ = act[r]
                D[r, 0], D[r, 1] = s_dir[a_, 0], s_dir[a_, 1]
                slipping[r] = s_slip[a_]
                target[r] = s_target[a_]
                up_t[r] = D[r, 0] * s_uprev[a_, 0] + D[r, 1] * s_uprev[a_, 1]
                for c in range(J):
                    b_ = act[c]
                    S[r, c] = s_S[a_, b_]
                    for x in range(2):
                        for y in range(2):
                            C[2 * r + x, 2 * c + y] = s_C[a_, b_, x, y]
            contact = gap < -tol_pen
            base = up_t[0]
            uf = np.zeros((J, 2))
            f, u_pts, contact, cut = solve_frame_forces(
                S, C, D, slipping, target, up_t, uf, contact, base - gap, base, kin, h, v,
                slip_force, f_thr, max_passes)
            for r in range(1, J):
                if slipping[r]:
                    s_slip[act[r]] = True
            finite = True
            for r in range(J):
                if not np.isfinite(f[r]):
                    finite = False
            if not finite:
                status, reason = _DIVERGED, 1
                stop = True
                break
            f0 = f[0] if contact else 0.0
            peak = max(peak, min(f0, f_thr))
            if not cut:
                break
            if n_cut_frame >= max_cuts:
                status, reason = _DIVERGED, 4
                stop = True
                break
            # ---- cut ----------------------------------------------------------------------
            # the fields are evaluated only where needed, from the slots' responses
            Fy = np.empty(J)
            Fz = np.empty(J)
            for r in range(J):
                Fy[r] = f[r] * D[r, 0]
                Fz[r] = f[r] * D[r, 1]
            Fy_bg = Fy.copy()
            Fz_bg = Fz.copy()
            Fy_bg[0] = 0.0  # without the tip's own load
            Fz_bg[0] = 0.0
            xt_y, xt_z = ch_x[n_ch - 1, 0], ch_x[n_ch - 1, 1]
            F = _deformation_gradient(xt_y, xt_z, act, Fy_bg, Fz_bg, s_du, radius, offsets,
                                      weights, elements, grad, loc)
            qy = F[0, 0] * tip_dir_y + F[0, 1] * tip_dir_z
            qz = F[1, 0] * tip_dir_y + F[1, 1] * tip_dir_z
            qn = math.sqrt(qy * qy + qz * qz)
            if qn > 0:
                qy /= qn
                qz /= qn
            ry = c_th * qy + s_th * qz
            rz = c_th * qz - s_th * qy
            det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
            dXy = (F[1, 1] * cut_step * ry - F[0, 1] * cut_step * rz) / det
            dXz = (F[0, 0] * cut_step * rz - F[1, 0] * cut_step * ry) / det
            xn_y, xn_z = xt_y + dXy, xt_z + dXz
            dl = math.sqrt(dXy * dXy + dXz * dXz)
            # does the cut leave cuttable tissue?
            ended = -1
            stop_y, stop_z = 0.0, 0.0
            has_stop = False
            edge, t = _first_crossing_kernel(xt_y, xt_z, xn_y, xn_z, bnd_a, bnd_e, scale)
            if edge >= 0:
                ended = _HIT_FIXED if bnd_fixed[edge] else _LEFT
                stop_y, stop_z = xt_y + t * dXy, xt_z + t * dXz
                has_stop = True
            else:
                en, _, _, _ = _locate(xn_y, xn_z, loc)
                if en < 0:
                    ended = _LEFT
                elif rigid[en]:
                    lo, hi = 0.0, 1.0
                    for _ in range(30):
                        mid = 0.5 * (lo + hi)
                        em, _, _, _ = _locate(xt_y + mid * dXy, xt_z + mid * dXz, loc)
                        if em >= 0 and not rigid[em]:
                            lo = mid
                        else:
                            hi = mid
                    ended = _HIT_RIGID
                    stop_y, stop_z = xt_y + lo * dXy, xt_z + lo * dXz
                    has_stop = True
            if ended >= 0:
                status = ended
                if has_stop and math.hypot(stop_y - xt_y, stop_z - xt_z) > 0:
                    if n_ch == ch_x.shape[0]:
                        ch_x, ch_s, ch_arc, ch_nodes, ch_bary = _grow_channel(
                            ch_x, ch_s, ch_arc, ch_nodes, ch_bary)
                    ch_x[n_ch, 0], ch_x[n_ch, 1] = stop_y, stop_z
                    ch_s[n_ch] = depth
                    ch_arc[n_ch] = ch_arc[n_ch - 1] + math.hypot(stop_y - xt_y, stop_z - xt_z)
                    last_elem = _embed_channel(stop_y - nudge * dXy / dl,
                                               stop_z - nudge * dXz / dl, stop_y, stop_z, loc,
                                               nodes, elements, last_elem, ch_nodes, ch_bary,
                                               n_ch)
                    n_ch += 1
                stop = True
                break
            if n_ch == ch_x.shape[0]:
                ch_x, ch_s, ch_arc, ch_nodes, ch_bary = _grow_channel(ch_x, ch_s, ch_arc,
                                                                      ch_nodes, ch_bary)
            ch_x[n_ch, 0], ch_x[n_ch, 1] = xn_y, xn_z
            ch_s[n_ch] = depth
            ch_arc[n_ch] = ch_arc[n_ch - 1] + dl
            last_elem = _embed_channel(xn_y, xn_z, xn_y, xn_z, loc, nodes, elements, last_elem,
                                       ch_nodes, ch_bary, n_ch)
            n_ch += 1
            old = tip
            ok = _embed(xn_y, xn_z, radius, offsets, weights, elements, rigid, loc, tmp_idx,
                        tmp_w)
            if not ok:
                status = _LEFT
                stop = True
                break
            if n_free == 0:
                (s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target, s_path,
                 s_active, shaft, free_slots, n_free) = _grow_slots(
                    s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target, s_path,
                    s_active, shaft)
                cap = s_idx.shape[0]
            k = free_slots[n_free - 1]
            n_free -= 1
            _fill_slot(k, tmp_idx, tmp_w, n_ch - 1, dXy / dl, dXz / dl, s_idx, s_w, s_du, s_C,
                       s_S, s_dir, s_active, s_slip, s_path, fixed_nodes, G)
            # displacement at the new tip and the gap, under this solve's forces (before the
            # old tip's slot is released)
            uy, uz = 0.0, 0.0
            for p in range(W):
                if s_w[k, p] != 0.0:
                    ny, nz = _nodal_u(s_idx[k, p], act, Fy, Fz, s_du)
                    uy += s_w[k, p] * ny
                    uz += s_w[k, p] * nz
            s_uprev[k, 0], s_uprev[k, 1] = uy, uz
            gap = _gap_forces(ch_x, ch_nodes, ch_bary, n_ch, act, Fy, Fz, s_du, p0) - depth
            cuts += 1
            n_cut_frame += 1
            s_uprev[old, 0], s_uprev[old, 1] = u_pts[0, 0], u_pts[0, 1]
            old_arc = ch_arc[s_path[old] - entry_index]
            if with_friction and old_arc - last_shaft_arc >= spacing:
                kk = s_path[old]
                if kk > entry_index:
                    by, bz = ch_x[kk - 1, 0], ch_x[kk - 1, 1]
                else:
                    by, bz = xt_y - dXy, xt_z - dXz
                ty, tz = xn_y - by, xn_z - bz
                tn = math.sqrt(ty * ty + tz * tz)
                if tn > 0:
                    ty /= tn
                    tz /= tn
                s_dir[old, 0], s_dir[old, 1] = ty, tz
                _refresh_coupling(old, s_active, s_dir, s_C, s_S)
                s_slip[old] = False
                s_target[old] = ty * s_uprev[old, 0] + tz * s_uprev[old, 1]
                if n_shaft == shaft.shape[0]:
                    grown = np.zeros(2 * shaft.shape[0], dtype=np.int64)
                    grown[:n_shaft] = shaft
                    shaft = grown
                shaft[n_shaft] = old
                n_shaft += 1
                last_shaft_arc = old_arc
            else:
                # a released slot is never read again until it is overwritten by a new point
                s_active[old] = False
                free_slots[n_free] = old
                n_free += 1
            tip = k
            tip_dir_y, tip_dir_z = dXy / dl, dXz / dl
        if status == _DIVERGED and reason in (1, 4):
            u_full = u_good
            break
        # ---- end of frame ----------------------------------------------------------------
        J = 1 + n_shaft
        act = np.empty(J, dtype=np.int64)
        act[0] = tip
        act[1:] = shaft[:n_shaft]
        n_sl = 0
        for r in range(1, J):
            a_ = shaft[r - 1]
            du_t = D[r, 0] * (u_pts[r, 0] - s_uprev[a_, 0]) + D[r, 1] * (u_pts[r, 1]
                                                                        - s_uprev[a_, 1])
            rel = v - du_t / h
            if not s_slip[a_] and abs(f[r]) > slip_force:
                s_slip[a_] = True
            elif s_slip[a_] and abs(rel) < stick_speed:
                s_slip[a_] = False
        for r in range(J):
            a_ = tip if r == 0 else shaft[r - 1]
            s_uprev[a_, 0], s_uprev[a_, 1] = u_pts[r, 0], u_pts[r, 1]
        for r in range(1, J):
            if s_slip[shaft[r - 1]]:
                n_sl += 1
        Fy = np.empty(J)
        Fz = np.empty(J)
        for r in range(J):
            Fy[r] = f[r] * D[r, 0]
            Fz[r] = f[r] * D[r, 1]
        gap = _gap_forces(ch_x, ch_nodes, ch_bary, n_ch, act, Fy, Fz, s_du, p0) - depth
        if check_every_k(_frame, n_frames, check_every) or stop:
            u_new = np.zeros(n2)
            for r in range(J):
                a_ = act[r]
                for i in range(n2):
                    u_new[i] += s_du[a_, i, 0] * Fy[r] + s_du[a_, i, 1] * Fz[r]
            frame_umax = 0.0
            for i in range(n2 // 2):
                m = math.hypot(u_new[2 * i], u_new[2 * i + 1])
                if m > frame_umax or not np.isfinite(m):
                    frame_umax = m
            if not np.isfinite(frame_umax) or frame_umax > scale:
                status, reason = _DIVERGED, 3
            elif _any_inverted(nodes, elements, u_new):
                status, reason = _DIVERGED, 2
            if status == _DIVERGED:
                u_full = u_good
            else:
                umax = max(umax, frame_umax)
                u_full = u_new
                u_good = u_new
        if steps == h_tip.shape[0]:
            h_tip = np.concatenate((h_tip, np.zeros(steps)))
            h_stuck = np.concatenate((h_stuck, np.zeros(steps, dtype=np.int64)))
            h_slip = np.concatenate((h_slip, np.zeros(steps, dtype=np.int64)))
        h_tip[steps] = peak
        h_stuck[steps] = n_shaft - n_sl
        h_slip[steps] = n_sl
        steps += 1
        if stop or status == _DIVERGED:
            break
    return (status, reason, ch_x[:n_ch].copy(), ch_s[:n_ch].copy(), ch_nodes[:n_ch].copy(),
            ch_bary[:n_ch].copy(), u_full, umax, h_tip[:steps].copy(), h_stuck[:steps].copy(),
            h_slip[:steps].copy(), cuts)


@numba.njit(cache=True)
def check_every_k(index, n_frames, k):
    """Whether frame ``index`` runs the divergence checks (as the reference run does)."""
    return index % k == k - 1 or index == n_frames - 1


@numba.njit(cache=True)
def _refresh_coupling(k, active, dirs, C, S):
    for j in range(active.shape[0]):
        if active[j]:
            skj = 0.0
            sjk = 0.0
            for a in range(2):
                for b in range(2):
                    skj += dirs[k, a] * C[k, j, a, b] * dirs[j, b]
                    sjk += dirs[j, a] * C[j, k, a, b] * dirs[k, b]
            S[k, j] = skj
            S[j, k] = sjk


@numba.njit(cache=True)
def _gap_forces(ch_x, ch_nodes, ch_bary, n_ch, act, Fy, Fz, s_du, p0):
    """Needle length [m] from p0 to the channel end in the world frame.

    The displacement is evaluated from the slot forces at the channel points' nodes only.
    """
    length = 0.0
    py, pz = p0[0], p0[1]
    for c in range(n_ch):
        y = ch_x[c, 0]
        z = ch_x[c, 1]
        for a in range(3):
            uy, uz = _nodal_u(ch_nodes[c, a], act, Fy, Fz, s_du)
            y += ch_bary[c, a] * uy
            z += ch_bary[c, a] * uz
        length += math.hypot(y - py, z - pz)
        py, pz = y, z
    return length


@numba.njit(cache=True)
def _embed_channel(ly, lz, xy, xz, loc, nodes, elements, last_elem, ch_nodes, ch_bary, c):
    """Element nodes and barycentric coordinates of a channel point (extrapolated if out)."""
    e, b0, b1, b2 = _locate(ly, lz, loc)
    if e < 0:
        e = last_elem
        ay, az = nodes[elements[e, 0], 0], nodes[elements[e, 0], 1]
        e1y, e1z = nodes[elements[e, 1], 0] - ay, nodes[elements[e, 1], 1] - az
        e2y, e2z = nodes[elements[e, 2], 0] - ay, nodes[elements[e, 2], 1] - az
        det = e1y * e2z - e1z * e2y
        dy, dz = xy - ay, xz - az
        b1 = (e2z * dy - e2y * dz) / det
        b2 = (-e1z * dy + e1y * dz) / det
        b0 = 1.0 - b1 - b2
    for a in range(3):
        ch_nodes[c, a] = elements[e, a]
    ch_bary[c, 0], ch_bary[c, 1], ch_bary[c, 2] = b0, b1, b2
    return e


@numba.njit(cache=True)
def _grow_channel(ch_x, ch_s, ch_arc, ch_nodes, ch_bary):
    n = ch_x.shape[0]
    x = np.zeros((2 * n, 2))
    s = np.zeros(2 * n)
    arc = np.zeros(2 * n)
    nd = np.zeros((2 * n, 3), dtype=np.int64)
    ba = np.zeros((2 * n, 3))
    x[:n] = ch_x
    s[:n] = ch_s
    arc[:n] = ch_arc
    nd[:n] = ch_nodes
    ba[:n] = ch_bary
    return x, s, arc, nd, ba


@numba.njit(cache=True)
def _grow_slots(s_idx, s_w, s_du, s_C, s_S, s_dir, s_slip, s_uprev, s_target, s_path,
                s_active, shaft):
    c = s_idx.shape[0]
    n = 2 * c
    idx = np.zeros((n, s_idx.shape[1]), dtype=np.int64)
    w = np.zeros((n, s_w.shape[1]))
    du = np.zeros((n, s_du.shape[1], 2))
    C = np.zeros((n, n, 2, 2))
    S = np.zeros((n, n))
    dirs = np.zeros((n, 2))
    slip = np.zeros(n, dtype=np.bool_)
    uprev = np.zeros((n, 2))
    target = np.zeros(n)
    path = np.zeros(n, dtype=np.int64)
    active = np.zeros(n, dtype=np.bool_)
    idx[:c] = s_idx
    w[:c] = s_w
    du[:c] = s_du
    C[:c, :c] = s_C
    S[:c, :c] = s_S
    dirs[:c] = s_dir
    slip[:c] = s_slip
    uprev[:c] = s_uprev
    target[:c] = s_target
    path[:c] = s_path
    active[:c] = s_active
    free = np.arange(n - 1, c - 1, -1)
    full_free = np.zeros(n, dtype=np.int64)
    full_free[: free.shape[0]] = free
    shaft_out = np.zeros(max(shaft.shape[0], n), dtype=np.int64)
    shaft_out[: shaft.shape[0]] = shaft
    return (idx, w, du, C, S, dirs, slip, uprev, target, path, active, shaft_out, full_free,
            free.shape[0])
