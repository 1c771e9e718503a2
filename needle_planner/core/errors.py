"""Exception types of the core.

Only caller mistakes raise; a simulation or plan that fails is a result with a status, not an
exception. Every error names the offending field (as a dotted key path) and its value, and
carries the name of the planner status it stands for (:attr:`NeedlePlannerError.status`, a
``PlanStatus`` member name; this module sits below the planning package, so it holds the name,
and ``planning.status_for_error`` turns it into the enum).

Messages are one line and bounded whatever the value: the value is shown through
:func:`bounded_repr` (``reprlib``-style limits on strings, containers and nesting; arrays as
shape, dtype and a few values), never by building its full ``repr`` first.
"""

from __future__ import annotations

import reprlib
from typing import Any

import numpy as np

#: longest shown value [characters]
MAX_SHOWN = 120
#: values of an array shown before "..."
ARRAY_VALUES_SHOWN = 4


class _BoundedRepr(reprlib.Repr):
    """``reprlib.Repr`` with numpy arrays summarized and every limit small."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel = 3
        self.maxtuple = self.maxlist = self.maxarray = 6
        self.maxdict = self.maxset = self.maxfrozenset = self.maxdeque = 6
        self.maxstring = 60
        self.maxlong = 40
        self.maxother = 60

    def repr_ndarray(self, x: np.ndarray, level: int) -> str:
        flat = x.reshape(-1)[:ARRAY_VALUES_SHOWN]
        values = ", ".join(self.repr1(v.item(), level - 1) for v in flat)
        more = ", ..." if x.size > ARRAY_VALUES_SHOWN else ""
        return f"array(shape={x.shape}, dtype={x.dtype}, [{values}{more}])"


_REPR = _BoundedRepr()


def bounded_repr(value: Any, limit: int = MAX_SHOWN) -> str:
    """A one-line ``repr`` of ``value`` of at most ``limit`` characters, built bounded.

    Containers are cut after a few items and a few levels of nesting (recursive ones too),
    strings and integers after a few dozen characters, numpy arrays shown as shape, dtype and
    their first values; newlines are escaped. The cost does not grow with the value's size.
    """
    try:
        shown = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real error
        shown = f"<{type(value).__name__} object>"
    shown = shown.replace("\r", "\\r").replace("\n", "\\n")
    if len(shown) > limit:
        shown = shown[: limit - 3] + "..."
    return shown


class NeedlePlannerError(ValueError):
    """Base class of every documented error the core raises for bad input.

    Parameters
    ----------
    key_path : str
        Dotted path of the offending field, e.g. ``"tissue.material.poisson_ratio"`` or
        ``"request.target"``.
    value : Any
        The offending value (shown with :func:`bounded_repr`).
    reason : str
        What is wrong with it, in words a user can act on.
    status : str, optional
        Name of the ``PlanStatus`` the error stands for (default: the class's
        :attr:`status`).
    """

    #: ``PlanStatus`` name a planner reports for this error (None: not a request error)
    status: str | None = None

    def __init__(self, key_path: str, value: Any, reason: str, *, status: str | None = None
                 ) -> None:
        self.key_path = key_path
        self.value = value
        self.reason = reason
        if status is not None:
            self.status = status
        super().__init__(f"{key_path}: {reason} (got {bounded_repr(value)})")


class InvalidSceneError(NeedlePlannerError):
    """A scene file or scene dictionary is malformed or physically meaningless."""


class InvalidRequestError(NeedlePlannerError):
    """A simulation or planning request is malformed (bad plan, limits, target, obstacles).

    Its status is ``INVALID_REQUEST`` unless the raiser names a more precise one
    (``INVALID_LIMITS``, ``INVALID_D_MAX``, ``INVALID_TOLERANCE``, ``INVALID_OBSTACLES``, ...).
    """

    status = "INVALID_REQUEST"


class ModelTooLargeError(NeedlePlannerError):
    """A request would need more mesh, memory or time than the configured limits allow."""

    status = "INVALID_REQUEST"
