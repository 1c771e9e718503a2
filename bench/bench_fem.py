"""Benchmark of the tissue FEM: assembly, explicit sub-step, factorization, solve, local changes.

Run from the repository root: ``.venv/bin/python -m bench.bench_fem [--repeats N] [--sizes ...]``.
For Triangle meshes of a 5 cm square of about 1k, 4k, 16k and 64k elements it prints the median
of N repeats (the machine is shared: medians, not means) of

- assembly (``TissueModel.from_mesh``: element kernels, COO -> CSR, supports check),
- one explicit sub-step (numba CSR kernel; one force column and a block of 16),
- the stability limit (element bound; exact ``eigsh``),
- one ``splu`` factorization of K_ff and one solve (default COLAMD and the symmetric mode
  ``fem.spd_splu`` the code uses),
- three ways to keep solves valid after one node moves (``moved_node``): full refactorization,
  low-rank (Woodbury) update of the cached factorization, and condensation onto the changed
  DOFs (Schur complement with a factorization of the rest computed once per needle region),

and the growth exponent of each against the element count (np.polyfit on log-log).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
import triangle

from needle_planner.core import fem
from needle_planner.core import integrators as it
from needle_planner.core.mesh import TissueMesh

SIZE = 0.05  # [m]


def square_mesh(n_target: int) -> TissueMesh:
    """Quality (28 deg) Triangle mesh of the square with about ``n_target`` elements."""
    square = np.array([[0, 0], [SIZE, 0], [SIZE, SIZE], [0, SIZE]], float)
    segs = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    max_area = 1.45 * SIZE * SIZE / n_target
    t = triangle.triangulate({"vertices": square, "segments": segs},
                             f"pq28a{max_area:.12f}")
    nodes, elements = t["vertices"], t["triangles"].astype(np.int64)
    m = elements.shape[0]
    fixed = np.isclose(nodes[:, 1], 0.0) | np.isclose(nodes[:, 0], 0.0) | np.isclose(
        nodes[:, 0], SIZE)
    return TissueMesh(nodes, elements, np.zeros(m, np.int64), ("base",), np.full(m, 60e3),
                      np.full(m, 0.45), np.full(m, 1000.0), np.zeros(m, bool), fixed,
                      np.zeros((0, 2), np.int64), np.zeros(0, bool))


def median_time(fn, repeats: int) -> float:
    """Median wall time [s] of ``fn()`` over ``repeats`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


class Condensed:
    """Solver of K_ff after changes confined to DOFs ``c``: Schur complement onto ``c``.

    Setup (once per region): factorize K_rr (the free DOFs outside c), W = K_rr^-1 K_rc,
    S0 = K_cr W. After a change inside the region only K_cc differs, so S = K_cc - S0 is
    refactored densely (p x p); a solve is one K_rr solve plus small dense work.
    """

    def __init__(self, k_ff, c):
        n = k_ff.shape[0]
        self.c = np.asarray(c)
        self.r = np.setdiff1d(np.arange(n), self.c)
        k_ff = k_ff.tocsr()
        self.k_cr = k_ff[self.c][:, self.r]
        self.lu_rr = fem.spd_splu(k_ff[self.r][:, self.r])
        self.w = self.lu_rr.solve(self.k_cr.T.toarray())
        self.s0 = self.k_cr @ self.w
        self.s_lu = None

    def change(self, k_ff_new):
        k_cc = k_ff_new[self.c][:, self.c].toarray()
        self.s_lu = scipy.linalg.lu_factor(k_cc - self.s0)

    def solve(self, b):
        xr = self.lu_rr.solve(b[self.r])
        xc = scipy.linalg.lu_solve(self.s_lu, b[self.c] - self.k_cr @ xr)
        x = np.empty_like(b)
        x[self.c] = xc
        x[self.r] = xr - self.w @ xc
        return x


def bench_size(n_target: int, repeats: int) -> dict:
    """Timings [s] for one mesh size."""
    mesh = square_mesh(n_target)
    out = {"elements": mesh.n_elements, "dofs": mesh.n_dofs}
    out["assembly"] = median_time(lambda: fem.TissueModel.from_mesh(mesh, "strain", 0.01),
                                  repeats)
    model = fem.TissueModel.from_mesh(mesh, "strain", 0.01)
    out["free_dofs"] = int(model.free_dofs.size)
    out["bound"] = median_time(lambda: it.element_frequency_bound(model), repeats)
    out["eigsh"] = median_time(lambda: it.exact_max_frequency(model), max(1, repeats // 2))
    ex = it.make_integrator(model, "explicit", 0.01)
    out["substeps"] = ex.substeps
    rng = np.random.default_rng(0)
    nf = model.free_dofs.size
    u1, v1, f1 = (rng.normal(size=nf) * 1e-9 for _ in range(3))
    nsub = 50
    out["substep"] = median_time(lambda: ex.advance(u1, v1, f1, nsub), repeats) / nsub
    u16, v16, f16 = (rng.normal(size=(nf, 16)) * 1e-9 for _ in range(3))
    out["substep16"] = median_time(lambda: ex.advance(u16, v16, f16, 10), repeats) / 10
    k_csc = model.K_ff.tocsc()
    out["factorize_colamd"] = median_time(lambda: scipy.sparse.linalg.splu(k_csc), repeats)
    b = rng.normal(size=nf)
    lu_colamd = scipy.sparse.linalg.splu(k_csc)
    out["solve_colamd"] = median_time(lambda: lu_colamd.solve(b), repeats)
    out["factorize"] = median_time(lambda: fem.spd_splu(k_csc), repeats)
    lu = fem.spd_splu(k_csc)
    out["solve"] = median_time(lambda: lu.solve(b), repeats)
    out["fill_ratio"] = (lu_colamd.L.nnz + lu_colamd.U.nnz) / (lu.L.nnz + lu.U.nnz)

    # Local change: move the node nearest the centre by a fraction of an element size.
    node = int(np.argmin(np.sum((mesh.nodes - SIZE / 2) ** 2, axis=1)))
    h = np.sqrt(2.0 * SIZE * SIZE / mesh.n_elements)
    target = mesh.nodes[node] + np.array([0.1, -0.07]) * h
    bare = fem.TissueModel.from_mesh(mesh, "strain", 0.01)  # no cached factorization
    out["patch_K"] = median_time(lambda: bare.moved_node(node, target), repeats)
    moved = bare.moved_node(node, target)
    f_full = model.expand(b)
    u_ref = fem.spd_splu(moved.K_ff).solve(b)

    def refactor():
        return fem.spd_splu(moved.K_ff).solve(b)

    out["refactor+solve"] = median_time(refactor, repeats)
    model.solve_static(f_full)  # cache the parent's factorization
    solver = model._cache["static"]
    touched = np.unique(mesh.elements[np.any(mesh.elements == node, axis=1)])
    changed = np.flatnonzero(np.isin(model.free_dofs,
                                     np.concatenate([2 * touched, 2 * touched + 1])))
    out["changed_dofs"] = int(changed.size)
    out["woodbury_update"] = median_time(lambda: solver.updated(moved.K_ff, changed), repeats)
    wsolver = solver.updated(moved.K_ff, changed)
    out["woodbury_solve"] = median_time(lambda: wsolver.solve(b), repeats)
    err_w = np.abs(wsolver.solve(b) - u_ref).max() / np.abs(u_ref).max()
    out["condense_setup"] = median_time(lambda: Condensed(model.K_ff, changed),
                                        max(1, repeats // 2))
    cond = Condensed(model.K_ff, changed)
    out["condense_update"] = median_time(lambda: cond.change(moved.K_ff), repeats)
    cond.change(moved.K_ff)
    out["condense_solve"] = median_time(lambda: cond.solve(b), repeats)
    err_c = np.abs(cond.solve(b) - u_ref).max() / np.abs(u_ref).max()
    out["err_woodbury"], out["err_condense"] = err_w, err_c
    return out


def main(argv=None) -> None:
    """Run the benchmark and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000, 16000, 64000])
    args = parser.parse_args(argv)
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    print(f"# bench_fem  {time.strftime('%Y-%m-%d %H:%M %Z')}  nproc={os.cpu_count()}  "
          f"cpu={cpu}  python={platform.python_version()}  repeats={args.repeats} (medians)")
    rows = [bench_size(n, args.repeats) for n in args.sizes]
    ms = 1e3
    cols = [("assembly", "assembly"), ("substep", "explicit sub-step"),
            ("substep16", "sub-step 16 cols"), ("bound", "omega bound"), ("eigsh", "eigsh"),
            ("factorize_colamd", "splu COLAMD"), ("solve_colamd", "solve COLAMD"),
            ("factorize", "splu symmetric (used)"), ("solve", "solve symmetric (used)"),
            ("patch_K", "moved_node patch"),
            ("refactor+solve", "refactor+solve"), ("woodbury_update", "Woodbury update"),
            ("woodbury_solve", "Woodbury solve"), ("condense_setup", "condense setup"),
            ("condense_update", "condense update"), ("condense_solve", "condense solve")]
    print("\n| quantity [ms] | " + " | ".join(f"{r['elements']} el" for r in rows)
          + " | growth exponent |")
    print("|---|" + "---:|" * (len(rows) + 1))
    n_el = np.array([r["elements"] for r in rows], float)
    for key, label in cols:
        t = np.array([r[key] for r in rows])
        slope = np.polyfit(np.log(n_el), np.log(t), 1)[0] if len(rows) > 1 else float("nan")
        print(f"| {label} | " + " | ".join(f"{x * ms:.4g}" for x in t) + f" | {slope:.2f} |")
    print("\nLU fill COLAMD / symmetric: "
          + ", ".join(f"{r['elements']} el {r['fill_ratio']:.2f}" for r in rows))
    print("\n| mesh | DOFs | free DOFs | explicit sub-steps per 10 ms | changed DOFs | "
          "Woodbury err | condense err | fastest after one moved node (update + 1 solve) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        costs = {"refactor": r["refactor+solve"],
                 "Woodbury": r["woodbury_update"] + r["woodbury_solve"],
                 "condensation (setup amortized)": r["condense_update"] + r["condense_solve"]}
        with_setup = r["condense_setup"] + r["condense_update"] + r["condense_solve"]
        best = min(costs, key=costs.get)
        best_fresh = min({**costs, "condensation (setup amortized)": with_setup}.items(),
                         key=lambda kv: kv[1])[0]
        print(f"| {r['elements']} | {r['dofs']} | {r['free_dofs']} | {r['substeps']} | "
              f"{r['changed_dofs']} | {r['err_woodbury']:.1e} | {r['err_condense']:.1e} | "
              f"{best} ({costs[best] * ms:.3g} ms); with a new region each time: {best_fresh} |")


if __name__ == "__main__":
    main()
