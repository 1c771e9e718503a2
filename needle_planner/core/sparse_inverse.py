"""Entries of a tissue model's inverse stiffness from its sparse factorization.

The compliance columns a needle insertion needs (:class:`~.insertion.NeedleSimulator`'s column
store) are entries of ``K_ff^-1`` between the DOFs the needle touches. A full solve per
column costs a forward and a backward substitution over the whole factor; with SuperLU's
symmetric-mode factorization (:func:`.fem.spd_splu`) ``P^T K_ff P = L D L^T``, so
``K^-1[t, s] = w_t . w_s`` with ``w_s = D^-1/2 L^-1 e_{p_s}``, which is not zero only on the
reach of ``p_s`` in the graph of ``L`` (its ancestors in the elimination tree when ``L``'s
pattern is the symbolic one). :class:`ForwardPaths` keeps those forward solves for a set of
DOFs, in tiles, and gives the entries among them as sums over the rows two paths share, in
numba's threads (``NUMBA_NUM_THREADS``, default: the cores): symmetric to the last bit and a
function of the two DOFs alone — whatever the thread count, the tiles, or the order in which
a column store took its DOFs in. :class:`SparseInverse` is checked against full solves when
it is built. :meth:`SparseInverse.solve` gives whole fields from the same factors (the
whole-field checks of a large model's compiled runs): a forward solve from the forces, a
backward solve on every row.
"""

from __future__ import annotations

import numba
import numpy as np

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.parallel import PARALLEL_CALL

#: source DOFs per tile of :class:`ForwardPaths` (a tile's forward solves share one row list)
TILE = 64
#: right-hand sides up to which a solve stays one call of :func:`_solve_columns` (no threads),
#: and the fewest a group of a larger solve may be given
SOLVE_BLOCK = 16
#: bytes the threads' backward-sweep fields (each group's ``x``, 8 bytes a DOF a column) may
#: take together: a group holds at most this over ``8 n threads`` columns (never fewer than
#: :data:`SOLVE_BLOCK`), so that they stay in the 32 MiB L3 of the 2-core machine
SOLVE_CACHE_BYTES = 20 * 2**20


@numba.njit(cache=True)
def _mark_reach(indptr, indices, targets, mark):
    """Mark ``targets`` and every row a forward solve from them writes (stops at marked ones).

    The forward solve from ``e_t`` subtracts ``L_ik y_k`` from row ``i`` for every stored
    ``L_ik`` below the diagonal of a row ``k`` it reached, so the rows it writes are ``t``'s
    reach in the graph of ``L``'s columns (depth-first). That is the target's ancestors in the
    elimination tree when ``L``'s stored pattern is its symbolic one; it is not when entries
    are missing from it (the regular square mesh: ~10 % of columns), where walking a tree
    misses rows.
    """
    stack = np.empty(indptr.shape[0], dtype=np.int64)
    for t in targets:
        if mark[t]:
            continue
        mark[t] = True
        top = 0
        stack[top] = t
        top += 1
        while top > 0:
            top -= 1
            k = stack[top]
            for p in range(indptr[k], indptr[k + 1]):
                i = indices[p]
                if i > k and not mark[i]:
                    mark[i] = True
                    stack[top] = i
                    top += 1


@numba.njit(cache=True)
def _postorder(indptr, indices):
    """Each row's place in a postorder of the elimination tree of ``L``.

    A column's parent is its first row below the diagonal; in a postorder a subtree's rows
    are consecutive. :class:`ForwardPaths` sorts its DOFs by it: a tile's 64 paths then
    share most of their rows (the default scene's store at ``reference``: a tile's rows 1.08
    times its columns' mean path, against 2.17 sorted by factor row). It orders the work; no
    value depends on it.
    """
    n = indptr.shape[0] - 1
    parent = np.full(n, -1, dtype=np.int64)
    for j in range(n):
        for p in range(indptr[j], indptr[j + 1]):
            i = indices[p]
            if parent[j] < 0 or i < parent[j]:
                parent[j] = i
    head = np.full(n, -1, dtype=np.int64)  # children as linked lists
    nxt = np.full(n, -1, dtype=np.int64)
    for j in range(n - 1, -1, -1):
        if parent[j] >= 0:
            nxt[j] = head[parent[j]]
            head[parent[j]] = j
    post = np.empty(n, dtype=np.int64)
    stack = np.empty(n, dtype=np.int64)
    k = 0
    for root in range(n):
        if parent[root] >= 0:
            continue
        top = 0
        stack[0] = root
        while top >= 0:
            v = stack[top]
            c = head[v]
            if c >= 0:
                head[v] = nxt[c]
                top += 1
                stack[top] = c
            else:
                post[v] = k
                k += 1
                top -= 1
    return post


