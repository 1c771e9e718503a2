"""Entries of a tissue model's inverse stiffness from its sparse factorization.

The compliance columns a needle insertion needs (:class:`~.insertion.NeedleSimulator`'s column
store) are entries of ``K_ff^-1`` between the DOFs the needle touches. A full solve per
column costs a forward and a backward substitution over the whole factor; with SuperLU's
symmetric-mode factorization (:func:`.fem.spd_splu`) ``P^T K_ff P = L D L^T``, so one entry
needs only the forward solve from its source and the part of the backward solve on the
rows the target reads (its reach in the graph of ``L``: its ancestors in the elimination
tree when ``L``'s pattern is the symbolic one). :class:`SparseInverse` does that in numba for
blocks of sources (about 1/5 of a full solve per column on the default scene at
``reference``), checked against full solves when it is built. The blocks of sources are
shared among numba's threads (``NUMBA_NUM_THREADS``, default: the cores): the entries are the
same numbers whatever the thread count (each block's arithmetic is one thread's, in one order).
:meth:`SparseInverse.solve` gives whole fields the same way (the whole-field checks of a large
model's compiled runs): a forward solve from the forces, a backward solve on every row.
"""

from __future__ import annotations

import numba
import numpy as np

from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.parallel import PARALLEL_CALL

#: sources per block of :func:`_inverse_entries` (each column of ``L`` is read once per block)
BLOCK = 16
#: right-hand sides per call of :func:`_solve_columns` (its work arrays stay in cache)
SOLVE_BLOCK = 16


