"""needle_planner: simulating and planning steerable bevel-tip needle insertion in 2D tissue.

The plain-Python core lives in :mod:`needle_planner.core` (no ROS imports); the ROS 2 adapters
live in :mod:`needle_planner.nodes`.

BLAS threads: the simulations make many small dense and sparse-triangular solves (the
compliance columns of the needle's nodes), for which a multi-threaded OpenBLAS is much slower
than one thread — 40x on this project's 2-core machine under load (a 1,278-DOF compliance:
4.1-6.6 s with the default threads, 0.12-0.15 s with one; the default scene's plan 8.5 s ->
1.2 s). Importing this package therefore asks for one BLAS thread (``OPENBLAS_NUM_THREADS=1``)
unless the user chose a thread count (``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS``,
``MKL_NUM_THREADS``, or this package's own ``NEEDLE_PLANNER_BLAS_THREADS``: a count, ``0`` for
the library's default). The variable only acts if numpy is not loaded yet; when it is, the limit is
applied at run time with ``threadpoolctl`` when that is installed. See ``docs/design.md``.
"""

from __future__ import annotations

import os
import sys

__version__ = "0.1.0"

#: environment variables through which a user chooses the BLAS thread count
BLAS_THREAD_VARIABLES = ("NEEDLE_PLANNER_BLAS_THREADS", "OPENBLAS_NUM_THREADS",
                         "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _one_blas_thread() -> None:
    """Ask for one BLAS thread unless the user chose a count (see the module docstring)."""
    own = os.environ.get("NEEDLE_PLANNER_BLAS_THREADS", "").strip()
    if own == "0" or (not own and any(os.environ.get(n) for n in BLAS_THREAD_VARIABLES[1:])):
        return
    threads = int(own) if own.isdigit() else 1
    os.environ["OPENBLAS_NUM_THREADS"] = str(threads)
    if "numpy" in sys.modules:  # the library is loaded: its thread count is already set
        try:
            from threadpoolctl import threadpool_limits  # optional, not a dependency
        except ImportError:
            return
        threadpool_limits(limits=threads, user_api="blas")


_one_blas_thread()