@numba.njit(cache=True)
def _forward_tile(indptr, indices, data, scale, rows, src, pos, w):
    """``w[q, c] = (D^-1/2 L^-1 e_src[c])[rows[q]]``: a tile's forward solves on its rows.

    ``rows``: the sources' reach in the graph of ``L`` (:func:`_mark_reach`), ascending, so it
    holds every row a forward solve from them writes; the solve runs on a local compact copy
    of those rows (``pos``: work array, factor row -> its place in ``rows``), all the tile's
    columns at once (session 14: 0.4-0.8 s for the default scene's store at ``reference``
    against 1.0 s in chunks of 16 columns and 1.4 s of 8; in ``w`` itself, a view of the
    paths' buffer, 0.55-0.8 s). A row is eliminated only where one of the columns is not
    zero, and a column whose value there is zero is changed by nothing (``y - v * 0``), so
    each column's values are the ones it has alone, whatever the tile it is in. Source -1
    (a fixed DOF): a zero column. ``w``: (len(rows), len(src)).
    """
    nr = rows.shape[0]
    m = src.shape[0]
    for q in range(nr):
        pos[rows[q]] = q
    y = np.zeros((nr, m))
    for c in range(m):
        if src[c] >= 0:
            y[pos[src[c]], c] = 1.0
    for q in range(nr):
        nonzero = False
        for c in range(m):
            if y[q, c] != 0.0:
                nonzero = True
                break
        if not nonzero:
            continue
        j = rows[q]
        for p in range(indptr[j], indptr[j + 1]):
            r = pos[indices[p]]
            v = data[p]
            for c in range(m):
                y[r, c] -= v * y[q, c]
    for q in range(nr):
        sq = scale[rows[q]]
        for c in range(m):
            w[q, c] = y[q, c] * sq


@numba.njit(cache=True, parallel=True)
def _forward_tiles(indptr, indices, data, scale, rows, rptr, src, cptr, vals, vptr, tiles, n,
                   threads):
    """:func:`_forward_tile` of the tiles ``tiles``, in threads.

    Tile ``t``: rows ``rows[rptr[t]:rptr[t + 1]]``, sources ``src[cptr[t]:cptr[t + 1]]``,
    values ``vals[vptr[t]:vptr[t + 1]]`` (row-major, zero on entry).
    """
    for h in numba.prange(threads):
        pos = np.empty(n, dtype=np.int64)
        for q in range(h, tiles.shape[0], threads):
            t = tiles[q]
            r = rows[rptr[t] : rptr[t + 1]]
            c = src[cptr[t] : cptr[t + 1]]
            w = vals[vptr[t] : vptr[t + 1]].reshape((r.shape[0], c.shape[0]))
            _forward_tile(indptr, indices, data, scale, r, c, pos, w)


@numba.njit(cache=True)
def _tile_gram(ra, wa, rb, wb, out):
    """``out[i, j] = sum_k wa[k, i] wb[k, j]`` over the rows ``ra`` and ``rb`` share, ascending.

    Every entry is one running sum over the rows in ascending order, so it is a function of
    its two columns only: a row that is not on both columns' paths adds an exact zero (and
    is skipped where the first column's values are zero), and which other columns share the
    tiles does not change a bit. ``sum_k wa[k, i] wb[k, j]`` and ``sum_k wb[k, j] wa[k, i]``
    are the same products in the same order: the entries are symmetric to the last bit.
    Four shared rows go per pass over ``out`` (the same sums, in the same order, as one row
    at a time: 25 % faster). ``out`` is zero on entry.
    """
    na = wa.shape[1]
    nb = wb.shape[1]
    pk = np.empty(min(ra.shape[0], rb.shape[0]), dtype=np.int64)
    qk = np.empty_like(pk)
    m = 0
    p = 0
    q = 0
    while p < ra.shape[0] and q < rb.shape[0]:
        if ra[p] < rb[q]:
            p += 1
        elif ra[p] > rb[q]:
            q += 1
        else:
            pk[m] = p
            qk[m] = q
            m += 1
            p += 1
            q += 1
    k = 0
    while k + 4 <= m:
        p0, p1, p2, p3 = pk[k], pk[k + 1], pk[k + 2], pk[k + 3]
        q0, q1, q2, q3 = qk[k], qk[k + 1], qk[k + 2], qk[k + 3]
        for i in range(na):
            a0, a1, a2, a3 = wa[p0, i], wa[p1, i], wa[p2, i], wa[p3, i]
            if a0 == 0.0 and a1 == 0.0 and a2 == 0.0 and a3 == 0.0:
                continue
            for j in range(nb):
                out[i, j] = (((out[i, j] + a0 * wb[q0, j]) + a1 * wb[q1, j])
                             + a2 * wb[q2, j]) + a3 * wb[q3, j]
        k += 4
    while k < m:
        p0, q0 = pk[k], qk[k]
        for i in range(na):
            a0 = wa[p0, i]
            if a0 != 0.0:
                for j in range(nb):
                    out[i, j] += a0 * wb[q0, j]
        k += 1


