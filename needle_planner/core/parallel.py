"""The process-wide rule of numba's parallel kernels: one at a time.

numba's fallback threading layer (workqueue, used where neither OpenMP nor TBB is installed;
this machine's numba runs the OpenMP layer) aborts the process when two threads of one process
enter parallel kernels at once; a ROS node's callbacks or a dask worker's threads can, and a
user's install may lack OpenMP. Every ``parallel=True`` kernel of the core is entered under
:data:`PARALLEL_CALL` (``sparse_inverse``'s compliance entries and its fields' column groups,
the whole-field checks of ``insertion_fast.check_fields``, the kinematic batch march).
Their results do not depend on the thread count.
"""

from __future__ import annotations

import threading

#: held while a parallel numba kernel runs (see the module docstring)
PARALLEL_CALL = threading.Lock()
