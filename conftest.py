"""Root conftest: makes the source tree importable for pytest without installing it.

It imports :mod:`needle_planner` first, before any test module imports numpy, so the tests
run with the package's one BLAS thread as its users do (see ``needle_planner/__init__.py``).
"""

import needle_planner  # noqa: F401 - sets the BLAS thread count before numpy loads