@numba.njit(cache=True)
def _pair_block(rows, rptr, vals, vptr, cptr, a, b):
    """The block ``K^-1[DOFs of tile a, DOFs of tile b]`` (:func:`_tile_gram`).

    Tiles as in :func:`_forward_tiles`.
    """
    na, nb = cptr[a + 1] - cptr[a], cptr[b + 1] - cptr[b]
    ra, rb = rows[rptr[a] : rptr[a + 1]], rows[rptr[b] : rptr[b + 1]]
    wa = vals[vptr[a] : vptr[a + 1]].reshape((ra.shape[0], na))
    wb = vals[vptr[b] : vptr[b + 1]].reshape((rb.shape[0], nb))
    block = np.zeros((na, nb))
    _tile_gram(ra, wa, rb, wb, block)
    return block


@numba.njit(cache=True, parallel=True)
def _gram_scatter(rows, rptr, vals, vptr, cptr, row, col, comp, pa, pb, out, threads):
    """The entries of the tile pairs ``(pa[q], pb[q])`` (:func:`_pair_block`) into ``out``.

    Tiles as in :func:`_forward_tiles`. For every two columns ``i, j`` of a pair (of all
    tiles' columns, ``cptr``), ``v = K^-1[DOF i, DOF j]`` goes to
    ``out[row[i], col[j], comp[i]]`` and ``out[row[j], col[i], comp[j]]`` where neither
    index is -1: with ``row`` a source's place, ``col`` a target's and ``comp`` 0 a
    (sources, targets, 1) matrix (:meth:`ForwardPaths.entries`); with ``row`` a node's row,
    ``col = 2 row + comp`` its DOF's column and ``comp`` the DOF's component the compiled
    run's column store (row = source node, column = target DOF, last axis = source
    component; :meth:`ForwardPaths.node_rows_into`). Each unordered pair of columns is one
    block's, in one thread, with one value: ``out`` does not depend on the thread count.
    """
    for h in numba.prange(threads):
        for q in range(h, pa.shape[0], threads):
            a, b = pa[q], pb[q]
            block = _pair_block(rows, rptr, vals, vptr, cptr, a, b)
            for i in range(block.shape[0]):
                ri, ci, ki = row[cptr[a] + i], col[cptr[a] + i], comp[cptr[a] + i]
                for j in range(block.shape[1]):
                    rj, cj, kj = row[cptr[b] + j], col[cptr[b] + j], comp[cptr[b] + j]
                    if ri >= 0 and cj >= 0:
                        out[ri, cj, ki] = block[i, j]
                    if rj >= 0 and ci >= 0:
                        out[rj, ci, kj] = block[i, j]


@numba.njit(cache=True)
def _solve_columns(indptr, indices, data, d, f, row_of):
    """Fields ``u`` (N, k) of full-length forces ``f`` (N, k): ``L^-T D^-1 L^-1`` in between.

    ``row_of[g]``: the factor's row of DOF ``g`` (-1: fixed, its force ignored, its
    displacement zero). ``L``: the strictly lower part of the unit lower factor (CSC). The
    forward solve ``L y = b`` visits only the rows a right-hand side reaches (a needle's nodal
    forces reach a few percent of them) and updates only the columns whose pivot is not zero,
    so that every column's arithmetic is the one it has alone; then the backward solve
    ``L^T x = D^-1 y`` on every row (the whole field). Each column's result is the same
    numbers whatever other columns are solved with it.
    """
    n = indptr.shape[0] - 1
    m = f.shape[1]
    y = np.zeros((n, m))
    for g in range(f.shape[0]):
        r = row_of[g]
        if r >= 0:
            for c in range(m):
                y[r, c] = f[g, c]
    live = np.empty(m, dtype=np.int64)
    for j in range(n):
        nl = 0
        for c in range(m):
            if y[j, c] != 0.0:
                live[nl] = c
                nl += 1
        if nl == 0:
            continue
        for p in range(indptr[j], indptr[j + 1]):
            i = indices[p]
            v = data[p]
            for q in range(nl):
                c = live[q]
                y[i, c] -= v * y[j, c]
    x = np.empty((n, m))
    if m == 1:  # the same arithmetic with a scalar sum (the loops below cost twice on one)
        for k in range(n - 1, -1, -1):
            a = y[k, 0] / d[k]
            for p in range(indptr[k], indptr[k + 1]):
                a -= data[p] * x[indices[p], 0]
            x[k, 0] = a
        return _to_dofs(x, row_of, f.shape[0])
    acc = np.empty(m)
    for k in range(n - 1, -1, -1):
        dk = d[k]
        for c in range(m):
            acc[c] = y[k, c] / dk
        for p in range(indptr[k], indptr[k + 1]):
            i = indices[p]
            v = data[p]
            for c in range(m):
                acc[c] -= v * x[i, c]
        for c in range(m):
            x[k, c] = acc[c]
    return _to_dofs(x, row_of, f.shape[0])