@numba.njit(cache=True)
def _mark_reach(indptr, indices, targets, mark):
    """Mark ``targets`` and every row their backward solve reads (stops at marked ones).

    The backward solve ``x_k = y_k / d_k - sum_{i > k} L_ik x_i`` reads ``x_i`` for every
    stored ``L_ik`` below the diagonal, so the rows a target needs are its reach in the graph
    of ``L``'s columns (depth-first). That is the target's ancestors in the elimination tree
    when ``L``'s stored pattern is its symbolic one; it is not when entries are missing from it
    (the regular square mesh: ~10 % of columns), where walking a tree misses rows.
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
def _entries_of_blocks(indptr, indices, data, d, sources, ancestors, targets, n, first_block,
                       block_stride, out):
    """:func:`_inverse_entries` for the blocks ``first_block, first_block + block_stride, ...``.

    Fills those blocks' columns of ``out`` with its own work arrays (one call per thread).
    """
    nb = BLOCK
    y = np.zeros((n, nb))
    x = np.zeros((n, nb))
    acc = np.zeros(nb)
    for c0 in range(first_block * nb, sources.shape[0], block_stride * nb):
        c1 = min(c0 + nb, sources.shape[0])
        y[:, :] = 0.0
        first = n
        for c in range(c0, c1):
            if sources[c] >= 0:
                y[sources[c], c - c0] = 1.0
                first = min(first, sources[c])
        for j in range(first, n):
            nonzero = False
            for b in range(c1 - c0):
                if y[j, b] != 0.0:
                    nonzero = True
                    break
            if not nonzero:
                continue
            for p in range(indptr[j], indptr[j + 1]):
                i = indices[p]
                if i > j:
                    v = data[p]
                    for b in range(c1 - c0):
                        y[i, b] -= v * y[j, b]
        for q in range(ancestors.shape[0]):
            k = ancestors[q]
            for b in range(c1 - c0):
                acc[b] = y[k, b] / d[k]
            for p in range(indptr[k], indptr[k + 1]):
                i = indices[p]
                if i > k:
                    v = data[p]
                    for b in range(c1 - c0):
                        acc[b] -= v * x[i, b]
            for b in range(c1 - c0):
                x[k, b] = acc[b]
        for t in range(targets.shape[0]):
            if targets[t] >= 0:
                for c in range(c0, c1):
                    out[t, c] = x[targets[t], c - c0]


@numba.njit(cache=True, parallel=True)
def _inverse_entries(indptr, indices, data, d, sources, ancestors, targets, n, threads):
    """``X[t, c] = (L^-T D^-1 L^-1)[targets[t], sources[c]]`` (index -1: zero row/column).

    ``L`` (CSC, unit lower triangle, the diagonal skipped) and ``d`` from ``A = L D L^T``: a
    forward solve from the sources' unit vectors (only the rows they reach are visited) and a
    backward solve on ``ancestors`` (descending), the rows the targets' values read
    (:func:`_mark_reach`). The sources go in blocks of :data:`BLOCK` so that each column of
    ``L`` is read once per block; the blocks are shared among ``threads`` threads (each
    block's columns are computed by one thread, in the same order of operations whatever the
    thread count: the entries do not depend on it).
    """
    out = np.zeros((targets.shape[0], sources.shape[0]))
    blocks = (sources.shape[0] + BLOCK - 1) // BLOCK
    workers = max(1, min(threads, blocks))
    for w in numba.prange(workers):
        _entries_of_blocks(indptr, indices, data, d, sources, ancestors, targets, n, w,
                           workers, out)
    return out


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


class SparseInverse:
    """Entries of ``K_ff^-1`` on chosen DOFs from the model's factorization, without full solves.

    The static factorization is SuperLU's in symmetric mode (:func:`.fem.spd_splu`: one
    permutation ``P`` for rows and columns, diagonal pivots), so ``P^T K_ff P = L D L^T`` with
    ``U = D L^T``, and ``K^-1[r, s] = (L^-T D^-1 L^-1)[p_r, p_s]``: a forward solve from the
    source and a backward solve restricted to the rows the targets read (:func:`_mark_reach`,
    :func:`_inverse_entries`). On the default scene at ``reference`` one column costs about
    1/5 of a full solve (0.35 ms against 1.7 ms). It holds a copy of ``L``. :meth:`of`
    returns None when the factorization is not of that form (a low-rank-updated solver,
    differing permutations, or a check column off by > 1e-9).
    """

    def __init__(self, model, solver) -> None:  # solver: model.static_solver()
        lu = solver.lu
        # ``L`` without its unit diagonal (every kernel here reads only ``L_ik``, ``i > k``)
        self.indptr, self.indices, self.data = strictly_lower(lu.L.tocsc())
        self.d = np.ascontiguousarray(lu.U.diagonal())
        self.n = int(self.indptr.size - 1)
        self.perm = np.asarray(lu.perm_c, dtype=np.int64)
        red = np.full(model.n_dofs, -1, dtype=np.int64)
        red[model.free_dofs] = np.arange(len(model.free_dofs))
        self.reduced = red  # full DOF -> row of K_ff (-1: fixed)
        # full DOF -> its row of L (-1: fixed)
        self.row_of = np.where(red >= 0, self.perm[np.maximum(red, 0)], -1).astype(np.int64)
        self.mark = np.zeros(self.n, dtype=np.bool_)
        self.ancestors = np.zeros(0, dtype=np.int64)

    @classmethod
    def of(cls, model) -> "SparseInverse | None":
        """The sparse inverse of ``model``'s static factorization, or None (see the class)."""
        solver = model.static_solver()
        lu = getattr(solver, "lu", None)
        if (lu is None or getattr(solver, "capacitance", None) is not None
                or not np.array_equal(lu.perm_r, lu.perm_c)):
            return None
        out = cls(model, solver)
        free = np.asarray(model.free_dofs)
        probe = free[[0, len(free) // 2, len(free) - 1]]
        rhs = np.zeros((model.n_dofs, probe.size))
        rhs[probe, np.arange(probe.size)] = 1.0
        targets = free[:: max(1, len(free) // 64)]
        direct = np.asarray(model.solve_static(rhs))[targets]
        entries = out.entries(probe, targets)
        out.mark[:] = False  # the check's ancestors are not the store's
        out.ancestors = np.zeros(0, dtype=np.int64)
        if not np.allclose(entries, direct, rtol=0.0, atol=1e-9 * np.abs(direct).max()):
            return None
        return out

    def nbytes(self) -> int:
        """Bytes of the arrays it holds (the copy of ``L`` above all)."""
        arrays = (self.indptr, self.indices, self.data, self.d, self.perm, self.reduced,
                  self.row_of, self.mark, self.ancestors)
        return int(sum(a.nbytes for a in arrays))

    def entries(self, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """``K^-1`` (len(targets), len(sources)) [m/N] between full DOFs (fixed ones: zero)."""
        src = self.row_of[np.asarray(sources, dtype=np.int64)]
        tgt = self.row_of[np.asarray(targets, dtype=np.int64)]
        fresh = tgt[tgt >= 0]
        if np.any(~self.mark[fresh]):
            _mark_reach(self.indptr, self.indices, fresh, self.mark)
            self.ancestors = np.ascontiguousarray(np.flatnonzero(self.mark)[::-1])
        with PARALLEL_CALL:
            return _inverse_entries(self.indptr, self.indices, self.data, self.d, src,
                                    self.ancestors, tgt, self.n, numba.get_num_threads())

    def solve(self, force: np.ndarray) -> np.ndarray:
        """Static fields ``u = K_ff^-1 f`` (n_dofs, k) [m] of full-length forces (n_dofs, k) [N].

        A 1-D force gives a 1-D field. The forces on fixed DOFs are ignored and their
        displacements are zero, as in ``model.solve_static``, which it agrees with to a few
        1e-15 relative. The forward solve visits only the rows the forces reach
        (:func:`_solve_columns`): for a needle's nodal forces ~5 % of them at ``accurate``. 16
        such fields cost 0.55 of SuperLU's solve at ``accurate`` and 0.45 at ``reference``;
        one field about as much as SuperLU's. Each column is the same numbers whatever other
        columns are solved with it: a field is a function of its own forces only.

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
        u = np.empty(f2.shape)
        for c0 in range(0, f2.shape[1], SOLVE_BLOCK):
            c1 = min(c0 + SOLVE_BLOCK, f2.shape[1])
            u[:, c0:c1] = _solve_columns(self.indptr, self.indices, self.data, self.d,
                                         np.ascontiguousarray(f2[:, c0:c1]), self.row_of)
        return u[:, 0] if one else u