@numba.njit(cache=True, parallel=True)
def _solve_groups(indptr, indices, data, d, f, row_of, starts):
    """:func:`_solve_columns` of the column groups ``f[:, starts[g]:starts[g + 1]]``, in threads.

    Each group is solved alone (its own work arrays), so every column is the same numbers as
    :func:`_solve_columns` gives it in any group.
    """
    u = np.empty(f.shape)
    for g in numba.prange(starts.shape[0] - 1):
        c0, c1 = starts[g], starts[g + 1]
        u[:, c0:c1] = _solve_columns(indptr, indices, data, d,
                                     np.ascontiguousarray(f[:, c0:c1]), row_of)
    return u


@numba.njit(cache=True)
def _to_dofs(x, row_of, n_dofs):
    """The fields ``x`` (n, k), in the factor's order, on the full DOFs (fixed ones: zero)."""
    m = x.shape[1]
    u = np.zeros((n_dofs, m))
    for g in range(n_dofs):
        r = row_of[g]
        if r >= 0:
            for c in range(m):
                u[g, c] = x[r, c]
    return u


@numba.njit(cache=True)
def _drop_diagonal(indptr, indices, data):
    """The CSC arrays of a lower triangle without the entries on or above the diagonal."""
    n = indptr.shape[0] - 1
    new_ptr = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        kept = 0
        for p in range(indptr[j], indptr[j + 1]):
            if indices[p] > j:
                kept += 1
        new_ptr[j + 1] = new_ptr[j] + kept
    new_idx = np.empty(new_ptr[n], dtype=indices.dtype)
    new_val = np.empty(new_ptr[n])
    q = 0
    for j in range(n):
        for p in range(indptr[j], indptr[j + 1]):
            if indices[p] > j:
                new_idx[q] = indices[p]
                new_val[q] = data[p]
                q += 1
    return new_ptr, new_idx, new_val


def strictly_lower(low) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(indptr, indices, data)`` of a CSC lower triangle without its diagonal.

    The entries keep their order within each column (a solve's sums over a column then run
    in the factor's order).
    """
    return _drop_diagonal(np.asarray(low.indptr, dtype=np.int64), np.asarray(low.indices),
                          np.asarray(low.data, dtype=np.float64))


def solve_groups(k: int, threads: int, n: int = 0) -> np.ndarray:
    """Bounds (g + 1,) of the column groups a solve of ``k`` fields runs in ``threads`` threads.

    Up to :data:`SOLVE_BLOCK` fields stay one group. More: a multiple of ``threads`` groups of
    at most ``max(SOLVE_BLOCK, SOLVE_CACHE_BYTES // (8 n threads))`` columns (``n``: the
    factor's rows; 0: :data:`SOLVE_BLOCK` columns), sizes within one of each other: as few
    groups as keep every thread's backward-sweep fields in the cache together. Measured on a
    run's 45-48 real checked states (medians of 9-15, session 19): at ``accurate`` (20,258
    rows) 48 fields in 2 groups 13.7-14.1 ms against 18.5-19.9 ms in 4 groups of 12 (one
    group 21.4-26.5 ms); at ``reference`` (79,838 rows, groups of at most 16) 40 fields in two
    groups of 20 86 ms against 52 ms for 32 in two groups of 16: past the cache, a column
    costs twice. Every column is the same numbers in any group (:func:`_solve_groups`).
    """
    groups = -(-k // SOLVE_BLOCK)
    if groups > 1:
        threads = max(int(threads), 1)
        most = max(SOLVE_BLOCK, SOLVE_CACHE_BYTES // (8 * max(int(n), 1) * threads)
                   if n else SOLVE_BLOCK)
        groups = min(-(-k // (most * threads)) * threads, k)
    return np.linspace(0, k, max(groups, 1) + 1).round().astype(np.int64)


class SparseInverse:
    """Entries of ``K_ff^-1`` on chosen DOFs from the model's factorization, without full solves.

    The static factorization is SuperLU's in symmetric mode (:func:`.fem.spd_splu`: one
    permutation ``P`` for rows and columns, diagonal pivots), so ``P^T K_ff P = L D L^T`` with
    ``U = D L^T``, and ``K^-1[r, s] = (L^-T D^-1 L^-1)[p_r, p_s] = w_r . w_s`` with
    ``w_s = D^-1/2 L^-1 e_{p_s}``: forward solves only, each on its source's reach in the
    graph of ``L`` (:class:`ForwardPaths`; symmetric to the last bit and a function of the
    pair of DOFs alone). It holds a copy of ``L``. :meth:`of` returns None when the
    factorization is not of that form (a low-rank-updated solver, differing permutations, or
    a check entry off by > 1e-9).
    """

    def __init__(self, model, solver, d: np.ndarray) -> None:
        # solver: model.static_solver(); d: the diagonal of its U (D), which :meth:`of` checked
        lu = solver.lu
        # ``L`` without its unit diagonal (every kernel here reads only ``L_ik``, ``i > k``)
        self.indptr, self.indices, self.data = strictly_lower(lu.L.tocsc())
        self.d = np.ascontiguousarray(d, dtype=np.float64)
        self.n = int(self.indptr.size - 1)
        self.perm = np.asarray(lu.perm_c, dtype=np.int64)
        red = np.full(model.n_dofs, -1, dtype=np.int64)
        red[model.free_dofs] = np.arange(len(model.free_dofs))
        self.reduced = red  # full DOF -> row of K_ff (-1: fixed)
        # full DOF -> its row of L (-1: fixed)
        self.row_of = np.where(red >= 0, self.perm[np.maximum(red, 0)], -1).astype(np.int64)
        self.scale = 1.0 / np.sqrt(self.d)  # D^-1/2 (d > 0: checked by :meth:`of`)
        self.mark = np.zeros(self.n, dtype=np.bool_)  # work array of ForwardPaths.add
        self.postorder = _postorder(self.indptr, self.indices)  # how ForwardPaths sorts

    @classmethod
    def of(cls, model) -> "SparseInverse | None":
        """The sparse inverse of ``model``'s static factorization, or None (see the class)."""
        solver = model.static_solver()
        lu = getattr(solver, "lu", None)
        if (lu is None or getattr(solver, "capacitance", None) is not None
                or not np.array_equal(lu.perm_r, lu.perm_c)):
            return None
        d = lu.U.diagonal()  # once: each diagonal() scans U's entries (10 ms at reference)
        if not np.all(d > 0.0):
            return None
        out = cls(model, solver, d)
        free = np.asarray(model.free_dofs)
        probe = free[[0, len(free) // 2, len(free) - 1]]
        rhs = np.zeros((model.n_dofs, probe.size))
        rhs[probe, np.arange(probe.size)] = 1.0
        targets = free[:: max(1, len(free) // 64)]
        direct = np.asarray(model.solve_static(rhs))[targets]
        entries = out.entries(probe, targets)
        if not np.allclose(entries, direct, rtol=0.0, atol=1e-9 * np.abs(direct).max()):
            return None
        return out

    def nbytes(self) -> int:
        """Bytes of the arrays it holds (the copy of ``L`` above all)."""
        arrays = (self.indptr, self.indices, self.data, self.d, self.scale, self.perm,
                  self.reduced, self.row_of, self.mark, self.postorder)
        return int(sum(a.nbytes for a in arrays))

    def entries(self, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """``K^-1`` (len(targets), len(sources)) [m/N] between full DOFs (fixed ones: zero).

        The entries of :class:`ForwardPaths` (of these DOFs alone): ``entries(a, b)`` is
        ``entries(b, a).T`` to the last bit, and each entry the same numbers whatever the
        other DOFs asked with it.
        """
        paths = ForwardPaths(self)
        paths.add(sources)
        paths.add(targets)
        return paths.entries(sources, targets)

    def solve(self, force: np.ndarray) -> np.ndarray:
        """Static fields ``u = K_ff^-1 f`` (n_dofs, k) [m] of full-length forces (n_dofs, k) [N].

        A 1-D force gives a 1-D field. The forces on fixed DOFs are ignored and their
        displacements are zero, as in ``model.solve_static``, which it agrees with to a few
        1e-15 relative. The forward solve visits only the rows the forces reach
        (:func:`_solve_columns`): for a needle's nodal forces ~5 % of them at ``accurate``. 16
        such fields cost 0.55 of SuperLU's solve at ``accurate`` and 0.45 at ``reference``;
        one field about as much as SuperLU's. More than 16 fields are solved in groups in
        numba's threads, as few as keep each thread's fields in the cache (:func:`solve_groups`:
        48 fields at ``accurate`` in two groups 14 ms, in four of 12 19 ms, in one 21-27 ms,
        session 19; at ``reference`` groups of at most 16, 48 fields 176 → 114 ms in threads,
        session 15). Each column is the same
        numbers whatever other columns are solved with it and in any thread: a field is a
        function of its own forces only.

        Raises
        ------
        NeedlePlannerError
            ``force`` not finite or not of ``n_dofs`` rows.
        """
        f = np.asarray(force, dtype=np.float64)
        one = f.ndim == 1
        f2 = f[:, None] if one else f
        if f2.ndim != 2 or f2.shape[0] != self.reduced.shape[0] or not np.all(np.isfinite(f2)):
            raise NeedlePlannerError("force", f.shape,
                                     f"need finite ({self.reduced.shape[0]}, ...) force")
        starts = solve_groups(f2.shape[1], numba.get_num_threads(), self.n)
        f2 = np.ascontiguousarray(f2)
        if starts.size == 2:  # one group: no threads
            u = _solve_columns(self.indptr, self.indices, self.data, self.d, f2, self.row_of)
        else:
            with PARALLEL_CALL:
                u = _solve_groups(self.indptr, self.indices, self.data, self.d, f2,
                                  self.row_of, starts)
        return u[:, 0] if one else u


class ForwardPaths:
    """The forward solves ``w_s = D^-1/2 L^-1 e_{p_s}`` of a set of DOFs: ``K^-1`` among them.

    ``K^-1[t, s] = sum_k w_t[k] w_s[k]`` (:class:`SparseInverse`); ``w_s`` is not zero only on
    the reach of ``p_s`` in the graph of ``L`` (its path to the root of the elimination
    tree), so the sum runs over the rows two paths share. The DOFs are held in tiles of
    :data:`TILE` (sorted in a postorder of that tree, so that a tile's paths overlap), each
    with the sorted union of its columns' reaches and the dense values there
    (:func:`_forward_tile`); a pair of tiles gives a block of entries (:func:`_tile_gram`),
    written where they are asked (:func:`_gram_scatter`). Each entry is one running
    sum over the shared rows in ascending order: symmetric to the last bit, and a function
    of its two DOFs alone, whatever tiles they are in, what was added before or evicted
    since (a column store built in another order holds the same numbers). Per pair of
    DOFs it costs their shared path; on the default scene at ``reference`` (the store's 3,246
    DOFs) the forward solves take 0.4 s and the pairs of tiles 0.5 s in two threads, against
    1.8 s for the forward and backward solves it replaced (session 14).
    """

    def __init__(self, inverse: SparseInverse, reserve_bytes: int = 0) -> None:
        # reserve_bytes: the values' buffer is allocated that large when it first grows (numpy's
        # empty is mapped lazily: untouched room costs nothing), so it does not grow by copies
        self.inverse = inverse
        self.reserve_bytes = max(int(reserve_bytes), 0)
        n_full = inverse.row_of.shape[0]
        self.tile = np.full(n_full, -1, dtype=np.int64)  # full DOF -> its tile (-1: none)
        self._clear()

    def _clear(self) -> None:
        """No tile (the DOF maps emptied too)."""
        self.tile[:] = -1
        self.dofs = np.zeros(0, dtype=np.int64)  # every tile's columns' full DOFs, in order
        self.cptr = np.zeros(1, dtype=np.int64)  # tile t's columns: cptr[t] : cptr[t + 1]
        self.rptr = np.zeros(1, dtype=np.int64)  # its rows: rows[rptr[t] : rptr[t + 1]]
        self.vptr = np.zeros(1, dtype=np.int64)  # its values (row-major): vals[vptr...]
        self._rows = np.zeros(0, dtype=np.int64)  # buffers, grown by doubling
        self._vals = np.zeros(0)

    @property
    def n_tiles(self) -> int:
        """Tiles held."""
        return int(self.cptr.size - 1)

    def tile_dofs(self, t: int) -> np.ndarray:
        """The full DOFs of tile ``t``'s columns."""
        return self.dofs[self.cptr[t] : self.cptr[t + 1]]

    @property
    def nbytes(self) -> int:
        """Bytes held: the tiles' values and rows and the maps.

        The buffers' room beyond their used part is not counted: allocated by ``np.empty``
        (mapped lazily) and never written until used, it takes no memory.
        """
        arrays = (self.dofs, self.cptr, self.rptr, self.vptr, self.tile)
        return int(8 * (self.rptr[-1] + self.vptr[-1]) + sum(a.nbytes for a in arrays))

    def column_bytes(self) -> float:
        """Mean bytes of one held column's forward solve (its values and its tile's rows).

        What one more DOF's path costs, about (0 with none held); the maps and the buffers'
        room are not in it (:attr:`nbytes` has them).
        """
        n = int(self.dofs.size)
        return 8.0 * (float(self.rptr[-1]) + float(self.vptr[-1])) / n if n else 0.0

    def add(self, dofs: np.ndarray) -> None:
        """Solve forward from every DOF of ``dofs`` not held yet (fixed ones: zero columns)."""
        dofs = np.unique(np.asarray(dofs, dtype=np.int64))
        new = dofs[self.tile[dofs] < 0]
        if new.size == 0:
            return
        inv = self.inverse
        rows_new = inv.row_of[new]
        key = np.where(rows_new >= 0, inv.postorder[np.maximum(rows_new, 0)], -1)
        new = new[np.argsort(key, kind="stable")]
        first = self.n_tiles
        parts, reaches = [], []
        for c0 in range(0, new.size, TILE):
            part = new[c0 : c0 + TILE]
            s = inv.row_of[part]
            _mark_reach(inv.indptr, inv.indices, s[s >= 0], inv.mark)
            r = np.flatnonzero(inv.mark)
            inv.mark[r] = False
            parts.append(part)
            reaches.append(r)
        widths = np.array([p.size for p in parts], dtype=np.int64)
        heights = np.array([r.size for r in reaches], dtype=np.int64)
        r_used, v_used = int(self.rptr[-1]), int(self.vptr[-1])
        self._rows = _room(self._rows, r_used, int(heights.sum()))
        self._vals = _room(self._vals, v_used, int((heights * widths).sum()),
                           self.reserve_bytes // 8)
        self._rows[r_used : r_used + heights.sum()] = np.concatenate(reaches)
        self._vals[v_used : v_used + (heights * widths).sum()] = 0.0
        for t, part in enumerate(parts):
            self.tile[part] = first + t
        self.dofs = np.concatenate([self.dofs] + parts)
        self.cptr = np.concatenate([self.cptr, self.cptr[-1] + np.cumsum(widths)])
        self.rptr = np.concatenate([self.rptr, r_used + np.cumsum(heights)])
        self.vptr = np.concatenate([self.vptr, v_used + np.cumsum(heights * widths)])
        with PARALLEL_CALL:
            _forward_tiles(inv.indptr, inv.indices, inv.data, inv.scale, self._rows, self.rptr,
                           inv.row_of[self.dofs], self.cptr, self._vals, self.vptr,
                           np.arange(first, self.n_tiles, dtype=np.int64), inv.n,
                           numba.get_num_threads())

    def keep(self, dofs: np.ndarray) -> None:
        """Drop every column whose DOF is not in ``dofs`` (no solve; empty tiles go).

        A tile keeps only the rows where a kept column is not zero: a tile whose columns go
        but one would otherwise hold the whole union of its old columns' reaches for it (after
        many evictions the store's estimate of a new node's paths, their mean per column, grew
        from ~13 KB to ~350 KB a DOF at ``reference`` and sent every run to the interpreted
        loop, session 15). The entries do not change: a dropped row adds exact zeros.
        """
        keep = np.zeros(self.tile.shape[0], dtype=bool)
        keep[np.asarray(dofs, dtype=np.int64)] = True
        tiles = []
        for t in range(self.n_tiles):
            part = self.tile_dofs(t)
            kept = keep[part]
            if kept.any():
                rows = self._rows[self.rptr[t] : self.rptr[t + 1]]
                vals = self._vals[self.vptr[t] : self.vptr[t + 1]].reshape(rows.size, part.size)
                sub = vals[:, kept]
                live = np.any(sub != 0.0, axis=1)
                tiles.append((part[kept], rows[live], np.ascontiguousarray(sub[live]).ravel()))
        self._clear()
        for t, (part, _, _) in enumerate(tiles):
            self.tile[part] = t
        if tiles:
            self.dofs = np.concatenate([p for p, _, _ in tiles])
            self.cptr = np.concatenate([[0], np.cumsum([p.size for p, _, _ in tiles])])
            self.rptr = np.concatenate([[0], np.cumsum([r.size for _, r, _ in tiles])])
            self.vptr = np.concatenate([[0], np.cumsum([v.size for _, _, v in tiles])])
            self._rows = np.concatenate([r for _, r, _ in tiles])
            self._vals = np.concatenate([v for _, _, v in tiles])

    def entries(self, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """``K^-1`` (len(targets), len(sources)) [m/N] between held DOFs.

        The blocks of every pair of a source's tile and a target's tile, each pair once (a
        block and its transpose are the same numbers), in numba's threads.

        Raises
        ------
        NeedlePlannerError
            A DOF not held (:meth:`add` it first).
        """
        sources = np.asarray(sources, dtype=np.int64)
        targets = np.asarray(targets, dtype=np.int64)
        ts, tt = self.tile[sources], self.tile[targets]
        if np.any(ts < 0) or np.any(tt < 0):
            raise NeedlePlannerError("dofs", "not held", "add the DOFs before their entries")
        us, ut = np.unique(sources), np.unique(targets)
        if us.size < sources.size or ut.size < targets.size:  # repeated DOFs: once each
            full = self.entries(us, ut)
            return full[np.ix_(np.searchsorted(ut, targets), np.searchsorted(us, sources))]
        n_full = self.tile.shape[0]
        pos_s = np.full(n_full, -1, dtype=np.int64)
        pos_s[sources] = np.arange(sources.size)
        pos_t = np.full(n_full, -1, dtype=np.int64)
        pos_t[targets] = np.arange(targets.size)
        out = np.zeros((sources.size, targets.size, 1))
        self._scatter(np.unique(ts), np.unique(tt), pos_s[self.dofs], pos_t[self.dofs],
                      np.zeros_like(self.dofs), out)
        return np.ascontiguousarray(out[:, :, 0].T)

    def _scatter(self, tiles_a: np.ndarray, tiles_b: np.ndarray, row: np.ndarray,
                 col: np.ndarray, comp: np.ndarray, out: np.ndarray) -> None:
        """:func:`_gram_scatter` of the pairs of a tile of ``tiles_a`` and one of ``tiles_b``.

        Each unordered pair once, in numba's threads.
        """
        a, b = np.meshgrid(tiles_a, tiles_b, indexing="ij")
        pairs = np.unique(np.stack([np.minimum(a, b).ravel(), np.maximum(a, b).ravel()]),
                          axis=1)
        with PARALLEL_CALL:
            _gram_scatter(self._rows, self.rptr, self._vals, self.vptr, self.cptr, row, col,
                          comp, np.ascontiguousarray(pairs[0]), np.ascontiguousarray(pairs[1]),
                          out, numba.get_num_threads())

    def node_rows_into(self, sources: np.ndarray, out: np.ndarray, slot: np.ndarray) -> None:
        """Write ``K^-1`` between the sources' tiles and every tile into a store of node rows.

        ``out`` (rows, 2 * rows, 2): row ``slot[node]`` of a node holds ``K^-1[t, 2 node + a]``
        at ``[slot[node], 2 slot[t // 2] + t % 2, a]`` (the compiled run's column store). Both
        orders of every pair are written straight from the blocks (:func:`_gram_scatter`):
        the new nodes' rows and the old rows' new columns, with no intermediate matrix. Every
        held DOF's node needs a row (``slot >= 0``).

        Raises
        ------
        NeedlePlannerError
            A source not held, or a held DOF whose node has no row.
        """
        sources = np.asarray(sources, dtype=np.int64)
        ts = self.tile[sources]
        node_slot = np.asarray(slot, dtype=np.int64)[self.dofs // 2]
        if np.any(ts < 0) or np.any(node_slot < 0):
            raise NeedlePlannerError("dofs", "not held or without a row",
                                     "add the sources and give every held node a row")
        comp = self.dofs % 2
        self._scatter(np.unique(ts), np.arange(self.n_tiles), node_slot, 2 * node_slot + comp,
                      comp, out)


def _room(buf: np.ndarray, used: int, extra: int, reserve: int = 0) -> np.ndarray:
    """``buf`` with room for ``extra`` more entries after its first ``used``.

    Grown to ``reserve`` entries at once when that holds them (a copy into a larger buffer
    took 0.08 s of a request at ``accurate``, session 17), else by doubling (also where the
    system will not reserve that much: ``MemoryError``).
    """
    if used + extra <= buf.size:
        return buf
    size = max(used + extra, 2 * buf.size)
    grown = reserved((max(size, reserve),), (size,), buf.dtype)
    grown[:used] = buf[:used]
    return grown


def reserved(shape: tuple[int, ...], fallback: tuple[int, ...], dtype=np.float64, *,
             zeros: bool = False) -> np.ndarray:
    """A buffer of ``shape``, or of ``fallback`` where the system will not reserve that much.

    A large ``np.empty`` or ``np.zeros`` is mapped lazily: its untouched room costs no memory,
    so a store can be reserved at its cap and never grow by copies (session 17). Where the
    system refuses the reservation (``MemoryError``: strict overcommit) the smaller
    ``fallback`` is returned and the caller grows as it needs.
    """
    make = np.zeros if zeros else np.empty
    try:
        return make(shape, dtype=dtype)
    except MemoryError:
        return make(fallback, dtype=dtype)
